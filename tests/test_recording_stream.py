"""Recordings that stream to disk as they are taken: a killed process loses at most the last
chunk, and the run's events and the device's faults travel with the ticks."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import digital_clay as dc
from digital_clay import _core, load_recording
from digital_clay._devices import load_device_text


def test_a_recording_killed_mid_run_reads_back_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "run.arrows"
    script = (
        "import digital_clay as dc, numpy as np, time\n"
        "d = dc.Device.simulated(rows=3, cols=3)\n"
        "d.start_realtime(60, record_seconds=0)\n"
        f"d.start_recording(path={str(path)!r}, chunk_s=0.25)\n"
        "d.display(np.full((3, 3), 0.02))\n"
        "print('recording', flush=True)\n"
        "time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "recording"
    started = time.time()
    time.sleep(1.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    ran = time.time() - started
    rec = load_recording(path)
    t = rec["time_s"]
    # At most the last chunk (0.25 s) and the one being written are missing, and no tick is
    # missing inside: the wall-clock loop may skip periods under load, and each skip is counted
    # in the `skipped` column of the tick that advanced the twin over it (the tick after the
    # late one, whose own time is read before that advance), so every step is explained: the
    # twin covers the skipped periods, up to its catch-up limit (beyond it, slow motion).
    assert t[-1] - t[0] >= ran - 0.25 - 0.35, (t[-1] - t[0], ran)
    period = rec.meta["period_s"]
    covered = np.minimum(1 + rec["skipped"][:-1], _core.MAX_CATCH_UP_TICKS)
    np.testing.assert_allclose(np.diff(t), period * covered, atol=1e-9)
    assert rec.meta["chunks_lost"] <= 1
    events = [e["event"] for e in rec.meta["events"]]
    assert "display" in events and "chunk" in events
    assert rec["sensor_height_m"].shape[1] == 9


def test_a_disk_slow_to_sync_delays_the_file_and_loses_no_tick(tmp_path, monkeypatch):
    # A sync slower than a chunk (0.35 s against 0.25 s) once filled the loop's recorder while
    # the one thread that swapped it also waited on the disk, and hundreds of ticks a chunk were
    # dropped: the swap now runs on its own grid and the writes queue behind it.
    import digital_clay.recording as recording_module

    sync = recording_module.os.fsync

    def slow_sync(fd):
        time.sleep(0.35)
        sync(fd)

    monkeypatch.setattr(recording_module.os, "fsync", slow_sync)
    dev = dc.Device.simulated(rows=3, cols=3)
    dev.start_realtime(30, record_seconds=0)
    try:
        dev.start_recording(path=tmp_path / "slow.arrows", chunk_s=0.25)
        time.sleep(2.0)
        rec = dev.stop_recording()
    finally:
        dev.stop_realtime()
    chunks = [e for e in rec.meta["events"] if e["event"] == "chunk"]
    assert sum(c["dropped_ticks"] for c in chunks) == 0, chunks
    assert len(chunks) >= 7 and rec.meta["chunks_lost"] == 0
    covered = np.minimum(1 + rec["skipped"][:-1], _core.MAX_CATCH_UP_TICKS)
    np.testing.assert_allclose(np.diff(rec["time_s"]), rec.meta["period_s"] * covered, atol=1e-9)


def test_a_stream_that_cannot_be_written_says_so_when_stopped_and_the_device_carries_on(tmp_path, monkeypatch):
    from digital_clay.recording import RecordingStream

    def full_disk(self, columns, events=()):
        raise OSError(28, "No space left on device")

    dev = dc.Device.simulated(rows=2, cols=2)
    dev.start_recording(path=tmp_path / "full.arrows", chunk_s=0.05)
    monkeypatch.setattr(RecordingStream, "append", full_disk)
    dev.run(0.2)
    time.sleep(0.2)
    with pytest.raises(OSError, match=r"full\.arrows could not be written .*No space left"):
        dev.stop_recording()
    monkeypatch.undo()
    dev.start_recording(path=tmp_path / "next.arrows", chunk_s=0.05)
    dev.run(0.1)
    assert len(dev.stop_recording()) == 100


def test_a_streamed_recording_carries_the_faults_a_serial_device_reported(tmp_path):
    text, origin = load_device_text("gt-5x5")
    em = _core.Emulator(text, origin, 1, 2, 0)
    try:
        dev = dc.Device.serial(em.path, rows=1, cols=2, check=False)
        path = tmp_path / "link.arrows"
        dev.start_recording(path=path, chunk_s=0.1)
        em.inject(railed_pin=1)
        dev.run(0.3)
        rec = dev.stop_recording()
    finally:
        em.stop()
    faults = [e for e in rec.meta["events"] if e["event"] == "device_fault"]
    assert any("rail" in f["fault"] for f in faults), rec.meta["events"]
    assert len(rec) >= 250
    assert np.all(np.isfinite(rec["sensor_height_m"]))


def test_bad_recording_files_and_a_second_stream_say_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_recording(tmp_path / "none.arrows")
    junk = tmp_path / "junk.arrows"
    junk.write_bytes(b"\xff\xff\xff\xffnot arrow at all")
    with pytest.raises(ValueError, match="not a readable recording stream"):
        load_recording(junk)
    dev = dc.Device.simulated()
    dev.start_recording(path=tmp_path / "a.arrows", chunk_s=0.1)
    with pytest.raises(RuntimeError, match="already streaming"):
        dev.start_recording(path=tmp_path / "b.arrows")
    dev.run(0.2)
    assert len(dev.stop_recording()) == 200


def test_a_server_killed_while_recording_leaves_its_recording_readable(tmp_path):
    import json as _json
    import urllib.request

    from digital_clay.server.process import ServerProcess

    server = ServerProcess("--record-dir", str(tmp_path)).start()
    try:
        req = urllib.request.Request(server.url.rstrip("/") + "/api/recording/start", method="POST")
        with urllib.request.urlopen(req, timeout=10) as r:
            started = _json.loads(r.read())["result"]
        time.sleep(2.6)
        server.proc.send_signal(signal.SIGKILL)
        server.proc.wait(timeout=10)
    finally:
        if server.proc.poll() is None:
            server.proc.kill()
    rec = load_recording(started["path"])
    # Chunks of 1 s: the killed server loses at most the chunk it was taking.
    assert rec["time_s"][-1] - rec["time_s"][0] >= 1.0
    assert rec.meta["device"] == "gt-5x5"
