"""Building physics, written once.

A thermal network of lumped capacities per room (air, a multi-node external wall, window, a slab
whose middle node is the CCA core, with the floor on top and the ceiling below) and per inner wall
(multi-node, owned by the coupling between two rooms, not by either room). A room without opaque
external wall (an interior room, a corridor, a fully glazed facade) has no external-wall nodes, and
a room without glazing no window node: a surface of zero area is absent, not a node of zero capacity. Every heat flow is one
expression added to one node and taken from another, so energy is conserved by construction; the
flows that cross the building's boundary or come from actuators and people are booked by category so
that an energy balance can be checked and KPIs read off.

The same network yields
- the coupled building (every room and wall a state) for the plant and the centralized controller;
- a zone's controller model: its room, plus the inner walls it shares, with the neighbours' air
  temperatures as inputs (coupled mode), or with the coupling ignored (isolated mode: neighbour air
  taken equal to the room's own, so no heat crosses a door and walls see no gradient from outside).

Nonlinear where the physics is: temperature-dependent natural convection, sigma*T^4 long-wave
exchange between the room's surfaces, effectiveness-form convector and CCA heat transfer, Venetian
blinds (position x slat angle) on solar and visible transmission, the door's buoyancy-driven air
exchange (an even polynomial in the temperature difference, fitted in ``dmpc.model.door``, continued by
the closed form beyond its fit range: ``door_heat_flow_W``).

Over 400 lines because the thermal network is written once for the plant, the zone models and the
centralized model (the point of the module); the door model is in ``door.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import casadi as ca
import numpy as np

from ..scenarios.schema import Scenario
from .door import closed_form_heat_flow_W, fit_door

STEFAN_BOLTZMANN = 5.670374419e-8  # W/(m2 K4)
CP_WATER = 4186.0  # J/(kg K)
RHO_AIR = 1.2  # kg/m3
CP_AIR = 1005.0  # J/(kg K)
EMISSIVITY = 0.9
H_OUTSIDE = 20.0  # W/(m2 K), combined exterior surface coefficient
H_INNER_WALL_RADIATIVE = 5.0  # W/(m2 K): inner walls do not join a room's radiation network (see below)
LUMINOUS_EFFICACY = 110.0  # lm/W of daylight
DAYLIGHT_UTILISATION = 0.25  # share of the light entering the window that reaches the work plane
SOLAR_ABSORPTANCE_WALL = 0.5
SOLAR_ABSORPTANCE_GLASS = 0.1
MASS_FLOW_REGULARISATION = 1e-5  # kg/s: keeps UA/(m cp) finite at zero flow (the heat itself is exactly 0 there)

# Where transmitted sun lands: mostly on the floor.
SOLAR_SHARES = {"floor": 0.5, "ext_wall_in": 0.15, "ceiling": 0.15, "air": 0.2}

INPUT_NAMES = ("convector_mass_flow_kg_s", "cca_mass_flow_kg_s", "blind_position", "slat_angle_deg", "artificial_illuminance_lux")
"""Control inputs of every room, in this order."""
DISTURBANCE_NAMES = ("outdoor_temperature_K", "facade_irradiance_W_m2", "occupants")
"""Disturbances that enter a room's dynamics, in this order (doors are per coupling)."""
HEAT_CATEGORIES = ("convector", "cca", "solar", "people", "light", "outdoor", "walls", "doors")
"""Heat into a room by source, W. ``outdoor`` is the (negative) loss through facade, window and
infiltration; ``walls`` and ``doors`` are what reaches the room's air from its neighbours."""


class NamedIndex:
    """Positions of a fixed list of names, by attribute or by key (as do-mpc's ``model.u['Q_dot']``):
    ``INPUT.cca_mass_flow_kg_s == INPUT["cca_mass_flow_kg_s"] == 1``. ``len()`` and iteration give
    the names in order; an unknown name raises (AttributeError, KeyError) instead of a wrong column."""

    def __init__(self, names: tuple[str, ...]):
        self.__dict__["names"] = tuple(names)
        self.__dict__["_position"] = {name: i for i, name in enumerate(self.names)}

    def __getattr__(self, name: str) -> int:
        try:
            return self.__dict__["_position"][name]
        except KeyError:
            raise AttributeError(f"no entry {name!r} (known: {', '.join(self.__dict__.get('names', ()))})") from None

    def __getitem__(self, name: str) -> int:
        try:
            return self._position[name]
        except KeyError:
            raise KeyError(f"no entry {name!r} (known: {', '.join(self.names)})") from None

    def __setattr__(self, name, value):
        raise AttributeError("a NamedIndex is immutable")

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self):
        return iter(self.names)

    def __contains__(self, name) -> bool:
        return name in self._position

    def __repr__(self) -> str:
        return f"NamedIndex({self.names!r})"


