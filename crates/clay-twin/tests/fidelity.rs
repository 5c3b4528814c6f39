//! The twin's shortcuts against its full-fidelity integration. The control stack runs on a
//! twin with the shortcuts; a second twin integrating every pin on its row's sub-steps gets the
//! same commands every tick (so the two differ by integration error alone, not by feedback), and
//! their true heights and contact forces are compared throughout.

use clay_core::params::DeviceFile;
use clay_core::surface::{Schedule, SurfaceCommand};
use clay_core::{Command, Commands, PinCoord, Pipeline, Sensors};
use clay_twin::{Environment, Profile, Twin};

/// Largest height (m) and contact-force (N) differences over a run.
#[derive(Debug, Default)]
struct Gap {
    height_m: f64,
    force_n: f64,
}

/// Run the 5×5 stack for `ticks` on a twin with the shortcuts and compare it with a
/// full-fidelity twin under the same commands; `setup` runs on both twins first and `script`
/// may change the environment of both at tick `k`; `fast_substeps` gives the twin with the
/// shortcuts fewer sub-steps than the device file's.
fn compare(
    ticks: usize,
    shape: impl Fn(usize, usize) -> f64,
    script: impl Fn(usize, &mut Twin),
    fast_substeps: Option<u32>,
) -> Gap {
    let file = DeviceFile::gt_5x5();
    let (rows, cols) = (5, 5);
    let mut fast = Twin::new(&file, rows, cols, 3).unwrap();
    let mut full = Twin::new(&file, rows, cols, 3).unwrap();
    assert!(!fast.full_fidelity());
    if let Some(substeps) = fast_substeps {
        fast.set_substeps(substeps).unwrap();
    }
    full.set_full_fidelity(true);
    let mut pipeline = Pipeline::for_device(&file, rows, cols, fast.tick_period());
    for y in 0..rows {
        for x in 0..cols {
            let c = Command::Surface(SurfaceCommand::DisplayTarget {
                pin: y * cols + x,
                height: shape(x, y),
            });
            pipeline.accept(&c).unwrap();
        }
    }
    pipeline
        .accept(&Command::Surface(SurfaceCommand::Refresh {
            schedule: Schedule::Grouped,
        }))
        .unwrap();
    let mut sensors = Sensors::new(rows * cols);
    let mut out = Commands::safe(rows, cols);
    let mut gap = Gap::default();
    for k in 0..ticks {
        script(k, &mut fast);
        script(k, &mut full);
        fast.sense(&mut sensors);
        pipeline.update(&sensors, &mut out);
        fast.step(&out);
        full.step(&out);
        let (a, b) = (fast.truth(), full.truth());
        for i in 0..rows * cols {
            gap.height_m = gap.height_m.max((a.height_m[i] - b.height_m[i]).abs());
            gap.force_n = gap.force_n.max((a.contact_force_n[i] - b.contact_force_n[i]).abs());
        }
    }
    gap
}

fn sphere_cap(x: usize, y: usize) -> f64 {
    let r2 = (x as f64 - 2.0).powi(2) + (y as f64 - 2.0).powi(2);
    0.008 + 0.02 * (1.0 - r2 / 9.0).max(0.0)
}

/// A hand presses pin (2, 1) with 0.6 N for a second from tick 2500 and lifts off.
fn pressing(k: usize, twin: &mut Twin) {
    let pin = PinCoord { x: 2, y: 1 };
    if k == 2500 {
        let push = Profile::new(vec![0.0, 0.05, 1.0, 1.05], vec![0.0, 0.6, 0.6, -0.2]).unwrap();
        twin.set_environment(pin, Environment::hand(push)).unwrap();
    }
    if k == 3700 {
        twin.set_environment(pin, Environment::Free).unwrap();
    }
}

#[test]
fn a_refresh_to_the_sphere_cap_stays_within_a_micrometre_of_the_full_integration() {
    let gap = compare(3000, sphere_cap, |_, _| {}, None);
    assert!(gap.height_m < 1e-6, "{gap:?}");
}

#[test]
fn a_press_on_a_displayed_shape_stays_within_a_micrometre_and_a_millinewton() {
    // The cap is displayed (about 1.5 s), then a hand presses pin (2, 1) with 0.6 N for a
    // second and lifts off; the hot area opens its column and holds it.
    let gap = compare(5000, sphere_cap, pressing, None);
    assert!(gap.height_m < 1e-6 && gap.force_n < 1e-3, "{gap:?}");
}

