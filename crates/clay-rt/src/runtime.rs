//! The real-time loop: one tick is read → pipeline (stages, supervisor) → write → advance.
//!
//! Two pacings share the same tick:
//! * **virtual time** ([`Runtime::run_virtual`]): ticks run back to back, device time advances
//!   by the period each tick, nothing is measured against the wall clock, and the same seed
//!   gives bit-identical recordings;
//! * **wall clock** ([`Runtime::run_wall_clock`], or [`RealtimeThread`] on a thread of its
//!   own): ticks start on absolute deadlines `start + k·period` (sleep, then spin for the last
//!   200 µs); the period and the read, update and write times are measured every tick.
//!
//! **Overrun policy (wall clock).** A tick that ends after the next deadline is an overrun.
//! The next tick then starts at once if it is less than one period late; if whole periods were
//! missed they are skipped, not run in a burst: deadlines stay on the original grid, the
//! skipped periods are counted, and a simulated device is advanced over the skipped time under
//! the last commands so that device time keeps up with the wall clock.
//!
//! Commands enter through a bounded lock-free queue drained at the start of each tick;
//! telemetry leaves through a lock-free ring ([`StatsRing`]) and a seqlock [`Snapshot`]. A
//! command that is not finite or outside its range puts the device in its safe state (every
//! valve closed, every column sealed) for that tick and counts a fault; the loop goes on.
//!
//! **Device faults** ([`FaultPolicy`]). A failed `read` skips the pipeline for that tick; a
//! failed `read` or `write` counts a device fault and sends the safe state (best effort: the
//! link may be the thing that failed, and a hardware device's own watchdog then makes itself
//! safe). The next tick tries again. After `max_consecutive_failures` failed ticks in a row
//! the loop halts: the run returns with [`Runtime::halted`] saying why.

use crate::device::{Device, DeviceError, Simulated};
use crate::recorder::{RecordLayout, Recorder};
use crate::telemetry::{Snapshot, StatsRing, TickStats};
use clay_core::{Command, Commands, Pipeline, Sensors};
use crossbeam_queue::ArrayQueue;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Capacity of the setpoint queue: a whole 100×100 shape's display targets fit, with room.
pub const QUEUE_CAPACITY: usize = 1 << 15;
/// Width of one bin of the lateness histogram, s.
const JITTER_BIN_S: f64 = 10e-6;
/// Number of bins of the lateness histogram (covers 0 … 20 ms).
const JITTER_BINS: usize = 2000;

/// Counters shared between the loop and its observers.
#[derive(Debug, Default)]
pub struct Counters {
    /// Ticks run.
    pub ticks: AtomicU64,
    /// Ticks whose commands the supervisor replaced by the safe state.
    pub faults: AtomicU64,
    /// Ticks whose device read or write failed.
    pub device_faults: AtomicU64,
    /// Ticks the supervisor reported the pump lost.
    pub supply_lost: AtomicU64,
    /// Commands the pipeline rejected.
    pub rejected: AtomicU64,
    /// Wall-clock ticks that ended after their deadline.
    pub overruns: AtomicU64,
    /// Wall-clock periods skipped.
    pub skipped: AtomicU64,
    /// Valve activity: column valves switched (each opening or sealing counts one) …
    pub column_switches: AtomicU64,
    /// … and row-valve ticks spent driving (a row valve with a non-zero duty for one tick).
    pub row_valve_ticks: AtomicU64,
    /// Maintenance passes the surface started on a displayed shape.
    pub maintenances: AtomicU64,
    /// Hot areas the surface found (ticks on which one began).
    pub hot_areas: AtomicU64,
    /// Pushes the surface ended because they could not go on (the pump lost, or the line not
    /// at the push's pressure in time).
    pub push_failures: AtomicU64,
}

/// Hands recorders to and from a running loop: a caller offers a fresh recorder (with its
/// space reserved, built outside the loop) and whether to record into it; the loop swaps it in
/// at the start of its next tick and hands the old one back. Only boxes move in the tick.
#[derive(Debug)]
pub struct RecorderExchange {
    incoming: ArrayQueue<(Box<Recorder>, bool)>,
    outgoing: ArrayQueue<Box<Recorder>>,
}

