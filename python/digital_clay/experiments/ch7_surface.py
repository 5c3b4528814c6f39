"""Thesis 7.3 on the 5×5 twin: showing shapes through the matrix drive.

For a fixed set of shapes (random, sphere cap, saddle, ramp, checkerboard), starting from every
pin at rest on its bottom stop, the time to display each within ±0.5 mm and the final largest
error of the true surface, for the thesis' column-by-column refresh and for the grouped schedule,
with a frame strip of both; then the hot-area processor (7.3.2): the latency from a fingertip's
first contact to the hot area, and false contacts over 10 minutes of noisy steady state.
"""

from __future__ import annotations

import time

import matplotlib.pyplot as plt
import numpy as np

from .. import refresh_bound, shapes
from ..device import Device
from .common import markdown_table, out_dir, progress, save_figure, write_metrics

#: The shapes of the comparison.
SHAPES = {
    "random": lambda: shapes.random(5, 5, seed=1),
    "sphere cap": lambda: shapes.sphere_cap(5, 5),
    "saddle": lambda: shapes.saddle(5, 5),
    "ramp": lambda: shapes.ramp(5, 5),
    "checkerboard": lambda: shapes.checkerboard(5, 5),
}
SCHEDULES = {"column": "thesis, column by column", "grouped": "grouped (ours)",
             "gradual": "gradual (4 intermediate surfaces)", "approximate-gradual": "approximate-gradual (4 equal steps)",
             "planned": "planned (optimising: column sets and row moves from a mixed-integer programme)"}
#: The schedules whose refreshes the frame strip shows.
FRAMED = ("column", "grouped")
#: Array sizes of the scaling study (the sphere cap from flat).
SCALING_SIZES = (5, 10, 20, 30)
#: ... and the size it adds unless asked to be quick (a refresh of some 1.5–2 simulated minutes
#: that the loop runs at about real time).
LARGE_SIZE = 100


def smoothness(rec, start, target, cols: int) -> dict:
    """How the refresh looks: the largest height step between neighbouring pins (along rows
    and columns) at any tick beyond the larger of the start's and the target's own, m, and
    how many pins moved more than half a millimetre against their final direction."""
    h = rec["true_height_m"].reshape(len(rec), -1, cols)
    steps = max(float(np.abs(np.diff(h, axis=1)).max()), float(np.abs(np.diff(h, axis=2)).max()))
    own = max(float(np.abs(np.diff(s, axis=a)).max()) for s in (start, target) for a in (0, 1))
    direction = np.sign(target - start)
    wrong = ((h - start[None]) * direction[None]).min(axis=0) < -0.5e-3
    return {"neighbour_step_m": steps, "neighbour_step_beyond_m": max(0.0, steps - own),
            "pins_against_direction": int(wrong.sum())}


#: The twin made unlike the controllers' model: more friction on every pin, smaller row
#: valve orifices (a plant the calibration does not match).
MODEL_ERROR = {"pin.coulomb_friction_n": 0.065, "valve.supply_discharge_coeff": 0.149,
               "valve.sink_discharge_coeff": 0.175}


def under_model_error(seed: int, overrides=MODEL_ERROR) -> dict:
    """The grouped schedule on every test shape with the twin's parameters off from the
    controllers' (:data:`MODEL_ERROR`): seconds and the true surface's largest error, mm."""
    out = {}
    for name, make in SHAPES.items():
        target = make()
        dev = Device.simulated(rows=5, cols=5, seed=seed, twin_overrides=overrides)
        dev.set_recording(False)
        r = dev.display(target)
        out[name] = {"seconds": r["seconds"],
                     "max_error_true_mm": float(np.abs(dev.truth().height_m - target).max() * 1e3)}
    return out


def row_sharing(seed: int, duties=(0.9, 0.5)) -> dict:
    """How unequally a row valve's flow is shared by its open pins: every column of the 5×5
    open, every row valve held at each duty for 0.12 s from 10 mm; per row the spread (standard
    deviation over mean) of its five pins' travel, smallest and largest over the rows."""
    dev = Device.simulated(rows=5, cols=5, seed=seed)
    dev.set_recording(False)
    out = {}
    for duty in duties:
        dev.reset(0.010)
        dev.open_loop([0.0] * 5, [True] * 5)
        dev.run(0.05)
        before = dev.truth().height_m.copy()
        dev.open_loop([duty] * 5)
        dev.run(0.12)
        dev.open_loop([0.0] * 5)
        dev.run(0.05)
        moved = (dev.truth().height_m - before).reshape(5, 5)
        spread = moved.std(axis=1) / moved.mean(axis=1)
        out[f"{duty:.1f}"] = {"min": float(spread.min()), "max": float(spread.max())}
    return out


