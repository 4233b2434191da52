"""Tests of coplan.geometry (and of the tfd_mini fixture generator's determinism)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from coplan.errors import ShapeError
from coplan.geometry import (
    FrenetFrame, box_corners, hold_last_valid, point_segment_distance, points_in_polygon, polyline_heading,
    polyline_lengths, relative_heading, resample_at, resample_polygon, resample_polyline, rotation_matrix,
    split_polyline, to_global, to_local, transform_headings, wrap_angle,
)

UTM = np.array([426000.0, 4736000.0])  # V2X-Seq-like coordinates
BATCH_SHAPES = [(), (3,), (2, 4)]


def _curved_path(utm: bool = True) -> np.ndarray:
    """Straight 20 m, a 90 deg left arc of radius 30 m every 3 deg, straight 20 m north."""
    radius = 30.0
    th = np.deg2rad(np.arange(0.0, 90.0 + 1e-9, 3.0))
    arc = np.stack([radius * np.sin(th), radius - radius * np.cos(th)], axis=-1)
    pre = np.stack([np.linspace(-20.0, 0.0, 5)[:-1], np.zeros(4)], axis=-1)
    post = arc[-1] + np.stack([np.zeros(4), np.linspace(0.0, 20.0, 5)[1:]], axis=-1)
    path = np.concatenate([pre, arc, post])
    return path + UTM if utm else path


# ------------------------------------------------------------------------------ angles
def test_wrap_angle_maps_into_half_open_interval():
    a = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi, 0.0, 7.0, -7.0])
    w = wrap_angle(a)
    assert np.all((w > -np.pi) & (w <= np.pi))
    assert w[0] == np.pi and w[1] == np.pi
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)


def test_relative_heading_and_transform_headings_round_trip():
    rng = np.random.default_rng(0)
    h, f = rng.uniform(-10, 10, 50), rng.uniform(-10, 10, 50)
    local = transform_headings(h, f)
    np.testing.assert_allclose(local, relative_heading(h, f))
    back = transform_headings(local, f, inverse=True)
    np.testing.assert_allclose(np.cos(back - h), 1.0, atol=1e-12)
    assert np.all((back > -np.pi) & (back <= np.pi))


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_rotation_matrix_is_orthonormal_with_batch_shape(shape):
    theta = np.random.default_rng(1).uniform(-4, 4, shape)
    r = rotation_matrix(theta)
    assert r.shape == shape + (2, 2)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(2), shape + (2, 2)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_to_local_to_global_round_trip(shape):
    rng = np.random.default_rng(2)
    pts = UTM + rng.normal(0, 50, shape + (2,))
    origin = UTM + rng.normal(0, 50, shape + (2,))
    heading = rng.uniform(-np.pi, np.pi, shape)
    local = to_local(pts, origin, heading)
    assert local.shape == shape + (2,)
    np.testing.assert_allclose(to_global(local, origin, heading), pts, atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(local, axis=-1), np.linalg.norm(pts - origin, axis=-1), atol=1e-8)


def test_to_local_puts_origin_at_zero_and_heading_on_x_axis():
    origin, heading = UTM + [3.0, -2.0], np.pi / 2
    pts = np.stack([origin, origin + [0.0, 5.0], origin + [-1.0, 0.0]])
    np.testing.assert_allclose(to_local(pts, origin, heading), [[0, 0], [5, 0], [0, 1]], atol=1e-9)


def test_to_local_broadcasts_track_against_current_pose():
    rng = np.random.default_rng(3)
    xy = UTM + rng.normal(0, 20, (4, 7, 2))
    heading = rng.uniform(-np.pi, np.pi, (4, 7))
    local = to_local(xy, xy[:, -1:], heading[:, -1:])
    assert local.shape == (4, 7, 2)
    np.testing.assert_allclose(local[:, -1], 0.0, atol=1e-9)


def test_to_local_rejects_points_without_xy():
    with pytest.raises(ShapeError, match=r"points must be \[\.\.\.,2\]"):
        to_local(np.zeros((3, 3)), np.zeros(2), 0.0)


def test_hold_last_valid_forward_fills_and_uses_initial():
    values = np.array([[9.0, 1.0, 9.0, 9.0, 4.0], [9.0, 9.0, 9.0, 9.0, 9.0]])
    valid = np.array([[False, True, False, False, True], [False] * 5])
    out = hold_last_valid(values, valid)
    np.testing.assert_array_equal(out[0], [1.0, 1.0, 1.0, 1.0, 4.0])
    np.testing.assert_array_equal(out[1], values[1])
    out = hold_last_valid(values, valid, initial=np.array([-1.0, -2.0]))
    np.testing.assert_array_equal(out[0], [-1.0, 1.0, 1.0, 1.0, 4.0])
    np.testing.assert_array_equal(out[1], [-2.0] * 5)


# --------------------------------------------------------------------------- polylines
def test_polyline_lengths_are_cumulative_arc_lengths():
    pts = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 10.0]]) + UTM
    np.testing.assert_allclose(polyline_lengths(pts), [0.0, 5.0, 5.0, 11.0])
    batch = np.stack([pts, pts[::-1]])
    assert polyline_lengths(batch).shape == (2, 4)


@pytest.mark.parametrize("num", [2, 21, 50])
def test_resample_polyline_is_uniform_and_keeps_endpoints(num):
    pts = _curved_path()
    out = resample_polyline(pts, num)
    assert out.shape == (num, 2)
    np.testing.assert_allclose(out[0], pts[0])
    np.testing.assert_allclose(out[-1], pts[-1])
    # uniform in arc length along the original polyline: project the samples back
    frame = FrenetFrame(pts)
    s, d = frame.project(out)
    np.testing.assert_allclose(np.diff(s), frame.length / (num - 1), rtol=1e-9)
    np.testing.assert_allclose(d, 0.0, atol=1e-8)


def test_resample_polyline_handles_repeated_points():
    pts = np.array([[0.0, 0.0], [0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 0.0], [20.0, 0.0]]) + UTM
    out = resample_polyline(pts, 5)
    np.testing.assert_allclose(out - UTM, [[0, 0], [5, 0], [10, 0], [15, 0], [20, 0]], atol=1e-9)
    assert np.all(np.isfinite(out))


@pytest.mark.parametrize("pts", [np.array([[1.0, 2.0]]), np.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])])
def test_resample_polyline_of_zero_length_repeats_the_point(pts):
    out = resample_polyline(pts + UTM, 7)
    np.testing.assert_allclose(out, np.broadcast_to(pts[0] + UTM, (7, 2)))


def test_resample_at_fractions_interpolates_and_clips():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    out = resample_at(pts, np.array([-0.5, 0.0, 0.25, 0.5, 0.75, 1.0, 2.0]))
    np.testing.assert_allclose(out, [[0, 0], [0, 0], [5, 0], [10, 0], [10, 5], [10, 10], [10, 10]])


def test_resample_at_batches_polylines():
    pts = np.stack([np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[0.0, 0.0], [0.0, 4.0]])])
    out = resample_at(pts, np.array([0.5, 1.0]))
    assert out.shape == (2, 2, 2)
    np.testing.assert_allclose(out, [[[5, 0], [10, 0]], [[0, 2], [0, 4]]])


def test_split_polyline_pieces_have_equal_length_and_matching_fractions():
    pts = _curved_path()
    total = polyline_lengths(pts)[-1]
    pieces, fractions = split_polyline(pts, max_length=20.0, num_points=21)
    count = int(np.ceil(total / 20.0))
    assert pieces.shape == (count, 21, 2) and fractions.shape == (count, 2)
    np.testing.assert_allclose(fractions[:, 0], np.arange(count) / count)
    np.testing.assert_allclose(fractions[:, 1], np.arange(1, count + 1) / count)
    np.testing.assert_allclose(pieces[1:, 0], pieces[:-1, -1])  # consecutive pieces join
    np.testing.assert_allclose(pieces[0, 0], pts[0])
    np.testing.assert_allclose(pieces[-1, -1], pts[-1])
    frame = FrenetFrame(pts)
    s, _ = frame.project(pieces)
    np.testing.assert_allclose(s[:, -1] - s[:, 0], total / count, rtol=1e-8)


def test_split_fractions_cut_a_boundary_at_matching_places():
    # centreline and a parallel border 1.75 m to its left, sampled at different vertices
    direction = np.array([0.6, 0.8])
    normal = np.array([-0.8, 0.6])
    centre = UTM + np.array([0.0, 3.0, 17.0, 18.0, 41.0, 57.0])[:, None] * direction
    border = UTM + 1.75 * normal + np.array([0.0, 10.0, 11.0, 50.0, 57.0])[:, None] * direction
    pieces, fractions = split_polyline(centre, 20.0, 21)
    assert pieces.shape[0] == 3
    for piece, (f0, f1) in zip(pieces, fractions):
        border_piece = resample_at(border, np.linspace(f0, f1, 21))
        np.testing.assert_allclose(border_piece - piece, np.broadcast_to(1.75 * normal, (21, 2)), atol=1e-9)


def test_split_polyline_short_or_degenerate_gives_one_piece():
    pieces, fractions = split_polyline(np.array([[0.0, 0.0], [5.0, 0.0]]), 20.0, 3)
    assert pieces.shape == (1, 3, 2)
    np.testing.assert_allclose(fractions, [[0.0, 1.0]])
    pieces, fractions = split_polyline(np.array([[1.0, 1.0], [1.0, 1.0]]), 20.0, 4)
    np.testing.assert_allclose(pieces[0], np.ones((4, 2)))
    with pytest.raises(ShapeError, match="max_length"):
        split_polyline(np.zeros((2, 2)), 0.0, 4)


def test_split_polyline_exact_multiple_does_not_add_a_piece():
    pieces, _ = split_polyline(np.array([[0.0, 0.0], [40.0, 0.0]]) + UTM, 20.0, 21)
    assert pieces.shape[0] == 2


def test_resample_polygon_closes_and_is_uniform_along_perimeter():
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]) + UTM
    out = resample_polygon(square, 8)
    assert out.shape == (8, 2)
    np.testing.assert_allclose(out - UTM, [[0, 0], [2, 0], [4, 0], [4, 2], [4, 4], [2, 4], [0, 4], [0, 2]], atol=1e-9)
    closed_steps = np.linalg.norm(np.diff(np.concatenate([out, out[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(closed_steps, 2.0, atol=1e-9)  # the closing edge is part of the perimeter


def test_resample_polygon_accepts_explicitly_closed_outline():
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
    np.testing.assert_allclose(resample_polygon(np.concatenate([square, square[:1]]), 21),
                               resample_polygon(square, 21), atol=1e-12)


def test_polyline_heading_follows_tangent_and_skips_repeated_points():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 2.0]])
    h = polyline_heading(pts)
    assert h.shape == (6,)
    np.testing.assert_allclose(h[[0, 4, 5]], [0.0, np.pi / 2, np.pi / 2], atol=1e-12)
    assert np.all(np.isfinite(h))
    np.testing.assert_allclose(polyline_heading(np.ones((3, 2))), 0.0)
    arc = _curved_path()
    np.testing.assert_allclose(polyline_heading(np.stack([arc, arc])).shape, (2, arc.shape[0]))


# ------------------------------------------------------------------ distances, polygons
def _brute_force_distance(points, polylines):
    out = np.empty((len(points), len(polylines)))
    for i, p in enumerate(points):
        for j, line in enumerate(polylines):
            best = np.inf
            for a, b in zip(line[:-1], line[1:]):
                ab = b - a
                t = 0.0 if ab @ ab == 0 else min(1.0, max(0.0, (p - a) @ ab / (ab @ ab)))
                best = min(best, float(np.linalg.norm(a + t * ab - p)))
            out[i, j] = best
    return out


def test_point_segment_distance_matches_brute_force():
    rng = np.random.default_rng(4)
    polylines = UTM + np.cumsum(rng.normal(0, 3, (6, 9, 2)), axis=1)
    polylines[2, 4] = polylines[2, 3]  # a zero-length segment
    points = UTM + rng.normal(0, 15, (40, 2))
    got = point_segment_distance(points, polylines)
    assert got.shape == (40, 6)
    np.testing.assert_allclose(got, _brute_force_distance(points - UTM, polylines - UTM), atol=1e-8)


def test_point_segment_distance_single_point_polylines_and_empty_inputs():
    pts = np.array([[3.0, 4.0]])
    np.testing.assert_allclose(point_segment_distance(pts, np.zeros((1, 1, 2))), [[5.0]])
    assert point_segment_distance(np.zeros((0, 2)), np.zeros((3, 4, 2))).shape == (0, 3)
    with pytest.raises(ShapeError, match=r"polylines must be \[L,W,2\]"):
        point_segment_distance(pts, np.zeros((4, 2)))


def test_point_segment_distance_origin_makes_subsets_bit_identical():
    # With the whole set's origin, the distances to any subset of polylines (in any order)
    # equal those columns of the whole computation bit for bit: what a spatial prefilter needs.
    rng = np.random.default_rng(11)
    polylines = UTM + rng.uniform(-300, 300, (1, 1, 2)) + np.cumsum(rng.normal(0, 4, (500, 21, 2)), axis=1)
    polylines += rng.uniform(-400, 400, (500, 1, 2))
    points = UTM + rng.uniform(-400, 400, (20, 2))
    whole = point_segment_distance(points, polylines)
    np.testing.assert_array_equal(point_segment_distance(points, polylines, origin=polylines[0, 0]), whole)
    for size in (1, 2, 7, 250):
        subset = np.sort(rng.choice(500, size, replace=False))[::-1]
        got = point_segment_distance(points, polylines[subset], origin=polylines[0, 0])
        np.testing.assert_array_equal(got, whole[:, subset])
        np.testing.assert_array_equal(point_segment_distance(points[:1], polylines[subset], origin=polylines[0, 0]),
                                      whole[:1, subset])
    # Another origin gives the same distances up to rounding.
    np.testing.assert_allclose(point_segment_distance(points, polylines, origin=UTM), whole, rtol=0, atol=1e-8)
    with pytest.raises(ShapeError, match=r"origin must be one point \[2\]"):
        point_segment_distance(points, polylines, origin=np.zeros(3))


def test_points_in_polygon_square_and_concave():
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]) + UTM
    pts = np.array([[2.0, 2.0], [5.0, 2.0], [-0.1, 3.0], [3.9, 0.1]]) + UTM
    np.testing.assert_array_equal(points_in_polygon(pts, square), [True, False, False, True])
    np.testing.assert_array_equal(points_in_polygon(pts, np.concatenate([square, square[:1]])),
                                  [True, False, False, True])
    u_shape = np.array([[0, 0], [6, 0], [6, 6], [4, 6], [4, 2], [2, 2], [2, 6], [0, 6]], dtype=float)
    q = np.array([[1.0, 5.0], [3.0, 5.0], [5.0, 5.0], [3.0, 1.0]])
    np.testing.assert_array_equal(points_in_polygon(q, u_shape), [True, False, True, True])


@pytest.mark.parametrize("shape", [(), (5,)])
def test_box_corners_order_and_size(shape):
    rng = np.random.default_rng(5)
    center = UTM + rng.normal(0, 10, shape + (2,))
    heading = rng.uniform(-np.pi, np.pi, shape)
    corners = box_corners(center, heading, 4.6, 1.9)
    assert corners.shape == shape + (4, 2)
    local = to_local(corners, center[..., None, :], heading[..., None])
    expected = np.array([[2.3, 0.95], [-2.3, 0.95], [-2.3, -0.95], [2.3, -0.95]])
    np.testing.assert_allclose(local, np.broadcast_to(expected, shape + (4, 2)), atol=1e-8)


# ------------------------------------------------------------------------------ Frenet
def test_frenet_round_trip_on_curved_path():
    frame = FrenetFrame(_curved_path())
    rng = np.random.default_rng(6)
    s = rng.uniform(-5.0, frame.length + 5.0, 2000)
    d = rng.uniform(-4.0, 4.0, 2000)
    xy, _ = frame.to_cartesian(s, d)
    s2, d2 = frame.project(xy)
    np.testing.assert_allclose(s2, s, atol=1e-8)
    np.testing.assert_allclose(d2, d, atol=1e-8)


def test_frenet_cartesian_to_frenet_to_cartesian_round_trip():
    frame = FrenetFrame(_curved_path())
    rng = np.random.default_rng(7)
    pts = frame.point_at(rng.uniform(0, frame.length, 500)) + rng.normal(0, 2.0, (500, 2))
    s, d = frame.project(pts)
    back, _ = frame.to_cartesian(s, d)
    np.testing.assert_allclose(back, pts, atol=1e-8)


def test_frenet_project_keeps_batch_shape_and_left_is_positive():
    frame = FrenetFrame(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]) + UTM)
    pts = UTM + np.array([[[5.0, 2.0], [5.0, -3.0]], [[15.0, 0.5], [0.0, 0.0]]])
    s, d = frame.project(pts)
    assert s.shape == d.shape == (2, 2)
    np.testing.assert_allclose(s, [[5.0, 5.0], [15.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(d, [[2.0, -3.0], [0.5, 0.0]], atol=1e-9)


def test_frenet_extrapolates_straight_beyond_the_ends():
    frame = FrenetFrame(_curved_path(utm=False))
    s, d = frame.project(np.array([[-30.0, 1.0], [31.0, 60.0]]))
    np.testing.assert_allclose(s, [-10.0, frame.length + 10.0], atol=1e-9)
    np.testing.assert_allclose(d, [1.0, -1.0], atol=1e-9)
    xy, heading = frame.to_cartesian(np.array([-10.0, frame.length + 10.0]), np.array([1.0, -1.0]))
    np.testing.assert_allclose(xy, [[-30.0, 1.0], [31.0, 60.0]], atol=1e-9)
    np.testing.assert_allclose(heading, [0.0, np.pi / 2], atol=1e-9)
    np.testing.assert_allclose(frame.curvature_at(np.array([-1.0, frame.length + 1.0])), 0.0)


def test_frenet_curvature_of_circle_is_inverse_radius():
    radius = 25.0
    th = np.linspace(0.0, 1.5 * np.pi, 80)
    frame = FrenetFrame(UTM + radius * np.stack([np.cos(th), np.sin(th)], axis=-1))
    s = np.linspace(0.0, frame.length, 50)
    np.testing.assert_allclose(frame.curvature_at(s), 1.0 / radius, rtol=1e-7)  # UTM cancellation
    clockwise = FrenetFrame(UTM + radius * np.stack([np.cos(-th), np.sin(-th)], axis=-1))
    np.testing.assert_allclose(clockwise.curvature_at(s), -1.0 / radius, rtol=1e-7)


def test_frenet_heading_at_matches_tangent():
    radius = 25.0
    th = np.linspace(0.0, np.pi, 181)
    frame = FrenetFrame(radius * np.stack([np.cos(th), np.sin(th)], axis=-1))
    s = np.linspace(0.0, frame.length, 40)
    expected = wrap_angle(s / radius + np.pi / 2)  # arc length ~ radius * angle
    error = relative_heading(frame.heading_at(s), expected)
    np.testing.assert_allclose(error[1:-1], 0.0, atol=1e-4)
    np.testing.assert_allclose(error[[0, -1]], 0.0, atol=0.5 * np.pi / 180 + 1e-6)  # end chords: half a step


def test_frenet_offset_path_is_continuous_across_vertices():
    frame = FrenetFrame(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0], [25.0, 15.0]]) + UTM)
    s = np.linspace(0.0, frame.length, 4001)
    xy, _ = frame.to_cartesian(s, np.full_like(s, 2.5))
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert steps.max() < 3.0 * (s[1] - s[0])  # no jump at the corners


def test_frenet_rejects_degenerate_polyline():
    with pytest.raises(ShapeError, match="at least 2 distinct points"):
        FrenetFrame(np.array([[1.0, 1.0], [1.0, 1.0]]))
    with pytest.raises(ShapeError, match=r"\[N,2\]"):
        FrenetFrame(np.zeros((3, 3)))


def test_frenet_ignores_repeated_vertices():
    pts = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 0.0], [10.0, 0.0]]) + UTM
    frame = FrenetFrame(pts)
    assert frame.length == pytest.approx(10.0)
    assert frame.points.shape == (3, 2)
    s, d = frame.project(UTM + np.array([[5.0, 1.0]]))
    np.testing.assert_allclose([s[0], d[0]], [5.0, 1.0], atol=1e-9)


# ------------------------------------------------------------------------- the fixture
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def test_tfd_mini_fixture_script_is_deterministic(tmp_path):
    script = FIXTURES / "make_tfd_mini.py"
    subprocess.run([sys.executable, str(script), "--out", str(tmp_path)], check=True, capture_output=True)
    committed = sorted(p.relative_to(FIXTURES / "tfd_mini") for p in (FIXTURES / "tfd_mini").rglob("*") if p.is_file())
    regenerated = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert committed == regenerated
    for rel in committed:
        assert (tmp_path / rel).read_bytes() == (FIXTURES / "tfd_mini" / rel).read_bytes(), f"{rel} differs"
    total = sum((tmp_path / rel).stat().st_size for rel in committed)
    assert total < 1.6e6 and (tmp_path / "maps" / "yizhuang_hdmap1.json").stat().st_size < 200e3


def test_tfd_mini_map_lanes_connect_and_resample():
    hdmap = json.loads((FIXTURES / "tfd_mini" / "maps" / "yizhuang_hdmap1.json").read_text())
    number = re.compile(r"-?\d+(?:\.\d+)?")

    def parse(points):
        return np.array([[float(v) for v in number.findall(p)] for p in points])

    lanes = hdmap["LANE"]
    for lane_id, lane in lanes.items():
        centre = parse(lane["centerline"])
        for succ in lane["successors"]:
            assert lane_id in lanes[succ]["predecessors"]
            np.testing.assert_allclose(parse(lanes[succ]["centerline"])[0], centre[-1], atol=0.01)
        pieces, fractions = split_polyline(centre, 20.0, 21)
        left = resample_at(parse(lane["left_boundary"]), np.linspace(*fractions[0], 21))
        width = point_segment_distance(left, pieces[:1])[:, 0]
        expected = 1.0 if lane["lane_type"] == "BIKING" else 1.75
        chord_error = 0.1 if lane["turn_direction"] == "UTURN" else 0.02  # boundaries are 1.5 m chords
        np.testing.assert_allclose(width, expected, atol=chord_error, err_msg=lane_id)
    for crosswalk in hdmap["CROSSWALK"].values():
        outline = resample_polygon(parse(crosswalk["polygon"]), 21)
        assert points_in_polygon(outline.mean(axis=0, keepdims=True), parse(crosswalk["polygon"]))[0]
