//! Digital Clay cell- and surface-level algorithms, and the vocabulary every layer shares.
//!
//! This crate holds no I/O, no threads and no allocation inside a tick. It defines
//! * [`params`]: the device file (physical model, sensor model, loop settings) with its
//!   validation, shared by the twin, the runtime and the design tools;
//! * [`io`]: what a controller reads ([`io::Sensors`]) and writes ([`io::Commands`]);
//! * [`control`]: the controller interface and the controllers themselves.
//!
//! Units are SI throughout: metres, seconds, pascals, newtons, and duty as a signed fraction.

pub mod control;
pub mod io;
pub mod params;

pub use io::{Commands, PinCoord, Sensors};
pub use params::{DeviceFile, ParamError};
