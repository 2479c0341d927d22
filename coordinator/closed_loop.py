"""The closed loop in one process: MPC step, apply, simulate one sampling period, re-initialise.

Runs every strategy (distributed = Nash + ADMM, decentralized, centralized, rule-based) on the same
plant and records the same time series, so their KPIs compare like with like. The multi-process run
over Zenoh (``coordinator.process``) runs the same distributed step (``coordinator.engine``), and
builds its rows with the same ``timeseries_row``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from collections.abc import Callable, Mapping

import numpy as np
import pandas as pd

from .centralized import CentralizedProblem
from ..agents.estimator import building_estimator
from ..agents.zone import ZoneController, ZoneOutcome
from ..messages import RoomSignals
from ..model.physics import HEAT, HEAT_CATEGORIES, INPUT, INPUT_NAMES, BuildingPhysics, air_node
from ..plant.rule_based import RuleBasedController
from ..plant.mismatch import plant_physics
from ..plant.sensors import Sensors
from ..plant.simulator import BuildingSimulator, StepOutcome, plant_disturbances
from ..plant.disturbances import disturbances_for
from ..plant.signals import Disturbances
from ..scenarios.schema import Scenario
from .engine import IN_PROCESS_ITERATION_COLUMNS, StepEngine, StepReport, ZoneAnswer, ZonePlanned

STRATEGIES = ("distributed", "decentralized", "centralized", "rule-based")


def stage_cost(scenario: Scenario, physics: BuildingPhysics, outcome: StepOutcome, state_end: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """The controllers' objective (Eq. 2 without ADMM terms) for one step, from what the plant measured:
    weighted energy in kWh + theta * sum of squared end-of-step comfort violations + the linear
    weight * the step's discomfort integral (K h, the KPI's own measure)."""
    costs = scenario.costs
    heat = np.clip(outcome.heat_J, 0.0, None)
    energy_kWh = (
        costs.convector_weight * heat[:, HEAT.convector] + costs.cca_weight * heat[:, HEAT.cca] + costs.light_weight * heat[:, HEAT.light]
    ).sum() / 3.6e6
    model = physics.building_model
    air = np.array([state_end[model.index(air_node(r))] for r in physics.room_ids])
    violation = np.maximum(0.0, lower - air) + np.maximum(0.0, air - upper)
    return float(energy_kWh + costs.discomfort_weight * np.sum(violation**2) + costs.discomfort_linear_weight * np.sum(outcome.discomfort_Kh))


def timeseries_row(scenario: Scenario, physics: BuildingPhysics, step: int, disturbances: Disturbances, report: StepReport, outcome: StepOutcome) -> dict:
    """One row of timeseries.csv (see architecture.md) for step ``step``."""
    dt = scenario.sampling_s
    start = pd.Timestamp(scenario.start) + pd.Timedelta(seconds=step * dt)
    model = physics.building_model
    lower = disturbances.comfort_lower_K[:, step]
    upper = disturbances.comfort_upper_K[:, step]
    row = {"step": step, "time_s": step * dt, "datetime": start.isoformat(), "outdoor_temperature_K": float(disturbances.outdoor_temperature_K[step])}
    for r, rid in enumerate(physics.room_ids):
        u = report.inputs[r]
        irradiance = float(disturbances.facade_irradiance_W_m2[r, step])
        row[f"{rid}.air_temperature_K"] = float(outcome.state[model.index(air_node(rid))])
        row[f"{rid}.comfort_lower_K"] = float(lower[r])
        row[f"{rid}.comfort_upper_K"] = float(upper[r])
        row[f"{rid}.occupants"] = float(disturbances.occupants[r, step])
        row[f"{rid}.facade_irradiance_W_m2"] = irradiance
        for name, value in zip(INPUT_NAMES, u):
            row[f"{rid}.{name}"] = float(value)
        row[f"{rid}.cca_local_mass_flow_kg_s"] = float(report.cca_local.get(rid, np.nan))
        row[f"{rid}.daylight_illuminance_lux"] = float(physics.daylight_illuminance(rid, u[INPUT.blind_position], u[INPUT.slat_angle_deg], irradiance))
        for c, category in enumerate(HEAT_CATEGORIES):
            row[f"{rid}.heat_{category}_W"] = float(outcome.heat_J[r, c] / dt)
        row[f"{rid}.light_power_W"] = row[f"{rid}.heat_light_W"]
        row[f"{rid}.discomfort_Kh"] = float(outcome.discomfort_Kh[r])
        row[f"{rid}.fallback"] = int(rid in report.fallback)
        row[f"{rid}.predicted_air_temperature_K"] = float(report.predicted_air_K.get(rid, np.nan))
    for circuit in scenario.cca_circuits:
        row[f"{circuit.id}.cca_global_mass_flow_kg_s"] = float(report.cca_global.get(circuit.id, np.nan))
    row.update(
        iterations=report.iterations,
        primal_residual=report.primal_residual,
        dual_residual=report.dual_residual,
        nash_residual=report.nash_residual,
        computation_s=report.computation_s,
        stage_cost=stage_cost(scenario, physics, outcome, outcome.state, lower, upper),
    )
    return row


def timeseries_columns(scenario: Scenario, physics: BuildingPhysics, disturbances: Disturbances, state: np.ndarray) -> list[str]:
    """The columns of timeseries.csv, also for a run that ended before its first step did."""
    n_rooms = len(physics.room_ids)
    empty = StepOutcome(state=np.asarray(state, float), heat_J=np.zeros((n_rooms, len(HEAT_CATEGORIES))), discomfort_Kh=np.zeros(n_rooms), stored_J=0.0)
    return list(timeseries_row(scenario, physics, 0, disturbances, StepReport(inputs=np.zeros((n_rooms, len(INPUT_NAMES)))), empty))


def apply_cca(scenario: Scenario, physics: BuildingPhysics, inputs: np.ndarray, cca_by_circuit: dict[str, float]) -> np.ndarray:
    """Every room of a circuit receives that circuit's mass flow."""
    out = inputs.copy()
    for r, rid in enumerate(physics.room_ids):
        out[r, INPUT.cca_mass_flow_kg_s] = cca_by_circuit[scenario.circuit_of(rid).id]
    return out


