//! The haptic level (thesis ch. 7): how the pins of the hot area answer a finger.
//!
//! The surface stage finds the touched pins (the hot area) and opens their columns; this stage,
//! right after it, decides what the touched pins render and drives their rows:
//!
//! * [`ModeSpec::Rigid`] — the surface holds its shape (the surface stage's own hold; this stage
//!   stays out of the way): each touched pin is held at the shape by its row valve, up to what
//!   the line's pressure on its piston holds; a push beyond that seals the pin's column under
//!   the finger (the sealed adapter's stiffness, at any force) until the finger lifts.
//! * [`ModeSpec::Admittance`] (7.2.1) — the force estimate drives each pin's virtual body
//!   ([`material`]) every tick and the row valve tracks the body's height and speed. The
//!   thesis' scheme, which held a velocity command for a computed time while its loop slept,
//!   is emulated as the reference (`thesis_scheme`), without stalling this loop.
//! * [`ModeSpec::Impedance`] (7.2.2) — the deepest hot pin's row valve is opened to the supply
//!   line and the line's pressure is set to `p_hold + (k·e + b·ė)/A1` for its depth `e` below
//!   the shape, low-pass filtered, within [holding pressure, maximum]: the finger feels the
//!   line pressure on the piston. The line is one for every row, so only one stiffness can be
//!   rendered this way at a time: hot pins of other rows are rendered by admittance with the
//!   same stiffness and damping.
//! * [`ModeSpec::Shaping`] (7.2.3) — a pin pushed faster than `push_speed`, by a push harder
//!   than the one that held it when it set, goes compliant (a soft admittance spring towards the
//!   shaping height); held still below `still_speed` for
//!   `hold_s` it takes its height as its new rest height, which the surface adopts as the shape.
//!   Each row valve renders its own pin, so every finger on the array moulds at once.
//!
//! Materials are chosen per region ([`HapticCommand::SetMaterial`]) and rendered by the
//! admittance mode. A yielding material (plastic, clay) changes the rest heights: the stage
//! publishes them in [`Signals::moulded_target`] and the surface adopts them; pins it cannot
//! drive during the touch (neighbours in sealed columns) are refreshed when the touch ends.
//!
//! The matrix drive decides what can be rendered at once. A row channel is one hydraulic node:
//! every open pin of a row shares its pressure, so with two columns open an active row valve
//! would move both of its open pins alike. The stage therefore opens one *focus* column — the
//! column of the most pushed hot pin — and renders each of its pins with that pin's own row
//! valve; hot pins of other columns stay sealed (the sealed adapter's compliance, rigid-like)
//! until the focus moves to them (sealing first, for the adapters' switching time). Several
//! fingers on one column are rendered at once; fingers on different columns take turns.
//! Neighbour coupling is likewise felt along the focus column.
//!
//! Optional time-domain passivity ([`passivity`]): the observer watches the pin's port (force
//! on it, its velocity) and its damping is applied physically: it slows the admittance body
//! (the row valve throttles) or throttles the impedance row's valve.

pub mod catalog;
pub mod material;
pub mod passivity;

use crate::cell::feedforward::DutyLine;
use crate::params::DeviceFile;
use crate::physics::PinModel;
use crate::stage::{ChannelHandle, Channels, LoopEvent, Rejected, Signals, Stage, Tick};
use crate::surface::RefreshSettings;
use material::{Elastic, MaterialSpec, VirtualBodies};
use passivity::PassivityController;

/// How the hot area answers a finger.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ModeSpec {
    /// Hold the shape (the surface stage's hold).
    Rigid,
    /// The force estimate drives each pin's material.
    Admittance {
        /// Virtual mass of each pin's body, kg.
        mass_kg: f64,
        /// Emulate the thesis' sleep-and-hold scheme instead of integrating every tick.
        thesis_scheme: bool,
        /// Time-domain passivity control on each rendered pin.
        passivity: bool,
    },
    /// Force through the supply line's pressure.
    Impedance {
        /// Rendered stiffness, N/m.
        stiffness: f64,
        /// Rendered damping, N·s/m.
        damping: f64,
        /// Corner of the pressure request's second-order low-pass, Hz.
        filter_hz: f64,
        /// Regulate the line with the thesis' law (else the model-based one).
        thesis_law: bool,
        /// Time-domain passivity control, applied by throttling the row valve.
        passivity: bool,
        /// Largest pressure asked, Pa gauge (the thesis used 23 psi).
        max_pressure_pa: f64,
    },
    /// Mould the surface by hand.
    Shaping {
        /// Below this speed a pin counts as held still, m/s.
        still_speed: f64,
        /// Held still this long, a pin takes its height, s.
        hold_s: f64,
        /// A push faster than this moves a set pin on, m/s.
        push_speed: f64,
        /// Stiffness of a compliant pin's spring towards the shaping height, N/m.
        stiffness: f64,
        /// The height a pin moved on goes back to (the thesis' equilibrium), m.
        rest_m: f64,
    },
}

