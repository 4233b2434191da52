"""The refinement QP of :mod:`planners.refine.problem` in cvxpy: user terms, other solvers, the cvxpylayers form.

:func:`cvxpy_statement` writes the statement's QP data (:func:`~planners.refine.problem.assemble`:
the same P, q, A, l, u that OSQP gets, heading band and stop hold included) as a cvxpy problem
over ``z`` [n], with the blocks of ``z`` named (:class:`QPVariables`), so that nothing is stated
twice and the cvxpy problem cannot drift from the one ``plan()`` solves:

    min  0.5 sum_i P_ii z_i^2 + q'z
    s.t. A_eq z = l_eq,   A_lo z >= l_lo,   A_hi z <= u_hi           (rows with a finite bound)
         g_s,j s_k(j) + g_d,j d_k(j) + sigma_j >= b_j                 (the used clearance slots j)

With ``parametric=True`` the cost weights [W] and the clearance rows (g_s, g_d, b) [Q] are
``cvxpy.Parameter``\\ s (a DPP problem: the form ``planners.differentiable.build_cvxpylayer``
hands to cvxpylayers); the rest are constants of the problem. :func:`build_cvxpy_problem` is the
extension point for user constraints and costs, :func:`solve_cvxpy` / :func:`refine_cvxpy` solve
it with any cvxpy solver (default CLARABEL) and fall back like ``QPRefiner``.
"""
from __future__ import annotations

import time
from typing import Any, Callable, NamedTuple

import cvxpy as cp
import numpy as np

from coplan.types import SolverInfo, Trajectory

from planners.refine.problem import (
    Block, CostWeight, Layout, QPData, QPSolution, RefineConfig, RefineProblem, assemble, refined_trajectory,
    solution,
)

__all__ = ["QPVariables", "CvxpyStatement", "cvxpy_statement", "build_cvxpy_problem", "solve_cvxpy", "refine_cvxpy"]


class QPVariables(NamedTuple):
    """The blocks of ``z`` in :func:`cvxpy_statement` (cvxpy expressions, [F] each, slack [F*m])."""

    s: Any  # arc length [m]
    d: Any  # lateral offset [m]
    slack: Any  # clearance slacks [m]
    speed: Any  # s' [m/s]
    accel: Any  # s'' [m/s^2]
    jerk: Any  # s''' [m/s^3]
    lateral_rate: Any  # d' [m/s]
    lateral_accel: Any  # d'' [m/s^2]
    z: Any  # the cvxpy Variable [n] they are slices of (Layout order)


class CvxpyStatement(NamedTuple):
    """What :func:`cvxpy_statement` returns."""

    problem: Any  # cvxpy.Problem
    variables: QPVariables
    parameters: tuple  # parametric: (weights [W], g_s [Q], g_d [Q], b [Q]) or (weights,) when Q = 0; else ()
    used: np.ndarray  # [Q] the clearance slots with a row (indices into F*m), the order of g_s, g_d, b
    rows: dict  # constraint name -> (cvxpy constraint, QP rows [R], sign): y[rows] = sign * dual


