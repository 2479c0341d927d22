"""Generated buildings: the TOML scenario of a multi-storey office building, from a few arguments.

``dmpc scenario office --floors 4 --rooms-per-floor 24 --out big.toml`` writes an ordinary,
commented scenario file that a user then edits. Every floor has the same plan: a rectangular floor
plate with offices along all four facades around interior corridors and cores. The plan depends on
the number of rooms per floor:

- 4 rooms: four offices and no corridor; each office has doors to the offices beside it;
- 5 to 11: offices around one central hall, a 3 m wide corridor that every office opens onto;
- 12 or more: a ring corridor in four segments (joined by open fire doors) around a central core
  (stairs, lifts, WCs, shafts); two offices on each short facade, the rest on the long ones.

Every room is an axis-aligned rectangle of the plan, and every number in the file comes from the
rectangles: floor areas, facade lengths (a corner office's end wall is facade too), inner walls
where two rooms share an edge (their net area, doors excluded), doors that fit their walls.
Corridors and cores have no facade and no window. Occupancy varies by room as a function of the
floor area and of ``seed`` (Python's ``random.Random``, stable across versions), so the same
arguments give the same file, byte for byte.

Not modelled (the scenario format has no field for them): heat through the slabs between storeys
(each room's slab faces only that room, as in an intermediate storey of identical floors), the roof
and the ground floor's contact with the ground. The floors therefore differ only in occupancy.

Over 400 lines because the plan, its geometry and the commented file it writes sit together.
"""

from __future__ import annotations

import json
import math
import random
import tomllib
from dataclasses import dataclass, field
from typing import Literal

from .schema import Scenario, scenario_from_dict

MIN_ROOMS_PER_FLOOR = 4
MAX_ROOMS_PER_FLOOR = 60
MAX_FLOORS = 50
RING_FROM_ROOMS = 12
"""From this many rooms per floor, a ring corridor around a core; below, one central hall."""

CcaLayout = Literal["floor", "facade"]
FACADES = ("north", "east", "south", "west")
AZIMUTH = {"north": 0.0, "east": 90.0, "south": 180.0, "west": 270.0}


@dataclass(frozen=True)
class OfficeDefaults:
    """The plan's dimensions and the rooms' use. Typical of a cellular office building, not tuned to any one file."""

    office_depth_m: float = 5.0  # facade to corridor
    office_width_m: float = 4.5  # along the facade, at least (the corner offices are wider by the office depth)
    storey_height_m: float = 3.0  # clear room height
    corridor_width_m: float = 2.0
    hall_width_m: float = 3.0  # the central hall of a small floor
    core_width_m: float = 5.0  # stairs, lifts, WCs, shafts: across the building
    core_min_length_m: float = 4.0
    glazing_ratio: float = 0.4  # window area / main facade area (the six-room case: 6 of 15 m2)
    floor_area_per_person_m2: float = 12.0  # a cellular office's planning figure
    vacancy: float = 0.1  # fraction of offices nobody uses (door closed, light off)
    door_kept_open: float = 0.15  # fraction of occupied offices whose door stands open always
    door_width_m: float = 0.9
    door_height_m: float = 2.1
    opening_width_m: float = 1.8  # a double fire door between corridor segments, held open
    office_lux: float = 500.0  # EN 12464-1: offices 500, corridors 100, WCs and stairs 100-200
    corridor_lux: float = 100.0
    core_lux: float = 150.0
    office_infiltration_ach: float = 0.3


CONSTRUCTION_WEIGHT = {"light": 110.0 / 165.0, "medium": 1.0, "heavy": 260.0 / 165.0}
"""Factor on the schema's heat capacities per construction class: ISO 13790's effective capacities per
floor area (Table 12: light 110, medium 165, heavy 260 kJ/(m2 K)) against its medium class, which the
schema's constructions are."""


PVLIB_WEATHER_NOTE = "        # a real TMY3 year shipped with pvlib (Greensboro, NC): runs on a fresh machine"


