"""Latency of a mirrored press and the timings of a lost tile, measured on loopback.

    python -m digital_clay.net.bench link  [--trials 6] [--out FILE.json]   # the latency table
    python -m digital_clay.net.bench tiles [--grid 2x2 --tile 3x3]          # lost-tile detection and rejoin
    python -m digital_clay.net.bench force [--out FILE.json]                # B's environment felt on A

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

**Force.** The remote-manipulator case (:mod:`.force`): A and B in one process (two twins,
two services, two nodes over Zenoh on loopback, the same shim); B's twin has a spring of known
stiffness on every pin, engaged at its 20 mm plane; a hand presses A's pin (2, 2) twice (ramp
1 s, held 2.5 s); B pushes its pin into the spring with A's force through the supply line, fits
the spring and sends the model; A renders it by admittance from its release on. For each row:
B's fit and how long after first contact it settled, how long after the first press's lift the
model became A's material, what A renders in the second press (the true force over the depth
over the last second of the hold, as ``reproduce ch7``'s held stiffness) against the spring,
the held pin's peak-to-peak height over that second (detrended; stable ≤ one count, 0.25 mm),
and the first press (A's prior). Then the baseline: A alone rendering the true spring locally
with the same press, over twin seeds (what the haptic level gives, whatever the link).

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


# --- the force half: B's environment felt on A ------------------------------------------------

#: The force link's pressed pin (x, y), and how the hand presses it (s).
FORCE_PIN = (2, 2)
FORCE_RAMP_S, FORCE_HOLD_S = 1.0, 2.5
#: How long after the first press's lift the bench waits for the model to reach A's material, s.
MODEL_WAIT_S = 6.0
#: The last part of the hold the held stiffness and the oscillation are measured over, s.
FORCE_TAIL_S = 1.0
FORCE_SPRINGS = (60.0, 200.0)
#: Twin seeds of the local baseline.
LOCAL_SEEDS = 6
FORCE_CONDITIONS = [("loopback", 0.0, 0.0), ("delay 20 ms", 20.0, 0.0), ("delay 50 ms", 50.0, 0.0),
                    ("delay 100 ms", 100.0, 0.0), ("loss 20 %", 0.0, 0.2)]


def force_peak_n(k_env: float) -> float:
    """The hand's push for a spring of ``k_env`` N/m, N: ≈4 mm deep, at least 0.4 N (a push of
    0.3 N on A's sealed pin is taken as a touch in some presses only: the EKF sees it through a
    0.6 mm sink into the sealed compliance) and at most 0.5 N (B's pin cannot push much more
    than 0.72 N up at the supply pressure)."""
    return float(min(0.5, max(0.4, k_env * 4e-3)))


class ForceLink:
    """A (the operator's device, rendering B's environment) and B (the remote device, its twin
    pressing a spring of ``k_env`` N/m on every pin, engaged at its plane) in this process: two
    twins of the gt-5x5, each with its own :class:`DeviceService` and :class:`NetNode`, over
    Zenoh on loopback with the shim (``delay_ms``, ``loss``) on what each receives.
    ``twin_overrides_b`` puts B's twin off from its controllers' model. Close with
    :meth:`close` (or use as a context manager)."""

    def __init__(self, k_env: float, delay_ms: float = 0.0, loss: float = 0.0, twin_overrides_b: dict | None = None,
                 prior_stiffness: float = 100.0, seed: int = 0, names: tuple[str, str] = ("force-a", "force-b")):
        import asyncio
        import threading

        from ..device import Device
        from ..server.service import DeviceService
        from .node import LinkShim, NetNode
        from .session import free_endpoint

        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="force-link", daemon=True)
        self._thread.start()
        self.services, self.nodes = [], []
        try:
            dev_a = Device.simulated(5, 5, seed=seed)
            dev_b = Device.simulated(5, 5, seed=seed + 1, twin_overrides=twin_overrides_b)
            self.a, self.b = DeviceService(dev_a), DeviceService(dev_b)
            self.services = [self.a, self.b]
            for svc in self.services:
                svc.start()
                self.call(svc.display, np.full((5, 5), PLANE_M))
            endpoint = free_endpoint()
            shim = dict(delay_s=delay_ms * 1e-3, loss=loss)
            self.node_a = NetNode(self.a, names[0], NetConfig(listen=[endpoint]), render_from=(names[1],),
                                  prior_stiffness=prior_stiffness, shim=LinkShim(seed=seed, **shim))
            self.node_b = NetNode(self.b, names[1], NetConfig(connect=[endpoint]), mirror=(names[0],), probe=True,
                                  environment_spring=(k_env, PLANE_M), shim=LinkShim(seed=seed + 1, **shim))
            for node in (self.node_a, self.node_b):
                node.start(self.loop)
                self.nodes.append(node)
            self.wait_idle()
            time.sleep(0.3)
        except BaseException:
            self.close()
            raise

    def call(self, fn, *args, **kw):
        """``fn(*args, **kw)`` run on the services' event loop; its result."""
        import asyncio

        async def run():
            return fn(*args, **kw)

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(timeout=10)

    def wait_idle(self, timeout_s: float = 30.0) -> None:
        """Until neither device refreshes."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not any(s.device.snapshot()["busy"] for s in self.services):
                return
            time.sleep(0.05)
        raise TimeoutError(f"a device still refreshes after {timeout_s:g} s")

    def press(self, peak_n: float, ramp_s: float = FORCE_RAMP_S, hold_s: float = FORCE_HOLD_S,
              pin=FORCE_PIN, rate_hz: float = 200.0) -> dict:
        """A hand presses A's ``pin`` up to ``peak_n`` N over ``ramp_s``, holds it ``hold_s``; A's
        pin sampled at ``rate_hz`` meanwhile (the twin's truth: height, the hand's force) with
        the stiffness A renders and B's fit. The hand is lifted afterwards."""
        x, y = pin
        dev = self.a.device
        t, f = [0.0, ramp_s, ramp_s + hold_s], [0.0, peak_n, peak_n]
        self.call(dev.set_environment, pin, "hand", force=(t, f))
        rows = []
        start = time.monotonic()
        while time.monotonic() - start < ramp_s + hold_s:
            snap = dev.snapshot()
            sig = snap["signals"]
            r = self.node_a.renderer
            est = self.node_b.estimator.stiffness(pin)
            rows.append((time.monotonic() - start, float(sig["true_height_m"][y, x]), float(sig["contact_force_n"][y, x]),
                         float(snap["heights_m"][y, x]), r.rendered.get(pin, r.prior),
                         np.nan if est is None else est))
            time.sleep(1.0 / rate_hz)
        self.call(dev.set_environment, pin, "hand", force=-0.5)
        time.sleep(0.3)
        self.call(dev.set_environment, pin, "free")
        a = np.array(rows)
        return {"t": a[:, 0], "y": a[:, 1], "f": a[:, 2], "measured": a[:, 3], "rendered": a[:, 4],
                "estimated": a[:, 5], "hold_end_s": ramp_s + hold_s}

    def close(self) -> None:
        """Close the nodes, stop the loops (each device left in its safe state)."""
        for node in self.nodes:
            node.close()
        for svc in self.services:
            svc.stop()
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5)
        self.loop.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def force_metrics(trace: dict, k_env: float, tail_s: float = FORCE_TAIL_S, rest_m: float = PLANE_M) -> dict:
    """What A rendered in one press: ``held_n_per_m`` (true force over depth over the last
    ``tail_s`` of the hold), ``error_pct`` against ``k_env``, ``converge_s`` (first contact,
    1 mm deep, → A's rendered stiffness within 10 % of its final value for good), ``ptp_m``
    (the held pin's detrended peak-to-peak height over the tail), ``rendered_n_per_m`` and
    ``estimated_n_per_m`` (A's rendering and B's fit at the end)."""
    t, depth = trace["t"], rest_m - trace["y"]
    tail = t >= trace["hold_end_s"] - tail_s
    held = float(np.mean(trace["f"][tail]) / np.mean(depth[tail]))
    y = trace["y"][tail]
    ptp = float(np.ptp(y - np.polyval(np.polyfit(t[tail], y, 1), t[tail])))
    contact = np.nonzero(depth > 1e-3)[0]
    final = float(trace["rendered"][-1])
    converge = float("nan")
    if contact.size:
        off = np.nonzero(np.abs(trace["rendered"] - final) > 0.1 * final)[0]
        last_off = off[-1] if off.size else -1
        converge = float(max(t[last_off + 1] if last_off + 1 < len(t) else t[-1], t[contact[0]]) - t[contact[0]])
    est = trace["estimated"][np.isfinite(trace["estimated"])]
    return {"k_env_n_per_m": k_env, "held_n_per_m": held, "error_pct": (held / k_env - 1) * 100,
            "converge_s": converge, "ptp_m": ptp, "rendered_n_per_m": final,
            "estimated_n_per_m": float(est[-1]) if est.size else float("nan")}


