"""coplan.plan / coplan.predict_conditioned on real (fixture) scenes."""
import dataclasses

import numpy as np
import pytest

import coplan
from coplan.errors import ConfigError, RouteError, ShapeError
from coplan.types import AgentState, PlanResult, PlanState as PlanStateCols, Prediction



@pytest.mark.parametrize("refine", ["none", "osqp", "casadi"])
def test_plan_returns_a_validated_result(scene, refine):
    result = coplan.plan(scene, config=coplan.PlanConfig(refine=refine))
    assert isinstance(result, PlanResult)
    c = result.candidates.states.shape[0]
    assert result.predictions.trajectories.shape[:2] == (c, scene.fused.num_agents - 1)
    assert result.scores.shape == (c, len(result.metric_names)) and result.total.shape == (c,)
    assert result.total[result.chosen_index] == pytest.approx(result.total.max())
    assert result.solver.solver == refine
    assert result.solver.fallback_reason is None
    assert {"route", "candidates", "prediction", "scoring", "refinement", "total"} <= set(result.timings)
    # The plan starts where the ego is.
    speed = np.hypot(*scene.ego_state[AgentState.VX:AgentState.VY + 1])
    assert np.linalg.norm(result.trajectory.xy[0] - scene.ego_state[:2]) <= 0.2 * speed + 0.5


def test_deadline_skips_refinement_and_says_so(scene):
    result = coplan.plan(scene, config=coplan.PlanConfig(deadline_ms=1e-3))
    assert result.solver.fallback_reason.startswith("deadline")
    np.testing.assert_array_equal(result.trajectory.states, result.candidates.states[result.chosen_index])


def test_predict_conditioned_batches_candidates(scene):
    plans = np.repeat(coplan.plan(scene, config=coplan.PlanConfig(refine="none")).candidates.states[:4], 1, axis=0)
    pred = coplan.predict_conditioned(scene, plans)
    assert pred.batch_shape == (4,) and pred.trajectories.shape[1] == scene.fused.num_agents - 1


class NaNPredictor:
    num_modes, future_steps = 1, 25

    def predict(self, scene, ego_plans=None):
        c, a = ego_plans.shape[0], scene.fused.num_agents - 1
        return Prediction(trajectories=np.full((c, a, 1, 25, 2), np.nan), probabilities=np.ones((c, a, 1)),
                          agent_ids=scene.fused.ids[:a], dt=0.2)


def test_nan_predictions_are_rejected(scene):
    with pytest.raises(ShapeError, match="non-finite"):
        coplan.plan(scene, predictor=NaNPredictor())


def test_ego_off_the_map_is_a_route_error(scene):
    states = scene.fused.states.copy()
    states[scene.ego_index, :, :2] += 5000.0
    far = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))
    with pytest.raises(RouteError):
        coplan.plan(far)


def test_bad_plan_config_is_rejected():
    with pytest.raises(ConfigError, match="refine must be one of"):
        coplan.PlanConfig(refine="gurobi")


# ------------------------------------------------------------------ candidate count
def test_plan_config_chooses_the_candidate_count(scene):
    from coplan.candidates import LatticeConfig

    small = coplan.plan(scene, config=coplan.PlanConfig(lattice=LatticeConfig.compact(), refine="none"))
    mid = coplan.plan(scene, config=coplan.PlanConfig(lattice=LatticeConfig.standard(), refine="none"))
    assert 20 <= small.candidates.states.shape[0] <= 31 < mid.candidates.states.shape[0] <= 127
    assert small.predictions.batch_shape == (small.candidates.states.shape[0],)


def test_refinement_uses_the_lattice_frenet_coordinates(scene):
    from coplan.candidates import generate_candidates
    from coplan.route import ego_route

    diff = coplan.api.plan_differentiable(scene)
    cands = generate_candidates(scene, ego_route(scene))
    i = diff.result.chosen_index
    np.testing.assert_array_equal(diff.problem.frenet[1:, 0], cands.s[i])
    np.testing.assert_array_equal(diff.problem.frenet[1:, 1], cands.d[i])
    assert diff.problem.frenet[0, 0] == cands.start.s and diff.problem.frenet[0, 1] == cands.start.d
    # the same QP with the projection instead gives the same plan (to the solver's tolerance)
    from planners.refine.osqp import QPRefiner

    projected, info = QPRefiner().refine(dataclasses.replace(diff.problem, frenet=None))
    assert info.fallback_reason is None
    np.testing.assert_allclose(projected.xy, diff.result.trajectory.xy, atol=1e-3)


