"""Linear models of one pin (thesis 4.3): parameter sets and linearisation.

States of the 3rd-order model (eq. 4.33): ``[ẏ, p1, p2]``; inputs ``[x_v, F_d]`` (spool
position, lumped disturbance force, positive down); output ``ẏ``. The reduced model (eq. 4.35)
drops ``p2`` (top chamber quasi-static, eq. 4.34) and moves ``A2·p2`` into ``F_d``. With
``valve=True`` the valve state of eq. 4.10/4.32 is appended and the input is the command ``u``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import control
import numpy as np

from .._devices import load_device


@dataclass(frozen=True)
class ParameterSet:
    """Parameters of the linear pin model, SI units."""

    name: str
    mass_kg: float
    area1_m2: float
    area2_m2: float
    damping_n_s_per_m: float
    capacitance1_m3_per_pa: float
    capacitance2_m3_per_pa: float
    leakage1_m3_per_pa_s: float
    leakage2_m3_per_pa_s: float
    #: Flow sensitivity of the valve, ∂q1/∂x_v (eq. 4.15).
    kf1: float
    #: Pressure sensitivity of the valve, −∂q1/∂p1 (eq. 4.15).
    kp1: float
    #: Constant flow term of the top port (eq. 4.16).
    kf2: float
    #: Pressure sensitivity of the top port (eq. 4.16).
    kp2: float
    valve_time_constant_s: float
    valve_gain: float
    supply_pa: float
    return_pa: float

    def with_values(self, **values: float) -> "ParameterSet":
        """A copy with some values replaced."""
        # mypy checks **values against every field, ``name`` (a str) too; the values replaced are numbers.
        return replace(self, **values)  # type: ignore[arg-type]


def thesis_table_4_2(fitted: bool = True) -> ParameterSet:
    """Table 4.2 as printed: the initial values, or the values fitted to the device
    (``fitted=True``: K_f and K_p changed). The capacitance is the stiff-oil one of eq. 4.14
    (4.3e-15 m³/Pa) on both sides; the valve gain is Table 4.2's 0.00012 (per volt)."""
    return ParameterSet(
        name="thesis Table 4.2 " + ("fitted" if fitted else "initial"),
        mass_kg=0.01445, area1_m2=8.143e-6, area2_m2=6.88e-6, damping_n_s_per_m=27.0,
        capacitance1_m3_per_pa=4.3e-15, capacitance2_m3_per_pa=4.3e-15,
        leakage1_m3_per_pa_s=3.7e-12, leakage2_m3_per_pa_s=3.7e-12,
        kf1=0.001064 if fitted else 0.003446, kp1=9.7248e-11 if fitted else 2.295e-11,
        kf2=-0.00233 if fitted else 3.45e-5, kp2=4.6135e-9 if fitted else 5.0e-10,
        valve_time_constant_s=5e-3, valve_gain=0.00012, supply_pa=172.4e3, return_pa=68.9e3,
    )


def device_parameters(device: str = "gt-5x5", speed_m_per_s: float = 0.05,
                      pin_model: dict[str, Any] | None = None) -> ParameterSet:
    """The calibrated twin's pin as a linear parameter set, linearised (eq. 4.17–4.20) about
    steady upward motion at ``speed_m_per_s`` with the valve's average opening that gives it.
    ``pin_model`` (an entry of ``Device.pin_models``) selects a pin's own values."""
    p = load_device(device)
    pin, valve, fluid, supply = p["pin"], p["valve"], p["fluid"], p["supply"]
    root = np.sqrt(2.0 / fluid["density_kg_per_m3"])
    k_supply = valve["supply_discharge_coeff"] * valve["orifice_area_m2"] * root
    coulomb, viscous, leakage = pin["coulomb_friction_n"], pin["viscous_damping_n_s_per_m"], pin["leakage_m3_per_pa_s"]
    if pin_model is not None:
        k_supply, coulomb, viscous, leakage = (pin_model["k_supply"], pin_model["coulomb"], pin_model["viscous"],
                                               pin_model["leakage"])
    a1, a2, m = pin["bottom_area_m2"], pin["top_area_m2"], pin["mass_kg"]
    ps, pr = supply["supply_pressure_pa"], supply["return_pressure_pa"]
    k_top = pin["top_port_discharge_coeff"] * a2 * root
    # Operating point: force balance and flow balance of steady motion.
    q_top = a2 * speed_m_per_s
    p2 = pr + q_top * abs(q_top) / k_top**2
    p1 = (p2 * a2 + m * pin["gravity_m_per_s2"] + coulomb + viscous * speed_m_per_s) / a1
    dp = ps - p1
    q1 = a1 * speed_m_per_s + leakage * (p1 - p2)
    x_v = q1 / (k_supply * np.sqrt(dp))
    laminar = valve["laminar_transition_pa"]
    dp2 = max(abs(p2 - pr), laminar)
    linear = ParameterSet(
        name=f"{p['device']['name']} calibrated, linearised at {speed_m_per_s * 1e3:.0f} mm/s up",
        mass_kg=m, area1_m2=a1, area2_m2=a2, damping_n_s_per_m=viscous,
        capacitance1_m3_per_pa=pin["chamber_volume_m3"] * (1 / fluid["bulk_modulus_pa"] + 1 / pin["membrane_bulk_modulus_pa"]),
        capacitance2_m3_per_pa=pin["chamber_volume_m3"] / fluid["bulk_modulus_pa"],
        leakage1_m3_per_pa_s=leakage, leakage2_m3_per_pa_s=leakage,
        kf1=k_supply * np.sqrt(dp),                  # eq. 4.17
        kp1=k_supply * x_v / (2 * np.sqrt(dp)),      # eq. 4.19
        kf2=k_top * np.sqrt(dp2),                    # eq. 4.18
        kp2=k_top / (2 * np.sqrt(dp2)),              # eq. 4.20
        valve_time_constant_s=valve["spool_time_constant_s"], valve_gain=1.0,
        supply_pa=ps, return_pa=pr,
    )
    # Input u is the duty past the dead band, u' = (|u| − offset)/(1 − offset) (see
    # identify.simulate_velocity): choose the valve gain so that the model's DC gain is the
    # pin's identified velocity–duty line.
    ff = p.get("feedforward")
    index = 0 if pin_model is None else pin_model.get("index", 0)
    slope, offset = (ff["up_slope_s_per_m"][index], ff["up_offset"][index]) if ff else (4.22, 0.1793)
    dc = float(np.real(control.dcgain(linearize(linear)[0, 0])))
    return linear.with_values(valve_gain=(1 - offset) / (slope * dc))


