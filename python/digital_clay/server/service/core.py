"""What every level of the served device shares: the error a request that cannot be done
raises (:class:`RequestError`, which the app answers with its code and HTTP status), how a
message names an uploaded file and writes a height in mm, what is wrong with a shape's heights
(:func:`heights_problem`), and the contact threshold by which telemetry and replays judge a pin
touched. Owns and touches no device state: the levels import from here, never the reverse.
"""

from __future__ import annotations

import math
import re

import numpy as np

#: Contact threshold on the true contact force (simulation), N. On hardware a pin is in contact
#: where the surface level senses a touch.
CONTACT_TRUE_N = 0.02

#: Longest file name of an upload quoted back in a message, characters.
MAX_NAME_CHARS = 80


class RequestError(ValueError):
    """A request that was understood but cannot be done; ``kind`` is its error code and
    ``status`` the HTTP status it is answered with."""

    def __init__(self, message: str, kind: str = "invalid", status: int = 400):
        super().__init__(message)
        self.kind = kind
        self.status = status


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
