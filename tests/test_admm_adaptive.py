"""Scaled residuals and the adaptive penalty (issue 24 item 2): residual balancing on relative
residuals changes rho in the right direction and does not depend on the units of the flow or of the
objective; relative thresholds stop where the absolute ones would on a building of another size;
the coordinator sends rho to the zones, in one process and in its messages; off, nothing changes."""

from __future__ import annotations

import numpy as np
import pytest

from dmpc.agents.zone import ZoneController
from dmpc.coordinator.admm import ConsensusState, Residuals, ResidualScale, RhoBalancing
from dmpc.coordinator.closed_loop import run_closed_loop
from dmpc.coordinator.engine import StepEngine, ZoneAnswer
from dmpc.messages import CoordinatorIteration, decode, encode
from dmpc.scenarios.schema import scenario_from_dict

BALANCING = RhoBalancing(factor=2.0, balance=10.0, rho_min=1e-3, rho_max=1e3)
INCARNATION = "0" * 32


def balanced_case(rng, zones=4, N=6):
    copies = rng.uniform(0.0, 0.1, (zones, N))
    z_old = rng.uniform(0.0, 0.1, N)
    z_new = copies.mean(axis=0)
    duals = rng.normal(0.0, 0.05, (zones, N))
    return copies, z_new, z_old, duals


def test_rho_grows_while_the_copies_disagree_and_shrinks_while_z_moves_alone():
    N = 6
    copies = np.stack([np.full(N, 0.1), np.zeros(N)])  # the copies far apart, z still: primal >> dual
    z = np.full(N, 0.05)
    duals = np.stack([np.full(N, 0.01), np.full(N, -0.01)])
    assert BALANCING.next_rho(1.0, copies, z, z, duals, 1e-4) == 2.0
    agreed = np.stack([np.full(N, 0.05), np.full(N, 0.05)])  # the copies agree, z jumped: dual >> primal
    assert BALANCING.next_rho(1.0, agreed, z, np.zeros(N), duals, 1e-4) == 0.5
    assert BALANCING.next_rho(1e3, copies, z, z, duals, 1e-4) == 1e3  # within its range
    assert BALANCING.next_rho(1e-3, agreed, z, np.zeros(N), duals, 1e-4) == 1e-3
    idle = np.zeros((2, N))
    assert BALANCING.next_rho(1.0, idle, np.zeros(N), np.zeros(N), np.zeros((2, N)), 1e-4) == 1.0  # an idle circuit: no change


@pytest.mark.parametrize("seed", range(10))
def test_the_balancing_does_not_depend_on_the_units_of_the_flow_or_the_objective(seed):
    """Flows in other units (times a) and an objective in other units (rho and duals times b): the
    same decision, rho moved by the same factor."""
    rng = np.random.default_rng(seed)
    copies, z_new, z_old, duals = balanced_case(rng)
    copies[0] += rng.uniform(0, 0.2)  # a case that may move rho either way
    rho = float(10 ** rng.uniform(-1, 1))
    a, b = float(10 ** rng.uniform(-3, 3)), float(10 ** rng.uniform(-3, 3))
    base = BALANCING.next_rho(rho, copies, z_new, z_old, duals, 1e-9) / rho
    scaled_balancing = RhoBalancing(2.0, 10.0, 1e-3 * b / a, 1e3 * b / a)
    # the flow in other units: rho and duals (objective units per flow^2, per flow) change with it
    moved = scaled_balancing.next_rho(rho * b / a**2, a * copies, a * z_new, a * z_old, duals * b / a, 1e-9 * a) / (rho * b / a**2)
    assert moved == pytest.approx(base)


def test_relative_thresholds_mean_the_same_on_a_circuit_of_another_size():
    """The same consensus on a circuit ten times larger (flows ten times larger): the absolute
    threshold stops one and not the other, the relative one both or neither."""
    found_small = Residuals({"a": 0.004}, 0.0005, {"a": 0.01})
    found_large = Residuals({"a": 0.04}, 0.005, {"a": 0.01})
    absolute = [ConsensusState(4, 1.0, m, 0.01, 0.2, 0.2) for m in (0.1, 1.0)]
    assert absolute[0].stops(found_small) and not absolute[1].stops(found_large)
    relative = [ConsensusState(4, 1.0, m, 0.01, 0.2, 0.2, ResidualScale(m, 2.5, 0.05, 0.01, 0.1)) for m in (0.1, 1.0)]
    assert relative[0].stops(found_small) and relative[1].stops(found_large)
    tighter = [ConsensusState(4, 1.0, m, 0.01, 0.2, 0.2, ResidualScale(m, 2.5, 0.02, 0.01, 0.1)) for m in (0.1, 1.0)]
    assert not tighter[0].stops(found_small) and not tighter[1].stops(found_large)
    band = ConsensusState(4, 1.0, 0.1, 0.01, 0.2, 1.0, ResidualScale(0.1, 2.5, None, None, 0.001))  # Nash: 0.01 K of a 2.5 K band
    assert not band.stops(found_small)


