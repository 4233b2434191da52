"""Core data types: frozen dataclasses of numpy arrays, in global (map) coordinates.

Shape letters used throughout:
    A agents, T time steps, F future steps, K modes, C ego candidates,
    L lane segments, P polygons, S traffic-light signals, N target agents,
    E lane-graph edges, W points per map element (21 by default).

Units are SI: metres, seconds, radians (wrapped to (-pi, pi]), m/s. Instances never
change; derive variants with ``dataclasses.replace`` and call ``validate()`` at the
boundaries (reader output, predictor output, planner entry).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from coplan.errors import ShapeError


# ----------------------------------------------------------------------------- enums
class AgentState(IntEnum):
    """Columns of ``AgentTracks.states``."""

    X = 0  # [m]
    Y = 1  # [m]
    HEADING = 2  # [rad]
    VX = 3  # [m/s] global frame
    VY = 4  # [m/s] global frame


class PlanState(IntEnum):
    """Columns of an ego plan (``Trajectory`` made by the planner or the quintic fit)."""

    X = 0  # [m]
    Y = 1  # [m]
    HEADING = 2  # [rad]
    SPEED = 3  # [m/s]
    ACCEL = 4  # [m/s^2] longitudinal
    CURVATURE = 5  # [1/m]


class AgentType(IntEnum):
    """The TFD ``type`` column."""

    VEHICLE = 0
    BICYCLE = 1
    PEDESTRIAN = 2


class SubType(IntEnum):
    """The TFD ``sub_type`` column (the released files also hold the non-road-user codes)."""

    CAR = 0
    TRUCK = 1
    VAN = 2
    BUS = 3
    PEDESTRIAN = 4
    CYCLIST = 5
    TRICYCLIST = 6
    MOTORCYCLIST = 7
    BARROWLIST = 8
    TRAFFICCONE = 9
    UNKNOWN = 10
    UNKNOWN_MOVABLE = 11
    UNKNOWN_UNMOVABLE = 12


class Tag(IntEnum):
    """The TFD ``tag`` column. Infrastructure files hold only OTHERS."""

    AV = 0
    TARGET_AGENT = 1
    AGENT_2 = 2
    AGENT_3 = 3
    AGENT_4 = 4
    AGENT_5 = 5
    OTHERS = 6


class Provenance(IntEnum):
    """Where a fused track's row at one step came from."""

    NONE = 0  # not observed at this step
    VEHICLE = 1  # vehicle view only
    INFRASTRUCTURE = 2  # infrastructure filled a frame the vehicle missed
    BOTH = 3  # both saw it; the vehicle row is kept


class LightColor(IntEnum):
    UNKNOWN = 0
    RED = 1
    YELLOW = 2
    GREEN = 3


class LaneType(IntEnum):
    CITY_DRIVING = 0
    BIKING = 1
    LEFT_TURN_WAITING_ZONE = 2


class TurnDirection(IntEnum):
    NONE = 0
    LEFT = 1
    RIGHT = 2
    UTURN = 3


class LaneRelation(IntEnum):
    """Edge types of the lane graph; an edge (src, dst, r) reads "dst is r of src"."""

    SUCCESSOR = 0
    PREDECESSOR = 1
    LEFT = 2
    RIGHT = 3


class PolygonType(IntEnum):
    CROSSWALK = 0
    STOP_LINE = 1
    JUNCTION = 2


# --------------------------------------------------------------------------- helpers
def _check(cond: bool, where: str, msg: str) -> None:
    if not cond:
        raise ShapeError(f"{where}: {msg}")


def _check_array(where: str, name: str, arr: np.ndarray, shape: tuple, dtype_kind: str,
                 finite: bool = True) -> None:
    """Check ``arr`` has ``shape`` (None entries are free) and dtype kind in ``dtype_kind``."""
    _check(isinstance(arr, np.ndarray), where, f"{name} must be a numpy array, got {type(arr).__name__}")
    _check(arr.ndim == len(shape), where, f"{name} must have {len(shape)} dims {shape}, got shape {arr.shape}")
    for i, (want, got) in enumerate(zip(shape, arr.shape)):
        _check(want is None or want == got, where,
               f"{name} dim {i} must be {want} (expected shape {shape}), got shape {arr.shape}")
    _check(arr.dtype.kind in dtype_kind, where, f"{name} dtype must be of kind {dtype_kind!r}, got {arr.dtype}")
    if finite and arr.dtype.kind == "f":
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ShapeError(f"{where}: {name} has {int(bad.sum())} non-finite values, first at index {idx}")


