"""Training loop: batches, schedule, checkpoints, exact resume, batched evaluation, DDP sharding."""
import json

import numpy as np
import pytest
import torch

from coplan.errors import ConfigError
from predictors.comtp import CoMTPConfig, CoMTPPredictor
from predictors.comtp.checkpoint import CheckpointError, load_model
from predictors.comtp.training import TrainConfig, batch_inputs, epoch_batches, evaluate_model, lr_factor, train
from predictors.metrics import evaluate_predictor

TINY = CoMTPConfig.small(hidden=16, num_heads=2, num_layers=1, refine_channels=8)


class _List:
    def __init__(self, items):
        self.items = list(items)

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def test_epoch_batches_are_seeded_and_sharded_disjointly():
    a = epoch_batches(103, 8, seed=1, epoch=0)
    assert a == epoch_batches(103, 8, seed=1, epoch=0)
    assert a != epoch_batches(103, 8, seed=1, epoch=1)
    assert len(a) == 12 and all(len(b[2]) == 8 for b in a)
    flat = [i for b in a for i in b[2]]
    assert len(set(flat)) == len(flat)
    r0, r1 = epoch_batches(103, 8, 1, 0, rank=0, world=2), epoch_batches(103, 8, 1, 0, rank=1, world=2)
    assert len(r0) == len(r1) == 6 and not {b[1] for b in r0} & {b[1] for b in r1}
    assert epoch_batches(103, 8, 1, 0, skip=5) == a[5:]


def test_lr_schedule_warms_up_then_decays_to_the_final_ratio():
    tc = TrainConfig(warmup_steps=10, final_lr_ratio=0.05)
    assert lr_factor(0, 100, tc) == pytest.approx(0.01)
    assert lr_factor(10, 100, tc) == pytest.approx(1.0)
    assert lr_factor(100, 100, tc) == pytest.approx(0.05)
    values = [lr_factor(s, 100, tc) for s in range(10, 101)]
    assert all(x >= y for x, y in zip(values, values[1:]))


def test_bad_train_config_is_rejected():
    with pytest.raises(ConfigError, match="drop_plan"):
        TrainConfig(drop_plan=1.5)
    with pytest.raises(ConfigError, match="max_steps"):
        TrainConfig(max_steps=0)


def test_batch_inputs_input_dropout_and_targets(fixture_samples):
    samples = fixture_samples[:8]
    g_all, t_all = batch_inputs(samples, TINY, targets="all")
    g_tag, _ = batch_inputs(samples, TINY)
    assert g_all.target_agent.numel() > g_tag.target_agent.numel()
    assert t_all.future.shape[0] == g_all.target_agent.numel()
    g_drop, _ = batch_inputs(samples, TINY, drop_plan=1.0, drop_others=1.0, rng=np.random.default_rng(0))
    assert g_drop.plan is None or not g_drop.plan.plan2agent.mask.any()
    assert g_drop.x_future.shape[0] == 0 and g_tag.x_future.shape[0] > 0


def test_train_writes_checkpoints_and_resume_is_exact(fixture_samples, tmp_path):
    data = _List(fixture_samples[:40])
    tc = TrainConfig(epochs=2, batch_size=8, warmup_steps=2, seed=3, threads=1)
    full = train(TINY, data, _List(fixture_samples[40:48]), tc, out_dir=tmp_path / "a", progress=False)
    rows = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2] and all(np.isfinite(r["val_minFDE"]) for r in rows)
    assert (tmp_path / "a" / "best.pt").is_file() and not full.stopped_early
    import dataclasses

    part = train(TINY, data, None, dataclasses.replace(tc, max_steps=3), out_dir=tmp_path / "b", progress=False)
    assert part.stopped_early
    done = train(TINY, data, None, tc, out_dir=tmp_path / "b", resume=tmp_path / "b" / "last.pt", progress=False)
    for (k, v), w in zip(full.model.state_dict().items(), done.model.state_dict().values()):
        torch.testing.assert_close(v, w, rtol=0, atol=0, msg=k)
    model, blob = load_model(tmp_path / "b" / "last.pt")
    assert blob["meta"]["train_config"]["epochs"] == 2
    with pytest.raises(CheckpointError, match="same schedule"):
        train(TINY, data, None, dataclasses.replace(tc, epochs=3), out_dir=tmp_path / "c",
              resume=tmp_path / "b" / "last.pt", progress=False)
    with pytest.raises(CheckpointError, match="another model config"):
        train(CoMTPConfig.small(hidden=24, num_heads=2), data, None, tc, out_dir=tmp_path / "c",
              resume=tmp_path / "b" / "last.pt", progress=False)


