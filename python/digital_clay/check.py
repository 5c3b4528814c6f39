"""The device check (``dclay check``, :meth:`digital_clay.Device.check`): a few seconds that say
whether every pin can be trusted, run before a session on hardware.

Like the calibration it drives the device only as a controller can (row duties, column
valves, the sensors), so it runs the same on the twin and behind the serial link. One column
at a time, every row in parallel (in batches the supply can feed), each pin is driven to its
bottom stop, up at :data:`TEST_DUTY` and down again; then every pin is held sealed for
:data:`LEAK_HOLD_S` and its drift fitted. A pin fails when

* its sensor gives no reading, reads at a rail (the link reports it), or is **stuck** (not one
  count changed over the whole check, while a live sensor's noise moves it on every pin);
* it does **not move** both ways by :data:`MOVE_MIN_M` — if every pin of a row (or of a column)
  fails so while other pins move, the fault is named as that row's (or column's) valve;
* it moves at less than :data:`SPEED_RATIO_RANGE`'s lower end of the speed its velocity–duty
  line predicts at the test duty, or faster than its upper end (a weak or leaking valve);
* its sealed drift is faster than :func:`leak_limit_m_per_s`, or than :data:`LEAK_SIGMAS`
  standard errors of the drift's fit where the sensor's noise allows no finer (a leak).

Failed pins are disabled (:meth:`digital_clay.Device.disable_pin`) unless asked not to: the
displays leave them out, the hot area and the haptic modes ignore them, and the state and the
telemetry list them with the reason.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from .device import Device

#: Duty of the up and down runs (signed fraction): well past the dead band, well under the
#: row valves' saturation, so a pin's speed there follows its line.
TEST_DUTY = 0.6
#: Duty and time that take any pin to its bottom stop from anywhere in its stroke, s.
BOTTOM_DUTY, BOTTOM_S = 0.8, 0.45
#: Length of the up run and of the down run, s.
UP_S, DOWN_S = 0.2, 0.08
#: Start of the window over which a run's speed is fitted, s (the valve's pull-in and the
#: pin's start are over by then).
SPEED_SKIP_S = 0.04
#: How often the heights are sampled, s (a speed over 40 ms needs no finer; on a serial link
#: each sample is a round trip).
SAMPLE_S = 0.004
#: Travel a pin must make both ways, m: four sensor counts (a nominal pin makes ≈15 mm up and
#: ≈5 mm down, one whose flows are 20 % low ≈8 and ≈3 mm; a pin that does not move, noise only).
MOVE_MIN_M = 0.001
#: Measured over predicted speed outside which a pin's valve is out of bounds. Wide: a unit whose
#: flows are 20 % low and valves 20 % late runs at ≈55 % of the nominal line before it is
#: calibrated (after, its own lines predict it within ≈15 %); a valve outside is failing.
SPEED_RATIO_RANGE = (0.35, 2.5)
#: How long every pin is held sealed for the drift fit, s, and how long after sealing the fit
#: starts (the chamber's pressure settles first).
LEAK_HOLD_S, LEAK_SETTLE_S = 1.5, 0.2
#: A sealed pin may drift this many times its model's leak before it is said to leak, and never
#: less than this many standard errors of its drift's fit.
LEAK_FACTOR, LEAK_SIGMAS = 20.0, 5.0


@dataclass
class PinCheck:
    """One pin's check: what was measured (SI) and why it failed (empty when it passed)."""

    pin: tuple[int, int]
    rise_m: float
    fall_m: float
    up_speed_ratio: float
    down_speed_ratio: float
    drift_m_per_s: float
    leak_limit_m_per_s: float
    reasons: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the pin passed."""
        return not self.reasons


@dataclass
class CheckReport:
    """What :func:`check` found: every pin's :class:`PinCheck`, how long it took, and which pins
    it disabled."""

    device: str
    rows: int
    cols: int
    pins: list[PinCheck]
    device_time_s: float
    wall_time_s: float
    disabled: list[tuple[int, int]] = field(default_factory=list)

    @property
    def failed(self) -> list[PinCheck]:
        """The pins that failed."""
        return [p for p in self.pins if not p.ok]

    @property
    def ok(self) -> bool:
        """Whether every pin passed."""
        return not self.failed

    def as_dict(self) -> dict[str, Any]:
        """The report as JSON-ready data (mm and mm/s are not used: SI throughout)."""
        return {"device": self.device, "rows": self.rows, "cols": self.cols, "ok": self.ok,
                "device_time_s": self.device_time_s, "wall_time_s": self.wall_time_s,
                "disabled": [list(p) for p in self.disabled],
                "pins": [{"pin": list(p.pin), "ok": p.ok, "reasons": p.reasons, "rise_m": p.rise_m,
                          "fall_m": p.fall_m, "up_speed_ratio": p.up_speed_ratio,
                          "down_speed_ratio": p.down_speed_ratio, "drift_m_per_s": p.drift_m_per_s,
                          "leak_limit_m_per_s": p.leak_limit_m_per_s} for p in self.pins]}

    def table(self) -> str:
        """A table of every pin, for a terminal (mm, mm/s and µm/s, labelled)."""
        lines = [f"{'pin':>8} {'rise mm':>8} {'fall mm':>8} {'up speed':>9} {'down speed':>11} "
                 f"{'drift µm/s':>11} {'limit µm/s':>11}  result"]
        for p in self.pins:
            lines.append(f"{str(p.pin):>8} {p.rise_m * 1e3:8.1f} {p.fall_m * 1e3:8.1f} {p.up_speed_ratio:8.0%} "
                         f"{p.down_speed_ratio:10.0%} {p.drift_m_per_s * 1e6:11.1f} "
                         f"{p.leak_limit_m_per_s * 1e6:11.1f}  {'; '.join(p.reasons) or 'ok'}")
        lines.append("(up and down speed: the speed measured, in % of what the pin's velocity–duty line gives at "
                     "the check's duty)")
        return "\n".join(lines)


def _lines(dev: Device) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each pin's velocity–duty line (up slope s/m, up offset, down slope, down offset) as the
    controllers have it: the device file's ``[feedforward]``, else the thesis' line."""
    from .calibrate import FEEDFORWARD_KEYS, THESIS_LINE

    ff = dev.params.get("feedforward") or {}
    pins = dev.pins

    def per_pin(key: str) -> np.ndarray:
        values = np.asarray(ff.get(key, []), dtype=float)
        return values[:pins] if values.size >= pins else np.full(pins, THESIS_LINE[key])

    up_slope, up_offset, down_slope, down_offset = (per_pin(key) for key in FEEDFORWARD_KEYS)
    return up_slope, up_offset, down_slope, down_offset


