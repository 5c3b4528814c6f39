//! The physics twin of a Digital Clay device, split by what it models:
//!
//! * `valve`: each row valve's PWM, coil delays and spool (event scheduling);
//! * `row_channel`: the matrix drive's row channels (node solve) and the RK4 integration of
//!   the pins' `(p1, y, v)` between valve events;
//! * [`clay_core::physics`]: one pin's parameters and equations (shared with the estimators);
//! * `sensor`: the displacement sensors and the line pressure sensor;
//! * [`supply`]: the supply line feeding the row valves;
//! * [`environment`]: what touches the pins (springs, stops, fingers).
//!
//! [`Twin`] holds the state of every pin as contiguous arrays and advances it by one control
//! tick at a time, integrating finer than the tick (`loop.twin_substeps_per_tick`), with every
//! PWM edge and coil switch on a step boundary. Column adapters follow their valves after a
//! switching time. Controllers never see this type: they see the twin through the runtime's
//! `Device` trait.

// Struct-of-arrays loops index several per-pin arrays with one pin index.
#![allow(clippy::needless_range_loop)]

pub mod environment;
mod pin_step;
mod row_channel;
mod rows;
mod sensor;
pub mod supply;
mod valve;

use clay_core::params::DeviceFile;
pub use clay_core::physics::{Inputs, PinModel};
use clay_core::{Commands, PinCoord, Sensors};
pub use environment::{Environment, Profile, ProfileError};
use row_channel::RowScratch;
use rows::{Block, OwnTick, SubStep};
pub use supply::Supply;
use valve::PwmValve;

/// Arrays of at least this many pins advance their rows in parallel blocks, one per thread of
/// the global pool; smaller ones on the calling thread (a fork–join costs microseconds).
pub const PARALLEL_MIN_PINS: usize = 2048;

/// A sub-step forks its rows between threads only when at least this many pins are driven on
/// them (each costs ≈0.15 µs a sub-step; a fork–join a few µs).
pub const PARALLEL_MIN_DRIVEN_PINS: usize = 256;

