//! A tick of the loop allocates nothing: a counting global allocator watches the loop thread
//! while it runs ticks of the pipeline (every estimator and observer, all control modes, then
//! the whole stack with the surface level refreshing) over the twin with a finger and a stop,
//! recording on, while environments change; and a large array's stack with its fork–join
//! workers running.

use clay_core::cell::{CellCommand, ControlMode, EstimateCommand, Gains};
use clay_core::params::DeviceFile;
use clay_core::surface::{Schedule, SurfaceCommand};
use clay_core::{Command, Commands, PinCoord, Pipeline, Sensors};
use clay_rt::{Runtime, SimDevice};
use clay_twin::{Environment, Profile, Twin};
use std::alloc::{GlobalAlloc, Layout, System};

mod common;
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

#[test]
fn ticks_allocate_nothing() {
    let file = DeviceFile::gt_5x5();
    let mut twin = Twin::new(&file, 4, 1, 3).unwrap();
    let finger = Profile::new(vec![0.0, 0.2, 0.4], vec![0.0, 1.0, 0.0]).unwrap();
    twin.set_environment(
        PinCoord { x: 0, y: 1 },
        Environment::FingerForce {
            force: finger,
            start: 0.0,
        },
    )
    .unwrap();
    twin.set_environment(
        PinCoord { x: 0, y: 2 },
        Environment::Stop {
            height: 0.01,
            stiffness: 3e4,
            damping: 1.0,
        },
    )
    .unwrap();
    // The cell level of the production stack: every estimator runs, pins in all three modes.
    let pipeline = Pipeline::cell_only(&file, 4, 1, 1e-3);
    let mut rt = Runtime::new(SimDevice::new(twin), pipeline, 1e-3);
    let sender = rt.sender();
    let ticks = 2000;
    rt.recorder_mut().reserve(ticks);
    for (row, duty) in [0.5, 0.3, 0.9, -0.4].into_iter().enumerate() {
        sender.send(Command::Cell(CellCommand::RowDuty { row, duty })).unwrap();
    }
    sender
        .send(Command::Cell(CellCommand::Track {
            pin: 1,
            mode: ControlMode::Displacement,
            target: 0.02,
        }))
        .unwrap();
    sender
        .send(Command::Cell(CellCommand::Track {
            pin: 2,
            mode: ControlMode::Velocity,
            target: 0.03,
        }))
        .unwrap();
    let gains = Gains {
        kd: 50.0,
        ..Gains::defaults(&file.control)
    };
    sender
        .send(Command::Cell(CellCommand::Gains { pin: 2, gains }))
        .unwrap();
    sender
        .send(Command::Estimate(EstimateCommand::UseEstimator { index: 3 }))
        .unwrap();
    let environments = rt.simulated().expect("a simulated device").environment_sender();
    let mut presses: Vec<Environment> = (0..4)
        .map(|k| Environment::FingerPosition {
            height: Profile::new(vec![0.0, 0.05], vec![0.03, 0.01 * k as f64]).unwrap(),
            stiffness: 2000.0,
            damping: 2.0,
            start: 0.0,
        })
        .collect();
    let exchange = rt.recorder_exchange();
    let layout = rt.recorder().layout().clone();
    let mut fresh = Some(Box::new(clay_rt::Recorder::with_layout(4, 4, &layout, ticks)));
    WATCHING.with(|w| w.set(true));
    // Setpoints arrive while running: the queue is preallocated, pushing allocates nothing.
    for k in 0..ticks {
        if k % 100 == 0 {
            sender
                .send(Command::Cell(CellCommand::RowDuty { row: 0, duty: -0.5 }))
                .unwrap();
        }
        // A recorder swapped in mid-run moves a box, nothing more.
        if k == 1000 {
            exchange.offer(fresh.take().unwrap(), true).unwrap();
        }
        // Environments change while running too: installing one moves it, nothing more.
        if k % 500 == 250 {
            let env = presses.pop().unwrap();
            environments.send(PinCoord { x: 0, y: 3 }, env).unwrap();
        }
        rt.run_virtual(1).unwrap();
    }
    WATCHING.with(|w| w.set(false));
    let first = exchange.take().expect("the loop swapped the recorder");
    assert_eq!(first.len() + rt.recorder().len(), ticks);
    assert!(rt.recorder().channel("velocity_estimate_kalman_m_per_s").is_some());
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed), 0, "ticks allocated");
}

