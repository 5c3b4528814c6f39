"""What a shape is made from before the surface shows it: the shape library (primitives and
their options), Braille text, one pin changed, uploaded images and meshes; and the shape on
display (or the measured surface) written as an STL.

Reads ``device`` and ``shape_m`` (the shape on display, :mod:`.surface`); shows what it makes
through :meth:`~.surface.SurfaceService.display`, so it writes nothing of its own.
:meth:`ShapeService.read_upload` touches no state at all (it may run off the event loop).
"""

from __future__ import annotations

import inspect
import math
import re
import tempfile
from pathlib import Path

import numpy as np

from ... import shapes
from ..protocol import ParamSpec, PrimitiveSpec
from .core import RequestError, _mm, upload_name

#: Lowest raised Braille dot, m (two of the sensor's 0.25 mm counts: one a finger can feel).
BRAILLE_MIN_RAISED_M = 0.5e-3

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


class ShapeService:
    """Library shapes, Braille, one pin, uploads and STL export (a mixin of
    :class:`~digital_clay.server.service.DeviceService`)."""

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

    def primitive(self, name: str, params: dict[str, float], schedule: str = "grouped", clip: bool = False) -> dict:
        """Display a library shape; heights in mm and lengths in pins (see :meth:`primitives`).
        Options that together leave the stroke are refused, or with ``clip`` clipped to it (the
        answer's ``clipped`` says how many pins)."""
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
            heights = getattr(shapes, name)(rows, cols, clip="raw" if clip else False, **kw)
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
            raise RequestError(f"raised_mm = {_mm(raised_m)} mm is not allowed: a raised dot takes "
                               f"[{BRAILLE_MIN_RAISED_M * 1e3:g}, {stroke * 1e3:g}] mm (two sensor counts up to the "
                               "stroke)")
        try:
            heights = shapes.braille_text(self.device.rows, self.device.cols, text, raised=raised_m)
        except ValueError as e:
            raise RequestError(str(e)) from None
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
