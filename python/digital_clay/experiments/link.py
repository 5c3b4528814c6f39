"""The hardware link on the emulator (``dclay run link``): what the host sees through a
pseudo-terminal, and what each injected fault does.

* **latency and jitter** — the wall-clock loop paced by the device's own 1 kHz frames: the
  round-trip latency (a command's send to the first sensor frame that says it was applied),
  sampled, and the loop's period statistics;
* **faults** — one at a time on a displayed 5×5: dropped and corrupted frames, a delay, a
  stall longer than the watchdog, a stuck and a railed height sensor, the pump lost; for each,
  what the host counted, what the device latched, and whether the shape held;
* **the budget** — bytes per tick up and down for 5×5, 30×30 and 100×100 against UART and USB.
"""

from __future__ import annotations

import time

import numpy as np

from .. import _core, shapes
from .._devices import load_device_text
from ..device import Device
from .common import markdown_table, out_dir, progress, write_metrics

#: The faults injected, one at a time, with the injection's parameters.
FAULTS = {
    "none": {},
    "drop 5 % of frames": {"drop_rate": 0.05},
    "corrupt 5 % of frames": {"corrupt_rate": 0.05},
    "delay every frame 5 ms": {"delay_s": 0.005},
    "stall 100 ms": {"stall_s": 0.1},
    "stuck height sensor (pin 12)": {"stuck_pin": 12},
    "railed height sensor (pin 12)": {"railed_pin": 12},
    "pump lost": {"pump_lost": True},
}


def _emulator(seed: int):
    text, origin = load_device_text("gt-5x5")
    return _core.Emulator(text, origin, 5, 5, seed)


def latency(seconds: float = 3.0, seed: int = 0) -> dict:
    """Round-trip latency samples (ms) and the loop's period statistics over ``seconds`` of
    wall-clock service."""
    em = _emulator(seed)
    try:
        dev = Device.serial(em.path, check=False)  # the link's own figures: no pin check first
        dev.display(np.full((5, 5), 0.02))
        dev.start_realtime(seconds + 1.0, record_seconds=0.0)
        samples = []
        end = time.time() + seconds
        while time.time() < end:
            samples.append(dev.link_health()["latency_ms"])
            time.sleep(0.005)
        timing = dev.stop_realtime()
        health = dev.link_health()
    finally:
        em.stop()
    lat = np.array(samples)
    return {"latency_ms": {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
                           "p99": float(np.percentile(lat, 99)), "max_seen": health["latency_max_ms"]},
            "loop": timing, "frames": health["frames"], "frames_lost": health["frames_lost"],
            "crc_errors": health["crc_errors"]}


def cap_vs_twin(seed: int = 0) -> dict:
    """The 5×5 sphere cap refreshed through the link and on the twin: time and final surfaces."""
    target = shapes.sphere_cap(5, 5)
    em = _emulator(seed)
    try:
        dev = Device.serial(em.path, check=False)  # the link's own figures: no pin check first
        linked = dev.display(target)
        linked_surface = dev.shape()
    finally:
        em.stop()
    twin = Device.simulated(rows=5, cols=5, seed=seed)
    simulated = twin.display(target)
    return {"link_s": linked["seconds"], "twin_s": simulated["seconds"],
            "slower_pct": (linked["seconds"] / simulated["seconds"] - 1) * 100,
            "link_max_error_mm": linked["max_error_m"] * 1e3, "twin_max_error_mm": simulated["max_error_m"] * 1e3,
            "surfaces_differ_mm": float(np.max(np.abs(linked_surface - twin.shape())) * 1e3)}


def fault_case(name: str, seed: int = 0) -> dict:
    """A displayed 5×5 served for 1 s on the wall clock with fault ``name`` injected."""
    em = _emulator(seed)
    try:
        dev = Device.serial(em.path, check=False)  # the link's own figures: no pin check first
        target = np.full((5, 5), 0.02)
        dev.display(target)
        em.inject(**FAULTS[name])
        dev.start_realtime(2.0, record_seconds=0.0)
        samples = []
        end = time.time() + 1.0
        while time.time() < end:
            samples.append(dev.link_health()["latency_ms"])
            time.sleep(0.01)
        dev.stop_realtime()
        health = dev.link_health()
        counters = dev.counters()
        stats = em.stats()
        heights = dev.shape()
    finally:
        em.stop()
    return {"frames": health["frames"], "frames_lost": health["frames_lost"],
            "refused": health["crc_errors"] + health["malformed"], "timeouts": health["timeouts"],
            "latency_median_ms": float(np.median(samples)), "device_faults": counters["device_faults"],
            "supply_lost": counters["supply_lost"], "faults": sorted({f["fault"] for f in health["faults"]}),
            "sensor_rejects": health["sensor_rejects"],
            "device_latched": stats["latched"], "watchdog_trips": stats["watchdog_trips"],
            "status": {k: v for k, v in health["status"].items() if v},
            "shape_error_mm": float(np.max(np.abs(heights - target)) * 1e3)}


