"""Co-MTP figures: accuracy vs the baselines, ablation, robustness, conditioning, speed.

    python bench/bench_comtp.py accuracy     --ckpt CKPT --heldout D1 D2 D3
    python bench/bench_comtp.py robustness   --ckpt CKPT --heldout D1 D2 D3
    python bench/bench_comtp.py conditioning --ckpt CKPT --heldout D1 D2 D3
    python bench/bench_comtp.py ablation     --train T1 T2 ... --heldout D1 D2 D3 --samples 6000 --out runs/ablation
    python bench/bench_comtp.py ablation     --table runs/ablation.json     # its Markdown table again
    python bench/bench_comtp.py speed        [--ckpt CKPT] --heldout D1

Data: simulated (SUMO through coplan's sensor and V2X models, ``coplan simulate``); the
held-out roots are other seeds than the training roots, every split of them is used.
CKPT defaults to the shipped checkpoint. Protocols: ``devkit-windows`` (the devkit's metric on the
TARGET_AGENT, coplan's sliding 5 Hz windows, 5 s) and ``comtp-paper`` (every predicted agent, 1-5 s,
averaged over types) from ``predictors.metrics``; not the V2X-Seq benchmark's split (``v2x-seq``).
Figures are printed (and written as JSON with ``--json``), never asserted.
"""
from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
import torch

from coplan.cli import add_threads_option, set_threads
from coplan.data.v2x import V2XLinkConfig
from coplan.types import PlanState
from predictors.baselines import ConstantVelocity, ConstantVelocityLane
from predictors.base import predicted_agents
from predictors.comtp import CoMTPConfig, load_pretrained
from predictors.comtp.training import TrainConfig, batch_inputs, evaluate_model, format_report, spaced_subset, train
from predictors.data import SampleSet
from predictors.metrics import evaluate_predictor

HELDOUT_SPLITS = ("train", "val")
PROTOCOLS = ("devkit-windows", "comtp-paper")


def _short(r: dict) -> str:
    return f"minADE {r['minADE']:.3f}  minFDE {r['minFDE']:.3f}  MR {r['MR']:.3f}  (n={r['count']})"


class _View:
    """Items ``items`` of a SampleSet (``len``, ``[i]``, ``key(i)``, ``dropped``)."""

    def __init__(self, full, items):
        self.full, self.items = full, list(items)
        self.dropped = getattr(full, "dropped", 0)

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.full[self.items[i]]

    def key(self, i):
        return self.full.key(self.items[i])


def _heldout(args, link=None) -> _View:
    """The held-out samples (every split), at most ``--max-samples`` evenly spaced ones."""
    full = SampleSet(args.heldout, HELDOUT_SPLITS, link=link, seed=args.seed, limit=args.limit, workers=args.workers)
    n = args.max_samples
    items = range(len(full)) if n is None or n >= len(full) else np.linspace(0, len(full) - 1, n).round().astype(int)
    data = _View(full, items)
    print(f"held-out: {len(data)} of {len(full)} samples, {full.num_fragments} fragments from "
          f"{len(args.heldout)} root(s)" + (f", V2X {link}" if link else "")
          + (f", {full.dropped} without delayed intentions left out" if full.dropped else ""))
    return data


def _predictor(args):
    return load_pretrained(path=args.ckpt)