def lone_pin_overhead(seed: int, moves_mm=(4, 12, 24, 36)) -> list[dict]:
    """What one phase costs beyond its flow time at the least: a single pin (a 1×1 device)
    refreshed from its bottom stop by each move (grouped), against the move over one open
    pin's flow plus an opening and a sealing of its column."""
    flow = refresh_bound.row_flow(open_pins=1, seed=seed)
    out = []
    for mm in moves_mm:
        dev = Device.simulated(rows=1, cols=1, seed=seed)
        dev.set_recording(False)
        seconds = dev.display(np.full((1, 1), mm * 1e-3))["seconds"]
        ideal = mm * 1e-3 / flow.travel_up_m_per_s + 2 * dev.params["adapter"]["switching_time_s"]
        out.append({"move_mm": mm, "seconds": seconds, "ideal_s": ideal, "overhead_s": seconds - ideal})
    return out


def _refresh_from_flat(n: int, target: np.ndarray, seed: int) -> dict:
    """``target`` from flat on an ``n``×``n`` array of the device's pins (grouped), against its
    volume bound: the refresh's time, the bound and their ratio, what sets the bound, the
    largest measured error at the end (mm) and the wall-clock time it took (s)."""
    # The same pins on every grid (the 100×100's device file is the 5×5's regenerated).
    dev = Device.simulated(rows=n, cols=n, seed=seed, device="gt-100x100" if n == 100 else "gt-5x5")
    dev.set_recording(False)
    bound = refresh_bound.volume_bound(np.zeros((n, n)), target, dev.params,
                                       refresh_bound.best_row_flow(cols=n, seed=seed))
    t0 = time.perf_counter()
    result = dev.display(target, timeout_s=max(60.0, 5.0 * bound["seconds"]))
    wall = time.perf_counter() - t0
    return {"n": n, "seconds": result["seconds"], "bound_s": bound["seconds"],
            "ratio": result["seconds"] / bound["seconds"], "limited_by": bound["limited_by"],
            "max_error_mm": result["max_error_m"] * 1e3, "wall_s": wall}


def scaling(seed: int, sizes=SCALING_SIZES) -> list[dict]:
    """The sphere cap from flat on N×N arrays of the device's pins with the grouped schedule,
    against the volume bound of each size (:func:`_refresh_from_flat`)."""
    return [_refresh_from_flat(n, shapes.sphere_cap(n, n), seed) for n in sizes]


#: Size of the study of other shapes at scale.
SHAPES_AT_SCALE_SIZE = 30


def _test_image(folder, n: int):
    """An image to display on an ``n``×``n`` array (a ring and a bar on a dark field), written
    to ``folder / "scale_image.png"`` and read back as heights."""
    from PIL import Image, ImageDraw

    img = Image.new("L", (8 * n, 8 * n), 0)
    draw = ImageDraw.Draw(img)
    draw.ellipse((n, n, 6 * n, 6 * n), outline=255, width=n)
    draw.rectangle((5 * n, 2 * n, 7 * n, 7 * n), fill=160)
    path = folder / "scale_image.png"
    img.save(path)
    return shapes.from_image(path, n, n, low=0.005, high=0.040)


def shapes_at_scale(seed: int, folder, n: int = SHAPES_AT_SCALE_SIZE) -> list[dict]:
    """A random surface and an image from flat on an ``n``×``n`` array (grouped), against
    their volume bounds, as :func:`scaling` does the sphere cap."""
    return [{"shape": name, **_refresh_from_flat(n, target, seed)}
            for name, target in (("random", shapes.random(n, n, seed=1)), ("image", _test_image(folder, n)))]


def hot_area_latency(seed: int, per_pin: bool = False, radius_pins: float = 1.0) -> dict:
    """A flat fingertip descends at 20 mm/s onto the centre of a displayed sphere cap, presses
    3 mm below the cap's top for 1 s and lifts: latency from first contact to the hot area,
    the pins in it, its centroid, and the shape error after release. ``per_pin``: on the
    per-pin-valve layout (:func:`per_pin_device`), the finger on the centre pin only."""
    dev = per_pin_device(seed) if per_pin else Device.simulated(rows=5, cols=5, seed=seed)
    target = shapes.sphere_cap(5, 5)
    dev.display(target.reshape(dev.rows, dev.cols))
    dev.clear_recording()
    top = target[2, 2]
    descend = (0.047 - (top - 0.003)) / 0.02
    t = [0.0, descend, descend + 1.0, descend + 1.2, descend + 2.5]
    h = [0.047, top - 0.003, top - 0.003, 0.047, 0.047]
    centre = (0, 12) if per_pin else (2, 2)
    dev.press(centre, 0.5 if per_pin else radius_pins, height=(t, h))
    dev.run(t[-1])
    rec = dev.recording()
    contact = rec["contact_force_n"].sum(axis=1) > 0
    hot = rec["hot_area"] > 0
    k_contact, k_hot = int(np.argmax(contact)), int(np.argmax(hot.any(axis=1)))
    weight = rec["hot_area_weight_m"][k_hot + 20]
    ys, xs = np.divmod(np.arange(25), 5)
    centroid = (float(np.sum(weight * xs) / weight.sum()), float(np.sum(weight * ys) / weight.sum())) if weight.sum() else None
    return {"latency_s": float(rec["time_s"][k_hot] - rec["time_s"][k_contact]) if hot.any() else None,
            "hot_pins": [int(i) + 1 for i in np.nonzero(hot.any(axis=0))[0]], "centroid_xy": centroid,
            "released": bool(not hot[-1].any()),
            "max_error_after_mm": float(np.max(np.abs(dev.truth().height_m.reshape(5, 5) - target)) * 1e3)}


