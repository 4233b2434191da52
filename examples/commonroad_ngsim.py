"""Recorded NGSIM intersections via CommonRoad: prediction figures and an open-loop planning check.

    python examples/commonroad_ngsim.py                       # every scenario in ../shared/data/commonroad
    python examples/commonroad_ngsim.py --predictor comtp     # Co-MTP (predictors.load_pretrained())
    python examples/commonroad_ngsim.py --scenario tests/fixtures/commonroad/USA_Peach-4_1_T-1_trimmed.xml

For each scenario (``coplan.data.commonroad``: the recorded tracks are the infrastructure view,
the ego's sensor model makes the vehicle view, both are fused):

(a) prediction: minADE / minFDE / MR of the chosen predictor and of constant velocity (6 modes
    each) over scenes every 0.2 s of the recording, every recorded vehicle a target (``--targets
    full_future``: those with a full 5 s future; ``observed``: every one, scored on the future
    steps that were recorded), under two protocols of ``predictors.metrics`` (devkit-windows
    and comtp-paper); the pooled row covers all scenarios;
(b) planning: ``coplan.plan`` from the planning problem towards its goal points (inside the goal
    region, on its lanelets; the route changes lanes where it must, and the table says so),
    checked in open loop against the recorded traffic (log
    replay: the others drive as recorded, over the part of the 5 s plan the recording covers):
    nuPlan collisions and at-fault collisions (``planners.metrics.collision_probability``),
    progress along the route, distance to the nearest goal point and CommonRoad's own goal check
    (``goal.is_reached``) on the plan, and comfort (``planners.metrics.comfort``). Writes a PNG
    per scenario and a CommonRoad solution file (``CommonRoadSolutionWriter``) to ``--out``.

Every number is labelled "recorded (NGSIM via CommonRoad)".
"""
from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

import coplan
from coplan.candidates import LatticeConfig
from coplan.data.commonroad import plan_result_to_commonroad, write_solution
from coplan.errors import RouteWarning
from coplan.route import ego_route
from coplan.sim.commonroad import load_recording
from coplan.types import PlanState, Prediction
from coplan.viz import plot_plan, save_figure
from planners.metrics import collision_probability, comfort, progress
from predictors.baselines import ConstantVelocity
from predictors.metrics import PredictionMetrics

from _common import ExampleParser

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "commonroad"
FIXTURES = ROOT / "tests" / "fixtures" / "commonroad"
LABEL = "recorded (NGSIM via CommonRoad)"
PROTOCOLS = ("devkit-windows", "comtp-paper")
LATTICES = {"full": LatticeConfig, "standard": LatticeConfig.standard, "compact": LatticeConfig.compact}
FAR = 1.0e6  # [m] where a recorded vehicle absent at a step is put for the collision check (it cannot touch)


def default_scenarios() -> list[Path]:
    for folder in (SHARED, FIXTURES):
        files = sorted(folder.glob("*.xml")) if folder.is_dir() else []
        if files:
            return files
    return []


def make_predictor(name: str, ckpt: str | None):
    if name == "cv":
        return ConstantVelocity(num_modes=6)
    try:
        from predictors import load_pretrained
    except ImportError as exc:
        raise SystemExit(f"--predictor comtp needs predictors.load_pretrained(), which is not available: {exc}")
    try:
        return load_pretrained() if ckpt is None else load_pretrained(path=ckpt)
    except Exception as exc:  # CheckpointError, missing file, ...
        raise SystemExit(f"--predictor comtp: cannot load the Co-MTP checkpoint: {type(exc).__name__}: {exc}")


