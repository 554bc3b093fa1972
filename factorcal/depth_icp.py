"""Relative pose of two depth cameras from their point clouds, with its covariance.

Seed 003's depth-only method: camera 1 (on robot 1) and camera 2 (on robot 2) see one static
scene; registering camera 2's cloud onto camera 1's gives ``T_camera1_camera2`` at that pair of
robot poses, which closes the chain ``camera1 -> flange1 -> base1 -> base2 -> flange2 ->
camera2`` through the unknown ``T_base1_base2`` (a pose-loop factor, DESIGN §4 "relative pose
with information").

Registration (open3d)
    Both clouds are voxel-downsampled, normals estimated (oriented towards each camera).
    Without a start, FPFH features + RANSAC (``registration_ransac_based_on_feature_matching``)
    give a coarse pose; with one (the chain's current estimate) it is used directly. Then
    point-to-plane ICP (``registration_icp``), source = camera 2's cloud, target = camera 1's,
    so the result maps camera-2 points into camera 1: ``T_camera1_camera2``.

Covariance
    open3d's ``get_information_matrix_from_point_clouds`` returns ``sum_k G_k^T G_k`` with
    ``G_k = [-[q_k]x, I]`` (3x6, ``q_k`` the target point; read from open3d's Registration.cpp:
    rows ``[0, z, -y, 1, 0, 0]``, ``[-z, 0, x, 0, 1, 0]``, ``[y, -x, 0, 0, 0, 1]``), i.e. the
    Gauss-Newton information of POINT-TO-POINT residuals for the 6-vector ``xi = [omega; v]``
    (rotation first, as GTSAM) of a LEFT perturbation in the target (camera 1) frame:
    ``q -> q + omega x q + v``, ``T -> Exp(xi) T``. It is unscaled (unit residual variance).

    Our ICP minimises POINT-TO-PLANE residuals ``r_k = n_k . (T p_k - q_k)`` (after dropping
    correspondences whose normals disagree by more than ``NORMAL_GATE_DEG``: a surface one
    camera sees and the other does not is otherwise pulled onto its neighbour), whose
    information for the same ``xi`` is ``H = sum_k J_k^T J_k``, ``J_k = [(T p_k x n_k)^T,
    n_k^T]``. Each residual is ``r_k = s_k - e_t(k)``: the source point's noise along the normal
    (variance ``var_s``, independent) minus the target point's (``var_t``), which every source
    point matched to that target point shares. To first order the estimate's covariance is::

        Sigma_left = H^-1 (var_s H + var_t G^T G) H^-1,   G_j = sum_{k: t(k) = j} J_k

    (``H^-1 * sigma^2`` when no target point is shared). ``var_s`` and ``var_t`` are each
    cloud's own noise along its normals (:func:`surface_noise`, robust, from local plane fits),
    not the correspondences' RMSE: nearest-neighbour matching favours the target points whose
    noise is small, so the RMSE underestimates the noise (by ~15 % in std here); the RMSE is a
    floor (it also holds what sampling and curvature add).

    Measured (12 noise draws per scene, depth noise 3 mm at 1 m growing with z^2, 5 % dropouts;
    tests/test_depth.py runs one scene): the mean NEES / 6 of the ICP errors is 0.7-1.4 over
    scenes with this covariance, 0.8-1.7 with ``(var_s + var_t) H^-1`` (shared target points
    ignored), and 15-120 with open3d's point-to-point information scaled by
    ``inlier_rmse^2 / 3``: that matrix also counts the directions in which a surface slides
    along itself as measured, so it is far too optimistic for a covariance (it was made to
    weight pose-graph edges). It is kept as ``covariance_open3d`` for comparison; the factor
    uses ``covariance``. At 6 mm at 1 m the covariance is optimistic (NEES / 6 1.1-3.0): the
    nearest-neighbour matching of noisy clouds adds scatter that the first-order model lacks.

    Conversion to the engine's convention (``T_meas = T_true * Exp(delta)``, right
    perturbation, GTSAM order): ``Exp(xi) T = T Exp(Ad(T^-1) xi)``, so
    ``Sigma_right = Ad(T^-1) Sigma_left Ad(T^-1)^T``.

Units: metres and radians throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .lie import adjoint, compose, inverse, se3_log, to_matrix

#: Voxel size of the downsampled clouds, metres (a 160x120 depth image at 0.6 m spans ~4 mm/px).
VOXEL_M = 0.006
#: Normal estimation radius and neighbour cap (open3d KDTreeSearchParamHybrid).
NORMAL_RADIUS_VOXELS = 3.0
NORMAL_MAX_NN = 30
#: Global registration: its own voxel size, FPFH feature radius and neighbour cap, RANSAC
#: inlier distance (in its voxels).
GLOBAL_VOXEL_M = 0.012
FPFH_RADIUS_VOXELS = 5.0
FPFH_MAX_NN = 100
RANSAC_DISTANCE_VOXELS = 1.5
RANSAC_ITERATIONS = 100000
RANSAC_CONFIDENCE = 0.999
#: ICP: coarse passes (voxel m, or None for the ICP voxel; correspondence gate m) with wide
#: gates, then the fine pass whose correspondences give the covariance (a gate of one voxel
#: keeps the parts one camera alone sees out).
ICP_COARSE_STAGES = ((0.012, 0.04), (None, 0.02))
ICP_FINE_GATE_VOXELS = 1.0
FINE_GATE_SIGMAS = 3.0
#: Surface noise: points beyond this many robust sigmas of their local plane are left out.
SURFACE_NOISE_CUT = 4.0
ICP_MAX_ITERATIONS = 30
#: Correspondences whose normals (both oriented towards their cameras) differ by more than
#: this are dropped, then ICP is run again, NORMAL_ROUNDS times.
NORMAL_GATE_DEG = 30.0
NORMAL_ROUNDS = 2
ICP_RELATIVE_TOL = 1e-6
#: A registration with fewer correspondences than this, or a smaller overlap (fitness), fails.
MIN_CORRESPONDENCES = 200
MIN_FITNESS = 0.2
#: Two global matches agree on T_base1_base2 within these.
CONSENSUS_MM = 10.0
CONSENSUS_DEG = 1.0
#: Pairs that must agree before the chain starts from them; from a rough start every pair is
#: registered first and the largest agreeing set wins (a pair now and then slides into a
#: wrong minimum, and two such can agree).
CONSENSUS_PAIRS = 3
POSE_DOF = 6


@dataclass
class Registration:
    """One pair's measurement ``T_camera1_camera2`` (SI) and its covariance."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) metres
    #: (6, 6) of delta in T_meas = T_true * Exp(delta), GTSAM order (rot rad, trans m), from
    #: the point-to-plane information and the clouds' noise (see module docstring)
    covariance: np.ndarray
    #: sigma_r^2 H^-1 (independent point-to-plane residuals of one variance)
    covariance_hessian: np.ndarray
    shared_targets: float  # correspondences per distinct target point
    #: the same from open3d's point-to-point information matrix scaled by inlier_rmse^2 / 3
    covariance_open3d: np.ndarray
    information_open3d: np.ndarray  # open3d's unscaled matrix, left perturbation, camera 1
    rmse_plane: float  # point-to-plane RMSE of the fine pass's correspondences, metres
    rmse_point: float  # open3d's inlier_rmse (point-to-point distances), metres
    fitness: float  # share of the source points with a kept correspondence
    correspondences: int
    global_start: bool  # True when the start came from FPFH + RANSAC

    @property
    def matrix(self) -> np.ndarray:
        return to_matrix(self.R, self.t)


