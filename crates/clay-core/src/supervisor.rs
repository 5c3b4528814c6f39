//! The safety supervisor, the last step of every tick: commands that are not finite or out of
//! range never reach the device. The tick's commands are replaced by the safe state (every
//! valve closed, every column sealed) and a fault is counted; the loop goes on.

use crate::io::Commands;

/// Checks each tick's commands and counts the ticks it made safe.
#[derive(Debug, Clone, Default)]
pub struct Supervisor {
    faults: u64,
}

impl Supervisor {
    /// Check `commands`; make them safe if any value is invalid. Returns whether it did.
    pub fn check(&mut self, commands: &mut Commands) -> bool {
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