def adaptive(scenario, on=True):
    data = scenario.model_dump(mode="json")
    data.update(horizon_steps=24, start="1999-01-04T00:00:00")
    data["costs"]["convector_weight"] = 10.0 * data["costs"]["convector_weight"]  # every room wants its CCA (tests/test_supply_capacity.py)
    data["cca_circuits"][0]["pump_mass_flow_max_kg_s"] = 0.36
    data["admm"].update(adaptive_rho=on, primal_threshold=1e-5, dual_threshold=1e-5)
    return scenario_from_dict(data)


def test_off_by_default_rho_stays_and_is_not_published(scenario):
    engine = StepEngine(scenario)
    assert not scenario.admm.adaptive_rho and engine.rho_published is None
    engine.begin_step(0, scenario.room_ids)
    full = np.full(scenario.horizon_steps, 0.1)
    engine.iterate(1, {z: ZoneAnswer(full * (i % 2), None, 0.0, 1, "Solve_Succeeded", True) for i, z in enumerate(scenario.room_ids)})
    assert all(engine.rho_of(z) == scenario.admm.rho for z in scenario.room_ids)


def test_the_engine_adapts_rho_and_a_replay_adopts_the_one_sent(scenario):
    sc = adaptive(scenario)
    engine = StepEngine(sc)
    engine.begin_step(0, sc.room_ids)
    N = sc.horizon_steps
    full = np.full(N, 0.1)
    answers = {z: ZoneAnswer(full, None, 0.0, 1, "Solve_Succeeded", True) for z in sc.room_ids}
    engine.iterate(1, answers)  # z from 0 to the cap, 0.06: it moved as far as the copies are from it, rho stays
    assert engine.rho_published == {"floor": sc.admm.rho}
    update = engine.iterate(2, answers)  # every copy at 0.1 again, z still at the cap: the copies disagree with a z that stands
    assert engine.rho_published == {"floor": 2.0 * sc.admm.rho}
    assert all(engine.rho_of(z) == 2.0 * sc.admm.rho for z in sc.room_ids)
    message = CoordinatorIteration(
        sender="coordinator",
        incarnation=INCARNATION,
        step=0,
        iteration=2,
        global_cca_kg_s=update.z,
        duals=update.duals,
        rho=engine.rho_published,
        primal_residual_kg_s=update.primal_max,
        dual_residual_kg_s=update.dual_max,
        nash_residual_K=None,
        status=update.status,
        next_iteration=update.next_iteration,
    )
    received = decode(encode(message))
    assert received.rho == {"floor": 2.0 * sc.admm.rho}
    replay = StepEngine(sc)
    replay.begin_step(0, sc.room_ids)
    replay.iterate(1, answers)
    sent = CoordinatorIteration(**{**received.__dict__, "rho": {"floor": 5.0}})  # what another coordinator sent, not what this one computes
    replay.iterate(2, answers, recorded=sent)
    assert replay.rho_of("room1") == 5.0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_a_coordinator_message_with_a_bad_rho_is_refused(bad):
    fields = dict(
        sender="coordinator",
        incarnation=INCARNATION,
        step=0,
        iteration=1,
        global_cca_kg_s={},
        duals={},
        primal_residual_kg_s=None,
        dual_residual_kg_s=None,
        nash_residual_K=None,
        status="continue",
        next_iteration=2,
    )
    assert decode(encode(CoordinatorIteration(**fields, rho={"floor": 1.0}))).rho == {"floor": 1.0}
    with pytest.raises(ValueError, match="rho"):
        CoordinatorIteration(**fields, rho={"floor": bad})


@pytest.mark.slow
def test_in_a_closed_loop_the_zones_solve_with_the_coordinators_rho(scenario, monkeypatch):
    """Each zone solve gets the rho the engine holds for its circuit at that moment: the scenario's
    to begin with, then, with the pump binding (the copies above z), larger."""
    sc = adaptive(scenario)
    seen = []
    solve = ZoneController.solve

    def recording(self, step, state, window, neighbours, z, dual, rho, *args, **kwargs):
        seen.append(rho)
        return solve(self, step, state, window, neighbours, z, dual, rho, *args, **kwargs)

    monkeypatch.setattr(ZoneController, "solve", recording)
    result = run_closed_loop(sc, "distributed", 2)
    assert seen[0] == sc.admm.rho and max(seen) > sc.admm.rho
    assert len(result.timeseries) == 2 and result.iterations["success"].astype(bool).all()
