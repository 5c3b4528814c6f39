"""The scripted demo scenario on the simulated device.

Five independent pins of the 5×5 twin rise at different duties, hold with their valves
closed, meet a finger and a rigid stop, and return; then the open-loop step and the
calibration experiments run. Plots, the recording (Parquet) and metrics land in one folder.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from . import experiments
from .device import Device
from .experiments.common import PSI, out_dir, progress, save_figure, write_metrics


def scenario(seed: int = 0) -> Device:
    """Run the five-pin scenario and return the device with its recording."""
    dev = Device.simulated(rows=5, cols=1, seed=seed)
    dev.set_environment(pin=(0, 3), kind="stop", height=0.020)
    rise = np.array([0.30, 0.40, 0.50, 0.60, 0.70])
    dev.play(np.tile(rise, (400, 1)))  # 0.4 s up
    dev.play(np.zeros((300, 5)))  # hold: valves closed
    # A finger presses pin 3 (index 2) with a force ramp to 1 N and lets go, valve to supply.
    t = np.array([0.0, 0.3, 0.6, 0.9])
    dev.set_environment(pin=(0, 2), kind="finger", force=(t, [0.0, 1.0, 1.0, 0.0]))
    hold = np.zeros((900, 5))
    hold[:, 2] = 0.25
    dev.play(hold)
    dev.set_environment(pin=(0, 2), kind="free")
    dev.play(np.tile(-rise, (500, 1)))  # back down
    return dev


def run(out: Path, seed: int = 0, show_progress: bool = True) -> dict:
    """Run the demo and write everything into ``out``; prints where."""
    folder = out_dir(out)
    bar = progress(3, "demo", show_progress)
    dev = scenario(seed)
    rec = dev.recording()
    rec.save(folder / "recording.parquet")
    t = rec["time_s"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for pin in range(5):
        axes[0].plot(t, rec["sensor_height_m"][:, pin] * 1e3, lw=1, label=f"pin {pin + 1}")
    axes[0].axhline(20, color="0.5", ls=":", lw=0.8)
    axes[0].set_ylabel("measured height [mm]")
    axes[0].legend(fontsize=7, ncol=5)
    axes[1].plot(t, rec["contact_force_n"][:, 2], label="finger on pin 3")
    axes[1].plot(t, rec["contact_force_n"][:, 3], label="stop (20 mm) on pin 4")
    axes[1].set_ylabel("contact force [N]")
    axes[1].legend(fontsize=7)
    for pin in range(5):
        axes[2].plot(t, rec["p1_pa"][:, pin] / PSI, lw=0.8)
    axes[2].set_ylabel("bottom pressure [psi]")
    axes[2].set_xlabel("time [s]")
    fig.suptitle("Demo: five pins of the 5x5 twin, open loop")
    save_figure(fig, folder / "demo.png")
    bar.update(1)
    step = experiments.get("step")(folder / "step", seed=seed, show_progress=False)
    bar.update(1)
    calibration = experiments.get("calibration")(folder / "calibration", seed=seed, show_progress=False)
    bar.update(1)
    bar.close()
    metrics = {"experiment": "demo", "ticks": len(rec), "final_heights_m": rec["true_height_m"][-1],
               "peak_finger_force_n": float(rec["contact_force_n"][:, 2].max()),
               "step": step, "calibration_all_ok": calibration["all_ok"]}
    write_metrics(folder, metrics)
    print(f"demo: wrote {folder.resolve()}")
    for path in sorted(folder.rglob("*")):
        if path.suffix in {".png", ".parquet", ".md", ".json"}:
            print(f"  {path.resolve()}")
    return metrics
