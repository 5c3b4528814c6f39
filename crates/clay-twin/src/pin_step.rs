//! Integrating one pin on its own. A pin whose control adapter is sealed takes no oil from its
//! row channel, and neither does the only open pin of a row whose valve stays closed: either
//! is independent of the row valve, the other pins and the supply line, and needs neither the
//! row's event splitting nor the channel solve. Its chamber has the sealed or the open
//! adapter's compliance.
//!
//! * [`rk4_no_flow`]: classical Runge–Kutta over a sub-step (such a pin that something
//!   touches);
//! * [`dopri_no_flow`]: Dormand–Prince 5(4) with its own step size, kept from tick to tick, for
//!   such a pin that moves with nothing touching it (one that has just sealed while moving, or
//!   that a push has left ringing): a few steps a tick where the fixed sub-steps take twenty;
//! * [`quiet_step`]: one linearly implicit (Rosenbrock–Euler) step over one or more ticks,
//!   with the analytic Jacobian, for such a pin at rest or creeping with its leakage and nothing
//!   touching it. The smoothed Coulomb friction makes such a pin stiff (≈7000 s⁻¹ below the
//!   smoothing speed), too stiff for an explicit step of 1 ms; the implicit step is L-stable
//!   and exact to first order, and over a tick a quiet pin moves nanometres.

use clay_core::physics::{fast_tanh, Inputs, PinModel};

/// The integrated state of one pin: bottom-chamber pressure (Pa), height (m), velocity (m/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PinState {
    pub p1: f64,
    pub y: f64,
    pub v: f64,
}

impl PinState {
    /// The state after a step, with the end stops and the cavitation floor applied: end stops
    /// are inelastic (the pin stops where it meets them).
    pub fn settled(self, m: &PinModel) -> Self {
        let (mut y, mut v) = (self.y, self.v);
        if y <= 0.0 {
            y = 0.0;
            v = v.max(0.0);
        } else if y >= m.stroke {
            y = m.stroke;
            v = v.min(0.0);
        }
        Self {
            p1: self.p1.max(m.vapour),
            y,
            v,
        }
    }
}

/// No flow in, the adapter `open` or sealed, the environment's `external_force`.
fn no_flow(open: bool, external_force: f64) -> Inputs {
    Inputs {
        valve_flow: 0.0,
        adapter_open: open,
        external_force,
    }
}

/// One classical RK4 step of `h` s of a pin taking no flow (adapter `open` or sealed) from `s`
/// at time `t`, the environment's force given by `force(y, v, t)`.
pub(crate) fn rk4_no_flow(
    m: &PinModel,
    open: bool,
    s: PinState,
    t: f64,
    h: f64,
    force: impl Fn(f64, f64, f64) -> f64,
) -> PinState {
    let f = |x: [f64; 3], tc: f64| {
        let d = m.derivatives(x[0], x[1], x[2], &no_flow(open, force(x[1], x[2], tc)));
        [d.dp1, d.dy, d.dv]
    };
    let x0 = [s.p1, s.y, s.v];
    let at = |k: [f64; 3], c: f64| [x0[0] + c * k[0], x0[1] + c * k[1], x0[2] + c * k[2]];
    let k1 = f(x0, t);
    let k2 = f(at(k1, 0.5 * h), t + 0.5 * h);
    let k3 = f(at(k2, 0.5 * h), t + 0.5 * h);
    let k4 = f(at(k3, h), t + h);
    let n = |j: usize| x0[j] + h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
    PinState {
        p1: n(0),
        y: n(1),
        v: n(2),
    }
    .settled(m)
}

/// Height error a [`dopri_no_flow`] step may make, m: a ten-thousandth of the micrometre the
/// twin's shortcuts are held to against its full integration.
pub(crate) const OWN_TOLERANCE_M: f64 = 1e-10;

