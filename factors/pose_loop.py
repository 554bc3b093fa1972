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

Vectorised helpers exported for the rest of the project (all accept any leading shape ``...``):
``so3_exp``, ``so3_log``, ``so3_right_jacobian_inv``, ``se3_exp``, ``se3_log``,
``se3_right_jacobian_inv``.
"""

from __future__ import annotations

import numpy as np

from factorcal.lie import skew

POSE_DOF = 6
# Below this angle the trigonometric coefficients are replaced by their Taylor series: at 1e-2 rad
# the first omitted series term is < 1e-16 relative, and the closed forms still lose nothing that
# matters (their cancellation error is O(eps / th^4) on coefficients multiplying O(th^4) terms).
SERIES_ANGLE_RAD = 1e-2
# Above pi minus this angle, so3_log reads the axis from the symmetric part of R: sin(th) -> 0
# makes the antisymmetric part lose relative precision as eps / sin(th) (1e-13 at pi - 2e-3),
# while the symmetric part stays exact as long as 1 - cos(th) is O(1) (it is >= 1.99 here).
NEAR_PI_ANGLE_RAD = 0.1
# Residual of a degenerate (non-finite) row: zeros, so the row adds no cost and no gradient.
DEGENERATE_RESIDUAL = np.zeros(POSE_DOF)

_I3 = np.eye(3)


def _vee_antisym(R: np.ndarray) -> np.ndarray:
    """vee(R - R^T) (..., 3) = 2 sin(th) * axis for a rotation matrix."""
    return np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rotation matrices Exp(omega) (..., 3, 3) of rotation vectors omega (..., 3) in rad.

    Rodrigues' formula ``I + sin(th)/th W + (1 - cos th)/th^2 W^2``; series below
    ``SERIES_ANGLE_RAD`` (exact at omega = 0). Same as ``gtsam.Rot3.Expmap``.
    """
    omega = np.asarray(omega, dtype=float)
    th2 = np.sum(omega * omega, axis=-1)
    th = np.sqrt(th2)
    small = th < SERIES_ANGLE_RAD
    th_safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, np.sin(th_safe) / th_safe)
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0,
                 (1.0 - np.cos(th_safe)) / (th_safe * th_safe))
    W = skew(omega)
    return _I3 + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors omega (..., 3), |omega| in [0, pi], of rotation matrices R (..., 3, 3).

    ``th = atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)`` (accurate at every angle, unlike acos);
    ``omega = th / (2 sin th) vee(R - R^T)`` away from pi (series near 0). Within
    ``NEAR_PI_ANGLE_RAD`` of pi the axis comes from the column of ``(R + R^T)/2 - cos(th) I =
    (1 - cos th) n n^T`` with the largest diagonal, signed by ``vee(R - R^T)``; at exactly pi the
    branch with that component positive is returned (as GTSAM does). Same as ``gtsam.Rot3.Logmap``.
    """
    R = np.asarray(R, dtype=float)
    vee = _vee_antisym(R)
    sin_th = 0.5 * np.linalg.norm(vee, axis=-1)
    cos_th = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    th = np.arctan2(sin_th, cos_th)

    # Regular branch: th / (2 sin th) has no cancellation; only 0/0 at th = 0 needs the series.
    small = th < SERIES_ANGLE_RAD
    sin_safe = np.where(small, 1.0, sin_th)
    th2 = th * th
    half_th_over_sin = np.where(small, 0.5 + th2 / 12.0 + 7.0 * th2 * th2 / 720.0,
                                0.5 * th / sin_safe)
    omega = half_th_over_sin[..., None] * vee

    near_pi = th > np.pi - NEAR_PI_ANGLE_RAD
    if np.any(near_pi):
        # (R + R^T)/2 - cos(th) I = (1 - cos th) n n^T; its largest diagonal entry is >= 2/3 here.
        B = 0.5 * (R + np.swapaxes(R, -1, -2)) - cos_th[..., None, None] * _I3
        k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        col = np.take_along_axis(B, k[..., None, None], axis=-1)[..., 0]  # (..., 3) column k
        col_norm = np.linalg.norm(col, axis=-1, keepdims=True)  # > 0 wherever near_pi
        n = col / np.where(near_pi[..., None], col_norm, 1.0)  # n up to sign, n_k > 0
        sign = np.where(np.sum(n * vee, axis=-1) < 0.0, -1.0, 1.0)
        omega_pi = (sign * th)[..., None] * n
        omega = np.where(near_pi[..., None], omega_pi, omega)
    return omega


def _jr_inv_coefficient(th: np.ndarray) -> np.ndarray:
    """d(th) = 1/th^2 - (1 + cos th) / (2 th sin th) = 1/th^2 - cot(th/2) / (2 th)."""
    small = th < SERIES_ANGLE_RAD
    th_safe = np.where(small, 1.0, th)
    th2 = th * th
    # cot(th/2) via 1/tan: finite (-> 0) at th = pi, where (1 + cos)/sin would be 0/0.
    closed = 1.0 / (th_safe * th_safe) - 0.5 / (th_safe * np.tan(0.5 * th_safe))
    return np.where(small, 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0, closed)


def so3_right_jacobian_inv(omega: np.ndarray) -> np.ndarray:
    """Jr(omega)^-1 (..., 3, 3) = d Log(Exp(omega) Exp(d)) / dd at d = 0; gtsam's LogmapDerivative.

    ``I + W/2 + d(th) W^2``; finite for th in [0, pi] (diverges only at th -> 2 pi).
    """
    omega = np.asarray(omega, dtype=float)
    th = np.linalg.norm(omega, axis=-1)
    W = skew(omega)
    return _I3 + 0.5 * W + _jr_inv_coefficient(th)[..., None, None] * (W @ W)


def _so3_left_jacobian_inv(omega: np.ndarray) -> np.ndarray:
    """Jl(omega)^-1 = Jr(-omega)^-1 = I - W/2 + d(th) W^2; maps an SE(3) translation to u."""
    th = np.linalg.norm(omega, axis=-1)
    W = skew(omega)
    return _I3 - 0.5 * W + _jr_inv_coefficient(th)[..., None, None] * (W @ W)


def se3_exp(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SE(3) exponential of xi = [omega; v] (..., 6) -> (R (..., 3, 3), t (..., 3)).

    ``R = Exp(omega)``, ``t = Jl(omega) v`` with ``Jl = I + (1 - cos th)/th^2 W + (th - sin th)/th^3
    W^2``; same as ``gtsam.Pose3.Expmap``. Series below ``SERIES_ANGLE_RAD``.
    """
    xi = np.asarray(xi, dtype=float)
    omega, v = xi[..., :3], xi[..., 3:]
    th2 = np.sum(omega * omega, axis=-1)
    th = np.sqrt(th2)
    small = th < SERIES_ANGLE_RAD
    th_safe = np.where(small, 1.0, th)
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0,
                 (1.0 - np.cos(th_safe)) / th_safe**2)
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0,
                 (th_safe - np.sin(th_safe)) / th_safe**3)
    W = skew(omega)
    Jl = _I3 + b[..., None, None] * W + c[..., None, None] * (W @ W)
    return so3_exp(omega), np.einsum("...ij,...j->...i", Jl, v)


