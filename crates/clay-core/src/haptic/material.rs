//! Materials: what a pressed pin feels like, as a virtual body behind each pin.
//!
//! Every pin of the surface carries a virtual body with a deflection `x` (m, down from its rest
//! height) and a rate `v` (m/s, down), integrated every tick from the force the finger puts on
//! the pin: `m·dv/dt = F − restoring(x, v) − coupling·Σ(x − x_neighbour) − b·v`. A material is
//! a small type implementing [`Material`]: its restoring force, its damping, and whether and how
//! it yields (a permanent set moves the pin's rest height, the shape itself).
//!
//! | material | behaviour |
//! |---|---|
//! | [`Elastic`] | a spring `k·x`, optionally coupled to the four neighbours (a press dents them too) |
//! | [`Viscous`] | a strong dashpot with a weak spring: sinks while pushed, creeps back slowly |
//! | [`Plastic`] | elastic up to a yield force, then the shape flows down: a permanent set |
//! | [`Clay`] | plastic, and what is pressed down rises in the neighbours (volume conserved) |
//! | [`Creep`] | a spring in series with a Kelvin element: gives way more the longer it is held |
//! | [`Buckling`] | stiff up to a buckling force, then snaps through to a softer branch |
//!
//! The types hold only their parameters; per-pin state lives in the haptic stage's arrays, so
//! switching material never allocates.

/// One material's law. Every method is evaluated per pin per tick and must not allocate.
pub trait Material {
    /// Name used by the API and the UI.
    fn name(&self) -> &'static str;
    /// Restoring force of the virtual body, N (up), at deflection `x` m (down) after `dt` s;
    /// `state` is the pin's own internal state (0 when the touch begins).
    fn restoring(&self, x: f64, state: &mut f64, dt: f64) -> f64;
    /// Damping of the virtual body, N·s/m.
    fn damping(&self) -> f64;
    /// Stiffness for small deflections, N/m (what the thesis' admittance scheme takes as `k`).
    fn stiffness(&self) -> f64;
    /// Coupling stiffness to each of the four neighbours, N/m.
    fn coupling(&self) -> f64 {
        0.0
    }
    /// Rate at which the rest height itself sinks under force `force` N, m/s (a permanent set).
    fn flow_rate(&self, _force: f64) -> f64 {
        0.0
    }
    /// Whether a permanent set is given back by the neighbours (what sinks here rises there).
    fn conserves_volume(&self) -> bool {
        false
    }
}

/// A linear spring, coupled to the neighbours (MIT Materiable's elasticity).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Elastic {
    /// N/m.
    pub stiffness: f64,
    /// N·s/m.
    pub damping: f64,
    /// Coupling to each neighbour as a fraction of `stiffness` (0: pins independent).
    pub coupling: f64,
}

/// A dashpot with a weak return spring.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Viscous {
    /// N·s/m.
    pub damping: f64,
    /// Return spring, N/m.
    pub stiffness: f64,
}

/// Elastic up to a yield force, then a permanent set flowing at `(F − F_y)/flow_damping`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plastic {
    /// N/m.
    pub stiffness: f64,
    /// N·s/m.
    pub damping: f64,
    /// Yield force, N.
    pub yield_n: f64,
    /// How slowly the material flows past yield, N·s/m.
    pub flow_damping: f64,
}

/// Plastic with its volume conserved: a set at one pin lifts its neighbours by as much in all.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clay(pub Plastic);

/// A spring in series with a Kelvin element (spring `creep_stiffness` ∥ a dashpot): the
/// deflection under a held force grows from `F/k` to `F/k + F/k_c` with time constant `τ`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Creep {
    /// Instant stiffness, N/m.
    pub stiffness: f64,
    /// N·s/m.
    pub damping: f64,
    /// Stiffness of the creeping part, N/m.
    pub creep_stiffness: f64,
    /// Creep time constant, s.
    pub time_constant_s: f64,
}

/// Snap-through: `k·x` up to the buckling force, a falling branch over `collapse_m` down to
/// `residual_n`, then a stiffening branch. Pressed past the buckling force the pin gives way;
/// it snaps back once the force falls under the residual force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Buckling {
    /// N/m.
    pub stiffness: f64,
    /// N·s/m.
    pub damping: f64,
    /// Force at which it buckles, N.
    pub buckle_n: f64,
    /// Travel of the snap, m.
    pub collapse_m: f64,
    /// Force left at the end of the snap, N.
    pub residual_n: f64,
    /// Stiffness after the snap, N/m.
    pub post_stiffness: f64,
}

impl Material for Elastic {
    fn name(&self) -> &'static str {
        "elastic"
    }
    fn restoring(&self, x: f64, _: &mut f64, _: f64) -> f64 {
        self.stiffness * x
    }
    fn damping(&self) -> f64 {
        self.damping
    }
    fn stiffness(&self) -> f64 {
        self.stiffness
    }
    fn coupling(&self) -> f64 {
        self.coupling * self.stiffness
    }
}

