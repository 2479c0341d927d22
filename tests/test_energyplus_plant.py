"""An EnergyPlus building as the plant (plant/energyplus.py): the ASHRAE 90.1-2019 small office of
the installed EnergyPlus wheel (scenarios/examples/small_office_energyplus.toml), run through the
EnergyPlus Python API and held at each sampling period."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from processes import processes_mentioning

from dmpc.model.physics import HEAT_CATEGORIES, INPUT, INPUT_NAMES, BuildingPhysics
from dmpc.records.record import read_record
from dmpc.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict

pytest.importorskip("pyenergyplus", reason="pyenergyplus is not installed (pip install '.[energyplus]')")

EXAMPLES = Path(__file__).resolve().parents[1] / "scenarios" / "examples"
OFFICE = EXAMPLES / "small_office_energyplus.toml"
ROOMS = ("core", "p1", "p2", "p3", "p4")
CONVECTOR = HEAT_CATEGORIES.index("convector")


def office(**changes) -> dict:
    """The example's data with short horizons, ``changes`` merged into the top level."""
    data = load_scenario(OFFICE).model_dump(mode="json")
    data["horizon_steps"] = 8
    return {**data, **changes}


def scenario_of(data: dict):
    return scenario_from_dict(data, source="small_office.json", source_dir=str(EXAMPLES))


def test_energyplus_is_stepped_one_period_at_a_time_and_reports_what_it_metered():
    from dmpc.plant.energyplus import EnergyPlusBuilding

    scenario = scenario_of(office(start="2023-01-09T05:00:00"))  # the hours before 5 a.m. run under the IDF's own control
    steps = 8
    building = EnergyPlusBuilding(scenario, BuildingPhysics(scenario), steps=steps)
    lower, upper = np.full(5, 294.26), np.full(5, 297.04)
    airs, outcomes, meters = [building.air_temperature_K.copy()], [], []
    try:
        assert ((280.0 < airs[0]) & (airs[0] < 300.0)).all(), airs[0]
        inputs = np.zeros((5, len(INPUT_NAMES)))
        inputs[:, INPUT.cca_mass_flow_kg_s] = 0.05  # no CCA in this building: never applied
        for step in range(steps):
            inputs[:, INPUT.convector_mass_flow_kg_s] = 0.0 if step < 4 else 0.1
            outcomes.append(building.step(step, inputs, None, None, lower, upper))
            airs.append(outcomes[-1].air_temperature_K)
            meters.append(building.meters_J)
        with pytest.raises(RuntimeError, match="is at step 8 and cannot simulate step 3"):
            building.step(3, inputs, None, None, lower, upper)
    finally:
        building.close()
    assert building._thread is None, "EnergyPlus's thread ended with close()"
    airs = np.array(airs)
    heat = np.array([o.heat_J[:, CONVECTOR] for o in outcomes])
    assert (heat[:4] == 0).all(), "no load requested, no heat delivered"
    assert (heat[4:].sum(axis=0) > 1e6).all(), "every zone's unit delivered the requested heat"
    assert (airs[-1] > airs[4] + 1.0).all(), "and the zones warmed"
    assert all((o.applied_inputs[:, INPUT.cca_mass_flow_kg_s] == 0).all() for o in outcomes)
    assert [o.applied_inputs[0, INPUT.convector_mass_flow_kg_s] for o in outcomes] == [0.0] * 4 + [0.1] * 4
    assert np.isnan(np.array([o.heat_J[:, HEAT_CATEGORIES.index("solar")] for o in outcomes])).all(), "EnergyPlus reports the HVAC's heat only"
    # one zone time step a period: the discomfort is the trapezoid over the period's two ends
    violation = np.maximum(0.0, lower - airs) + np.maximum(0.0, airs - upper)
    by_hand = 0.5 * (violation[:-1] + violation[1:]) * 900.0 / 3600.0
    np.testing.assert_allclose([o.discomfort_Kh for o in outcomes], by_hand, rtol=1e-12)
    # the meters: heating gas only while heat is requested; Electricity:HVAC holds the heating and fan electricity
    gas = np.array([m["Heating:NaturalGas"] for m in meters])
    assert (gas[:4] == 0).all() and gas[4:].sum() > 1e6
    for m in meters:
        assert m["Electricity:HVAC"] >= m["Heating:Electricity"] + m["Fans:Electricity"] - 1e-6 * m["Electricity:HVAC"]
        assert m["NaturalGas:HVAC"] == pytest.approx(m["Heating:NaturalGas"])


