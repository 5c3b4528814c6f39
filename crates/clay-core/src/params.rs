//! The device file: every physical and loop parameter of a device, with units in the key names.
//!
//! A device file is TOML (see `devices/gt-5x5.toml`). Parsing rejects unknown and missing keys
//! (serde), and [`DeviceFile::validate`] rejects out-of-range values with a message that names
//! the key, the value and the allowed range.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Why a device file was rejected.
#[derive(Debug, thiserror::Error)]
pub enum ParamError {
    /// The TOML did not parse or did not match the schema (unknown or missing key, wrong type).
    #[error("device file {origin}: {message}")]
    Parse {
        /// Where the text came from (a path or a device name).
        origin: String,
        /// The parser's message, which names the key and the line.
        message: String,
    },
    /// A value is outside its physical range.
    #[error("device file {origin}: `{key}` = {value} is out of range; allowed {min} <= value <= {max}")]
    OutOfRange {
        /// Where the text came from.
        origin: String,
        /// Dotted key, e.g. `pin.mass_kg`.
        key: String,
        /// The offending value.
        value: f64,
        /// Smallest allowed value.
        min: f64,
        /// Largest allowed value.
        max: f64,
    },
    /// A value is inconsistent with another one.
    #[error("device file {origin}: {message}")]
    Inconsistent {
        /// Where the text came from.
        origin: String,
        /// What is inconsistent and what is allowed.
        message: String,
    },
}

/// Identification of the device.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DeviceInfo {
    /// Short name, e.g. `gt-5x5`.
    pub name: String,
    /// One line saying what the device is.
    pub description: String,
    /// Number of pin rows of the physical device.
    pub rows: usize,
    /// Number of pin columns of the physical device.
    pub cols: usize,
    /// Distance between neighbouring pin centres, m (for 3D views and STL export).
    pub pin_pitch_m: f64,
}

/// Real-time loop settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LoopParams {
    /// Control period, s (1 ms in the thesis).
    pub tick_period_s: f64,
    /// Integration sub-steps of the twin per control tick.
    pub twin_substeps_per_tick: u32,
    /// A sealed pin with nothing touching it that moves slower than this takes one linearly
    /// implicit step per tick instead of the sub-steps, m/s; 0 integrates every pin on its
    /// row's sub-steps (the reference the shortcut is tested against).
    #[serde(default = "default_quiet_speed")]
    pub twin_quiet_speed_m_per_s: f64,
}

fn default_quiet_speed() -> f64 {
    2e-5
}

/// Hydraulic supply.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SupplyParams {
    /// Supply reservoir pressure, Pa gauge.
    pub supply_pressure_pa: f64,
    /// Return reservoir pressure acting on the top chamber, Pa gauge.
    pub return_pressure_pa: f64,
    /// Pressure of the sink selected by a negative duty, Pa gauge.
    pub sink_pressure_pa: f64,
    /// Standard deviation of the supply-line pressure sensor noise, Pa.
    pub line_sensor_noise_std_pa: f64,
}

/// The supply line between the pump's regulator and the row valves (thesis ch. 6): its volume,
/// the air pulse damper, the inlet and outlet flow valves (pairs of micro-miniature valves in
/// parallel, each pair one variable orifice), the large source-selection valves, and the line
/// pressure sensor with its calibration (Appendix B).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SupplyLineParams {
    /// Pressure of the vent the outlet valves open to, Pa gauge.
    pub vent_pressure_pa: f64,
    /// Atmospheric pressure, Pa (absolute), for the damper's air.
    pub atmospheric_pressure_pa: f64,
    /// Oil volume of the line (tubing, channel blocks), m³.
    pub line_volume_m3: f64,
    /// Effective bulk modulus of the line: the oil with the tubing's give, Pa.
    pub line_bulk_modulus_pa: f64,
    /// Air trapped in the pulse damper, at atmospheric pressure, m³ (0: no damper).
    pub damper_air_volume_m3: f64,
    /// Polytropic index of the damper's air (1 isothermal, 1.4 adiabatic).
    pub damper_polytropic_index: f64,
    /// Micro-miniature valves in parallel on each side (inlet, outlet).
    pub micro_valves_per_side: u32,
    /// Orifice area of one micro-miniature valve, m².
    pub micro_valve_orifice_area_m2: f64,
    /// Discharge coefficient of a micro-miniature valve on the supply line.
    pub micro_valve_discharge_coeff: f64,
    /// PWM frequency of the flow valves, Hz.
    pub micro_valve_pwm_frequency_hz: f64,
    /// Pull-in delay of a flow valve's coil, s.
    pub micro_valve_opening_delay_s: f64,
    /// Drop-out delay of a flow valve's coil, s.
    pub micro_valve_closing_delay_s: f64,
    /// Spool time constant of a flow valve, s.
    pub micro_valve_spool_time_constant_s: f64,
    /// Fraction of a flow valve's lift that uncovers no area.
    pub micro_valve_spool_overlap: f64,
    /// Orifice area of a large source-selection valve (on/off), m².
    pub source_valve_orifice_area_m2: f64,
    /// Discharge coefficient of a source-selection valve.
    pub source_valve_discharge_coeff: f64,
    /// Time constant of a source-selection valve's stroke, s.
    pub source_valve_time_constant_s: f64,
    /// Length of the pipe from the line to the large outlet (vent) valve, m; 0 puts the valve
    /// on the line itself. The oil column in it is what hammers when that valve is pulsed.
    pub vent_pipe_length_m: f64,
    /// Inner diameter of that pipe, m.
    pub vent_pipe_diameter_m: f64,
    /// Dynamic viscosity of the oil, Pa·s (the pipe's laminar friction).
    pub vent_pipe_oil_viscosity_pa_s: f64,
    /// Lowest line pressure that holds the pins up against the return, Pa gauge.
    pub holding_pressure_pa: f64,
    /// Line sensor output at zero pressure, V (least-squares fit of Appendix B).
    pub sensor_offset_v: f64,
    /// Line sensor sensitivity, V per Pa (least-squares fit of Appendix B).
    pub sensor_slope_v_per_pa: f64,
    /// The line sensor's measured transfer (Appendix B): pressures, Pa gauge, increasing …
    pub sensor_table_pa: Vec<f64>,
    /// … and its output at each, V. The twin's sensor follows this table; counts are
    /// converted back with the fitted offset and slope, as a host would.
    pub sensor_table_v: Vec<f64>,
    /// ADC word length of the line sensor, bits.
    pub sensor_adc_bits: u32,
    /// ADC full scale, V.
    pub sensor_adc_full_scale_v: f64,
}

/// Working fluid.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FluidParams {
    /// Density, kg/m³.
    pub density_kg_per_m3: f64,
    /// Bulk modulus of the oil itself, Pa.
    pub bulk_modulus_pa: f64,
    /// Gauge pressure below which the oil cavitates (floor for chamber pressure), Pa.
    pub vapour_pressure_pa: f64,
}

/// One pin: piston, cylinder, chambers.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PinParams {
    /// Full stroke from the bottom stop to the top stop, m.
    pub stroke_m: f64,
    /// Moving mass (brass rod + piston), kg.
    pub mass_kg: f64,
    /// Piston area on the supply side (bottom chamber), m².
    pub bottom_area_m2: f64,
    /// Annulus area on the return side (top chamber); also the top port area (eq. 4.5), m².
    pub top_area_m2: f64,
    /// Viscous friction coefficient, N·s/m.
    pub viscous_damping_n_s_per_m: f64,
    /// Coulomb friction force, N.
    pub coulomb_friction_n: f64,
    /// Speed over which Coulomb friction is smoothed (tanh), m/s.
    pub friction_smoothing_speed_m_per_s: f64,
    /// Oil volume of the bottom chamber and the control adapter, m³.
    pub chamber_volume_m3: f64,
    /// Effective bulk modulus of the control-adapter membrane compliance (eq. 4.13), Pa.
    pub membrane_bulk_modulus_pa: f64,
    /// Leakage past the piston from the bottom to the top chamber, m³/(Pa·s).
    pub leakage_m3_per_pa_s: f64,
    /// Discharge coefficient of the top port (eq. 4.5).
    pub top_port_discharge_coeff: f64,
    /// Gravitational acceleration, m/s².
    pub gravity_m_per_s2: f64,
}

