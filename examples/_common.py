"""Shared helpers of the example scripts (not part of the library API).

* ``example_parser`` / ``predictor_from`` / ``output``: the common flags (``--predictor comtp|cv``,
  default the shipped Co-MTP checkpoint; ``--fresh-weights``; ``--out DIR``, default
  ``out/examples`` in the repository, which git ignores); ``ExampleParser``: the argparse parser of
  every example, with ``--threads N`` (torch intra-op threads, default 1, applied when parsed);
* ``scripted_run``: a SUMO run of a preset network with a dedicated ego (``EgoSpec``) and
  extra road users put exactly where a scenario needs them (``Extra``), recorded at 10 Hz;
* ``scene_at``: the planner's ``Scene`` at one frame of such a run, through the simulator's
  sensor and V2X models and the data path (``coplan.sim.online.scene_from_truth``), with
  or without the infrastructure;
* ``true_future``: the others' ground-truth futures at the planner's 5 Hz steps, to score a
  plan against what really happened (``coplan.api.report.truth_metrics``);
* ``dataset_root`` / ``fragment_samples``: a simulated TFD dataset (``--data`` or a fresh one)
  and the samples of each of its fragments.

Everything is deterministic per seed; SUMO and the network build write only to temporary
folders and ``out/``.
"""
from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coplan.cli import add_threads_option, set_threads

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "out" / "examples"


# ----------------------------------------------------------------------------- CLI
class ExampleParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with ``--threads N`` (``coplan.cli.add_threads_option``), which
    parsing applies (``coplan.cli.set_threads``) before the example imports torch."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        add_threads_option(self)

    def parse_known_args(self, args=None, namespace=None):
        parsed, rest = super().parse_known_args(args, namespace)
        set_threads(parsed.threads)
        return parsed, rest


def example_parser(description: str) -> ExampleParser:
    parser = ExampleParser(description=description)
    parser.add_argument("--predictor", default="comtp", choices=("comtp", "cv"),
                        help="comtp: the shipped Co-MTP checkpoint (default); cv: constant velocity")
    parser.add_argument("--fresh-weights", action="store_true",
                        help="with --predictor comtp: an UNTRAINED small Co-MTP (plumbing checks only)")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="output folder (default out/examples)")
    return parser


def predictor_from(args):
    """(predictor, label) of the parsed flags."""
    from predictors.named import load_predictor, predictor_label

    predictor = load_predictor(args.predictor, fresh_weights=args.fresh_weights)
    return predictor, predictor_label(predictor)


def output(args, name: str) -> Path:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    return out / name


class Timer:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0


# --------------------------------------------------------------------- networks
def network(preset: str):
    """``NetworkFiles`` of a preset, built (cached) under ``out/examples/.nets``."""
    from coplan.sim.networks import resolve_network

    return resolve_network(preset, DEFAULT_OUT / ".nets")


# ------------------------------------------------------------------ scripted runs
@dataclass(frozen=True)
class Extra:
    """One extra road user added through libsumo.

    id, route (SUMO edges), depart [s] SUMO time, depart_lane ("best", "free" or an index),
    depart_pos [m] ("base" or a number), depart_speed ("max" or m/s), vclass, length/width/
    height [m], max_speed [m/s]; ``stop_at_end`` [s]: stop at the end of its first edge for that
    long (a vehicle waiting there, e.g. to turn); ``person``: a pedestrian walking ``route``
    (edges with sidewalks; ``depart_pos`` along the first edge).
    """

    id: str
    route: tuple[str, ...]
    depart: float = 0.0
    depart_lane: str = "best"
    depart_pos: str = "base"
    depart_speed: str = "max"
    vclass: str = "passenger"
    length: float = 4.6
    width: float = 1.85
    height: float = 1.5
    max_speed: float = 13.9
    stop_at_end: float | None = None
    stop_lane: int | None = None
    person: bool = False
    walk_speed: float = 1.3


@dataclass
class Run:
    """A recorded scripted run: ``truth`` (GroundTruth, ``ego_id`` set), ``lights`` on the same
    frames, the network files, and the SUMO link states seen (``signal``: frame -> ego's next TLS state)."""

    truth: object
    lights: object
    net: object
    signal: dict = field(default_factory=dict)


def _kind(extra: Extra) -> str:
    return {"passenger": "car", "truck": "truck", "bus": "bus", "delivery": "van", "bicycle": "bicycle"}.get(
        extra.vclass, "car")


