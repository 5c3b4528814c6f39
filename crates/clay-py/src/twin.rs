//! Simulation only: the twin's true state, its reset, and the environments that press on its pins
//! (free, spring, stop, finger by position or force, hand). Each raises on hardware.

use crate::runtime::{lost_device, DeviceRuntime, State};
use crate::{not_simulated, value_error};
use clay_core::PinCoord;
use clay_twin::{Environment, Profile};
use numpy::PyArray1;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

impl DeviceRuntime {
    /// Install an environment: at once on the idle twin, through the loop's environment queue
    /// while the wall-clock loop runs (checked here either way).
    pub(crate) fn set_env(&self, x: usize, y: usize, env: Environment) -> PyResult<()> {
        let coord = self.coord(x, y)?;
        let mut state = self.lock_state()?;
        match &mut *state {
            State::Idle(rt) => rt
                .simulated_mut()
                .ok_or_else(|| not_simulated("an environment"))?
                .set_environment(coord, env)
                .map_err(value_error),
            State::Running(_) => self
                .environments
                .as_ref()
                .ok_or_else(|| not_simulated("an environment"))?
                .send(coord, env)
                .map_err(value_error),
            State::Poisoned => Err(lost_device()),
        }
    }
}

#[pymethods]
impl DeviceRuntime {
    /// The twin's true state.
    fn truth<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let t = self.with_idle(|rt| {
            Ok(rt
                .simulated()
                .ok_or_else(|| not_simulated("the true state"))?
                .truth()
                .clone())
        })?;
        let d = PyDict::new(py);
        d.set_item("height_m", PyArray1::from_vec(py, t.height_m))?;
        d.set_item("velocity_m_per_s", PyArray1::from_vec(py, t.velocity_m_per_s))?;
        d.set_item("p1_pa", PyArray1::from_vec(py, t.p1_pa))?;
        d.set_item("p2_pa", PyArray1::from_vec(py, t.p2_pa))?;
        d.set_item("contact_force_n", PyArray1::from_vec(py, t.contact_force_n))?;
        d.set_item("spool_opening", PyArray1::from_vec(py, t.spool_opening))?;
        d.set_item("line_pressure_pa", t.line_pressure_pa)?;
        d.set_item("vent_valve_pressure_pa", t.vent_valve_pressure_pa)?;
        Ok(d)
    }

    /// Put every pin at rest at the given heights (m), valves closed.
    fn reset(&self, heights: Vec<f64>) -> PyResult<()> {
        let n = self.rows * self.cols;
        if heights.len() != n {
            return Err(PyValueError::new_err(format!(
                "reset needs {n} heights, got {}",
                heights.len()
            )));
        }
        let cols = self.cols;
        self.with_idle(|rt| {
            let twin = rt
                .simulated_mut()
                .ok_or_else(|| not_simulated("putting pins at rest"))?
                .twin_mut();
            for (i, &h) in heights.iter().enumerate() {
                let coord = PinCoord {
                    x: i % cols,
                    y: i / cols,
                };
                twin.reset_pin(coord, h).map_err(value_error)?;
            }
            Ok(())
        })
    }

    /// No environment on pin (x, y).
    fn env_free(&self, x: usize, y: usize) -> PyResult<()> {
        self.set_env(x, y, Environment::Free)
    }

    /// A spring on pin (x, y).
    fn env_spring(&self, x: usize, y: usize, stiffness: f64, engage_height: f64) -> PyResult<()> {
        self.set_env(
            x,
            y,
            Environment::Spring {
                stiffness,
                engage_height,
            },
        )
    }

    /// A rigid stop over pin (x, y).
    fn env_stop(&self, x: usize, y: usize, height: f64, stiffness: f64, damping: f64) -> PyResult<()> {
        self.set_env(
            x,
            y,
            Environment::Stop {
                height,
                stiffness,
                damping,
            },
        )
    }

    /// A finger following a height profile over pin (x, y).
    fn env_finger_position(
        &self,
        x: usize,
        y: usize,
        times: Vec<f64>,
        heights: Vec<f64>,
        stiffness: f64,
        damping: f64,
    ) -> PyResult<()> {
        let height = Profile::new(times, heights).map_err(value_error)?;
        self.set_env(
            x,
            y,
            Environment::FingerPosition {
                height,
                stiffness,
                damping,
                start: 0.0,
            },
        )
    }

    /// A finger pressing with a force profile on pin (x, y).
    fn env_finger_force(&self, x: usize, y: usize, times: Vec<f64>, forces: Vec<f64>) -> PyResult<()> {
        let force = Profile::new(times, forces).map_err(value_error)?;
        self.set_env(x, y, Environment::FingerForce { force, start: 0.0 })
    }

    /// A hand pressing a fingertip of `mass` kg through a pad of `stiffness` N/m and
    /// `damping` N·s/m on pin (x, y) with a force profile (N, down; negative lifts), the hand
    /// damped by `hand_damping` N·s/m.
    #[allow(clippy::too_many_arguments)]
    fn env_hand(
        &self,
        x: usize,
        y: usize,
        times: Vec<f64>,
        forces: Vec<f64>,
        mass: f64,
        stiffness: f64,
        damping: f64,
        hand_damping: f64,
    ) -> PyResult<()> {
        let force = Profile::new(times, forces).map_err(value_error)?;
        self.set_env(
            x,
            y,
            Environment::Hand {
                force,
                start: 0.0,
                mass,
                stiffness,
                damping,
                hand_damping,
                tip: 0.0,
                tip_rate: 0.0,
            },
        )
    }
}
