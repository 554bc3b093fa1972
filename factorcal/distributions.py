"""The chi-square distribution from ``scipy.special``'s incomplete gamma functions.

``scipy.stats`` takes 0.5-1.2 s to import on this project's 2-core machines (two thirds of
``factorcal calibrate``'s start) and the solve needs only chi^2 tail areas and quantiles: with
``a = k / 2``, ``cdf(x) = P(a, x / 2)``, ``sf(x) = Q(a, x / 2)``, ``ppf(q) = 2 P^-1(a, q)`` and
``isf(q) = 2 Q^-1(a, q)`` (P, Q the regularised lower and upper incomplete gamma functions),
which is how ``scipy.stats.chi2`` evaluates them too (tests/test_robust.py compares them)."""

from __future__ import annotations

import numpy as np
from scipy import special


class _Chi2:
    """``chi2.sf(x, k)``, ``.cdf``, ``.ppf(q, k)``, ``.isf``: as ``scipy.stats.chi2``'s."""

    @staticmethod
    def cdf(x, df):
        return special.gammainc(0.5 * df, 0.5 * x)

    @staticmethod
    def sf(x, df):
        return special.gammaincc(0.5 * df, 0.5 * x)

    @staticmethod
    def ppf(q, df):
        return 2.0 * special.gammaincinv(0.5 * df, q)

    @staticmethod
    def isf(q, df):
        return 2.0 * special.gammainccinv(0.5 * df, q)


chi2 = _Chi2()


def mean_chi2_band(dof: float, count: float, probability: float) -> tuple[float, float]:
    """Two-sided band holding ``probability`` of the mean of ``count`` independent chi^2
    variables of ``dof`` degrees of freedom each (their sum is chi^2 of dof * count): a mean
    NEES over runs, a chi^2 / dof (dof = 1, count = the degrees of freedom)."""
    tail = (1 - probability) / 2
    k = dof * count
    return chi2.ppf(tail, k) / count, chi2.ppf(1 - tail, k) / count


def normal_pdf(x):
    """The standard normal density exp(-x^2 / 2) / sqrt(2 pi)."""
    return np.exp(-0.5 * np.square(x)) / np.sqrt(2.0 * np.pi)
