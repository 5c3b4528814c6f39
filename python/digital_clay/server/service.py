"""The device behind the server: one :class:`~digital_clay.Device` running on the wall clock,
and what the network may do with it.

The 1 kHz loop runs on its own thread in Rust. Nothing here runs inside it: commands reach it
through its lock-free queues and telemetry is read from its lock-free snapshot, so a slow
client, a large upload or a Parquet write never delays a tick. All methods are called from the
server's event-loop thread.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import shapes
from ..device import Device
from ..recording import Recording
from ..units import PSI
from .protocol import (Choice, DeviceInfo, FingerState, LoopHealth, PinDetail, RecordingState, TelemetryFrame)

#: Longest wall-clock run of the server's loop, s.
RUN_SECONDS = 1e7

#: Modes of the device today. A haptic mode plugs in here with its controller.
MODES = {
    "display": "Show the shape and hold it: a touched area is held at the shape (hot-area processor)",
    "off": "Every valve closed and every column sealed: the pins stay where they are",
}
#: Materials today: what a finger feels on the displayed shape.
MATERIALS = {
    "rigid": "The surface holds its shape under the finger as far as the pins' hydraulic force allows; "
             "a harder press pushes it down",
}

#: Contact threshold on the true contact force (simulation) and on the force estimate, N.
CONTACT_TRUE_N = 0.02
CONTACT_ESTIMATE_N = 0.15


class RequestError(ValueError):
    """A request that was understood but cannot be done; ``kind`` is its error code."""

    def __init__(self, message: str, kind: str = "invalid"):
        super().__init__(message)
        self.kind = kind


def _mm_or_none(value: float) -> float | None:
    return None if not math.isfinite(value) else round(value * 1e3, 4)


@dataclass
class _Finger:
    pins: list[tuple[int, int]]
    top_m: float
    depth_m: float


class DeviceService:
    """A device running on the wall clock with the state the network sees: the shape on
    display, the mode, the material, the simulated finger and the recording."""

    def __init__(self, device: Device, record_limit_s: float = 60.0):
        if not math.isfinite(record_limit_s) or not 1.0 <= record_limit_s <= 3600.0:
            raise ValueError(f"record_limit_s = {record_limit_s} must be in [1, 3600] s")
        self.device = device
        self.record_limit_s = float(record_limit_s)
        self.mode = "display"
        self.material = "rigid"
        self.shape_m = np.zeros((device.rows, device.cols))
        self._finger: _Finger | None = None
        self._recording_since: float | None = None
        self._last_recording: bytes | None = None
        self._last_recording_s = 0.0
        self._rate = (time.monotonic(), 0, 0.0)  # wall time, ticks, measured rate
        self._seq = 0
        names = device.signal_names
        estimator = f"velocity_estimate_{device.estimator}_m_per_s"
        self._velocity_signal = estimator if estimator in names else None
        #: Force observers whose estimates telemetry can carry (``ekf`` first).
        self.observers = sorted((n[len("force_estimate_"):-len("_n")] for n in names if n.startswith("force_estimate_")),
                                key=lambda n: (n != "ekf", n))
        stroke = device.params["pin"]["stroke_m"]
        self.info = DeviceInfo(name=device.params["device"]["name"], rows=device.rows, cols=device.cols,
                               stroke_mm=stroke * 1e3, pin_pitch_mm=device.params["device"]["pin_pitch_m"] * 1e3,
                               period_s=device.period_s, simulated=True)  # every Device today is the twin
        device.set_recording(False)

    @classmethod
    def open(cls, spec: str = "sim", rows: int = 5, cols: int = 5, seed: int = 0, **kw) -> "DeviceService":
        """A service over the device named by ``spec``: ``sim`` (the twin) or
        ``serial:PATH`` (hardware)."""
        if spec == "sim":
            return cls(Device.simulated(rows=rows, cols=cols, seed=seed), **kw)
        if spec.startswith("serial:"):
            raise ValueError(f"--device {spec}: no hardware backend exists yet (the runtime has the simulated "
                             "device only); use --device sim")
        raise ValueError(f"--device {spec!r} is not understood; use sim or serial:PATH")

    # --- lifecycle -----------------------------------------------------------------------

    def start(self) -> None:
        """Start the wall-clock loop (not recording: recordings are started on request)."""
        if not self.device.running:
            self.device.start_realtime(RUN_SECONDS, record_seconds=0.0)

    def stop(self) -> None:
        """Stop the loop, leaving the device in its safe state."""
        if self.device.running:
            self.device.stop_all()
            time.sleep(5 * self.device.period_s)
            self.device.stop_realtime()

    # --- modes and shapes ------------------------------------------------------------------

    @staticmethod
    def modes() -> list[Choice]:
        """The modes the device has."""
        return [Choice(name=k, description=v) for k, v in MODES.items()]

    @staticmethod
    def materials() -> list[Choice]:
        """The materials the device has."""
        return [Choice(name=k, description=v) for k, v in MATERIALS.items()]

    def set_mode(self, mode: str) -> dict:
        """Switch mode; ``display`` shows the last shape again."""
        if mode not in MODES:
            raise RequestError(f"mode {mode!r} is not available; modes: {', '.join(MODES)}")
        self.mode = mode
        if mode == "off":
            self.device.stop_all()
        else:
            self.device.display(self.shape_m)
        return {"mode": mode}

    def set_material(self, material: str) -> dict:
        """Choose the material."""
        if material not in MATERIALS:
            raise RequestError(f"material {material!r} is not available; materials: {', '.join(MATERIALS)}")
        self.material = material
        return {"material": material}

    def display(self, heights_m, schedule: str = "grouped", clip: bool = False) -> dict:
        """Show a shape (m, ``(rows, cols)`` or flat row-major); switches to ``display``."""
        heights = np.asarray(heights_m, dtype=float)
        if heights.ndim == 1 and heights.size == self.device.pins:
            heights = heights.reshape(self.device.rows, self.device.cols)
        elif heights.shape != (self.device.rows, self.device.cols):
            raise RequestError(f"a shape needs {self.device.pins} heights ({self.device.rows} rows × "
                               f"{self.device.cols} columns, row-major), got {heights.size}")
        try:
            result = self.device.display(heights, schedule=schedule, clip=clip)
        except (ValueError, TypeError) as e:
            raise RequestError(str(e)) from None
        self.shape_m = np.array(result["target_m"])
        self.mode = "display"
        return {"clipped": result["clipped"], "target_mm": (self.shape_m.ravel() * 1e3).round(4).tolist()}

    def primitive(self, name: str, params: dict[str, float], schedule: str = "grouped") -> dict:
        """Display a library shape; heights in mm and lengths in pins."""
        rows, cols = self.device.rows, self.device.cols
        allowed = {
            "plane": {"height_mm"},
            "ramp": {"low_mm", "high_mm"},
            "sphere_cap": {"radius_pins", "base_mm", "peak_mm"},
            "saddle": {"centre_mm", "amplitude_mm"},
            "wave": {"centre_mm", "amplitude_mm", "wavelength_pins"},
            "checkerboard": {"low_mm", "high_mm"},
            "random": {"low_mm", "high_mm", "seed"},
        }[name]
        unknown = set(params) - allowed
        if unknown:
            raise RequestError(f"{name} takes {sorted(allowed)}; got unexpected {sorted(unknown)}")
        kw = {}
        for key, value in params.items():
            if not math.isfinite(value):
                raise RequestError(f"{name}: {key} = {value} must be finite")
            if key.endswith("_mm"):
                kw[key[:-3]] = value * 1e-3
            elif key == "seed":
                kw[key] = int(value)
            else:
                kw[key] = value
        try:
            heights = getattr(shapes, name)(rows, cols, **kw)
        except (ValueError, TypeError) as e:
            raise RequestError(f"{name}: {e}") from None
        return self.display(heights, schedule=schedule, clip=True)

    def read_upload(self, kind: str, data: bytes, invert: bool = False) -> np.ndarray:
        """Heights (m) from an uploaded image (``kind="image"``, dark = low) or mesh
        (``"stl"``). Touches no device state, so it may run off the event loop."""
        if not data:
            raise RequestError(f"the {kind} upload is empty")
        rows, cols = self.device.rows, self.device.cols
        stroke = self.device.params["pin"]["stroke_m"]
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / ("upload.png" if kind == "image" else "upload.stl")
            path.write_bytes(data)
            try:
                if kind == "image":
                    return shapes.from_image(path, rows, cols, high=stroke, invert=invert)
                return shapes.from_mesh(path, rows, cols, stroke=stroke)
            except (ValueError, TypeError) as e:
                raise RequestError(str(e)) from None

    def stl(self, source: str) -> bytes:
        """The displayed target (``"target"``) or the measured surface (``"measured"``) as a
        binary STL, m."""
        if source not in ("target", "measured"):
            raise RequestError(f"source must be 'target' or 'measured', got {source!r}")
        heights = self.shape_m if source == "target" else self.device.snapshot()["heights_m"]
        pitch = self.device.params["device"]["pin_pitch_m"]
        with tempfile.TemporaryDirectory() as folder:
            path = shapes.to_stl(np.clip(heights, 0.0, None), pitch=pitch, path=Path(folder) / "shape.stl")
            return path.read_bytes()

    # --- the simulated finger -----------------------------------------------------------

    def press(self, x: int, y: int, depth_mm: float, radius_pins: float = 0.5) -> dict:
        """Press the fingertip centred on pin (x, y), ``depth_mm`` below the pin's top as it
        was when the press began (simulation only)."""
        if not self.info.simulated:
            raise RequestError("the finger is simulated: there is none on hardware", kind="unavailable")
        self.check_pin(x, y)
        if not (math.isfinite(depth_mm) and 0.0 <= depth_mm <= 20.0):
            raise RequestError(f"depth_mm = {depth_mm} must be in [0, 20] mm")
        if not (math.isfinite(radius_pins) and 0.0 <= radius_pins <= 3.0):
            raise RequestError(f"radius_pins = {radius_pins} must be in [0, 3]")
        centre_pins = None
        finger = self._finger
        if finger is None or finger.pins[0] != (x, y):
            self.release()
            heights = self.device.snapshot()["heights_m"]
            centre_pins = [(px, py) for py in range(self.device.rows) for px in range(self.device.cols)
                           if (px - x) ** 2 + (py - y) ** 2 <= radius_pins ** 2]
            top = float(max(heights[py, px] for px, py in centre_pins))
            finger = _Finger(pins=[(x, y)] + [p for p in centre_pins if p != (x, y)], top_m=top, depth_m=0.0)
        finger.depth_m = depth_mm * 1e-3
        # The pad starts at the pin top: a positive height keeps the fingertip above the floor.
        height = max(finger.top_m - finger.depth_m, 0.0)
        for pin in finger.pins:
            self.device.set_environment(pin, "finger", height=height)
        self._finger = finger
        return {"pins": [list(p) for p in finger.pins], "fingertip_mm": round(height * 1e3, 4)}

    def release(self) -> dict:
        """Lift the fingertip."""
        if self._finger is not None:
            for pin in self._finger.pins:
                self.device.set_environment(pin, "free")
        self._finger = None
        return {}

    # --- recording -------------------------------------------------------------------------

    def start_recording(self) -> dict:
        """Record every tick from now, up to the record limit (the loop runs on throughout)."""
        if self._recording_since is not None:
            raise RequestError("a recording is already under way")
        self.device.start_recording(self.record_limit_s)
        self._recording_since = time.monotonic()
        return {"limit_s": self.record_limit_s}

    def stop_recording(self) -> Recording:
        """End the recording; returns it (keep it for download with :meth:`keep_recording`)."""
        if self._recording_since is None:
            raise RequestError("no recording is under way")
        recording = self.device.stop_recording()
        self._recording_since = None
        self._last_recording_s = len(recording) * self.device.period_s
        return recording

    def keep_recording(self, recording: Recording) -> int:
        """Serialise a finished recording to Parquet for download (slow: call it off the event
        loop); returns its size, bytes."""
        with tempfile.TemporaryDirectory() as folder:
            self._last_recording = recording.save(Path(folder) / "recording.parquet").read_bytes()
        return len(self._last_recording)

    @property
    def last_recording(self) -> bytes | None:
        """The last finished recording as Parquet bytes, if any."""
        return self._last_recording

    # --- telemetry -----------------------------------------------------------------------

    def loop_health(self) -> LoopHealth:
        """Loop counters and the tick rate measured on the wall clock."""
        counters = self.device.counters()
        now = time.monotonic()
        then, ticks_then, rate = self._rate
        if now - then >= 0.5:
            rate = (counters["ticks"] - ticks_then) / (now - then)
            self._rate = (now, counters["ticks"], rate)
        return LoopHealth(rate_hz=round(rate, 1), nominal_rate_hz=1.0 / self.device.period_s,
                          ticks=counters["ticks"], overruns=counters["overruns"], skipped=counters["skipped"],
                          faults=counters["faults"], rejected=counters["rejected"], running=self.device.running)

    def check_pin(self, x: int, y: int) -> tuple[int, int]:
        """``(x, y)`` if it is a pin of the device; a :class:`RequestError` saying the range if not."""
        rows, cols = self.device.rows, self.device.cols
        if not (0 <= x < cols and 0 <= y < rows):
            raise RequestError(f"pin ({x}, {y}) is outside the device: 0 <= x < {cols}, 0 <= y < {rows}")
        return x, y

    def check_observer(self, observer: str) -> str:
        """``observer`` if telemetry can carry its estimates; a :class:`RequestError` listing them
        if not."""
        if observer not in self.observers:
            raise RequestError(f"observer {observer!r} is not available; observers: {', '.join(self.observers)}")
        return observer

    def telemetry(self, pin: tuple[int, int] = (0, 0), observer: str = "ekf") -> TelemetryFrame:
        """The device's state now, with the details of ``pin`` and the force estimates of
        ``observer`` (see :attr:`observers`)."""
        self.check_observer(observer)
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
        contact = true_force > CONTACT_TRUE_N if simulated else (valid & (force > CONTACT_ESTIMATE_N))
        x, y = pin
        i = x + self.device.cols * y
        self._seq += 1
        recording_s = (time.monotonic() - self._recording_since if self._recording_since is not None
                       else self._last_recording_s)
        finger = (None if self._finger is None else
                  FingerState(pins=[list(p) for p in self._finger.pins], depth_mm=self._finger.depth_m * 1e3))
        return TelemetryFrame(
            seq=self._seq,
            time_s=snap["time_s"],
            heights_mm=(heights * 1e3).round(4).tolist(),
            target_mm=[_mm_or_none(t) for t in target],
            velocity_mm_s=(velocity * 1e3).round(3).tolist(),
            force_n=force.round(4).tolist(),
            true_force_n=true_force.round(4).tolist() if simulated else None,
            contact=contact.tolist(),
            hot_area=(sig["hot_area"].ravel() > 0.5).tolist(),
            supply_psi=round(snap["line_pressure_pa"] / PSI, 3),
            busy=snap["busy"],
            observer=observer,
            mode=self.mode,
            material=self.material,
            finger=finger,
            pin=PinDetail(x=x, y=y, height_mm=round(heights[i] * 1e3, 4), target_mm=_mm_or_none(target[i]),
                          velocity_mm_s=round(float(velocity[i]) * 1e3, 3), force_n=round(float(force[i]), 4),
                          force_valid=bool(valid[i]),
                          true_force_n=round(float(true_force[i]), 4) if simulated else None),
            loop=self.loop_health(),
            recording=RecordingState(active=self._recording_since is not None, seconds=round(recording_s, 3),
                                     limit_s=self.record_limit_s, available=self._last_recording is not None),
        )
