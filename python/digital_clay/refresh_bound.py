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

import os
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt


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
    from .device import Device  # the device plans its refreshes with this module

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


def source_flow(params: dict[str, Any]) -> float:
    """The most the supply line's source valve passes, m³/s: wide open, the line at the
    pressure that just holds a pin (lower, nothing rises)."""
    line = params["supply_line"]
    k = line["source_valve_discharge_coeff"] * line["source_valve_orifice_area_m2"]
    k *= np.sqrt(2.0 / params["fluid"]["density_kg_per_m3"])
    return float(k * np.sqrt(params["supply"]["supply_pressure_pa"] - line["holding_pressure_pa"]))


def volume_bound(start_m: npt.ArrayLike, target_m: npt.ArrayLike, params: dict[str, Any],
                 flow: RowFlow) -> dict[str, Any]:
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


def valves_for(seconds: float, start_m: npt.ArrayLike, target_m: npt.ArrayLike, params: dict[str, Any],
               flow: RowFlow) -> dict[str, float]:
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


@contextmanager
def _solver_quiet() -> Iterator[None]:
    """Keep the solver's own prints off standard output: HiGHS writes a debugging line to the
    process' stdout for some mixed-integer programmes, whatever its display option."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def row_flows(device: str = "gt-5x5", cols: int = 5, seed: int = 0) -> list[RowFlow]:
    """A row valve's flow at the duty limit with 1, 2, … ``cols`` pins open (:func:`row_flow`),
    in that order: what the matrix bound shares among a row's open pins."""
    return [row_flow(device, n, seed) for n in range(1, cols + 1)]


def calibrated_row_flows(params: dict[str, Any], rows: int, cols: int) -> list[RowFlow] | None:
    """The row flows a unit's calibration measured (``dclay calibrate``), as
    :func:`row_flows` gives them — 1, 2, … ``cols`` pins open, each count's median over the
    rows — or ``None`` where the device file has none for this array (not calibrated, another
    size, or not every count measured)."""
    cal = params.get("calibration")
    if not cal or (cal["rows"], cal["cols"]) != (rows, cols) or cal["row_flow_open_pins"] != list(range(1, cols + 1)):
        return None
    up = np.median(np.asarray(cal["row_flow_up_m3_per_s"], dtype=float), axis=0)
    down = np.median(np.asarray(cal["row_flow_down_m3_per_s"], dtype=float), axis=0)
    if not (np.all(up > 0) and np.all(down > 0)):
        return None
    area = params["pin"]["bottom_area_m2"]
    return [RowFlow(up_m3_per_s=float(u), down_m3_per_s=float(d), open_pins=n, pin_area_m2=area)
            for n, u, d in zip(range(1, cols + 1), up, down)]


#: Relative gap at which the plan's search stops: a plan within 1 % of the best.
MIP_GAP = 0.01

#: Most columns for which :func:`matrix_bound` tries every set of open columns (2^N − 1 of them).
MATRIX_BOUND_MAX_COLS = 8