impl ModeSpec {
    /// The mode's name in the API.
    pub fn name(&self) -> &'static str {
        match self {
            ModeSpec::Rigid => "rigid",
            ModeSpec::Admittance { .. } => "admittance",
            ModeSpec::Impedance { .. } => "impedance",
            ModeSpec::Shaping { .. } => "shaping",
        }
    }
}

/// A rectangle of pins.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    /// First row.
    pub row: usize,
    /// First column.
    pub col: usize,
    /// Rows in the region.
    pub rows: usize,
    /// Columns in the region.
    pub cols: usize,
}

/// Commands of the haptic level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HapticCommand {
    /// Render touches with this mode from now on (a touch in progress ends).
    SetMode(ModeSpec),
    /// The pins of `region` take `material`. New parameters of the material a pin already
    /// has keep a touch in progress (its virtual body goes on under them: the caller limits
    /// what a stiffness step under a pressed pin adds, ½·Δk·x²); another material ends it.
    SetMaterial {
        /// Where.
        region: Region,
        /// What.
        material: MaterialSpec,
    },
}

/// Cut-off of the force estimate's low-pass before it drives a body, Hz.
const FORCE_FILTER_HZ: f64 = 20.0;
/// A push elsewhere must exceed the focus column's by this much to move the focus, N.
const FOCUS_HYSTERESIS_N: f64 = 0.1;
/// Time over which a held push fades while its estimate is not valid (an end stop), s.
const INVALID_FORCE_FADE_S: f64 = 0.5;
/// Speed of a body above which its pin is driven past the valve's dead band, m/s.
const MOVING_SPEED: f64 = 2e-3;
/// The same in shaping, Hz.
const SHAPING_FORCE_FILTER_HZ: f64 = 4.0;
/// Force under which a pin counts as not pushed, N (the estimate's noise at rest is ≈0.1 N
/// peak; filtered, a few hundredths).
const FORCE_DEAD_ZONE_N: f64 = 0.03;
/// The thesis' admittance scheme: a velocity phase starts when the pin sinks faster than this
/// (`ve < -5000` µm/s), m/s.
const THESIS_SINK_SPEED: f64 = 5e-3;
/// The thesis' sleep is a tenth of the computed time (`tau = |ttau|·1e8` ns).
const THESIS_SLEEP_FRACTION: f64 = 0.1;
/// Fastest speed the thesis' scheme asks, m/s (what the valves give at the duty limit).
const THESIS_MAX_SPEED: f64 = 0.2;
/// The window over which a freed pin's speed is averaged to judge it still, s. A freed pin
/// under a steady hand trembles at its soft body's natural frequency (≈4 Hz at the default
/// 30 N/m), driven by the force estimate's noise, by about a millimetre: averaged over 0.5 s
/// that tremble's speed falls under the still threshold, where over 0.2 s it kept a held pin
/// from ever counting as still.
const STILL_WINDOW_S: f64 = 0.5;
/// The most periods one tick of the stage stands for: a wall-clock loop that fell behind hands
/// the pipeline one sample for several periods, and the bodies, filters and timers advance over
/// what the sensors' clock measured, up to this (the twin catches up as many; the bodies'
/// explicit spring step stays stable to 8 ms at the stiffest material).
const MAX_STEP_PERIODS: f64 = 3.0;
/// After a pin is set, pushes are not taken as freeing it for this long, s.
const SET_REFRACTORY_S: f64 = 0.3;
/// Force estimate, raw and filtered, by which a push on a set pin in shaping must exceed the
/// lightest since the pin set to free it, N: a finger's quick push (0.3–0.5 N) on a pin it does
/// not hold is well over it, the estimate of a pin rebounding as the finger lifts is not, nor
/// the wander of a hand that goes on holding the pin it set (which must push 0.15 N harder).
const FREEING_FORCE_N: f64 = 0.15;
/// Stiffness of a set pin in shaping, N/m: firm, but a quick push still moves it.
const SET_STIFFNESS: f64 = 300.0;
/// Virtual mass of the bodies of the impedance and shaping modes, kg.
const SHAPING_MASS: f64 = 0.05;
/// Largest damping the passivity controller may add to a body, N·s/m.
const MAX_ADDED_DAMPING: f64 = 20.0;
/// Equivalent damping of a wide-open row valve for the impedance throttle, N·s/m: adding `α`
/// scales the valve's duty by `B/(B + α)`.
const VALVE_DAMPING: f64 = 5.0;

/// Shaping state of one pin.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Shaping {
    /// At its rest height, firm.
    Set,
    /// Moving with the finger.
    Compliant,
}