INPUT = NamedIndex(INPUT_NAMES)
"""Column of each input in a room's input row: ``INPUT.cca_mass_flow_kg_s == 1``."""
DISTURBANCE = NamedIndex(DISTURBANCE_NAMES)
"""Column of each disturbance in a room's disturbance row: ``DISTURBANCE.occupants == 2``."""
HEAT = NamedIndex(HEAT_CATEGORIES)
"""Column of each heat category in a room's heat row: ``HEAT.cca == 1``."""


def air_node(room_id: str) -> str:
    """The name of a room's air node (a state of every model that holds the room): ``<room>.air``."""
    return f"{room_id}.air"


DOOR_SERIES_PREFIX = "door_open:"


def door_series_name(rooms: tuple[str, str] | list[str]) -> str:
    """The name of a door's open-fraction series, in forecasts and in measured CSV files alike:
    ``door_open:<roomA>-<roomB>``, its coupling's rooms in the scenario's order (measured files
    may name them in either order). A name by the room pair stays right when couplings are reordered."""
    a, b = rooms
    return f"{DOOR_SERIES_PREFIX}{a}-{b}"


def door_series_of(series, rooms: tuple[str, str] | list[str], coupling_index: int):
    """The open-fraction series of the door between ``rooms`` in a forecast's ``series`` (name ->
    values), or None when it has none. Records made before doors were named by their rooms carry
    it as ``door_open:<coupling index>``; that name is read too, so they can still be checked."""
    values = series.get(door_series_name(rooms))
    return series.get(f"{DOOR_SERIES_PREFIX}{coupling_index}") if values is None else values


def natural_convection(dT, coefficient: float):
    """Natural convection coefficient, W/(m2 K), ~ coefficient*|dT|^(1/3), smooth at dT = 0."""
    return 1.0 + coefficient * (dT * dT + 0.09) ** (1.0 / 6.0)


def effectiveness_heat(mass_flow, supply_temperature, body_temperature, ua):
    """Heat from water to a body at fixed temperature, W: m cp (Ts - Tb) (1 - exp(-UA / (m cp)))."""
    capacity_rate = CP_WATER * (mass_flow + MASS_FLOW_REGULARISATION)
    return mass_flow * CP_WATER * (supply_temperature - body_temperature) * (1.0 - ca.exp(-ua / capacity_rate))


def door_heat_flow_W(door, fit, dT):
    """Heat through an open door into this room, W, for dT = T_other - T_this, K (casadi expression).

    The fitted even polynomial of ``dmpc.model.door`` over its fit range, |dT| <= fit.fit_range_K. Beyond
    it the polynomial turns over (its heat flow peaks at the range edge and then falls, so it would
    pump heat from the cold room to the warm one and the network would run away); there the closed
    form takes over, shifted to meet the polynomial at the edge: continuous, antisymmetric and
    growing with |dT| as the real exchange does. Inside the range the value is the polynomial's,
    exactly (a small room with a large heater, or an unheated room behind an always-open door, is
    what leaves the range)."""
    edge = fit.fit_range_K
    dT_squared = dT * dT
    # closed form k |dT|^(1/2) dT, with |dT| clipped below at the edge: the branch not taken is
    # still evaluated (and differentiated), and sqrt has an infinite slope at 0
    k = closed_form_heat_flow_W(door, 1.0)
    beyond = k * ca.fmax(dT_squared, edge * edge) ** 0.25 * dT - ca.sign(dT) * (closed_form_heat_flow_W(door, edge) - fit.heat_flow_W(edge))
    return ca.if_else(dT_squared <= edge * edge, fit.heat_flow_W(dT), beyond)


def radiation(G, Ta, Tb):
    """Long-wave exchange G*(Ta^4 - Tb^4), W, factorised for conditioning."""
    return G * (Ta - Tb) * (Ta + Tb) * (Ta * Ta + Tb * Tb)


