"""A room's controller model with its physical parameters as multipliers: the grey box that
``dmpc identify`` fits.

Each parameter is a dimensionless factor on a scenario value of one room (1 is the scenario's own
value). The room's ODE at factors ``p`` is built from the physics of ``dmpc.model.physics`` itself,
so nothing of the network is written twice: a heat capacity divides its nodes' rows; a parameter
the network is affine in (facade and inner-wall U-values, infiltration, solar transmittance,
occupant heat, door discharge coefficient) adds
``(p - 1)`` times the heat flows it carries, read off a second model built with that value halved;
the window U-value and the emitters' UAs, which enter through a nonlinear expression, replace
that one expression. :func:`scenario_with_factors` writes the same factors into a scenario, and a
test checks that both give the same ODE.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..model.physics import DISTURBANCE, INPUT, BuildingPhysics, Model, air_node, effectiveness_heat
from ..scenarios.schema import Scenario, scenario_from_dict

WINDOW_INSIDE_COEFFICIENT_W_m2K = 7.7
"""The inside surface coefficient that ``BuildingPhysics.room_flows`` takes off a window's U-value to get its outdoor-side conductance, W/(m2 K)."""
WINDOW_RESISTANCE_FLOOR_m2K_W = 0.05
"""The smallest outdoor-side resistance of a window in ``BuildingPhysics.room_flows``, m2 K/W."""
FACTOR_BOUNDS = (0.2, 5.0)
"""Physical bounds of every factor, -: a value a fifth or five times the scenario's is a different building, not a calibration."""


@dataclass(frozen=True)
class Parameter:
    name: str
    description: str
    unit: str


PARAMETERS = (
    Parameter("air_heat_capacity", "heat capacity of the room air and furniture (rooms[].air_capacity_factor)", "J/K"),
    Parameter("slab_heat_capacity", "heat capacity of the room's slab (its slab construction's heat_capacity_J_m2K)", "J/(m2 K)"),
    Parameter("external_wall_heat_capacity", "heat capacity of the room's facade (its external wall construction's heat_capacity_J_m2K)", "J/(m2 K)"),
    Parameter("external_wall_u_value", "U-value of the room's opaque facade (its external wall construction's u_value_W_m2K)", "W/(m2 K)"),
    Parameter("window_u_value", "U-value of the room's glazing (rooms[].window.u_value_W_m2K)", "W/(m2 K)"),
    Parameter("solar_transmittance", "solar aperture: g-value of the glazing (rooms[].window.solar_transmittance)", "-"),
    Parameter("infiltration", "outdoor air change rate (rooms[].infiltration_ach)", "1/h"),
    Parameter("convector_ua", "convector UA (rooms[].convector.ua_W_K)", "W/K"),
    Parameter("cca_ua", "CCA water-to-core heat transfer (its circuit's ua_W_m2K)", "W/(m2 K)"),
    Parameter("occupant_heat", "internal gains per person (rooms[].occupant_heat_W)", "W"),
    Parameter("inner_wall_heat_capacity", "heat capacity of the inner walls the room shares (their constructions' heat_capacity_J_m2K)", "J/(m2 K)"),
    Parameter("inner_wall_u_value", "U-value of the inner walls the room shares (their constructions' u_value_W_m2K)", "W/(m2 K)"),
    Parameter("door_discharge_coefficient", "discharge coefficient of the room's doors (couplings[].door.discharge_coefficient)", "-"),
)
PARAMETER_NAMES = tuple(p.name for p in PARAMETERS)
AFFINE = ("external_wall_u_value", "infiltration", "solar_transmittance", "occupant_heat", "inner_wall_u_value", "door_discharge_coefficient")
SHARED = ("inner_wall_heat_capacity", "inner_wall_u_value", "door_discharge_coefficient")
"""Parameters of a coupling, which both its rooms fit: the coupling takes the mean of their two factors."""
"""Parameters the room's network is affine in (their flows are read off a model built with the value halved)."""


def room_parameters(scenario: Scenario, room_id: str) -> tuple[str, ...]:
    """The parameters room ``room_id`` has: no facade parameters without opaque facade, no glazing ones without a window."""
    room = scenario.room(room_id)
    skip = set()
    if room.external_wall_area_m2 <= 0:
        skip |= {"external_wall_heat_capacity", "external_wall_u_value"}
    if room.window.area_m2 <= 0:
        skip |= {"window_u_value", "solar_transmittance"}
    couplings = [scenario.couplings[i] for i in scenario.couplings_of(room_id)]
    if not couplings:
        skip |= {"inner_wall_heat_capacity", "inner_wall_u_value"}
    if not any(c.door is not None for c in couplings):
        skip.add("door_discharge_coefficient")
    return tuple(name for name in PARAMETER_NAMES if name not in skip)


