"""The V2X-Seq benchmark protocol ("v2x-seq"): the 5 Hz -> 10 Hz interpolation, known answers on a
synthetic scene, the renamed "devkit" protocol, and the two real scenes of the official example split."""
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from coplan.config import SampleConfig, TimeConfig
from coplan.errors import ConfigError, ShapeError
from coplan.types import AgentType, Tag
from predictors.baselines import ConstantVelocity
from predictors.data import SampleSet
from predictors.metrics import (NO_FUTURE, PROTOCOLS, PredictionMetrics, V2XSeqSample, V2XSeqSamples,
                                check_protocol, evaluate_predictor, min_ade_fde_mr, upsample_prediction,
                                v2x_seq_current_frame)

EXAMPLE = Path(__file__).resolve().parents[1] / "fixtures" / "v2x_seq_example"
VEHICLE_CSV = "cooperative-vehicle-infrastructure/vehicle-trajectories/{split}/data/{scene}.csv"


# ------------------------------------------------------------------ interpolation
def test_upsample_prediction_by_hand():
    np.testing.assert_allclose(upsample_prediction([[2.0, 0.0], [4.0, 2.0]], [0.0, 0.0], 2),
                               [[1.0, 0.0], [2.0, 0.0], [3.0, 1.0], [4.0, 2.0]])
    np.testing.assert_allclose(upsample_prediction([[3.0, 6.0]], [0.0, 0.0], 3), [[1.0, 2.0], [2.0, 4.0], [3.0, 6.0]])


def test_upsample_prediction_shapes_keeps_the_predicted_points_and_refuses_bad_input():
    pred = np.random.default_rng(0).normal(size=(4, 6, 25, 2))  # [N,K,F,2]
    current = np.random.default_rng(1).normal(size=(4, 1, 2))  # [N,1,2]: one anchor per agent, for every mode
    dense = upsample_prediction(pred, current, 2)
    assert dense.shape == (4, 6, 50, 2)
    np.testing.assert_array_equal(dense[..., 1::2, :], pred)  # raw frames 51, 53, ..., 99: the model's own points
    np.testing.assert_allclose(dense[..., 0, :], (np.broadcast_to(current, (4, 6, 2)) + pred[..., 0, :]) / 2)
    np.testing.assert_allclose(dense[..., 2::2, :], (pred[..., :-1, :] + pred[..., 1:, :]) / 2)
    np.testing.assert_array_equal(upsample_prediction(pred, current, 1), pred)
    assert upsample_prediction(pred[0], [0.0, 0.0]).shape == (6, 50, 2)  # [K,F,2] with one [2] anchor
    with pytest.raises(ShapeError, match=r"\[\.\.\.,F,2\]"):
        upsample_prediction(pred[..., :1], current, 2)
    with pytest.raises(ShapeError, match="broadcast"):
        upsample_prediction(pred, np.zeros((3, 1, 2)), 2)
    with pytest.raises(ConfigError, match="stride"):
        upsample_prediction(pred, current, 0)


# ------------------------------------------------------------------ names and horizon
def test_the_old_devkit_name_is_refused_with_the_new_names():
    assert PROTOCOLS == ("devkit-windows", "comtp-paper", "v2x-seq")
    for call in (lambda: check_protocol("devkit"), lambda: PredictionMetrics("devkit"),
                 lambda: min_ade_fde_mr(np.zeros((1, 1, 25, 2)), np.zeros((1, 25, 2)), protocol="devkit"),
                 lambda: evaluate_predictor(ConstantVelocity(6), [], "devkit")):
        with pytest.raises(ConfigError, match="renamed 'devkit-windows'") as exc:
            call()
        assert all(name in str(exc.value) for name in PROTOCOLS)
    with pytest.raises(ConfigError, match="must be one of"):
        check_protocol("benchmark")


def test_the_benchmark_horizon_is_fixed():
    metric = PredictionMetrics("v2x-seq")
    assert (metric.future_steps, metric.dt) == (50, 0.1)
    with pytest.raises(ConfigError, match="50 steps of 0.1 s"):
        PredictionMetrics("v2x-seq", future_steps=25, dt=0.2)
    assert v2x_seq_current_frame(TimeConfig()) == 49
    with pytest.raises(ConfigError, match="raw frame observed_frames - 1 = 49"):
        v2x_seq_current_frame(TimeConfig(last_current_frame=45))
    with pytest.raises(ConfigError, match="future of 50 raw frames"):
        v2x_seq_current_frame(TimeConfig(future_steps=30))


