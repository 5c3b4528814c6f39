//! What touches a pin: nothing, a spring, a rigid stop, or a finger.
//!
//! Every environment returns the downward force it puts on the pin, in newtons, from the pin's
//! height and velocity and the time. Contacts are unilateral: they push, never pull.

/// How far above a pin a spring or a stop must be for the pin to count as untouched, m: a
/// quiet pin moves far less than this in a tick.
pub const CLEARANCE_M: f64 = 1e-3;

/// A piecewise-linear profile of time (s, from the moment the environment was set) to a value.
/// Before the first point it holds the first value, after the last point the last value.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    times: Vec<f64>,
    values: Vec<f64>,
}

/// Why a profile was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProfileError {
    /// No points, or times and values of different lengths.
    #[error("a profile needs at least one point and as many times as values (got {times} times, {values} values)")]
    Shape {
        /// Number of times.
        times: usize,
        /// Number of values.
        values: usize,
    },
    /// A time or value is NaN or infinite, or times decrease.
    #[error("profile point {index} is not finite or its time is earlier than the previous one; times must be finite and non-decreasing")]
    Point {
        /// Index of the bad point.
        index: usize,
    },
}

impl Profile {
    /// A profile from matching arrays of times (non-decreasing, s) and values.
    pub fn new(times: Vec<f64>, values: Vec<f64>) -> Result<Self, ProfileError> {
        if times.is_empty() || times.len() != values.len() {
            return Err(ProfileError::Shape {
                times: times.len(),
                values: values.len(),
            });
        }
        for i in 0..times.len() {
            let bad_order = i > 0 && times[i] < times[i - 1];
            if !times[i].is_finite() || !values[i].is_finite() || bad_order {
                return Err(ProfileError::Point { index: i });
            }
        }
        Ok(Self { times, values })
    }

    /// A constant profile.
    pub fn constant(value: f64) -> Self {
        Self {
            times: vec![0.0],
            values: vec![value],
        }
    }

    /// Value and rate of change at time `t` (no allocation; binary search).
    pub fn sample(&self, t: f64) -> (f64, f64) {
        let n = self.times.len();
        if t <= self.times[0] {
            return (self.values[0], 0.0);
        }
        if t >= self.times[n - 1] {
            return (self.values[n - 1], 0.0);
        }
        let i = self.times.partition_point(|&ti| ti <= t);
        let (t0, t1) = (self.times[i - 1], self.times[i]);
        let (v0, v1) = (self.values[i - 1], self.values[i]);
        let rate = if t1 > t0 { (v1 - v0) / (t1 - t0) } else { 0.0 };
        (v0 + rate * (t - t0), rate)
    }

    /// Largest absolute value of the profile.
    pub fn max_abs(&self) -> f64 {
        self.values.iter().fold(0.0, |m, v| m.max(v.abs()))
    }
}

/// The environment of one pin.
#[derive(Debug, Clone, PartialEq)]
pub enum Environment {
    /// Nothing touches the pin.
    Free,
    /// A linear spring between the pin top and a fixed frame (Fig. 4.3), engaged above
    /// `engage_height` m: force `stiffness · (y − engage_height)`.
    Spring {
        /// N/m.
        stiffness: f64,
        /// m.
        engage_height: f64,
    },
    /// A rigid platform at `height` m above the bottom stop (Fig. 5.2), as a stiff
    /// spring-damper contact.
    Stop {
        /// m.
        height: f64,
        /// N/m.
        stiffness: f64,
        /// N·s/m.
        damping: f64,
    },
    /// A fingertip whose height follows a profile; the pad is a spring-damper.
    FingerPosition {
        /// Fingertip height over time, m.
        height: Profile,
        /// Pad stiffness, N/m.
        stiffness: f64,
        /// Pad damping, N·s/m.
        damping: f64,
        /// Device time at which the profile starts, s.
        start: f64,
    },
    /// A finger that presses with a force following a profile (N, downward), staying in
    /// contact with the pin (a massless force source).
    FingerForce {
        /// Force over time, N.
        force: Profile,
        /// Device time at which the profile starts, s.
        start: f64,
    },
    /// A human finger: the hand pushes a fingertip mass with a force following a profile (N,
    /// downward; negative lifts it), the hand's own damping slows it, and the fingertip pad (a
    /// spring-damper) touches the pin while the pin is above the tip. The fingertip's state is
    /// advanced after every integration sub-step ([`Environment::advance`]).
    Hand {
        /// The hand's force on the fingertip over time, N (down).
        force: Profile,
        /// Device time at which the profile starts, s.
        start: f64,
        /// Fingertip (and the share of the hand that moves with it) mass, kg.
        mass: f64,
        /// Pad stiffness, N/m.
        stiffness: f64,
        /// Pad damping, N·s/m.
        damping: f64,
        /// The hand's damping to the ground, N·s/m.
        hand_damping: f64,
        /// Height of the pad's underside, m.
        tip: f64,
        /// Its velocity, m/s (up).
        tip_rate: f64,
    },
}

impl Environment {
    /// A hand pushing with `force` (N, down) through the standard fingertip: 20 g, a pad of
    /// 1000 N/m and 1.5 N·s/m, the hand damped by 1 N·s/m (the Python API's `HAND_DEFAULTS`).
    /// The fingertip starts at rest where the pin is when it is installed.
    pub fn hand(force: Profile) -> Self {
        Environment::Hand {
            force,
            start: 0.0,
            mass: 0.02,
            stiffness: 1000.0,
            damping: 1.5,
            hand_damping: 1.0,
            tip: 0.0,
            tip_rate: 0.0,
        }
    }

