//! The row channels of the matrix drive: row valve `r` feeds a channel shared by the pins of
//! row `r` whose column adapters are open. The channel is a quasi-static node (its flows
//! balance at every integration stage); the pins' `(p1, y, v)` are integrated with classical
//! Runge–Kutta between valve events.

use crate::environment::Environment;
use crate::pin_step::PinState;
use clay_core::physics::{Inputs, PinModel};

/// The pins of one row as the integrator sees them: parameters, environments, adapter states
/// and the integrated states, each a slice over the row's columns.
pub(crate) struct Row<'a> {
    /// The row's pins; `models[0]` also carries the row valve's flow parameters.
    pub models: &'a [PinModel],
    /// Their environments.
    pub envs: &'a [Environment],
    /// Whether each pin's adapter is open.
    pub adapter_open: &'a [bool],
    /// Bottom-chamber pressures, Pa.
    pub p1: &'a mut [f64],
    /// Heights, m.
    pub height: &'a mut [f64],
    /// Velocities, m/s.
    pub velocity: &'a mut [f64],
}

/// The valve's side of one integration step.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ValveDrive {
    /// Source selected: +1 supply, −1 sink.
    pub direction: f64,
    /// Supply-line pressure, Pa.
    pub supply: f64,
}

/// The integrator's scratch for one row at a time, sized once for a row (one per thread).
#[derive(Debug, Clone)]
pub(crate) struct RowScratch {
    /// Per pin of a row: the start state and four stage derivatives.
    scratch: Vec<[f64; 15]>,
    /// Stage pressures and flows of one row's pins.
    stage_p1: Vec<f64>,
    stage_flow: Vec<f64>,
}

impl RowScratch {
    /// Scratch for rows of `cols` pins.
    pub fn new(cols: usize) -> Self {
        Self {
            scratch: vec![[0.0; 15]; cols],
            stage_p1: vec![0.0; cols],
            stage_flow: vec![0.0; cols],
        }
    }

    /// Integrate a row's pins over `h` s from `ta`, with no valve event in between (one RK4
    /// step; the spool lifts `lifts` at the step's start, middle and end are exact; the row
    /// channel is solved at every stage).
    /// Returns the volume the row valve drew from the supply line over the step, m³ (0 while
    /// it is switched to the sink).
    /// `pressure` is the row channel's (warm start in, solution out), `g` the conductance of
    /// an open adapter, m³/(Pa·s).
    #[allow(clippy::too_many_arguments)]
    pub fn integrate(
        &mut self,
        pressure: &mut f64,
        g: f64,
        row: Row<'_>,
        members: &[usize],
        drive: ValveDrive,
        ta: f64,
        h: f64,
        lifts: [f64; 3],
    ) -> f64 {
        let n = members.len();
        let scratch = &mut self.scratch[..n];
        let (p_stage, q_stage) = (&mut self.stage_p1[..n], &mut self.stage_flow[..n]);
        // Per member pin (column members[k]): [p1, y, v] at the start, then the stage
        // derivatives k1..k4 as (dp1, dy, dv).
        for (s, &j) in scratch.iter_mut().zip(members) {
            s[0] = row.p1[j];
            s[1] = row.height[j];
            s[2] = row.velocity[j];
        }
        let mut drawn = 0.0;
        // Classical RK4: stage k evaluates at start + c_k·h·k_{k−1}.
        let stages = [
            (0.0, 1.0, lifts[0]),
            (0.5, 2.0, lifts[1]),
            (0.5, 2.0, lifts[1]),
            (1.0, 1.0, lifts[2]),
        ];
        for (stage, (c, weight, lift)) in stages.into_iter().enumerate() {
            let state = |s: &[f64; 15], n: usize| {
                if stage == 0 {
                    s[n]
                } else {
                    s[n] + c * h * s[3 * stage + n]
                }
            };
            for (j, s) in scratch.iter().enumerate() {
                p_stage[j] = state(s, 0);
            }
            row_flows(
                pressure,
                g,
                &row.models[0],
                drive,
                row.adapter_open,
                members,
                lift,
                p_stage,
                q_stage,
            );
            if drive.direction > 0.0 {
                drawn += weight * h / 6.0 * q_stage.iter().sum::<f64>();
            }
            for (k, &j) in members.iter().enumerate() {
                let (p1, y, v) = (state(&scratch[k], 0), state(&scratch[k], 1), state(&scratch[k], 2));
                let input = Inputs {
                    valve_flow: q_stage[k],
                    adapter_open: row.adapter_open[j],
                    external_force: row.envs[j].force(y, v, ta + c * h),
                };
                let d = row.models[j].derivatives(p1, y, v, &input);
                let at = 3 + 3 * stage;
                scratch[k][at] = d.dp1;
                scratch[k][at + 1] = d.dy;
                scratch[k][at + 2] = d.dv;
            }
        }
        for (s, &j) in scratch.iter().zip(members) {
            let sixth = h / 6.0;
            let combine = |n: usize| s[n] + sixth * (s[3 + n] + 2.0 * s[6 + n] + 2.0 * s[9 + n] + s[12 + n]);
            let next = PinState {
                p1: combine(0),
                y: combine(1),
                v: combine(2),
            }
            .settled(&row.models[j]);
            row.p1[j] = next.p1;
            row.height[j] = next.y;
            row.velocity[j] = next.v;
        }
        drawn
    }
}

