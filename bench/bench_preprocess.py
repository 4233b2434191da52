"""Preprocessing throughput and fusion identity accuracy on synthetic V2X-Seq TFD scenes.

    python bench/bench_preprocess.py [--scenes 40] [--objects 60] [--workers 1 2]

Writes ``--scenes`` synthetic 10 s fragments (about ``--objects`` objects per view, moving
along straight and turning paths through the fixture's intersection) with coplan's TFD
writer, then times ``coplan.data.cache.preprocess`` from raw CSV to cached samples (cold
cache) for each worker count, and reports the stitched-identity precision/recall against
the generator's ground truth. Figures are printed, never asserted. Data: simulated
(synthetic kinematic tracks), not V2X-Seq.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from coplan.config import SampleConfig
from coplan.data.cache import preprocess
from coplan.data.fusion import fuse, identity_precision_recall
from coplan.data.schema import TRAJECTORY_COLUMNS
from coplan.data.tfd import Fragment, TFDDataset, as_trajectory_table, write_fragment
from coplan.types import AgentType, SubType, Tag

FIXTURE = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "tfd_mini"


def synthetic_fragment(scene_id: str, rng: np.random.Generator, center: np.ndarray, objects: int,
                       t_start: float = 1.63e9) -> tuple[Fragment, dict[str, str]]:
    """One 100-frame fragment with ``objects`` agents; returns it and source id -> true agent id."""
    frames = np.arange(100)
    vehicle_rows, infra_rows, truth = [], [], {}
    # Agents: the AV first, then others on random straight lines through the junction area.
    for k in range(objects + 1):
        heading = rng.uniform(-np.pi, np.pi)
        speed = 0.0 if k > 0 and rng.random() < 0.15 else rng.uniform(2.0, 12.0)
        start = center + rng.uniform(-60, 60, size=2) - 5.0 * speed * np.array([np.cos(heading), np.sin(heading)])
        xy = start + speed * 0.1 * frames[:, None] * np.array([np.cos(heading), np.sin(heading)])
        ped = k > 0 and rng.random() < 0.1
        typ, sub, size = ((AgentType.PEDESTRIAN, SubType.PEDESTRIAN, (0.6, 0.6, 1.7)) if ped
                          else (AgentType.VEHICLE, SubType.CAR, (4.6, 1.9, 1.5)))
        tag = Tag.AV if k == 0 else (Tag.TARGET_AGENT if k == 1 else Tag.OTHERS)
        vel = np.gradient(xy, 0.1, axis=0)
        base = dict(type=int(typ), sub_type=int(sub), length=size[0], width=size[1], height=size[2],
                    theta=heading, z=0.0)
        # Vehicle view: drop-outs (occlusion), one id switch for some agents.
        seen_v = rng.random(100) > 0.1 if k > 1 else np.ones(100, bool)
        # A track break (new id) inside the observed part, where fusion can heal it.
        switch = int(rng.integers(15, 45)) if k > 1 and rng.random() < 0.1 else 100
        for f in np.flatnonzero(seen_v):
            vid = f"v{k}" if f < switch else f"v{k}b"
            truth[vid] = str(k)
            noise = rng.normal(0, 0.05, 2) if k > 0 else 0.0
            vehicle_rows.append(dict(base, timestamp=t_start + 0.1 * f, id=vid, tag=int(tag), x=xy[f, 0] + noise[0]
                                     if k else xy[f, 0], y=xy[f, 1] + (noise[1] if k else 0.0),
                                     v_x=vel[f, 0], v_y=vel[f, 1]))
        seen_i = rng.random(100) > 0.05
        for f in np.flatnonzero(seen_i):
            rid = f"r{k}"
            truth[rid] = str(k)
            noise = rng.normal(0, 0.1, 2)
            infra_rows.append(dict(base, timestamp=t_start + 0.1 * f + 0.004, id=rid, tag=int(Tag.OTHERS),
                                   x=xy[f, 0] + noise[0], y=xy[f, 1] + noise[1], v_x=vel[f, 0], v_y=vel[f, 1]))

    def table(rows):
        df = pd.DataFrame(rows)
        df["city"], df["intersect_id"] = "PEK", "yizhuang#1-1"
        df = df.sort_values(["timestamp", "id"], kind="stable").reset_index(drop=True)
        return as_trajectory_table(df[list(TRAJECTORY_COLUMNS)])

    frag = Fragment(scene_id=scene_id, split="train", vehicle=table(vehicle_rows),
                    infrastructure=table(infra_rows), cooperative=None, traffic_lights=None, sources={})
    return frag, truth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--objects", type=int, default=60)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    work = Path(tempfile.mkdtemp(prefix="coplan-bench-"))
    try:
        shutil.copytree(FIXTURE / "maps", work / "maps")
        fx = TFDDataset(FIXTURE)
        hd = fx.hdmap("yizhuang#1-1")
        xmin, ymin, xmax, ymax = hd.bounds()
        center = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
        precisions, recalls, fuse_s, rows = [], [], [], []
        for i in range(args.scenes):
            frag, truth = synthetic_fragment(str(i), rng, center, args.objects)
            write_fragment(frag, work)
            t = time.perf_counter()
            result = fuse(frag.vehicle, frag.infrastructure)
            fuse_s.append(time.perf_counter() - t)
            p, r = identity_precision_recall(result, truth)
            precisions.append(p)
            recalls.append(r)
            rows.append((frag.vehicle["id"].nunique(), frag.infrastructure["id"].nunique()))
        veh, inf = np.mean(rows, axis=0)
        print(f"data: simulated (synthetic kinematic tracks), {args.scenes} scenes of 10 s, "
              f"mean {veh:.0f} vehicle-view ids / {inf:.0f} infrastructure ids per scene")
        print(f"fusion: {1e3 * np.median(fuse_s):.1f} ms per scene (median); identity precision "
              f"{np.mean(precisions):.3f}, recall {np.mean(recalls):.3f}")
        for w in args.workers:
            cache = work / f"cache-{w}"
            report = preprocess(work, "train", cache_dir=cache, config=SampleConfig(), workers=w)
            rate = report.scenes / report.seconds
            print(f"preprocess, {w} worker(s): {report.scenes} scenes -> {report.samples} samples in "
                  f"{report.seconds:.2f} s = {rate:.1f} scenes/s ({rate / w:.1f} per core), "
                  f"skipped samples {sum(report.skipped_samples.values())}")
        warm = preprocess(work, "train", cache_dir=work / f"cache-{args.workers[-1]}", workers=args.workers[-1])
        print(f"preprocess, warm cache: {warm.reused} reused in {warm.seconds:.2f} s")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
