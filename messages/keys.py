"""Key expressions of the bus, all under one prefix per building run (``dmpc/<building>``).

Every key is built by a method of :class:`BusKeys`, never written by hand, and every received key
is read back with :meth:`BusKeys.parse`. The key layout under the prefix::

    zone/<zone_id>/temperature          ZoneTemperature    a zone's room-air trajectory
    zone/<zone_id>/cca                  ZoneCca            its local CCA copy and solve info
    zone/<zone_id>/plan                 ZonePlan           its control plan when the iteration ends
    zone/<zone_id>/alive/<incarnation>  liveliness token
    coordinator/iteration               CoordinatorIteration
    coordinator/step                    StepStart
    coordinator/register                queryable: RegisterRequest -> RegisterReply
    coordinator/plant_state             queryable: PlantStateRequest -> the last PlantMeasurement it received
    coordinator/alive/<incarnation>     liveliness token
    plant/trigger                       PlantTrigger
    plant/measurement                   PlantMeasurement   the truth: states, heat flows, KPIs (coordinator, record)
    plant/signals                       PlantSignals       what the building measured (the zones)
    plant/signals_history               queryable: PlantHistoryRequest -> PlantSignals per step since
    plant/forecast/<zone_id>            PlantForecast      one zone's disturbance forecast
    plant/history                       queryable: PlantHistoryRequest -> PlantMeasurement per step since
    plant/alive/<incarnation>           liveliness token
    run/control                         RunControl

For a published key the kind :meth:`BusKeys.parse` returns is the ``kind`` of the message it
carries, so a receiver can pass it to ``decode(..., expected_kind=...)``, and :meth:`BusKeys.key_of`
goes back from a message's kind (and zone) to its key.

Patterns are built by the same methods with :data:`ANY` for a zone id or an incarnation:
``zone_cca(ANY)`` is every zone's CCA copy, ``zone_alive(ANY, ANY)`` every zone's token,
``coordinator_alive(ANY)`` every coordinator incarnation's; :meth:`BusKeys.everything` is the whole
run. What each process declares with them is listed once, in :mod:`.roles`.
Liveliness keys carry the process incarnation because Zenoh aggregates tokens with the same key:
a restarted process must not declare the key of its predecessor.
"""

from __future__ import annotations

import re
import uuid
from dataclasses import dataclass
from typing import Literal, NamedTuple

ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
"""Zone and circuit ids: what a key chunk may hold (the scenario's room id pattern, at most 64)."""

INCARNATION_PATTERN = r"^[0-9a-f]{32}$"
"""A process incarnation: the hex of a uuid4 drawn when the process starts."""

ANY = "*"
"""Wildcard accepted wherever a zone id or incarnation goes, to build subscription patterns."""

KeyKind = Literal[
    "zone_temperature",
    "zone_cca",
    "zone_plan",
    "zone_alive",
    "coordinator_iteration",
    "step_start",
    "coordinator_register",
    "coordinator_plant_state",
    "coordinator_alive",
    "plant_trigger",
    "plant_measurement",
    "plant_signals",
    "plant_forecast",
    "plant_history",
    "plant_signals_history",
    "plant_alive",
    "run_control",
]

_ID = re.compile(ID_PATTERN)
_INCARNATION = re.compile(INCARNATION_PATTERN)
_PREFIX_CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")

_ZONE_KEYS: dict[str, KeyKind] = {"temperature": "zone_temperature", "cca": "zone_cca", "plan": "zone_plan"}
_FIXED_KEYS: dict[tuple[str, str], KeyKind] = {
    ("coordinator", "iteration"): "coordinator_iteration",
    ("coordinator", "step"): "step_start",
    ("coordinator", "register"): "coordinator_register",
    ("coordinator", "plant_state"): "coordinator_plant_state",
    ("plant", "trigger"): "plant_trigger",
    ("plant", "measurement"): "plant_measurement",
    ("plant", "signals"): "plant_signals",
    ("plant", "history"): "plant_history",
    ("plant", "signals_history"): "plant_signals_history",
    ("run", "control"): "run_control",
}
_ALIVE_KEYS: dict[str, KeyKind] = {"coordinator": "coordinator_alive", "plant": "plant_alive"}
_ZONE_LEAVES = {kind: leaf for leaf, kind in _ZONE_KEYS.items()}
_FIXED_PATHS = {kind: path for path, kind in _FIXED_KEYS.items()}


class ParsedKey(NamedTuple):
    """What a received key is: its kind and, for zone keys, the zone id (else None)."""

    kind: KeyKind
    zone_id: str | None


def new_incarnation() -> str:
    """A fresh incarnation id for this process (uuid4 hex, 32 characters)."""
    return uuid.uuid4().hex


def building_prefix(building: str, root: str = "dmpc") -> str:
    """The prefix of one building's run, ``<root>/<building>``."""
    return BusKeys(f"{root}/{building}").prefix


def _zone(zone_id: str) -> str:
    if zone_id != ANY and not _ID.match(zone_id):
        raise ValueError(f"zone id {zone_id!r} does not match {ID_PATTERN}")
    return zone_id


def _incarnation(incarnation: str) -> str:
    if incarnation != ANY and not _INCARNATION.match(incarnation):
        raise ValueError(f"incarnation {incarnation!r} is not a uuid4 hex")
    return incarnation


