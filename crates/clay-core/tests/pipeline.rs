//! The tick pipeline: a new stage is its own module plus one registration, and it changes
//! nothing but what it writes; commands reach the stages of their level; the supervisor has
//! the last word.

use clay_core::cell::CellCommand;
use clay_core::params::DeviceFile;
use clay_core::stage::Rejected;
use clay_core::surface::{Schedule, SurfaceCommand};
use clay_core::{Command, Commands, Pipeline, Sensors};

/// A supply stage as a later level would add it: it writes the inlet/outlet duties from the
/// heights it sees and registers a channel of its own. Nothing outside this module knows it.
mod supply_stage {
    use clay_core::stage::{ChannelHandle, Channels, NoCommand, Rejected, Stage, Tick};

    pub struct HoldLine {
        pub inlet: f64,
        demand: ChannelHandle,
    }

    impl HoldLine {
        pub fn new(inlet: f64, channels: &mut Channels) -> Self {
            Self {
                inlet,
                demand: channels.register("supply_demand_test", 0.0),
            }
        }
    }

    impl Stage for HoldLine {
        type Command = NoCommand;

        fn name(&self) -> &'static str {
            "hold-line"
        }

        fn accept(&mut self, command: &NoCommand) -> Result<(), Rejected> {
            match *command {}
        }

        fn update(&mut self, tick: &mut Tick<'_>) {
            tick.commands.supply_inlet_duty = self.inlet;
            tick.commands.supply_outlet_duty = 0.1;
            let demand = tick.channels.get_mut(self.demand);
            for (d, h) in demand.iter_mut().zip(&tick.sensors.heights_m) {
                *d = *h;
            }
        }
    }
}

fn file() -> DeviceFile {
    DeviceFile::gt_5x5()
}

/// Run `ticks` ticks of a display on synthetic sensors (pins creeping up towards the shape)
/// and return every tick's commands.
fn run(pipeline: &mut Pipeline, ticks: usize) -> Vec<Commands> {
    let (rows, cols) = (pipeline.rows(), pipeline.cols());
    for pin in 0..rows * cols {
        let c = Command::Surface(SurfaceCommand::DisplayTarget {
            pin,
            height: 0.005 + 0.002 * pin as f64,
        });
        pipeline.accept(&c).unwrap();
    }
    pipeline
        .accept(&Command::Surface(SurfaceCommand::Refresh {
            schedule: Schedule::Grouped,
        }))
        .unwrap();
    let mut sensors = Sensors::new(rows * cols);
    let mut out = Commands::safe(rows, cols);
    let mut all = Vec::new();
    for k in 0..ticks {
        sensors.time_s = k as f64 * 1e-3;
        for (i, h) in sensors.heights_m.iter_mut().enumerate() {
            *h = (k as f64 * 2.5e-4).min(0.005 + 0.002 * i as f64);
        }
        pipeline.update(&sensors, &mut out);
        all.push(out.clone());
    }
    all
}

#[test]
fn a_new_stage_is_one_registration_and_changes_only_what_it_writes() {
    let f = file();
    let mut plain = Pipeline::for_device(&f, 2, 3, 1e-3);
    let mut extended = Pipeline::for_device(&f, 2, 3, 1e-3);
    let stage = supply_stage::HoldLine::new(0.4, extended.channels_mut());
    extended.push(stage);
    let a = run(&mut plain, 400);
    let b = run(&mut extended, 400);
    for (k, (a, b)) in a.iter().zip(&b).enumerate() {
        assert_eq!(a.row_duty, b.row_duty, "tick {k}");
        assert_eq!(a.column_open, b.column_open, "tick {k}");
        assert_eq!((b.supply_inlet_duty, b.supply_outlet_duty), (0.4, 0.1), "tick {k}");
    }
    assert!(
        a.iter().any(|c| c.row_duty.iter().any(|&d| d != 0.0)),
        "the refresh drove rows"
    );
    // Its channel is recorded with the others, and theirs are unchanged.
    let names = |p: &Pipeline| p.channels().iter().map(|c| c.name.clone()).collect::<Vec<_>>();
    assert_eq!(names(&extended).last().map(String::as_str), Some("supply_demand_test"));
    for (x, y) in plain.channels().iter().zip(extended.channels()) {
        assert_eq!(x.name, y.name);
        assert!(x.values.iter().zip(&y.values).all(|(p, q)| p.to_bits() == q.to_bits()));
    }
    assert_eq!(extended.stage::<supply_stage::HoldLine>().map(|s| s.inlet), Some(0.4));
}

#[test]
fn the_supervisor_makes_an_out_of_range_supply_duty_safe() {
    let f = file();
    let mut p = Pipeline::for_device(&f, 1, 2, 1e-3);
    let stage = supply_stage::HoldLine::new(1.5, p.channels_mut());
    p.push(stage);
    let out = run(&mut p, 5);
    assert_eq!(p.faults(), 5);
    assert!(out.iter().all(|c| c == &Commands::safe(1, 2)));
}

#[test]
fn commands_reach_their_level_and_refusals_say_why() {
    let f = file();
    let mut open_loop = Pipeline::open_loop(2, 1);
    let surface = Command::Surface(SurfaceCommand::Refresh {
        schedule: Schedule::Grouped,
    });
    assert_eq!(open_loop.accept(&surface), Err(Rejected::Unsupported));
    let track = Command::Cell(CellCommand::Track {
        pin: 0,
        mode: clay_core::cell::ControlMode::Velocity,
        target: 0.01,
    });
    assert_eq!(open_loop.accept(&track), Err(Rejected::Unsupported));
    let mut full = Pipeline::for_device(&f, 2, 1, 1e-3);
    assert_eq!(full.accept(&track), Ok(()));
    let too_fast = Command::Cell(CellCommand::Track {
        pin: 0,
        mode: clay_core::cell::ControlMode::Velocity,
        target: 5.0,
    });
    let err = full.accept(&too_fast).unwrap_err();
    assert!(err.to_string().contains("velocity target (m/s) = 5"), "{err}");
    assert_eq!(
        full.accept(&Command::Cell(CellCommand::RowDuty { row: 2, duty: 0.1 })),
        Err(Rejected::OutOfBounds { index: 2, len: 2 })
    );
    assert_eq!(full.accept(&Command::StopAll), Ok(()));
}
