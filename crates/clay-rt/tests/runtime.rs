//! The loop: determinism in virtual time, the supervisor, the device-fault policy, the
//! overrun policy, timing records.

use clay_core::cell::CellCommand;
use clay_core::params::DeviceFile;
use clay_core::stage::{NoCommand, Rejected, Stage, Tick};
use clay_core::{Command, Commands, Pipeline, Sensors};
use clay_rt::{Device, DeviceError, FaultPolicy, RealtimeThread, Runtime, SimDevice, Simulated};
use clay_twin::Twin;
use std::sync::atomic::{AtomicBool, Ordering};

fn device(rows: usize, seed: u64) -> SimDevice {
    let file = DeviceFile::gt_5x5();
    SimDevice::new(Twin::new(&file, rows, 1, seed).unwrap())
}

fn recorded_bits(seed: u64) -> Vec<u64> {
    let mut rt = Runtime::new(device(2, seed), Pipeline::open_loop(2, 1), 1e-3);
    let tx = rt.sender();
    tx.send(Command::Cell(CellCommand::RowDuty { row: 0, duty: 0.6 }))
        .unwrap();
    tx.send(Command::Cell(CellCommand::RowDuty { row: 1, duty: 0.3 }))
        .unwrap();
    rt.run_virtual(300).unwrap();
    tx.send(Command::Cell(CellCommand::RowDuty { row: 0, duty: -0.4 }))
        .unwrap();
    rt.run_virtual(300).unwrap();
    let rec = rt.recorder();
    let mut bits = Vec::new();
    for name in clay_rt::recorder::TICK_COLUMNS {
        bits.extend(rec.tick_column(name).unwrap().iter().map(|v| v.to_bits()));
    }
    for name in clay_rt::recorder::PIN_COLUMNS {
        bits.extend(rec.pin_column(name).unwrap().iter().map(|v| v.to_bits()));
    }
    bits
}

#[test]
fn virtual_time_recordings_are_bit_identical_for_a_seed() {
    assert_eq!(recorded_bits(11), recorded_bits(11));
    assert_ne!(recorded_bits(11), recorded_bits(12));
}

/// A stage that fails: it produces NaN duties every other tick.
struct Broken(u64);

impl Stage for Broken {
    type Command = NoCommand;
    fn name(&self) -> &'static str {
        "broken"
    }
    fn accept(&mut self, command: &NoCommand) -> Result<(), Rejected> {
        match *command {}
    }
    fn update(&mut self, tick: &mut Tick<'_>) {
        self.0 += 1;
        tick.commands
            .row_duty
            .fill(if self.0 % 2 == 0 { f64::NAN } else { 0.5 });
        tick.commands.column_open.fill(true);
    }
}

#[test]
fn the_supervisor_puts_a_failing_stage_in_the_safe_state() {
    let mut pipeline = Pipeline::new(1, 1);
    pipeline.push(Broken(0));
    let mut rt = Runtime::new(device(1, 0), pipeline, 1e-3);
    // No stage of this pipeline takes cell commands.
    rt.sender()
        .send(Command::Cell(CellCommand::RowDuty { row: 0, duty: 0.1 }))
        .unwrap();
    rt.run_virtual(10).unwrap();
    let c = rt.counters();
    assert_eq!(c.faults.load(Ordering::Relaxed), 5);
    assert_eq!(c.rejected.load(Ordering::Relaxed), 1);
    let rec = rt.recorder();
    let duty = rec.row_column("row_duty").unwrap();
    let fault = rec.tick_column("fault").unwrap();
    for (d, f) in duty.iter().zip(fault) {
        assert!(d.is_finite());
        assert_eq!(*f == 1.0, *d == 0.0, "a faulted tick sends the safe state");
    }
    assert!(rt.simulated().unwrap().truth().p1_pa[0].is_finite());
}

/// A device whose reads fail from tick `fail_from` on, for `failures` ticks.
struct Flaky {
    inner: SimDevice,
    tick: u64,
    fail_from: u64,
    failures: u64,
    written: Vec<Commands>,
}

impl Device for Flaky {
    fn rows(&self) -> usize {
        self.inner.rows()
    }
    fn cols(&self) -> usize {
        self.inner.cols()
    }
    fn start(&mut self) -> Result<(), DeviceError> {
        self.inner.start()
    }
    fn stop(&mut self) -> Result<(), DeviceError> {
        self.inner.stop()
    }
    fn read(&mut self, out: &mut Sensors) -> Result<(), DeviceError> {
        self.tick += 1;
        if self.tick > self.fail_from && self.tick <= self.fail_from + self.failures {
            return Err(DeviceError::Timeout(0.002));
        }
        self.inner.read(out)
    }
    fn write(&mut self, commands: &Commands) -> Result<(), DeviceError> {
        self.written.push(commands.clone());
        self.inner.write(commands)
    }
    fn advance(&mut self, period_s: f64) {
        self.inner.advance(period_s)
    }
}

