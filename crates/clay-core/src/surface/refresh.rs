//! The refresh planner: which columns open together, in what order, and when a group is done.
//!
//! Two schedules (see [`super::Schedule`]): the thesis' column by column, and ours, which
//! refreshes columns whose pins agree row by row together, compensates the dead band,
//! switches the column valves in parallel and ends with a check pass that redoes, column by
//! column, any column a group left outside the tolerance.

use super::hot_area::is_settled;
use super::{dead_band_offset, RefreshSettings, Schedule};
use crate::cell::feedforward::DutyLine;

/// Fastest a pin of the check pass may still move (its smoothed rate) and count as settled, m/s.
const CHECK_AT_REST_M_PER_S: f64 = 0.01;

/// Whether a pin of column `c` is off its target by more than the check pass takes: 70 % of
/// the `tolerance`, on the `smoothed` heights (so that the true surface is within it despite
/// the sensor's quantisation).
fn column_off(c: usize, smoothed: &[f64], target: &[f64], rows: usize, tolerance: f64) -> bool {
    let cols = smoothed.len() / rows;
    (0..rows).any(|r| (smoothed[r * cols + c] - target[r * cols + c]).abs() > 0.7 * tolerance)
}

/// Where a refresh is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// No refresh.
    Idle,
    /// A touch on the displayed surface: the hot columns are open under control.
    Hot,
    /// A refresh was asked for: plan the groups from the next measured heights.
    Planning,
    /// Waiting for adapters to seal (thesis schedule only).
    Sealing,
    /// Waiting for the group's adapters to open.
    Opening,
    /// Driving the group's rows to their targets.
    Driving,
}

/// The refresh in progress: the column order, the groups and the phase.
#[derive(Debug, Clone)]
pub struct Refresh {
    pub(super) schedule: Schedule,
    /// Columns in processing order; `group_end[g]` is one past the last column of group `g`.
    pub(super) order: Vec<usize>,
    group_end: Vec<usize>,
    pub(super) groups: usize,
    pub(super) group: usize,
    /// Whether this is the final check pass of a grouped refresh.
    pub(super) checking: bool,
    pub(super) phase: Phase,
    phase_ticks: u64,
    settled_ticks: u64,
    /// Ticks of the refresh in progress (interruptions not counted).
    pub(super) ticks: u64,
    /// Refreshes completed.
    pub(super) refreshes: u64,
    /// Ticks the last completed refresh took.
    pub(super) last_refresh_ticks: u64,
    /// The columns this refresh covers (all of them, but for a maintenance pass).
    pub(super) only: Vec<bool>,
    /// Whether this is a maintenance pass: its pins settle to half the drift that called it
    /// (with the dead band compensated that close), so that the next pass is a drift away.
    pub(super) maintenance: bool,
}

impl Refresh {
    /// No refresh yet, for `cols` columns.
    pub fn new(cols: usize) -> Self {
        Self {
            schedule: Schedule::Grouped,
            order: (0..cols).collect(),
            group_end: vec![0; cols],
            groups: 0,
            group: 0,
            checking: false,
            phase: Phase::Idle,
            phase_ticks: 0,
            settled_ticks: 0,
            ticks: 0,
            refreshes: 0,
            last_refresh_ticks: 0,
            only: vec![true; cols],
            maintenance: false,
        }
    }

    /// Ask for a refresh with `schedule`: planned on the next tick from the heights then.
    pub fn request(&mut self, schedule: Schedule) {
        self.only.fill(true);
        self.maintenance = false;
        self.restart(schedule);
    }

    /// Ask for a refresh of only the columns marked in `columns` (a maintenance pass).
    pub fn request_columns(&mut self, schedule: Schedule, columns: &[bool]) {
        self.only.copy_from_slice(columns);
        self.maintenance = true;
        self.restart(schedule);
    }

    /// Ask for one phase of a planned refresh: the marked `columns` open together, each row
    /// driven on the mean error of its open pins (no grouping, no check pass).
    pub fn request_phase(&mut self, columns: &[bool]) {
        self.only.copy_from_slice(columns);
        self.maintenance = false;
        self.restart(Schedule::Planned);
    }

    fn restart(&mut self, schedule: Schedule) {
        self.schedule = schedule;
        self.checking = false;
        self.ticks = 0;
        self.groups = 0;
        self.phase = Phase::Planning;
    }