/// The row valve: a fast on/off solenoid valve under PWM plus a source/sink selector.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ValveParams {
    /// PWM carrier frequency, Hz.
    pub pwm_frequency_hz: f64,
    /// Orifice area when fully open, m².
    pub orifice_area_m2: f64,
    /// Discharge coefficient of the path valve → supply (positive duty).
    pub supply_discharge_coeff: f64,
    /// Discharge coefficient of the path valve → sink (negative duty).
    pub sink_discharge_coeff: f64,
    /// Spool time constant once it moves (eq. 4.10), s.
    pub spool_time_constant_s: f64,
    /// Delay from a PWM rising edge until the spool starts to open (coil pull-in), s.
    pub opening_delay_s: f64,
    /// Delay from a PWM falling edge until the spool starts to close (drop-out), s.
    pub closing_delay_s: f64,
    /// Fraction of the spool lift that uncovers no orifice area (overlap), 0 … 0.9.
    pub spool_overlap: f64,
    /// Pressure drop below which orifice flow turns laminar (regularises the square root), Pa.
    pub laminar_transition_pa: f64,
}

/// The column control adapters (membranes sealing each pin from its row channel).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AdapterParams {
    /// Hydraulic conductance of an open adapter between the row channel and a pin, m³/(Pa·s).
    pub conductance_m3_per_pa_s: f64,
    /// Time from a column valve command until its adapters follow (air valve + membrane), s.
    pub switching_time_s: f64,
    /// Effective bulk modulus of a sealed adapter (the membrane backed by compressed air), Pa.
    pub sealed_bulk_modulus_pa: f64,
}

/// The embedded displacement sensor and its ADC.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SensorParams {
    /// ADC word length, bits.
    pub adc_bits: u32,
    /// Height per ADC count (the sensor's resolution), m.
    pub resolution_m: f64,
    /// ADC count at height 0.
    pub zero_count: f64,
    /// Standard deviation of the sensor's analogue noise, m.
    pub noise_std_m: f64,
}

/// Contact models of the environments.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ContactParams {
    /// Stiffness of a rigid stop (platform and force sensor), N/m.
    pub stop_stiffness_n_per_m: f64,
    /// Damping of a rigid stop, N·s/m.
    pub stop_damping_n_s_per_m: f64,
    /// Stiffness of a fingertip pad, N/m.
    pub finger_stiffness_n_per_m: f64,
    /// Damping of a fingertip pad, N·s/m.
    pub finger_damping_n_s_per_m: f64,
}

/// Control defaults and limits: the one place the cell and surface levels, the bindings and the
/// Python API take them from.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControlParams {
    /// Default displacement P gain (eq. 3.14's K_p), duty per m.
    pub displacement_kp_per_m: f64,
    /// Default velocity P gain (eq. 3.15's K_v), duty per m/s.
    pub velocity_kv_s_per_m: f64,
    /// Default velocity D gain (eq. 3.15's K_D) on the tick-to-tick change of the velocity
    /// error, duty per m/s.
    pub velocity_kd_s_per_m: f64,
    /// Default multiplier of the identified feed-forward.
    pub feedforward_scale: f64,
    /// Default duty magnitude limit of the closed loops.
    pub duty_limit: f64,
    /// Largest displacement gain accepted, duty per m.
    pub max_displacement_kp_per_m: f64,
    /// Largest velocity P gain accepted, duty per m/s.
    pub max_velocity_kv_s_per_m: f64,
    /// Largest velocity D gain accepted, duty per m/s.
    pub max_velocity_kd_s_per_m: f64,
    /// Largest feed-forward multiplier accepted.
    pub max_feedforward_scale: f64,
    /// Largest velocity target magnitude accepted, m/s.
    pub max_target_velocity_m_per_s: f64,
    /// Settling tolerance of a surface refresh, m.
    pub refresh_tolerance_m: f64,
    /// P gain of the grouped refresh, duty per m.
    pub refresh_kp_per_m: f64,
    /// P gain of the thesis' column-by-column refresh, duty per m.
    pub column_refresh_kp_per_m: f64,
    /// A refresh gives up on a column group after this long, s.
    pub refresh_timeout_s: f64,
    /// A displayed shape's column whose pins drifted (leakage) further than this from their
    /// targets is refreshed on its own, m (0: never).
    pub maintain_threshold_m: f64,
    /// Cut-off of the filtered-difference velocity estimator, Hz.
    pub difference_cutoff_hz: f64,
    /// α of the alpha-beta-gamma estimator.
    pub abg_alpha: f64,
    /// Damping ratio of the low-acceleration estimator.
    pub lae_zeta: f64,
    /// Bandwidth of the low-acceleration estimator, Hz.
    pub lae_bandwidth_hz: f64,
    /// Velocity lag of the model-aided Kalman estimator, s.
    pub kalman_lag_s: f64,
    /// Velocity process noise per step of the model-aided Kalman estimator, m/s.
    pub kalman_velocity_noise_m_per_s: f64,
    /// Bias random walk per step of the model-aided Kalman estimator, m/s.
    pub kalman_bias_noise_m_per_s: f64,
}

/// The supply-pressure controllers' settings (thesis 6.2 and ours).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SupplyControlParams {
    /// Points of the running average on the line sensor (Fig. 6.17).
    pub running_average_points: u32,
    /// The thesis' feed-forward gain K_ff: inlet duty in % per psi of the setpoint (eq. 6.12).
    pub thesis_kff_percent_per_psi: f64,
    /// The thesis' proportional gain K_P: outlet duty in % per unit of error (eq. 6.13).
    pub thesis_kp_percent: f64,
    /// The thesis' integral gain K_I: outlet duty in % per unit of error per tick (eq. 6.13).
    pub thesis_ki_percent_per_tick: f64,
    /// The unit of error the thesis' K_P and K_I act on, Pa (its acquisition's count).
    pub thesis_error_unit_pa: f64,
    /// Duty below which a flow valve passes nothing (its dead band).
    pub flow_valve_dead_band: f64,
    /// Duty at which a flow valve's flow–duty line, extended from its linear part, reaches
    /// the valve's full flow (past 1 when the valve saturates abruptly near full duty).
    pub flow_valve_saturation: f64,
    /// Highest duty on the linear part of a flow valve's line; past it the valve jumps to its
    /// full flow (its off-time is shorter than the coil's drop-out), so a law asks for either.
    pub flow_valve_linear_max_duty: f64,
    /// Closed-loop bandwidth of the model-based law, rad/s.
    pub model_bandwidth_rad_per_s: f64,
    /// Integral (disturbance) corner of the model-based law, rad/s.
    pub model_integral_rad_per_s: f64,
    /// Fraction of the valves' flow a setpoint step may ask for (the reference's ramp).
    pub model_step_flow_fraction: f64,
    /// Flow kept through both flow valves at once, as a fraction of the smaller one's full
    /// flow, so that neither valve shuts and reopens at its dead band while the line is held.
    pub model_bias_flow_fraction: f64,
    /// Time constant over which the reference eases into a setpoint that holds still, s (the
    /// valves' and the sensor average's latency; 0: a plain ramp).
    pub model_approach_time_s: f64,
    /// How long the line may stay under the holding pressure with the supply open before the
    /// supervisor reports the pump lost, s.
    pub pump_loss_after_s: f64,
}

