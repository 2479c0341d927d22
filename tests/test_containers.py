"""``docker-compose.yml`` on a real container engine: podman and podman-compose.

``bash .ci/containers.sh`` installs them (Debian's packages), writes their settings and builds the
project's image; then ``pytest -m container`` runs the project's own compose file, unmodified, for a
few steps (``DMPC_DAYS``): nine containers (router, coordinator, plant, six zones) on a bridge
network, every agent a client of the router found by its service name. Its KPIs are those of the
same steps run as processes (``dmpc run``), and nothing of it is left behind: no container, no
network, no run directory.

Not in the default run (``-m 'not container'`` in pyproject.toml): it needs root, podman and an
image of about 1 GB.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from processes import DMPC

pytestmark = pytest.mark.container

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
IMAGE = "localhost/dmpc:latest"
CONF_DIR = Path(os.environ.get("DMPC_CONTAINERS_DIR", "/tmp/dmpc-containers"))  # as .ci/containers.sh
# 5 steps of 15 min by default, most of the time is start-up; DMPC_DAYS=0.22 (21 steps, 08:00 to
# 13:15, about 40 s more) reaches the first step with discomfort (rooms 1 to 3)
DAYS = os.environ.get("DMPC_DAYS", "0.05")
RUN_DIR = ROOT / "runs" / "six_rooms-compose"  # the coordinator's --out, through the ./runs:/runs volume
AGENTS = ["coordinator", "plant", *(f"room{i}" for i in range(1, 7))]


def engine_env() -> dict[str, str]:
    env = dict(os.environ)
    for var, name in (("CONTAINERS_CONF", "containers.conf"), ("CONTAINERS_STORAGE_CONF", "storage.conf")):
        if var not in env:
            if not (CONF_DIR / name).is_file():
                pytest.fail(f"podman is installed but not set up: no {CONF_DIR / name} (run `bash .ci/containers.sh` as root)")
            env[var] = str(CONF_DIR / name)
    return env


def podman(env: dict[str, str], *args: str, timeout: float = 120, check: bool = True) -> str:
    done = subprocess.run(["podman", *args], env=env, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    if check and done.returncode != 0:
        raise AssertionError(f"podman {' '.join(args)} -> {done.returncode}\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return done.stdout


def free_host_port() -> int:
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        return s.getsockname()[1]


def project_containers(env: dict[str, str], project: str) -> list[str]:
    return podman(env, "ps", "-a", "--filter", f"label=io.podman.compose.project={project}", "--format", "{{.Names}}").split()


def project_networks(env: dict[str, str], project: str) -> list[str]:
    return podman(env, "network", "ls", "--filter", f"label=io.podman.compose.project={project}", "--format", "{{.Name}}").split()


def tear_down(env: dict[str, str], project: str) -> None:
    """podman-compose down (stops and removes the containers; 1.0.3 leaves the network), then
    whatever is left, by the project's label."""
    subprocess.run(["podman-compose", "-f", str(COMPOSE), "-p", project, "down"], env=env, cwd=ROOT, capture_output=True, timeout=300, stdin=subprocess.DEVNULL)
    for name in project_containers(env, project):
        podman(env, "rm", "-f", "-t", "0", name, check=False)
    for name in project_networks(env, project):
        podman(env, "network", "rm", "-f", name, check=False)


def state(env: dict[str, str], container: str) -> tuple[str, int]:
    status, code = podman(env, "inspect", container, "--format", "{{.State.Status}} {{.State.ExitCode}}").split()
    return status, int(code)


def logs(env: dict[str, str], container: str) -> str:
    done = subprocess.run(["podman", "logs", container], env=env, capture_output=True, text=True, timeout=60)
    return (done.stdout + done.stderr)[-3000:]


@pytest.fixture
def engine():
    if shutil.which("podman") is None or shutil.which("podman-compose") is None:
        pytest.skip("podman and podman-compose are not installed (`bash .ci/containers.sh` installs them, as root on Debian)")
    env = engine_env()
    if subprocess.run(["podman", "image", "exists", IMAGE], env=env, timeout=60).returncode != 0:
        pytest.fail(f"no image {IMAGE}: run `bash .ci/containers.sh` (it builds it from the Dockerfile)")
    return env


@pytest.fixture
def run_dir(tmp_path):
    """The compose run writes to ./runs/six_rooms-compose of the checkout: one already there is
    kept aside and put back, and what the test wrote is removed (./runs too if it made it)."""
    runs_existed = RUN_DIR.parent.exists()
    kept = tmp_path / "kept-run-dir"
    if RUN_DIR.exists():
        shutil.move(RUN_DIR, kept)
    yield RUN_DIR
    shutil.rmtree(RUN_DIR, ignore_errors=True)
    if kept.exists():
        shutil.move(kept, RUN_DIR)
    elif not runs_existed:
        shutil.rmtree(RUN_DIR.parent, ignore_errors=True)


