//! The surface level: showing a whole shape through the matrix drive (thesis 7.3.1).
//!
//! Row valves drive rows; column valves open or seal whole columns. A refresh therefore works
//! column group by column group: open the group's adapters, drive every row to the group's
//! targets, and seal before moving on. Two schedules:
//!
//! * [`Schedule::ColumnByColumn`] — the thesis' method: one column at a time under P control
//!   (eq. 3.14); settled when every pin of the column is within ±0.5 mm for 50 ms; seal, wait
//!   for the adapters, open the next column, wait again.
//! * [`Schedule::Grouped`] — ours, within the same valve constraints: columns whose pins agree
//!   row by row (targets and present heights within half the tolerance) are refreshed together,
//!   since an open row channel moves such pins alike; the P law adds the pin's dead-band offset
//!   (so small errors still open the valve); a group is done when its pins are within tolerance
//!   for 10 ms; sealing one group and opening the next is one command (the air valves switch in
//!   parallel). A final check pass redoes, column by column, any column a group left outside
//!   the tolerance.
//!
//! Safety: targets are clamped to the stroke; a column is open only while its rows are under
//! control or their valves are closed (duty 0 during every switch); a refresh that does not
//! settle within its time-out moves on with the pins where they are.

use crate::control::{CellController, Channel, Controller, Rejected, Setpoint};
use crate::estimators::DutyLine;
use crate::io::{Commands, Sensors};

/// Sinking speed that marks a touch, m/s.
const SINK_RATE: f64 = 0.01;

/// The duty at which a pin starts to move towards an error of this sign (its dead band).
fn dead_band_offset(error: f64, line: &DutyLine) -> f64 {
    if error > 0.0 {
        line.up_offset
    } else {
        -line.down_offset
    }
}

/// How a refresh schedules the columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Schedule {
    /// The thesis' column-by-column method.
    ColumnByColumn = 0,
    /// Agreeing columns together, dead-band-compensated P, pipelined switching.
    Grouped = 1,
}

/// Settings of the refresh.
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
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Idle,
    /// A touch on the displayed surface: the hot columns are open under control.
    Hot,
    /// Waiting for adapters to seal (thesis schedule only).
    Sealing,
    /// Waiting for the group's adapters to open.
    Opening,
    Driving,
}

/// A [`CellController`] with the surface refresh on top. While a refresh runs it owns the row
/// duties and the column valves; otherwise the cell controller's commands pass through.
pub struct SurfaceController {
    cell: CellController,
    rows: usize,
    cols: usize,
    settings: RefreshSettings,
    target: Vec<f64>,
    schedule: Schedule,
    /// Columns in processing order; `group_end[g]` is one past the last column of group `g`.
    order: Vec<usize>,
    group_end: Vec<usize>,
    groups: usize,
    group: usize,
    checking: bool,
    phase: Phase,
    phase_ticks: u64,
    settled_ticks: u64,
    open: Vec<bool>,
    /// Exponential average of the measured heights (τ ≈ 10 ticks): settling is judged on it,
    /// not on single quantised, noisy samples.
    smoothed: Vec<f64>,
    /// Its value one tick earlier.
    smoothed_last: Vec<f64>,
    /// Exponential average (τ ≈ 20 ticks) of the smoothed height's rate of change, m/s: a touch
    /// sinks a pin at ≥ 10 mm/s, the sensor noise and the leak drift do not.
    sink_rate: Vec<f64>,
    /// Whether a shape is on display (the hot-area processor watches it).
    displayed: bool,
    /// Ticks each pin has looked pushed.
    pushed_ticks: Vec<u32>,
    /// Pins that reached their target in this refresh: only they can be judged touched.
    settled_pin: Vec<bool>,
    /// Pins in the hot area, and ticks since the hot area last looked untouched.
    hot: Vec<bool>,
    calm_ticks: u64,
    /// A refresh interrupted by a touch, resumed after it.
    interrupted: bool,
    /// Hot areas detected.
    touches: u64,
    /// Recorded channels: the cell controller's, then `display_target_m` (the surface's
    /// target height, NaN when no shape is shown), `hot_area` (1 inside) and
    /// `hot_area_weight_m` (how far each hot pin is pushed, for the centroid).
    channels: Vec<Channel>,
    ticks: u64,
    refreshes: u64,
    last_refresh_ticks: u64,
}

