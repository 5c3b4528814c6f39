"""Each pin's model followed in use: what the loop's tracking stage measured of every pin's
friction, leakage and sensor zero, against the band of its calibration (docs/calibration.md,
"Following the unit in use").

The loop measures; this module reads its channels and says what they mean:
:meth:`digital_clay.Device.model_tracking` returns a :class:`ModelTracking`, and
:meth:`digital_clay.Device.recalibrate_pins` gives the pins that left their band the values
measured, while the device runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

#: The tracked quantities: name → (the loop's channel of the tracked value, its band's key,
#: the channel ``model_drift``'s bit, its unit).
QUANTITIES: dict[str, tuple[str, str, int, str]] = {
    "leakage": ("tracked_leakage_m3_per_pa_s", "leakage_m3_per_pa_s", 1, "m³/(Pa·s)"),
    "friction": ("tracked_friction_n", "friction_n", 2, "N"),
    "sensor zero": ("tracked_sensor_zero_count", "sensor_zero_count", 4, "counts"),
}


@dataclass(frozen=True)
class Quantity:
    """One tracked quantity over every pin (arrays ``rows × cols``; NaN where not measured yet)."""

    name: str
    unit: str
    #: The value the controllers run (the calibration's, or the last recalibration's).
    calibrated: npt.NDArray[np.float64]
    #: Half the band's width about it (infinite on a unit with no calibration).
    band: npt.NDArray[np.float64]
    #: What the loop measured in use.
    tracked: npt.NDArray[np.float64]
    #: Whether the tracked value left its band.
    drifted: npt.NDArray[np.bool_]

    def describe(self, x: int, y: int) -> str:
        """Pin ``(x, y)``'s tracked value against its band, in words."""
        t, c, b = self.tracked[y, x], self.calibrated[y, x], self.band[y, x]
        if not math.isfinite(t):
            return f"{self.name} not measured yet"
        digits = {"friction": 3, "sensor zero": 2}.get(self.name)
        fmt = ((lambda v: f"{v:.3g}") if digits is None else (lambda v: f"{v:.{digits}f}".rstrip("0").rstrip(".")))
        band = f" ± {fmt(b)}" if math.isfinite(b) else " (no calibration: no band)"
        ratio = f" ({t / c:.1f}× calibrated)" if self.name == "leakage" and c > 0 else ""
        return f"{self.name} {fmt(t)} {self.unit}{ratio}, calibrated {fmt(c)}{band} {self.unit}"


@dataclass(frozen=True)
class ModelTracking:
    """Every pin's tracked model (:meth:`digital_clay.Device.model_tracking`)."""

    #: Device time the channels were read at, s.
    time_s: float
    #: Whether the unit has a calibration to judge against (without one nothing drifts).
    calibrated: bool
    quantities: dict[str, Quantity]
    #: ``(x, y)`` → the names of the quantities of that pin that left their band, row-major.
    drifted_pins: dict[tuple[int, int], list[str]] = field(init=False)

    def __post_init__(self) -> None:
        out: dict[tuple[int, int], list[str]] = {}
        for name, q in self.quantities.items():
            for y, x in zip(*np.nonzero(q.drifted)):
                out.setdefault((int(x), int(y)), []).append(name)
        object.__setattr__(self, "drifted_pins", dict(sorted(out.items(), key=lambda item: (item[0][1], item[0][0]))))

    def message(self, x: int, y: int) -> str:
        """What drifted on pin ``(x, y)``, in words ('' if nothing)."""
        return "; ".join(self.quantities[n].describe(x, y) for n in self.drifted_pins.get((x, y), []))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: per quantity its arrays (null where not measured), and the drifted pins."""
        def listed(a: npt.NDArray[np.float64]) -> list[list[float | None]]:
            return [[float(v) if math.isfinite(v) else None for v in row] for row in a]

        return {"time_s": self.time_s, "calibrated": self.calibrated,
                "quantities": {n: {"unit": q.unit, "calibrated": listed(q.calibrated), "band": listed(q.band),
                                   "tracked": listed(q.tracked), "drifted": q.drifted.tolist()}
                               for n, q in self.quantities.items()},
                "drifted_pins": [{"x": x, "y": y, "quantities": names, "message": self.message(x, y)}
                                 for (x, y), names in self.drifted_pins.items()]}


def read(snapshot: Mapping[str, Any], bands: dict[str, dict[str, npt.NDArray[np.float64]]], rows: int, cols: int,
         calibrated: bool) -> ModelTracking:
    """The tracking in a loop snapshot (``DeviceRuntime.snapshot()``) with the loop's bands
    (``DeviceRuntime.tracking_bands()``)."""
    signals = snapshot["signals"]
    bits = np.asarray(signals["model_drift"]).reshape(rows, cols).astype(int)
    quantities = {}
    for name, (channel, key, bit, unit) in QUANTITIES.items():
        quantities[name] = Quantity(
            name=name, unit=unit,
            calibrated=np.asarray(bands[key]["value"], float).reshape(rows, cols),
            band=np.asarray(bands[key]["half_width"], float).reshape(rows, cols),
            tracked=np.asarray(signals[channel], float).reshape(rows, cols),
            drifted=(bits & bit) != 0)
    return ModelTracking(time_s=float(snapshot["time_s"]), calibrated=calibrated, quantities=quantities)
