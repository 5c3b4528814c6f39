"""Open-loop duty step: a pin at rest is driven up, then down, at a constant duty.

Shows the valve's pull-in delay, the pressure build-up to lift-off, the velocity's rise and
the measured (quantised) height beside the true one.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..device import Device
from .common import PSI, out_dir, progress, save_figure, write_metrics


def _rise_time(t, v, t0, final):
    """10–90 % rise time of ``v`` after ``t0`` towards ``final``."""
    after = t >= t0
    tt, vv = t[after], v[after] / final
    t10 = tt[np.argmax(vv >= 0.1)]
    t90 = tt[np.argmax(vv >= 0.9)]
    return float(t90 - t10), float(t10 - t0)


def run(out, seed: int = 0, show_progress: bool = True, duty: float = 0.5, device: str = "gt-5x5") -> dict:
    """Step the duty of one pin from 0 to ``+duty`` at 0.05 s and to ``−duty`` at 0.35 s;
    write ``step.png`` and ``metrics.json``."""
    folder = out_dir(out)
    dev = Device.simulated(rows=1, cols=1, device=device, seed=seed)
    dev.reset(0.005)
    t_up, t_down, t_end = 0.05, 0.35, 0.65
    ticks = int(round(t_end / dev.period_s))
    profile = np.zeros(ticks)
    k_up, k_down = int(round(t_up / dev.period_s)), int(round(t_down / dev.period_s))
    profile[k_up:k_down] = duty
    profile[k_down:] = -duty
    bar = progress(1, "step", show_progress)
    dev.play(profile)
    bar.update(1)
    bar.close()
    rec = dev.recording()
    t = rec["time_s"]
    v = rec["velocity_m_per_s"][:, 0]
    up_window = (t > t_up + 0.15) & (t < t_down)
    down_window = (t > t_down + 0.15) & (t < t_end)
    v_up = float(np.mean(v[up_window]))
    v_down = float(np.mean(v[down_window]))
    rise_up, delay_up = _rise_time(t, v, t_up, v_up)
    rise_down, delay_down = _rise_time(t, v, t_down, v_down)

    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    axes[0].plot(t, rec["row_duty"][:, 0] * 100, color="k")
    axes[0].set_ylabel("duty [%]")
    axes[1].plot(t, rec["sensor_height_m"][:, 0] * 1e3, ".", ms=2, label="sensor (0.25 mm)")
    axes[1].plot(t, rec["true_height_m"][:, 0] * 1e3, "-", lw=1, label="true")
    axes[1].set_ylabel("height [mm]")
    axes[1].legend(fontsize=8)
    axes[2].plot(t, v * 1e3)
    axes[2].set_ylabel("velocity [mm/s]")
    axes[3].plot(t, rec["p1_pa"][:, 0] / PSI, label="p1 (bottom)")
    axes[3].plot(t, rec["p2_pa"][:, 0] / PSI, label="p2 (top)")
    axes[3].plot(t, rec["spool_opening"][:, 0] * 25, lw=0.6, label="spool lift ×25")
    axes[3].set_ylabel("pressure [psi]")
    axes[3].set_xlabel("time [s]")
    axes[3].legend(fontsize=8)
    fig.suptitle(f"Open-loop step, ±{duty * 100:.0f} % duty, pin 1")
    save_figure(fig, folder / "step.png")
    metrics = {
        "experiment": "step",
        "duty": duty,
        "steady_velocity_up_mm_s": v_up * 1e3,
        "steady_velocity_down_mm_s": v_down * 1e3,
        "delay_to_10pct_up_s": delay_up,
        "rise_time_10_90_up_s": rise_up,
        "delay_to_10pct_down_s": delay_down,
        "rise_time_10_90_down_s": rise_down,
        "final_height_m": float(rec["true_height_m"][-1, 0]),
    }
    write_metrics(folder, metrics)
    return metrics
