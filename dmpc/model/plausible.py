"""Whether a scenario's building can be simulated: every node of its thermal network changes at a
finite rate no faster than a physical building does.

The schema refuses values that are not finite, but finite values can still make a network no
integrator can follow: a U-value of 1e300 W/(m2 K), a heat capacity of 1e-300 J/(m2 K). Each node's
time constant (its capacity over the conductances it exchanges heat through) is measured on the
building's own ODE at its initial state, and a node faster than ``MIN_TIME_CONSTANT_S`` is refused,
naming the field that sets it, before a plant's integrator fails on it mid-run.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..scenarios.schema import Scenario, ScenarioError
from .physics import BuildingPhysics

MIN_TIME_CONSTANT_S = 1.0
"""The fastest a node may follow its surroundings, s: a room's air takes minutes, a glass pane or
a thin board tens of seconds; below a second the values are a typing error, not a building."""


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
    if worst:
        raise ScenarioError(
            scenario.source,
            [
                f"{field}: node {name} "
                + ("changes at a rate that is not finite" if value != value else f"follows its surroundings with a time constant of {value:.3g} s")
                + f", faster than any building's ({MIN_TIME_CONSTANT_S:g} s); check its heat capacity and U-value (or areas)"
                for field, (name, value) in worst.items()
            ],
        )
