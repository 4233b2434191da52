"""Differentiable QP refinement: torch gradients of the refined plan w.r.t. cost weights and predictions.

The layer solves exactly the QP of :mod:`planners.refine.problem` (the same statement, through the
same OSQP refiner, :class:`~planners.refine.osqp.QPRefiner`) and differentiates its solution
implicitly through the KKT conditions of the active set (OptNet-style):

    min 0.5 z'Pz + q'z  s.t.  l <= Az <= u,   OSQP's duals y: y_i > 0 upper bound active, y_i < 0 lower.

With the active rows ``A_a z = b_a`` (b = u or l by the sign of y; the chain equalities are always
active) the KKT system is ``[[P, A_a'], [A_a, 0]] [dz; dy_a] = -[dP z + dq + dA_a' y_a; dA_a z - db_a]``.
The backward pass solves the (symmetric) system once for the incoming gradient g,
``K [w_z; w_y] = [g; 0]``, and reads off ``dL/dq = -w_z``, ``dL/dP = -w_z z'`` (symmetrised onto the
stored upper triangle), ``dL/dA_a = -(y_a w_z' + w_y z')`` and ``dL/db_a = w_y``. K (n + active rows,
about 400 for F = 25) is factorised with sparse LU (SuperLU); when the active rows are linearly
dependent (e.g. standing at the stop line with the speed bound active too) it falls back to dense
least squares, which still gives the unique primal part of the gradient.

The forward needs the exact active set: polishing is forced on, and when OSQP's polish does not
take, the KKT system of the active set guessed from the ADMM iterate is solved directly
(``active_set_solve``); if even that is inconsistent the SolverInfo status says the gradient is
approximate.

The QP data are built in torch from the inputs, so autograd chains through them:
``P = sum_i w_i P_i`` and ``q = sum_i w_i q_i`` (the cost is linear in the weights), and the
collision half-planes ``g_s s_k + g_d d_k + sigma >= b`` are computed from the predicted obstacle
positions with the same function as the numpy QP, so gradients w.r.t. the predictions flow through
the separating direction ``(p_ref - o)/|p_ref - o|`` and the offset of each half-plane (only through
the offset where the direction is a decided yield / side-step one). Which obstacle fills which
slot, and those decisions, are discrete and carry no gradient (piecewise constant).

Gradients are exact where the active set is stable (strict complementarity); at a change of the
active set the layer returns the one-sided derivative of the active set OSQP found.

Why this method (see ``bench/bench_refine.py``): on the full-size problem the KKT backward matches
central finite differences (relative error ~1e-5, limited by the finite differences), costs
about 1 ms, and needs nothing beyond scipy. OSQP's own ``adjoint_derivative_compute`` gives the
same numbers at a similar cost but only after a solve in its own workspace (and OSQP's bundled
torch module returns NaN gradients for ``x.sum()`` losses). cvxpylayers 1.2 on the same statement
(:func:`build_cvxpylayer`, heading band and stop hold included) passes gradcheck on a small problem
and agrees with this layer to ~1e-4 on the full one, but only with diffcp's exact "dense" adjoint,
at 60-500x the cost (diffcp's default "lsqr" adjoint is 10x slower than this layer and off by O(1)
here), and it needs a compilation per problem.
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import torch

from coplan.errors import ConfigError, ShapeError, SolverError
from coplan.geometry import FrenetFrame
from coplan.types import SolverInfo

from planners.refine.kkt import active_set_solve, kkt_matrix, kkt_solve
from planners.refine.osqp import QPRefiner
from planners.refine.problem import (
    Block, CostWeight, Layout, RefineConfig, RefineProblem, assemble, frenet_jacobian, reference_primal, slot_rows,
)

__all__ = ["DifferentiableQP", "refine_differentiable", "qp_solve", "frenet_to_cartesian", "build_cvxpylayer"]

logger = logging.getLogger(__name__)

_ACTIVE_TOL = 1e-9  # |y| above this (relative to max(1, |y|_inf)) marks an active row


# ------------------------------------------------------------------ QP autograd
class _QPContext:
    """Non-tensor arguments of the QP function: the layout, the solver and the outcome of the forward."""

    def __init__(self, refiner: QPRefiner, data, frame: FrenetFrame | None):
        self.refiner = refiner
        self.data = data
        self.frame = frame
        self.info: SolverInfo | None = None


def _kkt_backward(data, z, y, grad_z):
    """Implicit-function adjoint of the QP solution: grads of (p_values, q, a_values, l, u)."""
    layout = data.layout
    n = layout.n
    scale = max(1.0, float(np.max(np.abs(y)))) if y.size else 1.0
    eq = layout.equality
    upper = (y > _ACTIVE_TOL * scale) & ~eq
    lower = (y < -_ACTIVE_TOL * scale) & ~eq
    active = np.flatnonzero(upper | lower | eq)
    kkt = kkt_matrix(data, active)
    sol = kkt_solve(kkt, np.concatenate([grad_z, np.zeros(active.size)]), num_primal=n)
    w_z = sol[:n]
    w_y = np.zeros(layout.num_rows)
    w_y[active] = sol[n:]
    grad_q = -w_z
    rr, cc = layout.p_rows, layout.p_cols
    grad_p = np.where(rr == cc, -w_z[rr] * z[cc], -(w_z[rr] * z[cc] + w_z[cc] * z[rr]))
    ar, ac = layout.a_rows, layout.a_cols
    grad_a = -(y[ar] * w_z[ac] + w_y[ar] * z[ac])
    # equality rows: l = u = b, the gradient goes to the side the multiplier's sign names
    grad_l = np.where(lower | (eq & (y < 0.0)), w_y, 0.0)
    grad_u = np.where(upper | (eq & (y >= 0.0)), w_y, 0.0)
    return grad_p, grad_q, grad_a, grad_l, grad_u


class _QPFunction(torch.autograd.Function):
    """z = argmin of the layout's QP for data (p_values, q, a_values, l, u); backward by KKT."""

    @staticmethod
    def forward(ctx, p_values, q, a_values, l, u, qctx: _QPContext):
        num = lambda t: t.detach().cpu().double().numpy()  # noqa: E731
        data = dataclasses.replace(qctx.data, p_values=num(p_values), q=num(q), a_values=num(a_values),
                                   l=num(l), u=num(u))
        z, y, info, polished = qctx.refiner.solve_data(data, frame=qctx.frame)
        layout = data.layout
        ctx.failed = info.fallback_reason is not None
        if ctx.failed:
            z = reference_primal(data.lin, layout)
            y = np.zeros(layout.num_rows)
        elif not polished:
            # OSQP's polish did not take: solve the KKT system of its active set ourselves
            z, y, exact = active_set_solve(data, z, y)
            if not exact:
                logger.debug("differentiable QP: active set not exact (%s); gradients are approximate", info.status)
                info = dataclasses.replace(info, status=f"{info.status}; active set inexact, gradient approximate")
        qctx.info = info
        ctx.data = data
        ctx.zy = (z, y)
        return torch.as_tensor(z, dtype=q.dtype, device=q.device)

    @staticmethod
    def backward(ctx, grad_z):
        data = ctx.data
        z, y = ctx.zy
        like = grad_z
        if ctx.failed:
            zeros = [torch.zeros(shape, dtype=like.dtype, device=like.device)
                     for shape in (data.p_values.shape, z.shape, data.a_values.shape, y.shape, y.shape)]
            return (*zeros, None)
        grads = _kkt_backward(data, z, y, grad_z.detach().cpu().double().numpy())
        out = [torch.as_tensor(g, dtype=like.dtype, device=like.device) for g in grads]
        return (*out, None)


