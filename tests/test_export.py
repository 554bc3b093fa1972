"""factorcal export: every format written from real results and read back with that format's OWN
conventions (xml.etree, yaml, ast, scipy; nothing of the writer's code), against result.yaml.

Conventions checked: PLUS Image-to-Probe with the pixel scale inside the matrix (mm); easy_handeye
x y z qx qy qz qw in metres, scalar-last; tf2 static_transform_publisher "x y z qx qy qz qw parent
child" (ROS 1) and its named arguments (ROS 2); URDF fixed-axis rpy, R = Rz(yaw) Ry(pitch)
Rx(roll); the ITK file holding the resampling (inverse, "from parent") transform in mm.
"""

from __future__ import annotations

import ast
import inspect
import json
import re
import xml.etree.ElementTree as ET

import gtsam
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from factorcal.datasets.rigs import simulate
from factorcal.errors import InputError
from factorcal.export import FORMATS, export
from factorcal.result import write_result
from factorcal.solve import calibrate

#: Read-back agreement: numbers are written to 15 significant digits.
MATRIX_TOL = 1e-9
#: Pixel points agree to this (mm) at a few hundred mm from the probe.
POINT_TOL_MM = 1e-7
#: Monte Carlo check of PLUS's Error: the sampled RMS within this fraction of the written one.
ERROR_MC_RTOL = 0.05
MC_SAMPLES = 20000
PIXELS = [(0.0, 0.0), (640.0, 0.0), (0.0, 480.0), (320.5, 240.25), (17.0, 431.0)]
US_IMAGE_SIZE = (640, 480)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """result.yaml of the robotic_us and handeye rigs, solved from simulated files."""
    out = {}
    for rig in ("robotic_us", "handeye"):
        root = tmp_path_factory.mktemp(rig)
        data = simulate(rig, root / "data", seed=3)
        out[rig] = write_result(calibrate(data), root / "out")
    return out


def doc_of(path):
    return yaml.safe_load(path.read_text())


def matrix(doc, name):
    return np.array(doc["transforms"][name]["matrix"], dtype=float)


def pose_from_xyz_quat(xyz, q_xyzw, scale=1.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q_xyzw).as_matrix()  # scipy: scalar-last
    T[:3, 3] = np.asarray(xyz, dtype=float) * scale
    return T


def assert_same_pose(T, T_ref, tol=MATRIX_TOL):
    np.testing.assert_allclose(T[:3, :3], T_ref[:3, :3], atol=tol)
    np.testing.assert_allclose(T[:3, 3], T_ref[:3, 3], atol=tol * max(1.0, abs(T_ref).max()))


# --- PLUS ---------------------------------------------------------------------------------------


def test_plus_matrix_maps_pixels_to_probe_points(results, tmp_path):
    res = results["robotic_us"]
    doc = doc_of(res)
    path = export(res, "plus", out=tmp_path / "plus.xml", image_size=US_IMAGE_SIZE)
    root = ET.parse(path).getroot()
    assert root.tag == "CoordinateDefinitions"
    (tr,) = root.findall("Transform")
    assert (tr.get("From"), tr.get("To")) == ("Image", "Probe")
    M = np.array(tr.get("Matrix").split(), dtype=float).reshape(4, 4)
    assert re.fullmatch(r"\d{6}_\d{6}", tr.get("Date"))
    T = matrix(doc, "T_probe_marker_image")  # mm
    su, sv = doc["pixel_spacing"]["us"]["value"]
    for u, v in PIXELS:
        p_plus = M @ [u, v, 0.0, 1.0]
        p_fc = T @ [su * u, sv * v, 0.0, 1.0]
        np.testing.assert_allclose(p_plus, p_fc, atol=POINT_TOL_MM)
    np.testing.assert_array_equal(M[3], [0, 0, 0, 1])


