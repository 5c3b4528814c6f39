//! The device object Python holds: a runtime (the twin or a serial link) behind the standard
//! pipeline, built here, run in virtual time or on its wall-clock loop thread, read through its
//! snapshot and counters. The other modules add each level's methods to [`DeviceRuntime`].

use crate::{device_error, value_error};
use clay_core::cell::estimate::EstimateStage;
use clay_core::cell::tracking::Bands;
use clay_core::params::{ControlParams, DeviceFile};
use clay_core::supply::ProfileLimits;
use clay_core::surface::PushLimits;
use clay_core::{Command, PinCoord, Pipeline};
use clay_rt::device::{EnvironmentSender, LinkHealth, SerialDevice, Simulated};
use clay_rt::recorder::RecordLayout;
use clay_rt::{
    CommandSender, Counters, FaultPolicy, JitterReport, RealtimeThread, RecorderExchange, Runtime, SimDevice, Snapshot,
};
use clay_twin::{PinModel, Twin};
use numpy::PyArray1;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::Arc;
use std::sync::Mutex;

/// Where the runtime is: owned here (idle) or running on its loop thread.
pub(crate) enum State {
    Idle(Box<Runtime>),
    Running(RealtimeThread),
    Poisoned,
}

/// A device with its loop (virtual or wall-clock time). The loop and the bindings work with
/// any backend; the simulation-only methods (truth, environments, reset) raise on hardware.
#[pyclass(module = "digital_clay._core")]
pub(crate) struct DeviceRuntime {
    pub(crate) state: Mutex<State>,
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    /// The twin's per-pin values (empty on hardware).
    pub(crate) pin_models: Vec<PinModel>,
    pub(crate) estimators: Vec<String>,
    pub(crate) period: f64,
    pub(crate) control: ControlParams,
    pub(crate) stroke_m: f64,
    /// What a supply profile may ask.
    pub(crate) supply_limits: ProfileLimits,
    /// How a push turns a force into the line's pressure.
    pub(crate) push_limits: PushLimits,
    /// The bands the tracking stage judges each pin's model against (moved by
    /// [`DeviceRuntime::recalibrate_pin`] as the stage's are).
    pub(crate) bands: Mutex<Bands>,
    /// The ADC's largest height count.
    pub(crate) full_scale_counts: f64,
    pub(crate) sender: CommandSender,
    /// The twin's environment queue, on a simulated device.
    pub(crate) environments: Option<EnvironmentSender>,
    /// The link's health, on a device behind a serial link, and the faults drained from it.
    pub(crate) link: Option<Arc<LinkHealth>>,
    pub(crate) link_faults: Mutex<Vec<(f64, &'static str, Option<usize>)>>,
    pub(crate) recorders: Arc<RecorderExchange>,
    /// What fresh recorders keep (the channels, one tick in how many, the window).
    pub(crate) record_layout: Mutex<RecordLayout>,
    pub(crate) snapshot: Arc<Snapshot>,
    pub(crate) counters: Arc<Counters>,
}

pub(crate) fn jitter_dict<'py>(py: Python<'py>, r: &JitterReport) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("nominal_period_s", r.nominal_period_s)?;
    d.set_item("ticks", r.ticks)?;
    d.set_item("overruns", r.overruns)?;
    d.set_item("skipped", r.skipped)?;
    d.set_item("mean_period_s", r.mean_period_s)?;
    d.set_item("std_period_s", r.std_period_s)?;
    d.set_item("max_period_s", r.max_period_s)?;
    d.set_item("p50_lateness_s", r.p50_lateness_s)?;
    d.set_item("p99_lateness_s", r.p99_lateness_s)?;
    d.set_item("max_lateness_s", r.max_lateness_s)?;
    d.set_item("mean_busy_s", r.mean_busy_s)?;
    d.set_item("max_busy_s", r.max_busy_s)?;
    Ok(d)
}

/// The error of a device whose runtime was lost by an earlier failure (a panic while its state
/// was being handed between Python and the loop thread).
pub(crate) fn lost_device() -> PyErr {
    PyRuntimeError::new_err("the device was lost by an earlier failure")
}