def matrix_bound(start_m: npt.ArrayLike, target_m: npt.ArrayLike, params: dict[str, Any], flows: list[RowFlow],
                 switching_per_phase: bool = False, phase_overhead_s: float = 0.0, time_limit_s: float = 60.0,
                 column_sets: Iterable[Sequence[int]] | None = None) -> dict[str, Any]:
    """The least time a refresh from ``start_m`` to ``target_m`` (m, ``(rows, cols)``) can take
    through the matrix drive itself, not only through its row valves: a tighter bound than
    :func:`volume_bound` where the shape's rows disagree.

    A refresh is a sequence of phases. In a phase one set ``S`` of columns is open and every
    row valve moves the open pins of its row together, all by the same amount ``d_r`` (up or
    down): its flow ``flows[|S| − 1]`` is shared equally by them, so the phase lasts at least
    ``|S|·|d_r| / travel(|S|)`` for every row. The phases must add up to every pin's way
    (``Σ_{S∋c} d_{S,r} = Δh_rc``). The least total time over every set of columns is a linear
    programme (HiGHS, through :func:`scipy.optimize.linprog`); the order of the phases does not
    change it. Plus, as in :func:`volume_bound`, one opening and one sealing of the columns.

    With ``switching_per_phase`` the column valves' switching time is charged for every phase
    (a mixed-integer programme, :func:`scipy.optimize.milp`): the ideal time of the best plan
    an optimising planner could execute, rather than a bound; ``phase_overhead_s`` charges
    each phase that much more (what a phase costs beyond its ideal flow time: the pins'
    acceleration and deceleration, the settling), so that the plan weighs a phase's real cost.
    The search stops within :data:`MIP_GAP` of the best plan, or after ``time_limit_s`` with
    the best found (``optimal`` says whether it was proven within the gap). ``column_sets``
    (tuples of column indices) restricts the search to those sets: then it is no bound.

    It is a bound under two idealisations: the row's flow is shared equally by its open pins
    (pins of different friction or load share it unequally, which no schedule can choose), and
    pins move at once at the flow's speed (no acceleration, no approach, no settling). Returns
    the time (s), the phases (open columns, seconds, each row's move in m) and the size of the
    search; only up to :data:`MATRIX_BOUND_MAX_COLS` columns.
    """
    from itertools import combinations

    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import coo_matrix

    start, target = np.asarray(start_m, dtype=float), np.asarray(target_m, dtype=float)
    if start.shape != target.shape or start.ndim != 2:
        raise ValueError(f"start and target must be equal (rows, cols) arrays, got {start.shape} and {target.shape}")
    rows, cols = target.shape
    if not 1 <= cols <= MATRIX_BOUND_MAX_COLS:
        raise ValueError(f"the matrix bound tries every set of open columns: at most {MATRIX_BOUND_MAX_COLS} "
                         f"columns, got {cols}")
    if len(flows) < cols:
        raise ValueError(f"need the row flow with 1 … {cols} pins open, got {len(flows)} flows")
    way = target - start
    if column_sets is None:
        sets = [s for n in range(1, cols + 1) for s in combinations(range(cols), n)]
    else:
        sets = sorted({tuple(sorted(s)) for s in column_sets if len(s) > 0}, key=lambda s: (len(s), s))
    n_sets = len(sets)
    # Variables: per set its time τ, per set and row the rise p and the fall q of its open pins
    # (the move is p − q), and with switching per phase whether the set is used.
    tau: Callable[[int], int] = lambda k: k  # noqa: E731
    rise: Callable[[int, int], int] = lambda k, r: n_sets + 2 * (k * rows + r)  # noqa: E731
    fall: Callable[[int, int], int] = lambda k, r: n_sets + 2 * (k * rows + r) + 1  # noqa: E731
    used: Callable[[int], int] = lambda k: n_sets * (1 + 2 * rows) + k  # noqa: E731
    n_vars = n_sets * (1 + 2 * rows) + (n_sets if switching_per_phase else 0)
    entries, lo, hi = [], [], []
    constraint = 0
    for r in range(rows):  # every pin's way
        for c in range(cols):
            for k, s in enumerate(sets):
                if c in s:
                    entries += [(constraint, rise(k, r), 1.0), (constraint, fall(k, r), -1.0)]
            lo.append(way[r, c])
            hi.append(way[r, c])
            constraint += 1
    for k, s in enumerate(sets):  # the row valves' shared flow
        f = flows[len(s) - 1]
        for r in range(rows):
            entries += [(constraint, rise(k, r), len(s) / f.travel_up_m_per_s),
                        (constraint, fall(k, r), len(s) / f.travel_down_m_per_s), (constraint, tau(k), -1.0)]
            lo.append(-np.inf)
            hi.append(0.0)
            constraint += 1
    switching = params["adapter"]["switching_time_s"]
    cost = np.zeros(n_vars)
    cost[:n_sets] = 1.0
    integrality = np.zeros(n_vars)
    if switching_per_phase:
        # A phase used costs one switching of the columns; a phase not used takes no time.
        longest = float(np.abs(way).max() * rows * cols / flows[0].travel_down_m_per_s) + 1.0
        for k in range(n_sets):
            entries += [(constraint, tau(k), 1.0), (constraint, used(k), -longest)]
            lo.append(-np.inf)
            hi.append(0.0)
            constraint += 1
        cost[n_sets * (1 + 2 * rows):] = switching + phase_overhead_s
        integrality[n_sets * (1 + 2 * rows):] = 1
    i, j, v = zip(*entries)
    a = coo_matrix((v, (i, j)), shape=(constraint, n_vars)).tocsr()
    upper = np.full(n_vars, np.inf)
    if switching_per_phase:
        upper[n_sets * (1 + 2 * rows):] = 1.0
    with _solver_quiet():
        result = milp(cost, constraints=LinearConstraint(a, lo, hi), integrality=integrality,
                      bounds=Bounds(np.zeros(n_vars), upper),
                      options={"time_limit": time_limit_s, "mip_rel_gap": MIP_GAP})
    if result.x is None:
        raise RuntimeError(f"the matrix bound's programme found no solution: {result.message}")
    x = result.x
    phases: list[dict[str, Any]] = [{"columns": list(s), "seconds": float(x[tau(k)]),
                                     "row_moves_m": [float(x[rise(k, r)] - x[fall(k, r)]) for r in range(rows)]}
                                    for k, s in enumerate(sets) if x[tau(k)] > 1e-9]
    moving = float(sum(p["seconds"] for p in phases))
    # One opening and one sealing, or (per phase) one switching per phase and the last sealing.
    switches = (len(phases) + 1) if switching_per_phase else 2
    overhead = len(phases) * phase_overhead_s if switching_per_phase else 0.0
    return {"seconds": moving + switches * switching + overhead, "moving_s": moving,
            "switching_s": switches * switching, "overhead_s": overhead,
            "phases": phases, "column_sets": n_sets, "optimal": bool(result.status == 0)}


