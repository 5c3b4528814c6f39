//! The surface level: showing a whole shape through the matrix drive (thesis 7.3).
//!
//! Row valves drive rows; column valves open or seal whole columns. A refresh therefore works
//! column group by column group: open the group's adapters, drive every row to the group's
//! targets, and seal before moving on ([`refresh`]). On a displayed surface the hot-area
//! processor ([`hot_area`]) finds a touch and serves the touched pins.
//!
//! * [`Schedule::ColumnByColumn`] — the thesis' method: one column at a time under P control
//!   (eq. 3.14); settled when every pin of the column is within ±0.5 mm for 50 ms; seal, wait
//!   for the adapters, open the next column, wait again.
//! * [`Schedule::Grouped`] — ours, within the same valve constraints: columns whose pins agree
//!   row by row are refreshed together, the P law adds the pin's dead-band offset, a group is
//!   done when its pins are within tolerance for 10 ms, sealing one group and opening the next
//!   is one command, and a final check pass redoes any column left outside the tolerance.
//!
//! A displayed shape keeps: sealed pins sink with the leak, so while nothing touches the
//! surface, a column whose pins' slow average drifted past `maintain_threshold_m` from their
//! targets for `DRIFT_CONFIRM_S`, slower than `DRIFT_RATE_MAX_M_PER_S` (a pin sinking
//! faster is being pressed, which is the hot-area processor's), is refreshed on its own (a
//! maintenance pass of the grouped schedule over the drifted columns only).
//!
//! A displayed surface can also push one pin up through the supply line
//! ([`SurfaceCommand::Push`]): the remote end of a link presses what is on that pin with a
//! force set by the line's pressure, and reads what it pressed from where the pin stops
//! (see [`PushLimits`]).
//!
//! Safety: targets are checked against the stroke; a column is open only while its rows are
//! under control or their valves are closed (duty 0 during every switch); a refresh that does
//! not settle within its time-out moves on with the pins where they are. While the surface
//! shows a shape, refreshes it or serves a hot area it owns the valves
//! ([`crate::stage::Signals::valves_owned`]); otherwise the cell level's commands pass.

pub mod hot_area;
pub mod refresh;

use crate::cell::feedforward::DutyLine;
use crate::params::DeviceFile;
use crate::stage::{check_index, finite_in, ChannelHandle, Channels, LoopEvent, Rejected, Stage, Tick};
use hot_area::HotArea;
use refresh::{Phase, Refresh};

/// Commands of the surface level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SurfaceCommand {
    /// The target height of one pin, m (taken by the next `Refresh`).
    DisplayTarget {
        /// Pin index (row-major).
        pin: usize,
        /// Height, m.
        height: f64,
    },
    /// Open `column` in phase `phase` of the plan of the next [`Schedule::Planned`] refresh.
    PlanOpen {
        /// Phase, 0-based, below [`MAX_PLAN_PHASES`].
        phase: usize,
        /// Column index.
        column: usize,
    },
    /// In phase `phase` of the plan, move the open pins of `row` by `move_m` (m, up positive).
    PlanMove {
        /// Phase, 0-based, below [`MAX_PLAN_PHASES`].
        phase: usize,
        /// Row index.
        row: usize,
        /// How far the row's open pins move in the phase, m.
        move_m: f64,
    },
    /// Start a surface refresh to the display targets with a schedule.
    Refresh {
        /// How the columns are scheduled.
        schedule: Schedule,
    },
    /// Push pin `pin` up with `force_n` on whatever is on it (N, net of the pin's weight, its
    /// top chamber's load and its friction while it rises), through the supply line's pressure:
    /// its column alone open, its row valve open to the line once the line is at the pressure
    /// asked. It needs a shape on display ([`Rejected::NotDisplayed`]), takes effect once the
    /// shape is at rest (after a refresh in progress) and lasts until
    /// [`SurfaceCommand::EndPush`], a push of another pin (another force for the same pin
    /// only changes the pressure), a refresh, STOP ALL, or a failure: the pump lost, or the line
    /// not within [`PUSH_LINE_TOLERANCE_PA`] of the pressure within [`PUSH_OPEN_TIMEOUT_S`]
    /// (the pin's column is then refreshed back, and [`crate::stage::Signals::push_failed`] says so). While
    /// it lasts the hot-area processor and the maintenance passes are off: the pin is the
    /// push's.
    Push {
        /// Pin index (row-major).
        pin: usize,
        /// The force on what the pin presses, N (0 … [`PushLimits::max_force_n`]).
        force_n: f64,
    },
    /// End a push: the line goes back to what it did before (its regulator, or a supply
    /// profile in progress) and the pushed pin's column is refreshed back to the shape.
    EndPush,
}

/// How a push turns a force into the line's pressure (from the device file's nominal pin).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PushLimits {
    /// Piston area on the supply side, m².
    pub bottom_area_m2: f64,
    /// The load the line holds on a pin at rest: its weight and its top chamber's return
    /// pressure, N.
    pub top_load_n: f64,
    /// The pin's Coulomb friction, N (a rising pin loses it).
    pub friction_n: f64,
    /// The line's range, Pa gauge: what holds the pins … the pump's.
    pub min_pa: f64,
    /// See `min_pa`.
    pub max_pa: f64,
    /// A sealed pin's stiffness, N/m: the trapped oil and the sealed adapter's compliance
    /// (`A1² / C1,sealed`), what a sealed column resists a push with.
    pub sealed_stiffness_n_per_m: f64,
}

impl PushLimits {
    /// The limits of a device file's nominal pin and supply line.
    pub fn for_device(file: &DeviceFile) -> Self {
        let pin = crate::physics::PinModel::nominal(file);
        Self {
            bottom_area_m2: file.pin.bottom_area_m2,
            top_load_n: pin.rest_pressure() * file.pin.bottom_area_m2,
            friction_n: file.pin.coulomb_friction_n,
            min_pa: file.supply_line.holding_pressure_pa,
            max_pa: file.supply.supply_pressure_pa,
            sealed_stiffness_n_per_m: file.pin.bottom_area_m2.powi(2) / pin.c1_sealed,
        }
    }

    /// The line pressure that pushes with `force_n`, Pa gauge (within the line's range).
    pub fn pressure_for(&self, force_n: f64) -> f64 {
        ((force_n + self.top_load_n + self.friction_n) / self.bottom_area_m2).clamp(self.min_pa, self.max_pa)
    }

    /// The largest force a push can ask, N: at the pump's pressure less the tolerance the
    /// line must come within before the row valve opens.
    pub fn max_force_n(&self) -> f64 {
        ((self.max_pa - PUSH_LINE_TOLERANCE_PA) * self.bottom_area_m2 - self.top_load_n - self.friction_n).max(0.0)
    }

    /// The force up the line at `line_pa` puts on a pin beyond what holds it at rest, N
    /// (friction not taken off).
    pub fn force_at(&self, line_pa: f64) -> f64 {
        line_pa * self.bottom_area_m2 - self.top_load_n
    }
}

