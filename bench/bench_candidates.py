"""Candidate lattice and scorer timings on the fixture intersection.

    python bench/bench_candidates.py [--repeat 200] [--candidates 128] [--agents 30] [--modes 6]

Prints, never asserts:
  * candidates per scene (route + default ``LatticeConfig``) over every sample of the
    fixture's four fragments, and how many pass the kinematic checks;
  * ``ego_route`` and ``generate_candidates`` wall time per call (min / p50 / p95);
  * ``score_candidates`` wall time for C candidates x A agents x K modes, predictions
    conditioned per candidate, with the per-stage split.
Data: tests/fixtures/tfd_mini (hand-made scenes in the V2X-Seq TFD format) for the ego,
map and lights; the A predicted agents are synthetic: each drives along a random lane of
the map with K speed modes and a small per-candidate perturbation (as a conditioned
predictor would give), not a learned prediction.
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from coplan.candidates import LatticeConfig, generate_candidates
from coplan.data import TFDDataset, build_samples, segment_map
from coplan.geometry import FrenetFrame
from coplan.route import ego_route
from coplan.types import Prediction
from planners.scoring import score_candidates

FIXTURE = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "tfd_mini"


def timed(fn, repeat: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall and CPU (this process) milliseconds per call; CPU time is the steadier one on a shared machine."""
    fn()  # warm-up
    wall, cpu = np.empty(repeat), np.empty(repeat)
    for i in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall[i], cpu[i] = time.perf_counter() - w0, time.process_time() - c0
    return wall * 1e3, cpu * 1e3


def fmt(ms: tuple[np.ndarray, np.ndarray]) -> str:
    wall, cpu = ms
    return (f"wall min {wall.min():6.2f} p50 {np.percentile(wall, 50):6.2f} p95 {np.percentile(wall, 95):6.2f} ms;"
            f" cpu p50 {np.percentile(cpu, 50):6.2f} ms")


def synthetic_prediction(scene, num_candidates: int, agents: int, modes: int, rng) -> Prediction:
    """Agents driving along random map lanes; K speed modes; per-candidate perturbations [C,A,K,F,2]."""
    lanes = scene.map.lane_segments
    f = 25
    t = scene.dt * np.arange(1, f + 1)
    tr = np.zeros((agents, modes, f, 2))
    for a, lane in enumerate(rng.choice(lanes.shape[0], agents, replace=lanes.shape[0] < agents)):
        frame = FrenetFrame(lanes[lane])
        v = rng.uniform(3.0, 12.0)
        for k in range(modes):
            s = rng.uniform(0.0, 5.0) + v * (0.6 + 0.8 * k / max(modes - 1, 1)) * t
            tr[a, k] = frame.to_cartesian(s, np.zeros_like(s))[0]
    bump = rng.normal(0.0, 0.5, (num_candidates, agents, modes, 1, 1)) * (t / t[-1])[:, None]
    probs = rng.dirichlet(np.ones(modes), (num_candidates, agents))
    return Prediction(tr[None] + bump, probs, np.array([f"synthetic{i}" for i in range(agents)]), dt=scene.dt)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=200, help="timed calls per figure")
    parser.add_argument("--candidates", type=int, default=128, help="C for the scoring figure")
    parser.add_argument("--agents", type=int, default=30, help="A for the scoring figure")
    parser.add_argument("--modes", type=int, default=6, help="K for the scoring figure")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU(s), numpy {np.__version__}, "
          f"load average {load:.2f} (wall times are noisy when it is above 0)")

    ds = TFDDataset(FIXTURE)
    map_data = segment_map(ds.hdmap("yizhuang#1-1"))
    split = {sid: "train" for sid in ds.scene_ids("train")} | {sid: "val" for sid in ds.scene_ids("val")}
    scenes = {sid: [s.scene for s in build_samples(ds.load(sid, sp), map_data).samples] for sid, sp in split.items()}

    cfg = LatticeConfig()
    print("\ncandidates per scene (default LatticeConfig), over all samples of each fragment:")
    for sid, items in scenes.items():
        counts, feasible = [], []
        for scene in items:
            c = generate_candidates(scene, ego_route(scene), cfg)
            counts.append(c.num_candidates)
            feasible.append(int(c.feasible.sum()))
        print(f"  {sid}: {len(items)} samples, candidates {min(counts)}-{max(counts)} "
              f"(median {int(np.median(counts))}), feasible {min(feasible)}-{max(feasible)}")

    scene = scenes["10001"][0]
    route = ego_route(scene)
    cands = generate_candidates(scene, route, cfg)
    print(f"\nscene {scene.scene_id}: C = {cands.num_candidates} candidates x {cands.trajectory.num_steps} steps")
    print(f"  ego_route            {fmt(timed(lambda: ego_route(scene), args.repeat))}")
    print(f"  generate_candidates  {fmt(timed(lambda: generate_candidates(scene, route, cfg), args.repeat))}"
          f"   (target: >= 200 candidates in <= 5 ms)")

    c_n = min(args.candidates, cands.num_candidates)
    pick = np.unique(np.linspace(0, cands.num_candidates - 1, c_n).round().astype(int))
    pick[-1] = cands.emergency_index
    sub = cands.select(pick)
    pred = synthetic_prediction(scene, sub.num_candidates, args.agents, args.modes, rng)
    reps = max(5, args.repeat // 10)
    ms = timed(lambda: score_candidates(sub, scene, route, pred), reps)
    table = score_candidates(sub, scene, route, pred)
    print(f"\nscore_candidates C={sub.num_candidates} A={args.agents} K={args.modes} (conditioned): {fmt(ms)}")
    print("  stages (last call): " + ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in table.timings.items()))
    print(f"  chosen: {sub.labels.describe(table.best_index)}; passing the gates: {int((table.gates > 0).sum())}"
          f"/{sub.num_candidates}; max P(collision) {table.collisions.probability.max():.2f}")
    small = sub.select(np.arange(min(32, sub.num_candidates)))
    pred32 = Prediction(pred.trajectories[:small.num_candidates], pred.probabilities[:small.num_candidates],
                        pred.agent_ids, dt=pred.dt)
    ms32 = timed(lambda: score_candidates(small, scene, route, pred32), reps)
    print(f"score_candidates C={small.num_candidates} A={args.agents} K={args.modes} (conditioned): {fmt(ms32)}")


if __name__ == "__main__":
    main()
