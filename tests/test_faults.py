"""Faults beyond a zone dying, with real processes on a real router: the coordinator killed
(SIGKILL) and resumed with ``--resume``, the plant killed and restarted. No step is lost or applied
twice, and the record shows what happened."""

from __future__ import annotations

import signal
import time
import uuid
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from dmpc.bus import free_local_endpoint
from dmpc.records.record import read_record
from dmpc.records.check import check_record
from dmpc.records.inspection import inspect_record
from dmpc.records.reconstruct import applied_alone, reconstruct_events
from dmpc.scenarios import load_scenario
from fault_table import detected_after, record_fault, seconds_after, steps_lost
from processes import Processes, processes_mentioning, read_events, wait_for_steps

pytestmark = pytest.mark.multiprocess

STEPS = 10
AGENTS = ["room1", "room2", "room3"]
HORIZON_STEPS = 24
"""The reference building with a 6 h horizon: what these tests check (deadlines, restarts, counts)
does not depend on the horizon, and each step solves about three times faster than with 24 h."""


def scenario_file(tmp_path: Path, coordinator_loss: str = "fallback", agents: list[str] = AGENTS) -> Path:
    from dmpc.scenarios import SCENARIO_DIR

    path = tmp_path / "faults.toml"
    path.write_text(
        f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nmpc_rooms = {agents!r}\nhorizon_steps = {HORIZON_STEPS}\n'
        f'[faults]\ncoordinator_loss = "{coordinator_loss}"\nplant_autonomous_after_s = 2.0\ncoordinator_wait_s = 120.0\n'.replace("'", '"')
    )
    return path


class Run:
    """A router, the plant, the agents and the coordinator, each its own process, on loopback."""

    def __init__(
        self, tmp_path: Path, scenario: Path, steps: int = STEPS, coordinator_args: tuple[str, ...] = (), zone_programs: dict[str, list[str]] | None = None
    ):
        self.endpoint = free_local_endpoint()
        self.run_id = f"flt{uuid.uuid4().hex[:10]}"
        self.out = tmp_path / "run"
        self.scenario = scenario
        self.client = ["--mode", "client", "--connect", self.endpoint]
        self.days = str(steps * 900 / 86400)
        self.procs = Processes(tmp_path / "logs")
        self.router = self.procs.start("router", ["router", "--listen", self.endpoint])
        self.coordinator = self.procs.start(
            "coordinator",
            ["coordinator", str(scenario), *self.client, "--run-id", self.run_id, "--days", self.days, "--out", str(self.out), "--no-plots", *coordinator_args],
        )
        self.plant = self.start_plant("plant")
        self.agents = load_scenario(scenario).agent_rooms
        programs = zone_programs or {}
        self.zones = [
            self.procs.start(z, ["zone", str(scenario), "--zone", z, *self.client, "--run-id", self.run_id], program=programs.get(z)) for z in self.agents
        ]

    def start_plant(self, name: str):
        return self.procs.start(name, ["plant", str(self.scenario), *self.client, "--run-id", self.run_id, "--days", self.days])

    def finish(self, coordinator) -> None:
        coordinator.wait(timeout=400)
        assert coordinator.returncode == 0, self.procs.log([n for n, p in self.procs.started.items() if p is coordinator][0])[-3000:]
        for p in [*self.zones, self.plant]:
            p.wait(timeout=60)
            assert p.returncode == 0, f"{p.args[1:3]} ended with {p.returncode}"
        self.router.send_signal(signal.SIGINT)
        self.router.wait(timeout=30)


def steps_by_kind(record) -> dict[str, Counter]:
    counts: dict[str, Counter] = {}
    for m in record.messages():
        if m.kind in ("plant_measurement", "plant_trigger"):
            counts.setdefault(m.kind, Counter())[m.step] += 1
    return counts


