"""The rows of ``timeseries.csv``: one per MPC step, from what the controller decided (a
:class:`~dmpc.coordinator.engine.StepReport`) and what the plant did (a
:class:`~dmpc.plant.simulator.StepOutcome`); the same for every strategy, in-process or on the bus."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from ..coordinator.engine import StepReport
from ..model.physics import HEAT, HEAT_CATEGORIES, INPUT, INPUT_NAMES, BuildingPhysics, air_node
from ..plant.simulator import StepOutcome
from ..scenarios.schema import Scenario

if TYPE_CHECKING:
    from ..plant.signals import Disturbances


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
    """One row of timeseries.csv for step ``step``."""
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
        row[f"{rid}.estimated_heat_gain_W"] = float(report.heat_gain_W.get(rid, np.nan))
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
