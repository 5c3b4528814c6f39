"""Shapes for the pin grid: primitives, images and meshes in, STL out.

Every shape is an array of target heights in metres, shape ``(rows, cols)``, indexed
``[y, x]`` with ``(0, 0)`` the lower-left pin seen from the top-front (thesis Fig. 3.1), and
within ``[0, stroke]``: the library's primitives refuse options that together leave it, or
clip them to it with ``clip=True``. ``pitch`` is the distance between neighbouring pin centres, m.

STL files are in millimetres by default (what slicers and CAD tools assume of a unitless STL):
:func:`to_stl` writes millimetres and says so in the file's header, :func:`from_mesh` reads
millimetres; ``units="m"`` selects metres in both (:data:`STL_UNITS`). The header of a surface
saved by :func:`to_stl` also names its base, so that :func:`from_mesh` reads such a file back at
the heights it was saved with (:func:`saved_surface`).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, cast

import numpy as np
import numpy.typing as npt

#: Stroke of the gt-5x5 pins, m: the default upper bound of a shape.
STROKE_M = 0.048

#: What a shape does with heights outside the stroke: refuse them (False), clip them (True), or
#: keep them for the caller to clip and count ("raw").
Clip = bool | Literal["raw"]

#: Units a mesh file's coordinates may be in, and the size of one unit in metres.
STL_UNITS = {"mm": 1e-3, "m": 1.0}

#: Six-dot Braille cells (dots 1–3 left column top to bottom, 4–6 right), a–z and space.
_BRAILLE = {
    "a": "1", "b": "12", "c": "14", "d": "145", "e": "15", "f": "124", "g": "1245", "h": "125", "i": "24",
    "j": "245", "k": "13", "l": "123", "m": "134", "n": "1345", "o": "135", "p": "1234", "q": "12345",
    "r": "1235", "s": "234", "t": "2345", "u": "136", "v": "1236", "w": "2456", "x": "1346", "y": "13456",
    "z": "1356", " ": "",
}


def _grid(rows: int, cols: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    for name, v in (("rows", rows), ("cols", cols)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    y, x = np.mgrid[0:rows, 0:cols].astype(float)
    return x, y


#: How :func:`to_stl` names a file's units and base in its 80-byte header.
_SAVED_HEADER = re.compile(rb"^Digital Clay surface, units: (mm|m) \([a-z]+\), base: ([0-9.eE+-]+) (?:mm|m)")


@dataclass(frozen=True)
class SavedSurface:
    """What the header of a surface saved by :func:`to_stl` says of it."""

    #: The unit of the file's coordinates, a key of :data:`STL_UNITS`.
    units: str
    #: The solid base under the pin tops, in the file's units.
    base: float


def saved_surface(path: str | os.PathLike[str]) -> SavedSurface | None:
    """The units and base a Digital Clay surface was saved with (:func:`to_stl`), or ``None`` for
    any other file (another program's STL, an OBJ, a text STL)."""
    with open(path, "rb") as f:
        match = _SAVED_HEADER.match(f.read(80))
    if match is None:
        return None
    try:
        base = float(match.group(2))
    except ValueError:  # a header that only looks like ours
        return None
    return SavedSurface(units=match.group(1).decode(), base=base) if np.isfinite(base) and base >= 0 else None


def _unit_m(units: str) -> float:
    if units not in STL_UNITS:
        raise ValueError(f"units must be one of {', '.join(repr(u) for u in STL_UNITS)}; got {units!r}")
    return STL_UNITS[units]


def validate(heights: npt.ArrayLike, rows: int | None = None, cols: int | None = None, stroke: float = STROKE_M,
             clip: Clip = False) -> npt.NDArray[np.float64]:
    """Check a height array: shape, finite, within ``[0, stroke]``. With ``clip=True`` values
    outside the range are clipped instead of rejected, with ``clip="raw"`` they are kept (for a
    caller that clips them itself and says how many); NaN is always rejected."""
    shape_text = f"({rows}, {cols})" if rows is not None and cols is not None else "(rows, cols)"
    try:
        if heights is None:
            raise TypeError("no heights")
        h: npt.NDArray[np.float64] = np.asarray(heights, dtype=float)
    except (TypeError, ValueError):
        # A name ("sphere"), a ragged list, None: say what a shape is, not how numpy failed.
        raise ValueError(f"heights must be an array of numbers (m) of shape {shape_text}; got "
                         f"{type(heights).__name__} {str(heights)[:40]!r} (digital_clay.shapes makes named ones, "
                         "e.g. shapes.sphere_cap(rows, cols))") from None
    if h.ndim != 2:
        raise ValueError(f"heights must be a 2-D array (rows, cols); got shape {h.shape}")
    if (rows is not None and h.shape[0] != rows) or (cols is not None and h.shape[1] != cols):
        raise ValueError(f"heights must have shape ({rows}, {cols}); got {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError("heights contain NaN or infinite values; every height must be a finite number of metres")
    if clip == "raw":
        return h
    if clip:
        return np.clip(h, 0.0, stroke)
    if h.min() < 0 or h.max() > stroke:
        raise ValueError(f"heights must be in [0, {stroke}] m; got [{h.min():.4g}, {h.max():.4g}] "
                         "(pass clip=True to clip)")
    return h


def validate_frames(frames: npt.ArrayLike, rows: int, cols: int, stroke: float = STROKE_M,
                    max_frames: int | None = None) -> npt.NDArray[np.float64]:
    """An animation's frames as an array of shape ``(n, rows, cols)``, m: each frame checked
    as :func:`validate` checks a shape. Frames may also come flat, ``(n, rows·cols)`` row-major.
    Raises ``ValueError`` saying which frame is wrong and why, or what shape was expected."""
    most = f"1 to {max_frames}" if max_frames else "one or more"
    try:
        arr = np.asarray(frames, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"an animation's frames must all hold {rows * cols} heights ({rows} rows × {cols} "
                         "columns)") from None
    if arr.ndim == 2 and arr.shape[1] == rows * cols:
        arr = arr.reshape(-1, rows, cols)
    if arr.ndim != 3 or arr.shape[1:] != (rows, cols) or len(arr) == 0 or (max_frames and len(arr) > max_frames):
        raise ValueError(f"an animation needs {most} frames of {rows} rows × {cols} columns (or {rows * cols} "
                         f"heights each, row-major), got an array of shape {arr.shape}")
    checked = []
    for k, frame in enumerate(arr):
        try:
            checked.append(validate(frame, rows, cols, stroke=stroke))
        except ValueError as e:
            raise ValueError(f"frame {k}: {e}") from None
    return np.stack(checked)


def frames_from_images(folder: str | os.PathLike[str], rows: int, cols: int, low: float = 0.0, high: float = STROKE_M,
                       invert: bool = False) -> npt.NDArray[np.float64]:
    """Every image of ``folder`` (PNG, JPEG, GIF, BMP, TIFF, WebP), in the order of their file
    names, as the frames of an animation (``(n, rows, cols)``, m), each converted as
    :func:`from_image` converts one. Raises ``FileNotFoundError`` for a missing folder and
    ``ValueError`` for one with no images or an image that cannot be read (naming it)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder {folder} does not exist")
    # Hidden files (a desktop's ._name.png metadata, say) are not frames.
    paths = sorted(p for p in folder.iterdir()
                   if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise ValueError(f"{folder} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    return np.stack([from_image(p, rows, cols, low=low, high=high, invert=invert) for p in paths])


#: File suffixes :func:`frames_from_images` takes as images.
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".gif", ".bmp", ".tif", ".tiff", ".webp"})


def plane(rows: int, cols: int, height: float = 0.024, clip: Clip = False) -> npt.NDArray[np.float64]:
    """All pins at one height."""
    _grid(rows, cols)
    return validate(np.full((rows, cols), float(height)), clip=clip)


def ramp(rows: int, cols: int, low: float = 0.0, high: float = STROKE_M, axis: str = "x", clip: Clip = False) -> npt.NDArray[np.float64]:
    """A linear ramp from ``low`` at the first column (``axis="x"``) or row (``"y"``) to
    ``high`` at the last."""
    x, y = _grid(rows, cols)
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
    u = x / max(cols - 1, 1) if axis == "x" else y / max(rows - 1, 1)
    return validate(low + (high - low) * u, clip=clip)


def sphere_cap(rows: int, cols: int, radius_pins: float | None = None, base: float = 0.008,
               peak: float = 0.040, clip: Clip = False) -> npt.NDArray[np.float64]:
    """A spherical cap centred on the grid, ``peak`` high at its centre and ``base`` at
    ``radius_pins`` pins from it (default: half the smaller side), ``base`` outside."""
    x, y = _grid(rows, cols)
    cx, cy = (cols - 1) / 2, (rows - 1) / 2
    r0 = radius_pins if radius_pins is not None else max(min(rows, cols) / 2, 1.0)
    d2 = ((x - cx) ** 2 + (y - cy) ** 2) / r0**2
    cap = np.sqrt(np.clip(1 - d2, 0, None))
    return validate(base + (peak - base) * cap, clip=clip)


def saddle(rows: int, cols: int, centre: float = 0.024, amplitude: float = 0.016, clip: Clip = False) -> npt.NDArray[np.float64]:
    """A saddle ``centre + amplitude·(u² − v²)`` over the grid normalised to [−1, 1]."""
    x, y = _grid(rows, cols)
    u = 2 * x / max(cols - 1, 1) - 1
    v = 2 * y / max(rows - 1, 1) - 1
    return validate(centre + amplitude * (u**2 - v**2), clip=clip)


def wave(rows: int, cols: int, centre: float = 0.024, amplitude: float = 0.015, wavelength_pins: float = 4.0,
         axis: str = "x", clip: Clip = False) -> npt.NDArray[np.float64]:
    """A sine wave along ``axis`` with the given wavelength in pins."""
    x, y = _grid(rows, cols)
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
    u = x if axis == "x" else y
    return validate(centre + amplitude * np.sin(2 * np.pi * u / wavelength_pins), clip=clip)


def checkerboard(rows: int, cols: int, low: float = 0.010, high: float = 0.035, clip: Clip = False) -> npt.NDArray[np.float64]:
    """Alternating heights, ``high`` on the pin (0, 0)."""
    x, y = _grid(rows, cols)
    return validate(np.where((x + y) % 2 == 0, high, low), clip=clip)


def random(rows: int, cols: int, low: float = 0.005, high: float = 0.043, seed: int = 0, clip: Clip = False) -> npt.NDArray[np.float64]:
    """Uniformly random heights (seeded)."""
    _grid(rows, cols)
    return validate(np.random.default_rng(seed).uniform(low, high, (rows, cols)), clip=clip)


def braille(text: str, low: float = 0.0, raised: float = 0.010, gap: int = 1) -> npt.NDArray[np.float64]:
    """Six-dot Braille for ``text`` (a–z and space): one 3×2 cell per character, ``gap``
    pins between cells; rows top to bottom become y from high to low."""
    cells = []
    for ch in text.lower():
        if ch not in _BRAILLE:
            raise ValueError(f"Braille has the letters a-z and space here; {ch!r} is not one of them")
        cell = np.zeros((3, 2))
        for dot in _BRAILLE[ch]:
            d = int(dot) - 1
            cell[d % 3, d // 3] = 1
        cells.append(cell)
    if not cells:
        raise ValueError("braille() needs at least one character")
    pad = np.zeros((3, gap))
    grid = np.hstack([np.hstack([c, pad]) for c in cells])[:, : -gap or None]
    return validate(low + (raised - low) * grid[::-1])  # top row of the cell at the largest y


def braille_fits(rows: int, cols: int, gap: int = 1) -> int:
    """How many Braille characters (cells of 3 rows by 2 columns, ``gap`` apart) a ``rows ×
    cols`` device shows in one line."""
    return (cols + gap) // (2 + gap) if rows >= 3 else 0


def braille_text(rows: int, cols: int, text: str, low: float = 0.0, raised: float = 0.010,
                 gap: int = 1) -> npt.NDArray[np.float64]:
    """``text`` in six-dot Braille (:func:`braille`) on a ``rows × cols`` device, centred, the
    pins around it at ``low``. A text wider or taller than the device raises ``ValueError``
    saying how many characters fit."""
    cells = braille(text, low=low, raised=raised, gap=gap)
    height, width = cells.shape
    if height > rows or width > cols:
        fit = braille_fits(rows, cols, gap)
        raise ValueError(f"{len(text)} Braille character{'s' if len(text) != 1 else ''} take {height}×{width} "
                         f"pins; this {rows}×{cols} device fits {fit} (each 3 rows by 2 columns, {gap} apart)")
    out = np.full((rows, cols), float(low))
    y0, x0 = (rows - height + 1) // 2, (cols - width) // 2
    out[y0:y0 + height, x0:x0 + width] = cells
    return validate(out)


def from_image(path: str | os.PathLike[str], rows: int, cols: int, low: float = 0.0, high: float = STROKE_M,
               invert: bool = False) -> npt.NDArray[np.float64]:
    """An image as heights: converted to grey, averaged onto the pin grid (box filter), black
    → ``low`` and white → ``high`` (``invert`` swaps them). The image's top edge is the grid's
    last row (largest y).

    Transparency: a transparent pixel is ``low`` whatever its colour, with or without
    ``invert`` — what is not drawn stays down. A partly transparent pixel lies between ``low``
    and its grey level's height in proportion to its opacity (the level is grey × opacity, or
    (1 − grey) × opacity with ``invert``), so an icon drawn on a transparent background stands
    up from a flat field."""
    from PIL import Image, UnidentifiedImageError

    _grid(rows, cols)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    try:
        with Image.open(path) as img:
            img.load()
            if img.mode in ("RGBA", "LA", "PA", "La", "RGBa") or "transparency" in img.info:
                grey, alpha = (np.asarray(band, dtype=np.float32) / 255.0
                               for band in img.convert("RGBA").convert("LA").split())
            else:
                grey = np.asarray(img.convert("L"), dtype=np.float32) / 255.0
                alpha = np.ones_like(grey)
    except UnidentifiedImageError:
        raise ValueError(f"{path} is not an image in a format that can be read here (PNG, JPEG, GIF, BMP, "
                         "TIFF, WebP, …)") from None
    except OSError as e:
        raise ValueError(f"{path} cannot be read as an image (truncated or damaged?): {e}") from None
    level = (1.0 - grey if invert else grey) * alpha
    # Box-average the level (not the grey), so that transparent pixels pull a pin down.
    level = np.asarray(Image.fromarray(level.astype(np.float32)).resize((cols, rows), Image.Resampling.BOX), dtype=float)
    level = np.clip(level[::-1], 0.0, 1.0)
    return validate(low + (high - low) * level)


def from_mesh(path: str | os.PathLike[str], rows: int, cols: int, stroke: float = STROKE_M,
              scale_to_stroke: bool | None = None, units: str | None = None) -> npt.NDArray[np.float64]:
    """The top surface of a mesh (STL, OBJ, … as trimesh reads them) ray-cast onto the grid
    (vertical rays; see :func:`_highest_hit`).

    The mesh's footprint (x, y bounding box) is fitted to the grid and a ray is cast straight
    down at each pin centre; the pin's height is the highest hit above the mesh's lowest point
    (0 where a ray misses), less the base of a surface saved by :func:`to_stl`
    (:func:`saved_surface`). With ``scale_to_stroke`` heights are scaled so that the tallest
    point is the stroke; without it they are clipped to the stroke. By default (``None``) a saved
    surface is read at its own heights and any other mesh is scaled, so that a surface saved and
    read again is the same surface. ``units`` is the unit of the file's coordinates, ``"mm"`` or
    ``"m"``; by default the one a saved surface names, else ``"mm"`` (as slicers and CAD tools
    read STL); it matters only without ``scale_to_stroke``. The result is in metres.
    """
    import trimesh

    _grid(rows, cols)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh {path} does not exist")
    saved = saved_surface(path)
    unit_m = _unit_m(units if units is not None else saved.units if saved else "mm")
    if scale_to_stroke is None:
        scale_to_stroke = saved is None
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ValueError(f"{path} is not a mesh that can be read here (STL, OBJ, PLY, …): {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path} holds no triangles")
    (x0, y0, z0), (x1, y1, z1) = mesh.bounds
    xs = x0 + (np.arange(cols) + 0.5) / cols * (x1 - x0)
    ys = y0 + (np.arange(rows) + 0.5) / rows * (y1 - y0)
    gx, gy = np.meshgrid(xs, ys)
    top = _highest_hit(np.asarray(mesh.triangles), gx.ravel(), gy.ravel(), z0)
    base = saved.base if saved else 0.0
    heights = np.clip(top - z0 - base, 0.0, None).reshape(rows, cols) * unit_m
    if scale_to_stroke and heights.max() > 0:
        heights = heights * (stroke / heights.max())
    return validate(np.clip(heights, 0, stroke), stroke=stroke)


def _highest_hit(triangles: npt.NDArray[np.float64], px: npt.NDArray[np.float64], py: npt.NDArray[np.float64],
                 floor: float) -> npt.NDArray[np.float64]:
    """Highest z at which a vertical line through each (px, py) meets a triangle (``floor`` if
    none): a point-in-triangle test in the xy projection, barycentric interpolation of z."""
    top = np.full(px.shape, floor)
    for start in range(0, len(triangles), 4096):  # chunks bound the memory to pins × 4096
        t = triangles[start:start + 4096]
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        det = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
        keep = np.abs(det) > 1e-18  # triangles seen edge-on from above cannot be hit
        a, b, c, det = a[keep], b[keep], c[keep], det[keep]
        dx = px[:, None] - c[None, :, 0]
        dy = py[:, None] - c[None, :, 1]
        l1 = ((b[:, 1] - c[:, 1])[None] * dx + (c[:, 0] - b[:, 0])[None] * dy) / det[None]
        l2 = ((c[:, 1] - a[:, 1])[None] * dx + (a[:, 0] - c[:, 0])[None] * dy) / det[None]
        l3 = 1 - l1 - l2
        inside = (l1 >= -1e-12) & (l2 >= -1e-12) & (l3 >= -1e-12)
        z = l1 * a[None, :, 2] + l2 * b[None, :, 2] + l3 * c[None, :, 2]
        top = np.maximum(top, np.where(inside, z, -np.inf).max(axis=1, initial=-np.inf))
    return top


def to_stl(heights: npt.ArrayLike, pitch: float, path: str | os.PathLike[str], base: float = 0.002,
           units: str = "mm") -> Path:
    """Write the surface as a closed solid (binary STL), the "save the shape as a CAD model" of
    thesis ch. 1: the pin tops as a triangulated surface at ``base + height`` over the pin
    centres (``pitch`` apart), four side walls and a flat bottom at 0; a single pin or a single
    row works too.

    ``heights``, ``pitch`` and ``base`` are in metres. The file's coordinates are in ``units``:
    ``"mm"`` by default (slicers and CAD tools read an STL as millimetres), or ``"m"``; the
    80-byte header names the unit and the base (``Digital Clay surface, units: mm
    (millimetres), base: 2 mm``), which :func:`from_mesh` reads to give the heights back."""
    h = validate(heights, stroke=np.inf)
    unit_m = _unit_m(units)
    if not (np.isfinite(pitch) and pitch > 0) or not (np.isfinite(base) and base > 0):
        raise ValueError(f"pitch ({pitch}) and base ({base}) must be positive numbers of metres")
    # Each pin owns a pitch × pitch cell with its top vertex at the cell centre; a ring of
    # vertices on the block's edge repeats the border pins' heights, so the solid spans
    # cols·pitch × rows·pitch and from_mesh() reads the same heights back.
    h = np.pad(h, 1, mode="edge")
    rows, cols = cast(tuple[int, int], h.shape)  # h is 2-D (numpy's types leave it open)
    xs = np.concatenate([[0.0], np.arange(cols - 2) + 0.5, [cols - 2]]) * pitch
    ys = np.concatenate([[0.0], np.arange(rows - 2) + 0.5, [rows - 2]]) * pitch
    x, y = np.meshgrid(xs, ys)
    top = np.column_stack([x.ravel(), y.ravel(), (base + h).ravel()])
    bottom = np.column_stack([x.ravel(), y.ravel(), np.zeros(h.size)])
    vertices = np.vstack([top, bottom])
    n = h.size

    def idx(r: int, c: int, lower: bool = False) -> int:
        return r * cols + c + (n if lower else 0)

    faces = []
    for r in range(rows - 1):
        for c in range(cols - 1):
            a, b, cc, d = idx(r, c), idx(r, c + 1), idx(r + 1, c + 1), idx(r + 1, c)
            faces += [(a, b, cc), (a, cc, d)]  # top, normal +z (counter-clockwise from above)
            a, b, cc, d = (i + n for i in (a, b, cc, d))
            faces += [(a, cc, b), (a, d, cc)]  # bottom, normal −z
    # The border, walked counter-clockwise seen from above; each edge gets a wall facing out.
    ring = ([(0, c) for c in range(cols - 1)] + [(r, cols - 1) for r in range(rows - 1)]
            + [(rows - 1, c) for c in range(cols - 1, 0, -1)] + [(r, 0) for r in range(rows - 1, 0, -1)])
    for k, (r, c) in enumerate(ring):
        r2, c2 = ring[(k + 1) % len(ring)]
        t1, t2, b1, b2 = idx(r, c), idx(r2, c2), idx(r, c, True), idx(r2, c2, True)
        faces += [(t1, b1, b2), (t1, b2, t2)]
    tri = vertices[np.asarray(faces)] / unit_m
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    record = np.zeros(len(tri), dtype=[("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attr", "<u2")])
    record["normal"], record["vertices"] = normals, tri
    path = Path(path)
    with open(path, "wb") as f:
        name = "millimetres" if units == "mm" else "metres"
        f.write(f"Digital Clay surface, units: {units} ({name}), base: {base / unit_m:.9g} {units}"
                .encode().ljust(80, b" "))
        f.write(np.uint32(len(tri)).tobytes())
        f.write(record.tobytes())
    return path
