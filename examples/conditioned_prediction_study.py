"""How much do the others' predicted futures move with the ego's candidate plan?

Co-MTP predicts the others *conditioned on* each ego candidate (one batched pass over all C
candidates, ``coplan.plan`` -> ``PlanResult.predictions`` [C,A,K,F,2]). On one scene (the
bundled ``coplan demo`` scene by default) this script takes two candidates of the lattice,
a *yielding* one (the shortest path among the kinematically feasible ones) and a *going*
one (the longest such path), and measures, per predicted agent, how far its predicted modes move
between the two (``coplan.api.report.prediction_shift``: mean and max over modes and steps of the
displacement of mode k, and the shift of the probability-weighted mean endpoint). It also
measures the spread of the most affected agent's predicted endpoint over *all* candidates.

A predictor that ignores the plan (constant velocity, or a Co-MTP variant without the plan
input) gives zero shifts everywhere: the script says so.

    python examples/conditioned_prediction_study.py                  # shipped Co-MTP checkpoint
    python examples/conditioned_prediction_study.py --predictor cv   # constant velocity (shifts are 0)
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import Timer, example_parser, output, predictor_from, pyplot  # noqa: E402


def pick_candidates(result, candidates) -> tuple[int, int]:
    """(yielding, going): the shortest and the longest candidate path among the kinematically
    feasible candidates (the emergency stop left out; all candidates when fewer than two are
    feasible). Either may fail a scoring gate: the point is what the others do under each."""
    states = result.candidates.states
    length = np.linalg.norm(np.diff(states[..., :2], axis=-2), axis=-1).sum(-1)
    regular = np.arange(len(length)) != candidates.emergency_index
    pool = np.flatnonzero(regular & candidates.feasible)
    if len(pool) < 2:
        pool = np.flatnonzero(regular)
    return int(pool[np.argmin(length[pool])]), int(pool[np.argmax(length[pool])])


def main(argv=None) -> int:
    import coplan
    from coplan.api.report import prediction_shift
    from coplan.candidates import generate_candidates
    from coplan.geometry import hold_last_valid
    from coplan.route import ego_route
    from coplan.resources import demo_scene
    from coplan.types import AgentType
    from coplan.viz import PREDICTION_COLOUR, hidden_from_vehicle, plot_scene, save_figure

    parser = example_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--top", type=int, default=8, help="agents listed (largest shifts first)")
    args = parser.parse_args(argv)
    clock = Timer()
    predictor, label = predictor_from(args)
    scene = demo_scene()
    result = coplan.plan(scene, predictor)
    # the same lattice as plan() built (deterministic), for the candidates' labels
    candidates = generate_candidates(scene, ego_route(scene, lookahead=coplan.PlanConfig().route_lookahead),
                                     coplan.PlanConfig().lattice)
    assert np.allclose(candidates.states, result.candidates.states)
    c_yield, c_go = pick_candidates(result, candidates)
    states = result.candidates.states
    length = np.linalg.norm(np.diff(states[..., :2], axis=-2), axis=-1).sum(-1)
    print(f"conditioned prediction study: scene {scene.scene_id} (bundled demo), predictor {label}")
    print(f"{len(result.total)} candidates, predictions {result.predictions.trajectories.shape} "
          f"(C, A, K, F, 2) in {result.timings['prediction']:.2f} s")
    print(f"yielding candidate {c_yield} ({candidates.labels.describe(c_yield)}): path {length[c_yield]:.1f} m, end speed {states[c_yield, -1, 3]:.1f} m/s, "
          f"total {result.total[c_yield]:.3f}")
    print(f"going candidate    {c_go} ({candidates.labels.describe(c_go)}): path {length[c_go]:.1f} m, end speed {states[c_go, -1, 3]:.1f} m/s, "
          f"total {result.total[c_go]:.3f}")
    shift = prediction_shift(result.predictions, c_yield, c_go)
    fused = scene.fused
    row_of = {str(i): r for r, i in enumerate(fused.ids.tolist())}
    rows = np.array([row_of[str(i)] for i in shift["agent_ids"]])
    last_xy = np.stack([hold_last_valid(fused.xy[..., k], fused.valid)[:, -1] for k in range(2)], axis=-1)
    dist = np.linalg.norm(last_xy[rows] - scene.ego_state[:2], axis=-1)  # from its last observed position
    hidden = set(hidden_from_vehicle(scene).tolist())
    order = np.argsort(-shift["max_m"], kind="stable")
    print(f"\nper agent, yielding vs going (largest max shift first; {len(order)} agents):")
    print(f"{'agent':>8} {'type':>10} {'dist[m]':>7} {'hidden':>6} {'mean[m]':>8} {'max[m]':>7} {'mean-endpoint[m]':>16}")
    for a in order[:args.top]:
        print(f"{shift['agent_ids'][a]:>8} {AgentType(fused.types[rows[a]]).name.lower():>10} {dist[a]:7.1f} "
              f"{'yes' if rows[a] in hidden else 'no':>6} {shift['mean_m'][a]:8.3f} {shift['max_m'][a]:7.3f} "
              f"{shift['expected_m'][a]:16.3f}")
    near = dist < 30.0
    print(f"\nall agents: mean shift {shift['mean_m'].mean():.3f} m, max {shift['max_m'].max():.3f} m; agents within "
          f"30 m of the ego ({int(near.sum())}): mean {shift['mean_m'][near].mean() if near.any() else float('nan'):.3f} m; "
          f"agents whose max shift exceeds 0.5 m: {int((shift['max_m'] > 0.5).sum())}")
    top = int(order[0])
    pr = result.predictions
    best_mode = np.argmax(pr.probabilities[:, top], axis=-1)  # [C]
    ends = pr.trajectories[np.arange(len(best_mode)), top, best_mode, -1]  # [C,2]
    spread = ends.std(axis=0)
    print(f"agent {shift['agent_ids'][top]}: its most likely mode's 5 s endpoint over all {len(ends)} candidates "
          f"spreads by std ({spread[0]:.3f}, {spread[1]:.3f}) m, range "
          f"{np.ptp(ends[:, 0]):.2f} x {np.ptp(ends[:, 1]):.2f} m")
    if shift["max_m"].max() == 0.0:
        print("the predictor ignores the ego's plan: every candidate gets the same prediction")

    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(21, 7))
    shown = order[:3]
    for ax, c, name in ((axes[0], c_yield, "yielding"), (axes[1], c_go, "going")):
        plot_scene(scene, ax, candidates=states[[c]], scores=result.total[[c]], chosen=0, colorbar=False,
                   prediction=pr, radius=40.0, views=False,
                   title=f"{name} candidate {c}: others' predictions under it")
        # the most shifted agents, thick
        for a in shown:
            for k in range(pr.num_modes):
                ax.plot(pr.trajectories[c, a, k, :, 0], pr.trajectories[c, a, k, :, 1], color=PREDICTION_COLOUR,
                        lw=2.5, alpha=float(0.2 + 0.8 * pr.probabilities[c, a, k]))
            ax.annotate(str(shift["agent_ids"][a]), last_xy[rows[a]], fontsize=8, color=PREDICTION_COLOUR)
    ax = axes[2]
    sc = ax.scatter(ends[:, 0], ends[:, 1], c=length, cmap="viridis", s=14)
    fig.colorbar(sc, ax=ax, label="candidate path length [m]")
    ax.plot(*ends[c_yield], "rs", ms=9, label=f"yielding candidate {c_yield}")
    ax.plot(*ends[c_go], "r^", ms=9, label=f"going candidate {c_go}")
    mid, half = ends.mean(axis=0), max(2.0, 0.6 * float(np.ptp(ends, axis=0).max()))
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(labelsize=7)
    ax.set_title(f"agent {shift['agent_ids'][top]}: most likely 5 s endpoint under each candidate")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8)
    fig.suptitle(f"Conditioned prediction: {label}")
    fig.tight_layout()
    path = save_figure(fig, output(args, "conditioned_prediction_study.png"))
    print(f"wrote {path} ({clock():.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
