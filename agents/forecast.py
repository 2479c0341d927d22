"""A zone's forecast over its horizon, from the plant's ``PlantForecast`` message, in the shape the
zone problem reads; apart from the zone process so that a record's reader needs no bus."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..messages import PlantForecast, check_length
from ..model.physics import door_series_of
from ..scenarios.schema import Scenario


@dataclass
class ForecastWindow:
    """The disturbances of one zone over its horizon, in the shape the zone problem reads."""

    room_ids: list[str]
    outdoor_temperature_K: np.ndarray
    facade_irradiance_W_m2: np.ndarray
    occupants: np.ndarray
    comfort_lower_K: np.ndarray
    comfort_upper_K: np.ndarray
    illuminance_setpoint_lux: np.ndarray
    door_open: np.ndarray

    @classmethod
    def from_forecast(cls, scenario: Scenario, room_id: str, forecast: PlantForecast) -> ForecastWindow:
        N = scenario.horizon_steps
        series = forecast.series
        for name, values in series.items():
            check_length(values, N, name)
        doors = np.zeros((max(len(scenario.couplings), 1), N))
        for i in scenario.couplings_of(room_id):
            values = door_series_of(series, scenario.couplings[i].rooms, i)
            doors[i] = np.zeros(N) if values is None else values
        row = lambda name: np.asarray(series[name], float)[None, :]  # noqa: E731  (one room's row)
        return cls(
            [room_id],
            np.asarray(series["outdoor_temperature_K"], float),
            row("facade_irradiance_W_m2"),
            row("occupants"),
            row("comfort_lower_K"),
            row("comfort_upper_K"),
            row("illuminance_setpoint_lux"),
            doors,
        )
