"""Moving a prediction horizon on between MPC steps: one rule for every trajectory that is carried
over (the global CCA, the duals, the exchanged air trajectories, the solvers' warm starts)."""

from __future__ import annotations

import numpy as np


def shift_horizon(values: np.ndarray, by: int = 1) -> np.ndarray:
    """The horizon moved on ``by`` intervals along the first axis: the first ``by`` rows dropped, the
    last one repeated in their place (``by`` at or past the horizon: the last row throughout)."""
    values = np.asarray(values)
    n = len(values)
    return values[np.minimum(np.arange(n) + by, n - 1)] if n else values.copy()
