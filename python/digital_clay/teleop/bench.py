"""The teleoperation figures: ``python -m digital_clay.teleop.bench [--quick] [--out DIR]``.

For every shipped scene and every link condition (loopback, +20/50/100 ms, 20 % loss), the local
5×5 twin and the MuJoCo remote run coupled in device time (:class:`~.coupling.Cosimulation`):
once the remote surface is displayed and every pin has its model, a hand presses every pin
that has something under it, a column at a time (the matrix drive renders one column at once),
ramped over 1.5 s to the force that sinks it 3 mm into its object (held within 0.35–0.5 N),
holds 4 s and lets go. Per pin it measures:

* the **rendered stiffness**: the hand's mean force over the hold's last 2 s over the pin's
  mean depth below its shape, against the object's stiffness measured by a probe in the scene
  (:func:`~.scene.probe_stiffness`, the middle pin) — for the rigid block, against the pin's
  stable maximum (:func:`~.coupling.stable_maximum`, each pin's own);
* **stability**: the local and the avatar pin's peak-to-peak over the same 2 s, against one
  sensor count (0.25 mm);
* the **energy created**: the most the local pin ever gave back beyond what the hand put in
  (:class:`~.coupling.EnergyMonitor`), against the sensor's resolution at the held force
  (force × one count);
* the **latency** from the touch leaving the clay to the avatar pin moving 0.5 mm.

Each figure is given over every pressed pin (min / median / max), on the controllers' own twin
and on an off-model twin (another spread, friction and leak 30 % up, flows 20 % down). The
hinged lid's closing under the press and each scene's step rate (scene seconds per wall
second, against the 1 kHz real time a coupling needs) come last. Writes ``report.md`` and
``figures.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ..device import Device
from ..experiments.ch7 import RIGID_OFF_MODEL
from . import coupling, scene as scenes

#: The link conditions: name -> (one-way delay s, loss fraction); "clay alone" renders the same
#: models with nothing sent to the remote (the baseline).
LINKS = {"clay alone": (0.0, 0.0), "loopback": (0.0, 0.0), "+20 ms": (0.02, 0.0), "+50 ms": (0.05, 0.0),
         "+100 ms": (0.1, 0.0), "20 % loss": (0.0, 0.2)}
#: The twins: the controllers' own and one off their model, and the links each is run over.
TWINS = {"own twin": None, "off-model": RIGID_OFF_MODEL}
TWIN_LINKS = {"own twin": tuple(LINKS), "off-model": ("clay alone", "loopback", "+100 ms")}
#: How deep each press sinks its pin into its object, m, and the force range it may take, N:
#: at least what the hot area takes as a touch on a sealed pin (0.25 N by the force estimate,
#: with a margin for its noise), at most what an open column holds against the line (≈0.8 N)
#: with a margin.
PRESS_DEPTH_M = 3e-3
PRESS_FORCE_N = (0.35, 0.5)
#: The press: ramp, hold, release, s; the figures come from the hold's last HOLD_TAIL_S.
RAMP_S, HOLD_S, RELEASE_S, HOLD_TAIL_S = 1.5, 4.0, 1.0, 2.0
#: Between one column's release and the next column's press, s.
GAP_S = 1.5
#: Time for the probes (a sweep of 25 pins takes 10 s), the models and the surface's display before the press, s.
SETTLE_S = 11.0
#: A held pin lower than this is on its bottom stop, m.
BOTTOM_BAND_M = 1e-3
#: One sensor count, m (the stability and energy resolution).
COUNT_M = 0.25e-3
#: Within this fraction of the object's stiffness a soft object's rendering meets its target.
STIFFNESS_TOLERANCE = 0.15


def object_stiffness(name: str, effector: scenes.Effector, pin: tuple[int, int] | None = None) -> float:
    """The object's stiffness under ``pin`` (default the middle one), N/m, by the scene's own
    probe on a fresh load of the scene."""
    scene = scenes.load(name, effector)
    pin = pin if pin is not None else (effector.cols // 2, effector.rows // 2)
    return scenes.probe_stiffness(scene, pin)["stiffness_n_per_m"]


def object_stiffnesses(name: str, effector: scenes.Effector, pins) -> dict[tuple[int, int], float]:
    """The object's stiffness under each of ``pins``, N/m (infinite where it holds the pin's
    full force within the probe's first depths; NaN where nothing is under the pin)."""
    out = {}
    for p in pins:
        try:
            out[p] = object_stiffness(name, effector, p)
        except scenes.SceneError:
            out[p] = float("nan")
    return out


