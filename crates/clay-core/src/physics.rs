//! One pin's physics: the resolved parameters and the right-hand side of its equations. The
//! twin integrates this model; the extended Kalman filter of the cell level uses the same
//! parameters (of the nominal pin) in its reduced model, so the two cannot drift apart.
//!
//! The supply pressure is not a parameter of the pin: it is an input (the supply line's
//! pressure at this instant), so that a dynamic supply line feeds every pin.
//!
//! States integrated here: bottom-chamber pressure `p1`, height `y`, velocity `v`. The spool
//! opening `xv` is solved in closed form by the caller (eq. 4.10 between switching events) and
//! enters as an input. The top chamber is quasi-static (eq. 4.34, `C2 ≈ 0`): its pressure `p2`
//! follows algebraically from the flow through the top port (eq. 4.5, 4.12).

use crate::io::PinCoord;
use crate::params::DeviceFile;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64;

/// The per-pin values that differ between pins, resolved (spread and overrides applied).
struct Resolved {
    supply_cd: f64,
    sink_cd: f64,
    coulomb: f64,
    viscous: f64,
    leakage: f64,
    opening_delay: f64,
    /// Bulk modulus of the open control adapter's membrane, Pa.
    membrane: f64,
}

impl Resolved {
    /// The device file's nominal values.
    fn nominal(file: &DeviceFile) -> Self {
        Self {
            supply_cd: file.valve.supply_discharge_coeff,
            sink_cd: file.valve.sink_discharge_coeff,
            coulomb: file.pin.coulomb_friction_n,
            viscous: file.pin.viscous_damping_n_s_per_m,
            leakage: file.pin.leakage_m3_per_pa_s,
            opening_delay: file.valve.opening_delay_s,
            membrane: file.pin.membrane_bulk_modulus_pa,
        }
    }
}

/// Parameters of one pin, in SI units, with the derived flow gains precomputed.
#[derive(Debug, Clone, PartialEq)]
pub struct PinModel {
    /// Stroke, m.
    pub stroke: f64,
    /// Moving mass, kg.
    pub mass: f64,
    /// Bottom piston area, m².
    pub a1: f64,
    /// Top annulus (and top port) area, m².
    pub a2: f64,
    /// Viscous friction, N·s/m.
    pub viscous: f64,
    /// Coulomb friction, N.
    pub coulomb: f64,
    /// Coulomb smoothing speed, m/s.
    pub smoothing_speed: f64,
    /// Gravity, m/s².
    pub gravity: f64,
    /// Bottom-chamber capacitance with the adapter open (oil + membrane), m³/Pa.
    pub c1_open: f64,
    /// Bottom-chamber capacitance with the adapter sealed (oil and the air-backed membrane),
    /// m³/Pa.
    pub c1_sealed: f64,
    /// Leakage past the piston, m³/(Pa·s).
    pub leakage: f64,
    /// Return pressure on the top chamber, Pa.
    pub ret: f64,
    /// Sink pressure, Pa.
    pub sink: f64,
    /// Cavitation floor, Pa.
    pub vapour: f64,
    /// `cd · A_orifice · sqrt(2/ρ)` of the supply path, m³/(s·√Pa).
    pub k_supply: f64,
    /// `cd · A_orifice · sqrt(2/ρ)` of the sink path, m³/(s·√Pa).
    pub k_sink: f64,
    /// `cd2 · A2 · sqrt(2/ρ)` of the top port, m³/(s·√Pa).
    pub k_top: f64,
    /// Laminar transition pressure of the orifice law, Pa.
    pub laminar: f64,
    /// Spool time constant, s.
    pub tau_spool: f64,
    /// Fraction of the spool lift with no orifice area.
    pub overlap: f64,
    /// Pull-in delay, s.
    pub opening_delay: f64,
    /// Drop-out delay, s.
    pub closing_delay: f64,
    /// PWM period, s.
    pub pwm_period: f64,
    /// Reciprocals the right-hand side multiplies by instead of dividing (it runs at every
    /// integration stage of every pin): 1/mass, 1/C1 open and sealed, 1/k_top².
    pub(crate) inv_mass: f64,
    inv_c1_open: f64,
    inv_c1_sealed: f64,
    inv_k_top2: f64,
}

