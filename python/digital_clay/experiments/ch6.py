"""Thesis chapter 6 on the twin: the supply line and its pressure control.

* the flow–duty study of the flow valves (Fig. 6.6–6.8): flow against duty for the inlet and
  the outlet pairs, linear above a dead band;
* the water hammer (Fig. 6.9–6.11): the large source and vent valves pulsed at 20 Hz as the
  flow valves were first meant to be, the vent pipe's column hammering at the valve, the force
  a pin pressed on a platform feels, against the micro-valve pairs at 100 Hz;
* the pulse damper (Fig. 6.15–6.18): the line's ripple with both flow valves at 50 % duty,
  with and without the damper, before and after the 10-point running average;
* both controllers side by side (Fig. 6.19–6.24): 15/18/21/23 psi steps (rise, settling,
  overshoot), 1 Hz and 4 Hz sines (amplitude error, phase lag, what is left that is not the
  sine), and the thesis' law with raised gains;
* robustness: every line parameter (volume, damper air, valve flow gains, valve delays, pump
  pressure) off by ±30 % in the twin while the controllers keep the device file's values;
* the refresh disturbance: the 5×5 shows a sphere cap from flat while the line is held at
  18 psi — how far the rows' draw pulls the line off its setpoint;
* the pump lost: how soon the supervisor reports it.
"""

from __future__ import annotations

import itertools

import matplotlib.pyplot as plt
import numpy as np

from .. import shapes
from ..device import Device
from .common import PSI, markdown_table, out_dir, progress, save_figure, write_metrics

CONTROLLERS = {"thesis": "thesis (eq. 6.12–6.15)", "default": "ours (model inversion)"}
STEPS_PSI = (15.0, 18.0, 21.0, 23.0)
SINE_CENTRE_PSI, SINE_AMPLITUDE_PSI = 18.0, 3.0
#: Line parameters swept ±30 % (dotted device-file keys; delays move together).
SWEPT = {
    "line volume": ("supply_line.line_volume_m3",),
    "damper air": ("supply_line.damper_air_volume_m3",),
    "valve flow gain": ("supply_line.micro_valve_discharge_coeff",),
    "valve delays": ("supply_line.micro_valve_opening_delay_s", "supply_line.micro_valve_closing_delay_s"),
    "pump pressure": ("supply.supply_pressure_pa",),
}


def _line(dev: Device, controller: str, setpoint, seconds: float, start_psi: float = 0.0) -> dict:
    """Regulate ``setpoint`` (Pa, or a profile) for ``seconds`` from a line at ``start_psi``."""
    # On the regulator long enough for the supply stage to learn its pressure; then every
    # valve of the line shut (the source valve takes its 5 ms stroke), the line put at the
    # start pressure and left there until the sensor's running average reads it too (a law
    # starts its reference from there).
    dev.run(0.3)
    dev.drive_supply()
    dev.run(0.03)
    dev.reset_supply(start_psi * PSI)
    dev.run(0.05)
    dev.clear_recording()
    dev.set_supply_pressure(setpoint, controller=controller)
    dev.run(seconds)
    rec = dev.recording()
    return {"t": rec["time_s"] - rec["time_s"][0], "p": rec["true_line_pressure_pa"],
            "measured": rec["line_pressure_pa"], "inlet": rec["supply_inlet_duty"],
            "outlet": rec["supply_outlet_duty"]}


def pwm_mean(p, window=10):
    """The line pressure averaged over one PWM period (10 ticks): the 100 Hz ripple of the
    flow valves removed, what a step response is judged on."""
    kernel = np.ones(window) / window
    return np.r_[np.full(window - 1, p[0]), np.convolve(p, kernel, mode="valid")]


#: A step has settled into a band only if it stays there for at least this long at the end, s.
SETTLED_HOLD_S = 1.0


def step_metrics(t, p, target, start=None) -> dict:
    """Rise time 10–90 % (from ``start``, the line's first sample if not given), settling times
    to ±2 % and ±5 % of the setpoint (inf unless the line stays in the band for the last
    :data:`SETTLED_HOLD_S`), overshoot (% of the step), the final error and the swing over the
    last second (Pa), on the PWM-period mean of the line pressure ``p`` (the valves' 100 Hz
    ripple, ±0.35 psi with the damper, is not a response)."""
    start = float(p[0]) if start is None else start
    p = pwm_mean(p)
    span = target - start
    above = np.nonzero(p >= start + 0.9 * span)[0]
    low = np.nonzero(p >= start + 0.1 * span)[0]
    rise = float(t[above[0]] - t[low[0]]) if len(above) and len(low) else float("inf")
    def settling(band):
        outside = np.abs(p - target) > band * target
        if not outside.any():
            return 0.0
        last = float(t[np.nonzero(outside)[0][-1]])
        return float("inf") if last > t[-1] - SETTLED_HOLD_S else last

    settle, settle_5 = settling(0.02), settling(0.05)
    tail = t >= t[-1] - 1.0
    return {"rise_s": rise, "settle_s": settle, "overshoot_pct": float(max(0.0, (p.max() - target) / span * 100)),
            "final_error_pa": float(p[-1] - target), "limit_cycle_pa": float(np.ptp(p[tail])),
            "settle_5pct_s": settle_5}


