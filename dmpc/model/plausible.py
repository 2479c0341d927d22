"""Whether a scenario's building can be simulated: every node of its thermal network changes at a
finite rate no faster than a physical building does, both in how fast it follows its surroundings
and in how fast its largest inputs and gains warm it.

The schema refuses values that are not finite, but finite values can still make a network no
integrator can follow: a U-value of 1e300 W/(m2 K), a heat capacity of 1e-300 J/(m2 K). Each node's
time constant (its capacity over the conductances it exchanges heat through) is measured on the
building's own ODE at its initial state, and a node faster than ``MIN_TIME_CONSTANT_S`` is refused,
naming the field that sets it, before a plant's integrator fails on it mid-run.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..scenarios.schema import ARTIFICIAL_LIGHT_MAX_LUX, Scenario, ScenarioError
from .physics import BuildingPhysics

MIN_TIME_CONSTANT_S = 1.0
"""The fastest a node may follow its surroundings, s: a room's air takes minutes, a glass pane or
a thin board tens of seconds; below a second the values are a typing error, not a building."""

MAX_RATE_K_S = 10.0
"""The fastest a node may warm with every input and gain at its largest, K/s: full heating heats a
small room's air by a fraction of a kelvin per second."""

PEAK_IRRADIANCE_W_M2 = 1400.0
"""Sun on a facade at its largest, W/m2 (above the solar constant at the ground)."""


def node_field(scenario: Scenario, node: str) -> str:
    """The scenario field that sets a node's capacity and conductances (node names: ``dmpc.model.physics``)."""
    owner, _, part = node.partition(".")
    if owner in scenario.room_ids:
        i = scenario.room_ids.index(owner)
        room = scenario.rooms[i]
        if part.startswith("ext_wall_"):
            return f"constructions.{room.external_wall_construction}"
        if part.startswith("slab_"):
            return f"constructions.{room.slab_construction}"
        if part == "window":
            return f"rooms[{i}].window"
        return f"rooms[{i}]"
    index = owner.removeprefix("wall")
    if index.isdigit() and int(index) < len(scenario.couplings):
        return f"constructions.{scenario.couplings[int(index)].wall_construction}"
    return node


def time_constants_s(scenario: Scenario) -> tuple[list[str], np.ndarray]:
    """Every node of the building and its time constant at the initial state, inputs, sun and doors
    off, s: one kelvin on the node alone over the rate at which it then cools (inf for a node that
    exchanges nothing; NaN where the rate is not finite)."""
    physics = BuildingPhysics(scenario)
    model = physics.building_model
    ode = model.function()
    n = len(model.nodes)
    x0 = physics.initial_state(model.nodes)
    states = np.tile(x0[:, None], (1, n + 1))
    states[np.arange(n), np.arange(1, n + 1)] += 1.0  # column 0 unperturbed, column i + 1 node i one kelvin warmer
    others = [np.zeros((int(p.numel()), n + 1)) for p in model.parameters]
    with np.errstate(all="ignore"):
        rates = np.array(ode.map(n + 1)(ca.DM(states), *[ca.DM(a) for a in others])[0])
        change = rates[np.arange(n), np.arange(1, n + 1)] - rates[:, 0]  # K/s per K on the node itself
        tau = np.where(change < 0, -1.0 / change, np.inf)
    tau[~np.isfinite(change) | ~np.isfinite(rates[:, 0])] = np.nan
    return [node.name for node in model.nodes], tau


def peak_rates_K_s(scenario: Scenario) -> tuple[list[str], np.ndarray]:
    """Every node of the building and how fast it warms at the initial state with every input and gain
    at its largest: full convector and CCA flow, blinds open, lamps at full, every occupant present
    (times the schedule's largest presence share), the sun at PEAK_IRRADIANCE_W_M2 on every facade,
    doors shut, K/s."""
    from .physics import DISTURBANCE_NAMES, INPUT_NAMES

    schedule = scenario.schedule
    shares = [share for _, _, share in [*(schedule.presence or [(0.0, 24.0, 1.0)]), *schedule.presence_other_days]]
    presence_max = max(shares, default=0.0)
    physics = BuildingPhysics(scenario)
    model = physics.building_model
    inputs, gains = [], []
    for room in scenario.rooms:
        circuit = scenario.circuit_of(room.id)
        largest = {
            "convector_mass_flow_kg_s": room.convector.mass_flow_max_kg_s,
            "cca_mass_flow_kg_s": circuit.mass_flow_max_kg_s if circuit is not None else 0.0,
            "blind_position": 0.0,
            "slat_angle_deg": 0.0,
            "artificial_illuminance_lux": ARTIFICIAL_LIGHT_MAX_LUX,
        }
        inputs += [largest[name] for name in INPUT_NAMES]
        drive = {
            "outdoor_temperature_K": room.initial_temperature_K,
            "facade_irradiance_W_m2": PEAK_IRRADIANCE_W_M2,
            "occupants": room.occupants * presence_max,
        }
        gains += [drive[name] for name in DISTURBANCE_NAMES]
    with np.errstate(all="ignore"):
        rates = np.array(model.function()(physics.initial_state(model.nodes), inputs, gains, np.zeros(int(model.doors.numel())))[0]).ravel()
    return [node.name for node in model.nodes], rates


def check_building(scenario: Scenario) -> None:
    """A ScenarioError naming the scenario's file and, per field, its fastest node that no integrator
    can follow (faster than MIN_TIME_CONSTANT_S, or with a rate that is not finite)."""
    names, tau = time_constants_s(scenario)
    worst: dict[str, tuple[str, float]] = {}
    for name, value in zip(names, tau):
        if not value >= MIN_TIME_CONSTANT_S:  # NaN included
            field = node_field(scenario, name)
            if field not in worst or not value >= worst[field][1]:
                worst[field] = (name, value)
    problems = [
        f"{field}: node {name} "
        + ("changes at a rate that is not finite" if value != value else f"follows its surroundings with a time constant of {value:.3g} s")
        + f", faster than any building's ({MIN_TIME_CONSTANT_S:g} s); check its heat capacity and U-value (or areas)"
        for field, (name, value) in worst.items()
    ]
    names, rates = peak_rates_K_s(scenario)
    fastest: dict[str, tuple[str, float]] = {}
    for name, rate in zip(names, rates):
        if not abs(rate) <= MAX_RATE_K_S:
            field = node_field(scenario, name)
            if field not in worst and (field not in fastest or not abs(rate) <= abs(fastest[field][1])):
                fastest[field] = (name, rate)
    problems += [
        f"{field}: node {name} would warm at {rate:.3g} K/s with every input and gain at its largest (heating, lamps, occupants, "
        f"sun at {PEAK_IRRADIANCE_W_M2:g} W/m2), faster than any building's ({MAX_RATE_K_S:g} K/s); check the occupants, their heat, "
        "the schedule's presence shares, the convector and the CCA circuit"
        for field, (name, rate) in fastest.items()
    ]
    if problems:
        raise ScenarioError(scenario.source, problems)