def assert_every_step_once(run: Run, resent_trigger: int | None = None) -> tuple[pd.DataFrame, dict]:
    """The run directory and the record agree: every step 0..STEPS-1 measured exactly once, and
    triggered once (``resent_trigger``: the step whose trigger went again to a restarted plant, or
    None)."""
    import json

    kpis = json.loads((run.out / "kpis.json").read_text())
    assert kpis["steps"] == STEPS
    ts = pd.read_csv(run.out / "timeseries.csv")
    assert list(ts["step"]) == list(range(STEPS)), "no step lost, none doubled"
    record = read_record(run.out)
    counts = steps_by_kind(record)
    assert counts["plant_measurement"] == Counter(range(STEPS)), "the plant applied every step exactly once"
    assert counts["plant_trigger"] == Counter({s: 1 + (s == resent_trigger) for s in counts["plant_trigger"]})
    inspection = inspect_record(record)
    assert np.isclose(inspection.kpis["energy_kJ"], kpis["energy_kJ"], rtol=1e-9)
    assert np.isclose(inspection.kpis["discomfort_Kh"], kpis["discomfort_Kh"], rtol=1e-9, atol=1e-12)
    return ts, kpis


@pytest.mark.fault
def test_a_killed_coordinator_resumes_from_its_record_and_the_plant_carries_on_meanwhile(tmp_path):
    run = Run(tmp_path, scenario_file(tmp_path))
    try:
        wait_for_steps(run.out, 3, 240)
        killed_at = time.time()
        run.coordinator.send_signal(signal.SIGKILL)
        run.coordinator.wait(timeout=30)
        # the plant notices, waits plant_autonomous_after_s, and applies steps on its own
        run.procs.wait_for_output("plant", "applied by the plant alone", 60)
        resumed = run.procs.start("resumed", ["coordinator", "--resume", str(run.out), "--no-plots", *run.client])
        run.finish(resumed)
    finally:
        run.procs.kill_all()
    ts, kpis = assert_every_step_once(run)
    events = read_events(run.out / "events.jsonl")
    resumed_at = next(e for e in events if e["event"] == "coordinator_resumed")
    alone = [e["step"] for e in events if e["event"] == "plant_alone"]
    assert resumed_at["steps_applied_by_plant_alone"] == len(alone) >= 1
    assert alone == list(range(alone[0], resumed_at["step"])), "the plant's own steps come right before the resume"
    for step in alone:
        assert ts.loc[step, [f"{r}.fallback" for r in AGENTS]].all(), "with coordinator_loss = fallback every room falls back"
    after = ts[ts["step"] >= resumed_at["step"]]
    assert len(after) >= 1 and not after[[f"{r}.fallback" for r in AGENTS]].any().any(), "the zones were re-admitted"
    rejoined = {e["zone"] for e in events if e["event"] == "zone_rejoined" and e["step"] == resumed_at["step"]}
    assert rejoined == set(AGENTS)
    assert kpis["consensus_mae"] < 0.005
    markers = [f for f in read_record(run.out).frames if "resumed" in f]
    assert [f["resumed"] for f in markers] == [resumed_at["step"]]
    from_record = reconstruct_events(read_record(run.out))  # what dmpc inspect shows
    assert [e["step"] for e in from_record if e["event"] == "plant_alone"] == alone
    assert [e["step"] for e in from_record if e["event"] == "coordinator_resumed"] == [resumed_at["step"]]
    checked = check_record(read_record(run.out), steps=alone[0] + 1)  # dmpc replay --check reads a resumed record too
    assert alone[0] in checked.recorded_fallback_steps
    assert processes_mentioning(run.run_id) == []
    record = read_record(run.out)
    alone_measured = [m.sent_at for m in record.messages() if m.kind == "plant_measurement" and applied_alone(m)]
    record_fault(
        "coordinator SIGKILLed, resumed with --resume",
        seconds_after(killed_at, alone_measured),  # the plant noticed: its first step on its own
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, ts["step"]),
        f"{len(alone)} step(s) applied by the plant alone, recorded as such; resumed at step {resumed_at['step']}, "
        f"{resumed_at['time'] - killed_at:.1f} s after the kill",
    )


