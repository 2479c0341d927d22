"""``dmpc excite``: an identification experiment on a scenario's plant, written as the CSV ``dmpc identify`` reads.

Closed-loop data rarely excite a building: a good controller holds the air still. The experiment
drives each room's convector, its CCA circuit and its blinds with pseudo-random binary steps (each
actuator toggles with probability 1/2 at the end of every period of its own length, slow for the
CCA, fast for the convector, so the fast and the slow time constants both show), and a simple
override keeps the air inside the comfort band of the moment: within ``OVERRIDE_MARGIN_K`` of the
lower edge the room heats with everything it has, within the margin of the upper edge it stops
heating and lowers its blinds. Artificial light gives the illuminance set-point when required.

On the scenario's own model plant (``[plant.multipliers]`` applied) it runs in one process, through
the plant's sensors (the scenario's measurement noise), over the scenario's weather and schedule.
On any other plant (an FMU, EnergyPlus) :class:`Excitation` is the building's controller of a bus
run, like ``dmpc run``'s rule-based one (strategy ``excite``, ``coordinator.closed_loop``), and the
CSV is that run's ``timeseries.csv``, which ``dmpc identify`` reads as it is; the run directory is
kept beside it (``dmpc.api.excite``).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from ..model.physics import INPUT, INPUT_NAMES, BuildingPhysics, door_series_name
from ..plant.disturbances import disturbances_for
from ..plant.mismatch import plant_physics
from ..plant.sensors import Sensors
from ..plant.signals import Disturbances
from ..plant.simulator import BuildingSimulator, plant_disturbances
from ..scenarios.schema import Scenario

CONVECTOR_PERIOD_S = 3600.0
"""The convector's pseudo-random steps may toggle every this long, s."""
CCA_PERIOD_S = 4 * 3600.0
"""The CCA circuits' steps may toggle every this long, s."""
BLINDS_PERIOD_S = 3 * 3600.0
"""The blinds' steps may toggle every this long, s."""
OVERRIDE_MARGIN_K = 0.3
"""The override acts when the air comes this close to an edge of the comfort band, K."""
LOWERED_SLAT_ANGLE_DEG = 45.0
"""Slat angle of lowered blinds in the experiment, deg."""


