"""The refinement QP, stated once: what the OSQP, CasADi and cvxpy solvers of :mod:`planners.refine` solve.

The refinement contract (shared by every refiner and by :mod:`planners.differentiable`):

* :class:`RefineProblem` -- what to refine: the reference (best candidate) trajectory, the current ego
  state, the route's :class:`~coplan.geometry.FrenetFrame` and lateral corridor, the predicted
  obstacles (circles), an optional stop line and the kinematic bounds.
* :class:`RefineConfig` -- how: cost weights (:class:`CostWeight` orders them as a vector), the
  circle/clearance geometry, the obstacle-constraint budget and the solver settings.

The statement itself is :func:`assemble`: ``QPData``, the numbers of

    min 0.5 z'Pz + q'z   s.t.   l <= A z <= u        (z [n], A [rows, n]; rows of l = u are equalities)

on the fixed sparsity patterns of a :class:`Layout`, built from the :class:`Linearisation` of the
problem (:func:`linearise`), the bounds (:func:`bounds`) and the cost (``P = sum_i w_i P_i``,
``q = sum_i w_i q_i``: :attr:`Layout.p_basis`, :func:`q_basis`). The solvers only translate it:
``planners.refine.osqp`` (the direct OSQP API, warm-started; what ``plan()`` uses),
``planners.refine.casadi`` (CasADi ``qpsol``; the same module holds the kinematic-bicycle NLP, a
different formulation), ``planners.refine.cvxpy`` (cvxpy, also the parametric statement of the
cvxpylayers layer) and ``planners.differentiable`` (torch gradients through its KKT conditions).

The QP (F steps of ``dt``; step k is at t0 + k*dt, k = 1..F)
-----------------------------------------------------------
Variables, F each (:class:`Block` orders them in ``z``): arc length s and lateral offset d (left
positive) in the frame, their rates s' (path speed), s'', s''' (jerk), d', d'', and one clearance
slack per obstacle-constraint slot (m slots per step, ``RefineConfig.obstacles_per_step``).
Derivatives are backward finite differences tied in by equality constraints,

    x_k = x_{k-1} + dt * x'_k      for (x, x') in (s, s'), (s', s''), (s'', s'''), (d, d'), (d', d''),

with x_0 the current Frenet state (s, s' = v cos(dh)/(1 - kappa d), s'' = a cos(dh), d,
d' = v sin(dh); dh is the heading relative to the frame). This "lifted" form is equivalent to
writing the differences out (``s''_k = (s_k - 2 s_{k-1} + s_{k-2})/dt^2``), but its cost is
diagonal and its rows hold entries 1 and dt instead of 1/dt^3: OSQP converges in a few dozen
iterations and its polishing recovers the exact solution, where the difference form, ill
conditioned by the 1/dt^6 jerk terms, stalled at metre-level errors.

Cost (every sum runs over k = 1..F; weights in :class:`RefineConfig`)::

    track_s |s - s_ref|^2 + track_d |d - d_ref|^2 + accel |s''|^2 + jerk |s'''|^2
    + lateral_offset |d|^2 + lateral_rate |d'|^2 + lateral_accel |d''|^2
    + slack * sum_j w_j sigma_j + 0.5 * slack_quadratic * |sigma|^2

Constraints::

    0 <= s'_k <= speed_limit          accel_min <= s''_k <= accel_max     |s'''_k| <= jerk_max
    -right_k <= d_k <= left_k         s_k <= min(stop_s, s_rest)           sigma >= 0
    lo_k s'_k <= d'_k <= hi_k s'_k    (heading band)
    n_j . (p(s_k, d_k) - o_j) >= r_j - sigma_j       (linearised collision half-planes)

Heading and stops
-----------------
s and d are separate variables, and without a coupling the QP is free to move d while s' is zero:
at low speed the refined plan then slides sideways, and its heading (the direction of the
positions' differences) jumps, up to 90 deg at standstill (the closed-loop ego left its lanes
that way). The heading rows bound the plan's slope dd/ds to a band around the frame direction and
the reference's own slope rho_k (its chord; its heading column where it barely moves):
``min(rho_k, rho_0) - beta_k <= d'_k / s'_k <= max(rho_k, rho_0) + beta_k`` with rho_0 the ego's
current direction and beta_k = tan(min(``max_heading_deviation``, ``max_curvature`` x the distance
the reference has driven by step k)): the plan turns away from its reference no faster than a car
steers, so at a crawl it cannot swerve. Written as the two linear rows above; at s' = 0 they force
d' = 0: no lateral motion without forward motion. They always admit going on in the current
direction, so they never make the QP infeasible; a current state outside the corridor gets the
corridor bound relaxed to its fastest heading-limited return (:func:`reachable_corridor`).

A reference that comes to rest (``hold_reference_stop``; its last step slower than ``rest_speed``,
:func:`rest_point`) bounds s by its rest point ``s_rest`` (:func:`stop_bound`): the refinement
smooths a stop the scorer chose (for a red light, a conflict point, a predicted collision), it
never undoes it. Agents closing in from behind (:func:`followers`; ``ignore_followers``) get no
rows at those steps: keeping the distance is theirs, and their half-planes only push the plan
forward, faster than its reference and through its stop. Obstacles the caller's exact check found
the reference to clear (``RefineProblem.obstacle_clear``, ``cap_cleared_obstacles``) keep the plan
no closer than the reference where that is inside their circle, instead of the circle's full
clearance (one circle of half a car's diagonal reaches into the next lane, and every oncoming car
there would push the plan to the kerb).

The kinematic bounds act on the path rate s' (for a small heading error and |kappa d| << 1 it is
the ego speed; documented approximation). When the current state already violates a bound (speed
above the limit, acceleration outside its bounds) the bound follows the fastest jerk-limited
return to it instead (:func:`reachable_bounds`), so such a state does not make the QP infeasible.

Collision constraints (the linearisation)
-----------------------------------------
Agents are circles: obstacle a at step k has centre ``o_ak`` (its predicted position) and
clearance ``r_a = obstacle_radii[a] + ego_radius + safety_margin`` (the ego is one circle around
its reference point). Each pair (a, k) gets a separating direction n (unit vector, pointing from
the obstacle towards where the ego should be):

* normally ``n = (p_ref_k - o_ak)/|p_ref_k - o_ak|``, from the obstacle centre to the reference
  point: the half-plane is tangent to the clearance circle on the reference's side;
* when the reference itself enters the clearance (the best candidate grazes a predicted mode),
  that direction would flip from "behind" to "ahead" as the reference passes through and the
  half-planes of consecutive steps could only be met by jumping over the obstacle between two
  samples. Such an obstacle gets one decision instead: side-step (n = the path normal away from
  it while the reference overlaps it along the path) when the corridor has room for the missing
  clearance on the other side; otherwise yield (n = -tangent, stay behind it) when it was ahead
  of the reference where the reference entered its clearance, or pass (n = +tangent) when it was
  behind, and once it is laterally clear of the reference point, n is the path normal pointing
  away from it (keep to my side). See ``_decided_directions``.

With ``gap = n.(p_ref - o) - r`` (how far the reference keeps, > 0, or violates, < 0, the
half-plane), the ``m`` pairs of each step with the smallest gap below ``activation_distance`` fill
that step's slots. The ego position is linearised around the reference, ``p(s, d) ~ p_ref +
J_s (s - s_ref) + J_d (d - d_ref)`` with the frame's exact Jacobian (:func:`frenet_jacobian`):

    (n.J_s) s_k + (n.J_d) d_k + sigma_j >= r - n.(p_ref_k - o) + (n.J_s) s_ref_k + (n.J_d) d_ref_k .

(:func:`slot_rows` computes these rows, in numpy or in torch for the differentiable layer.) The
half-plane is a conservative (inner) approximation of "outside the circle" near the reference.
The slack turns it into an exact L1 penalty: with ``slack`` large enough the constraint holds
whenever it can, and an unreachable clearance degrades gracefully instead of making the QP
infeasible. Each slot's slack cost is scaled by the obstacle's weight (its mode probability).

Obstacle radii (circle approximation of boxes): :func:`covering_radius` gives the radius of n
equal circles covering a length x width box (n = 1: half its diagonal, conservative);
:func:`obstacles_from_prediction` expands a multimodal prediction into weighted circles.

The structure is fixed: the sparsity patterns of P and A depend only on (F, m) (:class:`Layout`),
constraint rows for all F*m slots exist and unused slots get ``l = -inf, u = +inf``, so a solver
can set its workspace up once per (F, dt) and afterwards only update numbers.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp

from coplan.candidates import plan_from_xy_derivatives
from coplan.errors import ConfigError, ShapeError
from coplan.geometry import FrenetFrame, wrap_angle
from coplan.types import PlanState, SolverInfo, Trajectory

__all__ = [
    "CostWeight", "RefineConfig", "RefineProblem", "path_frame", "covering_radius", "select_obstacle_modes",
    "obstacles_from_prediction", "frenet_coordinates", "frenet_jacobian", "frenet_to_trajectory", "same_frame",
    "Block", "Layout", "Linearisation", "linearise", "slot_rows", "rest_point", "stop_bound", "followers",
    "q_basis", "bounds", "reachable_corridor", "reachable_bounds", "reference_primal", "QPData", "assemble",
    "QPSolution", "solution", "refined_trajectory", "with_reason",
]

_DEGENERATE_DISTANCE = 1e-3  # [m] below this the separating direction falls back to -tangent


# --------------------------------------------------------------------------- config
class CostWeight(IntEnum):
    """Order of the cost-weight vector (``RefineConfig.weight_vector()``, the differentiable layer)."""

    TRACK_S = 0  # [1/m^2] longitudinal tracking of the reference
    TRACK_D = 1  # [1/m^2] lateral tracking of the reference
    ACCEL = 2  # [s^4/m^2] longitudinal acceleration
    JERK = 3  # [s^6/m^2] longitudinal jerk
    LATERAL_OFFSET = 4  # [1/m^2] offset from the route centre (d = 0)
    LATERAL_RATE = 5  # [s^2/m^2] lateral velocity
    LATERAL_ACCEL = 6  # [s^4/m^2] lateral acceleration
    SLACK = 7  # [1/m] L1 price of a metre of missing clearance (times the obstacle's weight)


@dataclass(frozen=True)
class RefineConfig:
    """Weights, geometry and solver settings of the refinement QP (units next to each value).

    Derive variants with ``dataclasses.replace``; values are checked on construction.
    """

    # cost weights (see CostWeight for the order of weight_vector())
    track_s: float = 1.0  # [1/m^2]
    track_d: float = 2.0  # [1/m^2]
    accel: float = 1.0  # [s^4/m^2]
    jerk: float = 0.1  # [s^6/m^2]
    lateral_offset: float = 0.1  # [1/m^2]
    lateral_rate: float = 1.0  # [s^2/m^2]
    lateral_accel: float = 1.0  # [s^4/m^2]
    slack: float = 1000.0  # [1/m] exact-penalty price of clearance violation
    slack_quadratic: float = 10.0  # [1/m^2] keeps the QP strictly convex in the slacks
    # collision geometry
    ego_radius: float = 1.2  # [m] ego circle around its reference point
    safety_margin: float = 0.3  # [m] added to every clearance
    activation_distance: float = 6.0  # [m] gap below which an obstacle step gets a constraint
    obstacles_per_step: int = 2  # constraint slots per step (fixes the QP structure)
    ignore_followers: bool = True  # agents closing in from behind along the path get no constraint
    cap_cleared_obstacles: bool = True  # RefineProblem.obstacle_clear caps those obstacles' clearance
    # coupling of the lateral to the longitudinal motion (see "Heading and stops" in the module doc)
    max_heading_deviation: float | None = 0.3  # [rad] |heading - reference heading| bound; None: no bound
    max_curvature: float = 0.2  # [1/m] ... reached no faster than this turning (1/R_min of a car)
    hold_reference_stop: bool = True  # a reference that comes to rest bounds s by its rest point
    rest_speed: float = 0.1  # [m/s] a reference ending slower than this has come to rest
    # OSQP settings
    rho: float = 0.1  # OSQP's initial ADMM step (adapted during the solve); 0.01 halves cold iterations on
    #                   intersection scenes but leaves polishing (the gradients' exact active set) more often undone
    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    max_iter: int = 4000
    time_limit: float = 0.0  # [s] per solve; 0 = no limit
    polish: bool = True  # active-set polishing (exact solutions, exact duals)
    warm_start: bool = True  # warm-start each solve from the previous one
    check_termination: int = 5  # [iterations] between OSQP's convergence checks

    def __post_init__(self):
        for name in ("track_s", "track_d", "slack_quadratic"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"RefineConfig.{name} must be > 0 (keeps the QP strictly convex), "
                                  f"got {getattr(self, name)}")
        for name in ("accel", "jerk", "lateral_offset", "lateral_rate", "lateral_accel", "slack",
                     "ego_radius", "safety_margin", "activation_distance", "time_limit"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"RefineConfig.{name} must be finite and >= 0, got {value}")
        if self.max_heading_deviation is not None and not (0.0 < self.max_heading_deviation < 0.5 * math.pi):
            raise ConfigError(f"RefineConfig.max_heading_deviation must be None or in (0, pi/2) rad, "
                              f"got {self.max_heading_deviation}")
        if not (math.isfinite(self.max_curvature) and self.max_curvature > 0.0):
            raise ConfigError(f"RefineConfig.max_curvature must be finite and > 0, got {self.max_curvature}")
        if not (math.isfinite(self.rest_speed) and self.rest_speed >= 0.0):
            raise ConfigError(f"RefineConfig.rest_speed must be finite and >= 0, got {self.rest_speed}")
        if int(self.obstacles_per_step) != self.obstacles_per_step or self.obstacles_per_step < 0:
            raise ConfigError(f"RefineConfig.obstacles_per_step must be an integer >= 0, "
                              f"got {self.obstacles_per_step}")
        if not (math.isfinite(self.rho) and self.rho > 0.0):
            raise ConfigError(f"RefineConfig.rho must be finite and > 0, got {self.rho}")
        if not (self.eps_abs > 0.0 and self.eps_rel >= 0.0):
            raise ConfigError(f"RefineConfig eps_abs must be > 0 and eps_rel >= 0, got {self.eps_abs}, {self.eps_rel}")
        for name in ("max_iter", "check_termination"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ConfigError(f"RefineConfig.{name} must be an integer >= 1, got {value}")

    def weight_vector(self) -> np.ndarray:
        """[W] float64 cost weights in :class:`CostWeight` order."""
        return np.array([self.track_s, self.track_d, self.accel, self.jerk, self.lateral_offset,
                         self.lateral_rate, self.lateral_accel, self.slack], dtype=np.float64)



def path_frame(current: np.ndarray, reference: Trajectory, min_spacing: float = 0.05,
               min_length: float = 5.0) -> FrenetFrame:
    """A Frenet frame along the reference's own path, starting at the current position.

    Points closer than ``min_spacing`` [m] to the previous kept point are dropped (a stopping
    reference repeats its position); a path shorter than ``min_length`` [m] is extended straight
    along the last heading, so a reference at standstill still has a frame.
    """
    cur = np.asarray(current, dtype=np.float64)
    pts = [cur[:2]]
    for p in np.asarray(reference.xy, dtype=np.float64):
        if np.hypot(*(p - pts[-1])) >= min_spacing:
            pts.append(p)
    pts = np.asarray(pts)
    length = float(np.hypot(*np.diff(pts, axis=0).T).sum()) if len(pts) > 1 else 0.0
    if length < min_length:
        if len(pts) > 1:
            heading = math.atan2(*(pts[-1] - pts[-2])[::-1])
        else:
            heading = float(cur[PlanState.HEADING])
        direction = np.array([math.cos(heading), math.sin(heading)])
        pts = np.vstack([pts, pts[-1] + (min_length - length + 1.0) * direction])
    return FrenetFrame(pts)


@dataclass(frozen=True)
class RefineProblem:
    """One refinement: the reference to smooth and what to respect, in global (map) coordinates.

    Fields (F steps of ``reference.dt``, A obstacles):
        reference         Trajectory [F,6] ``PlanState`` columns: the best candidate; also the
                          fallback when a solve fails
        current           [6] ego state at t0 in ``PlanState`` columns
        frame             FrenetFrame of the route (``path_frame`` builds one along the reference)
        left, right       [F] corridor half-widths [m] at each step: -right_k <= d_k <= left_k
        obstacles         [A,F,2] predicted centres [m] of the others (one row per agent mode or
                          per covering circle, see ``obstacles_from_prediction``)
        obstacle_radii    [A] circle radii [m] (the ego radius and margin are added by the config)
        obstacle_weights  [A] importance in [0, 1], e.g. the mode probability; 0 disables a row
        stop_s            [m] arc length of a stop line along ``frame`` (s_k <= stop_s: the bound of the
                          ego's reference point, e.g. the line minus half the ego's length), or None
        speed_limit       [m/s] upper bound of the path speed
        accel_min, accel_max  [m/s^2] longitudinal acceleration bounds (accel_min <= 0 <= accel_max)
        jerk_max          [m/s^3] bound of |jerk|
        frenet            optional [F+1,2] (s, d) of the current position (row 0) and of the reference
                          (rows 1..F) in ``frame``, when the caller has them (a lattice built in the
                          route frame does); saves the projection, else ``frame.project`` computes them
        obstacle_clear    optional [A] bool: the caller's exact (oriented-box) check found that the
                          reference never touches obstacle a. Its circle is a conservative stand-in
                          (one circle of half the box diagonal reaches 4 m sideways for a car, into
                          the next lane), so for such an obstacle the clearance is capped at the
                          reference's own distance to it: the plan may not get closer than the
                          reference where that is inside the circle, but is not pushed away either

    Build with :meth:`create` for defaults (path frame, scalar corridor, no obstacles).
    """

    reference: Trajectory
    current: np.ndarray
    frame: FrenetFrame
    left: np.ndarray
    right: np.ndarray
    obstacles: np.ndarray
    obstacle_radii: np.ndarray
    obstacle_weights: np.ndarray
    stop_s: float | None = None
    speed_limit: float = 15.0  # [m/s]
    accel_min: float = -6.0  # [m/s^2]
    accel_max: float = 3.0  # [m/s^2]
    jerk_max: float = 10.0  # [m/s^3]
    frenet: np.ndarray | None = None  # [F+1,2] (s, d) of current + reference, optional
    obstacle_clear: np.ndarray | None = None  # [A] bool, the reference clears obstacle a (exact check)

    @property
    def num_steps(self) -> int:
        return self.reference.num_steps

    @property
    def dt(self) -> float:
        return float(self.reference.dt)

    @property
    def num_obstacles(self) -> int:
        return int(self.obstacles.shape[0])

    @classmethod
    def create(cls, reference: Trajectory, current: np.ndarray, *, frame: FrenetFrame | None = None,
               left: float | np.ndarray = 1.75, right: float | np.ndarray = 1.75,
               obstacles: np.ndarray | None = None, obstacle_radii: np.ndarray | float | None = None,
               obstacle_weights: np.ndarray | float | None = None, **bounds: Any) -> "RefineProblem":
        """Fill defaults and validate.

        ``frame=None`` uses :func:`path_frame` of the reference; scalar ``left``/``right`` and
        radii/weights broadcast; ``obstacles=None`` means none. ``bounds`` are the remaining
        fields (``stop_s``, ``speed_limit``, ``accel_min``, ``accel_max``, ``jerk_max``, ``frenet``).

        Example:
            >>> problem = RefineProblem.create(best, ego_state, frame=route_frame, left=1.5, right=1.5,
            ...                                obstacles=centres, obstacle_radii=radii, stop_s=42.0)
            >>> trajectory, info = QPRefiner().refine(problem)
        """
        f = reference.num_steps
        current = np.asarray(current, dtype=np.float64)
        if frame is None:
            frame = path_frame(current, reference)
        obstacles = np.zeros((0, f, 2)) if obstacles is None else np.asarray(obstacles, dtype=np.float64)
        a = obstacles.shape[0] if obstacles.ndim == 3 else -1
        radii = np.broadcast_to(np.asarray(2.0 if obstacle_radii is None else obstacle_radii, np.float64),
                                (max(a, 0),)).copy()
        weights = np.broadcast_to(np.asarray(1.0 if obstacle_weights is None else obstacle_weights, np.float64),
                                  (max(a, 0),)).copy()
        problem = cls(reference=reference, current=current, frame=frame,
                      left=np.broadcast_to(np.asarray(left, np.float64), (f,)).copy(),
                      right=np.broadcast_to(np.asarray(right, np.float64), (f,)).copy(),
                      obstacles=obstacles, obstacle_radii=radii, obstacle_weights=weights, **bounds)
        return problem.validate()

    def validate(self, where: str = "RefineProblem") -> "RefineProblem":
        """Check shapes, finiteness and bound consistency; raises ShapeError / ConfigError naming the field."""
        if not isinstance(self.reference, Trajectory):
            raise ShapeError(f"{where}: reference must be a Trajectory, got {type(self.reference).__name__}")
        self.reference.validate(f"{where}.reference")
        if self.reference.states.ndim != 2:
            raise ShapeError(f"{where}: reference must be one trajectory [F,{len(PlanState)}], "
                             f"got shape {self.reference.states.shape}")
        f = self.num_steps
        if not isinstance(self.frame, FrenetFrame):
            raise ShapeError(f"{where}: frame must be a coplan.geometry.FrenetFrame, got {type(self.frame).__name__}")

        def arr(name, shape):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray):
                raise ShapeError(f"{where}: {name} must be a numpy array, got {type(a).__name__}")
            if a.shape != shape:
                raise ShapeError(f"{where}: {name} must have shape {shape}, got {a.shape}")
            if a.dtype.kind != "f":
                raise ShapeError(f"{where}: {name} must be floating point, got {a.dtype}")
            bad = ~np.isfinite(a)
            if bad.any():
                first = tuple(int(i) for i in np.argwhere(bad)[0])
                raise ShapeError(f"{where}: {name} has {int(bad.sum())} non-finite values, first at index {first}")
            return a

        arr("current", (len(PlanState),))
        for name in ("left", "right"):
            if np.any(arr(name, (f,)) < 0.0):
                raise ShapeError(f"{where}: {name} half-widths must be >= 0, got min {getattr(self, name).min()}")
        if self.obstacles.ndim != 3:
            raise ShapeError(f"{where}: obstacles must be [A,F={f},2], got shape {self.obstacles.shape}")
        a = self.obstacles.shape[0]
        arr("obstacles", (a, f, 2))
        if np.any(arr("obstacle_radii", (a,)) < 0.0):
            raise ShapeError(f"{where}: obstacle_radii must be >= 0")
        w = arr("obstacle_weights", (a,))
        if np.any((w < 0.0) | (w > 1.0)):
            raise ShapeError(f"{where}: obstacle_weights must lie in [0, 1], got range [{w.min()}, {w.max()}]")
        if self.frenet is not None:
            arr("frenet", (f + 1, 2))
        if self.obstacle_clear is not None:
            oc = self.obstacle_clear
            if not isinstance(oc, np.ndarray) or oc.shape != (a,) or oc.dtype != bool:
                raise ShapeError(f"{where}: obstacle_clear must be a bool array of shape ({a},), got "
                                 f"{getattr(oc, 'dtype', type(oc).__name__)} {getattr(oc, 'shape', '')}")
        if self.stop_s is not None and not math.isfinite(self.stop_s):
            raise ConfigError(f"{where}: stop_s must be finite or None, got {self.stop_s}")
        if not (math.isfinite(self.speed_limit) and self.speed_limit > 0.0):
            raise ConfigError(f"{where}: speed_limit must be finite and > 0 m/s, got {self.speed_limit}")
        if not (math.isfinite(self.accel_min) and math.isfinite(self.accel_max)
                and self.accel_min <= 0.0 <= self.accel_max):
            raise ConfigError(f"{where}: need accel_min <= 0 <= accel_max (finite), got "
                              f"{self.accel_min}, {self.accel_max}")
        if not (math.isfinite(self.jerk_max) and self.jerk_max > 0.0):
            raise ConfigError(f"{where}: jerk_max must be finite and > 0 m/s^3, got {self.jerk_max}")
        return self


def covering_radius(length: np.ndarray | float, width: np.ndarray | float, n_circles: int = 1) -> np.ndarray:
    """Radius [m] of ``n_circles`` equal circles, centred along the box's length, that cover a box.

    Each circle covers a (length/n) x width piece: r = 0.5 * hypot(length/n, width). One circle
    (half the diagonal) is conservative; three circles fit a car much more tightly.
    """
    if int(n_circles) != n_circles or n_circles < 1:
        raise ConfigError(f"n_circles must be an integer >= 1, got {n_circles}")
    return 0.5 * np.hypot(np.asarray(length, np.float64) / n_circles, np.asarray(width, np.float64))


def select_obstacle_modes(probabilities: np.ndarray, *, top_k: int = 2,
                          min_probability: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """(agent [M], mode [M]) indices of the modes :func:`obstacles_from_prediction` turns into circles.

    Per agent the ``top_k`` most probable modes of probabilities [A,K] whose probability is at
    least ``min_probability``; agent-major, most probable first. The differentiable layer
    gathers the same modes from torch predictions with these indices.
    """
    pr = np.asarray(probabilities, dtype=np.float64)
    if pr.ndim != 2:
        raise ShapeError(f"probabilities must be [A,K], got shape {pr.shape}")
    order = np.argsort(-pr, axis=1)[:, :max(int(top_k), 0)]  # [A,k] most probable modes first
    agent, slot = np.nonzero(np.take_along_axis(pr, order, axis=1) >= min_probability)  # agent-major
    return agent, order[agent, slot]


def obstacles_from_prediction(trajectories: np.ndarray, probabilities: np.ndarray, sizes: np.ndarray, *,
                              top_k: int = 2, min_probability: float = 0.05,
                              n_circles: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted circles for the refiners from one candidate's multimodal prediction.

    Args:
        trajectories:  [A,K,F,2] predicted positions [m] (``Prediction.trajectories`` of the chosen candidate)
        probabilities: [A,K] mode probabilities
        sizes:         [A,2+] length, width [m] of each agent (``AgentTracks.sizes``)
        top_k:         modes kept per agent (the most probable), each above ``min_probability``
        n_circles:     covering circles per box, spread along the heading of motion
    Returns:
        (centres [M,F,2], radii [M], weights [M]) with weight = the mode probability.
    """
    tr = np.asarray(trajectories, dtype=np.float64)
    pr = np.asarray(probabilities, dtype=np.float64)
    sz = np.asarray(sizes, dtype=np.float64)
    if tr.ndim != 4 or tr.shape[-1] != 2:
        raise ShapeError(f"trajectories must be [A,K,F,2], got shape {tr.shape}")
    a, k, f, _ = tr.shape
    if pr.shape != (a, k):
        raise ShapeError(f"probabilities must be [A={a},K={k}], got shape {pr.shape}")
    if sz.ndim != 2 or sz.shape[0] != a or sz.shape[1] < 2:
        raise ShapeError(f"sizes must be [A={a},2+] (length, width, ...), got shape {sz.shape}")
    if not (np.all(np.isfinite(tr)) and np.all(np.isfinite(pr))):
        raise ShapeError("trajectories and probabilities must be finite (NaN predictions are rejected)")
    agent, mode = select_obstacle_modes(pr, top_k=top_k, min_probability=min_probability)
    if agent.size == 0:
        return np.zeros((0, f, 2)), np.zeros(0), np.zeros(0)
    paths = tr[agent, mode]  # [M,F,2]
    n = int(n_circles)
    radius = covering_radius(sz[agent, 0], sz[agent, 1], n)  # [M]
    if n > 1:  # circles spread along the heading of motion (the first step takes the second's direction)
        step = np.diff(paths, axis=1, prepend=paths[:, :1])
        if f > 1:
            step[:, 0] = step[:, 1]
        heading = np.arctan2(step[..., 1], step[..., 0])
        direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # [M,F,2]
        offsets = (np.arange(n) - 0.5 * (n - 1))[None, :] * (sz[agent, 0] / n)[:, None]  # [M,n]
        paths = paths[:, None] + offsets[..., None, None] * direction[:, None]  # [M,n,F,2]
    else:
        paths = paths[:, None]
    centres = paths.reshape(-1, f, 2)
    radii = np.repeat(radius, n)
    weights = np.clip(np.repeat(pr[agent, mode], n), 0.0, 1.0)
    return centres, radii, weights


