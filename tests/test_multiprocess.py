"""Real distributed runs: one process per zone, a plant and a coordinator, over real Zenoh sessions
on a private loopback endpoint, with real IPOPT solves."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from processes import processes_mentioning, six_rooms_6h, wait_for_event, wait_for_steps
from contracts import ARCHITECTURE_KPI_KEYS
from fault_table import detected_after, record_fault, steps_lost

pytestmark = pytest.mark.multiprocess

ARCHITECTURE_KPIS = set(ARCHITECTURE_KPI_KEYS)


def dmpc(*args: str) -> subprocess.Popen:
    # A shell's background job starts with SIGINT ignored; give the child the default, as a terminal would.
    return subprocess.Popen(
        [sys.executable, "-m", "dmpc.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def test_distributed_run_over_zenoh_reaches_consensus_and_writes_the_run_directory(tmp_path):
    out = tmp_path / "run"
    proc = dmpc("run", str(six_rooms_6h(tmp_path)), "--days", str(4 * 900 / 86400), "--out", str(out))
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    kpis = json.loads((out / "kpis.json").read_text())
    assert ARCHITECTURE_KPIS <= set(kpis)
    assert kpis["steps"] == 4 and kpis["zones"] == 6 and kpis["processes"] == "multiprocess"
    assert kpis["consensus_mae"] < 0.005
    assert kpis["solver_failures"] == 0
    ts = pd.read_csv(out / "timeseries.csv")
    assert len(ts) == 4
    assert (ts[[f"room{i}.fallback" for i in range(1, 7)]] == 0).all().all(), "every room was controlled by its agent"
    iterations = pd.read_csv(out / "iterations.csv")
    assert set(iterations.zone) == {f"room{i}" for i in range(1, 7)}
    assert (iterations.groupby("step").iteration.max() <= 7).all()
    assert (out / "plots" / "overview.png").stat().st_size > 0
    assert "results:" in stdout
    assert processes_mentioning(str(out)) == [], "no process of the run outlives it"


@pytest.mark.fault
def test_a_zone_killed_mid_run_is_dropped_and_the_run_completes(tmp_path):
    out = tmp_path / "run"
    proc = dmpc("run", str(six_rooms_6h(tmp_path)), "--days", str(12 * 900 / 86400), "--out", str(out), "--no-plots")
    try:
        wait_for_event(out / "events.jsonl", lambda e: e["event"] == "zone_registered" and e["zone"] == "room2", 120)
        victims = [pid for pid in processes_mentioning(str(out)) if "--zone room2" in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()]
        assert len(victims) == 1
        wait_for_steps(out, 2, 120)  # it took part in the first steps before it dies
        killed_at = time.time()
        os.kill(victims[0], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr[-3000:]
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines() if line.strip()]
    assert any(e["event"] == "zone_left" and e["zone"] == "room2" for e in events)
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == 12
    assert kpis["fallback_steps_by_zone"]["room2"] >= 1, "room2 ran the fallback controller once its agent was gone"
    assert all(kpis["fallback_steps_by_zone"][f"room{i}"] == 0 for i in (1, 3, 4, 5, 6))
    assert processes_mentioning(str(out)) == []
    from dmpc.records.record import read_record

    record = read_record(out)
    record_fault(
        "zone SIGKILLed mid-run (dmpc run)",
        detected_after(events, killed_at, ["zone_left"], lambda e: e["zone"] == "room2"),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, pd.read_csv(out / "timeseries.csv")["step"]),
        f"room2 under fallback for {kpis['fallback_steps_by_zone']['room2']} of {record.planned_steps} steps",
    )


def test_ctrl_c_stops_every_process_and_leaves_a_readable_run_directory(tmp_path):
    out = tmp_path / "run"
    proc = dmpc("run", str(six_rooms_6h(tmp_path)), "--days", "1", "--out", str(out), "--no-plots")
    try:
        wait_for_event(out / "events.jsonl", lambda e: e["event"] == "zone_registered", 120)
        time.sleep(6)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr[-3000:]
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["strategy"] == "distributed"
    for line in (out / "events.jsonl").read_text().splitlines():
        json.loads(line)
    assert processes_mentioning(str(out)) == []


def test_a_zone_for_an_unknown_room_is_a_user_error(tmp_path):
    proc = dmpc("zone", "--zone", "attic", "--connect", "tcp/127.0.0.1:9")
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "unknown zone 'attic'" in stderr and "Traceback" not in stderr


def test_zones_join_leave_and_rejoin_at_runtime(tmp_path):
    """Plug-n-play: five of six agents start; the sixth joins later; one is killed and restarted."""
    from dmpc.scenarios import SCENARIO_DIR

    scenario = tmp_path / "five_of_six.toml"
    # a 6 h horizon: the joins do not depend on it, and each step solves about three times faster;
    # a joined zone that misses the Ctrl-C run's shutdown message stops 15 s after the coordinator went
    scenario.write_text(
        f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nmpc_rooms = ["room1", "room2", "room3", "room4", "room5"]\nhorizon_steps = 24\n'
        "[faults]\ncoordinator_wait_s = 15.0\n"
    )
    out = tmp_path / "run"
    # planned far longer than the joins take on any machine; stopped with Ctrl-C a few steps after the rejoin
    planned_steps = 2000
    proc = dmpc("run", str(scenario), "--days", str(planned_steps * 900 / 86400), "--out", str(out), "--no-plots")
    events_path = out / "events.jsonl"
    joiners = []
    try:
        wait_for_event(events_path, lambda e: e["event"] == "fallback" and e["zone"] == "room6" and e["step"] >= 2, 180)
        joiners.append(dmpc("zone", "--join", str(out), "--zone", "room6"))
        joined = wait_for_event(events_path, lambda e: e["event"] == "zone_joined" and e["zone"] == "room6", 120)
        time.sleep(4)
        victim = [pid for pid in processes_mentioning(str(out)) if "--zone room3" in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()]
        assert len(victim) == 1
        os.kill(victim[0], signal.SIGKILL)
        left = wait_for_event(events_path, lambda e: e["event"] == "zone_left" and e["zone"] == "room3", 30)
        wait_for_event(events_path, lambda e: e["event"] == "fallback" and e["zone"] == "room3", 60)
        joiners.append(dmpc("zone", "--join", str(out), "--zone", "room3"))
        rejoined = wait_for_event(events_path, lambda e: e["event"] == "zone_rejoined" and e["zone"] == "room3", 120)
        wait_for_steps(out, rejoined["step"] + 3, 120)  # room3's agent plans again
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        for p in [proc, *joiners]:
            if p.poll() is None:
                p.kill()
    assert proc.returncode == 130, stderr[-3000:]
    for p in joiners:
        p.wait(timeout=60)
        assert p.returncode == 0, "a joined zone ends with the run"
    ts = pd.read_csv(out / "timeseries.csv")
    assert rejoined["step"] + 3 <= len(ts) < planned_steps
    room6 = ts["room6.fallback"].to_numpy()
    assert room6[: joined["step"]].all() and not room6[joined["step"] :].any(), "room6 under fallback exactly until it was admitted"
    room3 = ts["room3.fallback"].to_numpy()
    assert not room3[: left["step"]].any(), "room3 had its agent before the kill"
    assert room3[left["step"] : rejoined["step"]].any(), "room3 fell back while its agent was gone"
    assert not room3[rejoined["step"] :].any(), "room3 back under MPC after the rejoin"
    assert (ts[[f"room{i}.fallback" for i in (1, 2, 4, 5)]] == 0).all().all()
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["fallback_steps_by_zone"]["room6"] == joined["step"]
    assert processes_mentioning(str(out)) == []


def test_a_decentralized_run_goes_over_the_bus_and_replays_exactly(tmp_path):
    """Decentralized MPC on the distributed path: one agent process per zone, one solve each per
    step (no Nash exchange, no ADMM iterations), the run directory labelled decentralized, and its
    record re-run in one process by the in-process decentralized strategy step for step."""
    out = tmp_path / "run"
    proc = dmpc("run", str(six_rooms_6h(tmp_path)), "--strategy", "decentralized", "--days", str(3 * 900 / 86400), "--out", str(out), "--no-plots")
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["strategy"] == "decentralized" and kpis["processes"] == "multiprocess"
    assert kpis["steps"] == 3 and kpis["solver_failures"] == 0
    iterations = pd.read_csv(out / "iterations.csv")
    assert set(iterations.zone) == {f"room{i}" for i in range(1, 7)}
    assert (iterations.iteration == 1).all(), "one solve per zone and step"
    assert json.loads((out / "bus.json").read_text())["strategy"] == "decentralized"  # what --join gives a zone added by hand
    checked = subprocess.run([sys.executable, "-m", "dmpc.cli", "replay", str(out), "--check"], capture_output=True, text=True, timeout=600)
    assert checked.returncode == 0, checked.stdout + checked.stderr[-3000:]
    assert "every step matches the record within 0.0001" in checked.stdout
    assert processes_mentioning(str(out)) == []


def test_distributed_mpc_over_the_bus_on_a_building_without_cca_is_the_in_process_run(tmp_path):
    """No CCA circuit: each zone sends its solve in a ZoneCca without a circuit (accepted, not rejected),
    the coordinator runs no consensus and stops on the Nash residual; the run is the in-process one."""
    from dmpc.coordinator.closed_loop import run_closed_loop
    from dmpc.records.record import read_record
    from dmpc.scenarios.schema import load_scenario, scenario_from_dict

    data = load_scenario("six_rooms").model_dump(mode="json")
    rooms = ("room1", "room2", "room3")
    data.update(name="three_rooms_no_cca", horizon_steps=8, cca_circuits=[])
    data["rooms"] = [r for r in data["rooms"] if r["id"] in rooms]
    data["couplings"] = [c for c in data["couplings"] if set(c["rooms"]) <= set(rooms)]
    scenario_file = tmp_path / "no_cca.json"
    scenario_file.write_text(json.dumps(data))
    out, steps = tmp_path / "run", 3
    proc = dmpc("run", str(scenario_file), "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots")
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps and kpis["solver_failures"] == 0 and kpis["messages_rejected"] == {}, kpis["messages_rejected"]
    ts = pd.read_csv(out / "timeseries.csv")
    assert (ts[[f"{r}.fallback" for r in rooms]] == 0).all().all()
    record = read_record(out / "record.msgpack")
    copies = [m for m in record.messages() if m.kind == "zone_cca"]
    assert copies and all(m.circuit_id is None for m in copies)
    from dmpc.records.resolve import resolve_zone

    again = resolve_zone(record, "room2", 1, 1)  # replay --zone: a room in no circuit has no global CCA and no dual to look up
    assert again.success and "global CCA: none (the room is in no CCA circuit)" in again.inputs_from
    builtin = run_closed_loop(scenario_from_dict(data), "distributed", steps=steps).timeseries
    assert ts["iterations"].tolist() == builtin["iterations"].tolist() and ts["iterations"].iloc[0] >= 2, "a Nash exchange, then its equilibrium"
    for room in rooms:
        for column in ("air_temperature_K", "convector_mass_flow_kg_s", "cca_mass_flow_kg_s"):
            pd.testing.assert_series_equal(ts[f"{room}.{column}"], builtin[f"{room}.{column}"], check_exact=False, rtol=1e-9, atol=1e-9)
    assert processes_mentioning(str(out)) == []


@pytest.mark.parametrize("strategy", ["rule-based", "centralized"])
def test_a_building_strategy_over_the_bus_is_its_in_process_run(tmp_path, strategy):
    """`dmpc run --strategy rule-based|centralized --bus`: a plant process and the coordinator, which
    decides for every room from the plant's signals (no zone process); step for step the in-process run."""
    from dmpc.coordinator.closed_loop import run_closed_loop
    from dmpc.scenarios.schema import load_scenario, scenario_from_dict

    data = load_scenario("six_rooms").model_dump(mode="json")
    data.update(name="six_rooms_short", horizon_steps=8)
    scenario_file = tmp_path / "short.json"
    scenario_file.write_text(json.dumps(data))
    out, steps = tmp_path / "run", 3
    proc = dmpc("run", str(scenario_file), "--strategy", strategy, "--bus", "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots")
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["plant.log"]
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["strategy"] == strategy and kpis["processes"] == "multiprocess" and kpis["steps"] == steps and kpis["solver_failures"] == 0
    ts = pd.read_csv(out / "timeseries.csv")
    builtin = run_closed_loop(scenario_from_dict(data), strategy, steps=steps).timeseries
    rooms = [r["id"] for r in data["rooms"]]
    assert (ts[[f"{r}.fallback" for r in rooms]] == 0).all().all()
    for room in rooms:
        for column in ("air_temperature_K", "convector_mass_flow_kg_s", "cca_mass_flow_kg_s", "blind_position"):
            pd.testing.assert_series_equal(ts[f"{room}.{column}"], builtin[f"{room}.{column}"], check_exact=False, rtol=1e-9, atol=1e-9)
    assert processes_mentioning(str(out)) == []
    assert_building_steps_announced(out, strategy, rooms, steps, ts)


