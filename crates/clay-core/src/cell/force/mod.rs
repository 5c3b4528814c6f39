//! Force observers: the finger force on each pin from its displacement, its velocity estimate
//! and its duty — no force sensor (thesis ch. 5).
//!
//! Both thesis observers work on the linear pin model about free motion, designed offline
//! (`dclay design observers`) and read from the device file:
//! * [`Pio`]: the discrete proportional-integral observer of eq. 5.23;
//! * [`Dob`]: the inverse-plant disturbance observer of eq. 5.30–5.36.
//!
//! Their input is the *spool-equivalent* command: the duty past the pin's dead band, scaled to
//! the linear region, `x = sgn(u)·(|u| − offset)/(1 − offset)`. Because the model's operating
//! point is free motion and the dead band, the return pressure, gravity and friction are in that
//! mapping (the pin's identified velocity–duty line), what the observers estimate beyond the
//! model is the force of the environment: positive pushes the pin down.
//!
//! Each estimate carries a validity flag per pin per tick: false where the thesis shows the
//! linear observers cannot see (5.6): the valve closed (duty in the dead band), the duty
//! saturated, or the pin at rest.

mod dob;
mod ekf;
mod pio;

pub use dob::Dob;
pub use ekf::{EkfModel, NonlinearKalman, EKF_PROCESS_NOISE};
pub use pio::Pio;

use crate::cell::feedforward::DutyLine;

/// A force observer over `pins` pins.
pub trait ForceObserver: Send {
    /// Short name, used in recordings (`force_estimate_<name>_n`).
    fn name(&self) -> &'static str;
    /// Start over at rest at the given heights.
    fn reset(&mut self, heights: &[f64]);
    /// Take this tick's heights (m), velocity estimates (m/s), the duties applied over the
    /// last period and whether each pin's adapter was open (connected to its row valve).
    fn update(&mut self, heights: &[f64], velocity: &[f64], applied_duty: &[f64], connected: &[bool]);
    /// Finger-force estimate of every pin, N (down positive).
    fn force(&self) -> &[f64];
    /// Whether each estimate is inside the region where the method can see.
    fn valid(&self) -> &[bool];
    /// The supply line's measured pressure, Pa gauge, for methods that model the valve's
    /// flow from it (called before each update when it is known).
    fn set_supply_pressure(&mut self, _pa: f64) {}
    /// Time since the last update, s, as the sensors' clock measured it (called before each
    /// update), for methods that integrate a model over it: a wall-clock loop that fell
    /// behind hands the pipeline one sample for several periods of the device.
    fn set_elapsed(&mut self, _seconds: f64) {}
    /// Whether any pin of the array was in a hot area (touched) on the last tick (called
    /// before each update), for methods that take shortcuts only while nothing is touched.
    fn set_touched(&mut self, _touched: bool) {}
    /// Which pins were in the hot area on the last tick (called before each update), for
    /// methods that treat a touched pin's estimate apart.
    fn set_hot(&mut self, _hot: &[bool]) {}
    /// New friction (N) and leakage (m³/(Pa·s)) for pin `pin` of this observer's pins (NaN:
    /// unchanged), for methods that model each pin's own.
    fn recalibrate_pin(&mut self, _pin: usize, _coulomb_n: f64, _leakage_m3_per_pa_s: f64) {}
    /// Whether the method models a sealed pin (adapter closed); if not, its estimates of
    /// sealed pins are flagged not valid.
    fn sees_sealed_pins(&self) -> bool {
        false
    }
}

/// Spool-equivalent input of duty `u` for a pin with duty line `line`: 0 in the dead band.
pub fn spool_equivalent(u: f64, line: &DutyLine) -> f64 {
    if u > line.up_offset {
        (u - line.up_offset) / (1.0 - line.up_offset)
    } else if u < -line.down_offset {
        (u + line.down_offset) / (1.0 - line.down_offset)
    } else {
        0.0
    }
}

