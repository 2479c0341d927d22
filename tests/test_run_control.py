"""Commands obeyed only from the run's coordinator (issue 26): a RunControl in the coordinator's
name from anyone else is refused, counted and logged, and the run goes on; and what a stranger's
rejected payloads cost the record is bounded."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time

import pytest
import zenoh

from dmpc.bus import zenoh_config
from dmpc.messages import BusKeys, RejectionCounter, RunControl, encode, new_incarnation
from dmpc.records.record import read_record
from dmpc.run_control import ControlGate, new_run_key, signed
from dmpc.scenarios import SCENARIO_DIR
from processes import processes_mentioning, read_events, wait_for_steps

PREFIX = "dmpc/six_rooms/0123abcd"


def shutdown(incarnation: str, sender: str = "coordinator") -> RunControl:
    return RunControl(sender=sender, incarnation=incarnation, step=3, iteration=0, command="shutdown", reason="run complete")


def test_a_command_is_obeyed_from_the_followed_coordinator_only_and_with_the_runs_key_when_there_is_one():
    ours, stranger = new_incarnation(), new_incarnation()
    counter = RejectionCounter()
    plain = ControlGate("room1", PREFIX, counter, logging.getLogger("test"))
    assert plain.obeys("k", shutdown(ours), {ours})
    assert not plain.obeys("k", shutdown(stranger), {ours})
    assert not plain.obeys("k", shutdown(stranger), set()), "none followed yet: nobody's command"
    key = new_run_key()
    keyed = ControlGate("room1", PREFIX, counter, logging.getLogger("test"), key)
    assert keyed.obeys("k", signed(key, PREFIX, shutdown(ours)), {ours})
    assert not keyed.obeys("k", shutdown(ours), {ours}), "our coordinator's incarnation, read off the bus, without the key"
    assert not keyed.obeys("k", signed(new_run_key(), PREFIX, shutdown(ours)), {ours}), "another run's key"
    changed = signed(key, PREFIX, shutdown(ours)).model_copy(update={"reason": "stop now"})
    assert not keyed.obeys("k", changed, {ours}), "the tag covers what the command says"
    assert counter.counts() == {"unknown_sender": 5}
    assert plain.refused == 2 and keyed.refused == 3


@pytest.mark.multiprocess
@pytest.mark.fault
def test_a_forged_shutdown_in_a_plain_run_is_refused_counted_and_the_run_completes(tmp_path):
    scenario = tmp_path / "short.toml"
    scenario.write_text(f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nhorizon_steps = 24\n')
    out, steps = tmp_path / "run", 96  # a step takes a fraction of a second: the run must outlast the forgeries
    with open(tmp_path / "run.log", "wb") as log:
        run = subprocess.Popen(
            [sys.executable, "-m", "dmpc.cli", "run", str(scenario), "--days", repr(steps * 900 / 86400), "--out", str(out), "--no-plots"],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    try:
        wait_for_steps(out, 2, 300)
        bus = json.loads((out / "bus.json").read_text())
        keys = BusKeys(f"dmpc/six_rooms/{bus['run_id']}")
        coordinator = next(m.incarnation for m in read_record(out).messages() if m.kind == "step_start")
        with zenoh.open(zenoh_config("peer", connect=[bus["endpoint"]], multicast=False)) as session:
            time.sleep(1.0)  # the link up and the run's subscribers matched
            session.put(keys.run_control(), encode(shutdown(new_incarnation())))  # as the stranger did
            session.put(keys.run_control(), encode(shutdown(coordinator)))  # the coordinator's incarnation, read off the bus, without the run's key
            time.sleep(1.0)
            assert run.poll() is None and read_record(out).complete_steps < steps - 10, "the run ended before the forgeries reached it: raise steps"
        run.wait(timeout=600)
    finally:
        if run.poll() is None:
            run.kill()
    text = (tmp_path / "run.log").read_text()
    assert run.returncode == 0, text[-3000:]
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps, "the zones and the plant went on to the end"
    assert kpis["messages_rejected"] == {"unknown_sender": 2}, kpis["messages_rejected"]
    assert any(e["event"] == "message_rejected" and e["reason"] == "unknown_sender" for e in read_events(out / "events.jsonl"))
    for name in ["plant", *(f"zone-room{i}" for i in range(1, 7))]:
        logs = list((out / "logs").glob(f"{name}*.log"))
        assert logs, f"no log of {name} in {sorted(p.name for p in (out / 'logs').iterdir())}"
        lines = logs[0].read_text()
        assert lines.count("a shutdown from coordinator/") == 1, ("logged once", name, lines[-2000:])
        counts = json.loads([line for line in lines.splitlines() if "rejected payloads: " in line][-1].split("rejected payloads: ", 1)[1])
        assert counts == {"unknown_sender": 2}, (name, counts)
    assert processes_mentioning(str(out)) == []
    import pandas as pd
    from fault_table import detected_after, record_fault, steps_lost

    record = read_record(out)
    commands = [r for r in record.recorded_messages if r.key == keys.run_control()]  # the forged ones first, the run's own shutdown last
    forged_at = min(r.message.sent_at if r.message is not None else r.t for r in commands)  # the forger's clock when it built the command
    record_fault(
        "a forged RunControl shutdown in a plain dmpc run",
        detected_after(read_events(out / "events.jsonl"), forged_at, ["message_rejected"], lambda e: e.get("reason") == "unknown_sender"),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, pd.read_csv(out / "timeseries.csv")["step"]),
        "both forgeries refused and counted by every process",
    )
