"""An external plant: an FMI 2.0 FMU, simulated through FMPy (``pip install '.[fmu]'``): a
co-simulation FMU steps itself; a model-exchange FMU (the form most Modelica emulators come in) is
integrated by FMPy's CVode between the communication points, its events handled as FMPy's own
simulation loop does.

The scenario's ``[plant] kind = "fmu"`` and ``[plant.fmu]`` table say which FMU variable is which
room's air temperature, inputs, disturbances and heat flows (``scenarios.schema.FmuPlant``), and
which inputs are held at a constant (``constant_inputs``: enable flags, switches). An input is handed
over as the controllers decide it, scaled, or as the actuator takes it (``FmuActuator``): an emitter's
mass flow as the heat the scenario's emitter model gives for it at the room's air temperature at the
period's start (an electric heater, a load request; the heat reported is then the heat given), or as
a valve position, the flow over the valve's nominal flow. The mapping is
checked against the FMU's model description before the FMU is instantiated: a variable it does not
have, has with the wrong causality or type, or declares in another unit than the mapping's, is
refused with one line naming the field and the variable. A model description that FMPy's strict
validation rejects is read anyway, with a warning naming the first problem: only what breaks the
mapping refuses the FMU.

Each sampling period the plant sets the inputs, held over the period, and steps the FMU in
communication steps of ``communication_step_s`` (default: one step per period). An FMU with its own
weather reports its outdoor temperature (``outdoor_temperature_output``): the mean of its values at
the ends of the communication steps is what the measurement and the signals say acted, while the
forecasts come from the scenario's weather. ``warm_up_s`` before the run's start the FMU is
simulated under its own control (only the constant inputs set). An FMU has no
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
from math import isclose
from pathlib import Path

import numpy as np

from ..model.physics import DISTURBANCE, HEAT_CATEGORIES, INPUT, INPUT_NAMES, BuildingPhysics, door_series_name, effectiveness_heat
from .building import BuildingStep
from ..scenarios.schema import FmuActuator, FmuHeatOutputs, FmuPlant, FmuRoomInputs, Scenario, ScenarioError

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
    unit: str  # the unit the mapping gives or expects it in ("1": dimensionless)


FIELD_UNITS = {
    "convector_mass_flow_kg_s": "kg/s",
    "cca_mass_flow_kg_s": "kg/s",
    "blind_position": "1",
    "slat_angle_deg": "deg",
    "artificial_illuminance_lux": "lx",
    "facade_irradiance_W_m2": "W/m2",
    "occupants": "1",
}
"""The unit of each mapped input and disturbance (the heat outputs are W, temperatures in temperature_unit)."""
UNIT_SPELLINGS = {"kg/s": {"kg.s-1"}, "lx": {"lux"}, "W/m2": {"W.m-2", "W/m²"}, "degC": {"°C", "Cel"}, "1": {"", "-"}}
"""Other spellings of a unit that mean the same."""


def same_unit(declared: str | None, expected: str) -> bool:
    """Whether an FMU's declared unit is the mapping's (no declared unit: nothing to check)."""
    return declared is None or declared == expected or declared in UNIT_SPELLINGS.get(expected, ())


def declared_unit(variable) -> str | None:
    """The unit a model variable declares, itself or through its declared type."""
    if getattr(variable, "unit", None):
        return variable.unit
    declared = getattr(variable, "declaredType", None)
    return getattr(declared, "unit", None) or None


def mapped_variables(scenario: Scenario) -> list[MappedVariable]:
    """Every FMU variable the scenario's mapping names, in a fixed order."""
    fmu: FmuPlant = scenario.plant.fmu
    where = "plant.fmu"
    temperature = fmu.temperature_unit
    out = []
    if fmu.outdoor_temperature_K is not None:
        out.append(MappedVariable(f"{where}.outdoor_temperature_K", fmu.outdoor_temperature_K, "input", temperature))
    if fmu.outdoor_temperature_output is not None:
        out.append(MappedVariable(f"{where}.outdoor_temperature_output", fmu.outdoor_temperature_output, "output", temperature))
    for series, name in fmu.doors.items():
        out.append(MappedVariable(f"{where}.doors.{series}", name, "input", "1"))
    for rid in scenario.room_ids:
        room = fmu.rooms[rid]
        out.append(MappedVariable(f"{where}.rooms.{rid}.air_temperature_K", room.air_temperature_K, "output", temperature))
        for key, mapped in room.inputs:
            for i, actuator in enumerate(mapped if isinstance(mapped, list) else [mapped]):
                if actuator is None:
                    continue
                field = f"{where}.rooms.{rid}.inputs.{key}" + (f"[{i}]" if isinstance(mapped, list) else "")
                if isinstance(actuator, str):
                    actuator = FmuActuator(variable=actuator)
                else:
                    field += ".variable"
                out.append(MappedVariable(field, actuator.variable, "input", actuator.unit_for(FIELD_UNITS[key], temperature)))
        for table, causality in (("disturbances", "input"), ("heat_outputs", "output")):
            for key, name in getattr(room, table):
                if name is not None:
                    out.append(MappedVariable(f"{where}.rooms.{rid}.{table}.{key}", name, causality, FIELD_UNITS.get(key, "W")))
    return out


