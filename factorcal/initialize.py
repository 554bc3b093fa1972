"""Initial values from closed forms: the user never gives a guess.

The same loop over the frame graph serves every setup (no calibration "mode"):

- camera views: OpenCV ``calibrateCamera`` (unknown intrinsics) or, per view, the best of
  several PnP solutions (``_view_pose``) gives a measured ``T_camera_board`` per time, which
  closes a loop through the graph;
- loops (pose-chain cycles and camera views) with one uninitialised pose: average of the
  per-sample solutions (SciPy's rotation mean; and the same without the samples far from it);
  with two: OpenCV's ``calibrateRobotWorldHandEye`` (AX = ZB: Shah, Li) and
  ``calibrateHandEye`` (AX = XB: Tsai, Park, Horaud, Andreff, Daniilidis), each in both loop
  orientations; with three (AXB = YCZ, e.g. a camera on one robot and the board on another):
  the two-step decomposition on sub-sequences where one segment of the loop stands still, and
  the linear Kronecker closed form (``_axbycz_kronecker``);
- ultrasound points, sphere circle centres (taken for the sphere centre, see POINT_KINDS) and
  wires: the linear BXp solution for ``c1 = s_u r1``, ``c2 = s_v r2``,
  ``t_X`` (and the point when unknown): a point gives 3 linear equations, a point on a known
  wire gives 2 (its offset from the line), so N/Z wire phantoms need no similar triangles;
- point pairs: Kabsch (SciPy ``Rotation.align_vectors``) for the one uninitialised pose.

Pass after pass, whatever can be solved from what is already known is solved, until every
variable has a value; what cannot be reached is refused with the variable's name.

The fit check
    No closed form is handed to the solver on trust. Every candidate start is scored on the
    observations it came from, per sample, in sigmas of their stated noise (``z``):

    - a camera view: the median over its corners of the reprojection error (px) of the board
      pose that the chain predicts with the candidate's unknowns, over ``sigma_px``; a corner
      behind the camera counts as ``BEHIND_CAMERA`` sigma (a mirrored pose projects the same);
      so a wrong per-view PnP cannot vouch for itself;
    - a pose loop: ``max(|omega| / sigma_R, |v| / sigma_T)`` of ``Log`` of the product around
      the loop, ``sigma_R = sqrt(sum of its streams' rotation sigma^2)`` (rad) and
      ``sigma_T = sqrt(sum of their translation sigma^2 + (sigma_R L)^2)`` (m), L the sum of the
      median lengths of the loop's known segments (the lever arm of rotation noise);
    - an ultrasound row (BXp): its residual in the image frame, in-plane over
      ``sqrt((s sigma_px)^2 + sigma_s^2)`` (s the candidate's own spacing: that is the error
      in pixels), out-of-plane over ``sqrt(sigma_elevation^2 + sigma_s^2)`` (sphere rows: the
      larger of sigma_elevation and ``SPHERE_MODEL_SHARE * R``, the start's model error); a
      wire row: its offset from the wire over ``sqrt((mean(s) sigma_px)^2 + sigma_s^2)``;
      ``sigma_s`` (m) the streams' noise at the fiducial, as sigma_T of a pose loop with L the
      distance between the target's frame and the probe's;
    - a point pair (two tips that touch): its offset (m) over ``sqrt(sigma^2 + sigma_T^2)``,
      sigma the pair's own, sigma_T that of its chain's streams as for a pose loop.

    Among the candidates of a loop the one with the smallest mean Cauchy loss
    ``log(1 + (z / CAUCHY_SCALE)^2)`` is kept (unitless; a closed form's own errors put even a
    right start's z well above 1, which the loss ranks without saturating); among the linear
    BXp candidates (random subsets, all rows, the start turned 180 deg about the image normal)
    the one with the smallest mean ``min(z, MSAC_CUT)^2`` (an exact linear model fits its
    inliers at the noise, so gross outliers count only up to the cut). Unlike the median, both
    make a candidate pay for a minority of samples it does not fit: the least median of
    squares was fooled by the robot cell's sphere sweep: its rotations about the probe's tool
    centre (most rows) fit a whole line of solutions exactly, the truth with its spacing scaled
    by any lambda (the fiducial's offset from the tool centre absorbing the rest), and random
    subsets of them picked lambda near 0, negative ones turned 180 deg about the image normal.
    The kept start must fit: its median z at most ``FIT_LIMIT`` of its kind, or the next loop
    is tried, and if none gets further the start is refused (InputError naming the unknowns,
    the residual reached and the methods tried).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .engine import Group, Problem
from .errors import Finding, InputError
from .lie import compose, inverse, nearest_rotation, se3_log
from .parallel import map_ordered

#: A loop's middle segment counts as constant (useless for AX = ZB) below this rotation spread.
CONSTANT_SEGMENT_RAD = 1e-6
#: Minimum views (camera) / rows (linear) before a closed form is tried.
MIN_VIEWS = 3
#: Robust linear closed forms: random subsets tried, the inlier cut in robust sigmas
#: (1.4826 x median) and the least-squares rounds on the inliers.
LMEDS_TRIALS = 200
#: ... but stop once an all-inlier subset has been drawn with probability 1 - LMEDS_MISS for
#: the best subset's inlier share (RANSAC's adaptive count; clean data: LMEDS_MIN_TRIALS,
#: 20 % outliers in 9-row subsets: ~50), never before LMEDS_MIN_TRIALS.
LMEDS_MISS = 1e-3
LMEDS_MIN_TRIALS = 20
#: Each trial's median is taken over this many rows drawn once (all rows when fewer): the
#: median of 2,000 draws is within ~3 % of the whole set's, plenty to rank trials, and the
#: inlier rounds then use every row (a 27,000-row wire sweep: 0.9 s -> 0.1 s).
LMEDS_SCORE_ROWS = 2000
INLIER_CUT = 3.0
INLIER_ROUNDS = 3
#: Camera start: corners beyond the cut (robust sigmas, at least MIN_CUT_PX) are dropped and
#: the calibration (or a view's PnP) redone this many times; PnP RANSAC threshold, and the
#: share of a view's corners beyond the cut of every other PnP solution that calls for RANSAC.
CAMERA_INLIER_ROUNDS = 2
MIN_CUT_PX = 2.0
PNP_RANSAC_PX = 3.0
RANSAC_WHEN_OUT = 0.1
#: A view is ambiguous (a planar board's two PnP solutions, IPPE) when a second pose, turned by
#: more than AMBIGUOUS_DEG from the best, reprojects within AMBIGUOUS_RATIO of its median error
#: (plus AMBIGUOUS_PX): such views are left out of the closed forms while enough clear ones
#: remain (the fit check still scores every view).
AMBIGUOUS_DEG = 5.0
AMBIGUOUS_RATIO = 1.5
AMBIGUOUS_PX = 0.2
#: The fit check (module docstring). The choice between candidates: Cauchy scale (sigmas) for
#: loops, the truncation (sigmas) for the linear BXp; z of a corner behind the camera.
CAUCHY_SCALE = 3.0
MSAC_CUT = 5.0
BEHIND_CAMERA = 1e6
#: The largest median z a start may keep, per kind. Measured on factorcal's rigs (8 seeds each,
#: with and without 20 % outliers), the bug cell and tests/handeye_cell.py: correct starts
#: reach median z up to 15 for views (the dual_robot_board rig at 1 mm / 0.2 deg robot noise;
#: a closed-form hand-eye's errors of tenths of a mm / deg are a few px), 28 for pose loops
#: (dual_robot_depth with 20 % outliers), 3.3 for ultrasound (sphere_tracked, 20 % outliers)
#: and 5.6 for point pairs (pointer_touch, 20 % outliers); wrong starts: the bug cell's before
#: the fix 585 (176 px), a tracker_robot loop with another cell's marker poses 625, point
#: pairs so mixed 593.
FIT_LIMIT = {"view": 100.0, "loop": 100.0, "us": 30.0, "pair": 100.0}
#: The BXp start turned 180 deg about the image normal replaces the direct one only at less
#: than this share of its cost (with 20 % outliers the sphere rig's circles gave both about the
#: same cost, seed 4).
FLIP_MARGIN = 0.5
#: Three-unknown loops: a segment stands still over samples within STILL_SIGMAS of the loop's
#: noise (sigma_R, sigma_T) of one another; the Kronecker closed form needs KRON_MIN_SAMPLES
#: (90 unknowns, 9 equations a sample); sub-loop candidates kept per sub-sequence.
STILL_SIGMAS = 6.0
KRON_MIN_SAMPLES = 10
SUBLOOP_KEEP = 3
#: OpenCV's AX = XB methods use all pairs of samples (quadratic time): at most this many
#: samples enter them (40: 68 ms for the five methods, 20: 21 ms; the robot-world forms see
#: CLOSED_FORM_SAMPLES, and the fit check judges every candidate on all samples).
HAND_EYE_SAMPLES = 20
#: The robot-world closed forms (linear in the samples) see at most this many samples, evenly
#: spread: a start needs far fewer than a sweep holds, and the fit check judges it on all
#: (300 -> 150: the 3,000-frame start 0.31 -> 0.28 s, the same LM iteration counts and
#: estimates within 1.3e-6 sigma on the 9 comparison datasets; 100 with 12 hand-eye samples
#: cost two LM iterations more).
CLOSED_FORM_SAMPLES = 150
#: The closed forms' candidates for a pose loop are ranked on at most this many of its samples,
#: evenly spread (each candidate's loop product and log over every sample took 2.2 ms at
#: 3,000 frames, 25 candidates); the one chosen is judged on all.
CHOOSE_SAMPLES = 1000
#: The linear BXp start solves on at most this many rows, evenly spread over the sweep (its
#: least squares cost grows with the rows: 27,000 wire rows at 3,000 frames took 0.25 s); the
#: 180 deg reading and the fit check are judged on every row.
BXP_START_ROWS = 3000
#: Observations whose linear start is a point seen in the image. A sphere's circle centre
#: stands in for the sphere centre (seed 002's assumption), off by the distance d of the centre
#: from the plane; so only the largest circles enter (SPHERE_START_RADIUS_SHARE), whose d is
#: small, and the graph's refine then fits every circle's radius. The side of the plane each
#: frame's centre lies on (the sign of d, which the radius cannot tell) starts as the side this
#: start puts it on, right wherever d exceeds the start's few-millimetre elevation error; the
#: residual is even and smooth in z, so the refine moves frames across the plane as needed.
#: Measured on the sphere_tracked rig: start within 2.4 deg / 2.8 mm of the truth (48 seeds);
#: with 20 % outliers up to 22 deg / 31 mm, from which the refine still converged (12 of 12).
#: Tried and dropped: every circle in the BXp (starts up to 15 deg / 31 mm off; with 20 %
#: outliers the refine then ended 64 mm RMS off, 6 seeds), and lifting each centre off the
#: plane by its d with the side read from the previous pass (worse: near the equator d is
#: mostly noise, dd/drho = -rho/d, and the passes fed the spacing error back).
POINT_KINDS = ("us_point", "us_sphere")
#: Sphere start: only circles whose radius is at least this share of the radii's
#: SPHERE_START_QUANTILE (the largest circles, a quantile so that a mis-fit huge circle does not
#: set the bar) enter the linear BXp; their centres are within about sqrt(1 - share^2) R = 0.24 R
#: of the sphere centre.
SPHERE_START_RADIUS_SHARE = 0.97
SPHERE_START_QUANTILE = 0.95
SPHERE_MODEL_SHARE = float(np.sqrt(1.0 - SPHERE_START_RADIUS_SHARE**2))

HAND_EYE_METHODS = {
    "Tsai": cv2.CALIB_HAND_EYE_TSAI,
    "Park": cv2.CALIB_HAND_EYE_PARK,
    "Horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "Andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "Daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD_METHODS = {
    "Shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    "Li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
}


@dataclass
class _Misfit:
    """A closed-form start that did not fit its data (kept to name it if nothing else helps)."""

    names: list
    label: str
    z: float
    limit: float
    natural: str
    method: str
    tried: int


def initial_values(problem: Problem) -> dict:
    init: dict = {}
    for v in problem.variables.values():  # temporal offsets start where the dataset says (0)
        if v.kind == "time_offset":
            init[v.name] = np.array([problem.ds.sensors[v.ref].time_offset], dtype=float)
    views = _camera_views(problem, init)
    pending = {v.name for v in problem.variables.values()}
    pending -= set(init)
    while pending:
        progress = False
        misfits: list[_Misfit] = []  # of this pass: closed forms that did not fit
        for solver in (_solve_loops, _solve_ultrasound, _solve_point_pairs):
            solved = solver(problem, init, views, pending, misfits)
            if solved:
                pending -= solved
                progress = True
                break
        if not progress:
            if misfits:
                raise _misfit_error(min(misfits, key=lambda m: m.z / m.limit))
            names = ", ".join(sorted(pending))
            raise InputError(
                "dataset.yaml",
                "transforms",
                "observations from which every unknown can be initialised in closed form",
                f"no closed form reaches {names}",
            )
    return init


def _misfit_error(m: _Misfit) -> InputError:
    return InputError(
        "dataset.yaml", "transforms",
        f"a closed-form start of {', '.join(m.names)} that fits its data (median residual at "
        f"most {m.limit:g} sigma of the stated noise)",
        Finding(f"the best of {m.tried} closed forms ({m.method}) leaves {m.label} a median "
                f"residual of {m.z:.3g} sigma ({m.natural})"))


# --- chains as products of constants and unknowns --------------------------------------------


def _segments(problem: Problem, grp: Group, init: dict, pending: set):
    """The chain as a list of ('const', R, t) and ('var', name, inverted) items; constants
    (known edges, streams, initialised unknowns) are merged."""
    items = []
    for step in grp.chain:
        i, fwd = step
        e = problem.graph.edge(i)
        if e.kind == "unknown":
            name = problem.pose_var_of_edge[i].name
            if name in pending:
                items.append(("var", name, not fwd))
                continue
        if e.kind == "per_sample":
            names = [grp.data["sample_vars"][i][k] for k in grp.uidx]  # one per row
            if any(n in pending for n in names):
                items.append(("pvar", names, not fwd))
                continue
        R, t = problem.edge_poses(grp, init, step)
        if items and items[-1][0] == "const":
            R, t = compose(items[-1][1], items[-1][2], R, t)
            items[-1] = ("const", R, t)
        else:
            items.append(("const", np.array(R), np.array(t)))
    return items


def _identity(n):
    return np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3))


def _product(items, n):
    R, t = _identity(n)
    for it in items:
        R, t = compose(R, t, it[1], it[2])
    return R, t


def _mean_pose(R, t):
    return Rotation.from_matrix(R).mean().as_matrix(), t.mean(axis=0)


def _set_pose(init, name, inverted, R, t):
    init[name] = inverse(R, t) if inverted else (R, t)


def _value(item, R, t):
    """The variable's own value from the pose of its item as walked around a loop."""
    R, t = np.asarray(R, float), np.asarray(t, float).reshape(3)
    return inverse(R, t) if item[2] else (R, t)