/// The haptic stage.
pub struct HapticStage {
    rows: usize,
    cols: usize,
    settings: RefreshSettings,
    lines: Vec<DutyLine>,
    mode: ModeSpec,
    material: Vec<MaterialSpec>,
    /// Whether a touch is being rendered.
    episode: bool,
    /// Rest height of each pin during a touch, m (the shape, moved by yield and moulding).
    rest: Vec<f64>,
    bodies: VirtualBodies,
    /// The filtered force each pin's body is driven by, N (down).
    force: Vec<f64>,
    /// Exponentially smoothed heights, m, and their smoothed rate of change, m/s.
    smoothed: Vec<f64>,
    rate: Vec<f64>,
    passivity: Vec<PassivityController>,
    /// The thesis' scheme: time left in the held velocity phase, s, and its speed, m/s (up).
    hold_left: Vec<f64>,
    held_speed: Vec<f64>,
    shaping: Vec<Shaping>,
    /// How long each freed pin has been held still, s, and its speed averaged over
    /// [`STILL_WINDOW_S`], m/s.
    still_s: Vec<f64>,
    slow_rate: Vec<f64>,
    /// The lightest valid filtered push on each set pin since it set, N (0 for the pins set at the
    /// touch's start): the hand that held it still while it set may go on holding it, and only a
    /// push harder than that frees it. Only the hot pins that shaping judges follow it.
    hold_force: Vec<f64>,
    /// The column whose pins are rendered, and the time left before it opens, s.
    focus: Option<usize>,
    switch_left_s: f64,
    /// The pin the line's pressure renders in impedance.
    impedance_lead: Option<usize>,
    /// Each pin's own viscous damping (the unit's calibration, else the nominal pin's), N·s/m.
    pin_damping: Vec<f64>,
    /// The model-based line regulator's lag, s (the reciprocal of its bandwidth).
    regulator_lag_s: f64,
    /// The impedance pressure request's two filter states, Pa.
    pressure_filter: [f64; 2],
    /// Pin constants for the impedance force: bottom area m², return force and weight, N.
    bottom_area: f64,
    top_load_n: f64,
    holding_pa: f64,
    pump_pa: f64,
    target_channel: ChannelHandle,
    force_channel: ChannelHandle,
    /// The time this tick stands for, s (see [`MAX_STEP_PERIODS`]), and the sensors' clock at
    /// the last tick, s.
    step_s: f64,
    last_time_s: f64,
}

impl HapticStage {
    /// A haptic stage for a device file's `rows × cols` pins (rigid, the default material).
    pub fn new(
        file: &DeviceFile,
        rows: usize,
        cols: usize,
        dt: f64,
        lines: Vec<DutyLine>,
        channels: &mut Channels,
    ) -> Self {
        let pins = rows * cols;
        let pin = PinModel::nominal(file);
        Self {
            rows,
            cols,
            settings: RefreshSettings::for_device(file, dt),
            lines,
            mode: ModeSpec::Rigid,
            material: vec![MaterialSpec::default(); pins],
            episode: false,
            rest: vec![0.0; pins],
            bodies: VirtualBodies::new(pins),
            force: vec![0.0; pins],
            smoothed: vec![0.0; pins],
            rate: vec![0.0; pins],
            passivity: vec![PassivityController::new(MAX_ADDED_DAMPING); pins],
            hold_left: vec![0.0; pins],
            held_speed: vec![0.0; pins],
            shaping: vec![Shaping::Set; pins],
            still_s: vec![0.0; pins],
            slow_rate: vec![0.0; pins],
            hold_force: vec![0.0; pins],
            focus: None,
            switch_left_s: 0.0,
            impedance_lead: None,
            pressure_filter: [0.0; 2],
            pin_damping: (0..pins).map(|i| PinModel::calibrated(file, i).viscous).collect(),
            regulator_lag_s: 1.0 / file.supply_control.model_bandwidth_rad_per_s,
            bottom_area: file.pin.bottom_area_m2,
            top_load_n: pin.rest_pressure() * file.pin.bottom_area_m2,
            holding_pa: file.supply_line.holding_pressure_pa,
            pump_pa: file.supply.supply_pressure_pa,
            target_channel: channels.register("haptic_target_m", f64::NAN),
            force_channel: channels.register("haptic_force_n", 0.0),
            step_s: dt,
            last_time_s: f64::NAN,
        }
    }

    /// Take the sensors' clock: the time since the last tick, within [½, [`MAX_STEP_PERIODS`]]
    /// periods, is what the bodies, filters and timers advance by this tick (one period at the
    /// first tick, or when the clock stood still or went back: a reset, a replay).
    fn take_clock(&mut self, time_s: f64) {
        let dt = self.settings.dt;
        let elapsed = time_s - self.last_time_s;
        self.last_time_s = time_s;
        self.step_s = if elapsed.is_finite() && elapsed > 0.0 {
            elapsed.clamp(0.5 * dt, MAX_STEP_PERIODS * dt)
        } else {
            dt
        };
    }

    /// The mode in force.
    pub fn mode(&self) -> ModeSpec {
        self.mode
    }

    /// The material of pin `i`.
    pub fn material(&self, i: usize) -> MaterialSpec {
        self.material[i]
    }

    /// Energy the passivity controllers have dissipated, J.
    pub fn dissipated_j(&self) -> f64 {
        self.passivity.iter().map(|p| p.dissipated_j).sum()
    }

