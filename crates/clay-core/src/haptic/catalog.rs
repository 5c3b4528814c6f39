//! The modes and materials with their parameters: names, units, defaults and allowed ranges.
//! The one table the checks, the Python API, the network API and the UI all read.

use super::material::{Buckling, Clay, Creep, Elastic, MaterialSpec, Plastic, Viscous, MAX_DAMPING, MAX_STIFFNESS};
use super::ModeSpec;
use crate::stage::{finite_in, Rejected};

/// One parameter of a mode or material (SI units; flags are 0 or 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Param {
    /// Name in the API (keyword argument, JSON key).
    pub name: &'static str,
    /// Unit, or `"flag"` for 0/1.
    pub unit: &'static str,
    /// Value when not given.
    pub default: f64,
    /// Smallest allowed.
    pub min: f64,
    /// Largest allowed.
    pub max: f64,
    /// What it does.
    pub doc: &'static str,
}

/// A mode or a material: its name, what it is, its parameters in order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kind {
    /// Name in the API.
    pub name: &'static str,
    /// One line for the UI.
    pub doc: &'static str,
    /// Its parameters.
    pub params: &'static [Param],
}

const fn p(name: &'static str, unit: &'static str, default: f64, min: f64, max: f64, doc: &'static str) -> Param {
    Param {
        name,
        unit,
        default,
        min,
        max,
        doc,
    }
}

const fn flag(name: &'static str, doc: &'static str) -> Param {
    p(name, "flag", 0.0, 0.0, 1.0, doc)
}

/// Most parameters take at most this many values.
pub const MAX_PARAMS: usize = 6;

/// The haptic modes.
pub const MODES: &[Kind] = &[
    Kind {
        name: "rigid",
        doc: "The surface holds its shape under the finger: each touched pin is held at it by its row valve, as far as the line's pressure holds.",
        params: &[],
    },
    Kind {
        name: "admittance",
        doc: "The force estimate drives each pin's material every tick; the row valve tracks it.",
        params: &[
            p("mass", "kg", 0.05, 0.005, 1.0, "virtual mass of each pin's body"),
            flag(
                "thesis_scheme",
                "emulate the thesis' sleep-and-hold velocity phases (jerky; the reference)",
            ),
            flag("passivity", "time-domain passivity controller on each rendered pin"),
        ],
    },
    Kind {
        name: "impedance",
        doc: "Force from depth through the supply pressure; other rows' fingers by admittance.",
        params: &[
            p("stiffness", "N/m", 30.0, 1.0, MAX_STIFFNESS, "rendered stiffness"),
            p("damping", "N s/m", 0.0, 0.0, 50.0, "rendered damping"),
            p(
                "filter_hz",
                "Hz",
                60.0,
                0.1,
                100.0,
                "corner of the pressure request's low-pass (slower adds lag: 5 Hz is unstable past ~100 N/m; faster passes the sensor's counts to the line)",
            ),
            flag(
                "thesis_law",
                "regulate the line with the thesis' PI law instead of ours",
            ),
            flag(
                "passivity",
                "time-domain passivity controller, throttling the row valve",
            ),
            p(
                "max_pressure",
                "Pa",
                158.6e3,
                0.0,
                1e6,
                "largest pressure asked (thesis: 23 psi)",
            ),
        ],
    },
    Kind {
        name: "shaping",
        doc: "Mould by hand: a quick push frees a pin, holding it still sets its height.",
        params: &[
            p(
                "still_speed",
                "m/s",
                5e-3,
                5e-4,
                0.05,
                "below this a pin counts as held still",
            ),
            p(
                "hold_s",
                "s",
                1.0,
                0.1,
                10.0,
                "held still this long, a pin takes its height",
            ),
            p(
                "push_speed",
                "m/s",
                0.01,
                5e-4,
                0.3,
                "a push faster than this moves a set pin on",
            ),
            p(
                "stiffness",
                "N/m",
                30.0,
                1.0,
                MAX_STIFFNESS,
                "spring of a freed pin towards the shaping height",
            ),
            p(
                "rest",
                "m",
                0.020,
                0.0,
                1.0,
                "height a freed pin goes back to (within the stroke)",
            ),
        ],
    },
];

