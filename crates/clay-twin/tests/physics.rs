//! Invariants of the twin: stability for any command sequence, bounds, end stops, holding.

use clay_core::params::DeviceFile;
use clay_core::{Commands, PinCoord, Sensors};
use clay_twin::{Environment, Profile, Twin};
use proptest::prelude::*;

fn device() -> DeviceFile {
    DeviceFile::gt_5x5()
}

fn commands(duty: f64, open: bool) -> Commands {
    Commands::rows_and_columns(vec![duty], vec![open])
}

/// A random open-loop experiment: segments of constant duty, adapter state and finger force.
fn segments() -> impl Strategy<Value = Vec<(f64, u32, bool, f64)>> {
    prop::collection::vec((-1.0f64..=1.0, 1u32..40, prop::bool::weighted(0.9), 0.0f64..3.0), 1..12)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    /// Any duty sequence in [-1, 1] keeps every state finite and physical.
    #[test]
    fn any_pwm_sequence_keeps_the_states_physical(
        start in 0.0f64..=0.048,
        plan in segments(),
        finger in prop::bool::ANY,
        seed in 0u64..1000,
    ) {
        let file = device();
        let mut twin = Twin::new(&file, 1, 1, seed).unwrap();
        twin.reset_pin(PinCoord { x: 0, y: 0 }, start).unwrap();
        let m = twin.models()[0].clone();
        let max_force = 3.0;
        let mut sensors = Sensors::new(1);
        let mut fastest: f64 = 0.0;
        for (duty, ticks, open, force) in plan {
            if finger {
                twin.set_environment(PinCoord { x: 0, y: 0 }, Environment::FingerForce {
                    force: Profile::constant(force), start: 0.0 }).unwrap();
            }
            for _ in 0..ticks {
                twin.step(&commands(duty, open));
                twin.sense(&mut sensors);
                let t = twin.truth();
                let (y, v, p1, p2, x) = (t.height_m[0], t.velocity_m_per_s[0], t.p1_pa[0], t.p2_pa[0], t.spool_opening[0]);
                prop_assert!(y.is_finite() && v.is_finite() && p1.is_finite() && p2.is_finite() && x.is_finite());
                prop_assert!((0.0..=m.stroke).contains(&y), "height {y}");
                prop_assert!(v.abs() < 2.0, "velocity {v}");
                fastest = fastest.max(v.abs());
                prop_assert!((0.0..=1.0).contains(&x), "spool {x}");
                // The pressure stays between cavitation and what the supply, a suddenly applied
                // push (twice its static value) and the pin's momentum stopped by the stiff
                // sealed chamber can make: energy bound, peak force v·sqrt(m·k) with the
                // hydraulic stiffness k = A1²/C.
                let k_sealed = m.a1 * m.a1 / m.c1_sealed;
                let hammer = fastest * (m.mass * k_sealed).sqrt();
                let ceiling = twin.supply().pressure() + (2.0 * max_force + m.mass * m.gravity + hammer) / m.a1;
                prop_assert!(p1 >= m.vapour && p1 <= ceiling, "p1 {p1} outside [{}, {ceiling}]", m.vapour);
                prop_assert!(sensors.heights_m[0].is_finite());
            }
        }
    }
}

#[test]
fn end_stops_hold_the_pin_inside_the_stroke() {
    let mut twin = Twin::new(&device(), 1, 1, 0).unwrap();
    for _ in 0..2000 {
        twin.step(&commands(1.0, true));
    }
    let t = twin.truth();
    assert_eq!(t.height_m[0], twin.models()[0].stroke);
    assert!(t.velocity_m_per_s[0] <= 0.0);
    // Against the top stop the bottom chamber fills to the supply pressure.
    assert!((t.p1_pa[0] - twin.supply().pressure()).abs() < 1e3, "p1 {}", t.p1_pa[0]);
    for _ in 0..3000 {
        twin.step(&commands(-1.0, true));
    }
    assert_eq!(twin.truth().height_m[0], 0.0);
}

#[test]
fn a_sealed_pin_holds_its_height_with_a_small_drift() {
    let mut twin = Twin::new(&device(), 1, 1, 0).unwrap();
    twin.reset_pin(PinCoord { x: 0, y: 0 }, 0.024).unwrap();
    // Seal with the valve closed (the adapter follows after its switching time)…
    for _ in 0..20 {
        twin.step(&commands(0.0, false));
    }
    // …then one minute with the valve trying to drain it: the adapter blocks the flow.
    for _ in 0..60_000 {
        twin.step(&commands(-0.9, false));
    }
    let drift = 0.024 - twin.truth().height_m[0];
    assert!((0.0..1e-3).contains(&drift), "drift over a minute {drift} m");
}

#[test]
fn the_same_seed_gives_the_same_sensor_stream() {
    let run = |seed| {
        let mut twin = Twin::new(&device(), 3, 1, seed).unwrap();
        let mut s = Sensors::new(3);
        let mut out = Vec::new();
        for k in 0..500 {
            let duty = if k < 250 { 0.6 } else { -0.3 };
            twin.step(&Commands::rows_and_columns(vec![duty, 0.4, -0.2], vec![true]));
            twin.sense(&mut s);
            out.extend(s.heights_m.iter().map(|h| h.to_bits()));
        }
        out
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7), run(8));
}