@pytest.mark.fault
def test_a_killed_plant_restarts_from_its_last_published_state(tmp_path):
    run = Run(tmp_path, scenario_file(tmp_path))
    try:
        wait_for_steps(run.out, 3, 240)
        killed_at = time.time()
        run.plant.send_signal(signal.SIGKILL)
        run.plant.wait(timeout=30)
        run.plant = run.start_plant("plant-restarted")
        run.finish(run.coordinator)
    finally:
        run.procs.kill_all()
    record = read_record(run.out)
    measurements = [m for m in record.messages() if m.kind == "plant_measurement"]
    incarnations = list(dict.fromkeys(m.incarnation for m in measurements))
    assert len(incarnations) == 2, "two plants measured"
    first_of_new = min(m.step for m in measurements if m.incarnation == incarnations[1])
    last_of_old = max(m.step for m in measurements if m.incarnation == incarnations[0])
    assert first_of_new == last_of_old + 1, "the new plant continued right after the old one's last step"
    events = read_events(run.out / "events.jsonl")
    assert any(e["event"] == "plant_left" for e in events)
    rejoined = next(e for e in events if e["event"] == "plant_rejoined")
    # The coordinator sends the trigger under way again when a new plant arrives while it waits for
    # that step's measurement; a plant back before the trigger went out gets it once. Both times come
    # from the coordinator's clock, and both happen on its main thread, so the order is exact.
    first_trigger = min(m.sent_at for m in record.messages() if m.kind == "plant_trigger" and m.step == first_of_new)
    ts, kpis = assert_every_step_once(run, resent_trigger=first_of_new if first_trigger < rejoined["time"] else None)
    # the new plant's first step, simulated here from the old one's last measured state, is what it measured
    from dmpc.plant.process import Plant

    by_step = {m.step: m for m in measurements}
    trigger = [m for m in record.messages() if m.kind == "plant_trigger" and m.step == first_of_new][-1]
    plant = Plant(record.scenario(), STEPS)
    plant.resume_from(by_step[last_of_old])
    rooms, _ = plant.simulate(trigger)
    for rid, room in rooms.items():
        assert np.allclose(room.state_K, by_step[first_of_new].rooms[rid].state_K, rtol=0, atol=1e-9), rid
    assert not ts[[f"{r}.fallback" for r in AGENTS]].any().any()
    assert processes_mentioning(run.run_id) == []
    record_fault(
        "plant SIGKILLed, restarted",
        detected_after(events, killed_at, ["plant_left"]),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, ts["step"]),
        f"the new plant continued at step {first_of_new}, back {rejoined['time'] - killed_at:.1f} s after the kill",
    )


# -- fuzz ----------------------------------------------------------------------------------------
FUZZ_SECONDS = 12.0
FUZZ_STEPS = 400  # 6 h horizon steps: the run must outlast the fuzzing (and absorb the strangers' messages) on a quiet machine


def sample_payloads() -> dict[str, bytes]:
    """A valid encoded message of every kind, to be mutated."""
    from dmpc.messages import encode
    from test_messages import sample_messages

    return {m.kind: encode(m) for m in sample_messages()}


@st.composite
def payloads(draw, valid: dict[str, bytes]) -> bytes:
    """Random bytes, random msgpack, and valid messages of every kind cut, spliced or bit-flipped."""
    choice = draw(st.integers(0, 3))
    if choice == 0:
        return draw(st.binary(max_size=400))
    if choice == 1:
        leaves = st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(max_size=20) | st.binary(max_size=20)
        tree = st.recursive(leaves, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=5), max_leaves=20)
        return msgpack.packb(draw(tree), use_bin_type=True)
    base = bytearray(valid[draw(st.sampled_from(sorted(valid)))])
    if choice == 2:
        for _ in range(draw(st.integers(1, 8))):
            position = draw(st.integers(0, len(base) - 1))
            base[position] ^= 1 << draw(st.integers(0, 7))
        return bytes(base)
    cut = draw(st.integers(0, len(base)))
    return bytes(base[:cut]) + draw(st.binary(max_size=40))


