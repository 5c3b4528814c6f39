//! The supply level (thesis ch. 6): the supply line's pressure, regulated with the inlet and
//! outlet flow valves from the one line pressure sensor.
//!
//! While no setpoint is given the line sits on its regulator (the large source-selection valve
//! open, the flow valves closed). A setpoint — a constant or a profile of `(time, pressure)`
//! points — closes the source valve and hands the flow valves to one of two laws:
//!
//! * [`thesis::ThesisLaw`] — eq. 6.12–6.15: inlet duty proportional to the setpoint, outlet
//!   duty PI on the running-average pressure while the line is above the setpoint;
//! * [`model_based::ModelBasedLaw`] — ours: the line model inverted (the flow the line needs
//!   is its compliance times the rate wanted plus what the rows draw), each valve's flow–duty
//!   line inverted, and a first-order error law with an integral on the unknown draw.
//!
//! The regulator's pressure is learned from the line once it has sat on the regulator, still,
//! for a while. When the supervisor reports the pump lost, every valve of the line is shut and
//! stays shut (the oil in the line keeps the pins up instead of draining back into a dead
//! pump) until the next supply command.
//!
//! The sensor is smoothed by a running average (Fig. 6.17) before either law sees it; its
//! filtered value and the setpoint are published for the other stages (the EKF takes the line
//! pressure from here).

pub mod model_based;
pub mod thesis;

use crate::cell::feedforward::DutyLine;
use crate::params::DeviceFile;
use crate::physics::SupplyLineModel;
use crate::stage::{finite_in, LoopEvent, Rejected, Stage, Tick};
use model_based::ModelBasedLaw;
use thesis::ThesisLaw;

/// The line must have sat on its regulator this long before its pressure is taken as the
/// regulator's, s …
const LEARN_AFTER_S: f64 = 0.2;
/// … and moved less than this over the last [`STEADY_TICKS`] ticks, Pa.
const STEADY_PA: f64 = 200.0;
const STEADY_TICKS: u64 = 50;

/// Points a pressure profile may hold.
pub const PROFILE_CAPACITY: usize = 1 << 14;

/// Which law regulates the line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupplyLaw {
    /// The thesis' feed-forward inlet + PI outlet law (eq. 6.12–6.15).
    Thesis = 0,
    /// Ours: model inversion with a first-order error law (the default).
    ModelBased = 1,
}

/// Commands of the supply level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SupplyCommand {
    /// Append a point to the next profile: `time_s` after its start, `pa` gauge.
    ProfilePoint {
        /// Time from the profile's start, s (non-decreasing).
        time_s: f64,
        /// Setpoint, Pa gauge.
        pa: f64,
    },
    /// Start regulating along the points given since the last start (the last point holds
    /// after the end) with `law`.
    Start {
        /// The law.
        law: SupplyLaw,
    },
    /// Stop regulating: the line goes back on its regulator.
    Release,
    /// Drive the supply's valves directly (bench tests, the flow–duty study): flow-valve
    /// duties, fractions in [0, 1], and the source and vent valves.
    OpenLoop {
        /// Inlet pair's duty.
        inlet: f64,
        /// Outlet pair's duty.
        outlet: f64,
        /// Source valve open.
        source: bool,
        /// Vent valve open.
        vent: bool,
    },
}

/// Longest supply profile, s.
const MAX_PROFILE_S: f64 = 1e6;

/// What a supply profile may ask: setpoints at least the holding pressure (lower, the pins
/// fall), at most the regulator's pressure (the inlet cannot push past it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfileLimits {
    /// The holding pressure, Pa gauge.
    pub holding_pa: f64,
    /// The regulator's pressure, Pa gauge.
    pub pump_pa: f64,
}

impl ProfileLimits {
    /// The limits of a device file.
    pub fn for_device(file: &DeviceFile) -> Self {
        Self {
            holding_pa: file.supply_line.holding_pressure_pa,
            pump_pa: file.supply.supply_pressure_pa,
        }
    }

    /// Check a profile point at `time_s` after one at `last_time_s` (0 for the first).
    pub fn check_point(&self, last_time_s: f64, time_s: f64, pa: f64) -> Result<(), Rejected> {
        finite_in(
            "profile time (s, from 0, non-decreasing)",
            time_s,
            last_time_s,
            MAX_PROFILE_S,
        )?;
        finite_in("supply pressure setpoint (Pa)", pa, self.holding_pa, self.pump_pa)?;
        Ok(())
    }
}

