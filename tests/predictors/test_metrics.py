"""Prediction metrics: both protocols against hand computations, accumulation, evaluation."""
import math

import numpy as np
import pytest
import torch

from coplan.errors import ConfigError, ShapeError
from coplan.types import AgentType
from predictors.base import predicted_agents
from predictors.baselines import ConstantVelocity, ConstantVelocityLane
from predictors.metrics import PredictionMetrics, ade_fde, evaluate_predictor, min_ade_fde_mr, one_hz_steps

F = 25
ONE_HZ = [4, 9, 14, 19, 24]


def offsets(errors) -> np.ndarray:
    """A predicted track [F,2] whose error against a zero target is ``errors`` [F] (along +y)."""
    e = np.asarray(errors, float)
    return np.stack([np.zeros_like(e), e], axis=-1)


def random_batch(n=12, k=3, seed=0):
    rng = np.random.default_rng(seed)
    target = rng.normal(size=(n, F, 2)).cumsum(axis=1)
    pred = target[:, None] + rng.normal(scale=2.0, size=(n, k, F, 2))
    prob = rng.dirichlet(np.ones(k), size=n)
    valid = rng.random((n, F)) > 0.2
    valid[0] = False  # nothing to score
    types = rng.integers(0, 3, size=n)
    return pred, target, prob, valid, types


# ---------------------------------------------------------------- pure functions
def test_one_hz_points_at_5hz():
    np.testing.assert_array_equal(one_hz_steps(25, 0.2), ONE_HZ)
    np.testing.assert_array_equal(one_hz_steps(50, 0.1), [9, 19, 29, 39, 49])
    with pytest.raises(ConfigError, match="whole number"):
        one_hz_steps(25, 0.3)


def test_devkit_best_mode_is_by_endpoint():
    # mode A: 1 m off everywhere. Mode B: 3 m off except 0.5 m at the endpoint.
    mode_a = offsets(np.ones(F))
    mode_b = offsets(np.r_[np.full(F - 1, 3.0), 0.5])
    pred = np.stack([mode_a, mode_b])[None]  # [1,2,F,2]
    target = np.zeros((1, F, 2))
    ade, fde = ade_fde(pred, target)
    np.testing.assert_allclose(ade, [[1.0, (24 * 3 + 0.5) / 25]])
    np.testing.assert_allclose(fde, [[1.0, 0.5]])

    dev = min_ade_fde_mr(pred, target, protocol="devkit-windows")
    assert dev.best_mode[0] == 1  # endpoint-best, although its ADE is worse
    assert dev.min_ade[0] == pytest.approx(2.9) and dev.min_fde[0] == pytest.approx(0.5) and dev.miss[0] == 0.0

    paper = min_ade_fde_mr(pred, target, protocol="comtp-paper")
    # 1 Hz errors: A = 1,1,1,1,1; B = 3,3,3,3,0.5. minADE@h = min(A's, B's running mean) = 1 for every h;
    # minFDE@h = 1,1,1,1,0.5.
    np.testing.assert_allclose(paper.min_ade[0], [1, 1, 1, 1, 1])
    np.testing.assert_allclose(paper.min_fde[0], [1, 1, 1, 1, 0.5])

    for protocol, want in (("devkit-windows", (2.9, 0.5, 0.0)), ("comtp-paper", (1.0, 0.9, 0.0))):
        metric = PredictionMetrics(protocol)
        metric.update(pred, target, valid=None, types=np.array([AgentType.VEHICLE]))
        out = metric.compute()
        assert (out["minADE"], out["minFDE"], out["MR"]) == pytest.approx(want)
        assert out["count"] == 1 and out["num_modes"] == 2 and out["protocol"] == protocol


