"""Thesis chapter 3 on the twin: velocity estimation and displacement/velocity control.

* Estimators on sine tracking with the real sensor model (Fig. 3.3–3.5, 3.7): every estimator
  runs on the same samples; RMS and peak error against the twin's true velocity, overall, at low
  speed, and against the PWM-period average of the true velocity; the lag that best aligns the
  estimate with the truth; and an LAE bandwidth sweep that explains the ranking.
* Displacement P control (eq. 3.14) tracking a sine and a square wave (Fig. 3.8–3.9).
* Velocity feed-forward + P + D (eq. 3.15) tracking a square wave with the thesis' three gain
  sets (Fig. 3.11–3.13), and the same with the model-aided Kalman estimate.

Writes ``report.md``, the figures it shows and ``metrics.json``.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..device import Device
from ..estimation import estimate_velocity
from .common import markdown_table, out_dir, progress, save_figure, write_metrics

#: The centre, amplitude (m) and frequency (Hz) of the displacement sine.
SINE = (0.024, 0.010, 0.5)
#: Speeds below this are "low speed" in the error table, m/s.
LOW_SPEED = 0.020
#: Thesis gains of Fig. 3.11–3.13 in %/(mm/s), and their SI value (×10 → duty per m/s).
VELOCITY_CASES = [
    ("Kv=0.5 (Fig. 3.11)", dict(kv=5.0, kd=0.0, ff_scale=1.0), "lae"),
    ("Kv=1 (Fig. 3.12)", dict(kv=10.0, kd=0.0, ff_scale=1.0), "lae"),
    ("Kv=0.1, KD=5, FF x2.5 (Fig. 3.13)", dict(kv=1.0, kd=50.0, ff_scale=2.5), "lae"),
    ("Kv=0.1, KD=5, FF x2.5, Kalman estimate", dict(kv=1.0, kd=50.0, ff_scale=2.5), "kalman"),
    ("Kv=0.5, FF x1, Kalman estimate", dict(kv=5.0, kd=0.0, ff_scale=1.0), "kalman"),
]
#: Square velocity target: amplitude (m/s) and period (s).
VELOCITY_SQUARE = (0.040, 1.0)


def _pwm_average(v, ticks_per_period: int = 10):
    """Centred moving average over one PWM period (what a controller can hope to see)."""
    kernel = np.ones(ticks_per_period) / ticks_per_period
    return np.convolve(v, kernel, mode="same")


def _lag_ms(estimate, truth, dt, max_lag=40):
    """Delay (ms) that best aligns the estimate with the truth (positive: estimate late)."""
    lags = np.arange(-max_lag, max_lag + 1)
    n = len(truth)
    scores = [np.dot(estimate[max_lag + k:n - max_lag + k], truth[max_lag:n - max_lag]) for k in lags]
    return float(lags[int(np.argmax(scores))] * dt * 1e3)


def step_metrics(t, y, target, t_start, t_end, level_from, level_to):
    """Rise time (10–90 %), overshoot (% of the step) and steady-state error (mean |error| over
    the last quarter) of one step of ``y`` from ``level_from`` to ``level_to``."""
    sel = (t >= t_start) & (t < t_end)
    tt, yy = t[sel], y[sel]
    span = level_to - level_from
    frac = (yy - level_from) / span
    i10 = np.argmax(frac >= 0.1) if np.any(frac >= 0.1) else None
    i90 = np.argmax(frac >= 0.9) if np.any(frac >= 0.9) else None
    rise = float(tt[i90] - tt[i10]) if i10 is not None and i90 is not None else float("nan")
    overshoot = float(max(0.0, (frac.max() - 1.0) * 100))
    last = tt >= t_start + 0.75 * (t_end - t_start)
    steady = float(np.mean(np.abs(yy[last] - level_to)))
    return {"rise_time_s": rise, "overshoot_pct": overshoot, "steady_state_error": steady}


def estimators_on_sine(seed: int) -> dict:
    """P-track a displacement sine; evaluate every estimator on the same samples."""
    centre, amplitude, freq = SINE
    dev = Device.simulated(rows=1, cols=1, seed=seed)
    dev.reset(centre)
    dev.track((0, 0), displacement=lambda t: centre + amplitude * np.sin(2 * np.pi * freq * t), seconds=5.0)
    rec = dev.recording()
    t = rec["time_s"]
    v = rec["velocity_m_per_s"][:, 0]
    keep = t >= 1.0  # after the start-up transient
    v_avg = _pwm_average(v)
    rows = {}
    for name in dev.estimators:
        e = rec[f"velocity_estimate_{name}_m_per_s"][:, 0]
        err, err_avg = (e - v)[keep], (e - v_avg)[keep]
        slow = np.abs(v[keep]) < LOW_SPEED
        rows[name] = {
            "rms_mm_s": float(np.sqrt(np.mean(err**2)) * 1e3),
            "rms_low_speed_mm_s": float(np.sqrt(np.mean(err[slow] ** 2)) * 1e3),
            "rms_vs_pwm_average_mm_s": float(np.sqrt(np.mean(err_avg**2)) * 1e3),
            "peak_mm_s": float(np.max(np.abs(err)) * 1e3),
            "lag_ms": _lag_ms(e[keep], v_avg[keep], dev.period_s),
        }
    # Why the LAE ranks where it does: its error against its bandwidth on the same samples.
    heights = rec["sensor_height_m"][:, 0]
    sweep = {}
    for hz in (5, 10, 20, 30, 50, 80):
        e = estimate_velocity("lae", heights, dev.period_s, omega_rad_s=2 * np.pi * hz)
        err = (e - v)[keep]
        sweep[hz] = {"rms_mm_s": float(np.sqrt(np.mean(err**2)) * 1e3),
                     "lag_ms": _lag_ms(e[keep], v_avg[keep], dev.period_s)}
    return {"rec": rec, "rows": rows, "lae_sweep": sweep, "estimators": dev.estimators}


def track_displacement(shape: str, seed: int, seconds: float):
    """P control (eq. 3.14) of pin 1 tracking the :data:`SINE` displacement as a sine or a
    square wave; returns the recording."""
    centre, amplitude, freq = SINE
    dev = Device.simulated(rows=1, cols=1, seed=seed)
    dev.reset(centre)
    if shape == "sine":
        profile = lambda t: centre + amplitude * np.sin(2 * np.pi * freq * t)  # noqa: E731
    else:
        profile = lambda t: centre + amplitude * np.where((t * freq) % 1.0 < 0.5, 1.0, -1.0)  # noqa: E731
    dev.track((0, 0), displacement=profile, seconds=seconds)
    return dev.recording()


def displacement_tracking(seed: int) -> dict:
    """P control (eq. 3.14) of a sine and a square displacement."""
    centre, amplitude, freq = SINE
    out = {}
    for shape in ("sine", "square"):
        rec = track_displacement(shape, seed, 6.0)
        t, y, target = rec["time_s"], rec["true_height_m"][:, 0], rec["target_height_m"][:, 0]
        keep = t >= 2.0
        m = {"rms_error_mm": float(np.sqrt(np.mean((y - target)[keep] ** 2)) * 1e3),
             "peak_speed_mm_s": float(np.max(np.abs(rec["velocity_m_per_s"][:, 0])) * 1e3),
             "duty_saturated_pct_of_time": float(np.mean(np.abs(rec["row_duty"][:, 0]) >= 0.9 - 1e-12) * 100)}
        if shape == "square":
            half = 0.5 / freq
            steps = [step_metrics(t, y, target, k * half, (k + 1) * half, centre - amplitude * (1 if k % 2 == 0 else -1),
                                  centre + amplitude * (1 if k % 2 == 0 else -1)) for k in range(2, int(6.0 / half))]
            m["rise_time_s"] = float(np.nanmean([s["rise_time_s"] for s in steps]))
            m["overshoot_pct"] = float(np.mean([s["overshoot_pct"] for s in steps]))
            m["steady_state_error_mm"] = float(np.mean([s["steady_state_error"] for s in steps]) * 1e3)
        out[shape] = {"rec": rec, "metrics": m}
    return out


def velocity_tracking(seed: int) -> dict:
    """Eq. 3.15 on a square velocity target with the thesis' gain sets."""
    amplitude, period = VELOCITY_SQUARE
    out = {}
    for label, gains, estimator in VELOCITY_CASES:
        dev = Device.simulated(rows=1, cols=1, seed=seed)
        dev.reset(0.024)
        target = lambda t: amplitude * np.where((t / period) % 1.0 < 0.5, 1.0, -1.0)  # noqa: E731
        dev.track((0, 0), velocity=target, seconds=4.0, estimator=estimator, **gains)
        rec = dev.recording()
        t, v, vt = rec["time_s"], rec["velocity_m_per_s"][:, 0], rec["target_velocity_m_per_s"][:, 0]
        half = period / 2
        steps = [step_metrics(t, _pwm_average(v), vt, k * half, (k + 1) * half,
                              -amplitude if k % 2 == 0 else amplitude, amplitude if k % 2 == 0 else -amplitude)
                 for k in range(2, 8)]
        keep = t >= 1.0
        out[label] = {"rec": rec, "estimator": estimator, "gains_si": gains, "metrics": {
            "rms_error_mm_s": float(np.sqrt(np.mean((v - vt)[keep] ** 2)) * 1e3),
            "rise_time_s": float(np.nanmean([s["rise_time_s"] for s in steps])),
            "overshoot_pct": float(np.mean([s["overshoot_pct"] for s in steps])),
            "steady_state_error_mm_s": float(np.mean([s["steady_state_error"] for s in steps]) * 1e3),
            "duty_saturated_pct_of_time": float(np.mean(np.abs(rec["row_duty"][:, 0]) >= 0.9 - 1e-12) * 100),
        }}
    return out


