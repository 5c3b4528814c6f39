//! The tick pipeline: an ordered list of stages run every tick, then the supervisor.
//!
//! A tick: every stage in registration order reads the sensors and the [`Signals`] earlier
//! stages published, publishes its own, writes its part of the [`Commands`] and its recorded
//! channels; the [`Supervisor`] then checks the commands; finally the commands actually sent
//! are noted in the signals for the next tick's estimators. The standard order is
//! estimate → surface → (haptic) → tracking → control → (supply) → supervisor
//! ([`Pipeline::for_device`]). A new stage is a type implementing [`Stage`] in its own module
//! plus one [`Pipeline::push`]; a new level's commands are one variant of [`Command`] and one
//! [`Route`] impl here.
//!
//! Commands reach the stages of their level: [`Command::Cell`] goes to every stage whose
//! `Stage::Command` is [`CellCommand`], and so on. Loop-wide commands become [`LoopEvent`]s
//! that every stage hears. A command no stage takes is [`Rejected::Unsupported`].

use crate::cell::control::ControlStage;
use crate::cell::estimate::EstimateStage;
use crate::cell::feedforward::duty_lines;
use crate::cell::open_loop::OpenLoop;
use crate::cell::tracking::{PinRecalibration, TrackingStage};
use crate::cell::{CellCommand, ControlMode, EstimateCommand};
use crate::haptic::{HapticCommand, HapticStage};
use crate::io::{Commands, Sensors};
use crate::parallel::{default_threads, ForkJoin};
use crate::params::DeviceFile;
use crate::stage::{Channel, Channels, LoopEvent, NoCommand, Rejected, Signals, Stage, Tick};
use crate::supervisor::Supervisor;
use crate::supply::{SupplyCommand, SupplyStage};
use crate::surface::{PushLimits, RefreshSettings, SurfaceCommand, SurfaceStage};
use std::any::Any;
use std::time::Instant;

/// A message from the API level to the loop. It crosses the lock-free command queue, so it
/// stays `Copy` and allocation-free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Every level idle, every row valve closed (the columns as they are).
    StopAll,
    /// The device was put at rest: restart every estimate from the next measured heights.
    Reset,
    /// Take one pin out of service (a failed check: a stuck or railed sensor, a pin that does
    /// not move, a leak) or put it back. A disabled pin is left out of displays, never hot,
    /// has no valid force estimate and takes no closed-loop command; raw valve commands still
    /// reach it (they drive rows and columns, not pins), so a check can test it again.
    PinEnabled {
        /// Pin index (row-major).
        pin: usize,
        /// `false` disables it.
        enabled: bool,
    },
    /// New values for one pin's model, taken while the device runs: every stage that models
    /// the pin takes them, and the readings move onto a new sensor zero at once.
    RecalibratePin(PinRecalibration),
    /// A command of the cell level's estimate stage.
    Estimate(EstimateCommand),
    /// A command of the cell level's control stage.
    Cell(CellCommand),
    /// A command of the surface level.
    Surface(SurfaceCommand),
    /// A command of the supply level.
    Supply(SupplyCommand),
    /// A command of the haptic level.
    Haptic(HapticCommand),
}

/// How [`Command`] finds the commands of one level: `Some` for that level's variant.
pub trait Route<C> {
    /// This command as a command of level `C`, if it is one.
    fn route(&self) -> Option<&C>;
}

impl Route<NoCommand> for Command {
    fn route(&self) -> Option<&NoCommand> {
        None
    }
}

impl Route<EstimateCommand> for Command {
    fn route(&self) -> Option<&EstimateCommand> {
        match self {
            Command::Estimate(c) => Some(c),
            _ => None,
        }
    }
}

impl Route<CellCommand> for Command {
    fn route(&self) -> Option<&CellCommand> {
        match self {
            Command::Cell(c) => Some(c),
            _ => None,
        }
    }
}

