"""US wire factor: a wire of a Z- or N-wire phantom (a 3-D line) cuts the image plane in one point.

Residual
--------
For each row ``i`` (one detected wire dot)::

    a' = R a + t,   b' = R b + t                  (wire end points in the image frame, metres)
    lam = a'_z / (a'_z - b'_z)                    (where the line crosses z = 0)
    q = a' + lam (b' - a')                        (the cut point, q_z = 0, metres)
    r = [q_x / s_u - u,  q_y / s_v - v]           (2,), PIXELS

- ``R, t``: the pose ``T_image_target`` (rotation (N, 3, 3), translation (N, 3), metres), where
  "target" is the phantom frame the wires are known in (a chain such as ``T_image_marker *
  T_marker_tracker * T_tracker_phantom``, composed by the caller).
- ``a, b`` (N, 3): two distinct points of row i's wire in the target frame, metres (any two points
  of the line; the cut point need not lie between them).
- ``uv`` (N, 2): the detected pixel (u = column, v = row); ``spacing`` (2,): ``(s_u, s_v)`` m/px.
- Image frame (DESIGN §2): origin at pixel (0, 0), x along columns, y along rows, z = x cross y.

Noise: ``sigmas(sigma_px) = [sigma_px, sigma_px]``. The whitened residual equals DESIGN §4's
image-plane residual ``(q_xy - [s_u u, s_v v]) / (sigma_px s)``; pixels keep the spacing out of
the noise model. This replaces seed 002's similar-triangles eq. (3)-(4).

Jacobians (right perturbation ``T -> T Exp(xi)``, ``xi = [omega; v]``; ``D = a'_z - b'_z``)::

    da'/dxi = [-R [a]x, R],   db'/dxi = [-R [b]x, R]
    dlam    = (a'_z db'_z - b'_z da'_z) / D^2
    dq      = (1 - lam) da' + lam db' + (b' - a') dlam
    J_pose  = diag(1/s_u, 1/s_v) dq_xy/dxi                           (N, 2, 6)
    J_spacing = [[-q_x / s_u^2, 0], [0, -q_y / s_v^2]]              (N, 2, 2)

Degenerate cases
----------------
A row is ``valid = False`` when the wire is (nearly) parallel to the image plane,
``|a'_z - b'_z| < WIRE_PARALLEL_SIN_MIN * |b - a|`` (the sine of the wire-plane angle is below
``WIRE_PARALLEL_SIN_MIN``; this includes ``a == b``), when the spacing is not finite or below
``MIN_SPACING_M_PER_PX`` (then every row is), or when any of the row's inputs is not finite. Such a
row returns ``DEGENERATE_RESIDUAL`` (large, constant: an optimiser step into the degenerate
configuration raises the cost and is rejected, as GTSAM does for a point behind the camera) and
all-zero Jacobians; no NaN, no exception.
"""

from __future__ import annotations

import numpy as np

from factorcal.factors._noise import pixel_sigmas
from factorcal.lie import skew

RESIDUAL_DIM = 2
# sin(angle between wire and image plane) below which the cut point is declared undefined. At
# 1e-6 a 1 micrometre elevation change already moves the cut point by 1 m along the plane: the
# row carries no usable information, and lam = a'_z / D would soon overflow. Real phantom wires
# cross the plane at tens of degrees (sin ~ 0.3-1), so this never rejects a real observation.
WIRE_PARALLEL_SIN_MIN = 1e-6
# A spacing below this (m/px) is not a scanner (real ones are ~1e-5 to 1e-3) and 1/s would blow up.
MIN_SPACING_M_PER_PX = 1e-12
# Degenerate rows: 1000 px per component, beyond any image.
DEGENERATE_RESIDUAL = np.array([1.0e3, 1.0e3])


#: Noise sigmas (2,) matching ``residual``: [sigma_px, sigma_px] in pixels.
sigmas = pixel_sigmas


