"""The closed loop in one process: every strategy (distributed = Nash + ADMM, decentralized,
centralized, rule-based) decides here and the scenario's plant is simulated here, through the step
loop the bus coordinator runs too (``coordinator.loop``), so their KPIs compare like with like.
"""

from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Mapping

import numpy as np
import pandas as pd

from .centralized import CentralizedProblem
from ..agents.estimator import building_estimator
from ..agents.zone import ZoneController, ZoneOutcome
from ..identify.excite import Excitation
from ..messages import RoomSignals
from ..model.physics import INPUT, BuildingPhysics, air_node
from ..output.rundir import EventLog
from ..plant.rule_based import RuleBasedController
from ..plant.mismatch import plant_physics
from ..plant.sensors import Sensors
from ..plant.simulator import BuildingSimulator, StepOutcome, plant_disturbances
from ..plant.supply import deliverable_inputs
from ..plant.disturbances import disturbances_for
from ..plant.signals import Disturbances
from ..scenarios.schema import Scenario
from .engine import IN_PROCESS_ITERATION_COLUMNS, NO_RESIDUALS, StepEngine, StepEvent, StepReport, ZoneAnswer, ZonePlanned, iteration_row
from .loop import ProgressCallback, RunLog, run_steps
from .strategies import STRATEGIES, ZONE_STRATEGIES


def apply_cca(scenario: Scenario, physics: BuildingPhysics, inputs: np.ndarray, cca_by_circuit: dict[str, float]) -> np.ndarray:
    """Every room of a circuit receives that circuit's mass flow; a room in no circuit none."""
    out = inputs.copy()
    for r, rid in enumerate(physics.room_ids):
        circuit = scenario.circuit_of(rid)
        out[r, INPUT.cca_mass_flow_kg_s] = 0.0 if circuit is None else cca_by_circuit[circuit.id]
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

    def catch_up(self, step: int, decided: bool, rooms: Mapping[str, RoomSignals] | None, disturbances: Disturbances) -> None:
        """Go through a step of a run this strategy takes over (a resumed coordinator), as it went:
        decided here (``decided``: its PI integrals, filtered outdoor temperature and blinds move on,
        from the air it had measured) and the signals measured after it observed (``rooms``, None
        where they never came); the decision itself is thrown away, the plant applied the recorded one."""
        if decided:
            self.decide(step, None, disturbances)
        if rooms is not None:
            self.observe(step, rooms)

    def decide_from_air(self, step: int, air: dict[str, float], disturbances: Disturbances) -> StepReport:
        inputs = self.controller.act(air, disturbances, step)
        sc = self.physics.scenario
        cca = {c.id: float(np.mean([inputs[self.physics.room_ids.index(r), INPUT.cca_mass_flow_kg_s] for r in c.rooms])) for c in sc.cca_circuits}
        return StepReport(inputs=apply_cca(sc, self.physics, inputs, cca), cca_global=cca)


