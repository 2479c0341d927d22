"""The test FMU's slave (pythonfmu): the project's own BuildingSimulator of the scenario in the FMU's
resources (``scenario.json``), behind FMI 2.0 co-simulation variables. tests/test_fmu_plant.py builds
it into an .fmu with pythonfmu's FmuBuilder; this module is not a test itself.

Variables: ``T_out`` (input, K), ``door_<i>`` (input, open share of coupling i's door) and per room
``<room>_T_air`` (output, K), ``<room>_<input>`` for each controller input and ``<room>_irradiance``,
``<room>_occupants`` (inputs), ``<room>_Q_<category>`` (output, W: the mean heat into the room over
the last communication step, from the simulator's exact quadratures).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Real

from dmpc.model.physics import DISTURBANCE, DISTURBANCE_NAMES, HEAT_CATEGORIES, INPUT_NAMES, BuildingPhysics, air_node
from dmpc.plant.simulator import BuildingSimulator
from dmpc.scenarios.schema import scenario_from_dict


class BuildingSlave(Fmi2Slave):
    author = "dmpc tests"
    description = "The dmpc BuildingSimulator of the scenario in resources/scenario.json"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.scenario = scenario_from_dict(json.loads((Path(self.resources) / "scenario.json").read_text()))
        self.physics = BuildingPhysics(self.scenario)
        rooms = self.physics.room_ids
        self.state = self.physics.initial_state(self.physics.building_nodes)
        self.inputs = np.zeros((len(rooms), len(INPUT_NAMES)))
        self.disturbances = np.zeros((len(rooms), len(DISTURBANCE_NAMES)))
        self.door_open = np.zeros(max(len(self.scenario.couplings), 1))
        self.heat_W = np.zeros((len(rooms), len(HEAT_CATEGORIES)))
        self.simulators: dict[float, BuildingSimulator] = {}  # step size -> its integrator, built on first need
        self.air_index = [[n.name for n in self.physics.building_nodes].index(air_node(r)) for r in rooms]
        self.register_variable(
            Real("T_out", causality=Fmi2Causality.input, getter=self._get(self.disturbances[:, DISTURBANCE.outdoor_temperature_K], 0), setter=self._set_outdoor)
        )
        for i in range(len(self.scenario.couplings)):
            self.register_variable(Real(f"door_{i}", causality=Fmi2Causality.input, getter=self._get(self.door_open, i), setter=self._set(self.door_open, i)))
        for r, rid in enumerate(rooms):
            self.register_variable(Real(f"{rid}_T_air", causality=Fmi2Causality.output, getter=lambda r=r: float(self.state[self.air_index[r]])))
            for c, name in enumerate(INPUT_NAMES):
                self.register_variable(
                    Real(f"{rid}_{name}", causality=Fmi2Causality.input, getter=self._get(self.inputs[r], c), setter=self._set(self.inputs[r], c))
                )
            for name, column in (("irradiance", DISTURBANCE.facade_irradiance_W_m2), ("occupants", DISTURBANCE.occupants)):
                self.register_variable(
                    Real(
                        f"{rid}_{name}",
                        causality=Fmi2Causality.input,
                        getter=self._get(self.disturbances[r], column),
                        setter=self._set(self.disturbances[r], column),
                    )
                )
            for c, category in enumerate(HEAT_CATEGORIES):
                self.register_variable(Real(f"{rid}_Q_{category}", causality=Fmi2Causality.output, getter=self._get(self.heat_W[r], c)))

    @staticmethod
    def _get(array, i):
        return lambda: float(array[i])

    @staticmethod
    def _set(array, i):
        def setter(value):
            array[i] = value

        return setter

    def _set_outdoor(self, value):
        self.disturbances[:, DISTURBANCE.outdoor_temperature_K] = value

    def do_step(self, current_time, step_size):
        simulator = self.simulators.get(step_size)
        if simulator is None:
            simulator = self.simulators[step_size] = BuildingSimulator(self.physics, step_size)
        rooms = len(self.physics.room_ids)
        outcome = simulator.step(self.state, self.inputs, self.disturbances, self.door_open, np.zeros(rooms), np.full(rooms, 400.0))
        self.state = outcome.state
        self.heat_W[:] = outcome.heat_J / step_size
        return True
