"""``dmpc replay --zone Z --step K --iteration J``: one zone subproblem solved again, cold, from the
inputs it had in one recorded iteration, compared with the answer it published.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..agents.forecast import ForecastWindow
from ..agents.zone import ZoneController
from ..model.horizon import shift_horizon
from ..model.physics import BuildingPhysics
from .reconstruct import RunIndex
from .record import Record


@dataclass
class ZoneResolve:
    zone: str
    step: int
    iteration: int
    status: str
    success: bool
    ipopt_iterations: int
    solve_s: float
    objective: float
    recorded_status: str
    recorded_ipopt_iterations: int
    recorded_solve_s: float
    recorded_objective: float
    recorded_warm_start: bool
    cca_max_abs_diff_kg_s: float
    temperature_max_abs_diff_K: float
    inputs_from: list[str]
    """Where each input of the re-solve came from, for the printout."""
    gradient_max_abs_diff_per_K: float | None = None
    """Cooperative ([admm] thermal_coupling): max |neighbours' cost gradient the re-solve used - the one the zone published it used|, objective units per K."""


def resolve_zone(record: Record, zone: str, step: int, iteration: int) -> ZoneResolve:
    """Solve zone ``zone``'s subproblem of (``step``, ``iteration``) again, cold, from the inputs the
    zone agent had (``agents/process.py``): the state it solved from (its estimate, which it published
    with its trajectory; in records from before estimators the plant measurement of step-1, or the
    scenario's initial state at step 0), its forecast of the step, its neighbours' trajectories of
    the iteration before (for iteration 1 the last ones of the step before, shifted one interval; a
    neighbour not taking part, or never heard of, at its measured air temperature) and the global CCA
    and its dual from the coordinator's update before (for iteration 1 the previous step's last,
    shifted; zeros at step 0); cooperative, its neighbours' cost gradients from those same messages
    and, for the damping, the gradient its own solve before used."""
    scenario = record.scenario()
    if zone not in scenario.room_ids:
        raise ValueError(f"unknown zone {zone!r}; scenario {scenario.name!r} has {', '.join(scenario.room_ids)}")
    index = RunIndex.of(record)
    recorded_cca = index.cca.get((step, iteration, zone))
    recorded_temperature = index.temperatures.get((step, iteration, zone))
    if recorded_cca is None or recorded_temperature is None:
        solved = sorted((j, k) for j, k, z in index.cca if z == zone)
        span = f"from (step {solved[0][0]}, iteration {solved[0][1]}) to (step {solved[-1][0]}, iteration {solved[-1][1]})" if solved else "none"
        raise ValueError(f"the record has no answer of {zone} for step {step}, iteration {iteration} (its solves: {span})")
    physics = BuildingPhysics(scenario)
    controller = ZoneController(physics, zone, record.strategy)
    N = scenario.horizon_steps
    sources = []

    previous_measurement = index.measurements.get(step - 1)
    if recorded_temperature.message.initial_state_K is not None:
        zone_state = np.asarray(recorded_temperature.message.initial_state_K, float)
        sources.append("state: the zone's own estimate, as it published it with its trajectory")
    elif previous_measurement is None:  # a record from before the zones estimated their state
        zone_state = physics.initial_state(controller.problem.model.nodes)
        sources.append("state: the scenario's initial state")
    else:
        zone_state = np.asarray(previous_measurement.message.rooms[zone].state_K, float)
        sources.append(f"state: plant measurement of step {step - 1}")

    previous_signals = index.signals.get(step - 1)

    def measured_air(room: str) -> float:
        """What the zone was told (the plant's signals), or in a record from before them the plant's air."""
        if previous_signals is not None and room in previous_signals.message.rooms:
            return float(previous_signals.message.rooms[room].measured["air_temperature_K"])
        if previous_measurement is not None and room in previous_measurement.message.rooms:
            return float(previous_measurement.message.rooms[room].air_temperature_K)
        return float(scenario.room(room).initial_temperature_K)

    forecast = index.forecasts.get((step, zone))
    if forecast is None:
        raise ValueError(f"the record has no forecast of step {step} for {zone}")
    window = ForecastWindow.from_forecast(scenario, zone, forecast.message)
    sources.append(f"forecast: plant forecast of step {step}")

    participants = index.step_starts[step].message.participants
    latest, published = {}, {}
    for nb in controller.neighbours:
        heard = [key for key in index.temperatures if key[2] == nb and key[:2] < (step, iteration)]
        if nb not in participants or not heard:
            sources.append(f"neighbour {nb}: held at its measured air temperature")
            continue
        msg_step, msg_iteration, _ = max(heard)
        latest[nb] = (msg_step, index.temperatures[(msg_step, msg_iteration, nb)].message.trajectory_K)
        exchanged = index.temperatures[(msg_step, msg_iteration, nb)].message.cost_gradients
        published[nb] = (msg_step, exchanged.to_neighbours_per_K if exchanged is not None else None)
        shift = min(step - msg_step, N - 1)
        sources.append(f"neighbour {nb}: trajectory of step {msg_step}, iteration {msg_iteration}" + (f", shifted {shift} interval(s)" if shift else ""))
    neighbour_air = controller.neighbour_air(step, latest, measured_air)
    gradients = None
    if controller.cooperative:
        gradients = controller.gradients_on_own_air(published)
        heard = ", ".join(f"{nb}'s of step {published[nb][0]}" for nb in gradients) or "none"
        sources.append(f"neighbours' cost gradient on {zone}'s air: {heard}, as they published it with their trajectories")
        own = [key for key in index.temperatures if key[2] == zone and key[:2] < (step, iteration)]
        if own:  # the base of the damping (sensitivity_step): the gradient the zone's solve before used
            before = index.temperatures[max(own)].message
            if before.cost_gradients is not None:
                controller.used_gradient = (before.step, np.asarray(before.cost_gradients.on_own_air_per_K, float))

    in_circuit = scenario.circuit_of(zone)
    circuit = in_circuit.id if in_circuit is not None else None  # a room in no circuit: no global CCA, no dual
    updates = sorted(((j, k), r.message) for j, by_k in index.iterations.items() for k, r in by_k.items() if (j, k) < (step, iteration))
    z, dual = np.zeros(N), np.zeros(N)
    z_from = dual_from = None
    for (j, k), update in updates:
        if circuit is not None and circuit in update.global_cca_kg_s:
            z, z_from = np.asarray(update.global_cca_kg_s[circuit], float), (j, k)
        if zone in update.duals:
            dual, dual_from = np.asarray(update.duals[zone], float), (j, k)
    if updates and updates[-1][0][0] < step:
        z, dual = shift_horizon(z), shift_horizon(dual)
    for name, origin in (("global CCA", z_from), ("dual", dual_from)):
        if circuit is None:
            sources.append(f"{name}: none (the room is in no CCA circuit)")
        elif origin is None:
            sources.append(f"{name}: zeros (no coordinator update before)")
        else:
            sources.append(f"{name}: coordinator update of step {origin[0]}, iteration {origin[1]}" + (", shifted one interval" if origin[0] < step else ""))

    gain = recorded_temperature.message.heat_gain_W
    if controller.problem.offset_free:
        sources.append(f"heat gain: the zone's estimate, {gain:.1f} W, as it published it" if gain is not None else "heat gain: none published, 0 W")
    # the penalty the zone solved with: StepStart's for iteration 1, else the update before's (None in either: the scenario's)
    if iteration == 1:
        rho_by_circuit = index.step_starts[step].message.rho
    else:
        update = index.iterations.get(step, {}).get(iteration - 1)
        rho_by_circuit = update.message.rho if update is not None else None
    rho = float(rho_by_circuit[circuit]) if rho_by_circuit is not None and circuit in rho_by_circuit else scenario.admm.rho
    if rho != scenario.admm.rho:
        sources.append(f"rho: {rho:g}, the coordinator's (adaptive penalty)")
    outcome = controller.solve(step, zone_state, window, neighbour_air, z, dual, rho, 0.0 if gain is None else gain, neighbour_gradients=gradients)
    cca_message, temperature_message = recorded_cca.message, recorded_temperature.message
    used = outcome.neighbour_cost_gradient
    recorded_used = temperature_message.cost_gradients.on_own_air_per_K if temperature_message.cost_gradients is not None else None
    gradient_diff = None if used is None or recorded_used is None else float(np.max(np.abs(used - recorded_used)))
    first_solve = min(key for key in index.cca if key[2] == zone) == (step, iteration, zone)
    return ZoneResolve(
        zone=zone,
        step=step,
        iteration=iteration,
        status=outcome.status,
        success=not outcome.failed,
        ipopt_iterations=outcome.ipopt_iterations,
        solve_s=outcome.solve_s,
        objective=float(outcome.solution.objective) if outcome.solution else float("nan"),
        recorded_status=cca_message.solver_status,
        recorded_ipopt_iterations=cca_message.solver_iterations,
        recorded_solve_s=cca_message.solve_time_s,
        recorded_objective=cca_message.objective,
        recorded_warm_start=scenario.solver.warm_start and not first_solve,
        cca_max_abs_diff_kg_s=float(np.max(np.abs(outcome.cca_local - cca_message.mass_flow_kg_s))),
        temperature_max_abs_diff_K=float(np.max(np.abs(outcome.air_trajectory - temperature_message.trajectory_K))),
        inputs_from=sources,
        gradient_max_abs_diff_per_K=gradient_diff,
    )