class ExcitationStrategy:
    """``dmpc excite``'s identification experiment (:class:`~dmpc.identify.excite.Excitation`) as the
    building's one controller of a bus run on a plant that is not the scenario's own model."""

    def __init__(self, physics: BuildingPhysics, steps: int, seed: int = 0):
        self.physics = physics
        self.excitation = Excitation(physics.scenario, steps, seed)
        self.measured_air = {r.id: float(r.initial_temperature_K) for r in physics.scenario.rooms}

    def observe(self, step: int, rooms: Mapping[str, RoomSignals]) -> None:
        self.measured_air.update({rid: float(room.measured["air_temperature_K"]) for rid, room in rooms.items()})

    def catch_up(self, step: int, decided: bool, rooms: Mapping[str, RoomSignals] | None, disturbances: Disturbances) -> None:
        """A step of a run taken over (a resumed coordinator): the sequences are drawn once, so only the air measured moves on."""
        if rooms is not None:
            self.observe(step, rooms)

    def decide(self, step: int, state: np.ndarray | None, disturbances: Disturbances) -> StepReport:
        inputs = self.excitation.inputs(step, self.measured_air if state is None else air_of(self.physics, state), disturbances)
        rooms = self.physics.room_ids
        cca = {c.id: float(inputs[rooms.index(c.rooms[0]), INPUT.cca_mass_flow_kg_s]) for c in self.physics.scenario.cca_circuits}
        return StepReport(inputs=inputs, cca_global=cca)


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

    def catch_up(self, step: int, decided: bool, rooms: Mapping[str, RoomSignals] | None, disturbances: Disturbances) -> None:
        """Go through a step of a run this strategy takes over (a resumed coordinator): its state between
        steps is the estimator's, which the signals alone move on; the NLP is not solved again (the
        next solve starts cold, from the estimate, as after a solver failure)."""
        if rooms is not None:
            self.observe(step, rooms)

    def decide(self, step: int, state: np.ndarray | None, disturbances: Disturbances) -> StepReport:
        sc = self.physics.scenario
        estimated = state is None  # from what the building measured, not a what-if state given in full
        if estimated:
            state = self.estimator.estimate
        window = disturbances.window(step, sc.horizon_steps)
        self.problem.begin_step()
        gain = self.estimator.heat_gain_W if estimated and self.problem.offset_free else None
        solution = self.problem.solve(self.problem.parameters(state, window, air_heat_gain_W=gain), self.problem.cold_guess(state, window))
        solve = ZoneAnswer(np.empty(0), None, solution.solve_s, solution.iterations, solution.status, solution.success)
        row = iteration_row(step, 1, "building", solve, NO_RESIDUALS, converged=True)
        if not solution.success:
            self.problem.reset()
            report = RuleBasedStrategy(self.physics).decide_from_air(step, air_of(self.physics, state), disturbances)
            report.fallback = set(self.physics.room_ids)
            report.events.append(StepEvent("solver_failure", "building", 1, solution.status))
            report.iteration_rows.append(row)
            return report
        inputs = solution.inputs[0]
        cca = {c.id: float(inputs[self.physics.room_ids.index(c.rooms[0]), INPUT.cca_mass_flow_kg_s]) for c in sc.cca_circuits}
        predicted = {r: float(solution.air_at_interval_ends()[0, i]) for i, r in enumerate(self.physics.room_ids)}
        gains = {} if gain is None else {r: float(g) for r, g in zip(self.physics.room_ids, gain)}
        return StepReport(inputs=inputs, cca_global=cca, predicted_air_K=predicted, heat_gain_W=gains, iteration_rows=[row])


class ZoneStrategy:
    """Decentralized (each room alone, applied CCA = mean of the local copies) and distributed
    (Nash or cooperative exchange of air trajectories + consensus ADMM on the CCA, Algorithm 1), in one process:
    the step is :class:`~.engine.StepEngine`'s, the answers come from each room's ZoneController."""

    def __init__(self, physics: BuildingPhysics, mode: str):
        self.physics, self.mode = physics, mode
        self.zones = {r: ZoneController(physics, r, mode) for r in physics.room_ids}
        self.engine = StepEngine(physics.scenario, admm=mode == "distributed")
        self.last_outcomes: dict[str, ZoneOutcome] = {}  # room -> its outcome in the last iteration of the last step
        self.cost_gradients: dict[str, tuple[int, dict[str, np.ndarray] | None]] = {}
        """Cooperative: room -> (step, its last published cost gradient by neighbour), as its neighbours hear it on the bus."""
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
        outcomes: dict[str, ZoneOutcome] = {}
        for k in range(1, engine.max_iterations + 1):
            # Jacobi: the neighbours' trajectories of the iteration before (in iteration 1: of the step before, shifted by the engine)
            latest = {r: (step, t) for r, t in engine.previous.items()}
            outcomes = {}
            for rid, zone in self.zones.items():
                z, dual = engine.targets(rid)
                neighbours = zone.neighbour_air(step, latest, measured_air.__getitem__)
                gradients = zone.gradients_on_own_air(self.cost_gradients)
                outcomes[rid] = zone.solve(step, zone_states[rid], window, neighbours, z, dual, engine.rho_of(rid), neighbour_gradients=gradients)
            self.cost_gradients.update({r: (step, o.cost_gradient) for r, o in outcomes.items()})  # None after a failed solve, as on the bus
            update = engine.iterate(
                k,
                {
                    r: ZoneAnswer(o.cca_local, o.air_trajectory, o.solve_s, o.ipopt_iterations, o.reported_status, not o.failed, self.zones[r].heat_gain_W)
                    for r, o in outcomes.items()
                },
            )
            if update.status != "continue":
                break
        self.last_outcomes = outcomes
        report = engine.finish({r: ZonePlanned(o.inputs[0], o.cca_local[0], fallback=o.failed) for r, o in outcomes.items()})
        report.inputs = apply_cca(sc, self.physics, report.inputs, report.cca_global)
        return report