#[test]
fn bad_arguments_are_errors_not_panics() {
    let file = device();
    assert!(Twin::new(&file, 0, 1, 0).is_err());
    assert!(Twin::new(&file, 5, 5, 0).is_ok(), "the matrix drive is simulated");
    let mut twin = Twin::new(&file, 1, 1, 0).unwrap();
    assert!(twin.reset_pin(PinCoord { x: 1, y: 0 }, 0.0).is_err());
    assert!(twin.reset_pin(PinCoord { x: 0, y: 0 }, 0.1).is_err());
    assert!(twin.reset_pin(PinCoord { x: 0, y: 0 }, f64::NAN).is_err());
    let stop = Environment::Stop {
        height: 0.01,
        stiffness: 1e9,
        damping: 1.0,
    };
    assert!(twin.set_environment(PinCoord { x: 0, y: 0 }, stop).is_err());
    // A NaN duty closes the valve rather than poisoning the state.
    twin.step(&commands(f64::NAN, true));
    assert!(twin.truth().p1_pa[0].is_finite());
}

fn array_commands(duty: &[f64], open: &[bool]) -> Commands {
    Commands::rows_and_columns(duty.to_vec(), open.to_vec())
}

#[test]
fn one_open_column_drives_its_pins_like_independent_pins() {
    let file = device();
    let mut array = Twin::new(&file, 5, 5, 0).unwrap();
    let mut single = Twin::new(&file, 1, 1, 0).unwrap();
    let open = [true, false, false, false, false];
    // Let the adapters of columns 1..4 seal, then start both from rest.
    for _ in 0..20 {
        array.step(&array_commands(&[0.0; 5], &open));
        single.step(&commands(0.0, true));
    }
    array.reset_all(0.005);
    single.reset_all(0.005);
    for _ in 0..200 {
        array.step(&array_commands(&[0.5; 5], &open));
        single.step(&commands(0.5, true));
    }
    let t = array.truth();
    // Pin (0, 0) is the same physical pin as the single twin's; five rows drawing from the one
    // supply line pull its pressure down a little more than one does, so it rises a little less.
    let (rise_array, rise_single) = (t.height_m[0] - 0.005, single.truth().height_m[0] - 0.005);
    assert!(
        rise_array <= rise_single && rise_array > 0.97 * rise_single,
        "array {rise_array} vs single {rise_single}"
    );
    assert!(t.line_pressure_pa < single.truth().line_pressure_pa);
    for row in 0..5 {
        assert!(t.height_m[row * 5] > 0.012, "open pin of row {row} did not rise");
        for col in 1..5 {
            let drift = (t.height_m[row * 5 + col] - 0.005).abs();
            assert!(drift < 1e-4, "sealed pin ({col}, {row}) moved {drift} m");
        }
    }
}

#[test]
fn pins_sharing_an_open_row_channel_exchange_oil() {
    let file = device();
    let mut twin = Twin::new(&file, 1, 2, 0).unwrap();
    twin.reset_all(0.020);
    // Valve closed, both adapters open: pushing pin 0 down raises pin 1 through the channel.
    twin.set_environment(
        PinCoord { x: 0, y: 0 },
        Environment::FingerForce {
            force: Profile::constant(0.5),
            start: 0.0,
        },
    )
    .unwrap();
    for _ in 0..1500 {
        twin.step(&array_commands(&[0.0], &[true, true]));
    }
    let t = twin.truth();
    assert!(t.height_m[0] < 0.015, "pushed pin {}", t.height_m[0]);
    assert!(t.height_m[1] > 0.025, "neighbour {}", t.height_m[1]);
    // Volume is conserved up to leakage: what one pin lost the other gained.
    let moved = (0.020 - t.height_m[0]) - (t.height_m[1] - 0.020);
    assert!(moved.abs() < 2e-3, "volume mismatch {moved}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    /// The matrix drive stays finite and physical for any duties and column patterns.
    #[test]
    fn any_matrix_drive_sequence_keeps_the_states_physical(
        plan in prop::collection::vec((prop::collection::vec(-1.0f64..=1.0, 3), prop::collection::vec(prop::bool::ANY, 3), 1u32..30), 1..8),
    ) {
        let file = device();
        let mut twin = Twin::new(&file, 3, 3, 1).unwrap();
        twin.reset_all(0.024);
        let stroke = twin.models()[0].stroke;
        for (duty, open, ticks) in plan {
            for _ in 0..ticks {
                twin.step(&array_commands(&duty, &open));
                let t = twin.truth();
                for i in 0..9 {
                    prop_assert!(t.height_m[i].is_finite() && t.p1_pa[i].is_finite() && t.velocity_m_per_s[i].is_finite());
                    prop_assert!((0.0..=stroke).contains(&t.height_m[i]));
                    prop_assert!(t.velocity_m_per_s[i].abs() < 2.0);
                    prop_assert!(t.p1_pa[i] >= twin.models()[i].vapour && t.p1_pa[i] < 2e6);
                }
            }
        }
    }
}
