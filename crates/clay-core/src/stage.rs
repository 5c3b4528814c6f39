//! The vocabulary every control level shares: the [`Stage`] trait the tick pipeline runs, the
//! typed [`Signals`] stages publish to each other, the recorded [`Channels`] with their
//! handles, loop-wide [`LoopEvent`]s and the [`Rejected`] error.
//!
//! This module is a leaf: it imports no level. Each level defines its own command type in its
//! own module; the pipeline (`crate::pipeline`) routes a command to the stages of its level.
//! See `docs/architecture.md` for one tick through the pipeline.

use crate::io::{Commands, Sensors};
use crate::parallel::ForkJoin;

/// Why a stage refused a command.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Rejected {
    /// The pin is out of service (disabled after a failed check); enable it first.
    #[error("pin {pin} is disabled (it failed its check); enable it again to command it")]
    Disabled {
        /// The pin's index.
        pin: usize,
    },
    /// The index is outside the device.
    #[error("index {index} is outside 0..{len}")]
    OutOfBounds {
        /// The index given.
        index: usize,
        /// How many there are.
        len: usize,
    },
    /// No stage of the pipeline takes this kind of command (its level is not in the loop, or
    /// this stage does not implement that command).
    #[error("no stage of this loop takes this command")]
    Unsupported,
    /// A push was asked for with no shape on display (nothing to push against the shape of).
    #[error("a push needs a shape on display; display one first")]
    NotDisplayed,
    /// A planned refresh was asked for with no plan given.
    #[error("a planned refresh needs its phases first (none was given since the last refresh)")]
    NoPlan,
    /// The value is NaN, infinite or outside its range.
    #[error("{what} = {value} is not allowed; it must be finite and in [{}, {}]", short(*.min, true), short(*.max, false))]
    OutOfRange {
        /// What the value is, with its unit.
        what: &'static str,
        /// The value given.
        value: f64,
        /// Smallest allowed.
        min: f64,
        /// Largest allowed.
        max: f64,
    },
}

/// A bound as a person reads it: six significant digits, no trailing zeros, rounded into the
/// allowed range (a lower bound `up`, an upper one down) so that no value it shows as allowed
/// is refused (a limit derived from the device file, 0.7217806999999998 N, reads 0.72178).
fn short(x: f64, up: bool) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let inside = |text: &str| {
        text.parse::<f64>()
            .is_ok_and(|shown| if up { shown >= x } else { shown <= x })
    };
    let magnitude = x.abs().log10().floor();
    let six = |v: f64| {
        if (-4.0..15.0).contains(&magnitude) {
            let decimals = (5.0 - magnitude).max(0.0) as usize;
            let text = format!("{v:.decimals$}");
            if text.contains('.') {
                text.trim_end_matches('0').trim_end_matches('.').to_owned()
            } else {
                text
            }
        } else {
            let text = format!("{v:.5e}");
            let (mantissa, exponent) = text.split_once('e').unwrap_or((&text, "0"));
            let mantissa = mantissa.trim_end_matches('0').trim_end_matches('.');
            format!("{mantissa}e{exponent}")
        }
    };
    let nearest = six(x);
    if inside(&nearest) {
        return nearest;
    }
    let scale = 10f64.powf(5.0 - magnitude);
    let inward = six(if up { (x * scale).ceil() } else { (x * scale).floor() } / scale);
    if inside(&inward) {
        inward
    } else {
        format!("{x}")
    }
}

/// `value` if it is finite and in `[min, max]`, else the rejection that names `what`.
pub fn finite_in(what: &'static str, value: f64, min: f64, max: f64) -> Result<f64, Rejected> {
    if value.is_finite() && (min..=max).contains(&value) {
        Ok(value)
    } else {
        Err(Rejected::OutOfRange { what, value, min, max })
    }
}

/// `index` if it is below `len`, else the rejection that says so.
pub fn check_index(index: usize, len: usize) -> Result<usize, Rejected> {
    if index < len {
        Ok(index)
    } else {
        Err(Rejected::OutOfBounds { index, len })
    }
}