def leak_limit_m_per_s(dev: Device) -> np.ndarray:
    """Each pin's largest sealed drift, m/s: :data:`LEAK_FACTOR` times what its leak (the
    calibrated one where there is one, else the device file's) gives across the piston at
    rest, ``L·(p_rest − p_return)/A1``."""
    from .calibrate import _Model

    model = _Model.of(dev.params)
    leak = np.full(dev.pins, float(dev.params["pin"]["leakage_m3_per_pa_s"]))
    calibrated = (dev.params.get("calibration") or {}).get("leakage_m3_per_pa_s")
    if calibrated is not None and len(calibrated) == dev.pins:
        leak = np.where(np.isfinite(calibrated), np.asarray(calibrated, dtype=float), leak)
    limit: np.ndarray = LEAK_FACTOR * leak * (model.rest_pa - model.return_pa) / model.area
    return limit


def _record(dev: Device, seconds: float, out: list[np.ndarray], times: list[float]) -> None:
    """Run ``seconds`` of device time, keeping the heights (m) every :data:`SAMPLE_S`."""
    step = max(dev.period_s, SAMPLE_S)
    for _ in range(max(1, int(round(seconds / step)))):
        dev.run(step)
        r = dev.read()
        out.append(r.heights_m.ravel().copy())
        times.append(r.time_s)