# ------------------------------------------------------------------- Frenet helpers
def frenet_coordinates(problem: RefineProblem) -> tuple[np.ndarray, np.ndarray]:
    """(s [F+1], d [F+1]) [m] in ``problem.frame``: row 0 the current position, rows 1..F the reference.

    ``problem.frenet`` when the caller gave them (the lattice's own coordinates), else projected.
    """
    if problem.frenet is None:
        return problem.frame.project(np.vstack([problem.current[None, :2], problem.reference.xy]))
    return problem.frenet[:, 0], problem.frenet[:, 1]


def same_frame(a: FrenetFrame | None, b: FrenetFrame | None) -> bool:
    """Whether two frames are the same polyline (routes are rebuilt at every planning call: compare by value)."""
    if a is None or b is None:
        return False
    return a is b or (a.points.shape == b.points.shape and np.array_equal(a.points, b.points))

_FRAME_CONSTANTS: "weakref.WeakKeyDictionary[FrenetFrame, tuple]" = weakref.WeakKeyDictionary()


def _frame_constants(frame: FrenetFrame) -> tuple:
    """(segment lengths, unit directions, vertex normals, normal change per metre), cached per frame."""
    cached = _FRAME_CONSTANTS.get(frame)
    if cached is None:
        seg = np.diff(frame.points, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        u = seg / seg_len[:, None]
        # heading_at at a vertex evaluates the blended normal there, i.e. the vertex normal
        theta_v = frame.heading_at(frame.s)
        n_v = np.stack([-np.sin(theta_v), np.cos(theta_v)], axis=-1)
        m = (n_v[1:] - n_v[:-1]) / seg_len[:, None]
        cached = _FRAME_CONSTANTS[frame] = (seg_len, u, n_v, m)
    return cached


def frenet_jacobian(frame: FrenetFrame, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact Jacobian of ``frame.to_cartesian``: s, d [...] -> (dxy/ds [...,2], dxy/dd [...,2]).

    Follows the frame's documented construction: along segment i the point is
    ``c_i + tau u_i + d N(tau)/|N(tau)|`` with the linearly blended normal
    ``N(tau) = n_i + tau (n_{i+1} - n_i)/len_i`` (the vertex normals n are read back with
    ``heading_at`` at the vertices); beyond the ends the frame is straight. At a vertex the
    derivative along the following segment is returned.
    """
    s, d = np.broadcast_arrays(np.asarray(s, np.float64), np.asarray(d, np.float64))
    seg_len, u, n_v, m = _frame_constants(frame)
    i = np.clip(np.searchsorted(frame.s, s, side="right") - 1, 0, len(seg_len) - 1)
    tau = s - frame.s[i]
    inside = (tau >= 0.0) & (tau < seg_len[i])
    tau_c = np.clip(tau, 0.0, seg_len[i])
    mi = m[i]
    normal = n_v[i] + tau_c[..., None] * mi
    norm = np.linalg.norm(normal, axis=-1, keepdims=True)
    unit = normal / norm
    dunit = (mi - unit * np.sum(unit * mi, axis=-1, keepdims=True)) / norm
    j_s = u[i] + np.where(inside[..., None], d[..., None] * dunit, 0.0)
    return j_s, unit


def frenet_to_trajectory(frame: FrenetFrame, s: np.ndarray, d: np.ndarray, current: np.ndarray,
                         dt: float, t0: float = 0.0) -> Trajectory:
    """``PlanState`` trajectory [F,6] from a Frenet solution s, d [F] (steps t0 + k*dt, k = 1..F).

    Positions come from the frame; velocity is the central difference of the positions with the
    current position prepended, acceleration the central difference of the velocities with the
    current velocity prepended (second-order one-sided at the last step); heading, speed, accel
    and curvature follow with ``plan_from_xy_derivatives``.
    """
    xy, _ = frame.to_cartesian(np.asarray(s, np.float64), np.asarray(d, np.float64))
    cur = np.asarray(current, np.float64)
    pts = np.vstack([cur[None, :2], xy])  # [F+1,2], index 0 = now
    heading0 = cur[PlanState.HEADING]
    vel = np.empty_like(pts)
    vel[0] = cur[PlanState.SPEED] * np.array([math.cos(heading0), math.sin(heading0)])
    acc = np.empty_like(xy)
    if len(xy) > 1:
        vel[1:-1] = (pts[2:] - pts[:-2]) / (2.0 * dt)
        vel[-1] = (3.0 * pts[-1] - 4.0 * pts[-2] + pts[-3]) / (2.0 * dt)
        acc[:-1] = (vel[2:] - vel[:-2]) / (2.0 * dt)
        acc[-1] = (3.0 * vel[-1] - 4.0 * vel[-2] + vel[-3]) / (2.0 * dt)
    else:
        vel[1] = (pts[1] - pts[0]) / dt
        acc[:] = (vel[1] - vel[0]) / dt
    vel = vel[1:]
    states = plan_from_xy_derivatives(xy[:, 0], vel[:, 0], acc[:, 0], xy[:, 1], vel[:, 1], acc[:, 1],
                                      initial_heading=cur[PlanState.HEADING])
    return Trajectory(states=states, dt=float(dt), t0=float(t0))

class Block(IntEnum):
    """The F-long variable blocks of the QP, in the order they sit in ``z`` (slacks follow)."""

    S = 0  # [m] arc length s_k
    SPEED = 1  # [m/s] s'_k = (s_k - s_{k-1}) / dt
    ACCEL = 2  # [m/s^2] s''_k = (s'_k - s'_{k-1}) / dt
    JERK = 3  # [m/s^3] s'''_k = (s''_k - s''_{k-1}) / dt
    D = 4  # [m] lateral offset d_k
    LATERAL_RATE = 5  # [m/s] d'_k
    LATERAL_ACCEL = 6  # [m/s^2] d''_k


# (state block, its rate block) pairs tied by x_k = x_{k-1} + dt * rate_k, with x_0 the current value
_CHAINS = ((Block.S, Block.SPEED), (Block.SPEED, Block.ACCEL), (Block.ACCEL, Block.JERK),
           (Block.D, Block.LATERAL_RATE), (Block.LATERAL_RATE, Block.LATERAL_ACCEL))
_BOXED = (Block.S, Block.SPEED, Block.ACCEL, Block.JERK, Block.D)  # blocks with bound rows
# diagonal cost per unit weight: (weight, block)
_DIAGONAL_COST = ((CostWeight.TRACK_S, Block.S), (CostWeight.TRACK_D, Block.D), (CostWeight.ACCEL, Block.ACCEL),
                  (CostWeight.JERK, Block.JERK), (CostWeight.LATERAL_OFFSET, Block.D),
                  (CostWeight.LATERAL_RATE, Block.LATERAL_RATE), (CostWeight.LATERAL_ACCEL, Block.LATERAL_ACCEL))


def _halfplane_rows(xp, centres, clearance, p_ref, j_s, j_d, s_ref, d_ref, fixed_dir, fixed):
    """Coefficients of the linearised clearance rows ``g_s s + g_d d + sigma >= b`` (numpy or torch).

    All arguments are [Q,...] arrays of one backend ``xp`` (the numpy or torch module). The
    separating direction is ``(p_ref - o)/|p_ref - o|``, or ``fixed_dir`` [Q,2] where ``fixed`` [Q]
    (a yield / pass / keep-side decision, see ``linearise``). Returns (g_s [Q], g_d [Q], b [Q]).
    """
    delta = p_ref - centres
    sq = (delta * delta).sum(-1)
    dist = xp.sqrt(xp.where(fixed, xp.ones_like(sq), sq))
    normal = xp.where(fixed[..., None], fixed_dir, delta / dist[..., None])
    along = (normal * delta).sum(-1)  # n . (p_ref - o): |p_ref - o| for the natural direction
    g_s = (normal * j_s).sum(-1)
    g_d = (normal * j_d).sum(-1)
    b = clearance - along + g_s * s_ref + g_d * d_ref
    return g_s, g_d, b


def slot_rows(xp, lin: "Linearisation", layout: "Layout", centres, used: np.ndarray,
              convert: Callable = lambda a: a):
    """The clearance rows ``g_s s_k + g_d d_k + sigma_j >= b`` of the slots ``used`` (indices into F*m).

    ``xp`` is the backend (the numpy or the torch module) of ``centres`` [A,F,2] [m], the obstacle
    centres; ``convert`` turns the linearisation's numpy arrays into that backend (torch: a tensor
    of the right dtype), so gradients flow from the centres into the rows. Returns (g_s [Q] [-],
    g_d [Q] [-], b [Q] [m]) for Q = ``used.size``; in the QP data g_s, g_d are the A entries of row
    ``layout.r_obs[j]`` at the columns of s_k, d_k and b its lower bound.
    """
    k = layout.slot_step[used]
    agents = lin.slot_agent[used]
    if xp is np:
        picked = centres[agents, k]
    else:
        picked = centres[xp.as_tensor(agents), xp.as_tensor(k)]
    return _halfplane_rows(xp, picked, convert(lin.slot_clearance[used]), convert(lin.p_ref[k]),
                           convert(lin.j_s[k]), convert(lin.j_d[k]), convert(lin.s_ref[k]), convert(lin.d_ref[k]),
                           convert(lin.slot_fixed_dir[used]),
                           lin.slot_fixed[used] if xp is np else xp.as_tensor(lin.slot_fixed[used]))


# ------------------------------------------------------------------- QP structure
class Layout:
    """Fixed QP structure for (F steps, dt [s], m slots per step): index maps, sparsity patterns, cost basis.

    Columns, n = 7F + F*m: ``z = [S, SPEED, ACCEL, JERK, D, LATERAL_RATE, LATERAL_ACCEL (F each,
    Block order), slacks (F*m)]``; ``ix[block]`` [F] and ``ix_sl`` [F*m] index them (``ix_s``, ``ix_d``
    for S and D). Rows, ``num_rows`` = 12F + 2F*m, in this order:

    * ``r_chain[(x, rate)]`` [F]: the chain equalities ``x_k - x_{k-1} - dt rate_k = 0`` (row 0 of
      each has ``= x_0``; ``equality`` [rows] marks them);
    * ``r_box[block]`` [F] for S, SPEED, ACCEL, JERK, D, then ``r_slack`` [F*m]: identity rows that
      carry the variables' bounds;
    * ``r_obs`` [F*m]: the clearance rows (slot j at step ``slot_step[j]``), entries g_s at s_k,
      g_d at d_k (data positions ``a_pos_gs``, ``a_pos_gd``) and 1 at sigma_j;
    * ``r_head_hi``, ``r_head_lo`` [F]: the heading rows ``d'_k - hi_k s'_k <= 0`` and
      ``d'_k - lo_k s'_k >= 0`` (their s' entries at ``a_pos_head_hi``, ``a_pos_head_lo``).

    A is stored in CSC order: ``a_rows``, ``a_cols`` [nnzA] and ``a_const`` (the numbers that do
    not depend on the problem; :func:`assemble` fills in the problem's). P is diagonal (every cost
    term is a square of one variable): ``P = diag(w @ p_basis + slack_quadratic * p_const)`` with
    ``p_basis`` [W, n] (2 on the squared blocks of each weight) and ``p_const`` [n] (1 on the slacks).
    """

    def __init__(self, f: int, dt: float, m: int):
        self.f, self.dt, self.m = f, float(dt), m
        fm = f * m
        self.n = len(Block) * f + fm
        self.ix = {b: int(b) * f + np.arange(f) for b in Block}
        self.ix_s, self.ix_d = self.ix[Block.S], self.ix[Block.D]
        self.ix_sl = len(Block) * f + np.arange(fm)
        # ---------------------------------------------------------------- P (diagonal)
        n = self.n
        self.p_rows = self.p_cols = np.arange(n)
        self.p_indptr = np.arange(n + 1)
        self.p_basis = np.zeros((len(CostWeight), n))
        for weight, block in _DIAGONAL_COST:
            self.p_basis[weight, self.ix[block]] += 2.0
        self.p_const = np.zeros(n)
        self.p_const[self.ix_sl] = 1.0  # times slack_quadratic
        # ---------------------------------------------------------------- A
        rows, cols, vals = [], [], []
        k = np.arange(f)
        self.r_chain = {}
        r0 = 0
        for x_block, v_block in _CHAINS:
            r = r0 + k
            self.r_chain[(x_block, v_block)] = r
            rows += [r, r[1:], r]
            cols += [self.ix[x_block], self.ix[x_block][:-1], self.ix[v_block]]
            vals += [np.ones(f), -np.ones(f - 1), -dt * np.ones(f)]
            r0 += f
        self.r_box = {}
        for block in _BOXED:
            r = r0 + k
            self.r_box[block] = r
            rows.append(r)
            cols.append(self.ix[block])
            vals.append(np.ones(f))
            r0 += f
        self.r_slack = r0 + np.arange(fm)
        rows.append(self.r_slack)
        cols.append(self.ix_sl)
        vals.append(np.ones(fm))
        r0 += fm
        self.r_obs = r0 + np.arange(fm)
        self.slot_step = np.repeat(k, m)  # [F*m] step of each slot
        rows += [self.r_obs, self.r_obs, self.r_obs]
        cols += [self.ix_s[self.slot_step], self.ix_d[self.slot_step], self.ix_sl]
        vals += [np.zeros(fm), np.zeros(fm), np.ones(fm)]  # g_s, g_d are filled per problem
        r0 += fm
        # heading rows: d'_k - hi_k s'_k <= 0 and d'_k - lo_k s'_k >= 0 (the band of _slope_band)
        self.r_head_hi = r0 + k
        self.r_head_lo = r0 + f + k
        rows += [self.r_head_hi, self.r_head_hi, self.r_head_lo, self.r_head_lo]
        cols += [self.ix[Block.LATERAL_RATE], self.ix[Block.SPEED], self.ix[Block.LATERAL_RATE], self.ix[Block.SPEED]]
        vals += [np.ones(f), np.zeros(f), np.ones(f), np.zeros(f)]  # the s' coefficients are filled per problem
        self.num_rows = r0 + 2 * f
        rows, cols, vals = (np.concatenate(x) for x in (rows, cols, vals))
        order = np.lexsort((rows, cols))  # CSC data order: by column, then row
        self.a_rows, self.a_cols, self.a_const = rows[order], cols[order], vals[order].astype(np.float64)
        self.a_indptr = np.concatenate([[0], np.cumsum(np.bincount(self.a_cols, minlength=n))])
        position = np.empty(order.size, dtype=np.int64)
        position[order] = np.arange(order.size)
        n_chain, n_box = len(_CHAINS) * (3 * f - 1), len(_BOXED) * f + fm  # entries before the clearance rows
        base = n_chain + n_box
        self.a_pos_gs = position[base:base + fm]  # [F*m] data index of each slot's g_s
        self.a_pos_gd = position[base + fm:base + 2 * fm]
        head = base + 3 * fm
        self.a_pos_head_hi = position[head + f:head + 2 * f]  # [F] data index of the s' coefficient of each row
        self.a_pos_head_lo = position[head + 3 * f:head + 4 * f]
        self.equality = np.zeros(self.num_rows, dtype=bool)
        self.equality[:len(_CHAINS) * f] = True

    def p_matrix(self, values: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((values, self.p_rows.copy(), self.p_indptr.copy()), shape=(self.n, self.n))

    def a_matrix(self, values: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((values, self.a_rows.copy(), self.a_indptr.copy()), shape=(self.num_rows, self.n))


@dataclass(frozen=True)
class Linearisation:
    """Per-problem quantities of the QP (numpy; :func:`linearise`): Frenet reference, current Frenet state, slots.

    Slot j (of F*m) belongs to step ``Layout.slot_step[j]``; unused slots have ``slot_agent = -1``.
    """

    s_ref: np.ndarray  # [F] [m] arc length of the reference
    d_ref: np.ndarray  # [F] [m] lateral offset of the reference
    initial: dict  # (block, rate block) chain -> x_0: current s [m], s' [m/s], s'' [m/s^2], d [m], d' [m/s]
    p_ref: np.ndarray  # [F,2] [m] Cartesian point of (s_ref, d_ref)
    j_s: np.ndarray  # [F,2] [-] dxy/ds at the reference (frenet_jacobian)
    j_d: np.ndarray  # [F,2] [-] dxy/dd at the reference (the unit normal)
    slot_agent: np.ndarray  # [F*m] obstacle index per slot, -1 when unused
    slot_weight: np.ndarray  # [F*m] obstacle weight (1 for unused slots)
    slot_clearance: np.ndarray  # [F*m] [m]
    slot_fixed: np.ndarray  # [F*m] bool: the separating direction is decided, not (p_ref - o)/|.|
    slot_fixed_dir: np.ndarray  # [F*m,2] that direction
    slope_lo: np.ndarray  # [F] lowest dd/ds of the plan at each step (-inf: no heading rows)
    slope_hi: np.ndarray  # [F] highest dd/ds (+inf: no heading rows)
    s_rest: float | None  # [m] where the reference comes to rest (None: it does not, or no hold)


def linearise(problem: RefineProblem, layout: Layout, config: RefineConfig,
              obstacles: np.ndarray | None = None) -> Linearisation:
    """The :class:`Linearisation` of ``problem`` on ``layout``; ``obstacles`` [A,F,2] [m] replace the problem's.

    The current Frenet state, the heading band, the rest point and the obstacle slots (which
    obstacle fills which slot, its clearance and separating direction; module doc,
    "Collision constraints").
    """
    frame, f, m = problem.frame, layout.f, layout.m
    centres = problem.obstacles if obstacles is None else obstacles
    cur = problem.current
    s_all, d_all = frenet_coordinates(problem)
    s0, d0, s_ref, d_ref = float(s_all[0]), float(d_all[0]), s_all[1:], d_all[1:]
    dtheta = float(wrap_angle(cur[PlanState.HEADING] - frame.heading_at(s0)))
    kappa0 = float(frame.curvature_at(s0))
    v0, a0 = float(cur[PlanState.SPEED]), float(cur[PlanState.ACCEL])
    scale = max(1.0 - kappa0 * d0, 0.1)
    initial = {(Block.S, Block.SPEED): s0, (Block.SPEED, Block.ACCEL): v0 * math.cos(dtheta) / scale,
               (Block.ACCEL, Block.JERK): a0 * math.cos(dtheta), (Block.D, Block.LATERAL_RATE): d0,
               (Block.LATERAL_RATE, Block.LATERAL_ACCEL): v0 * math.sin(dtheta)}
    p_ref, _ = frame.to_cartesian(s_ref, d_ref)
    j_s, j_d = frenet_jacobian(frame, s_ref, d_ref)
    slope_lo, slope_hi = _slope_band(problem, config, s_all, d_all)
    s_rest = rest_point(problem, s_all, config.rest_speed) if config.hold_reference_stop else None
    slot_agent = np.full(f * m, -1, dtype=np.int64)
    slot_weight = np.ones(f * m)
    slot_clearance = np.zeros(f * m)
    slot_fixed = np.zeros(f * m, dtype=bool)
    slot_fixed_dir = np.zeros((f * m, 2))
    if problem.num_obstacles and m:
        clearance_all = problem.obstacle_radii + config.ego_radius + config.safety_margin  # [A]
        dist_all = np.linalg.norm(p_ref[None] - centres, axis=-1)  # [A,F]
        # only obstacles that come within the activation distance can get a slot (a decided
        # direction needs the reference inside the clearance, which is closer still)
        relevant = np.flatnonzero(((dist_all - clearance_all[:, None]).min(axis=1) < config.activation_distance)
                                  & (problem.obstacle_weights > 0.0))
        clearance = clearance_all[relevant]
        dist = dist_all[relevant]
        clear = np.zeros(relevant.size, dtype=bool) if problem.obstacle_clear is None \
            or not config.cap_cleared_obstacles else problem.obstacle_clear[relevant]
        # [R,F] clearance per step: an obstacle the reference clears (exact check) is kept at the
        # reference's own distance where that is inside its circle, and never decided on
        step_clearance = np.where(clear[:, None], np.minimum(clearance[:, None], dist), clearance[:, None])
        decided = np.where(clear, 0.0, clearance)
        # steps where an agent closes in from behind get no row, and do not count as the reference entering it
        behind = followers(centres[relevant], clearance, p_ref, j_s, j_d, problem.dt) if config.ignore_followers \
            else np.zeros(dist.shape, dtype=bool)
        if np.any((dist < np.maximum(decided[:, None], _DEGENERATE_DISTANCE)) & ~behind):  # entered: decide
            sub = centres[relevant]
            fixed, fixed_dir = _decided_directions(sub, decided, p_ref, j_s, j_d, d_ref, problem.left,
                                                   problem.right, ignore=behind)
            along = np.where(fixed, np.einsum("afk,afk->af", fixed_dir, p_ref[None] - sub), dist)
        else:
            fixed, fixed_dir = np.zeros(dist.shape, dtype=bool), np.zeros(dist.shape + (2,))
            along = dist
        gap = along - step_clearance  # how far the reference keeps (> 0) or violates (< 0) the half-plane
        eligible = (gap < config.activation_distance) & ~behind
        gap = np.where(eligible, gap, np.inf)
        order = np.argsort(gap, axis=0, kind="stable")[:m]  # [min(m, R), F] the m most violated
        steps = np.arange(f)
        # within a step, fill the slots in obstacle order: similar problems then keep each
        # obstacle in the same row, and the warm-started duals stay meaningful
        key = np.where(np.isfinite(gap[order, steps]), order, gap.shape[0] + order)
        order = np.take_along_axis(order, np.argsort(key, axis=0, kind="stable"), axis=0)
        for j in range(order.shape[0]):
            rows = order[j]
            ok = np.isfinite(gap[rows, steps])
            slots = steps[ok] * m + j
            chosen = rows[ok]
            slot_agent[slots] = relevant[chosen]
            slot_weight[slots] = problem.obstacle_weights[relevant[chosen]]
            slot_clearance[slots] = step_clearance[chosen, steps[ok]]
            slot_fixed[slots] = fixed[chosen, steps[ok]]
            slot_fixed_dir[slots] = fixed_dir[chosen, steps[ok]]
    return Linearisation(s_ref=s_ref, d_ref=d_ref, initial=initial, p_ref=p_ref, j_s=j_s, j_d=j_d,
                          slot_agent=slot_agent, slot_weight=slot_weight, slot_clearance=slot_clearance,
                          slot_fixed=slot_fixed, slot_fixed_dir=slot_fixed_dir, slope_lo=slope_lo,
                          slope_hi=slope_hi, s_rest=s_rest)


_MAX_SLOPE = 2.0  # [-] |dd/ds| of the reference direction is clipped to this (63 deg off the frame)
_MIN_STEP = 0.02  # [m] a reference step shorter than this gives its direction by its heading column


def _slope_band(problem: RefineProblem, config: RefineConfig, s_all: np.ndarray,
                d_all: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[F] lowest and highest slope dd/ds of the plan per step (the heading rows' band).

    The band spans the ego's current direction rho_0 and the reference's rho_k, widened by
    beta_k on both sides: ``min(rho_k, rho_0) - beta_k <= dd/ds <= max(rho_k, rho_0) + beta_k``.
    beta_k = tan(min(max_heading_deviation, max_curvature * distance the reference has driven
    by step k)): a plan cannot turn away from its reference's heading faster than a car can steer,
    so at a crawl it keeps the reference's (or its current) direction and may not swerve. The band
    always holds rho_0 (going on in the current direction), so the rows never make the QP
    infeasible. A slope is (1 - kappa d) tan(heading relative to the frame); the reference's at
    step k is its chord (d_k - d_{k-1}) / (s_k - s_{k-1}) (row 0 the current point), or its
    heading column where it barely moves (a stop, standstill).
    """
    f = problem.num_steps
    if config.max_heading_deviation is None:
        return np.full(f, -np.inf), np.full(f, np.inf)
    s_ref, d_ref = s_all[1:], d_all[1:]
    ds, dd = np.diff(s_all), np.diff(d_all)
    frame = problem.frame

    def by_heading(heading, s, d):
        rel = wrap_angle(heading - frame.heading_at(s))
        return np.maximum(1.0 - frame.curvature_at(s) * d, 0.1) * np.tan(np.clip(rel, -1.4, 1.4))

    rho = np.where(ds > _MIN_STEP, dd / np.where(ds > _MIN_STEP, ds, 1.0),
                   by_heading(problem.reference.states[:, PlanState.HEADING], s_ref, d_ref))
    rho = np.clip(rho, -_MAX_SLOPE, _MAX_SLOPE)
    rho0 = float(np.clip(by_heading(problem.current[PlanState.HEADING], s_all[0], d_all[0]), -_MAX_SLOPE, _MAX_SLOPE))
    driven = np.maximum(s_ref - s_all[0], 0.0)
    beta = np.tan(np.minimum(config.max_heading_deviation, config.max_curvature * driven))
    return np.minimum(rho, rho0) - beta, np.maximum(rho, rho0) + beta


def rest_point(problem: RefineProblem, s_all: np.ndarray, rest_speed: float) -> float | None:
    """Arc length [m] where the reference comes to rest, or None.

    At rest: its last step moves slower than ``rest_speed`` [m/s] along the frame (``s_all`` [F+1]
    from :func:`frenet_coordinates`, row 0 the current point) and its speed column agrees. The
    refiners bound s by it when their config's ``hold_reference_stop`` is set (:func:`stop_bound`).
    """
    if problem.num_steps < 1:
        return None
    last_rate = abs(float(s_all[-1] - s_all[-2])) / problem.dt
    if last_rate >= rest_speed or problem.reference.states[-1, PlanState.SPEED] >= rest_speed:
        return None
    return float(np.max(s_all[1:]))


def stop_bound(problem: RefineProblem, s_rest: float | None) -> float | None:
    """The upper bound [m] of s: the nearer of the stop line ``problem.stop_s`` and the rest point, or None."""
    stops = [x for x in (problem.stop_s, s_rest) if x is not None]
    return min(stops) if stops else None


def followers(centres: np.ndarray, clearance: np.ndarray, p_ref: np.ndarray, j_s: np.ndarray, j_d: np.ndarray,
              dt: float, *, min_speed: float = 0.5, max_angle: float = math.pi / 4,
              min_behind: float = 1.0) -> np.ndarray:
    """[A,F] bool: obstacle a at step k closes in on the reference from behind, as a follower.

    That is: its centre is behind the reference point along the path (``(o - p_ref).t < -min_behind``;
    an agent alongside is not a follower),
    laterally within its clearance of it, and it moves along the path (speed >= ``min_speed``,
    direction within ``max_angle`` of the path tangent). Keeping the distance is then the
    follower's duty (nuPlan counts such a rear-end collision as not the ego's fault, and so does
    the scoring); a half-plane from it would only push the plan forward, faster than its
    reference and through a stop it made. Crossing and oncoming agents are never followers. A
    follower that drives into or past the reference point (a constant-velocity prediction does)
    stays one until it is a clearance ahead of it.
    """
    f = centres.shape[1]
    if centres.shape[0] == 0 or f < 2:
        return np.zeros(centres.shape[:2], dtype=bool)
    tangent = j_s / np.maximum(np.linalg.norm(j_s, axis=-1, keepdims=True), 1e-12)
    rel = centres - p_ref[None]
    along = np.einsum("afk,fk->af", rel, tangent)
    lateral = np.einsum("afk,fk->af", rel, j_d)
    vel = np.gradient(centres, dt, axis=1)  # [A,F,2]
    speed = np.linalg.norm(vel, axis=-1)
    forward = np.einsum("afk,fk->af", vel, tangent)
    closing = (along < -min_behind) & (np.abs(lateral) < clearance[:, None]) & (speed >= min_speed) \
        & (forward >= math.cos(max_angle) * speed)
    # one that drives into (or past) the ego stays a follower until it is clearly ahead of it
    out = closing.copy()
    for k in range(1, f):
        out[:, k] |= out[:, k - 1] & (along[:, k] <= clearance) & (forward[:, k] > 0.0)
    return out


def _decided_directions(centres: np.ndarray, clearance: np.ndarray, p_ref: np.ndarray, j_s: np.ndarray,
                        j_d: np.ndarray, d_ref: np.ndarray, left: np.ndarray, right: np.ndarray,
                        ignore: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Separating directions decided per obstacle where the reference itself runs into it.

    Per step, the natural direction points from the obstacle centre to the reference point. When
    the reference enters an obstacle's clearance, that direction swings from "behind" to "ahead"
    as the reference passes, and, when it passes close to the centre, consecutive half-planes can
    only be met by jumping over the obstacle between two samples. So an obstacle whose clearance
    the reference enters (first at step k0) gets one decision:

    * side-step, when the corridor leaves room on the side away from the obstacle for the missing
      clearance (r - |lateral offset| at the closest approach): while the reference overlaps the
      obstacle along the path (|along| < r) the direction is the path normal pointing away from
      the obstacle's side; elsewhere it stays natural;
    * otherwise yield (stay behind, direction -tangent) when the obstacle was ahead of the
      reference at k0, or pass (stay ahead, +tangent) when it was behind, for every step from k0
      on while the obstacle is laterally within r of the reference point and still on that side
      of the reference's entry point (ahead of it for a yield, behind it for a pass), and "keep to
      my side" (the normal away from it) once it is laterally clear or has gone by to the other
      side (an oncoming agent that drove past).

    Reference points that coincide with an obstacle centre (< 1 mm) take -tangent. Steps in
    ``ignore`` [A,F] (an agent closing in from behind, see :func:`followers`) never count as inside.
    Returns (fixed [A,F] bool, fixed_dir [A,F,2]).
    """
    tangent = j_s / np.maximum(np.linalg.norm(j_s, axis=-1, keepdims=True), 1e-12)  # [F,2]
    normal = j_d  # unit normal of the frame (left)
    rel = centres - p_ref[None]  # [A,F,2] reference -> obstacle
    along = np.einsum("afk,fk->af", rel, tangent)
    lateral = np.einsum("afk,fk->af", rel, normal)
    dist = np.hypot(rel[..., 0], rel[..., 1])
    r = clearance[:, None]
    inside = dist < r
    if ignore is not None:
        inside &= ~ignore
    f = inside.shape[1]
    steps = np.arange(f)
    entered = inside.any(axis=1)
    k0 = np.where(entered, np.argmax(inside, axis=1), f)  # [A] first step inside, f if never
    after = steps[None, :] >= k0[:, None]
    # closest approach and the room on the side away from the obstacle there
    kc = np.argmin(np.where(inside, dist, np.inf), axis=1)  # [A]
    lat_c = np.take_along_axis(lateral, kc[:, None], axis=1)[:, 0]
    obstacle_left = lat_c >= 0.0
    room = np.where(obstacle_left, d_ref[kc] + right[kc], left[kc] - d_ref[kc])
    side_step = entered & (room >= clearance - np.abs(lat_c))
    away = np.where(obstacle_left, -1.0, 1.0)[:, None, None] * normal[None]  # [A,F,2]
    overlap = np.abs(along) < r
    # yield / pass
    ahead_at_entry = np.take_along_axis(along, np.minimum(k0, f - 1)[:, None], axis=1)[:, 0] >= 0.0
    sign = np.where(ahead_at_entry, -1.0, 1.0)[:, None, None]
    # yield / pass hold while the obstacle is on the side of the reference's entry point it was on
    # at entry (ahead of it for a yield, behind it for a pass): one that has gone by to the other
    # side (an oncoming agent passing alongside, an overtaking one) cannot be stayed behind /
    # ahead of, and a half-plane that tries would push the plan backwards or forwards without bound
    k_entry = np.minimum(k0, f - 1)
    from_entry = np.einsum("afk,ak->af", centres - p_ref[k_entry][:, None], tangent[k_entry])
    on_side = np.where(ahead_at_entry[:, None], from_entry >= 0.0, from_entry <= 0.0)
    blocking = (np.abs(lateral) < r) & on_side
    keep_side = -np.where(lateral >= 0.0, 1.0, -1.0)[..., None] * normal[None]
    yield_dir = np.where(blocking[..., None], sign * tangent[None], keep_side)
    side = side_step[:, None]
    fixed = np.where(side, after & overlap, after)
    fixed_dir = np.where(side[..., None], away, yield_dir)
    degenerate = (dist < _DEGENERATE_DISTANCE) & ~fixed
    fixed_dir = np.where(degenerate[..., None], -tangent[None], fixed_dir)
    return fixed | degenerate, fixed_dir


def q_basis(lin: Linearisation, layout: Layout) -> np.ndarray:
    """[W, n] linear cost per unit weight: q = weights @ q_basis."""
    q = np.zeros((len(CostWeight), layout.n))
    q[CostWeight.TRACK_S, layout.ix_s] = -2.0 * lin.s_ref
    q[CostWeight.TRACK_D, layout.ix_d] = -2.0 * lin.d_ref
    q[CostWeight.SLACK, layout.ix_sl] = lin.slot_weight
    return q


def bounds(problem: RefineProblem, lin: Linearisation, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """(l, u) [rows] without the clearance rows' lower bounds (those are set by the half-planes)."""
    l = np.full(layout.num_rows, -np.inf)
    u = np.full(layout.num_rows, np.inf)
    for chain, rows in layout.r_chain.items():
        l[rows] = u[rows] = 0.0
        l[rows[0]] = u[rows[0]] = lin.initial[chain]
    box = layout.r_box
    stop = stop_bound(problem, lin.s_rest)
    if stop is not None:
        u[box[Block.S]] = stop
    finite = np.isfinite(lin.slope_hi)
    u[layout.r_head_hi[finite]] = 0.0
    l[layout.r_head_lo[finite]] = 0.0
    speed_max, accel_lo, accel_hi = reachable_bounds(problem, lin, layout)
    l[box[Block.SPEED]], u[box[Block.SPEED]] = 0.0, speed_max
    l[box[Block.ACCEL]], u[box[Block.ACCEL]] = accel_lo, accel_hi
    l[box[Block.JERK]], u[box[Block.JERK]] = -problem.jerk_max, problem.jerk_max
    left, right = reachable_corridor(problem, lin, layout)
    l[box[Block.D]], u[box[Block.D]] = -right, left
    l[layout.r_slack] = 0.0
    return l, u


def reachable_corridor(problem: RefineProblem, lin: Linearisation, layout: Layout):
    """Corridor half-widths [F] (left, right), relaxed where the current state is outside the corridor.

    With the heading rows the plan cannot jump sideways: from an offset d0 beyond a bound it
    returns at most at the heading band's rate, ``slope_lo_k s'_k`` / ``slope_hi_k s'_k``, taken at
    the reference's path rate s'_k; the bound follows that fastest return, so a current state
    outside the corridor does not make the QP infeasible (as ``reachable_bounds`` for speed and
    accel; a QP slower than its reference may still find it so and fall back).
    """
    left, right = problem.left, problem.right
    if not np.all(np.isfinite(lin.slope_hi)):
        return left, right
    d0 = lin.initial[(Block.D, Block.LATERAL_RATE)]
    s0 = lin.initial[(Block.S, Block.SPEED)]
    rate = np.maximum(np.diff(lin.s_ref, prepend=s0), 0.0)  # [m] of path per step
    down = np.cumsum(-lin.slope_lo * rate)  # the largest decrease of d by step k (slope_lo < 0 < slope_hi)
    up = np.cumsum(lin.slope_hi * rate)
    return np.maximum(left, d0 - down + 1e-9), np.maximum(right, -(d0 + up) + 1e-9)


def reachable_bounds(problem: RefineProblem, lin: Linearisation, layout: Layout):
    """Speed and acceleration bounds [F], relaxed where the current state already violates them.

    An ego above the speed limit (or outside the acceleration bounds) cannot satisfy them at the
    first step; the bounds then follow the jerk-limited profile that returns to them fastest
    (braking at accel_min reached at jerk_max), so the QP stays feasible and the plan comes back
    within the limits as quickly as the bounds allow.
    """
    f, dt = layout.f, layout.dt
    v = lin.initial[(Block.SPEED, Block.ACCEL)]
    a = lin.initial[(Block.ACCEL, Block.JERK)]
    step = problem.jerk_max * dt * np.arange(1, f + 1)
    accel_hi = np.maximum(problem.accel_max, a - step)
    accel_lo = np.minimum(problem.accel_min, a + step)
    speed_max = np.full(f, problem.speed_limit)
    if v > problem.speed_limit:
        brake = np.maximum(problem.accel_min, a - step)  # the lowest reachable accelerations
        profile = v + dt * np.cumsum(brake)
        speed_max = np.maximum(speed_max, profile + 1e-9)
    return speed_max, accel_lo, accel_hi


def reference_primal(lin: Linearisation, layout: Layout) -> np.ndarray:
    """z of the reference itself (rates by the same backward differences), slacks 0: a warm start."""
    z = np.zeros(layout.n)
    z[layout.ix_s], z[layout.ix_d] = lin.s_ref, lin.d_ref
    for (x_block, v_block), x0 in lin.initial.items():
        x = z[layout.ix[x_block]]
        z[layout.ix[v_block]] = np.diff(x, prepend=x0) / layout.dt
    return z


@dataclass(frozen=True)
class QPData:
    """Numerical QP data ``min 0.5 z'Pz + q'z  s.t.  l <= Az <= u`` on a layout's fixed patterns.

    Units follow the rows and columns (:class:`Layout`, :class:`Block`); infinite bounds mean "no
    bound" (unused slots, no stop, no heading band). :meth:`p_matrix` / :meth:`a_matrix` give P
    (upper triangle) and A as scipy CSC matrices.
    """

    layout: Layout
    lin: Linearisation
    p_values: np.ndarray  # [nnzP] upper triangle, CSC order (P is diagonal: nnzP = n)
    q: np.ndarray  # [n]
    a_values: np.ndarray  # [nnzA] CSC order (Layout.a_rows, Layout.a_cols)
    l: np.ndarray  # [rows]
    u: np.ndarray  # [rows]
    q_basis: np.ndarray  # [W, n] q = weights @ q_basis

    def p_matrix(self) -> sp.csc_matrix:
        return self.layout.p_matrix(self.p_values)

    def a_matrix(self) -> sp.csc_matrix:
        return self.layout.a_matrix(self.a_values)


def assemble(problem: RefineProblem, layout: Layout, config: RefineConfig,
             weights: np.ndarray | None = None, obstacles: np.ndarray | None = None) -> QPData:
    """The statement: the QP data of ``problem`` (validated) on ``layout`` (see the module doc).

    ``weights`` [W] (:class:`CostWeight` order) and ``obstacles`` [A,F,2] [m] override the config's
    weights / the problem's centres (the differentiable layer passes its inputs).
    """
    w = config.weight_vector() if weights is None else np.asarray(weights, np.float64)
    centres_all = problem.obstacles if obstacles is None else np.asarray(obstacles, np.float64)
    lin = linearise(problem, layout, config, centres_all)
    qb = q_basis(lin, layout)
    p_values = w @ layout.p_basis + config.slack_quadratic * layout.p_const
    q = w @ qb
    l, u = bounds(problem, lin, layout)
    a_values = layout.a_const.copy()
    used = np.flatnonzero(lin.slot_agent >= 0)
    if used.size:
        g_s, g_d, b = slot_rows(np, lin, layout, centres_all, used)
        a_values[layout.a_pos_gs[used]] = g_s
        a_values[layout.a_pos_gd[used]] = g_d
        l[layout.r_obs[used]] = b
    a_values[layout.a_pos_head_hi] = -np.where(np.isfinite(lin.slope_hi), lin.slope_hi, 0.0)
    a_values[layout.a_pos_head_lo] = -np.where(np.isfinite(lin.slope_lo), lin.slope_lo, 0.0)
    return QPData(layout=layout, lin=lin, p_values=p_values, q=q, a_values=a_values, l=l, u=u, q_basis=qb)


# ------------------------------------------------------------------ solutions
@dataclass(frozen=True)
class QPSolution:
    """A solve of the statement in Frenet coordinates (each QP solver's ``solve``); arrays are [F] unless noted.

    Fields:
        s, d                 arc length and lateral offset [m] (the reference's when the solve failed)
        speed, accel, jerk   path rate s' [m/s], s'' [m/s^2], s''' [m/s^3] (NaN when the solve failed)
        slack                [F*m] clearance slacks [m] (> 0: that clearance could not be kept)
        z, y                 primal [n] and dual [rows] solution (finite only when ``ok``); y_i > 0: row i
                             at its upper bound, y_i < 0: at its lower bound (OSQP's sign convention)
        info                 SolverInfo
    """

    s: np.ndarray
    d: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    jerk: np.ndarray
    slack: np.ndarray
    z: np.ndarray
    y: np.ndarray
    info: SolverInfo

    @property
    def ok(self) -> bool:
        return self.info.fallback_reason is None

def solution(data: QPData, z: np.ndarray, y: np.ndarray, info: SolverInfo) -> QPSolution:
    """The :class:`QPSolution` of a solve of ``data``: the blocks of z, or the reference when ``info`` falls back."""
    ix = data.layout.ix
    if info.fallback_reason is None:
        return QPSolution(s=z[ix[Block.S]], d=z[ix[Block.D]], speed=z[ix[Block.SPEED]], accel=z[ix[Block.ACCEL]],
                          jerk=z[ix[Block.JERK]], slack=z[data.layout.ix_sl], z=z, y=y, info=info)
    nan = np.full(data.layout.f, np.nan)
    return QPSolution(s=data.lin.s_ref.copy(), d=data.lin.d_ref.copy(), speed=nan, accel=nan, jerk=nan,
                      slack=np.zeros(data.layout.ix_sl.size), z=z, y=y, info=info)


def refined_trajectory(problem: RefineProblem, sol: QPSolution, where: str) -> tuple[Trajectory, SolverInfo]:
    """The trajectory [F,6] of a solution (validated; ``where`` names it in errors), or the reference on failure."""
    if not sol.ok:
        return problem.reference, sol.info
    traj = frenet_to_trajectory(problem.frame, sol.s, sol.d, problem.current, problem.dt, problem.reference.t0)
    try:
        traj.validate(where)
    except ShapeError as exc:
        return problem.reference, with_reason(sol.info, f"refined trajectory invalid: {exc}")
    return traj, sol.info


def with_reason(info: SolverInfo, reason: str) -> SolverInfo:
    """``info`` marked as not converged, with ``fallback_reason`` = ``reason``."""
    return SolverInfo(solver=info.solver, status=info.status, converged=False, iterations=info.iterations,
                      residual=info.residual, solve_time=info.solve_time, fallback_reason=reason)
