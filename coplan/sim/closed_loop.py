"""Closed-loop episodes: a planner drives the ego through a reactive SUMO junction, replanning online.

One episode (``run_episode``)::

    scenarios = make_scenarios(12, seed=0)                 # held-out seeds, the categories take turns
    driver = EgoDriver("cv", planner=my_planner)           # my_planner(scene, goal_xy) -> Trajectory
    trace = run_episode(driver, scenarios[0], V2XLinkConfig(delay=0.5))
    trace.reached_goal, trace.truth, trace.plan_times

1. **Scenario** (``coplan.sim.scenarios``): a seed, a category (occluded left turn, occluded
   pedestrian, impolite driver, hard-braking lead, dense junction, free run), its network, the
   ego's route and start, the background demand, the scripted road users (a parked truck, an
   oncoming platoon, a pedestrian, a driver who ignores the right of way, a lead car) and
   scripted commands (the lead's hard brake). The seeds are derived from the benchmark seed
   and never coincide with the training/validation seeds used elsewhere (``RESERVED_SEEDS``).
2. **Reset.** ``CoSimulation`` (moveToXY mode) warms the traffic up for ``warmup`` seconds;
   the ego departs ``pre_roll`` seconds before the end of the warm-up, ``ego_depart_pos``
   metres into its first edge, and SUMO drives it until then (so that its first scene has a
   full 3 s history, 3.5 s with a 0.5 s V2X delay). The scenario's times count from the ego's
   departure; the scripted road users are added to the routes file and the scripted commands
   run before every SUMO step (``SumoSession.before_step``), look-aheads included. An ego that
   could not enter in time is driven by SUMO until it has ``window`` frames.
3. **Goal.** The route's lane chain from the ego's lane at the hand-over (SUMO's lane
   shapes, internal junction lanes included) is the reference polyline; the goal is the
   point ``goal_distance`` metres into the chain's last lane (at most 5 m before its end), so
   it lies on a lane the route reaches. The episode succeeds when the ego's centre passes the
   goal's arc length; it ends there, after the scenario's ``duration`` (or
   ``ClosedLoopConfig.duration`` when set), when a plan is rejected (``PlanError``: ends as
   failed), when the planner raises (failed), or when the ego leaves the net.
4. **Replanning.** Every ``replan_period`` seconds (0.5 s) the driver's planner gets a
   ``Scene`` built online (``coplan.sim.online.scene_from_observation``: the vehicle's
   sensor, the infrastructure's through the V2X link, the devkit fusion, 5 Hz windows,
   map crop) and the goal point, and returns a trajectory (``Trajectory`` [F,>=4]
   ``PlanState`` rows at ``t0 + (i+1) dt``; a bare [F,>=4] array is taken at the scene's
   ``dt`` after the scene's time). Between replans the plan is **held**: each 0.1 s step
   commands the held plan's state at the step's absolute time (linear interpolation of
   x, y, heading, speed from the ego's state at the plan time through the plan's rows),
   so the ego follows one plan open-loop for 0.5 s, as a real stack between two planning
   cycles. A plan shorter than the time since it was made holds its last row.
5. **Look-ahead** (``EgoDriver.intentions`` or ``EgoDriver.ground_truth_future``; no other
   driver pays for it). At each replan a forked copy of the process (``os.fork``: SUMO's whole
   state, its random generators included) runs ``lookahead`` seconds ahead (the ego goes on at
   its current speed along its route: the infrastructure does not know the ego's plan; everyone
   else reacts as SUMO makes them, the scripted commands included), sends the recorded frames
   back, and exits; they are the ``future_truth`` of the online scene. With ``intentions`` they
   become the infrastructure's intentions of the others (noisy, delayed, through the link);
   with ``ground_truth_future`` the scene's ``future`` holds them exactly (the oracle row of
   the benchmark). The episode's own simulation is never saved or loaded, so a driver with a
   look-ahead meets the same traffic (the same random draws) as one without, up to its own
   influence. (SUMO's ``saveState`` / ``loadState``, used before, re-seeded the generators, did
   not restore walking pedestrians exactly and, with striping pedestrians, segfaulted SUMO
   1.28 in some episodes.) **Pedestrians** walk in every category (striping model).
6. **SUMO drives** (``EgoDriver.planner is None``, the IDM baseline): the ego is handed
   back to SUMO after the reset: its own car-following model (IDM with the ``EgoSpec``
   parameters), SUMO's junction model (right of way, gaps) and its red-light handling,
   with all safety checks on (speed mode 31) and strategic lane changes allowed. No scene
   is built; planning times are empty. SUMO's junction model knows every road user, the
   hidden ones too: this row is a reference for the episode lengths, not a sensor-bound driver.

Each frame the trace records, from SUMO, the ego's next traffic light (front-to-stop-line
distance and its signal letter) and its lateral position within its lane and that lane's
width; with the truth these are what ``planners.closed_loop_metrics`` needs (red-light
crossings, the ego-in-lane mask of nuPlan's at-fault rule, the clear path of the freezing
count).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import os
import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coplan.data.checks import check_instance
from coplan.data.v2x import V2XLinkConfig
from coplan.errors import ConfigError, CoplanError
from coplan.geometry import FrenetFrame, wrap_angle
from coplan.sim.cosim import CoSimulation, PlanError
from coplan.sim.networks import NetworkFiles
from coplan.sim.online import OnlineConfig, OnlineContext, scene_from_observation
from coplan.sim.scenarios import (CATEGORIES, RESERVED_SEEDS, Scenario, ScenarioScript, make_scenarios,
                                  network_files)
from coplan.sim.traffic import DriverConfig, EgoSpec, SumoConfig
from coplan.sim.truth import GroundTruth
from coplan.types import AgentState, PlanState, Scene, Trajectory

log = logging.getLogger(__name__)

__all__ = ["RESERVED_SEEDS", "CATEGORIES", "Scenario", "make_scenarios", "network_files", "ClosedLoopConfig",
           "EgoDriver", "EpisodeTrace", "run_episode", "PlannerFn", "route_lane_chain", "online_context"]

SUMO_DEFAULT_SPEED_MODE = 31  # every safety check (SUMO's default)
SUMO_DEFAULT_LANE_CHANGE_MODE = 1621  # SUMO's default: strategic, cooperative, speed gain, keep right

#: ``planner(scene, goal_xy [2]) -> Trajectory | [F,>=4] array`` (PlanState rows)
PlannerFn = Callable[[Scene, np.ndarray], "Trajectory | np.ndarray"]


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class ClosedLoopConfig:
    """One closed-loop episode's fixed settings (units in brackets); the traffic, the ego's start and
    the episode length come from the ``Scenario``."""

    duration: float | None = None  # [s] longest episode after the hand-over; None: the scenario's
    replan_period: float = 0.5  # [s] between two planner calls (the plan is held in between)
    warmup: float = 30.0  # [s] traffic simulated before the hand-over
    pre_roll: float = 4.0  # [s] SUMO drives the ego this long before the hand-over
    goal_distance: float = 20.0  # [m] into the route's last edge
    lookahead: float = 5.0  # [s] SUMO look-ahead of the intentions / the oracle's future
    plan_rows: int = 30  # rows of 0.1 s handed to the co-simulation per step (3 s)
    drivers: DriverConfig = field(default_factory=DriverConfig)
    sumo: SumoConfig = field(default_factory=SumoConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    ego: EgoSpec = field(default_factory=lambda: EgoSpec(impatience=1.0))  # route, depart, depart lane and
    #   position are set per scenario; impatience 1: SUMO's IDM ego (row e) takes gaps at a busy priority
    #   junction that make the priority traffic brake, instead of waiting there for good
    max_step_displacement: float = 4.0  # [m] per 0.1 s step (PlanJumpError beyond)
    max_duration: float = 120.0  # [s] after the warm-up the demand is generated for (fixed, so that the
    #   traffic of a seed does not depend on the episode length)

    def __post_init__(self):
        for name in ("replan_period", "goal_distance", "lookahead", "max_duration"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"ClosedLoopConfig.{name}: expected a number > 0, got {v!r}")
        if self.duration is not None and not (isinstance(self.duration, (int, float)) and math.isfinite(self.duration)
                                              and self.duration > 0):
            raise ConfigError(f"ClosedLoopConfig.duration: expected None or a number > 0, got {self.duration!r}")
        for name in ("warmup", "pre_roll"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"ClosedLoopConfig.{name}: expected a number >= 0, got {v!r}")
        if self.duration is not None:
            self.check_duration(self.duration)
        if self.pre_roll > self.warmup:
            raise ConfigError(f"ClosedLoopConfig.pre_roll={self.pre_roll} s must not exceed warmup={self.warmup} s")
        if isinstance(self.plan_rows, bool) or not isinstance(self.plan_rows, int) or self.plan_rows < 1:
            raise ConfigError(f"ClosedLoopConfig.plan_rows: expected an int >= 1, got {self.plan_rows!r}")
        for name, cls in (("drivers", DriverConfig), ("sumo", SumoConfig), ("online", OnlineConfig),
                          ("ego", EgoSpec)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"ClosedLoopConfig.{name}: expected a {cls.__name__}, "
                                  f"got {type(getattr(self, name)).__name__}")
        if self.sumo.steps_per_frame != 1:
            raise ConfigError("ClosedLoopConfig.sumo: record_dt must equal step_length in closed loop")
        steps = self.replan_period / self.sumo.step_length
        if abs(steps - round(steps)) > 1e-6:
            raise ConfigError(f"ClosedLoopConfig.replan_period={self.replan_period} s must be a whole number of "
                              f"SUMO steps of {self.sumo.step_length} s")

    def check_duration(self, duration: float) -> None:
        """ConfigError unless an episode of ``duration`` [s] fits ``max_duration``."""
        if duration + self.lookahead + self.pre_roll + 10.0 > self.max_duration:
            raise ConfigError(f"ClosedLoopConfig.max_duration={self.max_duration} s must exceed duration "
                              f"({duration} s) + lookahead + pre_roll + 10 s")

    def episode_duration(self, scenario: Scenario) -> float:
        """[s] the longest episode of ``scenario`` after the hand-over."""
        d = float(scenario.duration if self.duration is None else self.duration)
        self.check_duration(d)
        return d


@dataclass(frozen=True)
class EgoDriver:
    """Who drives the ego, and what its scenes hold.

    name:               the benchmark row
    planner:            ``PlannerFn`` (scene, goal_xy) -> trajectory; None: SUMO drives the ego
    use_infrastructure: scenes with the infrastructure's tracks through the V2X link
                        (False: the vehicle's own sensor only)
    intentions:         scenes with the infrastructure's intentions (SUMO look-ahead)
    ground_truth_future: scenes whose ``future`` holds the look-ahead's truth of the fused
                        agents (``OnlineConfig.ground_truth_future``; the oracle)
    """

    name: str
    planner: PlannerFn | None = None
    use_infrastructure: bool = True
    intentions: bool = False
    ground_truth_future: bool = False

    @property
    def looks_ahead(self) -> bool:
        """Whether its scenes need the SUMO look-ahead."""
        return self.intentions or self.ground_truth_future

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"EgoDriver.name: expected a non-empty string, got {self.name!r}")
        if self.planner is not None and not callable(self.planner):
            raise ConfigError(f"EgoDriver.planner: expected a callable (scene, goal_xy) -> trajectory or None, "
                              f"got {type(self.planner).__name__}")
        if self.intentions and not self.use_infrastructure:
            raise ConfigError(f"EgoDriver {self.name!r}: intentions need use_infrastructure=True")
        if self.planner is None and self.looks_ahead:
            raise ConfigError(f"EgoDriver {self.name!r}: a SUMO-driven ego builds no scenes (intentions=False, "
                              f"ground_truth_future=False)")



# ------------------------------------------------------------------------------ trace
@dataclass(frozen=True)
class EpisodeTrace:
    """What one episode produced (frames: the hand-over frame and one per 0.1 s step).

    Fields:
        driver, scenario, delay [s]
        truth:          GroundTruth of the episode (``ego_id`` set)
        ego_size:       [2] length, width [m]
        route_xy:       [N,2] the route's lane chain from the hand-over lane [m]
        goal_xy:        [2] goal point [m]; goal_s: its arc length on ``route_xy`` [m]
        tls_distance:   [T] front bumper to the next traffic light's stop line [m] (NaN: none)
        tls_state:      [T] that light's SUMO signal letter for the ego's link ('' none)
        lane_lateral:   [T] ego centre's lateral offset from its lane's centre [m] (NaN off lanes)
        lane_width:     [T] that lane's width [m] (NaN off lanes)
        reached_goal:   the centre passed goal_s
        failed, reason, error_type: a rejected plan / a raising planner ends the episode failed
        sumo_collisions: SUMO's collisions involving the ego (frame, id, id)
        plan_times:     [R] seconds of each planner call; scene_times: [R] seconds building
                        each scene; lookahead_times: [R] seconds of each SUMO look-ahead (empty
                        without one)
        wall_time:      [s] the whole episode (reset included)
        timings:        [s] totals: "reset" (warm-up and pre-roll), "sumo" (the episode's steps),
                        "lookahead", "scene", "plan", "total"
    """

    driver: str
    scenario: Scenario
    delay: float
    truth: GroundTruth
    ego_size: np.ndarray
    route_xy: np.ndarray
    goal_xy: np.ndarray
    goal_s: float
    tls_distance: np.ndarray
    tls_state: np.ndarray
    lane_lateral: np.ndarray
    lane_width: np.ndarray
    reached_goal: bool
    failed: bool
    reason: str
    error_type: str | None
    sumo_collisions: list
    plan_times: np.ndarray
    scene_times: np.ndarray
    lookahead_times: np.ndarray
    wall_time: float
    timings: dict

    @property
    def duration(self) -> float:
        """[s] simulated time after the hand-over."""
        return (self.truth.num_frames - 1) * self.truth.dt


# --------------------------------------------------------------------------- helpers
_SUMO_NETS: dict[str, object] = {}


def _sumo_net(path: Path):
    key = str(path)
    if key not in _SUMO_NETS:
        import sumolib

        _SUMO_NETS[key] = sumolib.net.readNet(key, withInternal=True)
    return _SUMO_NETS[key]


def route_lane_chain(net_path: str | Path, route: tuple[str, ...], start_lane: str) -> tuple[np.ndarray, list[str]]:
    """The centreline [N,2] and lane ids of a lane chain that drives ``route`` from ``start_lane``.

    ``start_lane`` is a lane of a route edge (an internal lane is replaced by the normal lane
    it leads to); the chain follows SUMO's connections (through their internal via lanes)
    edge by edge, depth first, and returns the first chain that reaches the last edge.
    Raises ConfigError when no chain exists (the lane does not lead along the route).
    """
    net = _sumo_net(Path(net_path))
    lane = net.getLane(start_lane)
    while lane.getEdge().getFunction() == "internal":
        outs = lane.getOutgoing()
        if not outs:
            raise ConfigError(f"internal lane {start_lane!r} leads nowhere")
        lane = outs[0].getToLane()
    edge = lane.getEdge().getID()
    if edge not in route:
        raise ConfigError(f"start lane {start_lane!r} is not on the route {route}")
    rest = list(route[route.index(edge):])

    def via_chain(conn, target_edge: str) -> list:
        lanes, via = [], conn.getViaLaneID()
        while via:
            v = net.getLane(via)
            lanes.append(v)
            nxt = [c for c in v.getOutgoing() if c.getTo().getID() == target_edge]
            via = nxt[0].getViaLaneID() if nxt else ""
        return lanes

    def search(lane, k: int):
        if k == len(rest) - 1:
            return [lane]
        for conn in lane.getOutgoing():
            if conn.getTo().getID() != rest[k + 1] or not conn.getToLane().allows("passenger"):
                continue
            tail = search(conn.getToLane(), k + 1)
            if tail is not None:
                return [lane] + via_chain(conn, rest[k + 1]) + tail
        return None

    chain = search(lane, 0)
    if chain is None:
        raise ConfigError(f"lane {lane.getID()!r} has no connections along the route {tuple(rest)}")
    pts = []
    for ln in chain:
        shape = np.asarray(ln.getShape(), dtype=np.float64)[:, :2]
        if pts and np.hypot(*(shape[0] - pts[-1][-1])) < 1e-3:
            shape = shape[1:]
        pts.append(shape)
    return np.concatenate(pts), [ln.getID() for ln in chain]


def _sumo_drives(sim: CoSimulation, ego_id: str, on: bool) -> None:
    """Hand the ego to SUMO (``on``) or back to the plan (the co-simulation's modes)."""
    ls = sim.session.libsumo
    if on:
        ls.vehicle.setSpeedMode(ego_id, SUMO_DEFAULT_SPEED_MODE)
        ls.vehicle.setLaneChangeMode(ego_id, SUMO_DEFAULT_LANE_CHANGE_MODE)
        ls.vehicle.setSpeed(ego_id, -1.0)  # back to the car-following model
    else:
        ls.vehicle.setSpeedMode(ego_id, sim.speed_mode)
        if sim.mode == "xy":
            ls.vehicle.setLaneChangeMode(ego_id, 0)


def _frame_facts(sim: CoSimulation, ego_id: str) -> tuple[float, str, float, float]:
    """(next-TLS distance [m] or NaN, its signal letter or '', lateral offset [m], lane width [m])."""
    ls = sim.session.libsumo
    dist, state = math.nan, ""
    tls = ls.vehicle.getNextTLS(ego_id)
    if tls:
        dist, state = float(tls[0][2]), str(tls[0][3])
    lane = ls.vehicle.getLaneID(ego_id)
    if lane:
        return dist, state, float(ls.vehicle.getLateralLanePosition(ego_id)), float(ls.lane.getWidth(lane))
    return dist, state, math.nan, math.nan


def _plan_array(result, scene: Scene) -> tuple[np.ndarray, float, float]:
    """(rows [F,4] x, y, heading, speed; dt [s]; t0 [s]) of a planner's output."""
    if isinstance(result, Trajectory):
        states, dt, t0 = np.asarray(result.states, dtype=np.float64), float(result.dt), float(result.t0)
    else:
        try:
            states = np.asarray(result, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PlanError(f"planner returned {type(result).__name__}, expected a Trajectory or an [F,>=4] "
                            f"array: {exc}") from exc
        dt, t0 = float(scene.dt), scene.timestamp
    if states.ndim != 2 or states.shape[0] < 1 or states.shape[1] < 4:
        raise PlanError(f"planner returned states of shape {states.shape}, expected [F,>=4] PlanState rows")
    if not np.isfinite(states[:, :4]).all():
        raise PlanError("planner returned non-finite plan states")
    return states[:, :4], dt, t0


class _HeldPlan:
    """A plan made at ``t0`` from the ego's state then, queried at absolute times."""

    def __init__(self, rows: np.ndarray, dt: float, t0: float, start: np.ndarray):
        self.t = t0 + dt * np.arange(0, rows.shape[0] + 1)
        self.x = np.concatenate([[start[PlanState.X]], rows[:, PlanState.X]])
        self.y = np.concatenate([[start[PlanState.Y]], rows[:, PlanState.Y]])
        self.h = np.unwrap(np.concatenate([[start[PlanState.HEADING]], rows[:, PlanState.HEADING]]))
        self.v = np.concatenate([[start[PlanState.SPEED]], rows[:, PlanState.SPEED]])

    def rows(self, times: np.ndarray) -> np.ndarray:
        """[n,4] (x, y, heading, speed) at ``times`` [n] (the last row held beyond the plan)."""
        return np.stack([np.interp(times, self.t, self.x), np.interp(times, self.t, self.y),
                         wrap_angle(np.interp(times, self.t, self.h)), np.interp(times, self.t, self.v)], axis=-1)


def _ego_frames(obs) -> int:
    """Frames of the observation's history that hold the ego."""
    return int(obs.history.present[obs.history.ego_index].sum())


def _goal_point(net_path, lanes: list[str], distance: float) -> np.ndarray:
    """[2] the point ``distance`` metres into the chain's last normal lane (at most 5 m before its end)."""
    net = _sumo_net(Path(net_path))
    lane = net.getLane([ln for ln in lanes if not ln.startswith(":")][-1])
    shape = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
    along = min(distance, max(0.0, lane.getLength() - 5.0))
    seg = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(shape, axis=0).T))])
    return np.array([np.interp(along, seg, shape[:, 0]), np.interp(along, seg, shape[:, 1])])


