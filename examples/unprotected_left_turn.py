"""Unprotected left turn: oncoming traffic hidden from the vehicle by a waiting truck.

The ego approaches the signalised 4-way from the west and turns left (north) on a permissive
green. A 12 m truck waits in the opposite (eastern) left-turn bay; an oncoming car drives
straight through from the east on the outer lane. From the ego's roof sensor (1.9 m) the
truck hides the oncoming car; the roadside sensor (6 m, at the junction) sees over it.

For a few planning instants on the approach the script builds the planner's scene twice from
the same sensor draws (``examples/_common.scene_at``): with V2X (the vehicle's view fused
with the infrastructure's tracks, plus the infrastructure's intentions) and vehicle-only
(``coplan.data.intentions.vehicle_only``: everything the infrastructure contributed removed),
plans both, and scores each plan against what the others really did next (SUMO's ground
truth: ``coplan.api.report.truth_metrics``). It prints one row per instant and plan and draws the
instant where the hidden car is nearest: (a) what each sensor sees, (b) the V2X plan,
(c) the vehicle-only plan, with the hidden car's true future.

    python examples/unprotected_left_turn.py                  # shipped Co-MTP checkpoint
    python examples/unprotected_left_turn.py --predictor cv   # constant velocity

Lattice: ``LatticeConfig.compact()`` (about 32 candidates, so that Co-MTP runs in time on a
CPU) with ``max_curvature=0.5`` 1/m: with the default 0.2 1/m the lattice marks every
candidate but the emergency stop infeasible once the ego is within ~22 m of the junction
centre of this preset (the left-turn connector is tighter than that; measured, see the
report of issue 6).
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import (Extra, Timer, compare_v2x, draw_comparison, example_parser, network, online_context,  # noqa: E402
                     output, predictor_from, print_comparisons, scripted_run)

CENTRE = np.array([426000.0, 4736000.0])  # the preset's junction centre [m]
FRAMES = (85, 90, 95, 100, 105)  # planning instants [raw frames at 10 Hz] on the approach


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
    ego = EgoSpec(route=("W_approach", "W_in", "N_out"), depart=0.0)
    extras = (
        Extra("truck", ("E_in", "S_out"), depart=0.0, depart_lane="4", depart_pos="25", depart_speed="0",
              vclass="truck", length=12.0, width=2.5, height=3.6, stop_at_end=1e5),  # waits in the bay
        Extra("oncoming", ("E_approach", "E_in", "W_out"), depart=3.0, depart_lane="2"),  # outer through lane
    )
    run = scripted_run(net, 30.0, ego, extras, seed=args.seed, hold_phase="g")
    truth = run.truth
    e = truth.ego_index
    goal = truth.xy[e, np.flatnonzero(truth.present[e])[-1]]  # where SUMO's ego ended up: north
    config = coplan.PlanConfig(lattice=LatticeConfig.compact(max_curvature=0.5))
    print(f"unprotected left turn: SUMO run of {truth.num_frames / 10:.0f} s (seed {args.seed}), predictor {label}")
    comps = compare_v2x(run, online_context(net), FRAMES, predictor, config, goal, "oncoming", seed=args.seed)
    print_comparisons(comps, run, CENTRE, "oncoming")
    hidden = [c for c in comps if c.focus_status == "hidden"]
    pick = hidden[-1] if hidden else comps[-1]  # the latest instant with the oncoming car hidden
    path = draw_comparison(pick, run, "oncoming", output(args, "unprotected_left_turn.png"), centre=CENTRE + [14.0, 0.0],
                           title=f"Unprotected left turn, oncoming car behind a waiting truck ({label})")
    differ = [c.frame for c in comps if not np.allclose(c.results["V2X"].trajectory.states,
                                                       c.results["vehicle-only"].trajectory.states)]
    yields = [c.frame for c in comps if c.focus_distance["V2X"] > 3.0 and c.metrics["V2X"]["end_speed"] < 3.0]
    print(f"\nV2X and vehicle-only plans differ at frames {differ}; the V2X plan keeps > 3 m from the oncoming car "
          f"and ends below 3 m/s (yields) at frames {yields}")
    print(f"wrote {path} ({clock():.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