# ------------------------------------------------------------------ synthetic known answers
P0, V = np.array([10.0, 20.0]), np.array([5.0, 1.0])  # [m], [m/s]


class _CV5Hz:
    """Constant ``velocity`` at 5 Hz from each agent's current position, K equal modes, shifted by ``offset``."""

    future_steps = 25

    def __init__(self, velocity=V, offset=(0.0, 0.0), k=6, dt=0.2):
        self.v, self.offset, self.k, self.dt = np.asarray(velocity), np.asarray(offset), k, dt

    def predict(self, scene, ego_plans=None):
        t = self.dt * np.arange(1, self.future_steps + 1)
        traj = scene.fused.xy[:, -1][:, None, None] + self.v * t[:, None] + self.offset  # [A,1,F,2]
        a = len(scene.fused.ids)
        return SimpleNamespace(trajectories=np.repeat(traj, self.k, axis=1),
                               probabilities=np.full((a, self.k), 1 / self.k), agent_ids=scene.fused.ids, dt=self.dt)


def _item(name="synthetic/1", valid=None, shift=(0.0, 0.0)) -> V2XSeqSample:
    """A TARGET_AGENT at ``P0 + shift`` moving at ``V``; its true 10 Hz future starts from ``P0``."""
    history = (P0 + np.asarray(shift)) + V * 0.2 * np.arange(-15, 1)[:, None]  # [16,2], last = now
    fused = SimpleNamespace(xy=np.stack([history, np.zeros_like(history)]), ids=np.array(["7", "1"]),
                            tags=np.array([Tag.TARGET_AGENT, Tag.AV], dtype=np.int8),
                            types=np.array([AgentType.VEHICLE, AgentType.VEHICLE], dtype=np.int8))
    sample = SimpleNamespace(scene=SimpleNamespace(fused=fused, scene_id=name), ego_plan=None)
    future = P0 + V * 0.1 * np.arange(1, 51)[:, None]  # raw frames 50..99
    valid = np.ones(50, bool) if valid is None else valid
    return V2XSeqSample(sample, 0, np.where(valid[:, None], future, 0.0), valid, 0.1, name)


def test_constant_velocity_scores_zero_at_10hz():
    r = evaluate_predictor(_CV5Hz(), V2XSeqSamples.of([_item()]), "v2x-seq")
    assert r["count"] == 1 and r["scenes"] == 1 and r["scenes_scored"] == 1 and r["not_scored"] == {}
    assert r["minADE"] == pytest.approx(0.0, abs=1e-9) and r["minFDE"] == pytest.approx(0.0, abs=1e-9)
    assert r["MR"] == 0.0 and r["num_modes"] == 6 and set(r["by_type"]) == {"VEHICLE"}


def test_shifted_predictions_give_known_errors():
    one = V2XSeqSamples.of([_item()])
    # The prediction shifted by 1 m: frame 50 lies halfway from the (true) current position to the shifted
    # first point, so its error is 0.5 m; the 49 other frames are 1 m off.
    r = evaluate_predictor(_CV5Hz(offset=(0.0, 1.0)), one, "v2x-seq")
    assert r["minFDE"] == pytest.approx(1.0) and r["minADE"] == pytest.approx((0.5 + 49 * 1.0) / 50)
    assert r["MR"] == 0.0
    # The whole input shifted by 1 m (anchor included): every frame is 1 m off.
    r = evaluate_predictor(_CV5Hz(), V2XSeqSamples.of([_item(shift=(0.0, 1.0))]), "v2x-seq")
    assert r["minADE"] == pytest.approx(1.0) and r["minFDE"] == pytest.approx(1.0)
    assert evaluate_predictor(_CV5Hz(offset=(3.0, 0.0)), one, "v2x-seq")["MR"] == 1.0


