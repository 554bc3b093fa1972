"""Synthetic depth cameras (open3d ray casting) and seed 003's depth-only dual-robot rig.

Scene
    A table (0.8 x 0.8 m top at z = 0 of base 1) between the two robots with boxes, cylinders,
    cones and spheres on it, built from open3d primitives (:func:`scene_mesh`). Cones and
    spheres show the same surface to both robots' sides, so the two cameras share surfaces that
    fix every direction of the registration, not only the table plane (boxes show each side
    their own faces: with boxes alone the registration slid by centimetres along the line
    joining the robots).

Depth camera
    Pinhole (``fx, fy, cx, cy`` in pixels, OpenCV axes: z forward, x right, y down), rendered
    with ``open3d.t.geometry.RaycastingScene`` (:func:`render_depth`: the ray through pixel
    ``(u, v)`` is ``R_world_camera K^-1 [u, v, 1]``, so ``t_hit`` is the depth z). Noise
    (:func:`noisy_depth`): Gaussian along z with std ``sigma_1m * z^2`` (z in metres; the
    structured-light / stereo law, RealSense-like), and a share of pixels dropped (no return,
    depth 0). :func:`depth_to_points` back-projects with open3d's ``create_from_depth_image``.

Rig ``dual_robot_depth`` (seed 003's RGB-D depth-only method)
    Two KUKAs 1.2 m apart facing each other (as ``rig_dual_robot``), each with a depth camera
    on its flange (hand-eye known: calibrated before, seed 003's first step). At each of n
    pairs both robots hold a pose from which their cameras see the table from their own side;
    camera 2's cloud is registered onto camera 1's (``factorcal.depth_icp``) and the result is
    written as the stream ``camera1 -> camera2`` (``depth_icp.csv``) with its per-sample 6x6
    covariance in the columns ``c00..c55`` (``factorcal.dataset.COV_COLUMNS``). Unknown:
    ``T_base1_base2``. With ``mixed=True`` the same cell also carries a checkerboard seen by
    both cameras (hand-eyes and board pose unknown, as ``rig_dual_robot``) and touching pointer
    tips (as ``rig_pointer_touch``): board, tips and depth in one graph.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from factorcal import depth_icp
from factorcal.dataset import COV_COLUMNS
from factorcal.lie import compose, inverse, to_matrix

from .rigs import (BOARD, CORNER_SIGMA_PX, MM, ROBOT_SIGMA, RigWriter, _add_touch_parts,
                   _board_points, _board_target, _camera_intrinsics, _camera_views, _corner_rows,
                   _hand_camera, _quat_wxyz, _touch_poses)

#: Depth image size and focal length (pixels): small images keep ICP fast (~60 deg across).
DEPTH_SIZE = (160, 120)
DEPTH_FOCAL_PX = 140.0
#: Depth noise std at 1 m (metres); it grows with z^2 (a RealSense D4xx is ~2-4 mm at 1 m).
DEPTH_SIGMA_1M = 3e-3
#: Share of pixels without a depth return.
DEPTH_DROPOUT = 0.05
#: How far (1 sigma) the bases sit from the nominal layout the ICP chain starts from.
LAYOUT_DEG = 1.0
LAYOUT_M = 0.01
#: The scene centre the cameras look at, base-1 frame (metres).
SCENE_CENTRE = np.array([0.6, 0.0, 0.05])


def depth_intrinsics(size=DEPTH_SIZE, focal=DEPTH_FOCAL_PX) -> np.ndarray:
    """3x3 pinhole matrix of the depth camera, principal point at the image centre."""
    w, h = size
    return np.array([[focal, 0.0, (w - 1) / 2.0], [0.0, focal, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def scene_mesh(rng=None) -> o3d.geometry.TriangleMesh:
    """The static scene in base 1 (metres): a table top and six objects on it, each moved by a
    few mm / deg when ``rng`` is given (a different scene per seed)."""
    rng = np.random.default_rng(0) if rng is None else rng
    g = o3d.geometry.TriangleMesh
    parts = []

    def place(mesh, xy, z0, yaw_deg=0.0):
        mesh.compute_vertex_normals()
        R = Rotation.from_euler("z", yaw_deg + rng.normal() * 3, degrees=True).as_matrix()
        mesh.rotate(R, center=np.zeros(3))
        mesh.translate([xy[0] + rng.normal() * 0.005, xy[1] + rng.normal() * 0.005, z0])
        parts.append(mesh)

    table = g.create_box(0.8, 0.8, 0.04)
    table.translate([-0.4, -0.4, -0.04])
    place(table, SCENE_CENTRE[:2], 0.0)

    def box(wx, wy, wz):
        b = g.create_box(wx, wy, wz)
        b.translate([-wx / 2, -wy / 2, 0.0])
        return b

    def cylinder(r, h):
        c = g.create_cylinder(radius=r, height=h, resolution=40, split=2)
        c.translate([0, 0, h / 2])  # open3d's cylinder is centred on the origin, axis z
        return c

    def sphere(r):
        s = g.create_sphere(radius=r, resolution=30)
        s.translate([0, 0, r])
        return s

    cx, cy = SCENE_CENTRE[:2]
    place(box(0.12, 0.08, 0.22), (cx - 0.12, cy + 0.12), 0.0, 30.0)
    place(box(0.06, 0.16, 0.12), (cx + 0.12, cy - 0.12), 0.0, -20.0)
    place(box(0.20, 0.05, 0.08), (cx + 0.02, cy + 0.28), 0.0, 5.0)
    place(cylinder(0.04, 0.25), (cx + 0.05, cy + 0.12), 0.0)
    place(cylinder(0.025, 0.15), (cx - 0.15, cy - 0.20), 0.0)
    place(sphere(0.05), (cx - 0.05, cy - 0.08), 0.0)
    place(sphere(0.035), (cx + 0.18, cy + 0.04), 0.0)
    # cones and spheres show the same surface to both robots' sides (a box shows each side
    # its own faces): they fix the registration along the line joining the robots
    place(sphere(0.04), (cx + 0.25, cy - 0.25), 0.0)
    place(g.create_cone(radius=0.06, height=0.10, resolution=40), (cx - 0.25, cy + 0.05), 0.0)
    place(g.create_cone(radius=0.045, height=0.14, resolution=40), (cx + 0.22, cy + 0.22), 0.0)
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    return mesh


def raycasting_scene(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def render_depth(scene, K: np.ndarray, size, R_world_camera, p_world_camera) -> np.ndarray:
    """Noise-free depth image (h, w), metres along the camera's z; 0 where no surface is hit."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_world = d_cam.reshape(-1, 3) @ np.asarray(R_world_camera).T  # camera z = 1 per ray
    rays = np.concatenate([np.broadcast_to(p_world_camera, d_world.shape), d_world], axis=1)
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    depth = np.where(np.isfinite(hit), hit, 0.0).reshape(h, w)
    return depth


