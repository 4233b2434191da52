"""The closed-loop benchmark behind ``coplan benchmark closed-loop``: planner rows driving the ego
in the reactive SUMO co-simulation, with and without a V2X delay.

Which predictor, which scene and which ``PlanConfig`` make each row (``CLOSED_LOOP_ROWS``); the
episode loop and the online scenes live in ``coplan.sim.closed_loop`` / ``coplan.sim.online``, the
episode metrics in ``planners.closed_loop_metrics``; this module brings them together. It is part
of the package (not of ``bench/``) because the ``coplan`` command runs it.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import numpy as np
from tqdm import tqdm

from coplan.data.v2x import V2XLinkConfig
from coplan.errors import ConfigError, ShapeError
from coplan.planning import PlanConfig, default_predictor, plan
from coplan.sim.closed_loop import (PRESETS, ClosedLoopConfig, EgoDriver, make_scenarios, network_files,
                                    online_context, run_episode)
from coplan.types import AgentState, Prediction, Scene, Trajectory
from planners.closed_loop_metrics import SUMMARY_COLUMNS, EpisodeMetrics, ego_plan_states, episode_metrics, summarize
from predictors.base import Predictor
from predictors.comtp import CoMTPConfig, CoMTPPredictor
from predictors.comtp.checkpoint import CheckpointError, load_pretrained

log = logging.getLogger(__name__)

#: row -> what it is (the benchmark table's legend)
CLOSED_LOOP_ROWS: dict[str, str] = {
    "a": "constant velocity (6 modes), fused V2X history",
    "b": "Co-MTP, vehicle view only (no infrastructure tracks, no intentions), unconditioned",
    "c": "Co-MTP, V2X history (fused), no intentions, unconditioned (one prediction for all candidates)",
    "d": "Co-MTP full: fused history + infrastructure intentions + candidate-conditioned prediction",
    "e": "IDM ego: SUMO drives it (its IDM car-following, junction model and red lights), no planner",
}
COMTP_ROWS = ("b", "c", "d")


class Unconditioned:
    """A predictor seen without the ego's candidates: it predicts once, unconditioned, and the
    same ``[A,K,F,2]`` prediction is broadcast to all C candidates (``[C,A,K,F,2]``)."""

    def __init__(self, predictor: Predictor):
        self.predictor = predictor
        self.num_modes = getattr(predictor, "num_modes", None)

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


class ClosedLoopPlanFn:
    """``(scene, goal_xy) -> Trajectory``: ``plan`` with a fixed predictor and config (the
    ``coplan.sim.closed_loop.PlannerFn`` of a benchmark row). It keeps its last ``PlanResult``
    (``previous``, None when fresh) for the planner's hysteresis: use one instance per episode."""

    def __init__(self, predictor: Predictor | None, config: PlanConfig):
        self.predictor = predictor
        self.config = config
        self.previous = None

    def __call__(self, scene: Scene, goal_xy: np.ndarray) -> Trajectory:
        self.previous = plan(scene, self.predictor, self.config, goal_xy=goal_xy, previous=self.previous)
        return self.previous.trajectory


def closed_loop_planner(row: str, predictor: Predictor | None = None, config: PlanConfig = PlanConfig()):
    """The ``coplan.sim.closed_loop.EgoDriver`` of a benchmark row (``CLOSED_LOOP_ROWS``).

    Args:
        row:       "a" .. "e".
        predictor: the Co-MTP predictor of rows b, c, d (e.g. ``predictors.load_pretrained()``;
                   required there, ignored by a and e). Row d uses it as it is (its variant
                   decides whether it reads the plans and the intentions); b and c wrap it in
                   ``Unconditioned``.
        config:    the planner's ``PlanConfig`` (rows a-d).
    Raises:
        ConfigError: an unknown row, or a Co-MTP row without a predictor.
    """
    if row not in CLOSED_LOOP_ROWS:
        raise ConfigError(f"row: expected one of {sorted(CLOSED_LOOP_ROWS)}, got {row!r}")
    if row == "e":
        return EgoDriver(name=row, planner=None, use_infrastructure=False, intentions=False)
    if row == "a":
        return EgoDriver(name=row, planner=ClosedLoopPlanFn(default_predictor(), config), use_infrastructure=True)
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