class RegistrationError(RuntimeError):
    """Two clouds that do not register (too little overlap, or no global match)."""


def prepare(points: np.ndarray, voxel: float = VOXEL_M) -> o3d.geometry.PointCloud:
    """A camera-frame cloud (N, 3) metres -> voxel-downsampled open3d cloud with normals
    oriented towards the camera (the origin)."""
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=NORMAL_RADIUS_VOXELS * voxel, max_nn=NORMAL_MAX_NN))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return pc


def prepare_like(cloud, voxel: float):
    """A coarser copy of a prepared cloud (downsampled, normals re-estimated and oriented)."""
    d = cloud.voxel_down_sample(voxel)
    d.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=NORMAL_RADIUS_VOXELS * voxel, max_nn=NORMAL_MAX_NN))
    d.orient_normals_towards_camera_location(np.zeros(3))
    return d


def global_start(source, target, voxel: float = GLOBAL_VOXEL_M, seed: int = 0) -> np.ndarray:
    """Coarse 4x4 ``T_target_source`` from FPFH features and RANSAC (open3d), no prior; the
    clouds are downsampled again to ``voxel`` (features need a coarser scale than ICP)."""
    o3d.utility.random.seed(seed)
    reg = o3d.pipelines.registration
    down = []
    for pc in (source, target):
        d = prepare_like(pc, voxel)
        f = reg.compute_fpfh_feature(d, o3d.geometry.KDTreeSearchParamHybrid(
            radius=FPFH_RADIUS_VOXELS * voxel, max_nn=FPFH_MAX_NN))
        down.append((d, f))
    (s, fs), (t, ft) = down
    dist = RANSAC_DISTANCE_VOXELS * voxel
    result = reg.registration_ransac_based_on_feature_matching(
        s, t, fs, ft, True, dist, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(RANSAC_ITERATIONS, RANSAC_CONFIDENCE))
    if len(result.correspondence_set) < 3:
        raise RegistrationError("FPFH + RANSAC found no consistent match")
    return np.asarray(result.transformation)


