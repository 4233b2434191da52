"""The ``coplan`` command.

    coplan data inspect ROOT [--split S ...] [--maps DIR] [--strict] [--no-cooperative] [--json] [--limit N]
    coplan data preprocess ROOT --split train [--workers N] [--cache DIR] [--maps DIR] [--strict] [--limit N]
    coplan simulate --scenes N --out DIR [--seed S] [--net NAME|PATH] [--workers N] [--render K]
    coplan render ROOT SCENE [--split S] [--out FILE.gif] [--no-progress]
    coplan demo [--out demo.png] [--predictor comtp|cv] [--no-progress]
    coplan benchmark closed-loop --scenarios N [--seed S] [--workers W] [--out DIR] [--rows a,b,...] [--delays 0,0.5]
                                 [--safety on|off|both|default] [--categories ...] [--render DIR] [--readme README]
    coplan benchmark closed-loop --from-json closed_loop.json [--readme README.md]

Commands that run torch (train, evaluate, demo, benchmark) take ``--threads N``: torch intra-op
threads per process, default 1 (``set_threads``). ``coplan --version`` prints the version.
Exit status: 0 on success, 2 on bad input (the message names the file, line and field).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from coplan import __version__
from coplan.errors import ConfigError, CoplanError, LayoutError

log = logging.getLogger("coplan")

THREADS_HELP = ("torch intra-op threads per process (default 1; also OMP_NUM_THREADS for the processes it starts, "
                "and OMP_WAIT_POLICY=PASSIVE, unless already set): more threads spin-wait when the machine is busy")


def _thread_count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected an int >= 1, got {text!r}")
    return n


def add_threads_option(parser: argparse.ArgumentParser, *aliases: str) -> None:
    """Add ``--threads N`` (default 1, ``THREADS_HELP``) to a command's, bench's or example's parser;
    apply the parsed value with ``set_threads``."""
    parser.add_argument("--threads", *aliases, type=_thread_count, default=1, metavar="N", help=THREADS_HELP)


def set_threads(n: int) -> str:
    """Run torch with ``n`` intra-op threads in this process and in the processes it starts.

    Sets ``OMP_NUM_THREADS=n`` and ``OMP_WAIT_POLICY=PASSIVE`` in ``os.environ`` unless they are
    set already (child processes inherit them; this process's OpenMP reads them only if torch is
    not imported yet), then ``torch.set_num_threads(n)``. Why: with 2 threads on a 2-core machine
    with another busy process, OpenMP spin-waiting made Co-MTP prediction 8-10x slower than with
    one (``bench/bench_threads.py``). Returns ``threads_report()``.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"threads: expected an int >= 1, got {n!r}")
    os.environ.setdefault("OMP_NUM_THREADS", str(n))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(n)
    return threads_report()


def threads_report() -> str:
    """A line to print next to timings: torch's thread count, the OpenMP variables, the load average."""
    import torch

    load = " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    env = ", ".join(f"{k}={os.environ.get(k, 'unset')}" for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY"))
    return f"torch intra-op threads {torch.get_num_threads()} ({env}); load average {load} on {os.cpu_count()} CPUs"


def _cmd_data_inspect(args: argparse.Namespace) -> int:
    from coplan.data.inspect import format_summary, inspect_dataset

    import time

    start = time.perf_counter()
    summary = inspect_dataset(args.root, splits=args.split, limit=args.limit, maps=args.maps, strict=args.strict,
                              against_cooperative=not args.no_cooperative, progress=not args.no_progress)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(format_summary(summary))
    splits = summary["splits"].values()
    print(f"\ninspected {sum(s['scenes'] for s in splits)} scenes ({sum(len(s['bad_scenes']) for s in splits)} bad, "
          f"{sum(len(s['corrupt_scenes']) for s in splits)} corrupt) -> {sum(s['samples'] for s in splits)} samples "
          f"in {time.perf_counter() - start:.1f} s")
    return 0


