"""Deployment on separate machines: every process a client of one Zenoh router.

- A run by hand through ``dmpc router``, with the clients (the coordinator first) started before
  the router: they wait for it, then the run completes and every process but the router exits.
- ``docker-compose.yml`` (run on podman by tests/test_containers.py, ``pytest -m container``): every
  service's command is a valid ``dmpc`` command, every zone of the scenario has a service, endpoints
  and run ids line up; and the same commands, run as plain processes against a router on 127.0.0.1,
  complete a short run.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
import uuid
from pathlib import Path

import pytest

from dmpc.records.record import read_record

from dmpc.bus import free_local_endpoint
from processes import DMPC, Processes, processes_mentioning

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
ROUTER_SERVICE, ROUTER_PORT = "router", 7447
ROLES = ("router", "coordinator", "plant", "zone")


def check_run_dir(out: Path, steps: int) -> dict:
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps and kpis["zones"] == 6 and kpis["processes"] == "multiprocess"
    assert kpis["consensus_mae"] < 0.005
    assert kpis["solver_failures"] == 0
    assert all(v == 0 for v in kpis["fallback_steps_by_zone"].values()), "every room was under its agent"
    return kpis


def finish(procs: Processes, router: subprocess.Popen, others: list[subprocess.Popen], coordinator: subprocess.Popen) -> None:
    """The coordinator ends the run, zones and plant exit by themselves, the router stays until stopped."""
    coordinator.wait(timeout=400)
    assert coordinator.returncode == 0, procs.log("coordinator")[-3000:]
    for p in others:
        p.wait(timeout=60)
        assert p.returncode == 0, f"{p.args[1:3]} ended with {p.returncode}"
    assert router.poll() is None, "the router runs until it is stopped"
    router.send_signal(signal.SIGINT)
    router.wait(timeout=30)
    assert router.returncode == 0


# -- by hand -------------------------------------------------------------------------------------


@pytest.mark.multiprocess
@pytest.mark.long  # a minute or more: .ci/run's long stage
def test_a_run_through_a_router_started_after_its_clients(tmp_path):
    """Three 'machines' as docs/deployment.md describes them, on loopback: the coordinator, the plant and
    the zones are started first, as clients, with the run's key file; each waits for the router; then the router comes up."""
    endpoint = free_local_endpoint()
    run_id = f"dep{uuid.uuid4().hex[:10]}"
    steps = 3
    days = "0.03"  # 3 steps of 15 min
    out = tmp_path / "run"
    key = tmp_path / "week1.key"
    assert subprocess.run([DMPC, "key", "--out", str(key)], capture_output=True).returncode == 0
    client = ["--mode", "client", "--connect", endpoint, "--run-id", run_id, "--key-file", str(key)]
    procs = Processes(tmp_path / "logs")
    try:
        coordinator = procs.start("coordinator", ["coordinator", "six_rooms", *client, "--days", days, "--out", str(out), "--no-plots"])
        procs.wait_for_output("coordinator", "waiting until the router is up", 60)
        plant = procs.start("plant", ["plant", "six_rooms", *client, "--days", days])
        zones = [procs.start(f"room{i}", ["zone", "six_rooms", "--zone", f"room{i}", *client]) for i in range(1, 7)]
        for name in ["plant", *(f"room{i}" for i in range(1, 7))]:
            procs.wait_for_output(name, f"dmpc: connecting to {endpoint} (waiting until the router is up", 60)
        time.sleep(2.0)  # they wait, they do not fail
        assert all(p.poll() is None for p in procs.started.values()), "a client gave up before the router was up"
        router = procs.start("router", ["router", "--listen", endpoint])
        finish(procs, router, [plant, *zones], coordinator)
    finally:
        procs.kill_all()
    check_run_dir(out, steps)
    assert "listening on " + endpoint in procs.log("router")
    assert not [name for name in procs.started if "has no run key" in procs.log(name)], "every process of the run has its key"
    assert processes_mentioning(run_id) == [] and processes_mentioning(endpoint) == [], "no process outlives the run"


# -- docker-compose.yml ----------------------------------------------------------------------------


