"""Classic ultrasound and dual-robot calibrations kept beside the engine as references that the
joint solve must beat, each run on the same loaded dataset (``factorcal.dataset.load_dataset``).

- ``zphantom_similar_triangles`` (seed 002): the middle-wire point of each N by similar
  triangles (eq. 3-4), then the point-based calibration of eq. 2, ``min sum |T_CM T_MI T_s p_I -
  p_C|^2``, solved for the rigid T_MI and the spacing T_s (SciPy's ``least_squares``).
- ``zphantom_plus_lsqr`` (PLUS fCal, ``vtkProbeCalibrationAlgo``): the same middle-wire points
  in the probe frame, then one linear least-squares per row of the 3x4 Image->Probe matrix (scale
  inside) with PLUS's outlier rejection (``PlusMath::LSQRMinimize``: drop rows whose residual is
  beyond ``threshold`` standard deviations from the mean residual, refit, until none is dropped),
  decomposed into a rigid transform and the pixel spacing.
- ``bxp_gradient_descent`` (seed 004): BXp by gradient descent on SE(3),
  ``X_{s+1} = X_s exp(-dt alpha grad C)``, with the pairwise cost
  ``C = sum_{i<j} |B_i X p_i - B_j X p_j|^2``.
- ``dual_robot_sequential`` (seed 003, in ``factorcal.baselines``): two hand-eyes, then
  ``b1Hb2 = b1Hw * b2Hw^-1``.

Every function returns its estimates keyed like the result (``T_probe_marker_image``,
``pixel_spacing``, ``T_flange_image``, ``p_base_cross``, ``T_base1_base2``, ...): 4x4 matrices,
metres, radians, metres per pixel. ``BASELINES = {rig: {method: fn}}`` lists them with the
OpenCV hand-eye methods; ``compare(rig, seeds)`` gives each one's RMS error against the rig's
truth next to the joint solve's.
"""

from __future__ import annotations

import tempfile
from collections import deque
from functools import partial
from pathlib import Path

import numpy as np
import yaml
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .baselines import (
    HAND_EYE_METHODS,
    ROBOT_WORLD_METHODS,
    dual_robot_sequential,
    hand_eye_baselines,
)
from .dataset import load_dataset
from .engine import Problem
from .errors import InputError
from .frames import FrameGraph
from .initialize import initial_values
from .lie import compose, inverse, nearest_rotation, se3_exp, skew, to_matrix

#: PLUS's outlier cut (``PlusMath::LSQRMinimize``: ``thresholdMultiplier = 3.0``) and the fewest
#: equations it keeps (``MINIMUM_NUMBER_OF_CALIBRATION_EQUATIONS``).
PLUS_OUTLIER_SIGMAS = 3.0
PLUS_MIN_EQUATIONS = 8
#: Seed 004's descent: at most this many steps; it stops earlier when a step moves X by less
#: than GD_STEP_TOL (rad and m together, and relative spacing).
GD_MAX_STEPS = 20000
GD_STEP_TOL = 1e-13
#: N wires: the two outer wires of an N must be parallel within this (sine of the angle).
PARALLEL_TOL = 1e-6


# --- frame helpers ---------------------------------------------------------------------------


def _unknown_edge_of(ds, frame):
    """The one unknown edge that touches ``frame`` (the calibration to find)."""
    edges = [e for e in ds.edges if e.kind == "unknown" and frame in (e.parent, e.child)]
    if len(edges) != 1:
        raise InputError(ds.path / "dataset.yaml", "transforms",
                         f"exactly one unknown edge at frame {frame!r}", len(edges))
    return edges[0]


