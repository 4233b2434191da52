"""Tests of planners.differentiable: gradients of the refined plan w.r.t. cost weights and predictions.

Gradients are tested three ways: float64 gradcheck on tiny problems, central finite differences
on the full-size problem, and a closed form on an unconstrained problem.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from coplan.errors import ConfigError, ShapeError, SolverError
from coplan.geometry import FrenetFrame
from coplan.types import PlanState, Trajectory
from planners.differentiable import DifferentiableQP, frenet_to_cartesian, qp_solve, refine_differentiable
from planners.refine.osqp import QPRefiner
from planners.refine.problem import CostWeight, RefineConfig, RefineProblem, frenet_jacobian

DT = 0.2
TIGHT = RefineConfig(eps_abs=1e-10, eps_rel=1e-10, max_iter=100000, polish=True)
W = len(CostWeight)


def curved_frame(radius=80.0) -> FrenetFrame:
    phi = np.linspace(-0.2, 1.2, 40)
    return FrenetFrame(np.stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi))], axis=-1))


def straight_frame() -> FrenetFrame:
    x = np.linspace(-20.0, 200.0, 45)
    return FrenetFrame(np.stack([x, np.zeros_like(x)], axis=-1))


def problem_with_obstacles(f: int, frame: FrenetFrame, obstacles_sd, speed=8.0, **kwargs) -> RefineProblem:
    """A wavy reference along ``frame`` and static circular obstacles at Frenet positions ``obstacles_sd``."""
    t = DT * np.arange(0, f + 1)
    s = 1.0 + speed * t
    d = 0.4 * np.sin(0.8 * t)
    xy, heading = frame.to_cartesian(s, d)
    states = np.zeros((f + 1, len(PlanState)))
    states[:, :2] = xy
    states[:, PlanState.HEADING] = heading
    states[:, PlanState.SPEED] = speed
    obstacles = np.zeros((len(obstacles_sd), f, 2))
    for i, (s_o, d_o) in enumerate(obstacles_sd):
        obstacles[i] = frame.to_cartesian(np.array([s_o]), np.array([d_o]))[0]
    kwargs.setdefault("left", 3.0)
    kwargs.setdefault("right", 3.0)
    return RefineProblem.create(Trajectory(states[1:], DT), states[0], frame=frame, obstacles=obstacles,
                                obstacle_radii=np.full(len(obstacles_sd), 1.0), **kwargs)


def inputs(problem: RefineProblem, config=TIGHT):
    w = torch.tensor(config.weight_vector(), dtype=torch.float64, requires_grad=True)
    o = torch.tensor(problem.obstacles, dtype=torch.float64, requires_grad=True)
    return w, o


def active_obstacle_rows(problem: RefineProblem, config=TIGHT) -> int:
    refiner = QPRefiner(config)
    data = refiner.assemble(problem)
    z, y, info, polished = refiner.solve_data(data)
    assert info.fallback_reason is None and polished
    return int(np.sum(np.abs(y[data.layout.r_obs]) > 1e-6))


# ------------------------------------------------------------------- gradcheck
@pytest.mark.parametrize("output", ["xy", "sd"])
@pytest.mark.parametrize("f", [6, 10])
def test_gradcheck_weights_and_obstacle_positions_on_a_tiny_problem(f, output):
    frame = curved_frame()
    # one obstacle the plan side-steps (natural direction) and one it keeps clear of laterally
    p = problem_with_obstacles(f, frame, [(1.0 + 8.0 * DT * (f // 2), 2.2), (1.0 + 8.0 * DT * (f - 1), -2.6)])
    assert active_obstacle_rows(p) >= 1
    w, o = inputs(p)
    refiner = QPRefiner(TIGHT)
    fn = lambda w_, o_: refine_differentiable(w_, o_, p, TIGHT, refiner=refiner, output=output)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (w, o), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_through_a_yield_decision():
    frame = straight_frame()
    f = 8
    # the reference runs into an obstacle on a corridor too narrow to side-step: the plan yields
    p = problem_with_obstacles(f, frame, [(1.0 + 8.0 * DT * 6, 0.1)], left=0.5, right=0.5)
    assert active_obstacle_rows(p) >= 1
    w, o = inputs(p)
    refiner = QPRefiner(TIGHT)
    fn = lambda w_, o_: refine_differentiable(w_, o_, p, TIGHT, refiner=refiner)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (w, o), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_of_the_low_level_qp_solve_in_its_vectors():
    """dz/dq, dz/dl, dz/du of the raw QP, bounds included (finite stand-ins for the infinite ones).

    Equality rows (l = u) are held fixed: moving one side alone would make them infeasible.
    """
    frame = straight_frame()
    p = problem_with_obstacles(6, frame, [(1.0 + 8.0 * DT * 3, 2.2)], speed_limit=9.0, jerk_max=3.0)
    refiner = QPRefiner(TIGHT)
    data = refiner.assemble(p)
    as_t = lambda a: torch.tensor(np.clip(a, -1e3, 1e3), dtype=torch.float64)  # noqa: E731
    p_values, a_values, l_all, u_all = as_t(data.p_values), as_t(data.a_values), as_t(data.l), as_t(data.u)
    ineq = torch.as_tensor(np.flatnonzero(~data.layout.equality))
    q = as_t(data.q).requires_grad_(True)
    l = l_all[ineq].clone().requires_grad_(True)
    u = u_all[ineq].clone().requires_grad_(True)

    def fn(q_, l_, u_):
        return qp_solve(p_values, q_, a_values, l_all.index_put((ineq,), l_), u_all.index_put((ineq,), u_),
                        refiner, data)[0]

    z, y, info, _ = refiner.solve_data(data)
    assert info.fallback_reason is None
    active = np.abs(y) > 1e-6
    assert active[data.layout.r_obs].any() and active[~data.layout.equality].sum() >= 2  # bounds matter here
    assert torch.autograd.gradcheck(fn, (q, l, u), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_frenet_to_cartesian_gradcheck():
    frame = curved_frame()
    s = torch.tensor(np.linspace(3.0, 60.0, 9), dtype=torch.float64, requires_grad=True)
    d = torch.tensor(np.linspace(-1.0, 1.5, 9), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s_, d_: frenet_to_cartesian(frame, s_, d_), (s, d), eps=1e-6, atol=1e-7)
    j_s, j_d = frenet_jacobian(frame, s.detach().numpy(), d.detach().numpy())
    assert np.allclose(np.linalg.norm(j_d, axis=-1), 1.0)


# ----------------------------------------------------------- finite differences
def test_gradients_match_central_differences_on_the_full_size_problem():
    f = 25
    frame = curved_frame()
    p = problem_with_obstacles(f, frame, [(22.0, 2.0), (34.0, -2.4)], speed=8.0)
    assert active_obstacle_rows(p) >= 2
    w, o = inputs(p)
    refiner = QPRefiner(TIGHT)
    rng = np.random.default_rng(0)
    c = torch.tensor(rng.normal(size=(f, 2)))

    def loss(w_, o_):
        return (refine_differentiable(w_, o_, p, TIGHT, refiner=refiner) * c).sum()

    g_w, g_o = torch.autograd.grad(loss(w, o), (w, o))
    with torch.no_grad():
        fd_w = torch.zeros(W, dtype=torch.float64)
        for i in range(W):
            h = 1e-5 * float(w[i])
            e = torch.zeros(W, dtype=torch.float64)
            e[i] = h
            fd_w[i] = (loss(w + e, o) - loss(w - e, o)) / (2 * h)
        fd_o = torch.zeros_like(o)
        h = 1e-5  # [m]
        for idx in np.ndindex(*o.shape):
            e = torch.zeros_like(o)
            e[idx] = h
            fd_o[idx] = (loss(w, o + e) - loss(w, o - e)) / (2 * h)
    rel = lambda a, b: float((a - b).norm() / b.norm())  # noqa: E731
    assert rel(g_w, fd_w) < 1e-4
    assert rel(g_o, fd_o) < 1e-4
    assert float(g_o.abs().max()) > 1e-3  # the predictions do move the plan


# --------------------------------------------------------------- closed form
def _closed_form(weights: torch.Tensor, problem: RefineProblem, frame: FrenetFrame) -> torch.Tensor:
    """[F,2] (s, d) minimising the unconstrained cost, by solving its normal equations in torch."""
    f = problem.num_steps
    ref_s, ref_d = (torch.as_tensor(a) for a in frame.project(problem.reference.xy))
    cur = problem.current
    (s0,), (d0,) = frame.project(cur[None, :2])
    v0 = cur[PlanState.SPEED] * np.cos(cur[PlanState.HEADING])  # straight frame along +x
    vd0 = cur[PlanState.SPEED] * np.sin(cur[PlanState.HEADING])
    a0 = cur[PlanState.ACCEL] * np.cos(cur[PlanState.HEADING])

    def rate(x, x0):
        return (x - torch.cat([torch.as_tensor([x0], dtype=x.dtype), x[:-1]])) / DT

    def cost(s, d):
        v = rate(s, s0)
        a = rate(v, v0)
        j = rate(a, a0)
        vd = rate(d, d0)
        ad = rate(vd, vd0)
        cw = CostWeight
        return (weights[cw.TRACK_S] * ((s - ref_s) ** 2).sum() + weights[cw.TRACK_D] * ((d - ref_d) ** 2).sum()
                + weights[cw.ACCEL] * (a ** 2).sum() + weights[cw.JERK] * (j ** 2).sum()
                + weights[cw.LATERAL_OFFSET] * (d ** 2).sum() + weights[cw.LATERAL_RATE] * (vd ** 2).sum()
                + weights[cw.LATERAL_ACCEL] * (ad ** 2).sum())

    x0 = torch.zeros(2 * f, dtype=torch.float64)
    flat = lambda x: cost(x[:f], x[f:])  # noqa: E731
    grad0 = torch.autograd.functional.jacobian(flat, x0, create_graph=True)
    hess = torch.autograd.functional.hessian(flat, x0, create_graph=True)
    x = torch.linalg.solve(hess, -grad0)
    return torch.stack([x[:f], x[f:]], dim=-1)


def test_unconstrained_problem_matches_the_closed_form_and_its_gradients():
    frame = straight_frame()
    f = 12
    t = DT * np.arange(1, f + 1)
    states = np.zeros((f, len(PlanState)))
    states[:, 0] = 1.0 + 9.0 * t + 0.3 * np.sin(2.0 * t)
    states[:, 1] = 0.8 * np.sin(1.3 * t)
    current = np.array([0.0, 0.3, 0.05, 9.0, 0.4, 0.0])
    p = RefineProblem.create(Trajectory(states, DT), current, frame=frame, left=50.0, right=50.0,
                             speed_limit=100.0, accel_min=-100.0, accel_max=100.0, jerk_max=1e4)
    w, o = inputs(p)
    # the closed form is the QP without inequality rows: no heading band either (its lateral rate
    # at 9 m/s leaves the +-0.3 rad band around this wavy reference)
    got = refine_differentiable(w, o, p, dataclasses.replace(TIGHT, max_heading_deviation=None), output="sd")
    want = _closed_form(w, p, frame)
    np.testing.assert_allclose(got.detach().numpy(), want.detach().numpy(), atol=1e-7)
    c = torch.tensor(np.random.default_rng(2).normal(size=(f, 2)))
    (g_got,) = torch.autograd.grad((got * c).sum(), (w,))
    (g_want,) = torch.autograd.grad((want * c).sum(), (w,))
    np.testing.assert_allclose(g_got.numpy()[:CostWeight.SLACK], g_want.numpy()[:CostWeight.SLACK],
                               rtol=1e-5, atol=1e-9)
    assert float(g_got[CostWeight.SLACK]) == 0.0  # no obstacle, no slack


# -------------------------------------------------------------- bad input / fallback
def test_inputs_are_validated_with_counted_messages():
    p = problem_with_obstacles(8, straight_frame(), [(10.0, 2.0)])
    w, o = inputs(p)
    with pytest.raises(ShapeError, match=r"weights must have shape \[8\] .* received shape \[7\]"):
        refine_differentiable(w[:7], o, p)
    with pytest.raises(ShapeError, match=r"obstacles must have shape \[A=1,F=8,2\] .* received shape \[2, 8, 2\]"):
        refine_differentiable(w, torch.cat([o, o]), p)
    with pytest.raises(ShapeError, match="share a dtype"):
        refine_differentiable(w.float(), o, p)
    with pytest.raises(ShapeError, match="obstacles has 1 non-finite values"):
        bad = o.detach().clone()
        bad[0, 3, 1] = float("nan")
        refine_differentiable(w, bad, p)
    with pytest.raises(ConfigError, match="TRACK_S and TRACK_D > 0"):
        refine_differentiable(w.detach() * torch.tensor([0.0] + [1.0] * 7, dtype=torch.float64), o, p)
    with pytest.raises(ShapeError, match="output must be 'xy' or 'sd'"):
        refine_differentiable(w, o, p, output="st")


def test_failed_solve_returns_the_reference_with_zero_gradients():
    frame = straight_frame()
    p = problem_with_obstacles(8, frame, [(10.0, 2.0)], speed=15.0, stop_s=3.0, accel_min=-3.0)
    w, o = inputs(p)
    out, info = refine_differentiable(w, o, p, TIGHT, return_info=True)
    assert "infeasible" in info.fallback_reason
    np.testing.assert_allclose(out.detach().numpy(), p.reference.xy, atol=1e-9)
    out.sum().backward()
    assert torch.all(w.grad == 0.0) and torch.all(o.grad == 0.0)


def test_float32_inputs_give_float32_outputs():
    p = problem_with_obstacles(8, straight_frame(), [(10.0, 2.0)])
    w = torch.tensor(TIGHT.weight_vector(), dtype=torch.float32, requires_grad=True)
    o = torch.tensor(p.obstacles, dtype=torch.float32, requires_grad=True)
    out = refine_differentiable(w, o, p, TIGHT)
    assert out.dtype == torch.float32
    out.sum().backward()
    assert w.grad.dtype == torch.float32 and torch.isfinite(o.grad).all()


# --------------------------------------------------------------------- module
def test_module_learns_cost_weights_from_a_demonstration():
    """DIPP-style imitation: recover weights that reproduce a demonstration made with other weights."""
    frame = curved_frame()
    p = problem_with_obstacles(15, frame, [(14.0, 2.2)])
    expert = RefineConfig(track_d=0.2, lateral_rate=5.0, eps_abs=1e-8, eps_rel=1e-8)
    w_expert = torch.tensor(expert.weight_vector(), dtype=torch.float64)
    demo = refine_differentiable(w_expert, torch.tensor(p.obstacles), p, expert).detach()
    layer = DifferentiableQP(RefineConfig(eps_abs=1e-8, eps_rel=1e-8))
    opt = torch.optim.Adam(layer.parameters(), lr=0.1)
    losses = []
    for _ in range(25):
        loss = ((layer(p) - demo) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.2 * losses[0]
    assert torch.all(layer.weights > 0)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # cvxpylayers' own numpy-2 copy warning
def test_cvxpylayer_reference_statement_agrees_in_the_forward_pass():
    """The cvxpylayers statement solves the same QP (its default solver: diffcp's Clarabel path stops
    "AlmostSolved" 1e-4 m off on this QP; gradients: the gradcheck below)."""
    pytest.importorskip("cvxpylayers")
    from planners.differentiable import build_cvxpylayer
    p = problem_with_obstacles(10, curved_frame(), [(9.0, 2.2)])
    w, o = inputs(p)
    layer = build_cvxpylayer(p, TIGHT)
    ours = refine_differentiable(w, o, p, TIGHT, output="sd")
    np.testing.assert_allclose(layer(w, o).detach().numpy(), ours.detach().numpy(), atol=1e-5)


def stopping_problem(f=8, v0=4.0, stop_at=3.0) -> RefineProblem:
    """A reference braking to rest at s = stop_at (quintic stop, then held) on the curved frame, with an obstacle
    2 m left of its rest point: the plan is held at the rest point and its heading band binds."""
    from coplan.candidates import polyval, quintic_coefficients

    frame = curved_frame()
    t = DT * np.arange(0, f + 1)
    c = quintic_coefficients(0.0, v0, 0.0, stop_at, 0.0, 0.0, 2.0 * stop_at / v0)
    tc = np.minimum(t, 2.0 * stop_at / v0)
    s = polyval(c, tc)
    xy, heading = frame.to_cartesian(s, np.zeros_like(s))
    states = np.zeros((f + 1, len(PlanState)))
    states[:, :2], states[:, PlanState.HEADING] = xy, heading
    states[:, PlanState.SPEED], states[:, PlanState.ACCEL] = polyval(c, tc, 1), polyval(c, tc, 2)
    obstacle = frame.to_cartesian(np.array([stop_at + 0.5]), np.array([2.0]))[0]
    return RefineProblem.create(Trajectory(states[1:], DT), states[0], frame=frame, left=1.5, right=1.5,
                                obstacles=np.repeat(obstacle[None], f, axis=1), obstacle_radii=1.0)


@pytest.mark.slow  # ~18 s; the default run keeps the smaller gradchecks and the finite-difference checks
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # cvxpylayers' own numpy-2 copy warning
def test_cvxpylayer_gradcheck_with_the_heading_band_and_the_stop_hold_active():
    """cvxpylayers solves the statement, heading band and stop hold included, and its gradients are right."""
    pytest.importorskip("cvxpylayers")
    from planners.differentiable import build_cvxpylayer
    from planners.refine.problem import Block
    p = stopping_problem()
    refiner = QPRefiner(TIGHT)
    data = refiner.assemble(p)
    _, y, info, polished = refiner.solve_data(data)
    assert info.fallback_reason is None and polished and data.lin.s_rest is not None
    lay = data.layout
    assert np.abs(y[np.concatenate([lay.r_head_hi, lay.r_head_lo])]).max() > 1e-6  # the heading band binds
    assert y[lay.r_box[Block.S]].max() > 1e-6  # the rest point holds the plan
    w, o = inputs(p)
    ours = lambda w_, o_: refine_differentiable(w_, o_, p, TIGHT, output="sd")  # noqa: E731
    for cfg in (dataclasses.replace(TIGHT, max_heading_deviation=None),
                dataclasses.replace(TIGHT, hold_reference_stop=False)):
        moved = refine_differentiable(w, o, p, cfg, output="sd") - ours(w, o)
        assert float(moved.detach().abs().max()) > 0.1  # both matter
    # SCS converged to 1e-14, so that central differences of the forward (eps = 1e-6) are good to ~1e-6
    layer = build_cvxpylayer(p, TIGHT, solver_args={"solve_method": "SCS", "eps_abs": 1e-14, "eps_rel": 1e-14,
                                                    "max_iters": 500000})
    np.testing.assert_allclose(layer(w, o).detach().numpy(), ours(w, o).detach().numpy(), atol=1e-9)
    assert torch.autograd.gradcheck(layer, (w, o), eps=1e-6, atol=1e-5, rtol=1e-4)
    for got, want in zip(torch.autograd.functional.jacobian(layer, (w, o)),
                         torch.autograd.functional.jacobian(ours, (w, o))):
        np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-5)  # the KKT layer's gradients


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # cvxpylayers' own numpy-2 copy warning
def test_cvxpylayer_failure_raises_solver_error_instead_of_returning_garbage():
    pytest.importorskip("cvxpylayers")
    from planners.differentiable import build_cvxpylayer
    p = problem_with_obstacles(8, straight_frame(), [(10.0, 2.0)], speed=15.0, stop_s=3.0, accel_min=-3.0)
    w, o = inputs(p)
    for solver_args in (None, {"solve_method": "Clarabel"}):  # SCS reports infeasible; Clarabel's answer is checked
        layer = build_cvxpylayer(p, TIGHT, solver_args=solver_args)
        with pytest.raises(SolverError, match="no fallback"):
            layer(w, o)


# --------------------------------------------------------- obstacle weights (slack prices)
def priced_problem(f=8):
    """An obstacle on the reference's path with a cheap clearance (slack weight 2 /m): the plan gives way only
    partly, so the slack, and with it the plan, depends on the obstacle's weight."""
    p = problem_with_obstacles(f, straight_frame(), [(1.0 + 8.0 * DT * 4, 0.3)])
    return dataclasses.replace(p, obstacle_weights=np.array([0.7]))


