"""An independent numpy/scipy implementation of the single-pin twin.

It serves two purposes:

* the accuracy reference: :func:`simulate_reference` integrates the twin's equations with
  ``scipy.integrate.solve_ivp`` (Radau, tight tolerances) between the valve's switching events,
  which the tests compare with the Rust twin;
* the benchmark baseline: :class:`NumpyTwin` is the straightforward vectorised implementation
  (fixed-step RK4 over all pins at once, valve events rounded to the sub-step) that the Rust
  twin's throughput is compared with.

The equations are the twin's (``crates/clay-twin/src/model.rs``), written again from the model
description, not translated from the Rust code paths.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, fields
from typing import Any, TypeAlias, cast

import numpy as np
import numpy.typing as npt
from scipy.integrate import solve_ivp

#: A value of one pin, or an array of them over pins.
_Values: TypeAlias = float | npt.NDArray[np.float64]


@dataclass
class PinConstants:
    """Parameters of one pin (or arrays over pins), SI units."""

    stroke: float
    mass: float
    a1: float
    a2: float
    viscous: float
    coulomb: float
    smoothing: float
    gravity: float
    c1: float
    leakage: float
    supply: float
    ret: float
    sink: float
    vapour: float
    k_supply: float
    k_sink: float
    k_top: float
    laminar: float
    tau: float
    overlap: float
    opening_delay: float
    closing_delay: float
    pwm_period: float

    @classmethod
    def from_device(cls, params: dict[str, Any], pin_model: dict[str, Any] | None = None) -> "PinConstants":
        """The nominal pin of a parsed device file; ``pin_model`` (one entry of
        ``Device.pin_models``) replaces the values that differ between pins."""
        pin, valve, fluid, supply = params["pin"], params["valve"], params["fluid"], params["supply"]
        root = np.sqrt(2.0 / fluid["density_kg_per_m3"])
        c = cls(
            stroke=pin["stroke_m"],
            mass=pin["mass_kg"],
            a1=pin["bottom_area_m2"],
            a2=pin["top_area_m2"],
            viscous=pin["viscous_damping_n_s_per_m"],
            coulomb=pin["coulomb_friction_n"],
            smoothing=pin["friction_smoothing_speed_m_per_s"],
            gravity=pin["gravity_m_per_s2"],
            c1=pin["chamber_volume_m3"] * (1 / fluid["bulk_modulus_pa"] + 1 / pin["membrane_bulk_modulus_pa"]),
            leakage=pin["leakage_m3_per_pa_s"],
            supply=supply["supply_pressure_pa"],
            ret=supply["return_pressure_pa"],
            sink=supply["sink_pressure_pa"],
            vapour=fluid["vapour_pressure_pa"],
            k_supply=valve["supply_discharge_coeff"] * valve["orifice_area_m2"] * root,
            k_sink=valve["sink_discharge_coeff"] * valve["orifice_area_m2"] * root,
            k_top=pin["top_port_discharge_coeff"] * pin["top_area_m2"] * root,
            laminar=valve["laminar_transition_pa"],
            tau=valve["spool_time_constant_s"],
            overlap=valve["spool_overlap"],
            opening_delay=valve["opening_delay_s"],
            closing_delay=valve["closing_delay_s"],
            pwm_period=1.0 / valve["pwm_frequency_hz"],
        )
        if pin_model is not None:
            c.k_supply = pin_model["k_supply"]
            c.k_sink = pin_model["k_sink"]
            c.coulomb = pin_model["coulomb"]
            c.viscous = pin_model["viscous"]
            c.leakage = pin_model["leakage"]
            c.opening_delay = pin_model["opening_delay"]
        return c

    def stacked(self, others: list["PinConstants"]) -> "PinConstants":
        """Arrays over ``[self] + others`` (for the vectorised baseline)."""
        pins = [self, *others]
        # The fields are declared as one pin's numbers; here they hold arrays over pins, which the
        # model's numpy arithmetic takes as it takes the numbers (see :func:`derivatives`).
        return PinConstants(**{f.name: np.array([getattr(p, f.name) for p in pins])  # type: ignore[arg-type]
                               for f in fields(self)})

    def rest_pressure(self) -> float:
        """Bottom pressure that holds the pin at rest without friction, Pa."""
        return (self.ret * self.a2 + self.mass * self.gravity) / self.a1


@dataclass
class LineConstants:
    """The supply line with its source valve open (the state the twin starts in): the
    regulator's pressure, the source valve's flow gain, the line's oil and the damper's air."""

    pump: float
    atmosphere: float
    oil_capacitance: float
    air_volume: float
    polytropic: float
    k_source: float
    laminar: float

    @classmethod
    def from_device(cls, params: dict[str, Any]) -> "LineConstants":
        """The line of a parsed device file."""
        line, fluid = params["supply_line"], params["fluid"]
        root = np.sqrt(2.0 / fluid["density_kg_per_m3"])
        return cls(
            pump=params["supply"]["supply_pressure_pa"],
            atmosphere=line["atmospheric_pressure_pa"],
            oil_capacitance=line["line_volume_m3"] / line["line_bulk_modulus_pa"],
            air_volume=line["damper_air_volume_m3"],
            polytropic=line["damper_polytropic_index"],
            k_source=line["source_valve_discharge_coeff"] * line["source_valve_orifice_area_m2"] * root,
            laminar=params["valve"]["laminar_transition_pa"],
        )

    def capacitance(self, p: float) -> float:
        """Compliance of the line at gauge pressure ``p``, m³/Pa (oil + polytropic air)."""
        absolute = max(p + self.atmosphere, 0.05 * self.atmosphere)
        air = self.air_volume * cast(float, (self.atmosphere / absolute) ** (1.0 / self.polytropic))
        return self.oil_capacitance + air / (self.polytropic * absolute)


def orifice(dp: _Values, laminar: float) -> _Values:
    """``sgn(dp) sqrt|dp|``, laminar below ``laminar`` Pa."""
    return dp / np.sqrt(np.sqrt(dp * dp + laminar * laminar))


def derivatives(c: PinConstants, p1: _Values, y: _Values, v: _Values, spool: _Values, direction: _Values,
                external_force: _Values = 0.0, supply: _Values | None = None
                ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Time derivatives of (p1, y, v) — eq. 4.3, 4.4–4.7, 4.11 with 4.13 and 4.34 — with the
    valve fed at ``supply`` Pa (the pin's constant supply if not given).

    Works on scalars and on numpy arrays over pins alike.
    """
    supply = c.supply if supply is None else supply
    resting = ((y <= 0) & (v <= 0)) | ((y >= c.stroke) & (v >= 0))
    v_free = np.where(resting, 0.0, v)
    q_top = c.a2 * v_free + c.leakage * (p1 - c.ret)
    p2 = c.ret + q_top * np.abs(q_top) / c.k_top**2
    area = np.clip((spool - c.overlap) / (1.0 - c.overlap), 0.0, 1.0)
    q_valve = np.where(
        direction >= 0,
        c.k_supply * area * orifice(supply - p1, c.laminar),
        -c.k_sink * area * orifice(p1 - c.sink, c.laminar),
    )
    dp1 = (q_valve - c.a1 * v_free - c.leakage * (p1 - p2)) / c.c1
    dp1 = np.where((p1 <= c.vapour) & (dp1 < 0), 0.0, dp1)
    force = (p1 * c.a1 - p2 * c.a2 - c.viscous * v_free - c.coulomb * np.tanh(v_free / c.smoothing)
             - c.mass * c.gravity - external_force)
    dv = force / c.mass
    into_stop = ((y <= 0) & (v <= 0) & (dv < 0)) | ((y >= c.stroke) & (v >= 0) & (dv > 0))
    return dp1, v_free, np.where(into_stop, 0.0, dv)


