"""Random test states for the numeric core."""

from __future__ import annotations

import numpy as np


def random_state(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """A state away from singularities: |pitch| < 0.6 rad."""
    x = rng.normal(size=12) * scale
    x[6] = rng.uniform(-0.8, 0.8)
    x[7] = rng.uniform(-0.6, 0.6)
    x[8] = rng.uniform(-np.pi, np.pi)
    return x