/// The parameters of plastic and of clay (clay is plastic with its volume kept).
const PLASTIC_PARAMS: &[Param] = &[
    p("stiffness", "N/m", 100.0, 1e-3, MAX_STIFFNESS, "spring below yield"),
    p("damping", "N s/m", 4.5, 0.0, MAX_DAMPING, "dashpot"),
    p("yield_force", "N", 0.25, 0.0, 10.0, "force past which it flows"),
    p(
        "flow_damping",
        "N s/m",
        50.0,
        0.1,
        1e4,
        "how slowly it flows past yield",
    ),
];

/// The materials.
pub const MATERIALS: &[Kind] = &[
    Kind {
        name: "elastic",
        doc: "A spring; coupled to the neighbours, a press dents them too.",
        params: &[
            p("stiffness", "N/m", 60.0, 1e-3, MAX_STIFFNESS, "spring"),
            p(
                "damping",
                "N s/m",
                3.5,
                0.0,
                MAX_DAMPING,
                "dashpot (3.5: critical with the 50 g body)",
            ),
            p(
                "coupling",
                "1",
                0.0,
                0.0,
                2.0,
                "coupling to each neighbour, fraction of the stiffness",
            ),
        ],
    },
    Kind {
        name: "viscous",
        doc: "Sinks while pushed and creeps back slowly.",
        params: &[
            p("damping", "N s/m", 60.0, 0.05, MAX_DAMPING, "dashpot"),
            p("stiffness", "N/m", 5.0, 0.0, MAX_STIFFNESS, "weak return spring"),
        ],
    },
    Kind {
        name: "plastic",
        doc: "Elastic up to a yield force, then it flows and keeps the dent.",
        params: PLASTIC_PARAMS,
    },
    Kind {
        name: "clay",
        doc: "Plastic, with its volume kept: what is pressed down rises around it.",
        params: PLASTIC_PARAMS,
    },
    Kind {
        name: "creep",
        doc: "Gives way more the longer it is held; recovers when let go.",
        params: &[
            p("stiffness", "N/m", 100.0, 1e-3, MAX_STIFFNESS, "instant spring"),
            p("damping", "N s/m", 4.5, 0.0, MAX_DAMPING, "dashpot"),
            p(
                "creep_stiffness",
                "N/m",
                50.0,
                1e-3,
                MAX_STIFFNESS,
                "spring of the creeping part",
            ),
            p("time_constant", "s", 1.0, 0.01, 100.0, "creep time constant"),
        ],
    },
    Kind {
        name: "buckling",
        doc: "Stiff up to a buckling force, then it snaps through to a softer branch.",
        params: &[
            p("stiffness", "N/m", 200.0, 1e-3, MAX_STIFFNESS, "spring before buckling"),
            p("damping", "N s/m", 6.3, 0.0, MAX_DAMPING, "dashpot"),
            p("buckle_force", "N", 0.3, 0.01, 10.0, "force at which it buckles"),
            p("collapse", "m", 0.006, 1e-4, 0.05, "travel of the snap"),
            p(
                "residual_force",
                "N",
                0.15,
                0.0,
                10.0,
                "force left after the snap (at most the buckling force)",
            ),
            p(
                "post_stiffness",
                "N/m",
                60.0,
                1e-3,
                MAX_STIFFNESS,
                "spring after the snap",
            ),
        ],
    },
];