@dataclass(frozen=True)
class OfficeEnvelope:
    """What the building is made of and where it stands: climate, construction weight, facade insulation
    and the CCA's size. The defaults write the file the generator always wrote."""

    weather_file: str = "723170TYA.CSV"  # TMY3 CSV or EPW (by its suffix); 'energyplus:weather/<file>' takes one of the EnergyPlus wheel's
    construction_weight: Literal["light", "medium", "heavy"] = "medium"  # factor on every construction's heat capacity (CONSTRUCTION_WEIGHT)
    facade_u_value_W_m2K: float | None = None  # the external wall's U; None: the schema's insulated facade
    cca_ua_W_m2K: float | None = None  # water-to-core heat transfer per m2 of floor; None: the schema's default
    cca_mass_flow_max_kg_s: float = 0.1  # per room section
    cca_supply_temperature_K: float = 303.15
    cca_pump_share: float | None = None  # each circuit's pump delivers this share of its sections' summed maximum at once; None: no limit

    def weather_format(self) -> str:
        return "epw" if self.weather_file.lower().endswith(".epw") else "tmy3"


@dataclass
class Space:
    """A room of the plan: the rectangle [x0, x1] x [y0, y1] of one floor (x east, y north, m)."""

    name: str  # id within a floor: n1, e2, hall, corr_n, core ...
    kind: Literal["office", "corridor", "core"]
    band: str  # north, east, south, west, or interior
    x0: float
    y0: float
    x1: float
    y1: float
    facade_m: dict[str, float] = field(default_factory=dict)  # facade length per orientation

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


@dataclass(frozen=True)
class FloorPlan:
    length_m: float  # east-west
    width_m: float  # north-south
    spaces: list[Space]
    layout: str  # a sentence for the file's header


def _split(start: float, end: float, n: int) -> list[tuple[float, float]]:
    step = (end - start) / n
    return [(start + k * step, start + (k + 1) * step if k < n - 1 else end) for k in range(n)]


def office_floor_plan(rooms_per_floor: int, dims: OfficeDefaults = OfficeDefaults()) -> FloorPlan:
    """One floor's plan with ``rooms_per_floor`` rooms; see the module docstring for the three layouts."""
    _check_range("rooms per floor", rooms_per_floor, MIN_ROOMS_PER_FLOOR, MAX_ROOMS_PER_FLOOR)
    d, w, c = dims.office_depth_m, dims.office_width_m, dims.corridor_width_m
    if rooms_per_floor == MIN_ROOMS_PER_FLOOR:
        layout, interior, per_end = "four offices, no corridor", 0, 1
        inner_width = w
    elif rooms_per_floor < RING_FROM_ROOMS:
        layout, interior, per_end = "offices around a central hall", 1, 1
        inner_width = dims.hall_width_m
    else:
        layout, interior, per_end = "offices around a ring corridor (four segments) and a central core", 5, 2
        inner_width = 2 * c + dims.core_width_m
    offices = rooms_per_floor - interior
    south = (offices - 2 * per_end) // 2
    north = offices - 2 * per_end - south  # the odd office, if any, on the north side
    if interior == 0:
        inner_length = 0.0  # the east and west offices meet in the middle
    elif interior == 1:
        inner_length = max(north * w, w)
    else:
        inner_length = max(north * w, 2 * c + dims.core_min_length_m)
    length, width = inner_length + 2 * d, inner_width + 2 * d
    spaces: list[Space] = []
    # the long facades: the end offices of each side take the corners
    for side, count, y0, y1 in (("north", north, width - d, width), ("south", south, 0.0, d)):
        bays = _split(d, length - d, count) if inner_length > 0 else [(0.0, length)]
        for k, (x0, x1) in enumerate(bays):
            x0 = 0.0 if k == 0 else x0
            x1 = length if k == count - 1 else x1
            spaces.append(Space(f"{side[0]}{k + 1}", "office", side, x0, y0, x1, y1))
    # the short facades, between the long sides' offices
    for side, x0, x1 in (("east", length - d, length), ("west", 0.0, d)):
        for k, (y0, y1) in enumerate(_split(d, width - d, per_end)):
            spaces.append(Space(f"{side[0]}{k + 1}", "office", side, x0, y0, x1, y1))
    if interior == 1:
        spaces.append(Space("hall", "corridor", "interior", d, d, length - d, width - d))
    elif interior == 5:
        spaces += [
            Space("corr_n", "corridor", "interior", d, width - d - c, length - d, width - d),
            Space("corr_s", "corridor", "interior", d, d, length - d, d + c),
            Space("corr_e", "corridor", "interior", length - d - c, d + c, length - d, width - d - c),
            Space("corr_w", "corridor", "interior", d, d + c, d + c, width - d - c),
            Space("core", "core", "interior", d + c, d + c, length - d - c, width - d - c),
        ]
    for s in spaces:
        across, up = s.x1 - s.x0, s.y1 - s.y0
        edges = {"north": (s.y1 == width, across), "south": (s.y0 == 0.0, across), "east": (s.x1 == length, up), "west": (s.x0 == 0.0, up)}
        s.facade_m = {side: round(extent, 6) for side, (on, extent) in edges.items() if on}
    assert len(spaces) == rooms_per_floor
    return FloorPlan(length, width, spaces, layout)


