//! The control stage of the cell level: per pin, open-loop duty, displacement P (eq. 3.14) or
//! velocity feed-forward + P + D (eq. 3.15) on the published velocity estimate.
//!
//! Row `r`'s closed loops act on pin `(0, r)`: with one column each row valve has one pin. On
//! an array the surface stage decides which pins a row valve serves; while it owns the valves
//! ([`crate::stage::Signals::valves_owned`]) this stage still runs its laws (their state stays
//! continuous) but writes no command.
//!
//! The feed-forward lines were identified at the regulator's pressure; with the supply line
//! regulated lower, a duty lifts a pin slower by the orifice law (the square root of the drop
//! from the line to the chamber), so an upward target speed is looked up on the line as the
//! speed it would take at the regulator's pressure.

use super::feedforward::DutyLine;
use super::{check_target, CellCommand, ControlMode, Gains};
use crate::params::{ControlParams, DeviceFile};
use crate::physics::PinModel;
use crate::stage::{check_index, finite_in, ChannelHandle, Channels, LoopEvent, Rejected, Stage, Tick};

/// Per-pin closed loops and raw duties.
pub struct ControlStage {
    rows: usize,
    cols: usize,
    params: ControlParams,
    stroke_m: f64,
    lines: Vec<DutyLine>,
    /// The regulator's pressure the lines were identified at, and the chamber pressure that
    /// holds a pin, Pa.
    line_supply: f64,
    rest_pressure: f64,
    mode: Vec<ControlMode>,
    target: Vec<f64>,
    open_duty: Vec<f64>,
    gains: Vec<Gains>,
    previous_error: Vec<f64>,
    pin_duty: Vec<f64>,
    column_open: Vec<bool>,
    target_height: ChannelHandle,
    target_velocity: ChannelHandle,
    mode_channel: ChannelHandle,
}

impl ControlStage {
    /// Controllers for `rows × cols` pins with their feed-forward lines: everything in open
    /// loop at zero duty, columns open, the device file's default gains.
    pub fn new(file: &DeviceFile, rows: usize, cols: usize, lines: Vec<DutyLine>, channels: &mut Channels) -> Self {
        let params = &file.control;
        let stroke_m = file.pin.stroke_m;
        let pins = rows * cols;
        assert_eq!(lines.len(), pins, "one feed-forward line per pin");
        Self {
            rows,
            cols,
            params: params.clone(),
            stroke_m,
            lines,
            line_supply: file.supply.supply_pressure_pa,
            rest_pressure: PinModel::nominal(file).rest_pressure(),
            mode: vec![ControlMode::OpenLoop; pins],
            target: vec![0.0; pins],
            open_duty: vec![0.0; pins],
            gains: vec![Gains::defaults(params); pins],
            previous_error: vec![0.0; pins],
            pin_duty: vec![0.0; pins],
            column_open: vec![true; cols],
            target_height: channels.register("target_height_m", f64::NAN),
            target_velocity: channels.register("target_velocity_m_per_s", f64::NAN),
            mode_channel: channels.register("control_mode", f64::NAN),
        }
    }

    /// The feed-forward duty lines, per pin.
    pub fn lines(&self) -> &[DutyLine] {
        &self.lines
    }
}

impl Stage for ControlStage {
    type Command = CellCommand;

    fn name(&self) -> &'static str {
        "control"
    }

    fn accept(&mut self, command: &CellCommand) -> Result<(), Rejected> {
        let pins = self.rows * self.cols;
        match *command {
            CellCommand::RowDuty { row, duty } => {
                check_index(row, self.rows)?;
                let pin = row * self.cols;
                self.open_duty[pin] = finite_in("row duty", duty, -1.0, 1.0)?;
                self.mode[pin] = ControlMode::OpenLoop;
            }
            CellCommand::ColumnOpen { col, open } => {
                self.column_open[check_index(col, self.cols)?] = open;
            }
            CellCommand::Track { pin, mode, target } => {
                check_index(pin, pins)?;
                let target = check_target(mode, target, &self.params, self.stroke_m)?;
                if self.mode[pin] != mode {
                    self.previous_error[pin] = 0.0;
                }
                self.mode[pin] = mode;
                self.target[pin] = target;
            }
            CellCommand::Gains { pin, gains } => {
                check_index(pin, pins)?;
                gains.check(&self.params)?;
                self.gains[pin] = gains;
            }
        }
        Ok(())
    }

    fn on_event(&mut self, event: LoopEvent) {
        match event {
            LoopEvent::StopAll => {
                self.mode.fill(ControlMode::OpenLoop);
                self.open_duty.fill(0.0);
            }
            LoopEvent::Reset => self.previous_error.fill(0.0),
            LoopEvent::DirectControl => {}
        }
    }

    fn update(&mut self, tick: &mut Tick<'_>) {
        let heights = &tick.sensors.heights_m;
        let velocity = &tick.signals.velocity;
        // How much faster than at the regulator's pressure a duty lifts a pin now (≤ 1 when
        // the line is regulated lower; 1 without a measured line pressure).
        let line = tick.signals.line_pressure_pa;
        let lift_scale = if line.is_finite() {
            let drop = |p: f64| (p - self.rest_pressure).max(0.0);
            (drop(line) / drop(self.line_supply).max(1.0)).sqrt().clamp(0.05, 2.0)
        } else {
            1.0
        };
        for i in 0..heights.len() {
            let g = &self.gains[i];
            let duty = match self.mode[i] {
                ControlMode::OpenLoop => self.open_duty[i],
                ControlMode::Displacement => (g.kp * (self.target[i] - heights[i])).clamp(-g.duty_limit, g.duty_limit),
                ControlMode::Velocity => {
                    let error = self.target[i] - velocity[i];
                    let speed = if self.target[i] > 0.0 {
                        self.target[i] / lift_scale
                    } else {
                        self.target[i]
                    };
                    let u =
                        g.ff_scale * self.lines[i].duty(speed) + g.kv * error + g.kd * (error - self.previous_error[i]);
                    self.previous_error[i] = error;
                    u.clamp(-g.duty_limit, g.duty_limit)
                }
            };
            self.pin_duty[i] = duty;
        }
        let [height_out, velocity_out, mode_out] =
            tick.channels
                .get_many_mut([self.target_height, self.target_velocity, self.mode_channel]);
        for (i, &mode) in self.mode.iter().enumerate() {
            let (h, v) = match mode {
                ControlMode::Displacement => (self.target[i], f64::NAN),
                ControlMode::Velocity => (f64::NAN, self.target[i]),
                ControlMode::OpenLoop => (f64::NAN, f64::NAN),
            };
            height_out[i] = h;
            velocity_out[i] = v;
            mode_out[i] = mode as u8 as f64;
        }
        if !tick.signals.valves_owned {
            let out = &mut *tick.commands;
            for (r, duty) in out.row_duty.iter_mut().enumerate() {
                *duty = self.pin_duty[r * self.cols];
            }
            out.column_open.copy_from_slice(&self.column_open);
        }
    }
}
