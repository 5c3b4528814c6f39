//! The controller interface of the cell and surface levels, and the open-loop controller.

use crate::estimators::{DutyLine, VelocityEstimator};
use crate::io::{Commands, Sensors};
use crate::observers::{Dob, ForceObserver, NonlinearKalman, PinPhysics, Pio, Validity};
use crate::params::DeviceFile;

/// A fixed-size message from the API level to the active controller. It crosses the
/// lock-free command queue, so it must stay `Copy` and allocation-free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// Raw signed duty of one row valve, fraction in [-1, 1].
    RowDuty {
        /// Row index.
        row: usize,
        /// Signed duty.
        duty: f64,
    },
    /// Open or seal one column's control adapters.
    ColumnOpen {
        /// Column index.
        col: usize,
        /// `true` opens.
        open: bool,
    },
    /// Every row valve to zero duty, every column as it is.
    StopAll,
    /// Put one pin under closed-loop control with a target (m for displacement, m/s for
    /// velocity), or back to open loop (target ignored).
    Track {
        /// Pin index (row-major).
        pin: usize,
        /// What to control.
        mode: Mode,
        /// Target height (m) or velocity (m/s).
        target: f64,
    },
    /// Gains of one pin's controllers.
    Gains {
        /// Pin index.
        pin: usize,
        /// The gains.
        gains: Gains,
    },
    /// Which estimator's velocity the controllers use (index into the estimator bank).
    UseEstimator {
        /// Index.
        index: usize,
    },
    /// Restart every estimator from rest at the next measured heights (after the device was
    /// reset).
    ResetEstimators,
    /// The surface level's target height of one pin, m (taken by the next `Refresh`).
    DisplayTarget {
        /// Pin index (row-major).
        pin: usize,
        /// Height, m.
        height: f64,
    },
    /// Start a surface refresh to the display targets with a schedule.
    Refresh {
        /// How the columns are scheduled.
        schedule: crate::surface::Schedule,
    },
}

/// What a pin's controller does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Raw duty from `RowDuty`.
    OpenLoop = 0,
    /// Displacement P control (eq. 3.14).
    Displacement = 1,
    /// Velocity feed-forward + P + D (eq. 3.15).
    Velocity = 2,
}

/// Gains of the cell-level controllers, SI (duty fraction per metre, per m/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gains {
    /// Displacement P gain, duty per m (eq. 3.14's K_p).
    pub kp: f64,
    /// Velocity P gain, duty per m/s (eq. 3.15's K_v).
    pub kv: f64,
    /// Velocity D gain on the tick-to-tick change of the velocity error, duty per m/s
    /// (eq. 3.15's K_D).
    pub kd: f64,
    /// Multiplier of the feed-forward term (1 = the identified line).
    pub ff_scale: f64,
    /// Duty magnitude limit of the closed loops (0.9 in the thesis).
    pub duty_limit: f64,
}

impl Default for Gains {
    /// Displacement `K_p` = 150 /m (full 90 % duty at 6 mm error), velocity `K_v` = 5 s/m
    /// (the thesis' 0.5 %/(mm/s)), no D, identified feed-forward, ±90 % duty.
    fn default() -> Self {
        Self {
            kp: 150.0,
            kv: 5.0,
            kd: 0.0,
            ff_scale: 1.0,
            duty_limit: 0.9,
        }
    }
}

/// Why a controller refused a setpoint.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Rejected {
    /// The index is outside the device.
    #[error("index {index} is outside 0..{len}")]
    OutOfBounds {
        /// The index given.
        index: usize,
        /// How many there are.
        len: usize,
    },
    /// This controller does not take this kind of setpoint.
    #[error("this controller does not take this setpoint")]
    Unsupported,
    /// The value is NaN, infinite or outside its range.
    #[error("value {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// The value given.
        value: f64,
        /// Smallest allowed.
        min: f64,
        /// Largest allowed.
        max: f64,
    },
}