def cheap_slack_weights():
    w = TIGHT.weight_vector()
    w[CostWeight.SLACK] = 2.0
    return torch.tensor(w, dtype=torch.float64)


def test_gradcheck_obstacle_weights_where_the_slack_is_active():
    p = priced_problem()
    refiner = QPRefiner(TIGHT)
    w = cheap_slack_weights()
    data = refiner.assemble(p, weights=w.numpy())
    z, _, info, _ = refiner.solve_data(data)
    assert info.fallback_reason is None and z[data.layout.ix_sl].max() > 1e-2  # the clearance is not kept
    o = torch.tensor(p.obstacles, dtype=torch.float64)
    fn = lambda ow_: refine_differentiable(w, o, p, TIGHT, refiner=refiner, output="sd",  # noqa: E731
                                           obstacle_weights=ow_)
    ow = torch.tensor([0.7], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(fn, (ow,), eps=1e-6, atol=1e-6, rtol=1e-4)
    assert torch.autograd.functional.jacobian(fn, ow).abs().max() > 1e-2  # the price of clearance moves the plan


def test_obstacle_weights_equal_to_the_problem_give_the_same_plan():
    p = priced_problem()
    w, o = cheap_slack_weights(), torch.tensor(p.obstacles, dtype=torch.float64)
    plain = refine_differentiable(w, o, p, TIGHT, output="sd")
    priced = refine_differentiable(w, o, p, TIGHT, output="sd",
                                   obstacle_weights=torch.tensor([0.7], dtype=torch.float64))
    torch.testing.assert_close(plain, priced, rtol=0, atol=1e-9)


def unavoidable_problem(f=8):
    return problem_with_obstacles(f, straight_frame(), [(1.0 + 8.0 * DT * 2, 0.0)], left=0.5, right=0.5)


@pytest.mark.parametrize("value, match", [
    (torch.tensor([0.5, 0.5], dtype=torch.float64), "obstacle_weights must have shape \\[A=1\\]"),
    (torch.tensor([1.5], dtype=torch.float64), "must be finite and in \\[0, 1\\]"),
    (torch.tensor([0.0], dtype=torch.float64), "zero exactly where problem.obstacle_weights is zero"),
    (torch.tensor([0.5], dtype=torch.float32), "dtype of obstacles"),
    (np.array([0.5]), "must be a torch.Tensor"),
])
def test_obstacle_weights_are_checked(value, match):
    p = unavoidable_problem()
    w, o = inputs(p)
    with pytest.raises(ShapeError, match=match):
        refine_differentiable(w, o, p, TIGHT, obstacle_weights=value)
