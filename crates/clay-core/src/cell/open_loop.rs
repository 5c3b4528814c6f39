//! A stage that passes raw duties and column states straight to the valves: the experiments'
//! and the runtime tests' controller.

use super::CellCommand;
use crate::stage::{check_index, finite_in, LoopEvent, Rejected, Stage, Tick};

/// Raw duties per row and states per column, applied as given.
#[derive(Debug, Clone)]
pub struct OpenLoop {
    duty: Vec<f64>,
    column_open: Vec<bool>,
}

impl OpenLoop {
    /// All valves closed, all columns open (so that duties move the pins).
    pub fn new(rows: usize, cols: usize) -> Self {
        Self {
            duty: vec![0.0; rows],
            column_open: vec![true; cols],
        }
    }

    /// The duties currently applied.
    pub fn duty(&self) -> &[f64] {
        &self.duty
    }
}

impl Stage for OpenLoop {
    type Command = CellCommand;

    fn name(&self) -> &'static str {
        "open-loop"
    }

    fn accept(&mut self, command: &CellCommand) -> Result<(), Rejected> {
        match *command {
            CellCommand::RowDuty { row, duty } => {
                let row = check_index(row, self.duty.len())?;
                self.duty[row] = finite_in("row duty", duty, -1.0, 1.0)?;
            }
            CellCommand::ColumnOpen { col, open } => {
                let col = check_index(col, self.column_open.len())?;
                self.column_open[col] = open;
            }
            // Open loop has no closed loops to track with or tune.
            CellCommand::Track { .. } | CellCommand::Gains { .. } => return Err(Rejected::Unsupported),
        }
        Ok(())
    }

    fn on_event(&mut self, event: LoopEvent) {
        if event == LoopEvent::StopAll {
            self.duty.fill(0.0);
        }
    }

    fn update(&mut self, tick: &mut Tick<'_>) {
        if !tick.signals.valves_owned {
            tick.commands.row_duty.copy_from_slice(&self.duty);
            tick.commands.column_open.copy_from_slice(&self.column_open);
        }
    }
}
