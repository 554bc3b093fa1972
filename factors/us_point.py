"""US point factor: a point target (cross-wire, sphere centre, pointer tip) seen in a B-mode image.

Residual
--------
For each row ``i``::

    q_i = R_i p_target_i + t_i                       (image frame, metres)
    r_i = [q_x / s_u - u_i,  q_y / s_v - v_i,  q_z]   (3,): [px, px, m]

- ``R, t``: the pose ``T_image_target`` (rotation (N, 3, 3), translation (N, 3), metres), usually a
  chain such as ``T_image_marker * T_marker_tracker * T_tracker_phantom``; the caller composes it
  and chains the pose Jacobian through GTSAM's ``compose`` Jacobians.
- ``p_target`` (N, 3): the point in the target frame (metres), known (CAD) or a graph variable.
- ``uv`` (N, 2): the detected pixel (u = column, v = row).
- ``spacing`` (2,): ``(s_u, s_v)`` metres/pixel.
- Image frame (DESIGN §2): origin at pixel (0, 0), x along columns, y along rows, z = x cross y,
  so the pixel (u, v) is the point ``[s_u u, s_v v, 0]``.

The in-plane components are in PIXELS, where the detection noise lives, so the noise model is
constant even while the spacing is being estimated: ``sigmas(sigma_px, sigma_elevation) =
[sigma_px, sigma_px, sigma_elevation]``. The whitened residual ``r / sigmas`` is exactly DESIGN
§4's image-frame residual ``(q - [s_u u, s_v v, 0]) / (sigma_px s_u, sigma_px s_v,
sigma_elevation)`` (divide the first two rows by ``s``); this form just keeps the spacing out of
the noise model. The out-of-plane (elevation) component stays in metres: its noise is the beam
thickness (about 1 mm), not a pixel quantity.

Jacobians (right perturbation ``T -> T Exp(xi)``, ``xi = [omega; v]``; ``D = diag(1/s_u, 1/s_v,
1)``)::

    J_pose    = D [-R [p_target]x, R]                     (N, 3, 6)
    J_point   = D R                                       (N, 3, 3)
    J_spacing = [[-q_x / s_u^2, 0], [0, -q_y / s_v^2], [0, 0]]   (N, 3, 2)

Degenerate cases
----------------
A row is ``valid = False`` when the spacing is not finite or below ``MIN_SPACING_M_PER_PX`` (then
every row is), or when any of the row's inputs is not finite (e.g. a NaN for a missed detection).
Such a row returns ``DEGENERATE_RESIDUAL`` (large and constant, so an optimiser step that drives
the spacing to zero or below raises the cost and is rejected, as GTSAM does for a point behind the
camera) and all-zero Jacobians; no NaN, no exception. There is no geometric degeneracy: every 3-D
point has a well-defined image-frame coordinate.
"""

from __future__ import annotations

import numpy as np

from factorcal.lie import skew

RESIDUAL_DIM = 3
# A spacing below this (m/px) is not a scanner (real ones are ~1e-5 to 1e-3) and 1/s would blow up.
MIN_SPACING_M_PER_PX = 1e-12
# Degenerate rows: 1000 px in-plane (beyond any image), 1 m out of plane (1000 beam widths).
DEGENERATE_RESIDUAL = np.array([1.0e3, 1.0e3, 1.0])


def sigmas(sigma_px: float, sigma_elevation: float) -> np.ndarray:
    """Noise sigmas (3,) matching ``residual``: [sigma_px, sigma_px] in px, sigma_elevation in m."""
    if not (sigma_px > 0 and sigma_elevation > 0):
        raise ValueError(f"sigmas must be positive, got sigma_px={sigma_px}, "
                         f"sigma_elevation={sigma_elevation}")
    return np.array([sigma_px, sigma_px, sigma_elevation], dtype=float)


def residual(R: np.ndarray, t: np.ndarray, p_target: np.ndarray, uv: np.ndarray,
             spacing: np.ndarray):
    """US point residual, see the module docstring.

    Parameters
    ----------
    R : (N, 3, 3) rotation of ``T_image_target``.
    t : (N, 3) translation of ``T_image_target``, metres.
    p_target : (N, 3) the point in the target frame, metres.
    uv : (N, 2) detected pixel (column, row).
    spacing : (2,) ``(s_u, s_v)`` m/px.

    Returns
    -------
    r : (N, 3) [px, px, m]; J_pose : (N, 3, 6); J_point : (N, 3, 3); J_spacing : (N, 3, 2);
    valid : (N,) bool.
    """
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    p_target = np.asarray(p_target, dtype=float)
    uv = np.asarray(uv, dtype=float)
    spacing = np.asarray(spacing, dtype=float)
    n = uv.shape[0] if uv.ndim == 2 else -1
    if (R.shape != (n, 3, 3) or t.shape != (n, 3) or p_target.shape != (n, 3)
            or uv.shape != (n, 2) or spacing.shape != (2,)):
        raise ValueError("us_point.residual: want R (N,3,3), t (N,3), p_target (N,3), uv (N,2), "
                         f"spacing (2,); got {R.shape}, {t.shape}, {p_target.shape}, {uv.shape}, "
                         f"{spacing.shape}")

    spacing_ok = bool(np.all(np.isfinite(spacing)) and np.all(spacing >= MIN_SPACING_M_PER_PX))
    valid = (np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
             & np.isfinite(p_target).all(axis=1) & np.isfinite(uv).all(axis=1) & spacing_ok)
    # Evaluate invalid rows on harmless stand-ins so no NaN/inf or warning arises, then overwrite.
    R = np.where(valid[:, None, None], R, np.eye(3))
    t = np.where(valid[:, None], t, 0.0)
    p_target = np.where(valid[:, None], p_target, 0.0)
    uv = np.where(valid[:, None], uv, 0.0)
    s_u, s_v = spacing if spacing_ok else (1.0, 1.0)

    q = np.einsum("nij,nj->ni", R, p_target) + t  # point in the image frame, metres
    inv_scale = np.array([1.0 / s_u, 1.0 / s_v, 1.0])  # metres -> [px, px, m]
    r = q * inv_scale
    r[:, :2] -= uv

    dq_dxi = np.concatenate([-R @ skew(p_target), R], axis=2)  # (N, 3, 6)
    J_pose = inv_scale[None, :, None] * dq_dxi
    J_point = inv_scale[None, :, None] * R
    J_spacing = np.zeros((n, RESIDUAL_DIM, 2))
    J_spacing[:, 0, 0] = -q[:, 0] / s_u**2
    J_spacing[:, 1, 1] = -q[:, 1] / s_v**2

    r = np.where(valid[:, None], r, DEGENERATE_RESIDUAL)
    J_pose = np.where(valid[:, None, None], J_pose, 0.0)
    J_point = np.where(valid[:, None, None], J_point, 0.0)
    J_spacing = np.where(valid[:, None, None], J_spacing, 0.0)
    return r, J_pose, J_point, J_spacing, valid
