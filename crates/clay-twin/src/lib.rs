//! The physics twin of a Digital Clay device.
//!
//! [`Twin`] holds the state of every pin as contiguous arrays and advances it by one control
//! tick at a time, integrating finer than the tick (`loop.twin_substeps_per_tick`). The row
//! valve is simulated edge by edge: the 100 Hz PWM comparator, the coil's pull-in and drop-out
//! delays (which make the dead band and the saturation), and the spool's first-order motion
//! (eq. 4.10) solved in closed form between switching events. The hydraulic and mechanical
//! states `(p1, y, v)` are integrated with classical Runge–Kutta between those events, so a
//! PWM edge never falls inside an integration step.
//!
//! The matrix drive: row valve `r` feeds a row channel shared by the pins of row `r` whose
//! column adapters are open; the channel is a quasi-static node (flows balance at every stage).
//! Column adapters follow their valves after a switching time.
//!
//! Controllers never see this type: they see the twin through the runtime's `Device` trait.

// Struct-of-arrays loops index several per-pin arrays with one pin index.
#![allow(clippy::needless_range_loop)]

pub mod environment;
pub mod model;

use clay_core::params::DeviceFile;
use clay_core::{Commands, PinCoord, Sensors};
pub use environment::{Environment, Profile, ProfileError};
pub use model::{Inputs, PinModel};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64;

/// Events closer than this are the same event, s.
const EVENT_EPS: f64 = 1e-12;

/// Phase of the PWM carrier at time `t`, in [0, period). A time within [`EVENT_EPS`] of a
/// period boundary is at the boundary, whatever the rounding of `t / period`.
fn carrier_phase(t: f64, period: f64) -> f64 {
    let phase = t - (t / period).floor() * period;
    if phase >= period - EVENT_EPS || phase < EVENT_EPS {
        0.0
    } else {
        phase
    }
}

/// Why a twin could not be built or changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TwinError {
    /// A size is zero or too large.
    #[error("{0}")]
    Shape(String),
    /// A pin coordinate is outside the device.
    #[error("pin ({x}, {y}) is outside the {cols}x{rows} device (x < {cols}, y < {rows})")]
    NoSuchPin {
        /// Column.
        x: usize,
        /// Row.
        y: usize,
        /// Columns of the twin.
        cols: usize,
        /// Rows of the twin.
        rows: usize,
    },
    /// A value is NaN, infinite or outside its range.
    #[error("{what} = {value} is out of range; allowed {min} <= value <= {max}")]
    OutOfRange {
        /// What the value is.
        what: &'static str,
        /// The value given.
        value: f64,
        /// Smallest allowed.
        min: f64,
        /// Largest allowed.
        max: f64,
    },
}

fn check(what: &'static str, value: f64, min: f64, max: f64) -> Result<(), TwinError> {
    if value >= min && value <= max {
        Ok(())
    } else {
        Err(TwinError::OutOfRange { what, value, min, max })
    }
}

/// The true state of every pin, as the twin knows it and a controller cannot.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Truth {
    /// Height above the bottom stop, m.
    pub height_m: Vec<f64>,
    /// Velocity, m/s (up positive).
    pub velocity_m_per_s: Vec<f64>,
    /// Bottom-chamber pressure, Pa gauge.
    pub p1_pa: Vec<f64>,
    /// Top-chamber pressure, Pa gauge.
    pub p2_pa: Vec<f64>,
    /// Downward force of the environment on the pin, N.
    pub contact_force_n: Vec<f64>,
    /// Spool opening, 0 … 1.
    pub spool_opening: Vec<f64>,
}

