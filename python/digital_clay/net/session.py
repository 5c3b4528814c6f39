"""Zenoh sessions, the key layout and each key's quality of service.

Keys, per device ``NAME`` (a single key chunk: letters, digits, ``-`` and ``_``)::

    clay/NAME/state/heights   heights (wire.KIND_HEIGHTS)      best effort, real-time priority, express, drop
    clay/NAME/state/touch     touches the device owns (TOUCH)  best effort, real-time priority, express, drop
    clay/NAME/state/status    status (JSON)                    reliable, data priority, block
    clay/NAME/state/environment  what its pins press (ENVIRONMENT)  reliable, data-high priority, block
    clay/NAME/cmd/shape       a shape to display (SHAPE)       reliable, interactive-high priority, block
    clay/NAME/cmd/mode        the surface's mode (JSON)        reliable, interactive-high priority, block
    clay/NAME/cmd/touch       presses to render (TOUCH)        best effort, real-time priority, express, drop
    clay/NAME/state/scene     a teleoperation remote's scene (JSON)  best effort, data-low priority, drop
    clay/NAME/cmd/carriage    move a remote's carriage (JSON)  reliable, interactive-high priority, block
    clay/NAME/capabilities    queryable: rows, cols, stroke, pitch, keys (JSON)
    clay/NAME/stats           queryable: the node's counters and latency events (JSON)
    clay/NAME/alive           liveliness token while the node runs

Reliable traffic never shares a priority with the best-effort state, so a blocking publisher
cannot stall it. Sessions are peers on loopback by default, with multicast scouting off: a
node listens on its endpoints and connects to the ones it is given (``tcp/127.0.0.1:7447``);
``mode="client"`` with a router's endpoint goes through a router instead.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field

#: Every key starts with this.
PREFIX = "clay"
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_name(name: str) -> str:
    """``name`` if it is a valid device name (one key chunk); ``ValueError`` saying what is allowed."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"device name {name!r} is not allowed: 1-64 letters, digits, '-' or '_' (it is one chunk "
                         "of a Zenoh key)")
    return name


@dataclass(frozen=True)
class Keys:
    """The keys of device ``name``."""

    name: str

    def __post_init__(self):
        check_name(self.name)

    @property
    def heights(self) -> str:
        """Measured heights of every pin (best effort, real-time priority)."""
        return f"{PREFIX}/{self.name}/state/heights"

    @property
    def touch(self) -> str:
        """The touches this device owns (best effort, real-time priority)."""
        return f"{PREFIX}/{self.name}/state/touch"

    @property
    def status(self) -> str:
        """Status, JSON (reliable)."""
        return f"{PREFIX}/{self.name}/state/status"

    @property
    def environment(self) -> str:
        """The environment model the device estimated of what its pins press against."""
        return f"{PREFIX}/{self.name}/state/environment"

    @property
    def shape(self) -> str:
        """Commands: a shape to display (reliable)."""
        return f"{PREFIX}/{self.name}/cmd/shape"

    @property
    def mode(self) -> str:
        """Commands: the surface's mode, display or off (JSON, reliable)."""
        return f"{PREFIX}/{self.name}/cmd/mode"

    @property
    def touch_cmd(self) -> str:
        """Commands: presses to render, a coordinator's (best effort)."""
        return f"{PREFIX}/{self.name}/cmd/touch"

    @property
    def scene(self) -> str:
        """A teleoperation remote's scene: poses, its pins' heights and forces (JSON, best effort)."""
        return f"{PREFIX}/{self.name}/state/scene"

    @property
    def carriage_cmd(self) -> str:
        """Commands: move a teleoperation remote's carriage (JSON, reliable)."""
        return f"{PREFIX}/{self.name}/cmd/carriage"

    @property
    def capabilities(self) -> str:
        """Queryable: size, stroke, pitch, period, wire version and keys (JSON)."""
        return f"{PREFIX}/{self.name}/capabilities"

    @property
    def stats(self) -> str:
        """Queryable: receive counters, owned and mirrored touches, latency events (JSON)."""
        return f"{PREFIX}/{self.name}/stats"

    @property
    def alive(self) -> str:
        """Liveliness token while the node runs."""
        return f"{PREFIX}/{self.name}/alive"


