"""Zone hosts: one process running several zone agents, each still its own agent on the bus
(``dmpc zone --zone A --zone B ...``, ``dmpc run --zones-per-process K``). Real runs of six rooms on
a 24-step horizon, with real solves."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from processes import cmdline_of, processes_mentioning, read_events, wait_for_event, wait_for_steps

pytestmark = pytest.mark.multiprocess

ROOMS = [f"room{i}" for i in range(1, 7)]
TIMING_COLUMNS = {"solve_s", "iteration_wall_s", "computation_s"}
"""Wall and CPU times: the only figures a run's processes may change."""


@pytest.fixture(scope="module")
def short_six_rooms(tmp_path_factory) -> Path:
    from dmpc.scenarios import SCENARIO_DIR

    path = tmp_path_factory.mktemp("scenario") / "six_rooms_short.toml"
    path.write_text(f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nhorizon_steps = 24\n')
    return path


def dmpc_run(scenario: Path, steps: int, out: Path, *more: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "dmpc.cli", "run", str(scenario), "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots", *more],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def zone_processes(run_dir: Path) -> dict[int, list[str]]:
    """pid -> the zones of each live zone process of the run, from its command line."""
    from dmpc.launcher import zones_of_command

    found = {pid: zones_of_command(cmdline_of(pid).split()) for pid in processes_mentioning(str(run_dir))}
    return {pid: zones for pid, zones in found.items() if zones is not None}


def all_registered(run_dir: Path) -> None:
    for room in ROOMS:
        wait_for_event(run_dir / "events.jsonl", lambda e, room=room: e["event"] == "zone_registered" and e["zone"] == room, 120)


def finished(proc: subprocess.Popen) -> None:
    """Until the run ends (killed after 300 s), which it must with status 0."""
    try:
        _, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr[-3000:]


@pytest.mark.long  # a minute or more: .ci/run's long stage
def test_zone_hosts_of_three_give_the_figures_of_a_process_per_zone(tmp_path, short_six_rooms):
    steps = 3
    hosted, alone = tmp_path / "hosted", tmp_path / "alone"
    proc = dmpc_run(short_six_rooms, steps, hosted, "--zones-per-process", "3")
    try:
        all_registered(hosted)
        running = zone_processes(hosted)
    finally:
        finished(proc)
    assert sorted(running.values()) == [ROOMS[:3], ROOMS[3:]], "two zone processes, neighbours in the scenario's order together"
    assert sorted(p.name for p in (hosted / "logs").glob("zone-*.log")) == ["zone-room1..room3.log", "zone-room4..room6.log"]
    finished(dmpc_run(short_six_rooms, steps, alone))
    assert len(list((alone / "logs").glob("zone-*.log"))) == 6

    for name in ("iterations.csv", "timeseries.csv"):
        a, b = pd.read_csv(alone / name), pd.read_csv(hosted / name)
        assert list(a.columns) == list(b.columns) and len(a) == len(b), name
        for column in a.columns:
            if column in TIMING_COLUMNS:
                continue
            if a[column].dtype.kind == "f":
                np.testing.assert_allclose(b[column], a[column], rtol=1e-9, atol=1e-12, err_msg=f"{name} {column}")
            else:
                assert (a[column] == b[column]).all(), f"{name} {column}"
    iterations = pd.read_csv(hosted / "iterations.csv")
    assert set(iterations.zone) == set(ROOMS) and iterations.success.all()
    kpis_alone, kpis_hosted = json.loads((alone / "kpis.json").read_text()), json.loads((hosted / "kpis.json").read_text())
    timing = {k for k in kpis_alone if k.startswith("computation_s") or k == "time_ratio"}
    assert timing and {k: v for k, v in kpis_hosted.items() if k not in timing} == {k: v for k, v in kpis_alone.items() if k not in timing}
    assert kpis_hosted["steps"] == steps and sum(kpis_hosted["fallback_steps_by_zone"].values()) == 0
    assert processes_mentioning(str(hosted)) == [] and processes_mentioning(str(alone)) == []


def test_a_zone_host_killed_mid_run_takes_its_zones_and_nothing_else(tmp_path, short_six_rooms):
    steps = 5
    out = tmp_path / "run"
    proc = dmpc_run(short_six_rooms, steps, out, "--zones-per-process", "3")
    try:
        all_registered(out)
        victims = [pid for pid, zones in zone_processes(out).items() if zones == ROOMS[:3]]
        wait_for_steps(out, 2, 120)  # its zones took part in the first steps
        for pid in victims:
            os.kill(pid, signal.SIGKILL)
    finally:
        finished(proc)
    assert len(victims) == 1
    events = read_events(out / "events.jsonl")
    assert {e["zone"] for e in events if e["event"] == "zone_left"} == set(ROOMS[:3])
    exited = [e for e in events if e["event"] == "process_exited"]
    assert [(e["process"], e["returncode"]) for e in exited] == [("zone host room1..room3", -signal.SIGKILL)], "the other host lived to the end"
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps
    assert all(kpis["fallback_steps_by_zone"][z] >= 1 for z in ROOMS[:3]), "their rooms fell back"
    assert all(kpis["fallback_steps_by_zone"][z] == 0 for z in ROOMS[3:])
    survivor = (out / "logs" / "zone-room4..room6.log").read_text()
    assert "room4,room5,room6: peak resident memory" in survivor and "failed" not in survivor, "the other host ended with the run"
    assert processes_mentioning(str(out)) == []


AGENT_RAISES = """\
import sys

from dmpc.agents.process import ZoneAgent
from dmpc.cli import main

zone, failing_step = sys.argv[1], int(sys.argv[2])
real_run_step = ZoneAgent.run_step


def run_step(self):
    if self.zone_id == zone and self.step_start.step >= failing_step:
        raise FloatingPointError(f"{zone}: NaN in the NLP's constraint Jacobian at step {self.step_start.step}")
    return real_run_step(self)


ZoneAgent.run_step = run_step
sys.exit(main(sys.argv[3:]))
"""
RUN_WITH_ONE_AGENT_RAISING = """\
import sys

import dmpc.launcher as launcher
from dmpc.cli import main

agent_raises, zone, failing_step, *run_args = sys.argv[1:]
real = launcher.child_command


def child_command(role, *args, **kwargs):
    command = real(role, *args, **kwargs)
    if role == "zone" and zone in command:  # [python, -P, -m, dmpc.cli, zone, ...]: the same zone command, one agent patched
        return [command[0], "-P", agent_raises, zone, failing_step, *command[4:]]
    return command


launcher.child_command = child_command
sys.exit(main(["run", *run_args]))
"""


def test_an_agent_of_a_zone_host_that_raises_ends_alone_and_its_host_says_so(tmp_path, short_six_rooms):
    steps, failing_step = 4, 2
    out = tmp_path / "run"
    (tmp_path / "agent_raises.py").write_text(AGENT_RAISES)
    (tmp_path / "run_with_one_agent_raising.py").write_text(RUN_WITH_ONE_AGENT_RAISING)
    run_args = [str(short_six_rooms), "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots", "--zones-per-process", "3"]
    ran = subprocess.run(
        [sys.executable, str(tmp_path / "run_with_one_agent_raising.py"), str(tmp_path / "agent_raises.py"), "room5", str(failing_step), *run_args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ran.returncode == 0, ran.stderr[-3000:]
    events = read_events(out / "events.jsonl")
    assert [e["zone"] for e in events if e["event"] == "zone_left"] == ["room5"]
    assert not [e for e in events if e["event"] == "process_exited"], "no process ended before the run"
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps
    assert kpis["fallback_steps_by_zone"]["room5"] == steps - failing_step
    assert all(kpis["fallback_steps_by_zone"][z] == 0 for z in ROOMS if z != "room5")
    iterations = pd.read_csv(out / "iterations.csv")
    assert set(iterations[iterations.step == steps - 1].zone) == set(ROOMS) - {"room5"}, "room5's host mates answered to the end"
    host_log = (out / "logs" / "zone-room4..room6.log").read_text()
    assert "room5: the zone agent failed" in host_log and "FloatingPointError: room5: NaN" in host_log
    assert "1 of 3 zone agent(s) failed: room5: FloatingPointError: room5: NaN in the NLP's constraint Jacobian at step 2" in host_log
    assert processes_mentioning(str(out)) == []


@pytest.mark.parametrize(
    "zones, message",
    [
        (["room1", "room1"], "dmpc: error: zone 'room1' given more than once: each zone has one agent (give each --zone once)"),
        (["room1", "attic"], "dmpc: error: unknown zone 'attic'; scenario 'six_rooms' has room1, room2, room3, room4, room5, room6"),
    ],
)
def test_a_zone_host_given_a_zone_twice_or_an_unknown_one_is_a_user_error(zones, message):
    args = [arg for zone in zones for arg in ("--zone", zone)]
    ran = subprocess.run([sys.executable, "-m", "dmpc.cli", "zone", *args, "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=120)
    assert ran.returncode == 2
    assert ran.stderr.strip().splitlines() == [message]
