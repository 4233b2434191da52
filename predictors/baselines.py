"""Baseline predictors: constant velocity, and constant velocity along the lane.

Both implement the ``Predictor`` protocol (``predictors.base``): they predict every fused
agent except the ego, in the order of ``predicted_agents(scene)``, and return a validated
``Prediction`` ``[A,K,F,2]`` (or ``[C,A,K,F,2]`` when given C ego candidates; the
baselines ignore the ego, so the C copies are one broadcast, not C passes).

The current state of an agent is its row at the last history step (x, y, vx, vy). When
that step is not valid, the agent's last valid row is extrapolated to the current time at
its velocity there (the same constant-velocity assumption as the forecast). Every
predicted agent must have at least one valid history step (fused tracks are built from
observed rows, so a ``Scene`` never holds one without); an agent without one, or with a
non-finite value anywhere in its track, raises ``ShapeError`` naming its id.

Example:
    >>> cv = ConstantVelocity(num_modes=6)
    >>> pred = cv.predict(sample.scene)                      # [A,6,25,2]
    >>> pred_c = cv.predict(sample.scene, candidates)        # candidates [C,25,6] -> [C,A,6,25,2]
    >>> lane = ConstantVelocityLane(num_modes=3).predict(sample.scene)
"""
from __future__ import annotations

import logging
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from coplan.config import TimeConfig
from coplan.errors import ConfigError, ShapeError
from coplan.geometry import FrenetFrame, point_segment_distance, polyline_heading, polyline_lengths, relative_heading
from coplan.types import AgentState, AgentType, LaneRelation, LaneType, MapData, Prediction, Scene, Trajectory
from predictors.base import plan_states, predicted_agents

log = logging.getLogger(__name__)

__all__ = ["CVMode", "DEFAULT_CV_MODES", "DEFAULT_LANE_SPEEDS", "ConstantVelocity", "ConstantVelocityLane",
           "current_states"]


@dataclass(frozen=True)
class CVMode:
    """One constant-velocity mode: the current speed times ``speed_scale``, turning at ``yaw_rate``.

    speed_scale: [-] factor on the current speed (0 = stands still)
    yaw_rate:    [rad/s] constant turn rate applied to the direction of motion (> 0 turns left)
    weight:      [-] prior weight; the K modes used get probabilities proportional to it
    """

    speed_scale: float
    yaw_rate: float
    weight: float


#: The constant-velocity mode table; ``ConstantVelocity(num_modes=K)`` uses its first K rows.
DEFAULT_CV_MODES: tuple[CVMode, ...] = (
    CVMode(1.0, 0.0, 4.0),  # plain constant velocity
    CVMode(1.0, +0.2, 2.0),  # gentle left turn (1 rad over 5 s)
    CVMode(1.0, -0.2, 2.0),  # gentle right turn
    CVMode(0.5, 0.0, 2.0),  # slowing down
    CVMode(1.3, 0.0, 2.0),  # speeding up
    CVMode(0.0, 0.0, 1.0),  # stopping (stands at its current position)
    CVMode(0.5, +0.2, 1.0),
    CVMode(0.5, -0.2, 1.0),
    CVMode(1.3, +0.2, 1.0),
    CVMode(1.3, -0.2, 1.0),
)

#: (speed scale, prior weight) of the along-lane modes of ``ConstantVelocityLane``.
DEFAULT_LANE_SPEEDS: tuple[tuple[float, float], ...] = (
    (1.0, 4.0), (0.5, 2.0), (1.3, 2.0), (0.0, 1.0), (0.75, 1.0), (1.15, 1.0), (0.25, 0.5), (1.5, 0.5),
    (0.9, 0.5), (1.1, 0.5),
)