# ------------------------------------------------------------------ sections
def accuracy(args) -> dict:
    data = _heldout(args)
    predictor = _predictor(args)
    # Full Co-MTP: the ego's plan (the quintic fit of its true future, as the training-time plan)
    # and the infrastructure's intentions of the others.
    out = {"comtp": evaluate_model(predictor, data, protocols=PROTOCOLS, plans=True, progress=False)}
    print(format_report(out["comtp"], f"Co-MTP {predictor.config.variant}, ego plan + intentions (simulated held-out)"))
    for name, base in (("cv", ConstantVelocity(6)), ("cv_lane", ConstantVelocityLane(6))):
        out[name] = {p: evaluate_predictor(base, data, p) for p in PROTOCOLS}
        print(format_report(out[name], name))
    for p in PROTOCOLS:
        gain = 1.0 - out["comtp"][p]["minFDE"] / out["cv"][p]["minFDE"]
        print(f"[{p}] Co-MTP minFDE {out['comtp'][p]['minFDE']:.3f} m vs CV {out['cv'][p]['minFDE']:.3f} m: "
              f"{100 * gain:.1f} % lower (target >= 40 %)")
        out[f"gain_{p}"] = gain
    # Input ablation of the one model (trained with input dropout): the same weights with inputs
    # withheld. devkit-windows only: under comtp-paper every agent is scored, so no intention is an input.
    rows = {"history only (no plan, no intentions)": dict(plans=False, others="none"),
            "+ ego plan": dict(plans=True, others="none"),
            "+ intentions": dict(plans=False, others="intentions_only")}
    out["inputs"] = {}
    print("input ablation of the shipped model (same weights, inputs withheld), devkit-windows protocol:")
    for name, kw in rows.items():
        r = evaluate_model(predictor, data, protocols=("devkit-windows",), progress=False, **kw)["devkit-windows"]
        out["inputs"][name] = r
        print(f"  {name:<40} {_short(r)}")
    print(f"  {'+ both (full)':<40} {_short(out['comtp']['devkit-windows'])}")
    return out


def robustness(args) -> dict:
    """0.2 m noise and 0.5 s delay on what the infrastructure shares, each against the clean
    run on exactly the same samples (a perturbation changes fusion, and the delay leaves out
    the first 0.5 s of current frames, so the sample sets differ from the clean one)."""
    predictor = _predictor(args)
    clean_full = SampleSet(args.heldout, HELDOUT_SPLITS, limit=args.limit, workers=args.workers)
    out = {}
    for name, link in (("noise 0.2 m", V2XLinkConfig(position_noise=0.2)), ("delay 0.5 s", V2XLinkConfig(delay=0.5))):
        data = _heldout(args, link)
        reference = _matching(clean_full, data)  # the clean samples of the perturbed set's keys
        data = _matching(data, reference)  # and the perturbed samples that also exist clean
        r = evaluate_model(predictor, data, protocols=PROTOCOLS, plans=True, progress=False)
        c = evaluate_model(predictor, reference, protocols=PROTOCOLS, plans=True, progress=False)
        out[name] = {"perturbed": r, "clean": c, "samples": len(data), "matched": len(reference)}
        print(f"  {name}: {len(data)} samples present both perturbed and clean")
        print(f"    clean      devkit-windows {_short(c['devkit-windows'])} | comtp-paper {_short(c['comtp-paper'])}")
        print(f"    perturbed  devkit-windows {_short(r['devkit-windows'])} | comtp-paper {_short(r['comtp-paper'])}")
        for p in PROTOCOLS:
            cost = r[p]["minADE"] / c[p]["minADE"] - 1
            out[name][f"minADE_cost_{p}"] = cost
            print(f"    [{p}] minADE cost {100 * cost:+.1f} % (target <= +10 %)")
    return out


def _matching(full, ref) -> _View:
    """The samples of ``full`` whose (root, scene, frame) also appear in ``ref``."""
    want = {ref.key(i) for i in range(len(ref))}
    return _View(full, [i for i in range(len(full)) if full.key(i) in want])


def _conflict_ids(root: Path) -> set[str]:
    meta = json.loads((Path(root) / "simulation.json").read_text())
    return {s["id"] for run in meta["runs"] for s in run["scenes"] if s.get("target_conflicts")}


def _yield_plan(plan: np.ndarray, decel: float = 3.0, dt: float = 0.2) -> np.ndarray:
    """The same path as ``plan`` [F,6] driven with a constant-deceleration stop (yielding)."""
    xy = plan[:, :2]
    v0 = float(plan[0, PlanState.SPEED])
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s_path = np.concatenate([[0.0], np.cumsum(seg)])
    t = dt * np.arange(1, len(plan) + 1)
    t_stop = v0 / decel
    s = np.where(t < t_stop, v0 * t - 0.5 * decel * t ** 2, 0.5 * v0 ** 2 / decel)
    s = np.minimum(s, s_path[-1])
    out = plan.copy()
    out[:, PlanState.X] = np.interp(s, s_path, xy[:, 0])
    out[:, PlanState.Y] = np.interp(s, s_path, xy[:, 1])
    out[:, PlanState.SPEED] = np.maximum(v0 - decel * t, 0.0)
    out[:, PlanState.ACCEL] = np.where(t < t_stop, -decel, 0.0)
    return out