def se3_log(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """SE(3) logarithm [omega; u] (..., 6) of poses (R (..., 3, 3), t (..., 3)); gtsam Pose3.Logmap.

    ``omega = so3_log(R)`` (rad), ``u = Jl(omega)^-1 t`` (metres). See ``so3_log`` for pi.
    """
    omega = so3_log(R)
    u = np.einsum("...ij,...j->...i", _so3_left_jacobian_inv(omega), np.asarray(t, dtype=float))
    return np.concatenate([omega, u], axis=-1)


def _q_right(omega: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Off-diagonal block Q_r(omega, u) (..., 3, 3) of SE(3)'s right Jacobian in [rot; trans] order.

    Barfoot & Furgale 2014 eq. (102) is the LEFT Jacobian's Q; the right one is Q(-xi), which flips
    the sign of the terms of odd total degree in (W, V):
    ``Q_r = -V/2 + a (WV + VW - WVW) + b (WWV + VWW - 3 WVW) + c (WVWW + WWVW)``.
    """
    th = np.linalg.norm(omega, axis=-1)
    small = th < SERIES_ANGLE_RAD
    p = np.where(small, 1.0, th)  # closed forms are evaluated only where th is not small
    s, co = np.sin(p), np.cos(p)
    th2 = th * th
    th4 = th2 * th2
    a = np.where(small, 1.0 / 6.0 - th2 / 120.0 + th4 / 5040.0, (p - s) / p**3)
    b = np.where(small, -1.0 / 24.0 + th2 / 720.0 - th4 / 40320.0,
                 (1.0 - 0.5 * p * p - co) / p**4)
    c = np.where(small, 1.0 / 120.0 - th2 / 2520.0 + th4 / 120960.0,
                 (2.0 * p - 3.0 * s + p * co) / (2.0 * p**5))
    W = skew(omega)
    V = skew(u)
    WV, VW = W @ V, V @ W
    WVW = WV @ W
    WW = W @ W
    a, b, c = a[..., None, None], b[..., None, None], c[..., None, None]
    return (-0.5 * V + a * (WV + VW - WVW) + b * (WW @ V + VW @ W - 3.0 * WVW)
            + c * (WVW @ W + W @ WVW))


def se3_right_jacobian_inv(xi: np.ndarray) -> np.ndarray:
    """Jr(xi)^-1 (..., 6, 6) of SE(3) at xi = [omega; u] (a Log); gtsam Pose3.LogmapDerivative.

    ``d Log(T Exp(d)) / d d`` at d = 0 with ``xi = Log(T)``:
    ``[[Jr_inv, 0], [-Jr_inv Q_r Jr_inv, Jr_inv]]``.
    """
    xi = np.asarray(xi, dtype=float)
    omega, u = xi[..., :3], xi[..., 3:]
    jr_inv = so3_right_jacobian_inv(omega)
    J = np.zeros(xi.shape[:-1] + (POSE_DOF, POSE_DOF))
    J[..., :3, :3] = jr_inv
    J[..., 3:, 3:] = jr_inv
    J[..., 3:, :3] = -jr_inv @ _q_right(omega, u) @ jr_inv
    return J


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
    valid = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
    # Evaluate invalid rows at the identity so no NaN/inf reaches the maths, then overwrite.
    R_safe = np.where(valid[:, None, None], R, _I3)
    t_safe = np.where(valid[:, None], t, 0.0)

    r = se3_log(R_safe, t_safe)
    J_pose = se3_right_jacobian_inv(r)
    r = np.where(valid[:, None], r, DEGENERATE_RESIDUAL)
    J_pose = np.where(valid[:, None, None], J_pose, 0.0)
    return r, J_pose, valid