def valve_segments(duties: Iterable[float], tick: float, c: PinConstants,
                   t0: float = 0.0) -> Iterator[tuple[float, float, bool, float]]:
    """Intervals of constant valve drive for a sequence of per-tick signed duties.

    Yields ``(t_start, t_end, spool_driven, direction)``: the PWM comparator (output high while
    the phase of the 1/f carrier is below duty·period, duty read every tick), the coil's
    opening and closing delays, and the source selected by the duty's sign.
    """
    T = c.pwm_period
    eps = 1e-12

    def phase_of(t: float) -> float:
        # Within eps of a carrier period boundary counts as the boundary.
        phase = t - np.floor(t / T) * T
        return 0.0 if (phase >= T - eps or phase < eps) else phase

    high, driven, last_edge, direction = False, False, t0, 1.0
    for k, u in enumerate(duties):
        ta, tb = t0 + k * tick, t0 + (k + 1) * tick
        direction = 1.0 if u > 0 else (-1.0 if u < 0 else direction)
        d = min(abs(u), 1.0)
        level = d >= 1.0 or phase_of(ta) < d * T - eps
        if level != high:
            high, last_edge = level, ta
        t = ta
        while t < tb - eps:
            start = t - phase_of(t)
            if high:
                edge = max(start + d * T, t) if d < 1.0 else np.inf
            else:
                edge = start + T if d > 0.0 else np.inf
            switch = np.inf
            if high != driven:
                switch = last_edge + (c.opening_delay if high else c.closing_delay)
            te = max(min(tb, edge, switch), t)
            if te - t > eps:
                yield t, te, driven, direction
            t = te
            if edge <= t + eps:
                high, last_edge = not high, t
            if high != driven and last_edge + (c.opening_delay if high else c.closing_delay) <= t + eps:
                driven = high


