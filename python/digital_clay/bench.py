"""Benchmark: twin throughput against the straightforward numpy implementation.

Runs the Rust twin alone (stepped directly, no loop) and the numpy baseline
(:class:`digital_clay.reference.NumpyTwin`, the same model, fixed-step RK4 vectorised over
pins) in the same process on the same duty profile, for 1 pin and 25 independent pins, and
prints pin-steps per second (one pin advanced by one 1 ms tick), × real time, and their ratio;
then the whole loop in virtual time (twin + cell controller) for reference, and the wall-clock
loop for a few seconds with its timing jitter, and the 5×5 wall-clock loop alone against the
same loop with a 60 Hz telemetry consumer (what the server adds per client), and the frame
rate a WebSocket client of a real ``dclay serve`` receives at 30 and 60 Hz.

    python -m digital_clay.bench [--seconds S] [--json PATH] [--scaling-only | --websocket-only]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from .device import Device
from .reference import NumpyTwin, PinConstants


def _profile(pins: int, ticks: int, period: float) -> np.ndarray:
    t = np.arange(ticks)[:, None] * period
    phase = np.linspace(0, np.pi, pins)[None, :]
    return 0.6 * np.sin(2 * np.pi * 2.0 * t + phase)


def _best_of(repeats: int, fn) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def measure(pins: int, twin_seconds: float, baseline_seconds: float) -> dict:
    """Pin-steps per second of the Rust twin and of the numpy baseline for ``pins`` pins."""
    dev = Device.simulated(rows=pins, cols=1, seed=0)
    dev.set_recording(False)
    period = dev.period_s
    substeps = dev.params["loop"]["twin_substeps_per_tick"]
    twin_ticks = int(round(twin_seconds / period))
    profile = _profile(pins, twin_ticks, period)

    flat = profile.ravel().tolist()

    def run_twin():
        dev.reset(0.024)
        dev._rt.step_twin_only(flat)

    def run_loop():
        dev.reset(0.024)
        dev.play(profile)

    twin_wall = _best_of(3, run_twin)
    loop_wall = _best_of(3, run_loop)
    constants = [PinConstants.from_device(dev.params, m) for m in dev.pin_models]
    stacked = constants[0].stacked(constants[1:])
    base_ticks = int(round(baseline_seconds / period))
    base_profile = _profile(pins, base_ticks, period)

    def run_baseline():
        twin = NumpyTwin(stacked, pins, period, substeps, y0=0.024)
        for row in base_profile:
            twin.step(row)

    base_wall = _best_of(2, run_baseline)
    twin_rate = pins * twin_ticks / twin_wall
    base_rate = pins * base_ticks / base_wall
    return {
        "pins": pins,
        "substeps_per_tick": substeps,
        "twin_pin_steps_per_s": twin_rate,
        "twin_x_real_time": twin_ticks * period / twin_wall,
        "baseline_pin_steps_per_s": base_rate,
        "baseline_x_real_time": base_ticks * period / base_wall,
        "ratio": twin_rate / base_rate,
        "loop_pin_steps_per_s": pins * twin_ticks / loop_wall,
        "loop_x_real_time": twin_ticks * period / loop_wall,
    }


#: Array sizes of the scaling curve (square), and the device file each uses (the same pins).
SCALING_SIZES = (5, 10, 30, 100, 200)

#: The scaling curve's scenarios (:func:`scenario`).
SCENARIOS = ("press", "refresh", "refresh-at-rest", "driven")

#: The scenarios the 100×100 targets are set in (and that run on one thread too).
TARGET_SCENARIOS = ("press", "refresh", "refresh-at-rest")

#: The stack's cost per pin-tick at 100×100 the project aims at, ns (≈3× the copy-bandwidth
#: floor: what a stack that only reads its inputs and writes its channels would cost, thrice).
STACK_TARGET_NS = 30.0

#: A press by a fingertip's depth (the page's drag, ``Device.press``) may cost at most this
#: times a hand's press of the same pin, whole tick against whole tick in one run: the same
#: pad on the same integration (crates/clay-twin/tests/fidelity.rs checks both against the
#: full integration).
DEPTH_PRESS_TARGET = 1.25

#: The array sizes the press by depth is measured at (beside the hand's press).
DEPTH_PRESS_SIZES = (5, 100)


def depth_presses(r: dict) -> list[tuple[dict, dict, float]]:
    """Each press by depth of the run ``r`` with the hand's press at its size and the ratio
    of their whole ticks (depth / hand); sizes without a hand's press are left out."""
    hands = {p["pins"]: p for p in r["points"] if p["scenario"] == "press"}
    return [(p, hands[p["pins"]], p["total_ns_per_pin_tick"] / hands[p["pins"]]["total_ns_per_pin_tick"])
            for p in r.get("press_by_depth", []) if p["pins"] in hands]


