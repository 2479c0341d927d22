"""The coupled building integrated over one sampling period with held inputs (CVODES via CasADi)."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..model.physics import DISTURBANCE_NAMES, HEAT_CATEGORIES, INPUT_NAMES, BuildingPhysics, air_node


def plant_disturbances(disturbances, step: int) -> np.ndarray:
    """(rooms, len(DISTURBANCE)) disturbances of interval ``step`` of a ``signals.Disturbances``, in
    DISTURBANCE_NAMES order: what ``BuildingSimulator.step`` takes."""
    n = len(disturbances.room_ids)
    columns = {
        "outdoor_temperature_K": np.full(n, disturbances.outdoor_temperature_K[step]),
        "facade_irradiance_W_m2": disturbances.facade_irradiance_W_m2[:, step],
        "occupants": disturbances.occupants[:, step],
    }
    return np.stack([columns[name] for name in DISTURBANCE_NAMES], axis=1)


@dataclass(frozen=True)
class StepOutcome:
    """What one sampling period did to the building."""

    state: np.ndarray  # node temperatures at the end, K (building_nodes order)
    heat_J: np.ndarray  # (rooms, len(HEAT_CATEGORIES)) heat into each room by source over the period, J
    discomfort_Kh: np.ndarray  # (rooms,) integral of the comfort-band violation over the period, K h
    stored_J: float  # change of the heat stored in the whole building over the period, J


class BuildingSimulator:
    """Plant: the whole building's network, integrated accurately (tolerances 1e-8)."""

    def __init__(self, physics: BuildingPhysics, sampling_s: float, tolerance: float = 1e-8):
        self.physics = physics
        model = physics.building_model
        self.model = model
        self.n_rooms = len(physics.room_ids)
        self.capacities = model.capacities
        lower = ca.SX.sym("comfort_lower", self.n_rooms)
        upper = ca.SX.sym("comfort_upper", self.n_rooms)
        air = ca.vertcat(*[model.x[model.index(air_node(r))] for r in physics.room_ids])
        violation = ca.fmax(0, lower - air) + ca.fmax(0, air - upper)
        p = ca.vertcat(model.u, model.d, model.doors, lower, upper)
        dae = {"x": model.x, "p": p, "ode": model.xdot, "quad": ca.vertcat(model.heat, violation / 3600.0)}
        opts = {"abstol": tolerance, "reltol": tolerance, "max_num_steps": 100000}
        self._integrator = ca.integrator("plant", "cvodes", dae, 0.0, float(sampling_s), opts)
        self.sampling_s = float(sampling_s)

    @property
    def initial_state(self) -> np.ndarray:
        return self.physics.initial_state(self.model.nodes)

    def step(self, state, inputs, disturbances, door_open, comfort_lower, comfort_upper) -> StepOutcome:
        """Advance one period. ``inputs`` (rooms, len(INPUT)) per INPUT_NAMES, ``disturbances`` (rooms, len(DISTURBANCE))."""
        inputs = np.asarray(inputs, float).reshape(self.n_rooms, len(INPUT_NAMES))
        disturbances = np.asarray(disturbances, float).reshape(self.n_rooms, len(DISTURBANCE_NAMES))
        doors = np.atleast_1d(np.asarray(door_open, float))
        if doors.size == 0:
            doors = np.zeros(1)
        p = np.concatenate([inputs.ravel(), disturbances.ravel(), doors, np.asarray(comfort_lower, float), np.asarray(comfort_upper, float)])
        res = self._integrator(x0=np.asarray(state, float), p=p)
        x_end = np.array(res["xf"]).ravel()
        q = np.array(res["qf"]).ravel()
        n_heat = self.n_rooms * len(HEAT_CATEGORIES)
        heat = q[:n_heat].reshape(self.n_rooms, len(HEAT_CATEGORIES))
        stored = float(self.capacities @ (x_end - np.asarray(state, float)))
        return StepOutcome(state=x_end, heat_J=heat, discomfort_Kh=q[n_heat:], stored_J=stored)

    def step_through(self, state, inputs, forecast, step: int) -> StepOutcome:
        """Advance one period under interval ``step`` of ``forecast`` (a :class:`~.signals.Disturbances`
        whose weather, occupancy, doors and comfort band the plant takes as they come: the in-process
        closed loop's perfect forecast)."""
        return self.step(
            state,
            inputs,
            plant_disturbances(forecast, step),
            forecast.door_open[:, step],
            forecast.comfort_lower_K[:, step],
            forecast.comfort_upper_K[:, step],
        )