@pytest.mark.multiprocess
@pytest.mark.parametrize(
    "role, stop, status", [("zone", signal.SIGINT, 130), ("plant", signal.SIGTERM, 128 + signal.SIGTERM), ("coordinator", signal.SIGINT, 130)]
)
def test_a_client_waiting_for_its_router_stops_on_ctrl_c_or_sigterm(tmp_path, role, stop, status):
    """While a client waits for its router it sits inside Zenoh, where Python's signal handlers do
    not run: the session is opened on a helper thread so that Ctrl-C and SIGTERM still work."""
    endpoint = free_local_endpoint()  # nobody listens there
    procs = Processes(tmp_path / "logs")
    args = {
        "zone": ["zone", "six_rooms", "--zone", "room1"],
        "plant": ["plant", "six_rooms"],
        "coordinator": ["coordinator", "six_rooms", "--out", str(tmp_path / "run")],
    }[role]
    try:
        process = procs.start(role, [*args, "--mode", "client", "--connect", endpoint, "--run-id", "nobody"])
        procs.wait_for_output(role, "waiting until the router is up", 60)
        time.sleep(1.0)  # inside zenoh.open by now
        process.send_signal(stop)
        assert process.wait(timeout=20) == status, procs.log(role)[-2000:]
    finally:
        procs.kill_all()


def load_compose(variables: dict[str, str] | None = None) -> dict:
    """The compose file as compose reads it with ``variables`` set and no other: ${DMPC_DAYS:-1} is 1."""
    yaml = pytest.importorskip("yaml", reason="PyYAML (the test extra) reads docker-compose.yml")
    variables = variables or {}
    text = re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}", lambda m: variables.get(m.group(1), m.group(2) or ""), COMPOSE.read_text())
    return yaml.safe_load(text)


def parse_command(service: str, command) -> "argparse.Namespace":  # noqa: F821
    from dmpc.cli import build_parser

    assert isinstance(command, list) and all(isinstance(a, str) for a in command), f"{service}: command in exec form (a list of strings)"
    try:
        return build_parser().parse_args(command)
    except SystemExit:
        pytest.fail(f"service {service}: `dmpc {' '.join(command)}` is not a valid dmpc command")


def compose_services() -> dict[str, tuple[dict, object]]:
    return {name: (spec, parse_command(name, spec.get("command"))) for name, spec in load_compose()["services"].items()}


def test_every_variable_of_the_compose_file_has_a_default():
    text = COMPOSE.read_text()
    # no key by default: ${DMPC_RUN_KEY} is empty when unset (podman-compose 1.0.3 reads no empty default, ${VAR:-})
    defaulted = re.findall(r"\$\{[A-Za-z_][A-Za-z0-9_]*:-[^}]+\}", text) + re.findall(r"\$\{DMPC_RUN_KEY\}", text)
    assert sorted(re.findall(r"\$\{[^}]*\}", text)) == sorted(defaulted), "every ${VAR} as ${VAR:-default}"


def test_every_agent_of_the_compose_file_takes_the_run_key_from_the_environment():
    from dmpc.run_control import RUN_KEY_ENV, new_run_key

    key = new_run_key()
    services = load_compose({RUN_KEY_ENV: key})["services"]
    agents = {name for name, spec in services.items() if spec["command"][0] in ("coordinator", "plant", "zone")}
    assert agents == {"coordinator", "plant", *(f"room{i}" for i in range(1, 7))}
    assert all((services[name].get("environment") or {}).get(RUN_KEY_ENV) == key for name in agents)
    assert all((spec.get("environment") or {}).get(RUN_KEY_ENV) == "" for spec in load_compose()["services"].values() if spec["command"][0] != "router")


def test_every_compose_service_runs_a_valid_dmpc_command_from_the_project_image():
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^ARG BASE=python:3\.11-slim\s*$", dockerfile, re.M) and re.search(r"^FROM \$\{BASE\}\s*$", dockerfile, re.M)
    assert re.search(r'^ENTRYPOINT \["dmpc"\]\s*$', dockerfile, re.M), "the image's entry point is the dmpc command"
    roles = {}
    for name, (spec, args) in compose_services().items():
        assert args.command in ROLES, f"{name}: dmpc {args.command} is not a process of a run"
        assert spec.get("build") in (".", {"context": "."}), f"{name}: built from the repository's Dockerfile"
        roles.setdefault(args.command, []).append(name)
    assert roles["router"] == [ROUTER_SERVICE] and roles["coordinator"] == ["coordinator"] and roles["plant"] == ["plant"]


