"""Each pin's model followed in use: a calibrated unit changes, ordinary use finds where.

Per unit of :data:`~digital_clay.experiments.unit_calibration.UNITS` (the gt-5x5's own twin and
three off-model twins): the unit is calibrated; then it *changes* on four pins (one pin's
friction up by 60 %, another's down by 40 %, a third leaking four times as much, a fourth
sensor reading 6 counts high on its stop) while the controllers keep the calibration. The
device is then used as a person would — shapes displayed and held, a flat shape at the bottom
now and then — and nothing else is done: the loop's tracking stage measures what it sees.

Reported per unit:

* the tracked values against the changed twin's truth, over every pin measured (min / median
  / max): friction (N), leakage (relative), sensor zero (counts);
* which changes were flagged and when (device time since use began), and every flag on a
  quantity that did not change (a false alarm);
* the same use on the unit *unchanged*: false alarms only;
* after :meth:`~digital_clay.Device.recalibrate_pins` in service, a second stretch of use:
  the flags left, and the tracked values of the changed pins against their truth.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from .._devices import load_device_text, with_overrides
from ..device import Device
from .common import markdown_table, min_median_max, out_dir, progress, spread, write_metrics
from .unit_calibration import UNITS

#: The changes a unit undergoes after its calibration: pin → (twin key, the truth's name in
#: ``Device.pin_models`` or None, factor on the truth, or the value itself when None), and the
#: tracked quantity that should see it.
CHANGES: dict[tuple[int, int], tuple[str, str | None, float, str]] = {
    (2, 2): ("coulomb_friction_n", "coulomb", 1.6, "friction"),
    (4, 0): ("coulomb_friction_n", "coulomb", 0.6, "friction"),
    (1, 3): ("leakage_m3_per_pa_s", "leakage", 4.0, "leakage"),
    (3, 1): ("sensor_zero_count", None, 6.0, "sensor zero"),
}
#: One stretch of use: this many cycles of a random shape held, then a flat shape on the
#: bottom stops held briefly.
USE_CYCLES = 12
HOLD_S = 13.0
BOTTOM_S = 0.6
SHAPE_RANGE_M = (0.004, 0.044)
#: Longest a refresh is waited for, s.
REFRESH_WAIT_S = 3.0


def changed_twin(twin_text: str, truth: list[dict], zero_count: float) -> str:
    """``twin_text`` with :data:`CHANGES` applied (the changed pins' values as overrides)."""
    text = twin_text
    for (x, y), (key, name, factor, _) in CHANGES.items():
        value = zero_count + factor if name is None else truth[x + 5 * y][name] * factor
        text += f"\n[[pin_override]]\npin = [{x}, {y}]\n{key} = {value!r}\n"
    return text


def use(dev: Device, rng: np.random.Generator, cycles: int = USE_CYCLES,
        watch: dict[tuple[int, int], float] | None = None) -> None:
    """Ordinary use: ``cycles`` random shapes held :data:`HOLD_S` each, every one followed by a
    flat shape on the bottom stops. ``watch`` (pin → NaN) gets the device time each pin first
    drifted, checked every second."""
    start = dev.time
    for _ in range(cycles):
        for target, hold in ((rng.uniform(*SHAPE_RANGE_M, (dev.rows, dev.cols)), HOLD_S),
                             (np.zeros((dev.rows, dev.cols)), BOTTOM_S)):
            # A person waits a few seconds for a refresh, then goes on (a pin whose zero moved
            # never reads its bottom target: that refresh is cut off).
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                dev.display(target, clip=True, timeout_s=REFRESH_WAIT_S)
            for _ in range(math.ceil(hold)):
                dev.run(hold / math.ceil(hold))
                if watch is not None:
                    for pin in dev.model_tracking().drifted_pins:
                        if pin in watch and math.isnan(watch[pin]):
                            watch[pin] = dev.time - start


def _errors(tracking, truth: dict[str, np.ndarray]) -> dict:
    """The tracked values against the truth over every pin measured."""
    out = {}
    for name, true in truth.items():
        q = tracking.quantities[name]
        measured = np.isfinite(q.tracked)
        err = (q.tracked - true)[measured]
        if name == "leakage":
            err = err / true[measured]
        out[name] = {"pins_measured": int(measured.sum()), "error": spread(err) if err.size else None}
    return out


def _truth(twin: Device, zero_of: np.ndarray) -> dict[str, np.ndarray]:
    models = twin.pin_models
    shape = (twin.rows, twin.cols)
    return {"friction": np.array([m["coulomb"] for m in models]).reshape(shape),
            "leakage": np.array([m["leakage"] for m in models]).reshape(shape),
            "sensor zero": zero_of.reshape(shape)}


def run_unit(name: str, overrides: dict, folder: Path, seed: int = 0) -> dict:
    """Calibrate one unit, change it, use it, recalibrate in service, use it again."""
    slug = "".join(c if c.isalnum() else "-" for c in name.split(",")[0]).strip("-")
    path = folder / f"unit-{slug}.toml"
    Device.simulated(5, 5, twin_overrides=overrides or None, seed=seed).calibrate(out=path)
    text, _ = load_device_text("gt-5x5")
    twin_text = with_overrides(text, overrides) if overrides else text
    reference = Device.simulated(5, 5, twin_overrides=overrides or None, seed=seed)
    zero_count = reference.params["sensor"]["zero_count"]
    changed_path = folder / f"unit-{slug}-changed.toml"
    changed_path.write_text(changed_twin(twin_text, reference.pin_models, zero_count))
    zeros = np.full(25, zero_count)
    for (x, y), (_, truth_name, factor, _) in CHANGES.items():
        if truth_name is None:
            zeros[x + 5 * y] = zero_count + factor
    truth = _truth(Device.simulated(5, 5, device=str(changed_path), seed=seed), zeros)
    expected = {(x, y): quantity for (x, y), (*_, quantity) in CHANGES.items()}

    # The unit unchanged: every flag is a false alarm.
    plain = Device.simulated(5, 5, device=str(path), twin="gt-5x5", twin_overrides=overrides or None, seed=seed + 1)
    plain.set_recording(False)
    use(plain, np.random.default_rng(seed))
    unchanged_flags = plain.model_tracking().drifted_pins

    dev = Device.simulated(5, 5, device=str(path), twin=str(changed_path), seed=seed + 1)
    dev.set_recording(False)
    first = {pin: math.nan for pin in expected}
    use(dev, np.random.default_rng(seed), watch=first)
    tracking = dev.model_tracking()
    flags = tracking.drifted_pins
    false = {f"{p}": [q for q in names if expected.get(p) != q] for p, names in flags.items()}
    false = {p: q for p, q in false.items() if q}
    found = {f"{p}": q in flags.get(p, []) for p, q in expected.items()}
    taken = dev.recalibrate_pins()
    use(dev, np.random.default_rng(seed + 7))
    after = dev.model_tracking()
    after_changed = {f"{p}": after.quantities[q].describe(*p) for p, q in expected.items()}
    truth_of = {f"{p}": float(truth[q][p[1], p[0]]) for p, q in expected.items()}
    return {"overrides": overrides, "use_device_s": USE_CYCLES * (HOLD_S + BOTTOM_S),
            "changes_found": found, "first_flag_s": {f"{p}": t for p, t in first.items()},
            "false_alarms_changed_unit": false,
            "false_alarms_unchanged_unit": {f"{p}": q for p, q in unchanged_flags.items()},
            "errors": _errors(tracking, truth),
            "recalibrated": {f"{p}": v for p, v in taken.items()},
            "flags_after_recalibration": {f"{p}": q for p, q in after.drifted_pins.items()},
            "changed_pins_after": after_changed, "truth_of_changed_pins": truth_of}


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Every unit of :data:`UNITS`; writes ``report.md`` and ``metrics.json`` into ``out``."""
    folder = out_dir(out)
    bar = progress(len(UNITS), "model tracking", show_progress)
    units = {}
    for name, overrides in UNITS.items():
        units[name] = run_unit(name, overrides, folder, seed)
        bar.update(1)
    bar.close()
    metrics = {"experiment": "model-tracking", "seed": seed, "units": units,
               "changes": {f"{p}": {"key": k, "factor": f, "quantity": q} for p, (k, _, f, q) in CHANGES.items()}}
    write_metrics(folder, metrics)
    (folder / "report.md").write_text(report(metrics))
    return metrics


def report(metrics: dict) -> str:
    """The detection table and the tracking's accuracy, as Markdown."""
    rows, acc = [], []
    for name, u in metrics["units"].items():
        found = sum(u["changes_found"].values())
        times = ", ".join(f"{p} {t:.0f} s" if t == t else f"{p} —" for p, t in u["first_flag_s"].items())
        rows.append([name, f"{found}/{len(u['changes_found'])}", times,
                     str(sum(len(q) for q in u["false_alarms_changed_unit"].values())),
                     str(sum(len(q) for q in u["false_alarms_unchanged_unit"].values())),
                     str(len(u["recalibrated"])), str(len(u["flags_after_recalibration"]))])
        for q, e in u["errors"].items():
            scale = 100 if q == "leakage" else 1
            acc.append([name if q == "leakage" else "", q, str(e["pins_measured"]),
                        min_median_max(e["error"], scale, 3) if e["error"] else "—"])
    changes = "; ".join(f"pin {p}: {c['quantity']} {'+' if c['key'] == 'sensor_zero_count' else '×'}{c['factor']:g}"
                        for p, c in metrics["changes"].items())
    return f"""# Each pin's model followed in use

`dclay run model-tracking --out DIR`. Each unit is calibrated, then changes ({changes}) while
the controllers keep its calibration; it is then used for {USE_CYCLES} cycles of a random shape
held {HOLD_S:g} s and a flat shape on the bottom stops held {BOTTOM_S:g} s. The loop's tracking
stage alone measures (docs/calibration.md, "Following the unit in use").

{markdown_table(["unit", "changes flagged", "first flagged (device time in use)", "false alarms (changed unit)",
                 "false alarms (unchanged unit)", "pins recalibrated in service", "flags after recalibration + use"], rows)}

## The tracked values against the changed twin's truth

Error over every pin measured, min / median / max: friction in N, leakage in % of the truth,
the sensor zero in counts.

{markdown_table(["unit", "quantity", "pins measured", "error"], acc)}
"""
