"""The pydantic models of every bus message.

Every message carries the envelope of :class:`BusMessage` (schema version, kind, sender,
incarnation, step, iteration, send time) and its own fields. Physical quantities are SI unless the
field name says otherwise; the unit and, for arrays, the shape are in the field description (and so
in the exported JSON schema). Arrays are read-only numpy float64 arrays: validation rejects other
dtypes, the wrong number of dimensions and NaN/inf, and copies a writeable input so a message never
changes after it is built. Their length against the scenario (horizon, collocation points) is checked
by the receiver with :func:`dmpc.messages.check_length` / :func:`dmpc.messages.check_shape`.

Senders: a zone process sends as its zone id, the coordinator as ``"coordinator"``, the plant as
``"plant"``; zone messages also name their zone and must be sent by it.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from types import MappingProxyType
from typing import Annotated, Any, Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainSerializer, PlainValidator, StringConstraints, WithJsonSchema, model_validator
from pydantic_core import PydanticCustomError

from .keys import ID_PATTERN, INCARNATION_PATTERN

SCHEMA_VERSION = 1
"""Version of this contract; a payload with another version is rejected."""

COORDINATOR_SENDER = "coordinator"
PLANT_SENDER = "plant"


def _float64_array(ndim: int):
    def validate(value: Any) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            raise PydanticCustomError("array_type", "expected a numpy float64 array, got {type}", {"type": type(value).__name__})
        if value.dtype.kind != "f" or value.dtype.itemsize != 8:
            raise PydanticCustomError("array_dtype", "expected dtype float64, got {dtype}", {"dtype": str(value.dtype)})
        if value.ndim != ndim:
            raise PydanticCustomError("array_ndim", "expected {ndim}-D array, got shape {shape}", {"ndim": ndim, "shape": value.shape})
        if not np.isfinite(value).all():
            raise PydanticCustomError("non_finite", "array holds NaN or infinity")
        if value.flags.writeable:
            value = value.copy()
            value.flags.writeable = False
        return value

    json_schema: dict[str, Any] = {"type": "number"}
    for _ in range(ndim):
        json_schema = {"type": "array", "items": json_schema}
    json_schema["$comment"] = f"{ndim}-D float64 numpy array: msgpack ext type 1 on the wire, nested lists in JSON"
    return Annotated[
        np.ndarray,
        PlainValidator(validate),
        PlainSerializer(lambda array: array.tolist(), when_used="json"),
        WithJsonSchema(json_schema),
    ]


Array1D = _float64_array(1)
"""A finite float64 vector, shape (n,)."""
Array2D = _float64_array(2)
"""A finite float64 matrix, shape (n, m)."""

ZoneId = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
CircuitId = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
Incarnation = Annotated[str, StringConstraints(pattern=INCARNATION_PATTERN)]
Name = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9_.:-]{1,64}$")]
"""A series, input or heat-flow name; its unit is its suffix (``_K``, ``_W``, ``_kg_s``, ``_lux``, ...)."""
ShortText = Annotated[str, StringConstraints(max_length=512)]
Penalty = Annotated[float, Field(gt=0)]
"""An ADMM penalty rho: positive and finite (every message refuses NaN and infinity)."""
ControlTag = Annotated[str, StringConstraints(max_length=64)]
"""HMAC-SHA256 (hex) of a coordinator-only message, or of what the plant measured, under the run's key (dmpc.run_control); empty in a run without one."""


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, frozen=True, extra="forbid", allow_inf_nan=False)


class BusMessage(_Strict):
    """The envelope every message carries."""

    schema_version: Literal[SCHEMA_VERSION] = Field(default=SCHEMA_VERSION, description="Contract version, SCHEMA_VERSION")
    kind: str = Field(description="Message kind; fixed per class")
    sender: Name = Field(description="Sending process: its zone id, 'coordinator' or 'plant'")
    incarnation: Incarnation = Field(description="uuid4 hex drawn when the sending process started")
    step: int = Field(ge=0, description="MPC step j (sampling interval index since the run start)")
    iteration: int = Field(ge=0, description="ADMM iteration within the step")
    sent_at: float = Field(default_factory=time.time, description="Sender's time.time() at sending, s; informational, clocks are not synchronised")


