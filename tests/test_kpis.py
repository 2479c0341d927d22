"""KPIs, run directory and plots, on hand-made and synthetic closed-loop frames (no solver, no bus)."""

from __future__ import annotations

import json
import math
import threading

import numpy as np
import pandas as pd
import pytest

from dmpc.output import rundir
from dmpc.output.plots import PLOT_FILES, write_plots
from dmpc.output.rundir import EventLog, format_kpi_summary, write_run_dir, write_text_atomic
from dmpc.output.kpis import compute_kpis
from dmpc.scenarios.schema import load_scenario, scenario_from_dict
from contracts import ARCHITECTURE_KPI_KEYS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def two_room_scenario():
    return scenario_from_dict(
        {
            "name": "two_rooms",
            "start": "1999-01-04T08:00:00",
            "duration_days": 3 * 900 / 86400,
            "sampling_s": 900.0,
            "weather": {"format": "tmy3", "file": "723170TYA.CSV"},
            "rooms": [
                {"id": "north", "floor_area_m2": 20.0, "facade_azimuth_deg": 0.0, "external_wall_area_m2": 9.0, "occupants": 2, "window": {"area_m2": 6.0}},
                {"id": "south", "floor_area_m2": 30.0, "facade_azimuth_deg": 180.0, "external_wall_area_m2": 9.0, "occupants": 3, "window": {"area_m2": 6.0}},
            ],
            "couplings": [{"rooms": ["north", "south"], "wall_area_m2": 12.0, "door": {}}],
            "cca_circuits": [{"id": "slab", "rooms": ["north", "south"]}],
            "costs": {"cca_weight": 1.0, "convector_weight": 2.0, "light_weight": 3.0},
            "admm": {"max_iterations": 3},
        }
    )


def hand_made_timeseries() -> pd.DataFrame:
    """Two rooms, three steps, one circuit; every KPI input chosen so the sums are easy by hand."""
    nan = math.nan
    columns = {
        "step": [0, 1, 2],
        "time_s": [0.0, 900.0, 1800.0],
        "datetime": ["1999-01-04T08:00:00", "1999-01-04T08:15:00", "1999-01-04T08:30:00"],
        "outdoor_temperature_K": [278.0, 278.5, 279.0],
        "north.heat_cca_W": [100.0, -50.0, 200.0],
        "south.heat_cca_W": [0.0, 300.0, -10.0],
        "north.heat_convector_W": [500.0, 0.0, -20.0],
        "south.heat_convector_W": [250.0, 50.0, 0.0],
        "north.light_power_W": [0.0, 40.0, 40.0],
        "south.light_power_W": [10.0, 10.0, 0.0],
        "north.discomfort_Kh": [0.1, 0.0, 0.05],
        "south.discomfort_Kh": [0.0, 0.2, 0.3],
        "slab.cca_global_mass_flow_kg_s": [0.05, 0.08, 0.02],
        "north.cca_local_mass_flow_kg_s": [0.06, 0.08, 0.00],
        "south.cca_local_mass_flow_kg_s": [0.04, nan, 0.03],
        "north.fallback": [0, 0, 0],
        "south.fallback": [0, 1, 1],
        "iterations": [3, 2, 3],
        "stage_cost": [1.0, 2.5, 0.5],
    }
    return pd.DataFrame(columns)


def hand_made_iterations() -> pd.DataFrame:
    return pd.DataFrame(
        {
            "step": [0, 0, 1, 1, 2],
            "iteration": [1, 1, 1, 1, 1],
            "zone": ["north", "south", "north", "south", "north"],
            "solve_s": [0.1] * 5,
            "ipopt_iterations": [12, 14, 9, 500, 8],
            "status": ["Solve_Succeeded", "Solve_Succeeded", "Solve_Succeeded", "Maximum_Iterations_Exceeded", "Restoration_Failed"],
            "success": [True, True, True, False, False],
        }
    )


def assert_plain_json(value):
    if isinstance(value, dict):
        for key, item in value.items():
            assert type(key) is str
            assert_plain_json(item)
    elif isinstance(value, list):
        for item in value:
            assert_plain_json(item)
    else:
        assert value is None or type(value) in (str, int, float, bool), f"{value!r} is {type(value)}"
        assert not (isinstance(value, float) and not math.isfinite(value))


