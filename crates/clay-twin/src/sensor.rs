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
    /// The zero the readings are converted with (the device file's).
    zero_count: f64,
    /// Each pin's true reading on its bottom stop, counts (the file's zero unless overridden).
    pin_zero_count: Vec<f64>,
    full_scale: f64,
    noise: f64,
    /// Line sensor: output at 0 Pa (V), V per Pa, ADC volts per count, count range, noise (V).
    line_offset: f64,
    line_slope: f64,
    line_volts_per_count: f64,
    line_full_scale: f64,
    line_noise: f64,
    /// The line sensor's true transfer: pressures (Pa) and outputs (V).
    line_table_pa: Vec<f64>,
    line_table_v: Vec<f64>,
    rng: Pcg64,
}

impl Sensors {
    /// The sensors of a device file's pins `pin_ids` (each pin's id in the file, for its
    /// override); `seed` drives the noise.
    pub fn new(file: &DeviceFile, pin_ids: impl Iterator<Item = (usize, usize)>, seed: u64) -> Self {
        Self {
            resolution: file.sensor.resolution_m,
            zero_count: file.sensor.zero_count,
            pin_zero_count: pin_ids
                .map(|(x, y)| {
                    file.override_for(x, y)
                        .and_then(|o| o.sensor_zero_count)
                        .unwrap_or(file.sensor.zero_count)
                })
                .collect(),
            full_scale: ((1u64 << file.sensor.adc_bits) - 1) as f64,
            noise: file.sensor.noise_std_m,
            line_offset: file.supply_line.sensor_offset_v,
            line_slope: file.supply_line.sensor_slope_v_per_pa,
            line_volts_per_count: file.supply_line.sensor_adc_full_scale_v
                / ((1u64 << file.supply_line.sensor_adc_bits) - 1) as f64,
            line_full_scale: ((1u64 << file.supply_line.sensor_adc_bits) - 1) as f64,
            line_noise: file.supply.line_sensor_noise_std_pa * file.supply_line.sensor_slope_v_per_pa,
            line_table_pa: file.supply_line.sensor_table_pa.clone(),
            line_table_v: file.supply_line.sensor_table_v.clone(),
            rng: Pcg64::seed_from_u64(seed),
        }
    }

    /// The line sensor's output at `p` Pa: its table, linear between points and extended with
    /// the end segments' slopes.
    fn line_volts(&self, p: f64) -> f64 {
        let (tp, tv) = (&self.line_table_pa, &self.line_table_v);
        let n = tp.len();
        let k = tp[1..n - 1].iter().take_while(|&&x| x <= p).count();
        tv[k] + (tv[k + 1] - tv[k]) * (p - tp[k]) / (tp[k + 1] - tp[k])
    }

    /// Measured heights of the true `heights` (m) into `out`, then the measured line pressure
    /// of the true `line_pressure` (Pa): the sensor's voltage with its noise through the ADC,
    /// converted back to Pa with the calibration. Allocation-free.
    pub fn sample(&mut self, heights: &[f64], line_pressure: f64, out: &mut [f64]) -> f64 {
        for ((h, &truth), &zero) in out.iter_mut().zip(heights).zip(&self.pin_zero_count) {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            let analogue = truth + self.noise * z;
            let count = (zero + analogue / self.resolution).round().clamp(0.0, self.full_scale);
            *h = (count - self.zero_count) * self.resolution;
        }
        let z: f64 = StandardNormal.sample(&mut self.rng);
        let volts = self.line_volts(line_pressure) + self.line_noise * z;
        let count = (volts / self.line_volts_per_count)
            .round()
            .clamp(0.0, self.line_full_scale);
        (count * self.line_volts_per_count - self.line_offset) / self.line_slope
    }
}
