"""Tests of the residual factors in factorcal.factors.

For every function: each analytic Jacobian against central finite differences (poses perturbed on
the manifold, T -> T * Exp(h e_k) with gtsam's own Pose3.Expmap, so the reference does not reuse
the code under test), at seeded random, realistic configurations; the residual values against an
independent computation (cv2.projectPoints, gtsam.Pose3.Logmap, geometry); and the degenerate rows.
"""

from __future__ import annotations

import cv2
import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factorcal.factors import camera_corner, point_pair, pose_loop, us_point, us_wire
from factorcal import lie

SEEDS = (0, 1, 2)
N_ROWS = 16
POSE_DOF = 6

# Jacobian check: per column k and row n, |J_analytic - J_fd| <= JAC_RTOL * |J_fd column| +
# JAC_FLOOR_RTOL * |J_fd block of that row|. The floor only absorbs finite-difference round-off in
# columns that are tiny next to the rest of the block (e.g. d/dk3 for a corner near the centre).
JAC_RTOL = 1e-6
JAC_FLOOR_RTOL = 1e-9
# Central-difference steps, chosen per variable so that truncation (h^2) and round-off (eps/h) are
# both far below JAC_RTOL at the magnitudes used here.
FD_STEP_POSE = 1e-6  # rad for rotation, m for translation, in the body tangent space
FD_STEP_POINT_M = 1e-6
FD_STEP_SPACING_REL = 1e-6  # relative to s ~ 1e-4 m/px
FD_STEP_INTRINSICS = 1e-3  # the projection is linear in each K entry: any step is exact

# Residual-value checks.
ZERO_RESIDUAL_ATOL_PX = 1e-9
ZERO_RESIDUAL_ATOL_M = 1e-12
CV2_AGREEMENT_ATOL_PX = 1e-9
GTSAM_LOGMAP_ATOL = 1e-9  # the brief: agree with gtsam.Pose3.Logmap (value and H) to ~1e-9
EXACT_LOG_ATOL = 1e-12  # round trip Log(Exp(xi)) == xi (used near pi, see test)
EXPMAP_ATOL = 1e-14

# Realistic magnitudes.
IMAGE_W_PX, IMAGE_H_PX = 640, 480
SPACING_M_PER_PX = np.array([1.5e-4, 1.6e-4])  # 640 x 480 px -> 9.6 x 7.7 cm field of view
SIGMA_PX = 0.5
SIGMA_ELEVATION_M = 1e-3
K_CAMERA = np.array([600.0, 605.0, 322.0, 238.0, -0.2, 0.05, 1e-3, -1e-3, -0.01])


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------

def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return Rotation.random(n, random_state=rng).as_matrix()


def perturbed_poses(R: np.ndarray, t: np.ndarray, xi: np.ndarray):
    """(R, t) of T * Exp(xi) per row, computed by gtsam (independent of factorcal's exp)."""
    R_out, t_out = np.empty_like(R), np.empty_like(t)
    for i in range(R.shape[0]):
        T = gtsam.Pose3(gtsam.Rot3(R[i]), t[i]).compose(gtsam.Pose3.Expmap(xi))
        R_out[i], t_out[i] = T.rotation().matrix(), T.translation()
    return R_out, t_out


def fd_pose_jacobian(f, R, t, step=FD_STEP_POSE):
    """Central differences of f(R, t) -> (N, m) w.r.t. the right perturbation xi (N, m, 6)."""
    cols = []
    for k in range(POSE_DOF):
        xi = np.zeros(POSE_DOF)
        xi[k] = step
        f_plus = f(*perturbed_poses(R, t, xi))
        f_minus = f(*perturbed_poses(R, t, -xi))
        cols.append((f_plus - f_minus) / (2.0 * step))
    return np.stack(cols, axis=-1)


def fd_jacobian(f, x, steps):
    """Central differences of f(x) w.r.t. x, column by column.

    x is (N, d) (one value per row; rows are independent, so all rows move at once) or (d,)
    (shared by all rows). Returns (N, m, d).
    """
    steps = np.broadcast_to(np.asarray(steps, dtype=float), (x.shape[-1],))
    cols = []
    for k in range(x.shape[-1]):
        dx = np.zeros_like(x)
        dx[..., k] = steps[k]
        cols.append((f(x + dx) - f(x - dx)) / (2.0 * steps[k]))
    return np.stack(cols, axis=-1)


