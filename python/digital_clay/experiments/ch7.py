"""Thesis chapter 7 on the twin: the haptic modes, the materials, their stability and their
honesty under model error.

Every press is a *hand* (``Device.set_environment(..., "hand")``): the hand pushes a 20 g
fingertip through its pad (1000 N/m, 1.5 N·s/m) with a force profile, as a person presses;
"true force" is the pad's force on the pin, which no controller sees. What the controllers see
is the force estimate (the EKF) and the sensors.

* **admittance** (7.2.1, Fig. 7.1–7.3): 15 and 60 N/m (the thesis' 0.015 and 0.06 N/mm), ours
  (the virtual body integrated every tick) and the thesis' scheme (a velocity phase held for a
  tenth of Displace/VDesired while its loop slept, emulated); rendered stiffness and the force
  ripple felt by the finger;
* **impedance** (7.2.2, Fig. 7.4–7.7): the line pressure swept with a pin held (its height does
  not move), 30 N/m pressed slowly and quickly, with the thesis' pressure law and ours;
* **shaping** (7.2.3, Fig. 7.9): a single pin moulded, then the 5×5 moulded by several
  fingers, read back with ``dev.shape()`` and saved as STL;
* **materials**: force against depth for each material;
* **Z-width**: stiffness × damping grid for admittance and impedance, with and without the
  passivity controller (stable = after the press settles, the pin moves less than one sensor
  count, 0.25 mm, peak to peak);
* **model error**: the twin's friction, membrane compliance, valve orifice coefficients and
  leakage off by ±30 % from what the controllers are given; the force estimate's error and
  each mode's rendered-stiffness error.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .. import shapes
from ..device import Device
from .common import (PSI, linear_fit, markdown_table, min_median_max, out_dir, progress, save_figure, spread,
                     write_metrics)

#: The display height of the single-pin experiments, m (mid-stroke: room to press).
REST_M = 0.030
#: One sensor count, m: the stability threshold.
COUNT_M = 0.25e-3
#: Model errors applied to the twin only (dotted device-file keys that move together).
MODEL_ERRORS = {
    "friction": ("pin.coulomb_friction_n",),
    "membrane compliance": ("pin.membrane_bulk_modulus_pa", "adapter.sealed_bulk_modulus_pa"),
    "orifice coefficients": ("valve.supply_discharge_coeff", "valve.sink_discharge_coeff"),
    "leakage": ("pin.leakage_m3_per_pa_s",),
}
Z_STIFFNESS = (30.0, 100.0, 300.0, 1000.0)
Z_DAMPING = (0.0, 1.0, 3.0)


#: The admittance mode's default virtual mass, kg.
BODY_MASS_KG = 0.05


def holding_force(params: dict) -> float:
    """The net upward force on a pin at the holding pressure, N: what impedance renders at zero
    depth (the holding pressure on the piston less the return pressure on the annulus and the
    weight)."""
    pin, supply = params["pin"], params["supply"]
    return float(params["supply_line"]["holding_pressure_pa"] * pin["bottom_area_m2"]
                 - supply["return_pressure_pa"] * pin["top_area_m2"] - pin["mass_kg"] * pin["gravity_m_per_s2"])


def critical_damping(k: float, mass: float = BODY_MASS_KG) -> float:
    """The damping that makes a body of ``mass`` on a spring ``k`` critically damped, N·s/m."""
    return float(2 * np.sqrt(k * mass))


def _device(rows=1, cols=1, seed=0, twin_overrides=None, height=REST_M) -> Device:
    dev = Device.simulated(rows=rows, cols=cols, seed=seed, twin_overrides=twin_overrides)
    dev.display(np.full((rows, cols), height))
    dev.run(0.2)
    return dev


def press_profile(peak_n: float, ramp_s: float = 1.5, hold_s: float = 1.5, lift_n: float = -0.5):
    """A hand's force: up to ``peak_n`` over ``ramp_s``, held, back down over ``ramp_s``, then
    lifted."""
    t = [0.0, ramp_s, ramp_s + hold_s, 2 * ramp_s + hold_s, 2 * ramp_s + hold_s + 0.2, 2 * ramp_s + hold_s + 1.5]
    f = [0.0, peak_n, peak_n, 0.0, lift_n, lift_n]
    return t, f


def _press(dev: Device, pin, force, seconds: float) -> dict:
    dev.clear_recording()
    dev.set_environment(pin, "hand", force=force)
    dev.run(seconds)
    rec = dev.recording()
    i = pin[1] * dev.cols + pin[0]
    return {"t": rec["time_s"] - rec["time_s"][0], "y": rec["true_height_m"][:, i],
            "f": rec["contact_force_n"][:, i], "ekf": rec["force_estimate_ekf_n"][:, i],
            "valid": rec["force_valid_ekf"][:, i], "hot": rec["hot_area"][:, i],
            "p": rec["true_line_pressure_pa"], "request": rec["supply_target_pa"],
            "heights": rec["true_height_m"], "forces": rec["contact_force_n"]}


def stiffness_fit(trace: dict, rest: float = REST_M, min_depth: float | None = None, settle_s: float = 0.2,
                  offset_n: float = 0.0) -> dict:
    """The rendered stiffness of a press, N/m: the least-squares slope (with its offset, N) of
    the true force against the depth below the shape while the pin is rendered (in the hot
    area, after its first ``settle_s``) and deeper than ``min_depth`` — loading and unloading
    together, so the friction's hysteresis and the rendering's lag both weigh in; and the
    secant ``(F − offset_n)/x`` over the held part of the press (the 40 % of rendered samples
    with the largest force), the stiffness felt at the deepest, quasi-static point."""
    depth = rest - trace["y"]
    hot = trace["hot"] > 0.5
    if not hot.any():
        return {"stiffness_n_per_m": float("nan"), "offset_n": float("nan"), "r2": float("nan"),
                "secant_n_per_m": float("nan")}
    first = int(np.argmax(hot)) + int(settle_s / 1e-3)
    if min_depth is None:  # 1 mm, or less for a stiff rendering that never goes that deep
        min_depth = min(1e-3, 0.3 * float(np.max(depth[hot])))
    sel = hot & (depth > min_depth) & (np.arange(len(depth)) >= first)
    if sel.sum() < 50:
        return {"stiffness_n_per_m": float("nan"), "offset_n": float("nan"), "r2": float("nan"),
                "secant_n_per_m": float("nan")}
    k, f0, r2 = linear_fit(depth[sel], trace["f"][sel])
    held = sel & (trace["f"] >= np.quantile(trace["f"][sel], 0.6))
    return {"stiffness_n_per_m": k, "offset_n": f0, "r2": r2,
            "secant_n_per_m": float((np.mean(trace["f"][held]) - offset_n) / np.mean(depth[held]))}


def force_ripple(trace: dict, window_s: float = 0.1, settle_s: float = 0.3, dt: float = 1e-3) -> float:
    """RMS of the true finger force about its 0.1 s moving average while the pin is rendered,
    from ``settle_s`` after the touch was taken (the fall from the sealed pin onto the
    rendering is a transient, not a ripple), N: the jerks the finger feels (Fig. 7.3)."""
    n = int(window_s / dt)
    f = trace["f"]
    smooth = np.convolve(f, np.ones(n) / n, mode="same")
    sel = trace["hot"] > 0.5
    if sel.any():
        sel[: int(np.argmax(sel)) + int(settle_s / dt)] = False
    sel[-n:] = False
    return float(np.sqrt(np.mean((f - smooth)[sel] ** 2))) if sel.any() else float("nan")


# --- admittance ------------------------------------------------------------------------------

def admittance(k: float, thesis_scheme: bool, seed: int = 0, twin_overrides=None, peak_n: float | None = None) -> dict:
    """One press on a pin rendering a spring of ``k`` N/m by admittance."""
    dev = _device(seed=seed, twin_overrides=twin_overrides)
    dev.set_material("elastic", stiffness=k, damping=critical_damping(k))
    dev.set_mode("admittance", thesis_scheme=thesis_scheme)
    peak = peak_n if peak_n is not None else min(0.6, 0.6 * k * REST_M)
    trace = _press(dev, (0, 0), press_profile(peak), 6.5)
    return {**stiffness_fit(trace), "ripple_n": force_ripple(trace), "peak_n": peak, "trace": trace}


# --- impedance -------------------------------------------------------------------------------

def impedance(k: float, ramp_s: float, law: str = "default", seed: int = 0, twin_overrides=None,
              damping: float = 0.0, passivity: bool = False, peak_n: float = 0.5, filter_hz: float = 20.0) -> dict:
    """One press on a pin rendering ``k`` N/m through the supply pressure."""
    dev = _device(seed=seed, twin_overrides=twin_overrides)
    dev.set_mode("impedance", stiffness=k, damping=damping, thesis_law=(law == "thesis"), passivity=passivity,
                 filter_hz=filter_hz)
    trace = _press(dev, (0, 0), press_profile(peak_n, ramp_s=ramp_s), 2 * ramp_s + 3.2)
    fit = stiffness_fit(trace, offset_n=holding_force(dev.params))
    contact = trace["hot"] > 0.5
    err = (trace["p"] - trace["request"])[contact & np.isfinite(trace["request"])]
    return {**fit, "pressure_rms_error_pa": float(np.sqrt(np.mean(err**2))) if err.size else float("nan"),
            "ripple_n": force_ripple(trace), "trace": trace}


def pressure_sweep_holds_the_pin(seed: int = 0) -> dict:
    """Fig. 7.4: the line swept 12–23 psi at 0.5 Hz while a displayed pin holds 20 mm."""
    dev = _device(seed=seed, height=0.020)
    t = np.linspace(0, 4, 201)
    dev.clear_recording()
    dev.set_supply_pressure((t, (17.5 + 5.5 * np.sin(2 * np.pi * 0.5 * t)) * PSI))
    dev.run(4.0)
    rec = dev.recording()
    return {"height_ptp_m": float(np.ptp(rec["true_height_m"][:, 0])),
            "pressure_ptp_psi": float(np.ptp(rec["true_line_pressure_pa"][500:]) / PSI),
            "t": rec["time_s"] - rec["time_s"][0], "y": rec["true_height_m"][:, 0],
            "p": rec["true_line_pressure_pa"]}


def several_fingers(seed: int = 0) -> dict:
    """Two fingers on one column of a 3×1 (rows 0 and 2), each on its own row valve:

    * impedance at 60 N/m: the deeper pin gets the line's pressure, the other is rendered by
      admittance at the same stiffness (the line is one for every row);
    * admittance with two materials: 40 N/m on the top pin, 150 N/m on the bottom one.

    Returns each finger's held rendered stiffness."""
    out = {}
    for label in ("impedance 60 N/m", "admittance 40 / 150 N/m"):
        dev = _device(rows=3, cols=1, seed=seed)
        if label.startswith("impedance"):
            dev.set_mode("impedance", stiffness=60.0)
            wanted = (60.0, 60.0)
        else:
            dev.set_material("elastic", region=(0, 0, 1, 1), stiffness=40.0, damping=critical_damping(40.0))
            dev.set_material("elastic", region=(0, 2, 1, 1), stiffness=150.0, damping=critical_damping(150.0))
            dev.set_mode("admittance")
            wanted = (40.0, 150.0)
        dev.clear_recording()
        dev.set_environment((0, 0), "hand", force=press_profile(0.5))
        dev.set_environment((0, 2), "hand", force=press_profile(0.4))
        dev.run(6.5)
        rec = dev.recording()
        fingers = []
        for pin, k in zip((0, 2), wanted):
            trace = {"y": rec["true_height_m"][:, pin], "f": rec["contact_force_n"][:, pin],
                     "hot": rec["hot_area"][:, pin]}
            offset = holding_force(dev.params) if label.startswith("impedance") and pin == 0 else 0.0
            fit = stiffness_fit(trace, offset_n=offset)
            fingers.append({"pin_row": pin, "wanted_n_per_m": k, "held_n_per_m": fit["secant_n_per_m"],
                            "error_pct": (fit["secant_n_per_m"] / k - 1) * 100})
        out[label] = fingers
    return out


