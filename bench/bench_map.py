#!/usr/bin/env python
"""HD maps at real size: reading, segmenting, cropping, and preprocessing scenes that share one map.

    python bench/bench_map.py [--points-per-lane 11 200] [--scenes 40] [--repeat 30]
                              [--scenes-from auto|example|mini] [--workdir DIR]

For each ``--points-per-lane`` value, writes a synthetic map of the released map's size and
structure (``bench/synthetic_map.py``: 24,827 lanes, 955 crosswalks, 969 junctions; 11
points per polyline give a file of about 40.9 MB like ``yizhuang_hdmap1.json``, 200 is the
stress case) and prints, never asserts:

  * ``read_hdmap`` wall time and the peak RSS of a fresh process that only reads the map;
  * ``segment_map`` wall time and the peak RSS of a fresh process that reads and segments it
    (target: read + segment <= 10 s and <= 2 GiB);
  * the map cache (``coplan.data.mapcache.load_segmented_map``): a cold build, a load from
    the on-disk entry in a fresh process, and an in-process repeat;
  * the crop: ``element_distances`` for the 20 current positions of a fragment's AV (what
    ``build_samples`` does), exact over the whole map and with ``max_distance`` = the crop
    radius, and ``crop_map`` around one position, p50 / p95 (target <= 20 ms);
  * ``coplan.data.cache.preprocess(root, "train", workers=1)`` over ``--scenes`` copies
    (new scene ids) of the example scenes, all sharing this map, cold cache, in a fresh
    process; each scene's wall time comes from a wrapper around the per-scene function:
    the first scene (which loads the map) and the scenes/s after it (target >= 10 per
    worker).

Scenes (``--scenes-from``): ``example`` uses the real V2X-Seq example scenes in
tests/fixtures/v2x_seq_example (train 10002 and val 1001, their intersect_id rewritten to
``yizhuang#4-1_po`` so that all copies share ``maps/yizhuang_hdmap4.json``), with the map
centred on them; ``mini`` the hand-made tests/fixtures/tfd_mini scenes (map centred on
(426000, 4736000), named ``yizhuang_hdmap1.json``); ``auto`` takes ``example`` when the reader
can load it and says so when it falls back. Every figure carries the load average (1, 5,
15 min) and the machine; on a shared machine, repeat and compare like with like.
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
from synthetic_map import write_synthetic_map  # noqa: E402

EXAMPLE = REPO / "tests" / "fixtures" / "v2x_seq_example"
MINI = REPO / "tests" / "fixtures" / "tfd_mini"
VIEWS = ("vehicle-trajectories", "infrastructure-trajectories", "cooperative-trajectories")
# (source root, split, scene id, intersect id in the files); copies are rewritten to the first one's id.
SOURCES = {
    "example": [(EXAMPLE, "train", "10002", "yizhuang#4-1_po"), (EXAMPLE, "val", "1001", "yizhuang#12-1_po")],
    "mini": [(MINI, "train", "10001", "yizhuang#1-1"), (MINI, "train", "10002", "yizhuang#1-1"),
             (MINI, "train", "10003", "yizhuang#1-1"), (MINI, "val", "10004", "yizhuang#1-1")],
}
MAP_NAME = {"example": "yizhuang_hdmap4.json", "mini": "yizhuang_hdmap1.json"}
CENTER = {"example": (417_800.0, 4_731_100.0), "mini": (426_000.0, 4_736_000.0)}


def load_average() -> str:
    return "load avg %.2f %.2f %.2f" % os.getloadavg()


def peak_rss_mib() -> float:
    """Peak resident set size of this process [MiB].

    VmHWM of /proc/self/status where there is one: getrusage's ru_maxrss would also count
    the parent's memory image at the fork before the exec of this child.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def percentiles_ms(fn, repeat: int, budget_s: float = 20.0) -> tuple[float, float, int]:
    """p50, p95 [ms] of ``fn()`` over up to ``repeat`` calls (fewer when they exceed ``budget_s``)."""
    fn()  # warm-up (builds any per-map index)
    times = []
    start = time.perf_counter()
    while len(times) < repeat and (len(times) < 3 or time.perf_counter() - start < budget_s):
        t = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t))
    return float(np.percentile(times, 50)), float(np.percentile(times, 95)), len(times)


def av_positions(source: str) -> np.ndarray:
    """[20,2] the AV's positions at raw frames 30..49 of the first scene of ``source`` (the crop centres)."""
    import pandas as pd

    root, split, sid, _ = SOURCES[source][0]
    folder = root / "cooperative-vehicle-infrastructure" / "vehicle-trajectories" / split / "data"
    df = pd.read_csv(folder / f"{sid}.csv")
    av = df[df["tag"] == "AV"].sort_values("timestamp")
    return av[["x", "y"]].to_numpy(np.float64)[30:50]


# ------------------------------------------------------------------ children (fresh processes)
def child_read(map_path: str) -> dict:
    from coplan.data.hdmap import read_hdmap

    base = peak_rss_mib()
    t = time.perf_counter()
    hd = read_hdmap(map_path)
    return {"read_s": time.perf_counter() - t, "peak_rss_mib": peak_rss_mib(), "import_rss_mib": base,
            "lanes": hd.num_lanes, "load": load_average()}


