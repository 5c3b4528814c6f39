"""The network protocol: request bodies of the HTTP API and the WebSocket messages.

Every message is JSON but telemetry on the WebSocket, which is binary: a fixed header, every
pin's signals as 16-bit integers, then the rest of the frame as a JSON trailer
(:func:`encode_telemetry`, :func:`decode_telemetry`; the byte layout is in
``docs/websocket.md``). Units are labelled in the field names and are the ones a person reads
(mm, mm/s, N, psi); the device works in SI inside. Arrays of pins are flat, row-major
(``index = x + cols·y``), as the device's recordings are.

The WebSocket schema (``websocket.schema.json`` beside this file, also served at
``/api/websocket.schema.json``) is generated from these models by :func:`websocket_schema`
(``dclay schema`` rewrites it); a test checks that the committed
file matches.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union, cast

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictBool, StrictFloat, TypeAdapter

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
#: Longest ramp of a force press, s.
MAX_PRESS_RAMP_S = 30.0
#: Longest text a Braille display takes (what fits is the device's width's to say).
BRAILLE_MAX_CHARS = 40
#: Points a supply-pressure profile may hold (the supply stage's capacity).
SUPPLY_PROFILE_POINTS = 16384

#: Faults of a device's log that telemetry carries (the newest; ``faults_total`` counts them all).
LINK_FAULTS_SHOWN = 8

#: A haptic parameter's value: a number in the catalog's SI unit, or true/false for a flag.
HapticValue = Union[StrictFloat, StrictBool]

SCHEMA_PATH = Path(__file__).with_name("websocket.schema.json")


def _whole(value: object) -> object:
    """A JSON number that is a whole number (2 or 2.0, as JSON Schema's integer) as an int;
    anything else (true, "2", 2.5) is left for the strict int to refuse."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


#: A count or an index: a whole JSON number (2 or 2.0), never true or "2".
WholeNumber = Annotated[int, BeforeValidator(_whole)]


#: How a refresh schedules the columns (see ``Device.display``).
Schedule = Literal["grouped", "column", "gradual", "approximate-gradual", "planned"]


#: What a refused request or message was, as the error body and frame name it.
ErrorKind = Literal["invalid", "malformed", "unavailable", "not_found", "unauthorised", "forbidden_host",
                    "forbidden_origin", "rate_limited", "too_large", "unsupported_media_type", "method_not_allowed",
                    "internal"]


class ErrorBody(BaseModel):
    """The body of every HTTP request that is refused or fails (4xx, 5xx): what kind of
    refusal, and a message that says what was wrong and what is allowed."""

    error: ErrorKind = Field(..., description="invalid: a parameter or the body is out of range or of the wrong "
                                              "type; malformed: the body is not JSON at all; unavailable: not now "
                                              "(mode off, loop stopped, nothing recorded yet, a UI not built); "
                                              "not_found: no such path; unauthorised, forbidden_host, "
                                              "forbidden_origin, rate_limited, too_large, unsupported_media_type, "
                                              "method_not_allowed: the guard's rules; internal: the server failed")
    message: str = Field(..., description="What was wrong and what is allowed, for a person")


class _Message(BaseModel):
    """Fields every client message has. Strict: a number is a JSON number (not true, not "1"),
    as the schemas say."""

    model_config = ConfigDict(extra="forbid", strict=True)
    id: WholeNumber | str | None = Field(None, description="Echoed in the ack or error that answers this message")


# --- bodies shared by HTTP and WebSocket ---------------------------------------------------

class ShapeBody(_Message):
    """A shape to display."""

    heights_mm: list[float] = Field(..., description="Target height of every pin above its bottom stop, mm, "
                                                     "flat row-major (rows·cols values)")
    schedule: Schedule = Field("grouped", description="grouped: agreeing columns together; column: the thesis' "
                                                       "column by column; gradual: through intermediate surfaces, "
                                                       "every pin a fraction of its way each pass; "
                                                       "approximate-gradual: every pin the same step each pass; "
                                                       "planned: the optimising planner's column sets and row "
                                                       "moves, then a grouped correction (up to 8 columns)")
    clip: bool = Field(False, description="clip out-of-stroke heights instead of refusing them")


class AnimationBody(_Message):
    """An animation to play: frames shown one after the other through the matrix drive."""

    frames_mm: list[list[float]] = Field(..., description="Every frame's target heights above the bottom stop, mm, "
                                                          "flat row-major (rows·cols values each)")
    fps: float = Field(..., strict=True, description="Frames per second asked (0.1–60); a frame whose refresh has not "
                                                     "finished when the next is due is superseded by it")
    loop: bool = Field(False, description="start over after the last frame (until stopped)")
    schedule: Schedule = "grouped"


class PrimitiveBody(_Message):
    """A shape from the library, sized to the device."""

    name: Literal["plane", "ramp", "sphere_cap", "saddle", "wave", "checkerboard", "random"]
    params: dict[str, float] = Field(default_factory=dict, description="Options of the primitive, in mm for "
                                                                      "heights and pins for lengths")
    schedule: Schedule = "grouped"
    clip: bool = Field(False, description="clip heights the options put outside the stroke instead of refusing "
                                          "them (the answer's clipped says how many pins)")


class BrailleBody(_Message):
    """Text in six-dot Braille, centred on the device: each character a cell of 3 rows by 2
    columns, one column apart (a–z and space)."""

    text: str = Field(..., min_length=1, max_length=BRAILLE_MAX_CHARS, description="The text, a–z and space")
    raised_mm: float = Field(10.0, description="Height of a raised dot, mm, within the stroke (every other pin at "
                                               "0 mm)")
    schedule: Schedule = "grouped"


class PinHeightBody(_Message):
    """One pin's height in the displayed shape; the other pins keep theirs."""

    x: WholeNumber = Field(..., description="Pin column")
    y: WholeNumber = Field(..., description="Pin row")
    height_mm: float = Field(..., description="Target height above the bottom stop, mm, within the stroke")
    schedule: Schedule = "grouped"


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

    model_config = ConfigDict(extra="forbid", strict=True)
    x: WholeNumber = Field(..., description="First column")
    y: WholeNumber = Field(..., description="First row")
    width: WholeNumber = Field(..., description="Columns, at least 1")
    height: WholeNumber = Field(..., description="Rows, at least 1")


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

    x: WholeNumber = Field(..., description="Pin column")
    y: WholeNumber = Field(..., description="Pin row")
    depth_mm: float | None = Field(None, description="How far the fingertip goes below the pin's top as it was "
                                                     f"when this press began, mm, 0–{MAX_PRESS_DEPTH_MM:g}")
    force_n: float | None = Field(None, description=f"How hard the finger pushes down, N, 0–{MAX_PRESS_FORCE_N:g}, "
                                                    "shared by the pins under the fingertip; a release lifts it "
                                                    "with a negative force, then frees the pins")
    radius_pins: float = Field(0.5, description="Fingertip radius, pins (0.5: one pin)")
    ramp_s: float = Field(0.0, description=f"A force press: how long the push takes to go from the finger's present "
                                           f"force (0 for a new press) to force_n, s, 0–{MAX_PRESS_RAMP_S:g} "
                                           "(0: at once)")


class SupplyBody(_Message):
    """Regulate the supply line's pressure at a setpoint, or along a profile of setpoints (see
    ``hello.supply`` or ``GET /api/supply`` for the controllers and the allowed range)."""

    psi: float | None = Field(None, strict=True, description="Setpoint, psi gauge, within the range the device "
                                                             "allows (hello.supply.min_psi–max_psi)")
    times_s: list[Annotated[float, Field(strict=True)]] | None = Field(
        None, max_length=SUPPLY_PROFILE_POINTS,
        description="Instead of psi, a profile: times from now, s, from 0 and non-decreasing (with profile_psi; "
                    "linear between points, the last one held)")
    profile_psi: list[Annotated[float, Field(strict=True)]] | None = Field(
        None, max_length=SUPPLY_PROFILE_POINTS, description="The profile's setpoints, psi gauge, one per time")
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
    x: WholeNumber = 0
    y: WholeNumber = 0
    observer: str = Field("ekf", description="Force observer whose estimates the frames carry (hello lists them)")


class PingMessage(_Message):
    """Ask for a pong (a liveness check)."""

    type: Literal["ping"]


#: Telemetry frames a client that says what it has seen may have unseen at once: the server
#: skips a frame rather than queue a third, so a client that falls behind gets the newest state,
#: never a backlog of old ones.
FRAMES_IN_FLIGHT = 2
#: A frame unseen this long is taken as lost (a frame the client could not decode), s: the
#: client is not held up by it for longer.
UNSEEN_FORGOTTEN_S = 1.0


class SeenMessage(_Message):
    """The client has taken telemetry frame ``seq`` (sent for every binary frame). From the first
    one on, the server keeps at most FRAMES_IN_FLIGHT frames unseen by this client, skipping
    frames while it is behind (a frame unseen for UNSEEN_FORGOTTEN_S is taken as lost); a client
    that never sends it gets every frame. Not answered, and not counted against the message
    rate. With two frames in flight a client gets at most two frames per round trip: the 30 Hz
    default needs a round trip under 66 ms."""

    type: Literal["seen"]
    seq: WholeNumber = Field(..., ge=0, description="The seq of the telemetry frame taken")


ClientMessage = Annotated[Union[DisplayMessage, PrimitiveMessage, ModeMessage, HapticMessage, MaterialMessage,
                                PressMessage, ReleaseMessage, StopMessage, SupplyMessage, SupplyReleaseMessage,
                                SubscribeMessage, PingMessage, SeenMessage],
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
    velocity_estimator: str | None = Field(None, description="The velocity estimator the controllers use, whose "
                                                             "estimate telemetry's velocities are (difference, abg, "
                                                             "lae or kalman)")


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
    resists: str | None = Field(None, description="A mode: the largest push a touched pin resists on this device, "
                                                  "in words (null for a material)")
    max_force_n: float | None = Field(None, description="A mode: the push beyond which a touched pin gives way, N "
                                                        "(null for a material)")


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
    session: str = Field("", description="The server's session, new each time the server starts: a client that "
                                         "reconnects to another session knows the device's clock and state "
                                         "started again")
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
    rate_hz: float = Field(..., description="Ticks recorded per second (a large array records one tick in several)")
    bytes_per_s: float = Field(..., description="What a second of recording takes, bytes (before compression)")


class RefreshProgress(BaseModel):
    """What the surface's refresh is doing, with its progress."""

    state: Literal["idle", "queued", "planning", "refreshing"] = Field(
        ..., description="idle; queued (asked, not yet taken by the loop); planning (the planned schedule's "
                         "search, before the refresh is queued); refreshing")
    on_target: int = Field(..., description="Pins within the refresh's tolerance of their target")
    pins: int = Field(..., description="Pins with a target")
    elapsed_s: float = Field(..., description="Device time since the refresh was asked, s (0 when idle)")
    eta_s: float | None = Field(..., description="Time left at the pace so far, s: the pins still off target over "
                                                 "the rate at which pins came on target; null until it has made "
                                                 "progress")


class DriftedPin(BaseModel):
    """A pin whose model, as the loop measured it in use, left the band of its calibration:
    its leak, its friction or its sensor's zero is no longer what the controllers run
    (``POST /api/pins/recalibrate`` gives it what was measured, while the device runs)."""

    x: int
    y: int
    quantities: list[str] = Field(..., description="What drifted: leakage, friction, sensor zero")
    message: str = Field(..., description="Each drifted value against its calibrated band, in words")


class DisabledPin(BaseModel):
    """A pin out of service: it failed its check (a stuck or railed sensor, a pin that does not
    move, a valve or a leak out of bounds). Displays leave it out; touches and the haptic modes
    ignore it."""

    x: int
    y: int
    reason: str = Field(..., description="Why it is out of service, as the check found it")


class TelemetryTrailer(BaseModel):
    """The device's state without its pin arrays: the JSON trailer of a binary telemetry
    message on the WebSocket (the pin arrays come before it as 16-bit integers, see
    :func:`encode_telemetry`)."""

    type: Literal["telemetry"] = "telemetry"
    seq: int = Field(..., description="Frame number (also in the binary header)")
    time_s: float = Field(..., description="Device time of the snapshot, s")
    supply_psi: float = Field(..., description="Measured supply-line pressure, psi gauge")
    supply_target_psi: float | None = Field(..., description="Supply-pressure setpoint now, psi gauge; null when "
                                                             "not regulating (the line is on its regulator)")
    supply_controller: str | None = Field(..., description="Supply-pressure controller in use; null when not "
                                                           "regulating")
    supply_lost: bool = Field(..., description="The supervisor reports the pump lost: the line is fed but stays "
                                               "under the pressure that holds the pins")
    busy: bool = Field(..., description="A surface refresh is under way (or asked for and not yet taken by the loop)")
    refresh: RefreshProgress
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
    disabled_pins: list[DisabledPin] = Field(default_factory=list, description="Pins out of service, with why")
    drifted_pins: list[DriftedPin] = Field(default_factory=list, description="Pins whose model left its "
                                                                             "calibrated band in use, with what")


class TelemetryFrame(TelemetryTrailer):
    """The device's state as JSON (``GET /api/telemetry``): the trailer's fields and every
    pin's signals as JSON arrays, flat, row-major. The WebSocket sends the same frame binary
    (:func:`encode_telemetry`)."""

    heights_mm: list[float] = Field(..., description="Measured heights, mm")
    target_mm: list[float | None] = Field(..., description="Displayed shape; null where none is shown")
    velocity_mm_s: list[float]
    force_n: list[float] = Field(..., description="Force estimates of the subscribed observer, N")
    true_force_n: list[float] | None = Field(..., description="True contact forces (simulation), N")
    contact: list[bool] = Field(..., description="In contact: the twin's true contact in simulation, the "
                                "surface's judgement (``touch_sensed``) on hardware")
    hot_area: list[bool]
    touch_sensed: list[bool] = Field(..., description="A finger taken to be on the pin by the surface level: "
                                     "the hot area, or a light touch on a pin kept sealed")


class PinRef(BaseModel):
    """One pin, by its column and row (whole JSON numbers, never true or "2")."""

    model_config = ConfigDict(extra="forbid", strict=True)

    x: WholeNumber = Field(..., ge=0, description="Pin column")
    y: WholeNumber = Field(..., ge=0, description="Pin row")


class RecalibrateRequest(BaseModel):
    """Which pins to give what the loop measured of them (``POST /api/pins/recalibrate``)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    pins: list[PinRef] | None = Field(None, description="Pins; null: every pin that drifted")
    quantities: Literal["drifted", "measured"] = Field("drifted", description="Only what left its band, or "
                                                                              "everything measured on those pins")


class AckFrame(BaseModel):
    """A command was done; ``result`` says what it did."""

    type: Literal["ack"] = "ack"
    id: int | str | None
    result: dict[Any, Any] = Field(default_factory=dict)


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


ServerMessage = Annotated[Union[HelloFrame, TelemetryTrailer, AckFrame, ErrorFrame, PongFrame],
                          Field(discriminator="type")]


# --- WebSocket: binary telemetry ------------------------------------------------------------
#
# One binary message per telemetry frame (little-endian):
#   header (TELEMETRY_HEADER, 32 bytes) | pin arrays, in the order of PIN_ARRAYS, those whose
#   bit is set in the header's field mask | JSON trailer (UTF-8, a TelemetryTrailer) to the end.
# docs/websocket.md has the table; websocket_schema() carries it as "binary_telemetry".

#: First four bytes of a binary telemetry message.
TELEMETRY_MAGIC = b"DCTF"
#: Version of the binary layout; a decoder refuses others.
TELEMETRY_VERSION = 1
#: magic, version, header bytes, seq, rows, cols, field mask, height LSB (nm), velocity LSB
#: (nm/s), force LSB (µN).
TELEMETRY_HEADER = struct.Struct("<4sHHIHHIIII")
#: The 16-bit count that stands for "no value" (no reading, no target, not finite); counts
#: beyond ±32767 are clipped there.
NO_VALUE = -0x8000
MAX_COUNT = 0x7FFF
#: Fixed scales of the signed arrays: velocity 20 µm/s (±655 mm/s), force 1 mN (±32.8 N).
VELOCITY_LSB_NM_PER_S = 20_000
FORCE_LSB_UN = 1_000
#: Height scales a server may choose, nm: the finest with which the stroke fits in 32767 counts
#: (:func:`height_lsb_nm`; 2 µm for strokes up to 65.5 mm, so ±65.5 mm: a reading just under
#: the bottom stop stays negative).
HEIGHT_LSB_CHOICES_NM = (1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000)
#: Bits of the per-pin flags byte.
FLAG_CONTACT, FLAG_HOT_AREA, FLAG_FORCE_VALID, FLAG_TOUCH_SENSED = 1, 2, 4, 8


@dataclass(frozen=True)
class PinArraySpec:
    """One per-pin array of a binary telemetry message: its bit in the header's field mask,
    the key it decodes to (unit in the name), its little-endian type and the header scale its
    counts are multiplied by (None for the flags)."""

    bit: int
    name: str
    dtype: str
    scale: str | None
    doc: str


PIN_ARRAYS = (
    PinArraySpec(0, "heights_mm", "<i2", "height", "Measured height above the bottom stop; -32768: no reading"),
    PinArraySpec(1, "target_mm", "<i2", "height", "Displayed target height; -32768: none shown"),
    PinArraySpec(2, "velocity_mm_s", "<i2", "velocity", "Velocity estimate, up positive; -32768: none"),
    PinArraySpec(3, "force_n", "<i2", "force", "Force estimate of the subscribed observer, pushing down positive; "
                                                "-32768: none"),
    PinArraySpec(4, "true_force_n", "<i2", "force", "The twin's true contact force (simulation only; absent on "
                                                     "hardware)"),
    PinArraySpec(5, "flags", "u1", None, "bit 0: contact, bit 1: hot area, bit 2: force estimate valid, "
                                          "bit 3: touch sensed (the hot area or a light touch on a sealed pin)"),
)


@dataclass
class PinArrays:
    """Every pin's signals, flat row-major, SI: what a telemetry frame carries per pin."""

    heights_m: np.ndarray
    #: NaN where no target is shown.
    target_m: np.ndarray
    velocity_m_per_s: np.ndarray
    force_n: np.ndarray
    #: None on hardware.
    true_force_n: np.ndarray | None
    contact: np.ndarray
    hot_area: np.ndarray
    force_valid: np.ndarray
    touch_sensed: np.ndarray


def height_lsb_nm(stroke_m: float) -> int:
    """The height scale of a device with this stroke (m), nm: the finest of
    :data:`HEIGHT_LSB_CHOICES_NM` that holds the stroke in :data:`MAX_COUNT` counts."""
    for lsb in HEIGHT_LSB_CHOICES_NM:
        if stroke_m <= MAX_COUNT * lsb * 1e-9:
            return lsb
    raise ValueError(f"a stroke of {stroke_m} m does not fit binary telemetry (at most "
                     f"{MAX_COUNT * HEIGHT_LSB_CHOICES_NM[-1] * 1e-9:g} m)")


def _counts(values: np.ndarray, lsb_si: float) -> np.ndarray:
    """SI values as signed 16-bit counts of ``lsb_si``, rounded and clipped to ±32767; a value
    that is not finite is :data:`NO_VALUE`."""
    scaled = np.asarray(values, dtype=np.float64) / lsb_si
    finite = np.isfinite(scaled)
    out = np.clip(np.rint(np.where(finite, scaled, 0.0)), -MAX_COUNT, MAX_COUNT).astype("<i2")
    out[~finite] = NO_VALUE
    return out


def encode_telemetry(trailer: TelemetryTrailer, rows: int, cols: int, pins: PinArrays, height_lsb: int) -> bytes:
    """A binary telemetry message: the header, ``pins`` as signed 16-bit counts (heights and
    targets of ``height_lsb`` nm, velocity of :data:`VELOCITY_LSB_NM_PER_S`, forces of
    :data:`FORCE_LSB_UN`) and flags, then ``trailer`` as JSON."""
    n = rows * cols
    parts = [_counts(pins.heights_m, height_lsb * 1e-9), _counts(pins.target_m, height_lsb * 1e-9),
             _counts(pins.velocity_m_per_s, VELOCITY_LSB_NM_PER_S * 1e-9), _counts(pins.force_n, FORCE_LSB_UN * 1e-6)]
    mask = 0b1111
    if pins.true_force_n is not None:
        parts.append(_counts(pins.true_force_n, FORCE_LSB_UN * 1e-6))
        mask |= 1 << 4
    flags = (np.asarray(pins.contact, bool) * FLAG_CONTACT | np.asarray(pins.hot_area, bool) * FLAG_HOT_AREA
             | np.asarray(pins.force_valid, bool) * FLAG_FORCE_VALID
             | np.asarray(pins.touch_sensed, bool) * FLAG_TOUCH_SENSED).astype("u1")
    parts.append(flags)
    mask |= 1 << 5
    if any(len(a) != n for a in parts):
        raise ValueError(f"every pin array needs rows*cols = {n} values")
    header = TELEMETRY_HEADER.pack(TELEMETRY_MAGIC, TELEMETRY_VERSION, TELEMETRY_HEADER.size, trailer.seq & 0xFFFFFFFF,
                                   rows, cols, mask, height_lsb, VELOCITY_LSB_NM_PER_S, FORCE_LSB_UN)
    return b"".join([header, *(a.tobytes() for a in parts), trailer.model_dump_json().encode()])


def telemetry_bytes(rows: int, cols: int, simulated: bool = True) -> int:
    """Bytes of a binary telemetry message without its JSON trailer."""
    arrays = [a for a in PIN_ARRAYS if simulated or a.name != "true_force_n"]
    return TELEMETRY_HEADER.size + rows * cols * sum(np.dtype(a.dtype).itemsize for a in arrays)


def _header(data: bytes) -> tuple[bytes, int, int, int, int, int, int, int, int, int]:
    """The header of a binary telemetry message, checked; ``ValueError`` if it is not one."""
    if len(data) < TELEMETRY_HEADER.size:
        raise ValueError(f"a binary telemetry message has a {TELEMETRY_HEADER.size}-byte header; got {len(data)} bytes")
    header = TELEMETRY_HEADER.unpack_from(data)
    magic, version, header_bytes = header[:3]
    if magic != TELEMETRY_MAGIC:
        raise ValueError(f"not a telemetry message: starts with {magic!r}, not {TELEMETRY_MAGIC!r}")
    if version != TELEMETRY_VERSION or header_bytes < TELEMETRY_HEADER.size:
        raise ValueError(f"binary telemetry version {version} (header {header_bytes} bytes) is not understood; "
                         f"this decoder reads version {TELEMETRY_VERSION}")
    return header


def trailer_offset(data: bytes) -> int:
    """Where the JSON trailer of a binary telemetry message starts, bytes (after the header and
    the pin arrays its field mask announces)."""
    _, _, header_bytes, _, rows, cols, mask = _header(data)[:7]
    return header_bytes + rows * cols * sum(np.dtype(a.dtype).itemsize for a in PIN_ARRAYS if mask >> a.bit & 1)


def decode_telemetry(data: bytes) -> dict[str, Any]:
    """A binary telemetry message as the JSON frame's fields (see :class:`TelemetryFrame`): the
    trailer's, plus ``rows`` and ``cols`` and every pin array as a flat numpy array in the wire's
    units (``heights_mm``, ``target_mm``: mm; ``velocity_mm_s``; ``force_n``, ``true_force_n``:
    N, None if absent; NaN where there is no value) and ``contact``, ``hot_area``,
    ``force_valid``, ``touch_sensed`` as booleans. Raises ``ValueError`` saying what is wrong with a message that
    is not one."""
    data = bytes(data)
    _, _, header_bytes, seq, rows, cols, mask, h_lsb, v_lsb, f_lsb = _header(data)
    n = rows * cols
    # Each scale is in millionths of the wire's unit: nm of mm, nm/s of mm/s, µN of N.
    scales = {"height": h_lsb, "velocity": v_lsb, "force": f_lsb}
    out: dict[str, Any] = {"rows": rows, "cols": cols, "true_force_n": None}
    offset = header_bytes
    for spec in PIN_ARRAYS:
        if not mask >> spec.bit & 1:
            continue
        dtype = np.dtype(spec.dtype)
        end = offset + n * dtype.itemsize
        if end > len(data):
            raise ValueError(f"telemetry message of {len(data)} bytes is cut short in {spec.name} "
                             f"({rows}x{cols} pins need {end} bytes up to there)")
        raw = np.frombuffer(data, dtype, n, offset)
        offset = end
        if spec.scale is None:
            out["contact"] = (raw & FLAG_CONTACT) > 0
            out["hot_area"] = (raw & FLAG_HOT_AREA) > 0
            out["force_valid"] = (raw & FLAG_FORCE_VALID) > 0
            out["touch_sensed"] = (raw & FLAG_TOUCH_SENSED) > 0
            continue
        # An integer count times an integer scale, divided once: 12 mm decodes as exactly 12.0.
        values = raw.astype(np.float64) * scales[spec.scale] / 1e6
        values[raw == NO_VALUE] = math.nan
        out[spec.name] = values
    try:
        trailer = json.loads(data[offset:])
    except ValueError as e:
        raise ValueError(f"the telemetry message's JSON trailer is not JSON: {e}") from None
    if seq != trailer.get("seq", seq) & 0xFFFFFFFF:
        raise ValueError(f"header seq {seq} and trailer seq {trailer.get('seq')} differ")
    return {**trailer, **out}


def decode_server_message(data: str | bytes) -> dict[str, Any]:
    """A message the server sent on the WebSocket as a dict: a text message is JSON (hello, ack,
    error, pong), a binary one is telemetry (:func:`decode_telemetry`)."""
    if isinstance(data, str):
        return cast(dict[str, Any], json.loads(data))
    return decode_telemetry(data)


def binary_telemetry_schema() -> dict[str, Any]:
    """The binary telemetry layout as data (for the schema file and clients)."""
    fields = ["magic (4 bytes, b'DCTF')", "version (uint16)", "header_bytes (uint16)", "seq (uint32)", "rows (uint16)",
              "cols (uint16)", "field_mask (uint32: bit k set = PIN_ARRAYS[k] follows)", "height_lsb_nm (uint32)",
              "velocity_lsb_nm_per_s (uint32)", "force_lsb_un (uint32)"]
    return {
        "description": "Telemetry on the WebSocket is one binary message per frame, little-endian: the header, "
                       "then each pin array whose bit is set in field_mask (rows*cols values each, flat row-major, "
                       "in bit order), then the JSON trailer (UTF-8, server_to_client 'telemetry') to the end. "
                       "A value is its count times its scale (nm: 1e-6 mm, nm/s: 1e-6 mm/s, uN: 1e-6 N); "
                       "-32768 is no value. "
                       "See docs/websocket.md.",
        "magic": TELEMETRY_MAGIC.decode(), "version": TELEMETRY_VERSION, "header_bytes": TELEMETRY_HEADER.size,
        "header": fields,
        "arrays": [{"bit": a.bit, "name": a.name, "type": {"<i2": "int16", "u1": "uint8"}[a.dtype],
                    "scale": {"height": "height_lsb_nm", "velocity": "velocity_lsb_nm_per_s",
                              "force": "force_lsb_un", None: None}[a.scale], "doc": a.doc} for a in PIN_ARRAYS],
    }


def websocket_schema() -> dict[str, Any]:
    """JSON Schema of both directions of the WebSocket."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "Digital Clay WebSocket messages",
        "description": "Client-to-server commands and server-to-client frames of /api/ws, protocol "
                       f"version {PROTOCOL_VERSION}. Pin arrays are flat, row-major (index = x + cols*y).",
        "client_to_server": TypeAdapter(ClientMessage).json_schema(),
        "server_to_client": TypeAdapter(ServerMessage).json_schema(),
        "binary_telemetry": binary_telemetry_schema(),
    }


def write_schema(path: Path = SCHEMA_PATH) -> Path:
    """Write :func:`websocket_schema` to ``path`` (the committed copy by default)."""
    path.write_text(json.dumps(websocket_schema(), indent=2, sort_keys=True) + "\n")
    return path



# --- teleoperation (dclay teleop) ----------------------------------------------------------


class CarriageBody(_Message):
    """Move the remote manipulator's carriage (``dclay teleop``): where its frame goes in the
    scene, mm; each coordinate within the scene's range (``GET /api/teleop``)."""

    x_mm: float = Field(..., description="Along the pins' columns, mm")
    y_mm: float = Field(..., description="Along the pins' rows, mm")
    z_mm: float = Field(..., description="Height of the pins' bases above the floor, mm")


class TeleopGeom(BaseModel):
    """One drawn shape of the remote scene; its pose comes with the scene state."""

    id: int = Field(..., description="The geom's number: the key of its pose in TeleopScene.poses")
    name: str
    type: Literal["box", "sphere", "cylinder", "capsule", "plane", "ellipsoid"]
    size_mm: list[float] = Field(..., description="MuJoCo's half-sizes (box: half-extents; sphere: radius; "
                                                  "cylinder and capsule: radius, half-length), mm")
    rgba: list[float] = Field(..., description="Colour, each 0–1")
    pin: list[int] | None = Field(None, description="[x, y] of the avatar pin the shape belongs to, if any")


class TeleopScene(BaseModel):
    """The remote scene now: the carriage, every drawn geom's pose, the avatar pins."""

    time_s: float = Field(..., description="The scene's time, s")
    carriage_mm: list[float] = Field(..., description="[x, y, z] of the carriage, mm")
    poses: dict[str, list[float]] = Field(..., description="Geom id -> [x mm, y mm, z mm, qw, qx, qy, qz]")
    heights_mm: list[float] = Field(..., description="Each avatar pin's height (0 fully out, the stroke in), mm, "
                                                     "row-major")
    forces_n: list[float] = Field(..., description="The force on each avatar pin's tip, N, row-major")
    touched: list[list[int]] = Field(..., description="[x, y] of each avatar pin driven by a touch of the clay")


class TeleopState(BaseModel):
    """The teleoperation link and the remote scene (``dclay teleop``); on a server that is not
    teleoperating only ``active`` (false) and ``message`` say so."""

    active: bool = Field(..., description="The server teleoperates a remote (dclay teleop)")
    remote: str | None = Field(None, description="The remote's name on Zenoh")
    connected: bool = Field(False, description="The remote is heard; while false the clay is held rigid")
    message: str = Field("", description="Why the link is down (empty while connected)")
    lost_for_s: float = Field(0.0, description="How long the link has been down, s (0 while connected)")
    losses: int = Field(0, description="Times the link was lost")
    scene_name: str | None = Field(None, description="The remote's scene")
    carriage_range_mm: list[list[float]] | None = Field(None, description="[[x min, max], [y …], [z …]], mm")
    scene: TeleopScene | None = Field(None, description="The scene now (null until heard)")
    rendered_n_per_m: list[float] | None = Field(None, description="The stiffness each clay pin renders, N/m, "
                                                                   "row-major")
    real_time_factor: float | None = Field(None, description="Scene seconds per wall second at the remote")
