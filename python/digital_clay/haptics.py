"""The haptic modes and materials: what a touched pin renders.

The catalog comes from the Rust core (one table for the checks, this API, the server and the
UI): every mode and material with its parameters, units (SI; flags are 0/1), defaults and
allowed ranges. :meth:`digital_clay.Device.set_mode` and :meth:`~digital_clay.Device.set_material`
take the parameters by name.
"""

from __future__ import annotations

import json
import math

from . import _core

_CATALOG = json.loads(_core.haptic_catalog())

#: Mode name → ``{"doc", "params": [{"name", "unit", "default", "min", "max", "doc"}]}``.
MODES: dict[str, dict] = {k["name"]: k for k in _CATALOG["modes"]}
#: Material name → the same.
MATERIALS: dict[str, dict] = {k["name"]: k for k in _CATALOG["materials"]}


def parameter_values(kind: str, table: dict[str, dict], name: str, params: dict) -> list[float]:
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
                             f"[{p['min']}, {p['max']}] {p['unit']}")
        values.append(v)
    return values


def named(table: dict[str, dict], name: str, values: list[float]) -> dict:
    """``{parameter: value}`` for ``values`` in the catalog's order (flags as bools)."""
    return {p["name"]: (bool(v) if p["unit"] == "flag" else v) for p, v in zip(table[name]["params"], values)}


def resistance(mode: str, push_limits: dict, params: dict | None = None) -> dict:
    """The largest push a touched pin resists in ``mode`` on a device, from its
    :attr:`~digital_clay.Device.push_limits` (``params``: the mode's, the defaults otherwise).

    Returns ``{"max_force_n", "stiffness_n_per_m", "text"}``: ``max_force_n`` is the push beyond
    which the pin gives way (``None`` in rigid, which has none short of the bottom stop) and
    ``stiffness_n_per_m`` the rigid mode's (the sealed pin's; ``None`` elsewhere). The modes
    that drive a pin through its row valve resist at most the line's pressure on the piston,
    less the load that holds the pin at rest, plus its friction (which opposes the sinking)."""
    from .units import PSI

    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; modes: {', '.join(MODES)}")
    values = named(MODES, mode, parameter_values("mode", MODES, mode, params or {}))
    area, load, friction = push_limits["bottom_area_m2"], push_limits["top_load_n"], push_limits["friction_n"]

    def at(pressure_pa: float) -> float:
        return max(0.0, pressure_pa * area - load + friction)

    line = push_limits["max_pa"]
    if mode == "rigid":
        k = push_limits["sealed_stiffness_n_per_m"]
        return {"max_force_n": None, "stiffness_n_per_m": k,
                "text": f"Resists any push: the pin is sealed under the finger, {1e3 / k:.1f} mm per newton "
                        f"({k:.0f} N/m), down to the bottom stop."}
    if mode == "impedance":
        pressure = min(values["max_pressure"], line)
        force = at(pressure)
        text = (f"Renders up to {force:.2f} N per pin (its largest pressure, {pressure / PSI:.0f} psi, on the "
                "piston); a harder push sinks the pin.")
    else:
        force = at(line)
        what = "Holds a set pin" if mode == "shaping" else "Renders the material"
        text = (f"{what} up to {force:.2f} N per pin (the line's {line / PSI:.0f} psi on the piston); a harder "
                "push sinks the pin.")
    return {"max_force_n": force, "stiffness_n_per_m": None, "text": text}
