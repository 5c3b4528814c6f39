//! Extended Kalman filter on the nonlinear pin model.

use super::ForceObserver;
use crate::cell::feedforward::DutyLine;
use crate::params::DeviceFile;
use crate::physics::{fast_tanh, orifice, orifice_and_slope, PinModel};

/// The filter's Coulomb friction is smoothed over 5 mm/s (the twin's is sharper): the
/// reciprocal of that speed, s/m.
const INV_SMOOTHING_S_PER_M: f64 = 1.0 / 5e-3;

/// The reduced pin model of [`NonlinearKalman`]: the nominal pin's [`PinModel`] (the same
/// parameters the twin integrates), the supply pressure it assumes, and the sensor's variance.
#[derive(Debug, Clone, PartialEq)]
pub struct EkfModel {
    /// The nominal pin.
    pub pin: PinModel,
    /// Supply-line pressure the filter assumes until the line's is measured, Pa gauge.
    pub supply: f64,
    /// Supply pressure at which the pins' duty lines were identified, Pa gauge: the valve
    /// openings are read from the lines at it.
    pub line_supply: f64,
    /// Measurement variance of the height sensor (noise + quantisation), m².
    pub measurement_variance: f64,
    /// The row valve's mean opening at duties `0, 1/N, … 1` ([`PinModel::mean_opening`]) for a
    /// calibrated pin, whose valve timing was measured: the opening is then read from the
    /// valve itself, not from the pin's straight duty line (which misses the slow toe just past
    /// the dead band where a pressed pin's valve works). `None`: from the duty line.
    pub valve_openings: Option<[f64; VALVE_TABLE_POINTS]>,
}

/// Points of [`EkfModel::valve_openings`] (duty steps of 1/32).
pub const VALVE_TABLE_POINTS: usize = 33;

impl EkfModel {
    /// The nominal pin of a device file at the file's supply pressure.
    pub fn from_file(file: &DeviceFile) -> Self {
        Self::with_pin(file, PinModel::nominal(file))
    }

    /// The controllers' model of each of a device's first `pins` pins
    /// ([`PinModel::calibrated`]: the unit's calibration where it has one, with the valve's
    /// measured timing behind its openings).
    pub fn per_pin(file: &DeviceFile, pins: usize) -> Vec<Self> {
        let calibrated = file.calibration.is_some();
        (0..pins)
            .map(|i| {
                let mut model = Self::with_pin(file, PinModel::calibrated(file, i));
                if calibrated {
                    let pin = &model.pin;
                    let n = (VALVE_TABLE_POINTS - 1) as f64;
                    model.valve_openings = Some(std::array::from_fn(|k| pin.mean_opening(k as f64 / n)));
                }
                model
            })
            .collect()
    }

    fn with_pin(file: &DeviceFile, pin: PinModel) -> Self {
        Self {
            pin,
            supply: file.supply.supply_pressure_pa,
            line_supply: file.supply.supply_pressure_pa,
            measurement_variance: file.sensor.noise_std_m.powi(2) + file.sensor.resolution_m.powi(2) / 12.0,
            valve_openings: None,
        }
    }

    /// Average valve opening (fraction of the orifice) at duty `u`: from the valve's measured
    /// timing where the pin is calibrated ([`EkfModel::valve_openings`]), else the opening that
    /// gives `u` its steady free speed on the pin's duty line (the valve's PWM, delays and dead
    /// band in one number).
    fn opening(&self, u: f64, line: &DutyLine) -> f64 {
        if let Some(table) = &self.valve_openings {
            let x = u.abs().min(1.0) * (VALVE_TABLE_POINTS - 1) as f64;
            let k = (x as usize).min(VALVE_TABLE_POINTS - 2);
            let f = x - k as f64;
            return table[k] + f * (table[k + 1] - table[k]);
        }
        let m = &self.pin;
        let v = line.velocity(u);
        if v == 0.0 {
            return 0.0;
        }
        let q = m.a1 * v.abs();
        let rest = m.ret * m.a2 + m.mass * m.gravity;
        if v > 0.0 {
            let p1 = (rest + m.coulomb + m.viscous * v) / m.a1;
            q / (m.k_supply * orifice(self.line_supply - p1, m.laminar).max(1e-3))
        } else {
            let p1 = (rest - m.coulomb - m.viscous * v.abs()) / m.a1;
            q / (m.k_sink * orifice(p1 - m.sink, m.laminar).max(1e-3))
        }
    }

    /// Derivatives of `[y, v, p1, F]` under valve opening `a` in direction `dir`, with the
    /// chamber's capacitance `c1` (adapter open or sealed). Reduced from the twin's equations:
    /// the top chamber at the return pressure, leakage to it, Coulomb friction smoothed over
    /// 5 mm/s (the filter steps at 0.2 ms, not the twin's 50 µs).
    /// Also returns what [`EkfModel::jacobian`] needs of `s` again ([`AtState`]).
    fn derivatives_and_local(&self, s: &[f64; 4], a: f64, dir: f64, c1: f64, supply: f64) -> ([f64; 4], AtState) {
        let m = &self.pin;
        let [y, v, p1, f] = *s;
        let resting = (y <= 0.0 && v <= 0.0) || (y >= m.stroke && v >= 0.0);
        let v_free = if resting { 0.0 } else { v };
        // The flow and its slope share the orifice's root; a shut valve has no slope.
        let (q, flow_slope) = match (dir >= 0.0, a == 0.0) {
            (true, true) => (m.k_supply * a * orifice(supply - p1, m.laminar), 0.0),
            (false, true) => (-m.k_sink * a * orifice(p1 - m.sink, m.laminar), 0.0),
            (true, false) => {
                let (flow, slope) = orifice_and_slope(supply - p1, m.laminar);
                (m.k_supply * a * flow, -m.k_supply * a * slope)
            }
            (false, false) => {
                let (flow, slope) = orifice_and_slope(p1 - m.sink, m.laminar);
                (-m.k_sink * a * flow, -m.k_sink * a * slope)
            }
        };
        let dp1 = (q - m.a1 * v_free - m.leakage * (p1 - m.ret)) * m.inv_c1(c1);
        let friction = fast_tanh(v_free * INV_SMOOTHING_S_PER_M);
        let force = p1 * m.a1 - m.ret * m.a2 - m.viscous * v_free - m.coulomb * friction - m.mass * m.gravity - f;
        let mut dv = force * m.inv_mass;
        if (y <= 0.0 && v <= 0.0 && dv < 0.0) || (y >= m.stroke && v >= 0.0 && dv > 0.0) {
            dv = 0.0;
        }
        ([v_free, dv, dp1, 0.0], AtState { friction, flow_slope })
    }

