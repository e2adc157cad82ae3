"""Baseline controllers of paper A section IV.A, each with the CoVG-MPC step interface
(``init(cfg, params, obs, dtype) -> state``, ``step(cfg, params, state, obs, s_star, Z_star) ->
(u, state', StepInfo)``), so the same harness (``sim``, ``sweep``, ``reproduce``) runs every method:

* :mod:`.ibvs`: classical IBVS (damped pseudo-inverse of the interaction matrix, then J_C^+);
* :mod:`.ppc`: vision-centric prescribed-performance IBVS (paper A ref. [21]);
* :mod:`.mpc_hc`: MPC with hard non-convex obstacle constraints, solved by SQP.
"""