/// One controller of the loop. `update` runs every tick and must not allocate, lock or block.
pub trait Controller: Send {
    /// Take a setpoint from the API level (between ticks, on the loop thread).
    fn accept(&mut self, setpoint: &Setpoint) -> Result<(), Rejected>;
    /// Compute this tick's commands from this tick's sensors.
    fn update(&mut self, sensors: &Sensors, out: &mut Commands);
    /// Per-pin internal signals worth recording (estimates, targets), updated by `update`.
    fn channels(&self) -> &[Channel] {
        &[]
    }
    /// Whether the controller is in the middle of a task (a surface refresh) that the API
    /// level may want to wait for.
    fn busy(&self) -> bool {
        false
    }
}

/// A named per-pin signal of a controller.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    /// Column name in recordings, with its unit.
    pub name: String,
    /// One value per pin.
    pub values: Vec<f64>,
}

/// Passes raw duties and column states straight to the valves: the experiments' controller.
#[derive(Debug, Clone)]
pub struct OpenLoop {
    duty: Vec<f64>,
    column_open: Vec<bool>,
}

impl OpenLoop {
    /// All valves closed, all columns open (so that duties move the pins).
    pub fn new(rows: usize, cols: usize) -> Self {
        Self {
            duty: vec![0.0; rows],
            column_open: vec![true; cols],
        }
    }

    /// The duties currently applied.
    pub fn duty(&self) -> &[f64] {
        &self.duty
    }
}

impl Controller for OpenLoop {
    fn accept(&mut self, setpoint: &Setpoint) -> Result<(), Rejected> {
        match *setpoint {
            Setpoint::RowDuty { row, duty } => {
                let len = self.duty.len();
                let slot = self
                    .duty
                    .get_mut(row)
                    .ok_or(Rejected::OutOfBounds { index: row, len })?;
                if !(-1.0..=1.0).contains(&duty) {
                    return Err(Rejected::OutOfRange {
                        value: duty,
                        min: -1.0,
                        max: 1.0,
                    });
                }
                *slot = duty;
            }
            Setpoint::ColumnOpen { col, open } => {
                let len = self.column_open.len();
                *self
                    .column_open
                    .get_mut(col)
                    .ok_or(Rejected::OutOfBounds { index: col, len })? = open;
            }
            Setpoint::StopAll => self.duty.fill(0.0),
            Setpoint::Track { .. } | Setpoint::Gains { .. } | Setpoint::UseEstimator { .. } => {
                return Err(Rejected::Unsupported)
            }
            Setpoint::ResetEstimators => {}
            Setpoint::DisplayTarget { .. } | Setpoint::Refresh { .. } => return Err(Rejected::Unsupported),
        }
        Ok(())
    }

    fn update(&mut self, _sensors: &Sensors, out: &mut Commands) {
        out.row_duty.copy_from_slice(&self.duty);
        out.column_open.copy_from_slice(&self.column_open);
    }
}

/// The cell level: per-pin open-loop, displacement or velocity control, fed by a bank of
/// velocity estimators that all run every tick (so a recording holds every estimate).
///
/// Row `r`'s closed loops act on pin `(0, r)`: with one column each row valve has one pin. On
/// an array the surface level ([`crate::surface::SurfaceController`]) decides which pins a row
/// valve serves and overrides the row duties while it refreshes or holds a hot area.
pub struct CellController {
    rows: usize,
    cols: usize,
    estimators: Vec<Box<dyn VelocityEstimator>>,
    observers: Vec<Box<dyn ForceObserver>>,
    selected: usize,
    lines: Vec<DutyLine>,
    mode: Vec<Mode>,
    target: Vec<f64>,
    open_duty: Vec<f64>,
    gains: Vec<Gains>,
    previous_error: Vec<f64>,
    pin_duty: Vec<f64>,
    /// What the valves gave each pin on the last tick: its row's duty if its column was open,
    /// 0 if sealed. The estimators and observers see this, not what the cell level asked for,
    /// because the surface level overrides the row duties and the columns.
    applied_duty: Vec<f64>,
    /// Whether each pin's column was open on the last tick. The observers model a pin
    /// connected to its row valve, so a sealed pin's force estimate is flagged not valid.
    connected: Vec<bool>,
    column_open: Vec<bool>,
    reset_pending: bool,
    channels: Vec<Channel>,
}

