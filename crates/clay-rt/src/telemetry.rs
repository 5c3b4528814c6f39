//! Telemetry that leaves the loop without ever blocking it: a ring of per-tick timing records
//! and a seqlock snapshot of the latest pin state.

use clay_core::stage::{Channel, Signals};
use clay_core::{Commands, Sensors};
use clay_twin::Truth;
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
    /// Time spent in the pipeline (stages and supervisor), s.
    pub update_s: f64,
    /// Time spent writing the commands, s.
    pub write_s: f64,
    /// Time spent advancing the device to the next tick (a twin integrating; nothing for
    /// hardware), s.
    pub advance_s: f64,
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

/// Per-pin signals of the snapshot that come from the device's true state (NaN on hardware),
/// ahead of the pipeline's channels.
pub const TRUTH_SIGNALS: [&str; 2] = ["true_height_m", "contact_force_n"];

/// The latest state of the loop — sensors, commands, the device's true state where known and
/// every pipeline channel — written by the loop and read by anyone, with no lock: a sequence
/// counter tells a reader whether it raced a write (then it retries). This is what a 30–60 Hz
/// consumer (a UI, a network client) reads; it never slows the loop.
#[derive(Debug)]
pub struct Snapshot {
    sequence: AtomicU64,
    time_bits: AtomicU64,
    line_pressure_bits: AtomicU64,
    supply_target_bits: AtomicU64,
    supply_lost: AtomicU64,
    busy: AtomicU64,
    heights: Vec<AtomicU64>,
    duties: Vec<AtomicU64>,
    columns_open: Vec<AtomicU64>,
    signal_names: Vec<String>,
    /// `[signal][pin]`, f64 bits.
    signals: Vec<AtomicU64>,
}

/// A consistent copy of a [`Snapshot`].
#[derive(Debug, Clone, PartialEq)]
pub struct SnapshotData {
    /// Device time, s.
    pub time_s: f64,
    /// Measured supply-line pressure, Pa gauge.
    pub line_pressure_pa: f64,
    /// The supply line's setpoint, Pa gauge (NaN while it is on its regulator).
    pub supply_target_pa: f64,
    /// Whether the supervisor reports the pump lost.
    pub supply_lost: bool,
    /// Whether the pipeline was in the middle of a task (a surface refresh).
    pub busy: bool,
    /// Measured heights, m.
    pub heights_m: Vec<f64>,
    /// Row duties, fraction.
    pub duty: Vec<f64>,
    /// Whether each column's adapters were open.
    pub column_open: Vec<bool>,
    /// Per-pin signals, in the order of [`Snapshot::signal_names`].
    pub signals: Vec<Vec<f64>>,
}

fn atomics(n: usize) -> Vec<AtomicU64> {
    (0..n).map(|_| AtomicU64::new(0)).collect()
}

impl Snapshot {
    /// A zeroed snapshot for `pins` pins, `rows` row valves, `cols` column valves and the
    /// named controller channels (after [`TRUTH_SIGNALS`]).
    pub fn new(pins: usize, rows: usize, cols: usize, channels: impl IntoIterator<Item = String>) -> Self {
        let signal_names: Vec<String> = TRUTH_SIGNALS.iter().map(|s| s.to_string()).chain(channels).collect();
        Self {
            sequence: AtomicU64::new(0),
            time_bits: AtomicU64::new(0),
            line_pressure_bits: AtomicU64::new(0),
            supply_target_bits: AtomicU64::new(f64::NAN.to_bits()),
            supply_lost: AtomicU64::new(0),
            busy: AtomicU64::new(0),
            heights: atomics(pins),
            duties: atomics(rows),
            columns_open: atomics(cols),
            signals: atomics(signal_names.len() * pins),
            signal_names,
        }
    }

    /// Names of the per-pin signals, with units: [`TRUTH_SIGNALS`], then the controller's
    /// channels.
    pub fn signal_names(&self) -> &[String] {
        &self.signal_names
    }

    /// Publish (single writer: the loop thread). Wait-free and allocation-free. Channels
    /// beyond the names given at construction are ignored.
    pub fn write(
        &self,
        sensors: &Sensors,
        commands: &Commands,
        busy: bool,
        truth: Option<&Truth>,
        channels: &[Channel],
        signals: &Signals,
    ) {
        let store = |slots: &[AtomicU64], values: &[f64]| {
            for (slot, v) in slots.iter().zip(values) {
                slot.store(v.to_bits(), Ordering::Release);
            }
        };
        let pins = self.heights.len();
        self.sequence.fetch_add(1, Ordering::AcqRel);
        self.time_bits.store(sensors.time_s.to_bits(), Ordering::Release);
        self.line_pressure_bits
            .store(sensors.line_pressure_pa.to_bits(), Ordering::Release);
        self.busy.store(busy as u64, Ordering::Release);
        self.supply_target_bits
            .store(signals.supply_target_pa.to_bits(), Ordering::Release);
        self.supply_lost.store(signals.supply_lost as u64, Ordering::Release);
        store(&self.heights, &sensors.heights_m);
        store(&self.duties, &commands.row_duty);
        for (slot, &open) in self.columns_open.iter().zip(&commands.column_open) {
            slot.store(open as u64, Ordering::Release);
        }
        let mut blocks = self.signals.chunks_exact(pins.max(1));
        match truth {
            Some(t) => {
                for values in [&t.height_m, &t.contact_force_n] {
                    if let Some(block) = blocks.next() {
                        store(block, values);
                    }
                }
            }
            None => {
                for block in blocks.by_ref().take(TRUTH_SIGNALS.len()) {
                    block
                        .iter()
                        .for_each(|s| s.store(f64::NAN.to_bits(), Ordering::Release));
                }
            }
        }
        for (block, channel) in blocks.zip(channels) {
            store(block, &channel.values);
        }
        self.sequence.fetch_add(1, Ordering::AcqRel);
    }

    /// Read a consistent copy (retries while a write is in progress).
    pub fn read(&self) -> SnapshotData {
        let load = |slots: &[AtomicU64]| -> Vec<f64> {
            slots
                .iter()
                .map(|a| f64::from_bits(a.load(Ordering::Acquire)))
                .collect()
        };
        let pins = self.heights.len().max(1);
        loop {
            let before = self.sequence.load(Ordering::Acquire);
            if before % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let data = SnapshotData {
                time_s: f64::from_bits(self.time_bits.load(Ordering::Acquire)),
                line_pressure_pa: f64::from_bits(self.line_pressure_bits.load(Ordering::Acquire)),
                supply_target_pa: f64::from_bits(self.supply_target_bits.load(Ordering::Acquire)),
                supply_lost: self.supply_lost.load(Ordering::Acquire) != 0,
                busy: self.busy.load(Ordering::Acquire) != 0,
                heights_m: load(&self.heights),
                duty: load(&self.duties),
                column_open: self
                    .columns_open
                    .iter()
                    .map(|a| a.load(Ordering::Acquire) != 0)
                    .collect(),
                signals: self.signals.chunks_exact(pins).map(load).collect(),
            };
            if self.sequence.load(Ordering::Acquire) == before {
                return data;
            }
        }
    }
}
