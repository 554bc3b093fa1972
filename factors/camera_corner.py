"""Camera corner factor: a checkerboard / ArUco / AprilTag corner projected through the intrinsics.

Residual
--------
For each row ``i``::

    P = R p_board + t = [X, Y, Z]                 (camera frame, metres)
    x = X / Z,  y = Y / Z,  r2 = x^2 + y^2
    radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
    y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y
    projected = [fx x_d + cx, fy y_d + cy]
    r = projected - uv                            (2,), PIXELS

This is OpenCV's 5-coefficient model exactly as ``cv2.projectPoints`` computes it (with
``distCoeffs = (k1, k2, p1, p2, k3)``), so intrinsics from ``cv2.calibrateCamera`` plug in as they
are. It is NOT GTSAM's ``Cal3DS2`` (no k3, has a skew term, different parameter order).

- ``R, t``: the pose ``T_camera_board`` (rotation (N, 3, 3), translation (N, 3), metres), a chain
  the caller composes (eye-in-hand: ``(T_base_flange_i * T_flange_camera)^-1 * T_base_board``).
- ``p_board`` (N, 3): the corner in the board frame, metres. ``uv`` (N, 2): detected pixel.
- ``K`` (9,): ``[fx, fy, cx, cy, k1, k2, p1, p2, k3]`` (fx, fy, cx, cy in pixels).
- Camera frame: OpenCV's (x right, y down, z along the optical axis).

Noise: isotropic pixel sigma (``sigmas(sigma_px)``).

Jacobians (right perturbation ``T -> T Exp(xi)``, ``xi = [omega; v]``)::

    J_pose = diag(fx, fy) d[x_d, y_d]/d[x, y] d[x, y]/dP [-R [p_board]x, R]    (N, 2, 6)
    J_K    = d projected / d K, columns in K's order                           (N, 2, 9)

Degenerate cases
----------------
A row is ``valid = False`` when ``Z <= MIN_DEPTH_M`` (the corner is behind or at the camera
centre) or any of the row's inputs (or K) is not finite. Such a row returns
``DEGENERATE_RESIDUAL`` (a constant, independent of the variables, so the zero Jacobians are the
true derivative of what is returned) and all-zero Jacobians: GTSAM's convention for a point behind
the camera, which makes an optimiser step that pushes a corner behind the camera raise the cost.
No NaN, no exception. Points far outside the field of view are NOT rejected: the polynomial model
is evaluated as OpenCV evaluates it (it may fold back there; that is the model's limit, not this
factor's).
"""

from __future__ import annotations

import numpy as np

from factorcal.factors._noise import pixel_sigmas
from factorcal.lie import skew

RESIDUAL_DIM = 2
INTRINSICS_DIM = 9  # [fx, fy, cx, cy, k1, k2, p1, p2, k3]
# A corner at Z <= 1 micrometre is behind or at the camera centre: 1/Z is meaningless.
MIN_DEPTH_M = 1e-6
# Degenerate rows: 1000 px per component (beyond any image), like GTSAM's constant error.
DEGENERATE_RESIDUAL = np.array([1.0e3, 1.0e3])


#: Noise sigmas (2,) matching ``residual``: [sigma_px, sigma_px] in pixels.
sigmas = pixel_sigmas


def _check(R, t, p_board, K, n):
    if (R.shape != (n, 3, 3) or t.shape != (n, 3) or p_board.shape != (n, 3)
            or K.shape != (INTRINSICS_DIM,)):
        raise ValueError("camera_corner: want R (N,3,3), t (N,3), p_board (N,3), K (9,); got "
                         f"{R.shape}, {t.shape}, {p_board.shape}, {K.shape}")


