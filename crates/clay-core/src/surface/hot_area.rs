//! The hot-area processor (thesis 7.3.2): finds the pins a finger pushes on a displayed
//! surface, opens their columns and serves them, and releases them when the touch is over.
//!
//! A pin that reached its target (and was not still sinking when its column sealed, see
//! `is_settled`) counts as touched when its smoothed height is more than the
//! tolerance below the target and, for 5 ticks in a row, either sinking faster than 10 mm/s (a
//! quick press, seen at once) or pushed down by more than 0.25 N according to the force
//! estimate (a slower press: a sealed pin sinks into its adapter's compliance, ≈2 mm per
//! newton, while the leak's drift of a few µm/s carries no force). While a hot area is active,
//! each row valve serves the most pushed hot pin of its row and holds it at the shape (the
//! haptic level will shape this response); the area is released when every hot pin has been
//! back within 70 % of the tolerance, with its force estimate under 0.12 N, for 300 ms.
//!
//! In the rigid mode the hold is stiffest both ways the matrix drive allows. Open, the row valve
//! holds a pin at the shape to the sensor's resolution, but only up to what the line's pressure
//! on the piston holds (≈0.84 N on the gt-5x5); a harder push drives the pin's oil back into
//! the line and the pin sinks to the bottom. Sealed, the trapped oil holds any push with the
//! sealed adapter's stiffness (≈480 N/m). So a hot pin the line is losing (its force estimate
//! over [`SEAL_FRACTION`] of what the line holds, sinking, off the shape by the tolerance, for
//! [`SEAL_S`]) has its column sealed under the finger. It is let go when the finger lifts:
//! the pin then rises as the adapter gives back its compression, which the pin's height shows
//! whatever the sealed estimate reads (a push sealed in is not observable, and a leak reads as
//! one); [`RELEASE_RISE_M`] above the deepest it sank to after [`SEAL_SETTLE_S`], the column
//! opens again and the line brings the pin back (or, still pushed too hard, it is sealed again).
//! A fingertip held at a depth that the leak let the pin sink away from makes no rise: a sealed
//! pin [`PROBE_SINK_M`] below where it settled, its estimate no higher, is opened as well.
//!
//! A lighter press than that rests on a sealed pin without sinking it past the tolerance
//! (0.15 N sinks it ≈0.3 mm into its adapter). Each sealed, untouched pin keeps a slow *rest
//! reading* of its own force estimate and height (the estimate's bias differs from pin to pin
//! by up to ±0.05 N); a pin that sank 0.15 mm below its rest height with its estimate 0.04 N
//! above its rest reading, for 12 ms, carries a *light touch* (until its push falls back, or
//! the pin rises back, for 100 ms). A light touch is reported (`touch_sensed`) and keeps the
//! drift maintenance off its column; the pin stays sealed, and joins the hot area by the rules
//! above. (Taken into the hot area at once, in admittance, it began the rendering at the sunk
//! height on a column just opened, and the springs rendered 12–19 % off where they had been
//! within 5 %.) Where a pin's rest reading counts, the force rule above also asks for a light
//! touch first: a pin that the leak let sink while a long touch held its drift
//! maintenance off reads a phantom force, and opening its column let a held pin of its row
//! drain into it. (The force itself stays absolute: judged against the rest reading, a biased
//! pin was handed to the hold later, deeper in its adapter, and gave way on the handover at
//! half the push the rigid mode resists.)

use super::{dead_band_offset, RefreshSettings};
use crate::cell::feedforward::DutyLine;
use crate::io::Commands;

