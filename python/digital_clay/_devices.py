"""Finding and loading device files (``devices/*.toml``)."""

from __future__ import annotations

import json
import os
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
    file does not have."""
    import re

    lines = text.splitlines(keepends=True)
    for dotted, value in overrides.items():
        section, _, key = dotted.rpartition(".")
        current, done = "", False
        for i, line in enumerate(lines):
            header = re.match(r"\s*\[([^\]]+)\]", line)
            if header:
                current = header.group(1).strip()
                continue
            if current == section and re.match(rf"\s*{re.escape(key)}\s*=", line):
                number = value if isinstance(value, int) and not isinstance(value, bool) else float(value)
                comment = line[line.index("#"):] if "#" in line else ""
                lines[i] = f"{key} = {number!r}  {comment}" if comment else f"{key} = {number!r}\n"
                done = True
                break
        if not done:
            raise KeyError(f"the device file has no key {dotted!r} to override; {_keys_of(lines, section)}")
    return "".join(lines)


def _keys_of(lines: list[str], section: str) -> str:
    """What a device file's ``section`` holds (its keys), or which sections it has, in words."""
    import re

    current, keys, sections = "", [], []
    for line in lines:
        header = re.match(r"\s*\[([^\]]+)\]", line)
        if header:
            current = header.group(1).strip()
            sections.append(current)
            continue
        key = re.match(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*=", line)
        if key and current == section:
            keys.append(key.group(1))
    if keys:
        return f"[{section}] has " + ", ".join(keys)
    return f"it has no section [{section}]; its sections are " + ", ".join(dict.fromkeys(sections))


def load_device(device: str | os.PathLike[str] = "gt-5x5") -> dict[str, Any]:
    """Parse and validate a device file; returns its parameters as a nested dict (SI units).

    Raises ``ValueError`` naming the key, the value and the allowed range when the file is
    wrong, and ``FileNotFoundError`` when it is missing.
    """
    text, origin = load_device_text(device)
    return cast(dict[str, Any], json.loads(_core.parse_device(text, origin)))
