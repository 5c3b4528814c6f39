//! The hardware link: a serial device's link health and fault clearing, the emulator that puts
//! the twin behind the protocol on a pseudo-terminal, and the link budget of an array size.

use crate::runtime::DeviceRuntime;
use crate::value_error;
use clay_core::params::DeviceFile;
use clay_core::PinCoord;
use clay_rt::emulator::{Emulator, Injection};
use clay_twin::{Environment, Profile};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::Mutex;

/// The twin behind the Digital Clay protocol on a pseudo-terminal (`dclay emulate`).
#[pyclass(name = "Emulator", module = "digital_clay._core")]
pub(crate) struct PyEmulator {
    inner: Mutex<Option<Emulator>>,
    path: String,
    rows: usize,
    cols: usize,
}

#[pymethods]
impl PyEmulator {
    /// Start the twin of the device-file text (`rows × cols`, noise seed `seed`) behind a new
    /// pseudo-terminal; its path is `path`.
    #[new]
    fn new(device_toml: &str, origin: &str, rows: usize, cols: usize, seed: u64) -> PyResult<Self> {
        let file = DeviceFile::from_toml_str(device_toml, origin).map_err(value_error)?;
        let emulator = Emulator::start_pty(&file, rows, cols, seed).map_err(PyRuntimeError::new_err)?;
        Ok(Self {
            path: emulator.path().to_string(),
            inner: Mutex::new(Some(emulator)),
            rows,
            cols,
        })
    }

    /// The pseudo-terminal a host opens.
    #[getter]
    fn path(&self) -> String {
        self.path.clone()
    }

    /// Inject faults (replacing those injected before): `drop_rate` and `corrupt_rate`
    /// (fractions of outgoing frames), `delay_s` (added to every frame), `stall_s` (send nothing
    /// for this long from now), `stuck_pin` / `railed_pin` (row-major index), `pump_lost`,
    /// `dead_row_valve` / `dead_column_valve` (an index: that valve never opens).
    #[pyo3(signature = (drop_rate=0.0, corrupt_rate=0.0, delay_s=0.0, stall_s=0.0, stuck_pin=None, railed_pin=None, pump_lost=false, dead_row_valve=None, dead_column_valve=None))]
    #[allow(clippy::too_many_arguments)]
    fn inject(
        &self,
        drop_rate: f64,
        corrupt_rate: f64,
        delay_s: f64,
        stall_s: f64,
        stuck_pin: Option<usize>,
        railed_pin: Option<usize>,
        pump_lost: bool,
        dead_row_valve: Option<usize>,
        dead_column_valve: Option<usize>,
    ) -> PyResult<()> {
        for (what, v, max) in [
            ("drop_rate", drop_rate, 1.0),
            ("corrupt_rate", corrupt_rate, 1.0),
            ("delay_s", delay_s, 10.0),
            ("stall_s", stall_s, 600.0),
        ] {
            if !(v.is_finite() && (0.0..=max).contains(&v)) {
                return Err(PyValueError::new_err(format!(
                    "{what} = {v} must be finite and in [0, {max}]"
                )));
            }
        }
        let pins = self.rows * self.cols;
        for (what, index, len, of) in [
            ("stuck_pin", stuck_pin, pins, "a pin index"),
            ("railed_pin", railed_pin, pins, "a pin index"),
            ("dead_row_valve", dead_row_valve, self.rows, "a row index"),
            ("dead_column_valve", dead_column_valve, self.cols, "a column index"),
        ] {
            if index.is_some_and(|i| i >= len) {
                return Err(PyValueError::new_err(format!("{what} must be {of} in 0..{len}")));
            }
        }
        self.with_running(|emulator| {
            emulator.inject(Injection {
                drop_rate,
                corrupt_rate,
                delay_s,
                stall_s,
                stuck_pin,
                railed_pin,
                pump_lost,
                dead_row_valve,
                dead_column_valve,
            });
            Ok(())
        })
    }

    /// A hand pressing pin (x, y) of the emulated twin with a force profile (N, down).
    fn press(&self, x: usize, y: usize, times: Vec<f64>, forces: Vec<f64>) -> PyResult<()> {
        let force = Profile::new(times, forces).map_err(value_error)?;
        self.with_running(|emulator| {
            emulator
                .environments()
                .send(PinCoord { x, y }, Environment::hand(force))
                .map_err(PyValueError::new_err)
        })
    }