def _check_enum(where: str, name: str, arr: np.ndarray, enum: type[IntEnum]) -> None:
    values = {int(v) for v in enum}
    bad = ~np.isin(arr, list(values))
    if bad.any():
        raise ShapeError(f"{where}: {name} holds codes {sorted(set(arr[bad].tolist()))} "
                         f"outside {enum.__name__} {sorted(values)}")


# ------------------------------------------------------------------------ agent tracks
@dataclass(frozen=True)
class AgentTracks:
    """Tracks of A agents over T steps of one time grid, global frame.

    The one type for a set of agent tracks: a scene's views on the 5 Hz history grid, the
    sample builder's tracks on the raw 10 Hz frame grid (``coplan.data.samples.FragmentArrays``;
    ``take`` cuts a history out of them), the simulator's ground truth (``coplan.sim.truth.GroundTruth``
    is an ``AgentTracks`` whose ``valid`` says who is in the simulation).

    Fields (all numpy):
        ids        [A] str       object ids as written in the source (unique)
        types      [A] int8      ``AgentType`` codes
        sub_types  [A] int8      ``SubType`` codes
        tags       [A] int8      ``Tag`` codes
        sizes      [A,3] float64 length, width, height [m]
        states     [A,T,5] float64 columns ``AgentState`` (x, y [m], heading [rad], vx, vy [m/s]);
                   zero where not valid
        z          [A,T] float64 box-centre height [m]; zero where not valid
        valid      [A,T] bool    observed at this step
        timestamps [T] float64   [s] Unix time of each step
    """

    ids: np.ndarray
    types: np.ndarray
    sub_types: np.ndarray
    tags: np.ndarray
    sizes: np.ndarray
    states: np.ndarray
    z: np.ndarray
    valid: np.ndarray
    timestamps: np.ndarray

    @property
    def num_agents(self) -> int:
        return int(self.ids.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def num_frames(self) -> int:
        """``num_steps``, by the name used for tracks on the raw frame grid (the simulator, the sample builder)."""
        return self.num_steps

    @property
    def xy(self) -> np.ndarray:
        """[A,T,2] positions [m]."""
        return self.states[..., AgentState.X:AgentState.Y + 1]

    @property
    def heading(self) -> np.ndarray:
        """[A,T] headings [rad]."""
        return self.states[..., AgentState.HEADING]

    @property
    def velocity(self) -> np.ndarray:
        """[A,T,2] global-frame velocity [m/s]."""
        return self.states[..., AgentState.VX:AgentState.VY + 1]

    @property
    def speed(self) -> np.ndarray:
        """[A,T] speed [m/s]."""
        return np.linalg.norm(self.velocity, axis=-1)

    def index_of(self, agent_id: str) -> int:
        """Index of ``agent_id``; KeyError naming the id when absent."""
        hits = np.flatnonzero(self.ids == agent_id)
        if hits.size == 0:
            raise KeyError(f"agent id {agent_id!r} not among {self.num_agents} tracks")
        return int(hits[0])

    def select(self, index: np.ndarray) -> "AgentTracks":
        """Subset of agents by integer index or boolean mask [A], on the same grid.

        Always a plain ``AgentTracks``: a subclass's extras (``coplan.sim.truth.GroundTruth``'s
        ego id, routes, ...) describe the whole set and are not carried over.
        """
        index = np.asarray(index)
        return AgentTracks(
            ids=self.ids[index], types=self.types[index], sub_types=self.sub_types[index], tags=self.tags[index],
            sizes=self.sizes[index], states=self.states[index], z=self.z[index], valid=self.valid[index],
            timestamps=self.timestamps)

    def take(self, agents: np.ndarray, steps: np.ndarray, timestamps: np.ndarray) -> "AgentTracks":
        """Rows ``agents`` [n] at steps ``steps`` [T'] of this grid, as tracks on the grid ``timestamps`` [T'].

        A step outside ``0 .. T-1`` is invalid (zero states). This is how a scene's 5 Hz history
        is cut from tracks on the raw 10 Hz frame grid (``steps`` = raw frames).
        """
        inside = (steps >= 0) & (steps < self.num_steps)
        f = np.clip(steps, 0, self.num_steps - 1)
        valid = self.valid[np.ix_(agents, f)] & inside[None, :]
        return AgentTracks(
            ids=self.ids[agents], types=self.types[agents], sub_types=self.sub_types[agents],
            tags=self.tags[agents], sizes=self.sizes[agents],
            states=np.where(valid[..., None], self.states[np.ix_(agents, f)], 0.0),
            z=np.where(valid, self.z[np.ix_(agents, f)], 0.0), valid=valid, timestamps=timestamps)

    @classmethod
    def empty(cls, timestamps: np.ndarray) -> "AgentTracks":
        """No agents on the grid ``timestamps`` [T]."""
        t = len(timestamps)
        return cls(ids=np.zeros(0, dtype="<U1"), types=np.zeros(0, np.int8), sub_types=np.zeros(0, np.int8),
                   tags=np.zeros(0, np.int8), sizes=np.zeros((0, 3)), states=np.zeros((0, t, 5)),
                   z=np.zeros((0, t)), valid=np.zeros((0, t), bool),
                   timestamps=np.asarray(timestamps, dtype=np.float64))

    def validate(self, where: str = "AgentTracks") -> "AgentTracks":
        a, t = self.ids.shape[0] if self.ids.ndim == 1 else -1, self.timestamps.shape[0]
        _check_array(where, "ids", self.ids, (None,), "U")
        _check_array(where, "timestamps", self.timestamps, (None,), "f")
        _check_array(where, "types", self.types, (a,), "iu")
        _check_array(where, "sub_types", self.sub_types, (a,), "iu")
        _check_array(where, "tags", self.tags, (a,), "iu")
        _check_array(where, "sizes", self.sizes, (a, 3), "f")
        _check_array(where, "states", self.states, (a, t, len(AgentState)), "f")
        _check_array(where, "z", self.z, (a, t), "f")
        _check_array(where, "valid", self.valid, (a, t), "b")
        _check_enum(where, "types", self.types, AgentType)
        _check_enum(where, "sub_types", self.sub_types, SubType)
        _check_enum(where, "tags", self.tags, Tag)
        _check(len(set(self.ids.tolist())) == a, where, "ids must be unique")
        _check(bool(np.all(np.diff(self.timestamps) > 0)), where, "timestamps must increase strictly")
        heading = self.states[..., AgentState.HEADING]
        _check(bool(np.all((heading > -np.pi - 1e-9) & (heading <= np.pi + 1e-9))), where,
               "headings must be wrapped to (-pi, pi]")
        return self


# ------------------------------------------------------------------------------- map
@dataclass(frozen=True)
class MapData:
    """Model-ready map around one scene, global frame.

    Lanes are cut into segments of at most ``MapConfig.segment_length`` metres, each
    resampled to W points; a lane segment is one graph node.

    Fields:
        lane_segments      [L,W,2] float64 centreline points [m], in driving direction
        lane_left          [L,W,2] float64 left boundary, resampled at the same arc fractions
        lane_right         [L,W,2] float64 right boundary
        lane_ids           [L] str   id of the source lane in the HD map (repeated for its pieces)
        lane_piece         [L] int32 index of the piece within its source lane (0 = first)
        lane_type          [L] int8  ``LaneType``
        turn_direction     [L] int8  ``TurnDirection``
        is_intersection    [L] bool
        has_traffic_control [L] bool
        lane_edges         [E,2] int32 (src, dst) segment indices
        lane_edge_type     [E] int8  ``LaneRelation``: dst is the successor/predecessor/left/right of src
        polygons           [P,W,2] float64 closed outlines resampled to W points (crosswalks,
                           junctions); stop lines are resampled open polylines
        polygon_type       [P] int8  ``PolygonType``
        polygon_ids        [P] str   id in the HD map
    """

    lane_segments: np.ndarray
    lane_left: np.ndarray
    lane_right: np.ndarray
    lane_ids: np.ndarray
    lane_piece: np.ndarray
    lane_type: np.ndarray
    turn_direction: np.ndarray
    is_intersection: np.ndarray
    has_traffic_control: np.ndarray
    lane_edges: np.ndarray
    lane_edge_type: np.ndarray
    polygons: np.ndarray
    polygon_type: np.ndarray
    polygon_ids: np.ndarray

    @property
    def num_lanes(self) -> int:
        return int(self.lane_segments.shape[0])

    @property
    def num_polygons(self) -> int:
        return int(self.polygons.shape[0])

    def validate(self, where: str = "MapData") -> "MapData":
        lanes, w = self.lane_segments.shape[:2] if self.lane_segments.ndim == 3 else (-1, -1)
        p, e = self.polygons.shape[0], self.lane_edges.shape[0]
        _check(w >= 2, where, f"lane_segments must be [L,W,2] with W >= 2, got {self.lane_segments.shape}")
        _check_array(where, "lane_segments", self.lane_segments, (lanes, w, 2), "f")
        _check_array(where, "lane_left", self.lane_left, (lanes, w, 2), "f")
        _check_array(where, "lane_right", self.lane_right, (lanes, w, 2), "f")
        _check_array(where, "lane_ids", self.lane_ids, (lanes,), "U")
        _check_array(where, "lane_piece", self.lane_piece, (lanes,), "iu")
        _check_array(where, "lane_type", self.lane_type, (lanes,), "iu")
        _check_array(where, "turn_direction", self.turn_direction, (lanes,), "iu")
        _check_array(where, "is_intersection", self.is_intersection, (lanes,), "b")
        _check_array(where, "has_traffic_control", self.has_traffic_control, (lanes,), "b")
        _check_array(where, "lane_edges", self.lane_edges, (e, 2), "iu")
        _check_array(where, "lane_edge_type", self.lane_edge_type, (e,), "iu")
        _check_array(where, "polygons", self.polygons, (p, w, 2), "f")
        _check_array(where, "polygon_type", self.polygon_type, (p,), "iu")
        _check_array(where, "polygon_ids", self.polygon_ids, (p,), "U")
        _check_enum(where, "lane_type", self.lane_type, LaneType)
        _check_enum(where, "turn_direction", self.turn_direction, TurnDirection)
        _check_enum(where, "lane_edge_type", self.lane_edge_type, LaneRelation)
        _check_enum(where, "polygon_type", self.polygon_type, PolygonType)
        if e:
            _check(bool(np.all((self.lane_edges >= 0) & (self.lane_edges < lanes))), where,
                   f"lane_edges must index lane segments in [0, {lanes})")
        return self

    @classmethod
    def empty(cls, points: int = 21) -> "MapData":
        z2 = np.zeros((0, points, 2))
        return cls(lane_segments=z2, lane_left=z2, lane_right=z2, lane_ids=np.zeros(0, "<U1"),
                   lane_piece=np.zeros(0, np.int32), lane_type=np.zeros(0, np.int8),
                   turn_direction=np.zeros(0, np.int8), is_intersection=np.zeros(0, bool),
                   has_traffic_control=np.zeros(0, bool), lane_edges=np.zeros((0, 2), np.int32),
                   lane_edge_type=np.zeros(0, np.int8), polygons=z2, polygon_type=np.zeros(0, np.int8),
                   polygon_ids=np.zeros(0, "<U1"))


@dataclass(frozen=True)
class TrafficLights:
    """Signal states per controlled lane over the history steps (missing states carried forward).

    Fields:
        lane_ids   [S] str      HD-map lane id each signal row controls
        positions  [S,2] float64 signal head position [m]
        colors     [S,T] int8   ``LightColor`` of phase 1 (the current colour)
        remaining  [S,T] float64 [s] time left in the current colour; NaN where unknown
    """

    lane_ids: np.ndarray
    positions: np.ndarray
    colors: np.ndarray
    remaining: np.ndarray

    @property
    def num_signals(self) -> int:
        return int(self.lane_ids.shape[0])

    def validate(self, num_steps: int | None = None, where: str = "TrafficLights") -> "TrafficLights":
        s = self.lane_ids.shape[0]
        _check_array(where, "lane_ids", self.lane_ids, (None,), "U")
        _check_array(where, "positions", self.positions, (s, 2), "f")
        _check_array(where, "colors", self.colors, (s, num_steps), "iu")
        _check_array(where, "remaining", self.remaining, (s, num_steps), "f", finite=False)
        _check_enum(where, "colors", self.colors, LightColor)
        return self

    @classmethod
    def empty(cls, num_steps: int) -> "TrafficLights":
        return cls(lane_ids=np.zeros(0, "<U1"), positions=np.zeros((0, 2)),
                   colors=np.zeros((0, num_steps), np.int8), remaining=np.zeros((0, num_steps)))


# ------------------------------------------------------------------ trajectories
@dataclass(frozen=True)
class Trajectory:
    """Ego trajectory (or a batch of them) sampled every ``dt`` seconds after ``t0``.

    Fields:
        states  [...,T,k] float64, columns named by ``columns`` (``PlanState`` by default):
                step i is at time t0 + (i+1)*dt
        dt      [s] step
        t0      [s] time of the current step (the step before states[..., 0, :])
    """

    states: np.ndarray
    dt: float
    t0: float = 0.0
    columns: type[IntEnum] = PlanState

    @property
    def xy(self) -> np.ndarray:
        return self.states[..., :2]

    @property
    def num_steps(self) -> int:
        return int(self.states.shape[-2])

    @property
    def times(self) -> np.ndarray:
        """[T] absolute times [s] of the steps."""
        return self.t0 + self.dt * np.arange(1, self.num_steps + 1)

    def column(self, name: IntEnum) -> np.ndarray:
        """[...,T] one named column, checked against ``columns``."""
        if not isinstance(name, self.columns):
            raise ShapeError(f"Trajectory columns are {self.columns.__name__}, got {name!r}")
        return self.states[..., int(name)]

    def validate(self, where: str = "Trajectory") -> "Trajectory":
        k = len(self.columns)
        _check(self.states.ndim >= 2, where, f"states must be [...,T,{k}], got shape {self.states.shape}")
        _check_array(where, "states", self.states, (None,) * (self.states.ndim - 1) + (k,), "f")
        _check(self.dt > 0, where, f"dt must be positive, got {self.dt}")
        return self


@dataclass(frozen=True)
class Prediction:
    """Multimodal predictions of A agents, global frame.

    Fields:
        trajectories   [...,A,K,F,2] float64 positions [m] at t0 + (i+1)*dt
        probabilities  [...,A,K] float64, summing to 1 over K
        agent_ids      [A] str  which agents (ids of the scene's fused tracks)
        dt             [s]
        t0             [s] current time

    The leading ``...`` is empty for an unconditioned prediction and ``C`` when the
    prediction is conditioned on C ego candidates.
    """

    trajectories: np.ndarray
    probabilities: np.ndarray
    agent_ids: np.ndarray
    dt: float
    t0: float = 0.0

    @property
    def num_modes(self) -> int:
        return int(self.trajectories.shape[-3])

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.trajectories.shape[:-4])

    def validate(self, where: str = "Prediction") -> "Prediction":
        tr, pr = self.trajectories, self.probabilities
        _check(tr.ndim >= 4, where, f"trajectories must be [...,A,K,F,2], got shape {tr.shape}")
        _check_array(where, "trajectories", tr, (None,) * (tr.ndim - 1) + (2,), "f")
        _check_array(where, "probabilities", pr, tuple(tr.shape[:-2]), "f")
        _check_array(where, "agent_ids", self.agent_ids, (tr.shape[-4],), "U")
        _check(bool(np.all(pr >= -1e-9)), where, "probabilities must be >= 0")
        if pr.size:
            _check(bool(np.allclose(pr.sum(-1), 1.0, atol=1e-4)), where, "probabilities must sum to 1 over K")
        _check(self.dt > 0, where, f"dt must be positive, got {self.dt}")
        return self


