"""What the plant simulates, behind one interface: the scenario's own building (``dmpc.model.physics``
with the scenario's ``[plant.multipliers]``, integrated by :class:`~.simulator.BuildingSimulator`) or
an FMU (``[plant] kind = "fmu"``, :class:`~.fmu.FmuBuilding`). The plant process steps either one
sampling period at a time and gets a :class:`BuildingStep`; only the model building has the
controllers' node states. ``plant.process.Plant`` picks one by the scenario's ``[plant] kind``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.physics import BuildingPhysics, air_node
from ..scenarios.schema import Scenario
from .mismatch import plant_physics
from .simulator import BuildingSimulator


@dataclass(frozen=True)
class BuildingStep:
    """What one sampling period did to the building."""

    air_temperature_K: np.ndarray  # (rooms,) at the end of the period, K
    state: np.ndarray | None  # every node temperature at the end (building_nodes order), K; None for a building without them (an FMU)
    applied_inputs: np.ndarray  # (rooms, len(INPUT)) what reached the building over the period
    heat_J: np.ndarray  # (rooms, len(HEAT_CATEGORIES)) heat into each room by source over the period, J; NaN where not known
    discomfort_Kh: np.ndarray  # (rooms,) integral of the comfort-band violation over the period, K h
    outdoor_temperature_K: float | None = None  # the outdoor temperature that acted, K, where the building has its own weather (an FMU's); None: the scenario's


class ModelBuilding:
    """The scenario's building, ``[plant.multipliers]`` applied, from its initial state. ``state``
    (building_nodes order) may be set, to resume from a measured one."""

    def __init__(self, scenario: Scenario, controller_physics: BuildingPhysics):
        self.simulator = BuildingSimulator(plant_physics(scenario, controller_physics), scenario.sampling_s)
        self.state = self.simulator.initial_state
        model = self.simulator.model
        self._air = np.array([model.index(air_node(r)) for r in controller_physics.room_ids])

    @property
    def air_temperature_K(self) -> np.ndarray:
        return self.state[self._air]

    def step(self, step: int, inputs, disturbances, door_open, comfort_lower, comfort_upper) -> BuildingStep:
        """Advance one period (``BuildingSimulator.step``'s arguments; ``step`` is the period's index)."""
        outcome = self.simulator.step(self.state, inputs, disturbances, door_open, comfort_lower, comfort_upper)
        self.state = outcome.state
        return BuildingStep(
            air_temperature_K=outcome.state[self._air],
            state=outcome.state,
            applied_inputs=np.asarray(inputs, float),
            heat_J=outcome.heat_J,
            discomfort_Kh=outcome.discomfort_Kh,
        )

    def close(self) -> None:
        """Nothing to free: the integrator goes with the object (the FMU building frees its instance here)."""
