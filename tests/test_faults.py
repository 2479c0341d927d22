"""Faults beyond a zone dying, with real processes on a real router: the coordinator killed
(SIGKILL) and resumed with ``--resume``, the plant killed and restarted. No step is lost or applied
twice, and the record shows what happened."""

from __future__ import annotations

import signal
import uuid
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dmpc.bus import free_local_endpoint
from dmpc.coordinator.record import read_record
from dmpc.coordinator.replay import inspect_record
from processes import Processes, processes_mentioning, read_events, wait_for_steps

pytestmark = pytest.mark.multiprocess

STEPS = 10
AGENTS = ["room1", "room2", "room3"]


def scenario_file(tmp_path: Path, coordinator_loss: str = "fallback") -> Path:
    from dmpc.scenarios import SCENARIO_DIR

    path = tmp_path / "faults.toml"
    path.write_text(f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nmpc_rooms = {AGENTS!r}\n'
                    f'[faults]\ncoordinator_loss = "{coordinator_loss}"\nplant_autonomous_after_s = 2.0\ncoordinator_wait_s = 120.0\n'
                    .replace("'", '"'))
    return path


class Run:
    """A router, the plant, the agents and the coordinator, each its own process, on loopback."""

    def __init__(self, tmp_path: Path, scenario: Path):
        self.endpoint = free_local_endpoint()
        self.run_id = f"flt{uuid.uuid4().hex[:10]}"
        self.out = tmp_path / "run"
        self.scenario = scenario
        self.client = ["--mode", "client", "--connect", self.endpoint]
        self.days = str(STEPS * 900 / 86400)
        self.procs = Processes(tmp_path / "logs")
        self.router = self.procs.start("router", ["router", "--listen", self.endpoint])
        self.coordinator = self.procs.start("coordinator", ["coordinator", str(scenario), *self.client, "--run-id", self.run_id,
                                                            "--days", self.days, "--out", str(self.out)])
        self.plant = self.start_plant("plant")
        self.zones = [self.procs.start(z, ["zone", str(scenario), "--zone", z, *self.client, "--run-id", self.run_id]) for z in AGENTS]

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
    triggered once (``resent_trigger``: the step whose trigger went again to a restarted plant)."""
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


def test_a_killed_coordinator_resumes_from_its_record_and_the_plant_carries_on_meanwhile(tmp_path):
    run = Run(tmp_path, scenario_file(tmp_path))
    try:
        wait_for_steps(run.out, 3, 240)
        run.coordinator.send_signal(signal.SIGKILL)
        run.coordinator.wait(timeout=30)
        # the plant notices, waits plant_autonomous_after_s, and applies steps on its own
        run.procs.wait_for_output("plant", "applied by the plant alone", 60)
        resumed = run.procs.start("resumed", ["coordinator", "--resume", str(run.out), *run.client])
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
    assert processes_mentioning(run.run_id) == []


def test_a_killed_plant_restarts_from_its_last_published_state(tmp_path):
    run = Run(tmp_path, scenario_file(tmp_path))
    try:
        wait_for_steps(run.out, 3, 240)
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
    ts, kpis = assert_every_step_once(run, resent_trigger=first_of_new)
    events = read_events(run.out / "events.jsonl")
    assert any(e["event"] == "plant_left" for e in events) and any(e["event"] == "plant_rejoined" for e in events)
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