/// Inputs of the right-hand side that are not integrated states.
#[derive(Debug, Clone, Copy)]
pub struct Inputs {
    /// Oil flowing into the bottom chamber from the row channel, m³/s.
    pub valve_flow: f64,
    /// Whether the column's control adapter is open.
    pub adapter_open: bool,
    /// Downward force of the environment on the pin, N.
    pub external_force: f64,
}

/// Time derivatives of `(p1, y, v)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Derivatives {
    /// dp1/dt, Pa/s.
    pub dp1: f64,
    /// dy/dt, m/s.
    pub dy: f64,
    /// dv/dt, m/s².
    pub dv: f64,
}

/// `tanh(x)` through one `exp`: `1 − 2/(e^{2x} + 1)`, within a few ulps of `f64::tanh` in
/// absolute terms and about three times faster (the smoothed Coulomb friction evaluates it at
/// every integration stage of every pin).
/// Beyond |x| = 20 the formula rounds to ±1 exactly, so the `exp` is skipped (a pin moving
/// faster than 20 smoothing speeds is in full Coulomb friction).
#[inline]
pub fn fast_tanh(x: f64) -> f64 {
    if x.abs() >= 20.0 {
        return x.signum();
    }
    if x == 0.0 {
        // A pin at rest (on a stop, or not yet moving): the formula's +0 without its exponential.
        return 0.0;
    }
    1.0 - 2.0 / ((2.0 * x).exp() + 1.0)
}

/// Turbulent orifice law `sgn(Δp)·√|Δp|`, made laminar below `laminar` Pa so that its slope
/// stays finite at Δp = 0.
#[inline]
pub fn orifice(dp: f64, laminar: f64) -> f64 {
    dp / (dp * dp + laminar * laminar).sqrt().sqrt()
}

/// Slope of [`orifice`] with respect to `dp`: `(dp²/2 + l²) / (dp² + l²)^1.25`, the power taken
/// as `s·s^¼` (two square roots).
#[inline]
pub fn orifice_slope(dp: f64, laminar: f64) -> f64 {
    let l2 = laminar * laminar;
    let s = dp * dp + l2;
    (0.5 * dp * dp + l2) / (s * s.sqrt().sqrt())
}

/// [`orifice`] and [`orifice_slope`] at one `dp`, sharing their root: bit for bit the two.
#[inline]
pub fn orifice_and_slope(dp: f64, laminar: f64) -> (f64, f64) {
    let l2 = laminar * laminar;
    let s = dp * dp + l2;
    let root = s.sqrt().sqrt();
    (dp / root, (0.5 * dp * dp + l2) / (s * root))
}

/// Flow through a valve passing `k` (m³/(s·√Pa)) fully open at `opening` (0–1) across `dp` Pa:
/// `k·opening·orifice(dp)`, and no square root for a shut valve (most valves, most of the time).
#[inline]
pub fn valve_orifice_flow(k: f64, opening: f64, dp: f64, laminar: f64) -> f64 {
    if opening == 0.0 {
        return 0.0;
    }
    k * opening * orifice(dp, laminar)
}

impl PinModel {
    /// The nominal pin of a device file: no spread, no override (what a model-based estimator
    /// assumes of every pin of a unit not calibrated).
    pub fn nominal(file: &DeviceFile) -> Self {
        Self::build(file, Resolved::nominal(file))
    }

    /// The controllers' model of pin `index` (pin-id order, as the feed-forward's lines): the
    /// nominal pin with the values the unit's calibration (`dclay calibrate`) identified for
    /// it, or the nominal pin where the file has no calibration or none for that pin. Unlike
    /// [`PinModel::for_pin`] it never reads the spread: that is the twin's truth.
    pub fn calibrated(file: &DeviceFile, index: usize) -> Self {
        let mut r = Resolved::nominal(file);
        if let Some(cal) = file.calibration.as_ref().filter(|c| index < c.coulomb_friction_n.len()) {
            r.supply_cd = cal.supply_discharge_coeff[index];
            r.sink_cd = cal.sink_discharge_coeff[index];
            r.coulomb = cal.coulomb_friction_n[index];
            r.viscous = cal.viscous_damping_n_s_per_m[index];
            r.leakage = cal.leakage_m3_per_pa_s[index];
            r.opening_delay = cal.opening_delay_s[index].min(1.0 / file.valve.pwm_frequency_hz);
            r.membrane = cal.membrane_bulk_modulus_pa[index];
        }
        Self::build(file, r)
    }

