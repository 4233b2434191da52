"""CasADi refiners: the refinement QP through ``qpsol`` and the kinematic-bicycle NLP through ipopt.

Two solvers of two formulations live here:

* :class:`CasadiQPRefiner` solves the statement of :mod:`planners.refine.problem` (the QP that
  :class:`~planners.refine.osqp.QPRefiner` solves, the same ``QPData``) with a CasADi ``conic``
  (``qpsol``) plugin that ships with the casadi wheel: HiGHS by default (its active-set QP solver,
  without its default 1e-7 Hessian regularisation, so its solutions are exact: a cross-check of
  OSQP's ADMM and of cvxpy's interior-point solvers); "qpoases" works too (exact as well, but
  qpOASES prints its copyright banner to stdout once per solver). The conic is built once per
  (F, dt) on the layout's sparsity patterns; each solve passes the numbers.
* :class:`NLPRefiner` solves a different problem, a kinematic-bicycle optimal control problem
  (``PlanConfig(refine="casadi")``), below.

The NLP (N = F steps of dt, multiple shooting, RK4 with controls held over each step)::

    states   X_k = (x, y, heading, v)      k = 1..N   (X_0 = the current state, a parameter)
    controls U_k = (accel, steer)          k = 0..N-1
    dynamics x' = v cos(h), y' = v sin(h), h' = v tan(steer) / wheelbase, v' = accel

    minimise  sum_k  track_position |p_k - p_ref_k|^2 + track_heading (h_k - h_ref_k)^2
                     + track_speed (v_k - v_ref_k)^2 + accel a_k^2 + steer steer_k^2
                     + accel_rate ((a_k - a_{k-1})/dt)^2 + steer_rate ((steer_k - steer_{k-1})/dt)^2
                     + collision sum_j w_j hinge(r_j - |p_k - o_jk|)^2
    subject to  dynamics, 0 <= v <= speed_limit, accel_min <= a <= accel_max, |steer| <= steer_max,
                |a_k - a_{k-1}| <= jerk_max dt, |steer_k - steer_{k-1}| <= steer_rate_max dt,
                -right_k <= n_k.(p_k - c_k) <= left_k   (corridor, linearised at the reference's arc length),
                t_stop.(p_k - p_stop) <= 0              (stop line, when the problem has one, or the
                                                         reference's rest point when it comes to rest)

``hinge(x) = 0.5 (x + sqrt(x^2 + eps^2))`` is a smooth ReLU, so the collision term is a smooth,
one-sided penalty that only acts inside the clearance ``r_j = radius_j + ego_radius + margin``.
Obstacles are the problem's circles (see :mod:`planners.refine.problem`); the ``max_obstacles`` of
them closest to the reference enter the NLP, the rest are ignored (logged at debug level). As in
the QP, an agent closing in from behind as a follower (:func:`~planners.refine.problem.followers`)
gets no cost at those steps: keeping the distance is its duty, and the penalty would only push the
plan forward. An obstacle the reference clears by the caller's exact check
(``RefineProblem.obstacle_clear``) gets its clearance capped at the reference's closest approach to
it (``cap_cleared_obstacles``). A reference that comes to rest (its last step slower than
``rest_speed``, :func:`~planners.refine.problem.rest_point`) bounds the plan by its rest point along
the route (``hold_reference_stop``; the nearer of it and the stop line,
:func:`~planners.refine.problem.stop_bound`): refinement smooths a stop, it never undoes one.

The NLP is built once as a parametric ``nlpsol`` (current state, previous controls, reference,
obstacles, corridor, stop line and the cost weights are the parameter vector ``p``; the bounds
are passed at solve time), so each ``refine`` call is only a solve, warm-started from the
reference. Everything is expressed in a local frame at the current pose, which keeps UTM-sized
coordinates out of the solver.

Output: ``PlanState`` rows from the states X_1..X_N; the ACCEL and CURVATURE (tan(steer)/wheelbase)
columns of step k hold the control applied from t_k on (U_k; the last step repeats U_{N-1}).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from coplan.errors import ConfigError
from coplan.geometry import to_global, to_local, wrap_angle
from coplan.types import PlanState, SolverInfo, Trajectory

from planners.refine.problem import (
    Layout, QPData, QPSolution, RefineConfig, RefineProblem, assemble, followers, frenet_coordinates,
    frenet_jacobian, refined_trajectory, rest_point, same_frame, solution, stop_bound,
)

__all__ = ["CasadiQPRefiner", "NLPConfig", "NLPRefiner"]

logger = logging.getLogger(__name__)


# ------------------------------------------------------------------ the QP statement
_QP_OPTIONS = {  # per plugin: quiet, exact (HiGHS regularises the Hessian by 1e-7 unless told not to)
    "highs": {"highs.output_flag": False, "highs.qp_regularization_value": 0.0},
    "qpoases": {"printLevel": "none", "hessian_type": "posdef", "sparse": True},
}


class CasadiQPRefiner:
    """Solves the refinement QP of :mod:`planners.refine.problem` with a CasADi ``conic`` (qpsol) plugin.

    The same statement as :class:`~planners.refine.osqp.QPRefiner` (``assemble`` gives the QP data;
    ``y`` has OSQP's signs: CasADi's ``lam_a``), through another solver: ``plugin`` is any conic
    plugin of the casadi wheel ("highs" by default, "qpoases", "proxqp", ...), ``options`` are
    merged over this module's defaults for it. Built once; one conic per (F, dt). A failed solve
    returns the reference with ``SolverInfo.fallback_reason`` set, as every refiner does.

    Example:
        >>> sol = CasadiQPRefiner().solve(problem)              # QPSolution, like QPRefiner().solve
        >>> trajectory, info = CasadiQPRefiner(plugin="qpoases").refine(problem)
    """

    def __init__(self, config: RefineConfig | None = None, *, plugin: str = "highs", options: dict | None = None):
        self.config = RefineConfig() if config is None else config
        if not isinstance(self.config, RefineConfig):
            raise ConfigError(f"CasadiQPRefiner expects a RefineConfig, got {type(self.config).__name__}")
        if not ca.has_conic(plugin):
            raise ConfigError(f"CasadiQPRefiner: casadi has no conic plugin {plugin!r}")
        self.plugin = plugin
        self.options = {**_QP_OPTIONS.get(plugin, {}), **(options or {}), "error_on_fail": False}
        self._solvers: dict[tuple[int, float], tuple[Layout, ca.Function, ca.Sparsity, ca.Sparsity]] = {}

    def _solver(self, num_steps: int, dt: float):
        key = (int(num_steps), round(float(dt), 12))
        if key not in self._solvers:
            layout = Layout(int(num_steps), float(dt), int(self.config.obstacles_per_step))
            h = ca.Sparsity(layout.n, layout.n, layout.p_indptr.tolist(), layout.p_rows.tolist())
            a = ca.Sparsity(layout.num_rows, layout.n, layout.a_indptr.tolist(), layout.a_rows.tolist())
            solver = ca.conic(f"refine_qp_{self.plugin}", self.plugin, {"h": h, "a": a}, self.options)
            self._solvers[key] = (layout, solver, h, a)
        return self._solvers[key]

    def assemble(self, problem: RefineProblem) -> QPData:
        """The QP data of ``problem`` (validated) on this refiner's layout."""
        return assemble(problem, self._solver(problem.num_steps, problem.dt)[0], self.config)

    def solve_data(self, data: QPData) -> tuple[np.ndarray, np.ndarray, SolverInfo]:
        """Solve assembled QP data: (z [n], y [rows], SolverInfo); z, y are NaN on failure."""
        layout = data.layout
        _, solver, h, a = self._solver(layout.f, layout.dt)
        name = f"casadi-{self.plugin}"
        t_start = time.perf_counter()
        nan_z, nan_y = np.full(layout.n, np.nan), np.full(layout.num_rows, np.nan)
        try:
            res = solver(h=ca.DM(h, data.p_values), g=data.q, a=ca.DM(a, data.a_values), lba=data.l, uba=data.u)
            stats = solver.stats()
        except Exception as exc:  # noqa: BLE001 -- a solver failure must become a fallback
            info = SolverInfo(solver=name, status="error", converged=False, solve_time=time.perf_counter() - t_start,
                              fallback_reason=f"casadi {self.plugin} raised {type(exc).__name__}: {exc}")
            return nan_z, nan_y, info
        elapsed = time.perf_counter() - t_start
        z = np.asarray(res["x"], np.float64).ravel()
        y = np.asarray(res["lam_a"], np.float64).ravel()
        status = str(stats.get("return_status", "unknown"))
        iters = max(int(stats.get("iter_count", 0) or 0), 0)  # -1: the plugin does not count
        reason = None
        if not stats.get("success", False):
            reason = f"casadi {self.plugin} status '{status}'"
        elif not (np.all(np.isfinite(z)) and np.all(np.isfinite(y))):
            reason = f"casadi {self.plugin} returned a non-finite solution"
        info = SolverInfo(solver=name, status=status, converged=reason is None, iterations=iters,
                          solve_time=elapsed, fallback_reason=reason)
        return (z, y, info) if reason is None else (nan_z, nan_y, info)

    def solve(self, problem: RefineProblem, *, validate: bool = True) -> QPSolution:
        """Solve in Frenet coordinates; on failure s, d are the reference's and ``info.fallback_reason`` says why."""
        if validate:
            problem.validate()
        data = self.assemble(problem)
        z, y, info = self.solve_data(data)
        if info.fallback_reason is not None:
            logger.info("CasADi QP refinement fell back to the reference: %s", info.fallback_reason)
        return solution(data, z, y, info)

    def refine(self, problem: RefineProblem, *, validate: bool = True) -> tuple[Trajectory, SolverInfo]:
        """The refined trajectory [F,6] (or the reference on failure) and what the solver did."""
        return refined_trajectory(problem, self.solve(problem, validate=validate), "CasadiQPRefiner output")


