"""What a run's arrays would take in memory, estimated from the scenario before anything is allocated.

A run holds two things whose size grows with the scenario: the controllers' collocation NLPs (their
CasADi expression graphs, the exact-Hessian and Jacobian functions IPOPT is built with, and IPOPT's
workspace), which grow with the decision variables, and the disturbance series (weather, schedules,
doors, the forecasts cut from them), which grow with the steps simulated plus the horizon. An
in-process run holds all of both in one process, so that is what is estimated: the larger of the
centralized problem and all zone problems together, and the series. A scenario whose estimate is
more than the machine's memory is refused before the first array exists, with the estimate, naming
its file and the field that makes it large.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..scenarios.schema import Scenario, ScenarioError
from .physics import INPUT_NAMES, BuildingPhysics

BYTES_PER_DECISION_VARIABLE = 20_000
"""Memory per decision variable of a collocation NLP, bytes: its SX graph, the solvers' Hessian,
Jacobian and gradient functions, IPOPT's and MUMPS's workspace (an upper figure; docs: results,
"Memory estimate of a scenario")."""

BYTES_PER_SERIES_STEP = 8_000
"""Peak memory per simulated step of the disturbance series, bytes, whatever the building (the solar
position and the facade transposition are computed per step, with their intermediates)."""

BYTES_PER_ROOM_STEP = 500
"""Memory per room and step of the series a room adds (its disturbances, forecasts and timeseries
columns), bytes."""


@dataclass(frozen=True)
class MemoryEstimate:
    decision_variables: int
    """Of the larger NLP layout: the centralized problem, or every zone problem together."""
    series_steps: int
    """Steps of the disturbance series: the steps simulated plus the horizon."""
    nlp_bytes: int
    series_bytes: int

    @property
    def total_bytes(self) -> int:
        return self.nlp_bytes + self.series_bytes


def decision_variables_per_interval(scenario: Scenario) -> int:
    """Of the larger layout per interval: the centralized problem (every node at every collocation
    point, every room's inputs and comfort slacks, a supply per circuit) or all zone problems
    together (each with its room's and its inner walls' nodes, its inputs and slacks)."""
    physics, degree = BuildingPhysics(scenario), scenario.collocation_points
    per_room = len(INPUT_NAMES) + 1 + 2 * degree  # its inputs, a consensus copy, the lower and upper slack at each point
    centralized = degree * len(physics.building_nodes) + len(scenario.rooms) * per_room + len(scenario.cca_circuits)
    zones = sum(degree * len(physics.zone_nodes(r)) + per_room for r in scenario.room_ids)
    return max(centralized, zones)


def estimate(scenario: Scenario, steps: int, solves: bool = True) -> MemoryEstimate:
    """The memory a run of ``steps`` sampling periods of ``scenario`` needs in one process (an upper
    figure); ``solves`` False for a run without NLPs (the rule-based baseline)."""
    variables = scenario.horizon_steps * decision_variables_per_interval(scenario) if solves else 0
    series_steps = steps + scenario.horizon_steps
    return MemoryEstimate(
        decision_variables=variables,
        series_steps=series_steps,
        nlp_bytes=variables * BYTES_PER_DECISION_VARIABLE,
        series_bytes=series_steps * (BYTES_PER_SERIES_STEP + BYTES_PER_ROOM_STEP * len(scenario.rooms)),
    )


def machine_memory_bytes() -> int:
    """The memory this process may use: the machine's physical memory, or its control group's limit when lower."""
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
    except OSError:
        return total
    return min(total, int(limit)) if limit.isdigit() else total


def _count(n: int) -> str:
    """An integer of any size as a short number (``3.56e+14``; Python ints outgrow floats)."""
    digits = str(n)
    return digits if len(digits) <= 6 else f"{digits[0]}.{digits[1:3]}e+{len(digits) - 1}"


def _size(n_bytes: int) -> str:
    for power, unit in enumerate(("B", "kB", "MB", "GB", "TB")):
        if n_bytes < 1000 ** (power + 1):
            return f"{n_bytes / 1000**power:.3g} {unit}"
    return f"{_count(n_bytes // 1000**4)} TB"


def check_fits(scenario: Scenario, steps: int, solves: bool = True, steps_field: str = "duration_days", limit_bytes: int | None = None) -> MemoryEstimate:
    """The estimate of a run of ``steps`` steps, or a ScenarioError of one line naming the scenario's
    file and the field that makes it larger than the machine's memory (``limit_bytes``, default
    :func:`machine_memory_bytes`): ``horizon_steps`` when the horizon's share is the larger, else
    ``steps_field`` (``duration_days``, or ``--days`` when that set the steps)."""
    found = estimate(scenario, steps, solves)
    limit = machine_memory_bytes() if limit_bytes is None else limit_bytes
    if found.total_bytes <= limit:
        return found
    per_step = found.series_bytes // found.series_steps
    horizon_share = found.nlp_bytes + scenario.horizon_steps * per_step
    if horizon_share >= found.total_bytes - horizon_share:
        field = f"horizon_steps: a {_count(scenario.horizon_steps)}-interval horizon"
    else:
        field = f"{steps_field}: {_count(steps)} steps of {scenario.sampling_s:g} s"
    nlps = f"{_count(found.decision_variables)} decision variables of the NLPs x {_size(BYTES_PER_DECISION_VARIABLE)}, " if solves else ""
    raise ScenarioError(
        scenario.source,
        [
            f"{field} would take about {_size(found.total_bytes)} of memory, more than this machine's {_size(limit)} "
            f"({nlps}{_count(found.series_steps)} steps of weather and schedules x {_size(per_step)})"
        ],
    )