# ------------------------------------------------------------------------------ prediction
def predict_scenes(predictor, scenes) -> list[tuple]:
    """Run the predictor once per scene; per scene (pred [N,K,F,2], prob [N,K], gt [N,F,2], valid [N,F],
    types [N]) of its targets (``scene.target_indices``, as ``evaluate_predictor(targets="tagged")``)."""
    out = []
    for scene in scenes:
        pred = predictor.predict(scene)
        index = {agent_id: i for i, agent_id in enumerate(pred.agent_ids.tolist())}
        rows = scene.target_indices[scene.target_indices != scene.ego_index]
        cols = np.array([index[scene.fused.ids[r]] for r in rows], dtype=np.int64)
        out.append((pred.trajectories[cols], pred.probabilities[cols], scene.future[rows], scene.future_valid[rows],
                    scene.fused.types[rows]))
    return out


def score(batches: list[tuple], protocol: str) -> dict | None:
    """minADE / minFDE / MR of predicted batches under ``protocol`` (``PredictionMetrics``)."""
    if not batches:
        return None
    metric = PredictionMetrics(protocol)
    for traj, prob, gt, valid, types in batches:
        metric.update(traj, gt, prob, valid, types)
    return metric.compute()


def print_prediction(rows: list[tuple[str, dict]], targets: str) -> None:
    what = "every recorded vehicle with a full 5 s future" if targets == "full_future" else \
        "every recorded vehicle observed now (scored on its recorded future steps)"
    print(f"\nPrediction, {LABEL}: scenes every 0.2 s, targets: {what}, K=6 modes")
    head = (f"{'scenario':<22} {'predictor':<9} {'scenes':>6} {'agents':>6} | "
            f"{'devkit-windows':<14} {'minADE':>6} {'minFDE':>6} {'MR':>5} | {'comtp-paper':<11} {'minADE':>6} "
            f"{'minFDE':>6} {'MR':>5}")
    print(head)
    print("-" * len(head))
    for scenario, row in rows:
        dev, pap = row["devkit-windows"], row["comtp-paper"]
        if dev is None:
            print(f"{scenario:<22} {row['predictor']:<9} {0:>6} {0:>6} | no scene with a target (the recording "
                  f"is too short for this --targets)")
            continue
        print(f"{scenario:<22} {row['predictor']:<9} {row['scenes']:>6} {dev['count']:>6} | {'':<14} "
              f"{dev['minADE']:>6.2f} {dev['minFDE']:>6.2f} {dev['MR']:>5.2f} | {'':<11} {pap['minADE']:>6.2f} "
              f"{pap['minFDE']:>6.2f} {pap['MR']:>5.2f}")


# -------------------------------------------------------------------------------- planning
def plan_scenario(rec, predictor, refine: str, lattice: str):
    """Plan from the planning problem towards its goal points (``rec.goal_xy()``: inside the goal region,
    one per goal lanelet). The note says how the route gets there: along its lane, with lane changes,
    or (RouteWarning) to the lane point nearest a goal the lane graph does not reach."""
    scene = rec.scene(targets="none")
    goal = rec.goal_xy()
    config = coplan.PlanConfig(refine=refine, lattice=LATTICES[lattice]())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RouteWarning)
        route = ego_route(scene, goal_xy=goal, lookahead=config.route_lookahead)
        result = coplan.plan(scene, predictor=predictor, config=config, goal_xy=goal)
    note = "lane (no goal)" if goal is None else "goal"
    if route.lane_change is not None:
        n = abs(route.lane_change.lanes)
        note += f", {n} lane change{'s' if n > 1 else ''} {'left' if route.lane_change.lanes > 0 else 'right'}"
    if any(issubclass(w.category, RouteWarning) for w in caught):
        note += " (projected)"
    return scene, result, goal, note


