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

use crate::estimators::{symmetrize, DutyLine};
use crate::params::ObserverDesign;

/// A force observer over `pins` pins.
pub trait ForceObserver: Send {
    /// Short name, used in recordings (`force_estimate_<name>_n`).
    fn name(&self) -> &'static str;
    /// Start over at rest at the given heights.
    fn reset(&mut self, heights: &[f64]);
    /// Take this tick's heights (m), velocity estimates (m/s) and the duties applied over the
    /// last period.
    fn update(&mut self, heights: &[f64], velocity: &[f64], applied_duty: &[f64]);
    /// Finger-force estimate of every pin, N (down positive).
    fn force(&self) -> &[f64];
    /// Whether each estimate is inside the region where the method can see.
    fn valid(&self) -> &[bool];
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
    }

    fn update(&mut self, _heights: &[f64], velocity: &[f64], applied_duty: &[f64]) {
        let n = self.n;
        for i in 0..self.force.len() {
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
        x.copy_within(0..o - 1, 1);
        y.copy_within(0..o - 1, 1);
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
        }
    }
}

impl ForceObserver for Dob {
    fn name(&self) -> &'static str {
        "dob"
    }

    fn reset(&mut self, heights: &[f64]) {
        for (i, &h) in heights.iter().enumerate() {
            self.valve.settle(i, 0.0, 0.0);
            self.q.settle(i, 0.0, 0.0);
            // A pin at rest at height h: the inverse plant sees a constant (its output is 0).
            self.inverse.settle(i, h, 0.0);
        }
        self.delay.fill(0.0);
        self.force.fill(0.0);
        self.valid.fill(false);
    }

    fn update(&mut self, heights: &[f64], velocity: &[f64], applied_duty: &[f64]) {
        let d = self.delay_len;
        for i in 0..self.force.len() {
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

/// Physical constants the [`NonlinearKalman`] needs, from the device file (nominal pin).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinPhysics {
    /// Stroke, m.
    pub stroke: f64,
    /// Moving mass, kg.
    pub mass: f64,
    /// Bottom area, m².
    pub a1: f64,
    /// Top annulus area, m².
    pub a2: f64,
    /// Viscous friction, N·s/m.
    pub viscous: f64,
    /// Coulomb friction, N.
    pub coulomb: f64,
    /// Gravity, m/s².
    pub gravity: f64,
    /// Bottom-chamber capacitance with the adapter open, m³/Pa.
    pub c1: f64,
    /// Leakage, m³/(Pa·s).
    pub leakage: f64,
    /// Supply, return and sink pressures, Pa.
    pub supply: f64,
    /// Return pressure on the top chamber, Pa.
    pub ret: f64,
    /// Sink pressure, Pa.
    pub sink: f64,
    /// Orifice gains of the supply and sink paths, m³/(s·√Pa).
    pub k_supply: f64,
    /// Sink path gain, m³/(s·√Pa).
    pub k_sink: f64,
    /// Laminar transition of the orifice law, Pa.
    pub laminar: f64,
    /// Measurement variance of the height sensor (noise + quantisation), m².
    pub measurement_variance: f64,
}

impl PinPhysics {
    /// The nominal pin of a device file.
    pub fn from_file(file: &crate::params::DeviceFile) -> Self {
        let p = &file.pin;
        let v = &file.valve;
        let root = (2.0 / file.fluid.density_kg_per_m3).sqrt();
        Self {
            stroke: p.stroke_m,
            mass: p.mass_kg,
            a1: p.bottom_area_m2,
            a2: p.top_area_m2,
            viscous: p.viscous_damping_n_s_per_m,
            coulomb: p.coulomb_friction_n,
            gravity: p.gravity_m_per_s2,
            c1: file.bottom_capacitance_m3_per_pa(),
            leakage: p.leakage_m3_per_pa_s,
            supply: file.supply.supply_pressure_pa,
            ret: file.supply.return_pressure_pa,
            sink: file.supply.sink_pressure_pa,
            k_supply: v.supply_discharge_coeff * v.orifice_area_m2 * root,
            k_sink: v.sink_discharge_coeff * v.orifice_area_m2 * root,
            laminar: v.laminar_transition_pa,
            measurement_variance: file.sensor.noise_std_m.powi(2) + file.sensor.resolution_m.powi(2) / 12.0,
        }
    }

    fn orifice(&self, dp: f64) -> f64 {
        dp / (dp * dp + self.laminar * self.laminar).sqrt().sqrt()
    }

    /// Average valve opening (fraction of the orifice) that gives duty `u` its steady free
    /// speed on the pin's duty line: the valve's PWM, delays and dead band in one number.
    fn opening(&self, u: f64, line: &DutyLine) -> f64 {
        let v = line.velocity(u);
        if v == 0.0 {
            return 0.0;
        }
        let q = self.a1 * v.abs();
        let rest = self.ret * self.a2 + self.mass * self.gravity;
        if v > 0.0 {
            let p1 = (rest + self.coulomb + self.viscous * v) / self.a1;
            q / (self.k_supply * self.orifice(self.supply - p1).max(1e-3))
        } else {
            let p1 = (rest - self.coulomb - self.viscous * v.abs()) / self.a1;
            q / (self.k_sink * self.orifice(p1 - self.sink).max(1e-3))
        }
    }

    /// Derivatives of `[y, v, p1, F]` under valve opening `a` in direction `dir`.
    fn derivatives(&self, s: &[f64; 4], a: f64, dir: f64) -> [f64; 4] {
        let [y, v, p1, f] = *s;
        let resting = (y <= 0.0 && v <= 0.0) || (y >= self.stroke && v >= 0.0);
        let v_free = if resting { 0.0 } else { v };
        let q = if dir >= 0.0 {
            self.k_supply * a * self.orifice(self.supply - p1)
        } else {
            -self.k_sink * a * self.orifice(p1 - self.sink)
        };
        let dp1 = (q - self.a1 * v_free - self.leakage * (p1 - self.ret)) / self.c1;
        // Friction smoothed over 5 mm/s: the observer steps at 0.2 ms, not the twin's 50 µs.
        let force = p1 * self.a1
            - self.ret * self.a2
            - self.viscous * v_free
            - self.coulomb * (v_free / 5e-3).tanh()
            - self.mass * self.gravity
            - f;
        let mut dv = force / self.mass;
        if (y <= 0.0 && v <= 0.0 && dv < 0.0) || (y >= self.stroke && v >= 0.0 && dv > 0.0) {
            dv = 0.0;
        }
        [v_free, dv, dp1, 0.0]
    }
}

/// Beyond the thesis (5.6): an extended Kalman filter on the nonlinear pin model with the
/// environment force as a random-walk state, `[y, v, p1, F]`, measuring the height. Because it
/// carries the bottom-chamber pressure through the orifice law and the membrane compliance, it
/// keeps estimating with the valve closed (the pin sinks into the compliance under a push),
/// with the duty saturated (the orifice law still holds) and at rest (the pressure a push
/// builds is in its state); what it cannot resolve at rest is a force inside the Coulomb
/// friction band.
#[derive(Debug, Clone)]
pub struct NonlinearKalman {
    physics: PinPhysics,
    lines: Vec<DutyLine>,
    dt: f64,
    substeps: u32,
    q: [f64; 4],
    s: Vec<[f64; 4]>,
    p: Vec<[[f64; 4]; 4]>,
    force: Vec<f64>,
    valid: Vec<bool>,
}

/// Process noise per step of [`NonlinearKalman`]: height (m), velocity (m/s), pressure (Pa),
/// force (N).
pub const EKF_PROCESS_NOISE: [f64; 4] = [1e-6, 2e-3, 300.0, 0.02];

impl NonlinearKalman {
    /// For pins with the given duty lines, stepping every `dt` s.
    pub fn new(physics: PinPhysics, lines: Vec<DutyLine>, dt: f64) -> Self {
        let pins = lines.len();
        let q = EKF_PROCESS_NOISE.map(|x| x * x);
        Self {
            physics,
            lines,
            dt,
            substeps: 5,
            q,
            s: vec![[0.0; 4]; pins],
            p: vec![[[0.0; 4]; 4]; pins],
            force: vec![0.0; pins],
            valid: vec![true; pins],
        }
    }

    /// One tick of the model from state `s` (RK2 sub-steps).
    fn propagate(&self, s: &[f64; 4], a: f64, dir: f64) -> [f64; 4] {
        let h = self.dt / self.substeps as f64;
        let mut x = *s;
        for _ in 0..self.substeps {
            let k1 = self.physics.derivatives(&x, a, dir);
            let mid = [0, 1, 2, 3].map(|j| x[j] + 0.5 * h * k1[j]);
            let k2 = self.physics.derivatives(&mid, a, dir);
            x = [0, 1, 2, 3].map(|j| x[j] + h * k2[j]);
            x[0] = x[0].clamp(0.0, self.physics.stroke);
        }
        x
    }
}

impl ForceObserver for NonlinearKalman {
    fn name(&self) -> &'static str {
        "ekf"
    }

    fn reset(&mut self, heights: &[f64]) {
        let ph = &self.physics;
        let rest = (ph.ret * ph.a2 + ph.mass * ph.gravity) / ph.a1;
        for (i, &h) in heights.iter().enumerate() {
            self.s[i] = [h, 0.0, rest, 0.0];
            let mut p0 = [[0.0; 4]; 4];
            for (j, var) in [ph.measurement_variance, 1e-4, 1e8, 1.0].into_iter().enumerate() {
                p0[j][j] = var;
            }
            self.p[i] = p0;
        }
        self.force.fill(0.0);
        self.valid.fill(true);
    }

    fn update(&mut self, heights: &[f64], _velocity: &[f64], applied_duty: &[f64]) {
        // Finite-difference steps for the Jacobian, per state.
        const STEP: [f64; 4] = [1e-6, 1e-4, 10.0, 1e-3];
        for i in 0..self.force.len() {
            let u = applied_duty.get(i).copied().unwrap_or(0.0);
            let a = self.physics.opening(u, &self.lines[i]);
            let dir = if u < 0.0 { -1.0 } else { 1.0 };
            let s = self.s[i];
            let pred = self.propagate(&s, a, dir);
            let mut f = [[0.0; 4]; 4];
            for c in 0..4 {
                let mut sp = s;
                sp[c] += STEP[c];
                let moved = self.propagate(&sp, a, dir);
                for r in 0..4 {
                    f[r][c] = (moved[r] - pred[r]) / STEP[c];
                }
            }
            let p = &self.p[i];
            let mut pp = [[0.0; 4]; 4];
            for r in 0..4 {
                for c in 0..4 {
                    let mut acc = 0.0;
                    for k in 0..4 {
                        for l in 0..4 {
                            acc += f[r][k] * p[k][l] * f[c][l];
                        }
                    }
                    pp[r][c] = acc;
                }
                pp[r][r] += self.q[r];
            }
            let innovation = heights[i] - pred[0];
            let sv = pp[0][0] + self.physics.measurement_variance;
            let k = [pp[0][0] / sv, pp[1][0] / sv, pp[2][0] / sv, pp[3][0] / sv];
            let mut post = [0.0; 4];
            for r in 0..4 {
                post[r] = pred[r] + k[r] * innovation;
            }
            post[0] = post[0].clamp(0.0, self.physics.stroke);
            let mut pn = [[0.0; 4]; 4];
            for r in 0..4 {
                for c in 0..4 {
                    pn[r][c] = pp[r][c] - k[r] * pp[0][c];
                }
            }
            symmetrize(&mut pn);
            let finite = post.iter().all(|x| x.is_finite()) && pn.iter().flatten().all(|x| x.is_finite());
            if finite {
                self.s[i] = post;
                self.p[i] = pn;
            }
            self.force[i] = self.s[i][3];
            self.valid[i] = finite;
        }
    }

    fn force(&self) -> &[f64] {
        &self.force
    }

    fn valid(&self) -> &[bool] {
        &self.valid
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::DeviceFile;

    fn file() -> DeviceFile {
        DeviceFile::from_toml_str(include_str!("../../../devices/gt-5x5.toml"), "gt-5x5").unwrap()
    }

    fn observers(file: &DeviceFile) -> Vec<Box<dyn ForceObserver>> {
        let lines = vec![crate::control::THESIS_DUTY_LINE; 2];
        let design = file.observers.as_ref().expect("the device file has observer designs");
        let validity = Validity {
            duty_limit: 0.9,
            min_speed: 3e-3,
        };
        vec![
            Box::new(Pio::new(design, lines.clone(), validity)),
            Box::new(Dob::new(design, lines.clone(), validity)),
            Box::new(NonlinearKalman::new(PinPhysics::from_file(file), lines, 1e-3)),
        ]
    }

    #[test]
    fn observers_stay_finite_on_wild_input_and_rest_at_zero() {
        let file = file();
        for mut o in observers(&file) {
            o.reset(&[0.02, 0.0]);
            // At rest with the valve closed nothing is pushing.
            for _ in 0..500 {
                o.update(&[0.02, 0.0], &[0.0, 0.0], &[0.0, 0.0]);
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
                o.update(&h, &[r - 0.5, 0.1], &u);
                assert!(o.force().iter().all(|f| f.is_finite()), "{} went non-finite", o.name());
            }
        }
    }

    #[test]
    fn spool_equivalent_is_zero_in_the_dead_band_and_one_at_full_duty() {
        let line = crate::control::THESIS_DUTY_LINE;
        assert_eq!(spool_equivalent(0.1, &line), 0.0);
        assert!((spool_equivalent(1.0, &line) - 1.0).abs() < 1e-12);
        assert!((spool_equivalent(-1.0, &line) + 1.0).abs() < 1e-12);
    }
}
