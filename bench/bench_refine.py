"""Refinement solvers and the differentiable layer, side by side, on perturbed intersection problems.

    python bench/bench_refine.py [--calls 200] [--seed 0] [--slow-calls 30] [--threads 1]

One synthetic left turn through an intersection (UTM-sized coordinates, F = 25 steps of 0.2 s):
the reference is a smooth candidate with a lateral wiggle, the others are 6 agents with 2
predicted modes each (an oncoming car, a crossing car, a pedestrian and far traffic), turned into
weighted circles with ``obstacles_from_prediction``. Every call gets a perturbed copy (prediction
noise 0.2 m, reference noise 5 cm, speed noise 0.2 m/s). Printed per method: median and p95 wall
time of the whole call (assembly, solve, conversion back to a trajectory), solver iterations and
the fallback count; for the differentiable layer also the gradient error against central finite
differences, next to the alternatives (OSQP's adjoint derivatives, cvxpylayers when installed,
finite differences themselves). Figures are printed, never asserted. Data: simulated.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np
import torch

from coplan.cli import add_threads_option, set_threads
from coplan.errors import SolverError
from coplan.geometry import FrenetFrame
from coplan.types import PlanState, Trajectory
import planners.differentiable as diff_mod
from planners.differentiable import build_cvxpylayer, refine_differentiable
from planners.refine.casadi import CasadiQPRefiner, NLPRefiner
from planners.refine.cvxpy import refine_cvxpy
from planners.refine.osqp import QPRefiner
from planners.refine.problem import CostWeight, RefineConfig, RefineProblem, obstacles_from_prediction

F, DT = 25, 0.2
UTM = np.array([426310.0, 4736250.0])


# --------------------------------------------------------------------- scenario
def left_turn_route() -> FrenetFrame:
    """Approach 40 m, a 20 m radius left turn, exit 60 m (metres around a UTM origin)."""
    approach = np.stack([np.linspace(-40.0, 0.0, 21), np.zeros(21)], axis=-1)
    phi = np.linspace(0.0, np.pi / 2, 16)[1:]
    arc = np.stack([20.0 * np.sin(phi), 20.0 * (1.0 - np.cos(phi))], axis=-1)
    exit_ = np.stack([np.full(20, 20.0), 20.0 + np.linspace(3.0, 60.0, 20)], axis=-1)
    return FrenetFrame(np.vstack([approach, arc, exit_]) + UTM)


def base_problem(frame: FrenetFrame) -> tuple[RefineProblem, np.ndarray, np.ndarray, np.ndarray]:
    t = DT * np.arange(0, F + 1)
    s = 25.0 + 8.0 * t - 0.15 * t ** 2
    d = 0.3 * np.sin(1.1 * t)
    xy, heading = frame.to_cartesian(s, d)
    states = np.zeros((F + 1, len(PlanState)))
    states[:, :2] = xy
    states[:, PlanState.HEADING] = heading
    states[:, PlanState.SPEED] = 8.0 - 0.3 * t
    states[:, PlanState.ACCEL] = -0.3
    tt = t[1:]
    # others, [A,K,F,2]: oncoming car in the opposite lane, a car crossing after the turn,
    # a pedestrian on the exit crosswalk, and three far vehicles
    pred = np.zeros((6, 2, F, 2))
    onc_s = 60.0 - 7.0 * tt
    pred[0, 0] = frame.to_cartesian(onc_s, np.full(F, 3.6))[0] - UTM
    pred[0, 1] = frame.to_cartesian(onc_s + 0.5 * tt ** 2, np.full(F, 3.2))[0] - UTM
    pred[1, 0] = np.stack([30.0 - 6.0 * tt, np.full(F, 40.0)], axis=-1)
    pred[1, 1] = np.stack([30.0 - 3.0 * tt, np.full(F, 40.0)], axis=-1)
    pred[2, 0] = np.stack([14.0 + 1.4 * tt, np.full(F, 33.0)], axis=-1)
    pred[2, 1] = np.stack([14.0 + 0.2 * tt, np.full(F, 33.0)], axis=-1)
    for i, (x0, y0) in enumerate([(-80.0, -30.0), (90.0, 10.0), (-60.0, 70.0)]):
        pred[3 + i, :, :, 0] = x0 + 5.0 * tt
        pred[3 + i, :, :, 1] = y0
    pred += UTM
    prob = np.array([[0.7, 0.3], [0.6, 0.4], [0.8, 0.2], [0.9, 0.1], [0.9, 0.1], [0.9, 0.1]])
    sizes = np.array([[4.6, 1.9, 1.5]] * 2 + [[0.6, 0.6, 1.7]] + [[4.6, 1.9, 1.5]] * 3)
    centres, radii, weights = obstacles_from_prediction(pred, prob, sizes, top_k=2, min_probability=0.05)
    problem = RefineProblem.create(Trajectory(states[1:], DT), states[0], frame=frame, left=1.6, right=1.6,
                                   obstacles=centres, obstacle_radii=radii, obstacle_weights=weights,
                                   speed_limit=13.9, accel_min=-5.0, accel_max=2.5, jerk_max=6.0)
    return problem, pred, prob, sizes


def perturbed(problem: RefineProblem, rng: np.random.Generator) -> RefineProblem:
    states = problem.reference.states.copy()
    states[:, :2] += rng.normal(0.0, 0.05, (F, 2))
    current = problem.current.copy()
    current[PlanState.SPEED] += rng.normal(0.0, 0.2)
    return dataclasses.replace(problem, reference=Trajectory(states, DT), current=current,
                               obstacles=problem.obstacles + rng.normal(0.0, 0.2, problem.obstacles.shape))


# ------------------------------------------------------------------- helpers
def timed(fn, problems):
    """Wall and CPU (process) time of fn(p) for each p; CPU time is immune to other processes' load."""
    times, cpu, iters, fails = [], [], [], 0
    for p in problems:
        c0, t0 = time.process_time(), time.perf_counter()
        _, info = fn(p)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        iters.append(info.iterations)
        fails += info.fallback_reason is not None
    return Timing(np.asarray(times), np.asarray(cpu)), np.asarray(iters), fails


