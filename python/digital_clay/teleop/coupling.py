"""Per-pin bilateral coupling of the local clay and the remote avatar pins (``docs/teleoperation.md``).

The coupling is model-mediated, as the clay-to-clay force link is (:mod:`digital_clay.net.force`):

* **local → remote, positions.** Each touched local pin's depth below its shape (a
  :class:`~digital_clay.net.wire.Touch`) drives its avatar pin to the height it rested at when the
  touch began, less that depth (:class:`RemoteSite`); an untouched avatar pin rests on the
  surface under it with a light preload.
* **remote → local, a surface and a model.** The resting pins' heights are the surface the local
  clay displays; the resting pins also probe what they rest on, one at a time (its preload
  raised for a moment; stiffness = force step / height step), and a touched pin's samples
  refine that into a fit over the pressed range. Each pin's model (a spring, N/m) is sent, not its force.
* **the local rendering.** The clay renders each pin's model by admittance (an elastic material
  per pin damped at :data:`RENDER_DAMPING_RATIO`, the core's passivity controller on), capped at what the pin renders stably
  (:func:`stable_maximum`). A model reaches a pin only while no pin is pressed
  (:class:`~digital_clay.net.force.ModelRenderer`): a released pin stores no energy, so the change
  injects none.

**What is passive.** No force or velocity crosses the link into the local loop: what the
operator feels is a local spring whose stiffness changes only at zero stored energy. So the
energy the local port returns to the operator can never exceed what the operator put in,
whatever the delay or loss; :class:`EnergyMonitor` measures that per pin.
SI throughout: m, N, N/m, s, J.
"""

from __future__ import annotations

import random
from collections import deque

import numpy as np

from ..net import force, wire
from .scene import REST_FORCE_N, RemoteScene

#: The stiffest spring any pin is asked to render, N/m (the admittance mode's Z-width: it stays
#: stable to 1000 N/m with damping, ``docs/haptics.md``); each pin's own maximum is lower
#: (:func:`stable_maximum`).
STABLE_MAX_N_PER_M = 1000.0
#: The damping ratio of each pin's rendered spring (its admittance body): a critically damped
#: soft spring (the sphere's flanks, ≈30 N/m) trembles by over a millimetre under a steady hand,
#: driven by the force estimate's noise, and gave back 20–25× the one-count energy it took; at
#: three times critical, none (``docs/teleoperation.md``).
RENDER_DAMPING_RATIO = 3.0
#: The preload a probed pin is raised to, N, and how long each phase lasts (a probe, then a
#: rest of every pin), s: a full sweep of 25 pins takes 50 phases.
PROBE_FORCE_N = 0.3
PROBE_HALF_PERIOD_S = 0.2
#: A resting pin whose force sensor reads under this fraction of its preload touches nothing.
NO_CONTACT_FRACTION = 0.5
#: The height step under which a probe counts as rigid, m (the stiffness is then the range's top).
RIGID_STEP_M = 1e-6
#: The local display follows the remote surface once it moved by this (m), and stayed within
#: SURFACE_STILL_M (m) of where it went for SURFACE_STEADY_S (s).
SURFACE_CHANGE_M = 1e-3
SURFACE_STILL_M = 0.3e-3
SURFACE_STEADY_S = 0.5
#: The coupling's poll and the remote's stepping quantum, s (one loop tick).
TICK_S = 1e-3
#: The time constant of the first-order filter on each avatar pin's command, s: a local height
#: moves in sensor counts (0.25 mm), and a servo stepped by a count kicks the object.
COMMAND_FILTER_S = 0.01


def stable_maximum(device) -> np.ndarray:
    """Each pin of ``device``'s stable maximum, N/m, ``(rows, cols)``: the bound of a stiffness rendered from
    a quantised position, ``2·f_c/Δ`` (its own Coulomb friction ``f_c`` over one sensor count
    ``Δ``; ≈430 N/m on the gt-5x5's pins), within :data:`STABLE_MAX_N_PER_M`. Above it the
    clay's admittance stays bounded but gives back more than it took by a few counts' worth of
    energy (``docs/teleoperation.md``); at it, it renders the spring within its own accuracy."""
    count = float(device.params["sensor"]["resolution_m"])
    models = device.pin_models
    if len(models) == device.rows * device.cols:
        friction = np.array([m["coulomb"] for m in models], dtype=float).reshape(device.rows, device.cols)
    else:  # a device without per-pin models (a serial link): the device file's nominal pin
        friction = np.full((device.rows, device.cols), float(device.params["pin"]["coulomb_friction_n"]))
    return np.minimum(2.0 * friction / count, STABLE_MAX_N_PER_M)