def test_kpis_match_hand_computation():
    scenario = two_room_scenario()
    kpis = compute_kpis(hand_made_timeseries(), hand_made_iterations(), scenario, "distributed", computation_s=45.0)

    sampling_s = 900.0
    cca_kJ = (100 + 0 + 200 + 0 + 300 + 0) * sampling_s / 1000  # negative step means clipped to 0
    convector_kJ = (500 + 0 + 0 + 250 + 50 + 0) * sampling_s / 1000
    light_kJ = (0 + 40 + 40 + 10 + 10 + 0) * sampling_s / 1000
    energy_kJ = 1.0 * cca_kJ + 2.0 * convector_kJ + 3.0 * light_kJ
    assert kpis["energy_kJ_by_source"] == pytest.approx({"cca": cca_kJ, "convector": convector_kJ, "light": light_kJ})
    assert kpis["energy_kJ"] == pytest.approx(energy_kJ)
    assert kpis["energy_kWh"] == pytest.approx(energy_kJ / 3600)
    assert kpis["energy_kWh_per_m2"] == pytest.approx(energy_kJ / 3600 / (20.0 + 30.0))

    assert kpis["discomfort_Kh_by_zone"] == pytest.approx({"north": 0.15, "south": 0.5})
    assert kpis["discomfort_Kh"] == pytest.approx(0.65)
    assert kpis["discomfort_Kh_per_zone"] == pytest.approx(0.65 / 2)

    consensus_errors = np.array([0.06 - 0.05, 0.08 - 0.08, 0.00 - 0.02, 0.04 - 0.05, 0.03 - 0.02])
    assert kpis["consensus_mae"] == pytest.approx(np.mean(np.abs(consensus_errors)))
    assert kpis["consensus_mae"] == pytest.approx(0.01)
    assert kpis["consensus_rmse"] == pytest.approx(math.sqrt((0.01**2 + 0 + 0.02**2 + 0.01**2 + 0.01**2) / 5))

    assert kpis["iterations_mean"] == pytest.approx(8 / 3)
    assert kpis["iterations_max"] == 3
    assert kpis["steps_at_iteration_cap"] == 2
    assert kpis["solver_failures"] == 2
    assert kpis["solver_status_counts"] == {"Solve_Succeeded": 3, "Maximum_Iterations_Exceeded": 1, "Restoration_Failed": 1}
    assert kpis["fallback_steps_by_zone"] == {"north": 0, "south": 2}

    assert kpis["strategy"] == "distributed"
    assert kpis["zones"] == 2
    assert kpis["steps"] == 3
    assert kpis["sampling_s"] == 900.0
    assert kpis["simulated_s"] == 2700.0
    assert kpis["computation_s"] == 45.0
    assert kpis["time_ratio"] == pytest.approx(45.0 / 2700.0)
    assert kpis["closed_loop_cost"] == pytest.approx(4.0)
    assert set(ARCHITECTURE_KPI_KEYS) <= set(kpis)
    assert_plain_json(kpis)


def test_cca_share_peak_flow_and_per_step_computation_by_hand():
    timeseries = hand_made_timeseries()
    for room in ("north", "south"):
        timeseries[f"{room}.cca_mass_flow_kg_s"] = [0.05, 0.08, 0.02]  # the applied flow: the circuit's, in every room of it
    timeseries["computation_s"] = [10.0, 20.0, 15.0]
    kpis = compute_kpis(timeseries, hand_made_iterations(), two_room_scenario(), "distributed", computation_s=45.0)
    assert kpis["cca_heat_share"] == pytest.approx(600 / (600 + 800))  # unweighted heat, clipped at 0 as in the energy test above
    assert kpis["cca_peak_mass_flow_kg_s"] == pytest.approx(0.08)
    assert kpis["computation_s_per_step_median"] == pytest.approx(15.0)
    assert kpis["computation_s_per_step_p90"] == pytest.approx(15.0 + 0.8 * 5.0)  # linear between the 2nd and 3rd of 3 sorted values