    /// The nominal pin of a device file, with the spread and the override of pin `coord`.
    pub fn for_pin(file: &DeviceFile, coord: PinCoord) -> Self {
        let p = &file.pin;
        let v = &file.valve;
        let id = coord.id(file.device.cols) as u64;
        // One independent stream per pin id: the spread of a pin does not depend on how many
        // pins a simulation has.
        let mut rng = Pcg64::seed_from_u64(file.spread.seed ^ id.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let mut factor = |rel_std: f64| -> f64 {
            let z: f64 = StandardNormal.sample(&mut rng);
            (1.0 + rel_std * z.clamp(-3.0, 3.0)).max(0.1)
        };
        let s = &file.spread;
        let cd_factor = factor(s.discharge_coeff_rel_std);
        let mut supply_cd = (v.supply_discharge_coeff * cd_factor).min(1.0);
        let mut sink_cd = (v.sink_discharge_coeff * cd_factor).min(1.0);
        let mut coulomb = p.coulomb_friction_n * factor(s.coulomb_friction_rel_std);
        let mut viscous = p.viscous_damping_n_s_per_m * factor(s.viscous_damping_rel_std);
        let mut leakage = p.leakage_m3_per_pa_s * factor(s.leakage_rel_std);
        let period = 1.0 / v.pwm_frequency_hz;
        let mut opening_delay = (v.opening_delay_s * factor(s.opening_delay_rel_std)).min(period);
        if let Some(o) = file.override_for(coord.x, coord.y) {
            supply_cd = o.supply_discharge_coeff.unwrap_or(supply_cd);
            sink_cd = o.sink_discharge_coeff.unwrap_or(sink_cd);
            coulomb = o.coulomb_friction_n.unwrap_or(coulomb);
            viscous = o.viscous_damping_n_s_per_m.unwrap_or(viscous);
            leakage = o.leakage_m3_per_pa_s.unwrap_or(leakage);
            opening_delay = o.opening_delay_s.unwrap_or(opening_delay);
        }
        Self::build(
            file,
            Resolved {
                supply_cd,
                sink_cd,
                coulomb,
                viscous,
                leakage,
                opening_delay,
                membrane: p.membrane_bulk_modulus_pa,
            },
        )
    }

    fn build(file: &DeviceFile, r: Resolved) -> Self {
        let p = &file.pin;
        let v = &file.valve;
        let period = 1.0 / v.pwm_frequency_hz;
        let root = (2.0 / file.fluid.density_kg_per_m3).sqrt();
        let Resolved {
            supply_cd,
            sink_cd,
            coulomb,
            viscous,
            leakage,
            opening_delay,
            membrane,
        } = r;
        // C1 = V (1/βf + 1/βc), eq. 4.13 (the file's own is `bottom_capacitance_m3_per_pa`).
        let c1_open = p.chamber_volume_m3 * (1.0 / file.fluid.bulk_modulus_pa + 1.0 / membrane);
        let c1_sealed =
            p.chamber_volume_m3 * (1.0 / file.fluid.bulk_modulus_pa + 1.0 / file.adapter.sealed_bulk_modulus_pa);
        let k_top = p.top_port_discharge_coeff * p.top_area_m2 * root;
        Self {
            stroke: p.stroke_m,
            mass: p.mass_kg,
            a1: p.bottom_area_m2,
            a2: p.top_area_m2,
            viscous,
            coulomb,
            smoothing_speed: p.friction_smoothing_speed_m_per_s,
            gravity: p.gravity_m_per_s2,
            c1_open,
            c1_sealed,
            leakage,
            ret: file.supply.return_pressure_pa,
            sink: file.supply.sink_pressure_pa,
            vapour: file.fluid.vapour_pressure_pa,
            k_supply: supply_cd * v.orifice_area_m2 * root,
            k_sink: sink_cd * v.orifice_area_m2 * root,
            k_top,
            laminar: v.laminar_transition_pa,
            tau_spool: v.spool_time_constant_s,
            overlap: v.spool_overlap,
            opening_delay,
            closing_delay: v.closing_delay_s,
            pwm_period: period,
            inv_mass: 1.0 / p.mass_kg,
            inv_c1_open: 1.0 / c1_open,
            inv_c1_sealed: 1.0 / c1_sealed,
            inv_k_top2: 1.0 / (k_top * k_top),
        }
    }

    /// Mean opening of the row valve (fraction of its orifice) over a PWM period at duty
    /// magnitude `u`, in the valve's periodic steady state: the coil drives the spool from the
    /// pull-in delay after the rising edge to the drop-out delay after the falling edge, the
    /// spool lifts and falls with its time constant, and passes no flow within its overlap.
    /// Closed form; what the valve's timing alone makes of a duty (its dead band, its toe and
    /// its saturation), for a model that needs the flow at low duties.
    pub fn mean_opening(&self, u: f64) -> f64 {
        let (t, tau, o) = (self.pwm_period, self.tau_spool, self.overlap);
        let u = u.abs().min(1.0);
        if u >= 1.0 {
            return 1.0;
        }
        // The coil holds the spool for `driven` of each period (none for a pulse shorter than
        // the pull-in delay; all of it when the gap is shorter than the drop-out delay).
        let width = u * t;
        if width <= self.opening_delay {
            return 0.0;
        }
        if t - width <= self.closing_delay {
            return 1.0;
        }
        let driven = (width + self.closing_delay - self.opening_delay).min(t);
        // Periodic lift: peak `l1` at the end of the drive, `l0` at its start.
        let l1 = (1.0 - (-driven / tau).exp()) / (1.0 - (-t / tau).exp());
        let l0 = l1 * (-(t - driven) / tau).exp();
        if l1 <= o {
            return 0.0;
        }
        // Rising: above the overlap from `t1` to the end of the drive.
        let t1 = if l0 >= o {
            0.0
        } else {
            -tau * ((1.0 - o) / (1.0 - l0)).ln()
        };
        let rise = (1.0 - o) * (driven - t1) - (1.0 - l0) * tau * ((-t1 / tau).exp() - (-driven / tau).exp());
        // Falling: above the overlap for `t2` after the drive ends (or the whole gap).
        let gap = t - driven;
        let t2 = (tau * (l1 / o).ln()).min(gap);
        let fall = l1 * tau * (1.0 - (-t2 / tau).exp()) - o * t2;
        ((rise + fall) / ((1.0 - o) * t)).clamp(0.0, 1.0)
    }

    /// Bottom-chamber pressure that holds the pin at rest with no friction, Pa.
    pub fn rest_pressure(&self) -> f64 {
        (self.ret * self.a2 + self.mass * self.gravity) / self.a1
    }

    /// Top-chamber pressure for a given velocity and bottom pressure (quasi-static top chamber).
    #[inline]
    pub fn top_pressure(&self, p1: f64, v: f64) -> f64 {
        // Flow leaving through the top port: swept annulus volume plus leakage past the piston.
        let q_top = self.a2 * v + self.leakage * (p1 - self.ret);
        self.ret + q_top * q_top.abs() * self.inv_k_top2
    }

    /// Fraction of the orifice area uncovered at spool lift `lift`: nothing until the lift
    /// passes the overlap, then linear to fully open.
    #[inline]
    pub fn open_fraction(&self, lift: f64) -> f64 {
        ((lift - self.overlap) / (1.0 - self.overlap)).clamp(0.0, 1.0)
    }

    /// Flow through this pin's row valve into a channel at pressure `p`, m³/s, at spool lift
    /// `lift` with the source selected by `direction` (+1 the supply line at `supply` Pa, −1
    /// the sink).
    #[inline]
    pub fn valve_flow(&self, supply: f64, p: f64, lift: f64, direction: f64) -> f64 {
        let area = self.open_fraction(lift);
        if direction >= 0.0 {
            self.k_supply * area * orifice(supply - p, self.laminar)
        } else {
            -self.k_sink * area * orifice(p - self.sink, self.laminar)
        }
    }

    /// Derivative of [`PinModel::valve_flow`] with respect to the channel pressure (≤ 0).
    #[inline]
    pub fn valve_flow_slope(&self, supply: f64, p: f64, lift: f64, direction: f64) -> f64 {
        let area = self.open_fraction(lift);
        let dp = if direction >= 0.0 { supply - p } else { p - self.sink };
        -(if direction >= 0.0 { self.k_supply } else { self.k_sink }) * area * orifice_slope(dp, self.laminar)
    }

    /// The same pin with the open bottom chamber's compliance `c1_open`, m³/Pa.
    pub fn with_c1_open(mut self, c1_open: f64) -> Self {
        self.c1_open = c1_open;
        self.inv_c1_open = 1.0 / c1_open;
        self
    }

    /// `1/c1` for a bottom-chamber compliance `c1` (the open or the sealed one, precomputed;
    /// any other divided out).
    #[inline]
    pub(crate) fn inv_c1(&self, c1: f64) -> f64 {
        if c1 == self.c1_sealed {
            self.inv_c1_sealed
        } else if c1 == self.c1_open {
            self.inv_c1_open
        } else {
            1.0 / c1
        }
    }

    /// Right-hand side of the pin's equations (eq. 4.3, 4.4–4.7, 4.11 with 4.13, 4.34).
    #[inline]
    pub fn derivatives(&self, p1: f64, y: f64, v: f64, input: &Inputs) -> Derivatives {
        let at_bottom = y <= 0.0 && v <= 0.0;
        let at_top = y >= self.stroke && v >= 0.0;
        let v_free = if at_bottom || at_top { 0.0 } else { v };
        let p2 = self.top_pressure(p1, v_free);
        let leak = self.leakage * (p1 - p2);
        let inv_c1 = if input.adapter_open {
            self.inv_c1_open
        } else {
            self.inv_c1_sealed
        };
        let q_in = if input.adapter_open { input.valve_flow } else { 0.0 };
        let mut dp1 = (q_in - self.a1 * v_free - leak) * inv_c1;
        if p1 <= self.vapour && dp1 < 0.0 {
            dp1 = 0.0;
        }
        let force = p1 * self.a1
            - p2 * self.a2
            - self.viscous * v_free
            - self.coulomb * fast_tanh(v_free / self.smoothing_speed)
            - self.mass * self.gravity
            - input.external_force;
        let mut dv = force * self.inv_mass;
        // The end stops carry whatever pushes the pin into them.
        if (at_bottom && dv < 0.0) || (at_top && dv > 0.0) {
            dv = 0.0;
        }
        Derivatives { dp1, dy: v_free, dv }
    }
}

/// The supply line's parameters, resolved: the line's compliance (oil and the air pulse damper)
/// and the flow laws of its valves (thesis eq. 6.1–6.2, 6.9). The twin integrates it; the
/// model-based pressure controller inverts it.
#[derive(Debug, Clone, PartialEq)]
pub struct SupplyLineModel {
    /// The regulator's pressure, Pa gauge.
    pub pump: f64,
    /// The vent's pressure, Pa gauge.
    pub vent: f64,
    /// Atmospheric pressure, Pa absolute.
    pub atmosphere: f64,
    /// Compliance of the line's oil and tubing, m³/Pa.
    pub oil_capacitance: f64,
    /// Air in the damper at atmospheric pressure, m³.
    pub air_volume: f64,
    /// Polytropic index of that air.
    pub polytropic: f64,
    /// `cd · A · sqrt(2/ρ)` of one side's micro-valve pair fully open, m³/(s·√Pa).
    pub k_flow: f64,
    /// The same of a source-selection valve.
    pub k_source: f64,
    /// Fraction of a flow valve's lift that uncovers no area.
    pub overlap: f64,
    /// Stroke time constant of the source-selection valves, s.
    pub source_tau: f64,
    /// Laminar transition of the orifice law, Pa.
    pub laminar: f64,
    /// The pipe to the large outlet (vent) valve, if the valve is not on the line itself.
    pub vent_pipe: Option<VentPipe>,
    /// Gauge pressure below which the oil cavitates, Pa (the line cannot be pulled under it).
    pub vapour: f64,
}

/// The pipe from the line to the large outlet (vent) valve, lumped: the inertance and the
/// laminar friction of its oil column, and the compliance of its oil at the valve's end. Its
/// oil is part of the line's volume. Closing the valve on a moving column raises the valve-end
/// pressure (the water hammer); opening it drops the pressure as the column accelerates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VentPipe {
    /// `ρ·ℓ/A`, Pa·s²/m³.
    pub inertance: f64,
    /// Hagen–Poiseuille `128·μ·ℓ/(π·d⁴)`, Pa·s/m³.
    pub resistance: f64,
    /// `V_pipe/β` of the line, m³/Pa.
    pub capacitance: f64,
}