class _FromZone(BusMessage):
    zone_id: ZoneId = Field(description="The zone this message is about; equal to sender")

    @model_validator(mode="after")
    def _sent_by_its_zone(self) -> _FromZone:
        if self.sender != self.zone_id:
            raise ValueError(f"zone {self.zone_id!r} message sent by {self.sender!r}")
        return self


# -- zones -------------------------------------------------------------------------------------
class CostGradients(_Strict):
    """The cooperative exchange's gradients of one zone's solve (sensitivity-driven distributed MPC)."""

    to_neighbours_per_K: dict[ZoneId, Array2D] | None = Field(
        description="Neighbour zone id -> the gradient of this zone's optimal objective (as it solved it) with respect to that "
        "neighbour's air temperature at its collocation points, shape (horizon, collocation_points), objective units per K; the "
        "neighbour adds it to its own objective. None after a failed solve"
    )
    on_own_air_per_K: Array2D = Field(
        description="The gradient of the neighbours' objectives with respect to this zone's air that its solve added to its objective "
        "(their published gradients summed, damped by [admm] sensitivity_step), shape (horizon, collocation_points), objective units per K"
    )


class ZoneTemperature(_FromZone):
    """A zone's predicted room-air temperature for one iteration; neighbours subscribe to it."""

    kind: Literal["zone_temperature"] = "zone_temperature"
    initial_K: float = Field(description="Room-air temperature at the start of the horizon (the zone's estimate, or the measured state under full_state), K")
    trajectory_K: Array2D = Field(description="Room-air temperature at the collocation points, shape (horizon, collocation_points), K")
    initial_state_K: Array1D | None = Field(
        default=None,
        description="The zone's state at the start of the horizon that it solved from, in its model's node order, shape (n_states,), K: "
        "its estimator's estimate, or the measured state under full_state (None in records from before estimators)",
    )
    heat_gain_W: float | None = Field(
        default=None,
        description="The unmeasured heat gain on the room's air that the zone's estimator believes its model misses, held over the horizon "
        "it solved with (offset-free estimation), W; None without that estimation",
    )
    cost_gradients: CostGradients | None = Field(
        default=None, description="[admm] thermal_coupling = 'cooperative': the gradients this zone exchanges with its neighbours; None in the Nash exchange"
    )


class ZoneCca(_FromZone):
    """A zone's local copy of its circuit's CCA mass flow after its local solve, with solve info."""

    kind: Literal["zone_cca"] = "zone_cca"
    circuit_id: CircuitId | None = Field(description="The CCA circuit the zone belongs to; None for a room in no circuit (its copy is all zeros)")
    mass_flow_kg_s: Array1D = Field(description="Local copy of the CCA supply mass flow per interval, shape (horizon,), kg/s")
    objective: float = Field(
        description="Local objective at the solution (Eq. 2 with the ADMM terms and, cooperative, the neighbours' gradient times the air's "
        "deviation from 293.15 K), cost units"
    )
    solve_time_s: float = Field(ge=0, description="Wall time of the local solve, s")
    solver_status: ShortText = Field(description="Solver return status, e.g. IPOPT's 'Solve_Succeeded'")
    solver_success: bool = Field(description="Whether the solver reported success")
    solver_iterations: int = Field(ge=0, description="Solver iterations of the local solve")


class ZonePlan(_FromZone):
    """A zone's control plan for the first interval(s), published when the step's iterations end."""

    kind: Literal["zone_plan"] = "zone_plan"
    inputs: dict[Name, Array1D] = Field(
        description="Input name (unit as suffix, e.g. 'convector_mass_flow_kg_s', 'blind_position') -> "
        "value per planned interval, all of one shape (intervals,)"
    )

    @model_validator(mode="after")
    def _one_length(self) -> ZonePlan:
        lengths = {name: len(values) for name, values in self.inputs.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"inputs of different lengths: {lengths}")
        return self


ZoneStrategyName = Literal["distributed", "decentralized"]
"""The strategies run by zone agents over the bus (centralized and rule-based MPC need none)."""

StrategyName = Literal["distributed", "decentralized", "rule-based", "centralized", "excite"]
"""Every strategy a run over the bus can have (coordinator.strategies: STRATEGIES, and the identification experiment, excite)."""


