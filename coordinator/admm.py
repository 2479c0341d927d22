"""The coordinator's mathematics: consensus ADMM on the shared CCA mass flow (paper Eq. 10-13) and the
Nash residual of the exchanged room-air temperature trajectories (Eq. 1)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.horizon import shift_horizon


def global_cca(local_copies: dict[str, np.ndarray], duals: dict[str, np.ndarray], rho: float, upper_bound: float) -> np.ndarray:
    """Eq. 10 over what the supply can deliver: argmin_z sum_i lambda_i (u_i - z) + rho/2 (u_i - z)^2
    subject to 0 <= z <= upper_bound (kg/s, per interval), where ``upper_bound`` is the circuit's
    :attr:`~dmpc.scenarios.schema.CcaCircuit.section_flow_max_kg_s`: the section's own bound and, with
    a pump capacity, that capacity over the sections, since every section receives z.

    Per interval the objective is a convex quadratic in the one variable z with its minimum at
    mean(u_i + lambda_i / rho), so the constrained minimum is that mean clipped: the exact Euclidean
    projection onto the supply's feasible set, i.e. consensus ADMM with the set's indicator in the
    z-step (Boyd et al. 2011, section 7.1), the zones' problems and messages unchanged. A sharing
    formulation (section 7.3: own flows summing to at most the capacity) would model valves per room
    section, which a circuit with one supply flow does not have."""
    zones = sorted(local_copies)
    stacked = np.stack([local_copies[z] + duals[z] / rho for z in zones])
    return np.clip(stacked.mean(axis=0), 0.0, upper_bound)


def update_duals(local_copies: dict[str, np.ndarray], duals: dict[str, np.ndarray], z: np.ndarray, rho: float) -> dict[str, np.ndarray]:
    """Eq. 11: lambda_i <- lambda_i + rho (u_i - z)."""
    return {zone: duals[zone] + rho * (local_copies[zone] - z) for zone in local_copies}


def primal_residuals(local_copies: dict[str, np.ndarray], z: np.ndarray) -> dict[str, float]:
    """Eq. 12 per zone: mean over the horizon of |u_i - z|, kg/s."""
    return {zone: float(np.mean(np.abs(u - z))) for zone, u in local_copies.items()}


def dual_residual(z_new: np.ndarray, z_old: np.ndarray) -> float:
    """Eq. 13: mean over the horizon of |z^{k+1} - z^k|, kg/s."""
    return float(np.mean(np.abs(z_new - z_old)))


def nash_residuals(trajectories: dict[str, np.ndarray], previous: dict[str, np.ndarray]) -> dict[str, float]:
    """Eq. 1 per zone: mean over the horizon of |T^{k+1} - T^k| of the room air, K.
    A zone without a previous trajectory has not reached an equilibrium: infinite residual."""
    return {zone: (float(np.mean(np.abs(t - previous[zone]))) if zone in previous else float("inf")) for zone, t in trajectories.items()}


@dataclass
class Residuals:
    """Eq. 12 and Eq. 1 per zone and Eq. 13 for the circuit, after one iteration."""

    primal: dict[str, float]
    dual: float
    nash: dict[str, float]

    def of(self, zone: str) -> tuple[float, float, float]:
        """(primal, Nash, dual) of one zone; NaN where it has none (no trajectory this iteration)."""
        return self.primal.get(zone, float("nan")), self.nash.get(zone, float("nan")), self.dual


def residuals(
    local_copies: dict[str, np.ndarray], z_new: np.ndarray, z_old: np.ndarray, trajectories: dict[str, np.ndarray], previous_trajectories: dict[str, np.ndarray]
) -> Residuals:
    """The residuals the coordinator decides on, from what it had: shared by the live coordinator
    and by replays of its record, so the two cannot drift apart."""
    return Residuals(primal_residuals(local_copies, z_new), dual_residual(z_new, z_old), nash_residuals(trajectories, previous_trajectories))


@dataclass
class IterationResult:
    z: np.ndarray
    duals: dict[str, np.ndarray]
    residuals: Residuals
    converged: bool

    @property
    def primal(self) -> dict[str, float]:
        return self.residuals.primal

    @property
    def dual(self) -> float:
        return self.residuals.dual

    @property
    def nash(self) -> dict[str, float]:
        return self.residuals.nash

    @property
    def primal_max(self) -> float:
        return max(self.primal.values(), default=0.0)

    @property
    def nash_max(self) -> float:
        return max(self.nash.values(), default=0.0)


@dataclass(frozen=True)
class ResidualScale:
    """What one threshold means on any building: the residuals divided by the circuit's flow range
    (Eq. 12 and 13, kg/s over kg/s) and by the occupied comfort band's width (Eq. 1, K over K). A
    threshold given here replaces the absolute one of the same residual; None keeps it."""

    flow_range_kg_s: float
    band_width_K: float
    primal_of_range: float | None = None
    dual_of_range: float | None = None
    nash_of_band: float | None = None


@dataclass(frozen=True)
class RhoBalancing:
    """Residual balancing (Boyd et al. 2011, section 3.4.1): rho times ``factor`` when the primal
    residual exceeds ``balance`` times the dual one, divided by it when the dual exceeds ``balance``
    times the primal, within [``rho_min``, ``rho_max``]. The residuals compared are relative
    (Wohlberg 2017): the primal ||u - z|| over max(||u||, ||z||), the dual rho ||z^{k+1} - z^k|| over
    ||lambda||, both dimensionless, so the rule does not depend on the units of the flow or of the
    objective. The duals are the unscaled lambda of Eq. 11, so a new rho leaves them as they are
    (the scaled dual lambda / rho of Boyd's section 3.1.1 is what his rule rescales)."""

    factor: float
    balance: float
    rho_min: float
    rho_max: float

    def next_rho(self, rho: float, copies: np.ndarray, z_new: np.ndarray, z_old: np.ndarray, duals: np.ndarray, floor_kg_s: float) -> float:
        """The penalty for the next iteration from this one's copies (zones, N), z before and after, and
        the new duals (zones, N); ``floor_kg_s`` keeps an idle circuit (all flows 0) from dividing by 0."""
        n = copies.shape[0]
        primal = np.linalg.norm(copies - z_new) / max(np.linalg.norm(copies), np.sqrt(n) * np.linalg.norm(z_new), floor_kg_s)
        dual = rho * np.sqrt(n) * np.linalg.norm(z_new - z_old) / max(np.linalg.norm(duals), rho * floor_kg_s)
        if primal > self.balance * dual:
            return min(rho * self.factor, self.rho_max)
        if dual > self.balance * primal:
            return max(rho / self.factor, self.rho_min)
        return rho


@dataclass
class ConsensusState:
    """ADMM variables of one CCA circuit across iterations and MPC steps (shifted between steps).
    ``scale``: thresholds relative to the flow range and the band (none: the absolute ones);
    ``balancing``: an adaptive rho (none: rho stays as given)."""

    horizon: int
    rho: float
    upper_bound: float
    primal_threshold: float
    dual_threshold: float
    nash_threshold: float
    scale: ResidualScale | None = None
    balancing: RhoBalancing | None = None
    z: np.ndarray = field(init=False)
    duals: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        self.z = np.zeros(self.horizon)

    def dual_of(self, zone: str) -> np.ndarray:
        """A zone's dual; a zone seen for the first time starts at 0 (Algorithm 1)."""
        return self.duals.setdefault(zone, np.zeros(self.horizon))

    def iterate(
        self, local_copies: dict[str, np.ndarray], trajectories: dict[str, np.ndarray], previous_trajectories: dict[str, np.ndarray]
    ) -> IterationResult:
        """One coordinator update from the zones that answered: Eq. 10, 11, 12, 13 and 1, the stop rule,
        and with balancing the rho the zones solve the next iteration with."""
        duals = {zone: self.dual_of(zone) for zone in local_copies}
        z_new = global_cca(local_copies, duals, self.rho, self.upper_bound)
        new_duals = update_duals(local_copies, duals, z_new, self.rho)
        found = residuals(local_copies, z_new, self.z, trajectories, previous_trajectories)
        if self.balancing is not None and local_copies:
            zones = sorted(local_copies)
            copies, lam = np.stack([local_copies[z] for z in zones]), np.stack([new_duals[z] for z in zones])
            self.rho = self.balancing.next_rho(self.rho, copies, z_new, self.z, lam, 1e-3 * self.upper_bound)
        self.z = z_new
        self.duals.update(new_duals)
        return IterationResult(z_new, new_duals, found, self.stops(found))

    def stops(self, found: Residuals) -> bool:
        """The stop rule: every zone's primal and Nash residual and the dual residual under their
        thresholds, each absolute or, where :class:`ResidualScale` gives one, relative."""
        primal, dual, nash = max(found.primal.values(), default=0.0), found.dual, max(found.nash.values(), default=0.0)
        scale = self.scale
        if scale is None:
            return primal < self.primal_threshold and dual < self.dual_threshold and nash < self.nash_threshold
        return (
            (primal < self.primal_threshold if scale.primal_of_range is None else primal / scale.flow_range_kg_s < scale.primal_of_range)
            and (dual < self.dual_threshold if scale.dual_of_range is None else dual / scale.flow_range_kg_s < scale.dual_of_range)
            and (nash < self.nash_threshold if scale.nash_of_band is None else nash / scale.band_width_K < scale.nash_of_band)
        )

    def shift(self):
        """A new MPC step: the horizon moves one interval; the last value is repeated."""
        self.z = shift_horizon(self.z)
        self.duals = {zone: shift_horizon(lam) for zone, lam in self.duals.items()}

    def adopt(
        self,
        local_copies: dict[str, np.ndarray],
        z: np.ndarray,
        duals: dict[str, np.ndarray],
        trajectories: dict[str, np.ndarray],
        previous_trajectories: dict[str, np.ndarray],
        rho: float | None = None,
    ) -> IterationResult:
        """One iteration whose update is known (a replay of a record: what the coordinator sent): the
        residuals (Eq. 12, 13, 1) of the local copies against the given ``z``, which, with ``duals``
        and the ``rho`` sent (none: unchanged), becomes the state; the stop rule as in :meth:`iterate`."""
        z = np.asarray(z, float)
        duals = {zone: np.asarray(lam, float) for zone, lam in duals.items()}
        found = residuals(local_copies, z, self.z, trajectories, previous_trajectories)
        if rho is not None:
            self.rho = float(rho)
        self.z = z
        self.duals.update(duals)
        return IterationResult(z, duals, found, self.stops(found))
