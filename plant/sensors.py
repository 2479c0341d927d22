"""The building's sensors: what the plant tells the zones after each step (``PlantSignals``), by the
scenario's ``[measurement]`` table. The plant process publishes it on ``plant/signals`` and the
in-process closed loop hands the very same message to its controllers, so both run their
estimators on the same numbers.

The noise of step ``j`` is drawn from its own generator, seeded by ``(noise_seed, j)``: a run,
its replay and a restarted plant add the same noise to the same step, whatever came before.
"""

from __future__ import annotations

import numpy as np

from ..messages import PLANT_SENDER, PlantSignals, RoomSignals
from ..model.physics import DISTURBANCE_NAMES, INPUT_NAMES, BuildingPhysics, door_series_name
from ..model.sensors import measurement_matrix


class Sensors:
    """Reads a building state through the scenario's measured signals."""

    def __init__(self, physics: BuildingPhysics):
        self.physics = physics
        self.settings = physics.scenario.measurement
        self.signals = list(self.settings.signals)
        rooms = physics.room_ids
        names = [n.name for n in physics.building_nodes]
        self.H = measurement_matrix(physics, [(r, s) for r in rooms for s in self.signals], names)
        self.zone_state_index = {r: np.array([names.index(n.name) for n in physics.zone_nodes(r)]) for r in rooms}

    def noise(self, step: int) -> np.ndarray:
        """(rooms * signals,) the noise of step ``step``, K."""
        if self.settings.noise_std_K == 0.0:
            return np.zeros(self.H.shape[0])
        return np.random.default_rng([self.settings.noise_seed, step]).normal(0.0, self.settings.noise_std_K, self.H.shape[0])

    def read(
        self,
        step: int,
        state: np.ndarray | None,
        inputs: np.ndarray,
        disturbances: np.ndarray,
        door_open: np.ndarray,
        air_temperature_K: np.ndarray | None = None,
    ) -> dict[str, RoomSignals]:
        """Room -> what was measured at the end of step ``step`` (``state``: the building's, building_nodes
        order; None for a plant without node states, an FMU, which measures the rooms' ``air_temperature_K``
        alone) and what acted over it: ``inputs`` (rooms, len(INPUT)), ``disturbances`` (rooms,
        len(DISTURBANCE)), ``door_open`` (couplings,) open share of each coupling's door."""
        sc = self.physics.scenario
        truth = self.H @ np.asarray(state, float) if state is not None else np.asarray(air_temperature_K, float)
        values = (truth + self.noise(step)).reshape(len(self.physics.room_ids), len(self.signals))
        rooms = {}
        for r, rid in enumerate(self.physics.room_ids):
            room_disturbances = {name: float(v) for name, v in zip(DISTURBANCE_NAMES, disturbances[r])}
            for i in sc.couplings_of(rid):
                room_disturbances[door_series_name(sc.couplings[i].rooms)] = float(door_open[i])
            rooms[rid] = RoomSignals(
                measured={name: float(v) for name, v in zip(self.signals, values[r])},
                applied_inputs={name: float(v) for name, v in zip(INPUT_NAMES, inputs[r])},
                disturbances=room_disturbances,
                state_K=np.asarray(state, float)[self.zone_state_index[rid]] if self.settings.full_state else None,
            )
        return rooms

    def message(self, step: int, rooms: dict[str, RoomSignals], incarnation: str) -> PlantSignals:
        return PlantSignals(
            sender=PLANT_SENDER, incarnation=incarnation, step=step, iteration=0, simulated_time_s=(step + 1) * self.physics.scenario.sampling_s, rooms=rooms
        )
