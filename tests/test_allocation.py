"""Projector identities and the two-stage posture-priority solution (eq. 12-25)."""

import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from covg_jax.control import allocation
from covg_jax.model import camera

mats = arrays(np.float64, (8, 2), elements=st.floats(-3, 3, allow_nan=False))
weights = arrays(np.float64, (8,), elements=st.floats(0.05, 20.0))
vecs = arrays(np.float64, (8,), elements=st.floats(-5, 5, allow_nan=False))


def _full_rank(A):
    return np.linalg.svd(A, compute_uv=False)[-1] > 1e-2


@settings(max_examples=80, deadline=None)
@given(mats, weights)
def test_projector_identities(Ag, w):
    if not _full_rank(Ag):
        return
    P = np.asarray(allocation.gimbal_projector(jnp.asarray(Ag), jnp.asarray(w), 0.0))
    W = np.diag(w)
    np.testing.assert_allclose(P @ P, P, atol=1e-8)  # idempotent
    np.testing.assert_allclose(P.T @ W, W @ P, atol=1e-8 * w.max())  # W-symmetric (eq. 17)
    np.testing.assert_allclose(P @ Ag, Ag, atol=1e-8)  # identity on range(A_g)
    assert np.linalg.matrix_rank(P, tol=1e-6) == 2  # range(P_g) = range(A_g)
    # range(P) inside range(A_g): the residual of projecting P's columns on A_g vanishes
    coef, *_ = np.linalg.lstsq(Ag, P, rcond=None)
    np.testing.assert_allclose(Ag @ coef, P, atol=1e-8)
    # P_b = I - P_g is W-orthogonal to range(A_g)
    Pb = np.eye(8) - P
    np.testing.assert_allclose(Ag.T @ W @ Pb, 0.0, atol=1e-7 * w.max())


@settings(max_examples=80, deadline=None)
@given(arrays(np.float64, (8, 4), elements=st.floats(-3, 3, allow_nan=False)), weights, vecs)
def test_ppc_residual_is_base_component(A, w, sref):
    if not _full_rank(A[:, 2:]):
        return
    sol = allocation.posture_priority(jnp.asarray(A), jnp.asarray(w), jnp.asarray(sref), 0.0, 0.0)
    P = allocation.gimbal_projector(jnp.asarray(A[:, 2:]), jnp.asarray(w), 0.0)
    np.testing.assert_allclose(sol.residual, (np.eye(8) - P) @ sref, atol=1e-8)  # eq. 20
    g, b = allocation.split_reference(P, jnp.asarray(sref))
    np.testing.assert_allclose(g + b, sref, atol=1e-10)  # eq. 16
    # eq. 19 is the weighted least-squares minimiser: gradient zero
    grad = A[:, 2:].T @ (w * (A[:, 2:] @ np.asarray(sol.u_g) - sref))
    np.testing.assert_allclose(grad, 0.0, atol=1e-7 * (1 + np.abs(sref).max() * w.max() * 9))


@settings(max_examples=50, deadline=None)
@given(mats, weights, st.floats(1.0, 10.0))
def test_effective_weight_splits_subspaces(Ag, w, alpha):
    if not _full_rank(Ag):
        return
    P = allocation.gimbal_projector(jnp.asarray(Ag), jnp.asarray(w), 0.0)
    We = np.asarray(allocation.effective_weight(jnp.asarray(w), P, alpha))
    W = np.diag(w)
    Pn, Pb = np.asarray(P), np.eye(8) - np.asarray(P)
    np.testing.assert_allclose(We, We.T, atol=1e-9 * w.max())
    # eq. 25: weight 1 on the gimbal subspace, alpha on the base subspace
    np.testing.assert_allclose(We, Pn.T @ W @ Pn + alpha * Pb.T @ W @ Pb, atol=1e-7 * w.max() * alpha)
    assert np.linalg.eigvalsh(We).min() > 0


def test_alpha_one_gives_plain_metric():
    rng = np.random.default_rng(0)
    Ag = rng.normal(size=(8, 2))
    w = rng.uniform(0.5, 2, size=8)
    P = allocation.gimbal_projector(jnp.asarray(Ag), jnp.asarray(w), 0.0)
    np.testing.assert_allclose(allocation.effective_weight(jnp.asarray(w), P, 1.0), np.diag(w), atol=1e-12)


def test_damping_keeps_rank_deficient_gimbal_finite():
    Ag = np.zeros((8, 2))
    Ag[:, 0] = 1.0  # second column zero: rank 1
    P = allocation.gimbal_projector(jnp.asarray(Ag), jnp.ones(8), 1e-3)
    assert np.all(np.isfinite(np.asarray(P)))


def test_projected_cost_matches_definition():
    rng = np.random.default_rng(1)
    A, u, w = rng.normal(size=(8, 4)), rng.normal(size=4), rng.uniform(0.5, 2, 8)
    sg, sb = rng.normal(size=8), rng.normal(size=8)
    g, b = A[:, 2:] @ u[2:], A[:, :2] @ u[:2]
    expect = np.sum(w * (g - sg) ** 2) + np.sum(w * (b - sb) ** 2) + 0.3 * np.sum(w * g * b)
    got = allocation.projected_tracking_cost(*(jnp.asarray(v) for v in (A, u, w, sg, sb)), 0.3)
    np.testing.assert_allclose(got, expect, rtol=1e-12)


def test_feature_metric_terms():
    K = camera.Intrinsics(*(jnp.asarray(v, jnp.float64) for v in (400.0, 100.0, 320.0, 240.0, 640.0, 480.0)))
    # feature 1 at the centre, 2 at the left FOV edge, 3 not visible, 4 NaN
    s = jnp.array([320.0, 240.0, 20.0, 240.0, 320.0, 240.0, jnp.nan, 240.0])
    vis = jnp.array([True, True, False, True])
    w = np.asarray(allocation.feature_metric(K, s, vis, jnp.ones(8), 20.0, 60.0, 2.0, 0.05))
    np.testing.assert_allclose(w[0:2], [100 / 400, 400 / 100])  # (f_bar / f)^2, f_bar = 200
    np.testing.assert_allclose(w[2], 3 * 0.25)  # at the border: 1 + 2 * 1^2 on u
    np.testing.assert_allclose(w[3], 4.0)
    np.testing.assert_allclose(w[4:6], 0.05 * np.array([0.25, 4.0]))  # unreliable
    np.testing.assert_allclose(w[6:8], 0.05 * np.array([0.25, 4.0]))  # NaN: not visible, neutral border
    assert np.all(np.isfinite(w))
