//! The tracking stage: each pin's friction, leakage and sensor zero re-estimated from ordinary
//! use, and judged against the band its calibration gives it.
//!
//! Nothing here drives a valve: the stage watches what the loop does anyway.
//!
//! * **Leakage** — a pin sealed and left alone sinks at `A1·v = −L·(p_rest − p_return)` (the
//!   calibration's leak test, here on every shape the device holds): the slope of its height over
//!   windows of [`LEAK_WINDOW_S`], begun [`LEAK_SKIP_S`] after the seal (its transient).
//! * **Friction** — while a pin moves alone on its row valve (one column open: the observers
//!   model a valve feeding one pin) and nothing touches it, the force
//!   observer (whose model carries the calibrated friction) reads the friction the model lacks:
//!   `F̂·sign(v) = Δf_c` (plus a viscous part at the speed it moved). The tracked friction is the
//!   calibrated one plus that mean.
//! * **Sensor zero** — a pin driven down into its bottom stop and standing still there reads its
//!   zero's shift (the readings are already corrected by the calibrated zero).
//!
//! Each window or stop episode is one measurement of its quantity; a pin's tracked value is an
//! exponentially forgetting mean of its measurements ([`TRACK_FORGETTING`]), with a standard
//! error from their scatter. A quantity *drifts* once its tracked value lies outside its band —
//! the calibrated value ± the larger of [`BAND_SIGMAS`] standard errors of the calibration and a
//! floor of its own — by more than two of the tracking's standard errors; it is back in band
//! once inside it. A unit with no calibration has no band (infinite standard errors): its values
//! are tracked and never judged.
//!
//! One pin in [`STRIDE`] is judged per tick (more past 2,500 pins, up to four times that from
//! 10,000), in turn,
//! each sample standing for the ticks in between: what is tracked moves over seconds.

use crate::params::DeviceFile;
use crate::physics::PinModel;
use crate::stage::{ChannelHandle, Channels, LoopEvent, NoCommand, Rejected, Stage, Tick};

/// Pins between two judged on one tick (at up to 2,500 pins; four times at most beyond).
pub const STRIDE: usize = 4;
/// Time a sealed pin is left before its leak window opens, s (the seal's transient).
pub const LEAK_SKIP_S: f64 = 2.0;
/// Length of one leak window, s: at the gt-5x5's nominal leak a pin sinks a third of a sensor
/// count in it, which the fit resolves through the sensor's noise.
pub const LEAK_WINDOW_S: f64 = 10.0;
/// Shortest window that counts when the seal ends early, s.
pub const LEAK_MIN_S: f64 = 5.0;
/// Clearance from either stop within which nothing but the zero is tracked, m.
pub const STOP_CLEARANCE_M: f64 = 3e-3;
/// Slowest speed at which the friction is read, m/s (below, the friction's smoothing and the
/// dead band blur it).
pub const FRICTION_MIN_SPEED_M_PER_S: f64 = 5e-3;
/// Time after the loop starts (or its estimates are reset) before friction is read, s: the
/// observers' chamber states are still converging.
pub const FRICTION_WARMUP_S: f64 = 1.0;
/// Time a pin must have been moving clear of the stops, its estimate valid, before its friction
/// is read, s: the observer's estimate lags the start of a motion, and a pin lifting off its
/// bottom stop brings the estimate it held there (not valid on the stop) into the stroke, where
/// it re-converges over some 0.1 s.
pub const FRICTION_SETTLE_S: f64 = 0.1;
/// A friction window whose samples scatter more than this is a transient, not a steady motion,
/// and is dropped, N.
pub const FRICTION_MAX_SCATTER_N: f64 = 0.05;
/// Judged samples of motion in one friction measurement.
pub const FRICTION_SAMPLES: u32 = 32;
/// Largest duty (signed, down) at which a still pin is taken to stand on its bottom stop.
pub const ZERO_DUTY: f64 = -0.3;
/// Time a pin driven down must stand still before its reading counts as the stop's, s, and
/// the time after which one stop measurement is taken.
pub const ZERO_SETTLE_S: f64 = 0.05;
/// See [`ZERO_SETTLE_S`].
pub const ZERO_EPISODE_S: f64 = 0.2;
/// Forgetting factor of the tracked means, per measurement (about the last five count).
pub const TRACK_FORGETTING: f64 = 0.8;
/// Measurements a quantity needs before it is judged.
pub const MIN_MEASUREMENTS: u32 = 2;
/// Standard errors of the calibration a band spans on either side of its value.
pub const BAND_SIGMAS: f64 = 3.0;
/// The friction band's floor: this fraction of the calibrated friction, or
/// [`FRICTION_BAND_MIN_N`] if more.
pub const FRICTION_BAND_REL: f64 = 0.3;
/// See [`FRICTION_BAND_REL`], N.
pub const FRICTION_BAND_MIN_N: f64 = 0.01;
/// The leak band's floor: this fraction of the calibrated leak (a leak moves with the oil's
/// temperature), or [`LEAK_BAND_MIN`] if more.
pub const LEAK_BAND_REL: f64 = 0.5;
/// See [`LEAK_BAND_REL`], m³/(Pa·s).
pub const LEAK_BAND_MIN: f64 = 1e-15;
/// The zero band's floor, sensor counts.
pub const ZERO_BAND_MIN_COUNTS: f64 = 1.0;

