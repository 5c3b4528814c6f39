//! The estimate stage: every velocity estimator and force observer of the bank, every tick, on
//! every pin (so that a recording holds every estimate), fed with the duty each pin really got.

use super::feedforward::DutyLine;
use super::force::{Dob, EkfModel, ForceObserver, NonlinearKalman, Pio, Validity};
use super::tracking::PinRecalibration;
use super::velocity::{
    AlphaBetaGamma, FilteredDifference, KalmanSettings, LowAccelerationEstimator, ModelKalman, VelocityEstimator,
};
use super::EstimateCommand;
use crate::parallel::{row_blocks, SharedRows};
use crate::params::DeviceFile;
use crate::stage::{check_index, ChannelHandle, Channels, LoopEvent, Rejected, Stage, Tick};
use std::ops::Range;

/// The estimators and observers of one block of consecutive rows (see [`crate::parallel`]).
struct Bank {
    /// The block's pins.
    pins: Range<usize>,
    estimators: Vec<Box<dyn VelocityEstimator>>,
    observers: Vec<Box<dyn ForceObserver>>,
}

/// What every block's bank takes in a tick.
struct BankInputs<'a> {
    heights: &'a [f64],
    applied_duty: &'a [f64],
    connected: &'a [bool],
    disabled: &'a [bool],
    hot: &'a [bool],
    touched: bool,
    line_pressure_pa: f64,
    elapsed_s: f64,
    reset: bool,
    selected: usize,
}

/// Most channels the stage records: its estimators' velocities, its observers' forces and
/// validity flags.
const MAX_CHANNELS: usize = 16;

/// Where every block's bank writes its pins' part of the stage's outputs.
struct BankOutputs<'a> {
    /// The stage's channels in registration order: each estimator's velocity, then each
    /// observer's force and validity flag.
    channels: [Option<SharedRows<'a, f64>>; MAX_CHANNELS],
    /// The signals the later stages read: the selected velocity, the preferred observer's
    /// force and whether it is valid.
    velocity: SharedRows<'a, f64>,
    force: SharedRows<'a, f64>,
    force_valid: SharedRows<'a, bool>,
}

impl BankOutputs<'_> {
    /// Channel `k`'s values of `pins`.
    ///
    /// # Safety
    ///
    /// As [`SharedRows::range_mut`]: only the bank that owns `pins` takes them.
    #[allow(clippy::mut_from_ref)]
    unsafe fn channel(&self, k: usize, pins: Range<usize>) -> &mut [f64] {
        let rows = self.channels[k].as_ref().expect("every channel of the stage is shared");
        // SAFETY: the caller's promise.
        unsafe { rows.range_mut(pins) }
    }
}

impl Bank {
    /// One tick of the block's estimators, then its observers (on the selected estimator's
    /// velocity), each writing its estimates of the block's pins where `out` says.
    fn update(&mut self, input: &BankInputs<'_>, out: &BankOutputs<'_>) {
        let pins = self.pins.clone();
        let heights = &input.heights[pins.clone()];
        let duty = &input.applied_duty[pins.clone()];
        if input.reset {
            for e in &mut self.estimators {
                e.reset(heights);
            }
            for o in &mut self.observers {
                o.reset(heights);
            }
        } else {
            for e in &mut self.estimators {
                e.update(heights, duty);
            }
        }
        let velocity = self.estimators[input.selected].velocity();
        for o in &mut self.observers {
            if input.line_pressure_pa.is_finite() {
                o.set_supply_pressure(input.line_pressure_pa);
            }
            o.set_elapsed(input.elapsed_s);
            o.set_touched(input.touched);
            o.set_hot(&input.hot[pins.clone()]);
            o.update(heights, velocity, duty, &input.connected[pins.clone()]);
        }
        // SAFETY (every `channel` and `range_mut` below): this bank writes only its own pins,
        // and the banks' pins are disjoint.
        for (k, e) in self.estimators.iter().enumerate() {
            unsafe { out.channel(k, pins.clone()) }.copy_from_slice(e.velocity());
        }
        unsafe { out.velocity.range_mut(pins.clone()) }.copy_from_slice(velocity);
        let first_force = self.estimators.len();
        for (j, o) in self.observers.iter().enumerate() {
            unsafe { out.channel(first_force + 2 * j, pins.clone()) }.copy_from_slice(o.force());
            // The linear observers model a pin connected to its row valve: their estimates of
            // a sealed pin are flagged not valid. The EKF models the sealed adapter too.
            let sealed_ok = o.sees_sealed_pins();
            let flags = unsafe { out.channel(first_force + 2 * j + 1, pins.clone()) };
            // A disabled pin's readings are not trusted: no force is valid there.
            for (((flag, &ok), &connected), &disabled) in flags
                .iter_mut()
                .zip(o.valid())
                .zip(&input.connected[pins.clone()])
                .zip(&input.disabled[pins.clone()])
            {
                *flag = if ok && (connected || sealed_ok) && !disabled {
                    1.0
                } else {
                    0.0
                };
            }
            // The preferred (last) observer's estimate and flags, as recorded, for the later
            // stages.
            if j + 1 == self.observers.len() {
                unsafe { out.force.range_mut(pins.clone()) }.copy_from_slice(o.force());
                let valid = unsafe { out.force_valid.range_mut(pins.clone()) };
                for (v, &recorded) in valid.iter_mut().zip(flags.iter()) {
                    *v = recorded == 1.0;
                }
            }
        }
    }
}