/// The twin of a device: `rows × cols` pins with their valves, sensors and environments.
#[derive(Debug, Clone)]
pub struct Twin {
    rows: usize,
    cols: usize,
    models: Vec<PinModel>,
    envs: Vec<Environment>,
    truth: Truth,
    /// Row valve direction: +1 supply, −1 sink.
    direction: Vec<f64>,
    /// Row valve PWM comparator output.
    pwm_high: Vec<bool>,
    /// Whether the coil currently holds each row's spool open (after the delays).
    spool_driven: Vec<bool>,
    /// Time of the last PWM edge per row, s.
    last_edge: Vec<f64>,
    /// Spool lift per row, 0 … 1.
    spool_lift: Vec<f64>,
    /// Pressure of each row channel (warm start of its solve), Pa.
    row_pressure: Vec<f64>,
    /// Whether each pin's control adapter is open now.
    adapter_open: Vec<bool>,
    /// Oil pressure trapped on the membrane side when the adapter sealed, Pa.
    adapter_pressure: Vec<f64>,
    /// Last command of each column valve, and when its adapters follow it (s; infinite: done).
    column_command: Vec<bool>,
    column_switch_at: Vec<f64>,
    adapter_conductance: f64,
    adapter_switching: f64,
    /// RK4 scratch for one row: per pin, the start state and four stage derivatives.
    scratch: Vec<[f64; 15]>,
    /// Stage pressures and flows of one row's pins.
    stage_p1: Vec<f64>,
    stage_flow: Vec<f64>,
    time: f64,
    tick: f64,
    substeps: u32,
    resolution: f64,
    zero_count: f64,
    full_scale: f64,
    sensor_noise: f64,
    line_noise: f64,
    rng: Pcg64,
}