    /// Downward force on a pin at height `y` (m) moving at `v` (m/s) at device time `t` (s).
    #[inline]
    pub fn force(&self, y: f64, v: f64, t: f64) -> f64 {
        match self {
            Environment::Free => 0.0,
            Environment::Spring {
                stiffness,
                engage_height,
            } => (stiffness * (y - engage_height)).max(0.0),
            Environment::Stop {
                height,
                stiffness,
                damping,
            } => {
                if y > *height {
                    (stiffness * (y - height) + damping * v).max(0.0)
                } else {
                    0.0
                }
            }
            Environment::FingerPosition {
                height,
                stiffness,
                damping,
                start,
            } => {
                let (tip, tip_rate) = height.sample(t - start);
                if y > tip {
                    (stiffness * (y - tip) + damping * (v - tip_rate)).max(0.0)
                } else {
                    0.0
                }
            }
            Environment::FingerForce { force, start } => force.sample(t - start).0.max(0.0),
            Environment::Hand {
                stiffness,
                damping,
                tip,
                tip_rate,
                ..
            } => {
                if y > *tip {
                    (stiffness * (y - tip) + damping * (v - tip_rate)).max(0.0)
                } else {
                    0.0
                }
            }
        }
    }

    /// Whether this environment cannot touch a pin at height `y` m within the next tick: it
    /// has no dynamics of its own and is more than [`CLEARANCE_M`] above the pin (free space,
    /// a spring or a stop not engaged). Fingers and hands never are.
    pub fn is_clear_of(&self, y: f64) -> bool {
        match self {
            Environment::Free => true,
            Environment::Spring { engage_height, .. } => y + CLEARANCE_M < *engage_height,
            Environment::Stop { height, .. } => y + CLEARANCE_M < *height,
            _ => false,
        }
    }

    /// Advance the environment's own state over `h` s ending at `t`, with the pin at height `y`
    /// moving at `v` (semi-implicit Euler on the fingertip; a no-op for stateless environments).
    #[inline]
    pub fn advance(&mut self, y: f64, v: f64, h: f64, t: f64) {
        let pad = self.force(y, v, t);
        if let Environment::Hand {
            force,
            start,
            mass,
            hand_damping,
            tip,
            tip_rate,
            ..
        } = self
        {
            let push = force.sample(t - *start).0;
            *tip_rate = (*tip_rate + h * (pad - push) / *mass) / (1.0 + h * *hand_damping / *mass);
            *tip += h * *tip_rate;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hand_pressing_a_spring_settles_where_the_pad_carries_the_push() {
        // The "pin" is a 300 N/m spring about 20 mm; the hand pushes 0.6 N.
        let mut hand = Environment::Hand {
            force: Profile::constant(0.6),
            start: 0.0,
            mass: 0.05,
            stiffness: 2000.0,
            damping: 2.0,
            hand_damping: 2.0,
            tip: 0.020,
            tip_rate: 0.0,
        };
        let (mut y, mut v, h) = (0.020, 0.0, 5e-5);
        for n in 0..200_000 {
            let f = hand.force(y, v, n as f64 * h);
            v += h * (-f - 300.0 * (y - 0.020) - 0.5 * v) / 0.015;
            y += h * v;
            hand.advance(y, v, h, (n + 1) as f64 * h);
        }
        assert!((hand.force(y, v, 10.0) - 0.6).abs() < 1e-3);
        assert!((y - (0.020 - 0.6 / 300.0)).abs() < 1e-5);
    }

    #[test]
    fn profile_interpolates_and_holds_its_ends() {
        let p = Profile::new(vec![0.0, 1.0, 3.0], vec![0.0, 2.0, 0.0]).unwrap();
        assert_eq!(p.sample(-1.0), (0.0, 0.0));
        assert_eq!(p.sample(0.5), (1.0, 2.0));
        assert_eq!(p.sample(2.0), (1.0, -1.0));
        assert_eq!(p.sample(5.0), (0.0, 0.0));
    }

    #[test]
    fn profile_rejects_bad_points() {
        assert!(Profile::new(vec![], vec![]).is_err());
        assert!(Profile::new(vec![0.0, 1.0], vec![1.0]).is_err());
        assert!(Profile::new(vec![1.0, 0.0], vec![1.0, 1.0]).is_err());
        assert!(Profile::new(vec![0.0, f64::NAN], vec![1.0, 1.0]).is_err());
    }

    #[test]
    fn contacts_push_but_never_pull() {
        let stop = Environment::Stop {
            height: 0.01,
            stiffness: 1e4,
            damping: 10.0,
        };
        assert_eq!(stop.force(0.005, 0.1, 0.0), 0.0);
        assert!(stop.force(0.0101, 0.0, 0.0) > 0.0);
        // Leaving the stop fast: the damper would pull, the contact does not.
        assert_eq!(stop.force(0.01001, -1.0, 0.0), 0.0);
        let spring = Environment::Spring {
            stiffness: 100.0,
            engage_height: 0.02,
        };
        assert_eq!(spring.force(0.01, 0.0, 0.0), 0.0);
        assert!((spring.force(0.03, 0.0, 0.0) - 1.0).abs() < 1e-12);
    }
}
