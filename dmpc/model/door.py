"""Buoyancy-driven air exchange through an open inner door, and the smooth polynomial the controllers use.

Closed form (Brown and Solvason; the DoorOpen model of the Modelica Buildings/IBPSA libraries): with
a temperature difference dT across an open door, warm air leaves through the top half and cold air
enters through the bottom half, each way with the volume flow

    V(dT) = (Cd * w * h / 3) * sqrt(g * h * |dT| / T0)        [m3/s]

and the exchanged heat flow is Q = rho * cp * V * dT. The square root has an infinite slope at
dT = 0, which an NLP solver does not like, so (as in the paper) V is replaced by the even polynomial
V(dT) = c0 + c2 dT^2 + c4 dT^4 fitted by least squares over the range of dT met in operation.

``python -m dmpc.model.door`` prints the fit and its error against the closed form.
"""

from __future__ import annotations

import argparse
import functools
from dataclasses import dataclass

import numpy as np

from dmpc.scenarios.schema import Door

GRAVITY_M_S2 = 9.80665
"""Standard gravity, m/s2."""
REFERENCE_TEMPERATURE_K = 293.15
"""T0: mean air temperature of the buoyancy term, K."""
AIR_DENSITY_KG_M3 = 1.2
"""rho: air density, kg/m3."""
AIR_HEAT_CAPACITY_J_KGK = 1005.0
"""cp: specific heat capacity of air, J/(kg K)."""
FIT_GRID_POINTS = 6001
"""Points of the uniform dT grids the fit and its errors are computed on, -."""
ERROR_RANGE_K = 2.0
"""Half-width of the dT range of the paper's fit errors, K."""


@dataclass(frozen=True)
class DoorFit:
    """V(dT) = c0 + c2 dT^2 + c4 dT^4, the volume flow each way through an open door, fitted to the closed form.

    Errors are in the exchanged heat flow Q = rho * cp * V * dT against the closed form, W, over
    |dT| <= fit_range_K (``mae_W``, ``rmse_W``, ``max_error_W``) and over |dT| <= 2 K (``*_2K``).

    Valid inside the fit range only: c4 < 0, so beyond it the heat flow stops growing (for the
    default door and range it peaks at 3.0 K) and near 4 K the volume flow turns negative. Fit over
    the range the plant actually meets.
    """

    c0: float
    """m3/s"""
    c2: float
    """m3/(s K2)"""
    c4: float
    """m3/(s K4)"""
    fit_range_K: float
    mae_W: float
    rmse_W: float
    mae_W_2K: float
    rmse_W_2K: float
    max_error_W: float

    def volume_flow(self, dT):
        """Volume flow each way, m3/s, for a temperature difference dT, K.

        Only + and * are used, so dT may be a float, a numpy array or a casadi SX/MX expression.
        """
        return _even_quartic(self.c0, self.c2, self.c4, dT)

    def heat_flow_W(self, dT):
        """Heat flow into this room, W, for dT = T_other - T_this, K (float, numpy array or casadi expression).

        Antisymmetric in dT, so what one room gains the other loses.
        """
        return AIR_DENSITY_KG_M3 * AIR_HEAT_CAPACITY_J_KGK * self.volume_flow(dT) * dT


def _even_quartic(c0: float, c2: float, c4: float, dT):
    """c0 + c2 dT^2 + c4 dT^4 in Horner form, with + and * only."""
    dT_squared = dT * dT
    return c0 + dT_squared * (c2 + c4 * dT_squared)


def closed_form_volume_flow(door: Door, dT):
    """Volume flow each way through the open ``door``, m3/s, for a temperature difference dT, K (float or array)."""
    return door.discharge_coefficient * door.width_m * door.height_m / 3.0 * np.sqrt(GRAVITY_M_S2 * door.height_m * np.abs(dT) / REFERENCE_TEMPERATURE_K)


def closed_form_heat_flow_W(door: Door, dT):
    """Heat flow into this room through the open ``door``, W, for dT = T_other - T_this, K (float or array)."""
    return AIR_DENSITY_KG_M3 * AIR_HEAT_CAPACITY_J_KGK * closed_form_volume_flow(door, dT) * dT


def fit_door(door: Door, fit_range_K: float = 3.0) -> DoorFit:
    """Least-squares fit of the even polynomial to the closed-form volume flow over |dT| <= fit_range_K, K."""
    if not fit_range_K > 0:
        raise ValueError(f"fit_range_K must be positive, got {fit_range_K}")
    return _fit(door.discharge_coefficient, door.width_m, door.height_m, float(fit_range_K))


