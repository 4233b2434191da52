"""CommonRoad goals: points inside the goal region and on a goal lanelet, and routes that reach them.

Constructed goal regions whose centroid lies off every goal lanelet (an L-shaped pair, two lanelets
apart), the trimmed fixture, and the recorded scenarios of ``shared/data/commonroad`` (NGSIM, see
its NOTICE.md; found beside the repository, or at ``$COPLAN_COMMONROAD_DIR``; skipped when absent).
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("commonroad")

import shapely  # noqa: E402
from commonroad.common.util import Interval  # noqa: E402
from commonroad.geometry.occupancy.occupancy_group import OccupancyGroup  # noqa: E402
from commonroad.geometry.occupancy.rect_occupancy import RectOccupancy  # noqa: E402
from commonroad.planning.goal import GoalRegion  # noqa: E402
from commonroad.planning.planning_problem import PlanningProblem  # noqa: E402
from commonroad.scenario.lanelet import Lanelet, LaneletNetwork  # noqa: E402
from commonroad.scenario.state import CustomState, InitialState  # noqa: E402

from coplan.data.commonroad import goal_position, read_scenario  # noqa: E402
from coplan.errors import RouteWarning  # noqa: E402
from coplan.route import ego_route  # noqa: E402
from coplan.sim.commonroad import load_recording  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
FIXTURE = REPO / "tests" / "fixtures" / "commonroad" / "USA_Peach-4_1_T-1_trimmed.xml"
SHARED = Path(os.environ.get("COPLAN_COMMONROAD_DIR", REPO.parent / "shared" / "data" / "commonroad"))
RECORDED = sorted(SHARED.glob("*.xml")) if SHARED.is_dir() else []


def straight_lanelet(lanelet_id: int, start, end, half: float = 1.75) -> Lanelet:
    start, end = np.asarray(start, float), np.asarray(end, float)
    t = np.linspace(0.0, 1.0, 11)[:, None]
    centre = start + t * (end - start)
    d = (end - start) / np.linalg.norm(end - start)
    n = np.array([-d[1], d[0]])
    return Lanelet(centre + half * n, centre, centre - half * n, lanelet_id)


def problem_with_goal_lanelets(network: LaneletNetwork, ids: list[int]) -> PlanningProblem:
    """A planning problem whose goal is the lanelets ``ids`` (the region is their outlines, as commonroad-io
    reads a ``<lanelet ref=...>`` goal)."""
    region = OccupancyGroup(occupancies=tuple(network.find_lanelet_by_id(i).polygon for i in ids))
    goal = GoalRegion([CustomState(time_step=Interval(0, 50), position=region)], lanelets_of_goal_position={0: ids})
    start = InitialState(position=np.zeros(2), orientation=0.0, velocity=5.0, time_step=0, yaw_rate=0.0,
                         slip_angle=0.0, acceleration=0.0)
    return PlanningProblem(1, start, goal)


def region_of(problem) -> shapely.Geometry:
    return shapely.unary_union([s.position.shapely_object for s in problem.goal.state_list
                                if getattr(s, "position", None) is not None])


def on_lanelet(network: LaneletNetwork, point) -> list[int]:
    return [l.lanelet_id for l in network.lanelets if l.polygon.shapely_object.buffer(1e-9).contains(
        shapely.Point(*point))]


@pytest.mark.parametrize("second", [((30.0, 0.0), (30.0, 30.0)), ((0.0, 10.0), (30.0, 10.0))],
                         ids=["L-shaped", "apart"])
def test_goal_points_lie_inside_the_region_on_the_goal_lanelets_where_the_centroid_does_not(second):
    network = LaneletNetwork.create_from_lanelet_list([straight_lanelet(1, (0.0, 0.0), (30.0, 0.0)),
                                                       straight_lanelet(2, *second)])
    problem = problem_with_goal_lanelets(network, [1, 2])
    region = region_of(problem)
    centroid = region.centroid
    assert not any(l.polygon.shapely_object.contains(centroid) for l in network.lanelets)  # what used to be returned
    points = goal_position(problem, network)
    assert points.shape == (2, 2)
    for point, lanelet_id in zip(points, (1, 2)):
        assert region.contains(shapely.Point(*point))
        assert lanelet_id in on_lanelet(network, point)
        centre = shapely.LineString(network.find_lanelet_by_id(lanelet_id).center_vertices)
        assert centre.distance(shapely.Point(*point)) < 1e-9  # on its centreline
    # without the network: one point, still inside the region
    alone = goal_position(problem)
    assert alone.shape == (1, 2) and region.contains(shapely.Point(*alone[0]))


def test_a_region_that_misses_every_centreline_still_gives_a_point_on_the_lanelet():
    network = LaneletNetwork.create_from_lanelet_list([straight_lanelet(1, (0.0, 0.0), (30.0, 0.0))])
    # a 1 m square on the lanelet's left edge: the centreline (y = 0) never enters it
    square = RectOccupancy(rect_center=shapely.Point(15.0, 1.2), width=1.0, length=1.0, orientation=0.0)
    goal = GoalRegion([CustomState(time_step=Interval(0, 50), position=square)])
    problem = PlanningProblem(1, InitialState(position=np.zeros(2), orientation=0.0, velocity=5.0, time_step=0,
                                              yaw_rate=0.0, slip_angle=0.0, acceleration=0.0), goal)
    (point,) = goal_position(problem, network)
    assert square.shapely_object.contains(shapely.Point(*point)) and on_lanelet(network, point) == [1]


def _check_recording(path: Path) -> list[str]:
    """Every planning problem of a file: its goal points are inside the region and on a lanelet, and the
    route from its initial state reaches one of them (no projection). Returns one line per problem."""
    scenario, problems = read_scenario(path)
    lines = []
    for pp_id in sorted(problems.planning_problem_dict):
        rec = load_recording(path, pp_id)
        network = rec.scenario.lanelet_network
        region = region_of(rec.planning_problem)
        points = rec.goal_xy()
        assert points.ndim == 2 and points.shape[1] == 2
        for point in points:
            assert region.contains(shapely.Point(*point)), f"{path.name}: goal point {point} outside the region"
            assert on_lanelet(network, point), f"{path.name}: goal point {point} on no lanelet"
        scene = rec.scene(targets="none")
        with warnings.catch_warnings():
            warnings.simplefilter("error", RouteWarning)
            route = ego_route(scene, goal_xy=points)
        s, d = route.frenet.project(points)
        ahead = (np.abs(d) < 0.5) & (s > route.ego_s)
        assert ahead.any(), f"{path.name}: the route passes no goal point ({np.round(d, 2)} m off)"
        assert shapely.LineString(route.polyline[route.s >= route.ego_s]).intersects(region)
        lines.append(f"{path.name} {pp_id}: {route.lane_change}")
    return lines


def test_fixture_goal_is_inside_its_region_and_reached():
    _check_recording(FIXTURE)


@pytest.mark.skipif(not RECORDED, reason=f"no recorded CommonRoad scenarios in {SHARED}")
@pytest.mark.parametrize("path", RECORDED, ids=[p.stem for p in RECORDED])
def test_recorded_goals_are_inside_their_regions_and_reached(path):
    _check_recording(path)
