//! The sensors: each pin's displacement sensor through its ADC (quantised, with analogue
//! noise and the converter's range) and the supply line's pressure sensor.

use clay_core::params::DeviceFile;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64;

/// `x.round()` (half away from zero) bit for bit, without the library call the baseline
/// x86-64 target makes of it: the sensor rounds every pin's reading every tick.
#[inline]
fn round_half_away(x: f64) -> f64 {
    // Under 2^52 the part toward zero is exact in an i64 and the fraction exact in an f64;
    // above it every f64 is whole (and NaN and the infinities round to themselves).
    if x.abs() < 4_503_599_627_370_496.0 {
        let whole = x as i64 as f64;
        let fraction = x - whole;
        let rounded = if fraction >= 0.5 {
            whole + 1.0
        } else if fraction <= -0.5 {
            whole - 1.0
        } else {
            whole
        };
        // round(−0.3) is −0.
        rounded.copysign(x)
    } else {
        x
    }
}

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
            let count = round_half_away(zero + analogue / self.resolution).clamp(0.0, self.full_scale);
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

#[cfg(test)]
mod tests {
    use super::round_half_away;

    #[test]
    fn the_readings_rounding_is_the_librarys_bit_for_bit() {
        let mut values = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            2.5,
            -2.5,
            0.49999999999999994,
            -0.49999999999999994,
            4_503_599_627_370_495.5,
            4_503_599_627_370_496.0,
            9.1e18,
            -9.3e18,
            1e300,
            f64::MAX,
            f64::MIN_POSITIVE,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        for _ in 0..100_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let u = (x >> 11) as f64 / (1u64 << 53) as f64;
            values.push((u - 0.3) * 9000.0);
            values.push(((u - 0.5) * 8000.0).round() + 0.5);
        }
        for v in values {
            assert_eq!(round_half_away(v).to_bits(), v.round().to_bits(), "round({v:e})");
        }
        assert!(round_half_away(f64::NAN).is_nan());
    }
}
