"""US wire factor: a wire of a Z- or N-wire phantom (a 3-D line) cuts the image plane in one point.

Residual
--------
For each row ``i`` (one detected wire dot)::

    a' = T a,   b' = T b                          (wire end points in the image frame, metres)
    lam = a'_z / (a'_z - b'_z)                    (where the line crosses z = 0)
    q = a' + lam (b' - a')                        (the cut point, q_z = 0, metres)
    r = [q_x / s_u - u,  q_y / s_v - v]           (2,), PIXELS

- ``T = T_image_target`` (rotation R (N, 3, 3), translation t (N, 3), metres), where "target" is
  the phantom frame the wires are known in (a chain such as ``T_image_marker *
  T_marker_tracker * T_tracker_phantom``, composed by the engine).
- ``a, b`` (N, 3): two distinct points of row i's wire in the target frame, metres (any two points
  of the line; the cut point need not lie between them).
- ``uv`` (N, 2): the detected pixel (u = column, v = row); ``spacing`` (2,): ``(s_u, s_v)`` m/px.
- Image frame (DESIGN §2): origin at pixel (0, 0), x along columns, y along rows, z = x cross y.

Noise: ``sigmas(sigma_px) = [sigma_px, sigma_px]``. The whitened residual equals DESIGN §4's
image-plane residual ``(q_xy - [s_u u, s_v v]) / (sigma_px s)``; pixels keep the spacing out of
the noise model. This replaces seed 002's similar-triangles eq. (3)-(4).

Jacobians w.r.t. the two image-frame points (``D = a'_z - b'_z``, ``d = b' - a'``)::

    dq/da' = (1 - lam) I - d e_z^T b'_z / D^2,     dq/db' = lam I + d e_z^T a'_z / D^2
    J_a = diag(1/s_u, 1/s_v) (dq/da')_xy,  J_b = ...     (N, 2, 3) each
    J_spacing = [[-q_x / s_u^2, 0], [0, -q_y / s_v^2]]   (N, 2, 2)

and the pose Jacobian from them (``factors._geometry``: left perturbation ``[a' x g, g] + [b' x
g, g]`` per row g of J_a, J_b; right perturbation ``J_left Ad(T)``), (N, 2, 6).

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

from factorcal.factors import _geometry, _gtsam, _kernels
from factorcal.factors._noise import pixel_sigmas

KIND = "us_wire"
RESIDUAL_DIM = 2
#: Points of each row known in the target frame; the engine moves them into the image frame.
TARGET_POINTS = ("a", "b")
#: Parameters that are points of the target frame (moved into the image frame like the above).
POINT_PARAMETERS = ()
# sin(angle between wire and image plane) below which the cut point is declared undefined. At
# 1e-6 a 1 micrometre elevation change already moves the cut point by 1 m along the plane: the
# row carries no usable information, and lam = a'_z / D would soon overflow. Real phantom wires
# cross the plane at tens of degrees (sin ~ 0.3-1), so this never rejects a real observation.
WIRE_PARALLEL_SIN_MIN = 1e-6
#: factors._geometry's (shared by the ultrasound factors)
MIN_SPACING_M_PER_PX = _geometry.MIN_SPACING_M_PER_PX
# Degenerate rows: 1000 px per component, beyond any image.
DEGENERATE_RESIDUAL = np.array([1.0e3, 1.0e3])


#: Noise sigmas (2,) matching ``residual``: [sigma_px, sigma_px] in pixels.
sigmas = pixel_sigmas


# --- what the engine needs to know of this factor ----------------------------------------------

def group_data(obs, rows, sensor, target) -> dict:
    """Constant inputs of the rows ``rows`` of a wire observation (SI)."""
    w = target.wires[obs.wire[rows]]
    return {"uv": obs.uv[rows], "a": w[:, 0], "b": w[:, 1]}


def parameters(obs, sensor, target) -> dict:
    """Role -> (variable name, value when known, None when estimated)."""
    return {"spacing": (f"pixel_spacing/{obs.sensor}", sensor.pixel_spacing)}


def noise_terms(obs) -> list:
    """(term, sigma, estimate or None) of each residual component, in residual order."""
    est = getattr(obs, "estimate_sigma_px", None)
    return [("sigma_px", obs.sigma_px, est)] * RESIDUAL_DIM


def measure(q: dict, data: dict, params: dict, want_jacobian: bool = True):
    """Residual of image-frame points ``q = {"a": a', "b": b'}`` (N, 3), see the docstring.

    Returns r (N, 2) px; ``{"a": J_a, "b": J_b}`` (N, 2, 3) or None; ``{"spacing": (N, 2, 2)}``
    (empty without Jacobians); valid (N,).
    """
    a_img, b_img = q["a"], q["b"]
    uv = data["uv"]
    n = len(uv)
    spacing_ok, s_u, s_v = _geometry.usable_spacing(params["spacing"])
    finite = _geometry.finite_rows(a_img, b_img, uv)
    if not finite.all():  # stand-ins so the arithmetic stays warning-free; overwritten below
        a_img = np.where(finite[:, None], a_img, 0.0)
        b_img = np.where(finite[:, None], b_img, 0.0)
        uv = np.where(finite[:, None], uv, 0.0)

    d_img = b_img - a_img
    dz = a_img[:, 2] - b_img[:, 2]  # D above
    wire_length = np.sqrt(np.einsum("ij,ij->i", d_img, d_img))  # rigid: = |b - a|
    valid = finite & (np.abs(dz) >= WIRE_PARALLEL_SIN_MIN * wire_length) & (wire_length > 0.0)
    valid &= spacing_ok
    dz_safe = np.where(valid, dz, 1.0)
    lam = a_img[:, 2] / dz_safe
    cut = a_img + lam[:, None] * d_img  # cut point in the image frame, cut_z = 0
    inv_scale = np.array([1.0 / s_u, 1.0 / s_v])
    r = cut[:, :2] * inv_scale - uv
    all_valid = bool(valid.all())
    if not all_valid:
        r[~valid] = DEGENERATE_RESIDUAL
    if not want_jacobian:
        return r, None, {}, valid

    # dq/da' = (1 - lam) I + d (dlam/da')^T with dlam/da' = -b'_z / D^2 e_z, likewise for b'.
    ga = -b_img[:, 2] / dz_safe**2
    gb = a_img[:, 2] / dz_safe**2
    J_a = np.zeros((n, RESIDUAL_DIM, 3))
    J_b = np.zeros((n, RESIDUAL_DIM, 3))
    for k, s in enumerate((s_u, s_v)):
        J_a[:, k, k] = (1.0 - lam) / s
        J_b[:, k, k] = lam / s
        J_a[:, k, 2] += d_img[:, k] * ga / s
        J_b[:, k, 2] += d_img[:, k] * gb / s
    J_spacing = np.zeros((n, RESIDUAL_DIM, 2))
    J_spacing[:, 0, 0] = -cut[:, 0] / s_u**2
    J_spacing[:, 1, 1] = -cut[:, 1] / s_v**2
    if not all_valid:
        for J in (J_a, J_b, J_spacing):
            J[~valid] = 0.0
    return r, {"a": J_a, "b": J_b}, {"spacing": J_spacing}, valid


# --- the compiled kernel: chain pose -> residual and left Jacobian in one pass ---------------

def _rows(R, t, time_of_row, a, b, uv, s_u, s_v, usable, want_jacobian, r, J_left, J_spacing,
          valid):  # pragma: no cover - compiled by numba; ``_rows.py`` runs it as Python
    """Every row i of ``measure`` after the chain ``(R, t)[time_of_row[i]]`` moved its wire
    points ``a, b`` (n, 3, target frame) into the image frame: writes r (n, 2) px, J_left
    (n, 2, 6) (``factors._geometry.left_jacobian`` of J_a, J_b), J_spacing (n, 2, 2) and
    valid (n,). The same operations in the same order as ``measure``; ``usable``: the spacing
    passed ``usable_spacing``."""
    inv_u = 1.0 / s_u
    inv_v = 1.0 / s_v
    for i in range(a.shape[0]):
        k = time_of_row[i]
        ax = R[k, 0, 0] * a[i, 0] + R[k, 0, 1] * a[i, 1] + R[k, 0, 2] * a[i, 2] + t[k, 0]
        ay = R[k, 1, 0] * a[i, 0] + R[k, 1, 1] * a[i, 1] + R[k, 1, 2] * a[i, 2] + t[k, 1]
        az = R[k, 2, 0] * a[i, 0] + R[k, 2, 1] * a[i, 1] + R[k, 2, 2] * a[i, 2] + t[k, 2]
        bx = R[k, 0, 0] * b[i, 0] + R[k, 0, 1] * b[i, 1] + R[k, 0, 2] * b[i, 2] + t[k, 0]
        by = R[k, 1, 0] * b[i, 0] + R[k, 1, 1] * b[i, 1] + R[k, 1, 2] * b[i, 2] + t[k, 1]
        bz = R[k, 2, 0] * b[i, 0] + R[k, 2, 1] * b[i, 1] + R[k, 2, 2] * b[i, 2] + t[k, 2]
        u = uv[i, 0]
        v = uv[i, 1]
        ok = usable and np.isfinite(ax + ay + az + bx + by + bz + u + v)
        dx, dy, dz_img = bx - ax, by - ay, bz - az
        dz = az - bz
        if ok:
            length = np.sqrt(dx * dx + dy * dy + dz_img * dz_img)
            ok = abs(dz) >= WIRE_PARALLEL_SIN_MIN * length and length > 0.0
        valid[i] = ok
        if not ok:
            r[i, 0] = DEGENERATE_RESIDUAL[0]
            r[i, 1] = DEGENERATE_RESIDUAL[1]
            if want_jacobian:
                for row in range(RESIDUAL_DIM):
                    for c in range(6):
                        J_left[i, row, c] = 0.0
                    J_spacing[i, row, 0] = 0.0
                    J_spacing[i, row, 1] = 0.0
            continue
        lam = az / dz
        cut_x = ax + lam * dx
        cut_y = ay + lam * dy
        r[i, 0] = cut_x * inv_u - u
        r[i, 1] = cut_y * inv_v - v
        if not want_jacobian:
            continue
        ga = -bz / dz**2
        gb = az / dz**2
        for row in range(RESIDUAL_DIM):
            s = s_u if row == 0 else s_v
            d_row = dx if row == 0 else dy
            # rows of J_a and J_b (measure's), then [q x g, g] of each, summed
            a0 = (1.0 - lam) / s if row == 0 else 0.0
            a1 = (1.0 - lam) / s if row == 1 else 0.0
            a2 = d_row * ga / s
            b0 = lam / s if row == 0 else 0.0
            b1 = lam / s if row == 1 else 0.0
            b2 = d_row * gb / s
            J_left[i, row, 0] = (ay * a2 - az * a1) + (by * b2 - bz * b1)
            J_left[i, row, 1] = (az * a0 - ax * a2) + (bz * b0 - bx * b2)
            J_left[i, row, 2] = (ax * a1 - ay * a0) + (bx * b1 - by * b0)
            J_left[i, row, 3] = a0 + b0
            J_left[i, row, 4] = a1 + b1
            J_left[i, row, 5] = a2 + b2
        J_spacing[i, 0, 0] = -cut_x / s_u**2
        J_spacing[i, 0, 1] = 0.0
        J_spacing[i, 1, 0] = 0.0
        J_spacing[i, 1, 1] = -cut_y / s_v**2


_rows = _kernels.compiled(_rows)


def measure_chain(R: np.ndarray, t: np.ndarray, time_of_row: np.ndarray, data: dict,
                  params: dict, want_jacobian: bool = True):
    """``measure`` of the wire points ``data["a"], data["b"]`` (n, 3) moved by the chain,
    compiled: r (n, 2) px, the chain's left Jacobian, ``{"spacing": (n, 2, 2)}`` and valid, as
    ``factors._kernels.measure_chain`` takes the chain and returns them."""
    a, b, uv = (np.ascontiguousarray(data[k], dtype=float) for k in ("a", "b", "uv"))
    usable, s_u, s_v = _geometry.usable_spacing(params["spacing"])
    return _kernels.measure_chain(_rows, R, t, time_of_row, len(uv),
                                  (a, b, uv, float(s_u), float(s_v), bool(usable)),
                                  RESIDUAL_DIM, "spacing", 2, want_jacobian)


# --- the numpy reference in terms of the pose ----------------------------------------------------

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
    r : (N, 2) px; J_pose : (N, 2, 6) (right perturbation of T); J_spacing : (N, 2, 2);
    valid : (N,) bool.
    """
    R, t, a, b, uv, spacing = (np.asarray(x, dtype=float) for x in (R, t, a, b, uv, spacing))
    n = uv.shape[0] if uv.ndim == 2 else -1
    if (R.shape != (n, 3, 3) or t.shape != (n, 3) or a.shape != (n, 3) or b.shape != (n, 3)
            or uv.shape != (n, 2) or spacing.shape != (2,)):
        raise ValueError("us_wire.residual: want R (N,3,3), t (N,3), a (N,3), b (N,3), uv (N,2), "
                         f"spacing (2,); got {R.shape}, {t.shape}, {a.shape}, {b.shape}, "
                         f"{uv.shape}, {spacing.shape}")
    R, t, q = _geometry.points_in_sensor(R, t, {"a": a, "b": b})
    r, J_q, J_par, valid = measure(q, {"uv": uv}, {"spacing": spacing})
    J_pose = _geometry.right_from_left(_geometry.left_jacobian(q, J_q), R, t)
    J_pose[~valid] = 0.0
    return r, J_pose, J_par["spacing"], valid


def gtsam_factor(keys: dict, rows: dict, noise):
    """A ``gtsam.CustomFactor`` of these rows, for a user's own graph.

    ``keys``: ``{"pose": key of T_image_target (Pose3), "spacing": key (Vector2)}``, the spacing
    key optional; ``rows``: ``{"a", "b", "uv"}`` (SI, as ``residual``) and ``"spacing"`` (2,) when
    it is not a variable; ``noise``: a gtsam noise model of dimension 2 N, or the pixel sigma.
    """
    return _gtsam.point_factor(measure, TARGET_POINTS, (), RESIDUAL_DIM, keys, rows, noise)
