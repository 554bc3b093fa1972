"""Point-pair factor: two kinematic chains that must end at the same 3-D point.

Residual
--------
For each row ``i``::

    r_i = R_i p_b_i + t_i - p_a_i         (3,), metres, expressed in frame a

- ``R, t``: the pose ``T_a_b`` (rotation (N, 3, 3), translation (N, 3), metres), the chain that
  carries frame b's point into frame a (for instance ``T_base1_base2 * T_base2_flange2_i``).
- ``p_b`` (N, 3): the point in frame b, metres (e.g. robot 2's pointer tip in its flange frame).
- ``p_a`` (N, 3): the same physical point reached through the other chain, in frame a, metres
  (e.g. robot 1's pointer tip in base1; a probe tip seen by the tracker and mapped to the base).

Uses: point-to-point registration (seed 002's T_RC), two robots' pointer tips touching (seed 003's
validation), a probe tip seen by the tracker and by the robot. Noise: a 3-D sigma in metres in
frame a (isotropic unless the caller whitens with a full covariance).

Jacobians (right perturbation ``T -> T Exp(xi)``, ``xi = [omega; v]``)::

    J_pose = [-R [p_b]x, R]   (N, 3, 6)
    J_pb   = R                (N, 3, 3)
    J_pa   = -I               (N, 3, 3)

Degenerate cases
----------------
No geometric degeneracy (the residual is affine in both points). A row with any non-finite input is
``valid = False``: residual ``DEGENERATE_RESIDUAL`` (zeros, the row is inert) and all-zero
Jacobians; no NaN, no exception.
"""

from __future__ import annotations

import numpy as np

from factorcal.lie import skew

RESIDUAL_DIM = 3
# Residual of a degenerate (non-finite) row: zeros, so it adds no cost and no gradient.
DEGENERATE_RESIDUAL = np.zeros(RESIDUAL_DIM)


def residual(R: np.ndarray, t: np.ndarray, p_b: np.ndarray, p_a: np.ndarray):
    """Point-pair residual ``T_a_b p_b - p_a``, see the module docstring.

    Parameters
    ----------
    R : (N, 3, 3) rotation of ``T_a_b``.
    t : (N, 3) translation of ``T_a_b``, metres.
    p_b : (N, 3) point in frame b, metres.
    p_a : (N, 3) point in frame a, metres.

    Returns
    -------
    r : (N, 3) m; J_pose : (N, 3, 6); J_pb : (N, 3, 3); J_pa : (N, 3, 3); valid : (N,) bool.
    """
    R, t, p_b, p_a = (np.asarray(x, dtype=float) for x in (R, t, p_b, p_a))
    n = p_a.shape[0] if p_a.ndim == 2 else -1
    if R.shape != (n, 3, 3) or t.shape != (n, 3) or p_b.shape != (n, 3) or p_a.shape != (n, 3):
        raise ValueError("point_pair.residual: want R (N,3,3), t (N,3), p_b (N,3), p_a (N,3); "
                         f"got {R.shape}, {t.shape}, {p_b.shape}, {p_a.shape}")
    valid = (np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
             & np.isfinite(p_b).all(axis=1) & np.isfinite(p_a).all(axis=1))
    R = np.where(valid[:, None, None], R, np.eye(3))
    t = np.where(valid[:, None], t, 0.0)
    p_b = np.where(valid[:, None], p_b, 0.0)
    p_a = np.where(valid[:, None], p_a, 0.0)

    r = np.einsum("nij,nj->ni", R, p_b) + t - p_a
    J_pose = np.concatenate([-R @ skew(p_b), R], axis=2)
    J_pb = R.copy()
    J_pa = np.broadcast_to(-np.eye(3), (n, 3, 3)).copy()

    r = np.where(valid[:, None], r, DEGENERATE_RESIDUAL)
    J_pose = np.where(valid[:, None, None], J_pose, 0.0)
    J_pb = np.where(valid[:, None, None], J_pb, 0.0)
    J_pa = np.where(valid[:, None, None], J_pa, 0.0)
    return r, J_pose, J_pb, J_pa, valid