impl RecorderExchange {
    fn new() -> Self {
        Self {
            incoming: ArrayQueue::new(1),
            outgoing: ArrayQueue::new(1),
        }
    }

    /// Offer `recorder` to the loop, recording into it if `recording`. Gives it back if a
    /// swap is still pending (take the previous recorder first).
    pub fn offer(&self, recorder: Box<Recorder>, recording: bool) -> Result<(), Box<Recorder>> {
        if !self.outgoing.is_empty() {
            return Err(recorder);
        }
        self.incoming.push((recorder, recording)).map_err(|(r, _)| r)
    }

    /// The recorder the loop swapped out, once it has.
    pub fn take(&self) -> Option<Box<Recorder>> {
        self.outgoing.pop()
    }
}

/// The producer side of the command queue: cheap to clone, usable from any thread.
#[derive(Debug, Clone)]
pub struct CommandSender {
    queue: Arc<ArrayQueue<Command>>,
}

impl CommandSender {
    /// Queue one command; gives it back if the queue is full.
    pub fn send(&self, command: Command) -> Result<(), Command> {
        self.queue.push(command)
    }
}

/// What the loop does when the device fails (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FaultPolicy {
    /// Failed ticks in a row after which the loop halts.
    pub max_consecutive_failures: u32,
}

impl Default for FaultPolicy {
    /// 100 ticks: a tenth of a second at 1 kHz, longer than a USB hiccup and short enough that
    /// a lost device is reported before anyone wonders.
    fn default() -> Self {
        Self {
            max_consecutive_failures: 100,
        }
    }
}

/// Wall-clock timing statistics of a run, s.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JitterReport {
    /// Nominal period.
    pub nominal_period_s: f64,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks that ended after their deadline.
    pub overruns: u64,
    /// Periods skipped by the overrun policy.
    pub skipped: u64,
    /// Mean measured period.
    pub mean_period_s: f64,
    /// Standard deviation of the measured period.
    pub std_period_s: f64,
    /// Largest measured period.
    pub max_period_s: f64,
    /// Median lateness of a tick's start after its deadline.
    pub p50_lateness_s: f64,
    /// 99th percentile of the lateness.
    pub p99_lateness_s: f64,
    /// Largest lateness.
    pub max_lateness_s: f64,
    /// Mean time of read + update + write.
    pub mean_busy_s: f64,
    /// Largest time of read + update + write.
    pub max_busy_s: f64,
}

/// Online accumulation of timing statistics (no allocation per tick).
struct JitterAccumulator {
    nominal: f64,
    n: u64,
    mean: f64,
    m2: f64,
    max_period: f64,
    max_lateness: f64,
    busy_sum: f64,
    max_busy: f64,
    histogram: Vec<u64>,
}

impl JitterAccumulator {
    fn new(nominal: f64) -> Self {
        Self {
            nominal,
            n: 0,
            mean: 0.0,
            m2: 0.0,
            max_period: 0.0,
            max_lateness: 0.0,
            busy_sum: 0.0,
            max_busy: 0.0,
            histogram: vec![0; JITTER_BINS],
        }
    }

    fn add(&mut self, period: Option<f64>, lateness: f64, busy: f64) {
        if let Some(p) = period {
            self.n += 1;
            let delta = p - self.mean;
            self.mean += delta / self.n as f64;
            self.m2 += delta * (p - self.mean);
            self.max_period = self.max_period.max(p);
        }
        let bin = ((lateness / JITTER_BIN_S) as usize).min(JITTER_BINS - 1);
        self.histogram[bin] += 1;
        self.max_lateness = self.max_lateness.max(lateness);
        self.busy_sum += busy;
        self.max_busy = self.max_busy.max(busy);
    }

    fn percentile(&self, q: f64) -> f64 {
        let total: u64 = self.histogram.iter().sum();
        if total == 0 {
            return 0.0;
        }
        let target = (q * total as f64).ceil() as u64;
        let mut seen = 0;
        for (i, count) in self.histogram.iter().enumerate() {
            seen += count;
            if seen >= target {
                return (i as f64 + 1.0) * JITTER_BIN_S;
            }
        }
        JITTER_BINS as f64 * JITTER_BIN_S
    }