def _walked(item, values):
    """The pose of a 'var' item as walked, from the variable's value."""
    R, t = values[item[1]]
    return inverse(R, t) if item[2] else (R, t)


def _substitute(items, values):
    """Items with every 'var' whose value is given turned into a constant."""
    return [("const", *_walked(it, values)) if it[0] == "var" and it[1] in values else it
            for it in items]


def _subset(items, rows):
    """The items restricted to the samples ``rows`` (constants sliced, unknowns kept)."""
    return [("const", it[1][rows], it[2][rows]) if it[0] == "const" else it for it in items]


def _finite_pose(R, t) -> bool:
    return bool(np.all(np.isfinite(R)) and np.all(np.isfinite(t)))


def _rotation(M):
    """A closed form's rotation, projected onto SO(3); None when it is not near one (OpenCV's
    hand-eye methods return reflections and NaN on data that fit no rotation)."""
    M = np.asarray(M, float)
    if not np.all(np.isfinite(M)) or np.linalg.det(M) < 0.5:
        return None
    return nearest_rotation(M)


def _spread(n: int, at_most: int) -> np.ndarray:
    """Indices of at most ``at_most`` of n samples, evenly spread over them (all when fewer):
    what a closed form whose cost grows with the samples is given."""
    return np.unique(np.linspace(0, n - 1, min(n, at_most)).round().astype(int))