@pytest.mark.parametrize("spacing_std_scale", [1.0, 100.0])
def test_plus_error_is_rms_position_error_of_the_image_centre(results, tmp_path,
                                                              spacing_std_scale):
    """Error = RMS 3-D error of the centre pixel, sampled from the result's pose covariance and
    spacing std (scaled up so that the spacing's share shows too)."""
    doc = doc_of(results["robotic_us"])
    doc["pixel_spacing"]["us"]["std"] = [x * spacing_std_scale
                                         for x in doc["pixel_spacing"]["us"]["std"]]
    res = tmp_path / "result.yaml"
    res.write_text(yaml.safe_dump(doc))
    path = export(res, "plus", out=tmp_path / "plus.xml", image_size=US_IMAGE_SIZE)
    error = float(ET.parse(path).getroot().find("Transform").get("Error"))
    e = doc["transforms"]["T_probe_marker_image"]
    pose = gtsam.Pose3(np.array(e["matrix"]))
    cov = np.array(e["covariance"])
    s = np.array(doc["pixel_spacing"]["us"]["value"])
    s_std = np.array(doc["pixel_spacing"]["us"]["std"])
    u, v = (US_IMAGE_SIZE[0] - 1) / 2, (US_IMAGE_SIZE[1] - 1) / 2
    rng = np.random.default_rng(1)
    deltas = rng.multivariate_normal(np.zeros(6), cov, MC_SAMPLES)
    ss = s + rng.normal(size=(MC_SAMPLES, 2)) * s_std
    p0 = pose.transformFrom(np.array([s[0] * u, s[1] * v, 0.0]))
    err = [pose.compose(gtsam.Pose3.Expmap(d)).transformFrom(np.array([a * u, b * v, 0.0])) - p0
           for d, (a, b) in zip(deltas, ss)]
    rms = np.sqrt(np.mean(np.sum(np.square(err), axis=1)))
    assert abs(rms - error) < ERROR_MC_RTOL * error


def test_plus_names_and_no_spacing(results, tmp_path):
    path = export(results["robotic_us"], "plus", out=tmp_path / "p.xml",
                  frame_names={"image": "US", "probe_marker": "ProbeMarker"})
    tr = ET.parse(path).getroot().find("Transform")
    assert (tr.get("From"), tr.get("To")) == ("US", "ProbeMarker")
    with pytest.raises(InputError) as err:
        export(results["handeye"], "plus", out=tmp_path / "q.xml")
    assert err.value.field == "pixel_spacing"
    with pytest.raises(InputError) as err:  # not the image transform: the scale would be wrong
        export(results["robotic_us"], "plus", "T_base_tracker", out=tmp_path / "q.xml")
    assert err.value.field == "transform"
    assert not (tmp_path / "q.xml").exists()


# --- easy_handeye -------------------------------------------------------------------------------


def easy_handeye_parameters(namespace, move_group_namespace="/", move_group="manipulator",
                            eye_on_hand=None, robot_base_frame=None, robot_effector_frame=None,
                            tracking_base_frame=None, tracking_marker_frame=None,
                            freehand_robot_movement=None):
    """The signature of easy_handeye's HandeyeCalibrationParameters, which its from_dict calls
    with ``**parameters``: a key it does not know would be a TypeError there."""


def test_easy_handeye_eye_on_hand(results, tmp_path):
    res = results["handeye"]
    path = export(res, "easy_handeye", out=tmp_path / "eoh.yaml")
    calib = yaml.safe_load(path.read_text())
    params = calib["parameters"]
    inspect.signature(easy_handeye_parameters).bind(**params)
    assert params["eye_on_hand"] is True
    assert params["robot_effector_frame"] == "flange"
    assert params["tracking_base_frame"] == "camera"
    assert params["robot_base_frame"] == "base"
    assert params["tracking_marker_frame"] == "board"
    tr = calib["transformation"]
    # easy_handeye publishes it as robot_effector_frame -> tracking_base_frame, metres
    T = pose_from_xyz_quat([tr["x"], tr["y"], tr["z"]],
                           [tr["qx"], tr["qy"], tr["qz"], tr["qw"]], scale=1000.0)
    assert_same_pose(T, matrix(doc_of(res), "T_flange_camera"))


