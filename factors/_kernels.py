"""Compiled row kernels (numba) for the factors' largest groups.

A factor module may give, beside its numpy formula (the reference), a plain-Python loop over
rows that computes the same residual and left Jacobian in one pass; ``compiled`` turns it into a
numba kernel on first use. The engine calls a kernel only for a group of at least
``MIN_RESIDUALS`` residuals (``use_for``): below that the numpy formula costs less than the
kernel's first use in a process.

Measured (2-core VM, numba 0.68): importing numba costs about 0.26 s and the first cached
kernel of a process about 0.35 s more (numba's code generator starts), a further kernel about
3 ms. Compiling one the first time ever takes 0.9-1.5 s; the machine code is then cached in
``__pycache__`` beside the factor's source (numba's ``cache=True``; numba falls back to the
user's cache folder where that one is read-only), so a user's second process loads it instead.
In the 3,000-frame solve of ``factorcal bench`` (54,000 wire and 18,180 loop residuals) they
save about 0.1 s a solve (0.74 -> 0.64 s), so they pay from the fourth large solve of a process
(a robot loop re-solving after each pose, ``validate --blocks``); a one-off ``factorcal
calibrate`` of 3,000 frames pays about 0.2 s more than it saves.

``FACTORCAL_KERNELS=0`` (or a missing numba) leaves every group to the numpy formula.
"""

from __future__ import annotations

import os

#: groups with fewer residuals stay on numpy (see the module docstring)
MIN_RESIDUALS = 10_000

_STATE: dict = {}


def enabled() -> bool:
    """Kernels may be used: ``FACTORCAL_KERNELS`` is not 0 and numba imports (once a process)."""
    if os.environ.get("FACTORCAL_KERNELS", "").strip() in ("0", "no", "off", "false"):
        return False
    if "numba" not in _STATE:
        try:
            import numba
        except Exception:  # noqa: BLE001 - any failure to import means: no kernels
            numba = None
        _STATE["numba"] = numba
    return _STATE["numba"] is not None


def use_for(residuals: int) -> bool:
    """Whether a group of ``residuals`` residuals takes its factor's kernel."""
    return residuals >= MIN_RESIDUALS and enabled()


class compiled:
    """``compiled(loop)``: the loop as a numba kernel (``nogil``, IEEE arithmetic, cached on
    disk), compiled at its first call; ``.py`` is the plain-Python loop itself (for tests on a
    few rows)."""

    def __init__(self, loop):
        self.py = loop
        self._kernel = None

    def __call__(self, *args):
        if self._kernel is None:
            if not enabled():
                raise RuntimeError("factorcal kernels are off (FACTORCAL_KERNELS=0 or no numba)")
            self._kernel = _STATE["numba"].njit(cache=True, nogil=True)(self.py)
        return self._kernel(*args)

