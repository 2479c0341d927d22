"""The plant process: the coupled building, one sampling period per trigger, and the forecasts.

Reacts to the coordinator: on a step start it publishes each zone's disturbance forecast for the
horizon; on a trigger it applies the zones' planned inputs (rooms without a plan run the local
fallback controller), simulates one period and publishes the measured state of every room.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import zenoh

from ..messages import (PLANT_SENDER, BusKeys, PlantForecast, PlantMeasurement, PlantTrigger, RoomMeasurement,
                             RunControl, StepStart, encode, new_incarnation)
from ..runtime import Inbox, Liveliness, run_prefix
from ..scenarios.schema import Scenario
from .physics import DISTURBANCE_NAMES, HEAT_CATEGORIES, INPUT_NAMES, BuildingPhysics
from .rule_based import RuleBasedController
from .simulator import BuildingSimulator, plant_disturbances
from .weather import Disturbances, disturbances_for

log = logging.getLogger("dmpc.plant")

COORDINATOR_GRACE_S = 30.0
"""As for a zone: a plant whose link flaps sees the coordinator's token go and come back; it stops
only when no coordinator is back within this long (a normal end is a RunControl)."""

FORECAST_SERIES = ("outdoor_temperature_K", "facade_irradiance_W_m2", "occupants", "comfort_lower_K", "comfort_upper_K",
                   "illuminance_setpoint_lux")


def forecast_series(scenario: Scenario, disturbances: Disturbances, room_id: str, step: int) -> dict[str, np.ndarray]:
    """The series a zone needs over its horizon from ``step``; doors as ``door_open:<coupling index>``."""
    N = scenario.horizon_steps
    r = disturbances.room_ids.index(room_id)
    window = disturbances.window(step, N)
    series = {"outdoor_temperature_K": window.outdoor_temperature_K.astype(float).copy()}
    for name in FORECAST_SERIES[1:]:
        series[name] = getattr(window, name)[r].astype(float).copy()
    for i in scenario.couplings_of(room_id):
        series[f"door_open:{i}"] = window.door_open[i].astype(float).copy()
    return series


class Plant:
    def __init__(self, scenario: Scenario, steps: int):
        self.scenario = scenario
        self.physics = BuildingPhysics(scenario)
        self.simulator = BuildingSimulator(self.physics, scenario.sampling_s)
        self.disturbances = disturbances_for(scenario, steps + scenario.horizon_steps)
        self.fallback = RuleBasedController(self.physics, scenario.sampling_s)
        self.state = self.simulator.initial_state
        self.steps = steps
        self.simulated_steps = 0
        names = [n.name for n in self.physics.building_nodes]
        self.zone_state_index = {r: np.array([names.index(n.name) for n in self.physics.zone_nodes(r)]) for r in self.physics.room_ids}

    def inputs_for(self, trigger: PlantTrigger) -> tuple[np.ndarray, set[str]]:
        """(rooms, 5) inputs: the zones' plans, the fallback controller for the others, the circuits' CCA."""
        model = self.physics.building_model
        d = self.disturbances
        step = trigger.step
        rows, fallback = [], set()
        for r, rid in enumerate(self.physics.room_ids):
            plan = trigger.zone_inputs.get(rid)
            if plan is not None and rid not in trigger.fallback_zones and all(name in plan for name in INPUT_NAMES):
                rows.append([float(plan[name]) for name in INPUT_NAMES])
            else:
                fallback.add(rid)
                rows.append(self.fallback.room_inputs(rid, float(self.state[model.index(f"{rid}.air")]), float(d.outdoor_temperature_K[step]),
                                                      float(d.facade_irradiance_W_m2[r, step]), float(d.comfort_lower_K[r, step]),
                                                      float(d.illuminance_setpoint_lux[r, step])))
        inputs = np.array(rows)
        for r, rid in enumerate(self.physics.room_ids):
            circuit = self.scenario.circuit_of(rid)
            applied = trigger.cca_mass_flow_kg_s.get(circuit.id)
            if applied is not None:
                inputs[r, 1] = float(np.clip(applied, 0.0, circuit.mass_flow_max_kg_s))
        return inputs, fallback

    def simulate(self, trigger: PlantTrigger) -> tuple[dict[str, RoomMeasurement], object]:
        d = self.disturbances
        step = trigger.step
        inputs, fallback = self.inputs_for(trigger)
        disturbances = plant_disturbances(d, step)
        outcome = self.simulator.step(self.state, inputs, disturbances, d.door_open[:, step], d.comfort_lower_K[:, step], d.comfort_upper_K[:, step])
        self.state = outcome.state
        self.simulated_steps = step + 1
        model = self.physics.building_model
        dt = self.scenario.sampling_s
        rooms = {}
        for r, rid in enumerate(self.physics.room_ids):
            rooms[rid] = RoomMeasurement(
                air_temperature_K=float(outcome.state[model.index(f"{rid}.air")]),
                state_K=outcome.state[self.zone_state_index[rid]].astype(float),
                applied_inputs={name: float(v) for name, v in zip(INPUT_NAMES, inputs[r])},
                disturbances={name: float(v) for name, v in zip(DISTURBANCE_NAMES, disturbances[r])},
                heat_flows_W={c: float(outcome.heat_J[r, i] / dt) for i, c in enumerate(HEAT_CATEGORIES)},
                kpi_increments={"discomfort_Kh": float(outcome.discomfort_Kh[r]), "fallback": float(rid in fallback)},
            )
        return rooms, outcome


def main(scenario: Scenario, config: zenoh.Config, steps: int, run_id: str | None = None) -> int:
    """Run the plant until the coordinator ends the run (or goes away)."""
    keys = BusKeys(run_prefix(scenario, run_id))
    incarnation = new_incarnation()
    plant = Plant(scenario, steps)
    inbox = Inbox(keys)
    coordinators: set[str] = set()
    seen_coordinator = False
    with zenoh.open(config) as session:
        subscribers = [session.declare_subscriber(k, inbox.on_sample) for k in (keys.step_start(), keys.plant_trigger(), keys.run_control())]
        watch = session.liveliness().declare_subscriber(f"{keys.prefix}/coordinator/alive/*", inbox.on_liveliness, history=True)
        publisher = session.declare_publisher(keys.plant_measurement())
        # last, so that whoever sees this token finds every subscriber above already declared
        token = session.liveliness().declare_token(keys.plant_alive(incarnation))
        try:
            lost_at = None
            while True:
                grace_left = None if lost_at is None else lost_at + COORDINATOR_GRACE_S - time.monotonic()
                if grace_left is not None and grace_left <= 0:
                    log.warning("coordinator gone for %.0f s: plant stops", COORDINATOR_GRACE_S)
                    return 0
                item = inbox.get(timeout=grace_left)
                if isinstance(item, Liveliness):
                    (coordinators.add if item.alive else coordinators.discard)(item.incarnation)
                    seen_coordinator |= item.alive
                    if coordinators:
                        lost_at = None
                    elif seen_coordinator and lost_at is None:
                        log.warning("coordinator gone (or this plant's link is down); waiting %.0f s for it", COORDINATOR_GRACE_S)
                        lost_at = time.monotonic()
                elif isinstance(item, RunControl):
                    return 0
                elif isinstance(item, StepStart):
                    if item.step + plant.scenario.horizon_steps > plant.disturbances.steps:
                        continue
                    for rid in item.participants:
                        if rid in plant.physics.room_ids:
                            session.put(keys.plant_forecast(rid), encode(PlantForecast(
                                sender=PLANT_SENDER, incarnation=incarnation, step=item.step, iteration=0, zone_id=rid,
                                start_time_s=item.step * scenario.sampling_s, sampling_s=scenario.sampling_s,
                                series=forecast_series(scenario, plant.disturbances, rid, item.step))))
                elif isinstance(item, PlantTrigger):
                    if item.step != plant.simulated_steps:
                        log.warning("trigger for step %d ignored: the plant is at step %d", item.step, plant.simulated_steps)
                        continue
                    rooms, _ = plant.simulate(item)
                    publisher.put(encode(PlantMeasurement(sender=PLANT_SENDER, incarnation=incarnation, step=item.step, iteration=0,
                                                          simulated_time_s=(item.step + 1) * scenario.sampling_s, rooms=rooms)))
        finally:
            publisher.undeclare()
            watch.undeclare()
            for s in subscribers:
                s.undeclare()
            token.undeclare()
