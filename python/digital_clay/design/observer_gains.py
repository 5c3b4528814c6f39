"""``dclay design observers``: design the loop's force observers for a device and write them
into its device file.

The model is the calibrated pin linearised about free upward motion at 50 mm/s
(:func:`~digital_clay.design.models.device_parameters`), reduced to 2nd order (eq. 4.35: the
twin's top chamber is quasi-static). The PIO's error-dynamics poles are placed at
:data:`PIO_POLES` and discretised (``place_discrete``); the DOB uses a 4th-order Butterworth Q at
:data:`DOB_CUTOFF_HZ`, as the thesis. Inputs are spool-equivalent duties (see
``clay_core::observers``), so Γ carries the model's valve gain.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .device_file import toml_array, write_block
from .models import device_parameters, linearize
from .observers import dob, pio

#: Continuous poles of the PIO's error dynamics, s⁻¹: near the pin's 91 rad/s resonance; faster
#: poles pass the velocity estimate's noise (tuned on the twin, see `dclay reproduce ch5`).
PIO_POLES = (-150.0, -100.0, -60.0)
#: Cut-off of the DOB's Q filter, Hz. The thesis' 30 Hz passes the 0.25 mm quantisation of the
#: twin's sensor as ±0.6 N in free motion; 10 Hz keeps it near 0.04 N.
DOB_CUTOFF_HZ = 10.0
#: Below this speed a pin counts as at rest for the validity flag, m/s.
MIN_SPEED = 3e-3
#: Significant digits written for each value.
DIGITS = 12


def design(device: str = "gt-5x5", dt: float = 1e-3) -> dict[str, Any]:
    """The observer designs of a device, as the device file's ``[observers]`` values."""
    params = device_parameters(device)
    sys = linearize(params, order=2)
    p = pio(sys, PIO_POLES, dt=dt)
    d = dob(params, cutoff_hz=DOB_CUTOFF_HZ, dt=dt, valve_input_scale=1.0)
    return {
        "source": f"{params.name}; PIO poles {list(PIO_POLES)} s^-1 placed on the ZOH model at {dt * 1e3:g} ms; "
                  f"DOB Q Butterworth 4th order {DOB_CUTOFF_HZ:g} Hz",
        "dt_s": dt,
        "pio_phi": p.Phi,
        "pio_gamma": p.Gamma.ravel() * params.valve_gain,
        "pio_f": p.F.ravel(),
        "pio_l1": p.L1z.ravel(),
        "pio_l2": float(p.L2z.item()),
        "dob_valve_num": d.valve[0], "dob_valve_den": d.valve[1],
        "dob_q_num": d.q_discrete[0], "dob_q_den": d.q_discrete[1],
        "dob_inverse_num": d.q_inverse_plant[0], "dob_inverse_den": d.q_inverse_plant[1],
        "dob_delay": int(d.delay),
        "dob_force_per_input": d.force_per_input,
        "valid_min_speed_m_per_s": MIN_SPEED,
    }


def block(values: dict[str, Any]) -> str:
    """The TOML text of the ``[observers]`` table."""
    lines = ["[observers]", f'source = "{values["source"]}"']
    for key, value in values.items():
        if key == "source":
            continue
        # Filter coefficients need more digits than measured values: IIR poles sit near 1.
        lines.append(f"{key} = {value}" if isinstance(value, int) else f"{key} = {toml_array(value, DIGITS)}")
    return "\n".join(lines)


def run(device: str = "gt-5x5", seed: int = 0) -> Path:
    """Design and write; returns the device file's path (``seed`` is unused: no simulation)."""
    return write_block("observers", block(design(device)), device)
