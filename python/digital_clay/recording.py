"""Recordings: every tick of a run, as columns, saved as Parquet with a schema."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

#: Schema version written into every file.
FORMAT = "digital-clay-recording/1"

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

    def __init__(self, columns: dict[str, np.ndarray], meta: dict):
        self.columns = {k: np.asarray(v) for k, v in columns.items()}
        self.meta = dict(meta)

    def __len__(self) -> int:
        return len(self.columns["time_s"])

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise KeyError(f"no column {name!r}; columns: {', '.join(self.columns)}") from None

    def __repr__(self) -> str:
        return f"Recording({len(self)} ticks, {self.meta.get('device')}, columns={list(self.columns)})"

    def pin(self, name: str, x: int, y: int) -> np.ndarray:
        """One pin's series of a per-pin column."""
        return self[name][:, x + self.meta["cols"] * y]

    def save(self, path: str | os.PathLike) -> Path:
        """Write as Parquet (per-pin columns as fixed-size lists), with the metadata and units
        in the schema."""
        path = Path(path)
        arrays, names = [], []
        for name, values in self.columns.items():
            values = np.asarray(values, dtype=float)
            if values.ndim == 1:
                arrays.append(pa.array(values))
            else:
                width = values.shape[1]
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(values.ravel()), width))
            names.append(name)
        fields = [pa.field(n, a.type, metadata={"unit": unit_of(n)}) for n, a in zip(names, arrays)]
        schema = pa.schema(fields, metadata={"format": FORMAT, "meta": json.dumps(self.meta)})
        table = pa.Table.from_arrays(arrays, schema=schema)
        tmp = path.with_suffix(path.suffix + ".tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)  # a crash mid-write never leaves a half file under the real name
        return path


def load_recording(path: str | os.PathLike) -> Recording:
    """Read a recording written by :meth:`Recording.save`.

    Raises ``FileNotFoundError`` if the file is missing and ``ValueError`` if it is not a
    Digital Clay recording.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording {path} does not exist")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise ValueError(f"{path} is not a readable Parquet file: {e}") from None
    meta = table.schema.metadata or {}
    if meta.get(b"format") != FORMAT.encode():
        raise ValueError(f"{path} is not a Digital Clay recording (expected format {FORMAT!r} in its schema)")
    columns = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            columns[name] = col.flatten().to_numpy().reshape(len(col), col.type.list_size)
        else:
            columns[name] = col.to_numpy()
    return Recording(columns, json.loads(meta[b"meta"]))
