//! The controller interface of the cell and surface levels, and the open-loop controller.

use crate::io::{Commands, Sensors};

/// A fixed-size message from the API level to the active controller. It crosses the
/// lock-free command queue, so it must stay `Copy` and allocation-free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// Raw signed duty of one row valve, fraction in [-1, 1].
    RowDuty {
        /// Row index.
        row: usize,
        /// Signed duty.
        duty: f64,
    },
    /// Open or seal one column's control adapters.
    ColumnOpen {
        /// Column index.
        col: usize,
        /// `true` opens.
        open: bool,
    },
    /// Every row valve to zero duty, every column as it is.
    StopAll,
}

/// Why a controller refused a setpoint.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Rejected {
    /// The index is outside the device.
    #[error("index {index} is outside 0..{len}")]
    OutOfBounds {
        /// The index given.
        index: usize,
        /// How many there are.
        len: usize,
    },
    /// The value is NaN, infinite or outside its range.
    #[error("value {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// The value given.
        value: f64,
        /// Smallest allowed.
        min: f64,
        /// Largest allowed.
        max: f64,
    },
}

/// One controller of the loop. `update` runs every tick and must not allocate, lock or block.
pub trait Controller: Send {
    /// Take a setpoint from the API level (between ticks, on the loop thread).
    fn accept(&mut self, setpoint: &Setpoint) -> Result<(), Rejected>;
    /// Compute this tick's commands from this tick's sensors.
    fn update(&mut self, sensors: &Sensors, out: &mut Commands);
}

/// Passes raw duties and column states straight to the valves: the experiments' controller.
#[derive(Debug, Clone)]
pub struct OpenLoop {
    duty: Vec<f64>,
    column_open: Vec<bool>,
}

impl OpenLoop {
    /// All valves closed, all columns open (so that duties move the pins).
    pub fn new(rows: usize, cols: usize) -> Self {
        Self {
            duty: vec![0.0; rows],
            column_open: vec![true; cols],
        }
    }

    /// The duties currently applied.
    pub fn duty(&self) -> &[f64] {
        &self.duty
    }
}

impl Controller for OpenLoop {
    fn accept(&mut self, setpoint: &Setpoint) -> Result<(), Rejected> {
        match *setpoint {
            Setpoint::RowDuty { row, duty } => {
                let len = self.duty.len();
                let slot = self
                    .duty
                    .get_mut(row)
                    .ok_or(Rejected::OutOfBounds { index: row, len })?;
                if !(-1.0..=1.0).contains(&duty) {
                    return Err(Rejected::OutOfRange {
                        value: duty,
                        min: -1.0,
                        max: 1.0,
                    });
                }
                *slot = duty;
            }
            Setpoint::ColumnOpen { col, open } => {
                let len = self.column_open.len();
                *self
                    .column_open
                    .get_mut(col)
                    .ok_or(Rejected::OutOfBounds { index: col, len })? = open;
            }
            Setpoint::StopAll => self.duty.fill(0.0),
        }
        Ok(())
    }

    fn update(&mut self, _sensors: &Sensors, out: &mut Commands) {
        out.row_duty.copy_from_slice(&self.duty);
        out.column_open.copy_from_slice(&self.column_open);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn open_loop_rejects_bad_setpoints_and_keeps_the_old_value() {
        let mut c = OpenLoop::new(2, 1);
        c.accept(&Setpoint::RowDuty { row: 1, duty: 0.5 }).unwrap();
        assert!(c.accept(&Setpoint::RowDuty { row: 2, duty: 0.1 }).is_err());
        assert!(c
            .accept(&Setpoint::RowDuty {
                row: 1,
                duty: f64::NAN
            })
            .is_err());
        assert!(c.accept(&Setpoint::RowDuty { row: 1, duty: 1.5 }).is_err());
        assert_eq!(c.duty(), &[0.0, 0.5]);
        let mut out = Commands::safe(2, 1);
        c.update(&Sensors::new(2), &mut out);
        assert_eq!(out.row_duty, vec![0.0, 0.5]);
        assert_eq!(out.column_open, vec![true]);
    }
}
