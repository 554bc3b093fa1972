"""Validation on held-out data: the metrics the seeds report (DESIGN.md section 8).

``validate(result, dataset)`` takes a ``factorcal-result/1`` (a path or its loaded document) and
a held-out ``factorcal-dataset/1`` with the same unknown edges, puts the result's estimates in
place of the unknowns, and computes, per observation of the dataset, the metrics that apply:

=====================  ==========================================================================
observation            metrics (entry ``kind``)
=====================  ==========================================================================
US points              ``point_reconstruction`` (seed 004): each point mapped into the target's
                       frame by the calibrated chain (``B_i X p_i``); accuracy against the known
                       point (when the dataset gives its ``position``), precision about the mean,
                       the PRE of every row
US wires               ``nwire`` (PLUS): the middle-wire 3-D reprojection error per frame and N
                       pattern (mean / std over the best 95 %) with its mean offset and the
                       scatter about it, the 2-D in-plane error per wire (length unit and
                       px), and each point's 3-D distance to its wire (point-to-wire)
camera corners         ``pose_spread`` (seed 004 hand-eye): the fixed board's pose in the frame it
                       is attached to, one PnP per view through the calibrated chain; per axis
                       mean absolute deviation and std of x, y, z and roll, pitch, yaw; and the
                       held-out reprojection RMS (px). Two cameras seeing one board in one frame
                       give a ``pose_agreement`` entry (how far their mean board poses differ).
                       The reprojection RMS is ``sqrt(mean |r|^2)`` over corners (OpenCV's RMS,
                       sqrt(2) times the per-axis RMS) through the full calibrated chain.
pointer touches        ``pointer_touch`` (seed 003): linear error of the touching tips, mean and
                       std, and the Z-axis rotation error (tangential error over the distance from
                       the workspace centre)
=====================  ==========================================================================

Beside the metrics, ``validate`` tests whether the held-out data are consistent with the
calibration at all (:func:`consistency`: the held-out residuals at the result's values against
their noise plus the calibration's own covariance, chi-square, split into a refit part that
tests the held-out noise and an offset part that tests the calibration against the held-out
data's own fit) and says so in ``warnings`` when they are not: data of another cell, a moved
setup, a noise stated far too small.

One recording validated by contiguous blocks: :func:`block_validation` (``factorcal validate
DATASET --blocks 2,4``) calibrates on each half and each quarter, scores each on the rest,
and compares the blocks' estimates by their NEES (:func:`nees_between`).

The 3-D reconstruction metrics of seed 002 need a CAD mesh, which the dataset format does not
carry: ``reconstruct_points`` and ``reconstruction_errors`` are library functions (see
``factorcal.datasets.cad`` for the mock-up and a simulated sweep).

The document ``validate`` returns (and ``factorcal validate`` writes as ``validation.yaml``)::

    format: factorcal-validation/1
    length_unit: mm            # every length below (the result's unit)
    angle_unit: deg            # every angle below
    dataset: <path>
    result: <path or null>
    metrics:                   # one entry per observation (label "sensor/target"), plus
      us/cross:                #   "target:sensorA+sensorB" entries of kind pose_agreement
        kind: point_reconstruction
        ...                    # see the metric functions for the keys; each entry repeats
        unit: mm               #   its units: unit (lengths), angle_unit, and *_px in pixels
    skipped: [{observation, reason}]
    consistency: {rows, outlier_rows, dof, chi2, chi2_per_dof, p, refit: {...}, offset: {...}}
    warnings: [...]            # the lines that call out held-out data at odds with the result

Statistics: std is the population std (1/N), as seed 004 writes it; ``rms`` the root mean
square. All metric functions below are pure numpy on SI inputs (metres, radians) and return SI;
``validate`` converts to the result's unit.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from .dataset import UNIT_SCALE
from .errors import Finding, InputError
from .frames import stream_patterns
from .lie import compose, inverse, se3_exp, se3_log, so3_log

VALIDATION_FORMAT = "factorcal-validation/1"
RESULT_FILE = "result.yaml"
VALIDATION_FILE = "validation.yaml"
#: PLUS's 3-D reprojection error statistics use the best 95 % of the (frame, N) errors.
PLUS_BEST_FRACTION = 0.95
#: Two wires of an N are parallel when the sine of their angle is below this.
PARALLEL_SIN_MAX = 1e-6
#: An N's three wires must lie in one plane (within this, metres).
ON_WIRE_TOL_M = 1e-6
#: A rotation matrix read from result.yaml may be off orthonormal by this much.
ROT_ORTHO_TOL = 1e-6


# ================================================================================================
# metric functions (pure numpy, SI)
# ================================================================================================


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    if x.size == 0:
        return {"count": 0}
    return {"count": int(x.size), "mean": float(np.mean(x)), "std": float(np.std(x)),
            "rms": float(np.sqrt(np.mean(x**2))), "max": float(np.max(x))}


def point_reconstruction(p: np.ndarray, c: np.ndarray | None = None) -> dict:
    """Seed 004's point reconstruction metrics of points ``p`` (N, 3), metres, all in one frame.

    - ``precision = || sqrt(mean_i (p_i - mean)^2) ||`` (component-wise rms, then its norm), m;
    - ``accuracy = || sqrt(mean_i (p_i - c)^2) ||`` against the known point ``c`` (3,), m (only
      when ``c`` is given);
    - ``pre``: the point reconstruction error of each row, ``|p_i - c|`` (or ``|p_i - mean|``
      without ``c``), m, with its statistics ``pre_stats``;
    - ``mean``: the mean point (3,), m; ``bias``: ``|mean - c|``, m.
    """
    p = np.asarray(p, float).reshape(-1, 3)
    mean = p.mean(axis=0)
    out = {"count": len(p), "mean": mean,
           "precision": float(np.linalg.norm(np.sqrt(np.mean((p - mean) ** 2, axis=0))))}
    ref = mean
    if c is not None:
        c = np.asarray(c, float)
        out["accuracy"] = float(np.linalg.norm(np.sqrt(np.mean((p - c) ** 2, axis=0))))
        out["bias"] = float(np.linalg.norm(mean - c))
        ref = c
    out["pre"] = np.linalg.norm(p - ref, axis=1)
    out["pre_stats"] = _stats(out["pre"])
    return out


def best_fraction_stats(errors: np.ndarray, fraction: float = PLUS_BEST_FRACTION) -> dict:
    """Mean and std (population) of the smallest ``floor(fraction * N)`` (at least one) errors,
    as PLUS reports its 3-D reprojection error; plus the count used and the count given."""
    e = np.sort(np.asarray(errors, float).reshape(-1))
    if e.size == 0:
        return {"count": 0, "used": 0}
    k = max(1, int(math.floor(fraction * e.size + 1e-9)))
    return {"count": int(e.size), "used": k, "mean": float(np.mean(e[:k])),
            "std": float(np.std(e[:k])), "fraction": float(fraction)}


def wire_inplane_errors(R, t, a, b, uv, spacing):
    """PLUS's 2-D in-plane error of each detected wire point.

    ``R, t`` (N, 3, 3), (N, 3): ``T_image_wires`` per row (m); ``a, b`` (N, 3): two points of the
    row's wire in the wires frame (m); ``uv`` (N, 2) px; ``spacing`` (2,) m/px. The wire cuts
    the image plane (z = 0) at ``q``; the error is ``q_xy - [s_u u, s_v v]``.

    Returns ``(e_len (N,) m, e_px (N,) px, valid (N,))``: the norm of that difference in metres
    and in pixels (``|q_xy / s - uv|``). Rows whose wire is parallel to the plane are invalid.
    """
    from factorcal.factors import us_wire

    r_px, _, _, ok = us_wire.residual(R, t, a, b, uv, np.asarray(spacing, float))
    e_len = np.linalg.norm(r_px * np.asarray(spacing, float), axis=1)
    return e_len, np.linalg.norm(r_px, axis=1), ok


def n_patterns(wires: np.ndarray) -> list[tuple[int, int, int]]:
    """The N patterns of a wire target (W, 2, 3): consecutive triples ``(i, i+1, i+2)`` whose
    first and last wires are parallel, the middle (diagonal) one is not, and all three lie in
    one plane (within ``ON_WIRE_TOL_M``). The diagonal need not end on the parallel wires
    (fCal 2.0's do not)."""
    out = []
    for i in range(0, len(wires) - 2, 3):
        w1, w2, w3 = wires[i], wires[i + 1], wires[i + 2]
        d1, d2, d3 = (w[1] - w[0] for w in (w1, w2, w3))
        d1, d2, d3 = (d / np.linalg.norm(d) for d in (d1, d2, d3))
        if np.linalg.norm(np.cross(d1, d3)) > PARALLEL_SIN_MAX or \
                np.linalg.norm(np.cross(d1, d2)) < PARALLEL_SIN_MAX:
            continue
        n = np.cross(d1, d2)
        n /= np.linalg.norm(n)
        if max(abs((p - w1[0]) @ n) for p in (*w2, *w3)) < ON_WIRE_TOL_M:
            out.append((i, i + 1, i + 2))
    return out


def nwire_middle_errors(uv_first, uv_mid, uv_last, spacing, pattern, R, t, *,
                        return_vectors: bool = False):
    """PLUS's 3-D reprojection error of the middle wire of one N pattern, per frame.

    ``uv_first, uv_mid, uv_last`` (N, 2) px: the detected points of the first parallel wire, of
    the diagonal, of the other parallel wire; ``spacing`` (2,) m/px; ``pattern`` (3, 2, 3): the
    three wires (first, diagonal, last) in the wires frame, m; ``R, t``: ``T_image_wires`` per
    frame. Similar triangles (seed 002 eq. 3-4): the image line crosses the N from the first
    wire to the last, so the middle point sits at the fraction ``alpha = |I_1 I_2| / |I_1 I_3|``
    (image-plane distances, metres) of the way across; the point of the diagonal that far
    across is the middle-wire position. It is mapped into the image frame and compared with the
    detected middle point ``[s_u u, s_v v, 0]``.

    Returns ``(error (N,) m, alpha (N,))``: the 3-D distance (in-plane and out-of-plane); with
    ``return_vectors`` also the error vectors ``q - [s_u u, s_v v, 0]`` (N, 3), image frame, m.
    """
    s = np.asarray(spacing, float)
    I1, I2, I3 = (np.asarray(x, float) * s for x in (uv_first, uv_mid, uv_last))
    alpha = np.linalg.norm(I2 - I1, axis=1) / np.linalg.norm(I3 - I1, axis=1)
    w1, w2, w3 = np.asarray(pattern, float)
    u = (w1[1] - w1[0]) / np.linalg.norm(w1[1] - w1[0])
    across = (w3[0] - w1[0]) - ((w3[0] - w1[0]) @ u) * u  # from wire 1 to wire 3, normal to u

    def frac(p):  # how far across the N a point is: 0 on the first wire, 1 on the last
        return (p - w1[0]) @ across / (across @ across)

    c0, c1 = frac(w2[0]), frac(w2[1])
    lam = (alpha - c0) / (c1 - c0)
    p_wires = w2[0] + lam[:, None] * (w2[1] - w2[0])
    q = np.einsum("nij,nj->ni", R, p_wires) + t
    seg = np.column_stack([I2, np.zeros(len(I2))])
    if return_vectors:
        return np.linalg.norm(q - seg, axis=1), alpha, q - seg
    return np.linalg.norm(q - seg, axis=1), alpha


def error_decomposition(vectors: np.ndarray) -> dict:
    """An error's mean offset and its scatter about it (issue 11's decomposition of PLUS's
    held-out errors): ``offset = |mean_i e_i|``, ``scatter = mean_i |e_i - mean e|`` (the mean
    distance to the mean error), ``offset_vector = mean_i e_i``; ``e`` (N, 3), any one frame
    (the image's: both figures are the same in any frame rigidly attached to it)."""
    e = np.asarray(vectors, float).reshape(-1, 3)
    if not len(e):
        return {"count": 0}
    mean = e.mean(axis=0)
    return {"count": len(e), "offset": float(np.linalg.norm(mean)),
            "scatter": float(np.mean(np.linalg.norm(e - mean, axis=1))), "offset_vector": mean}


def point_to_wire_distances(R, t, a, b, uv, spacing) -> np.ndarray:
    """The 3-D distance of each segmented wire point to its wire (PLUS's point-to-line error):
    the point ``p = [s_u u, s_v v, 0]`` in the image frame against the line through
    ``T_image_wires a`` and ``T_image_wires b``, ``|(p - a') x (b' - a')| / |b' - a'|`` (m).
    ``R, t`` (N, 3, 3), (N, 3): ``T_image_wires`` per row; ``a, b`` (N, 3) m; ``uv`` (N, 2) px;
    ``spacing`` (2,) m/px. Unlike the in-plane error it does not grow as the wire leans
    towards the image plane."""
    s = np.asarray(spacing, float)
    uv = np.asarray(uv, float)
    p = np.column_stack([s[0] * uv[:, 0], s[1] * uv[:, 1], np.zeros(len(uv))])
    a_i = np.einsum("nij,nj->ni", R, a) + t
    d = np.einsum("nij,nj->ni", R, np.asarray(b, float) - np.asarray(a, float))
    return np.linalg.norm(np.cross(p - a_i, d), axis=1) / np.linalg.norm(d, axis=1)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def pose_spread(R: np.ndarray, t: np.ndarray) -> dict:
    """Seed 004's hand-eye check: the spread of one fixed target's pose over N views.

    ``R`` (N, 3, 3), ``t`` (N, 3) m: the target's pose in a fixed frame, one per view. Per axis
    of that frame: ``mean_abs = mean_i |t_i - mean t|`` and ``std = sqrt(mean_i (t_i - mean t)^2)``
    (m), and the same for roll, pitch, yaw (rad; ``R = Rz(yaw) Ry(pitch) Rx(roll)``, each angle's
    deviation from the mean rotation's, wrapped to (-pi, pi]). Also ``rotation_rms`` (rad): rms
    angle of ``R_mean^T R_i``; ``mean_R``, ``mean_t``.
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, float)
    t = np.asarray(t, float)
    tm = t.mean(axis=0)
    dt = t - tm
    rot = Rotation.from_matrix(R)
    Rm = rot.mean()
    d = _wrap(rot.as_euler("xyz") - Rm.as_euler("xyz"))
    d = d - d.mean(axis=0)
    ang = np.linalg.norm(so3_log(np.swapaxes(Rm.as_matrix(), 0, 1) @ R), axis=1)
    return {"count": len(t), "mean_t": tm, "mean_R": Rm.as_matrix(),
            "translation_mean_abs": np.mean(np.abs(dt), axis=0),
            "translation_std": np.sqrt(np.mean(dt**2, axis=0)),
            "rpy_mean_abs": np.mean(np.abs(d), axis=0),
            "rpy_std": np.sqrt(np.mean(d**2, axis=0)),
            "rotation_rms": float(np.sqrt(np.mean(ang**2)))}


def touch_errors(p1: np.ndarray, p2: np.ndarray, centre: np.ndarray | None = None) -> dict:
    """Seed 003's robot-to-robot check: two pointer tips that touch, both in robot 1's base.

    ``p1, p2`` (N, 3) m: the tips by robot 1's chain and by robot 2's chain through the
    calibrated ``T_base1_base2``. ``linear = |p2 - p1|`` (m). The Z-axis rotation error: the
    component of ``p2 - p1`` along the tangent ``z x r / |r|``, ``r`` the tip's horizontal
    offset from the workspace centre (``centre``, default the mean of ``p1``), divided by
    ``|r|``: rad, per point; its absolute value's mean and std, and the signed mean (a
    systematic rotation about z shows as a signed mean equal to that rotation).
    """
    p1 = np.asarray(p1, float)
    p2 = np.asarray(p2, float)
    c = p1.mean(axis=0) if centre is None else np.asarray(centre, float)
    e = p2 - p1
    r = (p1 - c)[:, :2]
    rn = np.linalg.norm(r, axis=1)
    tangent = np.column_stack([-r[:, 1], r[:, 0]]) / np.where(rn > 0, rn, 1.0)[:, None]
    tang = np.sum(e[:, :2] * tangent, axis=1)
    keep = rn > 1e-9
    zrot = tang[keep] / rn[keep]
    lin = np.linalg.norm(e, axis=1)
    return {"count": len(p1), "linear": lin, "linear_mean": float(np.mean(lin)),
            "linear_std": float(np.std(lin)), "centre": c,
            "z_rotation": zrot, "z_rotation_mean": float(np.mean(np.abs(zrot))),
            "z_rotation_std": float(np.std(np.abs(zrot))),
            "z_rotation_signed_mean": float(np.mean(zrot)),
            "tangential_mean": float(np.mean(np.abs(tang)))}


def reconstruct_points(R_ref_image, t_ref_image, frame, uv, spacing) -> np.ndarray:
    """Seed 002's eq. (1): pixels to points, ``p_ref = T_ref_image(frame) [s_u u, s_v v, 0]``.

    ``R_ref_image, t_ref_image`` (F, 3, 3), (F, 3) m: the image pose of each frame (e.g.
    ``T_tracker_marker_f * T_marker_image``); ``frame`` (M,) int: the frame of each pixel;
    ``uv`` (M, 2) px; ``spacing`` (2,) m/px. Returns (M, 3) m in the reference frame.
    """
    uv = np.asarray(uv, float)
    s = np.asarray(spacing, float)
    p_img = np.column_stack([s[0] * uv[:, 0], s[1] * uv[:, 1], np.zeros(len(uv))])
    R = np.asarray(R_ref_image, float)[frame]
    return np.einsum("nij,nj->ni", R, p_img) + np.asarray(t_ref_image, float)[frame]


def reconstruction_errors(points, mesh, R_ref_mesh, t_ref_mesh, *, icp_max_distance=5e-3,
                          icp_iterations=50) -> dict:
    """Seed 002's 3-D reconstruction errors of a point cloud against a CAD mesh.

    ``points`` (M, 3) m in the reference frame (the tracker's, or the robot base's); ``mesh``
    an open3d ``TriangleMesh`` in its own frame (m); ``T_ref_mesh`` its ground-truth pose.

    - ``localization``: the distance of every point to the mesh placed at its ground-truth pose
      (the actual displacement of the cloud from the object);
    - ``representation``: the same after ICP (open3d ``registration_icp``, point-to-plane, from
      the ground-truth pose, correspondences within ``icp_max_distance``) to points sampled on
      the mesh: the error of the reconstructed size and shape, blind to any rigid offset.

    Each: ``rmse``, ``mean``, ``std`` (m) and ``count``; also ``icp_fitness``, ``icp_correction``
    (translation m and rotation rad that ICP added to the ground-truth pose).
    """
    import open3d as o3d

    R_mr, t_mr = inverse(np.asarray(R_ref_mesh, float), np.asarray(t_ref_mesh, float))
    p_mesh = np.asarray(points, float) @ R_mr.T + t_mr  # the cloud in the mesh frame, at truth
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    def dist(p):
        d = scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy().astype(float)
        return {"count": int(d.size), "rmse": float(np.sqrt(np.mean(d**2))),
                "mean": float(np.mean(d)), "std": float(np.std(d))}

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_mesh))
    n_target = max(20000, 2 * len(p_mesh))
    o3d.utility.random.seed(0)  # the same target sample every call: reproducible figures
    tgt = mesh.sample_points_uniformly(number_of_points=n_target)
    tgt.estimate_normals()
    reg = o3d.pipelines.registration.registration_icp(
        src, tgt, icp_max_distance, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=icp_iterations))
    T = np.asarray(reg.transformation)
    p_icp = p_mesh @ T[:3, :3].T + T[:3, 3]
    return {"localization": dist(p_mesh), "representation": dist(p_icp),
            "icp_fitness": float(reg.fitness),
            "icp_correction": {"translation": float(np.linalg.norm(T[:3, 3])),
                               "rotation": float(np.linalg.norm(so3_log(T[:3, :3])))}}


def validate_reconstruction(result, sweep, mesh=None, *, edge: str = "T_probe_marker_image",
                            sensor: str = "us") -> dict:
    """Seed 002's reconstruction check of a calibration ``result`` on a tracked sweep over the
    CAD mock-up (``factorcal.datasets.cad.simulate_sweep``): the cloud by eq. (1) with the
    result's ``edge`` (``T_marker_image``) and spacing of ``sensor``, then
    ``reconstruction_errors`` against the mock-up at its true pose. Lengths in the result's
    unit, angles in degrees: ``{localization: {rmse, mean, std, count}, representation: {...},
    icp_fitness, icp_correction: {translation, rotation}, unit, angle_unit}``."""
    from factorcal.datasets.cad import mockup_mesh

    if not isinstance(result, dict):
        result = load_result(result)
    scale = UNIT_SCALE[result["length_unit"]]
    M = np.asarray(result["transforms"][edge]["matrix"], float)
    s = np.asarray(result["pixel_spacing"][sensor]["value"], float) * scale
    R_ti, t_ti = compose(sweep.R_tracker_marker, sweep.t_tracker_marker, M[:3, :3],
                         M[:3, 3] * scale)
    p = reconstruct_points(R_ti, t_ti, sweep.frame, sweep.uv, s)
    e = reconstruction_errors(p, mockup_mesh() if mesh is None else mesh,
                              sweep.R_tracker_mockup, sweep.t_tracker_mockup)
    out = _convert(e, scale)
    out.update(unit=result["length_unit"], angle_unit="deg")
    return out


# ================================================================================================
# result + held-out dataset
# ================================================================================================


def load_result(path) -> dict:
    """Read a ``factorcal-result/1`` (the file or the folder holding result.yaml)."""
    import yaml

    path = Path(path)
    if path.is_dir():
        path = path / RESULT_FILE
    if not path.is_file():
        raise InputError(str(path), "file", "a result.yaml (factorcal-result/1)",
                         Finding("there is none"))
    try:
        doc = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise InputError(str(path), "YAML", "a factorcal-result/1 document",
                         Finding(" ".join(str(e).split())[:80])) from None
    if not isinstance(doc, dict) or doc.get("format") != "factorcal-result/1":
        raise InputError(str(path), "format", "'factorcal-result/1'",
                         doc.get("format") if isinstance(doc, dict) else None)
    doc["_path"] = str(path)
    return doc


class _Estimates:
    """The result's estimates in SI, keyed as the dataset needs them."""

    def __init__(self, result: dict, ds):
        self.file = result.get("_path", RESULT_FILE)
        unit = result.get("length_unit")
        if unit not in UNIT_SCALE:
            raise InputError(self.file, "length_unit", "mm or m", unit)
        self.unit, self.scale = unit, UNIT_SCALE[unit]
        transforms = result.get("transforms") or {}
        self.poses = {}  # edge index -> (R, t) m
        for e in ds.edges:
            if e.kind != "unknown":
                continue
            entry = transforms.get(e.name)
            if not isinstance(entry, dict) or "matrix" not in entry:
                raise InputError(self.file, f"transforms.{e.name}",
                                 f"the estimate of {e.name}, an unknown edge of the dataset "
                                 f"{ds.path}", Finding(
                                     "the result has none (was it calibrated on another cell?)"))
            M = np.asarray(entry["matrix"], float)
            R = M[:3, :3]
            if M.shape != (4, 4) or np.max(np.abs(R.T @ R - np.eye(3))) > ROT_ORTHO_TOL:
                raise InputError(self.file, f"transforms.{e.name}.matrix",
                                 "a 4x4 rigid transform (orthonormal rotation)")
            self.poses[e.index] = (R, M[:3, 3] * self.scale)
        self.spacing, self.intrinsics, self.points = {}, {}, {}
        for name, s in ds.sensors.items():
            if s.kind == "ultrasound":
                if s.pixel_spacing is not None:
                    self.spacing[name] = np.asarray(s.pixel_spacing, float)
                else:
                    v = (result.get("pixel_spacing") or {}).get(name)
                    if not isinstance(v, dict) or "value" not in v:
                        raise InputError(self.file, f"pixel_spacing.{name}",
                                         f"the estimated pixel spacing of sensor {name!r}",
                                         Finding("the result has none"))
                    self.spacing[name] = np.asarray(v["value"], float) * self.scale
            if s.kind == "camera":
                if s.intrinsics is not None:
                    self.intrinsics[name] = np.asarray(s.intrinsics, float)
                else:
                    k = (result.get("intrinsics") or {}).get(name)
                    if not isinstance(k, dict) or "fx" not in k:
                        raise InputError(self.file, f"intrinsics.{name}",
                                         f"the estimated intrinsics of camera {name!r}",
                                         Finding("the result has none"))
                    d = list(k.get("dist", [])) + [0.0] * 5
                    self.intrinsics[name] = np.array([k["fx"], k["fy"], k["cx"], k["cy"],
                                                      *d[:5]], float)
        #: seconds per sensor whose observations see the streams at t + dt: the dataset's
        #: declared offset, else the result's estimate (the calibration found one)
        self.time_offsets = {}
        for name, s in ds.sensors.items():
            v = (result.get("time_offsets") or {}).get(name)
            if s.time_offset is not None and not s.time_offset_unknown:
                self.time_offsets[name] = float(s.time_offset)
            elif isinstance(v, dict) and "value" in v:
                self.time_offsets[name] = float(v["value"])
            elif s.time_offset_unknown:
                raise InputError(self.file, f"time_offsets.{name}",
                                 f"the estimated time offset of sensor {name!r} (the dataset "
                                 "declares it unknown)", Finding("the result has none"))
        for name, g in ds.targets.items():
            if g.kind == "point":  # the calibrated position, if the result has one
                v = (result.get("points") or {}).get(name)
                if isinstance(v, dict) and "value" in v:
                    self.points[name] = np.asarray(v["value"], float) * self.scale