def sine_metrics(t, p, hz, centre, amplitude, skip_s=1.0) -> dict:
    """Least-squares sine at ``hz`` through the pressure after ``skip_s``: amplitude error (%
    of the asked amplitude), phase lag (deg), and the RMS of what is left (Pa) — large when
    the loop oscillates at its own frequency."""
    keep = t >= skip_s
    tt, pp = t[keep], p[keep]
    basis = np.column_stack([np.ones_like(tt), np.sin(2 * np.pi * hz * tt), np.cos(2 * np.pi * hz * tt)])
    coef, *_ = np.linalg.lstsq(basis, pp, rcond=None)
    amp = float(np.hypot(coef[1], coef[2]))
    lag = float(-np.degrees(np.arctan2(coef[2], coef[1])))
    residual = pp - basis @ coef
    return {"amplitude_error_pct": abs(amp / amplitude - 1) * 100, "phase_lag_deg": lag,
            "residual_rms_pa": float(np.sqrt(np.mean(residual**2))), "centre_error_pa": float(coef[0] - centre)}


def sine_profile(hz, seconds, centre_pa, amplitude_pa, points_per_cycle=50):
    """The ``(times_s, pa)`` profile of a sine."""
    t = np.arange(0.0, seconds, 1.0 / (hz * points_per_cycle))
    return t, centre_pa + amplitude_pa * np.sin(2 * np.pi * hz * t)


def run_step(controller: str, psi: float, seed: int = 0, twin_overrides=None, seconds: float = 10.0, **kw) -> dict:
    """A step of the setpoint from a vented line to ``psi``; the trace and its metrics."""
    dev = Device.simulated(rows=1, cols=1, seed=seed, twin_overrides=twin_overrides, **kw)
    trace = _line(dev, controller, psi * PSI, seconds)
    return {**step_metrics(trace["t"], trace["p"], psi * PSI), "trace": trace}


def run_sine(controller: str, hz: float, seed: int = 0, twin_overrides=None, seconds: float = 3.0,
             centre_psi: float = SINE_CENTRE_PSI, amplitude_psi: float = SINE_AMPLITUDE_PSI, **kw) -> dict:
    """A sine of the setpoint (18 ± 3 psi unless told); the trace and its metrics."""
    dev = Device.simulated(rows=1, cols=1, seed=seed, twin_overrides=twin_overrides, **kw)
    centre, amplitude = centre_psi * PSI, amplitude_psi * PSI
    trace = _line(dev, controller, sine_profile(hz, seconds + 1.0, centre, amplitude), seconds, start_psi=centre_psi)
    return {**sine_metrics(trace["t"], trace["p"], hz, centre, amplitude), "trace": trace}


def flow_duty(seed: int = 0) -> dict:
    """Flow of each flow-valve pair against duty at the full regulator-to-vent drop: the inlet
    with the vent valve open (line ≈ 0 psi), the outlet with the source valve open (line ≈ the
    regulator's pressure); each point the flow meter's volume over 0.5 s after 0.2 s."""
    duties = np.round(np.arange(0.0, 1.0001, 0.05), 3)
    out = {}
    for side in ("inlet", "outlet"):
        flows = []
        for d in duties:
            dev = Device.simulated(rows=1, cols=1, seed=seed)
            if side == "inlet":
                dev.drive_supply(inlet=float(d), vent=True)
            else:
                dev.drive_supply(outlet=float(d), source=True)
            dev.run(0.2)
            before = dev.supply_flow_volumes()[0 if side == "inlet" else 1]
            dev.run(0.5)
            flows.append((dev.supply_flow_volumes()[0 if side == "inlet" else 1] - before) / 0.5)
        flows = np.array(flows)
        top = flows.max()
        moving = np.nonzero(flows > 0.02 * top)[0]
        full = np.nonzero(flows >= 0.98 * top)[0]
        dead_band = float(duties[moving[0] - 1]) if len(moving) and moving[0] > 0 else 0.0
        saturation = float(duties[full[0]]) if len(full) else 1.0
        linear = (duties > dead_band + 0.04) & (duties < saturation - 0.04)
        slope, intercept = np.polyfit(duties[linear], flows[linear], 1)
        fit = slope * duties[linear] + intercept
        r2 = 1 - np.sum((flows[linear] - fit) ** 2) / np.sum((flows[linear] - flows[linear].mean()) ** 2)
        out[side] = {"duty": duties.tolist(), "flow_ml_s": (flows * 1e6).tolist(), "dead_band": dead_band,
                     "saturation": saturation, "max_flow_ml_s": float(top * 1e6), "linear_r2": float(r2),
                     "zero_flow_duty": float(-intercept / slope)}
    return out


