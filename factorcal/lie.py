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


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (..., 3) -> rotation matrices (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def pose_exp(xi: np.ndarray):
    """Exp of SE(3) tangent vectors xi = [omega; v] (..., 6), as GTSAM's Pose3.Expmap.

    Returns (R, t) with t = J_l(omega) v.
    """
    xi = np.asarray(xi, dtype=float)
    w, v = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    c = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    J_left = np.eye(3) + b * K + c * (K @ K)
    return so3_exp(w), np.einsum("...ij,...j->...i", J_left, v)


def to_matrix(R, t) -> np.ndarray:
    """4x4 homogeneous matrix of one pose."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return M