impl SurfaceController {
    /// Wrap a cell controller for a `rows × cols` device.
    pub fn new(cell: CellController, rows: usize, cols: usize, settings: RefreshSettings) -> Self {
        Self {
            rows,
            cols,
            settings,
            target: vec![0.0; rows * cols],
            schedule: Schedule::Grouped,
            order: (0..cols).collect(),
            group_end: vec![0; cols],
            groups: 0,
            group: 0,
            checking: false,
            phase: Phase::Idle,
            phase_ticks: 0,
            settled_ticks: 0,
            open: vec![false; cols],
            smoothed: vec![0.0; rows * cols],
            smoothed_last: vec![0.0; rows * cols],
            sink_rate: vec![0.0; rows * cols],
            displayed: false,
            pushed_ticks: vec![0; rows * cols],
            settled_pin: vec![false; rows * cols],
            hot: vec![false; rows * cols],
            calm_ticks: 0,
            interrupted: false,
            touches: 0,
            channels: {
                let mut channels = cell.channels().to_vec();
                channels.push(Channel {
                    name: "display_target_m".to_string(),
                    values: vec![f64::NAN; rows * cols],
                });
                channels.push(Channel {
                    name: "hot_area".to_string(),
                    values: vec![0.0; rows * cols],
                });
                channels.push(Channel {
                    name: "hot_area_weight_m".to_string(),
                    values: vec![0.0; rows * cols],
                });
                channels
            },
            ticks: 0,
            refreshes: 0,
            last_refresh_ticks: 0,
            cell,
        }
    }

    /// Hot areas detected since the controller started.
    pub fn touches(&self) -> u64 {
        self.touches
    }

    /// The hot-area processor (thesis 7.3.2), on a displayed, idle surface: a pin that reached
    /// its target counts as touched when its smoothed height is more than the tolerance below
    /// the target and sinking faster than 10 mm/s, for 5 ticks in a row. Returns whether a hot
    /// area is (still) active.
    fn watch(&mut self) -> bool {
        let s = self.settings;
        let mut any = false;
        for i in 0..self.target.len() {
            let below = self.target[i] - self.smoothed[i];
            let sinking = self.sink_rate[i] < -SINK_RATE;
            if below > s.tolerance_m && (sinking || self.hot[i]) {
                self.pushed_ticks[i] = self.pushed_ticks[i].saturating_add(1);
            } else if below <= 0.7 * s.tolerance_m {
                self.pushed_ticks[i] = 0;
            }
            if self.pushed_ticks[i] >= 5 && !self.hot[i] && self.settled_pin[i] {
                self.hot[i] = true;
            }
            any |= self.hot[i];
        }
        any
    }