impl Route<SupplyCommand> for Command {
    fn route(&self) -> Option<&SupplyCommand> {
        match self {
            Command::Supply(c) => Some(c),
            _ => None,
        }
    }
}

impl Route<HapticCommand> for Command {
    fn route(&self) -> Option<&HapticCommand> {
        match self {
            Command::Haptic(c) => Some(c),
            _ => None,
        }
    }
}

impl Route<SurfaceCommand> for Command {
    fn route(&self) -> Option<&SurfaceCommand> {
        match self {
            Command::Surface(c) => Some(c),
            _ => None,
        }
    }
}

/// A stage with its command type erased, as the pipeline holds it.
trait PipelineStage: Send {
    fn name(&self) -> &'static str;
    fn route(&mut self, command: &Command) -> Option<Result<(), Rejected>>;
    fn on_event(&mut self, event: LoopEvent);
    fn on_recalibrate(&mut self, values: &PinRecalibration);
    fn update(&mut self, tick: &mut Tick<'_>);
    fn busy(&self) -> bool;
    fn as_any(&self) -> &dyn Any;
}

impl<S> PipelineStage for S
where
    S: Stage + 'static,
    Command: Route<S::Command>,
{
    fn name(&self) -> &'static str {
        Stage::name(self)
    }

    fn route(&mut self, command: &Command) -> Option<Result<(), Rejected>> {
        let own: Option<&S::Command> = command.route();
        own.map(|c| self.accept(c))
    }

    fn on_event(&mut self, event: LoopEvent) {
        Stage::on_event(self, event)
    }

    fn on_recalibrate(&mut self, values: &PinRecalibration) {
        Stage::on_recalibrate(self, values)
    }

    fn update(&mut self, tick: &mut Tick<'_>) {
        Stage::update(self, tick)
    }

    fn busy(&self) -> bool {
        Stage::busy(self)
    }

    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The ordered stages of one loop, their channels and signals, and the supervisor.
pub struct Pipeline {
    rows: usize,
    cols: usize,
    stages: Vec<Box<dyn PipelineStage>>,
    channels: Channels,
    signals: Signals,
    supervisor: Supervisor,
    /// Wall time each stage took over the ticks since profiling was switched on, s (the
    /// supervisor last); `None` when not profiling (a tick then reads no clock).
    stage_seconds: Option<Vec<f64>>,
    /// The threads the stages split their blocks of rows over.
    pool: ForkJoin,
    /// Each pin's calibrated sensor zero less the device file's, m: subtracted from every
    /// reading before a stage sees it (sized once for a device file's pipeline; empty for one
    /// built stage by stage, which knows no sensor).
    zero_shift_m: Vec<f64>,
    /// Whether any shift is not zero (else the readings are left as they are).
    zero_shifted: bool,
    /// The device file's sensor zero (counts), its resolution (m per count) and the ADC's
    /// largest count: a recalibrated zero becomes a shift with them (`None`: no device file).
    sensor_zero: Option<(f64, f64, f64)>,
}

impl Pipeline {
    /// A pipeline with no stage for a `rows × cols` device (every tick sends what the
    /// commands held before: build it up with [`Pipeline::push`]).
    pub fn new(rows: usize, cols: usize) -> Self {
        Self {
            rows,
            cols,
            stages: Vec::new(),
            channels: Channels::new(rows * cols),
            signals: Signals::new(rows, cols),
            supervisor: Supervisor::default(),
            stage_seconds: None,
            pool: ForkJoin::new(default_threads(rows, cols)),
            zero_shift_m: Vec::new(),
            zero_shifted: false,
            sensor_zero: None,
        }
    }

    /// The standard stack of a device file: estimate → surface → haptic → tracking → control →
    /// supply → supervisor, with the file's estimators, observers, feed-forward lines and `[control]` settings. Pin `i`
    /// takes the parameters of the device's pin `i`. The bindings, the tests and the
    /// experiments all build their loop here.
    pub fn for_device(file: &DeviceFile, rows: usize, cols: usize, dt: f64) -> Self {
        Self::standard(file, rows, cols, dt, true)
    }

