"""The closed loop of every strategy on the six-room building, and `dmpc run` end to end.

The three MPC strategies solve 6-hour problems here (24 intervals, a quarter of the scenario's
horizon: what these tests check does not depend on the horizon's length, and the full 96 intervals
are run by tests/test_optimality.py, the multi-process and the fault tests), so that the centralized
NLP of the whole building stays quick; the runs are marked slow, each is run once per module and
shared by the tests that read it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from dmpc.cli import main
from dmpc.coordinator.closed_loop import run_closed_loop
from dmpc.coordinator.strategies import STRATEGIES
from dmpc.output.kpis import compute_kpis
from dmpc.scenarios.schema import scenario_from_dict
from contracts import ARCHITECTURE_KPI_KEYS as KPI_KEYS

STEPS = 3
MPC = ("distributed", "decentralized", "centralized")


def strategy_params(strategies=STRATEGIES):
    return [pytest.param(s, marks=pytest.mark.slow) if s in MPC else s for s in strategies]


HORIZON_STEPS = 24


@pytest.fixture(scope="module")
def runs(scenario):
    scenario = scenario_from_dict({**scenario.model_dump(mode="json"), "horizon_steps": HORIZON_STEPS})
    cache = {}

    def get(strategy):
        if strategy not in cache:
            result = run_closed_loop(scenario, strategy, STEPS)
            kpis = compute_kpis(result.timeseries, result.iterations, scenario, strategy, result.computation_s)
            cache[strategy] = (result, kpis)
        return cache[strategy]

    return get


def test_the_four_strategies():
    assert set(STRATEGIES) == {"distributed", "decentralized", "centralized", "rule-based"}


@pytest.mark.parametrize("strategy", strategy_params())
def test_timeseries_has_a_row_per_step_and_the_architecture_columns(runs, scenario, strategy):
    result, _ = runs(strategy)
    ts = result.timeseries
    assert len(ts) == STEPS
    assert ts["step"].tolist() == list(range(STEPS))
    assert ts["time_s"].tolist() == [k * scenario.sampling_s for k in range(STEPS)]
    for rid in scenario.room_ids:
        for column in (
            "air_temperature_K",
            "discomfort_Kh",
            "cca_mass_flow_kg_s",
            "convector_mass_flow_kg_s",
            "heat_cca_W",
            "cca_local_mass_flow_kg_s",
            "comfort_lower_K",
            "daylight_illuminance_lux",
            "fallback",
        ):
            assert f"{rid}.{column}" in ts.columns, f"{rid}.{column}"
    for column in ("floor.cca_global_mass_flow_kg_s", "outdoor_temperature_K", "iterations", "stage_cost", "computation_s"):
        assert column in ts.columns
    air = ts[[f"{r}.air_temperature_K" for r in scenario.room_ids]].to_numpy()
    assert np.all((air > 285.0) & (air < 300.0))  # 45 minutes from 292 K cannot leave an office's range
    assert np.all(ts[[f"{r}.discomfort_Kh" for r in scenario.room_ids]].to_numpy() >= 0)
    assert result.strategy == strategy and result.computation_s > 0


@pytest.mark.parametrize("strategy", strategy_params())
def test_every_room_of_the_circuit_receives_the_same_cca(runs, scenario, strategy):
    ts = runs(strategy)[0].timeseries
    circuit = scenario.cca_circuits[0]
    applied = ts[[f"{r}.cca_mass_flow_kg_s" for r in circuit.rooms]].to_numpy()
    global_flow = ts[f"{circuit.id}.cca_global_mass_flow_kg_s"].to_numpy()
    np.testing.assert_array_equal(applied, np.repeat(global_flow[:, None], len(circuit.rooms), axis=1))
    assert np.all((global_flow >= 0) & (global_flow <= circuit.mass_flow_max_kg_s))


@pytest.mark.parametrize("strategy", strategy_params(MPC))
def test_every_solve_succeeded(runs, scenario, strategy):
    result, kpis = runs(strategy)
    it = result.iterations
    assert len(it) > 0
    assert it["success"].astype(bool).all()
    assert set(it["status"]) == {"Solve_Succeeded"}
    assert kpis["solver_failures"] == 0
    assert not result.events
    ts = result.timeseries
    assert ts[[f"{r}.fallback" for r in scenario.room_ids]].to_numpy().sum() == 0
    # one row per (step, iteration, zone)
    zones = 1 if strategy == "centralized" else len(scenario.room_ids)
    assert len(it) == zones * int(ts["iterations"].sum())
    assert sorted(it["step"].unique()) == list(range(STEPS))


def test_rule_based_has_no_solver_rows_and_no_local_copies(runs, scenario):
    result, kpis = runs("rule-based")
    assert len(result.iterations) == 0
    assert result.timeseries["iterations"].tolist() == [1] * STEPS
    assert result.timeseries[[f"{r}.cca_local_mass_flow_kg_s" for r in scenario.room_ids]].isna().all().all()
    assert kpis["consensus_mae"] is None and kpis["solver_failures"] == 0


@pytest.mark.slow
def test_distributed_reaches_consensus(runs, scenario):
    result, kpis = runs("distributed")
    print(f"\ndistributed: consensus MAE {kpis['consensus_mae']:.3e} kg/s, iterations per step {result.timeseries['iterations'].tolist()}")
    assert kpis["consensus_mae"] is not None
    assert kpis["consensus_mae"] < 0.005
    assert kpis["consensus_rmse"] >= kpis["consensus_mae"]
    iterations = result.timeseries["iterations"]
    assert iterations.between(1, scenario.admm.max_iterations).all()
    # a step that stopped early did so because its last iteration met the thresholds
    for step, k in enumerate(iterations):
        if k < scenario.admm.max_iterations:
            last = result.iterations[(result.iterations["step"] == step) & (result.iterations["iteration"] == k)]
            assert last["converged"].all()
            row = result.timeseries.iloc[step]
            assert row["primal_residual"] < scenario.admm.primal_threshold
            assert row["dual_residual"] < scenario.admm.dual_threshold
            assert row["nash_residual"] < scenario.admm.nash_threshold


@pytest.mark.slow
def test_decentralized_applies_the_mean_of_the_local_copies(runs, scenario):
    ts = runs("decentralized")[0].timeseries
    circuit = scenario.cca_circuits[0]
    local = ts[[f"{r}.cca_local_mass_flow_kg_s" for r in circuit.rooms]].to_numpy()
    assert np.all(np.isfinite(local))
    expected = np.clip(local.mean(axis=1), 0.0, circuit.mass_flow_max_kg_s)
    np.testing.assert_allclose(ts[f"{circuit.id}.cca_global_mass_flow_kg_s"].to_numpy(), expected, rtol=1e-12, atol=1e-15)
    assert ts["iterations"].tolist() == [1] * STEPS  # no coordination rounds


@pytest.mark.slow
def test_centralized_plans_one_cca_flow_and_no_local_copies(runs, scenario):
    ts = runs("centralized")[0].timeseries
    assert ts[[f"{r}.cca_local_mass_flow_kg_s" for r in scenario.room_ids]].isna().all().all()
    predicted = ts[[f"{r}.predicted_air_temperature_K" for r in scenario.room_ids]].to_numpy()
    measured = ts[[f"{r}.air_temperature_K" for r in scenario.room_ids]].to_numpy()
    # the controller model is the plant model: one-step predictions match the plant closely
    assert np.abs(predicted - measured).max() < 0.05


# -- dmpc run ---------------------------------------------------------------------------------------


def test_cli_run_rule_based_writes_kpis_and_plots(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "--strategy", "rule-based", "--days", "0.02", "--out", str(out)]) == 0
    kpis = json.loads((out / "kpis.json").read_text())
    missing = [k for k in KPI_KEYS if k not in kpis]
    assert not missing, missing
    steps = round(0.02 * 86400 / 900)  # 2
    assert kpis["strategy"] == "rule-based" and kpis["zones"] == 6
    assert kpis["steps"] == steps and kpis["sampling_s"] == 900.0 and kpis["simulated_s"] == steps * 900.0
    assert set(kpis["energy_kJ_by_source"]) == {"cca", "convector", "light"}
    assert kpis["energy_kJ"] == pytest.approx(
        0.5 * kpis["energy_kJ_by_source"]["cca"] + kpis["energy_kJ_by_source"]["convector"] + 2.5 * kpis["energy_kJ_by_source"]["light"]
    )
    assert kpis["energy_kJ"] > 0
    assert set(kpis["discomfort_Kh_by_zone"]) == {f"room{i}" for i in range(1, 7)}
    assert kpis["discomfort_Kh"] == pytest.approx(sum(kpis["discomfort_Kh_by_zone"].values()))
    assert kpis["discomfort_Kh_per_zone"] == pytest.approx(kpis["discomfort_Kh"] / 6)
    assert kpis["consensus_mae"] is None and kpis["solver_failures"] == 0
    plots = sorted((out / "plots").glob("*.png"))
    assert plots
    for png in plots:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "results:" in capsys.readouterr().out


def test_cli_run_missing_scenario_exits_2(capsys):
    assert main(["run", "/nonexistent.toml"]) == 2
    err = capsys.readouterr().err
    assert "/nonexistent.toml" in err and "Traceback" not in err


def test_cli_run_too_short_exits_2_with_a_message(tmp_path, capsys):
    out = tmp_path / "short"
    assert main(["run", "--strategy", "rule-based", "--days", "0.0001", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--days 0.0001" in err and "shorter than one sampling period" in err
    assert "Traceback" not in err
    assert not out.exists()
