//! Columnar recording of ticks into buffers reserved before the run, so that recording never
//! allocates inside a tick. When the reserved space is full, further ticks are counted as
//! dropped rather than grown into. A [`RecordLayout`] chooses what is kept: which pipeline
//! channels, one tick in how many, and — for runs in virtual time — a window of the latest
//! ticks beyond which the oldest are forgotten, so that memory stays bounded however long a
//! run lasts.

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

/// What a recorder keeps: the pipeline channels it records, one tick in how many, and how many
/// recorded ticks a virtual-time run keeps at most.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordLayout {
    /// Every pipeline channel, in the pipeline's order, and whether it is recorded.
    channels: Vec<(String, bool)>,
    /// Record one tick in `every` (1: every tick).
    every: u32,
    /// The most recorded ticks a virtual-time run keeps (the oldest are forgotten beyond it);
    /// `None` keeps every tick.
    window: Option<usize>,
}

impl RecordLayout {
    /// Every channel of `names` recorded, every tick, no window.
    pub fn all(names: impl IntoIterator<Item = String>) -> Self {
        Self {
            channels: names.into_iter().map(|n| (n, true)).collect(),
            every: 1,
            window: None,
        }
    }

    /// Record only the channels named in `names` (every channel if `None`). Errors naming the
    /// unknown ones and the channels there are.
    pub fn select(&mut self, names: Option<&[String]>) -> Result<(), String> {
        if let Some(names) = names {
            let unknown: Vec<&str> = names
                .iter()
                .filter(|n| !self.channels.iter().any(|(c, _)| c == *n))
                .map(String::as_str)
                .collect();
            if !unknown.is_empty() {
                let known: Vec<&str> = self.channels.iter().map(|(c, _)| c.as_str()).collect();
                return Err(format!(
                    "unknown channels {}; the pipeline's channels are {}",
                    unknown.join(", "),
                    known.join(", ")
                ));
            }
        }
        for (name, on) in &mut self.channels {
            *on = names.is_none_or(|names| names.contains(name));
        }
        Ok(())
    }

    /// Record one tick in `every` (at least 1).
    pub fn set_every(&mut self, every: u32) {
        self.every = every.max(1);
    }

    /// Keep at most `window` recorded ticks in virtual-time runs (`None`: keep all).
    pub fn set_window(&mut self, window: Option<usize>) {
        self.window = window.map(|w| w.max(1));
    }

    /// One tick in how many is recorded.
    pub fn every(&self) -> u32 {
        self.every
    }

    /// The most recorded ticks a virtual-time run keeps.
    pub fn window(&self) -> Option<usize> {
        self.window
    }

    /// Names of the recorded channels.
    pub fn recorded(&self) -> impl Iterator<Item = &str> {
        self.channels.iter().filter(|(_, on)| *on).map(|(n, _)| n.as_str())
    }

    /// Memory one recorded tick takes for `pins` pins and `rows` row valves, bytes.
    pub fn bytes_per_tick(&self, pins: usize, rows: usize) -> usize {
        let per_pin = PIN_COLUMNS.len() + self.recorded().count();
        std::mem::size_of::<f64>() * (TICK_COLUMNS.len() + per_pin * pins + ROW_COLUMNS.len() * rows)
    }
}

/// The recorded ticks.
#[derive(Debug, Clone)]
pub struct Recorder {
    pins: usize,
    rows: usize,
    layout: RecordLayout,
    capacity: usize,
    len: usize,
    dropped: u64,
    /// Recorded ticks forgotten to keep the window.
    forgotten: u64,
    /// Ticks since the last one recorded (for `every`).
    phase: u32,
    tick: [Vec<f64>; TICK_COLUMNS.len()],
    pin: [Vec<f64>; PIN_COLUMNS.len()],
    row: [Vec<f64>; ROW_COLUMNS.len()],
    /// Per-pin signals of the controller (estimates, targets), one slot per pipeline channel
    /// in its order: `None` for the channels not recorded.
    channels: Vec<Option<Vec<f64>>>,
}

impl Recorder {
    /// An empty recorder for `pins` pins and `rows` row valves.
    pub fn new(pins: usize, rows: usize) -> Self {
        Self::with_layout(pins, rows, &RecordLayout::all([]), 0)
    }

