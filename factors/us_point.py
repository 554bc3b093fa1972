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

Jacobians w.r.t. the image-frame point ``q`` and the spacing (``D = diag(1/s_u, 1/s_v, 1)``)::

    J_q       = D                                         (N, 3, 3)
    J_spacing = [[-q_x / s_u^2, 0], [0, -q_y / s_v^2], [0, 0]]   (N, 3, 2)

and from them the pose Jacobian ``[q x g, g] Ad(T)`` (``factors._geometry``) and the point
Jacobian ``J_q R`` (the point lives in the target frame).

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

from factorcal.factors import _geometry, _gtsam

KIND = "us_point"
RESIDUAL_DIM = 3
#: Points of each row known in the target frame (none: the point is a parameter).
TARGET_POINTS = ()
#: Parameters that are points of the target frame: the engine moves them into the image frame.
POINT_PARAMETERS = ("point",)
#: factors._geometry's (shared by the ultrasound factors)
MIN_SPACING_M_PER_PX = _geometry.MIN_SPACING_M_PER_PX
# Degenerate rows: 1000 px in-plane (beyond any image), 1 m out of plane (1000 beam widths).
DEGENERATE_RESIDUAL = np.array([1.0e3, 1.0e3, 1.0])


def sigmas(sigma_px: float, sigma_elevation: float) -> np.ndarray:
    """Noise sigmas (3,) matching ``residual``: [sigma_px, sigma_px] in px, sigma_elevation in m."""
    if not (sigma_px > 0 and sigma_elevation > 0):
        raise ValueError(f"sigmas must be positive, got sigma_px={sigma_px}, "
                         f"sigma_elevation={sigma_elevation}")
    return np.array([sigma_px, sigma_px, sigma_elevation], dtype=float)


# --- what the engine needs to know of this factor ----------------------------------------------

def group_data(obs, rows, sensor, target) -> dict:
    """Constant inputs of the rows ``rows`` of a point observation (SI)."""
    return {"uv": obs.uv[rows]}


def parameters(obs, sensor, target) -> dict:
    """Role -> (variable name, value when known, None when estimated)."""
    return {"spacing": (f"pixel_spacing/{obs.sensor}", sensor.pixel_spacing),
            "point": (f"points/{obs.target}", target.position)}


def noise_terms(obs) -> list:
    """(term, sigma, estimate or None) of each residual component, in residual order."""
    est = getattr(obs, "estimate_sigma_px", None)
    return [("sigma_px", obs.sigma_px, est)] * 2 + [
        ("sigma_elevation", obs.sigma_elevation, getattr(obs, "estimate_sigma_elevation", None))]


def measure(q: dict, data: dict, params: dict, want_jacobian: bool = True):
    """Residual of the image-frame point ``q = {"point": q}`` (N, 3), see the docstring.

    Returns r (N, 3) [px, px, m]; ``{"point": J_q}`` (N, 3, 3) or None; ``{"spacing": (N, 3,
    2)}`` (empty without Jacobians); valid (N,).
    """
    qp, uv = q["point"], data["uv"]
    n = len(uv)
    spacing_ok, s_u, s_v = _geometry.usable_spacing(params["spacing"])
    valid = _geometry.finite_rows(qp, uv) & spacing_ok
    if not valid.all():  # stand-ins so the arithmetic stays warning-free; overwritten below
        qp = np.where(valid[:, None], qp, 0.0)
        uv = np.where(valid[:, None], uv, 0.0)
    inv_scale = np.array([1.0 / s_u, 1.0 / s_v, 1.0])  # metres -> [px, px, m]
    r = qp * inv_scale
    r[:, :2] -= uv
    r[~valid] = DEGENERATE_RESIDUAL
    if not want_jacobian:
        return r, None, {}, valid
    J_q = np.zeros((n, RESIDUAL_DIM, 3))
    J_q[:, [0, 1, 2], [0, 1, 2]] = inv_scale
    J_spacing = np.zeros((n, RESIDUAL_DIM, 2))
    J_spacing[:, 0, 0] = -qp[:, 0] / s_u**2
    J_spacing[:, 1, 1] = -qp[:, 1] / s_v**2
    J_q[~valid] = 0.0
    J_spacing[~valid] = 0.0
    return r, {"point": J_q}, {"spacing": J_spacing}, valid


# --- the numpy reference in terms of the pose ----------------------------------------------------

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
    R, t, p_target, uv, spacing = (np.asarray(x, dtype=float)
                                   for x in (R, t, p_target, uv, spacing))
    n = uv.shape[0] if uv.ndim == 2 else -1
    if (R.shape != (n, 3, 3) or t.shape != (n, 3) or p_target.shape != (n, 3)
            or uv.shape != (n, 2) or spacing.shape != (2,)):
        raise ValueError("us_point.residual: want R (N,3,3), t (N,3), p_target (N,3), uv (N,2), "
                         f"spacing (2,); got {R.shape}, {t.shape}, {p_target.shape}, {uv.shape}, "
                         f"{spacing.shape}")
    R, t, q = _geometry.points_in_sensor(R, t, {"point": p_target})
    r, J_q, J_par, valid = measure(q, {"uv": uv}, {"spacing": spacing})
    J_pose = _geometry.right_from_left(_geometry.left_jacobian(q, J_q), R, t)
    J_pose[~valid] = 0.0
    J_point = J_q["point"] @ R
    return r, J_pose, J_point, J_par["spacing"], valid


def gtsam_factor(keys: dict, rows: dict, noise):
    """A ``gtsam.CustomFactor`` of these rows, for a user's own graph.

    ``keys``: ``{"pose": key of T_image_target (Pose3), "spacing": key (Vector2), "point": key
    (Point3)}``, the last two optional; ``rows``: ``{"uv"}`` and, when they are not variables,
    ``"spacing"`` (2,) and ``"point"`` (3,) (SI); ``noise``: a gtsam noise model of dimension 3 N
    (e.g. ``noiseModel.Diagonal.Sigmas(np.tile(sigmas(...), N))``).
    """
    return _gtsam.point_factor(measure, TARGET_POINTS, POINT_PARAMETERS, RESIDUAL_DIM, keys,
                               rows, noise)