def assert_jacobian_close(J_analytic, J_fd, name):
    assert J_analytic.shape == J_fd.shape, name
    assert np.all(np.isfinite(J_analytic)), name
    err = np.linalg.norm(J_analytic - J_fd, axis=1)  # (N, d): per row, per column
    col = np.linalg.norm(J_fd, axis=1)
    block = np.linalg.norm(J_fd, axis=(1, 2))[:, None]
    bound = JAC_RTOL * col + JAC_FLOOR_RTOL * block
    worst = np.max(err / np.maximum(col, 1e-300))
    assert np.all(err <= bound), f"{name}: worst column relative error {worst:.3e}"


def assert_degenerate(valid_mask, rows, r, jacobians, constant):
    """Rows `rows` are invalid with the documented constant residual and zero Jacobians."""
    assert not np.any(valid_mask[rows])
    np.testing.assert_array_equal(r[rows], np.broadcast_to(constant, r[rows].shape))
    for J in jacobians:
        assert np.all(J[rows] == 0.0)
    for a in (r, *jacobians):
        assert np.all(np.isfinite(a))


# ---------------------------------------------------------------------------------------------
# US point
# ---------------------------------------------------------------------------------------------

def us_point_scene(seed: int, n: int = N_ROWS):
    """T_image_target, p_target, true and detected pixels, true elevation offsets."""
    rng = np.random.default_rng(seed)
    R_image_target = random_rotations(rng, n)
    t_image_target = rng.uniform(-0.1, 0.1, size=(n, 3))
    uv_true = rng.uniform([0, 0], [IMAGE_W_PX, IMAGE_H_PX], size=(n, 2))
    elevation = rng.normal(0.0, SIGMA_ELEVATION_M, size=n)
    p_image = np.column_stack([uv_true * SPACING_M_PER_PX, elevation])
    p_target = np.einsum("nji,nj->ni", R_image_target, p_image - t_image_target)  # R^T (p - t)
    uv = uv_true + rng.normal(0.0, SIGMA_PX, size=(n, 2))
    return R_image_target, t_image_target, p_target, uv_true, uv, elevation


@pytest.mark.parametrize("seed", SEEDS)
def test_us_point_zero_at_truth_and_known_offsets(seed):
    R, t, p_target, uv_true, _, elevation = us_point_scene(seed)
    p_on_plane = p_target - R[:, 2, :] * elevation[:, None]  # remove the elevation (image z axis)
    r, *_, valid = us_point.residual(R, t, p_on_plane, uv_true, SPACING_M_PER_PX)
    assert valid.all()
    np.testing.assert_allclose(r[:, :2], 0.0, atol=ZERO_RESIDUAL_ATOL_PX)
    np.testing.assert_allclose(r[:, 2], 0.0, atol=ZERO_RESIDUAL_ATOL_M)
    # Elevation shows up as metres in r_z; a pixel shift of the detection as minus that shift.
    shift = np.array([3.0, -2.0])
    r, *_ = us_point.residual(R, t, p_target, uv_true + shift, SPACING_M_PER_PX)
    np.testing.assert_allclose(r[:, :2], np.broadcast_to(-shift, (len(r), 2)),
                               atol=ZERO_RESIDUAL_ATOL_PX)
    np.testing.assert_allclose(r[:, 2], elevation, atol=ZERO_RESIDUAL_ATOL_M)


