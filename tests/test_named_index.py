"""Inputs, disturbances, heat categories and doors by name (issue 10, item 4)."""

from __future__ import annotations

import numpy as np
import pytest

from dmpc.agents.forecast import ForecastWindow
from dmpc.messages import PLANT_SENDER, PlantForecast, new_incarnation
from dmpc.model.physics import (
    DISTURBANCE,
    DISTURBANCE_NAMES,
    HEAT,
    HEAT_CATEGORIES,
    INPUT,
    INPUT_NAMES,
    BuildingPhysics,
    air_node,
    door_series_name,
    door_series_of,
)
from dmpc.plant.disturbances import disturbances_for
from dmpc.plant.process import forecast_series
from dmpc.scenarios import SCENARIO_DIR, load_scenario


def test_named_indices_give_the_positions_of_the_name_lists():
    for index, names in ((INPUT, INPUT_NAMES), (DISTURBANCE, DISTURBANCE_NAMES), (HEAT, HEAT_CATEGORIES)):
        assert len(index) == len(names) and list(index) == list(names)
        assert [getattr(index, n) for n in names] == [index[n] for n in names] == list(range(len(names)))
    assert INPUT.cca_mass_flow_kg_s == 1 and DISTURBANCE.occupants == 2 and HEAT.doors == 7
    with pytest.raises(AttributeError, match="cca_flow"):
        INPUT.cca_flow  # noqa: B018 (the attribute lookup is what raises)
    with pytest.raises(KeyError, match="cca_flow"):
        INPUT["cca_flow"]
    with pytest.raises(AttributeError):
        INPUT.cca_mass_flow_kg_s = 0


def test_every_room_has_its_air_node_in_the_building_and_zone_models():
    physics = BuildingPhysics(load_scenario(SCENARIO_DIR / "six_rooms.toml"))
    for rid in physics.room_ids:
        assert physics.building_model.node_names[physics.building_model.index(air_node(rid))] == f"{rid}.air"
        assert air_node(rid) in physics.zone_model(rid).node_names


def test_forecasts_name_doors_by_their_rooms_as_measured_files_do_and_zones_read_them():
    scenario = load_scenario(SCENARIO_DIR / "six_rooms.toml")
    N = scenario.horizon_steps
    disturbances = disturbances_for(scenario, 4 + N)
    for rid in scenario.room_ids:
        series = forecast_series(scenario, disturbances, rid, 1)
        doors = sorted(name for name in series if name.startswith("door_open:"))
        assert doors == sorted(door_series_name(scenario.couplings[i].rooms) for i in scenario.couplings_of(rid))
        forecast = PlantForecast(
            sender=PLANT_SENDER,
            incarnation=new_incarnation(),
            step=1,
            iteration=0,
            zone_id=rid,
            start_time_s=scenario.sampling_s,
            sampling_s=scenario.sampling_s,
            series=series,
        )
        window = ForecastWindow.from_forecast(scenario, rid, forecast)
        for i in scenario.couplings_of(rid):
            np.testing.assert_array_equal(window.door_open[i], disturbances.window(1, N).door_open[i])
    # a record made before doors were named by their rooms: door_open:<coupling index>
    assert door_series_of({"door_open:3": np.ones(2)}, scenario.couplings[3].rooms, 3).tolist() == [1.0, 1.0]
    assert door_series_of({}, scenario.couplings[3].rooms, 3) is None