/// The values of a twin's pin that differ between pins (the rest are the device file's), by
/// the names Python reads them by.
fn per_pin_values(m: &PinModel) -> [(&'static str, f64); 6] {
    [
        ("k_supply", m.k_supply),
        ("k_sink", m.k_sink),
        ("coulomb", m.coulomb),
        ("viscous", m.viscous),
        ("leakage", m.leakage),
        ("opening_delay", m.opening_delay),
    ]
}

/// What `run_ticks_profiled` returns: ticks, total, device and pipeline seconds, and the
/// pipeline's seconds by stage.
type ProfiledRun = (u64, f64, f64, f64, Vec<(&'static str, f64)>);

impl DeviceRuntime {
    /// Wrap a runtime (any backend) built from `file`, with the handles Python needs.
    pub(crate) fn around(
        runtime: Runtime,
        pin_models: Vec<PinModel>,
        environments: Option<EnvironmentSender>,
        file: &DeviceFile,
    ) -> Self {
        let estimators = runtime
            .pipeline()
            .stage::<EstimateStage>()
            .map(|e| e.estimator_names().iter().map(|s| s.to_string()).collect())
            .unwrap_or_default();
        Self {
            period: runtime.period(),
            rows: runtime.device().rows(),
            cols: runtime.device().cols(),
            control: file.control.clone(),
            stroke_m: file.pin.stroke_m,
            supply_limits: ProfileLimits::for_device(file),
            push_limits: PushLimits::for_device(file),
            bands: Mutex::new(Bands::for_device(
                file,
                runtime.device().rows() * runtime.device().cols(),
            )),
            full_scale_counts: ((1u64 << file.sensor.adc_bits) - 1) as f64,
            environments,
            link: None,
            link_faults: Mutex::new(Vec::new()),
            recorders: runtime.recorder_exchange(),
            record_layout: Mutex::new(runtime.recorder().layout().clone()),
            sender: runtime.sender(),
            snapshot: runtime.snapshot(),
            counters: runtime.counters(),
            state: Mutex::new(State::Idle(Box::new(runtime))),
            pin_models,
            estimators,
        }
    }

    /// The runtime's state, locked (the loop thread never takes this lock). A run in virtual
    /// time holds it and needs the GIL to return; so waiting for it never holds the GIL.
    pub(crate) fn lock_state(&self) -> PyResult<std::sync::MutexGuard<'_, State>> {
        loop {
            match self.state.try_lock() {
                Ok(guard) => return Ok(guard),
                Err(std::sync::TryLockError::WouldBlock) => {
                    Python::attach(|py| py.detach(|| std::thread::sleep(std::time::Duration::from_micros(200))))
                }
                Err(std::sync::TryLockError::Poisoned(_)) => {
                    return Err(PyRuntimeError::new_err("device state lock poisoned"))
                }
            }
        }
    }

    /// Run `f` on the idle runtime; errors if the wall-clock loop owns it.
    pub(crate) fn with_idle<T>(&self, f: impl FnOnce(&mut Runtime) -> PyResult<T>) -> PyResult<T> {
        let mut state = self.lock_state()?;
        match &mut *state {
            State::Idle(rt) => f(rt),
            State::Running(_) => Err(PyRuntimeError::new_err(
                "the device is running on the wall clock; call stop_realtime() first",
            )),
            State::Poisoned => Err(lost_device()),
        }
    }

    /// Queue a command for the loop. A full queue (a large display queues a command per pin)
    /// is drained into the pipeline at once when the loop is idle, and waited on for up to 2 s
    /// while the wall-clock loop runs (it drains the queue every tick).
    pub(crate) fn send(&self, command: Command) -> PyResult<()> {
        let mut command = command;
        for _ in 0..2000 {
            match self.sender.send(command) {
                Ok(()) => return Ok(()),
                Err(back) => command = back,
            }
            if let Ok(mut state) = self.lock_state() {
                if let State::Idle(rt) = &mut *state {
                    rt.drain_commands();
                    continue;
                }
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        Err(PyRuntimeError::new_err(
            "the command queue is full; the loop is not draining it",
        ))
    }

    pub(crate) fn check_pin(&self, pin: usize) -> PyResult<()> {
        let pins = self.rows * self.cols;
        if pin >= pins {
            return Err(PyValueError::new_err(format!("pin index {pin} is outside 0..{pins}")));
        }
        Ok(())
    }

    pub(crate) fn coord(&self, x: usize, y: usize) -> PyResult<PinCoord> {
        if x >= self.cols || y >= self.rows {
            return Err(PyValueError::new_err(format!(
                "pin ({x}, {y}) is outside the {}x{} device: x (column) must be < {}, y (row) < {}",
                self.cols, self.rows, self.cols, self.rows
            )));
        }
        Ok(PinCoord { x, y })
    }
}

#[pymethods]
impl DeviceRuntime {
    /// A simulated device from device-file text: the twin behind the standard pipeline. With
    /// `twin_toml`, the twin is built from that file instead (the controllers keep theirs), to
    /// run the controllers against a plant their model does not match; `twin_origin` names
    /// that file in messages (by default `origin` with "(twin)").
    #[staticmethod]
    #[pyo3(signature = (device_toml, origin, rows, cols, seed, period_s=None, twin_toml=None, twin_origin=None))]
    #[allow(clippy::too_many_arguments)]
    fn simulated(
        device_toml: &str,
        origin: &str,
        rows: usize,
        cols: usize,
        seed: u64,
        period_s: Option<f64>,
        twin_toml: Option<&str>,
        twin_origin: Option<&str>,
    ) -> PyResult<Self> {
        let file = DeviceFile::from_toml_str(device_toml, origin).map_err(value_error)?;
        let plant = match twin_toml {
            Some(text) => {
                let name = twin_origin.map_or_else(|| format!("{origin} (twin)"), str::to_owned);
                DeviceFile::from_toml_str(text, &name).map_err(value_error)?
            }
            None => file.clone(),
        };
        let mut twin = Twin::new(&plant, rows, cols, seed).map_err(value_error)?;
        if let Some(p) = period_s {
            twin.set_tick_period(p).map_err(value_error)?;
        }
        let period = twin.tick_period();
        let pin_models = twin.models().to_vec();
        let pipeline = Pipeline::for_device(&file, rows, cols, period);
        let device = SimDevice::new(twin);
        let environments = Some(device.environment_sender());
        let runtime = Runtime::new(device, pipeline, period);
        Ok(Self::around(runtime, pin_models, environments, &file))
    }

    /// A device on serial port `path` speaking the Digital Clay protocol, described by the
    /// device-file text, expected to be `rows × cols`, behind the standard pipeline. Opens the
    /// port and runs the handshake now: a missing port, a port with no Digital Clay behind it,
    /// another protocol version, schema or array size raise `RuntimeError` saying which.
    #[staticmethod]
    #[pyo3(signature = (device_toml, origin, path, rows, cols, baud=1_000_000, reconnect_s=3.0))]
    fn serial(
        device_toml: &str,
        origin: &str,
        path: &str,
        rows: usize,
        cols: usize,
        baud: u32,
        reconnect_s: f64,
    ) -> PyResult<Self> {
        let file = DeviceFile::from_toml_str(device_toml, origin).map_err(value_error)?;
        if rows == 0 || cols == 0 || rows > 1024 || cols > 1024 {
            return Err(PyValueError::new_err(format!(
                "rows and cols must be in 1..=1024, got {rows}x{cols}"
            )));
        }
        if !(reconnect_s.is_finite() && (0.0..=600.0).contains(&reconnect_s)) {
            return Err(PyValueError::new_err(format!(
                "reconnect_s = {reconnect_s} must be finite and in [0, 600] s"
            )));
        }
        let period = file.loop_.tick_period_s;
        let device = SerialDevice::new(&file, path, rows, cols, baud);
        let link = device.health();
        let pipeline = Pipeline::for_device(&file, rows, cols, period);
        let mut runtime = Runtime::new(device, pipeline, period);
        // A dropped link is retried for `reconnect_s` (in the safe state) before the loop halts.
        runtime.set_fault_policy(FaultPolicy {
            max_consecutive_failures: ((reconnect_s / period).ceil() as u32).max(1),
        });
        runtime.start().map_err(device_error)?;
        let mut me = Self::around(runtime, Vec::new(), None, &file);
        me.link = Some(link);
        Ok(me)
    }

    /// Whether the device is a simulation (truth, environments and reset are available).
    #[getter]
    fn is_simulated(&self) -> bool {
        self.environments.is_some()
    }

    /// Rows of the device.
    #[getter]
    fn rows(&self) -> usize {
        self.rows
    }

    /// Columns of the device.
    #[getter]
    fn cols(&self) -> usize {
        self.cols
    }

    /// Loop period, s.
    #[getter]
    fn period_s(&self) -> f64 {
        self.period
    }

    /// Device time, s (while the wall-clock loop runs: the time of its latest tick).
    #[getter]
    fn time_s(&self) -> PyResult<f64> {
        let state = self.lock_state()?;
        match &*state {
            State::Idle(rt) => Ok(rt.simulated().map_or(self.snapshot.read().time_s, |s| s.twin().time())),
            _ => Ok(self.snapshot.read().time_s),
        }
    }

    /// Each pin's resolved parameters that differ between pins (SI units), one dict per pin in
    /// row-major order: `k_supply`, `k_sink`, `coulomb`, `viscous`, `leakage`,
    /// `opening_delay`. Empty on hardware, whose pins are known only by calibration.
    fn pin_models<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyDict>>> {
        self.pin_models
            .iter()
            .map(|m| {
                let d = PyDict::new(py);
                for (name, value) in per_pin_values(m) {
                    d.set_item(name, value)?;
                }
                Ok(d)
            })
            .collect()
    }

    /// Run `ticks` ticks in virtual time (releases the GIL).
    fn run_ticks(&self, py: Python<'_>, ticks: u64) -> PyResult<()> {
        self.with_idle(|rt| py.detach(|| rt.run_virtual(ticks)).map_err(device_error))
    }

    /// Run `ticks` ticks in virtual time timing their parts (releases the GIL): returns
    /// `(ticks, total_s, device_s, pipeline_s, stages)`, the device's part being the twin's
    /// sensing and integration, `stages` the pipeline's time by stage `(name, s)` in tick order.
    fn run_ticks_profiled(&self, py: Python<'_>, ticks: u64) -> PyResult<ProfiledRun> {
        let p = self.with_idle(|rt| py.detach(|| rt.run_virtual_profiled(ticks)).map_err(device_error))?;
        Ok((p.ticks, p.total_s, p.device_s, p.pipeline_s, p.stages))
    }

    /// Run the control stack's blocks of rows on `threads` threads (between runs; results do
    /// not depend on it; an array under 2048 pins is one block, on one thread).
    fn set_stack_threads(&self, threads: usize) -> PyResult<()> {
        self.with_idle(|rt| {
            rt.set_stack_threads(threads.clamp(1, 64));
            Ok(())
        })
    }

    /// Threads the control stack runs on.
    fn stack_threads(&self) -> PyResult<usize> {
        self.with_idle(|rt| Ok(rt.pipeline().threads()))
    }

    /// Every row valve closed, every column sealed, the surface level and every pin idle.
    fn stop_all(&self) -> PyResult<()> {
        self.send(Command::StopAll)
    }

    /// Sample the sensors now, outside the loop (advances nothing), on each pin's calibrated
    /// zero as the loop reads them.
    fn sample<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let mut sensors = clay_core::Sensors::new(self.rows * self.cols);
        self.with_idle(|rt| {
            rt.device_mut().read(&mut sensors).map_err(device_error)?;
            rt.pipeline().correct_readings(&mut sensors);
            Ok(())
        })?;
        let d = PyDict::new(py);
        d.set_item("time_s", sensors.time_s)?;
        d.set_item("heights_m", PyArray1::from_vec(py, sensors.heights_m))?;
        d.set_item("line_pressure_pa", sensors.line_pressure_pa)?;
        Ok(d)
    }

    /// Loop counters: ticks, faults, rejected setpoints, overruns, skipped periods.
    fn counters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = &self.counters;
        let d = PyDict::new(py);
        use std::sync::atomic::Ordering::Relaxed;
        d.set_item("ticks", c.ticks.load(Relaxed))?;
        d.set_item("faults", c.faults.load(Relaxed))?;
        d.set_item("device_faults", c.device_faults.load(Relaxed))?;
        d.set_item("supply_lost", c.supply_lost.load(Relaxed))?;
        d.set_item("rejected", c.rejected.load(Relaxed))?;
        d.set_item("overruns", c.overruns.load(Relaxed))?;
        d.set_item("skipped", c.skipped.load(Relaxed))?;
        d.set_item("column_switches", c.column_switches.load(Relaxed))?;
        d.set_item("row_valve_ticks", c.row_valve_ticks.load(Relaxed))?;
        d.set_item("maintenances", c.maintenances.load(Relaxed))?;
        d.set_item("push_failures", c.push_failures.load(Relaxed))?;
        d.set_item("hot_areas", c.hot_areas.load(Relaxed))?;
        Ok(d)
    }

    /// Start the wall-clock loop on its own thread for at most `ticks` ticks, with room to
    /// record `record_ticks` of them (if recording is on; later ticks count as dropped).
    fn start_realtime(&self, ticks: u64, record_ticks: u64) -> PyResult<()> {
        let mut state = self.lock_state()?;
        match std::mem::replace(&mut *state, State::Poisoned) {
            State::Idle(mut rt) => {
                if rt.is_recording() {
                    rt.recorder_mut().reserve(record_ticks.min(ticks) as usize);
                }
                let thread = RealtimeThread::spawn(*rt, ticks)
                    .map_err(|e| PyRuntimeError::new_err(format!("could not start the loop thread: {e}")))?;
                *state = State::Running(thread);
                Ok(())
            }
            other => {
                *state = other;
                Err(PyRuntimeError::new_err(
                    "the device is already running on the wall clock",
                ))
            }
        }
    }

    /// Whether the wall-clock loop is running.
    fn is_running(&self) -> PyResult<bool> {
        let state = self.lock_state()?;
        Ok(matches!(&*state, State::Running(t) if !t.is_finished()))
    }

    /// Stop the wall-clock loop; returns its timing statistics.
    fn stop_realtime<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let mut state = self.lock_state()?;
        match std::mem::replace(&mut *state, State::Poisoned) {
            State::Running(thread) => {
                let (rt, report) = py.detach(|| thread.stop());
                *state = State::Idle(Box::new(rt));
                jitter_dict(py, &report)
            }
            other => {
                *state = other;
                Err(PyRuntimeError::new_err("the device is not running on the wall clock"))
            }
        }
    }

    /// Names of the per-pin signals of [`DeviceRuntime::snapshot`] (true state, then controller
    /// channels), with units.
    fn signal_names(&self) -> Vec<String> {
        self.snapshot.signal_names().to_vec()
    }

    /// The latest state of the loop, readable while the wall-clock loop runs: time (s),
    /// measured heights (m), supply-line pressure (Pa), row duties, open columns, whether a
    /// refresh is under way, and every per-pin signal by name.
    fn snapshot<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let data = self.snapshot.read();
        let d = PyDict::new(py);
        d.set_item("time_s", data.time_s)?;
        d.set_item("line_pressure_pa", data.line_pressure_pa)?;
        d.set_item("supply_target_pa", data.supply_target_pa)?;
        d.set_item("supply_lost", data.supply_lost)?;
        d.set_item("busy", data.busy)?;
        d.set_item("heights_m", PyArray1::from_vec(py, data.heights_m))?;
        d.set_item("row_duty", PyArray1::from_vec(py, data.duty))?;
        d.set_item("column_open", data.column_open)?;
        let signals = PyDict::new(py);
        for (name, values) in self.snapshot.signal_names().iter().zip(data.signals) {
            signals.set_item(name, PyArray1::from_vec(py, values))?;
        }
        d.set_item("signals", signals)?;
        Ok(d)
    }
}
