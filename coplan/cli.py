"""The ``coplan`` command.

    coplan data inspect ROOT [--split S ...] [--json] [--limit N]
    coplan data preprocess ROOT --split train [--workers N] [--cache DIR] [--limit N]
    coplan simulate --scenes N --out DIR [--seed S] [--net NAME|PATH] [--workers N] [--render K]
    coplan render ROOT SCENE [--split S] [--out FILE.gif]

Exit status: 0 on success, 2 on bad input (the message names the file, line and field).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from coplan.errors import CoplanError

log = logging.getLogger("coplan")


def _cmd_data_inspect(args: argparse.Namespace) -> int:
    from coplan.data.inspect import format_summary, inspect_dataset

    summary = inspect_dataset(args.root, splits=args.split, limit=args.limit)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def _cmd_data_preprocess(args: argparse.Namespace) -> int:
    from coplan.data.cache import preprocess

    report = preprocess(args.root, args.split, cache_dir=args.cache, workers=args.workers,
                        progress=not args.no_progress, limit=args.limit)
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
        return 0
    rate = report.scenes / report.seconds if report.seconds > 0 else float("inf")
    print(f"{report.split}: {report.scenes} scenes -> {report.samples} samples in {report.seconds:.2f} s "
          f"({rate:.1f} scenes/s) into {report.cache_dir}")
    print(f"  built {report.built}, reused {report.reused}, rebuilt stale {report.rebuilt_stale}, "
          f"rebuilt partial {report.rebuilt_partial}")
    if report.skipped_samples:
        print("  skipped samples: " + ", ".join(f"{k}={v}" for k, v in sorted(report.skipped_samples.items())))
    print(f"  corrupt scenes: {len(report.corrupt_scenes)}")
    for sid, reasons in report.corrupt_scenes:
        print(f"    {sid}: {reasons}")
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from coplan.sim.dataset import SimDatasetConfig, simulate_dataset
    from coplan.sim.v2x import V2XLinkConfig

    config = SimDatasetConfig(net=args.net, link=V2XLinkConfig(delay=args.delay, position_noise=args.v2x_noise,
                                                               packet_loss=args.packet_loss))
    if args.scenes_per_run:
        config = dataclasses.replace(config, scenes_per_run=args.scenes_per_run)
    report = simulate_dataset(args.out, args.scenes, seed=args.seed, config=config, workers=args.workers,
                              progress=not args.no_progress)
    total = sum(report.scenes.values())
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

    ds = TFDDataset(args.root)
    split = args.split or next(s for s in ds.splits if args.scene in ds.scene_ids(s))
    fragment = ds.load(args.scene, split)
    out = Path(args.out or f"{args.scene}.gif")
    render_fragment(fragment, segment_map(ds.hdmap(fragment.intersect_id)), out, stride=args.stride)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coplan", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="read, check and preprocess V2X-Seq TFD folders")
    data_sub = data.add_subparsers(dest="data_command", required=True)

    ins = data_sub.add_parser("inspect", help="summarise a dataset: scenes, agents, fusion recovery, maps, corrupt scenes")
    ins.add_argument("root", help="V2X-Seq TFD root (holding cooperative-vehicle-infrastructure/ and maps/)")
    ins.add_argument("--split", action="append", choices=("train", "val", "test_obs"),
                     help="split to inspect (repeatable; default: every split present)")
    ins.add_argument("--limit", type=int, default=None, help="only the first N scenes of each split")
    ins.add_argument("--json", action="store_true", help="print the summary as JSON")
    ins.set_defaults(func=_cmd_data_inspect)

    pre = data_sub.add_parser("preprocess", help="build the sample cache of one split, in parallel")
    pre.add_argument("root", help="V2X-Seq TFD root")
    pre.add_argument("--split", required=True, choices=("train", "val", "test_obs"))
    pre.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)), help="worker processes")
    pre.add_argument("--cache", default=None, help="cache folder (default ROOT/.coplan-cache)")
    pre.add_argument("--limit", type=int, default=None, help="only the first N scenes")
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
    sim.add_argument("--scenes-per-run", type=int, default=None, help="10 s scenes cut from one SUMO run")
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
    ren.set_defaults(func=_cmd_render)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except CoplanError as exc:
        print(f"coplan: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
