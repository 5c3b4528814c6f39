//! The supply line that feeds every row valve (thesis ch. 6, eq. 6.1–6.11, Fig. 6.1, 6.12).
//!
//! One pressure node — the line — between the regulator (the pump side, at
//! `supply.supply_pressure_pa`) and the row valves, with:
//!
//! * the **inlet and outlet flow valves**: each a pair of micro-miniature valves in parallel
//!   acting as one variable orifice, PWM at 100 Hz with coil delays and spool motion (the same
//!   valve model as the row valves, so their flow–duty curve is linear above a dead band);
//! * the **source-selection valves**: the large on/off valves to the regulator and to the vent,
//!   moving with a first-order stroke. The source valve is open whenever no controller
//!   regulates, so the line then sits near the regulator's pressure;
//! * the line's **compliance**: the oil of the line (`V/β`) plus the **air pulse damper**, air
//!   trapped at the top of an oil-filled tube, compressed polytropically (`p·Vⁿ` constant;
//!   isothermal with n = 1): `C_air = V_air / (n·p_abs)`;
//! * the **rows' draw**: every row valve open to the supply takes its flow from this line, so a
//!   refresh that lifts many pins at once pulls the pressure down for every row.
//!
//! * the **vent pipe**: the large outlet valve at the end of a pipe whose oil column has
//!   inertance (the thesis' water hammer, Fig. 6.9–6.11). While that valve is shut and the
//!   column at rest the pipe's oil is simply part of the line's compliance; once the valve
//!   moves, the column's flow and the valve-end pressure are two more states, integrated on
//!   5 µs steps (the valve end, with its small compliance, is stiff next to the 50 µs
//!   sub-step).
//!
//! The continuity equation `C(p)·dp/dt = q_in + q_source − q_out − q_vent − q_rows` is
//! integrated with RK4 between the flow valves' switching events, like the rows. Within each
//! 50 µs sub-step the rows are integrated first at the line pressure of the sub-step's start
//! and report the volume they drew; the line then takes that draw as a constant flow over the
//! sub-step (operator splitting; the line's time constant, tens of milliseconds with the
//! damper, is long next to the sub-step).

use crate::valve::{PwmValve, EVENT_EPS};
use clay_core::params::DeviceFile;
use clay_core::physics::{valve_orifice_flow, SupplyLineModel, VentPipe};
use clay_core::Commands;

/// The supply line's state.
#[derive(Debug, Clone)]
pub struct Supply {
    model: SupplyLineModel,
    pressure: f64,
    inlet: PwmValve,
    outlet: PwmValve,
    /// Lifts of the source and vent valves, 0 … 1.
    source_lift: f64,
    vent_lift: f64,
    /// Multiplier of the regulator's pressure (1; 0 when the pump is lost).
    pump_available: f64,
    /// This tick's duty magnitudes of the flow valves and targets of the source and vent.
    d_in: f64,
    d_out: f64,
    source_target: f64,
    vent_target: f64,
    /// Volumes passed by the inlet and the outlet flow valves since the start, m³.
    inlet_volume: f64,
    outlet_volume: f64,
    /// The vent pipe's column: moving (its states integrated) or at rest with the line.
    pipe_moving: bool,
    /// Flow along the vent pipe, line to valve, m³/s.
    pipe_flow: f64,
    /// Pressure at the vent valve's end of the pipe, Pa gauge.
    valve_end_pressure: f64,
    /// Every RK4 stage evaluated even on a settled line (the reference the shortcut is
    /// checked against), how many steps took the shortcut, and how many of those with a
    /// rate that is not zero (the line a rounding step from rest).
    #[cfg(test)]
    every_stage: bool,
    #[cfg(test)]
    settled_steps: usize,
    #[cfg(test)]
    settled_moving_steps: usize,
}

/// Longest step of the line while the vent pipe's column moves, s.
const PIPE_STEP_S: f64 = 5e-6;
/// The column is at rest again below this flow (m³/s) and pressure difference (Pa).
const PIPE_REST_FLOW: f64 = 1e-10;
const PIPE_REST_PA: f64 = 1.0;

