"""Automatic calibration of a unit: identify every pin of the device it runs on.

The routine drives the device only through what a controller has — row duties, column valves,
the supply line's setpoint, the pins' height sensors and the line's pressure sensor — so it
runs the same on the twin, on a twin off the controllers' model and on hardware behind the
serial link. It never reads the twin's true state.

Pins are identified one column at a time, every row in parallel: a row valve feeds the open
pins of its row, so with one column open each row valve drives one pin and its flow is that
pin's alone (docs/calibration.md, "Calibrating a unit"). The leak test runs on every pin at
once (every column sealed).

Per pin it measures:

* the sensor's readings at the bottom and top stops (its zero and its span, in counts);
* the up and down velocity–duty lines ``|u| = slope·|v| + offset`` (eq. 3.15's feed-forward;
  the offset is the valve's dead band), and from the dead band's shift against the nominal
  pin's, the row valve's pull-in delay;
* the supply and sink flow gains, from the speed with the valve held open;
* Coulomb and viscous friction, from the speed of a pin lifted by a slowly rising line pressure
  (``A1·(p1 − p_lift) = b·v``, with ``p1`` the line pressure less the valve's and the adapter's
  drop at that flow);
* the leakage, from the drift of a sealed pin;
* the open membrane's compliance, from how long a vented pin takes to lift off its bottom
  stop with its valve held open (matched against the same test on a twin of the pin's
  identified model);

per row valve its flow at the duty limit with 1 … N pins open; and of the supply line the
regulator's pressure and the line sensor's reading when vented. Values the routine cannot
excite without an outside load (the sealed adapter's compliance) or does not measure yet (the
pulse damper's volume, the flow valves' curves) keep the device file's nominal values.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
import tempfile
import time as _time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import numpy.typing as npt
from scipy.stats import linregress

if TYPE_CHECKING:
    from tqdm import tqdm

    from . import _core
    from .device import Device

#: Version of the routine, written with each calibration: a file from another version of the
#: routine is refused (its values were measured differently).
ROUTINE_VERSION = 1

#: Duties of the velocity–duty lines (fractions), from just past the dead band: the line is
#: fitted on those up to :data:`LINE_FIT_MAX_DUTY`, where the controllers hold and correct
#: (the speed bends towards the dead band; a line through the fast duties alone misses it by
#: ~3 points). 0.9 gives the top stop; 1.0, the valve held open, the flow gains.
LINE_DUTIES = (0.2, 0.22, 0.25, 0.4, 0.55, 0.7, 0.9)
LINE_FIT_MAX_DUTY = 0.7
#: The slowest duties (~10 mm/s) are timed over the lower part of the window only. (Shorter
#: stretches reached at speed saved a third of a column's time but read the dead band of a
#: unit with a 20 % longer pull-in 2–3 % off, and its admittance 5 N/m stiff.)
TOE_MAX_DUTY = 0.22
TOE_WINDOW_M = (0.010, 0.020)
#: Slow runs stop this far past the speed window instead of at the stop, m (time saved; the
#: next run's pins start that far outside the window, enough to be at speed when slow).
SLOW_RUN_MARGIN_M = 0.0015
SLOW_RUN_MAX_DUTY = 0.4
#: The pull-in delay's model term, relative: the dead band's shift against the nominal pin's
#: carries the pin's other differences too (its friction and flow gains move the toe a
#: little); the off-model units read the delay within 0.6–3.6 % (median) and 2–5 % (worst pin)
#: of the truth.
DELAY_MODEL_REL = 0.03
#: A row flow is measured while the row's open pins rise this far (m, summed over them: 0.3 s
#: of one pin's full speed, with its valve's flow shared or not), for at most
#: ``ROW_FLOW_LIMIT_S``; its slope is taken over this middle part of the change (fractions).
ROW_FLOW_RISE_M = 0.06
ROW_FLOW_LIMIT_S = 3.0
ROW_FLOW_MIDDLE = (0.2, 0.8)
#: Window of the stroke over which a speed is measured, m (clear of both stops).
SPEED_WINDOW_M = (0.010, 0.038)
#: The friction test's line pressures: the holding pressure and levels this far apart above
#: it, each held this long after settling (s). A pin lifts at ~8 mm/s per kPa over its
#: lift-off pressure, so that 4 levels fit in the stroke of all but the loosest pins.
STAIR_LEVELS = 4
STAIR_STEP_PA = 3e3
STAIR_SETTLE_S = 0.06
STAIR_HOLD_S = 0.16
#: The line sensor's departure from its least-squares calibration line near the holding
#: pressure, Pa (Appendix B's table against its line), and the relative error of the row
#: valve's drop as modelled: the systematic parts of the friction's standard errors.
LINE_SENSOR_PA = 150.0
VALVE_DROP_REL = 0.15
#: The flow gains' model term: the full-open speed is read through the valve's orifice law
#: (with its laminar region) and the chamber pressure the identified friction gives; on the
#: twins this leaves errors of a few per cent (docs/calibration.md), stated as part of the
#: standard error.
FLOW_GAIN_MODEL_REL = 0.03
#: Slowest speed that counts as lifted, m/s.
FRICTION_MIN_SPEED_M_PER_S = 0.002
#: How long every pin is held sealed for the leak test, s, and the first part not used (the
#: seal's transient).
LEAK_HOLD_S = 20.0
LEAK_SKIP_S = 2.0
#: The leak's model term, relative: the pressure across the piston is the holding pressure's
#: less the return's, known to a few per cent (the friction band a creeping pin sits in, the
#: seal's slow transient), stated as part of its standard error.
LEAK_MODEL_REL = 0.03
#: The membrane's lift-off test: the height a pin must rise, m (three counts: clear of the
#: sensor's noise on the stop), its repeats, the reading's timing error, s, and the softer
#: membrane of the reference twin (a fraction of the nominal bulk modulus).
LIFT_OFF_M = 0.75e-3
LIFT_OFF_REPEATS = 2
LIFT_OFF_TIMING_S = 1e-3
MEMBRANE_PROBE_FACTOR = 0.6
#: The membrane's model term, relative: the reference twin is the pin's model with its
#: identified values, not the pin; on the off-model twins the membrane reads within 2.3–3.5 %
#: (median) and 5–14 % (worst pin) of the truth (docs/calibration.md). With the lift-off's own
#: 3–5 % it puts 25 of 25 pins within two stated errors on each of four units and three
#: noise seeds.
MEMBRANE_MODEL_REL = 0.06
#: Height the leak test parks the pins at, m (a nominal pin's; each pin parks near it).
LEAK_HEIGHT_M = 0.024
#: Largest flow through the supply line's source valve the routine asks at once, m³/s: rows
#: are driven in batches below it so that the line stays at the regulator's pressure.
MAX_BATCH_FLOW_M3_PER_S = 12e-6
#: A pin's speed at full duty, m/s (a nominal pin's is ≈0.19): the most a batch is sized on.
FULL_SPEED_M_PER_S = 0.2
#: A batch running up is sized on a pin faster than the nominal line says: its dead band this
#: much lower (the off-model units' pins lie within 0.03 of it)…
BATCH_OFFSET_MARGIN = 0.05
#: …and its speed this many times the line's (flows up to 30 % off).
BATCH_SPEED_MARGIN = 1.3
#: The fastest a pin rises in the friction test, m/s (≈0.06 on the gt-5x5 at its highest
#: level; 30 % more for a unit of weaker friction)…
STAIR_SPEED_M_PER_S = 0.08
#: …and the flow the line's pressure control holds its levels at, m³/s: near the holding
#: pressure it throttles its inlet, and 18 pins rising at ≈0.05 m/s (7 mL/s) held a 100×1
#: twin's line at one pressure whatever its setpoint. 7 pins (≈3 mL/s) hold the levels.
STAIR_BATCH_FLOW_M3_PER_S = 4.5e-6


#: Twin overrides that take the pin-to-pin spread away: the device file's nominal pin (the
#: reference the routine's model-matching estimates are read against).
NO_SPREAD = {f"spread.{k}": 0.0 for k in ("discharge_coeff_rel_std", "coulomb_friction_rel_std",
                                          "viscous_damping_rel_std", "leakage_rel_std", "opening_delay_rel_std")}


@dataclass
class PinFault:
    """A pin the routine could not identify: which and why."""

    pin: tuple[int, int]
    reason: str


@dataclass
class Calibration:
    """What :func:`calibrate` measured. Per-pin arrays are in pin-id order (``1 + x + cols·y``),
    SI units; each ``*_stderr`` is the standard error of the value beside it."""

    device: str
    rows: int
    cols: int
    taken: str
    device_time_s: float = 0.0
    wall_time_s: float = 0.0
    values: dict[str, list[float]] = field(default_factory=dict)
    stderr: dict[str, list[float]] = field(default_factory=dict)
    row_flow_up_m3_per_s: list[list[float]] = field(default_factory=list)
    row_flow_down_m3_per_s: list[list[float]] = field(default_factory=list)
    row_flow_open_pins: list[int] = field(default_factory=list)
    supply: dict[str, float] = field(default_factory=dict)
    faults: list[PinFault] = field(default_factory=list)
    #: Device time each stage took, s: ``row_flows``, ``park`` (every parking, the first
    #: included), ``columns`` (every column's turn), ``leak_wait`` (what the leak test still
    #: needed after the last column) and ``supply``.
    stage_device_s: dict[str, float] = field(default_factory=dict)
    #: Device time the line runs' measuring needs at the least, s: in each column, the pin
    #: whose runs take longest to cross their speed windows (summed over its runs), summed
    #: over the columns. No schedule of the runs goes under it (not even every row running
    #: its own runs as soon as its pin is done); the rest of the ``columns`` stage takes the
    #: pins to their windows, waits for each batch's slowest pin and runs the other tests.
    window_device_s: float = 0.0
    #: Volume the line runs up drew from the supply, m³ (the pins' summed rise times their
    #: area): with :data:`MAX_BATCH_FLOW_M3_PER_S`, what bounds the runs up of a large array.
    line_runs_volume_m3: float = 0.0

    def feedforward(self) -> dict[str, list[float]]:
        """The calibrated velocity–duty lines as the device file's ``[feedforward]`` arrays."""
        return {key: self.values[key] for key in FEEDFORWARD_KEYS}