/// A push's row valve opens once the line is within this of the pressure asked, Pa (the pin
/// must not see the pump's pressure on the way down to it).
pub const PUSH_LINE_TOLERANCE_PA: f64 = 2.0e3;
/// A push whose line has not come to its pressure within this ends, s (the supply line
/// settles a step in ≈0.1–0.3 s).
pub const PUSH_OPEN_TIMEOUT_S: f64 = 2.0;

/// A push in progress.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Push {
    pin: usize,
    pressure_pa: f64,
    /// Ticks since the push took effect (its column switching first).
    ticks: u64,
    /// Whether its row valve is open to the line.
    open: bool,
}

/// How a refresh schedules the columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Schedule {
    /// The thesis' column-by-column method.
    ColumnByColumn = 0,
    /// Agreeing columns together, dead-band-compensated P, pipelined switching.
    Grouped = 1,
    /// Gradual: [`GRADUAL_PASSES`] intermediate surfaces, each pin moving the same fraction
    /// of its way every pass (a smoother picture, every pin always on its way), each pass a
    /// grouped refresh.
    Gradual = 2,
    /// Approximate-gradual: every pass moves each pin by the same step (a
    /// [`GRADUAL_PASSES`]th of the largest move) or what is left of its way, so that pins of
    /// a row with the same way to go agree and more columns are grouped.
    ApproximateGradual = 3,
    /// A plan given phase by phase ([`SurfaceCommand::PlanOpen`], [`SurfaceCommand::PlanMove`]),
    /// for example the best plan of the matrix bound: each phase opens its set of columns at
    /// once and moves each row's open pins by the row's amount (every row driven on the mean
    /// error of its open pins); a grouped refresh to the shape then corrects what the phases
    /// left (pins share a row's flow unequally). The plan is used once.
    Planned = 4,
}

/// Most phases a planned refresh can have.
pub const MAX_PLAN_PHASES: usize = 32;

/// Intermediate surfaces of the gradual schedules.
pub const GRADUAL_PASSES: usize = 4;

impl Schedule {
    /// Whether the schedule goes through intermediate surfaces.
    pub fn is_gradual(self) -> bool {
        matches!(self, Schedule::Gradual | Schedule::ApproximateGradual)
    }
}

/// Time constant of the slow average a maintenance pass judges drift on, s (the sensor's
/// 0.1 mm noise and 0.25 mm counts average out; the leak's few µm/s do not).
const DRIFT_AVERAGE_S: f64 = 0.5;
/// How long a column must look drifted before it is refreshed, s.
const DRIFT_CONFIRM_S: f64 = 0.2;
/// A pin whose slow average moves faster than this is being pressed or moved, not drifting,
/// m/s: the leak sinks a sealed pin a few µm/s (tens at ten times the device file's leak), the
/// slowest press a person makes some 500 µm/s (which is the hot-area processor's to take).
const DRIFT_RATE_MAX_M_PER_S: f64 = 1e-4;
/// The drift rate is measured over this long, s.
const DRIFT_RATE_S: f64 = 0.2;

/// Settings of the refresh and of the hot-area processor's hold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefreshSettings {
    /// Settling tolerance, m (±0.5 mm in the thesis).
    pub tolerance_m: f64,
    /// P gain of the grouped schedule, duty per m.
    pub kp: f64,
    /// P gain of the thesis' column-by-column schedule, duty per m.
    pub kp_column: f64,
    /// Duty limit.
    pub duty_limit: f64,
    /// Adapter switching time to wait for, s.
    pub switching_s: f64,
    /// Give up on a group after this long, s.
    pub timeout_s: f64,
    /// Loop period, s.
    pub dt: f64,
    /// Stroke, m.
    pub stroke_m: f64,
    /// Drift of a displayed column that calls for its maintenance pass, m (0: never).
    pub maintain_threshold_m: f64,
}

impl RefreshSettings {
    /// The settings of a device file's `[control]` section, at loop period `dt`.
    pub fn for_device(file: &DeviceFile, dt: f64) -> Self {
        let k = &file.control;
        Self {
            tolerance_m: k.refresh_tolerance_m,
            kp: k.refresh_kp_per_m,
            kp_column: k.column_refresh_kp_per_m,
            duty_limit: k.duty_limit,
            switching_s: file.adapter.switching_time_s,
            timeout_s: k.refresh_timeout_s,
            dt,
            stroke_m: file.pin.stroke_m,
            maintain_threshold_m: k.maintain_threshold_m,
        }
    }
}

/// Check one display target: a finite height within the stroke.
pub fn check_display_target(height: f64, stroke_m: f64) -> Result<f64, Rejected> {
    finite_in("display height (m)", height, 0.0, stroke_m)
}

/// The duty at which a pin starts to move towards an error of this sign (its dead band).
fn dead_band_offset(error: f64, line: &DutyLine) -> f64 {
    if error > 0.0 {
        line.up_offset
    } else {
        -line.down_offset
    }
}

/// The surface stage: the refresh and the hot-area processor over one shape.
pub struct SurfaceStage {
    rows: usize,
    cols: usize,
    settings: RefreshSettings,
    lines: Vec<DutyLine>,
    target: Vec<f64>,
    open: Vec<bool>,
    /// Whether a shape is on display (the hot-area processor watches it).
    displayed: bool,
    /// A refresh interrupted by a touch, resumed after it.
    interrupted: bool,
    refresh: Refresh,
    hot_area: HotArea,
    /// A gradual refresh: its schedule, the heights it started from, the pass under way
    /// (1-based) and that pass's targets (what the grouped passes refresh to).
    gradual: Option<Schedule>,
    /// The plan of the next (or the running) planned refresh: per phase which columns open
    /// (`cols` each) and each row's move (`rows` each), m; phases given; whether a planned
    /// refresh is running (its pass `k` ≤ `plan_phases` is phase `k − 1`, the one after them
    /// the correction).
    plan_open: Vec<bool>,
    plan_move: Vec<f64>,
    plan_phases: usize,
    planned: bool,
    start: Vec<f64>,
    pass: usize,
    pass_target: Vec<f64>,
    /// Slow average of the measured heights, m (what drift is judged on), and per column
    /// whether it drifted; ticks the drift has lasted; maintenance passes started.
    drift_mean: Vec<f64>,
    /// The slow average as it was at the start of the current rate span, and its rate over
    /// the last span, m/s.
    drift_anchor: Vec<f64>,
    drift_rate: Vec<f64>,
    drifted: Vec<bool>,
    drift_ticks: u64,
    /// Ticks the displayed shape has been at rest (no refresh, no touch).
    rest_ticks: u64,
    maintenances: u64,
    /// `display_target_m` (NaN when no shape is shown), `hot_area` (1 inside) and
    /// `hot_area_weight_m` (how far each hot pin is pushed, for the centroid).
    target_channel: ChannelHandle,
    hot_channel: ChannelHandle,
    /// `touch_sensed`: 1 where the stage takes a finger to be on the pin (the hot area or a
    /// light touch on a sealed pin).
    touch_channel: ChannelHandle,
    weight_channel: ChannelHandle,
    /// `sealed_under_push`: 1 where the rigid mode's hold keeps a hot pin sealed under a push
    /// the line cannot hold.
    sealed_channel: ChannelHandle,
    /// How a push asks the line (none: pushes are not taken), the push in progress, and
    /// `push_force_n` (the line's force on the pushed pin beyond what holds it, N, once its
    /// row valve is open; NaN elsewhere and otherwise).
    push_limits: Option<PushLimits>,
    push: Option<Push>,
    push_channel: ChannelHandle,
    /// This tick's heights as the stage judges them: the sensors', with each disabled pin on
    /// its target (sized once; taken and put back every tick).
    readings: Vec<f64>,
}