    /// Open the hot columns and hold their pins at the shape (the haptic mode of a later
    /// level will shape this response); release when the touch is over for 100 ms.
    fn hot_area(&mut self, heights: &[f64], out: &mut Commands) {
        let s = self.settings;
        let cols = self.cols;
        self.open.fill(false);
        for i in 0..self.hot.len() {
            if self.hot[i] {
                self.open[i % cols] = true;
            }
        }
        let lines = self.cell.lines();
        let mut calm = true;
        for r in 0..self.rows {
            // The row valve serves the most pushed hot pin of its row.
            let mut lead = None;
            let mut worst = 0.0;
            for c in 0..cols {
                let i = r * cols + c;
                if self.hot[i] && (self.target[i] - self.smoothed[i]).abs() >= worst {
                    worst = (self.target[i] - self.smoothed[i]).abs();
                    lead = Some(i);
                }
            }
            // Every open pin of the row shares its channel: stop lifting once any of them
            // would be lifted past its own target.
            let overfull = (0..cols).any(|c| {
                let i = r * cols + c;
                self.open[c] && self.smoothed[i] - self.target[i] > 0.5 * s.tolerance_m
            });
            out.row_duty[r] = match lead {
                Some(i) => {
                    let error = self.target[i] - heights[i];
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
        }
        self.calm_ticks = if calm { self.calm_ticks + 1 } else { 0 };
        if self.calm_ticks as f64 * s.dt >= 0.1 {
            self.hot.fill(false);
            self.pushed_ticks.fill(0);
            self.open.fill(false);
            out.row_duty.fill(0.0);
            self.calm_ticks = 0;
            if self.interrupted {
                self.interrupted = false;
                self.phase = Phase::Opening;
                self.phase_ticks = u64::MAX;
            } else {
                self.phase = Phase::Idle;
            }
        }
    }

    /// Ticks the last completed refresh took.
    pub fn last_refresh_ticks(&self) -> u64 {
        self.last_refresh_ticks
    }

    /// Refreshes completed.
    pub fn refreshes(&self) -> u64 {
        self.refreshes
    }

    /// Group the columns for a refresh from the present heights (no allocation).
    fn plan(&mut self, heights: &[f64]) {
        let (rows, cols) = (self.rows, self.cols);
        let half = 0.5 * self.settings.tolerance_m;
        self.groups = 0;
        let mut placed = 0;
        for c in 0..cols {
            self.order[c] = c;
        }
        while placed < cols {
            // The first unplaced column leads a group; agreeing unplaced columns join it.
            let lead = self.order[placed];
            placed += 1;
            if self.schedule == Schedule::Grouped && !self.checking {
                let mut k = placed;
                while k < cols {
                    let c = self.order[k];
                    let agree = (0..rows).all(|r| {
                        let (a, b) = (r * cols + lead, r * cols + c);
                        (self.target[a] - self.target[b]).abs() <= half && (heights[a] - heights[b]).abs() <= half
                    });
                    if agree {
                        self.order.swap(placed, k);
                        placed += 1;
                    }
                    k += 1;
                }
            }
            self.group_end[self.groups] = placed;
            self.groups += 1;
        }
        self.group = 0;
    }

    fn group_columns(&self) -> (usize, usize) {
        let start = if self.group == 0 {
            0
        } else {
            self.group_end[self.group - 1]
        };
        (start, self.group_end[self.group])
    }

    fn set_open_group(&mut self) {
        self.open.fill(false);
        let (a, b) = self.group_columns();
        for k in a..b {
            self.open[self.order[k]] = true;
        }
    }

    fn switch_ticks(&self) -> u64 {
        (self.settings.switching_s / self.settings.dt).ceil() as u64 + 1
    }

    /// Begin the refresh's next group, or finish.
    fn next_group(&mut self) {
        self.group += 1;
        if self.group < self.groups {
            self.begin_group();
            return;
        }
        // A grouped pass ends with a check: columns left outside the tolerance are redone one
        // by one; the thesis schedule and the check pass itself end here.
        let tol = 0.7 * self.settings.tolerance_m;
        if self.schedule == Schedule::Grouped && !self.checking {
            let mut bad = 0;
            for c in 0..self.cols {
                let off = (0..self.rows)
                    .any(|r| (self.smoothed[r * self.cols + c] - self.target[r * self.cols + c]).abs() > tol);
                if off {
                    self.order[bad] = c;
                    bad += 1;
                }
            }
            if bad > 0 {
                self.checking = true;
                for g in 0..bad {
                    self.group_end[g] = g + 1;
                }
                self.groups = bad;
                self.group = 0;
                self.begin_group();
                return;
            }
        }
        self.open.fill(false);
        self.phase = Phase::Idle;
        self.displayed = true;
        self.refreshes += 1;
        self.last_refresh_ticks = self.ticks;
    }

    /// Whether a pin of an already refreshed column (sealed, before the current group) is
    /// being pushed.
    fn done_columns_touched(&mut self) -> bool {
        let (a, _) = if self.groups > 0 { self.group_columns() } else { (0, 0) };
        let mut touched = false;
        for k in 0..a {
            let c = self.order[k];
            for r in 0..self.rows {
                let i = r * self.cols + c;
                let below = self.target[i] - self.smoothed[i];
                let sinking = self.sink_rate[i] < -SINK_RATE;
                if self.settled_pin[i] && below > self.settings.tolerance_m && sinking {
                    self.pushed_ticks[i] = self.pushed_ticks[i].saturating_add(1);
                    if self.pushed_ticks[i] >= 5 {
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

    /// Copy the cell controller's channels and the hot area into the recorded channels.
    fn publish(&mut self) {
        let n = self.channels.len() - 3;
        for (dst, src) in self.channels[..n].iter_mut().zip(self.cell.channels()) {
            dst.values.copy_from_slice(&src.values);
        }
        let showing = self.displayed || self.phase != Phase::Idle;
        let (target, rest) = self.channels[n..].split_at_mut(1);
        let (hot, weight) = rest.split_at_mut(1);
        for i in 0..self.hot.len() {
            target[0].values[i] = if showing { self.target[i] } else { f64::NAN };
            hot[0].values[i] = if self.hot[i] { 1.0 } else { 0.0 };
            weight[0].values[i] = if self.hot[i] {
                (self.target[i] - self.smoothed[i]).max(0.0)
            } else {
                0.0
            };
        }
    }

    fn begin_group(&mut self) {
        self.phase_ticks = 0;
        self.settled_ticks = 0;
        if self.schedule == Schedule::ColumnByColumn && self.open.iter().any(|&o| o) {
            // Seal first, then open: the thesis switches one column valve at a time.
            self.open.fill(false);
            self.phase = Phase::Sealing;
        } else {
            self.set_open_group();
            self.phase = Phase::Opening;
        }
    }
}

impl Controller for SurfaceController {
    fn accept(&mut self, setpoint: &Setpoint) -> Result<(), Rejected> {
        match *setpoint {
            Setpoint::DisplayTarget { pin, height } => {
                let len = self.target.len();
                let slot = self
                    .target
                    .get_mut(pin)
                    .ok_or(Rejected::OutOfBounds { index: pin, len })?;
                if !(height.is_finite() && (0.0..=self.settings.stroke_m).contains(&height)) {
                    return Err(Rejected::OutOfRange {
                        value: height,
                        min: 0.0,
                        max: self.settings.stroke_m,
                    });
                }
                *slot = height;
                Ok(())
            }
            Setpoint::Refresh { schedule } => {
                self.schedule = schedule;
                self.displayed = false;
                self.hot.fill(false);
                self.settled_pin.fill(false);
                self.pushed_ticks.fill(0);
                self.checking = false;
                self.ticks = 0;
                self.groups = 0; // planned on the next update, from the heights then
                self.phase = Phase::Opening;
                self.open.fill(false);
                self.phase_ticks = u64::MAX; // marker: plan first
                Ok(())
            }
            Setpoint::StopAll => {
                self.phase = Phase::Idle;
                self.displayed = false;
                self.hot.fill(false);
                self.open.fill(false);
                self.cell.accept(setpoint)
            }
            Setpoint::RowDuty { .. } | Setpoint::ColumnOpen { .. } | Setpoint::Track { .. } => {
                // Direct control of valves or pins takes the surface off display.
                self.displayed = false;
                self.hot.fill(false);
                self.cell.accept(setpoint)
            }
            _ => self.cell.accept(setpoint),
        }
    }

    fn update(&mut self, sensors: &Sensors, out: &mut Commands) {
        self.command(sensors, out);
        // The estimators and observers must see what the valves got, not what the cell asked.
        self.cell.note_applied(out);
    }

    fn channels(&self) -> &[Channel] {
        &self.channels
    }

    fn busy(&self) -> bool {
        // A hot area is the user's, not a task to wait for.
        !matches!(self.phase, Phase::Idle | Phase::Hot)
    }
}

impl SurfaceController {
    /// This tick's commands: the cell level's, replaced while refreshing or holding a hot area.
    fn command(&mut self, sensors: &Sensors, out: &mut Commands) {
        self.cell.update(sensors, out);
        let heights = &sensors.heights_m;
        self.smoothed_last.copy_from_slice(&self.smoothed);
        for (m, &h) in self.smoothed.iter_mut().zip(heights) {
            *m += 0.1 * (h - *m);
        }
        let dt = self.settings.dt;
        for i in 0..self.sink_rate.len() {
            let rate = (self.smoothed[i] - self.smoothed_last[i]) / dt;
            self.sink_rate[i] += 0.05 * (rate - self.sink_rate[i]);
        }
        self.publish();
        if self.phase == Phase::Idle && !self.displayed {
            return;
        }
        if self.phase == Phase::Idle || self.phase == Phase::Hot {
            if self.watch() {
                if self.phase != Phase::Hot {
                    self.touches += 1;
                    self.phase = Phase::Hot;
                    self.calm_ticks = 0;
                }
                out.row_duty.fill(0.0);
                self.hot_area(heights, out);
                out.column_open.copy_from_slice(&self.open);
                self.publish();
                return;
            }
            if self.phase == Phase::Idle {
                out.row_duty.fill(0.0);
                out.column_open.fill(false);
                return;
            }
        }
        if self.phase_ticks == u64::MAX {
            self.plan(heights);
            self.begin_group();
        }
        // During a refresh, a touch on the columns already done halts it (thesis 7.3.2).
        if self.phase != Phase::Opening && self.done_columns_touched() {
            self.interrupted = true;
            self.touches += 1;
            self.phase = Phase::Hot;
            out.row_duty.fill(0.0);
            self.hot_area(heights, out);
            out.column_open.copy_from_slice(&self.open);
            return;
        }
        self.ticks += 1;
        self.phase_ticks += 1;
        let s = self.settings;
        let wait = self.switch_ticks();
        out.row_duty.fill(0.0);
        match self.phase {
            Phase::Idle | Phase::Hot => {}
            Phase::Sealing => {
                if self.phase_ticks >= wait {
                    self.set_open_group();
                    self.phase = Phase::Opening;
                    self.phase_ticks = 0;
                }
            }
            Phase::Opening => {
                if self.phase_ticks >= wait {
                    self.phase = Phase::Driving;
                    self.phase_ticks = 0;
                }
            }
            Phase::Driving => {
                let (a, _) = self.group_columns();
                let lead = self.order[a];
                let lines = self.cell.lines();
                let grouped = self.schedule == Schedule::Grouped;
                let mut settled = true;
                for r in 0..self.rows {
                    let i = r * self.cols + lead;
                    let error = self.target[i] - heights[i];
                    // The thesis' P gain must beat the dead band inside the tolerance by itself
                    // (0.18 duty at < 0.5 mm); ours compensates the dead band instead.
                    let kp = if grouped { s.kp } else { s.kp_column };
                    let mut u = kp * error;
                    if grouped && error.abs() > 0.5 * s.tolerance_m {
                        // Dead-band compensation: the duty at which this pin starts to move.
                        u += dead_band_offset(error, &lines[i]);
                    }
                    out.row_duty[r] = u.clamp(-s.duty_limit, s.duty_limit);
                    // The group is judged on its lead pins (those driven); the check pass fixes
                    // pins of the group that friction spread left behind.
                    // Ours settles inside 70 % of the tolerance, so that the true surface is within
                    // it despite the sensor's quantisation; the thesis' uses the tolerance itself.
                    let tol = if grouped { 0.7 * s.tolerance_m } else { s.tolerance_m };
                    if (self.target[i] - self.smoothed[i]).abs() > tol {
                        settled = false;
                    }
                }
                self.settled_ticks = if settled { self.settled_ticks + 1 } else { 0 };
                let need = if grouped {
                    (0.010 / s.dt).round() as u64
                } else {
                    (0.050 / s.dt).round() as u64
                };
                let timed_out = self.phase_ticks as f64 * s.dt > s.timeout_s;
                if self.settled_ticks >= need.max(1) || timed_out {
                    let (a, b) = self.group_columns();
                    for k in a..b {
                        for r in 0..self.rows {
                            let i = r * self.cols + self.order[k];
                            self.settled_pin[i] = (self.target[i] - self.smoothed[i]).abs() <= s.tolerance_m;
                        }
                    }
                    out.row_duty.fill(0.0);
                    self.next_group();
                }
            }
        }
        out.column_open.copy_from_slice(&self.open);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::DeviceFile;

    fn controller(rows: usize, cols: usize) -> SurfaceController {
        let file = DeviceFile::from_toml_str(include_str!("../../../devices/gt-5x5.toml"), "gt").unwrap();
        let cell = CellController::for_device(&file, rows, cols, 1e-3);
        let settings = RefreshSettings {
            tolerance_m: 0.5e-3,
            kp: 150.0,
            kp_column: 450.0,
            duty_limit: 0.9,
            switching_s: 0.01,
            timeout_s: 1.0,
            dt: 1e-3,
            stroke_m: 0.048,
        };
        SurfaceController::new(cell, rows, cols, settings)
    }

    #[test]
    fn agreeing_columns_are_grouped_and_the_thesis_schedule_is_not() {
        let mut s = controller(2, 4);
        // Columns 0 and 2 agree in every row, 1 and 3 too.
        for (pin, h) in [0.01, 0.02, 0.01, 0.02, 0.03, 0.04, 0.03, 0.04].into_iter().enumerate() {
            s.accept(&Setpoint::DisplayTarget { pin, height: h }).unwrap();
        }
        s.schedule = Schedule::Grouped;
        s.plan(&[0.0; 8]);
        assert_eq!(s.groups, 2);
        assert_eq!(&s.order[..], &[0, 2, 1, 3]);
        s.schedule = Schedule::ColumnByColumn;
        s.plan(&[0.0; 8]);
        assert_eq!(s.groups, 4);
        // Present heights that differ split a group even when the targets agree.
        s.schedule = Schedule::Grouped;
        s.plan(&[0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(s.groups, 3);
    }

    #[test]
    fn bad_targets_are_rejected() {
        let mut s = controller(1, 2);
        assert!(s.accept(&Setpoint::DisplayTarget { pin: 2, height: 0.01 }).is_err());
        assert!(s.accept(&Setpoint::DisplayTarget { pin: 0, height: 0.1 }).is_err());
        assert!(s
            .accept(&Setpoint::DisplayTarget {
                pin: 0,
                height: f64::NAN
            })
            .is_err());
        assert!(!s.busy());
        s.accept(&Setpoint::Refresh {
            schedule: Schedule::Grouped,
        })
        .unwrap();
        assert!(s.busy());
    }
}
