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

Jacobians: w.r.t. the point ``q = T p_b`` in frame a, ``J_q = I``; from it (``factors._geometry``)
the pose Jacobian (right perturbation ``T -> T Exp(xi)``, ``xi = [omega; v]``)::

    J_pose = [q x I, I] Ad(T) = [-R [p_b]x, R]   (N, 3, 6)
    J_pb   = R                                   (N, 3, 3)
    J_pa   = -I                                  (N, 3, 3)

Degenerate cases
----------------
No geometric degeneracy (the residual is affine in both points). A row with any non-finite input is
``valid = False``: residual ``DEGENERATE_RESIDUAL`` (zeros, the row is inert) and all-zero
Jacobians; no NaN, no exception.
"""

from __future__ import annotations

import numpy as np

from factorcal.factors import _geometry, _gtsam

KIND = "point_pair"
RESIDUAL_DIM = 3
#: Points of each row known in the target frame (none: the point is a parameter).
TARGET_POINTS = ()
#: Parameters that are points of the target frame: the engine moves them into frame a.
POINT_PARAMETERS = ("point",)
# Residual of a degenerate (non-finite) row: zeros, so it adds no cost and no gradient.
DEGENERATE_RESIDUAL = np.zeros(RESIDUAL_DIM)


# --- what the engine needs to know of this factor ----------------------------------------------

def group_data(obs, rows, sensor, target) -> dict:
    """The pointer tip of the sensor (frame a), per row (SI)."""
    return {"tip": np.broadcast_to(sensor.tip, (len(rows), 3))}


def parameters(obs, sensor, target) -> dict:
    """Role -> (variable name, value when known, None when estimated)."""
    return {"point": (f"points/{obs.target}", target.position)}


def noise_terms(obs) -> list:
    """(term, sigma, estimate or None) of each residual component (metres), in residual order."""
    return [("sigma", obs.sigma, getattr(obs, "estimate_sigma", None))] * RESIDUAL_DIM


def measure(q: dict, data: dict, params: dict, want_jacobian: bool = True):
    """Residual ``q - p_a`` of the point ``q = {"point": T p_b}`` (N, 3) in frame a.

    Returns r (N, 3) m; ``{"point": I}`` (N, 3, 3) or None; {} ; valid (N,).
    """
    qp, tip = q["point"], data["tip"]
    valid = _geometry.finite_rows(qp, tip)
    r = qp - tip
    r[~valid] = DEGENERATE_RESIDUAL
    if not want_jacobian:
        return r, None, {}, valid
    J_q = np.zeros((len(r), RESIDUAL_DIM, 3))
    J_q[:, [0, 1, 2], [0, 1, 2]] = valid[:, None].astype(float)
    return r, {"point": J_q}, {}, valid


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
    R, t, q = _geometry.points_in_sensor(R, t, {"point": p_b})
    r, J_q, _, valid = measure(q, {"tip": p_a}, {})
    J_pose = _geometry.right_from_left(_geometry.left_jacobian(q, J_q), R, t)
    J_pose[~valid] = 0.0
    J_pa = np.where(valid[:, None, None], -np.eye(3), 0.0)
    return r, J_pose, J_q["point"] @ R, J_pa, valid


def gtsam_factor(keys: dict, rows: dict, noise):
    """A ``gtsam.CustomFactor`` of these rows, for a user's own graph.

    ``keys``: ``{"pose": key of T_a_b (Pose3), "point": key of p_b (Point3)}``, the point key
    optional; ``rows``: ``{"tip"}`` (p_a, (N, 3)) and ``"point"`` (3,) when it is not a variable
    (SI); ``noise``: a gtsam noise model of dimension 3 N, or one sigma (metres).
    """
    return _gtsam.point_factor(measure, TARGET_POINTS, POINT_PARAMETERS, RESIDUAL_DIM, keys,
                               rows, noise)
