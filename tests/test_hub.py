"""``dmpc run`` of a building with more zones than HUB_ABOVE_ZONES: the launcher's session is the
run's router and every child its client (a star of links, not a mesh of peers)."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from dmpc.launcher import HUB_ABOVE_ZONES, run_distributed
from dmpc.scenarios.generate import generate_office
from dmpc.scenarios.schema import load_scenario

pytestmark = pytest.mark.multiprocess


def test_a_building_above_the_threshold_runs_through_the_launchers_router(tmp_path):
    rooms = HUB_ABOVE_ZONES + 1
    path = tmp_path / "office.toml"
    path.write_text(generate_office(1, rooms).replace("\nhorizon_steps = 96", "\nhorizon_steps = 8", 1))
    scenario = load_scenario(path)
    assert len(scenario.agent_rooms) == rooms
    steps = 2
    kpis = run_distributed(scenario, steps, tmp_path / "run", plots=False)
    assert kpis["steps"] == steps and kpis["zones"] == rooms
    assert sum(kpis["fallback_steps_by_zone"].values()) == 0 and kpis["solver_failures"] == 0
    assert kpis["consensus_mae"] < 1e-3
    logs = tmp_path / "run" / "logs"
    assert len(list(logs.glob("zone-*.log"))) == rooms
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert {e["zone"] for e in events if e["event"] == "zone_registered"} == set(scenario.agent_rooms)
    iterations = pd.read_csv(tmp_path / "run" / "iterations.csv")
    assert set(iterations.zone) == set(scenario.agent_rooms), "every zone's answers reached the coordinator through the hub"
    assert json.loads((tmp_path / "run" / "bus.json").read_text())["topology"] == "hub"