def format_resolve(result: ZoneResolve) -> str:
    warm = "warm-started from the zone's previous solve" if result.recorded_warm_start else "cold, like this one"
    lines = [f"re-solved {result.zone}, step {result.step}, iteration {result.iteration}, cold, from the recorded inputs:"]
    lines += [f"  {source}" for source in result.inputs_from]
    lines += [
        f"solver    now: {result.status} ({'success' if result.success else 'FAILED'}), {result.ipopt_iterations} IPOPT iterations, "
        f"{result.solve_s:.2f} s, objective {result.objective:.9g}",
        f"          recorded: {result.recorded_status}, {result.recorded_ipopt_iterations} IPOPT iterations, "
        f"{result.recorded_solve_s:.2f} s, objective {result.recorded_objective:.9g} ({warm})",
        f"difference to the recorded answer: max |d CCA copy| {result.cca_max_abs_diff_kg_s:.3e} kg/s, "
        f"max |d air trajectory| {result.temperature_max_abs_diff_K:.3e} K, "
        f"|d objective| {abs(result.objective - result.recorded_objective):.3e}",
    ]
    if result.gradient_max_abs_diff_per_K is not None:
        lines.append(f"neighbours' cost gradient used: max |d| {result.gradient_max_abs_diff_per_K:.3e} per K against the one the zone published")
    return "\n".join(lines)
