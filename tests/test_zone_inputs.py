"""A zone agent whose step inputs do not all arrive: after INPUTS_GRACE_S it says which is missing
and gets the signals it missed from the plant's history; and a zone that joins late, which
estimates its state from the plant's history before it solves (real Zenoh sessions, one process,
the plant's history queryable played by a session of the test)."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh

from dmpc.agents.process import INPUTS_GRACE_S, ZoneAgent
from dmpc.bus import free_local_endpoint, zenoh_config
from dmpc.messages import COORDINATOR_SENDER, PLANT_SENDER, BusKeys, PlantForecast, PlantTrigger, StepStart, decode, encode, new_incarnation
from dmpc.model.physics import air_node
from dmpc.plant.process import Plant, forecast_series
from dmpc.runtime import Inbox, run_prefix
from dmpc.scenarios import SCENARIO_DIR, load_scenario

COORDINATOR, PLANT = new_incarnation(), new_incarnation()


def simulated(scenario, steps: int) -> tuple[Plant, list, list[np.ndarray]]:
    """The plant run ``steps`` steps under its fallback controller: its signals messages and its state after each step."""
    plant = Plant(scenario, steps + 1)
    signals, states = [], []
    for step in range(steps):
        _, rooms = plant.simulate(
            PlantTrigger(sender=COORDINATOR_SENDER, incarnation=COORDINATOR, step=step, iteration=0, zone_inputs={}, cca_mass_flow_kg_s={})
        )
        signals.append(plant.sensors.message(step, rooms, PLANT))
        states.append(np.array(plant.state, float))
    return plant, signals, states


def start_step(agent: ZoneAgent, plant: Plant, step: int) -> None:
    scenario = agent.scenario
    agent.registered_with = COORDINATOR
    common = dict(incarnation=COORDINATOR, step=step, iteration=0)
    agent.absorb(
        StepStart(
            sender=COORDINATOR_SENDER, **common, simulated_time_s=step * scenario.sampling_s, iteration_budget=7, deadline_s=60.0, participants=[agent.zone_id]
        )
    )
    agent.absorb(
        PlantForecast(
            sender=PLANT_SENDER,
            incarnation=PLANT,
            step=step,
            iteration=0,
            zone_id=agent.zone_id,
            start_time_s=step * scenario.sampling_s,
            sampling_s=scenario.sampling_s,
            series=forecast_series(scenario, plant.disturbances, agent.zone_id, step),
        )
    )


@pytest.fixture
def bus():
    """(keys, plant-side session, the zone's session, the signals the plant's history serves, the requests it got)."""
    scenario = load_scenario(SCENARIO_DIR / "six_rooms.toml")
    keys = BusKeys(run_prefix(scenario, new_incarnation()[:12]))
    served, asked = [], []
    endpoint = free_local_endpoint()
    with zenoh.open(zenoh_config("peer", listen=[endpoint])) as plant_side, zenoh.open(zenoh_config("peer", connect=[endpoint])) as session:

        def answer(query):
            request = decode(query.payload.to_bytes(), expected_kind="plant_history_request")
            asked.append((str(query.key_expr), request.step))
            for message in served:
                if message.step >= request.step:
                    query.reply(keys.plant_signals_history(), encode(message))

        queryable = plant_side.declare_queryable(keys.plant_signals_history(), answer)
        try:
            yield scenario, keys, session, served, asked
        finally:
            queryable.undeclare()


def test_a_zone_missing_the_previous_signals_gets_them_from_the_plant_once(bus):
    scenario, keys, session, served, asked = bus
    plant, signals, _ = simulated(scenario, 1)
    served += signals
    agent = ZoneAgent(scenario, "room1", session, keys, new_incarnation(), Inbox(keys))
    try:
        start_step(agent, plant, 1)
        assert not agent._step_ready(), "the signals of step 0 are missing"
        assert 0 < agent._inputs_grace_left() <= INPUTS_GRACE_S
        agent.step_start_received -= INPUTS_GRACE_S  # as if the grace had passed
        assert agent._inputs_grace_left() == 0
        agent.chase_missing_inputs()
        assert asked == [(keys.plant_signals_history(), 0)]
        assert agent._step_ready()
        assert agent.signals[0].rooms["room1"].measured == signals[0].rooms["room1"].measured
        assert agent.signals[0].rooms["room1"].state_K is None, "the zone gets the measured signals, not the plant's states"
        assert agent._inputs_grace_left() is None, "chased once per step"
    finally:
        agent.close()


def test_a_zone_that_joins_late_estimates_its_state_from_the_plants_history_before_it_solves(bus):
    """The zone starts at step 48 (noon of the run's first day: the plant ran under its
    fallback controller until then) with only the live signals of step 47. With catch_up_steps = 8 it
    asks the plant for steps 39 on, starts its filter from the measured air of step 39 and runs it
    forward to the end of step 47. Its room air is then within 0.02 K of the plant's and every node
    within 4 K (measured: 3.3 K, the facade's middle layer), where the scenario's initial state is
    16 K off and a cold start from step 47's air alone 5.1 K; then it solves from that estimate."""
    scenario, keys, session, served, asked = bus
    scenario.estimator.catch_up_steps = 8
    join, room = 48, "room1"
    plant, signals, states = simulated(scenario, join)
    served += signals
    agent = ZoneAgent(scenario, room, session, keys, new_incarnation(), Inbox(keys))
    try:
        start_step(agent, plant, join)
        agent.absorb(signals[join - 1])  # what it heard live since it subscribed
        assert agent._step_ready()
        estimate = agent.estimate_to(join).copy()
        assert asked == [(keys.plant_signals_history(), join - 1 - 8)]
        assert agent.estimator.step == join - 1
        truth = states[-1][plant.zone_state_index[room]]
        air = agent.controller.state_names.index(air_node(room))
        assert abs(estimate[air] - truth[air]) < 0.02
        error_K = np.max(np.abs(estimate - truth))
        assert error_K < 4.0
        assert error_K < np.max(np.abs(agent.controller.estimator.initial_state - truth)) / 3
        agent.estimator.forget()
        agent.estimator.observe(join - 1, signals[join - 1].rooms)
        assert error_K < np.max(np.abs(agent.estimator.estimate - truth)), "the steps caught up on improve on a cold start from the last signals"
        outcome = agent.controller.solve(join, estimate, *solve_inputs(agent, join))
        assert not outcome.failed, outcome.status
    finally:
        agent.close()


def solve_inputs(agent: ZoneAgent, step: int) -> tuple:
    from dmpc.agents.forecast import ForecastWindow

    window = ForecastWindow.from_forecast(agent.scenario, agent.zone_id, agent.forecasts[step])
    N = agent.N
    return window, agent.neighbour_air(step, 1), np.zeros(N), np.zeros(N), agent.scenario.admm.rho
