"""Four-way priority junction: the ego on the minor road must yield to the major road.

On the unsignalised ``priority_4way`` preset (major road east-west, minor road north-south)
the ego drives straight across from the south while two cars arrive on the major road, one
from the west and one from the east, timed to reach the junction with the ego. The corner
buildings hide the major road from the minor approach until the ego is close; the roadside
sensor at the junction sees both arms.

For a few planning instants on the approach the script plans with V2X and vehicle-only (the
same sensed scene with everything the infrastructure contributed removed), scores each plan
against the ground truth (SUMO's, where the ego itself yields as SUMO's junction model makes
it), and prints whether each plan stops before the junction (yields) or enters it, with its
closest true approach to the major-road cars. The figure shows the latest instant at which a
major-road car is hidden from the vehicle.

    python examples/four_way_yield.py                  # shipped Co-MTP checkpoint
    python examples/four_way_yield.py --predictor cv   # constant velocity
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import (Extra, Timer, compare_v2x, draw_comparison, example_parser, network, online_context,  # noqa: E402
                     output, predictor_from, print_comparisons, scripted_run)

CENTRE = np.array([426000.0, 4736000.0])  # the preset's junction centre [m]
FRAMES = (80, 90, 100, 110, 120)  # planning instants [raw frames at 10 Hz]
JUNCTION_HALF = 12.0  # [m] about half the junction's size: closer to the centre is "in the junction"


def main(argv=None) -> int:
    import coplan
    from coplan.candidates import LatticeConfig
    from coplan.sim.traffic import EgoSpec

    parser = example_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args(argv)
    clock = Timer()
    predictor, label = predictor_from(args)
    net = network("priority_4way")
    ego = EgoSpec(route=("S_in", "N_out"), depart=0.0)
    extras = (Extra("from_west", ("W_in", "E_out"), depart=1.0), Extra("from_east", ("E_in", "W_out"), depart=1.5))
    run = scripted_run(net, 30.0, ego, extras, seed=args.seed)
    truth = run.truth
    e = truth.ego_index
    goal = truth.xy[e, np.flatnonzero(truth.present[e])[-1]]
    config = coplan.PlanConfig(lattice=LatticeConfig.compact(max_curvature=0.5))
    print(f"four-way yield: SUMO run of {truth.num_frames / 10:.0f} s (seed {args.seed}), predictor {label}")
    # SUMO's own ego: when does it enter the junction, and after which major-road car?
    d_ego = np.linalg.norm(truth.xy[e] - CENTRE, axis=-1)
    enter = int(np.flatnonzero(truth.present[e] & (d_ego < JUNCTION_HALF))[0])
    passed = []
    for name in ("from_west", "from_east"):
        i = list(truth.ids).index(name)
        d = np.where(truth.present[i], np.linalg.norm(truth.xy[i] - CENTRE, axis=-1), np.inf)
        passed.append(f"{name} crosses the centre at t = {np.argmin(d) / 10:.1f} s")
    print(f"SUMO's ego enters the junction at t = {enter / 10:.1f} s; " + "; ".join(passed))
    context = online_context(net)
    comps = {name: None for name in ("from_west", "from_east")}
    first = compare_v2x(run, context, FRAMES, predictor, config, goal, "from_west", seed=args.seed)
    print_comparisons(first, run, CENTRE, "from_west")
    print("\nper plan: enters the junction within 5 s? closest true approach to each major-road car [m]")
    for c in first:
        for kind in ("V2X", "vehicle-only"):
            xy = c.results[kind].trajectory.xy
            enters = bool((np.linalg.norm(xy - CENTRE, axis=-1) < JUNCTION_HALF).any())
            dist = []
            for name in ("from_west", "from_east"):
                i = list(truth.ids).index(name)
                sl = slice(c.frame + 2, c.frame + 51, 2)
                ok = truth.present[i, sl]
                d = np.linalg.norm(truth.xy[i, sl] - xy, axis=-1)
                dist.append(f"{name} {d[ok].min() if ok.any() else float('inf'):5.1f}")
            print(f"  frame {c.frame:>3} {kind:>12}: {'ENTERS' if enters else 'yields'}; " + ", ".join(dist))
    comps = first
    hidden = [c for c in comps if c.focus_status == "hidden"]
    pick = hidden[-1] if hidden else comps[len(comps) // 2]
    path = draw_comparison(pick, run, "from_west", output(args, "four_way_yield.png"), centre=CENTRE + [0.0, -10.0],
                           radius=45.0, title=f"Priority junction: the ego on the minor road, two cars on the major road ({label})")
    differ = [c.frame for c in comps if not np.allclose(c.results["V2X"].trajectory.states,
                                                       c.results["vehicle-only"].trajectory.states)]
    print(f"\nthe car from the west is hidden from the vehicle at frames {[c.frame for c in hidden]}; V2X and "
          f"vehicle-only plans differ at frames {differ}")
    print(f"wrote {path} ({clock():.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
