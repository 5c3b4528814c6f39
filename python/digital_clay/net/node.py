"""A served device on Zenoh: :class:`NetNode` publishes a :class:`DeviceService`'s state,
takes commands, answers queries and mirrors the touches of peer devices.

Nothing here enters the 1 kHz loop. The node's own thread reads the loop's lock-free snapshot
(:meth:`Device.snapshot`, ≈15 µs at 5×5) at ``poll_hz`` and publishes from it; everything that
changes the device (a shape, the mode, a mirrored touch) is handed to the server's event loop
(``loop.call_soon_threadsafe``), the thread every other service call runs on, and reaches the
loop through its lock-free queues as the server's own commands do.

**Mirroring without an echo.** A node publishes on ``state/touch`` only the touches it *owns*:
pins more than :data:`TOUCH_DEPTH_M` below their shape that its own surface took as touched
(the hot area) or that sank while no refresh runs, until they are back within
:data:`TOUCH_END_DEPTH_M`, and that were not put there by a peer. A node that mirrors peer ``B`` takes B's touches and presses its own pins by as much
(the twin's fingertip); those pins are owned by B, so they are never published back, and stay
masked for :data:`RELEASE_HOLDOFF_S` after B lets go (longer, up to :data:`MASK_MAX_S`, while
they are not back at the shape). The
whole set is sent on every change and at :data:`TOUCH_KEEPALIVE_S` while any is held (and, empty,
on :data:`EMPTY_RESENDS` keepalives after a release), so a lost best-effort payload is repaired by the next; a peer silent
for ``peer_timeout_s`` has its touches released.

**The force half: model-mediated teleoperation** (:mod:`.force`). A node with ``probe``
(the remote site, B) renders its peers' touches not by pressing its pins but by pushing the
lead touch's pin up into whatever is on it (on the twin, its environment: a spring, a stop)
with the touch's force, through the supply line's pressure (:meth:`Device.push`); it fits the
stiffness and contact height of what the pin presses from where it stops and the line's
force on it, and publishes that model on ``state/environment``. A node with
``render_from`` (the operator's site, A) renders a peer's model locally in the admittance mode
(an elastic material per pin, with the passivity controller on), so its own loop stays passive
whatever the delay; model updates reach the material by the energy-consistent rule of
:class:`~digital_clay.net.force.ModelRenderer`.
"""

from __future__ import annotations

import asyncio
import random
import threading
import time
from collections import deque

import numpy as np

from . import force, wire
from .session import Keys, NetConfig, close_session, publisher

#: A touch starts on a pin this far below its shape (m; four sensor counts) that the surface
#: took as touched (its hot area) or that sank while no refresh runs.
TOUCH_DEPTH_M = 1.0e-3
#: A touch goes on while its pin is this far below its shape (m).
TOUCH_END_DEPTH_M = 0.5e-3
#: A released mirrored pin still this far below its shape (m) stays masked up to this long
#: after its hold-off, s (it is not this node's touch while it rises back).
MASK_MAX_S = 5.0


def touch_depths(snap: dict) -> tuple[np.ndarray, np.ndarray]:
    """Each pin's depth below its shape from a device snapshot, m (0 where no shape is shown),
    and whether the surface holds it in its hot area. A hot pin's depth is the surface's own
    smoothed one (``hot_area_weight_m``): a pin hovering near :data:`TOUCH_DEPTH_M`, as a light
    touch rendered from its first 0.15 N does, must not start and end a touch on one sensor
    count of noise. Elsewhere (and on a device without that channel) it is the measured depth."""
    sig = snap["signals"]
    depth = sig["display_target_m"] - snap["heights_m"]
    depth = np.where(np.isfinite(depth), depth, 0.0)
    hot = sig["hot_area"] > 0.5
    smoothed = sig.get("hot_area_weight_m")
    if smoothed is not None:
        depth = np.where(hot, smoothed, depth)
    return depth, hot


def touched_pins(depth: np.ndarray, hot: np.ndarray, held, idle: bool) -> tuple[np.ndarray, np.ndarray]:
    """The touch rule: a touch starts on a pin more than :data:`TOUCH_DEPTH_M` deep that is in
    the hot area (or anywhere while the surface is ``idle``: no refresh runs) and goes on while
    its pin in ``held`` (``(x, y)`` pins touched until now) is more than
    :data:`TOUCH_END_DEPTH_M` deep. Returns the touched pins and where a touch would go on, as
    boolean grids."""
    goes_on = depth > TOUCH_END_DEPTH_M
    touched = (depth > TOUCH_DEPTH_M) & (hot | idle)
    for (x, y) in held:
        touched[y, x] |= goes_on[y, x]
    return touched, goes_on