def ceilings(device) -> dict[tuple[int, int], float]:
    """:func:`stable_maximum` as ``{(x, y): N/m}``, the form the model renderer takes."""
    k = stable_maximum(device)
    return {(x, y): float(k[y, x]) for y in range(k.shape[0]) for x in range(k.shape[1])}


class RemoteSite:
    """The remote end of the coupling over a loaded :class:`RemoteScene`."""

    def __init__(self, scene: RemoteScene):
        self.scene = scene
        eff = scene.effector
        self.rows, self.cols = eff.rows, eff.cols
        n = eff.rows * eff.cols
        #: Each pin's height at the base preload (the surface), m, flat.
        self.surface_m = scene.heights().ravel()
        #: Each pin's height at the probing preload, m, flat (NaN until probed).
        #: Each pin's probed stiffness, N/m, flat (NaN: none yet or nothing under it).
        self.probed_n_per_m = np.full(n, np.nan)
        self._contact = scene.forces().ravel() >= NO_CONTACT_FRACTION * REST_FORCE_N
        #: The pin being probed (flat index) and the last one probed.
        self._probed_pin: int | None = None
        self._last_probed = -1
        self._phase_s = 0.0
        #: Touched pins: flat index -> (the height it rested at when the touch began, m).
        self._touched: dict[int, float] = {}
        #: Touch fits: the estimator sees heights negated, so that pressing *down* into the
        #: object is the "up into the environment" it fits (force rising with its coordinate).
        self.estimator = force.EnvironmentEstimator(0.0)
        self._fitted: dict[int, tuple[float, int]] = {}
        #: Pins released during the phase under way: still on their way back, not the surface yet.
        self._settling: set[int] = set()
        #: Each pin's commanded height as asked and as filtered, m, flat (NaN: resting).
        self._target = np.full(n, np.nan)
        self._filtered = np.full(n, np.nan)

    def take_touches(self, touches: list[wire.Touch]) -> None:
        """The local pins touched now (the whole set): each drives its avatar pin; the rest rest."""
        command = np.full(self.rows * self.cols, np.nan)
        now = {}
        for t in touches:
            if not (0 <= t.x < self.cols and 0 <= t.y < self.rows) or not np.isfinite(t.depth_m):
                continue
            i = t.y * self.cols + t.x
            start = self._touched.get(i, self.surface_m[i])
            if i not in self._touched:
                self.estimator.start((t.x, t.y))
            now[i] = start
            command[i] = start - max(t.depth_m, 0.0)
        for i in set(self._touched) - set(now):
            self._refit(i)
            self._settling.add(i)
        self._touched = now
        # A new touch's filter starts where its pin is.
        self._filtered = np.where(np.isnan(self._filtered), self.scene.heights().ravel(), self._filtered)
        self._target = command
        self._filtered = np.where(np.isnan(command), np.nan, self._filtered)
        self.scene.command(self._filtered)  # a released pin rests at once

    def _refit(self, i: int) -> None:
        pin = (i % self.cols, i // self.cols)
        if self.estimator.update(pin):
            k = self.estimator.stiffness(pin)
            if k is not None:
                self._fitted[i] = (k, self.estimator.samples(pin))

    def step(self, seconds: float) -> None:
        """Advance the scene ``seconds`` in ticks: touched pins sampled every tick, the probe's
        phase ended every :data:`PROBE_HALF_PERIOD_S`."""
        blend = 1.0 - np.exp(-TICK_S / COMMAND_FILTER_S)
        for _ in range(max(1, int(round(seconds / TICK_S)))):
            if self._touched:
                self._filtered += blend * (self._target - self._filtered)
                self.scene.command(self._filtered)
            self.scene.step(TICK_S)
            self._phase_s += TICK_S
            if self._touched:
                q, f, v = (a.ravel() for a in (self.scene.heights(), self.scene.forces(), self.scene.speeds()))
                for i in self._touched:
                    self.estimator.add((i % self.cols, i // self.cols), -q[i], f[i], -v[i])
            if self._phase_s >= PROBE_HALF_PERIOD_S:
                self._phase_s = 0.0
                self._switch_probe()

    def _switch_probe(self) -> None:
        """End the phase under way. One resting pin at a time is probed (its preload raised to
        :data:`PROBE_FORCE_N` for a phase), so that pins on one movable object do not push it
        together; at the end of a rest phase every resting pin gives the surface its height
        at the base preload (during a probe a movable object is pushed)."""
        q, f = self.scene.heights().ravel(), self.scene.forces().ravel()
        n = q.size
        resting = np.ones(n, dtype=bool)
        resting[list(self._touched)] = False
        # A pin let go during this phase is still on its way back: neither surface nor probe.
        base = resting.copy()
        base[list(self._settling)] = False
        self._settling.clear()
        probed = self._probed_pin
        if probed is not None:
            probing_held = base[probed]
            base[probed] = False
            if probing_held:
                step = self.surface_m[probed] - q[probed]
                lo, hi = force.STIFFNESS_RANGE_N_PER_M
                k = (PROBE_FORCE_N - REST_FORCE_N) / step if step > RIGID_STEP_M else hi
                self.probed_n_per_m[probed] = float(np.clip(k, lo, hi)) if self._contact[probed] else np.nan
        if probed is None:  # a rest phase: every resting pin at the base preload
            self.surface_m = np.where(base, q, self.surface_m)
            self._contact = np.where(base, f >= NO_CONTACT_FRACTION * REST_FORCE_N, self._contact)
        # Between two probes every pin rests a phase at the base preload.
        if probed is None:
            candidates = [i for i in range(n) if resting[i] and self._contact[i]]
            later = [i for i in candidates if i > self._last_probed]
            self._probed_pin = (later or candidates or [None])[0]
            if self._probed_pin is not None:
                self._last_probed = self._probed_pin
        else:
            self._probed_pin = None
        preload = np.full(n, REST_FORCE_N)
        if self._probed_pin is not None:
            preload[self._probed_pin] = PROBE_FORCE_N
        self.scene.rest_force_n = preload
        self.scene.command(self._filtered)

    def surface(self) -> np.ndarray:
        """The surface under the pins, m, ``(rows, cols)``: each resting pin's height at the base
        preload (0 where nothing is under a pin)."""
        return np.where(self._contact, self.surface_m, 0.0).reshape(self.rows, self.cols)

    def models(self) -> list[wire.EnvironmentModel]:
        """Every pin's model: a touch's fit where one was made, else the probe's stiffness."""
        out = []
        for i in range(self.rows * self.cols):
            fit = self._fitted.get(i)
            k, samples = fit if fit else (self.probed_n_per_m[i], 2)
            if np.isfinite(k):
                out.append(wire.EnvironmentModel(i % self.cols, i // self.cols, float(k), 0.0, 0.0, int(samples)))
        return out

    def forces(self) -> np.ndarray:
        """The force on every avatar pin's tip, N, ``(rows, cols)``."""
        return self.scene.forces()

    def touch_starts(self) -> dict[tuple[int, int], float]:
        """The touched pins and the height each rested at when its touch began, m."""
        return {(i % self.cols, i // self.cols): h for i, h in self._touched.items()}


class DelayLine:
    """A one-way link of ``delay_s`` and a ``loss`` fraction (seeded): what is put in comes out
    ``delay_s`` later, unless lost."""

    def __init__(self, delay_s: float = 0.0, loss: float = 0.0, seed: int = 0):
        if not (np.isfinite(delay_s) and 0.0 <= delay_s <= 10.0):
            raise ValueError(f"delay {delay_s} s must be in [0, 10] s")
        if not (0.0 <= loss < 1.0):
            raise ValueError(f"loss {loss} must be a fraction in [0, 1)")
        self.delay_s, self.loss = float(delay_s), float(loss)
        self._rng = random.Random(seed)
        self._queue: deque = deque()

    def put(self, now_s: float, item) -> None:
        """Send ``item`` at ``now_s``."""
        if self.loss and self._rng.random() < self.loss:
            return
        self._queue.append((now_s + self.delay_s, item))

    def take(self, now_s: float) -> list:
        """Everything that has arrived by ``now_s``, oldest first."""
        out = []
        while self._queue and self._queue[0][0] <= now_s + 1e-12:
            out.append(self._queue.popleft()[1])
        return out


class EnergyMonitor:
    """The energy each local pin took from the operator, J: ``W = Σ F·(−Δh)`` with the finger's
    force ``F`` (N, down) and the pin's height step ``Δh`` (m), trapezoidal. A passive port keeps
    ``W ≥ 0`` at every instant; :meth:`created` is the most the port ever gave back beyond what
    it took (≤ 0 when passive)."""

    def __init__(self, shape: tuple[int, int]):
        self.taken_j = np.zeros(shape)
        self.least_j = np.zeros(shape)
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def add(self, force_n: np.ndarray, height_m: np.ndarray) -> None:
        """One sample: the finger's force on each pin and each pin's height."""
        if self._last is not None:
            f0, h0 = self._last
            self.taken_j += 0.5 * (f0 + force_n) * (h0 - height_m)
            np.minimum(self.least_j, self.taken_j, out=self.least_j)
        self._last = (force_n.copy(), height_m.copy())

    def created(self) -> np.ndarray:
        """Per pin, the most energy the port gave back beyond what it took, J (≤ 0: passive)."""
        return -self.least_j


class SurfaceFollower:
    """When the local clay should display the remote surface again: once it has moved from the
    one shown by over :data:`SURFACE_CHANGE_M` and held still (within :data:`SURFACE_STILL_M`)
    for :data:`SURFACE_STEADY_S`, while no pin is pressed. A probe's nudge of a movable object,
    or a surface on its way, so starts no refresh (a press during one is not rendered)."""

    def __init__(self, stroke_m: float):
        self.stroke_m = float(stroke_m)
        #: The surface displayed last, m, or None.
        self.shown: np.ndarray | None = None
        self._candidate: np.ndarray | None = None
        self._since = 0.0

    def update(self, heights_m: np.ndarray, now_s: float, pressed: bool) -> np.ndarray | None:
        """The remote surface ``heights_m`` (m) at ``now_s`` (s); the shape to display now
        (clipped to the stroke), or None."""
        h = np.clip(np.nan_to_num(np.asarray(heights_m, dtype=float), nan=0.0), 0.0, self.stroke_m)
        if self._candidate is None or self._candidate.shape != h.shape or \
                np.max(np.abs(h - self._candidate)) > SURFACE_STILL_M:
            self._candidate, self._since = h, now_s
        if pressed or (self.shown is not None and now_s - self._since < SURFACE_STEADY_S):
            return None
        if self.shown is not None and np.max(np.abs(self._candidate - self.shown)) < SURFACE_CHANGE_M:
            return None
        self.shown = self._candidate
        return self.shown


class Operator:
    """The local end, on a :class:`~digital_clay.device.Device` stepped by the caller: it
    displays the remote surface, renders the models, and says which pins are touched."""

    def __init__(self, device, prior_n_per_m: float = 100.0):
        self.device = device
        #: Each pin's stable maximum, N/m (row, column).
        self.stable_max = stable_maximum(device)
        self.renderer = force.ModelRenderer(prior_n_per_m, ceilings(device))
        device.set_mode("admittance", passivity=True)
        device.set_material("elastic", stiffness=prior_n_per_m,
                            damping=force.critical_damping(prior_n_per_m, ratio=RENDER_DAMPING_RATIO))
        self._held: set[tuple[int, int]] = set()
        self.follower = SurfaceFollower(float(device.params["pin"]["stroke_m"]))
        #: When (device time, s) the remote surface was displayed.
        self.displays: list[float] = []

    def take_surface(self, heights_m: np.ndarray, now_s: float) -> bool:
        """Display the remote surface when :class:`SurfaceFollower` says it is due."""
        shape = self.follower.update(heights_m, now_s, bool(self._held))
        if shape is None:
            return False
        self.device.display(shape)
        self.displays.append(now_s)
        return True

    def take_models(self, models: list[wire.EnvironmentModel]) -> None:
        """The remote's models (the renderer caps them at what the pins render stably)."""
        self.renderer.take(models)

    def poll(self) -> list[wire.Touch]:
        """Read the device: render due model changes and return the touched pins."""
        from ..net.node import touch_depths, touched_pins

        snap = self.device.snapshot()
        sig = snap["signals"]
        depth, hot = touch_depths(snap)
        # Only the hot area starts a touch here: the co-simulation presses a displayed surface.
        touched, _ = touched_pins(depth, hot, self._held, idle=False)
        shown = np.isfinite(sig["display_target_m"])
        self._held = {(int(x), int(y)) for y, x in zip(*np.nonzero(touched & shown))}
        touches = [wire.Touch(x, y, float(depth[y, x]), float(sig["force_estimate_ekf_n"][y, x]))
                   for (x, y) in sorted(self._held, key=lambda p: (p[1], p[0]))]
        for (x, y), k in self.renderer.step(bool(hot.any()) or bool(self._held)).items():
            self.device.set_material("elastic", region=(x, y, 1, 1), stiffness=k,
                                     damping=force.critical_damping(k, ratio=RENDER_DAMPING_RATIO))
        return touches


class Cosimulation:
    """The local device and the remote site stepped together tick by tick in device time,
    through a :class:`DelayLine` each way (deterministic: the benchmark's and the tests' rig).
    Touches go up every tick; the surface and the models come down every ``model_period_s``.
    The twin's true finger force and pin heights feed an :class:`EnergyMonitor`; the first
    tick each touch went up and the first its avatar pin moved are kept for the latency.
    With ``couple`` off no touch goes up: the clay renders the models alone (the baseline that
    tells the link's part from the local rendering's)."""

    def __init__(self, device, site: RemoteSite, delay_s: float = 0.0, loss: float = 0.0, seed: int = 0,
                 model_period_s: float = 0.02, prior_n_per_m: float = 100.0, couple: bool = True):
        self.device, self.site = device, site
        self.operator = Operator(device, prior_n_per_m)
        self.up = DelayLine(delay_s, loss, seed)
        self.down = DelayLine(delay_s, loss, seed + 1)
        self.energy = EnergyMonitor((device.rows, device.cols))
        self.model_period_s = float(model_period_s)
        self.couple = bool(couple)
        #: Touched pin -> its avatar's height when the touch reached the remote, m.
        self._reached: dict[tuple[int, int], float] = {}
        self._next_model = 0.0
        self.time_s = 0.0
        #: Pin -> device time its touch first went up, and time its avatar pin first moved, s.
        self.touched_at: dict[tuple[int, int], float] = {}
        self.moved_at: dict[tuple[int, int], float] = {}
        self._start_heights: dict[tuple[int, int], float] = {}
        self.down.put(0.0, (site.surface(), site.models()))

    def run(self, seconds: float, each_tick=None) -> None:
        """Run ``seconds``; ``each_tick(self)`` is called after every tick if given."""
        for _ in range(max(1, int(round(seconds / TICK_S)))):
            self.device.run(TICK_S)
            self.time_s += TICK_S
            t = self.time_s
            touches = self.operator.poll()
            for touch in touches:
                self.touched_at.setdefault((touch.x, touch.y), t)
            if self.couple:
                self.up.put(t, touches)
            for sent in self.up.take(t):
                self.site.take_touches(sent)
            self.site.step(TICK_S)
            self._watch_moves(t)
            if t >= self._next_model:
                self._next_model = t + self.model_period_s
                self.down.put(t, (self.site.surface(), self.site.models()))
            for surface, models in self.down.take(t):
                self.operator.take_models(models)
                self.operator.take_surface(surface, t)
            sig = self.device.snapshot()["signals"]
            self.energy.add(np.asarray(sig["contact_force_n"]), np.asarray(sig["true_height_m"]))
            if each_tick is not None:
                each_tick(self)

    def _watch_moves(self, t: float) -> None:
        """Note the first tick each touched pin's avatar moved half a millimetre down from where
        it was when its touch reached the remote."""
        from ..net.node import MOVED_DEPTH_M

        q = self.site.scene.heights()
        for pin in self.site.touch_starts():
            start = self._reached.setdefault(pin, float(q[pin[1], pin[0]]))
            if pin not in self.moved_at and start - q[pin[1], pin[0]] > MOVED_DEPTH_M:
                self.moved_at[pin] = t