def shared_edge_m(a: Space, b: Space) -> float:
    """Length of the edge two rectangles of one floor share (0 if they only touch at a corner or not at all)."""
    eps = 1e-9
    if abs(a.x1 - b.x0) < eps or abs(b.x1 - a.x0) < eps:
        return max(0.0, min(a.y1, b.y1) - max(a.y0, b.y0))
    if abs(a.y1 - b.y0) < eps or abs(b.y1 - a.y0) < eps:
        return max(0.0, min(a.x1, b.x1) - max(a.x0, b.x0))
    return 0.0


@dataclass(frozen=True)
class Wall:
    a: str
    b: str
    length_m: float
    door: str | None = None  # None, or the door's kind: "office", "opening", "core", "connecting"


def floor_walls(plan: FloorPlan, dims: OfficeDefaults = OfficeDefaults()) -> list[Wall]:
    """Every inner wall of one floor, and where its doors are: each office has one door, onto the
    corridor it shares most wall with (on a floor without corridor, a door to each neighbour);
    corridor segments are joined by open fire doors; the core opens onto the north and south corridors."""
    spaces = plan.spaces
    touching = []
    for i, a in enumerate(spaces):
        for b in spaces[i + 1 :]:
            length = round(shared_edge_m(a, b), 6)
            if length > 1e-6:
                touching.append((a, b, length))
    office_door: dict[str, tuple[str, float]] = {}  # office -> (corridor, wall length) with its door
    for a, b, length in touching:
        for office, other in ((a, b), (b, a)):
            if office.kind == "office" and other.kind == "corridor" and length > office_door.get(office.name, ("", 0.0))[1]:
                office_door[office.name] = (other.name, length)
    walls = []
    for a, b, length in touching:
        kinds = {a.kind, b.kind}
        door = None
        if kinds == {"office"} and not any(s.kind == "corridor" for s in spaces):
            door = "connecting"
        elif "office" in kinds and "corridor" in kinds:
            office, other = (a, b) if a.kind == "office" else (b, a)
            door = "office" if office_door[office.name][0] == other.name else None
        elif kinds == {"corridor"}:
            door = "opening"
        elif kinds == {"core", "corridor"} and {a.name, b.name} & {"corr_n", "corr_s"}:
            door = "core"
        width = dims.opening_width_m if door == "opening" else dims.door_width_m
        if door is not None and length < width + 0.2:
            door = None  # no room for a door frame: a plain wall
        walls.append(Wall(a.name, b.name, length, door))
    return walls


# -- the scenario --------------------------------------------------------------------------------------