# ------------------------------------------------------------------ the bicycle NLP
_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_FAR = 1.0e5  # [m] where unused obstacle slots are parked (with weight 0)
_STATE, _CONTROL = 4, 2


@dataclass(frozen=True)
class NLPConfig:
    """Vehicle model, weights and ipopt settings of the bicycle NLP (units next to each value)."""

    wheelbase: float = 2.8  # [m]
    steer_max: float = 0.6  # [rad]
    steer_rate_max: float = 0.8  # [rad/s]
    # cost weights (the NLP's terms in the module doc)
    track_position: float = 1.0  # [1/m^2] of |p - p_ref|^2
    track_heading: float = 1.0  # [1/rad^2] of (h - h_ref)^2
    track_speed: float = 0.5  # [s^2/m^2] of (v - v_ref)^2
    accel: float = 0.2  # [s^4/m^2] of a^2
    steer: float = 1.0  # [1/rad^2] of steer^2
    accel_rate: float = 0.05  # [s^6/m^2] of (da/dt)^2
    steer_rate: float = 2.0  # [s^2/rad^2] of (dsteer/dt)^2
    collision: float = 500.0  # [1/m^2] times the obstacle weight
    hinge_eps: float = 0.1  # [m] smoothing of the collision hinge
    # collision geometry (same meaning as in RefineConfig)
    ego_radius: float = 1.2  # [m]
    safety_margin: float = 0.3  # [m]
    max_obstacles: int = 8  # obstacle slots in the parametric NLP
    ignore_followers: bool = True  # agents closing in from behind get no collision cost (as in the QP)
    cap_cleared_obstacles: bool = True  # RefineProblem.obstacle_clear caps those obstacles' clearance
    hold_reference_stop: bool = True  # a reference that comes to rest bounds the plan by its rest point
    rest_speed: float = 0.1  # [m/s] a reference ending slower than this has come to rest
    # ipopt
    max_iter: int = 200
    tol: float = 1e-4  # ipopt's scaled NLP error
    acceptable_tol: float = 1e-3
    mu_init: float = 1e-3  # initial barrier parameter: small, since the warm start is close
    nlp_scaling: bool = False  # ipopt's gradient-based scaling (the problem is in SI units already)
    time_limit: float = 0.0  # [s] ipopt wall-time limit per solve; 0 = none
    feasibility_tol: float = 1e-4  # [m, m/s, ...] post-check of bounds and dynamics on the returned solution

    def __post_init__(self):
        for name in ("wheelbase", "steer_max", "steer_rate_max", "hinge_eps", "tol", "acceptable_tol",
                     "feasibility_tol", "mu_init"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"NLPConfig.{name} must be finite and > 0, got {value}")
        for name in ("track_position", "track_heading", "track_speed", "accel", "steer", "accel_rate",
                     "steer_rate", "collision", "ego_radius", "safety_margin", "time_limit", "rest_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"NLPConfig.{name} must be finite and >= 0, got {value}")
        for name in ("max_obstacles", "max_iter"):
            value = getattr(self, name)
            if int(value) != value or value < (0 if name == "max_obstacles" else 1):
                raise ConfigError(f"NLPConfig.{name} must be a non-negative integer (max_iter >= 1), got {value}")

    def weight_vector(self) -> np.ndarray:
        return np.array([self.track_position, self.track_heading, self.track_speed, self.accel, self.steer,
                         self.accel_rate, self.steer_rate, self.collision], dtype=np.float64)


class _ParamLayout:
    """Slices of the parameter vector p."""

    def __init__(self, n: int, m: int):
        sizes = [("x0", _STATE), ("u_prev", _CONTROL), ("ref", n * _STATE), ("obs", m * n * 2), ("clear", m),
                 ("obs_w", m), ("centre", n * 2), ("normal", n * 2), ("stop", 4), ("weights", 8)]
        self.slices = {}
        start = 0
        for name, size in sizes:
            self.slices[name] = slice(start, start + size)
            start += size
        self.size = start


class _NLP:
    """A built parametric NLP for (N, dt, max_obstacles)."""

    def __init__(self, n: int, dt: float, config: NLPConfig):
        m = int(config.max_obstacles)
        self.n, self.dt, self.m = n, dt, m
        self.params = pl = _ParamLayout(n, m)
        p = ca.MX.sym("p", pl.size)
        w = ca.MX.sym("w", n * (_STATE + _CONTROL))
        X = ca.reshape(w[:n * _STATE], _STATE, n)  # column k = state at step k+1
        U = ca.reshape(w[n * _STATE:], _CONTROL, n)  # column k = control over (t_k, t_k+1]
        get = lambda name: p[pl.slices[name]]  # noqa: E731
        x0, u_prev = get("x0"), get("u_prev")
        ref = ca.reshape(get("ref"), _STATE, n)
        obs = ca.reshape(get("obs"), 2, m * n)  # column j*n + k
        clear, obs_w = get("clear"), get("obs_w")
        centre = ca.reshape(get("centre"), 2, n)
        normal = ca.reshape(get("normal"), 2, n)
        stop = get("stop")
        wt = get("weights")
        wb = config.wheelbase

        xs, us = ca.MX.sym("xs", _STATE), ca.MX.sym("us", _CONTROL)
        rhs = ca.vertcat(xs[3] * ca.cos(xs[2]), xs[3] * ca.sin(xs[2]), xs[3] * ca.tan(us[1]) / wb, us[0])
        fc = ca.Function("f", [xs, us], [rhs])
        k1 = fc(xs, us)
        k2 = fc(xs + 0.5 * dt * k1, us)
        k3 = fc(xs + 0.5 * dt * k2, us)
        k4 = fc(xs + dt * k3, us)
        step = ca.Function("rk4", [xs, us], [xs + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)])

        prev_x = ca.horzcat(x0, X[:, :-1])
        dyn = X - step.map(n)(prev_x, U)
        du = (U - ca.horzcat(u_prev, U[:, :-1])) / dt
        pos = X[:2, :]
        err = X - ref
        cost = (wt[0] * ca.sumsqr(err[:2, :]) + wt[1] * ca.sumsqr(err[2, :]) + wt[2] * ca.sumsqr(err[3, :])
                + wt[3] * ca.sumsqr(U[0, :]) + wt[4] * ca.sumsqr(U[1, :])
                + wt[5] * ca.sumsqr(du[0, :]) + wt[6] * ca.sumsqr(du[1, :]))
        if m:
            rep = ca.repmat(pos, 1, m)  # column j*n + k = p_k
            diff = rep - obs
            dist = ca.sqrt(ca.sum1(diff * diff) + 1e-6)
            clear_rep = ca.reshape(ca.repmat(clear.T, n, 1), 1, m * n)
            w_rep = ca.reshape(ca.repmat(obs_w.T, n, 1), 1, m * n)
            x = clear_rep - dist
            eps = config.hinge_eps
            hinge = 0.5 * (x + ca.sqrt(x * x + eps * eps))
            cost = cost + wt[7] * ca.sum2(w_rep * hinge * hinge)
        lateral = ca.sum1((pos - centre) * normal)
        stop_row = stop[2] * (pos[0, :] - stop[0]) + stop[3] * (pos[1, :] - stop[1])
        g = ca.vertcat(ca.vec(dyn), du[0, :].T, du[1, :].T, lateral.T, stop_row.T)
        self.rows = {"dyn": slice(0, n * _STATE), "jerk": slice(n * _STATE, n * _STATE + n),
                     "steer_rate": slice(n * _STATE + n, n * _STATE + 2 * n),
                     "lateral": slice(n * _STATE + 2 * n, n * _STATE + 3 * n),
                     "stop": slice(n * _STATE + 3 * n, n * _STATE + 4 * n)}
        self.num_g = n * (_STATE + 4)
        opts = {"expand": True, "print_time": 0, "error_on_fail": False,
                "ipopt.print_level": 0, "ipopt.sb": "yes",
                "ipopt.max_iter": int(config.max_iter), "ipopt.tol": float(config.tol),
                "ipopt.acceptable_tol": float(config.acceptable_tol), "ipopt.mu_init": float(config.mu_init),
                "ipopt.nlp_scaling_method": "gradient-based" if config.nlp_scaling else "none"}
        if config.time_limit > 0.0:
            opts["ipopt.max_wall_time"] = float(config.time_limit)
        self.solver = ca.nlpsol("bicycle_refiner", "ipopt", {"x": w, "p": p, "f": cost, "g": g}, opts)
        self.g_fun = ca.Function("g", [w, p], [g])