# ------------------------------------------------------------------ differentiable plan
torch = pytest.importorskip("torch")
# cap_cleared_obstacles=False: the shadowing agent below is box-clear of every candidate (by design),
# which the default refinement leaves alone; these tests need its circle rows active
TIGHT = dataclasses.replace(coplan.PlanConfig().refine_config, eps_abs=1e-10, eps_rel=1e-10, max_iter=100000,
                            cap_cleared_obstacles=False)
UNCAPPED = coplan.PlanConfig(refine_config=dataclasses.replace(coplan.PlanConfig().refine_config,
                                                               cap_cleared_obstacles=False))


class ShadowPredictor:
    """Constant velocity for everyone, except one agent that drives beside each candidate plan.

    Agent ``j`` of the prediction follows each candidate to its left, ``offset + 0.02 (k - 12)^2``
    metres from it at step k (mode 0, closest at step 12), or 6 m to its right (mode 1): inside
    the QP's clearance, outside the oriented boxes, so the refinement's collision rows are
    active and the plan depends on the prediction (a unique closest step keeps the QP's
    side-step decision away from ties). :meth:`torch_predict` builds the same numbers from a
    torch ``offset``.
    """

    def __init__(self, offset=3.6, j=0):
        from predictors.baselines import ConstantVelocity

        self.base = ConstantVelocity(num_modes=2)
        self.offset, self.j = offset, j
        self.num_modes, self.future_steps = 2, 25
        self.bump = 0.02 * (np.arange(25) - 12.0) ** 2  # [F] [m]

    def _parts(self, scene, plans):
        base = self.base.predict(scene, plans)
        h = plans[..., PlanStateCols.HEADING]
        normal = np.stack([-np.sin(h), np.cos(h)], axis=-1)  # [C,F,2] left of the plan
        return base, plans[..., :2], normal

    def predict(self, scene, ego_plans=None):
        base, xy, normal = self._parts(scene, np.asarray(ego_plans))
        tr = base.trajectories.copy()
        tr[:, self.j, 0] = xy + (self.offset + self.bump)[:, None] * normal
        tr[:, self.j, 1] = xy - 6.0 * normal
        return Prediction(tr, base.probabilities, base.agent_ids, base.dt, base.t0)

    def torch_predict(self, offset):
        def run(scene, ego_plans):
            base, xy, normal = self._parts(scene, ego_plans)
            xy_t, n_t = torch.as_tensor(xy), torch.as_tensor(normal)
            left = xy_t + (offset + torch.as_tensor(self.bump))[:, None] * n_t
            side = torch.stack([left, xy_t - 6.0 * n_t], dim=1)  # [C,2,F,2]
            tr = torch.tensor(base.trajectories)
            tr = torch.cat([tr[:, :self.j], side[:, None], tr[:, self.j + 1:]], dim=1)
            return coplan.api.TorchPrediction(tr, torch.tensor(base.probabilities), base.agent_ids, base.dt, base.t0)
        return run


@pytest.fixture(scope="module")
def shadow_plan(scene):
    cfg = coplan.PlanConfig(refine_config=TIGHT)
    diff = coplan.plan(scene, ShadowPredictor(), cfg, differentiable=True)
    assert diff.solver.fallback_reason is None, diff.solver
    return diff, cfg


def test_differentiable_plan_matches_plan(scene):
    result = coplan.plan(scene, ShadowPredictor(), UNCAPPED)
    diff = coplan.plan(scene, ShadowPredictor(), UNCAPPED, differentiable=True)
    assert isinstance(diff, coplan.api.DifferentiablePlan) and diff.result.chosen_index == result.chosen_index
    assert diff.xy.shape == (25, 2) and diff.sd.shape == (25, 2) and diff.xy.dtype == torch.float64
    np.testing.assert_allclose(diff.xy.detach().numpy(), result.trajectory.xy, atol=1e-4)
    np.testing.assert_allclose(diff.result.trajectory.xy, diff.xy.detach().numpy(), atol=1e-9)
    assert "differentiable" in diff.result.timings
    # the shadowing agent is an obstacle of the QP and it moves the plan
    assert diff.obstacle_agent.tolist().count(0) == 2
    ref = result.candidates.states[result.chosen_index, :, :2]
    assert np.abs(diff.xy.detach().numpy() - ref).max() > 0.05