def test_easy_handeye_eye_on_base_and_easy_handeye2(results, tmp_path):
    res = results["robotic_us"]
    calib = yaml.safe_load(export(res, "easy_handeye", out=tmp_path / "eob.yaml").read_text())
    params = calib["parameters"]
    inspect.signature(easy_handeye_parameters).bind(**params)
    assert params["eye_on_hand"] is False
    assert (params["robot_base_frame"], params["tracking_base_frame"]) == ("base", "tracker")
    assert (params["robot_effector_frame"], params["tracking_marker_frame"]) \
        == ("flange", "probe_marker")
    tr = calib["transformation"]
    T = pose_from_xyz_quat([tr["x"], tr["y"], tr["z"]],
                           [tr["qx"], tr["qy"], tr["qz"], tr["qw"]], scale=1000.0)
    assert_same_pose(T, matrix(doc_of(res), "T_base_tracker"))

    # easy_handeye2: an easy_handeye2_msgs/HandeyeCalibration message as YAML
    c2 = yaml.safe_load(export(res, "easy_handeye2", out=tmp_path / "eob.calib").read_text())
    assert set(c2) == {"parameters", "transform"}
    assert set(c2["parameters"]) == {
        "name", "calibration_type", "robot_base_frame", "robot_effector_frame",
        "tracking_base_frame", "tracking_marker_frame", "freehand_robot_movement",
        "move_group_namespace", "move_group"}
    assert c2["parameters"]["calibration_type"] == "eye_on_base"
    t, r = c2["transform"]["translation"], c2["transform"]["rotation"]
    T2 = pose_from_xyz_quat([t["x"], t["y"], t["z"]], [r["x"], r["y"], r["z"], r["w"]], 1000.0)
    assert_same_pose(T2, matrix(doc_of(res), "T_base_tracker"))


# --- ROS 1 / ROS 2 / URDF -----------------------------------------------------------------------


def test_ros1_static_transform_publisher(results, tmp_path):
    res = results["robotic_us"]
    path = export(res, "ros1", "T_flange_probe_marker", out=tmp_path / "tf.launch")
    root = ET.parse(path).getroot()
    assert root.tag == "launch"
    (node,) = root.findall("node")
    assert (node.get("pkg"), node.get("type")) == ("tf2_ros", "static_transform_publisher")
    args = node.get("args").split()
    assert len(args) == 9
    assert args[7:] == ["flange", "probe_marker"]  # frame_id (parent), child_frame_id
    x = [float(a) for a in args[:7]]
    T = pose_from_xyz_quat(x[:3], x[3:7], scale=1000.0)
    assert_same_pose(T, matrix(doc_of(res), "T_flange_probe_marker"))


def _ros2_node_call(tree):
    for n in ast.walk(tree):
        if isinstance(n, ast.Call) and getattr(n.func, "id", getattr(n.func, "attr", "")) == "Node":
            return {k.arg: ast.literal_eval(k.value) for k in n.keywords}
    raise AssertionError("no Node(...) call")


def test_ros2_launch_file(results, tmp_path):
    res = results["handeye"]
    path = export(res, "ros2", out=tmp_path / "tf.launch.py")
    tree = ast.parse(path.read_text())
    imports = {(n.module, a.name) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
               for a in n.names}
    assert ("launch_ros.actions", "Node") in imports and ("launch", "LaunchDescription") in imports
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description"
               for n in tree.body)
    kw = _ros2_node_call(tree)
    assert (kw["package"], kw["executable"]) == ("tf2_ros", "static_transform_publisher")
    a = kw["arguments"]
    named = dict(zip(a[::2], a[1::2]))
    assert set(named) == {"--x", "--y", "--z", "--qx", "--qy", "--qz", "--qw", "--frame-id",
                          "--child-frame-id"}
    assert (named["--frame-id"], named["--child-frame-id"]) == ("flange", "camera")
    T = pose_from_xyz_quat([float(named[k]) for k in ("--x", "--y", "--z")],
                           [float(named[k]) for k in ("--qx", "--qy", "--qz", "--qw")], 1000.0)
    assert_same_pose(T, matrix(doc_of(res), "T_flange_camera"))


