"""The closed-loop benchmark behind ``coplan benchmark closed-loop``: planner rows driving the ego
through the scenario categories of ``coplan.sim.scenarios`` in the reactive SUMO co-simulation,
with and without a V2X delay, with confidence intervals.

Which predictor, which scene and which ``PlanConfig`` make each row (``CLOSED_LOOP_ROWS``); the
episode loop and the online scenes live in ``coplan.sim.closed_loop`` / ``coplan.sim.online``, the
episode metrics and the bootstrap in ``planners.closed_loop_metrics``; this module brings them
together. It is part of the package (not of ``bench/``) because the ``coplan`` command runs it::

    bench = run_closed_loop_benchmark(36, seed=1, rows=("a", "e"), delays=(0.0,), workers=2)
    bench.summary[("a", "on", 0.0, "all")]["success_ci"]       # [low, high]
    Path("closed_loop.json").write_text(json.dumps(bench.as_json()))
    print(markdown_tables(bench.as_json()))                    # the README tables, from the JSON

**Two questions, two row sets.** Rows a-d and the oracle o are planners; each runs once per
safety setting asked for (``safety``: "on" is the shipped planner with its safety layer, "off"
``SafetyConfig.off()``, so that the prediction alone decides; "default": the ``PlanConfig`` as
given). Row e (SUMO drives) has no planner and runs once (safety "-").

**Reproducible.** Every episode starts from fresh planner state: the process's refiners are
dropped (``coplan.api.reset_refiners``: OSQP keeps its workspace, adapted step size and warm
start across calls, which made an episode depend on the episodes run before it in the same
worker), the driver and its planner function are built anew and a Co-MTP predictor is a fresh
copy of the loaded one (its last-scene encoding cache), and no ``deadline_ms`` is allowed (a
deadline makes the plan depend on the machine's load). So a record depends only on its scenario,
row, safety and delay: the same seed gives the same records whatever ``workers`` and the load
(``deterministic_record`` drops the wall-clock fields that cannot be equal). Each record holds a
SHA-1 of the ego's driven track, so "identical" covers the whole trajectory, not only the metrics.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import inspect
import json
import logging
import math
import re
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

from coplan.data.v2x import V2XLinkConfig
from coplan.errors import ConfigError, CoplanError, ShapeError
from coplan.api import PlanConfig, default_predictor, plan, reset_refiners
from coplan.sim.closed_loop import (CATEGORIES, ClosedLoopConfig, EgoDriver, make_scenarios, network_files,
                                    online_context, run_episode)
from coplan.types import AgentState, Prediction, Scene, Trajectory
from planners.closed_loop_metrics import (CI_COLUMNS, SUMMARY_COLUMNS, EpisodeMetrics, ego_plan_states,
                                          episode_metrics, summarize)
from predictors.base import Predictor
from predictors.comtp import CoMTPConfig, CoMTPPredictor
from predictors.comtp.checkpoint import CheckpointError, load_pretrained
from predictors.oracle import GroundTruthFuture

log = logging.getLogger(__name__)

#: row -> what it is (the benchmark table's legend)
CLOSED_LOOP_ROWS: dict[str, str] = {
    "a": "constant velocity (6 modes), fused V2X history",
    "b": "Co-MTP, vehicle view only (no infrastructure tracks, no intentions), unconditioned",
    "c": "Co-MTP, V2X history (fused), no intentions, unconditioned (one prediction for all candidates)",
    "d": "Co-MTP full: fused history + infrastructure intentions + candidate-conditioned prediction",
    "e": "IDM ego: SUMO drives it (its IDM car-following, junction model and red lights), no planner",
    "o": "oracle: the planner on the others' ground-truth futures (the SUMO look-ahead's truth, one mode with "
         "p = 1, GroundTruthFuture), fused V2X history: the upper bound of prediction",
}
COMTP_ROWS = ("b", "c", "d")
PLANNER_ROWS = ("a", "b", "c", "d", "o")
#: safety settings of the planner rows: "on" the safety layer (``PlanConfig.safety``, the default users get),
#: "off" ``SafetyConfig.off()`` (the prediction alone decides), "default" the given ``PlanConfig`` untouched
SAFETY_SETTINGS = ("on", "off", "default")
ALL = "all"  # the category of the overall summary rows


class Unconditioned:
    """A predictor seen without the ego's candidates: it predicts once, unconditioned, and the
    same ``[A,K,F,2]`` prediction is broadcast to all C candidates (``[C,A,K,F,2]``)."""

    def __init__(self, predictor: Predictor):
        self.predictor = predictor
        self.num_modes = getattr(predictor, "num_modes", None)
        self.future_steps = getattr(predictor, "future_steps", None)

    def predict(self, scene: Scene, ego_plans: Trajectory | np.ndarray | None = None) -> Prediction:
        pred = self.predictor.predict(scene, None)
        if ego_plans is None:
            return pred
        states = ego_plans.states if isinstance(ego_plans, Trajectory) else np.asarray(ego_plans)
        if states.ndim != 3:
            raise ShapeError(f"ego_plans must be [C,F,k], got shape {states.shape}")
        c = states.shape[0]
        return Prediction(trajectories=np.broadcast_to(pred.trajectories, (c,) + pred.trajectories.shape).copy(),
                          probabilities=np.broadcast_to(pred.probabilities, (c,) + pred.probabilities.shape).copy(),
                          agent_ids=pred.agent_ids, dt=pred.dt, t0=pred.t0)


#: whether this build's ``plan`` keeps the previous plan's choice (``plan(..., previous=PlanResult)``,
#: hysteresis, with the safety layer); resolved by name so that the benchmark runs on builds with and without it
PLAN_TAKES_PREVIOUS = "previous" in inspect.signature(plan).parameters


class ClosedLoopPlanFn:
    """``(scene, goal_xy) -> Trajectory``: ``plan`` with a fixed predictor and config (the
    ``coplan.sim.closed_loop.PlannerFn`` of a benchmark row).

    It holds the episode's last ``PlanResult`` and passes it as ``previous`` where ``plan``
    takes one (``PLAN_TAKES_PREVIOUS``: hysteresis); so one instance drives one episode
    (``closed_loop_planner`` builds a new one each time).
    """

    def __init__(self, predictor: Predictor | None, config: PlanConfig):
        self.predictor = predictor
        self.config = config
        self.previous = None  # the PlanResult of the previous call in this episode

    def __call__(self, scene: Scene, goal_xy: np.ndarray) -> Trajectory:
        kw = {"previous": self.previous} if PLAN_TAKES_PREVIOUS else {}
        result = plan(scene, self.predictor, self.config, goal_xy=goal_xy, **kw)
        self.previous = result
        return result.trajectory


def plan_config_for(config: PlanConfig, safety: str) -> PlanConfig:
    """``config`` with the safety layer of a ``SAFETY_SETTINGS`` entry ("default": ``config`` itself).

    Raises ConfigError for an unknown setting, and for "on" / "off" when this build's ``PlanConfig``
    has no ``safety`` field (the safety layer, ``planners.safety``).
    """
    if safety not in SAFETY_SETTINGS:
        raise ConfigError(f"safety: expected one of {SAFETY_SETTINGS}, got {safety!r}")
    if safety == "default":
        return config
    if "safety" not in {f.name for f in dataclasses.fields(PlanConfig)}:
        raise ConfigError(f"safety {safety!r}: this build's PlanConfig has no safety layer (PlanConfig.safety); "
                          f"run with safety 'default'")
    from planners.safety import SafetyConfig  # the safety layer, where this build has it

    return dataclasses.replace(config, safety=SafetyConfig() if safety == "on" else SafetyConfig.off())


def closed_loop_planner(row: str, predictor: Predictor | None = None, config: PlanConfig = PlanConfig()):
    """The ``coplan.sim.closed_loop.EgoDriver`` of a benchmark row (``CLOSED_LOOP_ROWS``), built anew.

    Args:
        row:       "a" .. "e" or "o".
        predictor: the Co-MTP predictor of rows b, c, d (e.g. ``predictors.load_pretrained()``;
                   required there, ignored by a, e and o). Row d uses it as it is (its variant
                   decides whether it reads the plans and the intentions); b and c wrap it in
                   ``Unconditioned``.
        config:    the planner's ``PlanConfig`` (rows a-d, o).
    Raises:
        ConfigError: an unknown row, or a Co-MTP row without a predictor.
    """
    if row not in CLOSED_LOOP_ROWS:
        raise ConfigError(f"row: expected one of {sorted(CLOSED_LOOP_ROWS)}, got {row!r}")
    if row == "e":
        return EgoDriver(name=row, planner=None, use_infrastructure=False, intentions=False)
    if row == "a":
        return EgoDriver(name=row, planner=ClosedLoopPlanFn(default_predictor(), config), use_infrastructure=True)
    if row == "o":
        return EgoDriver(name=row, planner=ClosedLoopPlanFn(GroundTruthFuture(), config), use_infrastructure=True,
                         ground_truth_future=True)
    if predictor is None:
        raise ConfigError(f"row {row!r} needs a Co-MTP predictor (predictors.load_pretrained())")
    if row == "b":
        return EgoDriver(name=row, planner=ClosedLoopPlanFn(Unconditioned(predictor), config),
                         use_infrastructure=False)
    if row == "c":
        return EgoDriver(name=row, planner=ClosedLoopPlanFn(Unconditioned(predictor), config),
                         use_infrastructure=True)
    return EgoDriver(name=row, planner=ClosedLoopPlanFn(predictor, config), use_infrastructure=True, intentions=True)


def closed_loop_metrics(trace, map_data=None):
    """``planners.closed_loop_metrics.EpisodeMetrics`` of a ``coplan.sim.closed_loop.EpisodeTrace``.

    The ego's recorded track while it is in the net becomes ``PlanState`` rows; every other
    road user is an "other" over its present frames; ``map_data`` gives the drivable area and
    the junctions (None: the scenario network's map).
    """
    truth = trace.truth
    i = truth.ego_index
    if i is None:
        raise ConfigError(f"trace of scenario {trace.scenario.index}: the ego is not in its truth")
    frames = np.flatnonzero(truth.present[i])
    n = int(frames[-1]) + 1 if frames.size else 1
    st = truth.states[i, :n]
    ego = ego_plan_states(st[:, :2], st[:, AgentState.HEADING], st[:, AgentState.VX:AgentState.VY + 1], truth.dt)
    others = np.flatnonzero(np.arange(truth.num_agents) != i)
    if map_data is None:
        map_data = online_context(network_files(trace.scenario.net)).map
    return episode_metrics(
        ego, trace.ego_size, truth.dt, truth.states[others, :n, :2], truth.states[others, :n, AgentState.HEADING],
        truth.sizes[others, :2], truth.present[others, :n], route_xy=trace.route_xy, goal_s=trace.goal_s,
        map_data=map_data, tls_distance=trace.tls_distance[:n], tls_state=trace.tls_state[:n],
        lane_lateral=trace.lane_lateral[:n], lane_width=trace.lane_width[:n], others_ids=truth.ids[others])


def ego_track_digest(trace) -> str:
    """SHA-1 of the ego's driven track (its states and presence over the episode's frames)."""
    truth = trace.truth
    i = truth.ego_index
    blob = np.ascontiguousarray(truth.states[i], dtype=np.float64).tobytes() + truth.present[i].tobytes()
    return hashlib.sha1(blob).hexdigest()


#: the fields of an episode record that hold wall-clock times (they differ between runs)
TIMING_KEY = "timing"


def deterministic_record(record: dict) -> dict:
    """An episode record without its wall-clock ``timing`` (what must be equal between runs)."""
    return {k: v for k, v in record.items() if k != TIMING_KEY}


# ----------------------------------------------------------------------------- workers
_BENCH_WORKER: dict = {}


def _bench_init(ckpts: dict, fresh_weights: bool, plan_config: PlanConfig, torch_threads: int | None) -> None:
    _BENCH_WORKER.clear()
    _BENCH_WORKER.update(ckpts=dict(ckpts), fresh=fresh_weights, plan_config=plan_config, predictors={})
    if torch_threads is not None:
        import torch

        torch.set_num_threads(int(torch_threads))


def _bench_predictor(row: str):
    """(predictor, weights label) of a Co-MTP row, loaded once per worker and checkpoint."""
    path = _BENCH_WORKER["ckpts"].get(row)
    key = str(path) if path else ("fresh" if _BENCH_WORKER["fresh"] else "pretrained")
    if key not in _BENCH_WORKER["predictors"]:
        if path:
            pred, label = load_pretrained(path=path), str(path)
        elif _BENCH_WORKER["fresh"]:
            pred, label = CoMTPPredictor.from_config(CoMTPConfig.small(), seed=0), "fresh (UNTRAINED) small config"
        else:
            try:
                pred, label = load_pretrained(), "pretrained (shipped small)"
            except CheckpointError as exc:
                raise ConfigError(f"row {row!r}: {exc}; pass a checkpoint (--ckpt-{row} PATH), or --fresh-weights "
                                  f"to check the plumbing with an untrained model") from exc
        _BENCH_WORKER["predictors"][key] = (pred, label)
    return _BENCH_WORKER["predictors"][key]


def _fresh_driver(row: str, safety: str) -> tuple[EgoDriver, str | None]:
    """The row's driver with fresh planner state (module docstring), and its weights label."""
    reset_refiners()
    predictor, weights = None, None
    if row in COMTP_ROWS:
        loaded, weights = _bench_predictor(row)
        predictor = copy.deepcopy(loaded)  # no cache of the previous episode's scenes
    config = plan_config_for(_BENCH_WORKER["plan_config"], safety) if row in PLANNER_ROWS else PlanConfig()
    return closed_loop_planner(row, predictor, config), weights


