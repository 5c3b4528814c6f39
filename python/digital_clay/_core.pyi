"""Python bindings of Digital Clay (private interface of ``digital_clay``); every array crosses as numpy, in SI units."""

from collections.abc import Sequence
from typing import Any, TypeAlias, TypedDict, final

import numpy as np
from numpy.typing import NDArray

__all__ = ["parse_device", "haptic_catalog", "estimate_offline", "DeviceRuntime", "Emulator", "link_budget",
           "MAX_CATCH_UP_TICKS"]

#: The most ticks a simulated device integrates at once to cover the periods a late wall-clock
#: loop skipped (beyond them its time falls behind the wall clock).
MAX_CATCH_UP_TICKS: int

# What a `Vec<f64>` argument accepts: any sequence of numbers, or a numpy array (not a str).
_Floats: TypeAlias = Sequence[float] | NDArray[np.float64]
# What a `Vec<usize>` argument accepts: any sequence of non-negative ints, or a numpy int array.
_Ints: TypeAlias = Sequence[int] | NDArray[np.integer[Any]]
# What a `Vec<bool>` argument accepts: any sequence of bools (ints are refused), or a numpy bool array.
_Bools: TypeAlias = Sequence[bool] | NDArray[np.bool_]
# One link of the budget: name, usable bytes per second (B/s), basis of that figure, fraction used.
_LinkRow: TypeAlias = tuple[str, float, str, float]

class _Jitter(TypedDict):
    """Timing statistics of a wall-clock run, s (as returned by `DeviceRuntime.stop_realtime`)."""

    nominal_period_s: float  # nominal loop period, s
    ticks: int  # ticks run
    overruns: int  # ticks that ended after their deadline
    skipped: int  # periods skipped by the overrun policy
    mean_period_s: float  # mean measured period, s
    std_period_s: float  # standard deviation of the measured period, s
    max_period_s: float  # largest measured period, s
    p50_lateness_s: float  # median lateness of a tick's start after its deadline, s
    p99_lateness_s: float  # 99th percentile of the lateness, s
    max_lateness_s: float  # largest lateness, s
    mean_busy_s: float  # mean time of read + update + write, s
    max_busy_s: float  # largest time of read + update + write, s

class _Counters(TypedDict):
    """Loop counters since the device was made (as returned by `DeviceRuntime.counters`)."""

    ticks: int  # ticks run
    faults: int  # ticks whose commands the supervisor replaced by the safe state
    device_faults: int  # ticks whose device read or write failed
    supply_lost: int  # ticks the supervisor reported the pump lost
    rejected: int  # commands the pipeline rejected
    overruns: int  # wall-clock ticks that ended after their deadline
    skipped: int  # wall-clock periods skipped
    column_switches: int  # column valves switched (each opening or sealing counts one)
    row_valve_ticks: int  # row-valve ticks spent driving (non-zero duty for one tick)
    maintenances: int  # maintenance passes the surface started on a displayed shape
    push_failures: int  # pushes ended because they could not go on
    hot_areas: int  # hot areas the surface found (ticks on which one began)

class _Snapshot(TypedDict):
    """The latest state of the loop (as returned by `DeviceRuntime.snapshot`), SI units."""

    time_s: float  # device time, s
    line_pressure_pa: float  # measured supply-line pressure, Pa gauge
    supply_target_pa: float  # supply-line setpoint, Pa gauge (NaN while on its regulator)
    supply_lost: bool  # whether the supervisor reports the pump lost
    busy: bool  # whether a task (a surface refresh) is under way
    heights_m: NDArray[np.float64]  # measured heights, m, shape (pins,)
    row_duty: NDArray[np.float64]  # row duties, fractions in [-1, 1], shape (rows,)
    column_open: list[bool]  # whether each column's adapters are open
    signals: dict[str, NDArray[np.float64]]  # every per-pin signal by name (see signal_names), shape (pins,)

class _RecordLayout(TypedDict):
    """What recorders keep (as returned by `DeviceRuntime.record_layout`)."""

    channels: list[str]  # the recorded pipeline channels
    every: int  # one tick recorded in `every`
    window_ticks: int | None  # most recorded ticks kept in virtual time (None: no window)
    bytes_per_tick: int  # memory one recorded tick takes, bytes

