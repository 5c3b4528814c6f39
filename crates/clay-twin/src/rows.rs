//! The twin's rows, borrowed a block of consecutive rows at a time, so that blocks can be
//! advanced on separate threads. Within a sub-step the rows are independent: each row valve
//! feeds only its own channel, and every row sees the supply line at the sub-step's start. A
//! sealed pin is independent of everything. Each row is computed the same way whichever block
//! or thread it falls in, and the volumes the rows draw are summed in row order afterwards, so
//! results do not depend on the number of threads.

use crate::environment::Environment;
use crate::pin_step::{self, PinState, QUIET_STRIDE};
use crate::row_channel::{Row, RowScratch, ValveDrive};
use crate::valve::{PwmValve, EVENT_EPS};
use clay_core::physics::PinModel;

/// Most Dormand–Prince attempts a pin on its own makes in a tick (a pin just sealed at full
/// speed takes a handful; the fixed sub-steps cost as much as 13): what is left of the tick
/// then goes on the fixed sub-steps.
const OWN_MAX_STEPS: u32 = 32;

/// What every row of a sub-step shares.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SubStep<'a> {
    /// Start and end of the sub-step, s.
    pub ta: f64,
    pub tb: f64,
    /// Supply-line pressure over it, Pa.
    pub supply: f64,
    /// Conductance of an open adapter, m³/(Pa·s).
    pub conductance: f64,
    /// Columns integrated on the rows' sub-steps.
    pub members: &'a [usize],
}

/// What the pins on their own share over a tick.
#[derive(Debug, Clone, Copy)]
pub(crate) struct OwnTick {
    /// Start of the tick, s.
    pub t0: f64,
    /// Tick period and sub-step, s, and the sub-steps per tick.
    pub tick: f64,
    pub h: f64,
    pub substeps: u32,
    /// Speed under which a sealed, untouched pin is quiet, m/s.
    pub quiet_speed: f64,
    /// Ticks stepped so far (the quiet pins' phase).
    pub ticks: u64,
}

/// A block of consecutive rows: its pins' parameters, states and environments, its valves,
/// channels and the volume each row drew on the last sub-step.
pub(crate) struct Block<'a> {
    pub first_row: usize,
    pub cols: usize,
    pub models: &'a [PinModel],
    pub adapter_open: &'a [bool],
    pub magnitude: &'a [f64],
    /// Whether each row's only open pin is on its own this tick (its valve stays shut).
    pub isolated: &'a [bool],
    pub envs: &'a mut [Environment],
    pub valves: &'a mut [PwmValve],
    pub channel_pressure: &'a mut [f64],
    pub p1: &'a mut [f64],
    pub height: &'a mut [f64],
    pub velocity: &'a mut [f64],
    pub owed: &'a mut [u32],
    /// The step each pin on its own proposed for its next Dormand–Prince step, s.
    pub own_step: &'a mut [f64],
    pub drawn: &'a mut [f64],
}

impl<'a> Block<'a> {
    fn rows(&self) -> usize {
        self.valves.len()
    }