def _bench_task(task: tuple) -> dict:
    """One episode of the benchmark in this worker: its JSON-ready record (and its GIF with ``render``)."""
    row, safety, delay, scenario, closed_loop, nets_dir, render = task
    t0 = time.perf_counter()
    head = {"row": row, "safety": safety, "delay": delay, "category": scenario.category,
            "scenario": scenario.as_dict()}
    weights = None
    try:
        driver, weights = _fresh_driver(row, safety)
        trace = run_episode(driver, scenario, V2XLinkConfig(delay=delay), closed_loop, nets_dir=nets_dir)
        t_metrics = time.perf_counter()
        metrics = closed_loop_metrics(trace)
        metrics_s = time.perf_counter() - t_metrics
    except Exception as exc:  # one broken episode must not end a long benchmark: recorded, counted in "errors"
        log.warning("closed-loop episode %d row %s safety %s delay %g raised %r", scenario.index, row, safety,
                    delay, exc)
        return {**head, "weights": weights, "status": "error", "reason": f"{type(exc).__name__}: {exc}",
                "error_type": type(exc).__name__, "traceback": traceback.format_exc(),
                TIMING_KEY: {"wall_s": time.perf_counter() - t0}}
    timing = {"wall_s": time.perf_counter() - t0, "metrics_s": metrics_s, "plan_calls_s": trace.plan_times.tolist(),
              **{f"{k}_s": v for k, v in trace.timings.items()}}
    if render is not None:  # not in wall_s: the GIF is not part of the episode
        _render(trace, render, closed_loop)
    return {**head, "weights": weights,
            "status": "goal" if trace.reached_goal else ("failed" if trace.failed else "timeout"),
            "reason": trace.reason, "error_type": trace.error_type, "duration_s": trace.duration,
            "plan_calls": int(trace.plan_times.size), "metrics": metrics.as_dict(),
            "sumo_collisions": [list(c) for c in trace.sumo_collisions], "ego_track_sha1": ego_track_digest(trace),
            TIMING_KEY: timing}