def residual(R: np.ndarray, t: np.ndarray, a: np.ndarray, b: np.ndarray, uv: np.ndarray,
             spacing: np.ndarray):
    """US wire residual, see the module docstring.

    Parameters
    ----------
    R : (N, 3, 3) rotation of ``T_image_target``.
    t : (N, 3) translation of ``T_image_target``, metres.
    a, b : (N, 3) two points of each row's wire, target frame, metres.
    uv : (N, 2) detected pixel (column, row).
    spacing : (2,) ``(s_u, s_v)`` m/px.

    Returns
    -------
    r : (N, 2) px; J_pose : (N, 2, 6); J_spacing : (N, 2, 2); valid : (N,) bool.
    """
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    uv = np.asarray(uv, dtype=float)
    spacing = np.asarray(spacing, dtype=float)
    n = uv.shape[0] if uv.ndim == 2 else -1
    if (R.shape != (n, 3, 3) or t.shape != (n, 3) or a.shape != (n, 3) or b.shape != (n, 3)
            or uv.shape != (n, 2) or spacing.shape != (2,)):
        raise ValueError("us_wire.residual: want R (N,3,3), t (N,3), a (N,3), b (N,3), uv (N,2), "
                         f"spacing (2,); got {R.shape}, {t.shape}, {a.shape}, {b.shape}, "
                         f"{uv.shape}, {spacing.shape}")

    spacing_ok = bool(np.all(np.isfinite(spacing)) and np.all(spacing >= MIN_SPACING_M_PER_PX))
    finite = (np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
              & np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
              & np.isfinite(uv).all(axis=1))
    # Stand-ins for non-finite rows (overwritten below), so the arithmetic stays warning-free.
    R = np.where(finite[:, None, None], R, np.eye(3))
    t = np.where(finite[:, None], t, 0.0)
    a = np.where(finite[:, None], a, 0.0)
    b = np.where(finite[:, None], b, 0.0)
    uv = np.where(finite[:, None], uv, 0.0)
    s_u, s_v = spacing if spacing_ok else (1.0, 1.0)

    a_img = np.einsum("nij,nj->ni", R, a) + t
    b_img = np.einsum("nij,nj->ni", R, b) + t
    d_img = b_img - a_img
    dz = a_img[:, 2] - b_img[:, 2]  # D above
    wire_length = np.linalg.norm(b - a, axis=1)  # rotation-invariant, target frame
    crosses = np.abs(dz) >= WIRE_PARALLEL_SIN_MIN * wire_length
    crosses &= wire_length > 0.0  # a == b: no line at all
    valid = finite & crosses & spacing_ok

    dz_safe = np.where(valid, dz, 1.0)
    lam = a_img[:, 2] / dz_safe
    q = a_img + lam[:, None] * d_img  # cut point in the image frame, q_z = 0

    inv_scale = np.array([1.0 / s_u, 1.0 / s_v])
    r = q[:, :2] * inv_scale - uv

    da_dxi = np.concatenate([-R @ skew(a), R], axis=2)  # (N, 3, 6)
    db_dxi = np.concatenate([-R @ skew(b), R], axis=2)
    dlam_dxi = (a_img[:, 2, None] * db_dxi[:, 2, :]
                - b_img[:, 2, None] * da_dxi[:, 2, :]) / dz_safe[:, None] ** 2  # (N, 6)
    dq_dxi = ((1.0 - lam)[:, None, None] * da_dxi + lam[:, None, None] * db_dxi
              + d_img[:, :, None] * dlam_dxi[:, None, :])
    J_pose = inv_scale[None, :, None] * dq_dxi[:, :2, :]
    J_spacing = np.zeros((n, RESIDUAL_DIM, 2))
    J_spacing[:, 0, 0] = -q[:, 0] / s_u**2
    J_spacing[:, 1, 1] = -q[:, 1] / s_v**2

    r = np.where(valid[:, None], r, DEGENERATE_RESIDUAL)
    J_pose = np.where(valid[:, None, None], J_pose, 0.0)
    J_spacing = np.where(valid[:, None, None], J_spacing, 0.0)
    return r, J_pose, J_spacing, valid