@pytest.mark.parametrize("seed", SEEDS)
def test_us_point_whitened_equals_design_form(seed):
    R, t, p_target, _, uv, _ = us_point_scene(seed)
    r, *_ = us_point.residual(R, t, p_target, uv, SPACING_M_PER_PX)
    whitened = r / us_point.sigmas(SIGMA_PX, SIGMA_ELEVATION_M)
    q = np.einsum("nij,nj->ni", R, p_target) + t
    pixel_point = np.column_stack([uv * SPACING_M_PER_PX, np.zeros(len(uv))])
    design_sigma = np.r_[SIGMA_PX * SPACING_M_PER_PX, SIGMA_ELEVATION_M]
    np.testing.assert_allclose(whitened, (q - pixel_point) / design_sigma, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("seed", SEEDS)
def test_us_point_jacobians(seed):
    R, t, p_target, _, uv, _ = us_point_scene(seed)
    s = SPACING_M_PER_PX
    _, J_pose, J_point, J_spacing, valid = us_point.residual(R, t, p_target, uv, s)
    assert valid.all()
    assert J_pose.shape == (N_ROWS, 3, 6) and J_point.shape == (N_ROWS, 3, 3)
    assert J_spacing.shape == (N_ROWS, 3, 2)
    assert_jacobian_close(
        J_pose, fd_pose_jacobian(lambda R_, t_: us_point.residual(R_, t_, p_target, uv, s)[0],
                                 R, t), "us_point J_pose")
    assert_jacobian_close(
        J_point, fd_jacobian(lambda p: us_point.residual(R, t, p, uv, s)[0], p_target,
                             FD_STEP_POINT_M), "us_point J_point")
    assert_jacobian_close(
        J_spacing, fd_jacobian(lambda s_: us_point.residual(R, t, p_target, uv, s_)[0], s,
                               FD_STEP_SPACING_REL * s), "us_point J_spacing")


def test_us_point_degenerate():
    R, t, p_target, _, uv, _ = us_point_scene(0)
    uv = uv.copy()
    uv[3] = np.nan  # a missed detection
    r, J_pose, J_point, J_spacing, valid = us_point.residual(R, t, p_target, uv, SPACING_M_PER_PX)
    assert_degenerate(valid, [3], r, (J_pose, J_point, J_spacing), us_point.DEGENERATE_RESIDUAL)
    assert valid.sum() == N_ROWS - 1
    for bad_spacing in ([0.0, 1e-4], [1e-4, -1e-4], [np.inf, 1e-4]):
        out = us_point.residual(R, t, p_target, uv, np.array(bad_spacing))
        assert_degenerate(out[-1], slice(None), out[0], out[1:4], us_point.DEGENERATE_RESIDUAL)


# ---------------------------------------------------------------------------------------------
# US wire
# ---------------------------------------------------------------------------------------------

def us_wire_scene(seed: int, n: int = N_ROWS):
    """Wires (a, b in the target frame) that cut the image plane at known pixels."""
    rng = np.random.default_rng(seed)
    R_image_target = random_rotations(rng, n)
    t_image_target = rng.uniform(-0.1, 0.1, size=(n, 3))
    uv_true = rng.uniform([0, 0], [IMAGE_W_PX, IMAGE_H_PX], size=(n, 2))
    cut_image = np.column_stack([uv_true * SPACING_M_PER_PX, np.zeros(n)])
    # Wire directions 20-90 degrees out of the image plane, either sense.
    elev = np.deg2rad(rng.uniform(20.0, 90.0, size=n)) * rng.choice([-1.0, 1.0], size=n)
    azim = rng.uniform(0.0, 2 * np.pi, size=n)
    d_image = np.column_stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim),
                               np.sin(elev)])
    # End points 5-40 mm from the cut, on either side or both on one side (cut outside [a, b]).
    alpha = rng.uniform(0.005, 0.04, size=n) * rng.choice([-1.0, 1.0], size=n)
    beta = rng.uniform(0.005, 0.04, size=n)
    a_image = cut_image - alpha[:, None] * d_image
    b_image = cut_image + beta[:, None] * d_image
    to_target = lambda p: np.einsum("nji,nj->ni", R_image_target, p - t_image_target)  # noqa: E731
    uv = uv_true + rng.normal(0.0, SIGMA_PX, size=(n, 2))
    return R_image_target, t_image_target, to_target(a_image), to_target(b_image), uv_true, uv


@pytest.mark.parametrize("seed", SEEDS)
def test_us_wire_zero_at_truth(seed):
    R, t, a, b, uv_true, _ = us_wire_scene(seed)
    r, _, _, valid = us_wire.residual(R, t, a, b, uv_true, SPACING_M_PER_PX)
    assert valid.all()
    np.testing.assert_allclose(r, 0.0, atol=ZERO_RESIDUAL_ATOL_PX)