def test_differentiable_plan_gradcheck_through_the_api(shadow_plan):
    diff, _ = shadow_plan
    base = diff.trajectories.detach().clone()
    j_modes = torch.as_tensor(diff.obstacle_mode[diff.obstacle_agent == 0])

    def fn(w, shadow):  # w [W], shadow [2,F,2]: the shadowing agent's two obstacle modes
        tr = base.index_put((torch.zeros(2, dtype=torch.long), j_modes), shadow)
        # Frenet output: global xy sits at UTM magnitudes (1e6 m), where float64 rounding
        # (~1e-9 m) swamps the finite differences gradcheck takes
        return diff.refine(w, tr, output="sd")

    w = diff.weights.detach().clone().requires_grad_(True)
    shadow = base[0, j_modes].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (w, shadow), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_differentiable_plan_gradients_match_finite_differences_of_plan(scene, shadow_plan):
    diff, cfg = shadow_plan
    g = torch.as_tensor(np.random.default_rng(0).normal(size=(25, 2)))
    (diff.sd * g).sum().backward()  # sd, not UTM-sized xy: see the gradcheck test
    grad = diff.weights.grad.numpy()
    assert np.abs(grad).max() > 1e-3
    w0 = cfg.refine_config.weight_vector()
    for i in range(len(w0)):
        h = 1e-4 * w0[i]
        loss = []
        for sign in (1.0, -1.0):
            w = torch.tensor(w0 + sign * h * np.eye(len(w0))[i])
            again = coplan.api.plan_differentiable(scene, ShadowPredictor(), cfg, weights=w)
            assert again.result.chosen_index == diff.result.chosen_index
            loss.append(float((again.sd * g).sum().detach()))
        fd = (loss[0] - loss[1]) / (2 * h)
        assert fd == pytest.approx(grad[i], rel=2e-3, abs=1e-5), f"weight {i}"


def test_gradients_flow_into_a_torch_predictor(scene):
    cfg = coplan.PlanConfig(refine_config=TIGHT)
    shadow = ShadowPredictor()
    offset = torch.tensor(3.6, dtype=torch.float64, requires_grad=True)
    diff = coplan.api.plan_differentiable(scene, config=cfg, torch_predictor=shadow.torch_predict(offset))
    numpy_diff = coplan.api.plan_differentiable(scene, shadow, cfg)
    np.testing.assert_allclose(diff.xy.detach().numpy(), numpy_diff.xy.detach().numpy(), atol=1e-8)
    loss = diff.sd[:, 1].sum()  # the lateral offset: pushed by the neighbour
    loss.backward()
    assert offset.grad is not None and abs(float(offset.grad)) > 1e-3
    h = 1e-5
    vals = []
    for o in (3.6 + h, 3.6 - h):
        run = coplan.api.plan_differentiable(scene, config=cfg,
                                             torch_predictor=shadow.torch_predict(torch.tensor(o, dtype=torch.float64)))
        vals.append(float(run.sd[:, 1].sum().detach()))
    assert (vals[0] - vals[1]) / (2 * h) == pytest.approx(float(offset.grad), rel=2e-3, abs=1e-6)


def test_differentiable_plan_rejects_bad_inputs(scene):
    with pytest.raises(ConfigError, match="refine must be 'osqp'"):
        coplan.api.plan_differentiable(scene, config=coplan.PlanConfig(refine="casadi"))
    with pytest.raises(ShapeError, match="weights must be a torch.Tensor \\[8\\]"):
        coplan.api.plan_differentiable(scene, weights=torch.ones(3, dtype=torch.float64))
    with pytest.raises(ShapeError, match="must return a TorchPrediction"):
        coplan.api.plan_differentiable(scene, torch_predictor=lambda sc, plans: np.zeros(3))
    diff = coplan.api.plan_differentiable(scene)
    with pytest.raises(ShapeError, match="trajectories must be \\[A,K,F=25,2\\]"):
        diff.refine(trajectories=torch.zeros(3, 25, 2, dtype=torch.float64))


