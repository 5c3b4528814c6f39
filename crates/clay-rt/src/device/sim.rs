//! The simulated device: the physics twin behind the [`Device`] trait.

use super::{Device, DeviceError, Simulated};
use clay_core::{Commands, PinCoord, Sensors};
use clay_twin::{Environment, Truth, Twin, TwinError};
use crossbeam_queue::ArrayQueue;
use std::sync::Arc;

/// How many environment changes can wait for the loop at once.
const ENVIRONMENT_QUEUE_CAPACITY: usize = 1024;

/// Environment changes for a running [`SimDevice`]: checked on the caller's thread, installed
/// by the loop at the start of its next `advance`, and the replaced environments handed back
/// so that their memory is freed here, never inside a tick.
#[derive(Debug, Clone)]
pub struct EnvironmentSender {
    incoming: Arc<ArrayQueue<(usize, Environment)>>,
    retired: Arc<ArrayQueue<Environment>>,
    checker: Arc<Twin>,
}

impl EnvironmentSender {
    /// Check `env` for pin `coord` and queue it for the loop. Errors name what was wrong; a
    /// full queue (the loop is not running) is an error too.
    pub fn send(&self, coord: PinCoord, env: Environment) -> Result<(), String> {
        // Free what the loop has replaced since the last call.
        while self.retired.pop().is_some() {}
        self.checker
            .check_environment(coord, &env)
            .map_err(|e: TwinError| e.to_string())?;
        let index = coord.y * self.checker.cols() + coord.x;
        self.incoming
            .push((index, env))
            .map_err(|_| "too many environment changes are waiting; the loop is not running".to_string())
    }
}

/// A [`Device`] backed by the physics twin.
#[derive(Debug)]
pub struct SimDevice {
    twin: Twin,
    commands: Commands,
    environments: EnvironmentSender,
}

impl SimDevice {
    /// Wrap a twin. Its valves start closed and its columns open.
    pub fn new(twin: Twin) -> Self {
        let mut commands = Commands::safe(twin.rows(), twin.cols());
        commands.column_open.fill(true);
        Self::with_commands(twin, commands)
    }

    fn with_commands(twin: Twin, commands: Commands) -> Self {
        let environments = EnvironmentSender {
            incoming: Arc::new(ArrayQueue::new(ENVIRONMENT_QUEUE_CAPACITY)),
            retired: Arc::new(ArrayQueue::new(ENVIRONMENT_QUEUE_CAPACITY)),
            checker: Arc::new(twin.clone()),
        };
        Self {
            twin,
            commands,
            environments,
        }
    }
}

/// A clone has its own environment queue (changes sent to one do not reach the other).
impl Clone for SimDevice {
    fn clone(&self) -> Self {
        Self::with_commands(self.twin.clone(), self.commands.clone())
    }
}

impl Device for SimDevice {
    fn rows(&self) -> usize {
        self.twin.rows()
    }

    fn cols(&self) -> usize {
        self.twin.cols()
    }

    /// The twin needs no preparation.
    fn start(&mut self) -> Result<(), DeviceError> {
        Ok(())
    }

    /// The twin keeps its state; the loop's last commands were already sent.
    fn stop(&mut self) -> Result<(), DeviceError> {
        Ok(())
    }

    fn read(&mut self, out: &mut Sensors) -> Result<(), DeviceError> {
        self.twin.sense(out);
        Ok(())
    }

    fn write(&mut self, commands: &Commands) -> Result<(), DeviceError> {
        self.commands.copy_from(commands);
        Ok(())
    }

    fn advance(&mut self, period_s: f64) {
        while let Some((index, env)) = self.environments.incoming.pop() {
            let old = self.twin.install_environment(index, env);
            // The retired queue is as large as the incoming one and emptied by every send, so
            // it has room; if not, the old environment is dropped here.
            let _ = self.environments.retired.push(old);
        }
        // The twin steps in whole ticks of its own period; a longer span (skipped ticks of the
        // wall-clock loop) is covered by as many ticks as fit, up to MAX_CATCH_UP_TICKS: a twin
        // slower than real time would otherwise fall further behind with every catch-up (each
        // one makes the next tick later still). Beyond that the twin runs in slow motion, its
        // time behind the wall clock.
        let tick = self.twin.tick_period();
        let n = ((period_s / tick).round().max(1.0) as u64).min(MAX_CATCH_UP_TICKS);
        for _ in 0..n {
            self.twin.step(&self.commands);
        }
    }

    fn as_simulated(&self) -> Option<&dyn Simulated> {
        Some(self)
    }

    fn as_simulated_mut(&mut self) -> Option<&mut dyn Simulated> {
        Some(self)
    }
}

/// The most ticks a simulated device integrates to cover the periods a late wall-clock loop
/// skipped.
pub const MAX_CATCH_UP_TICKS: u64 = 3;

impl Simulated for SimDevice {
    fn truth(&self) -> &Truth {
        self.twin.truth()
    }

    fn twin(&self) -> &Twin {
        &self.twin
    }

    fn twin_mut(&mut self) -> &mut Twin {
        &mut self.twin
    }

    fn environment_sender(&self) -> EnvironmentSender {
        self.environments.clone()
    }

    fn set_environment(&mut self, coord: PinCoord, env: Environment) -> Result<(), String> {
        self.twin.set_environment(coord, env).map_err(|e| e.to_string())
    }
}