def measure_force(k_env: float, delay_ms: float = 0.0, loss: float = 0.0, twin_overrides_b: dict | None = None,
                  seed: int = 0) -> dict:
    """One cell of the force table: two presses on A against B's spring of ``k_env`` N/m. The
    first finds the spring (A renders its prior meanwhile: the model reaches A's material at
    the release); the second is measured. ``converge_s``: from the first press's contact until
    B's fit stays within 10 % of its final value; ``model_after_s``: from the hand's lift until
    the model is A's material (A's hot area clears only once its pin is back at the shape),
    NaN if not within :data:`MODEL_WAIT_S`."""
    with ForceLink(k_env, delay_ms, loss, twin_overrides_b, seed=seed) as link:
        first = link.press(force_peak_n(k_env))
        lifted = time.monotonic()
        while FORCE_PIN not in link.node_a.renderer.rendered and time.monotonic() < lifted + MODEL_WAIT_S:
            time.sleep(0.02)
        model_after = time.monotonic() - lifted if FORCE_PIN in link.node_a.renderer.rendered else float("nan")
        time.sleep(0.3)
        model_on_a = link.node_a.renderer.rendered.get(FORCE_PIN)
        second = link.press(force_peak_n(k_env))
        counters = {"a": link.node_a.counters.as_dict(), "b": link.node_b.counters.as_dict()}
    m = force_metrics(second, k_env)
    est, t = first["estimated"], first["t"]
    contact = np.nonzero(PLANE_M - first["y"] > 1e-3)[0]
    converge = float("nan")
    if contact.size and np.isfinite(est[-1]):
        bad = np.nonzero(~(np.abs(est - est[-1]) <= 0.1 * abs(est[-1])))[0]
        ok_from = bad[-1] + 1 if bad.size else 0
        converge = float(max(t[min(ok_from, len(t) - 1)] - t[contact[0]], 0.0))
    first_m = force_metrics(first, k_env)
    return {**m, "converge_s": converge, "first_press_held_n_per_m": first_m["held_n_per_m"],
            "first_press_ptp_m": first_m["ptp_m"], "model_on_a_n_per_m": model_on_a, "model_after_s": model_after,
            "delay_ms": delay_ms,
            "loss": loss, "counters": counters}