#: The per-pin values a calibration holds, each with its ``_stderr`` twin, and their ranges
#: (SI). The controllers read them (crates/clay-core/src/params.rs ``Calibration``).
PIN_KEYS = {
    "sensor_zero_count": (0.0, 4095.0),
    "sensor_top_count": (0.0, 4095.0),
    "up_slope_s_per_m": (0.1, 100.0),
    "up_offset": (0.0, 0.9),
    "down_slope_s_per_m": (0.1, 100.0),
    "down_offset": (0.0, 0.9),
    "supply_discharge_coeff": (0.01, 1.0),
    "sink_discharge_coeff": (0.01, 1.0),
    "opening_delay_s": (0.0, 0.01),
    "coulomb_friction_n": (0.0, 1.0),
    "viscous_damping_n_s_per_m": (0.0, 100.0),
    "leakage_m3_per_pa_s": (0.0, 1e-12),
    "membrane_bulk_modulus_pa": (1e5, 1e9),
}
FEEDFORWARD_KEYS = ("up_slope_s_per_m", "up_offset", "down_slope_s_per_m", "down_offset")
#: The thesis' velocity–duty line (Fig. 3.10, duty % ≈ 0.422·v [mm/s] + 17.93, up and down alike)
#: as ``[feedforward]`` values: what a pin without lines of its own is taken to follow.
THESIS_LINE = {"up_slope_s_per_m": 4.22, "up_offset": 0.1793, "down_slope_s_per_m": 4.22, "down_offset": 0.1793}


# --- sampling ------------------------------------------------------------------------------

def _drive(dev: Device, duties: Iterable[float], open_columns: Iterable[bool]) -> None:
    dev.open_loop(list(map(float, duties)), [bool(c) for c in open_columns])


def _batch_duties(rows: int, batch: npt.ArrayLike, duty: float, others: float = 0.0) -> npt.NDArray[np.float64]:
    """Row duties: ``duty`` on the rows of ``batch``, ``others`` on the rest."""
    return np.where(np.isin(np.arange(rows), batch), duty, others)


def _to_bottom(dev: Device, opened: npt.NDArray[np.bool_], seconds: float = 0.4) -> None:
    """Every row's open pins down to the bottom stop (a run to the sink: every row at once),
    then every row valve shut."""
    _drive(dev, np.full(dev.rows, -0.9), opened)
    _sample(dev, seconds, pins=[])
    _drive(dev, np.zeros(dev.rows), opened)