def test_comtp_paper_uses_1hz_points_and_skips_empty_types():
    off_grid = np.full(F, 10.0)  # every non-1 Hz step is 10 m off: must not count
    def track(one_hz):
        e = off_grid.copy()
        e[ONE_HZ] = one_hz
        return offsets(e)[None]  # [K=1,F,2]
    pred = np.stack([track([1, 2, 3, 4, 5]), track([3, 3, 3, 3, 3]), track([0.5] * 5)])  # [3,1,F,2]
    target = np.zeros((3, F, 2))
    types = np.array([AgentType.VEHICLE, AgentType.VEHICLE, AgentType.PEDESTRIAN])
    metric = PredictionMetrics("comtp-paper")
    metric.update(pred, target, types=types)
    out = metric.compute()
    # vehicle 1: minFDE@h = h -> 3; minADE@h = (h+1)/2 -> 2; miss@h for h = 3,4,5 -> 0.6
    # vehicle 2: 3, 3, 1.0.        VEHICLE: minFDE 3, minADE 2.5, MR 0.8
    # PEDESTRIAN: 0.5, 0.5, 0.     BICYCLE: no sample, skipped (not a 0)
    assert out["by_type"]["VEHICLE"] == pytest.approx({"minADE": 2.5, "minFDE": 3.0, "MR": 0.8, "count": 2})
    assert out["by_type"]["PEDESTRIAN"] == pytest.approx({"minADE": 0.5, "minFDE": 0.5, "MR": 0.0, "count": 1})
    assert "BICYCLE" not in out["by_type"]
    assert out["minFDE"] == pytest.approx((3.0 + 0.5) / 2)  # not / 3, and not the agent mean 6.5 / 3
    assert out["minADE"] == pytest.approx((2.5 + 0.5) / 2)
    assert out["MR"] == pytest.approx((0.8 + 0.0) / 2)
    # per horizon, averaged over the two types: minFDE@1s = ((1 + 3) / 2 + 0.5) / 2
    assert out["by_horizon"]["1s"]["minFDE"] == pytest.approx(1.25)
    assert out["by_horizon"]["5s"]["minFDE"] == pytest.approx(((5 + 3) / 2 + 0.5) / 2)
    assert list(out["by_horizon"]) == ["1s", "2s", "3s", "4s", "5s"]
    # devkit-windows on the same data uses every 5 Hz step: the 10 m off-grid errors dominate the ADE
    dev = PredictionMetrics("devkit-windows")
    dev.update(pred, target, types=types)
    d = dev.compute()
    assert d["minFDE"] == pytest.approx((5 + 3 + 0.5) / 3)  # agent mean, last step = 5 s point
    assert d["minADE"] == pytest.approx(np.mean([(20 * 10 + 15) / 25, (20 * 10 + 15) / 25, (20 * 10 + 2.5) / 25]))


def test_mr_threshold_2m():
    target = np.zeros((4, F, 2))
    pred = np.stack([offsets(np.full(F, e))[None] for e in (1.99, 2.0, 2.01, 3.0)])
    errs = min_ade_fde_mr(pred, target, protocol="devkit-windows")
    np.testing.assert_array_equal(errs.miss, [0.0, 0.0, 1.0, 1.0])  # a miss is minFDE > 2 m, strictly
    metric = PredictionMetrics("devkit-windows", agent_types=False)
    metric.update(pred, target)
    assert metric.compute()["MR"] == pytest.approx(0.5)
    loose = PredictionMetrics("devkit-windows", miss_threshold=2.5)
    loose.update(pred, target)
    assert loose.compute()["MR"] == pytest.approx(0.25)
    paper = PredictionMetrics("comtp-paper")
    paper.update(pred, target, types=np.zeros(4, int))
    assert paper.compute()["MR"] == pytest.approx(0.5)


def test_masked_steps_ignored():
    rng = np.random.default_rng(3)
    target = rng.normal(size=(3, F, 2))
    valid = np.zeros((3, F), bool)
    valid[0, :12] = True  # agent 0: first 12 steps only (1 Hz points 4 and 9)
    valid[1, [2, 9, 20]] = True  # agent 1: scattered steps
    # agent 2: no valid step at all
    pred = target[:, None] + offsets(np.ones(F))  # 1 m off where valid ...
    garbage = ~valid
    pred[:, 0][garbage] += 1000.0  # ... and far off where not
    target_bad = target.copy()
    target_bad[garbage] = np.nan  # invalid ground truth may be anything, NaN included
    ade, fde = ade_fde(pred, target_bad, valid)
    np.testing.assert_allclose(ade[:2, 0], 1.0)
    np.testing.assert_allclose(fde[:2, 0], 1.0)  # at the last valid step (11, resp. 20)
    assert np.isnan(ade[2]).all() and np.isnan(fde[2]).all()

    paper = min_ade_fde_mr(pred, target_bad, valid, protocol="comtp-paper")
    np.testing.assert_allclose(paper.min_fde[0], [1, 1, np.nan, np.nan, np.nan])  # horizons 3..5 s unscored
    np.testing.assert_allclose(paper.min_ade[0], [1, 1, 1, 1, 1])  # mean over the valid 1 Hz points <= h
    np.testing.assert_allclose(paper.min_fde[1], [np.nan, 1, np.nan, np.nan, np.nan])
    np.testing.assert_allclose(paper.min_ade[1], [np.nan, 1, 1, 1, 1])

    for protocol in ("devkit-windows", "comtp-paper"):
        metric = PredictionMetrics(protocol)
        metric.update(pred, target_bad, valid=valid, types=np.zeros(3, int))
        out = metric.compute()
        assert out["minADE"] == pytest.approx(1.0) and out["minFDE"] == pytest.approx(1.0)
        assert out["count"] == 2 and out["skipped"] == 1
    with pytest.raises(ShapeError, match="target is non-finite at 1 valid steps"):
        bad = target_bad.copy()
        bad[0, 0] = np.nan
        ade_fde(pred, bad, valid)