/// Seeded pin-to-pin spread of the parameters that differ between real pins (Appendix A).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SpreadParams {
    /// Seed of the spread: it identifies the physical pins, not a simulation run.
    pub seed: u64,
    /// Relative standard deviation of the valve discharge coefficients.
    pub discharge_coeff_rel_std: f64,
    /// Relative standard deviation of the Coulomb friction.
    pub coulomb_friction_rel_std: f64,
    /// Relative standard deviation of the viscous damping.
    pub viscous_damping_rel_std: f64,
    /// Relative standard deviation of the leakage coefficient.
    pub leakage_rel_std: f64,
    /// Relative standard deviation of the valve opening delay.
    pub opening_delay_rel_std: f64,
}

/// Measured values for one pin that replace the nominal value and its spread.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PinOverride {
    /// The pin, `[x, y]`.
    pub pin: [usize; 2],
    /// Replaces `valve.supply_discharge_coeff`.
    pub supply_discharge_coeff: Option<f64>,
    /// Replaces `valve.sink_discharge_coeff`.
    pub sink_discharge_coeff: Option<f64>,
    /// Replaces `pin.coulomb_friction_n`.
    pub coulomb_friction_n: Option<f64>,
    /// Replaces `pin.viscous_damping_n_s_per_m`.
    pub viscous_damping_n_s_per_m: Option<f64>,
    /// Replaces `pin.leakage_m3_per_pa_s`.
    pub leakage_m3_per_pa_s: Option<f64>,
    /// Replaces `valve.opening_delay_s`.
    pub opening_delay_s: Option<f64>,
    /// The pin's sensor reading on its bottom stop, counts (replaces `sensor.zero_count` for
    /// this pin; the twin's truth: a unit whose sensors do not all read the file's zero).
    pub sensor_zero_count: Option<f64>,
}

/// Per-pin velocity–duty lines `|u| = slope·|v| + offset` for the velocity feed-forward
/// (eq. 3.15's a1, a2), identified on the device by `dclay design feedforward`. Arrays are in
/// pin-id order (`1 + x + cols·y`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FeedForward {
    /// How the values were obtained.
    pub source: String,
    /// Duty per m/s going up, s/m.
    pub up_slope_s_per_m: Vec<f64>,
    /// Duty at which upward motion starts (fraction).
    pub up_offset: Vec<f64>,
    /// Duty magnitude per m/s going down, s/m.
    pub down_slope_s_per_m: Vec<f64>,
    /// Duty magnitude at which downward motion starts (fraction).
    pub down_offset: Vec<f64>,
}

/// Version of the calibration routine whose files this code reads (`dclay calibrate`): a
/// calibration taken by another version measured its values differently and is refused.
pub const CALIBRATION_ROUTINE_VERSION: u32 = 1;

/// What `dclay calibrate` identified on the unit itself, pin by pin: the controllers' model of
/// each pin (the twin never reads it). Per-pin arrays are in pin-id order (`1 + x + cols·y`),
/// SI units; each `*_stderr` array is the standard error of the array it follows (`inf` where
/// a value could not be identified and the nominal one stands).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// When it was taken (UTC, RFC 3339).
    pub taken: String,
    /// Version of the routine that took it ([`CALIBRATION_ROUTINE_VERSION`]).
    pub routine_version: u32,
    /// What it was taken on (the device, its link).
    pub source: String,
    /// Rows of the calibrated array.
    pub rows: usize,
    /// Columns of the calibrated array.
    pub cols: usize,
    /// Device time the routine took, s.
    pub device_time_s: f64,
    /// Wall time the routine took, s.
    pub wall_time_s: f64,
    /// Sensor reading on the bottom stop, counts.
    pub sensor_zero_count: Vec<f64>,
    /// Its standard error, counts.
    pub sensor_zero_count_stderr: Vec<f64>,
    /// Sensor reading on the top stop, counts.
    pub sensor_top_count: Vec<f64>,
    /// Its standard error, counts.
    pub sensor_top_count_stderr: Vec<f64>,
    /// Discharge coefficient of the pin's row valve to the supply.
    pub supply_discharge_coeff: Vec<f64>,
    /// Its standard error.
    pub supply_discharge_coeff_stderr: Vec<f64>,
    /// Discharge coefficient of the pin's row valve to the sink.
    pub sink_discharge_coeff: Vec<f64>,
    /// Its standard error.
    pub sink_discharge_coeff_stderr: Vec<f64>,
    /// Pull-in delay of the pin's row valve, s.
    pub opening_delay_s: Vec<f64>,
    /// Its standard error, s.
    pub opening_delay_s_stderr: Vec<f64>,
    /// Coulomb friction, N.
    pub coulomb_friction_n: Vec<f64>,
    /// Its standard error, N.
    pub coulomb_friction_n_stderr: Vec<f64>,
    /// Viscous damping, N·s/m.
    pub viscous_damping_n_s_per_m: Vec<f64>,
    /// Its standard error, N·s/m.
    pub viscous_damping_n_s_per_m_stderr: Vec<f64>,
    /// Leakage past the piston, m³/(Pa·s).
    pub leakage_m3_per_pa_s: Vec<f64>,
    /// Its standard error, m³/(Pa·s).
    pub leakage_m3_per_pa_s_stderr: Vec<f64>,
    /// Bulk modulus of the open control adapter's membrane (the chamber's compliance while
    /// the column is open), Pa.
    pub membrane_bulk_modulus_pa: Vec<f64>,
    /// Its standard error, Pa.
    pub membrane_bulk_modulus_pa_stderr: Vec<f64>,
    /// How many pins were open for each column of the row-flow tables.
    pub row_flow_open_pins: Vec<usize>,
    /// Each row valve's flow at the duty limit upwards with that many pins open, m³/s (rows ×
    /// counts).
    pub row_flow_up_m3_per_s: Vec<Vec<f64>>,
    /// The same downwards, m³/s.
    pub row_flow_down_m3_per_s: Vec<Vec<f64>>,
    /// The supply line's pressure on its regulator, Pa gauge.
    pub regulator_pressure_pa: f64,
    /// The line sensor's reading with the line vented (a true 0 Pa gauge), Pa.
    pub line_vented_reading_pa: f64,
    /// Pins the routine could not identify, `[x, y]` (they keep the nominal values).
    pub faulty_pins: Vec<[usize; 2]>,
    /// Why, one line per faulty pin.
    pub faults: Vec<String>,
}

/// One per-pin array of a [`Calibration`]: its key, values, standard errors and allowed range.
type CalibrationArray<'a> = (&'static str, &'a Vec<f64>, &'a Vec<f64>, f64, f64);