def _render(trace, path: str, closed_loop: ClosedLoopConfig) -> None:
    """The episode as a GIF (``coplan.viz.animate_episode``); a rendering error is logged, not raised."""
    try:
        from coplan.viz import animate_episode

        actors = [a.id for a in trace.scenario.actors]
        animate_episode(trace.truth, online_context(network_files(trace.scenario.net)).map, path,
                        highlight=actors, route_xy=trace.route_xy, goal_xy=trace.goal_xy,
                        title=f"{trace.scenario.category} (scenario {trace.scenario.index}), row {trace.driver}")
    except Exception as exc:  # noqa: BLE001 -- the GIF is optional; the record stands without it
        log.warning("rendering %s failed: %r", path, exc)


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class ClosedLoopBenchmark:
    """Result of ``run_closed_loop_benchmark``: per-episode ``records`` (dicts, task order) and the
    ``summary`` rows ``(row, safety, delay, category) -> planners.closed_loop_metrics.summarize``
    dict (category ``"all"``: every category together); ``config`` is JSON-ready."""

    records: list
    summary: dict
    config: dict

    def as_json(self) -> dict:
        return {"config": self.config,
                "summary": [{"row": r, "safety": s, "delay": d, "category": c, **v}
                            for (r, s, d, c), v in self.summary.items()],
                "episodes": self.records}

    def markdown(self) -> str:
        """``markdown_tables`` of this result."""
        return markdown_tables(self.as_json())