/// Runs the estimator bank and the observers; publishes the selected velocity and the
/// preferred observer's force (the last observer of the bank: the EKF on a designed device).
/// A large array's bank is one per block of rows ([`crate::parallel::row_blocks`]), run on the
/// tick's threads.
pub struct EstimateStage {
    banks: Vec<Bank>,
    estimator_names: Vec<&'static str>,
    observer_names: Vec<&'static str>,
    selected: usize,
    reset_pending: bool,
    /// Sensor time of the last update, s (NaN before the first).
    last_time_s: f64,
    velocity_channels: Vec<ChannelHandle>,
    /// Per observer: its force estimate (N) and validity flag (1/0) channels.
    force_channels: Vec<(ChannelHandle, ChannelHandle)>,
}

impl EstimateStage {
    /// A stage over `estimators` (at least one) and `observers` of every pin, registering their
    /// channels. The estimates restart from the first measured heights.
    pub fn new(
        estimators: Vec<Box<dyn VelocityEstimator>>,
        observers: Vec<Box<dyn ForceObserver>>,
        channels: &mut Channels,
    ) -> Self {
        assert!(!estimators.is_empty(), "an estimate stage needs at least one estimator");
        let pins = estimators[0].velocity().len();
        Self::with_banks(
            vec![Bank {
                pins: 0..pins,
                estimators,
                observers,
            }],
            channels,
        )
    }

    fn with_banks(banks: Vec<Bank>, channels: &mut Channels) -> Self {
        let first = &banks[0];
        let estimator_names: Vec<&'static str> = first.estimators.iter().map(|e| e.name()).collect();
        let observer_names: Vec<&'static str> = first.observers.iter().map(|o| o.name()).collect();
        let velocity_channels: Vec<ChannelHandle> = estimator_names
            .iter()
            .map(|name| channels.register(format!("velocity_estimate_{name}_m_per_s"), 0.0))
            .collect();
        let force_channels: Vec<(ChannelHandle, ChannelHandle)> = observer_names
            .iter()
            .map(|name| {
                (
                    channels.register(format!("force_estimate_{name}_n"), 0.0),
                    channels.register(format!("force_valid_{name}"), 0.0),
                )
            })
            .collect();
        // The banks write the stage's channels as one span (`BankOutputs`).
        let registered: Vec<usize> = velocity_channels
            .iter()
            .chain(force_channels.iter().flat_map(|(f, v)| [f, v]))
            .map(|h: &ChannelHandle| h.index())
            .collect();
        assert!(
            registered.len() <= MAX_CHANNELS && registered.windows(2).all(|w| w[1] == w[0] + 1),
            "an estimate stage's channels are registered one after another, at most {MAX_CHANNELS}"
        );
        Self {
            banks,
            estimator_names,
            observer_names,
            selected: 0,
            reset_pending: true,
            last_time_s: f64::NAN,
            velocity_channels,
            force_channels,
        }
    }

    /// The standard bank of a device file for a `rows × cols` array, one per block of rows:
    /// the four estimators and, if the device file holds observer designs, the PIO, the DOB
    /// and the EKF. `lines` has one duty line per pin.
    pub fn for_device(
        file: &DeviceFile,
        rows: usize,
        cols: usize,
        dt: f64,
        lines: &[DutyLine],
        channels: &mut Channels,
    ) -> Self {
        Self::in_blocks(
            file,
            Self::kalman_settings(file),
            row_blocks(rows, cols),
            dt,
            lines,
            channels,
        )
    }

    /// The velocity Kalman filter's settings from a device file.
    fn kalman_settings(file: &DeviceFile) -> KalmanSettings {
        let k = &file.control;
        KalmanSettings {
            velocity_lag_s: k.kalman_lag_s,
            sensor_noise_m: file.sensor.noise_std_m,
            resolution_m: file.sensor.resolution_m,
            velocity_noise_m_per_s: k.kalman_velocity_noise_m_per_s,
            bias_noise_m_per_s: k.kalman_bias_noise_m_per_s,
            stroke_m: file.pin.stroke_m,
        }
    }