    /// The Jacobian of [`EkfModel::derivatives_and_local`] with respect to `[y, v, p1, F]`
    /// (rows: the derivatives, columns: the states), on the same branch (resting on a stop or
    /// free); `d` and `at` are the derivatives at `s` and what they left for it, already
    /// computed by the caller ([`EkfModel::derivatives_and_local`]), `c1` the chamber's
    /// capacitance they were taken with.
    fn jacobian(&self, s: &[f64; 4], d: &[f64; 4], at: AtState, c1: f64) -> [[f64; 4]; 4] {
        let m = &self.pin;
        let [y, v, _, _] = *s;
        let resting = (y <= 0.0 && v <= 0.0) || (y >= m.stroke && v >= 0.0);
        let (dq_dp1, friction) = (at.flow_slope, at.friction);
        // Multiplied by the reciprocals: this runs twice a sub-step for every pin awake.
        let (inv_c1, inv_mass) = (m.inv_c1(c1), m.inv_mass);
        let mut j = [[0.0; 4]; 4];
        j[2][2] = (dq_dp1 - m.leakage) * inv_c1;
        j[1][2] = m.a1 * inv_mass;
        j[1][3] = -inv_mass;
        if !resting {
            // Off a stop the friction's argument is `v` itself.
            let t = friction;
            j[0][1] = 1.0;
            j[2][1] = -m.a1 * inv_c1;
            j[1][1] = (-m.viscous - m.coulomb * INV_SMOOTHING_S_PER_M * (1.0 - t * t)) * inv_mass;
        }
        // Pushed into a stop, the stop carries the pin: its acceleration stays 0.
        if d[1] == 0.0 && ((y <= 0.0 && v <= 0.0) || (y >= m.stroke && v >= 0.0)) {
            j[1] = [0.0; 4];
        }
        j
    }
}

/// What the derivatives at a state leave for its Jacobian.
#[derive(Debug, Clone, Copy)]
struct AtState {
    /// The smoothed friction's `tanh(v/5 mm/s)` (0 on a stop).
    friction: f64,
    /// The valve's flow's slope in `p1`, m³/(s·Pa) (0 with the valve shut).
    flow_slope: f64,
}

/// A 4×4 matrix of the propagation, rows and columns in the state's order `[y, v, p1, F]`.
type Mat4 = [[f64; 4]; 4];

// The propagation's products skip the entries the model makes zero whatever the state, and
// so cost a third of dense ones. Nothing the model computes depends on the height (the
// friction's argument is the speed, the stops are branches) and the force is a random walk:
// every Jacobian has column 0 and row 3 zero, and `y` depends only on `v` (row 0 is
// `[0, j01, 0, 0]`) and `p1` not on `F` (`j23 = 0`). A sub-step's tangent `I + h·J(mid)·D`
// and their products then have rows 1–3 zero in column 0 and row 3 the identity's (row 0 is
// full: a clamp at a stop zeroes it). Each product sums the entries it keeps in the dense
// product's order, so it is the dense product bit for bit (but for the sign of a zero sum).

/// `D = I + h·J` of a Jacobian `J` ([`EkfModel::jacobian`]).
fn identity_plus(j: &Mat4, h: f64) -> Mat4 {
    let mut d = *j;
    for row in &mut d[..3] {
        for x in &mut row[1..] {
            *x *= h;
        }
    }
    for (k, row) in d.iter_mut().enumerate() {
        row[k] += 1.0;
    }
    d
}

/// `J·D` of a Jacobian `J` and a `D = I + (h/2)·J'` of another.
fn jacobian_times(j: &Mat4, d: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for c in 1..3 {
        out[0][c] = j[0][1] * d[1][c];
        out[1][c] = j[1][1] * d[1][c] + j[1][2] * d[2][c];
        out[2][c] = j[2][1] * d[1][c] + j[2][2] * d[2][c];
    }
    out[0][3] = j[0][1] * d[1][3];
    out[1][3] = j[1][1] * d[1][3] + j[1][3] * d[3][3];
    out[2][3] = j[2][1] * d[1][3];
    out
}

/// `a·b` of two tangents (rows 1–3 zero in column 0, row 3 the identity's).
fn tangent_times(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    out[0][0] = a[0][0] * b[0][0];
    for c in 1..3 {
        out[0][c] = a[0][0] * b[0][c] + a[0][1] * b[1][c] + a[0][2] * b[2][c];
        for r in 1..3 {
            out[r][c] = a[r][1] * b[1][c] + a[r][2] * b[2][c];
        }
    }
    out[0][3] = a[0][0] * b[0][3] + a[0][1] * b[1][3] + a[0][2] * b[2][3] + a[0][3] * b[3][3];
    for r in 1..3 {
        out[r][3] = a[r][1] * b[1][3] + a[r][2] * b[2][3] + a[r][3] * b[3][3];
    }
    out[3][3] = 1.0;
    out
}

/// `F·P·Fᵀ` of a tangent `F` and a symmetric `P`: the upper triangle, mirrored.
fn congruence(f: &Mat4, p: &Mat4) -> Mat4 {
    let mut fp = [[0.0; 4]; 4];
    for c in 0..4 {
        fp[0][c] = f[0][0] * p[0][c] + f[0][1] * p[1][c] + f[0][2] * p[2][c] + f[0][3] * p[3][c];
        for r in 1..3 {
            fp[r][c] = f[r][1] * p[1][c] + f[r][2] * p[2][c] + f[r][3] * p[3][c];
        }
        fp[3][c] = p[3][c];
    }
    let mut out = [[0.0; 4]; 4];
    out[0][0] = fp[0][0] * f[0][0] + fp[0][1] * f[0][1] + fp[0][2] * f[0][2] + fp[0][3] * f[0][3];
    for r in 0..4 {
        for c in r.max(1)..3 {
            out[r][c] = fp[r][1] * f[c][1] + fp[r][2] * f[c][2] + fp[r][3] * f[c][3];
            out[c][r] = out[r][c];
        }
        out[r][3] = fp[r][3];
        out[3][r] = out[r][3];
    }
    out
}

/// What a dormant pin's tick reads and writes, kept apart from its filter: 24 bytes a pin in
/// one array, so that a large array at rest streams those (under half a cache line a pin), not
/// a line of every pin's filter.
#[derive(Debug, Clone, Copy, Default)]
struct SealWatch {
    /// Sealed: the measured height averaged over the last ticks (m), and that height when the
    /// calm began.
    sealed_mean: f64,
    anchor: f64,
    /// Whether the pin's adapter was open on the last tick.
    was_connected: bool,
}

/// One pin's filter: its state `[y, v, p1, F]` and covariance, and what its sealing and its
/// dormancy keep (besides its [`SealWatch`]).
#[derive(Debug, Clone, Copy, Default)]
struct PinFilter {
    /// Sealed settled (seen open, at rest and without a force) while nothing was touched, and
    /// neither touched, nor moving or pushed, nor asleep since.
    sealed_settled: bool,
    /// Whether the filter has run with the adapter open since its last reset.
    seen_open: bool,
    /// Woken from dormancy by its averaged height's move, and neither moving nor pushed since.
    woke_calm: bool,
    /// How many ticks the calm has lasted (see [`PinFilter::calm_needed`]).
    calm_ticks: u32,
    /// Sealed: the force estimate averaged as the height is (N), and that force when the calm
    /// began.
    force_mean: f64,
    calm_force: f64,
    /// The pressure the membrane side trapped when the adapter sealed, Pa.
    trapped: f64,
    s: [f64; 4],
    p: [[f64; 4]; 4],
}

