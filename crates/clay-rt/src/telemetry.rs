//! Telemetry that leaves the loop without ever blocking it: a ring of per-tick timing records
//! and a seqlock snapshot of the latest pin state.

use crossbeam_queue::ArrayQueue;
use std::sync::atomic::{AtomicU64, Ordering};

/// Timing of one tick, s. In virtual time the durations are not measured and stay 0, so
/// that recordings of the same seed are bit-identical.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TickStats {
    /// Tick number since the loop was created.
    pub tick: u64,
    /// Device time at the start of the tick, s.
    pub time_s: f64,
    /// Wall time since the previous tick started, s.
    pub period_s: f64,
    /// Time spent reading the sensors, s.
    pub read_s: f64,
    /// Time spent in the controller and supervisor, s.
    pub update_s: f64,
    /// Time spent writing the commands, s.
    pub write_s: f64,
    /// Periods skipped after this tick because it ended more than one period late.
    pub skipped: u32,
}

/// Bounded ring of [`TickStats`]: the loop overwrites the oldest entry when readers lag.
#[derive(Debug)]
pub struct StatsRing {
    queue: ArrayQueue<TickStats>,
}

impl StatsRing {
    /// A ring that keeps the last `capacity` ticks.
    pub fn new(capacity: usize) -> Self {
        Self {
            queue: ArrayQueue::new(capacity.max(1)),
        }
    }

    /// Publish one record (lock-free; drops the oldest if full).
    pub fn publish(&self, stats: TickStats) {
        self.queue.force_push(stats);
    }

    /// Take every record published since the last drain, oldest first.
    pub fn drain(&self) -> Vec<TickStats> {
        std::iter::from_fn(|| self.queue.pop()).collect()
    }
}

/// Latest pin heights and duties, written by the loop and read by anyone, with no lock: a
/// sequence counter tells a reader whether it raced a write (then it retries).
#[derive(Debug)]
pub struct Snapshot {
    sequence: AtomicU64,
    time_bits: AtomicU64,
    heights: Vec<AtomicU64>,
    duties: Vec<AtomicU64>,
}

/// A consistent copy of a [`Snapshot`].
#[derive(Debug, Clone, PartialEq)]
pub struct SnapshotData {
    /// Device time, s.
    pub time_s: f64,
    /// Measured heights, m.
    pub heights_m: Vec<f64>,
    /// Row duties, fraction.
    pub duty: Vec<f64>,
}

impl Snapshot {
    /// A zeroed snapshot for `pins` pins and `rows` row valves.
    pub fn new(pins: usize, rows: usize) -> Self {
        Self {
            sequence: AtomicU64::new(0),
            time_bits: AtomicU64::new(0),
            heights: (0..pins).map(|_| AtomicU64::new(0)).collect(),
            duties: (0..rows).map(|_| AtomicU64::new(0)).collect(),
        }
    }

    /// Publish (single writer: the loop thread). Wait-free.
    pub fn write(&self, time_s: f64, heights: &[f64], duties: &[f64]) {
        self.sequence.fetch_add(1, Ordering::AcqRel);
        self.time_bits.store(time_s.to_bits(), Ordering::Release);
        for (slot, h) in self.heights.iter().zip(heights) {
            slot.store(h.to_bits(), Ordering::Release);
        }
        for (slot, d) in self.duties.iter().zip(duties) {
            slot.store(d.to_bits(), Ordering::Release);
        }
        self.sequence.fetch_add(1, Ordering::AcqRel);
    }

    /// Read a consistent copy (retries while a write is in progress).
    pub fn read(&self) -> SnapshotData {
        loop {
            let before = self.sequence.load(Ordering::Acquire);
            if before % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let data = SnapshotData {
                time_s: f64::from_bits(self.time_bits.load(Ordering::Acquire)),
                heights_m: self
                    .heights
                    .iter()
                    .map(|a| f64::from_bits(a.load(Ordering::Acquire)))
                    .collect(),
                duty: self
                    .duties
                    .iter()
                    .map(|a| f64::from_bits(a.load(Ordering::Acquire)))
                    .collect(),
            };
            if self.sequence.load(Ordering::Acquire) == before {
                return data;
            }
        }
    }
}