def test_metrics_accumulate_like_one_batch():
    pred, target, prob, valid, types = random_batch(n=13)
    for protocol in ("devkit-windows", "comtp-paper"):
        split = PredictionMetrics(protocol)
        split.update(pred[:5], target[:5], prob[:5], valid[:5], types[:5])
        split.update(pred[5:], target[5:], prob[5:], valid[5:], types[5:])
        whole = PredictionMetrics(protocol)
        whole.update(pred, target, prob, valid, types)
        a, b = split.compute(), whole.compute()
        assert _flat(a) == pytest.approx(_flat(b))
        assert a["skipped"] == 1 and a["count"] == 12 and "brier_minFDE" in a
        whole.reset()
        assert whole.compute()["count"] == 0 and math.isnan(whole.compute()["minADE"])


def _flat(d, prefix=""):
    """The numbers of a ``compute()`` dict, flattened to {"by_type.VEHICLE.minADE": ...}."""
    out = {}
    for key, value in d.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        elif not isinstance(value, str):
            out[prefix + key] = value
    return out


def test_metrics_accept_torch_and_numpy():
    pred, target, prob, valid, types = random_batch(n=9, seed=1)
    for protocol in ("devkit-windows", "comtp-paper"):
        ref = PredictionMetrics(protocol)
        ref.update(pred, target, prob, valid, types)
        t64 = PredictionMetrics(protocol)
        t64.update(torch.from_numpy(pred), torch.from_numpy(target), torch.from_numpy(prob),
                   torch.from_numpy(valid), torch.from_numpy(types))
        assert _flat(t64.compute()) == pytest.approx(_flat(ref.compute()))
        t32 = PredictionMetrics(protocol)
        t32.update(torch.from_numpy(pred).float().requires_grad_(), torch.from_numpy(target).float(),
                   torch.from_numpy(prob).float(), torch.from_numpy(valid), torch.from_numpy(types))
        assert _flat(t32.compute()) == pytest.approx(_flat(ref.compute()), rel=1e-5)


def test_brier_min_fde_adds_the_best_modes_probability_gap():
    target = np.zeros((1, F, 2))
    pred = np.stack([offsets(np.ones(F)), offsets(np.full(F, 3.0))])[None]
    metric = PredictionMetrics("devkit-windows")
    metric.update(pred, target, prob=np.array([[0.25, 0.75]]), types=np.array([0]))
    assert metric.compute()["brier_minFDE"] == pytest.approx(1.0 + 0.75 ** 2)
    no_prob = PredictionMetrics("devkit-windows")
    no_prob.update(pred, target)
    assert "brier_minFDE" not in no_prob.compute()


def test_metrics_reject_bad_shapes():
    pred, target, prob, valid, types = random_batch(n=4)
    metric = PredictionMetrics("devkit-windows")
    with pytest.raises(ShapeError, match="target must be"):
        metric.update(pred, target[:, :-1], prob, valid, types)
    with pytest.raises(ShapeError, match="prob must be"):
        metric.update(pred, target, prob[:, :-1], valid, types)
    with pytest.raises(ShapeError, match="valid must be"):
        metric.update(pred, target, prob, valid[:, :-1], types)
    with pytest.raises(ShapeError, match="outside AgentType"):
        metric.update(pred, target, prob, valid, np.array([0, 1, 2, 7]))
    with pytest.raises(ShapeError, match="non-finite"):
        metric.update(np.where(pred > 1, np.nan, pred), target, prob, valid, types)
    with pytest.raises(ShapeError, match="future_steps=25"):
        metric.update(pred[:, :, :20], target[:, :20], prob, valid[:, :20], types)
    with pytest.raises(ConfigError, match="protocol"):
        PredictionMetrics("argoverse")


