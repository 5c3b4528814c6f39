"""Helpers shared by the experiments: output folders, metrics files, plotting, progress."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import matplotlib

# Experiments write files; they never open windows. A backend chosen for the process (a Jupyter
# kernel's inline one, through MPLBACKEND) is kept, so that importing this does not take a
# notebook's figures away.
if not os.environ.get("MPLBACKEND"):
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from ..units import PSI  # noqa: E402,F401  (re-exported: the experiments take it from here)


def out_dir(path) -> Path:
    """Create (if needed) and return the output folder."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _clean(value):
    """JSON-safe copy: numpy scalars and arrays to Python, NaN/inf to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_metrics(folder: Path, metrics: dict) -> Path:
    """Write ``metrics.json`` (units are in the key names)."""
    path = folder / "metrics.json"
    path.write_text(json.dumps(_clean(metrics), indent=2) + "\n")
    return path


def progress(total: int, desc: str, enabled: bool = True) -> tqdm:
    """A progress bar (to stderr), or a silent one."""
    return tqdm(total=total, desc=desc, disable=not enabled, unit="step", leave=False)


def save_figure(fig, path: Path) -> Path:
    """Save a figure as PNG and close it."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def linear_fit(x, y):
    """Least-squares line ``y = slope·x + intercept`` with its r²."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    slope, intercept = np.polyfit(x, y, 1)
    residual = y - (slope * x + intercept)
    total = np.sum((y - y.mean()) ** 2)
    r2 = 1.0 - np.sum(residual**2) / total if total > 0 else float("nan")
    return float(slope), float(intercept), float(r2)


def markdown_table(header, rows) -> str:
    """A Markdown table of ``header`` and ``rows`` (cells formatted with ``str``)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def spread(values) -> dict:
    """``{"min", "median", "max"}`` of the finite values (a figure over every pin); ``None``
    each when there is none."""
    v = np.asarray([x for x in np.ravel(np.asarray(values, dtype=object)) if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return {"min": None, "median": None, "max": None}
    return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}


def min_median_max(d: dict, scale: float = 1.0, digits: int = 3) -> str:
    """A :func:`spread` as the reports write it, "min / median / max", scaled (1e3 for mm);
    "–" when it is empty."""
    if d["median"] is None:
        return "–"
    return " / ".join(f"{d[k] * scale:.{digits}g}" for k in ("min", "median", "max"))