def test_the_50_raw_frames_are_scored_where_valid():
    """10 % too fast: the error grows by 0.01 |V| m per raw frame. Only the first 30 frames valid:
    minFDE at frame 79, minADE the mean over raw frames 50..79 (not over 5 Hz points)."""
    valid = np.arange(50) < 30
    r = evaluate_predictor(_CV5Hz(velocity=1.1 * V), V2XSeqSamples.of([_item(valid=valid)]), "v2x-seq")
    step = 0.01 * np.linalg.norm(V)
    assert r["minFDE"] == pytest.approx(30 * step)
    assert r["minADE"] == pytest.approx(step * np.arange(1, 31).mean())


def test_scenes_not_scored_are_counted_with_their_reason():
    bench = V2XSeqSamples.of([_item("a"), _item("b", valid=np.zeros(50, bool))],
                             not_scored=[("c", "target_not_observed_at_current_step")])
    r = evaluate_predictor(_CV5Hz(), bench, "v2x-seq")
    assert r["scenes"] == 3 and r["scenes_scored"] == r["count"] == 1 and r["samples"] == 2
    assert r["not_scored"] == {NO_FUTURE: 1, "target_not_observed_at_current_step": 1}
    assert sorted(r["not_scored_scenes"]) == [["b", NO_FUTURE], ["c", "target_not_observed_at_current_step"]]


def test_v2x_seq_refuses_what_it_cannot_score():
    bench = V2XSeqSamples.of([_item()])
    with pytest.raises(ConfigError, match="TARGET_AGENT only"):
        evaluate_predictor(_CV5Hz(), bench, "v2x-seq", targets="all")
    with pytest.raises(ConfigError, match="pass a predictors.data.SampleSet"):
        evaluate_predictor(_CV5Hz(), [_item().sample], "v2x-seq")
    with pytest.raises(ConfigError, match="sliding windows"):
        evaluate_predictor(_CV5Hz(), bench, "devkit-windows")
    with pytest.raises(ShapeError, match="whole multiple"):
        evaluate_predictor(_CV5Hz(dt=0.15), bench, "v2x-seq")


# ------------------------------------------------------------------ the real example scenes
@pytest.fixture(scope="module")
def example(tmp_path_factory):
    return SampleSet(EXAMPLE, ("train", "val"), cache_dir=tmp_path_factory.mktemp("v2x-seq-cache"))


def _target_agent_in_file(root: Path, split: str, scene: str) -> tuple[np.ndarray, np.ndarray]:
    """The TARGET_AGENT's xy [100,2] and presence [100] at raw frames 0..99, read straight from the vehicle CSV."""
    table = pd.read_csv(root / VEHICLE_CSV.format(split=split, scene=scene))
    frames = np.round((table["timestamp"] - table["timestamp"].min()) / 0.1).astype(int).to_numpy()
    rows = (table["tag"] == "TARGET_AGENT").to_numpy()
    xy, seen = np.zeros((100, 2)), np.zeros(100, bool)
    xy[frames[rows]] = table.loc[rows, ["x", "y"]].to_numpy()
    seen[frames[rows]] = True
    return xy, seen


def test_one_benchmark_sample_per_real_scene_with_the_files_10hz_truth(example):
    bench = example.v2x_seq_samples()
    assert len(example) == 40 and len(bench) == 2 and bench.scenes == 2 and bench.not_scored == []
    for item in bench:
        split, scene = item.source.rsplit(":", 1)[1].split("/")
        xy, seen = _target_agent_in_file(EXAMPLE, split, scene)
        assert item.sample.frame == 49
        assert item.scene.fused.tags[item.target_row] == Tag.TARGET_AGENT
        np.testing.assert_allclose(item.scene.fused.xy[item.target_row, -1], xy[49])  # the anchor: frame 49
        np.testing.assert_array_equal(item.future_valid, seen[50:])
        np.testing.assert_allclose(item.future[item.future_valid], xy[50:][seen[50:]])
        assert item.future.shape == (50, 2) and item.raw_dt == pytest.approx(0.1)


def _hand_scored(item, predictor) -> tuple[float, float]:
    """minADE, minFDE of one item computed independently: np.interp in time, endpoint-best mode."""
    pred = predictor.predict(item.scene)
    col = list(pred.agent_ids).index(item.scene.fused.ids[item.target_row])
    traj = pred.trajectories[col]  # [K,25,2]
    t5 = np.concatenate([[0.0], 0.2 * np.arange(1, 26)])
    t10 = 0.1 * np.arange(1, 51)
    anchor = item.scene.fused.xy[item.target_row, -1]
    dense = np.stack([np.stack([np.interp(t10, t5, np.concatenate([[anchor[d]], mode[:, d]])) for d in range(2)], -1)
                      for mode in traj])  # [K,50,2]
    v = item.future_valid
    err = np.linalg.norm(dense[:, v] - item.future[v], axis=-1)  # [K,n]
    best = int(np.argmin(err[:, -1]))
    return float(err[best].mean()), float(err[best, -1])


