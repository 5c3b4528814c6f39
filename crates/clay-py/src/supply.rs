//! The supply line: pressure profiles under a control law, the flow valves' open-loop drive,
//! and the simulation's pump and line resets.

use crate::runtime::DeviceRuntime;
use crate::{not_simulated, value_error};
use clay_core::supply::{check_flow_duties, SupplyCommand, SupplyLaw, PROFILE_CAPACITY};
use clay_core::Command;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

#[pymethods]
impl DeviceRuntime {
    /// Regulate the supply line along `times` (s from now, non-decreasing) and `pa` (Pa
    /// gauge, within what holds the pins and the regulator's pressure) with `law` (`"thesis"`
    /// or `"default"`). Checked whole before any of it is queued: on an error the present
    /// setpoint stays.
    fn set_supply_profile(&self, times: Vec<f64>, pa: Vec<f64>, law: &str) -> PyResult<()> {
        let law = match law {
            "thesis" => SupplyLaw::Thesis,
            "default" => SupplyLaw::ModelBased,
            other => {
                return Err(PyValueError::new_err(format!(
                    "controller must be \"thesis\" or \"default\", got {other:?}"
                )))
            }
        };
        if times.is_empty() || times.len() != pa.len() || times.len() > PROFILE_CAPACITY {
            return Err(PyValueError::new_err(format!(
                "a supply profile needs 1 to {PROFILE_CAPACITY} (time, pressure) points of equal count; got {} times and {} pressures",
                times.len(),
                pa.len()
            )));
        }
        let mut last = 0.0;
        for (i, (&t, &p)) in times.iter().zip(&pa).enumerate() {
            self.supply_limits
                .check_point(last, t, p)
                .map_err(|e| PyValueError::new_err(format!("profile point {i}: {e}")))?;
            last = t;
        }
        for (&time_s, &pa) in times.iter().zip(&pa) {
            self.send(Command::Supply(SupplyCommand::ProfilePoint { time_s, pa }))?;
        }
        self.send(Command::Supply(SupplyCommand::Start { law }))
    }

    /// Drive the supply line's valves directly: flow-valve duties (fractions in [0, 1]) and
    /// the source and vent valves.
    fn set_supply_open_loop(&self, inlet: f64, outlet: f64, source: bool, vent: bool) -> PyResult<()> {
        check_flow_duties(inlet, outlet).map_err(value_error)?;
        self.send(Command::Supply(SupplyCommand::OpenLoop {
            inlet,
            outlet,
            source,
            vent,
        }))
    }

    /// Volumes the inlet and outlet flow valves have passed since the start, m³.
    fn supply_flow_volumes(&self) -> PyResult<(f64, f64)> {
        self.with_idle(|rt| {
            Ok(rt
                .simulated()
                .ok_or_else(|| not_simulated("the supply's flow meters"))?
                .twin()
                .supply()
                .flow_volumes())
        })
    }

    /// Stop regulating the supply line: it goes back on its regulator.
    fn release_supply(&self) -> PyResult<()> {
        self.send(Command::Supply(SupplyCommand::Release))
    }

    /// Simulate a loss of the pump's pressure (`lost=True`) or its return (between runs).
    fn set_pump_lost(&self, lost: bool) -> PyResult<()> {
        self.with_idle(|rt| {
            rt.simulated_mut()
                .ok_or_else(|| not_simulated("a pump fault"))?
                .twin_mut()
                .supply_mut()
                .set_pump_lost(lost);
            Ok(())
        })
    }

    /// Put the supply line at `pa` (Pa gauge) with its flow valves at rest (between runs).
    fn reset_supply(&self, pa: f64) -> PyResult<()> {
        if !(pa.is_finite() && (-1e5..=1e6).contains(&pa)) {
            return Err(PyValueError::new_err(format!(
                "line pressure {pa} Pa is not allowed: it must be finite and in [-1e5, 1e6]"
            )));
        }
        self.with_idle(|rt| {
            let twin = rt
                .simulated_mut()
                .ok_or_else(|| not_simulated("resetting the supply line"))?
                .twin_mut();
            let time = twin.time();
            twin.supply_mut().reset(pa, time);
            Ok(())
        })
    }
}
