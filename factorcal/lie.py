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


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotations nearest (Frobenius norm) to 3x3 matrices M (..., 3, 3): their polar
    factors by SVD, the last singular direction flipped where needed for det +1."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def adjoint(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Adjoint maps Ad(T) (..., 6, 6) in GTSAM order: [[R, 0], [[t]x R, R]].

    ``T * Exp(xi) = Exp(Ad(T) xi) * T``; so for a chain ``A * X * B`` a right perturbation xi of X
    is the right perturbation ``Ad(B^-1) xi`` of the whole chain.
    """
    R = np.asarray(R, dtype=float)
    A = np.zeros(R.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = skew(t) @ R
    return A


def compose(R1, t1, R2, t2):
    """T1 * T2 for stacks of poses (broadcasting)."""
    return R1 @ R2, np.einsum("...ij,...j->...i", R1, t2) + t1


def inverse(R, t):
    """T^-1 for stacks of poses."""
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -np.einsum("...ij,...j->...i", Rt, t)


def to_matrix(R, t) -> np.ndarray:
    """4x4 homogeneous matrix of one pose."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return M


POSE_DOF = 6
# Below this angle the trigonometric coefficients are replaced by their Taylor series: at 1e-2 rad
# the first omitted series term is < 1e-16 relative, and the closed forms still lose nothing that
# matters (their cancellation error is O(eps / th^4) on coefficients multiplying O(th^4) terms).
SERIES_ANGLE_RAD = 1e-2
# Above pi minus this angle, so3_log reads the axis from the symmetric part of R: sin(th) -> 0
# makes the antisymmetric part lose relative precision as eps / sin(th) (1e-13 at pi - 2e-3),
# while the symmetric part stays exact as long as 1 - cos(th) is O(1) (it is >= 1.99 here).
NEAR_PI_ANGLE_RAD = 0.1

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
    # the products of W = [omega]x and V = [u]x in closed form (no 3x3 matmul, 8 of them per
    # row before): W V = u omega^T - (omega.u) I, W V W = -(omega.u) W, W W = omega omega^T
    # - th^2 I, and so W W V + V W W - 3 W V W = c omega^T - omega c^T + (omega.u) W, W V W W +
    # W W V W = -2 (omega.u) W W, with c = omega x u
    W = skew(omega)
    wu = np.sum(omega * u, axis=-1)[..., None, None]
    c_ = np.cross(omega, u)
    uw = u[..., :, None] * omega[..., None, :]  # u omega^T
    cw = c_[..., :, None] * omega[..., None, :]  # (omega x u) omega^T
    WW = omega[..., :, None] * omega[..., None, :] - th2[..., None, None] * _I3
    a, b, c = a[..., None, None], b[..., None, None], c[..., None, None]
    return (-0.5 * skew(u) + a * (uw + np.swapaxes(uw, -1, -2) - 2.0 * wu * _I3 + wu * W)
            + b * (cw - np.swapaxes(cw, -1, -2) + wu * W) - 2.0 * c * wu * WW)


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