def _summarize(records: list, confidence: float = 0.95) -> dict:
    """(row, safety, delay, category) -> summary, for each category and ``ALL``, in record order."""
    groups: dict[tuple, list] = {}
    for x in records:
        for cat in (x["category"], ALL):
            groups.setdefault((x["row"], x["safety"], x["delay"], cat), []).append(x)
    out = {}
    for key in sorted(groups, key=lambda k: (k[0], k[1], k[2], k[3] != ALL, k[3])):
        recs = [x for x in groups[key] if x["status"] != "error"]
        errors = len(groups[key]) - len(recs)
        out[key] = summarize([EpisodeMetrics.from_dict(x["metrics"]) for x in recs],
                             [np.asarray(x[TIMING_KEY]["plan_calls_s"]) for x in recs],
                             failed=[x["status"] == "failed" for x in recs],
                             wall_times=[x[TIMING_KEY]["wall_s"] for x in recs], errors=errors,
                             confidence=confidence)
    return out


def run_closed_loop_benchmark(scenarios: int, seed: int, *, rows=("a", "b", "c", "d", "e", "o"),
                              delays=(0.0, 0.5), safety=("default",), workers: int = 1, ckpts: dict | None = None,
                              fresh_weights: bool = False, plan_config: PlanConfig = PlanConfig(),
                              closed_loop: ClosedLoopConfig | None = None, categories=None, nets_dir=None,
                              torch_threads: int | None = 1, render: str | Path | None = None,
                              progress: bool = False) -> ClosedLoopBenchmark:
    """The closed-loop benchmark: every row x safety x delay on the same held-out scenarios.

    Args:
        scenarios:     number of scenarios (``coplan.sim.scenarios.make_scenarios``; the categories
                       take turns, so 200 give >= 33 per category).
        seed:          benchmark seed (scenario seeds are derived from it, never 101-103 / 901-903).
        rows:          subset of ``CLOSED_LOOP_ROWS``.
        delays:        V2X delays [s] (whole 0.1 s frames).
        safety:        ``SAFETY_SETTINGS`` the planner rows run with (each gives a row set); row e
                       runs once.
        workers:       processes, one SUMO each (1: in this process).
        ckpts:         row -> Co-MTP checkpoint path for rows b / c / d (default ``load_pretrained()``).
        fresh_weights: rows b / c / d without a checkpoint use an UNTRAINED small Co-MTP (plumbing
                       checks only; each record says so in ``weights``).
        plan_config:   the planner's ``PlanConfig`` (no ``deadline_ms``: results would depend on the load).
        closed_loop:   ``ClosedLoopConfig`` (default: the scenarios' episode lengths).
        categories:    scenario categories (default all of ``CATEGORIES``).
        torch_threads: torch intra-op threads per worker (None: leave torch's default).
        render:        a folder: one GIF per category (its first scenario, the first of ``rows`` that
                       drives, the first delay and safety setting), ``{category}.gif``.
    Returns:
        ``ClosedLoopBenchmark`` (records in task order: scenario, row, safety, delay).
    Raises:
        ConfigError: bad rows / delays / safety / workers / checkpoints, a deadline.
        CoplanError: a worker process died (an episode that raises is recorded, status "error").
    """
    rows = tuple(rows)
    bad = [r for r in rows if r not in CLOSED_LOOP_ROWS]
    if bad or not rows:
        raise ConfigError(f"rows: expected a non-empty subset of {sorted(CLOSED_LOOP_ROWS)}, got {list(rows)}")
    delays = tuple(float(d) for d in delays)
    if not delays or any(not np.isfinite(d) or d < 0 for d in delays):
        raise ConfigError(f"delays: expected delays >= 0 s, got {list(delays)}")
    safety = tuple(safety)
    if not safety or any(s not in SAFETY_SETTINGS for s in safety) or len(set(safety)) != len(safety):
        raise ConfigError(f"safety: expected distinct settings among {SAFETY_SETTINGS}, got {list(safety)}")
    if any(r in PLANNER_ROWS for r in rows):
        for s in safety:
            plan_config_for(plan_config, s)  # fails early on a build without the safety layer
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers: expected an int >= 1, got {workers!r}")
    if plan_config.deadline_ms is not None:
        raise ConfigError(f"plan_config.deadline_ms={plan_config.deadline_ms}: a deadline makes the plans depend on "
                          f"the machine's load; the benchmark runs without one")
    ckpts = {k: v for k, v in (ckpts or {}).items() if v}
    unknown = sorted(set(ckpts) - set(COMTP_ROWS))
    if unknown:
        raise ConfigError(f"ckpts: checkpoints are for rows {COMTP_ROWS}, got rows {unknown}")
    closed_loop = ClosedLoopConfig() if closed_loop is None else closed_loop
    scen = make_scenarios(scenarios, seed, categories=None if categories is None else tuple(categories),
                          nets_dir=nets_dir)
    settings = [(r, s) for r in rows for s in (safety if r in PLANNER_ROWS else ("-",))]
    render_dir = None if render is None else Path(render)
    if render_dir is not None:
        render_dir.mkdir(parents=True, exist_ok=True)
    first_of = {}
    for s in scen:
        first_of.setdefault(s.category, s.index)
    tasks = []
    for s in scen:
        for r, sf in settings:
            for d in delays:
                gif = None
                if (render_dir is not None and first_of[s.category] == s.index and (r, sf) == settings[0]
                        and d == delays[0]):
                    gif = str(render_dir / f"{s.category}.gif")
                tasks.append((r, sf, d, s, closed_loop, nets_dir, gif))
    init = (ckpts, fresh_weights, plan_config, torch_threads)
    records, pool = [], None
    if workers == 1:
        _bench_init(*init)
        results = map(_bench_task, tasks)
    else:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_bench_init,
                                   initargs=init)
        results = pool.map(_bench_task, tasks)
    try:
        for rec in tqdm(results, total=len(tasks), disable=not progress, desc="closed loop", unit="episode"):
            records.append(rec)
    except BrokenProcessPool as exc:  # a worker process died (a crash inside SUMO or torch, or the OOM killer)
        task = tasks[len(records)]
        raise CoplanError(f"a benchmark worker died after {len(records)} of {len(tasks)} episodes (the next in order: "
                          f"scenario {task[3].index}, row {task[0]}, safety {task[1]}, delay {task[2]} s; the one "
                          f"that crashed ran at about that point); rerun with workers=1 to find it") from exc
    finally:
        if pool is not None:
            pool.shutdown()
    config = {"scenarios": scenarios, "seed": seed, "rows": list(rows), "delays": list(delays), "safety": list(safety),
              "workers": workers, "ckpts": ckpts, "fresh_weights": fresh_weights,
              "categories": list(categories or CATEGORIES),
              "category_legend": {c: CATEGORIES[c].describe() for c in (categories or CATEGORIES)},
              "closed_loop": dataclasses.asdict(closed_loop), "plan_config": dataclasses.asdict(plan_config),
              "rows_legend": {r: CLOSED_LOOP_ROWS[r] for r in rows}, "scenario_list": [s.as_dict() for s in scen]}
    return ClosedLoopBenchmark(records=records, summary=_summarize(records),
                               config=json.loads(json.dumps(config, default=str)))


