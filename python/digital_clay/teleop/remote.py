"""The remote site as a Zenoh node: ``dclay teleop-remote SCENE --operator NAME`` (``docs/teleoperation.md``).

:class:`RemoteNode` runs a :class:`~.coupling.RemoteSite` on the wall clock, a tick of
:data:`~.coupling.TICK_S` at a time (catching up by whole ticks after a late wake-up, at most
:data:`MAX_CATCH_UP_S` at once), as device ``name`` under the usual keys
(:mod:`digital_clay.net.session`):

* it takes the operator's touches from ``clay/OPERATOR/state/touch`` (the local clay's owned
  touches, published by its :class:`~digital_clay.net.node.NetNode`) and carriage moves from
  ``clay/NAME/cmd/carriage`` (JSON ``{"x": m, "y": m, "z": m}``; one out of the scene's range is
  refused and counted, with the range, in the status);
* it publishes the surface on ``state/heights``, each pin's model on ``state/environment``,
  the scene's poses, the pins' forces and the carriage on ``state/scene`` (JSON), and its
  status; the ``capabilities`` query answers the effector's size and the scene's geometry.

Touches silent for ``peer_timeout_s`` (the operator's keepalive is 0.1 s) are let go, so a
lost operator leaves the avatar pins resting. A ``delay_s``/``loss`` shim (as
:class:`~digital_clay.net.node.LinkShim`) holds back what the node receives.
"""

from __future__ import annotations

import json
import random
import threading
import time
from collections import deque

import numpy as np

from ..net import wire
from ..net.session import Keys, NetConfig, close_session, publisher
from . import coupling, scene as scenes

#: The most scene time stepped at one wake-up to catch up with the wall clock, s.
MAX_CATCH_UP_S = 0.05
#: A touched avatar pin counts as moved this far down from where its touch found it, m, and
#: as pressing once its force is over this, N (latency events).
MOVED_M = 0.5e-3
FORCE_EVENT_N = 0.1
#: Latency events kept for the stats query.
EVENTS_KEPT = 400
#: The rates the surface, the scene and the status go out at, Hz, and the models' period, s.
HEIGHTS_HZ = 30.0
SCENE_HZ = 30.0
STATUS_HZ = 5.0
MODEL_PERIOD_S = 0.1


