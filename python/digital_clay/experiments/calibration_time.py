"""How long ``dclay calibrate`` takes, in device time, and where it goes: the gt-5x5 in full,
and the gt-100x100 built from the parts that set it (docs/calibration.md, "At scale").

A column's turn is the same whatever the number of columns (the others sit sealed), and costs
what its rows cost: it is measured in full on a 100×1 twin of the gt-100x100 (every row valve
drives its own pin, as in a column's turn). The row flows need every count of open pins up to
the whole row: they are measured on a one-batch slice (:data:`ROW_FLOW_SLICE_ROWS` × 100), and
a 100-row array runs each count's run up once per batch, so the slice's time times the
number of batches bounds the 100×100's from above.
"""

from __future__ import annotations

from .. import calibrate as routine
from ..device import Device
from .common import markdown_table, out_dir, progress, write_metrics

#: The large array the routine is timed for.
LARGE = ("gt-100x100", 100, 100)
#: Rows of the row-flow slice: one batch of the supply's full flow (the routine's own size).
ROW_FLOW_SLICE_ROWS = 7
#: The targets of device time, s.
TARGET_S = {"gt-5x5": 60.0, "gt-100x100": 1800.0}


def _full(device: str, rows: int, cols: int, seed: int) -> dict:
    dev = Device.simulated(rows, cols, device=device, seed=seed)
    cal = dev.calibrate()
    return {"device_time_s": cal.device_time_s, "wall_time_s": cal.wall_time_s,
            "stages": cal.stage_device_s, "window_s": cal.window_device_s,
            "line_runs_volume_m3": cal.line_runs_volume_m3, "faults": len(cal.faults)}


def _row_flow_slice(device: str, rows: int, cols: int, seed: int) -> dict:
    dev = Device.simulated(rows, cols, device=device, seed=seed)
    dev.set_recording(False)
    start = dev.time
    routine._row_flows(dev, routine._Model.of(dev.params), None)
    return {"rows": rows, "cols": cols, "device_time_s": dev.time - start}


def run(out, seed: int = 0, show_progress: bool = True) -> dict:
    """Times the routine; writes ``report.md`` and ``metrics.json`` into ``out``."""
    folder = out_dir(out)
    bar = progress(3, "calibration time", show_progress)
    small = _full("gt-5x5", 5, 5, seed)
    bar.update(1)
    name, rows, cols = LARGE
    column = _full(name, rows, 1, seed)
    bar.update(1)
    model = routine._Model.of(Device.simulated(1, 1, device=name).params)
    batches = len(routine._row_batches(rows, model.area * routine.FULL_SPEED_M_PER_S))
    flows = _row_flow_slice(name, min(ROW_FLOW_SLICE_ROWS, rows), cols, seed)
    bar.update(1)
    bar.close()
    stages = column["stages"]
    # A 100×1 twin's park stage is the first parking and the one after its column's turn.
    per_column = stages["columns"] + stages["park"]
    large = {"row_flows_at_most_s": flows["device_time_s"] * batches,
             "per_column_s": per_column, "columns": cols,
             "supply_s": stages["supply"]}
    large["total_at_most_s"] = large["row_flows_at_most_s"] + cols * per_column + large["supply_s"]
    # The runs up draw their volume through the source at no more than the routine's flow.
    large["line_runs_up_at_least_s"] = cols * column["line_runs_volume_m3"] / routine.MAX_BATCH_FLOW_M3_PER_S
    metrics = {"experiment": "calibration-time", "seed": seed, "gt-5x5": small, "column_of_100_rows": column,
               "row_flow_slice": flows, "row_flow_batches": batches, "gt-100x100": large, "targets_s": TARGET_S}
    write_metrics(folder, metrics)
    (folder / "report.md").write_text(report(metrics))
    return metrics


def _duration(seconds: float) -> str:
    """``seconds`` in s, min or h, whichever reads best."""
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.2f} h"


def _ratio(numerator: float, denominator: float) -> str:
    """``numerator / denominator`` as "N.NN×" ("–" for no denominator)."""
    return f"{numerator / denominator:.2f}×" if denominator > 0 else "–"


def report(metrics: dict) -> str:
    """The times as Markdown."""
    small, column, large = metrics["gt-5x5"], metrics["column_of_100_rows"], metrics["gt-100x100"]
    stage_rows = [[name.replace("_", " "), f"{small['stages'][name]:.1f}", f"{column['stages'][name]:.1f}"]
                  for name in small["stages"]]
    targets = metrics["targets_s"]
    totals = [["gt-5x5 (measured)", _duration(small["device_time_s"]), _duration(targets["gt-5x5"]),
               f"{small['device_time_s'] / targets['gt-5x5']:.2f}"],
              ["gt-100x100 (at most, from its parts)", _duration(large["total_at_most_s"]),
               _duration(targets["gt-100x100"]), f"{large['total_at_most_s'] / targets['gt-100x100']:.2f}"]]
    flows = metrics["row_flow_slice"]
    return f"""# How long calibrating a unit takes

`dclay run calibration-time --out DIR`: device time (the twin's clock; on hardware the same
runs take as long), seed {metrics['seed']}.

{markdown_table(["array", "device time", "target", "× target"], totals)}

Device time by stage, s: the gt-5x5 in full ({small['wall_time_s']:.0f} s wall), and one
column of 100 rows in full (a 100×1 twin of the gt-100x100, {column['wall_time_s']:.0f} s wall;
its row flows are those of one open pin only):

{markdown_table(["stage", "gt-5x5", "100×1"], stage_rows)}

The line runs' measuring needs at the least (in each column, the pin whose runs take longest
to cross their speed windows; no schedule of the runs goes under it) {small['window_s']:.1f} s of the
gt-5x5's {small['stages']['columns']:.1f} s of columns (they take {_ratio(small['stages']['columns'], small['window_s'])} it) and
{column['window_s']:.1f} s of the 100-row column's {column['stages']['columns']:.1f} s ({_ratio(column['stages']['columns'], column['window_s'])}); the rest takes the
pins to their windows and back, waits for each batch's slowest pin and runs the friction,
lift-off and zero tests. A 100-row column's runs up, as they run, draw
{column['line_runs_volume_m3'] * 1e6:.0f} mL from the supply: at the routine's {routine.MAX_BATCH_FLOW_M3_PER_S * 1e6:g} mL/s the
gt-100x100's take at least {_duration(large['line_runs_up_at_least_s'])}, however they are scheduled.

The gt-100x100: {large['columns']} columns of {_duration(large['per_column_s'])} each (a column's
turn and its two parkings, as measured on the 100×1), the row flows at most
{_duration(large['row_flows_at_most_s'])} ({flows['rows']}×{flows['cols']} slice,
{flows['device_time_s']:.0f} s, × {metrics['row_flow_batches']} batches of rows) and the supply's
readings: at most {_duration(large['total_at_most_s'])}. The leak test needs no time of its own
there (every pin is watched far longer than its {routine.LEAK_HOLD_S:g} s while the columns
take their turns).
"""