def blind_transmission(position, slat_angle_deg, closed: float, open_: float):
    """Share of light passing external Venetian blinds: 1 when retracted, slat-dependent when down."""
    cos_angle = ca.cos(slat_angle_deg * (np.pi / 180.0))
    return 1.0 - position * (1.0 - (closed + open_ * cos_angle * cos_angle))


def solar_blind_factor(position, slat_angle_deg):
    return blind_transmission(position, slat_angle_deg, closed=0.05, open_=0.45)


def visible_blind_factor(position, slat_angle_deg):
    return blind_transmission(position, slat_angle_deg, closed=0.10, open_=0.50)


@dataclass(frozen=True)
class Node:
    name: str
    capacity_J_K: float


@dataclass
class Network:
    """Heat flows into nodes and into booking categories, built from symbolic temperatures."""

    into_node: dict[str, ca.SX] = field(default_factory=dict)
    booked: dict[tuple[str, str], ca.SX] = field(default_factory=dict)

    def flow(self, source: str, sink: str, heat):
        """``heat`` W from node ``source`` to node ``sink``."""
        self.into_node[sink] = self.into_node.get(sink, 0) + heat
        self.into_node[source] = self.into_node.get(source, 0) - heat

    def inject(self, node: str, heat, room: str, category: str):
        """``heat`` W from outside the network (actuator, sun, people, outdoor) into ``node``."""
        self.into_node[node] = self.into_node.get(node, 0) + heat
        self.book(room, category, heat)

    def book(self, room: str, category: str, heat):
        self.booked[(room, category)] = self.booked.get((room, category), 0) + heat