def targets(r: dict) -> list[dict]:
    """Each performance target against the scaling run ``r``: what it asks, what was measured,
    and whether it was met."""
    found = {(p["pins"], p["scenario"]): p for p in r["points"]}
    checks = []

    def check(what: str, key: tuple, field: str, bound: float, at_most: bool) -> None:
        point = found.get(key)
        if point is None:
            return
        value = point[field]
        checks.append({"target": what, "value": value, "bound": bound,
                       "met": value <= bound if at_most else value >= bound})

    for kind in TARGET_SCENARIOS:
        check(f"100x100 {kind}: stack <= {STACK_TARGET_NS:g} ns/pin-tick", (10_000, kind),
              "stack_ns_per_pin_tick", STACK_TARGET_NS, True)
        check(f"100x100 {kind}: whole tick >= 1.5x real time", (10_000, kind), "x_real_time", 1.5, False)
    for kind in TARGET_SCENARIOS:
        check(f"200x200 {kind}: whole tick >= 0.5x real time", (40_000, kind), "x_real_time", 0.5, False)
    check("100x100 driven: whole tick >= 0.25x real time", (10_000, "driven"), "x_real_time", 0.25, False)
    check("5x5 press: whole tick >= 200x real time", (25, "press"), "x_real_time", 200.0, False)
    for point, _, ratio in depth_presses(r):
        if point["pins"] == 25:
            checks.append({"target": f"5x5 press by depth: whole tick <= {DEPTH_PRESS_TARGET:g}x the hand's press",
                           "value": ratio, "bound": DEPTH_PRESS_TARGET, "met": ratio <= DEPTH_PRESS_TARGET})
    return checks


def print_targets(r: dict) -> None:
    """The targets, each met or missed, and the stack by stage at 100×100 on every thread count
    the run measured."""
    one = {p["scenario"]: p for p in r.get("one_thread", [])}
    many = {p["scenario"]: p for p in r["points"] if p["pins"] == 10_000}
    if one:
        print("the 100x100 stack by stage, ns per pin-tick (one thread | the default threads):")
        for kind, p1 in one.items():
            pn = many[kind]
            stages = " ".join(f"{name} {p1['stage_ns_per_pin_tick'][name]:.1f}|{ns:.1f}"
                              for name, ns in pn["stage_ns_per_pin_tick"].items())
            print(f"  {kind:>15}: stack {p1['stack_ns_per_pin_tick']:.1f} on 1 thread | "
                  f"{pn['stack_ns_per_pin_tick']:.1f} on {pn['stack_threads']} "
                  f"({p1['stack_ns_per_pin_tick'] / pn['stack_ns_per_pin_tick']:.2f}x); {stages}")
    floor = r["bandwidth_floor_ns_per_pin_tick"]
    print(f"targets (stack target = {STACK_TARGET_NS / floor:.1f}x this machine's {floor:.1f} ns floor):")
    for t in targets(r):
        print(f"  {'met   ' if t['met'] else 'MISSED'} {t['target']}: {t['value']:.3g}")


#: The README's scaling block lies between these lines; ``--readme`` rewrites it from the run.
README_BEGIN = "<!-- scaling: written by python -m digital_clay.bench --scaling-only --readme README.md -->"
README_END = "<!-- scaling: end -->"