impl Material for Viscous {
    fn name(&self) -> &'static str {
        "viscous"
    }
    fn restoring(&self, x: f64, _: &mut f64, _: f64) -> f64 {
        self.stiffness * x
    }
    fn damping(&self) -> f64 {
        self.damping
    }
    fn stiffness(&self) -> f64 {
        self.stiffness
    }
}

impl Material for Plastic {
    fn name(&self) -> &'static str {
        "plastic"
    }
    fn restoring(&self, x: f64, _: &mut f64, _: f64) -> f64 {
        self.stiffness * x
    }
    fn damping(&self) -> f64 {
        self.damping
    }
    fn stiffness(&self) -> f64 {
        self.stiffness
    }
    fn flow_rate(&self, force: f64) -> f64 {
        (force - self.yield_n).max(0.0) / self.flow_damping
    }
}

impl Material for Clay {
    fn name(&self) -> &'static str {
        "clay"
    }
    fn restoring(&self, x: f64, state: &mut f64, dt: f64) -> f64 {
        self.0.restoring(x, state, dt)
    }
    fn damping(&self) -> f64 {
        self.0.damping
    }
    fn stiffness(&self) -> f64 {
        self.0.stiffness
    }
    fn flow_rate(&self, force: f64) -> f64 {
        self.0.flow_rate(force)
    }
    fn conserves_volume(&self) -> bool {
        true
    }
}

impl Material for Creep {
    fn name(&self) -> &'static str {
        "creep"
    }
    /// `state` is the Kelvin element's deflection: `η·ẋ_c = k·(x − x_c) − k_c·x_c`, with
    /// `η = k_c·τ`, integrated implicitly (stable for any `dt`).
    fn restoring(&self, x: f64, x_creep: &mut f64, dt: f64) -> f64 {
        let eta = self.creep_stiffness * self.time_constant_s;
        *x_creep = (*x_creep * eta + dt * self.stiffness * x) / (eta + dt * (self.stiffness + self.creep_stiffness));
        self.stiffness * (x - *x_creep)
    }
    fn damping(&self) -> f64 {
        self.damping
    }
    fn stiffness(&self) -> f64 {
        self.stiffness
    }
}

impl Material for Buckling {
    fn name(&self) -> &'static str {
        "buckling"
    }
    fn restoring(&self, x: f64, _: &mut f64, _: f64) -> f64 {
        let x_buckle = self.buckle_n / self.stiffness;
        if x <= x_buckle {
            self.stiffness * x
        } else if x <= x_buckle + self.collapse_m {
            self.buckle_n - (self.buckle_n - self.residual_n) * (x - x_buckle) / self.collapse_m
        } else {
            self.residual_n + self.post_stiffness * (x - x_buckle - self.collapse_m)
        }
    }
    fn damping(&self) -> f64 {
        self.damping
    }
    fn stiffness(&self) -> f64 {
        self.stiffness
    }
}

/// Largest virtual stiffness, N/m: with the smallest virtual mass the semi-implicit step stays
/// well inside its stability limit (`ω·dt ≤ 0.8` at 1 ms).
pub const MAX_STIFFNESS: f64 = 3000.0;
/// Largest virtual damping, N·s/m.
pub const MAX_DAMPING: f64 = 100.0;

/// A material and its parameters, as the API selects it (one variant per material type).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MaterialSpec {
    /// See [`Elastic`].
    Elastic(Elastic),
    /// See [`Viscous`].
    Viscous(Viscous),
    /// See [`Plastic`].
    Plastic(Plastic),
    /// See [`Clay`].
    Clay(Clay),
    /// See [`Creep`].
    Creep(Creep),
    /// See [`Buckling`].
    Buckling(Buckling),
}

impl Default for MaterialSpec {
    /// A 60 N/m spring (the thesis' stiffer admittance example, 0.06 N/mm), critically damped
    /// with the default 50 g body.
    fn default() -> Self {
        MaterialSpec::Elastic(Elastic {
            stiffness: 60.0,
            damping: 3.5,
            coupling: 0.0,
        })
    }
}

impl MaterialSpec {
    /// The material behind the spec.
    pub fn material(&self) -> &dyn Material {
        match self {
            MaterialSpec::Elastic(m) => m,
            MaterialSpec::Viscous(m) => m,
            MaterialSpec::Plastic(m) => m,
            MaterialSpec::Clay(m) => m,
            MaterialSpec::Creep(m) => m,
            MaterialSpec::Buckling(m) => m,
        }
    }
}

/// The virtual bodies of every pin, integrated with a semi-implicit Euler step (the damping
/// implicit), which is stable for the stiffness and mass limits checked on the way in.
#[derive(Debug, Clone, PartialEq)]
pub struct VirtualBodies {
    /// Deflection down from the rest height, m.
    pub x: Vec<f64>,
    /// Rate of deflection, m/s (down).
    pub v: Vec<f64>,
    /// Each material's own per-pin state.
    pub state: Vec<f64>,
}

