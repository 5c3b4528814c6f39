"""Experiments on a device (the twin by default): each writes PNG plots and a
``metrics.json`` into an output folder and returns its metrics.

Registered experiments (``dclay run NAME --out DIR``):

* ``velocity-duty-sweep`` — thesis Appendix A / Fig. 3.10: velocity against duty for every
  pin, up and down, with the linear fit, dead band and saturation;
* ``step`` — an open-loop duty step up and down;
* ``calibration`` — the twin's calibration table against the thesis (DESIGN.md §4);
* ``press`` — a fingertip pressing a displayed surface: sink, push-back force and the force
  observers' estimates (what the browser UI's drag shows).
"""

from __future__ import annotations

import importlib
from typing import Callable

#: name → module (each has ``run(out, seed=0, show_progress=True) -> dict``)
EXPERIMENTS: dict[str, str] = {
    "velocity-duty-sweep": "velocity_duty",
    "step": "step",
    "calibration": "calibration",
    "press": "press",
}


def get(name: str) -> Callable:
    """The ``run`` function of a registered experiment."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
    return importlib.import_module(f"{__name__}.{EXPERIMENTS[name]}").run