class _PushLimits(TypedDict):
    """How a push works on this device (as returned by `DeviceRuntime.push_limits`), SI units."""

    max_force_n: float  # largest push force, N
    bottom_area_m2: float  # piston's bottom area, m²
    top_load_n: float  # load the line holds at rest, N
    friction_n: float  # friction, N
    min_pa: float  # lowest line pressure, Pa gauge
    max_pa: float  # highest line pressure, Pa gauge
    sealed_stiffness_n_per_m: float  # a sealed pin's stiffness, N/m

class _Sample(TypedDict):
    """One sample of the sensors (as returned by `DeviceRuntime.sample`), SI units."""

    time_s: float  # device time of the sample, s
    heights_m: NDArray[np.float64]  # measured pin heights above the bottom stop, m, shape (pins,)
    line_pressure_pa: float  # measured supply-line pressure, Pa gauge

class _Truth(TypedDict):
    """The twin's true state (as returned by `DeviceRuntime.truth`), SI units, per-pin arrays of shape (pins,)."""

    height_m: NDArray[np.float64]  # height above the bottom stop, m
    velocity_m_per_s: NDArray[np.float64]  # velocity, m/s (up positive)
    p1_pa: NDArray[np.float64]  # bottom-chamber pressure, Pa gauge
    p2_pa: NDArray[np.float64]  # top-chamber pressure, Pa gauge
    contact_force_n: NDArray[np.float64]  # downward force of the environment on the pin, N
    spool_opening: NDArray[np.float64]  # spool opening, 0 … 1
    line_pressure_pa: float  # supply-line pressure, Pa gauge
    vent_valve_pressure_pa: float  # pressure at the vent valve's end of its pipe, Pa gauge

class _LinkStatus(TypedDict):
    """The device's status flags, from its last status bits (in `_LinkHealth`)."""

    armed: bool
    fault_latched: bool
    watchdog: bool
    estop: bool
    pump_lost: bool
    sensor_fault: bool

class _LinkFault(TypedDict):
    """One fault the device reported over the serial link (in `_LinkHealth`)."""

    time_s: float  # host time since the device was opened, s
    fault: str  # what it was
    pin: int | None  # the pin concerned (row-major index), if one

class _LinkHealth(TypedDict):
    """The serial link's health (as returned by `DeviceRuntime.link_health`)."""

    frames: int  # sensor frames received
    frames_lost: int  # sensor frames sent that never arrived (sequence gaps)
    crc_errors: int  # frames refused for their CRC
    malformed: int  # frames refused for anything else
    latency_ms: float  # last round-trip latency, ms
    latency_max_ms: float  # largest round-trip latency seen, ms
    timeouts: int  # reads that timed out
    reconnects: int  # successful reconnects
    sensor_rejects: int  # height readings at a rail, replaced by the pin's last good one
    status: _LinkStatus  # the device's status flags
    faults: list[_LinkFault]  # every fault reported so far

class _EmulatorStats(TypedDict):
    """What the emulator has done (as returned by `Emulator.stats`)."""

    ticks: int  # ticks run
    commands: int  # valid commands applied
    bad_frames: int  # frames from the host refused (CRC, COBS, length, version, kind)
    sent: int  # frames sent
    dropped: int  # frames dropped by the injection
    corrupted: int  # frames corrupted by the injection
    armed: bool  # whether it is armed
    latched: str | None  # the latched fault's description, if any
    watchdog_trips: int  # times the watchdog tripped
    last_trip_s: float | None  # device time of the last watchdog trip, s
    last_command_s: float | None  # device time of the last valid command, s
    safe: bool  # whether every column is sealed and every valve closed now

def haptic_catalog() -> str:
    """The haptic modes and materials with their parameters (name, unit, default, min, max, doc) as JSON text."""

def parse_device(text: str, origin: str) -> str:
    """Parse and validate device-file (TOML) text; returns it as JSON text (ValueError names key, value, range)."""