def register(points1: np.ndarray, points2: np.ndarray, start: np.ndarray | None = None,
             voxel: float = VOXEL_M, seed: int = 0, coarse: bool = True) -> Registration:
    """Register camera 2's cloud onto camera 1's: ``T_camera1_camera2`` and its covariance.

    ``points1`` / ``points2``: (N, 3) metres in each camera's frame. ``start``: a 4x4 guess of
    ``T_camera1_camera2`` (e.g. the chain's current estimate), or None for FPFH + RANSAC.
    ``coarse``: run the coarse ICP passes first (for a start some cm / deg off; from a start
    within a few mm they can slide the table-top scene into a wrong minimum, so leave them out).
    Raises RegistrationError when the clouds do not overlap enough.
    """
    target, source = prepare(points1, voxel), prepare(points2, voxel)
    n_source = len(source.points)
    is_global = start is None
    T0 = global_start(source, target, seed=seed) if is_global else np.asarray(start, float)
    reg = o3d.pipelines.registration
    plane = reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(relative_fitness=ICP_RELATIVE_TOL,
                                      relative_rmse=ICP_RELATIVE_TOL,
                                      max_iteration=ICP_MAX_ITERATIONS)
    T = T0
    # coarse to fine: a start some cm / deg off still converges
    for v, g in ICP_COARSE_STAGES if coarse or is_global else ():
        s_v, t_v = (source, target) if v is None else (prepare_like(source, v),
                                                       prepare_like(target, v))
        T = np.asarray(reg.registration_icp(s_v, t_v, g, T, plane, crit).transformation)
    # the fine gate: one voxel, or wider when the noise is (a tight gate trims the residuals'
    # distribution, which the covariance below does not model)
    var_s, var_t = surface_noise(source) ** 2, surface_noise(target) ** 2
    gate = max(ICP_FINE_GATE_VOXELS * voxel, FINE_GATE_SIGMAS * np.sqrt(var_s + var_t))
    T = np.asarray(reg.registration_icp(source, target, gate, T, plane, crit).transformation)
    for _ in range(NORMAL_ROUNDS):
        # keep the source points whose match faces the same way: a surface one camera sees and
        # the other does not (a box side) is otherwise pulled onto the nearest other surface
        ev = reg.evaluate_registration(source, target, gate, T)
        corr = np.asarray(ev.correspondence_set)
        ns = np.asarray(source.normals)[corr[:, 0]] @ T[:3, :3].T
        nt = np.asarray(target.normals)[corr[:, 1]]
        keep = corr[np.einsum("ij,ij->i", ns, nt) > np.cos(np.radians(NORMAL_GATE_DEG)), 0]
        source = source.select_by_index(keep.tolist())
        T = np.asarray(reg.registration_icp(source, target, gate, T, plane,
                                            crit).transformation)
    ev = reg.evaluate_registration(source, target, gate, T)
    corr = np.asarray(ev.correspondence_set)
    fitness = len(corr) / max(n_source, 1)  # of the whole source, not the kept points
    if len(corr) < MIN_CORRESPONDENCES or fitness < MIN_FITNESS:
        raise RegistrationError(f"ICP overlap too small: {len(corr)} correspondences, "
                                f"fitness {fitness:.2f}")
    R, t = T[:3, :3], T[:3, 3]
    p = np.asarray(source.points)[corr[:, 0]] @ R.T + t  # source points in camera 1
    q = np.asarray(target.points)[corr[:, 1]]
    n = np.asarray(target.normals)[corr[:, 1]]
    r = np.einsum("ij,ij->i", n, p - q)
    J = np.concatenate([np.cross(p, n), n], axis=1)  # d r / d xi (left, camera 1 frame)
    H = J.T @ J
    sigma2_rmse = float(r @ r) / (len(r) - POSE_DOF)
    # Each residual is r_k = s_k - e_t(k): the source point's noise along the normal (own) and
    # the target point's (shared by every source point matched to it). Their variances are the
    # clouds' own noise along their normals (the residuals' RMSE is lower: each source point
    # takes the nearest target point, which favours small residuals); never below the RMSE,
    # which also holds what sampling and curvature add.
    scale = max(1.0, sigma2_rmse / max(var_s + var_t, 1e-300))
    var_s, var_t = var_s * scale, var_t * scale
    G = np.zeros((len(target.points), POSE_DOF))
    np.add.at(G, corr[:, 1], J)  # sum of the Jacobians of the residuals sharing a target point
    Hi = np.linalg.inv(H)
    sigma2 = var_s + var_t
    info_o3d = np.asarray(reg.get_information_matrix_from_point_clouds(source, target, gate, T))
    Ad = adjoint(*inverse(R, t))  # left xi (camera 1) -> right delta
    cov_hessian = Ad @ (sigma2 * Hi) @ Ad.T
    cov = Ad @ (Hi @ (var_s * H + var_t * (G.T @ G)) @ Hi) @ Ad.T
    cov_o3d = Ad @ (ev.inlier_rmse**2 / 3.0 * np.linalg.inv(info_o3d)) @ Ad.T
    return Registration(R=R.copy(), t=t.copy(), covariance=_sym(cov),
                        covariance_hessian=_sym(cov_hessian),
                        shared_targets=float(len(corr) / len(np.unique(corr[:, 1]))),
                        covariance_open3d=_sym(cov_o3d), information_open3d=info_o3d,
                        rmse_plane=float(np.sqrt(sigma2)), rmse_point=float(ev.inlier_rmse),
                        fitness=float(fitness), correspondences=int(len(corr)),
                        global_start=is_global)


