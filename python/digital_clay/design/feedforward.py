"""Identify the velocity feed-forward of eq. 3.15 per pin and store it in the device file.

The velocity–duty sweep (thesis Appendix A) gives each pin a line ``duty% = a1·v[mm/s] + a2``
up and down; in SI the feed-forward is ``|u| = slope·|v| + offset`` with ``slope = 10·a1`` s/m
and ``offset = a2/100``. ``dclay design feedforward`` runs the sweep on the twin and rewrites the
``[feedforward]`` block of the device file; a test checks that the committed block is what the
command produces.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from ..experiments import velocity_duty_sweep
from .device_file import toml_array, write_block


def identify(device: str = "gt-5x5", seed: int = 0) -> dict[str, Any]:
    """Run the sweep on every pin and return the feed-forward arrays (pin-id order, SI)."""
    with tempfile.TemporaryDirectory() as out:
        metrics = velocity_duty_sweep.run(out, seed=seed, show_progress=False, device=device)
    ff: dict[str, Any] = {"up_slope_s_per_m": [], "up_offset": [], "down_slope_s_per_m": [], "down_offset": []}
    for pin in metrics["pins"]:
        for direction in ("up", "down"):
            fit = pin[direction]
            if not fit["moving"]:
                raise ValueError(f"pin {pin['pin_id']} did not move {direction} in the sweep: cannot identify it")
            ff[f"{direction}_slope_s_per_m"].append(10.0 * fit["slope_pct_per_mm_s"])
            ff[f"{direction}_offset"].append(fit["intercept_pct"] / 100.0)
    ff["source"] = (f"velocity-duty sweep on the twin (seed {seed}, {len(velocity_duty_sweep.DEFAULT_DUTIES)} duties, "
                    f"window {velocity_duty_sweep.WINDOW_M[0] * 1e3:.0f}-{velocity_duty_sweep.WINDOW_M[1] * 1e3:.0f} mm)")
    return ff


def block(ff: dict[str, Any]) -> str:
    """The TOML text of the ``[feedforward]`` table."""
    lines = ["[feedforward]", f'source = "{ff["source"]}"']
    for key in ("up_slope_s_per_m", "up_offset", "down_slope_s_per_m", "down_offset"):
        lines.append(f"{key} = {toml_array(ff[key])}")
    return "\n".join(lines)


def write(ff: dict[str, Any], device: str = "gt-5x5") -> Path:
    """Replace (or append) the feed-forward block of the device file."""
    return write_block("feedforward", block(ff), device)


def run(device: str = "gt-5x5", seed: int = 0) -> Path:
    """Identify and write; returns the device file's path."""
    return write(identify(device, seed), device)
