"""Geometry shared by the point factors: target points seen in the sensor frame.

Every point factor (US point, US wire, US sphere, camera corner, point pair) measures a function
``h(q, params)`` of points ``q = T p`` in the sensor frame, where ``T = T_sensor_target`` is the
chain the engine composes and ``p`` are points known (or estimated) in the target frame. A factor
therefore only gives ``dh/dq`` per point; the pose Jacobian follows here, once for all of them.

Perturbations (GTSAM order ``[omega; v]``):

- left, in the sensor frame: ``Exp(eps) T``, so ``dq = omega x q + v`` and
  ``dh/deps = sum_points [q x g_j, g_j]`` for each row ``g_j`` of ``dh/dq``; this needs only the
  points already computed, not the rotation;
- right, in the target frame (GTSAM's convention for a Pose3 variable): ``T Exp(xi) = Exp(Ad(T)
  xi) T``, so ``dh/dxi = dh/deps Ad(T)``.
"""

from __future__ import annotations

import numpy as np

from factorcal.lie import adjoint

#: A pixel spacing (m/px) below this is not a scanner (real ones are ~1e-5 to 1e-3) and 1/s would
#: blow up: the ultrasound factors' rows are then invalid.
MIN_SPACING_M_PER_PX = 1e-12


def transform(R: np.ndarray, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``q = R p + t`` for points p (N, 3); R (3, 3) or (N, 3, 3), t (3,) or (N, 3)."""
    if R.ndim == 2:
        return p @ R.T + t
    return np.einsum("nij,nj->ni", R, p) + t


def cross_rows(q: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``q x g_j`` for q (N, 3) and every row g_j of G (N, m, 3) -> (N, m, 3)."""
    out = np.empty_like(G)
    q0, q1, q2 = (q[:, None, k] for k in range(3))
    out[..., 0] = q1 * G[..., 2] - q2 * G[..., 1]
    out[..., 1] = q2 * G[..., 0] - q0 * G[..., 2]
    out[..., 2] = q0 * G[..., 1] - q1 * G[..., 0]
    return out


def left_jacobian(points: dict, J_q: dict) -> np.ndarray:
    """``dh/deps`` (N, m, 6) of the left perturbation from ``dh/dq`` (N, m, 3) of every point."""
    J = None
    for name, G in J_q.items():
        part = np.concatenate([cross_rows(points[name], G), G], axis=2)
        J = part if J is None else J + part
    return J


def right_from_left(J_left: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``dh/dxi`` of the right perturbation ``T Exp(xi)``: ``J_left Ad(T)`` per row."""
    return J_left @ adjoint(R, t)


def finite_rows(*arrays) -> np.ndarray:
    """Rows (first axis) where every array is finite (and their sum does not overflow: entries
    near 1e308 count as not finite). One matrix-vector product per array, which carries any
    inf or NaN into the row's sum: ``isfinite(...).all(axis=1)`` over 2 or 3 columns costs
    about 10x as much."""
    total = None
    with np.errstate(invalid="ignore", over="ignore"):
        for a in arrays:
            a = np.asarray(a, dtype=float).reshape(len(a), -1)
            s = a @ np.ones(a.shape[1])
            total = s if total is None else total + s
    return np.isfinite(total)


def points_in_sensor(R, t, points: dict):
    """Target points ``{name: (N, 3)}`` moved into the sensor frame by the poses (R (N, 3, 3),
    t (N, 3)) of the reference residuals: NaN on the rows whose pose is not finite, where R and
    t are replaced by the identity so that no NaN spreads into their Jacobians. Returns
    (R, t, {name: (N, 3)})."""
    ok = finite_rows(R, t)
    R = np.where(ok[:, None, None], R, np.eye(3))
    t = np.where(ok[:, None], t, 0.0)
    return R, t, {k: np.where(ok[:, None], transform(R, t, p), np.nan) for k, p in points.items()}


def usable_spacing(spacing) -> tuple[bool, float, float]:
    """(ok, s_u, s_v) of a pixel spacing (2,) m/px: ok when both are finite and at least
    MIN_SPACING_M_PER_PX; otherwise (False, 1, 1), stand-ins that keep the arithmetic
    warning-free while every row is marked invalid."""
    spacing = np.asarray(spacing, dtype=float)
    ok = bool(np.all(np.isfinite(spacing)) and np.all(spacing >= MIN_SPACING_M_PER_PX))
    s_u, s_v = spacing if ok else (1.0, 1.0)
    return ok, s_u, s_v
