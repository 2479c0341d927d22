"""dmpc identify and dmpc excite: the grey-box model is the physics, known mismatch multipliers are
recovered from an experiment on the project's own plant, bad data files are refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dmpc.cli import main
from dmpc.identify import IdentificationDataError, ParametricZoneModel, identify, read_identification_data, scenario_with_factors
from dmpc.identify.excite import write_experiment
from dmpc.identify.fit import RoomProblem, held_out_prediction, held_out_split
from dmpc.model.physics import BuildingPhysics
from dmpc.scenarios.schema import SCENARIO_DIR, load_scenario

# The plant of these tests: six_rooms with stated multipliers (plant/mismatch.py). What each
# identified factor of a room should come out as, given them (the facade and slab constructions
# are shared by name, so each room's factor is the construction's).
MISMATCH = """
[plant.multipliers]
air_heat_capacity = 1.3
construction_heat_capacity = { slab = 0.8, external_wall = 0.8 }
construction_u_value = { external_wall = 1.25 }
window_u_value = 1.2
infiltration = 1.5
convector_ua = 0.9
cca_ua = 0.85
"""
TRUE_FACTORS = {
    "air_heat_capacity": 1.3,
    "slab_heat_capacity": 0.8,
    "external_wall_heat_capacity": 0.8,
    "external_wall_u_value": 1.25,
    "window_u_value": 1.2,
    "solar_transmittance": 1.0,
    "infiltration": 1.5,
    "convector_ua": 0.9,
    "cca_ua": 0.85,
    "occupant_heat": 1.0,
    "inner_wall_heat_capacity": 1.0,
    "inner_wall_u_value": 1.0,
    "door_discharge_coefficient": 1.0,
}


def mismatch_scenario(directory) -> str:
    path = directory / "mismatch.toml"
    path.write_text(f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nname = "six_rooms_mismatch"\n{MISMATCH}', encoding="utf-8")
    return str(path)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    """Two days of excitation of the mismatched six_rooms plant, and room1 identified from them."""
    directory = tmp_path_factory.mktemp("identify")
    scenario_path = mismatch_scenario(directory)
    data = write_experiment(load_scenario(scenario_path), 2.0, directory / "excite.csv", seed=1)
    result = identify(scenario_path, data, out=directory / "fitted" / "fitted.toml", report=directory / "report.json", rooms=["room1"])
    return scenario_path, data, result


def test_parametric_model_is_the_physics_with_the_factors_applied():
    """The grey box's ODE at random factors equals the ODE of the scenario with those factors written into it."""
    scenario = load_scenario("six_rooms")
    rng = np.random.default_rng(3)
    for room in ("room1", "room4"):
        grey = ParametricZoneModel(scenario, room)
        factors = {name: float(rng.uniform(0.6, min(1.4, grey.bounds[name][1]))) for name in grey.parameters}  # inside the bounds: a g-value stays below 1
        # a CCA circuit's UA is its rooms' mean factor, a coupling's the mean of its two rooms': give the other rooms the same ones
        shared = {name: factors[name] for name in ("cca_ua", "inner_wall_heat_capacity", "inner_wall_u_value", "door_discharge_coefficient")}
        written = scenario_with_factors(scenario, {r: factors if r == room else shared for r in scenario.room_ids})
        reference = BuildingPhysics(written).zone_model(room)
        assert reference.node_names == grey.node_names
        ode, ode_reference = grey.function(), reference.function()
        for _ in range(3):
            x = 293.0 + rng.normal(0.0, 2.0, grey.nx)
            u = [0.05, 0.07, 0.5, 40.0, 300.0]
            d = [275.0, 300.0, 2.0]
            doors = rng.uniform(0.0, 1.0, grey.model.doors.shape[0])
            neighbours = 293.0 + rng.normal(0.0, 1.0, grey.model.neighbour_air.shape[0])
            mine = np.array(ode(x, u, d, doors, neighbours, [factors[n] for n in grey.parameters])).ravel()
            theirs = np.array(ode_reference(x, u, d, doors, neighbours)[0]).ravel()
            assert np.max(np.abs(mine - theirs)) <= 1e-12 * max(1.0, np.max(np.abs(theirs)))
            assert np.max(np.abs(theirs)) > 1e-4  # the state is not at rest: the comparison means something


