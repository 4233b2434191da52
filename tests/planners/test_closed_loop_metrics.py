"""planners.closed_loop_metrics: one driven episode scored with the scorer's metric code."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from coplan.errors import ConfigError, ShapeError
from coplan.types import LaneType, MapData, PlanState
from planners.closed_loop_metrics import (CI_COLUMNS, SUMMARY_COLUMNS, EpisodeMetrics, FreezeConfig, bootstrap_ci,
                                          ego_plan_states, episode_metrics, freeze_time, summarize)

DT = 0.1  # [s]
EGO = np.array([4.6, 1.85])  # [m]
ROUTE = np.stack([np.linspace(-50.0, 150.0, 201), np.zeros(201)], axis=-1)  # along +x


def straight(x0: float, speed, frames: int = 51, y: float = 0.0):
    """Ego rows driving along +x from x0 at ``speed`` (scalar or [T]) [m/s]."""
    v = np.broadcast_to(np.asarray(speed, dtype=np.float64), (frames,))
    x = x0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    xy = np.stack([x, np.full(frames, y)], axis=-1)
    return ego_plan_states(xy, np.zeros(frames), np.stack([v, np.zeros(frames)], axis=-1), DT)


def one_lane_map() -> MapData:
    """A straight 3.5 m lane along y = 0 from x = -50 to 150 m."""
    x = np.linspace(-50.0, 150.0, 21)
    centre = np.stack([x, np.zeros(21)], axis=-1)[None]
    return dataclasses.replace(
        MapData.empty(), lane_segments=centre, lane_left=centre + [0.0, 1.75], lane_right=centre - [0.0, 1.75],
        lane_ids=np.array(["lane"]), lane_piece=np.zeros(1, np.int32),
        lane_type=np.array([int(LaneType.CITY_DRIVING)], np.int8),
        turn_direction=np.zeros(1, np.int8), is_intersection=np.zeros(1, bool),
        has_traffic_control=np.zeros(1, bool)).validate()


def others(*tracks):
    """(xy [A,T,2], heading [A,T], size [A,2], present [A,T]) of (xy [T,2], present [T]) tracks."""
    xy = np.stack([t[0] for t in tracks])
    present = np.stack([t[1] for t in tracks])
    return xy, np.zeros(present.shape), np.tile([4.5, 1.8], (len(tracks), 1)), present


def metrics(ego, other=None, **kw):
    xy, h, size, present = other if other is not None else (np.zeros((0, ego.shape[0], 2)),) * 2 + (
        np.zeros((0, 2)), np.zeros((0, ego.shape[0]), bool))
    kw.setdefault("goal_s", 200.0)
    return episode_metrics(ego, EGO, DT, xy, h, size, present, route_xy=ROUTE, **kw)


def test_running_into_a_stopped_car_is_an_at_fault_collision():
    ego = straight(0.0, 10.0)
    parked = (np.tile([30.0, 0.0], (51, 1)), np.ones(51, bool))
    m = metrics(ego, others(parked), others_ids=["parked"])
    assert m.collision and m.at_fault_collision and m.collided_with == ("parked",)
    # front bumper (x + 2.3) meets the parked car's rear (30 - 2.25) at x = 25.45 m, i.e. t = 2.55 s
    assert m.first_collision_time == pytest.approx(2.6, abs=0.051)
    assert m.min_ttc == 0.0  # an at-fault collision has TTC 0 (nuPlan)


def test_being_hit_from_behind_while_stopped_is_not_at_fault():
    ego = straight(0.0, 0.0)
    x = -40.0 + 10.0 * DT * np.arange(51)
    chaser = (np.stack([x, np.zeros(51)], axis=-1), np.ones(51, bool))
    m = metrics(ego, others(chaser))
    assert m.collision and not m.at_fault_collision


def test_a_road_user_in_the_next_lane_is_no_collision_and_absent_frames_do_not_count():
    ego = straight(0.0, 10.0)
    beside = (np.stack([10.0 * DT * np.arange(51) + 5.0, np.full(51, 4.0)], axis=-1), np.ones(51, bool))
    present = np.zeros(51, bool)
    present[40:] = True
    ghost = (np.tile([2.0, 0.0], (51, 1)), present)  # where the ego was at t = 0.2 s, but only from t = 4 s
    m = metrics(ego, others(beside, ghost))
    assert not m.collision and not m.at_fault_collision and m.collided_with == ()
    assert math.isinf(m.min_ttc)


def test_ttc_of_a_slow_car_ahead():
    ego = straight(0.0, 10.0, frames=11)
    x = 30.0 + 2.0 * DT * np.arange(11)
    slow = (np.stack([x, np.zeros(11)], axis=-1), np.ones(11, bool))
    m = metrics(ego, others(slow))
    # gap between the boxes: 30 - 4.55 = 25.45 m at 8 m/s closing; at the last frame (t = 1 s) the gap is
    # 17.45 m -> 2.18 s, which the 0.1 s projection grid rounds up to 2.2 s
    assert not m.collision and m.min_ttc == pytest.approx(2.2, abs=1e-9)


@pytest.mark.parametrize("light, expect", [("r", 1), ("y", 0), ("G", 0)])
def test_crossing_the_stop_line_on_red_is_a_violation(light, expect):
    ego = straight(0.0, 10.0)
    front = ego[:, PlanState.X] + 0.5 * EGO[0]
    stop_x = 30.0
    dist = np.where(front <= stop_x, stop_x - front, np.nan)  # SUMO drops a passed light from getNextTLS
    state = np.where(front <= stop_x, light, "")
    m = metrics(ego, tls_distance=dist, tls_state=state)
    assert m.red_light_violations == expect


def test_stopping_at_a_red_line_is_no_violation():
    v = np.clip(10.0 - 2.5 * DT * np.arange(51), 0.0, None)  # stops after 20 m
    ego = straight(0.0, v)
    front = ego[:, PlanState.X] + 0.5 * EGO[0]
    m = metrics(ego, tls_distance=30.0 - front, tls_state=np.full(51, "r"))
    assert m.red_light_violations == 0


def test_jerk_of_a_constant_jerk_speed_profile():
    t = DT * np.arange(51)
    v = 5.0 + 0.5 * 2.0 * t ** 2  # accel 2 t, jerk 2 m/s^3
    m = metrics(straight(0.0, v))
    jerk_interior = 2.0
    assert m.mean_abs_jerk == pytest.approx(jerk_interior, rel=0.05)
    assert jerk_interior <= m.max_abs_jerk < 3.5  # np.gradient's one-sided ends
    smooth = metrics(straight(0.0, 10.0))
    assert smooth.mean_abs_jerk == pytest.approx(0.0, abs=1e-9) and smooth.comfortable


def test_progress_success_and_off_road():
    ego = straight(0.0, 10.0)  # 50 m
    m = metrics(ego, goal_s=80.0, map_data=one_lane_map())  # the route starts at x = -50
    assert m.success and m.progress == pytest.approx(50.0, abs=1e-6) and m.progress_ratio == 1.0
    assert not m.off_road and m.max_off_road == 0.0
    m = metrics(ego, goal_s=150.0)
    assert not m.success and m.progress_ratio == pytest.approx(0.5)
    offset = straight(0.0, 10.0, y=3.0)  # 1.25 m beyond the lane edge with the left corners
    m = metrics(offset, goal_s=80.0, map_data=one_lane_map())
    assert m.off_road and m.max_off_road == pytest.approx(3.0 + 0.925 - 1.75, abs=1e-6)


def test_out_of_lane_makes_a_lateral_contact_at_fault():
    ego = straight(0.0, 10.0, frames=21)
    # a car alongside, moving into the ego's side from the left at the same speed
    y = np.linspace(3.5, 1.0, 21)
    side = (np.stack([10.0 * DT * np.arange(21), y], axis=-1), np.ones(21, bool))
    inside = metrics(ego, others(side), lane_lateral=np.zeros(21), lane_width=np.full(21, 3.5))
    outside = metrics(ego, others(side), lane_lateral=np.full(21, 1.5), lane_width=np.full(21, 3.5))
    assert inside.collision and outside.collision
    assert not inside.at_fault_collision and outside.at_fault_collision


def test_summarize_and_the_record_round_trip():
    a = metrics(straight(0.0, 10.0), goal_s=80.0)
    b = metrics(straight(0.0, 10.0), others((np.tile([30.0, 0.0], (51, 1)), np.ones(51, bool))), goal_s=150.0)
    assert EpisodeMetrics.from_dict(a.as_dict()) == a and EpisodeMetrics.from_dict(b.as_dict()) == b
    row = summarize([a, b], [np.array([0.1, 0.2]), np.array([0.3])], failed=[False, True], wall_times=[1.0, 3.0])
    assert row["episodes"] == 2 and row["success"] == 0.5 and row["collision"] == 0.5
    assert row["at_fault_collision"] == 0.5 and row["failed"] == 0.5 and row["wall_s_per_episode"] == 2.0
    assert row["plan_ms_p50"] == pytest.approx(200.0) and row["min_ttc"] == pytest.approx(1.5)  # (3 + 0) / 2
    with pytest.raises(ShapeError, match="no episodes"):
        summarize([])
    broken = summarize([], errors=2)  # every episode of the row raised in the harness
    assert broken["episodes"] == 0 and broken["errors"] == 2 and math.isnan(broken["success"])


def test_shape_errors_name_the_field():
    ego = straight(0.0, 10.0)
    with pytest.raises(ShapeError, match="ego_states"):
        metrics(ego[:, :4])
    with pytest.raises(ShapeError, match="tls_state"):
        metrics(ego, tls_state=np.full(3, "r"))
    with pytest.raises(ShapeError, match="ego track"):
        ego_plan_states(np.zeros((5, 2)), np.zeros(4), np.zeros((5, 2)), DT)


def test_being_hit_from_behind_while_driving_slower_is_not_at_fault():
    """nuPlan: a road user that runs into the ego from behind is at fault, whether the ego stands or
    drives slower than it; the ego running into a slower car ahead is."""
    ego = straight(0.0, 3.0)
    x = -30.0 + 10.0 * DT * np.arange(51)
    faster = (np.stack([x, np.zeros(51)], axis=-1), np.ones(51, bool))
    m = metrics(ego, others(faster))
    assert m.collision and not m.at_fault_collision
    slow_ahead = (np.stack([20.0 + 3.0 * DT * np.arange(51), np.zeros(51)], axis=-1), np.ones(51, bool))
    m = metrics(straight(0.0, 10.0), others(slow_ahead))
    assert m.collision and m.at_fault_collision


def test_a_stopped_ego_with_a_clear_road_ahead_froze():
    ego = straight(0.0, 0.0)  # 5 s standing on an empty road
    m = metrics(ego)
    assert m.freeze_time == pytest.approx(5.1) and m.froze
    assert freeze_time(ego, EGO, DT, np.zeros((0, 51, 2)), np.zeros((0, 51)), np.zeros((0, 2)),
                       np.zeros((0, 51), bool), route_xy=ROUTE, config=FreezeConfig(threshold=6.0)) == pytest.approx(5.1)
    assert not metrics(ego[:25]).froze  # 2.5 s: below the 3 s threshold
    assert not metrics(straight(0.0, 10.0)).froze and metrics(straight(0.0, 10.0)).freeze_time == 0.0


def test_a_stopped_ego_behind_a_stopped_lead_or_at_a_red_light_did_not_freeze():
    ego = straight(0.0, 0.0)
    lead = (np.tile([8.0, 0.0], (51, 1)), np.ones(51, bool))  # 8 m ahead of the centre: 1.45 m gap
    m = metrics(ego, others(lead))
    assert m.freeze_time == 0.0 and not m.froze
    red = metrics(ego, tls_distance=np.full(51, 3.0), tls_state=np.full(51, "r"))
    assert red.freeze_time == 0.0 and not red.froze
    green = metrics(ego, tls_distance=np.full(51, 3.0), tls_state=np.full(51, "G"))
    assert green.froze


def test_waiting_for_a_crossing_car_is_not_freezing_but_standing_after_it_passed_is():
    """A car crossing the ego's path 10 m ahead at t = 2 s: until it has crossed, the 4 s look ahead
    sees it in the corridor; after it the road is clear and the standing ego freezes (2.4 .. 10 s)."""
    frames = 101
    ego = straight(0.0, 0.0, frames=frames)
    t = DT * np.arange(frames)
    y = -20.0 + 10.0 * t  # northbound across y = 0 at t = 2 s
    crossing = np.stack([np.full(frames, 10.0), y], axis=-1)
    xy, _, size, present = others((crossing, np.ones(frames, bool)))
    m = episode_metrics(ego, EGO, DT, xy, np.full((1, frames), np.pi / 2), size, present, route_xy=ROUTE,
                        goal_s=200.0)
    # clear once the car's box has left the corridor (|y| > 0.925 + 0.5 + 2.25): t > 2.37 s
    assert m.freeze_time == pytest.approx(10.0 - 2.4, abs=0.15) and m.froze
    # the same car parked across the road: never clear
    blocked = episode_metrics(ego, EGO, DT, np.tile([10.0, 0.0], (1, frames, 1)), np.full((1, frames), np.pi / 2),
                              size, present, route_xy=ROUTE, goal_s=200.0)
    assert blocked.freeze_time == 0.0


def test_bootstrap_ci_covers_the_true_mean_of_a_known_distribution():
    rng = np.random.default_rng(12)
    hits = 0
    for k in range(300):
        sample = rng.random(60) < 0.3  # Bernoulli(0.3), 60 episodes
        lo, hi = bootstrap_ci(sample, resamples=1000, seed=k)
        assert lo <= sample.mean() <= hi
        hits += lo <= 0.3 <= hi
    assert 0.90 <= hits / 300 <= 0.99  # nominal 95 %
    assert bootstrap_ci([1, 0, 1, 1, 0, 1]) == bootstrap_ci([1, 0, 1, 1, 0, 1])  # seeded
    narrow = bootstrap_ci(np.r_[np.ones(300), np.zeros(700)])
    assert narrow[1] - narrow[0] < 0.07 and narrow[0] < 0.3 < narrow[1]


def test_bootstrap_ci_of_degenerate_samples():
    assert bootstrap_ci(np.zeros(40)) == (0.0, 0.0)
    assert bootstrap_ci(np.ones(40)) == (1.0, 1.0)
    assert bootstrap_ci([0.7]) == (0.7, 0.7)
    lo, hi = bootstrap_ci([])
    assert math.isnan(lo) and math.isnan(hi)
    with pytest.raises(ConfigError, match="confidence"):
        bootstrap_ci([1.0, 0.0], confidence=95)
    with pytest.raises(ShapeError, match="finite"):
        bootstrap_ci([1.0, math.nan])


def test_summarize_gives_every_rate_a_confidence_interval():
    eps = [metrics(straight(0.0, 10.0), goal_s=40.0), metrics(straight(0.0, 0.0), goal_s=40.0),
           metrics(straight(0.0, 10.0), others((np.tile([30.0, 0.0], (51, 1)), np.ones(51, bool))), goal_s=40.0)]
    row = summarize(eps, failed=[False, False, True])
    assert set(CI_COLUMNS) <= set(SUMMARY_COLUMNS)
    for c in CI_COLUMNS:
        lo, hi = row[f"{c}_ci"]
        assert lo <= row[c] <= hi, c
    assert row["froze"] == pytest.approx(1 / 3) and row["froze_ci"][1] > row["froze_ci"][0]
    assert row["failed_ci"] != [0.0, 0.0]
    with pytest.raises(ShapeError, match="failed"):
        summarize(eps, failed=[True])