#[test]
fn refresh_ticks_allocate_nothing() {
    let file = DeviceFile::gt_5x5();
    let twin = Twin::new(&file, 3, 3, 5).unwrap();
    // The whole production stack: estimate → surface → control → supervisor.
    let mut rt = Runtime::new(SimDevice::new(twin), Pipeline::for_device(&file, 3, 3, 1e-3), 1e-3);
    let sender = rt.sender();
    let schedules = [
        Schedule::Grouped,
        Schedule::ColumnByColumn,
        Schedule::Gradual,
        Schedule::ApproximateGradual,
        Schedule::Planned,
    ];
    rt.recorder_mut().reserve(1200 * schedules.len() + 4200);
    for schedule in schedules {
        if schedule == Schedule::Planned {
            // Two phases: every column up 5 mm, then the last column 3 mm more.
            for column in 0..3 {
                sender
                    .send(Command::Surface(SurfaceCommand::PlanOpen { phase: 0, column }))
                    .unwrap();
            }
            sender
                .send(Command::Surface(SurfaceCommand::PlanOpen { phase: 1, column: 2 }))
                .unwrap();
            for row in 0..3 {
                for (phase, move_m) in [(0, 0.005), (1, 0.003)] {
                    sender
                        .send(Command::Surface(SurfaceCommand::PlanMove { phase, row, move_m }))
                        .unwrap();
                }
            }
        }
        for pin in 0..9 {
            sender
                .send(Command::Surface(SurfaceCommand::DisplayTarget {
                    pin,
                    height: 0.01 + 0.003 * (pin % 3) as f64,
                }))
                .unwrap();
        }
        sender
            .send(Command::Surface(SurfaceCommand::Refresh { schedule }))
            .unwrap();
        WATCHING.with(|w| w.set(true));
        for _ in 0..1200 {
            rt.run_virtual(1).unwrap();
        }
        WATCHING.with(|w| w.set(false));
    }
    // A push of the middle pin through the line, and its end (its column refreshed back).
    rt.run_virtual(3000).unwrap();
    sender
        .send(Command::Surface(SurfaceCommand::Push { pin: 4, force_n: 0.3 }))
        .unwrap();
    WATCHING.with(|w| w.set(true));
    for k in 0..1200 {
        if k == 600 {
            sender.send(Command::Surface(SurfaceCommand::EndPush)).unwrap();
        }
        rt.run_virtual(1).unwrap();
    }
    WATCHING.with(|w| w.set(false));
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed), 0, "refresh ticks allocated");
}

#[test]
fn tracking_and_recalibrations_in_the_loop_allocate_nothing() {
    use clay_core::cell::tracking::PinRecalibration;
    let file = DeviceFile::gt_5x5();
    let twin = Twin::new(&file, 3, 3, 9).unwrap();
    let mut rt = Runtime::new(SimDevice::new(twin), Pipeline::for_device(&file, 3, 3, 1e-3), 1e-3);
    rt.set_recording(false);
    let sender = rt.sender();
    let display = |height: f64| common::queue_display(&sender, [height; 9]);
    // Past the tracking's warm-up, then refreshes (friction), a shape held sealed past a leak
    // window, the bottom stops (zero episodes), and recalibrations of every kind in between.
    rt.run_virtual(1200).unwrap();
    WATCHING.with(|w| w.set(true));
    for (k, height) in [0.02, 0.035, 0.0, 0.025].into_iter().enumerate() {
        display(height);
        let pin = 2 * k;
        let values = PinRecalibration {
            pin,
            coulomb_n: 0.06,
            leakage_m3_per_pa_s: 4e-15,
            sensor_zero_count: file.sensor.zero_count + 1.0,
        };
        sender.send(Command::RecalibratePin(values)).unwrap();
        rt.run_virtual(if height == 0.025 { 14_000 } else { 1500 }).unwrap();
    }
    WATCHING.with(|w| w.set(false));
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed), 0, "tracking ticks allocated");
}