def test_the_compose_file_runs_under_podman_with_the_kpis_of_the_same_steps_as_processes(engine, run_dir, tmp_path):
    from dmpc.api import load_scenario, steps_for

    from dmpc.run_control import RUN_KEY_ENV, new_run_key

    env = {**engine, "DMPC_DAYS": DAYS, "DMPC_ROUTER_PORT": str(free_host_port()), RUN_KEY_ENV: new_run_key()}  # every agent keyed
    steps = steps_for(load_scenario("six_rooms"), float(DAYS))
    project = f"dmpcct{uuid.uuid4().hex[:8]}"
    # The same steps as processes, meanwhile (the README's first command, shortened).
    with open(tmp_path / "processes.log", "wb") as log:
        local = subprocess.Popen(
            [DMPC, "run", "six_rooms", "--days", DAYS, "--out", str(tmp_path / "processes"), "--no-plots"],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=tmp_path,
        )
    start = time.monotonic()
    try:
        up = subprocess.run(
            ["podman-compose", "-f", str(COMPOSE), "-p", project, "up", "-d"],
            env=env,
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=600,
            stdin=subprocess.DEVNULL,
        )
        assert up.returncode == 0, f"podman-compose up -> {up.returncode}\n{up.stdout[-3000:]}{up.stderr[-3000:]}"
        started = time.monotonic()
        names = {service: f"{project}_{service}_1" for service in ["router", *AGENTS]}
        assert sorted(project_containers(engine, project)) == sorted(names.values()), "one container per service"
        # podman-compose 1.0.3 ignores --exit-code-from: wait for the coordinator, read its status.
        podman(engine, "wait", names["coordinator"], timeout=600)
        ran = time.monotonic()
        for service in AGENTS:
            status, code = state(engine, names[service])
            assert (status, code) == ("exited", 0), f"{service}: {status}, exit code {code}\n{logs(engine, names[service])}"
        assert state(engine, names["router"])[0] == "running", "the router runs until it is stopped"
        router_log = logs(engine, names["router"])
        coordinator_log = logs(engine, names["coordinator"])
    finally:
        tear_down(engine, project)
        down = time.monotonic()
        if local.poll() is None:
            try:
                local.wait(timeout=600)
            finally:
                if local.poll() is None:
                    local.kill()
    print(f"compose: up {started - start:.0f} s, run {ran - started:.0f} s, down {down - ran:.0f} s; {steps} steps")
    assert project_containers(engine, project) == [] and project_networks(engine, project) == [], "nothing left running"
    assert "listening on tcp/0.0.0.0:7447" in router_log, router_log
    assert "results: /runs/six_rooms-compose" in coordinator_log, coordinator_log
    assert "has no run key" not in coordinator_log, "the coordinator took the key from DMPC_RUN_KEY"

    assert local.returncode == 0, (tmp_path / "processes.log").read_text(errors="replace")[-3000:]
    containers = json.loads((run_dir / "kpis.json").read_text())
    processes = json.loads((tmp_path / "processes" / "kpis.json").read_text())
    for kpis in (containers, processes):
        assert kpis["steps"] == steps and kpis["zones"] == 6 and kpis["processes"] == "multiprocess"
        assert kpis["solver_failures"] == 0 and all(v == 0 for v in kpis["fallback_steps_by_zone"].values())
    # The same problem, solved by the same wheels (the versions the package index gives both) in
    # the same order, deterministically: the numbers agree to the last bit. Checked to 1e-9 relative
    # (1e-12 absolute near zero): room for a different libm, none for a different solution.
    mismatches = [
        f"{key}: {containers[key]!r} in containers, {processes[key]!r} as processes"
        for key in ("energy_kJ", "discomfort_Kh", "iterations_mean")
        if not close(containers[key], processes[key])
    ]
    mismatches += [
        f"discomfort of {zone}: {containers['discomfort_Kh_by_zone'][zone]!r} in containers, {value!r} as processes"
        for zone, value in processes["discomfort_Kh_by_zone"].items()
        if not close(containers["discomfort_Kh_by_zone"][zone], value)
    ]
    worst = 0.0
    series = [list(csv.DictReader(open(d / "timeseries.csv", newline=""))) for d in (run_dir, tmp_path / "processes")]
    assert len(series[0]) == len(series[1]) == steps and series[0][0].keys() == series[1][0].keys()
    for row, (a, b) in enumerate(zip(*series)):
        for column, value in a.items():
            if column == "computation_s":  # wall-clock time
                continue
            x, y = number(value), number(b[column])
            if x is None or y is None:
                ok = value == b[column]
            else:
                ok = close(x, y)
                worst = max(worst, abs(x - y) / max(abs(x), abs(y), 1e-300))
            if not ok:
                mismatches.append(f"timeseries row {row} {column}: {value} in containers, {b[column]} as processes")
    assert not mismatches, "\n".join(mismatches[:20] + [versions(engine)])
    print(
        f"energy {containers['energy_kJ']!r} kJ in containers, {processes['energy_kJ']!r} kJ as processes; discomfort "
        f"{containers['discomfort_Kh']!r} and {processes['discomfort_Kh']!r} Kh; timeseries: largest relative difference {worst:.3g}"
    )


def close(x: float, y: float) -> bool:
    return math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12)


def number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def versions(env: dict[str, str]) -> str:
    """Where the two runs differ, whether the image and this environment have different wheels."""
    probe = "import importlib.metadata as m, sys; print(sys.version.split()[0], *(f'{p}=={m.version(p)}' for p in sys.argv[1:]))"
    packages = ["casadi", "numpy", "scipy", "pandas", "pvlib", "eclipse-zenoh"]
    image = podman(env, "run", "--rm", "--entrypoint", "python3", IMAGE, "-c", probe, *packages, check=False).strip()
    here = subprocess.run([sys.executable, "-c", probe, *packages], capture_output=True, text=True).stdout.strip()
    return f"versions in the image: {image}\nversions here:         {here}"