# ----------------------------------------------------------------------------- scene
@dataclass(frozen=True)
class V2XMeta:
    """Metadata of the infrastructure message the scene's infrastructure data came in.

    timestamp: [s] Unix time the infrastructure data was captured
    delay:     [s] latency of the link (data is ``delay`` seconds old on arrival)
    """

    timestamp: float = 0.0
    delay: float = 0.0


@dataclass(frozen=True)
class Scene:
    """One prediction/planning sample at a current time, global frame.

    All track fields share the history grid ``[T]`` (``T = TimeConfig.history_steps``,
    the last step being the current one).

    Fields:
        scene_id        str, ``<fragment>@<current raw frame>``
        city            str
        vehicle         AgentTracks, the vehicle's own view (includes the AV, tag AV)
        infrastructure  AgentTracks, every raw infrastructure track (the AV's own track removed)
        fused           AgentTracks [A], vehicle view stitched with the infrastructure view
        provenance      [A,T] int8 ``Provenance`` of each fused step
        infra_partner   [A] int32 index into ``infrastructure`` of the stitched partner, -1 if none
        ego_index       int, index of the AV in ``fused``
        map             MapData (cropped around the AV)
        traffic_lights  TrafficLights over the history grid
        target_indices  [N] int32 indices into ``fused`` of the agents to predict (TARGET_AGENT first)
        future          [A,F,2] float64 ground-truth future positions [m] of the fused agents, or None
        future_valid    [A,F] bool, or None
        infra_prediction Prediction over infrastructure-known agents, or None
        v2x             V2XMeta
        dt              [s] history/future step
    """

    scene_id: str
    city: str
    vehicle: AgentTracks
    infrastructure: AgentTracks
    fused: AgentTracks
    provenance: np.ndarray
    infra_partner: np.ndarray
    ego_index: int
    map: MapData
    traffic_lights: TrafficLights
    target_indices: np.ndarray
    future: np.ndarray | None = None
    future_valid: np.ndarray | None = None
    infra_prediction: Prediction | None = None
    v2x: V2XMeta = field(default_factory=V2XMeta)
    dt: float = 0.2

    @property
    def timestamp(self) -> float:
        """[s] current time (the last history step)."""
        return float(self.fused.timestamps[-1])

    @property
    def ego(self) -> AgentTracks:
        """The AV's own history as a one-agent ``AgentTracks``."""
        return self.fused.select(np.array([self.ego_index]))

    @property
    def ego_state(self) -> np.ndarray:
        """[5] the AV's current state (``AgentState`` columns)."""
        return self.fused.states[self.ego_index, -1]

    @property
    def target_ids(self) -> np.ndarray:
        return self.fused.ids[self.target_indices]

    def validate(self, where: str | None = None) -> "Scene":
        where = where or f"Scene {self.scene_id}"
        self.vehicle.validate(f"{where}.vehicle")
        self.infrastructure.validate(f"{where}.infrastructure")
        self.fused.validate(f"{where}.fused")
        self.map.validate(f"{where}.map")
        t, a = self.fused.num_steps, self.fused.num_agents
        for name, tracks in (("vehicle", self.vehicle), ("infrastructure", self.infrastructure)):
            _check(tracks.num_steps == t and np.allclose(tracks.timestamps, self.fused.timestamps), where,
                   f"{name} tracks must share the fused time grid")
        self.traffic_lights.validate(t, f"{where}.traffic_lights")
        _check_array(where, "provenance", self.provenance, (a, t), "iu")
        _check_enum(where, "provenance", self.provenance, Provenance)
        _check(bool(np.all((self.provenance != Provenance.NONE) == self.fused.valid)), where,
               "provenance must be NONE exactly where fused tracks are not valid")
        _check_array(where, "infra_partner", self.infra_partner, (a,), "iu")
        _check(bool(np.all((self.infra_partner >= -1) & (self.infra_partner < self.infrastructure.num_agents))),
               where, "infra_partner must be -1 or index infrastructure tracks")
        _check(0 <= self.ego_index < a, where, f"ego_index {self.ego_index} outside [0, {a})")
        _check_array(where, "target_indices", self.target_indices, (None,), "iu")
        _check(bool(np.all((self.target_indices >= 0) & (self.target_indices < a))), where,
               "target_indices must index fused tracks")
        _check((self.future is None) == (self.future_valid is None), where,
               "future and future_valid must both be given or both be None")
        if self.future is not None:
            _check_array(where, "future", self.future, (a, None, 2), "f")
            _check_array(where, "future_valid", self.future_valid, (a, self.future.shape[1]), "b")
        if self.infra_prediction is not None:
            self.infra_prediction.validate(f"{where}.infra_prediction")
        _check(self.dt > 0, where, f"dt must be positive, got {self.dt}")
        return self