impl PinFilter {
    /// The calm, in ticks, after which the sealed filter sleeps: [`SETTLED_SEAL_CALM_TICKS`]
    /// for a pin sealed settled, or woken by its average's move and calm since, else
    /// [`DORMANT_AFTER_TICKS`].
    fn calm_needed(&self) -> u32 {
        if self.sealed_settled || self.woke_calm {
            SETTLED_SEAL_CALM_TICKS
        } else {
            DORMANT_AFTER_TICKS
        }
    }
}

/// What every pin's update shares in a tick: the chamber's compliances (adapter open and
/// sealed, m³/Pa), the pressure that holds a pin (Pa), the periods the prediction spans, the
/// variances a freshly sealed pin restarts with, and whether the array is touched (see
/// [`TOUCH_LATCH_TICKS`]).
struct TickConstants {
    c_open: f64,
    c_sealed: f64,
    rest: f64,
    periods: f64,
    at_rest_variances: [f64; 4],
    touched: bool,
}

impl PinFilter {
    /// Restart at `state` with independent errors of `variances`.
    fn restart_with(&mut self, state: [f64; 4], variances: [f64; 4]) {
        self.s = state;
        self.p = [[0.0; 4]; 4];
        for (j, var) in variances.into_iter().enumerate() {
            self.p[j][j] = var;
        }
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
    /// Each pin's model (one per pin: a calibrated unit's pins differ).
    models: Vec<EkfModel>,
    /// The model whose chamber (compliances, resting pressure, friction band, sensor variance)
    /// every pin's update takes: the first pin's, or the device's first when this filter runs
    /// one block of a larger array (`None` with no pin).
    chamber: Option<EkfModel>,
    /// The supply line's pressure every pin's valve sees, Pa gauge: the measured one where
    /// known, else the models'.
    supply: f64,
    lines: Vec<DutyLine>,
    dt: f64,
    /// Time the next prediction spans, s: `dt` unless the sensors' clock says otherwise.
    elapsed: f64,
    substeps: u32,
    q: [f64; 4],
    filters: Vec<PinFilter>,
    watches: Vec<SealWatch>,
    force: Vec<f64>,
    valid: Vec<bool>,
    /// Whether each pin's filter is dormant (see [`DORMANT_AFTER_TICKS`]).
    dormant: Vec<bool>,
    /// Whether settled sealed pins may go dormant (on by default).
    may_sleep: bool,
    /// Whether any pin of the array was touched within the last [`TOUCH_LATCH_TICKS`] ticks:
    /// then every sealed pin calms fully (the hot area and the haptic stage read sealed pins'
    /// estimates, and a hand just lifted may have left a push under its release threshold).
    touched: bool,
    /// Ticks since the last tick on which a pin was touched.
    untouched_ticks: u32,
    /// Which pins were in the hot area on the last tick.
    hot: Vec<bool>,
}

/// A sealed pin whose filter has been calm this many ticks (velocity estimate under
/// [`DORMANT_SPEED_M_PER_S`], averaged force estimate within [`CALM_FORCE_N`] and averaged
/// height within half [`WAKE_M`] of where the calm began)
/// leaves its filter dormant: state and covariance are kept as they are, and only the averaged
/// height is watched. A sealed, untouched pin's filter does nothing but follow sensor noise, and
/// on a large array that is most pins; the filter wakes, from where it stopped, as soon as the
/// average moves [`WAKE_M`] from where it was when the filter went dormant (a push of ≈25 mN
/// on the sealed compliance, or the leak's creep after some 15 s).
pub const DORMANT_AFTER_TICKS: u32 = 500;

/// The calm, in ticks, after which the filter of a pin sealed settled and untouched (seen at
/// rest and without a force while open), or woken from dormancy by its averaged height's move
/// and neither moving nor pushed since (the leak's creep, touch or not), sleeps: the averaged
/// height's time constant.
pub const SETTLED_SEAL_CALM_TICKS: u32 = 128;

/// Ticks after the last touched tick during which the array still counts as touched.
pub const TOUCH_LATCH_TICKS: u32 = DORMANT_AFTER_TICKS;

/// An open pin counts as at rest when sealed under this velocity estimate, m/s: the open
/// filter's estimate wanders by ≈1 mm/s on the sensor's noise alone. A pin still moving
/// moves its averaged height, which keeps it from calming, or wakes it.
const SETTLED_SEAL_SPEED_M_PER_S: f64 = 5e-3;

/// How far the averaged measurement of a dormant pin may move, m. The average's noise is
/// ≈0.008 mm (the sensor's 0.12 mm with quantisation, over ≈128 ticks), so the move has
/// σ ≈ 0.011 mm: noise alone wakes a dormant pin about once in four hours (4.4σ once per
/// ≈0.13 s window), its creep every ≈15 s.
pub const WAKE_M: f64 = 0.05e-3;

/// Weight of each new reading in a sealed pin's averaged height (≈128 ticks).
const SEALED_MEAN_WEIGHT: f64 = 1.0 / 128.0;

/// A filter sleeps only on an estimate under this, N: one that explains the leak's creep of a
/// pin that leaks more than the model's as a growing push keeps filtering (a frozen estimate
/// that large would stand for a touch).
const DORMANT_FORCE_N: f64 = 0.1;

/// A filter is calm only while its velocity estimate is under this, m/s.
const DORMANT_SPEED_M_PER_S: f64 = 1e-3;

/// ... and its force estimate, averaged like the height, stays within this of where the calm
/// began, N (the estimate itself follows the sensor's noise by ≈10 mN; a slow press, or the
/// estimate still converging after one, moves the average further within the calm time).
const CALM_FORCE_N: f64 = 0.01;

/// A pin measured within this of an end stop rests on it, m (two sensor counts).
const END_STOP_BAND_M: f64 = 0.5e-3;

/// Prior variance of the force state at a (re)start, N².
const FORCE_PRIOR_VARIANCE: f64 = 1.0;

/// Standard deviation of the force prior when a settled pin is sealed, N (its friction band).
const SEALED_FORCE_PRIOR_N: f64 = 0.05;

/// Standard deviation of the force prior when a pin is sealed under a push, N: the push
/// estimated while it was driven, within the flow model's error.
const SEALED_PUSH_PRIOR_N: f64 = 0.15;

/// Smallest estimate carried through a seal as a push, N: the hot area's touch threshold, well
/// over what a pin sealed at rest, with nothing on it, reads.
const SEALED_PUSH_MIN_N: f64 = 0.25;

/// Largest push a touched pin's estimate is carried through a seal with, N (a finger's).
const MAX_SEALED_PUSH_N: f64 = 3.0;

/// Process noise per step of the force on a sealed pin, N.
const SEALED_FORCE_NOISE_N: f64 = 0.002;

/// Process noise per step of the chamber pressure while no oil flows in, Pa: what the leak's
/// uncertainty (±30 % of ≈2e-11 m³/s into the sealed compliance) adds in a tick.
const CLOSED_PRESSURE_NOISE_PA: f64 = 50.0;

/// Longest prediction the filter takes in one update, in loop periods (a wall-clock loop
/// catches up at most three; a longer gap is a jump of the clock, predicted as this).
const MAX_ELAPSED_PERIODS: f64 = 5.0;

/// Process noise per step of [`NonlinearKalman`]: height (m), velocity (m/s), pressure (Pa),
/// force (N).
pub const EKF_PROCESS_NOISE: [f64; 4] = [1e-6, 2e-3, 300.0, 0.02];

impl NonlinearKalman {
    /// For pins with the given duty lines, each on the same model, stepping every `dt` s.
    pub fn new(model: EkfModel, lines: Vec<DutyLine>, dt: f64) -> Self {
        let models = vec![model; lines.len()];
        Self::per_pin(models, lines, dt)
    }