_BENCH_WORKER: dict = {}


def _bench_init(ckpts: dict, fresh_weights: bool, plan_config: PlanConfig, torch_threads: int | None) -> None:
    _BENCH_WORKER.clear()
    _BENCH_WORKER.update(ckpts=dict(ckpts), fresh=fresh_weights, plan_config=plan_config, drivers={},
                         predictors={})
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


def _bench_task(task: tuple) -> dict:
    """One episode of the benchmark in this worker: its JSON-ready record."""
    row, delay, scenario, closed_loop, nets_dir = task
    if row not in _BENCH_WORKER["drivers"]:
        predictor, weights = _bench_predictor(row) if row in COMTP_ROWS else (None, None)
        _BENCH_WORKER["drivers"][row] = (closed_loop_planner(row, predictor, _BENCH_WORKER["plan_config"]), weights)
    driver, weights = _BENCH_WORKER["drivers"][row]
    t0 = time.perf_counter()
    try:
        trace = run_episode(driver, scenario, V2XLinkConfig(delay=delay), closed_loop, nets_dir=nets_dir)
        metrics = closed_loop_metrics(trace)
    except Exception as exc:  # one broken episode must not end a long benchmark: recorded, counted in "errors"
        log.warning("closed-loop episode %d row %s delay %g raised %r", scenario.index, row,
                                            delay, exc)
        return {"row": row, "delay": delay, "scenario": scenario.as_dict(), "weights": weights, "status": "error",
                "reason": f"{type(exc).__name__}: {exc}", "error_type": type(exc).__name__,
                "traceback": traceback.format_exc(), "wall_s": time.perf_counter() - t0}
    return {"row": row, "delay": delay, "scenario": scenario.as_dict(), "weights": weights,
            "status": "goal" if trace.reached_goal else ("failed" if trace.failed else "timeout"),
            "reason": trace.reason, "error_type": trace.error_type, "duration_s": trace.duration,
            "metrics": metrics.as_dict(), "sumo_collisions": [list(c) for c in trace.sumo_collisions],
            "plan_s": trace.plan_times.tolist(), "scene_s": trace.scene_times.tolist(),
            "wall_s": time.perf_counter() - t0}


@dataclass(frozen=True)
class ClosedLoopBenchmark:
    """Result of ``run_closed_loop_benchmark``: per-episode ``records`` (dicts) and the
    ``summary`` rows ``(row, delay) -> planners.closed_loop_metrics.summarize`` dict."""

    records: list
    summary: dict
    config: dict

    def markdown(self) -> str:
        """The table: one line per (row, delay), columns ``SUMMARY_COLUMNS``, then the legend."""
        lines = ["| row | delay [s] | " + " | ".join(SUMMARY_COLUMNS) + " |", "|" + "---|" * (len(SUMMARY_COLUMNS) + 2)]
        for (row, delay), s in sorted(self.summary.items()):
            cells = [f"{s[c]:d}" if isinstance(s[c], int) else ("-" if not np.isfinite(s[c]) else f"{s[c]:.3g}")
                     for c in SUMMARY_COLUMNS]
            lines.append(f"| {row} | {delay:g} | " + " | ".join(cells) + " |")
        legend = [f"- {r}: {CLOSED_LOOP_ROWS[r]}" for r in sorted({r for r, _ in self.summary})]
        weights = sorted({str(x["weights"]) for x in self.records if x["weights"]})
        if weights:
            legend.append("- Co-MTP weights: " + "; ".join(weights))
        return "\n".join(lines + [""] + legend)

    def as_json(self) -> dict:
        return {"config": self.config, "summary": [{"row": r, "delay": d, **s} for (r, d), s in
                                                   sorted(self.summary.items())], "episodes": self.records}


