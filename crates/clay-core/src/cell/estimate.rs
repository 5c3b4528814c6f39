//! The estimate stage: every velocity estimator and force observer of the bank, every tick, on
//! every pin (so that a recording holds every estimate), fed with the duty each pin really got.

use super::feedforward::DutyLine;
use super::force::{Dob, EkfModel, ForceObserver, NonlinearKalman, Pio, Validity};
use super::velocity::{
    AlphaBetaGamma, FilteredDifference, KalmanSettings, LowAccelerationEstimator, ModelKalman, VelocityEstimator,
};
use super::EstimateCommand;
use crate::parallel::row_blocks;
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
    hot: &'a [bool],
    touched: bool,
    line_pressure_pa: f64,
    elapsed_s: f64,
    reset: bool,
    selected: usize,
}

impl Bank {
    /// One tick of the block's estimators, then its observers (on the selected estimator's
    /// velocity).
    fn update(&mut self, input: &BankInputs<'_>) {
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
        let velocity_channels = estimator_names
            .iter()
            .map(|name| channels.register(format!("velocity_estimate_{name}_m_per_s"), 0.0))
            .collect();
        let force_channels = observer_names
            .iter()
            .map(|name| {
                (
                    channels.register(format!("force_estimate_{name}_n"), 0.0),
                    channels.register(format!("force_valid_{name}"), 0.0),
                )
            })
            .collect();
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
        let k = &file.control;
        let settings = KalmanSettings {
            velocity_lag_s: k.kalman_lag_s,
            sensor_noise_m: file.sensor.noise_std_m,
            resolution_m: file.sensor.resolution_m,
            velocity_noise_m_per_s: k.kalman_velocity_noise_m_per_s,
            bias_noise_m_per_s: k.kalman_bias_noise_m_per_s,
            stroke_m: file.pin.stroke_m,
        };
        // Each pin on its own model: a calibrated unit's pins differ.
        let models = EkfModel::per_pin(file, rows * cols);
        let banks = row_blocks(rows, cols)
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
                    // Every block's filter takes the chamber from the device's first pin.
                    observers.push(Box::new(
                        NonlinearKalman::per_pin(models[range.clone()].to_vec(), block_lines, dt)
                            .with_chamber_of(&models[0]),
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

    fn update(&mut self, tick: &mut Tick<'_>) {
        let elapsed = tick.sensors.time_s - self.last_time_s;
        self.last_time_s = tick.sensors.time_s;
        let signals = &mut *tick.signals;
        let input = BankInputs {
            heights: &tick.sensors.heights_m,
            applied_duty: &signals.applied_duty,
            connected: &signals.connected,
            hot: &signals.hot,
            touched: signals.touched,
            line_pressure_pa: signals.line_pressure_pa,
            elapsed_s: if elapsed > 0.0 { elapsed } else { f64::NAN },
            reset: self.reset_pending,
            selected: self.selected,
        };
        tick.pool.for_each_mut(&mut self.banks, |bank| bank.update(&input));
        self.reset_pending = false;
        for bank in &self.banks {
            let pins = bank.pins.clone();
            for (&handle, est) in self.velocity_channels.iter().zip(&bank.estimators) {
                tick.channels.get_mut(handle)[pins.clone()].copy_from_slice(est.velocity());
            }
            signals.velocity[pins.clone()].copy_from_slice(bank.estimators[self.selected].velocity());
            // The linear observers model a pin connected to its row valve: their estimates of a
            // sealed pin are flagged not valid. The EKF models the sealed adapter too.
            for (&(force, valid), o) in self.force_channels.iter().zip(&bank.observers) {
                tick.channels.get_mut(force)[pins.clone()].copy_from_slice(o.force());
                let sealed_ok = o.sees_sealed_pins();
                let flags = &mut tick.channels.get_mut(valid)[pins.clone()];
                // A disabled pin's readings are not trusted: no force is valid there.
                for (((flag, &ok), &connected), &disabled) in flags
                    .iter_mut()
                    .zip(o.valid())
                    .zip(&signals.connected[pins.clone()])
                    .zip(&signals.disabled[pins.clone()])
                {
                    *flag = if ok && (connected || sealed_ok) && !disabled {
                        1.0
                    } else {
                        0.0
                    };
                }
            }
        }
        // The preferred (last) observer's estimate and flags, as recorded, for the later stages.
        if let Some(&(force, valid)) = self.force_channels.last() {
            signals.force.copy_from_slice(tick.channels.get(force));
            for (flag, &recorded) in signals.force_valid.iter_mut().zip(tick.channels.get(valid)) {
                *flag = recorded == 1.0;
            }
        }
    }
}