/// Dormand–Prince 5(4) tableau (autonomous: no nodes needed): the stages, the fifth-order weights (also the last stage:
/// first same as last) and the difference to the embedded fourth-order ones.
const DP_A: [[f64; 6]; 6] = [
    [0.2, 0.0, 0.0, 0.0, 0.0, 0.0],
    [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
    [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
    [
        19372.0 / 6561.0,
        -25360.0 / 2187.0,
        64448.0 / 6561.0,
        -212.0 / 729.0,
        0.0,
        0.0,
    ],
    [
        9017.0 / 3168.0,
        -355.0 / 33.0,
        46732.0 / 5247.0,
        49.0 / 176.0,
        -5103.0 / 18656.0,
        0.0,
    ],
    [
        35.0 / 384.0,
        0.0,
        500.0 / 1113.0,
        125.0 / 192.0,
        -2187.0 / 6784.0,
        11.0 / 84.0,
    ],
];
const DP_E: [f64; 7] = [
    71.0 / 57600.0,
    0.0,
    -71.0 / 16695.0,
    71.0 / 1920.0,
    -17253.0 / 339200.0,
    22.0 / 525.0,
    -1.0 / 40.0,
];

/// Integrate a pin taking no flow (adapter `open` or sealed) with nothing touching it from `s`
/// over `span` s with Dormand–Prince 5(4), starting with the step `h` it proposed last time and
/// leaving there the one it proposes next. The local error is held to [`OWN_TOLERANCE_M`] in
/// height, and to what moves the height as much in the pressure (its chamber's compliance over
/// the bore) and the velocity (over a millisecond). The end stops and the cavitation floor are
/// applied after every accepted step, as after an RK4 sub-step.
///
/// Bounded work: at most `max_steps` attempts, accepted or rejected (a step whose error is not
/// finite is rejected and shrunk); whatever of the span is left then is covered by `fallback`
/// classical RK4 sub-steps, as a pin on the fixed sub-steps would be. The proposed step stays
/// within `[span·10⁻⁶, span]` and starts again from a quarter of the span if it is not finite.
pub(crate) fn dopri_no_flow(
    m: &PinModel,
    open: bool,
    mut s: PinState,
    span: f64,
    h: &mut f64,
    max_steps: u32,
    fallback: u32,
) -> PinState {
    let c1 = if open { m.c1_open } else { m.c1_sealed };
    let inv_tolerance = [
        c1 / (OWN_TOLERANCE_M * m.a1),
        1.0 / OWN_TOLERANCE_M,
        1.0 / (OWN_TOLERANCE_M * 1e3),
    ];
    let f = |x: &[f64; 3]| {
        let d = m.derivatives(x[0], x[1], x[2], &no_flow(open, 0.0));
        [d.dp1, d.dy, d.dv]
    };
    let combine = |x0: &[f64; 3], step: f64, w: &[f64], k: &[[f64; 3]; 7]| {
        let mut x = *x0;
        for (n, xn) in x.iter_mut().enumerate() {
            *xn += step * w.iter().zip(k).map(|(wi, ki)| wi * ki[n]).sum::<f64>();
        }
        x
    };
    let (h_min, h_max) = (span * 1e-6, span);
    if !h.is_finite() {
        *h = 0.25 * span;
    }
    *h = h.clamp(h_min, h_max);
    let mut k = [[0.0; 3]; 7];
    let mut x0 = [s.p1, s.y, s.v];
    k[0] = f(&x0);
    let mut left = span;
    // Rounding leaves a span's end a few ulps away: no step for that.
    for _ in 0..max_steps {
        if left <= span * 1e-12 {
            return s;
        }
        let last = *h >= left;
        let step = if last { left } else { *h };
        for j in 0..6 {
            let x = combine(&x0, step, &DP_A[j][..=j], &k);
            k[j + 1] = f(&x);
        }
        // Stage 7's argument is the fifth-order solution (first same as last).
        let x1 = combine(&x0, step, &DP_A[5], &k);
        let err = ((0..3)
            .map(|n| {
                let e = step * DP_E.iter().zip(&k).map(|(ei, ki)| ei * ki[n]).sum::<f64>();
                (e * inv_tolerance[n]).powi(2)
            })
            .sum::<f64>()
            / 3.0)
            .sqrt();
        if !err.is_finite() || err > 1.0 {
            let shrink = if err.is_finite() {
                (0.9 * err.powf(-0.2)).max(0.2)
            } else {
                0.2
            };
            *h = (step * shrink).clamp(h_min, h_max);
            continue;
        }
        let grow = if err > 0.0 {
            (0.9 * err.powf(-0.2)).clamp(0.2, 5.0)
        } else {
            5.0
        };
        let next = PinState {
            p1: x1[0],
            y: x1[1],
            v: x1[2],
        }
        .settled(m);
        x0 = [next.p1, next.y, next.v];
        // A stop or the vapour floor changed the state: its derivative is not stage 7's.
        k[0] = if x0 == x1 { k[6] } else { f(&x0) };
        s = next;
        left -= step;
        // A last step cut short by the span's end says nothing against a longer next one.
        if !(last && grow >= 1.0) {
            *h = (step * grow).clamp(h_min, h_max);
        }
    }
    if left > span * 1e-12 {
        let n = fallback.max(1);
        let sub = left / n as f64;
        for _ in 0..n {
            s = rk4_no_flow(m, open, s, 0.0, sub, |_, _, _| 0.0);
        }
    }
    s
}

/// Whether a pin taking no flow (adapter `open` or sealed) at `s` with no force on it is quiet
/// enough for [`quiet_step`]: slower than `speed` m/s and accelerating by less than that per
/// tick of `tick` s (a pin that just sealed while moving, or that a push left ringing, is not).
pub(crate) fn is_quiet(m: &PinModel, open: bool, s: PinState, speed: f64, tick: f64) -> bool {
    if s.v.abs() >= speed {
        return false;
    }
    let d = m.derivatives(s.p1, s.y, s.v, &no_flow(open, 0.0));
    d.dv.abs() * tick < speed
}

/// Ticks a quiet pin goes between its implicit steps: it is integrated every this many ticks
/// over all of them at once (staggered by pin, so that every tick steps a tenth of the quiet
/// pins). At the leak's creep of ≈3 µm/s its state lags the tick by nanometres.
pub(crate) const QUIET_STRIDE: u32 = 10;

/// One linearly implicit Euler step of `h` s of an untouched pin taking no flow (adapter
/// `open` or sealed):
/// `x₁ = x₀ + h·(I − h·J)⁻¹·f(x₀)` with `J` the analytic Jacobian of the pin's equations
/// (sealed adapter, top chamber quasi-static). A pin resting on an end stop keeps its height
/// and only its chamber pressure changes (the leak).
pub(crate) fn quiet_step(m: &PinModel, open: bool, s: PinState, h: f64) -> PinState {
    let PinState { p1, y, v } = s;
    let d = m.derivatives(p1, y, v, &no_flow(open, 0.0));
    let c1 = if open { m.c1_open } else { m.c1_sealed };
    // Top chamber: p2 = ret + q|q|/k², q = a2·v + L·(p1 − ret); leak = L·(p1 − p2).
    let on_stop = d.dy == 0.0;
    let v_free = if on_stop { 0.0 } else { v };
    let q = m.a2 * v_free + m.leakage * (p1 - m.ret);
    let dp2_dq = 2.0 * q.abs() / (m.k_top * m.k_top);
    let (dp2_dp1, dp2_dv) = (dp2_dq * m.leakage, dp2_dq * m.a2);
    let dleak_dp1 = m.leakage * (1.0 - dp2_dp1);
    let j_pp = -dleak_dp1 / c1;
    if on_stop && d.dv == 0.0 {
        // On a stop that carries the pin: only the pressure moves.
        let p1n = p1 + h * d.dp1 / (1.0 - h * j_pp);
        return PinState { p1: p1n, y, v: 0.0 }.settled(m);
    }
    let dleak_dv = -m.leakage * dp2_dv;
    let sech2 = {
        let t = fast_tanh(v / m.smoothing_speed);
        1.0 - t * t
    };
    // Rows (dp1, dy, dv), columns (p1, y, v); the free pin's force does not depend on y.
    let j_pv = (-m.a1 - dleak_dv) / c1;
    let j_vp = (m.a1 - m.a2 * dp2_dp1) / m.mass;
    let j_vv = (-m.a2 * dp2_dv - m.viscous - m.coulomb / m.smoothing_speed * sech2) / m.mass;
    // (I − hJ)·δ = h·f with J = [[j_pp, 0, j_pv], [0, 0, 1], [j_vp, 0, j_vv]]: the y row
    // decouples (δy = h·(dy + δv)), leaving a 2×2 system in (δp1, δv).
    let (a, b) = (1.0 - h * j_pp, -h * j_pv);
    let (c, e) = (-h * j_vp, 1.0 - h * j_vv);
    let (r1, r2) = (h * d.dp1, h * d.dv);
    let det = a * e - b * c;
    let dp = (r1 * e - b * r2) / det;
    let dv = (a * r2 - c * r1) / det;
    PinState {
        p1: p1 + dp,
        y: y + h * (d.dy + dv),
        v: v + dv,
    }
    .settled(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clay_core::params::DeviceFile;

    /// The 5×5 device file's nominal pin.
    fn nominal() -> PinModel {
        PinModel::nominal(&DeviceFile::gt_5x5())
    }

    /// The nominal pin, and a state of it at rest at height `y` m on the pressure that holds it.
    fn nominal_at_rest(y: f64) -> (PinModel, PinState) {
        let m = nominal();
        let rest = PinState {
            p1: m.rest_pressure(),
            y,
            v: 0.0,
        };
        (m, rest)
    }

    /// The sealed pin's equations stepped with RK4 at 5 µs: the reference for the quiet step.
    fn reference(m: &PinModel, mut s: PinState, seconds: f64) -> PinState {
        let h = 5e-6;
        for k in 0..(seconds / h).round() as usize {
            s = rk4_no_flow(m, false, s, k as f64 * h, h, |_, _, _| 0.0);
        }
        s
    }

    #[test]
    fn the_quiet_step_follows_a_creeping_pin_within_a_nanometre_per_second() {
        let m = nominal();
        // Mid-stroke, at rest, the chamber a little off the pressure that holds it: the pin
        // settles on its friction and then creeps with the leak.
        for offset in [0.0, 500.0, -500.0] {
            let start = PinState {
                p1: m.rest_pressure() + offset,
                y: 0.02,
                v: 0.0,
            };
            let mut quiet = start;
            for _ in 0..1000 {
                quiet = quiet_step(&m, false, quiet, 1e-3);
            }
            let exact = reference(&m, start, 1.0);
            assert!(
                (quiet.y - exact.y).abs() < 1e-9,
                "offset {offset}: {quiet:?} vs {exact:?}"
            );
            assert!(
                (quiet.p1 - exact.p1).abs() < 5.0,
                "offset {offset}: {quiet:?} vs {exact:?}"
            );
            assert!(quiet.v.abs() < 1e-4);
        }
    }

    #[test]
    fn dormand_prince_follows_a_pin_sealed_while_moving_within_ten_nanometres() {
        let m = nominal();
        // Sealed at 100 mm/s up and down, open at 50 mm/s, and at rest off balance: a second
        // in ticks of 1 ms, against RK4 at 5 µs.
        let rest = m.rest_pressure();
        for (open, v, offset) in [
            (false, 0.1, 0.0),
            (false, -0.1, 0.0),
            (true, 0.05, 0.0),
            (false, 0.0, 3e3),
        ] {
            let start = PinState {
                p1: rest + offset,
                y: 0.02,
                v,
            };
            let (mut s, mut h, mut worst) = (start, 2.5e-4, 0.0_f64);
            let mut exact = start;
            let (mut fixed, mut worst_fixed) = (start, 0.0_f64);
            for tick in 0..1000 {
                s = dopri_no_flow(&m, open, s, 1e-3, &mut h, 64, 20);
                for k in 0..200 {
                    let t = tick as f64 * 1e-3 + k as f64 * 5e-6;
                    exact = rk4_no_flow(&m, open, exact, t, 5e-6, |_, _, _| 0.0);
                }
                for k in 0..20 {
                    let t = tick as f64 * 1e-3 + k as f64 * 5e-5;
                    fixed = rk4_no_flow(&m, open, fixed, t, 5e-5, |_, _, _| 0.0);
                }
                worst = worst.max((s.y - exact.y).abs());
                worst_fixed = worst_fixed.max((fixed.y - exact.y).abs());
                assert!(s.p1.is_finite() && s.y.is_finite() && s.v.is_finite(), "{s:?}");
            }
            // Measured: under 5 nm sealed while moving (the cavitation floor and the friction's
            // stiff knee are not smooth), 0.03 nm otherwise; the fixed sub-steps 0.4 nm.
            assert!(
                worst < 1e-8,
                "open {open}, v {v}, offset {offset}: {worst:e} m (fixed sub-steps {worst_fixed:e} m)"
            );
            assert!(h > 0.0 && h.is_finite());
        }
    }

    #[test]
    fn dormand_prince_ends_every_tick_on_bad_states_and_steps() {
        let (m, rest) = nominal_at_rest(0.02);
        // A NaN state is carried, not looped on; a NaN, zero or huge proposed step is mended.
        let nan = PinState { v: f64::NAN, ..rest };
        let mut h = 2.5e-4;
        let out = dopri_no_flow(&m, false, nan, 1e-3, &mut h, 64, 20);
        assert!(out.v.is_nan() || out.y.is_nan() || out.p1.is_nan());
        assert!(h.is_finite() && h > 0.0 && h <= 1e-3, "{h}");
        for bad in [f64::NAN, 0.0, -1.0, 1e9] {
            let mut h = bad;
            let moving = PinState { v: 0.1, ..rest };
            let out = dopri_no_flow(&m, false, moving, 1e-3, &mut h, 64, 20);
            assert!(
                out.y.is_finite() && out.v.is_finite() && out.p1.is_finite(),
                "{bad}: {out:?}"
            );
            assert!((1e-9..=1e-3).contains(&h), "{bad}: {h}");
        }
        // Two attempts are not enough for a pin sealed at 100 mm/s: the rest of the tick goes
        // on RK4 sub-steps, as close as a full integration.
        let moving = PinState { v: 0.1, ..rest };
        let (mut h_short, mut h_full) = (1e-3, 2.5e-4);
        let short = dopri_no_flow(&m, false, moving, 1e-3, &mut h_short, 2, 20);
        let full = dopri_no_flow(&m, false, moving, 1e-3, &mut h_full, 64, 20);
        assert!((short.y - full.y).abs() < 1e-8, "{short:?} vs {full:?}");
    }

    #[test]
    fn a_pin_on_its_bottom_stop_stays_there_and_its_chamber_leaks() {
        let (m, start) = nominal_at_rest(0.0);
        let mut s = start;
        for _ in 0..10_000 {
            s = quiet_step(&m, false, s, 1e-3);
            assert!(s.p1.is_finite() && s.y == 0.0 && s.v == 0.0, "{s:?}");
        }
        let exact = reference(&m, start, 10.0);
        assert!(s.p1 < start.p1, "the leak lowers the chamber");
        assert!(
            (s.p1 - exact.p1).abs() < 1e-3 * (start.p1 - exact.p1).abs().max(1.0),
            "{s:?} vs {exact:?}"
        );
    }

    #[test]
    fn a_moving_or_pushed_pin_is_not_quiet() {
        let (m, rest) = nominal_at_rest(0.02);
        assert!(is_quiet(&m, false, rest, 1e-4, 1e-3));
        assert!(!is_quiet(&m, false, PinState { v: 2e-4, ..rest }, 1e-4, 1e-3));
        assert!(!is_quiet(
            &m,
            false,
            PinState {
                p1: rest.p1 + 5e3,
                ..rest
            },
            1e-4,
            1e-3
        ));
    }
}