    /// For pins each with its own model and duty line (equal lengths), stepping every `dt` s.
    /// Every pin's valve sees one supply pressure: the first model's until one is measured
    /// ([`ForceObserver::set_supply_pressure`]).
    pub fn per_pin(models: Vec<EkfModel>, lines: Vec<DutyLine>, dt: f64) -> Self {
        assert_eq!(models.len(), lines.len(), "one model per duty line");
        let pins = lines.len();
        let q = EKF_PROCESS_NOISE.map(|x| x * x);
        let chamber = models.first().cloned();
        let supply = models.first().map_or(0.0, |m| m.supply);
        Self {
            supply,
            chamber,
            models,
            lines,
            dt,
            elapsed: dt,
            touched: false,
            untouched_ticks: u32::MAX,
            hot: vec![false; pins],
            substeps: 5,
            q,
            filters: vec![PinFilter::default(); pins],
            watches: vec![
                SealWatch {
                    was_connected: true,
                    ..SealWatch::default()
                };
                pins
            ],
            force: vec![0.0; pins],
            valid: vec![true; pins],
            dormant: vec![false; pins],
            may_sleep: true,
        }
    }

    /// The same filter with the chamber of `model` on every pin (a block of an array takes the
    /// array's first pin's, so that the blocks compute what one filter over the array would).
    pub fn with_chamber_of(mut self, model: &EkfModel) -> Self {
        self.supply = model.supply;
        self.chamber = Some(model.clone());
        self
    }

    /// The same filter with dormancy on (the default) or off (every pin filtered every tick:
    /// the reference dormancy is tested against).
    pub fn with_dormancy(mut self, on: bool) -> Self {
        self.may_sleep = on;
        self
    }

    /// Whether each pin's filter is dormant now (sealed, settled, untouched).
    pub fn dormant(&self) -> &[bool] {
        &self.dormant
    }

    /// Restart pin `i`'s filter at rest at height `h` with chamber pressure `p1`, force 0.
    fn restart(&mut self, i: usize, h: f64, p1: f64) {
        let variances = [self.models[i].measurement_variance, 1e-4, 1e8, FORCE_PRIOR_VARIANCE];
        self.filters[i].restart_with([h, 0.0, p1, 0.0], variances);
    }

    /// One tick of the model from state `s` (RK2 sub-steps), and the Jacobian of that tick's
    /// map: the sub-steps' tangents chained, `∂x₁/∂x₀ = Π (I + h·J(mid)·(I + h/2·J(x)))`,
    /// exact for the discrete map (a height clamped at a stop has no sensitivity).
    ///
    /// A pin taking no flow has no orifice law to resolve: its stiffest mode is the smoothed
    /// friction (≈700 s⁻¹ at the filter's 5 mm/s smoothing), inside RK2's stability at 1 ms,
    /// and its hydraulic mode (≈30 Hz sealed, slower with the membrane's compliance) is
    /// resolved. A sealed pin, at rest but for a push, takes one sub-step; an open pin with its
    /// valve closed, which a hand may be moulding, two (the friction mode's decay per step is
    /// then within 1 % of the exact one, 10 % with one step: one step changed what shaping
    /// keeps of a press); a pin taking flow, the five its orifice law needs. A prediction over
    /// several periods takes as many times the sub-steps of a pin taking no flow.
    fn propagate(&self, model: &EkfModel, s: &[f64; 4], a: f64, dir: f64, c1: f64) -> ([f64; 4], [[f64; 4]; 4]) {
        // Per period predicted (a wall-clock loop may hand samples up to five periods apart).
        let periods = (self.elapsed / self.dt).ceil().max(1.0) as u32;
        let substeps = match (a == 0.0, c1 == model.pin.c1_sealed) {
            (true, true) => periods,
            (true, false) => 2 * periods,
            _ => self.substeps,
        };
        let h = self.elapsed / substeps as f64;
        let mut x = *s;
        let mut tangent = [[0.0; 4]; 4];
        for n in 0..substeps {
            let supply = self.supply;
            let (k1, at1) = model.derivatives_and_local(&x, a, dir, c1, supply);
            let mid = [0, 1, 2, 3].map(|j| x[j] + 0.5 * h * k1[j]);
            let (k2, at2) = model.derivatives_and_local(&mid, a, dir, c1, supply);
            // d(mid)/dx = I + h/2·J(x); d(next)/dx = I + h·J(mid)·d(mid)/dx.
            let dmid = identity_plus(&model.jacobian(&x, &k1, at1, c1), 0.5 * h);
            let mut step = identity_plus(&jacobian_times(&model.jacobian(&mid, &k2, at2, c1), &dmid), h);
            x = [0, 1, 2, 3].map(|j| x[j] + h * k2[j]);
            let clamped = x[0].clamp(0.0, model.pin.stroke);
            if clamped != x[0] {
                step[0] = [0.0; 4];
            }
            x[0] = clamped;
            tangent = if n == 0 { step } else { tangent_times(&step, &tangent) };
        }
        (x, tangent)
    }