    /// The cell level alone (estimate → tracking → control → supply → supervisor): pins under per-pin
    /// control with no surface level above them.
    pub fn cell_only(file: &DeviceFile, rows: usize, cols: usize, dt: f64) -> Self {
        Self::standard(file, rows, cols, dt, false)
    }

    fn standard(file: &DeviceFile, rows: usize, cols: usize, dt: f64, surface: bool) -> Self {
        let mut p = Self::new(rows, cols);
        let full_scale = ((1u64 << file.sensor.adc_bits) - 1) as f64;
        p.sensor_zero = Some((file.sensor.zero_count, file.sensor.resolution_m, full_scale));
        let zero = file.sensor.zero_count;
        let calibrated = file.calibration.as_ref().map(|c| &c.sensor_zero_count);
        let shift = |i: usize| {
            calibrated
                .and_then(|z| z.get(i))
                .map_or(0.0, |z| (z - zero) * file.sensor.resolution_m)
        };
        // Sized now, so that a zero recalibrated while the loop runs never allocates.
        p.zero_shift_m = (0..rows * cols).map(shift).collect();
        p.zero_shifted = p.zero_shift_m.iter().any(|&s| s != 0.0);
        let starved = (file.supply_control.pump_loss_after_s / dt).ceil() as u64;
        p.supervisor = Supervisor::with_pump_watch(file.supply_line.holding_pressure_pa, starved);
        let pins = rows * cols;
        let lines = duty_lines(file, pins);
        let estimate = EstimateStage::for_device(file, rows, cols, dt, &lines, p.channels_mut());
        p.push(estimate);
        if surface {
            let settings = RefreshSettings::for_device(file, dt);
            let stage = SurfaceStage::new(rows, cols, settings, lines.clone(), p.channels_mut())
                .with_push(PushLimits::for_device(file));
            p.push(stage);
            let haptic = HapticStage::new(file, rows, cols, dt, lines.clone(), p.channels_mut());
            p.push(haptic);
        }
        // After the surface and haptic stages: it reads the touches they found this tick.
        let tracking = TrackingStage::new(file, pins, dt, p.channels_mut());
        p.push(tracking);
        let control = ControlStage::new(file, rows, cols, lines.clone(), p.channels_mut());
        p.push(control);
        p.push(SupplyStage::for_device(file, rows, cols, &lines, dt));
        p
    }

    /// Raw duties straight to the valves (then the supervisor).
    pub fn open_loop(rows: usize, cols: usize) -> Self {
        let mut p = Self::new(rows, cols);
        p.push(OpenLoop::new(rows, cols));
        p
    }

    /// The channel registry, for building a stage that registers its channels (before the
    /// stage is pushed).
    pub fn channels_mut(&mut self) -> &mut Channels {
        &mut self.channels
    }

    /// Append a stage: it runs after the stages already there, before the supervisor.
    pub fn push<S>(&mut self, stage: S)
    where
        S: Stage + 'static,
        Command: Route<S::Command>,
    {
        self.stages.push(Box::new(stage));
        if let Some(seconds) = &mut self.stage_seconds {
            seconds.push(0.0);
        }
    }

    /// Run the stages' blocks of rows on `threads` threads from now on (between ticks: it
    /// starts or stops workers). Results do not depend on it.
    pub fn set_threads(&mut self, threads: usize) {
        self.pool = ForkJoin::new(threads);
    }

    /// Threads the stages' blocks of rows run on.
    pub fn threads(&self) -> usize {
        self.pool.threads()
    }

    /// Start timing every stage's ticks (from zero), or stop (`false`). Between ticks only: it
    /// allocates.
    pub fn set_profiling(&mut self, on: bool) {
        self.stage_seconds = on.then(|| vec![0.0; self.stages.len() + 1]);
    }