def conditioning(args) -> dict:
    predictor = _predictor(args)
    data = _heldout(args)
    conflicts = {(str(r), sid) for r in args.heldout for sid in _conflict_ids(r)}
    idx = [i for i in range(len(data)) if data.key(i)[:2] in conflicts]
    sub = _View(data, idx)
    print(f"conflict scenes (the TARGET_AGENT's path conflicts with the AV's, from simulation.json): "
          f"{len(idx)} samples")
    out = {}
    for name, plans in (("no plan", False), ("true ego plan", True)):
        r = evaluate_model(predictor, sub, protocols=("devkit-windows",), plans=plans,
                           progress=False)["devkit-windows"]
        out[name] = r
        print(f"  {name:<14} devkit-windows (TARGET_AGENT) {_short(r)}")
    print(f"  conditioning on the true plan changes minFDE by "
          f"{out['true ego plan']['minFDE'] - out['no plan']['minFDE']:+.3f} m")
    # Yield vs go: the same scene, two candidates in one call; how far the target's prediction moves.
    shifts, fde_shift, placebo = [], [], []
    for i in range(0, len(sub), max(1, len(sub) // 300)):
        sample = sub[i]
        go = sample.ego_plan.states
        if go[0, PlanState.SPEED] < 2.0:  # a standing ego has no "go vs yield" difference to make
            continue
        plans = np.stack([go, _yield_plan(go), go])
        pred = predictor.predict(sample.scene, plans)
        row = list(pred.agent_ids).index(sample.scene.fused.ids[sample.scene.target_indices[0]])
        mean = np.einsum("ck,ckfd->cfd", pred.probabilities[:, row], pred.trajectories[:, row])  # [3,F,2]
        shifts.append(float(np.linalg.norm(mean[0] - mean[1], axis=-1).mean()))
        fde_shift.append(float(np.linalg.norm(mean[0, -1] - mean[1, -1])))
        placebo.append(float(np.abs(mean[0] - mean[2]).max()))
    shifts, fde_shift = np.asarray(shifts), np.asarray(fde_shift)
    out["yield_vs_go"] = {"samples": int(shifts.size), "mean_shift": float(shifts.mean()),
                          "median_shift": float(np.median(shifts)), "p90_shift": float(np.percentile(shifts, 90)),
                          "final_shift_mean": float(fde_shift.mean()), "share_over_0.5m": float((shifts > 0.5).mean()),
                          "placebo_max": float(max(placebo))}
    y = out["yield_vs_go"]
    print(f"  yield vs go ({y['samples']} moving-ego conflict samples): the TARGET_AGENT's probability-weighted "
          f"mean prediction moves {y['mean_shift']:.3f} m on average over 5 s (median {y['median_shift']:.3f}, "
          f"p90 {y['p90_shift']:.3f}; at 5 s {y['final_shift_mean']:.3f} m); {100 * y['share_over_0.5m']:.1f} % "
          f"of samples move > 0.5 m; placebo (same plan twice) max {y['placebo_max']:.2e} m")
    return out


def ablation(args) -> dict:
    from predictors.comtp.config import VARIANTS

    train_all = SampleSet(args.train, "train", workers=args.workers)
    subset = spaced_subset(train_all, args.samples)
    data = _heldout(args)
    print(f"ablation: every variant trained from scratch on the same {len(subset)} training samples "
          f"(1 epoch, batch 16, seed {args.seed}), evaluated on the held-out set")
    out = {}
    names = args.variants or list(VARIANTS)
    for name in names:
        cfg = CoMTPConfig.variant(name)
        run = Path(args.out) / name
        tc = TrainConfig(epochs=1, warmup_steps=min(100, len(subset) // 64), seed=args.seed, threads=args.threads,
                         val_samples=None)
        t0 = time.perf_counter()
        path = run / "last.pt"
        if path.exists():
            model = load_pretrained(path=path).model
        else:
            model = train(cfg, subset, None, tc, out_dir=run, progress=False).model
        seconds = time.perf_counter() - t0
        r = evaluate_model(model, data, protocols=PROTOCOLS, progress=False)
        out[name] = {"all": r, "train_seconds": seconds}
        print(f"  {name:<18} devkit-windows {_short(r['devkit-windows'])} | comtp-paper {_short(r['comtp-paper'])} "
              f"[{seconds / 60:.1f} min]", flush=True)
        if cfg.agent_view.value != "fused":  # agents its view never saw are predicted from the fused pose
            r_obs = evaluate_model(model, data, protocols=PROTOCOLS, progress=False, observed_only=True)
            out[name]["observed"] = r_obs
            print(f"  {'  (seen agents only)':<18} devkit-windows {_short(r_obs['devkit-windows'])} | comtp-paper "
                  f"{_short(r_obs['comtp-paper'])}", flush=True)
    for name, base in (("cv", ConstantVelocity(6)), ("cv_lane", ConstantVelocityLane(6))):
        out[name] = {"all": {p: evaluate_predictor(base, data, p) for p in PROTOCOLS}}
        print(f"  {name:<18} devkit-windows {_short(out[name]['all']['devkit-windows'])} | comtp-paper "
              f"{_short(out[name]['all']['comtp-paper'])}")
    out["setup"] = {"train_samples": len(subset), "heldout_samples": len(data), "seed": args.seed,
                    "config": {n: CoMTPConfig.variant(n).to_dict() for n in names}}
    print(ablation_table(out))
    return out


def ablation_table(result: dict) -> str:
    """The ablation result (``ablation`` / its ``--json``) as the Markdown table of the docs.

    A JSON written before the rename keys the devkit-windows figures ``"devkit"``; they are read as such.
    """
    rows = ["| variant | devkit-windows minADE | devkit-windows minFDE | devkit-windows MR | comtp-paper minADE "
            "| comtp-paper minFDE | comtp-paper MR | train [min] |", "|---|---|---|---|---|---|---|---|"]
    for name, r in result.items():
        if name == "setup":
            continue
        minutes = f"{r['train_seconds'] / 60:.1f}" if "train_seconds" in r else "-"
        for label, key in ((name, "all"), (f"{name} (agents its view saw)", "observed")):
            if key in r:
                d, c = r[key].get("devkit-windows", r[key].get("devkit")), r[key]["comtp-paper"]
                rows.append(f"| {label} | {d['minADE']:.3f} | {d['minFDE']:.3f} | {d['MR']:.3f} | {c['minADE']:.3f} "
                            f"| {c['minFDE']:.3f} | {c['MR']:.3f} | {minutes if key == 'all' else ''} |")
    return "\n".join(rows)


def speed(args) -> dict:
    threads = torch.get_num_threads()
    data = SampleSet(args.heldout, HELDOUT_SPLITS, limit=args.limit or 6)
    counts = np.array([len(predicted_agents(data[i].scene)) for i in range(len(data))])
    pick = int(np.argmin(np.abs(counts - 30)))
    sample = data[pick]
    predictor = _predictor(args)
    print(f"torch threads {threads}; scene {sample.scene.scene_id} with {counts[pick]} predicted agents")
    out = {"agents": int(counts[pick]), "threads": threads}
    print(f"  plan_fusion={predictor.config.plan_fusion!r}")
    go = sample.ego_plan.states

    def timed(fn) -> np.ndarray:
        times = []
        for _ in range(args.repeats + 1):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return 1000 * np.asarray(times[1:])  # the first call warms up

    # A fresh Scene object per call, so the predictor's last-scene encoding is not reused.
    import dataclasses as _dc

    def fresh():
        return _dc.replace(sample.scene)

    shared_ms = timed(lambda: predictor.encode_shared(fresh()))
    shared = predictor.encode_shared(sample.scene)
    out["encode_shared"] = {"p50_ms": float(np.median(shared_ms)), "p95_ms": float(np.percentile(shared_ms, 95))}
    print(f"  shared part (graph, encoders, candidate-independent fusion), once per scene: "
          f"p50 {np.median(shared_ms):.1f} ms")
    # The planner's path: the draft of every candidate (no refinement CNN), then the 3 best in full.
    decode_draft = {}
    for kind in ("draft", "full"):
        for c in (1, 8, 32, 64, 127, 241):
            plans = np.repeat(go[None], c, axis=0)
            call = predictor.predict_draft if kind == "draft" else predictor.predict
            total = timed(lambda: call(fresh(), plans))
            decode = timed(lambda: predictor.decode_conditioned(shared, plans, refine=kind == "full"))
            if kind == "draft":
                decode_draft[c] = float(np.median(decode))
            out[f"C{c}_{kind}"] = {"p50_ms": float(np.median(total)), "p95_ms": float(np.percentile(total, 95)),
                                   "decode_p50_ms": float(np.median(decode))}
            print(f"  conditioned prediction C={c:<3} {kind:<5}: p50 {np.median(total):7.1f} ms, p95 "
                  f"{np.percentile(total, 95):7.1f} ms (of which per-candidate decoding p50 {np.median(decode):7.1f} ms)")
    best3 = np.repeat(go[None], 3, axis=0)
    planner = timed(lambda: (lambda sc: (predictor.predict_draft(sc, np.repeat(go[None], 32, axis=0)),
                                         predictor.predict(sc, best3)))(fresh()))
    out["planner_C32"] = {"p50_ms": float(np.median(planner)), "p95_ms": float(np.percentile(planner, 95))}
    print(f"  the planner's conditioned prediction at C=32 (draft of 32, then the 3 best in full): p50 "
          f"{np.median(planner):.1f} ms, p95 {np.percentile(planner, 95):.1f} ms")
    exponent = float(np.log(decode_draft[127] / decode_draft[32]) / np.log(127 / 32))
    out["draft_decode_exponent_32_127"] = exponent
    print(f"  draft decoding time ~ C^{exponent:.2f} between C=32 and C=127")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    out["peak_rss_mib_inference"] = peak
    print(f"  peak resident memory of this process after inference: {peak:.0f} MiB")
    # Training throughput: small config, batch 16, forward + backward + AdamW step.
    cfg = predictor.config
    model = type(predictor.model)(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    from predictors.comtp.loss import comtp_loss

    train_set = SampleSet(args.heldout, HELDOUT_SPLITS, limit=args.limit or 6)
    n, t = 0, None
    for step in range(args.repeats + 2):
        batch = [train_set[(16 * step + j) % len(train_set)] for j in range(16)]
        if step == 2:
            t = time.perf_counter()
        graph, targets = batch_inputs(batch, cfg, rng=np.random.default_rng(step))
        loss = comtp_loss(model(graph), targets, cfg)
        opt.zero_grad()
        loss.total.backward()
        opt.step()
        n += 16 if step >= 2 else 0
    rate = n / (time.perf_counter() - t)
    out["train_samples_per_s"] = rate
    print(f"  training (small, batch 16, graph build included): {rate:.1f} samples/s with {threads} thread(s)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["peak_rss_mib_training"] = peak
    print(f"  peak resident memory after training steps: {peak:.0f} MiB")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("section", choices=("accuracy", "robustness", "conditioning", "ablation", "speed"))
    parser.add_argument("--ckpt", default=None, help="checkpoint (default: the shipped one)")
    parser.add_argument("--heldout", nargs="+", help="held-out TFD roots (every split used)")
    parser.add_argument("--table", default=None, metavar="JSON",
                        help="ablation: only print the Markdown table of an earlier run's --json")
    parser.add_argument("--train", nargs="+", help="training roots (ablation)")
    parser.add_argument("--samples", type=int, default=6000, help="ablation: training samples per variant")
    parser.add_argument("--variants", nargs="*", default=None)
    parser.add_argument("--out", default="runs/ablation")
    parser.add_argument("--limit", type=int, default=None, help="fragments per root and split")
    parser.add_argument("--max-samples", type=int, default=None, help="at most this many held-out samples (spaced)")
    parser.add_argument("--seed", type=int, default=0)
    add_threads_option(parser)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    print(set_threads(args.threads))
    if args.table:
        print(ablation_table(json.loads(Path(args.table).read_text())))
        return
    if not args.heldout:
        parser.error("--heldout is required")
    t0 = time.perf_counter()
    result = globals()[args.section](args)
    print(f"[{args.section}: {time.perf_counter() - t0:.0f} s]")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=float))


if __name__ == "__main__":
    main()
