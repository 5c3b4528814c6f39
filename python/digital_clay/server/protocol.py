"""The network protocol: request bodies of the HTTP API and the WebSocket messages.

Every message is JSON. Units are labelled in the field names and are the ones a person reads
(mm, mm/s, N, psi); the device works in SI inside. Arrays of pins are flat, row-major
(``index = x + cols·y``), as the device's recordings are.

The WebSocket schema (``websocket.schema.json`` beside this file, also served at
``/api/websocket.schema.json``) is generated from these models by :func:`websocket_schema`
(``dclay schema`` rewrites it); a test checks that the committed
file matches.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, TypeAdapter

#: Version of the message set; a client can refuse a server it does not understand.
PROTOCOL_VERSION = 1
#: Largest WebSocket message taken, bytes (a 100×100 shape in mm fits with room).
MAX_MESSAGE_BYTES = 256 * 1024
#: Largest JSON request body taken, bytes.
MAX_JSON_BYTES = 1024 * 1024
#: Largest upload (image, STL) taken, bytes.
MAX_UPLOAD_BYTES = 8 * 1024 * 1024
#: Largest recording (Parquet) taken for a replay, bytes (a minute of a 5×5 device is ≈150 MB).
MAX_REPLAY_BYTES = 512 * 1024 * 1024
#: Most frames a replay carries (its rate is lowered for long recordings to stay within).
MAX_REPLAY_FRAMES = 20_000
#: Messages per second a WebSocket client may send on average, and the burst it may send.
RATE_PER_S = 100.0
RATE_BURST = 200.0
#: Telemetry rates a client may ask for, Hz.
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 60.0
#: Deepest fingertip travel of a depth press, mm, and the largest push of a force press, N.
MAX_PRESS_DEPTH_MM = 20.0
MAX_PRESS_FORCE_N = 3.0

#: Faults of a device's log that telemetry carries (the newest; ``faults_total`` counts them all).
LINK_FAULTS_SHOWN = 8

#: A haptic parameter's value: a number in the catalog's SI unit, or true/false for a flag.
HapticValue = Union[StrictFloat, StrictBool]

SCHEMA_PATH = Path(__file__).with_name("websocket.schema.json")


class _Message(BaseModel):
    """Fields every client message has."""

    model_config = ConfigDict(extra="forbid")
    id: int | str | None = Field(None, description="Echoed in the ack or error that answers this message")


# --- bodies shared by HTTP and WebSocket ---------------------------------------------------

class ShapeBody(_Message):
    """A shape to display."""

    heights_mm: list[float] = Field(..., description="Target height of every pin above its bottom stop, mm, "
                                                     "flat row-major (rows·cols values)")
    schedule: Literal["grouped", "column"] = Field("grouped", description="grouped: agreeing columns together; "
                                                                          "column: the thesis' column by column")
    clip: bool = Field(False, description="clip out-of-stroke heights instead of refusing them")


class PrimitiveBody(_Message):
    """A shape from the library, sized to the device."""

    name: Literal["plane", "ramp", "sphere_cap", "saddle", "wave", "checkerboard", "random"]
    params: dict[str, float] = Field(default_factory=dict, description="Options of the primitive, in mm for "
                                                                      "heights and pins for lengths")
    schedule: Literal["grouped", "column"] = "grouped"


class PinHeightBody(_Message):
    """One pin's height in the displayed shape; the other pins keep theirs."""

    x: int = Field(..., description="Pin column")
    y: int = Field(..., description="Pin row")
    height_mm: float = Field(..., description="Target height above the bottom stop, mm, within the stroke")
    schedule: Literal["grouped", "column"] = "grouped"


class ModeBody(_Message):
    """The surface's mode: ``display`` (show and hold the shape) or ``off`` (the safe state); see
    ``GET /api/state``. How a touched pin answers a finger is the haptic mode (HapticBody)."""

    mode: str


class HapticBody(_Message):
    """The haptic mode: how touched pins answer a finger (``hello.haptic_modes`` or
    ``GET /api/haptic`` list the modes with their parameters, units, defaults and ranges)."""

    mode: str = Field(..., description="rigid, admittance, impedance or shaping")
    params: dict[str, HapticValue] = Field(default_factory=dict, description=(
        "The mode's parameters by name, in SI units as the catalog lists them (m, m/s, s, kg, N/m, N s/m, Pa, "
        "Hz); flags as true/false. Parameters left out take their defaults"))


