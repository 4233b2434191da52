"""Simulator figures: speed to written TFD files, realism statistics, fusion identity accuracy,
and reactivity (go vs yield from an identical state).

    python bench/bench_sim.py [--scenes 24] [--workers 1 2] [--reactivity-seeds 20] [--net signalised_4way]

Data: simulated (SUMO via coplan.sim). Figures are printed, never asserted.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from coplan.data import TFDDataset, fuse
from coplan.data.fusion import identity_precision_recall
from coplan.data.inspect import inspect_dataset
from coplan.sim.dataset import SimDatasetConfig, simulate_dataset


def _cross_view(fragment, result, truth: dict[str, str], t0: float, obs: int, keep=None) -> np.ndarray:
    """Counts (correctly fused, fused, should be fused) over (vehicle track, infrastructure track) pairs.

    A pair *should* be fused when both are the same true agent and share at least 3
    observed frames; it *is* fused when both map to one unified id.
    """
    from coplan.data.fusion import frame_index

    def frames(view):
        f = frame_index(view["timestamp"].to_numpy(), t0, 0.1)
        keep = f < obs
        out: dict[str, set] = {}
        for i, fr in zip(view["id"].to_numpy()[keep].tolist(), f[keep].tolist()):
            out.setdefault(i, set()).add(fr)
        return out

    fv, fr = frames(fragment.vehicle), frames(fragment.infrastructure)
    av = set(fragment.vehicle.loc[fragment.vehicle["tag"] == 0, "id"])
    should = fused = both = 0
    for v, v_frames in fv.items():
        if v in av or (keep is not None and v not in keep):
            continue
        for r, r_frames in fr.items():
            same = v in truth and r in truth and truth[v] == truth[r] and len(v_frames & r_frames) >= 3
            joined = result.vehicle_id_map.get(v) == result.infra_id_map.get(r)
            should += same
            fused += joined
            both += same and joined
    return np.array([both, fused, should])


def fusion_accuracy(root: Path) -> dict[str, tuple[float, float]]:
    """Mean stitched-identity precision/recall per scene, truth from the cooperative view.

    Only source ids with a row in the observed part (the first 5 s, where fusion runs) are
    scored. "ids": pairwise over every source id of a true agent (a track break that neither
    view bridges counts as a miss); "cross-view pairs": (vehicle track, infrastructure track)
    pairs of one true agent sharing >= 3 observed frames, per class.
    """
    from coplan.config import TimeConfig
    from coplan.data.fusion import frame_index
    from coplan.types import AgentType

    ds = TFDDataset(root)
    obs = TimeConfig().observed_frames
    groups = {"vehicles": {AgentType.VEHICLE}, "cyclists": {AgentType.BICYCLE}, "pedestrians": {AgentType.PEDESTRIAN}}
    scores: dict[str, list[tuple[float, float]]] = {"all ids": [], "vehicle ids": []}
    counts = {g: np.zeros(3, dtype=np.int64) for g in groups}
    for split in ds.splits:
        for sid in ds.scene_ids(split):
            f = ds.load(sid, split)
            t0 = float(f.vehicle["timestamp"].min())
            observed = set()
            for view in (f.vehicle, f.infrastructure):
                early = frame_index(view["timestamp"].to_numpy(), t0, 0.1) < obs
                observed |= set(view["id"].to_numpy()[early].tolist())
            coop = f.cooperative
            truth, kind = {}, {}
            for side in ("car_side_id", "road_side_id"):
                rows = coop[coop[side] != "-1"]
                truth.update(dict(zip(rows[side], rows["id"])))
                kind.update(dict(zip(rows[side], rows["type"])))
            truth = {k: v for k, v in truth.items() if k in observed}
            result = fuse(f.vehicle, f.infrastructure)
            scores["all ids"].append(identity_precision_recall(result, truth))
            scores["vehicle ids"].append(identity_precision_recall(
                result, {k: v for k, v in truth.items() if kind[k] == AgentType.VEHICLE}))
            for g, types in groups.items():
                keep = {k for k in truth if kind[k] in types}
                counts[g] += _cross_view(f, result, truth, t0, obs, keep)
    out = {k: tuple(np.mean(v, axis=0).tolist()) for k, v in scores.items()}
    for g, (both, fused, should) in counts.items():
        out[f"cross-view pairs, {g} ({should} pairs)"] = (float(both / fused) if fused else float("nan"),
                                                          float(both / should) if should else float("nan"))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=24)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--net", default="signalised_4way")
    parser.add_argument("--reactivity-seeds", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="coplan-bench-sim-"))
    try:
        config = SimDatasetConfig(net=args.net)
        # Build (and cache) the net outside the timed runs.
        simulate_dataset(work / "warm", 1, seed=args.seed, config=SimDatasetConfig(net=args.net, scenes_per_run=1,
                                                                                   warmup=5.0))
        last = None
        for w in args.workers:
            out = work / f"ds-{w}"
            t = time.perf_counter()
            report = simulate_dataset(out, args.scenes, seed=args.seed, config=config, workers=w)
            wall = time.perf_counter() - t
            n = sum(report.scenes.values())
            print(f"speed, {w} worker(s): {n} scenes of 10 s (SUMO -> sensors -> V2X -> TFD files) in {wall:.1f} s "
                  f"= {n / wall:.2f} scenes/s ({n / wall / w:.2f} per core)")
            last = (out, report)
        out, report = last
        agents = np.asarray(report.agents_per_scene)
        speeds, accels = np.asarray(report.speeds), np.asarray(report.accels)
        print(f"data: simulated ({args.net}), {sum(report.scenes.values())} scenes, splits {report.scenes}")
        print(f"agents per scene (ground truth): mean {agents.mean():.1f}, min {agents.min()}, max {agents.max()}")
        print(f"speed [m/s]: mean {speeds.mean():.2f}, p10 {np.percentile(speeds, 10):.2f}, p50 "
              f"{np.median(speeds):.2f}, p90 {np.percentile(speeds, 90):.2f}")
        print(f"longitudinal accel [m/s^2]: p5 {np.percentile(accels, 5):.2f}, p50 {np.median(accels):.2f}, "
              f"p95 {np.percentile(accels, 95):.2f}")
        print(f"collisions reported by SUMO: {report.collisions} over {report.runs} runs; "
              f"scenes with a target conflicting with the AV: {report.target_conflicts}")
        summary = inspect_dataset(out)
        for split, s in summary["splits"].items():
            print(f"[{split}] target histories incomplete in the vehicle view: "
                  f"{s['target_history_incomplete_vehicle_pct']} %; made complete by fusion: "
                  f"{s['target_history_recovered_by_fusion_pct']} %; missing steps filled: "
                  f"{s['missing_steps_recovered_pct']} % ({s['target_histories']} target histories)")
        for group, (p, r) in fusion_accuracy(out).items():
            print(f"fusion identity accuracy, {group} (simulated, truth from the cooperative view, observed "
                  f"part): precision {p:.3f}, recall {r:.3f}")
        if args.reactivity_seeds:
            from coplan.sim.cosim import measure_reactivity
            from coplan.sim.networks import resolve_network

            t = time.perf_counter()
            rep = measure_reactivity(resolve_network(args.net, work / "nets"), range(args.reactivity_seeds))
            print(f"reactivity ({args.net}, {args.reactivity_seeds} seeds, go vs yield): {rep.summary()} "
                  f"[{time.perf_counter() - t:.1f} s]")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