def _moving_summary(moving: list[dict]) -> str:
    """The fastest asked rate at which each animation still shows every frame complete."""
    parts = []
    for name in dict.fromkeys(r["content"] for r in moving):
        full = [r["fps"] for r in moving if r["content"] == name and r["complete"] == r["frames"]]
        best = min((r for r in moving if r["content"] == name), key=lambda r: r["rms_error_mm"])
        parts.append(f"{name}: every frame complete up to {max(full):g} fps" if full else
                     f"{name}: no rate shows every frame complete")
        parts[-1] += f", least RMS error {best['rms_error_mm']:.2f} mm at {best['fps']:g} fps"
    return ("On the 5×5 matrix drive — " + "; ".join(parts) + ". A refresh of a changed frame costs the column "
            "switching, the settling and the groups one after the other, whatever the change's size, so the "
            "matrix drive shows smooth content at about a frame a second, not the ≈30 fps of shape displays with "
            "a driver per pin.")


def per_pin_device(seed: int = 0) -> Device:
    """The per-pin-valve alternative of the 5×5: every pin on a valve of its own — 25 rows
    of one pin each, one column always open — run by the same controllers. Shapes are the
    5×5's, flattened row-major into its 25×1 layout."""
    return Device.simulated(rows=25, cols=1, seed=seed)


#: Animations of the moving-shapes study, ±5 mm about mid-stroke over 3 s: a wave travelling
#: along x at 0.3 Hz, a cap pulsing at 0.3 Hz, a saddle turning a tenth of a turn per second
#: (none a whole number of cycles per frame at the rates asked).
def _animation(name: str, fps: float, seconds: float = 3.0, n: int = 5) -> np.ndarray:
    ys, xs = np.mgrid[0:n, 0:n] - (n - 1) / 2.0
    frames = []
    for k in range(int(round(seconds * fps))):
        t = k / fps
        if name == "travelling wave":
            h = 0.005 * np.sin(2 * np.pi * (xs / 4.0 - 0.3 * t))
        elif name == "pulsing cap":
            h = 0.005 * np.sin(2 * np.pi * 0.3 * t) * (1.0 - (xs**2 + ys**2) / (2 * ((n - 1) / 2.0) ** 2))
        else:  # turning saddle
            a = 0.2 * np.pi * t
            u, v = xs * np.cos(a) + ys * np.sin(a), -xs * np.sin(a) + ys * np.cos(a)
            h = 0.005 * (u**2 - v**2) / ((n - 1) / 2.0) ** 2
        frames.append(0.024 + h)
    return np.stack(frames)


ANIMATIONS = ("travelling wave", "pulsing cap", "turning saddle")
ANIMATION_FPS = (1.0, 2.0, 5.0, 10.0, 30.0)


def moving_shapes(seed: int, per_pin: bool = False, contents=ANIMATIONS, rates=ANIMATION_FPS) -> list[dict]:
    """Each animation played at each frame rate from its first frame (already displayed):
    frames shown complete, the achieved rate of complete frames, and the true surface's RMS
    and largest error against the frame due."""
    rows = []
    for name in contents:
        for fps in rates:
            dev = per_pin_device(seed) if per_pin else Device.simulated(rows=5, cols=5, seed=seed)
            frames = _animation(name, fps).reshape(-1, dev.rows, dev.cols)
            dev.display(frames[0])
            dev.clear_recording()
            r = dev.play_shapes(frames, fps)
            rows.append({"content": name, "fps": fps, "complete": r["complete"], "frames": r["frames"],
                         "achieved_fps": r["achieved_fps"], "rms_error_mm": r["rms_error_m"] * 1e3,
                         "max_error_mm": r["max_error_m"] * 1e3})
    return rows