def window_outdoor_conductance_W_K(area_m2, u_value_W_m2K):
    """The window's outdoor-side conductance, W/K, as ``BuildingPhysics.room_flows`` computes it (casadi or float)."""
    return area_m2 / ca.fmax(1.0 / u_value_W_m2K - 1.0 / WINDOW_INSIDE_COEFFICIENT_W_m2K, WINDOW_RESISTANCE_FLOOR_m2K_W)


def factor_bounds(scenario: Scenario, room_id: str) -> dict[str, tuple[float, float]]:
    """Bounds of each factor of the room: FACTOR_BOUNDS, narrowed where physics ends sooner (air capacity
    at least the air's own, a g-value at most 1, a window U-value below the resistance floor)."""
    room = scenario.room(room_id)
    low, high = FACTOR_BOUNDS
    bounds = {name: (low, high) for name in room_parameters(scenario, room_id)}
    bounds["air_heat_capacity"] = (max(low, 1.0 / room.air_capacity_factor), high)
    if "solar_transmittance" in bounds:
        bounds["solar_transmittance"] = (low, min(high, 1.0 / room.window.solar_transmittance) if room.window.solar_transmittance > 0 else high)
    if "window_u_value" in bounds:
        ceiling = 1.0 / (WINDOW_RESISTANCE_FLOOR_m2K_W + 1.0 / WINDOW_INSIDE_COEFFICIENT_W_m2K) / room.window.u_value_W_m2K
        bounds["window_u_value"] = (low, min(high, ceiling))
    if "door_discharge_coefficient" in bounds:
        doors = [scenario.couplings[i].door for i in scenario.couplings_of(room_id) if scenario.couplings[i].door is not None]
        bounds["door_discharge_coefficient"] = (low, min(high, 1.0 / max(d.discharge_coefficient for d in doors)))
    return bounds


def scenario_with_factors(scenario: Scenario, factors: dict[str, dict[str, float]], source: str | None = None) -> Scenario:
    """``scenario`` with room -> {parameter: factor} applied, validated again. A room's slab and facade
    get constructions of their own (``<construction>_<room>``) when a factor changes them; a CCA
    circuit takes the floor-area-weighted mean of its rooms' ``cca_ua`` factors, a coupling the mean of
    its two rooms' factors of ``SHARED`` (its wall a construction of its own, ``<construction>_<roomA>-<roomB>``);
    rooms not given count as 1."""
    data = scenario.model_dump(mode="json")
    constructions = data["constructions"]
    for room in data["rooms"]:
        f = factors.get(room["id"], {})
        room["air_capacity_factor"] *= f.get("air_heat_capacity", 1.0)
        room["infiltration_ach"] *= f.get("infiltration", 1.0)
        room["window"]["u_value_W_m2K"] *= f.get("window_u_value", 1.0)
        room["window"]["solar_transmittance"] = min(1.0, room["window"]["solar_transmittance"] * f.get("solar_transmittance", 1.0))
        room["convector"]["ua_W_K"] *= f.get("convector_ua", 1.0)
        room["occupant_heat_W"] *= f.get("occupant_heat", 1.0)
        for key, changes in (
            ("slab_construction", {"heat_capacity_J_m2K": f.get("slab_heat_capacity", 1.0)}),
            (
                "external_wall_construction",
                {"heat_capacity_J_m2K": f.get("external_wall_heat_capacity", 1.0), "u_value_W_m2K": f.get("external_wall_u_value", 1.0)},
            ),
        ):
            if all(v == 1.0 for v in changes.values()):
                continue
            own = f"{room[key]}_{room['id']}"
            construction = dict(constructions[room[key]])
            for field, factor in changes.items():
                construction[field] *= factor
            constructions[own] = construction
            room[key] = own
    for coupling in data["couplings"]:
        a, b = coupling["rooms"]

        def mean(name: str) -> float:
            return 0.5 * (factors.get(a, {}).get(name, 1.0) + factors.get(b, {}).get(name, 1.0))

        if coupling.get("door") is not None:
            coupling["door"]["discharge_coefficient"] = min(1.0, coupling["door"]["discharge_coefficient"] * mean("door_discharge_coefficient"))
        changes = {"heat_capacity_J_m2K": mean("inner_wall_heat_capacity"), "u_value_W_m2K": mean("inner_wall_u_value")}
        if any(v != 1.0 for v in changes.values()):
            own = f"{coupling['wall_construction']}_{a}-{b}"
            construction = dict(constructions[coupling["wall_construction"]])
            for field, factor in changes.items():
                construction[field] *= factor
            constructions[own] = construction
            coupling["wall_construction"] = own
    areas = {r["id"]: r["floor_area_m2"] for r in data["rooms"]}
    for circuit in data["cca_circuits"]:
        weights = np.array([areas[r] for r in circuit["rooms"]])
        values = np.array([factors.get(r, {}).get("cca_ua", 1.0) for r in circuit["rooms"]])
        circuit["ua_W_m2K"] *= float(weights @ values / weights.sum())
    return scenario_from_dict(data, source=source or f"{scenario.name} with identified factors", source_dir=scenario.source_dir)