/// Bits of the `model_drift` channel: which of a pin's tracked quantities left its band.
pub mod drift {
    /// The leakage.
    pub const LEAKAGE: u8 = 1;
    /// The Coulomb friction.
    pub const FRICTION: u8 = 2;
    /// The sensor's zero.
    pub const SENSOR_ZERO: u8 = 4;
}

/// New values for one pin's model, taken while the device runs (NaN: unchanged): what the
/// tracking measured, or another identification's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinRecalibration {
    /// Pin index (row-major).
    pub pin: usize,
    /// Coulomb friction, N.
    pub coulomb_n: f64,
    /// Leakage past the piston, m³/(Pa·s).
    pub leakage_m3_per_pa_s: f64,
    /// The sensor's reading on the bottom stop, counts.
    pub sensor_zero_count: f64,
}

impl PinRecalibration {
    /// Whether it changes nothing (every value NaN).
    pub fn is_empty(&self) -> bool {
        [self.coulomb_n, self.leakage_m3_per_pa_s, self.sensor_zero_count]
            .iter()
            .all(|v| v.is_nan())
    }

    /// The first value out of its physical range (finite and, for the zero, within the ADC's
    /// `full_scale` counts), named with its range.
    pub fn check(&self, full_scale: f64) -> Result<(), Rejected> {
        for (what, value, min, max) in [
            ("Coulomb friction (N)", self.coulomb_n, 0.0, 100.0),
            ("leakage (m³/(Pa·s))", self.leakage_m3_per_pa_s, 0.0, 1e-9),
            ("sensor zero (counts)", self.sensor_zero_count, 0.0, full_scale),
        ] {
            let given = !value.is_nan();
            if given && !(min..=max).contains(&value) {
                return Err(Rejected::OutOfRange { what, value, min, max });
            }
        }
        Ok(())
    }
}

/// One quantity of every pin as the controllers hold it: the value and the half-width of its
/// band (infinite where the unit is not calibrated).
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    /// The calibrated value of each pin (SI, or counts for the zero).
    pub value: Vec<f64>,
    /// Half the band's width about it.
    pub half_width: Vec<f64>,
}

/// The bands of a device's pins: what the tracking judges against.
#[derive(Debug, Clone, PartialEq)]
pub struct Bands {
    /// Coulomb friction, N.
    pub friction_n: Band,
    /// Leakage, m³/(Pa·s).
    pub leakage_m3_per_pa_s: Band,
    /// The sensor's reading on the bottom stop, counts.
    pub sensor_zero_count: Band,
}

impl Bands {
    /// Move pin `r.pin`'s bands onto its new values (the leak's and the friction's relative
    /// floors follow their values; the widths from the calibration's standard errors stay).
    pub fn apply(&mut self, r: &PinRecalibration) {
        let i = r.pin;
        for (band, value) in [
            (&mut self.friction_n, r.coulomb_n),
            (&mut self.leakage_m3_per_pa_s, r.leakage_m3_per_pa_s),
            (&mut self.sensor_zero_count, r.sensor_zero_count),
        ] {
            if value.is_finite() && i < band.value.len() {
                band.value[i] = value;
            }
        }
        for (band, rel, value) in [
            (&mut self.leakage_m3_per_pa_s, LEAK_BAND_REL, r.leakage_m3_per_pa_s),
            (&mut self.friction_n, FRICTION_BAND_REL, r.coulomb_n),
        ] {
            if let (true, Some(width)) = (value.is_finite(), band.half_width.get_mut(i)) {
                if width.is_finite() {
                    *width = width.max(rel * value);
                }
            }
        }
    }