def estimate_offline(
    device_toml: str,
    origin: str,
    kind: str,
    heights: _Floats,
    duty: _Floats,
    pins: int,
    dt: float,
    options: dict[str, list[float]],
) -> list[float]:
    """Run velocity estimator `kind` offline over flattened (ticks, pins) heights (m) and duties, `dt` s; returns m/s."""

def link_budget(rows: int, cols: int, rate_hz: float) -> tuple[int, int, list[_LinkRow]]:
    """Bytes per tick up and down for rows × cols at `rate_hz` Hz, and per link (name, B/s, basis, fraction used)."""

@final
class DeviceRuntime:
    """A device with its loop (virtual or wall-clock time); the simulation-only methods raise on hardware."""

    @staticmethod
    def simulated(
        device_toml: str,
        origin: str,
        rows: int,
        cols: int,
        seed: int,
        period_s: float | None = None,
        twin_toml: str | None = None,
        twin_origin: str | None = None,
    ) -> DeviceRuntime:
        """A simulated rows × cols device (twin behind the standard pipeline), loop period `period_s` s;
        `twin_toml` a twin's own device file, named `twin_origin` in messages."""

    @staticmethod
    def serial(
        device_toml: str,
        origin: str,
        path: str,
        rows: int,
        cols: int,
        baud: int = 1000000,
        reconnect_s: float = 3.0,
    ) -> DeviceRuntime:
        """A device on serial port `path` at `baud` Bd, retried `reconnect_s` s on a dropped link; handshakes now."""

    def link_health(self) -> _LinkHealth | None:
        """The serial link's health: frames, errors, latency (ms), status flags, faults (None when simulated)."""

    def clear_device_fault(self) -> None:
        """Ask the device behind a serial link to clear its latched fault (with the next command)."""

    @property
    def is_simulated(self) -> bool:
        """Whether the device is a simulation (truth, environments and reset are available)."""

    @property
    def rows(self) -> int:
        """Rows of the device."""

    @property
    def cols(self) -> int:
        """Columns of the device."""

    @property
    def period_s(self) -> float:
        """Loop period, s."""

    @property
    def time_s(self) -> float:
        """Device time, s (while the wall-clock loop runs: the time of its latest tick)."""

    def pin_models(self) -> list[dict[str, float]]:
        """Each pin's resolved parameters that differ between pins (SI), row-major: ``k_supply``,
        ``k_sink``, ``coulomb``, ``viscous``, ``leakage``, ``opening_delay`` (empty on hardware)."""

    def run_ticks(self, ticks: int) -> None:
        """Run `ticks` ticks in virtual time (releases the GIL)."""

    def set_stack_threads(self, threads: int) -> None:
        """Run the control stack's blocks of rows on `threads` threads (results do not depend on it)."""

    def stack_threads(self) -> int:
        """Threads the control stack runs on."""

    def run_ticks_profiled(self, ticks: int) -> tuple[int, float, float, float, list[tuple[str, float]]]:
        """Run `ticks` ticks in virtual time, timed: returns (ticks, total_s, device_s, pipeline_s,
        stages), s, `stages` the pipeline's time by stage (name, s) in tick order, the supervisor last."""

    def run_duty_profile(self, duty: _Floats) -> None:
        """Run one tick per row of flattened (ticks, rows) `duty` (fractions in [-1, 1]), applied before each tick."""

    def estimator_names(self) -> list[str]:
        """Names of the velocity estimators, in bank order."""

    def use_estimator(self, name: str) -> None:
        """Use velocity estimator `name` for the closed loops."""

    def set_gains(self, pin: int, kp: float, kv: float, kd: float, ff_scale: float, duty_limit: float) -> None:
        """Set the controller gains of pin `pin` (row-major index)."""

    def release(self, pin: int) -> None:
        """Put pin `pin` (row-major index) in open loop (its row duty applies again)."""

    def run_target_profile(self, pin: int, mode: str, targets: _Floats) -> None:
        """Run one tick per target (m for mode "displacement", m/s for "velocity") with pin `pin` in closed loop."""

    def step_twin_only(self, duty: _Floats) -> None:
        """Step the twin alone, bypassing the loop, one tick per row of flattened (ticks, rows) `duty`."""

    def display(self, heights: _Floats, schedule: str, max_ticks: int) -> int:
        """Display flattened (rows, cols) `heights` (m) with `schedule`, running virtual time; returns the ticks run."""

    def push(self, row: int, col: int, force_n: float) -> None:
        """Push pin (`row`, `col`) up with `force_n` N on what is on it, through the supply line."""

    def end_push(self) -> None:
        """End the push: the pushed pin's column is refreshed back to the shape."""

    def push_limits(self) -> _PushLimits:
        """How a push works on this device: largest force (N), piston area (m²), loads (N), line range (Pa), stiffness."""

    def set_plan(self, columns: Sequence[_Ints], moves: Sequence[_Floats]) -> None:
        """Plan the next "planned" refresh: per phase the columns it opens and each row's move (m, one per row)."""

    def display_queued(self, heights: _Floats, schedule: str) -> None:
        """Queue a refresh to flattened (rows, cols) `heights` (m) with `schedule` without running time."""

    def set_supply_profile(self, times: _Floats, pa: _Floats, law: str) -> None:
        """Regulate the supply line along `times` (s from now) and `pa` (Pa gauge) with `law` ("thesis" or "default")."""

    def set_supply_open_loop(self, inlet: float, outlet: float, source: bool, vent: bool) -> None:
        """Drive the supply valves directly: flow-valve duties (fractions in [0, 1]) and the source and vent valves."""

    def supply_flow_volumes(self) -> tuple[float, float]:
        """Volumes the inlet and outlet flow valves have passed since the start, m³."""

    def set_haptic_mode(self, name: str, values: _Floats) -> None:
        """Render touches with haptic mode `name` and its parameter `values` (SI, in the catalog's order)."""

    def set_material(self, name: str, values: _Floats, row: int, col: int, rows: int, cols: int) -> None:
        """Give the pins of rows row..row+rows, columns col..col+cols material `name` with `values` (SI)."""

    def release_supply(self) -> None:
        """Stop regulating the supply line: it goes back on its regulator."""

    def set_pump_lost(self, lost: bool) -> None:
        """Simulate a loss of the pump's pressure (`lost=True`) or its return (between runs)."""

    def reset_supply(self, pa: float) -> None:
        """Put the supply line at `pa` (Pa gauge) with its flow valves at rest (between runs)."""

    def set_pin_enabled(self, pin: int, enabled: bool) -> None:
        """Take pin `pin` (row-major) out of service (`enabled=False`) or put it back."""

    def tracking_bands(self) -> dict[str, dict[str, NDArray[np.float64]]]:
        """Per tracked quantity (friction_n, leakage_m3_per_pa_s, sensor_zero_count) the
        calibrated value and the band's half width of every pin."""

    def recalibrate_pin(self, pin: int, coulomb_n: float = ..., leakage_m3_per_pa_s: float = ...,
                        sensor_zero_count: float = ..., check_only: bool = False) -> None:
        """Give pin `pin` new model values while the device runs (NaN: unchanged); checked first."""

    def stop_all(self) -> None:
        """Every row valve closed, every column sealed, the surface level and every pin idle."""

    def set_row_duty(self, duty: _Floats) -> None:
        """Queue raw signed duties for every row (fractions in [-1, 1], one per row)."""

    def set_column_open(self, open: _Bools) -> None:
        """Queue the open/sealed state of every column (one bool per column)."""

    def sample(self) -> _Sample:
        """Sample the sensors now, outside the loop: time (s), heights (m), line pressure (Pa)."""

    def truth(self) -> _Truth:
        """The twin's true state: heights (m), velocities (m/s), pressures (Pa), forces (N), spool openings."""

    def reset(self, heights: _Floats) -> None:
        """Put every pin at rest at the given heights (m, one per pin, row-major), valves closed."""

    def env_free(self, x: int, y: int) -> None:
        """No environment on pin (x, y)."""

    def env_spring(self, x: int, y: int, stiffness: float, engage_height: float) -> None:
        """A spring of `stiffness` N/m engaging above `engage_height` m on pin (x, y)."""

    def env_stop(self, x: int, y: int, height: float, stiffness: float, damping: float) -> None:
        """A rigid stop at `height` m (`stiffness` N/m, `damping` N·s/m) over pin (x, y)."""

    def env_finger_position(
        self, x: int, y: int, times: _Floats, heights: _Floats, stiffness: float, damping: float
    ) -> None:
        """A finger following a height profile (`times` s, `heights` m; N/m, N·s/m) over pin (x, y)."""

    def env_finger_force(self, x: int, y: int, times: _Floats, forces: _Floats) -> None:
        """A finger pressing with a force profile (`times` s, `forces` N, down) on pin (x, y)."""

    def env_hand(
        self,
        x: int,
        y: int,
        times: _Floats,
        forces: _Floats,
        mass: float,
        stiffness: float,
        damping: float,
        hand_damping: float,
    ) -> None:
        """A hand pressing a fingertip (kg, N/m, N·s/m) on pin (x, y) with a force profile (s, N down)."""

    def set_recording(self, on: bool) -> None:
        """Turn recording on or off."""

    def set_record_layout(
        self, channels: Sequence[str] | None, every: int, window_ticks: int | None, budget_bytes: int
    ) -> None:
        """Choose what recorders keep: `channels` (None: all), one tick in `every`, a window (ticks) or budget (bytes)."""

    def record_layout(self) -> _RecordLayout:
        """What recorders keep: channels, every, window_ticks (None: no window), bytes_per_tick (bytes)."""

    def clear_recording(self) -> None:
        """Forget the recorded ticks."""

    def recording(self) -> dict[str, Any]:
        """The recorded ticks: columns as float64 arrays, (ticks,), (ticks, pins) or (ticks, rows), plus int counts."""

    def swap_recorder(self, record_ticks: int, on: bool) -> dict[str, Any]:
        """Put a fresh recorder (room for `record_ticks` ticks, recording if `on`) in place; returns the old ticks."""

    def counters(self) -> _Counters:
        """Loop counters: ticks, faults, rejected setpoints, overruns, skipped periods, valve activity."""

    def start_realtime(self, ticks: int, record_ticks: int) -> None:
        """Start the wall-clock loop on its own thread for at most `ticks` ticks, recording room `record_ticks`."""

    def is_running(self) -> bool:
        """Whether the wall-clock loop is running."""

    def stop_realtime(self) -> _Jitter:
        """Stop the wall-clock loop; returns its timing statistics (s)."""

    def signal_names(self) -> list[str]:
        """Names of the per-pin signals of `snapshot` (true state, then controller channels), with units."""

    def snapshot(self) -> _Snapshot:
        """The latest state of the loop (readable while it runs): time (s), heights (m), pressure (Pa), signals."""