def scaling_markdown(r: dict) -> str:
    """The scaling run ``r`` as Markdown: every point (twin, stack and whole tick in ns per
    pin-tick, × real time, the stack's threads), the memory floor, and each target met or
    missed — what the README shows, from one run."""
    lines = ["| array | scenario | twin ns | stack ns | whole tick ns | × real time | stack threads |",
             "|---|---|---|---|---|---|---|"]
    for p in r["points"]:
        lines.append(f"| {p['rows']}×{p['cols']} | {p['scenario']} | {p['twin_ns_per_pin_tick']:.1f} | "
                     f"{p['stack_ns_per_pin_tick']:.1f} | {p['total_ns_per_pin_tick']:.1f} | {p['x_real_time']:.3g} | "
                     f"{p['stack_threads']} |")
    one = {q["scenario"]: q for q in r.get("one_thread", [])}
    if one:
        lines += ["", "The 100×100 stack on one thread in the same run: " + ", ".join(
            f"{kind} {q['stack_ns_per_pin_tick']:.1f} ns" for kind, q in one.items()) + "."]
    depth = depth_presses(r)
    if depth:
        lines += ["", "A press by a fingertip's depth (the page's drag) in the same run, whole tick: " + ", ".join(
            f"{q['rows']}×{q['cols']} {q['total_ns_per_pin_tick']:.1f} ns ({ratio:.2f}× the hand's press)"
            for q, _, ratio in depth) + "."]
    floor = r["bandwidth_floor_ns_per_pin_tick"]
    lines += ["", f"Floor: {r['per_pin_channels']} per-pin channels written and read each tick, "
                  f"{r['bytes_per_pin_tick']} B per pin-tick at this machine's {r['bandwidth_gb_s']:.1f} GB/s copy "
                  f"bandwidth = {floor:.1f} ns per pin-tick (the stack's target, {STACK_TARGET_NS:g} ns, is "
                  f"{STACK_TARGET_NS / floor:.1f}× it).", "", "Targets:", ""]
    for t in targets(r):
        lines.append(f"* {'met' if t['met'] else '**missed**'}: {t['target']} — measured {t['value']:.3g}")
    return "\n".join(lines) + "\n"


def write_readme_block(path: Path, block: str) -> None:
    """Replace the scaling block of the README at ``path`` (between :data:`README_BEGIN` and
    :data:`README_END`) with ``block``; a README without the markers is refused, unchanged."""
    text = path.read_text()
    if README_BEGIN not in text or README_END not in text:
        raise ValueError(f"{path} has no scaling block: put {README_BEGIN!r} and {README_END!r} around it")
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    path.write_text(f"{head}{README_BEGIN}\n{block}{README_END}{tail}")


def _scaled_device(n: int) -> Device:
    name = {30: "gt-30x30", 100: "gt-100x100"}.get(n, "gt-5x5")
    dev = Device.simulated(rows=n, cols=n, device=name, seed=0)
    dev.set_recording(False)
    return dev


def _profile_ticks(dev: Device, ticks: int) -> dict:
    ran, total, device, pipeline, stages = dev._rt.run_ticks_profiled(ticks)
    pins = dev.pins
    return {"ticks": ran, "twin_ns_per_pin_tick": device / ran / pins * 1e9,
            "stack_ns_per_pin_tick": pipeline / ran / pins * 1e9,
            "stage_ns_per_pin_tick": {name: s / ran / pins * 1e9 for name, s in stages},
            "total_ns_per_pin_tick": total / ran / pins * 1e9,
            "x_real_time": ran * dev.period_s / total}