    fn report(&self, ticks: u64, overruns: u64, skipped: u64) -> JitterReport {
        JitterReport {
            nominal_period_s: self.nominal,
            ticks,
            overruns,
            skipped,
            mean_period_s: self.mean,
            std_period_s: if self.n > 1 {
                (self.m2 / (self.n - 1) as f64).sqrt()
            } else {
                0.0
            },
            max_period_s: self.max_period,
            p50_lateness_s: self.percentile(0.5),
            p99_lateness_s: self.percentile(0.99),
            max_lateness_s: self.max_lateness,
            mean_busy_s: if ticks > 0 { self.busy_sum / ticks as f64 } else { 0.0 },
            max_busy_s: self.max_busy,
        }
    }
}

/// Pins whose every signal the loop publishes to its snapshot on every tick. A larger array
/// publishes less often (its snapshot holds ~40 values per pin, most of the tick's memory
/// traffic at 100×100), but at least every [`MAX_SNAPSHOT_EVERY`] ticks: 100 Hz at 1 ms, more
/// than a display or a client polls.
pub const SNAPSHOT_PIN_BUDGET: usize = 1024;

/// The longest the snapshot goes unpublished, in ticks.
pub const MAX_SNAPSHOT_EVERY: usize = 10;

/// Where the time of [`Runtime::run_virtual_profiled`] went, s.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TickProfile {
    /// Ticks run.
    pub ticks: u64,
    /// Wall time of the whole run.
    pub total_s: f64,
    /// In the device: reading its sensors, writing its commands, advancing it (the twin).
    pub device_s: f64,
    /// In the pipeline: every stage and the supervisor.
    pub pipeline_s: f64,
    /// The pipeline's time by stage, in tick order, the supervisor last.
    pub stages: Vec<(&'static str, f64)>,
}

/// The loop with its device, pipeline, queue, telemetry and recorder.
pub struct Runtime {
    device: Box<dyn Device>,
    pipeline: Pipeline,
    sensors: Sensors,
    commands: Commands,
    safe: Commands,
    queue: Arc<ArrayQueue<Command>>,
    recorder: Box<Recorder>,
    recording: bool,
    exchange: Arc<RecorderExchange>,
    stats: Arc<StatsRing>,
    snapshot: Arc<Snapshot>,
    /// The snapshot is published every this many ticks (see [`SNAPSHOT_PIN_BUDGET`]) and at
    /// the end of every run.
    snapshot_every: u64,
    counters: Arc<Counters>,
    period: f64,
    tick_index: u64,
    policy: FaultPolicy,
    started: bool,
    consecutive_failures: u32,
    halted: Option<DeviceError>,
    /// The column valves' states as last written, for the valve-activity counters.
    last_column_open: Vec<bool>,
    /// Whether a hot area was active on the last tick.
    was_hot: bool,
}

impl Runtime {
    /// A loop of period `period_s` over `device` with `pipeline` (built for the device's
    /// rows and columns). The device is started by the first run.
    pub fn new(device: impl Device + 'static, pipeline: Pipeline, period_s: f64) -> Self {
        let (rows, cols) = (device.rows(), device.cols());
        assert_eq!(
            (pipeline.rows(), pipeline.cols()),
            (rows, cols),
            "the pipeline is built for the device's rows and columns"
        );
        let pins = rows * cols;
        let names = || pipeline.channels().iter().map(|c| c.name.clone());
        let recorder = Recorder::with_layout(pins, rows, &RecordLayout::all(names()), 0);
        let snapshot = Snapshot::new(pins, rows, cols, names());
        let runtime = Self {
            device: Box::new(device),
            pipeline,
            sensors: Sensors::new(pins),
            commands: Commands::safe(rows, cols),
            safe: Commands::safe(rows, cols),
            queue: Arc::new(ArrayQueue::new(QUEUE_CAPACITY)),
            recorder: Box::new(recorder),
            recording: true,
            exchange: Arc::new(RecorderExchange::new()),
            stats: Arc::new(StatsRing::new(4096)),
            snapshot: Arc::new(snapshot),
            snapshot_every: (pins / SNAPSHOT_PIN_BUDGET).clamp(1, MAX_SNAPSHOT_EVERY) as u64,
            counters: Arc::new(Counters::default()),
            period: period_s,
            tick_index: 0,
            policy: FaultPolicy::default(),
            started: false,
            consecutive_failures: 0,
            halted: None,
            last_column_open: vec![false; cols],
            was_hot: false,
        };
        // The channels' first values (NaN where nothing is known yet), before any tick.
        runtime.publish_snapshot();
        runtime
    }