def false_contacts(seed: int, seconds: float, device: str | None = None, sample_s: float = 10.0,
                   twin_overrides: dict | None = None) -> dict:
    """A displayed sphere cap left alone for ``seconds`` (recording off): hot areas found
    (false contacts), the largest error of the true surface sampled every ``sample_s``, and
    what keeping the shape cost in valve activity (maintenance passes, column switches,
    row-valve time). ``device`` is a device file (the maintenance threshold is the
    controller's); ``twin_overrides`` set the twin off it (a leakier pin, say)."""
    dev = Device.simulated(rows=5, cols=5, seed=seed, twin_overrides=twin_overrides,
                           **({"device": device} if device else {}))
    target = shapes.sphere_cap(5, 5)
    dev.display(target)
    dev.set_recording(False)
    before = dev.counters()
    worst = 0.0
    for _ in range(int(round(seconds / sample_s))):
        dev.run(sample_s)
        worst = max(worst, float(np.max(np.abs(dev.truth().height_m - target))))
    after = dev.counters()
    moved = {k: after[k] - before[k] for k in ("hot_areas", "maintenances", "column_switches", "row_valve_ticks")}
    return {"seconds": seconds, "false_contacts": moved["hot_areas"], "max_drift_mm": worst * 1e3,
            "final_error_mm": float(np.max(np.abs(dev.truth().height_m - target)) * 1e3),
            "maintenances": moved["maintenances"], "column_switches": moved["column_switches"],
            "row_valve_s": moved["row_valve_ticks"] * dev.period_s,
            "row_valve_fraction": moved["row_valve_ticks"] / (seconds / dev.period_s * dev.rows)}


def _without_maintenance(folder) -> str:
    """The device file with maintenance off, written into the report's folder."""
    from .._devices import load_device_text, with_overrides

    text, _ = load_device_text("gt-5x5")
    path = folder / "gt-5x5-no-maintenance.toml"
    path.write_text(with_overrides(text, {"control.maintain_threshold_m": 0.0}))
    return str(path)