def surface_noise(cloud, k: int = 12) -> float:
    """Std of a cloud's points along their normals, from the plane of their k nearest
    neighbours: ``e_i = n_i . (q_i - mean of its neighbours) * sqrt(k / (k + 1))`` (the
    neighbours' mean has noise sigma^2 / k); RMS of the e_i within ``SURFACE_NOISE_CUT`` robust
    sigmas (1.4826 median |e|)."""
    from scipy.spatial import cKDTree

    q, n = np.asarray(cloud.points), np.asarray(cloud.normals)
    _, idx = cKDTree(q).query(q, k + 1)
    e = np.einsum("ij,ij->i", n, q - q[idx[:, 1:]].mean(axis=1)) * np.sqrt(k / (k + 1))
    # the RMS (least squares needs the second moment: noise that grows with depth has heavier
    # tails than its median says) of the points within 4 robust sigmas (edges, corners left out)
    robust = 1.4826 * np.median(np.abs(e))
    return float(np.sqrt(np.mean(e[np.abs(e) <= SURFACE_NOISE_CUT * robust] ** 2)))


def _sym(C):
    return 0.5 * (C + C.T)


def register_pairs(points1: list, points2: list, T_base1_camera1: list, T_base2_camera2: list,
                   start_base1_base2: np.ndarray | None = None, voxel: float = VOXEL_M,
                   quiet: bool = True) -> tuple[list, np.ndarray]:
    """Register every pair, each ICP started from the chain's current estimate.

    ``T_base1_camera1[k]`` / ``T_base2_camera2[k]``: (R, t) of each camera in its robot's base
    at pair k (measured kinematics times the hand-eye). ``start_base1_base2``: a 4x4 guess of
    ``T_base1_base2`` (e.g. the cell's layout, ~1 cm / 1 deg off: ICP's basin is narrow on a
    table-top scene), or None for FPFH + RANSAC. From a guess every pair is registered and
    the largest set that agrees on ``T_base1_base2`` (``CONSENSUS_MM``, ``CONSENSUS_DEG``, at
    least ``CONSENSUS_PAIRS``) gives the estimate; without one, pairs are matched globally
    until ``CONSENSUS_PAIRS`` agree (a global match between views from opposite sides is
    often wrong, a start at the edge of the basin now and then). Every pair then starts at
    ``T_camera1_base1 * T_base1_base2 * T_base2_camera2`` (fine ICP only), with the estimate
    updated by each registered pair; a pair whose result disagrees with the estimate (a wrong minimum) is left out. Returns the
    registrations (None for a pair that failed) and the final ``T_base1_base2`` as a 4x4 (the
    pairs' simple average; the factor graph does the real estimate).
    """
    from scipy.spatial.transform import Rotation
    from tqdm import tqdm

    n = len(points1)
    out: list = [None] * n

    def base_pose(k, res):  # T_base1_base2 = T_base1_camera1 T_camera1_camera2 T_camera2_base2
        (Ra, ta), (Rb, tb) = T_base1_camera1[k], T_base2_camera2[k]
        return compose(*compose(Ra, ta, res.R, res.t), *inverse(Rb, tb))

    candidates = []
    for k in tqdm(range(n), desc="depth: first match", disable=quiet):
        start = None
        if start_base1_base2 is not None:
            (Ra, ta), (Rb, tb) = T_base1_camera1[k], T_base2_camera2[k]
            R0, t0 = np.asarray(start_base1_base2)[:3, :3], np.asarray(start_base1_base2)[:3, 3]
            start = to_matrix(*compose(*inverse(Ra, ta), *compose(R0, t0, Rb, tb)))
        try:
            res = register(points1[k], points2[k], start, voxel, seed=k)
        except RegistrationError:
            continue
        candidates.append(base_pose(k, res))
        if start is None and _largest_cluster(candidates)[1] >= CONSENSUS_PAIRS:
            break  # global matches are slow: stop at the first consensus
    (R0, t0), size = _largest_cluster(candidates) if candidates else ((None, None), 0)
    if size < CONSENSUS_PAIRS:
        raise RegistrationError(f"no {CONSENSUS_PAIRS} pairs of depth views agree on "
                                "T_base1_base2")
    estimate = (R0, t0)
    R_all, t_all = [], []
    for k in tqdm(range(n), desc="depth ICP", disable=quiet):
        (Ra, ta), (Rb, tb) = T_base1_camera1[k], T_base2_camera2[k]
        start = to_matrix(*compose(*inverse(Ra, ta), *compose(*estimate, Rb, tb)))
        try:
            res = register(points1[k], points2[k], start, voxel, seed=k, coarse=False)
        except RegistrationError:
            continue
        Rk, tk = base_pose(k, res)
        if not _agree(Rk, tk, *estimate):  # a wrong minimum: the pair is left out
            continue
        out[k] = res
        R_all.append(Rk)
        t_all.append(tk)
        estimate = (Rotation.from_matrix(np.stack(R_all)).mean().as_matrix(),
                    np.mean(t_all, axis=0))
    if not R_all:
        raise RegistrationError("no pair of depth views registered")
    return out, to_matrix(*estimate)


def _largest_cluster(poses):
    """The mean of the largest set of poses that agree with one of them, and its size."""
    from scipy.spatial.transform import Rotation

    best = max(([q for q in poses if _agree(*q, *p)] for p in poses), key=len)
    R = Rotation.from_matrix(np.stack([q[0] for q in best])).mean().as_matrix()
    return (R, np.mean([q[1] for q in best], axis=0)), len(best)


def _agree(Ra, ta, Rb, tb) -> bool:
    """Two estimates of T_base1_base2 within CONSENSUS_MM and CONSENSUS_DEG."""
    from scipy.spatial.transform import Rotation

    return bool(np.linalg.norm(ta - tb) < CONSENSUS_MM * 1e-3 and np.degrees(
        Rotation.from_matrix(Rb.T @ Ra).magnitude()) < CONSENSUS_DEG)


def pose_error(R_est, t_est, R_true, t_true) -> np.ndarray:
    """Right-perturbation error ``Log(T_true^-1 T_est)`` (6,), GTSAM order, SI."""
    Ri, ti = inverse(R_true, t_true)
    R, t = compose(Ri, ti, R_est, t_est)
    return se3_log(R[None], t[None])[0]