@dataclasses.dataclass
class Timing:
    wall: np.ndarray  # [s]
    cpu: np.ndarray  # [s]


def row(name, times, iters=None, fails=None, note=""):
    if isinstance(times, Timing):
        ms, cpu = 1e3 * times.wall, f"{1e3 * np.median(times.cpu):9.3f}"
    else:
        ms, cpu = 1e3 * np.asarray(times), f"{'':9s}"
    it = "" if iters is None or len(iters) == 0 else f"{int(np.median(iters)):>6d}"
    fb = "" if fails is None else f"{fails:>4d}"
    print(f"  {name:<44s} {np.median(ms):9.3f} {np.percentile(ms, 95):9.3f} {cpu} {it:>6s} {fb:>5s}  {note}")


def osqp_adjoint_backward(refiner: QPRefiner):
    """A drop-in for the KKT backward that asks OSQP's adjoint derivatives (the last solve of the workspace)."""
    def backward(data, z, y, grad_z):
        solver = next(iter(refiner._workspaces.values())).solver
        solver.adjoint_derivative_compute(dx=grad_z)
        d_p, d_a = solver.adjoint_derivative_get_mat(as_dense=True)
        d_q, d_l, d_u = solver.adjoint_derivative_get_vec()
        layout = data.layout
        grad_p = np.asarray(d_p)[layout.p_rows, layout.p_cols]
        grad_a = np.asarray(d_a)[layout.a_rows, layout.a_cols]
        return grad_p, np.asarray(d_q), grad_a, np.asarray(d_l), np.asarray(d_u)
    return backward


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=200, help="perturbed problems per QP method")
    parser.add_argument("--slow-calls", type=int, default=30, help="problems for cvxpy / CasADi / the layer")
    parser.add_argument("--seed", type=int, default=0)
    add_threads_option(parser)
    args = parser.parse_args()
    threads = set_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    frame = left_turn_route()
    base, _, _, _ = base_problem(frame)
    problems = [perturbed(base, rng) for _ in range(args.calls)]
    slow = problems[:args.slow_calls]
    load = os.getloadavg()
    print(f"bench_refine: F={F}, dt={DT}, {base.num_obstacles} obstacle circles, {args.calls} perturbed problems "
          f"({args.slow_calls} for the slow methods); {os.cpu_count()} CPUs, load average {load[0]:.2f}")
    print(f"  torch {torch.__version__}, {threads}")
    print("  wall-clock p50/p95 over the calls; cpu p50 = process CPU time (not inflated by other processes)")
    print(f"  {'method':<44s} {'p50 [ms]':>9s} {'p95 [ms]':>9s} {'cpu p50':>9s} {'iters':>6s} {'fails':>5s}")

    # ---------------------------------------------------------------- QP
    config = RefineConfig()
    cold = QPRefiner(dataclasses.replace(config, warm_start=False))
    cold.refine(problems[0])  # set-up (structure, factorisation) is not part of a solve
    t, it, fb = timed(cold.refine, problems)
    row("osqp direct, cold (refine: assemble+solve+out)", t, it, fb)
    warm = QPRefiner(config)
    warm.refine(problems[0])
    t, it, fb = timed(warm.refine, problems)
    row("osqp direct, warm (refine: assemble+solve+out)", t, it, fb)
    solve_only = []
    for p in problems:
        solve_only.append(warm.refine(p)[1].solve_time)
    row("osqp direct, warm (update+solve only)", solve_only, note="SolverInfo.solve_time")
    # the candidate lattice is built in the route frame, so plan() can hand over (s, d) and skip the projection
    with_sd = []
    for p in problems:
        s_all, d_all = p.frame.project(np.vstack([p.current[None, :2], p.reference.xy]))
        with_sd.append(dataclasses.replace(p, frenet=np.stack([s_all, d_all], axis=-1)))
    t, it, fb = timed(warm.refine, with_sd)
    row("osqp direct, warm, Frenet (s, d) given", t, it, fb, note="RefineProblem.frenet set by the caller")
    # consecutive planning cycles change little: a random walk of 2 cm / 0.02 m/s per call
    drift, p = [], base
    for _ in range(args.calls):
        p = dataclasses.replace(p, reference=Trajectory(p.reference.states + np.pad(rng.normal(0.0, 0.02, (F, 2)),
                                                                                    ((0, 0), (0, 4))), DT),
                                obstacles=p.obstacles + rng.normal(0.0, 0.02, p.obstacles.shape))
        drift.append(p)
    t, it, fb = timed(warm.refine, drift)
    row("osqp direct, warm, drifting sequence", t, it, fb, note="random walk 2 cm per call")
    t, it, fb = timed(cold.refine, drift)
    row("osqp direct, cold, drifting sequence", t, it, fb)
    t_setup = []
    for p in problems[:20]:
        t0 = time.perf_counter()
        QPRefiner(config).refine(p)
        t_setup.append(time.perf_counter() - t0)
    row("osqp direct, new refiner each call (setup)", t_setup)

    import cvxpy as cp
    for solver, kwargs in ((cp.OSQP, dict(eps_abs=1e-4, eps_rel=1e-4)), (cp.CLARABEL, {})):
        t, it, fb = timed(lambda p: refine_cvxpy(p, config, solver=solver, **kwargs), slow)
        row(f"cvxpy + {solver} (build+canonicalise+solve)", t, it, fb)

    # ------------------------------------------------------------- CasADi
    qpsol = CasadiQPRefiner(config)
    qpsol.refine(problems[0])  # the conic's set-up and first (allocating) solve
    t, it, fb = timed(qpsol.refine, slow)
    row("casadi qpsol (HiGHS) of the same QP", t, it, fb, note="the statement through another solver")
    nlp = NLPRefiner()
    t0 = time.perf_counter()
    nlp.refine(problems[0])
    build = time.perf_counter() - t0
    t, it, fb = timed(nlp.refine, slow)
    row("casadi ipopt bicycle NLP (expand=True)", t, it, fb, note=f"built once in {build * 1e3:.0f} ms")

    # -------------------------------------------------- differentiable layer
    diff_cfg = RefineConfig()  # polished (exact active set) solutions; the backward needs no tighter eps
    layer_refiner = QPRefiner(diff_cfg)
    w0 = torch.tensor(diff_cfg.weight_vector(), dtype=torch.float64)
    rng_c = np.random.default_rng(1)
    c = torch.tensor(rng_c.normal(size=(F, 2)))

    def fwd_bwd(p, backward=None):
        w = w0.clone().requires_grad_(True)
        o = torch.tensor(p.obstacles, requires_grad=True)
        out, info = refine_differentiable(w, o, p, diff_cfg, refiner=layer_refiner, return_info=True)
        loss = ((out - torch.as_tensor(p.reference.xy)) * c).sum()
        g_w, g_o = torch.autograd.grad(loss, (w, o))
        return (g_w, g_o), info

    fwd_bwd(problems[0])
    t, it, fb = timed(fwd_bwd, slow)
    row("differentiable QP, forward+backward (KKT)", t, it, fb, note="grads w.r.t. weights [8] and circles [M,F,2]")
    t_fwd = []
    for p in slow:
        t0 = time.perf_counter()
        with torch.no_grad():
            refine_differentiable(w0, torch.tensor(p.obstacles), p, diff_cfg, refiner=layer_refiner)
        t_fwd.append(time.perf_counter() - t0)
    row("differentiable QP, forward only", t_fwd)

    # gradient accuracy and the alternatives, on one problem
    p = problems[0]
    w = w0.clone().requires_grad_(True)
    o = torch.tensor(p.obstacles, requires_grad=True)

    def loss_of(w_, o_):
        out = refine_differentiable(w_, o_, p, diff_cfg, refiner=layer_refiner)
        return ((out - torch.as_tensor(p.reference.xy)) * c).sum()

    g_w, g_o = torch.autograd.grad(loss_of(w, o), (w, o))
    t0 = time.perf_counter()
    with torch.no_grad():
        fd_w = torch.zeros_like(w0)
        for i in range(len(CostWeight)):
            h = 1e-3 * float(w0[i])  # UTM-sized xy: float64 rounding (~1e-9 m) swamps smaller steps
            e = torch.zeros_like(w0)
            e[i] = h
            fd_w[i] = (loss_of(w0 + e, o) - loss_of(w0 - e, o)) / (2 * h)
        fd_o = torch.zeros_like(o)
        for idx in zip(*np.nonzero(g_o.abs().numpy() > 0)):  # entries with no influence have exact zeros
            e = torch.zeros_like(o)
            e[idx] = 1e-3  # [m]
            fd_o[idx] = (loss_of(w0, o + e) - loss_of(w0, o - e)) / 2e-3
    t_fd = time.perf_counter() - t0
    n_fd = 2 * (len(CostWeight) + int((g_o.abs() > 0).sum()))
    rel = lambda a, b: float((a - b).norm() / max(float(b.norm()), 1e-300))  # noqa: E731
    print("\n  gradient check on one problem (loss = sum(c * (xy - xy_ref))), errors relative to central FD:")
    print(f"  {'backward':<44s} {'time [ms]':>9s} {'err w':>9s} {'err pred':>9s}")
    t_k = []
    for _ in range(10):
        t0 = time.perf_counter()
        fwd_bwd(p)
        t_k.append(time.perf_counter() - t0)
    print(f"  {'KKT implicit (this layer), fwd+bwd':<44s} {1e3 * np.median(t_k):9.3f} {rel(g_w, fd_w):9.1e} "
          f"{rel(g_o, fd_o):9.1e}")
    print(f"  {'central finite differences (' + str(n_fd) + ' solves)':<44s} {1e3 * t_fd:9.1f} {0.0:9.1e} {0.0:9.1e}")
    original = diff_mod._kkt_backward
    diff_mod._kkt_backward = osqp_adjoint_backward(layer_refiner)
    try:
        t_a = []
        for _ in range(10):
            t0 = time.perf_counter()
            (a_w, a_o), _ = fwd_bwd(p)
            t_a.append(time.perf_counter() - t0)
        print(f"  {'osqp adjoint_derivative_compute, fwd+bwd':<44s} {1e3 * np.median(t_a):9.3f} "
              f"{rel(a_w, fd_w):9.1e} {rel(a_o, fd_o):9.1e}")
    except Exception as exc:  # noqa: BLE001 -- an alternative that fails is reported, not fatal
        print(f"  osqp adjoint_derivative: failed ({type(exc).__name__}: {exc})")
    finally:
        diff_mod._kkt_backward = original
    # cvxpylayers on the same statement: its defaults (diffcp + SCS at 1e-11, exact "dense" adjoint), diffcp's
    # Clarabel path (it stops "AlmostSolved") with the dense adjoint, and with diffcp's default "lsqr" adjoint
    clarabel = {"solve_method": "Clarabel", "tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}
    layer_setups = (("cvxpylayers (diffcp+SCS, dense adjoint)", {}),
                    ("cvxpylayers (diffcp+Clarabel, dense adjoint)", dict(solver_args=clarabel)),
                    ("cvxpylayers (diffcp+Clarabel, lsqr adjoint)", dict(solver_args=clarabel, adjoint_mode=None)))
    try:
        for name, kwargs in layer_setups:
            t0 = time.perf_counter()
            layer = build_cvxpylayer(p, diff_cfg, **kwargs)
            t_build = time.perf_counter() - t0
            t_c = []
            try:
                for _ in range(3):
                    w_c = w0.clone().requires_grad_(True)
                    o_c = torch.tensor(p.obstacles, requires_grad=True)
                    t0 = time.perf_counter()
                    sd = layer(w_c, o_c)
                    xy = diff_mod.frenet_to_cartesian(p.frame, sd[:, 0], sd[:, 1])
                    c_w, c_o = torch.autograd.grad(((xy - torch.as_tensor(p.reference.xy)) * c).sum(), (w_c, o_c))
                    t_c.append(time.perf_counter() - t0)
            except SolverError as exc:
                print(f"  {name:<44s} failed: {exc}")
                continue
            print(f"  {name:<44s} {1e3 * np.median(t_c):9.3f} {rel(c_w, fd_w):9.1e} {rel(c_o, fd_o):9.1e}  "
                  f"(+{t_build * 1e3:.0f} ms build per problem; vs the KKT layer: w {rel(c_w, g_w):.1e}, "
                  f"pred {rel(c_o, g_o):.1e})")
    except ImportError:
        print("  cvxpylayers: not installed (pip install cvxpylayers to compare)")


if __name__ == "__main__":
    main()