/// Events every stage hears, whatever its level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopEvent {
    /// Stop everything: every level idle, every row valve closed.
    StopAll,
    /// The device was put at rest at new heights: restart every estimate from the next
    /// measured heights.
    Reset,
    /// A command of the cell level took direct control of valves or pins (raw duty, column
    /// state, a tracked pin): a higher level's task on the surface is over.
    DirectControl,
}

/// The command type of a stage that takes none.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoCommand {}

/// A named per-pin signal, recorded every tick and shown in the telemetry.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    /// Column name in recordings, with its unit.
    pub name: String,
    /// One value per pin.
    pub values: Vec<f64>,
}

/// Handle of a registered channel: an index, so that no tick looks a name up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelHandle(usize);

impl ChannelHandle {
    /// Its place in the registry (registration order).
    pub(crate) fn index(self) -> usize {
        self.0
    }
}

/// The recorded per-pin channels of a pipeline, registered once when the stages are built.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Channels {
    pins: usize,
    channels: Vec<Channel>,
}

impl Channels {
    /// An empty registry for `pins` pins.
    pub fn new(pins: usize) -> Self {
        Self {
            pins,
            channels: Vec::new(),
        }
    }

    /// Register a channel of `name` (with its unit), every pin starting at `initial`.
    pub fn register(&mut self, name: impl Into<String>, initial: f64) -> ChannelHandle {
        self.channels.push(Channel {
            name: name.into(),
            values: vec![initial; self.pins],
        });
        ChannelHandle(self.channels.len() - 1)
    }

    /// The values of a channel.
    pub fn get(&self, handle: ChannelHandle) -> &[f64] {
        &self.channels[handle.0].values
    }

    /// The values of a channel, to write.
    pub fn get_mut(&mut self, handle: ChannelHandle) -> &mut [f64] {
        &mut self.channels[handle.0].values
    }

    /// The values of `N` distinct channels at once, to write (a stage filling several in one
    /// loop over its pins).
    ///
    /// # Panics
    ///
    /// If a handle repeats (a stage's handles are fixed when it is built: any test finds it).
    pub fn get_many_mut<const N: usize>(&mut self, handles: [ChannelHandle; N]) -> [&mut [f64]; N] {
        let mut found: [Option<&mut [f64]>; N] = [const { None }; N];
        for (index, channel) in self.channels.iter_mut().enumerate() {
            if let Some(k) = handles.iter().position(|h| h.0 == index) {
                found[k] = Some(&mut channel.values);
            }
        }
        found.map(|values| values.expect("distinct channel handles"))
    }

    /// `count` channels registered one after another from `first` (a stage's own), to write
    /// together.
    pub fn span_mut(&mut self, first: ChannelHandle, count: usize) -> &mut [Channel] {
        &mut self.channels[first.0..first.0 + count]
    }

    /// Every channel, in registration order.
    pub fn as_slice(&self) -> &[Channel] {
        &self.channels
    }

    /// The handle of the channel called `name`, if any (for setup code, never in a tick).
    pub fn find(&self, name: &str) -> Option<ChannelHandle> {
        self.channels.iter().position(|c| c.name == name).map(ChannelHandle)
    }
}

