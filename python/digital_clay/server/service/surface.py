"""The surface level: its modes (``display`` and the safe state ``off``), showing a shape,
STOP ALL, animations played on the running loop, and the progress of a refresh as telemetry
reports it.

Reads ``device`` and ``_started``; writes ``mode`` and ``shape_m`` (the shape on display, which
:mod:`.shapes` edits and telemetry reports), ``_animation``, and the refresh's bookkeeping
(``_refresh_asked_s``, ``_refresh_on_at_ask``, ``_was_busy``, ``_planning`` under
``_planning_lock``). The mode ``off`` releases the supply line (:mod:`.supply`); STOP ALL lifts
the finger (:mod:`.twin`), or once the loop has stopped only forgets it (``_finger``).
"""

from __future__ import annotations

import math
import re
import threading
import time

import numpy as np

from ... import shapes
from ..protocol import Choice, RefreshProgress
from .core import RequestError, heights_problem

#: The surface's modes. How a touched pin answers a finger is the haptic mode
#: (:data:`digital_clay.haptics.MODES`), with its materials (:data:`digital_clay.haptics.MATERIALS`).
MODES = {
    "display": "Show the shape and hold it: a touched area is rendered by the haptic mode (hot-area processor)",
    "off": "Every valve closed and every column sealed: the pins stay where they are",
}


