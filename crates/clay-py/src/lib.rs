//! Python bindings: the module `digital_clay._core`.
//!
//! The Python package wraps these in its public API (`digital_clay.Device` and friends); the
//! names here are the package's private interface. Every array crosses as numpy, in SI units.

use clay_core::cell::estimate::EstimateStage;
use clay_core::cell::tracking::{Bands, PinRecalibration};
use clay_core::cell::{check_target, CellCommand, ControlMode, EstimateCommand, Gains};
use clay_core::haptic::catalog::{Kind, MATERIALS, MODES};
use clay_core::haptic::material::MaterialSpec;
use clay_core::haptic::{HapticCommand, ModeSpec, Region};
use clay_core::params::{ControlParams, DeviceFile};
use clay_core::supply::{check_flow_duties, ProfileLimits, SupplyCommand, SupplyLaw, PROFILE_CAPACITY};
use clay_core::surface::{check_display_target, PushLimits, Schedule, SurfaceCommand, MAX_PLAN_PHASES};
use clay_core::{Command, PinCoord, Pipeline};
use clay_rt::device::{EnvironmentSender, LinkHealth, SerialDevice, Simulated};
use clay_rt::emulator::{Emulator, Injection};
use clay_rt::recorder::{RecordLayout, PIN_COLUMNS, ROW_COLUMNS, TICK_COLUMNS};
use clay_rt::{
    CommandSender, Counters, DeviceError, FaultPolicy, JitterReport, RealtimeThread, Recorder, RecorderExchange,
    Runtime, SimDevice, Snapshot,
};
use clay_twin::{Environment, Profile, Twin};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::Arc;
use std::sync::Mutex;

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn device_error(e: DeviceError) -> PyErr {
    PyRuntimeError::new_err(e.to_string())
}

/// The error of a simulation-only operation on a device that is not a simulation.
fn not_simulated(what: &str) -> PyErr {
    PyRuntimeError::new_err(format!("{what} needs a simulated device; this device is hardware"))
}

