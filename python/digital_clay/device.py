"""The Python face of a Digital Clay device: :class:`Device`."""

from __future__ import annotations

import json
import math
import numbers
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence, cast

import numpy as np
import numpy.typing as npt

from . import _core
from ._devices import load_device, load_device_text
from .recording import Recording
from .units import bound_text

if TYPE_CHECKING:
    import os
    from pathlib import Path
    from typing import Callable, TypeAlias

    from .calibrate import Calibration
    from .check import CheckReport
    from .recording import RecordingStream
    from .refresh_bound import RowFlow
    from .tracking import ModelTracking

    # A constant, or a profile ``(times_s, values)`` from now.
    _Profile: TypeAlias = float | tuple[npt.ArrayLike, npt.ArrayLike]
    # A target of :meth:`Device.track`: one value per tick, a number, or a callable of the time
    # since the start (s, vectorised over a numpy array).
    _Target: TypeAlias = npt.ArrayLike | Callable[[npt.NDArray[np.float64]], float | npt.NDArray[np.float64]]

#: Environments accepted by :meth:`Device.set_environment`.
ENVIRONMENTS = ("free", "spring", "stop", "finger", "hand")

#: The hand of :meth:`Device.set_environment` ``"hand"``: a fingertip of 20 g (with the share
#: of the hand that moves with it), its pad, and the hand's damping (SI).
HAND_DEFAULTS = {"mass": 0.02, "stiffness": 1000.0, "damping": 1.5, "hand_damping": 1.0}

#: The controller gains, and the keys of the device file's ``[control]`` section that hold
#: their defaults (SI: duty per m, duty per m/s).
GAIN_DEFAULT_KEYS = {"kp": "displacement_kp_per_m", "kv": "velocity_kv_s_per_m", "kd": "velocity_kd_s_per_m",
                     "ff_scale": "feedforward_scale", "duty_limit": "duty_limit"}


def default_gains(params: dict[str, Any]) -> dict[str, float]:
    """The default controller gains of a device (its file's ``[control]`` section)."""
    return {gain: float(params["control"][key]) for gain, key in GAIN_DEFAULT_KEYS.items()}


@dataclass(frozen=True)
class Reading:
    """What a controller sees: sensor heights (m, shape ``(rows, cols)``), supply-line
    pressure (Pa gauge) and device time (s)."""

    time_s: float
    heights_m: npt.NDArray[np.float64]
    line_pressure_pa: float


@dataclass(frozen=True)
class Truth:
    """The twin's true state, arrays of shape ``(rows, cols)`` in SI units."""

    height_m: npt.NDArray[np.float64]
    velocity_m_per_s: npt.NDArray[np.float64]
    p1_pa: npt.NDArray[np.float64]
    p2_pa: npt.NDArray[np.float64]
    contact_force_n: npt.NDArray[np.float64]
    spool_opening: npt.NDArray[np.float64]
    #: Supply-line pressure, Pa gauge.
    line_pressure_pa: float = float("nan")
    #: Pressure at the large vent valve's end of its pipe, Pa gauge (its water hammer).
    vent_valve_pressure_pa: float = float("nan")