/// Sinking speed that marks a touch, m/s.
const SINK_RATE: f64 = 0.01;
/// Force estimate that marks a push, N (pushing down).
const PUSH_ON_N: f64 = 0.25;
/// Force estimate under which a hot pin counts as let go, N: the hysteresis below
/// [`PUSH_ON_N`] keeps the estimate's noise (±0.1 N at rest) from toggling a touch.
const PUSH_OFF_N: f64 = 0.12;
/// Ticks a pin must look pushed before it is taken as touched.
const PUSHED_TICKS: u32 = 5;
/// A hot pin whose force estimate is over this fraction of what the line holds is being lost
/// by the open hold (rigid): the estimate reads a push of the line's size within ≈10 %.
pub const SEAL_FRACTION: f64 = 0.8;
/// How long a hot pin must look lost by the open hold before its column is sealed under it, s:
/// a quick press's dip into the open adapter's membrane (tens of ms) is no loss, and sealed in
/// it a pin stays below a fingertip that pressed it there.
pub const SEAL_S: f64 = 0.05;
/// The force estimate's noise on a sealed pin, N: a reading within this of the one the pin
/// settled with is no weaker push.
const SEALED_FORCE_NOISE_N: f64 = 0.03;
/// A pin let go from a seal under a push has its estimate ignored by the hot area's release
/// below this, N: the seal's episode leaves it 0.1–0.4 N high for seconds; a push above it is
/// a finger's.
const LIFTED_BIAS_N: f64 = 0.45;
/// A pin sealed under a push has settled (the seal's transient rebound over) after this, s.
pub const SEAL_SETTLE_S: f64 = 0.1;
/// A pin sealed under a push that rose this far above the deepest it sank to since it settled
/// is let go, m: a finger's lift gives back the adapter's compression (≥ 1.7 mm once a push
/// passed what the line holds; 0.3 mm is 0.15 N less push), the leak only sinks it.
pub const RELEASE_RISE_M: f64 = 0.3e-3;
/// A pin sealed under a push that sank this far below where it settled, its force estimate no
/// higher than then, is opened, m: a finger that the leak let the pin sink away from makes no
/// rise (a fingertip held at a depth loses it within a few tenths of a millimetre), and the
/// open hold then finds out; a push still beyond the line seals it again within [`SEAL_S`]. (A growing push sinks the sealed pin too, but its estimate grows with it.)
pub const PROBE_SINK_M: f64 = 0.25e-3;
/// A pin sealed under a push is opened once it rose past [`RELEASE_RISE_M`] and rises slower
/// than this, m/s (its adapter has given back the compression).
const RISEN_RATE: f64 = 2e-3;
/// How long a hot area must be calm before it is released, s.
const CALM_S: f64 = 0.3;
/// Sink below the pin's rest height that marks a light touch, m: a finger compresses the
/// sealed adapter (0.15 N sinks a pin ≈0.3 mm within 20 ms), the leak's drift is followed by
/// the rest height and never stands this far below it.
const LIGHT_SINK_M: f64 = 0.15e-3;
/// Force estimate above the pin's rest reading that must come with the sink, N: a sink that
/// carries no force is a fault's (a leaking adapter), not a finger's. (The estimate of a sealed
/// pin rises over ≈100 ms and reads a light push low; its noise at rest is under 0.01 N RMS.)
const LIGHT_ON_N: f64 = 0.04;
/// Force estimate above the rest reading under which a light touch is let go, N (or the sink
/// back under half of [`LIGHT_SINK_M`]).
const LIGHT_OFF_N: f64 = 0.02;
/// Each tick judges the light touches and follows the rest readings of one pin in this many
/// (up to four times as many past 2,500 pins), in turn: the 1 s reading and the 20 ms decisions need no more, and the pass costs a quarter
/// (a few ns per pin-tick at 100×100 on every tick).
const LIGHT_STRIDE: usize = 4;
/// Time constant of the further average of the smoothed height a light touch is judged on, s:
/// a sink needs tens of ms to show through it, the estimate as long to rise.
const LIGHT_HEIGHT_S: f64 = 0.02;
/// A lightly touched pin that rose this far from the deepest it sank to is let go, m: a
/// finger's lift gives back the adapter's compression (0.3 mm at 0.15 N, at least the 0.15 mm
/// a light touch needs), which the leak's loss under a long press does not hide.
const LIGHT_RISE_M: f64 = 0.12e-3;
/// How long a pin must look lightly pressed before it is taken as touched, s.
const LIGHT_ON_S: f64 = 0.012;
/// How long a light touch must look let go before it ends, s.
const LIGHT_OFF_S: f64 = 0.1;
/// Time constant of the rest reading, s: slow against a press (which rises in tens of ms),
/// fast against the leak's drift (a few µm/s lag it by a few µm).
const REST_TAU_S: f64 = 1.0;
/// The rest reading stands still for at most this long while a sink may be a press starting,
/// s: a finger's sink grows to [`LIGHT_SINK_M`] well within it, the leak's drift (which a
/// paused maintenance lets run) does not.
const REST_HOLD_S: f64 = 0.2;
/// A rest reading counts once its pin has been sealed and untouched this long, s (the
/// estimate settles after its column seals).
const REST_PRIME_S: f64 = 0.5;

/// Whether a pin whose smoothed height is `smoothed` (m), changing at `sink_rate` (m/s), is on
/// its `target` within `tolerance` and not sinking as a touch would sink it: only such a pin
/// can be judged touched. (A pin still sinking when its column seals, driven down, would go on
/// sinking past the tolerance on its own; one still rising cannot pass for a touch.)
pub(super) fn is_settled(target: f64, smoothed: f64, sink_rate: f64, tolerance: f64) -> bool {
    (target - smoothed).abs() <= tolerance && sink_rate > -SINK_RATE
}

/// The state of the hot-area processor, per pin.
#[derive(Debug, Clone)]
pub struct HotArea {
    /// Exponential average of the measured heights (τ ≈ 10 ticks): touches and settling are
    /// judged on it, not on single quantised, noisy samples.
    pub(super) smoothed: Vec<f64>,
    /// Exponential average (τ ≈ 20 ticks) of the smoothed height's rate of change, m/s: a touch
    /// sinks a pin at ≥ 10 mm/s, the sensor noise and the leak drift do not.
    pub(super) sink_rate: Vec<f64>,
    /// Ticks each pin has looked pushed.
    pushed_ticks: Vec<u32>,
    /// Pins that came to rest on their target in this refresh (or since, on the displayed
    /// surface): only they can be judged touched.
    pub(super) settled_pin: Vec<bool>,
    /// Pins in the hot area.
    pub(super) hot: Vec<bool>,
    /// Rest reading of each sealed, untouched pin: its force estimate, N, and smoothed height,
    /// m; and the judgements it has been followed since the pin was last open, pushed or
    /// unread (it counts from [`REST_PRIME_S`] on).
    rest_force: Vec<f64>,
    rest_height: Vec<f64>,
    rest_ticks: Vec<u32>,
    /// The smoothed height averaged further, m: what a light touch's sink is judged on.
    light_height: Vec<f64>,
    /// Whether each pin's rest reading counts (followed for [`REST_PRIME_S`]).
    rest_primed: Vec<bool>,
    /// Judgements each pin's rest reading has stood still for a sink that may be a press starting.
    rest_held_ticks: Vec<u32>,
    /// Which pins of every [`LIGHT_STRIDE`] the next call of `watch_light` judges.
    light_phase: usize,
    /// The deepest sink below the rest height of each light touch, m.
    light_peak: Vec<f64>,
    /// Pins carrying a light touch, and the judgements each has looked pressed (or let go,
    /// once touched).
    pub(super) light: Vec<bool>,
    light_ticks: Vec<u32>,
    /// Ticks since the hot area last looked untouched.
    calm_ticks: u64,
    /// Ticks each hot pin has been sealed under a push (rigid; 0: not sealed), …
    pub(super) sealed_ticks: Vec<u32>,
    /// … the deepest smoothed height it sank to since it settled and the height it settled at,
    /// m, …
    sealed_deepest: Vec<f64>,
    sealed_settled: Vec<f64>,
    /// … its force estimate when it settled, N, …
    sealed_force: Vec<f64>,
    /// … the ticks each open hot pin has looked lost by the open hold, …
    losing_ticks: Vec<u32>,
    /// … and the ticks since each pin was let go from such a seal (0: it was not, or it was
    /// pushed off the shape since): its force estimate, which the seal's episode leaves biased,
    /// holds the hot area only above [`LIFTED_BIAS_N`].
    lifted: Vec<u32>,
    /// Whether the seal state above may hold anything (the rigid mode has served this hot
    /// area since it was last cleared).
    sealing: bool,
    /// The columns with a hot pin, ascending (the hold's scratch: capacity for every pin, so
    /// that it never allocates).
    hot_columns: Vec<usize>,
    /// Hot areas detected.
    pub(super) touches: u64,
}

