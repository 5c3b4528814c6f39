//! Digital Clay cell- and surface-level algorithms, and the vocabulary every layer shares.
//!
//! This crate holds no I/O, no threads and no allocation inside a tick. It defines
//! * [`params`]: the device file (physical model, sensor model, loop settings) with its
//!   validation, shared by the twin, the runtime and the design tools;
//! * [`io`]: what a controller reads ([`io::Sensors`]) and writes ([`io::Commands`]);
//! * [`estimators`]: velocity estimators from displacement samples;
//! * [`observers`]: force observers (PIO, DOB);
//! * [`surface`]: the surface level (matrix-drive refresh);
//! * [`control`]: the controller interface and the controllers themselves.
//!
//! Units are SI throughout: metres, seconds, pascals, newtons, and duty as a signed fraction.

// Struct-of-arrays loops index several per-pin arrays with one pin index; iterator chains over
// four or five zipped arrays read worse.
#![allow(clippy::needless_range_loop)]

pub mod control;
pub mod estimators;
pub mod io;
pub mod observers;
pub mod params;
pub mod surface;

pub use io::{Commands, PinCoord, Sensors};
pub use params::{DeviceFile, ParamError};