def _cut(median: float, floor: float | None = None) -> float:
    """The inlier bound of the closed forms: INLIER_CUT robust sigmas (1.4826 x the median
    size); at least ``floor`` where one is given (pixels: MIN_CUT_PX), else a hair above, so
    that rows an exact fit meets stay inliers."""
    cut = INLIER_CUT * 1.4826 * median
    return max(cut, floor) if floor is not None else cut + 1e-12


def _cauchy_cost(z) -> float:
    """Mean Cauchy loss of sizes z (sigmas): the choice between loop candidates."""
    z = np.where(np.isfinite(z), z, BEHIND_CAMERA)
    return float(np.mean(np.log1p((np.asarray(z) / CAUCHY_SCALE) ** 2)))


def _msac_cost(z) -> float:
    """Mean truncated square min(z, MSAC_CUT)^2 of sizes z (sigmas): the choice between linear
    (BXp) candidates."""
    z = np.where(np.isfinite(z), z, MSAC_CUT)
    return float(np.mean(np.minimum(z, MSAC_CUT) ** 2))


# --- camera views --------------------------------------------------------------------------------


@dataclass
class _ViewData:
    """What the fit check of a camera loop needs: per view the board points and corners, the
    camera model, the stated noise; and which views the closed forms may use."""

    obj: list
    img: list
    Kmat: np.ndarray
    dist: np.ndarray
    sigma_px: float
    clear: np.ndarray  # (n,) bool: not an ambiguous planar view


def _reprojection(obj, img, R, t, Kmat, dist):
    """Per-corner reprojection error (px) of the board at T_camera_board = (R, t); a corner
    behind the camera gets BEHIND_CAMERA px."""
    z = obj @ R[2] + t[2]
    uv, _ = cv2.projectPoints(obj, cv2.Rodrigues(np.asarray(R, float))[0],
                              np.asarray(t, float).reshape(3, 1), Kmat, dist)
    e = np.linalg.norm(uv.reshape(-1, 2) - img, axis=1)
    return np.where(z > 0, e, BEHIND_CAMERA)


def _refined_pnp(obj, img, Kmat, dist, rv, tv):
    """A PnP pose refined on its inliers: (median reprojection error px, R, t, share of
    corners beyond the inlier cut), or None."""
    rv, tv = np.array(rv, float).reshape(3, 1), np.array(tv, float).reshape(3, 1)
    for _ in range(CAMERA_INLIER_ROUNDS):
        e = _reprojection(obj, img, cv2.Rodrigues(rv)[0], tv.reshape(3), Kmat, dist)
        keep = e <= _cut(np.median(e), MIN_CUT_PX)
        if keep.sum() < 4:
            break
        rv, tv = cv2.solvePnPRefineLM(obj[keep], img[keep], Kmat, dist, rv, tv)
    R, t = cv2.Rodrigues(rv)[0], tv.reshape(3)
    if not _finite_pose(R, t):
        return None
    e = _reprojection(obj, img, R, t, Kmat, dist)
    cut = _cut(np.median(e), MIN_CUT_PX)
    return float(np.median(e)), R, t, float(np.mean(e > cut))


def _distinct(cands):
    """PnP solutions without near-repeats (within AMBIGUOUS_DEG and 1 % of the distance of
    one kept before): they would refine to the same pose."""
    kept = []
    for rv, tv in cands:
        R, t = cv2.Rodrigues(np.asarray(rv, float))[0], np.asarray(tv, float).reshape(3)
        if not _finite_pose(R, t):
            continue
        if not any(Rotation.from_matrix(R.T @ R2).magnitude() < np.radians(AMBIGUOUS_DEG)
                   and np.linalg.norm(t - t2) < 0.01 * np.linalg.norm(t2)
                   for R2, t2, _, _ in kept):
            kept.append((R, t, rv, tv))
    return [(rv, tv) for _, _, rv, tv in kept]


def _view_pose(obj, img, Kmat, dist):
    """T_camera_board of one view with known intrinsics, and whether it is ambiguous.

    Candidates: both IPPE solutions of the planar board, OpenCV's iterative and SQPnP
    solvers, and RANSAC where more than RANSAC_WHEN_OUT of the corners are off all of those;
    each refined (Levenberg-Marquardt) on its inliers, then the one with the smallest median
    reprojection error (px) is kept. (RANSAC alone, the start before, returned poses 20-107 px
    off in 21 of the 25 views of the hand-eye cell of ../shared/data/bugs/handeye_refused: it
    kept hypotheses with 8-19 of the 48 corners as inliers and refined on those few. That
    cell's board has its z axis towards the camera; the same corners in a board frame turned
    180 deg about x gave 0 bad views of 25, which is why factorcal's rigs, whose boards face
    away, never showed it. OpenCV issue 27098 reports solvePnPRansac wrong on planar targets
    since 4.7.)"""
    cands = []
    try:
        _, rvs, tvs, _ = cv2.solvePnPGeneric(obj, img, Kmat, dist, flags=cv2.SOLVEPNP_IPPE)
        cands += list(zip(rvs, tvs))
    except cv2.error:  # not coplanar
        pass
    for flag in (cv2.SOLVEPNP_ITERATIVE, cv2.SOLVEPNP_SQPNP):
        try:
            ok, rv, tv = cv2.solvePnP(obj, img, Kmat, dist, flags=flag)
            if ok:
                cands.append((rv, tv))
        except cv2.error:
            pass
    scored = [_refined_pnp(obj, img, Kmat, dist, rv, tv) for rv, tv in _distinct(cands)]
    scored = [sc for sc in scored if sc is not None]
    if not scored or min(sc[3] for sc in scored) > RANSAC_WHEN_OUT:
        # many corners off every fit: mis-detections; RANSAC then (slow: 100 hypotheses)
        try:
            ok, rv, tv, _ = cv2.solvePnPRansac(obj, img, Kmat, dist,
                                               reprojectionError=PNP_RANSAC_PX)
            if ok:
                scored.append(_refined_pnp(obj, img, Kmat, dist, rv, tv))
        except cv2.error:
            pass
        scored = [sc for sc in scored if sc is not None]
    if not scored:
        return None, False
    scored.sort(key=lambda s: s[0])
    best = scored[0]
    ambiguous = any(
        s[0] <= AMBIGUOUS_RATIO * best[0] + AMBIGUOUS_PX
        and Rotation.from_matrix(best[1].T @ s[1]).magnitude() > np.radians(AMBIGUOUS_DEG)
        for s in scored[1:])
    return (best[1], best[2]), ambiguous


