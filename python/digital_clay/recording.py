"""Recordings: every tick of a run, as columns, saved as Parquet with a schema — or streamed
to disk in chunks while they are taken (:class:`RecordingStream`), so that a process killed
mid-run leaves a file that reads back with at most its last chunk missing."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Generator, Iterable, Mapping

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

#: Schema version written into every file.
FORMAT = "digital-clay-recording/1"
#: The same, for a recording streamed in chunks (an Arrow IPC stream, one batch per chunk).
STREAM_FORMAT = "digital-clay-recording-stream/1"
#: An Arrow IPC stream starts with the continuation marker.
_STREAM_MAGIC = b"\xff\xff\xff\xff"

#: Units of the columns whose names do not end in a unit suffix.
UNITS = {"skipped": "count", "fault": "flag", "spool_opening": "fraction", "row_duty": "fraction",
         "control_mode": "0 open loop, 1 displacement, 2 velocity"}
#: Unit suffixes of column names.
SUFFIXES = (("_m_per_s", "m/s"), ("_pa", "Pa"), ("_n", "N"), ("_m", "m"), ("_s", "s"))


def unit_of(column: str) -> str:
    """The unit of a column, from its name."""
    if column in UNITS:
        return UNITS[column]
    return next((unit for suffix, unit in SUFFIXES if column.endswith(suffix)), "")


class Recording:
    """Recorded ticks. Per-tick columns are 1-D arrays; per-pin columns ``(ticks, pins)`` and
    per-row columns ``(ticks, rows)``. ``meta`` says which device, seed and period."""

    def __init__(self, columns: dict[str, npt.NDArray[np.float64]], meta: dict[str, Any]):
        self.columns = {k: np.asarray(v) for k, v in columns.items()}
        self.meta = dict(meta)

    def __len__(self) -> int:
        return len(self.columns["time_s"])

    def __getitem__(self, name: str) -> npt.NDArray[np.float64]:
        try:
            return self.columns[name]
        except KeyError:
            raise KeyError(f"no column {name!r}; columns: {', '.join(self.columns)}") from None

    def __repr__(self) -> str:
        return f"Recording({len(self)} ticks, {self.meta.get('device')}, columns={list(self.columns)})"

    def pin(self, name: str, x: int, y: int) -> npt.NDArray[np.float64]:
        """One pin's series of a per-pin column."""
        return self[name][:, x + self.meta["cols"] * y]

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write as Parquet (per-pin columns as fixed-size lists), with the metadata and units
        in the schema."""
        path = Path(path)
        table = _table(self.columns, {"format": FORMAT, "meta": json.dumps(self.meta)})
        tmp = path.with_suffix(path.suffix + ".tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)  # a crash mid-write never leaves a half file under the real name
        return path


def _table(columns: Mapping[str, npt.ArrayLike], metadata: dict[str, str]) -> pa.Table:
    """Columns as an Arrow table: per-pin and per-row columns as fixed-size lists, each field
    with its unit."""
    arrays, names = [], []
    for name, values in columns.items():
        values = np.asarray(values, dtype=float)
        if values.ndim == 1:
            arrays.append(pa.array(values))
        else:
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(values.ravel()), values.shape[1]))
        names.append(name)
    fields = [pa.field(n, a.type, metadata={"unit": unit_of(n)}) for n, a in zip(names, arrays)]
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=metadata))


def _columns(table: pa.Table) -> dict[str, npt.NDArray[np.float64]]:
    columns = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            columns[name] = col.flatten().to_numpy().reshape(len(col), col.type.list_size)
        else:
            columns[name] = col.to_numpy()
    return columns


class RecordingStream:
    """A recording written to disk chunk by chunk as it is taken: an Arrow IPC stream (one
    record batch per chunk, flushed and synced to disk before the next), and beside it
    ``<path>.events.jsonl`` with the run's events (displays, mode changes, device and link
    faults, the loop's counters per chunk), one JSON object per line, synced likewise. A
    process killed at any moment leaves both readable up to the last chunk written
    (:func:`load_recording`)."""

    def __init__(self, path: str | os.PathLike[str], meta: dict[str, Any]):
        self.path = Path(path)
        self.events_path = self.path.with_name(self.path.name + ".events.jsonl")
        self.meta = dict(meta)
        self._file = open(self.path, "wb")
        self._events = open(self.events_path, "w", encoding="utf-8")
        self._writer: pa.ipc.RecordBatchStreamWriter | None = None
        self.chunks = 0
        self.ticks = 0

    def append(self, columns: Mapping[str, npt.NDArray[np.float64]], events: Iterable[dict[str, Any]] = ()) -> None:
        """Write one chunk of ticks (and events) and sync both files."""
        for event in events:
            self._events.write(json.dumps(event) + "\n")
        self._events.flush()
        os.fsync(self._events.fileno())
        if not len(columns.get("time_s", ())):
            return
        table = _table(columns, {"format": STREAM_FORMAT, "meta": json.dumps(self.meta)})
        if self._writer is None:
            self._writer = pa.ipc.new_stream(self._file, table.schema)
        for batch in table.to_batches():
            self._writer.write_batch(batch)
        self._file.flush()
        os.fsync(self._file.fileno())
        self.chunks += 1
        self.ticks += table.num_rows

    def close(self) -> None:
        """End the stream (its end marker) and close both files."""
        if self._writer is not None:
            self._writer.close()
        self._file.close()
        self._events.close()


def _stream_events(path: Path) -> list[dict[str, Any]]:
    """The events beside a streamed recording (a line cut short by a crash ends them)."""
    events_path = path.with_name(path.name + ".events.jsonl")
    events = []
    if events_path.is_file():
        for line in events_path.read_text(encoding="utf-8").splitlines():
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return events


def _stream_batches(path: Path) -> tuple[pa.Schema, Generator[pa.RecordBatch, None, int]]:
    """The schema of a streamed recording and a generator of its complete chunks; the
    generator returns (``StopIteration.value``) 1 if the last chunk was cut short by a crash."""
    f = open(path, "rb")
    try:
        reader = pa.ipc.open_stream(f)
    except (pa.ArrowInvalid, OSError) as e:
        f.close()
        raise ValueError(f"{path} is not a readable recording stream: {e}") from None
    if (reader.schema.metadata or {}).get(b"format") != STREAM_FORMAT.encode():
        f.close()
        raise ValueError(f"{path} is not a Digital Clay recording stream (expected format {STREAM_FORMAT!r})")

    def chunks() -> Generator[pa.RecordBatch, None, int]:
        with f:
            while True:
                try:
                    yield reader.read_next_batch()
                except StopIteration:
                    return 0
                except (pa.ArrowInvalid, OSError):
                    return 1  # the last chunk, cut short

    return reader.schema, chunks()


def stream_to_parquet(src: str | os.PathLike[str], dst: str | os.PathLike[str], max_ticks: int | None = None) -> int:
    """Convert a streamed recording to a Parquet recording (as :meth:`Recording.save` writes,
    its events in the metadata) one chunk at a time — it is read twice, once to count its
    ticks — so that memory stays at a chunk whatever the recording's length. Keeps at most
    ``max_ticks`` ticks (the later ones are counted in ``meta["dropped_ticks"]``). Returns the
    ticks written."""
    src, dst = Path(src), Path(dst)
    schema, chunks = _stream_batches(src)
    total = sum(batch.num_rows for batch in chunks)
    meta = json.loads(schema.metadata[b"meta"])
    meta["events"] = list(meta.get("events", [])) + _stream_events(src)
    keep = total if max_ticks is None else min(total, int(max_ticks))
    meta["dropped_ticks"] = int(meta.get("dropped_ticks", 0)) + total - keep
    schema = schema.with_metadata({"format": FORMAT, "meta": json.dumps(meta)})
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    written = 0
    _, chunks = _stream_batches(src)
    with pq.ParquetWriter(tmp, schema) as writer:
        for batch in chunks:
            if written >= keep:
                break
            batch = batch.slice(0, keep - written)
            writer.write_batch(batch)
            written += batch.num_rows
    os.replace(tmp, dst)  # a crash mid-write never leaves a half file under the real name
    return written


def _load_stream(path: Path) -> Recording:
    """Read a streamed recording: every complete chunk (a chunk cut short by a crash is left
    out, and counted in ``meta["chunks_lost"]``), and its events."""
    schema, chunks = _stream_batches(path)
    batches = []
    while True:
        try:
            batches.append(next(chunks))
        except StopIteration as end:
            lost = end.value or 0
            break
    meta = json.loads(schema.metadata[b"meta"])
    table = pa.Table.from_batches(batches, schema=schema)
    meta["events"] = list(meta.get("events", [])) + _stream_events(path)
    meta["chunks"], meta["chunks_lost"] = len(batches), lost
    return Recording(_columns(table), meta)


def load_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a recording written by :meth:`Recording.save` or streamed by
    :class:`RecordingStream` (told apart by their first bytes).

    Raises ``FileNotFoundError`` if the file is missing and ``ValueError`` if it is not a
    Digital Clay recording.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording {path} does not exist")
    with open(path, "rb") as f:
        if f.read(4) == _STREAM_MAGIC:
            return _load_stream(path)
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise ValueError(f"{path} is not a readable Parquet file: {e}") from None
    meta = table.schema.metadata or {}
    if meta.get(b"format") != FORMAT.encode():
        raise ValueError(f"{path} is not a Digital Clay recording (expected format {FORMAT!r} in its schema)")
    return Recording(_columns(table), json.loads(meta[b"meta"]))