impl SurfaceStage {
    /// A surface stage for a `rows × cols` device with the pins' duty lines.
    pub fn new(
        rows: usize,
        cols: usize,
        settings: RefreshSettings,
        lines: Vec<DutyLine>,
        channels: &mut Channels,
    ) -> Self {
        let pins = rows * cols;
        Self {
            rows,
            cols,
            settings,
            lines,
            target: vec![0.0; pins],
            open: vec![false; cols],
            displayed: false,
            interrupted: false,
            refresh: Refresh::new(cols),
            hot_area: HotArea::new(pins),
            gradual: None,
            plan_open: vec![false; MAX_PLAN_PHASES * cols],
            plan_move: vec![0.0; MAX_PLAN_PHASES * rows],
            plan_phases: 0,
            planned: false,
            start: vec![0.0; pins],
            pass: 0,
            pass_target: vec![0.0; pins],
            readings: vec![0.0; pins],
            drift_mean: vec![0.0; pins],
            drift_anchor: vec![0.0; pins],
            drift_rate: vec![f64::INFINITY; pins],
            drifted: vec![false; cols],
            drift_ticks: 0,
            rest_ticks: 0,
            maintenances: 0,
            target_channel: channels.register("display_target_m", f64::NAN),
            hot_channel: channels.register("hot_area", 0.0),
            touch_channel: channels.register("touch_sensed", 0.0),
            sealed_channel: channels.register("sealed_under_push", 0.0),
            weight_channel: channels.register("hot_area_weight_m", 0.0),
            push_limits: None,
            push: None,
            push_channel: channels.register("push_force_n", f64::NAN),
        }
    }

    /// Take pushes ([`SurfaceCommand::Push`]) with these limits.
    pub fn with_push(mut self, limits: PushLimits) -> Self {
        self.push_limits = Some(limits);
        self
    }

    /// End a push: the pushed pin's column is refreshed back to the shape (if a shape is on
    /// display and no refresh runs).
    fn end_push(&mut self) {
        let Some(push) = self.push.take() else {
            return;
        };
        if push.ticks > 0 && self.displayed && self.refresh.phase == Phase::Idle {
            self.drifted.fill(false);
            self.drifted[push.pin % self.cols] = true;
            self.refresh.request_columns(Schedule::Grouped, &self.drifted);
        }
    }

    /// A shape on display holds: every row valve closed, every column sealed.
    fn seal(&mut self, tick: &mut Tick<'_>) {
        tick.commands.row_duty.fill(0.0);
        tick.commands.column_open.fill(false);
        self.open.fill(false);
        tick.signals.valves_owned = true;
    }

    /// Whether the push in progress must end: the pump is lost, or the line has not come to
    /// the push's pressure within [`PUSH_OPEN_TIMEOUT_S`].
    fn push_cannot_go_on(&self, tick: &Tick<'_>) -> bool {
        let Some(push) = self.push else {
            return false;
        };
        let late = !push.open && push.ticks >= (PUSH_OPEN_TIMEOUT_S / self.settings.dt).round() as u64;
        tick.signals.supply_lost || late
    }

    /// Push the pin: its column alone open, its row valve open to the line once the line is at
    /// the pressure asked, every other valve closed.
    fn drive_push(&mut self, tick: &mut Tick<'_>) {
        let Some(push) = self.push.as_mut() else {
            return;
        };
        let (row, col) = (push.pin / self.cols, push.pin % self.cols);
        push.ticks += 1;
        let line = tick.signals.line_pressure_pa;
        let switched = push.ticks as f64 * self.settings.dt >= self.settings.switching_s;
        if switched && line.is_finite() && (line - push.pressure_pa).abs() < PUSH_LINE_TOLERANCE_PA {
            push.open = true;
        }
        let out = &mut *tick.commands;
        out.row_duty.fill(0.0);
        if push.open {
            out.row_duty[row] = self.settings.duty_limit;
        }
        self.open.fill(false);
        self.open[col] = true;
        out.column_open.copy_from_slice(&self.open);
        tick.signals.supply_request_pa = push.pressure_pa;
        tick.signals.supply_request_thesis = false;
        tick.signals.valves_owned = true;
        // The line's force is the pin's once its row valve is open to it.
        if let (Some(limits), true) = (self.push_limits, push.open) {
            tick.channels.get_mut(self.push_channel)[push.pin] = limits.force_at(line);
        }
    }

    /// Hot areas detected since the stage started.
    pub fn touches(&self) -> u64 {
        self.hot_area.touches
    }

    /// Ticks the last completed refresh took.
    pub fn last_refresh_ticks(&self) -> u64 {
        self.refresh.last_refresh_ticks
    }

    /// Refreshes completed (maintenance passes included).
    pub fn refreshes(&self) -> u64 {
        self.refresh.refreshes
    }

    /// Fill the current pass's targets of a gradual refresh from its start and the shape.
    fn set_pass_target(&mut self) {
        let k = self.pass.min(GRADUAL_PASSES) as f64 / GRADUAL_PASSES as f64;
        let largest = self
            .start
            .iter()
            .zip(&self.target)
            .fold(0.0f64, |m, (s, t)| m.max((t - s).abs()));
        let step = k * largest;
        let approximate = self.gradual == Some(Schedule::ApproximateGradual);
        for ((p, &s), &t) in self.pass_target.iter_mut().zip(&self.start).zip(&self.target) {
            *p = if self.pass >= GRADUAL_PASSES {
                t
            } else if approximate {
                s + (t - s).clamp(-step, step)
            } else {
                s + k * (t - s)
            };
        }
    }

    /// Add the current phase's moves to the pass targets (each phase's targets are the last
    /// phase's, its open columns moved by their rows' amounts).
    fn set_phase_target(&mut self) {
        let k = self.pass - 1;
        let stroke = self.settings.stroke_m;
        for r in 0..self.rows {
            let d = self.plan_move[k * self.rows + r];
            for c in 0..self.cols {
                if self.plan_open[k * self.cols + c] {
                    let i = r * self.cols + c;
                    self.pass_target[i] = (self.pass_target[i] + d).clamp(0.0, stroke);
                }
            }
        }
    }

    /// Forget the plan of a planned refresh that is running: a new plan command starts a new
    /// plan (the running refresh stops after its present phase, and the display that gives the
    /// plan restarts it), and another refresh supersedes it.
    fn drop_running_plan(&mut self) {
        if self.planned {
            self.end_plan();
        }
    }

