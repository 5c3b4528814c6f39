"""Finding and loading device files (``devices/*.toml``)."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

from . import _core

#: Environment variable naming an extra folder of device files.
DEVICES_ENV = "DIGITAL_CLAY_DEVICES"


def device_dirs() -> list[Path]:
    """Folders searched for ``<name>.toml``, in order."""
    dirs = []
    if os.environ.get(DEVICES_ENV):
        dirs.append(Path(os.environ[DEVICES_ENV]))
    here = Path(__file__).resolve().parent
    dirs.append(here / "devices")  # installed wheel
    dirs.append(here.parent.parent / "devices")  # source checkout
    return dirs


def device_path(device: str | os.PathLike[str]) -> Path:
    """The file of a device given by name (``"gt-5x5"``) or by path."""
    candidate = Path(device)
    if candidate.suffix == ".toml":
        if not candidate.is_file():
            raise FileNotFoundError(f"device file {candidate} does not exist")
        return candidate
    for folder in device_dirs():
        path = folder / f"{device}.toml"
        if path.is_file():
            return path
    known = sorted({p.stem for d in device_dirs() if d.is_dir() for p in d.glob("*.toml")})
    raise ValueError(f"unknown device {str(device)!r}; known devices: {', '.join(known) or 'none'} "
                     f"(or give the path of a .toml file)")


def load_device_text(device: str | os.PathLike[str]) -> tuple[str, str]:
    """The TOML text of a device and the name to use for it in messages."""
    path = device_path(device)
    return path.read_text(), str(path)


def with_overrides(text: str, overrides: dict[str, float]) -> str:
    """Device-file text with some values replaced: ``overrides`` maps dotted keys
    (``"supply_line.damper_air_volume_m3"``) to numbers. Raises ``KeyError`` naming a key the
    file does not have, with what its section (or the file) has."""
    lines = text.splitlines(keepends=True)
    for dotted, value in overrides.items():
        section, _, key = dotted.rpartition(".")
        found = next((i for i, s, k in _keyed_lines(lines) if s == section and k == key), None)
        if found is None:
            raise KeyError(f"the device file has no key {dotted!r} to override; {_keys_of(lines, section)}")
        line = lines[found]
        number = value if isinstance(value, int) and not isinstance(value, bool) else float(value)
        comment = line[line.index("#"):] if "#" in line else ""
        lines[found] = f"{key} = {number!r}  {comment}" if comment else f"{key} = {number!r}\n"
    return "".join(lines)


_SECTION_LINE = re.compile(r"\s*\[([^\]]+)\]")
_KEY_LINE = re.compile(r"\s*([A-Za-z0-9_-]+)\s*=")


def _keyed_lines(lines: list[str]) -> Iterator[tuple[int, str, str]]:
    """``(index, section, key)`` of each ``key = value`` line of a device file's lines."""
    section = ""
    for i, line in enumerate(lines):
        header = _SECTION_LINE.match(line)
        if header:
            section = header.group(1).strip()
        elif key := _KEY_LINE.match(line):
            yield i, section, key.group(1)


def _keys_of(lines: list[str], section: str) -> str:
    """What a device file's ``section`` holds (its keys), or which sections it has, in words."""
    keyed = list(_keyed_lines(lines))
    keys = [k for _, s, k in keyed if s == section]
    if keys:
        return f"[{section}] has " + ", ".join(keys)
    sections = ", ".join(s for s in dict.fromkeys(s for _, s, _ in keyed) if s)
    if not section:
        return f"a key is named with its section, as SECTION.KEY; the sections are {sections}"
    return f"it has no section [{section}]; its sections are {sections}"


def load_device(device: str | os.PathLike[str] = "gt-5x5") -> dict[str, Any]:
    """Parse and validate a device file; returns its parameters as a nested dict (SI units).

    Raises ``ValueError`` naming the key, the value and the allowed range when the file is
    wrong, and ``FileNotFoundError`` when it is missing.
    """
    text, origin = load_device_text(device)
    return cast(dict[str, Any], json.loads(_core.parse_device(text, origin)))
