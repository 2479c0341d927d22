"""What each process of a run declares on the bus, listed once.

The processes declare exactly these: each loops over its role's lists (``dmpc.runtime.declare_listeners``
and ``declare_tokens``; a zone declares a publisher per ``publishes`` key, the plant one for its
measurements and a put per forecast on ``plant/forecast/<zone>``; the recorder, ``dmpc/records/record.py``,
declares its two ``**`` subscribers itself). The secure router's access-control list is generated
from the same lists (``dmpc.security.access_control``), so the two cannot drift apart, and
tests/test_process_shape.py checks the declarations of a real run against them. Every key comes
from :class:`~.keys.BusKeys`; ``*`` (:data:`~.keys.ANY`) marks a pattern.

============  ====================================================================================
role          lists (``P`` is the run's prefix, ``Z`` the zone, ``N`` each of its neighbours)
============  ====================================================================================
zone ``Z``    subscribes ``P/coordinator/{step,iteration}``, ``P/run/control``, ``P/plant/forecast/Z``,
              ``P/plant/signals`` (what the building measures, never the plant's states),
              ``P/zone/N/temperature``; publishes ``P/zone/Z/{temperature,cca,plan}``; token
              ``P/zone/Z/alive/<incarnation>``; watches ``P/coordinator/alive/*``, ``P/zone/N/alive/*``;
              asks the liveliness of ``P/plant/alive/*`` (before it registers); queries
              ``P/coordinator/register``, ``P/plant/signals_history`` (signals it missed: a late join, a
              restart, a lost message)
plant         subscribes ``P/coordinator/step``, ``P/plant/trigger``, ``P/run/control``; publishes
              ``P/plant/measurement``, ``P/plant/signals``, ``P/plant/forecast/*``; token
              ``P/plant/alive/<incarnation>``; watches ``P/coordinator/alive/*``; serves
              ``P/plant/history``, ``P/plant/signals_history``; queries ``P/coordinator/plant_state``
              (to continue after a restart)
coordinator   takes ``P/zone/*/{cca,temperature,plan}``, ``P/plant/{measurement,signals}`` from its recorder's
              subscriber (decoded once in the process, for the record and for it; the signals for a
              rule-based or centralized run, decided in its process); publishes
              ``P/coordinator/{step,iteration}``, ``P/plant/trigger``, ``P/run/control``; token
              ``P/coordinator/alive/<incarnation>``; watches ``P/zone/*/alive/*``,
              ``P/plant/alive/*``; asks the liveliness of ``P/zone/*/alive/*`` (on ``--resume``);
              serves ``P/coordinator/register``, ``P/coordinator/plant_state``; queries
              ``P/plant/history`` (on ``--resume``)
recorder      (in the coordinator's process and under its identity) subscribes and watches ``P/**``
dashboard     (``dmpc dashboard``, an observer) subscribes ``P/coordinator/{step,iteration}``,
              ``P/zone/*/{temperature,cca}``, ``P/plant/{trigger,measurement}``, ``P/plant/forecast/*``,
              ``P/run/control``; watches ``P/zone/*/alive/*``, ``P/coordinator/alive/*``,
              ``P/plant/alive/*``; declares nothing else: no publisher, token, queryable or query
============  ====================================================================================

The router declares nothing of its own: it forwards, and holds the access-control list. Lists keep
the order the processes declare in (the zone's publishers: temperature, CCA copy, plan).

This module imports nothing but :mod:`.keys` (no zenoh, no scenario): zone ids and neighbours are
plain strings.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields

from .keys import ANY, BusKeys

ZONE, PLANT, COORDINATOR, RECORDER, DASHBOARD = "zone", "plant", "coordinator", "recorder", "dashboard"


@dataclass(frozen=True)
class Role:
    """What one process declares on the bus, as key expressions.

    ``identity`` is who holds the role on the bus: the certificate common name of a secure
    deployment (``coordinator``, ``plant`` or the zone id); the recorder runs under the
    coordinator's.
    """

    role: str
    identity: str
    subscribes: tuple[str, ...] = ()
    """Data subscribers (``declare_subscriber``), each into the process's inbox."""
    takes: tuple[str, ...] = ()
    """Keys whose messages it takes from another role's subscriber in its process, declaring none of
    its own: the coordinator from its recorder's ``P/**`` (``Recorder.hand_on``)."""
    publishes: tuple[str, ...] = ()
    """Keys it puts on (a declared publisher, or ``session.put`` on a key the pattern includes)."""
    tokens: tuple[str, ...] = ()
    """Liveliness tokens it declares (its incarnation in the key), last of its declarations."""
    watches: tuple[str, ...] = ()
    """Liveliness subscribers (with history: the tokens already there too)."""
    liveliness_queries: tuple[str, ...] = ()
    """Patterns it lists the live tokens of (``liveliness().get``)."""
    serves: tuple[str, ...] = ()
    """Queryables it answers."""
    queries: tuple[str, ...] = ()
    """Keys it sends queries to (``session.get``)."""

    def __add__(self, other: Role) -> Role:
        """Both roles' declarations under this one's identity (the coordinator and its recorder), each
        key once, in order."""
        lists = {f.name: tuple(dict.fromkeys(getattr(self, f.name) + getattr(other, f.name))) for f in fields(self) if f.name not in ("role", "identity")}
        return Role(f"{self.role}+{other.role}", self.identity, **lists)