    /// Forget the plan (used, or its refresh stopped).
    fn end_plan(&mut self) {
        self.planned = false;
        self.plan_phases = 0;
        self.plan_open.fill(false);
        self.plan_move.fill(0.0);
    }

    /// Maintenance passes started since the stage started.
    pub fn maintenances(&self) -> u64 {
        self.maintenances
    }

    /// Follow the slow average of the heights; on a displayed shape at rest, start a
    /// maintenance pass over the columns that drifted. Returns whether one started.
    fn watch_drift(&mut self, heights: &[f64], resting: bool) -> bool {
        let s = self.settings;
        if !resting || s.maintain_threshold_m <= 0.0 {
            // Moving pins are not drift: the watch starts over when they come to rest.
            self.drift_ticks = 0;
            self.rest_ticks = 0;
            return false;
        }
        if self.rest_ticks == 0 {
            // A new rest: the average starts from the pins where they stopped, and no rate is
            // known until it has caught up (once per rest, not every tick of a refresh).
            self.drift_mean.copy_from_slice(&self.hot_area.smoothed);
            self.drift_anchor.copy_from_slice(&self.hot_area.smoothed);
            self.drift_rate.fill(f64::INFINITY);
        }
        let a = (s.dt / DRIFT_AVERAGE_S).min(1.0);
        for (m, &h) in self.drift_mean.iter_mut().zip(heights) {
            *m += a * (h - *m);
        }
        self.rest_ticks += 1;
        let span = (DRIFT_RATE_S / s.dt).round().max(1.0) as u64;
        if self.rest_ticks % span == 0 {
            // The rate is judged only once the average has caught up with where the pins stopped.
            let caught_up = self.rest_ticks as f64 * s.dt > 3.0 * DRIFT_AVERAGE_S;
            for ((rate, anchor), &m) in self
                .drift_rate
                .iter_mut()
                .zip(&mut self.drift_anchor)
                .zip(&self.drift_mean)
            {
                *rate = if caught_up {
                    (m - *anchor) / DRIFT_RATE_S
                } else {
                    f64::INFINITY
                };
                *anchor = m;
            }
        }
        let mut any = false;
        for c in 0..self.cols {
            let drifted = (0..self.rows).any(|r| {
                let i = r * self.cols + c;
                (self.drift_mean[i] - self.target[i]).abs() > s.maintain_threshold_m
                    && self.drift_rate[i].abs() < DRIFT_RATE_MAX_M_PER_S
            });
            // A column with a finger on it is left alone: the finger's sink is no drift.
            let off = drifted && !(0..self.rows).any(|r| self.hot_area.touch_sensed(r * self.cols + c));
            self.drifted[c] = off;
            any |= off;
        }
        self.drift_ticks = if any { self.drift_ticks + 1 } else { 0 };
        if (self.drift_ticks as f64) * s.dt < DRIFT_CONFIRM_S {
            return false;
        }
        self.drift_ticks = 0;
        self.maintenances += 1;
        self.refresh.request_columns(Schedule::Grouped, &self.drifted);
        true
    }

    /// Publish the target, the hot area and its weights (channels and signals).
    fn publish(&self, tick: &mut Tick<'_>) {
        let showing = self.displayed || self.refresh.phase != Phase::Idle;
        let signals = &mut *tick.signals;
        let [target_out, hot_out, touch_out, weight_out, sealed_out] = tick.channels.get_many_mut([
            self.target_channel,
            self.hot_channel,
            self.touch_channel,
            self.weight_channel,
            self.sealed_channel,
        ]);
        let mut touched = false;
        for i in 0..self.target.len() {
            let left_out = signals.disabled[i];
            let target = if showing && !left_out { self.target[i] } else { f64::NAN };
            let hot = self.hot_area.hot[i] && !left_out;
            target_out[i] = target;
            hot_out[i] = if hot { 1.0 } else { 0.0 };
            let sensed = self.hot_area.touch_sensed(i) && !left_out;
            touch_out[i] = if sensed { 1.0 } else { 0.0 };
            signals.touch_sensed[i] = sensed;
            weight_out[i] = self.hot_area.weight(i, self.target[i]);
            signals.display_target[i] = target;
            signals.hot[i] = hot;
            sealed_out[i] = if hot && self.hot_area.sealed_under_push(i) {
                1.0
            } else {
                0.0
            };
            touched |= hot;
        }
        signals.touched = touched;
    }

    /// Serve the hot area; when it is released, resume an interrupted refresh or go idle.
    fn hold(&mut self, heights: &[f64], tick: &mut Tick<'_>) {
        let out = &mut *tick.commands;
        let signals = &*tick.signals;
        out.row_duty.fill(0.0);
        // Rigid: what the line holds on a pin, at its pressure (its full pressure before the
        // supply stage has measured it).
        let line_holds_n = match (signals.seal_overpushed, self.push_limits) {
            (true, Some(limits)) => {
                let line = signals.line_pressure_pa;
                let line = if line.is_finite() { line } else { limits.max_pa };
                Some(limits.force_at(line) + limits.friction_n)
            }
            _ => None,
        };
        let released = self.hot_area.hold(
            heights,
            &self.target,
            &self.lines,
            &self.settings,
            &signals.force,
            &signals.force_valid,
            line_holds_n,
            &mut self.open,
            out,
        );
        if released {
            // Pins the touch moulded but could not drive (sealed columns) are refreshed now.
            let tolerance = self.settings.tolerance_m;
            let off_shape =
                (0..self.target.len()).any(|i| (self.target[i] - self.hot_area.smoothed[i]).abs() > tolerance);
            let interrupted = std::mem::take(&mut self.interrupted);
            self.refresh.phase = if interrupted || off_shape {
                Phase::Planning
            } else {
                Phase::Idle
            };
        }
        out.column_open.copy_from_slice(&self.open);
        tick.signals.valves_owned = true;
    }
}

impl Stage for SurfaceStage {
    type Command = SurfaceCommand;