@final
class Emulator:
    """The twin behind the Digital Clay protocol on a pseudo-terminal (`dclay emulate`)."""

    def __new__(cls, device_toml: str, origin: str, rows: int, cols: int, seed: int) -> Emulator:
        """Start the twin of the device-file text (rows × cols, noise seed `seed`) behind a new pseudo-terminal."""

    @property
    def path(self) -> str:
        """The pseudo-terminal a host opens (a filesystem path)."""

    def inject(
        self,
        drop_rate: float = 0.0,
        corrupt_rate: float = 0.0,
        delay_s: float = 0.0,
        stall_s: float = 0.0,
        stuck_pin: int | None = None,
        railed_pin: int | None = None,
        pump_lost: bool = False,
        dead_row_valve: int | None = None,
        dead_column_valve: int | None = None,
    ) -> None:
        """Inject faults (replacing earlier ones): frame drop/corrupt fractions, delay and stall (s), stuck/railed pins, dead row/column valves."""

    def press(self, x: int, y: int, times: _Floats, forces: _Floats) -> None:
        """A hand pressing pin (x, y) of the emulated twin with a force profile (`times` s, `forces` N, down)."""

    def stats(self) -> _EmulatorStats:
        """What the emulator has done: ticks, commands, refused/sent/dropped/corrupted frames, faults, times (s)."""

    def stop(self) -> None:
        """Stop the emulator and close its pseudo-terminal."""