def _chain_frames(graph, chain, start: str) -> list[str]:
    """Frames visited along a chain from ``start`` (len(chain) + 1 names)."""
    frames = [start]
    for i, fwd in chain:
        e = graph.edge(i)
        frames.append(e.child if fwd else e.parent)
    return frames


def _stream_at(graph, i: int, s: np.ndarray):
    """Stream edge ``i`` interpolated on SE(3) at stream times ``s`` as the engine does:
    ``T_k Exp(alpha Log(T_k^-1 T_{k+1}))`` between the samples around each time."""
    st = graph.edge(i).stream
    k, alpha, _ = graph.bracket(i, s)
    if len(st.t) < 2:
        return np.broadcast_to(st.R[0], (len(s), 3, 3)), np.broadcast_to(st.p[0], (len(s), 3))
    xi = se3_log(*compose(*inverse(st.R[k], st.p[k]), st.R[k + 1], st.p[k + 1]))
    return compose(st.R[k], st.p[k], *se3_exp(alpha[:, None] * xi))


def _chain_pose(graph, chain, t, est: _Estimates, dt: float | None = None):
    """``T`` along ``chain`` at each time ``t`` (n,): (R (n, 3, 3), p (n, 3)), metres. With a
    sensor time offset ``dt`` (s) the streams are interpolated at ``t + dt``."""
    n = len(t)
    R = np.broadcast_to(np.eye(3), (n, 3, 3))
    p = np.zeros((n, 3))
    for i, fwd in chain:
        e = graph.edge(i)
        if e.kind == "stream" and dt is not None:
            Ri, pi = _stream_at(graph, i, np.asarray(t, float) + dt)
        elif e.kind == "stream":
            idx = graph.sample_index(i, t)
            Ri, pi = e.stream.R[idx], e.stream.p[idx]
        elif e.kind == "known":
            Ri, pi = np.broadcast_to(e.R, (n, 3, 3)), np.broadcast_to(e.p, (n, 3))
        else:  # unknown (per_sample chains are refused before)
            Ri, pi = est.poses[i]
            Ri, pi = np.broadcast_to(Ri, (n, 3, 3)), np.broadcast_to(pi, (n, 3))
        if not fwd:
            Ri, pi = inverse(Ri, pi)
        R, p = compose(R, p, Ri, pi)
    return R, p