def press_every_pin(name: str, delay_s: float = 0.0, loss: float = 0.0, twin_overrides: dict | None = None,
                    seed: int = 0, columns: tuple[int, ...] | None = None,
                    objects: dict[tuple[int, int], float] | None = None, couple: bool = True) -> dict:
    """Couple a 5×5 twin to scene ``name`` over a link of ``delay_s`` and ``loss`` and press
    every pin with something under it (of ``columns`` only, if given), a column at a time; the
    per-pin figures (see the module's doc). ``objects`` is the object's stiffness under each pin
    (:func:`object_stiffnesses`; probed here if not given). With ``couple`` off the clay renders
    the same models with no touch going to the remote (the local rendering alone)."""
    dev = Device.simulated(5, 5, seed=seed, twin_overrides=twin_overrides)
    dev.set_recording(False)
    site = coupling.RemoteSite(scenes.load(name, scenes.Effector.of(dev.params)))
    co = coupling.Cosimulation(dev, site, delay_s, loss, seed, couple=couple)
    co.run(SETTLE_S)
    models = {(m.x, m.y): m.stiffness_n_per_m for m in site.models()}
    pressed = [p for p in models if site.surface()[p[1], p[0]] > 0.0 and (columns is None or p[0] in columns)]
    if objects is None:
        objects = object_stiffnesses(name, scenes.Effector.of(dev.params), pressed)
    ceiling = co.operator.stable_max
    forces = {p: float(np.clip(min(models[p], ceiling[p[1], p[0]]) * PRESS_DEPTH_M, *PRESS_FORCE_N)) for p in pressed}
    tail: dict[str, list] = {"force": [], "height": [], "remote": [], "remote_force": []}
    rest: dict[tuple[int, int], float] = {}
    asked: dict[tuple[int, int], float] = {}
    lid: list[float] = []
    # The matrix drive renders one column at a time (docs/haptics.md), so a column is pressed at once.
    for column in sorted({x for x, _ in pressed}):
        _wait_for_display(co)
        for p in (p for p in pressed if p[0] == column):
            dev.set_environment(p, "hand", force=([0.0, RAMP_S, RAMP_S + HOLD_S, RAMP_S + HOLD_S + RELEASE_S],
                                                  [0.0, forces[p], forces[p], 0.0]))
        before = _lid_angle(site)
        # Each pin's depth is counted from where it stood just before its press, and its model
        # is the one it renders then (a touch's fit may change it after the release).
        for p in (p for p in pressed if p[0] == column):
            rest[p] = float(dev.snapshot()["signals"]["true_height_m"][p[1], p[0]])
            asked[p] = co.operator.renderer.rendered.get(p, co.operator.renderer.prior)
        co.run(RAMP_S + HOLD_S - HOLD_TAIL_S)

        def sample(c, column=column):
            sig = c.device.snapshot()["signals"]
            for key, value in (("force", sig["contact_force_n"]), ("height", sig["true_height_m"]),
                               ("remote", c.site.scene.heights()), ("remote_force", c.site.forces())):
                tail[key].append((column, np.asarray(value)))

        co.run(HOLD_TAIL_S, sample)
        if before is not None:
            lid.append(_lid_angle(site) - before)
        co.run(RELEASE_S + GAP_S)
        for p in (p for p in pressed if p[0] == column):
            dev.set_environment(p, "free")

    def series(key: str, column: int) -> np.ndarray:
        return np.array([v for c, v in tail[key] if c == column])

    created = co.energy.created()
    per_pin = {}
    for p in pressed:
        x, y = p
        f, h, q, fr = (series(k, x) for k in ("force", "height", "remote", "remote_force"))
        depth = rest[p] - float(np.mean(h[:, y, x]))
        half = len(h) // 2
        latency = (co.moved_at[p] - co.touched_at[p]) if p in co.moved_at and p in co.touched_at else None
        held = float(np.mean(h[:, y, x]))
        per_pin[p] = {"taken": p in co.touched_at, "force_n": float(np.mean(f[:, y, x])), "depth_m": depth,
                      # A press that took the pin to its bottom stop renders the stop, not the object.
                      "bottomed": held < BOTTOM_BAND_M, "held_height_m": held,
                      # Transparency: what the avatar pushes the object with over what the hand pushes.
                      "remote_force_n": float(np.mean(fr[:, y, x])),
                      "rendered_n_per_m": float(np.mean(f[:, y, x]) / depth) if depth > COUNT_M else float("inf"),
                      "asked_n_per_m": asked[p],
                      "object_n_per_m": objects.get(p, float("nan")),
                      "stable_max_n_per_m": float(ceiling[y, x]),
                      "local_pp_m": float(np.ptp(h[:, y, x])), "remote_pp_m": float(np.ptp(q[:, y, x])),
                      # Bounded: the swing does not grow from the tail's first half to its second.
                      "bounded": bool(np.ptp(h[half:, y, x]) <= np.ptp(h[:half, y, x]) + COUNT_M
                                      and np.ptp(q[half:, y, x]) <= np.ptp(q[:half, y, x]) + COUNT_M),
                      "created_j": float(created[y, x]), "resolution_j": forces[p] * COUNT_M,
                      "latency_s": latency}
    return {"pins": per_pin, "lid_closed_rad": max(lid, key=abs) if lid else None,
            "displays": len(co.operator.displays)}