def test_iteration_cap_counts_only_for_distributed():
    kpis = compute_kpis(hand_made_timeseries(), hand_made_iterations(), two_room_scenario(), "centralized", 1.0)
    assert kpis["steps_at_iteration_cap"] == 0


def test_no_local_copies_gives_null_consensus_and_plain_json():
    timeseries = hand_made_timeseries()
    timeseries["north.cca_local_mass_flow_kg_s"] = math.nan
    timeseries["south.cca_local_mass_flow_kg_s"] = math.nan
    kpis = compute_kpis(
        timeseries, pd.DataFrame(), two_room_scenario(), "rule-based", np.float64(2.0), extra={"days": np.float64(0.03125), "unavailable": math.nan}
    )
    assert kpis["consensus_mae"] is None
    assert kpis["consensus_rmse"] is None
    assert kpis["solver_failures"] == 0
    assert kpis["solver_status_counts"] == {}
    assert kpis["days"] == 0.03125 and type(kpis["days"]) is float
    assert kpis["unavailable"] is None
    assert_plain_json(kpis)
    json.dumps(kpis, allow_nan=False)


def test_missing_column_is_named():
    timeseries = hand_made_timeseries().drop(columns=["south.heat_cca_W"])
    with pytest.raises(KeyError, match="south.heat_cca_W"):
        compute_kpis(timeseries, hand_made_iterations(), two_room_scenario(), "distributed", 1.0)