def scripted_run(net, duration: float, ego, extras: tuple[Extra, ...] = (), *, seed: int = 0, demand=None,
                 hold_phase: str | None = None, warmup: float = 0.0) -> Run:
    """Run SUMO with the ego (SUMO drives it, dataset mode) and ``extras``; record every frame.

    Args:
        net: ``NetworkFiles``.
        duration: [s] SUMO time to simulate (recorded from ``warmup`` on).
        ego: ``coplan.sim.traffic.EgoSpec``.
        extras: road users added at their departure through libsumo.
        demand: background traffic (``DemandConfig``; default none at all).
        hold_phase: SUMO signal-state letters ("g": permissive green, "G": protected; "Gg": either)
            the ego's first junction link must show; the signal is set to the first phase where it
            does and held for the whole run.
    """
    from coplan.sim.traffic import DemandConfig, DriverConfig, SumoSession, prepare_run

    demand = demand or DemandConfig(vehicle_rate=0.0, bicycle_rate=0.0, pedestrian_rate=0.0)
    folder = Path(tempfile.mkdtemp(prefix="coplan-example-"))
    try:
        routes, kinds, sizes, _ = prepare_run(net, duration + warmup, demand=demand, drivers=DriverConfig(), seed=seed,
                                              warmup=0.0, ego=ego, folder=folder)
        for x in extras:
            kinds[x.id] = "pedestrian" if x.person else _kind(x)
            sizes[x.id] = (0.5, 0.5, 1.75) if x.person else (x.length, x.width, x.height)
        with SumoSession(net, routes, seed=seed, kinds=kinds, sizes=sizes) as sim:
            ls = sim.libsumo
            pending = sorted(extras, key=lambda x: x.depart)
            held = False
            signal = {}
            while sim.time < warmup + duration - 1e-6:
                while pending and pending[0].depart <= sim.time + 1e-6:
                    _add(ls, pending.pop(0))
                sim.step(record=sim.time >= warmup - 1e-6)
                if hold_phase and not held and ego.id in ls.vehicle.getIDList():
                    held = _hold_phase(ls, ego.id, hold_phase)
                if ego.id in ls.vehicle.getIDList():
                    tls = ls.vehicle.getNextTLS(ego.id)
                    signal[len(sim.recorder.frames) - 1] = tls[0][3] if tls else ""
            truth = sim.recorder.truth(ego_id=ego.id, dt=0.1)
            lights = sim.recorder.lights()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return Run(truth=truth, lights=lights, net=net, signal=signal)


def _add(ls, x: Extra) -> None:
    if x.person:
        ls.person.add(x.id, x.route[0], float(x.depart_pos if x.depart_pos != "base" else 0.0))
        ls.person.appendWalkingStage(x.id, list(x.route), -1, speed=x.walk_speed)
        return
    vtype = f"vt_{x.id}"
    ls.vehicletype.copy("DEFAULT_VEHTYPE", vtype)
    ls.vehicletype.setVehicleClass(vtype, x.vclass)
    ls.vehicletype.setLength(vtype, x.length)
    ls.vehicletype.setWidth(vtype, x.width)
    ls.vehicletype.setHeight(vtype, x.height)
    ls.vehicletype.setMaxSpeed(vtype, x.max_speed)
    ls.route.add(f"r_{x.id}", list(x.route))
    ls.vehicle.add(x.id, f"r_{x.id}", typeID=vtype, departLane=str(x.depart_lane), departPos=str(x.depart_pos),
                   departSpeed=str(x.depart_speed))
    if x.stop_at_end is not None:
        edge = x.route[0]
        lane = x.stop_lane if x.stop_lane is not None else ls.edge.getLaneNumber(edge) - 1
        ls.vehicle.setStop(x.id, edge, pos=ls.lane.getLength(f"{edge}_{lane}") - 1.0, laneIndex=lane,
                           duration=x.stop_at_end)


def _hold_phase(ls, ego_id: str, letter: str) -> bool:
    tls = ls.vehicle.getNextTLS(ego_id)
    if not tls:
        return False
    tls_id, link_index = tls[0][0], tls[0][1]
    logic = ls.trafficlight.getAllProgramLogics(tls_id)[0]
    for k, phase in enumerate(logic.phases):
        if phase.state[link_index] in letter:
            ls.trafficlight.setPhase(tls_id, k)
            ls.trafficlight.setPhaseDuration(tls_id, 1e5)
            return True
    return False


# ------------------------------------------------------------------ scenes
def online_context(net):
    from coplan.sim.online import OnlineContext

    return OnlineContext.from_network(net)