#[test]
fn haptic_ticks_allocate_nothing() {
    use clay_core::haptic::catalog::{MATERIALS, MODES};
    use clay_core::haptic::material::MaterialSpec;
    use clay_core::haptic::{HapticCommand, ModeSpec, Region};
    let file = DeviceFile::gt_5x5();
    let twin = Twin::new(&file, 3, 3, 5).unwrap();
    let mut rt = Runtime::new(SimDevice::new(twin), Pipeline::for_device(&file, 3, 3, 1e-3), 1e-3);
    let sender = rt.sender();
    rt.recorder_mut().reserve(3 * 4 * 2500);
    for pin in 0..9 {
        sender
            .send(Command::Surface(SurfaceCommand::DisplayTarget { pin, height: 0.02 }))
            .unwrap();
    }
    sender
        .send(Command::Surface(SurfaceCommand::Refresh {
            schedule: Schedule::Grouped,
        }))
        .unwrap();
    for _ in 0..1500 {
        rt.run_virtual(1).unwrap();
    }
    let environments = rt.simulated().expect("a simulated device").environment_sender();
    let defaults = |k: &clay_core::haptic::catalog::Kind| k.params.iter().map(|p| p.default).collect::<Vec<_>>();
    // Every mode, and under admittance every material, with hands pressing two pins of one
    // column and one of another (the focus moves), then lifting.
    let mut runs: Vec<(ModeSpec, MaterialSpec)> = Vec::new();
    for mode in MODES.iter().skip(1) {
        let m = ModeSpec::from_values(mode.name, &defaults(mode), file.pin.stroke_m).unwrap();
        let materials: Vec<_> = if mode.name == "admittance" {
            MATERIALS.iter().collect()
        } else {
            vec![&MATERIALS[0]]
        };
        for material in materials {
            runs.push((
                m,
                MaterialSpec::from_values(material.name, &defaults(material)).unwrap(),
            ));
        }
    }
    for (mode, material) in runs {
        sender.send(Command::Haptic(HapticCommand::SetMode(mode))).unwrap();
        let region = Region {
            row: 0,
            col: 0,
            rows: 3,
            cols: 3,
        };
        sender
            .send(Command::Haptic(HapticCommand::SetMaterial { region, material }))
            .unwrap();
        let press =
            |peak: f64| Environment::hand(Profile::new(vec![0.0, 0.3, 1.2, 1.5], vec![0.0, peak, peak, -0.5]).unwrap());
        let mut hands = vec![
            (PinCoord { x: 1, y: 0 }, press(0.4)),
            (PinCoord { x: 1, y: 2 }, press(0.3)),
            (PinCoord { x: 2, y: 1 }, press(0.6)),
        ];
        WATCHING.with(|w| w.set(true));
        for k in 0..2500 {
            if k % 200 == 0 {
                if let Some((pin, hand)) = hands.pop() {
                    environments.send(pin, hand).unwrap();
                }
            }
            rt.run_virtual(1).unwrap();
        }
        WATCHING.with(|w| w.set(false));
    }
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed), 0, "haptic ticks allocated");
    let twin = rt.simulated().expect("a simulated device").twin();
    assert!(twin.truth().height_m.iter().all(|h| h.is_finite()));
}

#[test]
fn a_large_arrays_stack_on_two_threads_allocates_nothing_on_the_loops_thread() {
    let file = DeviceFile::gt_5x5();
    let (rows, cols) = (64, 64);
    let pins = rows * cols;
    let mut pipeline = Pipeline::for_device(&file, rows, cols, 1e-3);
    pipeline.set_threads(2);
    assert_eq!(pipeline.threads(), 2);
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