#: Depth changes smaller than this (m) do not make a new touch payload.
TOUCH_RESOLUTION_M = 0.1e-3
#: While touches are held (and once after the last is released) the set is resent this often, s.
TOUCH_KEEPALIVE_S = 0.1
#: An empty set (every touch released) is sent again on this many keepalives, so that one
#: lost payload does not leave a peer pressing.
EMPTY_RESENDS = 3
#: A mirrored pin stays masked from the node's own touches this long after its release, s.
RELEASE_HOLDOFF_S = 1.0
#: A mirrored pin counts as moved once this far below its shape (m) (latency events).
MOVED_DEPTH_M = 0.5e-3
#: Latency events kept for the stats query.
EVENTS_KEPT = 400
#: A probing node changes its push once the touch's force moved this far from the pushed one, N.
PUSH_STEP_N = 0.01
#: A push whose touch asks less than this fraction of the most force the push has pushed is
#: a release: its pin is not sampled for the environment's model again until a new push.
RELEASE_FRACTION = 0.5
#: …moving the pushed force towards the touch's at most this fast, N/s, every PUSH_TICK_S: the
#: pin then rises into the environment quasi-statically (0.4 N/s is 7 mm/s into 60 N/m), so
#: that every height it passes is a sample of the environment's law, not one jump to the hold.
PUSH_RAMP_N_PER_S = 0.4
PUSH_TICK_S = 0.02
#: While a touch is held the push is sent again this often, s, so that one the device ended
#: (a display, STOP ALL, a lost pump) comes back once the device can push again.
PUSH_KEEPALIVE_S = 0.2
#: A touch without a force estimate is pushed with its depth times this, N/m.
PUSH_FALLBACK_N_PER_M = 100.0
#: A probing node refits its pins' models this often, s…
FIT_S = 0.05
#: …and sends its models on every change and this often while it holds any, s.
ENVIRONMENT_KEEPALIVE_S = 0.2


class LinkShim:
    """Delay and loss added, in Python, to what a node receives from its peers (state and
    commands alike): each payload is dropped with probability ``loss`` (a seeded generator), and
    the rest are handled ``delay_s`` after they arrived (the event loop's timer). This stands
    for a long or lossy network on loopback; Zenoh itself carries every payload as usual."""

    def __init__(self, delay_s: float = 0.0, loss: float = 0.0, seed: int = 0):
        if not (np.isfinite(delay_s) and 0.0 <= delay_s <= 10.0):
            raise ValueError(f"link delay {delay_s} s must be in [0, 10] s")
        if not (np.isfinite(loss) and 0.0 <= loss < 1.0):
            raise ValueError(f"link loss {loss} must be a fraction in [0, 1)")
        self.delay_s, self.loss = float(delay_s), float(loss)
        self._rng = random.Random(seed)
        self._lock = threading.Lock()

    def drops(self) -> bool:
        """Whether the next payload is lost."""
        if self.loss == 0.0:
            return False
        with self._lock:
            return self._rng.random() < self.loss


