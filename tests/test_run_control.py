"""Commands obeyed only from the run's coordinator (issue 26): a RunControl in the coordinator's
name from anyone else is refused, counted and logged, and the run goes on; and what a stranger's
rejected payloads cost the record is bounded."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from dmpc.bus import zenoh_config
from dmpc.messages import BusKeys, CoordinatorIteration, PlantTrigger, RejectionCounter, RunControl, StepStart, decode, encode, new_incarnation
from dmpc.records.record import REJECTED_KEEP_BYTES, read_record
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


def start_run(tmp_path, steps: int) -> tuple[subprocess.Popen, object]:
    """A plain ``dmpc run`` of a 24-step-horizon six_rooms for ``steps`` steps, its output in run.log."""
    scenario = tmp_path / "short.toml"
    scenario.write_text(f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nhorizon_steps = 24\n')
    out = tmp_path / "run"
    with open(tmp_path / "run.log", "wb") as log:
        run = subprocess.Popen(
            [sys.executable, "-m", "dmpc.cli", "run", str(scenario), "--days", repr(steps * 900 / 86400), "--out", str(out), "--no-plots"],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    return run, out


def stranger_session(out):
    """The run's keys and a session of a stranger on its bus, once the run has two steps."""
    wait_for_steps(out, 2, 300)
    bus = json.loads((out / "bus.json").read_text())
    keys = BusKeys(f"dmpc/six_rooms/{bus['run_id']}")
    return keys, zenoh.open(zenoh_config("peer", connect=[bus["endpoint"]], multicast=False))


def logged_counts(out, name: str) -> tuple[str, dict]:
    """A child's log and the rejection counts it reported at its end."""
    logs = list((out / "logs").glob(f"{name}*.log"))
    assert logs, f"no log of {name} in {sorted(p.name for p in (out / 'logs').iterdir())}"
    lines = logs[0].read_text()
    return lines, json.loads([line for line in lines.splitlines() if "rejected payloads: " in line][-1].split("rejected payloads: ", 1)[1])


@pytest.mark.multiprocess
@pytest.mark.fault
def test_a_forged_shutdown_in_a_plain_run_is_refused_counted_and_the_run_completes(tmp_path):
    steps = 96  # a step takes a fraction of a second: the run must outlast the forgeries
    run, out = start_run(tmp_path, steps)
    try:
        keys, stranger = stranger_session(out)
        coordinator = next(m.incarnation for m in read_record(out).messages() if m.kind == "step_start")
        with stranger as session:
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
        lines, counts = logged_counts(out, name)
        assert lines.count("a shutdown from coordinator/") == 1, ("logged once", name, lines[-2000:])
        assert counts == {"unknown_sender": 2}, (name, counts)
    assert processes_mentioning(str(out)) == []
    import pandas as pd
    from fault_table import detected_after, record_fault, steps_lost

    record = read_record(out)
    commands = [r for r in record.recorded_messages if r.key == keys.run_control()]  # the forged ones first, the run's own shutdown last
    forged_at = min(r.message.sent_at if r.message is not None else r.t for r in commands)  # the forger's clock, or the record's for a capped forgery
    record_fault(
        "a forged RunControl shutdown in a plain dmpc run",
        detected_after(read_events(out / "events.jsonl"), forged_at, ["message_rejected"], lambda e: e.get("reason") == "unknown_sender"),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, pd.read_csv(out / "timeseries.csv")["step"]),
        "both forgeries refused and counted by every process; timed from when the record took the first",
    )


