//! The supply line that feeds every row valve. Today an ideal source: the pump side holds the
//! device file's `supply.supply_pressure_pa` whatever the rows draw, and the inlet/outlet flow
//! valves of the commands have no effect. The dynamic line (line volume, fluid compliance, the
//! air pulse damper, the flow valves) belongs here.

use clay_core::params::DeviceFile;
use clay_core::Commands;

/// The supply line's state.
#[derive(Debug, Clone, PartialEq)]
pub struct Supply {
    pressure: f64,
}

impl Supply {
    /// The line of a device file, at its supply pressure.
    pub fn new(file: &DeviceFile) -> Self {
        Self {
            pressure: file.supply.supply_pressure_pa,
        }
    }

    /// The line pressure the row valves see, Pa gauge.
    pub fn pressure(&self) -> f64 {
        self.pressure
    }

    /// Advance the line over one tick under `commands` while the rows draw `_row_flow` m³/s
    /// in total (an ideal source: nothing changes).
    pub fn step(&mut self, _commands: &Commands, _row_flow: f64, _dt: f64) {}
}
