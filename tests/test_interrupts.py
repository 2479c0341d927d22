"""Ctrl-C and SIGTERM stop a dmpc process also when they land inside an IPOPT solve, where CasADi
catches the KeyboardInterrupt and reports a failed solve that its caller would carry on from."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest


SOLVES_UNTIL_STOPPED = textwrap.dedent(
    """
    import sys

    import numpy as np

    from dmpc.agents.ocp import ZoneProblem
    from dmpc.interrupts import Interrupted, install
    from dmpc.model.physics import BuildingPhysics
    from dmpc.plant.disturbances import disturbances_for
    from dmpc.scenarios.schema import load_scenario

    install()
    scenario = load_scenario("six_rooms")
    physics = BuildingPhysics(scenario)
    N = scenario.horizon_steps
    problem = ZoneProblem(physics, "room1")
    x0 = physics.initial_state(problem.model.nodes)
    window = disturbances_for(scenario, N).window(0, N)
    p = problem.parameters(x0, window, np.full((N, scenario.collocation_points, len(problem.neighbours)), 292.0), np.zeros(N), np.zeros(N), 0.0)
    try:
        for _ in range(200):  # ended by the signal; without its check, by this count (exit 0)
            problem.reset()  # a cold solve each time: long enough for a signal to land in it
            solution = problem.solve(p, problem.cold_guess(x0, window))
            print("solved", solution.success, problem.last_attempts, flush=True)
    except Interrupted as exc:
        print("interrupted", exc, flush=True)
        sys.exit(exc.exit_status)
    """
)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_inside_a_solve_raises_after_it_instead_of_a_failed_solve(signum):
    """Signals sent while a zone's problem is solved again and again land in solves (where nearly all
    the time goes). Every solve reported is a converged one: none failed because CasADi swallowed
    the interrupt (without the check after each solve, one does and the loop goes on), and the
    process ends with the signal's status."""
    process = subprocess.Popen([sys.executable, "-c", SOLVES_UNTIL_STOPPED], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = process.stdout.readline()
        assert first.startswith("solved True"), first + process.stderr.read()[-2000:]
        for _ in range(50):  # each further signal is ignored; a few in case the first is early
            if process.poll() is not None:
                break
            process.send_signal(signum)
            time.sleep(0.2)
        out, err = process.communicate(timeout=120)
    finally:
        process.kill()
        process.wait()
    lines = [first.strip(), *out.splitlines()]
    assert process.returncode == 128 + signum, (process.returncode, lines[-5:], err[-2000:])
    assert lines[-1] == f"interrupted {signal.Signals(signum).name}", lines[-5:]
    failed = [line for line in lines[:-1] if not line.startswith("solved True")]
    assert not failed, failed
    assert "Traceback" not in err, err[-2000:]


@pytest.mark.parametrize("moment", ["workers_starting", "workers_solving"])
def test_ctrl_c_stops_a_parallel_comparison_and_its_workers(tmp_path, moment):
    """``dmpc compare --jobs 2``: a terminal's Ctrl-C reaches the whole process group, workers still
    importing (just started) or in the middle of their runs' solves. The comparison ends with status
    130 and one line, no traceback, and no worker outlives it."""
    out = tmp_path / "compare"
    argv = [sys.executable, "-m", "dmpc.cli", "compare", "six_rooms", "--strategies", "centralized,distributed", "--jobs", "2", "--days", "0.25"]
    argv += ["--no-plots", "--out", str(out)]
    process = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)
    )
    try:
        if moment == "workers_starting":
            # from its first sample on, a worker holds or ignores Ctrl-C: one that arrives during its
            # interpreter's start and imports would otherwise end it with a KeyboardInterrupt traceback
            exposed, sampled_until = [], time.monotonic() + 60.0
            while time.monotonic() < sampled_until:
                workers = workers_of_session(process.pid)
                exposed += [pid for pid in workers if not ctrl_c_held_or_ignored(pid)]
                if len(workers) == 2 and sampled_until - time.monotonic() > 3.0:
                    sampled_until = time.monotonic() + 3.0  # both started: their first seconds
                time.sleep(0.01)
            assert len(workers_of_session(process.pid)) == 2, "the two workers never started"
            assert not exposed, f"workers {sorted(set(exposed))} took Ctrl-C while starting"
        else:
            time.sleep(15.0)  # the workers build their solvers and solve
        assert process.poll() is None, "the comparison ended before the signal"
        os.killpg(process.pid, signal.SIGINT)  # as a terminal's Ctrl-C: to every process of the group
        stdout, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    assert process.returncode == 130, (process.returncode, err[-2000:])
    dmpc_lines = [line for line in err.splitlines() if line.startswith("dmpc:")]
    assert dmpc_lines == ["dmpc: interrupted (SIGINT)"], err[-2000:]
    assert "Traceback" not in err and "comparison" not in stdout, err[-2000:]
    assert processes_of_session(process.pid) == []


def processes_of_session(session: int) -> list[int]:
    """Pids of live processes in the session ``session`` (the comparison's, its workers stay in it)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            fields = (entry / "stat").read_text().rpartition(")")[2].split()
        except (OSError, ValueError):
            continue
        if entry.name.isdigit() and int(fields[3]) == session and fields[0] != "Z":
            found.append(int(entry.name))
    return found


def workers_of_session(session: int) -> list[int]:
    """Pids of a comparison's spawned workers in the session ``session``."""
    found = []
    for pid in processes_of_session(session):
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if b"multiprocessing.spawn" in command:
            found.append(pid)
    return found


def ctrl_c_held_or_ignored(pid: int) -> bool:
    """Whether SIGINT is blocked or ignored in ``pid``'s main thread (True when it has gone)."""
    try:
        status = dict(line.split(":\t", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":\t" in line)
    except OSError:
        return True
    sigint = 1 << (signal.SIGINT - 1)
    return bool((int(status["SigBlk"], 16) | int(status["SigIgn"], 16)) & sigint)
