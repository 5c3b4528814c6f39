//! The cell level: velocity estimators, each pin's gains and targets, the row valves' and
//! column valves' raw drive, and each pin's state in service (enabled, its tracking bands, its
//! recalibration).

use crate::runtime::DeviceRuntime;
use crate::{device_error, not_simulated, value_error};
use clay_core::cell::tracking::PinRecalibration;
use clay_core::cell::{check_target, CellCommand, ControlMode, EstimateCommand, Gains};
use clay_core::Command;
use numpy::PyArray1;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

impl DeviceRuntime {
    /// A flattened `(ticks, rows)` duty profile: whole ticks, every value a fraction in [-1, 1]
    /// (`one_tick`: the duties of one tick, named by row alone in the message).
    pub(crate) fn check_duty_profile(&self, duty: &[f64], one_tick: bool) -> PyResult<()> {
        let rows = self.rows;
        if duty.len() % rows != 0 {
            return Err(PyValueError::new_err(format!(
                "row_duty profile has {} values, not a whole number of ticks of {rows} rows",
                duty.len()
            )));
        }
        if let Some((i, d)) = duty
            .iter()
            .enumerate()
            .find(|(_, d)| !(d.is_finite() && d.abs() <= 1.0))
        {
            // As the caller's array is indexed.
            let at = if one_tick {
                format!("row_duty[{i}]")
            } else {
                format!("row_duty[{}, {}]", i / rows, i % rows)
            };
            return Err(PyValueError::new_err(format!(
                "{at} = {d} is not allowed: duties are fractions in [-1, 1]"
            )));
        }
        Ok(())
    }
}

#[pymethods]
impl DeviceRuntime {
    /// Run one tick per row of `duty` (flattened `(ticks, rows)`, fractions in [-1, 1]),
    /// applying that row of duties before the tick (releases the GIL).
    fn run_duty_profile(&self, py: Python<'_>, duty: Vec<f64>) -> PyResult<()> {
        self.check_duty_profile(&duty, false)?;
        let rows = self.rows;
        let sender = self.sender.clone();
        self.with_idle(|rt| {
            py.detach(|| {
                rt.recorder_mut().reserve(duty.len() / rows);
                for tick in duty.chunks_exact(rows) {
                    for (row, &duty) in tick.iter().enumerate() {
                        // The loop drains the queue every tick, so it never holds more than one
                        // tick of setpoints here.
                        let _ = sender.send(Command::Cell(CellCommand::RowDuty { row, duty }));
                    }
                    rt.run_virtual(1)?;
                }
                Ok(())
            })
            .map_err(device_error)
        })
    }

    /// Names of the velocity estimators, in bank order.
    fn estimator_names(&self) -> Vec<String> {
        self.estimators.clone()
    }

    /// Use estimator `name` for the closed loops.
    fn use_estimator(&self, name: &str) -> PyResult<()> {
        let index = self.estimators.iter().position(|e| e == name).ok_or_else(|| {
            PyValueError::new_err(format!(
                "unknown estimator {name:?}; known: {}",
                self.estimators.join(", ")
            ))
        })?;
        self.send(Command::Estimate(EstimateCommand::UseEstimator { index }))
    }

    /// Set the controller gains of pin `pin` (row-major index).
    fn set_gains(&self, pin: usize, kp: f64, kv: f64, kd: f64, ff_scale: f64, duty_limit: f64) -> PyResult<()> {
        let gains = Gains {
            kp,
            kv,
            kd,
            ff_scale,
            duty_limit,
        };
        gains.check(&self.control).map_err(value_error)?;
        self.check_pin(pin)?;
        self.send(Command::Cell(CellCommand::Gains { pin, gains }))
    }

    /// Put pin `pin` in open loop (its row duty applies again).
    fn release(&self, pin: usize) -> PyResult<()> {
        self.check_pin(pin)?;
        self.send(Command::Cell(CellCommand::Track {
            pin,
            mode: ControlMode::OpenLoop,
            target: 0.0,
        }))
    }

    /// Run one tick per target (m for `mode="displacement"`, m/s for `"velocity"`) with pin
    /// `pin` under closed-loop control (releases the GIL). The pin stays in that mode after.
    fn run_target_profile(&self, py: Python<'_>, pin: usize, mode: &str, targets: Vec<f64>) -> PyResult<()> {
        self.check_pin(pin)?;
        let mode = match mode {
            "displacement" => ControlMode::Displacement,
            "velocity" => ControlMode::Velocity,
            other => {
                return Err(PyValueError::new_err(format!(
                    "mode must be \"displacement\" or \"velocity\", got {other:?}"
                )))
            }
        };
        for (i, &t) in targets.iter().enumerate() {
            check_target(mode, t, &self.control, self.stroke_m)
                .map_err(|e| PyValueError::new_err(format!("target[{i}]: {e}")))?;
        }
        let sender = self.sender.clone();
        self.with_idle(|rt| {
            py.detach(|| {
                rt.recorder_mut().reserve(targets.len());
                for &target in &targets {
                    let _ = sender.send(Command::Cell(CellCommand::Track { pin, mode, target }));
                    rt.run_virtual(1)?;
                }
                Ok(())
            })
            .map_err(device_error)
        })
    }