    fn name(&self) -> &'static str {
        "surface"
    }

    fn accept(&mut self, command: &SurfaceCommand) -> Result<(), Rejected> {
        match *command {
            SurfaceCommand::DisplayTarget { pin, height } => {
                let pin = check_index(pin, self.target.len())?;
                self.target[pin] = check_display_target(height, self.settings.stroke_m)?;
            }
            SurfaceCommand::PlanOpen { phase, column } => {
                let phase = check_index(phase, MAX_PLAN_PHASES)?;
                let column = check_index(column, self.cols)?;
                self.drop_running_plan();
                self.plan_open[phase * self.cols + column] = true;
                self.plan_phases = self.plan_phases.max(phase + 1);
            }
            SurfaceCommand::PlanMove { phase, row, move_m } => {
                let phase = check_index(phase, MAX_PLAN_PHASES)?;
                let row = check_index(row, self.rows)?;
                let stroke = self.settings.stroke_m;
                let move_m = finite_in("planned move (m)", move_m, -stroke, stroke)?;
                self.drop_running_plan();
                self.plan_move[phase * self.rows + row] = move_m;
                self.plan_phases = self.plan_phases.max(phase + 1);
            }
            SurfaceCommand::Push { pin, force_n } => {
                let limits = self.push_limits.ok_or(Rejected::Unsupported)?;
                let pin = check_index(pin, self.target.len())?;
                let force_n = finite_in("push force (N)", force_n, 0.0, limits.max_force_n())?;
                if !self.displayed && self.refresh.phase == Phase::Idle {
                    return Err(Rejected::NotDisplayed);
                }
                let pressure_pa = limits.pressure_for(force_n);
                match self.push.as_mut() {
                    // The same pin, another force: the line follows, the valves stay.
                    Some(push) if push.pin == pin => push.pressure_pa = pressure_pa,
                    _ => {
                        self.end_push();
                        self.push = Some(Push {
                            pin,
                            pressure_pa,
                            ticks: 0,
                            open: false,
                        });
                    }
                }
            }
            SurfaceCommand::EndPush => self.end_push(),
            SurfaceCommand::Refresh { schedule } => {
                if schedule == Schedule::Planned && (self.plan_phases == 0 || self.planned) {
                    return Err(Rejected::NoPlan);
                }
                // A refresh ends a push (its column is refreshed with the rest).
                self.push = None;
                self.drop_running_plan();
                self.displayed = false;
                self.interrupted = false;
                self.hot_area.clear();
                self.hot_area.settled_pin.fill(false);
                self.open.fill(false);
                // A gradual refresh is a sequence of grouped passes (started at planning).
                self.gradual = schedule.is_gradual().then_some(schedule);
                self.planned = schedule == Schedule::Planned;
                self.pass = 0;
                if self.planned {
                    self.refresh.request_phase(&self.plan_open[..self.cols]);
                } else {
                    let inner = if schedule.is_gradual() {
                        Schedule::Grouped
                    } else {
                        schedule
                    };
                    self.refresh.request(inner);
                }
            }
        }
        Ok(())
    }

    fn on_event(&mut self, event: LoopEvent) {
        match event {
            // STOP ALL, or direct control of valves or pins: the surface is off display, and any
            // refresh or hot area in progress ends (the valves are the safe state's, or the
            // direct commands').
            LoopEvent::StopAll | LoopEvent::DirectControl => {
                self.refresh.phase = Phase::Idle;
                self.interrupted = false;
                self.displayed = false;
                self.gradual = None;
                self.end_plan();
                self.push = None;
                self.open.fill(false);
                self.hot_area.clear();
            }
            LoopEvent::Reset => {}
        }
    }

    fn update(&mut self, tick: &mut Tick<'_>) {
        // A disabled pin reads as standing on its target: nothing refreshes, maintains, holds
        // or touches it. (Its row may still move it while that row serves another pin.)
        let mut readings = std::mem::take(&mut self.readings);
        readings.copy_from_slice(&tick.sensors.heights_m);
        for ((reading, &disabled), &target) in readings.iter_mut().zip(&tick.signals.disabled).zip(&self.target) {
            if disabled {
                *reading = target;
            }
        }
        self.update_on(&readings, tick);
        self.readings = readings;
    }

    fn busy(&self) -> bool {
        // A hot area is the user's, not a task to wait for; but a refresh it interrupted is
        // still to finish (it resumes when the touch ends): a display waits for it.
        !matches!(self.refresh.phase, Phase::Idle | Phase::Hot) || self.interrupted
    }
}