impl Calibration {
    /// A calibration of the first `pins` pins that found the device file's nominal values,
    /// each known to 1 % (tests build on it).
    #[cfg(test)]
    pub(crate) fn nominal_for_tests(file: &DeviceFile, pins: usize) -> Self {
        let each = |v: f64| vec![v; pins];
        let err = |v: f64| vec![0.01 * v.abs(); pins];
        let (p, v) = (&file.pin, &file.valve);
        let top = file.sensor.zero_count + p.stroke_m / file.sensor.resolution_m;
        Self {
            taken: "2026-01-01T00:00:00Z".into(),
            routine_version: CALIBRATION_ROUTINE_VERSION,
            source: "tests".into(),
            rows: file.device.rows,
            cols: file.device.cols,
            device_time_s: 0.0,
            wall_time_s: 0.0,
            sensor_zero_count: each(file.sensor.zero_count),
            sensor_zero_count_stderr: each(0.03),
            sensor_top_count: each(top),
            sensor_top_count_stderr: each(0.03),
            supply_discharge_coeff: each(v.supply_discharge_coeff),
            supply_discharge_coeff_stderr: err(v.supply_discharge_coeff),
            sink_discharge_coeff: each(v.sink_discharge_coeff),
            sink_discharge_coeff_stderr: err(v.sink_discharge_coeff),
            opening_delay_s: each(v.opening_delay_s),
            opening_delay_s_stderr: err(v.opening_delay_s),
            coulomb_friction_n: each(p.coulomb_friction_n),
            coulomb_friction_n_stderr: err(p.coulomb_friction_n),
            viscous_damping_n_s_per_m: each(p.viscous_damping_n_s_per_m),
            viscous_damping_n_s_per_m_stderr: err(p.viscous_damping_n_s_per_m),
            leakage_m3_per_pa_s: each(p.leakage_m3_per_pa_s),
            leakage_m3_per_pa_s_stderr: err(p.leakage_m3_per_pa_s),
            membrane_bulk_modulus_pa: each(p.membrane_bulk_modulus_pa),
            membrane_bulk_modulus_pa_stderr: err(p.membrane_bulk_modulus_pa),
            row_flow_open_pins: vec![1],
            row_flow_up_m3_per_s: vec![vec![1e-5]; file.device.rows],
            row_flow_down_m3_per_s: vec![vec![1e-5]; file.device.rows],
            regulator_pressure_pa: file.supply.supply_pressure_pa,
            line_vented_reading_pa: 0.0,
            faulty_pins: Vec::new(),
            faults: Vec::new(),
        }
    }

    /// The per-pin arrays with their keys and allowed ranges.
    fn arrays(&self) -> [CalibrationArray<'_>; 9] {
        [
            (
                "sensor_zero_count",
                &self.sensor_zero_count,
                &self.sensor_zero_count_stderr,
                0.0,
                65535.0,
            ),
            (
                "sensor_top_count",
                &self.sensor_top_count,
                &self.sensor_top_count_stderr,
                0.0,
                65535.0,
            ),
            (
                "supply_discharge_coeff",
                &self.supply_discharge_coeff,
                &self.supply_discharge_coeff_stderr,
                0.01,
                1.0,
            ),
            (
                "sink_discharge_coeff",
                &self.sink_discharge_coeff,
                &self.sink_discharge_coeff_stderr,
                0.01,
                1.0,
            ),
            (
                "opening_delay_s",
                &self.opening_delay_s,
                &self.opening_delay_s_stderr,
                0.0,
                0.1,
            ),
            (
                "coulomb_friction_n",
                &self.coulomb_friction_n,
                &self.coulomb_friction_n_stderr,
                0.0,
                100.0,
            ),
            (
                "viscous_damping_n_s_per_m",
                &self.viscous_damping_n_s_per_m,
                &self.viscous_damping_n_s_per_m_stderr,
                0.0,
                1e3,
            ),
            (
                "leakage_m3_per_pa_s",
                &self.leakage_m3_per_pa_s,
                &self.leakage_m3_per_pa_s_stderr,
                0.0,
                1e-9,
            ),
            (
                "membrane_bulk_modulus_pa",
                &self.membrane_bulk_modulus_pa,
                &self.membrane_bulk_modulus_pa_stderr,
                1e4,
                1e10,
            ),
        ]
    }

    fn validate(&self, device: &DeviceInfo, c: &Checker<'_>) -> Result<(), ParamError> {
        if self.routine_version != CALIBRATION_ROUTINE_VERSION {
            return Err(c.inconsistent(format!(
                "`calibration.routine_version` = {} was taken by another version of the routine; this one reads \
                 version {CALIBRATION_ROUTINE_VERSION} (run `dclay calibrate` again)",
                self.routine_version
            )));
        }
        if (self.rows, self.cols) != (device.rows, device.cols) {
            return Err(c.inconsistent(format!(
                "`calibration` is of a {}x{} array; this device is {}x{} (a calibration of another unit)",
                self.cols, self.rows, device.cols, device.rows
            )));
        }
        let pins = device.rows * device.cols;
        for (name, values, errors, min, max) in self.arrays() {
            for (what, list) in [(name.to_string(), values), (format!("{name}_stderr"), errors)] {
                if list.len() != pins {
                    return Err(c.inconsistent(format!(
                        "`calibration.{what}` has {} values; the {}x{} device needs one per pin ({pins})",
                        list.len(),
                        device.cols,
                        device.rows
                    )));
                }
            }
            for (i, (&v, &e)) in values.iter().zip(errors).enumerate() {
                c.range(&format!("calibration.{name}[{i}]"), v, min, max)?;
                // A standard error is non-negative; `inf` marks a value not identified.
                if e.is_nan() || e < 0.0 {
                    return Err(c.inconsistent(format!(
                        "`calibration.{name}_stderr[{i}]` = {e}; a standard error is >= 0 (inf: not identified)"
                    )));
                }
            }
        }
        let counts = self.row_flow_open_pins.len();
        for (name, table) in [
            ("row_flow_up_m3_per_s", &self.row_flow_up_m3_per_s),
            ("row_flow_down_m3_per_s", &self.row_flow_down_m3_per_s),
        ] {
            if table.len() != device.rows || table.iter().any(|r| r.len() != counts) {
                return Err(c.inconsistent(format!(
                    "`calibration.{name}` must have {} rows of {counts} flows (one per entry of row_flow_open_pins)",
                    device.rows
                )));
            }
            for (r, row) in table.iter().enumerate() {
                for (k, &q) in row.iter().enumerate() {
                    c.range(&format!("calibration.{name}[{r}][{k}]"), q, 0.0, 1e-3)?;
                }
            }
        }
        if let Some(&n) = self.row_flow_open_pins.iter().find(|&&n| n == 0 || n > device.cols) {
            return Err(c.inconsistent(format!(
                "`calibration.row_flow_open_pins` holds {n}; a row has 1 to {} pins",
                device.cols
            )));
        }
        c.range(
            "calibration.regulator_pressure_pa",
            self.regulator_pressure_pa,
            0.0,
            1e7,
        )?;
        c.range(
            "calibration.line_vented_reading_pa",
            self.line_vented_reading_pa,
            -1e6,
            1e6,
        )?;
        if let Some(p) = self
            .faulty_pins
            .iter()
            .find(|p| p[0] >= device.cols || p[1] >= device.rows)
        {
            return Err(c.inconsistent(format!(
                "`calibration.faulty_pins` holds [{}, {}], outside the {}x{} device",
                p[0], p[1], device.cols, device.rows
            )));
        }
        Ok(())
    }
}

