"""``coplan.plan()`` latency on a simulated 30-agent intersection, per predictor, candidate count and refiner.

    python bench/bench_plan.py [--calls 30] [--comtp-calls 5] [--seed 3] [--cores 2] [--threads 1] [--data DIR]

Scene: a SUMO simulation of the ``signalised_4way`` preset (``coplan.sim.dataset.simulate_dataset``,
12 scenes, ``--seed``) written in the V2X-Seq TFD layout, read back with ``coplan.data.TFDDataset`` +
``build_samples``; the sample whose number of other agents is nearest ``--agents`` (30) and whose
plan does not fall back to the emergency stop is used (the count is printed). ``--data DIR`` reuses
a simulated dataset instead of simulating one.

Predictors: constant velocity (6 modes) and Co-MTP small (``predictors.load_pretrained()`` when that
exists, else ``CoMTPPredictor.from_config(CoMTPConfig.small())`` with seeded random weights: latency
does not depend on the weights; the bench says which). Candidates: ``LatticeConfig.compact()``
(C <= 31, "32"), ``LatticeConfig.standard()`` (C <= 127, "128") and the default lattice (~230).
Refinement: none, osqp, casadi; "osqp-nolayer": osqp with the safety layer off and the plain
predicted-mode gate (``SafetyConfig.off()``, ``ScoringConfig(following=None)``, no creep), so that
the layer's added time per call reads off the two rows.

Printed per configuration (never asserted): wall-clock p50 / p95 of the whole ``plan()`` call, its
process CPU time p50 (steadier on a shared machine), the p50 of every stage of
``PlanResult.timings``, solver iterations and fallbacks; then the differentiable path's forward +
backward time for one plan; then the targets next to the measured figures. The load average is
printed at the start and the end: on a machine shared with other jobs the wall-clock figures
are upper bounds.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from coplan.cli import add_threads_option, set_threads

STAGES = ("validate", "route", "candidates", "safety", "prediction", "scoring", "prediction_best", "map_check",
          "refinement")
# Co-MTP rows besides the default (every candidate drafted, the 3 best in full): every candidate in full, and
# two-stage scoring (the prior ranks, Co-MTP conditions on the 16 best)
COMTP_WAYS = {"": {}, "+full": dict(refined_candidates=0), "+2stage16": dict(conditioned_candidates=16)}


def load_average() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def pick_scene(root: Path, target: int):
    """(scene, others count, sample name) nearest ``target`` other agents whose plan needs no emergency fallback."""
    import coplan
    from coplan.candidates import LatticeConfig
    from coplan.data import TFDDataset, build_samples, segment_map
    from coplan.errors import LayoutError

    ds = TFDDataset(root)
    pool = []
    for split in ("train", "val"):
        try:
            ids = ds.scene_ids(split)
        except LayoutError:  # a small simulation may have no val split
            continue
        for sid in ids:
            fragment = ds.load(sid, split)
            for sample in build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id))).samples:
                pool.append((abs(sample.scene.fused.num_agents - 1 - target), sample.scene.scene_id, sample.scene))
    pool.sort(key=lambda x: (x[0], x[1]))
    probe = coplan.PlanConfig(lattice=LatticeConfig.compact(), refine="none")
    for _, name, scene in pool:
        try:
            result = coplan.plan(scene, config=probe)
        except Exception:  # noqa: BLE001 -- an unplannable sample (no route) is skipped, the next one is tried
            continue
        if result.solver.fallback_reason is None:
            return scene, scene.fused.num_agents - 1, name, len(pool)
    raise SystemExit("no simulated sample gives a plan without the emergency fallback")


def comtp_predictor():
    """(predictor, how it was made)."""
    why = "predictors.load_pretrained does not exist"
    try:
        from predictors import load_pretrained
    except ImportError:
        load_pretrained = None
    if load_pretrained is not None:
        try:
            return load_pretrained(), "predictors.load_pretrained() (the shipped checkpoint)"
        except Exception as exc:  # noqa: BLE001 -- no checkpoint: latency does not depend on the weights
            why = f"load_pretrained() failed: {type(exc).__name__}: {str(exc)[:200]}"
    from predictors.comtp import CoMTPConfig, CoMTPPredictor

    return CoMTPPredictor.from_config(CoMTPConfig.small(), seed=0), \
        f"CoMTPPredictor.from_config(CoMTPConfig.small()), random weights ({why})"


def run_config(scene, predictor, config, calls: int, cold: bool = False) -> dict:
    """Timed plan() calls; ``cold``: forget the QP warm start before each call (as a new scene would)."""
    import coplan
    from coplan.api.stages import refiner_for

    coplan.plan(scene, predictor, config)  # warm-up: OSQP workspace, CasADi NLP, torch kernels
    wall, cpu, stages, iters, fallbacks, count = [], [], {k: [] for k in STAGES}, [], 0, 0
    for _ in range(calls):
        if cold:
            refiner_for(config).reset()
        w0, c0 = time.perf_counter(), time.process_time()
        result = coplan.plan(scene, predictor, config)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        for k in STAGES:
            stages[k].append(result.timings.get(k, np.nan))
        iters.append(result.solver.iterations)
        fallbacks += result.solver.fallback_reason is not None
        count = result.candidates.states.shape[0]
    ms = lambda x, q=50: 1e3 * float(np.percentile(np.asarray(x), q))  # noqa: E731
    return dict(C=count, p50=ms(wall), p95=ms(wall, 95), cpu=ms(cpu), stages={k: ms(v) for k, v in stages.items()},
                iters=int(np.median(iters)), fallbacks=fallbacks, calls=calls)


def differentiable_timing(scene, config, calls: int) -> dict:
    import torch

    from coplan.api.differentiable import plan_differentiable

    g = torch.as_tensor(np.random.default_rng(0).normal(size=(25, 2)))
    plan_differentiable(scene, config=config)
    fwd, bwd, layer_fwd, layer_bwd = [], [], [], []
    for _ in range(calls):
        t0 = time.perf_counter()
        diff = plan_differentiable(scene, config=config)
        t1 = time.perf_counter()
        (diff.sd * g).sum().backward()
        t2 = time.perf_counter()
        w = diff.weights.detach().clone().requires_grad_(True)
        out = diff.refine(w, output="sd")
        t3 = time.perf_counter()
        (out * g).sum().backward()
        t4 = time.perf_counter()
        fwd.append(t1 - t0)
        bwd.append(t2 - t1)
        layer_fwd.append(t3 - t2)
        layer_bwd.append(t4 - t3)
    p50 = lambda x: 1e3 * float(np.median(x))  # noqa: E731
    return dict(plan_fwd=p50(fwd), bwd=p50(bwd), layer_fwd=p50(layer_fwd), layer_bwd=p50(layer_bwd),
                total=p50(np.add(fwd, bwd)), solver=diff.solver, stage=1e3 * diff.result.timings["differentiable"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=30, help="timed plan() calls per constant-velocity configuration")
    parser.add_argument("--comtp-calls", type=int, default=5, help="timed plan() calls per Co-MTP configuration")
    parser.add_argument("--seed", type=int, default=3, help="simulation seed")
    parser.add_argument("--scenes", type=int, default=12, help="simulated scenes to choose from")
    parser.add_argument("--agents", type=int, default=30, help="wanted number of other agents in the scene")
    parser.add_argument("--cores", type=int, default=2, help="CPU cores this process may use (sched_setaffinity)")
    # 1 by default: on a 2-core machine shared with other jobs, 2 intra-op threads made Co-MTP's CPU
    # time 7x larger (7.0 s vs 0.65 s per plan at C=31, spin-waiting on the busy core)
    add_threads_option(parser, "--torch-threads")  # --torch-threads: the old spelling
    parser.add_argument("--data", type=Path, default=None, help="an existing simulated TFD dataset to reuse")
    parser.add_argument("--skip-comtp", action="store_true", help="constant velocity only")
    args = parser.parse_args()

    if hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) > args.cores:
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:args.cores])
    threads = set_threads(args.threads)
    import torch

    import coplan
    from coplan.candidates import LatticeConfig
    from coplan.api import CreepConfig, SafetyConfig
    from planners.scoring import ScoringConfig
    from predictors.baselines import ConstantVelocity

    print(f"bench_plan: {platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} of "
          f"{os.cpu_count()} CPU cores, torch {torch.__version__} with {torch.get_num_threads()} threads; "
          f"{load_average()} (start)")
    print(f"  {threads}")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data
        if root is None:
            from coplan.sim.dataset import simulate_dataset

            t0 = time.perf_counter()
            report = simulate_dataset(Path(tmp) / "sim", args.scenes, seed=args.seed)
            root = report.out
            print(f"  simulated {sum(report.scenes.values())} scenes (signalised_4way, seed {args.seed}) in "
                  f"{time.perf_counter() - t0:.1f} s")
        scene, others, name, pool = pick_scene(root, args.agents)
    speed = float(np.hypot(*scene.ego_state[3:5]))
    print(f"  scene {name}: {others} other agents ({scene.fused.num_agents} fused tracks incl. the ego), "
          f"ego at {speed:.1f} m/s; chosen among {pool} samples as the one nearest {args.agents} agents")

    predictors = [("const-vel K=6", ConstantVelocity(num_modes=6), args.calls)]
    if not args.skip_comtp:
        comtp, how = comtp_predictor()
        print(f"  Co-MTP: {how}")
        predictors.append(("Co-MTP small", comtp, args.comtp_calls))
    lattices = [("compact", LatticeConfig.compact()), ("standard", LatticeConfig.standard()),
                ("default", LatticeConfig())]
    print("\n  wall p50/p95 of plan() [ms]; cpu = process CPU time p50; stage columns: p50 of PlanResult.timings [ms]")
    head = "".join(f"{k[:10]:>11s}" for k in STAGES)
    print("  osqp / casadi: warm-started from the previous call's solution (same scene, same route); *-cold: the "
          "warm start is reset before each call\n  (OSQP: zero primal and duals; ipopt: from the reference), "
          "as after a jump to another scene")
    print("  Co-MTP osqp rows: every candidate drafted and the 3 best predicted in full (the default); +full: every "
          "candidate in full; +2stage16: the prior ranks, Co-MTP conditions on the 16 best and the emergency stop")
    print(f"  {'predictor':<14s} {'C':>4s} {'refine':<17s} {'n':>3s} {'p50':>8s} {'p95':>8s} {'cpu':>8s}{head}"
          f" {'iters':>6s} {'fallb':>5s}")
    results = {}
    for pname, predictor, calls in predictors:
        cv = pname == "const-vel K=6"
        for lname, lattice in lattices:
            for refine in ("none", "osqp", "osqp-nolayer", "osqp-cold", "casadi", "casadi-cold"):
                if refine.endswith("cold") and not cv:
                    continue
                if lname == "default" and refine not in ("osqp", "osqp-nolayer"):
                    continue
                for way, extra in ({"": {}} if cv or refine != "osqp" else COMTP_WAYS).items():
                    config = coplan.PlanConfig(lattice=lattice, refine=refine.split("-")[0], **extra)
                    if refine.endswith("nolayer"):
                        config = dataclasses.replace(config, safety=SafetyConfig.off(),
                                                     creep=CreepConfig(enabled=False),
                                                     scoring=ScoringConfig(following=None))
                    r = run_config(scene, predictor, config, calls, cold=refine.endswith("cold"))
                    results[(pname, lname, refine + way)] = r
                    cols = "".join(f"{r['stages'][k]:11.2f}" for k in STAGES)
                    print(f"  {pname:<14s} {r['C']:>4d} {refine + way:<17s} {r['calls']:>3d} {r['p50']:8.1f} "
                          f"{r['p95']:8.1f} {r['cpu']:8.1f}{cols} {r['iters']:>6d} {r['fallbacks']:>5d}", flush=True)
    print(f"  ({load_average()})")

    d = differentiable_timing(scene, coplan.PlanConfig(lattice=LatticeConfig.compact()), max(5, args.calls // 3))
    print(f"\n  differentiable path (const-vel, compact lattice), p50 over {max(5, args.calls // 3)} plans:")
    print(f"    plan_differentiable() forward {d['plan_fwd']:.1f} ms (torch QP stage {d['stage']:.2f} ms) + "
          f"backward {d['bwd']:.2f} ms = {d['total']:.1f} ms")
    print(f"    the layer alone (DifferentiablePlan.refine): forward {d['layer_fwd']:.2f} ms, backward "
          f"{d['layer_bwd']:.2f} ms; solver {d['solver'].status}, {d['solver'].iterations} iterations")

    print("\n  targets (informative, never asserted):")
    rows = [("plan() p50, C=32, osqp, Co-MTP small", ("Co-MTP small", "compact", "osqp"), "p50", 60.0),
            ("plan() p50, C=127, osqp, Co-MTP small", ("Co-MTP small", "standard", "osqp"), "p50", 150.0),
            ("plan() p50, C=127, osqp, Co-MTP small, two-stage 16", ("Co-MTP small", "standard", "osqp+2stage16"),
             "p50", 150.0),
            ("prediction stages p50, default lattice, Co-MTP small", ("Co-MTP small", "default", "osqp"), "predict",
             250.0),
            ("osqp refinement stage p50, C=32, const-vel", ("const-vel K=6", "compact", "osqp"), "refinement", 2.0),
            ("osqp-cold refinement stage p50, C=32, const-vel", ("const-vel K=6", "compact", "osqp-cold"),
             "refinement", 2.0),
            ("casadi refinement stage p50, C=32, const-vel", ("const-vel K=6", "compact", "casadi"), "refinement",
             20.0),
            ("casadi-cold refinement stage p50, C=32, const-vel", ("const-vel K=6", "compact", "casadi-cold"),
             "refinement", 20.0),
            ("scoring stage p50, C=128, const-vel", ("const-vel K=6", "standard", "none"), "scoring", None)]
    for label, key, what, target in rows:
        if key not in results:
            continue
        r = results[key]
        if what == "predict":
            value = r["stages"]["prediction"] + np.nan_to_num(r["stages"]["prediction_best"])
        else:
            value = r["p50"] if what == "p50" else r["stages"][what]
        verdict = "" if target is None else f"target <= {target:g} ms: {'met' if value <= target else 'NOT met'}"
        print(f"    {label:<50s} {value:8.2f} ms  {verdict}")
    if ("Co-MTP small", "compact", "osqp") in results:
        r = results[("Co-MTP small", "compact", "osqp")]
        predict = r["stages"]["prediction"] + np.nan_to_num(r["stages"]["prediction_best"])
        print(f"    of which Co-MTP prediction {predict:.1f} ms (draft {r['stages']['prediction']:.1f}, the best "
              f"{np.nan_to_num(r['stages']['prediction_best']):.1f}); the rest of plan() {r['p50'] - predict:.1f} ms")
        ratio = r["p50"] / results[("const-vel K=6", "compact", "osqp")]["p50"]
        print(f"    plan() C=32 osqp, Co-MTP / constant velocity in this run: {ratio:.1f}x  target <= 5x: "
              f"{'met' if ratio <= 5 else 'NOT met'}")
    print("\n  the safety layer's added time per call (osqp minus osqp-nolayer, wall p50 / p95 [ms]):")
    for pname, _, _ in predictors:
        for lname, _ in lattices:
            on, off = results.get((pname, lname, "osqp")), results.get((pname, lname, "osqp-nolayer"))
            if on and off:
                print(f"    {pname:<14s} {lname:<9s} C={on['C']:>3d}: {on['p50'] - off['p50']:+7.1f} / "
                      f"{on['p95'] - off['p95']:+7.1f}  (safety stage p50 {on['stages']['safety']:.1f} ms)")
    print(f"  ({load_average()} (end))")


if __name__ == "__main__":
    main()