def test_reduce_across_processes_is_a_noop_without_distributed():
    pred, target, prob, valid, types = random_batch(n=6)
    metric = PredictionMetrics("comtp-paper")
    metric.update(pred, target, prob, valid, types)
    before = metric.compute()
    assert metric.reduce_across_processes() is metric
    assert _flat(metric.compute()) == pytest.approx(_flat(before))


def _reduce_worker(rank, world, init_file, queue):
    import torch.distributed as dist
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        pred, target, prob, valid, types = random_batch(n=10)
        part = slice(0, 4) if rank == 0 else slice(4, 10)
        out = {}
        for protocol in ("devkit-windows", "comtp-paper"):
            metric = PredictionMetrics(protocol)
            metric.update(pred[part], target[part], prob[part], valid[part], types[part])
            metric.reduce_across_processes()
            metric.reduce_across_processes()  # idempotent: the local sums are kept
            out[protocol] = metric.compute()
        queue.put((rank, out))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow  # ~12 s: starts two torch.distributed processes
def test_reduce_across_processes_sums_two_ranks(tmp_path):
    """Two gloo ranks holding 4 and 6 agents agree with one process holding all 10."""
    import torch.multiprocessing as mp
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_reduce_worker, args=(r, 2, str(tmp_path / "init"), queue)) for r in range(2)]
    for p in procs:
        p.start()
    results = dict(queue.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    pred, target, prob, valid, types = random_batch(n=10)
    for protocol in ("devkit-windows", "comtp-paper"):
        whole = PredictionMetrics(protocol)
        whole.update(pred, target, prob, valid, types)
        for rank in range(2):
            assert _flat(results[rank][protocol]) == pytest.approx(_flat(whole.compute()))


# -------------------------------------------------------------------- evaluation
def test_evaluate_predictor_on_fixture(fixture_samples):
    assert len(fixture_samples) == 80
    cv = ConstantVelocity(num_modes=6)
    dev = evaluate_predictor(cv, fixture_samples, "devkit-windows")
    assert dev["targets"] == "target_agent" and dev["samples"] == 80
    assert dev["count"] == 80 and dev["skipped"] == 0 and dev["num_modes"] == 6
    assert set(dev["by_type"]) == {"VEHICLE"}
    for key in ("minADE", "minFDE", "MR", "brier_minFDE"):
        assert math.isfinite(dev[key])
    assert 0.0 <= dev["MR"] <= 1.0 and dev["minADE"] > 0.0

    everyone = evaluate_predictor(cv, fixture_samples, "devkit-windows", targets="all")
    total = sum(len(predicted_agents(s.scene)) for s in fixture_samples)
    no_future = sum(int((~s.scene.future_valid[predicted_agents(s.scene)].any(axis=1)).sum())
                    for s in fixture_samples)
    assert no_future > 0  # infrastructure-only tracks have no ground-truth future
    assert everyone["skipped"] == no_future and everyone["count"] + everyone["skipped"] == total
    assert set(everyone["by_type"]) == {"VEHICLE", "BICYCLE", "PEDESTRIAN"}

    paper = evaluate_predictor(cv, fixture_samples, "comtp-paper")
    assert paper["targets"] == "all" and math.isfinite(paper["minFDE"]) and paper["skipped"] >= no_future
    assert paper["minFDE"] == pytest.approx(np.mean([v["minFDE"] for v in paper["by_type"].values()]))

    tagged = evaluate_predictor(ConstantVelocityLane(num_modes=2), fixture_samples[:10], "devkit-windows",
                                targets="tagged", condition_on_ego_plan=True)
    assert tagged["samples"] == 10 and tagged["count"] + tagged["skipped"] == 30  # TARGET_AGENT, AGENT_2, AGENT_3
    with pytest.raises(ConfigError, match="targets"):
        evaluate_predictor(cv, fixture_samples[:1], "devkit-windows", targets="everyone")