def _evaluate(R, t, p_board, K, finite, want_jacobians):
    """Projection of the (finite-checked) rows; returns (projected, J_pose, J_K, valid)."""
    n = R.shape[0]
    K_ok = bool(np.all(np.isfinite(K)))
    R = np.where(finite[:, None, None], R, np.eye(3))
    t = np.where(finite[:, None], t, 0.0)
    p_board = np.where(finite[:, None], p_board, 0.0)
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = K if K_ok else np.zeros(INTRINSICS_DIM)

    P = np.einsum("nij,nj->ni", R, p_board) + t  # camera frame
    Z = P[:, 2]
    valid = finite & K_ok & (Z > MIN_DEPTH_M)
    inv_z = 1.0 / np.where(valid, Z, 1.0)
    x = P[:, 0] * inv_z
    y = P[:, 1] * inv_z
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    projected = np.stack([fx * xd + cx, fy * yd + cy], axis=1)
    if not want_jacobians:
        return projected, None, None, valid

    # d radial / d r2, then the 2x2 distortion Jacobian d[x_d, y_d] / d[x, y].
    dradial_dr2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    D = np.empty((n, 2, 2))
    D[:, 0, 0] = radial + 2.0 * x * x * dradial_dr2 + 2.0 * p1 * y + 6.0 * p2 * x
    D[:, 0, 1] = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    D[:, 1, 0] = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    D[:, 1, 1] = radial + 2.0 * y * y * dradial_dr2 + 6.0 * p1 * y + 2.0 * p2 * x
    # d[x, y] / dP for the pinhole division.
    Pi = np.zeros((n, 2, 3))
    Pi[:, 0, 0] = inv_z
    Pi[:, 1, 1] = inv_z
    Pi[:, 0, 2] = -x * inv_z
    Pi[:, 1, 2] = -y * inv_z
    dP_dxi = np.concatenate([-R @ skew(p_board), R], axis=2)  # (N, 3, 6)
    J_pose = np.array([fx, fy])[None, :, None] * (D @ Pi @ dP_dxi)

    J_K = np.zeros((n, RESIDUAL_DIM, INTRINSICS_DIM))
    J_K[:, 0, 0] = xd
    J_K[:, 1, 1] = yd
    J_K[:, 0, 2] = 1.0
    J_K[:, 1, 3] = 1.0
    J_K[:, 0, 4] = fx * x * r2
    J_K[:, 1, 4] = fy * y * r2
    J_K[:, 0, 5] = fx * x * r2**2
    J_K[:, 1, 5] = fy * y * r2**2
    J_K[:, 0, 6] = fx * 2.0 * x * y
    J_K[:, 1, 6] = fy * (r2 + 2.0 * y * y)
    J_K[:, 0, 7] = fx * (r2 + 2.0 * x * x)
    J_K[:, 1, 7] = fy * 2.0 * x * y
    J_K[:, 0, 8] = fx * x * r2**3
    J_K[:, 1, 8] = fy * y * r2**3
    return projected, J_pose, J_K, valid


def project(R: np.ndarray, t: np.ndarray, p_board: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of board points p_board (N, 3) seen from ``T_camera_board`` (R, t) through K.

    Same model as ``residual``. Rows that cannot be projected (``Z <= MIN_DEPTH_M`` or non-finite
    input) hold NaN: a projection that does not exist must not be mistaken for a pixel.
    """
    R, t, p_board, K = (np.asarray(x, dtype=float) for x in (R, t, p_board, K))
    n = p_board.shape[0] if p_board.ndim == 2 else -1
    _check(R, t, p_board, K, n)
    finite = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1) & np.isfinite(
        p_board).all(axis=1)
    uv, _, _, valid = _evaluate(R, t, p_board, K, finite, want_jacobians=False)
    return np.where(valid[:, None], uv, np.nan)


def residual(R: np.ndarray, t: np.ndarray, p_board: np.ndarray, uv: np.ndarray, K: np.ndarray):
    """Camera corner residual, see the module docstring.

    Parameters
    ----------
    R : (N, 3, 3) rotation of ``T_camera_board``.
    t : (N, 3) translation of ``T_camera_board``, metres.
    p_board : (N, 3) corner in the board frame, metres.
    uv : (N, 2) detected pixel.
    K : (9,) ``[fx, fy, cx, cy, k1, k2, p1, p2, k3]``.

    Returns
    -------
    r : (N, 2) px; J_pose : (N, 2, 6); J_K : (N, 2, 9); valid : (N,) bool.
    """
    R, t, p_board, uv, K = (np.asarray(x, dtype=float) for x in (R, t, p_board, uv, K))
    n = uv.shape[0] if uv.ndim == 2 else -1
    _check(R, t, p_board, K, n)
    if uv.shape != (n, 2):
        raise ValueError(f"camera_corner.residual: want uv (N,2), got {uv.shape}")
    uv_ok = np.isfinite(uv).all(axis=1)
    finite = (np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
              & np.isfinite(p_board).all(axis=1) & uv_ok)
    projected, J_pose, J_K, valid = _evaluate(R, t, p_board, K, finite, want_jacobians=True)
    r = projected - np.where(uv_ok[:, None], uv, 0.0)

    r = np.where(valid[:, None], r, DEGENERATE_RESIDUAL)
    J_pose = np.where(valid[:, None, None], J_pose, 0.0)
    J_K = np.where(valid[:, None, None], J_K, 0.0)
    return r, J_pose, J_K, valid