# ------------------------------------------------------------------------------ tables
def _cell(v, ci=None) -> str:
    if isinstance(v, int):
        return f"{v:d}"
    if v is None or not np.isfinite(v):
        return "-"
    text = f"{v:.3g}"
    if ci is not None and ci[0] is not None and np.isfinite(ci[0]):
        text += f" [{ci[0]:.2g}, {ci[1]:.2g}]"
    return text


def markdown_tables(blob: dict, *, categories: bool = True) -> str:
    """The benchmark tables in markdown, from a results JSON (``ClosedLoopBenchmark.as_json()``):

    1. every row x safety x delay over all categories, each rate with its 95 % confidence
       interval in brackets;
    2. with ``categories``, per category: success, at-fault collisions, off-road and freezing,
       with their intervals;

    then the legend (rows, categories, weights). This is what the README's closed-loop section
    shows (``update_readme``), so the table is never typed by hand.
    """
    summary = blob.get("summary")
    if not isinstance(summary, list) or not summary:
        raise ShapeError("markdown_tables: the results hold no 'summary' rows")
    head = ["row", "safety", "delay [s]"]
    lines = ["| " + " | ".join(head + list(SUMMARY_COLUMNS)) + " |", "|" + "---|" * (len(head) + len(SUMMARY_COLUMNS))]
    for s in summary:
        if s["category"] != ALL:
            continue
        cells = [_cell(s[c], s.get(f"{c}_ci") if c in CI_COLUMNS else None) for c in SUMMARY_COLUMNS]
        lines.append(f"| {s['row']} | {s['safety']} | {s['delay']:g} | " + " | ".join(cells) + " |")
    if categories:
        cols = ("episodes", "success", "at_fault_collision", "off_road", "froze", "progress")
        lines += ["", "| category | row | safety | delay [s] | " + " | ".join(cols) + " |",
                  "|" + "---|" * (4 + len(cols))]
        for s in sorted((s for s in summary if s["category"] != ALL),
                        key=lambda s: (s["category"], s["row"], s["safety"], s["delay"])):
            cells = [_cell(s[c], s.get(f"{c}_ci") if c in CI_COLUMNS else None) for c in cols]
            lines.append(f"| {s['category']} | {s['row']} | {s['safety']} | {s['delay']:g} | " + " | ".join(cells) + " |")
    cfg = blob.get("config", {})
    legend = [f"- {r}: {text}" for r, text in sorted(cfg.get("rows_legend", {}).items())]
    legend += [f"- {c}: {text}" for c, text in cfg.get("category_legend", {}).items()]
    weights = sorted({str(x["weights"]) for x in blob.get("episodes", []) if x.get("weights")})
    if weights:
        legend.append("- Co-MTP weights: " + "; ".join(weights))
    legend.append("- [low, high]: the seeded percentile-bootstrap 95 % interval over the episodes "
                  "(planners.closed_loop_metrics.bootstrap_ci); a rate seen in none (or all) of N episodes reads "
                  "[0, 0] (or [1, 1]): its one-sided 95 % bound is about 3 / N away (the rule of three)")
    return "\n".join(lines + [""] + legend)