    /// Count this tick's valve activity: column valves that switched, row valves driving.
    fn count_valve_activity(&mut self) {
        let switched = self
            .commands
            .column_open
            .iter()
            .zip(&self.last_column_open)
            .filter(|(a, b)| a != b)
            .count();
        self.last_column_open.copy_from_slice(&self.commands.column_open);
        let driving = self.commands.row_duty.iter().filter(|&&u| u != 0.0).count();
        self.counters
            .column_switches
            .fetch_add(switched as u64, Ordering::Relaxed);
        self.counters
            .row_valve_ticks
            .fetch_add(driving as u64, Ordering::Relaxed);
    }

    /// The device.
    pub fn device(&self) -> &dyn Device {
        &*self.device
    }

    /// The device, mutably (between runs).
    pub fn device_mut(&mut self) -> &mut dyn Device {
        &mut *self.device
    }

    /// The simulation behind the device, if it is one.
    pub fn simulated(&self) -> Option<&dyn Simulated> {
        self.device.as_simulated()
    }

    /// The simulation behind the device, mutably (between runs), if it is one.
    pub fn simulated_mut(&mut self) -> Option<&mut dyn Simulated> {
        self.device.as_simulated_mut()
    }

    /// The pipeline.
    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }

    /// Run the stack's blocks of rows on `threads` threads from now on (between runs; the
    /// results do not depend on it). See [`Pipeline::set_threads`].
    pub fn set_stack_threads(&mut self, threads: usize) {
        self.pipeline.set_threads(threads);
    }

    /// Set the device-fault policy.
    pub fn set_fault_policy(&mut self, policy: FaultPolicy) {
        self.policy = policy;
    }

    /// Why the loop halted, if the fault policy stopped it. A halted loop runs no tick until
    /// [`Runtime::clear_halt`].
    pub fn halted(&self) -> Option<&DeviceError> {
        self.halted.as_ref()
    }

    /// Forget a halt (after the cause was dealt with): the next run starts the device again.
    pub fn clear_halt(&mut self) {
        self.halted = None;
        self.consecutive_failures = 0;
        self.started = false;
    }

    /// Start the device if it is not started (done by every run).
    pub fn start(&mut self) -> Result<(), DeviceError> {
        if let Some(e) = &self.halted {
            return Err(e.clone());
        }
        if !self.started {
            self.device.start()?;
            self.started = true;
        }
        Ok(())
    }

    /// Stop the device: it goes to its safe state. The next run starts it again.
    pub fn stop(&mut self) -> Result<(), DeviceError> {
        if !self.started {
            return Ok(());
        }
        self.started = false;
        self.device.stop()
    }

    /// A handle that queues commands from any thread.
    pub fn sender(&self) -> CommandSender {
        CommandSender {
            queue: Arc::clone(&self.queue),
        }
    }

    /// The timing ring.
    pub fn stats(&self) -> Arc<StatsRing> {
        Arc::clone(&self.stats)
    }

    /// The latest-state snapshot.
    pub fn snapshot(&self) -> Arc<Snapshot> {
        Arc::clone(&self.snapshot)
    }

    /// The shared counters.
    pub fn counters(&self) -> Arc<Counters> {
        Arc::clone(&self.counters)
    }

    /// Loop period, s.
    pub fn period(&self) -> f64 {
        self.period
    }

    /// The exchange that swaps recorders while the loop runs (see [`RecorderExchange`]).
    pub fn recorder_exchange(&self) -> Arc<RecorderExchange> {
        Arc::clone(&self.exchange)
    }

    /// Put `recorder` in place now (between runs) and return the old one.
    pub fn replace_recorder(&mut self, recorder: Box<Recorder>, recording: bool) -> Box<Recorder> {
        self.recording = recording;
        std::mem::replace(&mut self.recorder, recorder)
    }

    /// The recorder.
    pub fn recorder(&self) -> &Recorder {
        &self.recorder
    }

    /// The recorder, mutably (between runs).
    pub fn recorder_mut(&mut self) -> &mut Recorder {
        &mut self.recorder
    }

    /// Turn recording on or off.
    pub fn set_recording(&mut self, on: bool) {
        self.recording = on;
    }

    /// Whether ticks are being recorded.
    pub fn is_recording(&self) -> bool {
        self.recording
    }

    /// The last sensor sample.
    pub fn sensors(&self) -> &Sensors {
        &self.sensors
    }

    /// The last commands sent.
    pub fn commands(&self) -> &Commands {
        &self.commands
    }

    /// Count a failed device operation; halt after too many failed ticks in a row.
    fn device_failed(&mut self, error: DeviceError) {
        self.counters.device_faults.fetch_add(1, Ordering::Relaxed);
        self.consecutive_failures += 1;
        if self.consecutive_failures >= self.policy.max_consecutive_failures {
            self.halted = Some(error);
        }
    }

    /// One tick. `measure` times its parts on the wall clock. Allocation-free once the
    /// recorder has reserved space (a device error's message may allocate: that tick is lost
    /// anyway).
    fn tick(&mut self, measure: bool, period_s: f64, skipped: u32) -> TickStats {
        let t0 = measure.then(Instant::now);
        let read = self.device.read(&mut self.sensors);
        let t1 = measure.then(Instant::now);
        if let Some((fresh, recording)) = self.exchange.incoming.pop() {
            let old = std::mem::replace(&mut self.recorder, fresh);
            self.recording = recording;
            // `offer` refuses while the outgoing slot is full, so there is room; if not, the
            // old recorder is dropped here rather than lost silently elsewhere.
            let _ = self.exchange.outgoing.push(old);
        }
        self.drain_commands();
        let read_ok = match read {
            Ok(()) => true,
            Err(e) => {
                self.device_failed(e);
                false
            }
        };
        let fault = if read_ok {
            // After the commands: a zero recalibrated now holds from this very sample.
            self.pipeline.correct_readings(&mut self.sensors);
            let fault = self.pipeline.update(&self.sensors, &mut self.commands);
            if fault {
                self.counters.faults.fetch_add(1, Ordering::Relaxed);
            }
            fault
        } else {
            // No fresh sensors: no control, safe state.
            self.commands.make_safe();
            true
        };
        let t2 = measure.then(Instant::now);
        match self.device.write(&self.commands) {
            Ok(()) if read_ok => self.consecutive_failures = 0,
            Ok(()) => {}
            Err(e) => {
                if read_ok {
                    self.device_failed(e);
                }
                let _ = self.device.write(&self.safe);
            }
        }
        let t3 = measure.then(Instant::now);
        let secs = |a: Option<Instant>, b: Option<Instant>| match (a, b) {
            (Some(a), Some(b)) => (b - a).as_secs_f64(),
            _ => 0.0,
        };
        self.device.advance(self.period * (1 + skipped) as f64);
        let t4 = measure.then(Instant::now);
        let stats = TickStats {
            tick: self.tick_index,
            time_s: self.sensors.time_s,
            period_s,
            read_s: secs(t0, t1),
            update_s: secs(t1, t2),
            write_s: secs(t2, t3),
            advance_s: secs(t3, t4),
            skipped,
        };
        let truth = self.device.as_simulated().map(|s| s.truth());
        if self.recording {
            self.recorder.record(
                &self.sensors,
                &self.commands,
                truth,
                self.pipeline.channels(),
                self.pipeline.signals(),
                &stats,
                fault,
            );
        }
        if self.pipeline.signals().supply_lost {
            self.counters.supply_lost.fetch_add(1, Ordering::Relaxed);
        }
        let signals = self.pipeline.signals();
        if signals.maintenance_started {
            self.counters.maintenances.fetch_add(1, Ordering::Relaxed);
        }
        if signals.push_failed {
            self.counters.push_failures.fetch_add(1, Ordering::Relaxed);
        }
        let hot = signals.hot.iter().any(|&h| h);
        if hot && !self.was_hot {
            self.counters.hot_areas.fetch_add(1, Ordering::Relaxed);
        }
        self.was_hot = hot;
        self.count_valve_activity();
        if self.tick_index % self.snapshot_every == 0 {
            self.publish_snapshot();
        }
        self.stats.publish(stats);
        self.tick_index += 1;
        self.counters.ticks.fetch_add(1, Ordering::Relaxed);
        stats
    }

    /// Hand every queued command to the pipeline now (each tick starts so; between runs, a
    /// producer that filled the queue makes room this way).
    pub fn drain_commands(&mut self) {
        while let Some(command) = self.queue.pop() {
            if self.pipeline.accept(&command).is_err() {
                self.counters.rejected.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Publish the loop's state now to its snapshot.
    fn publish_snapshot(&self) {
        self.snapshot.write(
            &self.sensors,
            &self.commands,
            self.pipeline.busy(),
            self.device.as_simulated().map(|s| s.truth()),
            self.pipeline.channels(),
            self.pipeline.signals(),
        );
    }

    /// Run `ticks` ticks in virtual time (as fast as possible, deterministic). Errors if the
    /// device could not start or the fault policy halted the loop (the ticks before count).
    pub fn run_virtual(&mut self, ticks: u64) -> Result<(), DeviceError> {
        self.start()?;
        let mut left = ticks;
        let mut result = Ok(());
        'run: while left > 0 {
            // Room is made between ticks (a window forgets its oldest ticks here), never in one.
            let run = if self.recording {
                self.recorder.make_room(left)
            } else {
                left
            };
            for _ in 0..run {
                self.tick(false, self.period, 0);
                if let Some(e) = &self.halted {
                    result = Err(e.clone());
                    break 'run;
                }
            }
            left -= run;
        }
        self.publish_snapshot();
        result
    }

    /// Run `ticks` ticks in virtual time as [`Runtime::run_virtual`] does, timing each tick's
    /// parts: what the benchmark reports per pin.
    pub fn run_virtual_profiled(&mut self, ticks: u64) -> Result<TickProfile, DeviceError> {
        self.start()?;
        let mut profile = TickProfile::default();
        self.pipeline.set_profiling(true);
        let start = Instant::now();
        for _ in 0..ticks {
            let s = self.tick(true, self.period, 0);
            profile.ticks += 1;
            profile.device_s += s.read_s + s.write_s + s.advance_s;
            profile.pipeline_s += s.update_s;
            if let Some(e) = &self.halted {
                self.pipeline.set_profiling(false);
                return Err(e.clone());
            }
        }
        profile.total_s = start.elapsed().as_secs_f64();
        profile.stages = self.pipeline.stage_profile();
        self.pipeline.set_profiling(false);
        self.publish_snapshot();
        Ok(profile)
    }

    /// Run ticks in virtual time until the pipeline is no longer busy (at least one tick, at
    /// most `max_ticks`); returns the ticks run.
    pub fn run_until_idle(&mut self, max_ticks: u64) -> Result<u64, DeviceError> {
        self.start()?;
        let mut ran = 0;
        let mut result = Ok(());
        while ran < max_ticks {
            if self.recording && self.recorder.len() >= self.recorder.capacity() {
                self.recorder.make_room(1000);
            }
            self.tick(false, self.period, 0);
            ran += 1;
            if let Some(e) = &self.halted {
                result = Err(e.clone());
                break;
            }
            if !self.pipeline.busy() {
                break;
            }
        }
        self.publish_snapshot();
        result.map(|()| ran)
    }

    /// Run up to `ticks` ticks paced by the wall clock, until `stop` is set. Returns the
    /// timing statistics. Blocks the calling thread.
    ///
    /// The recorder is not grown here (a long run would reserve gigabytes): reserve what the
    /// run may record with [`Recorder::reserve`] first; ticks beyond it count as dropped.
    pub fn run_wall_clock(&mut self, ticks: u64, stop: &AtomicBool) -> JitterReport {
        let period = Duration::from_secs_f64(self.period);
        if self.start().is_err() {
            return JitterAccumulator::new(self.period).report(0, 0, 0);
        }
        let mut acc = JitterAccumulator::new(self.period);
        let start = Instant::now();
        let mut k: u64 = 0; // index of the deadline of the next tick on the grid
        let mut last_start: Option<Instant> = None;
        let mut skipped_pending = 0u32;
        let (mut ran, mut overruns, mut skipped_total) = (0u64, 0u64, 0u64);
        let self_paced = self.device.paces_itself();
        while ran < ticks && !stop.load(Ordering::Relaxed) && self.halted.is_none() {
            let deadline = start + period * k as u32;
            // Hardware streaming at its own rate paces the loop through `read`.
            if !self_paced {
                wait_until(deadline);
            }
            let began = Instant::now();
            let lateness = (began - deadline).as_secs_f64();
            let measured_period = last_start.map(|s| (began - s).as_secs_f64());
            last_start = Some(began);
            let stats = self.tick(true, measured_period.unwrap_or(self.period), skipped_pending);
            ran += 1;
            acc.add(measured_period, lateness, stats.read_s + stats.update_s + stats.write_s);
            // Decide the next deadline: late by whole periods → skip them, keep the grid.
            let ended = Instant::now();
            let next = start + period * (k + 1) as u32;
            if self_paced {
                k += 1;
            } else if ended > next {
                overruns += 1;
                self.counters.overruns.fetch_add(1, Ordering::Relaxed);
                let behind = ((ended - next).as_secs_f64() / self.period).floor() as u64;
                skipped_pending = behind.min(u32::MAX as u64) as u32;
                skipped_total += behind;
                self.counters.skipped.fetch_add(behind, Ordering::Relaxed);
                k += 1 + behind;
            } else {
                skipped_pending = 0;
                k += 1;
            }
        }
        self.publish_snapshot();
        acc.report(ran, overruns, skipped_total)
    }
}

/// How long before a deadline the loop stops sleeping and spins: the OS oversleeps by tens
/// of microseconds, the spin makes up for it at the cost of this much CPU per tick.
const SPIN_BEFORE_DEADLINE: Duration = Duration::from_micros(200);

/// Sleep, then spin, until `deadline`.
fn wait_until(deadline: Instant) {
    let now = Instant::now();
    if deadline > now + SPIN_BEFORE_DEADLINE {
        std::thread::sleep(deadline - now - SPIN_BEFORE_DEADLINE);
    }
    while Instant::now() < deadline {
        std::hint::spin_loop();
    }
}

/// A [`Runtime`] running on a thread of its own, paced by the wall clock.
pub struct RealtimeThread {
    stop: Arc<AtomicBool>,
    handle: JoinHandle<(Runtime, JitterReport)>,
}

impl RealtimeThread {
    /// Start the loop for at most `ticks` ticks.
    pub fn spawn(mut runtime: Runtime, ticks: u64) -> std::io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let handle = std::thread::Builder::new().name("clay-rt-loop".into()).spawn(move || {
            // Hardware waits on its link every tick and must feed the device's watchdog: ask
            // for real-time scheduling where the system grants it (the twin's loop computes
            // all the time and stays an ordinary thread, so that it never starves a core).
            if runtime.device().paces_itself() {
                let _ = crate::realtime::raise_priority();
            }
            let report = runtime.run_wall_clock(ticks, &flag);
            (runtime, report)
        })?;
        Ok(Self { stop, handle })
    }

    /// Whether the loop has ended by itself.
    pub fn is_finished(&self) -> bool {
        self.handle.is_finished()
    }

    /// Stop the loop and take the runtime back with its timing statistics.
    pub fn stop(self) -> (Runtime, JitterReport) {
        self.stop.store(true, Ordering::Relaxed);
        self.handle
            .join()
            .expect("the loop thread does not panic: a tick has no panicking path")
    }
}
