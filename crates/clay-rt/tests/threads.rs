//! The stack of a large array split over threads: the same bits whatever the thread count (that
//! it allocates nothing on the loop's thread with the workers running is in `no_alloc.rs`).

use clay_core::params::DeviceFile;
use clay_core::{PinCoord, Pipeline};
use clay_rt::{Runtime, SimDevice};
use clay_twin::{Environment, Profile, Twin};

mod common;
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
    let ridge = (0..rows * cols).map(|pin| 0.01 + 0.01 * ((pin % cols) as f64 / cols as f64));
    common::queue_display(&sender, ridge);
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
