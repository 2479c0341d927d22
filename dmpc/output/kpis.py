"""Key performance indicators of one closed-loop run, as ``kpis.json`` holds them.

The input is the closed-loop driver's per-step ``timeseries`` frame (columns such as
``<room>.heat_cca_W``, ``<room>.discomfort_Kh``, ``<circuit>.cca_global_mass_flow_kg_s``,
``iterations``, ``stage_cost``) and its per-(step, iteration, zone) ``iterations`` frame.
Every returned value is a plain JSON type; a quantity that does not exist for a run (no local
CCA copies, no steps) is ``None``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import pandas as pd

from dmpc.scenarios.schema import Scenario

ENERGY_SOURCES = ("cca", "convector", "light")
"""The consumers counted in ``energy_kJ``, in the paper's order."""


def compute_kpis(
    timeseries: pd.DataFrame, iterations: pd.DataFrame, scenario: Scenario, strategy: str, computation_s: float, extra: dict | None = None
) -> dict:
    """The run's KPIs (the architecture's ``kpis.json`` keys), with ``extra`` merged in last.

    Energy: per room and step, the step-mean CCA heat, convector heat and lighting electric power
    are each clipped at 0 (only heat delivered into the room is consumption; a CCA core colder
    than the room that takes heat back is not negative energy use), weighted with
    ``scenario.costs`` (``cca_weight``, ``convector_weight``, ``light_weight``) and integrated over
    ``sampling_s``: ``energy_kJ``. ``energy_kJ_by_source`` holds the same clipped integrals
    unweighted; ``energy_kWh`` is ``energy_kJ`` in kWh and ``energy_kWh_per_m2`` divides it by the
    scenario's total floor area (BOPTEST reports energy per m2).

    Discomfort: the plant's exact per-step integrals ``<room>.discomfort_Kh`` summed over steps
    (``discomfort_Kh_by_zone``) and rooms (``discomfort_Kh``); ``discomfort_Kh_per_zone`` is that sum
    over the number of rooms, BOPTEST's ``tdis_tot``.

    Consensus: ``<room>.cca_local_mass_flow_kg_s`` minus the applied global flow of the room's
    circuit, pooled over every step and room where both are known; ``None`` when the strategy
    produced no local copies.

    ``cca_heat_share``: the CCA's share of the (unweighted, clipped) heat from CCA and convectors;
    ``cca_peak_mass_flow_kg_s``: the largest applied CCA flow of any room; ``computation_s_per_step_median``
    and ``_p90``: the controller's time per MPC step (``computation_s`` column).

    ``time_ratio`` is ``computation_s`` over the simulated time; ``steps_at_iteration_cap`` counts
    steps that used ``scenario.admm.max_iterations`` ADMM iterations (distributed only, else 0).
    Missing numbers (NaN) in a step count as nothing in the sums.
    """
    room_ids = scenario.room_ids
    steps = len(timeseries)
    sampling_s = float(scenario.sampling_s)
    simulated_s = steps * sampling_s

    energy_kJ_by_source = {source: _consumed_energy_kJ(timeseries, room_ids, source, sampling_s) for source in ENERGY_SOURCES}
    costs = scenario.costs
    source_weights = {"cca": costs.cca_weight, "convector": costs.convector_weight, "light": costs.light_weight}
    energy_kJ = sum(source_weights[s] * energy_kJ_by_source[s] for s in ENERGY_SOURCES)
    floor_area_m2 = sum(room.floor_area_m2 for room in scenario.rooms)

    discomfort_Kh_by_zone = {room: float(np.nansum(_column(timeseries, f"{room}.discomfort_Kh"))) for room in room_ids}
    discomfort_Kh = sum(discomfort_Kh_by_zone.values())

    iterations_per_step = _column(timeseries, "iterations")
    if strategy == "distributed":
        steps_at_iteration_cap = int((iterations_per_step >= scenario.admm.max_iterations).sum())
    else:
        steps_at_iteration_cap = 0

    consensus_errors = _consensus_errors(timeseries, scenario)
    if consensus_errors.size:
        consensus_mae = float(np.mean(np.abs(consensus_errors)))
        consensus_rmse = float(np.sqrt(np.mean(consensus_errors**2)))
    else:
        consensus_mae = consensus_rmse = None

    if "success" in iterations.columns:
        solver_failures = int((~iterations["success"].astype(bool)).sum())
    else:
        solver_failures = 0
    if "status" in iterations.columns:
        solver_status_counts = {str(status): int(count) for status, count in iterations["status"].value_counts().items()}
    else:
        solver_status_counts = {}

    heat_kJ = energy_kJ_by_source["cca"] + energy_kJ_by_source["convector"]
    # read where present: every run directory has them, a table a user builds by hand may not
    cca_flows = [_column(timeseries, f"{room}.cca_mass_flow_kg_s") for room in room_ids if f"{room}.cca_mass_flow_kg_s" in timeseries.columns]
    step_computation = _column(timeseries, "computation_s").dropna() if "computation_s" in timeseries.columns else pd.Series(dtype=float)

    kpis = {
        "strategy": strategy,
        "zones": len(room_ids),
        "steps": steps,
        "sampling_s": sampling_s,
        "simulated_s": simulated_s,
        "energy_kJ": energy_kJ,
        "energy_kJ_by_source": energy_kJ_by_source,
        "energy_kWh": energy_kJ / 3600.0,
        "energy_kWh_per_m2": energy_kJ / 3600.0 / floor_area_m2,
        "cca_heat_share": energy_kJ_by_source["cca"] / heat_kJ if heat_kJ > 0 else None,
        "cca_peak_mass_flow_kg_s": float(max(np.nanmax(flow) for flow in cca_flows)) if steps and cca_flows else None,
        "discomfort_Kh": discomfort_Kh,
        "discomfort_Kh_per_zone": discomfort_Kh / len(room_ids),
        "discomfort_Kh_by_zone": discomfort_Kh_by_zone,
        "computation_s": float(computation_s),
        "time_ratio": computation_s / simulated_s if simulated_s > 0 else None,
        "computation_s_per_step_median": float(step_computation.median()) if len(step_computation) else None,
        "computation_s_per_step_p90": float(step_computation.quantile(0.9)) if len(step_computation) else None,
        "closed_loop_cost": float(np.nansum(_column(timeseries, "stage_cost"))),
        "iterations_mean": iterations_per_step.mean() if steps else None,
        "iterations_max": iterations_per_step.max() if steps else None,
        "steps_at_iteration_cap": steps_at_iteration_cap,
        "consensus_mae": consensus_mae,
        "consensus_rmse": consensus_rmse,
        "solver_failures": solver_failures,
        "solver_status_counts": solver_status_counts,
        "fallback_steps_by_zone": {room: int(np.nansum(_column(timeseries, f"{room}.fallback"))) for room in room_ids},
    }
    kpis.update(extra or {})
    return to_json_value(kpis)


