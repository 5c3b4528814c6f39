"""The recording level: what a served recording keeps (every channel on a small array, only
what a replay draws on a large one, at a rate within :data:`RECORD_BYTES_PER_S`), recording to
a stream in the record folder, converting a finished stream to Parquet for download, and
reading an uploaded recording as frames for a replay.

Reads ``device``, ``record_dir``, ``record_limit_s`` and ``_record_dir_chosen``; writes
``recording_cost``, ``_recording_path``, ``_recording_since``, ``_recordings_started``,
``_last_recording`` and ``_last_recording_s`` (telemetry reports the recording from them).
:meth:`RecordingService.replay` touches no state (it may run off the event loop).
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path
from typing import BinaryIO

import numpy as np

from .core import CONTACT_TRUE_N, RequestError, upload_name

#: The most a served recording takes per second, bytes: a large array records one tick in as
#: many as keeps it under this (the page shows the rate before a recording starts).
RECORD_BYTES_PER_S = 8 << 20
#: Arrays with more pins than this record only what a replay shows, beside the per-pin columns.
RECORD_ALL_CHANNELS_PINS = 400
#: The controller channels a large array's recording keeps (those the page's replay draws).
REPLAY_CHANNELS = ("display_target_m", "force_estimate_ekf_n", "hot_area")


class RecordingService:
    """Recording and replay (a mixin of :class:`~digital_clay.server.service.DeviceService`)."""

    # --- recording -------------------------------------------------------------------------

    def _configure_recording(self) -> dict:
        """Choose what a served recording keeps: every channel on a small array; on a large one
        only what a replay draws, and one tick in as many as keeps it within
        :data:`RECORD_BYTES_PER_S`. Returns the device's recording cost."""
        names = self.device.signal_names
        channels = None
        if self.device.pins > RECORD_ALL_CHANNELS_PINS:
            channels = [c for c in REPLAY_CHANNELS if c in names]
        cost = self.device.configure_recording(channels=channels)
        every = max(1, math.ceil(cost["bytes_per_s"] / RECORD_BYTES_PER_S))
        return self.device.configure_recording(channels=channels, every=every) if every > 1 else cost

    def start_recording(self) -> dict:
        """Record from now, up to the record limit, streaming to a file in the record folder
        (the loop runs on throughout; memory stays at a few chunks whatever the length). The
        server stops it at the limit (:meth:`stop_recording_at_limit`)."""
        if self._recording_since is not None:
            raise RequestError("a recording is already under way: stop it first", kind="unavailable", status=409)
        self.check_running()
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self._recordings_started += 1  # the file names a recording apart from any other, even in one second
        self._recording_path = self.record_dir / f"recording-{stamp}-{self._recordings_started}.arrows"
        self.device.start_recording(path=self._recording_path, chunk_s=1.0)
        self._recording_since = time.monotonic()
        cost = self.recording_cost
        started = {"limit_s": self.record_limit_s, "file": self._recording_path.name,
                   "rate_hz": cost["rate_hz"], "bytes_per_s": cost["bytes_per_s"]}
        if self._record_dir_chosen:  # the operator's own folder; a temporary one is nobody's business
            started["path"] = str(self._recording_path)
        return started

    def stop_recording(self) -> Path:
        """End the recording (at once: its last chunk is written and its file closed); returns
        the streamed file, to keep for download with :meth:`keep_recording`."""
        if self._recording_since is None:
            raise RequestError("no recording is under way: start one first", kind="unavailable", status=409)
        self.check_running()
        path = self.device.stop_streaming()
        self._recording_since = None
        return path

    def stop_recording_at_limit(self, stream: Path) -> Path | None:
        """End the recording streaming to ``stream`` if it is still the one under way (its
        record limit reached); ``None`` if it was stopped (and perhaps another started) since."""
        if self._recording_since is None or self._recording_path != stream:
            return None
        return self.stop_recording()

    @property
    def recording_stream(self) -> Path | None:
        """The file the recording under way streams to, or ``None``."""
        return self._recording_path if self._recording_since is not None else None

    def keep_recording(self, stream: Path) -> dict:
        """Convert a finished stream to Parquet for download, a chunk at a time (slow for a long
        one: call it off the event loop), keeping the record limit; returns its ``ticks`` and
        ``bytes``. In a temporary record folder the stream is removed once converted."""
        from ...recording import stream_to_parquet

        cost = self.recording_cost
        if stream.stat().st_size == 0:  # the loop ran no tick while recording
            return {"ticks": 0, "bytes": 0}
        limit = int(round(self.record_limit_s * cost["rate_hz"]))
        out = stream.with_suffix(".parquet")
        ticks = stream_to_parquet(stream, out, max_ticks=limit)
        # The new file is the one to download before the old one goes: a download asked for
        # meanwhile finds one of them (see :meth:`open_last_recording`).
        previous, self._last_recording = self._last_recording, out
        self._last_recording_s = ticks / cost["rate_hz"]
        if not self._record_dir_chosen:
            for leftover in (stream, stream.with_name(stream.name + ".events.jsonl"), previous):
                if leftover is not None and leftover != out:
                    leftover.unlink(missing_ok=True)
        return {"ticks": ticks, "bytes": out.stat().st_size}

    def replay(self, data: bytes, name: str | None = None, rate_hz: float = 30.0) -> dict:
        """A recording (Parquet bytes, as :meth:`Recording.save` writes them) as frames for a
        replay: at most ``rate_hz`` per second of recording time (fewer for a long one, at most
        :data:`~digital_clay.server.protocol.MAX_REPLAY_FRAMES`), with each frame's time (s),
        heights and displayed target (mm, null where none), force (N: the true force in
        simulation, else the EKF estimate), contact and hot area, flat row-major. Touches no
        device state, so it may run off the event loop."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        from ...recording import FORMAT
        from ..protocol import MAX_REPLAY_FRAMES

        label = upload_name(name, "recording")
        if not data:
            raise RequestError(f"{label} is empty")
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 60.0):
            raise RequestError(f"rate_hz = {rate_hz} must be in [1, 60]")
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "replay.parquet"
            path.write_bytes(data)
            try:
                schema = pq.read_schema(path)
            except (pa.ArrowInvalid, OSError):
                raise RequestError(f"{label} is not a Parquet file; a replay takes a recording saved by "
                                   "Digital Clay (Download (Parquet))") from None
            meta = schema.metadata or {}
            if meta.get(b"format") != FORMAT.encode():
                raise RequestError(f"{label} is a Parquet file but not a Digital Clay recording")
            info = json.loads(meta.get(b"meta", b"{}"))
            rows, cols = info.get("rows"), info.get("cols")
            if (rows, cols) != (self.device.rows, self.device.cols):
                raise RequestError(f"{label} was recorded on a {cols}×{rows} device; this one is "
                                   f"{self.device.cols}×{self.device.rows}")
            wanted = ["time_s", "sensor_height_m", "display_target_m", "contact_force_n", "force_estimate_ekf_n",
                      "hot_area"]
            present = [c for c in wanted if c in schema.names]
            if "time_s" not in present or "sensor_height_m" not in present:
                raise RequestError(f"{label} has no time_s or sensor_height_m column")
            table = pq.read_table(path, columns=present)

        def column(name):
            if name not in table.column_names:
                return None
            col = table.column(name).combine_chunks()
            if pa.types.is_fixed_size_list(col.type):
                return col.flatten().to_numpy().reshape(len(col), col.type.list_size)
            return col.to_numpy()

        time_s = column("time_s")
        if len(time_s) == 0:
            raise RequestError(f"{label} holds no ticks")
        duration = float(time_s[-1] - time_s[0])
        rate = min(rate_hz, MAX_REPLAY_FRAMES / max(duration, 1e-9))
        grid = time_s[0] + np.arange(0.0, duration + 0.5 / rate, 1.0 / rate)
        pick = np.unique(np.clip(np.searchsorted(time_s, grid), 0, len(time_s) - 1))
        heights = column("sensor_height_m")[pick]
        target = column("display_target_m")
        force = column("contact_force_n")
        if force is None or not np.all(np.isfinite(force[pick])):
            force = column("force_estimate_ekf_n")
        force = np.zeros_like(heights) if force is None else force[pick]
        hot = column("hot_area")

        def mm(values):
            return [[None if not math.isfinite(v) else round(v * 1e3, 3) for v in row] for row in values.tolist()]

        return {
            "name": label, "rows": rows, "cols": cols, "duration_s": round(duration, 6), "rate_hz": round(rate, 3),
            "ticks": int(len(time_s)),
            "time_s": [round(t, 6) for t in (time_s[pick] - time_s[0]).tolist()],
            "heights_mm": (heights * 1e3).round(3).tolist(),
            "target_mm": mm(target[pick]) if target is not None else [[None] * heights.shape[1]] * len(pick),
            "force_n": np.nan_to_num(force).round(4).tolist(),
            "contact": (np.nan_to_num(force) > CONTACT_TRUE_N).tolist(),
            "hot_area": ((hot[pick] > 0.5) if hot is not None else np.zeros_like(heights, dtype=bool)).tolist(),
        }

    @property
    def last_recording(self) -> Path | None:
        """The last finished recording's Parquet file, if any."""
        return self._last_recording

    def open_last_recording(self) -> BinaryIO | None:
        """The last finished recording's Parquet file, open for reading (``None`` if there is
        none yet). A recording kept meanwhile may remove the file it found: it then opens the
        newer one (an open file stays readable after its removal, so a download under way
        ends whole). A file removed by anything else is a ``RequestError`` (404)."""
        for _ in range(3):
            path = self._last_recording
            if path is None:
                return None
            try:
                return path.open("rb")
            except FileNotFoundError:
                if self._last_recording == path:
                    raise RequestError(f"the last recording's file {path.name} is gone from {path.parent}: "
                                       "record again", kind="unavailable", status=404) from None
        raise RequestError("the last recording was replaced while it was being opened: ask again",
                           kind="unavailable", status=404)
