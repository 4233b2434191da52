"""coplan.api.benchmark: the closed-loop rows, fresh state per episode, confidence intervals, the tables, the CLI."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from coplan.api.benchmark import (CLOSED_LOOP_ROWS, README_BEGIN, README_END, TIMING_KEY, Unconditioned,
                              closed_loop_planner, deterministic_record, markdown_tables, plan_config_for,
                              run_closed_loop_benchmark, update_readme)
from coplan.data import TFDDataset, build_samples, segment_map
from coplan.errors import ConfigError
from coplan.api import PlanConfig
from planners.closed_loop_metrics import CI_COLUMNS
from predictors.baselines import ConstantVelocity
from predictors.oracle import GroundTruthFuture

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    return tmp_path_factory.mktemp("nets")


def _closed_loop(duration: float):
    from coplan.sim.closed_loop import ClosedLoopConfig

    return ClosedLoopConfig(duration=duration)


def test_rows_define_their_scenes_and_predictors():
    cv = ConstantVelocity(num_modes=2)
    a, b, c, d, e, o = (closed_loop_planner(r, cv) for r in "abcdeo")
    assert (a.use_infrastructure, a.intentions, a.looks_ahead) == (True, False, False)
    assert (b.use_infrastructure, b.intentions, type(b.planner.predictor)) == (False, False, Unconditioned)
    assert (c.use_infrastructure, c.intentions, type(c.planner.predictor)) == (True, False, Unconditioned)
    assert (d.use_infrastructure, d.intentions, d.planner.predictor) == (True, True, cv)
    assert (o.ground_truth_future, o.intentions, type(o.planner.predictor)) == (True, False, GroundTruthFuture)
    assert e.planner is None and set(CLOSED_LOOP_ROWS) == set("abcdeo")
    assert closed_loop_planner("a").planner is not closed_loop_planner("a").planner  # built anew each time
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


def test_safety_settings_pass_through_to_the_plan_config():
    base = PlanConfig()
    assert plan_config_for(base, "default") is base
    with pytest.raises(ConfigError, match="safety"):
        plan_config_for(base, "sometimes")
    if "safety" in {f.name for f in dataclasses.fields(PlanConfig)}:
        assert plan_config_for(base, "on").safety.enabled and not plan_config_for(base, "off").safety.enabled
    else:  # a build without the safety layer cannot run the two row sets
        with pytest.raises(ConfigError, match="no safety layer"):
            plan_config_for(base, "on")


def test_benchmark_argument_errors():
    with pytest.raises(ConfigError, match="delays"):
        run_closed_loop_benchmark(1, 0, rows=("a",), delays=(-1.0,))
    with pytest.raises(ConfigError, match="ckpts"):
        run_closed_loop_benchmark(1, 0, rows=("a",), ckpts={"a": "x.pt"})
    with pytest.raises(ConfigError, match="workers"):
        run_closed_loop_benchmark(1, 0, rows=("a",), workers=0)
    with pytest.raises(ConfigError, match="deadline"):
        run_closed_loop_benchmark(1, 0, rows=("a",), plan_config=PlanConfig(deadline_ms=100.0))
    with pytest.raises(ConfigError, match="safety"):
        run_closed_loop_benchmark(1, 0, rows=("a",), safety=("default", "default"))


def test_the_json_holds_a_confidence_interval_for_every_rate(nets):
    pytest.importorskip("libsumo")
    bench = run_closed_loop_benchmark(2, 3, rows=("a", "e"), delays=(0.0,), closed_loop=_closed_loop(2.0),
                                      categories=("free_run", "hard_braking_lead"), nets_dir=nets)
    blob = json.loads(json.dumps(bench.as_json()))
    keys = {(s["row"], s["safety"], s["delay"], s["category"]) for s in blob["summary"]}
    assert keys == {(r, sf, 0.0, c) for r, sf in (("a", "default"), ("e", "-"))
                    for c in ("all", "free_run", "hard_braking_lead")}
    for s in blob["summary"]:
        for c in CI_COLUMNS:
            lo, hi = s[f"{c}_ci"]
            assert lo <= s[c] <= hi, (s["row"], s["category"], c)
    assert len(blob["episodes"]) == 4 and all(x["status"] != "error" for x in blob["episodes"])
    assert {x["category"] for x in blob["episodes"]} == {"free_run", "hard_braking_lead"}


def test_an_episode_does_not_depend_on_the_episodes_run_before_it(nets):
    """Scenario 1 is the same left turn whatever category scenario 0 has (its seed and draws come from
    (seed, 1)); run after different episodes in the same process it gives the same record. (Without
    ``reset_refiners`` per episode it does not: OSQP's carried-over duals and adapted step size
    change the refined plans a little, and the closed loop amplifies it, to 1 cm of progress here.)"""
    pytest.importorskip("libsumo")
    runs = [run_closed_loop_benchmark(2, 2, rows=("a",), delays=(0.0,), closed_loop=_closed_loop(6.0),
                                      categories=(first, "occluded_left_turn"), nets_dir=nets).records
            for first in ("hard_braking_lead", "occluded_pedestrian")]
    assert [r[0]["category"] for r in runs] == ["hard_braking_lead", "occluded_pedestrian"]
    assert runs[0][1]["metrics"]["progress"] > 5.0 and runs[0][1]["plan_calls"] >= 8
    assert deterministic_record(runs[0][1]) == deterministic_record(runs[1][1])


def test_the_same_seed_with_one_or_two_workers_gives_identical_episode_records(nets):
    pytest.importorskip("libsumo")
    kw = dict(rows=("a", "e"), delays=(0.0,), closed_loop=_closed_loop(6.0), nets_dir=nets,
              categories=("hard_braking_lead", "occluded_left_turn", "occluded_pedestrian"))
    one = run_closed_loop_benchmark(3, 2, workers=1, **kw).records
    two = run_closed_loop_benchmark(3, 2, workers=2, **kw).records
    assert len(one) == len(two) == 6
    assert [deterministic_record(x) for x in one] == [deterministic_record(x) for x in two]
    assert all(TIMING_KEY in x and "ego_track_sha1" in x for x in one)


def test_tables_come_from_the_json_and_go_into_the_readme(tmp_path):
    row = {c: 0.5 for c in ("success", "at_fault_collision", "collision", "off_road", "froze", "red_light",
                            "progress", "mean_jerk", "max_jerk", "min_ttc", "plan_ms_p50", "plan_ms_p95", "failed",
                            "wall_s_per_episode")}
    row.update(episodes=4, errors=0, **{f"{c}_ci": [0.25, 0.75] for c in CI_COLUMNS})
    blob = {"summary": [dict(row, row="a", safety="off", delay=0.5, category="all"),
                        dict(row, row="a", safety="off", delay=0.5, category="free_run")],
            "config": {"rows_legend": {"a": "constant velocity"}, "category_legend": {"free_run": "the control"}},
            "episodes": []}
    table = markdown_tables(blob)
    assert "| a | off | 0.5 | 4 | 0.5 [0.25, 0.75] |" in table
    assert "| free_run | a | off | 0.5 | 4 | 0.5 [0.25, 0.75] |" in table
    assert "- a: constant velocity" in table and "- free_run: the control" in table
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{README_BEGIN}\nold table\n{README_END}\nrest\n")
    update_readme(readme, table)
    text = readme.read_text()
    assert "old table" not in text and table in text and text.startswith("intro") and text.endswith("rest\n")
    readme.write_text("no markers\n")
    with pytest.raises(ConfigError, match="markers"):
        update_readme(readme, table)


def test_a_tiny_closed_loop_run_through_the_cli(tmp_path, capsys):
    pytest.importorskip("libsumo")
    from coplan.cli import main

    code = main(["benchmark", "closed-loop", "--scenarios", "1", "--rows", "a,e", "--delays", "0,0.5",
                 "--duration", "2", "--categories", "free_run", "--out", str(tmp_path), "--nets",
                 str(tmp_path / "nets"), "--render", str(tmp_path / "gifs"), "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    for row, safety, delay in (("a", "default", "0"), ("a", "default", "0.5"), ("e", "-", "0"), ("e", "-", "0.5")):
        assert f"| {row} | {safety} | {delay} | 1 |" in out
    assert "mean seconds per episode" in out
    blob = json.loads((tmp_path / "closed_loop.json").read_text())
    assert len(blob["episodes"]) == 4 and len(blob["summary"]) == 8  # 4 (row, delay) x (all, free_run)
    a = next(x for x in blob["episodes"] if x["row"] == "a")
    assert a["status"] in ("goal", "timeout", "failed") and len(a[TIMING_KEY]["plan_calls_s"]) >= 1
    assert a["scenario"]["seed"] >= 10_000 and set(a["metrics"]) >= {"success", "at_fault_collision", "froze"}
    gif = tmp_path / "gifs" / "free_run.gif"
    assert gif.is_file() and gif.read_bytes()[:3] == b"GIF"
    readme = tmp_path / "README.md"
    readme.write_text(f"{README_BEGIN}\n{README_END}\n")
    assert main(["benchmark", "closed-loop", "--from-json", str(tmp_path / "closed_loop.json"), "--readme",
                 str(readme)]) == 0
    assert "| e | - | 0.5 | 1 |" in readme.read_text()
    assert main(["benchmark", "closed-loop", "--scenarios", "1", "--rows", "z", "--out", str(tmp_path)]) == 2
    assert main(["benchmark", "closed-loop", "--out", str(tmp_path)]) == 2  # neither --scenarios nor --from-json