def _sample(dev: Device, seconds: float, until: Callable[[npt.NDArray[np.float64]], bool] | None = None,
            pins: npt.ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read the sensors every tick for ``seconds`` (or until ``until(heights)`` is true, on
    every pin's heights): times (s), the heights of ``pins`` (indices; default every pin;
    ticks × pins, m) and line pressures (Pa). ``pins=[]`` keeps no heights (a wait)."""
    ticks = max(1, int(round(seconds / dev.period_s)))
    kept = np.arange(dev.pins) if pins is None else np.asarray(pins, dtype=int)
    times, heights, lines = np.empty(ticks), np.empty((ticks, kept.size)), np.empty(ticks)
    watch = _WATCHES.get(id(dev))
    n = 0
    for n in range(ticks):
        dev.run(dev.period_s)
        r = dev.read()
        now = r.heights_m.ravel()
        times[n], lines[n] = r.time_s, r.line_pressure_pa
        heights[n] = now[kept]
        if watch is not None:
            watch.tick(r.time_s, now)
        if until is not None and n % 10 == 9 and until(now):
            break
    return times[:n + 1], heights[:n + 1], lines[:n + 1]


class LeakWatch:
    """The leak test, run beside everything else: every pin parked and sealed drifts with its
    leak while the other columns are calibrated (sealed adapters feel nothing of the row valves
    or the line). Each pin's heights are averaged over 0.1 s blocks while it is watched, in up
    to two segments (before its own column's turn and after it is parked again); the drift is
    the slope common to both, each with its own intercept. Running sums only: no per-tick
    storage, whatever the array's size."""

    BLOCK_S = 0.1
    SEGMENTS = 2

    def __init__(self, pins: int, period_s: float):
        self.block = max(1, int(round(self.BLOCK_S / period_s)))
        self.watching_from = np.full(pins, np.inf)  # device time from which a pin is watched
        self.segment = np.full(pins, -1)
        self.acc_t = np.zeros(pins)
        self.acc_h = np.zeros(pins)
        self.count = 0
        # Per segment and pin: blocks, Σt, Σh, Σt², Σth, Σh² of the block means.
        self.sums = np.zeros((self.SEGMENTS, 6, pins))

    def start(self, pins: npt.ArrayLike, now_s: float) -> None:
        """Watch ``pins`` (indices) from ``LEAK_SKIP_S`` after ``now_s`` (the seal's transient), in
        a new segment."""
        pins = np.asarray(pins)
        self.segment[pins] = np.minimum(self.segment[pins] + 1, self.SEGMENTS - 1)
        self.watching_from[pins] = now_s + LEAK_SKIP_S

    def stop(self, pins: npt.ArrayLike) -> None:
        """Stop watching ``pins`` (their column is about to move)."""
        self.watching_from[np.asarray(pins)] = np.inf

    def tick(self, time_s: float, heights: np.ndarray) -> None:
        """Take one tick's heights (m, every pin) at device time ``time_s`` (s)."""
        self.acc_t += time_s
        self.acc_h += heights
        self.count += 1
        if self.count < self.block:
            return
        t, h = self.acc_t / self.count, self.acc_h / self.count
        watched = (self.watching_from <= time_s - self.BLOCK_S) & (self.segment >= 0)
        for seg in range(self.SEGMENTS):
            on = watched & (self.segment == seg)
            if on.any():
                tt, hh = t[on], h[on]
                self.sums[seg][:, on] += np.vstack([np.ones_like(hh), tt, hh, tt * tt, tt * hh, hh * hh])
        self.acc_t[:] = 0.0
        self.acc_h[:] = 0.0
        self.count = 0

    def drift(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each pin's drift (m/s), its standard error, and the time it was watched (s)."""
        n, st, sh, stt, sth, shh = self.sums.transpose(1, 0, 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            safe = np.maximum(n, 1.0)
            sxx = np.where(n > 1, stt - st * st / safe, 0.0).sum(axis=0)
            sxy = np.where(n > 1, sth - st * sh / safe, 0.0).sum(axis=0)
            syy = np.where(n > 1, shh - sh * sh / safe, 0.0).sum(axis=0)
            slope = sxy / sxx
            dof = n.sum(axis=0) - (n > 1).sum(axis=0) - 1
            resid = np.maximum(syy - slope * sxy, 0.0)
            err = np.sqrt(resid / np.maximum(dof, 1) / sxx)
        watched = n.sum(axis=0) * self.BLOCK_S
        bad = ~(sxx > 0) | (dof < 3)
        return np.where(bad, np.nan, slope), np.where(bad, np.inf, err), watched


#: The leak watch of each device being calibrated (by ``id``): :func:`_sample` feeds it.
_WATCHES: dict[int, LeakWatch] = {}


def _slope(t: np.ndarray, h: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of ``h(t)`` and its standard error (NaN, inf from under 3 points)."""
    if t.size < 3:
        return math.nan, math.inf
    fit = linregress(t, h)
    return float(fit.slope), float(fit.stderr)


def _line_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float, np.ndarray]:
    """``y = a·x + b`` by least squares: ``a``, ``b`` and their 2×2 covariance."""
    design = np.column_stack([x, np.ones_like(x)])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    dof = max(1, x.size - 2)
    resid = y - design @ coef
    sigma2 = float(resid @ resid) / dof
    cov = sigma2 * np.linalg.inv(design.T @ design)
    return float(coef[0]), float(coef[1]), cov


@dataclass
class _Model:
    """The nominal numbers the routine's analysis needs (SI), from the device file."""

    area: float
    top_area: float
    rest_pa: float
    return_pa: float
    orifice_k_per_cd: float
    laminar_pa: float
    supply_pa: float
    sink_pa: float
    holding_pa: float
    stroke: float
    resolution: float
    zero_count: float
    nominal_opening_delay: float
    pwm_period: float

    @classmethod
    def of(cls, params: dict[str, Any]) -> "_Model":
        p, v, s = params["pin"], params["valve"], params["supply"]
        rest = (s["return_pressure_pa"] * p["top_area_m2"] + p["mass_kg"] * p["gravity_m_per_s2"]) / p["bottom_area_m2"]
        return cls(area=p["bottom_area_m2"], top_area=p["top_area_m2"], rest_pa=rest,
                   return_pa=s["return_pressure_pa"],
                   orifice_k_per_cd=v["orifice_area_m2"] * math.sqrt(2.0 / params["fluid"]["density_kg_per_m3"]),
                   laminar_pa=v["laminar_transition_pa"],
                   supply_pa=s["supply_pressure_pa"], sink_pa=s["sink_pressure_pa"],
                   holding_pa=params["supply_line"]["holding_pressure_pa"], stroke=p["stroke_m"],
                   resolution=params["sensor"]["resolution_m"], zero_count=params["sensor"]["zero_count"],
                   nominal_opening_delay=v["opening_delay_s"], pwm_period=1.0 / v["pwm_frequency_hz"])

    def drop_pa(self, flow: npt.NDArray[np.float64], k: float) -> npt.NDArray[np.float64]:
        """Pressure lost across the row valve (gain ``k``) at ``flow`` m³/s into one open pin
        (one open pin takes the valve's flow directly): the orifice law with its laminar
        region, ``q = k·Δp/(Δp² + l²)^¼``, solved for ``Δp``."""
        s = np.abs(np.asarray(flow, dtype=float)) / k
        dp = s * s
        for _ in range(30):
            dp = s * (dp * dp + self.laminar_pa**2) ** 0.25
        return cast(npt.NDArray[np.float64], np.sign(flow) * dp)


# --- the experiments ------------------------------------------------------------------------

def _window(duty: float) -> tuple[float, float]:
    """The stretch of the stroke a run at ``duty`` is timed across, m."""
    return TOE_WINDOW_M if duty <= TOE_MAX_DUTY else SPEED_WINDOW_M


def _speeds(t: npt.NDArray[np.float64], h: npt.NDArray[np.float64], direction: int,
            window: tuple[float, float] = SPEED_WINDOW_M) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s, ≥ 0) of each pin across ``window`` (m), and its standard error; NaN where
    the pin did not cross it."""
    lo, hi = window
    speed, err = np.full(h.shape[1], np.nan), np.full(h.shape[1], np.inf)
    for i in range(h.shape[1]):
        inside = (h[:, i] >= lo) & (h[:, i] <= hi)
        if inside.sum() >= 20 and np.ptp(h[inside, i]) >= 0.6 * (hi - lo):
            s, e = _slope(t[inside], h[inside, i])
            if direction * s > 0:
                speed[i], err[i] = abs(s), e
    return speed, err


def _travel(dev: Device, model: _Model, rows_on: Sequence[int] | npt.NDArray[np.integer[Any]], column: int,
            duty: float, direction: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drive the pins of ``column`` in rows ``rows_on`` across the stroke at ``duty``, each
    row's valve shut as soon as its pin is past the run's end: the run lasts as long as its
    slowest pin, and the faster ones wait at the end instead of running on to the stop (where
    the run back would have to start). Returns the recorded times, the heights of those pins
    and the line's pressure."""
    rows_on = np.asarray(rows_on, dtype=int)
    duties = np.zeros(dev.rows)
    duties[rows_on] = direction * duty
    opened = np.arange(dev.cols) == column
    _drive(dev, duties, opened)
    pins = rows_on * dev.cols + column
    moving = np.ones(pins.size, bool)
    end = model.stroke - 0.003 if direction > 0 else 0.003
    window = _window(duty)
    if duty <= SLOW_RUN_MAX_DUTY:
        end = window[1] + SLOW_RUN_MARGIN_M if direction > 0 else window[0] - SLOW_RUN_MARGIN_M
    # The slowest line duty crosses the stroke in ~1.3 s; a pin in its dead band never does.
    limit = 0.4 + 2.0 * model.stroke / max(0.02, 0.25 * (duty - 0.15))

    start: npt.NDArray[np.float64] | None = None
    ticks = [0]

    def arrived(h: npt.NDArray[np.float64]) -> bool:
        nonlocal start
        hp = h[pins]
        start = hp.copy() if start is None else start
        ticks[0] += 10
        done = moving & ((hp >= end) if direction > 0 else (hp <= end))
        if done.any():
            moving[done] = False
            duties[rows_on[done]] = 0.0
            _drive(dev, duties, opened)
        # Pins that have not moved a millimetre in 0.8 s are in their dead band (a pin just
        # past it can take that long to start: only when none of them has moved).
        stalled = ticks[0] * dev.period_s >= 0.8 and bool(np.all(np.abs(hp - start)[moving] < 1e-3))
        return stalled or not moving.any()

    t, h, line = _sample(dev, min(limit, 4.0), until=arrived, pins=pins)
    _drive(dev, np.zeros(dev.rows), opened)
    return t, h, line


def _row_batches(rows: int, flow_per_row: float, max_flow: float = MAX_BATCH_FLOW_M3_PER_S) -> list[np.ndarray]:
    """Rows in batches whose flow together stays under ``max_flow`` (m³/s)."""
    size = max(1, int(max_flow // max(flow_per_row, 1e-12)))
    return [np.arange(start, min(rows, start + size)) for start in range(0, rows, size)]


def _up_flow(model: _Model, duty: float) -> float:
    """The flow a pin draws from the supply running up at ``duty``, m³/s, as a batch is sized
    on it: the nominal velocity–duty line's speed for a pin faster than nominal (its dead band
    :data:`BATCH_OFFSET_MARGIN` lower, its speed :data:`BATCH_SPEED_MARGIN` times higher),
    at most a pin's full speed."""
    line = THESIS_LINE
    speed = (duty - line["up_offset"] + BATCH_OFFSET_MARGIN) / line["up_slope_s_per_m"] * BATCH_SPEED_MARGIN
    return model.area * min(max(speed, 0.0), FULL_SPEED_M_PER_S)


def _up_batches(rows: int, model: _Model, duty: float) -> list[np.ndarray]:
    """Rows in batches that can run up at ``duty`` together (:func:`_up_flow`). A run down
    draws nothing from the supply (the row valves vent to the sink) and takes every row."""
    return _row_batches(rows, _up_flow(model, duty))


def _line_runs(dev: Device, model: _Model, column: int, out: dict[str, Any] | None,
               zero: npt.NDArray[np.float64] | None, bar: tqdm | None) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """The runs up and down of ``column``'s pins at every line duty, the pins on the bottom
    stop to begin with: each pin's speed and its standard error by direction (±1), duties ×
    rows, in the order of :data:`LINE_DUTIES` then 1.0. With ``out`` (and the pins' ``zero``
    counts) it also takes the sensor's top count on the 0.9 run, the line's pressure under the
    full-open run, the measuring's least time (:attr:`Calibration.window_device_s`) and the
    volume the runs up draw."""
    rows = dev.rows
    everyone = np.arange(rows)
    pins = everyone * dev.cols + column
    opened = np.arange(dev.cols) == column
    duties = [*LINE_DUTIES, 1.0]
    speeds = {d: np.full((len(duties), rows), np.nan) for d in (+1, -1)}
    speed_err = {d: np.full((len(duties), rows), np.inf) for d in (+1, -1)}
    own_window_s = np.zeros(rows)
    volume_m3 = 0.0
    # In the duties' order: the slowest starts from the bottom stop, the others where the run
    # before left them. (Tried and left out: the slowest started below its window too. A pin
    # that cannot start from rest on the stop at that duty then runs at it just past its dead
    # band, and the point bends its line: docs/calibration.md, "At scale".)
    for k, duty in enumerate(duties):
        window = _window(duty)
        for batch in _up_batches(rows, model, duty):
            t, h, line = _travel(dev, model, batch, column, duty, +1)
            speeds[+1][k, batch], speed_err[+1][k, batch] = _speeds(t, h, +1, window)
            own_window_s[batch] += _window_times(speeds[+1][k, batch], window)
            volume_m3 += model.area * float(np.sum(np.maximum(h[-1] - h[0], 0.0)))
            if out is not None and duty == 1.0:
                # The line sags under the batch's full flow: the valve's drop is from what
                # the line measured while the pins crossed the window.
                inside = np.any((h >= SPEED_WINDOW_M[0]) & (h <= SPEED_WINDOW_M[1]), axis=1)
                out["_full_line_pa"][pins[batch]] = line[inside].mean() if inside.any() else model.supply_pa
            if out is not None and zero is not None and duty == 0.9:
                # Held on the top stop: the sensor's span.
                _drive(dev, _batch_duties(rows, batch, 0.9), opened)
                _, ht, _ = _sample(dev, 0.15, pins=pins[batch])
                _drive(dev, np.zeros(rows), opened)
                out["sensor_top_count"][pins[batch]] = zero[batch] + ht[-100:].mean(axis=0) / model.resolution
                out["sensor_top_count_stderr"][pins[batch]] = ht[-100:].std(axis=0) / model.resolution / 10.0
        if bar is not None:
            bar.update(1)
        t, h, _ = _travel(dev, model, everyone, column, duty, -1)
        speeds[-1][k], speed_err[-1][k] = _speeds(t, h, -1, window)
        own_window_s += _window_times(speeds[-1][k], window)
        if bar is not None:
            bar.update(1)
    if out is not None:
        out["_window_s"] += float(own_window_s.max())
        out["_line_runs_m3"] += volume_m3
    return speeds, speed_err


def _window_times(speeds: npt.NDArray[np.float64], window: tuple[float, float]) -> npt.NDArray[np.float64]:
    """How long each pin running at ``speeds`` (m/s) takes across ``window``, s; 0 for a pin
    that did not cross it (NaN)."""
    crossed = np.isfinite(speeds) & (speeds > 0)
    return np.where(crossed, (window[1] - window[0]) / np.where(crossed, speeds, 1.0), 0.0)


#: Which of :data:`LINE_DUTIES` a duty line is fitted on.
_FITTED = np.asarray(LINE_DUTIES) <= LINE_FIT_MAX_DUTY


def _fit_duty_line(speeds: npt.NDArray[np.float64]) -> tuple[tuple[float, float, np.ndarray] | None, int]:
    """A pin's duty line ``|u| = slope·|v| + offset`` fitted on its speeds at :data:`LINE_DUTIES`
    (m/s, NaN where it did not cross): ``(slope, offset, covariance)``, or None with fewer than
    three fitted duties crossed; and how many were."""
    ok = np.isfinite(speeds) & _FITTED
    crossed = int(ok.sum())
    return (_line_fit(speeds[ok], np.asarray(LINE_DUTIES)[ok]) if crossed >= 3 else None), crossed


def _column(dev: Device, model: _Model, column: int, out: dict[str, Any], bar: tqdm | None) -> None:
    """Identify the pins of one column, every row in parallel as far as the supply feeds them:
    a run up draws its rows' flow from the supply, so the rows run up in batches sized on that
    run's flow (:func:`_up_batches`: the slow runs take many rows at once, the fast ones a few);
    the zero and every run down vent to the sink and take every row at once."""
    rows = dev.rows
    everyone = np.arange(rows)
    pins = everyone * dev.cols + column
    opened = np.arange(dev.cols) == column
    # The readings are taken from each pin's zero as the loop holds it now (a calibrated unit's
    # own, moved by any recalibration in use): a count is that zero plus the reading.
    zero = np.asarray(dev._rt.tracking_bands()["sensor_zero_count"]["value"])[pins]
    # Every pin to the bottom: its sensor's zero.
    _drive(dev, np.full(rows, -0.9), opened)
    t, h, _ = _sample(dev, 0.6, pins=pins)
    bottom = h[-150:].mean(axis=0)
    out["sensor_zero_count"][pins] = zero + bottom / model.resolution
    out["sensor_zero_count_stderr"][pins] = h[-150:].std(axis=0) / model.resolution / math.sqrt(150)
    speeds, speed_err = _line_runs(dev, model, column, out, zero, bar)
    _friction_stairs(dev, model, column, out)
    out["_lift_off_s"][pins] = _lift_off(dev, model, column)
    for r in range(rows):
        i = pins[r]
        for direction, name in ((+1, "up"), (-1, "down")):
            fit, crossed = _fit_duty_line(speeds[direction][:len(LINE_DUTIES), r])
            if fit is None:
                out["_faults"].append(PinFault((column, r), f"did not cross its stroke {name} at {crossed} of "
                                                            f"{int(_FITTED.sum())} duties"))
                continue
            a, b, cov = fit
            out[f"{name}_slope_s_per_m"][i], out[f"{name}_offset"][i] = a, b
            out[f"{name}_slope_s_per_m_stderr"][i] = math.sqrt(cov[0, 0])
            out[f"{name}_offset_stderr"][i] = math.sqrt(cov[1, 1])
            out[f"_{name}_full_speed"][i] = speeds[direction][-1, r]


def _friction_stairs(dev: Device, model: _Model, column: int, out: dict[str, Any]) -> None:
    """Lift the column's pins by the line pressure with their row valves held open, the line
    held at a few levels above the holding pressure: at each level every moving pin's speed
    is the slope of its height over the level. :func:`_analyse_friction` fits them. The rows
    rise in batches whose flow the line holds its levels at (:data:`STAIR_BATCH_FLOW_M3_PER_S`); a
    batch's valves are shut once its stairs are done, so the next batch's line levels do not
    reach it. The pins are left where they rose to (the lift-off test after it vents them)."""
    rows = dev.rows
    opened = np.arange(dev.cols) == column
    _to_bottom(dev, opened)
    # Each batch takes the levels upwards from the holding pressure (taken downwards, the line
    # lags each step down and the friction read twice as far off).
    for batch in _row_batches(rows, model.area * STAIR_SPEED_M_PER_S, STAIR_BATCH_FLOW_M3_PER_S):
        pins = np.asarray(batch) * dev.cols + column
        dev.set_supply_pressure(model.holding_pa)
        _sample(dev, 0.3, pins=[])
        _drive(dev, _batch_duties(rows, batch, 1.0), opened)
        for level in range(STAIR_LEVELS):
            dev.set_supply_pressure(model.holding_pa + level * STAIR_STEP_PA)
            _sample(dev, STAIR_SETTLE_S, pins=[])
            t, h, line = _sample(dev, STAIR_HOLD_S, pins=pins)
            p = float(line.mean())
            for j, i in enumerate(pins):
                hp = h[:, j]
                inside = (hp > 0.003) & (hp < model.stroke - 0.003)
                if inside.sum() < 50:
                    continue
                v, err = _slope(t[inside], hp[inside])
                if v > FRICTION_MIN_SPEED_M_PER_S:
                    out["_stairs"][i].append((p, v, err))
            if np.all(h[-1] >= model.stroke - 0.003):
                break
        _drive(dev, np.zeros(rows), opened)
    dev.release_supply()


def _lift_off(dev: Device, model: _Model, column: int) -> np.ndarray:
    """How long each pin of ``column`` takes, from rest on the bottom stop with its chamber
    vented, to rise :data:`LIFT_OFF_M` once its row valve is held open (the mean of
    :data:`LIFT_OFF_REPEATS`): the chamber must fill to the lifting pressure first, through the
    valve, into the open membrane's compliance. The rows lift in batches the supply feeds at
    full flow while the others keep venting. NaN where a pin did not rise. The rows are left
    venting (wherever the pins were before, the first wait takes them down)."""
    rows = dev.rows
    opened = np.arange(dev.cols) == column
    vent = np.full(rows, -1.0)
    times = []
    for _ in range(LIFT_OFF_REPEATS):
        _drive(dev, vent, opened)
        _sample(dev, 0.5, pins=[])
        crossed = np.full(rows, np.nan)
        for batch in _row_batches(rows, model.area * FULL_SPEED_M_PER_S):
            _drive(dev, _batch_duties(rows, batch, 1.0, -1.0), opened)
            start = dev.time
            t, h, _ = _sample(dev, 0.12, pins=np.asarray(batch) * dev.cols + column)
            _drive(dev, vent, opened)
            for j, r in enumerate(batch):
                above = np.flatnonzero(h[:, j] >= LIFT_OFF_M)
                if above.size and above[0] > 0:
                    k = above[0]
                    # Linear between the samples either side of the threshold.
                    f = (LIFT_OFF_M - h[k - 1, j]) / max(h[k, j] - h[k - 1, j], 1e-9)
                    crossed[r] = t[k - 1] + f * (t[k] - t[k - 1]) - start
        times.append(crossed)
    stacked = np.array(times)
    rose = np.isfinite(stacked).any(axis=0)
    mean = np.full(rows, np.nan)
    mean[rose] = np.nanmean(stacked[:, rose], axis=0)
    return mean


def _membranes(dev: Device, model: _Model, out: dict[str, Any], bar: tqdm | None) -> None:
    """Each pin's membrane from its lift-off time: the same lift-off on a twin of the batch's
    pins with their identified values (their spread off), at the nominal membrane and at a
    softer one; the pin's membrane is where its measured time falls between the two, linear in
    the compliance ``1/β``. A model-matching estimate: it holds as far as the rest of the pin's
    model does."""
    from .device import Device
    from ._devices import load_device_text, with_overrides

    text, _ = load_device_text(dev._device_file)
    nominal = dev.params["pin"]["membrane_bulk_modulus_pa"]
    softer = MEMBRANE_PROBE_FACTOR * nominal
    file_cols = dev.params["device"]["cols"]
    for column in range(dev.cols):
        for batch in _row_batches(dev.rows, model.area * FULL_SPEED_M_PER_S):
            pins = np.asarray(batch) * dev.cols + column
            ref = {}
            for beta in (nominal, softer):
                twin = with_overrides(text, {**NO_SPREAD, "pin.membrane_bulk_modulus_pa": beta})
                for j, i in enumerate(pins):
                    # The reference's pin j takes the file's pin with the same index (a twin
                    # smaller than its file has the file's first pins), not the file's (0, j).
                    twin += f"\n[[pin_override]]\npin = [{j % file_cols}, {j // file_cols}]\n" + "".join(
                        f"{key} = {float(out[key][i])!r}\n" for key in
                        ("supply_discharge_coeff", "sink_discharge_coeff", "coulomb_friction_n",
                         "viscous_damping_n_s_per_m", "opening_delay_s") if np.isfinite(out[key][i]))
                probe = Device(_core_simulated(twin, len(batch)), dev.params, 0)
                probe.set_recording(False)
                ref[beta] = _lift_off(probe, model, 0)
            t_nom, t_soft, t_meas = ref[nominal], ref[softer], out["_lift_off_s"][pins]
            slope = (t_soft - t_nom) / (1.0 / softer - 1.0 / nominal)
            compliance = 1.0 / nominal + (t_meas - t_nom) / slope
            ok = np.isfinite(compliance) & (compliance > 0) & (slope > 0)
            out["membrane_bulk_modulus_pa"][pins] = np.where(ok, 1.0 / np.where(ok, compliance, 1.0), np.nan)
            # The lift-off's timing is read to ~1 ms (a tick); the repeats' spread shows more.
            stat = (LIFT_OFF_TIMING_S / np.abs(slope)) / np.where(ok, compliance, 1.0) ** 2
            beta = out["membrane_bulk_modulus_pa"][pins]
            out["membrane_bulk_modulus_pa_stderr"][pins] = np.where(ok, np.hypot(stat, MEMBRANE_MODEL_REL * beta), np.inf)
        if bar is not None:
            bar.update(1)


def _core_simulated(twin_text: str, rows: int) -> _core.DeviceRuntime:
    """A ``rows × 1`` twin of ``twin_text`` (independent pins, each its own valve) with the
    same text for its controllers."""
    from . import _core

    return _core.DeviceRuntime.simulated(twin_text, "calibration reference", rows, 1, 0, None, None)


def _analyse_friction(model: _Model, out: dict[str, Any], pins: Iterable[int]) -> None:
    """``b·v = A1·(p1 − p_lift)`` per pin over its stair levels, with ``p1`` the line's
    pressure less the row valve's and the adapter's drop at the pin's flow (the valve's gain
    as identified, else the nominal one); ``f_c = A1·(p_lift − p_rest)``, ``p_rest`` the
    pressure that holds the (weighed) pin against the return."""
    for i in pins:
        stairs = out["_stairs"][i]
        if len(stairs) < 2:
            out["_faults"].append(PinFault(_coord(i, out["_cols"]), f"lifted at {len(stairs)} of the friction "
                                                                    f"test's pressures (needs 2)"))
            continue
        p, v, err = (np.array(c) for c in zip(*stairs))
        cd = out["supply_discharge_coeff"][i]
        k = (cd if np.isfinite(cd) else out["_nominal_supply_cd"]) * model.orifice_k_per_cd
        p1 = p - model.drop_pa(model.area * v, k)
        # v = a·p1 + c, a = A1/b, c = −A1·p_lift/b.
        a, c, cov = _line_fit(p1, v)
        if a <= 0:
            out["_faults"].append(PinFault(_coord(i, out["_cols"]), "its speed did not rise with the line pressure"))
            continue
        if len(stairs) == 2:
            # No residual left: the speeds' own errors and the line's regulation (~100 Pa).
            dp = p1[1] - p1[0]
            sa2 = (err @ err) / dp**2 + (a * 100.0) ** 2 * 2 / dp**2
            cov = np.array([[sa2, -sa2 * p1.mean()], [-sa2 * p1.mean(), sa2 * p1.mean() ** 2 + err.mean() ** 2]])
        b = model.area / a
        p_lift = -c / a
        grad = np.array([c / a**2, -1.0 / a])
        # Beside the fit's own error, two model terms the residuals cannot show: the line
        # sensor's departure from its calibration line near the holding pressure
        # (LINE_SENSOR_PA) and the valve drop's model (VALVE_DROP_REL of the drop), which
        # grows with the speed and so also tilts the fitted slope.
        drop = p - p1
        var_lift = float(grad @ cov @ grad) + LINE_SENSOR_PA**2 + (VALVE_DROP_REL * drop.mean()) ** 2
        tilt = VALVE_DROP_REL * np.ptp(drop) / max(np.ptp(p1), 1.0)
        var_b = (model.area / a**2) ** 2 * cov[0, 0] + (b * tilt) ** 2
        friction = (p_lift - model.rest_pa) * model.area
        friction_err = math.sqrt(max(var_lift, 0.0)) * model.area
        if friction < -3.0 * friction_err:
            out["_faults"].append(PinFault(_coord(i, out["_cols"]), f"its friction fitted {friction * 1e3:.1f} mN, "
                                                                    f"below zero by more than three standard errors"))
            continue
        out["viscous_damping_n_s_per_m"][i] = b
        out["viscous_damping_n_s_per_m_stderr"][i] = math.sqrt(var_b)
        # A pin of little friction can fit a little below zero: it is zero within its error.
        out["coulomb_friction_n"][i] = max(friction, 0.0)
        out["coulomb_friction_n_stderr"][i] = friction_err


def _coord(pin_index: int, cols: int) -> tuple[int, int]:
    return pin_index % cols, pin_index // cols


def _flow_gains(model: _Model, out: dict[str, Any], pins: Iterable[int]) -> None:
    """Supply and sink flow gains from the speeds with the valve held open: the flow
    ``A1·v`` through ``k·√Δp``, with the chamber's pressure from the pin's identified friction."""
    for i in pins:
        fc = out["coulomb_friction_n"][i]
        b = out["viscous_damping_n_s_per_m"][i]
        fc = fc if np.isfinite(fc) else 0.05
        b = b if np.isfinite(b) else 1.0
        for name, direction in (("supply", +1), ("sink", -1)):
            v = out[f"_{'up' if direction > 0 else 'down'}_full_speed"][i]
            if not np.isfinite(v):
                continue
            q = model.area * v
            p1 = model.rest_pa + direction * (fc + b * v) / model.area
            across = out["_full_line_pa"][i] - p1 if direction > 0 else p1 - model.sink_pa
            if across <= 0:
                continue
            cd = q * (across**2 + model.laminar_pa**2) ** 0.25 / across / model.orifice_k_per_cd
            out[f"{name}_discharge_coeff"][i] = cd
            # The speed is measured to a fraction of a per cent; the chamber's pressure carries
            # the friction's error into Δp.
            dp_err = (out["coulomb_friction_n_stderr"][i] + v * out["viscous_damping_n_s_per_m_stderr"][i]) / model.area
            stat = 0.5 * dp_err / across if np.isfinite(dp_err) else math.inf
            out[f"{name}_discharge_coeff_stderr"][i] = cd * math.hypot(stat, FLOW_GAIN_MODEL_REL)


def _leak_from(watch: LeakWatch, model: _Model, out: dict[str, Any]) -> None:
    """Each pin's leak from its drift while parked and sealed: ``A1·v = −L·(p_rest − p_return)``,
    ``p_rest`` the pressure that holds the (weighed) pin."""
    slope, err, watched = watch.drift()
    head = model.rest_pa - model.return_pa
    out["leakage_m3_per_pa_s"][:] = np.maximum(-slope * model.area / head, 0.0)
    leak = out["leakage_m3_per_pa_s"]
    out["leakage_m3_per_pa_s_stderr"][:] = np.hypot(err * model.area / head, LEAK_MODEL_REL * leak)
    out["_leak_watched_s"] = watched


def _park(dev: Device, model: _Model, columns: Iterable[int], watch: LeakWatch | None = None) -> None:
    """The pins of ``columns`` sealed near mid-stroke, a column at a time: down to the bottom,
    up at half duty for the time that takes a nominal pin to :data:`LEAK_HEIGHT_M`, sealed —
    and watched for the leak from then on. Not a displayed shape, so that no maintenance pass
    moves a pin while its drift is measured."""
    closed = np.zeros(dev.cols, bool)
    rise_s = LEAK_HEIGHT_M / ((0.5 - 0.18) / 4.2)
    for column in columns:
        opened = np.arange(dev.cols) == column
        _to_bottom(dev, opened)
        for batch in _up_batches(dev.rows, model, 0.5):
            _drive(dev, _batch_duties(dev.rows, batch, 0.5), opened)
            _sample(dev, rise_s, pins=[])
            _drive(dev, np.zeros(dev.rows), opened)
        _drive(dev, np.zeros(dev.rows), closed)
        if watch is not None:
            watch.start(np.arange(dev.rows) * dev.cols + column, dev.time)


def _open_counts(cols: int) -> list[int]:
    """How many open pins the row flows are measured with: each count up to 8 columns, then
    the powers of two and the whole row."""
    if cols <= 8:
        return list(range(1, cols + 1))
    return sorted({n for n in (1, 2, 4, 8, 16, 32, 64, 128, 256, 512) if n < cols} | {cols})


def _summed_flows(t: npt.NDArray[np.float64], h: npt.NDArray[np.float64], area: float) -> npt.NDArray[np.float64]:
    """Each row's flow, m³/s, from ``h`` (ticks × rows × its open pins, m): the slope of the
    open pins' summed height over the middle of its change (from :data:`ROW_FLOW_MIDDLE`'s
    first fraction of it to its second), times the piston's area — the valve's flow however it
    splits. Pins that share a valve do not move together: the least loaded takes the flow
    first, the next once it stops, so neither one pin's speed nor a stretch with every pin
    moving measures it. NaN where the sum moved less than a millimetre or the middle is
    shorter than 20 ticks."""
    flows = np.full(h.shape[1], np.nan)
    for r in range(h.shape[1]):
        total = h[:, r].sum(axis=1)
        change = total[-1] - total[0]
        if abs(change) < 1e-3:
            continue
        done = (total - total[0]) / change
        kept = np.flatnonzero((done >= ROW_FLOW_MIDDLE[0]) & (done <= ROW_FLOW_MIDDLE[1]))
        if kept.size >= 20:
            speed, _ = _slope(t[kept], total[kept])
            flows[r] = abs(speed) * area
    return flows


def _row_flows(dev: Device, model: _Model, bar: tqdm | None) -> tuple[list[list[float]], list[list[float]], list[int]]:
    """Each row valve's flow at the duty limit with 1 … N pins open (the first N columns):
    the open pins' summed ``A1·v``. The rows run up in batches the supply feeds at full flow,
    and down (to the sink) all at once."""
    counts = _open_counts(dev.cols)
    up = np.full((dev.rows, len(counts)), np.nan)
    down = np.full((dev.rows, len(counts)), np.nan)
    limit = dev.params["control"]["duty_limit"]
    everyone = np.arange(dev.rows)

    def run(rows_on: np.ndarray, n_open: int, direction: int, opened: np.ndarray,
            distance: npt.NDArray[np.float64]) -> tuple[np.ndarray, np.ndarray]:
        """The rows' flows with their open pins driven at the duty limit (:func:`_summed_flows`)
        until each row's pins moved ``distance`` (m, summed; per row) or stopped; returns the
        flows and how far each row's pins moved."""
        _drive(dev, _batch_duties(dev.rows, rows_on, direction * limit), opened)
        pins = (rows_on[:, None] * dev.cols + np.arange(n_open)[None, :]).ravel()
        start: npt.NDArray[np.float64] | None = None

        def moved(heights: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
            nonlocal start
            total = heights[pins].reshape(len(rows_on), n_open).sum(axis=1)
            start = total if start is None else start
            return cast(npt.NDArray[np.float64], direction * (total - start))

        t, h, _ = _sample(dev, ROW_FLOW_LIMIT_S, pins=pins, until=lambda hh: bool(np.all(moved(hh) >= distance)))
        _drive(dev, np.zeros(dev.rows), opened)
        h = h.reshape(len(t), len(rows_on), n_open)
        return _summed_flows(t, h, model.area), direction * (h[-1].sum(axis=1) - h[0].sum(axis=1))
    for k, n_open in enumerate(counts):
        opened = np.arange(dev.cols) < n_open
        _drive(dev, np.full(dev.rows, -0.9), opened)
        _sample(dev, 0.8 if n_open > 2 else 0.5, pins=[])
        rose = np.zeros(dev.rows)
        # (Short of the top stop with one pin open.)
        rise = min(ROW_FLOW_RISE_M, n_open * (model.stroke - 0.006))
        for batch in _row_batches(dev.rows, model.area * FULL_SPEED_M_PER_S):
            up[batch, k], rose[batch] = run(batch, n_open, +1, opened, np.full(len(batch), rise))
        # Down together (to the sink), each row as far as its pins rose.
        down[:, k], _ = run(everyone, n_open, -1, opened, 0.9 * rose)
        if bar is not None:
            bar.update(1)
    # Every pin back on the bottom stop before the columns are sealed.
    _to_bottom(dev, np.arange(dev.cols) < counts[-1], 0.8)
    _drive(dev, np.zeros(dev.rows), np.zeros(dev.cols, bool))
    return up.tolist(), down.tolist(), counts


def _supply_readings(dev: Device) -> dict[str, float]:
    """The regulator's pressure (the line with its source valve open, nothing drawing) and the
    line sensor's reading with the line vented (a true 0 Pa gauge)."""
    dev.release_supply()
    _drive(dev, np.zeros(dev.rows), np.zeros(dev.cols, bool))
    _, _, line = _sample(dev, 0.5, pins=[])
    regulator = float(line[-300:].mean())
    regulator_err = float(line[-300:].std() / math.sqrt(300))
    vented = math.nan
    try:
        dev.drive_supply(vent=True)
        _, _, line = _sample(dev, 0.6, pins=[])
        vented = float(line[-200:].mean())
    except (RuntimeError, ValueError):
        pass  # a link without bench control of the supply valves: no vented reading
    finally:
        dev.release_supply()
        _sample(dev, 0.5, pins=[])
    return {"regulator_pressure_pa": regulator, "regulator_pressure_pa_stderr": regulator_err,
            "vented_reading_pa": vented}


_NOMINAL_OFFSET: dict[tuple[str, int], float] = {}


def _nominal_up_offset(device: str, model: _Model, rows: int) -> float:
    """The dead band (up line's offset) of the device file's nominal pin (no spread), the
    reference against which a pin's offset gives its delay: measured once per device and
    number of rows, on a column of nominal pins run as a column of the unit is (the same runs
    and batches, so the same sag of the line under them); the median over its rows."""
    key = (device, rows)
    if key in _NOMINAL_OFFSET:
        return _NOMINAL_OFFSET[key]
    from .device import Device

    probe = Device.simulated(rows, 1, device=device, seed=0, twin_overrides=NO_SPREAD)
    probe.set_recording(False)
    _to_bottom(probe, np.ones(1, bool), 0.6)
    speeds = _line_runs(probe, model, 0, None, None, None)[0][+1][:len(LINE_DUTIES)]
    fits = (_fit_duty_line(speeds[:, r])[0] for r in range(rows))
    offsets = [fit[1] for fit in fits if fit is not None]
    offset = float(np.median(offsets)) if offsets else THESIS_LINE["up_offset"]
    _NOMINAL_OFFSET[key] = offset
    return offset


# --- the routine ------------------------------------------------------------------------------

def calibrate(dev: Device, show_progress: bool = False, leak_hold_s: float = LEAK_HOLD_S) -> Calibration:
    """Identify every pin of ``dev`` (a :class:`digital_clay.Device` of any backend) and return
    the :class:`Calibration`; ``leak_hold_s`` is how long every pin is held sealed for the leak
    test (the leak's error falls as its power −1.5). The device is left safe whatever happens
    (every column sealed, the row valves shut, the line on its regulator), Ctrl-C included; a
    pin that cannot be identified is listed in ``faults`` with the reason and keeps the
    nominal values."""
    from .experiments.common import progress

    leak_hold_s = float(leak_hold_s)
    if not 2.0 <= leak_hold_s <= 3600.0:
        raise ValueError(f"leak_hold_s = {leak_hold_s} is not allowed; it must be in [2, 3600] s")
    model = _Model.of(dev.params)
    pins = dev.pins
    out: dict[str, Any] = {"_faults": [], "_cols": dev.cols, "_stairs": [[] for _ in range(pins)],
                           "_nominal_supply_cd": dev.params["valve"]["supply_discharge_coeff"]}
    for key in PIN_KEYS:
        out[key] = np.full(pins, np.nan)
        out[f"{key}_stderr"] = np.full(pins, np.inf)
    out["_up_full_speed"] = np.full(pins, np.nan)
    out["_down_full_speed"] = np.full(pins, np.nan)
    out["_full_line_pa"] = np.full(pins, model.supply_pa)
    out["_lift_off_s"] = np.full(pins, np.nan)
    out["_window_s"] = out["_line_runs_m3"] = 0.0
    start_wall, start_time = _time.perf_counter(), dev.time
    row_flow_counts = len(_open_counts(dev.cols))
    # Steps: each column's runs up and down, each row-flow count, each column's membranes.
    bar = progress(dev.cols * (2 * (len(LINE_DUTIES) + 1) + 1) + row_flow_counts, "calibrate", show_progress)
    try:
        dev.set_recording(False)
        # The row flows move every column; then every pin is parked and sealed, and drifts
        # with its leak while the columns take their turns (each parked again after its own).
        stages = dict.fromkeys(("row_flows", "park", "columns", "leak_wait", "supply"), 0.0)

        def timed(stage: str, step: Callable[[], Any]) -> Any:
            began = dev.time
            try:
                return step()
            finally:
                stages[stage] += dev.time - began

        up, down, open_counts = timed("row_flows", lambda: _row_flows(dev, model, bar))
        watch = _WATCHES[id(dev)] = LeakWatch(pins, dev.period_s)
        timed("park", lambda: _park(dev, model, range(dev.cols), watch))
        for column in range(dev.cols):
            column_pins = np.arange(dev.rows) * dev.cols + column
            watch.stop(column_pins)
            timed("columns", lambda: _column(dev, model, column, out, bar))
            timed("park", lambda: _park(dev, model, [column], watch))
        # Every pin watched for at least ``leak_hold_s`` (the last column's only since the
        # first park), then the supply's own readings (the sealed pins feel nothing of them).
        watched = watch.drift()[2]
        remaining = leak_hold_s - float(np.min(watched))
        if remaining > 0:
            timed("leak_wait", lambda: _sample(dev, remaining + LeakWatch.BLOCK_S, pins=[]))
        supply = timed("supply", lambda: _supply_readings(dev))
        _leak_from(watch, model, out)
        every = np.arange(pins)
        # The friction's chamber pressure needs the valve's gain and the gain's needs the
        # friction: two passes, from the nominal gain.
        for _ in range(2):
            _analyse_friction(model, out, every)
            _flow_gains(model, out, every)
        _delays(model, out, _nominal_up_offset(dev._device_file, model, dev.rows))
        _membranes(dev, model, out, bar)
    finally:
        _WATCHES.pop(id(dev), None)
        _make_safe(dev)
        dev.set_recording(True)
        bar.close()
    # A fault is reported once per pin and cause.
    faults, seen = [], set()
    for f in out["_faults"]:
        if (f.pin, f.reason) not in seen:
            seen.add((f.pin, f.reason))
            faults.append(f)
    return Calibration(device=dev.params["device"]["name"], rows=dev.rows, cols=dev.cols,
                       taken=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                       device_time_s=dev.time - start_time, wall_time_s=_time.perf_counter() - start_wall,
                       values={k: out[k].tolist() for k in PIN_KEYS},
                       stderr={k: out[f"{k}_stderr"].tolist() for k in PIN_KEYS},
                       row_flow_up_m3_per_s=up, row_flow_down_m3_per_s=down,
                       row_flow_open_pins=open_counts, supply=supply, faults=faults, stage_device_s=stages,
                       window_device_s=out["_window_s"], line_runs_volume_m3=out["_line_runs_m3"])


def _delays(model: _Model, out: dict[str, Any], nominal_offset: float) -> None:
    """Each valve's pull-in delay from its dead band's shift against the nominal pin's: a
    later pull-in shortens every pulse's open time by as much."""
    out["opening_delay_s"][:] = np.clip(model.nominal_opening_delay + (out["up_offset"] - nominal_offset) * model.pwm_period,
                                        0.0, model.pwm_period)
    delay = out["opening_delay_s"]
    out["opening_delay_s_stderr"][:] = np.hypot(out["up_offset_stderr"] * model.pwm_period, DELAY_MODEL_REL * delay)


def _make_safe(dev: Device) -> None:
    """Columns sealed, row valves shut, the line back on its regulator."""
    try:
        dev.release_supply()
        dev.open_loop([0.0] * dev.rows, [False] * dev.cols)
        dev.run(dev.period_s)
    except Exception:  # noqa: BLE001 - the device may be the thing that failed; try each step
        pass


# --- the calibrated device file ------------------------------------------------------------------

def _nominal_values(params: dict[str, Any]) -> dict[str, float | list[float]]:
    """Each per-pin key's nominal value in the device file (what an unidentified pin keeps)."""
    p, v, s = params["pin"], params["valve"], params["sensor"]
    ff = params.get("feedforward") or {}
    return {
        "sensor_zero_count": s["zero_count"],
        "sensor_top_count": s["zero_count"] + p["stroke_m"] / s["resolution_m"],
        "supply_discharge_coeff": v["supply_discharge_coeff"],
        "sink_discharge_coeff": v["sink_discharge_coeff"],
        "opening_delay_s": v["opening_delay_s"],
        "coulomb_friction_n": p["coulomb_friction_n"],
        "viscous_damping_n_s_per_m": p["viscous_damping_n_s_per_m"],
        "leakage_m3_per_pa_s": p["leakage_m3_per_pa_s"],
        "membrane_bulk_modulus_pa": p["membrane_bulk_modulus_pa"],
        # The feed-forward's lines fall back to the file's own, else the thesis' line.
        **{key: ff.get(key) or default for key, default in THESIS_LINE.items()},
    }


def calibration_block(cal: Calibration, params: dict[str, Any], source: str) -> str:
    """The TOML text of the ``[calibration]`` table of ``cal`` (values out of their range or
    not identified replaced by the nominal ones, their errors ``inf``)."""
    from .design.device_file import toml_array

    nominal = _nominal_values(params)
    lines = ["[calibration]",
             f'taken = "{cal.taken}"',
             f"routine_version = {ROUTINE_VERSION}",
             f'source = "{_toml_string(source)}"',
             f"rows = {cal.rows}", f"cols = {cal.cols}",
             f"device_time_s = {cal.device_time_s:.6g}", f"wall_time_s = {cal.wall_time_s:.6g}"]
    for key in PIN_KEYS:
        if key in FEEDFORWARD_KEYS:
            continue
        values, errors = clean_values(cal, key, nominal)
        lines.append(f"{key} = {toml_array(values)}")
        lines.append(f"{key}_stderr = {toml_array(errors)}")
    lines.append(f"row_flow_open_pins = [{', '.join(str(n) for n in cal.row_flow_open_pins)}]")
    for name, table in (("row_flow_up_m3_per_s", cal.row_flow_up_m3_per_s),
                        ("row_flow_down_m3_per_s", cal.row_flow_down_m3_per_s)):
        lines.append(f"{name} = {toml_array(np.nan_to_num(np.asarray(table, float)))}")
    lines.append(f"regulator_pressure_pa = {cal.supply.get('regulator_pressure_pa', math.nan):.6g}")
    vented = cal.supply.get("vented_reading_pa", math.nan)
    lines.append(f"line_vented_reading_pa = {vented if math.isfinite(vented) else 0.0:.6g}")
    faulty = sorted({f.pin for f in cal.faults})
    lines.append(f"faulty_pins = [{', '.join(f'[{x}, {y}]' for x, y in faulty)}]")
    lines.append("faults = [" + ", ".join(f'"{_toml_string(f"pin ({f.pin[0]}, {f.pin[1]}): {f.reason}")}"'
                                          for f in cal.faults) + "]")
    return "\n".join(lines)


def clean_values(cal: Calibration, key: str,
                 nominal: dict[str, float | list[float]]) -> tuple[list[float], list[float]]:
    """A per-pin key's values and errors as the file holds them: a value not identified (NaN)
    or outside its range (:data:`PIN_KEYS`) is the nominal one, with an infinite error."""
    lo, hi = PIN_KEYS[key]
    values = np.asarray(cal.values[key], dtype=float)
    errors = np.asarray(cal.stderr[key], dtype=float)
    fallback = np.broadcast_to(np.asarray(nominal[key], dtype=float), values.shape)
    bad = ~np.isfinite(values) | (values < lo) | (values > hi) | np.isnan(errors)
    return np.where(bad, fallback, values).tolist(), np.where(bad, np.inf, errors).tolist()


def _toml_string(text: str) -> str:
    return text.replace("\\", "\\\\").replace('"', '\\"')


def calibrated_text(cal: Calibration, device_text: str, params: dict[str, Any], source: str) -> str:
    """The device file's text with the calibration in it: its ``[feedforward]`` block replaced
    by the calibrated lines and a ``[calibration]`` block (each between its markers; the rest
    of the file, comments included, as it was)."""
    from .design.device_file import begin_marker, end_marker
    from .design.feedforward import block as feedforward_block

    nominal = _nominal_values(params)
    ff: dict[str, Any] = {key: clean_values(cal, key, nominal)[0] for key in FEEDFORWARD_KEYS}
    ff["source"] = f"dclay calibrate, {cal.taken}: velocity-duty lines on the unit ({_toml_string(source)})"
    text = device_text
    for name, body in (("feedforward", feedforward_block(ff)), ("calibration", calibration_block(cal, params, source))):
        marker = begin_marker(name) if name == "feedforward" else \
            "# BEGIN calibration: written by `dclay calibrate`; do not edit by hand"
        block = f"{marker}\n{body.rstrip()}\n{end_marker(name)}\n"
        pattern = re.compile(r"# BEGIN " + re.escape(name) + r":.*?" + re.escape(end_marker(name)) + r"\n?", re.S)
        text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip("\n") + "\n\n" + block
    return text


def write_calibrated(cal: Calibration, device: str, out: str | os.PathLike[str], source: str) -> Path:
    """Write the calibrated device file ``out`` (``device``'s file with the calibration in it),
    atomically: a file of the same name is replaced only once the new one is whole and has
    been read back and validated by the loop's own parser."""
    from . import _core
    from ._devices import load_device, load_device_text

    text, _ = load_device_text(device)
    new = calibrated_text(cal, text, load_device(device), source)
    out = Path(out)
    if out.suffix != ".toml":
        raise ValueError(f"the calibrated device file must end in .toml, got {out}")
    # Refused here, before anything is written, if any value is out of its range.
    _core.parse_device(new, str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(new)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out
