"""Occluded pedestrian: a pedestrian hidden behind a stopped truck walks onto the ego's crosswalk.

The ego approaches the signalised 4-way from the south and turns right (east) on green. A
pedestrian walks along the north sidewalk of the east arm towards the junction and then
crosses the east arm on the crosswalk, right across the ego's turning path. A 10 m truck
waits at the east arm's stop line on the lane next to that sidewalk, and the corner building
stands beside it: from the ego's roof sensor (1.9 m) the pedestrian is hidden until the ego is
close; the roadside sensor (6 m, at the junction) sees it all along.

For a few planning instants on the approach the script plans with V2X (the vehicle's view
fused with the infrastructure's, plus the infrastructure's intentions) and vehicle-only
(the same sensed scene with everything the infrastructure contributed removed), scores each
plan against what the pedestrian and the others really did next (SUMO's ground truth), prints
one row per instant and plan and draws the latest instant at which the pedestrian is hidden.

    python examples/occluded_pedestrian.py                  # shipped Co-MTP checkpoint
    python examples/occluded_pedestrian.py --predictor cv   # constant velocity

Lattice: ``LatticeConfig.compact()`` (about 32 candidates) with ``max_curvature=0.5`` 1/m, as
in ``unprotected_left_turn.py`` (the preset's turn connectors are tighter than the default
0.2 1/m limit).
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import (Extra, Timer, compare_v2x, draw_comparison, example_parser, network, online_context,  # noqa: E402
                     output, predictor_from, print_comparisons, scripted_run)

CENTRE = np.array([426000.0, 4736000.0])  # the preset's junction centre [m]
FRAMES = (60, 70, 80, 90)  # planning instants [raw frames at 10 Hz] on the approach
E_IN_LENGTH = 42.5  # [m] length of the east arm's incoming edge in the preset


def main(argv=None) -> int:
    import coplan
    from coplan.candidates import LatticeConfig
    from coplan.sim.traffic import EgoSpec

    parser = example_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args(argv)
    clock = Timer()
    predictor, label = predictor_from(args)
    net = network("signalised_4way")
    ego = EgoSpec(route=("S_approach", "S_in", "E_out"), depart=0.0)
    extras = (
        # walks west on the east arm's north sidewalk, crosses the east arm southwards, walks on south
        Extra("pedestrian", ("E_in", "S_in"), depart=0.0, depart_pos=str(E_IN_LENGTH - 6.0), person=True,
              walk_speed=1.6),
        # waits at the east arm's stop line on the outer lane, next to that sidewalk
        Extra("truck", ("E_in", "W_out"), depart=0.0, depart_lane="2", depart_pos=str(E_IN_LENGTH - 8.0),
              depart_speed="0", vclass="truck", length=10.0, width=2.5, height=3.6, stop_at_end=1e5, stop_lane=2),
    )
    run = scripted_run(net, 25.0, ego, extras, seed=args.seed, hold_phase="Gg")
    truth = run.truth
    e = truth.ego_index
    goal = truth.xy[e, np.flatnonzero(truth.present[e])[-1]]  # where SUMO's ego ended up: east
    config = coplan.PlanConfig(lattice=LatticeConfig.compact(max_curvature=0.5))
    print(f"occluded pedestrian: SUMO run of {truth.num_frames / 10:.0f} s (seed {args.seed}), predictor {label}")
    comps = compare_v2x(run, online_context(net), FRAMES, predictor, config, goal, "pedestrian", seed=args.seed)
    print_comparisons(comps, run, CENTRE, "pedestrian")
    hidden = [c for c in comps if c.focus_status == "hidden"]
    pick = hidden[-1] if hidden else comps[0]
    path = draw_comparison(pick, run, "pedestrian", output(args, "occluded_pedestrian.png"),
                           centre=CENTRE + [8.0, -12.0], radius=42.0,
                           title=f"Occluded pedestrian behind a stopped truck, right turn ({label})")
    differ = [c.frame for c in comps if not np.allclose(c.results["V2X"].trajectory.states,
                                                       c.results["vehicle-only"].trajectory.states)]
    print(f"\npedestrian hidden from the vehicle at frames {[c.frame for c in hidden]}; V2X and vehicle-only plans "
          f"differ at frames {differ}")
    for c in comps:
        v, o = c.focus_distance["V2X"], c.focus_distance["vehicle-only"]
        print(f"  frame {c.frame}: closest true approach to the pedestrian {v:.1f} m with V2X, {o:.1f} m vehicle-only")
    print(f"wrote {path} ({clock():.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