def synthetic_run(scenario, strategy: str, steps: int, seed: int = 0):
    """A plausible closed-loop record: a cold sunny January day, offices occupied 8-12 and 13-18."""
    rng = np.random.default_rng(seed)
    sampling_s = scenario.sampling_s
    time_s = np.arange(steps) * sampling_s
    start = pd.Timestamp(scenario.start)
    stamps = start + pd.to_timedelta(time_s, unit="s")
    hour_of_day = stamps.hour + stamps.minute / 60
    occupied = np.zeros(steps, dtype=bool)
    for begin_h, end_h in scenario.schedule.office_hours:
        occupied |= (hour_of_day >= begin_h) & (hour_of_day < end_h)
    sun = np.clip(np.sin((hour_of_day - 7) / 10 * np.pi), 0, None)
    distributed = strategy == "distributed"
    columns = {
        "step": np.arange(steps),
        "time_s": time_s,
        "datetime": [stamp.isoformat() for stamp in stamps],
        "outdoor_temperature_K": 273.15 + 5 + 4 * np.sin((hour_of_day - 9) / 24 * 2 * np.pi),
    }
    cca_global = 0.04 + 0.03 * np.cos(hour_of_day / 24 * 2 * np.pi)
    for circuit in scenario.cca_circuits:
        columns[f"{circuit.id}.cca_global_mass_flow_kg_s"] = cca_global
    comfort = scenario.comfort
    for index, room in enumerate(scenario.rooms):
        facade_gain = max(0.0, math.cos(math.radians(room.facade_azimuth_deg - 180)))
        irradiance = 400 * sun * (0.3 + 0.7 * facade_gain)
        lower = np.where(occupied, comfort.occupied_lower_K, comfort.unoccupied_lower_K)
        upper = np.where(occupied, comfort.occupied_upper_K, comfort.unoccupied_upper_K)
        air = 293.6 + 0.8 * sun * facade_gain - 0.4 * (~occupied) + rng.normal(0, 0.15, steps)
        convector = np.clip(0.02 * (lower + 0.5 - air), 0, room.convector.mass_flow_max_kg_s)
        blind = np.clip(irradiance / 300 - 0.3, 0, 1)
        daylight = 20 * irradiance * (1 - 0.8 * blind)
        artificial = np.where(occupied, np.clip(room.illuminance_setpoint_lux - daylight, 0, None), 0)
        door_heat = np.where(occupied, 150 * np.sin(index + hour_of_day / 3), 0)
        heat = {
            "convector": 0.5 * 4186 * convector * (room.convector.supply_temperature_K - air),
            "cca": room.floor_area_m2 * (1000 * cca_global - 20),  # negative at low flow: the core takes heat
            "solar": room.window.solar_transmittance * room.window.area_m2 * irradiance * (1 - 0.7 * blind),
            "people": room.occupant_heat_W * room.occupants * occupied,
            "light": 0.02 * artificial * room.floor_area_m2,
            "outdoor": -25 * (air - columns["outdoor_temperature_K"]),
            "walls": 20 * np.sin(index + hour_of_day / 3),
            "doors": door_heat,
        }
        discomfort = (np.clip(lower - air, 0, None) + np.clip(air - upper, 0, None)) * sampling_s / 3600
        prefix = room.id
        columns.update(
            {
                f"{prefix}.air_temperature_K": air,
                f"{prefix}.comfort_lower_K": lower,
                f"{prefix}.comfort_upper_K": upper,
                f"{prefix}.occupants": room.occupants * occupied,
                f"{prefix}.facade_irradiance_W_m2": irradiance,
                f"{prefix}.convector_mass_flow_kg_s": convector,
                f"{prefix}.cca_mass_flow_kg_s": cca_global,
                f"{prefix}.cca_local_mass_flow_kg_s": cca_global + rng.normal(0, 0.004, steps) if distributed else np.nan,
                f"{prefix}.blind_position": blind,
                f"{prefix}.slat_angle_deg": 60 * blind,
                f"{prefix}.artificial_illuminance_lux": artificial,
                f"{prefix}.daylight_illuminance_lux": daylight,
                **{f"{prefix}.heat_{category}_W": values for category, values in heat.items()},
                f"{prefix}.light_power_W": 0.02 * artificial * room.floor_area_m2,
                f"{prefix}.discomfort_Kh": discomfort,
                f"{prefix}.fallback": np.zeros(steps, dtype=int),
                f"{prefix}.predicted_air_temperature_K": air + rng.normal(0, 0.1, steps) if strategy != "rule-based" else np.nan,
            }
        )
    iterations_per_step = rng.integers(1, scenario.admm.max_iterations + 1, steps) if distributed else np.ones(steps, dtype=int)
    columns.update(
        {
            "iterations": iterations_per_step,
            "primal_residual": 0.02 * rng.random(steps) if distributed else np.nan,
            "dual_residual": 0.3 * rng.random(steps) if distributed else np.nan,
            "nash_residual": 0.3 * rng.random(steps) if distributed else np.nan,
            "computation_s": 0.5 * iterations_per_step,
            "stage_cost": rng.random(steps),
        }
    )
    timeseries = pd.DataFrame(columns)
    iteration_rows = [
        {
            "step": step,
            "iteration": k,
            "zone": room,
            "solve_s": 0.1,
            "ipopt_iterations": 11,
            "status": "Solve_Succeeded" if (step, k) != (1, 1) else "Restoration_Failed",
            "success": (step, k) != (1, 1),
            "primal_residual": 0.01,
            "nash_residual": 0.1,
            "dual_residual": 0.1,
            "converged": k == iterations_per_step[step],
        }
        for step in range(steps)
        for k in range(1, int(iterations_per_step[step]) + 1)
        for room in scenario.room_ids
    ]
    events = [{"time": 1.0, "step": 0, "event": "zone_joined", "zone": room} for room in scenario.room_ids]
    events.append(
        {"time": 2.0, "step": 1, "event": "solver_failure", "zone": scenario.room_ids[0], "status": "Restoration_Failed", "residual": np.float64(0.5)}
    )
    return timeseries, pd.DataFrame(iteration_rows), events


def assert_pngs(directory):
    for name in PLOT_FILES:
        data = (directory / name).read_bytes()
        assert data.startswith(PNG_SIGNATURE) and len(data) > 5000, name


def test_plots_for_a_day_of_six_rooms(tmp_path):
    scenario = load_scenario("six_rooms")
    timeseries, iterations, _ = synthetic_run(scenario, "distributed", steps=96)
    paths = write_plots(timeseries, iterations, scenario, tmp_path / "plots", "distributed")
    assert [path.name for path in paths] == list(PLOT_FILES)
    assert_pngs(tmp_path / "plots")