    /// Wall time each stage took since [`Pipeline::set_profiling`], s, by stage name in tick
    /// order, the supervisor last; empty when not profiling.
    pub fn stage_profile(&self) -> Vec<(&'static str, f64)> {
        let Some(seconds) = &self.stage_seconds else {
            return Vec::new();
        };
        let names = self.stages.iter().map(|s| s.name()).chain(["supervisor"]);
        names.zip(seconds.iter().copied()).collect()
    }

    /// Rows of the device.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns of the device.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Put `sensors`' heights on each pin's calibrated zero (the device reads them on the
    /// device file's): the runtime calls it on every sample before [`Pipeline::update`].
    /// Allocation-free; nothing to do on a unit with no calibration.
    pub fn correct_readings(&self, sensors: &mut Sensors) {
        if !self.zero_shifted {
            return;
        }
        for (h, shift) in sensors.heights_m.iter_mut().zip(&self.zero_shift_m) {
            *h -= shift;
        }
    }

    /// Each pin's calibrated zero less the device file's, m (empty: a pipeline with no device
    /// file).
    pub fn sensor_zero_shift_m(&self) -> &[f64] {
        &self.zero_shift_m
    }

    /// The first stage of type `S`, if there is one (for setup code and tests).
    pub fn stage<S: 'static>(&self) -> Option<&S> {
        self.stages.iter().find_map(|s| s.as_any().downcast_ref::<S>())
    }

    /// Take a command (between ticks, on the loop thread).
    pub fn accept(&mut self, command: &Command) -> Result<(), Rejected> {
        let event = match command {
            Command::StopAll => Some(LoopEvent::StopAll),
            Command::Reset => Some(LoopEvent::Reset),
            _ => None,
        };
        if let Some(event) = event {
            for s in &mut self.stages {
                s.on_event(event);
            }
            return Ok(());
        }
        if let Command::RecalibratePin(values) = *command {
            crate::stage::check_index(values.pin, self.signals.disabled.len())?;
            let full_scale = self.sensor_zero.map_or(f64::INFINITY, |z| z.2);
            values.check(full_scale)?;
            if values.is_empty() {
                return Ok(());
            }
            if values.sensor_zero_count.is_finite() {
                // A pipeline built without a device file has no sensor to move the zero of.
                let (zero, resolution, _) = self.sensor_zero.ok_or(Rejected::Unsupported)?;
                self.zero_shift_m[values.pin] = (values.sensor_zero_count - zero) * resolution;
                self.zero_shifted = true;
            }
            for s in &mut self.stages {
                s.on_recalibrate(&values);
            }
            return Ok(());
        }
        if let Command::PinEnabled { pin, enabled } = *command {
            let pin = crate::stage::check_index(pin, self.signals.disabled.len())?;
            self.signals.disabled[pin] = !enabled;
            if !enabled {
                // A closed loop on the pin ends with it (its readings are not trusted).
                let open_loop = Command::Cell(CellCommand::Track {
                    pin,
                    mode: ControlMode::OpenLoop,
                    target: 0.0,
                });
                for s in &mut self.stages {
                    let _ = s.route(&open_loop);
                }
            }
            return Ok(());
        }
        // Closed loops and pushes act on a pin's readings: a disabled pin takes none.
        let on_pin = match *command {
            Command::Cell(CellCommand::Track { pin, mode, .. }) if mode != ControlMode::OpenLoop => Some(pin),
            Command::Surface(SurfaceCommand::Push { pin, .. }) => Some(pin),
            _ => None,
        };
        if let Some(pin) = on_pin {
            if self.signals.disabled.get(pin) == Some(&true) {
                return Err(Rejected::Disabled { pin });
            }
        }
        if let Command::Cell(CellCommand::RowDuty { .. } | CellCommand::ColumnOpen { .. } | CellCommand::Track { .. }) =
            command
        {
            for s in &mut self.stages {
                s.on_event(LoopEvent::DirectControl);
            }
        }
        // Every stage of the level hears it; the first refusal is the answer.
        let (mut taken, mut refusal) = (false, None);
        for s in &mut self.stages {
            if let Some(result) = s.route(command) {
                taken = true;
                if let Err(e) = result {
                    refusal.get_or_insert(e);
                }
            }
        }
        match (taken, refusal) {
            (false, _) => Err(Rejected::Unsupported),
            (true, Some(e)) => Err(e),
            (true, None) => Ok(()),
        }
    }