def scene_at(run: Run, context, frame: int, *, link=None, infrastructure: bool = True, intentions: bool = True,
             seed: int = 0):
    """The planner's Scene at ``frame`` of ``run`` (16 x 0.2 s history; no ground-truth future).

    ``infrastructure=False``: the vehicle's own view only (no infrastructure, no intentions).
    Each call draws the sensors afresh from ``seed``.
    """
    from coplan.data.v2x import V2XLinkConfig
    from coplan.sim.online import OnlineConfig, scene_from_truth

    link = link or V2XLinkConfig()
    config = OnlineConfig(use_infrastructure=infrastructure, intentions=infrastructure and intentions)
    n = config.history_frames(link) if infrastructure else config.window_frames
    start = max(0, frame + 1 - n)
    history = run.truth.window(start, frame + 1)
    lights = run.lights.window(start, frame + 1)
    future = run.truth.window(max(0, frame - link.delay_steps(0.1)), run.truth.num_frames) if intentions else None
    return scene_from_truth(history, lights, context, link, np.random.default_rng(seed), config=config,
                            future_truth=future, scene_id=f"{'v2x' if infrastructure else 'vehicle-only'}@{frame}")


def true_future(truth, frame: int, steps: int = 25, stride: int = 2, exclude: tuple[str, ...] = ()):
    """The others' true future after ``frame``: (ids [A], xy [A,steps,2], valid [A,steps], sizes [A,2]).

    Point i is raw frame ``frame + stride * (i + 1)``; the ego and ``exclude`` are left out.
    """
    frames = frame + stride * np.arange(1, steps + 1)
    inside = frames < truth.num_frames
    f = np.minimum(frames, truth.num_frames - 1)
    keep = np.array([i != truth.ego_id and i not in exclude for i in truth.ids.tolist()])
    keep &= truth.present[:, f].any(axis=1)
    xy = truth.xy[keep][:, f]
    valid = truth.present[keep][:, f] & inside[None, :]
    return truth.ids[keep], xy, valid, truth.sizes[keep, :2]


def truth_ids_of_scene(scene, run: Run, frame: int, tol: float = 1.5) -> dict[str, str]:
    """Fused track id -> true SUMO id, by the nearest true position at ``frame`` (within ``tol`` m)."""
    t = run.truth
    present = np.flatnonzero(t.present[:, frame])
    out = {}
    for a in np.flatnonzero(scene.fused.valid[:, -1]):
        d = np.linalg.norm(t.xy[present, frame] - scene.fused.xy[a, -1], axis=-1)
        if d.size and d.min() < tol:
            out[str(scene.fused.ids[a])] = str(t.ids[present[int(np.argmin(d))]])
    return out


def heading_of(points: np.ndarray) -> float:
    d = points[-1] - points[0]
    return math.atan2(d[1], d[0])


# ------------------------------------------------------------- V2X vs vehicle-only
@dataclass
class Comparison:
    """One planning instant: the V2X and the vehicle-only scene, their plans and truth metrics."""

    frame: int
    focus_status: str  # "hidden" / "seen" / "absent": the focus agent in the V2X scene now
    scenes: dict  # "V2X" / "vehicle-only" -> Scene
    results: dict  # -> PlanResult
    metrics: dict  # -> coplan.api.report.truth_metrics dict
    focus_distance: dict  # -> [m] smallest true distance of the plan to the focus agent


def compare_v2x(run: Run, context, frames, predictor, config, goal_xy, focus: str, *, seed: int = 0,
                link=None) -> list[Comparison]:
    """Plan each frame with V2X and vehicle-only (``coplan.data.intentions.vehicle_only`` of the
    same sensed scene) and score both plans against the run's ground truth."""
    import coplan
    from coplan.api.report import truth_metrics
    from coplan.data.intentions import vehicle_only
    from coplan.viz import hidden_from_vehicle

    truth = run.truth
    e = truth.ego_index
    out = []
    for f in frames:
        v2x = scene_at(run, context, f, seed=seed, link=link)
        names = truth_ids_of_scene(v2x, run, f)
        hidden = {names.get(str(v2x.fused.ids[h])) for h in hidden_from_vehicle(v2x)}
        status = "hidden" if focus in hidden else ("seen" if focus in names.values() else "absent")
        ids, xy, valid, sizes = true_future(truth, f)
        k = list(ids).index(focus) if focus in ids else None
        comp = Comparison(f, status, {}, {}, {}, {})
        for kind, scene in (("V2X", v2x), ("vehicle-only", vehicle_only(v2x))):
            result = coplan.plan(scene, predictor, config, goal_xy=goal_xy)
            comp.scenes[kind], comp.results[kind] = scene, result
            comp.metrics[kind] = truth_metrics(result.trajectory, truth.sizes[e, :2], xy, valid, sizes, 0.2,
                                               others_ids=ids)
            comp.focus_distance[kind] = float("inf") if k is None else float(
                np.where(valid[k], np.linalg.norm(xy[k] - result.trajectory.xy, axis=-1), np.inf).min())
        out.append(comp)
    return out


