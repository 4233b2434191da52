"""Creeping instead of holding: what ``coplan.plan`` does when every moving candidate is gated.

Scoring falls back to the emergency stop when no candidate passes the gates, and picks a standstill
when only that passes. Held there, an ego whose view of a conflict is blocked (a parked truck at the
corner), or that stands a little short of where it could see, never gets to see more, and freezes.
So, before the emergency stop or the standstill is accepted, ``creep_candidates`` offers slow motions (``CreepConfig.speed``, 2 m/s by default), one
stopping at each of these targets (the front bumper ``LatticeConfig.stop_margin`` before it):

* the red-light stop line (``route.stop_s``);
* the next junction or crosswalk entry (``route.conflict_s``);
* the near edge of each occluded conflicting lane (``planners.safety.ConflictZone``): where the ego
  sees along that lane, the visibility point before the conflict;
* the rear of the nearest lead, less ``FollowingConfig.standstill_gap``;
* ``CreepConfig.distance`` ahead (a target farther away is brought to that);

plus one that rolls on at the creep speed (reached in 2 s). Each target's stop is a quintic from the
current state to rest, over the shortest time that keeps it below the creep speed and below half
the lattice's acceleration and jerk limits (a quintic from rest to rest over T seconds and d metres
peaks at 1.875 d / T [m/s], 5.77 d / T^2 [m/s^2] and 60 d / T^3 [m/s^3]), built by the lattice
itself (``coplan.candidates.generate_candidates`` on the route with that one stop point). A creep
faces every gate (the predicted modes, the safety layer's envelope and occluded zones, the red light,
the drivable area): it is chosen only when that motion itself is safe. The others' futures under a
creep are taken to be those predicted under the emergency stop (the creep is as slow; no extra
predictor call), so their ``PredictionInfo`` rows copy the emergency stop's.

Creeps are offered when the lattice falls back to the emergency stop, and when an ego slower than
the creep speed would stand (its chosen candidate gains less than ``CreepConfig.trigger_progress``:
every moving candidate is gated). They are scored on their own (the creep set's best passing
candidate gets progress 1), and the best one that passes every gate is chosen; the result then
lists them after the lattice's candidates (``PlanResult.candidates``, ``scores``, ``predictions``).
When none passes, the result is the lattice's alone. When a creep wins, ``solver.fallback_reason``
says "crept ..." and the creep is not refined; ``PlanResult.safety.crept`` is True.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from coplan.candidates import CandidateKind, CandidateSet, LatticeConfig, generate_candidates
from coplan.route import Route
from coplan.types import AgentState, Prediction, PredictionInfo, Scene, Trajectory
from planners.safety import FollowingConfig, SafetyGates, lead_mask
from planners.scoring import ScoreTable

QUINTIC_PEAK = 1.875  # peak speed / mean speed of a rest-to-rest quintic
QUINTIC_ACCEL = 10.0 / np.sqrt(3.0)  # peak |acceleration| of a rest-to-rest quintic, x distance / T^2
QUINTIC_JERK = 60.0  # peak |jerk| (at the ends), x distance / T^3
GENTLE = 0.5  # a creep uses at most this share of the lattice's acceleration and jerk limits
_MIN_ADVANCE = 0.1  # [m] targets nearer than this ahead of the front bumper are no creep


def creep_targets(scene: Scene, route: Route, gates: SafetyGates, lattice: LatticeConfig, *, distance: float,
                  following: FollowingConfig) -> np.ndarray:
    """[N] route arc lengths [m] where a creep's FRONT BUMPER stops (sorted, at most ``distance`` ahead).

    The leads are found here (``planners.safety.lead_mask`` on the agents seen now), so that the lead's
    rear is a target with the safety layer on or off; the occluded lanes come from ``gates``."""
    front = route.ego_s + 0.5 * route.ego_length
    targets = [front + distance]
    if route.stop_s is not None:
        targets.append(route.stop_s - lattice.stop_margin)
    targets += [float(c) - lattice.stop_margin for c in route.conflict_s]
    m = scene.map
    for zone in gates.zones:
        if not zone.occluded:
            continue
        seg = m.lane_segments[zone.lane]
        half = float(np.median(np.linalg.norm(m.lane_left[zone.lane] - seg, axis=-1)))
        targets.append(zone.route_s - half - lattice.stop_margin)
    fused = scene.fused
    rows = np.flatnonzero(fused.valid[:, -1] & (np.arange(fused.num_agents) != scene.ego_index))
    now = fused.states[rows, -1]
    lead = rows[lead_mask(route, now[:, :2], now[:, AgentState.HEADING], fused.types[rows], following)]
    if lead.size:
        s, _ = route.frenet.project(fused.states[lead, -1, :2])
        k = int(np.argmin(s))
        targets.append(float(s[k]) - 0.5 * float(fused.sizes[lead[k], 0]) - following.standstill_gap)
    t = np.minimum(np.asarray(targets, dtype=np.float64), front + distance)
    t = np.sort(t[t > front + _MIN_ADVANCE])
    if t.size > 1:
        t = t[np.concatenate([[True], np.diff(t) > 0.5])]
    return t


def concat_candidates(a: CandidateSet, b: CandidateSet) -> CandidateSet:
    """The candidates of ``a`` then those of ``b`` (two sets of one scene and route: ``a.start`` is kept)."""

    def cat(x, y):
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            if isinstance(x, Trajectory):
                return dataclasses.replace(x, states=np.concatenate([x.states, y.states]))
            return type(x)(**{f.name: cat(getattr(x, f.name), getattr(y, f.name)) for f in dataclasses.fields(x)})
        if isinstance(x, np.ndarray):
            return np.concatenate([x, y])
        return x

    return CandidateSet(**{f.name: (a.start if f.name == "start" else cat(getattr(a, f.name), getattr(b, f.name)))
                           for f in dataclasses.fields(CandidateSet)})


def creep_candidates(scene: Scene, route: Route, candidates: CandidateSet, targets: np.ndarray,
                     lattice: LatticeConfig, speed: float) -> CandidateSet | None:
    """The creep candidates (module docstring) from the lattice's start state, or None without a target.

    Returns a ``CandidateSet`` of KEEP (one, at ``speed``) and STOP (one per target) candidates, and
    last the emergency stop (the lattice's own: same start, same deceleration) so that the set can be
    scored alone; ``concat_tables`` leaves it out.
    """
    if targets.size == 0:
        return None
    start = candidates.start
    base = dataclasses.replace(lattice, terminal_speeds=(float(speed),), lateral_offsets=(0.0,), horizons=(2.0,),
                               stop_lateral_offsets=(0.0,), stop_time_factors=(1.0,), include_conflict_stops=True,
                               stop_lookahead=max(lattice.stop_lookahead, 1e3), max_stop_points=None)
    parts = []
    for i, front in enumerate(targets.tolist()):
        travel = front - (start.s + 0.5 * route.ego_length)
        horizon = max(QUINTIC_PEAK * travel / speed, np.sqrt(QUINTIC_ACCEL * travel / (GENTLE * lattice.max_accel)),
                      np.cbrt(QUINTIC_JERK * travel / (GENTLE * lattice.max_jerk)), lattice.min_stop_horizon)
        cfg = dataclasses.replace(base, min_stop_horizon=horizon, max_stop_horizon=horizon)
        one = dataclasses.replace(route, stop_s=None, stop_color=None,
                                  conflict_s=np.array([front + lattice.stop_margin]))
        cands = generate_candidates(scene, one, cfg, start=start)
        keep = cands.labels.kind == CandidateKind.STOP
        if i == 0:
            keep |= cands.labels.kind == CandidateKind.KEEP
            emergency = cands.select(np.array([cands.emergency_index]))
        parts.append(cands.select(np.flatnonzero(keep)))
    out = parts[0]
    for p in parts[1:] + [emergency]:
        out = concat_candidates(out, p)
    return out


def _rows(x, y, n: int):
    """A per-candidate result dataclass (every field [C,...]): the rows of ``x``, then the first ``n`` of ``y``."""
    return type(x)(*(np.concatenate([getattr(x, f.name), getattr(y, f.name)[:n]]) for f in dataclasses.fields(x)))


def _gates_rows(a: SafetyGates | None, b: SafetyGates | None, n: int) -> SafetyGates | None:
    """The gates of ``a``, then those of the first ``n`` candidates of ``b``."""
    if a is None or b is None:
        return None
    lanes = None
    if b.lanes is not None:
        drivable, in_lane, in_junction = b.lanes
        lanes = (type(drivable)(*(getattr(drivable, f.name)[:n] for f in dataclasses.fields(drivable))),
                 in_lane[:n], in_junction[:n])
    return a.concat(dataclasses.replace(b, envelope=b.envelope[:n], occlusion=b.occlusion[:n], lanes=lanes))


def concat_tables(a: ScoreTable, b: ScoreTable, *, best: int) -> ScoreTable:
    """The score table of the lattice (``a``) and of the creeps scored alone (``b``, whose last row, its
    emergency stop, is left out), ``best`` chosen. Each part keeps its own progress normalisation (the
    best passing candidate of its set scores 1)."""
    n = b.total.shape[0] - 1
    cat = np.concatenate
    following = None
    if a.following is not None and b.following is not None:
        fa, fb = a.following, b.following
        following = dataclasses.replace(fa, avoidable=cat([fa.avoidable, fb.avoidable[:n]]),
                                        gate_probability=cat([fa.gate_probability, fb.gate_probability[:n]]),
                                        lead_probability=cat([fa.lead_probability, fb.lead_probability[:n]]))
    return dataclasses.replace(
        a, table=cat([a.table, b.table[:n]]), gates=cat([a.gates, b.gates[:n]]),
        weighted=cat([a.weighted, b.weighted[:n]]), total=cat([a.total, b.total[:n]]), best_index=int(best),
        fallback_reason=None, collisions=_rows(a.collisions, b.collisions, n), ttc=_rows(a.ttc, b.ttc, n),
        drivable=_rows(a.drivable, b.drivable, n), comfort=_rows(a.comfort, b.comfort, n),
        progress_m=cat([a.progress_m, b.progress_m[:n]]), following=following,
        safety=_gates_rows(a.safety, b.safety, n))


def extend_prediction(prediction: Prediction, rows: int, source: int) -> Prediction:
    """``prediction`` [C,...] with ``rows`` copies of its row ``source`` appended ([C+rows,...])."""
    tr, pr = np.asarray(prediction.trajectories), np.asarray(prediction.probabilities)
    return Prediction(trajectories=np.concatenate([tr, np.repeat(tr[source:source + 1], rows, axis=0)]),
                      probabilities=np.concatenate([pr, np.repeat(pr[source:source + 1], rows, axis=0)]),
                      agent_ids=prediction.agent_ids, dt=prediction.dt, t0=prediction.t0)


def extend_info(info: PredictionInfo | None, rows: int, source: int) -> PredictionInfo | None:
    """``PredictionInfo`` with ``rows`` copies of the flags of row ``source`` appended."""
    if info is None:
        return None
    return dataclasses.replace(info, conditioned=np.concatenate([info.conditioned, np.repeat(info.conditioned[source],
                                                                                             rows)]),
                               refined=np.concatenate([info.refined, np.repeat(info.refined[source], rows)]))


__all__ = ["concat_candidates", "concat_tables", "creep_candidates", "creep_targets", "extend_info",
           "extend_prediction"]
