"""A device served by ``dclay serve`` elsewhere, driven from Python over its network API.

SI units here as in :class:`~digital_clay.Device` (m, N, Pa); the wire speaks mm, N and psi
(see ``server/protocol.py``), and this module converts at the edge.

    from digital_clay.remote import RemoteDevice
    dev = RemoteDevice("http://127.0.0.1:8765")
    dev.display(shapes.sphere_cap(dev.rows, dev.cols))
    for frame in dev.stream(rate_hz=30, seconds=2.0):
        print(frame["time_s"], frame["heights_m"].max())
"""

from __future__ import annotations

import json
import math
import numbers
import os
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any, Iterable, Iterator, cast

import numpy as np
import numpy.typing as npt

from .recording import Recording, load_recording
from .server.protocol import decode_server_message, decode_telemetry
from .units import PSI


class RemoteError(RuntimeError):
    """The server refused a request: ``status`` (HTTP), ``error`` (its code) and its message."""

    def __init__(self, status: int, error: str, message: str):
        super().__init__(f"{status} {error}: {message}")
        self.status, self.error, self.message = status, error, message


class RemoteDevice:
    """The network face of a served device."""

    def __init__(self, url: str = "http://127.0.0.1:8765", token: str | None = None, timeout_s: float = 30.0):
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s
        state = self.state()
        self.rows, self.cols = state["device"]["rows"], state["device"]["cols"]
        self.stroke_m = state["device"]["stroke_mm"] * 1e-3

    # --- HTTP ---------------------------------------------------------------------------

    def _request(self, method: str, path: str, body: dict[str, Any] | bytes | None = None,
                 content_type: str = "application/json", query: dict[str, str | float] | None = None,
                 accept: str | None = None) -> bytes:
        url = self.url + path + ("?" + urllib.parse.urlencode(query) if query else "")
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        if accept:
            headers["Accept"] = accept
        data: bytes | None = None
        if body is not None:
            # A body of another content type is sent as it is (bytes).
            data = json.dumps(body).encode() if content_type == "application/json" else cast(bytes, body)
            headers["Content-Type"] = content_type
        request = urllib.request.Request(url, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                return cast(bytes, response.read())
        except urllib.error.HTTPError as e:
            text = e.read().decode(errors="replace")
            try:
                detail = json.loads(text)
            except json.JSONDecodeError:
                detail = {"error": "http", "message": text}
            if not isinstance(detail, dict):
                detail = {"message": text}
            # Every refusal carries the error body {error, message} (docs/reference/http.md).
            raise RemoteError(e.code, detail.get("error", "invalid"), detail.get("message") or text) from None

    def _json(self, method: str, path: str, body: dict[str, Any] | None = None, **kw: Any) -> dict[str, Any]:
        return cast(dict[str, Any], json.loads(self._request(method, path, body, **kw) or b"{}"))

    def state(self) -> dict[str, Any]:
        """The device, its modes and materials, what it shows and its loop health (as served)."""
        return self._json("GET", "/api/state")

    def display(self, heights_m: npt.ArrayLike, schedule: str = "grouped", clip: bool = False,
                wait_s: float | None = None) -> npt.NDArray[np.float64]:
        """Show a shape (m, ``(rows, cols)``); returns the displayed targets, m. The refresh runs
        on the device; :meth:`telemetry` shows its progress (``busy``). With ``wait_s`` the call
        returns once the refresh is over (as :meth:`Device.display` does), waiting at most that
        many seconds of wall time: a refresh still running then raises ``TimeoutError`` (and
        goes on)."""
        heights = np.asarray(heights_m, dtype=float)
        if heights.shape != (self.rows, self.cols):
            raise ValueError(f"heights must have shape ({self.rows}, {self.cols}); got {heights.shape}")
        if wait_s is not None and (isinstance(wait_s, bool) or not (isinstance(wait_s, numbers.Real)
                                                                    and 0 <= wait_s < math.inf)):
            raise ValueError(f"wait_s must be a finite number of seconds, at least 0; got {wait_s!r}")
        body = {"heights_mm": (heights.ravel() * 1e3).tolist(), "schedule": schedule, "clip": clip}
        result = self._json("PUT", "/api/shape", body)["result"]
        if wait_s is not None:
            # The server reports a refresh asked for as busy until the loop has taken and done it.
            deadline = time.monotonic() + wait_s
            while self.telemetry()["busy"]:
                if time.monotonic() >= deadline:
                    raise TimeoutError(f"the refresh was still running after {wait_s:g} s (it goes on; "
                                       "telemetry()['busy'] says when it is over)")
                time.sleep(0.05)
        return cast(npt.NDArray[np.float64], np.array(result["target_mm"]).reshape(self.rows, self.cols) * 1e-3)

    def set_mode(self, mode: str) -> None:
        """Switch the surface's mode, ``display`` or ``off`` (``state()["modes"]`` lists them)."""
        self._json("PUT", "/api/mode", {"mode": mode})

    def set_haptic_mode(self, name: str, **params: float | bool) -> dict[str, Any]:
        """Render touches with haptic mode ``name`` and its parameters by name, SI (flags as
        bools; ``state()["haptic_modes"]`` lists them with units and ranges); returns the mode
        in force with every parameter."""
        return cast(dict[str, Any], self._json("PUT", "/api/haptic", {"mode": name, "params": params})["result"])

    def set_material(self, name: str, region: tuple[int, int, int, int] | None = None,
                     **params: float | bool) -> dict[str, Any]:
        """Give the pins of ``region`` (``(x, y, width, height)`` in pins; all by default)
        material ``name`` with its parameters by name, SI (``state()["materials"]`` lists them)."""
        body = {"material": name, "params": params}
        if region is not None:
            body["region"] = dict(zip(("x", "y", "width", "height"), (int(v) for v in region)))
        return cast(dict[str, Any], self._json("PUT", "/api/material", body)["result"])

    def haptic(self) -> dict[str, Any]:
        """The haptic mode in force, its parameters and the materials by region (SI)."""
        return self._json("GET", "/api/haptic")

    def press(self, pin: tuple[int, int], depth_m: float | None = None, radius_pins: float = 0.5,
              force_n: float | None = None) -> None:
        """Press the simulated fingertip on pin ``(x, y)``: ``depth_m`` below the pin's top, or
        pushing with ``force_n`` N (a hand: what a person does); exactly one of them."""
        x, y = pin
        body = {"x": x, "y": y, "radius_pins": radius_pins}
        if depth_m is not None:
            body["depth_mm"] = depth_m * 1e3
        if force_n is not None:
            body["force_n"] = force_n
        self._json("POST", "/api/finger", body)

    def release(self) -> None:
        """Lift the simulated fingertip (a force press lifts, then frees the pins)."""
        self._json("DELETE", "/api/finger")

    def set_supply_pressure(self, pa: float | tuple[Iterable[float], Iterable[float]],
                            controller: str = "default") -> None:
        """Regulate the supply line at ``pa`` (Pa gauge), or along a profile ``(times_s, pa)``
        from now, with ``controller``, as :meth:`Device.set_supply_pressure` does
        (``state()["supply"]`` lists the controllers and the range, in psi)."""
        if isinstance(pa, numbers.Real) and not isinstance(pa, bool):
            body: dict[str, float | list[float]] = {"psi": float(pa) / PSI}
        else:
            # Not a number, so a profile (mypy cannot tell: to it a float is no numbers.Real).
            times, values = cast(tuple[Iterable[float], Iterable[float]], pa)
            body = {"times_s": [float(t) for t in times], "profile_psi": [float(v) / PSI for v in values]}
        self._json("PUT", "/api/supply", {**body, "controller": controller})

    def release_supply(self) -> None:
        """Stop regulating: the supply line goes back on its regulator."""
        self._json("DELETE", "/api/supply")

    def telemetry(self, pin: tuple[int, int] = (0, 0)) -> dict[str, Any]:
        """One telemetry frame, with pin arrays as ``(rows, cols)`` numpy arrays in SI units, and
        the supply line's ``supply_pa`` and ``supply_target_pa`` (Pa; NaN when not regulating)
        besides ``supply_controller`` and ``supply_lost``. Fetched binary (as the WebSocket
        sends it), which stays small on large arrays."""
        data = self._request("GET", "/api/telemetry", query={"x": pin[0], "y": pin[1]},
                             accept="application/octet-stream")
        return self._si(decode_telemetry(data))

    def shape(self) -> npt.NDArray[np.float64]:
        """The measured surface, m, ``(rows, cols)``."""
        return cast(npt.NDArray[np.float64], self.telemetry()["heights_m"])

    def save_stl(self, path: str | os.PathLike[str], source: str = "target", units: str = "mm") -> Path:
        """Save the displayed target (or ``source="measured"``) surface as a binary STL, in
        millimetres (``units="m"``: metres; the file's header names the unit)."""
        path = Path(path)
        path.write_bytes(self._request("GET", "/api/shape.stl", query={"source": source, "units": units}))
        return path

    def record(self, seconds: float) -> Recording:
        """Record every tick for ``seconds`` of wall time and return the recording."""
        self._json("POST", "/api/recording/start")
        try:
            time.sleep(seconds)
        finally:
            self._json("POST", "/api/recording/stop")
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "recording.parquet"
            path.write_bytes(self._request("GET", "/api/recording.parquet"))
            return load_recording(path)

    # --- WebSocket ----------------------------------------------------------------------

    def stream(self, rate_hz: float = 30.0, pin: tuple[int, int] = (0, 0),
               seconds: float | None = None) -> Iterator[dict[str, Any]]:
        """Telemetry frames (SI, as :meth:`telemetry`) at ``rate_hz`` from the WebSocket, for
        ``seconds`` (or until the caller stops iterating)."""
        from websockets.sync.client import connect

        ws_url = self.url.replace("http", "ws", 1) + "/api/ws"
        if self.token:
            ws_url += "?" + urllib.parse.urlencode({"token": self.token})
        end = None if seconds is None else time.monotonic() + seconds
        with connect(ws_url, open_timeout=self.timeout_s) as ws:
            ws.send(json.dumps({"type": "subscribe", "rate_hz": rate_hz, "x": pin[0], "y": pin[1]}))
            while end is None or time.monotonic() < end:
                frame = decode_server_message(ws.recv(timeout=self.timeout_s))
                if frame["type"] == "error":
                    raise RemoteError(0, frame["error"], frame["message"])
                if frame["type"] == "telemetry":
                    yield self._si(frame)

    def _si(self, frame: dict[str, Any]) -> dict[str, Any]:
        """A decoded telemetry frame (:func:`~digital_clay.server.protocol.decode_telemetry`)
        with its pin arrays as ``(rows, cols)`` arrays in SI units."""
        shape = (self.rows, self.cols)

        def grid(values: npt.ArrayLike, scale: float = 1.0) -> npt.NDArray[np.float64]:
            return cast(npt.NDArray[np.float64], np.asarray(values, dtype=float).reshape(shape) * scale)

        out = {k: v for k, v in frame.items() if not isinstance(v, (list, np.ndarray))}
        out["heights_m"] = grid(frame["heights_mm"], 1e-3)
        out["target_m"] = grid(frame["target_mm"], 1e-3)
        out["velocity_m_per_s"] = grid(frame["velocity_mm_s"], 1e-3)
        out["force_n"] = grid(frame["force_n"])
        out["true_force_n"] = None if frame["true_force_n"] is None else grid(frame["true_force_n"])
        out["contact"] = grid(frame["contact"]).astype(bool)
        out["hot_area"] = grid(frame["hot_area"]).astype(bool)
        if "force_valid" in frame:  # binary frames carry it per pin
            out["force_valid"] = grid(frame["force_valid"]).astype(bool)
        if "touch_sensed" in frame:
            out["touch_sensed"] = grid(frame["touch_sensed"]).astype(bool)
        out["supply_pa"] = frame["supply_psi"] * PSI
        target = frame.get("supply_target_psi")
        out["supply_target_pa"] = float("nan") if target is None else target * PSI
        return out
