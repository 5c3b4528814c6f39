"""A unit's figures over every pin, before and after ``dclay calibrate``.

Every figure elsewhere is measured on the pin and the twin the controllers were built from. Here
the twin is a *unit*: the gt-5x5's own twin (its pins spread as the device file says) and
off-model twins — other spread seeds, friction, flows, delays, compliances and leaks off by up
to ±30 % — while the controllers first run the device file's nominal model ("before"), then
the model ``Device.calibrate`` identified on that very unit ("after").

Per unit and per pin (all 25, each pressed alone on a flat 30 mm surface by a hand, as ch7):

* impedance at 300 N/m, a 0.5 N press: the rendered stiffness held (the true force less the
  holding pressure's, over the depth) and the pin's peak-to-peak motion over the last second
  of the hold;
* admittance, an elastic material of 60 N/m, a 0.6 N press: the rendered stiffness held;
* the EKF's force error under that admittance press (RMS against the true force);

per unit: the time of the sphere-cap refresh, and its median over five noise seeds on the
matched twin (the controllers on the unit's own nominal values), before and after; and the
calibration's own accuracy, each
identified value against the twin's true one in units of its stated standard error.
Each figure is reported as min / median / max over the pins.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import shapes
from .._devices import load_device_text, with_overrides
from ..device import Device
from .ch7 import REST_M, _press, critical_damping, holding_force, press_profile, stiffness_fit
from .common import markdown_table, min_median_max, out_dir, progress, spread, write_metrics

#: The units: name → twin overrides (dotted device-file keys, on the gt-5x5's file).
UNITS: dict[str, dict] = {
    "own twin": {},
    "seed 99, friction +30 %, leak +30 %, damping -30 %": {
        "spread.seed": 99, "pin.coulomb_friction_n": 0.065, "pin.leakage_m3_per_pa_s": 3.9e-15,
        "pin.viscous_damping_n_s_per_m": 0.7},
    "seed 7, friction -30 %, flows -20 %, delay +20 %, membrane -30 %": {
        "spread.seed": 7, "pin.coulomb_friction_n": 0.035, "valve.supply_discharge_coeff": 0.14,
        "valve.sink_discharge_coeff": 0.165, "valve.opening_delay_s": 1.5e-3, "pin.membrane_bulk_modulus_pa": 4.9e6},
    "seed 31, flows +20 %, damping +30 %, sealed adapter +30 %": {
        "spread.seed": 31, "valve.supply_discharge_coeff": 0.21, "valve.sink_discharge_coeff": 0.247,
        "pin.viscous_damping_n_s_per_m": 1.3, "adapter.sealed_bulk_modulus_pa": 3.9e7},
}
IMPEDANCE_K = 300.0
ADMITTANCE_K = 60.0
#: Targets of the figures over every pin.
IMPEDANCE_TOLERANCE = 0.15
ADMITTANCE_TOLERANCE = 0.10
OSCILLATION_LIMIT_M = 0.5e-3


def _unit(device: str, overrides: dict, seed: int) -> Device:
    dev = Device.simulated(5, 5, device=device, twin="gt-5x5", twin_overrides=overrides or None, seed=seed)
    return dev


def _flat(dev: Device) -> None:
    dev.set_mode("rigid")
    dev.display(np.full((dev.rows, dev.cols), REST_M))
    dev.run(0.3)


def _per_pin(dev: Device, mode: str) -> list[dict]:
    """Each pin pressed alone in ``mode`` ("impedance" or "admittance")."""
    results = []
    for y in range(dev.rows):
        for x in range(dev.cols):
            # A pump-loss latch left by one pin's press is cleared by a new supply command
            # before the next (each pin is measured on its own), and counted.
            dev.release_supply()
            lost = dev.counters()["supply_lost"]
            _flat(dev)
            if mode == "impedance":
                dev.set_mode("impedance", stiffness=IMPEDANCE_K)
                peak, seconds = 0.5, 6.2
            else:
                dev.set_material("elastic", stiffness=ADMITTANCE_K, damping=critical_damping(ADMITTANCE_K))
                dev.set_mode("admittance")
                peak, seconds = 0.6, 6.5
            trace = _press(dev, (x, y), press_profile(peak), seconds)
            dev.set_environment((x, y), "free")
            offset = holding_force(dev.params) if mode == "impedance" else 0.0
            fit = stiffness_fit(trace, offset_n=offset)
            # The hold is 1.5–3.0 s: its last second.
            hold = (trace["t"] >= 2.0) & (trace["t"] <= 3.0)
            sel = (trace["f"] > 0.05) & (trace["valid"] > 0.5)
            err = trace["ekf"][sel] - trace["f"][sel]
            results.append({"pin": [x, y], "rendered_n_per_m": fit["secant_n_per_m"],
                            "oscillation_pp_m": float(np.ptp(trace["y"][hold])) if hold.any() else math.nan,
                            "ekf_error_n": float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
                            "pump_loss_flagged": dev.counters()["supply_lost"] > lost})
            dev.run(0.5)
    dev.set_mode("rigid")
    return results


#: Noise seeds the sphere cap's refresh is timed over for the refresh comparison: one refresh's
#: time moves by 0.1–0.4 s with the noise.
REFRESH_SEEDS = range(5)
#: Target of the refresh after calibrating: within this of the matched twin's (the controllers
#: on the unit's own nominal values, the twin's device file).
REFRESH_TOLERANCE = 0.10


def _refresh_median_s(device: str, overrides: dict) -> float:
    """Median over :data:`REFRESH_SEEDS` of the sphere cap's refresh time, s, on the unit with
    the controllers on ``device``."""
    return float(np.median([_unit(device, overrides, s).display(shapes.sphere_cap(5, 5))["seconds"]
                            for s in REFRESH_SEEDS]))


def _figures(device: str, overrides: dict, seed: int) -> dict:
    dev = _unit(device, overrides, seed)
    cap = dev.display(shapes.sphere_cap(dev.rows, dev.cols))
    imp = _per_pin(dev, "impedance")
    adm = _per_pin(dev, "admittance")
    k_imp = np.array([r["rendered_n_per_m"] for r in imp])
    k_adm = np.array([r["rendered_n_per_m"] for r in adm])
    osc = np.array([r["oscillation_pp_m"] for r in imp])
    imp_ok = (np.abs(k_imp / IMPEDANCE_K - 1) <= IMPEDANCE_TOLERANCE) & (osc <= OSCILLATION_LIMIT_M)
    return {
        "sphere_cap_refresh_s": cap["seconds"],
        "impedance_rendered_n_per_m": spread(k_imp),
        "impedance_oscillation_pp_mm": spread(osc * 1e3),
        "impedance_pins_within": int(imp_ok.sum()),
        "admittance_rendered_n_per_m": spread(k_adm),
        "admittance_pins_within": int((np.abs(k_adm / ADMITTANCE_K - 1) <= ADMITTANCE_TOLERANCE).sum()),
        "ekf_error_n": spread([r["ekf_error_n"] for r in adm]),
        "pump_loss_flagged_pins": int(sum(r["pump_loss_flagged"] for r in imp + adm)),
        "pins": {"impedance": imp, "admittance": adm},
    }


def accuracy(cal, dev: Device, twin_overrides: dict | None = None) -> dict:
    """Each identified value against the twin's truth (``dev.pin_models``): the relative error
    and the error in units of the stated standard error, min / median / max over the pins.
    The row valve's values (flow gains, pull-in delay) are the row's valve: the twin's row
    valve is its first pin's."""
    truth_pins = dev.pin_models
    params = dev.params
    # The membrane has no spread: the twin's is its file's (or its override's).
    params_twin_membrane = (twin_overrides or {}).get("pin.membrane_bulk_modulus_pa",
                                                      params["pin"]["membrane_bulk_modulus_pa"])
    k_per_cd = params["valve"]["orifice_area_m2"] * math.sqrt(2.0 / params["fluid"]["density_kg_per_m3"])
    valve_of = [truth_pins[(i // dev.cols) * dev.cols] for i in range(dev.pins)]
    truth = {
        "coulomb_friction_n": [m["coulomb"] for m in truth_pins],
        "viscous_damping_n_s_per_m": [m["viscous"] for m in truth_pins],
        "leakage_m3_per_pa_s": [m["leakage"] for m in truth_pins],
        "supply_discharge_coeff": [m["k_supply"] / k_per_cd for m in valve_of],
        "sink_discharge_coeff": [m["k_sink"] / k_per_cd for m in valve_of],
        "opening_delay_s": [m["opening_delay"] for m in valve_of],
        "membrane_bulk_modulus_pa": [params_twin_membrane] * dev.pins,
    }
    out = {}
    for key, true in truth.items():
        true = np.asarray(true)
        value = np.asarray(cal.values[key], float)
        err = np.asarray(cal.stderr[key], float)
        rel = np.abs(value / true - 1)
        z = np.abs(value - true) / err
        out[key] = {"relative_error": spread(rel), "error_in_stderr": spread(z),
                    "within_2_stderr": int(np.sum(z <= 2.0))}
    return out


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Calibrate each unit of :data:`UNITS` and measure its figures before and after; write
    ``report.md`` and ``metrics.json`` (and the calibrated device files) into ``out``."""
    folder = out_dir(out)
    units = {}
    bar = progress(3 * len(UNITS), "unit calibration", show_progress)
    for name, overrides in UNITS.items():
        slug = "".join(c if c.isalnum() else "-" for c in name.split(",")[0]).strip("-")
        before = _figures("gt-5x5", overrides, seed)
        bar.update(1)
        dev = _unit("gt-5x5", overrides, seed)
        path = Path(folder) / f"unit-{slug}.toml"
        cal = dev.calibrate(out=path)
        bar.update(1)
        after = _figures(str(path), overrides, seed)
        bar.update(1)
        # The matched model: the controllers on the twin's own file (its nominal values; the
        # pins' spread is what only a calibration gives them).
        matched = Path(folder) / f"matched-{slug}.toml"
        text = load_device_text("gt-5x5")[0]
        matched.write_text(with_overrides(text, overrides) if overrides else text)
        before["sphere_cap_refresh_median_s"] = _refresh_median_s("gt-5x5", overrides)
        after["sphere_cap_refresh_median_s"] = _refresh_median_s(str(path), overrides)
        matched_s = _refresh_median_s(str(matched), overrides)
        units[name] = {"overrides": overrides, "before": before, "after": after,
                       "matched_sphere_cap_refresh_median_s": matched_s,
                       "calibration": {"device_time_s": cal.device_time_s, "wall_time_s": cal.wall_time_s,
                                       "faults": [f"pin {f.pin}: {f.reason}" for f in cal.faults],
                                       "accuracy": accuracy(cal, dev, overrides), "file": path.name}}
    bar.close()
    metrics = {"experiment": "unit-calibration", "seed": seed, "units": units,
               "targets": {"impedance_k_n_per_m": IMPEDANCE_K, "impedance_tolerance": IMPEDANCE_TOLERANCE,
                           "oscillation_limit_mm": OSCILLATION_LIMIT_M * 1e3, "admittance_k_n_per_m": ADMITTANCE_K,
                           "admittance_tolerance": ADMITTANCE_TOLERANCE, "refresh_tolerance": REFRESH_TOLERANCE}}
    write_metrics(folder, metrics)
    (folder / "report.md").write_text(report(metrics))
    return metrics


def report(metrics: dict) -> str:
    """The before/after table and the calibration's accuracy, as Markdown."""
    rows = []
    for name, u in metrics["units"].items():
        for when in ("before", "after"):
            f = u[when]
            rows.append([name if when == "before" else "", when, f"{f['sphere_cap_refresh_s']:.2f}",
                         min_median_max(f["impedance_rendered_n_per_m"]), min_median_max(f["impedance_oscillation_pp_mm"]),
                         f"{f['impedance_pins_within']}/25", min_median_max(f["admittance_rendered_n_per_m"]),
                         f"{f['admittance_pins_within']}/25", min_median_max(f["ekf_error_n"]),
                         str(f["pump_loss_flagged_pins"])])
    acc_rows = []
    for name, u in metrics["units"].items():
        for key, a in u["calibration"]["accuracy"].items():
            acc_rows.append([name if key == "coulomb_friction_n" else "", key, min_median_max(a["relative_error"], 100, 2),
                             min_median_max(a["error_in_stderr"], 1, 2), f"{a['within_2_stderr']}/25"])
    refresh = []
    for name, u in metrics["units"].items():
        m = u["matched_sphere_cap_refresh_median_s"]
        b, a = u["before"]["sphere_cap_refresh_median_s"], u["after"]["sphere_cap_refresh_median_s"]
        refresh.append([name, f"{m:.3f}", f"{b:.3f}", f"{a:.3f}", f"{a / m:.3f}",
                        "yes" if a <= (1 + metrics["targets"]["refresh_tolerance"]) * m else "no"])
    times = [[name, f"{u['calibration']['device_time_s']:.1f}", f"{u['calibration']['wall_time_s']:.1f}",
              "; ".join(u["calibration"]["faults"]) or "none"] for name, u in metrics["units"].items()]
    t = metrics["targets"]
    return f"""# A unit's figures over every pin, before and after calibration

`dclay run unit-calibration --out DIR`. Each unit is a 5×5 twin; "before" runs the controllers
on the device file's nominal model, "after" on the file `Device.calibrate` wrote for that unit.
Each pin is pressed alone on a flat {REST_M * 1e3:.0f} mm surface. Figures are min / median / max over the 25 pins.

Impedance runs at the mode's defaults (the request filtered at 60 Hz, our line law with each
pin's stabilising damping). A press during which the supervisor flagged the pump as lost (a
line held under its setpoint with the inlet wide open) is counted; its latch is cleared before
the next pin.

Targets: impedance at {t['impedance_k_n_per_m']:g} N/m within {t['impedance_tolerance']:.0%} with under
{t['oscillation_limit_mm']} mm peak to peak; admittance at {t['admittance_k_n_per_m']:g} N/m within
{t['admittance_tolerance']:.0%}.

{markdown_table(["unit", "model", "sphere cap [s]", "impedance k held [N/m]", "oscillation p-p [mm]",
                 "impedance pins within", "admittance k held [N/m]", "admittance pins within",
                 "EKF error [N RMS]", "presses flagged as a lost pump"], rows)}

The sphere cap's refresh on each unit, median of the noise seeds {REFRESH_SEEDS.start}–{REFRESH_SEEDS.stop - 1} (one refresh's
time moves with the noise): on the matched twin (the controllers on the unit's own nominal
values, `matched-*.toml`; not its pins' spread), before and after calibrating. Target: after
within {t['refresh_tolerance']:.0%} of matched.

{markdown_table(["unit", "matched [s]", "before [s]", "after [s]", "after / matched", "within"], refresh)}

## The calibration's accuracy against the twin's truth

Relative error [%] and error in units of the stated standard error, min / median / max over the pins.

{markdown_table(["unit", "value", "relative error [%]", "error / stderr", "within 2 stderr"], acc_rows)}

## How long it took

{markdown_table(["unit", "device time [s]", "wall time [s]", "faults"], times)}
"""