/// A fingertip driven by its height (the page's drag, `Device.press`) takes pin (2, 1) 4 mm
/// down in 0.2 s from tick 2500, holds it there a second and lifts off: its pad (the device
/// file's 2000 N/m) is as stiff as the hand's, and the same integration must follow it.
fn pressing_by_depth(k: usize, twin: &mut Twin) {
    let pin = PinCoord { x: 2, y: 1 };
    if k == 2500 {
        let top = sphere_cap(2, 1);
        let tip = Profile::new(
            vec![0.0, 0.2, 1.2, 1.3],
            vec![top, top - 0.004, top - 0.004, top + 0.002],
        )
        .unwrap();
        let finger = Environment::FingerPosition {
            height: tip,
            stiffness: 2000.0,
            damping: 2.0,
            start: 0.0,
        };
        twin.set_environment(pin, finger).unwrap();
    }
    if k == 3900 {
        twin.set_environment(pin, Environment::Free).unwrap();
    }
}

#[test]
fn a_press_by_a_fingertips_depth_stays_within_a_micrometre_and_a_millinewton() {
    let gap = compare(5000, sphere_cap, pressing_by_depth, None);
    assert!(gap.height_m < 1e-6 && gap.force_n < 1e-3, "{gap:?}");
}

/// The refresh and the presses with 10 sub-steps on the driven pins instead of 20: prints the
/// gaps (`cargo test --release -p clay-twin --test fidelity -- --ignored --nocapture`); they
/// miss the 1 µm bound, which is why driven pins keep 20.
#[test]
#[ignore = "a measurement, not a check"]
fn fewer_sub_steps_on_the_driven_pins_miss_the_bound() {
    let refresh = compare(3000, sphere_cap, |_, _| {}, Some(10));
    let pressed = compare(5000, sphere_cap, pressing, Some(10));
    let by_depth = compare(5000, sphere_cap, pressing_by_depth, Some(10));
    println!("10 sub-steps: refresh {refresh:?}, press {pressed:?}, by depth {by_depth:?}");
    assert!(refresh.height_m > 1e-6 || pressed.height_m > 1e-6 || by_depth.height_m > 1e-6);
}

/// A 64×64 twin (advanced in parallel blocks) under a refresh-like drive: every column open in
/// turn, rows driven by a sine, a hand on one pin.
fn drive_large(threads: usize) -> Vec<u64> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let file = DeviceFile::gt_5x5();
        let (rows, cols) = (64, 64);
        let mut twin = Twin::new(&file, rows, cols, 9).unwrap();
        twin.reset_all(0.01);
        twin.set_environment(PinCoord { x: 40, y: 20 }, Environment::hand(Profile::constant(0.4)))
            .unwrap();
        let mut commands = Commands::safe(rows, cols);
        for k in 0..300 {
            for (c, open) in commands.column_open.iter_mut().enumerate() {
                *open = (c + k / 30) % 8 == 0;
            }
            for (r, duty) in commands.row_duty.iter_mut().enumerate() {
                *duty = 0.7 * (0.05 * k as f64 + 0.3 * r as f64).sin();
            }
            twin.step(&commands);
        }
        let t = twin.truth();
        let mut bits: Vec<u64> = [&t.height_m, &t.velocity_m_per_s, &t.p1_pa, &t.contact_force_n]
            .iter()
            .flat_map(|v| v.iter().map(|x| x.to_bits()))
            .collect();
        bits.push(t.line_pressure_pa.to_bits());
        bits
    })
}

#[test]
fn a_large_twin_gives_the_same_bits_whatever_the_number_of_threads() {
    let one = drive_large(1);
    assert_eq!(one, drive_large(2));
    assert_eq!(one, drive_large(3));
}

#[test]
fn an_idle_array_with_every_column_open_stays_within_a_micrometre_when_a_row_drives() {
    // Never displayed: every adapter open, the valves shut, each row's pins sharing their
    // channel (and exchanging the oil their different leaks leave); after 1 s row 2 drives
    // for 0.3 s.
    let file = DeviceFile::gt_5x5();
    let mut fast = Twin::new(&file, 5, 5, 4).unwrap();
    let mut full = Twin::new(&file, 5, 5, 4).unwrap();
    full.set_full_fidelity(true);
    for t in [&mut fast, &mut full] {
        t.reset_all(0.01);
    }
    let mut commands = Commands::safe(5, 5);
    commands.column_open.fill(true);
    let mut gap: f64 = 0.0;
    for k in 0..2000 {
        commands.row_duty[2] = if (1000..1300).contains(&k) { 0.5 } else { 0.0 };
        fast.step(&commands);
        full.step(&commands);
        for (a, b) in fast.truth().height_m.iter().zip(&full.truth().height_m) {
            gap = gap.max((a - b).abs());
        }
    }
    assert!(full.truth().height_m[12] > 0.012, "row 2 moved up");
    assert!(gap < 1e-6, "heights differ by {gap} m");
}
