"""The ``coplan`` command.

    coplan data inspect ROOT [--split S ...] [--json] [--limit N]
    coplan data preprocess ROOT --split train [--workers N] [--cache DIR] [--limit N]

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