    /// One tick of pin `i`'s filter `pin`: its outputs (force estimate, whether it is valid,
    /// whether the filter is dormant) from its reading (height, applied duty, adapter open).
    fn update_pin(
        &self,
        i: usize,
        (pin, watch): (&mut PinFilter, &mut SealWatch),
        (force, valid, dormant): (&mut f64, &mut bool, &mut bool),
        (height, duty, connected): (f64, f64, bool),
        tick: &TickConstants,
    ) {
        let TickConstants {
            c_open,
            c_sealed,
            rest,
            periods,
            ..
        } = *tick;
        // Not read before a dormant pin returns: on a large array at rest most pins do, and
        // their models would cost a cache miss each.
        let model = &self.models[i];
        let sealed = !connected;
        if sealed == watch.was_connected {
            if sealed {
                // This pin's friction band: the chamber's pressure at rest is known within it.
                let band = model.pin.coulomb / model.pin.a1;
                let mut at_rest_variances = tick.at_rest_variances;
                at_rest_variances[2] = band * band;
                // Seen open, at rest and without a force, nothing touched: the pin is sealed
                // settled and untouched (as the surface level seals a refreshed pin).
                let settled = !tick.touched
                    && pin.seen_open
                    && pin.s[1].abs() < SETTLED_SEAL_SPEED_M_PER_S
                    && pin.s[3].abs() < DORMANT_FORCE_N;
                let filtered_height = pin.s[0];
                // Whatever the flow model's error while the pin was driven left in the state
                // is dropped: restart at rest, the chamber at the pressure that holds the pin
                // (within its friction band), no force. From here a push shows as a sink into
                // the sealed compliance (A1²/C1 ≈ 480 N/m: 2 mm, 8 sensor counts per newton).
                // But a push already on a touched pin (one in the hot area) as it seals (a finger
                // rendered by the haptic level when its focus moves to another column) makes no
                // such sink: it is kept, the chamber at the pressure that balances it, with a
                // wider prior, or the estimate would read none for as long as the finger stays.
                // (On a pin not touched, the estimate at the seal is the flow model's
                // transient, not a push.)
                let push = if self.hot[i] && pin.s[3] > SEALED_PUSH_MIN_N {
                    pin.s[3].min(MAX_SEALED_PUSH_N)
                } else {
                    0.0
                };
                if push > 0.0 {
                    at_rest_variances[3] = SEALED_PUSH_PRIOR_N * SEALED_PUSH_PRIOR_N;
                }
                pin.restart_with([height, 0.0, rest + push / model.pin.a1, push], at_rest_variances);
                // The membrane side traps the chamber's pressure as the adapter seals.
                pin.trapped = pin.s[2];
                // A restarted filter knows no force but its prior of none, so on a pin sealed
                // settled and untouched it can only follow the sensor's noise until the pin
                // sinks: it sleeps once the averaged height has had its own time constant to
                // settle (started from the filter's height, not one noisy reading), not after
                // the full calm a pin sealed moving or pushed needs.
                pin.sealed_settled = settled;
                pin.woke_calm = false;
                pin.calm_ticks = 0;
                let watched = if settled { filtered_height } else { height };
                pin.calm_force = push;
                pin.force_mean = push;
                watch.sealed_mean = watched;
                watch.anchor = watched;
            } else {
                // Opening mixes the two volumes again, conserving oil (as the twin does).
                pin.s[2] = (c_sealed * pin.s[2] + (c_open - c_sealed) * pin.trapped) / c_open;
            }
            watch.was_connected = !sealed;
            *dormant = false;
        }
        if sealed {
            watch.sealed_mean += SEALED_MEAN_WEIGHT * (height - watch.sealed_mean);
            if *dormant {
                // Asleep, the filter itself is not read (its flags stand: sealed, not settled).
                if (watch.sealed_mean - watch.anchor).abs() < WAKE_M {
                    return;
                }
                *dormant = false;
                // Most wakes are the leak's creep (every ≈15 s): a filter that finds no motion
                // and no force sleeps again after the average's own time, touch or not (a pin
                // sealed moving or pushed needs the full calm, which a push restarts).
                pin.woke_calm = true;
                pin.calm_ticks = 0;
                pin.calm_force = pin.force_mean;
                watch.anchor = watch.sealed_mean;
            }
        }
        pin.seen_open |= !sealed;
        // A touch anywhere: the full calm from here on.
        pin.sealed_settled &= !(sealed && tick.touched);
        let u = duty;
        let a = model.opening(u, &self.lines[i]);
        let dir = if u < 0.0 { -1.0 } else { 1.0 };
        let c1 = if sealed { c_sealed } else { c_open };
        let (pred, f) = self.propagate(model, &pin.s, a, dir, c1);
        // P⁻ = F·P·Fᵀ + Q.
        let mut pp = congruence(&f, &pin.p);
        for r in 0..4 {
            pp[r][r] += self.q[r] * periods;
        }
        // With no flow in (valve closed or adapter sealed) the chamber's oil is known but
        // for the leak: the pressure follows the height through the compliance, and a
        // static push shows as a sink into it. Its process noise is the flow's; without
        // flow a random walk would let the pressure and the force drift together.
        if a == 0.0 || sealed {
            pp[2][2] += (CLOSED_PRESSURE_NOISE_PA * CLOSED_PRESSURE_NOISE_PA - self.q[2]) * periods;
        }
        // A sealed pin sees a push only through its sink, a count (0.25 mm) per ≈0.12 N:
        // the force walks slower there, or the sensor's dither would walk it too.
        if sealed {
            pp[3][3] += (SEALED_FORCE_NOISE_N * SEALED_FORCE_NOISE_N - self.q[3]) * periods;
        }
        let innovation = height - pred[0];
        let sv = pp[0][0] + model.measurement_variance;
        let k = [pp[0][0] / sv, pp[1][0] / sv, pp[2][0] / sv, pp[3][0] / sv];
        let mut post = [0.0; 4];
        for r in 0..4 {
            post[r] = pred[r] + k[r] * innovation;
        }
        post[0] = post[0].clamp(0.0, model.pin.stroke);
        // P = (I − K·H)·P⁻, symmetric: the upper triangle, mirrored.
        let mut pn = [[0.0; 4]; 4];
        for r in 0..4 {
            for c in r..4 {
                pn[r][c] = pp[r][c] - 0.5 * (k[r] * pp[0][c] + k[c] * pp[0][r]);
                pn[c][r] = pn[r][c];
            }
        }
        let finite = post.iter().all(|x| x.is_finite()) && pn.iter().flatten().all(|x| x.is_finite());
        if finite {
            pin.s = post;
            pin.p = pn;
        }
        *force = pin.s[3];
        // On an end stop the stop carries whatever pushes the pin into it: no force is seen
        // there (and a reading a count past the stop cannot be explained by any force).
        let y = height;
        let on_stop = y <= END_STOP_BAND_M || y >= model.pin.stroke - END_STOP_BAND_M;
        *valid = finite && !on_stop;
        if sealed {
            pin.force_mean += SEALED_MEAN_WEIGHT * (pin.s[3] - pin.force_mean);
            // On a stop the force is not seen (and not valid): it may wander there.
            let calm = pin.s[1].abs() < DORMANT_SPEED_M_PER_S
                && (on_stop
                    || ((pin.force_mean - pin.calm_force).abs() < CALM_FORCE_N
                        && pin.force_mean.abs() < DORMANT_FORCE_N))
                && (watch.sealed_mean - watch.anchor).abs() < 0.5 * WAKE_M;
            if calm {
                pin.calm_ticks += 1;
            } else {
                // Moving or pushed, a pin sealed settled was not: the full calm. (Its averaged
                // height leaving the anchor alone is the average still settling.)
                let still = pin.s[1].abs() < SETTLED_SEAL_SPEED_M_PER_S && pin.force_mean.abs() < DORMANT_FORCE_N;
                pin.sealed_settled &= still;
                pin.woke_calm &= still;
                pin.calm_ticks = 0;
                pin.calm_force = pin.force_mean;
                watch.anchor = watch.sealed_mean;
            }
            // The anchor stays where the calm began: the average has not left it since.
            *dormant = self.may_sleep && pin.calm_ticks >= pin.calm_needed();
            pin.sealed_settled &= !*dormant;
            pin.woke_calm &= !*dormant;
        }
    }
}

impl ForceObserver for NonlinearKalman {
    fn name(&self) -> &'static str {
        "ekf"
    }