#: Cases of the water-hammer study: (source duty, vent duty, flow-valve duties, twin
#: overrides). The large valves at 20 Hz (Fig. 6.8's frequency), the source at the start of
#: each period and the vent at its end; the flow valves at their 100 Hz. Section 6.1.4 gives
#: the line's fluctuation at 50 % duty: 27 psi with the large valves, 11 psi with the pairs.
HAMMER_CASES = {
    "large valves: source pulsed, vent shut": (0.5, 0.0, None, {}),
    "large valves: both at 50 %": (0.5, 0.5, None, {}),
    "the same, vent valve on the line (no pipe)": (0.5, 0.5, None, {"supply_line.vent_pipe_length_m": 0.0}),
    "micro pairs: both at 50 %": (0.0, 0.0, (0.5, 0.5), {}),
}
HAMMER_PWM_HZ = 20.0


def water_hammer(seed: int = 0, seconds: float = 1.0, settle_s: float = 0.5) -> dict:
    """Fig. 6.9–6.11 without the damper (it came later): the line pressure at the sensor, the
    pressure at the vent valve's end of its pipe, and the force of a pin held up against a
    platform 10 mm above its bottom with its row valve wide open to the line, over ``seconds``
    after ``settle_s`` of pulsing."""
    out = {}
    ticks = int(round(1e3 / HAMMER_PWM_HZ))
    for name, (source, vent, flow, extra) in HAMMER_CASES.items():
        dev = Device.simulated(rows=1, cols=1, seed=seed,
                               twin_overrides={"supply_line.damper_air_volume_m3": 0.0, **extra})
        dev.set_environment((0, 0), "stop", height=0.010)
        dev.open_loop([1.0], [True])
        dev.run(0.5)
        if flow is not None:
            dev.drive_supply(inlet=flow[0], outlet=flow[1])
            dev.run(settle_s)
            dev.clear_recording()
            dev.run(seconds)
        else:
            on_source, on_vent = round(source * ticks), round(vent * ticks)
            periods = int(round(settle_s * HAMMER_PWM_HZ))
            for k in range(periods + int(round(seconds * HAMMER_PWM_HZ))):
                if k == periods:
                    dev.clear_recording()
                for phase in range(ticks):
                    dev.drive_supply(source=phase < on_source, vent=phase >= ticks - on_vent)
                    dev.run(dev.period_s)
        rec = dev.recording()
        line, valve, force = (rec["true_line_pressure_pa"], rec["true_vent_valve_pressure_pa"],
                              rec["contact_force_n"][:, 0])
        pump = dev.params["supply"]["supply_pressure_pa"]
        out[name] = {"line_mean_psi": float(line.mean() / PSI), "line_ptp_psi": float(np.ptp(line) / PSI),
                     "line_min_psi": float(line.min() / PSI),
                     "valve_end_max_psi": float(valve.max() / PSI), "valve_end_min_psi": float(valve.min() / PSI),
                     "regulator_psi": float(pump / PSI),
                     "force_mean_n": float(force.mean()), "force_ptp_n": float(np.ptp(force)),
                     "trace": {"t": rec["time_s"] - rec["time_s"][0], "line": line, "valve": valve, "force": force}}
    return out


def ripple(seed: int = 0) -> dict:
    """Both flow valves at 50 % duty, the source valve shut (Fig. 6.15): the line's ripple
    (peak to peak over the last second) true, measured, and after the 10-point running
    average, with the damper and without it."""
    out = {}
    for name, overrides in (("with damper", None), ("without damper", {"supply_line.damper_air_volume_m3": 0.0})):
        dev = Device.simulated(rows=1, cols=1, seed=seed, twin_overrides=overrides)
        dev.drive_supply(inlet=0.5, outlet=0.5)
        dev.run(2.0)
        dev.clear_recording()
        dev.run(1.0)
        rec = dev.recording()
        n = int(dev.params["supply_control"]["running_average_points"])
        averaged = np.convolve(rec["line_pressure_pa"], np.ones(n) / n, mode="valid")
        out[name] = {"mean_psi": float(rec["true_line_pressure_pa"].mean() / PSI),
                     "true_ripple_psi": float(np.ptp(rec["true_line_pressure_pa"]) / PSI),
                     "measured_ripple_psi": float(np.ptp(rec["line_pressure_pa"]) / PSI),
                     "averaged_ripple_psi": float(np.ptp(averaged) / PSI),
                     "trace": {"t": rec["time_s"] - rec["time_s"][0], "p": rec["true_line_pressure_pa"],
                               "measured": rec["line_pressure_pa"],
                               "averaged": np.r_[np.full(n - 1, np.nan), averaged]}}
    return out


