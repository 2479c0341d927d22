"""A zone agent whose step inputs do not all arrive: after INPUTS_GRACE_S it says which is missing
and gets the measurement it missed from the coordinator (real Zenoh sessions, one process)."""

from __future__ import annotations

import numpy as np
import zenoh

from dmpc.agents.process import INPUTS_GRACE_S, ZoneAgent
from dmpc.bus import free_local_endpoint, zenoh_config
from dmpc.messages import COORDINATOR_SENDER, PLANT_SENDER, BusKeys, PlantForecast, PlantMeasurement, PlantTrigger, StepStart, encode, new_incarnation
from dmpc.plant.process import Plant, forecast_series
from dmpc.runtime import Inbox, run_prefix
from dmpc.scenarios import SCENARIO_DIR, load_scenario


def test_a_zone_missing_the_previous_measurement_gets_it_from_the_coordinator_once():
    scenario = load_scenario(SCENARIO_DIR / "six_rooms.toml")
    keys = BusKeys(run_prefix(scenario, new_incarnation()[:12]))
    coordinator_incarnation, plant_incarnation = new_incarnation(), new_incarnation()
    plant = Plant(scenario, 4)
    rooms, _ = plant.simulate(
        PlantTrigger(sender=COORDINATOR_SENDER, incarnation=coordinator_incarnation, step=0, iteration=0, zone_inputs={}, cca_mass_flow_kg_s={})
    )
    measurement = PlantMeasurement(sender=PLANT_SENDER, incarnation=plant_incarnation, step=0, iteration=0, simulated_time_s=scenario.sampling_s, rooms=rooms)
    asked = []
    endpoint = free_local_endpoint()
    with zenoh.open(zenoh_config("peer", listen=[endpoint])) as coordinator, zenoh.open(zenoh_config("peer", connect=[endpoint])) as session:

        def answer(query):
            asked.append(str(query.key_expr))
            query.reply(keys.coordinator_plant_state(), encode(measurement))

        queryable = coordinator.declare_queryable(keys.coordinator_plant_state(), answer)
        agent = ZoneAgent(scenario, "room1", session, keys, new_incarnation(), Inbox(keys))
        try:
            agent.registered_with = coordinator_incarnation
            agent.absorb(
                StepStart(
                    sender=COORDINATOR_SENDER,
                    incarnation=coordinator_incarnation,
                    step=1,
                    iteration=0,
                    simulated_time_s=scenario.sampling_s,
                    iteration_budget=7,
                    deadline_s=60.0,
                    participants=["room1"],
                )
            )
            agent.absorb(
                PlantForecast(
                    sender=PLANT_SENDER,
                    incarnation=plant_incarnation,
                    step=1,
                    iteration=0,
                    zone_id="room1",
                    start_time_s=scenario.sampling_s,
                    sampling_s=scenario.sampling_s,
                    series=forecast_series(scenario, plant.disturbances, "room1", 1),
                )
            )
            assert not agent._step_ready(), "the measurement of step 0 is missing"
            assert 0 < agent._inputs_grace_left() <= INPUTS_GRACE_S
            agent.step_start_received -= INPUTS_GRACE_S  # as if the grace had passed
            assert agent._inputs_grace_left() == 0
            agent.chase_missing_inputs()
            assert asked == [keys.coordinator_plant_state()]
            assert agent._step_ready()
            assert np.array_equal(agent.measurements[0].rooms["room1"].state_K, rooms["room1"].state_K)
            assert agent._inputs_grace_left() is None, "chased once per step"
        finally:
            agent.close()
            queryable.undeclare()