def _camera_views(problem: Problem, init: dict) -> list:
    """Per camera: intrinsics (if unknown) and per-time measured T_camera_board, as loop groups
    (chain camera -> board at each view time) with the measured pose and the _ViewData of the
    fit check."""
    ds = problem.ds
    views = []
    by_sensor: dict[str, list] = {}
    for grp in problem.groups:
        if grp.kind == "corner":
            by_sensor.setdefault(grp.obs.sensor, []).append(grp)
    for sensor_name, groups in by_sensor.items():
        sensor = ds.sensors[sensor_name]
        per_view = []  # (group, t, object points, image points)
        for grp in groups:
            ts = grp.t
            for tu in np.unique(ts):
                sel = ts == tu
                # calibrateCamera wants 6 points a view; PnP with known intrinsics starts a
                # coplanar view from 4 (one ArUco / AprilTag marker)
                if sel.sum() < (6 if sensor.intrinsics is None else 4):
                    continue
                per_view.append((grp, tu, grp.data["p_board"][sel], grp.data["uv"][sel]))
        if len(per_view) < MIN_VIEWS and sensor.intrinsics is None:
            continue
        clear = np.ones(len(per_view), bool)
        if sensor.intrinsics is None:
            uv_all = np.concatenate([v[3] for v in per_view])
            if sensor.image_size is not None:
                size = tuple(int(x) for x in sensor.image_size)
            else:  # principal point starts at the middle of the corners' extent
                size = (
                    int(np.ceil(uv_all[:, 0].max() + uv_all[:, 0].min())),
                    int(np.ceil(uv_all[:, 1].max() + uv_all[:, 1].min())),
                )
            keep = [np.ones(len(v[2]), bool) for v in per_view]
            for round_ in range(CAMERA_INLIER_ROUNDS + 1):
                # calibrate, then drop corners far off the fit (mis-detections) and again
                # (not when no corner was dropped: the same calibration would come back)
                obj = [v[2][k].astype(np.float32) for v, k in zip(per_view, keep)]
                img = [v[3][k].astype(np.float32).reshape(-1, 1, 2)
                       for v, k in zip(per_view, keep)]
                _, Kmat, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None)
                err = [np.linalg.norm(cv2.projectPoints(v[2].astype(np.float32), rv, tv, Kmat,
                                                        dist)[0].reshape(-1, 2) - v[3], axis=1)
                       for v, rv, tv in zip(per_view, rvecs, tvecs)]
                cut = _cut(np.median(np.concatenate(err)), MIN_CUT_PX)
                kept = [e <= cut for e in err]
                if round_ == CAMERA_INLIER_ROUNDS or all(
                        np.array_equal(a, b) for a, b in zip(kept, keep)):
                    break
                keep = kept
            dist = np.asarray(dist, float).reshape(-1)
            K = np.array([Kmat[0, 0], Kmat[1, 1], Kmat[0, 2], Kmat[1, 2], *dist[:5]])
            init[f"intrinsics/{sensor_name}"] = K
            poses = [(cv2.Rodrigues(r)[0], np.asarray(tv, float).reshape(3)) for r, tv in
                     zip(rvecs, tvecs)]
        else:
            K = sensor.intrinsics
            poses = []
            for k, (_, _, obj, img) in enumerate(per_view):
                pose, clear[k] = _view_pose(obj, img, _camera_matrix(K), K[4:])
                poses.append(pose)
        Kmat, dist = _camera_matrix(K), np.asarray(K[4:], float)
        # Group the views of each observation group into one loop group with its measurements.
        for grp in groups:
            sel = [k for k, v in enumerate(per_view) if v[0] is grp and poses[k] is not None]
            if not sel:
                continue
            t = np.array([per_view[k][1] for k in sel])
            shift = None if grp.interp is None else problem.ds.sensors[grp.interp].time_offset
            view = Group.build("loop", grp.chain, t, problem.graph, label=grp.label,
                               shift=shift, interp=grp.interp)
            problem.attach_sample_vars(view)
            Rm = np.stack([poses[k][0] for k in sel])
            tm = np.stack([poses[k][1] for k in sel])
            data = _ViewData([per_view[k][2] for k in sel], [per_view[k][3] for k in sel],
                             Kmat, dist, float(grp.obs.sigma_px or 1.0), clear[sel])
            views.append((view, Rm, tm, data))
    return views


def _camera_matrix(K):
    return np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])


# --- loops -----------------------------------------------------------------------------------


@dataclass
class _Loop:
    """A loop whose product should be the identity, and its fit check (module docstring)."""

    n: int
    items: list
    label: str
    kind: str  # "view" | "loop"
    residual: Callable  # items with every unknown substituted -> (n,) z
    natural: Callable  # same -> text in the data's units
    solve_rows: np.ndarray  # bool (n,): samples the closed forms use
    sigma: tuple  # (sigma_R rad, sigma_T m) of the loop's streams
    names: list = field(default_factory=list)


def _loop_sigma(problem, grp, items):
    """(sigma_R, sigma_T) of a loop's streams (module docstring: the fit check)."""
    s_r2, s_t2 = 0.0, 0.0
    for i, _ in grp.chain:
        e = problem.graph.edge(i)
        if e.kind != "stream":
            continue
        st = e.stream
        if st.cov is not None:
            d = np.mean(np.diagonal(st.cov, axis1=1, axis2=2), axis=0)
            s_r2 += float(np.sum(d[:3]) / 3)
            s_t2 += float(np.sum(d[3:]) / 3)
        else:
            s_r2 += st.sigma_rotation**2
            s_t2 += st.sigma_translation**2
    lever = sum(float(np.median(np.linalg.norm(it[2], axis=1)))
                for it in items if it[0] == "const")
    s_r = np.sqrt(s_r2)
    return max(s_r, 1e-9), max(np.sqrt(s_t2 + (s_r * lever) ** 2), 1e-9)


def _pose_loop_residual(n, sigma):
    def z(items):
        R, t = _product(items, n)
        xi = se3_log(R, t)
        return np.maximum(np.linalg.norm(xi[:, :3], axis=1) / sigma[0],
                          np.linalg.norm(xi[:, 3:], axis=1) / sigma[1])

    def natural(items):
        R, t = _product(items, n)
        xi = se3_log(R, t)
        return (f"median {np.degrees(np.median(np.linalg.norm(xi[:, :3], axis=1))):.3g} deg, "
                f"{1e3 * np.median(np.linalg.norm(xi[:, 3:], axis=1)):.3g} mm around the loop "
                f"against sigma {np.degrees(sigma[0]):.2g} deg, {1e3 * sigma[1]:.2g} mm")

    return z, natural


def view_median_errors(obj, img, R, t, Kmat, dist):
    """Each view's median reprojection error (px) at T_camera_board = (R[k], t[k]): the median
    over its corners of ``_reprojection`` (a corner behind the camera counts BEHIND_CAMERA px,
    and so does one within camera_corner.MIN_DEPTH_M in front of it), for every view (each
    with at least one corner) in one pass. The projection is OpenCV's model with at most 5
    distortion coefficients (k1, k2, p1, p2, k3) as factors.camera_corner writes it
    (cv2.projectPoints' to rounding), the medians numpy's (the mean of the two middle errors of
    an even count; NaN where a view has a NaN error). One projectPoints and median per view
    and candidate had taken 1 s of a 1,000-view hand-eye start."""
    from factorcal.factors import camera_corner

    counts = np.array([len(o) for o in obj])
    view_of = np.repeat(np.arange(len(obj)), counts)
    P = np.einsum("nij,nj->ni", np.asarray(R, float)[view_of], np.concatenate(obj)) \
        + np.asarray(t, float)[view_of]
    coeffs = np.zeros(5)
    if dist is not None:
        d = np.asarray(dist, float).ravel()
        if len(d) > 5:
            raise ValueError(f"view_median_errors: at most 5 distortion coefficients, got {len(d)}")
        coeffs[:len(d)] = d
    K = np.r_[Kmat[0, 0], Kmat[1, 1], Kmat[0, 2], Kmat[1, 2], coeffs]
    uv = camera_corner._project(P, K, want_jacobians=False)[0]
    e = np.linalg.norm(uv - np.concatenate(img), axis=1)
    if not np.isfinite(K).all():
        e[:] = np.nan  # as projectPoints' NaN pixels
    e = np.where(P[:, 2] > camera_corner.MIN_DEPTH_M, e, BEHIND_CAMERA)  # (NaN depth too)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    nan_view = np.add.reduceat(np.isnan(e), starts) > 0
    order = np.lexsort((e, view_of))  # by view, then error (NaN last)
    es = e[order]
    lo, hi = starts + (counts - 1) // 2, starts + counts // 2
    return np.where(nan_view, np.nan, (es[lo] + es[hi]) / 2)


def _view_residual(n, data: _ViewData):
    """items[0] is the measured T_camera_board^-1; the rest is the chain camera -> board."""

    def medians(items):
        R, t = _product(items[1:], n)
        R, t = np.broadcast_to(R, (n, 3, 3)), np.broadcast_to(t, (n, 3))
        return view_median_errors(data.obj, data.img, R, t, data.Kmat, data.dist)

    def z(items):
        return medians(items) / data.sigma_px

    def natural(items):
        med = np.median(medians(items))
        return f"median reprojection error {med:.3g} px against sigma_px {data.sigma_px:g}"

    return z, natural


