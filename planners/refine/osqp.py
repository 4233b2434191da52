"""The refinement QP of :mod:`planners.refine.problem` through the direct OSQP API: :class:`QPRefiner`.

The structure of the statement is fixed (:class:`~planners.refine.problem.Layout`: the sparsity
patterns of P and A depend only on (F, m)), so a :class:`QPRefiner` sets up one OSQP workspace
per (F, dt) and afterwards only calls ``update(q=, l=, u=, Px=, Ax=)`` (the matrices only when
their numbers changed) and warm-starts from the previous solution. A failed or infeasible solve
returns the reference with ``SolverInfo.fallback_reason`` set; nothing raises from inside the
solver.

osqp 1.1.3: ``OSQP.update`` with data that fails OSQP's validation (l > u once it has clipped the
bounds to +-1e30, e.g. a lower bound of +inf; or matrix values of another length) prints an error,
keeps the old data, and the next solve reports "solved" (the old problem's solution). So:

* the bounds are clipped to [-OSQP_INFINITY, OSQP_INFINITY] as OSQP clips them, for setup and
  update alike (:func:`osqp_bounds`);
* every setup and update is validated first as OSQP validates it (:func:`osqp_data_error`: sizes
  against the layout, finite P, q, A, no NaN bound, l <= u after clipping, P upper triangular), and
  invalid data becomes a fallback with the reason;
* a workspace only takes data of its own layout (F, dt and obstacle slots: sizes and patterns);
  data of another layout gets a workspace of its own;
* the update's return codes are read from OSQP's extension; where it still refuses, the
  workspace is set up afresh from the new data (and a setup that refuses raises, which becomes
  a fallback). A refused update never leaves a stale solution.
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

__all__ = ["QPRefiner", "osqp_bounds", "osqp_data_error", "OSQP_INFINITY"]

logger = logging.getLogger(__name__)

OSQP_INFINITY = float(osqp.constant("OSQP_INFTY"))  # OSQP clips l to >= -this and u to <= this


def osqp_bounds(data: QPData) -> tuple[np.ndarray, np.ndarray]:
    """(l, u) [rows] as OSQP holds them: l raised to >= -OSQP_INFINITY, u lowered to <= OSQP_INFINITY.

    OSQP's own update clips so (its setup does not): passing the clipped bounds to both keeps a
    workspace's data the same whichever way it was set.
    """
    return np.maximum(data.l, -OSQP_INFINITY), np.minimum(data.u, OSQP_INFINITY)


def osqp_data_error(data: QPData) -> str | None:
    """Why OSQP would reject ``data`` (None: it accepts it); checked before every setup and update.

    As OSQP's ``validate_data`` and ``osqp_update_data_vec`` / ``_mat`` check, on the sizes of
    ``data.layout``: q [n], l and u [rows], the P and A values [nnzP], [nnzA] (a shorter or longer
    update is refused); P upper triangular. Beyond OSQP (which would accept them and solve
    nonsense): non-finite P, q or A numbers and NaN bounds. Bounds with l > u: as given, or once
    clipped (:func:`osqp_bounds`: a lower bound of +inf or above 1e30, an upper bound of -inf or
    below -1e30).
    """
    layout = data.layout
    sizes = (("q", data.q, layout.n), ("l", data.l, layout.num_rows), ("u", data.u, layout.num_rows),
             ("p_values", data.p_values, len(layout.p_rows)), ("a_values", data.a_values, len(layout.a_rows)))
    for name, values, size in sizes:
        if np.ndim(values) != 1 or len(values) != size:
            return f"QP data {name} has shape {np.shape(values)}, the layout needs ({size},)"
    if np.any(layout.p_rows > layout.p_cols):
        return "QP matrix P is not upper triangular"
    for name in ("p_values", "q", "a_values"):
        if not np.all(np.isfinite(getattr(data, name))):
            return f"non-finite QP data in {name}"
    if np.any(np.isnan(data.l)) or np.any(np.isnan(data.u)):
        return "non-finite QP data in bounds"
    if np.any(data.l > data.u):
        rows = np.flatnonzero(data.l > data.u)
        return f"QP bounds inconsistent (l > u) in {rows.size} rows, first row {int(rows[0])}"
    lo, hi = osqp_bounds(data)
    clipped = lo > hi
    if np.any(clipped):
        rows = np.flatnonzero(clipped)
        return (f"QP bounds beyond OSQP's infinity ({OSQP_INFINITY:g}: l >= +{OSQP_INFINITY:g} or "
                f"u <= -{OSQP_INFINITY:g}) in {rows.size} rows, first row {int(rows[0])}")
    return None


def _layout_key(layout: Layout) -> tuple[int, float, int]:
    return layout.f, round(layout.dt, 12), layout.m


class _Workspace:
    """One OSQP solver on a fixed layout, and what it last solved."""

    def __init__(self, layout: Layout, data: QPData, settings: dict):
        self.layout = layout
        self.settings = settings
        self.setups = 0  # how many times the solver was set up (1 + updates OSQP refused)
        self._setup(data)
        self.last_frame: FrenetFrame | None = None  # the frame of the last successful solve
        self.primal_valid = False  # the solver's current iterate is that solve's solution
        self.cold = False  # reset(): the next solve starts from zero, not from the reference

    def _setup(self, data: QPData) -> None:
        """A fresh OSQP solver on ``data`` (raises OSQP's exception when it refuses the data)."""
        l, u = osqp_bounds(data)
        solver = osqp.OSQP()
        solver.setup(data.p_matrix(), data.q, data.a_matrix(), l, u, **self.settings)
        self.solver, self.setups = solver, self.setups + 1
        self.p_values = data.p_values.copy()
        self.a_values = data.a_values.copy()

    def same_frame(self, frame: FrenetFrame | None) -> bool:
        """Whether ``frame`` is (by value) the frame of the last successful solve (its primal is a valid warm start)."""
        return self.primal_valid and same_frame(frame, self.last_frame)

    def update(self, data: QPData) -> bool:
        """Vectors always; matrices only when their numbers changed (a matrix update refactorises).

        ``data`` must be of this workspace's layout and have passed :func:`osqp_data_error`
        (``QPRefiner.solve_data`` sees to both). OSQP's return codes are checked (its Python
        ``update`` drops them); where it refused the update anyway, the solver is set up afresh
        from ``data``. Returns True when it was (the warm start is then lost).
        """
        if data.layout is not self.layout and _layout_key(data.layout) != _layout_key(self.layout):
            raise ValueError("QP data of another layout: it needs a workspace of its own")
        l, u = osqp_bounds(data)
        low = getattr(self.solver, "_solver", None)  # the extension object behind osqp.OSQP (osqp >= 1.0)
        update_p = not np.array_equal(data.p_values, self.p_values)
        update_a = not np.array_equal(data.a_values, self.a_values)
        if low is None or not hasattr(low, "update_data_vec") or not hasattr(low, "update_data_mat"):
            refused = True  # cannot read OSQP's verdict: set up afresh rather than trust it
        else:
            refused = bool(low.update_data_vec(q=data.q, l=l, u=u))
            if not refused and (update_p or update_a):
                refused = bool(low.update_data_mat(P_x=data.p_values if update_p else None, P_i=None,
                                                   A_x=data.a_values if update_a else None, A_i=None))
        if refused:
            logger.info("OSQP refused an update; setting its workspace up afresh")
            self._setup(data)
            self.primal_valid = False
            return True
        self.p_values = data.p_values.copy()
        self.a_values = data.a_values.copy()
        return False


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
        self._workspaces: dict[tuple[int, float, int], _Workspace] = {}  # (F, dt, obstacle slots) -> workspace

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
        key = _layout_key(layout)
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