    fn end_episode(&mut self) {
        self.episode = false;
        self.bodies.clear();
        self.force.fill(0.0);
        self.hold_left.fill(0.0);
        self.shaping.fill(Shaping::Set);
        self.still_s.fill(0.0);
        self.hold_force.fill(0.0);
        self.pressure_filter = [f64::NAN; 2];
        self.focus = None;
        self.switch_left_s = 0.0;
        self.impedance_lead = None;
        for p in &mut self.passivity {
            p.reset();
        }
    }

    fn begin_episode(&mut self, signals: &Signals, heights: &[f64]) {
        self.end_episode();
        self.episode = true;
        self.rest.copy_from_slice(&signals.display_target);
        self.smoothed.copy_from_slice(heights);
        self.rate.fill(0.0);
        self.slow_rate.fill(0.0);
        // Every pin starts set at the shape, long past its refractory time.
        self.still_s.fill(SET_REFRACTORY_S);
    }

    /// The material pin `i` renders in this mode.
    fn material_of(&self, i: usize) -> MaterialSpec {
        match self.mode {
            ModeSpec::Impedance { stiffness, damping, .. } => MaterialSpec::Elastic(Elastic {
                stiffness,
                damping: damping.max(0.05),
                coupling: 0.0,
            }),
            ModeSpec::Shaping { stiffness, .. } => {
                let k = if self.shaping[i] == Shaping::Set {
                    SET_STIFFNESS
                } else {
                    stiffness
                };
                // Critically damped with the shaping body's mass: a moulded pin does not ring.
                let damping = 2.0 * (k * SHAPING_MASS).sqrt();
                MaterialSpec::Elastic(Elastic {
                    stiffness: k,
                    damping,
                    coupling: 0.0,
                })
            }
            _ => self.material[i],
        }
    }

    /// Pin `i`'s grid neighbours (up, down, left, right, those that exist) and their count.
    fn grid_neighbours(&self, i: usize) -> ([usize; 4], usize) {
        let (r, c) = (i / self.cols, i % self.cols);
        let mut found = [usize::MAX; 4];
        let mut n = 0;
        for (exists, j) in [
            (r > 0, i.wrapping_sub(self.cols)),
            (r + 1 < self.rows, i + self.cols),
            (c > 0, i.wrapping_sub(1)),
            (c + 1 < self.cols, i + 1),
        ] {
            if exists {
                found[n] = j;
                n += 1;
            }
        }
        (found, n)
    }

    /// Sum of the neighbours' deflections and how many neighbours pin `i` has.
    fn neighbours(&self, i: usize) -> (f64, usize) {
        let (found, n) = self.grid_neighbours(i);
        (found[..n].iter().map(|&j| self.bodies.x[j]).sum(), n)
    }

    /// Give `amount` m of rest height to pin `i`'s neighbours (what a clay pin lost).
    fn spread(&mut self, i: usize, amount: f64) {
        let (found, n) = self.grid_neighbours(i);
        for &j in &found[..n] {
            if self.rest[j].is_finite() {
                self.rest[j] = (self.rest[j] + amount / n as f64).min(self.settings.stroke_m);
            }
        }
    }

    /// Integrate every pin's body one tick (and the rest heights of yielding materials).
    fn integrate(&mut self, mass: f64, passivity: bool, velocity: &[f64]) {
        let dt = self.step_s;
        for i in 0..self.rest.len() {
            if !self.rest[i].is_finite() {
                continue;
            }
            let spec = self.material_of(i);
            let m = spec.material();
            let extra = if passivity {
                let (x, v) = (self.bodies.x[i], self.bodies.v[i]);
                let stored = 0.5 * m.stiffness() * x * x + 0.5 * mass * v * v;
                self.passivity[i].observe(self.force[i], -velocity[i], stored, dt)
            } else {
                0.0
            };
            let (pull, n) = self.neighbours(i);
            self.bodies.step(i, m, self.force[i], mass, extra, pull, n, dt);
            let sink = m.flow_rate(self.force[i]) * dt;
            if sink > 0.0 {
                let sink = sink.min(self.rest[i]);
                self.rest[i] -= sink;
                if m.conserves_volume() {
                    self.spread(i, sink);
                }
            }
        }
    }

    /// The height pin `i` should be at, m, and its speed, m/s (up).
    fn desired(&self, i: usize) -> (f64, f64) {
        let y = (self.rest[i] - self.bodies.x[i]).clamp(0.0, self.settings.stroke_m);
        (y, -self.bodies.v[i])
    }

