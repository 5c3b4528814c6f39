//! An on/off valve under PWM (the row valves, the supply line's flow valves): the PWM comparator, the coil's pull-in and drop-out delays (which make
//! the dead band and the saturation), and the spool's first-order motion (eq. 4.10), solved in
//! closed form between switching events. The twin integrates the hydraulics between the events
//! this module schedules, so a PWM edge never falls inside an integration step.

use clay_core::physics::PinModel;

/// Events closer than this are the same event, s.
pub(crate) const EVENT_EPS: f64 = 1e-12;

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

/// One PWM valve's parameters and state.
#[derive(Debug, Clone)]
pub(crate) struct PwmValve {
    pwm_period: f64,
    /// Where this valve's carrier starts within the period, s (valves on separate timers).
    carrier_offset: f64,
    opening_delay: f64,
    closing_delay: f64,
    tau_spool: f64,
    /// Source selected: +1 supply, −1 sink.
    pub direction: f64,
    /// PWM comparator output.
    pub pwm_high: bool,
    /// Whether the coil currently holds the spool open (after the delays).
    pub spool_driven: bool,
    /// Time of the last PWM edge, s.
    pub last_edge: f64,
    /// Spool lift, 0 … 1.
    pub lift: f64,
}

impl PwmValve {
    /// A closed row valve with the valve parameters of `model` (the row's pin `(0, r)`).
    pub fn new(model: &PinModel) -> Self {
        Self::closed(
            model.pwm_period,
            model.opening_delay,
            model.closing_delay,
            model.tau_spool,
        )
    }

    /// A closed valve: PWM period, coil pull-in and drop-out delays, spool time constant (s).
    pub fn closed(pwm_period: f64, opening_delay: f64, closing_delay: f64, tau_spool: f64) -> Self {
        Self {
            pwm_period,
            carrier_offset: 0.0,
            opening_delay,
            closing_delay,
            tau_spool,
            direction: 1.0,
            pwm_high: false,
            spool_driven: false,
            last_edge: 0.0,
            lift: 0.0,
        }
    }

    /// The same valve on a carrier shifted by `offset` s.
    pub fn with_carrier_offset(mut self, offset: f64) -> Self {
        self.carrier_offset = offset;
        self
    }

    /// Closed and at rest at time `t`.
    pub fn reset(&mut self, t: f64) {
        self.pwm_high = false;
        self.spool_driven = false;
        self.last_edge = t;
        self.lift = 0.0;
    }

    /// Take a new signed duty at the start of a tick at `t0`: select the source (a zero duty
    /// keeps the last one) and set the comparator. Returns the duty magnitude.
    pub fn command(&mut self, t0: f64, duty: f64) -> f64 {
        if duty > 0.0 {
            self.direction = 1.0;
        } else if duty < 0.0 {
            self.direction = -1.0;
        }
        let d = duty.abs();
        let level = self.comparator(t0, d);
        if level != self.pwm_high {
            self.pwm_high = level;
            self.last_edge = t0;
        }
        d
    }

    /// PWM comparator output at time `t` for duty magnitude `d`.
    fn comparator(&self, t: f64, d: f64) -> bool {
        d >= 1.0 || carrier_phase(t - self.carrier_offset, self.pwm_period) < d * self.pwm_period - EVENT_EPS
    }

    /// Time of the next PWM edge after `t`, if any.
    pub fn next_pwm_edge(&self, t: f64, d: f64) -> Option<f64> {
        let period = self.pwm_period;
        let start = t - carrier_phase(t - self.carrier_offset, period);
        if self.pwm_high {
            (d < 1.0).then(|| (start + d * period).max(t))
        } else {
            (d > 0.0).then_some(start + period)
        }
    }

    /// When the spool drive will follow the PWM level, if it differs (after the delay).
    pub fn pending_switch(&self) -> Option<f64> {
        if self.pwm_high == self.spool_driven {
            return None;
        }
        let delay = if self.pwm_high {
            self.opening_delay
        } else {
            self.closing_delay
        };
        Some(self.last_edge + delay)
    }

    /// Flip the PWM output at an edge at time `t`.
    pub fn toggle_pwm(&mut self, t: f64) {
        self.pwm_high = !self.pwm_high;
        self.last_edge = t;
    }

    /// The coil's delay has passed: the spool drive follows the PWM level.
    pub fn follow_pwm(&mut self) {
        self.spool_driven = self.pwm_high;
    }

    /// The next PWM edge or coil switch after `t` at duty magnitude `d`, or `tb` if none
    /// comes before it.
    pub fn next_event(&self, t: f64, d: f64, tb: f64) -> f64 {
        let mut te = tb;
        if let Some(e) = self.next_pwm_edge(t, d) {
            te = te.min(e);
        }
        if let Some(s) = self.pending_switch() {
            te = te.min(s);
        }
        te.max(t)
    }

    /// Take the events due at `t` (duty magnitude `d`): a PWM edge, then the coil following
    /// the PWM if its delay has passed.
    pub fn take_events(&mut self, t: f64, d: f64, edge_from: f64) {
        if self.next_pwm_edge(edge_from, d).is_some_and(|e| e <= t + EVENT_EPS) {
            self.toggle_pwm(t);
        }
        if self.pending_switch().is_some_and(|s| s <= t + EVENT_EPS) {
            self.follow_pwm();
        }
    }

    /// Run the valve's events from `t0` to `t1` at duty magnitude `d` if it passes no oil
    /// throughout: the coil never pulls the spool in (no PWM, or pulses shorter than the
    /// pull-in delay) and the spool, falling back, is within the `overlap` of its lift that
    /// uncovers no orifice. Returns whether it did; if not, the valve is left as it was.
    pub fn stays_shut(&mut self, t0: f64, t1: f64, d: f64, overlap: f64) -> bool {
        if self.spool_driven || self.lift > overlap {
            return false;
        }
        let mut dry = self.clone();
        let mut t = t0;
        while t < t1 - EVENT_EPS {
            let te = dry.next_event(t, d, t1);
            let from = t;
            t = te;
            dry.take_events(t, d, from);
            if dry.spool_driven {
                return false;
            }
        }
        // Never driven: the spool falls back in closed form.
        dry.lift = self.lift_after(t1 - t0);
        *self = dry;
        true
    }

    /// The spool lift `dt` after the present (closed-form first-order motion towards the
    /// driven end).
    pub fn lift_after(&self, dt: f64) -> f64 {
        let target = if self.spool_driven { 1.0 } else { 0.0 };
        if self.lift == target {
            // At rest at its end (most valves, most of the time): no exponential to take.
            return target;
        }
        if dt == 0.0 {
            // exp(−0) is 1 exactly: the same sum without the exponential.
            return target + (self.lift - target);
        }
        target + (self.lift - target) * (-dt / self.tau_spool).exp()
    }
}