impl HotArea {
    /// A processor for `pins` pins, nothing touched.
    pub fn new(pins: usize) -> Self {
        Self {
            smoothed: vec![0.0; pins],
            sink_rate: vec![0.0; pins],
            pushed_ticks: vec![0; pins],
            settled_pin: vec![false; pins],
            hot: vec![false; pins],
            rest_force: vec![0.0; pins],
            rest_height: vec![0.0; pins],
            rest_ticks: vec![0; pins],
            light_height: vec![0.0; pins],
            rest_primed: vec![false; pins],
            rest_held_ticks: vec![0; pins],
            light_phase: 0,
            light_peak: vec![0.0; pins],
            light: vec![false; pins],
            light_ticks: vec![0; pins],
            calm_ticks: 0,
            sealed_ticks: vec![0; pins],
            sealed_deepest: vec![0.0; pins],
            sealed_settled: vec![0.0; pins],
            sealed_force: vec![0.0; pins],
            losing_ticks: vec![0; pins],
            lifted: vec![0; pins],
            sealing: false,
            hot_columns: Vec::with_capacity(pins),
            touches: 0,
        }
    }

    /// Take this tick's measured heights into the smoothed heights and sink rates.
    pub fn observe(&mut self, heights: &[f64], dt: f64) {
        for i in 0..self.smoothed.len() {
            let last = self.smoothed[i];
            let now = last + 0.1 * (heights[i] - last);
            self.smoothed[i] = now;
            let rate = (now - last) / dt;
            self.sink_rate[i] += 0.05 * (rate - self.sink_rate[i]);
        }
    }

    /// Forget every touch (a new refresh, a stop, direct control); the pins' rest readings
    /// start over (they move).
    pub fn clear(&mut self) {
        self.end_hot_area();
        self.light.fill(false);
        self.light_ticks.fill(0);
        self.rest_ticks.fill(0);
        self.rest_primed.fill(false);
    }

    /// Follow each sealed, untouched pin's rest reading and judge light touches, with the force
    /// estimates (N, pushing down), their validity and whether each pin's column was open on
    /// the last tick, at loop period `dt`. A pin that was open, in the hot area or without a
    /// valid estimate has no light touch and starts its rest reading over. Each call judges
    /// one pin in four (up to sixteen on a large array), in turn.
    pub fn watch_light(&mut self, force: &[f64], force_valid: &[bool], connected: &[bool], dt: f64) {
        // A large array (past 2,500 pins) judges fewer pins per tick: the pass's cost grows with
        // the array, the loop's budget does not (16 ms per pin at 100×100).
        let stride = (LIGHT_STRIDE * self.light.len() / 2500).clamp(LIGHT_STRIDE, 4 * LIGHT_STRIDE);
        let step = dt * stride as f64;
        let count = |seconds: f64| (seconds / step).ceil() as u32;
        let (on, off, prime, hold) = (
            count(LIGHT_ON_S),
            count(LIGHT_OFF_S),
            count(REST_PRIME_S),
            count(REST_HOLD_S),
        );
        let slowest = step / REST_TAU_S;
        let light_a = 1.0 - (-step / LIGHT_HEIGHT_S).exp();
        let first = self.light_phase;
        self.light_phase = (first + 1) % stride;
        for i in (first..self.light.len()).step_by(stride) {
            // The height the light touch is judged on: the smoothed height averaged over
            // [`LIGHT_HEIGHT_S`] more, which halves its noise (a 0.15 mm sink is then 7 σ).
            // A new rest reading starts it from the smoothed height.
            if self.rest_ticks[i] == 0 {
                self.light_height[i] = self.smoothed[i];
            } else {
                self.light_height[i] += light_a * (self.smoothed[i] - self.light_height[i]);
            }
            if connected[i] || self.hot[i] || !force_valid[i] {
                self.light[i] = false;
                self.light_ticks[i] = 0;
                self.rest_ticks[i] = 0;
                self.rest_primed[i] = false;
                continue;
            }
            let primed = self.rest_ticks[i] >= prime;
            self.rest_primed[i] = primed;
            let excess = force[i] - self.rest_force[i];
            let sink = self.rest_height[i] - self.light_height[i];
            if primed {
                let changing = if self.light[i] {
                    // Let go: the push is gone, or the pin rose back (the adapter's compression
                    // springs back when the finger lifts, whatever the leak took meanwhile).
                    excess < LIGHT_OFF_N || sink < 0.5 * LIGHT_SINK_M || self.light_peak[i] - sink > LIGHT_RISE_M
                } else {
                    excess > LIGHT_ON_N && sink > LIGHT_SINK_M
                };
                self.light_ticks[i] = if changing {
                    self.light_ticks[i].saturating_add(1)
                } else {
                    0
                };
                // The condition held over the whole span: at its first judgement and `on`
                // (or `off`) strides later.
                if self.light_ticks[i] > if self.light[i] { off } else { on } {
                    self.light[i] = !self.light[i];
                    self.light_ticks[i] = 0;
                    self.light_peak[i] = sink;
                }
                if self.light[i] {
                    self.light_peak[i] = self.light_peak[i].max(sink);
                }
            }
            // The reading stands still under a touch and, when a press may be starting, for
            // a while or for as long as the estimate shows a push (a slow press).
            let starting = primed && sink > 0.5 * LIGHT_SINK_M;
            self.rest_held_ticks[i] = if starting {
                self.rest_held_ticks[i].saturating_add(1)
            } else {
                0
            };
            let holding = starting && (self.rest_held_ticks[i] < hold || excess > LIGHT_ON_N);
            if !(self.light[i] || holding) {
                let n = self.rest_ticks[i];
                // The mean of the readings so far, then the slow average.
                let a = if (n as f64) * slowest < 1.0 {
                    1.0 / (n as f64 + 1.0)
                } else {
                    slowest
                };
                self.rest_force[i] += a * (force[i] - self.rest_force[i]);
                self.rest_height[i] += a * (self.light_height[i] - self.rest_height[i]);
                self.rest_ticks[i] = n.saturating_add(1);
            }
        }
    }

