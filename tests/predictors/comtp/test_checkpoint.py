"""Checkpoints: round trip, and clear errors for another version, config or set of weights."""
import dataclasses

import pytest
import torch

from predictors.comtp import CoMTPConfig, CoMTPModel
from predictors.comtp.checkpoint import (FORMAT_VERSION, CheckpointError, load_model, load_pretrained,
                                         pretrained_path, read_checkpoint, save_checkpoint)

TINY = CoMTPConfig.small(hidden=16, num_heads=2, num_layers=1, refine_channels=8)


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    model = CoMTPModel(TINY)
    return model, save_checkpoint(tmp_path / "m.pt", model, meta={"note": "test", "value": 1.5})


def _rewrite(path, config=None, **changes):
    """Edit a saved checkpoint in place: top-level fields, and ``config`` entries (without re-fingerprinting)."""
    blob = torch.load(path, weights_only=True)
    blob.update(changes)
    blob["config"].update(config or {})
    torch.save(blob, path)


def test_round_trip_gives_the_same_weights_and_meta(saved, fixture_samples):
    model, path = saved
    loaded, blob = load_model(path)
    assert blob["meta"] == {"note": "test", "value": 1.5} and loaded.config == TINY
    for (k, v), w in zip(model.state_dict().items(), loaded.state_dict().values()):
        torch.testing.assert_close(v, w, msg=k)
    predictor = load_pretrained(path=path, others_future=lambda scene: None)
    pred = predictor.predict(fixture_samples[0].scene)
    assert pred.trajectories.shape[1:] == (6, 25, 2)


def test_another_format_version_is_refused(saved):
    _, path = saved
    _rewrite(path, format_version=FORMAT_VERSION + 1)
    with pytest.raises(CheckpointError, match="format_version"):
        load_model(path)


def test_an_edited_config_fails_the_fingerprint(saved):
    _, path = saved
    _rewrite(path, config={"hidden": 24})
    with pytest.raises(CheckpointError, match="fingerprint"):
        read_checkpoint(path)


def test_config_from_another_code_version_is_named(saved):
    _, path = saved
    _rewrite(path, config={"no_such_field": 1})
    with pytest.raises(CheckpointError, match="no_such_field"):
        read_checkpoint(path)


def test_weights_that_do_not_fit_are_named(saved, tmp_path):
    model, path = saved
    other = CoMTPModel(CoMTPConfig.variant("vehicle_only", base=TINY))
    blob = torch.load(path, weights_only=True)
    blob["state_dict"] = other.state_dict()
    torch.save(blob, path)
    with pytest.raises(CheckpointError, match="does not fit"):
        load_model(path)


def test_expected_config_mismatch_names_the_fields(saved):
    _, path = saved
    with pytest.raises(CheckpointError, match="hidden"):
        load_model(path, expect=dataclasses.replace(TINY, hidden=32, num_heads=2))


def test_missing_or_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model(tmp_path / "absent.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_model(junk)
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="'format'"):
        load_model(tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="no pretrained"):
        pretrained_path("huge")


def test_the_shipped_checkpoint_loads_and_carries_its_report(fixture_samples):
    path = pretrained_path("small")
    assert path.stat().st_size <= 20 * 2 ** 20
    predictor = load_pretrained()
    meta = predictor.checkpoint["meta"]
    assert predictor.config == CoMTPConfig.small()
    for key in ("train_config", "data", "data_seeds", "eval"):
        assert key in meta, key
    assert "training" not in predictor.checkpoint  # shipped without optimiser state
    scene = fixture_samples[3].scene
    plans = fixture_samples[3].ego_plan.states[None].repeat(3, 0)
    pred = predictor.predict(scene, plans)
    assert pred.trajectories.shape[:1] == (3,) and torch.isfinite(torch.from_numpy(pred.trajectories)).all()


def test_the_shipped_infrastructure_model_feeds_the_full_model(fixture_samples):
    from predictors.base import predicted_agents
    from predictors.comtp.predictor import InfraModelSource

    infra = load_pretrained("infra_only")
    # trained when the small preset read the plan in every decoder layer: a variant without the plan
    # never reads those two fields
    assert infra.config == CoMTPConfig.variant("infra_only", plan_fusion="decoder", plan_patch=1)
    assert "eval" in infra.checkpoint["meta"]
    scene = fixture_samples[3].scene
    source = InfraModelSource(infra)
    fut = source(scene)
    rows = predicted_agents(scene)
    assert fut is not None and len(fut.prediction.agent_ids) == int((scene.infra_partner[rows] >= 0).sum())
    full = load_pretrained(others_future=source)
    pred = full.predict(scene)
    assert pred.trajectories.shape == (len(rows), 6, 25, 2) and torch.isfinite(torch.from_numpy(pred.trajectories)).all()
    with pytest.raises(CheckpointError, match="no pretrained Co-MTP named 'paper'"):
        pretrained_path("paper")
