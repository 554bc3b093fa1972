"""The closed-form start (factorcal.initialize): near the truth on cells factorcal's own rigs did
not make, three unknowns in one loop (AXB = YCZ), the robot cell's sphere sweep, and a start
that does not fit its data refused rather than handed to the solver."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import gtsam
import numpy as np
import pytest
import yaml
from scipy.stats import chi2

from factorcal import initialize
from factorcal import plan as planning
from factorcal.dataset import load_dataset
from factorcal.datasets.rigs import simulate
from factorcal.engine import Problem
from factorcal.errors import InputError
from factorcal.lie import compose, inverse
from factorcal.result import result_document
from factorcal.solve import calibrate

from handeye_cell import eye_in_hand_cell

BUG = Path(__file__).parent / "data" / "handeye_refused"
#: The bug cell's start, against truth.yaml: measured 0.09 deg / 0.31 mm (T_flange_camera),
#: 0.09 deg / 0.19 mm (T_base_board); before the fix 52.5, 19.9, -53.1 mm against -6.5, 3.0,
#: 53.8 (the solve then refused).
BUG_START_DEG, BUG_START_MM = 0.5, 2.0
#: tests/handeye_cell.py's cells: the start's worst error over 200 seeds measured 0.23 deg /
#: 1.36 mm (before the fix: 165-180 deg, 18-175 mm in 10 of seeds 0-19, those whose board's z
#: axis points at the camera).
CELL_SEEDS = 20
CELL_START_DEG, CELL_START_MM = 0.5, 3.0
#: factorcal plan's sphere sweep on the robot cell (5 Hz, seeds 0-7): T_flange_image's start
#: measured within 0.29 deg / 0.44 mm and the spacing within 0.9 % (before: 180 deg flips in
#: seeds 2, 4, 7, spacings 4-14 x too small and 23-28 mm off in seeds 1, 3, 6).
SPHERE_SEEDS = 8
#: ... where the solve then ended 180 deg / 86-98 mm off, 875-1072 sigma, and exited 0
SPHERE_FLIPPED_SEEDS = (2, 4, 7)
SPHERE_START_DEG, SPHERE_START_MM, SPHERE_SPACING_SHARE = 1.0, 2.0, 0.03
#: As tests/test_rigs.py: no unknown of a cold start further from the truth than this tail
#: probability of its reported covariance allows.
COLD_START_TAIL_PROBABILITY = 1e-6


def pose_error(R, t_m, T_true_mm):
    """(deg, mm) of the start (R, t in metres) against a 4x4 truth in mm."""
    e = gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(R), np.asarray(t_m) * 1e3).between(
        gtsam.Pose3(np.asarray(T_true_mm, float))))
    return np.degrees(np.linalg.norm(e[:3])), np.linalg.norm(e[3:])


def start_of(dataset_dir):
    return initialize.initial_values(Problem(load_dataset(dataset_dir)))


# --- item 1: a valid hand-eye dataset refused ----------------------------------------------------


def test_handeye_refused_cell_starts_at_its_truth():
    truth = yaml.safe_load((BUG / "truth.yaml").read_text())["transforms"]
    init = start_of(BUG / "dataset")
    for name in ("T_flange_camera", "T_base_board"):
        deg, mm = pose_error(*init[name], truth[name]["matrix"])
        assert deg < BUG_START_DEG and mm < BUG_START_MM, (name, deg, mm)


def test_handeye_refused_cell_calibrates(tmp_path):
    """... and the solve from there lands on the truth (it exited 2 before)."""
    truth = yaml.safe_load((BUG / "truth.yaml").read_text())["transforms"]
    result = result_document(calibrate(BUG / "dataset"))["transforms"]
    for name, e in result.items():
        err = gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(e["matrix"], float)).between(
            gtsam.Pose3(np.asarray(truth[name]["matrix"], float))))
        nees = float(err @ np.linalg.solve(np.asarray(e["covariance"]), err))
        assert nees < chi2.ppf(1 - COLD_START_TAIL_PROBABILITY, 6), (name, err, nees)


def test_a_start_that_does_not_fit_is_refused(monkeypatch):
    """The bug cell with the former per-view PnP (RANSAC alone): no closed form fits those
    poses, and the start is refused by name with the residual it reached, not solved from."""

    def ransac_only(obj, img, Kmat, dist):
        _, rv, tv, _ = cv2.solvePnPRansac(obj, img, Kmat, dist,
                                          reprojectionError=initialize.PNP_RANSAC_PX)
        return (cv2.Rodrigues(rv)[0], tv.reshape(3)), False

    monkeypatch.setattr(initialize, "_view_pose", ransac_only)
    with pytest.raises(InputError) as err:
        start_of(BUG / "dataset")
    text = str(err.value)
    assert "closed-form start of T_base_board, T_flange_camera that fits its data" in text
    residual = float(text.split("a median residual of ")[1].split(" sigma")[0])
    assert residual > initialize.FIT_LIMIT["view"]
    assert "px against sigma_px 0.3" in text


@pytest.mark.parametrize("rig, stream, must_say", [
    # tracker_robot with the marker poses of another cell: the loop closes nowhere near its
    # noise, whatever the closed form; refused, naming both unknowns
    ("tracker_robot", "tracker_marker.csv",
     ["closed-form start of T_base_tracker, T_flange_probe_marker", "deg",
      "mm around the loop"]),
    # pointer_touch with robot 2's poses of another cell: the tips never meet
    ("pointer_touch", "robot2.csv",
     ["closed-form start of T_base1_base2 that fits its data", "the pairs of touches.csv"]),
])
def test_data_of_another_cell_are_refused(tmp_path, rig, stream, must_say):
    """One stream taken from another seed's cell: no closed form fits; refused, saying why."""
    simulate(rig, tmp_path / "a", seed=0)
    simulate(rig, tmp_path / "b", seed=1)
    shutil.copy(tmp_path / "b" / stream, tmp_path / "a" / stream)
    with pytest.raises(InputError) as err:
        start_of(tmp_path / "a")
    for words in must_say:
        assert words in str(err.value)