impl SurfaceStage {
    /// One tick on `heights`, the sensors' heights with the disabled pins on their targets.
    fn update_on(&mut self, heights: &[f64], tick: &mut Tick<'_>) {
        let s = self.settings;
        tick.signals.valves_owned = false;
        tick.signals.maintenance_started = false;
        tick.signals.push_failed = false;
        tick.channels.get_mut(self.push_channel).fill(f64::NAN);
        // Rest heights the haptic level moved (a moulded or yielded pin) become the shape.
        for (target, &moulded) in self.target.iter_mut().zip(&tick.signals.moulded_target) {
            if moulded.is_finite() {
                *target = moulded.clamp(0.0, s.stroke_m);
            }
        }
        self.hot_area.observe(heights, s.dt);
        let phase = self.refresh.phase;
        if phase != Phase::Idle || self.displayed {
            let signals = &*tick.signals;
            self.hot_area
                .watch_light(&signals.force, &signals.force_valid, &signals.connected, s.dt);
        }
        if phase == Phase::Idle && !self.displayed {
            self.publish(tick);
            return;
        }
        if phase == Phase::Idle && self.push.is_some() {
            self.publish(tick);
            if self.push_cannot_go_on(tick) {
                // This tick holds; from the next the pushed column is refreshed back.
                self.end_push();
                tick.signals.push_failed = true;
                self.seal(tick);
            } else {
                // The pushed pin is the push's: no hot area, no maintenance while it lasts.
                self.drive_push(tick);
                self.watch_drift(heights, false);
            }
            return;
        }
        if phase == Phase::Idle || phase == Phase::Hot {
            let (force, valid) = (&tick.signals.force, &tick.signals.force_valid);
            if self.hot_area.watch(&self.target, s.tolerance_m, force, valid) {
                if phase != Phase::Hot {
                    self.hot_area.begin();
                    self.refresh.phase = Phase::Hot;
                }
                // Published once, after the hold (nothing before it reads what is published).
                self.hold(heights, tick);
                self.publish(tick);
                self.watch_drift(heights, false);
                return;
            }
            // No pin is hot (the watch never cools one): what it changed publishes nothing.
            self.publish(tick);
            let maintain = phase == Phase::Idle && self.watch_drift(heights, true);
            tick.signals.maintenance_started = maintain;
            if phase == Phase::Idle && !maintain {
                self.seal(tick);
                return;
            }
        } else {
            self.publish(tick);
        }
        if self.refresh.phase != Phase::Idle {
            self.watch_drift(heights, false);
        }
        if self.refresh.phase == Phase::Planning {
            if (self.gradual.is_some() || self.planned) && self.pass == 0 {
                self.start.copy_from_slice(&self.hot_area.smoothed);
                self.pass_target.copy_from_slice(&self.start);
                self.pass = 1;
            }
            if self.gradual.is_some() {
                self.set_pass_target();
            } else if self.planned && self.pass <= self.plan_phases {
                self.set_phase_target();
            } else {
                self.pass_target.copy_from_slice(&self.target);
            }
            for ((pass, &target), &disabled) in self
                .pass_target
                .iter_mut()
                .zip(&self.target)
                .zip(&tick.signals.disabled)
            {
                if disabled {
                    *pass = target;
                }
            }
            self.refresh.skip_columns_on_target(
                &self.pass_target,
                &self.hot_area.smoothed,
                &self.hot_area.sink_rate,
                self.rows,
                s.tolerance_m,
                &mut self.hot_area.settled_pin,
            );
            self.refresh.plan(&self.pass_target, heights, self.rows, s.tolerance_m);
            self.refresh.begin_group(&mut self.open);
        }
        // During a refresh, a touch on the columns already done halts it (thesis 7.3.2).
        if self.refresh.phase != Phase::Opening {
            let done = self.refresh.done_columns();
            if self
                .hot_area
                .touched_in(done, self.rows, self.cols, &self.pass_target, s.tolerance_m)
            {
                self.interrupted = true;
                self.hot_area.touches += 1;
                self.refresh.phase = Phase::Hot;
                self.hold(heights, tick);
                return;
            }
        }
        let finished = self.refresh.step(
            &s,
            &self.pass_target,
            heights,
            &self.hot_area.smoothed,
            &self.hot_area.sink_rate,
            &self.lines,
            &mut self.hot_area.settled_pin,
            &mut self.open,
            &mut tick.commands.row_duty,
        );
        if finished && self.gradual.is_some() && self.pass < GRADUAL_PASSES {
            // On to the next intermediate surface.
            self.pass += 1;
            self.refresh.request(Schedule::Grouped);
        } else if finished && self.planned && self.pass < self.plan_phases {
            // On to the plan's next phase.
            self.pass += 1;
            let k = self.pass - 1;
            self.refresh
                .request_phase(&self.plan_open[k * self.cols..(k + 1) * self.cols]);
        } else if finished && self.planned && self.pass == self.plan_phases {
            // The correction: a grouped refresh to the shape (columns on it are left out).
            self.pass += 1;
            self.refresh.request(Schedule::Grouped);
        } else if finished {
            self.end_plan();
            self.gradual = None;
            self.displayed = true;
        }
        tick.commands.column_open.copy_from_slice(&self.open);
        tick.signals.valves_owned = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cell::feedforward::THESIS_DUTY_LINE;

    fn settings() -> RefreshSettings {
        RefreshSettings::for_device(&crate::params::DeviceFile::gt_5x5(), 1e-3)
    }

    #[test]
    fn agreeing_columns_are_grouped_and_the_thesis_schedule_is_not() {
        let mut r = Refresh::new(4);
        // Columns 0 and 2 agree in every row, 1 and 3 too.
        let target = [0.01, 0.02, 0.01, 0.02, 0.03, 0.04, 0.03, 0.04];
        r.request(Schedule::Grouped);
        r.plan(&target, &[0.0; 8], 2, 0.5e-3);
        assert_eq!(r.groups, 2);
        assert_eq!(&r.order[..], &[0, 2, 1, 3]);
        r.request(Schedule::ColumnByColumn);
        r.plan(&target, &[0.0; 8], 2, 0.5e-3);
        assert_eq!(r.groups, 4);
        // Present heights that differ split a group even when the targets agree.
        r.request(Schedule::Grouped);
        r.plan(&target, &[0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0], 2, 0.5e-3);
        assert_eq!(r.groups, 3);
    }

    #[test]
    fn bad_targets_are_rejected_and_a_refresh_is_busy_until_planned_and_done() {
        let mut channels = Channels::new(2);
        let mut s = SurfaceStage::new(1, 2, settings(), vec![THESIS_DUTY_LINE; 2], &mut channels);
        assert!(s
            .accept(&SurfaceCommand::DisplayTarget { pin: 2, height: 0.01 })
            .is_err());
        assert!(s
            .accept(&SurfaceCommand::DisplayTarget { pin: 0, height: 0.1 })
            .is_err());
        let nan = SurfaceCommand::DisplayTarget {
            pin: 0,
            height: f64::NAN,
        };
        assert!(matches!(s.accept(&nan), Err(Rejected::OutOfRange { .. })));
        assert!(!s.busy());
        s.accept(&SurfaceCommand::Refresh {
            schedule: Schedule::Grouped,
        })
        .unwrap();
        assert!(s.busy());
        assert_eq!(s.refresh.phase, Phase::Planning);
    }

    /// One tick of a surface stage with the line at `line` Pa: the row duties, the open columns
    /// and the line pressure asked.
    fn tick_surface(
        s: &mut SurfaceStage,
        sensors: &crate::io::Sensors,
        signals: &mut crate::stage::Signals,
        channels: &mut Channels,
        line: f64,
    ) -> (Vec<f64>, Vec<bool>, f64) {
        let mut commands = crate::io::Commands::safe(s.rows, s.cols);
        signals.line_pressure_pa = line;
        // As the pipeline does before every tick.
        signals.supply_request_pa = f64::NAN;
        let mut tick = Tick {
            sensors,
            signals,
            channels,
            commands: &mut commands,
            pool: &crate::parallel::ForkJoin::serial(),
        };
        s.update(&mut tick);
        let request = tick.signals.supply_request_pa;
        (commands.row_duty, commands.column_open, request)
    }

    /// A 2×3 stage with pushes, a 20 mm plane on display, and its sensors and signals.
    fn pushing_stage() -> (
        SurfaceStage,
        Channels,
        crate::io::Sensors,
        crate::stage::Signals,
        PushLimits,
    ) {
        let limits = PushLimits::for_device(&crate::params::DeviceFile::gt_5x5());
        let mut channels = Channels::new(6);
        let mut s = SurfaceStage::new(2, 3, settings(), vec![THESIS_DUTY_LINE; 6], &mut channels).with_push(limits);
        s.target.fill(0.02);
        s.displayed = true;
        let mut sensors = crate::io::Sensors::new(6);
        sensors.heights_m.fill(0.02);
        (s, channels, sensors, crate::stage::Signals::new(2, 3), limits)
    }

    #[test]
    fn a_push_opens_its_pins_column_and_row_to_the_line_once_the_line_is_at_its_pressure() {
        let (mut s, mut channels, mut sensors, mut signals, limits) = pushing_stage();
        let push = SurfaceCommand::Push { pin: 4, force_n: 0.3 };
        // Without limits (a stage built without them) a push is not taken.
        let mut bare_channels = Channels::new(6);
        let mut bare = SurfaceStage::new(2, 3, settings(), vec![THESIS_DUTY_LINE; 6], &mut bare_channels);
        assert_eq!(bare.accept(&push), Err(Rejected::Unsupported));
        for bad in [f64::NAN, -0.1, limits.max_force_n() + 0.01] {
            let cmd = SurfaceCommand::Push { pin: 4, force_n: bad };
            assert!(matches!(s.accept(&cmd), Err(Rejected::OutOfRange { .. })), "{bad}");
        }
        assert!(s.accept(&SurfaceCommand::Push { pin: 6, force_n: 0.3 }).is_err());
        // Nothing on display: nothing to push against.
        s.displayed = false;
        assert_eq!(s.accept(&push), Err(Rejected::NotDisplayed));
        s.displayed = true;
        s.accept(&push).unwrap();
        let asked = limits.pressure_for(0.3);
        // The force, its pin's load and its friction over the piston: 0.3 N is ≈119 kPa here.
        let expected = (0.3 + limits.top_load_n + limits.friction_n) / limits.bottom_area_m2;
        assert!((asked - expected).abs() < 1e-9 && asked > limits.min_pa && asked < limits.max_pa);
        let handle = channels.find("push_force_n").unwrap();
        // The line still at the pump's pressure: the column opens, the row valve waits.
        for _ in 0..50 {
            let (duty, open, request) = tick_surface(&mut s, &sensors, &mut signals, &mut channels, limits.max_pa);
            assert_eq!((duty, open), (vec![0.0, 0.0], vec![false, true, false]));
            assert_eq!(request, asked);
            assert!(channels.get(handle).iter().all(|f| f.is_nan()));
        }
        // At the pressure asked (after the adapter's switching), the pin's row opens to it.
        let (duty, open, _) = tick_surface(&mut s, &sensors, &mut signals, &mut channels, asked + 500.0);
        assert_eq!(
            (duty, open),
            (vec![0.0, settings().duty_limit], vec![false, true, false])
        );
        let line_force = channels.get(handle)[4];
        assert!((line_force - ((asked + 500.0) * limits.bottom_area_m2 - limits.top_load_n)).abs() < 1e-12);
        assert!(channels
            .get(handle)
            .iter()
            .enumerate()
            .all(|(i, f)| i == 4 || f.is_nan()));
        // A hand pressing pin 1 5 mm down with 0.5 N: no hot area while pushing.
        sensors.heights_m[1] = 0.015;
        signals.force[1] = 0.5;
        signals.force_valid.fill(true);
        for _ in 0..200 {
            let (duty, open, _) = tick_surface(&mut s, &sensors, &mut signals, &mut channels, asked);
            assert_eq!(
                (duty, open),
                (vec![0.0, settings().duty_limit], vec![false, true, false])
            );
        }
        assert!(!s.hot_area.hot.iter().any(|&h| h));
        sensors.heights_m[1] = 0.02;
        signals.force[1] = 0.0;
        // The end: the line goes back to what it did, the pushed column alone is refreshed.
        s.accept(&SurfaceCommand::EndPush).unwrap();
        assert_eq!(s.refresh.phase, Phase::Planning);
        assert_eq!(&s.drifted[..], &[false, true, false]);
        let (_, _, request) = tick_surface(&mut s, &sensors, &mut signals, &mut channels, asked);
        assert!(request.is_nan() && s.push.is_none());
        // A refresh ends a push, and so does STOP ALL.
        s.refresh.phase = Phase::Idle;
        s.accept(&push).unwrap();
        s.accept(&SurfaceCommand::Refresh {
            schedule: Schedule::Grouped,
        })
        .unwrap();
        assert!(s.push.is_none());
        s.accept(&push).unwrap();
        s.on_event(LoopEvent::StopAll);
        assert!(s.push.is_none());
    }

    #[test]
    fn a_push_ends_on_a_lost_pump_or_a_line_that_does_not_come_to_its_pressure() {
        let (mut s, mut channels, sensors, mut signals, limits) = pushing_stage();
        let push = SurfaceCommand::Push { pin: 4, force_n: 0.3 };
        let asked = limits.pressure_for(0.3);
        // The line stays at the pump's pressure: the row valve never opens, and after the
        // time-out the push ends, said on that tick, every valve closed.
        s.accept(&push).unwrap();
        let timeout_ticks = (PUSH_OPEN_TIMEOUT_S / settings().dt).round() as usize;
        for _ in 0..timeout_ticks {
            let (duty, _, _) = tick_surface(&mut s, &sensors, &mut signals, &mut channels, limits.max_pa);
            assert_eq!(duty, vec![0.0, 0.0]);
            assert!(!signals.push_failed);
        }
        let (duty, open, request) = tick_surface(&mut s, &sensors, &mut signals, &mut channels, limits.max_pa);
        assert!(signals.push_failed && s.push.is_none() && request.is_nan());
        assert_eq!((duty, open), (vec![0.0, 0.0], vec![false; 3]));
        // A lost pump ends a push that was open to the line.
        s.refresh.phase = Phase::Idle;
        s.accept(&push).unwrap();
        for _ in 0..100 {
            tick_surface(&mut s, &sensors, &mut signals, &mut channels, asked);
        }
        assert!(s.push.is_some_and(|p| p.open));
        signals.supply_lost = true;
        let (duty, open, _) = tick_surface(&mut s, &sensors, &mut signals, &mut channels, asked);
        assert!(signals.push_failed && s.push.is_none());
        assert_eq!((duty, open), (vec![0.0, 0.0], vec![false; 3]));
    }

    #[test]
    fn a_groups_gain_is_per_open_pin_of_its_rows() {
        // Two agreeing columns share each row valve: the lead pin's error drives the row with
        // twice a single column's gain, so that it approaches its target as fast.
        let s = settings();
        let (rows, cols) = (1, 3);
        let target = [0.002, 0.002, 0.030];
        let heights = [0.0; 3];
        let lines = [THESIS_DUTY_LINE; 3];
        let duty_of_first_drive = |r: &mut Refresh| {
            let (mut open, mut settled, mut duty) = ([false; 3], [false; 3], [0.0; 1]);
            r.begin_group(&mut open);
            let zeros = [0.0; 3];
            loop {
                r.step(
                    &s,
                    &target,
                    &heights,
                    &heights,
                    &zeros,
                    &lines,
                    &mut settled,
                    &mut open,
                    &mut duty,
                );
                if r.phase == Phase::Driving && duty[0] != 0.0 {
                    return (duty[0], open);
                }
            }
        };
        let mut r = Refresh::new(cols);
        r.request(Schedule::Grouped);
        r.plan(&target, &heights, rows, s.tolerance_m);
        let (pair, open) = duty_of_first_drive(&mut r);
        assert_eq!(open, [true, true, false]);
        let offset = THESIS_DUTY_LINE.up_offset;
        assert!((pair - (2.0 * s.kp * 0.002 + offset)).abs() < 1e-12, "{pair}");
        // The column alone (the check pass, one column at a time) gets the single gain.
        r.request(Schedule::Grouped);
        r.checking = true;
        r.plan(&target, &heights, rows, s.tolerance_m);
        let (alone, open) = duty_of_first_drive(&mut r);
        assert_eq!(open, [true, false, false]);
        assert!((alone - (s.kp * 0.002 + offset)).abs() < 1e-12, "{alone}");
    }

    #[test]
    fn columns_on_their_targets_are_left_out_of_a_grouped_refresh() {
        let s = settings();
        let (rows, cols) = (2, 3);
        // Column 1 already stands on its targets (within 70 % of the tolerance).
        let target = [0.010, 0.004, 0.020, 0.010, 0.004, 0.020];
        let heights = [0.0, 0.0042, 0.0, 0.0, 0.0038, 0.0];
        let still = [0.0; 6];
        let mut settled = [false; 6];
        let mut r = Refresh::new(cols);
        r.request(Schedule::Grouped);
        r.skip_columns_on_target(&target, &heights, &still, rows, s.tolerance_m, &mut settled);
        r.plan(&target, &heights, rows, s.tolerance_m);
        assert_eq!((r.groups, &r.order[..2]), (2, &[0, 2][..]));
        assert_eq!(settled, [false, true, false, false, true, false]);
        // The thesis' schedule refreshes every column.
        r.request(Schedule::ColumnByColumn);
        r.skip_columns_on_target(&target, &heights, &still, rows, s.tolerance_m, &mut settled);
        r.plan(&target, &heights, rows, s.tolerance_m);
        assert_eq!(r.groups, 3);
        // A shape already shown: nothing opens, and the refresh completes on its first tick.
        r.request(Schedule::Grouped);
        r.skip_columns_on_target(&target, &target, &still, rows, s.tolerance_m, &mut settled);
        r.plan(&target, &target, rows, s.tolerance_m);
        let (mut open, mut duty) = ([false; 3], [0.0; 2]);
        r.begin_group(&mut open);
        let lines = [THESIS_DUTY_LINE; 6];
        let done = r.step(
            &s,
            &target,
            &target,
            &target,
            &still,
            &lines,
            &mut settled,
            &mut open,
            &mut duty,
        );
        assert!(done && open == [false; 3] && r.phase == Phase::Idle);
    }

    #[test]
    fn a_planned_refresh_takes_its_plan_once_and_moves_each_phases_columns_by_their_rows() {
        let mut channels = Channels::new(6);
        let mut s = SurfaceStage::new(2, 3, settings(), vec![THESIS_DUTY_LINE; 6], &mut channels);
        let planned = SurfaceCommand::Refresh {
            schedule: Schedule::Planned,
        };
        assert_eq!(s.accept(&planned), Err(Rejected::NoPlan));
        let open = |phase, column| SurfaceCommand::PlanOpen { phase, column };
        let mv = |phase, row, move_m| SurfaceCommand::PlanMove { phase, row, move_m };
        assert!(matches!(
            s.accept(&open(MAX_PLAN_PHASES, 0)),
            Err(Rejected::OutOfBounds { .. })
        ));
        assert!(matches!(s.accept(&open(0, 3)), Err(Rejected::OutOfBounds { .. })));
        assert!(matches!(s.accept(&mv(0, 2, 0.0)), Err(Rejected::OutOfBounds { .. })));
        assert!(matches!(
            s.accept(&mv(0, 0, f64::NAN)),
            Err(Rejected::OutOfRange { .. })
        ));
        // Phase 0: every column, row 0 up 10 mm, row 1 up 4 mm; phase 1: column 2, row 0 up 5.
        for c in 0..3 {
            s.accept(&open(0, c)).unwrap();
        }
        s.accept(&open(1, 2)).unwrap();
        s.accept(&mv(0, 0, 0.010)).unwrap();
        s.accept(&mv(0, 1, 0.004)).unwrap();
        s.accept(&mv(1, 0, 0.005)).unwrap();
        s.accept(&planned).unwrap();
        assert!(s.planned && s.busy());
        assert_eq!(&s.refresh.only[..], &[true, true, true]);
        // A plan is used once: another planned refresh needs a new one.
        assert_eq!(s.accept(&planned), Err(Rejected::NoPlan));
        s.pass_target.copy_from_slice(&[0.0, 0.001, 0.0, 0.0, 0.0, 0.002]);
        s.pass = 1;
        s.set_phase_target();
        assert_eq!(s.pass_target, [0.010, 0.011, 0.010, 0.004, 0.004, 0.006]);
        s.pass = 2;
        s.set_phase_target();
        assert_eq!(s.pass_target, [0.010, 0.011, 0.015, 0.004, 0.004, 0.006]);
        // Another schedule supersedes it and forgets the plan.
        s.accept(&SurfaceCommand::Refresh {
            schedule: Schedule::Grouped,
        })
        .unwrap();
        assert!(!s.planned && s.plan_phases == 0);
    }

    #[test]
    fn the_check_pass_waits_for_its_pins_to_rest() {
        let s = settings();
        let target = [0.010];
        let lines = [THESIS_DUTY_LINE];
        let ticks_to_finish = |rate: f64| {
            let mut r = Refresh::new(1);
            r.request(Schedule::Grouped);
            r.checking = true;
            r.plan(&target, &target, 1, s.tolerance_m);
            let (mut open, mut settled, mut duty) = ([false], [false], [0.0]);
            r.begin_group(&mut open);
            (1..=200).find(|_| {
                r.step(
                    &s,
                    &target,
                    &target,
                    &target,
                    &[rate],
                    &lines,
                    &mut settled,
                    &mut open,
                    &mut duty,
                )
            })
        };
        // On its target and at rest: done after the opening and 10 ms inside the band.
        assert!(ticks_to_finish(0.0).is_some_and(|t| t < 30));
        // On its target but still coasting at 20 mm/s: not done.
        assert_eq!(ticks_to_finish(0.02), None);
    }

    #[test]
    fn a_column_schedule_seals_before_it_opens_the_next_column() {
        let mut r = Refresh::new(2);
        r.request(Schedule::ColumnByColumn);
        r.plan(&[0.01, 0.02], &[0.0, 0.0], 1, 0.5e-3);
        let mut open = [false; 2];
        r.begin_group(&mut open);
        assert_eq!((r.phase, open), (Phase::Opening, [true, false]));
        r.group = 1;
        r.begin_group(&mut open);
        assert_eq!((r.phase, open), (Phase::Sealing, [false, false]));
    }

    #[test]
    fn a_maintenance_pass_plans_only_the_drifted_columns() {
        let mut r = Refresh::new(4);
        let target = [0.01, 0.02, 0.01, 0.02];
        r.request_columns(Schedule::Grouped, &[false, true, false, true]);
        r.plan(&target, &[0.0; 4], 1, 0.5e-3);
        // Columns 1 and 3 agree: one group of the two; 0 and 2 are left alone.
        assert_eq!(r.groups, 1);
        assert_eq!(&r.order[..2], &[1, 3]);
        let mut open = [false; 4];
        r.begin_group(&mut open);
        assert_eq!(open, [false, true, false, true]);
        // A full refresh covers every column again.
        r.request(Schedule::Grouped);
        r.plan(&target, &[0.0; 4], 1, 0.5e-3);
        assert_eq!(r.groups, 2);
        assert!(!r.maintenance);
    }

    #[test]
    fn gradual_passes_move_every_pin_part_of_its_way_and_end_on_the_shape() {
        let mut channels = Channels::new(3);
        let mut s = SurfaceStage::new(1, 3, settings(), vec![THESIS_DUTY_LINE; 3], &mut channels);
        s.start.copy_from_slice(&[0.0, 0.010, 0.020]);
        s.target.copy_from_slice(&[0.020, 0.010, 0.0]);
        // Gradual: a quarter of each pin's way per pass.
        s.gradual = Some(Schedule::Gradual);
        s.pass = 1;
        s.set_pass_target();
        assert_eq!(s.pass_target, [0.005, 0.010, 0.015]);
        // Approximate-gradual: the same step for every pin (a quarter of the largest move),
        // capped at what is left.
        s.target.copy_from_slice(&[0.020, 0.012, 0.0]);
        s.gradual = Some(Schedule::ApproximateGradual);
        s.pass = 2;
        s.set_pass_target();
        let expected = [0.010, 0.012, 0.010];
        for (a, b) in s.pass_target.iter().zip(expected) {
            assert!((a - b).abs() < 1e-15, "{:?}", s.pass_target);
        }
        // The last pass is the shape itself.
        s.pass = GRADUAL_PASSES;
        s.set_pass_target();
        assert_eq!(s.pass_target, s.target);
    }
}