fn kind(table: &'static [Kind], name: &str) -> Option<&'static Kind> {
    table.iter().find(|k| k.name == name)
}

/// Check `values` (one per parameter of `kind`, in order) against their ranges.
fn check(kind: &Kind, values: &[f64]) -> Result<(), Rejected> {
    if values.len() != kind.params.len() {
        return Err(Rejected::OutOfBounds {
            index: values.len(),
            len: kind.params.len(),
        });
    }
    for (param, &v) in kind.params.iter().zip(values) {
        finite_in(param.name, v, param.min, param.max)?;
    }
    Ok(())
}

impl ModeSpec {
    /// The mode called `name` with `values`, one per parameter of its [`MODES`] entry in order;
    /// `stroke_m` bounds the shaping height. Every value is range-checked.
    pub fn from_values(name: &str, values: &[f64], stroke_m: f64) -> Result<Self, Rejected> {
        let Some(k) = kind(MODES, name) else {
            return Err(Rejected::Unsupported);
        };
        check(k, values)?;
        let on = |v: f64| v >= 0.5;
        let mode = match name {
            "rigid" => ModeSpec::Rigid,
            "admittance" => ModeSpec::Admittance {
                mass_kg: values[0],
                thesis_scheme: on(values[1]),
                passivity: on(values[2]),
            },
            "impedance" => ModeSpec::Impedance {
                stiffness: values[0],
                damping: values[1],
                filter_hz: values[2],
                thesis_law: on(values[3]),
                passivity: on(values[4]),
                max_pressure_pa: values[5],
            },
            _ => ModeSpec::Shaping {
                still_speed: values[0],
                hold_s: values[1],
                push_speed: values[2],
                stiffness: values[3],
                rest_m: values[4],
            },
        };
        mode.check(stroke_m)?;
        Ok(mode)
    }

    /// The mode's parameter values in the order of its [`MODES`] entry.
    pub fn values(&self) -> ([f64; MAX_PARAMS], usize) {
        let mut v = [0.0; MAX_PARAMS];
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let n = match *self {
            ModeSpec::Rigid => 0,
            ModeSpec::Admittance {
                mass_kg,
                thesis_scheme,
                passivity,
            } => {
                v[..3].copy_from_slice(&[mass_kg, flag(thesis_scheme), flag(passivity)]);
                3
            }
            ModeSpec::Impedance {
                stiffness,
                damping,
                filter_hz,
                thesis_law,
                passivity,
                max_pressure_pa,
            } => {
                v.copy_from_slice(&[
                    stiffness,
                    damping,
                    filter_hz,
                    flag(thesis_law),
                    flag(passivity),
                    max_pressure_pa,
                ]);
                6
            }
            ModeSpec::Shaping {
                still_speed,
                hold_s,
                push_speed,
                stiffness,
                rest_m,
            } => {
                v[..5].copy_from_slice(&[still_speed, hold_s, push_speed, stiffness, rest_m]);
                5
            }
        };
        (v, n)
    }

    /// Check every parameter against its range in [`MODES`], and the ranges that depend on
    /// the device or on each other (the shaping height within the stroke, the push speed at
    /// least the still speed).
    pub fn check(&self, stroke_m: f64) -> Result<(), Rejected> {
        let (v, n) = self.values();
        check(kind(MODES, self.name()).expect("every mode is in the table"), &v[..n])?;
        if let ModeSpec::Shaping {
            still_speed,
            push_speed,
            rest_m,
            ..
        } = *self
        {
            finite_in("rest", rest_m, 0.0, stroke_m)?;
            finite_in("push_speed", push_speed, still_speed, 0.3)?;
        }
        Ok(())
    }
}

impl MaterialSpec {
    /// The material called `name` with `values`, one per parameter of its [`MATERIALS`] entry.
    pub fn from_values(name: &str, values: &[f64]) -> Result<Self, Rejected> {
        let Some(k) = kind(MATERIALS, name) else {
            return Err(Rejected::Unsupported);
        };
        check(k, values)?;
        let plastic = || Plastic {
            stiffness: values[0],
            damping: values[1],
            yield_n: values[2],
            flow_damping: values[3],
        };
        let spec = match name {
            "elastic" => MaterialSpec::Elastic(Elastic {
                stiffness: values[0],
                damping: values[1],
                coupling: values[2],
            }),
            "viscous" => MaterialSpec::Viscous(Viscous {
                damping: values[0],
                stiffness: values[1],
            }),
            "plastic" => MaterialSpec::Plastic(plastic()),
            "clay" => MaterialSpec::Clay(Clay(plastic())),
            "creep" => MaterialSpec::Creep(Creep {
                stiffness: values[0],
                damping: values[1],
                creep_stiffness: values[2],
                time_constant_s: values[3],
            }),
            _ => MaterialSpec::Buckling(Buckling {
                stiffness: values[0],
                damping: values[1],
                buckle_n: values[2],
                collapse_m: values[3],
                residual_n: values[4],
                post_stiffness: values[5],
            }),
        };
        spec.check()?;
        Ok(spec)
    }

    /// The material's parameter values in the order of its [`MATERIALS`] entry.
    pub fn values(&self) -> ([f64; MAX_PARAMS], usize) {
        let mut v = [0.0; MAX_PARAMS];
        let n = match *self {
            MaterialSpec::Elastic(m) => {
                v[..3].copy_from_slice(&[m.stiffness, m.damping, m.coupling]);
                3
            }
            MaterialSpec::Viscous(m) => {
                v[..2].copy_from_slice(&[m.damping, m.stiffness]);
                2
            }
            MaterialSpec::Plastic(m) | MaterialSpec::Clay(Clay(m)) => {
                v[..4].copy_from_slice(&[m.stiffness, m.damping, m.yield_n, m.flow_damping]);
                4
            }
            MaterialSpec::Creep(m) => {
                v[..4].copy_from_slice(&[m.stiffness, m.damping, m.creep_stiffness, m.time_constant_s]);
                4
            }
            MaterialSpec::Buckling(m) => {
                v.copy_from_slice(&[
                    m.stiffness,
                    m.damping,
                    m.buckle_n,
                    m.collapse_m,
                    m.residual_n,
                    m.post_stiffness,
                ]);
                6
            }
        };
        (v, n)
    }

    /// Check every parameter against its range in [`MATERIALS`] (and the buckling's residual
    /// force against its buckling force).
    pub fn check(&self) -> Result<(), Rejected> {
        let (v, n) = self.values();
        let name = self.material().name();
        check(kind(MATERIALS, name).expect("every material is in the table"), &v[..n])?;
        if let MaterialSpec::Buckling(m) = *self {
            finite_in("residual_force", m.residual_n, 0.0, m.buckle_n)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_entry_builds_from_its_defaults_and_round_trips() {
        for k in MODES {
            let defaults: Vec<f64> = k.params.iter().map(|p| p.default).collect();
            let mode = ModeSpec::from_values(k.name, &defaults, 0.048).unwrap();
            assert_eq!(mode.name(), k.name);
            let (v, n) = mode.values();
            assert_eq!(&v[..n], &defaults[..]);
        }
        for k in MATERIALS {
            let defaults: Vec<f64> = k.params.iter().map(|p| p.default).collect();
            let m = MaterialSpec::from_values(k.name, &defaults).unwrap();
            assert_eq!(m.material().name(), k.name);
            assert!(k.params.len() <= MAX_PARAMS);
            let (v, n) = m.values();
            assert_eq!(&v[..n], &defaults[..]);
        }
    }

    #[test]
    fn unknown_names_and_values_out_of_range_are_refused() {
        assert_eq!(ModeSpec::from_values("fluid", &[], 0.048), Err(Rejected::Unsupported));
        let Err(Rejected::OutOfRange { what, .. }) =
            ModeSpec::from_values("impedance", &[-1.0, 0.0, 5.0, 0.0, 0.0, 1e5], 0.048)
        else {
            panic!("a negative stiffness was accepted")
        };
        assert_eq!(what, "stiffness");
        assert!(ModeSpec::from_values("shaping", &[5e-3, 1.0, 0.01, 15.0, 0.06], 0.048).is_err());
        assert!(MaterialSpec::from_values("plastic", &[100.0, 0.6, f64::NAN, 5.0]).is_err());
        assert!(MaterialSpec::from_values("buckling", &[200.0, 0.6, 0.5, 0.006, 0.9, 60.0]).is_err());
    }
}
