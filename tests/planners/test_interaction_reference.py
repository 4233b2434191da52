"""The collision / TTC metrics give the same numbers as the implementation they replaced.

``data/interaction_reference.npz`` holds the outputs of ``planners.metrics.interaction_metrics``
as it was before the sparse-pair rewrite (candidate blocks over the full [C,A,K,F] arrays),
computed on two cases, each with a prediction shared by all candidates and one conditioned on
each candidate, at the scorer's TTC horizon (0.95 s) and nuPlan's (3 s):

* ``sim``: 81 lattice candidates of a simulated 30-agent signalised intersection (SUMO,
  ``coplan.sim.dataset.simulate_dataset(..., seed=3)``, scene 000000) against a 6-mode
  constant-velocity prediction, with the scorer's lane and junction masks (inputs stored);
* ``dense``: synthetic crossing traffic around 24 straight plans (seeded, built below), with a
  stopped agent, a pausing mode, a stopped and a creeping ego and random masks.

Both contain every collision type but none and 100+ TTC events, so the test can fail.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coplan.types import PlanState, Prediction
from planners.metrics import collision_probability, interaction_metrics, time_to_collision

DATA = Path(__file__).resolve().parent / "data" / "interaction_reference.npz"
F, DT = 25, 0.2


def _dense_case() -> dict:
    t = DT * np.arange(1, F + 1)
    c, a, k = 24, 14, 3
    rng = np.random.default_rng(11)
    st = np.zeros((c, F, len(PlanState)))
    v = rng.uniform(0.0, 12.0, c)
    v[0], v[1] = 0.0, 0.02  # a stopped and a creeping ego
    acc = rng.uniform(-2, 1, c)
    dist = np.maximum(v[:, None] * t + 0.5 * acc[:, None] * t ** 2, 0)
    h = rng.uniform(-0.2, 0.2, c)
    st[..., PlanState.X] = dist * np.cos(h)[:, None]
    st[..., PlanState.Y] = dist * np.sin(h)[:, None] + rng.uniform(-1, 1, c)[:, None]
    st[..., PlanState.HEADING] = h[:, None]
    st[..., PlanState.SPEED] = np.maximum(v[:, None] + acc[:, None] * t, 0)
    st[..., PlanState.ACCEL] = acc[:, None]
    x0, y0 = rng.uniform(-10, 50, a), rng.uniform(-15, 15, a)
    vx, vy = rng.uniform(-8, 8, (a, k)), rng.uniform(-4, 4, (a, k))
    vx[0] = vy[0] = 0.0  # a stopped agent
    tr = np.stack([x0[:, None, None] + vx[..., None] * t, y0[:, None, None] + vy[..., None] * t], axis=-1)
    tr[1, 1, 5:10] = tr[1, 1, 5]  # a mode that pauses (its heading is held)
    pr = rng.dirichlet(np.ones(k), a)
    case = dict(states=st, traj=tr, prob=pr,
                sizes=np.column_stack([rng.uniform(0.5, 5, a), rng.uniform(0.5, 2.2, a)]),
                xy0=np.where(rng.random((a, 1)) < 0.7, np.stack([x0, y0], -1), np.nan), h0=rng.uniform(-3, 3, a),
                ego_size=np.array([4.6, 1.9]), lane=rng.random((c, F)) < 0.8, inter=rng.random((c, F)) < 0.4)
    case["traj_cond"] = tr[None] + rng.normal(0, 0.3, (c, a, k, F, 2))
    case["prob_cond"] = rng.dirichlet(np.ones(k), (c, a))
    return case


def _sim_case(ref) -> dict:
    case = {name: ref[f"sim/input_{name}"] for name in ("states", "traj", "prob", "sizes", "xy0", "h0", "ego_size",
                                                         "lane", "inter")}
    c = case["states"].shape[0]
    rng = np.random.default_rng(7)
    shift = rng.normal(0.0, 0.5, (c, 1, 1, 1, 2)) * np.linspace(0, 1, F)[None, None, None, :, None]
    case["traj_cond"] = case["traj"][None] + shift  # a deterministic per-candidate variant
    case["prob_cond"] = np.repeat(case["prob"][None], c, axis=0)
    return case


def cases(ref=None):
    """(name, variant, horizon, inputs, prediction) of every reference case."""
    ref = np.load(DATA) if ref is None else ref
    out = []
    for name, case in (("sim", _sim_case(ref)), ("dense", _dense_case())):
        for variant, keys in (("shared", ("traj", "prob")), ("cond", ("traj_cond", "prob_cond"))):
            tr, pr = case[keys[0]], case[keys[1]]
            p = Prediction(tr, pr, np.array([f"a{i}" for i in range(tr.shape[-4])]), dt=DT)
            for horizon in (0.95, 3.0):
                out.append((name, variant, horizon, case, p))
    return out


def run(case, p, horizon):
    return interaction_metrics(case["states"], case["ego_size"], p, case["sizes"], ego_in_lane=case["lane"],
                               ego_in_intersection=case["inter"], initial_xy=case["xy0"], initial_headings=case["h0"],
                               ttc_horizon=horizon, ttc_threshold=0.95)


COLLISION_FIELDS = ("first_step", "collision_type", "at_fault", "probability", "at_fault_probability")
TTC_FIELDS = ("min_ttc", "within_bound")


@pytest.fixture(scope="module")
def reference():
    return np.load(DATA)


@pytest.mark.parametrize("index", range(8))
def test_interaction_metrics_match_the_previous_implementation(reference, index):
    name, variant, horizon, case, p = cases(reference)[index]
    key = f"{name}_{variant}_{horizon}"
    col, ttc = run(case, p, horizon)
    for f in COLLISION_FIELDS:
        np.testing.assert_array_equal(getattr(col, f), reference[f"{key}/col_{f}"], err_msg=f"{key} {f}")
    for f in TTC_FIELDS:
        np.testing.assert_array_equal(getattr(ttc, f), reference[f"{key}/ttc_{f}"], err_msg=f"{key} {f}")


def test_reference_cases_exercise_collisions_and_ttc(reference):
    for name, variant, horizon, _, _ in cases(reference):
        key = f"{name}_{variant}_{horizon}"
        kinds = reference[f"{key}/col_collision_type"]
        assert (kinds >= 0).sum() > 50 and len(np.unique(kinds[kinds >= 0])) >= 3, key
        assert np.isfinite(reference[f"{key}/ttc_min_ttc"]).sum() > 50, key


@pytest.mark.parametrize("index", [0, 6])
def test_separate_collision_and_ttc_calls_agree_with_the_joint_pass(reference, index):
    name, variant, horizon, case, p = cases(reference)[index]
    joint_col, joint_ttc = run(case, p, horizon)
    kw = dict(ego_in_lane=case["lane"], initial_xy=case["xy0"], initial_headings=case["h0"])
    col = collision_probability(case["states"], case["ego_size"], p, case["sizes"], **kw)
    ttc = time_to_collision(case["states"], case["ego_size"], p, case["sizes"], horizon=horizon, threshold=0.95,
                            ego_in_intersection=case["inter"], **kw)
    np.testing.assert_array_equal(col.first_step, joint_col.first_step)
    np.testing.assert_array_equal(col.at_fault, joint_col.at_fault)
    np.testing.assert_array_equal(ttc.min_ttc, joint_ttc.min_ttc)
