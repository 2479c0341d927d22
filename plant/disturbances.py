"""The disturbances of a scenario, from its weather file or its measured data, by ``weather.format``.

The one module that imports both readers (``dmpc.plant.weather``, ``dmpc.plant.measured``); the
signals they share are in ``dmpc.plant.signals``.
"""

from __future__ import annotations

from dmpc.scenarios.schema import Scenario

from .measured import measured_signals
from .signals import Disturbances, assemble_disturbances
from .weather import weather_disturbances


def disturbances_for(scenario: Scenario, steps: int) -> Disturbances:
    """Disturbances of ``scenario`` for ``steps`` sampling intervals from ``scenario.start``.

    With ``weather.format = "measurements"`` they come from a CSV of measurements instead of a
    weather file (see ``dmpc.plant.measured``): the same interval means of the same signals, with the
    measured occupants and door states, where given, in place of the schedule and the door rules.
    """
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    if scenario.weather.format == "measurements":
        signals = measured_signals(scenario, steps)
        return assemble_disturbances(scenario, steps, signals.outdoor_temperature_K, signals.facade_irradiance_W_m2, signals.occupants, signals.door_open)
    return weather_disturbances(scenario, steps)
