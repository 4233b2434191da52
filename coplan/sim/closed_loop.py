"""Closed-loop episodes: a planner drives the ego through a reactive SUMO junction, replanning online.

One episode (``run_episode``)::

    scenarios = make_scenarios(8, seed=0)                  # held-out seeds, presets round-robin
    driver = EgoDriver("cv", planner=my_planner)           # my_planner(scene, goal_xy) -> Trajectory
    trace = run_episode(driver, scenarios[0], V2XLinkConfig(delay=0.5))
    trace.reached_goal, trace.truth, trace.plan_times

1. **Scenario.** A seed, a network preset and an ego route through its junction. The
   seeds are derived from the benchmark seed (``make_scenarios``) and never coincide with
   the training/validation seeds used elsewhere (``RESERVED_SEEDS``: 101-103, 901-903;
   derived seeds are >= 10 000). The presets go round-robin (``signalised_4way``,
   ``priority_4way``, ``t_junction``); the route is drawn per scenario among the net's car
   routes with ``turn_weights`` (left turns and straight crossings, which conflict with
   other traffic, are preferred over right turns).
2. **Reset.** ``CoSimulation`` (moveToXY mode) warms the traffic up for ``warmup``
   seconds; the ego departs ``pre_roll`` seconds before the end of the warm-up and SUMO
   drives it until then (so that its first scene has a full 3 s history). An ego that
   could not enter in time is driven by SUMO until it has ``window`` frames.
3. **Goal.** The route's lane chain from the ego's lane at the hand-over (SUMO's lane
   shapes, internal junction lanes included) is the reference polyline; the goal is the
   point ``goal_distance`` metres into the route's last edge (at most 5 m before its end).
   The episode succeeds when the ego's centre passes the goal's arc length; it ends
   there, after ``duration`` seconds, when a plan is rejected (``PlanError``: ends as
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
5. **Intentions** (``EgoDriver.intentions``). The infrastructure's intentions of the
   others are their simulated futures: at each replan SUMO's state is saved, the
   simulation runs ``lookahead`` seconds ahead (the ego goes on at its current speed along
   its route: the infrastructure does not know the ego's plan; everyone else reacts as
   SUMO makes them), the recorded frames are the ``future_truth`` of the online scene,
   and the state is loaded back (the ego's SUMO speed / lane-change modes are set again:
   ``loadState`` resets them). SUMO re-seeds its random generators on a load, so an
   episode with intentions does not replay the same random draws as one without; all
   drivers (IDM, no dawdling) are deterministic given the state, so this only touches
   departures. **No pedestrians by default** (``ClosedLoopConfig.demand.pedestrian_rate``
   is 0; bicycles stay), for every driver alike: SUMO 1.28 crashes when it loads a state
   with pedestrians walking under the striping model (``SumoSession.load_state`` refuses
   it), and under its ``nonInteracting`` model pedestrians jump up to 8 m between frames and
   report invalid positions (-2^30, -2^30) that the recorder cannot hold. Drivers without
   intentions run with pedestrians too (set ``demand``), only not comparably with one that
   has them.
6. **SUMO drives** (``EgoDriver.planner is None``, the IDM baseline): the ego is handed
   back to SUMO after the reset: its own car-following model (IDM with the ``EgoSpec``
   parameters), SUMO's junction model (right of way, gaps) and its red-light handling,
   with all safety checks on (speed mode 31) and strategic lane changes allowed. No scene
   is built; planning times are empty.

Each frame the trace records, from SUMO, the ego's next traffic light (front-to-stop-line
distance and its signal letter) and its lateral position within its lane and that lane's
width; with the truth these are what ``planners.closed_loop_metrics`` needs (red-light
crossings, the ego-in-lane mask of nuPlan's at-fault rule).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import shutil
import tempfile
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
from coplan.sim.networks import NETWORKS, NetworkFiles, build_network
from coplan.sim.online import OnlineConfig, OnlineContext, scene_from_observation
from coplan.sim.traffic import DemandConfig, DriverConfig, EgoSpec, SumoConfig, net_info
from coplan.sim.truth import GroundTruth
from coplan.types import AgentState, PlanState, Scene, Trajectory

log = logging.getLogger(__name__)

__all__ = ["RESERVED_SEEDS", "PRESETS", "Scenario", "make_scenarios", "ClosedLoopConfig", "EgoDriver",
           "EpisodeTrace", "run_episode", "PlannerFn"]

RESERVED_SEEDS = frozenset({101, 102, 103, 901, 902, 903})  # training / validation seeds used elsewhere
PRESETS = ("signalised_4way", "priority_4way", "t_junction")
_SEED_MIN = 10_000  # derived seeds start here: never a reserved seed
SUMO_DEFAULT_SPEED_MODE = 31  # every safety check (SUMO's default)
SUMO_DEFAULT_LANE_CHANGE_MODE = 1621  # SUMO's default: strategic, cooperative, speed gain, keep right

#: ``planner(scene, goal_xy [2]) -> Trajectory | [F,>=4] array`` (PlanState rows)
PlannerFn = Callable[[Scene, np.ndarray], "Trajectory | np.ndarray"]


# ------------------------------------------------------------------------- scenarios
@dataclass(frozen=True)
class Scenario:
    """One closed-loop episode's setting: ``index`` in the benchmark, SUMO ``seed``, network
    preset ``net``, the ego's ``route`` (SUMO edges) and its ``turn`` ('l', 's', 'r')."""

    index: int
    seed: int
    net: str
    route: tuple[str, ...]
    turn: str

    def as_dict(self) -> dict:
        return {"index": self.index, "seed": self.seed, "net": self.net, "route": list(self.route),
                "turn": self.turn}