    /// Step the twin alone, bypassing the loop and its controller, one tick per row of `duty`
    /// (flattened `(ticks, rows)`): what the benchmark measures as twin throughput.
    fn step_twin_only(&self, py: Python<'_>, duty: Vec<f64>) -> PyResult<()> {
        self.check_duty_profile(&duty, false)?;
        let rows = self.rows;
        let mut commands = clay_core::Commands::safe(rows, self.cols);
        commands.column_open.fill(true);
        self.with_idle(|rt| {
            let twin = rt
                .simulated_mut()
                .ok_or_else(|| not_simulated("stepping the twin"))?
                .twin_mut();
            py.detach(|| {
                for tick in duty.chunks_exact(rows) {
                    commands.row_duty.copy_from_slice(tick);
                    twin.step(&commands);
                }
            });
            Ok(())
        })
    }

    /// Take pin `pin` (row-major) out of service (`enabled=False`: left out of displays, never
    /// hot, no valid force, no closed loop) or put it back.
    fn set_pin_enabled(&self, pin: usize, enabled: bool) -> PyResult<()> {
        let pins = self.rows * self.cols;
        if pin >= pins {
            return Err(PyValueError::new_err(format!(
                "pin must be an index in 0..{pins}, got {pin}"
            )));
        }
        self.send(Command::PinEnabled { pin, enabled })
    }

    /// The band each pin's tracked model is judged against: per quantity (`friction_n`,
    /// `leakage_m3_per_pa_s`, `sensor_zero_count`) the calibrated value and the band's half
    /// width (infinite on a unit with no calibration), as numpy arrays.
    fn tracking_bands<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let b = self
            .bands
            .lock()
            .map_err(|_| PyRuntimeError::new_err("the bands' lock is poisoned"))?;
        for (name, band) in [
            ("friction_n", &b.friction_n),
            ("leakage_m3_per_pa_s", &b.leakage_m3_per_pa_s),
            ("sensor_zero_count", &b.sensor_zero_count),
        ] {
            let entry = PyDict::new(py);
            entry.set_item("value", PyArray1::from_slice(py, &band.value))?;
            entry.set_item("half_width", PyArray1::from_slice(py, &band.half_width))?;
            d.set_item(name, entry)?;
        }
        Ok(d)
    }

    /// Give pin `pin` (row-major) new model values while the device runs (NaN: unchanged):
    /// Coulomb friction (N), leakage (m³/(Pa·s)), the sensor's reading on the bottom stop
    /// (counts). Each is checked against its physical range here; `check_only` sends nothing.
    #[pyo3(signature = (pin, coulomb_n=f64::NAN, leakage_m3_per_pa_s=f64::NAN, sensor_zero_count=f64::NAN, check_only=false))]
    fn recalibrate_pin(
        &self,
        pin: usize,
        coulomb_n: f64,
        leakage_m3_per_pa_s: f64,
        sensor_zero_count: f64,
        check_only: bool,
    ) -> PyResult<()> {
        self.check_pin(pin)?;
        let values = PinRecalibration {
            pin,
            coulomb_n,
            leakage_m3_per_pa_s,
            sensor_zero_count,
        };
        values
            .check(self.full_scale_counts)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        if values.is_empty() {
            return Err(PyValueError::new_err(
                "a recalibration needs at least one of coulomb_n, leakage_m3_per_pa_s, sensor_zero_count",
            ));
        }
        if check_only {
            return Ok(());
        }
        self.send(Command::RecalibratePin(values))?;
        if let Ok(mut bands) = self.bands.lock() {
            bands.apply(&values);
        }
        Ok(())
    }

    /// Queue raw signed duties for every row (fractions in [-1, 1]).
    fn set_row_duty(&self, duty: Vec<f64>) -> PyResult<()> {
        if duty.len() != self.rows {
            return Err(PyValueError::new_err(format!(
                "row_duty needs one value per row: {} given, the device has {} rows",
                duty.len(),
                self.rows
            )));
        }
        // One tick's worth of duties: the same value rules as a profile.
        self.check_duty_profile(&duty, true)?;
        let sender = &self.sender;
        for (row, &duty) in duty.iter().enumerate() {
            sender
                .send(Command::Cell(CellCommand::RowDuty { row, duty }))
                .map_err(|_| PyRuntimeError::new_err("the command queue is full; the loop is not draining it"))?;
        }
        Ok(())
    }

    /// Queue the open/sealed state of every column.
    fn set_column_open(&self, open: Vec<bool>) -> PyResult<()> {
        if open.len() != self.cols {
            return Err(PyValueError::new_err(format!(
                "column_open needs one value per column: {} given, the device has {} columns",
                open.len(),
                self.cols
            )));
        }
        let sender = &self.sender;
        for (col, &open) in open.iter().enumerate() {
            sender
                .send(Command::Cell(CellCommand::ColumnOpen { col, open }))
                .map_err(|_| PyRuntimeError::new_err("the command queue is full; the loop is not draining it"))?;
        }
        Ok(())
    }
}