@pytest.mark.parametrize("seed", SEEDS)
def test_us_wire_cut_point_on_line_and_plane(seed):
    """Independent geometry: the point the residual implies lies on the wire and on z = 0."""
    R, t, a, b, _, uv = us_wire_scene(seed)
    r, _, _, valid = us_wire.residual(R, t, a, b, uv, SPACING_M_PER_PX)
    assert valid.all()
    # The cut point in the image frame: on the plane z = 0 by construction of this point.
    cut_image = np.column_stack([(r + uv) * SPACING_M_PER_PX, np.zeros(len(uv))])
    cut_target = np.einsum("nji,nj->ni", R, cut_image - t)
    direction = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    distance_to_line = np.linalg.norm(np.cross(cut_target - a, direction), axis=1)
    np.testing.assert_allclose(distance_to_line, 0.0, atol=ZERO_RESIDUAL_ATOL_M)


@pytest.mark.parametrize("seed", SEEDS)
def test_us_wire_jacobians(seed):
    R, t, a, b, _, uv = us_wire_scene(seed)
    s = SPACING_M_PER_PX
    _, J_pose, J_spacing, valid = us_wire.residual(R, t, a, b, uv, s)
    assert valid.all()
    assert J_pose.shape == (N_ROWS, 2, 6) and J_spacing.shape == (N_ROWS, 2, 2)
    assert_jacobian_close(
        J_pose, fd_pose_jacobian(lambda R_, t_: us_wire.residual(R_, t_, a, b, uv, s)[0], R, t),
        "us_wire J_pose")
    assert_jacobian_close(
        J_spacing, fd_jacobian(lambda s_: us_wire.residual(R, t, a, b, uv, s_)[0], s,
                               FD_STEP_SPACING_REL * s), "us_wire J_spacing")


def test_us_wire_degenerate():
    R, t, a, b, _, uv = us_wire_scene(1)
    a, b = a.copy(), b.copy()
    # Row 2: wire parallel to the image plane (both ends at the same image z); row 5: a == b;
    # row 7: tilted 1e-7 rad out of the plane (below WIRE_PARALLEL_SIN_MIN); row 9: NaN input.
    R_T = np.swapaxes(R, 1, 2)
    a_img = np.einsum("nij,nj->ni", R, a) + t
    b_img_parallel = a_img[2] + np.array([0.03, 0.01, 0.0])
    b[2] = R_T[2] @ (b_img_parallel - t[2])
    b[5] = a[5]
    tilt = 1e-7
    b_img_tilted = a_img[7] + 0.03 * np.array([np.cos(tilt), 0.0, np.sin(tilt)])
    b[7] = R_T[7] @ (b_img_tilted - t[7])
    a[9, 0] = np.nan
    r, J_pose, J_spacing, valid = us_wire.residual(R, t, a, b, uv, SPACING_M_PER_PX)
    bad = [2, 5, 7, 9]
    assert_degenerate(valid, bad, r, (J_pose, J_spacing), us_wire.DEGENERATE_RESIDUAL)
    assert valid.sum() == N_ROWS - len(bad)
    # Just above the threshold (1e-5 rad) the row stays valid and finite.
    b_img_tilted = a_img[7] + 0.03 * np.array([np.cos(1e-5), 0.0, np.sin(1e-5)])
    b[7] = R_T[7] @ (b_img_tilted - t[7])
    r, J_pose, _, valid = us_wire.residual(R, t, a, b, uv, SPACING_M_PER_PX)
    assert valid[7] and np.all(np.isfinite(r[7])) and np.all(np.isfinite(J_pose[7]))
    out = us_wire.residual(R, t, a, b, uv, np.array([0.0, 1e-4]))
    assert_degenerate(out[-1], slice(None), out[0], out[1:3], us_wire.DEGENERATE_RESIDUAL)


# ---------------------------------------------------------------------------------------------
# Camera corner
# ---------------------------------------------------------------------------------------------

N_CAMERA_VIEWS = 4
BOARD_COLS, BOARD_ROWS, BOARD_SQUARE_M = 9, 6, 0.025


