"""Experiments on a device (the twin by default): each writes PNG plots and a
``metrics.json`` into an output folder and returns its metrics.

Registered experiments (``dclay run NAME --out DIR``):

* ``velocity-duty-sweep`` — thesis Appendix A / Fig. 3.10: velocity against duty for every
  pin, up and down, with the linear fit, dead band and saturation;
* ``step`` — an open-loop duty step up and down;
* ``calibration`` — the twin's calibration table against the thesis (docs/calibration.md);
* ``press`` — a fingertip pressing a displayed surface: sink, push-back force and the force
  observers' estimates (what the browser UI's drag shows);
* ``unit-calibration`` — every pin's figures on off-model twins before and after calibrating;
* ``model-tracking`` — a calibrated unit that changes, and what the tracking in use finds;
* ``calibration-time`` — how long calibrating takes in device time, the gt-5x5 and the gt-100x100;
* ``link`` — the hardware link through the emulator: latency, jitter, the sphere cap against the
  twin, and what each injected fault does (``docs/protocol.md``).
"""

from __future__ import annotations

import importlib
from typing import Callable

#: name → module: the module is the name with ``-`` as ``_`` (each has
#: ``run(out, seed=0, show_progress=True) -> dict``). The thesis' chapters (``ch3`` …,
#: :mod:`digital_clay.reproduce`) live here under the same rule.
EXPERIMENTS: dict[str, str] = {name: name.replace("-", "_")
                               for name in ("velocity-duty-sweep", "step", "calibration", "press", "link",
                                                "unit-calibration", "model-tracking", "calibration-time")}


def get(name: str) -> Callable:
    """The ``run`` function of a registered experiment."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
    return importlib.import_module(f"{__name__}.{EXPERIMENTS[name]}").run