def qp_solve(p_values: torch.Tensor, q: torch.Tensor, a_values: torch.Tensor, l: torch.Tensor, u: torch.Tensor,
             refiner: QPRefiner, data) -> tuple[torch.Tensor, SolverInfo]:
    """Differentiable solve of a refinement QP given its data on the layout of ``data`` (low level).

    ``p_values`` [nnzP] (upper triangle, CSC order), ``q`` [n], ``a_values`` [nnzA], ``l``, ``u`` [rows]
    replace the numbers of ``data`` (from ``QPRefiner.assemble``). Returns (z [n], SolverInfo).
    """
    qctx = _QPContext(refiner, data, None)
    z = _QPFunction.apply(p_values, q, a_values, l, u, qctx)
    return z, qctx.info


# ------------------------------------------------------------- Frenet -> global
class _FrenetToCartesian(torch.autograd.Function):
    @staticmethod
    def forward(ctx, s, d, frame: FrenetFrame):
        s_np, d_np = s.detach().cpu().double().numpy(), d.detach().cpu().double().numpy()
        xy, _ = frame.to_cartesian(s_np, d_np)
        ctx.frame, ctx.sd = frame, (s_np, d_np)
        return torch.as_tensor(xy, dtype=s.dtype, device=s.device)

    @staticmethod
    def backward(ctx, grad_xy):
        j_s, j_d = frenet_jacobian(ctx.frame, *ctx.sd)
        g = grad_xy.detach().cpu().double().numpy()
        grad_s = torch.as_tensor((g * j_s).sum(-1), dtype=grad_xy.dtype, device=grad_xy.device)
        grad_d = torch.as_tensor((g * j_d).sum(-1), dtype=grad_xy.dtype, device=grad_xy.device)
        return grad_s, grad_d, None