class SurfaceService:
    """The surface's modes, the shape on display, animations and refresh progress (a mixin of
    :class:`~digital_clay.server.service.DeviceService`)."""

    # --- modes and shapes ------------------------------------------------------------------

    @staticmethod
    def modes() -> list[Choice]:
        """The surface's modes."""
        return [Choice(name=k, description=v) for k, v in MODES.items()]

    def set_mode(self, mode: str) -> dict:
        """Switch the surface's mode; ``display`` shows the last shape again, ``off`` closes every
        valve and seals every column (the safe state). The haptic mode is kept either way."""
        if mode not in MODES:
            raise RequestError(f"mode {mode!r} is not available; modes: {', '.join(MODES)}")
        self.check_running()
        # An animation ends first, so that no frame is queued after the safe state.
        self.stop_animation()
        self.mode = mode
        if mode == "off":
            self.device.stop_all()
            self.release_supply()
        else:
            self.device.display(self.shape_m)
            self._asked_refresh()
        return {"mode": mode}

    def stop_all(self) -> dict:
        """Everything to the safe state at once: the finger lifted and the mode ``off`` (every
        valve closed, every column sealed). Shapes are refused until the mode is ``display``
        again. Once the loop has stopped the device is in its safe state already: only the mode
        changes."""
        if self._started and not self.device.running:
            self._finger = None
            self.mode = "off"
            return {"mode": "off", "loop": "stopped"}
        self.release()
        self.set_mode("off")
        return {"mode": "off"}

    def check_display(self) -> None:
        """A :class:`RequestError` if the mode does not take shapes (``off`` is the safe state,
        left only by an explicit mode change)."""
        if self.mode != "display":
            raise RequestError(f"the mode is {self.mode!r} (every valve closed, every column sealed), so no "
                               "shape is shown: switch the mode to 'display' first, which shows the last shape",
                               kind="unavailable", status=409)

    def display(self, heights_m, schedule: str = "grouped", clip: bool = False) -> dict:
        """Show a shape (m, ``(rows, cols)`` or flat row-major), ending an animation. Refused
        while the mode is ``off`` (see :meth:`check_display`)."""
        self.check_display()
        self.check_running()
        self.stop_animation()
        heights = np.asarray(heights_m, dtype=float)
        if heights.ndim == 1 and heights.size == self.device.pins:
            heights = heights.reshape(self.device.rows, self.device.cols)
        elif heights.shape != (self.device.rows, self.device.cols):
            raise RequestError(f"a shape needs {self.device.pins} heights ({self.device.rows} rows × "
                               f"{self.device.cols} columns, row-major), got {heights.size}")
        problem = heights_problem(heights, self.device.params["pin"]["stroke_m"], self.device.cols, finite_only=clip)
        if problem:
            raise RequestError(problem)
        # The planned schedule searches for its plan first (seconds on a wide array, on a worker
        # thread): telemetry says so meanwhile.
        planned = schedule == "planned"
        if planned:
            with self._planning_lock:
                self._planning += 1
        try:
            result = self.device.display(heights, schedule=schedule, clip=clip)
        except (ValueError, TypeError) as e:
            raise RequestError(str(e)) from None
        finally:
            if planned:
                with self._planning_lock:
                    self._planning -= 1
        self._asked_refresh()
        self.shape_m = np.array(result["target_m"])
        return {"clipped": result["clipped"], "target_mm": (self.shape_m.ravel() * 1e3).round(4).tolist()}

    # --- animations ---------------------------------------------------------------------

    #: Most frames an animation may hold, and the frame rates it may ask.
    MAX_ANIMATION_FRAMES = 10_000
    ANIMATION_FPS = (0.1, 60.0)

    def play_animation(self, frames_m, fps: float, loop: bool = False, schedule: str = "grouped") -> dict:
        """Play ``frames_m`` (m, ``(n, rows, cols)`` or ``(n, pins)`` row-major) at ``fps`` on
        the running loop, as :meth:`Device.play_shapes` does in virtual time: each frame is
        queued when due and supersedes a refresh that has not finished (``loop`` starts over
        at the end). Every frame is checked before the first is shown; refused while the mode
        is ``off``. A new animation, a shape, STOP ALL or the mode ``off`` ends it."""
        self.check_display()
        self.check_running()
        lo, hi = self.ANIMATION_FPS
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or not lo <= fps <= hi:
            raise RequestError(f"fps = {fps} is not allowed: an animation plays at {lo:g} to {hi:g} frames per second")
        stroke = self.device.params["pin"]["stroke_m"]
        try:
            frames = shapes.validate_frames(frames_m, self.device.rows, self.device.cols, stroke=stroke,
                                            max_frames=self.MAX_ANIMATION_FRAMES)
        except ValueError as e:
            # A frame's heights are refused in mm, as they were sent; the shape of the frames as it is.
            message = str(e)
            try:
                arr = np.asarray(frames_m, dtype=float).reshape(-1, self.device.pins)
            except (TypeError, ValueError):
                arr = None
            if arr is not None and (m := re.match(r"frame (\d+): ", message)) and int(m.group(1)) < len(arr):
                k = int(m.group(1))
                problem = heights_problem(arr[k], stroke, self.device.cols, field=f"frames_mm[{k}]",
                                          where=f"frame {k}, ")
                if problem:
                    message = problem
            raise RequestError(message) from None
        from ...device import SCHEDULES

        if schedule not in SCHEDULES:
            raise RequestError(f"schedule must be one of {', '.join(SCHEDULES)}, got {schedule!r}")
        self.stop_animation()
        stop = threading.Event()
        state = {"frames": len(frames), "fps": float(fps), "loop": bool(loop), "frame": 0, "shown": 0, "complete": 0,
                 "playing": True}
        thread = threading.Thread(target=self._animate, args=(frames, float(fps), bool(loop), schedule, stop, state),
                                  name="dclay-animation", daemon=True)
        self._animation = (thread, stop, state)
        thread.start()
        return {"frames": len(frames), "fps": float(fps), "loop": bool(loop), "seconds": len(frames) / fps}

    def _animate(self, frames, fps, loop, schedule, stop, state) -> None:
        """The animation's thread: queue each frame when due; a frame counts complete when no
        refresh is under way at the next frame's time."""
        period, t0, k = 1.0 / fps, time.monotonic(), 0
        try:
            while not stop.is_set() and self.mode == "display" and self.device.running:
                index = k % len(frames)
                if k > 0 and not self._busy(self.device.snapshot()):
                    state["complete"] += 1
                if k >= len(frames) and not loop:
                    break
                self.device.display(frames[index], schedule=schedule)
                self._asked_refresh()
                self.shape_m = np.array(frames[index])
                state["frame"], state["shown"] = index, state["shown"] + 1
                k += 1
                stop.wait(max(0.0, t0 + k * period - time.monotonic()))
        finally:
            state["playing"] = False

    def stop_animation(self) -> dict:
        """End the animation playing, if any (the last frame queued stays)."""
        animation = getattr(self, "_animation", None)
        if animation is None:
            return {"playing": False}
        thread, stop, state = animation
        stop.set()
        if thread is not threading.current_thread():
            thread.join(timeout=2.0)
        self._animation = None
        return {**state, "playing": False}

    def animation_state(self) -> dict:
        """The animation playing (frames, fps, the frame shown, frames shown and complete), or
        ``{"playing": False}``."""
        animation = getattr(self, "_animation", None)
        return {"playing": False} if animation is None else dict(animation[2])

    def _asked_refresh(self) -> None:
        """Note that a refresh was queued: until the loop has taken it, telemetry says busy."""
        snap = self.device.snapshot()
        self._refresh_on_at_ask = None  # counted on the first frame that sees the new target
        self._refresh_asked_s = float(snap["time_s"])

    def _refresh_progress(self, snap: dict, heights, target) -> RefreshProgress:
        """The refresh's state and progress for telemetry (see :class:`RefreshProgress`)."""
        asked = np.isfinite(target)
        tolerance = self.device.params["control"]["refresh_tolerance_m"]
        on = int(np.count_nonzero(asked & (np.abs(heights - target) <= tolerance)))
        pins = int(np.count_nonzero(asked))
        if self._planning > 0:
            return RefreshProgress(state="planning", on_target=on, pins=pins, elapsed_s=0.0, eta_s=None)
        now = float(snap["time_s"])
        queued = self._queued(snap)
        if not snap["busy"]:
            self._was_busy = False
            return RefreshProgress(state="queued" if queued else "idle", on_target=on, pins=pins, elapsed_s=0.0,
                                   eta_s=None)
        if not self._was_busy and not queued and self._refresh_on_at_ask is not None:
            # Busy with nothing asked: the loop's own pass (a drifted column's maintenance, a
            # refresh after a touch) counts from now.
            self._refresh_asked_s, self._refresh_on_at_ask = now, None
        self._was_busy = True
        if self._refresh_on_at_ask is None and np.array_equal(asked, np.isfinite(self.shape_m.ravel())) and \
                np.allclose(target[asked], self.shape_m.ravel()[asked], atol=1e-9):
            self._refresh_on_at_ask = on  # the first frame of the new target
        elapsed = max(0.0, now - self._refresh_asked_s)
        done = 0 if self._refresh_on_at_ask is None else on - self._refresh_on_at_ask
        eta = (pins - on) * elapsed / done if done > 0 and elapsed >= 0.5 else None
        return RefreshProgress(state="refreshing", on_target=on, pins=pins, elapsed_s=round(elapsed, 2),
                               eta_s=None if eta is None else round(eta, 1))

    def _queued(self, snap: dict) -> bool:
        """A refresh asked and perhaps not yet taken by the loop (within a few ticks of the ask)."""
        return snap["time_s"] < self._refresh_asked_s + 3 * self.device.period_s

    def _busy(self, snap: dict) -> bool:
        """A refresh under way, or queued and not yet taken by the loop."""
        return bool(snap["busy"]) or self._queued(snap)