def test_identify_recovers_the_identifiable_multipliers_and_names_the_others(experiment):
    _, _, result = experiment
    (room,) = result.rooms
    assert room.solver_status == "Solve_Succeeded"
    identifiable = [name for name in room.parameters if room.identifiable[name]]
    not_identifiable = [name for name in room.parameters if not room.identifiable[name]]
    # the fast, well-excited parameters must be among the identifiable ones, or the check below is empty
    assert {"air_heat_capacity", "convector_ua"} <= set(identifiable)
    for name in identifiable:
        assert room.factors[name] == pytest.approx(TRUE_FACTORS[name], rel=0.10), name
    # the window's and the infiltration's conductances both take the air to outdoors: two days cannot tell them apart
    assert {"window_u_value", "infiltration"} <= set(not_identifiable)
    for name in not_identifiable:
        assert room.standard_error[name] > 0.05 and name in room.confounded_with
    assert room.fit_rmse_K < 0.05


def test_fitted_scenario_loads_and_predicts_the_plant_better(experiment):
    scenario_path, data_path, result = experiment
    fitted = load_scenario(result.fitted_scenario)
    original = load_scenario(scenario_path)
    assert fitted.name == "six_rooms_mismatch_identified"
    assert fitted.room("room1").air_capacity_factor == pytest.approx(original.room("room1").air_capacity_factor * result.rooms[0].factors["air_heat_capacity"])
    assert fitted.room("room2") == original.room("room2")  # a room not fitted keeps its values
    # the file says exactly what the factors say: every table as scenario_with_factors writes it
    expected = scenario_with_factors(original, {r.room: r.factors for r in result.rooms}).model_dump()
    written = fitted.model_dump()
    assert Path(written["plant"]["building"]) == Path(scenario_path).resolve(), "the plant stays the building the data came from"
    del written["plant"]["building"]
    assert {k: v for k, v in written.items() if k not in ("name", "description")} == {k: v for k, v in expected.items() if k not in ("name", "description")}
    data = read_identification_data(data_path, original)
    fit_n = held_out_split(data, 0.25)
    # the fitted file's own values, at factor 1, predict the held-out day as the fit said (the circuit's CCA UA and the
    # couplings are means with the rooms not fitted, so not exactly); the original's error is the report's "before"
    problem = RoomProblem(fitted, "room1", data.step_s)
    fitted_error, _ = held_out_prediction(problem, data, fit_n, np.ones(problem.npar))
    before, after = result.rooms[0].prediction_24h_rmse_K["before"], result.rooms[0].prediction_24h_rmse_K["after"]
    assert fitted_error < 0.5 * before, (fitted_error, before)
    assert fitted_error < after + 0.1, (fitted_error, after)


def test_a_run_timeseries_is_read_shifted_to_the_samples(experiment, tmp_path):
    """timeseries.csv holds each step's air at its end: read, it gives the same data as the experiment's CSV."""
    scenario_path, data_path, _ = experiment
    scenario = load_scenario(scenario_path)
    table = pd.read_csv(data_path, comment="#")
    run = table.drop(columns=["timestamp"]).iloc[:-1].copy()
    for room in scenario.room_ids:
        run[f"{room}.air_temperature_K"] = table[f"{room}.air_temperature_K"].to_numpy()[1:]
    run.insert(0, "datetime", table["timestamp"].iloc[:-1])
    run.insert(0, "step", np.arange(len(run)))
    run.to_csv(tmp_path / "timeseries.csv", index=False)
    from_run = read_identification_data(tmp_path / "timeseries.csv", scenario)
    from_csv = read_identification_data(data_path, scenario)
    assert from_run.intervals == from_csv.intervals - 1
    assert np.allclose(from_run.air_K["room1"], from_csv.air_K["room1"][1:])
    assert np.allclose(from_run.inputs["room3"], from_csv.inputs["room3"][1:])
    assert np.allclose(from_run.door_open, from_csv.door_open[:, 1:])  # the run's doors follow the scenario's rules