@pytest.mark.multiprocess
@pytest.mark.long  # a minute or more: .ci/run's long stage
def test_forged_steps_triggers_and_iterations_from_a_stranger_are_refused_counted_and_the_runs_steps_are_the_coordinators(tmp_path):
    steps = 96
    run, out = start_run(tmp_path, steps)
    try:
        keys, stranger = stranger_session(out)
        coordinator = next(m.incarnation for m in read_record(out).messages() if m.kind == "step_start")
        rooms = [f"room{i}" for i in range(1, 7)]
        with stranger as session:
            time.sleep(1.0)  # the link up and the run's subscribers matched
            at = read_record(out).complete_steps  # the plant is at this step or a little further
            # a step far ahead: taken, it would make every zone leave its step for one whose forecast never comes
            for incarnation in (new_incarnation(), coordinator):
                start = step_start(incarnation, at + 6).model_copy(update={"participants": rooms, "global_cca_kg_s": {}, "duals": {}})
                session.put(keys.step_start(), encode(start))
            # the step under way declared converged: taken, the zones would send their plans before the coordinator asked
            converged = CoordinatorIteration(
                sender="coordinator",
                incarnation=coordinator,
                step=at,
                iteration=1,
                global_cca_kg_s={},
                duals={},
                primal_residual_kg_s=0.0,
                dual_residual_kg_s=0.0,
                nash_residual_K=0.0,
                status="converged",
                next_iteration=1,
            )
            session.put(keys.coordinator_iteration(), encode(converged))
            # the steps the plant is at: taken, it would apply the stranger's inputs and refuse the coordinator's trigger
            session.put(keys.plant_trigger(), encode(trigger(new_incarnation(), at)))
            for step in (at, at + 1, at + 2):
                session.put(keys.plant_trigger(), encode(trigger(coordinator, step)))
            time.sleep(1.0)
            assert run.poll() is None and read_record(out).complete_steps < steps - 10, "the run ended before the forgeries reached it: raise steps"
        run.wait(timeout=600)
    finally:
        if run.poll() is None:
            run.kill()
    text = (tmp_path / "run.log").read_text()
    assert run.returncode == 0, text[-3000:]
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps
    assert not any(kpis["fallback_steps_by_zone"].values()), ("no room left to its fallback controller", kpis["fallback_steps_by_zone"])
    events = read_events(out / "events.jsonl")
    assert not [e for e in events if e["event"] in ("zone_timed_out", "zone_left")], "no zone lost a step"
    lines, counts = logged_counts(out, "plant")
    assert counts == {"unknown_sender": 6}, ("two step starts and four triggers refused", counts)
    assert lines.count("a plant_trigger of step") == 1 and lines.count("a step_start of step") == 1, ("each kind logged once", lines[-2000:])
    for room in rooms:
        lines, counts = logged_counts(out, f"zone-{room}")
        assert counts == {"unknown_sender": 3}, ("two step starts and an iteration refused", room, counts)
        assert lines.count(f"a step_start of step {at + 6} from coordinator/") == 1, (room, lines[-2000:])
        assert lines.count(f"a coordinator_iteration of step {at} from coordinator/{coordinator} without this run's key") == 1, (room, lines[-2000:])
    record = read_record(out)
    forged = [f for f in record.frames if f.get("reason") == "unknown_sender"]
    assert len(forged) == 7 and all(len(f["payload"]) <= REJECTED_KEEP_BYTES for f in forged), "the forgeries recorded capped, as nobody's"
    assert {f["incarnation"] for f in forged} >= {coordinator}
    triggers = [m for m in record.messages() if m.kind == "plant_trigger"]
    assert sorted(m.step for m in triggers) == list(range(steps)), "the record holds the run's triggers only"
    assert {m.incarnation for m in triggers} == {coordinator}
    measured = {m.step: m for m in record.messages() if m.kind == "plant_measurement"}
    for t in triggers:  # what the plant applied is what the coordinator asked
        for room, inputs in t.zone_inputs.items():
            applied = measured[t.step].rooms[room].applied_inputs
            assert all(abs(applied[name] - value) < 1e-6 for name, value in inputs.items()), (t.step, room)
    assert processes_mentioning(str(out)) == []


def step_start(incarnation: str, step: int = 4) -> StepStart:
    return StepStart(
        sender="coordinator",
        incarnation=incarnation,
        step=step,
        iteration=0,
        simulated_time_s=step * 900.0,
        iteration_budget=10,
        deadline_s=60.0,
        participants=["room1", "room2"],
        global_cca_kg_s={"c1": np.linspace(0.0, 0.1, 24)},
        duals={"room1": np.zeros(24), "room2": np.ones(24)},
    )


def trigger(incarnation: str, step: int = 4) -> PlantTrigger:
    inputs = {"room1": {"convector_mass_flow_kg_s": 0.05}}
    return PlantTrigger(sender="coordinator", incarnation=incarnation, step=step, iteration=0, zone_inputs=inputs, cca_mass_flow_kg_s={"c1": 0.1})


def test_every_coordinator_only_message_is_obeyed_with_the_runs_tag_over_all_it_says_and_refusals_are_logged_once_per_kind(caplog):
    ours, stranger, key = new_incarnation(), new_incarnation(), new_run_key()
    counter = RejectionCounter(logging.getLogger("test.counter"))
    gate = ControlGate("plant", PREFIX, counter, logging.getLogger("test.gate"), key)
    for message in (step_start(ours), trigger(ours)):
        sent = decode(encode(signed(key, PREFIX, message)))  # the tag survives the wire: the receiver re-encodes what it got
        assert sent.tag and gate.obeys("k", sent, {ours})
        assert not gate.obeys("k", message, {ours}), "no tag"
        assert not gate.obeys("k", sent, {stranger}), "not the coordinator followed"
        assert not gate.obeys("k", signed(key, "dmpc/six_rooms/another", message), {ours}), "another run's prefix"
    moved = signed(key, PREFIX, step_start(ours)).model_copy(update={"step": 40})
    assert not gate.obeys("k", moved, {ours}), "the tag covers the step"
    inputs = signed(key, PREFIX, trigger(ours))
    forged = inputs.model_copy(update={"zone_inputs": {"room1": {"convector_mass_flow_kg_s": 0.5}}})
    assert not gate.obeys("k", forged, {ours}), "the tag covers the inputs"
    assert gate.refused == 8 and dict(gate.refused_by_kind) == {"step_start": 4, "plant_trigger": 4}
    assert counter.counts() == {"unknown_sender": 8}
    lines = [r.getMessage() for r in caplog.records if r.name.startswith("test.")]
    assert sum("a step_start of step 4 from coordinator/" in line for line in lines) == 1, lines
    assert sum("a plant_trigger of step 4 from coordinator/" in line for line in lines) == 1, lines
    assert len(lines) == 2, "further refusals are only counted"