    /// The bands of the first `pins` pins of a device file (its calibration's values and
    /// standard errors; the nominal values and no band without one).
    pub fn for_device(file: &DeviceFile, pins: usize) -> Self {
        let cal = file.calibration.as_ref();
        let stderr = |list: Option<&Vec<f64>>, i: usize| list.and_then(|l| l.get(i).copied()).unwrap_or(f64::INFINITY);
        let band = |value: f64, err: f64, rel: f64, floor: f64| (BAND_SIGMAS * err).max(rel * value.abs()).max(floor);
        let (mut friction, mut leak, mut zero) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..pins {
            let model = PinModel::calibrated(file, i);
            let fc_err = stderr(cal.map(|c| &c.coulomb_friction_n_stderr), i);
            friction.push((
                model.coulomb,
                band(model.coulomb, fc_err, FRICTION_BAND_REL, FRICTION_BAND_MIN_N),
            ));
            let l_err = stderr(cal.map(|c| &c.leakage_m3_per_pa_s_stderr), i);
            leak.push((model.leakage, band(model.leakage, l_err, LEAK_BAND_REL, LEAK_BAND_MIN)));
            let z = cal
                .and_then(|c| c.sensor_zero_count.get(i).copied())
                .unwrap_or(file.sensor.zero_count);
            let z_err = stderr(cal.map(|c| &c.sensor_zero_count_stderr), i);
            zero.push((z, band(0.0, z_err, 0.0, ZERO_BAND_MIN_COUNTS)));
        }
        let split = |v: Vec<(f64, f64)>| Band {
            value: v.iter().map(|p| p.0).collect(),
            half_width: v
                .iter()
                .map(|p| if p.1.is_finite() { p.1 } else { f64::INFINITY })
                .collect(),
        };
        Self {
            friction_n: split(friction),
            leakage_m3_per_pa_s: split(leak),
            sensor_zero_count: split(zero),
        }
    }
}

/// An exponentially forgetting mean of one quantity's measurements on every pin, with the
/// scatter that gives its standard error.
#[derive(Debug, Clone)]
struct Tracked {
    /// Forgetting count of the measurements (the mean's weight).
    count: Vec<f64>,
    /// Measurements folded since the pin's tracking (re)started.
    folds: Vec<u32>,
    mean: Vec<f64>,
    /// Forgetting sum of squared deviations.
    spread: Vec<f64>,
    /// Forgetting mean of the measurements' own variances (a floor under the scatter).
    own_var: Vec<f64>,
}

impl Tracked {
    fn new(pins: usize) -> Self {
        Self {
            count: vec![0.0; pins],
            folds: vec![0; pins],
            mean: vec![f64::NAN; pins],
            spread: vec![0.0; pins],
            own_var: vec![0.0; pins],
        }
    }

    /// Fold one measurement `x` (with its own standard error) of pin `i`.
    fn fold(&mut self, i: usize, x: f64, err: f64) {
        if !x.is_finite() {
            return;
        }
        let n = TRACK_FORGETTING * self.count[i] + 1.0;
        let old = if self.count[i] > 0.0 { self.mean[i] } else { x };
        let d = x - old;
        let mean = old + d / n;
        self.spread[i] = TRACK_FORGETTING * self.spread[i] + d * (x - mean);
        self.own_var[i] += (err * err - self.own_var[i]) / n;
        self.count[i] = n;
        self.folds[i] = self.folds[i].saturating_add(1);
        self.mean[i] = mean;
    }

    /// Standard error of pin `i`'s tracked mean.
    fn stderr(&self, i: usize) -> f64 {
        let n = self.count[i];
        if n <= 1.0 {
            return f64::INFINITY;
        }
        (self.spread[i] / (n - 1.0)).max(self.own_var[i]).sqrt() / n.sqrt()
    }

    fn clear(&mut self, i: usize) {
        self.count[i] = 0.0;
        self.folds[i] = 0;
        self.mean[i] = f64::NAN;
        self.spread[i] = 0.0;
        self.own_var[i] = 0.0;
    }
}

/// A least-squares line through `(t, h)` samples, accumulated (heights relative to the first).
#[derive(Debug, Clone, Copy, Default)]
struct LineSums {
    n: f64,
    t: f64,
    h: f64,
    tt: f64,
    th: f64,
    hh: f64,
    h0: f64,
    t0: f64,
}

impl LineSums {
    fn add(&mut self, t: f64, h: f64) {
        if self.n == 0.0 {
            self.h0 = h;
            self.t0 = t;
        }
        let (t, h) = (t - self.t0, h - self.h0);
        self.n += 1.0;
        self.t += t;
        self.h += h;
        self.tt += t * t;
        self.th += t * h;
        self.hh += h * h;
    }