def replay_check(rec, scene, result, goal_used) -> dict:
    """Open-loop check of the plan against the recorded traffic (log replay)."""
    plan = result.trajectory
    step = rec.initial_time_step
    dt_cr = float(rec.scenario.dt)
    horizon = min(plan.num_steps, int(np.floor((rec.last_time_step - step) * dt_cr / plan.dt + 1e-9)))
    ego = plan.states[:horizon]
    traffic = rec.recorded_traffic(step, steps=horizon, dt=plan.dt)
    xy = np.where(traffic["valid"][..., None], traffic["xy"], FAR)
    pred = Prediction(trajectories=xy[:, None], probabilities=np.ones((xy.shape[0], 1)), agent_ids=traffic["ids"],
                      dt=plan.dt, t0=plan.t0)
    now_xy = np.where(traffic["now_valid"][:, None], traffic["now_xy"], np.nan)
    hit = collision_probability(ego, (rec.ego_length, rec.ego_width), pred, traffic["sizes"],
                                agent_headings=traffic["heading"][:, None], initial_xy=now_xy,
                                initial_headings=traffic["now_heading"])
    s0 = rec.ego_plan_state()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RouteWarning)  # plan_scenario has reported it
        route = ego_route(scene, goal_xy=goal_used)
    s_end = route.frenet.project(plan.xy[-1:])[0]
    goal = rec.goal_xy()
    cr_traj = plan_result_to_commonroad(result, dt=dt_cr, initial_state=s0)
    reached = bool(rec.planning_problem is not None and any(
        rec.planning_problem.goal.is_reached(s) for s in cr_traj.state_list))
    comf = comfort(plan.states, plan.dt, initial_state=s0)
    first = float(hit.first_time)
    return {
        "horizon": horizon * plan.dt, "collision": float(hit.probability), "at_fault": float(hit.at_fault_probability),
        "first": first, "with": traffic["ids"][np.flatnonzero(hit.collides[:, 0])].tolist(),
        "progress": float(progress(s_end, route.ego_s)),
        "goal_dist": float(np.linalg.norm(plan.xy[-1] - goal, axis=-1).min()) if goal is not None else float("nan"),
        "reached": reached, "lon_accel": float(comf.worst[0]), "lat_accel": float(comf.worst[1]),
        "lon_jerk": float(comf.worst[4]), "jerk": float(comf.worst[5]), "comfortable": bool(comf.comfortable),
        "end_speed": float(plan.states[-1, PlanState.SPEED]), "trajectory": cr_traj,
    }


def print_planning(rows: list[tuple[str, dict, object, str]]) -> None:
    print(f"\nPlanning, {LABEL}: coplan.plan from the planning problem, open loop against the recorded traffic")
    head = (f"{'scenario':<22} {'towards':<30} {'solver':<14} {'replay[s]':>9} {'coll':>4} {'fault':>5} "
            f"{'progress[m]':>11} {'v_end':>5} {'goal[m]':>7} {'reached':>7} {'a_lon':>6} {'a_lat':>5} "
            f"{'j_lon':>6} {'|j|':>5} {'comfort':>7} {'ms':>5}")
    print(head)
    print("-" * len(head))
    for scenario, m, result, note in rows:
        m = {k: (0.0 if isinstance(v, float) and abs(v) < 5e-3 else v) for k, v in m.items()}  # no "-0.00"
        solver = f"{result.solver.solver}:{result.solver.status}"[:14]
        print(f"{scenario:<22} {note:<30} {solver:<14} {m['horizon']:>9.1f} {int(m['collision'] > 0):>4} "
              f"{int(m['at_fault'] > 0):>5} {m['progress']:>11.1f} {m['end_speed']:>5.1f} {m['goal_dist']:>7.1f} "
              f"{'yes' if m['reached'] else 'no':>7} {m['lon_accel']:>6.2f} {m['lat_accel']:>5.2f} "
              f"{m['lon_jerk']:>6.2f} {m['jerk']:>5.2f} {'yes' if m['comfortable'] else 'no':>7} "
              f"{1000 * result.timings['total']:>5.0f}")
        if m["collision"] > 0:
            print(f"{'':<22} collides with recorded vehicle(s) {m['with']} first at {m['first']:.1f} s")


