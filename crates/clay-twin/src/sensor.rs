//! The sensors: each pin's displacement sensor through its ADC (quantised, with analogue
//! noise and the converter's range) and the supply line's pressure sensor.

use clay_core::params::DeviceFile;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64;

/// Sensor models and their noise source.
#[derive(Debug, Clone)]
pub(crate) struct Sensors {
    resolution: f64,
    zero_count: f64,
    full_scale: f64,
    noise: f64,
    line_noise: f64,
    rng: Pcg64,
}

impl Sensors {
    /// The sensors of a device file; `seed` drives the noise.
    pub fn new(file: &DeviceFile, seed: u64) -> Self {
        Self {
            resolution: file.sensor.resolution_m,
            zero_count: file.sensor.zero_count,
            full_scale: ((1u64 << file.sensor.adc_bits) - 1) as f64,
            noise: file.sensor.noise_std_m,
            line_noise: file.supply.line_sensor_noise_std_pa,
            rng: Pcg64::seed_from_u64(seed),
        }
    }

    /// Measured heights of the true `heights` (m) into `out`, then the measured line pressure
    /// of the true `line_pressure` (Pa). Allocation-free.
    pub fn sample(&mut self, heights: &[f64], line_pressure: f64, out: &mut [f64]) -> f64 {
        for (h, &truth) in out.iter_mut().zip(heights) {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            let analogue = truth + self.noise * z;
            let count = (self.zero_count + analogue / self.resolution)
                .round()
                .clamp(0.0, self.full_scale);
            *h = (count - self.zero_count) * self.resolution;
        }
        let z: f64 = StandardNormal.sample(&mut self.rng);
        line_pressure + self.line_noise * z
    }
}