def camera_scene(seed: int):
    """Board corners seen from random views 0.3-1 m ahead; returns rows (N = views x corners)."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(np.arange(BOARD_COLS), np.arange(BOARD_ROWS)), -1).reshape(-1, 2)
    p_board_grid = np.column_stack([grid * BOARD_SQUARE_M, np.zeros(len(grid))])
    centre = p_board_grid.mean(axis=0)
    R_list, t_list = [], []
    for _ in range(N_CAMERA_VIEWS):
        # Board tilted up to ~35 degrees about a random axis, then placed 0.3-1 m ahead.
        R_cb = Rotation.from_rotvec(rng.uniform(-0.6, 0.6, size=3)).as_matrix()
        if rng.random() < 0.5:
            R_cb = R_cb @ Rotation.from_euler("z", 180, degrees=True).as_matrix()
        board_centre_camera = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08),
                                        rng.uniform(0.3, 1.0)])
        R_list.append(R_cb)
        t_list.append(board_centre_camera - R_cb @ centre)
    n_corners = len(p_board_grid)
    R = np.repeat(np.array(R_list), n_corners, axis=0)
    t = np.repeat(np.array(t_list), n_corners, axis=0)
    p_board = np.tile(p_board_grid, (N_CAMERA_VIEWS, 1))
    return R, t, p_board, rng


def cv2_project(R, t, p_board, K):
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = K
    K_mat = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    dist = np.array([k1, k2, p1, p2, k3])
    out = np.empty((len(p_board), 2))
    for i in range(len(p_board)):  # one pose per row; cv2 takes one pose per call
        rvec, _ = cv2.Rodrigues(R[i])
        uv, _ = cv2.projectPoints(p_board[i:i + 1], rvec, t[i], K_mat, dist)
        out[i] = uv.reshape(2)
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_camera_projection_matches_opencv(seed):
    R, t, p_board, _ = camera_scene(seed)
    uv_cv = cv2_project(R, t, p_board, K_CAMERA)
    np.testing.assert_allclose(camera_corner.project(R, t, p_board, K_CAMERA), uv_cv,
                               rtol=0, atol=CV2_AGREEMENT_ATOL_PX)
    r, _, _, valid = camera_corner.residual(R, t, p_board, uv_cv, K_CAMERA)
    assert valid.all()
    np.testing.assert_allclose(r, 0.0, atol=CV2_AGREEMENT_ATOL_PX)


@pytest.mark.parametrize("seed", SEEDS)
def test_camera_jacobians(seed):
    R, t, p_board, rng = camera_scene(seed)
    K = K_CAMERA
    uv = camera_corner.project(R, t, p_board, K) + rng.normal(0.0, SIGMA_PX, size=(len(R), 2))
    _, J_pose, J_K, valid = camera_corner.residual(R, t, p_board, uv, K)
    assert valid.all()
    assert J_pose.shape == (len(R), 2, 6) and J_K.shape == (len(R), 2, 9)
    assert_jacobian_close(
        J_pose, fd_pose_jacobian(lambda R_, t_: camera_corner.residual(R_, t_, p_board, uv, K)[0],
                                 R, t), "camera J_pose")
    assert_jacobian_close(
        J_K, fd_jacobian(lambda K_: camera_corner.residual(R, t, p_board, uv, K_)[0], K,
                         FD_STEP_INTRINSICS), "camera J_K")


def test_camera_degenerate():
    R, t, p_board, _ = camera_scene(0)
    R, t = R[:6].copy(), t[:6].copy()
    p_board = p_board[:6].copy()
    uv = np.full((6, 2), 300.0)
    # Put the corners at chosen depths Z (camera frame) by moving t along the optical axis.
    depth = np.array([-0.5, 0.0, camera_corner.MIN_DEPTH_M, 0.5 * camera_corner.MIN_DEPTH_M,
                      0.5, 0.5])
    P = np.einsum("nij,nj->ni", R, p_board) + t
    t[:, 2] += depth - P[:, 2]
    uv[5] = np.nan
    r, J_pose, J_K, valid = camera_corner.residual(R, t, p_board, uv, K_CAMERA)
    assert_degenerate(valid, [0, 1, 2, 3, 5], r, (J_pose, J_K), camera_corner.DEGENERATE_RESIDUAL)
    assert valid[4]
    projected = camera_corner.project(R, t, p_board, K_CAMERA)
    assert np.all(np.isnan(projected[:4])) and np.all(np.isfinite(projected[4:]))


# ---------------------------------------------------------------------------------------------
# Point pair
# ---------------------------------------------------------------------------------------------

def point_pair_scene(seed: int, n: int = N_ROWS):
    rng = np.random.default_rng(seed)
    R_a_b = random_rotations(rng, n)
    t_a_b = rng.uniform(-1.0, 1.0, size=(n, 3))  # two robot bases about a metre apart
    p_b = rng.uniform(-0.3, 0.3, size=(n, 3))
    p_a = rng.uniform(-1.0, 1.0, size=(n, 3))
    return R_a_b, t_a_b, p_b, p_a


@pytest.mark.parametrize("seed", SEEDS)
def test_point_pair_value_and_jacobians(seed):
    R, t, p_b, p_a = point_pair_scene(seed)
    r, J_pose, J_pb, J_pa, valid = point_pair.residual(R, t, p_b, p_a)
    assert valid.all()
    expected = np.array([gtsam.Pose3(gtsam.Rot3(R[i]), t[i]).transformFrom(p_b[i]) - p_a[i]
                         for i in range(len(R))])
    np.testing.assert_allclose(r, expected, atol=ZERO_RESIDUAL_ATOL_M)
    assert_jacobian_close(
        J_pose, fd_pose_jacobian(lambda R_, t_: point_pair.residual(R_, t_, p_b, p_a)[0], R, t),
        "point_pair J_pose")
    assert_jacobian_close(
        J_pb, fd_jacobian(lambda p: point_pair.residual(R, t, p, p_a)[0], p_b, FD_STEP_POINT_M),
        "point_pair J_pb")
    assert_jacobian_close(
        J_pa, fd_jacobian(lambda p: point_pair.residual(R, t, p_b, p)[0], p_a, FD_STEP_POINT_M),
        "point_pair J_pa")


def test_point_pair_degenerate():
    R, t, p_b, p_a = point_pair_scene(0)
    t = t.copy()
    t[4, 1] = np.inf
    r, J_pose, J_pb, J_pa, valid = point_pair.residual(R, t, p_b, p_a)
    assert_degenerate(valid, [4], r, (J_pose, J_pb, J_pa), point_pair.DEGENERATE_RESIDUAL)
    assert valid.sum() == N_ROWS - 1


# ---------------------------------------------------------------------------------------------
# Pose loop and the SO(3)/SE(3) helpers
# ---------------------------------------------------------------------------------------------

# Rotation angles from tiny to ~3 rad, including both sides of the series switch.
LOG_TEST_ANGLES_RAD = (0.0, 1e-12, 1e-9, 1e-6, 1e-4, 0.999e-2, 1.001e-2, 0.1, 0.5, 1.0, 2.0, 2.5,
                       3.0, 3.1)
# Near pi. gtsam 4.3's Pose3.Logmap itself loses accuracy within 1e-3 rad of pi (measured: up to
# ~8e-8 in u and H), so there the reference is the exact round trip and finite differences.
NEAR_PI_OFFSETS_RAD = (1e-3, 1e-4, 1e-6, 1e-9)


def poses_with_angles(rng, angles, per_angle=4):
    axes = rng.normal(size=(len(angles) * per_angle, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    theta = np.repeat(np.asarray(angles, dtype=float), per_angle)
    xi = np.column_stack([theta[:, None] * axes,
                          rng.uniform(-1.0, 1.0, size=(len(theta), 3))])  # u up to a metre
    poses = [gtsam.Pose3.Expmap(x) for x in xi]
    R = np.array([P.rotation().matrix() for P in poses])
    t = np.array([P.translation() for P in poses])
    return xi, poses, R, t


@pytest.mark.parametrize("seed", SEEDS)
def test_pose_loop_matches_gtsam_logmap(seed):
    rng = np.random.default_rng(seed)
    _, poses, R, t = poses_with_angles(rng, LOG_TEST_ANGLES_RAD)
    r, J_pose, valid = pose_loop.residual(R, t)
    assert valid.all()
    for i, P in enumerate(poses):
        H = np.zeros((6, 6), order="F")
        log = gtsam.Pose3.Logmap(P, H)
        np.testing.assert_allclose(r[i], log, rtol=0, atol=GTSAM_LOGMAP_ATOL)
        np.testing.assert_allclose(J_pose[i], H, rtol=0, atol=GTSAM_LOGMAP_ATOL)


@pytest.mark.parametrize("seed", SEEDS)
def test_pose_loop_near_pi_exact(seed):
    rng = np.random.default_rng(seed)
    xi, _, R, t = poses_with_angles(rng, np.pi - np.asarray(NEAR_PI_OFFSETS_RAD))
    r, J_pose, valid = pose_loop.residual(R, t)
    assert valid.all()
    np.testing.assert_allclose(r, xi, rtol=0, atol=EXACT_LOG_ATOL)
    # The FD step must not cross pi (where Log jumps); stay 10x inside the smallest offset
    # tested with finite differences.
    near = np.asarray(NEAR_PI_OFFSETS_RAD)
    rows = np.repeat(near >= 1e-4, len(xi) // len(near))
    step = 1e-5
    assert_jacobian_close(
        J_pose[rows], fd_pose_jacobian(lambda R_, t_: pose_loop.residual(R_, t_)[0], R[rows],
                                       t[rows], step=step), "pose_loop J_pose near pi")


def test_pose_loop_at_pi_is_finite_and_a_log():
    """At exactly pi the log is two-valued: either branch must exponentiate back to T."""
    R = Rotation.from_rotvec(np.pi * np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8],
                                               [1.0, 1.0, 0.0] / np.sqrt(2)])).as_matrix()
    t = np.array([[0.1, 0.2, 0.3]] * 3)
    r, J_pose, valid = pose_loop.residual(R, t)
    assert valid.all() and np.all(np.isfinite(J_pose))
    np.testing.assert_allclose(np.linalg.norm(r[:, :3], axis=1), np.pi, atol=EXACT_LOG_ATOL)
    R_back, t_back = lie.se3_exp(r)
    np.testing.assert_allclose(R_back, R, atol=EXACT_LOG_ATOL)
    np.testing.assert_allclose(t_back, t, atol=EXACT_LOG_ATOL)


@pytest.mark.parametrize("seed", SEEDS)
def test_pose_loop_jacobian_fd(seed):
    rng = np.random.default_rng(seed)
    angles = rng.uniform(0.0, 3.0, size=N_ROWS)
    _, _, R, t = poses_with_angles(rng, angles, per_angle=1)
    _, J_pose, _ = pose_loop.residual(R, t)
    assert J_pose.shape == (N_ROWS, 6, 6)
    assert_jacobian_close(
        J_pose, fd_pose_jacobian(lambda R_, t_: pose_loop.residual(R_, t_)[0], R, t),
        "pose_loop J_pose")


def test_pose_loop_identity_and_degenerate():
    R = np.repeat(np.eye(3)[None], 3, axis=0)
    t = np.zeros((3, 3))
    r, J_pose, valid = pose_loop.residual(R, t)
    assert valid.all()
    np.testing.assert_array_equal(r, 0.0)
    np.testing.assert_allclose(J_pose, np.broadcast_to(np.eye(6), (3, 6, 6)), atol=1e-15)
    R[1, 0, 0] = np.nan
    r, J_pose, valid = pose_loop.residual(R, t)
    assert_degenerate(valid, [1], r, (J_pose,), pose_loop.DEGENERATE_RESIDUAL)
    assert valid[0] and valid[2]


@pytest.mark.parametrize("seed", SEEDS)
def test_exp_log_helpers_match_gtsam(seed):
    rng = np.random.default_rng(seed)
    xi, poses, R, t = poses_with_angles(rng, LOG_TEST_ANGLES_RAD, per_angle=2)
    R_exp, t_exp = lie.se3_exp(xi)
    np.testing.assert_allclose(R_exp, R, rtol=0, atol=EXPMAP_ATOL)
    np.testing.assert_allclose(t_exp, t, rtol=0, atol=EXPMAP_ATOL)
    np.testing.assert_allclose(lie.so3_exp(xi[:, :3]), R, rtol=0, atol=EXPMAP_ATOL)
    omega_gtsam = np.array([gtsam.Rot3.Logmap(P.rotation()) for P in poses])
    np.testing.assert_allclose(lie.so3_log(R), omega_gtsam, rtol=0, atol=EXACT_LOG_ATOL)
    np.testing.assert_allclose(lie.se3_log(R, t), xi, rtol=0, atol=EXACT_LOG_ATOL)
    jr_inv_gtsam = np.array([gtsam.Rot3.LogmapDerivative(w) for w in xi[:, :3]])
    np.testing.assert_allclose(lie.so3_right_jacobian_inv(xi[:, :3]), jr_inv_gtsam,
                               rtol=0, atol=GTSAM_LOGMAP_ATOL)
    # Leading shapes other than (N,) work too.
    assert lie.so3_log(R.reshape(2, -1, 3, 3)).shape == (2, len(R) // 2, 3)
    # SE(3)'s Jr^-1 (its off-diagonal Q_r in closed form) against gtsam's, with translations
    # of a few metres: Q_r's terms scale with |u|
    xi6 = np.column_stack([xi[:, :3], rng.normal(size=(len(xi), 3)) * 2.0])
    jr6_gtsam = np.array([gtsam.Pose3.LogmapDerivative(gtsam.Pose3.Expmap(x)) for x in xi6])
    np.testing.assert_allclose(lie.se3_right_jacobian_inv(xi6), jr6_gtsam, rtol=0,
                               atol=GTSAM_LOGMAP_ATOL)


# ---------------------------------------------------------------------------------------------
# each factor in a user's own GTSAM graph (gtsam_factor)
# ---------------------------------------------------------------------------------------------

def _one_pose_rows(rng, n=12):
    """A pose T_sensor_target and n rows of each factor's data seen from it."""
    R = random_rotations(rng, 1)[0]
    t = rng.uniform(-0.05, 0.05, size=3) + np.array([0.0, 0.0, 0.4])
    to_target = lambda p: (p - t) @ R  # noqa: E731  (R^T (p - t), rows)
    q = rng.uniform([-0.05, -0.04, 0.3], [0.05, 0.04, 0.5], size=(n, 3))  # sensor frame
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.5  # across the image plane
    a_img = q * [1, 1, 0] - 0.02 * d / np.linalg.norm(d, axis=1, keepdims=True)
    b_img = q * [1, 1, 0] + 0.03 * d / np.linalg.norm(d, axis=1, keepdims=True)
    return R, t, {
        "us_wire": ({"a": to_target(a_img), "b": to_target(b_img),
                     "uv": rng.uniform(0, 400, size=(n, 2))}, {"spacing": SPACING_M_PER_PX}),
        "us_point": ({"uv": rng.uniform(0, 400, size=(n, 2))},
                     {"spacing": SPACING_M_PER_PX, "point": to_target(q[:1])[0]}),
        "us_sphere": ({"uvr": np.column_stack([rng.uniform(0, 400, size=(n, 2)),
                                                rng.uniform(20, 60, size=n)]),
                       "sphere_radius": 0.015},
                      {"spacing": SPACING_M_PER_PX,
                       "point": to_target(np.array([[0.01, 0.02, 0.004]]))[0]}),
        "corner": ({"p_board": to_target(q), "uv": rng.uniform(0, 600, size=(n, 2))},
                   {"intrinsics": K_CAMERA}),
        "point_pair": ({"tip": q + rng.normal(size=(n, 3)) * 1e-3}, {"point": to_target(q[:1])[0]}),
    }


