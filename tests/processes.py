"""Helpers the multi-process tests share (a plain module: pytest puts tests/ on sys.path)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

DMPC = str(Path(sys.executable).parent / "dmpc")  # the console script, as the image's ENTRYPOINT runs it


def processes_mentioning(text: str) -> list[int]:
    """Pids of live, non-zombie processes (other than this one) whose command line contains ``text``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = next((line for line in (entry / "status").read_text().splitlines() if line.startswith("State:")), "")
        except OSError:
            continue
        if text in cmdline and "zombie" not in state:
            found.append(int(entry.name))
    return found


def cmdline_of(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")


class Processes:
    """dmpc processes with their output in log files; every one killed on ``kill_all()``."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.started: dict[str, subprocess.Popen] = {}
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, args: list[str], env: dict[str, str] | None = None, program: list[str] | None = None) -> subprocess.Popen:
        """``dmpc ARGS`` (or ``PROGRAM ARGS``) with its output in ``<name>.log``."""
        with open(self.log_dir / f"{name}.log", "wb") as log:
            # a shell's background job starts with SIGINT ignored; give the child the default, as a terminal would
            process = subprocess.Popen(
                [*(program or [DMPC]), *args],
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
            )
        self.started[name] = process
        return process

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def wait_for_output(self, name: str, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log(name):
                return
            if self.started[name].poll() is not None:
                break
            time.sleep(0.1)  # the test reads a log file another process writes
        raise AssertionError(f"{name} did not print {text!r} (status {self.started[name].poll()}):\n{self.log(name)[-2000:]}")

    def kill_all(self) -> None:
        for process in self.started.values():
            if process.poll() is None:
                process.kill()
        for process in self.started.values():
            process.wait(timeout=30)


def wait_for_event(events: Path, predicate, timeout_s: float) -> dict:
    """The first line of an events.jsonl another process writes that satisfies ``predicate``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if events.exists():
            for line in events.read_text().splitlines():
                try:
                    event = json.loads(line)
                except json.JSONDecodeError:  # a line being written
                    continue
                if predicate(event):
                    return event
        time.sleep(0.2)  # the test watches a file written by another process
    raise AssertionError(f"no matching event in {events} within {timeout_s} s")


def read_events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def wait_for_steps(run_dir: Path, steps: int, timeout_s: float) -> None:
    """Until the run record in ``run_dir`` holds the plant measurements of ``steps`` steps."""
    from dmpc.records.record import RecordError, read_record

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if read_record(run_dir).complete_steps >= steps:
                return
        except RecordError:  # not written yet
            pass
        time.sleep(0.2)  # the test watches a file written by another process
    raise AssertionError(f"the record in {run_dir} did not reach {steps} steps within {timeout_s} s")


def six_rooms_6h(directory: Path, name: str = "six_rooms_6h.toml") -> Path:
    """The reference case on a 6 h horizon, written into ``directory``: the same processes, messages
    and record as the 24 h one, solves about three times faster (for tests the horizon does not matter to)."""
    from dmpc.scenarios import SCENARIO_DIR

    path = Path(directory) / name
    path.write_text(f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nhorizon_steps = 24\n')
    return path
