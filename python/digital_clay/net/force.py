"""The force half of a link: model-mediated teleoperation (``docs/network.md``).

Direct force reflection through a delayed channel is passive only if the device dissipates
more than ``K·(T/2 + T_d)`` (Hulin et al. 2014): at ``T_d = 0.1 s`` a 300 N/m rendering needs
≈30 N·s/m, far more than a pin has. So the force of the remote environment is not sent; a
*model* of it is:

* on the remote device (B), the operator's lead touch pushes B's pin up into the
  environment with the operator's force, through the supply line's pressure
  (:meth:`Device.push`), and :class:`EnvironmentEstimator` fits the environment's stiffness and
  contact height from where the pin stops and the line's force on it. The force comes from a
  pressure (the line's sensor times the piston's area, less what holds the pin and its
  friction), not from a force observer: at the 0.1–0.5 N of a soft environment the EKF's
  estimate through short refresh moves is of the size of its own noise and of the friction
  band, and restarts at every seal;
* on the operator's device (A), :class:`ModelRenderer` renders that model locally with the
  haptic stage (admittance, an elastic material per pin, the passivity controller on), so A's
  loop is as passive as any local rendering whatever the delay. A model update reaches the
  material only while no pin of A is touched (:meth:`ModelRenderer.step`): a released pin
  stores no spring energy, so the change injects none (``½·Δk·x²`` with ``x = 0``). A stiffer
  model on a pressed pin would inject ``½·Δk·x²``; the core also ends the haptic episode on
  every material change (every pressed pin's rendering starts over), so the rule waits for
  the release rather than stepping the stiffness under the finger.

SI throughout: m, N, N/m, s.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from . import wire

#: The stiffness a model may carry, N/m (the elastic material's range).
STIFFNESS_RANGE_N_PER_M = (1.0, 3000.0)
#: The contact height a model may carry, relative to the pin's shape, m.
CONTACT_RANGE_M = (-0.05, 0.05)
#: The largest residual a model may carry, N.
MAX_RMS_N = 10.0
#: A sample counts as contact once the force on the environment is above this, N.
CONTACT_FORCE_N = 0.04
#: Samples a pin's fit keeps (the newest), at the node's 200 Hz poll: 3 s.
WINDOW_SAMPLES = 600
#: A fit needs this many contact samples…
MIN_SAMPLES = 30
#: …spread over at least this much height, m (four sensor counts).
MIN_SPAN_M = 1.0e-3
#: The pin's speed above which it counts as moving (its friction's sign follows), m/s.
FRICTION_SPEED_M_PER_S = 2e-3
#: Samples of a pin faster than this are not quasi-static (the line's force then also drives
#: the flow through the row valve) and are left out, m/s.
MAX_SAMPLE_SPEED_M_PER_S = 10e-3
#: Samples this close to the stroke's top are on the end stop (which carries the force), m.
END_STOP_BAND_M = 0.5e-3
#: A fit is given only while its stiffness' standard error is below this fraction of it.
MAX_RELATIVE_ERROR = 0.15
#: A change of the rendered stiffness smaller than this fraction is not made.
MIN_CHANGE = 0.02
#: The admittance mode's virtual body, kg (the catalog's default), for critical damping.
BODY_MASS_KG = 0.05


def check_model(m: wire.EnvironmentModel, rows: int, cols: int) -> str | None:
    """Why model ``m`` cannot be rendered on a ``rows``×``cols`` device (None if it can): a pin
    off the device, a stiffness, contact height or residual out of range."""
    lo, hi = STIFFNESS_RANGE_N_PER_M
    if not (0 <= m.x < cols and 0 <= m.y < rows):
        return f"environment model at pin ({m.x}, {m.y}) is outside this {cols}×{rows} device"
    if not (np.isfinite(m.stiffness_n_per_m) and lo <= m.stiffness_n_per_m <= hi):
        return (f"environment model at pin ({m.x}, {m.y}): stiffness {m.stiffness_n_per_m:g} N/m is outside "
                f"[{lo:g}, {hi:g}] N/m")
    if not (np.isfinite(m.contact_m) and CONTACT_RANGE_M[0] <= m.contact_m <= CONTACT_RANGE_M[1]):
        return (f"environment model at pin ({m.x}, {m.y}): contact height {m.contact_m:g} m is outside "
                f"[{CONTACT_RANGE_M[0]:g}, {CONTACT_RANGE_M[1]:g}] m")
    if not (np.isfinite(m.rms_n) and 0.0 <= m.rms_n <= MAX_RMS_N):
        return f"environment model at pin ({m.x}, {m.y}): residual {m.rms_n:g} N is outside [0, {MAX_RMS_N:g}] N"
    return None


def critical_damping(k: float, mass: float = BODY_MASS_KG, ratio: float = 1.0) -> float:
    """The damping, N·s/m, that gives the admittance body of ``mass`` kg on a spring of ``k``
    N/m the damping ``ratio`` (1: critically damped)."""
    return float(2.0 * ratio * np.sqrt(k * mass))


@dataclass
class _Fit:
    stiffness: float
    contact: float
    rms: float
    samples: int


class EnvironmentEstimator:
    """Per-pin windowed least squares of what a pushed pin presses against (the remote side).

    Each sample is the pin's measured height ``h`` (m), the line's force up on it beyond what
    holds it at rest (N, ``signals["push_force_n"]``) and the pin's speed (m/s). The force on
    the environment is that less the pin's Coulomb friction ``friction_n`` (the controllers'
    value) against its last motion: a pin that rose into the environment stops with friction
    holding it down, one that sank back with friction holding it up. Samples faster than
    :data:`MAX_SAMPLE_SPEED_M_PER_S`, on the stroke's top ``stroke_m`` or below
    :data:`CONTACT_FORCE_N` are left out. The fit is ``F = k·(h − h_c)`` over the newest
    :data:`WINDOW_SAMPLES`: stiffness ``k`` and contact height ``h_c``, given once there are
    :data:`MIN_SAMPLES` spread over :data:`MIN_SPAN_M` and ``k``'s standard error is within
    :data:`MAX_RELATIVE_ERROR` of it."""

    def __init__(self, friction_n: float = 0.0, stroke_m: float = np.inf):
        if not (np.isfinite(friction_n) and friction_n >= 0.0):
            raise ValueError(f"friction_n = {friction_n} must be a non-negative number of newtons")
        if not stroke_m > END_STOP_BAND_M:
            raise ValueError(f"stroke_m = {stroke_m} must be a length above {END_STOP_BAND_M} m")
        self.friction_n = float(friction_n)
        self.stroke_m = float(stroke_m)
        self._samples: dict[tuple[int, int], deque] = {}
        self._fits: dict[tuple[int, int], _Fit] = {}
        #: Pin → the sign of its last motion (+1 up): a push starts by rising.
        self._direction: dict[tuple[int, int], float] = {}

    def start(self, pin: tuple[int, int]) -> None:
        """A new push of ``pin``: it starts by rising (its samples so far stay in the window)."""
        self._direction[pin] = 1.0

    def add(self, pin: tuple[int, int], height_m: float, force_n: float, speed_m_per_s: float) -> None:
        """One sample of ``pin`` (taken while it is pushed with its row valve open to the line)."""
        if not (np.isfinite(height_m) and np.isfinite(force_n)):
            return
        v = speed_m_per_s if np.isfinite(speed_m_per_s) else 0.0
        if abs(v) > FRICTION_SPEED_M_PER_S:
            self._direction[pin] = float(np.sign(v))
        if abs(v) > MAX_SAMPLE_SPEED_M_PER_S or height_m >= self.stroke_m - END_STOP_BAND_M:
            return
        f = force_n - self._direction.get(pin, 1.0) * self.friction_n
        if f < CONTACT_FORCE_N:
            return
        self._samples.setdefault(pin, deque(maxlen=WINDOW_SAMPLES)).append((height_m, f))

    def update(self, pin: tuple[int, int]) -> bool:
        """Refit ``pin``; True if it has a (new) model."""
        samples = self._samples.get(pin)
        if not samples or len(samples) < MIN_SAMPLES:
            return False
        data = np.asarray(samples)
        h, f = data[:, 0], data[:, 1]
        if np.ptp(h) < MIN_SPAN_M:
            return False
        slope, intercept = np.polyfit(h, f, 1)
        lo, hi = STIFFNESS_RANGE_N_PER_M
        if not (np.isfinite(slope) and lo <= slope <= hi):
            return False
        residual = f - (slope * h + intercept)
        # The slope's standard error: the residuals' over the heights' spread.
        spread = float(np.sum((h - h.mean()) ** 2))
        slope_se = float(np.sqrt(np.sum(residual ** 2) / max(len(h) - 2, 1) / spread))
        if slope_se > MAX_RELATIVE_ERROR * slope:
            return False
        contact = -intercept / slope
        rms = float(np.sqrt(np.mean(residual ** 2)))
        self._fits[pin] = _Fit(float(slope), float(contact), rms, len(samples))
        return True

    def models(self, shape_m: np.ndarray) -> list[wire.EnvironmentModel]:
        """Every pin's model, its contact height relative to ``shape_m`` (m, ``(rows, cols)``)."""
        out = []
        for (x, y), fit in sorted(self._fits.items()):
            contact = float(np.clip(fit.contact - shape_m[y, x], *CONTACT_RANGE_M))
            out.append(wire.EnvironmentModel(x, y, fit.stiffness, contact, fit.rms, fit.samples))
        return out

    def stiffness(self, pin: tuple[int, int]) -> float | None:
        """The pin's fitted stiffness, N/m, or None."""
        fit = self._fits.get(pin)
        return fit.stiffness if fit else None

    def samples(self, pin: tuple[int, int]) -> int:
        """How many samples the pin's fit rests on (0 without a fit)."""
        fit = self._fits.get(pin)
        return fit.samples if fit else 0

    def window(self, pin: tuple[int, int]) -> list[tuple[float, float]]:
        """The pin's samples in the window now, oldest first: (height m, force on the
        environment N), whether or not a fit was made of them."""
        return list(self._samples.get(pin, ()))


