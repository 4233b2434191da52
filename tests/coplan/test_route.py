"""Tests of coplan.route: the ego's route through the lane graph, its corridor and its events."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from coplan.data import TFDDataset, build_samples, segment_map
from coplan.errors import ConfigError, CoplanError
from coplan.geometry import FrenetFrame
from coplan.errors import RouteError
from coplan.route import Route, RouteConfig, ego_route
from coplan.types import LightColor, MapData

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"
CENTRE = np.array([426000.0, 4736000.0])  # the fixture junction's centre


@pytest.fixture(scope="module")
def samples():
    ds = TFDDataset(FIXTURE)
    m = segment_map(ds.hdmap("yizhuang#1-1"))
    split = {sid: "train" for sid in ds.scene_ids("train")} | {sid: "val" for sid in ds.scene_ids("val")}
    return {sid: build_samples(ds.load(sid, sp), m).samples for sid, sp in split.items()}


def with_light(scene, lane_id, color):
    lights = scene.traffic_lights
    colors = lights.colors.copy()
    colors[lights.lane_ids == lane_id, -1] = color
    return dataclasses.replace(scene, traffic_lights=dataclasses.replace(lights, colors=colors))


def with_ego(scene, dx=0.0, dy=0.0, heading=None):
    states = scene.fused.states.copy()
    states[scene.ego_index, -1, 0] += dx
    states[scene.ego_index, -1, 1] += dy
    if heading is not None:
        states[scene.ego_index, -1, 2] = heading
    return dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))


def test_route_follows_the_straight_lane_sequence_through_the_junction(samples):
    scene = samples["10001"][0].scene  # AV northbound on S.in1, straight on green
    route = ego_route(scene)
    assert isinstance(route, Route)
    assert route.lane_ids[0] == "31003_1_-1" and "39009_1_-1" in route.lane_ids and route.lane_ids[-1] == "31001_1_1"
    assert route.polyline.shape[1] == 2 and route.left_width.shape == route.right_width.shape == (len(route.s),)
    np.testing.assert_allclose(route.polyline[:, 0], CENTRE[0] + 1.75, atol=1e-6)  # the lane centre x = 1.75
    assert np.all(np.diff(route.polyline[:, 1]) > 0)  # northwards, joints deduplicated
    assert np.all(np.diff(route.s) > 1e-9)


def test_ego_frenet_coordinates_match_the_projection(samples):
    scene = samples["10001"][5].scene
    route = ego_route(scene)
    s, d = route.frenet.project(scene.ego_state[:2])
    assert route.ego_s == pytest.approx(float(s)) and route.ego_d == pytest.approx(float(d))
    assert abs(route.ego_d) < 0.05
    assert route.ego_length == pytest.approx(scene.fused.sizes[scene.ego_index, 0])


@pytest.mark.parametrize("lookahead", [40.0, 100.0])
def test_route_extends_lookahead_metres_ahead_of_the_ego(samples, lookahead):
    scene = samples["10001"][0].scene
    route = ego_route(scene, lookahead=lookahead)
    assert route.length == pytest.approx(route.ego_s + lookahead, abs=1e-6)


def test_route_past_the_end_of_the_lane_graph_is_extended_straight(samples):
    scene = samples["10001"][0].scene
    route = ego_route(scene, lookahead=300.0)
    assert route.length == pytest.approx(route.ego_s + 300.0, abs=1e-6)
    assert route.map_end_s < route.length
    beyond = route.s > route.map_end_s
    assert beyond.sum() > 100  # 1 m steps
    np.testing.assert_allclose(route.polyline[beyond, 0], route.polyline[~beyond][-1, 0], atol=1e-9)  # straight on
    np.testing.assert_allclose(route.left_width[beyond], route.left_width[~beyond][-1])


def test_corridor_half_widths_come_from_the_lane_boundaries(samples):
    route = ego_route(samples["10001"][0].scene)
    np.testing.assert_allclose(route.left_width, 1.75, atol=0.02)  # the fixture's 3.5 m lanes
    np.testing.assert_allclose(route.right_width, 1.75, atol=0.02)
    left, right = route.width_at(np.array([route.ego_s, route.ego_s + 30.0]))
    assert left.shape == right.shape == (2,)


def test_goal_takes_the_left_turn_at_the_fork(samples):
    scene = samples["10002"][0].scene  # AV on S.in1; the left turn leads west
    goal = CENTRE + np.array([-60.0, 1.75])  # on W.out1
    route = ego_route(scene, goal_xy=goal)
    assert "39010_1_-1" in route.lane_ids and route.lane_ids[-1] == "31004_1_1"
    straight = ego_route(scene)
    assert "39009_1_-1" in straight.lane_ids  # without a goal: TurnDirection.NONE at the fork


def test_goal_against_the_lane_graph_raises_no_route(samples):
    scene = samples["10002"][0].scene
    inbound_north = CENTRE + np.array([-1.75, 50.0])  # N.in1 drives south, towards the junction
    with pytest.raises(RouteError, match="no route: goal .* cannot be reached"):
        ego_route(scene, goal_xy=inbound_north)


def test_goal_far_from_every_lane_raises(samples):
    with pytest.raises(RouteError, match="no route: goal .* from the nearest lane"):
        ego_route(samples["10002"][0].scene, goal_xy=CENTRE + np.array([500.0, 500.0]))


def test_ego_off_the_map_raises_route_error(samples):
    scene = with_ego(samples["10001"][0].scene, dx=400.0)
    with pytest.raises(RouteError, match="ego off the map: nearest lane segment is .* m away"):
        ego_route(scene)
    assert issubclass(RouteError, CoplanError)


def test_empty_map_raises_off_the_map(samples):
    scene = dataclasses.replace(samples["10001"][0].scene, map=MapData.empty())
    with pytest.raises(RouteError, match="ego off the map: the map has no lane segments"):
        ego_route(scene)


def test_no_lane_pointing_the_ego_way_raises_no_route(samples):
    # on the west arm, turned to face north: every lane within 5 m runs east or west
    scene = with_ego(samples["10003"][0].scene, heading=np.pi / 2)
    with pytest.raises(RouteError, match="no route: the .* lane segment"):
        ego_route(scene, config=RouteConfig(max_heading_error=np.radians(30.0)))


@pytest.mark.parametrize("color", [LightColor.RED, LightColor.YELLOW])
def test_red_or_yellow_light_gives_the_stop_line_arc_length(samples, color):
    scene = with_light(samples["10001"][0].scene, "31003_1_-1", color)
    route = ego_route(scene)
    assert route.stop_s is not None and route.stop_color == color
    xy = route.frenet.point_at(route.stop_s)
    assert xy[1] == pytest.approx(CENTRE[1] - 21.0, abs=1e-6)  # the fixture's stop line 51003 at y = -21


def test_green_light_gives_no_stop(samples):
    scene = with_light(samples["10001"][0].scene, "31003_1_-1", LightColor.GREEN)
    assert ego_route(scene).stop_s is None


def test_red_light_of_another_lane_does_not_stop_the_ego(samples):
    scene = with_light(samples["10001"][0].scene, "31003_1_-1", LightColor.GREEN)
    scene = with_light(scene, "31003_1_-2", LightColor.RED)  # the neighbour lane's signal
    assert ego_route(scene).stop_s is None


def test_stop_line_behind_the_front_bumper_is_ignored(samples):
    scene = samples["10002"][19].scene  # AV waiting just past its stop line, inside the junction
    scene = with_light(scene, "31003_1_-1", LightColor.RED)
    route = ego_route(scene)
    assert route.stop_s is None


def test_conflict_points_are_junction_and_crosswalk_entries_ahead(samples):
    route = ego_route(samples["10001"][0].scene)
    to_y = lambda s: route.frenet.point_at(s)[..., 1] - CENTRE[1]  # noqa: E731
    # entries of the crosswalk, the junction, the far crosswalk
    np.testing.assert_allclose(to_y(route.conflict_s), [-20.0, -16.0, 16.0], atol=1e-6)
    assert np.all(route.conflict_s > route.ego_s + 0.5 * route.ego_length)
    np.testing.assert_allclose(to_y(route.junction_intervals), [[-16.0, 16.0]], atol=1e-6)
    np.testing.assert_allclose(to_y(route.crosswalk_intervals), [[-20.0, -16.0], [16.0, 20.0]], atol=1e-6)
    mid = route.junction_intervals.mean(axis=1)
    assert route.in_junction(mid).all() and not route.in_junction(np.array([route.ego_s])).any()


def test_lane_segment_ranges_cover_the_route(samples):
    route = ego_route(samples["10001"][0].scene)
    seg_s = route.lane_segment_s
    assert seg_s.shape == (len(route.lane_segment_indices), 2)
    np.testing.assert_allclose(seg_s[1:, 0], seg_s[:-1, 1], atol=1e-6)  # contiguous
    assert seg_s[0, 0] == pytest.approx(0.0)


def test_frenet_frame_is_the_library_one(samples):
    route = ego_route(samples["10001"][0].scene)
    assert isinstance(route.frenet, FrenetFrame)
    np.testing.assert_allclose(route.frenet.points, route.polyline)


def test_invalid_route_config_and_lookahead_raise_config_error(samples):
    with pytest.raises(ConfigError, match="goal_radius must be > 0"):
        RouteConfig(goal_radius=0.0)
    with pytest.raises(ConfigError, match="lookahead must be a positive number"):
        ego_route(samples["10001"][0].scene, lookahead=-1.0)