class RegisterRequest(_FromZone):
    """A zone asking the coordinator to take part (the payload of a get on coordinator/register)."""

    kind: Literal["register_request"] = "register_request"
    scenario_name: ShortText = Field(description="Name of the scenario the zone loaded")
    scenario_hash: ShortText = Field(description="Hash of the scenario the zone loaded")
    strategy: ZoneStrategyName = Field(
        default="distributed", description="The problem the zone solves: 'distributed' (Nash + ADMM), 'decentralized' (coupling ignored)"
    )


# -- coordinator -------------------------------------------------------------------------------
class AdmmSettings(_Strict):
    """The ADMM settings of the run (field names as in the scenario's [admm] table)."""

    rho: float = Field(gt=0, description="Penalty parameter, per (kg/s)2 per interval")
    primal_threshold: float = Field(gt=0, description="Primal residual threshold (Eq. 12), kg/s")
    dual_threshold: float = Field(gt=0, description="Dual residual threshold (Eq. 13), kg/s")
    nash_threshold: float = Field(gt=0, description="Nash residual threshold (Eq. 1), K")
    max_iterations: int = Field(ge=1, description="K: at most this many iterations per MPC step")


class RegisterReply(BusMessage):
    """The coordinator's answer to a RegisterRequest; ``step`` is the current MPC step."""

    kind: Literal["register_reply"] = "register_reply"
    zone_id: ZoneId = Field(description="The zone that asked")
    accepted: bool = Field(description="Whether the zone takes part in the run")
    reason: ShortText = Field(default="", description="Why the zone was refused (empty when accepted)")
    scenario_name: ShortText = Field(description="Name of the run's scenario")
    scenario_hash: ShortText = Field(description="Hash of the run's scenario")
    horizon_steps: int = Field(ge=1, description="Prediction horizon, sampling intervals")
    sampling_s: float = Field(gt=0, description="MPC sampling period, s")
    admm: AdmmSettings
    tag: ControlTag = Field(default="", description="HMAC-SHA256 (hex) of the message under the run's key (dmpc.run_control); empty in a run without one")


class StepStart(BusMessage):
    """The coordinator announcing MPC step ``step``: who takes part and how long it may take."""

    kind: Literal["step_start"] = "step_start"
    simulated_time_s: float = Field(ge=0, description="Simulated time at the start of the step, s since the run start")
    iteration_budget: int = Field(ge=1, description="At most this many ADMM iterations in this step")
    deadline_s: float = Field(gt=0, description="Wall time after receipt by which the step's iterations end, s (relative: clocks are not synchronised)")
    participants: list[ZoneId] = Field(
        description="Zones expected to take part in this step (a building strategy's: the rooms the coordinator decides for, each sent its forecast)"
    )
    strategy: StrategyName = Field(
        default="distributed",
        description="The run's strategy: 'distributed' (Nash + ADMM), 'decentralized' (one solve a step); 'rule-based', 'centralized', "
        "'excite' (dmpc excite's experiment): the coordinator decides for every participant itself (no zone agent, no iteration follows)",
    )
    global_cca_kg_s: dict[CircuitId, Array1D] = Field(
        default_factory=dict, description="Circuit id -> global CCA mass flow the zones start iteration 1 from (the last one, shifted), shape (horizon,), kg/s"
    )
    duals: dict[ZoneId, Array1D] = Field(
        default_factory=dict, description="Participant -> the dual it starts iteration 1 from (its last one shifted; zeros for a new zone), shape (horizon,)"
    )
    rho: dict[CircuitId, Penalty] | None = Field(
        default=None,
        description="Circuit id -> the ADMM penalty iteration 1 is solved with, objective units per (kg/s)2 per interval; "
        "None: the scenario's [admm] rho (no adaptive penalty)",
    )
    tag: ControlTag = Field(default="", description="HMAC-SHA256 (hex) of the message under the run's key (dmpc.run_control); empty in a run without one")