def test_batched_evaluation_matches_the_per_scene_predictor(fixture_samples):
    torch.manual_seed(0)
    predictor = CoMTPPredictor.from_config(TINY, others_future=lambda scene: None)
    samples = _List(fixture_samples[::8])
    batched = evaluate_model(predictor, samples, others="none", batch_size=4, progress=False)
    for protocol in ("devkit-windows", "comtp-paper"):
        one = evaluate_predictor(predictor, samples, protocol)
        for name in ("minADE", "minFDE", "MR", "count"):
            assert batched[protocol][name] == pytest.approx(one[name], rel=1e-4, abs=1e-5), (protocol, name)


def test_batched_v2x_seq_evaluation_matches_the_per_scene_predictor(tmp_path):
    """The V2X-Seq benchmark on the two real example scenes: evaluate_model's batched pass (one sample
    per scene, 5 Hz interpolated to 10 Hz) gives what evaluate_predictor gives, scene by scene."""
    from predictors.data import SampleSet
    from predictors.metrics import V2XSeqSamples

    torch.manual_seed(0)
    predictor = CoMTPPredictor.from_config(TINY, others_future=lambda scene: None)
    data = SampleSet("tests/fixtures/v2x_seq_example", ("train", "val"), cache_dir=tmp_path)
    batched = evaluate_model(predictor, data, protocols=("v2x-seq", "devkit-windows"), others="none", batch_size=4,
                             progress=False)
    assert list(batched) == ["v2x-seq", "devkit-windows"]
    bench = batched["v2x-seq"]
    assert bench["samples"] == bench["scenes"] == bench["scenes_scored"] == bench["count"] == 2
    assert batched["devkit-windows"]["samples"] == 40
    one = evaluate_predictor(predictor, data, "v2x-seq")
    for name in ("minADE", "minFDE", "MR", "count", "scenes"):
        assert bench[name] == pytest.approx(one[name], rel=1e-4, abs=1e-5), name
    only = evaluate_model(predictor, data.v2x_seq_samples(), protocols=("v2x-seq",), others="none", progress=False)
    assert only["v2x-seq"]["minFDE"] == pytest.approx(bench["minFDE"], rel=1e-6)
    with pytest.raises(ConfigError, match="sliding windows"):
        evaluate_model(predictor, data.v2x_seq_samples(), protocols=("devkit-windows",), progress=False)
    with pytest.raises(ConfigError, match="pass a predictors.data.SampleSet"):
        evaluate_model(predictor, _List([data[0]]), protocols=("v2x-seq",), progress=False)
    with pytest.raises(ConfigError, match="renamed 'devkit-windows'"):
        evaluate_model(predictor, data, protocols=("devkit",), progress=False)
    assert isinstance(data.v2x_seq_samples(), V2XSeqSamples)


def test_batch_inputs_take_an_others_future_source(fixture_samples):
    """A callable source feeds the future nodes; a model's predictions (INFRA_MODEL) keep the scored
    agents' own futures, ground truth drops them; an unknown name is refused."""
    from predictors.comtp.graph import FutureSource, ground_truth_future

    cfg = CoMTPConfig.small(hidden=32, num_heads=4, refine_channels=16)
    batch = [fixture_samples[i] for i in (3, 11)]
    counts = {}
    for source in (FutureSource.INFRA_MODEL, FutureSource.GROUND_TRUTH):
        graph, _ = batch_inputs(batch, cfg, others=lambda scene: ground_truth_future(scene, source=source),
                                targets="all")
        counts[source] = graph.x_future.shape[0]
    assert counts[FutureSource.GROUND_TRUTH] == 0  # every agent is scored: nothing left to show
    assert counts[FutureSource.INFRA_MODEL] == sum(int(s.scene.future_valid.any(1).sum()) - 1 for s in batch)
    with pytest.raises(ConfigError, match="others must be one of"):
        batch_inputs(batch, cfg, others="oracle")