    /// The first `rows` rows and the rest.
    fn split_at(self, rows: usize) -> (Block<'a>, Block<'a>) {
        let pins = rows * self.cols;
        let (models_a, models_b) = self.models.split_at(pins);
        let (open_a, open_b) = self.adapter_open.split_at(pins);
        let (mag_a, mag_b) = self.magnitude.split_at(rows);
        let (iso_a, iso_b) = self.isolated.split_at(rows);
        let (envs_a, envs_b) = self.envs.split_at_mut(pins);
        let (valves_a, valves_b) = self.valves.split_at_mut(rows);
        let (cp_a, cp_b) = self.channel_pressure.split_at_mut(rows);
        let (p1_a, p1_b) = self.p1.split_at_mut(pins);
        let (h_a, h_b) = self.height.split_at_mut(pins);
        let (v_a, v_b) = self.velocity.split_at_mut(pins);
        let (owed_a, owed_b) = self.owed.split_at_mut(pins);
        let (step_a, step_b) = self.own_step.split_at_mut(pins);
        let (drawn_a, drawn_b) = self.drawn.split_at_mut(rows);
        (
            Block {
                first_row: self.first_row,
                cols: self.cols,
                models: models_a,
                adapter_open: open_a,
                magnitude: mag_a,
                isolated: iso_a,
                envs: envs_a,
                valves: valves_a,
                channel_pressure: cp_a,
                p1: p1_a,
                height: h_a,
                velocity: v_a,
                owed: owed_a,
                own_step: step_a,
                drawn: drawn_a,
            },
            Block {
                first_row: self.first_row + rows,
                cols: self.cols,
                models: models_b,
                adapter_open: open_b,
                magnitude: mag_b,
                isolated: iso_b,
                envs: envs_b,
                valves: valves_b,
                channel_pressure: cp_b,
                p1: p1_b,
                height: h_b,
                velocity: v_b,
                owed: owed_b,
                own_step: step_b,
                drawn: drawn_b,
            },
        )
    }

