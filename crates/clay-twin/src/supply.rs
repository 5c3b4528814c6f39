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
//! The continuity equation `C(p)·dp/dt = q_in + q_source − q_out − q_vent − q_rows` is
//! integrated with RK4 between the flow valves' switching events, like the rows. Within each
//! 50 µs sub-step the rows are integrated first at the line pressure of the sub-step's start
//! and report the volume they drew; the line then takes that draw as a constant flow over the
//! sub-step (operator splitting; the line's time constant, tens of milliseconds with the
//! damper, is long next to the sub-step).

use crate::valve::{PwmValve, EVENT_EPS};
use clay_core::params::DeviceFile;
use clay_core::physics::{orifice, SupplyLineModel};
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
}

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
        self.inlet.reset(time);
        self.outlet.reset(time);
    }

    /// Net flow into the line at pressure `p` with flow-valve lifts `inlet_lift`,
    /// `outlet_lift` and source/vent valve lifts `source`, `vent`, m³/s, less the rows' draw.
    fn net_flow(&self, p: f64, inlet_lift: f64, outlet_lift: f64, source: f64, vent: f64, rows: f64) -> f64 {
        let m = &self.model;
        let pump = self.pump_pressure();
        let q_in = m.inlet_flow(pump, p, m.open_fraction(inlet_lift));
        let q_out = m.outlet_flow(p, m.open_fraction(outlet_lift));
        let q_source = m.k_source * source * orifice(pump - p, m.laminar);
        let q_vent = m.k_source * vent * orifice(p - m.vent, m.laminar);
        q_in + q_source - q_out - q_vent - rows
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

    /// One RK4 step of the line pressure from `ta` to `tb` (no valve event in between; the
    /// spools and the source valves move in closed form).
    fn integrate(&mut self, ta: f64, tb: f64, source_target: f64, vent_target: f64, row_flow: f64) {
        let h = tb - ta;
        let tau = self.model.source_tau;
        let (s0, v0) = (self.source_lift, self.vent_lift);
        let first_order = |x0: f64, target: f64, dt: f64| target + (x0 - target) * (-dt / tau).exp();
        let rate = |p: f64, dt: f64| {
            let q = self.net_flow(
                p,
                self.inlet.lift_after(dt),
                self.outlet.lift_after(dt),
                first_order(s0, source_target, dt),
                first_order(v0, vent_target, dt),
                row_flow,
            );
            q / self.model.capacitance(p)
        };
        let p = self.pressure;
        let pump = self.pump_pressure();
        let m = &self.model;
        let flows = |p: f64, dt: f64| {
            (
                m.inlet_flow(pump, p, m.open_fraction(self.inlet.lift_after(dt))),
                m.outlet_flow(p, m.open_fraction(self.outlet.lift_after(dt))),
            )
        };
        let (in0, out0) = flows(p, 0.0);
        let k1 = rate(p, 0.0);
        let k2 = rate(p + 0.5 * h * k1, 0.5 * h);
        let k3 = rate(p + 0.5 * h * k2, 0.5 * h);
        let k4 = rate(p + h * k3, h);
        // The line cannot be pulled below the oil's vapour pressure (it cavitates first).
        self.pressure = (p + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)).max(-0.9 * self.model.atmosphere);
        // The flow meters of the bench tests (trapezoid over the step).
        let (in1, out1) = flows(self.pressure, h);
        self.inlet_volume += 0.5 * h * (in0 + in1);
        self.outlet_volume += 0.5 * h * (out0 + out1);
        self.inlet.lift = self.inlet.lift_after(h);
        self.outlet.lift = self.outlet.lift_after(h);
        self.source_lift = first_order(s0, source_target, h);
        self.vent_lift = first_order(v0, vent_target, h);
    }
}