# --- shaping ---------------------------------------------------------------------------------

#: A moulding touch: a quick firm push frees the pin, a lighter held push places it.
def mould_profile(hold_n: float, hold_s: float = 2.5):
    return [0.0, 0.2, 0.45, 0.6, 0.6 + hold_s, 0.8 + hold_s, 2.5 + hold_s], [0.0, 0.4, 0.4, hold_n, hold_n, -0.5, -0.5]


def shaping_single(seed: int = 0) -> dict:
    """Fig. 7.9: a pin pushed, held still, let go, then freed again."""
    dev = _device(seed=seed, height=0.020)
    dev.set_mode("shaping")
    first = _press(dev, (0, 0), mould_profile(0.25), 5.5)
    kept = float(dev.shape()[0, 0])
    return {"moulded_height_m": kept, "trace": first}


def moulding(folder, seed: int = 0) -> dict:
    """The 5×5 moulded by hand into a cross: three fingers on the middle column at once (one
    column's pins each have their own row valve), then one finger on each side (other columns
    take their turn), read back with ``dev.shape()`` and saved as STL."""
    dev = _device(rows=5, cols=5, seed=seed, height=0.020)
    dev.set_mode("shaping")
    touches = [{(2, 1): 0.18, (2, 2): 0.30, (2, 3): 0.18}, {(1, 2): 0.18}, {(3, 2): 0.18}]
    plan = {}
    for touch in touches:
        for pin, hold in touch.items():
            dev.set_environment(pin, "hand", force=mould_profile(hold))
        dev.run(5.5)
        for pin in touch:
            dev.set_environment(pin, "free")
        dev.run(0.5)
        plan.update(touch)
    surface = dev.shape()
    stl = folder / "moulded.stl"
    shapes.to_stl(surface, dev.params["device"]["pin_pitch_m"], stl)
    untouched = [surface[y, x] for y in range(5) for x in range(5) if (x, y) not in plan]
    return {"surface_m": surface, "stl": stl.name,
            "dent_depth_m": {f"{x},{y}": float(0.020 - surface[y, x]) for (x, y) in plan},
            "untouched_max_change_m": float(np.max(np.abs(np.array(untouched) - 0.020)))}