@functools.lru_cache(maxsize=32)
def _fit(discharge_coefficient: float, width_m: float, height_m: float, fit_range_K: float) -> DoorFit:
    door = Door(discharge_coefficient=discharge_coefficient, width_m=width_m, height_m=height_m)
    dT = np.linspace(-fit_range_K, fit_range_K, FIT_GRID_POINTS)
    basis = np.stack([np.ones_like(dT), dT**2, dT**4], axis=1)
    solution, *_ = np.linalg.lstsq(basis, closed_form_volume_flow(door, dT), rcond=None)
    c0, c2, c4 = (float(c) for c in solution)
    error_W = _heat_flow_error_W((c0, c2, c4), door, fit_range_K)
    error_2K_W = _heat_flow_error_W((c0, c2, c4), door, ERROR_RANGE_K)
    return DoorFit(
        c0=c0,
        c2=c2,
        c4=c4,
        fit_range_K=fit_range_K,
        mae_W=float(np.mean(np.abs(error_W))),
        rmse_W=float(np.sqrt(np.mean(error_W**2))),
        mae_W_2K=float(np.mean(np.abs(error_2K_W))),
        rmse_W_2K=float(np.sqrt(np.mean(error_2K_W**2))),
        max_error_W=float(np.max(np.abs(error_W))),
    )


def _heat_flow_error_W(coefficients: tuple[float, float, float], door: Door, range_K: float) -> np.ndarray:
    """Fitted minus closed-form heat flow on a uniform grid over |dT| <= range_K, W."""
    dT = np.linspace(-range_K, range_K, FIT_GRID_POINTS)
    fitted_W = AIR_DENSITY_KG_M3 * AIR_HEAT_CAPACITY_J_KGK * _even_quartic(*coefficients, dT) * dT
    return fitted_W - closed_form_heat_flow_W(door, dT)


def main(argv: list[str] | None = None) -> None:
    """Print the fitted door polynomial, its errors and a table against the closed form."""
    defaults = Door()
    parser = argparse.ArgumentParser(prog="python -m dmpc.model.door", description=__doc__.split("\n")[0])
    parser.add_argument("--width", type=float, default=defaults.width_m, help="door width, m (default %(default)s)")
    parser.add_argument("--height", type=float, default=defaults.height_m, help="door height, m (default %(default)s)")
    parser.add_argument("--cd", type=float, default=defaults.discharge_coefficient, help="discharge coefficient, - (default %(default)s)")
    parser.add_argument("--range", type=float, default=3.0, dest="fit_range_K", help="fit range |dT| <=, K (default %(default)s)")
    args = parser.parse_args(argv)
    door = Door(width_m=args.width, height_m=args.height, discharge_coefficient=args.cd)
    fit = fit_door(door, args.fit_range_K)
    print(
        f"Open door {door.width_m} m x {door.height_m} m, Cd = {door.discharge_coefficient}, "
        f"T0 = {REFERENCE_TEMPERATURE_K} K, rho = {AIR_DENSITY_KG_M3} kg/m3, cp = {AIR_HEAT_CAPACITY_J_KGK} J/(kg K)"
    )
    print(f"V(dT) = c0 + c2 dT^2 + c4 dT^4 fitted over |dT| <= {fit.fit_range_K} K:")
    print(f"  c0 = {fit.c0:.6e} m3/s   c2 = {fit.c2:.6e} m3/(s K2)   c4 = {fit.c4:.6e} m3/(s K4)")
    print("Heat flow error against the closed form:")
    print(f"  |dT| <= {fit.fit_range_K} K: MAE {fit.mae_W:.1f} W, RMSE {fit.rmse_W:.1f} W, max {fit.max_error_W:.1f} W")
    print(f"  |dT| <= {ERROR_RANGE_K} K: MAE {fit.mae_W_2K:.1f} W, RMSE {fit.rmse_W_2K:.1f} W (paper: MAE 8.4 W, RMSE 10.9 W)")
    print(f"{'dT K':>6} {'V closed m3/h':>14} {'V fit m3/h':>11} {'Q closed W':>11} {'Q fit W':>9}")
    for dT in np.linspace(0.0, fit.fit_range_K, 7):
        print(
            f"{dT:6.2f} {closed_form_volume_flow(door, dT) * 3600:14.1f} {fit.volume_flow(dT) * 3600:11.1f} "
            f"{closed_form_heat_flow_W(door, dT):11.1f} {fit.heat_flow_W(dT):9.1f}"
        )


if __name__ == "__main__":
    main()