def air_of(physics: BuildingPhysics, state: np.ndarray) -> dict[str, float]:
    """Room -> its air temperature in a building state."""
    model = physics.building_model
    return {r: float(state[model.index(air_node(r))]) for r in physics.room_ids}


class RuleBasedStrategy:
    """Thermostats and a heating curve: they read each room's measured air.

    Every strategy's ``observe(step, rooms)`` takes what the building measured at the end of a step
    (``PlantSignals.rooms``, as the zone agents get it) and ``decide(step, state, disturbances)``
    decides the next one; ``state`` None decides from what the strategy observed (the closed loop),
    a building state decides from that state as if measured in full (what-if calls: tests, benchmarks)."""

    def __init__(self, physics: BuildingPhysics):
        self.physics = physics
        self.controller = RuleBasedController(physics, physics.scenario.sampling_s)
        self.measured_air = {r.id: float(r.initial_temperature_K) for r in physics.scenario.rooms}

    def observe(self, step: int, rooms: Mapping[str, RoomSignals]) -> None:
        self.measured_air.update({rid: float(room.measured["air_temperature_K"]) for rid, room in rooms.items()})

    def decide(self, step: int, state: np.ndarray | None, disturbances: Disturbances) -> StepReport:
        return self.decide_from_air(step, self.measured_air if state is None else air_of(self.physics, state), disturbances)

    def decide_from_air(self, step: int, air: dict[str, float], disturbances: Disturbances) -> StepReport:
        inputs = self.controller.act(air, disturbances, step)
        sc = self.physics.scenario
        cca = {c.id: float(np.mean([inputs[self.physics.room_ids.index(r), INPUT.cca_mass_flow_kg_s] for r in c.rooms])) for c in sc.cca_circuits}
        return StepReport(inputs=apply_cca(sc, self.physics, inputs, cca), cca_global=cca)


