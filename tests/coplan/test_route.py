"""Tests of coplan.route: the ego's route through the lane graph, its corridor and its events."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from coplan.data import TFDDataset, build_samples, segment_map
from coplan.errors import ConfigError, CoplanError
from coplan.geometry import FrenetFrame
from coplan.errors import RouteError, RouteWarning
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


def test_goal_on_a_lane_the_ego_cannot_reach_is_projected_with_a_warning(samples):
    scene = samples["10002"][0].scene
    inbound_north = CENTRE + np.array([-1.75, 50.0])  # N.in1 drives south, towards the junction
    with pytest.warns(RouteWarning, match=r"goal .* lies on lane\(s\) 31001_1_-1, which cannot be reached .* "
                                          r"routing to the nearest lane point the ego can reach instead: "
                                          r"\(426001.75, 4736050.00\) on lane 31001_1_1, 3.5 m from the goal"):
        route = ego_route(scene, goal_xy=inbound_north)
    assert "31001_1_1" in route.lane_ids  # N.out1, the lane beside it that the ego can drive
    s, d = route.frenet.project(inbound_north + np.array([3.5, 0.0]))
    assert abs(float(d)) < 0.05 and float(s) > route.ego_s


def test_goal_far_from_every_reachable_lane_raises(samples):
    with pytest.raises(RouteError, match=r"no route: goal .* is .* m from the nearest lane \(off the lane graph.*"
                                         r"no lane point the ego can reach is within "
                                         r"RouteConfig.goal_projection_radius = 50 m of it"):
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


# ------------------------------------------------------------- reference smoothing
def _coarsen(poly, keep=(0, 7, 14, 20)):
    """A lane polyline through only a few of its vertices, resampled at as many points: SUMO-like corners."""
    from coplan.geometry import resample_at

    return resample_at(poly[list(keep)], np.linspace(0.0, 1.0, poly.shape[0]))


def _with_coarse_lane(scene, lane_id):
    m = scene.map
    i = list(m.lane_ids).index(lane_id)
    segs, left, right = m.lane_segments.copy(), m.lane_left.copy(), m.lane_right.copy()
    segs[i], left[i], right[i] = _coarsen(segs[i]), _coarsen(left[i]), _coarsen(right[i])
    return dataclasses.replace(scene, map=dataclasses.replace(m, lane_segments=segs, lane_left=left, lane_right=right))


def test_kinked_junction_lane_gives_a_smooth_route_whose_candidates_are_feasible(samples):
    # the fixture's left-turn lane drawn as SUMO draws junction lanes: 3 straight pieces meeting at corners
    from coplan.candidates import Limit, generate_candidates

    scene = _with_coarse_lane(samples["10002"][10].scene, "39010_1_-1")  # 10 m before the junction, 7 m/s
    goal = CENTRE + np.array([-60.0, 1.75])
    raw = ego_route(scene, goal_xy=goal, config=RouteConfig(smoothing_length=0.0))
    route = ego_route(scene, goal_xy=goal)
    assert "39010_1_-1" in route.lane_ids
    kappa_raw, kappa = raw.frenet.curvature_at(raw.s), route.frenet.curvature_at(route.s)
    assert np.abs(kappa_raw).max() > 0.25  # the corners: spikes far beyond a 22 m radius turn
    assert np.abs(kappa).max() < 0.1  # smoothed: the turn's own curvature (about 1/22 m)
    step = np.diff(route.s)
    assert step.max() <= 1.01 * RouteConfig().resample_step  # (the resampling is even along the raw polyline)
    assert np.abs(np.diff(kappa)).max() < 0.01  # continuous: no jump between 0.5 m spaced vertices
    assert np.abs(route.centre_offset).max() <= RouteConfig().max_smoothing_offset + 1e-9
    # the straight approach is untouched, and the corridor is measured from the smoothed reference
    approach = route.s < route.lane_segment_s[1, 0] - 5.0
    np.testing.assert_allclose(route.polyline[approach, 0], CENTRE[0] + 1.75, atol=1e-6)
    np.testing.assert_allclose(route.left_width + route.right_width, 3.5, atol=0.05)
    # the lattice: the raw corners break the curvature limit for many candidates, the smoothed route for none
    cands_raw, cands = generate_candidates(scene, raw), generate_candidates(scene, route)
    assert cands_raw.violations[:, Limit.CURVATURE].sum() > 20
    assert cands.violations[:, Limit.CURVATURE].sum() == 0
    assert cands.feasible.sum() > 2 * cands_raw.feasible.sum() and cands.feasible.mean() > 0.5


def test_smoothing_keeps_straight_lines_and_arcs_and_bounds_a_turn_bay_taper():
    from coplan.route import smooth_reference

    # a straight line, then an arc of radius 15 m over 90 deg, drawn with 8 m chords (corners of 30 deg)
    phi = np.linspace(0.0, np.pi / 2, 4)
    corners = np.stack([15.0 * np.sin(phi), 15.0 * (1.0 - np.cos(phi))], axis=-1)
    arc = np.concatenate([np.linspace(corners[k], corners[k + 1], 8, endpoint=False) for k in range(3)]
                         + [corners[-1:]])  # each chord drawn with 8 points, as a lane's 21-point resampling does
    pts = np.concatenate([np.stack([np.linspace(-40.0, -1.0, 40), np.zeros(40)], axis=-1), arc,
                          arc[-1] + np.stack([np.zeros(30), np.linspace(1.0, 30.0, 30)], axis=-1)])
    half = np.full(pts.shape[0], 1.75)
    out, left, right, raw_s, offset = smooth_reference(pts, half, half, half_width=0.93)
    frame = FrenetFrame(out)
    kappa = frame.curvature_at(frame.s)
    assert np.abs(FrenetFrame(pts).curvature_at(FrenetFrame(pts).s)).max() > 0.5  # the 30 deg corners
    assert np.abs(kappa).max() < 2.0 / 15.0  # the arc's 1/15 m with a ripple from the coarse corners
    assert np.abs(kappa[np.abs(frame.s - 53.0) < 3.0]).mean() == pytest.approx(1.0 / 15.0, rel=0.2)
    assert np.abs(offset).max() <= 0.5 + 1e-9
    np.testing.assert_allclose(left - right, -2.0 * offset, atol=1e-9)  # widths from the moved points
    far = frame.s < 10.0  # the straight part 30 m before the arc: unchanged
    np.testing.assert_allclose(out[far, 1], 0.0, atol=1e-3)  # (the kernel's tail: < 1 mm)
    assert np.all(np.diff(raw_s) > 0) and raw_s[0] == 0.0
    # a SUMO turn-bay taper: a 3.5 m lane shift over 8 m
    taper = np.array([[-30.0, 0.0], [0.0, 0.0], [8.0, 3.5], [38.0, 3.5]])
    dense = np.concatenate([np.linspace(taper[k], taper[k + 1], 20, endpoint=False) for k in range(3)] + [taper[-1:]])
    out, *_ = smooth_reference(dense, np.full(len(dense), 1.75), np.full(len(dense), 1.75), half_width=0.93)
    frame = FrenetFrame(out)
    assert np.abs(frame.curvature_at(frame.s)).max() < 0.2  # the lattice's curvature limit (R_min 5 m)


def _with_merging_lane(scene, onto="39009_1_-1", length=8.0, shift=1.0):
    """The map plus a short right-turn lane that merges into the end of lane ``onto`` (tangent there)."""
    from coplan.types import LaneRelation, TurnDirection

    m = scene.map
    succ_of = lambda k: m.lane_edges[(m.lane_edges[:, 0] == k) & (m.lane_edge_type == LaneRelation.SUCCESSOR), 1]  # noqa: E731
    # the last piece of lane ``onto`` (the one leading out of it)
    i = next(k for k in np.flatnonzero(m.lane_ids == onto) if all(m.lane_ids[j] != onto for j in succ_of(k)))
    end = m.lane_segments[i][-1]
    t = np.linspace(0.0, 1.0, m.lane_segments.shape[1])
    seg = np.stack([end[0] + shift * (1.0 - t) ** 3, end[1] - length * (1.0 - t)], axis=-1)
    tangent = np.gradient(seg, axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1) / np.linalg.norm(tangent, axis=-1, keepdims=True)
    succ = succ_of(i)
    new = m.num_lanes
    add = lambda a, row: np.concatenate([a, np.asarray(row, dtype=a.dtype)[None]])  # noqa: E731
    edges = np.concatenate([m.lane_edges, np.stack([np.full(succ.size, new), succ], axis=-1)])
    edge_type = np.concatenate([m.lane_edge_type, np.full(succ.size, LaneRelation.SUCCESSOR, m.lane_edge_type.dtype)])
    return dataclasses.replace(scene, map=dataclasses.replace(
        m, lane_segments=add(m.lane_segments, seg), lane_left=add(m.lane_left, seg + 1.75 * normal),
        lane_right=add(m.lane_right, seg - 1.75 * normal), lane_ids=add(m.lane_ids, "mergeR"),
        lane_piece=add(m.lane_piece, 0), lane_type=add(m.lane_type, m.lane_type[i]),
        turn_direction=add(m.turn_direction, TurnDirection.RIGHT), is_intersection=add(m.is_intersection, True),
        has_traffic_control=add(m.has_traffic_control, m.has_traffic_control[i]), lane_edges=edges,
        lane_edge_type=edge_type))


def test_a_short_lane_merging_where_the_ego_is_does_not_take_the_route_over(samples):
    # near the end of its junction lane the ego is also on the last metres of a (shorter) merging turn
    # lane; the route used to switch to it because its whole length was shorter, and with it the
    # reference heading (the closed-loop ego then braked "straight" off the road)
    scene = _with_merging_lane(samples["10001"][0].scene)
    end = scene.map.lane_segments[-1][-1]  # where the merging lane (the last one) meets the ego's lane
    scene = with_ego(scene, *(end - scene.ego_state[:2] + np.array([0.0, -2.5])), heading=np.pi / 2)
    route = ego_route(scene, goal_xy=CENTRE + np.array([1.75, 60.0]))
    assert "mergeR" not in route.lane_ids and "39009_1_-1" in route.lane_ids