def dead_band(device: str = "gt-5x5", pin: int = 0) -> float:
    """The duty offset of a pin's identified velocity–duty line (the dead band the linear model
    puts in front of its valve), fraction."""
    ff = load_device(device).get("feedforward")
    return ff["up_offset"][pin] if ff else 0.1793


def linearize(params: ParameterSet, operating_point: dict[str, float] | None = None, direction: str = "extend",
              order: int = 3, valve: bool = False) -> control.StateSpace:
    """State-space model of eq. 4.33 (``order=3``) or eq. 4.35 (``order=2``).

    ``operating_point`` may override the sensitivities (``kf1``, ``kp1``, ``kf2``, ``kp2``) at
    which the flows are linearised; ``direction`` is ``"extend"`` or ``"retract"`` (the sign of
    the motion in eq. 4.30–4.31: retraction flips the valve and top-port terms). With
    ``valve=True`` the first-order valve (eq. 4.32) is appended and the input is ``u``.
    """
    if direction not in ("extend", "retract"):
        raise ValueError(f"direction must be 'extend' or 'retract', got {direction!r}")
    if order not in (2, 3):
        raise ValueError(f"order must be 3 (eq. 4.33) or 2 (eq. 4.35), got {order!r}")
    if operating_point:
        unknown = set(operating_point) - {"kf1", "kp1", "kf2", "kp2"}
        if unknown:
            raise ValueError(f"operating_point takes kf1, kp1, kf2, kp2; got {sorted(unknown)}")
        params = params.with_values(**operating_point)
    sign = 1.0 if direction == "extend" else -1.0
    p = params
    m, c1, c2 = p.mass_kg, p.capacitance1_m3_per_pa, p.capacitance2_m3_per_pa
    if order == 3:
        A = np.array([
            [-p.damping_n_s_per_m / m, p.area1_m2 / m, -p.area2_m2 / m],
            [-p.area1_m2 / c1, -(p.kp1 + p.leakage1_m3_per_pa_s) / c1, 0.0],
            [p.area2_m2 / c2, 0.0, -(p.kp2 + p.leakage2_m3_per_pa_s) / c2],
        ])
        B = np.array([[0.0, -1.0 / m], [sign * p.kf1 / c1, 0.0], [0.0, 0.0]])
        names = ["velocity", "p1", "p2"]
    else:
        A = np.array([
            [-p.damping_n_s_per_m / m, p.area1_m2 / m],
            [-p.area1_m2 / c1, -(p.kp1 + p.leakage1_m3_per_pa_s) / c1],
        ])
        B = np.array([[0.0, -1.0 / m], [sign * p.kf1 / c1, 0.0]])
        names = ["velocity", "p1"]
    C = np.zeros((1, A.shape[0]))
    C[0, 0] = 1.0
    inputs = ["x_v", "F_d"]
    if valve:
        n = A.shape[0]
        tau = p.valve_time_constant_s
        A = np.block([[A, B[:, :1]], [np.zeros((1, n)), np.array([[-1.0 / tau]])]])
        B = np.vstack([np.hstack([np.zeros((n, 1)), B[:, 1:]]), [[p.valve_gain / tau, 0.0]]])
        C = np.hstack([C, [[0.0]]])
        names = names + ["x_v"]
        inputs = ["u", "F_d"]
    return control.ss(A, B, C, np.zeros((1, 2)), states=names, inputs=inputs, outputs=["velocity"],
                      name=p.name.replace(".", "_"))