impl CellController {
    /// A controller for `rows × cols` pins with the given estimators (at least one), the
    /// per-pin feed-forward lines, everything in open loop at zero duty, columns open.
    pub fn new(rows: usize, cols: usize, estimators: Vec<Box<dyn VelocityEstimator>>, lines: Vec<DutyLine>) -> Self {
        Self::with_observers(rows, cols, estimators, Vec::new(), lines)
    }

    /// As [`CellController::new`], with force observers that run every tick on the selected
    /// velocity estimate (their estimates and validity flags are recorded).
    pub fn with_observers(
        rows: usize,
        cols: usize,
        estimators: Vec<Box<dyn VelocityEstimator>>,
        observers: Vec<Box<dyn ForceObserver>>,
        lines: Vec<DutyLine>,
    ) -> Self {
        let pins = rows * cols;
        assert!(!estimators.is_empty(), "a cell controller needs at least one estimator");
        assert_eq!(lines.len(), pins, "one feed-forward line per pin");
        let mut channels: Vec<Channel> = estimators
            .iter()
            .map(|e| Channel {
                name: format!("velocity_estimate_{}_m_per_s", e.name()),
                values: vec![0.0; pins],
            })
            .collect();
        for name in ["target_height_m", "target_velocity_m_per_s", "control_mode"] {
            channels.push(Channel {
                name: name.to_string(),
                values: vec![f64::NAN; pins],
            });
        }
        for o in &observers {
            channels.push(Channel {
                name: format!("force_estimate_{}_n", o.name()),
                values: vec![0.0; pins],
            });
            channels.push(Channel {
                name: format!("force_valid_{}", o.name()),
                values: vec![0.0; pins],
            });
        }
        Self {
            rows,
            cols,
            estimators,
            observers,
            selected: 0,
            lines,
            mode: vec![Mode::OpenLoop; pins],
            target: vec![0.0; pins],
            open_duty: vec![0.0; pins],
            gains: vec![Gains::default(); pins],
            previous_error: vec![0.0; pins],
            pin_duty: vec![0.0; pins],
            applied_duty: vec![0.0; pins],
            connected: vec![true; pins],
            column_open: vec![true; cols],
            reset_pending: true,
            channels,
        }
    }

    /// The controller of a device file's pins: the standard estimator bank ([`standard_bank`])
    /// and the file's identified feed-forward (or, for a device not identified yet, the thesis'
    /// Fig. 3.10 line for every pin). Pin `i` takes the parameters of the device's pin `i`.
    pub fn for_device(file: &DeviceFile, rows: usize, cols: usize, dt: f64) -> Self {
        let pins = rows * cols;
        let lines = duty_lines(file, pins);
        let mut observers: Vec<Box<dyn ForceObserver>> = Vec::new();
        if let Some(design) = &file.observers {
            let validity = Validity {
                duty_limit: Gains::default().duty_limit,
                min_speed: design.valid_min_speed_m_per_s,
            };
            observers.push(Box::new(Pio::new(design, lines.clone(), validity)));
            observers.push(Box::new(Dob::new(design, lines.clone(), validity)));
            observers.push(Box::new(NonlinearKalman::new(
                PinPhysics::from_file(file),
                lines.clone(),
                dt,
            )));
        }
        Self::with_observers(rows, cols, standard_bank(file, pins, dt, &lines), observers, lines)
    }