def _cmd_data_preprocess(args: argparse.Namespace) -> int:
    from coplan.data.cache import preprocess

    report = preprocess(args.root, args.split, cache_dir=args.cache, workers=args.workers,
                        progress=not args.no_progress, limit=args.limit, maps=args.maps, strict=args.strict)
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
        return 0
    rate = report.scenes / report.seconds if report.seconds > 0 else float("inf")
    print(f"{report.split}: {report.scenes} scenes -> {report.samples} samples in {report.seconds:.2f} s "
          f"({rate:.1f} scenes/s) into {report.cache_dir}")
    print(f"  built {report.built}, reused {report.reused}, rebuilt stale {report.rebuilt_stale}, "
          f"rebuilt partial {report.rebuilt_partial}, bad {len(report.bad_scenes)}")
    for bad in report.bad_scenes:
        print(f"    bad scene {bad['scene']}: {bad['kind']}: {bad['message']}")
    if report.skipped_samples:
        print("  skipped samples: " + ", ".join(f"{k}={v}" for k, v in sorted(report.skipped_samples.items())))
    print(f"  corrupt scenes: {len(report.corrupt_scenes)}")
    for sid, reasons in report.corrupt_scenes:
        print(f"    {sid}: {reasons}")
    return 0


def simulate_scenes_per_run(scenes: int, most: int, val_fraction: float) -> int:
    """Scenes per SUMO run for ``coplan simulate --scenes N`` without ``--scenes-per-run``.

    The simulator splits by run: every k-th run (k = round(1 / val_fraction), 5 by default) is
    the val split, the rest train (``coplan.sim.dataset``), so validation scenes come from other
    seeds. With ``most`` (12) scenes per run, fewer than 5 x 12 scenes would all be train; so
    runs get fewer scenes, at least 1, until there are k runs: ``min(most, max(1, N // k))``.
    N = 10 gives 5 runs of 2 scenes (8 train, 2 val); N >= 60 keeps 12 per run. Below k scenes
    there is no val split (the command says so).
    """
    if val_fraction <= 0:
        return most
    k = max(2, int(round(1.0 / val_fraction)))
    return min(most, max(1, scenes // k))


def _cmd_simulate(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from coplan.data.v2x import V2XLinkConfig
    from coplan.sim.dataset import SimDatasetConfig, simulate_dataset

    config = SimDatasetConfig(net=args.net, link=V2XLinkConfig(delay=args.delay, position_noise=args.v2x_noise,
                                                               packet_loss=args.packet_loss))
    config = dataclasses.replace(config, scenes_per_run=args.scenes_per_run or
                                 simulate_scenes_per_run(args.scenes, config.scenes_per_run, config.val_fraction))
    report = simulate_dataset(args.out, args.scenes, seed=args.seed, config=config, workers=args.workers,
                              progress=not args.no_progress)
    total = sum(report.scenes.values())
    if total and not report.scenes.get("val"):
        print(f"note: no val split ({report.runs} SUMO run(s); every {round(1 / config.val_fraction)}th run is "
              f"validation): coplan evaluate needs --split train here, or simulate more scenes")
    speeds, accels = np.asarray(report.speeds), np.asarray(report.accels)
    print(f"wrote {total} scenes ({', '.join(f'{k} {v}' for k, v in sorted(report.scenes.items()))}) from "
          f"{report.runs} SUMO runs to {report.out} in {report.seconds:.1f} s "
          f"({total / report.seconds:.2f} scenes/s with {args.workers} worker(s))")
    if total:
        agents = np.asarray(report.agents_per_scene)
        print(f"  agents per scene (ground truth): mean {agents.mean():.1f}, min {agents.min()}, max {agents.max()}")
        print(f"  speed [m/s]: mean {speeds.mean():.2f}, p50 {np.median(speeds):.2f}, p95 "
              f"{np.percentile(speeds, 95):.2f}; accel [m/s^2]: p5 {np.percentile(accels, 5):.2f}, "
              f"p95 {np.percentile(accels, 95):.2f}")
        print(f"  scenes whose target's path conflicts with the AV's: {report.target_conflicts} of {total}; "
              f"collisions reported by SUMO: {report.collisions}")
    if args.render:
        from coplan.data import TFDDataset
        from coplan.data.mapfeatures import segment_map
        from coplan.viz import render_fragment

        ds = TFDDataset(args.out)
        for split in ds.splits:
            for sid in ds.scene_ids(split)[: args.render]:
                fragment = ds.load(sid, split)
                path = render_fragment(fragment, segment_map(ds.hdmap(fragment.intersect_id)),
                                       report.out / "renders" / f"{split}-{sid}.gif")
                print(f"  rendered {path}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from pathlib import Path

    from coplan.data import TFDDataset
    from coplan.data.mapfeatures import segment_map
    from coplan.viz import render_fragment

    import time

    start = time.perf_counter()
    ds = TFDDataset(args.root)
    split = args.split or next((s for s in ds.splits if args.scene in ds.scene_ids(s, require_infrastructure=False)),
                               None)
    if split is None or args.scene not in ds.scene_ids(split, require_infrastructure=False):
        raise LayoutError(f"no scene {args.scene!r} in {args.root} ({'split ' + split if split else 'any split'}); "
                          f"it has {_scene_id_hint(ds, [split] if split else ds.splits)}")
    fragment = ds.load(args.scene, split)
    out = Path(args.out or f"{args.scene}.gif")
    render_fragment(fragment, segment_map(ds.hdmap(fragment.intersect_id)), out, stride=args.stride,
                    progress=not args.no_progress)
    print(f"wrote {out}: scene {args.scene} ({split}), {len(fragment.vehicle)} vehicle and "
          f"{len(fragment.infrastructure)} infrastructure rows, in {time.perf_counter() - start:.1f} s")
    return 0


def _scene_id_hint(ds, splits, shown: int = 5) -> str:
    """'train: 12 scenes (10001, 10002, ... 10012); val: 3 scenes (...)' for an error message."""
    parts = []
    for split in splits:
        ids = ds.scene_ids(split, require_infrastructure=False)
        head = ", ".join(ids[:shown]) + (f", ... {ids[-1]}" if len(ids) > shown else "")
        parts.append(f"{split}: {len(ids)} scene(s) ({head})")
    return "; ".join(parts) or "no splits"


def _model_config(preset: str, variant: str):
    from predictors.comtp import CoMTPConfig

    if preset not in ("small", "paper"):
        raise CoplanError(f"--config must be 'small' or 'paper', got {preset!r}")
    return CoMTPConfig.variant(variant, base=preset)


def _cmd_train(args: argparse.Namespace) -> int:
    from predictors.comtp.training import TrainConfig, format_report, train
    from predictors.data import SampleSet

    config = _model_config(args.config, args.variant)
    tc = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                     warmup_steps=args.warmup_steps, grad_clip=args.grad_clip, seed=args.seed,
                     drop_plan=args.drop_plan, drop_others=args.drop_others, num_workers=args.loader_workers,
                     max_minutes=args.max_minutes, max_steps=args.max_steps, val_samples=args.val_samples,
                     threads=args.threads)
    train_set = SampleSet(args.data, "train", workers=args.workers, cache_dir=args.cache, progress=not args.no_progress)
    val_set = SampleSet(args.data, "val", workers=args.workers, cache_dir=args.cache, progress=not args.no_progress)
    print(f"Co-MTP {args.config}/{config.variant}: {len(train_set)} training samples ({train_set.num_fragments} "
          f"fragments), {len(val_set)} validation samples, from {len(args.data)} root(s)")
    meta = {"data": [str(d) for d in args.data], "train_samples": len(train_set), "val_samples": len(val_set),
            "command": " ".join(sys.argv)}
    result = train(config, train_set, val_set, tc, out_dir=args.out, resume=args.resume,
                   progress=not args.no_progress, meta=meta)
    if int(os.environ.get("RANK", "0")) != 0:  # torchrun: rank 0 reports
        return 0
    state = "stopped by --max-minutes/--max-steps (continue with --resume OUT/last.pt)" if result.stopped_early \
        else "finished"
    print(f"{state}: last {result.last_path}, best {result.best_path}")
    if result.history and "val_minFDE" in result.history[-1]:
        last = result.history[-1]
        print(format_report({"devkit-windows": {"samples": last["val_samples"], "count": last["val_count"],
                                                "minADE": last["val_minADE"], "minFDE": last["val_minFDE"],
                                                "MR": last["val_MR"]}}, "validation:"))
    return 0


def _check_data_splits(roots, splits) -> None:
    """Every ``--data`` root has the V2X-Seq layout and every split asked for; else a
    ``LayoutError`` saying which splits each root has (before any preprocessing)."""
    from coplan.data import TFDDataset

    for root in roots:
        ds = TFDDataset(root)
        missing = [s for s in splits if s not in ds.splits]
        if missing:
            have = ", ".join(ds.splits) or "none"
            raise LayoutError(f"--data {root}: no {'/'.join(missing)} split; it has {have} "
                              f"(choose with --split {ds.splits[0] if ds.splits else 'train'}; "
                              f"`coplan simulate` writes val only from 5 scenes on)")


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from predictors.baselines import ConstantVelocity
    from predictors.comtp.checkpoint import load_pretrained
    from predictors.comtp.training import evaluate_model, format_report
    from predictors.data import SampleSet
    from predictors.metrics import PROTOCOLS, check_protocol, evaluate_predictor

    from coplan.data.v2x import V2XLinkConfig
    from coplan.errors import ConfigError

    # "both" keeps its old meaning (the two window protocols); "all" adds the V2X-Seq benchmark.
    protocols = {"both": ("devkit-windows", "comtp-paper"), "all": PROTOCOLS}.get(args.protocol, (args.protocol,))
    try:
        for p in protocols:
            check_protocol(p)  # "devkit" (renamed "devkit-windows") is refused here, by name
    except ConfigError as exc:
        raise ConfigError(f"--protocol: {exc}; or both (devkit-windows and comtp-paper) or all") from None
    splits = ("train", "val") if "all" in (args.split or []) else tuple(dict.fromkeys(args.split or ["val"]))
    _check_data_splits(args.data, splits)
    # Every input is checked before the long preprocessing: the checkpoints load now.
    predictor = infra = None
    if args.ckpt != "cv":
        predictor = load_pretrained(path=None if args.ckpt == "pretrained" else args.ckpt)
        if args.others_future == "infra_model":
            infra = load_pretrained("infra_only", path=args.infra_ckpt)
            if infra.config.variant != "infra_only":
                raise CoplanError(f"--infra-ckpt {args.infra_ckpt}: variant {infra.config.variant!r}, "
                                  f"expected 'infra_only'")
    link = None
    if args.noise or args.delay:
        link = V2XLinkConfig(delay=args.delay, position_noise=args.noise)
    data = SampleSet(args.data, splits, workers=args.workers, link=link, seed=args.seed,
                     limit=args.limit, cache_dir=args.cache, progress=not args.no_progress)
    if not len(data):
        raise CoplanError(f"no usable {'+'.join(splits)} samples under {args.data}")
    perturbed = f" (V2X delay {args.delay:g} s, noise {args.noise:g} m" + \
        (f"; {data.dropped} samples without delayed intentions left out)" if data.dropped else ")") if link else ""
    print(f"{len(data)} {'+'.join(splits)} samples ({data.num_fragments} scenes) from {len(args.data)} "
          f"root(s){perturbed}")
    if args.ckpt == "cv":
        report = {p: evaluate_predictor(ConstantVelocity(6), data, p) for p in protocols}
        title = "constant velocity"
    else:
        others = args.others_future
        if others == "infra_model":
            from predictors.comtp.predictor import InfraModelSource

            others = InfraModelSource(infra)
        report = evaluate_model(predictor, data, protocols=protocols, batch_size=args.batch_size,
                                others=others, plans=args.condition, progress=not args.no_progress)
        title = f"Co-MTP {predictor.config.variant} ({args.ckpt}; others' future: {args.others_future})"
    print(format_report(report, title))
    if args.json:
        from pathlib import Path

        Path(args.json).write_text(json.dumps(report, indent=1, default=float))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    import numpy as np

    from coplan.api.demo import run_demo
    from coplan.api.report import format_score_table, scene_truth_metrics
    from predictors.named import predictor_label
    from coplan.resources import demo_manifest
    from coplan.types import Tag
    from coplan.viz import hidden_from_vehicle, plot_plan_panels, save_figure

    from tqdm import tqdm

    t0 = time.perf_counter()
    bar = tqdm(total=4, desc="demo", unit="stage", disable=args.no_progress, mininterval=0)

    def stage(name: str) -> None:
        if bar.n or name != "load predictor":
            bar.update(1)
        bar.set_postfix_str(name)

    scene, result, predictor, seconds = run_demo(args.predictor, fresh_weights=args.fresh_weights, on_stage=stage)
    stage("draw")
    m = demo_manifest()
    sim = m.get("simulation", {})
    hidden = hidden_from_vehicle(scene)
    e, f = scene.ego_index, scene.fused
    n_veh = int((scene.vehicle.valid[:, -1] & (scene.vehicle.tags != Tag.AV)).sum())
    n_inf = int(scene.infrastructure.valid[:, -1].sum())
    target = scene.target_indices[0] if len(scene.target_indices) else None
    print(f"coplan demo: scene {scene.scene_id} (bundled, simulated {sim.get('net', '?')} seed {sim.get('seed', '?')}), "
          f"predictor {predictor_label(predictor)}")
    print(f"  ego at ({f.xy[e, -1, 0]:.1f}, {f.xy[e, -1, 1]:.1f}) m, {f.speed[e, -1]:.1f} m/s; {f.num_agents - 1} others "
          f"fused: the vehicle sees {n_veh}, the infrastructure {n_inf}, hidden from the vehicle {len(hidden)} "
          f"({', '.join(f.ids[hidden])})")
    if target is not None:
        print(f"  target {f.ids[target]}: {'hidden from the vehicle, seen by the infrastructure' if target in hidden else 'seen by the vehicle'}; "
              f"intentions shared for {0 if scene.infra_prediction is None else len(scene.infra_prediction.agent_ids)} agents")
    c = result.chosen_index
    print(f"\n{len(result.total)} candidates; the {min(args.top, len(result.total))} best by total score and the chosen one (*):")
    print(format_score_table(result, args.top))
    sol = result.solver
    traj = result.trajectory.states
    print(f"\nchosen candidate {c}: total {result.total[c]:.3f}; "
          + ", ".join(f"{n} {v:.3f}" for n, v in zip(result.metric_names, result.scores[c])))
    print(f"  refinement: {sol.solver} {sol.status} ({sol.iterations} iterations)"
          + (f"; fallback: {sol.fallback_reason}" if sol.fallback_reason else ""))
    truth = scene_truth_metrics(scene, result.trajectory) if scene.future is not None else None
    print(f"  plan: {np.linalg.norm(np.diff(np.vstack([f.xy[e, -1][None], traj[:, :2]]), axis=0), axis=1).sum():.1f} m "
          f"in {traj.shape[0] * result.trajectory.dt:.1f} s, end speed {traj[-1, 3]:.1f} m/s, accel "
          f"{traj[:, 4].min():.2f}..{traj[:, 4].max():.2f} m/s^2")
    if truth is not None:
        print(f"  against the others' ground truth: min distance {truth['min_distance_m']:.1f} m "
              f"({truth['min_distance_agent']}), collision {'YES ' + str(truth['collision_agents']) if truth['collision'] else 'no'}, "
              f"min TTC {truth['min_ttc_s']:.2f} s")
    print("  timings [ms]: " + ", ".join(f"{k} {1000 * v:.0f}" for k, v in result.timings.items()))
    fig = plot_plan_panels(scene, result, radius=args.radius,
                           title=f"coplan demo: {scene.scene_id}, {predictor_label(predictor)}")
    out = save_figure(fig, Path(args.out))
    bar.update(1)
    bar.close()
    print(f"\nwrote {out} (load + plan {seconds:.1f} s, total {time.perf_counter() - t0:.1f} s)")
    return 0


def _lattice(name: str):
    from coplan.candidates import LatticeConfig

    return {"full": LatticeConfig, "standard": LatticeConfig.standard, "compact": LatticeConfig.compact}[name]()


def _cmd_benchmark_closed_loop(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from coplan.api.benchmark import markdown_tables, per_row_timings, run_closed_loop_benchmark, update_readme
    from coplan.api import PlanConfig
    from coplan.sim.closed_loop import ClosedLoopConfig

    if args.from_json:
        blob = json.loads(Path(args.from_json).read_text())
        table = markdown_tables(blob)
        print(table)
        if args.readme:
            print(f"\nwrote the tables into {update_readme(args.readme, table)}")
        return 0
    if args.scenarios is None:
        raise CoplanError("--scenarios is required (or --from-json RESULTS to print the tables of a saved run)")
    rows = tuple(r.strip() for r in args.rows.split(",") if r.strip())
    try:
        delays = tuple(float(d) for d in args.delays.split(",") if d.strip())
    except ValueError:
        raise CoplanError(f"--delays: expected comma-separated seconds (e.g. 0,0.5), got {args.delays!r}") from None
    safety = {"both": ("on", "off")}.get(args.safety, (args.safety,))
    categories = tuple(c.strip() for c in args.categories.split(",") if c.strip()) if args.categories else None
    ckpts = {r: getattr(args, f"ckpt_{r}") for r in ("b", "c", "d") if getattr(args, f"ckpt_{r}")}
    t0 = time.perf_counter()
    bench = run_closed_loop_benchmark(args.scenarios, args.seed, rows=rows, delays=delays, safety=safety,
                                      workers=args.workers, ckpts=ckpts, fresh_weights=args.fresh_weights,
                                      plan_config=PlanConfig(refine=args.refine, lattice=_lattice(args.lattice)),
                                      closed_loop=ClosedLoopConfig(duration=args.duration,
                                                                   replan_period=args.replan_period),
                                      categories=categories, nets_dir=args.nets, torch_threads=args.threads,
                                      render=args.render, progress=not args.no_progress)
    seconds = time.perf_counter() - t0
    blob = bench.as_json()
    blob["config"]["wall_s"] = seconds
    blob["config"]["threads"] = threads_report()
    table = markdown_tables(blob)
    print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "closed_loop.json"
    path.write_text(json.dumps(blob, indent=1, default=str))
    print("\nmean seconds per episode (wall, reset, SUMO steps, look-ahead, scenes, planning, metrics):")
    for key, t in sorted(per_row_timings(blob).items()):
        print(f"  {key}: {t['episodes']} episodes, " + ", ".join(
            f"{k[:-2]} {t[k]:.2f}" for k in ("wall_s", "reset_s", "sumo_s", "lookahead_s", "scene_s", "plan_s",
                                             "metrics_s")))
    print(f"\n{len(bench.records)} episodes in {seconds:.1f} s with {args.workers} worker(s); records in {path}")
    if args.render:
        print(f"GIFs (one per category) in {args.render}")
    if args.readme:
        print(f"wrote the tables into {update_readme(args.readme, table)}")
    print(f"{threads_report()} (each worker: {args.threads} thread(s))")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coplan", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    parser.add_argument("--version", action="version", version=f"coplan {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="read, check and preprocess V2X-Seq TFD folders")
    data_sub = data.add_subparsers(dest="data_command", required=True)

    ins = data_sub.add_parser("inspect", help="summarise a dataset: scenes, agents, fusion recovery, maps, corrupt scenes")
    ins.add_argument("root", help="V2X-Seq TFD root (holding cooperative-vehicle-infrastructure/ and maps/)")
    ins.add_argument("--split", action="append", choices=("train", "val", "test_obs"),
                     help="split to inspect (repeatable; default: every split present)")
    ins.add_argument("--limit", type=int, default=None, help="only the first N scenes of each split")
    ins.add_argument("--maps", default=None, help="folder of the HD-map files (default ROOT/maps)")
    ins.add_argument("--strict", action="store_true", help="stop at the first scene that does not read "
                                                           "(default: count it as a bad scene and go on)")
    ins.add_argument("--no-cooperative", action="store_true",
                     help="skip the comparison of coplan's fusion with the cooperative files")
    ins.add_argument("--json", action="store_true", help="print the summary as JSON")
    ins.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    ins.set_defaults(func=_cmd_data_inspect)

    pre = data_sub.add_parser("preprocess", help="build the sample cache of one split, in parallel")
    pre.add_argument("root", help="V2X-Seq TFD root")
    pre.add_argument("--split", required=True, choices=("train", "val", "test_obs"))
    pre.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)), help="worker processes")
    pre.add_argument("--cache", default=None, help="cache folder (default ROOT/.coplan-cache)")
    pre.add_argument("--limit", type=int, default=None, help="only the first N scenes")
    pre.add_argument("--maps", default=None, help="folder of the HD-map files (default ROOT/maps)")
    pre.add_argument("--strict", action="store_true", help="stop at the first scene that does not read "
                                                           "(default: report it as a bad scene and go on)")
    pre.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    pre.add_argument("--json", action="store_true", help="print the report as JSON")
    pre.set_defaults(func=_cmd_data_preprocess)

    sim = sub.add_parser("simulate", help="write a simulated V2X-Seq TFD dataset from SUMO traffic")
    sim.add_argument("--scenes", type=int, required=True, help="number of 10 s scenes to write (about)")
    sim.add_argument("--out", required=True, help="output dataset root")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--net", default="signalised_4way",
                     help="signalised_4way, t_junction, priority_4way, or a path to a SUMO .net.xml")
    sim.add_argument("--workers", type=int, default=1, help="processes, one SUMO instance each")
    sim.add_argument("--scenes-per-run", type=int, default=None,
                     help="10 s scenes cut from one SUMO run (default 12, fewer below 60 scenes so that every "
                          "5th run gives a val split: simulate_scenes_per_run)")
    sim.add_argument("--delay", type=float, default=0.0, help="[s] V2X delay of what the infrastructure shares")
    sim.add_argument("--v2x-noise", type=float, default=0.0, help="[m] V2X position noise")
    sim.add_argument("--packet-loss", type=float, default=0.0, help="V2X message loss probability")
    sim.add_argument("--render", type=int, default=0, metavar="K", help="also write GIFs of the first K scenes")
    sim.add_argument("--no-progress", action="store_true")
    sim.set_defaults(func=_cmd_simulate)

    ren = sub.add_parser("render", help="GIF of one scene: both sensor views and what the vehicle cannot see")
    ren.add_argument("root", help="V2X-Seq TFD root")
    ren.add_argument("scene", help="scene id")
    ren.add_argument("--split", default=None, choices=("train", "val", "test_obs"))
    ren.add_argument("--out", default=None, help="output GIF (default SCENE.gif)")
    ren.add_argument("--stride", type=int, default=2, help="raw frames per GIF frame")
    ren.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    ren.set_defaults(func=_cmd_render)
    tr = sub.add_parser("train", help="train Co-MTP on TFD data (simulated or V2X-Seq); torchrun for several processes")
    tr.add_argument("--config", default="small", choices=("small", "paper"), help="model size preset")
    tr.add_argument("--variant", default="full", help="ablation variant (predictors.comtp.config.VARIANTS)")
    tr.add_argument("--data", action="append", required=True, help="TFD root (repeatable); its train/val splits")
    tr.add_argument("--out", required=True, help="run folder: last.pt, best.pt, metrics.jsonl")
    tr.add_argument("--epochs", type=int, default=8)
    tr.add_argument("--batch-size", type=int, default=16)
    tr.add_argument("--lr", type=float, default=2.5e-3)
    tr.add_argument("--weight-decay", type=float, default=1e-6)
    tr.add_argument("--warmup-steps", type=int, default=300)
    tr.add_argument("--grad-clip", type=float, default=10.0)
    tr.add_argument("--drop-plan", type=float, default=0.2, help="probability of hiding a sample's ego plan")
    tr.add_argument("--drop-others", type=float, default=0.2, help="probability of hiding the others' future")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--max-minutes", type=float, default=None, help="stop and save (resumable) after this long")
    tr.add_argument("--max-steps", type=int, default=None, help="stop and save (resumable) after this many steps")
    tr.add_argument("--val-samples", type=int, default=1000, help="validation samples per epoch")
    tr.add_argument("--resume", default=None, help="a last.pt to continue from")
    tr.add_argument("--workers", type=int, default=1, help="preprocessing processes")
    tr.add_argument("--cache", default=None, help="sample cache folder (default: ROOT/.coplan-cache in each root)")
    tr.add_argument("--loader-workers", type=int, default=0, help="processes building graphs during training")
    add_threads_option(tr)
    tr.add_argument("--no-progress", action="store_true")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("evaluate", help="minADE / minFDE / MR of a checkpoint (or cv) on TFD data")
    ev.add_argument("--ckpt", default="pretrained", help="checkpoint path, 'pretrained' (shipped) or 'cv'")
    ev.add_argument("--data", action="append", required=True, help="TFD root (repeatable)")
    ev.add_argument("--split", action="append", choices=("train", "val", "all"),
                    help="split to evaluate (repeatable; all: train and val; default val)")
    ev.add_argument("--protocol", default="both",
                    help="devkit-windows (the devkit metric on coplan's sliding 3 s + 5 s windows at 5 Hz), "
                         "comtp-paper, v2x-seq (the V2X-Seq benchmark: one sample per scene, frames 0-49 "
                         "observed, 50-99 scored at 10 Hz), both (devkit-windows + comtp-paper) or all")
    ev.add_argument("--noise", type=float, default=0.0, help="[m] noise on what the infrastructure shares")
    ev.add_argument("--delay", type=float, default=0.0, help="[s] delay of what the infrastructure shares")
    ev.add_argument("--others-future", default="scene",
                    choices=("scene", "intentions_only", "ground_truth", "none", "infra_model"),
                    help="others' future input: stored intentions (else ground truth + 0.2 m), ..., or "
                         "infra_model: an infrastructure-only Co-MTP's predictions (the shipped one or --infra-ckpt)")
    ev.add_argument("--infra-ckpt", default=None, help="infrastructure-only checkpoint for --others-future infra_model")
    ev.add_argument("--condition", action="store_true", help="condition on each sample's true ego plan")
    ev.add_argument("--limit", type=int, default=None, help="only the first N scenes per root")
    ev.add_argument("--batch-size", type=int, default=32)
    ev.add_argument("--seed", type=int, default=0, help="seeds the V2X perturbation")
    ev.add_argument("--workers", type=int, default=1)
    ev.add_argument("--cache", default=None, help="sample cache folder (default: ROOT/.coplan-cache in each root)")
    ev.add_argument("--json", default=None, help="also write the report to this JSON file")
    ev.add_argument("--no-progress", action="store_true")
    add_threads_option(ev)
    ev.set_defaults(func=_cmd_evaluate)
    demo = sub.add_parser("demo", help="plan the bundled intersection scene and draw it (both views, hidden agents, "
                                       "candidates by score, conditioned predictions)")
    demo.add_argument("--out", default="demo.png", help="output PNG (default demo.png)")
    demo.add_argument("--predictor", default="comtp", choices=("comtp", "cv"),
                      help="comtp: the shipped Co-MTP checkpoint (default); cv: constant velocity")
    demo.add_argument("--fresh-weights", action="store_true",
                      help="with --predictor comtp: an UNTRAINED small Co-MTP (plumbing checks only)")
    demo.add_argument("--top", type=int, default=5, help="candidate rows printed (plus the chosen one)")
    demo.add_argument("--radius", type=float, default=45.0, help="[m] half-size of the view around the ego")
    demo.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_threads_option(demo)
    demo.set_defaults(func=_cmd_demo)
    bench = sub.add_parser("benchmark", help="benchmarks that print figures")
    bench_sub = bench.add_subparsers(dest="benchmark_command", required=True)
    cl = bench_sub.add_parser("closed-loop", help="planner rows driving the ego through the scenario categories in "
                                                  "the reactive SUMO co-simulation (held-out seeds), with and "
                                                  "without a V2X delay, with 95%% confidence intervals")
    cl.add_argument("--scenarios", type=int, default=None,
                    help="scenarios (each runs every row x safety x delay; the categories take turns)")
    cl.add_argument("--seed", type=int, default=0, help="benchmark seed; scenario seeds derive from it")
    cl.add_argument("--workers", type=int, default=1, help="processes, one SUMO instance each")
    cl.add_argument("--out", default="closed-loop-benchmark", help="folder for closed_loop.json")
    cl.add_argument("--rows", default="a,b,c,d,e,o", help="rows a-e and o (comma-separated; see the printed legend)")
    cl.add_argument("--delays", default="0,0.5", help="[s] V2X delays, comma-separated")
    cl.add_argument("--safety", default="default", choices=("on", "off", "both", "default"),
                    help="the planner rows' safety layer (PlanConfig.safety): on, off (SafetyConfig.off()), both "
                         "(two row sets), or default (the PlanConfig as built)")
    cl.add_argument("--categories", default=None,
                    help="scenario categories, comma-separated (default all; coplan.sim.scenarios.CATEGORIES)")
    for r in ("b", "c", "d"):
        cl.add_argument(f"--ckpt-{r}", default=None, metavar="PATH",
                        help=f"Co-MTP checkpoint of row {r} (default: the shipped one)")
    cl.add_argument("--fresh-weights", action="store_true",
                    help="rows b/c/d without a checkpoint: an UNTRAINED small Co-MTP (plumbing checks only)")
    cl.add_argument("--duration", type=float, default=None,
                    help="[s] longest episode after the hand-over (default: each category's own)")
    cl.add_argument("--replan-period", type=float, default=0.5, help="[s] between planner calls (plan held between)")
    cl.add_argument("--lattice", default="compact", choices=("compact", "standard", "full"),
                    help="candidate lattice of rows a-d, o: compact <= 31, standard <= 127, full (~241) candidates")
    cl.add_argument("--refine", default="osqp", choices=("osqp", "casadi", "none"),
                    help="the planner's refinement stage (PlanConfig.refine) for rows a-d, o")
    cl.add_argument("--nets", default=None, help="folder the networks are built in (default $TMPDIR/coplan-nets)")
    cl.add_argument("--render", default=None, metavar="DIR", help="write one GIF per category into DIR")
    cl.add_argument("--from-json", default=None, metavar="RESULTS",
                    help="print the tables of a saved closed_loop.json instead of running")
    cl.add_argument("--readme", default=None, metavar="README",
                    help="write the tables between the closed-loop markers of this README")
    cl.add_argument("--no-progress", action="store_true")
    add_threads_option(cl)  # also each worker's
    cl.set_defaults(func=_cmd_benchmark_closed_loop)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if getattr(args, "threads", None) is not None:  # the commands that run torch, before they import it
        log.info("%s", set_threads(args.threads))
    try:
        return args.func(args)
    except CoplanError as exc:
        print(f"coplan: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