_CONTEXTS: dict[str, OnlineContext] = {}


def online_context(files: NetworkFiles) -> OnlineContext:
    """``OnlineContext.from_network`` cached per network and process."""
    key = str(files.net_path)
    if key not in _CONTEXTS:
        _CONTEXTS[key] = OnlineContext.from_network(files)
    return _CONTEXTS[key]


# ---------------------------------------------------------------------------- episode
def run_episode(driver: EgoDriver, scenario: Scenario, link: V2XLinkConfig,
                config: ClosedLoopConfig = ClosedLoopConfig(), *, nets_dir: str | Path | None = None,
                rng: np.random.Generator | None = None) -> EpisodeTrace:
    """Run one closed-loop episode (see the module docstring).

    Args:
        driver:   the ``EgoDriver`` (planner + scene options, or SUMO).
        scenario: seed, category, network, route, traffic, scripted road users and commands
                  (``make_scenarios``).
        link:     the V2X link of the infrastructure's data (its delay).
        config:   ``ClosedLoopConfig``.
        nets_dir: where the networks are built (``network_files``).
        rng:      sensor/link/intention draws; default ``default_rng([scenario.seed, 7])``
                  (the same for every driver of the scenario).
    Returns:
        ``EpisodeTrace``. A plan the co-simulation rejects or a planner that raises ends it
        as failed (``failed``, ``reason``), never with an exception.
    Raises:
        ConfigError: bad arguments; CoplanError: the ego never entered the net.
    """
    for name, value, cls in (("driver", driver, EgoDriver), ("scenario", scenario, Scenario),
                             ("link", link, V2XLinkConfig), ("config", config, ClosedLoopConfig)):
        check_instance(name, value, cls)
    wall0 = time.perf_counter()
    clock = {"reset": 0.0, "sumo": 0.0, "lookahead": 0.0, "scene": 0.0, "plan": 0.0}
    rng = np.random.default_rng([scenario.seed, 7]) if rng is None else rng
    files = network_files(scenario.net, nets_dir)
    online = dataclasses.replace(config.online, use_infrastructure=driver.use_infrastructure,
                                 intentions=driver.intentions, ground_truth_future=driver.ground_truth_future)
    if scenario.rsu_position is not None and online.infra_sensor.position is None:
        online = dataclasses.replace(online, infra_sensor=dataclasses.replace(online.infra_sensor,
                                                                              position=scenario.rsu_position))
    dt = config.sumo.step_length
    duration = config.episode_duration(scenario)
    history = online.history_frames(link, dt) if driver.use_infrastructure else online.window_frames
    lookahead = int(round(config.lookahead / dt))
    origin = round(config.warmup - config.pre_roll, 1)  # [s] SUMO time of the ego's departure: the scenario's t = 0
    ego_spec = dataclasses.replace(config.ego, route=scenario.route, depart=origin,
                                   depart_lane=scenario.ego_depart_lane, depart_pos=scenario.ego_depart_pos)
    actors = [dataclasses.replace(a, depart=round(max(0.0, origin + a.depart), 1)) for a in scenario.actors]
    script = ScenarioScript(scenario.events, origin, dt)
    sim = CoSimulation(files, demand=scenario.demand, drivers=config.drivers, sumo=config.sumo, mode="xy",
                       plan_dt=dt, history_frames=history, max_step_displacement=config.max_step_displacement,
                       max_duration=config.max_duration)
    try:
        obs = sim.reset(scenario.seed, ego_spec, warmup=config.warmup, actors=actors,
                        on_step=script if script else None)
        ls = sim.session.libsumo
        eid = ego_spec.id
        rec = sim.session.recorder
        if _ego_frames(obs) < online.window_frames:  # it entered late: SUMO drives it on
            _sumo_drives(sim, eid, True)
            while _ego_frames(obs) < online.window_frames:
                sim.session.step()
                if eid not in ls.vehicle.getIDList():
                    raise CoplanError(f"scenario {scenario.index}: the ego left the net during its pre-roll")
                obs = sim.observe()
            _sumo_drives(sim, eid, False)
        frame0 = len(rec.frames) - 1
        route_xy, lanes = route_lane_chain(files.net_path, scenario.route, ls.vehicle.getLaneID(eid))
        frenet = FrenetFrame(route_xy)
        goal_xy = _goal_point(files.net_path, lanes, config.goal_distance)
        goal_s = float(frenet.project(goal_xy[None])[0][0])
        if driver.planner is None:
            _sumo_drives(sim, eid, True)
        facts = [_frame_facts(sim, eid)]
        steps = int(round(duration / dt))
        every = int(round(config.replan_period / dt))
        offsets = dt * np.arange(1, config.plan_rows + 1)
        held: _HeldPlan | None = None
        plan_times, scene_times, look_times = [], [], []
        failed, reason, etype, reached = False, "", None, False
        clock["reset"] = time.perf_counter() - wall0
        for k in range(steps):
            if driver.planner is not None:
                if k % every == 0:
                    t_look = time.perf_counter()
                    future = None
                    if driver.looks_ahead:
                        future = _look_ahead(sim, eid, history, lookahead)
                        look_times.append(time.perf_counter() - t_look)
                    t_scene = time.perf_counter()
                    n = len(rec.frames)
                    lights = rec.lights().window(n - obs.history.num_frames, n)
                    try:
                        scene = scene_from_observation(obs, lights, online_context(files), link, rng,
                                                       config=online, future_truth=future)
                        scene_times.append(time.perf_counter() - t_scene)
                        t_plan = time.perf_counter()
                        out = driver.planner(scene, goal_xy)
                        plan_times.append(time.perf_counter() - t_plan)
                        rows, pdt, pt0 = _plan_array(out, scene)
                    except Exception as exc:  # a planner (or its scene) failing ends the episode as failed
                        log.info("episode %d (%s): planning failed at t=%.1f s: %r", scenario.index, driver.name,
                                 obs.time, exc)
                        failed, reason, etype = True, f"planning raised {type(exc).__name__}: {exc}", type(exc).__name__
                        break
                    st = obs.ego_state
                    start = np.array([st[AgentState.X], st[AgentState.Y], st[AgentState.HEADING], obs.ego_speed])
                    held = _HeldPlan(rows, pdt, pt0, start)
                t_sim = time.perf_counter()
                try:
                    nxt = sim.step(held.rows(obs.time + offsets))
                except PlanError as exc:
                    log.info("episode %d (%s): plan rejected at t=%.1f s: %s", scenario.index, driver.name,
                             obs.time, exc)
                    failed, reason, etype = True, str(exc), type(exc).__name__
                    break
                finally:
                    clock["sumo"] += time.perf_counter() - t_sim
                if nxt is None:
                    reason = "ego left the net at the end of its route"
                    break
                obs = nxt
            else:
                t_sim = time.perf_counter()
                sim.session.step()
                gone = eid not in ls.vehicle.getIDList()
                if not gone:
                    obs = sim.observe()
                clock["sumo"] += time.perf_counter() - t_sim
                if gone:
                    reason = "ego left the net at the end of its route"
                    break
            facts.append(_frame_facts(sim, eid))
            s_now = float(frenet.project(obs.ego_state[None, :2])[0][0])
            if s_now >= goal_s:
                reached, reason = True, "goal reached"
                break
        full = rec.truth(ego_id=eid, dt=config.sumo.record_dt)
        truth = full.window(frame0, full.num_frames)
        ego_col = [c for c in truth.collisions if eid in c[1:]]
    finally:
        sim.close()
    n = truth.num_frames  # facts has one entry per frame the ego was in the net (possibly one less)
    numeric = np.full((n, 3), np.nan)  # tls distance, lateral offset, lane width
    letters = np.full(n, "", dtype="<U1")
    for i, (d, letter, lat, w) in enumerate(facts[:n]):
        numeric[i] = (d, lat, w)
        letters[i] = letter[:1]
    clock.update(lookahead=float(np.sum(look_times)), scene=float(np.sum(scene_times)),
                 plan=float(np.sum(plan_times)), total=time.perf_counter() - wall0)
    return EpisodeTrace(driver=driver.name, scenario=scenario, delay=float(link.delay), truth=truth,
                        ego_size=np.array([ego_spec.length, ego_spec.width]), route_xy=route_xy, goal_xy=goal_xy,
                        goal_s=goal_s, tls_distance=numeric[:, 0], tls_state=letters, lane_lateral=numeric[:, 1],
                        lane_width=numeric[:, 2], reached_goal=reached, failed=failed, reason=reason, error_type=etype,
                        sumo_collisions=ego_col, plan_times=np.asarray(plan_times), scene_times=np.asarray(scene_times),
                        lookahead_times=np.asarray(look_times), wall_time=clock["total"], timings=clock)


