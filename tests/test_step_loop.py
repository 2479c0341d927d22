"""The one step loop (coordinator/loop.py) that the in-process run and the bus coordinator share:
what it records, the events it writes, and what a step's computation time covers on each side."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dmpc.coordinator import loop
from dmpc.coordinator.engine import IN_PROCESS_ITERATION_COLUMNS, StepEvent, StepReport
from dmpc.model.physics import HEAT_CATEGORIES, INPUT_NAMES, BuildingPhysics
from dmpc.output.rundir import EventLog
from dmpc.plant.disturbances import disturbances_for
from dmpc.plant.simulator import StepOutcome


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class FakeSide:
    """Decides in 1 s (by the fake clock), the plant answers in 10 s; room2 fails at step 1."""

    def __init__(self, physics: BuildingPhysics, log: loop.RunLog, clock: Clock, plant_in_computation: bool):
        self.physics, self.log, self.clock, self.plant_in_computation = physics, log, clock, plant_in_computation
        self.done: list[int] = []

    def applied_alone(self, step: int):
        return None

    def decide(self, step: int) -> StepReport:
        self.clock.now += 1.0
        n = len(self.physics.room_ids)
        report = StepReport(inputs=np.full((n, len(INPUT_NAMES)), 0.01 * step))
        if step == 1:
            report.fallback = {"room2"}
            report.events = [StepEvent("solver_failure", "room2", 1, "Restoration_Failed")]
            report.iteration_rows = [{"step": step, "iteration": 1, "zone": "room2", "success": False}]
            for event in report.events:
                self.log.step_event(step, event)
        return report

    def apply(self, step: int, report: StepReport) -> StepOutcome:
        self.clock.now += 10.0
        n = len(self.physics.room_ids)
        state = self.physics.initial_state(self.physics.building_nodes)
        return StepOutcome(state=state, heat_J=np.ones((n, len(HEAT_CATEGORIES))), discomfort_Kh=np.zeros(n), stored_J=0.0)

    def step_done(self, step: int, report: StepReport) -> None:
        self.done.append(step)


@pytest.mark.parametrize("plant_in_computation, per_step_s", [(False, 1.0), (True, 11.0)])
def test_the_loop_records_every_step_emits_the_fallbacks_and_times_what_its_side_says(scenario, monkeypatch, tmp_path, plant_in_computation, per_step_s):
    physics = BuildingPhysics(scenario)
    clock = Clock()
    monkeypatch.setattr(loop, "perf_counter", clock)
    events = EventLog(tmp_path / "events.jsonl")
    log = loop.RunLog(scenario, physics, disturbances_for(scenario, 3 + scenario.horizon_steps), events, IN_PROCESS_ITERATION_COLUMNS)
    side = FakeSide(physics, log, clock, plant_in_computation)
    progress = []
    loop.run_steps(side, log, 0, 3, lambda step, steps, report: progress.append((step, steps)))
    events.close()

    assert side.done == [0, 1, 2] and progress == [(0, 3), (1, 3), (2, 3)]
    ts = log.timeseries(physics.initial_state(physics.building_nodes))
    assert ts["step"].tolist() == [0, 1, 2]
    assert ts["room2.fallback"].tolist() == [0, 1, 0] and ts["room1.fallback"].tolist() == [0, 0, 0]
    assert ts["computation_s"].tolist() == [per_step_s] * 3 and log.computation_s == 3 * per_step_s
    assert len(log.iterations()) == 1 and list(log.iterations().columns) == IN_PROCESS_ITERATION_COLUMNS
    written = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [(e["step"], e["event"], e["zone"]) for e in written] == [(1, "solver_failure", "room2"), (1, "fallback", "room2")]
    assert written[0]["iteration"] == 1 and written[0]["status"] == "Restoration_Failed"
    assert [(e["event"], e["zone"]) for e in events.records] == [(e["event"], e["zone"]) for e in written]


def test_a_run_log_without_a_file_keeps_its_events(scenario):
    events = EventLog()
    events.emit("zone_joined", 0, zone="room1", pid=7)
    events.close()
    assert events.path is None and [(e["event"], e["zone"], e["pid"]) for e in events.records] == [("zone_joined", "room1", 7)]