    /// Time the samples span, s.
    fn span(&self, now: f64) -> f64 {
        if self.n == 0.0 {
            0.0
        } else {
            now - self.t0
        }
    }

    /// The slope and its standard error (NaN with fewer than 10 samples).
    fn slope(&self) -> (f64, f64) {
        let n = self.n;
        let stt = self.tt - self.t * self.t / n;
        if n < 10.0 || stt <= 0.0 {
            return (f64::NAN, f64::NAN);
        }
        let sth = self.th - self.t * self.h / n;
        let shh = self.hh - self.h * self.h / n;
        let slope = sth / stt;
        let residual = ((shh - slope * sth) / (n - 2.0)).max(0.0);
        (slope, (residual / stt).sqrt())
    }
}

/// Per-pin leak watch: how long the pin has been sealed and alone, and its window's line.
#[derive(Debug, Clone, Copy, Default)]
struct LeakWatch {
    sealed_s: f64,
    line: LineSums,
}

/// Per-pin friction window: the sum of `F̂·sign(v)` and of its square over its samples.
#[derive(Debug, Clone, Copy, Default)]
struct FrictionWindow {
    /// How long the pin has been moving alone, s.
    moving_s: f64,
    n: u32,
    sum: f64,
    squares: f64,
}

/// Per-pin stop watch: the reading it stands at, since when, and the readings after settling.
#[derive(Debug, Clone, Copy, Default)]
struct StopWatch {
    reference: f64,
    still_s: f64,
    n: f64,
    sum: f64,
    squares: f64,
}

/// The tracking stage (see the module's docs). Publishes `tracked_friction_n`,
/// `tracked_leakage_m3_per_pa_s`, `tracked_sensor_zero_count` (NaN until measured) and
/// `model_drift` (the [`drift`] bits).
pub struct TrackingStage {
    bands: Bands,
    stroke: f64,
    resolution: f64,
    dt: f64,
    /// `A1/(p_rest − p_return)` of the nominal pin: a sink speed into a leakage.
    leak_per_speed: f64,
    phase: usize,
    /// Time until friction is read again, s ([`FRICTION_WARMUP_S`]).
    warmup_s: f64,
    leak: Vec<LeakWatch>,
    friction: Vec<FrictionWindow>,
    stop: Vec<StopWatch>,
    leak_track: Tracked,
    friction_track: Tracked,
    zero_track: Tracked,
    drifted: Vec<u8>,
    /// Pins recalibrated since the last tick, whose channels the next tick writes afresh
    /// (room for every pin reserved: taking one never allocates).
    republish: Vec<usize>,
    friction_channel: ChannelHandle,
    leak_channel: ChannelHandle,
    zero_channel: ChannelHandle,
    drift_channel: ChannelHandle,
}

impl TrackingStage {
    /// The stage for a `pins`-pin device of `file` ticking every `dt` s, registering its
    /// channels.
    pub fn new(file: &DeviceFile, pins: usize, dt: f64, channels: &mut Channels) -> Self {
        let p = &file.pin;
        let rest = (file.supply.return_pressure_pa * p.top_area_m2 + p.mass_kg * p.gravity_m_per_s2) / p.bottom_area_m2;
        Self {
            bands: Bands::for_device(file, pins),
            stroke: p.stroke_m,
            resolution: file.sensor.resolution_m,
            dt,
            leak_per_speed: p.bottom_area_m2 / (rest - file.supply.return_pressure_pa),
            phase: 0,
            warmup_s: FRICTION_WARMUP_S,
            leak: vec![LeakWatch::default(); pins],
            friction: vec![FrictionWindow::default(); pins],
            stop: vec![StopWatch::default(); pins],
            leak_track: Tracked::new(pins),
            friction_track: Tracked::new(pins),
            zero_track: Tracked::new(pins),
            drifted: vec![0; pins],
            republish: Vec::with_capacity(pins),
            friction_channel: channels.register("tracked_friction_n", f64::NAN),
            leak_channel: channels.register("tracked_leakage_m3_per_pa_s", f64::NAN),
            zero_channel: channels.register("tracked_sensor_zero_count", f64::NAN),
            drift_channel: channels.register("model_drift", 0.0),
        }
    }

    /// The bands the stage judges against.
    pub fn bands(&self) -> &Bands {
        &self.bands
    }