    /// One tick: every stage in order, then the supervisor. Returns whether the supervisor
    /// had to replace the commands by the safe state. Allocation-free.
    pub fn update(&mut self, sensors: &Sensors, out: &mut Commands) -> bool {
        // A request of the line lasts one tick: whoever wants it asks again.
        self.signals.supply_request_pa = f64::NAN;
        let mut clock = self.stage_seconds.as_ref().map(|_| Instant::now());
        for (index, stage) in self.stages.iter_mut().enumerate() {
            let mut tick = Tick {
                sensors,
                signals: &mut self.signals,
                channels: &mut self.channels,
                commands: out,
                pool: &self.pool,
            };
            stage.update(&mut tick);
            lap(&mut clock, &mut self.stage_seconds, index);
        }
        let fault = self.supervisor.check(&mut self.signals, out);
        self.signals.note_applied(out);
        lap(&mut clock, &mut self.stage_seconds, self.stages.len());
        fault
    }

    /// The recorded channels, in registration order.
    pub fn channels(&self) -> &[Channel] {
        self.channels.as_slice()
    }

    /// The signals the stages published on the last tick.
    pub fn signals(&self) -> &Signals {
        &self.signals
    }

    /// Whether a stage is in the middle of a task the API level may wait for.
    pub fn busy(&self) -> bool {
        self.stages.iter().any(|s| s.busy())
    }

    /// Ticks the supervisor made safe.
    pub fn faults(&self) -> u64 {
        self.supervisor.faults()
    }
}

/// Add the time since `clock` to `seconds[index]` and restart the clock (when profiling).
fn lap(clock: &mut Option<Instant>, seconds: &mut Option<Vec<f64>>, index: usize) {
    if let (Some(start), Some(seconds)) = (clock.as_mut(), seconds.as_mut()) {
        let now = Instant::now();
        seconds[index] += (now - *start).as_secs_f64();
        *start = now;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_disabled_pin_takes_no_closed_loop_and_no_push_until_enabled_again() {
        let file = DeviceFile::gt_5x5();
        let mut p = Pipeline::for_device(&file, 2, 2, 1e-3);
        let track = Command::Cell(CellCommand::Track {
            pin: 3,
            mode: ControlMode::Displacement,
            target: 0.01,
        });
        assert_eq!(
            p.accept(&Command::PinEnabled { pin: 4, enabled: false }),
            Err(Rejected::OutOfBounds { index: 4, len: 4 })
        );
        p.accept(&Command::PinEnabled { pin: 3, enabled: false }).unwrap();
        assert!(p.signals().disabled[3] && !p.signals().disabled[2]);
        assert_eq!(p.accept(&track), Err(Rejected::Disabled { pin: 3 }));
        let push = Command::Surface(SurfaceCommand::Push { pin: 3, force_n: 0.5 });
        assert_eq!(p.accept(&push), Err(Rejected::Disabled { pin: 3 }));
        // Open loop (what a check drives) is still taken.
        let open = Command::Cell(CellCommand::Track {
            pin: 3,
            mode: ControlMode::OpenLoop,
            target: 0.0,
        });
        assert_eq!(p.accept(&open), Ok(()));
        p.accept(&Command::PinEnabled { pin: 3, enabled: true }).unwrap();
        assert_eq!(p.accept(&track), Ok(()));
    }
}