class ModelRenderer:
    """The operator's side: which stiffness each pin renders, following the remote model by
    the energy-consistent rule: changes only while nothing is pressed. ``prior_n_per_m`` is
    what a pin renders before any model; ``ceiling_n_per_m`` the stiffest it renders (one for
    every pin, or ``{pin: N/m}``).

    :meth:`step` is called at the node's poll and returns the changes to make, ``{pin:
    stiffness}``; the caller gives each pin's elastic material that stiffness (critically
    damped for the admittance body)."""

    def __init__(self, prior_n_per_m: float = 100.0,
                 ceiling_n_per_m: "float | dict[tuple[int, int], float] | None" = None):
        lo, hi = STIFFNESS_RANGE_N_PER_M
        if not (np.isfinite(prior_n_per_m) and lo <= prior_n_per_m <= hi):
            raise ValueError(f"prior stiffness {prior_n_per_m} N/m must be in [{lo:g}, {hi:g}] N/m")
        ceilings = ceiling_n_per_m.values() if isinstance(ceiling_n_per_m, dict) else (
            [] if ceiling_n_per_m is None else [ceiling_n_per_m])
        for c in ceilings:
            if not (np.isfinite(c) and lo <= c <= hi):
                raise ValueError(f"stiffness ceiling {c} N/m must be in [{lo:g}, {hi:g}] N/m")
        self.prior = float(prior_n_per_m)
        #: The stiffest a pin renders, N/m (a stiffer model is rendered at this): one for every
        #: pin, one per pin (``{pin: N/m}``), or None.
        self.ceiling = ceiling_n_per_m
        #: Pin → the remote model's stiffness, N/m.
        self.target: dict[tuple[int, int], float] = {}
        #: Pin → the stiffness rendered now, N/m.
        self.rendered: dict[tuple[int, int], float] = {}
        #: Model changes held back because a pin was pressed (counted once per poll).
        self.deferred = 0

    def take(self, models: list[wire.EnvironmentModel]) -> None:
        """A new remote model (checked already), capped at the pin's ceiling."""
        for m in models:
            pin = (m.x, m.y)
            ceiling = self.ceiling.get(pin) if isinstance(self.ceiling, dict) else self.ceiling
            k = float(m.stiffness_n_per_m)
            self.target[pin] = min(k, ceiling) if ceiling is not None else k

    def pending(self) -> dict[tuple[int, int], float]:
        """The model changes not rendered yet, ``{pin: stiffness}``."""
        return {p: k for p, k in self.target.items()
                if abs(k - self.rendered.get(p, self.prior)) >= MIN_CHANGE * self.rendered.get(p, self.prior)}

    def step(self, pressed: bool) -> dict[tuple[int, int], float]:
        """The stiffness changes due now: every pending one if nothing is ``pressed`` (no pin
        in a touch), else none."""
        changes = self.pending()
        if not changes:
            return {}
        if pressed:
            self.deferred += 1
            return {}
        self.rendered.update(changes)
        return changes