def _off_model(seed: int, factors: dict[str, float]) -> dict:
    """The model-based law with the twin's line parameters scaled by ``factors`` (a name of
    :data:`SWEPT` to its factor) while the controller keeps the device file's: a 15 psi step
    and 1 Hz / 4 Hz sines. With the pump 30 % down (17.5 psi) the 18 ± 3 psi sine is above
    what the regulator can feed, so such cases track 14.5 ± 2 psi instead."""
    base = Device.simulated(rows=1, cols=1).params
    overrides = {}
    for name, factor in factors.items():
        for key in SWEPT[name]:
            section, field = key.split(".")
            overrides[key] = base[section][field] * factor
    step = run_step("default", 15.0, seed, overrides, seconds=2.0)
    sine = {"centre_psi": 14.5, "amplitude_psi": 2.0} if factors.get("pump pressure", 1.0) < 1 else {}
    sines = {hz: run_sine("default", hz, seed, overrides, seconds=2.0, **sine) for hz in (1.0, 4.0)}
    return {"sine": sine or {"centre_psi": SINE_CENTRE_PSI, "amplitude_psi": SINE_AMPLITUDE_PSI},
            "settle_s": step["settle_s"], "overshoot_pct": step["overshoot_pct"], "rise_s": step["rise_s"],
            "sine_1hz_error_pct": sines[1.0]["amplitude_error_pct"],
            "sine_4hz_error_pct": sines[4.0]["amplitude_error_pct"],
            "residual_4hz_psi": sines[4.0]["residual_rms_pa"] / PSI}


def robustness(seed: int = 0) -> list[dict]:
    """Each line parameter of :data:`SWEPT` ±30 % off in the twin only, one at a time."""
    return [{"parameter": name, "factor": factor, **_off_model(seed, {name: factor})}
            for name in SWEPT for factor in (0.7, 1.3)]


def robustness_corners(seed: int = 0) -> list[dict]:
    """Every line parameter of :data:`SWEPT` ±30 % off at once: all 2⁵ corners."""
    rows = []
    for corner in itertools.product((0.7, 1.3), repeat=len(SWEPT)):
        factors = dict(zip(SWEPT, corner))
        rows.append({"factors": factors, **_off_model(seed, factors)})
    return rows


def refresh_disturbance(seed: int = 0, setpoint_psi: float = 18.0) -> dict:
    """The 5×5 shows a sphere cap from flat while the line is held at ``setpoint_psi`` by each
    controller (and, for comparison, left on its regulator): the line's largest deviation."""
    out = {}
    for controller in ("default", "thesis", "regulator"):
        dev = Device.simulated(rows=5, cols=5, seed=seed)
        if controller != "regulator":
            dev.set_supply_pressure(setpoint_psi * PSI, controller=controller)
            dev.run(3.0)
        target = setpoint_psi * PSI if controller != "regulator" else dev.truth().line_pressure_pa
        dev.clear_recording()
        result = dev.display(shapes.sphere_cap(5, 5))
        rec = dev.recording()
        p = rec["true_line_pressure_pa"]
        out[controller] = {"max_deviation_psi": float(np.max(np.abs(p - target)) / PSI),
                           "refresh_s": result["seconds"], "max_error_mm": result["max_error_m"] * 1e3,
                           "trace": {"t": rec["time_s"] - rec["time_s"][0], "p": p}}
    return out


def pump_loss(seed: int = 0) -> dict:
    """The pump lost while the line sits on its regulator: when the supervisor says so."""
    dev = Device.simulated(rows=1, cols=1, seed=seed)
    dev.run(0.2)
    dev.set_pump_lost(True)
    dev.clear_recording()
    dev.run(2.0)
    rec = dev.recording()
    lost = rec["supply_lost"] > 0
    under = rec["line_pressure_pa"] < dev.params["supply_line"]["holding_pressure_pa"]
    return {"reported": bool(lost.any()),
            "under_holding_after_s": float(rec["time_s"][np.argmax(under)] - rec["time_s"][0]) if under.any() else None,
            "reported_after_s": float(rec["time_s"][np.argmax(lost)] - rec["time_s"][0]) if lost.any() else None}


