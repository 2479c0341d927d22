"""The centralized MPC problem: the coupled building in one NLP, the benchmark the distributed
method is compared with (``closed_loop.CentralizedStrategy``, the optimality test). No agent solves
it, so it lives here rather than in ``agents/ocp.py``, whose base problem it extends with one
addition: each CCA circuit's supply as one decision that every room of the circuit receives.

It is warm-started and retried by ``[solver.centralized]`` (:class:`~dmpc.scenarios.schema.CentralizedSolvePolicy`):
each step starts from the previous step's primal-dual point shifted one interval, the interval it
brings in at the horizon's end from the inputs planned one day before it, its states simulated from
the new state, so every step ends at a converged optimum of the same problem.
"""

from __future__ import annotations

import numpy as np

from ..agents.ocp import CollocationProblem, ProblemAddition
from ..model.physics import INPUT, BuildingPhysics


class SharedSupply(ProblemAddition):
    """One CCA mass flow per circuit (scaled to the circuit's maximum), in place of each room's own:
    the rooms of a circuit share its supply, as the plant's hydraulics do, at most what its pump
    delivers to all sections at once (``pump_mass_flow_max_kg_s`` over the sections). A room in no
    circuit has no CCA: 0."""

    supplied_inputs = ("cca_mass_flow_kg_s",)

    def __init__(self, physics: BuildingPhysics, rooms: list[str]):
        self.circuits = [c for c in physics.scenario.cca_circuits if any(r in c.rooms for r in rooms)]
        self.circuit_of_room = [next((i for i, c in enumerate(self.circuits) if room in c.rooms), None) for room in rooms]
        self.members = [[rooms.index(room) for room in c.rooms if room in rooms] for c in self.circuits]

    def declare_decisions(self, problem, decisions):
        # the pump's capacity over the sections, scaled like the flow: every section receives the circuit's flow
        upper = [c.section_flow_max_kg_s / c.mass_flow_max_kg_s for c in self.circuits]
        decisions.add("circuit_cca", len(self.circuits), lower=0.0, upper=upper)

    def room_input(self, problem, name, room, W):
        circuit = self.circuit_of_room[room]
        return 0.0 if circuit is None else W[int(problem.decisions.indices("circuit_cca")[circuit])]

    def scaled_inputs(self, problem, blocks):
        circuit = problem.decisions.view(blocks, "circuit_cca")  # (N, circuits)
        return {"cca_mass_flow_kg_s": np.stack([np.zeros(len(blocks)) if c is None else circuit[:, c] for c in self.circuit_of_room], axis=1)}

    def fixed_decisions(self, problem, scaled):
        flows = scaled[:, :, INPUT.cca_mass_flow_kg_s]
        return {"circuit_cca": np.array([flows[:, members].mean(axis=1) for members in self.members]).T.reshape(len(scaled), len(self.members))}

    def cold_guess(self, problem):
        return {"circuit_cca": 0.2}


class CentralizedProblem(CollocationProblem):
    """The coupled building in one NLP, one shared CCA mass flow per circuit."""

    def __init__(self, physics: BuildingPhysics):
        rooms = list(physics.room_ids)
        self.supply = SharedSupply(physics, rooms)
        super().__init__(physics, physics.building_model, rooms, physics.scenario.solver.centralized, (self.supply,))
