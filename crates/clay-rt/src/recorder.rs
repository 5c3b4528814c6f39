//! Columnar recording of ticks into buffers reserved before the run, so that recording never
//! allocates inside a tick. When the reserved space is full, further ticks are counted as
//! dropped rather than grown into.

use crate::telemetry::TickStats;
use clay_core::stage::{Channel, Signals};
use clay_core::{Commands, Sensors};
use clay_twin::Truth;

/// Per-tick columns, in this order.
pub const TICK_COLUMNS: [&str; 15] = [
    "time_s",
    "line_pressure_pa",
    "period_s",
    "read_s",
    "update_s",
    "write_s",
    "skipped",
    "fault",
    "true_line_pressure_pa",
    "supply_target_pa",
    "supply_inlet_duty",
    "supply_outlet_duty",
    "supply_source_open",
    "supply_lost",
    "true_vent_valve_pressure_pa",
];
/// Per-pin columns (one value per pin per tick), in this order. The true states are NaN on
/// hardware.
pub const PIN_COLUMNS: [&str; 7] = [
    "sensor_height_m",
    "true_height_m",
    "velocity_m_per_s",
    "p1_pa",
    "p2_pa",
    "contact_force_n",
    "spool_opening",
];
/// Per-row columns (one value per row valve per tick).
pub const ROW_COLUMNS: [&str; 1] = ["row_duty"];

/// The recorded ticks.
#[derive(Debug, Clone)]
pub struct Recorder {
    pins: usize,
    rows: usize,
    capacity: usize,
    len: usize,
    dropped: u64,
    tick: [Vec<f64>; TICK_COLUMNS.len()],
    pin: [Vec<f64>; PIN_COLUMNS.len()],
    row: [Vec<f64>; ROW_COLUMNS.len()],
    /// Per-pin signals of the controller (estimates, targets), by name.
    channels: Vec<(String, Vec<f64>)>,
}

impl Recorder {
    /// An empty recorder for `pins` pins and `rows` row valves.
    pub fn new(pins: usize, rows: usize) -> Self {
        Self {
            pins,
            rows,
            capacity: 0,
            len: 0,
            dropped: 0,
            tick: Default::default(),
            pin: Default::default(),
            row: Default::default(),
            channels: Vec::new(),
        }
    }

    /// An empty recorder for `pins` pins, `rows` row valves and the named pipeline channels,
    /// with room for `ticks` ticks (allocates now, so that recording into it never does).
    pub fn with_layout(pins: usize, rows: usize, channels: impl IntoIterator<Item = String>, ticks: usize) -> Self {
        let mut recorder = Self::new(pins, rows);
        recorder.set_channels(channels);
        recorder.reserve(ticks);
        recorder
    }

    /// Record these pipeline channels from now on (clears the recording).
    pub fn set_channels(&mut self, names: impl IntoIterator<Item = String>) {
        self.channels = names.into_iter().map(|n| (n, Vec::new())).collect();
        self.clear();
        let ticks = self.capacity;
        self.capacity = 0;
        self.reserve(ticks);
    }

    /// Names of the pipeline channels being recorded.
    pub fn channel_names(&self) -> impl Iterator<Item = &str> {
        self.channels.iter().map(|(n, _)| n.as_str())
    }

    /// A pipeline channel by name, row-major `[tick][pin]`.
    pub fn channel(&self, name: &str) -> Option<&[f64]> {
        self.channels.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_slice())
    }

    /// Make room for `ticks` more ticks (allocates; call between runs).
    pub fn reserve(&mut self, ticks: usize) {
        let total = self.len + ticks;
        for c in &mut self.tick {
            c.reserve_exact(total.saturating_sub(c.len()));
        }
        for c in &mut self.pin {
            c.reserve_exact((total * self.pins).saturating_sub(c.len()));
        }
        for c in &mut self.row {
            c.reserve_exact((total * self.rows).saturating_sub(c.len()));
        }
        for (_, c) in &mut self.channels {
            c.reserve_exact((total * self.pins).saturating_sub(c.len()));
        }
        self.capacity = self.capacity.max(total);
    }

    /// Forget every recorded tick (keeps the reserved space).
    pub fn clear(&mut self) {
        self.tick
            .iter_mut()
            .chain(self.pin.iter_mut())
            .chain(self.row.iter_mut())
            .for_each(Vec::clear);
        self.channels.iter_mut().for_each(|(_, c)| c.clear());
        self.len = 0;
        self.dropped = 0;
    }

    /// Ticks that fit in the reserved space.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Number of recorded ticks.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is recorded.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Ticks that found no reserved space and were not recorded.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Number of pins per tick.
    pub fn pins(&self) -> usize {
        self.pins
    }

    /// Number of rows per tick.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Append one tick: the sensors and commands of the tick, the signals the pipeline
    /// published, and the true state after it. Never allocates.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &mut self,
        sensors: &Sensors,
        commands: &Commands,
        truth: Option<&Truth>,
        channels: &[Channel],
        signals: &Signals,
        stats: &TickStats,
        fault: bool,
    ) {
        if self.len >= self.capacity {
            self.dropped += 1;
            return;
        }
        let values = [
            sensors.time_s,
            sensors.line_pressure_pa,
            stats.period_s,
            stats.read_s,
            stats.update_s,
            stats.write_s,
            f64::from(stats.skipped),
            if fault { 1.0 } else { 0.0 },
            truth.map_or(f64::NAN, |t| t.line_pressure_pa),
            signals.supply_target_pa,
            commands.supply_inlet_duty,
            commands.supply_outlet_duty,
            if commands.supply_source_open { 1.0 } else { 0.0 },
            if signals.supply_lost { 1.0 } else { 0.0 },
            truth.map_or(f64::NAN, |t| t.vent_valve_pressure_pa),
        ];
        for (c, v) in self.tick.iter_mut().zip(values) {
            c.push(v);
        }
        self.pin[0].extend_from_slice(&sensors.heights_m);
        let [_, h, v, p1, p2, f, x] = &mut self.pin;
        match truth {
            Some(t) => {
                h.extend_from_slice(&t.height_m);
                v.extend_from_slice(&t.velocity_m_per_s);
                p1.extend_from_slice(&t.p1_pa);
                p2.extend_from_slice(&t.p2_pa);
                f.extend_from_slice(&t.contact_force_n);
                x.extend_from_slice(&t.spool_opening);
            }
            None => {
                for c in [h, v, p1, p2, f, x] {
                    c.extend(std::iter::repeat_n(f64::NAN, self.pins));
                }
            }
        }
        self.row[0].extend_from_slice(&commands.row_duty);
        for ((_, column), channel) in self.channels.iter_mut().zip(channels) {
            column.extend_from_slice(&channel.values);
        }
        self.len += 1;
    }

    /// A per-tick column by name.
    pub fn tick_column(&self, name: &str) -> Option<&[f64]> {
        TICK_COLUMNS
            .iter()
            .position(|&n| n == name)
            .map(|i| self.tick[i].as_slice())
    }

    /// A per-pin column by name, row-major `[tick][pin]`.
    pub fn pin_column(&self, name: &str) -> Option<&[f64]> {
        PIN_COLUMNS
            .iter()
            .position(|&n| n == name)
            .map(|i| self.pin[i].as_slice())
    }

    /// A per-row column by name, row-major `[tick][row]`.
    pub fn row_column(&self, name: &str) -> Option<&[f64]> {
        ROW_COLUMNS
            .iter()
            .position(|&n| n == name)
            .map(|i| self.row[i].as_slice())
    }
}
