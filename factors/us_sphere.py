"""US sphere factor: a sphere phantom whose cut with the image plane is seen as a circle.

The image plane cuts a sphere of radius ``R_s`` (centre ``c``) in a circle whose centre is the
orthogonal projection of ``c`` onto the plane and whose radius ``rho`` obeys
``rho^2 = R_s^2 - d^2``, ``d`` the distance of ``c`` from the plane. Seed 002 takes the circle
centre for the sphere centre (a pretended point, off by ``d`` along the plane normal); this
factor models what the image shows instead.

Residual
--------
For each row ``i`` (one detected circle)::

    q = R p_target + t = (x, y, z)            sphere centre in the image frame, metres
    f(z) = sqrt(R_s^2 - z^2)                  circle radius the pose predicts, metres
    r = [x / s_u - u,  y / s_v - v,  f(z) / s_u - rho]     (3,), PIXELS

- ``R, t``: the pose ``T_image_target`` (rotation (N, 3, 3), translation (N, 3), metres), usually a
  chain such as ``T_image_marker * T_marker_tracker * T_tracker_phantom``; the caller composes it
  and chains the pose Jacobian through the chain's Jacobians (as for us_point / us_wire).
- ``p_target`` (N, 3): the sphere centre in the target frame, metres (known or a variable).
- ``uvr`` (N, 3): detected circle centre (u = column, v = row) and radius ``rho`` in pixels
  along u (the circle is an ellipse in pixels when ``s_u != s_v``; its u semi-axis is meant).
- ``spacing`` (2,): ``(s_u, s_v)`` m/px; ``sphere_radius``: ``R_s``, metres.
- Image frame (DESIGN §2): origin at pixel (0, 0), x along columns, y along rows, z = x cross y.

Noise: ``sigmas(sigma_px, sigma_radius_px) = [sigma_px, sigma_px, sigma_radius_px]`` (px). The
whitened residual equals the length-unit form ``[s_u u - x, s_v v - y, s_u rho - f(z)] /
(sigma_px s_u, sigma_px s_v, sigma_radius_px s_u)`` (sign aside; divide each row by its
spacing); pixels keep the spacing out of the noise model while it is being estimated.

Jacobians w.r.t. the image-frame centre ``q`` and the spacing::

    J_q = dr/dq = [[1/s_u, 0, 0], [0, 1/s_v, 0], [0, 0, f'(z)/s_u]],   f'(z) = -z / f(z)
    J_spacing = [[-x / s_u^2, 0], [0, -y / s_v^2], [-f(z) / s_u^2, 0]]   (N, 3, 2)

and from them the pose Jacobian ``[q x g, g] Ad(T)`` (``factors._geometry``, right perturbation
``T Exp(xi)``) and the centre's ``J_q R`` (the centre lives in the target frame).

Beyond the poles
----------------
Where ``|z| >= R_s`` the plane misses the sphere, so a detected circle contradicts the pose; an
optimiser step (or a poor start) can still land there. ``f`` is not defined there and its slope
is infinite at ``|z| = R_s``, so for ``|z| > z_c = sqrt(R_s^2 - f_c^2)``, ``f_c =
POLE_RADIUS_FRACTION * R_s``, ``f`` is continued by its tangent at ``z_c``::

    f(z) = f_c - (z_c / f_c) (|z| - z_c)         (C1 at z_c, goes on falling, below 0 past R_s)

so the predicted radius keeps shrinking as the plane moves away and the residual grows: the cost
rises smoothly and its gradient points back towards the sphere, so LM steps back inside (a
constant residual with zero Jacobian, as for a wire parallel to the plane, would leave the solver
no direction). Circles smaller than ``f_c`` (under 2 % of the sphere radius) are seen only within
a few micrometres of a pole and are not detected in practice, so the continuation never replaces
the model of a real observation at the truth; ``inside`` (returned) says which rows are on the
sphere proper.

At ``z = 0`` (the plane through the centre) ``f'(0) = 0``: such a frame says nothing, to first
order, about ``z`` or its sign; frames cut at varied ``d`` are what make the elevation observable.

Degenerate cases
----------------
A row is ``valid = False`` when the spacing is not finite or below ``MIN_SPACING_M_PER_PX`` (then
every row is) or when any of the row's inputs is not finite. Such a row returns
``DEGENERATE_RESIDUAL`` (large, constant) and all-zero Jacobians; no NaN, no exception.
"""