    /// Names of the estimators, in bank order.
    pub fn estimator_names(&self) -> Vec<&'static str> {
        self.estimators.iter().map(|e| e.name()).collect()
    }

    /// The estimator in use.
    pub fn selected(&self) -> usize {
        self.selected
    }

    /// The velocity estimate the closed loops use, per pin, m/s (as of the last update).
    pub fn velocity(&self) -> &[f64] {
        &self.channels[self.selected].values
    }

    /// The feed-forward duty lines, per pin.
    pub fn lines(&self) -> &[DutyLine] {
        &self.lines
    }

    fn check_pin(&self, pin: usize) -> Result<(), Rejected> {
        let len = self.rows * self.cols;
        if pin >= len {
            return Err(Rejected::OutOfBounds { index: pin, len });
        }
        Ok(())
    }
}

/// The thesis' velocity–duty line of pin (0,0) (Fig. 3.10: duty% = 0.422·v[mm/s] + 17.93), in
/// SI: 4.22 duty per m/s, offset 0.1793, used up and down.
pub const THESIS_DUTY_LINE: DutyLine = DutyLine {
    up_slope: 4.22,
    up_offset: 0.1793,
    down_slope: 4.22,
    down_offset: 0.1793,
};

/// Per-pin duty lines of a device file for its first `pins` pins (pin-id order).
pub fn duty_lines(file: &DeviceFile, pins: usize) -> Vec<DutyLine> {
    (0..pins)
        .map(|i| match &file.feedforward {
            Some(ff) if i < ff.up_slope_s_per_m.len() => DutyLine {
                up_slope: ff.up_slope_s_per_m[i],
                up_offset: ff.up_offset[i],
                down_slope: ff.down_slope_s_per_m[i],
                down_offset: ff.down_offset[i],
            },
            _ => THESIS_DUTY_LINE,
        })
        .collect()
}

/// Default settings of the estimators (DESIGN.md §5 and the cell-level issue):
/// backward difference + 30 Hz Butterworth; alpha-beta-gamma with α = 0.1; LAE with ζ = 0.707,
/// ω_b = 2π·50 rad/s; model-aided Kalman with a 10 ms velocity lag.
pub mod defaults {
    /// Cut-off of the difference filter, Hz.
    pub const DIFFERENCE_CUTOFF_HZ: f64 = 30.0;
    /// α of the alpha-beta-gamma filter.
    pub const ABG_ALPHA: f64 = 0.1;
    /// Damping of the LAE.
    pub const LAE_ZETA: f64 = 0.707;
    /// Bandwidth of the LAE, rad/s.
    pub const LAE_OMEGA: f64 = 2.0 * std::f64::consts::PI * 50.0;
    /// Velocity lag of the Kalman model, s: the open-loop step's 10–90 % rise of ≈19 ms is
    /// ≈2.2 time constants (`dclay run step`).
    pub const KALMAN_LAG_S: f64 = 0.01;
    /// Velocity process noise per step, m/s (tuned on sine tracking: lowest RMS error with no
    /// lag, `dclay reproduce ch3`).
    pub const KALMAN_VELOCITY_NOISE: f64 = 3e-3;
    /// Bias random walk per step, m/s.
    pub const KALMAN_BIAS_NOISE: f64 = 2e-4;
}

/// The four estimators, in this order: `difference`, `abg`, `lae`, `kalman`.
pub fn standard_bank(file: &DeviceFile, pins: usize, dt: f64, lines: &[DutyLine]) -> Vec<Box<dyn VelocityEstimator>> {
    use crate::estimators::{
        AlphaBetaGamma, FilteredDifference, KalmanSettings, LowAccelerationEstimator, ModelKalman,
    };
    let settings = KalmanSettings {
        velocity_lag_s: defaults::KALMAN_LAG_S,
        sensor_noise_m: file.sensor.noise_std_m,
        resolution_m: file.sensor.resolution_m,
        velocity_noise_m_per_s: defaults::KALMAN_VELOCITY_NOISE,
        bias_noise_m_per_s: defaults::KALMAN_BIAS_NOISE,
        stroke_m: file.pin.stroke_m,
    };
    vec![
        Box::new(FilteredDifference::new(
            pins,
            dt,
            defaults::DIFFERENCE_CUTOFF_HZ.min(0.45 / dt),
        )),
        Box::new(AlphaBetaGamma::new(pins, dt, defaults::ABG_ALPHA)),
        Box::new(LowAccelerationEstimator::new(
            pins,
            dt,
            defaults::LAE_ZETA,
            defaults::LAE_OMEGA,
        )),
        Box::new(ModelKalman::new(lines.to_vec(), dt, settings)),
    ]
}