def generate_office(
    floors: int,
    rooms_per_floor: int,
    seed: int = 0,
    cca: CcaLayout = "floor",
    name: str | None = None,
    dims: OfficeDefaults = OfficeDefaults(),
    envelope: OfficeEnvelope = OfficeEnvelope(),
) -> str:
    """The TOML text of an office building of ``floors`` identical storeys of ``rooms_per_floor`` rooms.
    ``cca``: one CCA circuit per floor, or per facade zone (one per orientation across all floors,
    and one for the interior rooms); ``envelope``: climate, construction and CCA sizing. Raises
    ValueError for arguments no building can be made of."""
    _check_range("floors", floors, 1, MAX_FLOORS)
    if envelope.construction_weight not in CONSTRUCTION_WEIGHT:
        raise ValueError(f"construction weight: one of {', '.join(CONSTRUCTION_WEIGHT)}, not {envelope.construction_weight!r}")
    for what, value in (
        ("facade U-value", envelope.facade_u_value_W_m2K),
        ("CCA UA", envelope.cca_ua_W_m2K),
        ("CCA mass flow", envelope.cca_mass_flow_max_kg_s),
        ("CCA supply temperature", envelope.cca_supply_temperature_K),
        ("CCA pump share", envelope.cca_pump_share),
    ):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"{what}: give a positive number, not {value}")
    if seed < 0:
        raise ValueError(f"seed: give a whole number 0 or more, not {seed}")
    if cca not in ("floor", "facade"):
        raise ValueError(f"cca: 'floor' or 'facade', not {cca!r}")
    plan = office_floor_plan(rooms_per_floor, dims)
    walls = floor_walls(plan, dims)
    name = name or f"office_{floors}x{rooms_per_floor}"
    rng = random.Random(seed)
    out = _header(plan, floors, rooms_per_floor, seed, cca, name, dims, envelope)
    rooms_out, couplings_out = [], []
    circuits: dict[str, list[str]] = {}
    door_mode: dict[str, str | None] = {}
    for f in range(1, floors + 1):
        rooms_out.append(f"\n# ---- floor {f} " + "-" * 60 + "\n")
        for s in plan.spaces:
            rid = f"f{f}_{s.name}"
            text, door_mode[rid] = _room(rid, s, rng, dims)
            rooms_out.append(text)
            key = f"floor{f}" if cca == "floor" else (s.band if s.kind == "office" else "interior")
            circuits.setdefault(key, []).append(rid)
        couplings_out.append(f"\n# ---- floor {f}: inner walls, net of doors " + "-" * 40 + "\n")
        for wall in walls:
            couplings_out.append(_coupling(f, wall, door_mode, dims))
    out += "".join(rooms_out) + "".join(couplings_out)
    out += "\n# ---- CCA circuits " + "-" * 60 + "\n"
    order = [f"floor{f}" for f in range(1, floors + 1)] if cca == "floor" else [*FACADES, "interior"]
    for cid in order:
        if cid in circuits:
            out += f'\n[[cca_circuits]]\nid = "{cid}"\nrooms = [{", ".join(_q(r) for r in circuits[cid])}]\n'
            out += f"supply_temperature_K = {_num(envelope.cca_supply_temperature_K)}\n"
            out += f"mass_flow_max_kg_s = {_num(envelope.cca_mass_flow_max_kg_s)}   # per room section\n"
            if envelope.cca_pump_share is not None:
                pump = envelope.cca_pump_share * envelope.cca_mass_flow_max_kg_s * len(circuits[cid])
                out += f"pump_mass_flow_max_kg_s = {_num(pump)}   # {_num(envelope.cca_pump_share)} of the sections' summed maximum\n"
            if envelope.cca_ua_W_m2K is not None:
                out += f"ua_W_m2K = {_num(envelope.cca_ua_W_m2K)}   # water to core, per m2 of floor\n"
    validate(out)
    return out


def validate(text: str) -> Scenario:
    """Parse and validate generated text as ``dmpc check`` does (the weather file aside); a failure here is a bug of the generator."""
    return scenario_from_dict(tomllib.loads(text), source="generated office")


def _check_range(what: str, value: int, low: int, high: int) -> None:
    if not low <= value <= high:
        why = " (four offices, one per facade, are the smallest plan; a longer floor would need more than one core)" if what == "rooms per floor" else ""
        raise ValueError(f"{what}: {value} is not possible; give {low} to {high}{why}")


def _num(x: float) -> str:
    r = round(x, 3)
    return repr(float(r)) if r != int(r) else f"{int(r)}.0"


def _q(s: str) -> str:
    return json.dumps(s, ensure_ascii=False)  # a JSON string is a TOML basic string