    /// Whether `tracked` (± `err`) has left `band` of pin `i`, given the bit `was` it had: out
    /// once past the band by two standard errors, back once inside it.
    fn judge(band: &Band, i: usize, tracked: f64, err: f64, count: u32, was: bool) -> bool {
        if count < MIN_MEASUREMENTS || !tracked.is_finite() {
            return false;
        }
        let off = (tracked - band.value[i]).abs();
        let half = band.half_width[i];
        if was {
            off > half
        } else {
            off > half + 2.0 * err
        }
    }

    /// Re-judge pin `i` and publish its values.
    fn publish(&mut self, i: usize, channels: &mut Channels) {
        let b = &self.bands;
        let mut bits = 0;
        let was = |bit: u8| self.drifted[i] & bit != 0;
        let (t, c) = (&self.leak_track, drift::LEAKAGE);
        if Self::judge(&b.leakage_m3_per_pa_s, i, t.mean[i], t.stderr(i), t.folds[i], was(c)) {
            bits |= c;
        }
        let (t, c) = (&self.friction_track, drift::FRICTION);
        let friction = b.friction_n.value[i] + t.mean[i];
        if Self::judge(&b.friction_n, i, friction, t.stderr(i), t.folds[i], was(c)) {
            bits |= c;
        }
        let (t, c) = (&self.zero_track, drift::SENSOR_ZERO);
        let zero = b.sensor_zero_count.value[i] + t.mean[i];
        if Self::judge(&b.sensor_zero_count, i, zero, t.stderr(i), t.folds[i], was(c)) {
            bits |= c;
        }
        self.drifted[i] = bits;
        let [f, l, z, d] = channels.get_many_mut([
            self.friction_channel,
            self.leak_channel,
            self.zero_channel,
            self.drift_channel,
        ]);
        f[i] = friction;
        l[i] = self.leak_track.mean[i];
        z[i] = zero;
        d[i] = f64::from(bits);
    }

    /// Forget pin `i`'s open windows (not its tracked values).
    fn interrupt(&mut self, i: usize) {
        self.leak[i] = LeakWatch::default();
        self.friction[i] = FrictionWindow::default();
        self.stop[i] = StopWatch::default();
    }

    /// Start pin `r.pin`'s tracking afresh for the quantities `r` gives (it was recalibrated):
    /// its windows, and the tracked values and drift bits of those quantities.
    fn restart(&mut self, r: &PinRecalibration) {
        let i = r.pin;
        self.interrupt(i);
        for (value, track, bit) in [
            (r.leakage_m3_per_pa_s, &mut self.leak_track, drift::LEAKAGE),
            (r.coulomb_n, &mut self.friction_track, drift::FRICTION),
            (r.sensor_zero_count, &mut self.zero_track, drift::SENSOR_ZERO),
        ] {
            if value.is_finite() {
                track.clear(i);
                self.drifted[i] &= !bit;
            }
        }
    }