/// Check the flow valves' duties of [`SupplyCommand::OpenLoop`]: fractions in [0, 1].
pub fn check_flow_duties(inlet: f64, outlet: f64) -> Result<(), Rejected> {
    finite_in("inlet duty", inlet, 0.0, 1.0)?;
    finite_in("outlet duty", outlet, 0.0, 1.0)?;
    Ok(())
}

/// What a law sees each tick.
#[derive(Debug, Clone, Copy)]
pub struct LawInput {
    /// Setpoint now, Pa.
    pub target: f64,
    /// Filtered measured line pressure, Pa.
    pub measured: f64,
    /// Flow the rows are expected to draw from the line this tick, m³/s.
    pub row_draw: f64,
    /// The regulator's pressure as last seen on the line, Pa.
    pub pump: f64,
    /// Loop period, s.
    pub dt: f64,
}

/// What a law commands: the flow valves' duties, fractions in [0, 1].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FlowDuties {
    /// Inlet pair.
    pub inlet: f64,
    /// Outlet pair.
    pub outlet: f64,
}

/// A running average over the last `n` samples (fixed capacity, no allocation per sample).
#[derive(Debug, Clone)]
struct RunningAverage {
    samples: [f64; 64],
    n: usize,
    filled: usize,
    next: usize,
    sum: f64,
}

impl RunningAverage {
    fn new(n: usize) -> Self {
        Self {
            samples: [0.0; 64],
            n: n.clamp(1, 64),
            filled: 0,
            next: 0,
            sum: 0.0,
        }
    }

    fn push(&mut self, x: f64) -> f64 {
        if self.filled == self.n {
            self.sum -= self.samples[self.next];
        } else {
            self.filled += 1;
        }
        self.samples[self.next] = x;
        self.sum += x;
        self.next = (self.next + 1) % self.n;
        self.sum / self.filled as f64
    }
}

/// The supply stage: the setpoint profile, the filter and the two laws.
pub struct SupplyStage {
    limits: ProfileLimits,
    dt: f64,
    average: RunningAverage,
    pending: Vec<(f64, f64)>,
    profile: Vec<(f64, f64)>,
    started_at: Option<f64>,
    /// Direct valve commands (inlet, outlet, source, vent), while not regulating.
    open_loop: Option<(f64, f64, bool, bool)>,
    law: SupplyLaw,
    thesis: ThesisLaw,
    model: ModelBasedLaw,
    /// Per row: the velocity–duty line of its pin `(0, r)`, to estimate what the row draws.
    row_lines: Vec<DutyLine>,
    bottom_area: f64,
    /// Chamber pressure that holds a pin at rest, Pa: a row's flow scales with the square
    /// root of the line's pressure above it.
    rest_pressure: f64,
    /// The regulator's pressure, learned from the line while it sits on the regulator with
    /// nothing drawing (the device file's value until then), Pa.
    pump_estimate: f64,
    /// The law regulating a haptic mode's pressure request, while one is asked for
    /// ([`crate::stage::Signals::supply_request_pa`]).
    request: Option<SupplyLaw>,
    /// Ticks the line has sat on its regulator, and its filtered pressure `STEADY_TICKS` ago
    /// with whether it has moved since (the pump is learned only from a still line).
    regulator_ticks: u64,
    steady_reference: f64,
    steady: bool,
    /// The line sealed after a lost pump, until the next supply command; and whether a
    /// command has just released it (the loss reported on the last tick is then stale).
    loss_held: bool,
    loss_cleared: bool,
}

impl SupplyStage {
    /// The supply stage of a device file for a device with `rows` rows whose pins have
    /// `lines` (row-major, `cols` per row), at loop period `dt`.
    pub fn for_device(file: &DeviceFile, rows: usize, cols: usize, lines: &[DutyLine], dt: f64) -> Self {
        let sc = &file.supply_control;
        let line = SupplyLineModel::from_file(file);
        Self {
            limits: ProfileLimits::for_device(file),
            dt,
            average: RunningAverage::new(sc.running_average_points as usize),
            pending: Vec::with_capacity(PROFILE_CAPACITY),
            profile: Vec::with_capacity(PROFILE_CAPACITY),
            started_at: None,
            open_loop: None,
            law: SupplyLaw::ModelBased,
            thesis: ThesisLaw::new(file),
            model: ModelBasedLaw::new(file, line),
            row_lines: (0..rows).map(|r| lines[r * cols]).collect(),
            bottom_area: file.pin.bottom_area_m2,
            rest_pressure: crate::physics::PinModel::nominal(file).rest_pressure(),
            pump_estimate: file.supply.supply_pressure_pa,
            request: None,
            regulator_ticks: 0,
            steady_reference: f64::NAN,
            steady: false,
            loss_held: false,
            loss_cleared: false,
        }
    }

