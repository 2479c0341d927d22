"""What a circuit's pump can deliver: where the rooms' sections ask for more summed CCA mass flow
than the pump's capacity (``pump_mass_flow_max_kg_s``), each gets its flow reduced in the same
proportion, as a pump at its limit lowers the flow through every open section."""

from __future__ import annotations

import numpy as np

from ..model.physics import INPUT
from ..scenarios.schema import Scenario


def deliverable_inputs(scenario: Scenario, room_ids: list[str], inputs: np.ndarray) -> np.ndarray:
    """``inputs`` (rooms in ``room_ids`` order, len(INPUT)) with each circuit's CCA flows scaled down
    to its pump's capacity where their sum exceeds it; a new array, the rest unchanged."""
    out = np.array(inputs, float)
    for circuit in scenario.cca_circuits:
        if circuit.pump_mass_flow_max_kg_s is None:
            continue
        sections = [room_ids.index(r) for r in circuit.rooms if r in room_ids]
        flows = out[sections, INPUT.cca_mass_flow_kg_s]
        total = float(flows.sum())
        if total > circuit.pump_mass_flow_max_kg_s:
            out[sections, INPUT.cca_mass_flow_kg_s] = flows * (circuit.pump_mass_flow_max_kg_s / total)
    return out
