"""The device behind the server: one :class:`~digital_clay.Device` running on the wall clock,
and what the network may do with it.

The 1 kHz loop runs on its own thread in Rust. Nothing here runs inside it: commands reach it
through its lock-free queues and telemetry is read from its lock-free snapshot, so a slow
client, a large upload or a Parquet write never delays a tick. All methods are called from the
server's event-loop thread.

:class:`DeviceService` combines one mixin per level of the device, split as the Rust core is:

* :mod:`.core`: :class:`RequestError` and the helpers every level shares (no state);
* :mod:`.runtime`: the wall-clock loop: starting and stopping it, the check that it still
  runs, its health;
* :mod:`.link`: a device on a serial link: resuming it, the link's health, the latched fault;
* :mod:`.surface`: the surface's modes, the shape on display, animations, refresh progress;
* :mod:`.shapes`: what a shape is made from (library, Braille, one pin, uploads) and STL export;
* :mod:`.haptic`: haptic modes and materials;
* :mod:`.supply`: the supply line;
* :mod:`.twin`: the twin's simulated finger;
* :mod:`.recording`: recording and replay;
* :mod:`.cell`: the pins one at a time (out of service, drifted, recalibrated);
* :mod:`.telemetry`: the telemetry frame, gathered from every level.

The state they share is set in :meth:`DeviceService.__init__`, here; each module's docstring
says which of it its level reads or writes. Import from the package itself (``from
digital_clay.server.service import DeviceService, RequestError``): it re-exports the names of
every level (``__all__``).
"""

from __future__ import annotations

import math
import os
import secrets
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ... import haptics
from ..._devices import load_device
from ...device import Device
from ...units import PSI
from ..protocol import DeviceInfo, MaterialState, Region, height_lsb_nm
from .cell import CellService
from .core import CONTACT_TRUE_N, MAX_NAME_CHARS, RequestError, heights_problem, upload_name
from .haptic import HapticService
from .link import LINK_SILENT_S, RESUME_WAIT_S, LinkService
from .recording import RECORD_ALL_CHANNELS_PINS, RECORD_BYTES_PER_S, REPLAY_CHANNELS, RecordingService
from .runtime import (BEHIND_OVERRUN_FRACTION, BEHIND_RATE_FRACTION, LOOP_WINDOW_S, RUN_SECONDS, LoopWatch,
                      RuntimeService)
from .shapes import BRAILLE_MIN_RAISED_M, PRIMITIVE_PARAMS, ShapeService
from .supply import SUPPLY_CONTROLLERS, SupplyService
from .surface import MODES, SurfaceService
from .telemetry import TelemetryService
from .twin import LIFT_FORCE_N, LIFT_S, FingerService, _Finger

__all__ = [
    "BEHIND_OVERRUN_FRACTION", "BEHIND_RATE_FRACTION", "BRAILLE_MIN_RAISED_M", "CONTACT_TRUE_N", "LARGE_ARRAY_PINS",
    "LIFT_FORCE_N", "LIFT_S", "LINK_SILENT_S", "LOOP_WINDOW_S", "MAX_NAME_CHARS", "MODES", "PRIMITIVE_PARAMS",
    "RECORD_ALL_CHANNELS_PINS", "RECORD_BYTES_PER_S", "REPLAY_CHANNELS", "RESUME_WAIT_S", "RUN_SECONDS",
    "SUPPLY_CONTROLLERS", "DeviceService", "LoopWatch", "RequestError", "heights_problem", "upload_name",
]

#: Arrays of at least this many pins start served with every column sealed (see
#: :meth:`DeviceService.open`).
LARGE_ARRAY_PINS = 2048


class DeviceService(RuntimeService, LinkService, SurfaceService, ShapeService, HapticService, SupplyService,
                    FingerService, RecordingService, CellService, TelemetryService):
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
        for flag, n in (("--rows", rows), ("--cols", cols)):
            if n is not None and n < 1:
                raise ValueError(f"{flag} {n} is not allowed: it must be at least 1 (leave it out for the device "
                                 "file's size)")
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
            # A file that was found and read says what is wrong in it; anything else may be a
            # misspelt name or path.
            found = Path(name).suffix == ".toml" and Path(name).is_file()
            hint = "" if found else "; use sim or serial:PATH, or a device name (devices/NAME.toml)"
            raise ValueError(f"--device {spec!r} is not understood: {e}{hint}") from None
        try:
            device = Device.simulated(rows=rows or size["rows"], cols=cols or size["cols"], device=name, seed=seed,
                                      twin=twin)
        except (ValueError, FileNotFoundError) as e:
            if twin is None:
                raise ValueError(f"--device {spec!r}: {e}") from None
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
