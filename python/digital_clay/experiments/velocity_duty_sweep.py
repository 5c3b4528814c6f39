"""Velocity against duty for every pin, up and down (thesis Appendix A, Fig. 3.10).

Protocol, as on the device: each pin starts at rest near one end of its stroke, one constant
duty drives it across, and its speed is the slope of the *measured* (quantised, noisy)
height over the middle of the stroke. The duty axis is swept in both directions; per pin and
direction the result is a line ``duty% = a1·v[mm/s] + a2`` fitted over the linear region, the
dead band (largest duty that does not move the pin) and the saturation (smallest duty whose
speed leaves the line by more than 10 %).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..device import Device
from .common import linear_fit, out_dir, progress, save_figure, write_metrics

#: Thesis Fig. 3.10, pin (0,0): duty% = 0.422·v[mm/s] + 17.93.
THESIS_SLOPE_PCT_PER_MM_S = 0.422
THESIS_INTERCEPT_PCT = 17.93
#: Measurement window over the stroke, m.
WINDOW_M = (0.010, 0.038)
#: Speeds below this do not count as motion, m/s.
MOVING_M_PER_S = 1e-3
#: Default duty grid, fractions.
DEFAULT_DUTIES = np.round(np.arange(0.10, 0.9751, 0.025), 4)


def measure_speeds(dev: Device, duties, direction: int, bar=None) -> np.ndarray:
    """Speed (m/s, ≥ 0) of every pin of ``dev`` for each duty in ``duties`` (fractions > 0)
    applied with sign ``direction`` (+1 up, −1 down). Returns shape ``(len(duties), pins)``."""
    lo, hi = WINDOW_M
    stroke = dev.params["pin"]["stroke_m"]
    start, end = (0.002, hi) if direction > 0 else (stroke - 0.002, lo)
    speeds = np.zeros((len(duties), dev.pins))
    for k, duty in enumerate(duties):
        dev.reset(start)
        dev.clear_recording()
        dev.open_loop([direction * duty] * dev.rows)
        for elapsed in np.arange(0.25, 8.0, 0.25):
            dev.run(0.25)
            h = dev.read().heights_m.ravel()
            done = h >= end if direction > 0 else h <= end
            if done.all():
                break
            # Pins that have not moved a millimetre in a second are in the dead band.
            if elapsed >= 1.0 and np.all(np.abs(h - start) < 1e-3):
                break
        rec = dev.recording()
        t, heights = rec["time_s"], rec["sensor_height_m"]
        for pin in range(dev.pins):
            h = heights[:, pin]
            inside = (h >= lo) & (h <= hi)
            if inside.sum() >= 50 and np.ptp(h[inside]) >= 2e-3:
                speeds[k, pin] = abs(np.polyfit(t[inside], h[inside], 1)[0])
        if bar is not None:
            bar.update(1)
    dev.open_loop([0.0] * dev.rows)
    return speeds


def analyse(duties, speeds) -> dict:
    """Line, dead band and saturation of one pin in one direction (duties fractions, speeds
    m/s)."""
    pct = np.asarray(duties) * 100
    mm_s = np.asarray(speeds) * 1e3
    moving = mm_s > MOVING_M_PER_S * 1e3
    if moving.sum() < 3:
        return {"moving": False, "dead_band_pct": float(pct.max()), "saturation_pct": None,
                "slope_pct_per_mm_s": None, "intercept_pct": None, "r2": None}
    dead_band = float(pct[~moving & (pct < pct[moving].min())].max()) if (~moving & (pct < pct[moving].min())).any() else None
    linear = moving & (pct <= 85.0)
    slope, intercept, _ = linear_fit(mm_s[linear], pct[linear])
    # Saturation: first duty above the fitted region whose speed leaves the line by > 10 %.
    predicted = (pct - intercept) / slope
    saturated = (pct > 85.0) & moving & (np.abs(mm_s - predicted) > 0.10 * np.abs(predicted))
    saturation = float(pct[saturated].min()) if saturated.any() else None
    linear = moving & ~((pct >= saturation) if saturation is not None else np.zeros_like(moving))
    slope, intercept, r2 = linear_fit(mm_s[linear], pct[linear])
    return {"moving": True, "dead_band_pct": dead_band, "saturation_pct": saturation,
            "slope_pct_per_mm_s": slope, "intercept_pct": intercept, "r2": r2,
            "max_speed_mm_s": float(mm_s.max())}


def _plot_pin(ax, duties, up, down, fit_up, fit_down, title):
    pct = np.asarray(duties) * 100
    ax.plot(pct, up * 1e3, "o", ms=3, color="tab:red", label="up")
    ax.plot(pct, -down * 1e3, "s", ms=3, color="tab:blue", label="down")
    for fit, sign, color in ((fit_up, 1, "tab:red"), (fit_down, -1, "tab:blue")):
        if fit["moving"]:
            top = fit["saturation_pct"] or pct.max()
            x = np.linspace(fit["intercept_pct"], top, 20)
            ax.plot(x, sign * (x - fit["intercept_pct"]) / fit["slope_pct_per_mm_s"], "-", color=color, lw=1)
    db = max(f["dead_band_pct"] or 0 for f in (fit_up, fit_down))
    ax.axvspan(0, db, color="0.85", lw=0)
    sats = [f["saturation_pct"] for f in (fit_up, fit_down) if f["saturation_pct"]]
    if sats:
        ax.axvspan(min(sats), 100, color="#f5d0d0", lw=0)
    ax.set_xlim(0, 100)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def run(out, seed: int = 0, show_progress: bool = True, duties=None, device: str = "gt-5x5") -> dict:
    """Run the sweep on every pin of the 5×5 twin (as 25 independent pins) and write
    ``velocity_duty_pins.png``, ``velocity_duty_pin1.png`` and ``metrics.json``."""
    folder = out_dir(out)
    duties = DEFAULT_DUTIES if duties is None else np.asarray(duties, float)
    probe = Device.simulated(rows=1, cols=1, device=device, seed=seed)
    info = probe.params["device"]
    pins = info["rows"] * info["cols"]
    # Appendix A measured the pins one at a time, each on the full regulator pressure. All of
    # them at once would draw up to ~35 mL/s through the one supply line and pull its pressure
    # down; the source valve opened a hundred times wider keeps the line at the regulator's
    # pressure, so that one pass gives every pin's own line.
    area = probe.params["supply_line"]["source_valve_orifice_area_m2"]
    dev = Device.simulated(rows=pins, cols=1, device=device, seed=seed,
                           twin_overrides={"supply_line.source_valve_orifice_area_m2": 100 * area})
    bar = progress(2 * len(duties), "velocity-duty sweep", show_progress)
    up = measure_speeds(dev, duties, +1, bar)
    down = measure_speeds(dev, duties, -1, bar)
    bar.close()

    per_pin = []
    fig, axes = __import__("matplotlib.pyplot", fromlist=["subplots"]).subplots(
        info["rows"], info["cols"], figsize=(13, 11), sharex=True, sharey=True)
    for pin in range(pins):
        x, y = pin % info["cols"], pin // info["cols"]
        fit_up, fit_down = analyse(duties, up[:, pin]), analyse(duties, down[:, pin])
        per_pin.append({"pin_id": pin + 1, "x": x, "y": y, "up": fit_up, "down": fit_down})
        ax = axes[info["rows"] - 1 - y][x]  # top row of the figure = highest y, as seen from the top-front
        _plot_pin(ax, duties, up[:, pin], down[:, pin], fit_up, fit_down, f"pin {pin + 1} ({x},{y})")
    for ax in axes[-1]:
        ax.set_xlabel("duty [%]", fontsize=7)
    for row in axes:
        row[0].set_ylabel("velocity [mm/s]", fontsize=7)
    fig.suptitle("Velocity against PWM duty, every pin (grey: dead band, red: saturation)")
    save_figure(fig, folder / "velocity_duty_pins.png")

    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    first = per_pin[0]
    _plot_pin(ax, duties, up[:, 0], down[:, 0], first["up"], first["down"], "pin 1 (0,0): twin and thesis Fig. 3.10")
    v = np.linspace(0, 190, 20)
    ax.plot(THESIS_SLOPE_PCT_PER_MM_S * v + THESIS_INTERCEPT_PCT, v, "k--", lw=1, label="thesis fit (up)")
    ax.set_xlabel("duty [%]")
    ax.set_ylabel("velocity [mm/s]")
    ax.legend(fontsize=8)
    save_figure(fig, folder / "velocity_duty_pin1.png")

    def column(direction, key):
        return np.array([p[direction][key] for p in per_pin if p[direction][key] is not None], float)

    summary = {}
    for direction in ("up", "down"):
        summary[direction] = {
            key: {"mean": float(np.mean(column(direction, key))), "min": float(np.min(column(direction, key))),
                  "max": float(np.max(column(direction, key)))}
            for key in ("slope_pct_per_mm_s", "intercept_pct", "dead_band_pct", "r2")
            if column(direction, key).size
        }
        sat = column(direction, "saturation_pct")
        summary[direction]["saturation_pct"] = (
            {"mean": float(sat.mean()), "min": float(sat.min()), "max": float(sat.max())} if sat.size else None)
    metrics = {
        "experiment": "velocity-duty-sweep",
        "device": info["name"],
        "seed": seed,
        "duties_pct": duties * 100,
        "speed_up_mm_s": up.T * 1e3,
        "speed_down_mm_s": down.T * 1e3,
        "thesis_pin1": {"slope_pct_per_mm_s": THESIS_SLOPE_PCT_PER_MM_S, "intercept_pct": THESIS_INTERCEPT_PCT},
        "pins": per_pin,
        "summary": summary,
    }
    write_metrics(folder, metrics)
    return metrics