@dataclass(frozen=True)
class BusKeys:
    """Builds and parses the key expressions of one run, all under ``prefix``.

    ``prefix`` is one or more ``/``-separated chunks of letters, digits, ``_``, ``.`` and ``-``
    (no wildcards), for example ``dmpc/six_rooms``.
    """

    prefix: str

    def __post_init__(self) -> None:
        chunks = self.prefix.split("/")
        if not all(_PREFIX_CHUNK.match(chunk) for chunk in chunks):
            raise ValueError(f"bus prefix {self.prefix!r} must be '/'-separated chunks of [A-Za-z0-9_.-]")

    # -- zones -----------------------------------------------------------------------------
    def zone_temperature(self, zone_id: str) -> str:
        return f"{self.prefix}/zone/{_zone(zone_id)}/temperature"

    def zone_cca(self, zone_id: str) -> str:
        return f"{self.prefix}/zone/{_zone(zone_id)}/cca"

    def zone_plan(self, zone_id: str) -> str:
        return f"{self.prefix}/zone/{_zone(zone_id)}/plan"

    def zone_alive(self, zone_id: str, incarnation: str) -> str:
        return f"{self.prefix}/zone/{_zone(zone_id)}/alive/{_incarnation(incarnation)}"

    # -- coordinator -----------------------------------------------------------------------
    def coordinator_iteration(self) -> str:
        return f"{self.prefix}/coordinator/iteration"

    def step_start(self) -> str:
        return f"{self.prefix}/coordinator/step"

    def coordinator_register(self) -> str:
        return f"{self.prefix}/coordinator/register"

    def coordinator_plant_state(self) -> str:
        return f"{self.prefix}/coordinator/plant_state"

    def coordinator_alive(self, incarnation: str) -> str:
        return f"{self.prefix}/coordinator/alive/{_incarnation(incarnation)}"

    # -- plant -----------------------------------------------------------------------------
    def plant_trigger(self) -> str:
        return f"{self.prefix}/plant/trigger"

    def plant_measurement(self) -> str:
        return f"{self.prefix}/plant/measurement"

    def plant_signals(self) -> str:
        return f"{self.prefix}/plant/signals"

    def plant_signals_history(self) -> str:
        return f"{self.prefix}/plant/signals_history"

    def plant_forecast(self, zone_id: str) -> str:
        return f"{self.prefix}/plant/forecast/{_zone(zone_id)}"

    def plant_history(self) -> str:
        return f"{self.prefix}/plant/history"

    def plant_alive(self, incarnation: str) -> str:
        return f"{self.prefix}/plant/alive/{_incarnation(incarnation)}"

    # -- run -------------------------------------------------------------------------------
    def run_control(self) -> str:
        return f"{self.prefix}/run/control"

    def everything(self) -> str:
        """Every key of this run (for a recorder's subscriber)."""
        return f"{self.prefix}/**"

    def key_of(self, kind: KeyKind, zone_id: str | None = None) -> str:
        """The key of ``kind``: what a message of that kind is published on (``zone_id``: the zone of
        a zone key or a forecast); the inverse of :meth:`parse`. Liveliness keys, which need an
        incarnation, have their own methods."""
        if kind in _ZONE_LEAVES or kind == "plant_forecast":
            if zone_id is None:
                raise ValueError(f"a {kind} key needs a zone id")
            return self.plant_forecast(zone_id) if kind == "plant_forecast" else f"{self.prefix}/zone/{_zone(zone_id)}/{_ZONE_LEAVES[kind]}"
        if kind in _FIXED_PATHS:
            return f"{self.prefix}/{'/'.join(_FIXED_PATHS[kind])}"
        raise ValueError(f"{kind!r} is not the kind of a published or queried key")

    def parse(self, key: str) -> ParsedKey:
        """The kind and zone id of a received key; ValueError for a key outside this contract."""
        head = self.prefix + "/"
        if not key.startswith(head):
            raise ValueError(f"key {key!r} is not under {self.prefix!r}")
        parts = key[len(head) :].split("/")
        match parts:
            case ["zone", zone_id, leaf] if leaf in _ZONE_KEYS and _ID.match(zone_id):
                return ParsedKey(_ZONE_KEYS[leaf], zone_id)
            case ["zone", zone_id, "alive", incarnation] if _ID.match(zone_id) and _INCARNATION.match(incarnation):
                return ParsedKey("zone_alive", zone_id)
            case ["plant", "forecast", zone_id] if _ID.match(zone_id):
                return ParsedKey("plant_forecast", zone_id)
            case [role, "alive", incarnation] if role in _ALIVE_KEYS and _INCARNATION.match(incarnation):
                return ParsedKey(_ALIVE_KEYS[role], None)
            case [group, leaf] if (group, leaf) in _FIXED_KEYS:
                return ParsedKey(_FIXED_KEYS[(group, leaf)], None)
        raise ValueError(f"key {key!r} is not a dmpc bus key")

    def incarnation_of(self, alive_key: str) -> str:
        """The incarnation id at the end of a liveliness key (zone, coordinator or plant)."""
        if not self.parse(alive_key).kind.endswith("_alive"):
            raise ValueError(f"key {alive_key!r} is not a liveliness key")
        return alive_key.rsplit("/", 1)[1]
