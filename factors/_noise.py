"""Noise sigmas shared by the image-measurement factors."""

from __future__ import annotations

import numpy as np


def pixel_sigmas(sigma_px: float) -> np.ndarray:
    """Noise sigmas (2,) of a 2-D pixel residual: [sigma_px, sigma_px] in pixels."""
    if not sigma_px > 0:
        raise ValueError(f"sigma_px must be positive, got {sigma_px}")
    return np.array([sigma_px, sigma_px], dtype=float)