impl Supply {
    /// The line of a device file, charged to the regulator's pressure with the source valve
    /// open.
    pub fn new(file: &DeviceFile) -> Self {
        let sl = &file.supply_line;
        let valve = || {
            PwmValve::closed(
                1.0 / sl.micro_valve_pwm_frequency_hz,
                sl.micro_valve_opening_delay_s,
                sl.micro_valve_closing_delay_s,
                sl.micro_valve_spool_time_constant_s,
            )
        };
        let model = SupplyLineModel::from_file(file);
        Self {
            pressure: model.pump,
            model,
            inlet: valve(),
            // The two pairs run on separate timers: the outlet's carrier half a period later
            // (in phase, their pulses would cancel and hide the line's ripple).
            outlet: valve().with_carrier_offset(0.5 / sl.micro_valve_pwm_frequency_hz),
            source_lift: 1.0,
            vent_lift: 0.0,
            pump_available: 1.0,
            d_in: 0.0,
            d_out: 0.0,
            source_target: 1.0,
            vent_target: 0.0,
            inlet_volume: 0.0,
            outlet_volume: 0.0,
            pipe_moving: false,
            pipe_flow: 0.0,
            valve_end_pressure: 0.0,
            #[cfg(test)]
            every_stage: false,
            #[cfg(test)]
            settled_steps: 0,
            #[cfg(test)]
            settled_moving_steps: 0,
        }
    }

    /// Pressure at the vent valve's end of its pipe, Pa gauge (the line's, while the column
    /// rests).
    pub fn valve_end_pressure(&self) -> f64 {
        if self.pipe_moving {
            self.valve_end_pressure
        } else {
            self.pressure
        }
    }

    /// The line pressure the row valves see, Pa gauge.
    pub fn pressure(&self) -> f64 {
        self.pressure
    }

    /// The regulator's pressure as it is now (0 after a pump loss), Pa gauge.
    pub fn pump_pressure(&self) -> f64 {
        self.model.pump * self.pump_available
    }

    /// Volumes the inlet and the outlet flow valves have passed since the start, m³ (what a
    /// flow meter on each would read).
    pub fn flow_volumes(&self) -> (f64, f64) {
        (self.inlet_volume, self.outlet_volume)
    }

    /// Simulate a loss of pump pressure (`lost`) or its return.
    pub fn set_pump_lost(&mut self, lost: bool) {
        self.pump_available = if lost { 0.0 } else { 1.0 };
    }

    /// Put the line at pressure `p` (Pa gauge) at time `time` s with both flow valves closed
    /// and at rest (for experiments that start from a known line state); the source and vent
    /// valves stay as they are.
    pub fn reset(&mut self, p: f64, time: f64) {
        self.pressure = p;
        self.pipe_moving = false;
        self.pipe_flow = 0.0;
        self.inlet.reset(time);
        self.outlet.reset(time);
    }

    /// Flow through the vent valve at lift `vent` with `p` Pa on its line side, m³/s.
    fn vent_flow(&self, p: f64, vent: f64) -> f64 {
        valve_orifice_flow(self.model.k_source, vent, p - self.model.vent, self.model.laminar)
    }

    /// Take a tick's commands at its start `t0` (flow valves' duties, source and vent valves).
    pub fn command(&mut self, commands: &Commands, t0: f64) {
        let clamp = |d: f64| if d.is_nan() { 0.0 } else { d.clamp(0.0, 1.0) };
        self.d_in = self.inlet.command(t0, clamp(commands.supply_inlet_duty));
        self.d_out = self.outlet.command(t0, clamp(commands.supply_outlet_duty));
        self.source_target = if commands.supply_source_open { 1.0 } else { 0.0 };
        self.vent_target = if commands.supply_vent_open { 1.0 } else { 0.0 };
    }