fn finite_in(value: f64, min: f64, max: f64) -> Result<f64, Rejected> {
    if value.is_finite() && (min..=max).contains(&value) {
        Ok(value)
    } else {
        Err(Rejected::OutOfRange { value, min, max })
    }
}

impl CellController {
    /// Record the commands that were finally sent this tick (a higher level may have replaced
    /// the cell level's), so that the next tick's estimators and observers see the duty each
    /// pin really got. Allocation-free.
    pub fn note_applied(&mut self, commands: &Commands) {
        let cols = self.cols;
        for (i, (applied, connected)) in self.applied_duty.iter_mut().zip(&mut self.connected).enumerate() {
            let open = commands.column_open.get(i % cols).copied().unwrap_or(false);
            *applied = if open {
                commands.row_duty.get(i / cols).copied().unwrap_or(0.0)
            } else {
                0.0
            };
            *connected = open;
        }
    }
}

impl Controller for CellController {
    fn accept(&mut self, setpoint: &Setpoint) -> Result<(), Rejected> {
        match *setpoint {
            Setpoint::RowDuty { row, duty } => {
                if row >= self.rows {
                    return Err(Rejected::OutOfBounds {
                        index: row,
                        len: self.rows,
                    });
                }
                let pin = row * self.cols;
                self.open_duty[pin] = finite_in(duty, -1.0, 1.0)?;
                self.mode[pin] = Mode::OpenLoop;
            }
            Setpoint::ColumnOpen { col, open } => {
                let len = self.column_open.len();
                *self
                    .column_open
                    .get_mut(col)
                    .ok_or(Rejected::OutOfBounds { index: col, len })? = open;
            }
            Setpoint::StopAll => {
                self.mode.fill(Mode::OpenLoop);
                self.open_duty.fill(0.0);
            }
            Setpoint::Track { pin, mode, target } => {
                self.check_pin(pin)?;
                let target = finite_in(target, -10.0, 10.0)?;
                if self.mode[pin] != mode {
                    self.previous_error[pin] = 0.0;
                }
                self.mode[pin] = mode;
                self.target[pin] = target;
            }
            Setpoint::Gains { pin, gains } => {
                self.check_pin(pin)?;
                finite_in(gains.kp, 0.0, 1e5)?;
                finite_in(gains.kv, 0.0, 1e4)?;
                finite_in(gains.kd, 0.0, 1e4)?;
                finite_in(gains.ff_scale, 0.0, 10.0)?;
                finite_in(gains.duty_limit, 0.0, 1.0)?;
                self.gains[pin] = gains;
            }
            Setpoint::UseEstimator { index } => {
                let len = self.estimators.len();
                if index >= len {
                    return Err(Rejected::OutOfBounds { index, len });
                }
                self.selected = index;
            }
            Setpoint::ResetEstimators => self.reset_pending = true,
            Setpoint::DisplayTarget { .. } | Setpoint::Refresh { .. } => return Err(Rejected::Unsupported),
        }
        Ok(())
    }

