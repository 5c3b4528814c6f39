"""Thesis chapter 5 on the twin: sensorless force estimation.

Every force observer of the loop runs on the same ticks: the PIO (eq. 5.23) and the DOB
(eq. 5.30–5.36), designed by ``dclay design observers``, and the extended Kalman filter on the
nonlinear model (``ekf``, beyond the thesis). Experiments:

* the spring sine (Fig. 5.10–5.12): P control tracks a displacement sine against a linear
  spring; the reaction force is what the observers must find;
* three push–release interactions (Fig. 5.13–5.18): a pin held at 20 mm by P control is pressed
  by a finger (force profiles) and released;
* DOB against PIO (Fig. 5.26–5.27) on the spring sine and the third interaction.

Errors are of the finger-force estimate against the twin's true contact force: RMS and peak,
overall and inside each observer's valid region (its flag; the EKF's is always set).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..device import Device
from .common import markdown_table, out_dir, progress, save_figure, write_metrics

#: Observers in the recording, in report order.
OBSERVERS = ("pio", "dob", "ekf")
#: Finger force profiles of the three interactions: (times s, forces N).
#: Peaks stay below what 25 psi can push back (≈0.8 N net), so the pin yields and returns
#: rather than bottoming out.
INTERACTIONS = {
    "interaction 1": ([0.0, 1.0, 1.5, 2.5, 3.0, 4.0], [0.0, 0.0, 0.6, 0.6, 0.0, 0.0]),
    "interaction 2": ([0.0, 1.0, 1.1, 1.4, 1.5, 4.0], [0.0, 0.0, 0.7, 0.7, 0.0, 0.0]),
    "interaction 3": ([0.0, 0.8, 1.2, 1.6, 2.0, 2.4, 2.8, 3.2, 4.0], [0.0, 0.0, 0.4, 0.0, 0.0, 0.6, 0.6, 0.0, 0.0]),
}


def spring_sine(seed: int):
    """Fig. 5.10: sine tracking against a 60 N/m spring engaged above 15 mm."""
    dev = Device.simulated(rows=1, cols=1, seed=seed)
    dev.reset(0.020)
    dev.set_environment(pin=(0, 0), kind="spring", stiffness=60.0, engage_height=0.015)
    dev.track((0, 0), displacement=lambda t: 0.024 + 0.008 * np.sin(2 * np.pi * 0.5 * t), seconds=6.0,
              estimator="kalman")
    return dev.recording()


def interaction(profile, seed: int):
    """Fig. 5.13: hold at 20 mm by P control while a finger pushes and releases."""
    dev = Device.simulated(rows=1, cols=1, seed=seed)
    dev.reset(0.020)
    dev.set_environment(pin=(0, 0), kind="finger", force=profile)
    dev.track((0, 0), displacement=0.020, seconds=profile[0][-1], estimator="kalman")
    return dev.recording()


def errors(rec, skip_s: float = 0.5) -> dict:
    """RMS and peak error of each observer against the true contact force."""
    t = rec["time_s"]
    keep = t >= t[0] + skip_s
    truth = rec["contact_force_n"][:, 0]
    out = {}
    for name in OBSERVERS:
        est = rec[f"force_estimate_{name}_n"][:, 0]
        valid = rec[f"force_valid_{name}"][:, 0] > 0
        err = (est - truth)[keep]
        inside = valid[keep]
        out[name] = {
            "rms_n": float(np.sqrt(np.mean(err**2))),
            "peak_n": float(np.max(np.abs(err))),
            "rms_valid_n": float(np.sqrt(np.mean(err[inside] ** 2))) if inside.any() else float("nan"),
            "peak_valid_n": float(np.max(np.abs(err[inside]))) if inside.any() else float("nan"),
            "valid_fraction": float(np.mean(inside)),
        }
    return out


def _plot(rec, title, path, observers=OBSERVERS):
    t = rec["time_s"]
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    axes[0].plot(t, rec["sensor_height_m"][:, 0] * 1e3, lw=0.8, label="height [mm]")
    axes[0].plot(t, rec["row_duty"][:, 0] * 100, lw=0.8, label="duty [%]")
    axes[0].legend(fontsize=8)
    axes[0].set_title(title, fontsize=9)
    axes[1].plot(t, rec["contact_force_n"][:, 0], "k", lw=1.5, label="true contact force")
    for name in observers:
        est = rec[f"force_estimate_{name}_n"][:, 0]
        valid = rec[f"force_valid_{name}"][:, 0] > 0
        line, = axes[1].plot(t, est, lw=0.8, alpha=0.5)
        axes[1].plot(t, np.where(valid, est, np.nan), lw=1.0, color=line.get_color(), label=f"{name} (bold: valid)")
    axes[1].set_ylim(-1.5, 2.5)
    axes[1].set_ylabel("force [N]")
    axes[1].set_xlabel("time [s]")
    axes[1].legend(fontsize=7, ncol=2)
    save_figure(fig, path)


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Run the chapter; write ``report.md``, figures and ``metrics.json``."""
    folder = out_dir(out)
    bar = progress(1 + len(INTERACTIONS), "ch5", show_progress)
    recs = {"spring sine": spring_sine(seed)}
    bar.update(1)
    for name, profile in INTERACTIONS.items():
        recs[name] = interaction(profile, seed)
        bar.update(1)
    bar.close()
    table = {name: errors(rec) for name, rec in recs.items()}
    figures = {}
    for k, (name, rec) in enumerate(recs.items()):
        path = folder / f"fig5_{k}_{name.replace(' ', '_')}.png"
        _plot(rec, f"{name}: force estimates against the true contact force", path)
        figures[name] = path.name
    _plot(recs["spring sine"], "DOB against PIO, spring sine (Fig. 5.26)", folder / "fig5_26_dob_pio.png",
          observers=("pio", "dob"))
    _plot(recs["interaction 3"], "DOB against PIO, interaction 3 (Fig. 5.27)", folder / "fig5_27_dob_pio.png",
          observers=("pio", "dob"))

    rows = [[exp, name, f"{m['rms_n']:.3f}", f"{m['peak_n']:.3f}", f"{m['rms_valid_n']:.3f}",
             f"{m['peak_valid_n']:.3f}", f"{m['valid_fraction'] * 100:.0f}"]
            for exp, by in table.items() for name, m in by.items()]
    overall = {name: float(np.sqrt(np.mean([table[e][name]["rms_n"] ** 2 for e in table]))) for name in OBSERVERS}
    report = [
        "# Thesis chapter 5 on the twin", "", f"Produced by `dclay reproduce ch5` (seed {seed}).", "",
        "Finger-force estimates against the twin's true contact force, after the first 0.5 s. The PIO and "
        "the DOB are the thesis' linear observers designed on the calibrated pin (`dclay design observers`); "
        "their *valid* region excludes the dead band, the saturated duty and the pin at rest (thesis 5.6). "
        "`ekf` is the extended Kalman filter on the nonlinear model (beyond the thesis).", "",
        markdown_table(["experiment", "observer", "RMS [N]", "peak [N]", "RMS valid [N]", "peak valid [N]", "valid [%]"], rows),
        "",
        markdown_table(["observer", "RMS over all experiments [N]"], [[n, f"{v:.3f}"] for n, v in overall.items()]), "",
    ]
    for name, fig in figures.items():
        report += [f"![{name}]({fig})", ""]
    report += ["![dob-pio](fig5_26_dob_pio.png)", "", "![dob-pio](fig5_27_dob_pio.png)", "",
               "What the numbers show: the linear observers see the force only while the pin moves with the valve "
               "in its linear region, and even there their model (linearised about free motion) mismatches the "
               "twin's dead band, friction and PWM; at rest with the valve closed — the beginning of each "
               "interaction, and the hold against the finger — they see nothing, as the thesis reports. The EKF "
               "carries the bottom-chamber pressure through the orifice law and the membrane compliance, so a push "
               "that sinks the pin into the compliance, or that stalls it against a saturated valve, still shows "
               "in its estimate.", ""]
    (folder / "report.md").write_text("\n".join(report) + "\n")
    metrics = {"experiment": "reproduce-ch5", "seed": seed, "errors": table, "overall_rms_n": overall}
    write_metrics(folder, metrics)
    return metrics