def budget(sizes=(5, 30, 100), rate_hz: float = 1000.0) -> list[dict]:
    rows = []
    for n in sizes:
        up, down, links = _core.link_budget(n, n, rate_hz)
        rows.append({"array": f"{n}x{n}", "up_bytes_per_tick": up, "down_bytes_per_tick": down,
                     "links": {name: {"bytes_per_s": bps, "basis": basis, "utilisation": u}
                               for name, bps, basis, u in links}})
    return rows


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Run the link study and write ``report.md`` and ``metrics.json``."""
    folder = out_dir(out)
    bar = progress(2 + len(FAULTS), "link", show_progress)
    lat = latency(seed=seed)
    bar.update()
    cap = cap_vs_twin(seed)
    bar.update()
    faults = {}
    for name in FAULTS:
        faults[name] = fault_case(name, seed)
        bar.update()
    bar.close()
    table = budget()
    metrics = {"latency": lat, "sphere_cap": cap, "faults": faults, "budget": table}
    write_metrics(folder, metrics)
    loop = lat["loop"]
    fault_rows = [[name, r["frames"], r["frames_lost"], r["refused"], r["timeouts"], f"{r['latency_median_ms']:.1f}",
                   r["device_faults"], ", ".join(r["faults"]) or "–", ", ".join(r["status"]) or "–",
                   r["device_latched"] or "–", f"{r['shape_error_mm']:.2f}"]
                  for name, r in faults.items()]
    links = list(table[0]["links"])
    budget_rows = [[r["array"], r["up_bytes_per_tick"], r["down_bytes_per_tick"],
                    *[f"{r['links'][name]['utilisation'] * 100:.0f} %" + (" — tiles" if r["links"][name]["utilisation"] > 1 else "")
                      for name in links]] for r in table]
    report = f"""# The hardware link on the emulator

The host (`Device.serial`) and the emulated firmware (`dclay emulate --pty`: the twin behind the
protocol) on one machine, through a pseudo-terminal, seed {seed}.

## Latency and jitter

The wall-clock loop paced by the device's frames for {loop['ticks']} ticks: round-trip latency
median {lat['latency_ms']['median']:.2f} ms, 95th percentile {lat['latency_ms']['p95']:.2f} ms, 99th
{lat['latency_ms']['p99']:.2f} ms, largest {lat['latency_ms']['max_seen']:.2f} ms; the loop's period
{loop['mean_period_s'] * 1e3:.3f} ms mean, {loop['std_period_s'] * 1e6:.0f} µs standard deviation,
{loop['max_period_s'] * 1e3:.2f} ms longest; {lat['frames_lost']} frames lost, {lat['crc_errors']} CRC errors.

## The same refresh through the link and on the twin

The 5×5 sphere cap from flat: {cap['link_s']:.3f} s through the link against {cap['twin_s']:.3f} s on the
twin ({cap['slower_pct']:.0f} % slower: each command is applied one to two device ticks after the sample
it answers); largest error at the end {cap['link_max_error_mm']:.2f} mm and {cap['twin_max_error_mm']:.2f} mm; the two
surfaces differ by at most {cap['surfaces_differ_mm']:.2f} mm.

## Injected faults

A displayed 5×5 (20 mm) served for 1 s with each fault. "Refused" counts frames the host's
decoder rejected (CRC, COBS, length); "device faults" ticks the host loop spent in the safe
state for want of a sample; "shape error" is the largest distance of the surface from 20 mm
at the end.

{markdown_table(["fault", "frames", "lost", "refused", "read timeouts", "median latency [ms]", "device faults",
                 "faults logged", "device status", "device latched", "shape error [mm]"], fault_rows)}

A stuck sensor on a pin that holds still reads like a pin holding still: nothing can tell
them apart until the pin is driven.

## Bytes per tick

At 1 kHz (framing included: header 14 B, CRC 4 B, COBS and two delimiters):

{markdown_table(["array", "up [B/tick]", "down [B/tick]", *links], budget_rows)}
"""
    (folder / "report.md").write_text(report)
    return metrics