    fn update(&mut self, sensors: &Sensors, out: &mut Commands) {
        let heights = &sensors.heights_m;
        if self.reset_pending {
            for e in &mut self.estimators {
                e.reset(heights);
            }
            for o in &mut self.observers {
                o.reset(heights);
            }
            self.previous_error.fill(0.0);
            self.reset_pending = false;
        } else {
            for e in &mut self.estimators {
                e.update(heights, &self.applied_duty);
            }
        }
        let n_est = self.estimators.len();
        for (channel, est) in self.channels.iter_mut().zip(&self.estimators) {
            channel.values.copy_from_slice(est.velocity());
        }
        let velocity = &self.channels[self.selected].values;
        for o in &mut self.observers {
            o.update(heights, velocity, &self.applied_duty);
        }
        for i in 0..heights.len() {
            let g = &self.gains[i];
            let duty = match self.mode[i] {
                Mode::OpenLoop => self.open_duty[i],
                Mode::Displacement => (g.kp * (self.target[i] - heights[i])).clamp(-g.duty_limit, g.duty_limit),
                Mode::Velocity => {
                    let error = self.target[i] - velocity[i];
                    let u = g.ff_scale * self.lines[i].duty(self.target[i])
                        + g.kv * error
                        + g.kd * (error - self.previous_error[i]);
                    self.previous_error[i] = error;
                    u.clamp(-g.duty_limit, g.duty_limit)
                }
            };
            self.pin_duty[i] = duty;
        }
        let (targets, rest) = self.channels[n_est..].split_at_mut(1);
        let (velocities, rest) = rest.split_at_mut(1);
        let (modes, observed) = rest.split_at_mut(1);
        for (pair, o) in observed.chunks_exact_mut(2).zip(&self.observers) {
            pair[0].values.copy_from_slice(o.force());
            for ((flag, &ok), &connected) in pair[1].values.iter_mut().zip(o.valid()).zip(&self.connected) {
                *flag = if ok && connected { 1.0 } else { 0.0 };
            }
        }
        for i in 0..heights.len() {
            let (h, v) = match self.mode[i] {
                Mode::Displacement => (self.target[i], f64::NAN),
                Mode::Velocity => (f64::NAN, self.target[i]),
                Mode::OpenLoop => (f64::NAN, f64::NAN),
            };
            targets[0].values[i] = h;
            velocities[0].values[i] = v;
            modes[0].values[i] = self.mode[i] as u8 as f64;
        }
        for (r, duty) in out.row_duty.iter_mut().enumerate() {
            *duty = self.pin_duty[r * self.cols];
        }
        out.column_open.copy_from_slice(&self.column_open);
        self.note_applied(out);
    }

    fn channels(&self) -> &[Channel] {
        &self.channels
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimators_see_the_duty_each_pin_really_got() {
        let difference = crate::estimators::FilteredDifference::new(6, 1e-3, 30.0);
        let mut cell = CellController::new(2, 3, vec![Box::new(difference)], vec![THESIS_DUTY_LINE; 6]);
        let commands = Commands {
            row_duty: vec![0.4, -0.7],
            column_open: vec![true, false, true],
        };
        cell.note_applied(&commands);
        // Row-major: row 0 then row 1; the sealed middle column gets nothing.
        assert_eq!(cell.applied_duty, vec![0.4, 0.0, 0.4, -0.7, 0.0, -0.7]);
        assert_eq!(cell.connected, vec![true, false, true, true, false, true]);
    }

    #[test]
    fn open_loop_rejects_bad_setpoints_and_keeps_the_old_value() {
        let mut c = OpenLoop::new(2, 1);
        c.accept(&Setpoint::RowDuty { row: 1, duty: 0.5 }).unwrap();
        assert!(c.accept(&Setpoint::RowDuty { row: 2, duty: 0.1 }).is_err());
        assert!(c.accept(&Setpoint::RowDuty { row: 1, duty: f64::NAN }).is_err());
        assert!(c.accept(&Setpoint::RowDuty { row: 1, duty: 1.5 }).is_err());
        assert_eq!(c.duty(), &[0.0, 0.5]);
        let mut out = Commands::safe(2, 1);
        c.update(&Sensors::new(2), &mut out);
        assert_eq!(out.row_duty, vec![0.0, 0.5]);
        assert_eq!(out.column_open, vec![true]);
    }
}
