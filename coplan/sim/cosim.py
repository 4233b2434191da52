"""The ego in SUMO: dataset mode, closed-loop co-simulation, and the reactivity measurement.

**Dataset mode.** ``run_traffic(net, ..., ego=EgoSpec(...))`` (both in ``coplan.sim.traffic``)
adds the ego as an ordinary SUMO vehicle (id ``EgoSpec.id``) that SUMO drives like everyone else.

**Closed loop.** ``CoSimulation`` hands the ego to a callback. Each 0.1 s step the
callback gets an ``Observation`` (SUMO time, the last ``history_frames`` frames of ground
truth, the ego's state) and returns the ego's planned trajectory, a numpy array
``[F, >=4]`` with columns ``PlanState`` x, y [m], heading [rad], speed [m/s] (more columns
are ignored); row ``k`` is the plan at ``time + (k + 1) * plan_dt``. The co-simulation
applies the plan's state at ``time + step_length`` (linearly interpolated between the
ego's current state and the plan's rows when ``plan_dt`` differs from the step), so the
others react to what the ego actually does:

* ``mode="xy"``: ``libsumo.vehicle.moveToXY`` puts the ego's box centre exactly there
  (SUMO takes the front bumper: ``centre + (cos h, sin h) * length / 2``; the angle is
  ``90 - degrees(h)``). The default ``keep_route=3`` (SUMO's bit set: 1 = stay on the
  route, 2 = keep the exact x, y) keeps the ego on its route, so SUMO's junction model
  still knows which link it approaches and foes yield to it, while its position is exactly
  the planned one; ``keep_route=2`` (free placement, the route is replaced by the edge the
  ego lands on) is available too. SUMO's lane changing is switched off for the ego.
* ``mode="speed"``: only the plan's speed is applied (``vehicle.setSpeed``); SUMO keeps
  the ego on its lanes. ``speed_mode`` (SUMO's speed-mode bits, default 0: the plan alone
  decides, no safety checks) says what SUMO may still override.

A plan that is not a finite ``[F, >=4]`` array, that asks the ego to move more than
``max_step_displacement`` in one step, or that SUMO cannot place (``moveToXY`` raises, or
the ego ends up off its route's lanes, where SUMO takes it out of the traffic) is
rejected with a ``PlanError`` subclass; ``run`` turns that into ``EpisodeResult(failed=True,
reason=...)`` and returns, so a batch of episodes carries on.

**Reactivity.** ``measure_reactivity`` runs one counterfactual scene per seed. SUMO
drives the traffic until a car (any SUMO car, or a dedicated ``EgoSpec`` ego) reaches a
*branch point*: on the last lane before a junction, moving at >= ``min_speed``, just
close enough to the stop line that a firm stop (``yield_decel``) is still possible, with
no slower leader in the way and with a *junction foe* near (another vehicle within
``foe_distance`` of the junction whose movement SUMO's foe matrix marks as crossing or
merging with the ego's, and that no red light holds). From that one state the scene is
run three times, 5 s + a look-ahead each: the ego *goes* (keeps its speed through the
junction, ignoring right of way and signals but not its leader), *yields* (a
constant-deceleration ``setSpeed`` profile that stops it ``stop_margin`` before the stop
line, plus a SUMO stop at that point, ``announce_stop``: held at standstill by
``setSpeed`` alone the ego still looks about to enter to SUMO's junction model, and
minor-road foes keep waiting for it), and *goes* again (a placebo: ``ReactivityReport.placebo_max_shift`` must be 0 m,
so that every difference comes from the ego). The branches come from
``libsumo.simulation.saveState`` / ``loadState`` (SUMO re-seeds its generators on a load,
so the branches draw the same random numbers), or, when pedestrians walk under the
striping model, by replaying the seed up to the branch point (same seed, same commands:
the same state). Striping pedestrians do not reload exactly (two loads of one state put
them up to ~0.1 m apart a few seconds later, ``SumoSession.load_state``), which would break
the placebo; ``ReactivityConfig.branching="auto"`` picks replay exactly then.
Both give the same result where both work (tested).

The *interacting* agents are those already in the net at the branch point whose paths
conflict with the ego's "go" path (``coplan.sim.traffic.ConflictConfig``: within 2 m of each
other inside the junction, within 4 s, leaders and followers on the ego's approach
excluded; their paths from either branch) plus the junction foes; the *target* is the
earliest conflict (else the nearest foe). A scene counts as changed when the target's
position ``horizon`` seconds after the branch point differs by more than ``threshold``
between "go" and "yield"; the report gives that share of the interacting scenes::

    report = measure_reactivity(net, range(20))
    print(report.summary())
"""
from __future__ import annotations

import dataclasses
import logging
import math
import shutil
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coplan.data.checks import check_seed, check_time, is_finite_number
from coplan.errors import ConfigError, CoplanError
from coplan.geometry import wrap_angle
from coplan.sim.networks import NetworkFiles
from coplan.sim.traffic import (ConflictConfig, DemandConfig, DemandEntry, DriverConfig, EgoSpec, NetInfo, SumoConfig,
                                SumoSession, find_conflicts, net_info, prepare_run)
from coplan.sim.truth import GroundTruth
from coplan.types import AgentState, PlanState

log = logging.getLogger(__name__)