def simulate_reference(c: PinConstants, duties: npt.ArrayLike, tick: float, y0: float, rtol: float = 1e-10,
                       line: LineConstants | None = None) -> dict[str, npt.NDArray[np.float64]]:
    """Integrate one free pin from rest at ``y0`` under per-tick ``duties`` with Radau; with
    ``line``, the pin draws from that supply line (its pressure a fourth state, from the
    regulator's) instead of a constant supply.

    Returns a dict of arrays sampled at the end of every tick: ``height_m``,
    ``velocity_m_per_s``, ``p1_pa``, ``spool_opening`` and, with a line, ``line_pressure_pa``.
    """
    duties = np.asarray(duties, dtype=float)
    state = np.array([c.rest_pressure(), y0, 0.0, line.pump if line else c.supply])
    spool = 0.0
    keys = ("height_m", "velocity_m_per_s", "p1_pa", "spool_opening", "line_pressure_pa")
    out = {k: np.empty(len(duties)) for k in keys}
    atol = np.array([1e-3, 1e-12, 1e-10, 1e-3])
    tick_ends = (np.arange(len(duties)) + 1) * tick
    next_tick = 0
    for ta, tb, driven, direction in valve_segments(duties, tick, c):
        target = 1.0 if driven else 0.0
        x0 = spool

        def spool_at(t: float, ta: float = ta, x0: float = x0, target: float = target) -> float:
            return cast(float, target + (x0 - target) * np.exp(-(t - ta) / c.tau))

        def rhs(t: float, s: npt.NDArray[np.float64], spool_at: Callable[[float], float] = spool_at,
                direction: float = direction) -> npt.NDArray[np.float64]:
            x = spool_at(t)
            dp1, dy, dv = derivatives(c, s[0], s[1], s[2], x, direction, supply=s[3])
            if line is None:
                return np.array([dp1, dy, dv, 0.0], dtype=float)
            area = np.clip((x - c.overlap) / (1.0 - c.overlap), 0.0, 1.0)
            drawn = c.k_supply * area * orifice(s[3] - s[0], c.laminar) if direction >= 0 else 0.0
            fed = line.k_source * orifice(line.pump - s[3], line.laminar)
            return np.array([dp1, dy, dv, (fed - drawn) / line.capacitance(s[3])], dtype=float)

        sol = solve_ivp(rhs, (ta, tb), state, method="Radau", rtol=rtol, atol=atol)
        state = sol.y[:, -1]
        spool = spool_at(tb)
        while next_tick < len(tick_ends) and abs(tick_ends[next_tick] - tb) < 1e-12:
            (out["p1_pa"][next_tick], out["height_m"][next_tick], out["velocity_m_per_s"][next_tick],
             out["line_pressure_pa"][next_tick]) = state
            out["spool_opening"][next_tick] = spool
            next_tick += 1
    return out


class NumpyTwin:
    """Straightforward vectorised twin over many independent pins (the benchmark baseline).

    Fixed-step RK4 with ``substeps`` steps per tick; the PWM level and the coil delays are
    evaluated at the start of each sub-step, so edges are rounded to the sub-step.
    """

    def __init__(self, c: PinConstants, pins: int, tick: float, substeps: int, y0: float = 0.0):
        self.c = c
        self.tick, self.substeps = tick, substeps
        self.p1 = np.full(pins, float(np.mean(c.rest_pressure())))
        self.y = np.full(pins, y0)
        self.v = np.zeros(pins)
        self.spool = np.zeros(pins)
        self.high = np.zeros(pins, dtype=bool)
        self.driven = np.zeros(pins, dtype=bool)
        self.last_edge = np.zeros(pins)
        self.direction = np.ones(pins)
        self.time = 0.0

    def step(self, duty: npt.ArrayLike) -> None:
        """Advance one tick under signed per-pin duties."""
        c = self.c
        duty = np.asarray(duty, dtype=float)
        self.direction = np.where(duty > 0, 1.0, np.where(duty < 0, -1.0, self.direction))
        d = np.minimum(np.abs(duty), 1.0)
        h = self.tick / self.substeps
        for k in range(self.substeps):
            t = self.time + k * h
            phase = t - np.floor(t / c.pwm_period) * c.pwm_period
            level = (d >= 1.0) | (phase < d * c.pwm_period)
            changed = level != self.high
            self.last_edge = np.where(changed, t, self.last_edge)
            self.high = level
            delay = np.where(self.high, c.opening_delay, c.closing_delay)
            self.driven = np.where(t - self.last_edge >= delay, self.high, self.driven)
            target = self.driven.astype(float)
            decay = np.exp(-h / c.tau)
            s0 = self.spool
            s_mid = target + (s0 - target) * np.exp(-0.5 * h / c.tau)
            s1 = target + (s0 - target) * decay
            p1, y, v = self.p1, self.y, self.v
            k1 = derivatives(c, p1, y, v, s0, self.direction)
            k2 = derivatives(c, p1 + 0.5 * h * k1[0], y + 0.5 * h * k1[1], v + 0.5 * h * k1[2], s_mid, self.direction)
            k3 = derivatives(c, p1 + 0.5 * h * k2[0], y + 0.5 * h * k2[1], v + 0.5 * h * k2[2], s_mid, self.direction)
            k4 = derivatives(c, p1 + h * k3[0], y + h * k3[1], v + h * k3[2], s1, self.direction)
            p1 = p1 + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            y = y + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            v = v + h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
            bottom, top = y <= 0, y >= c.stroke
            v = np.where(bottom, np.maximum(v, 0), np.where(top, np.minimum(v, 0), v))
            self.y = np.clip(y, 0, c.stroke)
            self.v, self.p1, self.spool = v, np.maximum(p1, c.vapour), s1
        self.time += self.tick