def test_evaluate_predictor_scores_one_target_agent_per_real_scene(example):
    cv = ConstantVelocity(6)
    r = evaluate_predictor(cv, example, "v2x-seq")
    assert r["samples"] == 2 and r["count"] == 2 and r["scenes"] == 2 and r["scenes_scored"] == 2
    assert r["skipped"] == 0 and r["not_scored"] == {} and r["targets"] == "target_agent"
    assert sum(t["count"] for t in r["by_type"].values()) == 2
    hand = np.array([_hand_scored(item, cv) for item in example.v2x_seq_samples()])
    assert r["minADE"] == pytest.approx(hand[:, 0].mean()) and r["minFDE"] == pytest.approx(hand[:, 1].mean())
    assert r["MR"] == pytest.approx(np.mean(hand[:, 1] > 2.0))
    windows = evaluate_predictor(cv, example, "devkit-windows")
    assert windows["samples"] == 40 and windows["count"] == 40  # the same scenes, 20 windows each


def _edited_copy(tmp_path: Path, edit) -> Path:
    """A copy of the example whose val/1001 vehicle table (all columns as text) is ``edit(table, frames)``."""
    root = tmp_path / "example"
    shutil.copytree(EXAMPLE, root)
    path = root / VEHICLE_CSV.format(split="val", scene="1001")
    table = pd.read_csv(path, dtype=str, keep_default_na=False)
    frames = np.round((table["timestamp"].astype(float) - table["timestamp"].astype(float).min()) / 0.1).astype(int)
    edit(table, frames).to_csv(path, index=False)
    return root


def test_the_benchmark_scores_the_file_as_it_is_jumps_included(tmp_path):
    """A 50 m one-frame spike of the TARGET_AGENT at raw frame 71: the sample builder masks it out of the
    5 Hz ground truth (an implausible jump), the benchmark's 10 Hz ground truth keeps it."""
    def spike(table, frames):
        at = (table["tag"] == "TARGET_AGENT") & (frames == 71)
        table.loc[at, "x"] = str(float(table.loc[at, "x"].iloc[0]) + 50.0)
        return table

    root = _edited_copy(tmp_path, spike)
    data = SampleSet(root, "val", cache_dir=tmp_path / "cache")
    (item,) = list(data.v2x_seq_samples())
    xy, seen = _target_agent_in_file(root, "val", "1001")
    assert item.future_valid[71 - 50] and item.future[71 - 50, 0] == pytest.approx(xy[71, 0])
    np.testing.assert_allclose(item.future[item.future_valid], xy[50:][seen[50:]])
    assert not item.scene.future_valid[item.target_row, (71 - 49) // 2 - 1]  # masked at 5 Hz (raw frame 71)


def test_a_scene_whose_target_agent_is_not_seen_at_frame_49_is_counted(tmp_path):
    root = _edited_copy(tmp_path, lambda table, frames: table[~((table["tag"] == "TARGET_AGENT") & (frames == 49))])
    data = SampleSet(root, ("train", "val"), cache_dir=tmp_path / "cache")
    r = evaluate_predictor(ConstantVelocity(6), data, "v2x-seq")
    assert r["scenes"] == 2 and r["scenes_scored"] == 1 and r["count"] == 1
    assert r["not_scored"] == {"target_not_observed_at_current_step": 1}
    assert r["not_scored_scenes"] == [[f"{root}:val/1001", "target_not_observed_at_current_step"]]


def test_a_time_config_without_the_frame_49_sample_cannot_give_the_benchmark(tmp_path):
    data = SampleSet(EXAMPLE, "val", cache_dir=tmp_path, config=SampleConfig(time=TimeConfig(last_current_frame=45)))
    with pytest.raises(ConfigError, match="v2x-seq protocol needs"):
        data.v2x_seq_samples()
