"""The physical limit of a surface refresh under the matrix drive.

A row valve's orifice caps the flow into its row channel, shared by every open pin of the
row, and a row valve connects its channel to the supply or to the sink, never both: a row
whose pins must rise by a total volume ``V_up`` and sink by ``V_down`` needs at least
``V_up / Q_up + V_down / Q_down``, whatever the schedule. The rows work in parallel, so the
refresh takes at least the slowest row's time, plus the column valves' switching once to open
and once to seal. All rows rising at once also draw from the supply line, whose source valve
passes at most ``Q_source``: the total rising volume over it is a second bound.

``Q_up`` and ``Q_down`` are the row valve's flow at the duty limit with every column of the row
open (the most the channel ever passes: more open pins lower the channel's pressure towards
what holds a pin), measured on the twin of the device by :func:`row_flow`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .device import Device

#: Seconds of the flow measurement: the first part is the pins' acceleration, not counted.
_SETTLE_S, _MEASURE_S = 0.05, 0.1


@dataclass(frozen=True)
class RowFlow:
    """The flow of one row valve at the duty limit with ``open_pins`` pins open, m³/s, up
    (from the supply) and down (to the sink), and the pin area it moves, m²."""

    up_m3_per_s: float
    down_m3_per_s: float
    open_pins: int
    pin_area_m2: float

    @property
    def travel_up_m_per_s(self) -> float:
        """Summed pin travel per second up, m/s."""
        return self.up_m3_per_s / self.pin_area_m2

    @property
    def travel_down_m_per_s(self) -> float:
        """Summed pin travel per second down, m/s."""
        return self.down_m3_per_s / self.pin_area_m2


def row_flow(device: str = "gt-5x5", open_pins: int = 5, seed: int = 0) -> RowFlow:
    """Measure a row valve's flow at the duty limit on the twin of ``device``: one row of
    ``open_pins`` pins, every column open, the pins starting at mid-stroke, the valve held at
    ±duty limit; the pins' summed speed after the acceleration times their area."""
    dev = Device.simulated(rows=1, cols=open_pins, device=device, seed=seed)
    params = dev.params
    area, stroke = params["pin"]["bottom_area_m2"], params["pin"]["stroke_m"]
    limit = params["control"]["duty_limit"]
    flows = []
    for duty, start in ((limit, 0.25 * stroke), (-limit, 0.75 * stroke)):
        dev.reset(start)
        dev.open_loop([0.0], [True] * open_pins)
        dev.run(0.05)  # the adapters open
        dev.open_loop([duty])
        dev.run(_SETTLE_S)
        h0 = dev.truth().height_m.sum()
        dev.run(_MEASURE_S)
        h1 = dev.truth().height_m.sum()
        flows.append(abs(h1 - h0) / _MEASURE_S * area)
    dev.open_loop([0.0], [False] * open_pins)
    return RowFlow(up_m3_per_s=flows[0], down_m3_per_s=flows[1], open_pins=open_pins, pin_area_m2=area)


def best_row_flow(device: str = "gt-5x5", cols: int = 5, seed: int = 0) -> RowFlow:
    """The most a row valve passes with any number of its ``cols`` pins open (1, 2, 3, 5, 10,
    20, … and all of them), up and down separately: what no schedule can beat."""
    counts = sorted({n for n in (1, 2, 3, 5, 10, 20, 50, 100, cols) if n <= cols})
    flows = [row_flow(device, n, seed) for n in counts]
    up = max(flows, key=lambda f: f.up_m3_per_s)
    down = max(flows, key=lambda f: f.down_m3_per_s)
    return RowFlow(up_m3_per_s=up.up_m3_per_s, down_m3_per_s=down.down_m3_per_s,
                   open_pins=up.open_pins, pin_area_m2=up.pin_area_m2)


def source_flow(params: dict) -> float:
    """The most the supply line's source valve passes, m³/s: wide open, the line at the
    pressure that just holds a pin (lower, nothing rises)."""
    line = params["supply_line"]
    k = line["source_valve_discharge_coeff"] * line["source_valve_orifice_area_m2"]
    k *= np.sqrt(2.0 / params["fluid"]["density_kg_per_m3"])
    return float(k * np.sqrt(params["supply"]["supply_pressure_pa"] - line["holding_pressure_pa"]))


def volume_bound(start_m, target_m, params: dict, flow: RowFlow) -> dict:
    """The least time a refresh from heights ``start_m`` to ``target_m`` (m, ``(rows, cols)``)
    can take on the device of ``params`` whose row valves pass ``flow``: the slowest row's
    volume over its valve's flow, or the whole rise over the supply's source valve, plus one
    opening and one sealing of the column valves. Returns the bound (s), its parts and the
    limiting row."""
    start, target = np.asarray(start_m, dtype=float), np.asarray(target_m, dtype=float)
    if start.shape != target.shape or start.ndim != 2:
        raise ValueError(f"start and target must be equal (rows, cols) arrays, got {start.shape} and {target.shape}")
    area = params["pin"]["bottom_area_m2"]
    rise = np.clip(target - start, 0.0, None) * area
    fall = np.clip(start - target, 0.0, None) * area
    per_row = rise.sum(axis=1) / flow.up_m3_per_s + fall.sum(axis=1) / flow.down_m3_per_s
    supply = float(rise.sum() / source_flow(params))
    switching = 2.0 * params["adapter"]["switching_time_s"]
    rows_s = float(per_row.max())
    return {"seconds": max(rows_s, supply) + switching, "rows_s": rows_s, "supply_s": supply,
            "switching_s": switching, "limiting_row": int(np.argmax(per_row)),
            "limited_by": "supply line" if supply > rows_s else "row valve"}


def valves_for(seconds: float, start_m, target_m, params: dict, flow: RowFlow) -> dict:
    """How much larger the row valves' and the supply's source valve's orifices would have to
    be for the volume bound of this refresh to be ``seconds`` (flow taken proportional to the
    orifice area at the same pressures: a first-order answer). Returns both factors and the
    row valve's orifice area they give, m²."""
    bound = volume_bound(start_m, target_m, params, flow)
    available = seconds - bound["switching_s"]
    if available <= 0:
        raise ValueError(f"{seconds} s is not longer than the column switching alone ({bound['switching_s']} s)")
    rows = max(1.0, bound["rows_s"] / available)
    supply = max(1.0, bound["supply_s"] / available)
    return {"row_valve_factor": rows, "source_valve_factor": supply,
            "row_valve_area_m2": rows * params["valve"]["orifice_area_m2"],
            "source_valve_area_m2": supply * params["supply_line"]["source_valve_orifice_area_m2"],
            "bound_now_s": bound["seconds"]}
