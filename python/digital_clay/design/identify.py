"""Identification of linear-model parameters from a recording (thesis 4.3, Fig. 4.6–4.7).

The thesis fitted K_f and K_p with MATLAB's parameter estimation tool (nonlinear least squares,
cost 2.985e7 → 1.516e5). Here ``scipy.optimize.least_squares`` fits any parameters of a
:class:`~digital_clay.design.models.ParameterSet` so that the linear model driven by the
recorded duty reproduces the recorded velocity. The model is simulated exactly for
piecewise-constant input (zero-order hold at the recording's period), so its stiff poles cost
nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import scipy.linalg as sla
from scipy.optimize import least_squares

from .models import ParameterSet, device_parameters, linearize
from .models import dead_band as model_dead_band

if TYPE_CHECKING:
    from ..recording import Recording

#: Parameters that may be fitted.
FITTABLE = ("kf1", "kp1", "kf2", "kp2", "damping_n_s_per_m", "capacitance1_m3_per_pa", "leakage1_m3_per_pa_s",
            "valve_time_constant_s", "valve_gain")


@dataclass
class Identification:
    """Result of :func:`identify`."""

    params: ParameterSet
    fitted: dict[str, float]
    initial: dict[str, float]
    cost_before: float
    cost_after: float
    iterations: int


def simulate_velocity(params: ParameterSet, duty: npt.ArrayLike, dt: float, force: npt.ArrayLike | None = None,
                      order: int = 3, dead_band: float = 0.0, saturation: float = 1.0) -> npt.NDArray[np.float64]:
    """Velocity (m/s) of the linear model with valve under per-sample duty (and optional
    disturbance force, N), zero-order hold at ``dt``. ``dead_band``/``saturation`` (fractions)
    shape the duty first, as the thesis' Simulink model did."""
    u = np.asarray(duty, dtype=float)
    shaped = np.sign(u) * np.clip((np.abs(u) - dead_band) / (1 - dead_band), 0, None) if dead_band else u
    shaped = np.clip(shaped, -saturation, saturation)
    f = np.zeros_like(shaped) if force is None else np.asarray(force, dtype=float)
    sys = linearize(params, order=order, valve=True)
    A, B, C = np.asarray(sys.A), np.asarray(sys.B), np.asarray(sys.C)
    n = A.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n], M[:n, n:] = A, B
    E = sla.expm(M * dt)
    Phi, Gam = E[:n, :n], E[:n, n:]
    x = np.zeros(n)
    out = np.empty(len(shaped))
    for k in range(len(shaped)):
        out[k] = C[0] @ x
        x = Phi @ x + Gam @ np.array([shaped[k], f[k]])
    return out


def identify(recording: Recording, params: Sequence[str] = ("kf1", "kp1"), start: ParameterSet | None = None,
             pin: int = 0, velocity_column: str = "velocity_m_per_s", order: int = 3, dead_band: float | None = None,
             max_iterations: int = 200) -> Identification:
    """Fit the parameters named in ``params`` (see :data:`FITTABLE`), starting from ``start``
    (default: the calibrated device, :func:`~digital_clay.design.models.device_parameters`), so
    that the linear model driven by the recording's ``row_duty`` (with ``dead_band`` in front of
    its valve; default: the device's identified one) reproduces its ``velocity_column`` for
    ``pin``.
    Parameters are fitted in log scale (they span many decades and keep their sign); the
    reported cost is ``Σ (v_model − v_recorded)²`` in (mm/s)², the thesis' units."""
    fit = tuple(params)
    unknown = set(fit) - set(FITTABLE)
    if unknown or not fit:
        raise ValueError(f"params must name some of {', '.join(FITTABLE)}; got {list(fit)}")
    if start is None:
        start = device_parameters()
    if dead_band is None:
        dead_band = model_dead_band()
    duty = np.asarray(recording["row_duty"])[:, pin]
    measured = np.asarray(recording[velocity_column])[:, pin]
    if not np.all(np.isfinite(measured)):
        raise ValueError(f"recording column {velocity_column!r} has non-finite values")
    dt = float(recording.meta["period_s"])
    initial = {name: getattr(start, name) for name in fit}
    signs = {name: np.sign(v) or 1.0 for name, v in initial.items()}

    def model(logs: npt.NDArray[np.float64]) -> ParameterSet:
        values = {name: signs[name] * np.exp(lv) for name, lv in zip(fit, logs)}
        return start.with_values(**values)

    def residual(logs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return (simulate_velocity(model(logs), duty, dt, order=order, dead_band=dead_band) - measured) * 1e3

    x0 = np.log(np.abs([initial[n] for n in fit]))
    r0 = residual(x0)
    result = least_squares(residual, x0, method="trf", x_scale="jac", max_nfev=max_iterations)
    fitted_params = model(result.x)
    return Identification(params=fitted_params, fitted={n: getattr(fitted_params, n) for n in fit}, initial=initial,
                          cost_before=float(np.sum(r0**2)), cost_after=float(np.sum(result.fun**2)),
                          iterations=int(result.nfev))