    /// Advance the line from `ta` to `tb` while the rows draw `row_flow` m³/s, split at the
    /// flow valves' PWM edges and coil switches. Allocation-free.
    pub fn advance(&mut self, ta: f64, tb: f64, row_flow: f64) {
        let (d_in, d_out) = (self.d_in, self.d_out);
        let (source_target, vent_target) = (self.source_target, self.vent_target);
        let mut t = ta;
        while t < tb - EVENT_EPS {
            let edge_in = self.inlet.next_pwm_edge(t, d_in);
            let edge_out = self.outlet.next_pwm_edge(t, d_out);
            let mut te = tb;
            let events = [
                edge_in,
                self.inlet.pending_switch(),
                edge_out,
                self.outlet.pending_switch(),
            ];
            for e in events.into_iter().flatten() {
                te = te.min(e);
            }
            let te = te.max(t);
            if te - t > EVENT_EPS {
                self.integrate(t, te, source_target, vent_target, row_flow);
            }
            t = te;
            for (valve, edge) in [(&mut self.inlet, edge_in), (&mut self.outlet, edge_out)] {
                if edge.is_some_and(|e| e <= t + EVENT_EPS) {
                    valve.toggle_pwm(t);
                }
                if valve.pending_switch().is_some_and(|s| s <= t + EVENT_EPS) {
                    valve.follow_pwm();
                }
            }
        }
    }

    /// Advance the line from `ta` to `tb` (no valve event in between; the spools and the
    /// source valves move in closed form): one RK4 step while the vent pipe's column rests,
    /// else RK4 steps of at most [`PIPE_STEP_S`] on the line, the column and the valve end.
    fn integrate(&mut self, ta: f64, tb: f64, source_target: f64, vent_target: f64, row_flow: f64) {
        let pipe = self.model.vent_pipe;
        if pipe.is_some() && !self.pipe_moving && (vent_target > 0.0 || self.vent_lift > 0.0) {
            self.pipe_moving = true;
            self.pipe_flow = 0.0;
            self.valve_end_pressure = self.pressure;
        }
        let steps = match pipe {
            Some(_) if self.pipe_moving => ((tb - ta) / PIPE_STEP_S).ceil().max(1.0) as usize,
            _ => 1,
        };
        let h = (tb - ta) / steps as f64;
        for _ in 0..steps {
            self.rk4_step(h, source_target, vent_target, row_flow, pipe);
        }
        if let Some(pipe) = pipe {
            let at_rest = vent_target == 0.0
                && self.vent_lift < 1e-9
                && self.pipe_flow.abs() < PIPE_REST_FLOW
                && (self.valve_end_pressure - self.pressure).abs() < PIPE_REST_PA;
            if self.pipe_moving && at_rest {
                // The column joins the line: the two oil volumes share one pressure.
                let line = self.model.capacitance(self.pressure) - pipe.capacitance;
                self.pressure =
                    (line * self.pressure + pipe.capacitance * self.valve_end_pressure) / (line + pipe.capacitance);
                self.pipe_moving = false;
                self.pipe_flow = 0.0;
                self.vent_lift = 0.0;
            }
        }
    }