    /// Duty that tracks height `y_d` at speed `v_d` for pin `i` at measured height `y`: P on
    /// the error plus the speed through the duty line's slope, and the line's dead-band offset
    /// in the direction of that drive only while the pin is meant to move (a body at rest has a
    /// speed that flickers about zero; its offset would chatter the valve by twice the offset).
    fn track_duty(&self, i: usize, y_d: f64, v_d: f64, y: f64) -> f64 {
        let s = &self.settings;
        let line = &self.lines[i];
        let error = y_d - y;
        let slope = if v_d > 0.0 { line.up_slope } else { line.down_slope };
        let drive = s.kp * error + slope * v_d;
        let moving = v_d.abs() > MOVING_SPEED || error.abs() > 0.5 * s.tolerance_m;
        let offset = match (moving, drive > 0.0) {
            (false, _) => 0.0,
            (true, true) => line.up_offset,
            (true, false) => -line.down_offset,
        };
        (drive + offset).clamp(-s.duty_limit, s.duty_limit)
    }

    /// The thesis' admittance scheme for pin `i`: a velocity phase held for a tenth of
    /// `|Displace/VDesired|` once the pin sinks, else displacement control to `Eq − F/k`.
    fn thesis_duty(&mut self, i: usize, y: f64, velocity: f64) -> (f64, f64) {
        let dt = self.step_s;
        if self.hold_left[i] > 0.0 {
            self.hold_left[i] -= dt;
            return (self.lines[i].duty(self.held_speed[i]), f64::NAN);
        }
        let m = self.material_of(i);
        let (k, b) = (m.material().stiffness(), m.material().damping().max(1e-4));
        let force = self.force[i];
        let displace = (self.rest[i] - force / k).clamp(0.0, self.settings.stroke_m);
        let sink_speed = force / b;
        // As written, the scheme stays in its velocity phase while the pin sinks, which runs
        // it to the stop under any push; the phase is taken only above `Displace`, which is
        // what its hold time `Displace/VDesired` is meant for.
        if velocity < -THESIS_SINK_SPEED && sink_speed > 0.0 && y > displace {
            self.held_speed[i] = -sink_speed.min(THESIS_MAX_SPEED);
            self.hold_left[i] = (THESIS_SLEEP_FRACTION * (displace / sink_speed)).abs().min(0.5);
            (self.lines[i].duty(self.held_speed[i]), displace)
        } else {
            (self.track_duty(i, displace, 0.0, y), displace)
        }
    }

    /// Drive every row that has a rendered pin (except `skip`): its valve serves the rendered
    /// pin furthest from where it should be.
    fn drive_rows(&mut self, tick: &mut Tick<'_>, skip: Option<usize>, thesis: bool) {
        for r in 0..self.rows {
            if Some(r) == skip {
                continue;
            }
            let mut lead = None;
            let mut worst = -1.0;
            for c in 0..self.cols {
                let i = r * self.cols + c;
                if !tick.commands.column_open[c] || !self.rest[i].is_finite() {
                    continue;
                }
                let rendered = tick.signals.hot[i] || self.bodies.x[i].abs() > 0.25 * self.settings.tolerance_m;
                let miss = (self.desired(i).0 - self.smoothed[i]).abs();
                if rendered && miss > worst {
                    worst = miss;
                    lead = Some(i);
                }
            }
            let Some(i) = lead else { continue };
            // Tracked on the smoothed heights: single quantised samples would dither the valve.
            let y = self.smoothed[i];
            let (duty, shown) = if thesis && tick.signals.hot[i] {
                self.thesis_duty(i, y, tick.signals.velocity[i])
            } else {
                let (y_d, v_d) = self.desired(i);
                (self.track_duty(i, y_d, v_d, y), y_d)
            };
            tick.commands.row_duty[r] = duty;
            tick.channels.get_mut(self.target_channel)[i] = shown;
        }
    }

    /// Open the focus column only (see the module docs: with one row valve per row, only one
    /// column's pins can each follow their own law at a time). The focus is the column of the
    /// most pushed hot pin; it moves when another column's push is clearly larger or its own
    /// has no hot pin left, sealing every column for the adapters' switching time first.
    /// Returns whether the focus column is open (`false` while switching: valves closed).
    fn focus_column(&mut self, tick: &mut Tick<'_>) -> bool {
        let mut best: Option<(usize, f64)> = None;
        let mut in_focus = f64::NEG_INFINITY;
        for i in 0..self.force.len() {
            if !tick.signals.hot[i] {
                continue;
            }
            // The push, with the depth as a tie-break for pins whose estimate is not valid.
            let push = self.force[i] + (self.rest[i] - self.smoothed[i]).max(0.0);
            if best.is_none_or(|(_, p)| push > p) {
                best = Some((i % self.cols, push));
            }
            if Some(i % self.cols) == self.focus {
                in_focus = in_focus.max(push);
            }
        }
        if let Some((column, push)) = best {
            let keep = self.focus.is_some() && push < in_focus + FOCUS_HYSTERESIS_N;
            if !keep && self.focus != Some(column) {
                self.focus = Some(column);
                self.switch_left_s = self.settings.switching_s;
            }
        }
        tick.commands.column_open.fill(false);
        if self.switch_left_s > 0.0 {
            self.switch_left_s -= self.step_s;
            tick.commands.row_duty.fill(0.0);
            return false;
        }
        if let Some(c) = self.focus {
            tick.commands.column_open[c] = true;
        }
        // Rows with no rendered pin keep their valves closed: their pins in the focus column
        // hold where they are.
        for r in 0..self.rows {
            tick.commands.row_duty[r] = 0.0;
        }
        true
    }