def cvxpy_statement(data: QPData, config: RefineConfig, *, parametric: bool = False,
                    extra_cost: Callable[[QPVariables], Any] | None = None,
                    extra_constraints: Callable[[QPVariables], list] | None = None) -> CvxpyStatement:
    """The QP data ``data`` (of ``config``'s statement) as a cvxpy problem; see the module doc.

    ``parametric``: weights and clearance rows become parameters (values set to ``data``'s when
    ``data`` was assembled with the config's weights). ``extra_cost(v)`` / ``extra_constraints(v)``
    add terms over the named blocks ``v`` (:class:`QPVariables`).
    """
    layout = data.layout
    f, n = layout.f, layout.n
    z = cp.Variable(n, name="z")
    block = {b: z[int(b) * f:(int(b) + 1) * f] for b in Block}
    v = QPVariables(s=block[Block.S], d=block[Block.D], slack=z[len(Block) * f:], speed=block[Block.SPEED],
                    accel=block[Block.ACCEL], jerk=block[Block.JERK], lateral_rate=block[Block.LATERAL_RATE],
                    lateral_accel=block[Block.LATERAL_ACCEL], z=z)
    used = np.flatnonzero(data.lin.slot_agent >= 0)
    g_s, g_d, b = data.a_values[layout.a_pos_gs[used]], data.a_values[layout.a_pos_gd[used]], data.l[layout.r_obs[used]]
    # cost: 0.5 z'Pz + q'z, P diagonal
    if parametric:
        weights = cp.Parameter(len(CostWeight), nonneg=True, name="weights", value=config.weight_vector())
        parameters = (weights,)
        cost = 0.5 * config.slack_quadratic * _squares(layout.p_const, z)
        for i in CostWeight:  # P = sum_i w_i P_i, q = sum_i w_i q_i
            cost = cost + weights[int(i)] * (0.5 * _squares(layout.p_basis[i], z) + data.q_basis[i] @ z)
        if used.size:
            g_s, g_d, b = (cp.Parameter(used.size, name=name, value=value)
                           for name, value in (("g_s", g_s), ("g_d", g_d), ("b", b)))
            parameters += (g_s, g_d, b)
    else:
        parameters = ()
        cost = 0.5 * _squares(data.p_values, z) + data.q @ z
    # rows: equalities, finite lower / upper bounds, then the clearance slots
    a = data.a_matrix().tocsr()
    obstacle = np.zeros(layout.num_rows, dtype=bool)
    obstacle[layout.r_obs] = True
    eq = layout.equality
    lower = np.flatnonzero(np.isfinite(data.l) & ~eq & ~obstacle)
    upper = np.flatnonzero(np.isfinite(data.u) & ~eq & ~obstacle)
    eq = np.flatnonzero(eq)
    rows = {"equality": (a[eq] @ z == data.l[eq], eq, 1.0),
            "lower": (a[lower] @ z >= data.l[lower], lower, -1.0),
            "upper": (a[upper] @ z <= data.u[upper], upper, 1.0)}
    if used.size:
        k = layout.slot_step[used]
        rows["clearance"] = (cp.multiply(g_s, v.s[k]) + cp.multiply(g_d, v.d[k]) + v.slack[used] >= b,
                             layout.r_obs[used], -1.0)
    constraints = [c for c, _, _ in rows.values()]
    if extra_cost is not None:
        cost = cost + extra_cost(v)
    if extra_constraints is not None:
        constraints += list(extra_constraints(v))
    return CvxpyStatement(cp.Problem(cp.Minimize(cost), constraints), v, parameters, used, rows)


def _squares(diagonal: np.ndarray, z):
    """``sum_i diagonal_i z_i^2`` over the nonzero entries (small cones for conic solvers; 0 when none)."""
    nz = np.flatnonzero(diagonal)
    return cp.sum_squares(cp.multiply(np.sqrt(diagonal[nz]), z[nz])) if nz.size else 0.0


def build_cvxpy_problem(problem: RefineProblem, config: RefineConfig | None = None, *,
                        extra_cost: Callable[[QPVariables], Any] | None = None,
                        extra_constraints: Callable[[QPVariables], list] | None = None):
    """The refinement QP stated in cvxpy: ``(cvxpy.Problem, QPVariables)``.

    The same problem :class:`~planners.refine.osqp.QPRefiner` solves (built from the same QP
    data, :func:`cvxpy_statement`), and the place to add your own terms. cvxpy problems are
    immutable (``problem.constraints += [...]`` raises AttributeError in cvxpy 1.9: the property
    has no setter); add terms through the hooks, or build a new problem from the parts:

        >>> prob, v = build_cvxpy_problem(p, cfg,
        ...     extra_cost=lambda v: 5.0 * cp.sum_squares(v.d[-5:]),          # settle laterally
        ...     extra_constraints=lambda v: [v.s[-1] >= v.s[0] + 20.0])       # progress >= 20 m
        >>> prob.solve(solver=cp.CLARABEL)
        >>> # the same without hooks:
        >>> prob2 = cp.Problem(cp.Minimize(prob.objective.expr + 5.0 * cp.sum_squares(v.d[-5:])),
        ...                    prob.constraints + [v.s[-1] >= v.s[0] + 20.0])
        >>> traj = frenet_to_trajectory(p.frame, v.s.value, v.d.value, p.current, p.dt)

    (:func:`refine_cvxpy` builds, solves and converts in one call.)
    """
    config = RefineConfig() if config is None else config
    statement = _statement(problem, config, extra_cost, extra_constraints)[0]
    return statement.problem, statement.variables


