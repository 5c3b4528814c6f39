//! Offline tools: device-file validation and the velocity estimators run over recorded data.

use crate::value_error;
use clay_core::params::DeviceFile;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// Parse and validate a device file; returns it as JSON text (raises ValueError naming the
/// key, the value and the allowed range).
#[pyfunction]
pub(crate) fn parse_device(text: &str, origin: &str) -> PyResult<String> {
    let file = DeviceFile::from_toml_str(text, origin).map_err(value_error)?;
    serde_json::to_string(&file).map_err(value_error)
}

/// Run one velocity estimator offline over recorded heights (flattened `(ticks, pins)`, m)
/// and the duties applied before each sample (same shape); returns the velocity estimates,
/// m/s, same shape. `kind` is `difference` (option `cutoff_hz`), `abg` (`alpha`), `lae`
/// (`zeta`, `omega_rad_s`) or `kalman` (`lag_s`, `sensor_noise_m`, `resolution_m`,
/// `velocity_noise_m_per_s`, `bias_noise_m_per_s`, `stroke_m`, and per-pin `up_slope`,
/// `up_offset`, `down_slope`, `down_offset` lists).
#[pyfunction]
#[pyo3(signature = (device_toml, origin, kind, heights, duty, pins, dt, options))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn estimate_offline(
    device_toml: &str,
    origin: &str,
    kind: &str,
    heights: Vec<f64>,
    duty: Vec<f64>,
    pins: usize,
    dt: f64,
    options: std::collections::HashMap<String, Vec<f64>>,
) -> PyResult<Vec<f64>> {
    use clay_core::cell::feedforward::{DutyLine, THESIS_DUTY_LINE};
    use clay_core::cell::velocity::*;
    let file = DeviceFile::from_toml_str(device_toml, origin).map_err(value_error)?;
    let defaults = &file.control;
    if pins == 0 || heights.len() % pins != 0 || duty.len() != heights.len() {
        return Err(PyValueError::new_err(format!(
            "heights ({}) and duty ({}) must both hold a whole number of ticks of {pins} pins",
            heights.len(),
            duty.len()
        )));
    }
    if !(dt.is_finite() && dt > 0.0) {
        return Err(PyValueError::new_err(format!(
            "dt = {dt} must be a positive number of seconds"
        )));
    }
    let scalar = |name: &str, default: f64| -> PyResult<f64> {
        match options.get(name) {
            None => Ok(default),
            Some(v) if v.len() == 1 && v[0].is_finite() => Ok(v[0]),
            Some(v) => Err(PyValueError::new_err(format!(
                "option {name} must be one finite number, got {v:?}"
            ))),
        }
    };
    let per_pin = |name: &str, default: f64| -> PyResult<Vec<f64>> {
        match options.get(name) {
            None => Ok(vec![default; pins]),
            Some(v) if v.len() == 1 => Ok(vec![v[0]; pins]),
            Some(v) if v.len() == pins => Ok(v.clone()),
            Some(v) => Err(PyValueError::new_err(format!(
                "option {name} needs 1 or {pins} values, got {}",
                v.len()
            ))),
        }
    };
    let mut est: Box<dyn VelocityEstimator> = match kind {
        "difference" => {
            let cutoff = scalar("cutoff_hz", defaults.difference_cutoff_hz)?;
            if !(cutoff > 0.0 && cutoff < 0.5 / dt) {
                return Err(PyValueError::new_err(format!(
                    "cutoff_hz = {cutoff} must be in (0, {})",
                    0.5 / dt
                )));
            }
            Box::new(FilteredDifference::new(pins, dt, cutoff))
        }
        "abg" => {
            let alpha = scalar("alpha", defaults.abg_alpha)?;
            if !(alpha > 0.0 && alpha < 1.0) {
                return Err(PyValueError::new_err(format!("alpha = {alpha} must be in (0, 1)")));
            }
            Box::new(AlphaBetaGamma::new(pins, dt, alpha))
        }
        "lae" => {
            let zeta = scalar("zeta", defaults.lae_zeta)?;
            let omega = scalar("omega_rad_s", 2.0 * std::f64::consts::PI * defaults.lae_bandwidth_hz)?;
            if !(zeta > 0.0 && omega > 0.0 && omega * dt < 2.0) {
                return Err(PyValueError::new_err(format!(
                    "zeta = {zeta} and omega_rad_s = {omega} must be positive with omega·dt < 2"
                )));
            }
            Box::new(LowAccelerationEstimator::new(pins, dt, zeta, omega))
        }
        "kalman" => {
            let line = THESIS_DUTY_LINE;
            let (us, uo) = (
                per_pin("up_slope", line.up_slope)?,
                per_pin("up_offset", line.up_offset)?,
            );
            let (ds, dof) = (
                per_pin("down_slope", line.down_slope)?,
                per_pin("down_offset", line.down_offset)?,
            );
            let lines = (0..pins)
                .map(|i| DutyLine {
                    up_slope: us[i],
                    up_offset: uo[i],
                    down_slope: ds[i],
                    down_offset: dof[i],
                })
                .collect();
            let settings = KalmanSettings {
                velocity_lag_s: scalar("lag_s", defaults.kalman_lag_s)?,
                sensor_noise_m: scalar("sensor_noise_m", file.sensor.noise_std_m)?,
                resolution_m: scalar("resolution_m", file.sensor.resolution_m)?,
                velocity_noise_m_per_s: scalar("velocity_noise_m_per_s", defaults.kalman_velocity_noise_m_per_s)?,
                bias_noise_m_per_s: scalar("bias_noise_m_per_s", defaults.kalman_bias_noise_m_per_s)?,
                stroke_m: scalar("stroke_m", file.pin.stroke_m)?,
            };
            Box::new(ModelKalman::new(lines, dt, settings))
        }
        other => {
            return Err(PyValueError::new_err(format!(
                "unknown estimator {other:?}; known: difference, abg, lae, kalman"
            )))
        }
    };
    let mut out = Vec::with_capacity(heights.len());
    for (k, (h, u)) in heights.chunks_exact(pins).zip(duty.chunks_exact(pins)).enumerate() {
        if k == 0 {
            est.reset(h);
        } else {
            est.update(h, u);
        }
        out.extend_from_slice(est.velocity());
    }
    Ok(out)
}
