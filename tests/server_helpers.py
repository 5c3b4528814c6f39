"""Helpers shared by the server's tests."""

import contextlib
import json
import select
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path


def wait_for(predicate, client, seconds=15.0):
    """Poll telemetry until ``predicate(frame)`` holds; returns the last frame."""
    deadline = time.monotonic() + seconds
    while True:
        frame = client.get("/api/telemetry").json()
        if predicate(frame) or time.monotonic() > deadline:
            return frame
        time.sleep(0.1)


def receive_frame(ws) -> dict:
    """The next WebSocket frame of a test client's session as a dict: JSON text as it is, binary
    telemetry decoded (``protocol.decode_server_message``)."""
    from starlette.websockets import WebSocketDisconnect

    from digital_clay.server.protocol import decode_server_message

    message = ws.receive()
    for key in ("bytes", "text"):
        if message.get(key) is not None:
            return decode_server_message(message[key])
    raise WebSocketDisconnect(code=message.get("code", 1000), reason=message.get("reason", ""))


def receive_until(ws, kind, limit=400):
    """Read WebSocket frames until one of type ``kind`` (fails after ``limit`` frames)."""
    for _ in range(limit):
        frame = receive_frame(ws)
        if frame["type"] == kind:
            return frame
    raise AssertionError(f"no {kind} frame")


# --- a served device on a serial link: `dclay emulate --pty` behind `dclay serve` -------------

DCLAY = Path(sys.executable).with_name("dclay")


class Emulated:
    """``dclay emulate --pty ARGS`` and ``dclay serve --device serial:PATH`` on it: ``emulator``
    (its process), ``path`` (the pty), ``server`` (a ServerProcess) and ``url``."""

    def __init__(self, emulator: subprocess.Popen, path: str, server):
        self.emulator, self.path, self.server, self.url = emulator, path, server, server.url

    def request(self, method: str, path: str, body=None) -> tuple[int, dict]:
        """An HTTP request to the server; its status and JSON answer."""
        data = None if body is None else json.dumps(body).encode()
        headers = {"content-type": "application/json"} if data is not None else {}
        req = urllib.request.Request(self.url.rstrip("/") + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=30) as answer:
                raw = answer.read()
                return answer.status, json.loads(raw) if answer.headers.get_content_type() == "application/json" else {}
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                return e.code, json.loads(raw)
            except ValueError:
                return e.code, {"message": raw.decode(errors="replace")}

    def telemetry(self) -> dict:
        status, frame = self.request("GET", "/api/telemetry")
        assert status == 200, frame
        return frame

    def wait_for(self, predicate, seconds: float = 15.0) -> dict:
        """Poll telemetry until ``predicate(frame)`` holds; returns the last frame."""
        deadline = time.monotonic() + seconds
        while True:
            frame = self.telemetry()
            if predicate(frame) or time.monotonic() > deadline:
                return frame
            time.sleep(0.1)

    def stall_host(self, seconds: float) -> None:
        """Stop the server's process for ``seconds`` (SIGSTOP, SIGCONT): its loop feeds the
        device nothing meanwhile, as a host that hangs."""
        self.server.proc.send_signal(signal.SIGSTOP)
        try:
            time.sleep(seconds)
        finally:
            self.server.proc.send_signal(signal.SIGCONT)

    def stop_emulator(self) -> tuple[int, str]:
        """Ctrl-C the emulator (SIGINT); its exit code and what it printed on stderr."""
        if self.emulator.poll() is None:
            self.emulator.send_signal(signal.SIGINT)
        try:
            _, err = self.emulator.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            self.emulator.kill()
            _, err = self.emulator.communicate()
        return self.emulator.returncode, err


def start_emulator(*args: str, timeout_s: float = 30.0) -> tuple[subprocess.Popen, str]:
    """``dclay emulate --pty ARGS``; the process and the pty path it printed first."""
    emulator = subprocess.Popen([str(DCLAY), "emulate", "--pty", *args], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    ready, _, _ = select.select([emulator.stdout], [], [], timeout_s)
    path = emulator.stdout.readline().strip() if ready else ""
    if not path.startswith("/dev/"):
        emulator.send_signal(signal.SIGINT)
        _, err = emulator.communicate(timeout=15)
        raise RuntimeError(f"dclay emulate --pty printed no port ({path!r}): {err}")
    return emulator, path


@contextlib.contextmanager
def emulated_server(*emulate_args: str):
    """An emulator and a server on it (see :class:`Emulated`); both are stopped with Ctrl-C
    (SIGINT) on leaving, whatever happened."""
    from digital_clay.server.process import ServerProcess

    emulator, path = start_emulator(*emulate_args)
    server = None
    try:
        server = ServerProcess("--device", f"serial:{path}").start()
        yield Emulated(emulator, path, server)
    finally:
        if server is not None:
            if server.proc.poll() is None:
                server.proc.send_signal(signal.SIGCONT)  # in case a stall was under way
            server.stop()
        if emulator.poll() is None:
            emulator.send_signal(signal.SIGINT)
            try:
                emulator.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                emulator.kill()
                emulator.communicate()


def served_fixtures(seed: int, **open_kw):
    """Module-scoped ``service`` (a started :class:`DeviceService` of the simulated 5×5 with
    ``seed``; ``open_kw`` go to :meth:`DeviceService.open`) and ``client`` (a test client of its
    app) fixtures. Assign both at module level: ``service, client = served_fixtures(3)``."""
    import pytest
    from fastapi.testclient import TestClient

    from digital_clay.server import DeviceService, create_app

    @pytest.fixture(scope="module")
    def service():
        svc = DeviceService.open("sim", seed=seed, **open_kw)
        svc.start()
        yield svc
        svc.stop()

    @pytest.fixture(scope="module")
    def client(service):
        with TestClient(create_app(service)) as c:
            yield c

    return service, client