def mapping_problems(scenario: Scenario, model_description) -> list[str]:
    """The mapping against an FMU's model description (FMPy's), one line per problem."""
    fmu_name = Path(scenario.plant.fmu.file).name
    problems = []
    if model_description.fmiVersion != "2.0":
        problems.append(f"plant.fmu.file: {fmu_name} is FMI {model_description.fmiVersion}; the plant simulates FMI 2.0 co-simulation FMUs")
    if model_description.coSimulation is None and model_description.modelExchange is None:
        problems.append(f"plant.fmu.file: {fmu_name} has neither a co-simulation nor a model-exchange interface")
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
        elif not same_unit(declared_unit(variable), mapped.unit):
            problems.append(f"{mapped.field}: {fmu_name}'s variable {mapped.name!r} is in {declared_unit(variable)}; the mapping gives it in {mapped.unit}")
    for name, value in scenario.plant.fmu.constant_inputs.items():
        variable, field = variables.get(name), f"plant.fmu.constant_inputs.{name}"
        if variable is None:
            problems.append(f"{field}: {fmu_name} has no variable {name!r}")
        elif variable.causality not in ("input", "parameter"):
            problems.append(f"{field}: {fmu_name}'s variable {name!r} is a {variable.causality}; only an input or a parameter can be set")
        elif (variable.type == "Boolean") != isinstance(value, bool) or (variable.type == "Integer" and not isinstance(value, int)):
            problems.append(f"{field}: {fmu_name}'s variable {name!r} is a {variable.type}; got {value!r}")
        elif variable.type not in ("Real", "Integer", "Boolean", "Enumeration"):
            problems.append(f"{field}: {fmu_name}'s variable {name!r} is a {variable.type}; only Real, Integer and Boolean constants are set")
    for rid, room in scenario.plant.fmu.rooms.items():
        for key, mapped in room.inputs:
            category = "convector" if key == "convector_mass_flow_kg_s" else "cca"
            kinds = {a.kind for a in mapped} if isinstance(mapped, list) else set()
            if "heat" in kinds and len(kinds) > 1 and getattr(room.heat_outputs, category) is None:
                problems.append(
                    f"plant.fmu.rooms.{rid}.inputs.{key}: emitters handed heat and emitters handed a flow or value need the room's heat output "
                    f"mapped (heat_outputs.{category}): the heat of the others is not known"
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
        raise ScenarioError(scenario.source, [f"plant.fmu.file: {str(path)!r} not found (a relative path is taken from the scenario file's directory)"])
    return path


def check_fmu(scenario: Scenario):
    """Read the FMU's model description and check the mapping; return the description, or raise
    ScenarioError naming each variable that does not match."""
    try:
        from fmpy import read_model_description
    except ImportError:
        raise ScenarioError(scenario.source, ["plant.kind: an FMU plant needs FMPy: pip install 'dmpc[fmu]'"]) from None
    path = fmu_path(scenario)
    try:
        description = read_model_description(str(path))
    except Exception as strict:  # FMPy raises plain Exceptions, for a model description its validation rejects too
        try:
            description = read_model_description(str(path), validate=False)
        except Exception as exc:
            raise ScenarioError(scenario.source, [f"plant.fmu.file: {path.name} is not a readable FMU ({exc})"]) from None
        first = next((line[2:] for line in str(strict).splitlines() if line.startswith("- ")), str(strict).splitlines()[0])
        others = sum(line.startswith("- ") for line in str(strict).splitlines()) - 1
        log.warning("%s: read without FMPy's strict validation, which rejects it: %s%s", path.name, first, f" (and {others} more)" if others > 0 else "")
    problems = mapping_problems(scenario, description)
    if problems:
        raise ScenarioError(scenario.source, problems)
    return description


class FmuBuilding:
    """The FMU of the scenario's ``[plant.fmu]``, instantiated and initialised at the run's start
    time, stepped one sampling period per :meth:`step`. ``physics`` is the scenario's nominal model:
    only its emitter and light data are read (heat of unmapped categories)."""

    state = None
    """An FMU has no controller-shaped state: the plant reports its outputs only."""

    def __init__(self, scenario: Scenario, physics: BuildingPhysics):
        from fmpy import extract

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
        # (room, column, value reference) of each mapped input, disturbance and heat output; (room, column, actuator) of each input
        self._actuators = [(r, INPUT[k], actuator) for r, room in enumerate(rooms) for k, actuator in room.inputs.actuators()]
        self._input_refs = [(r, column, reference[actuator.variable]) for r, column, actuator in self._actuators]
        self._disturbance_refs = [(r, DISTURBANCE[k], reference[v]) for r, room in enumerate(rooms) for k, v in room.disturbances if v is not None]
        self._heat_refs = [(r, HEAT_CATEGORIES.index(k), reference[v]) for r, room in enumerate(rooms) for k, v in room.heat_outputs if v is not None]
        self._outdoor_ref = reference[self.settings.outdoor_temperature_K] if self.settings.outdoor_temperature_K is not None else None
        own_outdoor = self.settings.outdoor_temperature_output
        self._own_outdoor_ref = reference[own_outdoor] if own_outdoor is not None else None
        door_index = {door_series_name(c.rooms): i for i, c in enumerate(scenario.couplings)}
        self._door_refs = [(door_index[series], reference[name]) for series, name in self.settings.doors.items()]
        self._setpoints_K = np.array([r.initial_temperature_K for r in scenario.rooms])  # until the plant hands the first (hand_setpoints)
        self._unzipped = extract(str(path))
        if description.coSimulation is not None:
            from fmpy.fmi2 import FMU2Slave

            self.interface = "co-simulation"
            self._fmu = FMU2Slave(
                guid=description.guid, unzipDirectory=self._unzipped, modelIdentifier=description.coSimulation.modelIdentifier, instanceName="dmpc_plant"
            )
        else:
            self.interface = "model exchange"
            self._fmu = ModelExchangeStepper(description, self._unzipped, max_step_s=self.communication_step_s)
        self._fmu.instantiate()
        self.time_s = float(self.settings.start_time_s) - self.settings.warm_up_s
        self._set_constants(description)
        self._fmu.setupExperiment(startTime=self.time_s)
        self._fmu.enterInitializationMode()
        self._fmu.exitInitializationMode()
        self._warm_up()
        self.air_temperature_K = self._read_air()
        self.steps_done = 0
        log.info(
            "FMU plant %s (%s): %d rooms, %d communication step(s) of %g s per period",
            self.name,
            self.interface,
            len(self.room_ids),
            self.communication_steps,
            self.communication_step_s,
        )

    def _warm_up(self) -> None:
        """``warm_up_s`` of the FMU under its own control, in communication steps, up to the run's start:
        only the constant inputs are set (before initialisation), the rest keep their start values."""
        steps = round(self.settings.warm_up_s / self.communication_step_s)
        for _ in range(steps):
            self._fmu.doStep(currentCommunicationPoint=self.time_s, communicationStepSize=self.communication_step_s)
            self.time_s += self.communication_step_s
        self.time_s = float(self.settings.start_time_s)  # no drift from the sum of the steps
        if steps:
            log.info("FMU plant: warmed up %g s under its own control, to FMU time %g s", self.settings.warm_up_s, self.time_s)

    def _set_constants(self, description) -> None:
        """The ``constant_inputs``, each by its variable's type (checked by :func:`mapping_problems`)."""
        variables = {v.name: v for v in description.modelVariables}
        for name, value in self.settings.constant_inputs.items():
            variable = variables[name]
            if variable.type == "Boolean":
                self._fmu.setBoolean([variable.valueReference], [bool(value)])
            elif variable.type in ("Integer", "Enumeration"):
                self._fmu.setInteger([variable.valueReference], [int(value)])
            else:
                self._fmu.setReal([variable.valueReference], [float(value)])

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
        handed_heat_W = np.full((len(self.room_ids), len(HEAT_CATEGORIES)), np.nan)  # what heat actuators were given, held over the period
        actuated = []
        for r, column, actuator in self._actuators:
            value = self.actuator_value(r, column, actuator, float(inputs[r, column]))
            actuated.append(value)
            if actuator.kind == "heat":  # several emitters of one input: their heat adds up
                category = HEAT_CATEGORIES.index("convector" if column == INPUT.convector_mass_flow_kg_s else "cca")
                handed_heat_W[r, category] = np.nan_to_num(handed_heat_W[r, category]) + value / actuator.scale
        refs = [ref for _, _, ref in self._input_refs] + [ref for _, _, ref in self._disturbance_refs] + [ref for _, ref in self._door_refs]
        values = actuated + [disturbances[r, c] for r, c, _ in self._disturbance_refs]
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
        own_outdoor_K = 0.0
        for k in range(n):
            self._fmu.doStep(currentCommunicationPoint=self.time_s, communicationStepSize=h)  # FMPy raises on a status worse than fmi2Warning
            self.time_s += h
            air[k + 1] = self._read_air()
            if self._own_outdoor_ref is not None:
                own_outdoor_K += (self._fmu.getReal([self._own_outdoor_ref])[0] + self._offset_K) / n
            if heat_refs:
                for (r, c, _), value in zip(self._heat_refs, self._fmu.getReal(heat_refs)):
                    heat_sum[r, c] += value
        lower, upper = np.asarray(comfort_lower, float), np.asarray(comfort_upper, float)
        violation = np.maximum(0.0, lower - air) + np.maximum(0.0, air - upper)
        discomfort_Kh = h * (0.5 * violation[0] + violation[1:-1].sum(axis=0) + 0.5 * violation[-1]) / 3600.0
        heat_J = np.full_like(heat_sum, np.nan)
        for r, c, _ in self._heat_refs:
            heat_J[r, c] = heat_sum[r, c] * h  # the mean of the end-of-step values, times the period
        given = np.isnan(heat_J) & np.isfinite(handed_heat_W)
        heat_J[given] = handed_heat_W[given] * self.scenario.sampling_s  # a heat actuator's heat is what it was given
        self._model_heat(heat_J, applied, air)
        self.air_temperature_K = air[-1]
        self.steps_done += 1
        return BuildingStep(
            air_temperature_K=air[-1].copy(),
            state=None,
            applied_inputs=applied,
            heat_J=heat_J,
            discomfort_Kh=discomfort_Kh,
            outdoor_temperature_K=own_outdoor_K if self._own_outdoor_ref is not None else None,
        )

    def hand_setpoints(self, air_K) -> None:
        """(rooms,) K: the air temperatures setpoint actuators hand the FMU's local controllers at the next step."""
        self._setpoints_K = np.asarray(air_K, float).copy()

    def emitter(self, r: int, column: int) -> tuple[float, float, float] | None:
        """(supply K, UA W/K, largest mass flow kg/s) of room ``r``'s emitter that input ``column`` runs; None for a room in no CCA circuit."""
        room = self.scenario.room(self.room_ids[r])
        if column == INPUT.convector_mass_flow_kg_s:
            return room.convector.supply_temperature_K, room.convector.ua_W_K, room.convector.mass_flow_max_kg_s
        circuit = self.scenario.circuit_of(room.id)
        return None if circuit is None else (circuit.supply_temperature_K, circuit.ua_W_m2K * room.floor_area_m2, circuit.mass_flow_max_kg_s)

    def actuator_value(self, r: int, column: int, actuator: FmuActuator, value: float) -> float:
        """What the FMU's input receives for the controller's ``value`` of input ``column`` in room ``r``
        (:class:`~dmpc.scenarios.schema.FmuActuator`): the value scaled, the emitter's heat at the room's
        air temperature now (the CCA's too: the FMU gives no slab core temperature), or a valve position;
        of each its ``share`` (several emitters of one input)."""
        if actuator.kind == "value":
            return value * actuator.share * actuator.scale
        if actuator.kind == "setpoint":
            return float(self._setpoints_K[r]) - self._offset_K
        emitter = self.emitter(r, column)
        if emitter is None:
            return 0.0
        supply_K, ua_W_K, largest_kg_s = emitter
        if actuator.kind == "heat":
            heat_W = max(0.0, float(effectiveness_heat(max(value, 0.0), supply_K, float(self.air_temperature_K[r]), ua_W_K)))
            return heat_W * actuator.share * actuator.scale
        return float(np.clip(value * actuator.share / (actuator.nominal_mass_flow_kg_s or largest_kg_s), 0.0, 1.0))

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
            emitters = [("convector", applied[r, INPUT.convector_mass_flow_kg_s], room.convector.supply_temperature_K, room.convector.ua_W_K)]
            circuit = sc.circuit_of(rid)
            if circuit is None:  # no CCA in the room: none of its heat
                heat_J[r, HEAT_CATEGORIES.index("cca")] = np.nan_to_num(heat_J[r, HEAT_CATEGORIES.index("cca")])
            else:
                emitters.append(("cca", applied[r, INPUT.cca_mass_flow_kg_s], circuit.supply_temperature_K, circuit.ua_W_m2K * room.floor_area_m2))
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


class ModelExchangeStepper:
    """A model-exchange FMU behind the few co-simulation calls :class:`FmuBuilding` makes: ``doStep``
    integrates it with FMPy's CVode to the next communication point, stopping at its time, state and
    step events and updating its discrete states there, as ``fmpy.simulation.simulateME`` does. An
    input set between steps is a discontinuity: the next step starts with an event update."""

    def __init__(self, description, unzipped: str, max_step_s: float, relative_tolerance: float = 1e-6):
        from fmpy.fmi2 import FMU2Model

        self.description = description
        self.fmu = FMU2Model(
            guid=description.guid, unzipDirectory=unzipped, modelIdentifier=description.modelExchange.modelIdentifier, instanceName="dmpc_plant"
        )
        self.max_step_s, self.relative_tolerance = max_step_s, relative_tolerance
        self.solver = None
        self.next_event_s: float | None = None
        self.inputs_changed = False

    def instantiate(self) -> None:
        self.fmu.instantiate()

    def setupExperiment(self, startTime: float) -> None:
        self.time_s = float(startTime)
        self.fmu.setupExperiment(startTime=startTime)

    def enterInitializationMode(self) -> None:
        self.fmu.enterInitializationMode()

    def exitInitializationMode(self) -> None:
        from fmpy.simulation import Input
        from fmpy.sundials import CVodeSolver

        self.fmu.exitInitializationMode()
        self._update_discrete_states()
        self.fmu.enterContinuousTimeMode()
        fmu, description = self.fmu, self.description
        self.solver = CVodeSolver(
            nx=description.numberOfContinuousStates,
            nz=description.numberOfEventIndicators,
            get_x=fmu.getContinuousStates,
            set_x=fmu.setContinuousStates,
            get_dx=fmu.getDerivatives,
            get_z=fmu.getEventIndicators,
            get_nominals=fmu.getNominalsOfContinuousStates,
            set_time=fmu.setTime,
            input=Input(fmu, description, None),  # the plant sets the inputs itself, held over each step
            startTime=self.time_s,
            maxStep=self.max_step_s,
            relativeTolerance=self.relative_tolerance,
        )

    def _update_discrete_states(self) -> None:
        """Event iteration (the FMU is in event mode or initialisation): until no new discrete states are needed."""
        needed, terminate = True, False
        while needed and not terminate:
            needed, terminate, _, _, defined, next_time = self.fmu.newDiscreteStates()
        if terminate:
            raise RuntimeError(f"the model-exchange FMU asked to terminate at t = {self.time_s:g} s")
        self.next_event_s = next_time if defined else None

    def _event(self) -> None:
        self.fmu.enterEventMode()
        self._update_discrete_states()
        self.fmu.enterContinuousTimeMode()
        self.solver.reset(self.time_s)

    def getReal(self, refs) -> list[float]:
        return self.fmu.getReal(refs)

    def setReal(self, refs, values) -> None:
        self.fmu.setReal(refs, values)
        self.inputs_changed = self.solver is not None

    def setBoolean(self, refs, values) -> None:
        self.fmu.setBoolean(refs, values)
        self.inputs_changed = self.solver is not None

    def setInteger(self, refs, values) -> None:
        self.fmu.setInteger(refs, values)
        self.inputs_changed = self.solver is not None

    def doStep(self, currentCommunicationPoint: float, communicationStepSize: float) -> None:
        if self.inputs_changed:
            self._event()
            self.inputs_changed = False
        end_s = currentCommunicationPoint + communicationStepSize
        needs_step_call = self.description.modelExchange.needsCompletedIntegratorStep
        while self.time_s < end_s and not isclose(self.time_s, end_s):
            target = end_s
            if self.next_event_s is not None and self.next_event_s < target and not isclose(self.next_event_s, target):
                target = self.next_event_s
            state_event, _, self.time_s = self.solver.step(self.time_s, target)
            self.fmu.setTime(self.time_s)
            step_event = False
            if needs_step_call:
                step_event, terminate = self.fmu.completedIntegratorStep()
                if terminate:
                    raise RuntimeError(f"the model-exchange FMU asked to terminate at t = {self.time_s:g} s")
            time_event = self.next_event_s is not None and isclose(self.time_s, self.next_event_s)
            if state_event or step_event or time_event:
                self._event()
        self.time_s = end_s

    def terminate(self) -> None:
        self.fmu.terminate()

    def freeInstance(self) -> None:
        self.solver = None  # CVode's memory first, then the instance
        self.fmu.freeInstance()