def metered_energy_kpis(metered_J: Mapping[str, float]) -> dict:
    """The plant's own meters over the run (an EnergyPlus plant's, e.g. 'Electricity:HVAC'), kWh, under
    ``metered_energy_kWh``; ``energy_kJ`` stays the emitter heat delivered to the rooms. Nothing for a
    plant without meters."""
    if not metered_J:
        return {}
    return {"metered_energy_kWh": {meter: joules / 3.6e6 for meter, joules in metered_J.items()}}


def to_json_value(value):
    """``value`` with numpy scalars and arrays made Python types, NaN and infinities made ``None``."""
    if isinstance(value, Mapping):
        return {str(key): to_json_value(item) for key, item in value.items()}
    if isinstance(value, (list, tuple, np.ndarray, pd.Series)):
        return [to_json_value(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is pd.NA or value is pd.NaT:
        return None
    return value


def _column(timeseries: pd.DataFrame, name: str) -> pd.Series:
    if name not in timeseries.columns:
        raise KeyError(f"timeseries has no column {name!r}")
    return pd.to_numeric(timeseries[name], errors="coerce")


def _consumed_energy_kJ(timeseries: pd.DataFrame, room_ids: list[str], source: str, sampling_s: float) -> float:
    column = "light_power_W" if source == "light" else f"heat_{source}_W"
    consumed_W = sum(float(np.nansum(_column(timeseries, f"{room}.{column}").clip(lower=0.0))) for room in room_ids)
    return consumed_W * sampling_s / 1000.0


def _consensus_errors(timeseries: pd.DataFrame, scenario: Scenario) -> np.ndarray:
    """Local CCA copy minus applied global flow, kg/s, for every (step, room) where both are finite."""
    errors = []
    for room in scenario.room_ids:
        circuit = scenario.circuit_of(room)
        if circuit is None:  # no CCA, no consensus
            continue
        local = _column(timeseries, f"{room}.cca_local_mass_flow_kg_s").to_numpy(dtype=float)
        applied_global = _column(timeseries, f"{circuit.id}.cca_global_mass_flow_kg_s").to_numpy(dtype=float)
        known = np.isfinite(local) & np.isfinite(applied_global)
        errors.append(local[known] - applied_global[known])
    return np.concatenate(errors) if errors else np.empty(0)
