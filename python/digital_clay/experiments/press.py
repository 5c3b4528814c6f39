"""A fingertip pressing a displayed surface: how far the pin gives, what force it pushes back
with, and how well the force observers read that force (what the browser UI's drag shows).

A flat surface is displayed on the 5×5 twin; a fingertip (pad stiffness and damping from the
device file) is pushed into the centre pin to a series of depths below its top, held, and
lifted. For each depth the steady state gives the true contact force, the pin's sink below its
target, whether the hot-area processor took the pin, and each observer's mean estimate over
the ticks it flags valid.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .. import shapes
from ..device import Device
from .common import out_dir, progress, save_figure, write_metrics

OBSERVERS = ("ekf", "pio", "dob")


def run(out, seed: int = 0, show_progress: bool = True, height_m: float = 0.020,
        depths_m=(0.5e-3, 1e-3, 2e-3, 3e-3, 4e-3, 6e-3), hold_s: float = 1.5, settle_s: float = 0.5) -> dict:
    """Press the centre pin to each of ``depths_m`` below the displayed ``height_m``; write
    ``press.png`` and ``metrics.json``."""
    folder = out_dir(out)
    dev = Device.simulated(rows=5, cols=5, seed=seed)
    pin = (2, 2)
    index = pin[0] + dev.cols * pin[1]
    dev.display(shapes.plane(5, 5, height_m))
    dev.clear_recording()
    rows = []
    bar = progress(len(depths_m), "press", show_progress)
    for depth in depths_m:
        start = dev.time
        dev.set_environment(pin, "finger", height=height_m - depth)
        dev.run(hold_s)
        dev.set_environment(pin, "free")
        dev.run(1.0)
        rec = dev.recording()
        t = rec["time_s"]
        steady = (t >= start + hold_s - settle_s) & (t < start + hold_s)
        row = {
            "depth_mm": depth * 1e3,
            "true_force_n": float(np.mean(rec["contact_force_n"][steady, index])),
            "sink_mm": float((height_m - np.mean(rec["true_height_m"][steady, index])) * 1e3),
            "hot_area": bool(np.mean(rec["hot_area"][steady, index]) > 0.5),
            "back_within_mm": float(abs(rec["true_height_m"][-1, index] - height_m) * 1e3),
        }
        for name in OBSERVERS:
            valid = steady & (rec[f"force_valid_{name}"][:, index] > 0.5)
            row[f"{name}_n"] = float(np.mean(rec[f"force_estimate_{name}_n"][valid, index])) if valid.any() else None
            row[f"{name}_valid_fraction"] = float(np.mean(valid[steady]))
        rows.append(row)
        bar.update(1)
    bar.close()
    rec = dev.recording()

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    depth = [r["depth_mm"] for r in rows]
    axes[0].plot(depth, [r["true_force_n"] for r in rows], "ko-", label="true contact force")
    for name, marker in zip(OBSERVERS, "s^v"):
        axes[0].plot(depth, [np.nan if r[f"{name}_n"] is None else r[f"{name}_n"] for r in rows], marker + "--",
                     label=f"{name.upper()} estimate (valid ticks)")
    axes[0].set_xlabel("fingertip depth below the pin top [mm]")
    axes[0].set_ylabel("force [N]")
    axes[0].legend(fontsize=8)
    axes[1].plot([r["true_force_n"] for r in rows], [r["sink_mm"] for r in rows], "o-")
    axes[1].set_xlabel("true contact force [N]")
    axes[1].set_ylabel("pin sink below its target [mm]")
    axes[1].set_title("how far the displayed surface gives")
    t = rec["time_s"]
    axes[2].plot(t, rec["contact_force_n"][:, index], "k", lw=1, label="true")
    axes[2].plot(t, rec["force_estimate_ekf_n"][:, index], lw=0.8, label="EKF")
    axes[2].set_xlabel("time [s]")
    axes[2].set_ylabel("force on the centre pin [N]")
    axes[2].legend(fontsize=8)
    fig.suptitle("A fingertip pressing the centre pin of a displayed 20 mm plane (5×5 twin)")
    save_figure(fig, folder / "press.png")

    ekf_errors = [r["ekf_n"] - r["true_force_n"] for r in rows if r["ekf_n"] is not None]
    metrics = {
        "seed": seed,
        "height_mm": height_m * 1e3,
        "pin": list(pin),
        "presses": rows,
        "ekf_rms_error_n": float(np.sqrt(np.mean(np.square(ekf_errors)))) if ekf_errors else None,
        "largest_true_force_n": max(r["true_force_n"] for r in rows),
    }
    write_metrics(folder, metrics)
    return metrics
