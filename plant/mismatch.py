"""Model mismatch: the building the plant simulates when it is not the controllers' model.

The scenario's ``[plant.multipliers]`` scale the nominal heat capacities, U-values, infiltration,
door discharge coefficients, emitter UAs and the occupants' heat. :func:`plant_scenario` applies them to a validated
copy of the scenario; the plant builds its physics from that copy, the controllers from the
scenario itself. The copy has the same rooms, couplings and constructions, so it has the same
nodes in the same order: a measured state means the same node in both.
"""

from __future__ import annotations

from pathlib import Path

from ..model.physics import BuildingPhysics
from ..scenarios.schema import PlantMultipliers, Scenario, ScenarioError, load_scenario, scenario_from_dict


def plant_scenario(scenario: Scenario) -> Scenario:
    """The scenario the plant simulates: ``scenario`` with its ``plant.multipliers`` applied (and
    reset to 1 in the copy, so they cannot be applied twice), validated again."""
    factors = scenario.plant.multipliers
    data = scenario.model_dump(mode="json")
    for name, construction in data["constructions"].items():
        construction["heat_capacity_J_m2K"] *= factors.construction_heat_capacity.get(name, 1.0)
        construction["u_value_W_m2K"] *= factors.construction_u_value.get(name, 1.0)
    for room in data["rooms"]:
        room["air_capacity_factor"] *= factors.air_heat_capacity
        room["infiltration_ach"] *= factors.infiltration
        room["window"]["heat_capacity_J_m2K"] *= factors.window_heat_capacity
        room["window"]["u_value_W_m2K"] *= factors.window_u_value
        room["convector"]["ua_W_K"] *= factors.convector_ua
        room["occupant_heat_W"] *= factors.occupant_heat
    for coupling in data["couplings"]:
        if coupling.get("door") is not None:
            coupling["door"]["discharge_coefficient"] *= factors.door_discharge_coefficient
    for circuit in data["cca_circuits"]:
        circuit["ua_W_m2K"] *= factors.cca_ua
    data["plant"] = {**scenario.plant.model_dump(mode="json"), "multipliers": PlantMultipliers().model_dump(mode="json")}
    return scenario_from_dict(data, source=f"{scenario.source} (the plant's building, [plant.multipliers] applied)", source_dir=scenario.source_dir)


def plant_building(scenario: Scenario) -> Scenario:
    """The scenario of ``[plant] building`` (resolved from the scenario's folder), checked to have the
    controllers' rooms and nodes, so a measured state means the same node in both."""
    path = Path(scenario.plant.building)
    if not path.is_absolute() and scenario.source_dir:
        path = Path(scenario.source_dir) / path
    source = f"{scenario.source}: [plant] building"
    try:
        building = load_scenario(path)
    except ScenarioError as exc:
        raise ScenarioError(source, [f"{path}: {problem}" for problem in exc.problems]) from None
    if building.room_ids != scenario.room_ids:
        raise ScenarioError(source, [f"{path} has rooms {', '.join(building.room_ids)}; the controllers' scenario has {', '.join(scenario.room_ids)}"])
    ours, theirs = [n.name for n in BuildingPhysics(scenario).building_nodes], [n.name for n in BuildingPhysics(building).building_nodes]
    if ours != theirs:
        differ = next(i for i, (a, b) in enumerate(zip(ours + [""], theirs + [""])) if a != b)
        first = f"node {differ}: {theirs[differ : differ + 1]} against {ours[differ : differ + 1]}"
        raise ScenarioError(source, [f"{path}'s building has other nodes than the controllers' (first difference at {first})"])
    return building


def plant_physics(scenario: Scenario, controller_physics: BuildingPhysics | None = None) -> BuildingPhysics:
    """The physics the plant simulates. Without a mismatch it is the controllers' own
    (``controller_physics`` when given, so its models are built once)."""
    if scenario.plant.building is not None:
        return plant_physics(plant_building(scenario))
    if scenario.plant.multipliers.nominal:
        return controller_physics if controller_physics is not None else BuildingPhysics(scenario)
    return BuildingPhysics(plant_scenario(scenario))