@pytest.mark.parametrize("kind", ["us_wire", "us_point", "us_sphere", "corner", "point_pair"])
def test_gtsam_factor_jacobians_match_gtsam_numerical_derivative(kind):
    """factors.<kind>.gtsam_factor(keys, rows, noise) in a plain GTSAM graph: its linearised
    blocks equal gtsam.utils.numerical_derivative of its error in every variable (the pose and
    the parameter it makes a variable)."""
    from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

    from factorcal.factors import REGISTRY

    mod = REGISTRY[kind]
    rng = np.random.default_rng(5)
    R, t, cases = _one_pose_rows(rng)
    rows, params = cases[kind]
    (role, value), = [(r, v) for r, v in params.items() if r != "point"] or \
        [("point", params["point"])]
    keys = {"pose": 0, role: 1}
    known = {r: v for r, v in params.items() if r != role}
    factor = mod.gtsam_factor(keys, {**rows, **known}, 1.0)
    pose = gtsam.Pose3(gtsam.Rot3(R), t)

    def values(p, x):
        v = gtsam.Values()
        v.insert(0, p)
        v.insert(1, np.asarray(x, float))
        return v

    def error(p, x):
        return np.asarray(factor.unwhitenedError(values(p, x)))

    lin = factor.linearize(values(pose, value))
    A = np.array(lin.getA(), copy=True)  # GTSAM_NOTES: getA() does not own its memory
    H_pose, H_x = A[:, :6], A[:, 6:]
    np.testing.assert_allclose(H_pose, numericalDerivative21(error, pose, np.asarray(value),
                                                             delta=1e-7), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(H_x, numericalDerivative22(error, pose, np.asarray(value),
                                                          delta=1e-9), rtol=1e-5, atol=1e-4)
    assert np.all(np.isfinite(A)) and A.shape[0] == len(error(pose, value))
