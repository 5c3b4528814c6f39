//! Recordings: what the recorder keeps (channels, decimation, window), and its ticks as numpy
//! arrays.

use crate::runtime::{lost_device, DeviceRuntime, State};
use clay_rt::recorder::{RecordLayout, PIN_COLUMNS, ROW_COLUMNS, TICK_COLUMNS};
use clay_rt::Recorder;
use numpy::{PyArray1, PyArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// A recorder's ticks as a dict of numpy arrays (see [`DeviceRuntime::recording`]).
pub(crate) fn recorder_dict<'py>(
    py: Python<'py>,
    rec: &Recorder,
    rows: usize,
    cols: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let (n, pins) = (rec.len(), rows * cols);
    let d = PyDict::new(py);
    for name in TICK_COLUMNS {
        d.set_item(name, PyArray1::from_slice(py, rec.tick_column(name).unwrap_or(&[])))?;
    }
    for name in PIN_COLUMNS {
        let a = PyArray1::from_slice(py, rec.pin_column(name).unwrap_or(&[]));
        d.set_item(name, a.reshape([n, pins])?)?;
    }
    for name in ROW_COLUMNS {
        let a = PyArray1::from_slice(py, rec.row_column(name).unwrap_or(&[]));
        d.set_item(name, a.reshape([n, rows])?)?;
    }
    for name in rec.channel_names() {
        let a = PyArray1::from_slice(py, rec.channel(name).unwrap_or(&[]));
        d.set_item(name, a.reshape([n, pins])?)?;
    }
    d.set_item("dropped_ticks", rec.dropped())?;
    d.set_item("forgotten_ticks", rec.forgotten())?;
    d.set_item("every", rec.layout().every())?;
    Ok(d)
}

impl DeviceRuntime {
    /// What fresh recorders keep, locked.
    pub(crate) fn lock_layout(&self) -> PyResult<std::sync::MutexGuard<'_, RecordLayout>> {
        self.record_layout
            .lock()
            .map_err(|_| PyRuntimeError::new_err("record layout lock poisoned"))
    }

    /// What fresh recorders keep.
    pub(crate) fn layout(&self) -> PyResult<RecordLayout> {
        Ok(self.lock_layout()?.clone())
    }
}

#[pymethods]
impl DeviceRuntime {
    /// Turn recording on or off.
    fn set_recording(&self, on: bool) -> PyResult<()> {
        self.with_idle(|rt| {
            rt.set_recording(on);
            Ok(())
        })
    }

    /// Choose what recorders keep from now on: the pipeline `channels` (all if `None`), one tick
    /// in `every`, and in virtual time at most `window_ticks` recorded ticks (the oldest are
    /// forgotten; by default as many as `budget_bytes` holds). Nothing changes if any of them is
    /// refused. Between runs the recording starts afresh with it; while the wall-clock loop
    /// runs it applies from the next recorder swapped in.
    #[pyo3(signature = (channels, every, window_ticks, budget_bytes))]
    fn set_record_layout(
        &self,
        channels: Option<Vec<String>>,
        every: u32,
        window_ticks: Option<usize>,
        budget_bytes: usize,
    ) -> PyResult<()> {
        if every == 0 {
            return Err(PyValueError::new_err(
                "every must be at least 1 (record one tick in every)",
            ));
        }
        let mut layout = self.layout()?;
        layout.select(channels.as_deref()).map_err(PyValueError::new_err)?;
        layout.set_every(every);
        let per_tick = layout.bytes_per_tick(self.rows * self.cols, self.rows);
        let budget_ticks = (budget_bytes / per_tick).max(1);
        let window = window_ticks.unwrap_or(budget_ticks).max(1);
        if window > budget_ticks {
            return Err(PyValueError::new_err(format!(
                "a window of {window} recorded ticks takes {:.0} MiB, over the budget of {:.0} MiB; record fewer \
                 channels, one tick in more, or raise the budget",
                (window * per_tick) as f64 / 1048576.0,
                budget_bytes as f64 / 1048576.0
            )));
        }
        layout.set_window(Some(window));
        *self.lock_layout()? = layout.clone();
        let mut state = self.lock_state()?;
        if let State::Idle(rt) = &mut *state {
            let on = rt.is_recording();
            rt.replace_recorder(
                Box::new(Recorder::with_layout(self.rows * self.cols, self.rows, &layout, 0)),
                on,
            );
        }
        Ok(())
    }

    /// What recorders keep: `channels` (the recorded pipeline channels), `every`,
    /// `window_ticks` (None: no window) and `bytes_per_tick` (the memory one recorded tick
    /// takes, bytes).
    fn record_layout<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let layout = self.layout()?;
        let d = PyDict::new(py);
        d.set_item("channels", layout.recorded().collect::<Vec<_>>())?;
        d.set_item("every", layout.every())?;
        d.set_item("window_ticks", layout.window())?;
        d.set_item(
            "bytes_per_tick",
            layout.bytes_per_tick(self.rows * self.cols, self.rows),
        )?;
        Ok(d)
    }

    /// Forget the recorded ticks.
    fn clear_recording(&self) -> PyResult<()> {
        self.with_idle(|rt| {
            rt.recorder_mut().clear();
            Ok(())
        })
    }

    /// The recorded ticks as a dict of numpy arrays: per-tick columns 1-D, per-pin and per-row
    /// columns 2-D `(ticks, pins)` / `(ticks, rows)`.
    fn recording<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.with_idle(|rt| recorder_dict(py, rt.recorder(), self.rows, self.cols))
    }

    /// Put a fresh recorder with room for `record_ticks` ticks in place — recording into it if
    /// `on` — and return the old one's ticks (as [`DeviceRuntime::recording`]). Works while the
    /// wall-clock loop runs: the loop swaps the recorder at its next tick, so no tick is lost
    /// and the loop never pauses.
    fn swap_recorder<'py>(&self, py: Python<'py>, record_ticks: u64, on: bool) -> PyResult<Bound<'py, PyDict>> {
        let (rows, cols) = (self.rows, self.cols);
        let fresh = Box::new(Recorder::with_layout(
            rows * cols,
            rows,
            &self.layout()?,
            record_ticks as usize,
        ));
        // Take the old recorder at once when idle; when the loop runs, offer the fresh one and
        // wait for the loop to swap it with neither the state lock nor the GIL held, so that
        // other threads (a recording streaming its chunks, the server) carry on meanwhile.
        let taken = {
            let mut state = self.lock_state()?;
            match &mut *state {
                State::Idle(rt) => Some(rt.replace_recorder(fresh, on)),
                State::Running(_) => {
                    self.recorders.offer(fresh, on).map_err(|_| {
                        PyRuntimeError::new_err("a recorder swap is already pending; the loop has not taken it")
                    })?;
                    None
                }
                State::Poisoned => return Err(lost_device()),
            }
        };
        let old = match taken {
            Some(old) => old,
            None => {
                let exchange = &self.recorders;
                py.detach(|| {
                    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(2);
                    loop {
                        if let Some(old) = exchange.take() {
                            return Some(old);
                        }
                        if std::time::Instant::now() > deadline {
                            return None;
                        }
                        std::thread::sleep(std::time::Duration::from_micros(500));
                    }
                })
                .ok_or_else(|| PyRuntimeError::new_err("the loop did not take the recorder within 2 s"))?
            }
        };
        recorder_dict(py, &old, rows, cols)
    }
}