class BuildingPhysics:
    """The building of a scenario as a thermal network; see the module docstring."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.room_ids = scenario.room_ids
        self.door_fits = {i: fit_door(c.door) for i, c in enumerate(scenario.couplings) if c.door is not None}

    # -- nodes -------------------------------------------------------------------------------
    def room_nodes(self, room_id: str) -> list[Node]:
        sc = self.scenario
        room = sc.room(room_id)
        ew = sc.constructions[room.external_wall_construction]
        slab = sc.constructions[room.slab_construction]
        air = RHO_AIR * CP_AIR * room.floor_area_m2 * room.height_m * room.air_capacity_factor
        nodes = [Node(air_node(room_id), air)]
        # A surface of zero area has no node at all (see has_facade): its capacity and every
        # conductance to it would be zero, so its temperature would be undefined (0/0), not just
        # fast. Any positive area is fine as it is: a node's capacity and its conductances both
        # scale with its area, so its time constant does not depend on the area.
        if self.has_facade(room_id):
            nodes += [Node(f"{room_id}.ext_wall_{k}", ew.heat_capacity_J_m2K * room.external_wall_area_m2 / ew.nodes) for k in range(ew.nodes)]
        if self.has_window(room_id):
            nodes.append(Node(f"{room_id}.window", room.window.heat_capacity_J_m2K * room.window.area_m2))
        nodes += [Node(f"{room_id}.slab_{k}", slab.heat_capacity_J_m2K * room.floor_area_m2 / slab.nodes) for k in range(slab.nodes)]
        return nodes

    def has_facade(self, room_id: str) -> bool:
        """Whether the room has opaque external wall (an interior room, a corridor, has none)."""
        return self.scenario.room(room_id).external_wall_area_m2 > 0

    def has_window(self, room_id: str) -> bool:
        """Whether the room has glazing (and so blinds and daylight)."""
        return self.scenario.room(room_id).window.area_m2 > 0

    def wall_nodes(self, coupling_index: int) -> list[Node]:
        c = self.scenario.couplings[coupling_index]
        con = self.scenario.constructions[c.wall_construction]
        return [Node(f"wall{coupling_index}.{c.rooms[0]}-{c.rooms[1]}_{k}", con.heat_capacity_J_m2K * c.wall_area_m2 / con.nodes) for k in range(con.nodes)]

    def slab_node(self, room_id: str, which: str) -> str:
        n = self.scenario.constructions[self.scenario.room(room_id).slab_construction].nodes
        return f"{room_id}.slab_{ {'floor': 0, 'core': n // 2, 'ceiling': n - 1}[which] }"

    def ext_wall_node(self, room_id: str, which: str) -> str:
        n = self.scenario.constructions[self.scenario.room(room_id).external_wall_construction].nodes
        return f"{room_id}.ext_wall_{0 if which == 'out' else n - 1}"

    @cached_property
    def building_nodes(self) -> list[Node]:
        nodes = [n for r in self.room_ids for n in self.room_nodes(r)]
        nodes += [n for i in range(len(self.scenario.couplings)) for n in self.wall_nodes(i)]
        return nodes

    def zone_nodes(self, room_id: str) -> list[Node]:
        """A zone controller's states: its room, then the inner walls it shares."""
        return self.room_nodes(room_id) + [n for i in self.scenario.couplings_of(room_id) for n in self.wall_nodes(i)]

    def initial_state(self, nodes: list[Node]) -> np.ndarray:
        """Every node at its room's initial temperature (walls at the mean of their two rooms)."""
        sc = self.scenario
        t0 = {r.id: r.initial_temperature_K for r in sc.rooms}
        start = {n.name: t0[r] for r in self.room_ids for n in self.room_nodes(r)}
        for i, c in enumerate(sc.couplings):
            a, b = c.rooms
            start.update({n.name: 0.5 * (t0[a] + t0[b]) for n in self.wall_nodes(i)})
        return np.array([start[n.name] for n in nodes])

    # -- flows -------------------------------------------------------------------------------
    def room_flows(self, net: Network, room_id: str, T: dict, u, d):
        """Flows inside one room and across its facade; ``u``, ``d`` follow INPUT_NAMES, DISTURBANCE_NAMES."""
        sc = self.scenario
        room = sc.room(room_id)
        circuit = sc.circuit_of(room_id)
        ew = sc.constructions[room.external_wall_construction]
        slab = sc.constructions[room.slab_construction]
        conv_flow, cca_flow = u[INPUT.convector_mass_flow_kg_s], u[INPUT.cca_mass_flow_kg_s]
        position, slat, light_lux = u[INPUT.blind_position], u[INPUT.slat_angle_deg], u[INPUT.artificial_illuminance_lux]
        t_out, irradiance, occupants = d[DISTURBANCE.outdoor_temperature_K], d[DISTURBANCE.facade_irradiance_W_m2], d[DISTURBANCE.occupants]
        air = air_node(room_id)
        facade, glazed = self.has_facade(room_id), self.has_window(room_id)
        ew_in, ew_out = (self.ext_wall_node(room_id, "in"), self.ext_wall_node(room_id, "out")) if facade else (None, None)
        window = f"{room_id}.window" if glazed else None
        floor, core, ceiling = self.slab_node(room_id, "floor"), self.slab_node(room_id, "core"), self.slab_node(room_id, "ceiling")
        A_ew, A_win, A_floor = room.external_wall_area_m2, room.window.area_m2, room.floor_area_m2

        if facade:
            # external wall: outdoor | node 0 ... node n-1 | room
            net.inject(ew_out, H_OUTSIDE * A_ew * (t_out - T[ew_out]), room_id, "outdoor")
            for k in range(ew.nodes - 1):
                a, b = f"{room_id}.ext_wall_{k}", f"{room_id}.ext_wall_{k + 1}"
                net.flow(a, b, ew.u_value_W_m2K * (ew.nodes - 1) * A_ew * (T[a] - T[b]))
        if glazed:
            # window: the outdoor-side conductance makes the overall U right with ~7.7 W/m2K inside
            g_window_out = A_win / max(1.0 / room.window.u_value_W_m2K - 1.0 / 7.7, 0.05)
            net.inject(window, g_window_out * (t_out - T[window]), room_id, "outdoor")
        # slab: floor surface | ... core ... | ceiling surface (the slab of the floor below mirrors it)
        for k in range(slab.nodes - 1):
            a, b = f"{room_id}.slab_{k}", f"{room_id}.slab_{k + 1}"
            net.flow(a, b, slab.u_value_W_m2K * (slab.nodes - 1) * A_floor * (T[a] - T[b]))
        # the room's own surfaces: the facade and the window where it has them, always floor and ceiling
        surfaces = [
            (node, area, coefficient)
            for node, area, coefficient in ((ew_in, A_ew, 1.31), (window, A_win, 1.31), (floor, A_floor, 1.52), (ceiling, A_floor, 0.76))
            if node is not None
        ]
        # convection from the room's surfaces to its air
        for surface, area, coefficient in surfaces:
            dT = T[surface] - T[air]
            net.flow(surface, air, natural_convection(dT, coefficient) * area * dT)
        # long-wave radiation among the room's own surfaces (pairwise, symmetric: conservative)
        total_area = sum(a for _, a, _ in surfaces)
        for i in range(len(surfaces)):
            for j in range(i + 1, len(surfaces)):
                (na, aa, _), (nb, ab, _) = surfaces[i], surfaces[j]
                G = EMISSIVITY * STEFAN_BOLTZMANN * aa * ab / total_area
                net.flow(na, nb, radiation(G, T[na], T[nb]))
        # infiltration
        g_inf = RHO_AIR * CP_AIR * A_floor * room.height_m * room.infiltration_ach / 3600.0
        net.inject(air, g_inf * (t_out - T[air]), room_id, "outdoor")
        # sun: absorbed on the facade and the panes, transmitted through glazing and blinds
        if facade:
            net.inject(ew_out, SOLAR_ABSORPTANCE_WALL * A_ew * irradiance, room_id, "solar")
        if glazed:
            blinds = solar_blind_factor(position, slat)
            net.inject(window, SOLAR_ABSORPTANCE_GLASS * A_win * irradiance * blinds, room_id, "solar")
            transmitted = room.window.solar_transmittance * A_win * irradiance * blinds
            targets = {"floor": floor, "ext_wall_in": ew_in, "ceiling": ceiling, "air": air}
            shares = SOLAR_SHARES
            if not facade:  # a fully glazed facade: the facade's share lands on the other targets
                shares = {where: share / (1.0 - SOLAR_SHARES["ext_wall_in"]) for where, share in SOLAR_SHARES.items() if where != "ext_wall_in"}
            for where, share in shares.items():
                net.inject(targets[where], share * transmitted, room_id, "solar")
        # people, artificial light, convector, CCA
        net.inject(air, room.occupant_heat_W * occupants, room_id, "people")
        net.inject(air, sc.costs.light_power_W_m2_lux * A_floor * light_lux, room_id, "light")
        cv = room.convector
        net.inject(air, effectiveness_heat(conv_flow, cv.supply_temperature_K, T[air], cv.ua_W_K), room_id, "convector")
        # a room in no CCA circuit: a passive slab, its CCA heat 0 (the category stays in the books)
        cca_heat = 0.0 if circuit is None else effectiveness_heat(cca_flow, circuit.supply_temperature_K, T[core], circuit.ua_W_m2K * A_floor)
        net.inject(core, cca_heat, room_id, "cca")

    def coupling_flows(self, net: Network, coupling_index: int, T: dict, door_open, book_rooms: tuple[str, ...]):
        """Heat through an inner wall (multi-node, both faces) and, when open, its door."""
        c = self.scenario.couplings[coupling_index]
        con = self.scenario.constructions[c.wall_construction]
        a, b = c.rooms
        nodes = [n.name for n in self.wall_nodes(coupling_index)]
        area = c.wall_area_m2
        for k in range(con.nodes - 1):
            net.flow(nodes[k], nodes[k + 1], con.u_value_W_m2K * (con.nodes - 1) * area * (T[nodes[k]] - T[nodes[k + 1]]))
        for room_side, wall_face in ((a, nodes[0]), (b, nodes[-1])):
            air = air_node(room_side)
            dT = T[wall_face] - T[air]
            heat = (natural_convection(dT, 1.31) + H_INNER_WALL_RADIATIVE) * area * dT
            net.flow(wall_face, air, heat)
            if room_side in book_rooms:
                net.book(room_side, "walls", heat)
        if coupling_index in self.door_fits:
            # heat into a's air from b's air (antisymmetric: what a gains, b loses)
            heat = door_open * door_heat_flow_W(c.door, self.door_fits[coupling_index], T[air_node(b)] - T[air_node(a)])
            net.flow(air_node(b), air_node(a), heat)
            if a in book_rooms:
                net.book(a, "doors", heat)
            if b in book_rooms:
                net.book(b, "doors", -heat)

    def daylight_illuminance(self, room_id: str, position, slat_angle_deg, irradiance):
        """Daylight on the work plane, lux (blinds, glazing, window-to-floor ratio)."""
        room = self.scenario.room(room_id)
        return (
            LUMINOUS_EFFICACY
            * DAYLIGHT_UTILISATION
            * room.window.visible_transmittance
            * irradiance
            * room.window.area_m2
            / room.floor_area_m2
            * visible_blind_factor(position, slat_angle_deg)
        )

    # -- models ------------------------------------------------------------------------------
    @cached_property
    def building_model(self) -> "Model":
        """The coupled building: inputs and disturbances stacked room by room, doors per coupling."""
        sc = self.scenario
        nodes = self.building_nodes
        x = ca.SX.sym("x", len(nodes))
        u = ca.SX.sym("u", len(INPUT_NAMES) * len(self.room_ids))
        d = ca.SX.sym("d", len(DISTURBANCE_NAMES) * len(self.room_ids))
        doors = ca.SX.sym("door_open", max(len(sc.couplings), 1))
        T = {n.name: x[i] for i, n in enumerate(nodes)}
        net = Network()
        nu, nd = len(INPUT_NAMES), len(DISTURBANCE_NAMES)
        for r, rid in enumerate(self.room_ids):
            self.room_flows(net, rid, T, u[r * nu : (r + 1) * nu], d[r * nd : (r + 1) * nd])
        for i in range(len(sc.couplings)):
            self.coupling_flows(net, i, T, doors[i], book_rooms=tuple(self.room_ids))
        return Model.from_network(net, nodes, self.room_ids, x, u, d, doors, neighbour_air=None)

    def zone_model(self, room_id: str, coupled: bool = True) -> "Model":
        """A room's controller model; ``coupled`` False ignores the neighbours (decentralized MPC)."""
        sc = self.scenario
        nodes = self.zone_nodes(room_id)
        neighbours = sc.neighbours_of(room_id)
        x = ca.SX.sym("x", len(nodes))
        u = ca.SX.sym("u", len(INPUT_NAMES))
        d = ca.SX.sym("d", len(DISTURBANCE_NAMES))
        coupling_ids = sc.couplings_of(room_id)
        doors = ca.SX.sym("door_open", max(len(coupling_ids), 1))
        neighbour_air = ca.SX.sym("neighbour_air", max(len(neighbours), 1))
        T = {n.name: x[i] for i, n in enumerate(nodes)}
        for k, nb in enumerate(neighbours):
            T[air_node(nb)] = neighbour_air[k] if coupled else T[air_node(room_id)]
        net = Network()
        self.room_flows(net, room_id, T, u, d)
        for k, i in enumerate(coupling_ids):
            self.coupling_flows(net, i, T, doors[k], book_rooms=(room_id,))
        return Model.from_network(net, nodes, [room_id], x, u, d, doors, neighbour_air=neighbour_air if (neighbours and coupled) else None)


