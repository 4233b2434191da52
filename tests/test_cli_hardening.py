"""The CLI as a new user meets it (issue 15): errors that say what exists, inputs checked before
the long work, progress and a one-line summary."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from coplan.cli import main, simulate_scenes_per_run

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "tfd_mini"


def test_render_of_an_unknown_scene_names_the_ids_that_exist(capsys, tmp_path):
    assert main(["render", str(FIXTURE), "nope", "--out", str(tmp_path / "x.gif")]) == 2
    err = capsys.readouterr().err
    assert "no scene 'nope'" in err and "train: 3 scene(s) (10001, 10002, 10003)" in err
    assert "val: 1 scene(s) (10004)" in err
    assert main(["render", str(FIXTURE), "10004", "--split", "train", "--out", str(tmp_path / "x.gif")]) == 2
    assert "split train" in capsys.readouterr().err
    assert not (tmp_path / "x.gif").exists()


def test_render_shows_progress_and_a_summary(capsys, tmp_path):
    out = tmp_path / "r.gif"
    assert main(["render", str(FIXTURE), "10004", "--out", str(out), "--stride", "25"]) == 0
    captured = capsys.readouterr()
    assert "render 10004" in captured.err and "4/4" in captured.err  # the tqdm bar over the GIF frames
    assert f"wrote {out}: scene 10004 (val), 776 vehicle and 800 infrastructure rows, in" in captured.out


def test_inspect_ends_with_a_one_line_summary(capsys):
    assert main(["data", "inspect", str(FIXTURE), "--split", "val", "--no-progress"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("inspected 1 scenes (0 bad, 0 corrupt) -> 20 samples in ")


@pytest.fixture()
def train_only(tmp_path) -> Path:
    root = tmp_path / "tfd"
    shutil.copytree(FIXTURE, root)
    for view in ("vehicle", "infrastructure", "cooperative"):
        shutil.rmtree(root / "cooperative-vehicle-infrastructure" / f"{view}-trajectories" / "val", ignore_errors=True)
    shutil.rmtree(root / "cooperative-vehicle-infrastructure" / "traffic-light" / "val")
    return root


def test_evaluate_names_the_splits_that_exist_before_preprocessing(train_only, capsys):
    assert main(["evaluate", "--ckpt", "cv", "--data", str(train_only), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"--data {train_only}: no val split; it has train (choose with --split train" in err
    assert not (train_only / ".coplan-cache").exists()  # nothing was preprocessed


def test_evaluate_loads_the_checkpoint_before_preprocessing(tmp_path, capsys):
    root = tmp_path / "tfd"
    shutil.copytree(FIXTURE, root)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["evaluate", "--ckpt", str(bad), "--data", str(root), "--no-progress"]) == 2
    assert "bad.pt" in capsys.readouterr().err
    assert not (root / ".coplan-cache").exists()
    assert main(["evaluate", "--ckpt", str(tmp_path / "missing.pt"), "--data", str(root), "--no-progress"]) == 2
    assert "missing.pt" in capsys.readouterr().err and not (root / ".coplan-cache").exists()


@pytest.mark.parametrize("scenes, per_run", [(1, 1), (4, 1), (5, 1), (10, 2), (24, 4), (59, 11), (60, 12), (200, 12)])
def test_simulate_chooses_runs_so_that_a_val_split_exists(scenes, per_run):
    from coplan.sim.dataset import _split_of

    assert simulate_scenes_per_run(scenes, 12, 0.2) == per_run
    runs = -(-scenes // per_run)
    splits = {_split_of(r, runs, 0.2) for r in range(runs)}
    assert splits == ({"train", "val"} if scenes >= 5 else {"train"})


@pytest.mark.slow
def test_simulate_small_dataset_has_train_and_val_and_evaluate_runs(tmp_path, capsys):
    pytest.importorskip("libsumo")
    out = tmp_path / "sim"
    assert main(["simulate", "--scenes", "5", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "train 4" in text and "val 1" in text
    assert main(["evaluate", "--ckpt", "cv", "--data", str(out), "--no-progress"]) == 0


def test_demo_picture_axes_are_relative_to_the_ego_and_the_legend_names_everything():
    import coplan
    from coplan.resources import demo_scene
    from coplan.viz import GIDS, artists_by_gid, plot_plan_panels
    from predictors import ConstantVelocity

    scene = demo_scene()
    result = coplan.plan(scene, ConstantVelocity(num_modes=3))
    fig = plot_plan_panels(scene, result)
    ego = scene.fused.xy[scene.ego_index, -1]
    fig.canvas.draw()
    for ax in fig.axes[:2]:
        for axis, o in ((ax.xaxis, ego[0]), (ax.yaxis, ego[1])):
            ticks = axis.get_majorticklocs()
            labels = [t.get_text() for t in axis.get_majorticklabels()]
            assert [int(v) for v in labels] == [round(v - o) for v in ticks]
            assert max(abs(int(v)) for v in labels) <= 60 and 0 in [int(v) for v in labels]
        assert "relative to the ego [m]" in ax.get_xlabel() and "relative to the ego [m]" in ax.get_ylabel()
        names = {t.get_text().split(" (")[0] for t in ax.get_legend().get_texts()}
        drawn = {g for g, artists in artists_by_gid(ax).items() if artists}
        expected = {"vehicle_box": "vehicle view", "infra_box": "infrastructure view", "agent_box": "agents",
                    "hidden_box": "hidden from the vehicle", "ego_box": "ego", "history": "history",
                    "candidate": "candidates", "chosen": "chosen candidate", "plan": "refined plan",
                    "target": "target agent"}
        assert set(expected) | {"prediction"} == set(GIDS)
        for gid in drawn - {"prediction"}:
            assert expected[gid] in names, (gid, names)
        if "prediction" in drawn:
            assert names & {"predictions of hidden agents", "predictions"}
        assert {"lane boundary", "lane centre line", "stop line", "crosswalk"} <= names
    import matplotlib.pyplot as plt

    plt.close(fig)
    assert np.isfinite(result.total).all()


def test_demo_shows_its_stages_and_ends_with_a_summary(capsys, tmp_path):
    out = tmp_path / "demo.png"
    assert main(["demo", "--predictor", "cv", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "demo" in captured.err and "4/4" in captured.err and "plan" in captured.err
    assert captured.out.strip().splitlines()[-1].startswith(f"wrote {out} (load + plan ")
    assert out.stat().st_size > 10_000
