"""Benchmark: twin throughput against the straightforward numpy implementation.

Runs the Rust twin alone (stepped directly, no loop) and the numpy baseline
(:class:`digital_clay.reference.NumpyTwin`, the same model, fixed-step RK4 vectorised over
pins) in the same process on the same duty profile, for 1 pin and 25 independent pins, and
prints pin-steps per second (one pin advanced by one 1 ms tick), × real time, and their ratio;
then the whole loop in virtual time (twin + cell controller) for reference, and the wall-clock
loop for a few seconds with its timing jitter, and the 5×5 wall-clock loop alone against the
same loop with a 60 Hz telemetry consumer (what the server adds per client), and the frame
rate a WebSocket client of a real ``dclay serve`` receives at 30 and 60 Hz.

    python -m digital_clay.bench [--seconds S] [--json PATH]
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


def arrays(sizes=((5, 5, 2000), (30, 30, 200), (100, 100, 20))) -> list[dict]:
    """Ticks per second of square arrays: the twin alone, and the whole loop (twin + surface
    and cell controllers, recording off), alternate columns open, rows driven by a sine."""
    out = []
    for rows, cols, ticks in sizes:
        dev = Device.simulated(rows=rows, cols=cols, seed=0)
        dev.set_recording(False)
        dev.open_loop([0.0] * rows, column_open=[c % 2 == 0 for c in range(cols)])
        dev.run(0.02)
        profile = _profile(rows, ticks, dev.period_s)
        flat = profile.ravel().tolist()
        twin = _best_of(2, lambda: dev._rt.step_twin_only(flat))
        loop = _best_of(2, lambda: dev.play(profile))
        out.append({"rows": rows, "cols": cols, "twin_ticks_per_s": ticks / twin,
                    "twin_x_real_time": ticks * dev.period_s / twin, "loop_ticks_per_s": ticks / loop,
                    "loop_x_real_time": ticks * dev.period_s / loop})
    return out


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
    args = parser.parse_args(argv)
    if args.websocket_only:
        print_websocket(websocket_rates(args.jitter_seconds))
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
    grid = arrays()
    print("square arrays, matrix drive (alternate columns open): ticks per second and x real time")
    for r in grid:
        print(f"{r['rows']:>4}x{r['cols']:<4} twin {r['twin_ticks_per_s']:10.4g} ticks/s ({r['twin_x_real_time']:.4g} x RT)   "
              f"loop {r['loop_ticks_per_s']:10.4g} ticks/s ({r['loop_x_real_time']:.4g} x RT)")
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
    path.write_text(json.dumps({"throughput": results, "arrays": grid, "jitter": j, "served": server,
                                "websocket": ws},
                               indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