from __future__ import annotations

import numpy as np

from factorcal.factors import _geometry, _gtsam

KIND = "us_sphere"
RESIDUAL_DIM = 3
#: Points of each row known in the target frame (none: the centre is a parameter).
TARGET_POINTS = ()
#: Parameters that are points of the target frame: the engine moves them into the image frame.
POINT_PARAMETERS = ("point",)
#: The tangent continuation starts where the predicted circle radius falls to this share of the
#: sphere radius (slope there z_c / f_c ~ 50: steep enough to be a wall, finite for LM).
POLE_RADIUS_FRACTION = 0.02
#: factors._geometry's (shared by the ultrasound factors)
MIN_SPACING_M_PER_PX = _geometry.MIN_SPACING_M_PER_PX
# Degenerate rows: 1000 px per component, beyond any image.
DEGENERATE_RESIDUAL = np.array([1.0e3, 1.0e3, 1.0e3])


def sigmas(sigma_px: float, sigma_radius_px: float | None = None) -> np.ndarray:
    """Noise sigmas (3,) matching ``residual``, pixels: [sigma_px, sigma_px, sigma_radius_px]
    (``sigma_radius_px`` defaults to ``sigma_px``)."""
    sigma_radius_px = sigma_px if sigma_radius_px is None else sigma_radius_px
    if not (sigma_px > 0 and sigma_radius_px > 0):
        raise ValueError(f"sigmas must be positive, got sigma_px={sigma_px}, "
                         f"sigma_radius_px={sigma_radius_px}")
    return np.array([sigma_px, sigma_px, sigma_radius_px], dtype=float)


# --- what the engine needs to know of this factor ----------------------------------------------

def group_data(obs, rows, sensor, target) -> dict:
    """Constant inputs of the rows ``rows`` of a sphere observation (SI)."""
    return {"uvr": np.column_stack([obs.uv[rows], obs.radius_px[rows]]), "uv": obs.uv[rows],
            "sphere_radius": target.radius}


def parameters(obs, sensor, target) -> dict:
    """Role -> (variable name, value when known, None when estimated)."""
    return {"spacing": (f"pixel_spacing/{obs.sensor}", sensor.pixel_spacing),
            "point": (f"points/{obs.target}", target.position)}


def noise_terms(obs) -> list:
    """(term, sigma, estimate or None) of each residual component, in residual order. The radius
    follows sigma_px (one noise component) unless the dataset gives sigma_radius_px."""
    est = getattr(obs, "estimate_sigma_px", None)
    est_r = getattr(obs, "estimate_sigma_radius_px", None)
    if est_r is None and obs.sigma_radius_px in (None, obs.sigma_px):
        return [("sigma_px", obs.sigma_px, est)] * RESIDUAL_DIM
    return [("sigma_px", obs.sigma_px, est)] * 2 + [
        ("sigma_radius_px", obs.sigma_radius_px, est_r)]


def cut_radius(z: np.ndarray, sphere_radius: float):
    """Predicted circle radius ``f(z)`` (metres) and ``df/dz``, with the tangent continuation
    beyond ``z_c`` (module docstring); also ``inside = |z| <= z_c``."""
    z = np.asarray(z, dtype=float)
    f_c = POLE_RADIUS_FRACTION * sphere_radius
    z_c = np.sqrt(sphere_radius**2 - f_c**2)
    a = np.abs(z)
    inside = a <= z_c
    a_in = np.minimum(a, z_c)  # keeps sqrt's argument >= f_c^2 on every row
    f_in = np.sqrt(sphere_radius**2 - a_in**2)
    f = np.where(inside, f_in, f_c - (z_c / f_c) * (a - z_c))
    df = np.where(inside, -z / f_in, -(z_c / f_c) * np.sign(z))
    return f, df, inside