class RemoteNode:
    """``site`` on Zenoh as device ``name``, coupled to the clay named ``operator``."""

    def __init__(self, site: coupling.RemoteSite, name: str = "remote", operator: str = "clay",
                 config: NetConfig | None = None, delay_s: float = 0.0, loss: float = 0.0, seed: int = 0,
                 peer_timeout_s: float = 1.0):
        self.site = site
        self.keys = Keys(name)
        self.operator = Keys(operator)
        if self.keys.name == self.operator.name:
            raise ValueError(f"the remote and the operator cannot both be named {name!r}")
        self.config = config or NetConfig()
        self.inbox = coupling.DelayLine(delay_s, loss, seed)
        self.peer_timeout_s = float(peer_timeout_s)
        self.counters = wire.Counters()
        self.epoch = random.getrandbits(32)
        self._seq: dict[str, int] = {}
        self._pubs: dict = {}
        self._declared: list = []
        self._session = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._touches: list[wire.Touch] = []
        self._touch_heard = -np.inf
        eff = site.scene.effector
        self.lsb_nm = wire.height_lsb_nm(eff.stroke_m)
        self.geometry = site.scene.geometry()
        self._geom_ids = [g["id"] for g in self.geometry]
        #: Latency events (wall clock ns): ``remote_moved`` and ``remote_pressing`` per touch.
        self.events: deque = deque(maxlen=EVENTS_KEPT)
        self._events_lock = threading.Lock()
        #: Touched pin -> (its height when its touch arrived, m; moved logged; pressing logged).
        self._watched: dict[tuple[int, int], list] = {}
        #: Scene seconds stepped per wall second, over the last status period.
        self.real_time_factor = 0.0
        self.late_ticks = 0

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> "RemoteNode":
        """Open the session, declare the keys and start stepping the scene."""
        self._session = session = self.config.open()
        try:
            k = self.keys
            for key in (k.heights, k.environment, k.status, k.scene):
                self._pubs[key] = publisher(session, key)
            self._declared.append(session.declare_subscriber(self.operator.touch, self._on_touch))
            self._declared.append(session.declare_subscriber(k.carriage_cmd, self._on_carriage))
            self._declared.append(session.declare_queryable(k.capabilities, self._on_capabilities))
            self._declared.append(session.declare_queryable(k.stats, self._on_stats))
            self._declared.append(session.liveliness().declare_token(k.alive))
        except BaseException:
            self.close()
            raise
        self._thread = threading.Thread(target=self._run, name=f"remote-{self.keys.name}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop stepping and leave the network."""
        session, self._session = self._session, None
        close_session(session, self._declared, self._stop, self._thread)

    # --- receiving (Zenoh's threads) -------------------------------------------------------------

    def _on_touch(self, sample) -> None:
        message = self.counters.take(str(sample.key_expr), sample.payload.to_bytes(), wire.KIND_TOUCH)
        if message is not None:
            self.inbox.put(time.monotonic(), ("touch", message.body))

    def _on_carriage(self, sample) -> None:
        try:
            body = json.loads(sample.payload.to_bytes())
            x, y, z = (float(body[a]) for a in "xyz")
        except (ValueError, TypeError, KeyError) as e:
            self.counters.count("malformed", f"{self.keys.carriage_cmd}: a carriage move is JSON "
                                             f'{{"x": m, "y": m, "z": m}} ({e})')
            return
        self.inbox.put(time.monotonic(), ("carriage", (x, y, z)))

    def _on_capabilities(self, query) -> None:
        query.reply(query.key_expr, wire.encode_json(wire.KIND_CAPABILITIES, self.epoch, 0, self.capabilities()))

    def _on_stats(self, query) -> None:
        with self._events_lock:
            events = list(self.events)
        body = {"name": self.keys.name, "counters": self.counters.as_dict(), "events": events}
        query.reply(query.key_expr, wire.encode_json(wire.KIND_STATUS, self.epoch, 0, body))

    def _watch_touches(self) -> None:
        """Log the first moment each touched pin moved, and pressed, after its touch arrived."""
        touched = self.site.touch_starts()
        for pin in list(self._watched):
            if pin not in touched:
                del self._watched[pin]
        if not touched:
            return
        q, f = self.site.scene.heights(), self.site.scene.forces()
        for (x, y) in touched:
            w = self._watched.setdefault((x, y), [float(q[y, x]), False, False])
            for i, event, due in ((1, "remote_moved", w[0] - q[y, x] > MOVED_M),
                                  (2, "remote_pressing", f[y, x] > FORCE_EVENT_N)):
                if due and not w[i]:
                    w[i] = True
                    with self._events_lock:
                        self.events.append({"event": event, "pin": [x, y], "t_ns": time.time_ns(),
                                            "force_n": float(f[y, x])})

    def capabilities(self) -> dict:
        """The effector's size, the scene and its geometry, the carriage's range, the keys."""
        eff, sc = self.site.scene.effector, self.site.scene
        return {"name": self.keys.name, "kind": "teleop-remote", "scene": sc.name, "rows": eff.rows, "cols": eff.cols,
                "pitch_m": eff.pitch_m, "stroke_m": eff.stroke_m, "pin_radius_m": eff.pin_radius_m,
                "carriage_range_m": [list(r) for r in sc.carriage_range], "geometry": self.geometry,
                "wire_version": wire.WIRE_VERSION,
                "keys": {"heights": self.keys.heights, "environment": self.keys.environment,
                         "scene": self.keys.scene, "status": self.keys.status, "carriage": self.keys.carriage_cmd}}

    # --- the scene's thread --------------------------------------------------------------------

    def _next(self, key: str) -> int:
        self._seq[key] = self._seq.get(key, 0) + 1
        return self._seq[key]

    def _apply_inbox(self, now: float) -> None:
        for kind, item in self.inbox.take(now):
            if kind == "touch":
                self._touches, self._touch_heard = list(item), now
                self.site.take_touches(self._touches)
            else:
                try:
                    self.site.scene.move_carriage(*item)
                except scenes.SceneError as e:
                    self.counters.count("rejected", str(e))
        if self._touches and now - self._touch_heard > self.peer_timeout_s:
            self._touches = []
            self.site.take_touches([])

    def _run(self) -> None:
        start_wall = time.monotonic()
        start_scene = self.site.scene.time_s
        next_heights = next_scene = next_status = next_model = 0.0
        status_wall, status_scene = start_wall, start_scene
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self._apply_inbox(now)
                behind = (now - start_wall) - (self.site.scene.time_s - start_scene)
                if behind > MAX_CATCH_UP_S:  # too late to catch up: drop the debt, count it
                    self.late_ticks += int(round((behind - MAX_CATCH_UP_S) / coupling.TICK_S))
                    start_wall += behind - MAX_CATCH_UP_S
                    behind = MAX_CATCH_UP_S
                ticks = int(behind / coupling.TICK_S)
                if ticks > 0:
                    self.site.step(ticks * coupling.TICK_S)
                    self._watch_touches()
                self._publish(now, next_heights, next_scene, next_model)
                if now >= next_heights:
                    next_heights = now + 1.0 / HEIGHTS_HZ
                if now >= next_scene:
                    next_scene = now + 1.0 / SCENE_HZ
                if now >= next_model:
                    next_model = now + MODEL_PERIOD_S
                if now >= next_status:
                    elapsed = now - status_wall
                    if elapsed > 0:
                        self.real_time_factor = (self.site.scene.time_s - status_scene) / elapsed
                    status_wall, status_scene = now, self.site.scene.time_s
                    next_status = now + 1.0 / STATUS_HZ
                    self._put_json(self.keys.status, wire.KIND_STATUS, self.status())
            except Exception as e:  # noqa: BLE001 - the node must outlive one bad step or publish
                self.counters.count("send_errors", f"remote: {e}")
                if self._session is None:
                    return
            self._stop.wait(max(coupling.TICK_S - (time.monotonic() - now), 0.0))

    def _put_json(self, key: str, kind: int, body: dict) -> None:
        self._pubs[key].put(wire.encode_json(kind, self.epoch, self._next(key), body))

    def _publish(self, now: float, next_heights: float, next_scene: float, next_model: float) -> None:
        sc = self.site.scene
        if now >= next_heights:
            key = self.keys.heights
            self._pubs[key].put(wire.encode_heights(self.epoch, self._next(key), sc.time_s, self.site.surface(),
                                                    self.lsb_nm))
        if now >= next_model:
            key = self.keys.environment
            self._pubs[key].put(wire.encode_environment(self.epoch, self._next(key), sc.time_s, self.site.models()))
        if now >= next_scene:
            self._put_json(self.keys.scene, wire.KIND_STATUS, self.scene_state())

    def scene_state(self) -> dict:
        """What ``state/scene`` carries (SI): time, carriage, each drawn geom's pose
        (``[x, y, z, qw, qx, qy, qz]`` by geom id), each avatar pin's height and force."""
        sc = self.site.scene
        poses = sc.poses(self._geom_ids)
        return {"time_s": sc.time_s, "carriage_m": list(sc.carriage_m),
                "poses": {str(g): [round(float(v), 6) for v in row] for g, row in zip(self._geom_ids, poses)},
                "heights_m": [round(float(v), 6) for v in sc.heights().ravel()],
                "forces_n": [round(float(v), 5) for v in sc.forces().ravel()],
                "touched": [[x, y] for (x, y) in self.site.touch_starts()]}

    def status(self) -> dict:
        """What ``state/status`` carries: scene time, the real-time factor, touches, counters."""
        return {"name": self.keys.name, "scene": self.site.scene.name, "time_s": self.site.scene.time_s,
                "real_time_factor": self.real_time_factor, "late_ticks": self.late_ticks,
                "touches": len(self._touches), "counters": self.counters.as_dict()}


def run_remote(scene: str, name: str = "remote", operator: str = "clay", device: str = "gt-5x5",
               size: tuple[int, int] | None = None, config: NetConfig | None = None, delay_s: float = 0.0,
               loss: float = 0.0) -> int:
    """``dclay teleop-remote``: run ``scene`` as the remote site of clay ``operator`` (whose
    device file ``device`` gives the effector's pitch and stroke; ``size`` its rows×cols if not
    the file's, ``(rows, cols)``) until interrupted."""
    from ..device import Device

    params = Device.simulated(1, 1, device=device).params
    if size is not None:
        rows, cols = size
        params = {**params, "device": {**params["device"], "rows": rows, "cols": cols}}
    site = coupling.RemoteSite(scenes.load(scene, scenes.Effector.of(params)))
    node = RemoteNode(site, name, operator, config, delay_s, loss).start()
    eff = site.scene.effector
    print(f"dclay teleop-remote: {name} runs scene {site.scene.name} with {eff.cols}x{eff.rows} avatar pins for "
          f"{operator} (Ctrl-C stops)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        node.close()
    return 0
