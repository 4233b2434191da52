"""The ``coplan data`` commands, run through ``coplan.cli.main`` as a user would."""
import json
import shutil
import subprocess
import sys
from pathlib import Path


from coplan.cli import main

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"


def test_inspect_json_summary(capsys):
    assert main(["data", "inspect", str(FIXTURE), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    train = out["splits"]["train"]
    assert out["layout"] == "data" and set(out["splits"]) == {"train", "val"}
    assert train["scenes"] == 3 and train["samples"] == 60 and train["corrupt_scenes"] == []
    assert train["agents_per_scene"]["vehicle"]["max"] >= 9
    # Every fixture target is occluded in the vehicle view during its history; fusion fills it.
    assert train["target_history_incomplete_vehicle_pct"] == 100.0
    assert train["target_history_recovered_by_fusion_pct"] == 100.0
    m = out["maps"]["yizhuang_hdmap1.json"]
    assert m["lanes"] == 34 and m["stop_lines"] == 4 and m["crosswalks"] == 4 and m["junctions"] == 1


def test_inspect_text_names_corrupt_scenes(tmp_path, capsys):
    root = tmp_path / "tfd"
    shutil.copytree(FIXTURE, root)
    csv = root / "cooperative-vehicle-infrastructure/vehicle-trajectories/val/data/10004.csv"
    csv.write_text(csv.read_text().replace(",AV,", ",OTHERS,"))
    assert main(["data", "inspect", str(root), "--split", "val"]) == 0
    out = capsys.readouterr().out
    assert "corrupt scenes: 1" in out and "10004: no_av" in out


def test_bad_csv_is_counted_and_strict_exits_2_naming_file_line_and_field(tmp_path, capsys):
    root = tmp_path / "tfd"
    shutil.copytree(FIXTURE, root)
    csv = root / "cooperative-vehicle-infrastructure/vehicle-trajectories/train/data/10002.csv"
    lines = csv.read_text().splitlines()
    cells = lines[5].split(",")
    cells[6] = "nan"  # the x column
    lines[5] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    assert main(["data", "inspect", str(root), "--split", "train", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "3 scenes (2 read, 1 bad), 40 samples" in out
    assert "bad scene 10002: DataFormatError:" in out and "10002.csv, line 6, field 'x'" in out
    assert main(["data", "inspect", str(root), "--split", "train", "--strict", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "10002.csv" in err and "line 6" in err and "'x'" in err


def test_missing_layout_exits_2(tmp_path, capsys):
    assert main(["data", "inspect", str(tmp_path)]) == 2
    assert "cooperative-vehicle-infrastructure" in capsys.readouterr().err


def test_preprocess_command_reports_counts(tmp_path, capsys):
    code = main(["data", "preprocess", str(FIXTURE), "--split", "train", "--workers", "1",
                 "--cache", str(tmp_path / "cache"), "--no-progress", "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["scenes"] == 3 and report["built"] == 3 and report["samples"] == 60
    assert sorted(p.name for p in (tmp_path / "cache" / "train").iterdir()) == ["10001.pkl", "10002.pkl", "10003.pkl"]


def test_console_script_runs_as_a_module():
    proc = subprocess.run([sys.executable, "-m", "coplan", "data", "inspect", str(FIXTURE), "--split", "val"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "[val] 1 scenes (1 read, 0 bad), 20 samples" in proc.stdout


def test_demo_with_constant_velocity_prints_the_table_and_writes_the_png(tmp_path, capsys):
    from PIL import Image
    import numpy as np

    out = tmp_path / "demo.png"
    assert main(["demo", "--predictor", "cv", "--out", str(out), "--top", "3"]) == 0
    text = capsys.readouterr().out
    assert "scene 000100@30" in text and "ConstantVelocity (6 modes)" in text
    assert "hidden from the vehicle 9" in text and "target 100001: hidden from the vehicle" in text
    lines = text.splitlines()
    head = next(i for i, line in enumerate(lines) if line.lstrip().startswith("rank"))
    for name in ("no_coll", "drivable", "red_light", "feasible", "progress", "ttc", "comfort", "centring", "total"):
        assert name in lines[head]
    rows = lines[head + 1:head + 5]
    ranks = [int(r[1:5]) for r in rows if r.strip() and r[1:5].strip().isdigit()]
    assert ranks[:3] == [1, 2, 3]
    assert sum(r.startswith("*") for r in lines[head + 1:head + 5]) == 1  # the chosen row is marked once
    assert "chosen candidate" in text and "refinement:" in text and "against the others' ground truth" in text
    with Image.open(out) as im:
        assert im.size[0] > 1000 and im.size[1] > 500
        pixels = np.asarray(im.convert("L"), dtype=float)
    assert pixels.std() > 10.0  # a picture, not a blank canvas
