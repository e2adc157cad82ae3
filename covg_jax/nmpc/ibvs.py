"""Classical IBVS (paper B ref. [1]): V = -gain L_hat^+ (s - s*), with L_hat = L(s, z*) ("constant z")
or L(s, z) ("known z") from eq. B4-B5; saturated by uniform scaling into the input box (eq. B9)
so that the direction of the IBVS twist is kept.  Used for paper B's claim that classical IBVS
with constant z lets a feature leave the image, and as the local controller h of Assumption 2.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from covg_jax.nmpc.model import interaction, model_depths, observe, sim_step


def ibvs_twist(s, z_model, s_star, lam, gain, v_max):
    """V = -gain L(s, z_model)^+ (s - s*), scaled down uniformly so that |V_i| <= v_max_i."""
    L = interaction(s, z_model, lam)
    V = -gain * jnp.linalg.pinv(L) @ (s - s_star)
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(V) / v_max))
    return V / scale


def ibvs_rollout(state0, steps: int, s_star, z_star, lam, dt, gain, v_max, z_kind: str = "constant"):
    """Closed loop of classical IBVS on the 3D ground truth (no disturbance): returns dict of
    features (steps+1, 8), depths (steps+1, 4), twists (steps, 6), camera positions (steps+1, 3).
    z_kind: "constant" L(s, z*), "known" L(s, z), "desired" L(s*, z*) (ViSP's desired L)."""

    def step(state, _):
        s, z = observe(state, lam)
        if z_kind == "desired":
            L = interaction(s_star, jnp.full_like(z, z_star), lam)
            V = -gain * jnp.linalg.pinv(L) @ (s - s_star)
            V = V / jnp.maximum(1.0, jnp.max(jnp.abs(V) / v_max))
        else:
            V = ibvs_twist(s, model_depths(z_kind, z, z_star), s_star, lam, gain, v_max)
        state1, _ = sim_step(state, V, jnp.zeros((6,), s.dtype), dt, lam, "twist")
        return state1, (s, z, V, state.wtc)

    stateN, (S, Z, Vs, P) = jax.lax.scan(step, state0, None, length=steps)
    sN, zN = observe(stateN, lam)
    return {
        "s": jnp.concatenate([S, sN[None]], 0),
        "z": jnp.concatenate([Z, zN[None]], 0),
        "V": Vs,
        "position": jnp.concatenate([P, stateN.wtc[None]], 0),
    }


ibvs_rollout_jit = jax.jit(ibvs_rollout, static_argnames=("steps", "z_kind"))