def _look_ahead(sim: CoSimulation, ego_id: str, history: int, frames: int) -> GroundTruth:
    """Ground truth of the last ``history`` frames and ``frames`` simulated ahead, the simulation untouched.

    The look-ahead runs in a forked copy of this process (``os.fork``: SUMO's whole state, its
    random generators included, copied), which steps ``frames`` times, sends the recorded truth
    back through a pipe and exits. No SUMO state is saved or loaded: ``loadState`` with walking
    pedestrians (striping model) segfaults SUMO 1.28 in some episodes (e.g. scenario 24 of
    ``make_scenarios(36, 1)`` under the oracle) and does not restore them exactly, and a load
    re-seeds SUMO's generators, so a row with a look-ahead would drive through other random draws
    than one without. A crash of the copy raises CoplanError here; this process carries on.
    """
    if not hasattr(os, "fork"):
        raise ConfigError("the closed loop's look-ahead (intentions, the oracle) needs os.fork (POSIX)")
    session = sim.session
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the copy: step, send the truth, leave without running any exit handler (SUMO's, Python's)
        code = 0
        try:
            os.close(read_fd)
            for _ in range(frames):
                session.step()
            blob = pickle.dumps(session.recorder.truth(last=history + frames, ego_id=ego_id, dt=sim.sumo.record_dt),
                                protocol=pickle.HIGHEST_PROTOCOL)
        except BaseException as exc:  # noqa: BLE001 -- reported to the parent, which raises
            blob, code = pickle.dumps(f"{type(exc).__name__}: {exc}"), 1
        try:
            with os.fdopen(write_fd, "wb") as out:
                out.write(blob)
        finally:
            os._exit(code)
    os.close(write_fd)
    with os.fdopen(read_fd, "rb") as inp:
        blob = inp.read()
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status) or not blob:
        raise CoplanError(f"the look-ahead's copy of the simulation died (wait status {status}) at "
                          f"t={session.time:.1f} s")
    result = pickle.loads(blob)
    if os.waitstatus_to_exitcode(status) != 0 or not isinstance(result, GroundTruth):
        raise CoplanError(f"the look-ahead failed at t={session.time:.1f} s: {result}")
    return result
