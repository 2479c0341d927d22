"""The MPC step loop of every run, in one process or over the bus: decide, apply, record.

One step::

    report = side.decide(step)            # the zones' answers: solved here, or gathered from the bus
    outcome = side.apply(step, report)    # the plant: simulated here, or triggered and measured over the bus
    log.record(step, report, outcome)     # timeseries.csv and iterations.csv rows, computation time

:func:`run_steps` is that loop; a :class:`StepSide` says where the answers and the measurement come
from (``closed_loop.InProcessSide``, ``process.Coordinator``), a :class:`RunLog` keeps what the run
writes. Events go through the run log's :class:`~dmpc.output.rundir.EventLog`, as they happen.
"""

from __future__ import annotations

from time import perf_counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np
import pandas as pd

from ..model.physics import BuildingPhysics
from ..output.rundir import EventLog
from ..output.timeseries import timeseries_columns, timeseries_row
from ..plant.simulator import StepOutcome
from ..scenarios.schema import Scenario
from .engine import StepEvent, StepReport

if TYPE_CHECKING:
    from ..plant.signals import Disturbances

ProgressCallback = Callable[[int, int, StepReport], None]


class RunLog:
    """What a run keeps as it goes: a ``timeseries.csv`` row and the ``iterations.csv`` rows of every
    step, the computation time, and the events (written, or kept, by ``events``)."""

    def __init__(self, scenario: Scenario, physics: BuildingPhysics, disturbances: Disturbances, events: EventLog, iteration_columns: list[str]):
        self.scenario, self.physics, self.disturbances, self.events = scenario, physics, disturbances, events
        self.iteration_columns = iteration_columns
        self.rows: list[dict] = []
        self.iteration_rows: list[dict] = []
        self.computation_s = 0.0

    @property
    def steps_done(self) -> int:
        return len(self.rows)

    def step_event(self, step: int, event: StepEvent) -> None:
        """A zone's ``solver_failure`` or ``zone_degraded`` in one iteration of ``step``."""
        self.events.emit(event.event, step, zone=event.zone, iteration=event.iteration, **event.details)

    def record(self, step: int, report: StepReport, outcome: StepOutcome) -> None:
        self.computation_s += report.computation_s
        self.rows.append(timeseries_row(self.scenario, self.physics, step, self.disturbances, report, outcome))
        self.iteration_rows += report.iteration_rows

    def timeseries(self, state: np.ndarray) -> pd.DataFrame:
        """The rows so far; ``state``, the building's last, names the columns of a run without a step."""
        return pd.DataFrame(self.rows, columns=timeseries_columns(self.scenario, self.physics, self.disturbances, state))

    def iterations(self) -> pd.DataFrame:
        return pd.DataFrame(self.iteration_rows, columns=self.iteration_columns)


class StepSide(Protocol):
    """Where a step's decision and the plant's answer come from."""

    plant_in_computation: bool
    """Whether a step's computation time runs until the plant's answer (over the bus: the building
    waits for it) or ends with the decision (in one process: the simulation stands for the building)."""

    def applied_alone(self, step: int) -> tuple[StepReport, StepOutcome] | None:
        """A step the plant applied on its own (over the bus: while cut off from the coordinator), as
        it reported it; None for a step to decide."""

    def decide(self, step: int) -> StepReport:
        """The step's decision from the zones' (or the building's) answers; emits its events on the run log."""

    def apply(self, step: int, report: StepReport) -> StepOutcome:
        """The plant runs the step; ``report`` is updated to the inputs it applied and its fallback rooms."""

    def step_done(self, step: int, report: StepReport) -> None:
        """After the step is recorded."""


def run_steps(side: StepSide, log: RunLog, first_step: int, steps: int, progress: ProgressCallback | None = None) -> None:
    """Steps ``first_step`` to ``steps - 1``: decide, a ``fallback`` event per room under the fallback
    controller, apply, record. A step the plant applied alone is recorded as it reported it."""
    for step in range(first_step, steps):
        alone = side.applied_alone(step)
        if alone is not None:
            report, outcome = alone
            for rid in sorted(report.fallback):
                log.events.emit("fallback", step, zone=rid)
            log.record(step, report, outcome)
            if progress is not None:
                progress(step, steps, report)
            continue
        started = perf_counter()
        report = side.decide(step)
        for rid in sorted(report.fallback):
            log.events.emit("fallback", step, zone=rid)
        decided = perf_counter()
        outcome = side.apply(step, report)
        report.computation_s = (perf_counter() if side.plant_in_computation else decided) - started
        log.record(step, report, outcome)
        side.step_done(step, report)
        if progress is not None:
            progress(step, steps, report)
