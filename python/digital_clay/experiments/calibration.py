"""The twin's calibration against what the device measurably did (docs/calibration.md).

Each row measures one behaviour on the twin with the thesis' protocol and sets it beside the
thesis value, with the tolerance the twin must meet. ``dclay run calibration`` writes the table
(``calibration.md``), a Bode plot (``bandwidth.png``) and ``metrics.json``; the test suite
asserts every row.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import matplotlib.pyplot as plt
import numpy as np

from ..device import Device
from . import velocity_duty_sweep
from .common import PSI, linear_fit, out_dir, progress, save_figure, write_metrics

#: Table 4.1: frequency (Hz), duty amplitude (%), velocity magnitude (mm/s).
TABLE_4_1 = np.array([
    (0.62, 30, 271.7), (0.77, 30, 262.0), (0.96, 40, 362.4), (1.28, 40, 332.6), (1.95, 40, 338.9),
    (3.85, 40, 303.8), (7.69, 40, 263.1), (10.20, 40, 193.9), (14.71, 40, 169.8), (18.87, 40, 142.3),
    (20.00, 40, 121.6), (23.26, 40, 113.8), (35.71, 40, 102.5),
])
#: Table 5.1: duty (%), average dynamic force (N) against a stop 10 mm up.
TABLE_5_1 = np.array([(20, 0.48), (30, 0.91), (40, 1.41), (50, 1.55), (60, 2.04), (70, 2.39), (80, 2.53),
                      (90, 3.03)])


@dataclass
class Row:
    """One behaviour: the twin's value, the thesis', and whether the twin is within tolerance."""

    behaviour: str
    twin: float
    thesis: str
    tolerance: str
    ok: bool
    unit: str


def _db(magnitude, reference):
    return 20 * np.log10(np.asarray(magnitude) / reference)


def frequency_response(device: str, seed: int, freqs_hz, amplitude: float = 0.4, bar=None) -> np.ndarray:
    """Table 4.1 protocol: a sine duty of ``amplitude`` around zero on a pin at mid-stroke;
    returns the velocity magnitude (m/s) of the fundamental at each frequency."""
    mags = []
    for f in freqs_hz:
        dev = Device.simulated(rows=1, cols=1, device=device, seed=seed)
        dev.reset(0.024)
        per_period = 1.0 / (f * dev.period_s)
        periods = 4 if f < 2 else 10
        ticks = int(round(per_period * (periods + 1)))
        t = np.arange(ticks) * dev.period_s
        dev.play(amplitude * np.sin(2 * np.pi * f * t))
        rec = dev.recording()
        keep = rec["time_s"] >= 1.0 / f  # drop the first period (transient)
        tt, v = rec["time_s"][keep], rec["velocity_m_per_s"][keep, 0]
        n = int(np.floor((tt[-1] - tt[0]) * f)) or 1
        whole = tt < tt[0] + n / f
        mags.append(2 * abs(np.mean(v[whole] * np.exp(-2j * np.pi * f * tt[whole]))))
        if bar is not None:
            bar.update(1)
    return np.array(mags)


def bandwidth_hz(freqs, mags) -> float:
    """First frequency where the magnitude falls 3 dB below the lowest-frequency value
    (log-frequency interpolation)."""
    db = _db(mags, mags[0])
    below = np.nonzero(db <= -3.0)[0]
    if below.size == 0:
        return float("nan")
    k = below[0]
    f0, f1, d0, d1 = np.log10(freqs[k - 1]), np.log10(freqs[k]), db[k - 1], db[k]
    return float(10 ** (f0 + (-3.0 - d0) * (f1 - f0) / (d1 - d0)))


def impact_forces(device: str, seed: int, duties_pct, window_s: float = 0.1, bar=None) -> np.ndarray:
    """Fig. 5.2 / Table 5.1 protocol: pin from rest at 0 driven at each duty into a rigid stop
    10 mm up; returns the peak contact force (N) within ``window_s`` of first contact."""
    peaks = []
    for duty in duties_pct:
        dev = Device.simulated(rows=1, cols=1, device=device, seed=seed)
        dev.set_environment(pin=(0, 0), kind="stop", height=0.010)
        dev.open_loop([duty / 100])
        dev.run(3.0)
        rec = dev.recording()
        force = rec["contact_force_n"][:, 0]
        first = int(np.argmax(force > 0))
        peaks.append(force[first:first + int(round(window_s / dev.period_s))].max() if force.max() > 0 else 0.0)
        if bar is not None:
            bar.update(1)
    return np.array(peaks)


def static_force(device: str, seed: int, duty: float = 0.5, seconds: float = 3.0) -> dict:
    """Fig. 5.4–5.5: pin held against a stop 10 mm up at constant duty until the pressure has
    built up; returns the gross pressure force p1·A1 and the net force on the stop, N."""
    dev = Device.simulated(rows=1, cols=1, device=device, seed=seed)
    dev.set_environment(pin=(0, 0), kind="stop", height=0.010)
    dev.open_loop([duty])
    dev.run(seconds)
    truth = dev.truth()
    area = dev.params["pin"]["bottom_area_m2"]
    return {"gross_n": float(truth.p1_pa[0, 0] * area), "net_n": float(truth.contact_force_n[0, 0]),
            "p1_psi": float(truth.p1_pa[0, 0] / PSI)}


def threshold_pressures(device: str, seed: int, duty: float = 0.2) -> dict:
    """Bottom pressure (psi) at which a resting pin starts to rise when slowly filled, and at
    which it starts to sink when slowly drained (10 psi return on the top)."""
    out = {}
    for name, start, sign in (("lift_off_psi", 0.005, +1), ("sink_psi", 0.024, -1)):
        dev = Device.simulated(rows=1, cols=1, device=device, seed=seed)
        dev.reset(start)
        dev.open_loop([sign * duty])
        dev.run(1.5)
        rec = dev.recording()
        v = rec["velocity_m_per_s"][:, 0]
        k = int(np.argmax(sign * v > 1e-3))
        out[name] = float(rec["p1_pa"][k, 0] / PSI) if sign * v[k] > 1e-3 else float("nan")
    return out


def supply_line_behaviour(device: str, seed: int) -> dict:
    """The supply line's calibrated behaviours: the line sensor's transfer (its counts read
    back at 0 and 25 psi), a flow-valve pair's full flow, the ripple of the flow valves at 50 %
    without and with the damper, and the thesis' law on a 15 psi step."""
    from . import ch6

    dev = Device.simulated(rows=1, cols=1, device=device, seed=seed)
    line = dev.params["supply_line"]
    # Appendix B, as the device file carries it: the line sensor's output (V, average of five
    # readings) at each pressure; its least-squares line against the file's calibration.
    table_psi = np.asarray(line["sensor_table_pa"]) / PSI
    fit_slope, fit_offset = np.polyfit(table_psi, np.asarray(line["sensor_table_v"]), 1)
    # The line sensor's counts, converted back with the calibration, read the regulator.
    dev.run(0.2)
    read_back = float(np.mean(dev.recording()["line_pressure_pa"][-100:]))
    study = ch6.flow_duty(seed)
    ripple = ch6.ripple(seed)
    step = ch6.run_step("thesis", 15.0, seed, device=device)
    return {"sensor_offset_v": line["sensor_offset_v"], "fit_offset_v": float(fit_offset),
            "sensor_slope_v_per_psi": line["sensor_slope_v_per_pa"] * PSI, "fit_slope_v_per_psi": float(fit_slope),
            "read_back_psi": read_back / PSI, "regulator_psi": dev.params["supply"]["supply_pressure_pa"] / PSI,
            "flow_ml_s": study["inlet"]["max_flow_ml_s"],
            "ripple_no_damper_psi": ripple["without damper"]["true_ripple_psi"],
            "ripple_damper_psi": ripple["with damper"]["true_ripple_psi"],
            "thesis_rise_s": step["rise_s"], "thesis_settle_s": step["settle_5pct_s"]}