# ------------------------------------------------------------------------ planning
@dataclass(frozen=True)
class SolverInfo:
    """What a refinement solver did. ``fallback_reason`` is set when the best candidate was kept."""

    solver: str  # "osqp", "casadi" or "none"
    status: str
    converged: bool
    iterations: int = 0
    residual: float = float("nan")
    solve_time: float = 0.0  # [s]
    fallback_reason: str | None = None


@dataclass(frozen=True)
class PredictionInfo:
    """How ``coplan.plan`` predicted the others under its C candidates (``coplan.api.prediction``).

    Fields:
        conditioned  [C] bool: the predictor was conditioned on the candidate (False: the row is the
                     prior's prediction, constant velocity, and the candidate could not be chosen)
        refined      [C] bool: the row is the predictor's full prediction (False for a drafted row)
        prior        name of the prior predictor when some rows come from it, else None
        degraded     why fewer candidates were conditioned than configured (the deadline), else None
    """

    conditioned: np.ndarray
    refined: np.ndarray
    prior: str | None = None
    degraded: str | None = None


@dataclass(frozen=True)
class SafetyInfo:
    """What the safety layer, the creep and the hysteresis of ``coplan.plan`` did (``planners.safety``,
    ``coplan.api.creep``).

    Fields:
        envelope_gated   [C] bool: the kinematic envelope gated the candidate
        occlusion_gated  [C] bool: an occluded conflict zone's phantoms gated it
        lead_ids         ids of the agents treated as leads (ahead in the route's lane, heading its way)
        occluded_zones   conflict zones ahead whose approach the ego cannot see
        phantoms         phantom cars placed on them
        infrastructure_clear  fresh infrastructure data covered the conflict zones (no phantom)
        crept            every candidate was gated and the plan creeps (``solver.fallback_reason`` says so)
        kept_previous    True: the previous plan's choice was kept over a better-scored one (hysteresis);
                         False: the best was taken; None: no usable previous plan
    """

    envelope_gated: np.ndarray
    occlusion_gated: np.ndarray
    lead_ids: tuple[str, ...] = ()
    occluded_zones: int = 0
    phantoms: int = 0
    infrastructure_clear: bool = False
    crept: bool = False
    kept_previous: bool | None = None


