"""The centralized MPC problem: the coupled building in one NLP, the benchmark the distributed
method is compared with (``closed_loop.CentralizedStrategy``, the optimality test). No agent solves
it, so it lives here rather than in ``agents/ocp.py``, whose collocation builder it uses.
"""

from __future__ import annotations

from ..agents.ocp import CollocationProblem
from ..model.physics import BuildingPhysics


class CentralizedProblem(CollocationProblem):
    """The coupled building in one NLP, one shared CCA mass flow per circuit."""

    warm_start_duals = False

    def __init__(self, physics: BuildingPhysics):
        super().__init__(physics, physics.building_model, list(physics.room_ids), shared_cca=True, admm=False)
