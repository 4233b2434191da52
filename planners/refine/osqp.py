"""The refinement QP of :mod:`planners.refine.problem` through the direct OSQP API: :class:`QPRefiner`.

The structure of the statement is fixed (:class:`~planners.refine.problem.Layout`: the sparsity
patterns of P and A depend only on (F, m)), so a :class:`QPRefiner` sets up one OSQP workspace
per (F, dt) and afterwards only calls ``update(q=, l=, u=, Px=, Ax=)`` (the matrices only when
their numbers changed) and warm-starts from the previous solution. A failed or infeasible solve
returns the reference with ``SolverInfo.fallback_reason`` set; nothing raises from inside the
solver.

osqp 1.1.3: ``OSQP.update`` with data that fails OSQP's validation (l > u once it has clipped the
bounds to +-1e30, e.g. a lower bound of +inf) prints an error, keeps the old data, and the next
solve reports "solved" (the old problem's solution). So every update is validated first
(:func:`osqp_data_error`), and invalid data becomes a fallback, never a stale solution.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import osqp

from coplan.errors import ConfigError
from coplan.geometry import FrenetFrame
from coplan.types import SolverInfo, Trajectory

from planners.refine.problem import (
    Layout, QPData, QPSolution, RefineConfig, RefineProblem, assemble, reference_primal, refined_trajectory,
    same_frame, solution,
)

__all__ = ["QPRefiner", "osqp_data_error", "OSQP_INFINITY"]

logger = logging.getLogger(__name__)

OSQP_INFINITY = float(osqp.constant("OSQP_INFTY"))  # OSQP clips l to >= -this and u to <= this


def osqp_data_error(data: QPData) -> str | None:
    """Why OSQP would reject ``data`` (None: it accepts it); checked before every setup and update.

    Non-finite P, q or A numbers, NaN bounds, and bounds with l > u: as given, or once OSQP has
    clipped them to [-OSQP_INFINITY, OSQP_INFINITY] (a lower bound of +inf or above 1e30, an upper
    bound of -inf or below -1e30).
    """
    for name in ("p_values", "q", "a_values"):
        if not np.all(np.isfinite(getattr(data, name))):
            return f"non-finite QP data in {name}"
    if np.any(np.isnan(data.l)) or np.any(np.isnan(data.u)):
        return "non-finite QP data in bounds"
    if np.any(data.l > data.u):
        rows = np.flatnonzero(data.l > data.u)
        return f"QP bounds inconsistent (l > u) in {rows.size} rows, first row {int(rows[0])}"
    clipped = np.maximum(data.l, -OSQP_INFINITY) > np.minimum(data.u, OSQP_INFINITY)
    if np.any(clipped):
        rows = np.flatnonzero(clipped)
        return (f"QP bounds beyond OSQP's infinity ({OSQP_INFINITY:g}: l >= +{OSQP_INFINITY:g} or "
                f"u <= -{OSQP_INFINITY:g}) in {rows.size} rows, first row {int(rows[0])}")
    return None


class _Workspace:
    """One OSQP solver on a fixed layout, and what it last solved."""

    def __init__(self, layout: Layout, data: QPData, settings: dict):
        self.layout = layout
        self.solver = osqp.OSQP()
        self.solver.setup(data.p_matrix(), data.q, data.a_matrix(), data.l, data.u, **settings)
        self.p_values = data.p_values.copy()
        self.a_values = data.a_values.copy()
        self.last_frame: FrenetFrame | None = None  # the frame of the last successful solve
        self.primal_valid = False  # the solver's current iterate is that solve's solution
        self.cold = False  # reset(): the next solve starts from zero, not from the reference

    def same_frame(self, frame: FrenetFrame | None) -> bool:
        """Whether ``frame`` is (by value) the frame of the last successful solve (its primal is a valid warm start)."""
        return self.primal_valid and same_frame(frame, self.last_frame)

    def update(self, data: QPData) -> None:
        """Vectors always; matrices only when their numbers changed (a matrix update refactorises).

        ``data`` must have passed :func:`osqp_data_error` (``QPRefiner.solve_data`` checks it before
        any setup or update): OSQP's own validation would keep the old data and report the next
        solve as solved.
        """
        kwargs = dict(q=data.q, l=data.l, u=data.u)
        if not np.array_equal(data.p_values, self.p_values):
            kwargs["Px"] = data.p_values
        if not np.array_equal(data.a_values, self.a_values):
            kwargs["Ax"] = data.a_values
        self.solver.update(**kwargs)
        self.p_values = data.p_values.copy()
        self.a_values = data.a_values.copy()


def _osqp_settings(config: RefineConfig) -> dict:
    settings = dict(verbose=False, rho=float(config.rho), eps_abs=config.eps_abs, eps_rel=config.eps_rel,
                    max_iter=int(config.max_iter),
                    polishing=bool(config.polish), warm_starting=bool(config.warm_start),
                    check_termination=int(config.check_termination))
    if config.time_limit > 0.0:
        settings["time_limit"] = float(config.time_limit)
    return settings


class QPRefiner:
    """Refines a candidate with the QP of :mod:`planners.refine.problem` through the direct OSQP API.

    Built once; ``refine`` only updates the numbers of a fixed-structure OSQP workspace (one per
    horizon length and step) and warm-starts from the previous solve (from the reference when the
    Frenet frame changed, since that moves the s origin). A failed or infeasible solve returns the
    reference with ``SolverInfo.fallback_reason`` set; nothing raises from inside the solver. Not
    thread-safe (the workspace is reused); use one refiner per thread.

    Example:
        >>> refiner = QPRefiner(RefineConfig(jerk=0.2))
        >>> trajectory, info = refiner.refine(problem)     # problem: RefineProblem
        >>> if info.fallback_reason: log.warning("kept the candidate: %s", info.fallback_reason)
    """

    def __init__(self, config: RefineConfig | None = None):
        self.config = RefineConfig() if config is None else config
        if not isinstance(self.config, RefineConfig):
            raise ConfigError(f"QPRefiner expects a RefineConfig, got {type(self.config).__name__}")
        self._settings = _osqp_settings(self.config)
        self._layouts: dict[tuple[int, float], Layout] = {}
        self._workspaces: dict[tuple[int, float], _Workspace] = {}

    def layout(self, num_steps: int, dt: float) -> Layout:
        """The (cached) :class:`~planners.refine.problem.Layout` of F = ``num_steps`` steps of ``dt`` [s]."""
        key = (int(num_steps), round(float(dt), 12))
        if key not in self._layouts:
            self._layouts[key] = Layout(int(num_steps), float(dt), int(self.config.obstacles_per_step))
        return self._layouts[key]

    def reset(self) -> None:
        """Forget the warm start: the next solve starts from zero (a truly cold start)."""
        if not self.config.warm_start:
            return  # every solve starts cold already (and OSQP's warm_start() would switch warm starting on)
        for ws in self._workspaces.values():
            ws.solver.warm_start(x=np.zeros(ws.layout.n), y=np.zeros(ws.layout.num_rows))
            ws.primal_valid, ws.cold = False, True

    def assemble(self, problem: RefineProblem, weights: np.ndarray | None = None,
                 obstacles: np.ndarray | None = None) -> QPData:
        """The QP data of ``problem`` (``weights`` [W] / ``obstacles`` [A,F,2] override config / problem)."""
        return assemble(problem, self.layout(problem.num_steps, problem.dt), self.config, weights, obstacles)

    def solve_data(self, data: QPData, frame: FrenetFrame | None = None):
        """Solve assembled QP data on the cached workspace: (z [n], y [rows], SolverInfo, polished)."""
        layout = data.layout
        key = (layout.f, round(layout.dt, 12))
        t_start = time.perf_counter()
        reason = osqp_data_error(data)
        if reason is not None:
            return self._failed(layout, "invalid", reason, t_start)
        try:
            ws = self._workspaces.get(key)
            if ws is None:
                ws = self._workspaces[key] = _Workspace(layout, data, self._settings)
            else:
                ws.update(data)
            if self.config.warm_start and not ws.same_frame(frame) and not ws.cold:
                # new workspace, new frame (the s origin moved) or a failed last solve:
                # start the primal at the reference, keep the duals (the active set carries over)
                ws.solver.warm_start(x=reference_primal(data.lin, layout))
            ws.cold = False
            res = ws.solver.solve(raise_error=False)
        except Exception as exc:  # noqa: BLE001 -- a solver failure must become a fallback
            self._workspaces.pop(key, None)
            return self._failed(layout, "error", f"osqp raised {type(exc).__name__}: {exc}", t_start)
        elapsed = time.perf_counter() - t_start
        info = res.info
        z, y = np.asarray(res.x, np.float64), np.asarray(res.y, np.float64)
        status = str(info.status)
        reason = None
        if info.status_val != osqp.SolverStatus.OSQP_SOLVED:
            reason = f"osqp status '{status}' after {info.iter} iterations"
        elif not (np.all(np.isfinite(z)) and np.all(np.isfinite(y))):
            reason = "osqp returned a non-finite solution"
        if reason is not None:
            if self.config.warm_start:  # do not carry a failed iterate into the next solve
                ws.solver.warm_start(x=reference_primal(data.lin, layout), y=np.zeros(layout.num_rows))
            ws.primal_valid = False
        else:
            ws.last_frame, ws.primal_valid = frame, frame is not None
        out = SolverInfo(solver="osqp", status=status, converged=reason is None, iterations=int(info.iter),
                         residual=float(max(info.prim_res, info.dual_res)), solve_time=elapsed,
                         fallback_reason=reason)
        return z, y, out, bool(info.status_polish == 1)

    def _failed(self, layout: Layout, status: str, reason: str, t_start: float):
        info = SolverInfo(solver="osqp", status=status, converged=False, solve_time=time.perf_counter() - t_start,
                          fallback_reason=reason)
        return np.full(layout.n, np.nan), np.full(layout.num_rows, np.nan), info, False

    def solve(self, problem: RefineProblem, *, validate: bool = True) -> QPSolution:
        """Solve in Frenet coordinates; on failure s, d are the reference's and ``info.fallback_reason`` says why.

        ``validate=False`` skips ``problem.validate()`` for a problem already validated (``RefineProblem.create``).
        """
        if validate:
            problem.validate()
        data = self.assemble(problem)
        z, y, info, _ = self.solve_data(data, frame=problem.frame)
        if info.fallback_reason is not None:
            logger.info("QP refinement fell back to the reference: %s", info.fallback_reason)
        return solution(data, z, y, info)

    def refine(self, problem: RefineProblem, *, validate: bool = True) -> tuple[Trajectory, SolverInfo]:
        """The refined trajectory [F,6] (or the reference on failure) and what the solver did.

        ``validate``: see :meth:`solve`.
        """
        return refined_trajectory(problem, self.solve(problem, validate=validate), "QPRefiner output")