def test_eye_in_hand_cells_start_within_bound(tmp_path):
    """Cells like the bug's, from a generator of their own (tests/handeye_cell.py): every
    start within CELL_START_DEG / CELL_START_MM of the truth."""
    for seed in range(CELL_SEEDS):
        truth = eye_in_hand_cell(seed, tmp_path / f"c{seed}")
        init = start_of(tmp_path / f"c{seed}")
        for name, T in truth.items():
            deg, mm = pose_error(*init[name], T)
            assert deg < CELL_START_DEG and mm < CELL_START_MM, (seed, name, deg, mm)


# --- item 3: the robot cell's sphere sweep -------------------------------------------------------


def test_sphere_sweep_on_robot_cell_starts_unflipped(tmp_path):
    """factorcal plan's sphere sweep on the robot cell: the start is neither turned 180 deg about
    the image normal nor at a spacing near 0 (the rotations about the tool centre, most of
    the rows, fit both exactly; the translations do not)."""
    p = planning.make_plan("sphere", rate=5.0)
    truths = {}
    for seed in range(SPHERE_SEEDS):
        truth, _ = planning.plan_dataset(p, "robot", 0.5, tmp_path / f"d{seed}",
                                         np.random.default_rng(seed))
        truths[seed] = truth
        init = start_of(tmp_path / f"d{seed}")
        R_true, t_true = truth["T_flange_image"]
        T_true = np.eye(4)
        T_true[:3, :3], T_true[:3, 3] = R_true, np.asarray(t_true) * 1e3
        deg, mm = pose_error(*init["T_flange_image"], T_true)
        share = np.abs(init["pixel_spacing/us"] / truth["pixel_spacing/us"] - 1).max()
        assert deg < SPHERE_START_DEG and mm < SPHERE_START_MM, (seed, deg, mm)
        assert share < SPHERE_SPACING_SHARE, (seed, init["pixel_spacing/us"])
    for seed in SPHERE_FLIPPED_SEEDS:  # and the solve from there lands on the truth
        sol = calibrate(tmp_path / f"d{seed}")
        R_true, t_true = truths[seed]["T_flange_image"]
        R, t = sol.values["T_flange_image"]
        err = gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(R), t).between(
            gtsam.Pose3(gtsam.Rot3(R_true), t_true)))
        nees = float(err @ np.linalg.solve(sol.covariance["T_flange_image"], err))
        assert nees < chi2.ppf(1 - COLD_START_TAIL_PROBABILITY, 6), (seed, err, nees)