impl Twin {
    /// A twin of `rows × cols` pins of the device in `file`, at rest on their bottom stops;
    /// `seed` drives the sensor noise.
    ///
    /// Pins differ as the device file says (spread and overrides). Row valve `r` feeds the row
    /// channel of the pins `(x, r)`; column valve `x` opens or seals their control adapters.
    /// With one column each row valve drives one pin (independent pins). A pin takes the
    /// parameters of the physical pin with its index; a row valve those of its pin `(0, r)`.
    pub fn new(file: &DeviceFile, rows: usize, cols: usize, seed: u64) -> Result<Self, TwinError> {
        if rows == 0 || cols == 0 || rows * cols > 1_000_000 {
            return Err(TwinError::Shape(format!(
                "rows and cols must be at least 1 and rows*cols at most 1000000 (got rows={rows}, cols={cols})"
            )));
        }
        let n = rows * cols;
        // Pins take the parameters of the physical pin with the same id, so a 25x1 twin of a
        // 5x5 device has the device's 25 pins.
        let device_cols = file.device.cols;
        let models: Vec<PinModel> = (0..n)
            .map(|i| {
                let physical = PinCoord {
                    x: i % device_cols,
                    y: i / device_cols,
                };
                PinModel::for_pin(file, physical)
            })
            .collect();
        let full_scale = ((1u64 << file.sensor.adc_bits) - 1) as f64;
        let mut twin = Self {
            rows,
            cols,
            envs: vec![Environment::Free; n],
            truth: Truth {
                height_m: vec![0.0; n],
                velocity_m_per_s: vec![0.0; n],
                p1_pa: vec![0.0; n],
                p2_pa: vec![0.0; n],
                contact_force_n: vec![0.0; n],
                spool_opening: vec![0.0; n],
            },
            direction: vec![1.0; rows],
            pwm_high: vec![false; rows],
            spool_driven: vec![false; rows],
            last_edge: vec![0.0; rows],
            spool_lift: vec![0.0; rows],
            row_pressure: vec![0.0; rows],
            adapter_open: vec![true; n],
            adapter_pressure: vec![0.0; n],
            column_command: vec![true; cols],
            column_switch_at: vec![f64::INFINITY; cols],
            adapter_conductance: file.adapter.conductance_m3_per_pa_s,
            adapter_switching: file.adapter.switching_time_s,
            scratch: vec![[0.0; 15]; cols],
            stage_p1: vec![0.0; cols],
            stage_flow: vec![0.0; cols],
            models,
            time: 0.0,
            tick: file.loop_.tick_period_s,
            substeps: file.loop_.twin_substeps_per_tick,
            resolution: file.sensor.resolution_m,
            zero_count: file.sensor.zero_count,
            full_scale,
            sensor_noise: file.sensor.noise_std_m,
            line_noise: file.supply.line_sensor_noise_std_pa,
            rng: Pcg64::seed_from_u64(seed),
        };
        twin.reset_all(0.0);
        Ok(twin)
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Number of pins.
    pub fn pins(&self) -> usize {
        self.models.len()
    }

    /// Device time, s.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Control tick period, s.
    pub fn tick_period(&self) -> f64 {
        self.tick
    }

    /// Change the control tick period, s (must not exceed the PWM period).
    pub fn set_tick_period(&mut self, period: f64) -> Result<(), TwinError> {
        let pwm = self.models[0].pwm_period;
        check("tick period (s)", period, 1e-5, pwm)?;
        self.tick = period;
        Ok(())
    }

    /// The resolved parameters of every pin.
    pub fn models(&self) -> &[PinModel] {
        &self.models
    }

    /// The true state of every pin.
    pub fn truth(&self) -> &Truth {
        &self.truth
    }

    fn index(&self, coord: PinCoord) -> Result<usize, TwinError> {
        if coord.x >= self.cols || coord.y >= self.rows {
            return Err(TwinError::NoSuchPin {
                x: coord.x,
                y: coord.y,
                cols: self.cols,
                rows: self.rows,
            });
        }
        Ok(coord.index(self.cols))
    }

    /// Put one pin at rest at `height` m with its valve closed and its chamber at the
    /// pressure that holds it.
    pub fn reset_pin(&mut self, coord: PinCoord, height: f64) -> Result<(), TwinError> {
        let i = self.index(coord)?;
        check("height (m)", height, 0.0, self.models[i].stroke)?;
        self.reset_index(i, height);
        Ok(())
    }

    /// Put every pin at rest at `height` m.
    pub fn reset_all(&mut self, height: f64) {
        for i in 0..self.pins() {
            let h = height.clamp(0.0, self.models[i].stroke);
            self.reset_index(i, h);
        }
    }

    fn reset_index(&mut self, i: usize, height: f64) {
        let m = &self.models[i];
        let p1 = m.rest_pressure();
        self.truth.height_m[i] = height;
        self.truth.velocity_m_per_s[i] = 0.0;
        self.truth.p1_pa[i] = p1;
        self.truth.p2_pa[i] = m.top_pressure(p1, 0.0);
        self.truth.spool_opening[i] = 0.0;
        let row = i / self.cols;
        self.pwm_high[row] = false;
        self.spool_driven[row] = false;
        self.last_edge[row] = self.time;
        self.spool_lift[row] = 0.0;
        self.row_pressure[row] = p1;
        self.adapter_pressure[i] = p1;
        self.truth.contact_force_n[i] = self.envs[i].force(height, 0.0, self.time);
    }

    /// Check an environment for pin `coord` without installing it: the same rules as
    /// [`Twin::set_environment`], so that a caller on another thread can validate before it
    /// hands the environment to the loop.
    pub fn check_environment(&self, coord: PinCoord, env: &Environment) -> Result<(), TwinError> {
        let i = self.index(coord)?;
        let stroke = self.models[i].stroke;
        match env {
            Environment::Free => {}
            Environment::Spring {
                stiffness,
                engage_height,
            } => {
                check("spring stiffness (N/m)", *stiffness, 0.0, 1e5)?;
                check("spring engage height (m)", *engage_height, 0.0, stroke)?;
            }
            Environment::Stop {
                height,
                stiffness,
                damping,
            } => {
                check("stop height (m)", *height, 0.0, stroke)?;
                check("stop stiffness (N/m)", *stiffness, 1.0, 1e6)?;
                check("stop damping (N s/m)", *damping, 0.0, 100.0)?;
            }
            Environment::FingerPosition {
                height,
                stiffness,
                damping,
                ..
            } => {
                check("finger stiffness (N/m)", *stiffness, 1.0, 1e6)?;
                check("finger damping (N s/m)", *damping, 0.0, 100.0)?;
                check("finger height (m, largest absolute value)", height.max_abs(), 0.0, 1.0)?;
            }
            Environment::FingerForce { force, .. } => {
                check("finger force (N, largest absolute value)", force.max_abs(), 0.0, 50.0)?;
            }
        }
        Ok(())
    }

    /// Set the environment of one pin. Profiles of fingers start at the current time.
    pub fn set_environment(&mut self, coord: PinCoord, env: Environment) -> Result<(), TwinError> {
        self.check_environment(coord, &env)?;
        let i = self.index(coord)?;
        self.install_environment(i, env);
        Ok(())
    }

    /// Install an already checked environment on pin `index` (row-major) and return the one it
    /// replaces (or `env` itself if there is no such pin). Moves only: no allocation, no
    /// deallocation (the caller drops the old one where that is allowed). Profiles of fingers
    /// start at the current time.
    pub fn install_environment(&mut self, index: usize, env: Environment) -> Environment {
        let env = match env {
            Environment::FingerPosition {
                height,
                stiffness,
                damping,
                ..
            } => Environment::FingerPosition {
                height,
                stiffness,
                damping,
                start: self.time,
            },
            Environment::FingerForce { force, .. } => Environment::FingerForce {
                force,
                start: self.time,
            },
            other => other,
        };
        match self.envs.get_mut(index) {
            Some(slot) => std::mem::replace(slot, env),
            None => env,
        }
    }

    /// The environment of one pin.
    pub fn environment(&self, coord: PinCoord) -> Result<&Environment, TwinError> {
        Ok(&self.envs[self.index(coord)?])
    }

    /// Sample the sensors at the current time: quantised, noisy heights and line pressure.
    /// Allocation-free.
    pub fn sense(&mut self, out: &mut Sensors) {
        out.time_s = self.time;
        for (i, h) in out.heights_m.iter_mut().enumerate() {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            let analogue = self.truth.height_m[i] + self.sensor_noise * z;
            let count = (self.zero_count + analogue / self.resolution)
                .round()
                .clamp(0.0, self.full_scale);
            *h = (count - self.zero_count) * self.resolution;
        }
        let z: f64 = StandardNormal.sample(&mut self.rng);
        out.line_pressure_pa = self.models[0].supply + self.line_noise * z;
    }

    /// Advance the whole twin by one control tick under `commands`. Allocation-free.
    ///
    /// Duties are clamped to [-1, 1]; a NaN duty closes the valve. A column's adapters follow
    /// its command `adapter.switching_time_s` after it changes (at tick resolution).
    pub fn step(&mut self, commands: &Commands) {
        let t0 = self.time;
        let t1 = t0 + self.tick;
        for col in 0..self.cols {
            let command = commands.column_open.get(col).copied().unwrap_or(false);
            if command != self.column_command[col] {
                self.column_command[col] = command;
                self.column_switch_at[col] = t0 + self.adapter_switching;
            }
            if t0 + 0.5 * self.tick >= self.column_switch_at[col] {
                self.column_switch_at[col] = f64::INFINITY;
                for row in 0..self.rows {
                    self.switch_adapter(row * self.cols + col, command);
                }
            }
        }
        for row in 0..self.rows {
            let duty = commands.row_duty.get(row).copied().unwrap_or(0.0);
            let duty = if duty.is_nan() { 0.0 } else { duty.clamp(-1.0, 1.0) };
            self.advance_row(row, t0, t1, duty);
        }
        self.time = t1;
    }

    /// The parameters of row `r`'s valve (those of its pin `(0, r)`).
    fn valve_model(&self, r: usize) -> &PinModel {
        &self.models[r * self.cols]
    }

    /// PWM comparator output of row `r`'s valve at time `t` for duty magnitude `d`.
    fn comparator(&self, r: usize, t: f64, d: f64) -> bool {
        let period = self.valve_model(r).pwm_period;
        d >= 1.0 || carrier_phase(t, period) < d * period - EVENT_EPS
    }

    /// Time of the next PWM edge of row `r`'s valve after `t`, if any.
    fn next_pwm_edge(&self, r: usize, t: f64, d: f64) -> Option<f64> {
        let period = self.valve_model(r).pwm_period;
        let start = t - carrier_phase(t, period);
        if self.pwm_high[r] {
            (d < 1.0).then(|| (start + d * period).max(t))
        } else {
            (d > 0.0).then_some(start + period)
        }
    }

    fn advance_row(&mut self, r: usize, t0: f64, t1: f64, duty: f64) {
        if duty > 0.0 {
            self.direction[r] = 1.0;
        } else if duty < 0.0 {
            self.direction[r] = -1.0;
        }
        let d = duty.abs();
        let level = self.comparator(r, t0, d);
        if level != self.pwm_high[r] {
            self.pwm_high[r] = level;
            self.last_edge[r] = t0;
        }
        let h = (t1 - t0) / self.substeps as f64;
        let mut t = t0;
        for k in 1..=self.substeps {
            let sub_end = if k == self.substeps { t1 } else { t0 + k as f64 * h };
            while t < sub_end - EVENT_EPS {
                let edge = self.next_pwm_edge(r, t, d);
                let switch = self.pending_switch(r);
                let mut te = sub_end;
                if let Some(e) = edge {
                    te = te.min(e);
                }
                if let Some(s) = switch {
                    te = te.min(s);
                }
                let te = te.max(t);
                if te - t > EVENT_EPS {
                    self.integrate_row(r, t, te);
                }
                t = te;
                if edge.is_some_and(|e| e <= t + EVENT_EPS) {
                    self.pwm_high[r] = !self.pwm_high[r];
                    self.last_edge[r] = t;
                }
                if self.pending_switch(r).is_some_and(|s| s <= t + EVENT_EPS) {
                    self.spool_driven[r] = self.pwm_high[r];
                }
            }
            t = sub_end;
        }
        for i in r * self.cols..(r + 1) * self.cols {
            let y = self.truth.height_m[i];
            let v = self.truth.velocity_m_per_s[i];
            self.truth.p2_pa[i] = self.models[i].top_pressure(self.truth.p1_pa[i], v);
            self.truth.contact_force_n[i] = self.envs[i].force(y, v, t1);
            self.truth.spool_opening[i] = self.spool_lift[r];
        }
    }

    /// Seal or open the control adapter of pin `i`. Sealing cuts the membrane's compliance off
    /// the pin chamber and traps the membrane side at the chamber pressure; opening mixes the
    /// two volumes again, conserving oil: the chamber pressure jumps to the capacitance-weighted
    /// mean.
    fn switch_adapter(&mut self, i: usize, open: bool) {
        if open == self.adapter_open[i] {
            return;
        }
        let m = &self.models[i];
        let p1 = self.truth.p1_pa[i];
        if open {
            let membrane = m.c1_open - m.c1_sealed;
            self.truth.p1_pa[i] = (m.c1_sealed * p1 + membrane * self.adapter_pressure[i]) / m.c1_open;
        } else {
            self.adapter_pressure[i] = p1;
        }
        self.adapter_open[i] = open;
    }

    /// When the spool drive of row `r`'s valve will follow the PWM level, if it differs.
    fn pending_switch(&self, r: usize) -> Option<f64> {
        let m = self.valve_model(r);
        if self.pwm_high[r] == self.spool_driven[r] {
            return None;
        }
        let delay = if self.pwm_high[r] {
            m.opening_delay
        } else {
            m.closing_delay
        };
        Some(self.last_edge[r] + delay)
    }

    /// Flows from row `r`'s valve into its pins at pressures `p1` (one per column; only open
    /// adapters take flow), written into `flows`. One open pin takes the valve's flow directly;
    /// several share the row channel, whose pressure balances the valve against the adapters.
    fn row_flows(&mut self, r: usize, lift: f64, p1: &[f64], flows: &mut [f64]) {
        let cols = self.cols;
        let base = r * cols;
        let dir = self.direction[r];
        let open = (0..cols).filter(|&j| self.adapter_open[base + j]).count();
        flows.fill(0.0);
        if open == 0 {
            return;
        }
        let valve = &self.models[base];
        if open == 1 {
            let j = (0..cols).find(|&j| self.adapter_open[base + j]).unwrap_or(0);
            flows[j] = valve.valve_flow(p1[j], lift, dir);
            self.row_pressure[r] = p1[j];
            return;
        }
        // Σ flows through the open adapters = valve flow: f(p) is strictly decreasing in p.
        let g = self.adapter_conductance;
        let (mut lo, mut hi) = (valve.sink.min(valve.supply) - 1e5, valve.supply.max(valve.sink) + 1e5);
        for j in 0..cols {
            if self.adapter_open[base + j] {
                lo = lo.min(p1[j] - 1e5);
                hi = hi.max(p1[j] + 1e5);
            }
        }
        let balance = |p: f64| {
            let mut out = 0.0;
            for j in 0..cols {
                if self.adapter_open[base + j] {
                    out += g * (p - p1[j]);
                }
            }
            valve.valve_flow(p, lift, dir) - out
        };
        let mut p = self.row_pressure[r].clamp(lo, hi);
        // Safeguarded Newton: a Newton step inside the bracket, else bisection.
        let scale = g * open as f64 * (hi - lo);
        for _ in 0..60 {
            let f = balance(p);
            if f.abs() <= 1e-12 * scale {
                break;
            }
            if f > 0.0 {
                lo = p;
            } else {
                hi = p;
            }
            let slope = valve.valve_flow_slope(p, lift, dir) - g * open as f64;
            let newton = p - f / slope;
            p = if newton >= lo && newton <= hi {
                newton
            } else {
                0.5 * (lo + hi)
            };
            if hi - lo < 1e-9 {
                break;
            }
        }
        self.row_pressure[r] = p;
        for j in 0..cols {
            if self.adapter_open[base + j] {
                flows[j] = g * (p - p1[j]);
            }
        }
    }

    /// Integrate row `r`'s pins from `ta` to `tb` with no valve event in between (one RK4
    /// step; the spool lift is exact; the row channel is solved at every stage).
    fn integrate_row(&mut self, r: usize, ta: f64, tb: f64) {
        let cols = self.cols;
        let base = r * cols;
        let h = tb - ta;
        let (tau, x0) = (self.valve_model(r).tau_spool, self.spool_lift[r]);
        let target = if self.spool_driven[r] { 1.0 } else { 0.0 };
        let lift_at = |dt: f64| target + (x0 - target) * (-dt / tau).exp();
        // Per pin: [p1, y, v] at the start, then the stage derivatives k1..k4 as (dp1, dy, dv).
        let mut scratch = std::mem::take(&mut self.scratch);
        let mut p_stage = std::mem::take(&mut self.stage_p1);
        let mut q_stage = std::mem::take(&mut self.stage_flow);
        for (j, s) in scratch.iter_mut().enumerate() {
            let i = base + j;
            s[0] = self.truth.p1_pa[i];
            s[1] = self.truth.height_m[i];
            s[2] = self.truth.velocity_m_per_s[i];
        }
        // Classical RK4: stage k evaluates at start + c_k·h·k_{k−1}.
        for (stage, c) in [0.0, 0.5, 0.5, 1.0].into_iter().enumerate() {
            let state = |s: &[f64; 15], n: usize| {
                if stage == 0 {
                    s[n]
                } else {
                    s[n] + c * h * s[3 * stage + n]
                }
            };
            for (j, s) in scratch.iter().enumerate() {
                p_stage[j] = state(s, 0);
            }
            self.row_flows(r, lift_at(c * h), &p_stage, &mut q_stage);
            for j in 0..cols {
                let i = base + j;
                let (p1, y, v) = (state(&scratch[j], 0), state(&scratch[j], 1), state(&scratch[j], 2));
                let input = Inputs {
                    valve_flow: q_stage[j],
                    adapter_open: self.adapter_open[i],
                    external_force: self.envs[i].force(y, v, ta + c * h),
                };
                let d = self.models[i].derivatives(p1, y, v, &input);
                let k = 3 + 3 * stage;
                scratch[j][k] = d.dp1;
                scratch[j][k + 1] = d.dy;
                scratch[j][k + 2] = d.dv;
            }
        }
        for (j, s) in scratch.iter().enumerate() {
            let i = base + j;
            let m = &self.models[i];
            let sixth = h / 6.0;
            let combine = |n: usize| s[n] + sixth * (s[3 + n] + 2.0 * s[6 + n] + 2.0 * s[9 + n] + s[12 + n]);
            let (mut p1n, mut yn, mut vn) = (combine(0), combine(1), combine(2));
            // End stops are inelastic: the pin stops where it meets them.
            if yn <= 0.0 {
                yn = 0.0;
                vn = vn.max(0.0);
            } else if yn >= m.stroke {
                yn = m.stroke;
                vn = vn.min(0.0);
            }
            p1n = p1n.max(m.vapour);
            self.truth.p1_pa[i] = p1n;
            self.truth.height_m[i] = yn;
            self.truth.velocity_m_per_s[i] = vn;
        }
        self.scratch = scratch;
        self.stage_p1 = p_stage;
        self.stage_flow = q_stage;
        self.spool_lift[r] = lift_at(h);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_row_channel_conserves_flow() {
        let file = DeviceFile::from_toml_str(include_str!("../../../devices/gt-5x5.toml"), "gt").unwrap();
        let mut twin = Twin::new(&file, 1, 3, 0).unwrap();
        let mut flows = [0.0; 3];
        for (lift, dir) in [(0.0, 1.0), (0.8, 1.0), (1.0, -1.0)] {
            twin.direction[0] = dir;
            twin.row_flows(0, lift, &[94e3, 85e3, 70e3], &mut flows);
            let total: f64 = flows.iter().sum();
            let valve = twin.models[0].valve_flow(twin.row_pressure[0], lift, dir);
            assert!(
                (total - valve).abs() <= 1e-9 * valve.abs().max(1e-9),
                "{flows:?} vs valve {valve}"
            );
            if lift == 0.0 {
                assert!(flows[0] < 0.0 && flows[2] > 0.0, "{flows:?}");
            }
        }
    }
}