fn parallel_blocks(rows: usize, cols: usize) -> usize {
    if rows * cols >= PARALLEL_MIN_PINS {
        rayon::current_num_threads().clamp(1, rows)
    } else {
        1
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
    /// Supply-line pressure, Pa gauge.
    pub line_pressure_pa: f64,
    /// Pressure at the large outlet (vent) valve's end of its pipe, Pa gauge: the line's
    /// while the pipe's oil column rests; its water hammer while the valve is pulsed.
    pub vent_valve_pressure_pa: f64,
}

/// The twin of a device: `rows × cols` pins with their valves, sensors and environments.
#[derive(Debug, Clone)]
pub struct Twin {
    rows: usize,
    cols: usize,
    models: Vec<PinModel>,
    envs: Vec<Environment>,
    truth: Truth,
    /// The row valves.
    valves: Vec<PwmValve>,
    /// This tick's duty magnitude of each row valve.
    magnitude: Vec<f64>,
    /// Pressure of each row channel (warm start of its solve), Pa.
    channel_pressure: Vec<f64>,
    /// Hydraulic conductance of an open adapter, m³/(Pa·s).
    conductance: f64,
    /// The integrator's scratch, one per block of rows advanced in parallel.
    scratch: Vec<RowScratch>,
    /// Volume each row drew from the supply over the last sub-step, m³.
    drawn: Vec<f64>,
    /// Whether each row's only open pin is on its own this tick (its valve stays shut).
    isolated: Vec<bool>,
    /// Whether each pin's control adapter is open now.
    adapter_open: Vec<bool>,
    /// Oil pressure trapped on the membrane side when the adapter sealed, Pa.
    adapter_pressure: Vec<f64>,
    /// Last command of each column valve, and when its adapters follow it (s; infinite: done).
    column_command: Vec<bool>,
    column_switch_at: Vec<f64>,
    adapter_switching: f64,
    /// The columns whose adapters are open now, and every column (the row integrator's
    /// member lists at reduced and at full fidelity).
    open_columns: Vec<usize>,
    all_columns: Vec<usize>,
    /// A sealed, untouched pin slower than this is integrated lazily, m/s (the device file's;
    /// 0: every pin on its row's sub-steps).
    quiet_speed: f64,
    /// Every pin on its row's sub-steps, whatever `quiet_speed` says.
    full: bool,
    /// Per pin: ticks of quiet time not yet integrated (0: the pin is integrated to now).
    owed: Vec<u32>,
    /// The step each pin on its own proposes for its next Dormand–Prince step, s.
    own_step: Vec<f64>,
    /// Ticks stepped since the twin was built (staggers the quiet pins' steps).
    ticks: u64,
    time: f64,
    tick: f64,
    substeps: u32,
    sensors: sensor::Sensors,
    supply: Supply,
}

impl Twin {
    /// A twin of `rows × cols` pins of the device in `file`, at rest on their bottom stops;
    /// `seed` drives the sensor noise.
    ///
    /// Pins differ as the device file says (spread and overrides). Row valve `r` feeds the row
    /// channel of the pins `(x, r)`; column valve `x` opens or seals their control adapters.
    /// With one column each row valve drives one pin (independent pins). A pin takes the
    /// parameters of the file's pin with its index (pin `i` of a twin smaller than its file is
    /// the file's pin `(i % file cols, i / file cols)`); a row valve those of its first pin, the
    /// twin's pin `(0, r)`, index `r·cols`.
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
                line_pressure_pa: file.supply.supply_pressure_pa,
                vent_valve_pressure_pa: file.supply.supply_pressure_pa,
            },
            valves: (0..rows).map(|r| PwmValve::new(&models[r * cols])).collect(),
            magnitude: vec![0.0; rows],
            channel_pressure: vec![0.0; rows],
            conductance: file.adapter.conductance_m3_per_pa_s,
            scratch: vec![RowScratch::new(cols); parallel_blocks(rows, cols)],
            drawn: vec![0.0; rows],
            isolated: vec![false; rows],
            adapter_open: vec![true; n],
            adapter_pressure: vec![0.0; n],
            column_command: vec![true; cols],
            column_switch_at: vec![f64::INFINITY; cols],
            adapter_switching: file.adapter.switching_time_s,
            open_columns: (0..cols).collect(),
            all_columns: (0..cols).collect(),
            quiet_speed: file.loop_.twin_quiet_speed_m_per_s,
            full: false,
            owed: vec![0; n],
            own_step: vec![file.loop_.tick_period_s / 4.0; n],
            ticks: 0,
            models,
            time: 0.0,
            tick: file.loop_.tick_period_s,
            substeps: file.loop_.twin_substeps_per_tick,
            sensors: sensor::Sensors::new(file, (0..n).map(|i| (i % device_cols, i / device_cols)), seed),
            supply: Supply::new(file),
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

    /// Integrate every pin on its row's sub-steps, quiet or not (`true`), or sealed pins on
    /// their own and quiet ones lazily in implicit steps (`false`, the default unless the
    /// device file's `loop.twin_quiet_speed_m_per_s` is 0). The full-fidelity integration is
    /// the reference the shortcuts are tested against.
    pub fn set_full_fidelity(&mut self, full: bool) {
        self.full = full;
    }

    /// Whether every pin is integrated on its row's sub-steps (see [`Twin::set_full_fidelity`]).
    pub fn full_fidelity(&self) -> bool {
        self.full || self.quiet_speed == 0.0
    }

    /// Integration sub-steps per tick of the pins on their rows' sub-steps.
    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    /// Change the integration sub-steps per tick (1 … 10000).
    pub fn set_substeps(&mut self, substeps: u32) -> Result<(), TwinError> {
        check("sub-steps per tick", substeps as f64, 1.0, 10_000.0)?;
        self.substeps = substeps;
        Ok(())
    }

    /// The resolved parameters of every pin.
    pub fn models(&self) -> &[PinModel] {
        &self.models
    }

    /// The true state of every pin. A quiet pin (sealed, untouched, creeping) is integrated
    /// every few ticks ([`Twin::set_full_fidelity`]): its state may lag the present by up to
    /// 9 ticks, nanometres at its speed.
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
        self.owed[i] = 0;
        self.own_step[i] = 0.25 * self.tick;
        let m = &self.models[i];
        let p1 = m.rest_pressure();
        self.truth.height_m[i] = height;
        self.truth.velocity_m_per_s[i] = 0.0;
        self.truth.p1_pa[i] = p1;
        self.truth.p2_pa[i] = m.top_pressure(p1, 0.0);
        self.truth.spool_opening[i] = 0.0;
        let row = i / self.cols;
        self.valves[row].reset(self.time);
        self.channel_pressure[row] = p1;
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
            Environment::Hand {
                force,
                mass,
                stiffness,
                damping,
                hand_damping,
                ..
            } => {
                check("hand force (N, largest absolute value)", force.max_abs(), 0.0, 50.0)?;
                check("fingertip mass (kg)", *mass, 1e-3, 5.0)?;
                check("fingertip pad stiffness (N/m)", *stiffness, 1.0, 1e5)?;
                check("fingertip pad damping (N s/m)", *damping, 0.0, 100.0)?;
                check("hand damping (N s/m)", *hand_damping, 0.0, 100.0)?;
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
        if index < self.pins() {
            self.catch_up(index);
        }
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
            // The fingertip starts at rest, just touching the pin.
            Environment::Hand {
                force,
                mass,
                stiffness,
                damping,
                hand_damping,
                ..
            } => Environment::Hand {
                force,
                start: self.time,
                mass,
                stiffness,
                damping,
                hand_damping,
                tip: self.truth.height_m.get(index).copied().unwrap_or(0.0),
                tip_rate: 0.0,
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
        out.line_pressure_pa = self
            .sensors
            .sample(&self.truth.height_m, self.supply.pressure(), &mut out.heights_m);
    }

    /// The supply line.
    pub fn supply(&self) -> &Supply {
        &self.supply
    }

    /// The supply line, mutably (faults, resets between runs).
    pub fn supply_mut(&mut self) -> &mut Supply {
        &mut self.supply
    }

    /// Advance the whole twin by one control tick under `commands`. Allocation-free.
    ///
    /// Duties are clamped to [-1, 1]; a NaN duty closes the valve. A column's adapters follow
    /// its command `adapter.switching_time_s` after it changes (at tick resolution).
    pub fn step(&mut self, commands: &Commands) {
        let t0 = self.time;
        let t1 = t0 + self.tick;
        let mut switched = false;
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
                switched = true;
            }
        }
        if switched {
            // Adapters switch by column: row 0's are every row's. (Capacity is `cols`: no
            // allocation.)
            let open = &self.adapter_open[..self.cols];
            self.open_columns.clear();
            self.open_columns.extend((0..self.cols).filter(|&c| open[c]));
        }
        // Every row valve takes its duty at the tick's start.
        for row in 0..self.rows {
            let duty = commands.row_duty.get(row).copied().unwrap_or(0.0);
            let duty = if duty.is_nan() { 0.0 } else { duty.clamp(-1.0, 1.0) };
            self.magnitude[row] = self.valves[row].command(t0, duty);
        }
        self.supply.command(commands, t0);
        // Sub-step by sub-step: every row at the line's pressure of the sub-step's start, then
        // the line under the flow the rows drew over it (operator splitting at 50 µs).
        let h = self.tick / self.substeps as f64;
        let full = self.full_fidelity();
        // A row whose valve stays shut all tick (no PWM, or pulses shorter than the pull-in
        // delay) moves no oil through its valve. With one open pin, that pin goes on its own
        // with the sealed ones. Several open pins share the channel and exchange oil even at
        // rest (their leaks differ: ≈1 µm in a second), so they stay on the sub-steps. Pins of
        // rows that drive again first take the quiet time they owe.
        for r in 0..self.rows {
            self.isolated[r] = !full
                && self.open_columns.len() == 1
                && self.valves[r].stays_shut(t0, t1, self.magnitude[r], self.models[r * self.cols].overlap);
            if !self.isolated[r] {
                for k in 0..self.open_columns.len() {
                    self.catch_up(r * self.cols + self.open_columns[k]);
                }
            }
        }
        // Fork only for enough work: a handful of driven pins is quicker on one thread.
        let driven_rows = self.isolated.iter().filter(|&&i| !i).count();
        // Borrowed out for the sub-steps (moves, no allocation), put back after.
        let members = std::mem::take(if full {
            &mut self.all_columns
        } else {
            &mut self.open_columns
        });
        for k in 1..=self.substeps {
            let ta = t0 + (k - 1) as f64 * h;
            let tb = if k == self.substeps { t1 } else { t0 + k as f64 * h };
            let sub = SubStep {
                ta,
                tb,
                supply: self.supply.pressure(),
                conductance: self.conductance,
                members: &members,
            };
            let (block, scratch) = self.blocks();
            let scratch = if members.len() * driven_rows >= PARALLEL_MIN_DRIVEN_PINS {
                scratch
            } else {
                &mut scratch[..1]
            };
            block.for_each_block(scratch, &|b: &mut Block<'_>, s: &mut RowScratch| {
                b.advance_rows(&sub, s)
            });
            let drawn: f64 = self.drawn.iter().sum();
            self.supply.advance(ta, tb, drawn / (tb - ta));
        }
        if full {
            self.all_columns = members;
        } else {
            self.open_columns = members;
        }
        if !full {
            let own = OwnTick {
                t0,
                tick: self.tick,
                h,
                substeps: self.substeps,
                quiet_speed: self.quiet_speed,
                ticks: self.ticks,
            };
            // On one thread: mostly quiet pins owing a tick (a few ns each), less than a
            // fork–join costs on this kind of machine.
            let (block, scratch) = self.blocks();
            block.for_each_block(&mut scratch[..1], &|b: &mut Block<'_>, _: &mut RowScratch| {
                b.step_on_their_own(&own)
            });
        }
        for r in 0..self.rows {
            for i in r * self.cols..(r + 1) * self.cols {
                self.truth.spool_opening[i] = self.valves[r].lift;
                // A pin that has owed its ticks since before this one has not moved, and its
                // environment has not changed (installing one catches the pin up): what was
                // computed for it stands.
                if self.owed[i] > 1 {
                    continue;
                }
                let y = self.truth.height_m[i];
                let v = self.truth.velocity_m_per_s[i];
                self.truth.p2_pa[i] = self.models[i].top_pressure(self.truth.p1_pa[i], v);
                self.truth.contact_force_n[i] = self.envs[i].force(y, v, t1);
            }
        }
        self.truth.line_pressure_pa = self.supply.pressure();
        self.truth.vent_valve_pressure_pa = self.supply.valve_end_pressure();
        self.time = t1;
        self.ticks += 1;
    }

    /// The whole twin as one block of rows, with the scratch of its parallel blocks.
    fn blocks(&mut self) -> (Block<'_>, &mut [RowScratch]) {
        let block = Block {
            first_row: 0,
            cols: self.cols,
            models: &self.models,
            adapter_open: &self.adapter_open,
            magnitude: &self.magnitude,
            isolated: &self.isolated,
            envs: &mut self.envs,
            valves: &mut self.valves,
            channel_pressure: &mut self.channel_pressure,
            p1: &mut self.truth.p1_pa,
            height: &mut self.truth.height_m,
            velocity: &mut self.truth.velocity_m_per_s,
            owed: &mut self.owed,
            own_step: &mut self.own_step,
            drawn: &mut self.drawn,
        };
        (block, &mut self.scratch)
    }

    /// Integrate the quiet time pin `i` owes (see [`Block::step_on_their_own`]).
    fn catch_up(&mut self, i: usize) {
        let t = &mut self.truth;
        rows::catch_up(
            &self.models[i],
            self.adapter_open[i],
            &mut self.owed[i],
            [&mut t.p1_pa[i], &mut t.height_m[i], &mut t.velocity_m_per_s[i]],
            self.tick,
        );
    }

    /// Seal or open the control adapter of pin `i`. Sealing cuts the membrane's compliance off
    /// the pin chamber and traps the membrane side at the chamber pressure; opening mixes the
    /// two volumes again, conserving oil: the chamber pressure jumps to the capacitance-weighted
    /// mean.
    fn switch_adapter(&mut self, i: usize, open: bool) {
        if open == self.adapter_open[i] {
            return;
        }
        self.catch_up(i);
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
}