def test_the_idf_own_control_runs_when_dmpc_does_not_override():
    from dmpc.plant.energyplus import EnergyPlusBuilding

    data = office(start="2023-01-09T09:00:00")
    data["plant"]["energyplus"]["override"] = False
    scenario = scenario_of(data)
    building = EnergyPlusBuilding(scenario, BuildingPhysics(scenario), steps=2)
    try:
        inputs = np.zeros((5, len(INPUT_NAMES)))
        inputs[:, INPUT.convector_mass_flow_kg_s] = 0.1
        outcomes = [building.step(k, inputs, None, None, np.full(5, 294.26), np.full(5, 297.04)) for k in range(2)]
    finally:
        building.close()
    # a working morning: the IDF's thermostats hold the 21.11 C heating setpoint, whatever dmpc asked for
    for outcome in outcomes:
        assert (outcome.air_temperature_K > 294.26 - 0.05).all(), outcome.air_temperature_K
        assert (outcome.applied_inputs == 0).all(), "nothing of dmpc's is applied"


def test_a_zone_dmpc_does_not_heat_is_cooled_on_the_idf_cooling_setpoint_only_where_the_mapping_says_so():
    """A working Wednesday afternoon with no heat requested: the core (people, lights and plug loads,
    no facade) is held at the IDF's 23.89 C cooling setpoint by its own cooling where
    ``cooling_load_variable`` is mapped, and warms past it where it is not."""
    from dmpc.plant.energyplus import EnergyPlusBuilding

    steps, cooling_setpoint_K = 14, 273.15 + 23.89
    core = {}
    for cooled in (True, False):
        data = office(start="2023-01-11T13:00:00")
        if not cooled:
            for room in data["plant"]["energyplus"]["rooms"].values():
                room["cooling_load_variable"] = None
        scenario = scenario_of(data)
        building = EnergyPlusBuilding(scenario, BuildingPhysics(scenario), steps=steps)
        try:
            inputs = np.zeros((5, len(INPUT_NAMES)))
            outcomes = [building.step(k, inputs, None, None, np.full(5, 294.26), np.full(5, 297.04)) for k in range(steps)]
        finally:
            building.close()
        core[cooled] = np.array([o.air_temperature_K[0] for o in outcomes])
    assert core[False].max() > cooling_setpoint_K + 0.3, f"uncooled, the core warms past the setpoint: {core[False] - 273.15}"
    assert core[True].max() < cooling_setpoint_K + 0.05, f"cooled, it is held at it: {core[True] - 273.15}"