_NET_FILES: dict[tuple[str, str], NetworkFiles] = {}


def network_files(preset: str, nets_dir: str | Path | None = None) -> NetworkFiles:
    """The preset's network, built (or reused from the cache) under ``nets_dir``
    (default: ``$TMPDIR/coplan-nets``); cached per process."""
    if preset not in NETWORKS:
        raise ConfigError(f"net: expected one of {sorted(NETWORKS)}, got {preset!r}")
    folder = str(Path(nets_dir) if nets_dir is not None else Path(tempfile.gettempdir()) / "coplan-nets")
    key = (preset, folder)
    if key not in _NET_FILES:
        _NET_FILES[key] = build_network(NETWORKS[preset], folder)
    return _NET_FILES[key]


def make_scenarios(n: int, seed: int, *, presets: tuple[str, ...] = PRESETS,
                   turn_weights: dict[str, float] | None = None,
                   nets_dir: str | Path | None = None) -> list[Scenario]:
    """``n`` scenarios from the benchmark ``seed`` (deterministic).

    Scenario ``i`` runs on ``presets[i % len(presets)]``; its SUMO seed is drawn from
    ``SeedSequence([seed, i])`` in ``[10000, 2**31)`` (never in ``RESERVED_SEEDS``); its route is
    drawn among the preset's car routes with probability proportional to
    ``turn_weights[turn]`` (default left 0.45, straight 0.40, right 0.15).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"scenarios: expected an int >= 1, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed: expected an int >= 0, got {seed!r}")
    if not presets or any(p not in NETWORKS for p in presets):
        raise ConfigError(f"presets: expected names among {sorted(NETWORKS)}, got {presets!r}")
    weights = {"l": 0.45, "s": 0.40, "r": 0.15} if turn_weights is None else dict(turn_weights)
    if any(not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) for v in weights.values()):
        raise ConfigError(f"turn_weights: expected weights >= 0 per turn 'l', 's', 'r', got {weights!r}")
    out = []
    for i in range(n):
        preset = presets[i % len(presets)]
        info = net_info(network_files(preset, nets_dir).net_path)
        routes = [(r, turn) for arm in sorted(info.vehicle_routes) for r, turn in info.vehicle_routes[arm]]
        w = np.array([weights.get(turn, 0.0) for _, turn in routes], dtype=np.float64)
        if w.sum() <= 0:
            raise ConfigError(f"turn_weights {weights!r} give every route of {preset!r} weight 0")
        ss = np.random.SeedSequence([seed, i])
        s = int(ss.generate_state(1, dtype=np.uint32)[0]) % (2**31 - _SEED_MIN) + _SEED_MIN
        assert s not in RESERVED_SEEDS
        rng = np.random.default_rng(ss.spawn(1)[0])
        route, turn = routes[int(rng.choice(len(routes), p=w / w.sum()))]
        out.append(Scenario(index=i, seed=s, net=preset, route=tuple(route), turn=turn))
    return out


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class ClosedLoopConfig:
    """One closed-loop episode's fixed settings (units in brackets)."""

    duration: float = 15.0  # [s] longest episode after the hand-over
    replan_period: float = 0.5  # [s] between two planner calls (the plan is held in between)
    warmup: float = 30.0  # [s] traffic simulated before the hand-over
    pre_roll: float = 6.0  # [s] SUMO drives the ego this long before the hand-over
    goal_distance: float = 20.0  # [m] into the route's last edge
    lookahead: float = 5.0  # [s] SUMO look-ahead of the intentions
    plan_rows: int = 30  # rows of 0.1 s handed to the co-simulation per step (3 s)
    demand: DemandConfig = field(default_factory=lambda: DemandConfig(pedestrian_rate=0.0))  # see the module doc
    drivers: DriverConfig = field(default_factory=DriverConfig)
    sumo: SumoConfig = field(default_factory=SumoConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    ego: EgoSpec = field(default_factory=EgoSpec)  # route and depart are set per scenario
    max_step_displacement: float = 4.0  # [m] per 0.1 s step (PlanJumpError beyond)
    max_duration: float = 120.0  # [s] after the warm-up the demand is generated for (fixed, so that the
    #   traffic of a seed does not depend on ``duration``)

    def __post_init__(self):
        for name in ("duration", "replan_period", "goal_distance", "lookahead", "max_duration"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"ClosedLoopConfig.{name}: expected a number > 0, got {v!r}")
        for name in ("warmup", "pre_roll"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"ClosedLoopConfig.{name}: expected a number >= 0, got {v!r}")
        if self.duration + self.lookahead + self.pre_roll + 10.0 > self.max_duration:
            raise ConfigError(f"ClosedLoopConfig.max_duration={self.max_duration} s must exceed duration + "
                              f"lookahead + pre_roll + 10 s")
        if self.pre_roll > self.warmup:
            raise ConfigError(f"ClosedLoopConfig.pre_roll={self.pre_roll} s must not exceed warmup={self.warmup} s")
        if isinstance(self.plan_rows, bool) or not isinstance(self.plan_rows, int) or self.plan_rows < 1:
            raise ConfigError(f"ClosedLoopConfig.plan_rows: expected an int >= 1, got {self.plan_rows!r}")
        for name, cls in (("demand", DemandConfig), ("drivers", DriverConfig), ("sumo", SumoConfig),
                          ("online", OnlineConfig), ("ego", EgoSpec)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"ClosedLoopConfig.{name}: expected a {cls.__name__}, "
                                  f"got {type(getattr(self, name)).__name__}")
        if self.sumo.steps_per_frame != 1:
            raise ConfigError("ClosedLoopConfig.sumo: record_dt must equal step_length in closed loop")
        steps = self.replan_period / self.sumo.step_length
        if abs(steps - round(steps)) > 1e-6:
            raise ConfigError(f"ClosedLoopConfig.replan_period={self.replan_period} s must be a whole number of "
                              f"SUMO steps of {self.sumo.step_length} s")


@dataclass(frozen=True)
class EgoDriver:
    """Who drives the ego, and what its scenes hold.

    name:               the benchmark row
    planner:            ``PlannerFn`` (scene, goal_xy) -> trajectory; None: SUMO drives the ego
    use_infrastructure: scenes with the infrastructure's tracks through the V2X link
                        (False: the vehicle's own sensor only)
    intentions:         scenes with the infrastructure's intentions (SUMO look-ahead)
    """

    name: str
    planner: PlannerFn | None = None
    use_infrastructure: bool = True
    intentions: bool = False

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"EgoDriver.name: expected a non-empty string, got {self.name!r}")
        if self.planner is not None and not callable(self.planner):
            raise ConfigError(f"EgoDriver.planner: expected a callable (scene, goal_xy) -> trajectory or None, "
                              f"got {type(self.planner).__name__}")
        if self.intentions and not self.use_infrastructure:
            raise ConfigError(f"EgoDriver {self.name!r}: intentions need use_infrastructure=True")
        if self.planner is None and self.intentions:
            raise ConfigError(f"EgoDriver {self.name!r}: a SUMO-driven ego builds no scenes (intentions=False)")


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
                        each scene (look-ahead included)
        wall_time:      [s] the whole episode (reset included)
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
    wall_time: float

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
        scenario: seed, preset, route (``make_scenarios``).
        link:     the V2X link of the infrastructure's data (its delay).
        config:   ``ClosedLoopConfig``.
        nets_dir: where presets are built (``network_files``).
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
    rng = np.random.default_rng([scenario.seed, 7]) if rng is None else rng
    files = network_files(scenario.net, nets_dir)
    online = dataclasses.replace(config.online, use_infrastructure=driver.use_infrastructure,
                                 intentions=driver.intentions)
    dt = config.sumo.step_length
    history = online.history_frames(link, dt) if driver.use_infrastructure else online.window_frames
    lookahead = int(round(config.lookahead / dt))
    ego_spec = dataclasses.replace(config.ego, route=scenario.route,
                                   depart=round(config.warmup - config.pre_roll, 1))
    state_dir = Path(tempfile.mkdtemp(prefix="coplan-closed-loop-"))
    sim = CoSimulation(files, demand=config.demand, drivers=config.drivers, sumo=config.sumo, mode="xy",
                       plan_dt=dt, history_frames=history, max_step_displacement=config.max_step_displacement,
                       max_duration=config.max_duration)
    try:
        obs = sim.reset(scenario.seed, ego_spec, warmup=config.warmup)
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
        steps = int(round(config.duration / dt))
        every = int(round(config.replan_period / dt))
        offsets = dt * np.arange(1, config.plan_rows + 1)
        held: _HeldPlan | None = None
        plan_times, scene_times = [], []
        failed, reason, etype, reached = False, "", None, False
        for k in range(steps):
            if driver.planner is not None:
                if k % every == 0:
                    t_scene = time.perf_counter()
                    future = None
                    if driver.intentions:
                        future = _look_ahead(sim, eid, history, lookahead, state_dir / "state.xml")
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
                try:
                    nxt = sim.step(held.rows(obs.time + offsets))
                except PlanError as exc:
                    log.info("episode %d (%s): plan rejected at t=%.1f s: %s", scenario.index, driver.name,
                             obs.time, exc)
                    failed, reason, etype = True, str(exc), type(exc).__name__
                    break
                if nxt is None:
                    reason = "ego left the net at the end of its route"
                    break
                obs = nxt
            else:
                sim.session.step()
                if eid not in ls.vehicle.getIDList():
                    reason = "ego left the net at the end of its route"
                    break
                obs = sim.observe()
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
        shutil.rmtree(state_dir, ignore_errors=True)
    n = truth.num_frames  # facts has one entry per frame the ego was in the net (possibly one less)
    numeric = np.full((n, 3), np.nan)  # tls distance, lateral offset, lane width
    letters = np.full(n, "", dtype="<U1")
    for i, (d, letter, lat, w) in enumerate(facts[:n]):
        numeric[i] = (d, lat, w)
        letters[i] = letter[:1]
    return EpisodeTrace(driver=driver.name, scenario=scenario, delay=float(link.delay), truth=truth,
                        ego_size=np.array([ego_spec.length, ego_spec.width]), route_xy=route_xy, goal_xy=goal_xy,
                        goal_s=goal_s, tls_distance=numeric[:, 0], tls_state=letters, lane_lateral=numeric[:, 1],
                        lane_width=numeric[:, 2], reached_goal=reached, failed=failed, reason=reason, error_type=etype,
                        sumo_collisions=ego_col, plan_times=np.asarray(plan_times), scene_times=np.asarray(scene_times),
                        wall_time=time.perf_counter() - wall0)


def _look_ahead(sim: CoSimulation, ego_id: str, history: int, frames: int, path: Path) -> GroundTruth:
    """Ground truth of the last ``history`` frames and ``frames`` simulated ahead, then back to now."""
    session = sim.session
    token = session.save_state(path)
    try:
        for _ in range(frames):
            session.step()
        return session.recorder.truth(last=history + frames, ego_id=ego_id, dt=sim.sumo.record_dt)
    finally:
        session.load_state(path, token)
        _sumo_drives(sim, ego_id, False)
