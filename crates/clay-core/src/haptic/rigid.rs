//! The rigid mode: the stiffest the matrix drive can make a touched pin.
//!
//! A pin can be held two ways. With its column open, the surface's hold keeps it at the shape
//! through its row valve, against the line's pressure on its piston: to the sensor's resolution
//! as long as the push is under that force less the pin's weight plus its friction (≈0.84 N on
//! the gt-5x5 at 25 psi), but a push beyond it drives the pin's oil back into the line and the
//! pin gives way to the bottom; a quick press first sinks it into the open adapter's membrane
//! (2–3 mm at 0.5 N); and two touched pins of one row, both open, trade oil through the row's
//! channel. With its column sealed the oil is trapped: the pin sinks only into the sealed
//! adapter's compliance (≈2.1 mm per newton on the gt-5x5), at any force and at once.
//!
//! So a touched pin is sealed under the finger. Once the finger has let go (the force estimate
//! under [`LET_GO_N`] on a pin no longer sinking) a pin off the shape by more than half the
//! tolerance (the leak's drift during a long press) is opened for the surface's hold to bring it
//! back, and sealed again once it is back, or as soon as it is pushed again. The pins kept
//! sealed are published in `Signals::sealed_hold`: the surface's hold leaves their columns
//! closed and serves the other pins of their rows.

use crate::io::Commands;
use crate::stage::Signals;
use crate::surface::RefreshSettings;

/// Force estimate under which a sealed pin is taken as let go, N (the hot area's own).
pub const LET_GO_N: f64 = 0.12;
/// Force estimate over which a pin being brought back is taken as pushed again, N (the hot
/// area's touch threshold).
const PUSHED_AGAIN_N: f64 = 0.25;
/// A sealed pin's force estimate is trusted to say it was let go only once it has been sealed
/// this long, s (the estimate's transient when the adapter seals) …
const SEAL_SETTLE_S: f64 = 0.1;
/// … and while it is not sinking faster than this, m/s.
const SINKING_M_PER_S: f64 = 2e-3;

/// The rigid mode's state of every pin.
#[derive(Debug, Clone)]
pub struct RigidHold {
    cols: usize,
    /// How long each touched pin has been sealed, s; NaN while it is open (being brought back)
    /// or untouched.
    sealed_s: Vec<f64>,
    /// Pins of this touch already let go: a seal on them is a hold at the shape, not a press.
    let_go: Vec<bool>,
}

impl RigidHold {
    /// Nothing sealed, for `rows × cols` pins.
    pub fn new(rows: usize, cols: usize) -> Self {
        let pins = rows * cols;
        Self {
            cols,
            sealed_s: vec![f64::NAN; pins],
            let_go: vec![false; pins],
        }
    }

    /// Forget the touch.
    pub fn clear(&mut self) {
        self.sealed_s.fill(f64::NAN);
        self.let_go.fill(false);
    }

    /// Whether pin `i` is kept sealed.
    pub fn is_sealed(&self, i: usize) -> bool {
        self.sealed_s[i].is_finite()
    }

