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

Jacobians w.r.t. the camera-frame corner ``P`` and the intrinsics::

    J_P = diag(fx, fy) d[x_d, y_d]/d[x, y] d[x, y]/dP                           (N, 2, 3)
    J_K = d projected / d K, columns in K's order                               (N, 2, 9)

and from them the pose Jacobian ``[P x g, g] Ad(T)`` (``factors._geometry``, right perturbation
``T Exp(xi)``, ``xi = [omega; v]``), (N, 2, 6).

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

from factorcal.factors import _geometry, _gtsam, _kernels
from factorcal.factors._noise import pixel_sigmas

KIND = "corner"
RESIDUAL_DIM = 2
INTRINSICS_DIM = 9  # [fx, fy, cx, cy, k1, k2, p1, p2, k3]
#: Points of each row known in the target (board) frame; the engine moves them into the camera.
TARGET_POINTS = ("p_board",)
POINT_PARAMETERS = ()
# A corner at Z <= 1 micrometre is behind or at the camera centre: 1/Z is meaningless.
MIN_DEPTH_M = 1e-6
# Degenerate rows: 1000 px per component (beyond any image), like GTSAM's constant error.
DEGENERATE_RESIDUAL = np.array([1.0e3, 1.0e3])


#: Noise sigmas (2,) matching ``residual``: [sigma_px, sigma_px] in pixels.
sigmas = pixel_sigmas


# --- what the engine needs to know of this factor ----------------------------------------------

def group_data(obs, rows, sensor, target) -> dict:
    """Constant inputs of the rows ``rows`` of a corner observation (SI)."""
    return {"uv": obs.uv[rows], "p_board": target.board_points()[obs.corner[rows]]}


def parameters(obs, sensor, target) -> dict:
    """Role -> (variable name, value when known, None when estimated)."""
    return {"intrinsics": (f"intrinsics/{obs.sensor}", sensor.intrinsics)}


def noise_terms(obs) -> list:
    """(term, sigma, estimate or None) of each residual component, in residual order."""
    return [("sigma_px", obs.sigma_px, getattr(obs, "estimate_sigma_px", None))] * RESIDUAL_DIM


def _check(R, t, p_board, K, n):
    if (R.shape != (n, 3, 3) or t.shape != (n, 3) or p_board.shape != (n, 3)
            or K.shape != (INTRINSICS_DIM,)):
        raise ValueError("camera_corner: want R (N,3,3), t (N,3), p_board (N,3), K (9,); got "
                         f"{R.shape}, {t.shape}, {p_board.shape}, {K.shape}")


def _project(P, K, want_jacobians):
    """Projection of camera-frame points P (N, 3); returns (projected, J_P, J_K, valid)."""
    n = P.shape[0]
    K = np.asarray(K, dtype=float)
    K_ok = bool(np.all(np.isfinite(K)))
    finite = _geometry.finite_rows(P)
    if not finite.all():
        P = np.where(finite[:, None], P, 0.0)
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = K if K_ok else np.zeros(INTRINSICS_DIM)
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
    d00 = radial + 2.0 * x * x * dradial_dr2 + 2.0 * p1 * y + 6.0 * p2 * x
    d01 = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    d11 = radial + 2.0 * y * y * dradial_dr2 + 6.0 * p1 * y + 2.0 * p2 * x
    # times d[x, y] / dP = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]], times diag(fx, fy)
    J_P = np.empty((n, RESIDUAL_DIM, 3))
    J_P[:, 0, 0] = fx * d00 * inv_z
    J_P[:, 0, 1] = fx * d01 * inv_z
    J_P[:, 0, 2] = -fx * (d00 * x + d01 * y) * inv_z
    J_P[:, 1, 0] = fy * d01 * inv_z
    J_P[:, 1, 1] = fy * d11 * inv_z
    J_P[:, 1, 2] = -fy * (d01 * x + d11 * y) * inv_z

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
    return projected, J_P, J_K, valid


