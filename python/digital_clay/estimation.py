"""Velocity estimation offline: run the loop's estimators (the same Rust code) over recorded
heights, with other settings than the loop's, to compare and tune them."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from . import _core
from ._devices import load_device_text

#: The estimators and their options.
ESTIMATORS = {
    "difference": ("cutoff_hz",),
    "abg": ("alpha",),
    "lae": ("zeta", "omega_rad_s"),
    "kalman": ("lag_s", "sensor_noise_m", "resolution_m", "velocity_noise_m_per_s", "bias_noise_m_per_s",
               "stroke_m", "up_slope", "up_offset", "down_slope", "down_offset"),
}


def estimate_velocity(kind: str, heights: npt.ArrayLike, dt: float, duty: npt.ArrayLike | None = None,
                      device: str = "gt-5x5", **options: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Velocity estimates (m/s) of estimator ``kind`` over ``heights`` (m, shape ``(ticks,)`` or
    ``(ticks, pins)``), sampled every ``dt`` s; ``duty`` (same shape) is the duty applied before
    each sample (only the Kalman filter uses it). Options as in :data:`ESTIMATORS`, SI units;
    an option not given takes the loop's setting from ``device``'s file (``[control]``,
    ``[sensor]``, ``[pin]``); the Kalman filter's duty lines take one value or one per pin."""
    if kind not in ESTIMATORS:
        raise ValueError(f"unknown estimator {kind!r}; known: {', '.join(ESTIMATORS)}")
    unknown = set(options) - set(ESTIMATORS[kind])
    if unknown:
        raise TypeError(f"estimator {kind!r} takes options {list(ESTIMATORS[kind])}; got {sorted(unknown)}")
    h = np.asarray(heights, dtype=float)
    shape = h.shape
    if h.ndim == 1:
        h = h[:, None]
    if h.ndim != 2:
        raise ValueError(f"heights must have shape (ticks,) or (ticks, pins); got {shape}")
    u = np.zeros_like(h) if duty is None else np.asarray(duty, dtype=float).reshape(h.shape)
    opts = {k: list(np.atleast_1d(np.asarray(v, dtype=float))) for k, v in options.items()}
    text, origin = load_device_text(device)
    out = _core.estimate_offline(text, origin, kind, h.ravel().tolist(), u.ravel().tolist(), h.shape[1], float(dt),
                                 opts)
    return np.asarray(out).reshape(shape)