/// Flows from a row valve into the member pins (columns `members`, at pressures `p1`, one
/// per member; only open adapters take flow), written into `flows` (one per member). One open
/// pin takes the valve's flow directly; several share the row channel, whose pressure
/// `pressure` (warm start in, solution out) balances the valve against the adapters of
/// conductance `g`.
#[allow(clippy::too_many_arguments)]
fn row_flows(
    pressure: &mut f64,
    g: f64,
    valve: &PinModel,
    drive: ValveDrive,
    adapter_open: &[bool],
    members: &[usize],
    lift: f64,
    p1: &[f64],
    flows: &mut [f64],
) {
    let (dir, supply) = (drive.direction, drive.supply);
    let is_open = |k: usize| adapter_open[members[k]];
    let n = members.len();
    let open = (0..n).filter(|&k| is_open(k)).count();
    flows.fill(0.0);
    if open == 0 {
        return;
    }
    if open == 1 {
        let k = (0..n).position(is_open).unwrap_or(0);
        flows[k] = valve.valve_flow(supply, p1[k], lift, dir);
        *pressure = p1[k];
        return;
    }
    // Σ flows through the open adapters = valve flow: f(p) is strictly decreasing in p.
    let (mut lo, mut hi) = (valve.sink.min(supply) - 1e5, supply.max(valve.sink) + 1e5);
    let (mut p_min, mut sum_p1) = (f64::INFINITY, 0.0);
    let mut p_max = f64::NEG_INFINITY;
    for k in 0..n {
        if is_open(k) {
            p_min = p_min.min(p1[k]);
            p_max = p_max.max(p1[k]);
            sum_p1 += p1[k];
        }
    }
    lo = lo.min(p_min - 1e5);
    hi = hi.max(p_max + 1e5);
    // Σ g·(p − p1) over the open pins is g·(open·p − Σp1).
    let balance = |p: f64| valve.valve_flow(supply, p, lift, dir) - g * (open as f64 * p - sum_p1);
    let mut p = pressure.clamp(lo, hi);
    // Safeguarded Newton: a Newton step inside the bracket, else bisection.
    let scale = g * open as f64 * (hi - lo);
    for _ in 0..60 {
        let f = balance(p);
        if f.abs() <= 1e-12 * scale {
            break;
        }
        if f > 0.0 {
            lo = p;
        } else {
            hi = p;
        }
        let slope = valve.valve_flow_slope(supply, p, lift, dir) - g * open as f64;
        let newton = p - f / slope;
        p = if newton >= lo && newton <= hi {
            newton
        } else {
            0.5 * (lo + hi)
        };
        if hi - lo < 1e-9 {
            break;
        }
    }
    *pressure = p;
    for k in 0..n {
        if is_open(k) {
            flows[k] = g * (p - p1[k]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clay_core::params::DeviceFile;

    #[test]
    fn the_row_channel_conserves_flow() {
        let file = DeviceFile::gt_5x5();
        let valve = PinModel::nominal(&file);
        let supply = file.supply.supply_pressure_pa;
        let g = file.adapter.conductance_m3_per_pa_s;
        let (mut pressure, mut flows) = (0.0, [0.0; 3]);
        for (lift, direction) in [(0.0, 1.0), (0.8, 1.0), (1.0, -1.0)] {
            let drive = ValveDrive { direction, supply };
            let p1 = [94e3, 85e3, 70e3];
            row_flows(
                &mut pressure,
                g,
                &valve,
                drive,
                &[true; 3],
                &[0, 1, 2],
                lift,
                &p1,
                &mut flows,
            );
            let total: f64 = flows.iter().sum();
            let q = valve.valve_flow(supply, pressure, lift, direction);
            assert!((total - q).abs() <= 1e-9 * q.abs().max(1e-9), "{flows:?} vs valve {q}");
            if lift == 0.0 {
                assert!(flows[0] < 0.0 && flows[2] > 0.0, "{flows:?}");
            }
        }
    }
}