def run(out, seed: int = 0, show_progress: bool = True, idle_s: float = 3600.0, quick: bool = False) -> dict:
    """Run the comparison; write ``report.md``, ``frames.png`` and ``metrics.json``. ``quick``
    leaves the 100×100 refresh out of the scaling study (its bound is still given)."""
    folder = out_dir(out)
    bar = progress(len(SHAPES) * len(SCHEDULES) + 7, "ch7-surface", show_progress)
    results, frames = {}, {}
    params = Device.simulated(rows=5, cols=5, seed=seed).params
    flow = refresh_bound.best_row_flow(cols=5, seed=seed)
    flows = refresh_bound.row_flows(cols=5, seed=seed)
    plans = {}
    for name, make in SHAPES.items():
        target = make()
        flat = np.zeros((5, 5))
        bound = refresh_bound.volume_bound(flat, target, params, flow)
        plans[name] = {"volume_bound_s": bound["seconds"],
                       "matrix_bound": refresh_bound.matrix_bound(flat, target, params, flows),
                       "best_plan": refresh_bound.matrix_bound(flat, target, params, flows, switching_per_phase=True),
                       "grouped_plan": refresh_bound.grouped_ideal(flat, target, params, flows)}
        for schedule in SCHEDULES:
            dev = Device.simulated(rows=5, cols=5, seed=seed)
            start = dev.truth().height_m
            r = dev.display(target, schedule=schedule)
            truth = dev.truth().height_m
            rec = dev.recording()
            results[(name, schedule)] = {"seconds": r["seconds"], "max_error_true_mm": float(np.max(np.abs(truth - target)) * 1e3),
                                         "max_error_measured_mm": r["max_error_m"] * 1e3,
                                         "bound_s": bound["seconds"], "bound_ratio": r["seconds"] / bound["seconds"],
                                         **smoothness(rec, start, target, 5)}
            # Frames of the true surface at five instants of the refresh.
            if schedule in FRAMED:
                ticks = np.linspace(0, len(rec) - 1, 5).astype(int)
                frames[(name, schedule)] = (rec["time_s"][ticks], rec["true_height_m"][ticks].reshape(-1, 5, 5), target)
            bar.update(1)
    touch = hot_area_latency(seed)
    bar.update(1)
    idle = false_contacts(seed, idle_s)
    bar.update(1)
    unkept = false_contacts(seed, idle_s, device=_without_maintenance(folder))
    bar.update(1)
    scale = scaling(seed, SCALING_SIZES if quick else SCALING_SIZES + (LARGE_SIZE,))
    other_shapes = shapes_at_scale(seed, folder) + ([] if quick else shapes_at_scale(seed, folder, LARGE_SIZE))
    big = shapes.sphere_cap(100, 100)
    big_flow = refresh_bound.best_row_flow(cols=100, seed=seed)
    big_bound = refresh_bound.volume_bound(np.zeros((100, 100)), big, params, big_flow)
    big_valves = refresh_bound.valves_for(5.0, np.zeros((100, 100)), big, params, big_flow)
    bar.update(1)
    moving = moving_shapes(seed)
    bar.update(1)
    # The per-pin-valve alternative: the same shapes, the travelling wave, the same touch.
    per_pin = {}
    for name, make in SHAPES.items():
        dev = per_pin_device(seed)
        dev.set_recording(False)
        target = make()
        r = dev.display(target.reshape(25, 1))
        per_pin[name] = {"seconds": r["seconds"],
                         "max_error_true_mm": float(np.abs(dev.truth().height_m.reshape(5, 5) - target).max() * 1e3)}
    per_pin_moving = moving_shapes(seed, per_pin=True, contents=("travelling wave",))
    bar.update(1)
    touch_one = hot_area_latency(seed, radius_pins=0.5)
    touch_per_pin = hot_area_latency(seed, per_pin=True)
    bar.update(1)
    bar.close()

    fig, axes = plt.subplots(len(SHAPES) * len(FRAMED), 6, figsize=(12, 2.0 * len(SHAPES) * len(FRAMED)))
    for k, (name, schedule) in enumerate(frames):
        times, surfaces, target = frames[(name, schedule)]
        row = axes[k]
        for j in range(5):
            row[j].imshow(surfaces[j] * 1e3, origin="lower", vmin=0, vmax=48, cmap="viridis")
            row[j].set_title(f"{times[j]:.2f} s", fontsize=7)
            row[j].axis("off")
        row[5].imshow(target * 1e3, origin="lower", vmin=0, vmax=48, cmap="viridis")
        row[5].set_title("target", fontsize=7)
        row[5].axis("off")
        row[0].text(-1.5, 2, f"{name}\n{schedule}", fontsize=7, ha="right", va="center")
    save_figure(fig, folder / "frames.png")

    rows, bound_rows = [], []
    for name in SHAPES:
        col, grp = results[(name, "column")], results[(name, "grouped")]
        rows.append([name, f"{col['seconds']:.2f}", f"{col['max_error_true_mm']:.2f}", f"{grp['seconds']:.2f}",
                     f"{grp['max_error_true_mm']:.2f}", f"{col['seconds'] / grp['seconds']:.2f}×"])
        every = [results[(name, s)] for s in SCHEDULES]
        bound_rows.append([name, f"{grp['bound_s']:.2f}", *[f"{r['bound_ratio']:.2f}×" for r in every],
                           " / ".join(f"{r['neighbour_step_beyond_m'] * 1e3:.1f}" for r in every),
                           " / ".join(str(r["pins_against_direction"]) for r in every)])
    sharing = row_sharing(seed)
    mismatched = under_model_error(seed)
    lone = lone_pin_overhead(seed)
    plan_rows = []
    for name in SHAPES:
        p, grp = plans[name], results[(name, "grouped")]
        plan_rows.append([name, f"{p['volume_bound_s']:.2f}", f"{p['matrix_bound']['seconds']:.2f}",
                          f"{p['matrix_bound']['seconds'] / p['volume_bound_s']:.2f}×",
                          f"{p['best_plan']['seconds']:.2f} ({len(p['best_plan']['phases'])})",
                          f"{p['grouped_plan']['seconds']:.2f} ({len(p['grouped_plan']['groups'])})",
                          f"{p['grouped_plan']['seconds'] / p['best_plan']['seconds']:.2f}×",
                          f"{grp['seconds']:.2f}", f"{grp['seconds'] / p['grouped_plan']['seconds']:.2f}×",
                          f"{grp['seconds'] / p['matrix_bound']['seconds']:.2f}×"])
    fig, ax = plt.subplots(figsize=(6, 4))
    ns = [r["n"] for r in scale]
    ax.plot(ns, [r["seconds"] for r in scale], "o-", label="grouped (ours)")
    ax.plot(ns, [r["bound_s"] for r in scale], "s--", label="volume bound")
    ax.set_xlabel("array size N (N×N pins)")
    ax.set_ylabel("sphere-cap refresh from flat [s]")
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, folder / "refresh_scaling.png")
    report = [
        "# Thesis 7.3 on the twin: surface refresh", "",
        f"5×5 twin, seed {seed}, every pin starting on its bottom stop; produced by `dclay reproduce ch7-surface`. "
        "Time until the refresh reports done (all pins settled within ±0.5 mm, all columns sealed); error of the "
        "true surface at the end.", "",
        markdown_table(["shape", "thesis [s]", "thesis max error [mm]", "grouped [s]", "grouped max error [mm]", "speed-up"], rows),
        "", "![frames](frames.png)", "",
        "## Against the physical limit", "",
        f"A row valve at the {params['control']['duty_limit'] * 100:.0f} % duty limit passes at most "
        f"{flow.up_m3_per_s * 1e6:.2f} mL/s up and {flow.down_m3_per_s * 1e6:.2f} mL/s down (measured on the twin with "
        f"{flow.open_pins} of its pins open: {flow.travel_up_m_per_s * 1e3:.0f} mm/s of summed pin travel), shared by its "
        "open pins, and connects its channel to the supply or to the sink, never both; the rows work in parallel. "
        "No schedule can then beat the slowest row's volume over that flow (or the whole rise over the supply line's "
        "source valve) plus one opening and one sealing of the column valves: the volume bound "
        "(`digital_clay.refresh_bound`). The smoothness columns give, for thesis / grouped / gradual / "
        "approximate-gradual / planned, the largest height step between neighbouring pins during the refresh beyond the "
        "start's and the target's own, and the pins that moved more than 0.5 mm against their final direction. "
        "The gradual schedules go through four intermediate surfaces, each a grouped refresh: every pin a quarter "
        "of its way each pass (gradual), or the same step, a quarter of the largest move, so that pins of a row with "
        "the same way to go agree (approximate-gradual). They buy a smoother picture with time.", "",
        markdown_table(["shape", "bound [s]", "thesis / bound", "grouped / bound", "gradual / bound",
                        "approx.-gradual / bound", "planned / bound", "extra neighbour step [mm]",
                        "pins against direction"],
                       bound_rows), "",
        "### The matrix drive's own bound, and what a better plan could gain", "",
        "The volume bound lets every row valve run flat out all the time. Through the matrix it cannot always: the "
        "open columns are shared by every row, and a row valve moves all its open pins together. Take a refresh as "
        "phases, each with one set of columns open and each row moving its open pins by one amount, its valve's "
        "flow (measured with 1 … 5 pins open) shared equally by them; over every set of columns, the least total "
        "time is a linear programme (`refresh_bound.matrix_bound`, HiGHS): the matrix bound. Charging the column "
        "valves' switching for every phase turns it into a mixed-integer programme whose answer is the best plan "
        "an optimising planner could execute, in its ideal time (phases in brackets). The grouped schedule's own "
        "plan (its groups, one after another), priced the same way, says how much of the gap is the plan; the "
        "measured refresh over it, how much is the execution (each group's acceleration, approach, settling and "
        "the check pass). All times from flat, with one opening and one sealing (the bounds) or one switching per "
        "phase (the plans).", "",
        markdown_table(["shape", "volume bound [s]", "matrix bound [s]", "matrix / volume", "best plan, ideal [s]",
                        "grouped plan, ideal [s]", "grouped plan / best plan", "grouped measured [s]",
                        "measured / own plan", "measured / matrix bound"], plan_rows), "",
        "The same grouped refreshes with the twin unlike the controllers' model (Coulomb friction "
        f"{MODEL_ERROR['pin.coulomb_friction_n']} N instead of the file's {params['pin']['coulomb_friction_n']} N, "
        f"the row valves' discharge coefficients {MODEL_ERROR['valve.supply_discharge_coeff']} and "
        f"{MODEL_ERROR['valve.sink_discharge_coeff']} instead of {params['valve']['supply_discharge_coeff']} and "
        f"{params['valve']['sink_discharge_coeff']}): the times against the model's bound above.", "",
        markdown_table(["shape", "model = twin [s]", "twin off the model [s]", "its / bound", "largest error [mm]"],
                       [[name, f"{results[(name, 'grouped')]['seconds']:.2f}", f"{r['seconds']:.2f}",
                         f"{r['seconds'] / plans[name]['volume_bound_s']:.2f}×", f"{r['max_error_true_mm']:.2f}"]
                        for name, r in mismatched.items()]), "",
        "What a phase costs beyond its flow time at the least: a lone pin refreshed from its bottom stop "
        "(a 1×1 device, grouped) against its move over one open pin's flow and an opening and a sealing — "
        "the pin takes some 25 ms to reach its speed and as long to stop, and is judged settled after 10 ms "
        "inside the band:", "",
        markdown_table(["move [mm]", "measured [s]", "flow and switching [s]", "overhead [ms]"],
                       [[str(r["move_mm"]), f"{r['seconds']:.3f}", f"{r['ideal_s']:.3f}", f"{r['overhead_s'] * 1e3:.0f}"]
                        for r in lone]), "",
        "The planned schedule executes such a plan (`refresh_bound.plan_refresh`: the phases of the matrix "
        "bound's solution, the grouped groups and the single columns as candidates, each phase charged its "
        f"switching and {refresh_bound.PHASE_OVERHEAD_S * 1e3:.0f} ms for the pins' acceleration, deceleration and "
        "settling; the widest phases first), each phase driving every row on the mean error of its open pins, "
        "then a grouped refresh to the shape corrects what the phases left. Its measured times are in the table "
        "above. It loses to the grouped schedule because the plan's pins do not share a row's flow equally: "
        "with every column open, the five pins of a row travel "
        + ", ".join(f"{100 * v['min']:.0f}–{100 * v['max']:.0f} % apart at {float(d) * 100:.0f} % duty"
                    for d, v in sharing.items())
        + " (standard deviation over mean, per row; friction and orifices differ from pin to pin, and the "
        "calibrated velocity-duty lines, measured one pin at a time, do not predict the split). The grouped "
        "schedule meets the same spread inside a group, but its group's pins have one target row by row and the "
        "row is driven until its lead pin is there; a plan's phase drives each row on the mean of pins bound for "
        "different heights, so every phase leaves each pin off by its share of the spread, phases add to it, "
        "and the correction then redoes, group by group, every column left outside the tolerance.", "",
        "The sphere cap from flat on N×N arrays of the same pins (grouped), against the bound of each size"
        + next((f"; from {r['n']}×{r['n']} on the supply line's source valve, not the row valves, sets the bound:"
                for r in scale if r["limited_by"] == "supply line"), ":"), "",
        markdown_table(["N", "grouped [s]", "bound [s]", "ratio", "bound set by", "largest error [mm]",
                        "simulated at [× real time]"],
                       [[str(r["n"]), f"{r['seconds']:.2f}", f"{r['bound_s']:.2f}", f"{r['ratio']:.2f}×", r["limited_by"],
                         f"{r['max_error_mm']:.2f}", f"{r['seconds'] / r['wall_s']:.2f}"]
                        for r in scale]), "",
        "(The last column is the whole loop, twin and control stack, in virtual time on this machine: the refresh's "
        "simulated seconds over the wall-clock seconds it took.)", "",
        f"Other shapes from flat on {SHAPES_AT_SCALE_SIZE}×{SHAPES_AT_SCALE_SIZE}"
        f"{'' if quick else f' and {LARGE_SIZE}×{LARGE_SIZE}'} (grouped; the image is "
        "`scale_image.png`, black 5 mm, white 40 mm, resampled to the array). Columns of a random surface never agree, "
        "so the grouped schedule refreshes them one by one; the largest error is measured (one reading of every pin, "
        "noise and quantisation included):", "",
        markdown_table(["shape", "N", "grouped [s]", "bound [s]", "ratio", "bound set by", "largest error [mm]"],
                       [[r["shape"], str(r["n"]), f"{r['seconds']:.2f}", f"{r['bound_s']:.2f}", f"{r['ratio']:.2f}×",
                         r["limited_by"], f"{r['max_error_mm']:.2f}"] for r in other_shapes]), "",
        "![refresh time against N](refresh_scaling.png)", "",
        f"A 100×100 array of these pins{'' if any(r['n'] == 100 for r in scale) else ' (its refresh left out: --quick)'}: "
        f"the sphere cap from flat needs at least "
        f"{big_bound['seconds']:.1f} s — {big_bound['rows_s']:.1f} s for its slowest row at "
        f"{big_flow.travel_up_m_per_s * 1e3:.0f} mm/s of summed travel, {big_bound['supply_s']:.1f} s for the whole rise "
        "through the supply's source valve. To refresh it in 5 s, the row valves would need "
        f"{big_valves['row_valve_factor']:.1f}× their orifice ({big_valves['row_valve_area_m2'] * 1e6:.2f} mm²) and the "
        f"source valve {big_valves['source_valve_factor']:.0f}× its own ({big_valves['source_valve_area_m2'] * 1e6:.0f} mm²; "
        "flow taken proportional to area at the same pressures).", "",
        "The thesis' method refreshes one column at a time with P control (its gain must beat the 18 % dead band "
        "inside ±0.5 mm, 450 /m here), waits 50 ms of settling, and switches the column valves one after the other. "
        "The grouped schedule keeps every matrix-drive constraint (one row valve per row, whole columns open or "
        "sealed, valves closed while adapters switch) and gains from three things: columns whose pins agree row by "
        "row are refreshed together; the dead band is compensated, so a pin is driven until it is inside the "
        "tolerance; and sealing one column and opening the next is one switch.", "",
        "## Moving shapes", "",
        "`Device.play_shapes(frames, fps)`: each frame's refresh (grouped) starts when the frame is due and has "
        "until the next one; one not done by then is superseded from wherever the pins are. Three animations of "
        "±5 mm about mid-stroke (`_animation` in this experiment), each from its first frame; complete = frames "
        "whose refresh finished within their period; the errors are the true surface's against the frame due, "
        "over every tick.", "",
        markdown_table(["content", "asked [fps]", "complete", "complete frames per s", "RMS error [mm]",
                        "largest error [mm]"],
                       [[r["content"], f"{r['fps']:g}", f"{r['complete']}/{r['frames']}", f"{r['achieved_fps']:.2f}",
                         f"{r['rms_error_mm']:.2f}", f"{r['max_error_mm']:.2f}"] for r in moving]), "",
        _moving_summary(moving), "",
        "## The per-pin-valve alternative", "",
        "Every pin on a valve of its own (no matrix drive) is, to the same controllers, a device of 25 rows of one "
        "pin each with its one column always open (`per_pin_device`): every pin is driven at once. Same pins, "
        "same valves, same shapes:", "",
        markdown_table(["shape", "matrix, grouped [s]", "per-pin valves [s]", "faster by", "per-pin max error [mm]"],
                       [[name, f"{results[(name, 'grouped')]['seconds']:.2f}", f"{per_pin[name]['seconds']:.2f}",
                         f"{results[(name, 'grouped')]['seconds'] / per_pin[name]['seconds']:.1f}×",
                         f"{per_pin[name]['max_error_true_mm']:.2f}"] for name in SHAPES]), "",
        markdown_table(["travelling wave", *[f"{r['fps']:g} fps" for r in per_pin_moving]], [
            ["matrix: RMS error [mm]", *[f"{r['rms_error_mm']:.2f}" for r in moving if r["content"] == "travelling wave"]],
            ["per-pin: RMS error [mm]", *[f"{r['rms_error_mm']:.2f}" for r in per_pin_moving]],
            ["matrix: complete frames per s", *[f"{r['achieved_fps']:.2f}" for r in moving
                                                if r["content"] == "travelling wave"]],
            ["per-pin: complete frames per s", *[f"{r['achieved_fps']:.2f}" for r in per_pin_moving]]]), "",
        markdown_table(["a finger on the cap's centre pin", "matrix", "per-pin valves"], [
            ["latency, first contact → hot area [ms]",
             *[f"{x['latency_s'] * 1e3:.0f}" if x["latency_s"] is not None else "not detected"
               for x in (touch_one, touch_per_pin)]],
            ["largest shape error after release [mm]",
             *[f"{x['max_error_after_mm']:.2f}" for x in (touch_one, touch_per_pin)]]]), "",
        "The matrix drive needs 2N valves for N² pins (10 here, 200 at 100×100) where per-pin valves need N² "
        "(25, 10 000); what the extra valves buy is the speed-up above, and animations that track.", "",
        "## Hot-area processor (7.3.2)", "",
        "A pin that reached its target counts as touched when its smoothed height is more than 0.5 mm below "
        "the target and sinking faster than 10 mm/s for 5 ticks; the hot columns then open and their pins are "
        "held at the shape (the place where a haptic mode will plug in); when the area is calm for 100 ms the "
        "columns seal again (a refresh interrupted by a touch restarts after it).", "",
        markdown_table(["measure", "value"], [
            ["latency, first contact → hot area [ms]", f"{touch['latency_s'] * 1e3:.0f}" if touch["latency_s"] is not None else "not detected"],
            ["pins in the hot area (ids)", ", ".join(map(str, touch["hot_pins"]))],
            ["centroid (x, y) [pins]", "–" if touch["centroid_xy"] is None else f"({touch['centroid_xy'][0]:.2f}, {touch['centroid_xy'][1]:.2f})"],
            ["released after the finger lifts", "yes" if touch["released"] else "no"],
            ["largest shape error after release [mm]", f"{touch['max_error_after_mm']:.2f}"],
            [f"false contacts in {idle['seconds']:.0f} s of steady state", str(idle["false_contacts"])],
        ]), "",
        "## A shape that keeps", "",
        "Sealed pins sink with the leak. While nothing touches a displayed shape, a column whose pins' "
        "0.5 s average drifted more than `control.maintain_threshold_m` (0.3 mm) from their targets for "
        "0.2 s is refreshed on its own, to half that drift; a touch suspends it. The sphere cap left "
        f"alone for {idle['seconds'] / 60:.0f} minutes (true surface sampled every 10 s):", "",
        markdown_table(["", "largest error [mm]", "at the end [mm]", "maintenance passes", "column switches",
                        "row valves driving [s]", "false contacts"], [
            [name, f"{r['max_drift_mm']:.2f}", f"{r['final_error_mm']:.2f}", str(r["maintenances"]),
             str(r["column_switches"]), f"{r['row_valve_s']:.1f} ({100 * r['row_valve_fraction']:.2f} % of the "
             "time of every row)", str(r["false_contacts"])]
            for name, r in (("with maintenance", idle), ("without", unkept))]), "",
        f"Without it the shape sinks {unkept['max_drift_mm']:.1f} mm in the hour; with it the shape stays "
        f"within {idle['max_drift_mm']:.2f} mm for {idle['maintenances']} passes of about one column each.", "",
    ]
    (folder / "report.md").write_text("\n".join(report) + "\n")
    metrics = {"experiment": "reproduce-ch7-surface", "seed": seed,
               "results": {f"{n}/{s}": v for (n, s), v in results.items()},
               "plans": plans, "row_sharing": sharing, "lone_pin_overhead": lone,
               "grouped_under_model_error": mismatched,
               "hot_area": touch, "steady_state": idle, "steady_state_without_maintenance": unkept,
               "row_flow": {"up_m3_per_s": flow.up_m3_per_s, "down_m3_per_s": flow.down_m3_per_s,
                            "open_pins": flow.open_pins},
               "scaling": scale, "shapes_at_scale": other_shapes, "moving_shapes": moving,
               "bound_100x100": {**big_bound, **big_valves},
               "per_pin": {"refresh": per_pin, "moving_shapes": per_pin_moving,
                           "touch": touch_per_pin, "touch_matrix_one_pin": touch_one}}
    write_metrics(folder, metrics)
    return metrics
