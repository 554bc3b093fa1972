"""Robust kernels as IRLS weights on whole measurement rows.

A row is one measurement (a US point: 3 residuals; a wire point or a corner: 2; a point pair: 3;
a pose loop: 6). Its standardised size is the Mahalanobis-style norm
``z = sqrt(sum_j (r_j / std_j)^2)`` with ``std_j`` the residual's full marginal std (measurement
and stream noise). The kernels act on ``z`` with a threshold that leaves 95 % of the rows of a
correct model untouched, ``k_m = sqrt(chi2.ppf(0.95, m))``:

- ``huber``:  w = 1 for z <= k, k / z beyond (convex: safe from a poor start);
- ``cauchy``: w = 1 / (1 + (z / k)^2) (redescending: gross outliers lose all influence; start it
  from the Huber solution, GTSAM_NOTES: redescending kernels from a poor start fail);
- ``trim``:   w = 1 for z <= sqrt(chi2.isf(TRIM_TAIL, m)), 0 beyond: a hard redescender that
  keeps full efficiency on the inliers (run from the Huber solution; the default);
- ``none``:   w = 1.

A row is listed as an outlier, whatever the kernel, when a correct model would give a ``z`` that
large to any of the observation's ``n`` rows with probability below ``OUTLIER_FALSE_ALARM``
(``z > sqrt(chi2.isf(OUTLIER_FALSE_ALARM / n, m))``, about 5 sigma for 1,000 wire points).
"""

from __future__ import annotations

import numpy as np

from .distributions import chi2

KERNELS = ("huber", "cauchy", "trim", "none")
#: ``trim``: rows a correct model shows with probability below this get weight 0.
TRIM_TAIL = 1e-3
INLIER_PROBABILITY = 0.95
#: Probability that a correct model shows one false outlier in a whole observation.
OUTLIER_FALSE_ALARM = 0.01


def threshold(m: int) -> float:
    return float(np.sqrt(chi2.ppf(INLIER_PROBABILITY, m)))


def outlier_bound(m: int, n: int) -> float:
    """z above which one of ``n`` rows of size ``m`` is called an outlier."""
    return float(np.sqrt(chi2.isf(OUTLIER_FALSE_ALARM / max(n, 1), m)))


def weights(z: np.ndarray, m: int, kernel: str) -> np.ndarray:
    k = threshold(m)
    if kernel == "huber":
        return np.where(z <= k, 1.0, k / np.maximum(z, 1e-300))
    if kernel == "cauchy":
        return 1.0 / (1.0 + (z / k) ** 2)
    if kernel == "trim":
        return np.where(z <= np.sqrt(chi2.isf(TRIM_TAIL, m)), 1.0, 0.0)
    if kernel == "none":
        return np.ones_like(z)
    raise ValueError(f"unknown kernel {kernel!r}; expected one of {KERNELS}")
