"""Real eye-to-hand recording: ROS-Industrial industrial_calibration's ChArUco set
(datasets/real/industrial_charuco), imported by factorcal.import_industrial.

What could go wrong and is checked here: the importer's conversions (units, quaternion order,
stop order, board frame), the OpenCV wrappers' pose conventions (on simulated rigs with their
truth), and on the real data a cold-start calibration, its consistency with the stated noise,
and a block validation (first half of the stops against the second, both ways).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from factorcal import import_industrial as ii
from factorcal.dataset import load_dataset
from factorcal.datasets.rigs import simulate
from factorcal.errors import InputError
from factorcal.montecarlo import truth_matrix
from factorcal.result import write_result
from factorcal.solve import calibrate

DATA = Path(__file__).resolve().parents[1] / "datasets" / "real" / "industrial_charuco"
SOURCE = DATA / "source" / "test_set_charuco" / "cal_data.yaml"
IMAGE_SIZE = (1600, 1200)
POSES = ("T_base_camera", "T_flange_board")
#: Two-sided probability of the chi2 bands below.
BAND = 0.99
#: OpenCV's closed forms on the same 16 stops agree with the joint fit within this (they differ
#: among themselves by up to 5 mm / 0.2 deg); a frame or inversion mistake is off by the size of
#: the transforms (0.1-1.3 m) or by tens of degrees.
OPENCV_AGREEMENT_MM = 8.0
OPENCV_AGREEMENT_DEG = 0.5
#: The source's pose guesses (an earlier solve of its own, with its uncalibrated pinhole camera)
#: are 15 mm / 1.6 deg from the joint fit; a wrong ChArUco frame map (T_source_board) would put
#: the board guess at least one square (36 mm) or 90 deg off.
SOURCE_AGREEMENT_MM = 25.0
SOURCE_AGREEMENT_DEG = 3.0
#: The OpenCV wrappers on the simulated rigs: the bound of tests/test_baselines.py.
SIM_MAX_MM = 20.0
SIM_MAX_DEG = 1.0


def _chi2_band(dof: int):
    return chi2.ppf((1 - BAND) / 2, dof) / dof, chi2.ppf(1 - (1 - BAND) / 2, dof) / dof


# --- the importer ---------------------------------------------------------------------------------


def test_committed_dataset_is_what_the_importer_makes(tmp_path):
    """Rebuilt from the committed source files and detected corners, byte for byte."""
    out = tmp_path / "rebuilt"
    ii.import_industrial(SOURCE, out, corners=DATA / "corners.csv", image_size=IMAGE_SIZE)
    for name in ("dataset.yaml", "robot.csv", "corners.csv"):
        assert (out / name).read_text() == (DATA / name).read_text(), name
    # into its own earlier output again: replaced; into a folder of other files: refused, kept
    ii.import_industrial(SOURCE, out, corners=DATA / "corners.csv", image_size=IMAGE_SIZE)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(InputError, match="notes.txt"):
        ii.import_industrial(SOURCE, tmp_path / "mine", corners=DATA / "corners.csv",
                             image_size=IMAGE_SIZE)
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


def test_robot_stream_is_the_source_pose_files():
    """Every stop k of robot.csv is poses/k.yaml (metres -> mm, qx..qw read by key), read here
    without the importer."""
    stream = next(e for e in load_dataset(DATA).edges if e.kind == "stream").stream
    assert list(stream.t) == list(range(16))
    for k, t in enumerate(stream.t):
        doc = yaml.safe_load((SOURCE.parent / "poses" / f"{int(t)}.yaml").read_text())
        R = Rotation.from_quat([doc["qx"], doc["qy"], doc["qz"], doc["qw"]]).as_matrix()
        np.testing.assert_allclose(stream.R[k], R, atol=1e-9)
        np.testing.assert_allclose(stream.p[k], [doc["x"], doc["y"], doc["z"]], atol=1e-9)


def test_bad_pose_file_is_one_line_and_exit_2(tmp_path, capsys):
    src = tmp_path / "set"
    shutil.copytree(SOURCE.parent, src)
    pose = src / "poses" / "3.yaml"
    pose.write_text(pose.read_text().replace("qw:", "qw: 0.5 #"))
    with pytest.raises(InputError) as err:
        ii.read_pose(pose)
    assert err.value.file == str(pose) and err.value.field == "qx, qy, qz, qw"
    assert "unit quaternion" in str(err.value)
    code = ii.main(["import", str(src / "cal_data.yaml"), str(tmp_path / "out"),
                    "--corners", str(DATA / "corners.csv"), "--image-size", "1600", "1200"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and str(pose) in lines[0]
    assert not (tmp_path / "out").exists()  # nothing half written
    (src / "poses" / "5.yaml").write_text("x: 0.1\ny: 0.2\nqx: 0\nqy: 0\nqz: 0\nqw: 1\n")
    with pytest.raises(InputError, match="z: a position in metres"):
        ii.read_pose(src / "poses" / "5.yaml")


def _render_circle_grid(rows, cols, spacing_mm, K, R_cb, t_cb, size=(640, 480), px_mm=8):
    """A modified circle grid (dots 0.4 spacing wide, the big dot 0.8 at the origin, x along
    the big dot's row, y up the page) seen by the pinhole K from pose (R_cb, t_cb mm); dots
    ``r*cols + c`` at ``(c, r)`` spacings. Returns (grey image, projected dot centres)."""
    import cv2

    m = 2 * spacing_mm
    W, H = int((cols - 1) * spacing_mm + 2 * m), int((rows - 1) * spacing_mm + 2 * m)
    page = np.full((H * px_mm, W * px_mm), 255, np.uint8)
    # page pixel (X, Y) <-> board (x, y) = (X / px_mm - m, (H - Y / px_mm) - m): y up the page
    for r in range(rows):
        for c in range(cols):
            x, y = c * spacing_mm, r * spacing_mm
            d = (0.8 if r == c == 0 else 0.4) * spacing_mm
            q = 16 * px_mm  # cv2.circle's shift=4: centres and radii to 1/16 page pixel
            centre = (int(round((x + m) * q)), int(round((H - m - y) * q)))
            cv2.circle(page, centre, int(round(d / 2 * q)), 0, -1, lineType=cv2.LINE_AA,
                       shift=4)
    A = np.array([[1 / px_mm, 0, -m], [0, -1 / px_mm, H - m], [0, 0, 1]])  # page px -> board
    Hb = K @ np.column_stack([R_cb[:, 0], R_cb[:, 1], t_cb])  # board (x, y, 1) -> image
    img = cv2.warpPerspective(page, Hb @ A, size, flags=cv2.INTER_AREA, borderValue=128)
    grid = np.array([[c * spacing_mm, r * spacing_mm, 0.0] for r in range(rows)
                     for c in range(cols)])
    p = (K @ (grid @ R_cb.T + t_cb).T).T
    return img, p[:, :2] / p[:, 2:]


@pytest.mark.parametrize("roll_deg", [0, 90, 180, 270])
def test_modified_circle_grid_order(roll_deg):
    """The source's other target: big dot first, rows up the page, whatever the camera's roll
    (each roll takes another of the four turns of findCirclesGrid's order); centres within
    CIRCLE_TOL_PX of the projected dot centres (on this render 0.09 px on average and 0.20 px at
    worst: the ellipse-centre bias of a tilted dot and the render's own error together)."""
    CIRCLE_TOL_PX = 0.3
    K = np.array([[550.0, 0, 320], [0, 550, 240], [0, 0, 1]])
    # the camera looks at the page's face (board z towards the camera), tilted and rolled
    R_cb = (Rotation.from_euler("z", roll_deg, degrees=True)
            * Rotation.from_euler("xy", [180 + 20, 15], degrees=True)).as_matrix()
    centre = np.array([4.5 * 25.4, 4.5 * 25.4, 0])
    t_cb = np.array([0, 0, 650.0]) - R_cb @ centre
    img, truth = _render_circle_grid(10, 10, 25.4, K, R_cb, t_cb)
    found = ii.detect_circle_grid(img, 10, 10)
    assert found is not None
    assert np.max(np.linalg.norm(found - truth, axis=1)) < CIRCLE_TOL_PX


# --- the OpenCV wrappers' conventions, against a simulation's truth -------------------------------


@pytest.mark.parametrize("rig,static", [("handeye", False), ("handeye_fixed", True)])
def test_opencv_wrappers_find_the_simulated_truth(tmp_path, rig, static):
    d = simulate(rig, tmp_path / rig, seed=0)
    truth = yaml.safe_load((d / "truth.yaml").read_text())
    names = POSES if static else ("T_flange_camera", "T_base_board")
    ds = load_dataset(d)
    v = ii.views_of(ds)
    for method, (X, Z, _, _) in ii.opencv_hand_eye(v, static).items():
        for name, x in zip(names, (X, Z)):
            M = truth_matrix(truth, name)
            e = ii.pose_difference((M[:3, :3], M[:3, 3]), x)
            assert e["translation_mm"] < SIM_MAX_MM and e["rotation_deg"] < SIM_MAX_DEG, \
                (method, name, e)
    # the chain: the truth predicts the simulated board poses (PnP of the noisy corners)
    Mx, Mz = (truth_matrix(truth, n) for n in names)
    R, t = ii.predict_camera_board((Mx[:3, :3], Mx[:3, 3]), (Mz[:3, :3], Mz[:3, 3]),
                                   v.R_bf, v.t_bf, static)
    _, _, R_pnp, t_pnp = ii.camera_poses(v)
    assert np.max(np.linalg.norm(t - t_pnp, axis=1)) < SIM_MAX_MM * 1e-3


# --- the real recording ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def full_fit(tmp_path_factory):
    """What ``factorcal calibrate`` does (cold start, default robust step) on all 16 stops,
    less the report (its figures are 80 % of the command's time; tests/test_cli.py runs the
    command itself): the written result.yaml."""
    out = tmp_path_factory.mktemp("industrial")
    return yaml.safe_load(write_result(calibrate(DATA), out).read_text())


def _pose(entry):
    M = np.asarray(entry["matrix"], float)
    return M[:3, :3], M[:3, 3] * 1e-3


def test_calibrate_cold_start_agrees_with_opencv_and_the_source(full_fit):
    ds = load_dataset(DATA)
    ours = {n: _pose(full_fit["transforms"][n]) for n in POSES}
    for method, (X, Z, _, _) in ii.opencv_hand_eye(ii.views_of(ds), True).items():
        for name, x in zip(POSES, (X, Z)):
            e = ii.pose_difference(ours[name], x)
            assert e["translation_mm"] < OPENCV_AGREEMENT_MM, (method, name, e)
            assert e["rotation_deg"] < OPENCV_AGREEMENT_DEG, (method, name, e)
    theirs = ii.source_transforms(ii.load_source(SOURCE))
    for name in POSES:
        R, t = theirs[name]
        e = ii.pose_difference(ours[name], (R, t * 1e-3))
        assert e["translation_mm"] < SOURCE_AGREEMENT_MM and \
            e["rotation_deg"] < SOURCE_AGREEMENT_DEG, (name, e)


def test_estimated_noise_holds_on_all_stops_and_agrees_with_opencv(full_fit):
    """The source states no noise: the dataset estimates it (corners and the robot). The fit
    keeps every row, and the corner level it finds is the one OpenCV's calibrateCamera leaves
    on the same corners (free board pose per view, so no robot in it: its RMS per axis over the
    redundancy), within the estimate's own sigma a few times."""
    import cv2

    res, noise = full_fit["residuals"]["cam/board"], full_fit["noise"]
    assert res["count"] == 382 and res["downweighted"] == 0 and res["outliers"] == 0
    px = next(n for n in noise if n["field"] == "observations[0].sigma_px")
    assert px["estimated"] and px["verdict"] == "estimated"
    v = ii.views_of(load_dataset(DATA))
    rms, *_ = cv2.calibrateCamera(v.obj, v.img, v.size, None, None)
    n_corners = sum(len(o) for o in v.obj)
    dof = 2 * n_corners - (9 + 6 * len(v.obj))  # fx fy cx cy, 5 distortion, a pose per view
    opencv_sigma = rms * np.sqrt(n_corners / dof)  # per axis: rms^2 sums both axes over N
    assert abs(px["value"] - opencv_sigma) < 3 * px["std"], (px, opencv_sigma)
    for part in ("rotation_deg", "translation"):
        level = next(n for n in noise if n["field"] == f"transforms[0].sigma.{part}")
        assert level["estimated"] and level["verdict"] == "estimated", level
    assert not [w for w in full_fit.get("warnings", []) if "outlier" in w or "noise" in w]


@pytest.fixture(scope="module")
def blocks(tmp_path_factory):
    return ii.block_check(DATA, tmp_path_factory.mktemp("blocks"))


def test_block_halves_agree_within_their_covariance(blocks):
    """Stops 0-7 and 8-15 calibrated apart: each fit inside its chi2 band, no row trimmed, and
    the two estimates of each pose differ by what their covariances allow (NEES, 6 dof)."""
    assert blocks["stops"]["first"] == list(range(8))
    for name, fit in blocks["fits"].items():
        lo, hi = _chi2_band(fit["dof"])
        assert lo < fit["chi2_dof"] < hi and fit["downweighted_rows"] == 0, (name, fit)
    lo, hi = chi2.ppf((1 - BAND) / 2, 6), chi2.ppf(1 - (1 - BAND) / 2, 6)
    for name in POSES:
        assert lo < blocks["nees"][name] < hi, (name, blocks["nees"])


def test_block_prediction_factorcal_against_opencv(blocks):
    """Each half predicts the other's board poses and corners from the robot; averaged over the
    two directions, the joint fit beats every OpenCV closed form in translation, rotation and
    corners."""
    splits = blocks["splits"]
    assert set(splits) == {"first->second", "second->first"}

    def mean(method, key):
        return np.mean([s[method][key] for s in splits.values()])

    for key in ("translation_mm", "rotation_deg", "corners_px"):
        ours = mean("factorcal", key)
        for method in [*ii.HAND_EYE_METHODS, *ii.ROBOT_WORLD_METHODS]:
            assert ours < mean(method, key), (key, method, ours, mean(method, key))