    /// The standard bank, one per block of pins (`blocks`: consecutive, covering the array).
    fn in_blocks(
        file: &DeviceFile,
        settings: KalmanSettings,
        blocks: Vec<Range<usize>>,
        dt: f64,
        lines: &[DutyLine],
        channels: &mut Channels,
    ) -> Self {
        let k = &file.control;
        // Each pin on its own model: a calibrated unit's pins differ.
        let models = EkfModel::per_pin(file, lines.len());
        let chamber = pooled_chamber(&models);
        let banks = blocks
            .into_iter()
            .map(|range| {
                let pins = range.len();
                let block_lines = lines[range.clone()].to_vec();
                let estimators: Vec<Box<dyn VelocityEstimator>> = vec![
                    Box::new(FilteredDifference::new(pins, dt, k.difference_cutoff_hz.min(0.45 / dt))),
                    Box::new(AlphaBetaGamma::new(pins, dt, k.abg_alpha)),
                    Box::new(LowAccelerationEstimator::new(
                        pins,
                        dt,
                        k.lae_zeta,
                        2.0 * std::f64::consts::PI * k.lae_bandwidth_hz,
                    )),
                    Box::new(ModelKalman::new(block_lines.clone(), dt, settings)),
                ];
                let mut observers: Vec<Box<dyn ForceObserver>> = Vec::new();
                if let Some(design) = &file.observers {
                    let validity = Validity {
                        duty_limit: k.duty_limit,
                        min_speed: design.valid_min_speed_m_per_s,
                    };
                    observers.push(Box::new(Pio::new(design, block_lines.clone(), validity)));
                    observers.push(Box::new(Dob::new(design, block_lines.clone(), validity)));
                    // Every block's filter takes one chamber, the array's (pooled_chamber).
                    observers.push(Box::new(
                        NonlinearKalman::per_pin(models[range.clone()].to_vec(), block_lines, dt)
                            .with_chamber_of(&chamber),
                    ));
                }
                Bank {
                    pins: range,
                    estimators,
                    observers,
                }
            })
            .collect();
        Self::with_banks(banks, channels)
    }

    /// Names of the estimators, in bank order.
    pub fn estimator_names(&self) -> Vec<&'static str> {
        self.estimator_names.clone()
    }

    /// Names of the force observers, in bank order.
    pub fn observer_names(&self) -> Vec<&'static str> {
        self.observer_names.clone()
    }

    /// Channels the stage records.
    fn channel_count(&self) -> usize {
        self.velocity_channels.len() + 2 * self.force_channels.len()
    }

    /// The estimator in use.
    pub fn selected(&self) -> usize {
        self.selected
    }
}

impl Stage for EstimateStage {
    type Command = EstimateCommand;

    fn name(&self) -> &'static str {
        "estimate"
    }

    fn accept(&mut self, command: &EstimateCommand) -> Result<(), Rejected> {
        match *command {
            EstimateCommand::UseEstimator { index } => {
                self.selected = check_index(index, self.estimator_names.len())?;
            }
        }
        Ok(())
    }

    fn on_event(&mut self, event: LoopEvent) {
        if event == LoopEvent::Reset {
            self.reset_pending = true;
        }
    }

    fn on_recalibrate(&mut self, r: &PinRecalibration) {
        if let Some(bank) = self.banks.iter_mut().find(|b| b.pins.contains(&r.pin)) {
            let local = r.pin - bank.pins.start;
            for o in &mut bank.observers {
                o.recalibrate_pin(local, r.coulomb_n, r.leakage_m3_per_pa_s);
            }
        }
    }

    fn update(&mut self, tick: &mut Tick<'_>) {
        let elapsed = tick.sensors.time_s - self.last_time_s;
        self.last_time_s = tick.sensors.time_s;
        let signals = &mut *tick.signals;
        let input = BankInputs {
            heights: &tick.sensors.heights_m,
            applied_duty: &signals.applied_duty,
            connected: &signals.connected,
            disabled: &signals.disabled,
            hot: &signals.hot,
            touched: signals.touched,
            line_pressure_pa: signals.line_pressure_pa,
            elapsed_s: if elapsed > 0.0 { elapsed } else { f64::NAN },
            reset: self.reset_pending,
            selected: self.selected,
        };
        let mut channels = [const { None }; MAX_CHANNELS];
        let span = tick.channels.span_mut(self.velocity_channels[0], self.channel_count());
        for (shared, channel) in channels.iter_mut().zip(span) {
            *shared = Some(SharedRows::new(&mut channel.values[..]));
        }
        let out = BankOutputs {
            channels,
            velocity: SharedRows::new(&mut signals.velocity),
            force: SharedRows::new(&mut signals.force),
            force_valid: SharedRows::new(&mut signals.force_valid),
        };
        tick.pool
            .for_each_mut(&mut self.banks, |bank| bank.update(&input, &out));
        self.reset_pending = false;
    }
}