    /// Whether a finger is taken to be on pin `i`: in the hot area or a light touch.
    pub fn touch_sensed(&self, i: usize) -> bool {
        self.hot[i] || self.light[i]
    }

    /// Start a new hot area (counts a touch and restarts the calm timer).
    pub fn begin(&mut self) {
        self.touches += 1;
        self.calm_ticks = 0;
    }

    /// How far pin `i` is pushed below its target, m (0 outside the hot area), for the centroid.
    pub fn weight(&self, i: usize, target: f64) -> f64 {
        if self.hot[i] {
            (target - self.smoothed[i]).max(0.0)
        } else {
            0.0
        }
    }

    /// Count pin `i` settled once it rests on its `target` (see [`is_settled`]): a pin sealed
    /// while still coasting is judged from then on.
    fn settle_if_rested(&mut self, i: usize, target: f64, tolerance: f64) {
        if !self.settled_pin[i] {
            self.settled_pin[i] = is_settled(target, self.smoothed[i], self.sink_rate[i], tolerance);
        }
    }

    /// Watch a displayed, idle surface for touches, with the force estimates (N, pushing down)
    /// and their validity. Returns whether a hot area is (still) active.
    pub fn watch(&mut self, target: &[f64], tolerance: f64, force: &[f64], force_valid: &[bool]) -> bool {
        let mut any = false;
        for i in 0..target.len() {
            self.settle_if_rested(i, target[i], tolerance);
            let below = target[i] - self.smoothed[i];
            let sinking = self.sink_rate[i] < -SINK_RATE;
            // Where the rest reading counts, a push by force is one that sank the pin as a
            // finger does (a light touch first): a pin the leak let sink under its drift
            // maintenance (paused while a hot area is held) reads a phantom force of its own.
            // (Judged only on a pin below its shape: most are not, and their forces go unread.)
            let pressing = || force_valid[i] && force[i] > PUSH_ON_N && (self.light[i] || !self.rest_primed[i]);
            if below > tolerance && (sinking || self.hot[i] || pressing()) {
                self.pushed_ticks[i] = self.pushed_ticks[i].saturating_add(1);
            } else if below <= 0.7 * tolerance && self.pushed_ticks[i] != 0 {
                self.pushed_ticks[i] = 0;
            }
            if self.pushed_ticks[i] >= PUSHED_TICKS && !self.hot[i] && self.settled_pin[i] {
                self.hot[i] = true;
            }
            any |= self.hot[i];
        }
        any
    }

    /// During a refresh: whether a settled pin of the columns `done` (already refreshed and
    /// sealed) is being pushed; such pins join the hot area.
    pub fn touched_in(&mut self, done: &[usize], rows: usize, cols: usize, target: &[f64], tolerance: f64) -> bool {
        let mut touched = false;
        for &c in done {
            for r in 0..rows {
                let i = r * cols + c;
                self.settle_if_rested(i, target[i], tolerance);
                let below = target[i] - self.smoothed[i];
                let sinking = self.sink_rate[i] < -SINK_RATE;
                if self.settled_pin[i] && below > tolerance && sinking {
                    self.pushed_ticks[i] = self.pushed_ticks[i].saturating_add(1);
                    if self.pushed_ticks[i] >= PUSHED_TICKS {
                        self.hot[i] = true;
                        touched = true;
                    }
                } else {
                    self.pushed_ticks[i] = 0;
                }
            }
        }
        touched
    }

    /// End the hot area: nothing hot, nothing sealed under a push.
    fn end_hot_area(&mut self) {
        self.hot.fill(false);
        self.pushed_ticks.fill(0);
        self.sealed_ticks.fill(0);
        self.losing_ticks.fill(0);
        self.lifted.fill(0);
        self.sealing = false;
    }

    /// Whether pin `i` is sealed under a push the line cannot hold (rigid).
    pub fn sealed_under_push(&self, i: usize) -> bool {
        self.sealed_ticks[i] > 0
    }