__all__ = [
    "PlanError", "PlanShapeError", "NonFinitePlanError", "PlanJumpError", "PlanPlacementError",
    "Observation", "EpisodeResult", "CoSimulation", "ReactivityConfig", "ReactivityScene",
    "ReactivityReport", "measure_reactivity",
]


# --------------------------------------------------------------------------- errors
class PlanError(CoplanError, ValueError):
    """A closed-loop plan the co-simulation cannot apply (the episode is recorded as failed)."""


class PlanShapeError(PlanError):
    """The plan is not a numeric ``[F, >=4]`` array (or is too short for one step)."""


class NonFinitePlanError(PlanError):
    """The plan holds NaN or inf."""


class PlanJumpError(PlanError):
    """The plan moves the ego further in one step than ``max_step_displacement``."""


class PlanPlacementError(PlanError):
    """SUMO could not place the ego where the plan asks (``moveToXY`` / ``setSpeed`` raised)."""


# --------------------------------------------------------------------- observation
@dataclass(frozen=True)
class Observation:
    """What the closed-loop callback sees at one step.

    Fields:
        time:       [s] SUMO time of the current frame
        step:       control steps applied so far in this episode
        history:    the last ``history_frames`` frames of ground truth (``ego_id`` set)
        ego_state:  [5] the ego's ``AgentState`` (box centre x, y, heading, vx, vy) now
        ego_speed:  [m/s]
        ego_route:  the ego's SUMO edges
    """

    time: float
    step: int
    history: GroundTruth
    ego_state: np.ndarray
    ego_speed: float
    ego_route: tuple[str, ...]


@dataclass(frozen=True)
class EpisodeResult:
    """The outcome of one closed-loop episode.

    Fields:
        failed:          True when a plan was rejected (or the callback raised)
        reason:          why it failed, or why it ended early ("ego arrived"); "" otherwise
        error_type:      the exception class name of the failure, or None
        truth:           ground truth from the reset observation to the last step
        steps:           control steps applied
        duration:        [s] simulated control time
        ego_collisions:  SUMO collisions the ego was part of, (frame in ``truth``, id, id)
        max_tracking_error: [m] largest distance between a commanded and the reached ego
                         centre ("xy" mode; NaN in "speed" mode)
        seed:            the reset's seed
    """

    failed: bool
    reason: str
    error_type: str | None
    truth: GroundTruth
    steps: int
    duration: float
    ego_collisions: list[tuple[int, str, str]]
    max_tracking_error: float
    seed: int


_MODES = ("xy", "speed")


