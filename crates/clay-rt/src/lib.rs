//! The Digital Clay runtime: the [`Device`] trait and its backends, the real-time loop with
//! virtual-time and wall-clock pacing, the command queue in, telemetry and recordings out.

pub mod device;
pub mod emulator;
pub mod realtime;
pub mod recorder;
pub mod runtime;
pub mod telemetry;

pub use device::{Device, DeviceError, SimDevice, Simulated};
pub use recorder::{RecordLayout, Recorder};
pub use runtime::{
    CommandSender, Counters, FaultPolicy, JitterReport, RealtimeThread, RecorderExchange, Runtime, TickProfile,
};
pub use telemetry::{Snapshot, SnapshotData, StatsRing, TickStats};