class CoordinatorIteration(BusMessage):
    """The coordinator's update after iteration ``iteration`` (Eq. 10-13 and Eq. 1)."""

    kind: Literal["coordinator_iteration"] = "coordinator_iteration"
    global_cca_kg_s: dict[CircuitId, Array1D] = Field(
        description="Circuit id -> global CCA mass flow (average of the local copies, Eq. 10), shape (horizon,), kg/s"
    )
    duals: dict[ZoneId, Array1D] = Field(description="Zone id -> dual variable of its consensus constraint (Eq. 11), shape (horizon,), cost units per kg/s")
    rho: dict[CircuitId, Penalty] | None = Field(
        default=None,
        description="Circuit id -> the ADMM penalty the next iteration is solved with (residual balancing), objective units per (kg/s)2 per interval; "
        "None: the scenario's [admm] rho",
    )
    primal_residual_kg_s: float | None = Field(description="Primal residual (Eq. 12), kg/s; None when not defined yet")
    dual_residual_kg_s: float | None = Field(description="Dual residual (Eq. 13), kg/s; None when not defined yet")
    nash_residual_K: float | None = Field(description="Nash residual (Eq. 1), K; None when not defined yet")
    status: Literal["continue", "converged", "cap_reached"] = Field(
        description="continue: solve iteration next_iteration; converged / cap_reached: publish plans"
    )
    next_iteration: int = Field(ge=0, description="Iteration the zones solve next (iteration + 1 when status is continue)")
    missing_zones: list[ZoneId] = Field(default_factory=list, description="Participants whose CCA copy did not arrive in time")
    tag: ControlTag = Field(default="", description="HMAC-SHA256 (hex) of the message under the run's key (dmpc.run_control); empty in a run without one")

    @model_validator(mode="after")
    def _continue_counts_up(self) -> CoordinatorIteration:
        if self.status == "continue" and self.next_iteration != self.iteration + 1:
            raise ValueError(f"status continue after iteration {self.iteration} needs next_iteration {self.iteration + 1}")
        return self


class RunControl(BusMessage):
    """Run-wide commands from the coordinator."""

    kind: Literal["run_control"] = "run_control"
    command: Literal["shutdown"] = Field(description="shutdown: every process ends")
    reason: ShortText = Field(default="", description="Why, for the logs")
    tag: ControlTag = Field(default="", description="HMAC-SHA256 (hex) of the message under the run's key (dmpc.run_control); empty in a run without one")


# -- plant -------------------------------------------------------------------------------------
class PlantTrigger(BusMessage):
    """The coordinator asking the plant to simulate step ``step`` with these inputs held constant."""

    kind: Literal["plant_trigger"] = "plant_trigger"
    zone_inputs: dict[ZoneId, dict[Name, float]] = Field(description="Zone id -> input name (unit as suffix) -> value over the step, from the zone's plan")
    cca_mass_flow_kg_s: dict[CircuitId, float] = Field(description="Circuit id -> applied global CCA mass flow over the step, kg/s")
    fallback_zones: list[ZoneId] = Field(default_factory=list, description="Rooms without a live agent: the plant runs its local fallback controller")
    planned_air_K: dict[ZoneId, float] = Field(
        default_factory=dict,
        description="Zone id -> the air temperature its controller planned for the end of the step, K: what a setpoint actuator hands the "
        "plant's local controller (a room without one gets the baseline's set-point)",
    )
    tag: ControlTag = Field(default="", description="HMAC-SHA256 (hex) of the message under the run's key (dmpc.run_control); empty in a run without one")


class RoomMeasurement(_Strict):
    """One room's true state at the end of a step and what happened during it: the truth the coordinator,
    the record and the KPIs read (zones do not receive it; they get :class:`RoomSignals`)."""

    air_temperature_K: float = Field(description="True room-air temperature at the end of the step (no measurement noise), K")
    state_K: Array1D | None = Field(
        default=None,
        description="Every node temperature of the room in the plant model's state order, shape (n_states,), K; "
        "None from a plant without the controllers' node states (an external plant that only has outputs)",
    )
    applied_inputs: dict[Name, float] = Field(description="Input name (unit as suffix) -> value actually applied over the step")
    disturbances: dict[Name, float] = Field(description="Disturbance name (unit as suffix) -> mean value over the step")
    heat_flows_W: dict[Name, float] = Field(
        description="Heat flow name (e.g. 'wall:room2', 'door:room2', 'cca') -> mean heat flow into the room over the step, W"
    )
    kpi_increments: dict[Name, float] = Field(description="KPI name (unit as suffix, e.g. 'energy_kJ', 'discomfort_Kh') -> increment over the step")