def test_bxp_start_turned_about_the_image_normal_is_turned_back(tmp_path, monkeypatch):
    """If the linear solution comes out turned 180 deg about the image normal (c1, c2 negated),
    the other hypothesis fits the rows and is kept."""
    simulate("bxp", tmp_path, seed=0)
    truth = yaml.safe_load((tmp_path / "truth.yaml").read_text())["transforms"]
    solve = initialize.robust_lstsq

    def turned(A, b, lmeds=True, whiten=None):
        z = solve(A, b, lmeds, whiten).copy()
        z[0:6] = -z[0:6]
        return z

    monkeypatch.setattr(initialize, "robust_lstsq", turned)
    deg, mm = pose_error(*start_of(tmp_path)["T_flange_image"],
                         truth["T_flange_image"]["matrix"])
    assert deg < SPHERE_START_DEG and mm < SPHERE_START_MM, (deg, mm)


# --- item 2: AXB = YCZ ---------------------------------------------------------------------------


def _random_poses(rng, n, deg=60.0, m=0.3):
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(rng.normal(size=(n, 3)) * np.radians(deg) / 2).as_matrix()
    return R, rng.normal(size=(n, 3)) * m


def test_kronecker_axbycz_is_exact_without_noise():
    """A_i X B_i = Y C_i Z from noise-free random poses: the linear closed form returns X, Y, Z
    to rounding, in each of its three readings of the loop."""
    rng = np.random.default_rng(7)
    n = 12
    X, Y, Z = (tuple(a[0] for a in _random_poses(rng, 1)) for _ in range(3))
    A = _random_poses(rng, n)
    B = _random_poses(rng, n)
    # C_i = Y^-1 A_i X B_i Z^-1
    C = compose(*compose(*inverse(*Y), *compose(*A, *compose(*X, *B))), *inverse(*Z))
    # the loop P0 K0 P1 K1 P2 K2 = I with P0 = Y^-1, K0 = A, P1 = X, K1 = B, P2 = Z^-1,
    # K2 = C^-1, as walked
    P = [("var", "Y", True), ("var", "X", False), ("var", "Z", True)]
    K = [A, B, inverse(*C)]
    truth = {"Y": Y, "X": X, "Z": Z}
    for r in range(3):
        sol = initialize._axbycz_kronecker(K, P, r)
        for j, item in enumerate(P):
            R, t = initialize._value(item, *sol[j])
            assert np.allclose(R, truth[item[1]][0], atol=1e-9), (r, item[1])
            assert np.allclose(t, truth[item[1]][1], atol=1e-9), (r, item[1])


def test_still_runs_are_found():
    """Samples of a segment that stands still (within its noise) are grouped; moving ones
    are not."""
    rng = np.random.default_rng(3)
    R, t = _random_poses(rng, 10)
    R[2:7], t[2:7] = R[2], t[2] + rng.normal(size=(5, 3)) * 1e-4
    runs = initialize._still_runs(R, t, (1e-4, 1e-4))
    assert [list(r) for r in runs] == [[2, 3, 4, 5, 6]]


@pytest.mark.parametrize("seed,motion", [(0, "turns"), (1, "turns"), (0, "free")])
def test_dual_robot_board_cold_start(tmp_path, seed, motion):
    """The camera on robot 1, the board on robot 2: calibrate from the files alone lands on
    the truth of all three unknowns (robots taking turns: the two-step start; moving freely:
    the Kronecker start)."""
    d = simulate("dual_robot_board", tmp_path / "d", seed=seed, motion=motion)
    truth = yaml.safe_load((d / "truth.yaml").read_text())["transforms"]
    result = result_document(calibrate(d))["transforms"]
    assert set(result) == {"T_flange1_camera", "T_base1_base2", "T_flange2_board"}
    for name, e in result.items():
        err = gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(e["matrix"], float)).between(
            gtsam.Pose3(np.asarray(truth[name]["matrix"], float))))
        nees = float(err @ np.linalg.solve(np.asarray(e["covariance"]), err))
        assert nees < chi2.ppf(1 - COLD_START_TAIL_PROBABILITY, 6), (name, err, nees)