def child_segment(map_path: str, source: str, repeat: int, cache_dir: str) -> dict:
    from coplan.config import MapConfig
    from coplan.data.hdmap import read_hdmap
    from coplan.data.mapfeatures import crop_map, element_distances, segment_map

    cfg = MapConfig()
    t = time.perf_counter()
    hd = read_hdmap(map_path)
    read_s = time.perf_counter() - t
    t = time.perf_counter()
    md = segment_map(hd, cfg)
    out = {"read_s": read_s, "segment_s": time.perf_counter() - t, "peak_rss_mib": peak_rss_mib(),
           "segments": md.num_lanes, "polygons": md.num_polygons, "edges": int(md.lane_edges.shape[0]),
           "mapdata_mib": sum(v.nbytes for v in vars(md).values() if isinstance(v, np.ndarray)) / 2 ** 20}
    del hd
    centres = av_positions(source)
    radius = cfg.crop_radius
    out["crop_exact_ms"] = percentiles_ms(lambda: element_distances(md, centres), repeat)
    if "max_distance" in inspect.signature(element_distances).parameters:
        out["crop_prefilter_ms"] = percentiles_ms(lambda: element_distances(md, centres, max_distance=radius),
                                                  repeat)
        exact = element_distances(md, centres)
        fast = element_distances(md, centres, max_distance=radius)
        same = all(np.array_equal(np.where(e <= radius, e, np.inf), f) for e, f in zip(exact, fast))
        out["prefilter_identical"] = bool(same)
    out["crop_map_ms"] = percentiles_ms(lambda: crop_map(md, centres[0], radius), repeat)
    kept = element_distances(md, centres)[0] <= radius
    out["crop_lanes_mean"] = float(kept.sum(axis=1).mean())
    try:
        from coplan.data.mapcache import load_segmented_map
    except ImportError:
        pass
    else:
        t = time.perf_counter()
        load_segmented_map(Path(map_path), cfg, Path(cache_dir))  # cold: read + segment + write the entry
        out["mapcache_cold_s"] = time.perf_counter() - t
    out["load"] = load_average()
    return out


def child_mapcache(map_path: str, cache_dir: str) -> dict:
    from coplan.config import MapConfig
    from coplan.data.mapcache import load_segmented_map

    t = time.perf_counter()
    load_segmented_map(Path(map_path), MapConfig(), Path(cache_dir))
    disk = time.perf_counter() - t
    t = time.perf_counter()
    load_segmented_map(Path(map_path), MapConfig(), Path(cache_dir))
    return {"disk_s": disk, "memo_s": time.perf_counter() - t, "peak_rss_mib": peak_rss_mib(),
            "load": load_average()}


def child_preprocess(root: str, cache_dir: str) -> dict:
    """One cold ``preprocess(workers=1)`` run; each scene's wall time from a wrapper around the
    per-scene function (with one worker, ``preprocess`` calls it in this process)."""
    from coplan.data import cache

    per_scene = []
    one = cache._process_one

    def timed(job):
        t = time.perf_counter()
        out = one(job)
        per_scene.append(time.perf_counter() - t)
        return out

    cache._process_one = timed
    t = time.perf_counter()
    report = cache.preprocess(root, "train", cache_dir=cache_dir, workers=1)
    return {"seconds": time.perf_counter() - t, "scenes": report.scenes, "samples": report.samples,
            "built": report.built, "skipped": sum(report.skipped_samples.values()),
            "corrupt": len(report.corrupt_scenes), "per_scene": per_scene, "peak_rss_mib": peak_rss_mib(),
            "load": load_average()}