# --- materials -------------------------------------------------------------------------------

#: The materials of the gallery, each at the catalog's defaults.
GALLERY = ("elastic", "viscous", "plastic", "clay", "creep", "buckling")
#: The gallery's press, N.
GALLERY_PUSH_N = 0.4


def material(name: str, seed: int = 0, coupling: float = 0.0) -> dict:
    """A press on the middle pin of a 3-pin column in admittance with ``name`` at its defaults
    (the neighbours above and below have their own row valves, so they can be rendered in the
    same column): force against depth, what it kept, what the neighbours did."""
    dev = _device(rows=3, cols=1, seed=seed)
    dev.set_material(name, **({"coupling": coupling} if coupling else {}))
    dev.set_mode("admittance")
    trace = _press(dev, (0, 1), press_profile(GALLERY_PUSH_N, ramp_s=1.5, hold_s=1.5), 7.5)
    surface = dev.shape()[:, 0]
    return {"permanent_set_m": float(REST_M - surface[1]),
            "neighbours_change_m": float(np.mean([surface[0], surface[2]]) - REST_M),
            "neighbour_peak_dent_m": float(REST_M - np.min(trace["heights"][:, 0])),
            "max_depth_m": float(REST_M - trace["y"].min()), "trace": trace}


# --- Z-width ---------------------------------------------------------------------------------

def stable_press(mode: str, k: float, b: float, passivity: bool, seed: int = 0) -> dict:
    """A press held long enough to settle: stable if the pin's height then moves less than one
    count peak to peak. The push is what the mode can carry at 60 % of its stroke."""
    dev = _device(seed=seed)
    if mode == "admittance":
        dev.set_material("elastic", stiffness=k, damping=b)
        dev.set_mode("admittance", passivity=passivity)
        peak = min(0.6, 0.6 * k * 0.02)
    else:
        dev.set_mode("impedance", stiffness=k, damping=b, passivity=passivity)
        peak = 0.4
    t, f = [0.0, 0.5, 3.0], [0.0, peak, peak]
    trace = _press(dev, (0, 0), (t, f), 3.0)
    tail = trace["t"] >= 2.0
    y = trace["y"][tail]
    detrended = y - np.polyval(np.polyfit(trace["t"][tail], y, 1), trace["t"][tail])
    ptp = float(np.ptp(detrended))
    depth = REST_M - float(np.mean(y))
    force = float(np.mean(trace["f"][tail]))
    rendered = k * depth + (0.0 if mode == "admittance" else holding_force(dev.params))
    return {"stable": bool(ptp <= COUNT_M), "ptp_m": ptp, "depth_m": depth, "force_n": force,
            "force_error_pct": float(abs(force - rendered) / force * 100)}


