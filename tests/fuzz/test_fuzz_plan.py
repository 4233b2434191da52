"""Fuzzing that stays (issue 15): Co-MTP checkpoints and ``coplan.plan``'s arguments (hypothesis).

What may come out of a fuzzed input:
  * a result: a loaded model whose weights are the saved ones bit for bit (a corruption that
    missed the weights, e.g. a flipped bit in zip padding), or a ``PlanResult`` whose trajectory,
    scores and totals are finite and whose refined plan is the one a fresh solver gives (never a
    previous call's solution);
  * a ``CoplanError`` subclass whose message names the file (checkpoints) or is not empty;
  * a documented warning (a ``CoplanWarning`` subclass).
Nothing else: any other exception or warning fails the property.

The default run takes a short profile (~30 examples); the long one (>= 4,000 examples) is behind
``-m slow``:  ``python -m pytest tests/fuzz/test_fuzz_plan.py -m slow --hypothesis-show-statistics``.
"""
from __future__ import annotations

import collections
import dataclasses
import io
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
torch = pytest.importorskip("torch")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import coplan  # noqa: E402
from coplan.candidates import LatticeConfig  # noqa: E402
from coplan.errors import CoplanError, CoplanWarning  # noqa: E402
from coplan.types import AgentState, PlanResult  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "tfd_mini"
SHORT = settings(max_examples=15, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
LONG_CHECKPOINT = settings(SHORT, max_examples=1500, derandomize=False)
LONG_PLAN = settings(SHORT, max_examples=2600, derandomize=False)


OUTCOMES: collections.Counter = collections.Counter()  # (suite, outcome) -> examples; printed by the long runs


def _call(fn):
    """(value, exception, warnings) of ``fn()``; exceptions other than CoplanError propagate (a foreign one)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            value, error = fn(), None
        except CoplanError as exc:
            value, error = None, exc
    foreign = [w for w in caught if not issubclass(w.category, CoplanWarning)]
    assert not foreign, f"foreign warnings: {[(w.category.__name__, str(w.message)) for w in foreign]}"
    return value, error, caught


# ====================================================================== checkpoints
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """(bytes of a saved tiny Co-MTP checkpoint, its state dict)."""
    from predictors.comtp import CoMTPConfig, CoMTPModel
    from predictors.comtp.checkpoint import save_checkpoint

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = CoMTPModel(CoMTPConfig.small(hidden=16, num_heads=2, num_layers=1, refine_channels=8))
    path = save_checkpoint(tmp_path_factory.mktemp("ckpt") / "base.pt", model, meta={"note": "fuzz"})
    return path.read_bytes(), {k: v.clone() for k, v in model.state_dict().items()}


def _blob(raw: bytes) -> dict:
    return torch.load(io.BytesIO(raw), weights_only=True)


def _save(blob: dict) -> bytes:
    out = io.BytesIO()
    torch.save(blob, out)
    return out.getvalue()


class Fuzzed(bytes):
    """A fuzzed file's bytes with a short repr (hypothesis prints failing examples)."""

    def __new__(cls, raw: bytes, what: str):
        out = super().__new__(cls, raw)
        out.what = what
        return out

    def __repr__(self):
        return f"<{len(self)} bytes: {self.what}>"


VALUES = st.one_of(st.none(), st.booleans(), st.integers(-3, 10 ** 6), st.floats(allow_nan=True), st.text(max_size=8),
                   st.lists(st.integers(0, 3), max_size=3))


@st.composite
def corrupted_checkpoints(draw, base: bytes, state: dict):
    """(file bytes, what was done, restamped): one fuzzed corruption of the base checkpoint."""
    from predictors.comtp.checkpoint import weights_checksum

    kind = draw(st.sampled_from(["truncate", "flip", "drop_key", "version", "dtype", "shape", "nan", "config",
                                 "state_type", "extra_tensor"]))
    if kind == "truncate":
        n = draw(st.integers(0, len(base) - 1))
        return Fuzzed(base[:n], f"truncated to {n}"), kind, False
    if kind == "flip":
        raw = bytearray(base)
        flips = [(at, draw(st.integers(0, 7))) for at in draw(st.lists(st.integers(0, len(raw) - 1), min_size=1,
                                                                        max_size=8))]
        for at, bit in flips:
            raw[at] ^= 1 << bit
        return Fuzzed(bytes(raw), f"bits flipped at {flips}"), kind, False
    blob = _blob(base)
    names = sorted(state)
    name = draw(st.sampled_from(names))
    restamp = draw(st.booleans())  # a consistent file (checksum of the edited weights) or a stale checksum
    if kind == "drop_key":
        del blob[draw(st.sampled_from(sorted(blob)))]
        restamp = False
    elif kind == "version":
        blob["format_version"] = draw(VALUES)
    elif kind == "dtype":
        dtype = draw(st.sampled_from([torch.int64, torch.int32, torch.float16, torch.bfloat16, torch.float64,
                                      torch.bool]))
        blob["state_dict"][name] = state[name].to(dtype)
    elif kind == "shape":
        t = state[name].reshape(-1)
        blob["state_dict"][name] = t[:draw(st.integers(0, max(t.numel() - 1, 0)))]
    elif kind == "nan":
        t = state[name].clone().reshape(-1)
        if t.is_floating_point() and t.numel():
            t[draw(st.integers(0, t.numel() - 1))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        blob["state_dict"][name] = t.reshape(state[name].shape)
    elif kind == "config":
        key = draw(st.sampled_from(sorted(blob["config"])))
        blob["config"][key] = draw(VALUES)
    elif kind == "state_type":
        blob["state_dict"] = draw(st.sampled_from([None, [], "weights", {"x": 1}]))
        restamp = False
    elif kind == "extra_tensor":
        blob["state_dict"][draw(st.text(min_size=1, max_size=6))] = torch.zeros(2)
    if restamp and isinstance(blob.get("state_dict"), dict):
        blob["weights_sha256"] = weights_checksum(blob["state_dict"])
    return Fuzzed(_save(blob), f"{kind} ({name})"), kind, restamp


def _check_checkpoint(tmp_path, base, state, case):
    from predictors.comtp.checkpoint import CheckpointWarning, load_model

    raw, kind, restamp = case
    path = tmp_path / "fuzzed.pt"
    path.write_bytes(raw)
    value, error, caught = _call(lambda: load_model(path))
    OUTCOMES["checkpoint", type(error).__name__ if error is not None else "loaded"] += 1
    if error is not None:
        assert str(path) in str(error), f"{kind}: the error does not name the file: {error}"
        return
    model, blob = value
    loaded = model.state_dict()
    if not restamp:
        # nothing was re-vouched for: a load that succeeds must have the saved weights, bit for bit
        assert set(loaded) == set(state), kind
        for k in state:
            assert torch.equal(loaded[k], state[k]), f"{kind}: weight {k!r} changed and the load succeeded"
    for k, v in loaded.items():
        assert not v.is_floating_point() or torch.isfinite(v).all(), f"{kind}: non-finite weight {k!r} loaded"
    if "weights_sha256" not in blob:
        assert any(issubclass(w.category, CheckpointWarning) for w in caught), f"{kind}: unverified, no warning"


def test_fuzz_checkpoints_short(tmp_path, checkpoint):
    base, state = checkpoint

    @SHORT
    @given(corrupted_checkpoints(base, state))
    def run(case):
        _check_checkpoint(tmp_path, base, state, case)

    run()


@pytest.mark.slow
def test_fuzz_checkpoints_long(tmp_path, checkpoint):
    base, state = checkpoint

    @LONG_CHECKPOINT
    @given(corrupted_checkpoints(base, state))
    def run(case):
        _check_checkpoint(tmp_path, base, state, case)

    run()
    print("checkpoint outcomes:", {k[1]: v for k, v in sorted(OUTCOMES.items()) if k[0] == "checkpoint"})


# ====================================================================== plan()
@pytest.fixture(scope="module")
def scenes():
    """A fixture scene with its agents, and the same scene with only the ego."""
    from coplan.data import TFDDataset, build_samples, segment_map

    ds = TFDDataset(FIXTURE)
    fragment = ds.load("10001", "train")
    return build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id))).sample(10).scene