/// Typed per-tick signals that stages publish for the stages after them. Sized once; every
/// tick overwrites them in place.
#[derive(Debug, Clone, PartialEq)]
pub struct Signals {
    /// Rows of the device.
    pub rows: usize,
    /// Columns of the device.
    pub cols: usize,
    /// The duty each pin got from the valves on the last tick: its row's duty if its column
    /// was open, 0 if sealed (the commands finally sent, after every stage and the supervisor).
    pub applied_duty: Vec<f64>,
    /// Whether each pin's column was open on the last tick.
    pub connected: Vec<bool>,
    /// The velocity estimate the controllers use, m/s (published by the estimate stage).
    pub velocity: Vec<f64>,
    /// Force of the environment on each pin from the preferred force observer, N, positive
    /// pushing down (published by the estimate stage).
    pub force: Vec<f64>,
    /// Whether [`Signals::force`] is valid on each pin.
    pub force_valid: Vec<bool>,
    /// Pins of the hot area (published by the surface stage).
    pub hot: Vec<bool>,
    /// Whether any pin is in the hot area: the array is touched (published with
    /// [`Signals::hot`]).
    pub touched: bool,
    /// Pins the surface stage takes a finger to be on: the hot area's and the light touches'
    /// (published with [`Signals::hot`]).
    pub touch_sensed: Vec<bool>,
    /// The surface's target height of each pin, m; NaN where no shape is shown.
    pub display_target: Vec<f64>,
    /// The supply line's pressure as the supply stage filtered it, Pa gauge (NaN without a
    /// supply stage); from the last tick for the stages before it.
    pub line_pressure_pa: f64,
    /// The supply line's setpoint, Pa gauge (NaN while the line is on its regulator).
    pub supply_target_pa: f64,
    /// A pressure a stage asks of the supply line this tick (the haptic stage's impedance, the
    /// surface stage's push), Pa gauge (NaN: none; the pipeline clears it before each tick).
    /// While finite it overrides any supply profile; the supply stage clamps it to what holds
    /// the pins and what the pump gives.
    pub supply_request_pa: f64,
    /// Whether [`Signals::supply_request_pa`] is to be regulated with the thesis' law (else
    /// the model-based one).
    pub supply_request_thesis: bool,
    /// New rest heights the haptic stage gives the displayed shape (a moulded or yielded pin),
    /// m; NaN where unchanged. The surface stage adopts them on the next tick.
    pub moulded_target: Vec<f64>,
    /// Whether the supply line has stayed under the holding pressure while fed: the pump is
    /// lost (set by the supervisor).
    pub supply_lost: bool,
    /// Whether the supply stage holds the line sealed after a lost pump (set by it; the
    /// supervisor keeps reporting the loss meanwhile).
    pub supply_loss_held: bool,
    /// Whether the supply's valves are driven directly (bench tests): the pump watch stands
    /// down, since a vented line with its inlet open is then what was asked.
    pub supply_open_loop: bool,
    /// Whether a stage already wrote this tick's row duties and column states and owns them
    /// (the surface while it refreshes, holds a shape or serves a hot area): the cell
    /// controllers after it leave them alone.
    pub valves_owned: bool,
    /// Whether the surface started a maintenance pass on a displayed shape this tick.
    pub maintenance_started: bool,
    /// Whether the surface stage ended a push on this tick because it could not go on (the
    /// pump lost, or the line not at the push's pressure in time).
    pub push_failed: bool,
    /// Pins taken out of service ([`crate::pipeline::Command::PinEnabled`]): every level
    /// leaves them out (set between ticks, never by a stage).
    pub disabled: Vec<bool>,
    /// Whether the haptic mode in force asks the surface's hold to seal a hot pin the line
    /// cannot hold (the rigid mode; published by the haptic stage, from the last tick for the
    /// surface stage).
    pub seal_overpushed: bool,
}

impl Signals {
    /// Signals of a `rows × cols` device, every pin at rest and connected.
    pub fn new(rows: usize, cols: usize) -> Self {
        let pins = rows * cols;
        Self {
            rows,
            cols,
            applied_duty: vec![0.0; pins],
            connected: vec![true; pins],
            velocity: vec![0.0; pins],
            force: vec![0.0; pins],
            force_valid: vec![false; pins],
            hot: vec![false; pins],
            touched: false,
            touch_sensed: vec![false; pins],
            display_target: vec![f64::NAN; pins],
            line_pressure_pa: f64::NAN,
            supply_target_pa: f64::NAN,
            supply_request_pa: f64::NAN,
            supply_request_thesis: false,
            moulded_target: vec![f64::NAN; pins],
            supply_lost: false,
            supply_loss_held: false,
            supply_open_loop: false,
            valves_owned: false,
            maintenance_started: false,
            push_failed: false,
            disabled: vec![false; pins],
            seal_overpushed: false,
        }
    }

