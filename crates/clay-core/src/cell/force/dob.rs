//! Inverse-plant disturbance observer (thesis eq. 5.30–5.36).

use super::{linked, spool_equivalent, ForceObserver, Link, Validity};
use crate::cell::feedforward::DutyLine;
use crate::params::ObserverDesign;

/// A direct-form-I IIR filter per pin: `y = (Σ b_k x[n−k] − Σ_{k≥1} a_k y[n−k]) / a_0`.
#[derive(Debug, Clone)]
struct Iir {
    b: Vec<f64>,
    a: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
}

impl Iir {
    fn new(b: &[f64], a: &[f64], pins: usize) -> Self {
        let order = b.len().max(a.len());
        Self {
            b: b.to_vec(),
            a: a.to_vec(),
            x: vec![0.0; pins * order],
            y: vec![0.0; pins * order],
        }
    }

    fn order(&self) -> usize {
        self.b.len().max(self.a.len())
    }

    /// Fill the history of pin `pin` as if `input` had always been applied at steady state.
    fn settle(&mut self, pin: usize, input: f64, output: f64) {
        let o = self.order();
        self.x[pin * o..(pin + 1) * o].fill(input);
        self.y[pin * o..(pin + 1) * o].fill(output);
    }

    fn step(&mut self, pin: usize, input: f64) -> f64 {
        let o = self.order();
        let (x, y) = (&mut self.x[pin * o..(pin + 1) * o], &mut self.y[pin * o..(pin + 1) * o]);
        // Shift the histories by hand: for these few values a loop beats a memmove call.
        for k in (1..o).rev() {
            x[k] = x[k - 1];
            y[k] = y[k - 1];
        }
        x[0] = input;
        let mut acc = 0.0;
        for (k, b) in self.b.iter().enumerate() {
            acc += b * x[k];
        }
        for (k, a) in self.a.iter().enumerate().skip(1) {
            acc -= a * y[k];
        }
        y[0] = acc / self.a[0];
        y[0]
    }
}

/// Inverse-plant disturbance observer (eq. 5.30–5.36): the spool input that explains the
/// measured displacement (`z^{-d}·Q·P⁻¹`) minus the filtered spool input applied
/// (`z^{-d}·Q` after the valve model), as a force.
#[derive(Debug, Clone)]
pub struct Dob {
    valve: Iir,
    q: Iir,
    delay: Vec<f64>,
    delay_len: usize,
    inverse: Iir,
    force_per_input: f64,
    lines: Vec<DutyLine>,
    validity: Validity,
    force: Vec<f64>,
    valid: Vec<bool>,
    /// Whether each pin was connected on the last tick.
    was_connected: Vec<bool>,
}

impl Dob {
    /// From a design for pins with the given duty lines.
    pub fn new(design: &ObserverDesign, lines: Vec<DutyLine>, validity: Validity) -> Self {
        let pins = lines.len();
        let delay_len = design.dob_delay as usize;
        Self {
            valve: Iir::new(&design.dob_valve_num, &design.dob_valve_den, pins),
            q: Iir::new(&design.dob_q_num, &design.dob_q_den, pins),
            delay: vec![0.0; pins * delay_len.max(1)],
            delay_len,
            inverse: Iir::new(&design.dob_inverse_num, &design.dob_inverse_den, pins),
            force_per_input: design.dob_force_per_input,
            lines,
            validity,
            force: vec![0.0; pins],
            valid: vec![false; pins],
            was_connected: vec![true; pins],
        }
    }

    /// Pin `i` at rest at height `h`: the inverse plant sees a constant (its output is 0), no
    /// input has been applied.
    fn settle_pin(&mut self, i: usize, h: f64) {
        self.valve.settle(i, 0.0, 0.0);
        self.q.settle(i, 0.0, 0.0);
        self.inverse.settle(i, h, 0.0);
        let d = self.delay_len;
        self.delay[i * d..(i + 1) * d].fill(0.0);
    }
}

impl ForceObserver for Dob {
    fn name(&self) -> &'static str {
        "dob"
    }

    fn reset(&mut self, heights: &[f64]) {
        for (i, &h) in heights.iter().enumerate() {
            self.settle_pin(i, h);
        }
        self.force.fill(0.0);
        self.valid.fill(false);
        self.was_connected.fill(true);
    }

    fn update(&mut self, heights: &[f64], velocity: &[f64], applied_duty: &[f64], connected: &[bool]) {
        let d = self.delay_len;
        for i in 0..self.force.len() {
            // A sealed pin is outside the model; it restarts at rest when it reconnects.
            match linked(i, connected, &mut self.was_connected) {
                Link::Sealed => {
                    self.force[i] = 0.0;
                    self.valid[i] = false;
                    continue;
                }
                Link::Reconnected => self.settle_pin(i, heights[i]),
                Link::Connected => {}
            }
            let u = applied_duty.get(i).copied().unwrap_or(0.0);
            let spool = self.valve.step(i, spool_equivalent(u, &self.lines[i]));
            let mut filtered = self.q.step(i, spool);
            if d > 0 {
                let line = &mut self.delay[i * d..(i + 1) * d];
                let out = line[d - 1];
                line.copy_within(0..d - 1, 1);
                line[0] = filtered;
                filtered = out;
            }
            let explained = self.inverse.step(i, heights[i]);
            self.force[i] = self.force_per_input * (explained - filtered);
            self.valid[i] = self.validity.check(u, velocity[i], &self.lines[i]);
        }
    }

    fn force(&self) -> &[f64] {
        &self.force
    }

    fn valid(&self) -> &[bool] {
        &self.valid
    }
}
