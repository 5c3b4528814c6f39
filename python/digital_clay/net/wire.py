"""Binary payloads on the Zenoh keys (``docs/network.md`` has the byte layouts).

Every payload starts with the same 20-byte header, little-endian::

    magic  2s  b"DZ"
    version u8 WIRE_VERSION
    kind    u8 what follows (KIND_*)
    epoch   u32 a random number the sender draws when it starts (a restarted sender has a new one)
    seq     u32 the sender's count of payloads on this key, from 1 (wraps)
    sent_ns i64 the sender's wall clock when it sent, ns since the Unix epoch

A payload that is too short, has another magic, an unknown kind or a body that does not fit
its kind raises :class:`WireError`; one of another version raises :class:`ForeignVersion`.
Receivers count both and ignore the payload (:class:`Counters`); nothing here trusts a length
it has not checked. Inside, everything is SI: heights in m as counts of a stated nm, forces in
N. JSON bodies (status, mode, capabilities) are UTF-8 objects.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

#: The layout version this module reads and writes.
WIRE_VERSION = 1
MAGIC = b"DZ"
HEADER = struct.Struct("<2sBBIIq")

KIND_HEIGHTS = 1
KIND_TOUCH = 2
KIND_STATUS = 3
KIND_SHAPE = 4
KIND_MODE = 5
KIND_CAPABILITIES = 6
KIND_ENVIRONMENT = 7
KINDS = {KIND_HEIGHTS: "heights", KIND_TOUCH: "touch", KIND_STATUS: "status", KIND_SHAPE: "shape",
         KIND_MODE: "mode", KIND_CAPABILITIES: "capabilities", KIND_ENVIRONMENT: "environment"}

#: Heights body: device time (s), rows, cols, the count's size (nm), then rows·cols u16 counts.
HEIGHTS_HEAD = struct.Struct("<dHHf")
#: A height count meaning "no value" (a pin not known).
NO_HEIGHT = 0xFFFF
#: Touch body: device time (s) and the number of touches, then one TOUCH_ENTRY each.
TOUCH_HEAD = struct.Struct("<dH")
#: One touch: pin x, pin y, depth below its shape (m), force (N, NaN if unknown).
TOUCH_ENTRY = struct.Struct("<HHff")
#: Shape body: rows, cols, schedule (an index into :data:`SCHEDULES`), then rows·cols f32
#: heights (m).
SHAPE_HEAD = struct.Struct("<HHB")
#: The refresh schedules by their number on the wire (new ones are only ever appended).
SCHEDULES = ("grouped", "column", "gradual", "approximate-gradual", "planned")
#: Environment body: device time (s) and the number of pins modelled, then one ENVIRONMENT_ENTRY each.
ENVIRONMENT_HEAD = struct.Struct("<dH")
#: One pin's environment model: pin x, pin y, stiffness (N/m), contact height above the
#: sender's shape (m), the fit's RMS residual (N), the samples it rests on.
ENVIRONMENT_ENTRY = struct.Struct("<HHfffH")
#: The largest array a payload may describe (pins), so a forged size cannot ask for gigabytes.
MAX_PINS = 1 << 20
#: The most touches one payload carries.
MAX_TOUCHES = 4096


class WireError(ValueError):
    """A payload that is not a well-formed Digital Clay payload."""


class ForeignVersion(WireError):
    """A Digital Clay payload of a layout version this module does not read."""


@dataclass
class Message:
    """A decoded payload: its header and body (``body`` by kind: :class:`Heights`,
    ``list[Touch]`` for touches, ``list[EnvironmentModel]`` for environments, a dict for JSON
    kinds, :class:`Shape`)."""

    kind: int
    epoch: int
    seq: int
    sent_ns: int
    body: object


@dataclass
class Heights:
    """Measured heights (m, ``(rows, cols)``, NaN where unknown) at device time ``time_s``."""

    time_s: float
    heights_m: np.ndarray


@dataclass(frozen=True)
class Touch:
    """A pin pressed on the device that owns it: ``depth_m`` below its shape (m), ``force_n``
    (N; NaN if the device does not know it)."""

    x: int
    y: int
    depth_m: float
    force_n: float = float("nan")


@dataclass(frozen=True)
class EnvironmentModel:
    """What a remote device's pin at ``(x, y)`` presses against, as it estimated it: a spring
    of ``stiffness_n_per_m`` (N/m) engaged ``contact_m`` above the pin's shape (m; negative:
    below it), fitted with an RMS residual of ``rms_n`` (N) over ``samples`` samples."""

    x: int
    y: int
    stiffness_n_per_m: float
    contact_m: float
    rms_n: float
    samples: int


@dataclass
class Shape:
    """A shape to display: heights (m, ``(rows, cols)``) and the refresh schedule."""

    heights_m: np.ndarray
    schedule: str = "grouped"


def header(kind: int, epoch: int, seq: int, sent_ns: int | None = None) -> bytes:
    """The 20-byte header of a payload of ``kind``."""
    return HEADER.pack(MAGIC, WIRE_VERSION, kind, epoch & 0xFFFFFFFF, seq & 0xFFFFFFFF,
                       time.time_ns() if sent_ns is None else sent_ns)


def height_lsb_nm(stroke_m: float) -> float:
    """The size of a height count (nm) that holds ``stroke_m`` in 16 bits below :data:`NO_HEIGHT`."""
    if not (np.isfinite(stroke_m) and stroke_m > 0):
        raise ValueError(f"stroke_m = {stroke_m} must be a positive number of metres")
    return float(np.ceil(stroke_m / (NO_HEIGHT - 1) * 1e9))


def encode_heights(epoch: int, seq: int, time_s: float, heights_m: np.ndarray, lsb_nm: float) -> bytes:
    """A heights payload: ``heights_m`` (m, 2-D) as u16 counts of ``lsb_nm`` nm (clipped to
    [0, the largest count]; NaN as :data:`NO_HEIGHT`)."""
    h = np.asarray(heights_m, dtype=np.float64)
    if h.ndim != 2 or h.size > MAX_PINS:
        raise ValueError(f"heights must be a 2-D array of at most {MAX_PINS} pins, got shape {h.shape}")
    if not lsb_nm > 0:
        raise ValueError(f"lsb_nm = {lsb_nm} must be positive")
    finite = np.isfinite(h)
    counts = np.clip(np.rint(np.where(finite, h, 0.0) / (lsb_nm * 1e-9)), 0, NO_HEIGHT - 1).astype("<u2")
    counts[~finite] = NO_HEIGHT
    return header(KIND_HEIGHTS, epoch, seq) + HEIGHTS_HEAD.pack(time_s, h.shape[0], h.shape[1], lsb_nm) + counts.tobytes()


def encode_touch(epoch: int, seq: int, time_s: float, touches: list[Touch]) -> bytes:
    """A touch payload: the whole set of touches the sender owns now (empty: none)."""
    if len(touches) > MAX_TOUCHES:
        raise ValueError(f"at most {MAX_TOUCHES} touches fit a payload, got {len(touches)}")
    body = b"".join(TOUCH_ENTRY.pack(t.x, t.y, t.depth_m, t.force_n) for t in touches)
    return header(KIND_TOUCH, epoch, seq) + TOUCH_HEAD.pack(time_s, len(touches)) + body


def encode_environment(epoch: int, seq: int, time_s: float, models: list[EnvironmentModel]) -> bytes:
    """An environment payload: every pin's model the sender holds now (empty: none)."""
    if len(models) > MAX_TOUCHES:
        raise ValueError(f"at most {MAX_TOUCHES} pin models fit a payload, got {len(models)}")
    body = b"".join(ENVIRONMENT_ENTRY.pack(m.x, m.y, m.stiffness_n_per_m, m.contact_m, m.rms_n,
                                           min(int(m.samples), 0xFFFF)) for m in models)
    return header(KIND_ENVIRONMENT, epoch, seq) + ENVIRONMENT_HEAD.pack(time_s, len(models)) + body


