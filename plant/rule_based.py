"""What buildings run today, and what a room falls back to when its agent is missing: a heating
curve with night setback on the CCA, a PI loop per room on its convector, blinds by a solar
threshold when the room is warm (slats closed when it is hot), light by daylight. The settings are the scenario's ``[baseline]`` table.

- **CCA**: a heating curve on the damped outdoor temperature (first-order filtered, time constant
  ``outdoor_filter_h``), as TABS are run: the flow share falls linearly from 1 at
  ``heating_curve_design_K`` to 0 at ``heating_curve_balance_K``. Outside occupied periods the
  curve is shifted down by ``cca_night_setback_K`` (night setback), except in the last
  ``CCA_PREHEAT_H`` before occupancy, when the slab is charged for the day. The supply temperature
  is fixed in the model, so the curve sets the circuit's mass flow. It depends on the weather and
  the clock only. The curve gives the share of the circuit's full heat output, turned into a flow
  through the slab's effectiveness as for the convector below (at small flows the heat grows with
  the flow, at large ones hardly at all).
- **Convector**: a PI loop on the room air, its set-point ``setpoint_margin_K`` above the lower
  comfort bound, raised to the occupied bound ``preheat_h`` before occupancy (early start). The PI
  output is the share of the convector's full heat output; the valve turns it into a mass flow
  through the convector's own effectiveness (what an equal-percentage valve does for a real
  emitter), so the loop gain does not change with the flow. Conditional integration: the integral
  holds while the output is saturated and the error would drive it further (no wind-up). While the
  room's blinds are lowered (the sun is keeping it warm) the set-point is the bound itself, without
  the margin: the convector does not heat a room the sun is overheating.
- **Blinds** (sun protection, :meth:`RuleBasedController.blinds`): lowered, slats at BLIND_SLAT_DEG,
  when the facade irradiance exceeds ``blinds_irradiance_W_m2`` and the room is ``blinds_margin_K``
  above the PI set-point; raised when the irradiance falls below the threshold or the room below the
  lower bound (temperature hysteresis). Slats close (``slat_angle_max_deg``) when the room is
  ``blinds_closed_margin_K`` above the set-point (overheating protection, the lamps make up the
  light) or no light is wanted. **Light** makes up the daylight to the set-point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.physics import CP_WATER, INPUT_NAMES, BuildingPhysics

BLIND_SLAT_DEG = 45.0  # slat angle of lowered blinds
CCA_PREHEAT_H = 4.0  # the CCA's setback ends this long before occupancy: the slab takes hours to charge


def effectiveness_share(mass_flow: float, mass_flow_max: float, ua_W_K: float) -> float:
    """Heat output at ``mass_flow`` as a share of the output at ``mass_flow_max`` (same supply and
    room temperatures): m (1 - exp(-UA / (m cp))) over the same at full flow."""

    def output(m: float) -> float:
        return m * (1.0 - np.exp(-ua_W_K / (m * CP_WATER))) if m > 0 else 0.0

    return output(mass_flow) / output(mass_flow_max)


def valve_mass_flow(share: float, mass_flow_max: float, ua_W_K: float) -> float:
    """The mass flow whose heat output is ``share`` of the full flow's (inverse of
    :func:`effectiveness_share`, by bisection: the output rises monotonically with the flow)."""
    if share <= 0.0:
        return 0.0
    if share >= 1.0:
        return mass_flow_max
    lo, hi = 0.0, mass_flow_max
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if effectiveness_share(mid, mass_flow_max, ua_W_K) < share:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def heating_curve_share(damped_outdoor_K: float, balance_K: float, design_K: float, setback_K: float) -> float:
    """The CCA's flow share: 1 at ``design_K``, 0 at ``balance_K - setback_K``, linear between
    (a parallel shift of the curve by the setback), clipped to [0, 1]."""
    return float(np.clip((balance_K - setback_K - damped_outdoor_K) / (balance_K - design_K), 0.0, 1.0))


def ahead(values: np.ndarray, step: int, hours: float, sampling_s: float) -> np.ndarray:
    """``values[step]`` and the values of the intervals that start within ``hours`` after it
    (as many as the array holds)."""
    lead = int(np.ceil(hours * 3600.0 / sampling_s - 1e-9))
    return np.asarray(values)[step : step + lead + 1]


@dataclass
class RuleBasedController:
    physics: BuildingPhysics
    sampling_s: float
    integral_K_h: dict[str, float] = field(default_factory=dict)
    damped_outdoor_K: dict[str, float] = field(default_factory=dict)
    blinds_down: dict[str, bool] = field(default_factory=dict)

    @property
    def settings(self):
        return self.physics.scenario.baseline

    def setpoint_bound(self, comfort_lower_K: np.ndarray, step: int) -> float:
        """The lower comfort bound the PI holds at ``step``: the highest one of the next ``preheat_h``
        (so the room is at the occupied bound when occupancy begins)."""
        return float(np.max(ahead(comfort_lower_K, step, self.settings.preheat_h, self.sampling_s)))

    def cca_charging(self, occupied: np.ndarray, step: int) -> bool:
        """Whether the CCA runs on its full curve at ``step``: in or within CCA_PREHEAT_H of an occupied period."""
        return bool(np.any(ahead(occupied, step, CCA_PREHEAT_H, self.sampling_s)))

    def room_inputs(
        self, room_id: str, air_K: float, outdoor_K: float, irradiance: float, lower_K: float, setpoint_lux: float, charging: bool = True
    ) -> np.ndarray:
        """One room's inputs for the next period (per INPUT_NAMES); updates that room's PI and filter state.

        ``lower_K`` is the bound the PI holds (:meth:`setpoint_bound`); ``charging`` False applies
        the CCA's night setback (:meth:`cca_charging`)."""
        s = self.settings
        room = self.physics.scenario.room(room_id)
        circuit = self.physics.scenario.circuit_of(room_id)
        position, slat = self.blinds(room_id, air_K, irradiance, lower_K, setpoint_lux)
        # convector: PI on the heat share, conditional integration; no margin while the sun is shaded off
        error = lower_K + (0.0 if position > 0.0 else s.setpoint_margin_K) - air_K
        integral = self.integral_K_h.get(room_id, 0.0)
        unclipped = s.proportional_gain_per_K * (error + integral / s.integral_time_h)
        share = float(np.clip(unclipped, 0.0, 1.0))
        if 0.0 < unclipped < 1.0 or (unclipped <= 0.0 < error) or (unclipped >= 1.0 > 0 > error):
            integral += error * self.sampling_s / 3600.0
        self.integral_K_h[room_id] = integral
        cv = room.convector
        convector = valve_mass_flow(share, cv.mass_flow_max_kg_s, cv.ua_W_K)
        # CCA: heating curve on the damped outdoor temperature, night setback
        previous = self.damped_outdoor_K.get(room_id, outdoor_K)
        weight = 1.0 if s.outdoor_filter_h <= 0 else 1.0 - np.exp(-self.sampling_s / (3600.0 * s.outdoor_filter_h))
        damped = previous + weight * (outdoor_K - previous)
        self.damped_outdoor_K[room_id] = damped
        setback = 0.0 if charging else s.cca_night_setback_K
        curve = heating_curve_share(damped, s.heating_curve_balance_K, s.heating_curve_design_K, setback)
        cca = 0.0 if circuit is None else valve_mass_flow(curve, circuit.mass_flow_max_kg_s, circuit.ua_W_m2K * room.floor_area_m2)
        daylight = float(self.physics.daylight_illuminance(room_id, position, slat, irradiance))
        light = max(0.0, setpoint_lux - daylight)
        row = {
            "convector_mass_flow_kg_s": convector,
            "cca_mass_flow_kg_s": float(cca),
            "blind_position": position,
            "slat_angle_deg": slat,
            "artificial_illuminance_lux": light,
        }
        return np.array([row[name] for name in INPUT_NAMES])

    def blinds(self, room_id: str, air_K: float, irradiance: float, lower_K: float, setpoint_lux: float) -> tuple[float, float]:
        """(blind position, slat angle) of one room for the next period; updates its blinds state.

        Lowered when the facade ``irradiance`` exceeds ``blinds_irradiance_W_m2`` and the room is
        ``blinds_margin_K`` above the PI set-point (``lower_K + setpoint_margin_K``); once lowered,
        raised only when the irradiance falls to the threshold or the room below ``lower_K``. Lowered
        slats stand at BLIND_SLAT_DEG, closed (the blinds' ``slat_angle_max_deg``) when the room is
        ``blinds_closed_margin_K`` above the set-point or ``setpoint_lux`` is 0. A room without a
        window has no blinds to move."""
        s = self.settings
        if not self.physics.has_window(room_id):
            return 0.0, 0.0
        setpoint_K = lower_K + s.setpoint_margin_K
        sunny = irradiance > s.blinds_irradiance_W_m2
        down = sunny and (air_K >= lower_K if self.blinds_down.get(room_id, False) else air_K > setpoint_K + s.blinds_margin_K)
        self.blinds_down[room_id] = down
        if not down:
            return 0.0, 0.0
        if setpoint_lux <= 0.0 or air_K > setpoint_K + s.blinds_closed_margin_K:
            return 1.0, self.physics.scenario.blinds.slat_angle_max_deg
        return 1.0, BLIND_SLAT_DEG

    def act(self, air_K: dict[str, float], window, step: int) -> np.ndarray:
        """All rooms' inputs (rooms, len(INPUT_NAMES)) for interval ``step`` of the disturbance ``window``."""
        charging = self.cca_charging(window.occupied, step)
        rows = []
        for r, rid in enumerate(self.physics.room_ids):
            rows.append(
                self.room_inputs(
                    rid,
                    air_K[rid],
                    float(window.outdoor_temperature_K[step]),
                    float(window.facade_irradiance_W_m2[r, step]),
                    self.setpoint_bound(window.comfort_lower_K[r], step),
                    float(window.illuminance_setpoint_lux[r, step]),
                    charging,
                )
            )
        return np.array(rows).reshape(len(rows), len(INPUT_NAMES))