@pytest.fixture(scope="module")
def comtp_random():
    from predictors.comtp import CoMTPConfig, CoMTPPredictor

    torch.set_num_threads(1)
    return CoMTPPredictor.from_config(CoMTPConfig.small(), seed=0)


SMALL = st.floats(-30.0, 30.0)  # [m], [m/s], [rad]: plausible perturbations
EXTREME = st.sampled_from([1e-9, 1e6, 1e200, -1e300, 300.0, math.nan, math.inf, -math.inf])
BAD_CONFIG = {  # one field at a time: edge values and wrong ones
    "refine": st.sampled_from(["casadi", "none", "qp", "", None]),
    "deadline_ms": st.sampled_from([1e-6, 0.5, 1e9, 0.0, -1.0, math.nan, math.inf, True, "50"]),
    "obstacle_top_k": st.sampled_from([1, 6, 0, -1]),
    "obstacle_min_probability": st.sampled_from([0.0, 1.0, -0.1, 1.5, math.nan]),
    "refined_candidates": st.sampled_from([0, 1, 100, -1, 2.5]),
    "conditioned_candidates": st.sampled_from([1, 5, 1000, 0, -2]),
    "route_lookahead": st.sampled_from([1.0, 20.0, 4000.0, 0.5, 0.0, -5.0, 1e30, math.nan, math.inf]),
}
PLAUSIBLE_CONFIG = st.fixed_dictionaries({
    "refine": st.sampled_from(["osqp", "osqp", "none"]),
    "deadline_ms": st.one_of(st.none(), st.none(), st.floats(5.0, 1e4)),
    "obstacle_top_k": st.integers(1, 4),
    "obstacle_min_probability": st.floats(0.0, 0.5),
    "refined_candidates": st.integers(0, 5),
    "conditioned_candidates": st.one_of(st.none(), st.none(), st.integers(1, 40)),
    "route_lookahead": st.floats(30.0, 300.0),
})


