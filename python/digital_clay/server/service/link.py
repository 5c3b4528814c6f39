"""The hardware link: a device on a serial link resumed from its watchdog as the loop starts, the
link's counters, status flags and newest faults, and clearing the device's latched fault. The
twin has no link: its health is None and it has no fault to clear.

Reads ``device`` and ``info``; writes ``_frames_seen`` (the link's frame count last seen and
when it changed).
"""

from __future__ import annotations

import time

from ..protocol import LINK_FAULTS_SHOWN, DeviceFault, DeviceStatus, LinkHealth
from .core import RequestError

#: How long the start waits for a device on a serial link to report its watchdog's latch, s.
RESUME_WAIT_S = 0.5
#: A link that brought no frame for this long is reported as not receiving, s.
LINK_SILENT_S = 0.25


class LinkService:
    """A serial device's link, its health and its fault (a mixin of
    :class:`~digital_clay.server.service.DeviceService`)."""

    def _resume(self) -> None:
        """Clear the watchdog latch of a device on a serial link that tripped while its port was
        opened and the loop did not feed it yet (or while no host ran), as :meth:`Device.run`
        does when it resumes: the loop feeds it from now on. Only a watchdog latch, never an
        emergency stop; the trip stays in the device's fault log."""
        deadline = time.monotonic() + RESUME_WAIT_S
        while time.monotonic() < deadline:
            status = self.device.link_health()["status"]
            if status["watchdog"] and not status["estop"]:
                self.device.clear_device_fault()
                return
            time.sleep(0.01)

    def link_health(self) -> LinkHealth | None:
        """The serial link's counters, the device's status flags and its newest faults (at most
        :data:`LINK_FAULTS_SHOWN`); None for the twin."""
        health = self.device.link_health()
        if health is None:
            return None
        faults = health["faults"]
        now = time.monotonic()
        if health["frames"] != self._frames_seen[0]:
            self._frames_seen = (health["frames"], now)
        return LinkHealth(
            receiving=now - self._frames_seen[1] < LINK_SILENT_S,
            frames=health["frames"], frames_lost=health["frames_lost"], crc_errors=health["crc_errors"],
            malformed=health["malformed"], latency_ms=round(health["latency_ms"], 3),
            latency_max_ms=round(health["latency_max_ms"], 3), timeouts=health["timeouts"],
            reconnects=health["reconnects"], status=DeviceStatus(**health["status"]),
            faults=[DeviceFault(time_s=round(f["time_s"], 4), fault=f["fault"], pin=f["pin"])
                    for f in faults[-LINK_FAULTS_SHOWN:]],
            faults_total=len(faults))

    def clear_device_fault(self) -> dict:
        """Ask a device on a serial link to clear its latched fault (the loop's next command
        carries the request). Refused (409) on the twin, which has no device faults, and while
        the loop is not running (nothing would carry it)."""
        if self.info.simulated:
            raise RequestError("the simulated device (the twin) has no device fault to clear: clearing a latched "
                               "fault is for a device on a serial link (dclay serve --device serial:PATH)",
                               kind="unavailable", status=409)
        self.check_running()
        latched = self.device.link_health()["status"]["fault_latched"]
        self.device.clear_device_fault()
        return {"requested": True, "was_latched": bool(latched)}
