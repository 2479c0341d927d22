"""A building without concrete core activation (no CCA circuit), and one where only some rooms are in
a circuit: valid scenarios that every strategy runs; a room in no circuit has no CCA input or heat."""

from __future__ import annotations

import numpy as np
import pytest

from dmpc.cli import main
from dmpc.coordinator.closed_loop import run_closed_loop
from dmpc.coordinator.engine import StepEngine, ZoneAnswer, ZonePlanned
from dmpc.model.physics import INPUT_NAMES
from dmpc.output.kpis import compute_kpis
from dmpc.scenarios.schema import load_scenario, scenario_from_dict
from dmpc.coordinator.strategies import STRATEGIES


def without_cca(rooms_in_circuit: tuple[str, ...] = ()) -> dict:
    """six_rooms with a short horizon, its rooms starting 2 K below the comfort band (every controller heats),
    and its one circuit cut down to ``rooms_in_circuit`` (none: no circuit at all)."""
    data = load_scenario("six_rooms").model_dump(mode="json")
    data["name"] = "six_rooms_no_cca"
    data["horizon_steps"] = 8
    for room in data["rooms"]:
        room["initial_temperature_K"] = data["comfort"]["unoccupied_lower_K"] - 2.0
    data["cca_circuits"] = [{**data["cca_circuits"][0], "rooms": list(rooms_in_circuit)}] if rooms_in_circuit else []
    return data


def test_a_building_without_a_cca_circuit_is_a_valid_scenario_dmpc_check_accepts(tmp_path, capsys):
    import json

    path = tmp_path / "no_cca.json"
    path.write_text(json.dumps(without_cca()))
    assert main(["check", str(path)]) == 0
    assert "0 CCA circuit(s)" in capsys.readouterr().out
    assert scenario_from_dict(without_cca()).circuit_of("room1") is None


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_every_strategy_runs_a_building_without_cca_and_heats_it_with_its_convectors(strategy):
    scenario = scenario_from_dict(without_cca())
    run = run_closed_loop(scenario, strategy, steps=3)
    ts = run.timeseries
    rooms = scenario.room_ids
    assert (ts[[f"{r}.cca_mass_flow_kg_s" for r in rooms]] == 0.0).all().all()
    assert (ts[[f"{r}.heat_cca_W" for r in rooms]] == 0.0).all().all()
    assert (ts[[f"{r}.fallback" for r in rooms]] == 0).all().all(), "every room under its controller, none fallen back"
    assert not [c for c in ts.columns if c.endswith("cca_global_mass_flow_kg_s")], "no circuit, no global flow column"
    kpis = compute_kpis(ts, run.iterations, scenario, strategy, run.computation_s)
    assert kpis["solver_failures"] == 0 and kpis["energy_kJ_by_source"]["cca"] == 0.0 and kpis["consensus_mae"] is None
    convector_kJ = sum(ts[f"{r}.heat_convector_W"].clip(lower=0).sum() for r in rooms) * scenario.sampling_s / 1000.0
    assert kpis["energy_kJ_by_source"]["convector"] == pytest.approx(convector_kJ) and convector_kJ > 0, "the convectors heat the building"


def test_only_the_rooms_of_a_circuit_get_its_flow():
    """Three rooms in the circuit, three in none: the baseline's heating curve runs the circuit, the others get no CCA."""
    scenario = scenario_from_dict(without_cca(("room1", "room2", "room3")))
    ts = run_closed_loop(scenario, "rule-based", steps=3).timeseries
    circuit = scenario.cca_circuits[0].id
    for room in ("room1", "room2", "room3"):
        np.testing.assert_array_equal(ts[f"{room}.cca_mass_flow_kg_s"], ts[f"{circuit}.cca_global_mass_flow_kg_s"])
    assert (ts[f"{circuit}.cca_global_mass_flow_kg_s"] > 0).all(), "a January night: the heating curve runs the circuit"
    for room in ("room4", "room5", "room6"):
        assert (ts[f"{room}.cca_mass_flow_kg_s"] == 0.0).all() and (ts[f"{room}.heat_cca_W"] == 0.0).all()


def test_with_no_circuit_the_coordinator_skips_consensus_and_stops_on_the_nash_residual():
    scenario = scenario_from_dict(without_cca())
    N, dc, threshold = scenario.horizon_steps, scenario.collocation_points, scenario.admm.nash_threshold
    rooms = scenario.room_ids

    def answers(air: dict[str, float]) -> dict[str, ZoneAnswer]:
        return {r: ZoneAnswer(np.zeros(N), np.full((N, dc), air[r]), 0.1, 5, "Solve_Succeeded", True) for r in rooms}

    engine = StepEngine(scenario)
    begun = engine.begin_step(0, rooms)
    assert begun.z == {} and begun.duals == {}
    assert engine.targets("room1")[0].shape == (N,) and not engine.targets("room1")[0].any() and not engine.targets("room1")[1].any()
    first = engine.iterate(1, answers(dict.fromkeys(rooms, 294.0)))
    assert first.status == "continue", "no trajectory before iteration 1: no Nash equilibrium yet"
    moved = {r: 294.0 + (2 * threshold if r == "room4" else 0.0) for r in rooms}
    second = engine.iterate(2, answers(moved))
    assert second.status == "continue" and second.nash_max == pytest.approx(2 * threshold) and second.per_zone["room4"][1] == pytest.approx(2 * threshold)
    third = engine.iterate(3, answers(moved))
    assert third.status == "converged" and third.nash_max == 0.0 and third.z == {} and third.duals == {}
    assert np.isnan(third.per_zone["room1"][0]), "no primal residual without a circuit"
    report = engine.finish({r: ZonePlanned(np.array([0.05, 0.0, 0.0, 0.0, 0.0]), 0.0) for r in rooms})
    assert report.fallback == set() and report.cca_global == {} and report.inputs.shape == (len(rooms), len(INPUT_NAMES))