    /// Rigid: seal the hot pins the open hold is losing, let go those whose finger lifted (see
    /// the module's docs). `line_holds_n` is the push the line holds on a pin, N; `target`,
    /// `force` and `force_valid` as in [`HotArea::hold`].
    fn seal_overpushed(
        &mut self,
        target: &[f64],
        force: &[f64],
        force_valid: &[bool],
        line_holds_n: f64,
        s: &RefreshSettings,
    ) {
        let settle = (SEAL_SETTLE_S / s.dt).ceil() as u32;
        let seal_ticks = (SEAL_S / s.dt).ceil() as u32;
        for i in 0..self.hot.len() {
            if !self.hot[i] {
                // Read, not written, on the many pins already clear.
                if self.sealed_ticks[i] != 0 || self.losing_ticks[i] != 0 || self.lifted[i] != 0 {
                    self.sealed_ticks[i] = 0;
                    self.losing_ticks[i] = 0;
                    self.lifted[i] = 0;
                }
                continue;
            }
            let height = self.smoothed[i];
            if self.lifted[i] > 0 {
                // Pushed again, once the release's bounce (the line lifting the pin back,
                // ±1 mm for ≈0.2 s) is over.
                let bounced = self.lifted[i] > settle * 2;
                self.lifted[i] = if bounced && target[i] - height > s.tolerance_m {
                    0
                } else {
                    self.lifted[i].saturating_add(1)
                };
            }
            if self.sealed_ticks[i] > 0 {
                self.sealed_ticks[i] = self.sealed_ticks[i].saturating_add(1);
                // Back above its shape while sealed: nothing pushes it (a finger cannot push a
                // pin up; a lifted one springs past its shape), even within the settling.
                let unpushed = height > target[i];
                let mut released = unpushed;
                if self.sealed_ticks[i] <= settle {
                    self.sealed_deepest[i] = height;
                    self.sealed_settled[i] = height;
                    self.sealed_force[i] = if force_valid[i] { force[i] } else { f64::NAN };
                } else {
                    self.sealed_deepest[i] = self.sealed_deepest[i].min(height);
                    // Opened mid-rebound the line would add to the adapter's spring: the rise
                    // must be over first.
                    let risen = height - self.sealed_deepest[i] > RELEASE_RISE_M && self.sink_rate[i] < RISEN_RATE;
                    // Sunk with no more push read than it was sealed under (within the
                    // estimate's noise; or none read): the leak, not a finger.
                    let pushed_harder = force_valid[i] && force[i] > self.sealed_force[i] - SEALED_FORCE_NOISE_N;
                    let sunk = self.sealed_settled[i] - height > PROBE_SINK_M && !pushed_harder;
                    released |= risen || sunk;
                }
                if released {
                    // The push eased off or went (or nothing says it is there): the line brings
                    // the pin back, and a push still beyond it seals it again.
                    self.sealed_ticks[i] = 0;
                    self.lifted[i] = 1;
                }
                continue;
            }
            let losing = force_valid[i]
                && force[i] > SEAL_FRACTION * line_holds_n
                && target[i] - height > s.tolerance_m
                && self.sink_rate[i] < 0.0;
            self.losing_ticks[i] = if losing { self.losing_ticks[i] + 1 } else { 0 };
            if self.losing_ticks[i] >= seal_ticks {
                self.losing_ticks[i] = 0;
                self.sealed_ticks[i] = 1;
            }
        }
    }