def measure(q: dict, data: dict, params: dict, want_jacobian: bool = True):
    """Residual of camera-frame corners ``q = {"p_board": P}`` (N, 3), see the docstring.

    Returns r (N, 2) px; ``{"p_board": J_P}`` (N, 2, 3) or None; ``{"intrinsics": (N, 2, 9)}``
    (empty without Jacobians); valid (N,).
    """
    uv = data["uv"]
    uv_ok = _geometry.finite_rows(uv)
    projected, J_P, J_K, valid = _project(q["p_board"], params["intrinsics"], want_jacobian)
    valid = valid & uv_ok
    r = projected - (uv if uv_ok.all() else np.where(uv_ok[:, None], uv, 0.0))
    r[~valid] = DEGENERATE_RESIDUAL
    if not want_jacobian:
        return r, None, {}, valid
    J_P[~valid] = 0.0
    J_K[~valid] = 0.0
    return r, {"p_board": J_P}, {"intrinsics": J_K}, valid


# --- the compiled kernel: chain pose -> residual and left Jacobian in one pass ---------------

def _rows(R, t, time_of_row, p, uv, K, K_ok, want_jacobian, r, J_left, J_K,
          valid):  # pragma: no cover - compiled by numba; ``_rows.py`` runs it as Python
    """Every row i of ``measure`` after the chain ``(R, t)[time_of_row[i]]`` moved its board
    point ``p`` (n, 3) into the camera frame: writes r (n, 2) px, J_left (n, 2, 6)
    (``factors._geometry.left_jacobian`` of J_P: ``[P x g, g]`` per residual row g), J_K
    (n, 2, 9) and valid (n,). The same operations in the same order as ``_project`` and
    ``measure``; ``K_ok``: every entry of K is finite."""
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = K[0], K[1], K[2], K[3], K[4], K[5], K[6], K[7], K[8]
    for i in range(p.shape[0]):
        k = time_of_row[i]
        X = R[k, 0, 0] * p[i, 0] + R[k, 0, 1] * p[i, 1] + R[k, 0, 2] * p[i, 2] + t[k, 0]
        Y = R[k, 1, 0] * p[i, 0] + R[k, 1, 1] * p[i, 1] + R[k, 1, 2] * p[i, 2] + t[k, 1]
        Z = R[k, 2, 0] * p[i, 0] + R[k, 2, 1] * p[i, 1] + R[k, 2, 2] * p[i, 2] + t[k, 2]
        u = uv[i, 0]
        v = uv[i, 1]
        ok = K_ok and np.isfinite(X + Y + Z) and np.isfinite(u + v) and Z > MIN_DEPTH_M
        valid[i] = ok
        if not ok:
            r[i, 0] = DEGENERATE_RESIDUAL[0]
            r[i, 1] = DEGENERATE_RESIDUAL[1]
            if want_jacobian:
                for row in range(RESIDUAL_DIM):
                    for c in range(6):
                        J_left[i, row, c] = 0.0
                    for c in range(INTRINSICS_DIM):
                        J_K[i, row, c] = 0.0
            continue
        inv_z = 1.0 / Z
        x = X * inv_z
        y = Y * inv_z
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        r[i, 0] = (fx * xd + cx) - u
        r[i, 1] = (fy * yd + cy) - v
        if not want_jacobian:
            continue
        dradial_dr2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        d00 = radial + 2.0 * x * x * dradial_dr2 + 2.0 * p1 * y + 6.0 * p2 * x
        d01 = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
        d11 = radial + 2.0 * y * y * dradial_dr2 + 6.0 * p1 * y + 2.0 * p2 * x
        for row in range(RESIDUAL_DIM):
            if row == 0:
                g0 = fx * d00 * inv_z
                g1 = fx * d01 * inv_z
                g2 = -fx * (d00 * x + d01 * y) * inv_z
            else:
                g0 = fy * d01 * inv_z
                g1 = fy * d11 * inv_z
                g2 = -fy * (d01 * x + d11 * y) * inv_z
            J_left[i, row, 0] = Y * g2 - Z * g1
            J_left[i, row, 1] = Z * g0 - X * g2
            J_left[i, row, 2] = X * g1 - Y * g0
            J_left[i, row, 3] = g0
            J_left[i, row, 4] = g1
            J_left[i, row, 5] = g2
        for c in range(INTRINSICS_DIM):
            J_K[i, 0, c] = 0.0
            J_K[i, 1, c] = 0.0
        J_K[i, 0, 0] = xd
        J_K[i, 1, 1] = yd
        J_K[i, 0, 2] = 1.0
        J_K[i, 1, 3] = 1.0
        J_K[i, 0, 4] = fx * x * r2
        J_K[i, 1, 4] = fy * y * r2
        J_K[i, 0, 5] = fx * x * r2**2
        J_K[i, 1, 5] = fy * y * r2**2
        J_K[i, 0, 6] = fx * 2.0 * x * y
        J_K[i, 1, 6] = fy * (r2 + 2.0 * y * y)
        J_K[i, 0, 7] = fx * (r2 + 2.0 * x * x)
        J_K[i, 1, 7] = fy * 2.0 * x * y
        J_K[i, 0, 8] = fx * x * r2**3
        J_K[i, 1, 8] = fy * y * r2**3