    /// Shaping: a quick push frees a set pin, a still pin takes its height.
    fn shape(&mut self, signals: &mut Signals, still_speed: f64, hold_s: f64, push_speed: f64, rest_m: f64) {
        let dt = self.step_s;
        let tolerance = self.settings.tolerance_m;
        for i in 0..self.rest.len() {
            if !signals.hot[i] || !self.rest[i].is_finite() {
                continue;
            }
            let v = self.rate[i];
            match self.shaping[i] {
                Shaping::Set => {
                    // Freed by a quick push that also took it clearly below its rest height,
                    // not by the pin settling into the finger's force just after it was set,
                    // nor by its own rebound when the finger lifts (the valve pulling it back
                    // down is as quick as a push): a push is there only while the force says so.
                    // A hand that goes on holding the pin after it set trembles it (the set
                    // spring's response to the push's wander can reach the freeing speed): only
                    // a push harder than the lightest since the pin set, by the freeing force, is
                    // a push to free it.
                    self.still_s[i] += dt;
                    // Not while the estimate fades on an end stop: that is no lighter push.
                    if signals.force_valid[i] {
                        self.hold_force[i] = self.hold_force[i].min(self.force[i].max(0.0));
                    }
                    let harder = self.hold_force[i] + FREEING_FORCE_N;
                    let pushing = signals.force_valid[i] && signals.force[i] > harder && self.force[i] > harder;
                    let pushed = pushing && v < -push_speed && self.rest[i] - self.smoothed[i] > 2.0 * tolerance;
                    if pushed && self.still_s[i] > SET_REFRACTORY_S {
                        self.shaping[i] = Shaping::Compliant;
                        self.still_s[i] = 0.0;
                        // Keep the pin where it is: the body takes up the jump in rest height.
                        self.bodies.x[i] += rest_m - self.rest[i];
                        self.rest[i] = rest_m;
                    }
                }
                Shaping::Compliant => {
                    // Held still: the speed averaged over `STILL_WINDOW_S` stays under the
                    // threshold (a fingertip trembles; one quantised count is 0.25 mm).
                    self.slow_rate[i] += dt / STILL_WINDOW_S * (self.rate[i] - self.slow_rate[i]);
                    if self.slow_rate[i].abs() > still_speed {
                        self.still_s[i] = 0.0;
                    } else {
                        self.still_s[i] += dt;
                    }
                    // Where the pin is, not where its body is: on the bottom stop the push's
                    // estimate is not valid and fades, and the body with it, while the finger
                    // still holds the pin down.
                    if self.still_s[i] >= hold_s && (self.smoothed[i] - self.rest[i]).abs() > tolerance {
                        self.rest[i] = self.smoothed[i].clamp(0.0, self.settings.stroke_m);
                        self.bodies.x[i] = 0.0;
                        self.bodies.v[i] = 0.0;
                        self.shaping[i] = Shaping::Set;
                        self.still_s[i] = 0.0;
                        self.hold_force[i] = self.force[i].max(0.0);
                    }
                }
            }
        }
    }

