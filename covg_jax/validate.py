"""Eager checks with clear errors for data entering the library from outside (a robot driver, a
file). Inside jitted code nothing can raise: there, bad values are masked and flagged
(``controller.FLAG_*``); these checks are for the boundary, where a person can act on a message.
"""

from __future__ import annotations

import numpy as np


class ObservationError(ValueError):
    """An observation array is malformed; ``field`` names it, ``value`` shows the offending part."""

    def __init__(self, field: str, value, reason: str):
        self.field = field
        self.value = value
        super().__init__(f"{field}: {reason} (got {value!r})")


def _array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ObservationError(name, value, "not a numeric array") from None
    if a.shape != shape:
        raise ObservationError(name, a.shape, f"expected shape {shape}")
    return a


def check_pixels(s, visible=None, num_points: int = 4) -> None:
    """Pixels (2N,) must be finite where they are marked visible."""
    a = _array("obs.s", s, (2 * num_points,))
    vis = np.ones(num_points, bool) if visible is None else np.asarray(visible, bool)
    if vis.shape != (num_points,):
        raise ObservationError("obs.visible", vis.shape, f"expected shape ({num_points},)")
    bad = vis & ~np.all(np.isfinite(a.reshape(num_points, 2)), axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise ObservationError(f"obs.s[{2 * k}:{2 * k + 2}]", a[2 * k : 2 * k + 2].tolist(), f"feature {k + 1} is marked visible but not finite")


def check_points_in_front(cP, min_depth: float = 0.05) -> None:
    """Camera-frame points (3, N) must lie in front of the camera to be projected meaningfully."""
    a = np.asarray(cP, dtype=float)
    if a.ndim != 2 or a.shape[0] != 3:
        raise ObservationError("cP", a.shape, "expected shape (3, N)")
    if not np.all(np.isfinite(a)):
        k = int(np.argmax(~np.all(np.isfinite(a), axis=0)))
        raise ObservationError(f"cP[:, {k}]", a[:, k].tolist(), "point is not finite")
    behind = a[2] <= min_depth
    if behind.any():
        k = int(np.argmax(behind))
        raise ObservationError(f"cP[:, {k}]", a[:, k].tolist(), f"point is behind the camera (Z <= {min_depth})")


def check_state(state) -> None:
    a = _array("obs.state", state, (5,))
    if not np.all(np.isfinite(a)):
        names = ["x", "y", "theta", "psi", "phi"]
        k = int(np.argmax(~np.isfinite(a)))
        raise ObservationError(f"obs.state.{names[k]}", float(a[k]), "not finite")


def check_scan(ranges, num_beams: int, max_range: float) -> None:
    a = _array("obs.lidar.ranges", ranges, (num_beams,))
    bad = ~np.isfinite(a) | (a < 0) | (a > max_range * (1 + 1e-9))
    if bad.any():
        k = int(np.argmax(bad))
        raise ObservationError(f"obs.lidar.ranges[{k}]", float(a[k]), f"expected a finite range in [0, {max_range}]")


def check_observation(obs, num_beams: int, max_range: float) -> None:
    """Check a ``controller.Observation`` eagerly; raises :class:`ObservationError`."""
    check_pixels(obs.s, obs.visible)
    check_state(obs.state)
    check_scan(obs.lidar.ranges, num_beams, max_range)
