//! The estimate stage: every velocity estimator and force observer of the bank, every tick, on
//! every pin (so that a recording holds every estimate), fed with the duty each pin really got.

use super::feedforward::DutyLine;
use super::force::{Dob, EkfModel, ForceObserver, NonlinearKalman, Pio, Validity};
use super::velocity::{
    AlphaBetaGamma, FilteredDifference, KalmanSettings, LowAccelerationEstimator, ModelKalman, VelocityEstimator,
};
use super::EstimateCommand;
use crate::params::DeviceFile;
use crate::stage::{check_index, ChannelHandle, Channels, LoopEvent, Rejected, Stage, Tick};

/// Runs the estimator bank and the observers; publishes the selected velocity and the
/// preferred observer's force (the last observer of the bank: the EKF on a designed device).
pub struct EstimateStage {
    estimators: Vec<Box<dyn VelocityEstimator>>,
    observers: Vec<Box<dyn ForceObserver>>,
    selected: usize,
    reset_pending: bool,
    /// Sensor time of the last update, s (NaN before the first).
    last_time_s: f64,
    velocity_channels: Vec<ChannelHandle>,
    /// Per observer: its force estimate (N) and validity flag (1/0) channels.
    force_channels: Vec<(ChannelHandle, ChannelHandle)>,
}

impl EstimateStage {
    /// A stage over `estimators` (at least one) and `observers`, registering their channels.
    /// The estimates restart from the first measured heights.
    pub fn new(
        estimators: Vec<Box<dyn VelocityEstimator>>,
        observers: Vec<Box<dyn ForceObserver>>,
        channels: &mut Channels,
    ) -> Self {
        assert!(!estimators.is_empty(), "an estimate stage needs at least one estimator");
        let velocity_channels = estimators
            .iter()
            .map(|e| channels.register(format!("velocity_estimate_{}_m_per_s", e.name()), 0.0))
            .collect();
        let force_channels = observers
            .iter()
            .map(|o| {
                (
                    channels.register(format!("force_estimate_{}_n", o.name()), 0.0),
                    channels.register(format!("force_valid_{}", o.name()), 0.0),
                )
            })
            .collect();
        Self {
            estimators,
            observers,
            selected: 0,
            reset_pending: true,
            last_time_s: f64::NAN,
            velocity_channels,
            force_channels,
        }
    }

    /// The standard bank of a device file: the four estimators and, if the device file holds
    /// observer designs, the PIO, the DOB and the EKF.
    pub fn for_device(file: &DeviceFile, pins: usize, dt: f64, lines: &[DutyLine], channels: &mut Channels) -> Self {
        let k = &file.control;
        let settings = KalmanSettings {
            velocity_lag_s: k.kalman_lag_s,
            sensor_noise_m: file.sensor.noise_std_m,
            resolution_m: file.sensor.resolution_m,
            velocity_noise_m_per_s: k.kalman_velocity_noise_m_per_s,
            bias_noise_m_per_s: k.kalman_bias_noise_m_per_s,
            stroke_m: file.pin.stroke_m,
        };
        let estimators: Vec<Box<dyn VelocityEstimator>> = vec![
            Box::new(FilteredDifference::new(pins, dt, k.difference_cutoff_hz.min(0.45 / dt))),
            Box::new(AlphaBetaGamma::new(pins, dt, k.abg_alpha)),
            Box::new(LowAccelerationEstimator::new(
                pins,
                dt,
                k.lae_zeta,
                2.0 * std::f64::consts::PI * k.lae_bandwidth_hz,
            )),
            Box::new(ModelKalman::new(lines.to_vec(), dt, settings)),
        ];
        let mut observers: Vec<Box<dyn ForceObserver>> = Vec::new();
        if let Some(design) = &file.observers {
            let validity = Validity {
                duty_limit: k.duty_limit,
                min_speed: design.valid_min_speed_m_per_s,
            };
            observers.push(Box::new(Pio::new(design, lines.to_vec(), validity)));
            observers.push(Box::new(Dob::new(design, lines.to_vec(), validity)));
            // Each pin on its own model: a calibrated unit's pins differ.
            observers.push(Box::new(NonlinearKalman::per_pin(
                EkfModel::per_pin(file, lines.len()),
                lines.to_vec(),
                dt,
            )));
        }
        Self::new(estimators, observers, channels)
    }

    /// Names of the estimators, in bank order.
    pub fn estimator_names(&self) -> Vec<&'static str> {
        self.estimators.iter().map(|e| e.name()).collect()
    }

    /// Names of the force observers, in bank order.
    pub fn observer_names(&self) -> Vec<&'static str> {
        self.observers.iter().map(|o| o.name()).collect()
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
                self.selected = check_index(index, self.estimators.len())?;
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
        let heights = &tick.sensors.heights_m;
        let signals = &mut *tick.signals;
        if self.reset_pending {
            for e in &mut self.estimators {
                e.reset(heights);
            }
            for o in &mut self.observers {
                o.reset(heights);
            }
            self.reset_pending = false;
        } else {
            for e in &mut self.estimators {
                e.update(heights, &signals.applied_duty);
            }
        }
        for (&handle, est) in self.velocity_channels.iter().zip(&self.estimators) {
            tick.channels.get_mut(handle).copy_from_slice(est.velocity());
        }
        signals
            .velocity
            .copy_from_slice(self.estimators[self.selected].velocity());
        let elapsed = tick.sensors.time_s - self.last_time_s;
        self.last_time_s = tick.sensors.time_s;
        for o in &mut self.observers {
            if signals.line_pressure_pa.is_finite() {
                o.set_supply_pressure(signals.line_pressure_pa);
            }
            o.set_elapsed(if elapsed > 0.0 { elapsed } else { f64::NAN });
            o.set_touched(signals.touched);
            o.set_hot(&signals.hot);
            o.update(heights, &signals.velocity, &signals.applied_duty, &signals.connected);
        }
        // The linear observers model a pin connected to its row valve: their estimates of a
        // sealed pin are flagged not valid. The EKF models the sealed adapter too.
        for (&(force, valid), o) in self.force_channels.iter().zip(&self.observers) {
            tick.channels.get_mut(force).copy_from_slice(o.force());
            let sealed_ok = o.sees_sealed_pins();
            let flags = tick.channels.get_mut(valid);
            // A disabled pin's readings are not trusted: no force is valid there.
            for (((flag, &ok), &connected), &disabled) in flags
                .iter_mut()
                .zip(o.valid())
                .zip(&signals.connected)
                .zip(&signals.disabled)
            {
                *flag = if ok && (connected || sealed_ok) && !disabled {
                    1.0
                } else {
                    0.0
                };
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