def run_child(*args: str) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--child", *args], capture_output=True, text=True,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    if proc.returncode != 0:
        raise RuntimeError(f"child {args[0]} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------ data set
def build_root(root: Path, source: str, map_path: Path, scenes: int) -> None:
    """``scenes`` copies (ids 20000, 20001, ...) of the source scenes under ``root``/train, one shared map."""
    coop = root / "cooperative-vehicle-infrastructure"
    target_id = SOURCES[source][0][3]
    for i in range(scenes):
        src_root, split, sid, intersect = SOURCES[source][i % len(SOURCES[source])]
        new = str(20_000 + i)
        files = [(f"{view}/{split}/data/{sid}.csv", f"{view}/train/data/{new}.csv") for view in VIEWS]
        files.append((f"traffic-light/{split}/{sid}.csv", f"traffic-light/train/{new}.csv"))
        for rel_src, rel_dst in files:
            src = src_root / "cooperative-vehicle-infrastructure" / rel_src
            if not src.exists():
                continue
            dst = coop / rel_dst
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_text(src.read_text().replace(intersect, target_id))
    (root / "maps").mkdir(parents=True, exist_ok=True)
    os.symlink(map_path, root / "maps" / MAP_NAME[source])


def example_loads() -> str | None:
    """None when the reader loads the example scenes, else why not."""
    from coplan.data.tfd import TFDDataset

    try:
        TFDDataset(EXAMPLE).load("10002", "train", cooperative=False)
    except Exception as exc:  # noqa: BLE001 - any failure means: fall back, and say why
        return f"{type(exc).__name__}: {str(exc)[:160]}"
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points-per-lane", type=int, nargs="+", default=[11, 200])
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--scenes-from", choices=("auto", "example", "mini"), default="auto")
    parser.add_argument("--workdir", type=Path, default=None, help="keep maps and caches here (default: a temp dir)")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        stage, *a = args.child
        out = (child_read(a[0]) if stage == "read"
               else child_segment(a[0], a[1], int(a[2]), a[3]) if stage == "segment"
               else child_mapcache(a[0], a[1]) if stage == "mapcache"
               else child_preprocess(a[0], a[1]))
        print(json.dumps(out))
        return

    source = args.scenes_from
    if source in ("auto", "example"):
        why = example_loads()
        if why is not None:
            if source == "example":
                raise SystemExit(f"the example scenes do not load: {why}")
            print(f"note: the real example scenes do not load yet ({why}); using tests/fixtures/tfd_mini")
            source = "mini"
        else:
            source = "example"
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores (shared), "
          f"Python {platform.python_version()}, numpy {np.__version__}; {load_average()}")
    import coplan

    print(f"code: {Path(coplan.__file__).parent}")
    print(f"scenes: {source} ({', '.join(f'{s[1]}/{s[2]}' for s in SOURCES[source])}), map centred on "
          f"{CENTER[source]}")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="coplan-bench-map-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        for points in args.points_per_lane:
            map_path = work / f"synthetic-{source}-{points}.json"
            t = time.perf_counter()
            info = write_synthetic_map(map_path, points_per_lane=points, center=CENTER[source])
            print(f"\n== map: {info.bytes / 1e6:.1f} MB, {info.lanes} lanes, {info.stop_lines} stop lines, "
                  f"{info.crosswalks} crosswalks, {info.junctions} junctions, {points} points per polyline "
                  f"(written in {time.perf_counter() - t:.1f} s)")
            r = run_child("read", str(map_path))
            print(f"read_hdmap:  {r['read_s']:.2f} s, peak RSS {r['peak_rss_mib']:.0f} MiB "
                  f"(after imports {r['import_rss_mib']:.0f} MiB)  [{r['load']}]")
            map_cache = work / f"mapcache-{points}"
            shutil.rmtree(map_cache, ignore_errors=True)
            s = run_child("segment", str(map_path), source, str(args.repeat), str(map_cache))
            print(f"segment_map: {s['segment_s']:.2f} s (read {s['read_s']:.2f} s), peak RSS read + segment "
                  f"{s['peak_rss_mib']:.0f} MiB; {s['segments']} lane segments, {s['polygons']} polygons, "
                  f"{s['edges']} edges, MapData {s['mapdata_mib']:.0f} MiB  [{s['load']}]")
            print(f"crop, element_distances for 20 centres, exact over the map: p50 {s['crop_exact_ms'][0]:.1f} ms, "
                  f"p95 {s['crop_exact_ms'][1]:.1f} ms (n={s['crop_exact_ms'][2]}); "
                  f"{s['crop_lanes_mean']:.0f} segments within the radius on average")
            if "crop_prefilter_ms" in s:
                c = s["crop_prefilter_ms"]
                print(f"crop, element_distances with max_distance=crop_radius: p50 {c[0]:.2f} ms, p95 {c[1]:.2f} ms "
                      f"(n={c[2]}); identical to the exact distances within the radius: {s['prefilter_identical']}")
            c = s["crop_map_ms"]
            print(f"crop_map around one centre: p50 {c[0]:.2f} ms, p95 {c[1]:.2f} ms (n={c[2]})")
            if "mapcache_cold_s" in s:
                m = run_child("mapcache", str(map_path), str(map_cache))
                print(f"map cache: cold {s['mapcache_cold_s']:.2f} s, from disk in a fresh process {m['disk_s']:.2f} s "
                      f"(peak RSS {m['peak_rss_mib']:.0f} MiB), in-process repeat {1e6 * m['memo_s']:.0f} us")
            root = work / f"tfd-{points}"
            shutil.rmtree(root, ignore_errors=True)
            build_root(root, source, map_path, args.scenes)
            full = run_child("preprocess", str(root), str(work / f"cache-{points}"))
            times = np.array(full["per_scene"])
            rate = (len(times) - 1) / times[1:].sum() if len(times) > 1 else float("nan")
            print(f"preprocess, 1 worker, cold cache: {full['scenes']} scenes in {full['seconds']:.2f} s "
                  f"({full['samples']} samples, {full['skipped']} skipped, {full['corrupt']} corrupt); first scene "
                  f"{times[0]:.2f} s, then {rate:.1f} scenes/s (per scene p50 {1e3 * np.median(times[1:]):.0f} ms, "
                  f"max {1e3 * times[1:].max():.0f} ms); peak RSS {full['peak_rss_mib']:.0f} MiB  [{full['load']}]")
            for p in (work / f"cache-{points}", root):
                shutil.rmtree(p, ignore_errors=True)
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