def z_width(seed: int = 0, show_progress: bool = True) -> dict:
    out = {}
    bar = progress(2 * 2 * len(Z_STIFFNESS) * len(Z_DAMPING), "ch7 Z-width", show_progress)
    for mode in ("admittance", "impedance"):
        for passivity in (False, True):
            grid = []
            for k in Z_STIFFNESS:
                row = []
                for b in Z_DAMPING:
                    row.append(stable_press(mode, k, b, passivity, seed))
                    bar.update()
                grid.append(row)
            out[f"{mode}{' + passivity' if passivity else ''}"] = grid
    bar.close()
    return out


# --- model error -----------------------------------------------------------------------------

def force_estimate_error(twin_overrides=None, seed: int = 0) -> dict:
    """The EKF's error, N RMS over the contact, on a 0.5 N press of a pin sealed at rest (its
    column closed, its valve closed: what the hot-area processor must see a touch by) and of a
    pin moving under admittance."""
    out = {}
    for label in ("sealed", "moving"):
        dev = _device(seed=seed, twin_overrides=twin_overrides)
        if label == "sealed":
            dev.open_loop([0.0], column_open=[False])
        else:
            dev.set_mode("admittance")
        trace = _press(dev, (0, 0), press_profile(0.5), 6.5)
        sel = (trace["f"] > 0.05) & (trace["valid"] > 0.5)
        err = trace["ekf"][sel] - trace["f"][sel]
        out[label] = float(np.sqrt(np.mean(err**2))) if err.size else float("nan")
    return out


def model_error(seed: int = 0, show_progress: bool = True) -> list[dict]:
    rows = []
    cases = [("nominal", None)] + [(f"{name} {sign:+.0%}", {k: sign for k in keys})
                                   for name, keys in MODEL_ERRORS.items() for sign in (-0.3, 0.3)]
    bar = progress(len(cases), "ch7 model error", show_progress)
    base = Device.simulated().params
    for label, scale in cases:
        overrides = None
        if scale:
            overrides = {}
            for key, s in scale.items():
                section, name = key.split(".")
                overrides[key] = base[section][name] * (1 + s)
        fe = force_estimate_error(overrides, seed)
        adm = admittance(60.0, False, seed, overrides)
        imp = impedance(30.0, 1.5, "default", seed, overrides)
        rows.append({"case": label, "force_rms_sealed_n": fe["sealed"], "force_rms_moving_n": fe["moving"],
                     "admittance_k_error_pct": (adm["secant_n_per_m"] / 60.0 - 1) * 100,
                     "impedance_k_error_pct": (imp["secant_n_per_m"] / 30.0 - 1) * 100})
        bar.update()
    bar.close()
    return rows


# --- plots and report ------------------------------------------------------------------------

#: An off-model unit for the rigid figures: another spread, friction and leak 30 % more and
#: flows 20 % less than the controllers' device file says.
RIGID_OFF_MODEL = {"spread.seed": 99, "pin.coulomb_friction_n": 0.065, "pin.leakage_m3_per_pa_s": 3.9e-15,
                   "valve.supply_discharge_coeff": 0.14, "valve.sink_discharge_coeff": 0.165}
#: Units off the controllers' model for the light-touch figures (besides
#: :data:`RIGID_OFF_MODEL`): other spreads, the sealed adapter, friction, leak, membrane and
#: flows off by up to ±30 %.
LIGHT_OFF_MODELS = {
    "spread 7, adapter +30 %, friction −30 %": {"spread.seed": 7, "adapter.sealed_bulk_modulus_pa": 3.9e7,
                                                "pin.coulomb_friction_n": 0.035},
    "spread 11, adapter −30 %, friction and leak +30 %": {"spread.seed": 11, "adapter.sealed_bulk_modulus_pa": 2.1e7,
                                                          "pin.coulomb_friction_n": 0.065,
                                                          "pin.leakage_m3_per_pa_s": 3.9e-15},
    "spread 23, membrane and flows −30 %": {"spread.seed": 23, "pin.membrane_bulk_modulus_pa": 4.9e6,
                                            "valve.supply_discharge_coeff": 0.1225,
                                            "valve.sink_discharge_coeff": 0.1442},
}
#: The rigid figures' press: a hand's push ramped to this over :data:`RIGID_RAMP_S`, N.
RIGID_PEAK_N = 1.5
RIGID_RAMP_S = 3.0
#: A pin this far below its shape has given way, m.
RIGID_GIVEN_WAY_M = 2e-3


def rigid_every_pin(seed: int = 0, twin_overrides=None) -> dict:
    """The rigid mode on every pin of a 5×5 plane at 30 mm: each pin pressed by a hand whose
    push ramps to :data:`RIGID_PEAK_N` over :data:`RIGID_RAMP_S` (slowly, so the hold keeps up),
    then let go for 2 s. Returns, over the pins (min, median, max): the push at which the pin
    gave way (first :data:`RIGID_GIVEN_WAY_M` below its shape), N, and its ratio to what the
    mode states it resists (:func:`digital_clay.haptics.resistance`); the depth at half that
    push, m; and how far each pin ended from the shape after it was let go, m."""
    from .. import haptics

    dev = Device.simulated(5, 5, seed=seed, twin_overrides=twin_overrides)
    dev.display(np.full((5, 5), REST_M))
    dev.set_mode("rigid")
    dev.run(0.2)
    stated = haptics.resistance("rigid", dev.push_limits)["max_force_n"]
    gave_way, half_depth, after = (np.full((5, 5), np.nan) for _ in range(3))
    for y in range(5):
        for x in range(5):
            trace = _press(dev, (x, y), ([0.0, RIGID_RAMP_S], [0.0, RIGID_PEAK_N]), RIGID_RAMP_S)
            depth = REST_M - trace["y"]
            down = np.flatnonzero(depth > RIGID_GIVEN_WAY_M)
            gave_way[y, x] = trace["f"][down[0]] if down.size else np.inf
            half = np.flatnonzero(trace["f"] >= 0.5 * stated)
            half_depth[y, x] = depth[half[0]] if half.size else np.nan
            dev.set_environment((x, y), "free")
            dev.run(2.0)
            after[y, x] = abs(dev.truth().height_m[y, x] - REST_M)

    # A pin that held the whole ramp counts in neither spread but in held_to_peak.
    return {"gives_way_n": spread(gave_way), "gives_way_over_stated": spread(gave_way / stated),
            "held_to_peak": int(np.sum(np.isinf(gave_way))), "stated_n": stated,
            "depth_at_half_m": spread(half_depth), "off_shape_after_m": spread(after),
            "sealed_stiffness_n_per_m": dev.push_limits["sealed_stiffness_n_per_m"]}