# ------------------------------------------------------ refinement keeps what the candidate decided
def _wrapped_heading_gap(a, b):
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


@pytest.mark.parametrize("refine", ["osqp", "casadi"])
def test_refined_plan_keeps_the_stop_of_a_stopping_candidate_in_the_demo_scene(refine):
    # the bundled demo scene with only stopping candidates: a constant-velocity follower runs into each
    # of them; the refinement used to drive on through the stop (13 m, ending at 5 m/s) to escape it
    from coplan.candidates import LatticeConfig
    from coplan.resources import demo_scene

    from planners.scoring import ScoringConfig

    scene = demo_scene()
    # the plain predicted-mode gate (following=None) keeps the choice this test was written for: with the
    # following rule a stop 3 m closer to the lead wins, and its refinement reaches the same rest point
    cfg = coplan.PlanConfig(refine=refine, lattice=LatticeConfig(terminal_speeds=(0.0,)),
                            scoring=ScoringConfig(following=None))
    result = coplan.plan(scene, config=cfg)
    i = result.chosen_index
    cand = result.candidates.states[i]
    assert result.solver.fallback_reason is None and cand[-1, PlanStateCols.SPEED] < 0.1
    out = result.trajectory.states
    assert out[-1, PlanStateCols.SPEED] < 0.2
    route = coplan.route.ego_route(scene)
    s_cand, _ = route.frenet.project(cand[:, :2])
    s_out, d_out = route.frenet.project(out[:, :2])
    assert s_out.max() <= s_cand.max() + 0.05  # no farther than the candidate came to rest
    assert _wrapped_heading_gap(out[:, PlanStateCols.HEADING], cand[:, PlanStateCols.HEADING]).max() < 0.35
    left, right = route.width_at(s_out)
    assert np.all(d_out <= left) and np.all(-d_out <= right)


def test_refined_plans_stay_near_their_candidates_heading_in_a_closed_loop_turn():
    # the closed-loop report: priority_4way, left turn, 0.5 s V2X delay; the refined plan of a gently
    # turning candidate swung to -0.73 rad, SUMO could not place the ego on its lanes and the episode failed
    pytest.importorskip("libsumo")
    from coplan.sim.closed_loop import ClosedLoopConfig, EgoDriver, Scenario, run_episode
    from coplan.sim.traffic import DemandConfig, EgoSpec
    from coplan.data.v2x import V2XLinkConfig
    from coplan.api.stages import reset_refiners

    cfg = coplan.PlanConfig()
    # a fresh episode starts from fresh planner state (issue 14): otherwise the QP's workspace is whatever
    # the tests before this one left, and the jump measured here moved with it (0.22-0.39 rad, where the
    # ego pulls away from a stop in this turn)
    reset_refiners()
    jumps = []

    def planner(sc, goal):
        res = coplan.plan(sc, config=cfg, goal_xy=goal)
        out = res.trajectory.states
        heading = np.concatenate([[sc.ego_state[AgentState.HEADING]], out[:, PlanStateCols.HEADING]])
        jumps.append(float(_wrapped_heading_gap(heading[1:], heading[:-1]).max()))  # [rad] per 0.2 s step
        return res.trajectory

    # the scenario of that report (the closed loop before its scenario categories: no pedestrians, a 6 s
    # pre-roll, a patient ego)
    scenario = Scenario(index=1, seed=1817461348, category="custom", net="priority_4way", route=("W_in", "N_out"),
                        turn="l", duration=15.0, demand=DemandConfig(pedestrian_rate=0.0))
    trace = run_episode(EgoDriver("a", planner=planner), scenario, V2XLinkConfig(delay=0.5),
                        ClosedLoopConfig(pre_roll=6.0, ego=EgoSpec()))
    assert not trace.failed, trace.reason
    assert len(jumps) >= 10 and max(jumps) < 0.3  # no heading jumps between consecutive 0.2 s steps
    assert np.nanmax(np.abs(trace.lane_lateral) - 0.5 * trace.lane_width) < 0.5  # never far off its lane
