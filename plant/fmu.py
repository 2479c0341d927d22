"""An external plant: an FMI 2.0 co-simulation FMU, simulated through FMPy (``pip install '.[fmu]'``).

The scenario's ``[plant] kind = "fmu"`` and ``[plant.fmu]`` table say which FMU variable is which
room's air temperature, inputs, disturbances and heat flows (``scenarios.schema.FmuPlant``). The
mapping is checked against the FMU's model description before the FMU is instantiated: a variable
it does not have, or has with the wrong causality or type, is refused with one line naming the
field and the variable.

Each sampling period the plant sets the inputs, held over the period, and steps the FMU in
communication steps of ``communication_step_s`` (default: one step per period). An FMU has no
controller-shaped state: the plant reports the rooms' air temperatures and heat flows, nothing else.

What it reports, and how (an FMU gives values at communication points only):
- the discomfort (K h): the comfort-band violation of the air temperature at the communication
  points, start of the period included, integrated by the trapezoidal rule;
- the mean heat flow of a category with a mapped output: the mean of its values at the ends of the
  communication steps (the test FMU reports each step's mean, so there this is exact);
- without a mapped output: the light's heat is its electric power (the scenario's
  ``light_power_W_m2_lux`` times floor area times the applied illuminance, exact); the convector's
  and the CCA's come from the scenario's emitter model (effectiveness form) at the measured air
  temperature, trapezoidal over the points (for the CCA an approximation: the FMU does not give its
  slab core's temperature, so the heat is too high while the core is warmer than the air and too
  low while it is colder); any other category is not reported.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.physics import DISTURBANCE, HEAT_CATEGORIES, INPUT, INPUT_NAMES, BuildingPhysics, door_series_name, effectiveness_heat
from .building import BuildingStep
from ..scenarios.schema import FmuHeatOutputs, FmuPlant, FmuRoomInputs, Scenario, ScenarioError

log = logging.getLogger("dmpc.plant.fmu")

CELSIUS_OFFSET_K = 273.15
"""0 degC in K."""

if set(FmuRoomInputs.model_fields) != set(INPUT_NAMES) or set(FmuHeatOutputs.model_fields) != set(HEAT_CATEGORIES):
    raise ImportError("scenarios.schema's FMU mapping does not name the model's inputs and heat categories; update FmuRoomInputs / FmuHeatOutputs")


@dataclass(frozen=True)
class MappedVariable:
    """One FMU variable of the mapping: the scenario field that names it, and what it must be."""

    field: str  # e.g. "plant.fmu.rooms.room1.inputs.cca_mass_flow_kg_s"
    name: str  # the FMU variable's name
    causality: str  # "input" or "output"


def mapped_variables(scenario: Scenario) -> list[MappedVariable]:
    """Every FMU variable the scenario's mapping names, in a fixed order."""
    fmu: FmuPlant = scenario.plant.fmu
    where = "plant.fmu"
    out = []
    if fmu.outdoor_temperature_K is not None:
        out.append(MappedVariable(f"{where}.outdoor_temperature_K", fmu.outdoor_temperature_K, "input"))
    for series, name in fmu.doors.items():
        out.append(MappedVariable(f"{where}.doors.{series}", name, "input"))
    for rid in scenario.room_ids:
        room = fmu.rooms[rid]
        out.append(MappedVariable(f"{where}.rooms.{rid}.air_temperature_K", room.air_temperature_K, "output"))
        for table, causality in (("inputs", "input"), ("disturbances", "input"), ("heat_outputs", "output")):
            for key, name in getattr(room, table):
                if name is not None:
                    out.append(MappedVariable(f"{where}.rooms.{rid}.{table}.{key}", name, causality))
    return out


def mapping_problems(scenario: Scenario, model_description) -> list[str]:
    """The mapping against an FMU's model description (FMPy's), one line per problem."""
    fmu_name = Path(scenario.plant.fmu.file).name
    problems = []
    if model_description.fmiVersion != "2.0":
        problems.append(f"plant.fmu.file: {fmu_name} is FMI {model_description.fmiVersion}; the plant simulates FMI 2.0 co-simulation FMUs")
    if model_description.coSimulation is None:
        problems.append(f"plant.fmu.file: {fmu_name} has no co-simulation interface (a model-exchange FMU needs a solver the plant does not provide)")
    variables = {v.name: v for v in model_description.modelVariables}
    for mapped in mapped_variables(scenario):
        variable = variables.get(mapped.name)
        if variable is None:
            same = sorted(v.name for v in variables.values() if v.causality == mapped.causality)
            shown = ", ".join(same[:8]) + (", ..." if len(same) > 8 else "")
            problems.append(f"{mapped.field}: {fmu_name} has no variable {mapped.name!r} (its {mapped.causality}s: {shown or 'none'})")
        elif variable.causality != mapped.causality or variable.type != "Real":
            problems.append(
                f"{mapped.field}: {fmu_name}'s variable {mapped.name!r} is a {variable.type} {variable.causality}; the mapping needs a Real {mapped.causality}"
            )
    known_doors = {door_series_name(c.rooms) for c in scenario.couplings if c.door is not None}
    for series in scenario.plant.fmu.doors:
        if series not in known_doors:
            problems.append(f"plant.fmu.doors.{series}: no such door (the scenario's doors: {', '.join(sorted(known_doors)) or 'none'})")
    return problems