    /// One RK4 step of `h` s.
    fn rk4_step(&mut self, h: f64, source_target: f64, vent_target: f64, row_flow: f64, pipe: Option<VentPipe>) {
        let tau = self.model.source_tau;
        let (s0, v0) = (self.source_lift, self.vent_lift);
        // A source or vent valve at rest at its end (most of the time) takes no exponential.
        let first_order = |x0: f64, target: f64, dt: f64| {
            if x0 == target {
                target
            } else if dt == 0.0 {
                // exp(−0) is 1 exactly.
                target + (x0 - target)
            } else {
                target + (x0 - target) * (-dt / tau).exp()
            }
        };
        let m = &self.model;
        let pump = self.pump_pressure();
        // The valves at the step's start, middle and end (RK4's three times), each taken once:
        // their exponentials were most of the line's cost, evaluated afresh at every stage.
        let valves_at = |dt: f64| {
            let (inlet, outlet) = (self.inlet.lift_after(dt), self.outlet.lift_after(dt));
            ValvesAt {
                inlet,
                outlet,
                inlet_open: m.open_fraction(inlet),
                outlet_open: m.open_fraction(outlet),
                source: first_order(s0, source_target, dt),
                vent: first_order(v0, vent_target, dt),
            }
        };
        let (start, middle, end) = (valves_at(0.0), valves_at(0.5 * h), valves_at(h));
        let moving = pipe.filter(|_| self.pipe_moving);
        let flows = |p: f64, at: &ValvesAt| (m.inlet_flow(pump, p, at.inlet_open), m.outlet_flow(p, at.outlet_open));
        // Rates of (line pressure, column flow, valve-end pressure), given the flow valves'
        // flows at that pressure.
        let rate = |x: [f64; 3], at: &ValvesAt, (q_in, q_out): (f64, f64)| -> [f64; 3] {
            let (p, q, pv) = (x[0], x[1], x[2]);
            let (vented, line_c) = match moving {
                Some(pipe) => (q, m.capacitance(p) - pipe.capacitance),
                None => (self.vent_flow(p, at.vent), m.capacitance(p)),
            };
            let q_source = valve_orifice_flow(m.k_source, at.source, pump - p, m.laminar);
            let q_net = q_in + q_source - q_out - vented - row_flow;
            match moving {
                Some(pipe) => [
                    q_net / line_c,
                    (p - pv - pipe.resistance * q) / pipe.inertance,
                    (q - self.vent_flow(pv, at.vent)) / pipe.capacitance,
                ],
                None => [q_net / line_c, 0.0, 0.0],
            }
        };
        let stage = |x: [f64; 3], at: &ValvesAt| rate(x, at, flows(x[0], at));
        let axpy = |x: [f64; 3], a: f64, k: [f64; 3]| [x[0] + a * k[0], x[1] + a * k[1], x[2] + a * k[2]];
        let x = [self.pressure, self.pipe_flow, self.valve_end_pressure];
        let (in0, out0) = flows(x[0], &start);
        let k1 = rate(x, &start, (in0, out0));
        // A settled line (the valves pass the same at the step's three times, and the rate is
        // too small to move the pressure by a rounding step): each later stage would evaluate
        // the same state with the same valves, so it is k1 exactly, and so are the meters'
        // flows at the end. The same numbers, without three stages' capacitance and orifices.
        // A flow valve's spool closing under its overlap passes nothing long before it stops.
        #[cfg(test)]
        let shortcut = !self.every_stage;
        #[cfg(not(test))]
        let shortcut = true;
        let settled = shortcut
            && moving.is_none()
            && start.passes_as(&middle)
            && start.passes_as(&end)
            && axpy(x, 0.5 * h, k1) == x
            && axpy(x, h, k1) == x;
        let (k2, k3, k4) = if settled {
            (k1, k1, k1)
        } else {
            let k2 = stage(axpy(x, 0.5 * h, k1), &middle);
            let k3 = stage(axpy(x, 0.5 * h, k2), &middle);
            (k2, k3, stage(axpy(x, h, k3), &end))
        };
        let next = |i: usize| x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        // The line cannot be pulled below the oil's vapour pressure (it cavitates first).
        let floor = m.vapour;
        let pressure = next(0).max(floor);
        // The flow meters of the bench tests (trapezoid over the step).
        let (in1, out1) = if settled && pressure == x[0] {
            (in0, out0)
        } else {
            flows(pressure, &end)
        };
        #[cfg(test)]
        if settled {
            self.settled_steps += 1;
            self.settled_moving_steps += usize::from(k1[0] != 0.0);
        }
        self.pressure = pressure;
        if moving.is_some() {
            self.pipe_flow = next(1);
            self.valve_end_pressure = next(2).max(floor);
        }
        self.inlet_volume += 0.5 * h * (in0 + in1);
        self.outlet_volume += 0.5 * h * (out0 + out1);
        self.inlet.lift = end.inlet;
        self.outlet.lift = end.outlet;
        self.source_lift = end.source;
        self.vent_lift = end.vent;
    }
}

/// The spool lifts of the flow, source and vent valves at one time within a step, and the
/// flow valves' open fractions.
struct ValvesAt {
    inlet: f64,
    outlet: f64,
    inlet_open: f64,
    outlet_open: f64,
    source: f64,
    vent: f64,
}