def measured_chain(ds, a: str, b: str, t: np.ndarray):
    """``T_a_b`` at the times ``t`` through measured and known edges only (no unknown one).

    Returns (R (N,3,3), p (N,3)) in metres; stream samples are matched by ``t`` as the engine
    does (FrameGraph.sample_index); a time some stream lacks raises InputError."""
    graph = FrameGraph(ds.edges)
    adjacency: dict[str, list] = {}
    for e in ds.edges:
        if e.kind in ("stream", "known"):
            adjacency.setdefault(e.parent, []).append((e.child, e, True))
            adjacency.setdefault(e.child, []).append((e.parent, e, False))
    came = {a: None}
    queue = deque([a])
    while queue:
        f = queue.popleft()
        for g, e, fwd in adjacency.get(f, []):
            if g not in came:
                came[g] = (f, e, fwd)
                queue.append(g)
    if b not in came:
        raise InputError(ds.path / "dataset.yaml", "transforms",
                         f"a chain of measured or known edges from {a!r} to {b!r}", "none")
    steps = []
    while came[b] is not None:
        f, e, fwd = came[b]
        steps.append((e, fwd))
        b = f
    n = len(t)
    R, p = np.broadcast_to(np.eye(3), (n, 3, 3)), np.zeros((n, 3))
    for e, fwd in reversed(steps):
        if e.kind == "known":
            Re, pe = np.broadcast_to(e.R, (n, 3, 3)), np.broadcast_to(e.p, (n, 3))
        else:
            idx = graph.sample_index(e.index, t)
            if (idx < 0).any():
                raise InputError(ds.path / e.stream.file, "t",
                                 "a sample at every observation time", float(t[idx < 0][0]))
            Re, pe = e.stream.R[idx], e.stream.p[idx]
        R, p = compose(R, p, *((Re, pe) if fwd else inverse(Re, pe)))
    return R, p


def decompose_scaled(M: np.ndarray):
    """Split a 3x4 ``[s_u r1, s_v r2, *, t]`` Image->Probe matrix into (R, t, spacing): the
    first two columns' norms are the spacing, the rotation is the polar factor of
    ``[r1, r2, r1 x r2]`` (orthonormalised; the third column is ignored)."""
    c1, c2, t = M[:, 0], M[:, 1], M[:, 3]
    s = np.array([np.linalg.norm(c1), np.linalg.norm(c2)])
    r1, r2 = c1 / s[0], c2 / s[1]
    return nearest_rotation(np.column_stack([r1, r2, np.cross(r1, r2)])), t, s


# --- Z / N-wire phantom ----------------------------------------------------------------------