def _finite_number(name: str, value: object, low: float = -math.inf, high: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or not (low <= value <= high):
        if math.isinf(low) and math.isinf(high):
            allowed = "a finite number"
        else:
            allowed = f"finite and in [{bound_text(low, up=True)}, {bound_text(high, up=False)}]"
        raise ValueError(f"{name} = {value!r} is not allowed; it must be {allowed}")
    return value


def _profile(name: str, profile: _Profile) -> tuple[list[float], list[float]]:
    """A profile given as a constant or as ``(times_s, values)``."""
    if isinstance(profile, numbers.Real) and not isinstance(profile, bool):
        return [0.0], [_finite_number(name, profile)]
    try:
        # Not a number, so a pair (mypy cannot tell: to it a float is no numbers.Real).
        times, values = cast("tuple[npt.ArrayLike, npt.ArrayLike]", profile)
        times = np.asarray(times, dtype=float).ravel()
        values = np.asarray(values, dtype=float).ravel()
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number or a pair (times_s, values) of equal-length arrays") from None
    if times.shape != values.shape or times.size == 0:
        raise ValueError(f"{name}: times and values must be non-empty and of equal length "
                         f"(got {times.size} and {values.size})")
    return times.tolist(), values.tolist()


#: The memory a recording kept in memory may take by default, bytes: a virtual-time run keeps
#: the newest ticks that fit (the oldest are forgotten), a wall-clock run reserves no more (later
#: ticks are counted as dropped). :meth:`Device.configure_recording` changes it.
RECORD_BUDGET_BYTES = 1 << 30

#: Chunks of a streamed recording that may wait in memory for the disk (each synced as it is
#: written, which a loaded disk can take longer than a chunk over). Beyond them the swap waits
#: for the writer, and the loop's recorder drops the ticks it has no room for, counted.
STREAM_PENDING_CHUNKS = 8

#: The refresh schedules :meth:`Device.display` takes.
SCHEDULES = ("grouped", "column", "gradual", "approximate-gradual", "planned")


class Device:
    """A Digital Clay device. Today: the simulated twin (:meth:`simulated`).

    Arrays are indexed ``[y, x]`` (row, column), with pin ``(x, y)`` as in the thesis (Fig.
    3.1). All quantities are SI: m, s, Pa, N; duties are signed fractions.
    """

    def __init__(self, runtime: "_core.DeviceRuntime", params: dict[str, Any], seed: int):
        """Wrap a runtime of any backend (the twin: :meth:`simulated`) with its device file's
        parameters."""
        self._mode: dict[str, Any] = {"name": "rigid", "params": {}}
        #: The file a recording streams to, while one does.
        self._stream: RecordingStream | None = None
        self._rt = runtime
        self._params = params
        self._seed = seed
        #: The device file's name or path (what the planned refresh measures its row flows on).
        self._device_file = "gt-5x5"
        #: Those flows, once measured.
        self._row_flows: list[RowFlow] | None = None
        self._gains = [default_gains(params) for _ in range(runtime.rows * runtime.cols)]
        #: API-level events (displays, clipping) kept with the recording's metadata.
        self._events: list[dict[str, Any]] = []
        #: Pins out of service, (x, y) → why (:meth:`disable_pin`).
        self._disabled: dict[tuple[int, int], str] = {}
        #: The report of the check the session started with (:meth:`serial`), if it ran one.
        self.check_report: CheckReport | None = None
        self._estimator = self.estimators[0] if "lae" not in self.estimators else "lae"
        self._rt.use_estimator(self._estimator)
        self.configure_recording()

    @classmethod
    def simulated(cls, rows: int = 1, cols: int = 1, device: str = "gt-5x5", seed: int = 0,
                  period_s: float | None = None, twin_overrides: dict[str, float] | None = None,
                  twin: str | None = None) -> "Device":
        """The physics twin of ``device`` (a name in ``devices/`` or a ``.toml`` path) with
        ``rows × cols`` pins; ``seed`` drives the sensor noise.

        Row valve ``y`` feeds the pins of row ``y`` whose column adapters are open (matrix
        drive); with ``cols=1`` every row valve drives its own pin, so a ``rows × 1`` twin is a
        set of independent pins. Pins take the parameters of the device's pins 1, 2, … in order.
        The cell controller closes loops on pin ``(0, y)`` of each row.

        ``twin_overrides`` (dotted device-file keys to values, e.g.
        ``{"pin.coulomb_friction_n": 0.065}``) changes the twin's parameters only: the
        controllers and estimators keep the device file's, as they would on a real device
        that differs from its model. ``twin`` (a device name or ``.toml`` path) gives the twin
        a device file of its own (the overrides then apply to it): e.g. the controllers on a
        calibrated file (``dclay calibrate``) and the twin on the unit it was taken from. The
        twin never reads a file's ``[calibration]`` or ``[feedforward]``: those are the
        controllers' model.
        """
        for name, value in (("rows", rows), ("cols", cols), ("seed", seed)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
        if rows < 1 or cols < 1:
            raise ValueError(f"rows and cols must be at least 1 (got rows={rows}, cols={cols})")
        if not 0 <= seed < 2**64:
            raise ValueError(f"seed must be in [0, 2**64), got {seed}")
        if period_s is not None:
            period_s = _finite_number("period_s", period_s, 1e-5, 0.01)
        text, origin = load_device_text(device)
        params = load_device(device)
        twin_text, twin_origin = None, None
        if twin is not None:
            twin_text, twin_origin = load_device_text(twin)
            load_device(twin)  # a bad twin file is refused naming it
        if twin_overrides:
            from ._devices import with_overrides

            twin_text = with_overrides(text if twin_text is None else twin_text, twin_overrides)
            # A value out of range is the override's, not the file's: the message names it.
            named = [f"{key} = {float(value):g}" for key, value in list(twin_overrides.items())[:4]]
            more = len(twin_overrides) - len(named)
            changed = ", ".join(named) + (f" and {more} more" if more > 0 else "")
            twin_origin = f"{twin_origin or origin} with the twin's overrides {changed}"
        runtime = _core.DeviceRuntime.simulated(text, origin, int(rows), int(cols), int(seed), period_s, twin_text,
                                                twin_origin)
        dev = cls(runtime, params, int(seed))
        dev._device_file = device
        return dev

    @classmethod
    def serial(cls, path: str, device: str = "gt-5x5", rows: int | None = None, cols: int | None = None,
               baud: int = 1_000_000, reconnect_s: float = 3.0, check: bool = True) -> "Device":
        """A Digital Clay device on serial port ``path`` (USB CDC or UART; ``dclay emulate --pty``
        gives one backed by the twin), in the protocol of ``docs/protocol.md``. ``device`` is its
        device file (calibration, control defaults); ``rows``/``cols`` default to the file's.

        The port is opened and the handshake run now: a missing port, a port with no Digital
        Clay behind it, another protocol version or frame schema, or another array size raise
        ``RuntimeError`` saying which. The loop then runs at the device's own tick (``run``
        takes real time). A dropped link is retried for ``reconnect_s`` in the safe state
        before the loop halts. Methods that need the simulation (``truth``, environments,
        ``reset``) say so.

        Between calls in virtual time (``run``, ``display``, ``track``) no command is sent, so
        the device's watchdog (20 ms) puts it in its safe state and latches; the next such call
        clears a watchdog latch (an explicit resume) — an emergency stop or a sensor fault stays
        latched until :meth:`clear_device_fault`. For continuous service use
        :meth:`start_realtime`, which feeds it every tick.

        With ``check`` (the default) the session starts with :meth:`check` (about 8 s on the
        5×5): the pins that fail it are disabled, with the reason, before anything is shown;
        ``check_report`` keeps its report."""
        params = load_device(device)
        rows = params["device"]["rows"] if rows is None else rows
        cols = params["device"]["cols"] if cols is None else cols
        for name, value in (("rows", rows), ("cols", cols), ("baud", baud)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        text, origin = load_device_text(device)
        runtime = _core.DeviceRuntime.serial(text, origin, str(path), int(rows), int(cols), int(baud),
                                             _finite_number("reconnect_s", reconnect_s, 0.0, 600.0))
        dev = cls(runtime, params, 0)
        dev._device_file = device
        if check:
            dev.check_report = dev.check()
        return dev

    def _resume(self) -> None:
        """Before ticks in virtual time on a serial device: clear a latch the watchdog set
        while the host was between calls."""
        health = self._rt.link_health()
        if health and health["status"]["watchdog"] and not health["status"]["estop"]:
            self._rt.clear_device_fault()

    def link_health(self) -> _core._LinkHealth | None:
        """The serial link's health (``None`` on a simulated device): ``frames``, ``frames_lost``,
        ``crc_errors``, ``malformed``, ``latency_ms`` and ``latency_max_ms`` (a command's send
        to the first sensor frame that says it was applied), ``timeouts``, ``reconnects``, the
        device's ``status`` flags, and the ``faults`` it reported (each with ``time_s``,
        ``fault``, ``pin``)."""
        return self._rt.link_health()

    def clear_device_fault(self) -> None:
        """Clear the latched fault of a device on a serial link (after a watchdog trip or an
        emergency stop); the next command carries the request."""
        self._rt.clear_device_fault()

    # --- pins out of service -----------------------------------------------------------------

    def check(self, disable: bool = True, show_progress: bool = False) -> CheckReport:
        """Check every pin (:func:`digital_clay.check.check`: each moves both ways, its sensor
        is neither stuck nor railed, its valve and its leak are within bounds; about 5 s of
        device time on the 5×5) and return the :class:`~digital_clay.check.CheckReport`. With
        ``disable`` the pins that fail are disabled (:meth:`disable_pin`, with the reason) and
        those that pass enabled. The device is left safe."""
        from .check import check

        return check(self, disable=disable, show_progress=show_progress)

    def disable_pin(self, pin: tuple[int, int], reason: str) -> None:
        """Take pin ``(x, y)`` out of service, saying why: displays leave it out (and say so),
        the hot area and the haptic modes ignore it, its force estimate is not valid, closed
        loops and pushes on it are refused; raw valve commands (:meth:`open_loop`) still reach
        its row and column. :attr:`disabled_pins`, the server's state and its telemetry list it."""
        x, y = self._pin(pin)
        if not isinstance(reason, str) or not reason.strip():
            raise ValueError("disable_pin needs a reason (a non-empty string): it is shown wherever the pin is")
        self._rt.set_pin_enabled(x + self.cols * y, False)
        self._disabled[(x, y)] = reason.strip()
        self._events.append({"event": "pin_disabled", "time_s": self.time, "pin": [x, y], "reason": reason.strip()})

    def enable_pin(self, pin: tuple[int, int]) -> None:
        """Put pin ``(x, y)`` back in service (the next display includes it again)."""
        x, y = self._pin(pin)
        self._rt.set_pin_enabled(x + self.cols * y, True)
        if self._disabled.pop((x, y), None) is not None:
            self._events.append({"event": "pin_enabled", "time_s": self.time, "pin": [x, y]})

    @property
    def disabled_pins(self) -> dict[tuple[int, int], str]:
        """The pins out of service, ``(x, y)`` → why."""
        return dict(self._disabled)

    def _refuse_disabled(self, x: int, y: int, what: str) -> None:
        if (x, y) in self._disabled:
            raise ValueError(f"pin ({x}, {y}) is disabled ({self._disabled[(x, y)]}): it takes no {what}; "
                             "enable_pin() puts it back in service")

    # --- calibration ------------------------------------------------------------------------

    def calibrate(self, out: str | os.PathLike[str] | None = None, show_progress: bool = False,
                  leak_hold_s: float = 20.0) -> Calibration:
        """Identify every pin of this device (:func:`digital_clay.calibrate.calibrate`: no hand
        work; about 80 s of device time on the 5×5) and return the
        :class:`~digital_clay.calibrate.Calibration`. With ``out`` (a ``.toml`` path) also write
        the calibrated device file there, atomically; open it with ``Device.simulated(device=out,
        twin=...)`` or ``Device.serial(path, device=out)`` so that the controllers run this
        unit's own model. The device is left safe (columns sealed, valves shut, line on its
        regulator) even if the run is interrupted, and an interrupted run writes nothing."""
        from .calibrate import calibrate, write_calibrated

        result = calibrate(self, show_progress=show_progress, leak_hold_s=leak_hold_s)
        if out is not None:
            source = f"{'twin' if self.is_simulated else 'serial link'} of {self._device_file}"
            write_calibrated(result, self._device_file, out, source)
        self._events.append({"event": "calibrate", "time_s": self.time, "faults": len(result.faults)})
        return result

    # --- the model followed in use ---------------------------------------------------------

    def model_tracking(self, snapshot: _core._Snapshot | None = None) -> ModelTracking:
        """Every pin's friction, leakage and sensor zero as the loop measured them in ordinary
        use, against the band of this unit's calibration
        (:class:`~digital_clay.tracking.ModelTracking`; docs/calibration.md, "Following the unit
        in use"). Readable while the loop runs on the wall clock; ``snapshot`` (one
        :meth:`snapshot` already taken) saves reading another. On a unit with no calibration
        the values are tracked and nothing is judged."""
        from . import tracking

        return tracking.read(snapshot if snapshot is not None else self._rt.snapshot(), self._rt.tracking_bands(),
                             self.rows, self.cols, self._params.get("calibration") is not None)

    def recalibrate_pins(self, pins: Sequence[tuple[int, int]] | None = None,
                         quantities: str = "drifted") -> dict[tuple[int, int], dict[str, float]]:
        """Give pins the values the loop measured of them, while the device runs: their force
        observers' friction and leakage and the zero their readings are taken from change at
        once, and their tracking starts again from the new values. ``pins`` defaults to every
        pin that drifted (:meth:`model_tracking`); ``quantities`` is ``"drifted"`` (only what
        left its band) or ``"measured"`` (every quantity measured on those pins). Returns what
        each pin took (name → value, SI or counts). Nothing else moves: the shape stays on
        display and the other pins keep their models. The device file is not rewritten:
        ``calibrate(out=...)`` takes a full calibration."""
        if quantities not in ("drifted", "measured"):
            raise ValueError(f"quantities must be 'drifted' or 'measured', got {quantities!r}")
        now = self.model_tracking()
        chosen = list(now.drifted_pins) if pins is None else [self._pin(p) for p in pins]
        taken: dict[tuple[int, int], dict[str, float]] = {}
        for x, y in chosen:
            values = {}
            for name, q in now.quantities.items():
                tracked = float(q.tracked[y, x])
                if math.isfinite(tracked) and (quantities == "measured" or q.drifted[y, x]):
                    values[name] = tracked
            if values:
                taken[(x, y)] = values

        def send(x: int, y: int, values: dict[str, float], check_only: bool) -> None:
            self._rt.recalibrate_pin(x + self.cols * y, coulomb_n=values.get("friction", math.nan),
                                     leakage_m3_per_pa_s=values.get("leakage", math.nan),
                                     sensor_zero_count=values.get("sensor zero", math.nan), check_only=check_only)

        # Every pin's values are checked before any is sent: a refused one changes no pin.
        for (x, y), values in taken.items():
            try:
                send(x, y, values, check_only=True)
            except ValueError as e:
                raise ValueError(f"pin ({x}, {y}): its tracked {e}: the model it runs is off in a way this value "
                                 "does not capture; calibrate the unit (dclay calibrate)") from None
        for (x, y), values in taken.items():
            send(x, y, values, check_only=False)
            self._events.append({"event": "pin_recalibrated", "time_s": self.time, "pin": [x, y], "values": values})
        return taken

    # --- shape and parameters -------------------------------------------------------------

    @property
    def rows(self) -> int:
        """Number of pin rows (row valves)."""
        return self._rt.rows

    @property
    def cols(self) -> int:
        """Number of pin columns (column valves)."""
        return self._rt.cols

    @property
    def pins(self) -> int:
        """Number of pins."""
        return self.rows * self.cols

    @property
    def is_simulated(self) -> bool:
        """Whether this device is a simulation (the twin): only then are :meth:`truth`,
        :meth:`set_environment`, :meth:`press` and :meth:`reset` available."""
        return self._rt.is_simulated

    @property
    def params(self) -> dict[str, Any]:
        """The device file's parameters (nested dict, SI units; a copy)."""
        return cast(dict[str, Any], json.loads(json.dumps(self._params)))

    @property
    def pin_models(self) -> list[dict[str, float]]:
        """Per-pin values that differ between pins (flow gains, friction, leakage, delay)."""
        return list(self._rt.pin_models())

    @property
    def seed(self) -> int:
        """Seed of the sensor noise."""
        return self._seed

    @property
    def period_s(self) -> float:
        """Loop period, s."""
        return self._rt.period_s

    @property
    def time(self) -> float:
        """Device time, s."""
        return self._rt.time_s

    # --- running ------------------------------------------------------------------------

    def run(self, seconds: float) -> None:
        """Advance virtual time by ``seconds`` (rounded to whole loop periods)."""
        seconds = _finite_number("seconds", seconds, 0.0, 1e6)
        self._resume()
        self._rt.run_ticks(int(round(seconds / self.period_s)))

    def open_loop(self, row_duty: Sequence[float], column_open: Sequence[bool] | None = None) -> None:
        """Set raw signed duties of the row valves (fractions in [-1, 1]: positive connects the
        supply, negative the sink) and, optionally, which columns are open. Takes effect at
        the next tick."""
        duty = np.asarray(row_duty, dtype=float).ravel()
        if duty.size != self.rows:
            raise ValueError(f"row_duty needs {self.rows} values (one per row), got {duty.size}")
        self._rt.set_row_duty(duty.tolist())
        if column_open is not None:
            opened = [bool(c) for c in column_open]
            if len(opened) != self.cols:
                raise ValueError(f"column_open needs {self.cols} values (one per column), got {len(opened)}")
            self._rt.set_column_open(opened)

    def play(self, row_duty: npt.ArrayLike) -> None:
        """Run one tick per row of ``row_duty`` (shape ``(ticks, rows)``, signed fractions in
        [-1, 1]), applying that row's duties at the start of its tick. Advances virtual time by
        ``ticks × period_s``; the duties of the last tick stay applied."""
        duty = np.asarray(row_duty, dtype=float)
        if duty.ndim == 1 and self.rows == 1:
            duty = duty[:, None]
        if duty.ndim != 2 or duty.shape[1] != self.rows:
            raise ValueError(f"row_duty must have shape (ticks, {self.rows}); got {duty.shape}")
        self._rt.run_duty_profile(duty.ravel().tolist())

    # --- cell-level control --------------------------------------------------------------

    @property
    def estimators(self) -> list[str]:
        """Names of the velocity estimators that run every tick (each one's estimate is in the
        recording as ``velocity_estimate_<name>_m_per_s``)."""
        return list(self._rt.estimator_names())

    @property
    def estimator(self) -> str:
        """The estimator whose velocity the closed loops use."""
        return self._estimator

    def gains(self, pin: tuple[int, int]) -> dict[str, float]:
        """The controller gains of a pin (SI)."""
        x, y = self._pin(pin)
        return dict(self._gains[x + self.cols * y])

    def track(self, pin: tuple[int, int], displacement: _Target | None = None, velocity: _Target | None = None,
              seconds: float | None = None, estimator: str | None = None, **gains: float) -> None:
        """Control pin ``(x, y)`` in closed loop and advance virtual time.

        Give exactly one of ``displacement`` (target height, m; eq. 3.14 P control) or
        ``velocity`` (target velocity, m/s; eq. 3.15 feed-forward + P + D). A target is an
        array with one value per tick, a number (then ``seconds`` is needed), or a callable of
        the time since the start (s, vectorised over a numpy array; then ``seconds`` too).
        ``estimator`` picks the velocity estimator the loops use (see :attr:`estimators`);
        ``kp``, ``kv``, ``kd``, ``ff_scale``, ``duty_limit`` set gains (kept for later calls).
        The pin stays under control after the call; :meth:`release` returns it to open loop.
        """
        x, y = self._pin(pin)
        index = x + self.cols * y
        self._refuse_disabled(x, y, "closed loop")
        if (displacement is None) == (velocity is None):
            raise TypeError("track() needs exactly one of displacement= (m) or velocity= (m/s)")
        mode, profile = ("displacement", displacement) if velocity is None else ("velocity", velocity)
        unknown = set(gains) - set(GAIN_DEFAULT_KEYS)
        if unknown:
            raise TypeError(f"unknown gain(s) {sorted(unknown)}; gains are {sorted(GAIN_DEFAULT_KEYS)}")
        targets = self._targets(mode, cast("_Target", profile), seconds)  # one of the two, not None
        if estimator is not None:
            if estimator not in self.estimators:
                raise ValueError(f"unknown estimator {estimator!r}; known: {', '.join(self.estimators)}")
            self._rt.use_estimator(estimator)
            self._estimator = estimator
        if gains:
            new = dict(self._gains[index])
            for name, value in gains.items():
                if isinstance(value, bool) or not isinstance(value, numbers.Real):
                    raise TypeError(f"{name} must be a number, got {type(value).__name__}")
                new[name] = float(value)
            self._rt.set_gains(index, new["kp"], new["kv"], new["kd"], new["ff_scale"], new["duty_limit"])
            self._gains[index] = new
        self._resume()
        self._rt.run_target_profile(index, mode, targets.tolist())

    def release(self, pin: tuple[int, int]) -> None:
        """Return a pin to open loop (its row duty applies again)."""
        x, y = self._pin(pin)
        self._rt.release(x + self.cols * y)

    def _targets(self, mode: str, profile: _Target, seconds: float | None) -> npt.NDArray[np.float64]:
        if callable(profile) or isinstance(profile, numbers.Real):
            if seconds is None:
                raise TypeError("a constant or callable target needs seconds=")
            seconds = _finite_number("seconds", seconds, 0.0, 1e6)
            ticks = int(round(seconds / self.period_s))
            t = cast(npt.NDArray[np.float64], np.arange(ticks) * self.period_s)  # numpy's types say "floating"
            if callable(profile):
                values = np.asarray(profile(t), dtype=float)
                if values.shape != t.shape:
                    values = np.array([float(profile(ti)) for ti in t])
            else:
                values = np.full(ticks, float(profile))
        else:
            values = np.asarray(profile, dtype=float).ravel()
            if seconds is not None:
                raise TypeError("seconds= is only for constant or callable targets; an array sets its own length")
        # The loop checks each target's range (the device file's limits) before any runs.
        return values

    # --- surface level ---------------------------------------------------------------------

    def display(self, heights: npt.ArrayLike, schedule: str = "grouped", clip: bool = False,
                timeout_s: float | None = None) -> dict[str, Any]:
        """Show a shape: ``heights`` (m, shape ``(rows, cols)``, within ``[0, stroke]``) through
        the matrix drive.

        ``schedule`` is ``"grouped"`` (agreeing columns together, dead-band-compensated P,
        pipelined adapter switching), ``"column"`` (the thesis' column by column),
        ``"gradual"`` (through intermediate surfaces, every pin moving the same fraction of its
        way each pass, each pass grouped), ``"approximate-gradual"`` (every pin moving the
        same step each pass, so that more columns agree) or ``"planned"`` (the optimising
        planner: the best sequence of column sets and row moves for this refresh, from the
        present measured heights, by :func:`digital_clay.refresh_bound.plan_refresh`, then a
        grouped correction; arrays of up to eight columns). Wrong
        shape, NaN/inf or out-of-range heights raise ``ValueError``; ``clip=True`` clips instead
        (the clipped values are what is displayed and returned, and the recording's
        ``meta["events"]`` says how many pins were clipped).

        In virtual time this advances time until the refresh is done, or for at most
        ``timeout_s`` of device time (by default :meth:`display_timeout_s`, which grows with the
        number of columns), and returns the time it took (s), ``done`` (whether the refresh
        finished: a refresh cut off by the timeout also warns, ``RuntimeWarning``, with how far
        off the surface is), the displayed targets, the number of clipped pins, the largest
        error of the measured surface (m) and ``left_out``, the disabled pins the display
        leaves where they are (:meth:`disable_pin`; a display that leaves pins out warns,
        ``RuntimeWarning``, naming them and why). While the wall-clock loop runs
        (:meth:`start_realtime`) the refresh is queued for the loop and the call returns at once
        with ``seconds``, ``done`` and ``max_error_m`` set to ``None``; :meth:`snapshot` shows
        its progress (``busy``).
        """
        return self._refresh(heights, schedule, clip, timeout_s, warn_if_cut_off=True)

    def _refresh(self, heights: npt.ArrayLike, schedule: str, clip: bool, timeout_s: float | None,
                 warn_if_cut_off: bool) -> dict[str, Any]:
        """:meth:`display`, warning of a refresh cut off by its timeout if ``warn_if_cut_off``."""
        from .shapes import validate

        stroke = self._params["pin"]["stroke_m"]
        target = validate(heights, self.rows, self.cols, stroke=stroke, clip=clip)
        clipped = int(np.sum(target != np.asarray(heights, dtype=float))) if clip else 0
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {', '.join(SCHEDULES)}, got {schedule!r}")
        timeout_s = self.display_timeout_s() if timeout_s is None else _finite_number("timeout_s", timeout_s, 0.0, 1e5)
        start = self.time
        left_out = sorted(self._disabled, key=lambda p: (p[1], p[0]))  # row-major
        event = {"event": "display", "time_s": start, "schedule": schedule, "clip": bool(clip),
                 "pins_clipped": clipped, "left_out": [list(p) for p in left_out]}
        if left_out:
            warnings.warn("this display leaves out the disabled pins " +
                          ", ".join(f"({x}, {y}): {self._disabled[(x, y)]}" for x, y in left_out),
                          RuntimeWarning, stacklevel=3)
        if schedule == "planned":
            event["phases"] = self._plan(target)
        if self.running:
            self._rt.display_queued(target.ravel().tolist(), schedule)
            self._events.append({**event, "seconds": None})
            return {"seconds": None, "done": None, "target_m": target, "clipped": clipped, "max_error_m": None,
                    "left_out": left_out}
        self._resume()
        ticks = self._rt.display(target.ravel().tolist(), schedule, int(round(timeout_s / self.period_s)))
        done = not self._rt.snapshot()["busy"]
        self._events.append({**event, "seconds": ticks * self.period_s, "done": done})
        served = np.ones((self.rows, self.cols), bool)
        for x, y in left_out:
            served[y, x] = False
        error = float(np.max(np.abs(self.shape() - target)[served], initial=0.0))
        if warn_if_cut_off and not done:
            warnings.warn(f"the refresh did not finish within timeout_s = {timeout_s:g} s of device time: the "
                          f"surface is up to {error * 1e3:.1f} mm off its target; display again with a longer "
                          "timeout_s, or run() on to let it finish", RuntimeWarning, stacklevel=3)
        return {"seconds": ticks * self.period_s, "done": done, "target_m": target, "clipped": clipped,
                "max_error_m": error, "left_out": left_out}

    def display_timeout_s(self) -> float:
        """The default longest refresh of :meth:`display` in virtual time, s: 60 s, and 2 s more
        for every column beyond five (the matrix drive refreshes a row's pins a column group at
        a time, so a refresh grows with the columns): 250 s on the gt-100x100."""
        return 60.0 + 2.0 * max(0, self.cols - 5)

    def _plan(self, target: npt.NDArray[np.float64]) -> int:
        """Plan a refresh from the present measured heights to ``target`` and give the plan
        to the loop; returns its number of phases."""
        from . import refresh_bound

        if self.cols > refresh_bound.MATRIX_BOUND_MAX_COLS:
            raise ValueError(f"the planned schedule searches every set of open columns: at most "
                             f"{refresh_bound.MATRIX_BOUND_MAX_COLS} columns, this device has {self.cols}; "
                             "use \"grouped\"")
        if self._row_flows is None:
            # A calibrated unit's own flows (each count's median over the rows); else the flows
            # of the device file's model, measured on its twin.
            self._row_flows = (refresh_bound.calibrated_row_flows(self._params, self.rows, self.cols)
                               or refresh_bound.row_flows(self._device_file, cols=self.cols))
        heights = self.snapshot()["heights_m"] if self.running else self.shape()
        plan = refresh_bound.plan_refresh(heights, target, self._params, self._row_flows)
        phases = plan["phases"]
        if not phases:
            # Already on the shape: a one-phase plan of no move, and the correction judges it.
            phases = [{"columns": [], "row_moves_m": [0.0] * self.rows}]
        self._rt.set_plan([p["columns"] for p in phases], [p["row_moves_m"] for p in phases])
        return len(phases)

    def play_shapes(self, frames: npt.ArrayLike, fps: float, schedule: str = "grouped") -> dict[str, Any]:
        """Show an animation: ``frames`` (m, shape ``(n, rows, cols)`` or ``(n, rows·cols)``
        row-major; from a folder of images: :func:`digital_clay.shapes.frames_from_images`) at
        ``fps`` frames per second, in virtual time, through the matrix drive at the rate it allows.

        Each frame is due at ``k / fps`` s from now; its refresh starts when it is due and gets
        until the next frame is due (a refresh that has not finished by then is superseded by
        the next frame, from wherever the pins are). Returns the frames asked, how many were
        shown complete (their refresh done within their period), the achieved rate of complete
        frames, each frame's refresh time (``None`` if superseded), and — on the twin, with
        recording on — the RMS and largest error of the true surface against the frame due at
        every tick, m. Bad frames raise ``ValueError`` before anything moves."""
        from .shapes import validate_frames

        if self.running:
            raise RuntimeError("play_shapes runs in virtual time: stop the wall-clock loop (stop_realtime) first")
        fps = _finite_number("fps", fps, 1e-3, 1.0 / self.period_s)
        frames = validate_frames(frames, self.rows, self.cols, stroke=self._params["pin"]["stroke_m"])
        period = 1.0 / fps
        start = self.time
        refresh_s: list[float | None] = []
        for k, frame in enumerate(frames):
            due = start + k * period
            if self.time < due - 0.5 * self.period_s:
                self.run(due - self.time)
            left = start + (k + 1) * period - self.time
            # A frame cut off by the next one is counted, not warned of.
            r = self._refresh(frame, schedule, False, max(left, self.period_s), warn_if_cut_off=False)
            done = r["seconds"] is not None and r["seconds"] < left - 0.5 * self.period_s
            refresh_s.append(r["seconds"] if done else None)
        end = start + len(frames) * period
        if self.time < end - 0.5 * self.period_s:
            self.run(end - self.time)
        complete = sum(s is not None for s in refresh_s)
        out = {"frames": len(frames), "fps": fps, "complete": complete,
               "achieved_fps": complete / (len(frames) * period), "refresh_s": refresh_s,
               "rms_error_m": None, "max_error_m": None}
        if self.is_simulated:
            rec = self.recording()
            since = rec["time_s"] >= start - 0.5 * self.period_s  # the ticks of this animation
            if since.any():
                t = rec["time_s"][since] - start
                due = np.clip(np.floor(t / period + 1e-9).astype(int), 0, len(frames) - 1)
                truth = rec["true_height_m"][since].reshape(-1, self.rows, self.cols)
                err = truth - frames[due]
                out["rms_error_m"] = float(np.sqrt(np.mean(err**2)))
                out["max_error_m"] = float(np.abs(err).max())
        return out

    def push(self, pin: tuple[int, int], force_n: float) -> None:
        """Push ``pin`` (x, y) up with ``force_n`` N on whatever is on it, through the supply
        line: its column alone open, its row valve open to the line once the line has come to
        the pressure for that force (``force + the load that holds a pin + its friction``, over
        the piston's area). For the remote end of a link, which presses its environment with
        the operator's force and reads what it pressed from where the pin stops
        (``signals["push_force_n"]`` is the line's force on the pin beyond what holds it, NaN
        elsewhere). Needs a shape on display (``ValueError`` otherwise), takes effect once it
        is at rest and lasts until :meth:`end_push`, a push of another pin, a display, STOP
        ALL, or a failure (the pump lost, or the line not at the push's pressure within 2 s:
        ``counters()["push_failures"]`` counts them); meanwhile the device does not look for
        touches or keep its shape. Another force for the same pin only changes the line's
        pressure. A force outside ``[0, push_limits["max_force_n"]]`` or a pin off the device
        raises ``ValueError``."""
        x, y = self._pin(pin)
        self._refuse_disabled(x, y, "push")
        snap = self.snapshot()
        # Before its first tick the loop has published nothing: no shape is shown either.
        if snap["time_s"] <= 0.0 or np.isnan(snap["signals"]["display_target_m"]).all():
            raise ValueError("a push needs a shape on display; display one first")
        self._rt.push(y, x, float(force_n))

    def end_push(self) -> None:
        """End a push: the line goes back to what it did before (its regulator, or a supply
        profile in progress) and the pushed pin's column is refreshed back to the shape."""
        self._rt.end_push()

    @property
    def push_limits(self) -> dict[str, float]:
        """How a push works here (SI): ``max_force_n``, ``bottom_area_m2``, ``top_load_n``
        (what the line holds on a pin at rest), ``friction_n``, the line's range ``min_pa``
        … ``max_pa``, and ``sealed_stiffness_n_per_m``, a sealed pin's."""
        return cast(dict[str, float], dict(self._rt.push_limits()))  # every limit is a float

    # --- haptic level ---------------------------------------------------------------------

    def set_mode(self, name: str, **params: float | bool) -> None:
        """Choose how touched pins answer a finger: ``"rigid"`` (hold the shape), ``"admittance"``
        (the force estimate drives each pin's material), ``"impedance"`` (force from depth
        through the supply pressure) or ``"shaping"`` (mould by hand). ``params`` are the mode's
        parameters by name, SI (see :data:`digital_clay.haptics.MODES`; flags as bools), the
        rest at their defaults. A wrong name or a value out of range raises ``ValueError``
        naming the allowed range, and the present mode stays."""
        from . import haptics

        values = haptics.parameter_values("mode", haptics.MODES, name, params)
        self._rt.set_haptic_mode(name, values)
        self._mode = {"name": name, "params": haptics.named(haptics.MODES, name, values)}
        self._events.append({"event": "mode", "time_s": self.time, **self._mode})

    @property
    def mode(self) -> dict[str, Any]:
        """The haptic mode in force: ``{"name", "params"}``."""
        return dict(self._mode)

    def set_material(self, name: str, region: tuple[int, int, int, int] | None = None, **params: float | bool) -> None:
        """Give pins a material, rendered by the admittance mode: ``"elastic"``, ``"viscous"``,
        ``"plastic"``, ``"clay"``, ``"creep"`` or ``"buckling"`` with its parameters by name, SI
        (see :data:`digital_clay.haptics.MATERIALS`). ``region`` is ``(x, y, width, height)`` in
        pins (default: the whole surface). Errors as :meth:`set_mode`; nothing changes on one."""
        from . import haptics

        values = haptics.parameter_values("material", haptics.MATERIALS, name, params)
        x, y, w, h = (0, 0, self.cols, self.rows) if region is None else region
        for label, v in (("x", x), ("y", y), ("width", w), ("height", h)):
            if not isinstance(v, numbers.Integral) or v < 0:
                raise ValueError(f"region {label} must be a non-negative whole number of pins, got {v!r}")
        self._rt.set_material(name, values, int(y), int(x), int(h), int(w))
        self._events.append({"event": "material", "time_s": self.time, "name": name, "region": [x, y, w, h],
                             "params": haptics.named(haptics.MATERIALS, name, values)})

    # --- supply level ---------------------------------------------------------------------

    #: The supply-pressure controllers: the thesis' law (eq. 6.12-6.15) and ours.
    SUPPLY_CONTROLLERS = ("default", "thesis")

    def set_supply_pressure(self, pa: _Profile, controller: str = "default") -> None:
        """Regulate the supply line's pressure: ``pa`` is a setpoint (Pa gauge) or a profile
        ``(times_s, pa)`` from now (linear between points, the last one held). ``controller``
        is ``"default"`` (ours: the line model inverted, fast and robust) or ``"thesis"`` (the
        thesis' feed-forward inlet + PI outlet law). Setpoints must lie between the pressure
        that holds the pins and the regulator's (``params["supply_line"]["holding_pressure_pa"]``
        … ``params["supply"]["supply_pressure_pa"]``); a bad setpoint or profile raises
        ``ValueError``/``TypeError`` and the present setpoint stays. Takes effect at the next
        tick; :meth:`release_supply` (and :meth:`stop_all`) put the line back on its
        regulator."""
        if controller not in self.SUPPLY_CONTROLLERS:
            raise ValueError(f"controller must be one of {', '.join(self.SUPPLY_CONTROLLERS)}, got {controller!r}")
        if isinstance(pa, numbers.Real) and not isinstance(pa, bool):
            from .units import PSI

            lo, hi = self._params["supply_line"]["holding_pressure_pa"], self._params["supply"]["supply_pressure_pa"]
            if not lo <= pa <= hi:  # NaN included
                raise ValueError(f"supply pressure setpoint {float(pa):.6g} Pa ({pa / PSI:.1f} psi) is not allowed; it "
                                 f"must be in [{lo:.6g}, {hi:.6g}] Pa ({lo / PSI:.1f} to {hi / PSI:.1f} psi)")
            times, values = [0.0], [float(pa)]
        else:
            times, values = _profile("supply pressure (Pa)", pa)
        self._rt.set_supply_profile(times, values, controller)
        self._events.append({"event": "supply_pressure", "time_s": self.time, "controller": controller,
                             "points": len(values)})

    def reset_supply(self, pa: float) -> None:
        """Put the simulated supply line at ``pa`` (Pa gauge), its flow valves at rest — for
        experiments that start from a vented line (``0``)."""
        self._rt.reset_supply(_finite_number("line pressure (Pa)", pa, -1e5, 1e6))

    def drive_supply(self, inlet: float = 0.0, outlet: float = 0.0, source: bool = False, vent: bool = False) -> None:
        """Drive the supply line's valves directly (bench tests): the inlet and outlet flow
        valves' duties (fractions in [0, 1]) and the large source and vent valves."""
        self._rt.set_supply_open_loop(float(inlet), float(outlet), bool(source), bool(vent))

    def supply_flow_volumes(self) -> tuple[float, float]:
        """Volumes the simulated inlet and outlet flow valves have passed so far, m³."""
        return cast(tuple[float, float], tuple(self._rt.supply_flow_volumes()))

    def release_supply(self) -> None:
        """Stop regulating: the supply line goes back on its regulator (source valve open)."""
        self._rt.release_supply()

    def set_pump_lost(self, lost: bool = True) -> None:
        """Simulate a loss of the pump's pressure (or, with ``False``, its return). The
        supervisor reports it (``snapshot()["supply_lost"]``, the recording's ``supply_lost``
        column, ``counters()["supply_lost"]``)."""
        self._rt.set_pump_lost(bool(lost))

    def stop_all(self) -> None:
        """The safe state: every row valve closed, every column sealed (the pins hold where
        they are), the surface level and every pin controller idle, the supply line back on
        its regulator (a pressure setpoint is released). Takes effect at the next tick."""
        self._rt.stop_all()
        self._rt.set_column_open([False] * self.cols)
        self._events.append({"event": "stop_all", "time_s": self.time})

    def press(self, center: tuple[float, float], radius_pins: float, height: _Profile,
              stiffness: float | None = None, damping: float | None = None) -> list[tuple[int, int]]:
        """Press a flat fingertip on every pin within ``radius_pins`` of ``center`` (pin
        coordinates, may be fractional): each of those pins gets a finger following the tip
        ``height`` (m; a constant or ``(times_s, heights)`` from now). Returns the pins touched;
        ``set_environment(pin, "free")`` lifts it again."""
        cx, cy = (_finite_number("center x", center[0]), _finite_number("center y", center[1]))
        radius = _finite_number("radius_pins", radius_pins, 0.0, 1e4)
        pins = [(x, y) for y in range(self.rows) for x in range(self.cols) if (x - cx) ** 2 + (y - cy) ** 2 <= radius**2]
        if not pins:
            raise ValueError(f"no pin lies within {radius} pins of {center}")
        kw = {k: v for k, v in (("stiffness", stiffness), ("damping", damping)) if v is not None}
        for pin in pins:
            self.set_environment(pin=pin, kind="finger", height=height, **kw)
        return pins

    def shape(self) -> npt.NDArray[np.float64]:
        """The measured surface: sensor heights, m, shape ``(rows, cols)``."""
        return self.read().heights_m

    def reset(self, height: float | Sequence[float] = 0.0) -> None:
        """Put every pin at rest at ``height`` m (a number or one value per pin), valves
        closed."""
        h = np.broadcast_to(np.asarray(height, dtype=float), (self.rows, self.cols)).ravel()
        stroke = self._params["pin"]["stroke_m"]
        if not np.all(np.isfinite(h)) or h.min() < 0 or h.max() > stroke:
            raise ValueError(f"heights must be finite and in [0, {stroke}] m")
        self._rt.reset(h.tolist())

    def set_environment(self, pin: tuple[int, int], kind: str, **kw: _Profile) -> None:
        """Put something on pin ``(x, y)``.

        * ``"free"``: nothing.
        * ``"spring"``: ``stiffness`` (N/m), ``engage_height`` (m, default 0) — Fig. 4.3.
        * ``"stop"``: ``height`` (m), optional ``stiffness`` (N/m) and ``damping`` (N·s/m),
          defaults from the device file's ``[contact]`` — Fig. 5.2.
        * ``"finger"``: either ``height`` (fingertip height, m) or ``force`` (N, pressing
          down), each a constant or ``(times_s, values)`` interpolated linearly from now;
          optional ``stiffness``/``damping`` of the pad for ``height``.
        * ``"hand"``: a human finger: the hand pushes a fingertip ``mass`` (kg) with ``force``
          (N, down; negative lifts; a constant or ``(times_s, values)``) through its pad
          (``stiffness`` N/m, ``damping`` N·s/m), the hand damped by ``hand_damping`` N·s/m
          (defaults :data:`HAND_DEFAULTS`). The fingertip starts at rest on the pin.
        """
        x, y = self._pin(pin)
        contact = self._params["contact"]
        allowed = {"free": set(), "spring": {"stiffness", "engage_height"},
                   "stop": {"height", "stiffness", "damping"},
                   "finger": {"height", "force", "stiffness", "damping"},
                   "hand": {"force", *HAND_DEFAULTS}}
        if kind not in allowed:
            raise ValueError(f"kind must be one of {', '.join(ENVIRONMENTS)}; got {kind!r}")
        unknown = set(kw) - allowed[kind]
        if unknown:
            raise TypeError(f"set_environment(kind={kind!r}) takes {sorted(allowed[kind]) or 'no options'}; "
                            f"got unexpected {sorted(unknown)}")
        if kind == "free":
            self._rt.env_free(x, y)
        elif kind == "hand":
            if "force" not in kw:
                raise TypeError("a hand needs force= (N, pressing down)")
            times, values = _profile("force", kw["force"])
            opts = {k: _finite_number(k, kw.get(k, v)) for k, v in HAND_DEFAULTS.items()}
            self._rt.env_hand(x, y, times, values, opts["mass"], opts["stiffness"], opts["damping"],
                              opts["hand_damping"])
        elif kind == "spring":
            if "stiffness" not in kw:
                raise TypeError("a spring needs stiffness= (N/m)")
            self._rt.env_spring(x, y, _finite_number("stiffness", kw["stiffness"]),
                                _finite_number("engage_height", kw.get("engage_height", 0.0)))
        elif kind == "stop":
            if "height" not in kw:
                raise TypeError("a stop needs height= (m above the bottom stop)")
            self._rt.env_stop(x, y, _finite_number("height", kw["height"]),
                              _finite_number("stiffness", kw.get("stiffness", contact["stop_stiffness_n_per_m"])),
                              _finite_number("damping", kw.get("damping", contact["stop_damping_n_s_per_m"])))
        else:
            if ("height" in kw) == ("force" in kw):
                raise TypeError("a finger needs exactly one of height= (m) or force= (N)")
            if "height" in kw:
                times, values = _profile("height", kw["height"])
                self._rt.env_finger_position(
                    x, y, times, values,
                    _finite_number("stiffness", kw.get("stiffness", contact["finger_stiffness_n_per_m"])),
                    _finite_number("damping", kw.get("damping", contact["finger_damping_n_s_per_m"])))
            else:
                if "stiffness" in kw or "damping" in kw:
                    raise TypeError("stiffness/damping apply to a finger given by height=, not force=")
                times, values = _profile("force", kw["force"])
                self._rt.env_finger_force(x, y, times, values)

    def _pin(self, pin: tuple[int, int]) -> tuple[int, int]:
        try:
            x, y = pin
        except (TypeError, ValueError):
            raise TypeError(f"pin must be a pair (x, y) of integers, got {pin!r}") from None
        for name, v in (("x", x), ("y", y)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise TypeError(f"pin {name} must be an integer, got {type(v).__name__}")
        if not (0 <= x < self.cols and 0 <= y < self.rows):
            raise ValueError(f"pin ({x}, {y}) is outside the {self.cols}x{self.rows} device "
                             f"(0 <= x < {self.cols}, 0 <= y < {self.rows})")
        return int(x), int(y)

    # --- observing ----------------------------------------------------------------------

    def read(self) -> Reading:
        """Sample the sensors now, as a controller would."""
        s = self._rt.sample()
        return Reading(time_s=s["time_s"], heights_m=s["heights_m"].reshape(self.rows, self.cols),
                       line_pressure_pa=s["line_pressure_pa"])

    def truth(self) -> Truth:
        """The twin's true state (not available on hardware)."""
        t: dict[str, Any] = dict(self._rt.truth())
        line = float(t.pop("line_pressure_pa"))
        vent = float(t.pop("vent_valve_pressure_pa"))
        return Truth(**{k: v.reshape(self.rows, self.cols) for k, v in t.items()},
                     line_pressure_pa=line, vent_valve_pressure_pa=vent)

    def recording(self) -> Recording:
        """Every tick recorded so far (columns in SI units). Not while the wall-clock loop
        runs: use :meth:`start_recording` / :meth:`stop_recording` then."""
        return self._as_recording(self._rt.recording())

    def start_recording(self, seconds: float = 60.0, path: str | os.PathLike[str] | None = None,
                        chunk_s: float = 1.0) -> None:
        """Record from the next tick into fresh space for ``seconds`` (later ticks are counted
        as dropped), forgetting what was recorded before. Works while the wall-clock loop runs,
        without pausing it.

        With ``path``, the recording streams to that file as it is taken instead: every
        ``chunk_s`` the loop's recorder is swapped (at a tick boundary, no tick lost) and the
        chunk written and synced to disk by a thread of its own, with the run's events (and a
        serial device's faults) beside it (:class:`digital_clay.recording.RecordingStream`),
        until :meth:`stop_recording`; a process killed mid-run leaves a file that
        :func:`digital_clay.load_recording` reads with at most the chunks not yet synced missing
        (the last one; more only while the disk is slower to sync than a chunk, up to
        :data:`STREAM_PENDING_CHUNKS`). A write that fails is raised by :meth:`stop_recording`.
        In virtual time a chunk is written between calls that advance time."""
        if self._stream is not None:
            raise RuntimeError(f"a recording is already streaming to {self._stream.path}; stop it first")
        if path is None:
            seconds = _finite_number("seconds", seconds, 0.0, 3600.0)
            self._rt.swap_recorder(self._recorded_ticks(seconds), True)
            return
        import queue
        import threading

        from .recording import RecordingStream

        chunk_s = _finite_number("chunk_s", chunk_s, 0.05, 60.0)
        meta = {"device": self._params["device"]["name"], "rows": self.rows, "cols": self.cols, "seed": self._seed,
                "period_s": self.period_s, "every": self.recording_cost["every"], "chunk_s": chunk_s, "events": []}
        self._stream = RecordingStream(path, meta)
        self._stream_chunk_s = chunk_s
        self._stream_events = len(self._events)
        self._stream_stop = threading.Event()
        self._stream_pending: queue.Queue[tuple[dict[str, Any], list[dict[str, Any]]] | None] = \
            queue.Queue(STREAM_PENDING_CHUNKS)
        self._stream_error: BaseException | None = None
        self._rt.swap_recorder(self._chunk_ticks(), True)
        # Two threads: one swaps the loop's recorder on a fixed grid, the other writes and syncs,
        # so that a disk slow to sync delays the file, never the swap (the recorder's room for
        # three chunks would otherwise fill, and the ticks beyond it be dropped).
        self._stream_thread = threading.Thread(target=self._stream_loop, name="recording-swap", daemon=True)
        self._stream_writer = threading.Thread(target=self._stream_write_loop, args=(self._stream,),
                                               name="recording-write", daemon=True)
        self._stream_writer.start()
        self._stream_thread.start()

    def _chunk_ticks(self) -> int:
        # Room for three chunks: the swap may be late by a chunk or two.
        return self._recorded_ticks(3 * self._stream_chunk_s)

    def _stream_loop(self) -> None:
        import time

        due = time.monotonic()
        while True:
            # On the grid, unless a stall put the swap behind it: then from now.
            due = max(due + self._stream_chunk_s, time.monotonic())
            if self._stream_stop.wait(due - time.monotonic()):
                return
            self._stream_pending.put(self._take_chunk(True))

    def _stream_write_loop(self, stream: RecordingStream) -> None:
        while (chunk := self._stream_pending.get()) is not None:
            if self._stream_error is not None:
                continue  # the file is broken: drain, so that the swaps never wait
            try:
                stream.append(*chunk)
            except Exception as e:  # noqa: BLE001 - reported by stop_streaming
                self._stream_error = e

    def _take_chunk(self, on: bool) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        """Swap the loop's recorder for a fresh one (``on``: that records) and return what it
        recorded with the events since the last chunk."""
        cols = self._rt.swap_recorder(self._chunk_ticks() if on else 0, on)
        dropped = int(cols.pop("dropped_ticks"))
        cols.pop("forgotten_ticks")
        cols.pop("every")
        events = [dict(e) for e in self._events[self._stream_events:]]
        self._stream_events += len(events)
        health = self._rt.link_health()
        if health:
            seen = getattr(self, "_stream_faults", 0)
            events += [{"event": "device_fault", **f} for f in health["faults"][seen:]]
            self._stream_faults = len(health["faults"])
        events.append({"event": "chunk", "ticks": int(len(cols["time_s"])), "dropped_ticks": dropped,
                       "counters": self.counters()})
        return cols, events

    def stop_recording(self) -> Recording:
        """Stop recording and return what was recorded (since :meth:`start_recording`, or
        since the start). Works while the wall-clock loop runs, without pausing it. A streamed
        recording writes its last chunk, closes its file and is read back from it."""
        if self._stream is None:
            return self._as_recording(self._rt.swap_recorder(0, False))
        from .recording import load_recording

        return load_recording(self.stop_streaming())

    def stop_streaming(self) -> Path:
        """Stop a recording streamed to a file (:meth:`start_recording` with ``path``): write its
        last chunk and close the file, without reading it back (a long recording need not fit
        in memory: :func:`digital_clay.recording.stream_to_parquet` converts it a chunk at a
        time). Returns the file's path."""
        if self._stream is None:
            raise RuntimeError("no recording is streaming to a file (start_recording(path=...) starts one)")
        self._stream_stop.set()
        self._stream_thread.join()
        stream, self._stream = self._stream, None
        try:
            self._stream_pending.put(self._take_chunk(False))
        finally:
            self._stream_pending.put(None)
            self._stream_writer.join()
            stream.close()
        if self._stream_error is not None:
            raise OSError(f"the recording streaming to {stream.path} could not be written "
                          f"({self._stream_error}); what was written before reads back") from self._stream_error
        return stream.path

    def _as_recording(self, cols: dict[str, Any]) -> Recording:
        dropped = int(cols.pop("dropped_ticks"))
        forgotten = int(cols.pop("forgotten_ticks"))
        every = int(cols.pop("every"))
        meta = {"device": self._params["device"]["name"], "rows": self.rows, "cols": self.cols,
                "seed": self._seed, "period_s": self.period_s, "dropped_ticks": dropped,
                "forgotten_ticks": forgotten, "every": every,
                "events": [dict(e) for e in self._events]}
        return Recording(cols, meta)

    def set_recording(self, on: bool) -> None:
        """Turn recording of ticks on (the default) or off."""
        self._rt.set_recording(bool(on))

    @property
    def stack_threads(self) -> int:
        """Threads the control stack's per-pin work runs on: the machine's cores from 2048
        pins, else one (``docs/performance.md``)."""
        return self._rt.stack_threads()

    def set_stack_threads(self, threads: int) -> None:
        """Run the control stack's blocks of rows on ``threads`` threads (1–64; between runs,
        not on the wall clock). Results are the same bits on any thread count; an array under
        2048 pins is one block and gains nothing."""
        if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= 64:
            raise ValueError(f"threads = {threads!r} is not allowed; it must be a whole number in [1, 64]")
        self._rt.set_stack_threads(threads)

    def configure_recording(self, channels: Sequence[str] | None = None, every: int = 1,
                            window_s: float | None = None, budget_bytes: int = RECORD_BUDGET_BYTES) -> dict[str, Any]:
        """Choose what recordings keep, so that their memory stays bounded however long a run
        lasts and however large the array: the controller ``channels`` (names of
        :attr:`signal_names`, all if ``None``; the twin's and sensors' per-pin columns are
        always kept), one tick in ``every``, and at most ``window_s`` seconds of recorded
        ticks in memory (by default as many as ``budget_bytes`` holds). In virtual time the
        newest window is kept and older ticks are forgotten (``recording().meta
        ["forgotten_ticks"]``); on the wall clock no more than the window is reserved and later
        ticks are counted as dropped, unless the recording streams to a file
        (:meth:`start_recording` with ``path``). Starts the recording afresh; returns
        :attr:`recording_cost`."""
        if isinstance(every, bool) or not isinstance(every, numbers.Integral) or not 1 <= every <= 1_000_000:
            raise ValueError(f"every = {every!r} must be an integer in [1, 1000000] (record one tick in every)")
        if isinstance(budget_bytes, bool) or not isinstance(budget_bytes, numbers.Integral) or budget_bytes < 1 << 20:
            raise ValueError(f"budget_bytes = {budget_bytes!r} must be an integer of at least 1 MiB")
        if channels is not None:
            channels = [str(c) for c in channels]
        window = None
        if window_s is not None:
            window_s = _finite_number("window_s", window_s, self.period_s * every, 1e7)
            window = max(1, int(round(window_s / (self.period_s * every))))
        self._rt.set_record_layout(channels, int(every), window, int(budget_bytes))
        return self.recording_cost

    def _recorded_ticks(self, seconds: float) -> int:
        """The ticks a recording of ``seconds`` of device time holds (one in ``every``)."""
        return int(round(seconds / (self.period_s * self.recording_cost["every"])))

    @property
    def recording_cost(self) -> dict[str, Any]:
        """What a recording takes with the present :meth:`configure_recording`:
        ``bytes_per_tick`` (one recorded tick, bytes), ``bytes_per_s`` (a second of device time,
        bytes), ``rate_hz`` (recorded ticks per second), ``every``, ``window_s`` (the seconds
        of device time kept in memory) and ``channels``."""
        layout = self._rt.record_layout()
        rate = 1.0 / (self.period_s * layout["every"])
        window = layout["window_ticks"]
        return {"bytes_per_tick": layout["bytes_per_tick"], "bytes_per_s": layout["bytes_per_tick"] * rate,
                "rate_hz": rate, "every": layout["every"],
                "window_s": None if window is None else window / rate, "channels": list(layout["channels"])}

    def clear_recording(self) -> None:
        """Forget the recorded ticks."""
        self._rt.clear_recording()

    def counters(self) -> dict[str, int]:
        """Loop counters: ticks, supervisor faults, rejected setpoints, overruns, skipped;
        valve activity (``column_switches``: column valves opened or sealed; ``row_valve_ticks``:
        ticks × row valves driving), ``maintenances`` (passes that refreshed the drifted
        columns of a displayed shape), ``hot_areas`` (touches the surface found) and
        ``push_failures`` (pushes ended because the pump was lost or the line did not come to
        the push's pressure within 2 s)."""
        return cast(dict[str, int], dict(self._rt.counters()))  # every counter is an int

    # --- wall clock ---------------------------------------------------------------------

    def start_realtime(self, seconds: float = 3600.0, record_seconds: float = 60.0) -> None:
        """Run the loop on its own thread, paced by the wall clock, for at most ``seconds``.

        Commands (:meth:`open_loop`, :meth:`display`, :meth:`set_environment`, :meth:`press`,
        :meth:`stop_all`) still work and reach the loop through lock-free queues;
        :meth:`snapshot` shows the latest state. If recording is on, room for the first
        ``record_seconds`` is reserved now (a tick never allocates); later ticks are counted as
        dropped (``recording().meta["dropped_ticks"]``).
        """
        seconds = _finite_number("seconds", seconds, 0.0, 1e7)
        record_seconds = _finite_number("record_seconds", record_seconds, 0.0, 3600.0)
        self._rt.start_realtime(int(round(seconds / self.period_s)), self._recorded_ticks(record_seconds))

    def stop_realtime(self) -> dict[str, float]:
        """Stop the wall-clock loop; returns its timing statistics (period, lateness, busy
        time, overruns), s."""
        return cast(dict[str, float], dict(self._rt.stop_realtime()))  # every statistic is a number

    @property
    def running(self) -> bool:
        """Whether the wall-clock loop is running."""
        return self._rt.is_running()

    @property
    def signal_names(self) -> list[str]:
        """Names (with units) of the per-pin signals in :meth:`snapshot`: the true height and
        contact force (NaN on hardware), then every controller channel (estimates, targets,
        force estimates, hot area)."""
        return list(self._rt.signal_names())

    def snapshot(self) -> _core._Snapshot:
        """The loop's latest state, safe to call while it runs: ``time_s``, ``heights_m``
        (``(rows, cols)``), ``line_pressure_pa``, ``row_duty``, ``column_open``, ``busy`` (a
        refresh under way) and ``signals``, a dict of ``(rows, cols)`` arrays named as
        :attr:`signal_names`."""
        s = self._rt.snapshot()
        s["heights_m"] = s["heights_m"].reshape(self.rows, self.cols)
        s["signals"] = {k: v.reshape(self.rows, self.cols) for k, v in s["signals"].items()}
        return s