@pytest.mark.parametrize("strategy", ["distributed", "rule-based"])
def test_plots_for_one_row_and_nan_columns(tmp_path, strategy):
    scenario = two_room_scenario()
    timeseries, iterations, _ = synthetic_run(scenario, strategy, steps=1)
    timeseries["north.air_temperature_K"] = math.nan
    timeseries["south.heat_doors_W"] = math.nan
    write_plots(timeseries, iterations, scenario, tmp_path, strategy)
    assert_pngs(tmp_path)


def test_run_dir_has_every_file_and_kpi(tmp_path):
    scenario = two_room_scenario()
    timeseries, iterations, events = synthetic_run(scenario, "distributed", steps=3)
    kpis = compute_kpis(timeseries, iterations, scenario, "distributed", computation_s=3.0)
    out = write_run_dir(tmp_path / "run", scenario, "distributed", timeseries, iterations, events, kpis)

    written_kpis = json.loads((out / "kpis.json").read_text())
    assert set(ARCHITECTURE_KPI_KEYS) <= set(written_kpis)
    assert written_kpis == kpis
    assert len(pd.read_csv(out / "timeseries.csv")) == 3
    assert len(pd.read_csv(out / "iterations.csv")) == len(iterations)
    assert json.loads((out / "scenario.json").read_text()) == scenario.model_dump(mode="json")
    event_lines = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert len(event_lines) == len(events)
    assert all({"time", "step", "event", "zone"} <= set(line) for line in event_lines)
    assert event_lines[-1]["residual"] == 0.5
    summary = (out / "summary.md").read_text()
    assert "| Discomfort per zone (BOPTEST tdis_tot) |" in summary and "| north |" in summary
    assert_pngs(out / "plots")
    assert not [path for path in out.rglob("*") if path.name.startswith(".") or path.suffix == ".tmp"]


