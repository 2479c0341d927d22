"""Every process declares exactly what its role lists (dmpc.messages.roles), the lists the router's
access-control list is generated from.

A short real run (a router; the coordinator, the plant and two zone agents, each a real ``dmpc``
process, clients of the router on a private loopback endpoint) notes every declaration each
process's session makes (tests/record_declarations.py): subscribers, liveliness subscribers,
queryables and tokens must be the role's lists exactly and in order; every publisher and put one
of the role's ``publishes`` (and each of those used); every query and liveliness query one of its
lists (some are made only after a fault). The order constraints of the code hold too: the
recorder declares first, the token comes last.
"""

from __future__ import annotations

import json
import sys
import uuid
from collections import defaultdict
from pathlib import Path

import pytest
import zenoh
from processes import Processes, processes_mentioning

from dmpc.bus import free_local_endpoint, zenoh_config
from dmpc.messages import BusKeys
from dmpc.messages.roles import Role, coordinator_role, plant_role, recorder_role, zone_role
from dmpc.runtime import run_prefix
from dmpc.scenarios import SCENARIO_DIR, load_scenario

TESTS = Path(__file__).parent
AGENTS = ["room1", "room2"]
DECLARATIONS = ("subscribes", "watches", "serves", "publishers", "tokens")


def includes(pattern: str, key: str) -> bool:
    return zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key))


def assert_declares_its_role(log: list[tuple[str, str]], role: Role, who: str) -> None:
    made = defaultdict(list)
    for what, key in log:
        made[what].append(key)
    assert made["subscribes"] == list(role.subscribes), f"{who}: subscribers"
    assert made["watches"] == list(role.watches), f"{who}: liveliness subscribers"
    assert made["serves"] == list(role.serves), f"{who}: queryables"
    assert made["tokens"] == list(role.tokens), f"{who}: tokens"
    published = made["publishers"] + made["puts"]
    assert all(any(includes(p, key) for p in role.publishes) for key in published), f"{who}: publishes only its keys: {published}"
    assert all(any(includes(p, key) for key in published) for p in role.publishes), f"{who}: uses every key it may publish"
    assert len(made["publishers"]) == len(set(made["publishers"])), f"{who}: one publisher per key"
    assert set(made["queries"]) <= set(role.queries), f"{who}: queries"
    assert set(made["liveliness_queries"]) <= set(role.liveliness_queries), f"{who}: liveliness queries"
    declarations = [what for what, _ in log if what in DECLARATIONS]
    assert declarations[-len(role.tokens) :] == ["tokens"] * len(role.tokens), f"{who}: the token is declared last"


@pytest.mark.multiprocess
def test_each_process_declares_exactly_its_roles_lists(tmp_path):
    scenario_file = tmp_path / "two_agents.toml"
    scenario_file.write_text(f'extends = "{(SCENARIO_DIR / "six_rooms.toml").resolve()}"\nmpc_rooms = {json.dumps(AGENTS)}\nhorizon_steps = 24\n')
    scenario = load_scenario(scenario_file)
    run_id = f"shape{uuid.uuid4().hex[:8]}"
    keys = BusKeys(run_prefix(scenario, run_id))
    endpoint = free_local_endpoint()
    bus = ["--mode", "client", "--connect", endpoint, "--run-id", run_id]
    days = str(scenario.sampling_s / 86400)  # one step
    logs = tmp_path / "declarations"
    logs.mkdir()
    procs = Processes(tmp_path / "logs")

    def start(name: str, *args: str):
        return procs.start(name, [str(TESTS / "record_declarations.py"), str(logs / f"{name}.jsonl"), "--", *args], program=[sys.executable])

    try:
        with zenoh.open(zenoh_config("router", listen=[endpoint])):
            start("coordinator", "coordinator", str(scenario_file), *bus, "--days", days, "--out", str(tmp_path / "run"), "--no-plots")
            start("plant", "plant", str(scenario_file), *bus, "--days", days)
            for zone in AGENTS:
                start(zone, "zone", str(scenario_file), "--zone", zone, *bus)
            for name, process in procs.started.items():
                process.wait(timeout=600)
                assert process.returncode == 0, f"{name} ended with {process.returncode}: {procs.log(name)[-3000:]}"
    finally:
        procs.kill_all()
    assert json.loads((tmp_path / "run" / "kpis.json").read_text())["steps"] == 1
    assert not (tmp_path / "run" / "plots").exists(), "dmpc coordinator --no-plots drew figures"
    assert processes_mentioning(run_id) == []
    declared = {name: [tuple(json.loads(line)) for line in (logs / f"{name}.jsonl").read_text().splitlines()] for name in procs.started}

    def incarnation(name: str) -> str:
        return keys.incarnation_of(next(key for what, key in declared[name] if what == "tokens"))

    recorder = recorder_role(keys)
    assert_declares_its_role(declared["coordinator"], recorder + coordinator_role(keys, incarnation("coordinator")), "coordinator")
    assert declared["coordinator"][:2] == [("subscribes", s) for s in recorder.subscribes] + [("watches", w) for w in recorder.watches], (
        "the recorder declares first: the record holds every message of the run"
    )
    assert_declares_its_role(declared["plant"], plant_role(keys, incarnation("plant")), "plant")
    for zone in AGENTS:
        assert_declares_its_role(declared[zone], zone_role(keys, zone, scenario.neighbours_of(zone), incarnation(zone)), zone)
        assert ("queries", keys.coordinator_register()) in declared[zone], f"{zone} registered"


def test_key_of_is_the_key_a_message_kind_goes_on():
    keys = BusKeys("dmpc/six_rooms/r1")
    for kind, zone in [
        ("zone_temperature", "room1"),
        ("zone_cca", "room2"),
        ("zone_plan", "room3"),
        ("plant_forecast", "room4"),
        ("step_start", None),
        ("coordinator_iteration", None),
        ("coordinator_register", None),
        ("coordinator_plant_state", None),
        ("plant_trigger", None),
        ("plant_measurement", None),
        ("plant_signals", None),
        ("plant_history", None),
        ("plant_signals_history", None),
        ("run_control", None),
    ]:
        assert keys.parse(keys.key_of(kind, zone)) == (kind, zone)
    assert keys.key_of("zone_cca", "room1") == "dmpc/six_rooms/r1/zone/room1/cca", "not .../zone/room1/zone_cca"
    with pytest.raises(ValueError):
        keys.key_of("zone_cca")
    with pytest.raises(ValueError):
        keys.key_of("zone_alive", "room1")
