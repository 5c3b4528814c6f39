//! Proportional-integral observer (thesis eq. 5.23).

use super::{linked, spool_equivalent, ForceObserver, Link, Validity};
use crate::cell::feedforward::DutyLine;
use crate::params::ObserverDesign;

/// Discrete proportional-integral observer (eq. 5.23) on an `n`-state model with the velocity as
/// output: `x̂' = Φx̂ + Γx + F f̂ + L1(y − Cx̂)`, `f̂' = f̂ + L2(y − Cx̂)`.
#[derive(Debug, Clone)]
pub struct Pio {
    n: usize,
    phi: Vec<f64>,
    gamma: Vec<f64>,
    f: Vec<f64>,
    l1: Vec<f64>,
    l2: f64,
    lines: Vec<DutyLine>,
    validity: Validity,
    states: Vec<f64>,
    scratch: Vec<f64>,
    force: Vec<f64>,
    valid: Vec<bool>,
    /// Whether each pin was connected on the last tick.
    was_connected: Vec<bool>,
}

impl Pio {
    /// From a design (see [`ObserverDesign`]) for pins with the given duty lines.
    pub fn new(design: &ObserverDesign, lines: Vec<DutyLine>, validity: Validity) -> Self {
        let n = design.pio_gamma.len();
        let pins = lines.len();
        Self {
            n,
            phi: design.pio_phi.iter().flatten().copied().collect(),
            gamma: design.pio_gamma.clone(),
            f: design.pio_f.clone(),
            l1: design.pio_l1.clone(),
            l2: design.pio_l2,
            lines,
            validity,
            states: vec![0.0; pins * n],
            scratch: vec![0.0; n],
            force: vec![0.0; pins],
            valid: vec![false; pins],
            was_connected: vec![true; pins],
        }
    }
}

impl ForceObserver for Pio {
    fn name(&self) -> &'static str {
        "pio"
    }

    fn reset(&mut self, _heights: &[f64]) {
        self.states.fill(0.0);
        self.force.fill(0.0);
        self.valid.fill(false);
        self.was_connected.fill(true);
    }

    fn update(&mut self, _heights: &[f64], velocity: &[f64], applied_duty: &[f64], connected: &[bool]) {
        let n = self.n;
        for i in 0..self.force.len() {
            // A sealed pin is outside the model; it restarts at rest when it reconnects.
            match linked(i, connected, &mut self.was_connected) {
                Link::Sealed => {
                    self.force[i] = 0.0;
                    self.valid[i] = false;
                    continue;
                }
                Link::Reconnected => self.states[i * n..(i + 1) * n].fill(0.0),
                Link::Connected => {}
            }
            let u = applied_duty.get(i).copied().unwrap_or(0.0);
            let input = spool_equivalent(u, &self.lines[i]);
            let x = &self.states[i * n..(i + 1) * n];
            // Output: the velocity, the model's first state.
            let innovation = velocity[i] - x[0];
            for r in 0..n {
                let mut acc = self.gamma[r] * input + self.f[r] * self.force[i] + self.l1[r] * innovation;
                for c in 0..n {
                    acc += self.phi[r * n + c] * x[c];
                }
                self.scratch[r] = acc;
            }
            self.states[i * n..(i + 1) * n].copy_from_slice(&self.scratch);
            self.force[i] += self.l2 * innovation;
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