def _speed(t: np.ndarray, h: np.ndarray) -> float:
    """The mean speed (m/s) of a run after its start, from a straight-line fit."""
    keep = t >= t[0] + SPEED_SKIP_S
    if keep.sum() < 5:
        return float("nan")
    return float(np.polyfit(t[keep] - t[keep][0], h[keep], 1)[0])


def _batches(dev: Device) -> list[np.ndarray]:
    """Rows in batches whose flow at the bottom run's duty the supply can feed together (as
    the calibration batches them)."""
    from .calibrate import _row_batches

    up_slope = float(np.median(_lines(dev)[0]))
    return _row_batches(dev.rows, dev.params["pin"]["bottom_area_m2"] * BOTTOM_DUTY / up_slope)


def check(dev: Device, disable: bool = True, show_progress: bool = False) -> CheckReport:
    """Check every pin of ``dev`` (any backend; the module's docstring says how) and, with
    ``disable``, take the pins that fail out of service and put those that pass back in. The
    device is left safe (columns sealed, row valves shut) whatever happens, Ctrl-C included."""
    from .calibrate import _make_safe
    from .experiments.common import progress

    rows, cols, pins = dev.rows, dev.cols, dev.pins
    up_slope, up_offset, down_slope, down_offset = _lines(dev)
    rise, fall = np.full(pins, np.nan), np.full(pins, np.nan)
    up_ratio, down_ratio = np.full(pins, np.nan), np.full(pins, np.nan)
    heights: list[np.ndarray] = []
    times: list[float] = []
    start_wall, start_time = _time.perf_counter(), dev.time
    batches = _batches(dev)
    bar = progress(cols * len(batches) + 1, "check", show_progress)
    try:
        dev.set_recording(False)
        for column in range(cols):
            opened = [c == column for c in range(cols)]
            for batch in batches:
                on = np.isin(np.arange(rows), batch)
                col_pins = batch * cols + column

                def run(duty: float, seconds: float) -> tuple[np.ndarray, np.ndarray]:
                    first = len(heights)
                    dev.open_loop(np.where(on, duty, 0.0).tolist(), opened)
                    _record(dev, seconds, heights, times)
                    return np.asarray(times[first:]), np.asarray(heights[first:])[:, col_pins]

                _, h_bottom = run(-BOTTOM_DUTY, BOTTOM_S)
                t_up, h_up = run(TEST_DUTY, UP_S)
                t_down, h_down = run(-TEST_DUTY, DOWN_S)
                bottom = h_bottom[-8:].mean(axis=0)
                top = h_up[-3:].mean(axis=0)
                rise[col_pins] = top - bottom
                fall[col_pins] = top - h_down[-3:].mean(axis=0)
                predicted_up = (TEST_DUTY - up_offset[col_pins]) / up_slope[col_pins]
                predicted_down = (TEST_DUTY - down_offset[col_pins]) / down_slope[col_pins]
                up_ratio[col_pins] = [_speed(t_up, h_up[:, k]) for k in range(len(col_pins))] / predicted_up
                down_ratio[col_pins] = [-_speed(t_down, h_down[:, k]) for k in range(len(col_pins))] / predicted_down
                bar.update()
            dev.open_loop([0.0] * rows, [False] * cols)
        first = len(heights)
        _record(dev, LEAK_SETTLE_S + LEAK_HOLD_S, heights, times)
        t_hold = np.asarray(times[first:])
        h_hold = np.asarray(heights[first:])
        keep = t_hold >= t_hold[0] + LEAK_SETTLE_S
        (drift, _), residuals, *_ = np.polyfit(t_hold[keep] - t_hold[keep][0], h_hold[keep], 1, full=True)
        # The fit's standard error: the sensor's noise alone makes a drift of this order.
        n, spread = int(keep.sum()), float(np.std(t_hold[keep]))
        drift_stderr = np.sqrt(residuals / max(n - 2, 1)) / (np.sqrt(n) * max(spread, 1e-12))
        bar.update()
    finally:
        _make_safe(dev)
        dev.set_recording(True)
        bar.close()
    every = np.asarray(heights)
    # A drift the noise could make is no leak: the limit is never under LEAK_SIGMAS errors.
    limit = np.maximum(leak_limit_m_per_s(dev), LEAK_SIGMAS * drift_stderr)
    railed = _railed_pins(dev)
    results = []
    for i in range(pins):
        reasons = []
        series = every[:, i]
        moved = rise[i] >= MOVE_MIN_M and fall[i] >= MOVE_MIN_M
        if not np.all(np.isfinite(series)):
            reasons.append("its sensor gives no reading")
        elif i in railed:
            reasons.append("its sensor reads at a rail")
        elif np.ptp(series) == 0.0:
            reasons.append("its sensor is stuck: not one count changed while the pin was driven")
        elif not moved:
            reasons.append(f"it does not move both ways (up {rise[i] * 1e3:.1f} mm, down {fall[i] * 1e3:.1f} mm; "
                           f"at least {MOVE_MIN_M * 1e3:.0f} mm each way expected)")
        else:
            lo, hi = SPEED_RATIO_RANGE
            for way, ratio in (("up", up_ratio[i]), ("down", down_ratio[i])):
                if not lo <= ratio <= hi:
                    reasons.append(f"it moves {way} at {ratio:.0%} of the speed its line predicts "
                                   f"(allowed {lo:.0%}–{hi:.0%}): its valve is out of bounds")
            if abs(drift[i]) > limit[i]:
                reasons.append(f"it leaks: sealed, it drifts {drift[i] * 1e6:.1f} µm/s "
                               f"(at most {limit[i] * 1e6:.1f} µm/s allowed)")
        results.append(reasons)
    _name_valves(results, rise, fall, rows, cols)
    report = CheckReport(device=dev.params["device"]["name"], rows=rows, cols=cols,
                         pins=[PinCheck(pin=(i % cols, i // cols), rise_m=float(rise[i]), fall_m=float(fall[i]),
                                        up_speed_ratio=float(up_ratio[i]), down_speed_ratio=float(down_ratio[i]),
                                        drift_m_per_s=float(drift[i]), leak_limit_m_per_s=float(limit[i]),
                                        reasons=results[i]) for i in range(pins)],
                         device_time_s=dev.time - start_time, wall_time_s=_time.perf_counter() - start_wall)
    if disable:
        for p in report.pins:
            if p.ok:
                dev.enable_pin(p.pin)
            else:
                dev.disable_pin(p.pin, "; ".join(p.reasons))
                report.disabled.append(p.pin)
    return report


def _railed_pins(dev: Device) -> set[int]:
    """Pins the serial link reported at a sensor rail (none on the twin)."""
    health = dev.link_health()
    if not health:
        return set()
    return {pin for f in health["faults"] if (pin := f["pin"]) is not None and "rail" in str(f["fault"])}


def _name_valves(results: list[list[str]], rise: npt.NDArray[np.float64], fall: npt.NDArray[np.float64],
                 rows: int, cols: int) -> None:
    """Pins that do not move, named by their valve where a whole row (or column) of them does
    not while other pins move: a row valve drives its row, a column valve opens its column."""
    still = ~((rise >= MOVE_MIN_M) & (fall >= MOVE_MIN_M))
    grid = still.reshape(rows, cols)
    if grid.all():
        return
    for r in range(rows):
        if cols > 1 and grid[r].all():
            for c in range(cols):
                if results[r * cols + c] and "does not move" in results[r * cols + c][0]:
                    results[r * cols + c] = [f"row valve {r} does not open: no pin of row {r} moves"]
    for c in range(cols):
        if rows > 1 and grid[:, c].all():
            for r in range(rows):
                if results[r * cols + c] and "does not move" in results[r * cols + c][0]:
                    results[r * cols + c] = [f"column valve {c} does not open: no pin of column {c} moves"]
