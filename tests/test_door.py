"""Open-door air exchange: the closed form and its even polynomial fit."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from dmpc.model.door import closed_form_heat_flow_W, closed_form_volume_flow, fit_door, main
from dmpc.scenarios.schema import Door, load_scenario

PAPER_DOOR = Door(width_m=0.9, height_m=2.1, discharge_coefficient=0.65)


def test_closed_form_matches_the_reference_values():
    assert closed_form_volume_flow(PAPER_DOOR, 1.0) * 3600.0 == pytest.approx(390.0, rel=0.01)
    assert closed_form_heat_flow_W(PAPER_DOOR, 1.0) == pytest.approx(130.0, rel=0.02)
    assert closed_form_heat_flow_W(PAPER_DOOR, 2.0) == pytest.approx(370.0, rel=0.01)
    assert closed_form_volume_flow(PAPER_DOOR, -2.0) == closed_form_volume_flow(PAPER_DOOR, 2.0)


def test_fit_error_is_close_to_the_papers():
    fit = fit_door(PAPER_DOOR)
    assert fit.fit_range_K == 3.0
    assert fit.mae_W_2K < 20.0 and fit.rmse_W_2K < 25.0
    assert fit.mae_W < fit.rmse_W <= fit.max_error_W
    dT = np.linspace(-3.0, 3.0, 301)
    np.testing.assert_allclose(fit.heat_flow_W(dT), closed_form_heat_flow_W(PAPER_DOOR, dT), atol=fit.max_error_W + 1e-9)


def test_polynomial_is_even_and_heat_flow_is_antisymmetric_and_grows_over_the_range():
    fit = fit_door(PAPER_DOOR)
    dT = np.linspace(0.0, 3.0, 601)
    np.testing.assert_array_equal(fit.volume_flow(dT), fit.volume_flow(-dT))
    np.testing.assert_array_equal(fit.heat_flow_W(-dT), -fit.heat_flow_W(dT))
    assert np.all(fit.volume_flow(dT) > 0.0)
    assert np.all(np.diff(fit.heat_flow_W(dT[dT <= 0.98 * fit.fit_range_K])) > 0.0)
    assert fit.heat_flow_W(1.0) > 0.0  # the other room is warmer: heat comes in


def test_works_on_casadi_symbols_with_a_finite_slope_at_zero():
    fit = fit_door(PAPER_DOOR)
    dT = ca.SX.sym("dT")
    heat_W = fit.heat_flow_W(dT)
    slope = ca.Function("slope", [dT], [ca.jacobian(heat_W, dT)])
    value = ca.Function("heat", [dT], [heat_W])
    slope_at_zero = float(slope(0.0))
    assert np.isfinite(slope_at_zero) and slope_at_zero == pytest.approx(1.2 * 1005.0 * fit.c0)
    assert float(value(1.5)) == pytest.approx(fit.heat_flow_W(1.5))
    assert float(ca.Function("v", [dT], [fit.volume_flow(dT)])(0.7)) == pytest.approx(fit.volume_flow(0.7))


def test_fit_follows_the_scenario_door_and_is_cached():
    door = load_scenario("six_rooms").couplings[0].door
    assert fit_door(door) is fit_door(PAPER_DOOR)
    wider = fit_door(Door(width_m=1.8, height_m=2.1, discharge_coefficient=0.65))
    assert wider.c0 == pytest.approx(2.0 * fit_door(PAPER_DOOR).c0)
    with pytest.raises(ValueError):
        fit_door(PAPER_DOOR, fit_range_K=0.0)


def test_command_line_prints_the_fit(capsys):
    main([])
    out = capsys.readouterr().out
    assert "c0 =" in out and "MAE" in out and "RMSE" in out