def _room(rid: str, s: Space, rng: random.Random, dims: OfficeDefaults) -> tuple[str, str | None]:
    """The room's table, and when its office door stands open (None: not an office)."""
    h = dims.storey_height_m
    dx, dy = s.x1 - s.x0, s.y1 - s.y0
    lines = [f"\n[[rooms]]   # {_num(dx)} m x {_num(dy)} m"]
    lines.append(f"id = {_q(rid)}")
    lines.append(f"floor_area_m2 = {_num(s.area)}")
    lines.append(f"height_m = {_num(h)}")
    if s.kind == "office":
        main = max(s.facade_m, key=lambda side: (s.facade_m[side], -FACADES.index(side)))
        window = dims.glazing_ratio * s.facade_m[main] * h
        facade = sum(s.facade_m.values()) * h
        other = [side for side in s.facade_m if side != main]
        ends = "".join(f" + {_num(s.facade_m[side])} m x {_num(h)} m {side} end wall" for side in other)
        note = f"{_num(s.facade_m[main])} m x {_num(h)} m {main} facade{ends} minus the window"
        lines.append(f"facade_azimuth_deg = {_num(AZIMUTH[main])}   # {main}" + (f"; the {' and '.join(other)} end wall counted with it" if other else ""))
        lines.append(f"external_wall_area_m2 = {_num(facade - window)}   # {note}")
        lines.append(f"window = {{ area_m2 = {_num(window)} }}   # {int(round(dims.glazing_ratio * 100))} % of the {main} facade")
        if rng.random() < dims.vacancy:
            lines.append("occupants = 0   # vacant: door closed, light off")
            lines.append("illuminance_setpoint_lux = 0.0")
            s_door = "never"
        else:
            nominal = s.area / dims.floor_area_per_person_m2
            people = max(1, int(round(nominal * rng.uniform(0.5, 1.5))))
            lines.append(f"occupants = {people}")
            lines.append(f"illuminance_setpoint_lux = {_num(dims.office_lux)}")
            s_door = "always" if rng.random() < dims.door_kept_open else "occupied"
        lines.append(f"infiltration_ach = {_num(dims.office_infiltration_ach)}")
    else:
        s_door = None
        what = "corridor" if s.kind == "corridor" else "core: stairs, lifts, WCs, shafts"
        lines.append(f"facade_azimuth_deg = 0.0   # {what}; no facade, so the orientation does not matter")
        lines.append("external_wall_area_m2 = 0.0")
        lines.append("window = { area_m2 = 0.0 }")
        lines.append("occupants = 0   # people pass through; their heat is booked in the offices")
        lines.append(f"illuminance_setpoint_lux = {_num(dims.corridor_lux if s.kind == 'corridor' else dims.core_lux)}   # all of it artificial light")
        lines.append("infiltration_ach = 0.0   # no envelope")
    return "\n".join(lines) + "\n", s_door


def _coupling(floor: int, wall: Wall, door_mode: dict[str, str | None], dims: OfficeDefaults) -> str:
    a, b = f"f{floor}_{wall.a}", f"f{floor}_{wall.b}"
    h = dims.storey_height_m
    lines = ["\n[[couplings]]", f"rooms = [{_q(a)}, {_q(b)}]"]
    if wall.door is None:
        lines.append(f"wall_area_m2 = {_num(wall.length_m * h)}   # {_num(wall.length_m)} m x {_num(h)} m")
        return "\n".join(lines) + "\n"
    if wall.door == "opening":
        width, mode, what = dims.opening_width_m, "always", "fire doors held open"
    elif wall.door == "core":
        width, what = dims.door_width_m, "the core's door"
        mode = "occupied" if "corr_n" in (wall.a, wall.b) else "never"  # the lift and WC lobby; the stair's fire door stays shut
    elif wall.door == "connecting":
        width, what = dims.door_width_m, "a door between the offices"
        mode = "never" if "never" in (door_mode[a], door_mode[b]) else "occupied"
    else:
        width, what = dims.door_width_m, "the office's door"
        mode = door_mode[a] or door_mode[b]
    door_area = width * dims.door_height_m
    lines.append(f"wall_area_m2 = {_num(wall.length_m * h - door_area)}   # {_num(wall.length_m)} m x {_num(h)} m minus {what}")
    lines.append(f'door = {{ width_m = {_num(width)}, height_m = {_num(dims.door_height_m)}, open = "{mode}" }}')
    return "\n".join(lines) + "\n"