def _statement(problem, config, extra_cost, extra_constraints) -> tuple[CvxpyStatement, QPData]:
    problem.validate()
    data = assemble(problem, Layout(problem.num_steps, problem.dt, int(config.obstacles_per_step)), config)
    return cvxpy_statement(data, config, extra_cost=extra_cost, extra_constraints=extra_constraints), data


def solve_cvxpy(problem: RefineProblem, config: RefineConfig | None = None, *, solver: str | None = None,
                extra_cost: Callable[[QPVariables], Any] | None = None,
                extra_constraints: Callable[[QPVariables], list] | None = None,
                **solve_kwargs: Any) -> QPSolution:
    """Build and solve the cvxpy statement (default solver CLARABEL): a ``QPSolution`` like ``QPRefiner.solve``.

    ``y`` holds the duals of the statement's rows in OSQP's sign convention (0 for rows without a
    finite bound); on failure s, d are the reference's and ``info.fallback_reason`` says why.
    """
    config = RefineConfig() if config is None else config
    t_start = time.perf_counter()
    statement, data = _statement(problem, config, extra_cost, extra_constraints)
    prob, z = statement.problem, statement.variables.z
    solver = cp.CLARABEL if solver is None else solver
    name = f"cvxpy-{str(solver).lower()}"
    nan_z, nan_y = np.full(data.layout.n, np.nan), np.full(data.layout.num_rows, np.nan)
    try:
        prob.solve(solver=solver, **solve_kwargs)
    except Exception as exc:  # noqa: BLE001 -- a solver failure must become a fallback
        info = SolverInfo(solver=name, status="error", converged=False, solve_time=time.perf_counter() - t_start,
                          fallback_reason=f"cvxpy raised {type(exc).__name__}: {exc}")
        return solution(data, nan_z, nan_y, info)
    stats = prob.solver_stats
    iters = int(stats.num_iters) if stats is not None and stats.num_iters is not None else 0
    elapsed = time.perf_counter() - t_start
    if not (prob.status == cp.OPTIMAL and z.value is not None and bool(np.all(np.isfinite(z.value)))):
        info = SolverInfo(solver=name, status=str(prob.status), converged=False, iterations=iters,
                          solve_time=elapsed, fallback_reason=f"cvxpy status '{prob.status}'")
        return solution(data, nan_z, nan_y, info)
    y = np.zeros(data.layout.num_rows)
    for constraint, rows, sign in statement.rows.values():
        if constraint.dual_value is not None:
            y[rows] += sign * np.asarray(constraint.dual_value, np.float64).reshape(-1)
    info = SolverInfo(solver=name, status=str(prob.status), converged=True, iterations=iters, solve_time=elapsed)
    return solution(data, np.asarray(z.value, np.float64), y, info)


def refine_cvxpy(problem: RefineProblem, config: RefineConfig | None = None, *, solver: str | None = None,
                 extra_cost: Callable[[QPVariables], Any] | None = None,
                 extra_constraints: Callable[[QPVariables], list] | None = None,
                 **solve_kwargs: Any) -> tuple[Trajectory, SolverInfo]:
    """:func:`solve_cvxpy` converted to a trajectory [F,6] (the reference on failure), and the SolverInfo."""
    sol = solve_cvxpy(problem, config, solver=solver, extra_cost=extra_cost, extra_constraints=extra_constraints,
                      **solve_kwargs)
    return refined_trajectory(problem, sol, "refine_cvxpy output")