def _corrupt(lines: list[str], fault: str) -> list[str]:
    header = lines[3].split(",")
    out = list(lines)
    if fault == "missing column":
        j = header.index("room2.cca_mass_flow_kg_s")
        out = [",".join(c for k, c in enumerate(line.split(",")) if k != j) if not line.startswith("#") else line for line in out]
    elif fault == "gap":
        del out[20]
    elif fault == "non-monotonic time":
        out[20], out[21] = out[21], out[20]
    elif fault == "NaN":
        cells = out[30].split(",")
        cells[header.index("room1.air_temperature_K")] = "nan"
        out[30] = ",".join(cells)
    return out


@pytest.mark.parametrize(
    "fault, column, row",
    [
        ("missing column", "room2.cca_mass_flow_kg_s", "header (line 4)"),
        ("gap", "timestamp", "row 17 (line 21)"),
        ("non-monotonic time", "timestamp", "row 17 (line 21)"),
        ("NaN", "room1.air_temperature_K", "row 27 (line 31)"),
    ],
)
def test_a_bad_data_file_is_refused_in_one_line(experiment, tmp_path, capsys, fault, column, row):
    scenario_path, data_path, _ = experiment
    lines = data_path.read_text(encoding="utf-8").splitlines()
    assert lines[3].startswith("timestamp,")  # three comment lines, then the header
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(_corrupt(lines, fault)) + "\n", encoding="utf-8")
    with pytest.raises(IdentificationDataError):
        read_identification_data(bad, load_scenario(scenario_path))
    assert main(["identify", scenario_path, str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert str(bad) in err and repr(column) in err and row in err, err


def test_excite_holds_the_air_inside_the_band_and_moves_every_actuator(experiment):
    scenario_path, data_path, _ = experiment
    scenario = load_scenario(scenario_path)
    table = pd.read_csv(data_path, comment="#")
    for room in scenario.room_ids:
        air = table[f"{room}.air_temperature_K"].to_numpy()
        # the override acts at 0.3 K from the edges; one 15-minute step may overshoot a little
        assert air.min() > scenario.comfort.unoccupied_lower_K - 0.5 and air.max() < scenario.comfort.unoccupied_upper_K + 0.5, room
        for name in ("convector_mass_flow_kg_s", "cca_mass_flow_kg_s", "blind_position"):
            assert len(np.unique(table[f"{room}.{name}"])) >= 2, (room, name)


@pytest.mark.slow
@pytest.mark.long
def test_a_week_of_excitation_identifies_more_and_recovers_it(tmp_path):
    """A week on two rooms: every factor called identifiable is within 10 % of the truth."""
    scenario_path = mismatch_scenario(tmp_path)
    data = write_experiment(load_scenario(scenario_path), 7.0, tmp_path / "excite.csv", seed=2)
    result = identify(scenario_path, data, out=tmp_path / "fitted.toml", rooms=["room1", "room4"])
    for room in result.rooms:
        identifiable = [name for name in room.parameters if room.identifiable[name]]
        assert len(identifiable) >= 5, room.room
        for name in identifiable:
            assert room.factors[name] == pytest.approx(TRUE_FACTORS[name], rel=0.10), (room.room, name)
        assert room.prediction_24h_rmse_K["after"] < 0.5 * room.prediction_24h_rmse_K["before"]


def test_a_fit_with_a_non_finite_figure_still_writes_its_report_with_null_there():
    """A standard error or correlation that came out NaN or infinite (a singular information matrix)
    is written as null: the report of a fit that took minutes is not lost to json's allow_nan=False."""
    from dmpc.identify.fit import RoomFit
    from dmpc.identify.report import Identification

    fit = RoomFit(
        room="room1",
        parameters=["air_heat_capacity", "cca_ua"],
        factors={"air_heat_capacity": 1.1, "cca_ua": 1.0},
        standard_error={"air_heat_capacity": 0.01, "cca_ua": float("inf")},
        identifiable={"air_heat_capacity": True, "cca_ua": False},
        confounded_with={"cca_ua": ("air_heat_capacity", float("nan"))},
        fit_rmse_K=0.02,
        validation_rmse_K=None,
    )
    report = Identification("s.toml", "d.csv", [fit], None, 1.0, 0.25, 96, 900.0).to_json()
    room = json.loads(json.dumps(report, allow_nan=False))["rooms"]["room1"]
    assert room["standard_error"] == {"air_heat_capacity": 0.01, "cca_ua": None}
    assert room["confounded_with"] == {"cca_ua": ["air_heat_capacity", None]}
    assert room["factors"]["air_heat_capacity"] == 1.1
