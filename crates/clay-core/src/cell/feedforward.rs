//! The identified velocity–duty line of each pin (eq. 3.15's feed-forward, Appendix A).

use crate::params::DeviceFile;

/// Velocity that a duty gives at steady state, from the identified feed-forward line
/// `|u| = slope·|v| + offset` of one pin (per direction), m/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DutyLine {
    /// Duty per m/s going up.
    pub up_slope: f64,
    /// Duty at which upward motion starts.
    pub up_offset: f64,
    /// Duty per m/s going down (magnitude).
    pub down_slope: f64,
    /// Duty magnitude at which downward motion starts.
    pub down_offset: f64,
}

impl DutyLine {
    /// Steady velocity for signed duty `u`, m/s (0 inside the dead band).
    pub fn velocity(&self, u: f64) -> f64 {
        if u > self.up_offset {
            (u - self.up_offset) / self.up_slope
        } else if u < -self.down_offset {
            (u + self.down_offset) / self.down_slope
        } else {
            0.0
        }
    }

    /// Duty that gives velocity `v` at steady state (signed; 0 for `v = 0`).
    pub fn duty(&self, v: f64) -> f64 {
        if v > 0.0 {
            self.up_slope * v + self.up_offset
        } else if v < 0.0 {
            self.down_slope * v - self.down_offset
        } else {
            0.0
        }
    }
}

/// The thesis' velocity–duty line of pin (0,0) (Fig. 3.10: duty% = 0.422·v[mm/s] + 17.93), in
/// SI: 4.22 duty per m/s, offset 0.1793, used up and down.
pub const THESIS_DUTY_LINE: DutyLine = DutyLine {
    up_slope: 4.22,
    up_offset: 0.1793,
    down_slope: 4.22,
    down_offset: 0.1793,
};

/// Per-pin duty lines of a device file for its first `pins` pins (pin-id order): the
/// identified feed-forward, or, for a device not identified yet, the thesis' line.
pub fn duty_lines(file: &DeviceFile, pins: usize) -> Vec<DutyLine> {
    (0..pins)
        .map(|i| match &file.feedforward {
            Some(ff) if i < ff.up_slope_s_per_m.len() => DutyLine {
                up_slope: ff.up_slope_s_per_m[i],
                up_offset: ff.up_offset[i],
                down_slope: ff.down_slope_s_per_m[i],
                down_offset: ff.down_offset[i],
            },
            _ => THESIS_DUTY_LINE,
        })
        .collect()
}