class RegionBody(BaseModel):
    """A rectangle of pins: columns x … x + width − 1, rows y … y + height − 1."""

    model_config = ConfigDict(extra="forbid")
    x: int = Field(..., description="First column")
    y: int = Field(..., description="First row")
    width: int = Field(..., description="Columns, at least 1")
    height: int = Field(..., description="Rows, at least 1")


class MaterialBody(_Message):
    """What pins feel like under a finger, rendered by the haptic mode ``admittance``
    (``hello.materials`` or ``GET /api/haptic`` list the materials with their parameters)."""

    material: str = Field(..., description="elastic, viscous, plastic, clay, creep or buckling")
    params: dict[str, HapticValue] = Field(default_factory=dict, description=(
        "The material's parameters by name, in SI units as the catalog lists them (N/m, N s/m, N, m, s); "
        "parameters left out take their defaults"))
    region: RegionBody | None = Field(None, description="The pins that take it; the whole surface if omitted")


class PressBody(_Message):
    """Press the simulated fingertip on a pin (simulation only): to a depth (the fingertip goes
    where it is told, however hard the pin pushes back) or with a force (a human finger: the
    hand pushes a fingertip mass through its pad). Give exactly one of ``depth_mm`` and
    ``force_n``."""

    x: int = Field(..., description="Pin column")
    y: int = Field(..., description="Pin row")
    depth_mm: float | None = Field(None, description="How far the fingertip goes below the pin's top as it was "
                                                     f"when this press began, mm, 0–{MAX_PRESS_DEPTH_MM:g}")
    force_n: float | None = Field(None, description=f"How hard the finger pushes down, N, 0–{MAX_PRESS_FORCE_N:g}, "
                                                    "shared by the pins under the fingertip; a release lifts it "
                                                    "with a negative force, then frees the pins")
    radius_pins: float = Field(0.5, description="Fingertip radius, pins (0.5: one pin)")


class SupplyBody(_Message):
    """Regulate the supply line's pressure at a setpoint (see ``hello.supply`` or ``GET /api/supply``
    for the controllers and the allowed range)."""

    psi: float = Field(..., strict=True, description="Setpoint, psi gauge, within the range the device allows "
                                        "(hello.supply.min_psi–max_psi)")
    controller: str = Field("default", description="default: the line model inverted (fast, robust); "
                                                   "thesis: the thesis' feed-forward inlet + PI outlet law")


# --- WebSocket: client → server -----------------------------------------------------------

class DisplayMessage(ShapeBody):
    """Display a shape (see ShapeBody)."""

    type: Literal["display"]


class PrimitiveMessage(PrimitiveBody):
    """Display a library shape (see PrimitiveBody)."""

    type: Literal["primitive"]


class ModeMessage(ModeBody):
    """Switch the surface's mode."""

    type: Literal["mode"]


class HapticMessage(HapticBody):
    """Choose the haptic mode and its parameters (see HapticBody)."""

    type: Literal["haptic"]


class MaterialMessage(MaterialBody):
    """Give pins a material (see MaterialBody)."""

    type: Literal["material"]


class PressMessage(PressBody):
    """Press the simulated fingertip (see PressBody)."""

    type: Literal["press"]


class SupplyMessage(SupplyBody):
    """Regulate the supply line's pressure (see SupplyBody)."""

    type: Literal["supply"]


class SupplyReleaseMessage(_Message):
    """Stop regulating the supply line: it goes back on its regulator."""

    type: Literal["supply_release"]


class ReleaseMessage(_Message):
    """Lift the simulated fingertip."""

    type: Literal["release"]


class StopMessage(_Message):
    """Stop everything: lift the finger and switch the mode to ``off`` (every valve closed,
    every column sealed). Shapes are refused until the mode is ``display`` again."""

    type: Literal["stop"]


class SubscribeMessage(_Message):
    """Choose the telemetry rate and the pin whose details each frame carries."""

    type: Literal["subscribe"]
    rate_hz: float = Field(30.0, description=f"Frames per second, {MIN_RATE_HZ:g}–{MAX_RATE_HZ:g}")
    x: int = 0
    y: int = 0
    observer: str = Field("ekf", description="Force observer whose estimates the frames carry (hello lists them)")


class PingMessage(_Message):
    """Ask for a pong (a liveness check)."""

    type: Literal["ping"]


