"""Thesis 7.3 on the 5×5 twin: showing shapes through the matrix drive.

For a fixed set of shapes (random, sphere cap, saddle, ramp, checkerboard), starting from every
pin at rest on its bottom stop, the time to display each within ±0.5 mm and the final largest
error of the true surface, for the thesis' column-by-column refresh and for the grouped schedule,
with a frame strip of both. (The hot-area processor of 7.3.2 is not part of this report yet.)
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .. import shapes
from ..device import Device
from .ch3 import _table
from .common import out_dir, progress, save_figure, write_metrics

#: The shapes of the comparison.
SHAPES = {
    "random": lambda: shapes.random(5, 5, seed=1),
    "sphere cap": lambda: shapes.sphere_cap(5, 5),
    "saddle": lambda: shapes.saddle(5, 5),
    "ramp": lambda: shapes.ramp(5, 5),
    "checkerboard": lambda: shapes.checkerboard(5, 5),
}
SCHEDULES = {"column": "thesis, column by column", "grouped": "grouped (ours)"}


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Run the comparison; write ``report.md``, ``frames.png`` and ``metrics.json``."""
    folder = out_dir(out)
    bar = progress(len(SHAPES) * len(SCHEDULES), "ch7-surface", show_progress)
    results, frames = {}, {}
    for name, make in SHAPES.items():
        target = make()
        for schedule in SCHEDULES:
            dev = Device.simulated(rows=5, cols=5, seed=seed)
            r = dev.display(target, schedule=schedule)
            truth = dev.truth().height_m
            results[(name, schedule)] = {"seconds": r["seconds"], "max_error_true_mm": float(np.max(np.abs(truth - target)) * 1e3),
                                         "max_error_measured_mm": r["max_error_m"] * 1e3}
            rec = dev.recording()
            # Frames of the true surface at five instants of the refresh.
            ticks = np.linspace(0, len(rec) - 1, 5).astype(int)
            frames[(name, schedule)] = (rec["time_s"][ticks], rec["true_height_m"][ticks].reshape(-1, 5, 5), target)
            bar.update(1)
    bar.close()

    fig, axes = plt.subplots(len(SHAPES) * 2, 6, figsize=(12, 2.0 * len(SHAPES) * 2))
    for k, (name, schedule) in enumerate(frames):
        times, surfaces, target = frames[(name, schedule)]
        row = axes[k]
        for j in range(5):
            row[j].imshow(surfaces[j] * 1e3, origin="lower", vmin=0, vmax=48, cmap="viridis")
            row[j].set_title(f"{times[j]:.2f} s", fontsize=7)
            row[j].axis("off")
        row[5].imshow(target * 1e3, origin="lower", vmin=0, vmax=48, cmap="viridis")
        row[5].set_title("target", fontsize=7)
        row[5].axis("off")
        row[0].text(-1.5, 2, f"{name}\n{schedule}", fontsize=7, ha="right", va="center")
    save_figure(fig, folder / "frames.png")

    rows = []
    for name in SHAPES:
        col, grp = results[(name, "column")], results[(name, "grouped")]
        rows.append([name, f"{col['seconds']:.2f}", f"{col['max_error_true_mm']:.2f}", f"{grp['seconds']:.2f}",
                     f"{grp['max_error_true_mm']:.2f}", f"{col['seconds'] / grp['seconds']:.2f}×"])
    report = [
        "# Thesis 7.3 on the twin: surface refresh", "",
        f"5×5 twin, seed {seed}, every pin starting on its bottom stop; produced by `dclay reproduce ch7-surface`. "
        "Time until the refresh reports done (all pins settled within ±0.5 mm, all columns sealed); error of the "
        "true surface at the end.", "",
        _table(["shape", "thesis [s]", "thesis max error [mm]", "grouped [s]", "grouped max error [mm]", "speed-up"], rows),
        "", "![frames](frames.png)", "",
        "The thesis' method refreshes one column at a time with P control (its gain must beat the 18 % dead band "
        "inside ±0.5 mm, 450 /m here), waits 50 ms of settling, and switches the column valves one after the other. "
        "The grouped schedule keeps every matrix-drive constraint (one row valve per row, whole columns open or "
        "sealed, valves closed while adapters switch) and gains from three things: columns whose pins agree row by "
        "row are refreshed together; the dead band is compensated, so a pin is driven until it is inside the "
        "tolerance; and sealing one column and opening the next is one switch.", "",
    ]
    (folder / "report.md").write_text("\n".join(report) + "\n")
    metrics = {"experiment": "reproduce-ch7-surface", "seed": seed,
               "results": {f"{n}/{s}": v for (n, s), v in results.items()}}
    write_metrics(folder, metrics)
    return metrics
