//! The device interface the loop talks to, and the simulated device over the twin.

use clay_core::{Commands, Sensors};
use clay_twin::{Truth, Twin};

/// A device: something with pins that can be read and commanded once per tick.
///
/// Implementations must not allocate or block in `read`, `write` or `advance`.
pub trait Device: Send {
    /// Number of row valves.
    fn rows(&self) -> usize;
    /// Number of column valves.
    fn cols(&self) -> usize;
    /// Sample the sensors into `out` (sized by [`Sensors::new`] for `rows * cols` pins).
    fn read(&mut self, out: &mut Sensors);
    /// Apply the commands to the valves.
    fn write(&mut self, commands: &Commands);
    /// Let one period pass under the last commands. A simulated device integrates its physics
    /// over it; hardware does nothing (time passes by itself and the loop's clock waits).
    fn advance(&mut self, period_s: f64);
    /// The true state, where the device knows it (a simulation); `None` for hardware.
    /// Only the recorder looks at it: controllers never do.
    fn truth(&self) -> Option<&Truth> {
        None
    }
}

/// A [`Device`] backed by the physics twin.
#[derive(Debug, Clone)]
pub struct SimDevice {
    twin: Twin,
    commands: Commands,
}

impl SimDevice {
    /// Wrap a twin. Its valves start closed and its columns open.
    pub fn new(twin: Twin) -> Self {
        let mut commands = Commands::safe(twin.rows(), twin.cols());
        commands.column_open.fill(true);
        Self { twin, commands }
    }

    /// The twin, for setting environments and reading parameters.
    pub fn twin(&self) -> &Twin {
        &self.twin
    }

    /// The twin, mutably.
    pub fn twin_mut(&mut self) -> &mut Twin {
        &mut self.twin
    }
}

impl Device for SimDevice {
    fn rows(&self) -> usize {
        self.twin.rows()
    }

    fn cols(&self) -> usize {
        self.twin.cols()
    }

    fn read(&mut self, out: &mut Sensors) {
        self.twin.sense(out);
    }

    fn write(&mut self, commands: &Commands) {
        self.commands.copy_from(commands);
    }

    fn advance(&mut self, period_s: f64) {
        // The twin steps in whole ticks of its own period; a longer span (skipped ticks of the
        // wall-clock loop) is covered by as many ticks as fit.
        let tick = self.twin.tick_period();
        let n = (period_s / tick).round().max(1.0) as u64;
        for _ in 0..n {
            self.twin.step(&self.commands);
        }
    }

    fn truth(&self) -> Option<&Truth> {
        Some(self.twin.truth())
    }
}