ClientMessage = Annotated[Union[DisplayMessage, PrimitiveMessage, ModeMessage, HapticMessage, MaterialMessage,
                                PressMessage, ReleaseMessage, StopMessage, SupplyMessage, SupplyReleaseMessage,
                                SubscribeMessage, PingMessage],
                          Field(discriminator="type")]
client_message = TypeAdapter(ClientMessage)


# --- WebSocket: server → client -----------------------------------------------------------

class DeviceInfo(BaseModel):
    """The device: its size, stroke (mm), pin pitch (mm) and loop period (s)."""

    name: str
    rows: int
    cols: int
    stroke_mm: float
    pin_pitch_mm: float
    period_s: float
    simulated: bool
    port: str | None = Field(None, description="The serial port of a device on a link (serial:PATH); null for the "
                                               "twin")


class Choice(BaseModel):
    """A mode or material the device has."""

    name: str
    description: str


class HapticParamSpec(BaseModel):
    """One parameter of a haptic mode or material, from the core's catalog (SI)."""

    name: str
    unit: str = Field(..., description="SI unit (m, m/s, s, kg, N, N/m, N s/m, Pa, Hz, 1 for a fraction); flag: "
                                       "a boolean, true/false")
    default: float
    min: float
    max: float
    doc: str = Field(..., description="What it does")


class HapticChoice(Choice):
    """A haptic mode or a material, with its parameters."""

    params: list[HapticParamSpec]


class Region(BaseModel):
    """A rectangle of pins: columns x … x + width − 1, rows y … y + height − 1."""

    x: int
    y: int
    width: int
    height: int


class MaterialState(BaseModel):
    """A material given to a region of pins, with all its parameters (SI)."""

    material: str
    params: dict[str, float | bool]
    region: Region


class HapticState(BaseModel):
    """The haptic mode in force with all its parameters (SI; flags as booleans), and the materials
    of the surface: regions in the order they were given, each later one over the earlier ones
    where they overlap (only regions still felt somewhere are kept)."""

    mode: str
    params: dict[str, float | bool]
    regions: list[MaterialState]


class HapticInfo(HapticState):
    """The haptic modes and materials the device has (with their parameters) and those in force."""

    modes: list[HapticChoice]
    materials: list[HapticChoice]


class ParamSpec(BaseModel):
    """One option of a library shape: its name (unit suffix included), unit, default and range."""

    name: str
    unit: str = Field(..., description="mm, pins, or empty for a plain number")
    default: float
    min: float
    max: float
    step: float | None = Field(None, description="Granularity (1 for integers), or null for any value")


class PrimitiveSpec(BaseModel):
    """A library shape the device offers and its options."""

    name: str
    params: list[ParamSpec]


class SupplySpec(BaseModel):
    """What the supply line's pressure control takes: its controllers and the setpoints allowed,
    psi gauge (from the pressure that holds the pins to the regulator's)."""

    controllers: list[Choice] = Field(..., description="Controllers a setpoint may name (the first is the default)")
    min_psi: float = Field(..., description="Lowest setpoint taken, psi gauge")
    max_psi: float = Field(..., description="Highest setpoint taken, psi gauge")


class SupplyState(SupplySpec):
    """The supply line now: its pressure, the setpoint and controller while it is regulated, and
    whether the pump is reported lost."""

    pressure_psi: float = Field(..., description="Measured line pressure, psi gauge")
    target_psi: float | None = Field(..., description="Setpoint now, psi gauge; null when not regulating "
                                                      "(the line is on its regulator)")
    controller: str | None = Field(..., description="Controller in use; null when not regulating")
    lost: bool = Field(..., description="The supervisor reports the pump lost: the line is fed but stays under "
                                        "the pressure that holds the pins")


class Limits(BaseModel):
    """What the server takes: message size (bytes), message rate (1/s), telemetry rates (Hz) and
    the simulated finger's deepest press (mm) and largest push (N)."""

    max_message_bytes: int = MAX_MESSAGE_BYTES
    rate_per_s: float = RATE_PER_S
    rate_burst: float = RATE_BURST
    min_rate_hz: float = MIN_RATE_HZ
    max_rate_hz: float = MAX_RATE_HZ
    max_press_depth_mm: float = MAX_PRESS_DEPTH_MM
    max_press_force_n: float = MAX_PRESS_FORCE_N


