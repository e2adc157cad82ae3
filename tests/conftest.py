"""Shared test setup: float64 everywhere (tests check identities to 1e-9)."""
import jax

jax.config.update("jax_enable_x64", True)