def _row_chains(graph, obs, a: str, b: str, dt: float | None = None):
    """Split an observation's rows by the streams active at their time (covering ``t + dt``
    with a time offset); per part the row indices and the chain ``T_a_b`` (InputError when a
    row's time has no chain)."""
    active = graph.active_streams(obs.t) if dt is None else graph.covering_streams(obs.t + dt)
    if active.shape[1] == 0:
        patterns, inv = np.zeros((1, 0), bool), np.zeros(len(obs.t), int)
    else:
        patterns, inv = stream_patterns(active)
    for k, pattern in enumerate(patterns):
        rows = np.flatnonzero(inv == k)
        streams = tuple(s for s, on in zip(graph.streams, pattern) if on)
        chain = graph.chain(streams, a, b)
        if chain is None:
            raise InputError(obs.file, f"line {int(obs.line[rows[0]])}, column t",
                             f"samples of every stream joining '{a}' and '{b}' at "
                             f"t = {obs.t[rows[0]]:.6f} s", Finding("a stream has none"))
        yield rows, chain


def _uses_per_sample(graph, chain) -> bool:
    return any(graph.edge(i).kind == "per_sample" for i, _ in chain)


# --- per observation kind ------------------------------------------------------------------------


def _us_point(ds, graph, obs, est, skipped):
    sensor, target = ds.sensors[obs.sensor], ds.targets[obs.target]
    s = est.spacing[obs.sensor]
    p = np.empty((len(obs), 3))
    dt = est.time_offsets.get(obs.sensor)
    for rows, chain in _row_chains(graph, obs, target.frame, sensor.frame, dt):
        if _uses_per_sample(graph, chain):
            skipped.append((obs, "the chain to the point has a per-sample unknown"))
            return None
        R, t = _chain_pose(graph, chain, obs.t[rows], est, dt)  # T_target_image
        p[rows] = reconstruct_points(R, t, np.arange(len(rows)), obs.uv[rows], s)
    m = point_reconstruction(p, target.position)
    m["frame"] = target.frame
    m["known_point"] = target.position
    m["calibrated_point"] = est.points.get(obs.target)
    return m


def _us_wire(ds, graph, obs, est, skipped):
    sensor, target = ds.sensors[obs.sensor], ds.targets[obs.target]
    s = est.spacing[obs.sensor]
    n = len(obs)
    R = np.empty((n, 3, 3))
    t = np.empty((n, 3))
    dt = est.time_offsets.get(obs.sensor)
    for rows, chain in _row_chains(graph, obs, sensor.frame, target.frame, dt):
        if _uses_per_sample(graph, chain):
            skipped.append((obs, "the chain to the wires has a per-sample unknown"))
            return None
        R[rows], t[rows] = _chain_pose(graph, chain, obs.t[rows], est, dt)  # T_image_wires
    w = target.wires[obs.wire]
    e_len, e_px, ok = wire_inplane_errors(R, t, w[:, 0], w[:, 1], obs.uv, s)
    per_wire = {}
    for j in np.unique(obs.wire[ok]):
        sel = ok & (obs.wire == j)
        per_wire[int(j)] = {**_stats(e_len[sel]), "rms_px": float(np.sqrt(np.mean(e_px[sel]**2))),
                            "mean_px": float(np.mean(e_px[sel]))}
    d_line = point_to_wire_distances(R, t, w[:, 0], w[:, 1], obs.uv, s)
    m = {"count": n, "inplane": _stats(e_len[ok]),
         "inplane_rms_px": float(np.sqrt(np.mean(e_px[ok] ** 2))) if ok.any() else None,
         "point_to_wire": best_fraction_stats(d_line), "point_to_wire_all": _stats(d_line),
         "per_wire": per_wire}
    # PLUS 3-D error: frames where all three wires of an N were detected
    ticks = np.round(obs.t / 1e-6).astype(np.int64)
    row_of = {(int(tk), int(j)): k for k, (tk, j) in enumerate(zip(ticks, obs.wire))}
    errors, vectors, per_n = [], [], {}
    for first, diag, last in n_patterns(target.wires):
        idx = [(row_of.get((tk, first)), row_of.get((tk, diag)), row_of.get((tk, last)))
               for tk in np.unique(ticks)]
        idx = np.array([r for r in idx if None not in r], dtype=int).reshape(-1, 3)
        if not len(idx):
            continue
        e3, _, v3 = nwire_middle_errors(obs.uv[idx[:, 0]], obs.uv[idx[:, 1]],
                                        obs.uv[idx[:, 2]], s, target.wires[[first, diag, last]],
                                        R[idx[:, 1]], t[idx[:, 1]], return_vectors=True)
        per_n[f"wires {first}-{last}"] = best_fraction_stats(e3)
        errors.append(e3)
        vectors.append(v3)
    if errors:
        e3, v3 = np.concatenate(errors), np.concatenate(vectors)
        m["reprojection_3d"] = best_fraction_stats(e3)
        m["reprojection_3d_per_pattern"] = per_n
        m["reprojection_3d_all"] = _stats(e3)
        # offset and scatter of the error vectors PLUS's statistics use (the best 95 %)
        best = np.argsort(e3, kind="stable")[:m["reprojection_3d"]["used"]]
        m["reprojection_3d_decomposition"] = error_decomposition(v3[best])
    return m


