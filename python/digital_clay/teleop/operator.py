"""The operator's end on Zenoh, beside a served clay (``dclay teleop``; ``docs/teleoperation.md``).

:class:`TeleopLink` is an ``attach`` hook of :func:`digital_clay.server.serve`. It puts the
clay on Zenoh with a :class:`~digital_clay.net.node.NetNode` that publishes the clay's touches
and renders the remote's models by admittance (capped at
:func:`~.coupling.stable_maximum`, each pin's own), and beside it:

* displays the remote surface (``state/heights``) when :class:`~.coupling.SurfaceFollower`
  says so;
* keeps the remote's scene (``state/scene``) and geometry (its ``capabilities``) for the page;
* moves the remote's carriage (``cmd/carriage``), refusing a position out of the scene's range;
* watches the remote: silent for :data:`LOST_AFTER_S`, or its liveliness token gone, the link
  is *lost* — the clay goes rigid (the surface holds its shape, a touched pin holds) and stops
  following; when the remote is heard again the rendering comes back.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque

import numpy as np

from ..net import wire
from ..net.launch import query
from ..net.node import LinkShim, NetNode
from ..net.session import Keys, NetConfig, publisher
from . import coupling

#: The remote counts as lost once silent this long, s (its surface comes at 30 Hz).
LOST_AFTER_S = 0.3
#: How often the watchdog looks, s.
WATCH_S = 0.05
#: A remote pin's force over this, N, in a scene state is logged once per touch (latency events).
FORCE_EVENT_N = 0.1


class TeleopLink:
    """The local clay ``name`` coupled to remote ``remote`` over ``config``; ``shim`` delays and
    drops what the clay receives (as for any node)."""

    def __init__(self, remote: str = "remote", name: str = "clay", config: NetConfig | None = None,
                 shim: LinkShim | None = None, prior_n_per_m: float = 100.0):
        self.remote = Keys(remote)
        self.name = Keys(name).name
        if self.remote.name == self.name:
            raise ValueError(f"the clay and its remote cannot both be named {name!r}")
        self.config = config or NetConfig()
        self.shim = shim
        self.prior_n_per_m = prior_n_per_m
        self.node: NetNode | None = None
        self.service = None
        self._loop = None
        self._declared: list = []
        self._carriage_pub = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counters = wire.Counters()
        self.follower: coupling.SurfaceFollower | None = None
        #: The remote's capabilities (size, scene, geometry, carriage range), once answered.
        self.capabilities: dict | None = None
        self.scene: dict | None = None
        self.remote_status: dict | None = None
        self._heard = -np.inf
        self._alive = False
        self.lost = True
        self.lost_since = time.monotonic()
        self.losses = 0
        self.message = "waiting for the remote"
        #: Latency events (wall clock ns): ``force_heard``, a touched avatar pin's force first in a scene state.
        self.events: deque = deque(maxlen=400)
        self._pressing: set[tuple[int, int]] = set()

    # --- lifecycle -----------------------------------------------------------------------------

    def attach(self, service, loop):
        """Start on the server's event loop; returns :meth:`close`."""
        self.service, self._loop = service, loop
        self.follower = coupling.SurfaceFollower(service.device.params["pin"]["stroke_m"])
        self.node = NetNode(service, self.name, self.config, render_from=(self.remote.name,),
                            prior_stiffness=self.prior_n_per_m,
                            render_ceiling=coupling.ceilings(service.device),
                            render_damping_ratio=coupling.RENDER_DAMPING_RATIO,
                            shim=self.shim).start(loop)
        session = self.node.session
        r = self.remote
        self._declared.append(session.declare_subscriber(r.heights, self._on_heights))
        self._declared.append(session.declare_subscriber(r.scene, self._on_scene))
        self._declared.append(session.declare_subscriber(r.status, self._on_status))
        self._declared.append(session.liveliness().declare_subscriber(r.alive, self._on_alive, history=True))
        service.teleop = self
        # Until the remote is heard the clay holds its shape.
        loop.call_soon_threadsafe(self._go_rigid)
        self._thread = threading.Thread(target=self._watch, name="teleop-watch", daemon=True)
        self._thread.start()
        return self.close

    def close(self) -> None:
        """Leave the network (the node's session closes with it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for d in self._declared:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing under us
                pass
        self._declared.clear()
        if self.node is not None:
            self.node.close()
        if self.service is not None:
            self.service.teleop = None

    # --- what arrives (Zenoh's threads) ------------------------------------------------------

    def _heard_now(self) -> None:
        with self._lock:
            self._heard = time.monotonic()

    def _on_heights(self, sample) -> None:
        message = self.counters.take(str(sample.key_expr), sample.payload.to_bytes(), wire.KIND_HEIGHTS)
        if message is not None and not (self.shim is not None and self.shim.drops()):
            self._later(self._take_heights, message.body.heights_m)

    def _on_scene(self, sample) -> None:
        message = self.counters.take(str(sample.key_expr), sample.payload.to_bytes(), wire.KIND_STATUS)
        if message is not None and not (self.shim is not None and self.shim.drops()):
            self._later(self._take_scene, message.body)

    def _on_status(self, sample) -> None:
        message = self.counters.take(str(sample.key_expr), sample.payload.to_bytes(), wire.KIND_STATUS)
        if message is not None:
            with self._lock:
                self.remote_status = message.body

    def _on_alive(self, sample) -> None:
        import zenoh

        self._alive = sample.kind == zenoh.SampleKind.PUT
        if self._alive:
            self._heard_now()

    def _later(self, fn, *args) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        delay = self.shim.delay_s if self.shim is not None else 0.0
        if delay > 0:
            loop.call_soon_threadsafe(loop.call_later, delay, fn, *args)
        else:
            loop.call_soon_threadsafe(fn, *args)

    # --- on the event loop -------------------------------------------------------------------

    def _take_heights(self, heights: np.ndarray) -> None:
        """The remote surface, arrived (after the shim): displayed when the follower says so."""
        self._heard_now()
        dev = self.service.device
        if heights.shape != (dev.rows, dev.cols):
            self.counters.count("rejected", f"{self.remote.heights}: {heights.shape[1]}×{heights.shape[0]} heights "
                                            f"for this {dev.cols}×{dev.rows} clay")
            return
        if self.lost:
            return
        pressed = bool((dev.snapshot()["signals"]["hot_area"] > 0.5).any())
        shape = self.follower.update(heights, time.monotonic(), pressed)
        if shape is not None:
            self._display(shape)

    def _take_scene(self, body: dict) -> None:
        """The remote scene, arrived (after the shim): kept for the page once it has every field
        at this clay's size (else counted as malformed); a touched avatar pin's first force over
        :data:`FORCE_EVENT_N` is logged."""
        n = self.service.device.rows * self.service.device.cols
        try:
            touched = {(int(x), int(y)) for x, y in body["touched"]}
            forces = [float(f) for f in body["forces_n"]]
            ok = (len(forces) == len(body["heights_m"]) == n and len(body["carriage_m"]) == 3
                  and isinstance(body["poses"], dict) and isinstance(body["time_s"], (int, float)))
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            self.counters.count("malformed", f"{self.remote.scene}: a scene state needs time_s, carriage_m, poses, "
                                             f"touched and {n} heights_m and forces_n")
            return
        self._heard_now()
        with self._lock:
            self.scene = body
        cols = self.service.device.cols
        self._pressing &= touched
        for x, y in touched - self._pressing:
            if 0 <= y * cols + x < n and forces[y * cols + x] > FORCE_EVENT_N:
                self._pressing.add((x, y))
                self.events.append({"event": "force_heard", "pin": [x, y], "t_ns": time.time_ns(),
                                    "force_n": forces[y * cols + x]})

    def _display(self, shape: np.ndarray) -> None:
        try:
            self.service.display(shape, clip=True)
        except (ValueError, TypeError) as e:
            self.counters.count("rejected", f"displaying the remote surface: {e}")

    def _go_rigid(self) -> None:
        try:
            self.service.set_haptic_mode("rigid")
        except (ValueError, TypeError) as e:
            self.counters.count("rejected", f"holding the clay rigid: {e}")

    def _come_back(self) -> None:
        """The remote is heard again: once no pin is pressed (a model reaches a pin only at zero
        stored energy), the rendering comes back and the surface is shown afresh."""
        if self.lost or self._loop is None or self._loop.is_closed():
            return
        if bool((self.service.device.snapshot()["signals"]["hot_area"] > 0.5).any()):
            self._loop.call_later(WATCH_S, self._come_back)
            return
        if self.node is not None:
            self.node.restore_rendering()
        if self.follower is not None:
            self.follower.shown = None

    # --- the watchdog ------------------------------------------------------------------------

    def _watch(self) -> None:
        while not self._stop.wait(WATCH_S):
            try:
                self._watch_once()
            except Exception as e:  # noqa: BLE001 - the watchdog must outlive one bad look
                self.counters.count("send_errors", f"teleop watchdog: {e}")

    def _watch_once(self) -> None:
        now = time.monotonic()
        with self._lock:
            silent = now - self._heard
        heard = silent < LOST_AFTER_S and self._alive
        if heard and self.capabilities is None:
            self._ask_capabilities()
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        if self.lost and heard and self.capabilities is not None:
            self.lost, self.message = False, ""
            loop.call_soon_threadsafe(self._come_back)
        elif not self.lost and not heard:
            self.lost, self.lost_since, self.losses = True, now, self.losses + 1
            self.message = (f"the remote {self.remote.name!r} stopped" if not self._alive else
                            f"nothing from the remote {self.remote.name!r} for {silent:.1f} s")
            # A remote that comes back may be another scene or size: asked again then.
            self.capabilities = None
            loop.call_soon_threadsafe(self._go_rigid)

    def _ask_capabilities(self) -> None:
        session = self.node.session if self.node is not None else None
        if session is None:
            return
        caps = query(session, self.remote.capabilities, timeout_s=1.0)
        if caps is None:
            return
        dev = self.service.device
        if (caps.get("rows"), caps.get("cols")) != (dev.rows, dev.cols):
            self.message = (f"the remote {self.remote.name!r} has {caps.get('cols')}×{caps.get('rows')} avatar pins; "
                            f"this clay has {dev.cols}×{dev.rows}")
            return
        for key, ours, label in (("pitch_m", dev.params["device"]["pin_pitch_m"], "pitch"),
                                 ("stroke_m", dev.params["pin"]["stroke_m"], "stroke")):
            theirs = caps.get(key)
            if not isinstance(theirs, (int, float)) or abs(theirs - ours) > 1e-6:
                self.message = (f"the remote {self.remote.name!r}'s avatar pins have a {label} of "
                                f"{theirs * 1e3 if isinstance(theirs, (int, float)) else theirs} mm; "
                                f"this clay's pins {ours * 1e3:g} mm")
                return
        self.capabilities = caps

    # --- the API -------------------------------------------------------------------------------

    def move_carriage(self, x_m: float, y_m: float, z_m: float) -> None:
        """Move the remote's carriage to ``(x, y, z)`` m; a position out of the scene's range, or
        no remote yet, raises ``ValueError`` saying which."""
        caps = self.capabilities
        if caps is None or self.node is None or self.node.session is None:
            raise ValueError(f"the remote {self.remote.name!r} has not answered yet: there is no carriage to move")
        for axis, v, (lo, hi) in zip("xyz", (x_m, y_m, z_m), caps["carriage_range_m"]):
            if not (np.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"carriage {axis} = {v * 1e3:g} mm is outside the scene's range "
                                 f"[{lo * 1e3:g}, {hi * 1e3:g}] mm")
        if self._carriage_pub is None:
            self._carriage_pub = publisher(self.node.session, self.remote.carriage_cmd)
            self._declared.append(self._carriage_pub)
        self._carriage_pub.put(json.dumps({"x": x_m, "y": y_m, "z": z_m}))

    def latency_events(self) -> dict:
        """The latency events (wall clock ns) of both ends: the clay's (``touch_start`` from its
        node, ``force_heard`` from this link) and the remote's (``remote_moved``,
        ``remote_pressing``; asked over Zenoh, empty if it does not answer within 1 s)."""
        clay = list(self.node.stats()["events"]) if self.node is not None else []
        clay += list(self.events)
        session = self.node.session if self.node is not None else None
        answer = query(session, self.remote.stats, timeout_s=1.0) if session is not None else None
        return {"clay": clay, "remote": (answer or {}).get("events", [])}

    def state(self) -> dict:
        """The link and the remote scene now (SI): ``connected``, ``message``, the lost time, the
        scene (poses, the avatar pins' heights and forces, the carriage), each pin's model."""
        with self._lock:
            scene, status, silent = self.scene, self.remote_status, time.monotonic() - self._heard
        models = None
        if self.node is not None and self.node.renderer is not None:
            r = self.node.renderer
            dev = self.service.device
            models = [[r.rendered.get((x, y), r.prior) for x in range(dev.cols)] for y in range(dev.rows)]
        return {"remote": self.remote.name, "connected": not self.lost, "message": self.message,
                "silent_s": float(silent) if np.isfinite(silent) else None,
                "lost_for_s": (time.monotonic() - self.lost_since) if self.lost else 0.0, "losses": self.losses,
                "scene": scene, "remote_status": status, "rendered_n_per_m": models,
                "capabilities": self.capabilities, "counters": self.counters.as_dict()}