/// Where a pin stands with its row valve this tick, for the linear observers: their model is a
/// pin connected to its valve, so they skip a sealed pin (estimate 0, not valid; on a large
/// array most pins are sealed) and restart it at rest when it reconnects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Link {
    /// Adapter open, as on the last tick.
    Connected,
    /// Adapter open again after being sealed.
    Reconnected,
    /// Adapter sealed.
    Sealed,
}

/// Pin `i`'s [`Link`] from this tick's `connected` flags (a missing flag counts as connected),
/// remembering it in `was_connected`.
pub(crate) fn linked(i: usize, connected: &[bool], was_connected: &mut [bool]) -> Link {
    let now = connected.get(i).copied().unwrap_or(true);
    let before = std::mem::replace(&mut was_connected[i], now);
    match (before, now) {
        (_, false) => Link::Sealed,
        (false, true) => Link::Reconnected,
        (true, true) => Link::Connected,
    }
}

/// The region where the linear observers can see (thesis 5.6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Validity {
    /// Duty magnitude at or above which the input counts as saturated.
    pub duty_limit: f64,
    /// Speed below which the pin counts as at rest, m/s.
    pub min_speed: f64,
}

impl Validity {
    /// Whether an estimate made with duty `u` at velocity `v` can be trusted.
    pub fn check(&self, u: f64, v: f64, line: &DutyLine) -> bool {
        spool_equivalent(u, line) != 0.0 && u.abs() < self.duty_limit && v.abs() >= self.min_speed
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::DeviceFile;

    fn file() -> DeviceFile {
        DeviceFile::gt_5x5()
    }

    fn observers(file: &DeviceFile) -> Vec<Box<dyn ForceObserver>> {
        let lines = vec![crate::cell::feedforward::THESIS_DUTY_LINE; 2];
        let design = file.observers.as_ref().expect("the device file has observer designs");
        let validity = Validity {
            duty_limit: 0.9,
            min_speed: 3e-3,
        };
        vec![
            Box::new(Pio::new(design, lines.clone(), validity)),
            Box::new(Dob::new(design, lines.clone(), validity)),
            Box::new(NonlinearKalman::new(EkfModel::from_file(file), lines, 1e-3)),
        ]
    }

    #[test]
    fn observers_stay_finite_on_wild_input_and_rest_at_zero() {
        let file = file();
        for mut o in observers(&file) {
            o.reset(&[0.02, 0.0]);
            // At rest with the valve closed nothing is pushing.
            for _ in 0..500 {
                o.update(&[0.02, 0.0], &[0.0, 0.0], &[0.0, 0.0], &[true, true]);
            }
            assert!(
                o.force().iter().all(|f| f.abs() < 0.05),
                "{}: {:?}",
                o.name(),
                o.force()
            );
            // Jumping heights, full duties both ways: finite, whatever the estimate.
            let mut seed = 12345u64;
            for k in 0..2000 {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let r = (seed >> 11) as f64 / (1u64 << 53) as f64;
                let h = [0.048 * r, if k % 2 == 0 { 0.0 } else { 0.048 }];
                let u = [2.0 * r - 1.0, if k % 3 == 0 { 1.0 } else { -1.0 }];
                o.update(&h, &[r - 0.5, 0.1], &u, &[k % 7 != 0, k % 5 != 0]);
                assert!(o.force().iter().all(|f| f.is_finite()), "{} went non-finite", o.name());
            }
        }
    }

    #[test]
    fn spool_equivalent_is_zero_in_the_dead_band_and_one_at_full_duty() {
        let line = crate::cell::feedforward::THESIS_DUTY_LINE;
        assert_eq!(spool_equivalent(0.1, &line), 0.0);
        assert!((spool_equivalent(1.0, &line) - 1.0).abs() < 1e-12);
        assert!((spool_equivalent(-1.0, &line) + 1.0).abs() < 1e-12);
    }
}