def fmu_path(scenario: Scenario) -> Path:
    """The FMU file, a relative path taken from the scenario's directory."""
    path = Path(scenario.plant.fmu.file).expanduser()
    if not path.is_absolute() and scenario.source_dir:
        path = Path(scenario.source_dir) / path
    if not path.is_file():
        raise ScenarioError(scenario.name, [f"plant.fmu.file: {str(path)!r} not found (a relative path is taken from the scenario file's directory)"])
    return path


def check_fmu(scenario: Scenario):
    """Read the FMU's model description and check the mapping; return the description, or raise
    ScenarioError naming each variable that does not match."""
    try:
        from fmpy import read_model_description
    except ImportError:
        raise ScenarioError(scenario.name, ["plant.kind: an FMU plant needs FMPy: pip install 'dmpc[fmu]'"]) from None
    path = fmu_path(scenario)
    try:
        description = read_model_description(str(path))
    except Exception as exc:  # FMPy raises plain Exceptions for a file that is not an FMU
        raise ScenarioError(scenario.name, [f"plant.fmu.file: {path.name} is not a readable FMU ({exc})"]) from None
    problems = mapping_problems(scenario, description)
    if problems:
        raise ScenarioError(scenario.name, problems)
    return description


class FmuBuilding:
    """The FMU of the scenario's ``[plant.fmu]``, instantiated and initialised at the run's start
    time, stepped one sampling period per :meth:`step`. ``physics`` is the scenario's nominal model:
    only its emitter and light data are read (heat of unmapped categories)."""

    state = None
    """An FMU has no controller-shaped state: the plant reports its outputs only."""

    def __init__(self, scenario: Scenario, physics: BuildingPhysics):
        from fmpy import extract
        from fmpy.fmi2 import FMU2Slave

        self.scenario, self.physics = scenario, physics
        self.settings: FmuPlant = scenario.plant.fmu
        description = check_fmu(scenario)
        path = fmu_path(scenario)
        self.name = path.name
        self.room_ids = list(scenario.room_ids)
        n_steps = round(scenario.sampling_s / (self.settings.communication_step_s or scenario.sampling_s))
        self.communication_steps = max(1, n_steps)
        self.communication_step_s = scenario.sampling_s / self.communication_steps
        self._offset_K = CELSIUS_OFFSET_K if self.settings.temperature_unit == "degC" else 0.0
        reference = {v.name: v.valueReference for v in description.modelVariables}
        rooms = [self.settings.rooms[r] for r in self.room_ids]
        self._air_refs = [reference[room.air_temperature_K] for room in rooms]
        # (room, column, value reference) of each mapped input, disturbance and heat output
        self._input_refs = [(r, INPUT[k], reference[v]) for r, room in enumerate(rooms) for k, v in room.inputs if v is not None]
        self._disturbance_refs = [(r, DISTURBANCE[k], reference[v]) for r, room in enumerate(rooms) for k, v in room.disturbances if v is not None]
        self._heat_refs = [(r, HEAT_CATEGORIES.index(k), reference[v]) for r, room in enumerate(rooms) for k, v in room.heat_outputs if v is not None]
        self._outdoor_ref = reference[self.settings.outdoor_temperature_K] if self.settings.outdoor_temperature_K is not None else None
        door_index = {door_series_name(c.rooms): i for i, c in enumerate(scenario.couplings)}
        self._door_refs = [(door_index[series], reference[name]) for series, name in self.settings.doors.items()]
        self._unzipped = extract(str(path))
        self._fmu = FMU2Slave(
            guid=description.guid, unzipDirectory=self._unzipped, modelIdentifier=description.coSimulation.modelIdentifier, instanceName="dmpc_plant"
        )
        self._fmu.instantiate()
        self.time_s = float(self.settings.start_time_s)
        self._fmu.setupExperiment(startTime=self.time_s)
        self._fmu.enterInitializationMode()
        self._fmu.exitInitializationMode()
        self.air_temperature_K = self._read_air()
        self.steps_done = 0
        log.info(
            "FMU plant %s: %d rooms, %d communication step(s) of %g s per period",
            self.name,
            len(self.room_ids),
            self.communication_steps,
            self.communication_step_s,
        )

    def _read_air(self) -> np.ndarray:
        return np.array(self._fmu.getReal(self._air_refs), float) + self._offset_K

    def step(self, step: int, inputs, disturbances, door_open, comfort_lower, comfort_upper) -> BuildingStep:
        """Advance one sampling period with ``inputs`` (rooms, len(INPUT)) and ``disturbances``
        (rooms, len(DISTURBANCE)) held, ``door_open`` (couplings,) the doors' open share."""
        if step != self.steps_done:
            raise RuntimeError(f"the FMU plant is at step {self.steps_done} and cannot simulate step {step} (an FMU runs forward only)")
        inputs = np.asarray(inputs, float)
        disturbances = np.asarray(disturbances, float)
        applied = np.zeros_like(inputs)
        for r, column, _ in self._input_refs:
            applied[r, column] = inputs[r, column]
        refs = [ref for _, _, ref in self._input_refs] + [ref for _, _, ref in self._disturbance_refs] + [ref for _, ref in self._door_refs]
        values = [inputs[r, c] for r, c, _ in self._input_refs] + [disturbances[r, c] for r, c, _ in self._disturbance_refs]
        values += [float(door_open[i]) for i, _ in self._door_refs]
        if self._outdoor_ref is not None:
            refs.append(self._outdoor_ref)
            values.append(float(disturbances[0, DISTURBANCE.outdoor_temperature_K]) - self._offset_K)
        if refs:
            self._fmu.setReal(refs, [float(v) for v in values])
        n, h = self.communication_steps, self.communication_step_s
        air = np.empty((n + 1, len(self.room_ids)))
        air[0] = self.air_temperature_K
        heat_sum = np.zeros((len(self.room_ids), len(HEAT_CATEGORIES)))
        heat_refs = [ref for _, _, ref in self._heat_refs]
        for k in range(n):
            self._fmu.doStep(currentCommunicationPoint=self.time_s, communicationStepSize=h)  # FMPy raises on a status worse than fmi2Warning
            self.time_s += h
            air[k + 1] = self._read_air()
            if heat_refs:
                for (r, c, _), value in zip(self._heat_refs, self._fmu.getReal(heat_refs)):
                    heat_sum[r, c] += value
        lower, upper = np.asarray(comfort_lower, float), np.asarray(comfort_upper, float)
        violation = np.maximum(0.0, lower - air) + np.maximum(0.0, air - upper)
        discomfort_Kh = h * (0.5 * violation[0] + violation[1:-1].sum(axis=0) + 0.5 * violation[-1]) / 3600.0
        heat_J = np.full_like(heat_sum, np.nan)
        for r, c, _ in self._heat_refs:
            heat_J[r, c] = heat_sum[r, c] * h  # the mean of the end-of-step values, times the period
        self._model_heat(heat_J, applied, air)
        self.air_temperature_K = air[-1]
        self.steps_done += 1
        return BuildingStep(air_temperature_K=air[-1].copy(), state=None, applied_inputs=applied, heat_J=heat_J, discomfort_Kh=discomfort_Kh)

    def _model_heat(self, heat_J: np.ndarray, applied: np.ndarray, air: np.ndarray) -> None:
        """Fill the convector, CCA and light heat of rooms whose FMU does not report them (see the module docstring)."""
        sc, dt = self.scenario, self.scenario.sampling_s
        weights = np.full(air.shape[0], 1.0 / (air.shape[0] - 1))
        weights[[0, -1]] *= 0.5  # trapezoidal over the communication points
        for r, rid in enumerate(self.room_ids):
            room = sc.room(rid)
            if np.isnan(heat_J[r, HEAT_CATEGORIES.index("light")]):
                heat_J[r, HEAT_CATEGORIES.index("light")] = (
                    sc.costs.light_power_W_m2_lux * room.floor_area_m2 * applied[r, INPUT.artificial_illuminance_lux] * dt
                )
            emitters = (
                ("convector", applied[r, INPUT.convector_mass_flow_kg_s], room.convector.supply_temperature_K, room.convector.ua_W_K),
                ("cca", applied[r, INPUT.cca_mass_flow_kg_s], sc.circuit_of(rid).supply_temperature_K, sc.circuit_of(rid).ua_W_m2K * room.floor_area_m2),
            )
            for category, flow, supply_K, ua in emitters:
                if np.isnan(heat_J[r, HEAT_CATEGORIES.index(category)]):
                    watts = np.array([float(effectiveness_heat(flow, supply_K, body_K, ua)) for body_K in air[:, r]])
                    heat_J[r, HEAT_CATEGORIES.index(category)] = float(weights @ watts) * dt

    def close(self) -> None:
        """Terminate and free the FMU instance (once)."""
        if self._fmu is not None:
            self._fmu.terminate()
            self._fmu.freeInstance()
            self._fmu = None
