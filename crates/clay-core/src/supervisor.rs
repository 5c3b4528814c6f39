//! The safety supervisor, the last step of every tick: commands that are not finite or out of
//! range never reach the device. The tick's commands are replaced by the safe state (every
//! valve closed, every column sealed) and a fault is counted; the loop goes on.
//!
//! It also watches the supply: a line that stays under the holding pressure while it is fed
//! (the source valve open or the inlet driven) for longer than a set time has lost its pump,
//! and the supervisor says so in [`Signals::supply_lost`] until the pressure comes back.

use crate::io::Commands;
use crate::stage::Signals;

/// Checks each tick's commands and the supply, and counts the ticks it made safe.
#[derive(Debug, Clone, Default)]
pub struct Supervisor {
    faults: u64,
    /// The pump watch: the holding pressure (Pa) and how many ticks under it mean a lost pump.
    pump_watch: Option<(f64, u64)>,
    starved_ticks: u64,
}

impl Supervisor {
    /// A supervisor that also watches the supply line: under `holding_pa` for `ticks` ticks
    /// while fed means the pump is lost.
    pub fn with_pump_watch(holding_pa: f64, ticks: u64) -> Self {
        Self {
            pump_watch: Some((holding_pa, ticks.max(1))),
            ..Self::default()
        }
    }

    /// Check `commands`; make them safe if any value is invalid. Returns whether it did.
    /// Watches the supply line's pressure the supply stage published in `signals`.
    pub fn check(&mut self, signals: &mut Signals, commands: &mut Commands) -> bool {
        if let Some((holding, limit)) = self.pump_watch {
            let fed = commands.supply_source_open || commands.supply_inlet_duty > 0.0;
            let p = signals.line_pressure_pa;
            self.starved_ticks = if fed && p.is_finite() && p < holding {
                self.starved_ticks + 1
            } else {
                0
            };
            signals.supply_lost = self.starved_ticks >= limit;
        }
        if commands.is_valid() {
            return false;
        }
        commands.make_safe();
        self.faults += 1;
        true
    }

    /// Ticks made safe so far.
    pub fn faults(&self) -> u64 {
        self.faults
    }
}
