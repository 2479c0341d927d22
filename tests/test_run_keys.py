"""Run keys for processes started by hand (issue 26): ``dmpc key --out FILE`` writes one readable by
its owner only; ``--key-file`` (or ``DMPC_RUN_KEY``) gives it to a zone, the plant or the coordinator;
a key file with other content is refused in one line naming it; a process without a key says at start,
in one line, that it obeys commands from any sender on its bus, and one with a key does not."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import uuid

import pytest

from dmpc.bus import free_local_endpoint
from dmpc.run_control import RUN_KEY_ENV, RunKeyError, read_key_file
from processes import Processes

UNKEYED = "has no run key (--key-file FILE, or DMPC_RUN_KEY): it obeys commands from any sender on its bus"


def dmpc(*args: str, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if k != RUN_KEY_ENV} | (env or {})
    return subprocess.run([sys.executable, "-m", "dmpc.cli", *args], capture_output=True, text=True, env=environment, timeout=timeout)


def test_dmpc_key_writes_a_key_its_owner_alone_reads_and_never_overwrites_one(tmp_path):
    path = tmp_path / "run.key"
    made = dmpc("key", "--out", str(path))
    assert made.returncode == 0, made.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = read_key_file(path)
    assert len(bytes.fromhex(key)) == 32
    again = dmpc("key", "--out", str(path))
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and str(path) in again.stderr and "exists" in again.stderr, again.stderr
    assert read_key_file(path) == key, "the key in use is kept"
    other = tmp_path / "other.key"
    assert dmpc("key", "--out", str(other)).returncode == 0 and read_key_file(other) != key, "a new key each time"


BAD_KEYS = {"empty": "", "text": "not a key\n", "short": "ab" * 31 + "\n", "long": "ab" * 33 + "\n", "not-hex": "zz" * 32 + "\n", "latin1": "\xe9" * 64}


@pytest.mark.parametrize("content", BAD_KEYS.values(), ids=BAD_KEYS.keys())
def test_a_key_file_with_other_content_is_refused(tmp_path, content):
    path = tmp_path / "bad.key"
    path.write_bytes(content.encode("latin-1"))
    with pytest.raises(RunKeyError, match=str(path)):
        read_key_file(path)


@pytest.mark.parametrize("role", ["zone", "plant", "coordinator"])
def test_every_process_refuses_a_bad_key_file_or_run_key_in_one_line_naming_it(tmp_path, role):
    bad = tmp_path / "bad.key"
    bad.write_text("0123\n")
    extra = ["--zone", "room1"] if role == "zone" else ["--out", str(tmp_path / "run")] if role == "coordinator" else []
    for given, env, named in (
        (["--key-file", str(bad)], None, f"key file {bad}"),
        (["--key-file", str(tmp_path / "missing.key")], None, f"key file {tmp_path / 'missing.key'}"),
        ([], {RUN_KEY_ENV: "0123"}, RUN_KEY_ENV),
    ):
        refused = dmpc(role, "six_rooms", *extra, *given, env=env)
        assert refused.returncode == 2, (role, given, refused.stderr[-2000:])
        lines = refused.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("dmpc: error: ") and named in lines[0], (role, given, refused.stderr[-2000:])
    assert not (tmp_path / "run").exists(), "refused before anything started"


@pytest.mark.multiprocess
def test_a_process_without_a_run_key_says_once_that_it_obeys_anyone_and_one_with_a_key_does_not(tmp_path):
    key = tmp_path / "run.key"
    assert dmpc("key", "--out", str(key)).returncode == 0
    run_id = f"keys{uuid.uuid4().hex[:8]}"
    alone = ["--run-id", run_id, "--startup-timeout", "1", "--days", "0.01"]  # no plant comes: it ends after a second
    for given, warned in (([], True), (["--key-file", str(key)], False)):
        ended = dmpc("coordinator", "six_rooms", "--listen", free_local_endpoint(), *alone, "--out", str(tmp_path / f"run{len(given)}"), *given)
        assert ended.returncode == 1 and "no plant appeared" in ended.stderr, ended.stderr[-2000:]
        assert ended.stderr.count(UNKEYED) == (1 if warned else 0), (given, ended.stderr[-2000:])
        assert ("coordinator " + UNKEYED in ended.stderr) == warned
    procs = Processes(tmp_path / "logs")
    try:  # the plant and a zone host wait for a run that never comes: each says it once, then is stopped
        procs.start("plant", ["plant", "six_rooms", "--listen", free_local_endpoint(), "--run-id", run_id, "--days", "0.01"], env={RUN_KEY_ENV: ""})
        zones = ["--zone", "room1", "--zone", "room2"]
        procs.start("zone", ["zone", "six_rooms", *zones, "--listen", free_local_endpoint(), "--run-id", run_id], env={RUN_KEY_ENV: ""})
        procs.wait_for_output("plant", "plant " + UNKEYED, 120)
        procs.wait_for_output("zone", "zone room1, room2 " + UNKEYED, 120)
    finally:
        procs.kill_all()
    assert procs.log("plant").count(UNKEYED) == 1 and procs.log("zone").count(UNKEYED) == 1


def test_a_process_takes_its_key_file_before_the_run_directorys_before_the_environment(tmp_path, monkeypatch):
    import argparse

    from dmpc.cli import _run_key
    from dmpc.run_control import RUN_KEY_FILE, write_key_file

    given, left = tmp_path / "given.key", tmp_path / "run" / RUN_KEY_FILE
    (tmp_path / "run").mkdir()
    keys = [write_key_file(path) for path in (given, left)]
    monkeypatch.setenv(RUN_KEY_ENV, "ab" * 32)
    assert _run_key(argparse.Namespace(key_file=str(given)), str(tmp_path / "run")) == keys[0]
    assert os.environ[RUN_KEY_ENV] == keys[0], "handed on to the process and its children"
    monkeypatch.setenv(RUN_KEY_ENV, "ab" * 32)
    assert _run_key(argparse.Namespace(key_file=None), str(tmp_path / "run")) == keys[1], "--join and --resume take dmpc run's run.key"
    monkeypatch.setenv(RUN_KEY_ENV, "AB" * 32)
    assert _run_key(argparse.Namespace(key_file=None), str(tmp_path)) == "ab" * 32, "no run.key there: DMPC_RUN_KEY"
    monkeypatch.delenv(RUN_KEY_ENV)
    assert _run_key(argparse.Namespace(key_file=None), None) is None