def sketch(plan: FloorPlan) -> tuple[list[str], float]:
    """The floor plan as text, north up, each room's name where it fits; and the metres per character across."""
    sx = float(max(1, math.ceil(plan.length_m / 96)))
    sy = 2 * sx  # a character is about twice as tall as it is wide
    cols, rows = round(plan.length_m / sx), round(plan.width_m / sy)
    grid = [[" "] * (cols + 1) for _ in range(rows + 1)]

    def put(r: int, c: int, ch: str) -> None:
        old = grid[r][c]
        grid[r][c] = ch if old in (" ", ch) else "+"

    for s in plan.spaces:
        c0, c1 = round(s.x0 / sx), round(s.x1 / sx)
        r0, r1 = round((plan.width_m - s.y1) / sy), round((plan.width_m - s.y0) / sy)
        for c in range(c0, c1 + 1):
            put(r0, c, "-")
            put(r1, c, "-")
        for r in range(r0, r1 + 1):
            put(r, c0, "|")
            put(r, c1, "|")
        for r, c in ((r0, c0), (r0, c1), (r1, c0), (r1, c1)):
            grid[r][c] = "+"
        label = s.name.replace("corr_", "")
        if s.kind == "corridor" and s.name != "hall":
            label = "corridor" if len("corridor") < c1 - c0 - 1 and r1 - r0 >= 2 else ""
        if len(label) < c1 - c0 - 1 and r1 - r0 >= 2:
            r, c = (r0 + r1) // 2, (c0 + c1 - len(label) + 1) // 2
            grid[r][c : c + len(label)] = list(label)
    return ["".join(row).rstrip() for row in grid], sx


def _envelope_arguments(envelope: OfficeEnvelope) -> str:
    """The command-line options that give ``envelope`` (nothing for the defaults)."""
    default = OfficeEnvelope()
    options = [
        ("--weather", envelope.weather_file, default.weather_file),
        ("--construction", envelope.construction_weight, default.construction_weight),
        ("--facade-u-value", envelope.facade_u_value_W_m2K, default.facade_u_value_W_m2K),
        ("--cca-ua", envelope.cca_ua_W_m2K, default.cca_ua_W_m2K),
        ("--cca-mass-flow", envelope.cca_mass_flow_max_kg_s, default.cca_mass_flow_max_kg_s),
        ("--cca-supply-temperature", envelope.cca_supply_temperature_K, default.cca_supply_temperature_K),
        ("--cca-pump-share", envelope.cca_pump_share, default.cca_pump_share),
    ]
    return "".join(f" {flag} {value:g}" if isinstance(value, float) else f" {flag} {value}" for flag, value, base in options if value != base)


def _door_notes(plan: FloorPlan, dims: OfficeDefaults) -> list[str]:
    size = f"{_num(dims.door_width_m)} m x {_num(dims.door_height_m)} m"
    names = {sp.name for sp in plan.spaces}
    if "hall" in names:
        return [f"# Doors {size}: each office has one onto the hall, open in office hours (some always; a vacant office's never)."]
    if "core" in names:
        return [
            f"# Doors {size}: each office has one onto its corridor, open in office hours (some always; a vacant",
            f"# office's never). The corridor segments meet at {_num(dims.opening_width_m)} m wide double fire doors held open; the core",
            "# opens onto the north corridor (lifts, WCs) in office hours; its stair door to the south corridor stays shut.",
        ]
    return [f"# Doors {size} between neighbouring offices, open in office hours (shut next to a vacant office)."]