def make_strategy(physics: BuildingPhysics, strategy: str, steps: int = 0, seed: int = 0):
    """The strategy's controller; ``steps`` and ``seed``: the identification experiment's length and draw."""
    if strategy == "rule-based":
        return RuleBasedStrategy(physics)
    if strategy == "centralized":
        return CentralizedStrategy(physics)
    if strategy in ZONE_STRATEGIES:
        return ZoneStrategy(physics, strategy)
    if strategy == "excite":
        return ExcitationStrategy(physics, steps, seed)
    raise ValueError(f"unknown strategy {strategy!r}; choose one of {', '.join(STRATEGIES)}")


@dataclass
class RunResult:
    scenario: Scenario
    strategy: str
    timeseries: pd.DataFrame
    iterations: pd.DataFrame
    events: list[dict]
    computation_s: float
    final_state: np.ndarray | None  # None for a run over the bus: the state is the plant process's


class InProcessSide:
    """The step loop's side in one process (:class:`~.loop.StepSide`): the strategy decides from what
    it observed, the scenario's plant (``[plant.multipliers]`` applied) is simulated, and its
    sensors' reading is what the strategy observes next, as the zone agents get it on ``plant/signals``.
    The plant applies what the circuits' pumps deliver (``plant.supply``), and that is what is recorded."""

    plant_in_computation = False

    def __init__(self, scenario: Scenario, physics: BuildingPhysics, strategy: str, disturbances: Disturbances, log: RunLog):
        self.disturbances, self.run_log = disturbances, log
        self.scenario, self.physics = scenario, physics
        self.simulator = BuildingSimulator(plant_physics(scenario, physics), scenario.sampling_s)
        self.controller = make_strategy(physics, strategy)
        self.sensors = Sensors(physics)
        self.state = self.simulator.initial_state

    def applied_alone(self, step: int) -> None:
        return None  # the simulated plant applies only what was decided

    def decide(self, step: int) -> StepReport:
        report = self.controller.decide(step, None, self.disturbances)
        for event in report.events:
            self.run_log.step_event(step, event)
        return report

    def apply(self, step: int, report: StepReport) -> StepOutcome:
        d = self.disturbances
        report.inputs = deliverable_inputs(self.scenario, self.physics.room_ids, report.inputs)  # what the circuits' pumps deliver
        outcome = self.simulator.step_through(self.state, report.inputs, d, step)
        self.controller.observe(step, self.sensors.read(step, outcome.state, report.inputs, plant_disturbances(d, step), d.door_open[:, step]))
        self.state = outcome.state
        return outcome

    def step_done(self, step: int, report: StepReport) -> None:
        pass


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
    disturbances = disturbances_for(scenario, steps + scenario.horizon_steps)
    log = RunLog(scenario, physics, disturbances, EventLog(), IN_PROCESS_ITERATION_COLUMNS)
    side = InProcessSide(scenario, physics, strategy, disturbances, log)
    run_steps(side, log, 0, steps, progress)
    return RunResult(scenario, strategy, log.timeseries(side.state), log.iterations(), log.events.records, log.computation_s, side.state)