def _corner(ds, graph, obs, est, skipped):
    import cv2

    from factorcal.factors import camera_corner

    sensor, target = ds.sensors[obs.sensor], ds.targets[obs.target]
    K = est.intrinsics[obs.sensor]
    Kmat = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    pts = target.board_points()
    R_rb, t_rb, reproj, ref = [], [], [], None
    dt = est.time_offsets.get(obs.sensor)
    for rows, chain in _row_chains(graph, obs, sensor.frame, target.frame, dt):
        if not chain or graph.edge(chain[-1][0]).kind not in ("unknown", "known") \
                or _uses_per_sample(graph, chain):
            skipped.append((obs, "the board is not fixed (its last edge is measured or "
                                 "per sample): no spread to measure"))
            return None
        frames = _chain_frames(graph, chain, sensor.frame)
        if ref not in (None, frames[-2]):
            skipped.append((obs, "the board is seen through different frames"))
            return None
        ref = frames[-2]
        ticks = np.round(obs.t[rows] / 1e-6).astype(np.int64)
        for tk in np.unique(ticks):
            r = rows[ticks == tk]
            if len(r) < 4:
                continue
            ok, rvec, tvec = cv2.solvePnP(pts[obs.corner[r]], obs.uv[r], Kmat, K[4:],
                                          flags=cv2.SOLVEPNP_IPPE)
            if not ok:
                continue
            rvec, tvec = cv2.solvePnPRefineLM(pts[obs.corner[r]], obs.uv[r], Kmat, K[4:],
                                              rvec, tvec)
            R_cb, t_cb = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
            tt = obs.t[r[:1]]
            R_cr, t_cr = _chain_pose(graph, chain[:-1], tt, est, dt)  # T_camera_ref
            R_rb_i, t_rb_i = compose(*inverse(R_cr[0], t_cr[0]), R_cb, t_cb)
            R_rb.append(R_rb_i)
            t_rb.append(t_rb_i)
        Rc, tc = _chain_pose(graph, chain, obs.t[rows], est, dt)  # T_camera_board, full chain
        res, _, _, valid = camera_corner.residual(Rc, tc, pts[obs.corner[rows]], obs.uv[rows], K)
        reproj.append(np.linalg.norm(res[valid], axis=1))
    if len(R_rb) < 2:
        skipped.append((obs, "fewer than two views with a board pose"))
        return None
    m = pose_spread(np.stack(R_rb), np.stack(t_rb))
    m["frame"] = ref
    e = np.concatenate(reproj)
    m["reprojection_rms_px"] = float(np.sqrt(np.mean(e**2)))  # sqrt(mean |r|^2), as OpenCV
    m["count_corners"] = int(e.size)
    return m


def _point_pair(ds, graph, obs, est, skipped):
    sensor, target = ds.sensors[obs.sensor], ds.targets[obs.target]
    c = target.position if target.position is not None else est.points.get(obs.target)
    if c is None:
        skipped.append((obs, "the touched point's position is neither given nor estimated"))
        return None
    p1 = np.empty((len(obs), 3))
    p2 = np.empty((len(obs), 3))
    ref = None
    dt = est.time_offsets.get(obs.sensor)
    for rows, chain in _row_chains(graph, obs, sensor.frame, target.frame, dt):
        if _uses_per_sample(graph, chain):
            skipped.append((obs, "the chain between the tips has a per-sample unknown"))
            return None
        frames = _chain_frames(graph, chain, sensor.frame)
        # the reference frame: where the sensor's own robot stream lands (robot 1's base)
        k = next((j + 1 for j, (i, _) in enumerate(chain) if graph.edge(i).kind == "stream"), 0)
        if ref not in (None, frames[k]):
            skipped.append((obs, "the tips are compared in different frames"))
            return None
        ref = frames[k]
        tt = obs.t[rows]
        R_sr, t_sr = _chain_pose(graph, chain[:k], tt, est, dt)  # T_sensor_ref
        R_rt, t_rt = _chain_pose(graph, chain[k:], tt, est, dt)  # T_ref_target
        R_rs, t_rs = inverse(R_sr, t_sr)
        p1[rows] = np.einsum("nij,j->ni", R_rs, sensor.tip) + t_rs
        p2[rows] = np.einsum("nij,j->ni", R_rt, c) + t_rt
    m = touch_errors(p1, p2)
    m["frame"] = ref
    return m


def _covered_rows(graph, ds, obs, est: _Estimates, skipped):
    """With a time offset, the rows whose ``t + dt`` every stream of their chain covers (the
    others are dropped, as the engine drops them, and counted under ``skipped``); without
    one, the observation as it is. None when no row is left."""
    import dataclasses

    dt = est.time_offsets.get(obs.sensor)
    if dt is None:
        return obs
    sensor, target = ds.sensors[obs.sensor], ds.targets[obs.target]
    patterns, inv = stream_patterns(graph.covering_streams(obs.t + dt))
    keep = np.zeros(len(obs), bool)
    for k, pattern in enumerate(patterns):
        streams = tuple(s for s, on in zip(graph.streams, pattern) if on)
        if graph.chain(streams, sensor.frame, target.frame) is not None:
            keep |= inv == k
    if keep.all():
        return obs
    skipped.append((obs, f"{int((~keep).sum())} of {len(obs)} rows left out: their time + "
                         f"time_offset ({dt:+.4f} s) lies outside a pose stream of their chain"))
    if not keep.any():
        return None
    n = len(obs)
    cut = {f.name: getattr(obs, f.name)[keep] for f in dataclasses.fields(obs)
           if isinstance(getattr(obs, f.name), np.ndarray) and len(getattr(obs, f.name)) == n}
    return dataclasses.replace(obs, **cut)


_HANDLERS = {"us_point": _us_point, "us_wire": _us_wire, "corner": _corner,
             "point_pair": _point_pair}


def _agreements(ds, entries: dict) -> dict:
    """Boards seen by several cameras in one frame: how far their mean poses are apart."""
    out = {}
    by_target: dict = {}
    for label, (obs, m) in entries.items():
        if obs.kind == "corner":
            by_target.setdefault((obs.target, m["frame"]), []).append((obs, m))
    for (target, frame), items in by_target.items():
        for k in range(len(items)):
            for j in range(k + 1, len(items)):
                (oa, ma), (ob, mb) = items[k], items[j]
                dR = ma["mean_R"].T @ mb["mean_R"]
                out[f"{target}:{oa.sensor}+{ob.sensor}"] = {
                    "kind": "pose_agreement", "frame": frame,
                    "translation": float(np.linalg.norm(mb["mean_t"] - ma["mean_t"])),
                    "translation_xyz": mb["mean_t"] - ma["mean_t"],
                    "rotation": float(np.linalg.norm(so3_log(dR)))}
    return out


# --- conversion to the result's units ------------------------------------------------------------

_LENGTH_KEYS = {"mean", "std", "rms", "rmse", "max", "precision", "accuracy", "bias", "pre",
                "offset", "scatter", "offset_vector",
                "known_point",
                "calibrated_point", "mean_t", "translation_mean_abs", "translation_std",
                "linear", "linear_mean", "linear_std", "centre", "tangential_mean",
                "translation", "translation_xyz"}
_ANGLE_KEYS = {"rpy_mean_abs", "rpy_std", "rotation_rms", "z_rotation", "z_rotation_mean",
               "z_rotation_std", "z_rotation_signed_mean", "rotation"}
_DROP = {"mean_R", "pre_list"}


def _convert(x, scale, key=None):
    """SI -> (length unit, deg), recursively; numpy -> plain lists and floats."""
    if isinstance(x, dict):
        return {k: _convert(v, scale, k) for k, v in x.items() if k not in _DROP}
    if x is None or isinstance(x, (str, bool)):
        return x
    if isinstance(x, (int, np.integer)) and key in ("count", "used", "count_corners"):
        return int(x)
    a = np.asarray(x, float)
    if key in _LENGTH_KEYS:
        a = a / scale
    elif key in _ANGLE_KEYS:
        a = np.degrees(a)
    a = np.round(a, 9)
    return float(a) if a.ndim == 0 else a.tolist()


def validate(result, dataset, *, quiet: bool = True, joint=None) -> dict:
    """The seeds' validation metrics of a calibration ``result`` on a held-out ``dataset``.

    ``result``: a ``factorcal-result/1`` document (dict, as ``load_result`` returns) or its
    path; ``dataset``: a loaded ``Dataset`` or its directory, with the same unknown edges
    (InputError when the result lacks one of the dataset's unknowns, its spacing or intrinsics).

    Returns the ``factorcal-validation/1`` document described in the module docstring:
    ``metrics[label]`` per observation (label ``sensor/target``), each with ``kind``
    (``point_reconstruction``, ``nwire``, ``pose_spread``, ``pointer_touch``,
    ``pose_agreement``), ``unit`` and (where angles appear) ``angle_unit``; ``skipped``;
    ``consistency`` (the chi-square tests of the held-out data against the calibration and
    its covariance, :func:`consistency`) and ``warnings`` (its lines when a test fails).
    ``joint``: ``(var_cols, joint covariance)`` of the calibration (SI, e.g.
    ``(solution.problem.var_cols, solution.joint_covariance)``) for the propagated term; by
    default the per-unknown covariances that result.yaml carries.
    Lengths are in the result's unit, angles in degrees.
    """
    from tqdm import tqdm

    from .dataset import load_dataset
    from .frames import FrameGraph

    if not isinstance(result, dict):
        result = load_result(result)
    ds = load_dataset(dataset) if isinstance(dataset, (str, Path)) else dataset
    est = _Estimates(result, ds)
    graph = FrameGraph(ds.edges)
    kinds = {"us_point": "point_reconstruction", "us_wire": "nwire", "corner": "pose_spread",
             "point_pair": "pointer_touch"}
    entries, skipped = {}, []
    # a bar only on a terminal: logs and pipes keep stderr to warnings and errors
    for obs in tqdm(ds.observations, disable=quiet or not sys.stderr.isatty(), desc="validate"):
        label = f"{obs.sensor}/{obs.target}"
        if label in entries:
            label = f"{label}#{obs.index}"
        obs = _covered_rows(graph, ds, obs, est, skipped)
        if obs is None:
            continue
        m = _HANDLERS[obs.kind](ds, graph, obs, est, skipped)
        if m is not None:
            entries[label] = (obs, {"kind": kinds[obs.kind], "file": obs.file, **m})
    metrics = {label: m for label, (_, m) in entries.items()}
    metrics.update(_agreements(ds, entries))
    doc = {"format": VALIDATION_FORMAT, "length_unit": est.unit, "angle_unit": "deg",
           "dataset": str(ds.path), "result": result.get("_path"), "metrics": {}}
    for label, m in metrics.items():
        e = _convert(m, est.scale)
        e["unit"] = est.unit
        if any(k in m for k in _ANGLE_KEYS):
            e["angle_unit"] = "deg"
        doc["metrics"][label] = e
    doc["skipped"] = [{"observation": f"{o.sensor}/{o.target}", "file": o.file, "reason": r}
                      for o, r in skipped]
    c = _consistency_of(result, ds, est, joint)
    doc["warnings"] = c.pop("warnings", [])
    doc["consistency"] = _plain(c)
    return doc