def _wait_for_display(co: coupling.Cosimulation, most_s: float = 10.0) -> None:
    """Run until no display is under way (a press during one is not rendered), at most ``most_s``."""
    end = co.time_s + most_s
    while co.device.snapshot()["busy"] and co.time_s < end:
        co.run(0.1)


def _lid_angle(site: coupling.RemoteSite) -> float | None:
    """The hinged lid's angle, rad (None in a scene without one)."""
    try:
        return float(site.scene.data.joint("hinge").qpos[0])
    except KeyError:
        return None


#: The served latency runs: presses per link condition, the force, how long each is held and
#: the rest after it, s.
SERVED_PRESSES = 6
SERVED_FORCE_N = 0.45
SERVED_HOLD_S, SERVED_REST_S = 2.0, 2.5


def served_latency(delay_ms: float = 0.0, loss: float = 0.0, presses: int = SERVED_PRESSES,
                   scene: str = "soft-block") -> dict:
    """``dclay teleop SCENE`` started as a user would (the clay served on the wall clock, the
    remote its own process, Zenoh on loopback, the shim's delay and loss on what each end
    receives), pressed ``presses`` times through the HTTP API with a force; per press, the wall
    clock from the clay's touch starting to the avatar pin moving 0.5 mm, and to the clay
    hearing the avatar's force over 0.1 N; also from the remote sensing that force to the clay
    hearing it. Returns each series in ms."""
    from ..net.launch import Child

    child = Child("teleop", scene, "--port", "0", "--delay-ms", str(delay_ms), "--loss", str(loss),
                  label="dclay teleop")
    try:
        child.wait_for("Digital Clay is serving", timeout_s=90.0)
        http = _Http(child.url)
        deadline = time.monotonic() + 60.0
        while not http.call("GET", "/api/teleop").get("connected"):
            if time.monotonic() > deadline:
                raise RuntimeError("the remote was not heard within 60 s")
            time.sleep(0.2)
        _wait_idle(http)
        for i in range(presses):
            pin = (1 + i % 3, 1 + (i // 3) % 3)
            http.call("POST", "/api/finger", {"x": pin[0], "y": pin[1], "force_n": SERVED_FORCE_N, "ramp_s": 0.1})
            time.sleep(SERVED_HOLD_S)
            http.call("DELETE", "/api/finger")
            time.sleep(SERVED_REST_S)
            _wait_idle(http)
        events = http.call("GET", "/api/teleop/events")
    finally:
        child.stop(grace_s=20.0)
    return _latencies(events)


class _Http:
    """JSON over HTTP to a served clay (the standard library's client: the benchmark needs no more)."""

    def __init__(self, url: str):
        self.base = url.split("?")[0].rstrip("/")

    def call(self, method: str, path: str, body: dict | None = None):
        """``method`` ``path`` with a JSON ``body``; the JSON answer."""
        import urllib.request

        data = json.dumps(body).encode() if body is not None else None
        request = urllib.request.Request(self.base + path, data=data, method=method,
                                         headers={"content-type": "application/json"} if data else {})
        with urllib.request.urlopen(request, timeout=10.0) as reply:
            return json.loads(reply.read() or b"null")


def _wait_idle(http, most_s: float = 20.0) -> None:
    """Wait until the served clay's display is not under way."""
    end = time.monotonic() + most_s
    while http.call("GET", "/api/telemetry").get("busy") and time.monotonic() < end:
        time.sleep(0.1)


def _latencies(events: dict) -> dict:
    """Pair each touch start with the remote's next events on that pin (ms)."""
    starts = [e for e in events["clay"] if e["event"] == "touch_start"]
    out: dict[str, list[float]] = {"press_to_moved_ms": [], "press_to_force_heard_ms": [], "force_to_heard_ms": []}

    def next_after(kind: str, pin, t_ns: int, source: list) -> int | None:
        later = [e["t_ns"] for e in source if e["event"] == kind and e["pin"] == pin and e["t_ns"] >= t_ns]
        return min(later) if later else None

    for s in starts:
        moved = next_after("remote_moved", s["pin"], s["t_ns"], events["remote"])
        pressing = next_after("remote_pressing", s["pin"], s["t_ns"], events["remote"])
        heard = next_after("force_heard", s["pin"], s["t_ns"], events["clay"])
        if moved is not None:
            out["press_to_moved_ms"].append((moved - s["t_ns"]) / 1e6)
        if heard is not None:
            out["press_to_force_heard_ms"].append((heard - s["t_ns"]) / 1e6)
        if heard is not None and pressing is not None and heard >= pressing:
            out["force_to_heard_ms"].append((heard - pressing) / 1e6)
    out["presses"] = len(starts)
    return out


def step_rate(name: str, seconds: float = 2.0) -> float:
    """Scene seconds stepped per wall second with every pin resting and probing (1 = real time)."""
    site = coupling.RemoteSite(scenes.load(name, scenes.Effector(5, 5, 0.010, 0.048)))
    start = time.perf_counter()
    site.step(seconds)
    return seconds / (time.perf_counter() - start)


def spread(values: list[float]) -> str:
    """min / median / max of ``values``."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return "–"
    return f"{v.min():.3g} / {np.median(v):.3g} / {v.max():.3g}"


def run(quick: bool = False, out: Path | None = None, scene_names: tuple[str, ...] | None = None) -> dict:
    """Every scene × link × twin (``quick``: the clay alone, loopback and +100 ms on the own
    twin only; ``scene_names``: those scenes only); writes
    the report to ``out`` if given and returns the figures."""
    effector = scenes.Effector(5, 5, 0.010, 0.048)
    twins = {"own twin": None} if quick else TWINS
    figures: dict = {"objects": {}, "runs": [], "step_rate": {}}
    for name in scene_names or tuple(scenes.SCENES):
        figures["objects"][name] = object_stiffness(name, effector)
        figures["step_rate"][name] = step_rate(name)
        under = object_stiffnesses(name, effector, [(x, y) for y in range(effector.rows) for x in range(effector.cols)])
        for twin, overrides in twins.items():
            for link in (("clay alone", "loopback", "+100 ms") if quick else TWIN_LINKS[twin]):
                delay, loss = LINKS[link]
                result = press_every_pin(name, delay, loss, overrides, objects=under, couple=link != "clay alone")
                figures["runs"].append({"scene": name, "twin": twin, "link": link, **_summary(result, figures["objects"][name], name)})
                print(f"{name:12s} {twin:9s} {link:10s} " + ", ".join(
                    f"{k} {v}" for k, v in figures["runs"][-1].items() if k in ("rendered_ratio", "within", "bounded", "created_ratio")),
                    flush=True)
    figures["latency"] = {}
    for link in ("loopback", "+20 ms", "+50 ms", "+100 ms", "20 % loss"):
        if quick and link not in ("loopback", "+100 ms"):
            continue
        delay, loss = LINKS[link]
        figures["latency"][link] = served_latency(delay * 1e3, loss, presses=3 if quick else SERVED_PRESSES)
        print(f"served {link:10s} " + ", ".join(f"{k} {spread(v)}" for k, v in figures["latency"][link].items()
                                               if isinstance(v, list)), flush=True)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "figures.json").write_text(json.dumps(figures, indent=1, default=float))
        (out / "report.md").write_text(report(figures))
    return figures


def _summary(result: dict, object_k: float, name: str) -> dict:
    every = result["pins"]
    # The stiffness and stability figures are of the presses the clay took as touches and that
    # stayed off the bottom stop; a press it did not take is held by the display (the hot area's
    # limits, docs/haptics.md), one that reached the stop renders the stop: both are counted
    # apart. The energy is every pressed pin's.
    pins = {p: v for p, v in every.items() if v["taken"] and not v.get("bottomed", False)}
    # Each pin against the object under it, or its stable maximum where the object is stiffer.
    def target(p: dict) -> float:
        return min(p["object_n_per_m"], p["stable_max_n_per_m"])

    ratios = [p["rendered_n_per_m"] / target(p) for p in pins.values()]
    settled = [p["local_pp_m"] <= COUNT_M and p["remote_pp_m"] <= COUNT_M for p in pins.values()]
    bounded = [p["bounded"] for p in pins.values()]
    created = [p["created_j"] / p["resolution_j"] for p in every.values()]
    latency = [p["latency_s"] for p in pins.values() if p["latency_s"] is not None]
    soft = all(p["object_n_per_m"] <= p["stable_max_n_per_m"] for p in pins.values())
    within = sum(abs(r - 1.0) <= STIFFNESS_TOLERANCE for r in ratios)
    # The two halves of the error: the clay's rendering of the model, the remote's model of the object.
    rendering = [p["rendered_n_per_m"] / p["asked_n_per_m"] for p in pins.values()]
    transparency = [p["remote_force_n"] / p["force_n"] for p in pins.values() if p["force_n"] > 0]
    modelling = [p["asked_n_per_m"] / target(p) for p in pins.values()]
    return {"pins": len(pins),
            "stable_max_n_per_m": spread([p["stable_max_n_per_m"] for p in every.values()]),
            "rendered_ratio": spread(ratios), "within": f"{within}/{len(pins)}",
            "rendering_ratio": spread(rendering), "model_ratio": spread(modelling),
            "transparency": spread(transparency),
            "settled": f"{sum(settled)}/{len(pins)}", "bounded": f"{sum(bounded)}/{len(pins)}",
            "local_pp_mm": spread([p["local_pp_m"] * 1e3 for p in pins.values()]),
            "remote_pp_mm": spread([p["remote_pp_m"] * 1e3 for p in pins.values()]),
            "created_ratio": spread(created), "created_max_j": max((p["created_j"] for p in every.values()), default=0.0),
            "pressed": len(every), "displays": result.get("displays", 0),
            "bottomed": sum(bool(v.get("bottomed")) for v in every.values()),
            "latency_ms": spread([v * 1e3 for v in latency]), "latency_pins": len(latency),
            "lid_closed_deg": (np.degrees(result["lid_closed_rad"]) if result["lid_closed_rad"] is not None else None),
            "soft": soft, "raw": {f"{x},{y}": v for (x, y), v in pins.items()}}


def report(figures: dict) -> str:
    """The figures as Markdown."""
    lines = ["# Teleoperation figures", "",
             "Written by `python -m digital_clay.teleop.bench`. The local 5×5 twin and the MuJoCo scene run coupled "
             "in device time; every pin with something under it is pressed 3 mm into its object and held.", "",
             "## The objects (probe in the scene, middle pin) and the scenes' step rate", "",
             "| scene | stiffness N/m | step rate × real time (1 kHz) |", "|---|---|---|"]
    for name, k in figures["objects"].items():
        lines.append(f"| {name} | {k:.0f} | {figures['step_rate'][name]:.1f} |")
    maxima = [r["stable_max_n_per_m"] for r in figures["runs"] if r["twin"] == "own twin"][:1]
    if maxima:
        lines += ["", f"Each pin's stable maximum, 2·f_c/Δ of its own friction (min / median / max): {maxima[0]} N/m; "
                      "an object stiffer than that under a pin is rendered at it."]
    lines += ["", "## Stiffness, stability, energy and latency, per pin (min / median / max)", "",
              "Rendered = the hand's force over the depth (from where the pin stood before its press), as a ratio "
              "to the object's stiffness under that pin (probed in the scene; the pin's stable maximum where the object "
              "is stiffer), split into the clay's rendering of the model it was sent and the remote's model of the "
              "object, over the presses the clay took as touches and that stayed off the bottom stop (counted / "
              "pressed; a press not taken is held by the display, one on the stop renders the stop: their count is "
              "in the bottom column). Avatar force / hand force: what the avatar pin pushes the object with over what the hand "
              "pushes the clay's pin with, held (1: transparent; the clay rendering soft sinks the pin further and "
              "the avatar with it). Settled = local and avatar pin within one count (0.25 mm) peak to peak while held; bounded "
              "= neither pin's swing grows by a count from the held tail's first second to its last. Energy created "
              "= the most a pin gave back beyond what the hand put in, over every pressed pin, as a ratio to the "
              "resolution (held force × one count; ≤ 0 is passive). Latency = from the touch leaving the clay to the "
              "avatar pin moving 0.5 mm.", "",
              "| scene | twin | link | counted / pressed | on the bottom stop | rendered / object | within 15 % | rendered / model | model / object "
              "| avatar force / hand force | settled | bounded | local p-p mm | avatar p-p mm "
              "| energy created / resolution | latency ms | lid closed ° |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in figures["runs"]:
        lid = f"{r['lid_closed_deg']:.1f}" if r["lid_closed_deg"] is not None else "–"
        lines.append(f"| {r['scene']} | {r['twin']} | {r['link']} | {r['pins']}/{r.get('pressed', r['pins'])} | "
                     f"{r.get('bottomed', '–')} | {r['rendered_ratio']} | {r['within']} | "
                     f"{r['rendering_ratio']} | {r['model_ratio']} | {r['transparency']} | "
                     f"{r['settled']} | {r['bounded']} | {r['local_pp_mm']} | {r['remote_pp_mm']} | {r['created_ratio']} | "
                     f"{r['latency_ms']} | {lid} |")
    if figures.get("latency"):
        lines += ["", "## End-to-end latency on the wall clock (dclay teleop, Zenoh on loopback; min / median / max, ms)",
                  "", "The clay served and the remote its own process, as `dclay teleop` starts them, the shim's delay "
                  "and loss on what each end receives; presses of 0.45 N through the HTTP API. Press → avatar moved: "
                  "the clay's touch starting to the avatar pin moving 0.5 mm; press → force at the clay: to the clay "
                  "hearing the avatar's force over 0.1 N; force → clay: from the remote sensing it to the clay hearing "
                  "it. The clay's own rendering needs no round trip: it renders the model it holds at once.", "",
                  "| link | presses | press → avatar moved | press → force at the clay | force → clay |",
                  "|---|---|---|---|---|"]
        for link, lat in figures["latency"].items():
            lines.append(f"| {link} | {lat['presses']} | {spread(lat['press_to_moved_ms'])} | "
                         f"{spread(lat['press_to_force_heard_ms'])} | {spread(lat['force_to_heard_ms'])} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """The command line."""
    parser = argparse.ArgumentParser(prog="python -m digital_clay.teleop.bench", description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="the clay alone, loopback and +100 ms on the own twin only")
    parser.add_argument("--out", type=Path, default=Path("out/teleop-bench"), help="where the report goes")
    parser.add_argument("--scene", action="append", choices=list(scenes.SCENES), dest="scenes",
                        help="only this scene (repeatable; default every shipped scene)")
    args = parser.parse_args(argv)
    run(args.quick, args.out, tuple(args.scenes) if args.scenes else None)
    print(f"report: {args.out / 'report.md'}")


if __name__ == "__main__":
    main()
