"""CommonRoad scenarios in and out: recorded traffic, map and signals on the raw grid; plans -> CommonRoad.

Needs the optional extra ``commonroad`` (``pip install "coplan[commonroad]"``: commonroad-io);
the import of this module works without it, the functions say what to install.

In::

    from coplan.data.commonroad import recorded_scenario
    rec = recorded_scenario("USA_Lanker-1_1_T-1.xml")  # tracks, map and lights on the raw grid
    rec.truth, rec.infrastructure_table(), rec.map     # the road users and the ego; what the roadside saw

The cooperative ``Scene`` (the ego's sensor model, then the fusion) is
``coplan.sim.commonroad.load_recording(...).scene()``: the vehicle view is the simulator's
sensor model.

Out::

    traj = plan_result_to_commonroad(result, dt=rec.scenario.dt, initial_state=rec.ego_plan_state())
    write_solution(out_dir, rec.scenario, rec.planning_problem_id, traj)   # CommonRoadSolutionWriter

How a scenario is read (every number below is a parameter or a constant of this module):

* **Time.** CommonRoad states are at integer time steps of ``scenario.dt`` (0.1 s for the
  NGSIM scenarios). Scenario time ``tau = time_step * scenario.dt`` [s] is the time base of
  the scene (``AgentTracks.timestamps``, ``Trajectory.t0``). Everything is first put on the
  raw grid of ``TimeConfig.raw_dt`` (0.1 s, what the sensor model and the fusion work on),
  then sliced every ``TimeConfig.stride`` raw frames onto the 5 Hz history (16 steps) and
  future (25 steps). Where a grid time coincides with a recorded time step the recorded
  state is copied exactly; otherwise (a scenario dt that does not divide 0.1 s) it is
  interpolated linearly between the two recorded neighbours (heading along the shorter
  arc), and is invalid when either neighbour is missing. The raw grid starts
  ``stride * (history_steps - 1)`` frames (3 s) before time step 0, so that a scene at
  time step 0 has a full history grid (the recorded vehicles are invalid there: nothing
  was recorded before time step 0).
* **Infrastructure view.** The recorded tracks are what a roadside unit that saw everything
  would report (NGSIM's cameras were on buildings above the road): every recorded road user,
  exact, with its CommonRoad obstacle id (as a string). Box centres come from the obstacle
  shape (a rectangle's ``origin_x_shift`` moves the centre); heights are not in CommonRoad
  and come from ``OBSTACLE_TYPES`` (per obstacle type).
* **Ego.** A planning problem has an initial state but no recorded trajectory. The ego's
  track is made by constant-velocity extrapolation of the initial state (position, heading,
  speed; the acceleration is not used), backwards over the history and forwards over the
  rest of the recording. That track is synthetic: ``RecordedScenario.ego_synthetic``
  [NF] marks every raw frame where it was not given (all but the initial state's frame
  unless ``ego_track`` supplies more), ``RecordedScenario.ego_synthetic_history(step)``
  gives the mask on a scene's history grid. The ego's box is the CommonRoad vehicle type's
  (``EGO_VEHICLE``, the BMW 320i of the CommonRoad benchmarks: 4.508 m x 1.61 m), height
  ``EGO_HEIGHT``. The ego is not part of the infrastructure view (it was not recorded).
* **Map.** Lanelets become HD-map lanes (centre vertices, left/right bounds), then
  ``coplan.data.mapfeatures.segment_map`` cuts them into 21-point segments exactly as for
  V2X-Seq maps; predecessors and successors carry over, ``adjacentLeft/Right`` only when
  they drive the same way (V2X-Seq neighbours are same-direction lanes). Lane type
  ``BIKING`` for bicycle lanes, otherwise ``CITY_DRIVING``; sidewalks are left out and
  crosswalk lanelets become crosswalk polygons. Lanelets that follow an intersection's
  incoming lanelets are intersection lanes; their turn direction is the incoming group's
  left / right / straight listing (either the 2020a "successors" or the newer "outgoing"
  meaning is read), and, where the listing is missing or contradictory, the heading change
  along the lanelet (``TURN_ANGLE``). ``has_traffic_control``: the lanelet has a traffic
  light or a stop line, or follows a lanelet with a traffic light. Stop lines become
  stop-line polylines, each intersection one junction polygon (the convex hull of its
  intersection lanes).
* **Traffic lights.** V2X-Seq keys a signal to a lane; CommonRoad to the approach lanelet with
  a direction (left, straight-right, ...). Each light of an approach lanelet gives one row
  per successor lanelet whose turn direction it covers (``lane_ids`` = that successor; a
  successor no light covers takes the approach's first light), so the route's stop-line rule
  finds the signal of the movement it takes. Colours: ``RED_YELLOW`` is RED (still stop),
  ``INACTIVE`` or an inactive light UNKNOWN; ``remaining`` is the time left in the current
  cycle element [s] (NaN without a cycle, or when UNKNOWN).
* **Other obstacles.** Static road users (parked vehicles) stand over the whole grid in the
  infrastructure view; buildings and pillars (static or environment obstacles) are the
  sensor model's buildings (``RecordedScenario.occluders``: they occlude); construction zones,
  road boundaries and median strips are left out.

Errors: a missing or unreadable file -> ``DataFormatError`` (``path``); no planning problem,
or an unknown id -> ``DataFormatError`` (``field="planningProblem"``); malformed lanelets ->
``MapError``; an ego off every lanelet -> ``RouteError``; the messages name the file and field.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from coplan.config import MapConfig, SampleConfig, TimeConfig
from coplan.data.checks import wrap_exact
from coplan.data.hdmap import HDMap, Lane
from coplan.data.mapfeatures import element_distances, segment_map
from coplan.data.samples import index_in
from coplan.data.tfd import as_trajectory_table
from coplan.errors import ConfigError, DataFormatError, MapError, RouteError, ShapeError
from coplan.geometry import MAX_COORDINATE, polyline_lengths, wrap_angle
from coplan.types import (AgentState, AgentTracks, AgentType, LaneType, LightColor, MapData, PlanResult, PlanState,
                          SubType, Tag, Trajectory, TurnDirection)

__all__ = [
    "OBSTACLE_TYPES", "EGO_ID", "EGO_VEHICLE", "EGO_HEIGHT",
    "RecordedScenario", "read_scenario", "recorded_scenario", "scenario_map", "goal_position", "ego_size",
    "plan_result_to_commonroad", "plan_result_to_prediction", "commonroad_to_plan", "write_solution",
]

EGO_ID = "ego"  # id of the ego's track in every view
EGO_VEHICLE = "BMW_320i"  # CommonRoad VehicleType of the ego (box and wheelbase)
EGO_HEIGHT = 1.45  # [m] the CommonRoad vehicle parameters have no height
TURN_ANGLE = math.radians(35.0)  # [rad] heading change above which an intersection lanelet turns
_UTURN_ANGLE = math.radians(150.0)  # [rad] ... and above which it is a U-turn

# CommonRoad ObstacleType value -> (AgentType, SubType, box height [m]) of a road user.
OBSTACLE_TYPES: dict[str, tuple[AgentType, SubType, float]] = {
    "car": (AgentType.VEHICLE, SubType.CAR, 1.5),
    "taxi": (AgentType.VEHICLE, SubType.CAR, 1.5),
    "priorityVehicle": (AgentType.VEHICLE, SubType.CAR, 1.8),
    "parkedVehicle": (AgentType.VEHICLE, SubType.CAR, 1.5),
    "truck": (AgentType.VEHICLE, SubType.TRUCK, 3.5),
    "bus": (AgentType.VEHICLE, SubType.BUS, 3.2),
    "train": (AgentType.VEHICLE, SubType.BUS, 3.8),  # nearest code: a long, tall vehicle
    "motorcycle": (AgentType.BICYCLE, SubType.MOTORCYCLIST, 1.5),
    "bicycle": (AgentType.BICYCLE, SubType.CYCLIST, 1.7),
    "pedestrian": (AgentType.PEDESTRIAN, SubType.PEDESTRIAN, 1.7),
    "unknown": (AgentType.VEHICLE, SubType.UNKNOWN_MOVABLE, 1.5),
}
# Obstacle types that are not road users but block the view (as buildings in the sensor model).
_OCCLUDER_TYPES = frozenset({"building", "pillar"})

_LIGHT_COLORS = {"red": LightColor.RED, "yellow": LightColor.YELLOW, "redYellow": LightColor.RED,
                 "green": LightColor.GREEN, "inactive": LightColor.UNKNOWN}
# Which TrafficLightDirection values govern each movement.
_COVERS = {
    TurnDirection.LEFT: {"left", "leftStraight", "leftRight", "all"},
    TurnDirection.UTURN: {"left", "leftStraight", "leftRight", "all"},
    TurnDirection.NONE: {"straight", "leftStraight", "straightRight", "all"},
    TurnDirection.RIGHT: {"right", "straightRight", "leftRight", "all"},
}
_ON_GRID = 1e-6  # [time steps] a grid time this close to a recorded step is that step


# ------------------------------------------------------------------------- commonroad-io
def _cr():
    """The commonroad-io modules this adapter uses (imported on first use)."""
    try:
        from commonroad.common import solution
        from commonroad.common.file_reader import CommonRoadFileReader
        from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
        from commonroad.prediction.prediction import TrajectoryPrediction
        from commonroad.scenario.scenario import Scenario
        from commonroad.scenario.state import CustomState
        from commonroad.scenario.trajectory import Trajectory as CRTrajectory
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError("coplan.data.commonroad needs commonroad-io: pip install 'coplan[commonroad]'") from exc
    return dict(solution=solution, reader=CommonRoadFileReader, rect=RectObstacleShape,
                prediction=TrajectoryPrediction, scenario=Scenario, state=CustomState, trajectory=CRTrajectory)


@contextmanager
def _quiet_reader():
    """commonroad-io logs a warning per 2020a intersection reference it maps to the newer format."""
    logger = logging.getLogger("commonroad.common.reader.file_reader_xml")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def read_scenario(path: str | Path):
    """Read a CommonRoad XML (or protobuf) file: ``(Scenario, PlanningProblemSet)``.

    Raises ``DataFormatError`` (with ``path``) when the file does not exist or cannot be parsed.
    """
    cr = _cr()
    path = Path(path)
    if not path.is_file():
        raise DataFormatError("no such CommonRoad scenario file" + (" (it is a folder)" if path.is_dir() else ""),
                              path=path)
    try:
        with _quiet_reader(), warnings.catch_warnings():
            # shapely warns ("invalid value encountered") while commonroad-io builds lanelet
            # polygons from NaN vertices; the checks after reading name the bad vertex instead.
            warnings.simplefilter("ignore", RuntimeWarning)
            scenario, problems = cr["reader"](str(path)).open()
    except Exception as exc:  # the reader raises bare lxml / assertion / value errors
        raise DataFormatError(f"not a readable CommonRoad scenario: {type(exc).__name__}: {exc}", path=path) from exc
    if not (isinstance(scenario.dt, (int, float)) and scenario.dt > 0):
        raise DataFormatError(f"timeStepSize must be > 0 s, got {scenario.dt!r}", path=path, field="timeStepSize")
    return scenario, problems


def _source(source) -> tuple[Any, Any, str]:
    """(Scenario, PlanningProblemSet | None, where) from a path, a Scenario or a (Scenario, set) pair."""
    cr = _cr()
    if isinstance(source, (str, Path)):
        scenario, problems = read_scenario(source)
        return scenario, problems, str(source)
    if isinstance(source, cr["scenario"]):
        return source, None, f"<scenario {source.scenario_id}>"
    if isinstance(source, tuple) and len(source) == 2 and isinstance(source[0], cr["scenario"]):
        return source[0], source[1], f"<scenario {source[0].scenario_id}>"
    raise ConfigError(f"expected a CommonRoad file path, a Scenario or (Scenario, PlanningProblemSet), "
                      f"got {type(source).__name__}")


def _planning_problem(problems, planning_problem_id: int | None, where: str):
    """The planning problem to plan for (the lowest id when ``planning_problem_id`` is None)."""
    found = {} if problems is None else dict(problems.planning_problem_dict)
    if not found:
        raise _error("the scenario has no planning problem, and the ego's initial state comes from one "
                     "(or pass ego_track)", where, "planningProblem")
    if planning_problem_id is None:
        return found[min(found)]
    if planning_problem_id not in found:
        raise _error(f"no planning problem with id {planning_problem_id!r}; the file has ids {sorted(found)}",
                     where, "planningProblem")
    return found[planning_problem_id]


def ego_size(vehicle_type: str = EGO_VEHICLE) -> tuple[float, float, float]:
    """(length, width, wheelbase) [m] of a CommonRoad ``VehicleType`` name (``"BMW_320i"``, ...)."""
    sol = _cr()["solution"]
    try:
        p = sol.vehicle_parameters[sol.VehicleType[vehicle_type]]
    except KeyError:
        raise ConfigError(f"vehicle_type must be one of {[v.name for v in sol.VehicleType]}, got {vehicle_type!r}")
    return float(p.l), float(p.w), float(p.a + p.b)


_GOAL_STEP = 0.25  # [m] spacing at which a goal lanelet's centreline is sampled against the goal region
_NOT_DRIVEN = frozenset({"sidewalk", "crosswalk"})  # lanelet types a goal point is never put on


def goal_position(planning_problem, lanelet_network=None) -> np.ndarray | None:
    """[G,2] goal points [m] of the planning problem: inside its goal region, on its goal lanelets.

    The region is the position of the first goal state that has one (a shape, or the goal
    lanelets' outline). The goal lanelets are the planning problem's own
    (``GoalRegion.lanelets_of_goal_position``), else those of ``lanelet_network`` the region
    overlaps (largest overlap first; sidewalks and crosswalks left out). Each lanelet whose
    centreline enters the region gives one point: the middle of the longest stretch of its
    centreline inside the region (where a car on the lane's centre is in the region). Only when
    no centreline enters it, each overlapping lanelet gives a point of its overlap with the
    region (shapely's ``representative_point``, which lies inside both). Without
    ``lanelet_network`` (or when no lanelet overlaps) the one point is a point inside the region.
    Never the centroid of a union of lanelets, which can lie outside it (an L-shaped goal, or two
    lanelets apart).

    Pass all G points as ``goal_xy`` to ``coplan.route.ego_route`` / ``coplan.plan``: the route
    goes to the one it reaches at least cost. Returns None when no goal state constrains the
    position.
    """
    goal = planning_problem.goal
    for index, state in enumerate(goal.state_list):
        pos = getattr(state, "position", None)
        if pos is None or not hasattr(pos, "shapely_object"):
            continue
        region = pos.shapely_object
        if lanelet_network is None:
            return _inside_point(region)[None]
        ids = list((goal.lanelets_of_goal_position or {}).get(index) or ())
        lanelets = [lanelet_network.find_lanelet_by_id(i) for i in ids]
        lanelets = [l for l in lanelets if l is not None]
        if not lanelets:
            overlap = [(region.intersection(l.polygon.shapely_object).area, l.lanelet_id, l)
                       for l in lanelet_network.lanelets if not (_lanelet_types(l) & _NOT_DRIVEN)]
            lanelets = [l for area, _, l in sorted(overlap, key=lambda t: (-t[0], t[1])) if area > 0.0]
        points = [_goal_point(region, l) for l in lanelets]
        # lanelets whose centreline enters the region first: a car on the lane's centre reaches the region
        # there, not on a lanelet the region only clips at its edge
        chosen = [p for p, on_centre in points if on_centre] or [p for p, _ in points if p is not None]
        if not chosen:
            return _inside_point(region)[None]
        pts = np.stack(chosen)
        first = np.unique(pts, axis=0, return_index=True)[1]
        return pts[np.sort(first)]  # in lanelet order, each point once
    return None


def _inside_point(geometry) -> np.ndarray:
    """[2] a point inside a shapely geometry: its centroid when that lies inside, else ``representative_point``."""
    c = geometry.centroid
    if not geometry.covers(c):
        c = geometry.representative_point()
    return np.array([c.x, c.y], dtype=np.float64)


def _goal_point(region, lanelet) -> tuple[np.ndarray | None, bool]:
    """([2] a point on ``lanelet`` inside ``region``, or None when they do not meet; whether it is on the
    lanelet's centreline) (``goal_position``)."""
    import shapely

    centre = np.asarray(lanelet.center_vertices, dtype=np.float64)[:, :2]
    cum = polyline_lengths(centre)
    if cum[-1] > 0:
        s = np.linspace(0.0, cum[-1], max(int(np.ceil(cum[-1] / _GOAL_STEP)) + 1, 2))
        xy = np.stack([np.interp(s, cum, centre[:, 0]), np.interp(s, cum, centre[:, 1])], axis=-1)
        inside = shapely.contains_xy(region, xy[:, 0], xy[:, 1])
        if inside.any():
            # the longest run of consecutive samples inside the region, and its middle
            edges = np.diff(np.concatenate([[0], inside.astype(np.int8), [0]]))
            starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
            k = int(np.argmax(s[ends] - s[starts]))
            mid = 0.5 * (s[starts[k]] + s[ends[k]])
            point = np.array([np.interp(mid, cum, centre[:, 0]), np.interp(mid, cum, centre[:, 1])])
            if shapely.contains_xy(region, point[0], point[1]):
                return point, True
            return xy[(starts[k] + ends[k]) // 2], True
    both = region.intersection(lanelet.polygon.shapely_object)
    if both.is_empty or both.area <= 0.0:
        return None, False
    p = both.representative_point()
    return np.array([p.x, p.y], dtype=np.float64), False


def _error(message: str, where: str, field: str | None = None, cls: type[DataFormatError] = DataFormatError):
    """A ``DataFormatError`` (or subclass) naming the file, or the in-memory scenario, and the field."""
    if where.startswith("<"):
        return cls(f"{where}: {message}", field=field)
    return cls(message, path=where, field=field)


_MAX_SPEED = 1000.0  # [m/s] a recorded speed beyond this is a file error (it would overflow the fusion)
_MAX_ANGLE = 1.0e6  # [rad] orientations beyond this lose all precision when wrapped


def _number(value, where: str, name: str, limit: float = math.inf) -> float:
    """An exact finite number with ``|value| <= limit``; else a ``DataFormatError`` naming ``name``."""
    if isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and math.isfinite(float(value)):
        if abs(float(value)) <= limit:
            return float(value)
        raise _error(f"{float(value)!r} is beyond the plausible range +-{limit:g}", where, name)
    raise _error(f"must be an exact finite number (intervals and shapes are not supported), got {value!r}",
                 where, name)


# ----------------------------------------------------------------------------- tracks
def _shape_box(shape, where: str, oid: int) -> tuple[float, float, float, float]:
    """(length, width, centre offset x, centre offset y) [m] of an obstacle shape in its own frame.

    The shape is placed at the origin with heading 0 and its occupancy's bounding box read, so
    rectangles (with ``origin_x_shift``), circles, polygons and trucks are handled alike.
    """
    probe = _cr()["state"](position=np.zeros(2), orientation=0.0, time_step=0)
    try:
        minx, miny, maxx, maxy = shape.compute_occupancy_for_state(probe).shapely_object.bounds
    except Exception as exc:  # an unsupported shape class
        raise _error(f"cannot read the obstacle shape {shape!r}: {exc}", where, f"obstacle {oid}/shape")
    length, width = maxx - minx, maxy - miny
    if not (length > 0 and width > 0):
        raise _error(f"the obstacle shape has no extent ({length} x {width} m)", where, f"obstacle {oid}/shape")
    cx, cy = 0.5 * (minx + maxx), 0.5 * (miny + maxy)
    # A centred shape: exactly no offset (the reference point is the box centre).
    return float(length), float(width), cx if abs(cx) > 1e-9 else 0.0, cy if abs(cy) > 1e-9 else 0.0


def _obstacle_states(obstacle, dt: float, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Recorded time steps [n] int64 and reference-point states [n,5] (``AgentState``) of an obstacle.

    Velocity: ``velocity`` along ``orientation`` (kinematic states), or (``velocity``,
    ``velocity_y``) as global components (point-mass states). A state without velocity or
    orientation gets them from the positions (central differences; the heading is held while
    the obstacle stands).
    """
    states = [obstacle.initial_state]
    traj = getattr(getattr(obstacle, "prediction", None), "trajectory", None)
    if traj is not None:
        states += list(traj.state_list)
    oid = obstacle.obstacle_id
    steps, rows, has_heading, has_velocity = [], [], [], []
    for st in states:
        ts = st.time_step
        if isinstance(ts, bool) or not isinstance(ts, (int, np.integer)):
            raise _error(f"time_step must be an exact integer, got {ts!r}", where, f"obstacle {oid}/time")
        fld = f"obstacle {oid}/state[{int(ts)}]"
        pos = getattr(st, "position", None)
        if not isinstance(pos, (np.ndarray, list, tuple)) or len(pos) not in (2, 3):
            raise _error(f"position must be an exact point, got {pos!r}", where, f"{fld}/position")
        x, y = (_number(v, where, f"{fld}/position", MAX_COORDINATE) for v in list(pos)[:2])
        # Only fields the state really has: commonroad-io derives ``velocity_y`` / ``orientation``
        # as properties for some state classes, with other meanings.
        attrs = set(st.attributes)
        h = getattr(st, "orientation", None) if "orientation" in attrs else None
        h = None if h is None else _number(h, where, f"{fld}/orientation", _MAX_ANGLE)
        v = getattr(st, "velocity", None) if "velocity" in attrs else None
        vy = getattr(st, "velocity_y", None) if "velocity_y" in attrs else None
        vel = None
        if v is not None and vy is not None:  # point-mass state: global x / y components
            vel = (_number(v, where, f"{fld}/velocity", _MAX_SPEED), _number(vy, where, f"{fld}/velocity_y", _MAX_SPEED))
            h = math.atan2(vel[1], vel[0]) if h is None else h
        elif v is not None and h is not None:
            speed = _number(v, where, f"{fld}/velocity", _MAX_SPEED)
            vel = (speed * math.cos(h), speed * math.sin(h))
        steps.append(int(ts))
        rows.append([x, y, 0.0 if h is None else h, *(vel or (0.0, 0.0))])
        has_heading.append(h is not None)
        has_velocity.append(vel is not None)
    steps_arr = np.asarray(steps, dtype=np.int64)
    order = np.argsort(steps_arr, kind="stable")
    steps_arr, s = steps_arr[order], np.asarray(rows, dtype=np.float64)[order]
    has_heading, has_velocity = np.asarray(has_heading)[order], np.asarray(has_velocity)[order]
    if np.any(np.diff(steps_arr) == 0):
        raise _error("two states at one time step", where, f"obstacle {oid}/time")
    if not (has_heading.all() and has_velocity.all()):
        if steps_arr.size > 1:
            grad = np.stack([np.gradient(s[:, 0], steps_arr), np.gradient(s[:, 1], steps_arr)], axis=-1) / dt
        else:
            grad = np.zeros((1, 2))
        s[~has_velocity, 3:5] = grad[~has_velocity]
        derived = np.where(np.hypot(grad[:, 0], grad[:, 1]) > 1e-3, np.arctan2(grad[:, 1], grad[:, 0]), np.nan)
        heading = pd.Series(np.where(has_heading, s[:, 2], derived)).ffill().bfill().fillna(0.0).to_numpy()
        s[:, 2] = heading
    s[:, 2] = wrap_exact(s[:, 2])
    return steps_arr, s


def _resample(steps: np.ndarray, states: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States [n,5] at integer ``steps`` [n] -> states [Q,5] and valid [Q] at fractional steps ``query`` [Q].

    A query within ``_ON_GRID`` of a recorded step copies that state exactly; otherwise both
    neighbours must be recorded and the state is interpolated linearly (heading the short way).
    Invalid rows are zero.
    """
    q = np.asarray(query, dtype=np.float64)
    if steps.size == 0:
        return np.zeros((q.size, states.shape[1])), np.zeros(q.size, bool)
    k0 = int(steps[0])
    span = int(steps[-1]) - k0 + 1
    dense = np.zeros((span, states.shape[1]))
    has = np.zeros(span, bool)
    dense[steps - k0] = states
    has[steps - k0] = True
    near = np.rint(q)
    on_grid = np.abs(q - near) <= _ON_GRID
    base = np.where(on_grid, near, np.floor(q))
    frac = np.where(on_grid, 0.0, q - base)
    lo = base.astype(np.int64) - k0
    in0, in1 = (lo >= 0) & (lo < span), (lo + 1 >= 0) & (lo + 1 < span)
    i0, i1 = np.clip(lo, 0, span - 1), np.clip(lo + 1, 0, span - 1)
    valid = np.where(on_grid, in0 & has[i0], in0 & in1 & has[i0] & has[i1])
    a, b = dense[i0], dense[i1]
    interp = a + frac[:, None] * (b - a)
    ha, hb = a[:, AgentState.HEADING], b[:, AgentState.HEADING]
    interp[:, AgentState.HEADING] = wrap_angle(ha + frac * wrap_angle(hb - ha))
    out = np.where(on_grid[:, None], a, interp)
    out[~valid] = 0.0
    return out, valid


@dataclass(frozen=True)
class _RoadUsers:
    """The recorded road users on the raw grid: ids [A] (obstacle ids), types, sub_types [A] int8,
    sizes [A,3] [m], states [A,NF,5] (box centres), present [A,NF]; occluders: [K,2] footprints."""

    ids: np.ndarray
    types: np.ndarray
    sub_types: np.ndarray
    sizes: np.ndarray
    states: np.ndarray
    present: np.ndarray
    occluders: list


def _footprint(occupancy) -> np.ndarray | None:
    geom = getattr(occupancy, "shapely_object", None)
    if geom is None or not hasattr(geom, "exterior"):
        return None
    pts = np.asarray(geom.exterior.coords, dtype=np.float64)[:-1, :2]
    return pts if pts.shape[0] >= 3 else None


def _road_users(scenario, grid_steps: np.ndarray, where: str) -> _RoadUsers:
    """Every dynamic obstacle and static road user of ``scenario`` at the (fractional) scenario steps
    ``grid_steps`` [NF]; buildings and pillars become occluders."""
    ids, types, subs, sizes, states, present, occluders = [], [], [], [], [], [], []
    nf = grid_steps.size
    dt = float(scenario.dt)
    for obstacle in list(scenario.dynamic_obstacles) + list(scenario.static_obstacles):
        kind = obstacle.obstacle_type.value
        static = obstacle.obstacle_role.value == "static"
        if kind in _OCCLUDER_TYPES or (static and kind not in OBSTACLE_TYPES):
            poly = _footprint(obstacle.occupancy_at_time(obstacle.initial_state.time_step))
            if kind in _OCCLUDER_TYPES and poly is not None:
                occluders.append(poly)
            continue  # construction zones, road boundaries, median strips: neither road users nor tall
        agent_type, sub_type, height = OBSTACLE_TYPES.get(kind, OBSTACLE_TYPES["unknown"])
        length, width, cx, cy = _shape_box(obstacle.obstacle_shape, where, obstacle.obstacle_id)
        steps, s = _obstacle_states(obstacle, dt, where)
        if static:  # a parked vehicle stands over the whole grid
            steps = np.arange(int(math.floor(grid_steps.min())) - 1, int(math.ceil(grid_steps.max())) + 2)
            s = np.repeat(s[:1], steps.size, axis=0)
            s[:, AgentState.VX:] = 0.0
        if cx or cy:  # box centre = reference point + the shape's offset, turned with the heading
            c, sn = np.cos(s[:, 2]), np.sin(s[:, 2])
            s[:, 0] += c * cx - sn * cy
            s[:, 1] += sn * cx + c * cy
        st, ok = _resample(steps, s, grid_steps)
        ids.append(str(obstacle.obstacle_id))
        types.append(int(agent_type))
        subs.append(int(sub_type))
        sizes.append([length, width, height])
        states.append(st)
        present.append(ok)
    for env in getattr(scenario, "environment_obstacle", None) or []:
        if env.obstacle_type.value in _OCCLUDER_TYPES:
            poly = _footprint(getattr(env, "occupancy", None))
            if poly is not None:
                occluders.append(poly)
    a = len(ids)
    return _RoadUsers(ids=np.asarray(ids, dtype=str) if a else np.zeros(0, "<U1"),
                      types=np.asarray(types, np.int8), sub_types=np.asarray(subs, np.int8),
                      sizes=np.asarray(sizes, np.float64).reshape(a, 3),
                      states=np.asarray(states, np.float64).reshape(a, nf, 5),
                      present=np.asarray(present, bool).reshape(a, nf), occluders=occluders)


def _ego_states(key_steps: np.ndarray, key_states: np.ndarray, grid_steps: np.ndarray,
                dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Ego states [NF,5] on the grid and the synthetic mask [NF].

    Between the first and last key state: the key states (exact on their steps, linear
    between). Before / after: constant-velocity extrapolation of the first / last key state
    (position moves with (vx, vy), heading and velocity held). Synthetic: every grid step
    that is not a key step.
    """
    out, inside = _resample(key_steps, key_states, grid_steps)
    exact = np.zeros(grid_steps.size, bool)
    near = np.rint(grid_steps)
    exact[(np.abs(grid_steps - near) <= _ON_GRID) & np.isin(near.astype(np.int64), key_steps)] = True
    for mask, k, row in ((grid_steps < key_steps[0], key_steps[0], key_states[0]),
                         (grid_steps > key_steps[-1], key_steps[-1], key_states[-1])):
        tau = (grid_steps[mask] - k) * dt  # [s] from the key state
        out[mask] = row
        out[mask, AgentState.X] = row[AgentState.X] + tau * row[AgentState.VX]
        out[mask, AgentState.Y] = row[AgentState.Y] + tau * row[AgentState.VY]
    gaps = ~inside & (grid_steps >= key_steps[0]) & (grid_steps <= key_steps[-1])
    if gaps.any():
        raise ConfigError("ego_track must have a state at every time step between its first and last one")
    return out, ~exact


# ------------------------------------------------------------------------------- map
def _heading_turn(centre: np.ndarray) -> TurnDirection:
    """Turn direction from the heading change between the first and last centreline segment."""
    d0, d1 = centre[1] - centre[0], centre[-1] - centre[-2]
    change = float(wrap_angle(np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0])))
    if abs(change) >= _UTURN_ANGLE:
        return TurnDirection.UTURN
    if change >= TURN_ANGLE:
        return TurnDirection.LEFT
    if change <= -TURN_ANGLE:
        return TurnDirection.RIGHT
    return TurnDirection.NONE


def _intersection_lanelets(network) -> tuple[dict[int, TurnDirection], list[list[int]]]:
    """Turn direction of every intersection lanelet, and the intersection lanelets of each intersection.

    The intersection lanelets are the successors of the incoming lanelets. A successor named in
    the incoming group's left / right / straight set (2020a files: ``successorsLeft`` ..., which
    commonroad-io reads into ``outgoing_left`` ...), or leading into a lanelet named there (the
    newer meaning: the lanelet after the intersection), turns that way. None or several
    directions: the heading change along the lanelet decides.
    """
    turns: dict[int, TurnDirection] = {}
    groups: list[list[int]] = []
    for inter in network.intersections:
        members: list[int] = []
        for inc in inter.incomings:
            named = {TurnDirection.LEFT: set(inc.outgoing_left or ()), TurnDirection.RIGHT: set(inc.outgoing_right or ()),
                     TurnDirection.NONE: set(inc.outgoing_straight or ())}
            for lid in inc.incoming_lanelets or ():
                lanelet = network.find_lanelet_by_id(lid)
                for sid in (lanelet.successor if lanelet is not None else ()) or ():
                    succ = network.find_lanelet_by_id(sid)
                    if succ is None:
                        continue
                    after = set(succ.successor or ())
                    hits = [d for d, ids in named.items() if sid in ids or after & ids]
                    turn = hits[0] if len(hits) == 1 else _heading_turn(np.asarray(succ.center_vertices)[:, :2])
                    if turn == TurnDirection.LEFT and _heading_turn(np.asarray(succ.center_vertices)[:, :2]) \
                            == TurnDirection.UTURN:
                        turn = TurnDirection.UTURN
                    turns[sid] = turn
                    members.append(sid)
        groups.append(sorted(set(members)))
    return turns, groups


def _lanelet_types(lanelet) -> set[str]:
    return {t.value for t in (lanelet.lanelet_type or ())}


def _scenario_hdmap(scenario, where: str) -> HDMap:
    """The lanelet network as an ``HDMap`` (lanes, stop lines, crosswalks, junctions)."""
    import shapely

    network = scenario.lanelet_network
    turns, groups = _intersection_lanelets(network)
    lit = {l.lanelet_id for l in network.lanelets if l.traffic_lights}
    lanes: dict[str, Lane] = {}
    stop_lines: dict[str, np.ndarray] = {}
    crosswalks: dict[str, np.ndarray] = {}
    for lanelet in network.lanelets:
        lid = lanelet.lanelet_id
        fld = f"lanelet {lid}"
        pts = {}
        for name in ("center_vertices", "left_vertices", "right_vertices"):
            arr = np.asarray(getattr(lanelet, name), dtype=np.float64)
            if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 2:
                raise _error(f"{name} must hold at least 2 points, got shape {arr.shape}", where, f"{fld}/{name}",
                             MapError)
            if not np.isfinite(arr).all():
                raise _error(f"{name} has non-finite coordinates", where, f"{fld}/{name}", MapError)
            if np.abs(arr[:, :2]).max() > MAX_COORDINATE:
                i = int(np.argmax(np.abs(arr[:, :2]).max(axis=1)))
                raise _error(f"{name} point {i} {arr[i, :2].tolist()} is beyond the plausible range "
                             f"+-{MAX_COORDINATE:g} m", where, f"{fld}/{name}[{i}]", MapError)
            pts[name] = arr[:, :2]
        kinds = _lanelet_types(lanelet)
        if "crosswalk" in kinds:
            crosswalks[f"crosswalk_{lid}"] = np.concatenate([pts["left_vertices"], pts["right_vertices"][::-1]])
            continue
        if "sidewalk" in kinds:
            continue  # not a lane for road vehicles
        same = lambda ref, flag: None if ref is None or not flag else str(ref)  # noqa: E731
        controlled = bool(lanelet.traffic_lights) or lanelet.stop_line is not None or \
            any(p in lit for p in (lanelet.predecessor or ()))
        lanes[str(lid)] = Lane(
            id=str(lid), has_traffic_control=controlled,
            lane_type=LaneType.BIKING if "bicycleLane" in kinds else LaneType.CITY_DRIVING,
            turn_direction=turns.get(lid, TurnDirection.NONE),
            is_intersection=lid in turns or "intersection" in kinds,
            l_neighbor_id=same(lanelet.adj_left, lanelet.adj_left_same_direction),
            r_neighbor_id=same(lanelet.adj_right, lanelet.adj_right_same_direction),
            predecessors=tuple(str(p) for p in lanelet.predecessor or ()),
            successors=tuple(str(s) for s in lanelet.successor or ()),
            centerline=pts["center_vertices"], left_boundary=pts["left_vertices"],
            right_boundary=pts["right_vertices"])
        sl = lanelet.stop_line
        if sl is not None:
            start = pts["left_vertices"][-1] if sl.start is None else np.asarray(sl.start, dtype=np.float64)[:2]
            end = pts["right_vertices"][-1] if sl.end is None else np.asarray(sl.end, dtype=np.float64)[:2]
            line = np.stack([start, end])
            if not (np.isfinite(line).all() and np.abs(line).max() <= MAX_COORDINATE):
                raise _error(f"stop line points {line.tolist()} must be finite and within +-{MAX_COORDINATE:g} m",
                             where, f"{fld}/stopLine", MapError)
            stop_lines[f"stop_{lid}"] = line
    for inter in network.intersections:
        for lid in getattr(inter, "crossings", None) or ():
            lanelet = network.find_lanelet_by_id(lid)
            if lanelet is not None and f"crosswalk_{lid}" not in crosswalks:
                crosswalks[f"crosswalk_{lid}"] = np.concatenate([np.asarray(lanelet.left_vertices)[:, :2],
                                                                 np.asarray(lanelet.right_vertices)[::-1, :2]])
    junctions: dict[str, np.ndarray] = {}
    for inter, members in zip(network.intersections, groups):
        polys = [network.find_lanelet_by_id(i).polygon.shapely_object for i in members]
        if polys:
            # The convex hull: a 21-point outline cannot keep concave detail anyway.
            hull = shapely.unary_union(polys).convex_hull
            if hasattr(hull, "exterior"):
                junctions[f"junction_{inter.intersection_id}"] = np.asarray(hull.exterior.coords)[:-1, :2]
    return HDMap(lanes=lanes, stop_lines=stop_lines, crosswalks=crosswalks, junctions=junctions,
                 source=None if where.startswith("<") else Path(where))


def scenario_map(source, config: MapConfig = MapConfig()) -> MapData:
    """The whole lanelet network of a scenario as ``MapData`` (21-point segments, ``segment_map``).

    ``source``: a file path, a ``Scenario`` or a (Scenario, PlanningProblemSet) pair.
    Raises ``MapError`` on lanelets with fewer than 2 points or non-finite vertices.
    """
    scenario, _, where = _source(source)
    return segment_map(_scenario_hdmap(scenario, where), config)


# ----------------------------------------------------------------------- traffic lights
def _light_cycle(light, steps: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``LightColor`` [NF] int8 and remaining time [NF] [s] of one CommonRoad light at (fractional) steps.

    The cycle rule is commonroad-io's ``TrafficLightCycle.get_state_at_time_step``: the cycle
    starts at ``time_offset`` and repeats; before the offset the periodic extension applies.
    """
    n = steps.size
    if not getattr(light, "active", True):
        return np.full(n, LightColor.UNKNOWN, np.int8), np.full(n, np.nan)
    cycle = getattr(light, "traffic_light_cycle", None)
    if cycle is None or not cycle.cycle_elements:
        state = light.get_state_at_time_step(0)
        return np.full(n, _LIGHT_COLORS.get(state.value, LightColor.UNKNOWN), np.int8), np.full(n, np.nan)
    if not getattr(cycle, "active", True):
        return np.full(n, LightColor.UNKNOWN, np.int8), np.full(n, np.nan)
    offset = float(cycle.time_offset or 0)
    starts = offset + np.concatenate([[0.0], np.cumsum([float(e.duration) for e in cycle.cycle_elements])])
    period = starts[-1] - offset
    pos = np.mod(steps - offset, period) + offset  # [NF] position in the cycle [time steps]
    element = np.clip(np.searchsorted(starts, pos, side="right") - 1, 0, len(cycle.cycle_elements) - 1)
    codes = np.array([_LIGHT_COLORS.get(e.state.value, LightColor.UNKNOWN) for e in cycle.cycle_elements], np.int8)
    color = codes[element]
    return color, np.where(color == LightColor.UNKNOWN, np.nan, (starts[element + 1] - pos) * dt)


def _light_rows(scenario, hdmap: HDMap) -> list[tuple[str, Any, np.ndarray]]:
    """(lane id, CommonRoad light, position [2]) of every signal row (see the module docstring)."""
    network = scenario.lanelet_network
    rows = []
    seen = set()
    for lanelet in network.lanelets:
        ids = sorted(set(lanelet.traffic_lights or ()) | set(
            (lanelet.stop_line.traffic_light_ref or ()) if lanelet.stop_line is not None else ()))
        lights = [network.find_traffic_light_by_id(i) for i in ids]
        lights = [tl for tl in lights if tl is not None]
        if not lights:
            continue
        end = np.asarray(lanelet.center_vertices, dtype=np.float64)[-1, :2]
        successors = [str(s) for s in lanelet.successor or () if str(s) in hdmap.lanes]
        targets = successors or ([str(lanelet.lanelet_id)] if str(lanelet.lanelet_id) in hdmap.lanes else [])
        for lane_id in targets:
            turn = hdmap.lanes[lane_id].turn_direction
            match = [tl for tl in lights if tl.direction.value in _COVERS[TurnDirection(turn)]] or lights[:1]
            for tl in match:
                key = (lane_id, tl.traffic_light_id)
                if key in seen:
                    continue
                seen.add(key)
                pos = getattr(tl, "position", None)
                xy = end if pos is None else np.asarray(pos, dtype=np.float64)[:2]
                rows.append((lane_id, tl, xy))
    return rows


# --------------------------------------------------------------------------- recording
@dataclass(frozen=True, eq=False)
class RecordedScenario:
    """One CommonRoad scenario on the raw grid: the recorded road users and the ego, the map, the signals.

    Raw frames ``f = 0 .. NF-1`` are ``TimeConfig.raw_dt`` apart; frame ``pad`` is scenario time 0.

    Fields:
        scenario, planning_problem  the commonroad-io objects (planning_problem None when the
                                    ego came from ``ego_track`` alone)
        planning_problem_id         int, or None
        source                      the file path, or ``<scenario ID>`` for an in-memory scenario
        config                      SampleConfig (its ``time`` spans the whole grid)
        pad                         raw frames before scenario time 0
        frame_steps                 [NF] float64 scenario time step of each raw frame
        timestamps                  [NF] float64 [s] scenario time of each raw frame
        truth                       AgentTracks [A+1] over the raw grid: the recorded road users (tag
                                    OTHERS, ids the obstacle ids) plus the ego (last, id ``EGO_ID``, tag AV)
        occluders                   list of [K,2] footprints [m] of buildings and pillars
        ego_synthetic               [NF] bool, the ego state was extrapolated (not given) at that frame
        map                         MapData of the whole lanelet network (crop per scene)
        light_lane_ids [S] str, light_positions [S,2], light_colors [S,NF] int8, light_remaining [S,NF] [s]
        ego_length, ego_width, ego_wheelbase  [m]
    """

    scenario: Any
    planning_problem: Any
    planning_problem_id: int | None
    source: str
    config: SampleConfig
    pad: int
    frame_steps: np.ndarray
    timestamps: np.ndarray
    truth: AgentTracks
    occluders: list
    ego_synthetic: np.ndarray
    map: MapData
    light_lane_ids: np.ndarray
    light_positions: np.ndarray
    light_colors: np.ndarray
    light_remaining: np.ndarray
    ego_length: float
    ego_width: float
    ego_wheelbase: float

    # ------------------------------------------------------------------ time
    @property
    def num_frames(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def scenario_id(self) -> str:
        return str(self.scenario.scenario_id)

    @property
    def city(self) -> str:
        """``<country>_<map name>`` of the scenario id (``"commonroad"`` when both are empty)."""
        sid = self.scenario.scenario_id
        name = f"{getattr(sid, 'country_id', '')}_{getattr(sid, 'map_name', '')}".strip("_")
        return name or "commonroad"

    @property
    def initial_time_step(self) -> int:
        """The planning problem's initial time step (the first ``ego_track`` step without one)."""
        if self.planning_problem is not None:
            return int(self.planning_problem.initial_state.time_step)
        return int(round(float(self.frame_steps[np.flatnonzero(~self.ego_synthetic)[0]])))

    @property
    def last_time_step(self) -> int:
        """Last scenario time step of the grid."""
        return int(math.floor(float(self.frame_steps[-1]) + _ON_GRID))

    def frame_of(self, time_step: int) -> int:
        """Raw frame of a scenario time step; ConfigError when it is off the grid or outside it."""
        f = self.pad + float(time_step) * float(self.scenario.dt) / self.config.time.raw_dt
        fi = int(round(f))
        if abs(f - fi) > 1e-6:
            raise ConfigError(f"{self.source}: time step {time_step} (t = {time_step * self.scenario.dt:g} s) is not "
                              f"on the {self.config.time.raw_dt:g} s grid")
        if not self.pad <= fi < self.num_frames:
            raise ConfigError(f"{self.source}: time step {time_step} is outside the recording (time steps 0 .. "
                              f"{self.last_time_step})")
        return fi

    def history_frames(self, time_step: int) -> np.ndarray:
        """[T] raw frames of the 5 Hz history grid of a scene at ``time_step`` (the last is the current)."""
        tc = self.config.time
        return self.frame_of(time_step) + tc.stride * np.arange(-(tc.history_steps - 1), 1)

    def future_frames(self, time_step: int, steps: int | None = None) -> np.ndarray:
        """[F] raw frames of the 5 Hz future after ``time_step`` (may run past the grid's end)."""
        tc = self.config.time
        f = tc.future_steps if steps is None else int(steps)
        return self.frame_of(time_step) + tc.stride * np.arange(1, f + 1)

    def ego_synthetic_history(self, time_step: int | None = None) -> np.ndarray:
        """[T] bool on the history grid of the scene at ``time_step``: the ego's row was extrapolated."""
        step = self.initial_time_step if time_step is None else time_step
        return self.ego_synthetic[self.history_frames(step)].copy()

    def time_steps(self, every: int | None = None, start: int | None = None) -> list[int]:
        """Scenario time steps on the 5 Hz grid from ``start`` (default: time step 0) to the last
        one, ``every`` steps apart (default: one model step, ``TimeConfig.dt``)."""
        stride = every or max(1, int(round(self.config.time.dt / float(self.scenario.dt))))
        first = 0 if start is None else int(start)
        return [k for k in range(first, self.last_time_step + 1, stride) if self._on_grid(k)]

    def _on_grid(self, k: int) -> bool:
        f = self.pad + k * float(self.scenario.dt) / self.config.time.raw_dt
        return abs(f - round(f)) <= 1e-6 and self.pad <= round(f) < self.num_frames

    # ------------------------------------------------------------ road users
    def infrastructure_table(self) -> pd.DataFrame:
        """Trajectory table of the recorded road users (everyone but the ego), exact, tag OTHERS: the
        infrastructure view (module docstring); ``intersect_id`` is the scenario id."""
        truth = self.truth
        users = np.flatnonzero(truth.ids != EGO_ID)
        ai, fi = np.nonzero(truth.valid[users])
        ai = users[ai]
        st = truth.states[ai, fi]
        n = ai.size
        frame = pd.DataFrame({
            "city": np.full(n, self.city, dtype=object), "timestamp": truth.timestamps[fi],
            "id": truth.ids[ai].astype(object), "type": truth.types[ai], "sub_type": truth.sub_types[ai],
            "tag": np.full(n, int(Tag.OTHERS), np.int8), "x": st[:, 0], "y": st[:, 1], "z": truth.z[ai, fi],
            "length": truth.sizes[ai, 0], "width": truth.sizes[ai, 1], "height": truth.sizes[ai, 2],
            "theta": st[:, 2], "v_x": st[:, 3], "v_y": st[:, 4],
            "intersect_id": np.full(n, self.scenario_id, dtype=object)})
        return as_trajectory_table(frame, cooperative=False)

    def recorded_traffic(self, time_step: int | None = None, steps: int | None = None,
                         dt: float | None = None) -> dict[str, np.ndarray]:
        """The recorded road users after ``time_step`` for log replay (open-loop checks of a plan).

        Samples ``t0 + (i+1)*dt`` for i < ``steps`` (default the model's ``dt`` and ``future_steps``),
        t0 the scenario time of ``time_step``. Returns ids [A] str (obstacle ids), types [A],
        sizes [A,2] (length, width [m]), xy [A,F,2] [m], heading [A,F] [rad], velocity [A,F,2]
        [m/s], valid [A,F] bool, and now_xy [A,2], now_heading [A], now_valid [A] at t0.
        """
        step = self.initial_time_step if time_step is None else int(time_step)
        f0 = self.frame_of(step)
        dt = self.config.time.dt if dt is None else float(dt)
        ratio = dt / self.config.time.raw_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(f"dt={dt} must be a whole multiple of raw_dt={self.config.time.raw_dt}")
        n = self.config.time.future_steps if steps is None else int(steps)
        frames = f0 + int(round(ratio)) * np.arange(1, n + 1)
        inside = frames < self.num_frames
        fc = np.minimum(frames, self.num_frames - 1)
        users = np.flatnonzero(self.truth.ids != EGO_ID)
        st = self.truth.states[np.ix_(users, fc)]
        valid = self.truth.valid[np.ix_(users, fc)] & inside[None, :]
        return dict(ids=self.truth.ids[users], types=self.truth.types[users], sizes=self.truth.sizes[users, :2],
                    xy=st[..., :2], heading=st[..., AgentState.HEADING], velocity=st[..., AgentState.VX:],
                    valid=valid, now_xy=self.truth.states[users, f0, :2],
                    now_heading=self.truth.states[users, f0, AgentState.HEADING],
                    now_valid=self.truth.valid[users, f0])

    def ego_plan_state(self, time_step: int | None = None) -> np.ndarray:
        """[6] the ego's state at ``time_step`` in ``PlanState`` columns (acceleration from the
        planning problem's initial state when it is that step, else 0; curvature 0)."""
        step = self.initial_time_step if time_step is None else int(time_step)
        s = self.truth.states[-1, self.frame_of(step)]
        out = np.zeros(len(PlanState))
        out[PlanState.X], out[PlanState.Y], out[PlanState.HEADING] = s[0], s[1], s[2]
        out[PlanState.SPEED] = math.hypot(s[3], s[4])
        if self.planning_problem is not None and step == self.initial_time_step:
            acc = getattr(self.planning_problem.initial_state, "acceleration", None)
            out[PlanState.ACCEL] = float(acc) if isinstance(acc, (int, float)) else 0.0
        return out

    def goal_xy(self) -> np.ndarray | None:
        """[G,2] the planning problem's goal points [m] (``goal_position``: inside the goal region, one
        per goal lanelet), or None; pass them all as ``goal_xy`` to ``coplan.plan``."""
        if self.planning_problem is None:
            return None
        return goal_position(self.planning_problem, self.scenario.lanelet_network)


def recorded_scenario(source, planning_problem_id: int | None = None, *, config: SampleConfig = SampleConfig(),
                      ego_track: np.ndarray | None = None, vehicle_type: str = EGO_VEHICLE) -> RecordedScenario:
    """Read a CommonRoad scenario onto the raw grid: ``RecordedScenario`` (module docstring).

    Args:
        source: a CommonRoad file path, a ``Scenario``, or a (Scenario, PlanningProblemSet) pair.
        planning_problem_id: the ego's planning problem (default: the lowest id).
        config: time base (the raw grid step and the 5 Hz history/future) and map crop; its
            ``time`` is replaced by one spanning the whole grid.
        ego_track: optional [N,6] rows (time_step, x, y, heading [rad], vx, vy [m/s]) of the ego
            at consecutive integer scenario time steps, e.g. a driven plan; it replaces the
            constant-velocity track where it has rows (constant velocity continues it before
            and after). Without a planning problem the ego comes from it alone.
        vehicle_type: CommonRoad vehicle type of the ego's box (``EGO_VEHICLE``).
    Raises:
        DataFormatError: missing/unreadable file, no planning problem (and no ``ego_track``), an
            unknown ``planning_problem_id``, malformed obstacle states.
        MapError: malformed lanelets.
        RouteError: the ego's initial position is off every lanelet.
    """
    scenario, problems, where = _source(source)
    tc = config.time
    dt_cr = float(scenario.dt)
    problem = None
    if ego_track is None or (problems is not None and problems.planning_problem_dict):
        problem = _planning_problem(problems, planning_problem_id, where)
        planning_problem_id = problem.planning_problem_id
    else:
        planning_problem_id = None

    # Ego key states: the planning problem's initial state, then the given track.
    keys: dict[int, np.ndarray] = {}
    if problem is not None:
        init = problem.initial_state
        fld = f"planningProblem {planning_problem_id}/initialState"
        pos = getattr(init, "position", None)
        if not isinstance(pos, (np.ndarray, list, tuple)) or len(pos) < 2:
            raise _error(f"position must be an exact point, got {pos!r}", where, f"{fld}/position")
        x, y = (_number(v, where, f"{fld}/position", MAX_COORDINATE) for v in list(pos)[:2])
        h = _number(getattr(init, "orientation", None), where, f"{fld}/orientation", _MAX_ANGLE)
        v = _number(getattr(init, "velocity", None), where, f"{fld}/velocity", _MAX_SPEED)
        ts = init.time_step
        if isinstance(ts, bool) or not isinstance(ts, (int, np.integer)):
            raise _error(f"time_step must be an exact integer, got {ts!r}", where, f"{fld}/time")
        keys[int(ts)] = np.array([x, y, float(wrap_exact(h)), v * math.cos(h), v * math.sin(h)])
    if ego_track is not None:
        track = np.asarray(ego_track, dtype=np.float64)
        if track.ndim != 2 or track.shape[1] != 6 or track.shape[0] < 1 or not np.isfinite(track).all():
            raise ShapeError(f"ego_track must be finite [N,6] (time_step, x, y, heading, vx, vy), got {track.shape}")
        ks = track[:, 0]
        if np.any(np.abs(ks - np.rint(ks)) > 1e-9) or np.any(np.diff(ks) != 1):
            raise ShapeError("ego_track time steps must be consecutive integers")
        for row in track:
            keys[int(round(row[0]))] = np.array([row[1], row[2], float(wrap_exact(row[3])), row[4], row[5]])
    key_steps = np.array(sorted(keys), dtype=np.int64)
    key_states = np.stack([keys[k] for k in key_steps])

    # The raw grid: 3 s before time step 0 to the last recorded step (or the ego's last key step).
    pad = tc.stride * (tc.history_steps - 1)
    last_step = max([int(key_steps[-1])] + [int(o.prediction.trajectory.final_state.time_step)
                                            for o in scenario.dynamic_obstacles
                                            if getattr(getattr(o, "prediction", None), "trajectory", None)]
                    + [int(o.initial_state.time_step) for o in scenario.dynamic_obstacles])
    nf = pad + int(math.floor(last_step * dt_cr / tc.raw_dt + 1e-6)) + 1
    frames = np.arange(nf)
    timestamps = (frames - pad) * tc.raw_dt
    grid_steps = (frames - pad) * (tc.raw_dt / dt_cr)
    if key_steps[0] * dt_cr < -pad * tc.raw_dt - 1e-9:
        raise ConfigError(f"{where}: the ego's first state (time step {key_steps[0]}) is before the grid")

    users = _road_users(scenario, grid_steps, where)
    ego_states, ego_synthetic = _ego_states(key_steps, key_states, grid_steps, dt_cr)
    length, width, wheelbase = ego_size(vehicle_type)
    sizes = np.concatenate([users.sizes, [[length, width, EGO_HEIGHT]]])
    present = np.concatenate([users.present, np.ones((1, nf), bool)])
    tags = np.append(np.full(users.ids.size, int(Tag.OTHERS)), int(Tag.AV)).astype(np.int8)
    truth = AgentTracks(
        ids=np.append(users.ids, EGO_ID).astype(str), types=np.append(users.types, AgentType.VEHICLE).astype(np.int8),
        sub_types=np.append(users.sub_types, SubType.CAR).astype(np.int8), tags=tags, sizes=sizes,
        states=np.concatenate([users.states, ego_states[None]]), z=np.where(present, 0.5 * sizes[:, 2:3], 0.0),
        valid=present, timestamps=timestamps).validate(f"{where}: recorded tracks")

    # The map, and the ego on it.
    hdmap = _scenario_hdmap(scenario, where)
    map_data = segment_map(hdmap, config.map)
    if problem is not None:
        _check_on_map(scenario, map_data, key_states[key_steps == int(problem.initial_state.time_step)][0, :2],
                      where, planning_problem_id)

    full_tc = dataclasses.replace(tc, first_current_frame=pad, last_current_frame=max(pad, nf - 1),
                                  observed_frames=nf)
    lights = _light_rows(scenario, hdmap)
    s = len(lights)
    colors = np.zeros((s, nf), np.int8)
    remaining = np.full((s, nf), np.nan)
    for i, (_, tl, _) in enumerate(lights):
        colors[i], remaining[i] = _light_cycle(tl, grid_steps, dt_cr)
    return RecordedScenario(
        scenario=scenario, planning_problem=problem, planning_problem_id=planning_problem_id, source=where,
        config=dataclasses.replace(config, time=full_tc), pad=pad, frame_steps=grid_steps, timestamps=timestamps,
        truth=truth, occluders=users.occluders, ego_synthetic=ego_synthetic, map=map_data,
        light_lane_ids=np.asarray([r[0] for r in lights], dtype=str) if s else np.zeros(0, "<U1"),
        light_positions=np.asarray([r[2] for r in lights], dtype=np.float64).reshape(s, 2), light_colors=colors,
        light_remaining=remaining, ego_length=length, ego_width=width, ego_wheelbase=wheelbase)


def _check_on_map(scenario, map_data: MapData, xy: np.ndarray, where: str, pp_id: int) -> None:
    """RouteError when the ego's initial position lies on no lanelet and is far from every centreline."""
    from coplan.route import RouteConfig

    network = scenario.lanelet_network
    inside = network.find_lanelet_by_position([np.asarray(xy, dtype=np.float64)])
    if inside and inside[0]:
        return
    limit = RouteConfig().max_lane_distance
    lanes, _ = element_distances(map_data, xy[None])
    nearest = float(lanes.min()) if lanes.size else math.inf
    if nearest > limit:
        raise RouteError(f"{where}: field planningProblem {pp_id}/initialState/position ({xy[0]:.2f}, {xy[1]:.2f}) "
                         f"is off every lanelet: {nearest:.1f} m from the nearest lane centreline "
                         f"(more than {limit:g} m)")


# ------------------------------------------------------------------------ plans -> CommonRoad
def _plan_of(result) -> Trajectory:
    traj = result.trajectory if isinstance(result, PlanResult) else result
    if not isinstance(traj, Trajectory):
        raise ShapeError(f"expected a PlanResult or a Trajectory, got {type(result).__name__}")
    if traj.columns is not PlanState or traj.states.ndim != 2:
        raise ShapeError(f"expected one plan [F,{len(PlanState)}] with PlanState columns, got "
                         f"{traj.columns.__name__} {traj.states.shape}")
    traj.validate("plan")
    return traj


def plan_result_to_commonroad(result, *, dt: float = 0.1, initial_state: np.ndarray | None = None,
                              time_step: int | None = None, wheelbase: float | None = None,
                              vehicle_type: str = EGO_VEHICLE):
    """A coplan plan as a CommonRoad ``Trajectory`` of kinematic single-track (KS) states.

    Args:
        result: ``PlanResult`` (its ``trajectory``) or a ``Trajectory`` [F,6] (``PlanState``),
            step i at ``t0 + (i+1)*plan.dt``.
        dt: [s] the scenario's time step (``scenario.dt``); the plan is resampled onto it.
        initial_state: [6] ``PlanState`` row at ``t0`` (``RecordedScenario.ego_plan_state()``).
            Given, the trajectory starts with it at ``time_step`` (a CommonRoad solution starts
            with the planning problem's initial state); otherwise at the first plan step.
        time_step: CommonRoad time step of ``t0``; default ``round(t0 / dt)`` (scenes of this
            adapter use scenario time).
        wheelbase: [m] for the steering angle ``atan(wheelbase * curvature)``; default the
            ``vehicle_type``'s.
    Returns:
        ``commonroad.scenario.trajectory.Trajectory``; its states carry ``position`` [m],
        ``orientation`` [rad], ``velocity`` [m/s], ``steering_angle`` [rad], ``acceleration``
        [m/s^2] and ``time_step``. Where a CommonRoad step coincides with a plan step the
        state is that plan step exactly; between them positions are cubic Hermite (matching
        the velocity vectors), the other fields linear (heading the short way).
    """
    cr = _cr()
    plan = _plan_of(result)
    if not dt > 0:
        raise ConfigError(f"dt must be > 0 s, got {dt!r}")
    wheelbase = ego_size(vehicle_type)[2] if wheelbase is None else float(wheelbase)
    k0 = int(round(plan.t0 / dt)) if time_step is None else int(time_step)
    nodes = plan.states
    t_nodes = plan.dt * np.arange(1, nodes.shape[0] + 1)
    if initial_state is not None:
        s0 = np.asarray(initial_state, dtype=np.float64)
        if s0.shape != (len(PlanState),) or not np.isfinite(s0).all():
            raise ShapeError(f"initial_state must be a finite [{len(PlanState)}] PlanState row, got {s0.shape}")
        nodes = np.concatenate([s0[None], nodes])
        t_nodes = np.concatenate([[0.0], t_nodes])
    j0 = int(math.ceil(t_nodes[0] / dt - 1e-9))
    j1 = int(math.floor(t_nodes[-1] / dt + 1e-9))
    t = dt * np.arange(j0, j1 + 1)
    out = _interpolate_plan(nodes, t_nodes, t)
    states = [cr["state"](position=out[i, :2].copy(), orientation=float(out[i, PlanState.HEADING]),
                          velocity=float(out[i, PlanState.SPEED]),
                          steering_angle=float(np.arctan(wheelbase * out[i, PlanState.CURVATURE])),
                          acceleration=float(out[i, PlanState.ACCEL]), time_step=k0 + j0 + i)
              for i in range(t.size)]
    return cr["trajectory"](initial_time_step=k0 + j0, state_list=states)


def _interpolate_plan(nodes: np.ndarray, t_nodes: np.ndarray, t: np.ndarray) -> np.ndarray:
    """PlanState rows at times ``t`` [M] from rows ``nodes`` [N,6] at ``t_nodes`` [N] (see the caller)."""
    idx = np.clip(np.searchsorted(t_nodes, t, side="right") - 1, 0, len(t_nodes) - 2) if len(t_nodes) > 1 \
        else np.zeros(t.size, np.int64)
    out = np.empty((t.size, nodes.shape[1]))
    if len(t_nodes) == 1:
        out[:] = nodes[0]
        return out
    h = t_nodes[idx + 1] - t_nodes[idx]
    s = (t - t_nodes[idx]) / h
    a, b = nodes[idx], nodes[idx + 1]
    va = a[:, PlanState.SPEED, None] * np.stack([np.cos(a[:, PlanState.HEADING]), np.sin(a[:, PlanState.HEADING])], -1)
    vb = b[:, PlanState.SPEED, None] * np.stack([np.cos(b[:, PlanState.HEADING]), np.sin(b[:, PlanState.HEADING])], -1)
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
    out[:, :2] = (h00[:, None] * a[:, :2] + (h10 * h)[:, None] * va + h01[:, None] * b[:, :2]
                  + (h11 * h)[:, None] * vb)
    out[:, 2:] = a[:, 2:] + s[:, None] * (b[:, 2:] - a[:, 2:])
    ha, hb = a[:, PlanState.HEADING], b[:, PlanState.HEADING]
    out[:, PlanState.HEADING] = wrap_angle(ha + s * wrap_angle(hb - ha))
    # On a node: that node exactly (no round-off from the blend).
    at_a, at_b = np.abs(s) <= 1e-9, np.abs(s - 1.0) <= 1e-9
    out[at_a] = a[at_a]
    out[at_b] = b[at_b]
    out[:, PlanState.HEADING] = wrap_angle(out[:, PlanState.HEADING])
    return out


def plan_result_to_prediction(result, *, dt: float = 0.1, initial_state: np.ndarray | None = None,
                              time_step: int | None = None, vehicle_type: str = EGO_VEHICLE):
    """The plan as a CommonRoad ``TrajectoryPrediction`` with the ego's box (to add the ego to a
    scenario as a ``DynamicObstacle`` for drawing or collision checks). Arguments as
    ``plan_result_to_commonroad``."""
    cr = _cr()
    length, width, wheelbase = ego_size(vehicle_type)
    traj = plan_result_to_commonroad(result, dt=dt, initial_state=initial_state, time_step=time_step,
                                     wheelbase=wheelbase, vehicle_type=vehicle_type)
    return cr["prediction"](traj, cr["rect"](width=width, length=length))


def commonroad_to_plan(trajectory, *, dt: float = 0.1, plan_dt: float = TimeConfig.dt, t0: float | None = None,
                       wheelbase: float | None = None, vehicle_type: str = EGO_VEHICLE) -> Trajectory:
    """A CommonRoad trajectory back to a coplan ``Trajectory`` [F,6] (``PlanState``) at ``plan_dt``.

    The states at ``t0 + (i+1)*plan_dt`` (t0 default: the first state's time,
    ``initial_time_step * dt``) are taken as they are (those times must be CommonRoad steps);
    acceleration from ``acceleration`` when the states carry it (else differences of the
    velocity), curvature ``tan(steering_angle) / wheelbase`` (else heading change / distance).
    """
    wheelbase = ego_size(vehicle_type)[2] if wheelbase is None else float(wheelbase)
    states = list(trajectory.state_list)
    steps = np.array([int(s.time_step) for s in states])
    t0 = steps[0] * dt if t0 is None else float(t0)
    ratio = plan_dt / dt
    if abs(ratio - round(ratio)) > 1e-6:
        raise ConfigError(f"plan_dt={plan_dt} must be a whole multiple of dt={dt}")
    k0 = t0 / dt
    if abs(k0 - round(k0)) > 1e-6:
        raise ConfigError(f"t0={t0} is not on the trajectory's {dt} s grid")
    wanted = int(round(k0)) + int(round(ratio)) * np.arange(1, (steps[-1] - int(round(k0))) // int(round(ratio)) + 1)
    pos = index_in(steps, wanted)
    if wanted.size == 0 or np.any(pos < 0):
        raise ShapeError(f"the trajectory has no state at time steps {wanted[pos < 0].tolist()}")
    rows = []
    for p in pos:
        s = states[p]
        acc = getattr(s, "acceleration", None)
        steer = getattr(s, "steering_angle", None)
        rows.append([float(s.position[0]), float(s.position[1]), float(s.orientation), float(s.velocity),
                     np.nan if acc is None else float(acc),
                     np.nan if steer is None else math.tan(float(steer)) / wheelbase])
    out = np.asarray(rows)
    if np.isnan(out[:, PlanState.ACCEL]).any():
        out[:, PlanState.ACCEL] = np.gradient(out[:, PlanState.SPEED], plan_dt) if len(out) > 1 else 0.0
    if np.isnan(out[:, PlanState.CURVATURE]).any():
        step = np.hypot(*np.gradient(out[:, :2], axis=0).T) if len(out) > 1 else np.ones(1)
        turn = np.gradient(np.unwrap(out[:, PlanState.HEADING])) if len(out) > 1 else np.zeros(1)
        out[:, PlanState.CURVATURE] = np.where(step > 1e-6, turn / np.maximum(step, 1e-6), 0.0)
    out[:, PlanState.HEADING] = wrap_angle(out[:, PlanState.HEADING])
    return Trajectory(states=out, dt=float(plan_dt), t0=float(t0)).validate("commonroad_to_plan")


def write_solution(out_dir: str | Path, scenario, planning_problem_id: int, trajectory, *,
                   vehicle_type: str = EGO_VEHICLE, vehicle_model: str = "KS", cost_function: str = "SM1",
                   computation_time: float | None = None, filename: str | None = None) -> Path:
    """Write a CommonRoad solution file with commonroad-io's ``CommonRoadSolutionWriter``.

    Args:
        out_dir: folder (created when missing).
        scenario: the ``Scenario`` (its id names the benchmark) or its ``ScenarioID``.
        planning_problem_id: the planning problem the trajectory solves.
        trajectory: a CommonRoad ``Trajectory`` (``plan_result_to_commonroad``), starting at the
            planning problem's initial time step.
        vehicle_type, vehicle_model, cost_function: CommonRoad enum names (``BMW_320i``, ``KS``, ``SM1``).
        computation_time: [s] written into the file when given.
        filename: default ``solution_<benchmark id>.xml``.
    Returns:
        the path written (overwritten when it exists).
    """
    sol = _cr()["solution"]
    try:
        vt, vm, cf = sol.VehicleType[vehicle_type], sol.VehicleModel[vehicle_model], sol.CostFunction[cost_function]
    except KeyError as exc:
        raise ConfigError(f"unknown CommonRoad vehicle type / model / cost function name: {exc}") from exc
    scenario_id = getattr(scenario, "scenario_id", scenario)
    pps = sol.PlanningProblemSolution(planning_problem_id=int(planning_problem_id), vehicle_model=vm,
                                      vehicle_type=vt, cost_function=cf, trajectory=trajectory)
    solution = sol.Solution(scenario_id, [pps], computation_time=computation_time)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    writer = sol.CommonRoadSolutionWriter(solution)
    name = filename or f"solution_{solution.benchmark_id}.xml"
    writer.write_to_file(output_path=str(out), filename=name, overwrite=True)
    return out / name
