"""``coplan train`` and ``coplan evaluate`` end to end on the hand-made fixture."""
import json

import pytest

from coplan.cli import main

FIXTURE = "tests/fixtures/tfd_mini"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    code = main(["train", "--data", FIXTURE, "--out", str(out), "--cache", str(out.parent / "cache"), "--epochs", "1", "--batch-size", "8",
                 "--warmup-steps", "2", "--val-samples", "16", "--threads", "1", "--no-progress"])
    assert code == 0
    return out


def test_train_writes_a_loadable_run(run, capsys):
    assert (run / "last.pt").is_file() and (run / "best.pt").is_file()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["val_samples"] == 16


def test_evaluate_prints_both_protocols_per_type(run, capsys, tmp_path):
    code = main(["evaluate", "--ckpt", str(run / "last.pt"), "--data", FIXTURE, "--split", "val",
                 "--cache", str(tmp_path / "cache"),
                 "--json", str(tmp_path / "r.json"), "--no-progress"])
    assert code == 0
    text = capsys.readouterr().out
    assert "[devkit-windows]" in text and "[comtp-paper]" in text and "VEHICLE" in text
    report = json.loads((tmp_path / "r.json").read_text())
    windows = report["devkit-windows"]
    assert windows["samples"] == 20  # the fixture's one val fragment x 20 current frames
    assert windows["count"] + windows["skipped"] == 20  # one TARGET_AGENT per sample, scored or without future


def test_evaluate_constant_velocity_and_bad_checkpoint(run, capsys, tmp_path):
    assert main(["evaluate", "--ckpt", "cv", "--data", FIXTURE, "--protocol", "devkit-windows", "--cache",
                 str(tmp_path / "c"), "--no-progress"]) == 0
    assert "constant velocity" in capsys.readouterr().out
    bad = tmp_path / "bad.pt"
    bad.write_text("nope")
    assert main(["evaluate", "--ckpt", str(bad), "--data", FIXTURE, "--cache", str(tmp_path / "c"),
                 "--no-progress"]) == 2
    assert "not a readable Co-MTP checkpoint" in capsys.readouterr().err


def test_evaluate_with_an_infrastructure_model_as_the_others_future(run, capsys, tmp_path):
    """--others-future infra_model: an infrastructure-only checkpoint predicts the others; a checkpoint
    of another variant is refused by name."""
    infra = tmp_path / "infra"
    assert main(["train", "--data", FIXTURE, "--out", str(infra), "--cache", str(tmp_path / "c"), "--variant",
                 "infra_only", "--epochs", "1", "--batch-size", "8", "--max-steps", "2", "--warmup-steps", "1",
                 "--val-samples", "8", "--threads", "1", "--no-progress"]) == 0
    capsys.readouterr()
    args = ["evaluate", "--ckpt", str(run / "last.pt"), "--data", FIXTURE, "--split", "val", "--protocol",
            "comtp-paper", "--cache", str(tmp_path / "c"), "--others-future", "infra_model", "--no-progress"]
    assert main(args + ["--infra-ckpt", str(infra / "last.pt"), "--json", str(tmp_path / "r.json")]) == 0
    assert "others' future: infra_model" in capsys.readouterr().out
    assert json.loads((tmp_path / "r.json").read_text())["comtp-paper"]["count"] > 0
    assert main(args + ["--infra-ckpt", str(run / "last.pt")]) == 2
    assert "expected 'infra_only'" in capsys.readouterr().err


EXAMPLE = "tests/fixtures/v2x_seq_example"  # the 2 real scenes of the official V2X-Seq example split


@pytest.mark.parametrize("ckpt", ["cv", "pretrained"])
def test_evaluate_the_v2x_seq_benchmark_on_the_real_example_scenes(ckpt, capsys, tmp_path):
    code = main(["evaluate", "--ckpt", ckpt, "--data", EXAMPLE, "--split", "all", "--protocol", "all", "--cache",
                 str(tmp_path / "c"), "--json", str(tmp_path / "r.json"), "--no-progress"])
    assert code == 0
    text = capsys.readouterr().out
    assert "40 train+val samples (2 scenes)" in text and "[v2x-seq]" in text
    assert "scenes 2: scored 2, not scored 0" in text
    report = json.loads((tmp_path / "r.json").read_text())
    assert list(report) == ["devkit-windows", "comtp-paper", "v2x-seq"]
    bench = report["v2x-seq"]
    assert bench["samples"] == bench["scenes"] == bench["count"] == 2 and bench["not_scored"] == {}
    assert report["devkit-windows"]["samples"] == 40
    assert main(["evaluate", "--ckpt", ckpt, "--data", EXAMPLE, "--split", "train", "--split", "val", "--protocol",
                 "v2x-seq", "--cache", str(tmp_path / "c"), "--no-progress"]) == 0
    assert "[v2x-seq]" in capsys.readouterr().out


def test_evaluate_refuses_the_old_protocol_name(capsys, tmp_path):
    assert main(["evaluate", "--ckpt", "cv", "--data", EXAMPLE, "--protocol", "devkit", "--cache", str(tmp_path),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "renamed 'devkit-windows'" in err and "v2x-seq" in err and "all" in err


def test_train_refuses_an_unknown_variant(tmp_path, capsys):
    assert main(["train", "--data", FIXTURE, "--out", str(tmp_path), "--variant", "nope", "--cache", str(tmp_path),
                 "--no-progress"]) == 2
    assert "unknown Co-MTP variant" in capsys.readouterr().err