def test_a_mapping_that_names_what_energyplus_does_not_have_is_refused_naming_each():
    from dmpc.plant.energyplus import check_energyplus

    data = office()
    rooms = data["plant"]["energyplus"]["rooms"]
    rooms["p4"]["zone"] = "Perimeter_ZN_7"
    rooms["p2"]["convector_heat"]["key"] = "PSZ-AC:9_HeatPump"
    rooms["p1"]["air_temperature_variable"] = "Zone Operative Temperatures"
    rooms["core"]["convector_heat"]["control_type"] = "Latent Load Request"
    rooms["p3"]["cooling_load_variable"] = "Zone Mean Air Temperature"  # in C, not a load in W
    data["plant"]["energyplus"]["constant_actuators"][0]["unit"] = "W"  # a heating setpoint is in C
    data["plant"]["energyplus"]["meters"] = ["Electricity:HVAC", "Steam:Facility", "Electricity:Facility"]
    with pytest.raises(ScenarioError) as error:
        check_energyplus(scenario_of(data))
    problems = error.value.problems
    expected = [
        "plant.energyplus.rooms.p4.zone: the IDF has no zone 'Perimeter_ZN_7' (its zones: Attic, Core_ZN, Perimeter_ZN_1,",
        "plant.energyplus.rooms.p2.convector_heat: EnergyPlus has no 'Unitary HVAC' / 'Sensible Load Request' actuator for 'PSZ-AC:9_HeatPump' (its keys: ",
        "plant.energyplus.rooms.p1.air_temperature_variable: EnergyPlus has no variable 'Zone Operative Temperatures' for zone 'Perimeter_ZN_1'",
        "plant.energyplus.rooms.core.convector_heat: EnergyPlus has no actuator 'Unitary HVAC' / 'Latent Load Request' (its types: ",
        "plant.energyplus.rooms.p3.cooling_load_variable: 'Zone Mean Air Temperature' is in C; the mapping needs W",
        "plant.energyplus.constant_actuators[0]: 'Zone Temperature Control' / 'Heating Setpoint' is in C; the mapping says W",
        "plant.energyplus.meters[1]: EnergyPlus has no meter 'Steam:Facility' (its meters: ",
    ]
    for start in expected:
        assert sum(line.startswith(start) for line in problems) == 1, (start, problems)
    assert len(problems) == len(expected), problems  # Electricity:Facility is only checked once the rest holds


def test_dmpc_check_refuses_an_unknown_zone_in_one_line(tmp_path):
    data = office()
    data["plant"]["energyplus"]["rooms"]["p3"]["zone"] = "North_ZN"
    scenario_file = tmp_path / "office.json"
    scenario_file.write_text(json.dumps(data))
    checked = subprocess.run([sys.executable, "-m", "dmpc.cli", "check", str(scenario_file)], capture_output=True, text=True, timeout=300)
    assert checked.returncode == 2, checked.stderr
    lines = checked.stderr.strip().splitlines()
    assert len(lines) == 1 and "plant.energyplus.rooms.p3.zone: the IDF has no zone 'North_ZN' (its zones: " in lines[0], lines
    assert "no such" not in checked.stderr  # the wheel's IDF was found from 'energyplus:model/...'


def test_the_in_process_closed_loop_refuses_an_energyplus_plant():
    from dmpc.coordinator.closed_loop import run_closed_loop

    with pytest.raises(ValueError, match="run an EnergyPlus plant on the bus"):
        run_closed_loop(scenario_of(office()), "rule-based", steps=1)