/// Force-observer designs for the device's pins, written by `dclay design observers` from the
/// linearised calibrated pin model (discrete, at the loop period).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObserverDesign {
    /// How the values were obtained.
    pub source: String,
    /// Loop period the design is discretised for, s.
    pub dt_s: f64,
    /// PIO: Φ of the model (n×n, rows), states `[velocity, p1, …]`.
    pub pio_phi: Vec<Vec<f64>>,
    /// PIO: Γ (n), spool-equivalent input.
    pub pio_gamma: Vec<f64>,
    /// PIO: F (n), disturbance force input, per N.
    pub pio_f: Vec<f64>,
    /// PIO: state-correction gain L1 (n).
    pub pio_l1: Vec<f64>,
    /// PIO: disturbance-integral gain L2.
    pub pio_l2: f64,
    /// DOB: valve model numerator, powers of z⁻¹.
    pub dob_valve_num: Vec<f64>,
    /// DOB: valve model denominator.
    pub dob_valve_den: Vec<f64>,
    /// DOB: Q filter numerator.
    pub dob_q_num: Vec<f64>,
    /// DOB: Q filter denominator.
    pub dob_q_den: Vec<f64>,
    /// DOB: z^{-d}·Q·P⁻¹ numerator (displacement → spool input).
    pub dob_inverse_num: Vec<f64>,
    /// DOB: z^{-d}·Q·P⁻¹ denominator.
    pub dob_inverse_den: Vec<f64>,
    /// DOB: the delay d, samples.
    pub dob_delay: u32,
    /// DOB: force per unit of spool-equivalent disturbance, N.
    pub dob_force_per_input: f64,
    /// Speed below which a pin counts as at rest for the validity flag, m/s.
    pub valid_min_speed_m_per_s: f64,
}

/// A whole device file.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DeviceFile {
    /// Identification.
    pub device: DeviceInfo,
    /// Loop settings.
    #[serde(rename = "loop")]
    pub loop_: LoopParams,
    /// Hydraulic supply.
    pub supply: SupplyParams,
    /// The supply line.
    pub supply_line: SupplyLineParams,
    /// Working fluid.
    pub fluid: FluidParams,
    /// Nominal pin.
    pub pin: PinParams,
    /// Row valve.
    pub valve: ValveParams,
    /// Column control adapters.
    pub adapter: AdapterParams,
    /// Displacement sensor.
    pub sensor: SensorParams,
    /// Contact models.
    pub contact: ContactParams,
    /// Pin-to-pin spread.
    pub spread: SpreadParams,
    /// Control defaults and limits.
    pub control: ControlParams,
    /// Supply-pressure control.
    pub supply_control: SupplyControlParams,
    /// Per-pin measured values.
    #[serde(default)]
    pub pin_override: Vec<PinOverride>,
    /// Identified velocity feed-forward, if the device has been identified.
    #[serde(default)]
    pub feedforward: Option<FeedForward>,
    /// Force-observer designs, if designed.
    #[serde(default)]
    pub observers: Option<ObserverDesign>,
    /// The unit's own calibration (`dclay calibrate`), if it has been calibrated: the
    /// controllers' per-pin model; the twin does not read it.
    #[serde(default)]
    pub calibration: Option<Calibration>,
}

/// The reference device's file (`devices/gt-5x5.toml`), embedded once for the Rust tests and
/// for programs that want the 5×5 prototype without a file at hand.
pub const GT_5X5_TOML: &str = include_str!("../../../devices/gt-5x5.toml");

struct Checker<'a> {
    origin: &'a str,
}

impl Checker<'_> {
    fn range(&self, key: &str, value: f64, min: f64, max: f64) -> Result<(), ParamError> {
        // `!(a <= b)` also rejects NaN.
        if !(value >= min && value <= max) {
            return Err(ParamError::OutOfRange {
                origin: self.origin.to_string(),
                key: key.to_string(),
                value,
                min,
                max,
            });
        }
        Ok(())
    }

    fn inconsistent(&self, message: String) -> ParamError {
        ParamError::Inconsistent {
            origin: self.origin.to_string(),
            message,
        }
    }
}

/// A parser message with the Rust types it names said in words (`expected usize` reads
/// "expected a whole number, 0 or more"), for the person who wrote the file.
fn in_words(message: &str) -> String {
    const TYPES: [(&str, &str); 6] = [
        ("expected usize", "expected a whole number, 0 or more"),
        ("expected u32", "expected a whole number, 0 or more"),
        ("expected u64", "expected a whole number, 0 or more"),
        ("expected i64", "expected a whole number"),
        ("expected f64", "expected a number"),
        ("expected a boolean", "expected true or false"),
    ];
    TYPES
        .iter()
        .fold(message.to_string(), |text, (rust, words)| text.replace(rust, words))
}

impl DeviceFile {
    /// The reference 5×5 device ([`GT_5X5_TOML`]).
    pub fn gt_5x5() -> Self {
        Self::from_toml_str(GT_5X5_TOML, "gt-5x5").expect("the embedded gt-5x5 device file is valid")
    }

