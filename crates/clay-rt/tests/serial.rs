//! The hardware path without hardware: the emulator (the twin behind the protocol, on a
//! pseudo-terminal) and the host's `SerialDevice` with the whole control stack.

use clay_core::params::DeviceFile;
use clay_core::Pipeline;
use clay_rt::device::{Device, SerialDevice};
use clay_rt::emulator::{Emulator, Injection};
use clay_rt::{Runtime, SimDevice};
use clay_twin::Twin;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

mod common;

const ROWS: usize = 3;
const COLS: usize = 3;

fn cap() -> Vec<f64> {
    (0..ROWS * COLS)
        .map(|i| {
            let (r, c) = ((i / COLS) as f64 - 1.0, (i % COLS) as f64 - 1.0);
            0.015 + 0.004 * (1.0 - (r * r + c * c) / 2.0)
        })
        .collect()
}

fn display(rt: &mut Runtime, heights: &[f64]) -> u64 {
    common::queue_display(&rt.sender(), heights.iter().copied());
    rt.run_until_idle(10_000).unwrap()
}

#[test]
fn the_stack_over_the_emulated_link_shows_the_same_shape_as_over_the_twin() {
    let file = DeviceFile::gt_5x5();
    let mut twin = Runtime::new(
        SimDevice::new(Twin::new(&file, ROWS, COLS, 3).unwrap()),
        Pipeline::for_device(&file, ROWS, COLS, 1e-3),
        1e-3,
    );
    let twin_ticks = display(&mut twin, &cap());
    // The host keeps the device fed from its first command on: the emulator starts just
    // before the loop (a host that pauses longer than the watchdog trips it, as it should).
    let mut emulator = Emulator::start_pty(&file, ROWS, COLS, 3).unwrap();
    let serial = SerialDevice::new(&file, emulator.path(), ROWS, COLS, 1_000_000);
    let health = serial.health();
    let mut over_link = Runtime::new(serial, Pipeline::for_device(&file, ROWS, COLS, 1e-3), 1e-3);
    over_link.recorder_mut().reserve(20_000);
    let t0 = Instant::now();
    let link_ticks = display(&mut over_link, &cap());
    let wall = t0.elapsed().as_secs_f64();
    // Both reach the shape within the refresh tolerance; the link's command lag (one to two
    // device ticks) costs at most a fifth more time.
    // (Judged on 50 readings' mean, as the refresh judges its smoothed heights: one reading
    // carries the sensor's 0.25 mm counts and noise on top.)
    let mut sensed = [0.0; ROWS * COLS];
    for _ in 0..50 {
        over_link.run_virtual(1).unwrap();
        for (s, &h) in sensed.iter_mut().zip(&over_link.sensors().heights_m) {
            *s += h / 50.0;
        }
    }
    for (i, (&h, &t)) in sensed.iter().zip(&cap()).enumerate() {
        assert!((h - t).abs() <= 0.6e-3, "pin {i}: {h} vs {t}");
    }
    assert!(
        (link_ticks as f64) < 1.2 * twin_ticks as f64 + 100.0,
        "over the link {link_ticks} ticks, over the twin {twin_ticks}"
    );
    // The loop ran at the device's pace (about a tick per ms) and saw every frame.
    assert!(wall > 0.8 * link_ticks as f64 * 1e-3, "{wall} s for {link_ticks} ticks");
    assert_eq!(health.crc_errors.load(Ordering::Relaxed), 0);
    assert!(health.frames.load(Ordering::Relaxed) >= link_ticks);
    assert!(health.latency_us.load(Ordering::Relaxed) > 0);
    let stats = emulator.stats();
    assert!(stats.commands >= link_ticks - 5 && stats.latched.is_none());
    emulator.stop();
}

#[test]
fn corrupt_frames_are_counted_and_never_acted_on_and_a_silent_host_trips_the_watchdog() {
    let file = DeviceFile::gt_5x5();
    let mut emulator = Emulator::start_pty(&file, 1, 2, 0).unwrap();
    let mut serial = SerialDevice::new(&file, emulator.path(), 1, 2, 1_000_000);
    let health = serial.health();
    serial.start().unwrap();
    let mut sensors = clay_core::Sensors::new(2);
    let mut commands = clay_core::Commands::safe(1, 2);
    commands.column_open.fill(true);
    commands.row_duty[0] = 0.5;
    emulator.inject(Injection {
        corrupt_rate: 0.3,
        ..Injection::default()
    });
    let mut good = 0;
    for _ in 0..500 {
        if serial.read(&mut sensors).is_ok() {
            good += 1;
        }
        serial.write(&commands).unwrap();
    }
    let refused = health.crc_errors.load(Ordering::Relaxed) + health.malformed.load(Ordering::Relaxed);
    assert!(refused > 50, "corrupted frames are caught: {refused}");
    assert!(good > 250);
    // Every accepted sample is a real one: heights on the sensor's grid and within the stroke.
    assert!(sensors.heights_m.iter().all(|h| (0.0..=0.05).contains(h)));
    emulator.inject(Injection::default());
    // The host goes quiet: within the watchdog (20 ms, at the device's 1 kHz) it is safe.
    let quiet_from = emulator.stats().last_command_s.unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let stats = emulator.stats();
    assert_eq!(stats.latched, Some(clay_link::messages::fault::WATCHDOG));
    assert!(stats.safe);
    let tripped = stats.last_trip_s.unwrap() - quiet_from;
    assert!(
        tripped <= 0.0225,
        "tripped {tripped} s after the last command (watchdog 20 ms + two device ticks)"
    );
    // Commands no longer move it until the host clears the fault.
    serial.read(&mut sensors).unwrap();
    serial.write(&commands).unwrap();
    std::thread::sleep(Duration::from_millis(10));
    assert!(emulator.stats().safe);
    serial.clear_fault();
    for _ in 0..20 {
        let _ = serial.read(&mut sensors);
        serial.write(&commands).unwrap();
    }
    let stats = emulator.stats();
    assert!(stats.latched.is_none() && !stats.safe);
    emulator.stop();
}

#[test]
fn a_port_that_is_not_there_or_not_a_digital_clay_says_so() {
    let file = DeviceFile::gt_5x5();
    let mut missing = SerialDevice::new(&file, "/dev/clay-no-such-port", 1, 1, 115_200);
    let e = missing.start().unwrap_err().to_string();
    assert!(e.contains("no such port") || e.contains("cannot open"), "{e}");
    // A pseudo-terminal with nothing behind it answers no hello.
    let (_master, slave) = serialport::TTYPort::pair().unwrap();
    let path = serialport::SerialPort::name(&slave).unwrap();
    let mut silent = SerialDevice::new(&file, &path, 1, 1, 115_200);
    let e = silent.start().unwrap_err().to_string();
    assert!(e.contains("not a Digital Clay device"), "{e}");
    // An emulator of another size is refused by name.
    let mut emulator = Emulator::start_pty(&file, 2, 2, 0).unwrap();
    let mut wrong = SerialDevice::new(&file, emulator.path(), 1, 1, 115_200);
    let e = wrong.start().unwrap_err().to_string();
    assert!(e.contains("the device is 2x2"), "{e}");
    emulator.stop();
}
