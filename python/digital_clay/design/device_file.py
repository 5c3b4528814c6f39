"""Writing designed values into a device file: each design owns one marked block, which is
replaced as a whole (the rest of the file, comments included, stays as it is)."""

from __future__ import annotations

import re
from pathlib import Path

from .._devices import device_path


def begin_marker(name: str) -> str:
    """First line of a design's block."""
    return f"# BEGIN {name}: written by `dclay design {name}`; do not edit by hand"


def end_marker(name: str) -> str:
    """Last line of a design's block."""
    return f"# END {name}"


def toml_array(values, digits: int = 6) -> str:
    """A TOML number or array of numbers with ``digits`` significant digits (nested lists
    become nested arrays)."""
    if isinstance(values, (list, tuple)) or hasattr(values, "tolist"):
        values = values.tolist() if hasattr(values, "tolist") else values
        if isinstance(values, (list, tuple)):
            return "[" + ", ".join(toml_array(v, digits) for v in values) + "]"
    return f"{float(values):.{digits}g}"


def write_block(name: str, body: str, device: str = "gt-5x5") -> Path:
    """Replace (or append) the block of design ``name`` with ``body`` (TOML text)."""
    path = device_path(device)
    text = path.read_text()
    block = f"{begin_marker(name)}\n{body.rstrip()}\n{end_marker(name)}\n"
    pattern = re.compile(re.escape(begin_marker(name)) + r".*?" + re.escape(end_marker(name)) + r"\n?", re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip("\n") + "\n\n" + block
    path.write_text(text)
    return path