/// The haptic modes and materials with their parameters (name, unit, default, min, max, doc),
/// as JSON text: `{"modes": [...], "materials": [...]}`.
#[pyfunction]
fn haptic_catalog() -> String {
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
fn catalog_error(what: &str, name: &str, table: &[Kind], e: clay_core::stage::Rejected) -> PyErr {
    match e {
        clay_core::stage::Rejected::Unsupported => {
            let names: Vec<_> = table.iter().map(|k| k.name).collect();
            PyValueError::new_err(format!("unknown {what} {name:?}; {what}s: {}", names.join(", ")))
        }
        other => PyValueError::new_err(format!("{what} {name:?}: {other}")),
    }
}

/// Parse and validate a device file; returns it as JSON text (raises ValueError naming the
/// key, the value and the allowed range).
#[pyfunction]
fn parse_device(text: &str, origin: &str) -> PyResult<String> {
    let file = DeviceFile::from_toml_str(text, origin).map_err(value_error)?;
    serde_json::to_string(&file).map_err(value_error)
}

/// Run one velocity estimator offline over recorded heights (flattened `(ticks, pins)`, m)
/// and the duties applied before each sample (same shape); returns the velocity estimates,
/// m/s, same shape. `kind` is `difference` (option `cutoff_hz`), `abg` (`alpha`), `lae`
/// (`zeta`, `omega_rad_s`) or `kalman` (`lag_s`, `sensor_noise_m`, `resolution_m`,
/// `velocity_noise_m_per_s`, `bias_noise_m_per_s`, `stroke_m`, and per-pin `up_slope`,
/// `up_offset`, `down_slope`, `down_offset` lists).
#[pyfunction]
#[pyo3(signature = (device_toml, origin, kind, heights, duty, pins, dt, options))]
#[allow(clippy::too_many_arguments)]
fn estimate_offline(
    device_toml: &str,
    origin: &str,
    kind: &str,
    heights: Vec<f64>,
    duty: Vec<f64>,
    pins: usize,
    dt: f64,
    options: std::collections::HashMap<String, Vec<f64>>,
) -> PyResult<Vec<f64>> {
    use clay_core::cell::feedforward::{DutyLine, THESIS_DUTY_LINE};
    use clay_core::cell::velocity::*;
    let file = DeviceFile::from_toml_str(device_toml, origin).map_err(value_error)?;
    let defaults = &file.control;
    if pins == 0 || heights.len() % pins != 0 || duty.len() != heights.len() {
        return Err(PyValueError::new_err(format!(
            "heights ({}) and duty ({}) must both hold a whole number of ticks of {pins} pins",
            heights.len(),
            duty.len()
        )));
    }
    if !(dt.is_finite() && dt > 0.0) {
        return Err(PyValueError::new_err(format!(
            "dt = {dt} must be a positive number of seconds"
        )));
    }
    let scalar = |name: &str, default: f64| -> PyResult<f64> {
        match options.get(name) {
            None => Ok(default),
            Some(v) if v.len() == 1 && v[0].is_finite() => Ok(v[0]),
            Some(v) => Err(PyValueError::new_err(format!(
                "option {name} must be one finite number, got {v:?}"
            ))),
        }
    };
    let per_pin = |name: &str, default: f64| -> PyResult<Vec<f64>> {
        match options.get(name) {
            None => Ok(vec![default; pins]),
            Some(v) if v.len() == 1 => Ok(vec![v[0]; pins]),
            Some(v) if v.len() == pins => Ok(v.clone()),
            Some(v) => Err(PyValueError::new_err(format!(
                "option {name} needs 1 or {pins} values, got {}",
                v.len()
            ))),
        }
    };
    let mut est: Box<dyn VelocityEstimator> = match kind {
        "difference" => {
            let cutoff = scalar("cutoff_hz", defaults.difference_cutoff_hz)?;
            if !(cutoff > 0.0 && cutoff < 0.5 / dt) {
                return Err(PyValueError::new_err(format!(
                    "cutoff_hz = {cutoff} must be in (0, {})",
                    0.5 / dt
                )));
            }
            Box::new(FilteredDifference::new(pins, dt, cutoff))
        }
        "abg" => {
            let alpha = scalar("alpha", defaults.abg_alpha)?;
            if !(alpha > 0.0 && alpha < 1.0) {
                return Err(PyValueError::new_err(format!("alpha = {alpha} must be in (0, 1)")));
            }
            Box::new(AlphaBetaGamma::new(pins, dt, alpha))
        }
        "lae" => {
            let zeta = scalar("zeta", defaults.lae_zeta)?;
            let omega = scalar("omega_rad_s", 2.0 * std::f64::consts::PI * defaults.lae_bandwidth_hz)?;
            if !(zeta > 0.0 && omega > 0.0 && omega * dt < 2.0) {
                return Err(PyValueError::new_err(format!(
                    "zeta = {zeta} and omega_rad_s = {omega} must be positive with omega·dt < 2"
                )));
            }
            Box::new(LowAccelerationEstimator::new(pins, dt, zeta, omega))
        }
        "kalman" => {
            let line = THESIS_DUTY_LINE;
            let (us, uo) = (
                per_pin("up_slope", line.up_slope)?,
                per_pin("up_offset", line.up_offset)?,
            );
            let (ds, dof) = (
                per_pin("down_slope", line.down_slope)?,
                per_pin("down_offset", line.down_offset)?,
            );
            let lines = (0..pins)
                .map(|i| DutyLine {
                    up_slope: us[i],
                    up_offset: uo[i],
                    down_slope: ds[i],
                    down_offset: dof[i],
                })
                .collect();
            let settings = KalmanSettings {
                velocity_lag_s: scalar("lag_s", defaults.kalman_lag_s)?,
                sensor_noise_m: scalar("sensor_noise_m", file.sensor.noise_std_m)?,
                resolution_m: scalar("resolution_m", file.sensor.resolution_m)?,
                velocity_noise_m_per_s: scalar("velocity_noise_m_per_s", defaults.kalman_velocity_noise_m_per_s)?,
                bias_noise_m_per_s: scalar("bias_noise_m_per_s", defaults.kalman_bias_noise_m_per_s)?,
                stroke_m: scalar("stroke_m", file.pin.stroke_m)?,
            };
            Box::new(ModelKalman::new(lines, dt, settings))
        }
        other => {
            return Err(PyValueError::new_err(format!(
                "unknown estimator {other:?}; known: difference, abg, lae, kalman"
            )))
        }
    };
    let mut out = Vec::with_capacity(heights.len());
    for (k, (h, u)) in heights.chunks_exact(pins).zip(duty.chunks_exact(pins)).enumerate() {
        if k == 0 {
            est.reset(h);
        } else {
            est.update(h, u);
        }
        out.extend_from_slice(est.velocity());
    }
    Ok(out)
}

/// Where the runtime is: owned here (idle) or running on its loop thread.
enum State {
    Idle(Box<Runtime>),
    Running(RealtimeThread),
    Poisoned,
}

/// A device with its loop (virtual or wall-clock time). The loop and the bindings work with
/// any backend; the simulation-only methods (truth, environments, reset) raise on hardware.
#[pyclass(module = "digital_clay._core")]
struct DeviceRuntime {
    state: Mutex<State>,
    rows: usize,
    cols: usize,
    models_json: String,
    estimators: Vec<String>,
    period: f64,
    control: ControlParams,
    stroke_m: f64,
    /// What a supply profile may ask.
    supply_limits: ProfileLimits,
    /// How a push turns a force into the line's pressure.
    push_limits: PushLimits,
    /// The bands the tracking stage judges each pin's model against (moved by
    /// [`DeviceRuntime::recalibrate_pin`] as the stage's are).
    bands: Mutex<Bands>,
    /// The ADC's largest height count.
    full_scale_counts: f64,
    sender: CommandSender,
    /// The twin's environment queue, on a simulated device.
    environments: Option<EnvironmentSender>,
    /// The link's health, on a device behind a serial link, and the faults drained from it.
    link: Option<Arc<LinkHealth>>,
    link_faults: Mutex<Vec<(f64, &'static str, Option<usize>)>>,
    recorders: Arc<RecorderExchange>,
    /// What fresh recorders keep (the channels, one tick in how many, the window).
    record_layout: Mutex<RecordLayout>,
    snapshot: Arc<Snapshot>,
    counters: Arc<Counters>,
}

fn jitter_dict<'py>(py: Python<'py>, r: &JitterReport) -> PyResult<Bound<'py, PyDict>> {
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
fn lost_device() -> PyErr {
    PyRuntimeError::new_err("the device was lost by an earlier failure")
}

impl DeviceRuntime {
    /// Wrap a runtime (any backend) built from `file`, with the handles Python needs.
    fn around(
        runtime: Runtime,
        models_json: String,
        estimators: Vec<String>,
        environments: Option<EnvironmentSender>,
        file: &DeviceFile,
    ) -> Self {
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
            models_json,
            estimators,
        }
    }

    /// The runtime's state, locked (the loop thread never takes this lock). A run in virtual
    /// time holds it and needs the GIL to return; so waiting for it never holds the GIL.
    fn lock_state(&self) -> PyResult<std::sync::MutexGuard<'_, State>> {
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
    fn with_idle<T>(&self, f: impl FnOnce(&mut Runtime) -> PyResult<T>) -> PyResult<T> {
        let mut state = self.lock_state()?;
        match &mut *state {
            State::Idle(rt) => f(rt),
            State::Running(_) => Err(PyRuntimeError::new_err(
                "the device is running on the wall clock; call stop_realtime() first",
            )),
            State::Poisoned => Err(lost_device()),
        }
    }

    /// What fresh recorders keep, locked.
    fn lock_layout(&self) -> PyResult<std::sync::MutexGuard<'_, RecordLayout>> {
        self.record_layout
            .lock()
            .map_err(|_| PyRuntimeError::new_err("record layout lock poisoned"))
    }

    /// What fresh recorders keep.
    fn layout(&self) -> PyResult<RecordLayout> {
        Ok(self.lock_layout()?.clone())
    }

    /// A flattened `(ticks, rows)` duty profile: whole ticks, every value a fraction in [-1, 1].
    fn check_duty_profile(&self, duty: &[f64]) -> PyResult<()> {
        let rows = self.rows;
        if duty.len() % rows != 0 {
            return Err(PyValueError::new_err(format!(
                "row_duty profile has {} values, not a whole number of ticks of {rows} rows",
                duty.len()
            )));
        }
        if let Some((i, d)) = duty
            .iter()
            .enumerate()
            .find(|(_, d)| !(d.is_finite() && d.abs() <= 1.0))
        {
            return Err(PyValueError::new_err(format!(
                "row_duty[{}, {}] = {d} is not allowed: duties are fractions in [-1, 1]",
                i / rows,
                i % rows
            )));
        }
        Ok(())
    }

    /// Queue a command for the loop. A full queue (a large display queues a command per pin)
    /// is drained into the pipeline at once when the loop is idle, and waited on for up to 2 s
    /// while the wall-clock loop runs (it drains the queue every tick).
    fn send(&self, command: Command) -> PyResult<()> {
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

    fn check_pin(&self, pin: usize) -> PyResult<()> {
        let pins = self.rows * self.cols;
        if pin >= pins {
            return Err(PyValueError::new_err(format!("pin index {pin} is outside 0..{pins}")));
        }
        Ok(())
    }

    fn coord(&self, x: usize, y: usize) -> PyResult<PinCoord> {
        if x >= self.cols || y >= self.rows {
            return Err(PyValueError::new_err(format!(
                "pin ({x}, {y}) is outside the {}x{} device: x (column) must be < {}, y (row) < {}",
                self.cols, self.rows, self.cols, self.rows
            )));
        }
        Ok(PinCoord { x, y })
    }

    /// Install an environment: at once on the idle twin, through the loop's environment queue
    /// while the wall-clock loop runs (checked here either way).
    fn set_env(&self, x: usize, y: usize, env: Environment) -> PyResult<()> {
        let coord = self.coord(x, y)?;
        let mut state = self.lock_state()?;
        match &mut *state {
            State::Idle(rt) => rt
                .simulated_mut()
                .ok_or_else(|| not_simulated("an environment"))?
                .set_environment(coord, env)
                .map_err(value_error),
            State::Running(_) => self
                .environments
                .as_ref()
                .ok_or_else(|| not_simulated("an environment"))?
                .send(coord, env)
                .map_err(value_error),
            State::Poisoned => Err(lost_device()),
        }
    }

    /// Queue the display targets (flattened `(rows, cols)`, m) and a refresh with `schedule`.
    fn queue_refresh(&self, heights: &[f64], schedule: &str) -> PyResult<()> {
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

/// What `run_ticks_profiled` returns: ticks, total, device and pipeline seconds, and the
/// pipeline's seconds by stage.
type ProfiledRun = (u64, f64, f64, f64, Vec<(&'static str, f64)>);

#[pymethods]
impl DeviceRuntime {
    /// A simulated device from device-file text: the twin behind the standard pipeline. With
    /// `twin_toml`, the twin is built from that file instead (the controllers keep theirs), to
    /// run the controllers against a plant their model does not match.
    #[staticmethod]
    #[pyo3(signature = (device_toml, origin, rows, cols, seed, period_s=None, twin_toml=None))]
    fn simulated(
        device_toml: &str,
        origin: &str,
        rows: usize,
        cols: usize,
        seed: u64,
        period_s: Option<f64>,
        twin_toml: Option<&str>,
    ) -> PyResult<Self> {
        let file = DeviceFile::from_toml_str(device_toml, origin).map_err(value_error)?;
        let plant = match twin_toml {
            Some(text) => DeviceFile::from_toml_str(text, &format!("{origin} (twin)")).map_err(value_error)?,
            None => file.clone(),
        };
        let mut twin = Twin::new(&plant, rows, cols, seed).map_err(value_error)?;
        if let Some(p) = period_s {
            twin.set_tick_period(p).map_err(value_error)?;
        }
        let period = twin.tick_period();
        let models: Vec<String> = twin
            .models()
            .iter()
            .map(|m| {
                format!(
                    "{{\"k_supply\":{},\"k_sink\":{},\"coulomb\":{},\"viscous\":{},\"leakage\":{},\"opening_delay\":{}}}",
                    m.k_supply, m.k_sink, m.coulomb, m.viscous, m.leakage, m.opening_delay
                )
            })
            .collect();
        let pipeline = Pipeline::for_device(&file, rows, cols, period);
        let estimators = pipeline
            .stage::<EstimateStage>()
            .map(|e| e.estimator_names().iter().map(|s| s.to_string()).collect())
            .unwrap_or_default();
        let device = SimDevice::new(twin);
        let environments = Some(device.environment_sender());
        let runtime = Runtime::new(device, pipeline, period);
        Ok(Self::around(
            runtime,
            format!("[{}]", models.join(",")),
            estimators,
            environments,
            &file,
        ))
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
        let estimators = pipeline
            .stage::<EstimateStage>()
            .map(|e| e.estimator_names().iter().map(|s| s.to_string()).collect())
            .unwrap_or_default();
        let mut runtime = Runtime::new(device, pipeline, period);
        // A dropped link is retried for `reconnect_s` (in the safe state) before the loop halts.
        runtime.set_fault_policy(FaultPolicy {
            max_consecutive_failures: ((reconnect_s / period).ceil() as u32).max(1),
        });
        runtime.start().map_err(device_error)?;
        let mut me = Self::around(runtime, "[]".to_string(), estimators, None, &file);
        me.link = Some(link);
        Ok(me)
    }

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

    /// Per-pin resolved parameters that differ between pins, as JSON.
    fn pin_models_json(&self) -> String {
        self.models_json.clone()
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

    /// Run one tick per row of `duty` (flattened `(ticks, rows)`, fractions in [-1, 1]),
    /// applying that row of duties before the tick (releases the GIL).
    fn run_duty_profile(&self, py: Python<'_>, duty: Vec<f64>) -> PyResult<()> {
        self.check_duty_profile(&duty)?;
        let rows = self.rows;
        let sender = self.sender.clone();
        self.with_idle(|rt| {
            py.detach(|| {
                rt.recorder_mut().reserve(duty.len() / rows);
                for tick in duty.chunks_exact(rows) {
                    for (row, &duty) in tick.iter().enumerate() {
                        // The loop drains the queue every tick, so it never holds more than one
                        // tick of setpoints here.
                        let _ = sender.send(Command::Cell(CellCommand::RowDuty { row, duty }));
                    }
                    rt.run_virtual(1)?;
                }
                Ok(())
            })
            .map_err(device_error)
        })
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

    /// Names of the velocity estimators, in bank order.
    fn estimator_names(&self) -> Vec<String> {
        self.estimators.clone()
    }

    /// Use estimator `name` for the closed loops.
    fn use_estimator(&self, name: &str) -> PyResult<()> {
        let index = self.estimators.iter().position(|e| e == name).ok_or_else(|| {
            PyValueError::new_err(format!(
                "unknown estimator {name:?}; known: {}",
                self.estimators.join(", ")
            ))
        })?;
        self.send(Command::Estimate(EstimateCommand::UseEstimator { index }))
    }

    /// Set the controller gains of pin `pin` (row-major index).
    fn set_gains(&self, pin: usize, kp: f64, kv: f64, kd: f64, ff_scale: f64, duty_limit: f64) -> PyResult<()> {
        let gains = Gains {
            kp,
            kv,
            kd,
            ff_scale,
            duty_limit,
        };
        gains.check(&self.control).map_err(value_error)?;
        self.check_pin(pin)?;
        self.send(Command::Cell(CellCommand::Gains { pin, gains }))
    }

    /// Put pin `pin` in open loop (its row duty applies again).
    fn release(&self, pin: usize) -> PyResult<()> {
        self.check_pin(pin)?;
        self.send(Command::Cell(CellCommand::Track {
            pin,
            mode: ControlMode::OpenLoop,
            target: 0.0,
        }))
    }

    /// Run one tick per target (m for `mode="displacement"`, m/s for `"velocity"`) with pin
    /// `pin` under closed-loop control (releases the GIL). The pin stays in that mode after.
    fn run_target_profile(&self, py: Python<'_>, pin: usize, mode: &str, targets: Vec<f64>) -> PyResult<()> {
        self.check_pin(pin)?;
        let mode = match mode {
            "displacement" => ControlMode::Displacement,
            "velocity" => ControlMode::Velocity,
            other => {
                return Err(PyValueError::new_err(format!(
                    "mode must be \"displacement\" or \"velocity\", got {other:?}"
                )))
            }
        };
        for (i, &t) in targets.iter().enumerate() {
            check_target(mode, t, &self.control, self.stroke_m)
                .map_err(|e| PyValueError::new_err(format!("target[{i}]: {e}")))?;
        }
        let sender = self.sender.clone();
        self.with_idle(|rt| {
            py.detach(|| {
                rt.recorder_mut().reserve(targets.len());
                for &target in &targets {
                    let _ = sender.send(Command::Cell(CellCommand::Track { pin, mode, target }));
                    rt.run_virtual(1)?;
                }
                Ok(())
            })
            .map_err(device_error)
        })
    }

    /// Step the twin alone, bypassing the loop and its controller, one tick per row of `duty`
    /// (flattened `(ticks, rows)`): what the benchmark measures as twin throughput.
    fn step_twin_only(&self, py: Python<'_>, duty: Vec<f64>) -> PyResult<()> {
        self.check_duty_profile(&duty)?;
        let rows = self.rows;
        let mut commands = clay_core::Commands::safe(rows, self.cols);
        commands.column_open.fill(true);
        self.with_idle(|rt| {
            let twin = rt
                .simulated_mut()
                .ok_or_else(|| not_simulated("stepping the twin"))?
                .twin_mut();
            py.detach(|| {
                for tick in duty.chunks_exact(rows) {
                    commands.row_duty.copy_from_slice(tick);
                    twin.step(&commands);
                }
            });
            Ok(())
        })
    }

    /// Display `heights` (flattened `(rows, cols)`, m, within the stroke) with `schedule`
    /// (`"column"`: the thesis' column by column; `"grouped"`: ours), running virtual time
    /// until the refresh is done or `max_ticks` passed; returns the ticks run.
    fn display(&self, py: Python<'_>, heights: Vec<f64>, schedule: &str, max_ticks: u64) -> PyResult<u64> {
        self.with_idle(|_| Ok(()))?;
        self.queue_refresh(&heights, schedule)?;
        self.with_idle(|rt| py.detach(|| rt.run_until_idle(max_ticks)).map_err(device_error))
    }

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

    /// Regulate the supply line along `times` (s from now, non-decreasing) and `pa` (Pa
    /// gauge, within what holds the pins and the regulator's pressure) with `law` (`"thesis"`
    /// or `"default"`). Checked whole before any of it is queued: on an error the present
    /// setpoint stays.
    fn set_supply_profile(&self, times: Vec<f64>, pa: Vec<f64>, law: &str) -> PyResult<()> {
        let law = match law {
            "thesis" => SupplyLaw::Thesis,
            "default" => SupplyLaw::ModelBased,
            other => {
                return Err(PyValueError::new_err(format!(
                    "controller must be \"thesis\" or \"default\", got {other:?}"
                )))
            }
        };
        if times.is_empty() || times.len() != pa.len() || times.len() > PROFILE_CAPACITY {
            return Err(PyValueError::new_err(format!(
                "a supply profile needs 1 to {PROFILE_CAPACITY} (time, pressure) points of equal count; got {} times and {} pressures",
                times.len(),
                pa.len()
            )));
        }
        let mut last = 0.0;
        for (i, (&t, &p)) in times.iter().zip(&pa).enumerate() {
            self.supply_limits
                .check_point(last, t, p)
                .map_err(|e| PyValueError::new_err(format!("profile point {i}: {e}")))?;
            last = t;
        }
        for (&time_s, &pa) in times.iter().zip(&pa) {
            self.send(Command::Supply(SupplyCommand::ProfilePoint { time_s, pa }))?;
        }
        self.send(Command::Supply(SupplyCommand::Start { law }))
    }

    /// Drive the supply line's valves directly: flow-valve duties (fractions in [0, 1]) and
    /// the source and vent valves.
    fn set_supply_open_loop(&self, inlet: f64, outlet: f64, source: bool, vent: bool) -> PyResult<()> {
        check_flow_duties(inlet, outlet).map_err(value_error)?;
        self.send(Command::Supply(SupplyCommand::OpenLoop {
            inlet,
            outlet,
            source,
            vent,
        }))
    }

    /// Volumes the inlet and outlet flow valves have passed since the start, m³.
    fn supply_flow_volumes(&self) -> PyResult<(f64, f64)> {
        self.with_idle(|rt| {
            Ok(rt
                .simulated()
                .ok_or_else(|| not_simulated("the supply's flow meters"))?
                .twin()
                .supply()
                .flow_volumes())
        })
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

    /// Stop regulating the supply line: it goes back on its regulator.
    fn release_supply(&self) -> PyResult<()> {
        self.send(Command::Supply(SupplyCommand::Release))
    }

    /// Simulate a loss of the pump's pressure (`lost=True`) or its return (between runs).
    fn set_pump_lost(&self, lost: bool) -> PyResult<()> {
        self.with_idle(|rt| {
            rt.simulated_mut()
                .ok_or_else(|| not_simulated("a pump fault"))?
                .twin_mut()
                .supply_mut()
                .set_pump_lost(lost);
            Ok(())
        })
    }

    /// Put the supply line at `pa` (Pa gauge) with its flow valves at rest (between runs).
    fn reset_supply(&self, pa: f64) -> PyResult<()> {
        if !(pa.is_finite() && (-1e5..=1e6).contains(&pa)) {
            return Err(PyValueError::new_err(format!(
                "line pressure {pa} Pa is not allowed: it must be finite and in [-1e5, 1e6]"
            )));
        }
        self.with_idle(|rt| {
            let twin = rt
                .simulated_mut()
                .ok_or_else(|| not_simulated("resetting the supply line"))?
                .twin_mut();
            let time = twin.time();
            twin.supply_mut().reset(pa, time);
            Ok(())
        })
    }

    /// Take pin `pin` (row-major) out of service (`enabled=False`: left out of displays, never
    /// hot, no valid force, no closed loop) or put it back.
    fn set_pin_enabled(&self, pin: usize, enabled: bool) -> PyResult<()> {
        let pins = self.rows * self.cols;
        if pin >= pins {
            return Err(PyValueError::new_err(format!(
                "pin must be an index in 0..{pins}, got {pin}"
            )));
        }
        self.send(Command::PinEnabled { pin, enabled })
    }

    /// The band each pin's tracked model is judged against: per quantity (`friction_n`,
    /// `leakage_m3_per_pa_s`, `sensor_zero_count`) the calibrated value and the band's half
    /// width (infinite on a unit with no calibration), as numpy arrays.
    fn tracking_bands<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let b = self
            .bands
            .lock()
            .map_err(|_| PyRuntimeError::new_err("the bands' lock is poisoned"))?;
        for (name, band) in [
            ("friction_n", &b.friction_n),
            ("leakage_m3_per_pa_s", &b.leakage_m3_per_pa_s),
            ("sensor_zero_count", &b.sensor_zero_count),
        ] {
            let entry = PyDict::new(py);
            entry.set_item("value", PyArray1::from_slice(py, &band.value))?;
            entry.set_item("half_width", PyArray1::from_slice(py, &band.half_width))?;
            d.set_item(name, entry)?;
        }
        Ok(d)
    }

    /// Give pin `pin` (row-major) new model values while the device runs (NaN: unchanged):
    /// Coulomb friction (N), leakage (m³/(Pa·s)), the sensor's reading on the bottom stop
    /// (counts). Each is checked against its physical range here; `check_only` sends nothing.
    #[pyo3(signature = (pin, coulomb_n=f64::NAN, leakage_m3_per_pa_s=f64::NAN, sensor_zero_count=f64::NAN, check_only=false))]
    fn recalibrate_pin(
        &self,
        pin: usize,
        coulomb_n: f64,
        leakage_m3_per_pa_s: f64,
        sensor_zero_count: f64,
        check_only: bool,
    ) -> PyResult<()> {
        self.check_pin(pin)?;
        let values = PinRecalibration {
            pin,
            coulomb_n,
            leakage_m3_per_pa_s,
            sensor_zero_count,
        };
        values
            .check(self.full_scale_counts)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        if values.is_empty() {
            return Err(PyValueError::new_err(
                "a recalibration needs at least one of coulomb_n, leakage_m3_per_pa_s, sensor_zero_count",
            ));
        }
        if check_only {
            return Ok(());
        }
        self.send(Command::RecalibratePin(values))?;
        if let Ok(mut bands) = self.bands.lock() {
            bands.apply(&values);
        }
        Ok(())
    }

    /// Every row valve closed, every column sealed, the surface level and every pin idle.
    fn stop_all(&self) -> PyResult<()> {
        self.send(Command::StopAll)
    }

    /// Queue raw signed duties for every row (fractions in [-1, 1]).
    fn set_row_duty(&self, duty: Vec<f64>) -> PyResult<()> {
        if duty.len() != self.rows {
            return Err(PyValueError::new_err(format!(
                "row_duty needs one value per row: {} given, the device has {} rows",
                duty.len(),
                self.rows
            )));
        }
        // One tick's worth of duties: the same value rules as a profile.
        self.check_duty_profile(&duty)?;
        let sender = &self.sender;
        for (row, &duty) in duty.iter().enumerate() {
            sender
                .send(Command::Cell(CellCommand::RowDuty { row, duty }))
                .map_err(|_| PyRuntimeError::new_err("the command queue is full; the loop is not draining it"))?;
        }
        Ok(())
    }

    /// Queue the open/sealed state of every column.
    fn set_column_open(&self, open: Vec<bool>) -> PyResult<()> {
        if open.len() != self.cols {
            return Err(PyValueError::new_err(format!(
                "column_open needs one value per column: {} given, the device has {} columns",
                open.len(),
                self.cols
            )));
        }
        let sender = &self.sender;
        for (col, &open) in open.iter().enumerate() {
            sender
                .send(Command::Cell(CellCommand::ColumnOpen { col, open }))
                .map_err(|_| PyRuntimeError::new_err("the command queue is full; the loop is not draining it"))?;
        }
        Ok(())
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

    /// The twin's true state.
    fn truth<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let t = self.with_idle(|rt| {
            Ok(rt
                .simulated()
                .ok_or_else(|| not_simulated("the true state"))?
                .truth()
                .clone())
        })?;
        let d = PyDict::new(py);
        d.set_item("height_m", PyArray1::from_vec(py, t.height_m))?;
        d.set_item("velocity_m_per_s", PyArray1::from_vec(py, t.velocity_m_per_s))?;
        d.set_item("p1_pa", PyArray1::from_vec(py, t.p1_pa))?;
        d.set_item("p2_pa", PyArray1::from_vec(py, t.p2_pa))?;
        d.set_item("contact_force_n", PyArray1::from_vec(py, t.contact_force_n))?;
        d.set_item("spool_opening", PyArray1::from_vec(py, t.spool_opening))?;
        d.set_item("line_pressure_pa", t.line_pressure_pa)?;
        d.set_item("vent_valve_pressure_pa", t.vent_valve_pressure_pa)?;
        Ok(d)
    }

    /// Put every pin at rest at the given heights (m), valves closed.
    fn reset(&self, heights: Vec<f64>) -> PyResult<()> {
        let n = self.rows * self.cols;
        if heights.len() != n {
            return Err(PyValueError::new_err(format!(
                "reset needs {n} heights, got {}",
                heights.len()
            )));
        }
        let cols = self.cols;
        self.with_idle(|rt| {
            let twin = rt
                .simulated_mut()
                .ok_or_else(|| not_simulated("putting pins at rest"))?
                .twin_mut();
            for (i, &h) in heights.iter().enumerate() {
                let coord = PinCoord {
                    x: i % cols,
                    y: i / cols,
                };
                twin.reset_pin(coord, h).map_err(value_error)?;
            }
            Ok(())
        })
    }

    /// No environment on pin (x, y).
    fn env_free(&self, x: usize, y: usize) -> PyResult<()> {
        self.set_env(x, y, Environment::Free)
    }

    /// A spring on pin (x, y).
    fn env_spring(&self, x: usize, y: usize, stiffness: f64, engage_height: f64) -> PyResult<()> {
        self.set_env(
            x,
            y,
            Environment::Spring {
                stiffness,
                engage_height,
            },
        )
    }

    /// A rigid stop over pin (x, y).
    fn env_stop(&self, x: usize, y: usize, height: f64, stiffness: f64, damping: f64) -> PyResult<()> {
        self.set_env(
            x,
            y,
            Environment::Stop {
                height,
                stiffness,
                damping,
            },
        )
    }

    /// A finger following a height profile over pin (x, y).
    fn env_finger_position(
        &self,
        x: usize,
        y: usize,
        times: Vec<f64>,
        heights: Vec<f64>,
        stiffness: f64,
        damping: f64,
    ) -> PyResult<()> {
        let height = Profile::new(times, heights).map_err(value_error)?;
        self.set_env(
            x,
            y,
            Environment::FingerPosition {
                height,
                stiffness,
                damping,
                start: 0.0,
            },
        )
    }

    /// A finger pressing with a force profile on pin (x, y).
    fn env_finger_force(&self, x: usize, y: usize, times: Vec<f64>, forces: Vec<f64>) -> PyResult<()> {
        let force = Profile::new(times, forces).map_err(value_error)?;
        self.set_env(x, y, Environment::FingerForce { force, start: 0.0 })
    }

    /// A hand pressing a fingertip of `mass` kg through a pad of `stiffness` N/m and
    /// `damping` N·s/m on pin (x, y) with a force profile (N, down; negative lifts), the hand
    /// damped by `hand_damping` N·s/m.
    #[allow(clippy::too_many_arguments)]
    fn env_hand(
        &self,
        x: usize,
        y: usize,
        times: Vec<f64>,
        forces: Vec<f64>,
        mass: f64,
        stiffness: f64,
        damping: f64,
        hand_damping: f64,
    ) -> PyResult<()> {
        let force = Profile::new(times, forces).map_err(value_error)?;
        self.set_env(
            x,
            y,
            Environment::Hand {
                force,
                start: 0.0,
                mass,
                stiffness,
                damping,
                hand_damping,
                tip: 0.0,
                tip_rate: 0.0,
            },
        )
    }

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

/// A recorder's ticks as a dict of numpy arrays (see [`DeviceRuntime::recording`]).
fn recorder_dict<'py>(py: Python<'py>, rec: &Recorder, rows: usize, cols: usize) -> PyResult<Bound<'py, PyDict>> {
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

/// The twin behind the Digital Clay protocol on a pseudo-terminal (`dclay emulate`).
#[pyclass(name = "Emulator", module = "digital_clay._core")]
struct PyEmulator {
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
        let guard = self
            .inner
            .lock()
            .map_err(|_| PyRuntimeError::new_err("emulator lock poisoned"))?;
        let emulator = guard
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("the emulator is stopped"))?;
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
    }

    /// A hand pressing pin (x, y) of the emulated twin with a force profile (N, down).
    fn press(&self, x: usize, y: usize, times: Vec<f64>, forces: Vec<f64>) -> PyResult<()> {
        let force = Profile::new(times, forces).map_err(value_error)?;
        let guard = self
            .inner
            .lock()
            .map_err(|_| PyRuntimeError::new_err("emulator lock poisoned"))?;
        let emulator = guard
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("the emulator is stopped"))?;
        let hand = Environment::hand(force);
        emulator
            .environments()
            .send(PinCoord { x, y }, hand)
            .map_err(PyValueError::new_err)
    }

    /// What the emulator has done: ticks, commands applied, refused frames, frames sent /
    /// dropped / corrupted, armed, the latched fault, watchdog trips, whether it is safe.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let guard = self
            .inner
            .lock()
            .map_err(|_| PyRuntimeError::new_err("emulator lock poisoned"))?;
        let emulator = guard
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("the emulator is stopped"))?;
        let s = emulator.stats();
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
        let mut guard = self
            .inner
            .lock()
            .map_err(|_| PyRuntimeError::new_err("emulator lock poisoned"))?;
        if let Some(mut e) = guard.take() {
            e.stop();
        }
        Ok(())
    }
}

/// One link of the budget: name, usable bytes per second, the basis of that figure, the
/// fraction of it used.
type LinkRow = (String, f64, String, f64);

/// Bytes per tick up and down for `rows × cols` (COBS framing included), and for each link of
/// the budget its name, usable bytes per second, the basis of that figure and the fraction of
/// it the array uses at `rate_hz`.
#[pyfunction]
fn link_budget(rows: usize, cols: usize, rate_hz: f64) -> (usize, usize, Vec<LinkRow>) {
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

/// The compiled core of Digital Clay: the device runtime (the twin or a serial link), the
/// emulator, and the offline tools the Python package wraps.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(parse_device, m)?)?;
    m.add_function(wrap_pyfunction!(haptic_catalog, m)?)?;
    m.add_function(wrap_pyfunction!(estimate_offline, m)?)?;
    m.add_class::<DeviceRuntime>()?;
    m.add_class::<PyEmulator>()?;
    m.add_function(wrap_pyfunction!(link_budget, m)?)?;
    Ok(())
}
