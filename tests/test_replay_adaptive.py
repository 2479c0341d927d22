"""``replay --zone`` on a run whose coordinator adapted rho: the zone's subproblem is solved again with
the penalty the coordinator sent for that iteration (recorded in StepStart / CoordinatorIteration),
not the scenario's, and its result is the recorded one."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from dmpc.records.record import read_record
from dmpc.records.resolve import resolve_zone
from dmpc.scenarios.schema import load_scenario
from processes import processes_mentioning

pytestmark = pytest.mark.multiprocess


def test_a_zone_resolved_from_a_record_uses_the_rho_the_coordinator_sent(tmp_path):
    data = load_scenario("six_rooms").model_dump(mode="json")
    data.update(name="six_rooms_adaptive", horizon_steps=24, start="1999-01-04T00:00:00")
    data["weather"]["file"] = str(load_scenario("six_rooms").resolve_weather_file())
    data["costs"]["convector_weight"] = 10.0 * data["costs"]["convector_weight"]  # every room wants its CCA: the pump binds
    data["cca_circuits"][0]["pump_mass_flow_max_kg_s"] = 0.36
    data["admm"].update(adaptive_rho=True, primal_threshold=1e-5, dual_threshold=1e-5)
    path, out = tmp_path / "adaptive.json", tmp_path / "run"
    path.write_text(json.dumps(data))
    done = subprocess.run(
        [sys.executable, "-m", "dmpc.cli", "run", str(path), "--days", str(2 * 900 / 86400), "--out", str(out), "--no-plots"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    record = read_record(out / "record.msgpack")
    updates = [m for m in record.messages() if m.kind == "coordinator_iteration" and m.rho and m.rho["floor"] != data["admm"]["rho"]]
    assert updates, "the coordinator never changed rho: the case does not test what it should"
    first = min(updates, key=lambda m: (m.step, m.iteration))
    again = resolve_zone(record, "room3", first.step, first.iteration + 1)
    assert any(line.startswith(f"rho: {first.rho['floor']:g}") for line in again.inputs_from), again.inputs_from
    assert again.success and again.cca_max_abs_diff_kg_s < 1e-4 and again.temperature_max_abs_diff_K < 1e-3
    assert processes_mentioning(str(out)) == []