impl VentPipe {
    /// The pipe of a device file's line (None when its length is 0).
    pub fn from_file(file: &DeviceFile) -> Option<Self> {
        let sl = &file.supply_line;
        let (length, d) = (sl.vent_pipe_length_m, sl.vent_pipe_diameter_m);
        if length <= 0.0 {
            return None;
        }
        let area = std::f64::consts::PI * d * d / 4.0;
        Some(Self {
            inertance: file.fluid.density_kg_per_m3 * length / area,
            resistance: 128.0 * sl.vent_pipe_oil_viscosity_pa_s * length / (std::f64::consts::PI * d.powi(4)),
            capacitance: area * length / sl.line_bulk_modulus_pa,
        })
    }

    /// Undamped natural frequency of the oil column against its own compliance, rad/s.
    pub fn natural_frequency(&self) -> f64 {
        1.0 / (self.inertance * self.capacitance).sqrt()
    }
}

impl SupplyLineModel {
    /// The supply line of a device file.
    pub fn from_file(file: &DeviceFile) -> Self {
        let sl = &file.supply_line;
        let root = (2.0 / file.fluid.density_kg_per_m3).sqrt();
        Self {
            pump: file.supply.supply_pressure_pa,
            vent: sl.vent_pressure_pa,
            atmosphere: sl.atmospheric_pressure_pa,
            oil_capacitance: sl.line_volume_m3 / sl.line_bulk_modulus_pa,
            air_volume: sl.damper_air_volume_m3,
            polytropic: sl.damper_polytropic_index,
            k_flow: sl.micro_valves_per_side as f64
                * sl.micro_valve_discharge_coeff
                * sl.micro_valve_orifice_area_m2
                * root,
            k_source: sl.source_valve_discharge_coeff * sl.source_valve_orifice_area_m2 * root,
            overlap: sl.micro_valve_spool_overlap,
            source_tau: sl.source_valve_time_constant_s,
            laminar: file.valve.laminar_transition_pa,
            vent_pipe: VentPipe::from_file(file),
            vapour: file.fluid.vapour_pressure_pa,
        }
    }