    fn recalibrate_pin(&mut self, pin: usize, coulomb_n: f64, leakage_m3_per_pa_s: f64) {
        if let Some(model) = self.models.get_mut(pin) {
            if coulomb_n.is_finite() {
                model.pin.coulomb = coulomb_n;
            }
            if leakage_m3_per_pa_s.is_finite() {
                model.pin.leakage = leakage_m3_per_pa_s;
            }
        }
    }

    fn reset(&mut self, heights: &[f64]) {
        for (i, &h) in heights.iter().enumerate() {
            let rest = self.models[i].pin.rest_pressure();
            self.restart(i, h, rest);
            self.filters[i].trapped = rest;
        }
        for w in &mut self.watches {
            w.was_connected = true;
        }
        for f in &mut self.filters {
            f.calm_ticks = 0;
            f.sealed_settled = false;
            f.woke_calm = false;
            f.seen_open = false;
        }
        self.force.fill(0.0);
        self.valid.fill(true);
        self.dormant.fill(false);
    }

    fn update(&mut self, heights: &[f64], _velocity: &[f64], applied_duty: &[f64], connected: &[bool]) {
        // The chamber's compliances and the resting pressure are the nominal pin's on every
        // pin (the calibration identifies friction, leakage and flows, not the membranes).
        let Some(first) = &self.chamber else {
            return;
        };
        let m = &first.pin;
        let friction_band = m.coulomb / m.a1;
        let tick = TickConstants {
            c_open: m.c1_open,
            c_sealed: m.c1_sealed,
            rest: m.rest_pressure(),
            // The process noise is per period: a prediction over several takes as much more.
            periods: self.elapsed / self.dt,
            at_rest_variances: [
                first.measurement_variance,
                1e-8,
                friction_band * friction_band,
                SEALED_FORCE_PRIOR_N * SEALED_FORCE_PRIOR_N,
            ],
            touched: self.touched,
        };
        // Borrowed out for the update (moves, no allocation) and put back after, so that the
        // settings can be read while each pin's filter changes.
        let (mut filters, mut watches) = (std::mem::take(&mut self.filters), std::mem::take(&mut self.watches));
        let (mut force, mut valid, mut dormant) = (
            std::mem::take(&mut self.force),
            std::mem::take(&mut self.valid),
            std::mem::take(&mut self.dormant),
        );
        for (i, (pin, watch)) in filters.iter_mut().zip(watches.iter_mut()).enumerate() {
            let reading = (
                heights[i],
                applied_duty.get(i).copied().unwrap_or(0.0),
                connected.get(i).copied().unwrap_or(true),
            );
            let outputs = (&mut force[i], &mut valid[i], &mut dormant[i]);
            self.update_pin(i, (pin, watch), outputs, reading, &tick);
        }
        (self.filters, self.watches) = (filters, watches);
        (self.force, self.valid, self.dormant) = (force, valid, dormant);
    }

    fn force(&self) -> &[f64] {
        &self.force
    }

    fn valid(&self) -> &[bool] {
        &self.valid
    }

    fn sees_sealed_pins(&self) -> bool {
        true
    }

    fn set_supply_pressure(&mut self, pa: f64) {
        self.supply = pa;
    }

    fn set_hot(&mut self, hot: &[bool]) {
        if hot.len() == self.hot.len() {
            self.hot.copy_from_slice(hot);
        }
    }

    fn set_touched(&mut self, touched: bool) {
        self.untouched_ticks = if touched {
            0
        } else {
            self.untouched_ticks.saturating_add(1)
        };
        self.touched = self.untouched_ticks < TOUCH_LATCH_TICKS;
    }

