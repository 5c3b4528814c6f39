//! Digital Clay's control stack (cell and surface levels), its pin physics, and the vocabulary
//! every layer shares. No I/O, no allocation inside a tick, and no threads but the fork–join
//! workers a large array's stages split their pins over.
//!
//! * [`params`]: the device file (physical model, sensor model, loop settings, control
//!   defaults and limits) with its validation, shared by the twin, the runtime and the tools;
//! * [`io`]: what a device reads ([`io::Sensors`]) and is sent ([`io::Commands`]);
//! * [`physics`]: one pin's model, integrated by the twin and reduced by the EKF;
//! * [`stage`]: the stage trait, the typed signals, the recorded channels, rejections (a leaf);
//! * [`cell`]: the cell level — estimators, observers, per-pin control;
//! * [`surface`]: the surface level — refresh planner and hot-area processor;
//! * [`supply`]: the supply level — the supply line's pressure control;
//! * [`supervisor`]: the last check of every tick;
//! * [`pipeline`]: the ordered stages of one tick and the commands routed to them;
//! * [`parallel`]: the fork–join over blocks of rows that a large array's stages run on.
//!
//! Units are SI throughout: metres, seconds, pascals, newtons, and duty as a signed fraction.
//! `docs/architecture.md` in the repository describes how the pieces fit.

// Struct-of-arrays loops index several per-pin arrays with one pin index; iterator chains over
// four or five zipped arrays read worse.
#![allow(clippy::needless_range_loop)]

pub mod cell;
pub mod haptic;
pub mod io;
pub mod parallel;
pub mod params;
pub mod physics;
pub mod pipeline;
pub mod stage;
pub mod supervisor;
pub mod supply;
pub mod surface;

pub use io::{Commands, PinCoord, Sensors};
pub use params::{DeviceFile, ParamError};
pub use pipeline::{Command, Pipeline};