fn flaky(fail_from: u64, failures: u64) -> Flaky {
    Flaky {
        inner: device(1, 0),
        tick: 0,
        fail_from,
        failures,
        written: Vec::new(),
    }
}

#[test]
fn a_failed_read_sends_the_safe_state_and_the_loop_retries_on_the_next_tick() {
    let mut rt = Runtime::new(flaky(5, 3), Pipeline::open_loop(1, 1), 1e-3);
    rt.sender()
        .send(Command::Cell(CellCommand::RowDuty { row: 0, duty: 0.6 }))
        .unwrap();
    rt.run_virtual(20).unwrap();
    let c = rt.counters();
    assert_eq!(c.device_faults.load(Ordering::Relaxed), 3);
    assert!(rt.halted().is_none());
    let fault = rt.recorder().tick_column("fault").unwrap();
    let duty = rt.recorder().row_column("row_duty").unwrap();
    for k in 0..20 {
        let failed = (5..8).contains(&k);
        assert_eq!(fault[k] == 1.0, failed, "tick {k}");
        // The failed ticks send the safe state; the ones after carry on with the command.
        assert_eq!(duty[k], if failed { 0.0 } else { 0.6 }, "tick {k}");
    }
}

#[test]
fn too_many_failed_ticks_in_a_row_halt_the_loop_with_the_cause() {
    let mut rt = Runtime::new(flaky(2, 1000), Pipeline::open_loop(1, 1), 1e-3);
    rt.set_fault_policy(FaultPolicy {
        max_consecutive_failures: 10,
    });
    let err = rt.run_virtual(100).unwrap_err();
    assert_eq!(err, DeviceError::Timeout(0.002));
    assert_eq!(
        rt.counters().ticks.load(Ordering::Relaxed),
        12,
        "2 good ticks, 10 failed, then halt"
    );
    assert_eq!(rt.halted(), Some(&err));
    // A halted loop runs nothing until the halt is cleared.
    assert!(rt.run_virtual(1).is_err());
    rt.clear_halt();
    assert!(rt.run_virtual(100).is_err(), "still failing");
    assert_eq!(
        rt.counters().ticks.load(Ordering::Relaxed),
        22,
        "halted again after 10 more"
    );
}

/// A device whose write takes longer than the period: every tick overruns.
struct Slow(SimDevice, std::time::Duration);

impl Device for Slow {
    fn rows(&self) -> usize {
        self.0.rows()
    }
    fn cols(&self) -> usize {
        self.0.cols()
    }
    fn start(&mut self) -> Result<(), DeviceError> {
        self.0.start()
    }
    fn stop(&mut self) -> Result<(), DeviceError> {
        self.0.stop()
    }
    fn read(&mut self, out: &mut Sensors) -> Result<(), DeviceError> {
        self.0.read(out)
    }
    fn write(&mut self, commands: &Commands) -> Result<(), DeviceError> {
        std::thread::sleep(self.1);
        self.0.write(commands)
    }
    fn advance(&mut self, period_s: f64) {
        self.0.advance(period_s)
    }
    fn as_simulated(&self) -> Option<&dyn Simulated> {
        Some(&self.0)
    }
}

#[test]
fn overruns_skip_whole_periods_and_a_twin_catches_up_a_few_ticks_at_most() {
    // Sleeping 3.5 periods in every tick ends each tick at least 2.5 periods after the next
    // deadline, so at least two whole periods are skipped per tick however the machine is
    // scheduled; nothing here asserts that a deadline was met.
    let period = 2e-3;
    let slow = Slow(device(1, 0), std::time::Duration::from_secs_f64(3.5 * period));
    let mut rt = Runtime::new(slow, Pipeline::open_loop(1, 1), period);
    rt.recorder_mut().reserve(10);
    let stop = AtomicBool::new(false);
    let report = rt.run_wall_clock(10, &stop);
    assert_eq!(report.ticks, 10);
    assert!(report.overruns >= 9, "{report:?}");
    assert!(report.skipped >= 18, "{report:?}");
    // Device time advanced over the skipped periods too, in whole ticks of the twin (1 ms),
    // but by at most MAX_CATCH_UP_TICKS a loop tick: a twin slower than the wall clock runs in
    // slow motion rather than falling further behind with every catch-up.
    let twin_tick = rt.simulated().unwrap().twin().tick_period();
    let expected: f64 = rt
        .recorder()
        .tick_column("skipped")
        .unwrap()
        .iter()
        .map(|&s| {
            ((period * (1.0 + s) / twin_tick).round()).min(clay_rt::device::MAX_CATCH_UP_TICKS as f64) * twin_tick
        })
        .sum();
    let t = rt.simulated().unwrap().twin().time();
    assert!(expected < period * 10.0 * 2.0, "the cap bounds the catch-up");
    assert!((t - expected).abs() < 1e-9, "device time {t}, expected {expected}");
}