def scenario(n: int, kind: str, ticks: int, full_fidelity: bool = False, threads: int | None = None) -> dict:
    """One point of the scaling curve: an ``n × n`` array in the virtual-time loop (recording
    off), ``ticks`` ticks timed after a set-up:

    * ``"press"``: a flat shape at 10 mm on display (every column sealed), settled for a second,
      then a hand pressing the centre pin with 0.5 N (the hot area opens its column);
    * ``"refresh"``: from that flat shape, the first ``ticks`` of the refresh to the sphere cap,
      started as soon as the flat display has finished (every pin's force filter has just
      restarted at its seal and is still converging: the worst start of a refresh);
    * ``"refresh-at-rest"``: the same after the flat shape has rested for a second (the filters
      of the settled pins asleep), the common case of a new shape on a device at rest;
    * ``"press-by-depth"``: as ``"press"`` with a fingertip driven by its height instead
      of a hand (the page's drag): 3 mm into the centre pin over 0.2 s, then held;
    * ``"driven"``: every other column open and every row valve driven at ±50 % (the worst
      case: half the pins on their rows' sub-steps).

    ``full_fidelity`` integrates every pin on its row's sub-steps (the twin's reference);
    ``threads`` sets the control stack's threads (default: the machine's cores from 2048 pins)."""
    from . import shapes

    name = {30: "gt-30x30", 100: "gt-100x100"}.get(n, "gt-5x5")
    overrides = {"loop.twin_quiet_speed_m_per_s": 0.0} if full_fidelity else None
    dev = Device.simulated(rows=n, cols=n, device=name, seed=0, twin_overrides=overrides)
    dev.set_recording(False)
    if kind == "driven":
        dev.open_loop([0.5 if r % 2 else -0.5 for r in range(n)], column_open=[c % 2 == 0 for c in range(n)])
        dev.run(0.02)
    else:
        dev.reset(0.01)
        dev.display(np.full((n, n), 0.01))
        if kind == "press":
            dev.run(1.0)
            dev.set_environment((n // 2, n // 2), "hand", force=0.5)
            dev.run(0.2)
        elif kind == "press-by-depth":
            dev.run(1.0)
            dev.press((n // 2, n // 2), 0.5, ([0.0, 0.2], [0.01, 0.007]))
            dev.run(0.2)
        else:
            if kind == "refresh-at-rest":
                dev.run(1.0)
            dev._rt.display_queued(shapes.sphere_cap(n, n).ravel().tolist(), "grouped")
    if threads is not None:
        dev.set_stack_threads(threads)
    out = _profile_ticks(dev, ticks)
    out.update({"rows": n, "cols": n, "pins": n * n, "scenario": kind, "full_fidelity": full_fidelity,
                "stack_threads": dev.stack_threads})
    return out


def numpy_baseline(pins: int, ticks: int) -> float:
    """ns per pin-tick of the numpy twin (independent pins, fixed-step RK4 vectorised over
    pins, the device's sub-steps) for ``pins`` pins."""
    dev = Device.simulated(rows=1, cols=1, seed=0)
    substeps = dev.params["loop"]["twin_substeps_per_tick"]
    c = PinConstants.from_device(dev.params, dev.pin_models[0])
    twin = NumpyTwin(c, pins, dev.period_s, substeps, y0=0.024)
    profile = _profile(pins, ticks, dev.period_s)
    wall = _best_of(2, lambda: [twin.step(row) for row in profile])
    return wall / ticks / pins * 1e9


def memory_bandwidth_gb_s(megabytes: int = 256) -> float:
    """Copy bandwidth of this machine, GB/s (read + write counted), measured with numpy."""
    a = np.ones(megabytes * 2**20 // 8)
    b = np.empty_like(a)
    wall = _best_of(3, lambda: np.copyto(b, a))
    return 2 * a.nbytes / wall / 1e9


def scaling(sizes=SCALING_SIZES) -> dict:
    """The scaling curve: ns per pin-tick of the twin, the control stack and the whole tick
    against the pin count, in the scenarios of :data:`SCENARIOS` (:func:`scenario`); the twin at full
    fidelity beside it (what the shortcuts buy); the numpy baseline at each size; and the
    floors this machine puts under it (its copy bandwidth against the bytes a tick writes per
    pin)."""
    points, full, baseline, one_thread, by_depth = [], [], [], [], []
    for n in sizes:
        pins = n * n
        ticks = int(np.clip(4_000_000 // pins, 60, 2000))
        for kind in SCENARIOS:
            points.append(scenario(n, kind, ticks))
            if kind == "press" and n in DEPTH_PRESS_SIZES:
                by_depth.append(scenario(n, "press-by-depth", ticks))
            if n == 100 and kind in TARGET_SCENARIOS:
                # The same scenario with the stack on one thread, in the same run: what the
                # second core buys.
                one_thread.append(scenario(n, kind, ticks, threads=1))
        if n <= 100:
            full.append(scenario(n, "press", max(30, ticks // 10), full_fidelity=True))
        baseline.append({"pins": pins, "numpy_ns_per_pin_tick": numpy_baseline(pins, 5 if pins > 5000 else 20)})
    dev = _scaled_device(5)
    per_pin_channels = len([name for name in dev.signal_names])
    bandwidth = memory_bandwidth_gb_s()
    # Every tick writes each per-pin channel once (8 B) and the recorder is off; reading the
    # states back costs as much again.
    bytes_per_pin_tick = 2 * 8 * per_pin_channels
    grid = {"points": points, "full_fidelity": full, "numpy": baseline, "one_thread": one_thread,
            "press_by_depth": by_depth,
            "per_pin_channels": per_pin_channels, "bandwidth_gb_s": bandwidth,
            "bytes_per_pin_tick": bytes_per_pin_tick,
            "bandwidth_floor_ns_per_pin_tick": bytes_per_pin_tick / bandwidth}
    grid["targets"] = targets(grid)
    return grid


def print_scaling(r: dict) -> None:
    """The scaling table."""
    numpy_by_pins = {b["pins"]: b["numpy_ns_per_pin_tick"] for b in r["numpy"]}
    full = {p["pins"]: p for p in r["full_fidelity"]}
    print("scaling: ns per pin-tick in the virtual-time loop (twin = sensing + integration; stack = every "
          "stage; whole tick), × real time, and the numpy twin at the same pin count")
    print(f"{'array':>8} {'scenario':>15} {'twin':>8} {'stack':>8} {'tick':>8} {'x RT':>7} {'numpy':>8} "
          f"{'numpy/twin':>10}")
    for p in r["points"]:
        numpy_ns = numpy_by_pins[p["pins"]]
        print(f"{p['rows']:>4}x{p['cols']:<3} {p['scenario']:>15} {p['twin_ns_per_pin_tick']:8.1f} "
              f"{p['stack_ns_per_pin_tick']:8.1f} {p['total_ns_per_pin_tick']:8.1f} {p['x_real_time']:7.3g} "
              f"{numpy_ns:8.0f} {numpy_ns / p['twin_ns_per_pin_tick']:9.1f}x")
    print("the twin at full fidelity (every pin on its row's sub-steps), press scenario:")
    for p in r["points"]:
        if p["scenario"] == "press" and p["pins"] in full:
            f = full[p["pins"]]
            print(f"{p['rows']:>4}x{p['cols']:<3} twin {f['twin_ns_per_pin_tick']:8.1f} ns/pin-tick "
                  f"({f['twin_ns_per_pin_tick'] / p['twin_ns_per_pin_tick']:.1f}x the shortcuts' "
                  f"{p['twin_ns_per_pin_tick']:.1f}), whole tick {f['x_real_time']:.3g} x RT")
    depth = depth_presses(r)
    if depth:
        print("a press by a fingertip's depth (the page's drag) beside the hand's press, whole tick:")
    for p, hand, ratio in depth:
        print(f"{p['rows']:>4}x{p['cols']:<3} by depth {p['total_ns_per_pin_tick']:8.1f} ns/pin-tick "
              f"({p['total_ns_per_pin_tick'] * p['pins'] / 1e3:.1f} us a tick), hand "
              f"{hand['total_ns_per_pin_tick']:8.1f}: {ratio:.2f}x the hand's")
    threads = max(p["stack_threads"] for p in r["points"])
    print(f"the stack ran on {threads} thread(s) from 2048 pins (one below)")
    print(f"floor: {r['per_pin_channels']} per-pin channels written and read each tick = "
          f"{r['bytes_per_pin_tick']} B/pin-tick at {r['bandwidth_gb_s']:.1f} GB/s copy bandwidth = "
          f"{r['bandwidth_floor_ns_per_pin_tick']:.1f} ns/pin-tick")


def plot_scaling(r: dict, path: Path) -> None:
    """ns per pin-tick against the pin count (log–log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for kind, style in zip(SCENARIOS, ("o-", "s-", "v-", "^-")):
        pts = [p for p in r["points"] if p["scenario"] == kind]
        pins = [p["pins"] for p in pts]
        ax.plot(pins, [p["total_ns_per_pin_tick"] for p in pts], style, label=f"whole tick, {kind}")
        ax.plot(pins, [p["twin_ns_per_pin_tick"] for p in pts], style, alpha=0.4, label=f"twin, {kind}")
    full = r["full_fidelity"]
    ax.plot([f["pins"] for f in full], [f["twin_ns_per_pin_tick"] for f in full], "x--", color="grey",
            label="twin at full fidelity, press")
    ax.plot([b["pins"] for b in r["numpy"]], [b["numpy_ns_per_pin_tick"] for b in r["numpy"]], "d:", color="k",
            label="numpy twin (baseline)")
    pins = [b["pins"] for b in r["numpy"]]
    ax.plot(pins, [1e6 / p for p in pins], "-", color="tab:red", lw=0.8, label="real time (1 ms per tick)")
    ax.axhline(r["bandwidth_floor_ns_per_pin_tick"], color="tab:red", ls=":", lw=0.8,
               label="memory-bandwidth floor")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("pins")
    ax.set_ylabel("ns per pin-tick")
    ax.set_title("Digital Clay loop cost per pin against array size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def jitter(seconds: float) -> dict:
    """Wall-clock loop on one simulated pin: timing statistics, s."""
    dev = Device.simulated(rows=1, cols=1)
    dev.start_realtime(seconds=seconds)
    dev.open_loop([0.4])
    while dev.running:
        time.sleep(0.05)
    return dev.stop_realtime()


def served(seconds: float, rate_hz: float = 60.0) -> dict:
    """The 5×5 wall-clock loop alone, then with a telemetry consumer building frames at
    ``rate_hz`` (what the server does per client): loop timing of both runs, and the time to
    build one frame."""
    from .server import DeviceService

    def run(consumer: bool) -> dict:
        service = DeviceService(Device.simulated(rows=5, cols=5))
        service.device.start_realtime(seconds)
        built, cost = 0, 0.0
        while service.device.running:
            if consumer:
                t0 = time.perf_counter()
                service.telemetry((2, 2)).model_dump_json()
                cost += time.perf_counter() - t0
                built += 1
            time.sleep(1.0 / rate_hz)
        report = service.device.stop_realtime()
        report["frames"] = built
        report["frame_build_s"] = cost / built if built else 0.0
        return report

    return {"alone": run(False), "with_telemetry": run(True), "rate_hz": rate_hz}


def websocket_rates(seconds: float, rates=(30.0, 60.0), devices=("sim", "gt-100x100")) -> list[dict]:
    """Telemetry frames per second a WebSocket client of a real ``dclay serve --device D``
    receives at each subscribed rate, with the mean size of a (binary) telemetry message,
    bytes, and the data rate, bytes/s."""
    from websockets.sync.client import connect

    from .server.process import ServerProcess

    out = []
    for device in devices:
        with ServerProcess("--device", device) as server, \
                connect(server.url.replace("http://", "ws://") + "api/ws", max_size=None) as ws:
            for rate in rates:
                ws.send(json.dumps({"type": "subscribe", "rate_hz": rate}))
                t0, frames, size, end = None, 0, 0, None
                while end is None or time.monotonic() < end:
                    raw = ws.recv()
                    if isinstance(raw, str):  # hello, ack: telemetry is the binary messages
                        continue
                    if t0 is None:  # start counting at the first frame after the ack
                        t0, end = time.monotonic(), time.monotonic() + seconds
                        continue
                    frames += 1
                    size += len(raw)
                hz = frames / (time.monotonic() - t0)
                out.append({"device": device, "requested_hz": rate, "received_hz": hz,
                            "bytes": size // max(frames, 1), "bytes_per_s": hz * size / max(frames, 1)})
    return out


def print_websocket(ws: list[dict]) -> None:
    """Print :func:`websocket_rates`' table."""
    print("WebSocket telemetry (binary) of a real dclay serve:")
    for r in ws:
        print(f"  {r['device']:>12}: {r['received_hz']:.1f} frames/s for {r['requested_hz']:.0f} requested, "
              f"{r['bytes']} B/frame, {r['bytes_per_s'] / 1e6:.2f} MB/s")


def main(argv=None) -> int:
    """Run the benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds for the 1-pin twin run")
    parser.add_argument("--jitter-seconds", type=float, default=3.0)
    parser.add_argument("--json", default="bench-results/bench.json")
    parser.add_argument("--websocket-only", action="store_true",
                        help="only the WebSocket part: telemetry rates and bytes per frame at 5x5 and 100x100")
    parser.add_argument("--scaling-only", action="store_true",
                        help="only the scaling curve: ns per pin-tick from 5x5 to 200x200 (table, plot, JSON, "
                             "Markdown)")
    parser.add_argument("--readme", metavar="PATH",
                        help="with --scaling-only: rewrite the scaling block of this README from the run")
    args = parser.parse_args(argv)
    if args.websocket_only:
        print_websocket(websocket_rates(args.jitter_seconds))
        return 0
    if args.scaling_only:
        grid = scaling()
        print_scaling(grid)
        print_targets(grid)
        path = Path(args.json).with_name("scaling.json")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(grid, indent=2) + "\n")
        plot_scaling(grid, path.with_suffix(".png"))
        block = scaling_markdown(grid)
        path.with_suffix(".md").write_text(block)
        print(f"wrote {path}, {path.with_suffix('.png')} and {path.with_suffix('.md')}")
        if args.readme:
            write_readme_block(Path(args.readme), block)
            print(f"rewrote the scaling block of {args.readme}")
        return 0
    results = [
        measure(1, args.seconds, 0.5),
        measure(25, args.seconds / 5, 0.5),
    ]
    print(f"twin throughput vs numpy baseline ({platform.processor() or platform.machine()}, "
          f"{results[0]['substeps_per_tick']} sub-steps per 1 ms tick)")
    print(f"{'pins':>5} {'twin pin-steps/s':>17} {'× real time':>12} {'numpy pin-steps/s':>18} "
          f"{'× real time':>12} {'ratio':>8}")
    for r in results:
        print(f"{r['pins']:>5} {r['twin_pin_steps_per_s']:>17.4g} {r['twin_x_real_time']:>12.4g} "
              f"{r['baseline_pin_steps_per_s']:>18.4g} {r['baseline_x_real_time']:>12.4g} {r['ratio']:>7.1f}x")
    print("whole loop in virtual time (twin + cell controller: 4 velocity estimators, 3 force observers, recording off)")
    for r in results:
        print(f"{r['pins']:>5} pins: {r['loop_pin_steps_per_s']:.4g} pin-steps/s, {r['loop_x_real_time']:.4g} x real time")
    grid = scaling()
    print_scaling(grid)
    print_targets(grid)
    plot_path = Path(args.json).with_name("scaling.png")  # the same plot as --scaling-only
    plot_path.parent.mkdir(parents=True, exist_ok=True)
    plot_scaling(grid, plot_path)
    print(f"wrote {plot_path}")
    j = jitter(args.jitter_seconds)
    print(f"wall-clock loop, 1 pin, {j['ticks']} ticks at {j['nominal_period_s'] * 1e3:.1f} ms: "
          f"mean period {j['mean_period_s'] * 1e3:.4f} ms, std {j['std_period_s'] * 1e6:.1f} us, "
          f"lateness p50 {j['p50_lateness_s'] * 1e6:.0f} us, p99 {j['p99_lateness_s'] * 1e6:.0f} us, "
          f"max {j['max_lateness_s'] * 1e6:.0f} us, overruns {j['overruns']}, skipped {j['skipped']}, "
          f"busy mean {j['mean_busy_s'] * 1e6:.1f} us")
    server = served(args.jitter_seconds)
    print(f"wall-clock loop, 5x5, alone vs with a {server['rate_hz']:.0f} Hz telemetry consumer "
          f"(one frame built in {server['with_telemetry']['frame_build_s'] * 1e6:.0f} us):")
    for name in ("alone", "with_telemetry"):
        r = server[name]
        print(f"  {name:>15}: {r['ticks']} ticks, lateness p50 {r['p50_lateness_s'] * 1e6:.0f} us, "
              f"p99 {r['p99_lateness_s'] * 1e6:.0f} us, overruns {r['overruns']}, skipped {r['skipped']}, "
              f"busy mean {r['mean_busy_s'] * 1e6:.0f} us")
    a, b = server["alone"], server["with_telemetry"]
    print(f"  ratio with/alone: p99 lateness {b['p99_lateness_s'] / max(a['p99_lateness_s'], 1e-9):.2f}, "
          f"busy {b['mean_busy_s'] / max(a['mean_busy_s'], 1e-12):.2f}")
    ws = websocket_rates(args.jitter_seconds)
    print_websocket(ws)
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"throughput": results, "scaling": grid, "jitter": j, "served": server,
                                "websocket": ws},
                               indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