    /// An empty recorder for `pins` pins, `rows` row valves and `layout`, with room for
    /// `ticks` recorded ticks (allocates now, so that recording into it never does).
    pub fn with_layout(pins: usize, rows: usize, layout: &RecordLayout, ticks: usize) -> Self {
        let mut recorder = Self {
            pins,
            rows,
            layout: layout.clone(),
            capacity: 0,
            len: 0,
            dropped: 0,
            forgotten: 0,
            phase: 0,
            tick: Default::default(),
            pin: Default::default(),
            row: Default::default(),
            channels: layout.channels.iter().map(|(_, on)| on.then(Vec::new)).collect(),
        };
        recorder.reserve(ticks);
        recorder
    }

    /// What this recorder keeps.
    pub fn layout(&self) -> &RecordLayout {
        &self.layout
    }

    /// Names of the pipeline channels being recorded.
    pub fn channel_names(&self) -> impl Iterator<Item = &str> {
        self.layout.recorded()
    }

    /// A recorded pipeline channel by name, row-major `[tick][pin]`.
    pub fn channel(&self, name: &str) -> Option<&[f64]> {
        self.layout
            .channels
            .iter()
            .zip(&self.channels)
            .find(|((n, _), _)| n == name)
            .and_then(|(_, c)| c.as_deref())
    }

    /// Make room for `ticks` more recorded ticks (allocates; call between runs). With a window,
    /// never beyond it.
    pub fn reserve(&mut self, ticks: usize) {
        let mut total = self.len + ticks;
        if let Some(window) = self.layout.window {
            total = total.min(window);
        }
        let pins = self.pins;
        let rows = self.rows;
        let grow = |c: &mut Vec<f64>, per_tick: usize| c.reserve_exact((total * per_tick).saturating_sub(c.len()));
        self.tick.iter_mut().for_each(|c| grow(c, 1));
        self.pin.iter_mut().for_each(|c| grow(c, pins));
        self.row.iter_mut().for_each(|c| grow(c, rows));
        self.channels.iter_mut().flatten().for_each(|c| grow(c, pins));
        self.capacity = self.capacity.max(total);
    }

    /// Between ticks of a virtual-time run: make room for the next `ticks` ticks run and
    /// return how many of them to run before asking again. Without a window this reserves
    /// them all; with one, it forgets the oldest recorded ticks (a quarter of the window at a
    /// time, so the copying stays a few times the recorded bytes) to keep the newest.
    pub fn make_room(&mut self, ticks: u64) -> u64 {
        let every = u64::from(self.layout.every);
        let Some(window) = self.layout.window else {
            self.reserve(ticks.div_ceil(every) as usize);
            return ticks;
        };
        let step = window.div_ceil(4);
        let run = ticks.min(step as u64 * every);
        let needed = (run.div_ceil(every) as usize).min(window);
        if self.len + needed > window {
            self.forget_oldest((self.len + needed - window).max(step.min(self.len)));
        }
        self.reserve(needed);
        run
    }

    /// Forget the `ticks` oldest recorded ticks (keeps the reserved space).
    fn forget_oldest(&mut self, ticks: usize) {
        let ticks = ticks.min(self.len);
        let (pins, rows) = (self.pins, self.rows);
        self.tick.iter_mut().for_each(|c| drop(c.drain(..ticks)));
        self.pin.iter_mut().for_each(|c| drop(c.drain(..ticks * pins)));
        self.row.iter_mut().for_each(|c| drop(c.drain(..ticks * rows)));
        self.channels
            .iter_mut()
            .flatten()
            .for_each(|c| drop(c.drain(..ticks * pins)));
        self.len -= ticks;
        self.forgotten += ticks as u64;
    }

    /// Forget every recorded tick (keeps the reserved space).
    pub fn clear(&mut self) {
        self.tick
            .iter_mut()
            .chain(self.pin.iter_mut())
            .chain(self.row.iter_mut())
            .chain(self.channels.iter_mut().flatten())
            .for_each(Vec::clear);
        self.len = 0;
        self.dropped = 0;
        self.forgotten = 0;
        self.phase = 0;
    }

    /// Recorded ticks that fit in the reserved space.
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

    /// Ticks due to be recorded that found no reserved space and were not.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Recorded ticks forgotten to keep within the window.
    pub fn forgotten(&self) -> u64 {
        self.forgotten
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
        let due = self.phase == 0;
        self.phase = (self.phase + 1) % self.layout.every;
        if !due {
            return;
        }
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
        for (column, channel) in self.channels.iter_mut().zip(channels) {
            if let Some(column) = column {
                column.extend_from_slice(&channel.values);
            }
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
