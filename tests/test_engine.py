"""The distributed-step engine (coordinator/engine.py) on its own: no bus, no solver."""

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from dmpc.model.horizon import shift_horizon
from dmpc.coordinator.engine import ITERATION_COLUMNS, StepEngine, ZoneAnswer, ZonePlanned
from dmpc.scenarios import load_scenario


@pytest.fixture(scope="module")
def scenario():
    return load_scenario()


def answer(scenario, flow: float, air: float, success: bool = True, status: str = "Solve_Succeeded") -> ZoneAnswer:
    N, dc = scenario.horizon_steps, scenario.collocation_points
    return ZoneAnswer(np.full(N, flow), np.full((N, dc), air), 0.1, 5, status, success)


def test_shift_horizon_drops_the_first_interval_and_repeats_the_last():
    z = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(shift_horizon(z), np.append(z[1:], z[-1]))
    t = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(shift_horizon(t), np.vstack([t[1:], t[-1:]]))
    np.testing.assert_array_equal(shift_horizon(t, 2), t[[2, 3, 3, 3]])
    np.testing.assert_array_equal(shift_horizon(t, 9), t[[3, 3, 3, 3]])
    np.testing.assert_array_equal(shift_horizon(t, 0), t)


def test_a_zone_that_misses_an_iteration_is_out_for_the_rest_of_the_step(scenario):
    engine = StepEngine(scenario)
    rooms = scenario.room_ids
    begun = engine.begin_step(0, rooms)
    assert set(begun.duals) == set(rooms) and all(not z.any() for z in begun.z.values())
    first = engine.iterate(1, {r: answer(scenario, 0.02, 294.0) for r in rooms[1:]}, wall_s=0.5)
    assert first.dropped == [rooms[0]] and first.missing == [rooms[0]] and first.answered == rooms[1:]
    assert first.status == "continue" and first.nash_published is None, "no trajectory before iteration 1: infinite Nash residual"
    assert [row["zone"] for row in first.rows] == rooms[1:] and all(list(row) == ITERATION_COLUMNS for row in first.rows)
    second = engine.iterate(2, {r: answer(scenario, 0.02, 294.0) for r in rooms})  # a late answer of rooms[0] is not taken
    assert rooms[0] not in second.answered and second.dropped == []
    assert second.status == "converged" and second.nash_max == 0.0 and second.next_iteration == 2
    assert all("iteration_wall_s" not in row for row in second.rows)
    report = engine.finish({r: ZonePlanned(np.array([0.1, 0.02, 0.0, 0.0, 0.0]), 0.02) for r in rooms})
    assert report.fallback == {rooms[0]} and rooms[0] not in report.cca_local
    assert report.cca_global == {c.id: pytest.approx(0.02) for c in scenario.cca_circuits}
    assert report.iterations == 2 and len(report.iteration_rows) == 2 * (len(rooms) - 1)
    assert set(engine.trajectories) == set(rooms[1:])


def test_failures_are_events_and_the_cap_ends_the_step(scenario):
    engine = StepEngine(scenario)
    rooms = scenario.room_ids
    engine.begin_step(0, rooms)
    for k in range(1, engine.max_iterations + 1):
        answers = {r: answer(scenario, 0.01 * (k % 2) + 0.001 * i, 294.0 + k) for i, r in enumerate(rooms)}
        answers[rooms[1]] = answer(scenario, 0.0, 294.0, success=False, status="degraded: 3 failures")
        update = engine.iterate(k, answers)
        if update.status != "continue":
            break
    assert update.status == "cap_reached" and update.iteration == scenario.admm.max_iterations
    assert [(e.event, e.zone) for e in update.events] == [("solver_failure", rooms[1]), ("zone_degraded", rooms[1])]
    assert update.events[0].details == {"status": "degraded: 3 failures"} and update.events[1].details == {}


def test_a_recorded_update_fed_back_gives_the_same_step(scenario):
    """What the reconstruction of a record does: the answers and the published updates of one
    engine, given to another, give the same rows, consensus variables and trajectories."""
    live, replayed = StepEngine(scenario), StepEngine(scenario)
    rooms = scenario.room_ids
    rng = np.random.default_rng(3)
    for step in range(3):
        live.begin_step(step, rooms)
        replayed.begin_step(step, rooms)
        for k in range(1, live.max_iterations + 1):
            answers = {r: answer(scenario, rng.uniform(0.0, 0.05), rng.uniform(293.0, 295.0)) for r in rooms}
            update = live.iterate(k, answers)
            published = SimpleNamespace(
                global_cca_kg_s=update.z,
                duals=update.duals,
                status=update.status,
                primal_residual_kg_s=update.primal_max,
                dual_residual_kg_s=update.dual_max,
                nash_residual_K=update.nash_published,
            )
            again = replayed.iterate(k, answers, recorded=published)
            assert again.rows == update.rows and again.status == update.status
            if update.status != "continue":
                break
        plans = {r: ZonePlanned(np.zeros(5), 0.01) for r in rooms}
        assert live.finish(plans).iteration_rows == replayed.finish(plans).iteration_rows
    for circuit in live.consensus:
        np.testing.assert_array_equal(live.consensus[circuit].z, replayed.consensus[circuit].z)
        assert live.consensus[circuit].duals.keys() == replayed.consensus[circuit].duals.keys()
        for zone, dual in live.consensus[circuit].duals.items():
            np.testing.assert_array_equal(dual, replayed.consensus[circuit].duals[zone])
    assert all(np.array_equal(live.trajectories[r], replayed.trajectories[r]) for r in rooms)


def test_decentralized_has_one_iteration_and_no_residuals(scenario):
    engine = StepEngine(scenario, admm=False)
    engine.begin_step(0, scenario.room_ids)
    update = engine.iterate(1, {r: answer(scenario, 0.03, 294.0) for r in scenario.room_ids})
    assert engine.max_iterations == 1 and update.status == "converged"
    assert all(np.isnan(row["primal_residual"]) and row["converged"] for row in update.rows)
    report = engine.finish({r: ZonePlanned(np.zeros(5), 0.03, fallback=r == "room2") for r in scenario.room_ids})
    assert np.isnan(report.primal_residual) and report.fallback == {"room2"} and "room2" in report.cca_local


@pytest.mark.parametrize(
    "module, not_loaded",
    [
        ("dmpc.coordinator.process", ["dmpc.coordinator.resume", "dmpc.records.reconstruct", "dmpc.records.check"]),
        ("dmpc.coordinator.resume", ["dmpc.coordinator.process", "dmpc.records.check"]),
        ("dmpc.records.reconstruct", ["dmpc.coordinator.process", "dmpc.coordinator.resume", "dmpc.records.check"]),
        ("dmpc.records.check", ["dmpc.coordinator.process", "dmpc.coordinator.resume"]),
        ("dmpc.coordinator.engine", ["dmpc.coordinator.closed_loop", "dmpc.coordinator.process", "dmpc.records.reconstruct"]),
    ],
)
def test_no_import_cycle_between_the_coordinator_and_the_reconstruction(module, not_loaded):
    code = f"import sys, {module}; print(' '.join(m for m in {not_loaded!r} if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "", f"importing {module} loads {done.stdout.strip()}"
