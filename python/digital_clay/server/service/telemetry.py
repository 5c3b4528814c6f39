"""Telemetry: the device's state now, as one frame for ``GET /api/telemetry`` (JSON) or the
WebSocket (binary), gathered from every level: the loop's snapshot, the refresh
(:mod:`.surface`), the supply line (:mod:`.supply`), the haptic state (:mod:`.haptic`), the
finger (:mod:`.twin`), the recording (:mod:`.recording`), loop and link health
(:mod:`.runtime`, :mod:`.link`) and the pins out of service or drifted (:mod:`.cell`).

Reads ``device``, ``observers``, ``_velocity_signal``, ``height_lsb_nm``, ``mode``, ``shape_m``,
``_finger``, ``_lifting``, ``_regions``, ``_material_of``, ``record_limit_s``,
``recording_cost``, ``_recording_since``, ``_last_recording`` and ``_last_recording_s``; writes
``_seq`` (each frame's sequence number).
"""

from __future__ import annotations

import math
import time

import numpy as np

from ...units import PSI
from ..protocol import (FingerState, PinArrays, PinDetail, RecordingState, TelemetryFrame, TelemetryTrailer,
                        encode_telemetry)
from .core import CONTACT_TRUE_N, RequestError


def _mm_or_none(value: float) -> float | None:
    return None if not math.isfinite(value) else round(value * 1e3, 4)


class TelemetryService:
    """The telemetry frame (a mixin of :class:`~digital_clay.server.service.DeviceService`)."""

    # --- telemetry -----------------------------------------------------------------------

    @property
    def telemetry_seq(self) -> int:
        """The seq of the last telemetry frame built."""
        return self._seq

    def check_observer(self, observer: str) -> str:
        """``observer`` if telemetry can carry its estimates; a :class:`RequestError` listing them
        if not."""
        if observer not in self.observers:
            raise RequestError(f"observer {observer!r} is not available; observers: {', '.join(self.observers)}")
        return observer

    def telemetry_parts(self, pin: tuple[int, int] = (0, 0), observer: str = "ekf") -> tuple[TelemetryTrailer, PinArrays]:
        """The device's state now: everything but the pin arrays (with the details of ``pin``
        and the force estimates of ``observer``, see :attr:`observers`) and every pin's signals
        (SI). :meth:`telemetry` and :meth:`telemetry_binary` put them on the wire."""
        self.check_observer(observer)
        if self._lifting:
            self._free_lifted()
        snap = self.device.snapshot()
        sig = snap["signals"]
        heights = snap["heights_m"].ravel()
        target = sig["display_target_m"].ravel()
        velocity = (sig[self._velocity_signal].ravel() if self._velocity_signal
                    else np.zeros_like(heights))
        force = sig[f"force_estimate_{observer}_n"].ravel()
        valid = sig[f"force_valid_{observer}"].ravel() > 0.5  # false on sealed pins too
        true_force = sig["contact_force_n"].ravel()
        simulated = bool(np.all(np.isfinite(true_force)))
        # The surface level's judgement (a device without one: its hot area).
        touch_sensed = sig.get("touch_sensed", sig["hot_area"]).ravel() > 0.5
        contact = true_force > CONTACT_TRUE_N if simulated else touch_sensed
        x, y = pin
        i = x + self.device.cols * y
        supply_target, supply_controller, supply_lost = self._supply_now(snap)
        self._seq += 1
        recording_s = (time.monotonic() - self._recording_since if self._recording_since is not None
                       else self._last_recording_s)
        f = self._finger
        finger = (None if f is None else
                  FingerState(pins=[list(p) for p in f.pins], force_n=f.force_n,
                              depth_mm=None if f.force_n is not None else round(f.depth_m * 1e3, 4)))
        haptic_target = float(sig["haptic_target_m"].ravel()[i]) if "haptic_target_m" in sig else math.nan
        haptic_force = float(sig["haptic_force_n"].ravel()[i]) if "haptic_force_n" in sig else 0.0
        trailer = TelemetryTrailer(
            seq=self._seq,
            time_s=snap["time_s"],
            supply_psi=round(snap["line_pressure_pa"] / PSI, 3),
            supply_target_psi=supply_target,
            supply_controller=supply_controller,
            supply_lost=supply_lost,
            busy=self._busy(snap),
            refresh=self._refresh_progress(snap, heights, target),
            observer=observer,
            mode=self.mode,
            material=self.material,
            haptic=self.haptic_state(),
            finger=finger,
            pin=PinDetail(x=x, y=y, height_mm=round(heights[i] * 1e3, 4), target_mm=_mm_or_none(target[i]),
                          velocity_mm_s=round(float(velocity[i]) * 1e3, 3), force_n=round(float(force[i]), 4),
                          force_valid=bool(valid[i]),
                          true_force_n=round(float(true_force[i]), 4) if simulated else None,
                          shape_mm=round(float(self.shape_m.ravel()[i]) * 1e3, 4),
                          haptic_target_mm=_mm_or_none(haptic_target),
                          haptic_force_n=round(haptic_force, 4),
                          material=self._regions[self._material_of.ravel()[i]].material),
            loop=self.loop_health(),
            recording=RecordingState(active=self._recording_since is not None, seconds=round(recording_s, 3),
                                     limit_s=self.record_limit_s, available=self._last_recording is not None,
                                     rate_hz=round(self.recording_cost["rate_hz"], 3),
                                     bytes_per_s=round(self.recording_cost["bytes_per_s"])),
            link=self.link_health(),
            disabled_pins=self.disabled_pins(),
            drifted_pins=self.drifted_pins(snap),
        )
        pins = PinArrays(heights_m=heights, target_m=target, velocity_m_per_s=velocity, force_n=force,
                         true_force_n=true_force if simulated else None, contact=contact,
                         hot_area=sig["hot_area"].ravel() > 0.5, force_valid=valid, touch_sensed=touch_sensed)
        return trailer, pins

    def telemetry(self, pin: tuple[int, int] = (0, 0), observer: str = "ekf") -> TelemetryFrame:
        """The device's state now as JSON (``GET /api/telemetry``): :meth:`telemetry_parts` with
        the pin arrays as lists in mm, mm/s and N."""
        trailer, pins = self.telemetry_parts(pin, observer)
        return TelemetryFrame(
            **dict(trailer),
            heights_mm=(pins.heights_m * 1e3).round(4).tolist(),
            target_mm=[_mm_or_none(t) for t in pins.target_m],
            velocity_mm_s=(pins.velocity_m_per_s * 1e3).round(3).tolist(),
            force_n=pins.force_n.round(4).tolist(),
            true_force_n=None if pins.true_force_n is None else pins.true_force_n.round(4).tolist(),
            contact=pins.contact.tolist(),
            hot_area=pins.hot_area.tolist(),
            touch_sensed=pins.touch_sensed.tolist(),
        )

    def telemetry_binary(self, pin: tuple[int, int] = (0, 0), observer: str = "ekf") -> bytes:
        """The device's state now as a binary telemetry message (the WebSocket's; see
        :func:`~digital_clay.server.protocol.encode_telemetry`), heights in units of
        :attr:`height_lsb_nm`."""
        trailer, pins = self.telemetry_parts(pin, observer)
        return encode_telemetry(trailer, self.device.rows, self.device.cols, pins, self.height_lsb_nm)