def noisy_depth(depth: np.ndarray, rng, sigma_1m: float = DEPTH_SIGMA_1M,
                dropout: float = DEPTH_DROPOUT) -> np.ndarray:
    """Depth with Gaussian noise of std ``sigma_1m * z^2`` (z in m) and ``dropout`` of the
    returns removed (0)."""
    out = depth + rng.normal(size=depth.shape) * sigma_1m * depth**2
    out[(depth <= 0) | (rng.random(depth.shape) < dropout)] = 0.0
    return out


def depth_to_points(depth: np.ndarray, K: np.ndarray, max_depth: float = 3.0) -> np.ndarray:
    """Back-projection of a depth image (metres, 0 = none) to camera-frame points (N, 3)."""
    h, w = depth.shape
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    img = o3d.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32))
    pc = o3d.geometry.PointCloud.create_from_depth_image(img, intr, depth_scale=1.0,
                                                         depth_trunc=max_depth)
    return np.asarray(pc.points)


def look_at(centre, target, up=(0.0, 0.0, 1.0), roll_deg=0.0) -> np.ndarray:
    """R_world_camera of a camera at ``centre`` whose z axis points at ``target``, image
    down (y) towards the world's -up, turned by ``roll_deg`` about its own z."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z]) @ Rotation.from_euler("z", roll_deg, degrees=True).as_matrix()


def camera_view(rng, azimuth_deg: float, spread_deg: float = 45.0):
    """A depth camera pose in base 1 looking at the scene from the side ``azimuth_deg`` (180:
    robot 1's side, 0: robot 2's), 25-45 deg from vertical, 0.55-0.75 m away."""
    tilt = np.radians(rng.uniform(25, 45))
    az = np.radians(azimuth_deg + rng.uniform(-spread_deg, spread_deg))
    dist = rng.uniform(0.55, 0.75)
    c = SCENE_CENTRE + dist * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az),
                                        np.cos(tilt)])
    aim = SCENE_CENTRE + rng.normal(size=3) * np.array([0.03, 0.03, 0.01])
    return look_at(c, aim, roll_deg=rng.uniform(-20, 20)), c


def _cov_cells(C: np.ndarray) -> list[str]:
    """A covariance (SI) as the CSV's c<i><j> cells in mm (translation) and rad."""
    S = np.array([1.0] * 3 + [1.0 / MM] * 3)
    Cu = C * S[:, None] * S[None, :]
    return [f"{Cu[int(c[1]), int(c[2])]:.9e}" for c in COV_COLUMNS]


