//! The real-time loop: one tick is read → controller → supervisor → write → advance.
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
//! Setpoints enter through a bounded lock-free queue drained at the start of each tick;
//! telemetry leaves through a lock-free ring ([`StatsRing`]) and a seqlock [`Snapshot`]. A
//! command that is not finite or outside [-1, 1] puts the device in its safe state (every
//! valve closed, every column sealed) for that tick and counts a fault; the loop goes on.

use crate::device::Device;
use crate::recorder::Recorder;
use crate::telemetry::{Snapshot, StatsRing, TickStats};
use clay_core::control::{Controller, Setpoint};
use clay_core::{Commands, Sensors};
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
    /// Setpoints the controller rejected.
    pub rejected: AtomicU64,
    /// Wall-clock ticks that ended after their deadline.
    pub overruns: AtomicU64,
    /// Wall-clock periods skipped.
    pub skipped: AtomicU64,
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

/// The producer side of the setpoint queue: cheap to clone, usable from any thread.
#[derive(Debug, Clone)]
pub struct CommandSender {
    queue: Arc<ArrayQueue<Setpoint>>,
}

impl CommandSender {
    /// Queue one setpoint; gives it back if the queue is full.
    pub fn send(&self, setpoint: Setpoint) -> Result<(), Setpoint> {
        self.queue.push(setpoint)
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

/// The loop with its device, controller, queue, telemetry and recorder.
pub struct Runtime<D: Device> {
    device: D,
    controller: Box<dyn Controller>,
    sensors: Sensors,
    commands: Commands,
    queue: Arc<ArrayQueue<Setpoint>>,
    recorder: Box<Recorder>,
    recording: bool,
    exchange: Arc<RecorderExchange>,
    stats: Arc<StatsRing>,
    snapshot: Arc<Snapshot>,
    counters: Arc<Counters>,
    period: f64,
    tick_index: u64,
}

impl<D: Device> Runtime<D> {
    /// A loop of period `period_s` over `device` with `controller`.
    pub fn new(device: D, controller: Box<dyn Controller>, period_s: f64) -> Self {
        let (rows, cols) = (device.rows(), device.cols());
        let pins = rows * cols;
        let mut recorder = Recorder::new(pins, rows);
        recorder.set_channels(controller.channels().iter().map(|c| c.name.clone()));
        let snapshot = Snapshot::new(pins, rows, cols, controller.channels().iter().map(|c| c.name.clone()));
        Self {
            device,
            controller,
            sensors: Sensors::new(pins),
            commands: Commands::safe(rows, cols),
            queue: Arc::new(ArrayQueue::new(QUEUE_CAPACITY)),
            recorder: Box::new(recorder),
            recording: true,
            exchange: Arc::new(RecorderExchange::new()),
            stats: Arc::new(StatsRing::new(4096)),
            snapshot: Arc::new(snapshot),
            counters: Arc::new(Counters::default()),
            period: period_s,
            tick_index: 0,
        }
    }

    /// The device.
    pub fn device(&self) -> &D {
        &self.device
    }

    /// The device, mutably (between runs).
    pub fn device_mut(&mut self) -> &mut D {
        &mut self.device
    }

    /// Replace the controller (between runs). The recording restarts with the new
    /// controller's channels, and so does the snapshot: take [`Runtime::snapshot`] again.
    pub fn set_controller(&mut self, controller: Box<dyn Controller>) {
        let names = || controller.channels().iter().map(|c| c.name.clone());
        self.recorder.set_channels(names());
        let (pins, rows, cols) = (
            self.sensors.heights_m.len(),
            self.commands.row_duty.len(),
            self.commands.column_open.len(),
        );
        self.snapshot = Arc::new(Snapshot::new(pins, rows, cols, names()));
        self.controller = controller;
    }

    /// A handle that queues setpoints from any thread.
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

    /// One tick. `clock` is `Some(last_start)` to measure durations on the wall clock.
    /// Allocation-free once the recorder has reserved space.
    fn tick(&mut self, measure: bool, period_s: f64, skipped: u32) -> TickStats {
        let t0 = measure.then(Instant::now);
        self.device.read(&mut self.sensors);
        let t1 = measure.then(Instant::now);
        if let Some((fresh, recording)) = self.exchange.incoming.pop() {
            let old = std::mem::replace(&mut self.recorder, fresh);
            self.recording = recording;
            // `offer` refuses while the outgoing slot is full, so there is room; if not, the
            // old recorder is dropped here rather than lost silently elsewhere.
            let _ = self.exchange.outgoing.push(old);
        }
        while let Some(setpoint) = self.queue.pop() {
            if self.controller.accept(&setpoint).is_err() {
                self.counters.rejected.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.controller.update(&self.sensors, &mut self.commands);
        let fault = !self.commands.row_duty.iter().all(|d| d.is_finite() && d.abs() <= 1.0);
        if fault {
            self.commands.make_safe();
            self.counters.faults.fetch_add(1, Ordering::Relaxed);
        }
        let t2 = measure.then(Instant::now);
        self.device.write(&self.commands);
        let t3 = measure.then(Instant::now);
        let secs = |a: Option<Instant>, b: Option<Instant>| match (a, b) {
            (Some(a), Some(b)) => (b - a).as_secs_f64(),
            _ => 0.0,
        };
        let stats = TickStats {
            tick: self.tick_index,
            time_s: self.sensors.time_s,
            period_s,
            read_s: secs(t0, t1),
            update_s: secs(t1, t2),
            write_s: secs(t2, t3),
            skipped,
        };
        self.device.advance(self.period * (1 + skipped) as f64);
        if self.recording {
            let channels = self.controller.channels();
            self.recorder.record(
                &self.sensors,
                &self.commands,
                self.device.truth(),
                channels,
                &stats,
                fault,
            );
        }
        self.snapshot.write(
            &self.sensors,
            &self.commands,
            self.controller.busy(),
            self.device.truth(),
            self.controller.channels(),
        );
        self.stats.publish(stats);
        self.tick_index += 1;
        self.counters.ticks.fetch_add(1, Ordering::Relaxed);
        stats
    }

    /// Run `ticks` ticks in virtual time (as fast as possible, deterministic).
    pub fn run_virtual(&mut self, ticks: u64) {
        if self.recording {
            self.recorder.reserve(ticks as usize);
        }
        for _ in 0..ticks {
            self.tick(false, self.period, 0);
        }
    }

    /// Run ticks in virtual time until the controller is no longer busy (at least one tick, at
    /// most `max_ticks`); returns the ticks run.
    pub fn run_until_idle(&mut self, max_ticks: u64) -> u64 {
        let mut ran = 0;
        while ran < max_ticks {
            if self.recording && self.recorder.len() >= self.recorder.capacity() {
                self.recorder.reserve(1000);
            }
            self.tick(false, self.period, 0);
            ran += 1;
            if !self.controller.busy() {
                break;
            }
        }
        ran
    }

    /// Run up to `ticks` ticks paced by the wall clock, until `stop` is set. Returns the
    /// timing statistics. Blocks the calling thread.
    ///
    /// The recorder is not grown here (a long run would reserve gigabytes): reserve what the
    /// run may record with [`Recorder::reserve`] first; ticks beyond it count as dropped.
    pub fn run_wall_clock(&mut self, ticks: u64, stop: &AtomicBool) -> JitterReport {
        let period = Duration::from_secs_f64(self.period);
        let mut acc = JitterAccumulator::new(self.period);
        let start = Instant::now();
        let mut k: u64 = 0; // index of the deadline of the next tick on the grid
        let mut last_start: Option<Instant> = None;
        let mut skipped_pending = 0u32;
        let (mut ran, mut overruns, mut skipped_total) = (0u64, 0u64, 0u64);
        while ran < ticks && !stop.load(Ordering::Relaxed) {
            let deadline = start + period * k as u32;
            wait_until(deadline);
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
            if ended > next {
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
pub struct RealtimeThread<D: Device + 'static> {
    stop: Arc<AtomicBool>,
    handle: JoinHandle<(Runtime<D>, JitterReport)>,
}

impl<D: Device + 'static> RealtimeThread<D> {
    /// Start the loop for at most `ticks` ticks.
    pub fn spawn(mut runtime: Runtime<D>, ticks: u64) -> std::io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let handle = std::thread::Builder::new().name("clay-rt-loop".into()).spawn(move || {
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
    pub fn stop(self) -> (Runtime<D>, JitterReport) {
        self.stop.store(true, Ordering::Relaxed);
        self.handle
            .join()
            .expect("the loop thread does not panic: a tick has no panicking path")
    }
}