def _rot(axis, a):
    c, s = np.cos(a), np.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


@pytest.mark.parametrize("rig, name", [("robotic_us", "T_probe_marker_image"),
                                       ("robotic_us", "T_base_tracker"),
                                       ("handeye", "T_flange_camera")])
def test_urdf_fixed_joint(results, tmp_path, rig, name):
    res = results[rig]
    root = ET.parse(export(res, "urdf", name, out=tmp_path / "x.urdf")).getroot()
    assert root.tag == "robot"
    (joint,) = root.findall("joint")
    assert joint.get("type") == "fixed"
    parent, child = joint.find("parent").get("link"), joint.find("child").get("link")
    assert {lk.get("name") for lk in root.findall("link")} == {parent, child}
    assert f"T_{parent}_{child}" == name
    origin = joint.find("origin")
    xyz = np.array(origin.get("xyz").split(), dtype=float)
    r, p, y = (float(x) for x in origin.get("rpy").split())
    R_ref = matrix(doc_of(res), name)[:3, :3]
    np.testing.assert_allclose(Rotation.from_euler("xyz", [r, p, y]).as_matrix(), R_ref,
                               atol=MATRIX_TOL)  # scipy lower-case: extrinsic = URDF's
    np.testing.assert_allclose(_rot("z", y) @ _rot("y", p) @ _rot("x", r), R_ref, atol=MATRIX_TOL)
    np.testing.assert_allclose(xyz * 1000.0, matrix(doc_of(res), name)[:3, 3], atol=1e-9)


# --- ITK ----------------------------------------------------------------------------------------


def test_itk_holds_the_resampling_transform(results, tmp_path):
    """The file's x' = A x + b maps a PARENT-frame point to the child frame (ITK's resampling /
    Slicer's "from parent" transform), in mm."""
    res = results["robotic_us"]
    text = export(res, "itk", "T_probe_marker_image", out=tmp_path / "t.tfm").read_text()
    lines = text.splitlines()
    assert lines[0] == "#Insight Transform File V1.0"
    assert any("LPS" in ln and "from parent" in ln for ln in lines if ln.startswith("#"))
    tags = dict(ln.split(":", 1) for ln in lines if ln.strip() and not ln.startswith("#"))
    assert tags["Transform"].strip() == "AffineTransform_double_3_3"
    params = np.array(tags["Parameters"].split(), dtype=float)
    assert params.shape == (12,)
    np.testing.assert_array_equal(np.array(tags["FixedParameters"].split(), dtype=float), 0)
    A, b = params[:9].reshape(3, 3), params[9:]
    T = matrix(doc_of(res), "T_probe_marker_image")  # child image -> parent probe_marker, mm
    rng = np.random.default_rng(2)
    for p_child in rng.uniform(-100, 100, size=(5, 3)):
        p_parent = T[:3, :3] @ p_child + T[:3, 3]
        np.testing.assert_allclose(A @ p_parent + b, p_child, atol=1e-9)
    # Slicer: from-parent (LPS) -> RAS by F . F, its to-parent is the inverse: F T F
    F = np.diag([-1.0, -1.0, 1.0, 1.0])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = A, b
    np.testing.assert_allclose(np.linalg.inv(F @ M @ F), F @ T @ F, atol=1e-9)


