"""The haptic modes and materials: what a touched pin renders.

The catalog comes from the Rust core (one table for the checks, this API, the server and the
UI): every mode and material with its parameters, units (SI; flags are 0/1), defaults and
allowed ranges. :meth:`digital_clay.Device.set_mode` and :meth:`~digital_clay.Device.set_material`
take the parameters by name.
"""

from __future__ import annotations

import json
import math
from typing import Any, Mapping

from . import _core
from .units import bound_text

_CATALOG: dict[str, Any] = json.loads(_core.haptic_catalog())

#: Mode name → ``{"doc", "params": [{"name", "unit", "default", "min", "max", "doc"}]}``.
MODES: dict[str, dict[str, Any]] = {k["name"]: k for k in _CATALOG["modes"]}
#: Material name → the same.
MATERIALS: dict[str, dict[str, Any]] = {k["name"]: k for k in _CATALOG["materials"]}


def parameter_values(kind: str, table: dict[str, dict[str, Any]], name: str,
                     params: Mapping[str, float]) -> list[float]:
    """The values of ``name``'s parameters in the catalog's order, ``params`` over the
    defaults (booleans as 0/1). Unknown names raise ``ValueError``/``TypeError`` saying what is
    allowed; the ranges are checked by the core, which names the parameter and its range."""
    if name not in table:
        raise ValueError(f"unknown {kind} {name!r}; {kind}s: {', '.join(table)}")
    spec = table[name]["params"]
    allowed = [p["name"] for p in spec]
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise TypeError(f"{kind} {name!r} takes {allowed or 'no parameters'}; got unexpected {unknown}")
    values = []
    for p in spec:
        v = params.get(p["name"], p["default"])
        if isinstance(v, bool):
            v = 1.0 if v else 0.0
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{kind} {name!r}: {p['name']} must be a number ({p['unit']}), got {v!r}") from None
        if not math.isfinite(v):
            raise ValueError(f"{kind} {name!r}: {p['name']} = {v} is not allowed; it must be finite and in "
                             f"[{bound_text(p['min'], up=True)}, {bound_text(p['max'], up=False)}] {p['unit']}")
        values.append(v)
    return values


def named(table: dict[str, dict[str, Any]], name: str, values: list[float]) -> dict[str, float | bool]:
    """``{parameter: value}`` for ``values`` in the catalog's order (flags as bools)."""
    return {p["name"]: (bool(v) if p["unit"] == "flag" else v) for p, v in zip(table[name]["params"], values)}


def resistance(mode: str, push_limits: Mapping[str, float],
               params: Mapping[str, float] | None = None) -> dict[str, Any]:
    """The largest push a touched pin resists in ``mode`` on a device, from its
    :attr:`~digital_clay.Device.push_limits` (``params``: the mode's, the defaults otherwise).

    Returns ``{"max_force_n", "text"}``: the push beyond which the pin gives way, N, and the
    same in words for the UI. Every mode holds or drives a touched pin through its row valve
    with the column open, so it holds the pin up to the line's pressure on the piston, less the
    load that holds the pin at rest, plus its friction (which opposes the sinking); impedance
    at its largest pressure, the others at the line's. Beyond it the pin gives way, except in
    rigid, which seals the pin under the harder push: it then sinks into the sealed adapter
    (``push_limits["sealed_stiffness_n_per_m"]``)."""
    from .units import PSI

    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; modes: {', '.join(MODES)}")
    values = named(MODES, mode, parameter_values("mode", MODES, mode, params or {}))
    area, load, friction = push_limits["bottom_area_m2"], push_limits["top_load_n"], push_limits["friction_n"]
    pressure = min(values["max_pressure"], push_limits["max_pa"]) if mode == "impedance" else push_limits["max_pa"]
    force = max(0.0, pressure * area - load + friction)
    source = "its largest pressure" if mode == "impedance" else "the line's"
    whose = f"{source} {pressure / PSI:.0f} psi on the piston"
    if mode == "shaping":
        text = f"A set pin is firm up to {force:.2f} N per pin ({whose}); a quick push frees it to be moulded."
    elif mode == "rigid":
        per_newton = 1e3 / push_limits["sealed_stiffness_n_per_m"]
        text = (f"Holds the shape up to {force:.2f} N per pin ({whose}); a harder push seals the pin under the "
                f"finger, which then sinks {per_newton:.1f} mm per newton more until the finger lifts.")
    else:
        what = {"admittance": "Renders the material", "impedance": "Renders its spring"}[mode]
        text = f"{what} up to {force:.2f} N per pin ({whose}); a harder push sinks the pin."
    return {"max_force_n": force, "text": text}