    /// One judged sample of pin `i`, standing for `step` seconds; returns whether a measurement
    /// was folded.
    fn sample(&mut self, i: usize, step: f64, alone: bool, tick: &Tick<'_>) -> bool {
        let s = &*tick.signals;
        let h = tick.sensors.heights_m[i];
        let now = tick.sensors.time_s;
        if s.disabled[i] || s.hot[i] || s.touch_sensed[i] || !h.is_finite() {
            self.interrupt(i);
            return false;
        }
        let clear_of_stops = h > STOP_CLEARANCE_M && h < self.stroke - STOP_CLEARANCE_M;
        let mut folded = false;
        // The leak: sealed, alone, clear of the stops.
        let watch = &mut self.leak[i];
        if !s.connected[i] && clear_of_stops {
            watch.sealed_s += step;
            if watch.sealed_s > LEAK_SKIP_S {
                watch.line.add(now, h);
            }
        }
        let ended = s.connected[i] || !clear_of_stops;
        let span = watch.line.span(now);
        if span >= LEAK_WINDOW_S || (ended && span >= LEAK_MIN_S) {
            let (slope, err) = watch.line.slope();
            // A sinking pin leaks; a rising sealed pin is pushed from below by nothing a leak
            // explains (the line's pressure through a closed valve): it is read as no leak.
            self.leak_track
                .fold(i, (-slope).max(0.0) * self.leak_per_speed, err * self.leak_per_speed);
            watch.line = LineSums::default();
            folded = true;
        }
        if ended {
            *watch = LeakWatch::default();
        }
        // The friction: moving with the column open, clear of the stops, the estimate valid.
        let v = s.velocity[i];
        let w = &mut self.friction[i];
        if alone && s.connected[i] && clear_of_stops && s.force_valid[i] && v.abs() >= FRICTION_MIN_SPEED_M_PER_S {
            w.moving_s += step;
        } else {
            // A window gathers samples of steady motion, over as many moves as it takes (a
            // refresh move is often shorter than a window): only the settling starts afresh.
            w.moving_s = 0.0;
        }
        if w.moving_s > FRICTION_SETTLE_S {
            let x = s.force[i] * v.signum();
            w.n += 1;
            w.sum += x;
            w.squares += x * x;
            if w.n >= FRICTION_SAMPLES {
                let n = f64::from(w.n);
                let mean = w.sum / n;
                // Consecutive samples are correlated (the estimate is filtered over tens of
                // ms): an eighth of them count as independent.
                let var = (w.squares / n - mean * mean).max(0.0);
                if var <= FRICTION_MAX_SCATTER_N * FRICTION_MAX_SCATTER_N {
                    self.friction_track.fold(i, mean, (var / (n / 8.0)).sqrt());
                    folded = true;
                }
                *w = FrictionWindow {
                    moving_s: w.moving_s,
                    ..FrictionWindow::default()
                };
            }
        }
        // The zero: driven down, standing still near the bottom.
        let stop = &mut self.stop[i];
        let driven_down = s.connected[i] && s.applied_duty[i] <= ZERO_DUTY;
        if driven_down && h < STOP_CLEARANCE_M {
            if stop.still_s == 0.0 || (h - stop.reference).abs() > 1.01 * self.resolution {
                *stop = StopWatch {
                    reference: h,
                    still_s: step,
                    ..StopWatch::default()
                };
            } else {
                stop.still_s += step;
                if stop.still_s > ZERO_SETTLE_S {
                    stop.n += 1.0;
                    stop.sum += h;
                    stop.squares += h * h;
                }
                if stop.still_s >= ZERO_EPISODE_S && stop.n >= 3.0 {
                    let mean = stop.sum / stop.n;
                    let var = (stop.squares / stop.n - mean * mean).max(0.0);
                    // The readings are corrected by the calibrated zero: what they show on the
                    // stop is its shift, in counts.
                    let floor = 0.05 * self.resolution;
                    let err = (var / stop.n).sqrt().max(floor);
                    self.zero_track.fold(i, mean / self.resolution, err / self.resolution);
                    *stop = StopWatch::default();
                    folded = true;
                }
            }
        } else {
            *stop = StopWatch::default();
        }
        folded
    }
}

impl Stage for TrackingStage {
    type Command = NoCommand;