    /// What the emulator has done: ticks, commands applied, refused frames, frames sent /
    /// dropped / corrupted, armed, the latched fault, watchdog trips, whether it is safe.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.with_running(|emulator| Ok(emulator.stats()))?;
        let d = PyDict::new(py);
        d.set_item("ticks", s.ticks)?;
        d.set_item("commands", s.commands)?;
        d.set_item("bad_frames", s.bad_frames)?;
        d.set_item("sent", s.sent)?;
        d.set_item("dropped", s.dropped)?;
        d.set_item("corrupted", s.corrupted)?;
        d.set_item("armed", s.armed)?;
        d.set_item("latched", s.latched.map(clay_link::messages::fault::name))?;
        d.set_item("watchdog_trips", s.watchdog_trips)?;
        d.set_item("last_trip_s", s.last_trip_s)?;
        d.set_item("last_command_s", s.last_command_s)?;
        d.set_item("safe", s.safe)?;
        Ok(d)
    }

    /// Stop the emulator and close its pseudo-terminal.
    fn stop(&self) -> PyResult<()> {
        if let Some(mut e) = self.locked()?.take() {
            e.stop();
        }
        Ok(())
    }
}

impl PyEmulator {
    /// The emulator's slot, locked.
    fn locked(&self) -> PyResult<std::sync::MutexGuard<'_, Option<Emulator>>> {
        self.inner
            .lock()
            .map_err(|_| PyRuntimeError::new_err("emulator lock poisoned"))
    }

    /// `f` on the running emulator; an error if it was stopped.
    fn with_running<T>(&self, f: impl FnOnce(&Emulator) -> PyResult<T>) -> PyResult<T> {
        let guard = self.locked()?;
        let emulator = guard
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("the emulator is stopped"))?;
        f(emulator)
    }
}

/// One link of the budget: name, usable bytes per second, the basis of that figure, the
/// fraction of it used.
type LinkRow = (String, f64, String, f64);

/// Bytes per tick up and down for `rows × cols` (COBS framing included), and for each link of
/// the budget its name, usable bytes per second, the basis of that figure and the fraction of
/// it the array uses at `rate_hz`.
#[pyfunction]
pub(crate) fn link_budget(rows: usize, cols: usize, rate_hz: f64) -> (usize, usize, Vec<LinkRow>) {
    use clay_link::budget::{bytes_per_tick, utilisation, LINKS};
    let (up, down) = bytes_per_tick(rows, cols);
    let links = LINKS
        .iter()
        .map(|l| {
            (
                l.name.to_string(),
                l.bytes_per_s,
                l.basis.to_string(),
                utilisation(rows, cols, rate_hz, l),
            )
        })
        .collect();
    (up, down, links)
}

#[pymethods]
impl DeviceRuntime {
    /// The serial link's health (`None` for a simulated device): frames, lost frames, CRC and
    /// other refused frames, round-trip latency (ms, last and largest), timeouts, reconnects,
    /// the device's status flags, and every fault it reported so far.
    fn link_health<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        use clay_link::messages::status;
        use std::sync::atomic::Ordering::Relaxed;
        let Some(h) = &self.link else { return Ok(None) };
        let d = PyDict::new(py);
        d.set_item("frames", h.frames.load(Relaxed))?;
        d.set_item("frames_lost", h.lost.load(Relaxed))?;
        d.set_item("crc_errors", h.crc_errors.load(Relaxed))?;
        d.set_item("malformed", h.malformed.load(Relaxed))?;
        d.set_item("latency_ms", h.latency_us.load(Relaxed) as f64 * 1e-3)?;
        d.set_item("latency_max_ms", h.latency_max_us.load(Relaxed) as f64 * 1e-3)?;
        d.set_item("timeouts", h.timeouts.load(Relaxed))?;
        d.set_item("reconnects", h.reconnects.load(Relaxed))?;
        d.set_item("sensor_rejects", h.sensor_rejects.load(Relaxed))?;
        let bits = h.status.load(Relaxed) as u16;
        let flags = PyDict::new(py);
        for (name, bit) in [
            ("armed", status::ARMED),
            ("fault_latched", status::FAULT_LATCHED),
            ("watchdog", status::WATCHDOG),
            ("estop", status::ESTOP),
            ("pump_lost", status::PUMP_LOST),
            ("sensor_fault", status::SENSOR_FAULT),
        ] {
            flags.set_item(name, bits & bit != 0)?;
        }
        d.set_item("status", flags)?;
        let mut log = self
            .link_faults
            .lock()
            .map_err(|_| PyRuntimeError::new_err("fault log lock poisoned"))?;
        while let Some(f) = h.faults.pop() {
            log.push((f.time_s, f.what, f.pin));
        }
        let faults: Vec<_> = log
            .iter()
            .map(|&(t, what, pin)| {
                let f = PyDict::new(py);
                f.set_item("time_s", t)?;
                f.set_item("fault", what)?;
                f.set_item("pin", pin)?;
                Ok(f)
            })
            .collect::<PyResult<_>>()?;
        d.set_item("faults", faults)?;
        Ok(Some(d))
    }

    /// Ask the device behind a serial link to clear its latched fault (with the next command).
    fn clear_device_fault(&self) -> PyResult<()> {
        let h = self
            .link
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("clearing a device fault needs a device on a serial link"))?;
        h.clear_requested.store(true, std::sync::atomic::Ordering::Relaxed);
        Ok(())
    }
}
