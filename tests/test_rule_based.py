"""The rule-based baseline (plant/rule_based.py): its heating curve, setback, early start and PI
logic by hand, and that, as tuned in the scenario, it holds the comfort band on a day of each
weather file."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from dmpc.coordinator.closed_loop import run_closed_loop
from dmpc.model.physics import INPUT, BuildingPhysics
from dmpc.output.kpis import compute_kpis
from dmpc.plant.rule_based import RuleBasedController, ahead, effectiveness_share, heating_curve_share, valve_mass_flow
from dmpc.scenarios.schema import load_scenario

SAN_FRANCISCO_EPW = "USA_CA_San.Francisco.Intl.AP.724940_TMY3.epw"
SHARED_WEATHER = Path(__file__).resolve().parents[2] / "shared" / "data" / "weather"


def test_heating_curve_by_hand():
    # 15 C balance, -10 C design: at 0 C the share is 15/25; a 3 K setback shifts the curve down to 12/25
    assert heating_curve_share(273.15, 288.15, 263.15, 0.0) == pytest.approx(0.6)
    assert heating_curve_share(273.15, 288.15, 263.15, 3.0) == pytest.approx(0.48)
    assert heating_curve_share(290.0, 288.15, 263.15, 0.0) == 0.0
    assert heating_curve_share(250.0, 288.15, 263.15, 0.0) == 1.0


def test_valve_inverts_the_emitter_effectiveness():
    # UA 40 W/K, 0.1 kg/s: at small flows the heat grows with the flow, near full flow hardly at all
    assert effectiveness_share(0.1, 0.1, 40.0) == 1.0
    assert effectiveness_share(0.01, 0.1, 40.0) == pytest.approx(0.01 * (1 - np.exp(-40 / (0.01 * 4186))) / (0.1 * (1 - np.exp(-40 / (0.1 * 4186)))))
    for share in (0.1, 0.5, 0.9):
        assert effectiveness_share(valve_mass_flow(share, 0.1, 40.0), 0.1, 40.0) == pytest.approx(share, abs=1e-9)
    assert valve_mass_flow(0.0, 0.1, 40.0) == 0.0 and valve_mass_flow(1.5, 0.1, 40.0) == 0.1


def test_early_start_and_cca_charging_look_ahead():
    lower = np.array([292.0] * 8 + [293.0] * 4)
    occupied = lower > 292.5
    assert len(ahead(lower, 0, 1.0, 900.0)) == 5  # now and the four intervals starting within the hour
    physics = BuildingPhysics(load_scenario("six_rooms"))
    rb = RuleBasedController(physics, 900.0)
    preheat = physics.scenario.baseline.preheat_h
    first = 8 - int(np.ceil(preheat * 4))  # the first interval whose look-ahead reaches occupancy
    assert rb.setpoint_bound(lower, first - 1) == 292.0 and rb.setpoint_bound(lower, first) == 293.0
    assert rb.cca_charging(occupied, 0)  # 2 h before occupancy: within the CCA's 4 h pre-charge
    later = np.arange(40) >= 20  # occupancy from interval 20 (5 h ahead)
    assert not rb.cca_charging(later, 3) and rb.cca_charging(later, 4)  # the setback ends 4 h before


def test_pi_step_by_hand():
    """Kp 0.5 /K, Ti 2 h, 15 min sampling, 1 K below the set-point: share 0.5, then 0.5 (1 + 0.25/2)."""
    scenario = load_scenario("six_rooms")
    scenario.baseline.proportional_gain_per_K = 0.5
    scenario.baseline.integral_time_h = 2.0
    physics = BuildingPhysics(scenario)
    rb = RuleBasedController(physics, 900.0)
    cv = scenario.room("room1").convector
    air = 293.0 + scenario.baseline.setpoint_margin_K - 1.0
    u1 = rb.room_inputs("room1", air, 280.0, 0.0, 293.0, 0.0)
    assert rb.integral_K_h["room1"] == pytest.approx(0.25)
    assert effectiveness_share(u1[INPUT.convector_mass_flow_kg_s], cv.mass_flow_max_kg_s, cv.ua_W_K) == pytest.approx(0.5, abs=1e-9)
    u2 = rb.room_inputs("room1", air, 280.0, 0.0, 293.0, 0.0)
    assert effectiveness_share(u2[INPUT.convector_mass_flow_kg_s], cv.mass_flow_max_kg_s, cv.ua_W_K) == pytest.approx(0.5 * (1 + 0.25 / 2.0), abs=1e-9)
    # saturated at full output with the error still pushing: the integral holds (no wind-up)
    rb.room_inputs("room2", air - 5.0, 280.0, 0.0, 293.0, 0.0)
    assert rb.integral_K_h["room2"] == 0.0
    # warm room, 1 K above: 0.5 (-1 + 0.5/2) < 0, no heat, and the integral holds at the closed valve
    u3 = rb.room_inputs("room1", air + 2.0, 280.0, 0.0, 293.0, 0.0)
    assert u3[INPUT.convector_mass_flow_kg_s] == 0.0 and rb.integral_K_h["room1"] == pytest.approx(0.5)
    # 0.1 K above: 0.5 (-0.1 + 0.5/2) > 0, inside the range: the integral comes down by 0.1 K x 0.25 h
    rb.room_inputs("room1", air + 1.1, 280.0, 0.0, 293.0, 0.0)
    assert rb.integral_K_h["room1"] == pytest.approx(0.5 - 0.025)


def test_night_setback_lowers_the_cca_flow():
    physics = BuildingPhysics(load_scenario("six_rooms"))
    day = RuleBasedController(physics, 900.0).room_inputs("room1", 293.0, 268.15, 0.0, 292.0, 0.0, charging=True)
    night = RuleBasedController(physics, 900.0).room_inputs("room1", 293.0, 268.15, 0.0, 292.0, 0.0, charging=False)
    assert day[INPUT.cca_mass_flow_kg_s] > night[INPUT.cca_mass_flow_kg_s] > 0.0


def test_blinds_by_hand():
    """Threshold 100 W/m2, set-point 0.5 K above the 293 K bound, lowered 0.5 K above it (294 K),
    closed 1 K above it (294.5 K); once lowered they stay down until the room falls below 293 K."""
    scenario = load_scenario("six_rooms")
    b = scenario.baseline
    b.blinds_irradiance_W_m2, b.setpoint_margin_K, b.blinds_margin_K, b.blinds_closed_margin_K = 100.0, 0.5, 0.5, 1.0
    physics = BuildingPhysics(scenario)
    rb = RuleBasedController(physics, 900.0)
    closed = scenario.blinds.slat_angle_max_deg
    assert rb.blinds("room1", 293.9, 300.0, 293.0, 500.0) == (0.0, 0.0)  # sunny, not warm enough
    assert rb.blinds("room1", 294.1, 90.0, 293.0, 500.0) == (0.0, 0.0)  # warm, too little sun
    assert rb.blinds("room1", 294.1, 300.0, 293.0, 500.0) == (1.0, 45.0)  # warm and sunny: lowered
    assert rb.blinds("room1", 293.2, 300.0, 293.0, 500.0) == (1.0, 45.0)  # hysteresis: down to the bound
    assert rb.blinds("room1", 294.6, 300.0, 293.0, 500.0) == (1.0, closed)  # hot: slats closed
    assert rb.blinds("room1", 294.1, 300.0, 293.0, 0.0) == (1.0, closed)  # no light wanted: closed
    assert rb.blinds("room1", 292.9, 300.0, 293.0, 500.0) == (0.0, 0.0)  # below the bound: raised
    assert rb.blinds("room2", 294.6, 300.0, 293.0, 500.0) == (1.0, closed)
    assert rb.blinds("room2", 294.6, 100.0, 293.0, 500.0) == (0.0, 0.0)  # sun down to the threshold: raised
    # lowered, the PI holds the bound itself: at 293.2 K no heat; raised (no sun), 0.5 /K x 0.3 K = 0.15 of the output
    cv = scenario.room("room1").convector
    shaded = RuleBasedController(physics, 900.0)
    shaded.blinds_down["room1"] = True
    u = shaded.room_inputs("room1", 293.2, 280.0, 300.0, 293.0, 500.0)
    assert u[INPUT.blind_position] == 1.0 and u[INPUT.convector_mass_flow_kg_s] == 0.0
    u = RuleBasedController(physics, 900.0).room_inputs("room1", 293.2, 280.0, 0.0, 293.0, 500.0)
    assert u[INPUT.blind_position] == 0.0
    assert effectiveness_share(u[INPUT.convector_mass_flow_kg_s], cv.mass_flow_max_kg_s, cv.ua_W_K) == pytest.approx(0.5 * 0.3, abs=1e-9)


def _san_francisco_or_skip():
    for folder in (os.environ.get("DMPC_WEATHER_DIR"), SHARED_WEATHER):
        if folder and (Path(folder) / SAN_FRANCISCO_EPW).is_file():
            os.environ["DMPC_WEATHER_DIR"] = str(folder)
            return load_scenario("six_rooms_san_francisco")
    pytest.skip(f"{SAN_FRANCISCO_EPW} is not shipped (data from outside); put it in $DMPC_WEATHER_DIR or {SHARED_WEATHER}")


@pytest.mark.parametrize("weather", ["greensboro", "san_francisco"])
def test_baseline_holds_the_comfort_band_for_a_day(weather):
    """The tuned baseline of the reference building: at most 0.1 K h per room over its first day."""
    scenario = load_scenario("six_rooms") if weather == "greensboro" else _san_francisco_or_skip()
    run = run_closed_loop(scenario, "rule-based", steps=96)
    kpis = compute_kpis(run.timeseries, run.iterations, scenario, "rule-based", run.computation_s)
    assert kpis["discomfort_Kh_per_zone"] <= 0.1, kpis["discomfort_Kh_by_zone"]
    assert run.timeseries["floor.cca_global_mass_flow_kg_s"].max() <= scenario.cca_circuits[0].mass_flow_max_kg_s