def _fmt(value, spec):
    """A number for a table; NaN (not applicable) as a dash."""
    return "–" if value is None or not np.isfinite(value) else format(value, spec)


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Run the chapter and write ``report.md``, its figures and ``metrics.json``."""
    folder = out_dir(out)
    bar = progress(3, "ch3", show_progress)
    est = estimators_on_sine(seed)
    bar.update(1)
    disp = displacement_tracking(seed)
    bar.update(1)
    vel = velocity_tracking(seed)
    bar.update(1)
    bar.close()

    # Figures 3.3–3.7: each estimator against the truth.
    rec = est["rec"]
    t = rec["time_s"]
    window = (t >= 2.0) & (t <= 4.0)
    names = est["estimators"]
    fig, axes = plt.subplots(len(names), 1, figsize=(9, 2.2 * len(names)), sharex=True)
    for ax, name in zip(axes, names):
        ax.plot(t[window], rec["velocity_m_per_s"][window, 0] * 1e3, color="0.5", lw=1, label="true")
        ax.plot(t[window], rec[f"velocity_estimate_{name}_m_per_s"][window, 0] * 1e3, lw=1, label=name)
        ax.set_ylabel("mm/s")
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(f"{name}: RMS error {est['rows'][name]['rms_mm_s']:.2f} mm/s", fontsize=9)
    axes[-1].set_xlabel("time [s]")
    save_figure(fig, folder / "fig3_estimators.png")

    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for ax, shape in zip(axes, ("sine", "square")):
        r = disp[shape]["rec"]
        ax.plot(r["time_s"], r["target_height_m"][:, 0] * 1e3, "k--", lw=1, label="target")
        ax.plot(r["time_s"], r["sensor_height_m"][:, 0] * 1e3, lw=1, label="measured")
        ax.set_ylabel("height [mm]")
        ax.set_title(f"{shape} displacement, P control: RMS error {disp[shape]['metrics']['rms_error_mm']:.2f} mm",
                     fontsize=9)
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("time [s]")
    save_figure(fig, folder / "fig3_8_3_9_displacement.png")

    fig, axes = plt.subplots(len(vel), 1, figsize=(9, 2.1 * len(vel)), sharex=True)
    for ax, (label, case) in zip(axes, vel.items()):
        r = case["rec"]
        ax.plot(r["time_s"], r["target_velocity_m_per_s"][:, 0] * 1e3, "k--", lw=1)
        ax.plot(r["time_s"], r["velocity_m_per_s"][:, 0] * 1e3, lw=0.8)
        ax.set_ylabel("mm/s")
        ax.set_title(label, fontsize=9)
    axes[-1].set_xlabel("time [s]")
    save_figure(fig, folder / "fig3_11_3_13_velocity.png")

    order = sorted(names, key=lambda n: est["rows"][n]["rms_mm_s"])
    thesis_order = ["lae", "abg", "difference"]
    twin_order = [n for n in order if n in thesis_order]
    best_lae = min(est["lae_sweep"].items(), key=lambda kv: kv[1]["rms_mm_s"])
    report = [
        "# Thesis chapter 3 on the twin",
        "",
        f"Device gt-5x5, pin 1, sensor-noise seed {seed}. Produced by `dclay reproduce ch3`.",
        "",
        "## Velocity estimation (Fig. 3.3–3.5, 3.7)",
        "",
        f"P control tracks a {SINE[1] * 1e3:.0f} mm, {SINE[2]} Hz displacement sine around {SINE[0] * 1e3:.0f} mm; "
        "every estimator runs on the same quantised (0.25 mm), noisy samples. Errors against the twin's true "
        f"velocity after the first second; low speed is |v| < {LOW_SPEED * 1e3:.0f} mm/s; the PWM-average column "
        "compares with the true velocity averaged over one 10 ms PWM period (the 100 Hz ripple no estimator can "
        "see); the lag is the shift that best aligns estimate and truth.",
        "",
        markdown_table(["estimator", "RMS [mm/s]", "RMS low speed [mm/s]", "RMS vs PWM average [mm/s]", "peak [mm/s]",
                "lag [ms]"],
               [[n, f"{r['rms_mm_s']:.2f}", f"{r['rms_low_speed_mm_s']:.2f}", f"{r['rms_vs_pwm_average_mm_s']:.2f}",
                 f"{r['peak_mm_s']:.1f}", f"{r['lag_ms']:.0f}"] for n, r in sorted(est["rows"].items(),
                                                                                key=lambda kv: kv[1]["rms_mm_s"])]),
        "",
        "![estimators](fig3_estimators.png)",
        "",
        f"Ranking on the twin (best first): {', '.join(order)}. The thesis ranks LAE, then alpha-beta-gamma, then "
        f"filtered differences; among those three the twin gives {', '.join(twin_order)}.",
        "",
    ]
    if twin_order != thesis_order:
        report += [
            "Where the twin disagrees, the evidence: the LAE's error depends on its bandwidth. With the specified "
            "ω_b = 2π·50 rad/s it passes much of the 0.25 mm quantisation noise; the same samples through LAEs of "
            "other bandwidths give:",
            "",
            markdown_table(["LAE ω_b / 2π [Hz]", "RMS [mm/s]", "lag [ms]"],
                   [[hz, f"{r['rms_mm_s']:.2f}", f"{r['lag_ms']:.0f}"] for hz, r in est["lae_sweep"].items()]),
            "",
            f"At {best_lae[0]} Hz the LAE reaches {best_lae[1]['rms_mm_s']:.2f} mm/s. The thesis' discrete gains "
            "(eq. 3.13, K_D2 = K2/T) are not those of a 50 Hz design (with T = 1 ms they make the loop unstable), so "
            "the estimator it ran was not the 50 Hz one it describes; its ranking does not carry over to a correctly "
            "discretised 50 Hz LAE on this sensor.",
            "",
        ]
    report += [
        f"The model-aided Kalman filter (`kalman`) uses the duty command through the identified velocity–duty "
        f"line: RMS {est['rows']['kalman']['rms_mm_s']:.2f} mm/s against the LAE's {est['rows']['lae']['rms_mm_s']:.2f}, "
        f"{est['rows']['kalman']['rms_low_speed_mm_s']:.2f} against {est['rows']['lae']['rms_low_speed_mm_s']:.2f} at "
        f"low speed, lag {est['rows']['kalman']['lag_ms']:.0f} ms against {est['rows']['lae']['lag_ms']:.0f} ms.",
        "",
        "## Displacement P control (Fig. 3.8–3.9)",
        "",
        f"K_p = 150 /m (90 % duty at 6 mm error), duty limited to ±90 %. Square wave ±{SINE[1] * 1e3:.0f} mm at "
        f"{SINE[2]} Hz; step metrics averaged over the steps after the first two.",
        "",
        markdown_table(["target", "RMS error [mm]", "rise time 10–90 % [s]", "overshoot [%]", "steady-state error [mm]",
                "peak speed [mm/s]", "time at duty limit [%]"],
               [[shape, f"{m['rms_error_mm']:.2f}", _fmt(m.get("rise_time_s"), ".3f"),
                 _fmt(m.get("overshoot_pct"), ".1f"), _fmt(m.get("steady_state_error_mm"), ".2f"),
                 f"{m['peak_speed_mm_s']:.0f}", f"{m['duty_saturated_pct_of_time']:.0f}"]
                for shape, m in ((s, disp[s]["metrics"]) for s in ("sine", "square"))]),
        "",
        "![displacement](fig3_8_3_9_displacement.png)",
        "",
        "As in the thesis, the square wave's rise is limited by the duty saturation: the pin moves at the "
        "speed of 90 % duty. The steady-state error comes from the dead band: below ≈18 % duty (≈1.2 mm of "
        "error at this gain) the valve does not open.",
        "",
        "## Velocity control, eq. 3.15 (Fig. 3.11–3.13)",
        "",
        f"Square velocity target ±{VELOCITY_SQUARE[0] * 1e3:.0f} mm/s, period {VELOCITY_SQUARE[1]} s; gains in the "
        "thesis' %/(mm/s), ×10 in SI (duty per m/s); feed-forward = the pin's identified line "
        "(`dclay design feedforward`); step metrics on the PWM-averaged true velocity, averaged over six steps; "
        "the D term acts on the tick-to-tick change of the velocity error.",
        "",
        markdown_table(["gains", "estimator", "RMS error [mm/s]", "rise time [s]", "overshoot [%]", "steady-state error [mm/s]",
                "time at duty limit [%]"],
               [[label, c["estimator"], f"{c['metrics']['rms_error_mm_s']:.1f}", f"{c['metrics']['rise_time_s']:.3f}",
                 f"{c['metrics']['overshoot_pct']:.0f}", f"{c['metrics']['steady_state_error_mm_s']:.1f}",
                 f"{c['metrics']['duty_saturated_pct_of_time']:.0f}"] for label, c in vel.items()]),
        "",
        "![velocity](fig3_11_3_13_velocity.png)",
        "",
        "The thesis' ordering holds for the first two rows: raising K_v from 0.5 to 1 %/(mm/s) adds overshoot and "
        "oscillation (Fig. 3.12). The Fig. 3.13 set does not carry over: its feed-forward ×2.5 compensated a line "
        "that under-predicted the duty on the thesis' pin, while the twin's feed-forward is identified on the "
        "same twin, so ×2.5 overdrives the valve into its duty limit. With the identified line at ×1, the "
        "Kalman estimate and K_v = 0.5 give the smallest error.",
        "",
    ]
    (folder / "report.md").write_text("\n".join(report) + "\n")

    def strip(d):
        return {k: v for k, v in d.items() if k != "rec"}

    metrics = {
        "experiment": "reproduce-ch3", "seed": seed,
        "estimators": est["rows"], "estimator_ranking": order, "lae_bandwidth_sweep_hz": est["lae_sweep"],
        "displacement": {s: disp[s]["metrics"] for s in disp},
        "velocity": {label: strip(c) for label, c in vel.items()},
    }
    write_metrics(folder, metrics)
    return metrics