    /// The setpoint at `t` s into the profile (linear between points, the last one after).
    fn target_at(&self, t: f64) -> f64 {
        let p = &self.profile;
        match p.iter().position(|&(time, _)| time > t) {
            None => p.last().map_or(f64::NAN, |&(_, pa)| pa),
            Some(0) => p[0].1,
            Some(k) => {
                let ((t0, p0), (t1, p1)) = (p[k - 1], p[k]);
                p0 + (p1 - p0) * (t - t0) / (t1 - t0)
            }
        }
    }

    /// Drive the flow valves with `law` towards `target` Pa from the filtered `measured` Pa.
    fn regulate(&mut self, target: f64, law: SupplyLaw, measured: f64, tick: &mut Tick<'_>) {
        let out = &mut *tick.commands;
        let input = LawInput {
            target,
            measured,
            row_draw: self.row_draw(&out.row_duty, &out.column_open, measured),
            pump: self.pump_estimate,
            dt: self.dt,
        };
        let duties = match law {
            SupplyLaw::Thesis => self.thesis.update(&input),
            SupplyLaw::ModelBased => self.model.update(&input),
        };
        tick.signals.supply_target_pa = target;
        out.supply_source_open = false;
        out.supply_vent_open = false;
        out.supply_inlet_duty = duties.inlet;
        out.supply_outlet_duty = duties.outlet;
    }

    /// The flow the rows draw from the line at these duties with the line at `line_pa`, m³/s:
    /// each row valve open to the supply moves its pins at its duty line's speed, identified
    /// at the regulator's pressure and scaled by the orifice law to the line's pressure.
    fn row_draw(&self, row_duty: &[f64], column_open: &[bool], line_pa: f64) -> f64 {
        if !column_open.iter().any(|&o| o) {
            return 0.0;
        }
        let drop = |p: f64| (p - self.rest_pressure).max(0.0);
        let scale = (drop(line_pa) / drop(self.limits.pump_pa).max(1.0)).sqrt();
        let at_regulator: f64 = row_duty
            .iter()
            .zip(&self.row_lines)
            .filter(|(&u, _)| u > 0.0)
            .map(|(&u, line)| self.bottom_area * line.velocity(u))
            .sum();
        scale * at_regulator
    }
}

impl Stage for SupplyStage {
    type Command = SupplyCommand;