def _binary_sequence(rng: np.random.Generator, steps: int, period_steps: int) -> np.ndarray:
    """(steps,) 0/1, toggling with probability 1/2 at each period's end, starting at 1."""
    periods = -(-steps // period_steps)
    toggles = rng.random(periods) < 0.5
    toggles[0] = False
    levels = (1 + np.cumsum(toggles)) % 2
    return np.repeat(levels, period_steps)[:steps].astype(float)


def experiment_steps(scenario: Scenario, days: float) -> int:
    """The experiment's sampling periods in ``days``; at least two, or a one-line error."""
    steps = int(round(days * 86400.0 / scenario.sampling_s))
    if steps < 2:
        raise ValueError(f"--days {days:g}: the experiment needs at least two sampling periods of {scenario.sampling_s:g} s")
    return steps


class Excitation:
    """The experiment's decisions for ``steps`` periods: the pseudo-random steps, drawn once from
    ``seed``, and the override that keeps the measured air inside the band."""

    def __init__(self, scenario: Scenario, steps: int, seed: int = 0):
        self.scenario = scenario
        rng = np.random.default_rng(seed)
        rooms = scenario.room_ids
        every = {
            name: max(1, int(round(period / scenario.sampling_s)))
            for name, period in (("conv", CONVECTOR_PERIOD_S), ("cca", CCA_PERIOD_S), ("blinds", BLINDS_PERIOD_S))
        }
        self.convector = {r: _binary_sequence(rng, steps, every["conv"]) for r in rooms}
        self.blinds = {r: _binary_sequence(rng, steps, every["blinds"]) for r in rooms}
        self.cca = {c.id: _binary_sequence(rng, steps, every["cca"]) for c in scenario.cca_circuits}
        self.steps = steps

    def inputs(self, step: int, air: Mapping[str, float], disturbances: Disturbances) -> np.ndarray:
        """(rooms, inputs) for period ``step`` from the air measured at its start; past the last
        drawn period the sequences hold their last level."""
        scenario, rooms = self.scenario, self.scenario.room_ids
        k = min(step, self.steps - 1)
        lower, upper = disturbances.comfort_lower_K[:, step], disturbances.comfort_upper_K[:, step]
        inputs = np.zeros((len(rooms), len(INPUT_NAMES)))
        for r, rid in enumerate(rooms):
            room = scenario.room(rid)
            circuit = scenario.circuit_of(rid)
            inputs[r, INPUT.convector_mass_flow_kg_s] = self.convector[rid][k] * room.convector.mass_flow_max_kg_s
            inputs[r, INPUT.cca_mass_flow_kg_s] = 0.0 if circuit is None else self.cca[circuit.id][k] * circuit.mass_flow_max_kg_s
            lowered = self.blinds[rid][k] > 0 and room.window.area_m2 > 0
            if air[rid] < lower[r] + OVERRIDE_MARGIN_K:
                inputs[r, INPUT.convector_mass_flow_kg_s] = room.convector.mass_flow_max_kg_s
                lowered = False
            elif air[rid] > upper[r] - OVERRIDE_MARGIN_K:
                inputs[r, INPUT.convector_mass_flow_kg_s] = 0.0
                lowered = room.window.area_m2 > 0
            inputs[r, INPUT.blind_position] = min(1.0, scenario.blinds.position_max) if lowered else 0.0
            inputs[r, INPUT.slat_angle_deg] = min(LOWERED_SLAT_ANGLE_DEG, scenario.blinds.slat_angle_max_deg) if lowered else 0.0
            inputs[r, INPUT.artificial_illuminance_lux] = disturbances.illuminance_setpoint_lux[r, step]
        # a circuit is shared: it stops only when every room it serves is near its upper edge, and runs when any is near its lower edge
        for circuit in scenario.cca_circuits:
            idx = [rooms.index(rid) for rid in circuit.rooms]
            if any(air[rooms[i]] < lower[i] + OVERRIDE_MARGIN_K for i in idx):
                inputs[idx, INPUT.cca_mass_flow_kg_s] = circuit.mass_flow_max_kg_s
            elif all(air[rooms[i]] > upper[i] - OVERRIDE_MARGIN_K for i in idx):
                inputs[idx, INPUT.cca_mass_flow_kg_s] = 0.0
        return inputs


def run_experiment(scenario: Scenario, days: float, seed: int = 0) -> pd.DataFrame:
    """Run the experiment for ``days`` on the scenario's own model plant and return its table: the
    columns of ``dmpc.identify.data``, one row per sample."""
    steps = experiment_steps(scenario, days)
    if scenario.plant.kind != "model":
        raise ValueError(f"plant.kind: a {scenario.plant.kind!r} plant runs the experiment over the bus (dmpc excite, dmpc.api.excite), not in this process")
    physics = BuildingPhysics(scenario)
    simulator = BuildingSimulator(plant_physics(scenario, physics), scenario.sampling_s)
    sensors = Sensors(physics)
    disturbances = disturbances_for(scenario, steps)
    excitation = Excitation(scenario, steps, seed)
    rooms = scenario.room_ids
    state = simulator.initial_state
    air = {r: float(v) for r, v in zip(rooms, simulator.initial_state[[physics.building_model.index(f"{r}.air") for r in rooms]])}
    rows = []
    inputs = np.zeros((len(rooms), len(INPUT_NAMES)))
    for step in range(steps + 1):
        row = {"timestamp": (scenario.start + dt.timedelta(seconds=step * scenario.sampling_s)).isoformat()}
        k = min(step, steps - 1)  # the last row: the air at the end, the inputs of the last period again (not used)
        if step < steps:
            inputs = excitation.inputs(step, air, disturbances)
        for r, rid in enumerate(rooms):
            row[f"{rid}.air_temperature_K"] = air[rid]
            for name, value in zip(INPUT_NAMES, inputs[r]):
                row[f"{rid}.{name}"] = float(value)
        row["outdoor_temperature_K"] = float(disturbances.outdoor_temperature_K[k])
        for r, rid in enumerate(rooms):
            row[f"{rid}.facade_irradiance_W_m2"] = float(disturbances.facade_irradiance_W_m2[r, k])
            row[f"{rid}.occupants"] = float(disturbances.occupants[r, k])
        for i, coupling in enumerate(scenario.couplings):
            if coupling.door is not None:
                row[door_series_name(coupling.rooms)] = float(disturbances.door_open[i, k])
        rows.append(row)
        if step == steps:
            break
        outcome = simulator.step_through(state, inputs, disturbances, step)
        state = outcome.state
        measured = sensors.read(step, state, inputs, plant_disturbances(disturbances, step), disturbances.door_open[:, step])
        air = {rid: float(measured[rid].measured["air_temperature_K"]) for rid in rooms}
    return pd.DataFrame(rows)


def run_dir_of(out: str | Path) -> Path:
    """Where the experiment on a foreign plant keeps its run directory: beside the CSV, named after it."""
    out = Path(out)
    return out.with_name(out.stem + "-run")


def _header(scenario: Scenario, days: float, seed: int, command: str) -> list[str]:
    return [
        f"# Identification experiment on scenario {scenario.name!r}'s plant ({scenario.plant.summary}), "
        f"{days:g} days from {scenario.start.isoformat()}, seed {seed}.",
        f"# Made by: {command or 'dmpc excite'}",
    ]


def write_experiment(scenario: Scenario, days: float, out: str | Path, seed: int = 0, command: str = "") -> Path:
    """Run the experiment on the scenario's own model plant and write its CSV (with a header saying
    what made it); return the path. On another plant it runs over the bus: ``dmpc.api.excite``."""
    table = run_experiment(scenario, days, seed)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meaning = "# Row i: the air measured at its timestamp, and the inputs and disturbances from then to the next row (dmpc.identify.data)."
    header = [*_header(scenario, days, seed, command), meaning]
    out.write_text("\n".join(header) + "\n" + table.to_csv(index=False, float_format="%.10g", lineterminator="\n"), encoding="utf-8")
    return out


def write_experiment_of_run(scenario: Scenario, days: float, out: str | Path, seed: int, run_dir: Path, command: str = "") -> Path:
    """The CSV of an experiment that ran over the bus (strategy ``excite``): its run's ``timeseries.csv`` under the header."""
    out = Path(out)
    meaning = f"# The timeseries.csv of the bus run in {run_dir} (its record, logs and KPIs there), as dmpc.identify.data reads a run's."
    header = [*_header(scenario, days, seed, command), meaning]
    out.write_text("\n".join(header) + "\n" + (Path(run_dir) / "timeseries.csv").read_text(encoding="utf-8"), encoding="utf-8")
    return out