def assert_building_steps_announced(out, strategy: str, rooms: list[str], steps: int, ts: pd.DataFrame) -> None:
    """A building strategy's record: a StepStart per step, signed with the run key, every room a
    participant; the plant obeyed each (a forecast for every room and step, sent only on a StepStart
    it follows); the dashboard's page of the record has every room under control and its comfort band;
    ``dmpc inspect``'s rebuilt rows are timeseries.csv's."""
    from dmpc.dashboard.sources import open_finished
    from dmpc.records.inspection import inspect_record
    from dmpc.records.reconstruct import RunIndex
    from dmpc.records.record import read_record

    record = read_record(out)
    starts = [m for m in record.messages() if m.kind == "step_start"]
    assert [m.step for m in starts] == list(range(steps))
    assert all(m.strategy == strategy and m.participants == rooms and len(m.tag) == 64 for m in starts)
    index = RunIndex.of(record)
    assert set(index.forecasts) == {(step, room) for step in range(steps) for room in rooms}
    view = open_finished(out)
    assert {room: state.status for room, state in view.zones.items()} == dict.fromkeys(rooms, "mpc")
    assert sorted(view.steps) == list(range(steps))
    for step, summary in view.steps.items():
        assert summary.lower_K == [pytest.approx(ts.at[step, f"{r}.comfort_lower_K"], abs=1e-4) for r in rooms]
    rebuilt = inspect_record(record).timeseries
    for column in [f"{r}.{c}" for r in rooms for c in ("air_temperature_K", "convector_mass_flow_kg_s", "predicted_air_temperature_K", "fallback")]:
        pd.testing.assert_series_equal(rebuilt[column], ts[column], check_exact=False, rtol=1e-9, atol=1e-9, check_dtype=False)