def measure_local(k_env: float, seed: int = 0, rate_hz: float = 200.0) -> dict:
    """The baseline of a force row: A alone (no link) rendering the spring's true stiffness
    with the same admittance set-up, critically damped, and the same press (in virtual time):
    what the haptic level gives at best, whatever the link."""
    from ..device import Device
    from .force import BODY_MASS_KG, critical_damping

    dev = Device.simulated(5, 5, seed=seed)
    dev.display(np.full((5, 5), PLANE_M))
    dev.set_mode("admittance", mass=BODY_MASS_KG, passivity=True)
    dev.set_material("elastic", stiffness=k_env, damping=critical_damping(k_env))
    peak = force_peak_n(k_env)
    end = FORCE_RAMP_S + FORCE_HOLD_S
    dev.set_environment(FORCE_PIN, "hand", force=([0.0, FORCE_RAMP_S, end], [0.0, peak, peak]))
    x, y = FORCE_PIN
    rows = []
    for i in range(int(round(end * rate_hz))):
        dev.run(1.0 / rate_hz)
        truth = dev.truth()
        rows.append(((i + 1) / rate_hz, truth.height_m[y, x], truth.contact_force_n[y, x]))
    a = np.array(rows)
    n = len(a)
    trace = {"t": a[:, 0], "y": a[:, 1], "f": a[:, 2], "hold_end_s": end,
             "rendered": np.full(n, k_env), "estimated": np.full(n, np.nan)}
    m = force_metrics(trace, k_env)
    return {"k_env_n_per_m": k_env, "seed": seed, "held_n_per_m": m["held_n_per_m"], "ptp_m": m["ptp_m"]}