class CoSimulation:
    """SUMO traffic around an ego driven by a planner callback (context manager).

    Example::

        def straight(obs):  # keep heading and speed
            x, y, h = obs.ego_state[:3]
            t = 0.1 * np.arange(1, 31)[:, None]
            v = max(obs.ego_speed, 5.0)
            return np.hstack([x + v * t * np.cos(h), y + v * t * np.sin(h),
                              np.full_like(t, h), np.full_like(t, v)])

        with CoSimulation(net) as sim:
            sim.reset(seed=3, ego=EgoSpec(route=("W_approach", "W_in", "E_out"), depart=20.0), warmup=20.0)
            result = sim.run(straight, duration=8.0)

    Args:
        net:                    the network (NetworkFiles or a .net.xml path).
        demand, drivers, sumo:  the traffic (see ``coplan.sim.traffic``).
        mode:                   "xy" (``moveToXY``) or "speed" (``setSpeed``).
        plan_dt:                [s] time between plan rows.
        history_frames:         frames of ground truth in each observation (31 = 3 s + now).
        max_step_displacement:  [m] largest ego move per step a plan may ask for.
        max_duration:           [s] longest episode (the demand is generated for it).
        keep_route:             moveToXY's keepRoute bits (3 or 2; see the module doc).
        speed_mode:             SUMO speed mode of the ego under control.
    """

    def __init__(self, net: NetworkFiles | str | Path, *, demand: DemandConfig | None = None,
                 drivers: DriverConfig | None = None, sumo: SumoConfig | None = None, mode: str = "xy",
                 plan_dt: float = 0.1, history_frames: int = 31, max_step_displacement: float = 4.0,
                 max_duration: float = 300.0, keep_route: int = 3, speed_mode: int = 0):
        self.info = net_info(net)
        self.net = net
        self.demand = DemandConfig() if demand is None else demand
        self.drivers = DriverConfig() if drivers is None else drivers
        self.sumo = SumoConfig() if sumo is None else sumo
        for name, obj, cls in (("demand", self.demand, DemandConfig), ("drivers", self.drivers, DriverConfig),
                               ("sumo", self.sumo, SumoConfig)):
            if not isinstance(obj, cls):
                raise ConfigError(f"{name}: expected a {cls.__name__}, got {type(obj).__name__}")
        if self.sumo.steps_per_frame != 1:
            raise ConfigError(f"sumo.record_dt={self.sumo.record_dt} must equal sumo.step_length="
                              f"{self.sumo.step_length} in closed loop (one observation per step)")
        if mode not in _MODES:
            raise ConfigError(f"mode: expected one of {_MODES}, got {mode!r}")
        self.mode = mode
        if not is_finite_number(plan_dt) or plan_dt <= 0:
            raise ConfigError(f"plan_dt: expected a step > 0 s, got {plan_dt!r}")
        self.plan_dt = float(plan_dt)
        if not isinstance(history_frames, int) or history_frames < 1:
            raise ConfigError(f"history_frames: expected an int >= 1, got {history_frames!r}")
        self.history_frames = history_frames
        if not is_finite_number(max_step_displacement) or max_step_displacement <= 0:
            raise ConfigError(f"max_step_displacement: expected > 0 m, got {max_step_displacement!r}")
        self.max_step_displacement = float(max_step_displacement)
        self.max_duration = check_time("max_duration", max_duration, allow_zero=False)
        if keep_route not in (0, 1, 2, 3, 4, 5, 6, 7):
            raise ConfigError(f"keep_route: expected moveToXY keepRoute bits 0..7, got {keep_route!r}")
        self.keep_route = keep_route
        if not isinstance(speed_mode, int) or not 0 <= speed_mode < 128:
            raise ConfigError(f"speed_mode: expected SUMO speed-mode bits 0..127, got {speed_mode!r}")
        self.speed_mode = speed_mode
        self._session: SumoSession | None = None
        self._folder: Path | None = None
        self._ego: EgoSpec | None = None
        self._seed = 0
        self._steps = 0
        self._frame0 = 0
        self._t0 = 0.0
        self._track_err = 0.0
        self._done = False

    # -- life cycle
    def __enter__(self) -> "CoSimulation":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def close(self) -> None:
        """End the SUMO simulation (idempotent)."""
        session, self._session = self._session, None
        try:
            if session is not None:
                session.close()
        finally:
            if self._folder is not None:
                shutil.rmtree(self._folder, ignore_errors=True)
                self._folder = None

    @property
    def session(self) -> SumoSession:
        if self._session is None or not self._session.running:
            raise CoplanError("the co-simulation is not running; call reset(seed, ego) first")
        return self._session

    def reset(self, seed: int, ego: EgoSpec, warmup: float = 30.0, *, actors: Sequence[DemandEntry] = (),
              on_step: Callable[[SumoSession], None] | None = None) -> Observation:
        """Start a fresh simulation: traffic from ``seed``, the ego departing at ``ego.depart``.

        SUMO runs (and drives the ego) until both ``warmup`` [s] has passed and the ego is
        in the net; from then on the callback drives it. Returns the first observation.
        ``actors``: scripted road users added to the generated traffic (``prepare_run``'s
        ``extra``). ``on_step``: called with the session before every SUMO step of the reset
        (``SumoSession.before_step``: a scenario's scripted commands), for the whole episode.

        Raises:
            ConfigError: bad seed/warm-up, an ego route that is not in the net.
            CoplanError: the ego could not enter the net within 120 s of its departure.
        """
        self.close()
        if not isinstance(ego, EgoSpec):
            raise ConfigError(f"ego: expected an EgoSpec, got {type(ego).__name__}")
        seed = check_seed(seed)
        warmup = check_time("warmup", warmup, allow_zero=True)
        self._folder = Path(tempfile.mkdtemp(prefix="coplan-cosim-"))
        routes, kinds, sizes, _ = prepare_run(self.net, max(warmup, ego.depart) + self.max_duration,
                                              demand=self.demand, drivers=self.drivers, seed=seed, warmup=0.0,
                                              ego=ego, folder=self._folder, extra=tuple(actors))
        session = SumoSession(self.net, routes, seed=seed, sumo=self.sumo, kinds=kinds, sizes=sizes)
        session.before_step = on_step
        session.start()
        self._session = session
        self._ego, self._seed, self._steps, self._track_err, self._done = ego, seed, 0, 0.0, False
        try:
            ls = session.libsumo
            session.run_until(warmup)
            deadline = max(warmup, ego.depart) + 120.0
            while ego.id not in ls.vehicle.getIDList() or session.time < ego.depart:
                if session.time > deadline:
                    raise CoplanError(f"the ego {ego.id!r} did not enter the net within 120 s of its "
                                      f"departure at {ego.depart} s (its first edge stays blocked)")
                session.step()
            while len(session.recorder.frames) == 0 or session.recorder.times[-1] < session.time - 1e-6:
                session.step()  # align to a recorded frame
            if self.mode == "xy":
                ls.vehicle.setLaneChangeMode(ego.id, 0)
            ls.vehicle.setSpeedMode(ego.id, self.speed_mode)
        except BaseException:
            self.close()
            raise
        self._frame0 = len(session.recorder.frames) - 1
        self._t0 = session.time
        return self.observe()

    # -- observation
    def _ego_row(self, truth: GroundTruth) -> int:
        idx = truth.ego_index
        if idx is None:
            raise CoplanError(f"the ego {self._ego.id!r} is not in the simulation")
        return idx

    def observe(self) -> Observation:
        """The current observation (see ``Observation``)."""
        s = self.session
        hist = s.recorder.truth(last=self.history_frames, ego_id=self._ego.id, dt=self.sumo.record_dt)
        i = self._ego_row(hist)
        state = hist.states[i, -1].copy()
        return Observation(time=s.time, step=self._steps, history=hist, ego_state=state,
                           ego_speed=float(np.hypot(state[AgentState.VX], state[AgentState.VY])),
                           ego_route=s.recorder.routes.get(self._ego.id, ()))

    @property
    def truth(self) -> GroundTruth:
        """Ground truth of the episode so far (from the reset observation on)."""
        s = self.session
        rec = s.recorder
        full = rec.truth(ego_id=self._ego.id, dt=self.sumo.record_dt)
        return full.window(self._frame0, full.num_frames)

    # -- control
    def _check_plan(self, plan) -> np.ndarray:
        try:
            arr = np.asarray(plan, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PlanShapeError(f"plan: expected a numeric [F, >=4] array (x, y, heading, speed), got "
                                 f"{type(plan).__name__} that numpy cannot convert: {exc}") from exc
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 4:
            raise PlanShapeError(f"plan: expected shape [F, >=4] (x, y, heading, speed) with F >= 1, "
                                 f"got shape {arr.shape}")
        bad = ~np.isfinite(arr[:, :4])
        if bad.any():
            r, c = (int(v) for v in np.argwhere(bad)[0])
            raise NonFinitePlanError(f"plan: {int(bad.sum())} non-finite values (NaN/inf), first at row {r}, "
                                     f"column {PlanState(c).name}: {arr[r, c]}")
        if arr.shape[0] * self.plan_dt < self.sumo.step_length - 1e-9:
            raise PlanShapeError(f"plan: {arr.shape[0]} rows at plan_dt={self.plan_dt} s do not reach one "
                                 f"step of {self.sumo.step_length} s")
        return arr

    def _target(self, plan: np.ndarray, current: np.ndarray, speed: float) -> np.ndarray:
        """(x, y, heading, speed) of the plan at time + step_length."""
        dt = self.sumo.step_length
        k = dt / self.plan_dt
        if abs(k - round(k)) < 1e-9:
            return plan[int(round(k)) - 1, :4].copy()
        t = np.concatenate([[0.0], self.plan_dt * np.arange(1, plan.shape[0] + 1)])
        x = np.concatenate([[current[AgentState.X]], plan[:, PlanState.X]])
        y = np.concatenate([[current[AgentState.Y]], plan[:, PlanState.Y]])
        h = np.unwrap(np.concatenate([[current[AgentState.HEADING]], plan[:, PlanState.HEADING]]))
        v = np.concatenate([[speed], plan[:, PlanState.SPEED]])
        return np.array([np.interp(dt, t, x), np.interp(dt, t, y), float(wrap_angle(np.interp(dt, t, h))),
                         np.interp(dt, t, v)])

    def step(self, plan) -> Observation:
        """Apply the plan's next state to the ego, advance SUMO one step, return the observation.

        Raises:
            PlanError (a subclass): the plan is rejected; nothing was applied, except for
                ``PlanPlacementError`` after the step, when SUMO put the ego off its lanes
                (the episode is then over).
            CoplanError: the episode is over (the ego left the net).
        """
        if self._done:
            raise CoplanError("the episode is over (the ego left the net or its lanes); call reset()")
        s = self.session
        ls = s.libsumo
        arr = self._check_plan(plan)
        obs_truth = s.recorder.truth(last=1, ego_id=self._ego.id, dt=self.sumo.record_dt)
        current = obs_truth.states[self._ego_row(obs_truth), -1]
        speed = float(np.hypot(current[AgentState.VX], current[AgentState.VY]))
        x, y, h, v = self._target(arr, current, speed)
        move = float(np.hypot(x - current[AgentState.X], y - current[AgentState.Y]))
        if move > self.max_step_displacement:
            raise PlanJumpError(f"plan: the ego would move {move:.2f} m in one {self.sumo.step_length} s step "
                                f"(from ({current[0]:.2f}, {current[1]:.2f}) to ({x:.2f}, {y:.2f})), more than "
                                f"max_step_displacement={self.max_step_displacement} m")
        if v < 0:
            raise PlanShapeError(f"plan: speed must be >= 0 m/s, got {v:.3f} at the next step")
        eid = self._ego.id
        try:
            if self.mode == "xy":
                fx = x + math.cos(h) * self._ego.length / 2
                fy = y + math.sin(h) * self._ego.length / 2
                angle = (90.0 - math.degrees(h)) % 360.0
                ls.vehicle.moveToXY(eid, "", -1, fx, fy, angle, self.keep_route)
                ls.vehicle.setSpeed(eid, v)
            else:
                ls.vehicle.setSpeed(eid, v)
        except Exception as exc:  # libsumo.TraCIException
            raise PlanPlacementError(f"plan: SUMO could not place the ego at ({x:.2f}, {y:.2f}), heading "
                                     f"{h:.3f} rad: {exc}") from exc
        s.step()
        self._steps += 1
        if eid not in ls.vehicle.getIDList():
            self._done = True
            return None  # type: ignore[return-value]
        if not ls.vehicle.getLaneID(eid):
            self._done = True
            raise PlanPlacementError(f"plan: SUMO cannot place the ego on its route's lanes at ({x:.2f}, "
                                     f"{y:.2f}); off the road network the other road users cannot see it")
        if self.mode == "xy":
            got = s.recorder.truth(last=1, ego_id=eid, dt=self.sumo.record_dt)
            reached = got.states[self._ego_row(got), -1, :2]
            self._track_err = max(self._track_err, float(np.hypot(reached[0] - x, reached[1] - y)))
        return self.observe()

    def run(self, callback: Callable[[Observation], np.ndarray], duration: float, *,
            catch_callback_errors: bool = True) -> EpisodeResult:
        """Drive the ego with ``callback`` for ``duration`` [s] (or until it leaves the net).

        A rejected plan (``PlanError``) ends the episode as failed; so does an exception
        raised by the callback itself when ``catch_callback_errors`` (it is logged).
        """
        duration = check_time("duration", duration, allow_zero=False)
        if duration > self.max_duration + 1e-9:
            raise ConfigError(f"duration: expected <= max_duration={self.max_duration} s, got {duration}")
        n = int(round(duration / self.sumo.step_length))
        obs = self.observe()
        failed, reason, etype = False, "", None
        for _ in range(n):
            try:
                plan = callback(obs)
            except Exception as exc:
                if not catch_callback_errors:
                    raise
                log.warning("closed-loop callback raised at t=%.1f s: %r", obs.time, exc)
                failed, reason, etype = True, f"callback raised {type(exc).__name__}: {exc}", type(exc).__name__
                break
            try:
                obs = self.step(plan)
            except PlanError as exc:
                log.info("plan rejected at t=%.1f s: %s", obs.time, exc)
                failed, reason, etype = True, str(exc), type(exc).__name__
                break
            if obs is None:
                reason = "ego arrived (left the net at the end of its route)"
                break
        truth = self.truth
        ego_col = [c for c in truth.collisions if self._ego.id in c[1:]]
        return EpisodeResult(failed=failed, reason=reason, error_type=etype, truth=truth, steps=self._steps,
                             duration=self._steps * self.sumo.step_length, ego_collisions=ego_col,
                             max_tracking_error=self._track_err if self.mode == "xy" else float("nan"),
                             seed=self._seed)


# ------------------------------------------------------------------- reactivity
@dataclass(frozen=True)
class ReactivityConfig:
    """The go-versus-yield counterfactual (see the module doc)."""

    horizon: float = 5.0  # [s] the endpoint compared between branches
    threshold: float = 1.0  # [m] endpoint difference that counts as a change
    lookahead: float = 3.0  # [s] simulated after the horizon to find agents that conflict late
    warmup: float = 60.0  # [s] traffic before the search for a branch point starts
    approach: tuple[float, float] = (5.0, 60.0)  # [m] ego front to stop line at the branch point
    min_speed: float = 4.0  # [m/s] ego speed at the branch point
    yield_decel: float = 3.0  # [m/s^2] branch at the last frame a stop at this deceleration is possible
    max_decel: float = 4.5  # [m/s^2] the yield branch's deceleration may not exceed this
    stop_margin: float = 1.0  # [m] the yielding ego stops this far before the stop line
    go_speed_mode: int = 0b100111  # SUMO speed mode of "go": keep the leader gap and the accel/decel
    #   limits (bits 0-2), ignore right of way and red lights (bits 3, 4 off), disregard junction foes (bit 5)
    max_search: float = 120.0  # [s] after the warm-up (or the dedicated ego's departure) to find one
    depart_spread: float = 30.0  # [s] a dedicated ego departs at warmup + U(0, spread), drawn from the seed
    foe_distance: float = 40.0  # [m] branch only with a junction foe this close to the junction (0: any)
    announce_stop: bool = True  # "yield" also registers a SUMO stop at its stop point (see the module doc)
    placebo: bool = True  # also run "go" twice and report the largest difference (expect 0 m)
    branching: str = "auto"  # "state" (saveState/loadState), "replay" (rerun the seed), "auto"
    #   ("auto": replay when pedestrians walk under the striping model, else state)
    conflict: ConflictConfig = field(default_factory=ConflictConfig)

    def __post_init__(self):
        for name in ("horizon", "threshold", "yield_decel", "max_decel", "max_search", "min_speed"):
            v = getattr(self, name)
            if not is_finite_number(v) or v <= 0:
                raise ConfigError(f"ReactivityConfig.{name}: expected > 0, got {v!r}")
        for name in ("lookahead", "warmup", "stop_margin", "depart_spread", "foe_distance"):
            v = getattr(self, name)
            if not is_finite_number(v) or v < 0:
                raise ConfigError(f"ReactivityConfig.{name}: expected >= 0, got {v!r}")
        if self.branching not in ("auto", "state", "replay"):
            raise ConfigError(f"ReactivityConfig.branching: expected 'auto', 'state' or 'replay', "
                              f"got {self.branching!r}")
        lo, hi = self.approach
        if not (is_finite_number(lo) and is_finite_number(hi) and self.stop_margin < lo < hi):
            raise ConfigError(f"ReactivityConfig.approach: expected stop_margin < min < max [m], got {self.approach!r}")


@dataclass(frozen=True)
class ReactivityScene:
    """One seed's counterfactual.

    Fields:
        seed, branch_time [s], ego_id (the car that was the ego), ego_route, ego_speed
        [m/s] and ego_gap [m] (front to stop line) at the branch point; ego_signal: the ego's traffic-light state there (SUMO's
        letter, "" without a light); skipped: why no branch was made ("" when one was);
        interacting: agents conflicting with the ego (either branch); target: the earliest
        of them or None; shifts: agent id -> endpoint difference [m] between go and yield
        for the interacting agents; target_shift [m] (NaN without target); placebo_shift:
        the largest endpoint difference of any agent between two "go" branches [m].
    """

    seed: int
    branch_time: float
    ego_id: str | None
    ego_route: tuple[str, ...]
    ego_speed: float
    ego_gap: float
    ego_signal: str
    skipped: str
    interacting: tuple[str, ...]
    target: str | None
    shifts: dict[str, float]
    target_shift: float
    placebo_shift: float


@dataclass(frozen=True)
class ReactivityReport:
    """All scenes of ``measure_reactivity`` and the figure: the share of interacting scenes
    whose target's endpoint changed by more than ``threshold``."""

    scenes: tuple[ReactivityScene, ...]
    threshold: float
    horizon: float

    @property
    def num_interacting(self) -> int:
        return sum(1 for s in self.scenes if s.target is not None)

    @property
    def num_changed(self) -> int:
        return sum(1 for s in self.scenes if s.target is not None and s.target_shift > self.threshold)

    @property
    def fraction_changed(self) -> float:
        """Changed targets / interacting scenes (NaN without interacting scene)."""
        n = self.num_interacting
        return self.num_changed / n if n else float("nan")

    @property
    def fraction_any_changed(self) -> float:
        """Interacting scenes where any interacting agent changed by > threshold."""
        inter = [s for s in self.scenes if s.target is not None]
        if not inter:
            return float("nan")
        return sum(1 for s in inter if any(v > self.threshold for v in s.shifts.values())) / len(inter)

    @property
    def placebo_max_shift(self) -> float:
        vals = [s.placebo_shift for s in self.scenes if not s.skipped and np.isfinite(s.placebo_shift)]
        return max(vals) if vals else float("nan")

    def summary(self) -> str:
        branched = sum(1 for s in self.scenes if not s.skipped)
        return (f"reactivity: {self.num_changed}/{self.num_interacting} interacting scenes "
                f"({100 * self.fraction_changed:.0f} %) have the target's endpoint moved by > {self.threshold:g} m "
                f"after {self.horizon:g} s (go vs yield); any interacting agent moved in "
                f"{100 * self.fraction_any_changed:.0f} %; {branched}/{len(self.scenes)} seeds branched; "
                f"placebo (go vs go) max shift {self.placebo_max_shift:.3g} m")


def _gap_to_stop_line(ls, eid: str, info: NetInfo) -> float | None:
    """[m] from the vehicle's front to the end of its lane, when that lane ends at an intersection."""
    road = ls.vehicle.getRoadID(eid)
    if info.edge_to_node.get(road) not in info.junctions:
        return None  # inside a junction, or on an edge that does not end at an intersection
    lane = ls.vehicle.getLaneID(eid)
    return float(ls.lane.getLength(lane) - ls.vehicle.getLanePosition(eid))


def _movement_foes(sim: SumoSession, eid: str, info: NetInfo, max_dist: float) -> dict[str, float]:
    """Vehicles whose movement through the ego's next junction is a SUMO foe of the ego's,
    not past that junction yet, at most ``max_dist`` [m] before it and not held by a red
    light: id -> distance [m]."""
    ls = sim.libsumo
    routes = sim.recorder.routes
    road = ls.vehicle.getRoadID(eid)
    junction = info.edge_to_node.get(road)
    if junction not in info.movement_foes:
        return {}
    mine = info.movement_at(routes.get(eid, ()), junction, ls.vehicle.getVehicleClass(eid))
    foes_of = info.movement_foes[junction].get(mine, frozenset()) if mine else frozenset()
    out: dict[str, float] = {}
    for vid in ls.vehicle.getIDList():
        if vid == eid:
            continue
        mv = info.movement_at(routes.get(vid, ()), junction, ls.vehicle.getVehicleClass(vid))
        if mv is None or mv not in foes_of:
            continue
        vroad = ls.vehicle.getRoadID(vid)
        if vroad.startswith(f":{junction}_"):
            d = 0.0  # inside the junction
        else:
            d = float(ls.vehicle.getDrivingDistance(vid, mv[0], info.edge_lengths[mv[0]]))
            if d < 0 or d > 1e6:  # already past the junction (or unreachable)
                continue
            tls = ls.vehicle.getNextTLS(vid)
            if tls and tls[0][3] in "rRu":
                continue  # held by a red light: it cannot meet the ego now
        if d <= max_dist:
            out[vid] = d
    return out


def _run_branch(sim: SumoSession, eid: str, frames: int, plan: str, v0: float, decel: float,
                cfg: ReactivityConfig) -> GroundTruth:
    """Drive the ego by ``plan`` ("go" / "yield") from the branch point; the branch's frames."""
    ls = sim.libsumo
    n0 = len(sim.recorder.frames)
    if plan == "go":
        ls.vehicle.setSpeedMode(eid, cfg.go_speed_mode)
        ls.vehicle.setSpeed(eid, v0)
    elif plan == "yield" and cfg.announce_stop:
        lane = ls.vehicle.getLaneID(eid)
        # SUMO refuses a stop its driver could not make at the vType's deceleration
        ls.vehicle.setDecel(eid, max(ls.vehicle.getDecel(eid), 1.2 * decel + 0.5))
        ls.vehicle.setStop(eid, ls.vehicle.getRoadID(eid), pos=ls.lane.getLength(lane) - cfg.stop_margin,
                           laneIndex=ls.vehicle.getLaneIndex(eid), duration=1e5)
    dt = sim.sumo.step_length
    k = 0
    while len(sim.recorder.frames) < n0 + frames:
        if plan == "yield" and eid in ls.vehicle.getIDList():
            ls.vehicle.setSpeed(eid, max(0.0, v0 - decel * (k + 1) * dt))
        sim.step()
        k += 1
    full = sim.recorder.truth(dt=sim.sumo.record_dt, ego_id=eid)
    return full.window(n0 - 1, full.num_frames)  # the branch frame and the frames after it


def _endpoint_shift(a: GroundTruth, b: GroundTruth, aid: str, frame: int) -> float:
    ia = np.flatnonzero(a.ids == aid)
    ib = np.flatnonzero(b.ids == aid)
    if not ia.size or not ib.size:
        return float("nan")
    both = a.present[ia[0], :frame + 1] & b.present[ib[0], :frame + 1]
    if not both.any():
        return float("nan")
    f = int(np.flatnonzero(both)[-1])
    return float(np.linalg.norm(a.xy[ia[0], f] - b.xy[ib[0], f]))


def _conflicts(ego_truth: GroundTruth, other: GroundTruth, info: NetInfo,
               cfg: ConflictConfig) -> dict[str, tuple[float, float]]:
    """Path conflicts of ``other``'s agents with the ego of ``ego_truth`` (same frames)."""
    hits = find_conflicts(ego_truth, ego_truth.ego_index, info.junctions, config=cfg, others=other)
    return {str(other.ids[a]): c for a, c in hits.items()}


def measure_reactivity(net: NetworkFiles | str | Path, seeds: Iterable[int], *,
                       demand: DemandConfig | None = None, drivers: DriverConfig | None = None,
                       sumo: SumoConfig | None = None, config: ReactivityConfig | None = None,
                       ego: EgoSpec | None = None) -> ReactivityReport:
    """Go-versus-yield counterfactual, one scene per seed (see the module doc).

    Per seed the traffic warms up for ``config.warmup`` s. Then the **ego** is the first
    car (``ego=None``, the default: any SUMO-driven car, as ``cut_scenes`` picks its AVs) or
    the dedicated ``ego`` (an ``EgoSpec``, departing at ``warmup + U(0, depart_spread)``)
    that reaches a **branch point**: on the last lane before a junction, at least
    ``min_speed``, so close to the stop line that a stop at ``yield_decel`` is just still
    possible (and one at ``max_decel`` is), with no slower leader before the stop line,
    and with a junction foe (another vehicle whose movement through that junction
    conflicts with the ego's, by SUMO's foe matrix) within ``foe_distance`` of it. There
    the scene is branched ("go", "yield", and the "go" placebo; by state or by replay,
    see ``ReactivityConfig.branching``) and each branch runs ``horizon + lookahead`` s.

    Interacting agents: those whose paths conflict with the ego's "go" path (the
    ``ConflictConfig`` rule, their paths from either branch) plus the junction foes at
    the branch point, all already in the net then. The target is the earliest conflict,
    else the nearest junction foe. A seed without a branch point is kept as skipped.
    """
    cfg = config or ReactivityConfig()
    demand = DemandConfig() if demand is None else demand
    drivers = DriverConfig() if drivers is None else drivers
    sumo = SumoConfig() if sumo is None else sumo
    for name, obj, cls in (("demand", demand, DemandConfig), ("drivers", drivers, DriverConfig),
                           ("sumo", sumo, SumoConfig), ("config", cfg, ReactivityConfig)):
        if not isinstance(obj, cls):
            raise ConfigError(f"{name}: expected a {cls.__name__}, got {type(obj).__name__}")
    if ego is not None and not isinstance(ego, EgoSpec):
        raise ConfigError(f"ego: expected None or an EgoSpec, got {type(ego).__name__}")
    info = net_info(net)
    scenes = []
    for seed in seeds:
        seed = check_seed(seed)
        spec = None
        if ego is not None:
            u = float(np.random.default_rng(np.random.SeedSequence([seed, 0xE90])).uniform())
            spec = dataclasses.replace(ego, depart=round(cfg.warmup + u * cfg.depart_spread, 1))
        folder = Path(tempfile.mkdtemp(prefix="coplan-react-"))
        try:
            scenes.append(_one_reactivity_scene(net, info, seed, spec, demand, drivers, sumo, cfg, folder))
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        log.info("reactivity seed %d: %s", seed, scenes[-1])
    return ReactivityReport(tuple(scenes), cfg.threshold, cfg.horizon)


def _branching(cfg: ReactivityConfig, demand: DemandConfig, sumo: SumoConfig) -> str:
    if cfg.branching != "auto":
        return cfg.branching
    return "replay" if demand.pedestrian_rate > 0 and sumo.pedestrian_model == "striping" else "state"


def _branch_point(sim: SumoSession, vid: str, info: NetInfo, cfg: ReactivityConfig):
    """(gap, v0, decel, signal, junction foes) when ``vid`` is at a branch point, else None."""
    ls = sim.libsumo
    v0 = float(ls.vehicle.getSpeed(vid))
    if v0 < cfg.min_speed:
        return None
    gap = _gap_to_stop_line(ls, vid, info)
    if gap is None or not cfg.approach[0] <= gap <= cfg.approach[1]:
        return None
    if gap - cfg.stop_margin > v0 * v0 / (2.0 * cfg.yield_decel):
        return None  # still further out than a firm stop needs: branch later
    decel = v0 * v0 / (2.0 * (gap - cfg.stop_margin))
    if decel > cfg.max_decel:
        return None
    leader = ls.vehicle.getLeader(vid, gap + 5.0)
    if leader and leader[0] and leader[1] < gap and ls.vehicle.getSpeed(leader[0]) < v0 - 2.0:
        return None  # a slower leader before the stop line: the ego could not "go"
    foes = _movement_foes(sim, vid, info, cfg.foe_distance)
    if cfg.foe_distance > 0 and not foes:
        return None
    tls = ls.vehicle.getNextTLS(vid)
    return gap, v0, decel, (tls[0][3] if tls else ""), foes


def _one_reactivity_scene(net, info: NetInfo, seed: int, spec: EgoSpec | None, demand, drivers,
                          sumo: SumoConfig, cfg: ReactivityConfig, folder: Path) -> ReactivityScene:
    t_search_end = (cfg.warmup if spec is None else spec.depart) + cfg.max_search
    routes, kinds, sizes, _ = prepare_run(net, t_search_end + cfg.horizon + cfg.lookahead + 30.0,
                                          demand=demand, drivers=drivers, seed=seed, warmup=0.0, ego=spec,
                                          folder=folder)
    mode = _branching(cfg, demand, sumo)

    def session() -> SumoSession:
        return SumoSession(net, routes, seed=seed, sumo=sumo, kinds=kinds, sizes=sizes)

    frames = int(round((cfg.horizon + cfg.lookahead) / sumo.record_dt))
    plans = ["go", "yield"] + (["go"] if cfg.placebo else [])
    results: list[GroundTruth] = []
    with session() as sim:
        # 1. SUMO drives everyone until a car (or the dedicated ego) is at a branch point
        ls = sim.libsumo
        sim.run_until(cfg.warmup, record=False)
        found, eid = None, None
        while sim.time < t_search_end and found is None:
            sim.step()
            if abs(sim.recorder.times[-1] - sim.time) > 1e-6:
                continue  # branch on a recorded frame
            if spec is not None:
                if spec.id not in ls.vehicle.getIDList():
                    if spec.id in sim.recorder.index:
                        break  # the dedicated ego reached the end of its route
                    continue
                cands = [spec.id]
            else:
                cands = [v for v in ls.vehicle.getIDList() if kinds.get(v) == "car"]
            for vid in cands:
                found = _branch_point(sim, vid, info, cfg)
                if found is not None:
                    eid = vid
                    break
        if found is None:
            who = "no car" if spec is None else f"the ego {spec.id!r}"
            return ReactivityScene(seed, float("nan"), None, (), float("nan"), float("nan"), "",
                                   f"no branch point ({who} approached a junction's stop line at speed, "
                                   "free of a slower leader, with a junction foe near)",
                                   (), None, {}, float("nan"), float("nan"))
        gap, v0, decel, signal, link_foes = found
        t_branch = sim.time
        route = tuple(sim.recorder.routes.get(eid, ()))
        # 2. the branches
        if mode == "state":
            state = folder / "branch.xml"
            token = sim.save_state(state)
            for plan in plans:
                sim.load_state(state, token)
                results.append(_run_branch(sim, eid, frames, plan, v0, decel, cfg))
        else:
            results.append(_run_branch(sim, eid, frames, plans[0], v0, decel, cfg))
    if mode == "replay":
        for plan in plans[1:]:
            with session() as sim:  # the same seed and commands reproduce the branch point exactly
                sim.run_until(cfg.warmup, record=False)
                sim.run_until(t_branch)
                results.append(_run_branch(sim, eid, frames, plan, v0, decel, cfg))
    go, yld = results[0], results[1]
    placebo = results[2] if cfg.placebo else None
    end = int(round(cfg.horizon / sumo.record_dt))
    conf = _conflicts(go, go, info, cfg.conflict)
    for aid, c in _conflicts(go, yld, info, cfg.conflict).items():
        if aid not in conf or c[0] < conf[aid][0]:
            conf[aid] = c
    # only agents already in the net at the branch point
    at_branch = set(go.ids[go.present[:, 0]].tolist())
    conf = {a: c for a, c in conf.items() if a in at_branch}
    interacting = set(conf) | set(link_foes)
    shifts = {a: _endpoint_shift(go, yld, a, end) for a in interacting}
    shifts = {a: v for a, v in shifts.items() if np.isfinite(v)}
    # the target: the earliest path conflict, else the nearest junction foe
    ranked = sorted((a for a in shifts if a in conf), key=lambda a: (conf[a][0], abs(conf[a][1])))
    ranked += sorted((a for a in shifts if a not in conf), key=lambda a: link_foes[a])
    target = ranked[0] if ranked else None
    placebo_shift = float("nan")
    if placebo is not None:
        vals = [_endpoint_shift(go, placebo, a, end) for a in go.ids.tolist()]
        vals = [v for v in vals if np.isfinite(v)]
        placebo_shift = max(vals) if vals else 0.0
    return ReactivityScene(seed=seed, branch_time=t_branch, ego_id=eid, ego_route=route, ego_speed=v0, ego_gap=gap,
                           ego_signal=signal, skipped="", interacting=tuple(ranked), target=target, shifts=shifts,
                           target_shift=shifts[target] if target else float("nan"), placebo_shift=placebo_shift)
