"""The twin's environment as the network drives it: the simulated finger, pressing pins by depth
or with a human finger's force, and releasing them (a force press lifts before the pins are
freed). Simulation only: refused on hardware.

Reads ``device`` and ``info``; writes ``_finger`` (the press under way, which telemetry and
STOP ALL read) and ``_lifting`` (the pins a released force press still lifts, freed by
:meth:`FingerService._free_lifted`, which telemetry and the runtime's stop also call).
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass

from ..protocol import MAX_PRESS_DEPTH_MM, MAX_PRESS_FORCE_N, MAX_PRESS_RAMP_S
from .core import RequestError

#: A force press's release: the hand lifts with this force (N, up) for this long (s), then the
#: pins are freed.
LIFT_FORCE_N = 0.3
LIFT_S = 0.25


@dataclass
class _Finger:
    pins: list[tuple[int, int]]
    top_m: float
    depth_m: float
    radius_pins: float = 0.5
    #: The hand's push (N, all pins together) of a force press; None for a depth press.
    force_n: float | None = None


class FingerService:
    """The simulated finger (a mixin of :class:`~digital_clay.server.service.DeviceService`)."""

    # --- the simulated finger -----------------------------------------------------------

    def press(self, x: int, y: int, depth_mm: float | None = None, radius_pins: float = 0.5,
              force_n: float | None = None, ramp_s: float = 0.0) -> dict:
        """Press the fingertip centred on pin (x, y) (simulation only), either ``depth_mm``
        below the pin's top as it was when the press began (the fingertip goes where it is
        told), or pushing with ``force_n`` N (a human finger, the twin's ``hand``: a fingertip
        mass pushed by the hand through its pad; the force is shared by the pins under the
        fingertip), reached over ``ramp_s`` s from the finger's present force (0 for a new
        press) in a straight line. Pressing the same pin again moves the fingertip or changes
        the force."""
        if not self.info.simulated:
            raise RequestError("the finger is simulated: there is none on hardware", kind="unavailable", status=409)
        self.check_pin(x, y)
        self.check_running()
        if (depth_mm is None) == (force_n is None):
            raise RequestError(f"a press takes exactly one of depth_mm (fingertip travel, mm, in [0, "
                               f"{MAX_PRESS_DEPTH_MM:g}]) or force_n (the finger's push, N, in [0, "
                               f"{MAX_PRESS_FORCE_N:g}])")
        if depth_mm is not None and not (math.isfinite(depth_mm) and 0.0 <= depth_mm <= MAX_PRESS_DEPTH_MM):
            raise RequestError(f"depth_mm = {depth_mm} must be in [0, {MAX_PRESS_DEPTH_MM:g}] mm")
        if force_n is not None and not (math.isfinite(force_n) and 0.0 <= force_n <= MAX_PRESS_FORCE_N):
            raise RequestError(f"force_n = {force_n} must be in [0, {MAX_PRESS_FORCE_N:g}] N (pushing down)")
        if not (math.isfinite(radius_pins) and 0.0 <= radius_pins <= 3.0):
            raise RequestError(f"radius_pins = {radius_pins} must be in [0, 3]")
        if not (math.isfinite(ramp_s) and 0.0 <= ramp_s <= MAX_PRESS_RAMP_S):
            raise RequestError(f"ramp_s = {ramp_s} must be in [0, {MAX_PRESS_RAMP_S:g}] s (0: the force at once)")
        if ramp_s > 0.0 and force_n is None:
            raise RequestError("ramp_s is for a force press (force_n); a depth press goes where it is told at once")
        self._free_lifted()
        by_force = force_n is not None
        finger = self._finger
        if (finger is None or finger.pins[0] != (x, y) or finger.radius_pins != radius_pins
                or (finger.force_n is not None) != by_force):
            self.release(lift=finger is not None and finger.force_n is not None and finger.pins[0] != (x, y))
            heights = self.device.snapshot()["heights_m"]
            centre_pins = [(px, py) for py in range(self.device.rows) for px in range(self.device.cols)
                           if (px - x) ** 2 + (py - y) ** 2 <= radius_pins ** 2]
            top = float(max(heights[py, px] for px, py in centre_pins))
            finger = _Finger(pins=[(x, y)] + [p for p in centre_pins if p != (x, y)], top_m=top, depth_m=0.0,
                             radius_pins=radius_pins)
        for pin in finger.pins:
            self._lifting.pop(pin, None)
        if by_force:
            # Each change puts a new hand on the pins (its fingertip at rest on them): only a
            # change of force is sent, so repeated presses do not restart it.
            if finger.force_n != force_n:
                share = 1.0 / len(finger.pins)
                start = 0.0 if finger.force_n is None else finger.force_n
                push: float | tuple[list[float], list[float]] = (
                    ([0.0, ramp_s], [start * share, force_n * share]) if ramp_s > 0.0 else force_n * share)
                for pin in finger.pins:
                    self.device.set_environment(pin, "hand", force=push)
            finger.force_n = float(force_n)
            self._finger = finger
            return {"pins": [list(p) for p in finger.pins], "force_n": finger.force_n}
        finger.depth_m = depth_mm * 1e-3
        # The pad starts at the pin top: a positive height keeps the fingertip above the floor.
        height = max(finger.top_m - finger.depth_m, 0.0)
        for pin in finger.pins:
            self.device.set_environment(pin, "finger", height=height)
        self._finger = finger
        return {"pins": [list(p) for p in finger.pins], "fingertip_mm": round(height * 1e3, 4)}

    def release(self, lift: bool = True) -> dict:
        """Lift the fingertip. A force press lifts: the hand pulls up with
        :data:`LIFT_FORCE_N` for :data:`LIFT_S`, then the pins are freed (``lift=False``: freed
        at once); a depth press frees its pins at once."""
        finger, self._finger = self._finger, None
        if finger is None:
            return {}
        if finger.force_n is None or not lift:
            for pin in finger.pins:
                self.device.set_environment(pin, "free")
            return {"freed": [list(p) for p in finger.pins]}
        due = time.monotonic() + LIFT_S
        for pin in finger.pins:
            self.device.set_environment(pin, "hand", force=-LIFT_FORCE_N)
            self._lifting[pin] = due
        try:
            asyncio.get_running_loop().call_later(LIFT_S + 0.01, self._free_lifted)
        except RuntimeError:
            pass  # no event loop here: freed by the next press, release or telemetry
        return {"lifting": [list(p) for p in finger.pins], "free_in_s": LIFT_S}

    def _free_lifted(self, force: bool = False) -> None:
        """Free the pins whose lift is over (every lifted pin with ``force``)."""
        now = time.monotonic()
        for pin, due in list(self._lifting.items()):
            if force or now >= due:
                del self._lifting[pin]
                self.device.set_environment(pin, "free")