class NLPRefiner:
    """Refines a candidate with the kinematic-bicycle NLP (ipopt through CasADi).

    Built once; each call to ``refine`` fills the parameter vector and solves, warm-started from
    the reference -- or, when the ego's current state and the route frame are (by value) those
    of the previous successful solve (re-planning the same instant, e.g. with another candidate
    or a new prediction), from that solve's solution, which typically cuts ipopt's iterations
    from ~20 to ~6. Not thread-safe (the last solution is kept); use one refiner per thread. An unsuccessful solve (ipopt status other than Solve_Succeeded /
    Solved_To_Acceptable_Level, a non-finite or infeasible result, or an exception) returns the
    reference with ``SolverInfo.fallback_reason`` set; nothing raises from inside the solver.

    Example:
        >>> refiner = NLPRefiner(NLPConfig(collision=1000.0))
        >>> trajectory, info = refiner.refine(problem)     # problem: planners.refine.problem.RefineProblem
    """

    def __init__(self, config: NLPConfig | None = None):
        self.config = NLPConfig() if config is None else config
        if not isinstance(self.config, NLPConfig):
            raise ConfigError(f"NLPRefiner expects an NLPConfig, got {type(self.config).__name__}")
        self._nlps: dict[tuple[int, float], _NLP] = {}
        # (n, dt) -> (current state, frame, solution w) of the last successful solve: a primal warm start
        self._last: dict[tuple[int, float], tuple[np.ndarray, object, np.ndarray]] = {}

    def reset(self) -> None:
        """Forget the last solution: the next solve starts from the reference (a cold start)."""
        self._last.clear()

    def nlp(self, num_steps: int, dt: float) -> _NLP:
        key = (int(num_steps), round(float(dt), 12))
        if key not in self._nlps:
            self._nlps[key] = _NLP(int(num_steps), float(dt), self.config)
        return self._nlps[key]

    # ------------------------------------------------------------------ inputs
    def _select_obstacles(self, problem: RefineProblem) -> np.ndarray:
        """Indices of the (at most max_obstacles) obstacles closest to the reference."""
        m = int(self.config.max_obstacles)
        if problem.num_obstacles == 0 or m == 0:
            return np.zeros(0, dtype=np.int64)
        clearance = problem.obstacle_radii + self.config.ego_radius + self.config.safety_margin
        gap = np.linalg.norm(problem.obstacles - problem.reference.xy[None], axis=-1).min(axis=1) - clearance
        active = np.flatnonzero(problem.obstacle_weights > 0.0)
        chosen = active[np.argsort(gap[active], kind="stable")[:m]]
        if active.size > m and logger.isEnabledFor(logging.DEBUG):
            logger.debug("NLP keeps %d of %d obstacles (max_obstacles)", m, active.size)
        return chosen

    def _inputs(self, problem: RefineProblem, nlp: _NLP):
        """Parameter vector, bounds and initial guess, all in the local frame at the current pose."""
        cfg, n, m = self.config, nlp.n, nlp.m
        cur = problem.current
        origin, theta0 = cur[:2].copy(), float(cur[PlanState.HEADING])
        loc = lambda xy: to_local(xy, origin, theta0)  # noqa: E731
        ref = problem.reference.states
        ref_xy = loc(ref[:, :2])
        ref_h = np.unwrap(np.concatenate([[0.0], wrap_angle(ref[:, PlanState.HEADING] - theta0)]))[1:]
        ref_v = np.maximum(ref[:, PlanState.SPEED], 0.0)
        pl = nlp.params
        p = np.zeros(pl.size)
        p[pl.slices["x0"]] = [0.0, 0.0, 0.0, cur[PlanState.SPEED]]
        steer0 = math.atan(cfg.wheelbase * cur[PlanState.CURVATURE])
        p[pl.slices["u_prev"]] = [cur[PlanState.ACCEL], steer0]
        p[pl.slices["ref"]] = np.column_stack([ref_xy, ref_h, ref_v]).ravel()
        frame = problem.frame
        # the route coordinates of each reference point: given by the caller (the lattice's) or projected
        s_all, d_all = frenet_coordinates(problem)
        s_ref, d_ref = s_all[1:], d_all[1:]
        obs = np.full((m, n, 2), _FAR)
        clear = np.zeros(m)
        obs_w = np.zeros(m)
        chosen = self._select_obstacles(problem)
        if chosen.size:
            obs[:chosen.size] = loc(problem.obstacles[chosen])
            clear[:chosen.size] = problem.obstacle_radii[chosen] + cfg.ego_radius + cfg.safety_margin
            obs_w[:chosen.size] = problem.obstacle_weights[chosen]
            if cfg.cap_cleared_obstacles and problem.obstacle_clear is not None:
                # the reference clears these (exact box check): no closer than its closest approach
                gap = np.linalg.norm(problem.obstacles[chosen] - ref[None, :, :2], axis=-1).min(axis=1)
                clear[:chosen.size] = np.where(problem.obstacle_clear[chosen],
                                               np.minimum(clear[:chosen.size], gap), clear[:chosen.size])
            if cfg.ignore_followers:  # their steps as followers are parked far away (no cost there)
                j_s, j_d = frenet_jacobian(frame, s_ref, d_ref)
                behind = followers(problem.obstacles[chosen], clear[:chosen.size], ref[:, :2], j_s, j_d, problem.dt)
                obs[:chosen.size][behind] = _FAR
        p[pl.slices["obs"]] = obs.reshape(m * n, 2).ravel()  # column j*n + k, (x, y) each
        p[pl.slices["clear"]] = clear
        p[pl.slices["obs_w"]] = obs_w
        # the stop line, or the reference's rest point when it comes to rest (hold the reference's stop)
        s_rest = rest_point(problem, s_all, cfg.rest_speed) if cfg.hold_reference_stop else None
        stop_s = stop_bound(problem, s_rest)
        centre_xy, heading = frame.to_cartesian(s_ref, np.zeros_like(s_ref))
        rel = heading - theta0
        p[pl.slices["centre"]] = loc(centre_xy).ravel()
        p[pl.slices["normal"]] = np.column_stack([-np.sin(rel), np.cos(rel)]).ravel()
        if stop_s is not None:
            stop_xy, stop_h = frame.to_cartesian(np.array([stop_s]), np.zeros(1))
            stop_p = loc(stop_xy)[0]
            p[pl.slices["stop"]] = [stop_p[0], stop_p[1], math.cos(stop_h[0] - theta0), math.sin(stop_h[0] - theta0)]
        else:
            p[pl.slices["stop"]] = [0.0, 0.0, 1.0, 0.0]
        p[pl.slices["weights"]] = cfg.weight_vector()

        inf = np.inf
        lbx = np.concatenate([np.tile([-inf, -inf, -inf, 0.0], n), np.tile([problem.accel_min, -cfg.steer_max], n)])
        ubx = np.concatenate([np.tile([inf, inf, inf, problem.speed_limit], n),
                              np.tile([problem.accel_max, cfg.steer_max], n)])
        lbg, ubg = np.zeros(nlp.num_g), np.zeros(nlp.num_g)
        lbg[nlp.rows["jerk"]], ubg[nlp.rows["jerk"]] = -problem.jerk_max, problem.jerk_max
        lbg[nlp.rows["steer_rate"]], ubg[nlp.rows["steer_rate"]] = -cfg.steer_rate_max, cfg.steer_rate_max
        lbg[nlp.rows["lateral"]], ubg[nlp.rows["lateral"]] = -problem.right, problem.left
        lbg[nlp.rows["stop"]] = -inf
        ubg[nlp.rows["stop"]] = 0.0 if stop_s is not None else inf

        x_guess = np.column_stack([ref_xy, ref_h, np.clip(ref_v, 0.0, problem.speed_limit)])
        a_guess = np.clip(ref[:, PlanState.ACCEL], problem.accel_min, problem.accel_max)
        s_guess = np.clip(np.arctan(cfg.wheelbase * ref[:, PlanState.CURVATURE]), -cfg.steer_max, cfg.steer_max)
        w0 = np.concatenate([x_guess.ravel(), np.column_stack([a_guess, s_guess]).ravel()])
        return p, lbx, ubx, lbg, ubg, w0, origin, theta0

    # ------------------------------------------------------------------- solve
    def refine(self, problem: RefineProblem, *, validate: bool = True) -> tuple[Trajectory, SolverInfo]:
        """The refined trajectory [F,6] (or the reference on failure) and what ipopt did.

        ``validate=False`` skips ``problem.validate()`` for a problem already validated (``RefineProblem.create``).
        """
        if validate:
            problem.validate()
        t_start = time.perf_counter()
        nlp = self.nlp(problem.num_steps, problem.dt)
        n = nlp.n
        p, lbx, ubx, lbg, ubg, w0, origin, theta0 = self._inputs(problem, nlp)
        key = (problem.num_steps, round(problem.dt, 12))
        last = self._last.get(key)
        if last is not None and np.array_equal(last[0], problem.current) and same_frame(last[1], problem.frame):
            w0 = np.clip(last[2], lbx, ubx)  # the same instant again: start from the previous solution
        try:
            sol = nlp.solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
            stats = nlp.solver.stats()
            w = np.asarray(sol["x"], dtype=np.float64).ravel()
            g = np.asarray(sol["g"], dtype=np.float64).ravel()
        except Exception as exc:  # noqa: BLE001 -- a solver failure must become a fallback
            return problem.reference, SolverInfo(
                solver="casadi", status="error", converged=False, solve_time=time.perf_counter() - t_start,
                fallback_reason=f"casadi/ipopt raised {type(exc).__name__}: {exc}")
        status = str(stats.get("return_status", "unknown"))
        iters = int(stats.get("iter_count", 0))
        finite = bool(np.all(np.isfinite(w)) and np.all(np.isfinite(g)))
        residual = float(max(np.max(np.maximum(lbx - w, 0.0), initial=0.0), np.max(np.maximum(w - ubx, 0.0), initial=0.0),
                             np.max(np.maximum(lbg - g, 0.0), initial=0.0), np.max(np.maximum(g - ubg, 0.0), initial=0.0))) \
            if finite else float("nan")
        reason = None
        if status not in _SUCCESS:
            reason = f"ipopt status '{status}' after {iters} iterations"
        elif not finite:
            reason = "ipopt returned a non-finite solution"
        elif residual > self.config.feasibility_tol:
            reason = f"ipopt solution violates its constraints by {residual:.3g}"
        elapsed = time.perf_counter() - t_start
        info = SolverInfo(solver="casadi", status=status, converged=reason is None, iterations=iters,
                          residual=residual, solve_time=elapsed, fallback_reason=reason)
        if reason is not None:
            logger.info("NLP refinement fell back to the reference: %s", reason)
            self._last.pop(key, None)
            return problem.reference, info
        self._last[key] = (problem.current.copy(), problem.frame, w)
        X = w[:n * _STATE].reshape(n, _STATE)
        U = w[n * _STATE:].reshape(n, _CONTROL)
        U_at = np.vstack([U[1:], U[-1:]])  # the control applied from t_k on (held at the last step)
        states = np.empty((n, len(PlanState)))
        states[:, :2] = to_global(X[:, :2], origin, theta0)
        states[:, PlanState.HEADING] = wrap_angle(X[:, 2] + theta0)
        states[:, PlanState.SPEED] = X[:, 3]
        states[:, PlanState.ACCEL] = U_at[:, 0]
        states[:, PlanState.CURVATURE] = np.tan(U_at[:, 1]) / self.config.wheelbase
        traj = Trajectory(states=states, dt=problem.dt, t0=problem.reference.t0)
        return traj.validate("NLPRefiner output"), info