    fn name(&self) -> &'static str {
        "supply"
    }

    fn accept(&mut self, command: &SupplyCommand) -> Result<(), Rejected> {
        if !matches!(command, SupplyCommand::ProfilePoint { .. }) && self.loss_held {
            // A new supply command is the user's answer to a lost pump: the watch starts over.
            self.loss_held = false;
            self.loss_cleared = true;
        }
        match *command {
            SupplyCommand::ProfilePoint { time_s, pa } => {
                let last = self.pending.last().map_or(0.0, |&(t, _)| t);
                self.limits.check_point(last, time_s, pa)?;
                if self.pending.len() == PROFILE_CAPACITY {
                    return Err(Rejected::OutOfBounds {
                        index: PROFILE_CAPACITY,
                        len: PROFILE_CAPACITY,
                    });
                }
                self.pending.push((time_s, pa));
            }
            SupplyCommand::Start { law } => {
                if self.pending.is_empty() {
                    return Err(Rejected::OutOfBounds { index: 0, len: 0 });
                }
                // Swap, so that no allocation happens: both vectors keep their capacity.
                std::mem::swap(&mut self.profile, &mut self.pending);
                self.pending.clear();
                if self.started_at.is_none() || self.law != law {
                    self.thesis.reset();
                    self.model.reset();
                }
                self.law = law;
                self.open_loop = None;
                self.started_at = Some(f64::NAN); // taken at the next tick
            }
            SupplyCommand::Release => {
                self.started_at = None;
                self.open_loop = None;
                self.pending.clear();
            }
            SupplyCommand::OpenLoop {
                inlet,
                outlet,
                source,
                vent,
            } => {
                check_flow_duties(inlet, outlet)?;
                self.started_at = None;
                self.open_loop = Some((inlet, outlet, source, vent));
            }
        }
        Ok(())
    }

    fn on_event(&mut self, event: LoopEvent) {
        if event == LoopEvent::StopAll {
            self.started_at = None;
            self.open_loop = None;
            self.pending.clear();
        }
    }

    fn update(&mut self, tick: &mut Tick<'_>) {
        let measured = self.average.push(tick.sensors.line_pressure_pa);
        tick.signals.line_pressure_pa = measured;
        tick.signals.supply_open_loop = self.open_loop.is_some() && self.started_at.is_none();
        // A lost pump (reported last tick): seal the line, and keep it sealed.
        if std::mem::take(&mut self.loss_cleared) {
            tick.signals.supply_lost = false;
        }
        if tick.signals.supply_lost && !self.loss_held {
            self.loss_held = true;
            self.started_at = None;
            self.open_loop = None;
        }
        tick.signals.supply_loss_held = self.loss_held;
        if self.loss_held {
            let out = &mut *tick.commands;
            tick.signals.supply_target_pa = f64::NAN;
            out.supply_source_open = false;
            out.supply_vent_open = false;
            out.supply_inlet_duty = 0.0;
            out.supply_outlet_duty = 0.0;
            self.regulator_ticks = 0;
            return;
        }
        // A haptic mode rendering through the line pressure overrides the profile while it asks.
        let request = tick.signals.supply_request_pa;
        if request.is_finite() {
            let law = if tick.signals.supply_request_thesis {
                SupplyLaw::Thesis
            } else {
                SupplyLaw::ModelBased
            };
            if self.request != Some(law) {
                self.thesis.reset();
                self.model.reset();
                self.request = Some(law);
            }
            let target = request.clamp(self.limits.holding_pa, self.limits.pump_pa);
            self.regulator_ticks = 0;
            self.regulate(target, law, measured, tick);
            return;
        }
        if self.request.take().is_some() {
            self.thesis.reset();
            self.model.reset();
        }
        let out = &mut *tick.commands;
        let Some(start) = self.started_at else {
            tick.signals.supply_target_pa = f64::NAN;
            let drawing = self.row_draw(&out.row_duty, &out.column_open, measured) > 0.0;
            let on_regulator = self.open_loop.is_none() && !drawing && measured.is_finite();
            self.regulator_ticks = if on_regulator { self.regulator_ticks + 1 } else { 0 };
            if self.regulator_ticks % STEADY_TICKS == 1 {
                self.steady = (measured - self.steady_reference).abs() < STEADY_PA;
                self.steady_reference = measured;
            }
            let settled = self.regulator_ticks as f64 * self.dt >= LEARN_AFTER_S && self.steady;
            if on_regulator && settled && measured > self.limits.holding_pa {
                self.pump_estimate = measured;
            }
            let (inlet, outlet, source, vent) = self.open_loop.unwrap_or((0.0, 0.0, true, false));
            out.supply_source_open = source;
            out.supply_vent_open = vent;
            out.supply_inlet_duty = inlet;
            out.supply_outlet_duty = outlet;
            return;
        };
        self.regulator_ticks = 0;
        let now = tick.sensors.time_s;
        let start = if start.is_nan() {
            self.started_at = Some(now);
            now
        } else {
            start
        };
        let target = self.target_at(now - start);
        self.regulate(target, self.law, measured, tick);
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::DeviceFile;

    #[test]
    fn the_running_average_is_the_mean_of_the_last_points() {
        let mut a = RunningAverage::new(3);
        assert_eq!(a.push(3.0), 3.0);
        assert_eq!(a.push(6.0), 4.5);
        assert_eq!(a.push(9.0), 6.0);
        assert_eq!(a.push(12.0), 9.0);
    }

    #[test]
    fn setpoints_outside_what_holds_the_pins_are_refused_and_profiles_interpolate() {
        let file = DeviceFile::gt_5x5();
        let lines = vec![crate::cell::feedforward::THESIS_DUTY_LINE; 2];
        let mut s = SupplyStage::for_device(&file, 2, 1, &lines, 1e-3);
        let point = |time_s, pa| SupplyCommand::ProfilePoint { time_s, pa };
        assert!(s.accept(&point(0.0, 50e3)).is_err(), "under the holding pressure");
        assert!(s.accept(&point(0.0, 300e3)).is_err(), "over the regulator");
        assert!(s.accept(&point(0.0, f64::NAN)).is_err());
        assert!(
            s.accept(&SupplyCommand::Start { law: SupplyLaw::Thesis }).is_err(),
            "no points"
        );
        s.accept(&point(0.0, 100e3)).unwrap();
        s.accept(&point(1.0, 150e3)).unwrap();
        assert!(s.accept(&point(0.5, 120e3)).is_err(), "time goes forward");
        s.accept(&SupplyCommand::Start {
            law: SupplyLaw::ModelBased,
        })
        .unwrap();
        assert_eq!(s.target_at(0.5), 125e3);
        assert_eq!(s.target_at(5.0), 150e3);
        assert_eq!(s.target_at(0.0), 100e3);
    }
}