README_BEGIN = "<!-- closed-loop-table:begin -->"
README_END = "<!-- closed-loop-table:end -->"


def update_readme(readme: str | Path, table: str) -> Path:
    """Replace the text between ``README_BEGIN`` and ``README_END`` in ``readme`` by ``table``.

    Raises ConfigError when the file lacks the two markers (in that order).
    """
    path = Path(readme)
    text = path.read_text(encoding="utf-8")
    pattern = re.compile(re.escape(README_BEGIN) + r".*?" + re.escape(README_END), re.DOTALL)
    if not pattern.search(text):
        raise ConfigError(f"{path}: expected the markers {README_BEGIN!r} ... {README_END!r} around the "
                          f"closed-loop table")
    path.write_text(pattern.sub(lambda _: f"{README_BEGIN}\n{table}\n{README_END}", text, count=1), encoding="utf-8")
    return path


def per_row_timings(blob: dict) -> dict:
    """(row, safety) -> mean seconds per episode of each stage (wall, reset, sumo, lookahead, scene,
    plan, metrics) over the results' episodes (every delay and category)."""
    out: dict = {}
    for x in blob.get("episodes", []):
        if x.get("status") == "error":
            continue
        t = x[TIMING_KEY]
        acc = out.setdefault(f"{x['row']}/{x['safety']}", {"episodes": 0})
        acc["episodes"] += 1
        for k in ("wall_s", "reset_s", "sumo_s", "lookahead_s", "scene_s", "plan_s", "metrics_s"):
            acc[k] = acc.get(k, 0.0) + float(t.get(k, math.nan))
    return {k: {m: (v if m == "episodes" else v / d["episodes"]) for m, v in d.items()} for k, d in out.items()}


__all__ = ["CLOSED_LOOP_ROWS", "COMTP_ROWS", "PLANNER_ROWS", "SAFETY_SETTINGS", "ALL", "PLAN_TAKES_PREVIOUS",
           "ClosedLoopBenchmark", "ClosedLoopPlanFn", "Unconditioned", "plan_config_for", "closed_loop_metrics", "closed_loop_planner",
           "deterministic_record", "ego_track_digest", "markdown_tables", "update_readme", "per_row_timings",
           "run_closed_loop_benchmark", "README_BEGIN", "README_END", "TIMING_KEY"]
