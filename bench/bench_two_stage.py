"""How often cheaper ways of predicting under the candidates choose what full conditioning chooses.

    python bench/bench_two_stage.py --data D1 [D2 ...] [--scenes 200] [--lattice standard] [--threads 1]

For one sample per scene (the middle current frame of each fragment, every split of the roots: simulated
data), ``coplan.plan`` runs with the shipped Co-MTP (``predictors.load_pretrained()``) and OSQP in these ways:

* ``full``: every candidate conditioned and predicted in full (``refined_candidates=0``): the reference;
* ``draft+best``: every candidate drafted, the best ``refined_candidates`` (3) in full (the default);
* ``two-stage M``: the prior (constant velocity) ranks every candidate, Co-MTP conditions on the M best
  plus the emergency stop (``conditioned_candidates=M``), for M in ``--m`` (default 8 and 16).

Printed per way: the share of scenes whose chosen candidate equals the reference's (with its Wilson 95 %
interval), the regret (the reference's total score of the reference choice minus its total score of
this way's choice: 0 when they agree, > 0 when the cheaper way chose a candidate the full prediction
scores lower; undefined, and counted, when one of the two chose a creep candidate the other's set lacks),
its mean and p95, and the p50 / p95 of the whole plan() call [ms]. One torch thread.
"""
from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson interval of a proportion k / n."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def scenes_of(roots: list[str], limit: int):
    """One scene per fragment (its middle usable sample), across roots and splits, at most ``limit``."""
    from coplan.data import TFDDataset, build_samples
    from coplan.data.mapfeatures import segment_map

    out = []
    for root in roots:
        ds = TFDDataset(root)
        for split in ds.splits:
            for sid in ds.scene_ids(split):
                fragment = ds.load(sid, split)
                result = build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id)))
                if len(result.specs):
                    out.append(result.sample(len(result.specs) // 2).scene)
                if len(out) >= limit:
                    return out
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", nargs="+", required=True, help="simulated TFD roots (held-out seeds)")
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--lattice", default="standard", choices=("compact", "standard", "full"))
    parser.add_argument("--m", type=int, nargs="+", default=[8, 16], help="two-stage sizes M")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(args.threads)
    import coplan
    from coplan.candidates import LatticeConfig
    from coplan.errors import RouteError
    from predictors import load_pretrained

    lattice = {"compact": LatticeConfig.compact, "standard": LatticeConfig.standard, "full": LatticeConfig}[args.lattice]()
    ways = {"full": dict(refined_candidates=0), "draft+best": {}}
    ways.update({f"two-stage {m}": dict(conditioned_candidates=m) for m in args.m})
    predictor = load_pretrained()
    scenes = scenes_of(args.data, args.scenes)
    print(f"{len(scenes)} scenes (simulated, one sample per fragment) from {len(args.data)} root(s); lattice "
          f"{args.lattice}; torch threads {torch.get_num_threads()}; load average "
          + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    chosen = {w: [] for w in ways}
    regret = {w: [] for w in ways}
    times = {w: [] for w in ways}
    skipped = 0
    for scene in scenes:
        results = {}
        try:
            for w, extra in ways.items():
                t = time.perf_counter()
                results[w] = coplan.plan(scene, predictor, coplan.PlanConfig(lattice=lattice, **extra))
                times[w].append(time.perf_counter() - t)
        except RouteError:
            skipped += 1
            continue
        ref = results["full"]
        ref_states = ref.candidates.states
        for w, r in results.items():
            mine = r.candidates.states[r.chosen_index]
            chosen[w].append(np.allclose(mine, ref_states[ref.chosen_index]))
            # A way can add a creep candidate (coplan.api.creep) the reference does not have: its regret
            # is not defined on the reference's scores.
            same_slot = r.chosen_index < len(ref.total) and np.allclose(mine, ref_states[r.chosen_index])
            regret[w].append(float(ref.total[ref.chosen_index] - ref.total[r.chosen_index]) if same_slot else np.nan)
    n = len(chosen["full"])
    print(f"{n} scenes planned ({skipped} without a route); candidates per scene: "
          f"{ref.candidates.states.shape[0]} (last scene)\n")
    print("| way | same choice as full | 95 % CI | regret mean | regret p95 | regret undefined (a creep) "
          "| plan p50 [ms] | plan p95 [ms] |")
    print("|---|---|---|---|---|---|---|---|")
    for w in ways:
        k = int(np.sum(chosen[w]))
        lo, hi = wilson(k, n)
        reg = np.asarray(regret[w])
        undefined = int(np.isnan(reg).sum())
        reg = reg[~np.isnan(reg)]
        ms = 1000 * np.asarray(times[w])
        print(f"| {w} | {k / n:.3f} ({k}/{n}) | {lo:.3f}-{hi:.3f} | {reg.mean():.4f} | {np.percentile(reg, 95):.4f} "
              f"| {undefined} | {np.median(ms):.1f} | {np.percentile(ms, 95):.1f} |")


if __name__ == "__main__":
    main()
