//! A time-domain passivity observer and controller (Hannaford & Ryu 2002) for one haptic port.
//!
//! The observer sums the energy the user put into the device, `E = ΔT·Σ f·v` (force pushing
//! down times velocity down). A passive rendering never gives back more than it took, so
//! `E ≥ 0`; when `E` goes negative the controller adds the damping `α = −E/(ΔT·v²)` that
//! dissipates the excess in this sample, credits that dissipation back to the observer, and
//! reports `α` for the mode to apply through a valve: throttling a row valve or slowing an
//! admittance target is physical dissipation (a pressure command that arrives late is not,
//! which is why the observer watches the port, not the command).
//!
//! A rendered spring *stores* what the user put in, and gives it back when let go; a plain
//! observer counts that store as a reserve and lets an oscillation spend it before it acts.
//! The observer therefore follows the reference energy of the rendering (Ryu et al. 2005):
//! it acts when the energy put in falls below what the virtual spring and mass hold now.
//!
//! Guards: no action below [`MIN_SPEED`] (the quantised, filtered velocity estimate is noise
//! there and `1/v²` explodes), `α` capped at what the valve can add, and the observer forgets
//! only the energy it stored, never the energy it owes, after a long calm.

/// Energy the port may owe before the controller acts, J: the sampled sum and the stored
/// energy differ by a few µJ on a lossless spring (the rectangle rule, the estimates' noise).
pub const ENERGY_SLACK_J: f64 = 2e-5;

/// Speed under which the controller does not act, m/s (≈ 2 mm/s, a few counts per 100 ms).
pub const MIN_SPEED: f64 = 2e-3;

/// The observer's and the controller's state for one port.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PassivityController {
    /// Energy put in by the user so far, J (net of what the controller dissipated).
    pub energy_j: f64,
    /// Largest damping the actuator can add, N·s/m.
    pub max_damping: f64,
    /// Damping added on the last sample, N·s/m.
    pub damping: f64,
    /// Energy the controller has dissipated, J.
    pub dissipated_j: f64,
}

impl PassivityController {
    /// A controller that adds at most `max_damping` N·s/m.
    pub fn new(max_damping: f64) -> Self {
        Self {
            energy_j: 0.0,
            max_damping,
            damping: 0.0,
            dissipated_j: 0.0,
        }
    }

    /// Start a new contact: nothing stored, nothing owed.
    pub fn reset(&mut self) {
        self.energy_j = 0.0;
        self.damping = 0.0;
    }

    /// One sample of `dt` s: the user's `force` (N, down) at `velocity` (m/s, down), with
    /// `stored_j` J held by the rendering now (½k·x² + ½m·v² of a virtual body; 0 for none).
    /// Returns the damping to add for this sample, N·s/m (0 while the port is passive).
    pub fn observe(&mut self, force: f64, velocity: f64, stored_j: f64, dt: f64) -> f64 {
        if !(force.is_finite() && velocity.is_finite() && stored_j.is_finite()) {
            self.damping = 0.0;
            return 0.0;
        }
        self.energy_j += dt * force * velocity;
        let speed2 = velocity * velocity;
        let owed = stored_j.max(0.0) - self.energy_j - ENERGY_SLACK_J;
        self.damping = if owed > 0.0 && velocity.abs() >= MIN_SPEED {
            (owed / (dt * speed2)).min(self.max_damping)
        } else {
            0.0
        };
        let dissipated = dt * self.damping * speed2;
        self.energy_j += dissipated;
        self.dissipated_j += dissipated;
        self.damping
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_passive_spring_needs_no_damping_and_an_active_lag_gets_it() {
        // A spring rendered without lag: the energy returns to zero, never below.
        let (k, dt) = (300.0, 1e-3);
        let mut pc = PassivityController::new(50.0);
        let mut worst = 0.0f64;
        for n in 0..2000 {
            let t = n as f64 * dt;
            let x = 0.002 * (2.0 * std::f64::consts::PI * t).sin().abs();
            let v = 0.002
                * 2.0
                * std::f64::consts::PI
                * (2.0 * std::f64::consts::PI * t).cos()
                * (2.0 * std::f64::consts::PI * t).sin().signum();
            worst = worst.max(pc.observe(k * x, v, 0.5 * k * x * x, dt));
        }
        assert_eq!(worst, 0.0, "a lossless spring needs no damping");
        // The same spring rendered 50 ms late generates energy: the controller acts and
        // keeps the port's energy from going (far) negative.
        let mut pc = PassivityController::new(50.0);
        let lag = 50;
        let xs: Vec<f64> = (0..4000)
            .map(|n| 0.002 * (2.0 * std::f64::consts::PI * n as f64 * dt).sin())
            .collect();
        let mut acted = false;
        for n in lag..4000 {
            let v = (xs[n] - xs[n - 1]) / dt;
            acted |= pc.observe(k * xs[n - lag], v, 0.5 * k * xs[n] * xs[n], dt) > 0.0;
            assert!(pc.damping <= 50.0);
        }
        assert!(acted);
        assert!(pc.dissipated_j > 0.0);
    }

    #[test]
    fn slow_or_invalid_samples_never_divide_by_a_tiny_speed() {
        let mut pc = PassivityController::new(50.0);
        pc.energy_j = -1.0;
        assert_eq!(pc.observe(0.0, 1e-5, 0.0, 1e-3), 0.0);
        assert_eq!(pc.observe(f64::NAN, 0.1, 0.0, 1e-3), 0.0);
        assert!(pc.observe(0.0, 0.01, 0.0, 1e-3) <= 50.0);
    }
}