def _measured_stream(w: RigWriter, parent, child, file, t, R, p, cov):
    """A stream written as measured (no noise added here) with per-sample covariance columns."""
    rows = [[f"{ti:.6f}", *(f"{x / MM:.9f}" for x in pi), *(f"{x:.12f}" for x in _quat_wxyz(Ri)),
             *_cov_cells(Ci)] for ti, Ri, pi, Ci in zip(t, R, p, cov)]
    w.files[file] = (["t", "x", "y", "z", "qw", "qx", "qy", "qz", *COV_COLUMNS], rows)
    w.transforms.append({"parent": parent, "child": child, "stream": file})


def _robot_meas(w: RigWriter, R, p):
    """The kinematics a robot reports for flange poses (R, p): T_true * Exp(delta)."""
    from factorcal.lie import se3_exp

    n = len(R)
    delta = np.concatenate([w.rng.normal(size=(n, 3)) * np.radians(ROBOT_SIGMA["rotation_deg"]),
                            w.rng.normal(size=(n, 3)) * ROBOT_SIGMA["translation"] * MM], axis=1)
    return compose(R, p, *se3_exp(delta))


def rig_dual_robot_depth(rng, seed, n=8, depth_sigma_1m=DEPTH_SIGMA_1M,
                         dropout=DEPTH_DROPOUT, mixed=False, n_board=12, n_touch=15,
                         layout_start=True):
    """Seed 003's depth-only base registration (see the module docstring).

    ``layout_start``: the ICP chain starts from the nominal layout (1.2 m, facing each other;
    the truth is ``LAYOUT_M`` / ``LAYOUT_DEG`` off it, 1 sigma); False: from FPFH + RANSAC
    global matches (slow, several seconds a pair, and often wrong between opposite views)."""
    w = RigWriter("dual_robot_depth" + ("_mixed" if mixed else ""), seed, rng)
    # set up to the layout (1.2 m apart, facing each other) with a tape measure: ~1 cm, 1 deg
    R_b1b2 = Rotation.from_euler("z", 180 + rng.normal() * LAYOUT_DEG, degrees=True).as_matrix()
    p_b1b2 = np.array([1.2, 0.0, 0.0]) + rng.normal(size=3) * LAYOUT_M
    w.unknown("base1", "base2", R_b1b2, p_b1b2)
    R_b2b1, p_b2b1 = inverse(R_b1b2, p_b1b2)
    hand = [_hand_camera(rng), _hand_camera(rng)]  # T_flange_camera of each robot
    mesh = scene_mesh(rng)
    scene = raycasting_scene(mesh)
    K = depth_intrinsics()
    # --- the depth pairs: both robots still at pose k, each camera renders its view
    views = [[camera_view(rng, 180.0) for _ in range(n)], [camera_view(rng, 0.0) for _ in range(n)]]
    t_pair = np.arange(n) * 1.0
    R_bc, p_bc, clouds, R_bf_meas, p_bf_meas = [], [], [], [], []
    for k in range(2):
        R_wc = np.stack([v[0] for v in views[k]])  # in base 1
        p_wc = np.stack([v[1] for v in views[k]])
        if k == 0:
            Rb, pb = R_wc, p_wc
        else:
            Rb, pb = compose(R_b2b1, p_b2b1, R_wc, p_wc)
        R_bc.append(Rb)
        p_bc.append(pb)
        clouds.append([depth_to_points(noisy_depth(render_depth(scene, K, DEPTH_SIZE, R, p), rng,
                                                   depth_sigma_1m, dropout), K)
                       for R, p in zip(R_wc, p_wc)])
        R_bf, p_bf = compose(Rb, pb, *inverse(*hand[k]))
        Rm, pm = _robot_meas(w, R_bf, p_bf)
        R_bf_meas.append(Rm)
        p_bf_meas.append(pm)
    # the registration as a user would run it: from the measured kinematics and hand-eyes
    cam_meas = [[compose(R_bf_meas[k][i], p_bf_meas[k][i], *hand[k]) for i in range(n)]
                for k in range(2)]
    start = None
    if layout_start:  # the layout the cell was set up to: 1.2 m apart, facing each other
        start = to_matrix(Rotation.from_euler("z", 180, degrees=True).as_matrix(),
                          np.array([1.2, 0.0, 0.0]))
    regs, _ = depth_icp.register_pairs(clouds[0], clouds[1], cam_meas[0], cam_meas[1], start)
    ok = [i for i, r in enumerate(regs) if r is not None]
    # --- the other measurements of the mixed cell: board views, then touching tips
    t_board = 100.0 + np.arange(n_board) if mixed else np.zeros(0)
    t_touch = 200.0 + np.arange(n_touch) if mixed else np.zeros(0)
    extra_R = [[], []]
    extra_p = [[], []]
    if mixed:
        pts = _board_points(BOARD["rows"], BOARD["cols"], BOARD["square_mm"] * MM)
        R_b1w = Rotation.from_euler("xyz", [180, 0, rng.uniform(-30, 30)],
                                    degrees=True).as_matrix()
        p_b1w = np.array([0.55, -0.1, 0.0]) + rng.normal(size=3) * 0.02
        w.unknown("base1", "board", R_b1w, p_b1w)
        R_b2w, p_b2w = compose(R_b2b1, p_b2b1, R_b1w, p_b1w)
        for k, (R_bw, p_bw) in enumerate([(R_b1w, p_b1w), (R_b2w, p_b2w)]):
            Kc = _camera_intrinsics(rng)
            Rc, pc, uv = _camera_views(rng, n_board, R_bw, p_bw, Kc, pts)
            Rf, pf = compose(Rc, pc, *inverse(*hand[k]))
            extra_R[k].append(Rf)
            extra_p[k].append(pf)
            w.sensors[f"cam{k + 1}"] = {
                "kind": "camera", "frame": f"camera{k + 1}", "model": "opencv5",
                "intrinsics": {kk: (float(v) if kk != "dist" else [float(x) for x in v])
                               for kk, v in Kc.items()}}
            w.observation({"sensor": f"cam{k + 1}", "target": "board",
                           "sigma_px": CORNER_SIGMA_PX}, f"corners{k + 1}.csv",
                          ["t", "corner", "u", "v"], _corner_rows(t_board, uv, rng))
        _board_target(w)
        tip1, tip2 = np.array([0.0, 0.0, 0.10]), np.array([0.0, 0.0, 0.12])
        contact_sigma_mm = 0.1
        (R1, p1), (R2, p2) = _touch_poses(rng, n_touch, *inverse(R_b2b1, p_b2b1), tip1, tip2,
                                          contact_sigma_mm * MM,
                                          centre=SCENE_CENTRE + np.array([0.0, 0.0, 0.25]))
        extra_R[0].append(R1)
        extra_p[0].append(p1)
        extra_R[1].append(R2)
        extra_p[1].append(p2)
        _add_touch_parts(w, t_touch, tip1, tip2, contact_sigma_mm)
    # --- the robots' streams: the pair poses (kinematics measured above), then the others
    for k in range(2):
        R_true = np.concatenate([compose(R_bc[k], p_bc[k], *inverse(*hand[k]))[0]] + extra_R[k])
        p_true = np.concatenate([compose(R_bc[k], p_bc[k], *inverse(*hand[k]))[1]] + extra_p[k])
        t_all = np.concatenate([t_pair, t_board, t_touch])
        # the pair poses keep the kinematics the ICP start used; the others are drawn now
        Rm, pm = _robot_meas(w, R_true[n:], p_true[n:]) if len(R_true) > n else (
            np.zeros((0, 3, 3)), np.zeros((0, 3)))
        Rs = np.concatenate([R_bf_meas[k], Rm])
        ps = np.concatenate([p_bf_meas[k], pm])
        file = f"robot{k + 1}.csv"
        rows = [[f"{ti:.6f}", *(f"{x / MM:.9f}" for x in pi),
                 *(f"{x:.12f}" for x in _quat_wxyz(Ri))] for ti, Ri, pi in zip(t_all, Rs, ps)]
        w.files[file] = (["t", "x", "y", "z", "qw", "qx", "qy", "qz"], rows)
        w.transforms.append({"parent": f"base{k + 1}", "child": f"flange{k + 1}", "stream": file,
                             "sigma": dict(ROBOT_SIGMA)})
        if mixed:
            w.unknown(f"flange{k + 1}", f"camera{k + 1}", *hand[k])
        else:
            w.known(f"flange{k + 1}", f"camera{k + 1}", *hand[k])
    _measured_stream(w, "camera1", "camera2", "depth_icp.csv", t_pair[ok],
                     np.stack([regs[i].R for i in ok]), np.stack([regs[i].t for i in ok]),
                     np.stack([regs[i].covariance for i in ok]))
    w.truth["depth"] = {"pairs": len(ok), "failed_pairs": n - len(ok),
                        "depth_sigma_1m_mm": float(depth_sigma_1m / MM), "dropout": dropout,
                        "icp_rmse_plane_mm": [float(regs[i].rmse_plane / MM) for i in ok]}
    # truth of every pair's T_camera1_camera2, for checking the registrations themselves
    true_12 = [compose(*inverse(R_bc[0][i], p_bc[0][i]),
                       *compose(R_b1b2, p_b1b2, R_bc[1][i], p_bc[1][i])) for i in ok]
    w.truth["depth"]["T_camera1_camera2"] = [to_matrix(R, p / MM).tolist() for R, p in true_12]
    return w


