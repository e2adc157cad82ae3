"""Differentiable QP solvers: ``qp.solve`` (dual active set, the default; interior point; reference
backends for comparison) and the active-set core. Imports nothing of covg_jax but ``config``."""