def _n_wires(ds, target):
    """The phantom's N's: wires (3k, 3k+1, 3k+2) with the diagonal in the middle (PLUS's NWire
    layout), as (k, B, C): the diagonal's end on the first outer wire and its end on the third."""
    w = target.wires
    if len(w) % 3:
        raise InputError(ds.path / "dataset.yaml", f"targets.{target.name}.wires",
                         "N wires in threes (outer, diagonal, outer)", f"{len(w)} wires")
    out = []
    for k in range(len(w) // 3):
        (a1, b1), (a2, b2), (a3, b3) = w[3 * k], w[3 * k + 1], w[3 * k + 2]
        d1, d3 = (b1 - a1) / np.linalg.norm(b1 - a1), (b3 - a3) / np.linalg.norm(b3 - a3)
        if np.linalg.norm(np.cross(d1, d3)) > PARALLEL_TOL:
            raise InputError(ds.path / "dataset.yaml", f"targets.{target.name}.wires",
                             f"wires {3 * k} and {3 * k + 2} parallel (the outer wires of an N)",
                             "not parallel")

        def off_line1(x):  # distance from the first outer wire's line
            return np.linalg.norm(np.cross(x - a1, d1))

        B, C = (a2, b2) if off_line1(a2) < off_line1(b2) else (b2, a2)
        out.append((k, B, C))
    return out


def zphantom_middle_points(ds):
    """Middle-wire points of every complete N in every frame (seed 002 eq. 3-4, PLUS's
    ``AddPositionsPerImage``).

    For the three points I1, I2, I3 where an N's outer, diagonal and outer wires cut the image,
    ``alpha = |I1 I2| / |I1 I3|`` (pixels, eq. 4: a ratio along one line, so the spacing drops
    out) and the diagonal's point is ``B + alpha (C - B)`` (eq. 3) when B and C, the diagonal's
    ends, lie on the first and third wires; where they do not (fCal's diagonals end 5 mm inside
    them), the point of the diagonal alpha of the way across from wire 1 to wire 3. Returns a dict: ``t`` (M,), ``uv`` (M, 2) pixels of I2,
    ``p_wires`` (M, 3) and ``p_probe`` (M, 3) metres, the point in the wires frame and in the
    frame that carries the image (the unknown edge's other end), and ``probe_frame``."""
    obs = next((o for o in ds.observations if o.kind == "us_wire"), None)
    if obs is None:
        raise InputError(ds.path / "dataset.yaml", "observations", "an ultrasound wire "
                         "observation (t,u,v,wire)", "none")
    image_frame = ds.sensors[obs.sensor].frame
    target = ds.targets[obs.target]
    calib = _unknown_edge_of(ds, image_frame)
    probe_frame = calib.parent if calib.child == image_frame else calib.child
    times = np.unique(obs.t)
    ti = np.searchsorted(times, obs.t)
    n_w = len(target.wires)
    uv = np.full((len(times), n_w, 2), np.nan)
    uv[ti, obs.wire] = obs.uv
    rows_t, rows_uv, rows_p = [], [], []
    for k, B, C in _n_wires(ds, target):
        i1, i2, i3 = uv[:, 3 * k], uv[:, 3 * k + 1], uv[:, 3 * k + 2]
        ok = ~np.isnan(i1 + i2 + i3).any(axis=1)
        alpha = np.linalg.norm(i1 - i2, axis=1) / np.linalg.norm(i1 - i3, axis=1)
        rows_t.append(times[ok])
        rows_uv.append(i2[ok])
        # B and C need not lie on the outer wires (fCal's diagonals end 5 mm inside them): the
        # middle point is the diagonal's point alpha of the way across from wire 1 to wire 3
        a1, b1 = target.wires[3 * k]
        d1 = (b1 - a1) / np.linalg.norm(b1 - a1)
        across = (target.wires[3 * k + 2][0] - a1) - ((target.wires[3 * k + 2][0] - a1) @ d1) * d1
        fB, fC = ((x - a1) @ across / (across @ across) for x in (B, C))
        rows_p.append(B + ((alpha[ok] - fB) / (fC - fB))[:, None] * (C - B))
    order = np.argsort(np.concatenate(rows_t), kind="stable")
    t = np.concatenate(rows_t)[order]
    p_wires = np.concatenate(rows_p)[order]
    R_pw, p_pw = measured_chain(ds, probe_frame, target.frame, t)
    p_probe = np.einsum("nij,nj->ni", R_pw, p_wires) + p_pw
    return {"t": t, "uv": np.concatenate(rows_uv)[order], "p_wires": p_wires,
            "p_probe": p_probe, "probe_frame": probe_frame, "edge": calib}


def _linear_image_to_probe(uv, p_probe, threshold=None):
    """3x4 ``[c1, c2, 0, t]`` with ``p_probe = u c1 + v c2 + t``: one least-squares per row
    (PLUS solves each row with LSQR; for 3 unknowns ``lstsq`` gives the same solution). With a
    ``threshold``, PLUS's outlier loop: per row, drop equations with ``|r - mean(r)| >=
    threshold * std(r)`` and refit while any is dropped and more than PLUS_MIN_EQUATIONS are
    left. Returns (M, kept): kept (N,) bool, True for a point no row dropped."""
    A = np.column_stack([uv, np.ones(len(uv))])
    M = np.zeros((3, 4))
    kept_all = np.ones(len(uv), bool)
    for row in range(3):
        keep = np.ones(len(uv), bool)
        while True:
            x = np.linalg.lstsq(A[keep], p_probe[keep, row], rcond=None)[0]
            if threshold is None:
                break
            r = A[keep] @ x - p_probe[keep, row]
            bad = np.abs(r - r.mean()) >= threshold * r.std()
            if not bad.any():
                break
            idx = np.flatnonzero(keep)
            keep[idx[bad]] = False
            if keep.sum() <= PLUS_MIN_EQUATIONS:
                raise InputError("observations", "us_wire middle points", "more than "
                                 f"{PLUS_MIN_EQUATIONS} equations after outlier removal",
                                 int(keep.sum()))
        M[row, [0, 1, 3]] = x
        kept_all &= keep
    return M, kept_all


def zphantom_plus_lsqr(ds, threshold: float = PLUS_OUTLIER_SIGMAS) -> dict:
    """PLUS fCal's linear probe calibration on a Z / N-wire dataset.

    Middle-wire points (``zphantom_middle_points``) in the probe frame, then per row of the 3x4
    Image->Probe matrix a linear least-squares of ``[u, v, 1] row = p_probe`` with PLUS's outlier
    rejection at ``threshold`` sigmas (PLUS: 3), then ``decompose_scaled``. Returns
    ``{<edge name>: 4x4, "pixel_spacing": (2,), "outlier_fraction": float}``."""
    mid = zphantom_middle_points(ds)
    M, kept = _linear_image_to_probe(mid["uv"], mid["p_probe"], threshold)
    R, t, s = decompose_scaled(M)
    return {**_edge_result(mid["edge"], mid["probe_frame"], R, t), "pixel_spacing": s,
            "outlier_fraction": float(1 - kept.mean())}


def zphantom_similar_triangles(ds) -> dict:
    """Seed 002's Z-phantom calibration: middle-wire points by similar triangles (eq. 3-4), then
    eq. 2, ``min sum_i |T_MI T_s p_I,i - T_MC,i p_C,i|^2`` (metres; the seed writes it in the
    tracker frame, ``|T_CM T_MI T_s p_I - p_C|``, the same norm since T_CM is rigid) over the
    rigid T_MI and the spacing (s_u, s_v), by SciPy's least_squares started from the linear fit
    (decomposed). Returns ``{<edge name>: 4x4, "pixel_spacing": (2,)}``."""
    mid = zphantom_middle_points(ds)
    uv, p = mid["uv"], mid["p_probe"]
    R0, t0, s0 = decompose_scaled(_linear_image_to_probe(uv, p)[0])

    def residual(z):
        R = Rotation.from_rotvec(z[:3]).as_matrix() @ R0
        q = np.column_stack([z[6] * uv[:, 0], z[7] * uv[:, 1], np.zeros(len(uv))])
        return (q @ R.T + z[3:6] - p).ravel()

    z = least_squares(residual, np.concatenate([np.zeros(3), t0, s0]), x_scale="jac",
                      method="lm").x
    R = Rotation.from_rotvec(z[:3]).as_matrix() @ R0
    return {**_edge_result(mid["edge"], mid["probe_frame"], R, z[3:6]),
            "pixel_spacing": z[6:8].copy()}


def _edge_result(edge, probe_frame, R, t):
    """``T_probe_image`` as the dataset declared the edge (inverted when declared image ->
    probe)."""
    if edge.parent != probe_frame:
        R, t = inverse(R, t)
    return {edge.name: to_matrix(R, t)}


# --- BXp (seed 004) --------------------------------------------------------------------------


def bxp_gradient_descent(ds, init="linear", max_steps: int = GD_MAX_STEPS) -> dict:
    """Seed 004's BXp by gradient descent on SE(3), with the pixel spacing descended too.

    ``q_i = B_i X p_i`` with ``B_i = T_base_flange_i`` (robot stream), ``X = T_flange_image``,
    ``p_i = [s_u u_i, s_v v_i, 0]``; the seed's pairwise cost
    ``C = sum_{i<j} |q_i - q_j|^2 = N sum_i |q_i - mean(q)|^2`` (metres^2). Its gradient with
    respect to a right perturbation ``X Exp(xi)``, ``xi = [omega; v]``, is
    ``2N sum_i J_i^T (q_i - mean q)``, ``J_i = R_Bi R_X [-[p_i]x, I]``; the spacing enters as a
    relative change ``s (1 + eta)``. Step (the seed's): ``X <- X Exp(-dt alpha grad_xi C)``,
    ``s <- s (1 - dt alpha grad_eta C)`` with one fixed ``dt alpha = 1 / lambda_max`` of the
    Gauss-Newton Hessian at the start (the seed leaves its value open; this one is the largest
    step that cannot diverge on the quadratic model). Stops after ``max_steps`` or when a step is
    below GD_STEP_TOL.

    ``init``: ``"linear"`` (factorcal's linear BXp, the graph's own start), ``"identity"`` (the
    seed's X = I, with the linear spacing) or ``(R, t, spacing)``. The point is not a variable of
    the pairwise cost; it is reported as ``mean(q)``. Returns ``{<edge name>: 4x4,
    "pixel_spacing": (2,), "p_<frame>_<target>": (3,), "steps": int}``."""
    obs = next((o for o in ds.observations if o.kind == "us_point"), None)
    if obs is None:
        raise InputError(ds.path / "dataset.yaml", "observations",
                         "an ultrasound point observation (t,u,v)", "none")
    image_frame = ds.sensors[obs.sensor].frame
    target = ds.targets[obs.target]
    edge = _unknown_edge_of(ds, image_frame)
    flange = edge.parent if edge.child == image_frame else edge.child
    R_b, t_b = measured_chain(ds, target.frame, flange, obs.t)
    uv = obs.uv
    if isinstance(init, str):
        start = initial_values(Problem(ds))
        R_x, t_x = start[edge.name]
        if edge.parent != flange:
            R_x, t_x = inverse(R_x, t_x)
        s = np.array(start[f"pixel_spacing/{obs.sensor}"], float)
        if init == "identity":
            R_x, t_x = np.eye(3), np.zeros(3)
    else:
        R_x, t_x, s = (np.array(x, float) for x in init)
    n = len(uv)

    def spread_and_jacobian(R_x, t_x, s):
        p = np.column_stack([s[0] * uv[:, 0], s[1] * uv[:, 1], np.zeros(n)])
        q = np.einsum("nij,nj->ni", R_b, p @ R_x.T + t_x) + t_b
        RbRx = R_b @ R_x
        J = np.zeros((n, 3, 8))
        J[:, :, :3] = -RbRx @ skew(p)
        J[:, :, 3:6] = RbRx
        J[:, :, 6] = RbRx[:, :, 0] * p[:, 0, None]
        J[:, :, 7] = RbRx[:, :, 1] * p[:, 1, None]
        return q - q.mean(axis=0), J, q

    e, J, q = spread_and_jacobian(R_x, t_x, s)
    Jc = (J - J.mean(axis=0)).reshape(-1, 8)
    step = 1.0 / np.linalg.eigvalsh(2 * n * Jc.T @ Jc)[-1]
    steps = 0
    for steps in range(1, max_steps + 1):
        grad = 2 * n * np.einsum("nki,nk->i", J, e)
        delta = -step * grad
        dR, dt = se3_exp(delta[:6])
        R_x, t_x = compose(R_x, t_x, dR, dt)
        s = s * (1 + delta[6:])
        e, J, q = spread_and_jacobian(R_x, t_x, s)
        if np.linalg.norm(delta) < GD_STEP_TOL:
            break
    return {**_edge_result(edge, flange, R_x, t_x), "pixel_spacing": s,
            f"p_{target.frame}_{target.name}": q.mean(axis=0), "steps": steps}


# --- the registry and the comparison ---------------------------------------------------------


_last_hand_eye: list = [None, None]  # (dataset, its hand_eye_baselines): one calibrateCamera


def _hand_eye(ds, method: str) -> dict:
    """One OpenCV method's ``T_flange_camera`` (4x4); the seven share one calibrateCamera."""
    if _last_hand_eye[0] is not ds:
        _last_hand_eye[:] = [ds, hand_eye_baselines(ds)]
    R, t = _last_hand_eye[1][method]
    return {"T_flange_camera": to_matrix(R, t)}


def tracker_robot_opencv(ds, method: str) -> dict:
    """Seed 002's tracker-to-robot step (AX = YB from tracked marker poses) by OpenCV:
    ``T_tracker_marker_i = T_tracker_base * T_base_flange_i * T_flange_marker``.

    calibrateHandEye (eye-to-hand form: the fixed "camera" is the tracker, the "target" the
    marker on the flange; OpenCV wants T_flange_base as "gripper2base" and then returns
    T_base_tracker as "cam2gripper") or calibrateRobotWorldHandEye (T_marker_tracker
    T_tracker_base = T_marker_flange T_flange_base: world = tracker, cam = marker)."""
    import cv2

    robot = next(e for e in ds.edges if e.kind == "stream" and e.parent == "base").stream
    tracked = next(e for e in ds.edges if e.kind == "stream" and e.parent == "tracker")
    times = np.intersect1d(np.round(robot.t, 6), np.round(tracked.stream.t, 6))
    i_r = np.searchsorted(np.round(robot.t, 6), times)
    i_t = np.searchsorted(np.round(tracked.stream.t, 6), times)
    R_bf, t_bf = robot.R[i_r], robot.p[i_r]
    R_tm, t_tm = tracked.stream.R[i_t], tracked.stream.p[i_t]
    R_fb, t_fb = inverse(R_bf, t_bf)
    marker = tracked.child
    if method in HAND_EYE_METHODS:
        R, t = cv2.calibrateHandEye(list(R_fb), list(t_fb[..., None]), list(R_tm),
                                    list(t_tm[..., None]), method=HAND_EYE_METHODS[method])
        return {"T_base_tracker": to_matrix(np.asarray(R), np.asarray(t).reshape(3))}
    R_mt, t_mt = inverse(R_tm, t_tm)
    R_tb, t_tb, R_mf, t_mf = cv2.calibrateRobotWorldHandEye(
        list(R_mt), list(t_mt[..., None]), list(R_fb), list(t_fb[..., None]),
        method=ROBOT_WORLD_METHODS[method])
    return {"T_base_tracker": to_matrix(*inverse(np.asarray(R_tb), np.asarray(t_tb).reshape(3))),
            f"T_flange_{marker}": to_matrix(*inverse(np.asarray(R_mf),
                                                     np.asarray(t_mf).reshape(3)))}


def sphere_centre_as_point(ds) -> dict:
    """Seed 002's sphere method: each circle's centre taken for the sphere centre (a US point
    of an unknown point, the radius ignored), solved by the same engine: the factor is the only
    difference from the joint solve."""
    from factorcal.datasets.rigs import sphere_centre_as_point as convert

    from .solve import calibrate

    with tempfile.TemporaryDirectory() as tmp:
        sol = calibrate(convert(ds.path, Path(tmp) / "as_point"))
    out = {}
    for name, v in sol.problem.variables.items():
        if v.kind == "pose":
            out[name] = to_matrix(*sol.values[name])
    return out


def hand_eye_fixed_opencv(ds, method: str) -> dict:
    """Eye-to-hand by OpenCV (camera fixed in the base, board on the flange): calibrateCamera's
    board poses T_camera_board_i, then calibrateHandEye with T_flange_base_i as "gripper2base"
    (it returns T_base_camera as "cam2gripper"), or calibrateRobotWorldHandEye with
    T_board_camera_i as "world2cam" (T_board_camera T_camera_base = T_board_flange
    T_flange_base: world = camera, cam = board; it returns T_camera_base and T_board_flange)."""
    import cv2

    from .baselines import _views

    R_bf, t_bf, R_cb, t_cb = _views(ds)
    R_fb, t_fb = inverse(R_bf, t_bf)
    if method in HAND_EYE_METHODS:
        R, t = cv2.calibrateHandEye(list(R_fb), list(t_fb[..., None]), list(R_cb),
                                    list(t_cb[..., None]), method=HAND_EYE_METHODS[method])
        return {"T_base_camera": to_matrix(np.asarray(R), np.asarray(t).reshape(3))}
    R_bc_, t_bc_ = inverse(R_cb, t_cb)  # T_board_camera
    R_cb0, t_cb0, R_bdf, t_bdf = cv2.calibrateRobotWorldHandEye(
        list(R_bc_), list(t_bc_[..., None]), list(R_fb), list(t_fb[..., None]),
        method=ROBOT_WORLD_METHODS[method])
    return {"T_base_camera": to_matrix(*inverse(np.asarray(R_cb0), np.asarray(t_cb0).reshape(3))),
            "T_flange_board": to_matrix(*inverse(np.asarray(R_bdf),
                                                 np.asarray(t_bdf).reshape(3)))}


BASELINES = {
    "zphantom_tracked": {
        "seed 002 similar triangles": zphantom_similar_triangles,
        "PLUS LSQR": zphantom_plus_lsqr,
    },
    "bxp": {"seed 004 gradient descent": bxp_gradient_descent},
    "sphere_tracked": {"seed 002 circle centre as the sphere centre": sphere_centre_as_point},
    "dual_robot": {"seed 003 sequential (Tsai)": dual_robot_sequential},
    "handeye": {name: partial(_hand_eye, method=name)
                for name in (*HAND_EYE_METHODS, *ROBOT_WORLD_METHODS)},
    "handeye_fixed": {name: partial(hand_eye_fixed_opencv, method=name)
                      for name in (*HAND_EYE_METHODS, *ROBOT_WORLD_METHODS)},
    "tracker_robot": {name: partial(tracker_robot_opencv, method=name)
                      for name in (*HAND_EYE_METHODS, *ROBOT_WORLD_METHODS)},
}
JOINT = "factorcal joint"


def estimate_errors(estimate: dict, truth: dict) -> dict:
    """Errors of every estimate that truth.yaml has: poses as ``T_true = T_est * Exp(e)`` (GTSAM
    order, rad and m, via montecarlo.pose_error), ``pixel_spacing`` as truth - estimate (m/px)."""
    from .montecarlo import pose_error, truth_matrix

    out = {}
    for name, value in estimate.items():
        if name in truth.get("transforms", {}):
            out[name] = pose_error(value[:3, :3], value[:3, 3], truth_matrix(truth, name))
        elif name == "pixel_spacing" and truth.get("pixel_spacing"):
            out[name] = np.asarray(next(iter(truth["pixel_spacing"].values()))) * 1e-3 - value
    return out


def _joint_estimate(ds) -> dict:
    from .solve import calibrate

    sol = calibrate(ds)
    out = {}
    for v in sol.problem.variables.values():
        x = sol.values[v.name]
        if v.kind == "pose":
            out[v.name] = to_matrix(*x)
        elif v.kind == "spacing":
            out["pixel_spacing"] = np.asarray(x)
    return out


def compare(rig: str, seeds, workdir=None, quiet: bool = True, **rig_kw) -> list[dict]:
    """Each baseline of ``rig`` and the joint solve on the same simulated datasets, one per seed.

    Returns one row per (method, estimate) that truth.yaml knows: ``rig``, ``method``,
    ``estimate`` (e.g. ``T_base1_base2``), ``seeds``, and for poses ``rms_translation_mm``,
    ``rms_rotation_deg`` (RMS over seeds of the error's norm) and ``ratio_translation``,
    ``ratio_rotation`` (baseline / joint); for the spacing ``rms_spacing_um_px`` (the RMS of
    the two components, micrometres per pixel) and ``ratio_spacing``. Joint rows come first,
    for the estimates that some baseline gives."""
    from tqdm import tqdm

    from factorcal.datasets.rigs import simulate

    seeds = list(seeds)
    methods = {JOINT: _joint_estimate, **BASELINES[rig]}
    errs: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(workdir or tmp)
        for seed in tqdm(seeds, desc=rig, disable=quiet):
            d = simulate(rig, root / f"{rig}_{seed}", seed=seed, **rig_kw)
            truth = yaml.safe_load((d / "truth.yaml").read_text())
            ds = load_dataset(d)
            for method, fn in methods.items():
                for name, e in estimate_errors(fn(ds), truth).items():
                    errs.setdefault((method, name), []).append(e)
    rows = []
    compared = {name for method, name in errs if method != JOINT}
    for (method, name), e in errs.items():
        if name not in compared:  # the joint solve's nuisance unknowns (T_base_board, ...)
            continue
        e = np.asarray(e)
        row = {"rig": rig, "method": method, "estimate": name, "seeds": len(e)}
        if name == "pixel_spacing":
            row["rms_spacing_um_px"] = float(np.sqrt(np.mean(e**2)) * 1e6)
        else:
            row["rms_translation_mm"] = float(np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, 1))) * 1e3)
            row["rms_rotation_deg"] = float(np.degrees(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, 1)))))
        rows.append(row)
    joint = {r["estimate"]: r for r in rows if r["method"] == JOINT}
    for r in rows:
        j = joint.get(r["estimate"])
        if j is None:
            continue
        for key, ratio in (("rms_translation_mm", "ratio_translation"),
                           ("rms_rotation_deg", "ratio_rotation"),
                           ("rms_spacing_um_px", "ratio_spacing")):
            if key in r:
                r[ratio] = r[key] / j[key]
    return rows


def table(rows) -> list[str]:
    """Markdown lines of ``compare``'s rows: rig, method, estimate, RMS, ratio to joint."""
    lines = ["| rig | method | estimate | RMS error | ratio to joint |", "|---|---|---|---|---|"]
    for r in rows:
        if "rms_spacing_um_px" in r:
            err = f"{r['rms_spacing_um_px']:.3f} um/px"
            ratio = f"{r.get('ratio_spacing', float('nan')):.2f}"
        else:
            err = f"{r['rms_translation_mm']:.3f} mm / {r['rms_rotation_deg']:.3f} deg"
            ratio = (f"{r.get('ratio_translation', float('nan')):.2f}, "
                     f"{r.get('ratio_rotation', float('nan')):.2f}")
        lines.append(f"| {r['rig']} | {r['method']} | {r['estimate']} | {err} | {ratio} |")
    return lines
