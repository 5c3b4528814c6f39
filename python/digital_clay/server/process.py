"""``dclay serve`` in a child process: for notebooks, benchmarks and tests that want a real
server on this machine.

    with ServerProcess() as server:
        RemoteDevice(server.url).display(...)
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from typing import IO, cast


class ServerProcess:
    """``dclay serve --port 0 ARGS`` (a free port) started on entry and stopped with Ctrl-C
    (SIGINT) on exit; ``url`` is the address it printed, ``output`` what it printed after.
    ``command`` replaces ``dclay serve`` (``["/path/to/dclay", "demo"]``: another installation's
    command, or the demo)."""

    def __init__(self, *args: str, timeout_s: float = 60.0, command: tuple[str, ...] | None = None,
                 cwd: str | None = None):
        self.args = args
        self.timeout_s = timeout_s
        self.command = command or (sys.executable, "-m", "digital_clay.cli", "serve")
        self.cwd = cwd
        self.proc: subprocess.Popen[str] | None = None
        self.url = ""
        self.output = ""

    def start(self) -> "ServerProcess":
        """Start the server and wait until it is listening."""
        self.proc = subprocess.Popen([*self.command, "--port", "0", *self.args], cwd=self.cwd,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            line = cast(IO[str], self.proc.stdout).readline()
            if not line:
                break
            if "serving" in line:
                self.url = line.split("serving", 1)[1].split()[0]
                return self
        self.proc.kill()
        raise RuntimeError(f"{' '.join(self.command)} did not start: {cast(IO[str], self.proc.stdout).read()}")

    def stop(self) -> int:
        """Ctrl-C the server; returns its exit code."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        code = self.proc.wait(timeout=30)
        self.output = cast(IO[str], self.proc.stdout).read()
        return code

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