def draw(rec, scene, result, metrics, path: Path) -> Path:
    fig, ax = plot_plan(scene, result, radius=55.0, title=f"{rec.scenario_id} ({LABEL}): plan vs recorded traffic")
    traffic = rec.recorded_traffic(rec.initial_time_step, steps=result.trajectory.num_steps, dt=result.trajectory.dt)
    for i in range(traffic["ids"].size):
        ok = traffic["valid"][i]
        if ok.any():
            ax.plot(traffic["xy"][i, ok, 0], traffic["xy"][i, ok, 1], ls=":", lw=1.0, color="0.35", zorder=5,
                    label="recorded future (replay)" if i == 0 else None)
    goal = rec.goal_xy()
    if goal is not None:
        ax.plot(goal[:, 0], goal[:, 1], marker="*", ms=14, color="gold", mec="k", zorder=9, ls="none",
                label="goal points (in the goal region, on its lanelets)")
    ax.legend(loc="upper right", fontsize=7)
    return save_figure(fig, path)


# -------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = ExampleParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", action="append", type=Path,
                        help="CommonRoad XML file (repeatable); default: every file in ../shared/data/commonroad, "
                             "else the test fixture")
    parser.add_argument("--predictor", choices=("cv", "comtp"), default="cv")
    parser.add_argument("--ckpt", default=None, help="Co-MTP checkpoint (default: the shipped one)")
    parser.add_argument("--targets", choices=("full_future", "observed"), default="full_future")
    parser.add_argument("--refine", choices=("osqp", "casadi", "none"), default="osqp")
    parser.add_argument("--lattice", choices=("auto",) + tuple(LATTICES), default="auto",
                        help="candidate lattice; auto: full with cv, standard (127 candidates) with comtp, whose "
                             "conditioned prediction on CPU scales with the candidate count")
    parser.add_argument("--every", type=int, default=None,
                        help="CommonRoad time steps between prediction scenes (default: one model step, 0.2 s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the ego's sensor model")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "commonroad_ngsim")
    args = parser.parse_args(argv)
    scenarios = args.scenario or default_scenarios()
    if not scenarios:
        parser.error("no CommonRoad scenario found; pass --scenario PATH")
    t_start = time.perf_counter()
    chosen = make_predictor(args.predictor, args.ckpt)
    baseline = ConstantVelocity(num_modes=6)
    predictors = [("cv", baseline)] + ([(args.predictor, chosen)] if args.predictor != "cv" else [])
    args.out.mkdir(parents=True, exist_ok=True)

    pred_rows, plan_rows = [], []
    pooled: dict[str, list] = {label: [] for label, _ in predictors}
    for path in scenarios:
        rec = load_recording(path, seed=args.seed)
        name = rec.scenario_id
        scenes = rec.scenes(every=args.every, targets=args.targets)
        for label, predictor in predictors:
            batches = predict_scenes(predictor, scenes)
            pooled[label] += batches
            pred_rows.append((name, {"predictor": label, "scenes": len(scenes),
                                     **{p: score(batches, p) for p in PROTOCOLS}}))
        lattice = args.lattice if args.lattice != "auto" else ("full" if args.predictor == "cv" else "standard")
        scene, result, goal_used, note = plan_scenario(rec, chosen, args.refine, lattice)
        metrics = replay_check(rec, scene, result, goal_used)
        plan_rows.append((name, metrics, result, note))
        png = draw(rec, scene, result, metrics, args.out / f"{name}.png")
        sol = write_solution(args.out, rec.scenario, rec.planning_problem_id, metrics["trajectory"],
                             computation_time=result.timings["total"])
        print(f"{name}: {len(rec.truth.ids) - 1} recorded road users, {rec.last_time_step + 1} steps of "
              f"{rec.scenario.dt:g} s, {len(scenes)} prediction scenes; wrote {png.name}, {sol.name}", flush=True)
    if len(scenarios) > 1:
        for label, _ in predictors:
            pred_rows.append(("all (pooled)", {"predictor": label, "scenes": len(pooled[label]),
                                               **{p: score(pooled[label], p) for p in PROTOCOLS}}))
    print_prediction(pred_rows, args.targets)
    print_planning(plan_rows)
    print(f"\n{len(scenarios)} scenario(s) in {time.perf_counter() - t_start:.1f} s; outputs in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