def _plain(x):
    """numpy scalars and arrays as plain Python (for YAML)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


# ================================================================================================
# consistency of the held-out data with the calibration (chi-square)
# ================================================================================================

#: Two-sided probability band of the held-out chi-square tests (solve's consistency check's).
HELD_OUT_PROBABILITY = 0.998
#: A larger share of held-out rows beyond the outlier bound is called out.
HELD_OUT_OUTLIER_SHARE_MAX = 0.05


def _result_covariance(result: dict, problem, scale: float) -> np.ndarray:
    """The calibration's covariance (SI, GTSAM order) in ``problem.var_cols`` order, from the
    blocks result.yaml carries: a transform's 6x6 ``covariance``, a spacing's, a point's,
    intrinsics' and time offset's ``std``. result.yaml holds no cross-covariance between two
    unknowns, so they are taken as uncorrelated (pass ``joint=`` to ``validate`` for the full
    matrix); the propagated term is of the order of (held-out rows / calibration rows) times
    the number of unknowns, against a chi-square of the held-out rows' dimension."""
    P = problem.n_params
    C = np.zeros((P, P))
    S = np.diag([1.0] * 3 + [scale] * 3)
    for name, v in problem.variables.items():
        sl = problem.var_cols[name]
        if v.kind == "pose":
            c = (result.get("transforms") or {}).get(name, {}).get("covariance")
            if c is not None:
                C[sl, sl] = S @ np.asarray(c, float) @ S
            continue
        sensor_or_target = str(v.ref)
        if v.kind == "spacing":
            std = np.asarray((result.get("pixel_spacing") or {}).get(sensor_or_target, {})
                             .get("std", np.zeros(2)), float) * scale
        elif v.kind == "point":
            std = np.asarray((result.get("points") or {}).get(sensor_or_target, {})
                             .get("std", np.zeros(3)), float) * scale
        elif v.kind == "intrinsics":
            d = (result.get("intrinsics") or {}).get(sensor_or_target, {}).get("std", {})
            std = np.array([d.get(k, 0.0) for k in ("fx", "fy", "cx", "cy")]
                           + (list(d.get("dist", [])) + [0.0] * 5)[:5], float)
        elif v.kind == "time_offset":
            std = np.array([(result.get("time_offsets") or {}).get(sensor_or_target, {})
                            .get("std", 0.0)], float)
        else:
            continue
        C[sl, sl] = np.diag(std**2)
    return C


def _held_out_values(problem, est: _Estimates, result: dict):
    """The result's estimates for every variable of the held-out problem (SI), and the names
    of those the result does not give (a per-sample pose, a point it did not estimate)."""
    values, lacking = {}, []
    for name, v in problem.variables.items():
        if v.kind == "pose":
            values[name] = est.poses[v.ref]
        elif v.kind == "spacing":
            values[name] = est.spacing[v.ref]
        elif v.kind == "intrinsics":
            values[name] = est.intrinsics[v.ref]
        elif v.kind == "point" and v.ref in est.points:
            values[name] = est.points[v.ref]
        elif v.kind == "time_offset" and v.ref in (result.get("time_offsets") or {}):
            values[name] = np.array([float(result["time_offsets"][v.ref]["value"])])
        else:
            lacking.append(name)
    return values, lacking


def held_out_whitened(problem, values: dict):
    """The engine's held-out residuals at fixed ``values``, whitened by the held-out data's own
    noise (the one place that uses the engine's internals, so that a new engine is adapted
    here): ``(rw (M,), Jw (M, P), z (M,), m (M,), label (M,) str, valid (M,))``.

    ``rw = L^-1 r`` and ``Jw = L^-1 J`` with ``L L^T`` each time's noise block (measurement
    noise and the stream noise of its samples, ``Problem``'s whitening, rows of weight 0
    inflated away); ``z`` the standardised size of the row each residual belongs to
    (``sqrt(sum (r / std)^2)`` over the row, std the marginal std), ``m`` that row's dimension,
    ``label`` its observation ("loop/..." for a pose loop)."""
    from .engine import ROW_DIM

    r, J, valid, Jd = problem.residuals(values, want_noise=True)  # one evaluation for all
    std = problem.noise.std(r, Jd)
    M = len(r)
    z, m_of, label = np.empty(M), np.empty(M, int), np.empty(M, dtype=object)
    for grp in problem.groups:
        m = ROW_DIM[grp.kind]
        sl = slice(grp.offset, grp.offset + grp.size)
        zr = np.sqrt(((r[sl] / std[sl]) ** 2).reshape(grp.n, m).sum(axis=1))
        z[sl], m_of[sl], label[sl] = np.repeat(zr, m), m, grp.label
    rw, Jw = problem.noise.whiten(r, J, Jd)
    return rw, Jw, z, m_of, label, valid