class HelloFrame(BaseModel):
    """First frame of every connection."""

    type: Literal["hello"] = "hello"
    protocol: int = PROTOCOL_VERSION
    device: DeviceInfo
    modes: list[Choice] = Field(..., description="The surface's modes: display, off")
    haptic_modes: list[HapticChoice] = Field(..., description="How touched pins answer a finger, with parameters")
    materials: list[HapticChoice] = Field(..., description="What pins feel like (in the admittance mode), with "
                                                           "parameters")
    observers: list[str] = Field(..., description="Force observers a subscription may choose")
    primitives: list[PrimitiveSpec] = Field(default_factory=list, description="Library shapes and their options")
    supply: SupplySpec = Field(..., description="The supply-pressure controllers and the setpoints allowed")
    limits: Limits


class PinDetail(BaseModel):
    """The subscribed pin's signals."""

    x: int
    y: int
    height_mm: float
    target_mm: float | None
    velocity_mm_s: float
    force_n: float = Field(..., description="Force estimate of the subscribed observer, N, pushing down")
    force_valid: bool
    true_force_n: float | None = Field(..., description="The twin's true contact force, N; null on hardware")
    shape_mm: float = Field(..., description="The pin's height in the shape last displayed, as it was asked for "
                                             "(a moulded pin's target_mm moves, this does not), mm")
    haptic_target_mm: float | None = Field(None, description="Height the haptic mode renders the pin at, mm; null "
                                                             "when it renders none")
    haptic_force_n: float = Field(0.0, description="Force the haptic mode takes as the finger's (its filtered "
                                                   "estimate), N, down")
    material: str = Field("", description="The pin's material")


class LoopHealth(BaseModel):
    """The real-time loop's counters (since it started), its measured rate, and what it did
    in the last few seconds."""

    rate_hz: float = Field(..., description="Ticks per second of wall time, measured over the last second "
                                            "(0 until measured)")
    nominal_rate_hz: float
    ticks: int
    overruns: int = Field(..., description="Ticks that started late, since the loop started")
    skipped: int = Field(..., description="Whole periods skipped because the loop was too late, since it started")
    faults: int
    rejected: int
    running: bool
    overruns_recent: int = Field(0, description="Overruns within the last window_s")
    skipped_recent: int = Field(0, description="Skipped periods within the last window_s")
    window_s: float = Field(0.0, description="Wall time the recent counts cover, s (up to 5)")
    behind: bool = Field(False, description="The loop is falling behind: it skipped periods or ran late on more "
                                            "than 1 % of its ticks within the window, or runs below 95 % of "
                                            "its nominal rate")


class DeviceStatus(BaseModel):
    """The status flags a device on a serial link sends with every frame."""

    armed: bool = Field(..., description="The device is armed: it applies the commands it is sent")
    fault_latched: bool = Field(..., description="A fault put the device in its safe state (every valve closed) "
                                                 "and it stays there until the fault is cleared")
    watchdog: bool = Field(..., description="The latched fault is the watchdog's: no valid command came in time")
    estop: bool = Field(..., description="The emergency stop is pressed or latched")
    pump_lost: bool = Field(..., description="The device reports the pump's pressure lost")
    sensor_fault: bool = Field(..., description="A height sensor is stuck or at its rail")


class DeviceFault(BaseModel):
    """A fault the device reported, or one the host saw on the link."""

    time_s: float = Field(..., description="When the host logged it, s since the port was opened (the clock of "
                                           "time_s)")
    fault: str = Field(..., description="What it was")
    pin: int | None = Field(None, description="The pin concerned (row-major index x + cols·y), or null")


class LinkHealth(BaseModel):
    """The serial link to a device and what the device reports (counts since the port was opened)."""

    receiving: bool = Field(..., description="Frames arrived within the last 0.25 s; while false the link is down "
                                             "and the status flags are the last ones received")
    frames: int = Field(..., description="Frames received from the device")
    frames_lost: int = Field(..., description="Frames missing from the sequence (dropped on the link)")
    crc_errors: int = Field(..., description="Frames refused for a bad CRC")
    malformed: int = Field(..., description="Frames refused for anything but their CRC (framing, "
                                               "length, layout)")
    latency_ms: float = Field(..., description="A command's send to the first frame that says it was applied, ms "
                                               "(the last)")
    latency_max_ms: float = Field(..., description="The largest latency seen, ms")
    timeouts: int = Field(..., description="Reads that waited too long for a frame")
    reconnects: int = Field(..., description="Times the link was lost and opened again")
    status: DeviceStatus
    faults: list[DeviceFault] = Field(..., description=f"The newest faults reported (at most {LINK_FAULTS_SHOWN}), "
                                                       "oldest first")
    faults_total: int = Field(..., description="Faults reported since the port was opened")