class Case(tuple):
    """(scene, predictor key, PlanConfig kwargs, goal_xy, differentiable) with a short repr: what was fuzzed."""

    def __new__(cls, items, what):
        out = super().__new__(cls, items)
        out.what = what
        return out

    def __repr__(self):
        return f"Case({'; '.join(self.what)}; predictor={self[1]!r}; config={self[2]}; goal={self[3]!r}; " \
               f"differentiable={self[4]!r})"


@st.composite
def plan_cases(draw, scene):
    """A Case: the fixture scene with fuzzed contents, and plan()'s other arguments; most are plausible,
    one kind of argument at a time is pushed to an edge or made wrong (``wrong``)."""
    fused, e = scene.fused, scene.ego_index
    wrong = draw(st.sampled_from(["nothing"] * 8 + ["state", "config", "goal", "predictor", "dt", "differentiable",
                                                    "validity"]))
    keep = [i for i in range(fused.num_agents) if i == e or draw(st.booleans())]
    if draw(st.integers(0, 4)) == 0:
        keep = [e]  # an ego-only scene now and then
    what = [f"wrong {wrong}", f"agents {keep} (ego {e})"]
    rows = np.array(keep)
    new_ego = keep.index(e)
    states, valid = fused.states[rows].copy(), fused.valid[rows].copy()
    for _ in range(draw(st.integers(0, 3))):  # perturb states (the ego's or another's)
        r = draw(st.integers(0, len(keep) - 1))
        col = draw(st.sampled_from([AgentState.X, AgentState.Y, AgentState.HEADING, AgentState.VX, AgentState.VY]))
        step = draw(st.sampled_from([-1, -1, -2, 0]))
        delta = draw(EXTREME if wrong == "state" else SMALL)
        with np.errstate(invalid="ignore", over="ignore"):  # inf + -inf: the NaN is the point
            states[r, step, col] = delta if col == AgentState.HEADING else states[r, step, col] + delta
        what.append(f"row {r} step {step} {AgentState(col).name} {'=' if col == AgentState.HEADING else '+='} {delta!r}")
    if wrong == "validity":
        r = draw(st.integers(0, len(keep) - 1))
        step = draw(st.integers(0, valid.shape[1] - 1))
        valid[r, step] = False
        what.append(f"row {r} step {step} invalid")
    tracks = dataclasses.replace(fused.select(rows), states=states, valid=valid)
    provenance = np.where(valid, np.maximum(scene.provenance[rows], 1), 0).astype(scene.provenance.dtype)
    targets = np.array([keep.index(i) for i in scene.target_indices if i in keep], np.int32)
    future = None if scene.future is None else scene.future[rows]
    future_valid = None if scene.future_valid is None else scene.future_valid[rows]
    dt = draw(st.sampled_from([0.1, 0.2000001, 0.0, -0.2, math.nan, math.inf])) if wrong == "dt" else 0.2
    fuzzed = dataclasses.replace(scene, fused=tracks, provenance=provenance, infra_partner=scene.infra_partner[rows],
                                 ego_index=new_ego, target_indices=targets, future=future, future_valid=future_valid,
                                 infra_prediction=None, dt=dt)
    config = draw(PLAUSIBLE_CONFIG)
    if wrong == "config":
        field = draw(st.sampled_from(sorted(BAD_CONFIG)))
        config[field] = draw(BAD_CONFIG[field])
    near_goal = st.builds(lambda d: scene.ego_state[:2] + np.array(d), st.tuples(st.floats(-80, 80),
                                                                                  st.floats(-80, 80)))
    if wrong == "goal":
        goal = draw(st.one_of(st.builds(lambda d: scene.ego_state[:2] + np.array(d), st.tuples(EXTREME, EXTREME)),
                              st.sampled_from([np.zeros(3), np.zeros((0, 2)), np.full(2, np.nan), "east",
                                               np.zeros((2, 3)), [[1.0, 2.0], [3.0]]])))
    else:
        goal = draw(st.one_of(st.none(), near_goal, st.lists(near_goal, min_size=1, max_size=3).map(np.stack)))
    predictor = (draw(st.sampled_from(["kalman", 3, "", "CV"])) if wrong == "predictor"
                 else draw(st.sampled_from(["default", "cv", "cv", "comtp_random"])))
    differentiable = draw(st.sampled_from(["yes", 1, None])) if wrong == "differentiable" else False
    return Case((fuzzed, predictor, config, goal, differentiable), what)


