//! The device layer: the [`Device`] trait the loop talks to, one file per backend.
//!
//! **Lifecycle.** [`Device::start`] before the first tick (open the link, arm), then every
//! tick [`Device::read`] → control → [`Device::write`] → [`Device::advance`], and
//! [`Device::stop`] at the end (safe state, disarm, close). Each step can fail with a
//! [`DeviceError`]. The runtime's policy for a failed read or write (see
//! `crate::runtime::FaultPolicy`): count a device fault, skip the control update, send the safe
//! state (every column sealed, every valve closed), try again on the next tick, and stop the
//! loop after a set number of failed ticks in a row.
//!
//! Operations only a simulation has (environments, the true state, putting pins at rest) are
//! behind [`Simulated`], reached with [`Device::as_simulated`]: hardware returns `None`.
//!
//! Backends: [`sim::SimDevice`] (the physics twin) and [`serial::SerialDevice`] (a device on a
//! serial port, in the `clay-link` protocol; `crate::emulator` runs the twin behind it).

pub mod counts;
pub mod serial;
pub mod sim;

use clay_core::{Commands, PinCoord, Sensors};
use clay_twin::{Environment, Truth, Twin};

pub use serial::{LinkHealth, SerialDevice};
pub use sim::{EnvironmentSender, SimDevice, MAX_CATCH_UP_TICKS};

/// Why a device operation failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    /// The link to the device is down or broke (the message says how).
    #[error("link to the device lost: {0}")]
    Link(String),
    /// The device did not answer in time.
    #[error("the device did not answer within {0} s")]
    Timeout(f64),
    /// The device answered with something this host cannot use (bad frame, wrong version).
    #[error("the device sent something unusable: {0}")]
    Protocol(String),
    /// The device reported a fault of its own (watchdog, sensor, pump).
    #[error("the device reported a fault: {0}")]
    Fault(String),
    /// The operation needs a started device.
    #[error("the device is not started")]
    NotStarted,
}

/// A device: pins that can be read and commanded once per tick.
///
/// Implementations must not allocate or block in `read`, `write` or `advance`.
pub trait Device: Send {
    /// Number of row valves.
    fn rows(&self) -> usize;
    /// Number of column valves.
    fn cols(&self) -> usize;
    /// Get ready for ticks: open the link, arm. Called once before the first tick.
    fn start(&mut self) -> Result<(), DeviceError>;
    /// Stop: put the device in its safe state, disarm, close the link.
    fn stop(&mut self) -> Result<(), DeviceError>;
    /// Sample the sensors into `out` (sized by [`Sensors::new`] for `rows * cols` pins).
    fn read(&mut self, out: &mut Sensors) -> Result<(), DeviceError>;
    /// Apply the commands to the valves.
    fn write(&mut self, commands: &Commands) -> Result<(), DeviceError>;
    /// Let one period pass under the last commands. A simulated device integrates its physics
    /// over it; hardware does nothing (time passes by itself and the loop's clock waits).
    fn advance(&mut self, period_s: f64);
    /// Whether `read` waits for the device's own tick (hardware streaming at its rate): the
    /// wall-clock loop then runs a tick per sample instead of sleeping to its own deadlines.
    fn paces_itself(&self) -> bool {
        false
    }
    /// The simulation behind this device, if it is one.
    fn as_simulated(&self) -> Option<&dyn Simulated> {
        None
    }
    /// The simulation behind this device, mutably, if it is one.
    fn as_simulated_mut(&mut self) -> Option<&mut dyn Simulated> {
        None
    }
}

/// What only a simulated device can do.
pub trait Simulated: Send {
    /// The true state of every pin (only the recorder looks at it: controllers never do).
    fn truth(&self) -> &Truth;
    /// The twin.
    fn twin(&self) -> &Twin;
    /// The twin, mutably (between runs).
    fn twin_mut(&mut self) -> &mut Twin;
    /// A handle that changes environments from any thread, also while the loop runs.
    fn environment_sender(&self) -> EnvironmentSender;
    /// Install an environment on pin `coord` now (between runs).
    fn set_environment(&mut self, coord: PinCoord, env: Environment) -> Result<(), String>;
}