#[test]
fn the_wall_clock_loop_runs_on_its_thread_and_records_its_timing() {
    let mut rt = Runtime::new(device(2, 0), Pipeline::open_loop(2, 1), 1e-3);
    rt.recorder_mut().reserve(200);
    let tx = rt.sender();
    let stats = rt.stats();
    let snapshot = rt.snapshot();
    let thread = RealtimeThread::spawn(rt, 200).unwrap();
    tx.send(Command::Cell(CellCommand::RowDuty { row: 0, duty: 0.7 }))
        .unwrap();
    while !thread.is_finished() {
        let _ = snapshot.read();
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let (rt, report) = thread.stop();
    assert_eq!(report.ticks, 200);
    assert!(report.mean_period_s > 0.0 && report.max_period_s >= report.mean_period_s);
    assert!(report.p99_lateness_s >= report.p50_lateness_s);
    let periods = rt.recorder().tick_column("period_s").unwrap();
    assert_eq!(periods.len(), 200);
    assert!(rt.recorder().tick_column("read_s").unwrap().iter().all(|&t| t >= 0.0));
    assert!(!stats.drain().is_empty());
    assert!(snapshot.read().duty[0] == 0.7);
}

#[test]
fn a_running_loop_takes_environments_and_publishes_them_in_the_snapshot() {
    use clay_core::PinCoord;
    use clay_twin::{Environment, Profile};
    let rt = Runtime::new(device(2, 0), Pipeline::open_loop(2, 1), 1e-3);
    let environments = rt.simulated().unwrap().environment_sender();
    let snapshot = rt.snapshot();
    let names = snapshot.signal_names().to_vec();
    let force = names.iter().position(|n| n == "contact_force_n").unwrap();
    let thread = RealtimeThread::spawn(rt, 100_000).unwrap();
    let push = Environment::FingerForce {
        force: Profile::constant(0.8),
        start: 0.0,
    };
    environments.send(PinCoord { x: 0, y: 1 }, push).unwrap();
    // A bad environment is refused before it reaches the loop, with the rule it broke.
    let bad = Environment::FingerForce {
        force: Profile::constant(500.0),
        start: 0.0,
    };
    let err = environments.send(PinCoord { x: 0, y: 0 }, bad).unwrap_err();
    assert!(err.contains("finger force"), "{err}");
    assert!(environments.send(PinCoord { x: 3, y: 0 }, Environment::Free).is_err());
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    let mut seen = 0.0;
    while std::time::Instant::now() < deadline && seen == 0.0 {
        std::thread::sleep(std::time::Duration::from_millis(5));
        seen = snapshot.read().signals[force][1];
    }
    let (rt, _) = thread.stop();
    assert_eq!(seen, 0.8, "the finger's force reached the snapshot");
    assert_eq!(rt.simulated().unwrap().truth().contact_force_n[0], 0.0);
}

#[test]
fn recorders_are_swapped_into_a_running_loop_without_losing_a_tick() {
    use clay_rt::{RecordLayout, Recorder};
    let period = 1e-3;
    let rt = Runtime::new(device(1, 0), Pipeline::open_loop(1, 1), period);
    let exchange = rt.recorder_exchange();
    let thread = RealtimeThread::spawn(rt, 1_000_000).unwrap();
    let take = || {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
        loop {
            if let Some(r) = exchange.take() {
                return r;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "the loop did not swap the recorder"
            );
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    };
    exchange
        .offer(
            Box::new(Recorder::with_layout(1, 1, &RecordLayout::all([]), 5000)),
            true,
        )
        .unwrap();
    let initial = take();
    assert_eq!(
        initial.len(),
        0,
        "the runtime started with recording into no reserved space"
    );
    std::thread::sleep(std::time::Duration::from_millis(150));
    exchange
        .offer(Box::new(Recorder::with_layout(1, 1, &RecordLayout::all([]), 0)), false)
        .unwrap();
    // A second offer before the first swap is taken back is refused (and given back).
    assert!(exchange
        .offer(Box::new(Recorder::with_layout(1, 1, &RecordLayout::all([]), 0)), true)
        .is_err());
    let filled = take();
    let (rt, _) = thread.stop();
    let times = filled.tick_column("time_s").unwrap();
    let skipped = filled.tick_column("skipped").unwrap();
    assert!(times.len() > 50, "recorded {} ticks", times.len());
    // A tick that followed skipped periods advanced the twin over them too, up to the catch-up
    // cap (a loop stalled by a loaded machine skips more).
    let cap = clay_rt::device::MAX_CATCH_UP_TICKS as f64;
    for (k, w) in times.windows(2).enumerate() {
        let expected = period * (1.0 + skipped[k]).min(cap);
        assert!((w[1] - w[0] - expected).abs() < 1e-9, "tick {k}: gap {}", w[1] - w[0]);
    }
    assert_eq!(rt.recorder().len(), 0);
    assert!(!rt.is_recording());
}

/// A run of `ticks` ticks on two open-loop pins, recorded with `layout`.
fn recorded_with(layout: &clay_rt::RecordLayout, ticks: u64) -> Runtime {
    let mut rt = Runtime::new(device(2, 3), Pipeline::open_loop(2, 1), 1e-3);
    let rows = rt.recorder().rows();
    let pins = rt.recorder().pins();
    rt.replace_recorder(Box::new(clay_rt::Recorder::with_layout(pins, rows, layout, 0)), true);
    let tx = rt.sender();
    for k in 0..ticks / 100 {
        let duty = if k % 2 == 0 { 0.5 } else { -0.3 };
        tx.send(Command::Cell(CellCommand::RowDuty { row: 0, duty })).unwrap();
        rt.run_virtual(100).unwrap();
    }
    rt
}

#[test]
fn a_window_keeps_the_newest_ticks_exactly_and_bounds_the_memory() {
    let everything = recorded_with(&clay_rt::RecordLayout::all([]), 5000);
    let mut layout = clay_rt::RecordLayout::all([]);
    layout.set_window(Some(700));
    let windowed = recorded_with(&layout, 5000);
    let (all, kept) = (everything.recorder(), windowed.recorder());
    assert_eq!(all.len(), 5000);
    assert!(kept.len() <= 700 && kept.len() >= 700 * 3 / 4, "kept {}", kept.len());
    assert!(kept.capacity() <= 700, "reserved {} ticks", kept.capacity());
    assert_eq!(kept.forgotten() as usize + kept.len(), 5000);
    for name in clay_rt::recorder::PIN_COLUMNS {
        let (a, k) = (all.pin_column(name).unwrap(), kept.pin_column(name).unwrap());
        let a = &a[a.len() - k.len()..];
        assert!(
            a.iter().zip(k).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name} differs"
        );
    }
    assert_eq!(
        all.tick_column("time_s").unwrap().last(),
        kept.tick_column("time_s").unwrap().last()
    );
}

#[test]
fn one_tick_in_every_is_recorded_from_the_first() {
    let everything = recorded_with(&clay_rt::RecordLayout::all([]), 1000);
    let mut layout = clay_rt::RecordLayout::all([]);
    layout.set_every(7);
    let decimated = recorded_with(&layout, 1000);
    let all = everything.recorder().tick_column("time_s").unwrap();
    let some = decimated.recorder().tick_column("time_s").unwrap();
    let expected: Vec<f64> = all.iter().copied().step_by(7).collect();
    assert_eq!(some, expected.as_slice());
}

#[test]
fn a_layout_records_only_the_channels_chosen_and_names_the_unknown() {
    let names = ["a_m".to_string(), "b_n".to_string()];
    let mut layout = clay_rt::RecordLayout::all(names.clone());
    let err = layout.select(Some(&["c".to_string()])).unwrap_err();
    assert!(err.contains("unknown channels c") && err.contains("a_m, b_n"), "{err}");
    layout.select(Some(&names[1..])).unwrap();
    assert_eq!(layout.recorded().collect::<Vec<_>>(), ["b_n"]);
    let full = clay_rt::RecordLayout::all(names);
    assert_eq!(full.bytes_per_tick(4, 2) - layout.bytes_per_tick(4, 2), 8 * 4);
    let rec = clay_rt::Recorder::with_layout(4, 2, &layout, 10);
    assert!(rec.channel("a_m").is_none() && rec.channel("b_n").is_some());
}