def _header(plan: FloorPlan, floors: int, rooms_per_floor: int, seed: int, cca: str, name: str, dims: OfficeDefaults, envelope: OfficeEnvelope) -> str:
    rows, sx = sketch(plan)
    offices = [s for s in plan.spaces if s.kind == "office"]
    per_side = ", ".join(f"{sum(s.band == side for s in offices)} {side}" for side in FACADES)
    circuits = "one per floor" if cca == "floor" else "one per facade zone (north, east, south, west offices of every floor) and one for the interior rooms"
    h = dims.storey_height_m
    storeys, floors_word = ("storey", "floor") if floors == 1 else ("storeys", "floors")
    lines = [
        f"# {name}: an office building of {floors} {storeys} of {rooms_per_floor} rooms, {floors * rooms_per_floor} in all. Generated by",
        f"#   dmpc scenario office --floors {floors} --rooms-per-floor {rooms_per_floor} --seed {seed} --cca {cca}{_envelope_arguments(envelope)}",
        "# It is an ordinary scenario file: edit it, and check it with  dmpc check FILE.",
        "#",
        f"# Every floor, plan view, north up (1 character ~ {_num(sx)} m across, {_num(2 * sx)} m up):",
        "#",
        *[f"#     {row}" for row in rows],
        "#",
        f"# Floor plate {_num(plan.length_m)} m x {_num(plan.width_m)} m, rooms {_num(h)} m high: {plan.layout}.",
        f"# Offices ({per_side}): {_num(dims.office_depth_m)} m deep; the end offices of the long sides take the corners",
        "# (their end wall is facade too, counted with the main facade's orientation). Windows:",
        f"# {int(round(dims.glazing_ratio * 100))} % of the main facade. Occupants: about one per {_num(dims.floor_area_per_person_m2)} m2,",
        f"# varied room by room (seed {seed}); about {int(round(dims.vacancy * 100))} % of the offices are vacant."
        + (" Corridors and core: no facade, no window." if any(sp.kind != "office" for sp in plan.spaces) else ""),
        *_door_notes(plan, dims),
        f"# CCA circuits: {circuits}.",
        "# Not modelled (the format has no field for them): heat through the slabs between storeys (each",
        "# room's slab faces that room only, as in a middle storey of identical floors), the roof, the ground.",
        f"name = {_q(name)}",
        f'description = "Office building, {floors} {floors_word} of {rooms_per_floor} rooms: {plan.layout}; CCA {circuits.split(" (")[0]}"',
        "start = 1999-01-04T08:00:00   # a Monday in January, 8 a.m.",
        "duration_days = 1.0",
        "sampling_s = 900.0",
        "horizon_steps = 96            # 24 h",
        "collocation_points = 2",
        "",
        "[weather]",
        f"format = {_q(envelope.weather_format())}",
        f"file = {_q(envelope.weather_file)}" + (PVLIB_WEATHER_NOTE if envelope.weather_file == OfficeEnvelope.weather_file else ""),
        "",
    ]
    constructions = Scenario.model_fields["constructions"].default_factory()
    if envelope == OfficeEnvelope(weather_file=envelope.weather_file):
        lines.append("# The schema's constructions, written out to be edited: a well-insulated building (facade U 0.35 W/m2K).")
    else:
        facade_u = envelope.facade_u_value_W_m2K or constructions["external_wall"].u_value_W_m2K
        lines.append(
            f"# The schema's constructions, {envelope.construction_weight} (heat capacities x{CONSTRUCTION_WEIGHT[envelope.construction_weight]:.2f},"
            f" ISO 13790 classes), facade U {_num(facade_u)} W/m2K."
        )
    weight = CONSTRUCTION_WEIGHT[envelope.construction_weight]
    for cname, con in constructions.items():
        u_value = envelope.facade_u_value_W_m2K if cname == "external_wall" and envelope.facade_u_value_W_m2K is not None else con.u_value_W_m2K
        lines += [
            f"[constructions.{cname}]",
            f"u_value_W_m2K = {_num(u_value)}",
            f"heat_capacity_J_m2K = {_num(con.heat_capacity_J_m2K * weight)}",
            f"nodes = {con.nodes}",
        ]
    lines += [
        "",
        "[costs]",
        "# As in six_rooms.toml: CCA heat (30 C supply, a heat pump at about twice the efficiency of the",
        "# convectors' 50 C supply) weighs half; light is electricity (primary-energy factor 2.5).",
        "convector_weight = 1.0",
        "cca_weight = 0.5",
        "light_weight = 2.5",
        "discomfort_weight = 100.0",
    ]
    return "\n".join(lines) + "\n"