class CentralizedStrategy:
    """One NLP for the building, from one building-wide state estimator (``agents.estimator``)."""

    def __init__(self, physics: BuildingPhysics):
        self.physics = physics
        self.problem = CentralizedProblem(physics)
        self.rule_based = RuleBasedController(physics, physics.scenario.sampling_s)
        self.estimator = building_estimator(physics)
        self.estimator.start_of_run()

    def observe(self, step: int, rooms: Mapping[str, RoomSignals]) -> None:
        self.estimator.observe(step, rooms)

    def decide(self, step: int, state: np.ndarray | None, disturbances: Disturbances) -> StepReport:
        sc = self.physics.scenario
        if state is None:
            state = self.estimator.estimate
        window = disturbances.window(step, sc.horizon_steps)
        self.problem.begin_step()
        gain = self.estimator.heat_gain_W if state is self.estimator.estimate else None
        solution = self.problem.solve(self.problem.parameters(state, window, air_heat_gain_W=gain), self.problem.cold_guess(state, window))
        row = {
            "step": step,
            "iteration": 1,
            "zone": "building",
            "solve_s": solution.solve_s,
            "ipopt_iterations": solution.iterations,
            "status": solution.status,
            "success": solution.success,
            "primal_residual": np.nan,
            "nash_residual": np.nan,
            "dual_residual": np.nan,
            "converged": True,
        }
        if not solution.success:
            self.problem.reset()
            report = RuleBasedStrategy(self.physics).decide_from_air(step, air_of(self.physics, state), disturbances)
            report.fallback = set(self.physics.room_ids)
            report.events.append({"step": step, "event": "solver_failure", "zone": "building", "status": solution.status})
            report.iteration_rows.append(row)
            return report
        inputs = solution.inputs[0]
        cca = {c.id: float(inputs[self.physics.room_ids.index(c.rooms[0]), INPUT.cca_mass_flow_kg_s]) for c in sc.cca_circuits}
        predicted = {r: float(solution.air_at_interval_ends()[0, i]) for i, r in enumerate(self.physics.room_ids)}
        return StepReport(inputs=inputs, cca_global=cca, predicted_air_K=predicted, iteration_rows=[row])


class ZoneStrategy:
    """Decentralized (each room alone, applied CCA = mean of the local copies) and distributed
    (Nash exchange of air trajectories + consensus ADMM on the CCA, Algorithm 1), in one process:
    the step is :class:`~.engine.StepEngine`'s, the answers come from each room's ZoneController."""

    def __init__(self, physics: BuildingPhysics, mode: str):
        self.physics, self.mode = physics, mode
        self.zones = {r: ZoneController(physics, r, mode) for r in physics.room_ids}
        self.engine = StepEngine(physics.scenario, admm=mode == "distributed")
        self.last_outcomes: dict[str, ZoneOutcome] = {}  # room -> its outcome in the last iteration of the last step
        self.measured_air = {r.id: float(r.initial_temperature_K) for r in physics.scenario.rooms}

    def observe(self, step: int, rooms: Mapping[str, RoomSignals]) -> None:
        """Each zone's estimator folds in the step's signals, as its agent does before its next solve."""
        for zone in self.zones.values():
            zone.estimator.observe(step, rooms)
        self.measured_air.update({rid: float(room.measured["air_temperature_K"]) for rid, room in rooms.items()})

    def decide(self, step: int, state: np.ndarray | None, disturbances: Disturbances) -> StepReport:
        sc = self.physics.scenario
        N = sc.horizon_steps
        window = disturbances.window(step, N)
        for zone in self.zones.values():
            zone.begin_step()
        engine = self.engine
        engine.begin_step(step, self.physics.room_ids)
        measured_air = self.measured_air if state is None else air_of(self.physics, state)
        zone_states = {r: z.estimator.estimate if state is None else z.state_from_building(state) for r, z in self.zones.items()}
        events: list[dict] = []
        outcomes: dict[str, ZoneOutcome] = {}
        for k in range(1, engine.max_iterations + 1):
            # Jacobi: the neighbours' trajectories of the iteration before (in iteration 1: of the step before, shifted)
            shared = engine.previous or {r: np.full((N, sc.collocation_points), measured_air[r]) for r in self.physics.room_ids}
            outcomes = {}
            for rid, zone in self.zones.items():
                neighbour_air = np.stack([shared[n] for n in zone.neighbours], axis=2) if zone.neighbours else None
                z, dual = engine.targets(rid)
                outcomes[rid] = zone.solve(step, zone_states[rid], window, neighbour_air, z, dual, sc.admm.rho)
            update = engine.iterate(
                k, {r: ZoneAnswer(o.cca_local, o.air_trajectory, o.solve_s, o.ipopt_iterations, o.status, not o.failed) for r, o in outcomes.items()}
            )
            events += [{"step": step, "event": e.event, "zone": e.zone, **e.details, "iteration": e.iteration} for e in update.events]
            if update.status != "continue":
                break
        self.last_outcomes = outcomes
        report = engine.finish({r: ZonePlanned(o.inputs[0], o.cca_local[0], fallback=o.failed) for r, o in outcomes.items()})
        report.events += events
        report.inputs = apply_cca(sc, self.physics, report.inputs, report.cca_global)
        return report


