"""Exact solves of the refinement QP's KKT systems (:mod:`planners.refine.problem`).

For QP data ``min 0.5 z'Pz + q'z  s.t.  l <= Az <= u`` and a set of active rows ``A_a z = b_a``,
the KKT system is ``[[P, A_a'], [A_a, 0]] [z; y_a] = [-q; b_a]``. :func:`active_set_solve`
solves it for the active set guessed from an approximate (ADMM) solution, which gives the exact
solution (what OSQP's polishing does, when that does not take); :func:`kkt_solve` /
:func:`kkt_matrix` are also the backward pass of :mod:`planners.differentiable`.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from planners.refine.problem import QPData

__all__ = ["kkt_matrix", "kkt_solve", "active_set_solve"]


def kkt_matrix(data: QPData, active: np.ndarray) -> sp.csc_matrix:
    """Sparse KKT matrix ``[[P, A_a'], [A_a, 0]]`` of the rows ``active`` (indices) of ``data``."""
    layout = data.layout
    n = layout.n
    row_of = np.full(layout.num_rows, -1, dtype=np.int64)
    row_of[active] = n + np.arange(active.size)
    keep = row_of[layout.a_rows] >= 0
    a_r, a_c, a_v = row_of[layout.a_rows[keep]], layout.a_cols[keep], data.a_values[keep]
    pr, pc, pv = layout.p_rows, layout.p_cols, data.p_values
    off = pr != pc
    rows = np.concatenate([pr, pc[off], a_r, a_c])
    cols = np.concatenate([pc, pr[off], a_c, a_r])
    vals = np.concatenate([pv, pv[off], a_v, a_v])
    size = n + active.size
    return sp.csc_matrix((vals, (rows, cols)), shape=(size, size))


def kkt_solve(kkt: sp.csc_matrix, rhs: np.ndarray, num_primal: int | None = None, *,
              dense_fallback: bool = True) -> np.ndarray | None:
    """Solve the (symmetric, indefinite) KKT system ``[[P, A'], [A, 0]] x = rhs`` (P: the first ``num_primal`` rows).

    With ``num_primal`` the dual block is regularised, ``[[P, A'], [A, -delta I]]`` (quasi-definite
    since P > 0, so its sparse LU is stable whatever the active rows), factorised once and
    iteratively refined against the exact matrix: this solves the regular case to machine
    precision in one or two refinement steps and the singular one (linearly dependent active
    rows, e.g. the stop line and the speed bound at once; the primal part is still unique)
    without factorising a singular matrix. Without ``num_primal``: plain sparse LU. When
    neither reaches the tolerance: dense least squares (QR with pivoting) of the whole system,
    or None with ``dense_fallback=False`` (an inconsistent system, e.g. a wrongly guessed
    active set).
    """
    tol = 1e-8 * max(1.0, float(np.linalg.norm(rhs)))

    def good(x):
        return np.all(np.isfinite(x)) and np.linalg.norm(kkt @ x - rhs) <= tol

    try:
        if num_primal is not None and kkt.shape[0] > num_primal:
            diag = np.zeros(kkt.shape[0])
            diag[num_primal:] = -1e-9 * max(1.0, float(abs(kkt).max()))
            lu = spla.splu((kkt + sp.diags(diag)).tocsc())
            sol = lu.solve(rhs)
            # iterative refinement against the exact (possibly singular) matrix, to machine precision
            # (the duals are gradients too: stopping at the acceptance tolerance would cost them digits)
            res = np.linalg.norm(kkt @ sol - rhs)
            for _ in range(30):
                if not np.isfinite(res) or res <= 1e-15 * max(1.0, float(np.linalg.norm(rhs))):
                    break
                step = sol + lu.solve(rhs - kkt @ sol)
                res_new = np.linalg.norm(kkt @ step - rhs)
                if not res_new < res:
                    break
                sol, res = step, res_new
        else:
            sol = spla.splu(kkt).solve(rhs)
        if good(sol):
            return sol
    except RuntimeError:  # "Factor is exactly singular"
        pass
    if not dense_fallback:
        return None
    import scipy.linalg

    return scipy.linalg.lstsq(kkt.toarray(), rhs, lapack_driver="gelsy")[0]


def active_set_solve(data: QPData, z: np.ndarray, y: np.ndarray, tol: float = 1e-9):
    """Exact solution on the active set guessed from an approximate OSQP (z, y).

    The active set follows OSQP's polishing rule (row i is at its lower bound when
    ``(Az)_i - l_i < -y_i``, at its upper bound when ``u_i - (Az)_i < y_i``; equality rows always);
    the equality-constrained KKT system of those rows is solved directly. Returns
    ``(z, y, ok)``; ``ok`` is False (and the input z, y come back) when the result is not primal
    feasible, not stationary, or has multipliers of the wrong sign.
    """
    layout = data.layout
    a = layout.a_matrix(data.a_values)
    az = a @ z
    eq = layout.equality
    lower = ((az - data.l < -y) & np.isfinite(data.l)) | eq
    upper = (data.u - az < y) & np.isfinite(data.u) & ~lower
    active = np.flatnonzero(lower | upper)
    b = np.where(lower, data.l, data.u)[active]
    kkt = kkt_matrix(data, active)
    rhs = np.concatenate([-data.q, b])
    sol = kkt_solve(kkt, rhs, num_primal=layout.n, dense_fallback=False)
    if sol is None:  # the guessed active set admits no KKT point
        return z, y, False
    z_new = sol[:layout.n]
    y_new = np.zeros(layout.num_rows)
    y_new[active] = sol[layout.n:]
    az = a @ z_new
    finite_l, finite_u = np.isfinite(data.l), np.isfinite(data.u)
    scale = max(1.0, float(np.max(np.abs(data.l[finite_l]), initial=0.0)), float(np.max(np.abs(data.u[finite_u]), initial=0.0)))
    feasible = bool(np.all(az >= data.l - tol * scale) and np.all(az <= data.u + tol * scale))
    y_scale = max(1.0, float(np.max(np.abs(y_new))))
    ineq = ~eq
    signs = bool(np.all(y_new[lower & ineq] <= tol * y_scale) and np.all(y_new[upper] >= -tol * y_scale))
    p_full = kkt[:layout.n, :layout.n]
    stationary = np.linalg.norm(p_full @ z_new + data.q + a.T @ y_new) <= 1e-7 * max(1.0, np.linalg.norm(data.q))
    if feasible and signs and stationary and np.all(np.isfinite(z_new)):
        return z_new, y_new, True
    return z, y, False

