"""The runtime: the device's wall-clock loop. Starting it, the check every command makes that
the started loop still runs, stopping it with the device in its safe state, and the loop's
health (its counters, and its tick rate on the wall clock: whether it is falling behind,
:class:`LoopWatch`).

Reads ``device`` and ``info``; writes ``_started`` and ``_watch`` (its samples). A device on a
serial link resumes from its watchdog as it starts (:mod:`.link`); :meth:`RuntimeService.stop`
first ends the surface's animation (:mod:`.surface`) and frees the pins the twin's finger still
lifts (:mod:`.twin`).
"""

from __future__ import annotations

import time
from collections import deque

from ..protocol import LoopHealth
from .core import RequestError

#: Longest wall-clock run of the server's loop, s.
RUN_SECONDS = 1e7

#: Wall-clock window over which the loop's recent overruns and skipped periods are counted, s.
LOOP_WINDOW_S = 5.0
#: The loop is behind when it runs below this fraction of its nominal rate, skips a period, or
#: starts more than this fraction of its ticks late (overruns) within the window.
BEHIND_RATE_FRACTION = 0.95
BEHIND_OVERRUN_FRACTION = 0.01


class LoopWatch:
    """The loop's counters over a sliding window of wall time: the tick rate over the last
    second, the overruns and skipped periods of the last :data:`LOOP_WINDOW_S`, and whether the
    loop is falling behind (see :data:`BEHIND_RATE_FRACTION`)."""

    def __init__(self, nominal_rate_hz: float):
        self.nominal_rate_hz = float(nominal_rate_hz)
        self._samples: deque[tuple[float, int, int, int]] = deque()  # wall time, ticks, overruns, skipped

    def update(self, now: float, counters: dict) -> dict:
        """Take the counters read at wall time ``now`` (s); returns ``rate_hz``,
        ``overruns_recent``, ``skipped_recent``, ``window_s`` (the span they were counted
        over, s) and ``behind``."""
        sample = (now, int(counters["ticks"]), int(counters["overruns"]), int(counters["skipped"]))
        if not self._samples or now - self._samples[-1][0] >= 0.1:
            self._samples.append(sample)
        while len(self._samples) > 1 and now - self._samples[1][0] >= LOOP_WINDOW_S:
            self._samples.popleft()
        t0, ticks0, overruns0, skipped0 = self._samples[0]
        window = now - t0
        # The rate over the last second: the newest sample at least a second old, or the oldest.
        last_second = next((x for x in reversed(self._samples) if now - x[0] >= 1.0), self._samples[0])
        span = now - last_second[0]
        rate = (sample[1] - last_second[1]) / span if span >= 0.5 else None
        overruns = sample[2] - overruns0
        skipped = sample[3] - skipped0
        ticks = sample[1] - ticks0
        behind = (skipped > 0 or (rate is not None and rate < BEHIND_RATE_FRACTION * self.nominal_rate_hz)
                  or (ticks > 0 and overruns > BEHIND_OVERRUN_FRACTION * ticks))
        return {"rate_hz": round(rate if rate is not None else 0.0, 1),
                "overruns_recent": overruns, "skipped_recent": skipped, "window_s": round(window, 2),
                "behind": bool(behind)}


class RuntimeService:
    """Start, check and stop the device's wall-clock loop, and its health (a mixin of
    :class:`~digital_clay.server.service.DeviceService`)."""

    # --- lifecycle -----------------------------------------------------------------------

    def start(self) -> None:
        """Start the wall-clock loop (not recording: recordings are started on request). A
        device on a serial link resumes from its watchdog (see :meth:`_resume`)."""
        if not self.device.running:
            self.device.start_realtime(RUN_SECONDS, record_seconds=0.0)
            self._started = True
            if not self.info.simulated:
                self._resume()

    def check_running(self) -> None:
        """A :class:`RequestError` (409) once the started loop has stopped (on a serial link:
        the link was lost and not restored in time), since nothing would carry a command to the
        device."""
        if not self._started or self.device.running:
            return
        if self.info.simulated:
            why = "the loop has stopped"
        else:
            failed = self.device.counters().get("device_faults", 0)
            why = (f"the loop has stopped: the link to the device on {self.info.port} was lost and not restored in "
                   f"time ({failed} ticks could not read or write it); the device's watchdog holds it in its safe "
                   "state")
        raise RequestError(f"{why}. Restart the server once the device is back", kind="unavailable", status=409)

    def stop(self) -> None:
        """Stop the loop, leaving the device in its safe state."""
        self.stop_animation()
        self._free_lifted(force=True)
        if self.device.running:
            self.device.stop_all()
            time.sleep(5 * self.device.period_s)
            self.device.stop_realtime()

    def loop_health(self) -> LoopHealth:
        """Loop counters, the tick rate measured on the wall clock and whether the loop is
        falling behind (:class:`LoopWatch`)."""
        counters = self.device.counters()
        watched = self._watch.update(time.monotonic(), counters)
        return LoopHealth(nominal_rate_hz=1.0 / self.device.period_s, ticks=counters["ticks"],
                          overruns=counters["overruns"], skipped=counters["skipped"], faults=counters["faults"],
                          rejected=counters["rejected"], running=self.device.running, **watched)