def _plot_steps(folder, steps, raised=None):
    """Both laws' steps over the 10 s (top) and their first half second (bottom), where ours
    does all it does; the thesis' law with raised gains dashed beside its 15 psi step."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharey=True)
    for col, (controller, label) in enumerate(CONTROLLERS.items()):
        for row, span in enumerate((None, 0.5)):
            ax = axes[row, col]
            for psi in STEPS_PSI:
                tr = steps[controller][psi]["trace"]
                ax.plot(tr["t"], tr["p"] / PSI, lw=0.9, label=f"{psi:.0f} psi")
                ax.axhline(psi, color="0.8", lw=0.8)
            if controller == "thesis" and raised is not None:
                ax.plot(raised["trace"]["t"], raised["trace"]["p"] / PSI, "k--", lw=0.7,
                        label="15 psi, gains raised (Fig. 6.23)")
            ax.set_title(label if span is None else f"{label}: the first {span:g} s")
            if span is not None:
                ax.set_xlim(0, span)
            ax.set_xlabel("time [s]")
            ax.grid(alpha=0.3)
        axes[0, col].legend(fontsize=7, loc="lower right")
    for row in range(2):
        axes[row, 0].set_ylabel("line pressure [psi]")
    return save_figure(fig, folder / "fig6_20_6_21_steps.png")


def _plot_sines(folder, sines):
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharey=True)
    for row, hz in enumerate((1.0, 4.0)):
        for col, (controller, label) in enumerate(CONTROLLERS.items()):
            tr = sines[controller][hz]["trace"]
            t_ref, p_ref = sine_profile(hz, tr["t"][-1] + 1.0, SINE_CENTRE_PSI * PSI, SINE_AMPLITUDE_PSI * PSI)
            ax = axes[row, col]
            ax.plot(t_ref, p_ref / PSI, color="0.6", lw=1, label="setpoint")
            ax.plot(tr["t"], tr["p"] / PSI, label="line")
            ax.set_xlim(0, tr["t"][-1])
            ax.set_title(f"{label}, {hz:.0f} Hz")
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel("line pressure [psi]")
            if row == 1:
                ax.set_xlabel("time [s]")
    axes[0, 1].legend()
    return save_figure(fig, folder / "fig6_22_6_24_sines.png")


def _plot_flow_duty(folder, study):
    fig, ax = plt.subplots(figsize=(6, 4))
    for (side, s), marker in zip(study.items(), ("o", "x")):
        duty = np.array(s["duty"])
        ax.plot(duty * 100, s["flow_ml_s"], marker, label=f"{side} pair")
        zero, flows = s["zero_flow_duty"], np.array(s["flow_ml_s"])
        linear = (duty > zero) & (flows < 0.9 * s["max_flow_ml_s"])
        slope = np.polyfit(duty[linear], flows[linear], 1)[0]
        ax.plot([zero * 100, 100], [0, slope * (1 - zero)], "--", lw=0.8, label=f"{side}: linear fit")
    ax.set_xlabel("PWM duty [%]")
    ax.set_ylabel("flow [mL/s]")
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, folder / "fig6_6_flow_duty.png")


def _plot_ripple(folder, rip):
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, (name, r) in zip(axes, rip.items()):
        tr = r["trace"]
        ax.plot(tr["t"], tr["p"] / PSI, lw=0.8, label="line (true)")
        ax.plot(tr["t"], tr["measured"] / PSI, lw=0.6, alpha=0.7, label="sensor (before the average)")
        ax.plot(tr["t"], tr["averaged"] / PSI, lw=1.5, label="10-point running average")
        ax.set_title(name)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("line pressure [psi]")
        ax.set_xlim(0, 0.3)
        ax.grid(alpha=0.3)
    axes[0].legend()
    return save_figure(fig, folder / "fig6_15_6_18_ripple.png")


def _hammer_text(hammer) -> list[str]:
    """What the water-hammer table shows, in words, with its numbers."""
    shut, pulsed, bare, micro = (hammer[k] for k in HAMMER_CASES)
    return [
        "The large vent valve sits at the end of a pipe (`vent_pipe_*` in `[supply_line]`; its "
        "sizes are assumed, the thesis gives none). Each time it opens, the valve end falls to the "
        "vent and the oil column is jerked into motion; it keeps running after the source shuts "
        f"and pulls the line down to {pulsed['line_min_psi']:.1f} psi, below the vent's 0 (the "
        "\"massive pressure drop\" of section 6.1.3). Each time the vent shuts, the column piles up "
        f"at the valve: {pulsed['valve_end_max_psi'] - pulsed['regulator_psi']:.1f} psi over the "
        f"{pulsed['regulator_psi']:.0f} psi regulator there. The line swings "
        f"{pulsed['line_ptp_psi']:.1f} psi peak to peak against the thesis' 27 psi; the same valve on "
        f"the line, without the column, could swing only between the vent and the regulator "
        f"({bare['line_ptp_psi']:.1f} psi). The micro pairs at the same duties swing "
        f"{micro['line_ptp_psi']:.1f} psi (the thesis: 11), and the damper (next section) takes that "
        "down. Pulsing the source with the vent shut moves nothing "
        f"({shut['line_ptp_psi']:.2f} psi), as the thesis found. What the twin does not show: the hammer "
        "reaching the line as spikes above the regulator (the line's own peak stays at the regulator; the "
        "overshoot is at the valve), nor pins shaken harder by the hammer than by the valve without its pipe "
        "(see the force column).",
        "",
        "The pin force (Fig. 6.11) is that of a pin held up against a platform 10 mm above its "
        f"bottom with its row valve wide open: it swings {pulsed['force_ptp_n']:.2f} N peak to peak "
        f"under the large valves and {micro['force_ptp_n']:.2f} N under the micro pairs. Where the "
        "line falls under what holds the pin there, the pin leaves the platform and the force "
        "drops to 0; when the line comes back the pin is thrown against the platform again (the "
        f"{bare['force_ptp_n']:.2f} N spikes of the valve without its pipe, whose line comes back "
        "sharper). The lumped column (one inertance, one compliance, laminar friction) "
        "gives the hammer's mechanism and size, not the pipe's travelling waves, nor the air the "
        "thesis found in its line.",
    ]


def _plot_hammer(folder, hammer):
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for name, h in hammer.items():
        tr = h["trace"]
        (line,) = axes[0].plot(tr["t"], tr["line"] / PSI, lw=1.0, label=f"{name}: line")
        if np.ptp(tr["valve"] - tr["line"]) > 0.01 * PSI:
            axes[0].plot(tr["t"], tr["valve"] / PSI, lw=0.8, ls="--", color=line.get_color(),
                         label=f"{name}: at the vent valve")
        axes[1].plot(tr["t"], tr["force"], lw=1.0, color=line.get_color(), label=name)
    axes[1].legend(fontsize=7, loc="upper right")
    axes[0].set_ylabel("pressure [psi]")
    axes[0].set_title("Pulsing the large valves at 20 Hz against the micro pairs at 100 Hz (no damper)")
    axes[0].legend(fontsize=7, loc="lower left")
    axes[1].set_ylabel("pin force on the platform [N]")
    axes[1].set_xlabel("time [s]")
    axes[1].set_xlim(0, 0.2)
    for ax in axes:
        ax.grid(alpha=0.3)
    return save_figure(fig, folder / "fig6_9_6_11_water_hammer.png")


def _plot_refresh(folder, dist, setpoint_psi=18.0):
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, d in dist.items():
        tr = d["trace"]
        ax.plot(tr["t"], tr["p"] / PSI, label=f"{name}: ±{d['max_deviation_psi']:.2f} psi")
    ax.axhline(setpoint_psi, color="0.7", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("line pressure [psi]")
    ax.set_title(f"5×5 sphere-cap refresh from flat, the line held at {setpoint_psi:g} psi\n"
                 "(regulator: the line left on its regulator, for comparison)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, folder / "fig6_refresh_disturbance.png")


def _fmt(x, digits=3):
    return "∞" if x == float("inf") else f"{x:.{digits}g}"


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Run the chapter and write ``report.md``, its figures and ``metrics.json``."""
    folder = out_dir(out)
    bar = progress(9, "ch6", show_progress)
    study = flow_duty(seed)
    bar.update(1)
    hammer = water_hammer(seed)
    bar.update(1)
    rip = ripple(seed)
    bar.update(1)
    steps = {c: {psi: run_step(c, psi, seed) for psi in STEPS_PSI} for c in CONTROLLERS}
    bar.update(1)
    sines = {c: {hz: run_sine(c, hz, seed) for hz in (1.0, 4.0)} for c in CONTROLLERS}
    bar.update(1)
    # The thesis' law with its gains raised (Fig. 6.23): K_ff 4.5, K_P ×3, on the same twin.
    dev = Device.simulated(rows=1, cols=1, seed=seed, device=_raised_gains_device(folder))
    trace = _line(dev, "thesis", 15.0 * PSI, 10.0)
    raised = {**step_metrics(trace["t"], trace["p"], 15.0 * PSI), "trace": trace}
    bar.update(1)
    sweep = robustness(seed)
    corners = robustness_corners(seed)
    bar.update(1)
    dist = refresh_disturbance(seed)
    bar.update(1)
    loss = pump_loss(seed)
    bar.update(1)
    bar.close()

    figures = [_plot_flow_duty(folder, study), _plot_ripple(folder, rip), _plot_steps(folder, steps, raised),
               _plot_sines(folder, sines), _plot_refresh(folder, dist), _plot_hammer(folder, hammer)]
    strip = lambda d: {k: v for k, v in d.items() if k != "trace"}  # noqa: E731
    nominal = {"step_15psi": strip(steps["default"][15.0]), "sine_1hz": strip(sines["default"][1.0]),
               "sine_4hz": strip(sines["default"][4.0])}
    judged = ("settle_s", "overshoot_pct", "sine_1hz_error_pct", "sine_4hz_error_pct")
    worst = {k: max(r[k] for r in sweep) for k in judged}
    worst_corners = {k: max(r[k] for r in corners) for k in judged}
    metrics = {
        "flow_duty": study,
        "water_hammer": {k: strip(v) for k, v in hammer.items()},
        "ripple": {k: strip(v) for k, v in rip.items()},
        "steps": {c: {f"{psi:.0f}": strip(v) for psi, v in s.items()} for c, s in steps.items()},
        "sines": {c: {f"{hz:.0f}": strip(v) for hz, v in s.items()} for c, s in sines.items()},
        "thesis_raised_gains": strip(raised),
        "robustness": sweep,
        "robustness_worst": worst,
        "robustness_corners": corners,
        "robustness_corners_worst": worst_corners,
        "robustness_nominal": nominal,
        "refresh_disturbance": {k: strip(v) for k, v in dist.items()},
        "pump_loss": loss,
    }
    write_metrics(folder, metrics)

    step_rows = [[f"{psi:.0f}", CONTROLLERS[c], _fmt(steps[c][psi]["rise_s"]), _fmt(steps[c][psi]["settle_s"]),
                  _fmt(steps[c][psi]["settle_5pct_s"]), f"{steps[c][psi]['overshoot_pct']:.1f}",
                  f"{steps[c][psi]['limit_cycle_pa'] / PSI:.2f}"]
                 for psi in STEPS_PSI for c in CONTROLLERS]
    sine_rows = [[f"{hz:.0f}", CONTROLLERS[c], f"{sines[c][hz]['amplitude_error_pct']:.1f}",
                  f"{sines[c][hz]['phase_lag_deg']:.0f}", f"{sines[c][hz]['centre_error_pa'] / PSI:+.2f}",
                  f"{sines[c][hz]['residual_rms_pa'] / PSI:.2f}"]
                 for hz in (1.0, 4.0) for c in CONTROLLERS]
    sweep_rows = [[r["parameter"], f"{r['factor']:.1f}×", _fmt(r["rise_s"]), _fmt(r["settle_s"]),
                   f"{r['overshoot_pct']:.1f}", f"{r['sine_1hz_error_pct']:.1f}", f"{r['sine_4hz_error_pct']:.1f}"]
                  for r in sweep]
    # The corners that come nearest each limit.
    nearest = sorted({max(range(len(corners)), key=lambda i, k=k: corners[i][k]) for k in judged})
    corner_rows = [[", ".join(f"{name} {f:.1f}×" for name, f in r["factors"].items()), _fmt(r["rise_s"]),
                    _fmt(r["settle_s"]), f"{r['overshoot_pct']:.1f}", f"{r['sine_1hz_error_pct']:.1f}",
                    f"{r['sine_4hz_error_pct']:.1f}"]
                   for r in (corners[i] for i in nearest)]
    lines = [
        "# Thesis chapter 6 on the twin: the supply line and its pressure control", "",
        "Every number below is measured on the twin by `dclay reproduce ch6` (seed "
        f"{seed}); the line's sizes not in the thesis are calibrated to its Fig. 6.20 "
        "(`devices/gt-5x5.toml`, `[supply_line]`).", "",
        "## Flow–duty study (Fig. 6.6–6.8)", "",
        f"![flow against duty]({figures[0].name})", "",
        markdown_table(["pair", "dead band [%]", "saturation [%]", "max flow [mL/s]", "r² of the linear part"],
                       [[s, f"{v['dead_band'] * 100:.0f}", f"{v['saturation'] * 100:.0f}", f"{v['max_flow_ml_s']:.1f}",
                         f"{v['linear_r2']:.4f}"] for s, v in study.items()]), "",
        "The model-based law inverts this line (dead band and saturation in "
        "`[supply_control]`). The 10-point running average spans exactly one 100 Hz PWM period, "
        "so it removes the flow valves' ripple whatever the damper: the damper is there for the "
        "line the rows see, not for the sensor.", "",
        "## The water hammer of the large valves (Fig. 6.9–6.11)", "",
        f"![water hammer]({figures[5].name})", "",
        markdown_table(["pulsed", "line mean [psi]", "line [psi p-p]", "at the vent valve [psi, min–max]",
                        "pin force mean [N]", "pin force [N p-p]"],
                       [[k, f"{v['line_mean_psi']:.1f}", f"{v['line_ptp_psi']:.2f}",
                         f"{v['valve_end_min_psi']:.1f}–{v['valve_end_max_psi']:.1f}",
                         f"{v['force_mean_n']:.2f}", f"{v['force_ptp_n']:.2f}"] for k, v in hammer.items()]), "",
        *_hammer_text(hammer), "",
        "## The pulse damper and the running average (Fig. 6.15–6.18)", "",
        f"![ripple]({figures[1].name})", "",
        markdown_table(["line", "mean [psi]", "ripple true [psi p-p]", "measured [psi p-p]",
                        "10-point average [psi p-p]"],
                       [[k, f"{v['mean_psi']:.1f}", f"{v['true_ripple_psi']:.2f}", f"{v['measured_ripple_psi']:.2f}",
                         f"{v['averaged_ripple_psi']:.2f}"] for k, v in rip.items()]), "",
        "## Steps (Fig. 6.20–6.21)", "",
        f"![steps]({figures[2].name})", "",
        markdown_table(["setpoint [psi]", "controller", "rise 10–90 % [s]", "settling ±2 % [s]",
                        "settling ±5 % [s]", "overshoot [%]", "swing at the end [psi p-p]"], step_rows), "",
        "Settling is judged on the PWM-period mean of the line (the valves' own 100 Hz ripple is "
        "not a response) over 10 s; the last column is what the mean still swings by in the last "
        "second. Every step starts from a vented line held with its valves shut (so that the "
        "sensor's running average reads it too). The thesis' law rises as Fig. 6.20 does "
        f"(≈0.25 s) and settles to ±5 % in {_fmt(steps['thesis'][15.0]['settle_5pct_s'])} s at 15 psi (the figure: "
        "≈2–2.5 s). Its integral runs on every error, as eq. 6.13 writes it: it winds up while the "
        "line rises, so the outlet stays shut past the setpoint until the overshoot has unwound "
        "it. It never holds ±2 %: its outlet is on/off about the setpoint (eq. 6.14), and with "
        "the flow valve's dead band that leaves a limit cycle of ±2–3 % — the low stability margin "
        "its section 6.2 reports. Ours eases its reference into the setpoint (the valves and the "
        "sensor's average answer ≈10 ms late), keeps a small bias flow through both valves so "
        "that neither shuts and reopens at its dead band, and settles to ±2 % for good.", "",
        "Two features of the thesis' traces: after some 6 s its outlet duty reaches its clamp (the "
        "inlet's duty, eq. 6.15), and its mean and swing step up a little and stay; the 23 psi step "
        "runs into the 25 psi regulator, which clips its overshoot.", "",
        "The thesis' law with raised gains (K_ff 4.5, K_P ×3, Fig. 6.23, dashed in the figure): "
        + (f"settled to ±5 % in {_fmt(raised['settle_5pct_s'])} s" if raised["settle_5pct_s"] < 9.0
           else "never settles to ±5 % in 10 s")
        + f", a sustained oscillation of {raised['limit_cycle_pa'] / PSI:.2f} psi peak to peak at the end, "
        f"{raised['limit_cycle_pa'] / steps['thesis'][15.0]['limit_cycle_pa']:.1f}× that at the thesis' gains. On this "
        "twin the law does not diverge — the valves' saturation bounds the oscillation — so \"unstable\" here means "
        "an oscillation that does not die out and grows with the gains, and at 4 Hz (below) a sine whose amplitude "
        "the law no longer follows.", "",
        "## Sines (Fig. 6.22, 6.24)", "",
        f"![sines]({figures[3].name})", "",
        markdown_table(["frequency [Hz]", "controller", "amplitude error [%]", "phase lag [deg]",
                        "centre offset [psi]", "what is not the sine, RMS [psi]"], sine_rows), "",
        "## Robustness: the twin's line ±30 % off the controller's model (ours)", "",
        "One parameter at a time:", "",
        markdown_table(["parameter", "factor", "rise [s]", "settling [s]", "overshoot [%]", "1 Hz error [%]",
                        "4 Hz error [%]"], sweep_rows), "",
        "With the pump 30 % down (17.5 psi) the sines track 14.5 ± 2 psi: 18 ± 3 psi is above what "
        "that regulator can feed, whatever the controller.", "",
        f"Worst case one at a time: settling {_fmt(worst['settle_s'])} s, overshoot {worst['overshoot_pct']:.1f} %, "
        f"sine amplitude error {worst['sine_1hz_error_pct']:.1f} % at 1 Hz and {worst['sine_4hz_error_pct']:.1f} % "
        f"at 4 Hz (nominal: {_fmt(nominal['step_15psi']['settle_s'])} s, {nominal['step_15psi']['overshoot_pct']:.1f} %, "
        f"{nominal['sine_1hz']['amplitude_error_pct']:.1f} %, {nominal['sine_4hz']['amplitude_error_pct']:.1f} %).", "",
        f"All of them off at once, every one of the {len(corners)} corners: worst settling "
        f"{_fmt(worst_corners['settle_s'])} s, overshoot {worst_corners['overshoot_pct']:.1f} %, sine amplitude error "
        f"{worst_corners['sine_1hz_error_pct']:.1f} % at 1 Hz and {worst_corners['sine_4hz_error_pct']:.1f} % at 4 Hz "
        "(`metrics.json` has them all). The corners that come nearest each limit:", "",
        markdown_table(["corner", "rise [s]", "settling [s]", "overshoot [%]", "1 Hz error [%]", "4 Hz error [%]"],
                       corner_rows), "",
        "## The rows' draw: a 5×5 refresh at 18 psi", "",
        f"![refresh disturbance]({figures[4].name})", "",
        markdown_table(["line", "largest deviation [psi]", "refresh to ±0.5 mm [s]", "largest pin error [mm]"],
                       [[k, f"{v['max_deviation_psi']:.2f}", f"{v['refresh_s']:.2f}", f"{v['max_error_mm']:.2f}"]
                        for k, v in dist.items()]), "",
        "## The pump lost", "",
        f"The line fell under the holding pressure {_fmt(loss['under_holding_after_s'] or float('inf'))} s after the "
        f"pump was lost; the supervisor reported it {_fmt(loss['reported_after_s'] or float('inf'))} s after.", "",
    ]
    (folder / "report.md").write_text("\n".join(lines) + "\n")
    return metrics


def _raised_gains_device(folder):
    """The device file with the thesis' gains raised (Fig. 6.23: K_ff 4.5, K_P ×3), written
    into the report's folder; returns its path."""
    from .._devices import load_device_text, with_overrides

    text, _ = load_device_text("gt-5x5")
    text = with_overrides(text, {"supply_control.thesis_kff_percent_per_psi": 4.5,
                                 "supply_control.thesis_kp_percent": 0.06})
    path = folder / "gt-5x5-thesis-raised-gains.toml"
    path.write_text(text)
    return path