    /// Note the commands finally sent this tick, for the next tick's estimators. No allocation.
    pub fn note_applied(&mut self, commands: &Commands) {
        let cols = self.cols.max(1);
        // Row by row: no division per pin.
        let rows = self.applied_duty.chunks_mut(cols).zip(self.connected.chunks_mut(cols));
        for (r, (applied_row, connected_row)) in rows.enumerate() {
            let duty = commands.row_duty.get(r).copied().unwrap_or(0.0);
            for (c, (applied, connected)) in applied_row.iter_mut().zip(connected_row).enumerate() {
                let open = commands.column_open.get(c).copied().unwrap_or(false);
                *applied = if open { duty } else { 0.0 };
                *connected = open;
            }
        }
    }
}

/// What a stage sees and writes in one tick.
pub struct Tick<'a> {
    /// This tick's sensors.
    pub sensors: &'a Sensors,
    /// What earlier stages published this tick (and the applied commands of the last one).
    pub signals: &'a mut Signals,
    /// The recorded channels; a stage writes those it registered.
    pub channels: &'a mut Channels,
    /// This tick's commands, written stage by stage.
    pub commands: &'a mut Commands,
    /// The threads a stage may split its blocks of rows over
    /// ([`crate::parallel::ForkJoin::for_each_mut`]).
    pub pool: &'a ForkJoin,
}

/// One stage of the tick pipeline. `update` runs every tick and must not allocate, lock,
/// block or panic.
pub trait Stage: Send {
    /// The commands of this stage's level ([`NoCommand`] if it takes none).
    type Command: Copy + 'static;
    /// Short name, for errors and docs.
    fn name(&self) -> &'static str;
    /// Take a command of this stage's level (between ticks, on the loop thread). A stage that
    /// does not implement one of its level's commands says [`Rejected::Unsupported`].
    fn accept(&mut self, command: &Self::Command) -> Result<(), Rejected>;
    /// Hear a loop-wide event.
    fn on_event(&mut self, _event: LoopEvent) {}
    /// Take new values for one pin's model ([`crate::pipeline::Command::RecalibratePin`]):
    /// a stage that holds a model of the pin updates it (between ticks).
    fn on_recalibrate(&mut self, _values: &crate::cell::tracking::PinRecalibration) {}
    /// This tick: read the sensors and earlier stages' signals, publish, write commands.
    fn update(&mut self, tick: &mut Tick<'_>);
    /// Whether the stage is in the middle of a task (a surface refresh) that the API level may
    /// want to wait for.
    fn busy(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rejection_reads_its_bounds_as_a_person_would() {
        let text = |min: f64, max: f64| finite_in("push force (N)", f64::NAN, min, max).unwrap_err().to_string();
        assert_eq!(
            text(0.0, 0.7217806999999998),
            "push force (N) = NaN is not allowed; it must be finite and in [0, 0.72178]"
        );
        assert!(text(1.0, 3000.0).ends_with("[1, 3000]"), "{}", text(1.0, 3000.0));
        assert!(text(0.0, 0.048).ends_with("[0, 0.048]"));
        assert!(text(-1.0, 1.0).ends_with("[-1, 1]"));
        assert!(text(82700.0, 172400.0).ends_with("[82700, 172400]"));
        assert!(text(2.5e-6, 1e20).ends_with("[2.5e-6, 1e20]"), "{}", text(2.5e-6, 1e20));
        // Rounded inward: the shown range holds only allowed values.
        assert!(text(0.1234567, 0.2345678).ends_with("[0.123457, 0.234567]"));
        assert!(text(-0.7217806999999998, 0.29).ends_with("[-0.72178, 0.29]"));
        assert!(text(1.0000004e-5, 1.2345678e20).ends_with("[1.00001e-5, 1.23456e20]"));
    }
}