def consistency(problem, values: dict, cov_cal: np.ndarray) -> dict:
    """Chi-square tests of held-out residuals against the calibration and its covariance.

    The held-out residuals at the calibration's values, ``r``, are under a correct model
    ``N(0, Sigma_n + J Sigma_cal J^T)``: ``Sigma_n`` the held-out data's own noise
    (measurement and stream, per time block), ``J Sigma_cal J^T`` the calibration's covariance
    propagated to the prediction (first order). Rows beyond the outlier bound of the stated
    noise (``factorcal.robust.outlier_bound``, the fit's own) are left out and counted. With
    ``rw = L^-1 r``, ``Jw = L^-1 J`` (``L L^T = Sigma_n``) and ``A = Jw Sigma_cal^(1/2)``:

    - ``total = r^T (Sigma_n + J Sigma_cal J^T)^-1 r = |rw|^2 - b^T (I + A^T A)^-1 b``,
      ``b = A^T rw`` (Woodbury), chi-square with ``dof`` = the inlier residuals' dimension;
    - it splits exactly into ``refit = min_d |rw + Jw d|^2`` (the held-out data's own fit of
      the unknowns, one Gauss-Newton step from the calibration: chi-square with ``dof -
      rank(Jw)``, a test of the held-out noise) and ``offset = total - refit = d^T (H^-1 +
      Sigma_cal)^-1 d`` (``H = Jw^T Jw``, ``d`` that step): the calibration against the
      held-out data's own estimate, a NEES with ``rank(Jw)`` dof, the test that a calibration
      off by more than its sigma (another cell, a moved setup) fails first.

    Returns ``{rows, outlier_rows, outlier_share, dof, chi2, chi2_per_dof, p, refit: {chi2,
    dof, chi2_per_dof, p}, offset: {chi2, dof, p, p_noise_scaled}, band_per_dof, per_observation:
    {label: {rows, outlier_rows}}}``; ``p`` upper-tail probabilities; ``p_noise_scaled`` the
    offset test with both covariances scaled by the refit's chi2/dof where it exceeds 1 (can
    the disagreement be the noise being understated, as the held-out residuals show it?)."""
    from .distributions import chi2 as chi2_dist, mean_chi2_band
    from .robust import outlier_bound

    rw, Jw, z, m_of, label, valid = held_out_whitened(problem, values)
    rows_of = {}  # per observation: dims, rows, outlier rows
    keep = valid.copy()
    for lab in dict.fromkeys(label):
        sel = label == lab
        m = int(m_of[sel][0])
        n_rows = int(sel.sum()) // m
        bad = sel & (z > outlier_bound(m, n_rows))
        keep &= ~bad
        rows_of[str(lab)] = {"rows": n_rows, "outlier_rows": int(bad.sum()) // m}
    if not keep.all():  # outliers and invalid rows: whitened again without them
        problem.noise.weights = keep.astype(float)
        rw, Jw, *_ = held_out_whitened(problem, values)
        problem.noise.weights = np.ones(problem.n_residuals)
    rw, Jw = rw[keep], Jw[keep]
    rows = sum(v["rows"] for v in rows_of.values())
    n_out = sum(v["outlier_rows"] for v in rows_of.values())
    out = {"rows": rows, "outlier_rows": n_out, "outlier_share": n_out / max(rows, 1),
           "per_observation": rows_of}
    dof = int(keep.sum())
    if dof == 0:
        out.update(dof=0)
        return out
    lam, V = np.linalg.eigh((cov_cal + cov_cal.T) / 2)
    A = Jw @ (V * np.sqrt(np.clip(lam, 0.0, None)))
    b = A.T @ rw
    total = float(rw @ rw - b @ np.linalg.solve(np.eye(len(b)) + A.T @ A, b))
    step, *_ = np.linalg.lstsq(Jw, -rw, rcond=None)
    refit = float(np.sum((rw + Jw @ step) ** 2))
    rank = int(np.linalg.matrix_rank(Jw)) if Jw.size else 0
    offset = max(total - refit, 0.0)
    dof_refit = dof - rank
    # chi^2 / dof is the mean of dof unit-variance squares
    out.update(dof=dof, chi2=total, chi2_per_dof=total / dof, p=float(chi2_dist.sf(total, dof)),
               band_per_dof=[float(x) for x in mean_chi2_band(1, dof, HELD_OUT_PROBABILITY)])
    scale2 = refit / dof_refit if dof_refit > 0 else 1.0
    out["refit"] = {"chi2": refit, "dof": dof_refit,
                    "chi2_per_dof": scale2 if dof_refit > 0 else None,
                    "p": float(chi2_dist.sf(refit, dof_refit)) if dof_refit > 0 else None}
    if dof_refit > 0:
        out["refit"]["band_per_dof"] = [float(x) for x in mean_chi2_band(
            1, dof_refit, HELD_OUT_PROBABILITY)]
    out["offset"] = {"chi2": offset, "dof": rank,
                     "p": float(chi2_dist.sf(offset, rank)) if rank else None,
                     "p_noise_scaled": float(chi2_dist.sf(offset / max(scale2, 1.0), rank))
                     if rank else None}
    return out


def consistency_warnings(c: dict, fit_chi2_per_dof: float | None = None) -> list[str]:
    """The lines that call out held-out data inconsistent with the calibration (empty when the
    tests pass): the offset test, the held-out noise, the share of outlier rows."""
    tail = (1 - HELD_OUT_PROBABILITY) / 2
    out = []
    if c.get("outlier_share", 0.0) > HELD_OUT_OUTLIER_SHARE_MAX:
        worst = max(c["per_observation"].items(), key=lambda kv: kv[1]["outlier_rows"])
        out.append(f"held-out data: {c['outlier_rows']} of {c['rows']} rows "
                   f"({100 * c['outlier_share']:.0f} %) are beyond the outlier bound of the "
                   f"stated noise at this calibration (most in {worst[0]}): data of another "
                   "cell, a moved setup, or a noise stated far too small")
    if c.get("dof", 0) == 0:
        return out
    off = c["offset"]
    if off["p"] is not None and off["p"] < tail:
        scaled = off["p_noise_scaled"]
        why = ("even with the noise scaled to what the held-out residuals show: another cell, "
               "a moved setup or a calibration whose sigma are too small"
               if scaled < tail else "as far as the held-out noise shows, the stated noise is "
               "too small, so the calibration's sigma are too")
        out.append(f"held-out data disagree with the calibration beyond its sigma: offset "
                   f"chi2 {off['chi2']:.1f} on {off['dof']} dof (p = {off['p']:.2g}; with the "
                   f"noise scaled p = {scaled:.2g}), {why}")
    ref = c["refit"]
    if ref.get("chi2_per_dof") is not None:
        lo, hi = ref["band_per_dof"]
        q = ref["chi2_per_dof"]
        if not lo <= q <= hi:
            own = (f"; the calibration's own fit had chi2/dof {fit_chi2_per_dof:.2f}"
                   if fit_chi2_per_dof is not None else "")
            out.append(f"held-out residuals are {np.sqrt(q):.2f}x their stated noise (chi2/dof "
                       f"{q:.2f}, expected {lo:.2f}-{hi:.2f}{own}): the held-out noise is "
                       + ("understated" if q > hi else "overstated"))
    return out


def _noise_from_result(problem, result: dict) -> None:
    """Noise levels the held-out data leave to estimation (``estimate``) take the values the
    calibration estimated for the same level (result.yaml ``noise:``, matched by the label of
    the level: its file and part): a held-out block is the same recording, and a start value
    would judge it against a guess. Stated levels stay as the held-out data state them."""
    from .dataset import UNIT_SCALE

    per = {"px": 1.0, "deg": math.pi / 180.0}
    per.update(UNIT_SCALE)
    found = {e["source"]: e for e in result.get("noise") or [] if e.get("estimated")}
    for c in problem.noise.components:
        e = found.get(c.label)
        if c.estimate is not None and e is not None and e.get("unit") in per:
            problem.noise.set_sigma(c, float(e["value"]) * per[e["unit"]])


def _consistency_of(result: dict, ds, est: _Estimates, joint) -> dict:
    """``consistency`` of a held-out dataset at a result, or ``{"skipped": reason}``."""
    from .engine import Problem

    try:
        problem = Problem(ds)
    except InputError as err:
        return {"skipped": f"the held-out data do not form a problem: {err}"}
    _noise_from_result(problem, result)
    values, lacking = _held_out_values(problem, est, result)
    if lacking:
        return {"skipped": f"the result gives no value of {', '.join(lacking[:3])}"
                           + (" ..." if len(lacking) > 3 else "")}
    if joint is not None:  # (var_cols, joint covariance) of the calibration's own problem
        cols, full = joint
        C = np.zeros((problem.n_params, problem.n_params))
        names = [n for n in problem.variables if n in cols]
        idx = np.concatenate([np.arange(problem.n_params)[problem.var_cols[n]] for n in names])
        src = np.concatenate([np.arange(full.shape[0])[cols[n]] for n in names])
        C[np.ix_(idx, idx)] = full[np.ix_(src, src)]
    else:
        C = _result_covariance(result, problem, est.scale)
    c = consistency(problem, values, C)
    fit = result.get("fit") or {}
    fit_q = fit["chi2"] / fit["dof"] if fit.get("dof") else None
    c["calibration_chi2_per_dof"] = fit_q
    c["covariance"] = "joint" if joint is not None else "per unknown (result.yaml)"
    c["warnings"] = consistency_warnings(c, fit_q)
    return c


# ================================================================================================
# table, file, CLI
# ================================================================================================


def _fmt(x, digits=3):
    if isinstance(x, list):
        return "[" + ", ".join(_fmt(v, digits) for v in x) + "]"
    return f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def table_rows(doc: dict) -> list[tuple[str, str, str, str]]:
    """(observation, metric, value, unit) rows of the headline figures of a validation doc."""
    u, a = doc["length_unit"], doc["angle_unit"]
    rows = []
    for label, m in doc["metrics"].items():
        k = m["kind"]
        if k == "point_reconstruction":
            if "accuracy" in m:
                rows.append((label, "accuracy ‖rms(BXp − c)‖", _fmt(m["accuracy"]), u))
            rows.append((label, "precision ‖rms(BXp − mean)‖", _fmt(m["precision"]), u))
            ps = m["pre_stats"]
            rows.append((label, f"PRE mean ± std (n={ps['count']})",
                         f"{_fmt(ps['mean'])} ± {_fmt(ps['std'])}", u))
        elif k == "nwire":
            if "reprojection_3d" in m:
                r = m["reprojection_3d"]
                rows.append((label, f"3-D middle-wire error, best 95 % (n={r['used']})",
                             f"{_fmt(r['mean'])} ± {_fmt(r['std'])}", u))
                dec = m.get("reprojection_3d_decomposition") or {}
                if "offset" in dec:
                    rows.append((label, "3-D error: mean offset / scatter about it (mean "
                                 "distance to the mean error)",
                                 f"{_fmt(dec['offset'])} / {_fmt(dec['scatter'])}", u))
            if "point_to_wire" in m:
                r = m["point_to_wire"]
                rows.append((label, f"point-to-wire distance, best 95 % (n={r['used']})",
                             f"{_fmt(r['mean'])} ± {_fmt(r['std'])}", u))
            rows.append((label, "2-D in-plane error mean ± std",
                         f"{_fmt(m['inplane']['mean'])} ± {_fmt(m['inplane']['std'])}", u))
            if m.get("inplane_rms_px") is not None:
                rows.append((label, "2-D in-plane error rms", _fmt(m["inplane_rms_px"]), "px"))
        elif k == "pose_spread":
            rows.append((label, f"board in {m['frame']}: mean abs dev x, y, z (n={m['count']})",
                         _fmt(m["translation_mean_abs"]), u))
            rows.append((label, "std x, y, z", _fmt(m["translation_std"]), u))
            rows.append((label, "mean abs dev roll, pitch, yaw", _fmt(m["rpy_mean_abs"]), a))
            rows.append((label, "std roll, pitch, yaw", _fmt(m["rpy_std"]), a))
            rows.append((label, "held-out reprojection rms", _fmt(m["reprojection_rms_px"]), "px"))
        elif k == "pointer_touch":
            rows.append((label, f"linear error mean ± std (n={m['count']})",
                         f"{_fmt(m['linear_mean'])} ± {_fmt(m['linear_std'])}", u))
            rows.append((label, "Z-axis rotation error mean ± std",
                         f"{_fmt(m['z_rotation_mean'])} ± {_fmt(m['z_rotation_std'])}", a))
        elif k == "pose_agreement":
            rows.append((label, f"mean board poses apart ({m['frame']})",
                         f"{_fmt(m['translation'])} / {_fmt(m['rotation'])}", f"{u} / {a}"))
    return rows


def markdown_table(doc: dict) -> str:
    """The headline figures as a Markdown table (what ``factorcal validate`` prints)."""
    lines = ["| observation | metric | value | unit |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in table_rows(doc)]
    for s in doc.get("skipped", []):
        lines.append(f"| {s['observation']} | skipped: {s['reason']} | | |")
    c = doc.get("consistency") or {}
    if c.get("dof"):
        lo, hi = c["band_per_dof"]
        lines.append(f"| held-out data | chi2/dof at the calibration (dof {c['dof']}) "
                     f"[{100 * HELD_OUT_PROBABILITY:.1f} % band] | {c['chi2_per_dof']:.3f} "
                     f"[{lo:.3f}, {hi:.3f}], p = {c['p']:.2g} | |")
        o = c["offset"]
        if o["dof"]:
            lines.append(f"| held-out data | calibration against the held-out fit: offset "
                         f"chi2 (dof {o['dof']}) | {o['chi2']:.2f}, p = {o['p']:.2g} | |")
    if "rows" in c:
        lines.append(f"| held-out data | rows beyond the outlier bound | {c['outlier_rows']} "
                     f"of {c['rows']} | |")
    elif c.get("skipped"):
        lines.append(f"| held-out data | chi-square tests skipped: {c['skipped']} | | |")
    return "\n".join(lines)


def write_validation(doc: dict, path) -> Path:
    from .files import write_atomic
    from .result import dump_yaml

    path = Path(path)
    write_atomic(path, dump_yaml(doc))
    return path


def add_parser(subparsers) -> None:
    v = subparsers.add_parser(
        "validate", help="the seeds' validation metrics of a result on held-out data "
        "(writes validation.yaml), or with --blocks a validation of one recording by "
        "contiguous blocks", usage="factorcal validate RESULT_DIR DATASET [--out FILE]\n"
        "       factorcal validate DATASET --blocks K[,K...] [--out DIR]")
    v.add_argument("paths", type=Path, nargs="+", metavar="PATH",
                   help="RESULT_DIR (folder holding result.yaml, or the file) and the held-out "
                   "DATASET with the same unknown edges; with --blocks the one DATASET")
    v.add_argument("--blocks", metavar="K[,K...]", help="cut DATASET into K contiguous blocks "
                   "(each K given, e.g. 2,4), calibrate on each, score it on the others, and "
                   "compare the blocks' estimates (NEES between blocks)")
    v.add_argument("--robust", default="trim", choices=("trim", "huber", "cauchy", "none"),
                   help="with --blocks: the robust kernel of the block calibrations")
    v.add_argument("--out", type=Path, help="output file (default RESULT_DIR/validation.yaml); "
                   "with --blocks the output folder (default ./factorcal-blocks)")
    v.add_argument("--quiet", action="store_true", help="nothing on stdout (warnings and "
                   "errors still on stderr)")


def _paths_given(paths) -> str:
    return f"{len(paths)} path{'s were' if len(paths) != 1 else ' was'} given"


def _block_counts(text: str) -> list[int]:
    try:
        ks = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        ks = []
    if not ks or any(k < 2 for k in ks):
        raise InputError("command line", "--blocks", "block counts K >= 2, e.g. 2 or 2,4",
                         text)
    return ks


def run(args) -> int:
    if args.blocks is not None:
        return _run_blocks(args)
    if len(args.paths) != 2:
        raise InputError("command line", "validate", "RESULT_DIR DATASET (or DATASET "
                         "--blocks K)", Finding(_paths_given(args.paths)))
    result_dir, dataset = args.paths
    result = load_result(result_dir)
    doc = validate(result, dataset, quiet=args.quiet)
    out = args.out or Path(result["_path"]).parent / VALIDATION_FILE
    if not args.quiet:
        print(markdown_table(doc))
    for line in doc["warnings"]:
        print(f"warning: {line}", file=sys.stderr)
    print(f"validation: {write_validation(doc, out)}")
    return 0


def _run_blocks(args) -> int:
    from .files import OutputFolder, atomic_dir

    ks = _block_counts(args.blocks)
    if len(args.paths) != 1:
        raise InputError("command line", "validate --blocks", "one DATASET (the recording "
                         "to cut)", Finding(_paths_given(args.paths)))
    out = args.out or Path("factorcal-blocks")
    if out.exists() and not out.is_dir():
        raise InputError(str(out), "--out", "a folder to write to", Finding("a file"))
    # the folder is replaced whole: refuse one holding anything a block validation did not write
    OutputFolder(out, patterns=("k[0-9]*", "detected", BLOCK_VALIDATION_FILE),
                 marker=BLOCK_VALIDATION_FILE).check()
    with atomic_dir(out) as tmp:
        doc = block_validation(args.paths[0], tmp, ks, {"robust": args.robust},
                               quiet=args.quiet)
        write_validation(doc, tmp / BLOCK_VALIDATION_FILE)
    if not args.quiet:
        print("\n".join(block_tables(doc)))
    for sp in doc["splits"]:
        for c in sp["calibrations"]:
            for line in c.get("warnings", []):
                print(f"warning: {sp['blocks']} blocks, calibrated on block {c['block']}: "
                      f"{line}", file=sys.stderr)
        for name, n in sp["nees_between_blocks"].items():
            if not n["inside"]:
                print(f"warning: {sp['blocks']} blocks: NEES of {name} between blocks "
                      f"{n['mean']:.2f}, outside its 99 % band [{n['band'][0]:.2f}, "
                      f"{n['band'][1]:.2f}]: its sigma do not cover what another part of the "
                      "recording shows", file=sys.stderr)
    print(f"block validation: {out / BLOCK_VALIDATION_FILE}")
    return 0


# ================================================================================================
# held-out split and the seeds' twins
# ================================================================================================


def flat_metrics(doc: dict) -> dict:
    """The figures of a ``factorcal-validation/1`` document as the report's flat table:
    ``{"<label> <figure>": {"value", "unit", "std"?, "per_sample"?}}``. Every scalar figure
    (``precision``, ``accuracy``, ``inplane_rms_px``, ...) and the mean of every statistics
    block (``pre_stats``, ``inplane``, ``reprojection_3d``, ...) becomes one row; a block's
    per-sample values, where the entry carries them (``pre`` for ``pre_stats``), come along."""
    out = {}
    for label, m in (doc.get("metrics") or {}).items():
        unit = m.get("unit", doc.get("length_unit", ""))
        for key, v in m.items():
            if key in ("kind", "file", "count", "unit", "angle_unit", "frame") or key.endswith(
                    "_unit"):
                continue
            row_unit = "px" if key.endswith("_px") else (
                m.get("angle_unit", "deg") if "deg" in key or "rotation" in key else unit)
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                out[f"{label} {key}"] = {"value": float(v), "unit": row_unit}
            elif isinstance(v, dict) and isinstance(v.get("mean"), (int, float)):
                row = {"value": float(v["mean"]), "unit": row_unit}
                if isinstance(v.get("std"), (int, float)):
                    row["std"] = float(v["std"])
                samples = m.get(key[: -len("_stats")]) if key.endswith("_stats") else None
                if isinstance(samples, list) and samples and all(
                        isinstance(x, (int, float)) for x in samples):
                    row["per_sample"] = [float(x) for x in samples]
                out[f"{label} {key} mean"] = row
    return out


def keep_observations(dataset_dir, out_dir, files) -> Path:
    """A copy of a dataset with only the observations whose CSV is in ``files`` (the streams,
    transforms, sensors and targets unchanged): calibration data and held-out data of one
    recording that differ in what they observe (boards to calibrate, tips to validate)."""
    import shutil

    import yaml

    src, out = Path(dataset_dir), Path(out_dir)
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(src, out)
    doc = yaml.safe_load((out / "dataset.yaml").read_text())
    doc["observations"] = [o for o in doc["observations"] if o["file"] in set(files)]
    (out / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def dual_robot_touch_comparison(seeds, workdir, touches: int = 25) -> dict:
    """Seed 003's validation on its twin: the dual-robot cell calibrated from the board views
    alone, by factorcal's joint graph and by seed 003's sequential recipe (two Tsai hand-eyes,
    then b1Hb2 = b1Hw * b2Hw^-1), each scored on the held-out touching pointer tips (linear
    error, Z-axis rotation error). Returns per method the per-seed figures and their means."""
    from factorcal.datasets.rigs import simulate

    from .baselines import dual_robot_sequential
    from .dataset import load_dataset
    from .result import write_result
    from .solve import calibrate

    out: dict = {"factorcal joint": [], "seed 003 sequential (Tsai)": []}
    for seed in seeds:
        d = simulate("dual_robot", Path(workdir) / f"dr_{seed}", seed=seed, touches=touches)
        calib = keep_observations(d, Path(workdir) / f"dr_{seed}_boards",
                                  ["corners1.csv", "corners2.csv"])
        held = keep_observations(d, Path(workdir) / f"dr_{seed}_touches", ["touches.csv"])
        res_dir = Path(workdir) / f"dr_{seed}_result"
        write_result(calibrate(calib), res_dir)
        joint = load_result(res_dir)
        seq = load_result(res_dir)  # the same document with the sequential estimates in it
        scale = UNIT_SCALE[seq["length_unit"]]
        for name, M in dual_robot_sequential(load_dataset(calib)).items():
            if name in seq["transforms"]:
                M = np.array(M, float)
                M[:3, 3] /= scale
                seq["transforms"][name] = {**seq["transforms"][name], "matrix": M.tolist(),
                                           "translation": M[:3, 3].tolist()}
        for method, doc in (("factorcal joint", joint), ("seed 003 sequential (Tsai)", seq)):
            m = next(x for x in validate(doc, held)["metrics"].values()
                     if x["kind"] == "pointer_touch")
            out[method].append({k: m[k] for k in ("linear_mean", "linear_std",
                                                  "z_rotation_mean", "z_rotation_std")})
    summary = {}
    for method, rows in out.items():
        summary[method] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        summary[method]["seeds"] = len(rows)
    return {"per_seed": out, "mean": summary, "unit": "mm", "angle_unit": "deg"}


def holdout_split(dataset_dir, calib_dir, valid_dir, every: int = 4) -> tuple[Path, Path]:
    """Split a dataset into a calibration set and an interleaved held-out set: every
    ``every``-th distinct time (of all streams and observations) goes to ``valid_dir``, the
    rest to ``calib_dir``; dataset.yaml (less ``images:`` once there are observations) and
    truth.yaml are copied. Rows are filtered in every CSV by their ``t``.

    Kept for the metric tests on simulated rigs (their noise is independent from frame to
    frame, so an interleaved set is as good as any there) and for the bench's former even/odd
    PLUS figures. On a real recording it flatters any fit: neighbouring frames share motion,
    tracker error and probe contact, so each held-out frame has near-copies among the
    calibration frames (issue 11: PLUS fCal 1.2 scored 1.14 mm on even/odd frames, 1.73 mm on
    a separate recording). The honest held-out set of one recording is a contiguous block:
    ``factorcal.split.split_blocks`` and :func:`block_validation`."""
    import csv
    import shutil

    import yaml

    src = Path(dataset_dir)
    doc = yaml.safe_load((src / "dataset.yaml").read_text())
    files = [e["stream"] for e in doc["transforms"] if "stream" in e]
    files += [o["file"] for o in doc.get("observations", [])]
    tables = {}
    for f in files:
        with open(src / f, newline="") as fh:
            rows = list(csv.reader(fh))
        tables[f] = (rows[0], rows[1:])
    ticks = set()
    for header, rows in tables.values():
        k = header.index("t")
        ticks |= {round(float(r[k]) / 1e-6) for r in rows}
    held = set(sorted(ticks)[::every])
    outs = []
    for out, keep in ((Path(calib_dir), lambda tk: tk not in held),
                      (Path(valid_dir), lambda tk: tk in held)):
        out.mkdir(parents=True, exist_ok=True)
        if (src / "truth.yaml").is_file():
            shutil.copy(src / "truth.yaml", out / "truth.yaml")
        # the raw images stay behind: both parts carry the observations segmented from them
        (out / "dataset.yaml").write_text(yaml.safe_dump(
            {k: v for k, v in doc.items() if not (k == "images" and doc.get("observations"))},
            sort_keys=False))
        for f, (header, rows) in tables.items():
            k = header.index("t")
            with open(out / f, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(header)
                w.writerows(r for r in rows if keep(round(float(r[k]) / 1e-6)))
        outs.append(out)
    return outs[0], outs[1]


# ================================================================================================
# block validation: calibrate on contiguous blocks, score on the rest, NEES between blocks
# ================================================================================================

BLOCK_VALIDATION_FORMAT = "factorcal-block-validation/1"
BLOCK_VALIDATION_FILE = "block_validation.yaml"
#: Two-sided probability of the band of the NEES between blocks (montecarlo's NEES band).
NEES_BETWEEN_PROBABILITY = 0.99
#: Variables compared between blocks (per-sample poses are nuisances of one block).
_COMPARED_KINDS = ("pose", "spacing", "intrinsics", "point", "time_offset")


def tangent_difference(kind: str, x_a, x_b) -> np.ndarray:
    """``x_b`` relative to ``x_a`` in the tangent at ``x_a`` (SI): for a pose ``e`` with
    ``T_b = T_a Exp(e)`` (GTSAM order, rad and m; the covariance convention of result.yaml),
    else ``x_b - x_a``."""
    if kind == "pose":
        from .montecarlo import pose_error

        M = np.eye(4)
        M[:3, :3], M[:3, 3] = x_b
        return np.asarray(pose_error(x_a[0], x_a[1], M), float)
    return np.asarray(x_b, float).reshape(-1) - np.asarray(x_a, float).reshape(-1)


def nees_between(kind: str, values: list, covariances: list,
                 probability: float = NEES_BETWEEN_PROBABILITY) -> dict:
    """NEES between the estimates of one unknown from K disjoint blocks.

    For two blocks ``(x_a - x_b)^T (C_a + C_b)^-1 (x_a - x_b)``: chi-square with ``d`` dof
    (6 for a pose) when both covariances are honest, since the blocks' noise is independent.
    For K blocks the same test pooled, the homogeneity statistic about the weighted mean,
    ``q = sum_j (e_j - e_bar)^T C_j^-1 (e_j - e_bar)``, ``e_j`` each estimate in the tangent at
    the first, ``e_bar = (sum C_j^-1)^-1 sum C_j^-1 e_j``: chi-square with ``(K - 1) d`` dof,
    and for K = 2 exactly the pairwise formula. ``mean = q / (K - 1)`` is expected ``d``; its
    band is ``chi2.ppf([tail, 1 - tail], (K - 1) d) / (K - 1)``. Also each pair of
    neighbouring blocks' own NEES. First order (the blocks' differences are small against
    the curvature of SE(3))."""
    from .distributions import mean_chi2_band

    e = [tangent_difference(kind, values[0], v) for v in values]
    W = [np.linalg.inv(C) for C in covariances]
    e_bar = np.linalg.solve(sum(W), sum(w @ x for w, x in zip(W, e)))
    q = float(sum((x - e_bar) @ w @ (x - e_bar) for w, x in zip(W, e)))
    K, d = len(values), len(e[0])
    band = [float(x) for x in mean_chi2_band(d, K - 1, probability)]  # the mean of K - 1 NEES
    pairs = []
    for j in range(K - 1):
        x = tangent_difference(kind, values[j], values[j + 1])
        pairs.append(float(x @ np.linalg.solve(covariances[j] + covariances[j + 1], x)))
    return {"dof": d, "blocks": K, "chi2": q, "mean": q / (K - 1), "band": band,
            "inside": band[0] <= q / (K - 1) <= band[1], "adjacent_pairs": pairs}


def _headline(label: str, m: dict) -> str:
    """The one or two figures of a metric entry that the block table shows."""
    u = m.get("unit", "")
    k = m["kind"]
    if k == "nwire":
        parts = []
        if "reprojection_3d" in m:
            parts.append(f"3-D middle-wire {_fmt(m['reprojection_3d']['mean'])} {u}")
            dec = m.get("reprojection_3d_decomposition", {})
            if "offset" in dec:
                parts.append(f"offset {_fmt(dec['offset'])}, scatter {_fmt(dec['scatter'])}")
        parts.append(f"point-to-wire {_fmt(m['point_to_wire']['mean'])} {u}")
        return "; ".join(parts)
    if k == "point_reconstruction":
        acc = f"accuracy {_fmt(m['accuracy'])} {u}; " if "accuracy" in m else ""
        return f"{acc}precision {_fmt(m['precision'])} {u}"
    if k == "pose_spread":
        return (f"board std {_fmt(float(np.linalg.norm(m['translation_std'])))} {u}; "
                f"reprojection {_fmt(m['reprojection_rms_px'])} px")
    if k == "pointer_touch":
        return f"linear {_fmt(m['linear_mean'])} {u}"
    if k == "pose_agreement":
        return f"boards apart {_fmt(m['translation'])} {u}"
    return ""


def block_validation(dataset_dir, workdir, blocks=(2, 4), calibrate_kwargs=None, *,
                     quiet: bool = True) -> dict:
    """Validation of one recording by contiguous blocks (issue 11): for each K in ``blocks``
    the recording is cut into K blocks of equal observation count (``factorcal.split``), a
    calibration is solved on each block, and each is scored on held-out data by
    :func:`validate` (the seeds' metrics, PLUS's for N-wires, and the chi-square tests of
    :func:`consistency`); the blocks' estimates of every unknown are compared by
    :func:`nees_between`.

    Held-out set: for K = 2 the other half (first half against the second and the other way
    round); for K > 2 the other K - 1 blocks together (``block2+3+4`` for block 1). Not just
    the next block: every frame the calibration did not see is scored, near and far in time
    alike, so a slow drift over the recording shows; the held-out set is larger than the
    calibration set, so its figures are steadier; and no partner block is chosen.

    ``workdir`` receives ``k<K>/blocks/`` (the block datasets) and ``k<K>/result_block<j>/``
    (each calibration's result.yaml), and ``detected/`` when observations had to be detected
    from the dataset's images first. ``calibrate_kwargs`` go to ``solve.calibrate`` (e.g.
    ``{"robust": "huber"}``). A block whose calibration is refused (too little data in it)
    is reported with its error line and left out of the NEES.

    Returns a ``factorcal-block-validation/1`` document: ``splits``, one per K, each with
    ``times`` (first and last observation time of each block, s), ``calibrations`` (per block:
    ``block``, ``held_out``, ``result`` (path relative to ``workdir``), ``metrics``,
    ``consistency``, ``warnings``) and ``nees_between_blocks`` (per unknown); paths relative
    to ``workdir``, lengths in the dataset's unit, angles in degrees."""
    from .dataset import load_dataset
    from .result import write_result
    from .solve import calibrate
    from .split import detected, split_blocks

    from tqdm import tqdm

    workdir = Path(workdir)
    kw = dict(calibrate_kwargs or {})
    doc = {"format": BLOCK_VALIDATION_FORMAT, "dataset": str(dataset_dir), "length_unit": None,
           "angle_unit": "deg", "splits": []}
    # observations still to detect from the images: once, not once per split
    dataset_dir = detected(Path(dataset_dir), workdir / "detected")
    bar = tqdm(total=sum(blocks), desc="block calibrations", leave=False,
               disable=quiet or not sys.stderr.isatty())
    for K in blocks:
        base = workdir / f"k{K}"
        paths = split_blocks(dataset_dir, K, base / "blocks", complements=K > 2)
        block_dirs, rest = paths[:K], paths[K:] if K > 2 else paths[:K][::-1]
        split = {"blocks": K, "times": [], "calibrations": [], "nees_between_blocks": {}}
        solved = []
        for j, (cal, held) in enumerate(zip(block_dirs, rest)):
            ds = load_dataset(cal)  # once: its times, then the calibration
            t = np.concatenate([o.t for o in ds.observations] or [np.zeros(0)])
            if not t.size:  # pose streams alone (a prior's one-sample stream is no time)
                t = np.concatenate([e.stream.t for e in ds.edges
                                    if e.kind == "stream" and not e.stream.prior_of])
            split["times"].append([float(t.min()), float(t.max())])
            entry = {"block": j + 1, "held_out": held.name[len("block"):],
                     "dataset": str(cal.relative_to(workdir))}
            try:
                sol = calibrate(ds, **kw)
            except InputError as err:
                entry["error"] = str(err)
                split["calibrations"].append(entry)
                continue
            finally:
                bar.update()
            res_dir = base / f"result_block{j + 1}"
            write_result(sol, res_dir)
            v = validate(res_dir, held, joint=(sol.problem.var_cols, sol.joint_covariance))
            doc["length_unit"] = v["length_unit"]
            entry.update(result=str((res_dir / RESULT_FILE).relative_to(workdir)),
                         metrics=v["metrics"], consistency=v["consistency"],
                         warnings=v["warnings"], fit_warnings=list(sol.warnings))
            split["calibrations"].append(entry)
            solved.append(sol)
        if len(solved) >= 2:
            for name, var in solved[0].problem.variables.items():
                if var.kind not in _COMPARED_KINDS or not all(
                        name in s.values for s in solved):
                    continue
                split["nees_between_blocks"][name] = nees_between(
                    var.kind, [s.values[name] for s in solved],
                    [s.covariance[name] for s in solved])
        doc["splits"].append(split)
    bar.close()
    return _plain(doc)


def block_tables(doc: dict) -> list[str]:
    """Markdown tables of a block validation: the held-out figures of every calibration and
    the NEES between blocks."""
    lines = ["| blocks | calibrated on | scored on | held-out figures | held-out chi2/dof "
             "[band] | offset chi2 / dof (p) | warnings |", "|---|---|---|---|---|---|---|"]
    for sp in doc["splits"]:
        for c in sp["calibrations"]:
            if "error" in c:
                lines.append(f"| {sp['blocks']} | block {c['block']} | {c['held_out']} | "
                             f"refused: {c['error']} | | | |")
                continue
            figs = "; ".join(f"{lab}: {_headline(lab, m)}" for lab, m in c["metrics"].items())
            k = c["consistency"]
            if k.get("dof"):
                lo, hi = k["band_per_dof"]
                q = f"{k['chi2_per_dof']:.3f} [{lo:.2f}, {hi:.2f}]"
                o = k["offset"]
                off = f"{o['chi2']:.1f} / {o['dof']} ({o['p']:.2g})" if o["dof"] else ""
            else:
                q, off = k.get("skipped", "no inlier rows"), ""
            lines.append(f"| {sp['blocks']} | block {c['block']} | {c['held_out']} | {figs} | "
                         f"{q} | {off} | {len(c['warnings'])} |")
    lines += ["", "| blocks | unknown | dof | mean NEES between blocks | 99 % band | inside | "
              "neighbouring pairs |", "|---|---|---|---|---|---|---|"]
    for sp in doc["splits"]:
        for name, n in sp["nees_between_blocks"].items():
            lines.append(f"| {sp['blocks']} | {name} | {n['dof']} | {n['mean']:.2f} | "
                         f"[{n['band'][0]:.2f}, {n['band'][1]:.2f}] | "
                         f"{'yes' if n['inside'] else 'NO'} | "
                         f"{', '.join(f'{x:.1f}' for x in n['adjacent_pairs'])} |")
    return lines


def truth_result(truth_path) -> dict:
    """A ``factorcal-result/1`` document holding a simulated rig's truth (truth.yaml): the
    validation of the true calibration, the noise floor of every metric."""
    import yaml

    truth = yaml.safe_load(Path(truth_path).read_text())
    doc = {"format": "factorcal-result/1", "length_unit": truth["length_unit"],
           "transforms": {k: {"matrix": v["matrix"]} for k, v in truth["transforms"].items()},
           "pixel_spacing": {k: {"value": v} for k, v in truth.get("pixel_spacing", {}).items()},
           "intrinsics": truth.get("intrinsics", {}),
           "points": {k: {"value": v} for k, v in truth.get("points", {}).items()},
           "time_offsets": {k: {"value": v}
                            for k, v in (truth.get("time_offsets") or {}).items()},
           "_path": str(truth_path)}
    return doc


def twin_figures(workdir, seed: int = 1) -> dict:
    """Calibrate each seed twin on 3/4 of a simulated recording and validate on the held-out
    quarter, with the estimate and with the truth. Returns {rig: (doc_estimate, doc_truth)}."""
    from factorcal.datasets.rigs import simulate

    from .result import write_result
    from .solve import calibrate

    sizes = {"bxp": {"n": 65}, "pointer_touch": {"n": 33}, "handeye": {"n": 27},
             "zphantom_tracked": {"n": 160}, "dual_robot": {"n": 20}}
    out = {}
    for rig, kw in sizes.items():
        d = Path(workdir) / rig
        simulate(rig, d / "all", seed=seed, **kw)
        cal, val = holdout_split(d / "all", d / "calib", d / "valid")
        if rig == "bxp":  # the held-out cross-wire's position is known: accuracy as well
            _give_point(val, "cross")
        write_result(calibrate(cal), d / "result")
        truth = truth_result(d / "all" / "truth.yaml")
        out[rig] = (validate(d / "result", val), validate(truth, val))
        if rig == "zphantom_tracked":  # seed 002: reconstruct the mock-up with the Z calibration
            from factorcal.datasets.cad import simulate_sweep

            M = np.asarray(truth["transforms"]["T_probe_marker_image"]["matrix"], float)
            spacing = np.asarray(truth["pixel_spacing"]["us"]["value"]) * 1e-3
            sweep = simulate_sweep(M[:3, :3], M[:3, 3] * 1e-3, spacing, seed=seed)
            out["mockup"] = (validate_reconstruction(load_result(d / "result"), sweep),
                             validate_reconstruction(truth, sweep))
    return out


def _give_point(dataset_dir, target):
    """Write a target point's true position (truth.yaml) into a held-out dataset.yaml."""
    import yaml

    d = Path(dataset_dir)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    truth = yaml.safe_load((d / "truth.yaml").read_text())
    doc["targets"][target]["position"] = truth["points"][target]
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def _main(argv=None) -> int:
    import tempfile

    p = argparse.ArgumentParser(prog="python -m factorcal.validate",
                                description="validation figures of the seed twins")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        for rig, (est, tru) in twin_figures(tmp, args.seed).items():
            if rig == "mockup":
                print(f"\n### seed 002 mock-up, Z-phantom calibration (seed {args.seed})\n")
                print("| calibration | localization RMSE / mean / std | representation RMSE / "
                      "mean / std | unit |\n|---|---|---|---|")
                for name, e in (("estimate", est), ("truth", tru)):
                    lo, re = e["localization"], e["representation"]
                    print(f"| {name} | {lo['rmse']:.3f} / {lo['mean']:.3f} / {lo['std']:.3f} | "
                          f"{re['rmse']:.3f} / {re['mean']:.3f} / {re['std']:.3f} | {e['unit']} |")
                continue
            print(f"\n### {rig} (seed {args.seed}): calibrated estimate\n")
            print(markdown_table(est))
            print(f"\n### {rig}: true transforms (noise floor)\n")
            print(markdown_table(tru))
    return 0


if __name__ == "__main__":
    sys.exit(_main())
