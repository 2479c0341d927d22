"""A zone host (``dmpc zone --zone A --zone B ...``): several zone agents (``agents.process``) in
one process, each in its own thread and still its own agent on the bus (its incarnation, liveliness
token, subscribers, publishers, inbox and registration), on the process's one Zenoh session: the
imports and the session are paid once per host. One zone is a host of one (:func:`main`).
"""

from __future__ import annotations

import logging
import threading
from contextlib import ExitStack

import zenoh

from ..bus import open_session
from ..messages import BusKeys, new_incarnation
from ..messages.roles import zone_role
from ..runtime import Inbox, declare_listeners, declare_tokens, peak_resident_MB, process_age_s, run_prefix
from ..scenarios.schema import Scenario
from .process import HostStopping, ZoneAgent, register, wait_for_plant

log = logging.getLogger("dmpc.zone")


def check_zone_ids(scenario: Scenario, zone_ids: list[str]) -> None:
    """ValueError, one line saying what to fix, unless ``zone_ids`` are rooms of ``scenario``, each once."""
    if not zone_ids:
        raise ValueError("no zone given: name at least one room (--zone ID)")
    unknown = [z for z in zone_ids if z not in scenario.room_ids]
    if unknown:
        listed = ", ".join(repr(z) for z in dict.fromkeys(unknown))
        raise ValueError(f"unknown zone{'s' if len(set(unknown)) > 1 else ''} {listed}; scenario {scenario.name!r} has {', '.join(scenario.room_ids)}")
    repeated = [z for z in dict.fromkeys(zone_ids) if zone_ids.count(z) > 1]
    if repeated:
        listed = ", ".join(repr(z) for z in repeated)
        raise ValueError(f"zone{'s' if len(repeated) > 1 else ''} {listed} given more than once: each zone has one agent (give each --zone once)")


class HostedAgent:
    """One zone agent of a zone host, run in its own thread. The thread owns what the agent declared
    (subscribers, publishers, tokens) and undeclares it as the agent ends, however it ends: a zone
    whose agent raised leaves the bus at once, so the coordinator drops it and its room falls back,
    while the host's other agents go on."""

    def __init__(self, agent: ZoneAgent, declared: ExitStack):
        self.agent, self.zone_id = agent, agent.zone_id
        self.error: Exception | None = None
        self.thread = threading.Thread(target=self._run, args=(declared,), name=f"zone-{agent.zone_id}")
        self.thread.start()

    def _run(self, declared: ExitStack) -> None:
        with declared:
            try:
                self.agent.run()
            except Exception as exc:
                self.error = exc
                log.exception("%s: the zone agent failed; it leaves the bus (its room falls back), the host's other zones go on", self.zone_id)
        log.info("%s: agent ended", self.zone_id)

    def stop(self) -> None:
        """From the host's thread: end the agent at its next wait (a solve under way finishes first)."""
        self.agent.inbox.put(HostStopping())


def start_zone(
    stack: ExitStack, session: zenoh.Session, scenario: Scenario, keys: BusKeys, zone_id: str, register_timeout_s: float, strategy: str
) -> ZoneAgent | None:
    """One zone agent on ``session``, ready and registered; its declarations owned by ``stack``. None
    when the coordinator refused it (logged)."""
    incarnation = new_incarnation()
    role = zone_role(keys, zone_id, scenario.neighbours_of(zone_id), incarnation)
    inbox = Inbox(keys)
    declare_listeners(stack, session, role, inbox)
    # ready to solve before it registers: a zone admitted at a step boundary answers that step
    agent = stack.enter_context(ZoneAgent(scenario, zone_id, session, keys, incarnation, inbox, strategy))
    ready_after_s = process_age_s()
    # last, so that whoever sees this token finds every subscriber above already declared
    declare_tokens(stack, session, role)
    stack.callback(inbox.report_rejections, zone_id)
    wait_for_plant(session, keys, register_timeout_s)
    reply = register(session, keys, scenario, zone_id, incarnation, register_timeout_s, strategy)
    if not reply.accepted:
        log.error("%s: the coordinator refused this zone: %s", zone_id, reply.reason)
        return None
    agent.registered_with = reply.incarnation
    # what benchmarks/memory.py reads from a run's logs
    log.info("%s: solvers built %.2f s after its start, registered %.2f s after its start", zone_id, ready_after_s, process_age_s())
    return agent


def stop_agents(hosted: list[HostedAgent]) -> None:
    """End every agent still running and wait for each (each finishes a solve under way first)."""
    for h in hosted:
        h.stop()
    for h in hosted:
        h.thread.join()


def main_host(
    scenario: Scenario,
    zone_ids: list[str],
    config: zenoh.Config,
    run_id: str | None = None,
    register_timeout_s: float = 120.0,
    strategy: str = "distributed",
) -> int:
    """A zone host: the agents of ``zone_ids`` (``strategy`` 'distributed' or 'decentralized') in this
    process, on its one Zenoh session, until the coordinator ends the run or goes away. Each is its
    own agent on the bus (its incarnation, tokens, subscribers, publishers, inbox and registration)
    and runs in its own thread; they share the imports and the session. Zones start one after
    another in the order given, each registering, and answering, as soon as its solvers are built.

    Returns 0 when every agent ended with the run; 1 when an agent raised (logged with its zone id:
    that agent ended and left the bus, the others went on to the end); 2 when the coordinator
    refused a zone (the agents already started are stopped). A start-up error (no plant, no
    coordinator) stops the agents already started and is raised."""
    check_zone_ids(scenario, zone_ids)
    keys = BusKeys(run_prefix(scenario, run_id))
    hosted: list[HostedAgent] = []
    with open_session(config) as session, ExitStack() as stack:
        # closed before the session: whatever ends the host early ends its running agents first
        stack.callback(stop_agents, hosted)
        for zone_id in zone_ids:
            with ExitStack() as declared:
                agent = start_zone(declared, session, scenario, keys, zone_id, register_timeout_s, strategy)
                if agent is None:
                    return 2
                hosted.append(HostedAgent(agent, declared.pop_all()))
        for h in hosted:
            h.thread.join()
        # at exit: what benchmarks/memory.py reads from a run's logs
        log.info("%s: peak resident memory %.1f MB, %d zone(s) in this process", ",".join(zone_ids), peak_resident_MB(), len(zone_ids))
        failed = [h for h in hosted if h.error is not None]
        if failed:
            reasons = "; ".join(f"{h.zone_id}: {type(h.error).__name__}: {h.error}" for h in failed)
            log.error("%d of %d zone agent(s) failed: %s", len(failed), len(hosted), reasons)
            return 1
        return 0


def main(
    scenario: Scenario, zone_id: str, config: zenoh.Config, run_id: str | None = None, register_timeout_s: float = 120.0, strategy: str = "distributed"
) -> int:
    """Run one zone agent: a zone host of one zone (:func:`main_host`)."""
    return main_host(scenario, [zone_id], config, run_id, register_timeout_s, strategy)
