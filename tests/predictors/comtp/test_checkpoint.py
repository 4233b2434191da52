"""Checkpoints: round trip, and clear errors for another version, config, set of weights, weights checksum or dtype."""
import dataclasses
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from predictors.comtp import CoMTPConfig, CoMTPModel
from predictors.comtp.checkpoint import (FORMAT_VERSION, PRETRAINED, CheckpointError, CheckpointWarning, load_model,
                                         load_pretrained, pretrained_path, read_checkpoint, save_checkpoint,
                                         stamp_checkpoint, weights_checksum)

ROOT = Path(__file__).resolve().parents[3]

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
    blob["weights_sha256"] = weights_checksum(blob["state_dict"])  # a consistent file of another model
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


# ---------------------------------------------------------------------- weights integrity (issue 15)
def _largest_weight(path):
    blob = torch.load(path, weights_only=True)
    name = max(blob["state_dict"], key=lambda k: blob["state_dict"][k].numel())
    return name, blob["state_dict"][name]


def test_saved_checkpoints_carry_the_checksum_of_their_weights(saved):
    model, path = saved
    blob = torch.load(path, weights_only=True)
    assert blob["weights_sha256"] == weights_checksum(model.state_dict())
    # the checksum does not depend on the dict's order, and changes with any weight
    reordered = dict(reversed(list(model.state_dict().items())))
    assert weights_checksum(reordered) == blob["weights_sha256"]
    name, weight = _largest_weight(path)
    changed = dict(model.state_dict(), **{name: weight.clone().index_put_((torch.tensor([0]),), weight[0] * 1.0001)})
    assert weights_checksum(changed) != blob["weights_sha256"]


def test_a_bit_flipped_weight_in_the_file_fails_the_checksum(saved):
    _, path = saved
    name, weight = _largest_weight(path)
    raw = bytearray(path.read_bytes())
    at = bytes(raw).find(weight.contiguous().view(torch.uint8).numpy().tobytes())
    assert at >= 0  # torch stores tensor data uncompressed in its zip archive
    raw[at + weight.numel() * 2 + 1] ^= 0x08  # one bit of one float32 in the middle of the tensor
    path.write_bytes(bytes(raw))
    blob = torch.load(path, weights_only=True)  # the file still reads: only the checksum can tell
    assert not torch.equal(blob["state_dict"][name], weight)
    with pytest.raises(CheckpointError, match=rf"{path.name}: field 'weights_sha256' .* changed or corrupted"):
        load_model(path)


@pytest.mark.parametrize("dtype", [torch.int64, torch.float16, torch.float64])
def test_weights_of_another_dtype_are_refused_not_cast(saved, dtype):
    _, path = saved
    name, weight = _largest_weight(path)
    blob = torch.load(path, weights_only=True)
    blob["state_dict"][name] = weight.to(dtype)
    blob["weights_sha256"] = weights_checksum(blob["state_dict"])  # consistent: only the dtype is wrong
    torch.save(blob, path)
    with pytest.raises(CheckpointError, match=rf"tensor '{name}' is {dtype} but CoMTPModel has torch.float32"):
        load_model(path)


def test_a_checkpoint_without_checksum_warns_and_the_stamp_adds_it(saved):
    model, path = saved
    blob = torch.load(path, weights_only=True)
    del blob["weights_sha256"]
    torch.save(blob, path)
    with pytest.warns(CheckpointWarning, match="no 'weights_sha256' checksum.*bench/stamp_checkpoint.py"):
        load_model(path)
    assert stamp_checkpoint(path) is True
    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointWarning)
        loaded, blob2 = load_model(path)
    assert blob2["weights_sha256"] == weights_checksum(model.state_dict()) and blob2["meta"] == blob["meta"]
    assert stamp_checkpoint(path) is False  # already stamped: verified, left as it is


def test_the_stamp_refuses_a_corrupt_checkpoint_and_leaves_it(saved):
    _, path = saved
    blob = torch.load(path, weights_only=True)
    del blob["weights_sha256"]
    blob["config"]["hidden"] = 24  # fails the fingerprint: the stamp must not vouch for it
    torch.save(blob, path)
    before = path.read_bytes()
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "stamp_checkpoint.py"), str(path)],
                          capture_output=True, text=True, cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": ""})
    assert done.returncode == 1 and "fingerprint" in done.stderr, done.stderr
    assert path.read_bytes() == before


@pytest.mark.parametrize("name", sorted(PRETRAINED))
def test_the_shipped_checkpoints_are_stamped(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointWarning)
        blob = read_checkpoint(pretrained_path(name))
    assert blob["weights_sha256"] == weights_checksum(blob["state_dict"])