def _loops(problem, init, views, pending):
    """Every loop whose product should be the identity."""
    for grp in problem.groups:
        if grp.kind == "loop":
            items = _segments(problem, grp, init, pending)
            sigma = _loop_sigma(problem, grp, items)
            z, nat = _pose_loop_residual(grp.n, sigma)
            yield _Loop(grp.n, items, grp.label, "loop", z, nat, np.ones(grp.n, bool), sigma)
    for view, Rm, tm, data in views:  # measured^-1 * chain(camera -> board)
        Ri, ti = inverse(Rm, tm)
        items = [("const", Ri, ti)] + _segments(problem, view, init, pending)
        sigma = _loop_sigma(problem, view, items[1:])
        z, nat = _view_residual(view.n, data)
        rows = data.clear if data.clear.sum() >= max(MIN_VIEWS, 0.5 * view.n) else \
            np.ones(view.n, bool)
        yield _Loop(view.n, items, f"the views of {view.label}", "view", z, nat, rows, sigma)


def _merge(items):
    out = []
    for it in items:
        if it[0] == "const" and out and out[-1][0] == "const":
            out[-1] = ("const",) + compose(out[-1][1], out[-1][2], it[1], it[2])
        else:
            out.append(it)
    return out


def _solve_loops(problem, init, views, pending, misfits):
    candidates = []
    for loop in _loops(problem, init, views, pending):
        items, n = loop.items, loop.n
        per_sample = [j for j, it in enumerate(items) if it[0] == "pvar"]
        if per_sample:
            if len(per_sample) == 1 and not any(it[0] == "var" for it in items):
                # C1 X_i C2 = I at every sample: each sample's own pose, X_i = C1^-1 C2^-1
                v = per_sample[0]
                R1, t1 = _product(items[:v], n)
                R2, t2 = _product(items[v + 1:], n)
                R, t = compose(*inverse(R1, t1), *inverse(R2, t2))
                for k, name in enumerate(items[v][1]):
                    _set_pose(init, name, items[v][2], R[k], t[k])
                return set(items[v][1])
            continue
        loop.names = sorted({it[1] for it in items if it[0] == "var"})
        if 1 <= len(loop.names) <= 3 and \
                len([it for it in items if it[0] == "var"]) == len(loop.names):
            candidates.append(loop)
    candidates.sort(key=lambda lp: (len(lp.names), -lp.n))
    for loop in candidates:
        k, n = len(loop.names), loop.n
        items = _subset(loop.items, loop.solve_rows)
        m = int(loop.solve_rows.sum())
        if k == 1 and n >= 1:
            cands = _one_unknown_candidates(items, m)
        elif k == 2 and m >= MIN_VIEWS:
            cands = _two_unknown_candidates(items, m)
        elif k == 3 and m >= MIN_VIEWS:
            cands = _three_unknown_candidates(items, m, loop.sigma)
        else:
            continue
        best = _choose(loop, cands, misfits)
        if best is not None:
            init.update(best)
            return set(loop.names)
    return set()


def _choose(loop: _Loop, cands: list, misfits: list):
    """The candidate (method, values) with the smallest Cauchy cost on the loop (a pose loop of
    many samples: on CHOOSE_SAMPLES of them, evenly spread); its values if it fits on the whole
    loop (median z at most FIT_LIMIT), else None and a _Misfit noted."""
    items, residual = loop.items, loop.residual
    if loop.kind == "loop" and loop.n > CHOOSE_SAMPLES:
        rows = _spread(loop.n, CHOOSE_SAMPLES)
        items, residual = _subset(items, rows), _pose_loop_residual(len(rows), loop.sigma)[0]
    scored = []
    for method, values in cands:
        if not all(_finite_pose(*v) for v in values.values()):
            continue
        z = residual(_substitute(items, values))
        scored.append((_cauchy_cost(z), method, values))
    if not scored:
        return None
    cost, method, values = min(scored, key=lambda s: s[0])
    med = float(np.median(loop.residual(_substitute(loop.items, values))))
    limit = FIT_LIMIT[loop.kind]
    if med <= limit:
        return values
    misfits.append(_Misfit(loop.names, loop.label, med, limit,
                           loop.natural(_substitute(loop.items, values)), method, len(scored)))
    return None


def _one_unknown_candidates(items, n):
    """C1 X C2 = I  ->  X = C1^-1 C2^-1 per sample: their mean, and the mean of those within
    INLIER_CUT robust sigmas of it (rotation angle and distance apart)."""
    v = next(j for j, it in enumerate(items) if it[0] == "var")
    R1, t1 = _product(items[:v], n)
    R2, t2 = _product(items[v + 1:], n)
    R, t = compose(*inverse(R1, t1), *inverse(R2, t2))
    out = []
    keep = np.ones(n, bool)
    for method in ("mean", "trimmed mean"):
        Rm, tm = _mean_pose(R[keep], t[keep])
        out.append((method, {items[v][1]: _value(items[v], Rm, tm)}))
        da = Rotation.from_matrix(np.swapaxes(R, 1, 2) @ Rm).magnitude()
        dt = np.linalg.norm(t - tm, axis=1)
        keep = (da <= _cut(np.median(da))) & (dt <= _cut(np.median(dt)))
        if keep.sum() == 0:
            break
    return out


def _two_unknown_candidates(items, n):
    """Candidates for a loop ``P1 K_i P2 L_i = I`` with two unknowns P1, P2 (as walked), in
    both orientations (either unknown first), as (method, {name: value}):

    - robot-world (AX = ZB), OpenCV's Shah and Li: ``K_i P2 = P1^-1 M_i``, ``M_i = L_i^-1``
      (A = K_i "world2cam", X = P2 "base2world", Z = P1^-1 "gripper2cam", B = M_i);
    - hand-eye (AX = XB), OpenCV's Tsai, Park, Horaud, Andreff and Daniilidis:
      ``M_i^-1 P1 K_i = P2^-1`` is constant ("gripper2base" M_i^-1, "cam2gripper" P1,
      "target2cam" K_i), then ``P2`` the mean of ``K_i^-1 P1^-1 M_i``."""
    # OpenCV's closed forms release the GIL: every call of both orientations is listed first
    # and run side by side (factorcal.parallel), the candidates then made in the listed order
    calls, finish = [], []
    idx = [j for j, it in enumerate(items) if it[0] == "var"]
    for start in idx:  # rotate the cycle so that one unknown comes first
        rot = _merge(items[start:] + items[:start])
        j2 = next(j for j in range(1, len(rot)) if rot[j][0] == "var")
        if j2 == 1 or j2 == len(rot) - 1:
            continue  # the unknowns touch: only their product is seen in this orientation
        RK, tK = _product(rot[1:j2], n)
        RL, tL = _product(rot[j2 + 1:], n)
        spread = Rotation.from_matrix(RK[0].T @ RK).magnitude().max()
        if spread < CONSTANT_SEGMENT_RAD:
            continue
        RM, tM = inverse(RL, tL)  # P1 K P2 = M
        x_item, y_item = rot[0], rot[j2]
        order = f"{x_item[1]} first"
        # OpenCV's closed forms cost grows with the samples (3,030 robot-tracker samples:
        # 65 ms a call): at most CLOSED_FORM_SAMPLES of them, evenly spread; the fit check
        # scores every candidate on all samples
        w = _spread(n, CLOSED_FORM_SAMPLES)
        rw_args = (list(RK[w]), list(tK[w].reshape(-1, 3, 1)), list(RM[w]),
                   list(tM[w].reshape(-1, 3, 1)))
        for name, method in ROBOT_WORLD_METHODS.items():
            calls.append(lambda a=rw_args, m=method: cv2.calibrateRobotWorldHandEye(*a, method=m))
            finish.append(("robot-world", f"{name}, {order}", x_item, y_item, None))
        RG, tG = inverse(RM, tM)
        # OpenCV's hand-eye methods take every pair of samples: at most HAND_EYE_SAMPLES
        # of them, evenly spread
        s = _spread(n, HAND_EYE_SAMPLES)
        he_args = (list(RG[s]), list(tG[s].reshape(-1, 3, 1)), list(RK[s]),
                   list(tK[s].reshape(-1, 3, 1)))
        for name, method in HAND_EYE_METHODS.items():
            calls.append(lambda a=he_args, m=method: cv2.calibrateHandEye(*a, method=m))
            finish.append(("hand-eye", f"{name}, {order}", x_item, y_item, (RK, tK, RM, tM)))

    def call(fn):
        try:
            return fn()
        except cv2.error:
            return None

    out = []
    for res, (kind, label, x_item, y_item, seg) in zip(map_ordered(call, calls), finish):
        if res is None:
            continue
        if kind == "robot-world":
            R_y, t_y, R_zx, t_zx = res
            R_zx, R_y = _rotation(R_zx), _rotation(R_y)
            if R_zx is None or R_y is None:
                continue
            P1 = inverse(R_zx, np.asarray(t_zx, float).reshape(3))
            out.append((label, {x_item[1]: _value(x_item, *P1),
                                y_item[1]: _value(y_item, R_y, t_y)}))
            continue
        R_x, t_x = res
        R_x, t_x = _rotation(R_x), np.asarray(t_x, float).reshape(3)
        if R_x is None or not _finite_pose(R_x, t_x):
            continue
        RK, tK, RM, tM = seg
        R2, t2 = compose(*inverse(RK, tK), *compose(*inverse(R_x, t_x), RM, tM))
        out.append((label, {x_item[1]: _value(x_item, R_x, t_x),
                            y_item[1]: _value(y_item, *_mean_pose(R2, t2))}))
    return out


