"""The supply level: the supply line's pressure controllers, the setpoints it takes, regulating
it at a setpoint or along a profile, and releasing it to its regulator.

Reads ``device``, ``mode``, ``supply_min_psi`` and ``supply_max_psi``; writes
``_supply_controller`` (the controller in use, which telemetry reports while the line is
regulated).
"""

from __future__ import annotations

import math

from ...units import PSI
from ..protocol import Choice, SupplySpec, SupplyState
from .core import RequestError

#: What each supply-pressure controller of the device is (:attr:`Device.SUPPLY_CONTROLLERS`).
SUPPLY_CONTROLLERS = {
    "default": "The line model inverted: fast and robust",
    "thesis": "The thesis' law: feed-forward on the inlet, PI on the outlet (eq. 6.12-6.15)",
}


class SupplyService:
    """The supply line (a mixin of :class:`~digital_clay.server.service.DeviceService`)."""

    # --- the supply line -------------------------------------------------------------------

    def supply_spec(self) -> SupplySpec:
        """The supply-pressure controllers and the setpoints taken, psi."""
        controllers = [Choice(name=c, description=SUPPLY_CONTROLLERS.get(c, f"the {c} controller"))
                       for c in self.device.SUPPLY_CONTROLLERS]
        return SupplySpec(controllers=controllers, min_psi=self.supply_min_psi, max_psi=self.supply_max_psi)

    def _supply_now(self, snap: dict) -> tuple[float | None, str | None, bool]:
        """Setpoint (psi, None when not regulating), controller in use and the pump-lost flag,
        from a snapshot. A stop (STOP ALL, the mode off) releases the line inside the loop, so
        the snapshot says whether it is regulated."""
        target = float(snap.get("supply_target_pa", math.nan))
        regulating = math.isfinite(target)
        return (round(target / PSI, 3) if regulating else None, self._supply_controller if regulating else None,
                bool(snap.get("supply_lost", False)))

    def supply_state(self) -> SupplyState:
        """The supply line now (see :class:`SupplyState`)."""
        snap = self.device.snapshot()
        target, controller, lost = self._supply_now(snap)
        return SupplyState(**self.supply_spec().model_dump(), pressure_psi=round(snap["line_pressure_pa"] / PSI, 3),
                           target_psi=target, controller=controller, lost=lost)

    def set_supply(self, psi: float | None, controller: str = "default", times_s: list[float] | None = None,
                   profile_psi: list[float] | None = None) -> dict:
        """Regulate the supply line at ``psi`` (gauge), or along the profile ``times_s`` (s from
        now) / ``profile_psi``, with ``controller``. A bad setpoint, profile or controller is
        refused and the present setpoint stays; refused while the mode is ``off`` (the safe
        state keeps the line on its regulator)."""
        controllers = self.device.SUPPLY_CONTROLLERS
        if controller not in controllers:
            raise RequestError(f"supply controller {controller!r} is not available; controllers: "
                               f"{', '.join(controllers)}")
        profile = times_s is not None or profile_psi is not None
        if profile == (psi is not None):
            raise RequestError("give either psi (one setpoint) or times_s with profile_psi (a profile), not "
                               f"{'both' if profile else 'neither'}; setpoints in "
                               f"[{self.supply_min_psi:.2f}, {self.supply_max_psi:.2f}] psi")
        if profile:
            times_s, values = list(times_s or []), list(profile_psi or [])
            if not values or len(times_s) != len(values):
                raise RequestError(f"a supply profile needs as many times_s as profile_psi, at least one; got "
                                   f"{len(times_s)} and {len(values)}")
            last = 0.0
            for i, t in enumerate(times_s):
                if not math.isfinite(t) or t < last:
                    raise RequestError(f"times_s[{i}] = {t} is not allowed: profile times are finite seconds from "
                                       "now, from 0 and non-decreasing")
                last = t
        else:
            times_s, values = [0.0], [psi]
        for i, value in enumerate(values):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not self.supply_min_psi <= value <= self.supply_max_psi:
                name = "psi" if not profile else f"profile_psi[{i}]"
                raise RequestError(f"{name} = {value} is not allowed: the supply setpoint must be a finite number "
                                   f"of psi (gauge) in [{self.supply_min_psi:.2f}, {self.supply_max_psi:.2f}] psi, "
                                   "from the pressure that holds the pins to the regulator's")
        if self.mode != "display":
            raise RequestError(f"the mode is {self.mode!r} (the safe state: the supply line stays on its regulator): "
                               "switch the mode to 'display' first", kind="unavailable", status=409)
        self.check_running()
        try:
            setpoint = float(psi) * PSI if not profile else (times_s, [float(v) * PSI for v in values])
            self.device.set_supply_pressure(setpoint, controller=controller)
        except (ValueError, TypeError) as e:
            raise RequestError(f"{e} (allowed: [{self.supply_min_psi:.2f}, {self.supply_max_psi:.2f}] psi)") from None
        self._supply_controller = controller
        if profile:
            return {"points": len(values), "duration_s": float(times_s[-1]), "first_psi": float(values[0]),
                    "last_psi": float(values[-1]), "controller": controller}
        return {"target_psi": float(psi), "controller": controller}

    def release_supply(self) -> dict:
        """Stop regulating: the supply line goes back on its regulator."""
        self.check_running()
        self.device.release_supply()
        self._supply_controller = None
        return {"target_psi": None, "controller": None}