    /// Open the hot columns (into `open`) and hold their pins at the shape: each row valve
    /// serves the most pushed hot pin of its row on an open column. With `line_holds_n` (the
    /// rigid mode: the push the line holds on a pin, N), a hot pin the line cannot hold is
    /// sealed under the finger, its whole column with it. Returns `true` when the touch has
    /// been over for `CALM_S` (every hot pin at the shape and its force estimate, where valid,
    /// under `PUSH_OFF_N`; a pin let go from such a seal, under `LIFTED_BIAS_N`): the area is
    /// then released (nothing hot, every column sealed, valves closed).
    #[allow(clippy::too_many_arguments)]
    pub fn hold(
        &mut self,
        heights: &[f64],
        target: &[f64],
        lines: &[DutyLine],
        s: &RefreshSettings,
        force: &[f64],
        force_valid: &[bool],
        line_holds_n: Option<f64>,
        open: &mut [bool],
        out: &mut Commands,
    ) -> bool {
        let cols = open.len();
        let rows = out.row_duty.len();
        match line_holds_n {
            Some(holds) => {
                self.sealing = true;
                self.seal_overpushed(target, force, force_valid, holds, s);
            }
            // Left the rigid mode within a hot area: its seal state goes, once (not every tick).
            None if self.sealing => {
                self.sealing = false;
                self.sealed_ticks.fill(0);
                self.losing_ticks.fill(0);
                self.lifted.fill(0);
            }
            None => {}
        }
        open.fill(false);
        for i in 0..self.hot.len() {
            if self.hot[i] {
                open[i % cols] = true;
            }
        }
        // Only the hot columns hold hot pins and open ones: the rows are judged on them.
        self.hot_columns.clear();
        self.hot_columns.extend((0..cols).filter(|&c| open[c]));
        for &c in &self.hot_columns {
            if (0..rows).any(|r| self.sealed_ticks[r * cols + c] > 0) {
                open[c] = false;
            }
        }
        let mut calm = true;
        for r in 0..rows {
            let mut lead = None;
            let mut worst = 0.0;
            let mut worst_open = 0.0;
            for &c in &self.hot_columns {
                let i = r * cols + c;
                let off = (target[i] - self.smoothed[i]).abs();
                if self.hot[i] {
                    worst = f64::max(worst, off);
                    if open[c] && off >= worst_open {
                        worst_open = off;
                        lead = Some(i);
                    }
                }
            }
            // Every open pin of the row shares its channel: stop lifting once any of them
            // would be lifted past its own target.
            let overfull = self.hot_columns.iter().any(|&c| {
                let i = r * cols + c;
                open[c] && self.smoothed[i] - target[i] > 0.5 * s.tolerance_m
            });
            out.row_duty[r] = match lead {
                Some(i) => {
                    let error = target[i] - heights[i];
                    let offset = dead_band_offset(error, &lines[i]);
                    let u = s.kp * error + if error.abs() > 0.5 * s.tolerance_m { offset } else { 0.0 };
                    let u = u.clamp(-s.duty_limit, s.duty_limit);
                    if u > 0.0 && overfull {
                        0.0
                    } else {
                        u
                    }
                }
                None => 0.0,
            };
            if worst > 0.7 * s.tolerance_m {
                calm = false;
            }
            let held = self.hot_columns.iter().any(|&c| {
                let i = r * cols + c;
                let ignored = self.lifted[i] > 0 && force[i] < LIFTED_BIAS_N;
                self.hot[i] && !ignored && force_valid[i] && force[i] > PUSH_OFF_N
            });
            if held {
                calm = false;
            }
        }
        self.calm_ticks = if calm { self.calm_ticks + 1 } else { 0 };
        if self.calm_ticks as f64 * s.dt >= CALM_S {
            // Only the hot area ends: the rest readings of the pins that stayed sealed still
            // count (a finger landing in the next 0.5 s would be taken into a new one).
            self.end_hot_area();
            open.fill(false);
            out.row_duty.fill(0.0);
            self.calm_ticks = 0;
            return true;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cell::feedforward::THESIS_DUTY_LINE;

    fn settings() -> RefreshSettings {
        RefreshSettings::for_device(&crate::params::DeviceFile::gt_5x5(), 1e-3)
    }

    /// Feed `ticks` ticks of heights from `height(k)` to the processor.
    fn feed(area: &mut HotArea, ticks: usize, height: impl Fn(usize) -> [f64; 2]) {
        for k in 0..ticks {
            area.observe(&height(k), 1e-3);
        }
    }

    #[test]
    fn a_fast_push_on_a_settled_pin_is_a_touch_and_noise_is_not() {
        let target = [0.02, 0.02];
        let mut area = HotArea::new(2);
        area.settled_pin.fill(true);
        feed(&mut area, 500, |_| target);
        // Pin 0 pushed down at 20 mm/s; pin 1 dithers by one sensor count.
        let mut hot = false;
        for k in 0..100 {
            let h0 = (0.02 - 0.02 * k as f64 * 1e-3).max(0.015);
            let h1 = 0.02 + if k % 2 == 0 { 0.25e-3 } else { 0.0 };
            area.observe(&[h0, h1], 1e-3);
            hot |= area.watch(&target, 0.5e-3, &[0.0; 2], &[true; 2]);
        }
        assert!(hot && area.hot[0], "the pushed pin is taken as touched");
        assert!(!area.hot[1], "one sensor count of noise is no touch");
        assert!(area.weight(0, target[0]) > 1e-3);
        assert_eq!(area.weight(1, target[1]), 0.0);
    }

    #[test]
    fn a_slow_push_is_a_touch_by_its_force_and_the_leak_drift_is_not() {
        let target = [0.02, 0.02];
        let mut area = HotArea::new(2);
        area.settled_pin.fill(true);
        feed(&mut area, 500, |_| target);
        // Both pins creep 2 mm down at 0.5 mm/s; only pin 0 carries a force.
        let mut hot = false;
        for k in 0..4000 {
            let h = 0.02 - (0.5e-3 * k as f64 * 1e-3).min(2e-3);
            area.observe(&[h, h], 1e-3);
            hot |= area.watch(&target, 0.5e-3, &[0.6, 0.05], &[true; 2]);
        }
        assert!(hot && area.hot[0], "the slow push is a touch");
        assert!(!area.hot[1], "a sink without force is no touch");
        // Without a valid estimate a slow sink is not taken as a touch.
        let mut blind = HotArea::new(1);
        blind.settled_pin.fill(true);
        for k in 0..4000 {
            let h = 0.02 - (0.5e-3 * k as f64 * 1e-3).min(2e-3);
            blind.observe(&[h], 1e-3);
            assert!(!blind.watch(&[0.02], 0.5e-3, &[0.6], &[false]));
        }
    }

    /// Pins 0 and 1 sealed and settled at 20 mm for 1 s with their estimates' own biases (pin 1
    /// reads 0.05 N with no finger); then `ticks` ticks of `step(k)` (heights, estimates).
    fn light_run(ticks: usize, step: impl Fn(usize) -> ([f64; 2], [f64; 2])) -> (HotArea, Vec<usize>) {
        let target = [0.02, 0.02];
        let mut area = HotArea::new(2);
        area.settled_pin.fill(true);
        let sealed = [false; 2];
        feed(&mut area, 200, |_| target);
        for _ in 0..1000 {
            area.observe(&target, 1e-3);
            area.watch_light(&[-0.03, 0.05], &[true; 2], &sealed, 1e-3);
            area.watch(&target, 0.5e-3, &[-0.03, 0.05], &[true; 2]);
        }
        let mut sensed_at = vec![usize::MAX; 2];
        for k in 0..ticks {
            let (h, f) = step(k);
            area.observe(&h, 1e-3);
            area.watch_light(&f, &[true; 2], &sealed, 1e-3);
            area.watch(&target, 0.5e-3, &f, &[true; 2]);
            for (i, at) in sensed_at.iter_mut().enumerate() {
                if area.touch_sensed(i) && *at == usize::MAX {
                    *at = k;
                }
            }
        }
        (area, sensed_at)
    }

    #[test]
    fn a_light_press_on_a_sealed_pin_is_sensed_against_its_own_rest_reading() {
        // Pin 0: a finger sinks it 0.3 mm (two sensor counts' worth, dithered) and its estimate
        // rises from its −0.03 N bias to 0.09 N over 50 ms. Pin 1: the estimate jumps by 0.2 N
        // with no sink (no finger), then its height sinks with no force (a fault).
        let (area, at) = light_run(400, |k| {
            let sink = if k < 10 { 0.03e-3 * k as f64 } else { 0.3e-3 };
            let h0 = 0.02 - sink + if k % 3 == 0 { 0.25e-3 } else { 0.0 } - 0.083e-3;
            let f0 = -0.03 + 0.12 * (k as f64 / 50.0).min(1.0);
            let (h1, f1) = if k < 200 { (0.02, 0.25) } else { (0.0197, 0.05) };
            ([h0, h1], [f0, f1])
        });
        assert!(at[0] < 100, "sensed after {} ms", at[0]);
        assert!(area.light[0] && !area.hot[0], "a light touch keeps its pin sealed");
        assert!(
            !area.touch_sensed(1),
            "neither a force without a sink nor a sink without force"
        );
    }

    #[test]
    fn a_light_touch_ends_when_let_go_and_the_leak_drift_is_none() {
        // Pressed for 300 ms, then let go; both pins drift down with the leak at 5 µm/s meanwhile.
        let (area, at) = light_run(3000, |k| {
            let drift = 5e-6 * k as f64 * 1e-3;
            let pressed = (100..400).contains(&k);
            let h0 = 0.02 - drift - if pressed { 0.3e-3 } else { 0.0 };
            ([h0, 0.02 - drift], [if pressed { 0.12 } else { -0.03 }, 0.05])
        });
        assert!(at[0] < 200 && at[1] == usize::MAX, "{at:?}");
        assert!(!area.light[0], "let go: the light touch is over");
    }

    #[test]
    fn a_pin_the_refresh_left_off_its_shape_is_never_touched() {
        // Both pins rest 3 mm under their target (a refresh that did not get them there),
        // then sink fast and are pushed.
        let target = [0.02, 0.02];
        let mut area = HotArea::new(2);
        feed(&mut area, 500, |_| [0.017, 0.017]);
        for k in 0..100 {
            let h = (0.017 - 0.02 * k as f64 * 1e-3).max(0.012);
            area.observe(&[h, h], 1e-3);
            assert!(!area.watch(&target, 0.5e-3, &[1.0; 2], &[true; 2]));
        }
    }

    /// A pin driven down at 15 mm/s, sealed `sealed_above` m above its 20 mm target while still
    /// moving and coasting `coast` m further: the processor after the coast, and the height.
    fn coast(sealed_above: f64, coast: f64, tolerance: f64) -> (HotArea, f64) {
        let target = [0.02];
        let mut area = HotArea::new(1);
        let mut h = 0.02 + sealed_above + 0.6e-3;
        for _ in 0..300 {
            area.observe(&[h], 1e-3);
        }
        for _ in 0..40 {
            h -= 15e-6;
            area.observe(&[h], 1e-3);
        }
        area.settled_pin[0] = is_settled(target[0], area.smoothed[0], area.sink_rate[0], tolerance);
        assert!(!area.settled_pin[0], "still sinking when sealed: not settled");
        for k in 0..300 {
            if k < 40 {
                h -= coast / 20.0 * (1.0 - k as f64 / 40.0);
            }
            area.observe(&[h], 1e-3);
            assert!(
                !area.touched_in(&[0], 1, 1, &target, tolerance),
                "tick {k}: the coast is no touch"
            );
        }
        (area, h)
    }

    #[test]
    fn a_pin_sealed_while_coasting_is_no_touch_and_is_judged_once_at_rest() {
        // What a pin of a group does when the group's lead pins have settled: sealed 0.3 mm
        // above its target and coasting 0.9 mm, past the tolerance, it is no touch (it was one
        // when "settled" was judged on its height alone) and, off its shape, never settles.
        let (target, tolerance) = ([0.02], 0.5e-3);
        let (area, _) = coast(0.3e-3, 0.9e-3, tolerance);
        assert!(!area.settled_pin[0]);
        // Coasting 0.5 mm, it comes to rest within the tolerance: settled, and a push on it is
        // a touch.
        let (mut area, mut h) = coast(0.3e-3, 0.5e-3, tolerance);
        assert!(area.settled_pin[0], "at rest within the tolerance: settled");
        let mut touched = false;
        for _ in 0..100 {
            h -= 20e-6;
            area.observe(&[h], 1e-3);
            touched |= area.touched_in(&[0], 1, 1, &target, tolerance);
        }
        assert!(touched, "a fast push on the rested pin is a touch");
    }

    #[test]
    fn rigid_seals_a_pin_the_line_cannot_hold_and_lets_it_go_when_the_finger_lifts() {
        let s = settings();
        let target = [0.02, 0.02];
        let mut area = HotArea::new(2);
        area.hot[1] = true;
        let mut out = Commands::safe(1, 2);
        let mut open = [false; 2];
        let lines = [THESIS_DUTY_LINE; 2];
        let valid = [true; 2];
        let holds = Some(0.84);
        let hold = |area: &mut HotArea, h: f64, force: f64, open: &mut [bool; 2], out: &mut Commands| {
            area.observe(&[0.02, h], s.dt);
            area.hold(&[0.02, h], &target, &lines, &s, &[0.0, force], &valid, holds, open, out);
        };
        // A push the line holds, the pin at the shape: held open.
        for _ in 0..100 {
            hold(&mut area, 0.02, 0.6, &mut open, &mut out);
        }
        assert_eq!(open, [false, true]);
        // Past what the line holds, sinking: sealed within the tolerance and 50 ms more.
        let mut h = 0.02;
        let mut sealed_at = None;
        for k in 0..400 {
            h -= 5e-6;
            hold(&mut area, h, 1.0, &mut open, &mut out);
            if !open[1] && sealed_at.is_none() {
                sealed_at = Some(k);
            }
        }
        assert!(
            area.sealed_under_push(1),
            "a pin the line is losing is sealed under the finger"
        );
        assert_eq!(open, [false, false]);
        let sealed_at = sealed_at.unwrap() as f64 * 5e-6;
        assert!(sealed_at < 2.0 * s.tolerance_m, "sealed {sealed_at} m below the shape");
        // Sealed and still pushed: the leak lets it creep down, the seal stays.
        for _ in 0..2000 {
            h -= 1e-8;
            hold(&mut area, h, 1.0, &mut open, &mut out);
        }
        assert!(area.sealed_under_push(1) && !open[1], "a steady push keeps the seal");
        // The finger lifts: the adapter gives back its compression and, the rise over, the
        // column opens again.
        let mut opened = false;
        for _ in 0..400 {
            h += 20e-6;
            hold(&mut area, h.min(0.02), 0.0, &mut open, &mut out);
            opened |= open[1];
        }
        assert!(
            opened && !area.sealed_under_push(1),
            "a rise past the release is let go"
        );
        // A fresh seal: pushed on at 1 N, the leak sinks it away from a fingertip held at a depth
        // (its estimate falls): opened. The same sink under a growing push keeps the seal.
        let seal = |area: &mut HotArea, open: &mut [bool; 2], out: &mut Commands| {
            area.end_hot_area();
            area.hot[1] = true;
            let mut h = 0.02;
            for _ in 0..400 {
                h -= 5e-6;
                hold(area, h, 1.0, open, out);
            }
            assert!(area.sealed_under_push(1));
            h
        };
        for (growing, kept) in [(false, false), (true, true)] {
            let mut h = seal(&mut area, &mut open, &mut out);
            let mut stayed = true;
            for k in 0..500 {
                h -= 1e-6;
                let force = if growing { 1.0 + 1e-3 * k as f64 } else { 0.9 };
                hold(&mut area, h, force, &mut open, &mut out);
                stayed &= area.sealed_under_push(1);
            }
            assert_eq!(stayed, kept, "a sink by the leak is let go, a growing push is not");
        }
        // Lifted within the seal's settling, the pin springs back past its shape: let go then,
        // not after the settling.
        let h = seal(&mut area, &mut open, &mut out);
        area.end_hot_area();
        area.hot[1] = true;
        area.sealed_ticks[1] = 1;
        let mut let_go_at = None;
        for k in 0..50 {
            hold(&mut area, if k < 10 { h } else { 0.0205 }, 0.0, &mut open, &mut out);
            if let_go_at.is_none() && !area.sealed_under_push(1) {
                let_go_at = Some(k);
            }
        }
        assert!(
            let_go_at.is_some(),
            "a pin lifted past its shape within the settling is let go"
        );
        assert!(
            !area.sealed_under_push(1),
            "a pin back at its shape is pushed by nothing"
        );
        // Without the rigid mode's limit nothing is ever sealed.
        let mut other = HotArea::new(2);
        other.hot[1] = true;
        for k in 0..300 {
            let h = 0.02 - 20e-6 * k as f64;
            other.observe(&[0.02, h], s.dt);
            other.hold(
                &[0.02, h],
                &target,
                &lines,
                &s,
                &[0.0, 1.0],
                &valid,
                None,
                &mut open,
                &mut out,
            );
            assert!(open[1]);
        }
    }

    #[test]
    fn holding_serves_the_hot_column_and_releases_when_calm() {
        let s = settings();
        let target = [0.02, 0.02];
        let mut area = HotArea::new(2);
        area.hot[1] = true;
        feed(&mut area, 200, |_| [0.02, 0.015]);
        let mut out = Commands::safe(1, 2);
        let mut open = [false; 2];
        let lines = [THESIS_DUTY_LINE; 2];
        let (no_force, valid) = ([0.0; 2], [true; 2]);
        assert!(!area.hold(
            &[0.02, 0.015],
            &target,
            &lines,
            &s,
            &no_force,
            &valid,
            None,
            &mut open,
            &mut out
        ));
        assert_eq!(open, [false, true], "only the hot column opens");
        assert!(
            out.row_duty[0] > 0.5,
            "the row lifts the pushed pin: {}",
            out.row_duty[0]
        );
        // Back at the shape but still pressed: held, however long.
        feed(&mut area, 200, |_| target);
        let pressed = [0.0, 0.5];
        let held = (0..500).all(|_| {
            !area.hold(
                &target, &target, &lines, &s, &pressed, &valid, None, &mut open, &mut out,
            )
        });
        assert!(held, "a pin held at the shape against a push stays hot");
        // Let go: released after 300 ms of calm.
        let released = (0..400).any(|_| {
            area.hold(
                &target, &target, &lines, &s, &no_force, &valid, None, &mut open, &mut out,
            )
        });
        assert!(released);
        assert_eq!(open, [false, false]);
        assert!(area.hot.iter().all(|&h| !h));
    }
}