    /// Compliance of the line at gauge pressure `p`, m³/Pa (the vent pipe's oil included):
    /// the oil's plus the damper's air,
    /// `V_air / (n·p_abs)` with `V_air = V0·(p_atm/p_abs)^(1/n)`.
    pub fn capacitance(&self, p: f64) -> f64 {
        let absolute = (p + self.atmosphere).max(0.05 * self.atmosphere);
        if self.polytropic == 1.0 {
            // Isothermal air (the device file's): V0·p_atm/p_abs², one division, no power.
            return self.oil_capacitance + self.air_volume * self.atmosphere / (absolute * absolute);
        }
        let air = self.air_volume * (self.atmosphere / absolute).powf(1.0 / self.polytropic);
        self.oil_capacitance + air / (self.polytropic * absolute)
    }

    /// Fraction of a flow valve's orifice uncovered at spool lift `lift`.
    pub fn open_fraction(&self, lift: f64) -> f64 {
        ((lift - self.overlap) / (1.0 - self.overlap)).clamp(0.0, 1.0)
    }

    /// Flow through the inlet pair at open fraction `a` from the regulator at `pump` into the
    /// line at `p`, m³/s (eq. 6.1).
    pub fn inlet_flow(&self, pump: f64, p: f64, a: f64) -> f64 {
        valve_orifice_flow(self.k_flow, a, pump - p, self.laminar)
    }