    /// Impedance: the deepest hot pin's row opens to the line, whose pressure renders the
    /// stiffness. Returns that row.
    #[allow(clippy::too_many_arguments)]
    fn impedance(
        &mut self,
        tick: &mut Tick<'_>,
        stiffness: f64,
        damping: f64,
        filter_hz: f64,
        thesis_law: bool,
        passivity: bool,
        max_pressure_pa: f64,
    ) -> Option<usize> {
        let dt = self.step_s;
        let mut lead = None;
        let mut deepest = f64::NEG_INFINITY;
        for i in 0..self.rest.len() {
            if tick.signals.hot[i] && tick.commands.column_open[i % self.cols] && self.rest[i].is_finite() {
                let depth = self.rest[i] - self.smoothed[i];
                if depth > deepest {
                    deepest = depth;
                    lead = Some(i);
                }
            }
        }
        // The line stays with the finger it renders for as long as that pin is touched:
        // moving the line between fingers would shake both.
        let lead = match self.impedance_lead {
            Some(current) if tick.signals.hot[current] && tick.commands.column_open[current % self.cols] => {
                Some(current)
            }
            _ => lead,
        };
        self.impedance_lead = lead;
        let i = lead?;
        let depth = (self.rest[i] - self.smoothed[i]).max(0.0);
        let sink_speed = -tick.signals.velocity[i];
        let p_max = max_pressure_pa.min(self.pump_pa).max(self.holding_pa);
        // A stiffness rendered through a lagging pressure is stable only while the pin's
        // damping exceeds K·τ/2 (τ: the request's two filter poles and the regulator); our law
        // adds what this pin's own damping lacks (docs/haptics.md), the thesis' law nothing.
        let lag = 2.0 / (2.0 * std::f64::consts::PI * filter_hz) + self.regulator_lag_s;
        let stabilising = if thesis_law {
            0.0
        } else {
            (0.5 * stiffness * lag - self.pin_damping[i]).max(0.0)
        };
        let raw =
            self.holding_pa + (stiffness * depth + (damping + stabilising) * sink_speed.max(0.0)) / self.bottom_area;
        let raw = raw.clamp(self.holding_pa, p_max);
        // Second-order (two equal first-order) low-pass on the request, as the thesis did.
        let a = 1.0 - (-2.0 * std::f64::consts::PI * filter_hz * dt).exp();
        if !self.pressure_filter[0].is_finite() {
            self.pressure_filter = [raw; 2];
        }
        self.pressure_filter[0] += a * (raw - self.pressure_filter[0]);
        self.pressure_filter[1] += a * (self.pressure_filter[0] - self.pressure_filter[1]);
        tick.signals.supply_request_pa = self.pressure_filter[1];
        tick.signals.supply_request_thesis = thesis_law;
        let r = i / self.cols;
        // The row is open to the line once the pin is pressed below its shape, so that it
        // feels the line's pressure at every depth; at or above the shape it is held there (the
        // holding pressure lifts a free pin slowly, and a touch ends only at the shape).
        let duty = if depth > 0.25 * self.settings.tolerance_m {
            let throttle = if passivity {
                let line = tick.signals.line_pressure_pa;
                let rendered = if line.is_finite() {
                    line * self.bottom_area - self.top_load_n
                } else {
                    0.0
                };
                let stored = 0.5 * stiffness * depth * depth;
                let alpha = self.passivity[i].observe(rendered, sink_speed, stored, dt);
                VALVE_DAMPING / (VALVE_DAMPING + alpha)
            } else {
                1.0
            };
            self.settings.duty_limit * throttle
        } else {
            self.track_duty(i, self.rest[i], 0.0, self.smoothed[i])
        };
        tick.commands.row_duty[r] = duty;
        tick.channels.get_mut(self.target_channel)[i] = self.rest[i];
        Some(r)
    }
}

impl Stage for HapticStage {
    type Command = HapticCommand;

