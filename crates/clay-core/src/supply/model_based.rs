//! Our supply-pressure law: the line model inverted.
//!
//! The line obeys `C(p)·ṗ = q_in − q_out − q_rows` (eq. 6.9 with the damper's air in `C`). With
//! `V = ½·C·e²` for the error `e = r − p` to a reference `r`, asking for
//! `C·ṗ = C·(ṙ + λ·e + λ·ω_i·∫e)` makes `V̇ = −λ·C·e²` up to the integral, which takes the
//! flows the model does not know (its errors, the rows' draw beyond the estimate). The net flow
//! wanted plus the rows' estimated draw is then given to the inlet (if positive) or the outlet
//! (if negative), each valve's open fraction found from its orifice law at the present
//! pressure and its duty from the flow–duty line (dead band, then linear). A setpoint step is
//! ramped at a set fraction of the inlet's (or outlet's) flow, so that the valves never
//! saturate on a step; the integral runs only once the ramp has arrived, so it does not wind up.
//! A small bias flow runs through both valves at once, the net flow being their difference:
//! near zero net flow neither valve crosses its dead band, so neither shuts and reopens (a
//! valve switched on and off around its dead band gives the flow in lumps the integral then
//! chases).

use super::{FlowDuties, LawInput};
use crate::params::DeviceFile;
use crate::physics::SupplyLineModel;

/// The integral runs while the error is under this fraction of the setpoint.
const INTEGRAL_BAND: f64 = 0.1;
/// An easing reference this close to its setpoint has arrived, Pa.
const ARRIVED_PA: f64 = 1.0;

/// The model-based law.
#[derive(Debug, Clone)]
pub struct ModelBasedLaw {
    line: SupplyLineModel,
    bandwidth: f64,
    integral_corner: f64,
    step_fraction: f64,
    approach: f64,
    bias_fraction: f64,
    dead_band: f64,
    saturation: f64,
    linear_max: f64,
    reference: f64,
    /// The setpoint of the last tick (a still one is eased into).
    last_target: f64,
    integral: f64,
}

impl ModelBasedLaw {
    /// The law for a device file's line.
    pub fn new(file: &DeviceFile, line: SupplyLineModel) -> Self {
        let sc = &file.supply_control;
        Self {
            line,
            bandwidth: sc.model_bandwidth_rad_per_s,
            integral_corner: sc.model_integral_rad_per_s,
            step_fraction: sc.model_step_flow_fraction,
            approach: sc.model_approach_time_s,
            bias_fraction: sc.model_bias_flow_fraction,
            dead_band: sc.flow_valve_dead_band,
            saturation: sc.flow_valve_saturation,
            linear_max: sc.flow_valve_linear_max_duty,
            reference: f64::NAN,
            last_target: f64::NAN,
            integral: 0.0,
        }
    }

    /// Start over from the next measurement.
    pub fn reset(&mut self) {
        self.reference = f64::NAN;
        self.last_target = f64::NAN;
        self.integral = 0.0;
    }

    /// The duty that opens a flow valve to fraction `a` of its orifice (0 shuts it). Between
    /// the top of the linear part and full flow the valve has no duty of its own: the nearer
    /// of the two is taken.
    fn duty(&self, a: f64) -> f64 {
        if a <= 0.0 {
            return 0.0;
        }
        let linear = self.dead_band + a.min(1.0) * (self.saturation - self.dead_band);
        if linear <= self.linear_max {
            return linear;
        }
        let top = (self.linear_max - self.dead_band) / (self.saturation - self.dead_band);
        if a < 0.5 * (top + 1.0) {
            self.linear_max
        } else {
            1.0
        }
    }

    /// This tick's duties.
    pub fn update(&mut self, input: &LawInput) -> FlowDuties {
        let line = &self.line;
        let p = input.measured;
        let c = line.capacitance(p);
        if self.reference.is_nan() {
            self.reference = p;
        }
        // Ramp the reference towards the setpoint no faster than the valves can follow from
        // the device file's regulator: a stronger pump than the file's makes no faster ramp
        // (only more margin), since the valves' latency, not their flow, then sets the
        // overshoot.
        let pump = input.pump;
        let up = self.step_fraction * line.inlet_flow(pump.min(line.pump), p, 1.0) / c;
        let down = self.step_fraction * line.outlet_flow(p, 1.0) / c;
        let previous = self.reference;
        let distance = input.target - previous;
        let mut step = distance.clamp(-down * input.dt, up * input.dt);
        // Towards a setpoint that holds still, the ramp eases in over the approach time: the
        // valves, their PWM and the sensor's average answer some 10 ms late, and a ramp that
        // stopped dead would still be filling the line when it arrived. A moving setpoint (a
        // profile) is followed as it is.
        if input.target == self.last_target && self.approach > 0.0 {
            let eased = distance * (input.dt / self.approach).min(1.0);
            if step.abs() > eased.abs() {
                step = eased;
            }
            if distance.abs() < ARRIVED_PA {
                step = distance;
            }
        }
        self.last_target = input.target;
        self.reference = previous + step;
        let rate = step / input.dt;
        let error = self.reference - p;
        let wanted = c * (rate + self.bandwidth * (error + self.integral_corner * self.integral));
        let net = wanted + input.row_draw;
        let (full_in, full_out) = (
            line.inlet_flow(pump, p, 1.0).max(1e-12),
            line.outlet_flow(p, 1.0).max(1e-12),
        );
        let bias = self.bias_fraction * full_in.min(full_out);
        let (mut q_in, mut q_out) = (bias + net.max(0.0), bias + (-net).max(0.0));
        // Where the acting valve would saturate, the bias gives way first: the other valve
        // closes by as much, so the net flow stays what was asked as long as it can.
        let excess = (q_in - full_in).max(q_out - full_out).max(0.0);
        q_in = (q_in - excess).max(0.0);
        q_out = (q_out - excess).max(0.0);
        let (a_in, a_out) = (q_in / full_in, q_out / full_out);
        // Integrate only once the reference has reached the setpoint and the line is near it
        // (a ramp's lag behind it is the valves', not a flow the model misses) and while the
        // valve that would act is not saturated: no wind-up.
        let saturated = (error > 0.0 && a_in >= 1.0) || (error < 0.0 && a_out >= 1.0);
        if self.reference == input.target && error.abs() < INTEGRAL_BAND * input.target && !saturated {
            self.integral += error * input.dt;
        }
        FlowDuties {
            inlet: self.duty(a_in),
            outlet: self.duty(a_out),
        }
    }
}
