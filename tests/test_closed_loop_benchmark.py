"""The closed-loop benchmark: row definitions (coplan.benchmark) and a tiny run through the CLI."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from coplan.benchmark import CLOSED_LOOP_ROWS, Unconditioned, closed_loop_planner, run_closed_loop_benchmark
from coplan.data import TFDDataset, build_samples, segment_map
from coplan.errors import ConfigError
from predictors.baselines import ConstantVelocity

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "tfd_mini"


def test_rows_define_their_scenes_and_predictors():
    cv = ConstantVelocity(num_modes=2)
    a, b, c, d, e = (closed_loop_planner(r, cv) for r in "abcde")
    assert (a.use_infrastructure, a.intentions) == (True, False)
    assert (b.use_infrastructure, b.intentions, type(b.planner.predictor)) == (False, False, Unconditioned)
    assert (c.use_infrastructure, c.intentions, type(c.planner.predictor)) == (True, False, Unconditioned)
    assert (d.use_infrastructure, d.intentions, d.planner.predictor) == (True, True, cv)
    assert e.planner is None and set(CLOSED_LOOP_ROWS) == set("abcde")
    with pytest.raises(ConfigError, match="needs a Co-MTP predictor"):
        closed_loop_planner("d")
    with pytest.raises(ConfigError, match="row"):
        closed_loop_planner("f")


def test_unconditioned_broadcasts_one_prediction_to_every_candidate():
    ds = TFDDataset(FIXTURE)
    fragment = ds.load("10001", "train")
    scene = build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id))).sample(10).scene
    cv = ConstantVelocity(num_modes=2)
    plans = np.zeros((3, 25, 6))
    out = Unconditioned(cv).predict(scene, plans)
    once = cv.predict(scene)
    assert out.batch_shape == (3,)
    for k in range(3):
        np.testing.assert_array_equal(out.trajectories[k], once.trajectories)


def test_a_tiny_closed_loop_run_gives_a_row_per_driver_and_delay(tmp_path, capsys):
    pytest.importorskip("libsumo")
    from coplan.cli import main

    code = main(["benchmark", "closed-loop", "--scenarios", "1", "--rows", "a,e", "--delays", "0,0.5",
                 "--duration", "2", "--out", str(tmp_path), "--nets", str(tmp_path / "nets"), "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    for row, delay in (("a", "0"), ("a", "0.5"), ("e", "0"), ("e", "0.5")):
        assert f"| {row} | {delay} | 1 |" in out
    blob = json.loads((tmp_path / "closed_loop.json").read_text())
    assert len(blob["episodes"]) == 4 and len(blob["summary"]) == 4
    a = next(x for x in blob["episodes"] if x["row"] == "a")
    assert a["status"] in ("goal", "timeout", "failed") and len(a["plan_s"]) >= 1
    assert a["scenario"]["seed"] >= 10_000 and set(a["metrics"]) >= {"success", "at_fault_collision", "min_ttc"}
    assert main(["benchmark", "closed-loop", "--scenarios", "1", "--rows", "z", "--out", str(tmp_path)]) == 2


def test_benchmark_argument_errors():
    with pytest.raises(ConfigError, match="delays"):
        run_closed_loop_benchmark(1, 0, rows=("a",), delays=(-1.0,))
    with pytest.raises(ConfigError, match="ckpts"):
        run_closed_loop_benchmark(1, 0, rows=("a",), ckpts={"a": "x.pt"})
    with pytest.raises(ConfigError, match="workers"):
        run_closed_loop_benchmark(1, 0, rows=("a",), workers=0)