    /// Flow through the outlet pair at open fraction `a` from the line at `p` to the vent,
    /// m³/s (eq. 6.2).
    pub fn outlet_flow(&self, p: f64, a: f64) -> f64 {
        valve_orifice_flow(self.k_flow, a, p - self.vent, self.laminar)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_orifice_and_its_slope_together_are_each_alone_bit_for_bit() {
        for laminar in [0.0, 50.0, 2e3] {
            for k in -3000..=3000 {
                let dp = k as f64 * 57.3 + 0.01 * (k as f64).sin();
                let (flow, slope) = super::orifice_and_slope(dp, laminar);
                if laminar == 0.0 && dp == 0.0 {
                    continue;
                }
                assert_eq!(flow.to_bits(), super::orifice(dp, laminar).to_bits(), "dp = {dp}");
                assert_eq!(
                    slope.to_bits(),
                    super::orifice_slope(dp, laminar).to_bits(),
                    "dp = {dp}"
                );
            }
        }
    }

    #[test]
    fn fast_tanh_matches_the_library_tanh() {
        for k in -4000..=4000 {
            let x = k as f64 * 0.01;
            assert!((super::fast_tanh(x) - x.tanh()).abs() < 1e-15, "x = {x}");
        }
        assert_eq!(super::fast_tanh(1e6), 1.0);
        // The shortcut past |x| = 20 gives what the formula would.
        for x in [20.0, 25.0, 300.0] {
            assert_eq!(super::fast_tanh(x), 1.0 - 2.0 / ((2.0f64 * x).exp() + 1.0));
            assert_eq!(super::fast_tanh(-x), 1.0 - 2.0 / ((-2.0f64 * x).exp() + 1.0));
        }
        assert_eq!(super::fast_tanh(-1e6), -1.0);
        assert!(super::fast_tanh(f64::NAN).is_nan());
    }

    /// The closed-form mean opening against the spool's first-order lift integrated finely
    /// over many PWM periods (the periodic steady state reached), at duties across the dead
    /// band, the toe, the linear part and the saturation.
    #[test]
    fn the_mean_opening_matches_the_spool_integrated_over_its_periods() {
        let file = crate::params::DeviceFile::gt_5x5();
        let pin = super::PinModel::nominal(&file);
        let (t, tau, o) = (pin.pwm_period, pin.tau_spool, pin.overlap);
        let steps = 20_000;
        let h = t / steps as f64;
        for k in 0..=40 {
            let u = k as f64 / 40.0;
            let (mut lift, mut sum) = (0.0f64, 0.0);
            for period in 0..30 {
                for n in 0..steps {
                    let now = (n as f64 + 0.5) * h;
                    // The coil holds the spool from the pull-in delay after the rising edge
                    // to the drop-out delay after the falling one (which may fall in the next
                    // period); a pulse shorter than the pull-in never drives it.
                    let (w, on, off) = (u * t, pin.opening_delay, u * t + pin.closing_delay);
                    let driven = u >= 1.0
                        || t - w <= pin.closing_delay
                        || (w > on && ((now >= on && now < off) || now < off - t));
                    let target = if driven { 1.0 } else { 0.0 };
                    lift += (target - lift) * (1.0 - (-h / tau).exp());
                    if period == 29 {
                        sum += ((lift - o) / (1.0 - o)).clamp(0.0, 1.0);
                    }
                }
            }
            let numeric = sum / steps as f64;
            let closed = pin.mean_opening(u);
            assert!(
                (closed - numeric).abs() < 2e-3,
                "u = {u}: closed form {closed}, integrated {numeric}"
            );
        }
    }
}