impl VirtualBodies {
    /// `pins` bodies at rest.
    pub fn new(pins: usize) -> Self {
        Self {
            x: vec![0.0; pins],
            v: vec![0.0; pins],
            state: vec![0.0; pins],
        }
    }

    /// Every body back at rest.
    pub fn clear(&mut self) {
        self.x.fill(0.0);
        self.v.fill(0.0);
        self.state.fill(0.0);
    }

    /// Advance pin `i` one step of `dt` s under `force` N (down) with virtual `mass` kg and
    /// `extra_damping` N·s/m on top of the material's; `neighbour_pull` is `Σ x_j` over its
    /// `neighbours` grid neighbours.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        i: usize,
        material: &dyn Material,
        force: f64,
        mass: f64,
        extra_damping: f64,
        neighbour_pull: f64,
        neighbours: usize,
        dt: f64,
    ) {
        let x = self.x[i];
        let spring = material.restoring(x, &mut self.state[i], dt);
        let coupling = material.coupling() * (neighbours as f64 * x - neighbour_pull);
        let b = material.damping() + extra_damping;
        let v = (self.v[i] + dt * (force - spring - coupling) / mass) / (1.0 + dt * b / mass);
        self.v[i] = v;
        self.x[i] = x + dt * v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn elastic(k: f64, b: f64) -> Elastic {
        Elastic {
            stiffness: k,
            damping: b,
            coupling: 0.0,
        }
    }

    /// The step response of `m·ẍ + b·ẋ + k·x = F` in closed form (underdamped).
    fn closed_form(m: f64, b: f64, k: f64, f: f64, t: f64) -> f64 {
        let wn = (k / m).sqrt();
        let zeta = b / (2.0 * (k * m).sqrt());
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        f / k * (1.0 - (-zeta * wn * t).exp() * ((wd * t).cos() + zeta * wn / wd * (wd * t).sin()))
    }

    #[test]
    fn a_spring_body_follows_the_closed_form_step_response() {
        let (m, b, k, f, dt) = (0.02, 0.3, 60.0, 0.5, 1e-4);
        let mut bodies = VirtualBodies::new(1);
        let spring = elastic(k, b);
        let mut worst: f64 = 0.0;
        for n in 1..=5000 {
            bodies.step(0, &spring, f, m, 0.0, 0.0, 0, dt);
            worst = worst.max((bodies.x[0] - closed_form(m, b, k, f, n as f64 * dt)).abs());
        }
        // First-order method: the error is O(dt) relative to the deflection F/k = 8.3 mm.
        assert!(worst < 0.02 * f / k, "worst error {worst} m");
        assert!((bodies.x[0] - f / k).abs() < 1e-4);
    }

    #[test]
    fn a_plastic_pin_flows_only_past_its_yield_and_creep_grows_to_its_long_term_deflection() {
        let p = Plastic {
            stiffness: 100.0,
            damping: 0.5,
            yield_n: 0.4,
            flow_damping: 10.0,
        };
        assert_eq!(p.flow_rate(0.3), 0.0);
        assert!((p.flow_rate(0.6) - 0.02).abs() < 1e-12);
        let c = Creep {
            stiffness: 100.0,
            damping: 0.5,
            creep_stiffness: 50.0,
            time_constant_s: 1.0,
        };
        let mut bodies = VirtualBodies::new(1);
        for _ in 0..20_000 {
            bodies.step(0, &c, 0.5, 0.02, 0.0, 0.0, 0, 1e-3);
        }
        // Long-term: 0.5/100 + 0.5/50 = 15 mm.
        assert!((bodies.x[0] - 0.015).abs() < 2e-4, "{}", bodies.x[0]);
    }

    #[test]
    fn a_buckling_pin_snaps_through_past_its_buckling_force() {
        // Overdamped, so that a suddenly applied force does not overshoot into the snap.
        let m = Buckling {
            stiffness: 200.0,
            damping: 5.0,
            buckle_n: 0.6,
            collapse_m: 0.005,
            residual_n: 0.2,
            post_stiffness: 100.0,
        };
        let settle = |f: f64| {
            let mut bodies = VirtualBodies::new(1);
            for _ in 0..5000 {
                bodies.step(0, &m, f, 0.02, 0.0, 0.0, 0, 1e-3);
            }
            bodies.x[0]
        };
        // Under the buckling force: x = F/k; past it: beyond the snap (3 mm + 5 mm + ...).
        assert!((settle(0.5) - 0.0025).abs() < 1e-5);
        assert!(settle(0.65) > 0.003 + 0.005);
    }

    #[test]
    fn bad_parameters_are_refused_with_their_name() {
        let bad = MaterialSpec::Elastic(elastic(f64::NAN, 0.5));
        let Err(crate::stage::Rejected::OutOfRange { what, .. }) = bad.check() else {
            panic!("NaN stiffness accepted")
        };
        assert_eq!(what, "stiffness");
        let too_stiff = MaterialSpec::Elastic(elastic(1e5, 0.5));
        assert!(too_stiff.check().is_err());
        assert!(MaterialSpec::default().check().is_ok());
    }
}