#: The quality of service of each key's publisher, by the key's last part(s).
QOS = {
    "state/heights": {"reliable": False, "priority": "REAL_TIME", "express": True, "congestion": "DROP"},
    "state/touch": {"reliable": False, "priority": "REAL_TIME", "express": True, "congestion": "DROP"},
    "state/status": {"reliable": True, "priority": "DATA", "express": False, "congestion": "BLOCK"},
    "state/environment": {"reliable": True, "priority": "DATA_HIGH", "express": False, "congestion": "BLOCK"},
    "cmd/shape": {"reliable": True, "priority": "INTERACTIVE_HIGH", "express": False, "congestion": "BLOCK"},
    "cmd/mode": {"reliable": True, "priority": "INTERACTIVE_HIGH", "express": False, "congestion": "BLOCK"},
    "cmd/touch": {"reliable": False, "priority": "REAL_TIME", "express": True, "congestion": "DROP"},
    "state/scene": {"reliable": False, "priority": "DATA_LOW", "express": False, "congestion": "DROP"},
    "cmd/carriage": {"reliable": True, "priority": "INTERACTIVE_HIGH", "express": False, "congestion": "BLOCK"},
}


def close_session(session, declared: list, stop=None, thread=None) -> None:
    """Stop a worker (set ``stop``, join ``thread``; either may be ``None``), withdraw what was
    declared on ``session`` (publishers, subscribers, queryables, tokens; ``declared`` is
    emptied) and close it. ``session`` may be ``None`` (already closed)."""
    if stop is not None:
        stop.set()
    if thread is not None:
        thread.join(timeout=2.0)
    if session is None:
        return
    for d in declared:
        try:
            d.undeclare()
        except Exception:  # noqa: BLE001 - a session closing under us; close() below ends it anyway
            pass
    declared.clear()
    session.close()


def publisher(session, key: str):
    """A publisher on ``key`` with its QoS (:data:`QOS`, by the key's ending)."""
    import zenoh

    ending = "/".join(key.split("/")[-2:])
    if ending not in QOS:
        raise ValueError(f"key {key!r} has no QoS: its ending must be one of {', '.join(QOS)}")
    q = QOS[ending]
    return session.declare_publisher(
        key, congestion_control=getattr(zenoh.CongestionControl, q["congestion"]),
        priority=getattr(zenoh.Priority, q["priority"]), express=q["express"],
        reliability=zenoh.Reliability.RELIABLE if q["reliable"] else zenoh.Reliability.BEST_EFFORT)


#: Where a peer listens when no endpoint is given: loopback, a free port.
DEFAULT_LISTEN = "tcp/127.0.0.1:0"

_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|ws|unixsock-stream)/\S+$")


@dataclass
class NetConfig:
    """How a node reaches others: Zenoh ``mode`` (``peer``, or ``client`` through a router),
    the endpoints it ``listen``s on and those it ``connect``s to (``tcp/127.0.0.1:7447``);
    multicast scouting stays off unless ``multicast`` (loopback tests must not find strangers)."""

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast: bool = False

    def __post_init__(self):
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"zenoh mode {self.mode!r} is not one of peer, client, router")
        for endpoint in [*self.listen, *self.connect]:
            if not _ENDPOINT.match(endpoint):
                raise ValueError(f"endpoint {endpoint!r} is not understood: write PROTOCOL/ADDRESS:PORT, e.g. "
                                 "tcp/127.0.0.1:7447")
        if self.mode == "client" and not self.connect:
            raise ValueError("zenoh mode client needs --connect ENDPOINT (a router's)")

    def zenoh(self):
        """The :class:`zenoh.Config`."""
        import zenoh

        config = zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        if self.mode != "client":
            # A peer listens somewhere even when not told, so that others (told of it by gossip)
            # can reach it: peers do not forward for each other.
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen) or [DEFAULT_LISTEN]))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        return config

    def open(self):
        """Open a Zenoh session with this configuration (close it with ``session.close()``)."""
        import zenoh

        try:
            return zenoh.open(self.zenoh())
        except zenoh.ZError as e:
            raise ValueError(f"cannot open a Zenoh session (listen {self.listen}, connect {self.connect}): {e}") from None


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a port free now on ``host`` (for tests and ``dclay link``)."""
    import socket

    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"
