//! The stack of a large array split over threads: the same bits whatever the thread count, and
//! no allocation on the loop's thread with the workers running.

use clay_core::params::DeviceFile;
use clay_core::surface::{Schedule, SurfaceCommand};
use clay_core::{Command, Commands, PinCoord, Pipeline, Sensors};
use clay_rt::{Runtime, SimDevice};
use clay_twin::{Environment, Profile, Twin};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    static WATCHING: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if WATCHING.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if WATCHING.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// A 48×48 array (split into blocks of rows) on the twin: a refresh to a ridge, a hand on one
/// pin while it runs and after; every channel's bits every 25 ticks, and the commands'.
fn run(threads: usize) -> Vec<u64> {
    let file = DeviceFile::gt_5x5();
    let (rows, cols) = (48, 48);
    let mut twin = Twin::new(&file, rows, cols, 7).unwrap();
    twin.reset_all(0.01);
    twin.set_environment(PinCoord { x: 30, y: 20 }, Environment::hand(Profile::constant(0.4)))
        .unwrap();
    let mut pipeline = Pipeline::for_device(&file, rows, cols, 1e-3);
    pipeline.set_threads(threads);
    assert_eq!(pipeline.threads(), threads);
    let mut rt = Runtime::new(SimDevice::new(twin), pipeline, 1e-3);
    rt.set_recording(false);
    let sender = rt.sender();
    for pin in 0..rows * cols {
        let height = 0.01 + 0.01 * ((pin % cols) as f64 / cols as f64);
        sender
            .send(Command::Surface(SurfaceCommand::DisplayTarget { pin, height }))
            .unwrap();
    }
    sender
        .send(Command::Surface(SurfaceCommand::Refresh {
            schedule: Schedule::Grouped,
        }))
        .unwrap();
    let mut bits = Vec::new();
    for _ in 0..24 {
        rt.run_virtual(25).unwrap();
        for channel in rt.pipeline().channels() {
            bits.extend(channel.values.iter().map(|v| v.to_bits()));
        }
        let s = rt.pipeline().signals();
        bits.extend(s.velocity.iter().chain(&s.force).map(|v| v.to_bits()));
    }
    bits
}

#[test]
fn a_large_arrays_stack_gives_the_same_bits_on_one_two_and_three_threads() {
    let one = run(1);
    assert!(one
        .iter()
        .any(|&b| f64::from_bits(b) != 0.0 && f64::from_bits(b).is_finite()));
    for threads in [2, 3] {
        let other = run(threads);
        assert_eq!(one.len(), other.len());
        let differing = one.iter().zip(&other).filter(|(a, b)| a != b).count();
        assert_eq!(
            differing, 0,
            "{threads} threads: {differing} values differ from one thread's"
        );
    }
}

#[test]
fn a_large_arrays_stack_on_two_threads_allocates_nothing_on_the_loops_thread() {
    let file = DeviceFile::gt_5x5();
    let (rows, cols) = (64, 64);
    let pins = rows * cols;
    let mut pipeline = Pipeline::for_device(&file, rows, cols, 1e-3);
    pipeline.set_threads(2);
    let mut sensors = Sensors::new(pins);
    let mut commands = Commands::safe(rows, cols);
    let heights = |sensors: &mut Sensors, k: usize| {
        sensors.time_s = k as f64 * 1e-3;
        for (i, h) in sensors.heights_m.iter_mut().enumerate() {
            // Moving pins and still ones, on the sensor's 0.25 mm counts.
            let wave = if i % 7 == 0 {
                (0.01 * k as f64 + i as f64).sin()
            } else {
                0.0
            };
            *h = ((0.02 + 0.005 * wave) / 2.5e-4).round() * 2.5e-4;
        }
    };
    for k in 0..200 {
        heights(&mut sensors, k);
        pipeline.update(&sensors, &mut commands);
    }
    pipeline
        .accept(&Command::Surface(SurfaceCommand::DisplayTarget {
            pin: 5,
            height: 0.03,
        }))
        .unwrap();
    pipeline
        .accept(&Command::Surface(SurfaceCommand::Refresh {
            schedule: Schedule::Grouped,
        }))
        .unwrap();
    WATCHING.with(|w| w.set(true));
    for k in 200..2200 {
        heights(&mut sensors, k);
        pipeline.update(&sensors, &mut commands);
    }
    WATCHING.with(|w| w.set(false));
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed), 0, "ticks allocated");
}
