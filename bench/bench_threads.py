"""Co-MTP prediction time with one torch thread vs torch's default, on an idle and on a busy machine.

    python bench/bench_threads.py [--runs 3] [--repeats 10] [--scene 10001] [--threads 1]

What is timed: the conditioned prediction of one scene, ``predictor.predict(scene, plans)`` with
the shipped Co-MTP (``predictors.load_pretrained()``), the scene the first sample of a
``tests/fixtures/tfd_mini`` fragment (``TFDDataset`` + ``build_samples``) and the plans its
``LatticeConfig.compact()`` candidates. Each figure is the p50 wall time over ``--runs`` fresh
subprocesses x ``--repeats`` calls each (after one warm-up call), with the CPU time p50 next to
it (more CPU than wall: several threads at work, or spinning). Two settings:
  (a) ``--threads`` (default 1) applied by ``coplan.cli.set_threads``, as every coplan command does;
  (b) torch's default intra-op threads with OMP_NUM_THREADS and OMP_WAIT_POLICY unset;
each (i) as the machine is (idle but for what else runs: see the load average) and (ii) with a
CPU-burning Python subprocess started by this bench for the duration. Printed: the four p50s and
the ratios busy / idle; never asserted. Data: the hand-made fixture scenes.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from coplan.cli import add_threads_option, set_threads, threads_report

FIXTURE = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "tfd_mini"
OMP_VARS = ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "MKL_NUM_THREADS")
BURN = "while True:\n    pass\n"


def child(scene_id: str, repeats: int, threads: int) -> None:
    """One fresh process (``threads`` 0: torch's default): print JSON with its wall and CPU seconds per call."""
    if threads:
        set_threads(threads)
    import torch

    from coplan.candidates import LatticeConfig, generate_candidates
    from coplan.data import TFDDataset, build_samples, segment_map
    from coplan.route import ego_route
    from predictors import load_pretrained

    ds = TFDDataset(FIXTURE)
    split = next(s for s in ds.splits if scene_id in ds.scene_ids(s))
    fragment = ds.load(scene_id, split)
    scene = build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id))).samples[0].scene
    plans = generate_candidates(scene, ego_route(scene), LatticeConfig.compact()).trajectory.states
    predictor = load_pretrained()
    predictor.predict(scene, plans)  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        predictor.predict(scene, plans)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    print(json.dumps({"wall": wall, "cpu": cpu, "threads": torch.get_num_threads(), "candidates": len(plans)}))


def run_child(args, threads: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in OMP_VARS}
    cmd = [sys.executable, __file__, "--child", str(threads), "--scene", args.scene, "--repeats", str(args.repeats)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def measure(args, busy: bool) -> dict:
    """{setting: pooled results} over ``--runs`` subprocesses per setting, the settings interleaved."""
    burner = subprocess.Popen([sys.executable, "-c", BURN]) if busy else None
    try:
        if burner is not None:
            time.sleep(1.0)  # let it take its core
        pooled = {"a": {"wall": [], "cpu": []}, "b": {"wall": [], "cpu": []}}
        for _ in range(args.runs):
            for key, threads in (("a", args.threads), ("b", 0)):
                r = run_child(args, threads)
                pooled[key]["wall"] += r["wall"]
                pooled[key]["cpu"] += r["cpu"]
                pooled[key]["threads"], pooled[key]["candidates"] = r["threads"], r["candidates"]
        load = os.getloadavg()
    finally:
        if burner is not None:
            burner.kill()
            burner.wait()
    return {k: dict(v, load=load) for k, v in pooled.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3, help="fresh subprocesses per figure")
    parser.add_argument("--repeats", type=int, default=10, help="timed predict() calls per subprocess")
    parser.add_argument("--scene", default="10001", help="tfd_mini fragment (its first sample)")
    add_threads_option(parser)  # setting (a) (and this process)
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)  # its threads, 0: default
    args = parser.parse_args()
    if args.child is not None:
        child(args.scene, args.repeats, args.child)
        return
    print(f"bench_threads: {os.cpu_count()} CPUs; this process: {set_threads(args.threads)} (start)")
    print("  (a load average near 1 before the busy runs means another process already keeps a core busy)")
    res = {}
    for busy in (False, True):
        res[busy] = measure(args, busy)
        print(f"  {'busy' if busy else 'idle'} runs done; load average "
              f"{' '.join(f'{x:.2f}' for x in res[busy]['a']['load'])}")
    p50 = {(busy, k): 1e3 * float(np.median(res[busy][k]["wall"])) for busy in res for k in ("a", "b")}
    cpu = {(busy, k): 1e3 * float(np.median(res[busy][k]["cpu"])) for busy in res for k in ("a", "b")}
    names = {"a": f"(a) {res[False]['a']['threads']} thread(s), set_threads",
             "b": f"(b) torch default: {res[False]['b']['threads']} threads, OMP_WAIT_POLICY unset"}
    print(f"\nCo-MTP predict(), scene {args.scene}, {res[False]['a']['candidates']} candidates; p50 wall [ms] "
          f"(cpu p50) over {args.runs} processes x {args.repeats} calls:")
    print(f"  {'setting':<52s} {'idle':>16s} {'busy':>16s} {'busy/idle':>9s}")
    for k in ("a", "b"):
        print(f"  {names[k]:<52s} {p50[False, k]:8.0f} ({cpu[False, k]:5.0f}) {p50[True, k]:8.0f} ({cpu[True, k]:5.0f}) "
              f"{p50[True, k] / p50[False, k]:9.2f}")
    print(f"  (b) / (a): idle {p50[False, 'b'] / p50[False, 'a']:.2f}, busy {p50[True, 'b'] / p50[True, 'a']:.2f}")
    print(f"  {threads_report()} (end)")


if __name__ == "__main__":
    main()