def frenet_to_cartesian(frame: FrenetFrame, s: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Differentiable ``frame.to_cartesian``: s, d [...] -> xy [...,2] (exact Jacobian, ``frenet_jacobian``)."""
    return _FrenetToCartesian.apply(s, d, frame)


# ------------------------------------------------------------------- the layer
def _check_obstacle_weights(obstacle_weights, obstacles, problem: RefineProblem):
    a = problem.num_obstacles
    if not isinstance(obstacle_weights, torch.Tensor):
        raise ShapeError(f"obstacle_weights must be a torch.Tensor [A={a}], got {type(obstacle_weights).__name__}")
    if tuple(obstacle_weights.shape) != (a,):
        raise ShapeError(f"obstacle_weights must have shape [A={a}] (one per obstacle), "
                         f"received shape {list(obstacle_weights.shape)}")
    if obstacle_weights.dtype != obstacles.dtype:
        raise ShapeError(f"obstacle_weights must have the dtype of obstacles ({obstacles.dtype}), "
                         f"received {obstacle_weights.dtype}")
    w = obstacle_weights.detach()
    if not bool(torch.isfinite(w).all()) or bool(((w < 0) | (w > 1)).any()):
        raise ShapeError(f"obstacle_weights must be finite and in [0, 1], received {w.tolist()}")
    if not np.array_equal(w.cpu().double().numpy() > 0, problem.obstacle_weights > 0):
        raise ShapeError("obstacle_weights must be zero exactly where problem.obstacle_weights is zero "
                         "(the zero rows are left out of the QP)")


def _check_inputs(weights, obstacles, problem: RefineProblem):
    if not isinstance(problem, RefineProblem):
        raise ShapeError(f"problem must be a RefineProblem, got {type(problem).__name__}")
    w_count = len(CostWeight)
    if not isinstance(weights, torch.Tensor):
        raise ShapeError(f"weights must be a torch.Tensor [{w_count}] (CostWeight order), got {type(weights).__name__}")
    if weights.shape != (w_count,):
        raise ShapeError(f"weights must have shape [{w_count}] (one per CostWeight: "
                         f"{', '.join(c.name for c in CostWeight)}), received shape {list(weights.shape)}")
    a, f = problem.num_obstacles, problem.num_steps
    if not isinstance(obstacles, torch.Tensor):
        raise ShapeError(f"obstacles must be a torch.Tensor [A={a},F={f},2], got {type(obstacles).__name__}")
    if tuple(obstacles.shape) != (a, f, 2):
        raise ShapeError(f"obstacles must have shape [A={a},F={f},2] (the problem has {a} obstacles over {f} steps), "
                         f"received shape {list(obstacles.shape)}")
    for name, t in (("weights", weights), ("obstacles", obstacles)):
        if not t.dtype.is_floating_point:
            raise ShapeError(f"{name} must be floating point, received {t.dtype}")
        bad = ~torch.isfinite(t.detach())
        if bad.any():
            raise ShapeError(f"{name} has {int(bad.sum())} non-finite values")
    if weights.dtype != obstacles.dtype:
        raise ShapeError(f"weights and obstacles must share a dtype, received {weights.dtype} and {obstacles.dtype}")
    if bool((weights.detach()[[CostWeight.TRACK_S, CostWeight.TRACK_D]] <= 0).any()) or bool((weights.detach() < 0).any()):
        raise ConfigError("weights must be >= 0 with TRACK_S and TRACK_D > 0 (the QP must stay strictly convex), "
                          f"received {weights.detach().tolist()}")


def refine_differentiable(weights: torch.Tensor, obstacles: torch.Tensor, problem: RefineProblem,
                          config: RefineConfig | None = None, *, output: str = "xy",
                          refiner: QPRefiner | None = None, return_info: bool = False,
                          obstacle_weights: torch.Tensor | None = None):
    """Refine ``problem`` with the QP and return a plan torch can differentiate.

    Args:
        weights:   [W] cost weights in :class:`~planners.refine.problem.CostWeight` order (``config.weight_vector()``
                   gives the defaults); ``requires_grad`` as you like.
        obstacles: [A,F,2] predicted obstacle centres [m] (replaces ``problem.obstacles``; radii and
                   weights stay the problem's).
        problem:   the :class:`~planners.refine.problem.RefineProblem`.
        config:    geometry and OSQP settings (its weight fields are ignored; polishing is forced on,
                   the backward pass needs the exact active set).
        output:    ``"xy"`` -> [F,2] global positions [m]; ``"sd"`` -> [F,2] Frenet (s, d) [m].
        refiner:   reuse a :class:`~planners.refine.osqp.QPRefiner` (its OSQP workspace and warm start).
        return_info: also return the SolverInfo.
        obstacle_weights: [A] weights in [0, 1] (e.g. the mode probabilities) replacing
                   ``problem.obstacle_weights`` in the slack prices, so gradients reach them too;
                   zero exactly where the problem's are. None: the problem's, no gradient.
    Returns:
        [F,2] tensor of the dtype of ``weights`` (and the SolverInfo). When the solve fails the
        reference is returned with zero gradients and the info's ``fallback_reason`` says why.

    Example (learn the weights from a demonstration, DIPP-style):
        >>> log_w = torch.tensor(np.log(RefineConfig().weight_vector()), requires_grad=True)
        >>> opt = torch.optim.Adam([log_w], lr=0.05)
        >>> for problem, demo_xy in demonstrations:                  # demo_xy [F,2] tensor
        ...     xy = refine_differentiable(log_w.exp(), torch.from_numpy(problem.obstacles), problem)
        ...     loss = ((xy - demo_xy) ** 2).sum()
        ...     opt.zero_grad(); loss.backward(); opt.step()
    """
    problem.validate()
    _check_inputs(weights, obstacles, problem)
    if obstacle_weights is not None:
        _check_obstacle_weights(obstacle_weights, obstacles, problem)
    if output not in ("xy", "sd"):
        raise ShapeError(f"output must be 'xy' or 'sd', received {output!r}")
    if refiner is None:
        cfg = RefineConfig() if config is None else config
        refiner = QPRefiner(dataclasses.replace(cfg, polish=True))
    elif not refiner.config.polish:
        raise ConfigError("refine_differentiable needs a QPRefiner with RefineConfig.polish=True")
    w_np = weights.detach().cpu().double().numpy()
    o_np = obstacles.detach().cpu().double().numpy()
    data = refiner.assemble(problem, weights=w_np, obstacles=o_np)
    layout, lin = data.layout, data.lin
    dtype, device = weights.dtype, weights.device
    as_t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
    p_values = weights @ as_t(layout.p_basis) + refiner.config.slack_quadratic * as_t(layout.p_const)
    q = weights @ as_t(data.q_basis)
    a_values = as_t(data.a_values)
    l = as_t(data.l)
    used = np.flatnonzero(lin.slot_agent >= 0)
    if used.size and obstacle_weights is not None:
        # slot j's slack price is w_slack * weight of its obstacle (q_basis holds the numpy weights)
        slot_w = as_t(lin.slot_weight).index_put((torch.as_tensor(used),),
                                                 obstacle_weights[torch.as_tensor(lin.slot_agent[used])])
        q = q.index_put((torch.as_tensor(layout.ix_sl),), weights[CostWeight.SLACK] * slot_w)
    if used.size:
        g_s, g_d, b = slot_rows(torch, lin, layout, obstacles, used, convert=as_t)
        a_values = a_values.index_put((torch.as_tensor(layout.a_pos_gs[used]),), g_s)
        a_values = a_values.index_put((torch.as_tensor(layout.a_pos_gd[used]),), g_d)
        l = l.index_put((torch.as_tensor(layout.r_obs[used]),), b)
    qctx = _QPContext(refiner, data, problem.frame)
    z = _QPFunction.apply(p_values, q, a_values, l, as_t(data.u), qctx)
    info = qctx.info
    if info.fallback_reason is not None:
        logger.warning("differentiable refinement fell back to the reference (zero gradients): %s",
                       info.fallback_reason)
    s, d = z[layout.ix[Block.S]], z[layout.ix[Block.D]]
    out = torch.stack([s, d], dim=-1) if output == "sd" else frenet_to_cartesian(problem.frame, s, d)
    return (out, info) if return_info else out


class DifferentiableQP(torch.nn.Module):
    """The differentiable refinement as a module with learnable, positive cost weights.

    ``log_weights`` [W] is the parameter (weights = exp(log_weights), so they stay positive); the
    OSQP workspace is built once and warm-started across calls.

    Example:
        >>> layer = DifferentiableQP(RefineConfig())
        >>> xy = layer(problem)                                   # [F,2], grads flow to layer.log_weights
        >>> xy = layer(problem, torch.from_numpy(pred).requires_grad_())   # ... and to the predictions
    """

    def __init__(self, config: RefineConfig | None = None, output: str = "xy", learn_weights: bool = True):
        super().__init__()
        cfg = RefineConfig() if config is None else config
        self.output = output
        log_w = torch.log(torch.as_tensor(cfg.weight_vector(), dtype=torch.float64).clamp_min(1e-12))
        if learn_weights:
            self.log_weights = torch.nn.Parameter(log_w)
        else:
            self.register_buffer("log_weights", log_w)
        self.refiner = QPRefiner(dataclasses.replace(cfg, polish=True))

    @property
    def weights(self) -> torch.Tensor:
        return self.log_weights.exp()

    def forward(self, problem: RefineProblem, obstacles: torch.Tensor | None = None) -> torch.Tensor:
        if obstacles is None:
            obstacles = torch.as_tensor(problem.obstacles, dtype=self.log_weights.dtype)
        return refine_differentiable(self.weights, obstacles.to(self.log_weights.dtype), problem,
                                     output=self.output, refiner=self.refiner)


# ----------------------------------------------------------- reference alternative
_CVXPYLAYER_SOLVER_ARGS = {"solve_method": "SCS", "eps_abs": 1e-11, "eps_rel": 1e-11, "max_iters": 100000}


def build_cvxpylayer(problem: RefineProblem, config: RefineConfig | None = None, *, solver: str = "DIFFCP",
                     solver_args: dict | None = None, adjoint_mode: str | None = "dense",
                     feasibility_tol: float = 1e-6):
    """The same differentiable refinement through cvxpylayers (optional dependency; for checks and the bench).

    The QP of :func:`refine_differentiable` -- the statement of :mod:`planners.refine.problem`,
    heading band, stop hold and reachable bounds included -- as the parametric (DPP) cvxpy problem
    of :func:`planners.refine.cvxpy.cvxpy_statement`: the cost weights and the clearance rows
    ``(g_s, g_d, b)`` of the used slots are parameters; the slot assignment (and the rest of the
    linearisation) is fixed from ``problem.obstacles`` at build time. Returns a function
    ``(weights [W], obstacles [A,F,2]) -> sd [F,2]`` differentiable with torch. Building costs a
    cvxpy compilation (tens to hundreds of ms); each call is a conic solve plus a diffcp-style
    backward. Raises ImportError when cvxpylayers is not installed.

    ``solver_args`` go to the solver at build time (default: diffcp with SCS at 1e-11; diffcp's
    Clarabel path stops "AlmostSolved" about 1e-4 m off on this QP). ``adjoint_mode`` is diffcp's
    ``mode`` for the backward, passed on the calls that need gradients only (the solve-only path
    rejects it): "dense" solves the adjoint system exactly; diffcp's default "lsqr" stops early
    and its gradients are off by O(1) on this QP (which is what the bench used to report as
    cvxpylayers disagreeing with finite differences). None: diffcp's default.

    There is no fallback here (the function is a reference for checks, it has no candidate to
    keep): a call whose solver fails, or whose solution violates the statement's rows by more
    than ``feasibility_tol`` (an infeasible problem; diffcp's Clarabel path returns one without
    raising), raises :class:`~coplan.errors.SolverError`.
    """
    from cvxpylayers.torch import CvxpyLayer

    from planners.refine.cvxpy import cvxpy_statement

    solver_errors: tuple = ()
    if solver == "DIFFCP":
        import diffcp

        solver_errors = (diffcp.SolverError,)
    cfg = RefineConfig() if config is None else config
    problem.validate()
    data = assemble(problem, Layout(problem.num_steps, problem.dt, int(cfg.obstacles_per_step)), cfg)
    layout, lin = data.layout, data.lin
    statement = cvxpy_statement(data, cfg, parametric=True)
    z_var = statement.variables.z
    layer = CvxpyLayer(statement.problem, parameters=list(statement.parameters), variables=[z_var], solver=solver,
                       solver_args=dict(_CVXPYLAYER_SOLVER_ARGS) if solver_args is None else solver_args)
    used = statement.used
    a = data.a_matrix()
    # rows the solution is checked against (the clearance rows are checked with the call's own b)
    checked = ~layout.equality
    checked[layout.r_obs] = False

    def apply(weights: torch.Tensor, obstacles: torch.Tensor) -> torch.Tensor:
        _check_inputs(weights, obstacles, problem)
        as_t = lambda a_: torch.as_tensor(a_, dtype=weights.dtype)  # noqa: E731
        params = [weights]
        if used.size:
            params += list(slot_rows(torch, lin, layout, obstacles, used, convert=as_t))
        needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in params)
        call_args = {"mode": adjoint_mode} if needs_grad and adjoint_mode is not None else None
        try:
            (z,) = layer(*params, solver_args=call_args)
        except solver_errors as exc:
            raise SolverError(f"cvxpylayers ({solver}) failed: {exc}; this reference path has no fallback") from exc
        _check_solution(z.detach().cpu().double().numpy(), params[1:], used, a, data, checked, feasibility_tol)
        return torch.stack([z[layout.ix[Block.S]], z[layout.ix[Block.D]]], dim=-1)

    return apply


def _check_solution(z: np.ndarray, rows: list, used: np.ndarray, a, data, checked: np.ndarray, tol: float) -> None:
    """Raise SolverError when the cvxpylayers solution ``z`` violates the statement's rows by more than ``tol``.

    ``rows``: the call's clearance rows (g_s, g_d, b) of the slots ``used`` (empty when none).
    """
    layout = data.layout
    az = a @ z
    violation = np.zeros(layout.num_rows)
    eq = layout.equality
    violation[eq] = np.abs(az[eq] - data.l[eq])
    violation[checked] = np.maximum(np.maximum(data.l - az, az - data.u)[checked], 0.0)
    if rows:
        g_s, g_d, b = (r.detach().cpu().double().numpy() for r in rows)
        k = layout.slot_step[used]
        lhs = g_s * z[layout.ix_s[k]] + g_d * z[layout.ix_d[k]] + z[layout.ix_sl[used]]
        violation[layout.r_obs[used]] = np.maximum(b - lhs, 0.0)
    if not np.all(np.isfinite(z)) or violation.max(initial=0.0) > tol:
        worst = int(np.argmax(np.where(np.isfinite(violation), violation, np.inf)))
        raise SolverError(f"cvxpylayers returned a solution that violates the refinement QP's rows by "
                          f"{violation[worst]:.3g} (row {worst}; expected <= {tol:g}): an infeasible problem or a "
                          f"failed solve, and this reference path has no fallback")