#: The light touch: a hand's steady push, N, reached in :data:`LIGHT_RAMP_S` and held
#: :data:`LIGHT_HOLD_S` on each pin of a 5×5 plane; between pins the surface is left at rest
#: (no hot area, no refresh or maintenance, no column switched) for :data:`LIGHT_FREE_S`, waiting
#: at most :data:`LIGHT_CALM_MAX_S` (a pin's rest reading counts 0.5 s after its column sealed).
LIGHT_PUSH_N = 0.15
LIGHT_RAMP_S = 0.02
LIGHT_HOLD_S = 3.0
LIGHT_FREE_S = 1.0
LIGHT_CALM_MAX_S = 10.0


def light_touch_every_pin(mode: str = "rigid", seed: int = 0, twin_overrides=None) -> dict:
    """A light steady press (:data:`LIGHT_PUSH_N`) on every pin of a 5×5 plane at 20 mm, one pin
    at a time, in ``mode``, each on a surface at rest. Returns over the pins: how long from the push's start until the
    surface sensed the touch (``touch_sensed``), s, and how many pins it sensed at all; how
    many joined the hot area (a light touch keeps its pin sealed in every mode; a pin joins by
    the hot area's own rules); and, over the pins kept sealed, how far the drift
    maintenance moved a pressed pin up while the finger stayed on it, m (its highest true
    height after the first 0.2 s of the press above its height at 0.2 s; a hot pin is the
    mode's to move)."""
    dev = Device.simulated(5, 5, seed=seed, twin_overrides=twin_overrides)
    dev.display(np.full((5, 5), 0.02))
    dev.set_mode(mode)
    dev.run(1.5)
    sensed_after, lifted = np.full((5, 5), np.inf), np.full((5, 5), np.nan)
    hot = 0
    for y in range(5):
        for x in range(5):
            i = y * 5 + x
            dev.clear_recording()
            dev.set_environment((x, y), "hand", force=([0.0, LIGHT_RAMP_S], [0.0, LIGHT_PUSH_N]))
            dev.run(LIGHT_HOLD_S)
            rec = dev.recording()
            t = rec["time_s"] - rec["time_s"][0]
            sensed = rec["touch_sensed"][:, i] > 0.5
            if sensed.any():
                sensed_after[y, x] = t[int(np.argmax(sensed))]
            in_hot_area = bool((rec["hot_area"][:, i] > 0.5).any())
            hot += in_hot_area
            if not in_hot_area:
                h = rec["true_height_m"][t >= 0.2, i]
                lifted[y, x] = max(0.0, float(h.max() - h[0]))
            dev.set_environment((x, y), "free")
            quiet, switches = 0.0, dev.counters()["column_switches"]
            for _ in range(int(LIGHT_CALM_MAX_S / 0.1)):
                dev.run(0.1)
                snap, now = dev.snapshot(), dev.counters()["column_switches"]
                calm = not snap["busy"] and not (snap["signals"]["hot_area"] > 0.5).any() and now == switches
                quiet, switches = (quiet + 0.1 if calm else 0.0), now
                if quiet >= LIGHT_FREE_S - 1e-9:
                    break
    return {"sensed_after_s": spread(sensed_after), "sensed": int(np.isfinite(sensed_after).sum()),
            "within_100_ms": int(np.sum(sensed_after <= 0.1)), "hot": hot,
            "lifted_while_pressed_m": spread(lifted)}


def _plot_admittance(folder, runs):
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5))
    for col, k in enumerate((15.0, 60.0)):
        for scheme, style in (("ours", "-"), ("thesis", "-")):
            tr = runs[k][scheme]["trace"]
            axes[0, col].plot(tr["t"], (REST_M - tr["y"]) * 1e3, style, label=f"{scheme}")
            axes[1, col].plot(tr["t"], tr["f"], style, lw=0.8, label=f"{scheme}: true force")
        tr = runs[k]["ours"]["trace"]
        axes[1, col].plot(tr["t"], np.where(tr["valid"] > 0.5, tr["ekf"], np.nan), "k:", lw=0.8, label="ours: estimate")
        axes[0, col].set_title(f"admittance, {k:.0f} N/m ({k / 1000:.3f} N/mm)")
        axes[0, col].set_ylabel("depth below the shape [mm]")
        axes[1, col].set_ylabel("force on the pin [N]")
        axes[1, col].set_xlabel("time [s]")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    return save_figure(fig, folder / "fig7_1_7_3_admittance.png")


