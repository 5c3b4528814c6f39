//! The surface level: display targets, refreshes by schedule, and planned refreshes.

use crate::device_error;
use crate::runtime::DeviceRuntime;
use clay_core::surface::{check_display_target, Schedule, SurfaceCommand, MAX_PLAN_PHASES};
use clay_core::Command;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

impl DeviceRuntime {
    /// Queue the display targets (flattened `(rows, cols)`, m) and a refresh with `schedule`.
    pub(crate) fn queue_refresh(&self, heights: &[f64], schedule: &str) -> PyResult<()> {
        let pins = self.rows * self.cols;
        if heights.len() != pins {
            return Err(PyValueError::new_err(format!(
                "display needs {pins} heights, got {}",
                heights.len()
            )));
        }
        let schedule = match schedule {
            "column" => Schedule::ColumnByColumn,
            "grouped" => Schedule::Grouped,
            "gradual" => Schedule::Gradual,
            "approximate-gradual" => Schedule::ApproximateGradual,
            "planned" => Schedule::Planned,
            other => {
                return Err(PyValueError::new_err(format!(
                    "schedule must be \"column\" (thesis), \"grouped\", \"gradual\", \"approximate-gradual\" or \"planned\", got {other:?}"
                )))
            }
        };
        for (pin, &height) in heights.iter().enumerate() {
            check_display_target(height, self.stroke_m)
                .map_err(|e| PyValueError::new_err(format!("heights[{pin}]: {e}")))?;
        }
        for (pin, &height) in heights.iter().enumerate() {
            self.send(Command::Surface(SurfaceCommand::DisplayTarget { pin, height }))?;
        }
        self.send(Command::Surface(SurfaceCommand::Refresh { schedule }))
    }
}

#[pymethods]
impl DeviceRuntime {
    /// Display `heights` (flattened `(rows, cols)`, m, within the stroke) with `schedule`
    /// (`"column"`: the thesis' column by column; `"grouped"`: ours), running virtual time
    /// until the refresh is done or `max_ticks` passed; returns the ticks run.
    fn display(&self, py: Python<'_>, heights: Vec<f64>, schedule: &str, max_ticks: u64) -> PyResult<u64> {
        self.with_idle(|_| Ok(()))?;
        self.queue_refresh(&heights, schedule)?;
        self.with_idle(|rt| py.detach(|| rt.run_until_idle(max_ticks)).map_err(device_error))
    }

    /// Give the plan of the next `"planned"` refresh: per phase the columns it opens and each
    /// row's move (m, one per row). Checked whole before any of it is sent.
    fn set_plan(&self, columns: Vec<Vec<usize>>, moves: Vec<Vec<f64>>) -> PyResult<()> {
        if columns.len() != moves.len() || columns.is_empty() || columns.len() > MAX_PLAN_PHASES {
            return Err(PyValueError::new_err(format!(
                "a plan needs 1 to {MAX_PLAN_PHASES} phases, each with its columns and its rows' moves (got {} and {})",
                columns.len(),
                moves.len()
            )));
        }
        for (k, (open, rows)) in columns.iter().zip(&moves).enumerate() {
            if let Some(c) = open.iter().find(|&&c| c >= self.cols) {
                return Err(PyValueError::new_err(format!(
                    "phase {k}: column {c} is outside 0..{}",
                    self.cols
                )));
            }
            if rows.len() != self.rows {
                return Err(PyValueError::new_err(format!(
                    "phase {k}: {} row moves given, the device has {} rows",
                    rows.len(),
                    self.rows
                )));
            }
            if let Some(m) = rows.iter().find(|m| !m.is_finite() || m.abs() > self.stroke_m) {
                return Err(PyValueError::new_err(format!(
                    "phase {k}: a row's move of {m} m is not finite within ±{} m",
                    self.stroke_m
                )));
            }
        }
        for (phase, (open, rows)) in columns.iter().zip(&moves).enumerate() {
            for &column in open {
                self.send(Command::Surface(SurfaceCommand::PlanOpen { phase, column }))?;
            }
            for (row, &move_m) in rows.iter().enumerate() {
                self.send(Command::Surface(SurfaceCommand::PlanMove { phase, row, move_m }))?;
            }
        }
        Ok(())
    }

    /// Queue a refresh to `heights` without running time: what the wall-clock loop does next.
    fn display_queued(&self, heights: Vec<f64>, schedule: &str) -> PyResult<()> {
        self.queue_refresh(&heights, schedule)
    }
}
