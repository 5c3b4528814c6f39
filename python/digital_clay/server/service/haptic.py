"""The haptic level: how a touched pin answers a finger. The haptic modes and the materials of
the catalog (:mod:`digital_clay.haptics`) as the network lists them, the mode in force, and
the materials given to regions of the surface.

Reads ``device``; writes ``_regions`` (the materials given, in order) and ``_material_of``
(the index of each pin's), which telemetry reports per pin.
"""

from __future__ import annotations

import re

import numpy as np

from ... import haptics
from ..protocol import HapticChoice, HapticInfo, HapticParamSpec, HapticState, MaterialState, Region
from .core import RequestError


def _catalog(table: dict[str, dict], stroke_m: float | None = None) -> list[HapticChoice]:
    """The catalog's entries as the network lists them; heights of a mode (unit m) end at the
    stroke (``stroke_m``), which the core enforces."""
    out = []
    for name, entry in table.items():
        params = []
        for q in entry["params"]:
            high = min(q["max"], stroke_m) if stroke_m is not None and q["unit"] == "m" else q["max"]
            params.append(HapticParamSpec(name=q["name"], unit=q["unit"], default=q["default"], min=q["min"],
                                          max=high, doc=q["doc"]))
        out.append(HapticChoice(name=name, description=entry["doc"], params=params))
    return out


class HapticService:
    """Haptic modes and materials (a mixin of :class:`~digital_clay.server.service.DeviceService`)."""

    # --- the haptic level -------------------------------------------------------------------

    def haptic_modes(self) -> list[HapticChoice]:
        """The haptic modes the device has, with their parameters (SI) and the largest push each
        resists on this device (:func:`digital_clay.haptics.resistance`)."""
        modes = _catalog(haptics.MODES, self.device.params["pin"]["stroke_m"])
        limits = getattr(self.device, "push_limits", None)  # a tiled coordinator has no line of its own
        in_force = self.haptic_state()
        for mode in modes if limits is not None else ():
            # The mode in force with its parameters (impedance's largest pressure), the others at their defaults.
            params = in_force.params if in_force.mode == mode.name else None
            r = haptics.resistance(mode.name, limits, params)
            mode.resists, mode.max_force_n = r["text"], r["max_force_n"]
        return modes

    @staticmethod
    def materials() -> list[HapticChoice]:
        """The materials the device has, with their parameters (SI)."""
        return _catalog(haptics.MATERIALS)

    @staticmethod
    def _values(kind: str, table: dict[str, dict], name: str, params: dict) -> dict:
        """``params`` checked where the core does not: a flag must be true/false (or 1/0). An
        unknown name is left for the core to refuse."""
        if name not in table:
            return params
        units = {q["name"]: q["unit"] for q in table[name]["params"]}
        for key, value in params.items():
            if units.get(key) == "flag" and not (isinstance(value, bool) or value in (0, 1)):
                raise RequestError(f"{kind} {name!r}: {key} is a flag: true or false (or 1/0), got {value!r}")
            if units.get(key) not in (None, "flag") and isinstance(value, bool):
                raise RequestError(f"{kind} {name!r}: {key} is a number ({units[key]}), got {value!r}")
        return params

    @staticmethod
    def _refused(error: Exception, table: dict[str, dict], name: str) -> RequestError:
        """The core's refusal as a request error, with the unit of the parameter it names."""
        message = str(error)
        match = re.search(r":\s*(\w+) = \S+ is not allowed", message)
        units = {q["name"]: q["unit"] for q in table.get(name, {}).get("params", [])}
        if match and match.group(1) in units and message.rstrip().endswith("]"):
            message = f"{message.rstrip()} {units[match.group(1)]}"
        return RequestError(message)

    def haptic_state(self) -> HapticState:
        """The haptic mode in force with its parameters, and the materials of the surface."""
        mode = self.device.mode
        return HapticState(mode=mode["name"], params=mode["params"], regions=list(self._regions))

    def haptic_info(self) -> HapticInfo:
        """The haptic catalog and what is in force (see :class:`HapticInfo`)."""
        return HapticInfo(**self.haptic_state().model_dump(), modes=self.haptic_modes(), materials=self.materials())

    def set_haptic_mode(self, mode: str, params: dict | None = None) -> dict:
        """Render touches with haptic ``mode`` and its ``params`` (SI by name, flags as bools;
        the rest at their defaults). A bad name or value is refused with the core's message and
        the mode in force stays."""
        params = self._values("haptic mode", haptics.MODES, mode, dict(params or {}))
        self.check_running()
        try:
            self.device.set_mode(mode, **params)
        except (ValueError, TypeError) as e:
            raise self._refused(e, haptics.MODES, mode) from None
        now = self.device.mode
        return {"mode": now["name"], "params": now["params"]}

    @property
    def material(self) -> str:
        """The material last given."""
        return self._regions[-1].material

    def set_material(self, material: str, params: dict | None = None, region: dict | None = None) -> dict:
        """Give the pins of ``region`` (``{"x", "y", "width", "height"}`` in pins; the whole
        surface by default) ``material`` with its ``params`` (SI by name). Refused with the
        core's message on a bad name or value; nothing changes then."""
        params = self._values("material", haptics.MATERIALS, material, dict(params or {}))
        rows, cols = self.device.rows, self.device.cols
        if region is None:
            x, y, w, h = 0, 0, cols, rows
        else:
            x, y, w, h = (region[k] for k in ("x", "y", "width", "height"))
            if not (0 <= x < cols and 0 <= y < rows and w >= 1 and h >= 1 and x + w <= cols and y + h <= rows):
                raise RequestError(f"region x={x}, y={y}, width={w}, height={h} is not on the device: it needs "
                                   f"0 <= x, x + width <= {cols}, 0 <= y, y + height <= {rows}, width and height "
                                   "at least 1 (pins)")
        self.check_running()
        try:
            self.device.set_material(material, region=(x, y, w, h), **params)
        except (ValueError, TypeError) as e:
            raise self._refused(e, haptics.MATERIALS, material) from None
        values = haptics.parameter_values("material", haptics.MATERIALS, material, params)
        given = MaterialState(material=material, params=haptics.named(haptics.MATERIALS, material, values),
                              region=Region(x=x, y=y, width=w, height=h))
        self._regions.append(given)
        self._material_of[y:y + h, x:x + w] = len(self._regions) - 1
        # Keep only the regions still felt somewhere (at most one per pin).
        kept = sorted(set(self._material_of.ravel().tolist()))
        self._regions = [self._regions[k] for k in kept]
        self._material_of = np.searchsorted(kept, self._material_of)
        return {"material": material, "params": given.params, "region": given.region.model_dump()}