#: What a phase of a refresh costs beyond its ideal flow time, s, as the planner weighs it: a
#: pin takes ≈ 25 ms to reach its speed from rest and as long to stop, and a phase is judged
#: settled after 10 ms inside the band; a lone pin's refresh measures ≈ 33 ms over its flow
#: time and switching (`dclay reproduce ch7-surface`), a phase of pins sharing rows more.
PHASE_OVERHEAD_S = 0.045


def plan_refresh(start_m: npt.ArrayLike, target_m: npt.ArrayLike, params: dict[str, Any], flows: list[RowFlow],
                 phase_overhead_s: float = PHASE_OVERHEAD_S, time_limit_s: float = 10.0) -> dict[str, Any]:
    """The plan a ``"planned"`` refresh executes: the best plan of :func:`matrix_bound` (each
    phase charged its switching and ``phase_overhead_s``) over the column sets named below,
    its phases in an order that keeps
    every pin inside its stroke at every phase's end, the widest phases first (a shape rising
    from flat then grows level by level). Returns :func:`matrix_bound`'s answer with the phases
    in that order and each phase's targets (m, ``(rows, cols)``). Where no order can keep every
    pin inside (the plan moves some pin against its way to gain flow elsewhere), the phase that
    leaves it least goes next, and its targets are clipped to the stroke: a pin stops on its end
    stop, and the refresh's correction takes it to its shape."""
    start = np.asarray(start_m, dtype=float)
    # Pins already within the refresh's check of their targets have no way to go: the
    # sensor's quantisation is no work for the plan.
    target = np.asarray(target_m, dtype=float)
    done = np.abs(target - start) <= 0.7 * params["control"]["refresh_tolerance_m"]
    target_m = np.where(done, start, target)
    # The search runs over the sets the matrix bound uses (a linear programme, fast) and the
    # grouped schedule's groups and single columns (so that the plan is never worse than
    # either): a few dozen sets rather than every one of them.
    bound = matrix_bound(start, target_m, params, flows)
    sets = [tuple(p["columns"]) for p in bound["phases"]]
    sets += [tuple(g) for g in grouped_ideal(start, target_m, params, flows)["groups"]]
    sets += [(c,) for c in range(start.shape[1])]
    plan = matrix_bound(start, target_m, params, flows, switching_per_phase=True,
                        phase_overhead_s=phase_overhead_s, time_limit_s=time_limit_s, column_sets=sets)
    stroke = params["pin"]["stroke_m"]
    heights, left, ordered = start.copy(), list(plan["phases"]), []
    def outside(phase: dict[str, Any]) -> float:
        moved = heights.copy()
        moved[:, phase["columns"]] += np.asarray(phase["row_moves_m"])[:, None]
        return float(max(0.0, -moved.min(), moved.max() - stroke))

    while left:
        # Python's sort is stable: among phases that stay inside, the widest first.
        phase = min(sorted(left, key=lambda p: (-len(p["columns"]), -p["seconds"])), key=outside)
        heights[:, phase["columns"]] += np.asarray(phase["row_moves_m"])[:, None]
        heights = np.clip(heights, 0.0, stroke)
        ordered.append({**phase, "targets_m": heights.copy()})
        left.remove(phase)
    return {**plan, "phases": ordered}


def grouped_ideal(start_m: npt.ArrayLike, target_m: npt.ArrayLike, params: dict[str, Any],
                  flows: list[RowFlow]) -> dict[str, Any]:
    """The time the grouped schedule's own plan would take under :func:`matrix_bound`'s
    idealisations (equal sharing, no approach or settling): its groups (the first column not
    yet placed leads, the columns agreeing with it in every row within half the tolerance
    join) one after the other, each for its slowest row, with one switching of the columns
    per group and the last sealing. Against :func:`matrix_bound` with switching per phase it
    says how much a better plan could gain; against the measured refresh, how much the
    execution (approach, settling, the check pass) costs."""
    start, target = np.asarray(start_m, dtype=float), np.asarray(target_m, dtype=float)
    rows, cols = target.shape
    half = 0.5 * params["control"]["refresh_tolerance_m"]
    way = target - start
    left, groups = list(range(cols)), []
    while left:
        lead = left[0]
        group = [c for c in left if np.all(np.abs(target[:, c] - target[:, lead]) <= half)
                 and np.all(np.abs(start[:, c] - start[:, lead]) <= half)]
        left = [c for c in left if c not in group]
        groups.append(group)
    moving = 0.0
    for group in groups:
        f = flows[len(group) - 1]
        d = way[:, group[0]]
        per_row = len(group) * np.where(d > 0, d / f.travel_up_m_per_s, -d / f.travel_down_m_per_s)
        moving += float(per_row.max())
    switching = (len(groups) + 1) * params["adapter"]["switching_time_s"]
    return {"seconds": moving + switching, "moving_s": moving, "switching_s": switching, "groups": groups}