def run_closed_loop_benchmark(scenarios: int, seed: int, *, rows=("a", "b", "c", "d", "e"), delays=(0.0, 0.5),
                              workers: int = 1, ckpts: dict | None = None, fresh_weights: bool = False,
                              plan_config: PlanConfig = PlanConfig(), closed_loop=None, presets=None,
                              nets_dir=None, torch_threads: int | None = 1,
                              progress: bool = False) -> ClosedLoopBenchmark:
    """The closed-loop benchmark: every row x delay on the same held-out scenarios.

    Args:
        scenarios:     number of scenarios (``coplan.sim.closed_loop.make_scenarios``).
        seed:          benchmark seed (scenario seeds are derived from it, never 101-103 / 901-903).
        rows:          subset of ``CLOSED_LOOP_ROWS``.
        delays:        V2X delays [s] (whole 0.1 s frames).
        workers:       processes, one SUMO each (1: in this process).
        ckpts:         row -> Co-MTP checkpoint path for rows b / c / d (default ``load_pretrained()``).
        fresh_weights: rows b / c / d without a checkpoint use an UNTRAINED small Co-MTP (plumbing
                       checks only; each record says so in ``weights``).
        plan_config:   the planner's ``PlanConfig``; closed_loop: ``ClosedLoopConfig``.
        presets:       network presets, round-robin (default all three).
        torch_threads: torch intra-op threads per worker (None: leave torch's default).
    Returns:
        ``ClosedLoopBenchmark`` (records in task order: scenario, then row, then delay).
    Raises:
        ConfigError: bad rows / delays / workers / checkpoints.
    """
    rows = tuple(rows)
    bad = [r for r in rows if r not in CLOSED_LOOP_ROWS]
    if bad or not rows:
        raise ConfigError(f"rows: expected a non-empty subset of {sorted(CLOSED_LOOP_ROWS)}, got {list(rows)}")
    delays = tuple(float(d) for d in delays)
    if not delays or any(not np.isfinite(d) or d < 0 for d in delays):
        raise ConfigError(f"delays: expected delays >= 0 s, got {list(delays)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers: expected an int >= 1, got {workers!r}")
    ckpts = {k: v for k, v in (ckpts or {}).items() if v}
    unknown = sorted(set(ckpts) - set(COMTP_ROWS))
    if unknown:
        raise ConfigError(f"ckpts: checkpoints are for rows {COMTP_ROWS}, got rows {unknown}")
    closed_loop = ClosedLoopConfig() if closed_loop is None else closed_loop
    scen = make_scenarios(scenarios, seed, presets=tuple(presets or PRESETS), nets_dir=nets_dir)
    tasks = [(r, d, s, closed_loop, nets_dir) for s in scen for r in rows for d in delays]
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
    finally:
        if pool is not None:
            pool.shutdown()
    summary = {}
    for r in rows:
        for d in delays:
            recs = [x for x in records if x["row"] == r and x["delay"] == d and x["status"] != "error"]
            errors = sum(1 for x in records if x["row"] == r and x["delay"] == d and x["status"] == "error")
            summary[(r, d)] = summarize([EpisodeMetrics.from_dict(x["metrics"]) for x in recs],
                                        [np.asarray(x["plan_s"]) for x in recs],
                                        failed=[x["status"] == "failed" for x in recs],
                                        wall_times=[x["wall_s"] for x in recs], errors=errors)
    config = {"scenarios": scenarios, "seed": seed, "rows": list(rows), "delays": list(delays), "workers": workers,
              "ckpts": ckpts, "fresh_weights": fresh_weights, "closed_loop": dataclasses.asdict(closed_loop),
              "plan_config": dataclasses.asdict(plan_config), "rows_legend": {r: CLOSED_LOOP_ROWS[r] for r in rows},
              "scenario_list": [s.as_dict() for s in scen]}
    return ClosedLoopBenchmark(records=records, summary=summary, config=json.loads(json.dumps(config, default=str)))


__all__ = ["CLOSED_LOOP_ROWS", "COMTP_ROWS", "ClosedLoopBenchmark", "ClosedLoopPlanFn", "Unconditioned",
           "closed_loop_metrics", "closed_loop_planner", "run_closed_loop_benchmark"]
