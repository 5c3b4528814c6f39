"""Digital Clay devices on Eclipse Zenoh (``docs/network.md``): the key layout and QoS
(:mod:`.session`), the binary payloads (:mod:`.wire`), a served device's node
(:mod:`.node`: state out, commands in, mirrored touches), tiles composed into one array
(:mod:`.tiles`), and the latency / failure benchmark (:mod:`.bench`).

The network never enters the 1 kHz loop: nodes read its lock-free snapshot on their own
thread and hand commands to the server's event loop, which reaches the loop through its
lock-free queues.
"""

from .session import QOS, Keys, NetConfig
from .wire import WIRE_VERSION, Counters, ForeignVersion, WireError

__all__ = ["Keys", "NetConfig", "QOS", "WIRE_VERSION", "Counters", "WireError", "ForeignVersion"]
