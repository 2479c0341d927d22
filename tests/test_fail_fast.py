"""A run fails fast and says why: a child of ``dmpc run`` that fails on its own (the plant's
integrator, a zone's problem, a zone that cannot start) ends the run within seconds, with one line
naming the process and its last error, exit status 1, no traceback, and a readable run directory.
A zone killed from outside is a lost agent: its room falls back and the run goes on (tested in
test_multiprocess.py). Children start the installed dmpc wherever the run is started from."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from processes import processes_mentioning, six_rooms_6h

from dmpc.launcher import child_command, last_error_line
from dmpc.runtime import MemberExit

TESTS = Path(__file__).parent
FAIL_FAST_S = 10.0  # the bound: a broken child ends the run within this many seconds


def test_a_child_started_in_a_folder_with_its_own_dmpc_package_runs_the_installed_dmpc(tmp_path):
    """The first run of a new user: `dmpc run` from a checkout's root, where `dmpc/` is a folder
    that lacks the subpackages the install maps in. The child's command must not import it."""
    shadow = tmp_path / "dmpc"
    shadow.mkdir()
    (shadow / "__init__.py").write_text("raise ImportError('the folder in the working directory was imported')\n")
    program = child_command("zone", Path("s.json"), "tcp/127.0.0.1:1", "r", 1.0, zone="room1")[:4]
    ran = subprocess.run([*program, "check", "six_rooms"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert ran.returncode == 0, ran.stderr[-2000:]
    assert "six_rooms: 6 rooms" in ran.stdout
    # and the same interpreter without -P does import the folder: the check above can fail
    shadowed = subprocess.run([sys.executable, "-m", "dmpc.cli", "check", "six_rooms"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert shadowed.returncode != 0 and "the folder in the working directory was imported" in shadowed.stderr


def test_the_last_error_line_of_a_log_is_the_exception_not_the_traceback(tmp_path):
    log = tmp_path / "zone.log"
    log.write_text(
        textwrap.dedent("""\
        2026-12-15 10:00:00,000 dmpc.zone INFO room1: registered
        Traceback (most recent call last):
          File "x.py", line 3, in <module>
            raise RuntimeError("boom")
        ModuleNotFoundError: No module named 'dmpc.scenarios'
        """)
    )
    assert last_error_line(log) == "ModuleNotFoundError: No module named 'dmpc.scenarios'"
    log.write_text("dmpc: error: unknown zone 'attic'; scenario 'six_rooms' has room1\n2026 dmpc INFO attic rejected payloads: {}\n")
    assert last_error_line(log) == "dmpc: error: unknown zone 'attic'; scenario 'six_rooms' has room1"
    log.write_text("just the last words\n")
    assert last_error_line(log) == "just the last words"
    assert last_error_line(tmp_path / "missing.log") == ""


def test_a_member_exit_says_who_how_and_why():
    assert (
        MemberExit("zone room3", "zone", 1, "ValueError: bad", "logs/zone-room3.log").describe()
        == "zone room3 exited with status 1: ValueError: bad (log: logs/zone-room3.log)"
    )
    killed = MemberExit("plant", "plant", -9, "", "logs/plant.log")
    assert killed.killed_from_outside and killed.describe() == "plant was killed by SIGKILL (log: logs/plant.log)"
    assert not MemberExit("zone room1", "zone", -11, "", "l").killed_from_outside  # a segfault is a crash


RUN_WITH_A_FAULT = textwrap.dedent("""\
    import sys
    import dmpc.launcher as launcher
    from dmpc.cli import main
    fault, role, step, zone = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
    real = launcher.child_command

    def child_command(r, *args, **kwargs):
        command = real(r, *args, **kwargs)
        if r == role and (r == "plant" or command[command.index("--zone") + 1] == zone):
            return [command[0], "-P", {inject!r}, fault, step, "--", *command[4:]]
        return command

    launcher.child_command = child_command
    sys.exit(main(["run", sys.argv[7], "--days", sys.argv[5], "--out", sys.argv[6], "--no-plots"]))
    """).format(inject=str(TESTS / "inject_fault.py"))


def run_with_fault(tmp_path: Path, fault: str, role: str, step: int, zone: str = "", days: float = 6 * 900 / 86400):
    """`dmpc run` (in a child interpreter) with one child given the fault; returns the process result,
    the run directory and the wall time from the fault's step being reached to the run's end."""
    out = tmp_path / "run"
    started = time.monotonic()
    ran = subprocess.run(
        [sys.executable, "-c", RUN_WITH_A_FAULT, fault, role, str(step), zone, repr(days), str(out), str(six_rooms_6h(tmp_path))],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    return ran, out, time.monotonic() - started


def assert_ended_soon_after_the_failure(out: Path, log_name: str) -> None:
    """From the failing child's last words (its log's last write: the traceback as it died) to the
    run directory's KPIs written, at most FAIL_FAST_S."""
    failed_at = (out / "logs" / log_name).stat().st_mtime
    assert (out / "kpis.json").stat().st_mtime - failed_at < FAIL_FAST_S


def assert_one_line_and_a_readable_run_directory(ran, out: Path, who: str, why: str) -> None:
    assert ran.returncode == 1, ran.stderr[-3000:]
    assert "Traceback" not in ran.stderr, ran.stderr[-3000:]
    last = ran.stderr.strip().splitlines()[-1]
    assert last.startswith(f"dmpc: error: run stopped: {who} ") and why in last, last
    assert processes_mentioning(str(out)) == [], "no process of the run outlives it"
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["strategy"] == "distributed"
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines() if line.strip()]
    exited = [e for e in events if e["event"] == "process_exited"]
    assert exited and exited[0]["process"] == who and why in exited[0]["reason"]
    return kpis, exited[0]


@pytest.mark.multiprocess
@pytest.mark.long
def test_a_plant_whose_integrator_fails_ends_the_run_within_seconds_naming_it(tmp_path):
    ran, out, _ = run_with_fault(tmp_path, "plant-integrator-fails", "plant", 2)
    kpis, exited = assert_one_line_and_a_readable_run_directory(ran, out, "plant", 'CVode returned "CV_CONV_FAILURE"')
    assert kpis["steps"] == 2, "the two steps the plant did apply are in the run directory"
    assert_ended_soon_after_the_failure(out, "plant.log")


@pytest.mark.multiprocess
def test_a_zone_whose_problem_raises_ends_the_run_within_seconds_naming_it(tmp_path):
    ran, out, _ = run_with_fault(tmp_path, "zone-solver-raises", "zone", 1, zone="room3")
    kpis, exited = assert_one_line_and_a_readable_run_directory(ran, out, "zone room3", "FloatingPointError: room3: NaN in the NLP")
    # its token may go (the session closes) a moment before the process has ended: the steps finished
    # meanwhile (fast on a 6 h horizon) have room3 on the fallback controller; the run stops before its end
    assert 1 <= kpis["steps"] < 6
    assert kpis["fallback_steps_by_zone"]["room3"] == kpis["steps"] - 1
    assert_ended_soon_after_the_failure(out, "zone-room3.log")


@pytest.mark.multiprocess
def test_a_zone_that_cannot_start_ends_the_run_before_its_first_step(tmp_path):
    from dmpc.launcher import run_distributed
    from dmpc.runtime import RunAborted
    from dmpc.scenarios.schema import load_scenario

    started = time.monotonic()
    with pytest.raises(RunAborted, match=r"zone attic exited with status 2: dmpc: error: unknown zone 'attic'"):
        run_distributed(load_scenario("six_rooms"), 4, tmp_path / "run", zones=["room1", "attic"])
    assert time.monotonic() - started < 60.0, "not the 180 s start-up timeout"
    assert json.loads((tmp_path / "run" / "kpis.json").read_text())["steps"] == 0
    assert processes_mentioning(str(tmp_path / "run")) == []


@pytest.mark.multiprocess
def test_a_coordinator_started_alone_says_whom_it_waits_for_and_ends_in_one_line(tmp_path):
    from dmpc.bus import free_local_endpoint

    endpoint = free_local_endpoint()
    out = tmp_path / "run"
    ran = subprocess.run(
        [
            sys.executable,
            "-P",
            "-m",
            "dmpc.cli",
            "coordinator",
            "six_rooms",
            "--listen",
            endpoint,
            "--run-id",
            "alone",
            "--days",
            "0.1",
            "--out",
            str(out),
            "--startup-timeout",
            "12",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert ran.returncode == 1, ran.stderr[-3000:]
    assert "waiting for the plant, zone room1, zone room2, zone room3, zone room4, zone room5, zone room6 on dmpc/six_rooms/alone" in ran.stderr
    assert "Traceback" not in ran.stderr
    assert ran.stderr.strip().splitlines()[-1] == (
        "dmpc: error: run stopped: no plant appeared under dmpc/six_rooms/alone within 12 s (start one: dmpc plant six_rooms ... with the same --run-id)"
    )
    assert json.loads((out / "kpis.json").read_text())["steps"] == 0
