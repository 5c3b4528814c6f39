"""Starting served devices on Zenoh as child processes: ``dclay link`` (two mirrored twins),
``dclay tiles`` (tiles and their coordinator), and the helpers the benchmark and tests share.
Every child is stopped (Ctrl-C, then killed if it does not exit) however the parent ends."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from .session import Keys, NetConfig, free_endpoint
from . import wire


def parse_size(text: str, option: str) -> tuple[int, int]:
    """``"ROWSxCOLS"`` as ``(rows, cols)``, each in [1, 1000]; ``ValueError`` naming ``option``."""
    try:
        rows, cols = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"{option} {text!r} is not ROWSxCOLS, e.g. 2x2") from None
    if not (1 <= rows <= 1000 and 1 <= cols <= 1000):
        raise ValueError(f"{option} {text!r}: rows and columns must be in [1, 1000]")
    return rows, cols


def _die_with_parent() -> None:
    """In a child before it runs: ask Linux to send it SIGTERM (a clean stop for ``dclay
    serve``) when its parent dies, so that no tile or served twin outlives a killed parent; and
    take Ctrl-C's default back. A parent that ignores SIGINT passes that on through exec, and
    Python then installs no KeyboardInterrupt: ``dclay link`` and ``dclay router`` would never
    stop on the SIGINT that :meth:`Child.stop` sends."""
    import ctypes

    signal.signal(signal.SIGINT, signal.SIG_DFL)
    PR_SET_PDEATHSIG = 1
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


class Child:
    """``python -m digital_clay.cli ARGS`` in a child process; its output is read by a thread
    and :meth:`wait_for` waits for a line containing a text. Stopped with SIGINT, then SIGKILL
    after a grace time; on Linux it is sent SIGTERM if its parent dies first."""

    def __init__(self, *args: str, label: str = "child"):
        import queue
        import threading

        self.label = label
        self.args = args
        self.proc = subprocess.Popen([sys.executable, "-m", "digital_clay.cli", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1,
                                     preexec_fn=_die_with_parent if sys.platform == "linux" else None)
        self.lines: list[str] = []
        self._queue: queue.Queue = queue.Queue()
        self._seen = 0
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            self._queue.put(line)
        self._queue.put(None)

    def wait_for(self, text: str, timeout_s: float = 60.0) -> str:
        """The first line not yet waited for that contains ``text``; ``RuntimeError`` with the
        output if the child ends or ``timeout_s`` passes first."""
        import queue

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._queue.get(timeout=max(0.0, min(0.5, deadline - time.monotonic())))
            except queue.Empty:
                continue
            if line is None:
                break
            if text in line:
                return line
        self.stop(grace_s=15.0)
        raise RuntimeError(f"{self.label} did not print {text!r} within {timeout_s:g} s; its output:\n"
                           + "".join(self.lines[-40:]))

    @property
    def url(self) -> str:
        """The URL a ``dclay serve`` or ``dclay tiles`` child printed."""
        for line in self.lines:
            if line.startswith("Digital Clay is serving"):
                return line.split("serving", 1)[1].split()[0]
        raise RuntimeError(f"{self.label} has not printed its URL")

    def kill(self) -> None:
        """SIGKILL: the process dies at once, as on a crash."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self, grace_s: float = 10.0) -> int:
        """Ctrl-C it and wait, then kill it if it is still there; its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode


def serve_child(name: str, *extra: str, port: int = 0, label: str | None = None) -> Child:
    """``dclay serve --net-name NAME EXTRA`` started; returns once it serves."""
    child = Child("serve", "--port", str(port), "--net-name", name, *extra, label=label or f"dclay serve {name}")
    child.wait_for("serving")
    return child


def query(session, key: str, timeout_s: float = 2.0) -> dict | None:
    """The JSON body of the first reply to a query on ``key``, or None."""
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            try:
                return wire.decode(reply.ok.payload.to_bytes()).body
            except wire.WireError:
                continue
    return None


def wait_idle(remote, timeout_s: float = 30.0) -> None:
    """Wait until a served device's refresh is over (``busy`` false)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not remote.telemetry()["busy"]:
            return
        time.sleep(0.1)
    raise TimeoutError(f"the device at {remote.url} still refreshes after {timeout_s:g} s")


def start_link(a: str, b: str, device: str = "sim", ports: tuple[int, int] = (0, 0), endpoint: str | None = None,
               delay_ms: float = 0.0, loss: float = 0.0, seed: int = 0,
               remote_spring: float | None = None) -> tuple[Child, Child, str]:
    """A and B served, A listening on ``endpoint`` and B connecting to it, each mirroring the
    other, the shim's delay and loss on what each receives. Returns both and the endpoint.
    With ``remote_spring`` (N/m): the force half instead — B's twin has that spring on every
    pin (engaged at 20 mm), B pushes the pin of A's touch into it with A's force and
    publishes the fitted model, and A renders it (A does not mirror B)."""
    Keys(a), Keys(b)
    if a == b:
        raise ValueError(f"the two devices need different names, got {a!r} twice")
    endpoint = endpoint or free_endpoint()
    NetConfig(listen=[endpoint])
    shim = []
    if delay_ms:
        shim += ["--link-delay-ms", str(delay_ms)]
    if loss:
        shim += ["--link-loss", str(loss)]
    role_a = ["--mirror", b] if remote_spring is None else ["--render-environment", b]
    role_b = [] if remote_spring is None else ["--remote-environment", "--environment-spring", str(remote_spring)]
    first = serve_child(a, "--device", device, "--listen", endpoint, *role_a, "--seed", str(seed), *shim,
                        port=ports[0])
    try:
        second = serve_child(b, "--device", device, "--connect", endpoint, "--mirror", a, "--seed",
                             str(seed + 1), *role_b, *shim, port=ports[1])
    except BaseException:
        first.stop()
        raise
    return first, second, endpoint


def run_link(a: str, b: str, device: str = "sim", ports: tuple[int, int] = (8765, 8766), endpoint: str | None = None,
             delay_ms: float = 0.0, loss: float = 0.0, remote_spring: float | None = None) -> int:
    """``dclay link A B``: serve both until Ctrl-C (``remote_spring``: the force half, see
    :func:`start_link`)."""
    first, second, endpoint = start_link(a, b, device, ports, endpoint, delay_ms, loss, remote_spring=remote_spring)
    what = ("a press on one shows on the other" if remote_spring is None else
            f"a press on {a} drives {b}'s pins into its {remote_spring:g} N/m spring and {a} renders what {b} fits")
    print(f"dclay link: {a} at {first.url}, {b} at {second.url} (Zenoh {endpoint}); {what}. Ctrl-C stops.",
          flush=True)
    try:
        while first.proc.poll() is None and second.proc.poll() is None:
            time.sleep(0.5)
        print("dclay link: a device stopped; stopping the other", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        second.stop()
        first.stop()