# --- three unknowns in one loop: AXB = YCZ -------------------------------------------------


def _three_unknown_candidates(items, n, sigma):
    """Candidates for a loop ``P0 K0 P1 K1 P2 K2 = I`` with three unknowns P_j (as walked)
    separated by measured segments K_j (e.g. a camera on robot 1 seeing a board on robot 2:
    robot 1's pose, T_base1_base2, robot 2's pose, T_flange2_board, the view):

    - two-step (Yan et al. 2015's decomposition): over samples where one segment K_a stands
      still (``_still_runs``), ``U_a = P_a K_a P_(a+1)`` is one constant and the loop
      ``U_a K_(a+1) P_(a+2) K_(a+2) = I`` has two unknowns (``_two_unknown_candidates``); two such
      sub-sequences with different still segments give two of the P directly and the third
      from either U;
    - the linear Kronecker closed form (``_axbycz_kronecker``), in each of the three ways of
      reading the loop as AXB = YCZ."""
    idx = [j for j, it in enumerate(items) if it[0] == "var"]
    rot = _merge(items[idx[0]:] + items[:idx[0]])
    if len(rot) != 6 or [it[0] for it in rot] != ["var", "const"] * 3:
        return []  # two unknowns touch: only their product is seen
    P = [rot[0], rot[2], rot[4]]
    K = [(rot[1][1], rot[1][2]), (rot[3][1], rot[3][2]), (rot[5][1], rot[5][2])]
    out = []
    # still segment a -> [(U_a, K_a's mean, the sub-loop's values, method)]
    sub: dict[int, list] = {}
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for rows in _still_runs(*K[a], sigma)[:2]:
            u_item = ("var", f"{P[a][1]} * still segment * {P[b][1]}", False)
            sub_items = [u_item, ("const", K[b][0][rows], K[b][1][rows]), P[c],
                         ("const", K[c][0][rows], K[c][1][rows])]
            m = len(rows)
            z, _ = _pose_loop_residual(m, sigma)
            scored = sorted(((_cauchy_cost(z(_substitute(sub_items, vals))), meth, vals)
                             for meth, vals in _two_unknown_candidates(sub_items, m)),
                            key=lambda s: s[0])
            K_mean = _mean_pose(K[a][0][rows], K[a][1][rows])
            for _, meth, vals in scored[:SUBLOOP_KEEP]:
                sub.setdefault(a, []).append((vals[u_item[1]], K_mean, vals, meth))
    for a in sub:
        for b in sub:
            if a == b:
                continue
            direct = (P[(a + 2) % 3], P[(b + 2) % 3])  # what each sub-loop solved itself
            miss = ({0, 1, 2} - {(a + 2) % 3, (b + 2) % 3}).pop()
            for Ua, Ka, va, ma in sub[a]:
                for _, _, vb, mb in sub[b]:
                    known = {direct[0][1]: va[direct[0][1]], direct[1][1]: vb[direct[1][1]]}
                    Pm = _from_merged(P, a, Ua, Ka, miss, known)
                    out.append((f"two-step: {direct[0][1]} while the segment after {P[a][1]} "
                                f"stands still ({ma}), {direct[1][1]} while the one after "
                                f"{P[b][1]} does ({mb})",
                                {**known, P[miss][1]: _value(P[miss], *Pm)}))
    if n >= KRON_MIN_SAMPLES:
        for r in range(3):
            sol = _axbycz_kronecker(K, P, r)
            if sol is not None:
                out.append((f"Kronecker AXB = YCZ, {P[(r + 1) % 3][1]} as X",
                            {P[j][1]: _value(P[j], *sol[j]) for j in range(3)}))
    return out


def _from_merged(P, a, U, K_mean, miss, known):
    """P_miss (as walked) from ``U = P_a K_a P_(a+1)`` (K_a at its mean over the still samples)
    and the other one of P_a, P_(a+1), which ``known`` holds (variable values)."""
    b = (a + 1) % 3
    if miss == a:  # P_a = U P_(a+1)^-1 K_a^-1
        return compose(*compose(*U, *inverse(*_walked(P[b], known))), *inverse(*K_mean))
    # P_(a+1) = K_a^-1 P_a^-1 U
    return compose(*inverse(*K_mean), *compose(*inverse(*_walked(P[a], known)), *U))


def _still_runs(R, t, sigma):
    """Sets of samples (each at least MIN_VIEWS, largest first) over which the segment (R, t)
    stands still: every member within STILL_SIGMAS x (sigma_R, sigma_T) of the set's first
    sample (greedy, in sample order)."""
    n = len(R)
    left = np.ones(n, bool)
    runs = []
    for i in range(n):
        if not left[i]:
            continue
        da = Rotation.from_matrix(R[i].T @ R).magnitude()
        dt = np.linalg.norm(t - t[i], axis=1)
        near = left & (da <= STILL_SIGMAS * sigma[0]) & (dt <= STILL_SIGMAS * sigma[1])
        left &= ~near
        if near.sum() >= MIN_VIEWS:
            runs.append(np.flatnonzero(near))
    return sorted(runs, key=len, reverse=True)


def _axbycz_kronecker(K, P, r):
    """The linear closed form of ``A_i X B_i = Y C_i Z`` read from the loop with P_(r+1) as X:
    ``A = K_r``, ``B = K_(r+1)``, ``C = K_(r+2)^-1``, ``Y = P_r^-1``, ``Z = P_(r+2)^-1``.

    Rotations: ``vec(R_A R_X R_B) = (R_B^T (x) R_A) vec(R_X)`` and ``vec(R_Y R_C R_Z) =
    (vec(R_C)^T (x) I_9) vec(M)`` with ``M = R_Z^T (x) R_Y`` (column-major vec), so every sample
    gives 9 homogeneous linear equations in the 90 entries of (vec R_X, vec M): the null vector
    (SVD) gives R_X and M up to one scale, the nearest Kronecker product of M (Van Loan's
    rearrangement, rank one) R_Z^T and R_Y; each is projected onto SO(3). Translations are then
    linear: ``R_A t_X - t_Y - R_Y R_C t_Z = R_Y t_C - t_A - R_A R_X t_B``. (The linear step of
    Wu et al. 2016, in rotation matrices instead of quaternions, so no sign to guess.)
    Returns the three P_j as walked, or None when the system is degenerate."""
    A, B = K[r], K[(r + 1) % 3]
    C = inverse(*K[(r + 2) % 3])
    n = len(A[0])
    I9 = np.eye(9)
    rows = []
    for i in range(n):
        vecC = C[0][i].reshape(-1, order="F")
        rows.append(np.hstack([np.kron(B[0][i].T, A[0][i]), -np.kron(vecC[None, :], I9)]))
    _, s, Vt = np.linalg.svd(np.vstack(rows))
    v = Vt[-1]
    X_raw = v[:9].reshape(3, 3, order="F")
    d = np.linalg.det(X_raw)
    if not np.isfinite(d) or abs(d) < 1e-12:
        return None
    lam = np.cbrt(d)
    R_X = nearest_rotation(X_raw / lam)
    M = v[9:].reshape(9, 9, order="F") / lam
    # M = Pz (x) Q: block (i, j) of M is Pz[i, j] Q
    rearranged = np.array([M[3 * i:3 * i + 3, 3 * j:3 * j + 3].reshape(-1)
                           for i in range(3) for j in range(3)])
    U, S, Wt = np.linalg.svd(rearranged)
    Pz = (U[:, 0] * S[0]).reshape(3, 3)
    Q = Wt[0].reshape(3, 3)
    if np.linalg.det(Pz) < 0:
        Pz, Q = -Pz, -Q
    if np.linalg.det(Q) <= 0:
        return None
    R_Z, R_Y = nearest_rotation(Pz).T, nearest_rotation(Q)
    # translations
    L = np.zeros((n, 3, 9))
    L[:, :, 0:3] = A[0]
    L[:, :, 3:6] = -np.eye(3)
    L[:, :, 6:9] = -(R_Y @ C[0])
    rhs = (np.einsum("ij,nj->ni", R_Y, C[1]) - A[1]
           - np.einsum("nij,nj->ni", A[0] @ R_X, B[1]))
    x, *_ = np.linalg.lstsq(L.reshape(-1, 9), rhs.reshape(-1), rcond=None)
    X = (R_X, x[0:3])
    Y = (R_Y, x[3:6])
    Z = (R_Z, x[6:9])
    sol = {(r + 1) % 3: X, r: inverse(*Y), (r + 2) % 3: inverse(*Z)}
    return sol