    /// Group the columns from the present heights (no allocation): the first unplaced column
    /// leads a group; unplaced columns that agree with it in every row (targets and heights
    /// within half the tolerance) join it — under the grouped schedule, outside the check pass.
    pub fn plan(&mut self, target: &[f64], heights: &[f64], rows: usize, tolerance: f64) {
        let half = 0.5 * tolerance;
        self.groups = 0;
        let mut placed = 0;
        // The covered columns first, in order; only they are planned.
        let mut cols = 0;
        for c in 0..self.only.len() {
            if self.only[c] {
                self.order[cols] = c;
                cols += 1;
            }
        }
        if self.schedule == Schedule::Planned {
            // A phase of a plan: its columns are one group.
            if cols > 0 {
                self.group_end[0] = cols;
                self.groups = 1;
            }
            self.group = 0;
            return;
        }
        while placed < cols {
            let lead = self.order[placed];
            placed += 1;
            if self.schedule == Schedule::Grouped && !self.checking {
                let mut k = placed;
                while k < cols {
                    let c = self.order[k];
                    let agree = (0..rows).all(|r| {
                        let (a, b) = (r * cols + lead, r * cols + c);
                        (target[a] - target[b]).abs() <= half && (heights[a] - heights[b]).abs() <= half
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

    /// Leave out of a grouped refresh the columns whose pins all stand on their targets already
    /// (within the check pass' 70 % of the `tolerance`, on the `smoothed` heights): opening one
    /// only to judge it settled costs a switching and a settling. Their pins count as settled
    /// where not sinking (`sink_rate`, m/s), as a refreshed group's do. The thesis' schedule
    /// refreshes every column, and a maintenance pass the columns that drifted.
    pub fn skip_columns_on_target(
        &mut self,
        target: &[f64],
        smoothed: &[f64],
        sink_rate: &[f64],
        rows: usize,
        tolerance: f64,
        settled_pin: &mut [bool],
    ) {
        // A maintenance pass is called by drift inside that band, and settles closer.
        if self.schedule != Schedule::Grouped || self.checking || self.maintenance {
            return;
        }
        let cols = self.only.len();
        for c in 0..cols {
            if self.only[c] && !column_off(c, smoothed, target, rows, tolerance) {
                self.only[c] = false;
                for r in 0..rows {
                    let i = r * cols + c;
                    settled_pin[i] = is_settled(target[i], smoothed[i], sink_rate[i], tolerance);
                }
            }
        }
    }

    /// The range of `order` that the current group holds.
    pub fn group_columns(&self) -> (usize, usize) {
        let start = if self.group == 0 {
            0
        } else {
            self.group_end[self.group - 1]
        };
        (start, self.group_end[self.group])
    }

    /// The columns already refreshed (before the current group), in order.
    pub fn done_columns(&self) -> &[usize] {
        let (a, _) = if self.groups > 0 { self.group_columns() } else { (0, 0) };
        &self.order[..a]
    }

    fn set_open_group(&self, open: &mut [bool]) {
        open.fill(false);
        if self.groups == 0 {
            return;
        }
        let (a, b) = self.group_columns();
        for k in a..b {
            open[self.order[k]] = true;
        }
    }

    /// Begin the current group: the thesis' schedule seals first and opens after (one column
    /// valve at a time); ours opens the group at once.
    pub fn begin_group(&mut self, open: &mut [bool]) {
        self.phase_ticks = 0;
        self.settled_ticks = 0;
        if self.schedule == Schedule::ColumnByColumn && open.iter().any(|&o| o) {
            open.fill(false);
            self.phase = Phase::Sealing;
        } else {
            self.set_open_group(open);
            self.phase = Phase::Opening;
        }
    }

    /// Begin the next group, or the check pass, or finish. Returns `true` when the refresh is
    /// complete.
    fn next_group(&mut self, smoothed: &[f64], target: &[f64], rows: usize, tolerance: f64, open: &mut [bool]) -> bool {
        let cols = self.order.len();
        self.group += 1;
        if self.group < self.groups {
            self.begin_group(open);
            return false;
        }
        if self.schedule == Schedule::Grouped && !self.checking {
            let mut bad = 0;
            for c in (0..cols).filter(|&c| self.only[c]) {
                if column_off(c, smoothed, target, rows, tolerance) {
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
                self.begin_group(open);
                return false;
            }
        }
        open.fill(false);
        self.phase = Phase::Idle;
        self.refreshes += 1;
        self.last_refresh_ticks = self.ticks;
        true
    }

    /// One tick of the refresh's phases: wait for the adapters, or drive the group's lead pins
    /// (P law, with dead-band compensation under our schedule) and judge whether it settled
    /// (`smoothed` heights and their `sink_rate`, m/s, from the hot-area processor).
    /// Writes the row duties into `row_duty` (zero while switching). Returns `true` when the
    /// whole refresh is complete.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        s: &RefreshSettings,
        target: &[f64],
        heights: &[f64],
        smoothed: &[f64],
        sink_rate: &[f64],
        lines: &[DutyLine],
        settled_pin: &mut [bool],
        open: &mut [bool],
        row_duty: &mut [f64],
    ) -> bool {
        let rows = row_duty.len();
        let cols = open.len();
        self.ticks += 1;
        self.phase_ticks += 1;
        let wait = (s.switching_s / s.dt).ceil() as u64 + 1;
        row_duty.fill(0.0);
        match self.phase {
            Phase::Idle | Phase::Hot | Phase::Planning => false,
            Phase::Sealing => {
                if self.phase_ticks >= wait {
                    self.set_open_group(open);
                    self.phase = Phase::Opening;
                    self.phase_ticks = 0;
                }
                false
            }
            Phase::Opening if self.groups == 0 => {
                // Nothing to refresh: every column was on its target.
                self.group = 0;
                self.next_group(smoothed, target, rows, s.tolerance_m, open)
            }
            Phase::Opening => {
                if self.phase_ticks >= wait {
                    self.phase = Phase::Driving;
                    self.phase_ticks = 0;
                }
                false
            }
            Phase::Driving => {
                let (a, b) = self.group_columns();
                let lead = self.order[a];
                let width = (b - a) as f64;
                let planned = self.schedule == Schedule::Planned;
                let grouped = self.schedule == Schedule::Grouped || planned;
                // How close the dead band is compensated and the group judged settled.
                let (compensate, settle) = if self.maintenance {
                    (0.25 * s.maintain_threshold_m, 0.5 * s.maintain_threshold_m)
                } else if grouped {
                    (0.5 * s.tolerance_m, 0.7 * s.tolerance_m)
                } else {
                    (f64::INFINITY, s.tolerance_m)
                };
                let mut settled = true;
                for r in 0..rows {
                    let i = r * cols + lead;
                    let (error, left) = if planned {
                        // The phase's pins need not agree: the row is driven on their mean.
                        let mean = |h: &[f64]| {
                            self.order[a..b]
                                .iter()
                                .map(|&c| target[r * cols + c] - h[r * cols + c])
                                .sum::<f64>()
                                / width
                        };
                        (mean(heights), mean(smoothed))
                    } else {
                        (target[i] - heights[i], target[i] - smoothed[i])
                    };
                    // The thesis' P gain must beat the dead band inside the tolerance by itself
                    // (0.18 duty at < 0.5 mm); ours compensates the dead band instead, and its
                    // gain is per pin of the group: the row valve's flow is shared by them, so
                    // the lead pin approaches its target as fast as a column alone would.
                    let kp = if grouped { s.kp * width } else { s.kp_column };
                    let mut u = kp * error;
                    if error.abs() > compensate {
                        u += dead_band_offset(error, &lines[i]);
                    }
                    row_duty[r] = u.clamp(-s.duty_limit, s.duty_limit);
                    // The group is judged on its lead pins (those driven); the check pass fixes
                    // pins of the group that friction spread left behind. Ours settles inside
                    // 70 % of the tolerance, so that the true surface is within it despite the
                    // sensor's quantisation; the thesis' uses the tolerance itself.
                    // The check pass has the last word: its pins must also be at rest, or a
                    // pin sealed while still coasting (behind a link's lag) ends off its shape.
                    let moving = self.checking && sink_rate[i].abs() > CHECK_AT_REST_M_PER_S;
                    if left.abs() > settle || moving {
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
                        for r in 0..rows {
                            let i = r * cols + self.order[k];
                            // Only a pin on its shape and not sinking can later be taken as
                            // pushed: one of the group still driven down when it seals (the
                            // lead pins judge the group) would sink past the tolerance on its own.
                            settled_pin[i] = is_settled(target[i], smoothed[i], sink_rate[i], s.tolerance_m);
                        }
                    }
                    row_duty.fill(0.0);
                    return self.next_group(smoothed, target, rows, s.tolerance_m, open);
                }
                false
            }
        }
    }
}