@pytest.mark.long  # a minute or more: .ci/run's long stage
@pytest.mark.fault
def test_thousands_of_bad_payloads_on_every_subscriber_are_counted_and_the_run_goes_on(tmp_path):
    """Every key some process of the run subscribes to gets random and mutated payloads (each one
    a payload its receiver must reject) for FUZZ_SECONDS, plus registrations and queries with bad
    payloads, and well-formed local CCA copies and room2 trajectories from an incarnation nobody
    registered or saw alive. No process
    dies, the run completes, and every process's count equals what reached it."""
    import json
    import time

    import zenoh

    from dmpc.bus import zenoh_config
    from dmpc.messages import BusKeys, MessageRejected, ZoneCca, ZoneTemperature, decode, encode, new_incarnation

    agents = ["room1", "room2", "room3", "room4", "room5", "room6"]
    run = Run(tmp_path, scenario_file(tmp_path, agents=agents), steps=FUZZ_STEPS)
    scenario = load_scenario(run.scenario)
    keys = BusKeys(f"dmpc/{scenario.name}/{run.run_id}")
    # key -> (kind, receivers)
    targets = {
        keys.step_start(): ("step_start", ["plant", *agents]),
        keys.coordinator_iteration(): ("coordinator_iteration", agents),
        keys.run_control(): ("run_control", ["coordinator", "plant", *agents]),  # the coordinator counts a command not its own
        keys.plant_trigger(): ("plant_trigger", ["plant"]),
        keys.plant_measurement(): ("plant_measurement", ["coordinator"]),
        keys.plant_signals(): ("plant_signals", ["coordinator", *agents]),  # the coordinator reads them too (building strategies over the bus)
    }
    for z in agents:
        targets[keys.plant_forecast(z)] = ("plant_forecast", [z])
        targets[keys.zone_temperature(z)] = ("zone_temperature", ["coordinator", *scenario.neighbours_of(z)])
        targets[keys.zone_cca(z)] = ("zone_cca", ["coordinator"])
        targets[keys.zone_plan(z)] = ("zone_plan", ["coordinator"])
    queries = {
        keys.coordinator_register(): ("register_request", "coordinator"),
        keys.coordinator_plant_state(): ("plant_state_request", "coordinator"),
        keys.plant_history(): ("plant_history_request", "plant"),
        keys.plant_signals_history(): ("plant_history_request", "plant"),
    }
    expected: Counter = Counter()
    sent = Counter()
    valid = sample_payloads()
    try:
        wait_for_steps(run.out, 2, 240)
        fuzz_started = time.time()
        with zenoh.open(zenoh_config("client", connect=[run.endpoint])) as session:
            publishers = {key: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK) for key in targets}
            fuzz_until = time.monotonic() + FUZZ_SECONDS

            @settings(max_examples=250, deadline=None, database=None, suppress_health_check=list(HealthCheck))
            @given(key=st.sampled_from(sorted(targets) + sorted(queries)), payload=payloads(valid))
            def throw(key, payload):
                if time.monotonic() > fuzz_until:
                    return
                kind = (targets.get(key) or queries[key])[0]
                try:
                    decode(payload, expected_kind=kind)
                    assume(False)  # a valid message: not what this test throws
                except MessageRejected:
                    pass
                if key in queries:
                    list(session.get(key, payload=payload, timeout=5.0))
                    expected[queries[key][1]] += 1
                else:
                    publishers[key].put(payload)
                    expected.update(targets[key][1])
                    sent["published"] += 1
                sent["payloads"] += 1

            while time.monotonic() < fuzz_until:  # hypothesis has no time budget: batches until the time is up
                throw()
            # well-formed, but from no registered incarnation: the coordinator counts unknown_sender
            stranger = new_incarnation()
            for i in range(200):
                publishers[keys.zone_cca("room1")].put(
                    encode(
                        ZoneCca(
                            sender="room1",
                            incarnation=stranger,
                            step=i,
                            iteration=1,
                            zone_id="room1",
                            circuit_id=scenario.cca_circuits[0].id,
                            mass_flow_kg_s=np.zeros(scenario.horizon_steps),
                            objective=0.0,
                            solve_time_s=0.1,
                            solver_status="Solve_Succeeded",
                            solver_success=True,
                            solver_iterations=1,
                        )
                    )
                )
            expected["coordinator"] += 200
            # a well-formed trajectory as room2 from a stranger: the coordinator and room2's neighbours refuse it
            for i in range(100):
                publishers[keys.zone_temperature("room2")].put(
                    encode(
                        ZoneTemperature(
                            sender="room2",
                            incarnation=stranger,
                            step=i,
                            iteration=1,
                            zone_id="room2",
                            initial_K=293.0,
                            trajectory_K=np.full((scenario.horizon_steps, scenario.collocation_points), 293.0),
                        )
                    )
                )
            expected.update({z: 100 for z in ["coordinator", *scenario.neighbours_of("room2")]})
            for p in publishers.values():
                p.undeclare()
        assert run.coordinator.poll() is None, "the run ended before the fuzzing did: raise FUZZ_STEPS"
        # messages still queued when the run ends are never absorbed, so never counted: the run has steps to go
        assert read_record(run.out).complete_steps < FUZZ_STEPS - 20, "the run nearly ended before the fuzzing did: raise FUZZ_STEPS"
        # a floor that says the fuzzing happened at all: how many hypothesis makes in the time varies with the
        # machine's load (about 180 to 1,600 seen); what the test checks is that every one of them is counted
        assert sent["payloads"] >= 150, f"only {sent['payloads']} payloads in {FUZZ_SECONDS} s"
        run.finish(run.coordinator)
    finally:
        run.procs.kill_all()
    kpis = json.loads((run.out / "kpis.json").read_text())
    assert kpis["steps"] == FUZZ_STEPS and kpis["solver_failures"] == 0
    assert sum(kpis["messages_rejected"].values()) == expected["coordinator"], kpis["messages_rejected"]
    assert kpis["messages_rejected"]["unknown_sender"] >= 300
    for name in ["plant", *agents]:
        lines = [line for line in run.procs.log(name).splitlines() if f"{name} rejected payloads: " in line]
        assert lines, f"{name} did not report its rejections"
        counts = json.loads(lines[-1].split("rejected payloads: ", 1)[1])
        assert sum(counts.values()) == expected[name], (name, counts, expected[name])
    record = read_record(run.out)
    recorded = inspect_record(record)
    assert sum(recorded.rejected_by_reason.values()) == sent["published"] + 300, "the record holds every bad payload published, and the stranger's"
    assert recorded.rejected_by_reason["unknown_sender"] == 300, "the stranger's well-formed messages recorded as nobody's"
    assert processes_mentioning(run.run_id) == []
    record_fault(
        "bad payloads (fuzzed) and a stranger's well-formed messages on every key",
        detected_after(read_events(run.out / "events.jsonl"), fuzz_started, ["message_rejected"]),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, pd.read_csv(run.out / "timeseries.csv")["step"]),
        f"{sent['payloads']} bad payloads in {FUZZ_SECONDS:.0f} s and 300 from a stranger, every one counted",
    )
    print(
        f"fuzz: {sent['payloads']} bad payloads in {FUZZ_SECONDS:.0f} s ({sent['published']} published, the rest as queries) "
        f"and 300 well-formed from a stranger; rejections counted: coordinator {expected['coordinator']}, plant {expected['plant']}, "
        + ", ".join(f"{z} {expected[z]}" for z in agents)
    )