_rows = _kernels.compiled(_rows)


def measure_chain(R: np.ndarray, t: np.ndarray, time_of_row: np.ndarray, data: dict,
                  params: dict, want_jacobian: bool = True):
    """``measure`` of the board points ``data["p_board"]`` (n, 3) moved by the chain,
    compiled: r (n, 2) px, the chain's left Jacobian, ``{"intrinsics": (n, 2, 9)}`` and valid,
    as ``factors._kernels.measure_chain`` takes the chain and returns them."""
    p, uv = (np.ascontiguousarray(data[k], dtype=float) for k in ("p_board", "uv"))
    K = np.ascontiguousarray(params["intrinsics"], dtype=float).reshape(INTRINSICS_DIM)
    return _kernels.measure_chain(_rows, R, t, time_of_row, len(uv),
                                  (p, uv, K, bool(np.all(np.isfinite(K)))),
                                  RESIDUAL_DIM, "intrinsics", INTRINSICS_DIM, want_jacobian)


def project(R: np.ndarray, t: np.ndarray, p_board: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of board points p_board (N, 3) seen from ``T_camera_board`` (R, t) through K.

    Same model as ``residual``. Rows that cannot be projected (``Z <= MIN_DEPTH_M`` or non-finite
    input) hold NaN: a projection that does not exist must not be mistaken for a pixel.
    """
    R, t, p_board, K = (np.asarray(x, dtype=float) for x in (R, t, p_board, K))
    n = p_board.shape[0] if p_board.ndim == 2 else -1
    _check(R, t, p_board, K, n)
    _, _, q = _geometry.points_in_sensor(R, t, {"p_board": p_board})
    uv, _, _, valid = _project(q["p_board"], K, want_jacobians=False)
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
    R, t, q = _geometry.points_in_sensor(R, t, {"p_board": p_board})
    r, J_q, J_par, valid = measure(q, {"uv": uv}, {"intrinsics": K})
    J_pose = _geometry.right_from_left(_geometry.left_jacobian(q, J_q), R, t)
    J_pose[~valid] = 0.0
    return r, J_pose, J_par["intrinsics"], valid


def gtsam_factor(keys: dict, rows: dict, noise):
    """A ``gtsam.CustomFactor`` of these rows, for a user's own graph.

    ``keys``: ``{"pose": key of T_camera_board (Pose3), "intrinsics": key (Vector9)}``, the
    intrinsics key optional; ``rows``: ``{"p_board", "uv"}`` (SI) and ``"intrinsics"`` (9,) when
    they are not a variable; ``noise``: a gtsam noise model of dimension 2 N, or the pixel sigma.
    """
    return _gtsam.point_factor(measure, TARGET_POINTS, POINT_PARAMETERS, RESIDUAL_DIM, keys,
                               rows, noise)