def run(out, seed: int = 0, show_progress: bool = True, device: str = "gt-5x5") -> dict:
    """Measure every row of the calibration table; write ``calibration.md``, ``bandwidth.png``
    and ``metrics.json``."""
    folder = out_dir(out)
    freqs = TABLE_4_1[:, 0]
    duties = velocity_duty_sweep.DEFAULT_DUTIES
    bar = progress(2 * len(duties) + len(freqs) + len(TABLE_5_1) + 3, "calibration", show_progress)

    dev = Device.simulated(rows=1, cols=1, device=device, seed=seed)
    stroke = dev.params["pin"]["stroke_m"]
    up = velocity_duty_sweep.measure_speeds(dev, duties, +1, bar)[:, 0]
    down = velocity_duty_sweep.measure_speeds(dev, duties, -1, bar)[:, 0]
    fit_up, fit_down = velocity_duty_sweep.analyse(duties, up), velocity_duty_sweep.analyse(duties, down)
    # The resolution the sensor shows: the smallest step between distinct readings.
    dev.reset(0.0)
    dev.play(np.full(400, 0.5))
    levels = np.unique(np.round(dev.recording()["sensor_height_m"][:, 0], 9))
    resolution = float(np.min(np.diff(levels)))

    mags = frequency_response(device, seed, freqs, bar=bar)
    bandwidth = bandwidth_hz(freqs, mags)
    forces = impact_forces(device, seed, TABLE_5_1[:, 0], bar=bar)
    slope_f, intercept_f, r2_f = linear_fit(TABLE_5_1[:, 0], forces)
    static = static_force(device, seed)
    bar.update(1)
    thresholds = threshold_pressures(device, seed)
    bar.update(2)
    line = supply_line_behaviour(device, seed)
    bar.close()

    symmetry = fit_down["slope_pct_per_mm_s"] / fit_up["slope_pct_per_mm_s"]
    rows = [
        Row("stroke", stroke * 1e3, "≈48", "47–49", 47 <= stroke * 1e3 <= 49, "mm"),
        Row("sensor resolution", resolution * 1e3, "0.25", "0.24–0.26", 0.24 <= resolution * 1e3 <= 0.26, "mm"),
        Row("velocity–duty slope (up, pin 1)", fit_up["slope_pct_per_mm_s"], "0.422 (Fig. 3.10)", "±10 %",
            abs(fit_up["slope_pct_per_mm_s"] / 0.422 - 1) <= 0.10, "%/(mm/s)"),
        Row("velocity–duty intercept (up, pin 1)", fit_up["intercept_pct"], "17.93 (Fig. 3.10)", "±3 points",
            abs(fit_up["intercept_pct"] - 17.93) <= 3, "%"),
        Row("velocity–duty linearity r²", fit_up["r2"], "0.983", "≥ 0.98", fit_up["r2"] >= 0.98, ""),
        Row("down/up slope ratio", symmetry, "≈1 (symmetric, 3.4)", "0.9–1.1", 0.9 <= symmetry <= 1.1, ""),
        Row("dead band (largest duty that does not move)", fit_up["dead_band_pct"] or float("nan"), "≈10–20",
            "10–20", 10 <= (fit_up["dead_band_pct"] or 0) <= 20, "%"),
        Row("saturation (speed leaves the line by >10 %)", fit_up["saturation_pct"] or float("nan"), "≈90–95",
            "88–97", 88 <= (fit_up["saturation_pct"] or 0) <= 97, "%"),
        Row("velocity bandwidth (−3 dB, 40 % sine duty)", bandwidth, "≈8 (Table 4.1)", "6–10",
            6 <= bandwidth <= 10, "Hz"),
        Row("static force on a stop, p1·A1 (50 % duty, 3 s)", static["gross_n"], "≈1.3–1.4 (Fig. 5.5)",
            "1.25–1.45", 1.25 <= static["gross_n"] <= 1.45, "N"),
        Row("impact force on a stop 10 mm up, 90 % duty", forces[-1], "3.03 (Table 5.1)", "2.4–3.6",
            2.4 <= forces[-1] <= 3.6, "N"),
        Row("impact force on a stop 10 mm up, 20 % duty", forces[0], "0.48 (Table 5.1)", "0.1–0.8",
            0.1 <= forces[0] <= 0.8, "N"),
        Row("impact force linearity in duty r²", r2_f, "≈0.98 (Fig. 5.3)", "≥ 0.9", r2_f >= 0.9, ""),
        Row("lift-off pressure (10 psi return)", thresholds["lift_off_psi"], "≈12 (7.2.2)", "11–13",
            11 <= thresholds["lift_off_psi"] <= 13, "psi"),
        Row("line sensor offset (device file)", line["sensor_offset_v"],
            f"{line['fit_offset_v']:.4f} (Appendix B fit)", "±1 mV",
            abs(line["sensor_offset_v"] - line["fit_offset_v"]) <= 1e-3, "V"),
        Row("line sensor slope (device file)", line["sensor_slope_v_per_psi"],
            f"{line['fit_slope_v_per_psi']:.5f} (Appendix B fit)", "±0.5 %",
            abs(line["sensor_slope_v_per_psi"] / line["fit_slope_v_per_psi"] - 1) <= 0.005, "V/psi"),
        Row("line sensor reads the regulator back (fit vs table)", line["read_back_psi"],
            f"{line['regulator_psi']:.1f}", "±0.3 psi", abs(line["read_back_psi"] - line["regulator_psi"]) <= 0.3, "psi"),
        Row("flow valve pair at full duty, 25 psi drop", line["flow_ml_s"], "≈2×6 (6.1.4)", "10–14",
            10 <= line["flow_ml_s"] <= 14, "mL/s"),
        Row("line ripple, flow valves at 50 %, no damper", line["ripple_no_damper_psi"], "≈11 (Fig. 6.15)", "6–15",
            6 <= line["ripple_no_damper_psi"] <= 15, "psi"),
        Row("line ripple, same, with the pulse damper", line["ripple_damper_psi"], "<2, ≈1 (6.1.4)", "0.3–2",
            0.3 <= line["ripple_damper_psi"] <= 2, "psi"),
        Row("thesis' law, 15 psi step: rise 10–90 %", line["thesis_rise_s"], "≈0.25 (Fig. 6.20)", "0.15–0.35",
            0.15 <= line["thesis_rise_s"] <= 0.35, "s"),
    ]

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    ax.semilogx(freqs, _db(mags, mags[0]), "o-", label="twin (40 % sine duty)")
    thesis = TABLE_4_1[:, 2] / TABLE_4_1[:, 1]
    ax.semilogx(freqs, _db(thesis, thesis[0]), "s--", label="thesis Table 4.1")
    ax.axhline(-3, color="0.6", lw=0.8)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("velocity / duty, relative to lowest frequency [dB]")
    ax.set_ylim(-40, 5)
    ax.legend()
    ax.set_title(f"Duty → velocity magnitude, −3 dB at {bandwidth:.1f} Hz")
    save_figure(fig, folder / "bandwidth.png")

    lines = ["| behaviour | twin | thesis | tolerance | ok |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.behaviour} | {r.twin:.4g} {r.unit} | {r.thesis} | {r.tolerance} | {'yes' if r.ok else 'NO'} |")
    notes = [
        "",
        f"Net force on the stop at 25 psi: {static['net_n']:.2f} N — the thesis' \"pressure × area\" omits the 10 psi",
        "return on the top annulus (≈0.47 N) and the weight (0.14 N).",
        f"Pressure at which a resting pin starts to sink: {thresholds['sink_psi']:.1f} psi.",
        "Impact force: peak contact force within 100 ms of first contact.",
    ]
    (folder / "calibration.md").write_text("\n".join(lines + notes) + "\n")
    metrics = {
        "experiment": "calibration", "device": device, "seed": seed,
        "rows": [asdict(r) for r in rows],
        "all_ok": all(r.ok for r in rows),
        "frequency_response": {"freq_hz": freqs, "velocity_mm_s": mags * 1e3, "thesis_mm_s": TABLE_4_1[:, 2]},
        "impact": {"duty_pct": TABLE_5_1[:, 0], "force_n": forces, "thesis_n": TABLE_5_1[:, 1]},
        "static_force": static, "thresholds": thresholds,
        "velocity_duty_up": fit_up, "velocity_duty_down": fit_down,
    }
    write_metrics(folder, metrics)
    return metrics


def table(metrics: dict) -> str:
    """The calibration rows as aligned text."""
    out = [f"{'behaviour':52s} {'twin':>12s}  {'thesis':22s} {'tolerance':10s} ok"]
    for r in metrics["rows"]:
        out.append(f"{r['behaviour']:52s} {r['twin']:>8.4g} {r['unit']:<4s} {r['thesis']:22s} {r['tolerance']:10s} "
                   f"{'yes' if r['ok'] else 'NO'}")
    return "\n".join(out)
