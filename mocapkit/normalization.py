"""Normalization: (x - mean) / std, with the std floored so that elements that barely vary in
the data are not scaled up without bound.

Two floors, on purpose: VAE input features are angles, velocities and heights whose real
variation is above 1e-3 wherever it exists; environment observations (Kitchen's untouched
objects: std ~1e-6 from sensor noise) must not be scaled up 1e6-fold and swamp a policy when an
evaluation episode moves them, so they get 1e-2 (in the environment's units: m, rad, m/s, rad/s).
"""

from __future__ import annotations

import numpy as np

VAE_FEATURE_STD_FLOOR = 1e-3
OBSERVATION_STD_FLOOR = 1e-2


def floored_std(std: np.ndarray, floor: float) -> np.ndarray:
    """``max(std, floor)`` elementwise."""
    return np.maximum(np.asarray(std), floor)
