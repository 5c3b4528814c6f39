"""Latency of a mirrored press and the timings of a lost tile, measured on loopback.

    python -m digital_clay.net.bench link  [--trials 6] [--out FILE.json]   # the latency table
    python -m digital_clay.net.bench tiles [--grid 2x2 --tile 3x3]          # lost-tile detection and rejoin

**Link.** Two ``dclay serve`` processes (A, B: gt-5x5 twins, a 20 mm plane displayed) mirror
each other over Zenoh on loopback; each trial presses a pin 5 mm with the fingertip for 0.4 s (over
HTTP) on one and waits for the pin to move 0.5 mm on the other, alternating A→B and B→A. The
parts come from the nodes' own latency events (wall clock, one machine):

* *detect*: the press request sent → the pressing side's node publishes the touch (HTTP, the
  twin sinking, the surface's touch detection, the node's 200 Hz poll);
* *network*: published → received by the other node's subscriber (Zenoh);
* *shim + hand-off*: received → the fingertip given to the other loop (the shim's delay, the
  event loop);
* *render*: given → the pin 0.5 mm down (the twin, the node's 200 Hz poll);
* *total*: the press request sent → the pin moved on the other side.

Rows: loopback, then the Python-level shim (:class:`~digital_clay.net.node.LinkShim`, on
every payload either side receives) at 20, 50 and 100 ms of delay and 20 % loss. Each trial
also checks that the pressing side never takes the mirrored pin as its own touch (an echo).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

from .launch import query, start_link, wait_idle
from .session import Keys, NetConfig

PLANE_M = 0.020
DEPTH_M = 5e-3
#: How long a press is held, s.
HOLD_S = 0.4
CONDITIONS = [("loopback", 0.0, 0.0), ("delay 20 ms", 20.0, 0.0), ("delay 50 ms", 50.0, 0.0),
              ("delay 100 ms", 100.0, 0.0), ("loss 20 %", 0.0, 0.2)]


def _event(stats: dict, name: str, pin, after_ns: int) -> dict | None:
    for e in stats["events"]:
        if e["event"] == name and e["pin"] == list(pin) and e["t_ns"] >= after_ns:
            return e
    return None


def press_trial(session, remotes: dict, names: tuple[str, str], pin, timeout_s: float = 5.0) -> dict:
    """Press ``pin`` on ``names[0]`` and time it until it moved on ``names[1]``: the parts in s,
    and ``echo`` (the pressing side took the mirrored pin back as its own)."""
    src, dst = names
    t0 = time.time_ns()
    remotes[src].press(pin, DEPTH_M)
    deadline = time.monotonic() + timeout_s
    moved = None
    while time.monotonic() < deadline:
        stats_dst = query(session, Keys(dst).stats)
        moved = stats_dst and _event(stats_dst, "remote_moved", pin, t0)
        if moved:
            break
        time.sleep(0.05)
    stats_src = query(session, Keys(src).stats)
    # A press is held a while, as a person's is (one let go before the surface takes it as a
    # touch, ≈35 ms, leaves the sealed pin where the fingertip put it).
    time.sleep(max(0.0, HOLD_S - (time.monotonic() - (deadline - timeout_s))))
    remotes[src].release()
    if not moved:
        raise TimeoutError(f"a press on {src} at pin {pin} did not move the pin on {dst} within {timeout_s:g} s; "
                           f"{dst}'s counters: {stats_dst and stats_dst['counters']}")
    start = _event(stats_src, "touch_start", pin, t0)
    received = _event(stats_dst, "remote_received", pin, t0)
    applied = _event(stats_dst, "remote_applied", pin, t0)
    # The mirrored side must not own the pin it renders (no echo back to the presser).
    echo = _event(stats_dst, "touch_start", pin, t0) is not None
    return {"direction": f"{src}→{dst}", "pin": list(pin), "detect_s": (start["t_ns"] - t0) * 1e-9,
            "network_s": (received["recv_ns"] - received["sent_ns"]) * 1e-9,
            "handoff_s": (applied["t_ns"] - received["recv_ns"]) * 1e-9,
            "render_s": (moved["t_ns"] - applied["t_ns"]) * 1e-9, "total_s": (moved["t_ns"] - t0) * 1e-9,
            "echo": echo}


def wait_released(session, remotes: dict, timeout_s: float = 20.0) -> int:
    """Wait until neither device owns or mirrors a touch, and the release hold-off is over.
    A pressed pin that has not come back to the shape 1.5 s after the release (the surface
    sometimes leaves a released sealed pin down, see docs/network.md) is put back by showing
    the plane again on its device; returns how many times that was needed."""
    deadline = time.monotonic() + timeout_s
    since = time.monotonic()
    redisplays = 0
    while time.monotonic() < deadline:
        states = [query(session, Keys(n).stats) for n in remotes]
        if all(s and not s["owned"] and not s["mirrored"] for s in states):
            time.sleep(1.1)  # RELEASE_HOLDOFF_S: the mirrored pin back at its shape
            return redisplays
        if time.monotonic() - since > 1.5:
            since = time.monotonic()
            for name, s in zip(remotes, states):
                if s and s["owned"]:
                    remotes[name].release()
                    r = remotes[name]
                    r.display(np.full((r.rows, r.cols), PLANE_M))
                    wait_idle(r)
                    redisplays += 1
        time.sleep(0.1)
    raise TimeoutError(f"touches still held {timeout_s:g} s after the release: {states}")


def measure_link(delay_ms: float = 0.0, loss: float = 0.0, trials: int = 6, seed: int = 0) -> dict:
    """One row of the latency table: ``trials`` presses alternating A→B and B→A."""
    from ..remote import RemoteDevice

    a, b, endpoint = start_link("bench-a", "bench-b", delay_ms=delay_ms, loss=loss, seed=seed)
    session = None
    try:
        remotes = {"bench-a": RemoteDevice(a.url), "bench-b": RemoteDevice(b.url)}
        for r in remotes.values():
            r.display(np.full((r.rows, r.cols), PLANE_M))
        for r in remotes.values():
            wait_idle(r)
        session = NetConfig(connect=[endpoint]).open()
        time.sleep(0.5)
        pins = [(2, 2), (1, 3), (3, 1), (1, 1), (3, 3), (2, 3)]
        results = []
        for k in range(trials):
            names = ("bench-a", "bench-b") if k % 2 == 0 else ("bench-b", "bench-a")
            results.append(press_trial(session, remotes, names, pins[k % len(pins)]))
            results[-1]["redisplays"] = wait_released(session, remotes)
        counters = {n: query(session, Keys(n).stats)["counters"] for n in remotes}
    finally:
        if session is not None:
            session.close()
        b.stop()
        a.stop()
    return {"delay_ms": delay_ms, "loss": loss, "trials": results, "counters": counters}


def summary(row: dict) -> dict:
    """Median of each part (ms) and the largest total (ms) of a measured row."""
    parts = ("detect_s", "network_s", "handoff_s", "render_s", "total_s")
    out = {p.replace("_s", "_ms"): 1e3 * statistics.median(t[p] for t in row["trials"]) for p in parts}
    out["total_max_ms"] = 1e3 * max(t["total_s"] for t in row["trials"])
    out["echoes"] = sum(t["echo"] for t in row["trials"])
    out["dropped"] = sum(c["dropped"] for c in row["counters"].values())
    out["redisplays"] = sum(t.get("redisplays", 0) for t in row["trials"])
    return out


def link_table(rows: list[tuple[str, dict]]) -> str:
    """The latency table as Markdown."""
    lines = ["| link | detect | network | shim + hand-off | render | total (median) | total (max) | echoes | dropped | pin re-shown |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for label, row in rows:
        s = summary(row)
        lines.append(f"| {label} | {s['detect_ms']:.1f} | {s['network_ms']:.2f} | {s['handoff_ms']:.1f} | "
                     f"{s['render_ms']:.1f} | {s['total_ms']:.1f} | {s['total_max_ms']:.1f} | {s['echoes']} | "
                     f"{s['dropped']} | {s['redisplays']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """The benchmark's command line."""
    parser = argparse.ArgumentParser(prog="python -m digital_clay.net.bench", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    link = sub.add_parser("link", help="the mirrored press's latency, loopback / delay / loss")
    link.add_argument("--trials", type=int, default=6)
    link.add_argument("--only", choices=[c[0] for c in CONDITIONS], action="append", help="measure these rows only")
    link.add_argument("--out", help="write every trial as JSON here")
    tiles = sub.add_parser("tiles", help="lost-tile detection and rejoin, and a shape across the tiles")
    tiles.add_argument("--grid", default="2x2")
    tiles.add_argument("--tile", default="3x3")
    tiles.add_argument("--kills", type=int, default=3)
    tiles.add_argument("--out")
    args = parser.parse_args(argv)
    if args.what == "link":
        if args.trials < 1:
            raise SystemExit("--trials must be at least 1")
        rows = []
        for label, delay, loss in CONDITIONS:
            if args.only and label not in args.only:
                continue
            print(f"measuring {label} …", file=sys.stderr, flush=True)
            rows.append((label, measure_link(delay, loss, args.trials)))
        print("latency of a press mirrored A→B / B→A (ms, medians over "
              f"{args.trials} presses; gt-5x5 twins on one machine)\n")
        print(link_table(rows))
        if args.out:
            with open(args.out, "w") as f:
                json.dump({label: row for label, row in rows}, f, indent=1)
        return 0
    from .tiles import bench_tiles
    from .launch import parse_size

    result = bench_tiles(parse_size(args.grid, "--grid"), parse_size(args.tile, "--tile"), kills=args.kills)
    print(result["table"])
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