@pytest.mark.multiprocess
def test_distributed_mpc_runs_on_energyplus_over_the_bus(tmp_path):
    """Five zone agents, the coordinator and a plant process running EnergyPlus, over a real Zenoh
    bus, from 6 a.m. (the IDF's own control before): KPIs from EnergyPlus's zones and meters."""
    scenario_file = tmp_path / "office.json"
    scenario_file.write_text(json.dumps(office(start="2023-01-09T06:00:00")))
    out = tmp_path / "run"
    steps = 3
    proc = subprocess.run(
        [sys.executable, "-m", "dmpc.cli", "run", str(scenario_file), "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    logs = "".join(f"\n--- {log.name}\n{log.read_text()[-2000:]}" for log in sorted((out / "logs").glob("*.log")))
    assert proc.returncode == 0, proc.stderr[-3000:] + logs
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps and kpis["zones"] == 5 and kpis["solver_failures"] == 0
    timeseries = pd.read_csv(out / "timeseries.csv")
    assert (timeseries[[f"{r}.fallback" for r in ROOMS]] == 0).all().all(), "every room under its agent"
    record = read_record(out / "record.msgpack")
    measurements = [m for m in record.messages() if m.kind == "plant_measurement"]
    assert len(measurements) == steps and all(room.state_K is None for m in measurements for room in m.rooms.values())
    for m in measurements:
        for rid, room in m.rooms.items():
            assert timeseries.at[m.step, f"{rid}.air_temperature_K"] == room.air_temperature_K
            assert timeseries.at[m.step, f"{rid}.heat_convector_W"] == pytest.approx(room.heat_flows_W["convector"])
    # the metered energy in kpis.json is the sum of what the plant metered each step
    metered = kpis["metered_energy_kWh"]
    assert set(metered) == set(load_scenario(OFFICE).plant.energyplus.meters)
    for meter, kWh in metered.items():
        assert kWh == pytest.approx(sum(m.meters_J[meter] for m in measurements) / 3.6e6, rel=1e-9, abs=1e-12)
    assert metered["Electricity:HVAC"] > 0
    assert "| Metered by the plant: Electricity:HVAC |" in (out / "summary.md").read_text()
    from dmpc.records.inspection import inspect_record

    assert inspect_record(record).kpis["metered_energy_kWh"] == pytest.approx(metered, rel=1e-12), "dmpc inspect recomputes them from the record"
    # 6 a.m., the occupied band begins: the zones asked for heat and EnergyPlus's units delivered it
    assert kpis["energy_kJ_by_source"]["convector"] > 0 and metered["Heating:NaturalGas"] + metered["Heating:Electricity"] > 0
    assert processes_mentioning(str(out)) == []


@pytest.mark.multiprocess
def test_the_rule_based_baseline_runs_on_energyplus_over_the_bus(tmp_path):
    """The baseline on the EnergyPlus plant: the coordinator decides for the five rooms from the plant
    process's signals (no zone process), from 6 a.m.; EnergyPlus's units deliver the heat it asks for."""
    scenario_file = tmp_path / "office.json"
    scenario_file.write_text(json.dumps(office(start="2023-01-09T06:00:00")))
    out, steps = tmp_path / "run", 3
    proc = subprocess.run(
        [sys.executable, "-m", "dmpc.cli", "run", str(scenario_file), "--strategy", "rule-based", "--days", str(steps * 900 / 86400), "--out", str(out)]
        + ["--no-plots"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    logs = "".join(f"\n--- {log.name}\n{log.read_text()[-2000:]}" for log in sorted((out / "logs").glob("*.log")))
    assert proc.returncode == 0, proc.stderr[-3000:] + logs
    assert sorted(log.name for log in (out / "logs").glob("*.log")) == ["plant.log"]
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["strategy"] == "rule-based" and kpis["steps"] == steps and kpis["zones"] == 5
    timeseries = pd.read_csv(out / "timeseries.csv")
    assert (timeseries[[f"{r}.fallback" for r in ROOMS]] == 0).all().all(), "every room under the coordinator's baseline, not the plant's fallback"
    measurements = [m for m in read_record(out / "record.msgpack").messages() if m.kind == "plant_measurement"]
    assert len(measurements) == steps
    for meter, kWh in kpis["metered_energy_kWh"].items():
        assert kWh == pytest.approx(sum(m.meters_J[meter] for m in measurements) / 3.6e6, rel=1e-9, abs=1e-12)
    metered = kpis["metered_energy_kWh"]
    assert kpis["energy_kJ_by_source"]["convector"] > 0 and metered["Heating:NaturalGas"] + metered["Heating:Electricity"] > 0
    assert processes_mentioning(str(out)) == []


def test_a_run_across_new_year_is_refused_before_energyplus_starts():
    from dmpc.plant.energyplus import check_energyplus

    with pytest.raises(ScenarioError, match=r"start: the run from 2023-12-30 for 3 days crosses a new year, which one EnergyPlus run period cannot hold"):
        check_energyplus(scenario_of(office(start="2023-12-30T06:00:00", duration_days=2.5)))


def test_a_working_directory_left_by_an_ended_plant_process_is_removed_by_the_next():
    import tempfile

    from dmpc.plant.energyplus import RUN_DIRECTORY_PREFIX, remove_stale_run_directories

    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    stale = Path(tempfile.mkdtemp(prefix=f"{RUN_DIRECTORY_PREFIX}{int(ended.stdout)}-"))
    alive = Path(tempfile.mkdtemp(prefix=f"{RUN_DIRECTORY_PREFIX}{os.getppid()}-"))  # the process that started this test's
    try:
        (stale / "eplusout.err").write_text("left by a plant that got SIGTERM")
        remove_stale_run_directories()
        assert not stale.exists() and alive.is_dir()
    finally:
        alive.rmdir()


def setpoint_office(**changes) -> dict:
    """The example with each zone's heating setpoint as its convector actuator (``convector_setpoint``):
    the packaged heat pumps run under their own thermostats, which hold what dmpc hands them; the
    cooling setpoints stay held at 40 C (no cooling in January)."""
    data = office(**changes)
    settings = data["plant"]["energyplus"]
    for room in settings["rooms"].values():
        room["convector_heat"] = None
        room["convector_setpoint"] = {"component_type": "Zone Temperature Control", "control_type": "Heating Setpoint", "key": room["zone"]}
    settings["constant_actuators"] = [c for c in settings["constant_actuators"] if c["control_type"] != "Heating Setpoint"]
    return data


def test_a_setpoint_actuator_hands_the_zones_hvac_the_planned_air():
    """From 6 a.m. (the IDF's units available): handed 22 C, every zone's heat pump heats it to 22 C
    and holds it there; handed 15 C, the gas coils stop and the zones cool, none below 15 C."""
    from dmpc.plant.energyplus import EnergyPlusBuilding

    scenario = scenario_of(setpoint_office(start="2023-01-09T06:00:00"))
    building = EnergyPlusBuilding(scenario, BuildingPhysics(scenario), steps=8)
    lower, upper = np.full(5, 294.26), np.full(5, 297.04)
    outcomes, airs, gas = [], [building.air_temperature_K.copy()], []
    try:
        inputs = np.zeros((5, len(INPUT_NAMES)))
        inputs[:, INPUT.convector_mass_flow_kg_s] = 0.02
        for step in range(8):
            building.hand_setpoints(np.full(5, 295.15 if step < 4 else 288.15))
            outcomes.append(building.step(step, inputs, None, None, lower, upper))
            airs.append(outcomes[-1].air_temperature_K)
            gas.append(building.meters_J["Heating:NaturalGas"])
    finally:
        building.close()
    airs = np.array(airs)
    heat = np.array([o.heat_J[:, CONVECTOR] for o in outcomes])
    assert (airs[0] < 295.15 - 1.0).all(), "the zones start below the setpoint handed"
    assert (heat[:4] > 0).all() and min(gas[:4]) > 1e6, "every zone's unit heated"
    np.testing.assert_allclose(airs[3:5], 295.15, atol=0.3, err_msg="to the setpoint, and held it")
    assert (heat[4] == 0).all() and max(gas[4:]) == 0, "handed 15 C: the coils stop"
    assert (airs[5:] < airs[4]).all() and (airs[5:] > 288.15 - 0.3).all(), "the zones cool, to 15 C at most"
    # what acted is reported: the convector flow whose heat (the emitter model at the period's first air) the HVAC delivered, up to the maximum
    from dmpc.model.physics import effectiveness_heat

    for k, outcome in enumerate(outcomes):
        for r, rid in enumerate(ROOMS):
            convector = scenario.room(rid).convector
            flow = outcome.applied_inputs[r, INPUT.convector_mass_flow_kg_s]
            assert 0.0 <= flow <= convector.mass_flow_max_kg_s
            modelled_W = float(effectiveness_heat(flow, convector.supply_temperature_K, airs[k, r], convector.ua_W_K))
            delivered_W = heat[k, r] / 900.0
            if flow < convector.mass_flow_max_kg_s:
                assert modelled_W == pytest.approx(delivered_W, rel=1e-6, abs=1e-6), (k, rid)
            else:
                assert delivered_W >= modelled_W, (k, rid)
    assert (outcomes[4].applied_inputs[:, INPUT.convector_mass_flow_kg_s] == 0.0).all(), "handed 15 C: no heat, no flow, whatever was planned"


def test_a_setpoint_actuator_in_another_unit_or_also_held_is_refused_naming_the_field():
    from dmpc.plant.energyplus import check_energyplus

    data = setpoint_office()
    settings = data["plant"]["energyplus"]
    settings["rooms"]["p2"]["convector_setpoint"] = {"component_type": "Unitary HVAC", "control_type": "Sensible Load Request", "key": "PSZ-AC:3_HeatPump"}
    settings["constant_actuators"].append({"component_type": "Zone Temperature Control", "control_type": "Heating Setpoint", "key": "core_zn", "value": 30.0})
    with pytest.raises(ScenarioError) as error:
        check_energyplus(scenario_of(data), steps=1)
    assert error.value.problems == [
        "plant.energyplus.rooms.p2.convector_setpoint: 'Unitary HVAC' / 'Sensible Load Request' is in W; the mapping says C",
        f"plant.energyplus.constant_actuators[{len(settings['constant_actuators']) - 1}]: 'Zone Temperature Control' / 'Heating Setpoint' / 'core_zn' "
        "is plant.energyplus.rooms.core.convector_setpoint's, set every step: hold it or map it, not both",
    ]
    both = office()
    both["plant"]["energyplus"]["rooms"]["p1"]["convector_setpoint"] = setpoint_office()["plant"]["energyplus"]["rooms"]["p1"]["convector_setpoint"]
    with pytest.raises(ScenarioError, match=r"plant\.energyplus\.rooms\.p1.*convector_heat and convector_setpoint both take the convector: map one"):
        scenario_of(both)


@pytest.mark.multiprocess
def test_distributed_mpc_runs_on_energyplus_through_the_zones_setpoints_over_the_bus(tmp_path):
    """Five zone agents, the coordinator and an EnergyPlus plant whose zones' heating setpoints are
    handed the air each agent planned for the step's end (PlantTrigger.planned_air_K), from 6 a.m.:
    every room under its agent, each step's recorded trigger carries the plan, and the heat is what the
    IDF's heat pumps delivered."""
    scenario_file = tmp_path / "office.json"
    scenario_file.write_text(json.dumps(setpoint_office(start="2023-01-09T06:00:00")))
    out, steps = tmp_path / "run", 3
    proc = subprocess.run(
        [sys.executable, "-m", "dmpc.cli", "run", str(scenario_file), "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    logs = "".join(f"\n--- {log.name}\n{log.read_text()[-2000:]}" for log in sorted((out / "logs").glob("*.log")))
    assert proc.returncode == 0, proc.stderr[-3000:] + logs
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps and kpis["zones"] == 5 and kpis["solver_failures"] == 0
    timeseries = pd.read_csv(out / "timeseries.csv")
    assert (timeseries[[f"{r}.fallback" for r in ROOMS]] == 0).all().all(), "every room under its agent"
    record = read_record(out / "record.msgpack")
    triggers = {m.step: m for m in record.messages() if m.kind == "plant_trigger"}
    assert sorted(triggers) == list(range(steps))
    for step, trigger in triggers.items():
        assert sorted(trigger.planned_air_K) == sorted(ROOMS), "every agent's plan went to its zone's setpoint"
        for rid in ROOMS:
            assert timeseries.at[step, f"{rid}.predicted_air_temperature_K"] == pytest.approx(trigger.planned_air_K[rid])
    # 6 a.m.: the occupied band (21.1 C) begins; the agents plan the zones up and the heat pumps heat to their plans
    assert kpis["energy_kJ_by_source"]["convector"] > 0
    assert (timeseries[[f"{r}.heat_convector_W" for r in ROOMS]].sum() > 0).all()
    assert processes_mentioning(str(out)) == []
