"""``--threads`` (torch intra-op threads, default 1) and ``--version`` of the ``coplan`` command."""
import argparse
import os
import subprocess
import sys

import pytest
import torch

import coplan
from coplan.cli import build_parser, main, set_threads
from coplan.errors import ConfigError
from predictors.comtp.training import TrainConfig

# Every leaf subcommand: does it run torch (and so take --threads)?
RUNS_TORCH = {"train": True, "evaluate": True, "demo": True, "benchmark closed-loop": True,
              "simulate": False, "render": False, "data inspect": False, "data preprocess": False}


@pytest.fixture
def clean_threads(monkeypatch):
    """OMP_NUM_THREADS / OMP_WAIT_POLICY unset for the test (restored after), and torch's thread count."""
    for name in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY"):
        monkeypatch.setenv(name, "x")  # makes monkeypatch restore the original value, set or not
        monkeypatch.delenv(name)
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def _leaf_parsers(parser, prefix=""):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix.strip(), parser
        return
    for name, sub in subs[0].choices.items():
        yield from _leaf_parsers(sub, f"{prefix} {name}")


def test_version_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"coplan {coplan.__version__}"


def test_every_torch_subcommand_takes_threads_default_1():
    leaves = dict(_leaf_parsers(build_parser()))
    assert set(leaves) == set(RUNS_TORCH), "a new subcommand: say in RUNS_TORCH whether it runs torch"
    for name, parser in leaves.items():
        threads = [a for a in parser._actions if "--threads" in a.option_strings]
        assert bool(threads) == RUNS_TORCH[name], name
        if threads:
            assert threads[0].default == 1, name
    args = build_parser().parse_args(["evaluate", "--data", "d", "--threads", "3"])
    assert args.threads == 3


def test_threads_below_1_are_refused(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["demo", "--threads", "0"])
    assert "--threads" in capsys.readouterr().err
    with pytest.raises(ConfigError):
        set_threads(0)


def test_set_threads_sets_torch_and_the_environment_of_child_processes(clean_threads):
    torch.set_num_threads(2)
    line = set_threads(1)
    assert torch.get_num_threads() == 1
    assert "threads 1" in line and "load average" in line
    child = subprocess.run([sys.executable, "-c", "import os; print(os.environ['OMP_NUM_THREADS'], "
                                                  "os.environ['OMP_WAIT_POLICY'])"],
                           capture_output=True, text=True, check=True)
    assert child.stdout.split() == ["1", "PASSIVE"]


def test_set_threads_keeps_variables_the_user_set(clean_threads, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    set_threads(1)
    assert torch.get_num_threads() == 1
    assert (os.environ["OMP_NUM_THREADS"], os.environ["OMP_WAIT_POLICY"]) == ("3", "ACTIVE")


def test_demo_runs_with_the_threads_asked(clean_threads, tmp_path):
    torch.set_num_threads(2)
    assert main(["demo", "--predictor", "cv", "--threads", "1", "--out", str(tmp_path / "d.png")]) == 0
    assert torch.get_num_threads() == 1 and os.environ["OMP_NUM_THREADS"] == "1"


def test_closed_loop_benchmark_passes_threads_to_its_workers(clean_threads, tmp_path, monkeypatch):
    import coplan.api.benchmark

    seen = {}

    from planners.closed_loop_metrics import SUMMARY_COLUMNS

    class Fake:  # the benchmark's result, one summary row: the CLI prints its table from the JSON
        records = []

        def as_json(self):
            row = {c: 0.0 for c in SUMMARY_COLUMNS}
            return {"config": {}, "episodes": [], "summary": [dict(row, row="e", safety="-", delay=0.0, category="all")]}

    def fake(*args, **kwargs):
        seen.update(kwargs)
        return Fake()

    monkeypatch.setattr(coplan.api.benchmark, "run_closed_loop_benchmark", fake)
    assert main(["benchmark", "closed-loop", "--scenarios", "1", "--threads", "2", "--out", str(tmp_path)]) == 0
    assert seen["torch_threads"] == 2 and torch.get_num_threads() == 2


def test_train_config_uses_one_thread_by_default():
    assert TrainConfig().threads == 1
    assert TrainConfig(threads=None).threads is None  # torch's default
    with pytest.raises(ConfigError):
        TrainConfig(threads=0)
