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

from factorcal.factors import _geometry, _kernels
from factorcal.lie import NEAR_PI_ANGLE_RAD, SERIES_ANGLE_RAD, se3_log, se3_right_jacobian_inv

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


# --- the compiled kernel ------------------------------------------------------------------------

def _rows(R, t, want_jacobian, r, J, valid):  # pragma: no cover - compiled by numba
    """``measure_pose`` of every row (R (n, 3, 3), t (n, 3)): writes r (n, 6), J (n, 6, 6)
    (when ``want_jacobian``) and valid (n,), by factorcal.lie's formulas one row at a time
    (so3_log with its series and near-pi branches, Jl^-1 for u, se3_right_jacobian_inv at
    -r with Q_r in its closed form)."""
    W = np.empty((3, 3))
    WW = np.empty((3, 3))
    A = np.empty((3, 3))
    Q = np.empty((3, 3))
    AQ = np.empty((3, 3))
    u = np.empty(3)
    for i in range(R.shape[0]):
        total = t[i, 0] + t[i, 1] + t[i, 2]
        for j in range(3):
            total += R[i, j, 0] + R[i, j, 1] + R[i, j, 2]
        if not np.isfinite(total):
            valid[i] = False
            for c in range(POSE_DOF):
                r[i, c] = DEGENERATE_RESIDUAL[c]
                if want_jacobian:
                    for c2 in range(POSE_DOF):
                        J[i, c, c2] = 0.0
            continue
        valid[i] = True
        # so3_log
        v0 = R[i, 2, 1] - R[i, 1, 2]
        v1 = R[i, 0, 2] - R[i, 2, 0]
        v2 = R[i, 1, 0] - R[i, 0, 1]
        sin_th = 0.5 * np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        cos_th = 0.5 * (R[i, 0, 0] + R[i, 1, 1] + R[i, 2, 2] - 1.0)
        th = np.arctan2(sin_th, cos_th)
        th2 = th * th
        if th < SERIES_ANGLE_RAD:
            h = 0.5 + th2 / 12.0 + 7.0 * th2 * th2 / 720.0
        else:
            h = 0.5 * th / sin_th
        w0, w1, w2 = h * v0, h * v1, h * v2
        if th > np.pi - NEAR_PI_ANGLE_RAD:
            # the axis from (R + R^T)/2 - cos(th) I = (1 - cos th) n n^T, column of the
            # largest diagonal entry, signed by vee(R - R^T)
            k = 0
            best = R[i, 0, 0] - cos_th
            for j in range(1, 3):
                if R[i, j, j] - cos_th > best:
                    best = R[i, j, j] - cos_th
                    k = j
            c0 = 0.5 * (R[i, 0, k] + R[i, k, 0]) - (cos_th if k == 0 else 0.0)
            c1 = 0.5 * (R[i, 1, k] + R[i, k, 1]) - (cos_th if k == 1 else 0.0)
            c2 = 0.5 * (R[i, 2, k] + R[i, k, 2]) - (cos_th if k == 2 else 0.0)
            norm = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
            n0, n1, n2 = c0 / norm, c1 / norm, c2 / norm
            sign = -1.0 if n0 * v0 + n1 * v1 + n2 * v2 < 0.0 else 1.0
            w0, w1, w2 = sign * th * n0, sign * th * n1, sign * th * n2
        # u = Jl(omega)^-1 t = (I - W/2 + d W^2) t
        th = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if th < SERIES_ANGLE_RAD:  # factorcal.lie._jr_inv_coefficient
            d = 1.0 / 12.0 + th * th / 720.0 + (th * th) * (th * th) / 30240.0
        else:
            d = 1.0 / (th * th) - 0.5 / (th * np.tan(0.5 * th))
        W[0, 0], W[0, 1], W[0, 2] = 0.0, -w2, w1
        W[1, 0], W[1, 1], W[1, 2] = w2, 0.0, -w0
        W[2, 0], W[2, 1], W[2, 2] = -w1, w0, 0.0
        for a in range(3):
            for b in range(3):
                WW[a, b] = W[a, 0] * W[0, b] + W[a, 1] * W[1, b] + W[a, 2] * W[2, b]
        for a in range(3):
            acc = 0.0
            for b in range(3):
                acc += ((1.0 if a == b else 0.0) - 0.5 * W[a, b] + d * WW[a, b]) * t[i, b]
            u[a] = acc
        r[i, 0], r[i, 1], r[i, 2] = w0, w1, w2
        r[i, 3], r[i, 4], r[i, 5] = u[0], u[1], u[2]
        if not want_jacobian:
            continue
        # se3_right_jacobian_inv(-r): W(-omega) = -W, W(-omega)^2 = WW
        for a in range(3):
            for b in range(3):
                A[a, b] = (1.0 if a == b else 0.0) - 0.5 * W[a, b] + d * WW[a, b]
        # Q_r(-omega, -u) (factorcal.lie._q_right): W' = -W, V' = -[u]x, wu' = omega.u,
        # c' = omega x u, u' omega'^T = u omega^T, c' omega'^T = -(omega x u) omega^T
        small = th < SERIES_ANGLE_RAD
        t2 = th * th  # of |omega| (the log's th2 is atan2's), as _q_right
        th4 = t2 * t2
        if small:
            ca = 1.0 / 6.0 - t2 / 120.0 + th4 / 5040.0
            cb = -1.0 / 24.0 + t2 / 720.0 - th4 / 40320.0
            cc = 1.0 / 120.0 - t2 / 2520.0 + th4 / 120960.0
        else:
            sn, co = np.sin(th), np.cos(th)
            ca = (th - sn) / th**3
            cb = (1.0 - 0.5 * th * th - co) / th**4
            cc = (2.0 * th - 3.0 * sn + th * co) / (2.0 * th**5)
        wu = w0 * u[0] + w1 * u[1] + w2 * u[2]
        x0 = w1 * u[2] - w2 * u[1]
        x1 = w2 * u[0] - w0 * u[2]
        x2 = w0 * u[1] - w1 * u[0]
        om = (w0, w1, w2)
        cx = (x0, x1, x2)
        for a in range(3):
            for b in range(3):
                eye = 1.0 if a == b else 0.0
                uw = u[a] * om[b]
                uw_t = u[b] * om[a]
                cw = -cx[a] * om[b]
                cw_t = -cx[b] * om[a]
                Vp = 0.0  # -[u]x, entry (a, b)
                if a == 0 and b == 1:
                    Vp = u[2]
                elif a == 0 and b == 2:
                    Vp = -u[1]
                elif a == 1 and b == 0:
                    Vp = -u[2]
                elif a == 1 and b == 2:
                    Vp = u[0]
                elif a == 2 and b == 0:
                    Vp = u[1]
                elif a == 2 and b == 1:
                    Vp = -u[0]
                WWp = om[a] * om[b] - t2 * eye
                Q[a, b] = (-0.5 * Vp + ca * (uw + uw_t - 2.0 * wu * eye - wu * W[a, b])
                           + cb * (cw - cw_t - wu * W[a, b]) - 2.0 * cc * wu * WWp)
        for a in range(3):
            for b in range(3):
                AQ[a, b] = A[a, 0] * Q[0, b] + A[a, 1] * Q[1, b] + A[a, 2] * Q[2, b]
        for a in range(3):
            for b in range(3):
                J[i, a, b] = A[a, b]
                J[i, a, b + 3] = 0.0
                J[i, a + 3, b + 3] = A[a, b]
                J[i, a + 3, b] = -(AQ[a, 0] * A[0, b] + AQ[a, 1] * A[1, b] + AQ[a, 2] * A[2, b])


_rows = _kernels.compiled(_rows)


def measure_pose_compiled(R: np.ndarray, t: np.ndarray, want_jacobian: bool = True):
    """``measure_pose`` by the compiled kernel: the same r (N, 6), J_left (N, 6, 6) or None
    and valid (N,)."""
    R = np.ascontiguousarray(R, dtype=float)
    t = np.ascontiguousarray(t, dtype=float)
    n = len(R)
    r = np.empty((n, RESIDUAL_DIM))
    J = np.empty((n, RESIDUAL_DIM, RESIDUAL_DIM) if want_jacobian else (0, 6, 6))
    valid = np.empty(n, bool)
    _rows(R, t, bool(want_jacobian), r, J, valid)
    return r, (J if want_jacobian else None), valid
