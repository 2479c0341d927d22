"""The centralized MPC problem: the coupled building in one NLP, the benchmark the distributed
method is compared with (``closed_loop.CentralizedStrategy``, the optimality test). No agent solves
it, so it lives here rather than in ``agents/ocp.py``, whose collocation builder it uses.

Its speed comes from the warm start (``benchmarks/centralized.py`` measures it): each step starts
from the previous step's primal-dual point shifted one interval, the interval it brings in at the
horizon's end from the inputs planned one day before it, its states simulated from the new state
under those inputs (40 steps from Monday 8 a.m.: 699 -> 585 IPOPT iterations), and IPOPT's warm-start options (a small
initial barrier parameter and bound pushes). A step whose warm start does not converge within
``dual_warm_max_iter`` iterations tries again with a larger barrier parameter, then from the
shifted primal point alone, so every step ends at a converged optimum of the same problem. MUMPS
runs with the scenario's pivot tolerance (``[solver] mumps_pivtol``, 1e-4 by default): with IPOPT's
1e-6 the evening and night steps, whose warm starts sit at a small barrier parameter, spent most of
their iterations on spurious Hessian regularization (at 22:30: 26 iterations with 1e-4 against 200
without converging at 1e-6).
"""

from __future__ import annotations

from ..agents.ocp import CollocationProblem
from ..model.physics import BuildingPhysics


class CentralizedProblem(CollocationProblem):
    """The coupled building in one NLP, one shared CCA mass flow per circuit."""

    warm_start_duals = True
    periodic_tail_s = 86400.0
    dual_warm_fallback = True
    dual_warm_max_iter = 60
    """Before the step tries again with ``dual_warm_retry``. Since the warm start's states are simulated
    from the new state, its slowest steps converge in 26-51 iterations (one replayed day from Monday
    8 a.m.: 0 retries, 1,267 iterations in the 95 warm steps, against 6 retries and 1,404 at 30)."""
    dual_warm_retry = {
        "ipopt.max_iter": 60,
        "ipopt.mu_init": 1e-4,
        "ipopt.warm_start_bound_push": 1e-4,
        "ipopt.warm_start_slack_bound_push": 1e-4,
        "ipopt.warm_start_mult_bound_push": 1e-4,
    }
    """The second attempt: the same primal-dual point, a larger barrier parameter and bound pushes
    (measured at 13:00, where the first attempt did not converge in 30 iterations: 36 iterations,
    against 154 from the primal point alone); if it too fails, the primal point alone."""

    def __init__(self, physics: BuildingPhysics):
        super().__init__(physics, physics.building_model, list(physics.room_ids), shared_cca=True, admm=False)
