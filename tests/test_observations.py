"""Non-finite and out-of-domain observations: masked inside jit, named errors at the boundary."""

import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.model import camera
from covg_jax import validate

K = camera.Intrinsics(*(jnp.asarray(v, jnp.float64) for v in (400.0, 400.0, 320.0, 240.0, 640.0, 480.0)))


def test_project_masks_behind_and_non_finite_points():
    cP = jnp.array([[0.1, 0.0, jnp.nan, 0.2], [0.0, 0.1, 0.0, jnp.inf], [2.0, -1.0, 1.0, 3.0]])
    pr = camera.project(K, cP)
    assert np.all(np.isfinite(np.asarray(pr.s)))
    np.testing.assert_array_equal(pr.visible, [True, False, False, False])
    np.testing.assert_array_equal(pr.in_front, [True, False, False, False])


def test_check_pixels_names_the_feature():
    s = np.array([300, 200, 340, 200, np.nan, 240, 300, 240.0])
    with pytest.raises(validate.ObservationError, match=r"obs\.s\[4:6\]: feature 3 is marked visible"):
        validate.check_pixels(s)
    validate.check_pixels(s, [True, True, False, True])  # masked: fine
    with pytest.raises(validate.ObservationError, match=r"obs\.s: expected shape"):
        validate.check_pixels(s[:6])


def test_check_points_behind_camera():
    with pytest.raises(validate.ObservationError, match=r"cP\[:, 1\].*behind the camera"):
        validate.check_points_in_front(np.array([[0, 0], [0, 0], [2.0, -1.0]]))


def test_check_state_and_scan():
    with pytest.raises(validate.ObservationError, match=r"obs\.state\.theta: not finite"):
        validate.check_state([0, 0, np.nan, 0, 0])
    with pytest.raises(validate.ObservationError, match=r"obs\.lidar\.ranges\[2\]"):
        validate.check_scan([1.0, 2.0, -1.0], 3, 8.0)
