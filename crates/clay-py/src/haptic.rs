//! The haptic level: the catalog of modes and materials, the mode and material in force, and
//! the push (the line's pressure) a force press asks for.

use crate::runtime::DeviceRuntime;
use clay_core::haptic::catalog::{Kind, MATERIALS, MODES};
use clay_core::haptic::material::MaterialSpec;
use clay_core::haptic::{HapticCommand, ModeSpec, Region};
use clay_core::surface::SurfaceCommand;
use clay_core::Command;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The haptic modes and materials with their parameters (name, unit, default, min, max, doc),
/// as JSON text: `{"modes": [...], "materials": [...]}`.
#[pyfunction]
pub(crate) fn haptic_catalog() -> String {
    let kinds = |table: &[Kind]| {
        table
            .iter()
            .map(|k| {
                let params: Vec<_> = k
                    .params
                    .iter()
                    .map(|p| {
                        serde_json::json!({"name": p.name, "unit": p.unit, "default": p.default,
                                           "min": p.min, "max": p.max, "doc": p.doc})
                    })
                    .collect();
                serde_json::json!({"name": k.name, "doc": k.doc, "params": params})
            })
            .collect::<Vec<_>>()
    };
    serde_json::json!({"modes": kinds(MODES), "materials": kinds(MATERIALS)}).to_string()
}

/// The error for a mode or material the catalog refused.
pub(crate) fn catalog_error(what: &str, name: &str, table: &[Kind], e: clay_core::stage::Rejected) -> PyErr {
    match e {
        clay_core::stage::Rejected::Unsupported => {
            let names: Vec<_> = table.iter().map(|k| k.name).collect();
            PyValueError::new_err(format!("unknown {what} {name:?}; {what}s: {}", names.join(", ")))
        }
        other => PyValueError::new_err(format!("{what} {name:?}: {other}")),
    }
}

#[pymethods]
impl DeviceRuntime {
    /// Push pin (`row`, `col`) up with `force_n` N on what is on it, through the supply line
    /// (see `SurfaceCommand::Push`); the force is checked before it is sent.
    fn push(&self, row: usize, col: usize, force_n: f64) -> PyResult<()> {
        if row >= self.rows || col >= self.cols {
            return Err(PyValueError::new_err(format!(
                "pin ({col}, {row}) is outside this {}×{} device",
                self.cols, self.rows
            )));
        }
        let max = self.push_limits.max_force_n();
        clay_core::stage::finite_in("push force (N)", force_n, 0.0, max)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        self.send(Command::Surface(SurfaceCommand::Push {
            pin: row * self.cols + col,
            force_n,
        }))
    }

    /// End the push: the pushed pin's column is refreshed back to the shape.
    fn end_push(&self) -> PyResult<()> {
        self.send(Command::Surface(SurfaceCommand::EndPush))
    }

    /// How a push works on this device (SI): the largest force, the piston's area, the load
    /// the line holds at rest, the friction, the line's range and a sealed pin's stiffness.
    fn push_limits<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let l = &self.push_limits;
        let d = PyDict::new(py);
        for (name, value) in [
            ("max_force_n", l.max_force_n()),
            ("bottom_area_m2", l.bottom_area_m2),
            ("top_load_n", l.top_load_n),
            ("friction_n", l.friction_n),
            ("min_pa", l.min_pa),
            ("max_pa", l.max_pa),
            ("sealed_stiffness_n_per_m", l.sealed_stiffness_n_per_m),
        ] {
            d.set_item(name, value)?;
        }
        Ok(d)
    }

    /// Render touches with haptic mode `name` and its parameter `values` (SI, in the order of
    /// `haptic_catalog()`'s entry; flags 0/1). Checked here: on an error the mode stays.
    fn set_haptic_mode(&self, name: &str, values: Vec<f64>) -> PyResult<()> {
        let mode =
            ModeSpec::from_values(name, &values, self.stroke_m).map_err(|e| catalog_error("mode", name, MODES, e))?;
        self.send(Command::Haptic(HapticCommand::SetMode(mode)))
    }

    /// Give the pins of rows `row..row+rows`, columns `col..col+cols` material `name` with
    /// its parameter `values` (SI, in the catalog's order). Checked here.
    #[allow(clippy::too_many_arguments)]
    fn set_material(
        &self,
        name: &str,
        values: Vec<f64>,
        row: usize,
        col: usize,
        rows: usize,
        cols: usize,
    ) -> PyResult<()> {
        let material =
            MaterialSpec::from_values(name, &values).map_err(|e| catalog_error("material", name, MATERIALS, e))?;
        if rows == 0 || cols == 0 || row + rows > self.rows || col + cols > self.cols {
            return Err(PyValueError::new_err(format!(
                "region rows {row}..{} x columns {col}..{} is not on the {}x{} device",
                row + rows,
                col + cols,
                self.rows,
                self.cols
            )));
        }
        let region = Region { row, col, rows, cols };
        self.send(Command::Haptic(HapticCommand::SetMaterial { region, material }))
    }
}