def test_nearest_rotation_is_the_polar_factor_with_det_plus_one():
    """lie.nearest_rotation (closed forms, baselines, the PLUS reader) against the polar factor
    M (M^T M)^-1/2 on noisy rotations, batched as one by one, and det +1 from a reflection."""
    from scipy.linalg import sqrtm
    from scipy.spatial.transform import Rotation

    from factorcal.lie import nearest_rotation

    rng = np.random.default_rng(3)
    M = Rotation.random(5, random_state=4).as_matrix() + 0.05 * rng.normal(size=(5, 3, 3))
    R = nearest_rotation(M)
    for Mk, Rk in zip(M, R):
        polar = Mk @ np.linalg.inv(np.real(sqrtm(Mk.T @ Mk)))
        np.testing.assert_allclose(Rk, polar, atol=1e-12)
        np.testing.assert_allclose(nearest_rotation(Mk), Rk, atol=1e-15)
    reflection = np.diag([1.0, 1.0, -1.0]) @ M[0]
    Rr = nearest_rotation(reflection)
    assert np.linalg.det(Rr) == pytest.approx(1.0) and np.allclose(Rr.T @ Rr, np.eye(3))


def test_lm_descends_from_a_start_whose_gauss_newton_step_raises_the_cost(tmp_path):
    """From a start about 40 deg and 8 cm off in T_probe_marker_image (robotic_us, 300 frames with
    its flange camera) the Gauss-Newton step raises the cost. GTSAM's default damping bound
    (1e5 on lambda I, against information entries near 1e11) then gave up at the second
    iteration and the solve returned a point 16 mm from its solution, with exit 0. Raised
    (solve.LM_LAMBDA_UPPER), LM shrinks the step until it descends and reaches the solution
    found from the closed-form start."""
    from factorcal.lie import se3_exp

    d = simulate("robotic_us", tmp_path / "rig", seed=0, n=300, camera=True)
    ds = load_dataset(d)
    sol = calibrate(ds)
    start = dict(sol.values)
    R, t = start["T_probe_marker_image"]
    start["T_probe_marker_image"] = compose(
        R, t, *se3_exp(np.array([0.017, 0.6936, 0.0653, -0.0366, -0.0218, -0.063])))
    again = calibrate(ds, initial=start)
    for name, value in sol.values.items():
        if isinstance(value, tuple) and np.shape(value[0]) == (3, 3):
            assert np.max(np.abs(again.values[name][1] - value[1])) < 1e-7, name
            assert np.max(np.abs(again.values[name][0] - value[0])) < 1e-7, name


def test_view_median_errors_equal_opencvs_per_view_medians():
    """The fit check's per-view median reprojection error in one pass (view_median_errors)
    against one cv2.projectPoints and np.median per view (_reprojection), on views of 1 to 59
    corners (odd and even counts) through a distorted camera, some of them behind it, and a
    view with a NaN corner: the same to 1e-9 px, behind-camera and NaN views alike."""
    rng = np.random.default_rng(0)
    Kmat = np.array([[800.0, 0, 320], [0, 790, 240], [0, 0, 1]])
    dist = np.array([0.1, -0.05, 0.001, -0.002, 0.01])
    obj, img, R, t = [], [], [], []
    for k in range(40):
        c = int(rng.integers(1, 60))
        o = np.c_[rng.uniform(-0.1, 0.1, (c, 2)), np.zeros(c)]
        Rk = cv2.Rodrigues(rng.normal(size=3) * 0.3)[0]
        tk = rng.normal(size=3) * 0.05 + [0, 0, 0.5 if k % 7 else -0.05]  # every 7th behind
        uv = cv2.projectPoints(o, cv2.Rodrigues(Rk)[0], tk, Kmat, dist)[0].reshape(-1, 2)
        uv = uv + rng.normal(size=(c, 2))
        if k == 5:
            uv[0, 1] = np.nan
        obj.append(o)
        img.append(uv)
        R.append(Rk)
        t.append(tk)
    got = initialize.view_median_errors(obj, img, np.array(R), np.array(t), Kmat, dist)
    ref = np.array([np.median(initialize._reprojection(o, i, Rk, tk, Kmat, dist))
                    for o, i, Rk, tk in zip(obj, img, R, t)])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    assert np.isnan(ref[5]) and (ref == initialize.BEHIND_CAMERA).sum() >= 5
    np.testing.assert_allclose(got[~np.isnan(ref)], ref[~np.isnan(ref)], rtol=0, atol=1e-9)