impl ValvesAt {
    /// Whether the line's rates at `other` are those at `self` for any state: the same open
    /// fractions and the same source and vent lifts (all that the rates read of the valves).
    fn passes_as(&self, other: &ValvesAt) -> bool {
        self.inlet_open == other.inlet_open
            && self.outlet_open == other.outlet_open
            && self.source == other.source
            && self.vent == other.vent
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clay_core::physics::orifice;

    const PSI: f64 = 6894.757293168361;

    /// Run `supply` for `ticks` 1 ms ticks of 50 µs sub-steps, with `commands(tick)`, calling
    /// `watch` after every sub-step.
    fn drive(
        supply: &mut Supply,
        ticks: usize,
        commands: impl Fn(usize) -> Commands,
        mut watch: impl FnMut(usize, &Supply),
    ) {
        let h = 5e-5;
        for tick in 0..ticks {
            let t0 = tick as f64 * 1e-3;
            supply.command(&commands(tick), t0);
            for k in 0..20 {
                supply.advance(t0 + k as f64 * h, t0 + (k + 1) as f64 * h, 0.0);
                watch(tick, supply);
            }
        }
    }

    fn large_valves(source: bool, vent: bool) -> Commands {
        let mut c = Commands::safe(1, 1);
        c.supply_source_open = source;
        c.supply_vent_open = vent;
        c
    }

    #[test]
    fn a_settled_line_steps_to_the_bit_as_with_every_stage_evaluated() {
        // At rest on the regulator, a row drawing, the flow valves pulsing, the vent opened
        // and shut, at rest again: the shortcut's line is the full computation's, pressure and
        // meters, after every sub-step, and the shortcut is taken in the rests.
        let file = DeviceFile::gt_5x5();
        let phase = |tick: usize| {
            let mut c = large_valves(!(400..700).contains(&tick), (400..500).contains(&tick));
            if (500..600).contains(&tick) {
                c.supply_inlet_duty = 0.6;
                c.supply_outlet_duty = 0.3;
            }
            c
        };
        let row_flow = |tick: usize| if (150..250).contains(&tick) { 2e-6 } else { 0.0 };
        let (mut fast, mut full) = (Supply::new(&file), Supply::new(&file));
        full.every_stage = true;
        let h = 5e-5;
        for tick in 0..1500 {
            let t0 = tick as f64 * 1e-3;
            for s in [&mut fast, &mut full] {
                s.command(&phase(tick), t0);
            }
            for k in 0..20 {
                let (ta, tb) = (t0 + k as f64 * h, t0 + (k + 1) as f64 * h);
                fast.advance(ta, tb, row_flow(tick));
                full.advance(ta, tb, row_flow(tick));
                assert_eq!(fast.pressure().to_bits(), full.pressure().to_bits(), "tick {tick}");
                assert_eq!(fast.valve_end_pressure().to_bits(), full.valve_end_pressure().to_bits());
                assert_eq!(fast.flow_volumes(), full.flow_volumes(), "tick {tick}");
            }
        }
        assert_eq!(full.settled_steps, 0);
        assert!(
            fast.settled_steps > 5_000,
            "the shortcut taken {} times",
            fast.settled_steps
        );
        // …and not only on a line exactly at the regulator's pressure (a rate of zero).
        assert!(
            fast.settled_moving_steps > 100,
            "the shortcut taken with a rate {} times",
            fast.settled_moving_steps
        );
    }

    #[test]
    fn with_the_vent_shut_the_pipe_is_part_of_the_line() {
        // The flow valves pulsing, the vent never opened: the pipe's column never moves and the
        // line is what it is without a pipe, to the bit.
        let with_pipe = DeviceFile::gt_5x5();
        let mut without = with_pipe.clone();
        without.supply_line.vent_pipe_length_m = 0.0;
        let pulsing = |_| {
            let mut c = large_valves(false, false);
            c.supply_inlet_duty = 0.6;
            c.supply_outlet_duty = 0.4;
            c
        };
        let (mut a, mut b) = (Supply::new(&with_pipe), Supply::new(&without));
        drive(&mut a, 300, pulsing, |_, _| {});
        drive(&mut b, 300, pulsing, |_, _| {});
        assert!(!a.pipe_moving);
        assert_eq!(a.pressure(), b.pressure());
        assert_eq!(a.valve_end_pressure(), a.pressure());
    }

    #[test]
    fn an_open_vent_settles_to_the_series_orifice_and_pipe_friction() {
        // Source and vent open together: the line settles where the source's flow equals the
        // vent's, the pipe losing R·q on the way (solved here by bisection, independently of
        // the integrator).
        let file = DeviceFile::gt_5x5();
        let mut s = Supply::new(&file);
        drive(&mut s, 400, |_| large_valves(true, true), |_, _| {});
        let m = SupplyLineModel::from_file(&file);
        let pipe = m.vent_pipe.unwrap();
        let vent_flow = |pv: f64| m.k_source * orifice(pv - m.vent, m.laminar);
        // For a valve-end pressure pv the pipe needs p = pv + R·q(pv); find the pv at which the
        // source delivers q(pv) at that p.
        let mismatch = |pv: f64| {
            let q = vent_flow(pv);
            m.k_source * orifice(m.pump - (pv + pipe.resistance * q), m.laminar) - q
        };
        let (mut lo, mut hi) = (0.0, m.pump);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if mismatch(mid) > 0.0 {
                lo = mid
            } else {
                hi = mid
            }
        }
        let pv = 0.5 * (lo + hi);
        let p = pv + pipe.resistance * vent_flow(pv);
        assert!(
            (s.valve_end_pressure() - pv).abs() < 1.0,
            "{} vs {pv}",
            s.valve_end_pressure()
        );
        assert!((s.pressure() - p).abs() < 1.0, "{} vs {p}", s.pressure());
        assert!((s.pipe_flow - vent_flow(pv)).abs() < 1e-4 * vent_flow(pv));
    }