def encode_shape(epoch: int, seq: int, heights_m: np.ndarray, schedule: str = "grouped") -> bytes:
    """A shape command: heights (m, 2-D) as f32 and the schedule (one of :data:`SCHEDULES`)."""
    h = np.asarray(heights_m, dtype=np.float64)
    if h.ndim != 2 or h.size > MAX_PINS:
        raise ValueError(f"a shape must be a 2-D array of at most {MAX_PINS} pins, got shape {h.shape}")
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule {schedule!r} is not one of {', '.join(SCHEDULES)}")
    return (header(KIND_SHAPE, epoch, seq) + SHAPE_HEAD.pack(h.shape[0], h.shape[1], SCHEDULES.index(schedule))
            + h.astype("<f4").tobytes())


def encode_json(kind: int, epoch: int, seq: int, body: dict) -> bytes:
    """A payload of a JSON kind (status, mode, capabilities)."""
    if kind not in (KIND_STATUS, KIND_MODE, KIND_CAPABILITIES):
        raise ValueError(f"kind {kind} has no JSON body")
    return header(kind, epoch, seq) + json.dumps(body, separators=(",", ":")).encode()


def decode(data: bytes | bytearray | memoryview, expect: int | None = None) -> Message:
    """The payload ``data`` decoded; ``expect`` is the kind its key carries. Raises
    :class:`ForeignVersion` or :class:`WireError` (saying why) for anything else."""
    data = bytes(data)
    if len(data) < HEADER.size:
        raise WireError(f"a payload has a {HEADER.size}-byte header; got {len(data)} bytes")
    magic, version, kind, epoch, seq, sent_ns = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise WireError(f"not a Digital Clay payload: starts with {magic!r}, not {MAGIC!r}")
    if version != WIRE_VERSION:
        raise ForeignVersion(f"payload layout version {version}; this node reads version {WIRE_VERSION}")
    if kind not in KINDS:
        raise WireError(f"unknown payload kind {kind}")
    if expect is not None and kind != expect:
        raise WireError(f"a {KINDS[kind]} payload on a key that carries {KINDS.get(expect, expect)}")
    body = memoryview(data)[HEADER.size:]
    if kind == KIND_HEIGHTS:
        parsed = _heights(body)
    elif kind == KIND_TOUCH:
        parsed = _touches(body)
    elif kind == KIND_SHAPE:
        parsed = _shape(body)
    elif kind == KIND_ENVIRONMENT:
        parsed = _environment(body)
    else:
        try:
            parsed = json.loads(bytes(body).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise WireError(f"a {KINDS[kind]} payload's body is not JSON: {e}") from None
        if not isinstance(parsed, dict):
            raise WireError(f"a {KINDS[kind]} payload's body is not a JSON object")
    return Message(kind, epoch, seq, sent_ns, parsed)


def _heights(body: memoryview) -> Heights:
    if len(body) < HEIGHTS_HEAD.size:
        raise WireError(f"a heights body has a {HEIGHTS_HEAD.size}-byte head; got {len(body)} bytes")
    time_s, rows, cols, lsb_nm = HEIGHTS_HEAD.unpack_from(body)
    n = rows * cols
    if n == 0 or n > MAX_PINS or not (np.isfinite(lsb_nm) and lsb_nm > 0):
        raise WireError(f"a heights body of {rows}×{cols} pins at {lsb_nm} nm is not allowed")
    if len(body) != HEIGHTS_HEAD.size + 2 * n:
        raise WireError(f"a heights body of {rows}×{cols} pins needs {HEIGHTS_HEAD.size + 2 * n} bytes; "
                        f"got {len(body)}")
    counts = np.frombuffer(body, dtype="<u2", count=n, offset=HEIGHTS_HEAD.size).reshape(rows, cols)
    heights = np.where(counts == NO_HEIGHT, np.nan, counts * (lsb_nm * 1e-9))
    return Heights(float(time_s), heights)


def _touches(body: memoryview) -> list[Touch]:
    if len(body) < TOUCH_HEAD.size:
        raise WireError(f"a touch body has a {TOUCH_HEAD.size}-byte head; got {len(body)} bytes")
    _time_s, n = TOUCH_HEAD.unpack_from(body)
    if n > MAX_TOUCHES or len(body) != TOUCH_HEAD.size + n * TOUCH_ENTRY.size:
        raise WireError(f"a touch body of {n} touches needs {TOUCH_HEAD.size + n * TOUCH_ENTRY.size} bytes "
                        f"(at most {MAX_TOUCHES} touches); got {len(body)}")
    out = []
    for k in range(n):
        x, y, depth, force = TOUCH_ENTRY.unpack_from(body, TOUCH_HEAD.size + k * TOUCH_ENTRY.size)
        if not np.isfinite(depth):
            raise WireError(f"touch {k} at pin ({x}, {y}) has a depth that is not finite")
        out.append(Touch(x, y, float(depth), float(force)))
    return out


def _environment(body: memoryview) -> list[EnvironmentModel]:
    if len(body) < ENVIRONMENT_HEAD.size:
        raise WireError(f"an environment body has a {ENVIRONMENT_HEAD.size}-byte head; got {len(body)} bytes")
    _time_s, n = ENVIRONMENT_HEAD.unpack_from(body)
    size = ENVIRONMENT_HEAD.size + n * ENVIRONMENT_ENTRY.size
    if n > MAX_TOUCHES or len(body) != size:
        raise WireError(f"an environment body of {n} pins needs {size} bytes (at most {MAX_TOUCHES} pins); "
                        f"got {len(body)}")
    out = []
    for k in range(n):
        x, y, stiffness, contact, rms, samples = ENVIRONMENT_ENTRY.unpack_from(
            body, ENVIRONMENT_HEAD.size + k * ENVIRONMENT_ENTRY.size)
        for label, value in (("stiffness", stiffness), ("contact height", contact), ("residual", rms)):
            if not np.isfinite(value):
                raise WireError(f"environment model {k} at pin ({x}, {y}) has a {label} that is not finite")
        out.append(EnvironmentModel(x, y, float(stiffness), float(contact), float(rms), int(samples)))
    return out


def _shape(body: memoryview) -> Shape:
    if len(body) < SHAPE_HEAD.size:
        raise WireError(f"a shape body has a {SHAPE_HEAD.size}-byte head; got {len(body)} bytes")
    rows, cols, schedule = SHAPE_HEAD.unpack_from(body)
    n = rows * cols
    if n == 0 or n > MAX_PINS or schedule >= len(SCHEDULES):
        raise WireError(f"a shape of {rows}×{cols} pins with schedule {schedule} is not allowed")
    if len(body) != SHAPE_HEAD.size + 4 * n:
        raise WireError(f"a shape of {rows}×{cols} pins needs {SHAPE_HEAD.size + 4 * n} bytes; got {len(body)}")
    heights = np.frombuffer(body, dtype="<f4", count=n, offset=SHAPE_HEAD.size).astype(np.float64).reshape(rows, cols)
    if not np.all(np.isfinite(heights)):
        raise WireError("a shape's heights must be finite")
    return Shape(heights, SCHEDULES[schedule])


@dataclass
class Counters:
    """What a receiver did with the payloads on its keys (thread-safe counts): ``received``
    (taken), ``malformed`` and ``foreign_version`` (ignored), ``stale`` (an older or repeated
    sequence number of the sender's epoch, ignored), ``gaps`` (payloads missing from a sender's
    sequence, lost or late), ``dropped`` (taken off by the link shim), ``rejected`` (well formed
    but refused by the device, e.g. a shape of the wrong size), ``send_errors`` (payloads this
    node failed to publish)."""

    received: int = 0
    malformed: int = 0
    foreign_version: int = 0
    stale: int = 0
    gaps: int = 0
    dropped: int = 0
    rejected: int = 0
    send_errors: int = 0
    last_error: str = ""
    _last: dict = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def take(self, key: str, data, expect: int) -> Message | None:
        """Decode a payload that came on ``key``; the message if it is new, else None (counted)."""
        try:
            message = decode(data, expect)
        except ForeignVersion as e:
            with self._lock:
                self.foreign_version += 1
                self.last_error = f"{key}: {e}"
            return None
        except WireError as e:
            with self._lock:
                self.malformed += 1
                self.last_error = f"{key}: {e}"
            return None
        with self._lock:
            last = self._last.get(key)
            if last is not None and last[0] == message.epoch:
                ahead = (message.seq - last[1]) & 0xFFFFFFFF
                if ahead == 0 or ahead >= 1 << 31:
                    self.stale += 1
                    return None
                self.gaps += ahead - 1
            self._last[key] = (message.epoch, message.seq)
            self.received += 1
        return message

    def count(self, what: str, error: str = "") -> None:
        """Add one to counter ``what`` (``dropped``, ``rejected``), noting ``error``."""
        with self._lock:
            setattr(self, what, getattr(self, what) + 1)
            if error:
                self.last_error = error

    def as_dict(self) -> dict:
        """The counts as a dict."""
        with self._lock:
            return {k: getattr(self, k) for k in ("received", "malformed", "foreign_version", "stale", "gaps",
                                                  "dropped", "rejected", "send_errors", "last_error")}
