//! The safety supervisor, the last step of every tick: commands that are not finite or out of
//! range never reach the device. The tick's commands are replaced by the safe state (every
//! valve closed, every column sealed) and a fault is counted; the loop goes on.
//!
//! It also watches the supply: a line that stays under the holding pressure while it is fed
//! (the source valve open or the inlet driven), or that a regulator holds more than a margin
//! under its setpoint with the inlet wide open, for longer than a set time has lost its pump,
//! and the supervisor says so in [`Signals::supply_lost`] until the pressure comes back — or,
//! once the supply stage has sealed the line against the dead pump
//! ([`Signals::supply_loss_held`]), until a new supply command.

use crate::io::Commands;
use crate::stage::Signals;

/// An inlet duty at or above this is the inlet wide open.
const WIDE_OPEN_DUTY: f64 = 0.95;
/// How far under its setpoint a line may stay with its inlet wide open before the pump counts
/// as lost, Pa (1 psi).
const STARVED_MARGIN_PA: f64 = 6894.757;

/// How far under the holding pressure a fed line must fall before the pump counts as lost,
/// Pa (1 psi): a line regulated at the lowest setpoint (the holding pressure itself) rides its
/// sensor's noise and the regulator's ripple around it.
pub const PUMP_LOSS_MARGIN_PA: f64 = 6894.757;
/// A low line that has risen this much since it was first seen low is filling, not starved,
/// Pa (0.5 psi): a step from a vented line spends its first tenths of a second under the
/// holding pressure.
const FILLING_PA: f64 = 3447.4;

/// Checks each tick's commands and the supply, and counts the ticks it made safe.
#[derive(Debug, Clone, Default)]
pub struct Supervisor {
    faults: u64,
    /// The pump watch: the holding pressure (Pa) and how many ticks under it mean a lost pump.
    pump_watch: Option<(f64, u64)>,
    starved_ticks: u64,
    /// The line's pressure when it was last seen starting to starve (or filling), Pa.
    starved_from: f64,
}

impl Supervisor {
    /// A supervisor that also watches the supply line: more than [`PUMP_LOSS_MARGIN_PA`]
    /// under `holding_pa` for `ticks` ticks while fed means the pump is lost.
    pub fn with_pump_watch(holding_pa: f64, ticks: u64) -> Self {
        Self {
            pump_watch: Some((holding_pa - PUMP_LOSS_MARGIN_PA, ticks.max(1))),
            ..Self::default()
        }
    }

    /// Check `commands`; make them safe if any value is invalid. Returns whether it did.
    /// Watches the supply line's pressure the supply stage published in `signals`.
    pub fn check(&mut self, signals: &mut Signals, commands: &mut Commands) -> bool {
        if let Some((holding, limit)) = self.pump_watch {
            let fed = !signals.supply_open_loop && (commands.supply_source_open || commands.supply_inlet_duty > 0.0);
            let p = signals.line_pressure_pa;
            let target = signals.supply_target_pa;
            let short =
                target.is_finite() && commands.supply_inlet_duty >= WIDE_OPEN_DUTY && p < target - STARVED_MARGIN_PA;
            let starving = fed && p.is_finite() && (p < holding || short);
            if !starving || self.starved_ticks == 0 || p > self.starved_from + FILLING_PA {
                // Not starving, or starting to, or filling: count from here.
                self.starved_from = p;
                self.starved_ticks = u64::from(starving);
            } else {
                self.starved_ticks += 1;
            }
            signals.supply_lost = self.starved_ticks >= limit || signals.supply_loss_held;
        }
        if commands.is_valid() {
            return false;
        }
        commands.make_safe();
        self.faults += 1;
        true
    }

    /// Ticks made safe so far.
    pub fn faults(&self) -> u64 {
        self.faults
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick(s: &mut Supervisor, signals: &mut Signals, line_pa: f64, target_pa: f64, inlet: f64) -> bool {
        let mut commands = Commands::safe(1, 1);
        commands.supply_source_open = target_pa.is_nan();
        commands.supply_inlet_duty = inlet;
        signals.line_pressure_pa = line_pa;
        signals.supply_target_pa = target_pa;
        s.check(signals, &mut commands);
        signals.supply_lost
    }

    #[test]
    fn a_lost_pump_is_reported_under_the_holding_pressure_or_short_of_the_setpoint() {
        let (holding, after) = (82.7e3, 200);
        let mut s = Supervisor::with_pump_watch(holding, after);
        let mut signals = Signals::new(1, 1);
        // Healthy: on the regulator at 25 psi, then regulated at 18 psi.
        assert!(!(0..1000).any(|_| tick(&mut s, &mut signals, 172e3, f64::NAN, 0.0)));
        assert!(!(0..1000).any(|_| tick(&mut s, &mut signals, 124e3, 124e3, 0.6)));
        // The regulator under the holding pressure: reported after 200 ticks, not before.
        let first = (0..400).position(|_| tick(&mut s, &mut signals, 50e3, f64::NAN, 0.0));
        assert_eq!(first, Some(after as usize - 1));
        // The pressure back: the report clears.
        assert!(!tick(&mut s, &mut signals, 172e3, f64::NAN, 0.0));
        // Regulating 20 psi with the inlet wide open and the line stuck at 16 psi: reported.
        let short = (0..400).position(|_| tick(&mut s, &mut signals, 110e3, 138e3, 1.0));
        assert_eq!(short, Some(after as usize - 1));
        // The same shortfall with the inlet not saturated is the loop's business, not a fault.
        assert!(!tick(&mut s, &mut signals, 110e3, 138e3, 0.5));
    }
}
