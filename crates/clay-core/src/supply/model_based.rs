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

use super::{FlowDuties, LawInput};
use crate::params::DeviceFile;
use crate::physics::SupplyLineModel;

/// The integral runs while the error is under this fraction of the setpoint.
const INTEGRAL_BAND: f64 = 0.1;

/// The model-based law.
#[derive(Debug, Clone)]
pub struct ModelBasedLaw {
    line: SupplyLineModel,
    bandwidth: f64,
    integral_corner: f64,
    step_fraction: f64,
    dead_band: f64,
    saturation: f64,
    reference: f64,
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
            dead_band: sc.flow_valve_dead_band,
            saturation: sc.flow_valve_saturation,
            reference: f64::NAN,
            integral: 0.0,
        }
    }

    /// Start over from the next measurement.
    pub fn reset(&mut self) {
        self.reference = f64::NAN;
        self.integral = 0.0;
    }

    /// The duty that opens a flow valve to fraction `a` of its orifice (0 shuts it).
    fn duty(&self, a: f64) -> f64 {
        if a <= 0.0 {
            0.0
        } else {
            (self.dead_band + a.min(1.0) * (self.saturation - self.dead_band)).min(1.0)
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
        // Ramp the reference towards the setpoint no faster than the valves can follow.
        let pump = input.pump;
        let up = self.step_fraction * line.inlet_flow(pump, p, 1.0) / c;
        let down = self.step_fraction * line.outlet_flow(p, 1.0) / c;
        let previous = self.reference;
        let step = (input.target - previous).clamp(-down * input.dt, up * input.dt);
        self.reference = previous + step;
        let rate = step / input.dt;
        let error = self.reference - p;
        let wanted = c * (rate + self.bandwidth * (error + self.integral_corner * self.integral));
        let net = wanted + input.row_draw;
        let (a_in, a_out) = if net >= 0.0 {
            (net / line.inlet_flow(pump, p, 1.0).max(1e-12), 0.0)
        } else {
            (0.0, -net / line.outlet_flow(p, 1.0).max(1e-12))
        };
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