def test_every_zone_of_the_scenario_has_a_service_and_the_endpoints_and_run_ids_line_up():
    from dmpc.api import load_scenario, steps_for

    services = compose_services()
    router_spec, router = services[ROUTER_SERVICE]
    assert router.listen == [f"tcp/0.0.0.0:{ROUTER_PORT}"], "the router listens on every interface of its container"
    assert any(str(p).split(":")[-1] == str(ROUTER_PORT) for p in router_spec.get("ports", [])), "router port published"
    agents = {name: (spec, args) for name, (spec, args) in services.items() if name != ROUTER_SERVICE}
    scenarios = {args.scenario for _, args in agents.values()}
    assert len(scenarios) == 1, f"one scenario for every process, not {scenarios}"
    scenario = load_scenario(scenarios.pop())
    zone_services = {name: args.zone for name, (_, args) in agents.items() if args.command == "zone"}
    assert all(len(zones) == 1 for zones in zone_services.values()), f"one zone agent per container, not {zone_services}"
    zones = {zones[0]: name for name, zones in zone_services.items()}
    assert sorted(zones) == sorted(scenario.agent_rooms), "one zone service per room under MPC"
    assert all(name == zone for zone, name in zones.items()), "zone services are named after their rooms"
    for name, (spec, args) in agents.items():
        assert args.mode == "client", f"{name}: a client of the router"
        assert args.connect == [f"tcp/{ROUTER_SERVICE}:{ROUTER_PORT}"], f"{name}: connects to the router service by name"
        depends = spec.get("depends_on", [])
        assert ROUTER_SERVICE in (depends if isinstance(depends, list) else list(depends)), f"{name}: depends_on the router"
    run_ids = {args.run_id for _, args in agents.values()}
    assert len(run_ids) == 1 and None not in run_ids, f"one --run-id for every process, not {run_ids}"
    coordinator_spec, coordinator = agents["coordinator"]
    plant = agents["plant"][1]
    assert steps_for(scenario, coordinator.days) == steps_for(scenario, plant.days), "plant and coordinator agree on the run length"
    mounts = [str(v).split(":")[1] for v in coordinator_spec.get("volumes", [])]
    assert any(coordinator.out.startswith(m.rstrip("/") + "/") for m in mounts), "the coordinator writes its run directory to a volume"


def test_the_router_config_in_deploy_loads_and_listens_on_the_compose_port():
    import zenoh

    config = zenoh.Config.from_file(str(ROOT / "deploy" / "router.json5"))
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == [f"tcp/0.0.0.0:{ROUTER_PORT}"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def local_command(args: list[str], endpoint: str, days: str, run_root: Path, mounts: dict[str, Path]) -> list[str]:
    """A compose command as a plain process: the router service -> 127.0.0.1 and a free port, every
    listen on loopback only, --days shortened, container paths mapped as the service's volumes."""
    out = []
    for i, arg in enumerate(args):
        if arg in (f"tcp/{ROUTER_SERVICE}:{ROUTER_PORT}", f"tcp/0.0.0.0:{ROUTER_PORT}"):
            arg = endpoint
        elif i > 0 and args[i - 1] == "--days":
            arg = days
        else:
            for container, host in mounts.items():
                if arg.startswith(container.rstrip("/") + "/"):
                    arg = str(host / arg[len(container.rstrip("/")) + 1 :])
        out.append(arg)
    return out


@pytest.mark.multiprocess
@pytest.mark.long  # a minute or more: .ci/run's long stage
def test_the_compose_commands_run_as_plain_processes_and_complete_a_short_run(tmp_path):
    from dmpc.run_control import RUN_KEY_ENV, authentic, new_run_key

    run_key = new_run_key()
    compose = load_compose({RUN_KEY_ENV: run_key})  # as after `export DMPC_RUN_KEY=$(openssl rand -hex 32)`
    endpoint = free_local_endpoint()
    steps, days = 3, "0.03"
    procs = Processes(tmp_path / "logs")
    started = {}
    try:
        for name in sorted(compose["services"], key=lambda n: n != ROUTER_SERVICE):  # depends_on: the router first
            spec = compose["services"][name]
            mounts = {}
            for volume in spec.get("volumes", []):
                host, container = str(volume).split(":")[:2]
                mounts[container] = tmp_path / "host" / host
            env = {k: str(v) for k, v in (spec.get("environment") or {}).items()}
            started[name] = procs.start(name, local_command(spec["command"], endpoint, days, tmp_path, mounts), env)
        coordinator_args = parse_command("coordinator", procs.started["coordinator"].args[1:])
        finish(procs, started[ROUTER_SERVICE], [p for n, p in started.items() if n not in (ROUTER_SERVICE, "coordinator")], started["coordinator"])
    finally:
        procs.kill_all()
    out = Path(coordinator_args.out)
    assert out.is_relative_to(tmp_path / "host"), "the run directory landed in the coordinator's volume"
    check_run_dir(out, steps)
    for name in started:
        assert "has no run key" not in procs.log(name), f"{name} got the run key from DMPC_RUN_KEY"
    record = read_record(out)
    signed_kinds = [m for m in record.messages() if m.kind in ("plant_measurement", "step_start", "plant_trigger")]
    assert signed_kinds and all(authentic(run_key, record.keys.prefix, m) for m in signed_kinds), "signed with the compose file's key"
    assert processes_mentioning(endpoint) == [], "no process outlives the run"