@dataclass
class Model:
    """Symbolic ODE xdot = f(x, u, d, doors[, neighbour_air]) and heat bookings, as CasADi SX."""

    nodes: list[Node]
    rooms: list[str]
    x: ca.SX
    u: ca.SX
    d: ca.SX
    doors: ca.SX
    neighbour_air: ca.SX | None
    xdot: ca.SX
    heat: ca.SX  # (len(rooms) * len(HEAT_CATEGORIES),) W, room-major

    @classmethod
    def from_network(cls, net: Network, nodes, rooms, x, u, d, doors, neighbour_air):
        xdot = ca.vertcat(*[net.into_node.get(n.name, 0) / n.capacity_J_K for n in nodes])
        heat = ca.vertcat(*[net.booked.get((r, c), ca.SX(0)) for r in rooms for c in HEAT_CATEGORIES])
        return cls(nodes, rooms, x, u, d, doors, neighbour_air, xdot, heat)

    @property
    def node_names(self) -> list[str]:
        return [n.name for n in self.nodes]

    @property
    def capacities(self) -> np.ndarray:
        return np.array([n.capacity_J_K for n in self.nodes])

    @property
    def parameters(self) -> list[ca.SX]:
        """The non-state arguments of the ODE, in call order."""
        return [self.u, self.d, self.doors] + ([self.neighbour_air] if self.neighbour_air is not None else [])

    def function(self, name: str = "ode") -> ca.Function:
        return ca.Function(name, [self.x, *self.parameters], [self.xdot, self.heat])

    def index(self, node_name: str) -> int:
        return self.node_names.index(node_name)