    fn name(&self) -> &'static str {
        "tracking"
    }

    fn accept(&mut self, command: &NoCommand) -> Result<(), Rejected> {
        match *command {}
    }

    fn on_recalibrate(&mut self, r: &PinRecalibration) {
        if r.pin >= self.drifted.len() || r.is_empty() {
            return;
        }
        self.bands.apply(r);
        self.restart(r);
        if !self.republish.contains(&r.pin) && self.republish.len() < self.republish.capacity() {
            self.republish.push(r.pin);
        }
    }

    fn on_event(&mut self, event: LoopEvent) {
        if matches!(event, LoopEvent::Reset | LoopEvent::StopAll) {
            if event == LoopEvent::Reset {
                self.warmup_s = FRICTION_WARMUP_S;
            }
            for i in 0..self.leak.len() {
                self.interrupt(i);
            }
        }
    }

    fn update(&mut self, tick: &mut Tick<'_>) {
        while let Some(i) = self.republish.pop() {
            self.publish(i, tick.channels);
        }
        let pins = self.leak.len();
        let stride = (STRIDE * pins / 2500).clamp(STRIDE, 4 * STRIDE);
        let step = self.dt * stride as f64;
        let first = self.phase;
        self.phase = (first + 1) % stride;
        // The observers model each pin alone on its row valve: with more columns open the
        // valve's flow is shared and their estimates read the share as a force.
        let cols = tick.signals.cols;
        self.warmup_s -= self.dt;
        let alone = self.warmup_s <= 0.0 && tick.signals.connected[..cols].iter().filter(|&&c| c).count() == 1;
        for i in (first..pins).step_by(stride) {
            if self.sample(i, step, alone, tick) {
                self.publish(i, tick.channels);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::{Commands, Sensors};
    use crate::parallel::ForkJoin;
    use crate::stage::Signals;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_pcg::Pcg64;

    #[test]
    fn the_line_fit_is_the_closed_form_least_squares_line() {
        // Heights on a known slope with a deterministic wobble: the fitted slope is the
        // closed-form one (computed here independently), its error the textbook formula.
        let (n, slope) = (400, -8e-6);
        let t: Vec<f64> = (0..n).map(|k| 3.0 + 0.025 * k as f64).collect();
        let h: Vec<f64> = t
            .iter()
            .enumerate()
            .map(|(k, &t)| 0.024 + slope * t + 1e-4 * ((k * 7919) % 13) as f64 / 13.0)
            .collect();
        let mut sums = LineSums::default();
        for (&t, &h) in t.iter().zip(&h) {
            sums.add(t, h);
        }
        let (tm, hm) = (t.iter().sum::<f64>() / n as f64, h.iter().sum::<f64>() / n as f64);
        let stt: f64 = t.iter().map(|t| (t - tm).powi(2)).sum();
        let sth: f64 = t.iter().zip(&h).map(|(t, h)| (t - tm) * (h - hm)).sum();
        let b = sth / stt;
        let rss: f64 = t.iter().zip(&h).map(|(t, h)| (h - hm - b * (t - tm)).powi(2)).sum();
        let (fit, err) = sums.slope();
        assert!((fit - b).abs() < 1e-12, "{fit} vs {b}");
        assert!((err - (rss / (n as f64 - 2.0) / stt).sqrt()).abs() < 1e-12);
        assert!((sums.span(t[n - 1]) - (t[n - 1] - t[0])).abs() < 1e-12);
    }

    #[test]
    fn a_tracked_mean_forgets_and_its_error_comes_from_the_scatter() {
        let mut t = Tracked::new(1);
        assert!(t.stderr(0).is_infinite() && t.mean[0].is_nan());
        for x in [1.0, 1.2, 0.8, 1.0] {
            t.fold(0, x, 0.0);
        }
        assert!((t.mean[0] - 1.0).abs() < 0.05, "{}", t.mean[0]);
        let scatter = t.stderr(0);
        assert!(scatter > 0.02 && scatter < 0.2, "{scatter}");
        // A new level takes over within a handful of measurements.
        for _ in 0..12 {
            t.fold(0, 2.0, 0.0);
        }
        assert!((t.mean[0] - 2.0).abs() < 0.1, "{}", t.mean[0]);
        // NaN measurements are ignored; a measurement's own error floors the scatter.
        t.fold(0, f64::NAN, 0.0);
        assert!(t.mean[0].is_finite());
        t.fold(0, 2.0, 10.0);
        assert!(t.stderr(0) > 1.0);
    }

    #[test]
    fn a_band_holds_its_value_until_past_it_by_two_errors_and_releases_inside_it() {
        let band = Band {
            value: vec![1.0],
            half_width: vec![0.3],
        };
        let judge = |x: f64, was: bool| TrackingStage::judge(&band, 0, x, 0.05, 5, was);
        assert!(!judge(1.35, false) && judge(1.41, false) && judge(1.35, true) && !judge(1.29, true));
        assert!(judge(0.59, false) && !judge(0.65, false));
        // Too few measurements, or no band (an uncalibrated unit): never judged.
        assert!(!TrackingStage::judge(&band, 0, 9.0, 0.0, 1, false));
        let open = Band {
            value: vec![1.0],
            half_width: vec![f64::INFINITY],
        };
        assert!(!TrackingStage::judge(&open, 0, 1e9, 0.0, 9, false));
    }

    /// A stage over 4 pins in one row fed `ticks` ticks of `heights(k, i)`, pin 0's column open
    /// while `open(k)` (the others sealed), its applied duty `duty(k)` (its speed 50 mm/s that
    /// way) and its force estimate `force(k)` against the motion; the channels and the stage at
    /// the end.
    fn run(
        file: &DeviceFile,
        ticks: usize,
        heights: impl Fn(usize, usize) -> f64,
        open: impl Fn(usize) -> bool,
        duty: impl Fn(usize) -> f64,
        force: impl Fn(usize) -> f64,
    ) -> (Channels, TrackingStage) {
        let pins = 4;
        let mut channels = Channels::new(pins);
        let mut stage = TrackingStage::new(file, pins, 1e-3, &mut channels);
        let mut signals = Signals::new(1, pins);
        let mut sensors = Sensors::new(pins);
        let mut commands = Commands::safe(1, pins);
        let pool = ForkJoin::serial();
        for k in 0..ticks {
            sensors.time_s = k as f64 * 1e-3;
            for i in 0..pins {
                sensors.heights_m[i] = heights(k, i);
                // One column open at a time (pin 0's): a valve feeds one pin.
                signals.connected[i] = open(k) && i == 0;
                signals.applied_duty[i] = if signals.connected[i] { duty(k) } else { 0.0 };
                signals.velocity[i] = if signals.connected[i] {
                    0.05 * duty(k).signum()
                } else {
                    0.0
                };
                signals.force[i] = force(k) * signals.velocity[i].signum();
                signals.force_valid[i] = true;
            }
            let mut tick = Tick {
                sensors: &sensors,
                signals: &mut signals,
                channels: &mut channels,
                commands: &mut commands,
                pool: &pool,
            };
            stage.update(&mut tick);
        }
        (channels, stage)
    }

    fn calibrated_file() -> DeviceFile {
        let mut file = DeviceFile::gt_5x5();
        let pins = 4;
        let mut cal = crate::params::Calibration::nominal_for_tests(&file, pins);
        cal.leakage_m3_per_pa_s = vec![3e-15; pins];
        cal.leakage_m3_per_pa_s_stderr = vec![2e-16; pins];
        cal.coulomb_friction_n = vec![0.05; pins];
        cal.coulomb_friction_n_stderr = vec![0.002; pins];
        file.calibration = Some(cal);
        file
    }

    #[test]
    fn a_sealed_pin_sinking_faster_than_its_leak_is_measured_and_flagged() {
        let file = calibrated_file();
        let ch = |c: &Channels, name: &str| c.get(c.find(name).unwrap()).to_vec();
        let stage = TrackingStage::new(&file, 4, 1e-3, &mut Channels::new(4));
        // Pin 1 sinks as a leak of 4x its calibrated value makes it; pin 2 as calibrated.
        let speed_of = |leak: f64| leak / stage.leak_per_speed;
        let (v4, v1) = (speed_of(12e-15), speed_of(3e-15));
        // The sensor as the twin's: 0.1 mm of noise before 0.25 mm counts.
        let noise: Vec<f64> = {
            let mut rng = Pcg64::seed_from_u64(7);
            (0..4 * 60_000)
                .map(|_| {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    1e-4 * z
                })
                .collect()
        };
        let (c, _) = run(
            &file,
            60_000,
            |k, i| {
                let t = k as f64 * 1e-3;
                let sink = [v1, v4, v1, v1][i] * t;
                ((0.024 - sink + noise[4 * k + i]) / 2.5e-4).round() * 2.5e-4
            },
            |_| false,
            |_| 0.0,
            |_| 0.0,
        );
        let leak = ch(&c, "tracked_leakage_m3_per_pa_s");
        let drift = ch(&c, "model_drift");
        assert!((leak[1] / 12e-15 - 1.0).abs() < 0.15, "{leak:?}");
        for i in [0, 2, 3] {
            assert!((leak[i] / 3e-15 - 1.0).abs() < 0.4, "{leak:?}");
        }
        assert_eq!(drift, [0.0, f64::from(drift::LEAKAGE), 0.0, 0.0], "{drift:?}");
    }

    #[test]
    fn friction_is_read_from_the_estimate_while_a_pin_moves_alone_and_the_zero_on_its_stop() {
        let file = calibrated_file();
        let ch = |c: &Channels, name: &str| c.get(c.find(name).unwrap()).to_vec();
        // Pin 0 moves up and down mid-stroke with the observer reading +0.03 N against its
        // motion (its friction 0.03 N over the calibrated 0.05), then rests on its stop driven
        // down, reading 6 counts high.
        let (c, _) = run(
            &file,
            20_000,
            |k, _| {
                if k < 16_000 {
                    0.02 + 0.005 * ((k / 200) % 2) as f64
                } else {
                    6.0 * 2.5e-4
                }
            },
            |_| true,
            |k| {
                if k < 16_000 {
                    if (k / 200) % 2 == 0 {
                        0.5
                    } else {
                        -0.5
                    }
                } else {
                    -0.9
                }
            },
            |k| if k < 16_000 { 0.03 } else { 0.0 },
        );
        let friction = ch(&c, "tracked_friction_n");
        assert!((friction[0] - 0.08).abs() < 1e-9, "{friction:?}");
        let zero = ch(&c, "tracked_sensor_zero_count");
        let nominal = file.calibration.as_ref().unwrap().sensor_zero_count[0];
        assert!((zero[0] - nominal - 6.0).abs() < 1e-9, "{zero:?}");
        let drift = ch(&c, "model_drift")[0] as u8;
        assert_eq!(drift, drift::FRICTION | drift::SENSOR_ZERO);
        // The pins never connected were measured by nothing.
        assert!(friction[1].is_nan() && zero[1].is_nan());
    }
}