def test_event_log_lines_survive_and_are_kept_by_write_run_dir(tmp_path):
    scenario = two_room_scenario()
    out = tmp_path / "run"
    log = EventLog(out / "events.jsonl")
    log.emit("run_started", step=None, strategy="distributed")
    threads = [
        threading.Thread(target=lambda zone=zone: [log.emit("zone_joined", step=step, zone=zone, pid=np.int64(7)) for step in range(50)])
        for zone in scenario.room_ids
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    lines_while_open = (out / "events.jsonl").read_text().splitlines()
    assert len(lines_while_open) == 1 + 50 * len(scenario.room_ids)
    for line in lines_while_open:
        record = json.loads(line)
        assert {"time", "step", "event", "zone"} <= set(record)
        assert isinstance(record["time"], float)
    assert json.loads(lines_while_open[0]) | {"time": 0} == {"time": 0, "step": None, "event": "run_started", "zone": None, "strategy": "distributed"}
    with pytest.raises(TypeError):
        log.emit("bad", step=0, time=5.0)

    timeseries, iterations, _ = synthetic_run(scenario, "distributed", steps=2)
    kpis = compute_kpis(timeseries, iterations, scenario, "distributed", computation_s=1.0)
    write_run_dir(out, scenario, "distributed", timeseries, iterations, None, kpis, plots=False)
    log.close()
    assert (out / "events.jsonl").read_text().splitlines() == lines_while_open


def test_events_none_without_log_writes_an_empty_file(tmp_path):
    scenario = two_room_scenario()
    timeseries, iterations, _ = synthetic_run(scenario, "centralized", steps=2)
    kpis = compute_kpis(timeseries, iterations, scenario, "centralized", computation_s=1.0)
    out = write_run_dir(tmp_path, scenario, "centralized", timeseries, iterations, None, kpis, plots=False)
    assert (out / "events.jsonl").read_text() == ""
    assert not (out / "plots").exists()


def test_interrupted_atomic_write_keeps_the_old_file_and_no_tmp(tmp_path, monkeypatch):
    target = tmp_path / "kpis.json"
    write_text_atomic(target, '{"complete": true}\n')

    def killed(_descriptor):
        raise KeyboardInterrupt

    monkeypatch.setattr(rundir.os, "fsync", killed)
    with pytest.raises(KeyboardInterrupt):
        write_text_atomic(target, '{"half": ')
    assert target.read_text() == '{"complete": true}\n'
    assert [path.name for path in tmp_path.iterdir()] == ["kpis.json"]


def test_terminal_summary_names_the_main_figures():
    kpis = compute_kpis(hand_made_timeseries(), hand_made_iterations(), two_room_scenario(), "distributed", 45.0)
    text = format_kpi_summary(kpis)
    assert "2,250 kJ" in text
    assert "0.65 Kh total, 0.33 Kh per zone" in text
    assert "45.0 s, time ratio 0.0167" in text
    assert "mean 2.67, max 3" in text
    assert "1.00e-02 kg/s" in text
    null_consensus = format_kpi_summary({**kpis, "consensus_mae": None})
    assert "consensus MAE   n/a" in null_consensus


def test_a_run_killed_before_its_first_step_still_gets_kpis_and_plots(tmp_path):
    scenario = two_room_scenario()
    timeseries, iterations, _ = synthetic_run(scenario, "distributed", steps=1)
    no_steps = timeseries.iloc[:0]
    kpis = compute_kpis(no_steps, iterations.iloc[:0], scenario, "distributed", computation_s=0.0)
    assert kpis["steps"] == 0 and kpis["energy_kJ"] == 0.0
    assert kpis["time_ratio"] is None and kpis["iterations_mean"] is None and kpis["consensus_mae"] is None
    write_plots(no_steps, iterations.iloc[:0], scenario, tmp_path, "distributed")
    assert all((tmp_path / name).read_bytes().startswith(PNG_SIGNATURE) for name in PLOT_FILES)


def test_comparison_ratios_are_computed_by_hand_on_a_tiny_case():
    from dmpc.api import PAPER_TABLE_1, comparison_ratios, comparison_table

    kpis = {
        "rule-based": {"energy_kJ": 400.0, "discomfort_Kh": 0.5, "closed_loop_cost": 9.0, "time_ratio": 1e-6},
        "distributed": {"energy_kJ": 300.0, "discomfort_Kh": 0.25, "closed_loop_cost": 6.0, "time_ratio": 0.01},
        "decentralized": {"energy_kJ": 320.0, "discomfort_Kh": 1.0, "closed_loop_cost": 7.0, "time_ratio": 0.005},
    }
    ratios = comparison_ratios(kpis)
    assert ratios["energy distributed / rule-based"] == 0.75
    assert ratios["energy decentralized / rule-based"] == 0.8
    assert ratios["discomfort decentralized / distributed"] == 4.0
    assert ratios["computation / simulated time, decentralized"] == 0.005
    # no centralized run: its ratios are unknown, not zero
    assert ratios["energy centralized / rule-based"] is None and ratios["closed-loop cost distributed / centralized"] is None
    paper = comparison_ratios(PAPER_TABLE_1)
    assert abs(paper["discomfort decentralized / distributed"] - 7.15 / 3.03) < 1e-12
    assert abs(paper["energy distributed / centralized"] - 683668 / 818130) < 1e-12
    assert paper["energy distributed / rule-based"] is None  # the paper has no rule-based baseline
    table = comparison_table(
        {s: {**k, "discomfort_Kh_per_zone": 0.0, "computation_s": 1.0, "iterations_mean": 1.0, "solver_failures": 0} for s, k in kpis.items()}, 1.0
    )
    assert "| discomfort decentralized / distributed | 4 | 2.36 |" in table
    assert "| energy centralized / rule-based | - | - |" in table


def test_the_comparison_shows_the_plants_meters_against_the_baseline():
    from dmpc.api import metered_table

    kpis = {
        "rule-based": {"metered_energy_kWh": {"Electricity:HVAC": 4.0, "NaturalGas:HVAC": 8.0}},
        "distributed": {"metered_energy_kWh": {"Electricity:HVAC": 1.0, "NaturalGas:HVAC": 2.0}},
        "centralized": {},
    }
    lines = metered_table(kpis)
    assert "| strategy | Electricity:HVAC | NaturalGas:HVAC |" in lines
    assert "| rule-based | 4.00 | 8.00 |" in lines and "| distributed | 1.00 (0.25) | 2.00 (0.25) |" in lines and "| centralized | - | - |" in lines
    assert metered_table({"distributed": {"energy_kJ": 1.0}}) == [], "a plant without meters: no table"