    fn set_elapsed(&mut self, seconds: f64) {
        // A clock that stood still or jumped (a reset, a replay) is not a period to predict over.
        self.elapsed = if seconds.is_finite() {
            seconds.clamp(0.5 * self.dt, MAX_ELAPSED_PERIODS * self.dt)
        } else {
            self.dt
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The chained tangent of a tick against central finite differences of the tick's map,
    /// for free pins moving up and down, valve open and closed, adapter open and sealed.
    #[test]
    fn the_tick_jacobian_matches_finite_differences() {
        let file = DeviceFile::gt_5x5();
        let ekf = NonlinearKalman::new(
            EkfModel::from_file(&file),
            vec![crate::cell::feedforward::THESIS_DUTY_LINE],
            1e-3,
        );
        let model = &ekf.models[0];
        let m = &model.pin;
        const STEP: [f64; 4] = [1e-7, 1e-5, 1.0, 1e-4];
        for (state, a, dir, c1) in [
            ([0.02, 0.05, 95e3, 0.0], 0.4, 1.0, m.c1_open),
            ([0.02, -0.08, 60e3, 0.3], 0.7, -1.0, m.c1_open),
            ([0.01, 0.0005, 76e3, 0.1], 0.0, 1.0, m.c1_sealed),
            ([0.03, 0.01, 80e3, -0.2], 0.2, 1.0, m.c1_open),
        ] {
            let (_, f) = ekf.propagate(model, &state, a, dir, c1);
            for c in 0..4 {
                let (mut up, mut down) = (state, state);
                up[c] += STEP[c];
                down[c] -= STEP[c];
                let (xu, _) = ekf.propagate(model, &up, a, dir, c1);
                let (xd, _) = ekf.propagate(model, &down, a, dir, c1);
                for r in 0..4 {
                    let fd = (xu[r] - xd[r]) / (2.0 * STEP[c]);
                    let scale = fd.abs().max(f[r][c].abs()).max(1e-9 * STEP[r] / STEP[c]);
                    assert!(
                        (fd - f[r][c]).abs() <= 1e-4 * scale + 1e-12,
                        "state {state:?}: d x{r} / d x{c}: tangent {} vs finite difference {fd}",
                        f[r][c]
                    );
                }
            }
        }
    }

    /// Dense `a·b`, the reference of the propagation's products.
    fn dense(a: &Mat4, b: &Mat4) -> Mat4 {
        let mut out = [[0.0; 4]; 4];
        for r in 0..4 {
            for c in 0..4 {
                out[r][c] = a[r][0] * b[0][c] + a[r][1] * b[1][c] + a[r][2] * b[2][c] + a[r][3] * b[3][c];
            }
        }
        out
    }

    fn transpose(a: &Mat4) -> Mat4 {
        let mut t = [[0.0; 4]; 4];
        for r in 0..4 {
            for c in 0..4 {
                t[c][r] = a[r][c];
            }
        }
        t
    }

    /// The Jacobians the model gives on and off the stops, valve open either way and shut,
    /// have the pattern the products rely on, and the products equal the dense ones (`==`:
    /// but for the sign of a zero, bit for bit), for a tick's chain of sub-steps with a clamp
    /// at a stop in it.
    #[test]
    fn the_propagations_products_are_the_dense_ones() {
        let file = DeviceFile::gt_5x5();
        let model = EkfModel::from_file(&file);
        let m = &model.pin;
        let mut seed = 0x2545_F491_4F6C_DD1Du64;
        let mut uniform = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let h = 2e-4;
        for case in 0..400 {
            let y = match case % 4 {
                0 => 0.0,
                1 => m.stroke,
                _ => uniform() * m.stroke,
            };
            let s = [
                y,
                (uniform() - 0.5) * 0.2,
                40e3 + uniform() * 80e3,
                (uniform() - 0.5) * 2.0,
            ];
            let (a, dir) = (
                if case % 3 == 0 { 0.0 } else { uniform() },
                if case % 2 == 0 { 1.0 } else { -1.0 },
            );
            let c1 = if case % 5 == 0 { m.c1_sealed } else { m.c1_open };
            let supply = 100e3 + uniform() * 60e3;
            let (d, at) = model.derivatives_and_local(&s, a, dir, c1, supply);
            let j = model.jacobian(&s, &d, at, c1);
            for k in 0..4 {
                assert_eq!((j[k][0], j[3][k]), (0.0, 0.0), "case {case}: {j:?}");
            }
            assert_eq!((j[0][2], j[0][3], j[2][3]), (0.0, 0.0, 0.0), "case {case}: {j:?}");
            let mut reference = j;
            for (k, row) in reference.iter_mut().enumerate() {
                for x in row.iter_mut() {
                    *x *= 0.5 * h;
                }
                row[k] += 1.0;
            }
            let dmid = identity_plus(&j, 0.5 * h);
            assert_eq!(dmid, reference, "case {case}");
            let mut step = identity_plus(&jacobian_times(&j, &dmid), h);
            let mut reference = dense(&j, &dmid);
            for (k, row) in reference.iter_mut().enumerate() {
                for x in row.iter_mut() {
                    *x *= h;
                }
                row[k] += 1.0;
            }
            assert_eq!(step, reference, "case {case}");
            // A chain of three sub-steps, the second clamped at a stop.
            let mut chain = step;
            let mut chain_dense = step;
            for n in 1..3 {
                if n == 1 && case % 2 == 0 {
                    step[0] = [0.0; 4];
                }
                chain = tangent_times(&step, &chain);
                chain_dense = dense(&step, &chain_dense);
                assert_eq!(chain, chain_dense, "case {case}, sub-step {n}");
            }
            let mut p = [[0.0; 4]; 4];
            for r in 0..4 {
                for c in r..4 {
                    p[r][c] = (uniform() - 0.5) * 1e-3 + if r == c { 1e-2 } else { 0.0 };
                    p[c][r] = p[r][c];
                }
            }
            let full = dense(&dense(&chain, &p), &transpose(&chain));
            let upper = congruence(&chain, &p);
            for r in 0..4 {
                for c in r..4 {
                    assert_eq!(upper[r][c], full[r][c], "case {case}: F·P·Fᵀ at ({r}, {c})");
                    assert_eq!(upper[c][r], upper[r][c], "case {case}: symmetric at ({r}, {c})");
                }
            }
        }
    }

    /// A deterministic stand-in for the sensor: heights with ≈0.1 mm noise, quantised.
    fn reading(h: f64, k: u64) -> f64 {
        let mut x = k.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
        x ^= x >> 31;
        x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x ^= x >> 29;
        let u = (x >> 11) as f64 / (1u64 << 53) as f64;
        let noise = 0.17e-3 * (u - 0.5) * 2.0; // uniform, σ ≈ 0.1 mm
        ((h + noise) / 0.25e-3).round() * 0.25e-3
    }

    /// One gt-5x5 pin's filter that may sleep and one that never does, both reset at `h0`.
    fn sleepy_and_awake(h0: f64) -> (NonlinearKalman, NonlinearKalman) {
        let file = DeviceFile::gt_5x5();
        let lines = vec![crate::cell::feedforward::THESIS_DUTY_LINE];
        let new = |sleep: bool| {
            let mut f = NonlinearKalman::new(EkfModel::from_file(&file), lines.clone(), 1e-3).with_dormancy(sleep);
            f.reset(&[h0]);
            f
        };
        (new(true), new(false))
    }

    #[test]
    fn a_settled_sealed_pin_sleeps_through_noise_and_wakes_to_a_press_as_an_awake_filter_sees_it() {
        let h0 = 0.020;
        let (mut sleepy, mut awake) = sleepy_and_awake(h0);
        let (mut wakes, mut asleep, mut woke_to_press) = (0, 0, None);
        let (mut worst, mut hold_sum, mut hold_sq, mut hold_n): (f64, f64, f64, f64) = (0.0, 0.0, 0.0, 0.0);
        for k in 0..12_000u64 {
            let t = k as f64 * 1e-3;
            // Untouched for 8 s, then a press ramping 0.33 N/s sinks the sealed pin
            // (≈480 N/m) at ≈0.7 mm/s for 1.5 s.
            let push = ((t - 8.0) / 1.5).clamp(0.0, 1.0) * 0.5;
            let h = [reading(h0 - push / 480.0, k)];
            let was = sleepy.dormant()[0];
            sleepy.update(&h, &[0.0], &[0.0], &[false]);
            awake.update(&h, &[0.0], &[0.0], &[false]);
            if was && !sleepy.dormant()[0] {
                if t < 8.0 {
                    wakes += 1;
                } else {
                    woke_to_press = woke_to_press.or(Some(t));
                }
            }
            if t > 2.0 && t < 8.0 {
                assert!(awake.dormant().iter().all(|d| !d));
            }
            if (3.0..8.0).contains(&t) && sleepy.dormant()[0] {
                asleep += 1;
            }
            let gap = (sleepy.force()[0] - awake.force()[0]).abs();
            if push > 0.05 {
                worst = worst.max(gap);
            }
            if t > 10.5 {
                hold_sum += awake.force()[0];
                hold_sq += awake.force()[0].powi(2);
                hold_n += 1.0;
            }
        }
        assert!(wakes == 0, "noise woke the filter {wakes} times");
        assert!(
            asleep == 5000,
            "settled, untouched, sealed: dormant {asleep} of the last 5000 ticks"
        );
        // 25 mN on the sealed compliance, seen through the ≈0.13 s average.
        let woke = woke_to_press.expect("a press wakes the filter");
        assert!(woke < 8.3, "the press woke the filter only at {woke} s");
        // Until the average sees the press the dormant filter's estimate stays where it slept;
        // woken, it converges to the awake filter's at the sealed filter's own pace.
        assert!(
            worst < 0.06,
            "dormant and awake filters differ by {worst} N during the press"
        );
        // Held, the filter stays awake (a steady push is a touch, not a pin at rest) and
        // reads what the awake filter reads, within that filter's own wander (3 σ).
        let held = hold_sum / hold_n;
        let wander = (hold_sq / hold_n - held * held).max(0.0).sqrt();
        let now = sleepy.force()[0];
        assert!(!sleepy.dormant()[0], "a held push keeps the filter awake");
        assert!(
            (now - held).abs() < 3.0 * wander + 0.005,
            "{now} N, the awake filter averages {held} N (σ {wander} N)"
        );
    }

    /// Ticks from the seal until the filter sleeps (None: not within 2 s), for a pin open at
    /// rest for 0.3 s whose filter sees `force` N just before the seal, the array `touched`
    /// (another pin) throughout or not.
    fn ticks_to_sleep_after_a_seal(force: f64, touched: bool) -> Option<u32> {
        let file = DeviceFile::gt_5x5();
        let lines = vec![crate::cell::feedforward::THESIS_DUTY_LINE];
        let mut f = NonlinearKalman::new(EkfModel::from_file(&file), lines, 1e-3);
        let h0 = 0.015;
        f.reset(&[h0]);
        for k in 0..300u64 {
            f.set_touched(touched);
            f.update(&[reading(h0, k)], &[0.0], &[0.0], &[true]);
        }
        f.filters[0].s[3] = force;
        (0..2000u32).find(|&k| {
            f.set_touched(touched);
            f.update(&[reading(h0, 300 + k as u64)], &[0.0], &[0.0], &[false]);
            f.dormant()[0]
        })
    }

    #[test]
    fn a_pin_sealed_settled_and_untouched_sleeps_within_the_averages_time_and_a_pushed_one_calms_first() {
        let settled = ticks_to_sleep_after_a_seal(0.0, false).expect("a settled pin's filter sleeps");
        assert!(
            (SETTLED_SEAL_CALM_TICKS - 1..=2 * SETTLED_SEAL_CALM_TICKS).contains(&settled),
            "sealed settled, asleep after {settled} ticks"
        );
        // Seen pushed while open: the restarted filter takes the full calm before it sleeps.
        let pushed = ticks_to_sleep_after_a_seal(0.3, false).expect("an untouched pin's filter sleeps in the end");
        assert!(
            pushed >= DORMANT_AFTER_TICKS - 1,
            "sealed pushed, asleep after {pushed} ticks"
        );
        // Sealed settled while another pin is touched: the full calm too.
        let touched = ticks_to_sleep_after_a_seal(0.0, true).expect("the filter sleeps in the end");
        assert!(
            touched >= DORMANT_AFTER_TICKS - 1,
            "sealed settled during a touch, asleep after {touched} ticks"
        );
    }

    #[test]
    fn a_dormant_pin_woken_by_the_leaks_creep_sleeps_again_after_the_averages_time_even_during_a_touch() {
        let h0 = 0.020;
        let (mut sleepy, mut awake) = sleepy_and_awake(h0);
        // Another pin of the array touched throughout; this one sealed from 0.3 s on, its
        // height creeping down 4 µm/s (a leak past the model's): a wake every ≈12 s.
        let (mut wakes, mut longest_awake, mut awake_for, mut worst) = (0, 0u32, 0u32, 0.0f64);
        for k in 0..40_000u64 {
            let t = k as f64 * 1e-3;
            let connected = t < 0.3;
            let h = [reading(h0 - 4e-6 * (t - 0.3).max(0.0), k)];
            let was = sleepy.dormant()[0];
            for f in [&mut sleepy, &mut awake] {
                f.set_touched(true);
                f.update(&h, &[0.0], &[0.0], &[connected]);
            }
            let now = sleepy.dormant()[0];
            if was && !now {
                wakes += 1;
                awake_for = 0;
            }
            if !now && wakes > 0 {
                awake_for += 1;
                longest_awake = longest_awake.max(awake_for);
            }
            if t > 1.0 {
                worst = worst.max((sleepy.force()[0] - awake.force()[0]).abs());
            }
        }
        assert!(
            (2..=5).contains(&wakes),
            "the creep woke the filter {wakes} times in 40 s"
        );
        // Each wake lasts about the averaged height's time (the estimate settles on the sink,
        // then calms), not the full calm a push needs.
        assert!(
            longest_awake < DORMANT_AFTER_TICKS / 2 + SETTLED_SEAL_CALM_TICKS,
            "woken by the creep, awake for {longest_awake} ticks"
        );
        // Asleep, the estimate stands where it was while the awake filter follows the creep as
        // a push (0.05 mm on ≈480 N/m is 24 mN): the bound of the press test above.
        assert!(
            worst < 0.06,
            "dormant and awake filters differ by {worst} N under the creep"
        );
    }

    #[test]
    fn a_loop_that_hands_samples_several_periods_apart_is_predicted_over_them() {
        // A pin driven up at 50 % duty, integrated finely on the filter's own model with no
        // force: sampled every period, or every third (a wall-clock loop catching up), the
        // filter told the elapsed time reads no force; predicting one period per sample it
        // mistakes the unpredicted rise for a lifting force.
        let file = DeviceFile::gt_5x5();
        let model = EkfModel::from_file(&file);
        let line = crate::cell::feedforward::THESIS_DUTY_LINE;
        let (u, h0) = (0.5, 0.010);
        let mut truth = [h0, 0.0, model.pin.rest_pressure(), 0.0];
        let a = model.opening(u, &line);
        let c1 = model.pin.c1_open;
        let new = || {
            let mut f = NonlinearKalman::new(model.clone(), vec![line], 1e-3).with_dormancy(false);
            f.reset(&[h0]);
            f
        };
        let (mut every, mut told, mut untold) = (new(), new(), new());
        let (mut worst_every, mut worst_told, mut worst_untold) = (0.0f64, 0.0f64, 0.0f64);
        let fine = 1e-5;
        for k in 1..=150u64 {
            for _ in 0..100 {
                let d = model.derivatives_and_local(&truth, a, 1.0, c1, model.supply).0;
                let mid = [0, 1, 2, 3].map(|j| truth[j] + 0.5 * fine * d[j]);
                let d = model.derivatives_and_local(&mid, a, 1.0, c1, model.supply).0;
                truth = [0, 1, 2, 3].map(|j| truth[j] + fine * d[j]);
            }
            let h = [truth[0]];
            every.update(&h, &[0.0], &[u], &[true]);
            if k % 3 == 0 {
                told.set_elapsed(3e-3);
                told.update(&h, &[0.0], &[u], &[true]);
                untold.update(&h, &[0.0], &[u], &[true]);
            }
            if k > 30 {
                worst_every = worst_every.max(every.force()[0].abs());
                worst_told = worst_told.max(told.force()[0].abs());
                worst_untold = worst_untold.max(untold.force()[0].abs());
            }
        }
        assert!(truth[0] > h0 + 0.005, "the pin rose {} mm", (truth[0] - h0) * 1e3);
        assert!(worst_every < 0.05 && worst_told < 0.1, "{worst_every} / {worst_told} N");
        assert!(worst_untold > 3.0 * worst_told.max(0.02), "{worst_untold} N");
    }
}