def _halved(scenario: Scenario, room_id: str, name: str) -> Scenario:
    """The scenario with parameter ``name`` of room ``room_id`` halved (its slab and facade get their own constructions;
    a coupling's parameter is halved for the neighbours too, so that the coupling's mean is halved)."""
    rooms = [room_id] + (scenario.neighbours_of(room_id) if name in SHARED else [])
    return scenario_with_factors(scenario, {r: {name: 0.5} for r in rooms}, source=f"{scenario.name} ({room_id}.{name} halved)")


class ParametricZoneModel:
    """Room ``room_id``'s coupled zone model (its room and the inner walls it shares, the neighbours'
    air an input) as ``xdot = f(x, u, d, doors, neighbour_air, p)``, ``p`` the factors of ``parameters``."""

    def __init__(self, scenario: Scenario, room_id: str):
        self.scenario = scenario
        self.room_id = room_id
        self.physics = BuildingPhysics(scenario)
        self.model: Model = self.physics.zone_model(room_id, coupled=True)
        self.parameters = room_parameters(scenario, room_id)
        self.bounds = factor_bounds(scenario, room_id)
        self.neighbours = scenario.neighbours_of(room_id)
        self.couplings = scenario.couplings_of(room_id)
        m = self.model
        self.p = ca.SX.sym("p", len(self.parameters))
        p = {name: self.p[i] for i, name in enumerate(self.parameters)}
        capacities = m.capacities
        nominal_flows = m.xdot * capacities  # W into each node
        flows = nominal_flows
        ode_inputs = [m.x, *m.parameters]
        for name in AFFINE:
            if name not in p:
                continue
            half = BuildingPhysics(_halved(scenario, room_id, name)).zone_model(room_id, coupled=True)
            if half.node_names != m.node_names or not np.allclose(half.capacities, capacities):
                raise AssertionError(f"halving {name} changed the nodes of {room_id}'s model")
            flows_half = half.function()(*ode_inputs)[0] * capacities
            flows = flows + (p[name] - 1.0) * 2.0 * (nominal_flows - flows_half)
        room = scenario.room(room_id)
        names = m.node_names
        air = names.index(air_node(room_id))
        t_air = m.x[air]
        if "window_u_value" in p:
            window = names.index(f"{room_id}.window")
            g_nominal = window_outdoor_conductance_W_K(room.window.area_m2, room.window.u_value_W_m2K)
            g = window_outdoor_conductance_W_K(room.window.area_m2, p["window_u_value"] * room.window.u_value_W_m2K)
            flows[window] += (g - g_nominal) * (m.d[DISTURBANCE.outdoor_temperature_K] - m.x[window])
        cv = room.convector
        conv = m.u[INPUT.convector_mass_flow_kg_s]
        flows[air] += effectiveness_heat(conv, cv.supply_temperature_K, t_air, p["convector_ua"] * cv.ua_W_K) - effectiveness_heat(
            conv, cv.supply_temperature_K, t_air, cv.ua_W_K
        )
        circuit = scenario.circuit_of(room_id)
        if circuit is not None:  # a room in no circuit has no CCA heat whose transfer could be fitted
            core = names.index(self.physics.slab_node(room_id, "core"))
            cca = m.u[INPUT.cca_mass_flow_kg_s]
            ua = circuit.ua_W_m2K * room.floor_area_m2
            flows[core] += effectiveness_heat(cca, circuit.supply_temperature_K, m.x[core], p["cca_ua"] * ua) - effectiveness_heat(
                cca, circuit.supply_temperature_K, m.x[core], ua
            )
        scale = [ca.SX(1.0) for _ in names]
        scale[air] = p["air_heat_capacity"]
        wall_nodes = {n.name for i in self.couplings for n in self.physics.wall_nodes(i)}
        for k, node in enumerate(names):
            if node.startswith(f"{room_id}.slab_"):
                scale[k] = p["slab_heat_capacity"]
            elif node.startswith(f"{room_id}.ext_wall_") and "external_wall_heat_capacity" in p:
                scale[k] = p["external_wall_heat_capacity"]
            elif node in wall_nodes and "inner_wall_heat_capacity" in p:
                scale[k] = p["inner_wall_heat_capacity"]
        # the halved models repeat most of the nominal one: merged, the ODE costs about one model's evaluation
        self.xdot = ca.cse(flows / (capacities * ca.vertcat(*scale)))
        self.air_index = air
        self.nx = len(names)

    @property
    def node_names(self) -> list[str]:
        return self.model.node_names

    def neighbour_air(self) -> ca.SX:
        """The neighbour-air argument (an empty placeholder for a room without neighbours)."""
        return self.model.neighbour_air if self.model.neighbour_air is not None else ca.SX.sym("no_neighbours", 0)

    def function(self) -> ca.Function:
        """``ode(x, u, d, doors, neighbour_air, p) -> xdot``."""
        m = self.model
        return ca.Function(f"ode_{self.room_id}", [m.x, m.u, m.d, m.doors, self.neighbour_air(), self.p], [self.xdot])
