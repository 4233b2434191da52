"""Refinement of the chosen candidate: one QP statement and the solvers built from it.

    problem.py  the statement: RefineConfig, CostWeight, RefineProblem, the QP's Layout,
                linearisation, bounds and costs (``assemble`` -> QPData), obstacle circles,
                Frenet helpers, QPSolution
    osqp.py     QPRefiner: the statement through the direct OSQP API (what ``coplan.plan`` uses)
    kkt.py      exact solves of the statement's KKT systems (active-set polish, the torch backward)
    casadi.py   CasadiQPRefiner: the statement through CasADi ``qpsol``; NLPRefiner: the
                kinematic-bicycle NLP (ipopt), a different formulation (``refine="casadi"``)
    cvxpy.py    the statement in cvxpy (hooks for user terms; the cvxpylayers parametric form)

Import from the modules (``from planners.refine.osqp import QPRefiner``); this package file
imports nothing, so that cvxpy is loaded only by who uses it.
"""