def local_table(rows: list[dict]) -> str:
    """The local baseline as Markdown: per spring, the held stiffness and the p-p over seeds."""
    lines = ["| spring | seeds | A renders locally (held) | pin p-p |", "|---|---|---|---|"]
    for k in sorted({r["k_env_n_per_m"] for r in rows}):
        these = [r for r in rows if r["k_env_n_per_m"] == k]
        held = [r["held_n_per_m"] for r in these]
        ptp = [r["ptp_m"] * 1e3 for r in these]
        lines.append(f"| {k:.0f} N/m | {len(these)} | {min(held):.1f}–{max(held):.1f} N/m "
                     f"({(min(held) / k - 1) * 100:+.0f}…{(max(held) / k - 1) * 100:+.0f} %) | "
                     f"{min(ptp):.2f}–{max(ptp):.2f} mm |")
    return "\n".join(lines)


def force_table(rows: list[dict]) -> str:
    """The force table as Markdown."""
    lines = ["| B's twin | link | spring | B's fit | fit settled after | model on A after the lift | "
             "A renders, 2nd press (held) | error | pin p-p | stable | 1st press (prior) held | 1st press p-p |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['twin']} | {r['link']} | {r['k_env_n_per_m']:.0f} N/m | {r['estimated_n_per_m']:.0f} N/m | "
                     f"{r['converge_s']:.2f} s | {r['model_after_s']:.2f} s | {r['held_n_per_m']:.1f} N/m | "
                     f"{r['error_pct']:+.0f} % | "
                     f"{r['ptp_m'] * 1e3:.2f} mm | {'yes' if r['ptp_m'] <= 0.25e-3 else 'no'} | "
                     f"{r['first_press_held_n_per_m']:.1f} N/m | {r['first_press_ptp_m'] * 1e3:.2f} mm |")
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
    forcep = sub.add_parser("force", help="B's environment (a spring) rendered on A, loopback / delay / loss, "
                                          "and with B's twin off its controllers' model")
    forcep.add_argument("--only", choices=[c[0] for c in FORCE_CONDITIONS], action="append",
                        help="measure these rows only")
    forcep.add_argument("--friction", type=float, default=0.3,
                        help="the model-error rows: B's twin's Coulomb friction off by this fraction (default +0.3)")
    forcep.add_argument("--out", help="write every row as JSON here")
    args = parser.parse_args(argv)
    if args.what == "force":
        from ..device import Device

        friction = Device.simulated().params["pin"]["coulomb_friction_n"]
        twins = [("nominal", None),
                 (f"friction {args.friction:+.0%}", {"pin.coulomb_friction_n": friction * (1 + args.friction)})]
        rows = []
        for twin, overrides in twins:
            for label, delay, loss in FORCE_CONDITIONS:
                if args.only and label not in args.only:
                    continue
                for k in FORCE_SPRINGS:
                    print(f"measuring {twin}, {label}, {k:g} N/m …", file=sys.stderr, flush=True)
                    rows.append({"twin": twin, "link": label, **measure_force(k, delay, loss, overrides)})
        print("B's spring rendered on A (gt-5x5 twins in one process over Zenoh on loopback; a hand pressing "
              f"A's pin {FORCE_PIN} for {FORCE_RAMP_S:g} s up and {FORCE_HOLD_S:g} s held; the last "
              f"{FORCE_TAIL_S:g} s measured)\n")
        print(force_table(rows))
        local = [measure_local(k, seed) for k in FORCE_SPRINGS for seed in range(LOCAL_SEEDS)]
        print(f"\nThe baseline: A alone rendering the true spring locally (no link), the same press, "
              f"twin seeds 0–{LOCAL_SEEDS - 1}\n")
        print(local_table(local))
        if args.out:
            with open(args.out, "w") as f:
                json.dump({"link": rows, "local": local}, f, indent=1)
        return 0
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
