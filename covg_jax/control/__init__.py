"""The controllers: allocation (eq. 11-25), VICG (eq. 26-36), the goal estimate and guidance (D1-D8),
QP-MPC assembly (eq. 37-42), ADP (eq. 43-47), the CoVG-MPC step, the baselines and the registry of
controllers by name. Imports ``model`` and ``solvers`` below it."""