class RoomSignals(_Strict):
    """What the building measured in one room at the end of a step, and what acted on it during the step:
    all a zone's estimator needs (the scenario's [measurement] table says which signals)."""

    measured: dict[Name, float] = Field(
        description="Signal name (e.g. 'air_temperature_K', 'slab_surface_temperature_K', 'operative_temperature_K') -> measured value "
        "at the end of the step, noise included, K"
    )
    applied_inputs: dict[Name, float] = Field(description="Input name (unit as suffix) -> value actually applied over the step")
    disturbances: dict[Name, float] = Field(
        description="Disturbance name (unit as suffix; the room's doors as 'door_open:<roomA>-<roomB>', open share 0-1) -> mean value over the step"
    )
    state_K: Array1D | None = Field(
        default=None,
        description="Only under [measurement] full_state: every node temperature of the room in the plant model's state order, shape (n_states,), K",
    )


class PlantSignals(BusMessage):
    """The building's measurements after step ``step``, for the zones (``plant/signals``): measured
    signals, applied inputs and disturbances per room, no states unless the scenario asks for full_state."""

    kind: Literal["plant_signals"] = "plant_signals"
    simulated_time_s: float = Field(ge=0, description="Simulated time at the end of the step, s since the run start")
    rooms: dict[ZoneId, RoomSignals] = Field(description="Zone id -> what was measured in it")
    tag: ControlTag = Field(default="", description="HMAC-SHA256 (hex) of the message under the run's key (dmpc.run_control); empty in a run without one")


class PlantHistoryRequest(BusMessage):
    """A resumed coordinator asking the plant for its measurements from step ``step`` on (the payload
    of a get on plant/history; the plant replies with one PlantMeasurement per step it simulated), or a
    zone asking for the signals from step ``step`` on (a get on plant/signals_history; one PlantSignals per step)."""

    kind: Literal["plant_history_request"] = "plant_history_request"


class PlantStateRequest(BusMessage):
    """A restarted plant asking the coordinator for the last measurement it received (the payload of
    a get on coordinator/plant_state); the reply is that PlantMeasurement, or none before step 0 ended."""

    kind: Literal["plant_state_request"] = "plant_state_request"


class PlantMeasurement(BusMessage):
    """The plant's measurement after simulating step ``step``."""

    kind: Literal["plant_measurement"] = "plant_measurement"
    simulated_time_s: float = Field(ge=0, description="Simulated time at the end of the step, s since the run start")
    rooms: dict[ZoneId, RoomMeasurement] = Field(description="Zone id -> its measurement")
    meters_J: dict[Name, float] = Field(
        default_factory=dict,
        description="Building meter (e.g. EnergyPlus's 'Electricity:HVAC') -> energy it metered over the step, J; empty for a plant without meters",
    )
    tag: ControlTag = Field(default="", description="HMAC-SHA256 (hex) of the message under the run's key (dmpc.run_control); empty in a run without one")


class PlantForecast(BusMessage):
    """The disturbance forecast one zone needs over its horizon, from step ``step`` on."""

    kind: Literal["plant_forecast"] = "plant_forecast"
    zone_id: ZoneId = Field(description="The zone this forecast is for")
    start_time_s: float = Field(ge=0, description="Simulated time at the start of the first interval, s since the run start")
    sampling_s: float = Field(gt=0, description="Interval length, s")
    series: dict[Name, Array1D] = Field(
        description="Disturbance name (unit as suffix, e.g. 'outdoor_temperature_K', 'facade_irradiance_W_m2', "
        "'occupants'; a door as 'door_open:<roomA>-<roomB>', its coupling's rooms in the scenario's order) "
        "-> value per interval, shape (horizon,)"
    )
    tag: ControlTag = Field(default="", description="HMAC-SHA256 (hex) of the message under the run's key (dmpc.run_control); empty in a run without one")


Message = Annotated[
    ZoneTemperature
    | ZoneCca
    | ZonePlan
    | RegisterRequest
    | RegisterReply
    | StepStart
    | CoordinatorIteration
    | RunControl
    | PlantTrigger
    | PlantHistoryRequest
    | PlantStateRequest
    | PlantMeasurement
    | PlantSignals
    | PlantForecast,
    Field(discriminator="kind"),
]
"""Any bus message, discriminated by ``kind``."""

MESSAGE_TYPES: Mapping[str, type[BusMessage]] = MappingProxyType(
    {get_args(cls.model_fields["kind"].annotation)[0]: cls for cls in get_args(get_args(Message)[0])}
)
"""Message kind -> its class."""