def _plot_impedance(folder, runs, sweep):
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    axes[0].plot(sweep["t"], sweep["p"] / PSI, label="line [psi]")
    ax2 = axes[0].twinx()
    ax2.plot(sweep["t"], sweep["y"] * 1e3, "C1", label="pin height [mm]")
    ax2.set_ylim(15, 25)
    ax2.set_ylabel("pin height [mm]")
    axes[0].set_title("Fig. 7.4: line swept, pin held")
    axes[0].set_xlabel("time [s]")
    axes[0].set_ylabel("line pressure [psi]")
    for ax, speed in zip(axes[1:], ("slow", "fast")):
        for law in ("thesis", "default"):
            tr = runs[speed][law]["trace"]
            ax.plot((REST_M - tr["y"]) * 1e3, tr["f"], lw=0.8, label=f"{'ours' if law == 'default' else 'thesis'} law")
        depth = np.linspace(0, 0.02, 10)
        ax.plot(depth * 1e3, 30.0 * depth, "k--", lw=0.8, label="k·x, 30 N/m")
        ax.set_title(f"impedance 30 N/m, {speed} press")
        ax.set_xlabel("depth below the shape [mm]")
        ax.set_ylabel("true force [N]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return save_figure(fig, folder / "fig7_4_7_7_impedance.png")


def _plot_materials(folder, gallery):
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, (name, r) in zip(axes.ravel(), gallery.items()):
        tr = r["trace"]
        ax.plot((REST_M - tr["y"]) * 1e3, tr["f"], lw=0.8)
        ax.set_title(f"{name}: set {r['permanent_set_m'] * 1e3:.1f} mm")
        ax.set_xlabel("depth below the shape [mm]")
        ax.set_ylabel("true force [N]")
        ax.grid(alpha=0.3)
    return save_figure(fig, folder / "fig7_materials.png")


def _plot_z_width(folder, grid):
    fig, axes = plt.subplots(1, len(grid), figsize=(4 * len(grid), 3.6), sharey=True)
    for ax, (label, rows) in zip(axes, grid.items()):
        ptp = np.array([[c["ptp_m"] * 1e3 for c in row] for row in rows])
        im = ax.imshow(ptp, origin="lower", cmap="RdYlGn_r", vmin=0, vmax=1.0, aspect="auto")
        for i in range(len(Z_STIFFNESS)):
            for j in range(len(Z_DAMPING)):
                ax.text(j, i, "stable" if rows[i][j]["stable"] else f"{ptp[i, j]:.2f}", ha="center", va="center",
                        fontsize=8)
        ax.set_xticks(range(len(Z_DAMPING)), [f"{b:g}" for b in Z_DAMPING])
        ax.set_yticks(range(len(Z_STIFFNESS)), [f"{k:g}" for k in Z_STIFFNESS])
        ax.set_xlabel("rendered damping [N s/m]")
        ax.set_title(label, fontsize=10)
    axes[0].set_ylabel("rendered stiffness [N/m]")
    fig.colorbar(im, ax=axes, label="height peak to peak when settled [mm]")
    fig.savefig(folder / "fig7_z_width.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return folder / "fig7_z_width.png"


def _plot_moulding(folder, mould):
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(mould["surface_m"] * 1e3, cmap="viridis", origin="upper")
    fig.colorbar(im, ax=ax, label="moulded height [mm]")
    ax.set_title("5×5 moulded by hand")
    ax.set_xlabel("column")
    ax.set_ylabel("row")
    return save_figure(fig, folder / "fig7_moulding.png")


def _f(x, digits=3):
    return "–" if x is None or not np.isfinite(x) else f"{x:.{digits}g}"


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Run the chapter and write ``report.md``, its figures and ``metrics.json``."""
    folder = out_dir(out)
    bar = progress(5, "ch7", show_progress)
    adm = {k: {"ours": admittance(k, False, seed), "thesis": admittance(k, True, seed)} for k in (15.0, 60.0)}
    bar.update()
    sweep = pressure_sweep_holds_the_pin(seed)
    imp = {speed: {law: impedance(30.0, ramp, law, seed) for law in ("thesis", "default")}
           for speed, ramp in (("slow", 2.0), ("fast", 0.3))}
    imp_300 = impedance(300.0, 1.5, "default", seed, peak_n=0.5)
    # Fig. 7.6 and 7.7: the thesis' law under a quick press with the request unfiltered and
    # through the thesis-like 5 Hz filter.
    thesis_filters = {f"{hz:g} Hz": impedance(30.0, 0.3, "thesis", seed, filter_hz=hz) for hz in (100.0, 5.0)}
    fingers = several_fingers(seed)
    bar.update()
    single = shaping_single(seed)
    mould = moulding(folder, seed)
    gallery = {name: material(name, seed) for name in GALLERY}
    coupled = material("elastic", seed, coupling=0.5)
    rigid = {"own twin": rigid_every_pin(seed), "off-model": rigid_every_pin(seed, RIGID_OFF_MODEL),
             **{unit: rigid_every_pin(seed, overrides) for unit, overrides in LIGHT_OFF_MODELS.items()}}
    light_units = {"own twin": None, "off-model (rigid's)": RIGID_OFF_MODEL, **LIGHT_OFF_MODELS}
    light = {f"rigid, {unit}": light_touch_every_pin("rigid", seed, overrides) for unit, overrides in light_units.items()}
    bar.update()
    bar.close()
    grid = z_width(seed, show_progress)
    errors = model_error(seed, show_progress)
    figures = [_plot_admittance(folder, adm), _plot_impedance(folder, imp, sweep), _plot_materials(folder, gallery),
               _plot_z_width(folder, grid), _plot_moulding(folder, mould)]

    def strip(r):
        return {k: v for k, v in r.items() if k != "trace"}

    def widest(rows, key):
        stable = [k for k, row in zip(Z_STIFFNESS, rows) if any(c[key] for c in row)]
        return max(stable) if stable else None

    z_summary = {label: {"stiffest_stable_n_per_m": widest(rows, "stable"),
                         "stable_cells": int(sum(c["stable"] for row in rows for c in row)),
                         "cells": len(Z_STIFFNESS) * len(Z_DAMPING)} for label, rows in grid.items()}
    ripple_ratio = {f"{k:g}": adm[k]["ours"]["ripple_n"] / adm[k]["thesis"]["ripple_n"] for k in adm}
    metrics = {
        "admittance": {f"{k:g}_n_per_m": {s: strip(r) for s, r in v.items()} for k, v in adm.items()},
        "admittance_ripple_ratio_ours_to_thesis": ripple_ratio,
        "impedance_30_n_per_m": {s: {law: strip(r) for law, r in v.items()} for s, v in imp.items()},
        "impedance_300_n_per_m": strip(imp_300),
        "impedance_thesis_law_fast_press_by_filter": {k: strip(r) for k, r in thesis_filters.items()},
        "several_fingers": fingers,
        "pressure_sweep": {k: v for k, v in sweep.items() if k.endswith(("_m", "_psi"))},
        "shaping_single_moulded_height_m": single["moulded_height_m"],
        "moulding": {k: v for k, v in mould.items() if k != "surface_m"} | {"surface_m": mould["surface_m"]},
        "materials": {name: strip(r) for name, r in gallery.items()},
        "elastic_coupled_0_5": strip(coupled),
        "rigid": rigid,
        "light_touch": light,
        "z_width": {label: [[c for c in row] for row in rows] for label, rows in grid.items()},
        "z_width_summary": z_summary,
        "model_error": errors,
    }
    write_metrics(folder, metrics)

    adm_rows = [[f"{k:g}", s, _f(r["secant_n_per_m"]), _f((r["secant_n_per_m"] / k - 1) * 100, 2),
                 _f(r["stiffness_n_per_m"]), _f(r["ripple_n"] * 1e3)] for k, v in adm.items() for s, r in v.items()]
    imp_rows = [[speed, "ours" if law == "default" else "thesis", _f(r["secant_n_per_m"]),
                 _f((r["secant_n_per_m"] / 30.0 - 1) * 100, 2), _f(r["stiffness_n_per_m"]),
                 _f(r["pressure_rms_error_pa"] / PSI), _f(r["ripple_n"] * 1e3)]
                for speed, v in imp.items() for law, r in v.items()]
    mat_rows = [[name, _f(r["max_depth_m"] * 1e3), _f(r["permanent_set_m"] * 1e3), _f(r["neighbours_change_m"] * 1e3)]
                for name, r in gallery.items()]
    mat_rows.append(["elastic, coupling 0.5", _f(coupled["max_depth_m"] * 1e3), _f(coupled["permanent_set_m"] * 1e3),
                     f"{_f(coupled['neighbours_change_m'] * 1e3)} (the pin above dented {_f(coupled['neighbour_peak_dent_m'] * 1e3)} mm at most)"
])
    z_rows = [[label, _f(s["stiffest_stable_n_per_m"]), f"{s['stable_cells']}/{s['cells']}"]
              for label, s in z_summary.items()]
    err_rows = [[r["case"], _f(r["force_rms_sealed_n"]), _f(r["force_rms_moving_n"]),
                 _f(r["admittance_k_error_pct"], 2), _f(r["impedance_k_error_pct"], 2)] for r in errors]
    holding = holding_force(Device.simulated().params)
    dents = ", ".join(f"({k}) {v * 1e3:.1f} mm" for k, v in mould["dent_depth_m"].items())
    report = f"""# Chapter 7 on the twin: haptic modes, materials, stability, model error

Seed {seed}. Every press is a hand: a 20 g fingertip pushed with a force profile through a
1000 N/m, 1.5 N·s/m pad. "True force" is the pad's force on the pin; the controllers see
only the EKF force estimate and the sensors.

## Admittance (Fig. 7.1–7.3)

A spring of k rendered by the virtual body integrated every tick ("ours") and by the thesis'
scheme emulated ("thesis": a velocity phase held for a tenth of Displace/VDesired). The
rendered stiffness "held" is the true force over the depth at the deepest, held part of the
press (for impedance, the force less the holding pressure's offset, which a finger feels as
the surface's weight); "slope" is the least-squares slope over loading and unloading, which
the friction's hysteresis and the rendering's lag bend. Ripple is the RMS of the true force
about its 0.1 s moving average while touched.

{markdown_table(["k [N/m]", "scheme", "rendered k, held [N/m]", "error [%]", "slope, loading and unloading [N/m]",
                 "force ripple [mN RMS]"], adm_rows)}

Ripple ratio ours/thesis: {", ".join(f"{k} N/m: {v:.2f}" for k, v in ripple_ratio.items())}.

![admittance]({figures[0].name})

## Impedance (Fig. 7.4–7.7)

With the pin displayed and its column sealed, sweeping the line {sweep['pressure_ptp_psi']:.1f} psi peak to
peak moves it {sweep['height_ptp_m'] * 1e6:.0f} µm (Fig. 7.4). 30 N/m pressed slowly (2 s ramp) and
quickly (0.3 s): rendered stiffness (the holding pressure's force, {holding:.3f} N, is the offset at zero
depth), how far the line is from the pressure asked (RMS while touched), the force ripple.

{markdown_table(["press", "pressure law", "rendered k, held [N/m]", "error [%]", "slope [N/m]",
                 "line error [psi RMS]", "force ripple [mN RMS]"], imp_rows)}

At 300 N/m (ours): held {_f(imp_300['secant_n_per_m'])} N/m, slope {_f(imp_300['stiffness_n_per_m'])} N/m.

The thesis' law under the quick press, the request unfiltered and low-passed (Fig. 7.6, 7.7):
{"; ".join(f"{k}: line error {_f(r['pressure_rms_error_pa'] / PSI)} psi RMS, force ripple {_f(r['ripple_n'] * 1e3)} mN" for k, r in thesis_filters.items())}.

### Several fingers

One supply line serves every row, so impedance renders one stiffness at a time: the deepest
hot pin gets the line, the other fingers of the focus column are rendered by admittance at
the same stiffness, and materials (admittance) give each region its own. Two fingers on one
column (rows 0 and 2 of a 3×1):

{markdown_table(["case", "finger (row)", "wanted [N/m]", "held [N/m]", "error [%]"],
                [[label, f["pin_row"], _f(f["wanted_n_per_m"]), _f(f["held_n_per_m"]), _f(f["error_pct"], 2)]
                 for label, fs in fingers.items() for f in fs])}

Fingers on different columns take turns: the focus column is the most pushed one's.

![impedance]({figures[1].name})

## Shaping (Fig. 7.9) and moulding the 5×5

A single pin pushed quickly, held with 0.25 N, let go: it keeps {single['moulded_height_m'] * 1e3:.2f} mm
(from 20 mm). On the 5×5, three fingers on the middle column at once, then one on each side
of it in turn: dents {dents}; the untouched pins moved at
most {mould['untouched_max_change_m'] * 1e3:.2f} mm. The moulded surface is `{mould['stl']}`.

![moulding]({figures[4].name})

## Materials

The middle pin of a column of three pressed with {GALLERY_PUSH_N} N (1.5 s up, 1.5 s held, 1.5 s down,
lifted), each material at its defaults (`digital_clay.haptics.MATERIALS`); "left" is the depth
at the end, 2.5 s after the finger lifted (a permanent set for plastic and clay; a viscous pin
is still creeping back):

{markdown_table(["material", "deepest [mm]", "left [mm]", "neighbours' mean change [mm]"], mat_rows)}

![materials]({figures[2].name})

## Rigid

Every pin of a 5×5 plane at 30 mm pressed by a hand, one at a time, its push ramped to {RIGID_PEAK_N:g} N over
{RIGID_RAMP_S:g} s, then let go for 2 s. The hold keeps a touched pin at the shape through its row valve, as far as
the line's pressure on the piston holds: the mode states {_f(rigid["own twin"]["stated_n"])} N. A harder push seals the
pin under the finger: it then sinks into the sealed adapter, {_f(rigid["own twin"]["sealed_stiffness_n_per_m"])} N/m,
instead of giving way, until the finger lifts (the pin rises as the adapter gives back its compression). "Gives way"
is the push at which the pin was first {RIGID_GIVEN_WAY_M * 1e3:g} mm below its shape. Over the pins, min / median /
max (the off-model units: another spread, friction and leak +30 %, flows −20 %; and those of the light touch below):

{markdown_table(["unit", "gives way at [N]", "over the stated push", f"held to {RIGID_PEAK_N:g} N [pins]",
                 "depth at half the stated push [mm]", "off the shape after [mm]"],
                [[unit, min_median_max(r["gives_way_n"]), min_median_max(r["gives_way_over_stated"]),
                  r["held_to_peak"], min_median_max(r["depth_at_half_m"], 1e3),
                  min_median_max(r["off_shape_after_m"], 1e3)] for unit, r in rigid.items()])}

A pin that gives way under the stated push does so where the hot area opens its column: the open adapter's
membrane takes a further 1–2.5 mm of a 0.3–0.4 N push before the row valve lifts the pin back (most pins of the units
with a stiffer sealed adapter or a softer membrane and slower flows); the seal beyond the stated push does not
change that.

## Light touch

Every pin of a 5×5 plane at 20 mm pressed by a hand with a steady {LIGHT_PUSH_N:g} N (reached in
{LIGHT_RAMP_S * 1e3:g} ms, held {LIGHT_HOLD_S:g} s), one pin at a time: lighter than the hot area's own force rule (0.25 N),
it sinks a sealed pin ≈0.3 mm, inside the refresh tolerance. The surface senses it against the pin's own rest
reading (its force estimate's bias and its height) and keeps the pin sealed, in every mode. "Lifted" is how far the drift maintenance moved a pressed pin up under the finger, over the
pins kept sealed. Over the pins, min / median / max:

{markdown_table(["mode, unit", "sensed after [ms]", "sensed [pins]", "within 100 ms [pins]", "in the hot area [pins]",
                 "lifted while sealed under the finger [mm]"],
                [[k, min_median_max(r["sensed_after_s"], 1e3), r["sensed"], r["within_100_ms"], r["hot"],
                  min_median_max(r["lifted_while_pressed_m"], 1e3)] for k, r in light.items()])}

## Z-width

Stiffness × damping, a press held until settled; stable = the pin then moves less than one
sensor count (0.25 mm) peak to peak. Admittance pushes with 60 % of what 20 mm of its spring
carries (at most 0.6 N); impedance with 0.4 N.

{markdown_table(["mode", "stiffest stable [N/m]", "stable cells"], z_rows)}

![Z-width]({figures[3].name})

## Model error

The twin's parameters off by ±30 % while the controllers and the estimator keep the device
file's values: the EKF's force error (RMS over a 0.5 N press of a pin sealed at rest, and of a
pin moving under admittance) and the held rendered-stiffness error of admittance at 60 N/m and
impedance at 30 N/m (slow press, our pressure law).

{markdown_table(["twin", "force error, sealed [N RMS]", "force error, moving [N RMS]",
                 "admittance k error [%]", "impedance k error [%]"], err_rows)}
"""
    (folder / "report.md").write_text(report)
    return metrics