class NetNode:
    """``service`` on Zenoh as device ``name`` (see :mod:`digital_clay.net.session` for the
    keys). ``mirror`` names peer devices whose touches this one renders. Rates in Hz; the
    heights go out at ``heights_hz``, the status at ``status_hz``, and the snapshot is read at
    ``poll_hz`` (touches go out as soon as a poll sees them change).

    The force half (:mod:`.force`): ``probe`` renders the mirrored peers' lead touch by pushing
    its pin into its environment with the touch's force and publishes the fitted model; ``render_from`` names peers
    whose model this node renders by admittance, starting from ``prior_stiffness`` (N/m) and
    never stiffer than ``render_ceiling`` (N/m for every pin, or ``{pin: N/m}``, if given), each
    spring damped at ``render_damping_ratio`` (1: critically, for the admittance body);
    ``environment_spring`` ``(stiffness N/m, engage height m)`` puts that spring on every pin
    of the twin when the node starts (the remote environment to feel)."""

    def __init__(self, service, name: str, config: NetConfig | None = None, mirror: tuple[str, ...] = (),
                 heights_hz: float = 30.0, status_hz: float = 5.0, poll_hz: float = 200.0,
                 shim: LinkShim | None = None, peer_timeout_s: float = 1.0, probe: bool = False,
                 render_from: tuple[str, ...] = (), prior_stiffness: float = 100.0,
                 environment_spring: tuple[float, float] | None = None,
                 render_ceiling: float | dict[tuple[int, int], float] | None = None,
                 render_damping_ratio: float = 1.0):
        for label, rate, high in (("heights_hz", heights_hz, 200.0), ("status_hz", status_hz, 50.0),
                                  ("poll_hz", poll_hz, 1000.0)):
            if not (np.isfinite(rate) and 0.1 <= rate <= high):
                raise ValueError(f"{label} = {rate} must be in [0.1, {high:g}] Hz")
        if not (np.isfinite(peer_timeout_s) and 0.1 <= peer_timeout_s <= 60.0):
            raise ValueError(f"peer_timeout_s = {peer_timeout_s} must be in [0.1, 60] s")
        self.service = service
        self.keys = Keys(name)
        self.config = config or NetConfig()
        self.mirror = tuple(Keys(m).name for m in mirror)
        if name in self.mirror:
            raise ValueError(f"device {name!r} cannot mirror itself")
        self.heights_hz, self.status_hz, self.poll_hz = heights_hz, status_hz, poll_hz
        self.shim = shim or LinkShim()
        self.peer_timeout_s = peer_timeout_s
        self.counters = wire.Counters()
        self.epoch = random.getrandbits(32)
        self._seq: dict[str, int] = {}
        dev = service.device
        self.rows, self.cols = dev.rows, dev.cols
        self.lsb_nm = wire.height_lsb_nm(dev.params["pin"]["stroke_m"])
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session = None
        self._declared: list = []
        self._pubs: dict = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: Mirrored touches applied here: pin -> (owner, depth m, fingertip height m).
        self._remote: dict[tuple[int, int], tuple[str, float, float]] = {}
        #: Pins masked from this node's own touches (mirrored now or released recently): pin -> until (monotonic s).
        self._masked: dict[tuple[int, int], float] = {}
        self._mirror_lock = threading.Lock()
        self._peer_seen: dict[str, float] = {}
        self._moved_logged: set[tuple[int, int]] = set()
        self._owned: dict[tuple[int, int], wire.Touch] = {}
        self.events: deque = deque(maxlen=EVENTS_KEPT)
        self._events_lock = threading.Lock()
        # --- the force half
        self.probe = bool(probe)
        self.render_from = tuple(Keys(m).name for m in render_from)
        if name in self.render_from:
            raise ValueError(f"device {name!r} cannot render its own environment")
        if environment_spring is not None:
            k, engage = (float(v) for v in environment_spring)
            lo, hi = force.STIFFNESS_RANGE_N_PER_M
            stroke = dev.params["pin"]["stroke_m"]
            if not (np.isfinite(k) and lo <= k <= hi and np.isfinite(engage) and 0.0 <= engage <= stroke):
                raise ValueError(f"environment spring {k:g} N/m at {engage:g} m: the stiffness must be in "
                                 f"[{lo:g}, {hi:g}] N/m and the height in [0, {stroke:g}] m")
            if not dev.is_simulated:
                raise ValueError("an environment spring is put on the twin; this device is not simulated")
            environment_spring = (k, engage)
        self.environment_spring = environment_spring
        self.estimator = (force.EnvironmentEstimator(dev.params["pin"]["coulomb_friction_n"], dev.params["pin"]["stroke_m"])
                          if self.probe else None)
        self.renderer = force.ModelRenderer(prior_stiffness, render_ceiling) if self.render_from else None
        if not (np.isfinite(render_damping_ratio) and 0.1 <= render_damping_ratio <= 10.0):
            raise ValueError(f"render_damping_ratio = {render_damping_ratio} must be in [0.1, 10]")
        self.render_damping_ratio = float(render_damping_ratio)
        self._render_lock = threading.Lock()
        #: Probing: the pin pushed and the force asked now (N), or None; the force the lead
        #: touch asks (the ramp's end), and the ramp's timer.
        self._pushing: tuple[tuple[int, int], float] | None = None
        self._push_goal: tuple[tuple[int, int], float] | None = None
        self._push_timer = None
        self._push_sent = -np.inf
        self._push_failures = 0
        #: The most force this push has pushed so far (N, the ramp's: a spike of the touch's
        #: estimate does not raise it), and whether the touch has asked less than
        #: :data:`RELEASE_FRACTION` of it since: it is being lifted, and the pin is not sampled
        #: again until a new push.
        self._push_peak = 0.0
        self._push_releasing = False
        self._models: list[wire.EnvironmentModel] = []

    # --- lifecycle -----------------------------------------------------------------------

    def start(self, loop: asyncio.AbstractEventLoop) -> "NetNode":
        """Open the session, declare the keys and start publishing; commands are handed to
        ``loop`` (the server's event loop)."""
        self._loop = loop
        self._session = session = self.config.open()
        try:
            self._declare(session)
        except BaseException:
            self.close()
            raise
        if self.renderer is not None or self.environment_spring is not None:
            loop.call_soon_threadsafe(self._setup_force)
        self._thread = threading.Thread(target=self._run, name=f"net-{self.keys.name}", daemon=True)
        self._thread.start()
        return self

    def _setup_force(self) -> None:
        """On the event loop: the twin's environment spring, and the operator's rendering
        (admittance with the passivity controller, every pin at the prior stiffness)."""
        dev = self.service.device
        try:
            if self.environment_spring is not None:
                k, engage = self.environment_spring
                for y in range(self.rows):
                    for x in range(self.cols):
                        dev.set_environment((x, y), "spring", stiffness=k, engage_height=engage)
            if self.renderer is not None:
                self.service.set_haptic_mode("admittance", {"passivity": True})
                k = self.renderer.prior
                self.service.set_material("elastic", {"stiffness": k, "damping": force.critical_damping(
                    k, ratio=self.render_damping_ratio)})
        except (ValueError, TypeError) as e:
            self.counters.count("rejected", f"force rendering set-up: {e}")

    @property
    def session(self):
        """The node's Zenoh session while it runs (None once closed): a companion declares its
        own keys on it."""
        return self._session

    def restore_rendering(self) -> None:
        """On the event loop: the operator's rendering again (admittance, the prior, then every
        pin's rendered model), after the haptic mode was changed under the node."""
        self._setup_force()
        if self.renderer is not None:
            with self._render_lock:
                rendered = dict(self.renderer.rendered)
            self._set_stiffness(rendered)

    def _declare(self, session) -> None:
        """Declare the publishers, subscribers, queryables and the liveliness token."""
        k = self.keys
        for key in (k.heights, k.touch, k.status) + ((k.environment,) if self.probe else ()):
            self._pubs[key] = publisher(session, key)
        self._declared.append(session.declare_subscriber(k.shape, self._on_shape))
        self._declared.append(session.declare_subscriber(k.mode, self._on_mode))
        self._declared.append(session.declare_subscriber(k.touch_cmd,
                                                         lambda s: self._on_touch(s, "cmd")))
        for peer in self.mirror:
            self._declared.append(session.declare_subscriber(Keys(peer).touch,
                                                             lambda s, peer=peer: self._on_touch(s, peer)))
        for peer in self.render_from:
            self._declared.append(session.declare_subscriber(Keys(peer).environment,
                                                             lambda s, peer=peer: self._on_environment(s, peer)))
        self._declared.append(session.declare_queryable(k.capabilities, self._on_capabilities))
        self._declared.append(session.declare_queryable(k.stats, self._on_stats))
        self._declared.append(session.liveliness().declare_token(k.alive))

    def close(self) -> None:
        """Stop publishing, withdraw the keys and close the session; a push in progress ends
        (the pushed pin's column is refreshed back)."""
        session, self._session = self._session, None
        close_session(session, self._declared, self._stop, self._thread)
        with self._mirror_lock:
            self._push(None, 0.0)  # a pending ramp step finds no goal and stops

    def attach(self, service, loop):
        """The ``attach`` hook of :func:`digital_clay.server.serve`: start on the server's loop
        and return :meth:`close`."""
        self.start(loop)
        return self.close

    # --- publishing (the node's thread) --------------------------------------------------------

    def _next(self, key: str) -> int:
        self._seq[key] = self._seq.get(key, 0) + 1
        return self._seq[key]

    def _log(self, event: str, pin, **values) -> None:
        with self._events_lock:
            self.events.append({"event": event, "pin": list(pin) if pin is not None else None,
                                "t_ns": time.time_ns(), **values})

    def _run(self) -> None:
        period = 1.0 / self.poll_hz
        next_heights = next_status = next_touch = next_fit = next_env = 0.0
        empty_resends = 0
        due = time.monotonic()
        dev = self.service.device
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                snap = dev.snapshot()
                if now >= next_heights:
                    next_heights = now + 1.0 / self.heights_hz
                    self._pubs[self.keys.heights].put(wire.encode_heights(
                        self.epoch, self._next(self.keys.heights), snap["time_s"], snap["heights_m"], self.lsb_nm))
                changed = self._touches(snap, now)
                if changed is None:  # the last touch released: say so now and on the next keepalives
                    empty_resends = EMPTY_RESENDS
                if changed is None or changed or (now >= next_touch and (self._owned or empty_resends > 0)):
                    if not self._owned and changed is not None and not changed:
                        empty_resends -= 1
                    next_touch = now + TOUCH_KEEPALIVE_S
                    self._publish_touches(snap["time_s"])
                if now >= next_status:
                    next_status = now + 1.0 / self.status_hz
                    self._pubs[self.keys.status].put(wire.encode_json(
                        wire.KIND_STATUS, self.epoch, self._next(self.keys.status), self.status(snap)))
                if self.estimator is not None:
                    self._sample(snap)
                    if now >= next_fit:
                        next_fit = now + FIT_S
                        if self._fit() or (self._models and now >= next_env):
                            next_env = now + ENVIRONMENT_KEEPALIVE_S
                            key = self.keys.environment
                            self._pubs[key].put(wire.encode_environment(self.epoch, self._next(key), snap["time_s"],
                                                                        self._models))
                if self.renderer is not None:
                    self._render_step(snap, now)
                self._expire_peers(now)
            except Exception as e:  # noqa: BLE001 - the node must outlive one bad publish
                self.counters.count("send_errors", f"publishing: {e}")
                if self._session is None:
                    return
            due = max(due + period, time.monotonic())
            self._stop.wait(max(due - time.monotonic(), 0.0))

    def _touches(self, snap: dict, now: float) -> bool | None:
        """Update the touches this node owns from the snapshot; True if the set or a depth
        changed, None if the last touch was just released."""
        sig = snap["signals"]
        depth, hot = touch_depths(snap)
        touched, goes_on = touched_pins(depth, hot, self._owned, idle=not snap["busy"])
        force = sig["force_estimate_ekf_n"]
        with self._mirror_lock:
            masked = {p for p, until in self._masked.items()
                      if p in self._remote or now < until or (goes_on[p[1], p[0]] and now < until + MASK_MAX_S)}
            for p in [p for p in self._masked if p not in masked]:
                del self._masked[p]
            remote = list(self._remote)
        for (x, y) in remote:
            if depth[y, x] > MOVED_DEPTH_M and (x, y) not in self._moved_logged:
                self._moved_logged.add((x, y))
                self._log("remote_moved", (x, y), depth_m=float(depth[y, x]))
        owned = {}
        for y, x in zip(*np.nonzero(touched)):
            pin = (int(x), int(y))
            if pin not in masked:
                owned[pin] = wire.Touch(pin[0], pin[1], float(depth[y, x]), float(force[y, x]))
        old = self._owned
        for pin in owned.keys() - old.keys():
            self._log("touch_start", pin, depth_m=owned[pin].depth_m)
        changed = owned.keys() != old.keys() or any(
            abs(owned[p].depth_m - old[p].depth_m) >= TOUCH_RESOLUTION_M for p in owned)
        self._owned = owned
        if old and not owned:
            return None
        return changed

    # --- the force half (the node's thread) ------------------------------------------------------

    def _sample(self, snap: dict) -> None:
        """Feed the estimator the pushed pin: its height, the line's force on it (NaN until its
        row valve is open to the line) and its speed, except while the touch is being lifted.

        The release is not sampled: the pin first stays where it is while the pushed force
        falls through the friction band, then sinks back and rests again, low, for as long as
        the lifted touch takes to be withdrawn. At rest its friction is anything within the band
        (static on a device, next to none on a twin's creeping pin), and on a loaded machine
        those samples filled the window and pulled a 60 N/m fit made at the press to 40–47."""
        pushing = self._pushing
        if pushing is None or self._push_releasing:
            return
        (x, y), _f = pushing
        sig = snap["signals"]
        line_force = float(sig["push_force_n"][y, x])
        if not np.isfinite(line_force):
            return
        speed = sig.get("velocity_estimate_kalman_m_per_s")
        v = float(speed[y, x]) if speed is not None else 0.0
        self.estimator.add((x, y), float(snap["heights_m"][y, x]), line_force, v)

    def _fit(self) -> bool:
        """Refit the probed pins; True if a model changed (then :attr:`_models` is new)."""
        pushing = self._pushing
        changed = pushing is not None and self.estimator.update(pushing[0])
        if changed:
            self._models = self.estimator.models(self.service.shape_m)
        return changed

    def _render_step(self, snap: dict, now: float) -> None:
        """Render the peer's model where it changed, once nothing is pressed (the rule of
        :class:`~digital_clay.net.force.ModelRenderer`)."""
        sig = snap["signals"]
        # Pressed: a touch the surface took (its hot area). A pin left below its shape after a
        # release stores nothing: nobody presses it, and its haptic episode has ended.
        pressed = bool((sig["hot_area"] > 0.5).any())
        with self._render_lock:
            changes = self.renderer.step(pressed)
        loop = self._loop
        if changes and loop is not None and not loop.is_closed():
            # Local: the shim stands for the network, not for this device's own loop.
            loop.call_soon_threadsafe(self._set_stiffness, changes)

    def _publish_touches(self, time_s: float) -> None:
        key = self.keys.touch
        self._pubs[key].put(wire.encode_touch(self.epoch, self._next(key), time_s, list(self._owned.values())))

    def status(self, snap: dict | None = None) -> dict:
        """What ``state/status`` carries (SI): name, size, device time, loop counters, mode, busy,
        the touches owned and mirrored, and the receive counters."""
        snap = snap if snap is not None else self.service.device.snapshot()
        counters = self.service.device.counters()
        return {"name": self.keys.name, "rows": self.rows, "cols": self.cols, "time_s": snap["time_s"],
                "ticks": counters["ticks"], "overruns": counters["overruns"], "running": self.service.device.running,
                "mode": self.service.mode, "busy": bool(snap["busy"]), "owned": len(self._owned),
                "mirrored": len(self._remote), "received": self.counters.as_dict()}

    def capabilities(self) -> dict:
        """What the ``capabilities`` queryable answers (SI)."""
        dev = self.service.device
        k = self.keys
        return {"name": k.name, "rows": self.rows, "cols": self.cols, "stroke_m": dev.params["pin"]["stroke_m"],
                "pin_pitch_m": dev.params["device"]["pin_pitch_m"], "period_s": dev.period_s,
                "simulated": dev.is_simulated, "wire_version": wire.WIRE_VERSION, "height_lsb_nm": self.lsb_nm,
                "mirror": list(self.mirror),
                "keys": {"heights": k.heights, "touch": k.touch, "status": k.status, "shape": k.shape,
                         "mode": k.mode, "touch_cmd": k.touch_cmd, "stats": k.stats, "alive": k.alive,
                         "environment": k.environment},
                "probe": self.probe, "render_from": list(self.render_from)}

    def environment(self) -> dict:
        """The force half's state (SI): the models this node estimated (``estimated``: x, y,
        N/m, m, N, samples) and, rendering a peer's, each pin's model and rendered stiffness
        (``rendered``: x, y, model N/m, rendered N/m) and how many polls held a change back because
        a pin was pressed (``deferred``)."""
        out = {"estimated": [[m.x, m.y, m.stiffness_n_per_m, m.contact_m, m.rms_n, m.samples]
                             for m in self._models]}
        if self.renderer is not None:
            with self._render_lock:
                r = self.renderer
                out["rendered"] = [[p[0], p[1], k, r.rendered.get(p, r.prior)] for p, k in sorted(r.target.items())]
                out["deferred"] = r.deferred
                out["prior_n_per_m"] = r.prior
        return out

    def stats(self) -> dict:
        """What the ``stats`` queryable answers: receive counters and the latency events
        (``touch_start``: a touch this node owns began; ``remote_received``/``remote_applied``/
        ``remote_moved``: a mirrored touch arrived, was given to the loop, moved the pin), wall
        clock in ns."""
        with self._events_lock:
            events = list(self.events)
        return {"name": self.keys.name, "counters": self.counters.as_dict(), "events": events,
                "owned": [[t.x, t.y, t.depth_m] for t in self._owned.values()],
                "mirrored": self._mirrored(), "environment": self.environment()}

    def _mirrored(self) -> list:
        with self._mirror_lock:
            return [[p[0], p[1], v[0], v[1]] for p, v in self._remote.items()]

    # --- queries and commands (Zenoh's threads) ------------------------------------------------

    def _reply_json(self, query, kind: int, body: dict) -> None:
        query.reply(query.key_expr, wire.encode_json(kind, self.epoch, 0, body))

    def _on_capabilities(self, query) -> None:
        self._reply_json(query, wire.KIND_CAPABILITIES, self.capabilities())

    def _on_stats(self, query) -> None:
        self._reply_json(query, wire.KIND_STATUS, self.stats())

    def _hand(self, fn, *args) -> None:
        """Run ``fn(*args)`` on the event loop, after the shim's delay."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        if self.shim.delay_s > 0:
            loop.call_soon_threadsafe(loop.call_later, self.shim.delay_s, fn, *args)
        else:
            loop.call_soon_threadsafe(fn, *args)

    def _take(self, sample, expect: int) -> wire.Message | None:
        key = str(sample.key_expr)
        message = self.counters.take(key, sample.payload.to_bytes(), expect)
        if message is not None and self.shim.drops():
            self.counters.count("dropped")
            return None
        return message

    def _on_shape(self, sample) -> None:
        message = self._take(sample, wire.KIND_SHAPE)
        if message is not None:
            self._hand(self._do, "shape", lambda: self.service.display(message.body.heights_m,
                                                                       schedule=message.body.schedule, clip=True))

    def _on_mode(self, sample) -> None:
        message = self._take(sample, wire.KIND_MODE)
        if message is not None:
            mode = message.body.get("mode")
            self._hand(self._do, "mode", lambda: self.service.set_mode(str(mode)))

    def _on_environment(self, sample, peer: str) -> None:
        """A peer's environment model: each pin's entry checked (a bad one is counted as
        rejected, with its reason, and never reaches the device), the rest rendered."""
        message = self._take(sample, wire.KIND_ENVIRONMENT)
        if message is None:
            return
        good = []
        for m in message.body:
            reason = force.check_model(m, self.rows, self.cols)
            if reason is None:
                good.append(m)
            else:
                self.counters.count("rejected", f"{Keys(peer).environment}: {reason}")
        if good:
            self._hand(self._take_models, peer, good)

    def _take_models(self, peer: str, models: list[wire.EnvironmentModel]) -> None:
        with self._render_lock:
            new = [m for m in models if (m.x, m.y) not in self.renderer.target]
            self.renderer.take(models)
        for m in new:
            self._log("model_received", (m.x, m.y), owner=peer, stiffness_n_per_m=m.stiffness_n_per_m)

    def _set_stiffness(self, changes: dict) -> None:
        """On the event loop: give each pin its elastic material's new stiffness."""
        for (x, y), k in changes.items():
            try:
                self.service.set_material("elastic", {"stiffness": k, "damping": force.critical_damping(
                    k, ratio=self.render_damping_ratio)},
                                          region={"x": x, "y": y, "width": 1, "height": 1})
            except (ValueError, TypeError) as e:
                self.counters.count("rejected", f"rendering pin ({x}, {y}) at {k:g} N/m: {e}")
                continue
            self._log("model_applied", (x, y), stiffness_n_per_m=k)

    def _do(self, what: str, fn) -> None:
        try:
            fn()
        except (ValueError, TypeError) as e:  # RequestError is a ValueError
            self.counters.count("rejected", f"cmd/{what}: {e}")

    def _on_touch(self, sample, owner: str) -> None:
        message = self._take(sample, wire.KIND_TOUCH)
        if message is None:
            return
        recv_ns = time.time_ns()
        self._peer_seen[owner] = time.monotonic()
        with self._mirror_lock:
            known = {p for p, v in self._remote.items() if v[0] == owner}
        for t in message.body:
            if (t.x, t.y) not in known:
                self._log("remote_received", (t.x, t.y), owner=owner, sent_ns=message.sent_ns, recv_ns=recv_ns,
                          seq=message.seq)
        self._hand(self._apply, owner, message.body)

    # --- mirrored touches (the event loop) ------------------------------------------------------

    def _apply(self, owner: str, touches: list[wire.Touch]) -> None:
        """Render ``owner``'s touches: press each pin by its depth, free the pins it let go."""
        with self._mirror_lock:
            self._apply_locked(owner, touches)

    def _apply_locked(self, owner: str, touches: list[wire.Touch]) -> None:
        service = self.service
        dev = service.device
        if self.probe:
            self._probe(owner, touches)
            return
        if not dev.is_simulated:
            self.counters.count("rejected", "mirrored touches are rendered by the twin's fingertip; this device is "
                                            "not simulated")
            return
        now = time.monotonic()
        wanted = self._on_device(touches)
        local = set(service._finger.pins) if service._finger is not None else set()
        for pin, (who, _depth, _height) in list(self._remote.items()):
            if who == owner and pin not in wanted:
                del self._remote[pin]
                self._masked[pin] = now + RELEASE_HOLDOFF_S
                self._moved_logged.discard(pin)
                if pin not in local:
                    dev.set_environment(pin, "free")
        for pin, t in wanted.items():
            if pin in local:
                continue  # a local press wins over a peer's on the same pin
            held = self._remote.get(pin)
            if held is not None and held[0] != owner:
                continue  # another peer owns it
            shape = float(service.shape_m[pin[1], pin[0]])
            height = max(shape - max(t.depth_m, 0.0), 0.0)
            self._masked[pin] = now + RELEASE_HOLDOFF_S
            if held is None or abs(held[2] - height) >= TOUCH_RESOLUTION_M / 2:
                dev.set_environment(pin, "finger", height=height)
                if held is None:
                    self._log("remote_applied", pin, owner=owner, height_m=height)
            self._remote[pin] = (owner, t.depth_m, height)

    def _on_device(self, touches: list[wire.Touch]) -> dict:
        """The touches on this device's pins, by pin; any other is counted as rejected."""
        wanted = {}
        for t in touches:
            if not (0 <= t.x < self.cols and 0 <= t.y < self.rows):
                self.counters.count("rejected", f"touch at pin ({t.x}, {t.y}) is outside this {self.cols}×{self.rows} "
                                                "device")
                continue
            wanted[(t.x, t.y)] = t
        return wanted

    # --- probing the remote environment (the event loop) -------------------------------------

    def _probe(self, owner: str, touches: list[wire.Touch]) -> None:
        """Render ``owner``'s touches by pushing the lead one's pin (the deepest touch held
        here) up into its environment with that touch's force (the operator's push is the
        remote pin's push). One pin at a time: the push sets the one supply line's pressure."""
        now = time.monotonic()
        wanted = self._on_device(touches)
        for pin, (who, _depth, _height) in list(self._remote.items()):
            if who == owner and pin not in wanted:
                del self._remote[pin]
                self._masked[pin] = now + RELEASE_HOLDOFF_S
                self._moved_logged.discard(pin)
        forces = {}
        for pin, t in wanted.items():
            held = self._remote.get(pin)
            if held is not None and held[0] != owner:
                continue
            shape = float(self.service.shape_m[pin[1], pin[0]])
            f = t.force_n if np.isfinite(t.force_n) else PUSH_FALLBACK_N_PER_M * max(t.depth_m, 0.0)
            forces[pin] = f
            if held is None:
                self._log("remote_applied", pin, owner=owner, height_m=shape, force_n=f)
            self._remote[pin] = (owner, t.depth_m, shape)
            self._masked[pin] = now + RELEASE_HOLDOFF_S
        lead = max(self._remote, key=lambda p: self._remote[p][1], default=None)
        if lead is None:
            self._push(None, 0.0)
        elif lead in forces:
            self._push(lead, forces[lead])

    def _push(self, pin, force_n: float) -> None:
        """Push ``pin`` towards ``force_n`` N (within the device's range), or end the push
        (None). The pushed force follows at :data:`PUSH_RAMP_N_PER_S`; another pin starts from
        none. Called under the mirror lock, which the ramp's step takes: the step is scheduled."""
        if pin is None:
            self._push_goal = None
            self._push_releasing = False
            if self._pushing is not None:
                self._pushing = None
                try:
                    self.service.device.end_push()
                except (ValueError, RuntimeError) as e:
                    self.counters.count("rejected", f"ending the push: {e}")
            return
        if self.service.mode != "display":
            self.counters.count("rejected", "probing the environment needs the mode 'display'")
            return
        if self._pushing is None or self._pushing[0] != pin:
            self.estimator.start(pin)
            self._push_failures = self.service.device.counters()["push_failures"]
            self._push_peak = 0.0
            self._push_releasing = False
        elif self._push_goal is None:
            return  # the device gave this push up (see _push_step): not again for this touch
        goal = float(np.clip(force_n, 0.0, self.service.device.push_limits["max_force_n"]))
        # Latched for the rest of the push: a touch held near the threshold would otherwise
        # let its estimate's noise sample the resting pin again.
        self._push_releasing = self._push_releasing or goal < RELEASE_FRACTION * self._push_peak
        self._push_goal = (pin, goal)
        if self._push_timer is None:
            self._push_timer = self._loop.call_soon(self._push_step)

    def _push_step(self) -> None:
        """One step of the ramp (the event loop's timer, every :data:`PUSH_TICK_S` while a
        touch is held): the pushed force moves towards the touch's, sent on a change and every
        :data:`PUSH_KEEPALIVE_S`."""
        with self._mirror_lock:
            self._push_timer = None
            goal = self._push_goal
            if goal is None:
                return
            pin, target = goal
            failures = self.service.device.counters()["push_failures"]
            if failures != self._push_failures:
                # The device ended the push (its pump lost, or its line not at the pressure):
                # not again until another pin leads.
                self._push_failures = failures
                self._push_goal = None
                self.counters.count("rejected", "probing the environment: the device ended the push (its pump lost "
                                                "or its supply line not at the push's pressure)")
                return
            same = self._pushing is not None and self._pushing[0] == pin
            current = self._pushing[1] if same else 0.0
            if same and abs(target - current) < PUSH_STEP_N:
                target = current  # within the dead band: the touch's force estimate's noise
            step = PUSH_RAMP_N_PER_S * PUSH_TICK_S
            f = current + float(np.clip(target - current, -step, step))
            now = time.monotonic()
            if not same or f != current or now - self._push_sent >= PUSH_KEEPALIVE_S:
                try:
                    self.service.device.push(pin, f)
                except (ValueError, RuntimeError) as e:
                    self.counters.count("rejected", f"probing the environment: {e}")
                else:
                    self._pushing = (pin, f)
                    self._push_peak = max(self._push_peak, f)
                    self._push_sent = now
            self._push_timer = self._loop.call_later(PUSH_TICK_S, self._push_step)

    def _expire_peers(self, now: float) -> None:
        """Release the touches of peers silent for longer than ``peer_timeout_s``."""
        for owner, seen in list(self._peer_seen.items()):
            if now - seen > self.peer_timeout_s:
                del self._peer_seen[owner]
                with self._mirror_lock:
                    holds = any(v[0] == owner for v in self._remote.values())
                if holds:
                    self._hand(self._apply, owner, [])
