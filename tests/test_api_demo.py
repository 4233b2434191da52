"""The demo/example helpers: predictor by name (predictors.named), the score table, truth metrics and
prediction shift (coplan.api.report)."""
import numpy as np
import pytest

import coplan
from coplan.api.report import (format_score_table, prediction_shift, scene_truth_metrics, score_table_rows,
                                    truth_metrics)
from predictors.named import load_predictor, predictor_label
from coplan.errors import ConfigError
from coplan.types import PlanState, Prediction


@pytest.fixture(scope="module")
def planned():
    from coplan.resources import demo_scene

    scene = demo_scene()
    return scene, coplan.plan(scene, load_predictor("cv"))


def test_load_predictor_by_name():
    assert predictor_label(load_predictor("cv")) == "ConstantVelocity (6 modes)"
    with pytest.raises(ConfigError):
        load_predictor("lstm")
    fresh = load_predictor("comtp", fresh_weights=True)
    assert predictor_label(fresh) == "Co-MTP (untrained weights)"


def test_score_table_lists_the_best_and_the_chosen(planned):
    _, result = planned
    rows = score_table_rows(result, top=3)
    assert rows[:3] == [int(i) for i in np.argsort(-result.total, kind="stable")[:3]]
    assert result.chosen_index in rows
    text = format_score_table(result, top=3).splitlines()
    assert len(text) == 1 + len(rows)
    assert all(n in text[0] for n in ("rank", "cand", "total", "no_coll", "ttc"))
    chosen = [line for line in text[1:] if line.startswith("*")]
    assert len(chosen) == 1 and f" {result.chosen_index} " in chosen[0]
    assert chosen[0].rstrip().endswith(f"{result.total[result.chosen_index]:.3f}")


def _straight(v=5.0, f=25, dt=0.2):
    t = dt * np.arange(1, f + 1)
    s = np.zeros((f, len(PlanState)))
    s[:, PlanState.X], s[:, PlanState.SPEED] = v * t, v
    return s


def test_truth_metrics_find_a_collision_and_the_closest_approach():
    plan = _straight()
    t = 0.2 * np.arange(1, 26)
    # one agent standing on the ego's path at x = 10 m, one far to the side, one never known
    others = np.stack([np.tile([10.0, 0.0], (25, 1)), np.stack([5.0 * t, np.full(25, 30.0)], -1), np.zeros((25, 2))])
    valid = np.ones((3, 25), bool)
    valid[2] = False
    m = truth_metrics(plan, [4.6, 1.9], others, valid, np.array([[4.5, 1.9]] * 3), 0.2,
                      others_ids=np.array(["wall", "side", "ghost"]))
    assert m["collision"] and m["collision_agents"] == ["wall"]
    assert m["min_distance_agent"] == "wall" and m["min_distance_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["min_ttc_s"] == 0.0
    assert m["progress_m"] == pytest.approx(5.0 * 4.8)
    far = truth_metrics(plan, [4.6, 1.9], others[1:2], valid[1:2], np.array([[4.5, 1.9]]), 0.2)
    assert not far["collision"] and far["min_distance_m"] == pytest.approx(30.0) and far["min_ttc_s"] == np.inf


def test_scene_truth_metrics_of_the_demo(planned):
    scene, result = planned
    m = scene_truth_metrics(scene, result.trajectory)
    assert np.isfinite(m["min_distance_m"]) and m["min_distance_agent"] in set(scene.fused.ids.tolist())


def test_prediction_shift_per_agent():
    tr = np.zeros((2, 3, 2, 25, 2))
    tr[1, 1, :, :, 0] = 2.0  # agent 1 moves by 2 m under candidate 1, every mode and step
    tr[1, 2, 0, -1, 1] = 3.0  # agent 2: only mode 0's last point, by 3 m
    pr = np.full((2, 3, 2), 0.5)
    shift = prediction_shift(Prediction(tr, pr, np.array(["a", "b", "c"]), 0.2), 0, 1)
    np.testing.assert_allclose(shift["max_m"], [0.0, 2.0, 3.0])
    np.testing.assert_allclose(shift["mean_m"], [0.0, 2.0, 3.0 / 50])
    np.testing.assert_allclose(shift["expected_m"], [0.0, 2.0, 1.5])