def _check_plan(case, comtp_random):
    from coplan.api import stages

    scene, predictor_key, config_kwargs, goal, differentiable = case
    predictor = {"default": None, "comtp_random": comtp_random}.get(predictor_key, predictor_key)

    def run():
        config = coplan.PlanConfig(lattice=LatticeConfig.compact(), **config_kwargs)
        return config, coplan.plan(scene, predictor, config, goal_xy=goal, differentiable=differentiable)

    value, error, _ = _call(run)
    OUTCOMES["plan", type(error).__name__ if error is not None else "PlanResult"] += 1
    if error is not None:
        assert str(error).strip(), f"{type(error).__name__} without a message"
        return
    config, result = value
    assert isinstance(result, PlanResult)
    for name, array in (("trajectory", result.trajectory.states), ("scores", result.scores),
                        ("total", result.total), ("candidates", result.candidates.states),
                        ("predictions", result.predictions.trajectories)):
        assert np.isfinite(array).all(), f"NaN/inf in PlanResult.{name}"
    if config.refine == "osqp" and result.solver.converged and result.solver.solver == "osqp" \
            and config.deadline_ms is None:  # a deadline makes the prediction stage depend on the clock
        # the warm, cached refiner's plan must be the one a refiner that never saw another problem gives
        key = ("osqp", config.refine_config)
        stages._REFINERS.pop(key, None)
        fresh_value, fresh_error, _ = _call(lambda: coplan.plan(scene, predictor, config, goal_xy=goal))
        assert fresh_error is None, fresh_error
        assert fresh_value.chosen_index == result.chosen_index  # the same candidate: only the refiner's state differs
        # both polished (exact active-set solutions, residual ~1e-10): the same plan; otherwise OSQP's tolerances
        # (eps 1e-4, relative to the data's scale) leave a few cm: a stale solution of another problem is metres off
        exact = max(result.solver.residual, fresh_value.solver.residual) < 1e-6
        tol = 1e-3 if exact else 0.5
        OUTCOMES["plan", "compared with a fresh refiner (polished)" if exact else "compared with a fresh refiner"] += 1
        np.testing.assert_allclose(result.trajectory.xy, fresh_value.trajectory.xy, atol=tol,
                                   err_msg="a warm refiner's plan differs from a fresh one's: stale solution?")


def test_fuzz_plan_arguments_short(scenes, comtp_random):
    @SHORT
    @given(plan_cases(scenes))
    def run(case):
        _check_plan(case, comtp_random)

    run()


@pytest.mark.slow
def test_fuzz_plan_arguments_long(scenes, comtp_random):
    @LONG_PLAN
    @given(plan_cases(scenes))
    def run(case):
        _check_plan(case, comtp_random)

    run()
    print("plan outcomes:", {k[1]: v for k, v in sorted(OUTCOMES.items()) if k[0] == "plan"})
