"""What buildings run today, and what a room falls back to when its agent is missing: a PI loop on
the convector, a heating curve on the CCA, blinds by a solar threshold, light by daylight."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.physics import INPUT_NAMES, BuildingPhysics

SETPOINT_MARGIN_K = 0.5  # PI set-point above the lower comfort bound
PROPORTIONAL_GAIN = 0.08  # kg/s per K
INTEGRAL_GAIN = 0.02  # kg/s per K h
HEATING_CURVE_BALANCE_K = 288.15  # no CCA flow above 15 C outdoors
HEATING_CURVE_DESIGN_K = 263.15  # full CCA flow at -10 C outdoors
BLIND_IRRADIANCE_W_M2 = 250.0  # close the blinds above this facade irradiance when the room is warm
BLIND_WARM_MARGIN_K = 1.0
BLIND_SLAT_DEG = 45.0


@dataclass
class RuleBasedController:
    physics: BuildingPhysics
    sampling_s: float
    integral_K_h: dict[str, float] = field(default_factory=dict)

    def room_inputs(self, room_id: str, air_K: float, outdoor_K: float, irradiance: float, lower_K: float, setpoint_lux: float) -> np.ndarray:
        """One room's inputs for the next period (per INPUT_NAMES); updates that room's PI state."""
        room = self.physics.scenario.room(room_id)
        circuit = self.physics.scenario.circuit_of(room_id)
        error = lower_K + SETPOINT_MARGIN_K - air_K
        integral = self.integral_K_h.get(room_id, 0.0)
        m_max = room.convector.mass_flow_max_kg_s
        unclipped = PROPORTIONAL_GAIN * error + INTEGRAL_GAIN * integral
        convector = float(np.clip(unclipped, 0.0, m_max))
        if 0.0 < unclipped < m_max or (unclipped <= 0.0 < error) or (unclipped >= m_max > 0 > error):
            integral += error * self.sampling_s / 3600.0  # conditional integration: no wind-up
        self.integral_K_h[room_id] = integral
        share = np.clip((HEATING_CURVE_BALANCE_K - outdoor_K) / (HEATING_CURVE_BALANCE_K - HEATING_CURVE_DESIGN_K), 0.0, 1.0)
        cca = float(share * circuit.mass_flow_max_kg_s)
        shade = (
            self.physics.has_window(room_id) and irradiance > BLIND_IRRADIANCE_W_M2 and air_K > lower_K + SETPOINT_MARGIN_K + BLIND_WARM_MARGIN_K
        )  # a room without a window has no blinds to move
        position, slat = (1.0, BLIND_SLAT_DEG) if shade else (0.0, 0.0)
        daylight = float(self.physics.daylight_illuminance(room_id, position, slat, irradiance))
        light = max(0.0, setpoint_lux - daylight)
        row = {
            "convector_mass_flow_kg_s": convector,
            "cca_mass_flow_kg_s": cca,
            "blind_position": position,
            "slat_angle_deg": slat,
            "artificial_illuminance_lux": light,
        }
        return np.array([row[name] for name in INPUT_NAMES])

    def act(self, air_K: dict[str, float], window, step: int) -> np.ndarray:
        """All rooms' inputs (rooms, len(INPUT_NAMES)) for interval ``step`` of the disturbance ``window``."""
        rows = []
        for r, rid in enumerate(self.physics.room_ids):
            rows.append(
                self.room_inputs(
                    rid,
                    air_K[rid],
                    float(window.outdoor_temperature_K[step]),
                    float(window.facade_irradiance_W_m2[r, step]),
                    float(window.comfort_lower_K[r, step]),
                    float(window.illuminance_setpoint_lux[r, step]),
                )
            )
        return np.array(rows).reshape(len(rows), len(INPUT_NAMES))
