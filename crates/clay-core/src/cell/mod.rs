//! The cell level (thesis ch. 3 and 5): per-pin estimation and control.
//!
//! * [`velocity`]: velocity estimators, one per file;
//! * [`force`]: force observers, one per file;
//! * [`feedforward`]: the identified velocity–duty line of each pin;
//! * [`estimate`]: the estimate stage, which runs the whole estimator and observer bank every
//!   tick and publishes the velocity and force the later stages use;
//! * [`control`]: the control stage — open-loop duty, displacement P (eq. 3.14) and velocity
//!   feed-forward + P + D (eq. 3.15) per pin;
//! * [`tracking`]: the tracking stage — each pin's friction, leakage and sensor zero
//!   re-estimated in use and judged against its calibration's band;
//! * [`open_loop`]: a stage that passes raw duties straight to the valves (experiments, tests).

pub mod control;
pub mod estimate;
pub mod feedforward;
pub mod force;
pub mod open_loop;
pub mod tracking;
pub mod velocity;

use crate::params::ControlParams;
use crate::stage::{finite_in, Rejected};

/// Commands of the cell level's control stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CellCommand {
    /// Raw signed duty of one row valve, fraction in [-1, 1] (row `r`'s pin `(0, r)` goes to
    /// open loop).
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
    /// Put one pin under closed-loop control with a target (m for displacement, m/s for
    /// velocity), or back to open loop (target ignored).
    Track {
        /// Pin index (row-major).
        pin: usize,
        /// What to control.
        mode: ControlMode,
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
}

/// Commands of the cell level's estimate stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimateCommand {
    /// Which estimator's velocity the controllers use (index into the estimator bank).
    UseEstimator {
        /// Index.
        index: usize,
    },
}

/// What a pin's controller does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlMode {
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

impl Gains {
    /// The device file's default gains.
    pub fn defaults(params: &ControlParams) -> Self {
        Self {
            kp: params.displacement_kp_per_m,
            kv: params.velocity_kv_s_per_m,
            kd: params.velocity_kd_s_per_m,
            ff_scale: params.feedforward_scale,
            duty_limit: params.duty_limit,
        }
    }

    /// Check every gain against the device file's limits; the error names the gain.
    pub fn check(&self, params: &ControlParams) -> Result<(), Rejected> {
        finite_in("kp (duty per m)", self.kp, 0.0, params.max_displacement_kp_per_m)?;
        finite_in("kv (duty per m/s)", self.kv, 0.0, params.max_velocity_kv_s_per_m)?;
        finite_in("kd (duty per m/s)", self.kd, 0.0, params.max_velocity_kd_s_per_m)?;
        finite_in("ff_scale", self.ff_scale, 0.0, params.max_feedforward_scale)?;
        finite_in("duty_limit", self.duty_limit, 0.0, 1.0)?;
        Ok(())
    }
}

/// Check a closed-loop target: a height within `[0, stroke_m]` for displacement, a speed
/// within the device file's limit for velocity. The error names what is allowed.
pub fn check_target(mode: ControlMode, target: f64, params: &ControlParams, stroke_m: f64) -> Result<f64, Rejected> {
    match mode {
        ControlMode::OpenLoop => Ok(target),
        ControlMode::Displacement => finite_in("displacement target (m)", target, 0.0, stroke_m),
        ControlMode::Velocity => {
            let max = params.max_target_velocity_m_per_s;
            finite_in("velocity target (m/s)", target, -max, max)
        }
    }
}
