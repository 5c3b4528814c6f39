"""One logical array run by several controllers: tiles, each its own ``dclay serve`` process
with its own loop and twin, composed by a coordinator.

:class:`TiledDevice` is a device-like facade over the tiles that
:class:`~digital_clay.server.service.DeviceService` serves as it serves one device, so the
whole array shows in the one browser UI: a shape is split at the tile boundaries and sent to
each tile (``cmd/shape``, reliable); the tiles' ``state/heights`` and ``state/touch`` are put
together into one snapshot; a press on a pin goes to its tile (``cmd/touch``, resent while
held). A tile is **lost** when its liveliness token goes (its process ended: Zenoh sees the
connection close) or when it has sent nothing for ``dead_after_s`` (a hung process); its
area's heights are then unknown (NaN: no value in telemetry) while the others go on, and the
UI's device-link panel says which tile was lost and when (the facade reports a latched fault
per lost tile). A tile that comes back (its token again, or its state) rejoins: it is sent its
part of the shape again.

Tiles are named ``NAME-R-C`` (row R, column C of the grid) and connect to the coordinator's
endpoint.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from .._devices import load_device
from . import wire
from .session import Keys, NetConfig, close_session, free_endpoint, publisher

#: How often the coordinator checks for silent tiles and resends held presses, s.
WATCH_PERIOD_S = 0.02
#: A press held on a tile is resent this often (the tile releases a silent owner's touches), s.
PRESS_RESEND_S = 0.1
#: Lost-tile and rejoin events kept.
EVENTS_KEPT = 100


def tile_device(tile: tuple[int, int]) -> str:
    """The device file a tile of ``tile`` pins uses: the smallest with at least as many rows and
    columns (gt-5x5, gt-30x30, gt-100x100)."""
    for name in ("gt-5x5", "gt-30x30", "gt-100x100"):
        size = load_device(name)["device"]
        if tile[0] <= size["rows"] and tile[1] <= size["cols"]:
            return name
    raise ValueError(f"a tile of {tile[0]}×{tile[1]} pins is larger than every device file (at most 100×100)")


class Tile:
    """What the coordinator knows of one tile: where it sits, its latest heights and touches,
    whether it is alive."""

    def __init__(self, name: str, row: int, col: int, rows: int, cols: int):
        self.name, self.row, self.col, self.rows, self.cols = name, row, col, rows, cols
        self.keys = Keys(name)
        self.heights = np.full((rows, cols), np.nan)
        self.touches: list[wire.Touch] = []
        self.status: dict = {}
        self.alive = False
        self.ever_seen = False
        self.last_seen = -math.inf
        self.lost_at: float | None = None
        self.pressed: dict[tuple[int, int], float] = {}

    @property
    def y0(self) -> int:
        return self.row * self.rows

    @property
    def x0(self) -> int:
        return self.col * self.cols


class TiledDevice:
    """A ``grid`` of tiles of ``tile`` pins (rows, cols) named ``NAME-R-C``, as one device of
    ``grid × tile`` pins (the methods :class:`DeviceService` uses). ``config`` is the
    coordinator's Zenoh session (the tiles connect to its ``listen`` endpoint)."""

    #: No supply-pressure controller: each tile regulates its own line.
    SUPPLY_CONTROLLERS = ("default",)

    def __init__(self, name: str, grid: tuple[int, int], tile: tuple[int, int], config: NetConfig,
                 dead_after_s: float = 0.5, device: str | None = None):
        Keys(name)
        if not (np.isfinite(dead_after_s) and 0.05 <= dead_after_s <= 60.0):
            raise ValueError(f"dead_after_s = {dead_after_s} must be in [0.05, 60] s")
        self.name, self.grid, self.tile = name, tuple(grid), tuple(tile)
        self.rows, self.cols = grid[0] * tile[0], grid[1] * tile[1]
        self.pins = self.rows * self.cols
        self.dead_after_s = float(dead_after_s)
        self.config = config
        self.device_name = device or tile_device(self.tile)
        params = load_device(self.device_name)
        params["device"] = {**params["device"], "name": f"{name} ({grid[0]}×{grid[1]} tiles of "
                                                       f"{tile[0]}×{tile[1]})", "rows": self.rows, "cols": self.cols}
        self.params = params
        #: The tiles' loop period, s (the coordinator's clock counts in it).
        self.period_s = 1e-3
        self.is_simulated = True
        self.estimator = "difference"
        self.signal_names = ["contact_force_n", "display_target_m", "hot_area", "force_estimate_ekf_n",
                             "force_valid_ekf", "velocity_estimate_difference_m_per_s"]
        self.tiles = [Tile(f"{name}-{r}-{c}", r, c, tile[0], tile[1]) for r in range(grid[0]) for c in range(grid[1])]
        self._by_name = {t.name: t for t in self.tiles}
        self.counters_rx = wire.Counters()
        self.epoch = np.random.default_rng().integers(0, 2**32, dtype=np.uint64).item()
        self._seq: dict[str, int] = {}
        self.shape_m = np.zeros((self.rows, self.cols))
        self._off = False
        self._lock = threading.RLock()
        self._session = None
        self._declared: list = []
        self._pubs: dict = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started_at: float | None = None
        self.events: list[dict] = []
        self.latency_ms = 0.0
        self.latency_max_ms = 0.0
        self.heights_frames = 0
        self.rejoins = 0
        self.losses = 0

    # --- the session --------------------------------------------------------------------------

    def open(self) -> "TiledDevice":
        """Open the coordinator's session and follow the tiles."""
        self._session = s = self.config.open()
        for t in self.tiles:
            for key in (t.keys.shape, t.keys.mode, t.keys.touch_cmd):
                self._pubs[key] = publisher(s, key)
            self._declared.append(s.declare_subscriber(t.keys.heights, lambda x, t=t: self._on_heights(t, x)))
            self._declared.append(s.declare_subscriber(t.keys.touch, lambda x, t=t: self._on_touch(t, x)))
            self._declared.append(s.declare_subscriber(t.keys.status, lambda x, t=t: self._on_status(t, x)))
        self._declared.append(s.liveliness().declare_subscriber(f"clay/{self.name}-$*/alive", self._on_alive,
                                                                history=True))
        self._thread = threading.Thread(target=self._watch, name=f"tiles-{self.name}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop following the tiles and close the session."""
        session, self._session = self._session, None
        close_session(session, self._declared, self._stop, self._thread)

    def _next(self, key: str) -> int:
        self._seq[key] = self._seq.get(key, 0) + 1
        return self._seq[key]

    def _event(self, tile: Tile, what: str, **values) -> None:
        self.events.append({"tile": tile.name, "event": what, "t": time.monotonic(), **values})
        del self.events[:-EVENTS_KEPT]

    def _seen(self, tile: Tile, how: str) -> None:
        """A sign of life from ``tile``: a lost tile rejoins and is sent its part of the shape."""
        with self._lock:
            tile.last_seen = time.monotonic()
            if tile.alive:
                return
            tile.alive = True
            rejoined = tile.ever_seen
            tile.ever_seen = True
            if rejoined:
                self.rejoins += 1
                self._event(tile, "rejoined", how=how, lost_s=time.monotonic() - (tile.lost_at or time.monotonic()))
            tile.lost_at = None
        self._send_shape(tile)

    def _lose(self, tile: Tile, why: str) -> None:
        with self._lock:
            if not tile.alive:
                return
            tile.alive = False
            tile.lost_at = time.monotonic()
            tile.heights[:] = np.nan
            tile.touches = []
            self.losses += 1
            self._event(tile, "lost", why=why, silent_s=tile.lost_at - tile.last_seen)

    def _on_alive(self, sample) -> None:
        name = str(sample.key_expr).split("/")[1]
        tile = self._by_name.get(name)
        if tile is None:
            return
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self._seen(tile, "liveliness")
        else:
            self._lose(tile, "its liveliness token went (the process ended or its session closed)")

    def _on_heights(self, tile: Tile, sample) -> None:
        message = self.counters_rx.take(str(sample.key_expr), sample.payload.to_bytes(), wire.KIND_HEIGHTS)
        if message is None:
            return
        h = message.body.heights_m
        if h.shape != (tile.rows, tile.cols):
            self.counters_rx.count("rejected", f"{tile.name} sent {h.shape} heights; its tile is {tile.rows}×{tile.cols}")
            return
        latency = (time.time_ns() - message.sent_ns) * 1e-6
        with self._lock:
            self.heights_frames += 1
            self.latency_ms = latency
            self.latency_max_ms = max(self.latency_max_ms, latency)
            tile.heights = h
        self._seen(tile, "heights")

    def _on_touch(self, tile: Tile, sample) -> None:
        message = self.counters_rx.take(str(sample.key_expr), sample.payload.to_bytes(), wire.KIND_TOUCH)
        if message is not None:
            tile.touches = [t for t in message.body if t.x < tile.cols and t.y < tile.rows]

    def _on_status(self, tile: Tile, sample) -> None:
        message = self.counters_rx.take(str(sample.key_expr), sample.payload.to_bytes(), wire.KIND_STATUS)
        if message is not None:
            tile.status = message.body
            self._seen(tile, "status")

    def _watch(self) -> None:
        while not self._stop.wait(WATCH_PERIOD_S):
            now = time.monotonic()
            for tile in self.tiles:
                if tile.alive and now - tile.last_seen > self.dead_after_s:
                    self._lose(tile, f"nothing from it for {self.dead_after_s:g} s")
                if tile.pressed and now - tile.pressed.get("_sent", 0.0) >= PRESS_RESEND_S:
                    self._send_presses(tile)

    # --- commands to the tiles ----------------------------------------------------------------------

    def _send_shape(self, tile: Tile) -> None:
        if self._session is None:
            return
        part = self.shape_m[tile.y0:tile.y0 + tile.rows, tile.x0:tile.x0 + tile.cols]
        if self._off:
            self._send_mode(tile, "off")
            return
        key = tile.keys.shape
        self._pubs[key].put(wire.encode_shape(self.epoch, self._next(key), part, self._schedule))

    _schedule = "grouped"

    def _send_mode(self, tile: Tile, mode: str) -> None:
        key = tile.keys.mode
        self._pubs[key].put(wire.encode_json(wire.KIND_MODE, self.epoch, self._next(key), {"mode": mode}))

    def _send_presses(self, tile: Tile) -> None:
        key = tile.keys.touch_cmd
        with self._lock:
            touches = [wire.Touch(p[0], p[1], d) for p, d in tile.pressed.items() if p != "_sent"]
            if tile.pressed:
                tile.pressed["_sent"] = time.monotonic()
        self._pubs[key].put(wire.encode_touch(self.epoch, self._next(key), 0.0, touches))

    def tile_of(self, x: int, y: int) -> tuple[Tile, int, int]:
        """The tile holding pin ``(x, y)`` of the array and the pin's place in it."""
        if not (0 <= x < self.cols and 0 <= y < self.rows):
            raise ValueError(f"pin ({x}, {y}) is outside the {self.cols}×{self.rows} array")
        tile = self.tiles[(y // self.tile[0]) * self.grid[1] + x // self.tile[1]]
        return tile, x - tile.x0, y - tile.y0

    # --- the Device methods DeviceService uses ------------------------------------------------------

    def start_realtime(self, seconds: float = 0.0, record_seconds: float = 0.0) -> None:
        """Start following the tiles (their loops run in their own processes)."""
        if self._session is None:
            self.open()
        self._started_at = time.monotonic()

    def stop_realtime(self) -> dict:
        """Stop following the tiles."""
        self.close()
        self._started_at = None
        return {}

    @property
    def running(self) -> bool:
        """Whether the coordinator follows its tiles."""
        return self._started_at is not None and self._session is not None

    def counters(self) -> dict:
        """The coordinator's counters: ``ticks`` of its own clock in the tiles' period, ``faults``
        the tiles lost so far, ``rejected`` the payloads refused. Each tile's loop reports its own
        ticks and overruns (its status, :meth:`tile_states`, and its own server)."""
        elapsed = 0.0 if self._started_at is None else time.monotonic() - self._started_at
        return {"ticks": int(elapsed / self.period_s), "faults": self.losses, "device_faults": 0, "supply_lost": 0,
                "rejected": self.counters_rx.rejected, "overruns": 0, "skipped": 0}

    def snapshot(self) -> dict:
        """The whole array from the tiles' latest state: heights (NaN over a lost tile), the shape
        sent as the target, touches as the hot area with their forces."""
        heights = np.full((self.rows, self.cols), np.nan)
        hot = np.zeros((self.rows, self.cols))
        force = np.zeros((self.rows, self.cols))
        busy = False
        with self._lock:
            for t in self.tiles:
                heights[t.y0:t.y0 + t.rows, t.x0:t.x0 + t.cols] = t.heights
                for touch in t.touches:
                    hot[t.y0 + touch.y, t.x0 + touch.x] = 1.0
                    force[t.y0 + touch.y, t.x0 + touch.x] = touch.force_n if math.isfinite(touch.force_n) else 0.0
                if t.alive:  # the coordinator's own presses (the tile renders them as a peer's)
                    for p in t.pressed:
                        if p != "_sent":
                            hot[t.y0 + p[1], t.x0 + p[0]] = 1.0
                busy = busy or (t.alive and bool(t.status.get("busy", False)))
        zeros = np.zeros((self.rows, self.cols))
        return {"time_s": 0.0 if self._started_at is None else time.monotonic() - self._started_at,
                "heights_m": heights, "line_pressure_pa": 0.0, "busy": busy, "supply_target_pa": math.nan,
                "supply_lost": False,
                "signals": {"contact_force_n": force, "display_target_m": self.shape_m.copy(), "hot_area": hot,
                            "force_estimate_ekf_n": force, "force_valid_ekf": hot,
                            "velocity_estimate_difference_m_per_s": zeros}}

    def display(self, heights_m, schedule: str = "grouped", clip: bool = False) -> dict:
        """Split the shape (m, ``(rows, cols)``) at the tile boundaries and send each tile its part."""
        h = np.asarray(heights_m, dtype=float)
        if h.shape != (self.rows, self.cols) or not np.all(np.isfinite(h)):
            raise ValueError(f"a shape needs {self.rows}×{self.cols} finite heights, got shape {h.shape}")
        if schedule not in wire.SCHEDULES:
            raise ValueError(f"schedule {schedule!r} is not one of {', '.join(wire.SCHEDULES)}")
        stroke = self.params["pin"]["stroke_m"]
        out = np.clip(h, 0.0, stroke)
        clipped = int(np.sum(out != h))
        if clipped and not clip:
            raise ValueError(f"{clipped} heights are outside [0, {stroke}] m (the stroke); clip them with clip=True")
        was_off, self._off = self._off, False
        self.shape_m, self._schedule = out, schedule
        for tile in self.tiles:
            if was_off:
                self._send_mode(tile, "display")
            self._send_shape(tile)
        return {"target_m": out, "clipped": clipped}

    def stop_all(self) -> None:
        """Every tile to the mode off (its safe state) and every press lifted."""
        self._off = True
        for tile in self.tiles:
            with self._lock:
                had = bool(tile.pressed)
                tile.pressed.clear()
            if had:
                self._send_presses(tile)
            self._send_mode(tile, "off")

    def set_environment(self, pin, kind: str, height: float | None = None, **_kw) -> None:
        """A press on the array: ``kind="finger"`` at ``height`` (m) goes to the pin's tile as a
        depth below the shape; ``"free"`` lifts it. A press by force is refused: tiles take depth
        presses only."""
        x, y = pin
        tile, tx, ty = self.tile_of(x, y)
        with self._lock:
            if kind == "finger":
                tile.pressed[(tx, ty)] = max(float(self.shape_m[y, x]) - float(height), 0.0)
            elif kind == "free":
                tile.pressed.pop((tx, ty), None)
            else:
                raise ValueError(f"a tiled array takes presses by depth only (finger), not {kind!r}")
            real = [p for p in tile.pressed if p != "_sent"]
            if not real:
                tile.pressed.clear()
        self._send_presses(tile)

    @property
    def disabled_pins(self) -> dict[tuple[int, int], str]:
        """Pins out of service: none of the coordinator's own (each tile's server lists its own)."""
        return {}

    @property
    def mode(self) -> dict:
        """The haptic mode: rigid (each tile renders its own touches)."""
        return {"name": "rigid", "params": {}}

    def set_mode(self, mode: str, **params) -> None:
        """Only rigid: each tile renders its own touches."""
        if mode != "rigid":
            raise ValueError(f"haptic mode {mode!r}: a tiled array renders touches rigid only (each tile holds them)")

    def set_material(self, material: str, region=None, **params) -> None:
        """Only the default (elastic, its defaults) is taken."""
        if material != "elastic" or params or (region is not None and tuple(region) != (0, 0, self.cols, self.rows)):
            raise ValueError("materials are given per tile; the tiled array keeps the default elastic material")

    def set_recording(self, on: bool) -> None:
        """No recording on the coordinator (each tile records its own)."""

    def start_recording(self, *args, **kw):
        raise ValueError("recordings are taken per tile (each tile's own server)")

    def configure_recording(self, *args, **kw) -> dict:
        """Nothing is recorded here (each tile records its own): the cost is nothing."""
        return self.recording_cost

    @property
    def recording_cost(self) -> dict:
        """What a recording on the coordinator takes: nothing, it records none."""
        return {"bytes_per_tick": 0, "bytes_per_s": 0.0, "rate_hz": 0.0, "every": 1, "window_s": None,
                "channels": []}

    def release_supply(self) -> None:
        """Each tile's line stays on its regulator."""

    def set_supply_pressure(self, *args, **kw):
        raise ValueError("the supply pressure is set per tile (each tile's own server)")

    def clear_device_fault(self) -> None:
        """Nothing to clear: a lost tile rejoins by itself."""

    def link_health(self) -> dict:
        """The tiles as the UI's device-link panel shows a serial link: heights payloads as frames,
        their gaps as lost frames, the last network latency, the losses as timeouts, the rejoins
        as reconnects, a latched fault while a tile is lost (the UI's banner then names the newest
        fault: the lost tile), and one fault per loss and rejoin."""
        with self._lock:
            lost = [t for t in self.tiles if not t.alive]
            start = self._started_at or time.monotonic()
            faults = []
            for e in self.events:
                tile = self._by_name[e["tile"]]
                where = (f"pins x {tile.x0}-{tile.x0 + tile.cols - 1}, y {tile.y0}-{tile.y0 + tile.rows - 1}")
                text = (f"tile {tile.name} lost ({where}): {e['why']}" if e["event"] == "lost"
                        else f"tile {tile.name} rejoined after {e['lost_s']:.2f} s")
                faults.append({"time_s": e["t"] - start, "fault": text, "pin": tile.x0 + self.cols * tile.y0})
            rx = self.counters_rx.as_dict()
            return {"frames": self.heights_frames, "frames_lost": rx["gaps"], "crc_errors": 0,
                    "malformed": rx["malformed"] + rx["foreign_version"], "latency_ms": self.latency_ms,
                    "latency_max_ms": self.latency_max_ms, "timeouts": self.losses, "reconnects": self.rejoins,
                    "status": {"armed": not lost, "fault_latched": bool(lost), "watchdog": False, "estop": False,
                               "pump_lost": False, "sensor_fault": False},
                    "faults": faults}

    def tile_states(self) -> list[dict]:
        """Each tile: name, place (x0, y0, rows, cols), alive, seconds since it was last heard,
        when it was lost (monotonic s) if it is, and its loop's ticks and overruns (its status)."""
        now = time.monotonic()
        with self._lock:
            return [{"name": t.name, "x0": t.x0, "y0": t.y0, "rows": t.rows, "cols": t.cols, "alive": t.alive,
                     "silent_s": now - t.last_seen, "lost_at": t.lost_at, "ticks": t.status.get("ticks"),
                     "overruns": t.status.get("overruns")} for t in self.tiles]


def spawn_tiles(name: str, grid, tile, endpoint: str, device: str | None = None):
    """Start every tile (``dclay serve --net-name NAME-R-C``) connected to ``endpoint``; returns
    the :class:`~digital_clay.net.launch.Child` processes by tile name."""
    device = device or tile_device(tile)
    children = {}
    try:
        for r in range(grid[0]):
            for c in range(grid[1]):
                tname = f"{name}-{r}-{c}"
                children[tname] = spawn_tile(tname, tile, endpoint, device)
        for child in children.values():
            child.wait_for("serving")
    except BaseException:
        for child in children.values():
            child.stop(grace_s=3.0)
        raise
    return children


def spawn_tile(tname: str, tile, endpoint: str, device: str):
    """One tile's process (not waited for: see ``Child.wait_for``)."""
    from .launch import Child

    return Child("serve", "--port", "0", "--device", device, "--rows", str(tile[0]), "--cols", str(tile[1]),
                 "--net-name", tname, "--connect", endpoint, label=f"tile {tname}")


def serve_tiles(name: str, grid, tile, port: int = 8765, endpoint: str | None = None, dead_after_s: float = 0.5,
                spawn: bool = True) -> int:
    """``dclay tiles``: the tiles in their own processes, the coordinator's UI over them, until
    Ctrl-C (the tiles are stopped with it)."""
    from ..server import serve
    from ..server.service import DeviceService

    endpoint = endpoint or free_endpoint()
    device = TiledDevice(name, grid, tile, NetConfig(listen=[endpoint]), dead_after_s=dead_after_s)
    children = {}
    try:
        device.open()
        if spawn:
            children = spawn_tiles(name, grid, tile, endpoint)
            for tname, child in children.items():
                print(f"dclay tiles: {tname} pid {child.proc.pid} at {child.url}", flush=True)
        service = DeviceService(device)
        try:
            serve(service=service, port=port,
                  on_ready=lambda url: print(f"Digital Clay is serving {url}  ({grid[0]}×{grid[1]} tiles of "
                                             f"{tile[0]}×{tile[1]}; Zenoh {endpoint}; Ctrl-C stops)", flush=True))
        except KeyboardInterrupt:
            pass
    finally:
        for child in children.values():
            child.stop(grace_s=5.0)
        device.close()
    print("dclay tiles: stopped", flush=True)
    return 0


#: A tile's area is taken as showing the shape once every pin is within this of it, m.
SHAPE_TOLERANCE_M = 1.0e-3


def _area_error(device: TiledDevice, tile: Tile | None = None) -> float:
    """The largest |height − shape| over ``tile`` (every tile if None), m; inf if a pin is unknown."""
    h = device.snapshot()["heights_m"]
    err = np.abs(h - device.shape_m)
    if tile is not None:
        err = err[tile.y0:tile.y0 + tile.rows, tile.x0:tile.x0 + tile.cols]
    return float(np.max(np.where(np.isfinite(err), err, np.inf)))


def _until(predicate, timeout_s: float, what: str, step_s: float = 0.005, since: float | None = None) -> float:
    """Wait until ``predicate()``; the seconds since ``since`` (monotonic s; now by default).
    ``TimeoutError`` naming ``what``."""
    start = time.monotonic() if since is None else since
    while not predicate():
        if time.monotonic() - start > timeout_s:
            raise TimeoutError(f"{what} did not happen within {timeout_s:g} s")
        time.sleep(step_s)
    return time.monotonic() - start


def bench_tiles(grid=(2, 2), tile=(3, 3), kills: int = 3, dead_after_s: float = 0.5) -> dict:
    """Tiles in their own processes under an in-process coordinator: the time a shape across
    the tiles takes to show, then, ``kills`` times, a tile killed (SIGKILL: detection, the others
    going on, its process started again: rejoin and its area back at the shape), and a tile hung
    (SIGSTOP: detection by silence, then SIGCONT: rejoin)."""
    import os
    import signal

    from .. import shapes

    endpoint = free_endpoint()
    device = TiledDevice("bt", grid, tile, NetConfig(listen=[endpoint]), dead_after_s=dead_after_s)
    device.start_realtime()
    children = {}
    rows = []
    try:
        children = spawn_tiles("bt", grid, tile, endpoint)
        _until(lambda: all(t.alive for t in device.tiles), 30, "every tile joining")
        target = shapes.sphere_cap(device.rows, device.cols, peak=0.030, base=0.010)
        device.display(target, clip=True)
        shape_s = _until(lambda: _area_error(device) < SHAPE_TOLERANCE_M, 60, "the shape across the tiles", 0.05)
        shape_err = _area_error(device)
        for k in range(kills):
            victim = device.tiles[(k + 1) % len(device.tiles)]
            others = [t for t in device.tiles if t is not victim]
            frames = device.heights_frames
            t0 = time.monotonic()
            children[victim.name].kill()
            detect_s = _until(lambda: not victim.alive, 10, f"{victim.name}'s loss being seen", since=t0)
            time.sleep(0.3)
            others_ok = all(t.alive for t in others) and max(_area_error(device, t) for t in others) < SHAPE_TOLERANCE_M
            others_ok = others_ok and device.heights_frames > frames
            t1 = time.monotonic()
            children[victim.name] = spawn_tile(victim.name, tile, endpoint, tile_device(tile))
            rejoin_s = _until(lambda: victim.alive, 60, f"{victim.name} rejoining", since=t1)
            restored_s = _until(lambda: _area_error(device, victim) < SHAPE_TOLERANCE_M, 60,
                                f"{victim.name}'s area back at the shape", 0.02, since=t1)
            rows.append({"how": "SIGKILL", "tile": victim.name, "detect_s": detect_s, "others_ok": others_ok,
                         "rejoin_s": rejoin_s, "restored_s": restored_s})
        victim = device.tiles[0]
        pid = children[victim.name].proc.pid
        t0 = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        try:
            detect_s = _until(lambda: not victim.alive, 10, f"{victim.name}'s silence being seen", since=t0)
            others_ok = all(t.alive for t in device.tiles if t is not victim)
        finally:
            t1 = time.monotonic()
            os.kill(pid, signal.SIGCONT)
        rejoin_s = _until(lambda: victim.alive, 30, f"{victim.name} rejoining after SIGCONT", since=t1)
        restored_s = _until(lambda: _area_error(device, victim) < SHAPE_TOLERANCE_M, 60,
                            f"{victim.name}'s area back at the shape", 0.02, since=t1)
        rows.append({"how": "SIGSTOP / SIGCONT", "tile": victim.name, "detect_s": detect_s, "others_ok": others_ok,
                     "rejoin_s": rejoin_s, "restored_s": restored_s})
    finally:
        for child in children.values():
            child.stop(grace_s=5.0)
        device.stop_realtime()
    lines = [f"{grid[0]}×{grid[1]} tiles of {tile[0]}×{tile[1]} pins; a sphere cap (10–30 mm) across them showed within "
             f"{SHAPE_TOLERANCE_M * 1e3:g} mm after {shape_s:.2f} s (largest error {shape_err * 1e3:.2f} mm); "
             f"silence limit {dead_after_s:g} s", "",
             "| failure | tile | detected after | others going on | rejoined after (from restart / SIGCONT) | "
             "its area at the shape after |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['how']} | {r['tile']} | {r['detect_s'] * 1e3:.0f} ms | {'yes' if r['others_ok'] else 'NO'} | "
                     f"{r['rejoin_s']:.2f} s | {r['restored_s']:.2f} s |")
    return {"shape_s": shape_s, "shape_error_m": shape_err, "failures": rows, "table": "\n".join(lines)}