def print_comparisons(comps: list[Comparison], run: Run, centre: np.ndarray, focus_name: str) -> None:
    truth = run.truth
    e = truth.ego_index
    print(f"{'frame':>5} {'ego d[m]':>8} {'v[m/s]':>6} {focus_name:>10} {'plan':>12} {'cand v_end':>10} "
          f"{'prog[m]':>7} {'v_end':>5} {'min d ' + focus_name + '[m]':>16} {'collision':>9} {'min TTC[s]':>10}")
    for c in comps:
        for kind in ("V2X", "vehicle-only"):
            r, m = c.results[kind], c.metrics[kind]
            print(f"{c.frame:>5} {np.linalg.norm(truth.xy[e, c.frame] - centre):8.1f} "
                  f"{np.hypot(*truth.states[e, c.frame, 3:5]):6.1f} {c.focus_status:>10} {kind:>12} "
                  f"{r.candidates.states[r.chosen_index, -1, 3]:10.1f} {m['progress_m']:7.1f} {m['end_speed']:5.1f} "
                  f"{c.focus_distance[kind]:16.1f} {'YES ' + ','.join(m['collision_agents']) if m['collision'] else 'no':>9} "
                  f"{m['min_ttc_s']:10.2f}")


def draw_comparison(comp: Comparison, run: Run, focus: str, path, *, title: str, centre, radius: float = 48.0):
    """(a) both sensor views, (b) the V2X plan, (c) the vehicle-only plan, with the focus agent's true future."""
    from coplan.viz import plot_plan, plot_scene, save_figure

    plt = pyplot()
    truth = run.truth
    fig, axes = plt.subplots(1, 3, figsize=(21, 7))
    view = dict(radius=radius, centre=np.asarray(centre, dtype=np.float64))
    plot_scene(comp.scenes["V2X"], axes[0], **view,
               title=f"(a) frame {comp.frame}: vehicle view (blue) vs infrastructure (orange)")
    i = list(truth.ids).index(focus)
    f = comp.frame
    for ax, kind, tag in ((axes[1], "V2X", "b"), (axes[2], "vehicle-only", "c")):
        result = comp.results[kind]
        plot_plan(comp.scenes[kind], result, ax, colorbar=False, views=False, **view,
                  title=f"({tag}) {kind} plan: end speed {result.trajectory.states[-1, 3]:.1f} m/s, "
                        f"min distance to the {focus} {comp.focus_distance[kind]:.1f} m")
        sl = slice(f + 2, f + 51, 2)
        fut = truth.xy[i, sl][truth.present[i, sl]]
        ax.plot(fut[:, 0], fut[:, 1], "k:", lw=1.6, label=f"{focus}: true future")
        ax.legend(loc="upper right", fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


# ----------------------------------------------------------------------------- simulated datasets
def dataset_root(data: Path | None, tmp: str | Path, scenes: int, seed: int) -> Path:
    """``data`` when given, else a fresh ``coplan.sim`` dataset of ``scenes`` signalised_4way scenes in ``tmp``."""
    if data is not None:
        return data
    from coplan.sim.dataset import simulate_dataset

    t0 = time.perf_counter()
    report = simulate_dataset(Path(tmp) / "sim", scenes, seed=seed)
    print(f"simulated {sum(report.scenes.values())} scenes (signalised_4way, seed {seed}) "
          f"in {time.perf_counter() - t0:.1f} s")
    return report.out


def fragment_samples(root: Path):
    """Yield (split, scene id, samples) for every fragment of a TFD root, train then val (a missing split is skipped)."""
    from coplan.data import TFDDataset, build_samples, segment_map
    from coplan.errors import LayoutError

    ds = TFDDataset(root)
    for split in ("train", "val"):
        try:
            ids = ds.scene_ids(split)
        except LayoutError:  # small simulations may have no val split
            continue
        for sid in ids:
            fragment = ds.load(sid, split)
            yield split, sid, build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id))).samples