    /// Seal the touched pins, open those let go off the shape until they are back, and say so
    /// in `signals.sealed_hold`. A pin sealed on this tick also has its column closed in `out`
    /// at once, and its row's valve (the surface computed that row's duty for it). `smoothed`
    /// and `rate` are the smoothed heights (m) and their rate (m/s); `step_s` the tick's time.
    #[allow(clippy::too_many_arguments)]
    pub fn hold(
        &mut self,
        signals: &mut Signals,
        target: &[f64],
        smoothed: &[f64],
        rate: &[f64],
        settings: &RefreshSettings,
        step_s: f64,
        out: &mut Commands,
    ) {
        let half = 0.5 * settings.tolerance_m;
        for i in 0..self.sealed_s.len() {
            if !signals.hot[i] {
                self.sealed_s[i] = f64::NAN;
                self.let_go[i] = false;
                signals.sealed_hold[i] = false;
                continue;
            }
            let off = (target[i] - smoothed[i]).abs();
            let (force, valid) = (signals.force[i], signals.force_valid[i]);
            if self.is_sealed(i) {
                self.sealed_s[i] += step_s;
                let settled = self.sealed_s[i] >= SEAL_SETTLE_S && rate[i] > -SINKING_M_PER_S;
                if settled && valid && force < LET_GO_N {
                    self.let_go[i] = true;
                }
                if self.let_go[i] && off > half && !(valid && force > PUSHED_AGAIN_N) {
                    self.sealed_s[i] = f64::NAN; // to be brought back
                }
            } else if !self.let_go[i] || off <= half || (valid && force > PUSHED_AGAIN_N) {
                // Newly touched, back at the shape, or pushed again while being brought back.
                self.let_go[i] = self.let_go[i] && !(valid && force > PUSHED_AGAIN_N);
                self.sealed_s[i] = 0.0;
                out.column_open[i % self.cols] = false;
                out.row_duty[i / self.cols] = 0.0;
            }
            signals.sealed_hold[i] = self.is_sealed(i);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> RefreshSettings {
        RefreshSettings::for_device(&crate::params::DeviceFile::gt_5x5(), 1e-3)
    }

    /// One tick with pin 0 hot at `smoothed`, its force estimate `force`, `rate` m/s.
    fn tick(rigid: &mut RigidHold, signals: &mut Signals, out: &mut Commands, smoothed: f64, force: f64, rate: f64) {
        signals.hot.copy_from_slice(&[true, false]);
        signals.force.copy_from_slice(&[force, 0.0]);
        signals.force_valid.fill(true);
        out.column_open.copy_from_slice(&[true, false]);
        out.row_duty[0] = 0.5;
        rigid.hold(
            signals,
            &[0.03, 0.03],
            &[smoothed, 0.03],
            &[rate, 0.0],
            &settings(),
            1e-3,
            out,
        );
    }

    #[test]
    fn a_touched_pin_is_sealed_until_let_go_then_brought_back_and_sealed_again() {
        let mut rigid = RigidHold::new(1, 2);
        let mut signals = Signals::new(1, 2);
        let mut out = Commands::safe(1, 2);
        tick(&mut rigid, &mut signals, &mut out, 0.0285, 1.5, -0.01);
        assert!(signals.sealed_hold[0] && !signals.sealed_hold[1]);
        assert_eq!(
            (out.column_open[0], out.row_duty[0]),
            (false, 0.0),
            "sealed at once: column and row closed"
        );
        // The estimate's transient at the seal does not open it; nor does a held press.
        tick(&mut rigid, &mut signals, &mut out, 0.0285, 0.0, 0.0);
        for _ in 0..200 {
            tick(&mut rigid, &mut signals, &mut out, 0.0285, 1.5, 0.0);
        }
        assert!(rigid.is_sealed(0), "held while pressed");
        // Let go 1.5 mm low (the leak's drift): opened for the surface's hold to bring it back.
        tick(&mut rigid, &mut signals, &mut out, 0.0285, 0.05, 0.0);
        assert!(!signals.sealed_hold[0] && out.column_open[0] && out.row_duty[0] == 0.5);
        tick(&mut rigid, &mut signals, &mut out, 0.029, 0.05, 0.01);
        assert!(!rigid.is_sealed(0), "still coming back");
        // Back at the shape: sealed again, and a later push finds it sealed.
        tick(&mut rigid, &mut signals, &mut out, 0.0298, 0.0, 0.0);
        assert!(rigid.is_sealed(0));
        // Pushed again while being brought back: sealed at once.
        let mut other = RigidHold::new(1, 2);
        tick(&mut other, &mut signals, &mut out, 0.028, 1.0, 0.0);
        for _ in 0..150 {
            tick(&mut other, &mut signals, &mut out, 0.028, 1.0, 0.0);
        }
        tick(&mut other, &mut signals, &mut out, 0.028, 0.0, 0.0);
        assert!(!other.is_sealed(0));
        tick(&mut other, &mut signals, &mut out, 0.027, 0.6, -0.02);
        assert!(other.is_sealed(0) && !out.column_open[0]);
        // The end of the touch forgets it.
        signals.hot.fill(false);
        other.hold(
            &mut signals,
            &[0.03; 2],
            &[0.03; 2],
            &[0.0; 2],
            &settings(),
            1e-3,
            &mut out,
        );
        assert!(!other.is_sealed(0) && !signals.sealed_hold[0]);
    }
}