# --- JSON ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("rig", ["robotic_us", "handeye"])
def test_json_round_trip(results, rig):
    res = results[rig]
    doc = doc_of(res)
    path = export(res, "json")
    assert path == res.parent / "result.json"
    j = json.loads(path.read_text())
    assert j["length_unit"] == doc["length_unit"]
    assert set(j["transforms"]) == set(doc["transforms"])
    for name, e in doc["transforms"].items():
        je = j["transforms"][name]
        assert f"T_{je['parent']}_{je['child']}" == name
        for key in ("matrix", "translation", "quaternion_wxyz", "std_translation",
                    "std_rotation_deg", "covariance"):
            np.testing.assert_allclose(je[key], e[key], rtol=1e-12, atol=0)
    for key in ("pixel_spacing", "intrinsics", "points"):
        assert j.get(key) == doc.get(key)
    if rig == "robotic_us":
        assert (j["transforms"]["T_flange_probe_marker"]["parent"],
                j["transforms"]["T_probe_marker_image"]["child"]) == ("flange", "image")


# --- units, every format, bad input -------------------------------------------------------------


def test_metre_result_gives_the_same_ros_pose(results, tmp_path):
    doc = doc_of(results["robotic_us"])
    doc["length_unit"] = "m"
    for e in doc["transforms"].values():
        M = np.array(e["matrix"])
        M[:3, 3] /= 1000.0
        e["matrix"] = M.tolist()
        S = np.diag([1.0] * 3 + [1e-3] * 3)
        e["covariance"] = (S @ np.array(e["covariance"]) @ S).tolist()
    for s in doc["pixel_spacing"].values():
        s["value"] = [x / 1000.0 for x in s["value"]]
        s["std"] = [x / 1000.0 for x in s["std"]]
    m_path = tmp_path / "m" / "result.yaml"
    m_path.parent.mkdir()
    m_path.write_text(yaml.safe_dump(doc))
    a = ET.parse(export(results["robotic_us"], "ros1", out=tmp_path / "a.launch")).getroot()
    b = ET.parse(export(m_path, "ros1", out=tmp_path / "b.launch")).getroot()
    xa = np.array(a.find("node").get("args").split()[:7], dtype=float)
    xb = np.array(b.find("node").get("args").split()[:7], dtype=float)
    np.testing.assert_allclose(xa, xb, atol=1e-12)
    Ma = ET.parse(export(results["robotic_us"], "plus", out=tmp_path / "a.xml")).getroot()
    Mb = ET.parse(export(m_path, "plus", out=tmp_path / "b.xml")).getroot()
    np.testing.assert_allclose(np.array(Ma[0].get("Matrix").split(), dtype=float),
                               np.array(Mb[0].get("Matrix").split(), dtype=float), atol=1e-9)


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_every_format_writes_atomically_next_to_the_result(results, fmt):
    res = results["robotic_us"]
    path = export(res, fmt)
    assert path.parent == res.parent and path.stat().st_size > 0
    assert not [p for p in res.parent.iterdir() if p.name.endswith(".tmp")]


def test_bad_input_names_the_field(results, tmp_path):
    res = results["robotic_us"]
    with pytest.raises(InputError) as err:
        export(res, "vtk")
    assert err.value.field == "--to" and "plus" in str(err.value)
    with pytest.raises(InputError) as err:
        export(res, "urdf", "T_base_nowhere")
    assert err.value.field == "transform" and "T_base_tracker" in str(err.value)
    with pytest.raises(InputError) as err:
        export(res, "urdf", eye_on_hand=True)  # an option urdf does not take
    assert err.value.field == "eye_on_hand"
    bad = tmp_path / "result.yaml"
    bad.write_text("format: factorcal-dataset/1\n")
    with pytest.raises(InputError) as err:
        export(bad, "json")
    assert err.value.field == "format"
    doc = doc_of(res)
    doc["transforms"]["T_base_tracker"]["matrix"][0][0] += 1e-3
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError) as err:
        export(bad, "ros1", "T_base_tracker")
    assert err.value.field == "transforms.T_base_tracker.matrix"
    with pytest.raises(InputError) as err:
        export(res, "plus", image_size="640x480")
    assert err.value.field == "image_size"
    out = tmp_path / "keep.launch"
    out.write_text("previous")
    with pytest.raises(InputError):
        export(res, "ros1", "T_nowhere", out=out)
    assert out.read_text() == "previous"
