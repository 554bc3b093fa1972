"""Vectorised SO(3) / SE(3) helpers (numpy), in GTSAM's conventions.

Poses are carried as a rotation array ``R`` (..., 3, 3) and a translation ``t`` (..., 3), with
``p_a = R_a_b @ p_b + t_a_b``. Tangent vectors are ``xi = [omega; v]`` (rotation first, GTSAM
order), perturbations are on the right: ``T * Exp(xi)``.
"""

from __future__ import annotations

import numpy as np


def skew(w: np.ndarray) -> np.ndarray:
    """Skew matrices [w]x of vectors w (..., 3) -> (..., 3, 3), so that [w]x @ p = w x p."""
    w = np.asarray(w, dtype=float)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1] = -w[..., 2]
    S[..., 0, 2] = w[..., 1]
    S[..., 1, 0] = w[..., 2]
    S[..., 1, 2] = -w[..., 0]
    S[..., 2, 0] = -w[..., 1]
    S[..., 2, 1] = w[..., 0]
    return S