def measure(q: dict, data: dict, params: dict, want_jacobian: bool = True):
    """Residual of the image-frame sphere centre ``q = {"point": q}`` (N, 3), see the docstring.

    Returns r (N, 3) px; ``{"point": J_q}`` (N, 3, 3) or None; ``{"spacing": (N, 3, 2)}`` (empty
    without Jacobians); valid (N,).
    """
    qp, uvr = q["point"], data["uvr"]
    sphere_radius = float(data["sphere_radius"])
    n = len(uvr)
    if not (np.isfinite(sphere_radius) and sphere_radius > 0):
        raise ValueError(f"us_sphere.residual: sphere_radius must be > 0, got {sphere_radius}")
    spacing_ok, s_u, s_v = _geometry.usable_spacing(params["spacing"])
    valid = _geometry.finite_rows(qp, uvr) & spacing_ok
    if not valid.all():  # stand-ins so the arithmetic stays warning-free; overwritten below
        qp = np.where(valid[:, None], qp, 0.0)
        uvr = np.where(valid[:, None], uvr, 0.0)
    f, df, inside = cut_radius(qp[:, 2], sphere_radius)
    r = np.column_stack([qp[:, 0] / s_u, qp[:, 1] / s_v, f / s_u]) - uvr
    r[~valid] = DEGENERATE_RESIDUAL
    if not want_jacobian:
        return r, None, {}, valid
    J_q = np.zeros((n, RESIDUAL_DIM, 3))
    J_q[:, 0, 0] = 1.0 / s_u
    J_q[:, 1, 1] = 1.0 / s_v
    J_q[:, 2, 2] = df / s_u
    J_spacing = np.zeros((n, RESIDUAL_DIM, 2))
    J_spacing[:, 0, 0] = -qp[:, 0] / s_u**2
    J_spacing[:, 1, 1] = -qp[:, 1] / s_v**2
    J_spacing[:, 2, 0] = -f / s_u**2
    J_q[~valid] = 0.0
    J_spacing[~valid] = 0.0
    return r, {"point": J_q}, {"spacing": J_spacing}, valid


# --- the numpy reference in terms of the pose ----------------------------------------------------

def residual(R: np.ndarray, t: np.ndarray, p_target: np.ndarray, uvr: np.ndarray,
             spacing: np.ndarray, sphere_radius: float):
    """US sphere residual, see the module docstring.

    Parameters
    ----------
    R : (N, 3, 3) rotation of ``T_image_target``.
    t : (N, 3) translation of ``T_image_target``, metres.
    p_target : (N, 3) the sphere centre in the target frame, metres.
    uvr : (N, 3) detected circle centre (column, row) and radius along u, pixels.
    spacing : (2,) ``(s_u, s_v)`` m/px.
    sphere_radius : ``R_s`` > 0, metres.

    Returns
    -------
    r : (N, 3) px; J_pose : (N, 3, 6); J_point : (N, 3, 3); J_spacing : (N, 3, 2);
    valid : (N,) bool; inside : (N,) bool (the plane cuts the sphere proper, see above).
    """
    R, t, p_target, uvr, spacing = (np.asarray(x, dtype=float)
                                    for x in (R, t, p_target, uvr, spacing))
    n = uvr.shape[0] if uvr.ndim == 2 else -1
    if (R.shape != (n, 3, 3) or t.shape != (n, 3) or p_target.shape != (n, 3)
            or uvr.shape != (n, 3) or spacing.shape != (2,)):
        raise ValueError("us_sphere.residual: want R (N,3,3), t (N,3), p_target (N,3), "
                         f"uvr (N,3), spacing (2,); got {R.shape}, {t.shape}, {p_target.shape}, "
                         f"{uvr.shape}, {spacing.shape}")
    R, t, q = _geometry.points_in_sensor(R, t, {"point": p_target})
    r, J_q, J_par, valid = measure(q, {"uvr": uvr, "sphere_radius": sphere_radius},
                                   {"spacing": spacing})
    J_pose = _geometry.right_from_left(_geometry.left_jacobian(q, J_q), R, t)
    J_pose[~valid] = 0.0
    inside = cut_radius(np.where(valid, q["point"][:, 2], 0.0), sphere_radius)[2]
    return r, J_pose, J_q["point"] @ R, J_par["spacing"], valid, inside & valid


def gtsam_factor(keys: dict, rows: dict, noise):
    """A ``gtsam.CustomFactor`` of these rows, for a user's own graph.

    ``keys``: ``{"pose": key of T_image_target (Pose3), "spacing": key (Vector2), "point": key
    (Point3)}``, the last two optional; ``rows``: ``{"uvr", "sphere_radius"}`` and, when they are
    not variables, ``"spacing"`` (2,) and ``"point"`` (3,) (SI); ``noise``: a gtsam noise model of
    dimension 3 N, or one pixel sigma.
    """
    return _gtsam.point_factor(measure, TARGET_POINTS, POINT_PARAMETERS, RESIDUAL_DIM, keys,
                               rows, noise)
