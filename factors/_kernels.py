"""Compiled row kernels (numba) for the factors' largest groups.

A factor module may give, beside its numpy formula (the reference), a plain-Python loop over
rows that computes the same residual and left Jacobian in one pass; ``compiled`` turns it into a
numba kernel on first use. The engine calls a kernel only for a group of at least
``MIN_RESIDUALS`` residuals (``use_for``): below that the numpy formula costs less than the
kernel's call.

Measured (2-core VM, numba 0.68): importing numba costs about 0.26 s and the first cached
kernel of a process about 0.35 s more (numba's code generator starts), a further kernel about
3 ms. Compiling one the first time ever takes 0.9-1.5 s (all of a 3,000-frame solve's: about
3-4 s, ``factorcal bench``'s cold table); the machine code is then cached in
``__pycache__`` beside the factor's source (numba's ``cache=True``; numba falls back to the
user's cache folder where that one is read-only), so a user's second process loads it instead.
In the 3,000-frame solve of ``factorcal bench`` (54,000 wire and 18,180 loop residuals) they
save 0.1-0.25 s a solve, against the 0.5-0.7 s of that first load.

So a process takes them where they pay (``for_problem``, decided once per problem): from its
second problem with a large group on (a robot loop re-solving after each pose, ``validate
--blocks``, the bench), or at once for a problem of ``LOAD_AT_RESIDUALS`` residuals, whose one
solve repays the load. A one-off ``factorcal calibrate`` of 3,000 frames stays on numpy (in the
whole job the kernels had cost 0.47 s more than they saved). ``FACTORCAL_KERNELS=1`` (or yes, on,
true) takes them for every large group from the first problem on, ``FACTORCAL_KERNELS=0`` (or
no, off, false; or a missing numba) never; unset or any other value: the rule above.
"""

from __future__ import annotations

import os

import numpy as np

#: groups with fewer residuals stay on numpy (see the module docstring)
MIN_RESIDUALS = 10_000
#: a problem with this many residuals takes the kernels from its first solve on: one solve
#: saves more than numba's first load costs (see the module docstring)
LOAD_AT_RESIDUALS = 200_000

_STATE: dict = {}
_OFF = ("0", "no", "off", "false")
_ON = ("1", "yes", "on", "true")


def _mode() -> str:
    """FACTORCAL_KERNELS as 'off', 'on' or 'auto' (unset or anything else)."""
    v = os.environ.get("FACTORCAL_KERNELS", "").strip().lower()
    return "off" if v in _OFF else "on" if v in _ON else "auto"


def enabled() -> bool:
    """Kernels may be used: ``FACTORCAL_KERNELS`` is not 0 and numba imports (once a process)."""
    if _mode() == "off":
        return False
    if "numba" not in _STATE:
        try:
            import numba
        except Exception:  # noqa: BLE001 - any failure to import means: no kernels
            numba = None
        _STATE["numba"] = numba
    return _STATE["numba"] is not None


def use_for(residuals: int) -> bool:
    """Whether a group of ``residuals`` residuals takes its factor's kernel (in a problem that
    takes kernels at all: ``for_problem``)."""
    return residuals >= MIN_RESIDUALS and enabled()


def for_problem(largest_group: int, residuals: int) -> bool:
    """Whether a new problem (its largest group and all its residuals) takes the kernels; see
    the module docstring. Counts the problems with a large group this process has seen."""
    if largest_group < MIN_RESIDUALS:
        return False
    seen = _STATE.get("large_problems", 0)
    _STATE["large_problems"] = seen + 1
    mode = _mode()
    if mode == "off":
        return False
    if mode == "auto" and not (seen or residuals >= LOAD_AT_RESIDUALS
                               or _STATE.get("numba") is not None):
        return False  # a first large problem: numpy, numba not imported
    return enabled()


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


def measure_chain(rows, R, t, time_of_row, n: int, inputs: tuple, residual_dim: int,
                  param: str, param_dim: int, want_jacobian: bool):
    """A factor's ``measure_chain`` by its compiled ``rows``: the chain R (nu, 3, 3), t (nu, 3)
    with ``time_of_row`` (n,) (or one pose R (3, 3), t (3,) for every one of the n rows) made
    C-contiguous float / intp, then ``rows(R, t, time_of_row, *inputs, want_jacobian, r,
    J_left, J_param, valid)`` into new arrays. Returns r (n, residual_dim), J_left
    (n, residual_dim, 6) or None, ``{param: (n, residual_dim, param_dim)}`` (empty without
    Jacobians), valid (n,). J_left is the left perturbation of the chain, as
    ``_geometry.left_jacobian`` gives it."""
    if np.ndim(R) == 2:
        R, t, time_of_row = np.asarray(R)[None], np.asarray(t)[None], np.zeros(n, np.intp)
    chain = (np.ascontiguousarray(R, dtype=float), np.ascontiguousarray(t, dtype=float),
             np.ascontiguousarray(time_of_row, dtype=np.intp))
    r = np.empty((n, residual_dim))
    valid = np.empty(n, bool)
    m = n if want_jacobian else 0
    J_left = np.empty((m, residual_dim, 6))
    J_param = np.empty((m, residual_dim, param_dim))
    rows(*chain, *inputs, bool(want_jacobian), r, J_left, J_param, valid)
    if not want_jacobian:
        return r, None, {}, valid
    return r, J_left, {param: J_param}, valid