def accuracy(seeds, depth_sigma_1m=DEPTH_SIGMA_1M, quiet=False, **kw) -> dict:
    """T_base1_base2 error of the depth-only rig over seeds (simulate, calibrate from the
    files): RMS error and RMS reported sigma (translation mm, rotation deg), mean NEES."""
    import tempfile

    import yaml
    from tqdm import tqdm

    from factorcal.solve import calibrate

    from .rigs import simulate

    err, sig, nees = [], [], []
    for seed in tqdm(list(seeds), desc="dual_robot_depth", disable=quiet):
        with tempfile.TemporaryDirectory() as d:
            out = simulate("dual_robot_depth", d, seed=seed, depth_sigma_1m=depth_sigma_1m, **kw)
            sol = calibrate(out)
            M = np.array(yaml.safe_load((out / "truth.yaml").read_text())
                         ["transforms"]["T_base1_base2"]["matrix"])
        e = depth_icp.pose_error(*sol.values["T_base1_base2"], M[:3, :3], M[:3, 3] * MM)
        C = sol.covariance["T_base1_base2"]
        err.append(e)
        sig.append(np.sqrt(np.diag(C)))
        nees.append(float(e @ np.linalg.solve(C, e)))
    err, sig = np.array(err), np.array(sig)

    def rms(a, sl, unit):
        return float(np.sqrt(np.mean(np.sum(a[:, sl] ** 2, axis=1))) * unit)

    return {"seeds": len(err), "depth_sigma_1m_mm": depth_sigma_1m / MM,
            "rms_error_mm": rms(err, slice(3, 6), 1 / MM),
            "rms_error_deg": rms(err, slice(0, 3), 180 / np.pi),
            "rms_sigma_mm": rms(sig, slice(3, 6), 1 / MM),
            "rms_sigma_deg": rms(sig, slice(0, 3), 180 / np.pi),
            "mean_nees": float(np.mean(nees))}


if __name__ == "__main__":  # python -m factorcal.datasets.depth --seeds 12 --noise-mm 3
    import argparse

    ap = argparse.ArgumentParser(description="T_base1_base2 accuracy of the depth-only rig")
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--noise-mm", type=float, default=DEPTH_SIGMA_1M / MM,
                    help="depth noise std at 1 m, mm (grows with z^2)")
    ap.add_argument("--pairs", type=int, default=8)
    a = ap.parse_args()
    print(accuracy(range(a.seeds), a.noise_mm * MM, n=a.pairs))