    fn name(&self) -> &'static str {
        "haptic"
    }

    fn accept(&mut self, command: &HapticCommand) -> Result<(), Rejected> {
        match *command {
            HapticCommand::SetMode(mode) => {
                mode.check(self.settings.stroke_m)?;
                self.mode = mode;
                self.end_episode();
            }
            HapticCommand::SetMaterial { region, material } => {
                material.check()?;
                let fits = |start: usize, len: usize, of: usize| len > 0 && start < of && len <= of - start;
                if !fits(region.row, region.rows, self.rows) {
                    return Err(Rejected::OutOfBounds {
                        index: region.row + region.rows,
                        len: self.rows,
                    });
                }
                if !fits(region.col, region.cols, self.cols) {
                    return Err(Rejected::OutOfBounds {
                        index: region.col + region.cols,
                        len: self.cols,
                    });
                }
                let mut same_kind = true;
                for r in region.row..region.row + region.rows {
                    for c in region.col..region.col + region.cols {
                        let pin = &mut self.material[r * self.cols + c];
                        same_kind &= std::mem::discriminant(pin) == std::mem::discriminant(&material);
                        *pin = material;
                    }
                }
                if !same_kind {
                    self.end_episode();
                }
            }
        }
        Ok(())
    }

    fn on_event(&mut self, _event: LoopEvent) {
        self.end_episode();
    }

    fn update(&mut self, tick: &mut Tick<'_>) {
        self.take_clock(tick.sensors.time_s);
        tick.signals.moulded_target.fill(f64::NAN);
        tick.channels.get_mut(self.target_channel).fill(f64::NAN);
        tick.signals.seal_overpushed = self.mode == ModeSpec::Rigid;
        if self.mode == ModeSpec::Rigid || !tick.signals.touched || !tick.signals.valves_owned {
            if self.episode {
                self.end_episode();
            }
            tick.channels.get_mut(self.force_channel).fill(0.0);
            return;
        }
        if !self.episode {
            self.begin_episode(tick.signals, &tick.sensors.heights_m);
        }
        let dt = self.step_s;
        // A freed pin in shaping is soft: the estimate's noise over its stiffness would wander
        // it, so its force is filtered harder.
        let cutoff = if matches!(self.mode, ModeSpec::Shaping { .. }) {
            SHAPING_FORCE_FILTER_HZ
        } else {
            FORCE_FILTER_HZ
        };
        let a = 1.0 - (-2.0 * std::f64::consts::PI * cutoff * dt).exp();
        for i in 0..self.force.len() {
            let signals = &*tick.signals;
            // On an end stop the estimate is not valid: the push is taken to fade slowly, so
            // that a pin held on the stop stays down and a pin let go there comes back up.
            if signals.hot[i] && !signals.force_valid[i] {
                self.force[i] *= 1.0 - dt / INVALID_FORCE_FADE_S;
                continue;
            }
            let raw = if signals.hot[i] && signals.force[i] > FORCE_DEAD_ZONE_N {
                signals.force[i]
            } else {
                0.0
            };
            self.force[i] += a * (raw - self.force[i]);
        }
        for i in 0..self.smoothed.len() {
            let step = 0.1 * (tick.sensors.heights_m[i] - self.smoothed[i]);
            self.smoothed[i] += step;
            self.rate[i] += 0.05 * (step / dt - self.rate[i]);
        }
        tick.channels.get_mut(self.force_channel).copy_from_slice(&self.force);
        if !self.focus_column(tick) {
            return;
        }
        match self.mode {
            ModeSpec::Rigid => {}
            ModeSpec::Admittance {
                mass_kg,
                thesis_scheme,
                passivity,
            } => {
                self.integrate(mass_kg, passivity, &tick.signals.velocity);
                self.drive_rows(tick, None, thesis_scheme);
            }
            ModeSpec::Impedance {
                stiffness,
                damping,
                filter_hz,
                thesis_law,
                passivity,
                max_pressure_pa,
            } => {
                self.integrate(SHAPING_MASS, false, &tick.signals.velocity);
                let row = self.impedance(
                    tick,
                    stiffness,
                    damping,
                    filter_hz,
                    thesis_law,
                    passivity,
                    max_pressure_pa,
                );
                self.drive_rows(tick, row, false);
            }
            ModeSpec::Shaping {
                still_speed,
                hold_s,
                push_speed,
                rest_m,
                ..
            } => {
                self.shape(tick.signals, still_speed, hold_s, push_speed, rest_m);
                self.integrate(SHAPING_MASS, false, &tick.signals.velocity);
                self.drive_rows(tick, None, false);
            }
        }
        let targets = &tick.signals.display_target;
        for (moulded, (&rest, &shown)) in tick
            .signals
            .moulded_target
            .iter_mut()
            .zip(self.rest.iter().zip(targets))
        {
            if rest.is_finite() && (rest - shown).abs() > 1e-7 {
                *moulded = rest;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cell::feedforward::THESIS_DUTY_LINE;
    use crate::io::{Commands, Sensors};
    use crate::stage::{Channels, Signals, Stage, Tick};

    /// The depth, m, the admittance body of one pin pushed with a steady 0.3 N has reached
    /// after `seconds`, the stage ticked every `periods` periods of 1 ms (the sensors' clock
    /// advancing that much between ticks, as a wall-clock loop that fell behind hands them).
    fn depth_after(seconds: f64, periods: u32) -> f64 {
        let file = DeviceFile::gt_5x5();
        let dt = 1e-3;
        let mut channels = Channels::new(1);
        let mut stage = HapticStage::new(&file, 1, 1, dt, vec![THESIS_DUTY_LINE], &mut channels);
        stage
            .accept(&HapticCommand::SetMode(ModeSpec::Admittance {
                mass_kg: 0.05,
                thesis_scheme: false,
                passivity: false,
            }))
            .unwrap();
        let mut signals = Signals::new(1, 1);
        signals.display_target[0] = 0.020;
        signals.hot[0] = true;
        signals.touched = true;
        signals.force[0] = 0.3;
        signals.force_valid[0] = true;
        signals.valves_owned = true;
        let mut sensors = Sensors::new(1);
        sensors.heights_m[0] = 0.020;
        let mut commands = Commands::safe(1, 1);
        let ticks = (seconds / (periods as f64 * dt)).round() as u32;
        for k in 0..=ticks {
            sensors.time_s = (k * periods) as f64 * dt;
            let mut tick = Tick {
                sensors: &sensors,
                signals: &mut signals,
                channels: &mut channels,
                commands: &mut commands,
                pool: &crate::parallel::ForkJoin::serial(),
            };
            stage.update(&mut tick);
        }
        stage.bodies.x[0]
    }

    #[test]
    fn a_tick_that_stands_for_several_periods_advances_the_bodies_over_them() {
        // Every period, or every third (one sample for three periods): the same depth after
        // 60 ms, to the step size's own error; a stage that took each tick for one period
        // would be at the 20 ms depth, which this test tells apart.
        let every = depth_after(0.060, 1);
        let third = depth_after(0.060, 3);
        let one_period_each = depth_after(0.020, 1);
        assert!(every > 0.0, "the push moves the body down: {every} m");
        assert!(
            (third - every).abs() < 0.1 * every,
            "every third period {third} m, every period {every} m"
        );
        assert!(
            (one_period_each - every).abs() > 0.3 * every,
            "20 ms {one_period_each} m against 60 ms {every} m: the test cannot tell them apart"
        );
        // A clock that does not advance (a replay) counts one period; one that jumps counts
        // at most MAX_STEP_PERIODS.
        let jumped = depth_after(0.060, 30);
        assert!(
            jumped < every,
            "a 30-period jump takes at most 3 periods a tick: {jumped} m"
        );
    }
}