# --- ultrasound: linear BXp / point-on-wire ------------------------------------------------------


def _solve_ultrasound(problem, init, views, pending, misfits):
    systems: dict = {}
    for grp in problem.groups:
        if grp.kind not in ("us_point", "us_wire", "us_sphere"):
            continue
        items = _segments(problem, grp, init, pending)
        # chain image -> target = E1 * rest; E1 must be the only uninitialised pose
        first, rest = items[0], items[1:]
        if first[0] == "pvar" or any(it[0] in ("var", "pvar") for it in rest):
            continue
        sensor = grp.obs.sensor
        x_name = first[1] if first[0] == "var" else None
        s_name = f"pixel_spacing/{sensor}"
        targets_pending = (grp.kind in POINT_KINDS
                           and f"points/{grp.obs.target}" in pending)
        if x_name is None and s_name not in pending and not targets_pending:
            continue
        # B = T_target_n = rest^-1 ; X = T_n_image = E1^-1
        R_rest, t_rest = _product(rest, grp.n)
        RB, tB = inverse(R_rest, t_rest)
        key = (sensor, x_name, None if first[0] == "var" else id(grp))
        systems.setdefault(key, []).append((grp, RB, tB, first))
    for (sensor, x_name, _), parts in systems.items():
        solved = _linear_bxp(problem, init, pending, sensor, x_name, parts, misfits)
        if solved:
            return solved
    return set()


def _bxp_rotation(z):
    """Spacing (s_u, s_v) and R_X = T_n_image's rotation of a BXp solution z."""
    c1, c2 = z[0:3], z[3:6]
    s_u, s_v = np.linalg.norm(c1), np.linalg.norm(c2)
    r1, r2 = c1 / max(s_u, 1e-300), c2 / max(s_v, 1e-300)
    return s_u, s_v, nearest_rotation(np.column_stack([r1, r2, np.cross(r1, r2)]))


def _linear_bxp(problem, init, pending, sensor, x_name, parts, misfits):
    ds = problem.ds
    point_names = sorted(
        {f"points/{g.obs.target}" for g, *_ in parts if g.kind in POINT_KINDS} & pending
    )
    pcol = {name: 9 + 3 * k for k, name in enumerate(point_names)}
    nz = 9 + 3 * len(point_names)
    A_rows, b_rows, RB_rows, whiten_rows, wire_rows = [], [], [], [], []
    for grp, RB, tB, _ in parts:
        u, v = grp.data["uv"][:, 0], grp.data["uv"][:, 1]
        # p_target = RB (u c1 + v c2 + t_X) + tB
        A = np.zeros((grp.n, 3, nz))
        A[:, :, 0:3] = RB * u[:, None, None]
        A[:, :, 3:6] = RB * v[:, None, None]
        A[:, :, 6:9] = RB
        sigma_px = float(grp.obs.sigma_px or 1.0)
        sigma_elev = float(getattr(grp.obs, "sigma_elevation", 1e-3) or 1e-3)
        # the streams' noise at the fiducial: translation, and rotation over the lever arm
        # between the target's frame and the probe's
        s_r, s_t = _loop_sigma(problem, grp, [("const", RB, tB)])
        sigma_stream = float(s_t)
        if grp.kind in POINT_KINDS:
            target = ds.targets[grp.obs.target]
            name = f"points/{grp.obs.target}"
            if name in pcol:
                A[:, :, pcol[name] : pcol[name] + 3] = -np.eye(3)
                b = -tB
            else:
                p = init[name] if target.position is None else target.position
                b = p - tB
            if grp.kind == "us_sphere":
                sigma_elev = max(sigma_elev, SPHERE_MODEL_SHARE * float(target.radius))
        else:
            a, w_end = grp.data["a"], grp.data["b"]
            d = w_end - a
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            P = np.eye(3) - d[:, :, None] * d[:, None, :]  # removes the along-wire component
            A = P @ A
            b = np.einsum("nij,nj->ni", P, a - tB)
        keep = np.ones(grp.n, bool)
        if grp.kind == "us_sphere":  # only circles cut near the centre: they are near it
            rho = grp.data["uvr"][:, 2]
            keep = rho >= SPHERE_START_RADIUS_SHARE * np.quantile(rho, SPHERE_START_QUANTILE)
        A_rows.append(A[keep])
        b_rows.append(b[keep])
        RB_rows.append(RB[keep])
        m = int(keep.sum())
        whiten_rows.append(np.tile([sigma_px, sigma_elev, sigma_stream], (m, 1)))
        wire_rows.append(np.full(m, grp.kind == "us_wire"))
    A, b = np.concatenate(A_rows), np.concatenate(b_rows)
    RB_all, sig, wire = np.concatenate(RB_rows), np.concatenate(whiten_rows), \
        np.concatenate(wire_rows)

    def whitened(z, r, rows=slice(None)):
        """Row sizes in sigmas of the stated noise (module docstring: the fit check) of the
        residual rows r of ``rows``."""
        s_u, s_v, R_X = _bxp_rotation(z)
        s_u, s_v = max(s_u, 1e-12), max(s_v, 1e-12)
        sg = sig[rows]
        e = np.einsum("nkj,nk->nj", RB_all[rows], r) @ R_X  # in the image frame
        var_s = sg[:, 2] ** 2
        pt = np.sqrt(e[:, 0] ** 2 / ((s_u * sg[:, 0]) ** 2 + var_s)
                     + e[:, 1] ** 2 / ((s_v * sg[:, 0]) ** 2 + var_s)
                     + e[:, 2] ** 2 / (sg[:, 1] ** 2 + var_s))
        wr = np.linalg.norm(r, axis=1) / np.sqrt((0.5 * (s_u + s_v) * sg[:, 0]) ** 2 + var_s)
        return np.where(wire[rows], wr, pt)

    # Circles as points carry model errors up to SPHERE_START_RADIUS_SHARE's 0.24 R, as large
    # as the residual scale: random subsets then cannot tell a nearly degenerate subset's fit
    # (one seed of 48: 94 mm off) from the truth. Least squares over all of them, then the
    # inlier rounds, instead.
    spheres = any(g.kind == "us_sphere" for g, *_ in parts)
    s = _spread(len(A), BXP_START_ROWS)
    A_s, b_s = A[s], b[s]
    z = robust_lstsq(A_s, b_s, lmeds=not spheres,
                     whiten=lambda z, r, rows=slice(None): whitened(z, r, s[rows]))
    if z is None:
        return set()
    cands = [("linear BXp", z)]
    # the same turned 180 deg about the image normal (c1, c2 -> -c1, -c2), t_X and the points
    # solved again: the other reading of a sweep that hardly turns about the normal
    zf = z.copy()
    zf[0:6] = -z[0:6]
    rest, *_ = np.linalg.lstsq(A_s[:, :, 6:].reshape(-1, nz - 6),
                               (b_s - A_s[:, :, :6] @ zf[:6]).reshape(-1), rcond=None)
    zf[6:] = rest
    cands.append(("linear BXp turned 180 deg about the image normal", zf))
    costs = [_msac_cost(whitened(zc, np.einsum("nij,j->ni", A, zc) - b)) for _, zc in cands]
    if costs[1] < FLIP_MARGIN * costs[0]:  # only a clear win: circles hardly tell the two apart
        cands.reverse()
    method, z = cands[0]
    r = np.einsum("nij,j->ni", A, z) - b
    med = float(np.median(whitened(z, r)))
    unknowns = sorted(({x_name} if x_name else set())
                      | ({f"pixel_spacing/{sensor}"} & pending) | set(point_names))
    if med > FIT_LIMIT["us"]:
        files = ", ".join(sorted({g.obs.file for g, *_ in parts}))
        misfits.append(_Misfit(
            unknowns, f"the rows of {files}", med, FIT_LIMIT["us"],
            f"median offset {1e3 * np.median(np.linalg.norm(r, axis=1)):.3g} mm from the "
            "target", method, len(cands)))
        return set()
    s_u, s_v, RX = _bxp_rotation(z)
    tX = z[6:9]
    solved = set()
    if x_name is not None:
        first = parts[0][3]
        # X = T_n_image = E1^-1; E1 is the variable, inverted when first[2]
        R1, t1 = inverse(RX, tX)  # E1
        _set_pose(init, x_name, first[2], R1, t1)
        solved.add(x_name)
    s_name = f"pixel_spacing/{sensor}"
    if s_name in pending:
        init[s_name] = np.array([s_u, s_v])
        solved.add(s_name)
    for name, c in pcol.items():
        init[name] = z[c : c + 3]
        solved.add(name)
    return solved


