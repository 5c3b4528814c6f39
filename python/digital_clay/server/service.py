"""The device behind the server: one :class:`~digital_clay.Device` running on the wall clock,
and what the network may do with it.

The 1 kHz loop runs on its own thread in Rust. Nothing here runs inside it: commands reach it
through its lock-free queues and telemetry is read from its lock-free snapshot, so a slow
client, a large upload or a Parquet write never delays a tick. All methods are called from the
server's event-loop thread.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import math
import os
import re
import secrets
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import haptics, shapes
from .._devices import load_device
from ..device import Device
from ..units import PSI
from .protocol import (LINK_FAULTS_SHOWN, MAX_PRESS_DEPTH_MM, MAX_PRESS_FORCE_N, MAX_PRESS_RAMP_S, Choice,
                       DeviceFault, DeviceInfo, DeviceStatus, DisabledPin, DriftedPin, FingerState, HapticChoice, HapticInfo,
                       HapticParamSpec, HapticState, LinkHealth,
                       LoopHealth, MaterialState, ParamSpec, PinDetail, PrimitiveSpec, RecordingState,
                       RefreshProgress, Region,
                       PinArrays, SupplySpec, SupplyState, TelemetryFrame, TelemetryTrailer, encode_telemetry,
                       height_lsb_nm)

#: Lowest raised Braille dot, m (two of the sensor's 0.25 mm counts: one a finger can feel).
BRAILLE_MIN_RAISED_M = 0.5e-3

#: Longest wall-clock run of the server's loop, s.
RUN_SECONDS = 1e7

#: The surface's modes. How a touched pin answers a finger is the haptic mode
#: (:data:`digital_clay.haptics.MODES`), with its materials (:data:`digital_clay.haptics.MATERIALS`).
MODES = {
    "display": "Show the shape and hold it: a touched area is rendered by the haptic mode (hot-area processor)",
    "off": "Every valve closed and every column sealed: the pins stay where they are",
}

#: A force press's release: the hand lifts with this force (N, up) for this long (s), then the
#: pins are freed.
LIFT_FORCE_N = 0.3
LIFT_S = 0.25

#: What each supply-pressure controller of the device is (:attr:`Device.SUPPLY_CONTROLLERS`).
SUPPLY_CONTROLLERS = {
    "default": "The line model inverted: fast and robust",
    "thesis": "The thesis' law: feed-forward on the inlet, PI on the outlet (eq. 6.12-6.15)",
}

#: Library shapes in the order offered and the options each takes over the network (heights
#: in mm, lengths in pins); defaults come from :mod:`digital_clay.shapes`.
PRIMITIVE_PARAMS = {
    "sphere_cap": ("peak_mm", "base_mm", "radius_pins"),
    "saddle": ("centre_mm", "amplitude_mm"),
    "ramp": ("low_mm", "high_mm"),
    "wave": ("centre_mm", "amplitude_mm", "wavelength_pins"),
    "checkerboard": ("low_mm", "high_mm"),
    "random": ("low_mm", "high_mm", "seed"),
    "plane": ("height_mm",),
}

#: Contact threshold on the true contact force (simulation), N. On hardware a pin is in contact
#: where the surface level senses a touch.
CONTACT_TRUE_N = 0.02

#: Wall-clock window over which the loop's recent overruns and skipped periods are counted, s.
LOOP_WINDOW_S = 5.0
#: The loop is behind when it runs below this fraction of its nominal rate, skips a period, or
#: starts more than this fraction of its ticks late (overruns) within the window.
BEHIND_RATE_FRACTION = 0.95
BEHIND_OVERRUN_FRACTION = 0.01

#: Longest file name of an upload quoted back in a message, characters.
MAX_NAME_CHARS = 80

#: How long the start waits for a device on a serial link to report its watchdog's latch, s.
RESUME_WAIT_S = 0.5
#: A link that brought no frame for this long is reported as not receiving, s.
LINK_SILENT_S = 0.25


class RequestError(ValueError):
    """A request that was understood but cannot be done; ``kind`` is its error code and
    ``status`` the HTTP status it is answered with."""

    def __init__(self, message: str, kind: str = "invalid", status: int = 400):
        super().__init__(message)
        self.kind = kind
        self.status = status


#: Arrays of at least this many pins start served with every column sealed (see
#: :meth:`DeviceService.open`).
LARGE_ARRAY_PINS = 2048
#: The most a served recording takes per second, bytes: a large array records one tick in as
#: many as keeps it under this (the page shows the rate before a recording starts).
RECORD_BYTES_PER_S = 8 << 20
#: Arrays with more pins than this record only what a replay shows, beside the per-pin columns.
RECORD_ALL_CHANNELS_PINS = 400
#: The controller channels a large array's recording keeps (those the page's replay draws).
REPLAY_CHANNELS = ("display_target_m", "force_estimate_ekf_n", "hot_area")


class LoopWatch:
    """The loop's counters over a sliding window of wall time: the tick rate over the last
    second, the overruns and skipped periods of the last :data:`LOOP_WINDOW_S`, and whether the
    loop is falling behind (see :data:`BEHIND_RATE_FRACTION`)."""

    def __init__(self, nominal_rate_hz: float):
        self.nominal_rate_hz = float(nominal_rate_hz)
        self._samples: deque[tuple[float, int, int, int]] = deque()  # wall time, ticks, overruns, skipped

    def update(self, now: float, counters: dict) -> dict:
        """Take the counters read at wall time ``now`` (s); returns ``rate_hz``,
        ``overruns_recent``, ``skipped_recent``, ``window_s`` (the span they were counted
        over, s) and ``behind``."""
        sample = (now, int(counters["ticks"]), int(counters["overruns"]), int(counters["skipped"]))
        if not self._samples or now - self._samples[-1][0] >= 0.1:
            self._samples.append(sample)
        while len(self._samples) > 1 and now - self._samples[1][0] >= LOOP_WINDOW_S:
            self._samples.popleft()
        t0, ticks0, overruns0, skipped0 = self._samples[0]
        window = now - t0
        # The rate over the last second: the newest sample at least a second old, or the oldest.
        last_second = next((x for x in reversed(self._samples) if now - x[0] >= 1.0), self._samples[0])
        span = now - last_second[0]
        rate = (sample[1] - last_second[1]) / span if span >= 0.5 else None
        overruns = sample[2] - overruns0
        skipped = sample[3] - skipped0
        ticks = sample[1] - ticks0
        behind = (skipped > 0 or (rate is not None and rate < BEHIND_RATE_FRACTION * self.nominal_rate_hz)
                  or (ticks > 0 and overruns > BEHIND_OVERRUN_FRACTION * ticks))
        return {"rate_hz": round(rate if rate is not None else 0.0, 1),
                "overruns_recent": overruns, "skipped_recent": skipped, "window_s": round(window, 2),
                "behind": bool(behind)}


def upload_name(name: str | None, kind: str) -> str:
    """How a message names an uploaded file: its own base name as the browser gave it (no
    folders, no control characters, at most :data:`MAX_NAME_CHARS`), or "the uploaded image",
    "the uploaded STL" or "the uploaded recording" by ``kind``."""
    if name:
        name = re.sub(r"[\x00-\x1f\x7f]", "", name.replace("\\", "/").rsplit("/", 1)[-1]).strip()
    if not name:
        return {"image": "the uploaded image", "recording": "the uploaded recording"}.get(kind, "the uploaded STL")
    return name if len(name) <= MAX_NAME_CHARS else name[:MAX_NAME_CHARS - 1] + "…"


def _mm(value_m: float) -> str:
    """A height in metres written in mm, as a person reads it (60 mm, 23.75 mm, nan)."""
    return f"{value_m * 1e3:.6g}" if math.isfinite(value_m) else str(value_m)


def heights_problem(heights_m: np.ndarray, stroke_m: float, cols: int, finite_only: bool = False,
                    field: str = "heights_mm", where: str = "") -> str | None:
    """What is wrong with the heights of a shape (m, flat row-major or ``(rows, cols)``), in mm
    and naming the first pin at fault (pin (x, y), ``field[i]``), or None: a height that is not
    a finite number, or (unless ``finite_only``) one outside the stroke. ``where`` is put before
    the pin ("frame 2, ")."""
    flat = np.asarray(heights_m, dtype=float).ravel()
    stroke = f"[0, {stroke_m * 1e3:g}] mm (the stroke)"
    bad = np.flatnonzero(~np.isfinite(flat))
    if bad.size:
        i = int(bad[0])
        return (f"{where}pin ({i % cols}, {i // cols}) ({field}[{i}]) is not a number ({flat[i]}): every height is a "
                f"number of mm in {stroke}")
    if finite_only:
        return None
    out = np.flatnonzero((flat < 0.0) | (flat > stroke_m))
    if out.size:
        i = int(out[0])
        more = f"; {out.size} of {flat.size} pins are outside it" if out.size > 1 else ""
        return (f"{where}pin ({i % cols}, {i // cols}) ({field}[{i}]) = {_mm(flat[i])} mm is outside the stroke: "
                f"every height must be in {stroke}{more}")
    return None


#: The range a shape function of :mod:`digital_clay.shapes` refuses, as it says it (metres).
_SHAPE_RANGE = re.compile(r"heights must be in \[0, [^\]]+\] m; got \[([^,\]]+), ([^\]]+)\]")


def _looks_like_stl(data: bytes) -> bool:
    """Whether ``data`` is an STL file: binary (an 80-byte header, a triangle count, 50 bytes a
    triangle, to the byte) or text beginning with ``solid``."""
    if len(data) >= 84 and 84 + 50 * int.from_bytes(data[80:84], "little") == len(data):
        return True
    head = data[:512].lstrip()
    if not head[:5].lower() == b"solid":
        return False
    try:
        head.decode("ascii")
    except UnicodeDecodeError:
        return False
    return True


def _mm_or_none(value: float) -> float | None:
    return None if not math.isfinite(value) else round(value * 1e3, 4)


@dataclass
class _Finger:
    pins: list[tuple[int, int]]
    top_m: float
    depth_m: float
    radius_pins: float = 0.5
    #: The hand's push (N, all pins together) of a force press; None for a depth press.
    force_n: float | None = None


def _catalog(table: dict[str, dict], stroke_m: float | None = None) -> list[HapticChoice]:
    """The catalog's entries as the network lists them; heights of a mode (unit m) end at the
    stroke (``stroke_m``), which the core enforces."""
    out = []
    for name, entry in table.items():
        params = []
        for q in entry["params"]:
            high = min(q["max"], stroke_m) if stroke_m is not None and q["unit"] == "m" else q["max"]
            params.append(HapticParamSpec(name=q["name"], unit=q["unit"], default=q["default"], min=q["min"],
                                          max=high, doc=q["doc"]))
        out.append(HapticChoice(name=name, description=entry["doc"], params=params))
    return out


class DeviceService:
    """A device running on the wall clock with the state the network sees: the shape on
    display, the mode, the material, the simulated finger and the recording. ``port`` names
    the serial port of a device on a link."""

    def __init__(self, device: Device, record_limit_s: float = 60.0, port: str | None = None,
                 record_dir: str | os.PathLike | None = None):
        if not math.isfinite(record_limit_s) or not 1.0 <= record_limit_s <= 3600.0:
            raise ValueError(f"record_limit_s = {record_limit_s} must be in [1, 3600] s")
        self.device = device
        #: The teleoperation link beside this device (:class:`digital_clay.teleop.operator.TeleopLink`), if any.
        self.teleop = None
        #: Where recordings stream as they are taken (a crash or a kill leaves them readable).
        self.record_dir = Path(record_dir) if record_dir else Path(tempfile.mkdtemp(prefix="dclay-recordings-"))
        #: Whether the operator chose the folder (``--record-dir``): only then is its path told to clients.
        self._record_dir_chosen = bool(record_dir)
        self.record_dir.mkdir(parents=True, exist_ok=True)
        self._recording_path: Path | None = None
        self.record_limit_s = float(record_limit_s)
        self.mode = "display"
        self.shape_m = np.zeros((device.rows, device.cols))
        self._finger: _Finger | None = None
        #: Pins lifted by a released force press, and when they are freed (monotonic s).
        self._lifting: dict[tuple[int, int], float] = {}
        #: Materials given, in order, and the index of the one each pin has. Every pin starts on
        #: the catalog's elastic material, given here so that what is reported is what is in force.
        default = haptics.MATERIALS["elastic"]
        device.set_material("elastic")
        self._regions: list[MaterialState] = [MaterialState(
            material="elastic", params=haptics.named(haptics.MATERIALS, "elastic", [q["default"] for q in default["params"]]),
            region=Region(x=0, y=0, width=device.cols, height=device.rows))]
        self._material_of = np.zeros((device.rows, device.cols), dtype=int)
        self._refresh_asked_s = -math.inf
        #: Pins on target when the refresh under way was taken by the loop (its progress is
        #: counted from there), and whether a planned refresh is being planned.
        self._refresh_on_at_ask: int | None = None
        self._was_busy = False
        #: Planned displays searching for their plans (worker threads), under its lock.
        self._planning = 0
        self._planning_lock = threading.Lock()
        self._recording_since: float | None = None
        self._recordings_started = 0
        #: The last finished recording, as a Parquet file in the record folder.
        self._last_recording: Path | None = None
        self._last_recording_s = 0.0
        self.recording_cost = self._configure_recording()
        self._watch = LoopWatch(1.0 / device.period_s)
        #: This server's session, new each time it starts (the hello tells clients).
        self.session = secrets.token_hex(8)
        self._seq = 0
        self._started = False
        #: The link's frame count last seen and when it last changed (monotonic s).
        self._frames_seen = (-1, time.monotonic())
        names = device.signal_names
        estimator = f"velocity_estimate_{device.estimator}_m_per_s"
        self._velocity_signal = estimator if estimator in names else None
        #: Force observers whose estimates telemetry can carry (``ekf`` first).
        self.observers = sorted((n[len("force_estimate_"):-len("_n")] for n in names if n.startswith("force_estimate_")),
                                key=lambda n: (n != "ekf", n))
        stroke = device.params["pin"]["stroke_m"]
        #: Supply setpoints taken, psi gauge: the device's range (Pa) rounded inwards to 0.01 psi,
        #: so that both ends as written are taken.
        self.supply_min_psi = math.ceil(device.params["supply_line"]["holding_pressure_pa"] / PSI * 100 - 1e-9) / 100
        self.supply_max_psi = math.floor(device.params["supply"]["supply_pressure_pa"] / PSI * 100 + 1e-9) / 100
        self._supply_controller: str | None = None
        self.info = DeviceInfo(name=device.params["device"]["name"], rows=device.rows, cols=device.cols,
                               stroke_mm=stroke * 1e3, pin_pitch_mm=device.params["device"]["pin_pitch_m"] * 1e3,
                               period_s=device.period_s, simulated=device.is_simulated,
                               port=None if device.is_simulated else port,
                               velocity_estimator=device.estimator if self._velocity_signal else None)
        #: The height scale of binary telemetry, nm per count (the stroke fits in 16 bits).
        self.height_lsb_nm = height_lsb_nm(stroke)
        device.set_recording(False)

    @classmethod
    def open(cls, spec: str = "sim", rows: int | None = None, cols: int | None = None, seed: int = 0,
             twin: str | None = None, **kw) -> "DeviceService":
        """A service over the device named by ``spec``: ``sim`` (the twin of the gt-5x5), the
        name of a device file (``gt-100x100``, or a ``.toml`` path; its twin, of the file's size)
        or ``serial:PATH`` (hardware). ``rows``/``cols`` default to the device file's. ``twin``
        (a device name or ``.toml`` path) gives the twin a file of its own: the controllers run
        ``spec``'s (e.g. a calibration), the twin the unit it was taken on."""
        if twin is not None and spec.startswith("serial:"):
            raise ValueError("--twin is for a simulated device, not serial:PATH")
        if spec.startswith("serial:"):
            path = spec[len("serial:"):]
            if not path:
                raise ValueError("--device serial:PATH needs the port's path, e.g. serial:/dev/ttyACM0")
            try:
                device = Device.serial(path, rows=rows, cols=cols)
            except RuntimeError as e:
                raise ValueError(f"--device {spec}: {e}") from None
            return cls(device, port=path, **kw)
        name = "gt-5x5" if spec == "sim" else spec
        try:
            size = load_device(name)["device"]
        except (ValueError, FileNotFoundError) as e:
            raise ValueError(f"--device {spec!r} is not understood: {e}; use sim or serial:PATH, or a device "
                             "name (devices/NAME.toml)") from None
        try:
            device = Device.simulated(rows=rows or size["rows"], cols=cols or size["cols"], device=name, seed=seed,
                                      twin=twin)
        except (ValueError, FileNotFoundError) as e:
            raise ValueError(f"--twin {twin!r} is not understood: {e}") from None
        if device.pins >= LARGE_ARRAY_PINS:
            # A fresh twin's pins sit on open adapters, every row sharing its channel, which
            # the twin integrates at full fidelity (≈25 ms a tick at 100×100). Sealed, at rest,
            # they cost nanometres of creep: the loop keeps real time until a shape is shown.
            device.open_loop([0.0] * device.rows, column_open=[False] * device.cols)
            device.run(0.05)
            # Served, the twin, the server and the page share the machine's cores: the stack
            # keeps to the loop's thread (on two cores a second stack thread took the page's
            # frames; docs/performance.md).
            device.set_stack_threads(1)
        return cls(device, **kw)

    # --- lifecycle -----------------------------------------------------------------------

    def start(self) -> None:
        """Start the wall-clock loop (not recording: recordings are started on request). A
        device on a serial link resumes from its watchdog (see :meth:`_resume`)."""
        if not self.device.running:
            self.device.start_realtime(RUN_SECONDS, record_seconds=0.0)
            self._started = True
            if not self.info.simulated:
                self._resume()

    def check_running(self) -> None:
        """A :class:`RequestError` (409) once the started loop has stopped (on a serial link:
        the link was lost and not restored in time), since nothing would carry a command to the
        device."""
        if not self._started or self.device.running:
            return
        if self.info.simulated:
            why = "the loop has stopped"
        else:
            failed = self.device.counters().get("device_faults", 0)
            why = (f"the loop has stopped: the link to the device on {self.info.port} was lost and not restored in "
                   f"time ({failed} ticks could not read or write it); the device's watchdog holds it in its safe "
                   "state")
        raise RequestError(f"{why}. Restart the server once the device is back", kind="unavailable", status=409)

    def _resume(self) -> None:
        """Clear the watchdog latch of a device on a serial link that tripped while its port was
        opened and the loop did not feed it yet (or while no host ran), as :meth:`Device.run`
        does when it resumes: the loop feeds it from now on. Only a watchdog latch, never an
        emergency stop; the trip stays in the device's fault log."""
        deadline = time.monotonic() + RESUME_WAIT_S
        while time.monotonic() < deadline:
            status = self.device.link_health()["status"]
            if status["watchdog"] and not status["estop"]:
                self.device.clear_device_fault()
                return
            time.sleep(0.01)

    def stop(self) -> None:
        """Stop the loop, leaving the device in its safe state."""
        self.stop_animation()
        self._free_lifted(force=True)
        if self.device.running:
            self.device.stop_all()
            time.sleep(5 * self.device.period_s)
            self.device.stop_realtime()

    # --- modes and shapes ------------------------------------------------------------------

    @staticmethod
    def modes() -> list[Choice]:
        """The surface's modes."""
        return [Choice(name=k, description=v) for k, v in MODES.items()]

    def haptic_modes(self) -> list[HapticChoice]:
        """The haptic modes the device has, with their parameters (SI) and the largest push each
        resists on this device (:func:`digital_clay.haptics.resistance`)."""
        modes = _catalog(haptics.MODES, self.device.params["pin"]["stroke_m"])
        limits = getattr(self.device, "push_limits", None)  # a tiled coordinator has no line of its own
        in_force = self.haptic_state()
        for mode in modes if limits is not None else ():
            # The mode in force with its parameters (impedance's largest pressure), the others at their defaults.
            params = in_force.params if in_force.mode == mode.name else None
            r = haptics.resistance(mode.name, limits, params)
            mode.resists, mode.max_force_n = r["text"], r["max_force_n"]
        return modes

    @staticmethod
    def materials() -> list[HapticChoice]:
        """The materials the device has, with their parameters (SI)."""
        return _catalog(haptics.MATERIALS)

    def set_mode(self, mode: str) -> dict:
        """Switch the surface's mode; ``display`` shows the last shape again, ``off`` closes every
        valve and seals every column (the safe state). The haptic mode is kept either way."""
        if mode not in MODES:
            raise RequestError(f"mode {mode!r} is not available; modes: {', '.join(MODES)}")
        self.check_running()
        # An animation ends first, so that no frame is queued after the safe state.
        self.stop_animation()
        self.mode = mode
        if mode == "off":
            self.device.stop_all()
            self.release_supply()
        else:
            self.device.display(self.shape_m)
            self._asked_refresh()
        return {"mode": mode}

    # --- the haptic level -------------------------------------------------------------------

    @staticmethod
    def _values(kind: str, table: dict[str, dict], name: str, params: dict) -> dict:
        """``params`` checked where the core does not: a flag must be true/false (or 1/0). An
        unknown name is left for the core to refuse."""
        if name not in table:
            return params
        units = {q["name"]: q["unit"] for q in table[name]["params"]}
        for key, value in params.items():
            if units.get(key) == "flag" and not (isinstance(value, bool) or value in (0, 1)):
                raise RequestError(f"{kind} {name!r}: {key} is a flag: true or false (or 1/0), got {value!r}")
            if units.get(key) not in (None, "flag") and isinstance(value, bool):
                raise RequestError(f"{kind} {name!r}: {key} is a number ({units[key]}), got {value!r}")
        return params

    @staticmethod
    def _refused(error: Exception, table: dict[str, dict], name: str) -> RequestError:
        """The core's refusal as a request error, with the unit of the parameter it names."""
        message = str(error)
        match = re.search(r":\s*(\w+) = \S+ is not allowed", message)
        units = {q["name"]: q["unit"] for q in table.get(name, {}).get("params", [])}
        if match and match.group(1) in units and message.rstrip().endswith("]"):
            message = f"{message.rstrip()} {units[match.group(1)]}"
        return RequestError(message)

    def haptic_state(self) -> HapticState:
        """The haptic mode in force with its parameters, and the materials of the surface."""
        mode = self.device.mode
        return HapticState(mode=mode["name"], params=mode["params"], regions=list(self._regions))

    def haptic_info(self) -> HapticInfo:
        """The haptic catalog and what is in force (see :class:`HapticInfo`)."""
        return HapticInfo(**self.haptic_state().model_dump(), modes=self.haptic_modes(), materials=self.materials())

    def set_haptic_mode(self, mode: str, params: dict | None = None) -> dict:
        """Render touches with haptic ``mode`` and its ``params`` (SI by name, flags as bools;
        the rest at their defaults). A bad name or value is refused with the core's message and
        the mode in force stays."""
        params = self._values("haptic mode", haptics.MODES, mode, dict(params or {}))
        self.check_running()
        try:
            self.device.set_mode(mode, **params)
        except (ValueError, TypeError) as e:
            raise self._refused(e, haptics.MODES, mode) from None
        now = self.device.mode
        return {"mode": now["name"], "params": now["params"]}

    @property
    def material(self) -> str:
        """The material last given."""
        return self._regions[-1].material

    def set_material(self, material: str, params: dict | None = None, region: dict | None = None) -> dict:
        """Give the pins of ``region`` (``{"x", "y", "width", "height"}`` in pins; the whole
        surface by default) ``material`` with its ``params`` (SI by name). Refused with the
        core's message on a bad name or value; nothing changes then."""
        params = self._values("material", haptics.MATERIALS, material, dict(params or {}))
        rows, cols = self.device.rows, self.device.cols
        if region is None:
            x, y, w, h = 0, 0, cols, rows
        else:
            x, y, w, h = (region[k] for k in ("x", "y", "width", "height"))
            if not (0 <= x < cols and 0 <= y < rows and w >= 1 and h >= 1 and x + w <= cols and y + h <= rows):
                raise RequestError(f"region x={x}, y={y}, width={w}, height={h} is not on the device: it needs "
                                   f"0 <= x, x + width <= {cols}, 0 <= y, y + height <= {rows}, width and height "
                                   "at least 1 (pins)")
        self.check_running()
        try:
            self.device.set_material(material, region=(x, y, w, h), **params)
        except (ValueError, TypeError) as e:
            raise self._refused(e, haptics.MATERIALS, material) from None
        values = haptics.parameter_values("material", haptics.MATERIALS, material, params)
        given = MaterialState(material=material, params=haptics.named(haptics.MATERIALS, material, values),
                              region=Region(x=x, y=y, width=w, height=h))
        self._regions.append(given)
        self._material_of[y:y + h, x:x + w] = len(self._regions) - 1
        # Keep only the regions still felt somewhere (at most one per pin).
        kept = sorted(set(self._material_of.ravel().tolist()))
        self._regions = [self._regions[k] for k in kept]
        self._material_of = np.searchsorted(kept, self._material_of)
        return {"material": material, "params": given.params, "region": given.region.model_dump()}

    def stop_all(self) -> dict:
        """Everything to the safe state at once: the finger lifted and the mode ``off`` (every
        valve closed, every column sealed). Shapes are refused until the mode is ``display``
        again. Once the loop has stopped the device is in its safe state already: only the mode
        changes."""
        if self._started and not self.device.running:
            self._finger = None
            self.mode = "off"
            return {"mode": "off", "loop": "stopped"}
        self.release()
        self.set_mode("off")
        return {"mode": "off"}

    def check_display(self) -> None:
        """A :class:`RequestError` if the mode does not take shapes (``off`` is the safe state,
        left only by an explicit mode change)."""
        if self.mode != "display":
            raise RequestError(f"the mode is {self.mode!r} (every valve closed, every column sealed), so no "
                               "shape is shown: switch the mode to 'display' first, which shows the last shape",
                               kind="unavailable", status=409)

    def display(self, heights_m, schedule: str = "grouped", clip: bool = False) -> dict:
        """Show a shape (m, ``(rows, cols)`` or flat row-major), ending an animation. Refused
        while the mode is ``off`` (see :meth:`check_display`)."""
        self.check_display()
        self.check_running()
        self.stop_animation()
        heights = np.asarray(heights_m, dtype=float)
        if heights.ndim == 1 and heights.size == self.device.pins:
            heights = heights.reshape(self.device.rows, self.device.cols)
        elif heights.shape != (self.device.rows, self.device.cols):
            raise RequestError(f"a shape needs {self.device.pins} heights ({self.device.rows} rows × "
                               f"{self.device.cols} columns, row-major), got {heights.size}")
        problem = heights_problem(heights, self.device.params["pin"]["stroke_m"], self.device.cols, finite_only=clip)
        if problem:
            raise RequestError(problem)
        # The planned schedule searches for its plan first (seconds on a wide array, on a worker
        # thread): telemetry says so meanwhile.
        planned = schedule == "planned"
        if planned:
            with self._planning_lock:
                self._planning += 1
        try:
            result = self.device.display(heights, schedule=schedule, clip=clip)
        except (ValueError, TypeError) as e:
            raise RequestError(str(e)) from None
        finally:
            if planned:
                with self._planning_lock:
                    self._planning -= 1
        self._asked_refresh()
        self.shape_m = np.array(result["target_m"])
        return {"clipped": result["clipped"], "target_mm": (self.shape_m.ravel() * 1e3).round(4).tolist()}

    # --- animations ---------------------------------------------------------------------

    #: Most frames an animation may hold, and the frame rates it may ask.
    MAX_ANIMATION_FRAMES = 10_000
    ANIMATION_FPS = (0.1, 60.0)

    def play_animation(self, frames_m, fps: float, loop: bool = False, schedule: str = "grouped") -> dict:
        """Play ``frames_m`` (m, ``(n, rows, cols)`` or ``(n, pins)`` row-major) at ``fps`` on
        the running loop, as :meth:`Device.play_shapes` does in virtual time: each frame is
        queued when due and supersedes a refresh that has not finished (``loop`` starts over
        at the end). Every frame is checked before the first is shown; refused while the mode
        is ``off``. A new animation, a shape, STOP ALL or the mode ``off`` ends it."""
        self.check_display()
        self.check_running()
        lo, hi = self.ANIMATION_FPS
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or not lo <= fps <= hi:
            raise RequestError(f"fps = {fps} is not allowed: an animation plays at {lo:g} to {hi:g} frames per second")
        stroke = self.device.params["pin"]["stroke_m"]
        try:
            frames = shapes.validate_frames(frames_m, self.device.rows, self.device.cols, stroke=stroke,
                                            max_frames=self.MAX_ANIMATION_FRAMES)
        except ValueError as e:
            # A frame's heights are refused in mm, as they were sent; the shape of the frames as it is.
            message = str(e)
            try:
                arr = np.asarray(frames_m, dtype=float).reshape(-1, self.device.pins)
            except (TypeError, ValueError):
                arr = None
            if arr is not None and (m := re.match(r"frame (\d+): ", message)) and int(m.group(1)) < len(arr):
                k = int(m.group(1))
                problem = heights_problem(arr[k], stroke, self.device.cols, field=f"frames_mm[{k}]",
                                          where=f"frame {k}, ")
                if problem:
                    message = problem
            raise RequestError(message) from None
        from ..device import SCHEDULES

        if schedule not in SCHEDULES:
            raise RequestError(f"schedule must be one of {', '.join(SCHEDULES)}, got {schedule!r}")
        self.stop_animation()
        stop = threading.Event()
        state = {"frames": len(frames), "fps": float(fps), "loop": bool(loop), "frame": 0, "shown": 0, "complete": 0,
                 "playing": True}
        thread = threading.Thread(target=self._animate, args=(frames, float(fps), bool(loop), schedule, stop, state),
                                  name="dclay-animation", daemon=True)
        self._animation = (thread, stop, state)
        thread.start()
        return {"frames": len(frames), "fps": float(fps), "loop": bool(loop), "seconds": len(frames) / fps}

    def _animate(self, frames, fps, loop, schedule, stop, state) -> None:
        """The animation's thread: queue each frame when due; a frame counts complete when no
        refresh is under way at the next frame's time."""
        period, t0, k = 1.0 / fps, time.monotonic(), 0
        try:
            while not stop.is_set() and self.mode == "display" and self.device.running:
                index = k % len(frames)
                if k > 0 and not self._busy(self.device.snapshot()):
                    state["complete"] += 1
                if k >= len(frames) and not loop:
                    break
                self.device.display(frames[index], schedule=schedule)
                self._asked_refresh()
                self.shape_m = np.array(frames[index])
                state["frame"], state["shown"] = index, state["shown"] + 1
                k += 1
                stop.wait(max(0.0, t0 + k * period - time.monotonic()))
        finally:
            state["playing"] = False

    def stop_animation(self) -> dict:
        """End the animation playing, if any (the last frame queued stays)."""
        animation = getattr(self, "_animation", None)
        if animation is None:
            return {"playing": False}
        thread, stop, state = animation
        stop.set()
        if thread is not threading.current_thread():
            thread.join(timeout=2.0)
        self._animation = None
        return {**state, "playing": False}

    def animation_state(self) -> dict:
        """The animation playing (frames, fps, the frame shown, frames shown and complete), or
        ``{"playing": False}``."""
        animation = getattr(self, "_animation", None)
        return {"playing": False} if animation is None else dict(animation[2])

    @property
    def telemetry_seq(self) -> int:
        """The seq of the last telemetry frame built."""
        return self._seq

    def _asked_refresh(self) -> None:
        """Note that a refresh was queued: until the loop has taken it, telemetry says busy."""
        snap = self.device.snapshot()
        self._refresh_on_at_ask = None  # counted on the first frame that sees the new target
        self._refresh_asked_s = float(snap["time_s"])

    def _refresh_progress(self, snap: dict, heights, target) -> RefreshProgress:
        """The refresh's state and progress for telemetry (see :class:`RefreshProgress`)."""
        asked = np.isfinite(target)
        tolerance = self.device.params["control"]["refresh_tolerance_m"]
        on = int(np.count_nonzero(asked & (np.abs(heights - target) <= tolerance)))
        pins = int(np.count_nonzero(asked))
        if self._planning > 0:
            return RefreshProgress(state="planning", on_target=on, pins=pins, elapsed_s=0.0, eta_s=None)
        now = float(snap["time_s"])
        queued = self._queued(snap)
        if not snap["busy"]:
            self._was_busy = False
            return RefreshProgress(state="queued" if queued else "idle", on_target=on, pins=pins, elapsed_s=0.0,
                                   eta_s=None)
        if not self._was_busy and not queued and self._refresh_on_at_ask is not None:
            # Busy with nothing asked: the loop's own pass (a drifted column's maintenance, a
            # refresh after a touch) counts from now.
            self._refresh_asked_s, self._refresh_on_at_ask = now, None
        self._was_busy = True
        if self._refresh_on_at_ask is None and np.array_equal(asked, np.isfinite(self.shape_m.ravel())) and \
                np.allclose(target[asked], self.shape_m.ravel()[asked], atol=1e-9):
            self._refresh_on_at_ask = on  # the first frame of the new target
        elapsed = max(0.0, now - self._refresh_asked_s)
        done = 0 if self._refresh_on_at_ask is None else on - self._refresh_on_at_ask
        eta = (pins - on) * elapsed / done if done > 0 and elapsed >= 0.5 else None
        return RefreshProgress(state="refreshing", on_target=on, pins=pins, elapsed_s=round(elapsed, 2),
                               eta_s=None if eta is None else round(eta, 1))

    def _queued(self, snap: dict) -> bool:
        """A refresh asked and perhaps not yet taken by the loop (within a few ticks of the ask)."""
        return snap["time_s"] < self._refresh_asked_s + 3 * self.device.period_s

    def _busy(self, snap: dict) -> bool:
        """A refresh under way, or queued and not yet taken by the loop."""
        return bool(snap["busy"]) or self._queued(snap)

    def primitives(self) -> list[PrimitiveSpec]:
        """The library shapes and their options with this device's defaults and ranges."""
        rows, cols = self.device.rows, self.device.cols
        stroke_mm = self.device.params["pin"]["stroke_m"] * 1e3
        specs = []
        for name, keys in PRIMITIVE_PARAMS.items():
            signature = inspect.signature(getattr(shapes, name))
            params = []
            for key in keys:
                if key.endswith("_mm"):
                    params.append(ParamSpec(name=key, unit="mm", default=round(signature.parameters[key[:-3]].default
                                                                               * 1e3, 3), min=0.0, max=stroke_mm))
                elif key == "seed":
                    params.append(ParamSpec(name=key, unit="", default=0, min=0, max=2**32 - 1, step=1))
                else:
                    default = signature.parameters[key].default
                    if default is None:  # sphere_cap's radius: half the smaller side
                        default = max(min(rows, cols) / 2, 1.0)
                    params.append(ParamSpec(name=key, unit="pins", default=default, min=0.5,
                                            max=float(2 * max(rows, cols))))
            specs.append(PrimitiveSpec(name=name, params=params))
        return specs

    def primitive(self, name: str, params: dict[str, float], schedule: str = "grouped") -> dict:
        """Display a library shape; heights in mm and lengths in pins (see :meth:`primitives`)."""
        rows, cols = self.device.rows, self.device.cols
        if name not in PRIMITIVE_PARAMS:
            raise RequestError(f"primitive {name!r} is not in the library; primitives: {', '.join(PRIMITIVE_PARAMS)}")
        allowed = set(PRIMITIVE_PARAMS[name])
        unknown = set(params) - allowed
        if unknown:
            raise RequestError(f"{name} takes {sorted(allowed)}; got unexpected {sorted(unknown)}")
        kw = {}
        what = name.replace("_", " ")
        spec = {q.name: q for s in self.primitives() if s.name == name for q in s.params}
        for key, value in params.items():
            q = spec[key]
            label = key[:-len(q.unit) - 1].replace("_", " ") if q.unit and key.endswith("_" + q.unit) else key
            unit = f" {q.unit}" if q.unit else ""
            if not math.isfinite(value):
                raise RequestError(f"{what}: {label} ({key}) = {value} is not a number: it takes a number in "
                                   f"[{q.min:g}, {q.max:g}]{unit}")
            if not q.min <= value <= q.max:
                raise RequestError(f"{what}: {label} = {value:g}{unit} is not allowed: it takes [{q.min:g}, "
                                   f"{q.max:g}]{unit} ({key})")
            if q.step == 1 and value != int(value):
                raise RequestError(f"{what}: {label} = {value:g} is not allowed: it takes a whole number in "
                                   f"[{q.min:g}, {q.max:g}] ({key})")
            if key.endswith("_mm"):
                kw[key[:-3]] = value * 1e-3
            elif key == "seed":
                kw[key] = int(value)
            else:
                kw[key] = value
        try:
            heights = getattr(shapes, name)(rows, cols, **kw)
        except (ValueError, TypeError) as e:
            message = str(e)
            reach = _SHAPE_RANGE.search(message)
            if reach:  # the options together leave the stroke: said in mm, as they were given
                lo, hi = (float(v) for v in reach.groups())
                stroke_mm = self.device.params["pin"]["stroke_m"] * 1e3
                given = ", ".join(f"{k[:-3].replace('_', ' ')} {v:g} mm" for k, v in params.items() if k.endswith("_mm"))
                message = (f"these options ({given or 'the defaults'}) give heights from {_mm(lo)} to {_mm(hi)} mm, "
                           f"outside the stroke: every height must be in [0, {stroke_mm:g}] mm")
            raise RequestError(f"{what}: {message}") from None
        return self.display(heights, schedule=schedule, clip=True)

    def braille(self, text: str, raised_m: float = 0.010, schedule: str = "grouped") -> dict:
        """Display ``text`` in six-dot Braille, centred, its dots ``raised_m`` high and every
        other pin at 0 (:func:`digital_clay.shapes.braille_text`)."""
        stroke = self.device.params["pin"]["stroke_m"]
        if not (math.isfinite(raised_m) and BRAILLE_MIN_RAISED_M <= raised_m <= stroke):
            raise RequestError(f"braille: raised_mm = {_mm(raised_m)} mm is not allowed: a raised dot takes "
                               f"[{BRAILLE_MIN_RAISED_M * 1e3:g}, {stroke * 1e3:g}] mm (two sensor counts up to the "
                               "stroke)")
        try:
            heights = shapes.braille_text(self.device.rows, self.device.cols, text, raised=raised_m)
        except ValueError as e:
            raise RequestError(f"braille: {e}") from None
        return self.display(heights, schedule=schedule)

    def set_pin(self, x: int, y: int, height_m: float, schedule: str = "grouped") -> dict:
        """Change one pin of the displayed shape to ``height_m`` (m), the others as they are."""
        self.check_pin(x, y)
        stroke = self.device.params["pin"]["stroke_m"]
        if not (math.isfinite(height_m) and 0.0 <= height_m <= stroke):
            raise RequestError(f"height_mm = {_mm(height_m)} mm is not allowed: a pin's height must be in "
                               f"[0, {stroke * 1e3:g}] mm (the stroke)")
        heights = self.shape_m.copy()
        heights[y, x] = height_m
        return self.display(heights, schedule=schedule)

    def read_upload(self, kind: str, data: bytes, name: str | None = None, *, invert: bool = False,
                    low_mm: float = 0.0, high_mm: float | None = None, units: str = "mm",
                    fit: bool | str = "auto", scale: float = 1.0, offset_mm: float = 0.0) -> np.ndarray:
        """Heights (m) from an uploaded image (``kind="image"``) or mesh (``"stl"``), ``name``
        being the file's own name (messages quote it, never a server path). Touches no device
        state, so it may run off the event loop.

        An image maps black → ``low_mm`` and white → ``high_mm`` (the stroke by default;
        ``invert`` swaps them; transparent pixels are low, see
        :func:`digital_clay.shapes.from_image`). A mesh's top surface is fitted to
        ``low_mm``…``high_mm`` (its tallest point high, ``invert`` turns it upside down) with
        ``fit=True``; with ``fit=False`` heights are ``offset_mm + scale × height`` in the file's
        ``units`` (``"mm"`` or ``"m"``), clipped to the stroke when displayed. ``fit="auto"`` (the
        default) reads a surface saved by Digital Clay at the heights it was saved with (its
        header names its units and base, :func:`digital_clay.shapes.saved_surface`) and fits any
        other mesh."""
        label = upload_name(name, kind)
        if not data:
            raise RequestError(f"{label} is empty")
        rows, cols = self.device.rows, self.device.cols
        stroke = self.device.params["pin"]["stroke_m"]
        high_mm = stroke * 1e3 if high_mm is None else high_mm
        for key, value in (("low_mm", low_mm), ("high_mm", high_mm), ("scale", scale), ("offset_mm", offset_mm)):
            if not math.isfinite(value):
                raise RequestError(f"{key} = {value} must be a finite number")
        if not 0.0 <= low_mm < high_mm <= stroke * 1e3:
            raise RequestError(f"low_mm = {low_mm:g} and high_mm = {high_mm:g} must satisfy "
                               f"0 <= low_mm < high_mm <= {stroke * 1e3:g} (the stroke, mm)")
        if not 0.0 < scale <= 1e6:
            raise RequestError(f"scale = {scale:g} must be in (0, 1e6]")
        if not -stroke * 1e3 <= offset_mm <= stroke * 1e3:
            raise RequestError(f"offset_mm = {offset_mm:g} must be in [{-stroke * 1e3:g}, {stroke * 1e3:g}] mm")
        if units not in shapes.STL_UNITS:
            raise RequestError(f"units {units!r} is not understood; units: {', '.join(shapes.STL_UNITS)}")
        if fit not in (True, False, "auto"):
            raise RequestError(f"fit = {fit!r} is not understood; fit: auto, true, false")
        low, high = low_mm * 1e-3, high_mm * 1e-3
        if kind == "stl" and not _looks_like_stl(data):
            raise RequestError(f"{label} is not an STL file: choose a mesh saved as STL (binary or text)")
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / ("upload.png" if kind == "image" else "upload.stl")
            path.write_bytes(data)
            try:
                if kind == "image":
                    return shapes.from_image(path, rows, cols, low=low, high=high, invert=invert)
                as_saved = fit == "auto" and shapes.saved_surface(path) is not None
                if fit and not as_saved:
                    level = shapes.from_mesh(path, rows, cols, stroke=1.0, scale_to_stroke=True)
                    return low + (high - low) * (1.0 - level if invert else level)
                # A saved surface is read in the units its header names, at its own heights.
                heights = shapes.from_mesh(path, rows, cols, stroke=math.inf, scale_to_stroke=False,
                                           units=None if as_saved else units)
                if invert:
                    heights = heights.max() - heights
                return heights if as_saved else offset_mm * 1e-3 + scale * heights
            except (ValueError, TypeError) as e:
                # The file is the user's: name it as they did, never by where it lies here.
                message = str(e).replace(str(path), label).replace(folder, "")
                if kind == "stl" and "is not a mesh that can be read here" in message:
                    # What the mesh reader tripped on is its own business, not the user's.
                    message = f"{label} is not an STL file that can be read here (damaged, or another format)"
                raise RequestError(message) from None

    def stl(self, source: str, units: str = "mm") -> bytes:
        """The displayed target (``"target"``) or the measured surface (``"measured"``) as a
        binary STL in ``units`` (``"mm"``, the default, or ``"m"``; the header names it)."""
        if source not in ("target", "measured"):
            raise RequestError(f"source must be 'target' or 'measured', got {source!r}")
        if units not in shapes.STL_UNITS:
            raise RequestError(f"units {units!r} is not understood; units: {', '.join(shapes.STL_UNITS)}")
        heights = self.shape_m if source == "target" else self.device.snapshot()["heights_m"]
        pitch = self.device.params["device"]["pin_pitch_m"]
        with tempfile.TemporaryDirectory() as folder:
            path = shapes.to_stl(np.clip(heights, 0.0, None), pitch=pitch, path=Path(folder) / "shape.stl",
                                 units=units)
            return path.read_bytes()

    # --- the supply line -------------------------------------------------------------------

    def supply_spec(self) -> SupplySpec:
        """The supply-pressure controllers and the setpoints taken, psi."""
        controllers = [Choice(name=c, description=SUPPLY_CONTROLLERS.get(c, f"the {c} controller"))
                       for c in self.device.SUPPLY_CONTROLLERS]
        return SupplySpec(controllers=controllers, min_psi=self.supply_min_psi, max_psi=self.supply_max_psi)

    def _supply_now(self, snap: dict) -> tuple[float | None, str | None, bool]:
        """Setpoint (psi, None when not regulating), controller in use and the pump-lost flag,
        from a snapshot. A stop (STOP ALL, the mode off) releases the line inside the loop, so
        the snapshot says whether it is regulated."""
        target = float(snap.get("supply_target_pa", math.nan))
        regulating = math.isfinite(target)
        return (round(target / PSI, 3) if regulating else None, self._supply_controller if regulating else None,
                bool(snap.get("supply_lost", False)))

    def supply_state(self) -> SupplyState:
        """The supply line now (see :class:`SupplyState`)."""
        snap = self.device.snapshot()
        target, controller, lost = self._supply_now(snap)
        return SupplyState(**self.supply_spec().model_dump(), pressure_psi=round(snap["line_pressure_pa"] / PSI, 3),
                           target_psi=target, controller=controller, lost=lost)

    def set_supply(self, psi: float | None, controller: str = "default", times_s: list[float] | None = None,
                   profile_psi: list[float] | None = None) -> dict:
        """Regulate the supply line at ``psi`` (gauge), or along the profile ``times_s`` (s from
        now) / ``profile_psi``, with ``controller``. A bad setpoint, profile or controller is
        refused and the present setpoint stays; refused while the mode is ``off`` (the safe
        state keeps the line on its regulator)."""
        controllers = self.device.SUPPLY_CONTROLLERS
        if controller not in controllers:
            raise RequestError(f"supply controller {controller!r} is not available; controllers: "
                               f"{', '.join(controllers)}")
        profile = times_s is not None or profile_psi is not None
        if profile == (psi is not None):
            raise RequestError("give either psi (one setpoint) or times_s with profile_psi (a profile), not "
                               f"{'both' if profile else 'neither'}; setpoints in "
                               f"[{self.supply_min_psi:.2f}, {self.supply_max_psi:.2f}] psi")
        if profile:
            times_s, values = list(times_s or []), list(profile_psi or [])
            if not values or len(times_s) != len(values):
                raise RequestError(f"a supply profile needs as many times_s as profile_psi, at least one; got "
                                   f"{len(times_s)} and {len(values)}")
            last = 0.0
            for i, t in enumerate(times_s):
                if not math.isfinite(t) or t < last:
                    raise RequestError(f"times_s[{i}] = {t} is not allowed: profile times are finite seconds from "
                                       "now, from 0 and non-decreasing")
                last = t
        else:
            times_s, values = [0.0], [psi]
        for i, value in enumerate(values):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not self.supply_min_psi <= value <= self.supply_max_psi:
                name = "psi" if not profile else f"profile_psi[{i}]"
                raise RequestError(f"{name} = {value} is not allowed: the supply setpoint must be a finite number "
                                   f"of psi (gauge) in [{self.supply_min_psi:.2f}, {self.supply_max_psi:.2f}] psi, "
                                   "from the pressure that holds the pins to the regulator's")
        if self.mode != "display":
            raise RequestError(f"the mode is {self.mode!r} (the safe state: the supply line stays on its regulator): "
                               "switch the mode to 'display' first", kind="unavailable", status=409)
        self.check_running()
        try:
            setpoint = float(psi) * PSI if not profile else (times_s, [float(v) * PSI for v in values])
            self.device.set_supply_pressure(setpoint, controller=controller)
        except (ValueError, TypeError) as e:
            raise RequestError(f"{e} (allowed: [{self.supply_min_psi:.2f}, {self.supply_max_psi:.2f}] psi)") from None
        self._supply_controller = controller
        if profile:
            return {"points": len(values), "duration_s": float(times_s[-1]), "first_psi": float(values[0]),
                    "last_psi": float(values[-1]), "controller": controller}
        return {"target_psi": float(psi), "controller": controller}

    def release_supply(self) -> dict:
        """Stop regulating: the supply line goes back on its regulator."""
        self.check_running()
        self.device.release_supply()
        self._supply_controller = None
        return {"target_psi": None, "controller": None}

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

    # --- recording -------------------------------------------------------------------------

    def _configure_recording(self) -> dict:
        """Choose what a served recording keeps: every channel on a small array; on a large one
        only what a replay draws, and one tick in as many as keeps it within
        :data:`RECORD_BYTES_PER_S`. Returns the device's recording cost."""
        names = self.device.signal_names
        channels = None
        if self.device.pins > RECORD_ALL_CHANNELS_PINS:
            channels = [c for c in REPLAY_CHANNELS if c in names]
        cost = self.device.configure_recording(channels=channels)
        every = max(1, math.ceil(cost["bytes_per_s"] / RECORD_BYTES_PER_S))
        return self.device.configure_recording(channels=channels, every=every) if every > 1 else cost

    def start_recording(self) -> dict:
        """Record from now, up to the record limit, streaming to a file in the record folder
        (the loop runs on throughout; memory stays at a few chunks whatever the length). The
        server stops it at the limit (:meth:`stop_recording_at_limit`)."""
        if self._recording_since is not None:
            raise RequestError("a recording is already under way: stop it first", kind="unavailable", status=409)
        self.check_running()
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self._recordings_started += 1  # the file names a recording apart from any other, even in one second
        self._recording_path = self.record_dir / f"recording-{stamp}-{self._recordings_started}.arrows"
        self.device.start_recording(path=self._recording_path, chunk_s=1.0)
        self._recording_since = time.monotonic()
        cost = self.recording_cost
        started = {"limit_s": self.record_limit_s, "file": self._recording_path.name,
                   "rate_hz": cost["rate_hz"], "bytes_per_s": cost["bytes_per_s"]}
        if self._record_dir_chosen:  # the operator's own folder; a temporary one is nobody's business
            started["path"] = str(self._recording_path)
        return started

    def stop_recording(self) -> Path:
        """End the recording (at once: its last chunk is written and its file closed); returns
        the streamed file, to keep for download with :meth:`keep_recording`."""
        if self._recording_since is None:
            raise RequestError("no recording is under way: start one first", kind="unavailable", status=409)
        self.check_running()
        path = self.device.stop_streaming()
        self._recording_since = None
        return path

    def stop_recording_at_limit(self, stream: Path) -> Path | None:
        """End the recording streaming to ``stream`` if it is still the one under way (its
        record limit reached); ``None`` if it was stopped (and perhaps another started) since."""
        if self._recording_since is None or self._recording_path != stream:
            return None
        return self.stop_recording()

    @property
    def recording_stream(self) -> Path | None:
        """The file the recording under way streams to, or ``None``."""
        return self._recording_path if self._recording_since is not None else None

    def keep_recording(self, stream: Path) -> dict:
        """Convert a finished stream to Parquet for download, a chunk at a time (slow for a long
        one: call it off the event loop), keeping the record limit; returns its ``ticks`` and
        ``bytes``. In a temporary record folder the stream is removed once converted."""
        from ..recording import stream_to_parquet

        cost = self.recording_cost
        if stream.stat().st_size == 0:  # the loop ran no tick while recording
            return {"ticks": 0, "bytes": 0}
        limit = int(round(self.record_limit_s * cost["rate_hz"]))
        out = stream.with_suffix(".parquet")
        ticks = stream_to_parquet(stream, out, max_ticks=limit)
        if not self._record_dir_chosen:
            for leftover in (stream, stream.with_name(stream.name + ".events.jsonl"), self._last_recording):
                if leftover is not None and leftover != out:
                    leftover.unlink(missing_ok=True)
        self._last_recording = out
        self._last_recording_s = ticks / cost["rate_hz"]
        return {"ticks": ticks, "bytes": out.stat().st_size}

    def replay(self, data: bytes, name: str | None = None, rate_hz: float = 30.0) -> dict:
        """A recording (Parquet bytes, as :meth:`Recording.save` writes them) as frames for a
        replay: at most ``rate_hz`` per second of recording time (fewer for a long one, at most
        :data:`~digital_clay.server.protocol.MAX_REPLAY_FRAMES`), with each frame's time (s),
        heights and displayed target (mm, null where none), force (N: the true force in
        simulation, else the EKF estimate), contact and hot area, flat row-major. Touches no
        device state, so it may run off the event loop."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        from ..recording import FORMAT
        from .protocol import MAX_REPLAY_FRAMES

        label = upload_name(name, "recording")
        if not data:
            raise RequestError(f"{label} is empty")
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 60.0):
            raise RequestError(f"rate_hz = {rate_hz} must be in [1, 60]")
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "replay.parquet"
            path.write_bytes(data)
            try:
                schema = pq.read_schema(path)
            except (pa.ArrowInvalid, OSError):
                raise RequestError(f"{label} is not a Parquet file; a replay takes a recording saved by "
                                   "Digital Clay (Download (Parquet))") from None
            meta = schema.metadata or {}
            if meta.get(b"format") != FORMAT.encode():
                raise RequestError(f"{label} is a Parquet file but not a Digital Clay recording")
            info = json.loads(meta.get(b"meta", b"{}"))
            rows, cols = info.get("rows"), info.get("cols")
            if (rows, cols) != (self.device.rows, self.device.cols):
                raise RequestError(f"{label} was recorded on a {cols}×{rows} device; this one is "
                                   f"{self.device.cols}×{self.device.rows}")
            wanted = ["time_s", "sensor_height_m", "display_target_m", "contact_force_n", "force_estimate_ekf_n",
                      "hot_area"]
            present = [c for c in wanted if c in schema.names]
            if "time_s" not in present or "sensor_height_m" not in present:
                raise RequestError(f"{label} has no time_s or sensor_height_m column")
            table = pq.read_table(path, columns=present)

        def column(name):
            if name not in table.column_names:
                return None
            col = table.column(name).combine_chunks()
            if pa.types.is_fixed_size_list(col.type):
                return col.flatten().to_numpy().reshape(len(col), col.type.list_size)
            return col.to_numpy()

        time_s = column("time_s")
        if len(time_s) == 0:
            raise RequestError(f"{label} holds no ticks")
        duration = float(time_s[-1] - time_s[0])
        rate = min(rate_hz, MAX_REPLAY_FRAMES / max(duration, 1e-9))
        grid = time_s[0] + np.arange(0.0, duration + 0.5 / rate, 1.0 / rate)
        pick = np.unique(np.clip(np.searchsorted(time_s, grid), 0, len(time_s) - 1))
        heights = column("sensor_height_m")[pick]
        target = column("display_target_m")
        force = column("contact_force_n")
        if force is None or not np.all(np.isfinite(force[pick])):
            force = column("force_estimate_ekf_n")
        force = np.zeros_like(heights) if force is None else force[pick]
        hot = column("hot_area")

        def mm(values):
            return [[None if not math.isfinite(v) else round(v * 1e3, 3) for v in row] for row in values.tolist()]

        return {
            "name": label, "rows": rows, "cols": cols, "duration_s": round(duration, 6), "rate_hz": round(rate, 3),
            "ticks": int(len(time_s)),
            "time_s": [round(t, 6) for t in (time_s[pick] - time_s[0]).tolist()],
            "heights_mm": (heights * 1e3).round(3).tolist(),
            "target_mm": mm(target[pick]) if target is not None else [[None] * heights.shape[1]] * len(pick),
            "force_n": np.nan_to_num(force).round(4).tolist(),
            "contact": (np.nan_to_num(force) > CONTACT_TRUE_N).tolist(),
            "hot_area": ((hot[pick] > 0.5) if hot is not None else np.zeros_like(heights, dtype=bool)).tolist(),
        }

    @property
    def last_recording(self) -> Path | None:
        """The last finished recording's Parquet file, if any."""
        return self._last_recording

    # --- telemetry -----------------------------------------------------------------------

    def loop_health(self) -> LoopHealth:
        """Loop counters, the tick rate measured on the wall clock and whether the loop is
        falling behind (:class:`LoopWatch`)."""
        counters = self.device.counters()
        watched = self._watch.update(time.monotonic(), counters)
        return LoopHealth(nominal_rate_hz=1.0 / self.device.period_s, ticks=counters["ticks"],
                          overruns=counters["overruns"], skipped=counters["skipped"], faults=counters["faults"],
                          rejected=counters["rejected"], running=self.device.running, **watched)

    def link_health(self) -> LinkHealth | None:
        """The serial link's counters, the device's status flags and its newest faults (at most
        :data:`LINK_FAULTS_SHOWN`); None for the twin."""
        health = self.device.link_health()
        if health is None:
            return None
        faults = health["faults"]
        now = time.monotonic()
        if health["frames"] != self._frames_seen[0]:
            self._frames_seen = (health["frames"], now)
        return LinkHealth(
            receiving=now - self._frames_seen[1] < LINK_SILENT_S,
            frames=health["frames"], frames_lost=health["frames_lost"], crc_errors=health["crc_errors"],
            malformed=health["malformed"], latency_ms=round(health["latency_ms"], 3),
            latency_max_ms=round(health["latency_max_ms"], 3), timeouts=health["timeouts"],
            reconnects=health["reconnects"], status=DeviceStatus(**health["status"]),
            faults=[DeviceFault(time_s=round(f["time_s"], 4), fault=f["fault"], pin=f["pin"])
                    for f in faults[-LINK_FAULTS_SHOWN:]],
            faults_total=len(faults))

    def clear_device_fault(self) -> dict:
        """Ask a device on a serial link to clear its latched fault (the loop's next command
        carries the request). Refused (409) on the twin, which has no device faults, and while
        the loop is not running (nothing would carry it)."""
        if self.info.simulated:
            raise RequestError("the simulated device (the twin) has no device fault to clear: clearing a latched "
                               "fault is for a device on a serial link (dclay serve --device serial:PATH)",
                               kind="unavailable", status=409)
        self.check_running()
        latched = self.device.link_health()["status"]["fault_latched"]
        self.device.clear_device_fault()
        return {"requested": True, "was_latched": bool(latched)}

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