    /// Run `work` on this block split into one block per scratch (as even as the rows allow),
    /// the blocks in parallel. Allocation-free: the splits are borrows, the scratch is the
    /// caller's.
    pub fn for_each_block<F>(self, scratch: &mut [RowScratch], work: &F)
    where
        F: Fn(&mut Block<'_>, &mut RowScratch) + Sync,
    {
        let rows = self.rows();
        if scratch.len() <= 1 || rows < 2 {
            let mut block = self;
            if let Some(s) = scratch.first_mut() {
                work(&mut block, s);
            }
            return;
        }
        let leaves = scratch.len();
        let (left, right) = scratch.split_at_mut(leaves / 2);
        let (a, b) = self.split_at((rows * (leaves / 2) / leaves).max(1));
        rayon::join(|| a.for_each_block(left, work), || b.for_each_block(right, work));
    }

    /// Advance every row of the block over one sub-step, each split at its valve's PWM edges
    /// and coil switches, then the environments of its integrated pins. Writes each row's
    /// volume drawn from the supply, m³.
    pub fn advance_rows(&mut self, s: &SubStep<'_>, scratch: &mut RowScratch) {
        for r in 0..self.rows() {
            if self.isolated[r] {
                // The valve stays shut all tick (its events are already taken): nothing moves
                // in the row channel, and its open pin is advanced on its own.
                self.drawn[r] = 0.0;
                continue;
            }
            self.drawn[r] = self.advance_row(r, s, scratch);
            for &c in s.members {
                let i = r * self.cols + c;
                self.envs[i].advance(self.height[i], self.velocity[i], s.tb - s.ta, s.tb);
            }
        }
    }

    fn advance_row(&mut self, r: usize, s: &SubStep<'_>, scratch: &mut RowScratch) -> f64 {
        let mut drawn = 0.0;
        let d = self.magnitude[r];
        let mut t = s.ta;
        while t < s.tb - EVENT_EPS {
            let te = self.valves[r].next_event(t, d, s.tb);
            if te - t > EVENT_EPS {
                drawn += self.integrate_row(r, s, t, te, scratch);
            }
            let from = t;
            t = te;
            self.valves[r].take_events(t, d, from);
        }
        drawn
    }

    /// Integrate row `r`'s member pins from `ta` to `tb`, no valve event in between; returns
    /// the volume drawn from the supply, m³.
    fn integrate_row(&mut self, r: usize, s: &SubStep<'_>, ta: f64, tb: f64, scratch: &mut RowScratch) -> f64 {
        let span = r * self.cols..(r + 1) * self.cols;
        let valve = &self.valves[r];
        let drive = ValveDrive {
            direction: valve.direction,
            supply: s.supply,
        };
        let row = Row {
            models: &self.models[span.clone()],
            envs: &self.envs[span.clone()],
            adapter_open: &self.adapter_open[span.clone()],
            p1: &mut self.p1[span.clone()],
            height: &mut self.height[span.clone()],
            velocity: &mut self.velocity[span],
        };
        let h = tb - ta;
        let end = valve.lift_after(h);
        let drawn = if s.members.is_empty() {
            0.0
        } else {
            // The spool at the step's start, middle and end (RK4's three times), each taken once.
            let lifts = [valve.lift_after(0.0), valve.lift_after(0.5 * h), end];
            let pressure = &mut self.channel_pressure[r];
            scratch.integrate(pressure, s.conductance, row, s.members, drive, ta, h, lifts)
        };
        self.valves[r].lift = end;
        drawn
    }

    /// Advance every pin of the block that takes no flow this tick (sealed, or the only open
    /// pin of a row whose valve stays shut) over the tick on its own: a quiet one with nothing
    /// near it lazily, in one implicit step every [`QUIET_STRIDE`] ticks at its own phase (or
    /// as soon as something reaches it), one that moves with nothing near it on Dormand–Prince
    /// steps of its own size, and one that something touches on the sub-steps, its environment
    /// advanced after each as the rows' pins' are.
    pub fn step_on_their_own(&mut self, k: &OwnTick) {
        let stride = QUIET_STRIDE as u64;
        let first = self.first_row * self.cols;
        for i in 0..self.p1.len() {
            let open = self.adapter_open[i];
            if open && !self.isolated[i / self.cols] {
                continue;
            }
            let clear = self.envs[i].is_clear_of(self.height[i]);
            let due = (k.ticks + (first + i) as u64) % stride == 0;
            if self.owed[i] > 0 {
                if clear {
                    // This tick is owed too.
                    self.owed[i] += 1;
                    if due {
                        self.catch_up(i, k.tick);
                    }
                    continue;
                }
                // Something reached the pin: integrate what it owes up to this tick's start.
                self.catch_up(i, k.tick);
            }
            let m = &self.models[i];
            let mut s = self.state(i);
            if clear && pin_step::is_quiet(m, open, s, k.quiet_speed, k.tick) {
                self.owed[i] = 1;
                if due {
                    self.catch_up(i, k.tick);
                }
                continue;
            }
            if clear {
                // Nothing touches it (a stateless environment, not engaged): its own steps.
                s = pin_step::dopri_no_flow(m, open, s, k.tick, &mut self.own_step[i], OWN_MAX_STEPS, k.substeps);
            } else {
                for n in 0..k.substeps {
                    let ta = k.t0 + n as f64 * k.h;
                    let env = &self.envs[i];
                    s = pin_step::rk4_no_flow(m, open, s, ta, k.h, |y, v, t| env.force(y, v, t));
                    self.envs[i].advance(s.y, s.v, k.h, ta + k.h);
                }
            }
            self.set_state(i, s);
        }
    }

    /// Integrate the quiet time pin `i` of the block owes, ticks of `tick` s, in one step.
    fn catch_up(&mut self, i: usize, tick: f64) {
        catch_up(
            &self.models[i],
            self.adapter_open[i],
            &mut self.owed[i],
            [&mut self.p1[i], &mut self.height[i], &mut self.velocity[i]],
            tick,
        );
    }

    fn state(&self, i: usize) -> PinState {
        PinState {
            p1: self.p1[i],
            y: self.height[i],
            v: self.velocity[i],
        }
    }

    fn set_state(&mut self, i: usize, s: PinState) {
        self.p1[i] = s.p1;
        self.height[i] = s.y;
        self.velocity[i] = s.v;
    }
}

/// Integrate the quiet time a pin owes (`owed` ticks of `tick` s, then none; its adapter
/// `open` or sealed) in one implicit step of its state `[p1, y, v]`.
pub(crate) fn catch_up(model: &PinModel, open: bool, owed: &mut u32, state: [&mut f64; 3], tick: f64) {
    let ticks = std::mem::take(owed);
    if ticks > 0 {
        let [p1, y, v] = state;
        let s = pin_step::quiet_step(model, open, PinState { p1: *p1, y: *y, v: *v }, ticks as f64 * tick);
        (*p1, *y, *v) = (s.p1, s.y, s.v);
    }
}
