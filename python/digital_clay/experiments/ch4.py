"""Thesis chapter 4 on the twin: frequency response and the linear model against the twin.

* Table 4.1 protocol (sine duty, velocity magnitude per frequency) on the twin, as a Bode
  magnitude beside the linear models' (Table 4.2 fitted; the calibrated device linearised at
  50 mm/s), with the −3 dB bandwidth of each.
* Fig. 4.6–4.9: the twin tracks a sine and a square displacement under P control; the recorded
  duty drives the linear model (dead band in front of its valve), whose velocity is compared
  with the twin's; then K_f and K_p are fitted by least squares on the sine run (cost before →
  after, as the thesis' 2.985e7 → 1.516e5) and the fit is checked on the square run.
"""

from __future__ import annotations

import control
import matplotlib.pyplot as plt
import numpy as np

from ..design.identify import identify, simulate_velocity
from ..design.models import dead_band, device_parameters, linearize, thesis_table_4_2
from .calibration import TABLE_4_1, bandwidth_hz, frequency_response
from .ch3 import SINE, track_displacement
from .common import markdown_table, out_dir, progress, save_figure, write_metrics


def _model_magnitude(params, freqs_hz):
    sys = linearize(params, valve=True)[0, 0]
    return np.abs(np.squeeze(control.frequency_response(sys, 2 * np.pi * np.asarray(freqs_hz)).complex))


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Run the chapter; write ``report.md``, figures and ``metrics.json``."""
    folder = out_dir(out)
    freqs = TABLE_4_1[:, 0]
    bar = progress(len(freqs) + 3, "ch4", show_progress)
    twin = frequency_response("gt-5x5", seed, freqs, bar=bar)
    models = {"Table 4.2 fitted": thesis_table_4_2(fitted=True), "gt-5x5 linearised": device_parameters()}
    mags = {name: _model_magnitude(p, freqs) for name, p in models.items()}
    # Continuous models: their bandwidth on a fine grid.
    fine = np.logspace(-1, 3, 400)
    bandwidths = {"twin": bandwidth_hz(freqs, twin)}
    for name, p in models.items():
        bandwidths[name] = bandwidth_hz(fine, _model_magnitude(p, fine))
    thesis = TABLE_4_1[:, 2] / TABLE_4_1[:, 1]
    bandwidths["thesis Table 4.1"] = bandwidth_hz(freqs, thesis)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.semilogx(freqs, 20 * np.log10(twin / twin[0]), "o-", label=f"twin ({bandwidths['twin']:.1f} Hz)")
    ax.semilogx(freqs, 20 * np.log10(thesis / thesis[0]), "s--", label=f"device, Table 4.1 ({bandwidths['thesis Table 4.1']:.1f} Hz)")
    for name in models:
        m = _model_magnitude(models[name], fine)
        ax.semilogx(fine, 20 * np.log10(m / m[np.searchsorted(fine, freqs[0])]), lw=1,
                    label=f"linear, {name} ({bandwidths[name]:.0f} Hz)")
    ax.axhline(-3, color="0.6", lw=0.8)
    ax.set_xlim(0.3, 1000)
    ax.set_ylim(-40, 10)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("velocity / input, relative [dB]")
    ax.legend(fontsize=7)
    save_figure(fig, folder / "fig4_2_bode.png")

    params = device_parameters()
    db = dead_band()
    runs = {}
    for shape in ("sine", "square"):
        rec = track_displacement(shape, seed, 4.0)
        bar.update(1)
        runs[shape] = rec
    # Start the fit from the unlinearised orifice data (Table 4.2's initial c_d, the twin's
    # orifice): K_f, K_p off by the thesis' initial factors.
    start = params.with_values(kf1=params.kf1 * 3.24, kp1=params.kp1 * 0.236)
    fit = identify(runs["sine"], params=("kf1", "kp1"), start=start, dead_band=db)
    bar.update(1)
    bar.close()
    comparison = {}
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, shape in zip(axes, ("sine", "square")):
        rec = runs[shape]
        t, v, duty = rec["time_s"], rec["velocity_m_per_s"][:, 0], rec["row_duty"][:, 0]
        rows = {}
        for label, p in (("initial", start), ("linearised", params), ("fitted", fit.params)):
            vm = simulate_velocity(p, duty, rec.meta["period_s"], dead_band=db)
            rows[label] = {"rms_mm_s": float(np.sqrt(np.mean((vm - v) ** 2)) * 1e3)}
            if label != "initial":
                ax.plot(t, vm * 1e3, lw=1, label=f"linear model, {label}")
        ax.plot(t, v * 1e3, color="k", lw=0.8, label="twin")
        ax.set_ylabel("velocity [mm/s]")
        ax.set_title(f"{shape} displacement tracking: twin against the linear model", fontsize=9)
        ax.legend(fontsize=7)
        comparison[shape] = rows
    axes[-1].set_xlabel("time [s]")
    save_figure(fig, folder / "fig4_6_4_9_model.png")

    report = [
        "# Thesis chapter 4 on the twin", "", f"Produced by `dclay reproduce ch4` (seed {seed}).", "",
        "## Frequency response (Table 4.1, Fig. 4.2)", "",
        "Sine duty of 40 % around zero on pin 1 at mid-stroke; velocity magnitude of the fundamental.", "",
        markdown_table(["frequency [Hz]", "twin [mm/s]", "twin [dB rel.]", "device (Table 4.1) [dB rel.]"],
               [[f"{f:.2f}", f"{m * 1e3:.1f}", f"{20 * np.log10(m / twin[0]):.1f}", f"{20 * np.log10(d / thesis[0]):.1f}"]
                for f, m, d in zip(freqs, twin, thesis)]), "",
        markdown_table(["source", "−3 dB bandwidth [Hz]"], [[k, f"{v:.1f}"] for k, v in bandwidths.items()]), "",
        "![bode](fig4_2_bode.png)", "",
        f"The linear models are faster than the device: Table 4.2's slowest pole is its valve (−200 s⁻¹, "
        f"{bandwidths['Table 4.2 fitted']:.0f} Hz), and the calibrated model's hydraulic–mass resonance gives "
        f"{bandwidths['gt-5x5 linearised']:.0f} Hz. The device's and the twin's ≈8 Hz come from what the linear "
        "models leave out — the dead band, Coulomb friction and the PWM — which also make the twin's response "
        "collapse above ≈12 Hz at this amplitude (the pressure swing between lift-off and sinking no longer "
        "completes within a half period).", "",
        "## Linear model against the twin (Fig. 4.6–4.9)", "",
        f"P control (K_p = 150 /m) tracks a {SINE[1] * 1e3:.0f} mm, {SINE[2]} Hz sine and square; the recorded "
        f"duty drives the linear model (dead band {db * 100:.1f} % in front of its valve). K_f and K_p fitted on the "
        f"sine run: cost {fit.cost_before:.4g} → {fit.cost_after:.4g} (mm/s)² in {fit.iterations} evaluations; "
        f"K_f1 {fit.initial['kf1']:.4g} → {fit.fitted['kf1']:.4g}, K_p1 {fit.initial['kp1']:.4g} → "
        f"{fit.fitted['kp1']:.4g}.", "",
        markdown_table(["run", "model", "RMS velocity error [mm/s]"],
               [[shape, label, f"{r['rms_mm_s']:.2f}"] for shape, rows in comparison.items() for label, r in rows.items()]),
        "", "![model](fig4_6_4_9_model.png)", "",
    ]
    (folder / "report.md").write_text("\n".join(report) + "\n")
    metrics = {"experiment": "reproduce-ch4", "seed": seed, "freq_hz": freqs, "twin_velocity_mm_s": twin * 1e3,
               "bandwidth_hz": bandwidths, "model_comparison": comparison,
               "identification": {"cost_before": fit.cost_before, "cost_after": fit.cost_after,
                                  "initial": fit.initial, "fitted": fit.fitted, "iterations": fit.iterations}}
    write_metrics(folder, metrics)
    return metrics
