//! Python bindings: the module `digital_clay._core`.
//!
//! The Python package wraps these in its public API (`digital_clay.Device` and friends); the
//! names here are the package's private interface. Every array crosses as numpy, in SI units.
//!
//! One module per level, as in `clay-core`: `runtime` holds the device object and its loop;
//! `cell`, `surface`, `haptic`, `supply`, `twin` (simulation only) and `recording` add their
//! level's methods to it; `link` is the serial link and the emulator; `offline` the tools that
//! need no device.

mod cell;
mod haptic;
mod link;
mod offline;
mod recording;
mod runtime;
mod supply;
mod surface;
mod twin;

use clay_rt::DeviceError;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

/// A `ValueError` carrying `e`'s message (bad input: the message names the value and the rule).
fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A `RuntimeError` for a device that failed (its link, its loop).
fn device_error(e: DeviceError) -> PyErr {
    PyRuntimeError::new_err(e.to_string())
}

/// The error of a simulation-only operation on a device that is not a simulation.
fn not_simulated(what: &str) -> PyErr {
    PyRuntimeError::new_err(format!("{what} needs a simulated device; this device is hardware"))
}

/// The compiled core of Digital Clay: the device runtime (the twin or a serial link), the
/// emulator, and the offline tools the Python package wraps.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(offline::parse_device, m)?)?;
    m.add_function(wrap_pyfunction!(haptic::haptic_catalog, m)?)?;
    m.add_function(wrap_pyfunction!(offline::estimate_offline, m)?)?;
    m.add_class::<runtime::DeviceRuntime>()?;
    m.add_class::<link::PyEmulator>()?;
    m.add_function(wrap_pyfunction!(link::link_budget, m)?)?;
    // How far a late wall-clock loop lets the twin catch up: a recording's `skipped` column
    // counts the periods skipped, the twin's time covers at most this many ticks of them.
    m.add("MAX_CATCH_UP_TICKS", clay_rt::device::MAX_CATCH_UP_TICKS)?;
    Ok(())
}