# -- a slow zone ---------------------------------------------------------------------------------
SLOW_ZONE = r"""
import sys, time
from dmpc.agents.zone import ZoneController
solve = ZoneController.solve
def slow_solve(self, *args, **kwargs):
    outcome = solve(self, *args, **kwargs)
    time.sleep(float(sys.argv[1]))  # a real zone agent on an overloaded machine
    return outcome
ZoneController.solve = slow_solve
from dmpc.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.long  # a minute or more: .ci/run's long stage
@pytest.mark.fault
def test_a_slowed_zone_is_left_out_after_the_iteration_deadline_and_its_late_answers_are_not_used(tmp_path):
    """A real zone agent whose every solve takes 4 s longer than the iteration deadline: the
    coordinator's iteration does not wait for it, the zone is recorded as timed out in every step,
    its late answers reach the bus but never the consensus, and its room runs the fallback controller."""
    import sys

    deadline_s, steps = 6.0, 2  # each step waits out the deadline: two show "every step" and a late answer (6 s: five cold 6 h solves fit many times)
    agents = ["room1", "room2", "room3", "room4", "room5", "room6"]
    script = tmp_path / "slow_zone.py"
    script.write_text(SLOW_ZONE)
    run = Run(
        tmp_path,
        scenario_file(tmp_path, agents=agents),
        steps=steps,
        coordinator_args=("--iteration-timeout", str(deadline_s)),
        zone_programs={"room6": [sys.executable, str(script), str(deadline_s + 4)]},
    )
    try:
        run.finish(run.coordinator)
    finally:
        run.procs.kill_all()
    events = read_events(run.out / "events.jsonl")
    timed_out = sorted(e["step"] for e in events if e["event"] == "zone_timed_out" and e["zone"] == "room6")
    assert timed_out == list(range(steps)), "timed out in every step"
    assert all(e["iteration"] == 1 for e in events if e["event"] == "zone_timed_out")
    iterations = pd.read_csv(run.out / "iterations.csv")
    assert "room6" not in set(iterations["zone"]), "no late answer was used"
    ts = pd.read_csv(run.out / "timeseries.csv")
    assert len(ts) == steps and ts["room6.fallback"].all()
    assert not ts[[f"room{i}.fallback" for i in range(1, 6)]].any().any()
    # it did answer, late: after the coordinator had closed that iteration without it
    closed, late = {}, []
    for position, recorded in enumerate(read_record(run.out).recorded_messages):
        m = recorded.message
        if m is not None and m.kind == "coordinator_iteration" and m.iteration == 1:
            closed[m.step] = position
            assert "room6" in m.missing_zones
        if m is not None and m.kind == "zone_cca" and m.zone_id == "room6":
            late.append((m.step, position))
    assert late, "the slowed zone answered"
    assert all(step in closed and position > closed[step] for step, position in late)
    assert processes_mentioning(run.run_id) == []
    record = read_record(run.out)
    first_step_at = min(m.sent_at for m in record.messages() if m.kind == "step_start" and m.step == 0)  # the slow zone's first request
    record_fault(
        f"zone slowed past the iteration deadline ({deadline_s:.0f} s)",
        detected_after(events, first_step_at, ["zone_timed_out"], lambda e: e["zone"] == "room6"),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, ts["step"]),
        f"room6 timed out in each of {steps} steps, under fallback",
    )


def killed_and_resumed(tmp_path: Path, strategy: str, steps: int, horizon_steps: int, kill_after: int):
    """A building strategy's run over the bus (a router, the coordinator, the plant) whose coordinator is
    SIGKILLed once the record holds ``kill_after`` steps (the plant held meanwhile, so that it applies
    nothing alone and the kill lands mid-run) and resumed with ``--resume``: (run directory, its
    timeseries, the scenario, the step the run resumed at)."""
    from dmpc.records.record import RecordError
    from dmpc.scenarios import SCENARIO_DIR

    path = tmp_path / f"{strategy}.toml"
    path.write_text(
        f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nhorizon_steps = {horizon_steps}\n'
        "[faults]\nplant_autonomous_after_s = 600.0\ncoordinator_wait_s = 600.0\n"
    )
    endpoint, run_id, out = free_local_endpoint(), f"rs{uuid.uuid4().hex[:10]}", tmp_path / "run"
    client, days = ["--mode", "client", "--connect", endpoint], str(steps * 900 / 86400)
    procs = Processes(tmp_path / "logs")
    try:
        router = procs.start("router", ["router", "--listen", endpoint])
        coordinator = procs.start(
            "coordinator", ["coordinator", str(path), *client, "--run-id", run_id, "--days", days, "--out", str(out), "--strategy", strategy, "--no-plots"]
        )
        plant = procs.start("plant", ["plant", str(path), *client, "--run-id", run_id, "--days", days])
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            try:
                if read_record(out).complete_steps >= kill_after:
                    break
            except RecordError:  # not written yet
                pass
            time.sleep(0.02)  # the test watches a file another process writes
        plant.send_signal(signal.SIGSTOP)  # the coordinator waits for the plant: it dies mid-run
        killed_at = time.time()
        coordinator.send_signal(signal.SIGKILL)
        coordinator.wait(timeout=30)
        plant.send_signal(signal.SIGCONT)
        killed_at_step = read_record(out).complete_steps
        assert kill_after <= killed_at_step < steps
        resumed = procs.start("resumed", ["coordinator", "--resume", str(out), "--no-plots", *client])
        resumed.wait(timeout=400)
        assert resumed.returncode == 0, procs.log("resumed")[-3000:]
        plant.wait(timeout=60)
        assert plant.returncode == 0, procs.log("plant")[-3000:]
        router.send_signal(signal.SIGINT)
        router.wait(timeout=30)
    finally:
        procs.kill_all()
    events = read_events(out / "events.jsonl")
    resumed_at = next(e for e in events if e["event"] == "coordinator_resumed")["step"]
    assert killed_at_step <= resumed_at < steps and not [e for e in events if e["event"] == "plant_alone"]
    ts = pd.read_csv(out / "timeseries.csv")
    assert list(ts["step"]) == list(range(steps))
    assert processes_mentioning(run_id) == []
    resumed_event = next(e for e in events if e["event"] == "coordinator_resumed")
    record_fault(
        f"{strategy} coordinator SIGKILLed, resumed with --resume",
        None,  # the plant was held meanwhile (SIGSTOP): nobody is there to notice; the operator resumes
        "recovered",
        steps_lost(steps, read_record(out).measured_steps, ts["step"]),
        f"resumed at step {resumed_at}, {resumed_event['time'] - killed_at:.1f} s after the kill, its controller's state rebuilt from the record",
    )
    return out, ts, load_scenario(path), resumed_at


@pytest.mark.fault
def test_a_resumed_rule_based_coordinator_continues_its_controllers_state(tmp_path):
    """The rule-based baseline over the bus, its coordinator SIGKILLed mid-run and resumed with
    ``--resume``: the controller's PI integrals, filtered outdoor temperature and blinds are rebuilt
    from the record, so the run is step for step the in-process one; a controller started fresh at
    the resumed step would have decided otherwise."""
    from dmpc.coordinator.closed_loop import RuleBasedStrategy, run_closed_loop
    from dmpc.model.physics import INPUT_NAMES, BuildingPhysics
    from dmpc.plant.disturbances import disturbances_for

    steps = 192
    out, ts, scenario, resumed_at = killed_and_resumed(tmp_path, "rule-based", steps, HORIZON_STEPS, kill_after=5)
    in_process = run_closed_loop(scenario, "rule-based", steps=steps).timeseries
    columns = [f"{r}.{c}" for r in scenario.room_ids for c in ("air_temperature_K", "convector_mass_flow_kg_s", "cca_mass_flow_kg_s", "blind_position")]
    pd.testing.assert_frame_equal(ts[columns], in_process[columns], check_exact=False, rtol=1e-9, atol=1e-9)
    # a controller started fresh at the resumed step, from the same measured air (the scenario's sensors have no noise), decides otherwise
    assert scenario.measurement.noise_std_K == 0.0
    physics = BuildingPhysics(scenario)
    fresh = RuleBasedStrategy(physics)
    fresh.measured_air.update({r: float(ts.at[resumed_at - 1, f"{r}.air_temperature_K"]) for r in scenario.room_ids})
    fresh_inputs = fresh.decide(resumed_at, None, disturbances_for(scenario, steps + scenario.horizon_steps)).inputs
    applied = np.array([[ts.at[resumed_at, f"{r}.{name}"] for name in INPUT_NAMES] for r in scenario.room_ids])
    assert np.abs(fresh_inputs - applied).max() > 1e-4


@pytest.mark.fault
def test_a_resumed_centralized_coordinator_continues_from_its_estimate(tmp_path):
    """Centralized MPC over the bus, its coordinator SIGKILLed mid-run and resumed: its building-wide
    estimator is rebuilt from the recorded signals, so the resumed steps start from the estimate the
    uninterrupted run had; only the NLP's warm start is lost, so the run is the in-process one within
    the solver's tolerance."""
    from dmpc.coordinator.closed_loop import run_closed_loop

    steps = 8
    out, ts, scenario, resumed_at = killed_and_resumed(tmp_path, "centralized", steps, 8, kill_after=2)
    in_process = run_closed_loop(scenario, "centralized", steps=steps).timeseries
    assert (ts[[f"{r}.fallback" for r in scenario.room_ids]] == 0).all().all()
    for column in [f"{r}.{c}" for r in scenario.room_ids for c in ("air_temperature_K", "predicted_air_temperature_K")]:
        np.testing.assert_allclose(ts[column], in_process[column], atol=1e-3, err_msg=column)
    # the first resumed step planned from the estimate: a filter started afresh from the scenario's initial state plans otherwise
    from dmpc.coordinator.closed_loop import CentralizedStrategy
    from dmpc.model.physics import BuildingPhysics
    from dmpc.plant.disturbances import disturbances_for

    fresh = CentralizedStrategy(BuildingPhysics(scenario)).decide(resumed_at, None, disturbances_for(scenario, steps + scenario.horizon_steps))
    planned = {r: ts.at[resumed_at, f"{r}.predicted_air_temperature_K"] for r in scenario.room_ids}
    assert max(abs(fresh.predicted_air_K[r] - planned[r]) for r in scenario.room_ids) > 0.01
