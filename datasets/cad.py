"""Seed 002's 3-D reconstruction mock-up and a simulated tracked ultrasound sweep over it.

The mock-up (seed 002, Fig. 5): a base plate carrying a cube, a hemisphere, a polyhedron and a
cone. The seed gives no dimensions for it; the ones below (``MOCKUP_MM``) are plausible for a
3D-printed part scanned by a 60 mm linear probe. Frame ``mockup``: origin at the centre of the
plate's bottom face, z up (out of the plate), metres.

The sweep (seed 002's validation scan): the probe kept perpendicular to the plate (image y, the
depth axis, along -z of the mock-up) and moved along an S-shaped (boustrophedon) path of
``lanes`` passes along the mock-up's y; image x (columns) along the mock-up's x (along -x on
the passes back, where the probe is turned about the vertical). In each frame
every ``column_step``-th column casts one axial ray from the top row (v = 0) along +y of the image
frame; its first hit on the mesh (open3d ``RaycastingScene``) is the first echo, the surface point
the segmentation finds in that column. Pixels get Gaussian noise ``sigma_px``; the tracked probe
marker poses get the tracker's noise (``T_measured = T_true * Exp(delta)``). Everything comes back
as arrays (SI), with the truth, so that any calibration can be used to rebuild the cloud by
seed 002's eq. (1) (``factorcal.validate.reconstruct_points``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factorcal.lie import compose, inverse, se3_exp

MM = 1e-3
#: Mock-up dimensions, mm (the seed gives none: plausible values for a 3D-printed phantom).
MOCKUP_MM = {
    "plate": (160.0, 120.0, 5.0),  # x, y, thickness
    "cube": 30.0,  # edge
    "hemisphere_radius": 15.0,
    "polyhedron": (30.0, 14.0, 20.0),  # square frustum: bottom edge, top edge, height
    "cone": (15.0, 30.0),  # radius, height
    "centres": {  # (x, y) of each feature on the plate
        "cube": (-40.0, 25.0), "hemisphere": (40.0, 25.0),
        "polyhedron": (-40.0, -25.0), "cone": (40.0, -25.0),
    },
}
#: Tracker noise of seed 002's FusionTrack 500 (as datasets.rigs), mm and deg.
TRACKER_SIGMA = {"translation": 0.09, "rotation_deg": 0.05}
US_SIGMA_PX = 0.5
US_SIZE = (640, 480)
#: Height of the image's top row (the transducer face) above the plate's bottom, mm: objects
#: (35 mm tall) and the plate top (5 mm) all lie within the 50 mm image depth.
PROBE_HEIGHT_MM = 55.0


def mockup_mesh(resolution: int = 40):
    """The mock-up as one open3d ``TriangleMesh`` in the ``mockup`` frame, metres.

    Plate (160 x 120 x 5 mm, top at z = 5 mm), on it a 30 mm cube, a hemisphere of radius
    15 mm, a square frustum (30 mm base, 14 mm top, 20 mm high) and a cone (radius 15 mm,
    30 mm high). The parts are merged, not booleaned: faces hidden inside the plate are never
    seen by a ray from above and lie under the surface, so they change no distance that matters.
    """
    import open3d as o3d

    d = MOCKUP_MM
    top = d["plate"][2]
    px, py, pz = d["plate"]
    plate = o3d.geometry.TriangleMesh.create_box(px, py, pz)
    plate.translate((-px / 2, -py / 2, 0.0))
    cx, cy = d["centres"]["cube"]
    a = d["cube"]
    cube = o3d.geometry.TriangleMesh.create_box(a, a, a)
    cube.translate((cx - a / 2, cy - a / 2, top))
    hx, hy = d["centres"]["hemisphere"]
    r = d["hemisphere_radius"]
    sphere = o3d.geometry.TriangleMesh.create_sphere(r, resolution=resolution)
    sphere.remove_vertices_by_mask(np.asarray(sphere.vertices)[:, 2] < -1e-9)
    sphere.translate((hx, hy, top))
    fx, fy = d["centres"]["polyhedron"]
    b, c, h = d["polyhedron"]
    corners = [(sx * s / 2, sy * s / 2, z) for s, z in ((b, 0.0), (c, h))
               for sx in (-1, 1) for sy in (-1, 1)]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(corners)))
    frustum, _ = pc.compute_convex_hull()
    frustum.translate((fx, fy, top))
    kx, ky = d["centres"]["cone"]
    cr, ch = d["cone"]
    cone = o3d.geometry.TriangleMesh.create_cone(cr, ch, resolution=resolution)
    cone.translate((kx, ky, top))
    mesh = plate + cube + sphere + frustum + cone
    mesh.scale(MM, center=(0.0, 0.0, 0.0))
    mesh.compute_triangle_normals()
    mesh.compute_vertex_normals()
    return mesh


@dataclass
class Sweep:
    """A simulated tracked sweep over the mock-up (SI). ``frame[k]`` is the frame of pixel
    ``uv[k]``; ``R/t_tracker_marker`` are the measured (noisy) marker poses, one per frame."""

    R_tracker_marker: np.ndarray  # (F, 3, 3)
    t_tracker_marker: np.ndarray  # (F, 3) m
    frame: np.ndarray  # (M,) int
    uv: np.ndarray  # (M, 2) px (u column, v row), noisy
    R_tracker_mockup: np.ndarray  # (3, 3) truth: the mock-up's pose (its tracked marker)
    t_tracker_mockup: np.ndarray  # (3,) m
    R_marker_image: np.ndarray  # (3, 3) truth of the probe calibration
    t_marker_image: np.ndarray  # (3,) m
    spacing: np.ndarray  # (2,) m/px truth
    p_mockup_true: np.ndarray  # (M, 3) noise-free surface points, mockup frame, m
    sigma_px: float
    tracker_sigma: dict


def simulate_sweep(R_marker_image, t_marker_image, spacing, *, seed: int = 0,
                   lanes: int = 3, step_mm: float = 2.0, column_step: int = 8,
                   sigma_px: float = US_SIGMA_PX, tracker_sigma=None, jitter_deg: float = 1.0,
                   reverse_lanes: bool = True,
                   image_size=US_SIZE, R_tracker_mockup=None, t_tracker_mockup=None) -> Sweep:
    """Scan the mock-up with a probe whose true calibration is ``T_marker_image`` (R, t in m)
    and spacing ``(s_u, s_v)`` (m/px); returns the tracked frames and segmented surface pixels.

    ``lanes`` passes along y (alternating direction: the S path), spread so that the image width
    covers the plate's x; ``step_mm`` between frames; each frame tilted by up to ``jitter_deg``
    about a random axis (a robot holding "perpendicular" is not perfect). With
    ``reverse_lanes`` the probe is turned 180 deg about the vertical on the way back (the wrist
    turns at the end of a pass): without it, every frame has the same orientation and most of a
    calibration error moves the cloud rigidly, which ICP hides from the representation error.
    The mock-up sits about 1.5 m in front of the tracker unless its pose is given.
    """
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    tracker_sigma = dict(TRACKER_SIGMA if tracker_sigma is None else tracker_sigma)
    R_mi = np.asarray(R_marker_image, float)
    t_mi = np.asarray(t_marker_image, float)
    s = np.asarray(spacing, float)
    W, H = image_size
    if R_tracker_mockup is None:
        R_tracker_mockup = Rotation.from_euler("xyz", [180, 0, 20], degrees=True).as_matrix()
        t_tracker_mockup = np.array([0.02, 0.05, 1.5])
    mesh = mockup_mesh()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    # Image axes in the mock-up: x along x, y (depth) along -z, z = x cross y = +y.
    R_nom = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]]).astype(float)
    px, py, _ = (np.array(MOCKUP_MM["plate"]) * MM)
    width = W * s[0]
    x0s = np.linspace(-px / 2, px / 2 - width, lanes) if lanes > 1 else [-width / 2]
    ys = np.arange(-py / 2, py / 2 + 1e-12, step_mm * MM)
    R_list, t_list = [], []
    R_back = np.diag([-1.0, -1.0, 1.0]) @ R_nom  # turned 180 deg about the vertical
    for k, x0 in enumerate(x0s):
        back = reverse_lanes and k % 2 == 1
        for y in (ys if k % 2 == 0 else ys[::-1]):
            axis = rng.normal(size=3)
            axis *= np.radians(rng.uniform(0, jitter_deg)) / np.linalg.norm(axis)
            R = (R_back if back else R_nom) @ Rotation.from_rotvec(axis).as_matrix()
            R_list.append(R)
            t_list.append(np.array([x0 + width if back else x0, y, PROBE_HEIGHT_MM * MM]))
    R_mock_img, t_mock_img = np.stack(R_list), np.stack(t_list)
    n = len(R_list)

    cols = np.arange(0, W, column_step, dtype=float)
    origins_img = np.column_stack([s[0] * cols, np.zeros_like(cols), np.zeros_like(cols)])
    o = np.einsum("fij,cj->fci", R_mock_img, origins_img) + t_mock_img[:, None, :]
    dirs = np.broadcast_to(R_mock_img[:, None, :, 1], o.shape)  # +y of the image, unit
    rays = np.concatenate([o, dirs], axis=-1).reshape(-1, 6).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float).reshape(n, -1)
    seen = np.isfinite(hit) & (hit < (H - 1) * s[1])
    frame, col = np.nonzero(seen)
    depth = hit[frame, col]
    p_mockup_true = o[frame, col] + dirs[frame, col] * depth[:, None]
    uv_true = np.column_stack([cols[col], depth / s[1]])
    uv = uv_true + rng.normal(size=uv_true.shape) * sigma_px

    # T_tracker_marker = T_tracker_mockup * T_mockup_image * T_image_marker, then tracker noise
    R_ti, t_ti = compose(R_tracker_mockup, t_tracker_mockup, R_mock_img, t_mock_img)
    R_tm, t_tm = compose(R_ti, t_ti, *inverse(R_mi, t_mi))
    delta = np.concatenate([rng.normal(size=(n, 3)) * np.radians(tracker_sigma["rotation_deg"]),
                            rng.normal(size=(n, 3)) * tracker_sigma["translation"] * MM], axis=1)
    R_tm, t_tm = compose(R_tm, t_tm, *se3_exp(delta))
    return Sweep(R_tm, t_tm, frame, uv, np.asarray(R_tracker_mockup, float),
                 np.asarray(t_tracker_mockup, float), R_mi, t_mi, s, p_mockup_true,
                 float(sigma_px), tracker_sigma)


def point_noise_m(sweep: Sweep) -> float:
    """First-order 1-sigma noise of one reconstructed point (m, per axis, isotropic average):
    pixel noise times spacing, the tracker's translation noise, and its rotation noise times
    the lever from the marker to the point. What the representation error of a correct
    calibration should come down to."""
    p_img = np.column_stack([sweep.spacing[0] * sweep.uv[:, 0], sweep.spacing[1] * sweep.uv[:, 1],
                             np.zeros(len(sweep.uv))])
    p_marker = p_img @ sweep.R_marker_image.T + sweep.t_marker_image
    lever = np.sqrt(np.mean(np.sum(p_marker**2, axis=1)))
    rot = np.radians(sweep.tracker_sigma["rotation_deg"])
    pix = sweep.sigma_px * float(np.mean(sweep.spacing))
    trans = sweep.tracker_sigma["translation"] * MM
    # a rotation noise of sigma per axis moves a point at distance L by sigma L in each of the
    # two directions normal to the lever: 2/3 of sigma^2 L^2 per axis on average
    return float(np.sqrt(pix**2 * 2 / 3 + trans**2 + (2 / 3) * (rot * lever) ** 2))