@dataclass(frozen=True)
class PlanResult:
    """Output of ``coplan.plan``.

    Fields:
        trajectory      Trajectory [F,6] the refined (or fallback) ego plan, ``PlanState`` columns
        candidates      Trajectory [C,F,6] every candidate considered
        predictions     Prediction [C,A,K,F,2] the others' futures conditioned on each candidate
        scores          [C,M] float64 per-metric scores, columns named by ``metric_names``
        metric_names    tuple of M str
        total           [C] float64 total score (gates x weighted sum)
        chosen_index    int, the best candidate (the one refined)
        solver          SolverInfo
        timings         dict stage name -> seconds
        prediction_info PredictionInfo: which rows of ``predictions`` are conditioned, full or drafted,
                        and whether the deadline made the planner condition fewer (None: not recorded)
        safety          SafetyInfo: the safety layer's gates, creeping, hysteresis (None: not recorded)
    """

    trajectory: Trajectory
    candidates: Trajectory
    predictions: Prediction
    scores: np.ndarray
    metric_names: tuple[str, ...]
    total: np.ndarray
    chosen_index: int
    solver: SolverInfo
    timings: dict[str, float] = field(default_factory=dict)
    prediction_info: PredictionInfo | None = None
    safety: SafetyInfo | None = None

    def validate(self, where: str = "PlanResult") -> "PlanResult":
        self.trajectory.validate(f"{where}.trajectory")
        self.candidates.validate(f"{where}.candidates")
        self.predictions.validate(f"{where}.predictions")
        c = self.candidates.states.shape[0]
        _check_array(where, "scores", self.scores, (c, len(self.metric_names)), "f")
        _check_array(where, "total", self.total, (c,), "f")
        _check(0 <= self.chosen_index < c, where, f"chosen_index {self.chosen_index} outside [0, {c})")
        _check(self.predictions.batch_shape == (c,), where,
               f"predictions must be conditioned on the {c} candidates, got batch {self.predictions.batch_shape}")
        return self
