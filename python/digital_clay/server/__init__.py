"""The network face of a device: HTTP + WebSocket API and the browser UI (``dclay serve``).

The server runs in the same process as the device's loop but never inside it: uvicorn's event
loop calls :class:`DeviceService`, which talks to the loop through lock-free queues and reads
its lock-free snapshot.
"""

from __future__ import annotations

import ipaddress
import socket

from .app import STATIC_DIR, create_app
from .service import DeviceService

__all__ = ["DeviceService", "create_app", "serve", "is_loopback", "STATIC_DIR"]


def is_loopback(host: str) -> bool:
    """Whether ``host`` only reaches this machine (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def serve(device: str = "sim", host: str = "127.0.0.1", port: int = 8765, token: str | None = None,
          allowed_origins: tuple[str, ...] = (), record_limit_s: float = 60.0, seed: int = 0,
          rows: int | None = None, cols: int | None = None, on_ready=None, record_dir: str | None = None,
          attach=None, service: DeviceService | None = None, twin: str | None = None) -> None:
    """Run the server until interrupted (Ctrl-C / SIGTERM), then stop the loop with the device
    in its safe state. ``device`` is ``sim``, a device name (``gt-100x100``) or
    ``serial:PATH`` (see :meth:`DeviceService.open`; ``rows``/``cols`` default to its device
    file's). Any host that is not loopback needs a ``token``. ``port=0`` picks a free port;
    ``on_ready(url)`` is called once it is listening. ``attach(service, loop)``, if given, is
    called on the server's event loop before it listens (e.g. to put the device on Zenoh,
    :mod:`digital_clay.net`) and returns a callable called at shutdown. ``service`` serves an
    existing :class:`DeviceService` instead of opening ``device``; ``twin`` gives a simulated
    device's twin a device file of its own."""
    import uvicorn

    if not is_loopback(host) and not token:
        raise ValueError(f"--host {host} reaches other machines: give --token TOKEN (every request must then "
                         "carry it), or bind 127.0.0.1")
    if not 0 <= port <= 65535:
        raise ValueError(f"--port {port} must be in [0, 65535]")
    if not 1.0 <= record_limit_s <= 3600.0:
        raise ValueError(f"--record-limit {record_limit_s}: record_limit_s must be in [1, 3600] s")
    if port == 0:
        with socket.socket() as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
    if service is None:
        service = DeviceService.open(device, rows=rows, cols=cols, seed=seed, record_limit_s=record_limit_s,
                                     record_dir=record_dir, twin=twin)
    hosts = None
    if is_loopback(host):
        names = {host if ":" not in host else f"[{host}]", "127.0.0.1", "localhost", "[::1]"}
        hosts = tuple(f"{name}:{port}" for name in names)
    app = create_app(service, token=token, allowed_origins=allowed_origins, allowed_hosts=hosts)
    # uvicorn's own WebSocket limit sits above ours, so that an oversized message gets our error
    # frame (and only a grossly oversized one closes the connection).
    config = uvicorn.Config(app, host=host, port=port, log_level="warning", ws_max_size=4 * 1024 * 1024,
                            lifespan="off")
    server = uvicorn.Server(config)
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{port}/" + (f"?token={token}" if token else "")
    service.start()
    try:
        if on_ready is not None:
            import threading

            def announce():
                import time

                while not server.started and not server.should_exit:
                    time.sleep(0.05)
                if server.started:
                    on_ready(url)

            threading.Thread(target=announce, daemon=True).start()
        if attach is None:
            server.run()
        else:
            import asyncio

            async def attached():
                detach = attach(service, asyncio.get_running_loop())
                try:
                    await server.serve()
                finally:
                    detach()

            asyncio.run(attached())
    finally:
        service.stop()
