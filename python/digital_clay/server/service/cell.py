"""The cell level: the pins one at a time. Which ``(x, y)`` is a pin of the device, the pins out
of service, the pins whose tracked model left its calibrated band, and recalibrating pins from
what the loop measured of them.

Reads ``device`` only: the pins' own state is the core's (:class:`digital_clay.Device`).
"""

from __future__ import annotations

import numpy as np

from ..protocol import DisabledPin, DriftedPin
from .core import RequestError


class CellService:
    """The pins one at a time (a mixin of :class:`~digital_clay.server.service.DeviceService`)."""

    def check_pin(self, x: int, y: int) -> tuple[int, int]:
        """``(x, y)`` if it is a pin of the device; a :class:`RequestError` saying the range if not."""
        rows, cols = self.device.rows, self.device.cols
        if not (0 <= x < cols and 0 <= y < rows):
            raise RequestError(f"pin ({x}, {y}) is outside the device: 0 <= x < {cols}, 0 <= y < {rows}")
        return x, y

    def disabled_pins(self) -> list[DisabledPin]:
        """The pins out of service (:meth:`digital_clay.Device.disable_pin`), with why."""
        pins = sorted(self.device.disabled_pins.items(), key=lambda item: (item[0][1], item[0][0]))  # row-major
        return [DisabledPin(x=x, y=y, reason=why) for (x, y), why in pins]

    def drifted_pins(self, snapshot: dict | None = None) -> list[DriftedPin]:
        """The pins whose tracked model left its calibrated band
        (:meth:`digital_clay.Device.model_tracking`), row-major, with what and in words; from
        ``snapshot`` (the loop's, already read) if given."""
        if not hasattr(self.device, "model_tracking"):
            return []  # a coordinator of tiles: each tile's own server follows its pins
        if snapshot is not None and not np.any(snapshot["signals"].get("model_drift", 0)):
            return []
        tracking = self.device.model_tracking(snapshot)
        return [DriftedPin(x=x, y=y, quantities=names, message=tracking.message(x, y))
                for (x, y), names in tracking.drifted_pins.items()]

    def recalibrate_pins(self, pins: list[tuple[int, int]] | None, quantities: str) -> dict:
        """Give pins what the loop measured of them, while the device runs
        (:meth:`digital_clay.Device.recalibrate_pins`): the drifted ones by default. A pin
        outside the device is not found (404); a measured value outside what a pin can have
        changes no pin (409)."""
        rows, cols = self.device.rows, self.device.cols
        for x, y in pins or []:
            if not (0 <= x < cols and 0 <= y < rows):
                raise RequestError(f"pin ({x}, {y}) is outside the device: 0 <= x < {cols}, 0 <= y < {rows}",
                                   kind="not_found", status=404)
        try:
            taken = self.device.recalibrate_pins(pins, quantities=quantities)
        except ValueError as e:
            raise RequestError(str(e), kind="unavailable", status=409) from None
        return {"recalibrated": [{"x": x, "y": y, "values": values} for (x, y), values in taken.items()],
                "message": (f"{len(taken)} pin{'s' if len(taken) != 1 else ''} recalibrated from what was "
                            "measured in use" if taken else "nothing to recalibrate: no pin asked has a "
                            "measured value" + (" that left its band" if quantities == "drifted" else ""))}