# ----------------------------------------------------------------------------- helpers
def current_states(scene: Scene, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Current position, velocity and yaw of fused agents ``rows`` (default: ``predicted_agents``).

    Returns:
        xy      [A,2] [m] position at the current time: the last valid row's position plus
                its velocity times the time elapsed since it (0 when the current step is valid)
        vel     [A,2] [m/s] global-frame velocity of the last valid row
        heading [A] [rad] yaw (box heading) of the last valid row
    Raises ``ShapeError`` naming the first agent with a non-finite value in its track or
    with no valid history step.
    """
    fused = scene.fused
    rows = predicted_agents(scene) if rows is None else np.asarray(rows, dtype=np.int64)
    states = fused.states[rows]  # [A,T,5]
    valid = fused.valid[rows]
    finite = np.isfinite(states).all(axis=(1, 2))
    if not finite.all():
        a = int(np.flatnonzero(~finite)[0])
        steps = np.flatnonzero(~np.isfinite(states[a]).all(axis=-1)).tolist()
        raise ShapeError(f"scene {scene.scene_id}: fused track of agent id {str(fused.ids[rows[a]])!r} holds "
                         f"non-finite states at history steps {steps}; predictors reject NaN/inf inputs")
    has_valid = valid.any(axis=1)
    if not has_valid.all():
        a = int(np.flatnonzero(~has_valid)[0])
        raise ShapeError(f"scene {scene.scene_id}: agent id {str(fused.ids[rows[a]])!r} has no valid history step "
                         f"(expected at least 1 of {fused.num_steps}); it cannot be predicted")
    t = fused.timestamps
    last = t.shape[0] - 1 - np.argmax(valid[:, ::-1], axis=1)  # [A] last valid step
    row = states[np.arange(rows.shape[0]), last]  # [A,5]
    gap = t[-1] - t[last]  # [A] [s]
    vel = row[:, AgentState.VX:AgentState.VY + 1]
    xy = row[:, AgentState.X:AgentState.Y + 1] + vel * gap[:, None]
    return xy, vel, row[:, AgentState.HEADING]


def _check_common(num_modes: int, future_steps: int, dt: float) -> None:
    if int(num_modes) != num_modes or num_modes < 1:
        raise ConfigError(f"num_modes must be an integer >= 1, got {num_modes!r}")
    if int(future_steps) != future_steps or future_steps < 1:
        raise ConfigError(f"future_steps must be an integer >= 1, got {future_steps!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be > 0 s, got {dt!r}")


def _finish(scene: Scene, rows: np.ndarray, traj: np.ndarray, prob: np.ndarray, dt: float,
            ego_plans, future_steps: int, who: str) -> Prediction:
    """Broadcast over the candidates (if any), wrap and validate."""
    plans = plan_states(ego_plans, future_steps)
    if plans is not None:
        c = plans.shape[0]
        traj = np.repeat(traj[None], c, axis=0)  # one vectorised copy per candidate, writeable
        prob = np.repeat(prob[None], c, axis=0)
    pred = Prediction(trajectories=traj, probabilities=prob, agent_ids=scene.fused.ids[rows], dt=float(dt),
                      t0=scene.timestamp)
    return pred.validate(f"{who} prediction for scene {scene.scene_id}")


# ------------------------------------------------------------------ constant velocity
class ConstantVelocity:
    """Constant-velocity predictor, optionally multimodal.

    Mode k of K moves the agent from its current position (see ``current_states``) at
    ``modes[k].speed_scale`` times its current speed, starting along its current direction
    of motion and turning at the constant ``modes[k].yaw_rate`` (an arc; a straight line
    when the yaw rate is 0). Mode probabilities are the modes' weights, normalised over
    the K used; K = 1 is plain constant velocity with probability 1. The default table
    ``DEFAULT_CV_MODES`` (10 rows) orders, for K = 6: constant velocity, +-0.2 rad/s turns,
    half speed, 1.3x speed, standing still.

    Args:
        num_modes:    K, at most ``len(modes)``.
        future_steps: F (25 = 5 s at 5 Hz by default, from ``TimeConfig``).
        dt:           [s] step of the prediction.
        modes:        the mode table (default ``DEFAULT_CV_MODES``).

    ``predict(scene)`` -> ``Prediction`` [A,K,F,2]; ``predict(scene, ego_plans [C,F,k])`` ->
    [C,A,K,F,2], the same for every candidate (the ego is ignored).
    """

    def __init__(self, num_modes: int = 1, future_steps: int = TimeConfig.future_steps,
                 dt: float = TimeConfig.dt, *, modes: Sequence[CVMode] = DEFAULT_CV_MODES):
        _check_common(num_modes, future_steps, dt)
        modes = tuple(modes)
        if num_modes > len(modes):
            raise ConfigError(f"num_modes={num_modes} exceeds the {len(modes)} rows of the mode table; "
                              "pass a longer `modes` table")
        used = modes[:num_modes]
        weights = np.array([m.weight for m in used], dtype=np.float64)
        if not np.all(np.isfinite(weights)) or np.any(weights <= 0):
            raise ConfigError(f"mode weights must be finite and > 0, got {weights.tolist()}")
        self.num_modes = int(num_modes)
        self.future_steps = int(future_steps)
        self.dt = float(dt)
        self.modes = used
        self._scales = np.array([m.speed_scale for m in used], dtype=np.float64)  # [K]
        self._yaw_rates = np.array([m.yaw_rate for m in used], dtype=np.float64)  # [K]
        self._prob = weights / weights.sum()  # [K]

    def __repr__(self) -> str:
        return f"ConstantVelocity(num_modes={self.num_modes}, future_steps={self.future_steps}, dt={self.dt})"

    @property
    def times(self) -> np.ndarray:
        """[F] [s] time of each predicted step after the current one."""
        return self.dt * np.arange(1, self.future_steps + 1)

    def rollout(self, xy: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Modes from current positions xy [A,2] and velocities vel [A,2] -> [A,K,F,2]."""
        speed = np.hypot(vel[:, 0], vel[:, 1])  # [A]
        moving = speed > 0.0
        inv = np.where(moving, 1.0 / np.where(moving, speed, 1.0), 0.0)
        cos0 = np.where(moving, vel[:, 0] * inv, 1.0)[:, None, None]  # direction of motion
        sin0 = np.where(moving, vel[:, 1] * inv, 0.0)[:, None, None]
        tau = self.times  # [F]
        phi = self._yaw_rates[:, None] * tau  # [K,F] heading change
        # exact arc of a constant turn rate: along = v t sin(phi)/phi, across = v t (1-cos phi)/phi
        along = tau * np.sinc(phi / np.pi)  # [K,F], per unit speed
        across = tau * np.sin(0.5 * phi) * np.sinc(phi / (2.0 * np.pi))
        dist = (speed[:, None] * self._scales)[:, :, None]  # [A,K,1]
        dx = dist * (along * cos0 - across * sin0)
        dy = dist * (along * sin0 + across * cos0)
        return xy[:, None, None, :] + np.stack([dx, dy], axis=-1)

    def predict(self, scene: Scene, ego_plans: Trajectory | np.ndarray | None = None) -> Prediction:
        rows = predicted_agents(scene)
        xy, vel, _ = current_states(scene, rows)
        traj = self.rollout(xy, vel)
        prob = np.broadcast_to(self._prob, (rows.shape[0], self.num_modes)).copy()
        return _finish(scene, rows, traj, prob, self.dt, ego_plans, self.future_steps, "ConstantVelocity")


# ------------------------------------------------------- constant velocity along the lane
@dataclass(frozen=True, eq=False)
class _MapTables:
    map_data: MapData
    successors: list[list[int]]
    seg_cum: np.ndarray  # [L,W] arc length at each centreline vertex [m]
    seg_length: np.ndarray  # [L] [m]
    heading: np.ndarray  # [L,W] centreline heading at each vertex [rad]
    bbox_lo: np.ndarray  # [L,2] lower corner of each centreline's bounding box [m]
    bbox_hi: np.ndarray  # [L,2] upper corner [m]
    drivable: np.ndarray  # [L] bool, lanes a vehicle may be matched to (not bike lanes)


class ConstantVelocityLane:
    """Constant speed along the lane the vehicle is on; constant velocity for everyone else.

    For each predicted VEHICLE:

    1. Lane match: among the lane segments of ``scene.map`` (bike lanes excluded) whose
       centreline passes within ``max_lane_distance`` (3 m) of the current position and
       whose heading at the nearest centreline vertex agrees with the vehicle's yaw within
       ``max_heading_diff`` (45 deg), take the one of least
       ``distance + heading_weight * |heading difference|`` (the heading term separates
       overlapping connector lanes at a junction).
    2. Paths: from that segment, follow ``LaneRelation.SUCCESSOR`` edges
       (``MapData.lane_edges``) until the path reaches beyond the farthest point the
       vehicle can reach in the horizon (at the fastest mode's speed) or a dead end; every
       fork gives a branch. Branches are ordered straightest first (smallest heading change
       between the vehicle's yaw and the path's end); at most ``max_branches`` are kept.
       Beyond a dead end the path continues straight (``FrenetFrame`` extension).
    3. Motion: the vehicle's last valid position is projected to Frenet (s0, d0) on the
       matched segment (``FrenetFrame``; every path starts with that segment and is
       parametrised by arc length from its first vertex, so (s0, d0) hold on each path).
       Along each path's ``FrenetFrame``, s(t) = s0 + v*gap + scale*v*t (v the current
       speed magnitude, gap the time since the last valid row, t = dt..F*dt), and the
       lateral offset decays towards the centreline,
       d(t) = d0 * exp(-(gap + t) / lateral_time_constant) (held when it is None).

    Modes: the first ``min(K, B)`` modes are the B branches at the current speed; any
    further modes are the branches again at the other speed scales of ``lane_speeds``
    (0.5x, 1.3x, standing, ...), branch-major within each scale. Probabilities: uniform
    over the distinct branches used, each branch's share split over its speed variants in
    proportion to the speed weights. K = 1 is the straightest branch at the current speed.

    Pedestrians, bicycles, vehicles with no lane within 3 m (or none agreeing in heading)
    fall back to ``ConstantVelocity`` with the same K (its mode table and probabilities).

    Args:
        num_modes, future_steps, dt: as ``ConstantVelocity``.
        max_lane_distance:    [m] farthest centreline a vehicle is matched to.
        max_heading_diff:     [rad] largest yaw/lane heading disagreement accepted.
        heading_weight:       [m/rad] weight of the heading difference in the match cost.
        lateral_time_constant: [s] decay of the lateral offset; None holds it.
        max_branches:         cap on the branches enumerated per vehicle.
        lane_speeds:          (speed scale, weight) rows of the along-lane modes.
        cv_modes:             mode table of the constant-velocity fallback.
    """

    def __init__(self, num_modes: int = 1, future_steps: int = TimeConfig.future_steps,
                 dt: float = TimeConfig.dt, *, max_lane_distance: float = 3.0,
                 max_heading_diff: float = math.pi / 4, heading_weight: float = 2.0,
                 lateral_time_constant: float | None = 2.0, max_branches: int = 16,
                 lane_speeds: Sequence[tuple[float, float]] = DEFAULT_LANE_SPEEDS,
                 cv_modes: Sequence[CVMode] = DEFAULT_CV_MODES):
        _check_common(num_modes, future_steps, dt)
        lane_speeds = tuple((float(s), float(w)) for s, w in lane_speeds)
        if not lane_speeds or lane_speeds[0][0] != 1.0:
            raise ConfigError("lane_speeds must start with the current-speed row (1.0, weight)")
        if num_modes > len(lane_speeds):
            raise ConfigError(f"num_modes={num_modes} exceeds the {len(lane_speeds)} rows of lane_speeds")
        if any(not (w > 0 and math.isfinite(w)) for _, w in lane_speeds):
            raise ConfigError("lane_speeds weights must be finite and > 0")
        if not max_lane_distance > 0 or not 0 < max_heading_diff <= math.pi or heading_weight < 0:
            raise ConfigError(f"need max_lane_distance > 0, 0 < max_heading_diff <= pi, heading_weight >= 0; "
                              f"got {max_lane_distance}, {max_heading_diff}, {heading_weight}")
        if lateral_time_constant is not None and not lateral_time_constant > 0:
            raise ConfigError(f"lateral_time_constant must be > 0 s or None, got {lateral_time_constant}")
        if int(max_branches) != max_branches or max_branches < 1:
            raise ConfigError(f"max_branches must be an integer >= 1, got {max_branches!r}")
        self.num_modes = int(num_modes)
        self.future_steps = int(future_steps)
        self.dt = float(dt)
        self.max_lane_distance = float(max_lane_distance)
        self.max_heading_diff = float(max_heading_diff)
        self.heading_weight = float(heading_weight)
        self.lateral_time_constant = lateral_time_constant
        self.max_branches = int(max_branches)
        self.lane_speeds = lane_speeds
        self.fallback = ConstantVelocity(num_modes, future_steps, dt, modes=cv_modes)
        self.frame_cache_size = 512
        self._max_scale = max(s for s, _ in lane_speeds[:num_modes])
        self._map_cache: _MapTables | None = None
        self._frames: OrderedDict[bytes, FrenetFrame] = OrderedDict()
        self._layouts: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def __repr__(self) -> str:
        return (f"ConstantVelocityLane(num_modes={self.num_modes}, future_steps={self.future_steps}, "
                f"dt={self.dt})")

    # ----------------------------------------------------------------- lane matching
    def match_lanes(self, map_data: MapData, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """[A] index of the matched lane segment of each position xy [A,2] / yaw [A]; -1 for none.

        Candidate pairs are those whose lane bounding box, grown by ``max_lane_distance``,
        holds the point and whose heading at the nearest centreline vertex agrees; the
        exact point-to-centreline distance (``point_segment_distance``) is computed for
        those pairs only.
        """
        out = np.full(xy.shape[0], -1, dtype=np.int64)
        lanes = map_data.lane_segments
        if xy.shape[0] == 0 or lanes.shape[0] == 0:
            return out
        tables = self._map_tables(map_data)
        r = self.max_lane_distance
        near = ((xy[:, None, :] >= tables.bbox_lo - r) & (xy[:, None, :] <= tables.bbox_hi + r)).all(axis=-1)
        near &= tables.drivable[None, :]
        ai, li = np.nonzero(near)  # candidate pairs, sorted by agent
        if ai.size == 0:
            return out
        nv = ((lanes[li] - xy[ai, None, :]) ** 2).sum(axis=-1).argmin(axis=1)  # nearest vertex [P]
        dhead = np.abs(relative_heading(heading[ai], tables.heading[li, nv]))
        keep = dhead <= self.max_heading_diff
        ai, li, dhead = ai[keep], li[keep], dhead[keep]
        if ai.size == 0:
            return out
        dist = np.empty(ai.size)
        starts = np.flatnonzero(np.r_[True, ai[1:] != ai[:-1]])
        for lo, hi in zip(starts, np.r_[starts[1:], ai.size]):
            dist[lo:hi] = point_segment_distance(xy[ai[lo]][None], lanes[li[lo:hi]])[0]
        cost = np.full(near.shape, np.inf)
        ok = dist <= r
        cost[ai[ok], li[ok]] = dist[ok] + self.heading_weight * dhead[ok]
        best = cost.argmin(axis=1)
        found = np.isfinite(cost[np.arange(xy.shape[0]), best])
        out[found] = best[found]
        return out

    @staticmethod
    def successor_lists(map_data: MapData) -> list[list[int]]:
        """For each lane segment, the sorted segments that are its successors."""
        succ: list[set[int]] = [set() for _ in range(map_data.num_lanes)]
        edges = map_data.lane_edges[map_data.lane_edge_type == LaneRelation.SUCCESSOR]
        for src, dst in edges.tolist():
            if src != dst:
                succ[src].add(dst)
        return [sorted(x) for x in succ]

    def _map_tables(self, map_data: MapData) -> "_MapTables":
        """Per-map lookups (successors, arc lengths, headings), cached for the last map seen."""
        cached = self._map_cache
        if cached is not None and cached.map_data is map_data:
            return cached
        seg_cum = polyline_lengths(map_data.lane_segments)
        tables = _MapTables(map_data=map_data, successors=self.successor_lists(map_data), seg_cum=seg_cum,
                            seg_length=seg_cum[:, -1], heading=polyline_heading(map_data.lane_segments),
                            bbox_lo=map_data.lane_segments.min(axis=1), bbox_hi=map_data.lane_segments.max(axis=1),
                            drivable=map_data.lane_type != LaneType.BIKING)
        self._map_cache = tables
        return tables

    def _frame(self, map_data: MapData, path: tuple[int, ...]) -> FrenetFrame:
        """FrenetFrame of the concatenated centrelines of ``path``, cached by content (LRU)."""
        points = np.concatenate([map_data.lane_segments[s] for s in path], axis=0)
        key = points.tobytes()
        frame = self._frames.get(key)
        if frame is None:
            frame = FrenetFrame(points)
            self._frames[key] = frame
            if len(self._frames) > self.frame_cache_size:
                self._frames.popitem(last=False)
        else:
            self._frames.move_to_end(key)
        return frame

    def branches(self, successors: list[list[int]], seg_length: np.ndarray, start: int,
                 need: float) -> list[tuple[int, ...]]:
        """Paths (tuples of segment indices) from segment ``start`` at least ``need`` metres long.

        ``successors[i]`` lists the successor segments of segment i; ``seg_length`` [L] their
        lengths [m]. Depth-first; a path stops growing once it is long enough or at a dead
        end, and never revisits a segment. At most ``max_branches`` paths, in depth-first
        (successor index) order.
        """
        succ = successors
        out: list[tuple[int, ...]] = []
        stack: list[tuple[tuple[int, ...], float]] = [((start,), float(seg_length[start]))]
        while stack and len(out) < self.max_branches:
            path, length = stack.pop()
            nxt = [s for s in succ[path[-1]] if s not in path]
            if length >= need or not nxt:
                out.append(path)
                continue
            for s in reversed(nxt):  # pop order = successor order
                stack.append((path + (s,), length + seg_length[s]))
        return out

    # ------------------------------------------------------------------------ predict
    def predict(self, scene: Scene, ego_plans: Trajectory | np.ndarray | None = None) -> Prediction:
        rows = predicted_agents(scene)
        xy, vel, yaw = current_states(scene, rows)
        k, f = self.num_modes, self.future_steps
        traj = self.fallback.rollout(xy, vel)  # [A,K,F,2]; lane-matched vehicles are overwritten
        prob = np.broadcast_to(self.fallback._prob, (rows.shape[0], k)).copy()
        is_vehicle = scene.fused.types[rows] == AgentType.VEHICLE
        lane = np.full(rows.shape[0], -1, dtype=np.int64)
        if is_vehicle.any() and scene.map.num_lanes:
            veh = np.flatnonzero(is_vehicle)
            lane[veh] = self.match_lanes(scene.map, xy[veh], yaw[veh])
        matched = np.flatnonzero(lane >= 0)
        if matched.size:
            self._along_lanes(scene, rows, matched, lane, vel, yaw, traj, prob)
        log.debug("scene %s: %d of %d agents follow lanes", scene.scene_id, matched.size, rows.shape[0])
        return _finish(scene, rows, traj, prob, self.dt, ego_plans, f, "ConstantVelocityLane")

    def _mode_layout(self, num_branches: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For B branches: the branch [K], speed-scale row [K] and probability [K] of each mode."""
        layout = self._layouts.get(num_branches)
        if layout is None:
            j = np.arange(self.num_modes)
            branch, scale_row = j % num_branches, j // num_branches  # branch-major within each speed scale
            weight = np.array([w for _, w in self.lane_speeds])[scale_row]
            used = np.unique(branch)
            share = np.bincount(branch, weights=weight, minlength=num_branches)[branch]  # branch's weight total
            prob = weight / share / used.size
            layout = (branch, scale_row, prob)
            self._layouts[num_branches] = layout
        return layout

    def _along_lanes(self, scene: Scene, rows: np.ndarray, matched: np.ndarray, lane: np.ndarray,
                     vel: np.ndarray, yaw: np.ndarray, traj: np.ndarray, prob: np.ndarray) -> None:
        """Fill ``traj``/``prob`` rows of the lane-matched agents (``matched`` into ``rows``) in place."""
        map_data = scene.map
        fused = scene.fused
        agents = rows[matched]
        valid = fused.valid[agents]
        last = fused.num_steps - 1 - np.argmax(valid[:, ::-1], axis=1)
        gap = fused.timestamps[-1] - fused.timestamps[last]  # [M] [s] since the last valid row
        xy_last = fused.states[agents, last, AgentState.X:AgentState.Y + 1]  # [M,2]
        speed = np.hypot(vel[matched, 0], vel[matched, 1])  # [M] [m/s]
        start = lane[matched]  # [M] matched segment
        tau = self.fallback.times  # [F] [s]
        tables = self._map_tables(map_data)
        scales = np.array([s for s, _ in self.lane_speeds])

        # 1. Frenet position on the matched segment. Every path starts with that segment and
        #    is parametrised by arc length from its first vertex, so (s0, d0) carry over.
        s0 = np.empty(matched.size)
        d0 = np.empty(matched.size)
        for seg in np.unique(start):
            on = np.flatnonzero(start == seg)
            s0[on], d0[on] = self._frame(map_data, (int(seg),)).project(xy_last[on])
        need = s0 + speed * (gap + self._max_scale * tau[-1]) + 5.0  # [m] path length wanted (5 m margin)
        s_now = s0 + speed * gap  # [M] arc position at the current time

        # 2. Branches and modes per agent; group the work by path so each frame is used once.
        jobs: dict[tuple[int, ...], list[tuple[int, int, float]]] = {}
        for m in range(matched.size):
            paths = self.branches(tables.successors, tables.seg_length, int(start[m]), float(need[m]))
            if len(paths) > 1:
                end_heading = tables.heading[[p[-1] for p in paths], -1]
                order = np.argsort(np.abs(relative_heading(end_heading, yaw[matched[m]])), kind="stable")
                paths = [paths[i] for i in order]
            branch, scale_row, p = self._mode_layout(len(paths))
            prob[matched[m]] = p
            for j in range(self.num_modes):
                jobs.setdefault(paths[branch[j]], []).append((m, j, scales[scale_row[j]]))

        # 3. Along each path: s(t) = s_now + scale * v * t; d decays towards the centreline.
        for path, items in jobs.items():
            arr = np.array(items)
            ms, js, sc = arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64), arr[:, 2]
            s = s_now[ms, None] + (sc * speed[ms])[:, None] * tau  # [n,F]
            if self.lateral_time_constant is None:
                d = np.broadcast_to(d0[ms, None], s.shape)
            else:
                d = d0[ms, None] * np.exp(-(gap[ms, None] + tau) / self.lateral_time_constant)
            traj[matched[ms], js] = self._frame(map_data, path).to_cartesian(s, d)[0]
