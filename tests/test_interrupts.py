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


def test_ctrl_c_stops_a_parallel_comparison_and_its_workers(tmp_path):
    """``dmpc compare --jobs 2``: a terminal's Ctrl-C reaches the whole process group, workers in the
    middle of their runs' solves too. The comparison ends with status 130 and one line, and no
    worker outlives it."""
    out = tmp_path / "compare"
    argv = [sys.executable, "-m", "dmpc.cli", "compare", "six_rooms", "--strategies", "centralized,distributed", "--jobs", "2", "--days", "0.25"]
    argv += ["--no-plots", "--out", str(out)]
    process = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)
    )
    try:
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