class FingerState(BaseModel):
    """The simulated fingertip, while it presses: to a depth or with a force."""

    pins: list[list[int]] = Field(..., description="[x, y] of every pin under the fingertip")
    depth_mm: float | None = Field(..., description="Fingertip travel asked below the pin's top as it was when "
                                                    "the press began, mm; null for a force press")
    force_n: float | None = Field(None, description="The finger's push, N (all pins together); null for a depth "
                                                    "press")


class RecordingState(BaseModel):
    """The recording under way or the last one."""

    active: bool
    seconds: float = Field(..., description="Length of the recording under way or of the last one, s")
    limit_s: float
    available: bool = Field(..., description="Whether a finished recording can be downloaded")


class TelemetryFrame(BaseModel):
    """The device's state, sent at the subscribed rate. Pin arrays are flat, row-major."""

    type: Literal["telemetry"] = "telemetry"
    seq: int
    time_s: float
    heights_mm: list[float]
    target_mm: list[float | None] = Field(..., description="Displayed shape; null where none is shown")
    velocity_mm_s: list[float]
    force_n: list[float] = Field(..., description="Force estimates of the subscribed observer, N")
    true_force_n: list[float] | None = Field(..., description="True contact forces (simulation), N")
    contact: list[bool]
    hot_area: list[bool]
    supply_psi: float = Field(..., description="Measured supply-line pressure, psi gauge")
    supply_target_psi: float | None = Field(..., description="Supply-pressure setpoint now, psi gauge; null when "
                                                             "not regulating (the line is on its regulator)")
    supply_controller: str | None = Field(..., description="Supply-pressure controller in use; null when not "
                                                           "regulating")
    supply_lost: bool = Field(..., description="The supervisor reports the pump lost: the line is fed but stays "
                                               "under the pressure that holds the pins")
    busy: bool = Field(..., description="A surface refresh is under way (or asked for and not yet taken by the loop)")
    observer: str = Field(..., description="Which force observer force_n comes from")
    mode: str = Field(..., description="The surface's mode: display or off")
    material: str = Field(..., description="The material last given (haptic.regions has every region)")
    haptic: HapticState
    finger: FingerState | None
    pin: PinDetail
    loop: LoopHealth
    recording: RecordingState
    link: LinkHealth | None = Field(None, description="The serial link and the device's status flags; null for the "
                                                      "twin")


class AckFrame(BaseModel):
    """A command was done; ``result`` says what it did."""

    type: Literal["ack"] = "ack"
    id: int | str | None
    result: dict = Field(default_factory=dict)


class ErrorFrame(BaseModel):
    """A message was refused; the connection stays open."""

    type: Literal["error"] = "error"
    id: int | str | None = None
    error: Literal["malformed", "invalid", "too_large", "rate_limited", "unavailable"]
    message: str = Field(..., description="What was wrong and what is allowed")


class PongFrame(BaseModel):
    """The answer to a ping."""

    type: Literal["pong"] = "pong"
    id: int | str | None = None


ServerMessage = Annotated[Union[HelloFrame, TelemetryFrame, AckFrame, ErrorFrame, PongFrame],
                          Field(discriminator="type")]


def websocket_schema() -> dict:
    """JSON Schema of both directions of the WebSocket."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "Digital Clay WebSocket messages",
        "description": "Client-to-server commands and server-to-client frames of /api/ws, protocol "
                       f"version {PROTOCOL_VERSION}. Pin arrays are flat, row-major (index = x + cols*y).",
        "client_to_server": TypeAdapter(ClientMessage).json_schema(),
        "server_to_client": TypeAdapter(ServerMessage).json_schema(),
    }


def write_schema(path: Path = SCHEMA_PATH) -> Path:
    """Write :func:`websocket_schema` to ``path`` (the committed copy by default)."""
    path.write_text(json.dumps(websocket_schema(), indent=2, sort_keys=True) + "\n")
    return path