    /// Parse and validate a device file. `origin` names it in error messages.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ParamError> {
        let file: DeviceFile = toml::from_str(text).map_err(|e| ParamError::Parse {
            origin: origin.to_string(),
            message: in_words(e.to_string().trim_end()),
        })?;
        file.validate(origin)?;
        Ok(file)
    }

    /// Check every value against its physical range and the cross-parameter rules.
    pub fn validate(&self, origin: &str) -> Result<(), ParamError> {
        let c = Checker { origin };
        let d = &self.device;
        c.range("device.rows", d.rows as f64, 1.0, 1000.0)?;
        c.range("device.cols", d.cols as f64, 1.0, 1000.0)?;
        c.range("device.pin_pitch_m", d.pin_pitch_m, 1e-4, 0.1)?;

        let l = &self.loop_;
        c.range("loop.tick_period_s", l.tick_period_s, 1e-5, 0.1)?;
        c.range(
            "loop.twin_substeps_per_tick",
            l.twin_substeps_per_tick as f64,
            1.0,
            10_000.0,
        )?;
        c.range("loop.twin_quiet_speed_m_per_s", l.twin_quiet_speed_m_per_s, 0.0, 1e-2)?;

        let s = &self.supply;
        c.range("supply.supply_pressure_pa", s.supply_pressure_pa, 0.0, 2e6)?;
        c.range("supply.return_pressure_pa", s.return_pressure_pa, 0.0, 2e6)?;
        c.range("supply.sink_pressure_pa", s.sink_pressure_pa, -1e5, 2e6)?;
        c.range("supply.line_sensor_noise_std_pa", s.line_sensor_noise_std_pa, 0.0, 1e5)?;
        if s.sink_pressure_pa >= s.supply_pressure_pa {
            return Err(c.inconsistent(format!(
                "`supply.sink_pressure_pa` ({}) must be below `supply.supply_pressure_pa` ({})",
                s.sink_pressure_pa, s.supply_pressure_pa
            )));
        }

        let sl = &self.supply_line;
        c.range(
            "supply_line.vent_pressure_pa",
            sl.vent_pressure_pa,
            -1e5,
            s.supply_pressure_pa,
        )?;
        c.range(
            "supply_line.atmospheric_pressure_pa",
            sl.atmospheric_pressure_pa,
            5e4,
            1.2e5,
        )?;
        c.range("supply_line.line_volume_m3", sl.line_volume_m3, 1e-8, 1e-2)?;
        c.range("supply_line.line_bulk_modulus_pa", sl.line_bulk_modulus_pa, 1e5, 1e11)?;
        c.range("supply_line.damper_air_volume_m3", sl.damper_air_volume_m3, 0.0, 1e-3)?;
        c.range(
            "supply_line.damper_polytropic_index",
            sl.damper_polytropic_index,
            1.0,
            1.4,
        )?;
        c.range(
            "supply_line.micro_valves_per_side",
            sl.micro_valves_per_side as f64,
            1.0,
            16.0,
        )?;
        c.range(
            "supply_line.micro_valve_orifice_area_m2",
            sl.micro_valve_orifice_area_m2,
            1e-10,
            1e-4,
        )?;
        c.range(
            "supply_line.micro_valve_discharge_coeff",
            sl.micro_valve_discharge_coeff,
            0.01,
            1.0,
        )?;
        c.range(
            "supply_line.micro_valve_pwm_frequency_hz",
            sl.micro_valve_pwm_frequency_hz,
            1.0,
            10_000.0,
        )?;
        let flow_period = 1.0 / sl.micro_valve_pwm_frequency_hz;
        c.range(
            "supply_line.micro_valve_opening_delay_s",
            sl.micro_valve_opening_delay_s,
            0.0,
            flow_period,
        )?;
        c.range(
            "supply_line.micro_valve_closing_delay_s",
            sl.micro_valve_closing_delay_s,
            0.0,
            flow_period,
        )?;
        c.range(
            "supply_line.micro_valve_spool_time_constant_s",
            sl.micro_valve_spool_time_constant_s,
            1e-6,
            0.1,
        )?;
        c.range(
            "supply_line.micro_valve_spool_overlap",
            sl.micro_valve_spool_overlap,
            0.0,
            0.9,
        )?;
        c.range(
            "supply_line.source_valve_orifice_area_m2",
            sl.source_valve_orifice_area_m2,
            1e-10,
            1e-3,
        )?;
        c.range(
            "supply_line.source_valve_discharge_coeff",
            sl.source_valve_discharge_coeff,
            0.01,
            1.0,
        )?;
        c.range(
            "supply_line.source_valve_time_constant_s",
            sl.source_valve_time_constant_s,
            1e-5,
            0.5,
        )?;
        c.range("supply_line.vent_pipe_length_m", sl.vent_pipe_length_m, 0.0, 10.0)?;
        c.range("supply_line.vent_pipe_diameter_m", sl.vent_pipe_diameter_m, 1e-4, 0.05)?;
        c.range(
            "supply_line.vent_pipe_oil_viscosity_pa_s",
            sl.vent_pipe_oil_viscosity_pa_s,
            1e-4,
            10.0,
        )?;
        let pipe_volume = sl.vent_pipe_length_m * std::f64::consts::PI * sl.vent_pipe_diameter_m.powi(2) / 4.0;
        if pipe_volume >= 0.5 * sl.line_volume_m3 {
            return Err(c.inconsistent(format!(
                "the vent pipe ({pipe_volume:.3e} m³) must hold less than half of `supply_line.line_volume_m3` ({:.3e} m³), of which it is a part",
                sl.line_volume_m3
            )));
        }
        c.range(
            "supply_line.holding_pressure_pa",
            sl.holding_pressure_pa,
            0.0,
            s.supply_pressure_pa,
        )?;
        c.range("supply_line.sensor_offset_v", sl.sensor_offset_v, -10.0, 10.0)?;
        c.range(
            "supply_line.sensor_slope_v_per_pa",
            sl.sensor_slope_v_per_pa,
            1e-9,
            1e-2,
        )?;
        c.range("supply_line.sensor_adc_bits", sl.sensor_adc_bits as f64, 4.0, 24.0)?;
        let (tp, tv) = (&sl.sensor_table_pa, &sl.sensor_table_v);
        let increasing = tp.windows(2).all(|w| w[1] > w[0]) && tv.windows(2).all(|w| w[1] > w[0]);
        let finite = tp.iter().chain(tv).all(|x| x.is_finite());
        if tp.len() < 2 || tp.len() != tv.len() || !increasing || !finite {
            return Err(c.inconsistent(format!(
                "`supply_line.sensor_table_pa` and `sensor_table_v` must be equally long (at least 2), finite and increasing; got {} and {} values",
                tp.len(),
                tv.len()
            )));
        }
        c.range(
            "supply_line.sensor_adc_full_scale_v",
            sl.sensor_adc_full_scale_v,
            0.1,
            100.0,
        )?;

        let f = &self.fluid;
        c.range("fluid.density_kg_per_m3", f.density_kg_per_m3, 100.0, 20_000.0)?;
        c.range("fluid.bulk_modulus_pa", f.bulk_modulus_pa, 1e6, 1e11)?;
        c.range("fluid.vapour_pressure_pa", f.vapour_pressure_pa, -101_325.0, 0.0)?;

        let p = &self.pin;
        c.range("pin.stroke_m", p.stroke_m, 1e-3, 1.0)?;
        c.range("pin.mass_kg", p.mass_kg, 1e-4, 10.0)?;
        c.range("pin.bottom_area_m2", p.bottom_area_m2, 1e-8, 1e-2)?;
        c.range("pin.top_area_m2", p.top_area_m2, 0.0, 1e-2)?;
        c.range("pin.viscous_damping_n_s_per_m", p.viscous_damping_n_s_per_m, 0.0, 1e3)?;
        c.range("pin.coulomb_friction_n", p.coulomb_friction_n, 0.0, 100.0)?;
        c.range(
            "pin.friction_smoothing_speed_m_per_s",
            p.friction_smoothing_speed_m_per_s,
            1e-5,
            0.1,
        )?;
        c.range("pin.chamber_volume_m3", p.chamber_volume_m3, 1e-9, 1e-3)?;
        c.range("pin.membrane_bulk_modulus_pa", p.membrane_bulk_modulus_pa, 1e4, 1e11)?;
        c.range("pin.leakage_m3_per_pa_s", p.leakage_m3_per_pa_s, 0.0, 1e-9)?;
        c.range("pin.top_port_discharge_coeff", p.top_port_discharge_coeff, 0.01, 1.0)?;
        c.range("pin.gravity_m_per_s2", p.gravity_m_per_s2, 0.0, 20.0)?;
        if p.top_area_m2 >= p.bottom_area_m2 {
            return Err(c.inconsistent(format!(
                "`pin.top_area_m2` ({}) must be smaller than `pin.bottom_area_m2` ({}): the rod takes up part of the top side",
                p.top_area_m2, p.bottom_area_m2
            )));
        }

        let v = &self.valve;
        c.range("valve.pwm_frequency_hz", v.pwm_frequency_hz, 1.0, 10_000.0)?;
        c.range("valve.orifice_area_m2", v.orifice_area_m2, 1e-10, 1e-4)?;
        c.range("valve.supply_discharge_coeff", v.supply_discharge_coeff, 0.01, 1.0)?;
        c.range("valve.sink_discharge_coeff", v.sink_discharge_coeff, 0.01, 1.0)?;
        let period = 1.0 / v.pwm_frequency_hz;
        c.range("valve.spool_time_constant_s", v.spool_time_constant_s, 1e-6, 0.1)?;
        c.range("valve.opening_delay_s", v.opening_delay_s, 0.0, period)?;
        c.range("valve.closing_delay_s", v.closing_delay_s, 0.0, period)?;
        c.range("valve.spool_overlap", v.spool_overlap, 0.0, 0.9)?;
        c.range("valve.laminar_transition_pa", v.laminar_transition_pa, 1.0, 1e5)?;
        if l.tick_period_s > period {
            return Err(c.inconsistent(format!(
                "`loop.tick_period_s` ({}) must not exceed the PWM period 1/`valve.pwm_frequency_hz` ({period})",
                l.tick_period_s
            )));
        }

        let a = &self.adapter;
        c.range(
            "adapter.conductance_m3_per_pa_s",
            a.conductance_m3_per_pa_s,
            1e-14,
            1e-6,
        )?;
        c.range("adapter.switching_time_s", a.switching_time_s, 0.0, 1.0)?;
        c.range("adapter.sealed_bulk_modulus_pa", a.sealed_bulk_modulus_pa, 1e5, 1e11)?;

        let sn = &self.sensor;
        c.range("sensor.adc_bits", sn.adc_bits as f64, 4.0, 24.0)?;
        c.range("sensor.resolution_m", sn.resolution_m, 1e-7, 1e-2)?;
        let full_scale = ((1u64 << sn.adc_bits) - 1) as f64;
        c.range("sensor.zero_count", sn.zero_count, 0.0, full_scale)?;
        c.range("sensor.noise_std_m", sn.noise_std_m, 0.0, 1e-2)?;
        if sn.zero_count + p.stroke_m / sn.resolution_m > full_scale {
            return Err(c.inconsistent(format!(
                "the stroke ({} m) at `sensor.resolution_m` = {} from `sensor.zero_count` = {} needs more than the {} counts of a {}-bit ADC",
                p.stroke_m, sn.resolution_m, sn.zero_count, full_scale, sn.adc_bits
            )));
        }

        let ct = &self.contact;
        // Upper limits keep the contact modes well inside the integrator's stability region.
        c.range("contact.stop_stiffness_n_per_m", ct.stop_stiffness_n_per_m, 1.0, 1e6)?;
        c.range("contact.stop_damping_n_s_per_m", ct.stop_damping_n_s_per_m, 0.0, 100.0)?;
        c.range(
            "contact.finger_stiffness_n_per_m",
            ct.finger_stiffness_n_per_m,
            1.0,
            1e6,
        )?;
        c.range(
            "contact.finger_damping_n_s_per_m",
            ct.finger_damping_n_s_per_m,
            0.0,
            100.0,
        )?;

        let k = &self.control;
        c.range(
            "control.max_displacement_kp_per_m",
            k.max_displacement_kp_per_m,
            0.0,
            1e7,
        )?;
        c.range("control.max_velocity_kv_s_per_m", k.max_velocity_kv_s_per_m, 0.0, 1e6)?;
        c.range("control.max_velocity_kd_s_per_m", k.max_velocity_kd_s_per_m, 0.0, 1e6)?;
        c.range("control.max_feedforward_scale", k.max_feedforward_scale, 0.0, 100.0)?;
        c.range(
            "control.max_target_velocity_m_per_s",
            k.max_target_velocity_m_per_s,
            1e-3,
            100.0,
        )?;
        c.range(
            "control.displacement_kp_per_m",
            k.displacement_kp_per_m,
            0.0,
            k.max_displacement_kp_per_m,
        )?;
        c.range(
            "control.velocity_kv_s_per_m",
            k.velocity_kv_s_per_m,
            0.0,
            k.max_velocity_kv_s_per_m,
        )?;
        c.range(
            "control.velocity_kd_s_per_m",
            k.velocity_kd_s_per_m,
            0.0,
            k.max_velocity_kd_s_per_m,
        )?;
        c.range(
            "control.feedforward_scale",
            k.feedforward_scale,
            0.0,
            k.max_feedforward_scale,
        )?;
        c.range("control.duty_limit", k.duty_limit, 0.0, 1.0)?;
        c.range("control.refresh_tolerance_m", k.refresh_tolerance_m, 1e-5, 0.01)?;
        c.range("control.refresh_kp_per_m", k.refresh_kp_per_m, 1.0, 1e5)?;
        c.range("control.column_refresh_kp_per_m", k.column_refresh_kp_per_m, 1.0, 1e5)?;
        c.range("control.refresh_timeout_s", k.refresh_timeout_s, 0.01, 600.0)?;
        c.range(
            "control.maintain_threshold_m",
            k.maintain_threshold_m,
            0.0,
            k.refresh_tolerance_m,
        )?;
        // The estimators' own stability limits at the loop's rate.
        let nyquist = 0.5 / l.tick_period_s;
        c.range("control.difference_cutoff_hz", k.difference_cutoff_hz, 0.01, nyquist)?;
        c.range("control.abg_alpha", k.abg_alpha, 1e-6, 1.0)?;
        c.range("control.lae_zeta", k.lae_zeta, 0.05, 10.0)?;
        c.range(
            "control.lae_bandwidth_hz",
            k.lae_bandwidth_hz,
            0.01,
            1.0 / (std::f64::consts::PI * l.tick_period_s),
        )?;
        c.range("control.kalman_lag_s", k.kalman_lag_s, l.tick_period_s, 10.0)?;
        c.range(
            "control.kalman_velocity_noise_m_per_s",
            k.kalman_velocity_noise_m_per_s,
            1e-9,
            1.0,
        )?;
        c.range(
            "control.kalman_bias_noise_m_per_s",
            k.kalman_bias_noise_m_per_s,
            0.0,
            1.0,
        )?;

        let sc = &self.supply_control;
        c.range(
            "supply_control.running_average_points",
            sc.running_average_points as f64,
            1.0,
            64.0,
        )?;
        c.range(
            "supply_control.thesis_kff_percent_per_psi",
            sc.thesis_kff_percent_per_psi,
            0.0,
            100.0,
        )?;
        c.range("supply_control.thesis_kp_percent", sc.thesis_kp_percent, 0.0, 100.0)?;
        c.range(
            "supply_control.thesis_ki_percent_per_tick",
            sc.thesis_ki_percent_per_tick,
            0.0,
            10.0,
        )?;
        c.range(
            "supply_control.thesis_error_unit_pa",
            sc.thesis_error_unit_pa,
            1e-3,
            1e5,
        )?;
        c.range("supply_control.flow_valve_dead_band", sc.flow_valve_dead_band, 0.0, 0.9)?;
        c.range(
            "supply_control.flow_valve_saturation",
            sc.flow_valve_saturation,
            sc.flow_valve_dead_band + 0.01,
            2.0,
        )?;
        c.range(
            "supply_control.flow_valve_linear_max_duty",
            sc.flow_valve_linear_max_duty,
            sc.flow_valve_dead_band + 0.01,
            1.0,
        )?;
        c.range(
            "supply_control.model_bandwidth_rad_per_s",
            sc.model_bandwidth_rad_per_s,
            0.1,
            0.3 / l.tick_period_s,
        )?;
        c.range(
            "supply_control.model_integral_rad_per_s",
            sc.model_integral_rad_per_s,
            0.0,
            sc.model_bandwidth_rad_per_s,
        )?;
        c.range(
            "supply_control.model_step_flow_fraction",
            sc.model_step_flow_fraction,
            0.05,
            1.0,
        )?;
        c.range(
            "supply_control.model_approach_time_s",
            sc.model_approach_time_s,
            0.0,
            1.0,
        )?;
        c.range(
            "supply_control.model_bias_flow_fraction",
            sc.model_bias_flow_fraction,
            0.0,
            0.5,
        )?;
        c.range(
            "supply_control.pump_loss_after_s",
            sc.pump_loss_after_s,
            l.tick_period_s,
            10.0,
        )?;

        let sp = &self.spread;
        for (key, value) in [
            ("spread.discharge_coeff_rel_std", sp.discharge_coeff_rel_std),
            ("spread.coulomb_friction_rel_std", sp.coulomb_friction_rel_std),
            ("spread.viscous_damping_rel_std", sp.viscous_damping_rel_std),
            ("spread.leakage_rel_std", sp.leakage_rel_std),
            ("spread.opening_delay_rel_std", sp.opening_delay_rel_std),
        ] {
            c.range(key, value, 0.0, 0.3)?;
        }

        for (i, o) in self.pin_override.iter().enumerate() {
            let [x, y] = o.pin;
            if x >= d.cols || y >= d.rows {
                return Err(c.inconsistent(format!(
                    "`pin_override[{i}].pin` = [{x}, {y}] is outside the {}x{} device (x < {}, y < {})",
                    d.cols, d.rows, d.cols, d.rows
                )));
            }
            let key = |name: &str| format!("pin_override[{i}].{name}");
            let checks = [
                ("supply_discharge_coeff", o.supply_discharge_coeff, 0.01, 1.0),
                ("sink_discharge_coeff", o.sink_discharge_coeff, 0.01, 1.0),
                ("coulomb_friction_n", o.coulomb_friction_n, 0.0, 100.0),
                ("viscous_damping_n_s_per_m", o.viscous_damping_n_s_per_m, 0.0, 1e3),
                ("leakage_m3_per_pa_s", o.leakage_m3_per_pa_s, 0.0, 1e-9),
                ("opening_delay_s", o.opening_delay_s, 0.0, period),
                ("sensor_zero_count", o.sensor_zero_count, 0.0, full_scale),
            ];
            for (name, value, min, max) in checks {
                if let Some(value) = value {
                    c.range(&key(name), value, min, max)?;
                }
            }
        }
        if let Some(ff) = &self.feedforward {
            let pins = d.rows * d.cols;
            for (name, values, min, max) in [
                ("up_slope_s_per_m", &ff.up_slope_s_per_m, 0.1, 100.0),
                ("up_offset", &ff.up_offset, 0.0, 0.9),
                ("down_slope_s_per_m", &ff.down_slope_s_per_m, 0.1, 100.0),
                ("down_offset", &ff.down_offset, 0.0, 0.9),
            ] {
                if values.len() != pins {
                    return Err(c.inconsistent(format!(
                        "`feedforward.{name}` has {} values; the {}x{} device needs one per pin ({pins})",
                        values.len(),
                        d.cols,
                        d.rows
                    )));
                }
                for (i, &v) in values.iter().enumerate() {
                    c.range(&format!("feedforward.{name}[{i}]"), v, min, max)?;
                }
            }
        }
        if let Some(cal) = &self.calibration {
            cal.validate(d, &c)?;
        }
        if let Some(o) = &self.observers {
            let n = o.pio_gamma.len();
            let square = o.pio_phi.len() == n && o.pio_phi.iter().all(|r| r.len() == n);
            if n == 0 || !square || o.pio_f.len() != n || o.pio_l1.len() != n {
                return Err(c.inconsistent(format!(
                    "`observers`: pio_phi must be {n}x{n} and pio_f, pio_l1 of length {n} like pio_gamma"
                )));
            }
            let all = o
                .pio_phi
                .iter()
                .flatten()
                .chain(&o.pio_gamma)
                .chain(&o.pio_f)
                .chain(&o.pio_l1)
                .chain([&o.pio_l2, &o.dob_force_per_input]);
            if let Some(bad) = all.into_iter().find(|v| !v.is_finite()) {
                return Err(c.inconsistent(format!("`observers` holds a non-finite value ({bad})")));
            }
            for (name, den) in [
                ("dob_valve_den", &o.dob_valve_den),
                ("dob_q_den", &o.dob_q_den),
                ("dob_inverse_den", &o.dob_inverse_den),
            ] {
                if den.first().is_none_or(|a0| *a0 == 0.0 || !a0.is_finite()) {
                    return Err(c.inconsistent(format!("`observers.{name}` must start with a finite, non-zero a0")));
                }
            }
            c.range("observers.dt_s", o.dt_s, 1e-5, 0.1)?;
            c.range("observers.dob_delay", o.dob_delay as f64, 0.0, 16.0)?;
            c.range("observers.valid_min_speed_m_per_s", o.valid_min_speed_m_per_s, 0.0, 1.0)?;
        }
        Ok(())
    }

    /// Hydraulic capacitance of the bottom chamber, m³/Pa: oil and membrane compliances in
    /// series (eq. 4.13), `C1 = V (1/βf + 1/βc)`.
    pub fn bottom_capacitance_m3_per_pa(&self) -> f64 {
        self.pin.chamber_volume_m3 * (1.0 / self.fluid.bulk_modulus_pa + 1.0 / self.pin.membrane_bulk_modulus_pa)
    }

    /// The override entry of a pin, if the file has one.
    pub fn override_for(&self, x: usize, y: usize) -> Option<&PinOverride> {
        self.pin_override.iter().find(|o| o.pin == [x, y])
    }
}

