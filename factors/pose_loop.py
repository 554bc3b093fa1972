"""Pose-loop factor: a chain of poses around a closed cycle of the frame graph must be the identity.

Residual
--------
For each row ``i`` the caller composes the cycle ``T_i = measured_i^-1 * predicted_i`` (for AX = YB:
``measured = T_tracker_marker_i``, ``predicted = T_tracker_base * T_base_flange_i *
T_flange_marker``) and passes its rotation ``R`` (N, 3, 3) and translation ``t`` (N, 3) in metres.
``T_i`` maps the cycle's frame onto itself, so it has no "from/to" frames of its own: it is
expressed in the frame of ``measured``'s child (the ``marker`` frame above)::

    r_i = Log(T_i) = [omega_i; u_i]          (6,)

in GTSAM's ``Pose3.Logmap`` convention: ``omega`` (rad) is the rotation vector of ``R``, ``u``
(metres) = ``J_l(omega)^-1 t`` (the true SE(3) logarithm, not the "rotation vector + raw
translation" pseudo-log).

Jacobian
--------
``J_pose = d Log(T Exp(xi)) / d xi`` at ``xi = 0``, right perturbation, ``xi = [omega; v]``: the
inverse of SE(3)'s right Jacobian at ``r``, which is what ``gtsam.Pose3.Logmap(pose, H)`` returns::

    J_pose = [[Jr_inv(w),               0        ],
              [-Jr_inv(w) Q_r Jr_inv(w), Jr_inv(w)]]

with ``Jr_inv(w) = I + W/2 + (1/th^2 - (1 + cos th) / (2 th sin th)) W^2`` (``W = [w]x``, ``th =
|w|``) and ``Q_r`` Barfoot & Furgale (2014, eq. 102) with the odd terms' sign flipped for the right
Jacobian. The chain rule to the graph variables (``predicted`` = a product of poses) is the
caller's: compose with GTSAM's ``compose``/``between`` Jacobians.

Numerics and degenerate cases
-----------------------------
- Near ``th = 0`` every coefficient switches to its Taylor series (``SERIES_ANGLE_RAD``), so
  ``th = 1e-9`` and ``th = 0`` are exact to rounding (``r = [w; t]``, ``J = I`` at the identity).
- Near ``th = pi`` the rotation axis is read from the symmetric part of ``R``
  (``NEAR_PI_ANGLE_RAD``), the sign from the antisymmetric part. At exactly ``th = pi`` the log is
  two-valued; the branch whose largest-magnitude axis component is positive is returned (GTSAM's
  choice). The Jacobian is finite on all of ``[0, pi]`` (``(1 + cos th)/sin th = cot(th/2) -> 0``).
  Measured: gtsam 4.3's own ``Pose3.Logmap`` (u and H) deviates from the exact log by up to ~8e-8
  within 1e-3 rad of pi (it switches to an approximation there); this module stays exact to ~1e-15
  (tested by the round trip Log(Exp(xi)) = xi and finite differences).
- A row with any non-finite input is ``valid = False``: residual ``DEGENERATE_RESIDUAL`` (zeros,
  the row is inert), all Jacobians zero. There is no geometric degeneracy.
- ``R`` is assumed orthonormal (the loader checks it, DESIGN §2); no re-orthonormalisation here.

The vectorised SO(3)/SE(3) maps used here (``se3_log``, ``se3_right_jacobian_inv``, ...) live in
``factorcal.lie``, shared with the rest of the project.
"""

from __future__ import annotations

import numpy as np

from factorcal.factors import _geometry
from factorcal.lie import se3_log, se3_right_jacobian_inv

KIND = "loop"
POSE_DOF = 6
RESIDUAL_DIM = POSE_DOF
# Residual of a degenerate (non-finite) row: zeros, so the row adds no cost and no gradient.
DEGENERATE_RESIDUAL = np.zeros(POSE_DOF)
_I3 = np.eye(3)


def residual(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Log of a closed pose cycle, with its Jacobian.

    Parameters
    ----------
    R : (N, 3, 3) rotation of the cycle ``T = measured^-1 * predicted`` (see module docstring).
    t : (N, 3) its translation, metres.

    Returns
    -------
    r : (N, 6) ``Log(T)`` = [rotation vector (rad); SE(3) translation part u (m)], GTSAM order.
    J_pose : (N, 6, 6) ``d Log(T Exp(xi)) / d xi`` (right perturbation, xi = [omega; v]).
    valid : (N,) bool; False for rows with non-finite input (r = ``DEGENERATE_RESIDUAL``, J = 0).
    """
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise ValueError(f"pose_loop.residual: want R (N,3,3), t (N,3); got {R.shape}, {t.shape}")
    valid = _geometry.finite_rows(R, t)
    # Evaluate invalid rows at the identity so no NaN/inf reaches the maths, then overwrite.
    R_safe = np.where(valid[:, None, None], R, _I3)
    t_safe = np.where(valid[:, None], t, 0.0)

    r = se3_log(R_safe, t_safe)
    J_pose = se3_right_jacobian_inv(r)
    r = np.where(valid[:, None], r, DEGENERATE_RESIDUAL)
    J_pose = np.where(valid[:, None, None], J_pose, 0.0)
    return r, J_pose, valid


def noise_terms(obs=None) -> list:
    """A loop has no measurement noise of its own: all of it comes from its streams."""
    return [("none", 0.0, None)] * RESIDUAL_DIM


def measure_pose(R: np.ndarray, t: np.ndarray, want_jacobian: bool = True):
    """``Log(T)`` of closed cycles T (R (N, 3, 3), t (N, 3)) and its Jacobian w.r.t. the LEFT
    perturbation ``Exp(eps) T`` (the frame the engine carries every chain in)::

        d Log(Exp(eps) T) / d eps = Jl(r)^-1 = Jr(-r)^-1          (N, 6, 6)

    (``T Exp(xi) = Exp(Ad(T) xi) T`` and ``Jr(r)^-1 Ad(T)^-1 = Jl(r)^-1``.) Returns r (N, 6),
    J_left or None, valid (N,)."""
    valid = _geometry.finite_rows(R, t)
    if not valid.all():
        R = np.where(valid[:, None, None], R, _I3)
        t = np.where(valid[:, None], t, 0.0)
    r = se3_log(R, t)
    r[~valid] = DEGENERATE_RESIDUAL
    if not want_jacobian:
        return r, None, valid
    J = se3_right_jacobian_inv(-r)
    J[~valid] = 0.0
    return r, J, valid
