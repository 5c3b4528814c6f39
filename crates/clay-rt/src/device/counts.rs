//! The sensors' calibration between ADC counts (what the wire carries) and SI units (what the
//! control stack uses): the device file's `[sensor]` for the heights, the line sensor's
//! least-squares line (Appendix B) for the pressure.

use clay_core::params::DeviceFile;

/// Counts ↔ SI for one device.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    resolution_m: f64,
    zero_count: f64,
    full_scale: f64,
    line_offset_v: f64,
    line_slope_v_per_pa: f64,
    line_volts_per_count: f64,
    line_full_scale: f64,
}

impl Calibration {
    /// The calibration of a device file.
    pub fn for_device(file: &DeviceFile) -> Self {
        let sl = &file.supply_line;
        let line_full_scale = ((1u64 << sl.sensor_adc_bits) - 1) as f64;
        Self {
            resolution_m: file.sensor.resolution_m,
            zero_count: file.sensor.zero_count,
            full_scale: ((1u64 << file.sensor.adc_bits) - 1) as f64,
            line_offset_v: sl.sensor_offset_v,
            line_slope_v_per_pa: sl.sensor_slope_v_per_pa,
            line_volts_per_count: sl.sensor_adc_full_scale_v / line_full_scale,
            line_full_scale,
        }
    }

    /// Largest height count.
    pub fn full_scale(&self) -> u16 {
        self.full_scale as u16
    }

    /// The height of a count, m.
    pub fn height_m(&self, count: u16) -> f64 {
        (count as f64 - self.zero_count) * self.resolution_m
    }

    /// The count of a height, m (nearest, within the ADC's range).
    pub fn height_count(&self, height_m: f64) -> u16 {
        if !height_m.is_finite() {
            return self.full_scale as u16;
        }
        (self.zero_count + height_m / self.resolution_m)
            .round()
            .clamp(0.0, self.full_scale) as u16
    }

    /// The line pressure of a count, Pa gauge.
    pub fn line_pa(&self, count: u16) -> f64 {
        (count as f64 * self.line_volts_per_count - self.line_offset_v) / self.line_slope_v_per_pa
    }

    /// The count of a line pressure, Pa gauge.
    pub fn line_count(&self, pa: f64) -> u16 {
        if !pa.is_finite() {
            return 0;
        }
        ((pa * self.line_slope_v_per_pa + self.line_offset_v) / self.line_volts_per_count)
            .round()
            .clamp(0.0, self.line_full_scale) as u16
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_heights_round_trip_on_the_grid_and_saturate_at_the_rails() {
        let cal = Calibration::for_device(&DeviceFile::gt_5x5());
        for count in [0u16, 16, 100, 4095] {
            assert_eq!(cal.height_count(cal.height_m(count)), count);
        }
        assert_eq!(cal.height_count(2.0), 4095, "past the ADC's 1.02 m range");
        assert_eq!(cal.height_count(-1.0), 0);
        for count in [100u16, 1000, 2000] {
            assert_eq!(cal.line_count(cal.line_pa(count)), count);
        }
    }
}