/// The chamber every pin's force filter takes: the first pin's, with the median of the pins' open
/// compliances. A calibration identifies each pin's membrane to a few per cent (docs/calibration.md);
/// given to each pin's filter that noise cost more than it brought (on four units and three noise
/// seeds, admittance at 60 N/m within 10 % on 281 pins of 300, against 287 pooled and 288 with
/// the first pin's), and pooled, no one pin stands for all (a faulty first pin kept the nominal
/// membrane for every pin). Uncalibrated, every pin's is the file's.
fn pooled_chamber(models: &[EkfModel]) -> EkfModel {
    let mut open: Vec<f64> = models.iter().map(|m| m.pin.c1_open).collect();
    open.sort_by(f64::total_cmp);
    let mut chamber = models[0].clone();
    let n = open.len();
    let median = if n % 2 == 1 {
        open[n / 2]
    } else {
        0.5 * (open[n / 2 - 1] + open[n / 2])
    };
    chamber.pin = chamber.pin.with_c1_open(median);
    chamber
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cell::feedforward::duty_lines;
    use crate::io::{Commands, Sensors};
    use crate::parallel::ForkJoin;
    use crate::stage::Signals;

    /// Every channel's bits after `ticks` ticks of a stage over a 48×48 array whose pins move,
    /// seal and open, are driven and pushed in turn.
    fn run(stage: &mut EstimateStage, channels: &mut Channels, pool: &ForkJoin, ticks: usize) -> Vec<u64> {
        let (rows, cols) = (48, 48);
        let mut signals = Signals::new(rows, cols);
        let mut sensors = Sensors::new(rows * cols);
        let mut commands = Commands::safe(rows, cols);
        let mut bits = Vec::new();
        for k in 0..ticks {
            sensors.time_s = k as f64 * 1e-3;
            for i in 0..rows * cols {
                let phase = 0.002 * (k * (1 + i % 5)) as f64 + i as f64;
                sensors.heights_m[i] = ((0.02 + 0.004 * phase.sin()) / 2.5e-4).round() * 2.5e-4;
                signals.applied_duty[i] = if i % 3 == 0 { 0.6 * phase.cos() } else { 0.0 };
                signals.connected[i] = (i + k / 100) % 4 == 0;
                signals.hot[i] = i == 700 && k > 300;
            }
            signals.touched = k > 300;
            signals.line_pressure_pa = 1.5e5 + 1e3 * (k % 7) as f64;
            let mut tick = Tick {
                sensors: &sensors,
                signals: &mut signals,
                channels,
                commands: &mut commands,
                pool,
            };
            stage.update(&mut tick);
        }
        for c in channels.as_slice() {
            bits.extend(c.values.iter().map(|v| v.to_bits()));
        }
        bits.extend(signals.velocity.iter().chain(&signals.force).map(|v| v.to_bits()));
        bits.extend(signals.force_valid.iter().map(|&v| u64::from(v)));
        bits
    }

    #[test]
    fn blocks_of_rows_on_any_thread_count_compute_what_one_bank_over_the_array_does() {
        let file = DeviceFile::gt_5x5();
        let (rows, cols, dt) = (48, 48, 1e-3);
        let lines = duty_lines(&file, rows * cols);
        let whole = {
            let mut channels = Channels::new(rows * cols);
            let settings = EstimateStage::kalman_settings(&file);
            let one_block = 0..rows * cols;
            let mut stage = EstimateStage::in_blocks(&file, settings, vec![one_block], dt, &lines, &mut channels);
            run(&mut stage, &mut channels, &ForkJoin::serial(), 600)
        };
        for threads in [1, 2, 3] {
            let mut channels = Channels::new(rows * cols);
            let mut stage = EstimateStage::for_device(&file, rows, cols, dt, &lines, &mut channels);
            assert_eq!(stage.banks.len(), crate::parallel::BLOCKS);
            let blocks = run(&mut stage, &mut channels, &ForkJoin::new(threads), 600);
            let differing = whole.iter().zip(&blocks).filter(|(a, b)| a != b).count();
            assert_eq!((whole.len(), differing), (blocks.len(), 0), "{threads} threads");
        }
    }
}