def make_strategy(physics: BuildingPhysics, strategy: str):
    if strategy == "rule-based":
        return RuleBasedStrategy(physics)
    if strategy == "centralized":
        return CentralizedStrategy(physics)
    if strategy in ("distributed", "decentralized"):
        return ZoneStrategy(physics, strategy)
    raise ValueError(f"unknown strategy {strategy!r}; choose one of {', '.join(STRATEGIES)}")


@dataclass
class RunResult:
    scenario: Scenario
    strategy: str
    timeseries: pd.DataFrame
    iterations: pd.DataFrame
    events: list[dict]
    computation_s: float
    final_state: np.ndarray


ProgressCallback = Callable[[int, int, StepReport], None]


def run_closed_loop(
    scenario: Scenario, strategy: str, steps: int | None = None, progress: ProgressCallback | None = None, physics: BuildingPhysics | None = None
) -> RunResult:
    """Run ``strategy`` on the scenario's plant for ``steps`` sampling periods (default: its duration)."""
    if scenario.plant.kind != "model":
        raise ValueError(
            f"plant.kind: the in-process closed loop simulates the scenario's own model; run an {'FMU' if scenario.plant.kind == 'fmu' else 'EnergyPlus'} "
            "plant on the bus (dmpc run, without --in-process)"
        )
    steps = scenario.steps if steps is None else steps
    physics = physics or BuildingPhysics(scenario)
    simulator = BuildingSimulator(plant_physics(scenario, physics), scenario.sampling_s)  # [plant.multipliers] apply to the plant only
    disturbances = disturbances_for(scenario, steps + scenario.horizon_steps)
    controller = make_strategy(physics, strategy)
    sensors = Sensors(physics)  # the controllers see what the plant process would publish on plant/signals
    state = simulator.initial_state
    rows, iteration_rows, events = [], [], []
    computation = 0.0
    for step in range(steps):
        started = time.perf_counter()
        report = controller.decide(step, None, disturbances)
        report.computation_s = time.perf_counter() - started
        computation += report.computation_s
        outcome = simulator.step_through(state, report.inputs, disturbances, step)
        controller.observe(step, sensors.read(step, outcome.state, report.inputs, plant_disturbances(disturbances, step), disturbances.door_open[:, step]))
        rows.append(timeseries_row(scenario, physics, step, disturbances, report, outcome))
        iteration_rows += report.iteration_rows
        events += [{"time": time.time(), **e} for e in report.events]
        state = outcome.state
        if progress is not None:
            progress(step, steps, report)
    iterations = pd.DataFrame(iteration_rows, columns=IN_PROCESS_ITERATION_COLUMNS)
    return RunResult(scenario, strategy, pd.DataFrame(rows), iterations, events, computation, state)
