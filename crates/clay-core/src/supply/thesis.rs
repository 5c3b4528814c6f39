//! The thesis' supply-pressure law (eq. 6.12–6.15): the inlet duty is proportional to the
//! setpoint; while the line is at or above the setpoint the outlet duty is a PI law on the
//! error, never more than the inlet's; below it the outlet is shut and the line builds up.
//! Read literally: the integral runs on every error, and the outlet is on/off about the
//! setpoint, which around the outlet valve's dead band leaves a small limit cycle.

use super::{FlowDuties, LawInput};
use crate::params::DeviceFile;

/// Pa per psi.
const PSI: f64 = 6894.757293168361;

/// The thesis' feed-forward inlet + PI outlet law.
#[derive(Debug, Clone)]
pub struct ThesisLaw {
    kff: f64,
    kp: f64,
    ki: f64,
    unit: f64,
    integral: f64,
}

impl ThesisLaw {
    /// The law with the device file's gains.
    pub fn new(file: &DeviceFile) -> Self {
        let sc = &file.supply_control;
        Self {
            kff: sc.thesis_kff_percent_per_psi / 100.0,
            kp: sc.thesis_kp_percent / 100.0,
            ki: sc.thesis_ki_percent_per_tick / 100.0,
            unit: sc.thesis_error_unit_pa,
            integral: 0.0,
        }
    }

    /// Forget the integral.
    pub fn reset(&mut self) {
        self.integral = 0.0;
    }

    /// This tick's duties.
    pub fn update(&mut self, input: &LawInput) -> FlowDuties {
        let feedforward = (self.kff * input.target / PSI).clamp(0.0, 1.0);
        // Error = desired − pressure, in the unit the gains were tuned in; summed per tick.
        let error = (input.target - input.measured) / self.unit;
        // The integral is eq. 6.13's ∫Error dt over every tick, below the setpoint too: it
        // winds up while the line rises, keeps the outlet shut past the setpoint until the
        // overshoot has unwound it — the slow settling of Fig. 6.20 — and then balances the
        // inlet. Bounded only where it alone would ask more than a full duty.
        let bound = 1.0 / self.ki.max(1e-30);
        self.integral = (self.integral + error).clamp(-bound, bound);
        let feedback = if error <= 0.0 {
            (-(self.kp * error + self.ki * self.integral)).clamp(0.0, feedforward)
        } else {
            0.0
        };
        FlowDuties {
            inlet: feedforward,
            outlet: feedback,
        }
    }
}