def zone_role(keys: BusKeys, zone_id: str, neighbours: Sequence[str], incarnation: str = ANY) -> Role:
    """A zone agent's declarations; ``neighbours``: the rooms it shares a wall or door with."""
    return Role(
        ZONE,
        zone_id,
        subscribes=(
            keys.step_start(),
            keys.coordinator_iteration(),
            keys.run_control(),
            keys.plant_forecast(zone_id),
            # the measured signals only: the plant's true states (plant/measurement) stay with the coordinator
            keys.plant_signals(),
            *(keys.zone_temperature(nb) for nb in neighbours),
        ),
        publishes=(keys.zone_temperature(zone_id), keys.zone_cca(zone_id), keys.zone_plan(zone_id)),
        tokens=(keys.zone_alive(zone_id, incarnation),),
        # a zone uses a neighbour's trajectory only from an incarnation whose token it has seen
        watches=(keys.coordinator_alive(ANY), *(keys.zone_alive(nb, ANY) for nb in neighbours)),
        # it sees the plant's token before it registers (agents.process.wait_for_plant)
        liveliness_queries=(keys.plant_alive(ANY),),
        # registration, and the signals of steps it missed (a late join, a restart, a lost message)
        queries=(keys.coordinator_register(), keys.plant_signals_history()),
    )


def plant_role(keys: BusKeys, incarnation: str = ANY) -> Role:
    """The plant's declarations."""
    return Role(
        PLANT,
        PLANT,
        subscribes=(keys.step_start(), keys.plant_trigger(), keys.run_control()),
        publishes=(keys.plant_measurement(), keys.plant_signals(), keys.plant_forecast(ANY)),
        tokens=(keys.plant_alive(incarnation),),
        watches=(keys.coordinator_alive(ANY),),
        # a resumed coordinator fetches what the plant applied while none was alive; a zone, the signals it missed
        serves=(keys.plant_history(), keys.plant_signals_history()),
        # a restarted plant asks the coordinator for the state to continue from
        queries=(keys.coordinator_plant_state(),),
    )


def coordinator_role(keys: BusKeys, incarnation: str = ANY) -> Role:
    """The coordinator's own declarations (its recorder's are :func:`recorder_role`)."""
    return Role(
        COORDINATOR,
        COORDINATOR,
        # through the recorder, which decodes every message anyway: a second subscriber on these
        # keys decoded each again, 12 of a six-zone iteration's 25 decodes in this process
        # and run/control, to count a command in the run's name from anyone else
        takes=(keys.zone_cca(ANY), keys.zone_temperature(ANY), keys.zone_plan(ANY), keys.plant_measurement(), keys.plant_signals(), keys.run_control()),
        publishes=(keys.step_start(), keys.coordinator_iteration(), keys.plant_trigger(), keys.run_control()),
        tokens=(keys.coordinator_alive(incarnation),),
        watches=(keys.zone_alive(ANY, ANY), keys.plant_alive(ANY)),
        # a resumed coordinator waits for the zones still alive to register again
        liveliness_queries=(keys.zone_alive(ANY, ANY),),
        serves=(keys.coordinator_register(), keys.coordinator_plant_state()),
        # a resumed coordinator fetches the measurements of the steps the plant applied alone, and
        # a building strategy's the signals its controller observed (coordinator.resume)
        queries=(keys.plant_history(), keys.plant_signals_history()),
    )


def recorder_role(keys: BusKeys) -> Role:
    """The run recorder (``dmpc/records/record.py``), in the coordinator's process: every message and
    every liveliness token of the run."""
    return Role(RECORDER, COORDINATOR, subscribes=(keys.everything(),), watches=(keys.everything(),))


def dashboard_role(keys: BusKeys) -> Role:
    """The dashboard (``dmpc.dashboard``): an observer of the run. It receives what its page shows and
    sees every process come and go, and lists nothing it could send: under the secure router its
    identity may only subscribe (no put, no token, no query), so a dashboard can never steer a run."""
    return Role(
        DASHBOARD,
        DASHBOARD,
        subscribes=(
            keys.step_start(),
            keys.coordinator_iteration(),
            keys.zone_temperature(ANY),
            keys.zone_cca(ANY),
            keys.plant_trigger(),
            keys.plant_measurement(),
            # the comfort band of each room under MPC (its forecast's bounds)
            keys.plant_forecast(ANY),
            keys.run_control(),
        ),
        watches=(keys.zone_alive(ANY, ANY), keys.coordinator_alive(ANY), keys.plant_alive(ANY)),
    )


def run_roles(keys: BusKeys, neighbours: Mapping[str, Iterable[str]]) -> list[Role]:
    """One role per identity of a run, as the router's access-control list sees them: the coordinator
    (with its recorder), the plant, each zone of ``neighbours`` (zone id -> its neighbours), and the
    dashboard, which only observes."""
    return [
        recorder_role(keys) + coordinator_role(keys),
        plant_role(keys),
        *(zone_role(keys, zone, list(nbs)) for zone, nbs in neighbours.items()),
        dashboard_role(keys),
    ]