    #[test]
    fn shutting_the_vent_on_a_moving_column_hammers_within_its_energy() {
        // The line held by the open source, the vent pulsed at 20 Hz (30 %), no damper: each
        // time the vent shuts, the column's flow piles up at the valve and its pressure
        // overshoots the regulator's. The overshoot is bounded by the column's kinetic
        // energy turned into the valve end's compression, Δp ≤ q·√(L/C).
        let mut file = DeviceFile::gt_5x5();
        file.supply_line.damper_air_volume_m3 = 0.0;
        let pipe = VentPipe::from_file(&file).unwrap();
        let mut s = Supply::new(&file);
        let (mut peak, mut low, mut line_peak, mut flow_max) = (f64::MIN, f64::MAX, f64::MIN, 0.0f64);
        drive(
            &mut s,
            1000,
            |tick| large_valves(true, tick % 50 < 15),
            |tick, s| {
                if tick >= 500 {
                    peak = peak.max(s.valve_end_pressure());
                    low = low.min(s.valve_end_pressure());
                    line_peak = line_peak.max(s.pressure());
                    flow_max = flow_max.max(s.pipe_flow.abs());
                }
                assert!(s.pressure().is_finite() && s.valve_end_pressure().is_finite());
            },
        );
        let pump = s.pump_pressure();
        let bound = flow_max * (pipe.inertance / pipe.capacitance).sqrt();
        assert!(
            peak > pump + 1.0 * PSI,
            "the valve end overshoots the regulator: {:.2} psi",
            peak / PSI
        );
        assert!(
            peak < pump + bound,
            "{:.2} psi over, bound {:.2}",
            (peak - pump) / PSI,
            bound / PSI
        );
        assert!(
            line_peak < pump + 0.1 * PSI,
            "the open source holds the line: {:.2} psi",
            line_peak / PSI
        );
        assert!(
            low < 0.5 * pump,
            "opening the vent drops the valve end: {:.2} psi",
            low / PSI
        );
        // The column comes to rest once the vent stays shut, and joins the line.
        drive(&mut s, 400, |_| large_valves(true, false), |_, _| {});
        assert!(!s.pipe_moving);
    }
}