def robust_lstsq(A: np.ndarray, b: np.ndarray, lmeds: bool = True, whiten=None):
    """Solve the stacked linear system A (N, r, nz) z = b (N, r) of N measurements so that
    gross mis-detections do not spoil it: random subsets of measurements (each about twice
    the minimal size; ``lmeds=False``: the least squares solution of all instead), then least
    squares on the inliers of the best, refined a few rounds. None if the full system is rank
    deficient.

    The best subset: the least median of squares of the row residual sizes ``|A_n z - b_n|``.
    With ``whiten(z, r)`` (row sizes in sigmas of the stated noise, from z and the residual
    rows r (N, r)) the subset with the smallest mean truncated square of those (module
    docstring) is refined too, and so is the solution of all rows; of the refined solutions
    the one with the smallest mean truncated square is returned. (The median alone was fooled
    by the robot cell's sphere sweep, whose rotations about the probe's tool centre, most rows,
    fit a spacing near 0 exactly; the truncated squares alone, refined, by robotic_us seed 1
    with 20 % outliers.)"""
    N, r, nz = A.shape
    flat_A, flat_b = A.reshape(-1, nz), b.reshape(-1)
    z, _, rank, _ = np.linalg.lstsq(flat_A, flat_b, rcond=None)
    if rank < nz:
        return None

    def resid(z, rows=slice(None)):
        return (A[rows].reshape(-1, nz) @ z).reshape(-1, r) - b[rows]

    def sizes(z, rows=slice(None)):
        return np.linalg.norm(resid(z, rows), axis=1)

    def score(z, rows=slice(None)):
        return _msac_cost(whiten(z, resid(z, rows), rows))

    def refined(z):
        for _ in range(INLIER_ROUNDS):
            e = sizes(z)
            inl = e <= _cut(np.median(e))
            zi, _, rk, _ = np.linalg.lstsq(A[inl].reshape(-1, nz), b[inl].reshape(-1),
                                           rcond=None)
            if rk < nz:
                break
            z = zi
        return z

    rng = np.random.default_rng(0)  # deterministic: same input, same output
    # trials are ranked on LMEDS_SCORE_ROWS rows drawn once; every row refines the winners
    trial_rows = (np.sort(rng.choice(N, LMEDS_SCORE_ROWS, replace=False))
                  if N > LMEDS_SCORE_ROWS else slice(None))
    by_median, best_median = z, float(np.median(sizes(z, trial_rows)))
    by_score, best_score = z, (score(z, trial_rows) if whiten is not None else np.inf)
    subset = min(N, int(np.ceil(2 * nz / min(r, 2))))
    def trials_needed(e, med):
        # RANSAC's count: enough trials that an all-inlier subset was drawn with probability
        # 1 - LMEDS_MISS, for the inlier share the best solution so far shows
        hit = float(np.mean(e <= _cut(med))) ** subset
        return (LMEDS_TRIALS if hit <= 0 else 0 if hit >= 1 else
                int(np.ceil(np.log(LMEDS_MISS) / np.log1p(-hit))))

    if subset < N and lmeds:
        needed = trials_needed(sizes(z, trial_rows), best_median)
        for trial in range(LMEDS_TRIALS):
            if trial >= max(LMEDS_MIN_TRIALS, needed):
                break
            idx = rng.choice(N, subset, replace=False)
            zs, _, rk, _ = np.linalg.lstsq(A[idx].reshape(-1, nz), b[idx].reshape(-1),
                                           rcond=None)
            if rk < nz:
                continue
            e = sizes(zs, trial_rows)
            med = float(np.median(e))
            if med < best_median:
                by_median, best_median = zs, med
                needed = trials_needed(e, med)
            if whiten is not None:
                sc = score(zs, trial_rows)
                if sc < best_score:
                    by_score, best_score = zs, sc
    if whiten is None:
        return refined(by_median)
    return min((refined(zc) for zc in (by_median, by_score, z)), key=score)


# --- point pairs ---------------------------------------------------------------------------------


def _solve_point_pairs(problem, init, views, pending, misfits):
    ds = problem.ds
    for grp in problem.groups:
        if grp.kind != "point_pair":
            continue
        target = ds.targets[grp.obs.target]
        if target.position is None:
            continue
        items = _segments(problem, grp, init, pending)
        var = [j for j, it in enumerate(items) if it[0] in ("var", "pvar")]
        if len(var) != 1 or items[var[0]][0] == "pvar" or grp.n < MIN_VIEWS:
            continue
        j = var[0]
        # tip = P Y S p  ->  P^-1 tip = Y (S p)
        RP, tP = _product(items[:j], grp.n)
        RS, tS = _product(items[j + 1 :], grp.n)
        tip = ds.sensors[grp.obs.sensor].tip
        a = np.einsum("nji,nj->ni", RP, tip - tP)
        b = np.einsum("nij,j->ni", RS, target.position) + tS
        # the fit check: each pair's offset over its noise (the pair's sigma and the streams')
        s_t = _loop_sigma(problem, grp, [it for it in items if it[0] == "const"])[1]
        scale = np.hypot(float(grp.obs.sigma or 0.0), s_t)
        cands, keep = [], np.ones(grp.n, bool)
        for method in ("Kabsch", "Kabsch without the pairs far off"):
            ca, cb = a[keep].mean(0), b[keep].mean(0)
            rot, _ = Rotation.align_vectors(a[keep] - ca, b[keep] - cb)
            R = rot.as_matrix()
            d = np.linalg.norm(a - (b @ R.T + ca - R @ cb), axis=1)
            cands.append((_cauchy_cost(d / scale), float(np.median(d / scale)), method, R,
                          ca - R @ cb, d))
            keep = d <= _cut(np.median(d))
            if keep.sum() < MIN_VIEWS:
                break
        _, med, method, R, t, d = min(cands, key=lambda c: c[0])
        if med > FIT_LIMIT["pair"]:
            misfits.append(_Misfit([items[j][1]], f"the pairs of {grp.obs.file}", med,
                                   FIT_LIMIT["pair"], f"median offset {1e3 * np.median(d):.3g}"
                                   f" mm against sigma {1e3 * scale:.2g} mm", method,
                                   len(cands)))
            continue
        _set_pose(init, items[j][1], items[j][2], R, t)
        return {items[j][1]}
    return set()