impl fmt::Display for DeviceFile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} ({}x{}): {}",
            self.device.name, self.device.cols, self.device.rows, self.device.description
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GT_5X5: &str = super::GT_5X5_TOML;

    fn with(text: &str, from: &str, to: &str) -> String {
        assert!(text.contains(from), "test setup: {from:?} not in the device file");
        text.replacen(from, to, 1)
    }

    #[test]
    fn the_shipped_device_file_is_valid() {
        let file = DeviceFile::from_toml_str(GT_5X5, "gt-5x5").unwrap();
        assert_eq!((file.device.rows, file.device.cols), (5, 5));
        // C1 = V (1/βf + 1/βc): the membrane dominates.
        let c1 = file.bottom_capacitance_m3_per_pa();
        assert!((c1 - 4e-6 * (1.0 / 9.58e8 + 1.0 / 7e6)).abs() < 1e-20);
    }

    #[test]
    fn unknown_keys_are_rejected_with_their_name() {
        let text = with(GT_5X5, "mass_kg = 0.01445", "mass_kg = 0.01445\nmass_grams = 14.45");
        let err = DeviceFile::from_toml_str(&text, "test").unwrap_err().to_string();
        assert!(err.contains("mass_grams"), "{err}");
    }

    #[test]
    fn missing_keys_are_rejected_with_their_name() {
        let text = with(GT_5X5, "mass_kg = 0.01445", "");
        let err = DeviceFile::from_toml_str(&text, "test").unwrap_err().to_string();
        assert!(err.contains("mass_kg"), "{err}");
    }

    #[test]
    fn a_value_of_the_wrong_type_is_said_in_words_not_in_rust_types() {
        for (from, to, words) in [
            ("rows = 5", "rows = -3", "expected a whole number, 0 or more"),
            ("mass_kg = 0.01445", "mass_kg = \"fast\"", "expected a number"),
        ] {
            let err = DeviceFile::from_toml_str(&with(GT_5X5, from, to), "test")
                .unwrap_err()
                .to_string();
            assert!(
                err.contains(words) && !err.contains("usize") && !err.contains("f64"),
                "{err}"
            );
        }
    }

    #[test]
    fn out_of_range_values_name_key_value_and_range() {
        let text = with(GT_5X5, "mass_kg = 0.01445", "mass_kg = -1.0");
        let err = DeviceFile::from_toml_str(&text, "test").unwrap_err().to_string();
        assert!(
            err.contains("pin.mass_kg") && err.contains("-1") && err.contains("0.0001 <= value <= 10"),
            "{err}"
        );
        let text = with(GT_5X5, "\nspool_overlap = 0.45", "\nspool_overlap = nan");
        let err = DeviceFile::from_toml_str(&text, "test").unwrap_err().to_string();
        assert!(err.contains("valve.spool_overlap") && err.contains("NaN"), "{err}");
    }

    #[test]
    fn inconsistent_values_are_rejected() {
        let text = with(GT_5X5, "top_area_m2 = 6.88e-6", "top_area_m2 = 9e-6");
        let err = DeviceFile::from_toml_str(&text, "test").unwrap_err().to_string();
        assert!(err.contains("top_area_m2") && err.contains("bottom_area_m2"), "{err}");
        let text = format!("{GT_5X5}\n[[pin_override]]\npin = [7, 0]\n");
        let err = DeviceFile::from_toml_str(&text, "test").unwrap_err().to_string();
        assert!(err.contains("pin_override[0].pin"), "{err}");
    }

    #[test]
    fn overrides_are_found_by_pin() {
        let text = format!("{GT_5X5}\n[[pin_override]]\npin = [1, 2]\ncoulomb_friction_n = 0.08\n");
        let file = DeviceFile::from_toml_str(&text, "test").unwrap();
        assert_eq!(file.override_for(1, 2).and_then(|o| o.coulomb_friction_n), Some(0.08));
        assert!(file.override_for(0, 0).is_none());
    }
}
