"""An FMU as the plant (plant/fmu.py): a test FMU built here with pythonfmu from the project's own
BuildingSimulator (tests/fmu_building_slave.py) for three rooms of the reference building, simulated
through FMPy."""

from __future__ import annotations

import json
import logging
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from processes import processes_mentioning

from dmpc.records.record import read_record

from dmpc.model.physics import DISTURBANCE, DISTURBANCE_NAMES, HEAT_CATEGORIES, INPUT, INPUT_NAMES, BuildingPhysics, air_node, door_series_name
from dmpc.plant.simulator import BuildingSimulator
from dmpc.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict

THREE_ROOMS = ("room1", "room2", "room3")


def three_rooms(reference) -> dict:
    """Three rooms of the reference building, two doors, one CCA circuit, short horizons."""
    data = reference.model_dump(mode="json")
    data["name"] = "three_rooms"
    data["rooms"] = [r for r in data["rooms"] if r["id"] in THREE_ROOMS]
    data["couplings"] = [c for c in data["couplings"] if set(c["rooms"]) <= set(THREE_ROOMS)]
    data["cca_circuits"] = [{**data["cca_circuits"][0], "rooms": list(THREE_ROOMS)}]
    data["horizon_steps"] = 8
    return data


def fmu_table(nominal: dict, **settings) -> dict:
    """The [plant] table mapping the test FMU's variables (fmu_building_slave's names) to the rooms."""
    rooms = {}
    for room in nominal["rooms"]:
        rid = room["id"]
        rooms[rid] = {
            "air_temperature_K": f"{rid}_T_air",
            "inputs": {name: f"{rid}_{name}" for name in INPUT_NAMES},
            "disturbances": {"facade_irradiance_W_m2": f"{rid}_irradiance", "occupants": f"{rid}_occupants"},
            "heat_outputs": {category: f"{rid}_Q_{category}" for category in HEAT_CATEGORIES},
        }
    doors = {door_series_name(c["rooms"]): f"door_{i}" for i, c in enumerate(nominal["couplings"]) if c.get("door")}
    return {"kind": "fmu", "fmu": {"file": "building.fmu", "rooms": rooms, "outdoor_temperature_K": "T_out", "doors": doors, **settings}}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(directory, nominal scenario data): the test FMU built in a fresh directory beside a scenario.json."""
    fmu_builder = pytest.importorskip("pythonfmu.builder", reason="pythonfmu is not installed (pip install '.[fmu]'): the test FMU cannot be built")
    pytest.importorskip("fmpy", reason="FMPy is not installed (pip install '.[fmu]')")
    from pathlib import Path

    directory = tmp_path_factory.mktemp("fmu")
    nominal = three_rooms(load_scenario("six_rooms"))
    resources = directory / "resources"
    resources.mkdir()
    (resources / "scenario.json").write_text(json.dumps(nominal))
    slave = Path(__file__).parent / "fmu_building_slave.py"
    try:
        fmu_builder.FmuBuilder.build_FMU(slave, dest=directory / "building.fmu", project_files=[resources / "scenario.json"])
    except Exception as exc:  # pythonfmu without its linux64 binary, or without an importable dmpc
        pytest.skip(f"the test FMU cannot be built with pythonfmu: {exc}")
    return directory, nominal


def fmu_scenario(built, **settings):
    directory, nominal = built
    return scenario_from_dict({**nominal, "plant": fmu_table(nominal, **settings)}, source="three_rooms.json", source_dir=str(directory))


def a_cold_period(scenario):
    """Inputs and disturbances of one period: convectors and CCA on, blinds half down, light, people, a low sun."""
    rooms = len(scenario.rooms)
    inputs = np.zeros((rooms, len(INPUT_NAMES)))
    inputs[:, INPUT.convector_mass_flow_kg_s] = [0.02, 0.05, 0.0]
    inputs[:, INPUT.cca_mass_flow_kg_s] = 0.04
    inputs[:, INPUT.blind_position] = 0.5
    inputs[:, INPUT.slat_angle_deg] = 30.0
    inputs[:, INPUT.artificial_illuminance_lux] = [300.0, 0.0, 500.0]
    disturbances = np.zeros((rooms, len(DISTURBANCE_NAMES)))
    disturbances[:, DISTURBANCE.outdoor_temperature_K] = 270.0
    disturbances[:, DISTURBANCE.facade_irradiance_W_m2] = 120.0
    disturbances[:, DISTURBANCE.occupants] = [2, 0, 1]
    doors = np.array([1.0 if c.door is not None else 0.0 for c in scenario.couplings])
    return inputs, disturbances, doors, np.full(rooms, 293.0), np.full(rooms, 295.5)


def test_the_fmu_plant_reproduces_the_builtin_plant(built):
    from dmpc.plant.fmu import FmuBuilding

    scenario = fmu_scenario(built)
    physics = BuildingPhysics(scenario)
    simulator = BuildingSimulator(physics, scenario.sampling_s)
    fmu = FmuBuilding(scenario, physics)
    try:
        state = simulator.initial_state
        np.testing.assert_array_equal(fmu.air_temperature_K, [state[physics.building_model.index(air_node(r))] for r in scenario.room_ids])
        inputs, disturbances, doors, lower, upper = a_cold_period(scenario)
        for step in range(2):
            truth = simulator.step(state, inputs, disturbances, doors, lower, upper)
            outcome = fmu.step(step, inputs, disturbances, doors, lower, upper)
            previous_air = np.array([state[physics.building_model.index(air_node(r))] for r in scenario.room_ids])
            state = truth.state
            air = np.array([state[physics.building_model.index(air_node(r))] for r in scenario.room_ids])
            np.testing.assert_allclose(outcome.air_temperature_K, air, rtol=0, atol=1e-9)
            np.testing.assert_allclose(outcome.heat_J, truth.heat_J, rtol=1e-9, atol=1e-6)
            np.testing.assert_array_equal(outcome.applied_inputs, inputs)
        # one communication step: the trapezoid over the period's two ends
        violation = np.maximum(0.0, lower - np.array([previous_air, air])).sum(axis=0) + np.maximum(0.0, np.array([previous_air, air]) - upper).sum(axis=0)
        np.testing.assert_allclose(outcome.discomfort_Kh, 0.5 * violation * scenario.sampling_s / 3600.0, rtol=1e-12)
        with pytest.raises(RuntimeError, match="is at step 2 and cannot simulate step 0"):
            fmu.step(0, inputs, disturbances, doors, lower, upper)
    finally:
        fmu.close()
    # 60 s communication steps: the trapezoid over 16 points a period approaches the exact integral of the violation
    assert (truth.discomfort_Kh > 1e-4).any(), "a room leaves the band in the second period: the discomfort is tested on something"
    fine = FmuBuilding(fmu_scenario(built, communication_step_s=60.0), physics)
    try:
        fine.step(0, inputs, disturbances, doors, lower, upper)
        outcome = fine.step(1, inputs, disturbances, doors, lower, upper)
    finally:
        fine.close()
    np.testing.assert_allclose(outcome.discomfort_Kh, truth.discomfort_Kh, rtol=0.05, atol=1e-6)


def test_heat_the_fmu_does_not_report_comes_from_the_emitter_model_or_is_left_out(built):
    from dmpc.plant.fmu import FmuBuilding

    full = fmu_scenario(built)
    directory, nominal = built
    table = fmu_table(nominal, communication_step_s=300.0)
    for room in table["fmu"]["rooms"].values():
        del room["heat_outputs"]
    del table["fmu"]["rooms"]["room3"]["inputs"]["blind_position"]  # an FMU without room3's blinds
    bare = scenario_from_dict({**nominal, "plant": table}, source="three_rooms.json", source_dir=str(directory))
    inputs, disturbances, doors, lower, upper = a_cold_period(full)
    reported = FmuBuilding(full, BuildingPhysics(full))
    try:
        truth = reported.step(0, inputs, disturbances, doors, lower, upper)
    finally:
        reported.close()
    computed = FmuBuilding(bare, BuildingPhysics(bare))
    try:
        assert computed.communication_steps == 3
        outcome = computed.step(0, inputs, disturbances, doors, lower, upper)
    finally:
        computed.close()
    assert outcome.applied_inputs[2, INPUT.blind_position] == 0.0 and outcome.applied_inputs[0, INPUT.blind_position] == 0.5
    light, convector, cca = (HEAT_CATEGORIES.index(c) for c in ("light", "convector", "cca"))
    np.testing.assert_allclose(outcome.heat_J[:, light], truth.heat_J[:, light], rtol=1e-12)
    np.testing.assert_allclose(outcome.heat_J[:, convector], truth.heat_J[:, convector], rtol=0.02)
    # at the air temperature instead of the core's (which the FMU does not give): an approximation, within 10 % here
    np.testing.assert_allclose(outcome.heat_J[:, cca], truth.heat_J[:, cca], rtol=0.1)
    assert not np.allclose(outcome.heat_J[:, cca], truth.heat_J[:, cca], rtol=1e-3), "computed, not read from the FMU"
    assert np.isnan(outcome.heat_J[:, HEAT_CATEGORIES.index("solar")]).all()


def test_an_fmu_whose_variables_do_not_match_the_mapping_is_refused_naming_the_variable(built):
    from dmpc.plant.fmu import check_fmu

    directory, nominal = built
    table = fmu_table(nominal)
    table["fmu"]["rooms"]["room2"]["inputs"]["cca_mass_flow_kg_s"] = "room2_cca_flow"
    table["fmu"]["rooms"]["room1"]["heat_outputs"]["convector"] = "room1_T_out"
    with pytest.raises(ScenarioError) as error:
        check_fmu(scenario_from_dict({**nominal, "plant": table}, source="three_rooms.json", source_dir=str(directory)))
    problems = error.value.problems
    assert any(
        line.startswith("plant.fmu.rooms.room2.inputs.cca_mass_flow_kg_s: building.fmu has no variable 'room2_cca_flow' (its inputs: ") for line in problems
    ), problems
    assert any(line.startswith("plant.fmu.rooms.room1.heat_outputs.convector: building.fmu has no variable 'room1_T_out'") for line in problems), problems
    table = fmu_table(nominal)
    table["fmu"]["rooms"]["room1"]["air_temperature_K"] = "room1_convector_mass_flow_kg_s"
    with pytest.raises(ScenarioError, match="air_temperature_K: building.fmu's variable 'room1_convector_mass_flow_kg_s' is a Real input; the mapping needs"):
        check_fmu(scenario_from_dict({**nominal, "plant": table}, source="three_rooms.json", source_dir=str(directory)))
    missing = fmu_table(nominal)
    missing["fmu"]["file"] = "elsewhere.fmu"
    with pytest.raises(ScenarioError, match="plant.fmu.file: .*elsewhere.fmu' not found"):
        check_fmu(scenario_from_dict({**nominal, "plant": missing}, source="three_rooms.json", source_dir=str(directory)))


def test_a_mapping_that_does_not_match_is_refused_by_dmpc_check_in_one_line(built, tmp_path):
    directory, nominal = built
    table = fmu_table(nominal)
    table["fmu"]["rooms"]["room3"]["air_temperature_K"] = "room3_air"
    scenario_file = directory / "mismatched.json"
    scenario_file.write_text(json.dumps({**nominal, "plant": table}))
    checked = subprocess.run([sys.executable, "-m", "dmpc.cli", "check", str(scenario_file)], capture_output=True, text=True, timeout=120)
    assert checked.returncode == 2, checked.stderr
    lines = checked.stderr.strip().splitlines()
    assert len(lines) == 1 and "plant.fmu.rooms.room3.air_temperature_K: building.fmu has no variable 'room3_air' (its outputs: " in lines[0], lines


def test_the_in_process_closed_loop_refuses_an_fmu_plant(built):
    from dmpc.coordinator.closed_loop import run_closed_loop

    with pytest.raises(ValueError, match="plant.kind: the in-process closed loop simulates the scenario's own model; run an FMU plant on the bus"):
        run_closed_loop(fmu_scenario(built), "rule-based", steps=1)


@pytest.mark.multiprocess
def test_distributed_mpc_runs_on_the_fmu_plant_over_the_bus(built, tmp_path):
    """Three zone agents, the coordinator and a plant process simulating the FMU, over a real Zenoh
    bus: the zones estimate their states from the measured air alone, the KPIs come from the FMU's outputs."""
    directory, nominal = built
    scenario_file = directory / "three_rooms.json"
    scenario_file.write_text(json.dumps({**nominal, "plant": fmu_table(nominal, communication_step_s=300.0)}))
    out = tmp_path / "run"
    steps = 3
    proc = subprocess.run(
        [sys.executable, "-m", "dmpc.cli", "run", str(scenario_file), "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    logs = "".join(f"\n--- {log.name}\n{log.read_text()[-2000:]}" for log in sorted((out / "logs").glob("*.log")))
    assert proc.returncode == 0, proc.stderr[-3000:] + logs
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps and kpis["zones"] == 3 and kpis["solver_failures"] == 0
    assert kpis["energy_kJ"] > 0 and np.isfinite(kpis["discomfort_Kh"])
    timeseries = pd.read_csv(out / "timeseries.csv")
    assert (timeseries[[f"{r}.fallback" for r in THREE_ROOMS]] == 0).all().all(), "every room under its agent"
    record = read_record(out / "record.msgpack")
    measurements = [m for m in record.messages() if m.kind == "plant_measurement"]
    assert len(measurements) == steps and all(room.state_K is None for m in measurements for room in m.rooms.values()), "an FMU has no node states"
    for m in measurements:
        for rid, room in m.rooms.items():
            assert timeseries.at[m.step, f"{rid}.air_temperature_K"] == room.air_temperature_K
            assert timeseries.at[m.step, f"{rid}.heat_convector_W"] == pytest.approx(room.heat_flows_W["convector"])
    assert processes_mentioning(str(out)) == []


def dmpc_cli(*args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dmpc.cli", *args], capture_output=True, text=True, timeout=timeout_s)


def run_logs(out) -> str:
    """The tails of a run directory's process logs, for a failed assertion's message."""
    return "".join(f"\n--- {log.name}\n{log.read_text()[-2000:]}" for log in sorted(out.glob("**/logs/*.log")))


@pytest.mark.multiprocess
def test_the_rule_based_baseline_runs_on_the_fmu_plant_over_the_bus_as_on_the_builtin_plant(built, tmp_path):
    """`dmpc run --strategy rule-based` on an FMU plant: the coordinator decides for every room from the
    plant process's signals, no zone process starts. The test FMU is the built-in model, so the air,
    the inputs and the heat are the in-process rule-based run's on the built-in plant."""
    from dmpc.coordinator.closed_loop import run_closed_loop

    directory, nominal = built
    scenario_file = directory / "three_rooms_rule_based.json"
    scenario_file.write_text(json.dumps({**nominal, "plant": fmu_table(nominal)}))
    out, steps = tmp_path / "run", 4
    proc = dmpc_cli("run", str(scenario_file), "--strategy", "rule-based", "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots")
    assert proc.returncode == 0, proc.stderr[-3000:] + run_logs(out)
    assert sorted(log.name for log in (out / "logs").glob("*.log")) == ["plant.log"], "no zone processes for the baseline"
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["strategy"] == "rule-based" and kpis["processes"] == "multiprocess" and kpis["steps"] == steps
    timeseries = pd.read_csv(out / "timeseries.csv")
    assert (timeseries[[f"{r}.fallback" for r in THREE_ROOMS]] == 0).all().all(), "every room under the coordinator's controller, not the plant's fallback"
    builtin = run_closed_loop(scenario_from_dict(nominal), "rule-based", steps=steps).timeseries
    for rid in THREE_ROOMS:
        for column in ("air_temperature_K", "convector_mass_flow_kg_s", "cca_mass_flow_kg_s", "heat_convector_W", "heat_cca_W"):
            np.testing.assert_allclose(timeseries[f"{rid}.{column}"], builtin[f"{rid}.{column}"], rtol=1e-9, atol=1e-9, err_msg=f"{rid}.{column}")
    assert timeseries[[f"{r}.convector_mass_flow_kg_s" for r in THREE_ROOMS]].to_numpy().max() > 0, "the baseline heated: the comparison is of something"
    assert processes_mentioning(str(out)) == []


@pytest.mark.multiprocess
def test_dmpc_compare_runs_the_baseline_and_distributed_mpc_on_an_fmu_plant(model_exchange_fmu, tmp_path):
    """`dmpc compare` on a model-exchange FMU, its heater enabled by a Boolean flag and its convector run
    through a valve position: each strategy over the bus (its own plant process), one comparison with
    both strategies' KPIs, each KPI the one its run directory's heat gives."""
    directory, data = model_exchange_fmu
    scenario_file = directory / "one_room_compare.json"
    table = room_me_table(communication_step_s=300.0)
    valve = {"variable": "room1_valve", "kind": "valve_position", "nominal_mass_flow_kg_s": ROOM_VALVE_NOMINAL_KG_S}
    table["fmu"]["rooms"]["room1"]["inputs"]["convector_mass_flow_kg_s"] = valve
    scenario_file.write_text(json.dumps({**data, "plant": table}))
    out, steps = tmp_path / "compare", 3
    proc = dmpc_cli(
        "compare", str(scenario_file), "--strategies", "rule-based,distributed", "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots"
    )
    assert proc.returncode == 0, proc.stderr[-3000:] + run_logs(out)
    ours = json.loads((out / "comparison.json").read_text())["ours"]
    assert list(ours) == ["rule-based", "distributed"]
    rows = [
        line.split("|")[1].strip()
        for line in (out / "comparison.md").read_text().splitlines()
        if line.startswith("| rule-based") or line.startswith("| distributed")
    ]
    assert rows[:2] == ["rule-based", "distributed"]
    for strategy, kpis in ours.items():
        assert kpis["strategy"] == strategy and kpis["steps"] == steps and kpis["processes"] == "multiprocess", kpis
        assert kpis == json.loads((out / strategy / "kpis.json").read_text())
        timeseries = pd.read_csv(out / strategy / "timeseries.csv")
        heat_kJ = timeseries["room1.heat_convector_W"].clip(lower=0).sum() * 900.0 / 1000.0
        assert kpis["energy_kJ_by_source"]["convector"] == pytest.approx(heat_kJ, rel=1e-9) and heat_kJ > 0
        measured = {
            m.step: m.rooms["room1"].heat_flows_W["convector"]
            for m in read_record(out / strategy / "record.msgpack").messages()
            if m.kind == "plant_measurement"
        }
        assert sorted(measured) == list(range(steps)) and timeseries["room1.heat_convector_W"].tolist() == pytest.approx([measured[s] for s in range(steps)])
    assert (out / "distributed" / "logs" / "zone-room1.log").exists() and not (out / "rule-based" / "logs" / "zone-room1.log").exists()
    assert processes_mentioning(str(out)) == []


# -- a model-exchange FMU, as Modelica tools export them: compiled here from tests/fmu_room_model_exchange.c --

ROOM_ME_DESCRIPTION = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="room" guid="{dmpc-test-room-me}" numberOfEventIndicators="0" variableNamingConvention="flat">
  <ModelExchange modelIdentifier="room"/>
  <UnitDefinitions>
    <Unit name="K"><BaseUnit K="1"/></Unit>
    <Unit name="K/s"><BaseUnit K="1" s="-1"/></Unit>
    <Unit name="kg/s"><BaseUnit kg="1" s="-1"/></Unit>
    <Unit name="W"><BaseUnit kg="1" m="2" s="-3"/></Unit>
    <Unit name="Pa"><BaseUnit kg="1" m="-1" s="-2"/></Unit>
    <Unit name="1"/>
  </UnitDefinitions>
  <ModelVariables>
    <ScalarVariable name="room1_T_air" valueReference="0" causality="output" variability="continuous" initial="exact">
      <Real unit="K" start="293.15"/></ScalarVariable>
    <ScalarVariable name="der(room1_T_air)" valueReference="1" causality="local" variability="continuous"><Real unit="K/s" derivative="1"/></ScalarVariable>
    <ScalarVariable name="room1_m_flow" valueReference="2" causality="input" variability="continuous"><Real unit="kg/s" start="0"/></ScalarVariable>
    <ScalarVariable name="T_out" valueReference="3" causality="input" variability="continuous"><Real unit="K" start="273.15"/></ScalarVariable>
    <ScalarVariable name="room1_Q_conv" valueReference="4" causality="output" variability="continuous"><Real unit="W"/></ScalarVariable>
    <ScalarVariable name="weaBus.pAtm" valueReference="5" causality="local" variability="constant" initial="approx">
      <Real unit="Pa" start="101325"/></ScalarVariable>
    <ScalarVariable name="heater_enabled" valueReference="0" causality="input" variability="discrete"><Boolean start="false"/></ScalarVariable>
    <ScalarVariable name="room1_Q_heater" valueReference="6" causality="input" variability="continuous"><Real unit="W" start="0"/></ScalarVariable>
    <ScalarVariable name="room1_valve" valueReference="7" causality="input" variability="continuous"><Real unit="1" start="0"/></ScalarVariable>
    <ScalarVariable name="room1_T_set" valueReference="8" causality="input" variability="continuous"><Real unit="K" start="0"/></ScalarVariable>
    <ScalarVariable name="weaBus_TDryBul" valueReference="9" causality="output" variability="continuous"><Real unit="K"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="1"/><Unknown index="5"/><Unknown index="11"/></Outputs>
    <Derivatives><Unknown index="2"/></Derivatives>
  </ModelStructure>
</fmiModelDescription>
"""
"""The test FMU's model description: one continuous state, a Boolean enable flag, declared units,
a heater's heat input (W), a valve position (its convector's flow at 1: ROOM_VALVE_NOMINAL_KG_S), a
thermostat's setpoint (its heater ROOM_LOCAL_GAIN_W_K per K below it, at most ROOM_LOCAL_MAX_W), its own
weather's outdoor temperature (weaBus_TDryBul: room_own_outdoor_K(), until T_out is first set), and
(weaBus.pAtm) the causality/variability/initial combination FMPy's strict validation rejects."""
ROOM_C_J_K, ROOM_UA_W_K, ROOM_SUPPLY_K, ROOM_CONVECTOR_UA_W_K, CP_WATER, ROOM_VALVE_NOMINAL_KG_S = 2.0e6, 100.0, 323.15, 40.0, 4186.0, 0.05
ROOM_LOCAL_GAIN_W_K, ROOM_LOCAL_MAX_W = 2000.0, 3000.0
"""fmu_room_model_exchange.c's constants (its UA doubles at its time event, 1350 s)."""
ROOM_OUTDOOR_K = 268.15
"""The outdoor temperature the model-exchange tests hold, K."""


def room_own_outdoor_K(t_s):
    """The test FMU's own weather at FMU time ``t_s``, K (fmu_room_model_exchange.c's OWN_MEAN_K, OWN_SWING_K)."""
    return 268.15 + 5.0 * np.sin(2.0 * np.pi * np.asarray(t_s, float) / 86400.0)


@pytest.fixture(scope="module")
def model_exchange_fmu(tmp_path_factory):
    """(directory, one-room scenario data): the model-exchange FMU compiled with gcc against FMPy's FMI 2.0 headers."""
    import shutil
    import zipfile
    from pathlib import Path

    fmpy = pytest.importorskip("fmpy", reason="FMPy is not installed (pip install '.[fmu]')")
    if shutil.which("gcc") is None:
        pytest.skip("no gcc to compile the model-exchange test FMU")
    directory = tmp_path_factory.mktemp("fmu_me")
    library = directory / "room.so"
    headers = Path(fmpy.__file__).parent / "c-code"
    source = Path(__file__).parent / "fmu_room_model_exchange.c"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O1", f"-I{headers}", "-o", str(library), str(source), "-lm"], check=True, capture_output=True, timeout=120)
    with zipfile.ZipFile(directory / "room.fmu", "w") as fmu:
        fmu.writestr("modelDescription.xml", ROOM_ME_DESCRIPTION)
        fmu.write(library, "binaries/linux64/room.so")
    data = load_scenario("six_rooms").model_dump(mode="json")
    data["name"] = "one_room"
    data["rooms"] = [r for r in data["rooms"] if r["id"] == "room1"]
    data["couplings"] = []
    data["cca_circuits"] = [{**data["cca_circuits"][0], "rooms": ["room1"]}]
    data["horizon_steps"] = 8
    return directory, data


def room_me_table(**settings) -> dict:
    room = {"air_temperature_K": "room1_T_air", "inputs": {"convector_mass_flow_kg_s": "room1_m_flow"}, "heat_outputs": {"convector": "room1_Q_conv"}}
    fmu = {"file": "room.fmu", "rooms": {"room1": room}, "outdoor_temperature_K": "T_out", "constant_inputs": {"heater_enabled": True}, **settings}
    return {"kind": "fmu", "fmu": fmu}


def me_scenario(model_exchange_fmu, table: dict):
    directory, data = model_exchange_fmu
    return scenario_from_dict({**data, "plant": table}, source="one_room.json", source_dir=str(directory))


def relax(T0: float, flow: float, ua_W_K: float, duration_s: float) -> tuple[float, float]:
    """The test FMU's room over ``duration_s`` with the flow held: (end temperature K, convector heat J).
    C dT/dt = UA (T_out - T) + k (T_supply - T), k = m cp (1 - exp(-UA_conv / (m cp))): T relaxes exponentially."""
    k = flow * CP_WATER * (1.0 - np.exp(-ROOM_CONVECTOR_UA_W_K / (flow * CP_WATER))) if flow > 0 else 0.0
    final = (ua_W_K * ROOM_OUTDOOR_K + k * ROOM_SUPPLY_K) / (ua_W_K + k)
    tau = ROOM_C_J_K / (ua_W_K + k)
    decay = np.exp(-duration_s / tau)
    heat_J = k * (ROOM_SUPPLY_K - final) * duration_s + k * (T0 - final) * tau * (decay - 1.0)
    return final + (T0 - final) * decay, heat_J


def test_a_model_exchange_fmu_is_integrated_to_its_closed_form_across_its_time_event(model_exchange_fmu, caplog):
    """Three periods with the flow held in each; in the second, at 1350 s, the FMU's time event
    doubles its UA: the plant must stop there for the FMU's event update to land on the closed form."""
    from dmpc.plant.fmu import FmuBuilding

    scenario = me_scenario(model_exchange_fmu, room_me_table(communication_step_s=60.0))
    with caplog.at_level(logging.WARNING, logger="dmpc.plant.fmu"):
        building = FmuBuilding(scenario, BuildingPhysics(scenario))
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and 'room.fmu: read without FMPy\'s strict validation, which rejects it: The combination causality="local"' in warnings[0]
    assert 'variable "weaBus.pAtm"' in warnings[0] and "more)" not in warnings[0], warnings
    assert building.interface == "model exchange"
    inputs = np.zeros((1, len(INPUT_NAMES)))
    disturbances = np.zeros((1, len(DISTURBANCE_NAMES)))
    disturbances[0, DISTURBANCE.outdoor_temperature_K] = ROOM_OUTDOOR_K
    T, dt = 293.15, scenario.sampling_s
    try:
        for step, flow in enumerate((0.0, 0.05, 0.02)):
            inputs[0, INPUT.convector_mass_flow_kg_s] = flow
            outcome = building.step(step, inputs, disturbances, np.zeros(0), np.full(1, 293.0), np.full(1, 295.5))
            if step == 1:  # 900-1350 s as built, 1350-1800 s with the window open
                without_event, _ = relax(T, flow, ROOM_UA_W_K, dt)
                T, first_J = relax(T, flow, ROOM_UA_W_K, 450.0)
                T, second_J = relax(T, flow, 2.0 * ROOM_UA_W_K, 450.0)
                heat_J = first_J + second_J
                assert abs(without_event - T) > 0.05, "the event makes a difference the tolerance below sees"
            else:
                T, heat_J = relax(T, flow, ROOM_UA_W_K * (2.0 if step == 2 else 1.0), dt)
            assert outcome.air_temperature_K[0] == pytest.approx(T, abs=1e-3)  # CVode at relative tolerance 1e-6 of a 300 K state
            # the heat output sampled at the 15 ends of the 60 s communication steps: within 0.5 % of the exact integral
            assert outcome.heat_J[0, HEAT_CATEGORIES.index("convector")] == pytest.approx(heat_J, rel=5e-3, abs=1e-6)
        assert outcome.heat_J[0, HEAT_CATEGORIES.index("convector")] > 1e5, "the heater ran: the Boolean constant input was set"
    finally:
        building.close()


def test_without_its_enable_flag_the_model_exchange_fmu_does_not_heat(model_exchange_fmu):
    from dmpc.plant.fmu import FmuBuilding

    scenario = me_scenario(model_exchange_fmu, room_me_table(constant_inputs={}))
    building = FmuBuilding(scenario, BuildingPhysics(scenario))
    try:
        inputs = np.zeros((1, len(INPUT_NAMES)))
        inputs[0, INPUT.convector_mass_flow_kg_s] = 0.05
        outcome = building.step(0, inputs, np.full((1, len(DISTURBANCE_NAMES)), 268.15), np.zeros(0), np.full(1, 293.0), np.full(1, 295.5))
    finally:
        building.close()
    assert outcome.heat_J[0, HEAT_CATEGORIES.index("convector")] == 0.0
    assert outcome.air_temperature_K[0] < 293.15


def test_a_unit_or_a_constant_that_does_not_match_the_fmu_is_refused_naming_it(model_exchange_fmu):
    from dmpc.plant.fmu import check_fmu

    table = room_me_table(temperature_unit="degC", constant_inputs={"heater_enabled": 1.0, "weaBus.pAtm": 9e4, "T_outdoor": 270.0})
    table["fmu"]["rooms"]["room1"]["inputs"]["cca_mass_flow_kg_s"] = "T_out"
    with pytest.raises(ScenarioError) as error:
        check_fmu(me_scenario(model_exchange_fmu, table))
    assert sorted(error.value.problems) == sorted(
        [
            "plant.fmu.outdoor_temperature_K: room.fmu's variable 'T_out' is in K; the mapping gives it in degC",
            "plant.fmu.rooms.room1.air_temperature_K: room.fmu's variable 'room1_T_air' is in K; the mapping gives it in degC",
            "plant.fmu.rooms.room1.inputs.cca_mass_flow_kg_s: room.fmu's variable 'T_out' is in K; the mapping gives it in kg/s",
            "plant.fmu.constant_inputs.heater_enabled: room.fmu's variable 'heater_enabled' is a Boolean; got 1.0",
            "plant.fmu.constant_inputs.weaBus.pAtm: room.fmu's variable 'weaBus.pAtm' is a local; only an input or a parameter can be set",
            "plant.fmu.constant_inputs.T_outdoor: room.fmu has no variable 'T_outdoor'",
        ]
    )


@pytest.mark.multiprocess
def test_distributed_mpc_runs_on_the_model_exchange_fmu_over_the_bus(model_exchange_fmu, tmp_path):
    """One zone agent, the coordinator and a plant process integrating the model-exchange FMU, over
    a real Zenoh bus, from a mapping alone: the heater's enable flag set from constant_inputs."""
    directory, data = model_exchange_fmu
    scenario_file = directory / "one_room.json"
    scenario_file.write_text(json.dumps({**data, "plant": room_me_table(communication_step_s=300.0)}))
    out = tmp_path / "run"
    steps = 3
    proc = subprocess.run(
        [sys.executable, "-m", "dmpc.cli", "run", str(scenario_file), "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    logs = "".join(f"\n--- {log.name}\n{log.read_text()[-2000:]}" for log in sorted((out / "logs").glob("*.log")))
    assert proc.returncode == 0, proc.stderr[-3000:] + logs
    assert "FMU plant room.fmu (model exchange)" in (out / "logs" / "plant.log").read_text()
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps and kpis["zones"] == 1 and kpis["solver_failures"] == 0
    timeseries = pd.read_csv(out / "timeseries.csv")
    assert (timeseries["room1.fallback"] == 0).all()
    record = read_record(out / "record.msgpack")
    measurements = [m for m in record.messages() if m.kind == "plant_measurement"]
    assert len(measurements) == steps
    for m in measurements:
        assert timeseries.at[m.step, "room1.air_temperature_K"] == m.rooms["room1"].air_temperature_K
        assert timeseries.at[m.step, "room1.heat_convector_W"] == pytest.approx(m.rooms["room1"].heat_flows_W["convector"])
    # each trigger carries the air the zone planned for the step's end (what a setpoint actuator hands on)
    triggers = {m.step: m for m in record.messages() if m.kind == "plant_trigger"}
    assert sorted(triggers) == list(range(steps))
    assert [triggers[s].planned_air_K["room1"] for s in range(steps)] == pytest.approx(timeseries["room1.predicted_air_temperature_K"].tolist(), abs=1e-9)
    assert processes_mentioning(str(out)) == []


def one_period(building, flow: float, step: int):
    inputs = np.zeros((1, len(INPUT_NAMES)))
    inputs[0, INPUT.convector_mass_flow_kg_s] = flow
    disturbances = np.zeros((1, len(DISTURBANCE_NAMES)))
    disturbances[0, DISTURBANCE.outdoor_temperature_K] = ROOM_OUTDOOR_K
    return building.step(step, inputs, disturbances, np.zeros(0), np.full(1, 293.0), np.full(1, 295.5))


def with_convector_actuator(actuator, heat_output: bool = True, **settings) -> dict:
    table = room_me_table(communication_step_s=60.0, **settings)
    table["fmu"]["rooms"]["room1"]["inputs"]["convector_mass_flow_kg_s"] = actuator
    if not heat_output:
        del table["fmu"]["rooms"]["room1"]["heat_outputs"]
    return table


def test_a_valve_position_actuator_gets_the_flow_over_its_nominal_flow(model_exchange_fmu):
    """The test FMU's valve runs its convector at position x nominal flow: the room under the valve
    mapping is the room under the mass-flow mapping, a flow above the nominal one a fully open valve."""
    from dmpc.plant.fmu import FmuBuilding

    valve = {"variable": "room1_valve", "kind": "valve_position", "nominal_mass_flow_kg_s": ROOM_VALVE_NOMINAL_KG_S}
    by_valve = FmuBuilding(me_scenario(model_exchange_fmu, with_convector_actuator(valve)), None)
    by_flow = FmuBuilding(me_scenario(model_exchange_fmu, with_convector_actuator("room1_m_flow")), None)
    try:
        for step, (flow, opened) in enumerate(((0.02, 0.02), (0.08, ROOM_VALVE_NOMINAL_KG_S))):
            valved, flowed = one_period(by_valve, flow, step), one_period(by_flow, opened, step)
            assert valved.air_temperature_K[0] == pytest.approx(flowed.air_temperature_K[0], abs=1e-6)
            assert valved.heat_J[0, HEAT_CATEGORIES.index("convector")] == pytest.approx(flowed.heat_J[0, HEAT_CATEGORIES.index("convector")], rel=1e-6)
            assert valved.applied_inputs[0, INPUT.convector_mass_flow_kg_s] == flow, "the measurement reports the controller's flow"
            assert by_valve._fmu.getReal([7]) == [pytest.approx(min(flow / ROOM_VALVE_NOMINAL_KG_S, 1.0))]
    finally:
        by_valve.close()
        by_flow.close()


def test_a_heat_actuator_gets_the_emitter_models_heat_at_the_room_air(model_exchange_fmu):
    """An electric heater's input in W: the heat the scenario's convector would give for the planned
    flow at the room's air temperature; the room relaxes to its closed form and reports that heat."""
    from dmpc.model.physics import effectiveness_heat
    from dmpc.plant.fmu import FmuBuilding

    scenario = me_scenario(model_exchange_fmu, with_convector_actuator({"variable": "room1_Q_heater", "kind": "heat"}, heat_output=False))
    convector = scenario.room("room1").convector
    heat_W = float(effectiveness_heat(0.02, convector.supply_temperature_K, 293.15, convector.ua_W_K))
    building = FmuBuilding(scenario, None)
    try:
        outcome = one_period(building, 0.02, 0)
        assert building._fmu.getReal([6]) == [pytest.approx(heat_W)] and building._fmu.getReal([2]) == [0.0], "the heater, not the water flow"
    finally:
        building.close()
    final_K = ROOM_OUTDOOR_K + heat_W / ROOM_UA_W_K
    expected_K = final_K + (293.15 - final_K) * np.exp(-ROOM_UA_W_K * scenario.sampling_s / ROOM_C_J_K)
    assert outcome.air_temperature_K[0] == pytest.approx(expected_K, abs=1e-3) and heat_W > 100.0
    assert outcome.heat_J[0, HEAT_CATEGORIES.index("convector")] == pytest.approx(heat_W * scenario.sampling_s, rel=1e-12)


def test_an_actuator_whose_unit_or_kind_does_not_fit_is_refused_naming_it(model_exchange_fmu):
    from dmpc.plant.fmu import check_fmu

    table = with_convector_actuator({"variable": "room1_m_flow", "kind": "valve_position"})
    table["fmu"]["rooms"]["room1"]["inputs"]["cca_mass_flow_kg_s"] = {"variable": "room1_Q_heater", "kind": "heat", "unit": "kW", "scale": 0.001}
    with pytest.raises(ScenarioError) as error:
        check_fmu(me_scenario(model_exchange_fmu, table))
    assert sorted(error.value.problems) == [
        "plant.fmu.rooms.room1.inputs.cca_mass_flow_kg_s.variable: room.fmu's variable 'room1_Q_heater' is in W; the mapping gives it in kW",
        "plant.fmu.rooms.room1.inputs.convector_mass_flow_kg_s.variable: room.fmu's variable 'room1_m_flow' is in kg/s; the mapping gives it in 1",
    ]
    table = with_convector_actuator("room1_m_flow")
    table["fmu"]["rooms"]["room1"]["inputs"]["blind_position"] = {"variable": "room1_valve", "kind": "heat"}
    with pytest.raises(ScenarioError) as error:
        me_scenario(model_exchange_fmu, table)
    assert any("blind_position: an actuator of kind 'heat' takes an emitter's mass flow" in problem for problem in error.value.problems), error.value.problems


def test_a_setpoint_actuator_hands_the_planned_air_to_the_fmus_own_thermostat(model_exchange_fmu):
    """The plant hands the test FMU's thermostat the air its controller planned for the step's end,
    and a room under the fallback the baseline's set-point; the thermostat heats the room towards it."""
    from dmpc.messages import COORDINATOR_SENDER, PlantTrigger, new_incarnation
    from dmpc.plant.process import Plant

    table = with_convector_actuator({"variable": "room1_T_set", "kind": "setpoint"}, heat_output=False)
    plant = Plant(me_scenario(model_exchange_fmu, table), steps=2)
    incarnation = new_incarnation()
    plan = {name: 0.0 for name in INPUT_NAMES}
    try:
        first = PlantTrigger(
            sender=COORDINATOR_SENDER,
            incarnation=incarnation,
            step=0,
            iteration=0,
            zone_inputs={"room1": plan},
            cca_mass_flow_kg_s={},
            planned_air_K={"room1": 294.5},
        )
        rooms, _ = plant.simulate(first)
        assert plant.building._fmu.getReal([8]) == [pytest.approx(294.5)]
        assert 293.15 < rooms["room1"].air_temperature_K < 294.5, "the thermostat heats towards its setpoint; January's outdoors alone would cool the room"
        fallen_back = first.model_copy(update={"step": 1, "zone_inputs": {}, "fallback_zones": ["room1"]})
        plant.simulate(fallen_back)
        baseline = plant.fallback.setpoint_bound(plant.disturbances.comfort_lower_K[0], 1) + plant.scenario.baseline.setpoint_margin_K
        assert plant.building._fmu.getReal([8]) == [pytest.approx(baseline)]
    finally:
        plant.close()


def own_weather_table(**settings) -> dict:
    """The test FMU on its own weather: the scenario's outdoor temperature not handed to it, its own measured."""
    table = room_me_table(communication_step_s=60.0, **settings)
    table["fmu"]["outdoor_temperature_K"] = None
    table["fmu"]["outdoor_temperature_output"] = "weaBus_TDryBul"
    return table


def test_an_fmu_on_its_own_weather_is_measured_so_and_warmed_up_under_its_own_control(model_exchange_fmu):
    """The test FMU on its own weather, warmed up for an hour before the run: the run starts from the
    room the FMU left at its start time (the same FMU stepped through that hour from an earlier start);
    each step's measurement and signals carry the FMU's own outdoor temperature (the mean of its 15
    communication points), not the scenario's, which the forecasts keep."""
    from dmpc.messages import COORDINATOR_SENDER, PlantTrigger, new_incarnation
    from dmpc.plant.fmu import FmuBuilding
    from dmpc.plant.process import Plant

    start_s, warm_up_s = 18 * 3600.0, 3600.0
    plant = Plant(me_scenario(model_exchange_fmu, own_weather_table(start_time_s=start_s, warm_up_s=warm_up_s)), steps=2)
    reference = FmuBuilding(me_scenario(model_exchange_fmu, own_weather_table(start_time_s=start_s - warm_up_s)), None)
    try:
        assert plant.building.time_s == start_s
        for step in range(4):  # the hour as four periods with nothing set but the constants (0 is each input's start value)
            reference.step(step, np.zeros((1, len(INPUT_NAMES))), np.zeros((1, len(DISTURBANCE_NAMES))), np.zeros(0), np.full(1, 293.0), np.full(1, 295.5))
        warmed = float(plant.building.air_temperature_K[0])
        assert warmed == pytest.approx(float(reference.air_temperature_K[0]), abs=1e-3)  # CVode at relative tolerance 1e-6, reset where inputs are set
        assert warmed < 293.15 - 2.0, "the hour in the FMU's own cold weather cooled the room from its start value"
        trigger = PlantTrigger(
            sender=COORDINATOR_SENDER,
            incarnation=new_incarnation(),
            step=0,
            iteration=0,
            zone_inputs={"room1": dict.fromkeys(INPUT_NAMES, 0.0)},
            cca_mass_flow_kg_s={},
        )
        rooms, signals = plant.simulate(trigger)
        own = float(np.mean(room_own_outdoor_K(start_s + 60.0 * np.arange(1, 16))))
        assert rooms["room1"].disturbances["outdoor_temperature_K"] == pytest.approx(own, abs=1e-9)
        assert signals["room1"].disturbances["outdoor_temperature_K"] == pytest.approx(own, abs=1e-9)
        forecast = float(plant.disturbances.outdoor_temperature_K[0])
        assert abs(forecast - own) > 0.5, "the scenario's weather, which the forecasts keep, is another"
    finally:
        plant.close()
        reference.close()


def test_an_fmu_calendar_warm_up_or_weather_that_does_not_fit_is_refused_naming_it(model_exchange_fmu):
    _, data = model_exchange_fmu
    start = scenario_from_dict(data).start
    weekdays = ("Monday", "Tuesday", "Wednesday", "Thursday", "Friday", "Saturday", "Sunday")
    of_day = start.hour * 3600.0 + start.minute * 60.0
    # time 0 a week and a day before the start, at midnight: the FMU's calendar agrees with the scenario's
    agreeing = own_weather_table(time_zero_weekday=weekdays[(start.weekday() - 1) % 7], start_time_s=8 * 86400.0 + of_day)
    assert me_scenario(model_exchange_fmu, agreeing).plant.fmu.warm_up_s == 0.0
    wrong_day = own_weather_table(time_zero_weekday=weekdays[start.weekday()], start_time_s=8 * 86400.0 + of_day)
    with pytest.raises(ScenarioError) as error:
        me_scenario(model_exchange_fmu, wrong_day)
    assert error.value.problems == [
        f"plant.fmu.time_zero_weekday: the FMU's time 0 is a {weekdays[start.weekday()]}, so its start_time_s ({8 * 86400.0 + of_day:g} s) is a "
        f"{weekdays[(start.weekday() + 1) % 7]} at {start:%H:%M}; the scenario starts on a {weekdays[start.weekday()]} at {start:%H:%M} "
        f"({start:%Y-%m-%d}): set start_time_s to match"
    ]
    directory, _ = model_exchange_fmu
    scenario_file = directory / "one_room_wrong_day.json"
    scenario_file.write_text(json.dumps({**data, "plant": wrong_day}))
    checked = dmpc_cli("check", str(scenario_file))
    lines = checked.stderr.strip().splitlines()
    assert checked.returncode == 2 and len(lines) == 1 and "plant.fmu.time_zero_weekday: the FMU's time 0 is a" in lines[0], checked.stderr
    both = own_weather_table(warm_up_s=90.0)
    both["fmu"]["outdoor_temperature_K"] = "T_out"
    with pytest.raises(ScenarioError) as error:
        me_scenario(model_exchange_fmu, both)
    assert error.value.problems == [
        "plant.fmu.outdoor_temperature_output: the FMU has its own weather or takes the scenario's (outdoor_temperature_K), not both",
        "plant.fmu.warm_up_s: 90 s is not a multiple of the communication step (60 s)",
    ]
    from dmpc.plant.fmu import check_fmu

    unknown = own_weather_table()
    unknown["fmu"]["outdoor_temperature_output"] = "weaBus.TDryBul"
    with pytest.raises(ScenarioError) as error:
        check_fmu(me_scenario(model_exchange_fmu, unknown))
    assert error.value.problems[0].startswith("plant.fmu.outdoor_temperature_output: room.fmu has no variable 'weaBus.TDryBul' (its outputs: ")


@pytest.mark.multiprocess
def test_the_baseline_over_the_bus_on_an_fmu_with_its_own_weather_records_the_fmus_outdoor_temperature(model_exchange_fmu, tmp_path):
    """`dmpc run --strategy rule-based` on the test FMU with its own weather, calendar and an hour's
    warm-up: timeseries.csv, the record and ``dmpc inspect`` all give the outdoor temperature the FMU
    reported (its own weather's), not the scenario's, which the plant's forecasts keep."""
    from dmpc.plant.disturbances import disturbances_for
    from dmpc.records.inspection import inspect_record

    directory, data = model_exchange_fmu
    start = scenario_from_dict(data).start
    weekdays = ("Monday", "Tuesday", "Wednesday", "Thursday", "Friday", "Saturday", "Sunday")
    start_s = 7 * 86400.0 + start.hour * 3600.0 + start.minute * 60.0
    table = own_weather_table(time_zero_weekday=weekdays[start.weekday()], start_time_s=start_s, warm_up_s=3600.0)
    scenario_file = directory / "one_room_own_weather.json"
    scenario_file.write_text(json.dumps({**data, "plant": table}))
    out, steps = tmp_path / "run", 3
    proc = dmpc_cli("run", str(scenario_file), "--strategy", "rule-based", "--days", str(steps * 900 / 86400), "--out", str(out), "--no-plots")
    assert proc.returncode == 0, proc.stderr[-3000:] + run_logs(out)
    timeseries = pd.read_csv(out / "timeseries.csv")
    record = read_record(out / "record.msgpack")
    measured = {m.step: m.rooms["room1"].disturbances["outdoor_temperature_K"] for m in record.messages() if m.kind == "plant_measurement"}
    own = [float(np.mean(room_own_outdoor_K(start_s + 900.0 * step + 60.0 * np.arange(1, 16)))) for step in range(steps)]
    assert [measured[s] for s in range(steps)] == pytest.approx(own, abs=1e-9)
    assert timeseries["outdoor_temperature_K"].tolist() == pytest.approx(own, abs=1e-9)
    assert inspect_record(record).timeseries["outdoor_temperature_K"].tolist() == pytest.approx(own, abs=1e-9)
    scenario = scenario_from_dict({**data, "plant": table}, source_dir=str(directory))
    forecasts = [m.series["outdoor_temperature_K"][0] for m in record.messages() if m.kind == "plant_forecast"]
    assert forecasts == pytest.approx(list(disturbances_for(scenario, steps + 8).outdoor_temperature_K[:steps]), abs=1e-9)
    assert np.abs(np.array(forecasts) - own).min() > 0.5, "the two weathers differ: the test tells them apart"
    assert processes_mentioning(str(out)) == []


def test_two_emitters_share_one_rooms_convector_input(model_exchange_fmu):
    """One controller input on two of the test FMU's emitters: 60 % of the planned flow as a mass flow,
    40 % through the valve (the two feed the same convector): the room is the room of the one flow
    mapping; 30 % as the heater's heat (the emitter model's heat of the whole flow at the room's air,
    times 0.3) beside 70 % as the flow."""
    from dmpc.model.physics import effectiveness_heat
    from dmpc.plant.fmu import FmuBuilding, check_fmu

    valve = {"variable": "room1_valve", "kind": "valve_position", "nominal_mass_flow_kg_s": ROOM_VALVE_NOMINAL_KG_S, "share": 0.4}
    shared = [{"variable": "room1_m_flow", "share": 0.6}, valve]
    by_two = FmuBuilding(me_scenario(model_exchange_fmu, with_convector_actuator(shared)), None)
    by_one = FmuBuilding(me_scenario(model_exchange_fmu, with_convector_actuator("room1_m_flow")), None)
    try:
        for step, flow in enumerate((0.02, 0.04)):
            two, one = one_period(by_two, flow, step), one_period(by_one, flow, step)
            assert by_two._fmu.getReal([2, 7]) == [pytest.approx(0.6 * flow), pytest.approx(0.4 * flow / ROOM_VALVE_NOMINAL_KG_S)]
            assert two.air_temperature_K[0] == pytest.approx(one.air_temperature_K[0], abs=1e-6)
            assert two.heat_J[0, HEAT_CATEGORIES.index("convector")] == pytest.approx(one.heat_J[0, HEAT_CATEGORIES.index("convector")], rel=1e-6)
            assert two.applied_inputs[0, INPUT.convector_mass_flow_kg_s] == flow, "the measurement reports the controller's flow"
    finally:
        by_two.close()
        by_one.close()
    heater_and_flow = [{"variable": "room1_Q_heater", "kind": "heat", "share": 0.3}, {"variable": "room1_m_flow", "share": 0.7}]
    with pytest.raises(ScenarioError) as error:
        check_fmu(me_scenario(model_exchange_fmu, with_convector_actuator(heater_and_flow, heat_output=False)))
    assert error.value.problems == [
        "plant.fmu.rooms.room1.inputs.convector_mass_flow_kg_s: emitters handed heat and emitters handed a flow or value need the room's heat "
        "output mapped (heat_outputs.convector): the heat of the others is not known"
    ]
    scenario = me_scenario(model_exchange_fmu, with_convector_actuator(heater_and_flow))
    building = FmuBuilding(scenario, None)
    try:
        start_K = float(building.air_temperature_K[0])
        one_period(building, 0.03, 0)
        convector = scenario.room("room1").convector
        heat_W = float(effectiveness_heat(0.03, convector.supply_temperature_K, start_K, convector.ua_W_K))
        assert building._fmu.getReal([6, 2]) == [pytest.approx(0.3 * heat_W), pytest.approx(0.7 * 0.03)]
    finally:
        building.close()


@pytest.mark.parametrize(
    ("mapped", "problem"),
    [
        ([{"variable": "room1_m_flow", "share": 0.5}, {"variable": "room1_valve", "kind": "valve_position", "share": 0.4}], "shares sum to 0.9, not 1"),
        ([{"variable": "room1_m_flow", "share": 0.5}, {"variable": "room1_m_flow", "share": 0.5}], "a list is several emitters, each its own FMU variable"),
        ([{"variable": "room1_T_set", "kind": "setpoint", "share": 0.5}, {"variable": "room1_m_flow", "share": 0.5}], "a setpoint is not shared out"),
        ({"variable": "room1_m_flow", "share": 0.5}, "share 0.5 of one emitter; the share is for a list of several"),
    ],
)
def test_emitters_shared_out_wrongly_are_refused_naming_the_input(model_exchange_fmu, mapped, problem):
    with pytest.raises(ScenarioError) as error:
        me_scenario(model_exchange_fmu, with_convector_actuator(mapped))
    problems = error.value.problems
    assert len(problems) == 1 and "convector_mass_flow_kg_s: " in problems[0] and problem in problems[0], problems


@pytest.mark.multiprocess
def test_dmpc_excite_on_an_fmu_plant_runs_the_experiment_over_the_bus_as_on_the_builtin_plant(built, tmp_path):
    """`dmpc excite` on a plant that is not the scenario's own model: the experiment is the building's
    controller of a bus run and its CSV the run's timeseries. The test FMU is the built-in model, so
    identify reads the same air and the same pseudo-random inputs as from the in-process experiment."""
    from dmpc.identify.data import read_identification_data
    from dmpc.identify.excite import run_dir_of, write_experiment

    directory, nominal = built
    scenario_file = directory / "three_rooms_excite.json"
    scenario_file.write_text(json.dumps({**nominal, "plant": fmu_table(nominal)}))
    steps, seed = 8, 3
    days = steps * 900 / 86400
    out = tmp_path / "excite.csv"
    proc = dmpc_cli("excite", str(scenario_file), "--days", str(days), "--seed", str(seed), "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:] + run_logs(run_dir_of(out))
    assert sorted(log.name for log in (run_dir_of(out) / "logs").glob("*.log")) == ["plant.log"], "the experiment decides in the coordinator"
    builtin_file = write_experiment(scenario_from_dict(nominal), days, tmp_path / "builtin.csv", seed=seed)
    nominal_scenario = scenario_from_dict(nominal)
    over_the_bus, in_process = read_identification_data(out, nominal_scenario), read_identification_data(builtin_file, nominal_scenario)
    # a run's timeseries has the air at each step's end, so its data start one period later, at the first measured air
    assert in_process.intervals == steps and over_the_bus.intervals == steps - 1
    in_process = in_process.part(1, steps)
    assert over_the_bus.start == in_process.start
    for rid in THREE_ROOMS:
        np.testing.assert_allclose(over_the_bus.air_K[rid], in_process.air_K[rid], atol=1e-9, err_msg=f"{rid} air")
        np.testing.assert_allclose(over_the_bus.inputs[rid], in_process.inputs[rid], atol=1e-12, err_msg=f"{rid} inputs")
    moved = np.concatenate([over_the_bus.inputs[r][:, INPUT.convector_mass_flow_kg_s] for r in THREE_ROOMS])
    assert moved.min() == 0.0 and moved.max() > 0.0, "the convectors stepped: the comparison is of something"
    assert processes_mentioning(str(run_dir_of(out))) == []
