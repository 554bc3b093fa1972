"""Tests of the factorcal-dataset/1 loader: SI values out, one clear InputError for bad input."""

from __future__ import annotations

import csv
import math
import shutil
from dataclasses import astuple
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from factorcal.dataset import (M_DATASET_MAX_EXTENT, MM_DATASET_MIN_EXTENT, QUAT_NORM_TOL,
                               SIGMA_ROTATION_MAX_DEG, SIGMA_TRANSLATION_MAX_M, Estimate,
                               dataset_dir, load_dataset, quat_wxyz_to_matrix)
from factorcal.datasets.rigs import simulate
from factorcal.errors import InputError

S = math.sqrt(0.5)


# --------------------------------------------------------------------------------------------
# a small dataset, written by hand in either unit
# --------------------------------------------------------------------------------------------


def dataset_files(unit: str = "mm", quat_cols: str = "qw,qx,qy,qz") -> tuple[str, dict[str, str]]:
    """dataset.yaml text and the CSV files of one small cell, lengths given in `unit`."""
    f = 1.0 if unit == "mm" else 1e-3

    def L(x: float) -> str:  # a length in mm, written in the dataset's unit
        return f"{x * f:.12g}"

    yml = f"""\
format: factorcal-dataset/1
length_unit: {unit}
name: test cell
description: a small hand-written dataset
transforms:
  - {{parent: base, child: flange, stream: robot.csv,
     sigma: {{translation: {L(0.05)}, rotation_deg: 0.01}}}}
  - {{parent: flange, child: image, unknown: true}}
  - {{parent: base, child: phantom, unknown: true}}
  - {{parent: phantom, child: wires,
     value: {{translation: [{L(10)}, {L(20)}, {L(30)}], quaternion_wxyz: [0.707107, 0, 0, 0.707107]}}}}
  - {{parent: flange, child: camera, unknown: true}}
  - {{parent: base, child: board, unknown: true}}
  - parent: base
    child: tip_frame
    value:
      matrix:
        - [0, -1, 0, {L(1)}]
        - [1, 0, 0, {L(2)}]
        - [0, 0, 1, {L(3)}]
        - [0, 0, 0, 1]
sensors:
  us: {{kind: ultrasound, frame: image, pixel_spacing: [{L(0.1)}, {L(0.2)}]}}
  cam: {{kind: camera, frame: camera, model: opencv5, image_size: [640, 480],
        intrinsics: {{fx: 800, fy: 810, cx: 320, cy: 240, dist: [0.1, -0.2, 0.001, 0.002]}}}}
  tip1: {{kind: pointer, frame: tip_frame, tip: [0, 0, {L(100)}]}}
targets:
  cross: {{kind: point, frame: base}}
  zph: {{kind: wires, frame: wires, wires: [[[0, 0, 0], [0, 0, {L(50)}]],
                                          [[{L(10)}, 0, 0], [{L(10)}, 0, {L(50)}]]]}}
  board: {{kind: checkerboard, frame: board, rows: 3, cols: 4, square: {L(25)}}}
  pin: {{kind: point, frame: base, position: [{L(1)}, {L(2)}, {L(3)}]}}
observations:
  - {{sensor: us, target: cross, file: us_points.csv, sigma_px: 0.5}}
  - {{sensor: us, target: zph, file: us_wires.csv, sigma_px: 0.5, sigma_elevation: {L(2)}}}
  - {{sensor: cam, target: board, file: corners.csv, sigma_px: 0.3}}
  - {{sensor: tip1, target: pin, file: touches.csv, sigma: {L(0.2)}}}
"""
    # robot poses (x, y, z in mm; quaternion wxyz), rows deliberately out of time order
    poses = [
        (2.0, (100.0, 200.0, 300.0), (S, 0.0, 0.0, S)),  # 90 deg about z
        (0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        (1.0, (-5.5, 4.25, 1000.0), (0.5, 0.5, 0.5, 0.5)),  # 120 deg about (1,1,1)
    ]
    names = quat_cols.split(",")
    pos = {"qw": 0, "qx": 1, "qy": 2, "qz": 3}
    robot = [f"t,x,y,z,{quat_cols},status"]
    for t, (x, y, z), q in poses:
        qs = ",".join(f"{q[pos[n]]:.6f}" for n in names)
        robot.append(f"{t},{L(x)},{L(y)},{L(z)},{qs},ok")
    files = {
        "robot.csv": "\n".join(robot) + "\n",
        "us_points.csv": "t,u,v\n0,100.5,200.25\n1,101,201\n",
        "us_wires.csv": "t,u,v,wire,score\n0,10,20,0,0.9\n0,30,20,1,0.8\n1,11,21,1,0.7\n",
        "corners.csv": "t,corner,u,v\n0,0,100,100\n0,11,300,200\n2,5,150,160\n",
        "touches.csv": "t\n0\n2\n",
    }
    return yml, files


def write(root: Path, yml: str, files: dict[str, str | bytes]) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.yaml").write_text(yml)
    for name, text in files.items():
        if isinstance(text, bytes):
            (root / name).write_bytes(text)
        else:
            (root / name).write_text(text)
    return root


# --------------------------------------------------------------------------------------------
# values
# --------------------------------------------------------------------------------------------


def test_values_come_out_in_si(tmp_path):
    ds = load_dataset(write(tmp_path, *dataset_files("mm")))
    assert ds.length_unit == "mm" and ds.scale == 1e-3
    assert ds.name == "test cell"
    assert [e.kind for e in ds.edges] == ["stream", "unknown", "unknown", "known", "unknown",
                                          "unknown", "known"]
    assert [e.index for e in ds.edges] == list(range(7))
    robot = ds.edges[0].stream
    assert robot.file == "robot.csv"
    np.testing.assert_array_equal(robot.t, [0.0, 1.0, 2.0])  # sorted
    np.testing.assert_allclose(robot.p, [[0, 0, 0], [-5.5e-3, 4.25e-3, 1.0], [0.1, 0.2, 0.3]])
    np.testing.assert_allclose(robot.R[0], np.eye(3))
    np.testing.assert_allclose(robot.R[2], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(robot.R[1], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
    assert robot.t.dtype == robot.R.dtype == robot.p.dtype == np.float64
    assert robot.sigma_translation == pytest.approx(0.05e-3)
    assert robot.sigma_rotation == pytest.approx(math.radians(0.01))
    wires_edge = ds.edges[3]
    assert (wires_edge.parent, wires_edge.child) == ("phantom", "wires")
    np.testing.assert_allclose(wires_edge.p, [0.01, 0.02, 0.03])
    np.testing.assert_allclose(wires_edge.R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(ds.edges[6].R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(ds.edges[6].p, [1e-3, 2e-3, 3e-3])
    assert ds.edges[1].stream is None and ds.edges[1].R is None and ds.edges[1].p is None

    us, cam, tip = ds.sensors["us"], ds.sensors["cam"], ds.sensors["tip1"]
    np.testing.assert_allclose(us.pixel_spacing, [1e-4, 2e-4])
    np.testing.assert_allclose(cam.intrinsics, [800, 810, 320, 240, 0.1, -0.2, 0.001, 0.002, 0])
    assert cam.image_size == (640, 480) and us.image_size is None
    np.testing.assert_allclose(tip.tip, [0, 0, 0.1])

    zph, board, pin = ds.targets["zph"], ds.targets["board"], ds.targets["pin"]
    assert ds.targets["cross"].position is None
    np.testing.assert_allclose(pin.position, [1e-3, 2e-3, 3e-3])
    assert zph.wires.shape == (2, 2, 3)
    np.testing.assert_allclose(zph.wires[1], [[0.01, 0, 0], [0.01, 0, 0.05]])
    assert (board.rows, board.cols, board.square) == (3, 4, pytest.approx(0.025))
    pts = board.board_points()
    assert pts.shape == (12, 3)
    np.testing.assert_allclose(pts[5], [0.025, 0.025, 0])  # j = 5 = 1*4 + 1
    np.testing.assert_allclose(pts[11], [0.075, 0.05, 0])

    o_pt, o_w, o_c, o_pp = ds.observations
    assert [o.kind for o in ds.observations] == ["us_point", "us_wire", "corner", "point_pair"]
    np.testing.assert_allclose(o_pt.uv, [[100.5, 200.25], [101, 201]])
    assert o_pt.sigma_px == 0.5 and o_pt.sigma_elevation == pytest.approx(1e-3)
    assert o_w.sigma_elevation == pytest.approx(2e-3)
    np.testing.assert_array_equal(o_w.wire, [0, 1, 1])
    np.testing.assert_array_equal(o_w.line, [2, 3, 4])
    np.testing.assert_array_equal(o_c.corner, [0, 11, 5])
    assert o_c.wire is None and o_w.corner is None
    assert o_pp.uv is None and o_pp.sigma == pytest.approx(2e-4)
    np.testing.assert_array_equal(o_pp.t, [0, 2])
    assert ds.to_unit(0.025) == pytest.approx(25.0)
    assert ds.edge_between("image", "flange") is ds.edges[1]


def test_quaternions_match_scipy():
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(quat_wxyz_to_matrix(q),
                               Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), atol=1e-12)


def test_mm_and_m_give_the_same_si(tmp_path):
    a = load_dataset(write(tmp_path / "mm", *dataset_files("mm")))
    b = load_dataset(write(tmp_path / "m", *dataset_files("m")))
    assert b.scale == 1.0
    for ea, eb in zip(a.edges, b.edges):
        for attr in ("R", "p"):
            if getattr(ea, attr) is not None:
                np.testing.assert_allclose(getattr(ea, attr), getattr(eb, attr), rtol=1e-12)
        if ea.stream is not None:
            np.testing.assert_allclose(ea.stream.p, eb.stream.p, rtol=1e-12)
            np.testing.assert_allclose(ea.stream.R, eb.stream.R, rtol=1e-12)
            assert ea.stream.sigma_translation == pytest.approx(eb.stream.sigma_translation)
    for n in a.sensors:
        for attr in ("pixel_spacing", "tip", "intrinsics"):
            va, vb = getattr(a.sensors[n], attr), getattr(b.sensors[n], attr)
            assert (va is None) == (vb is None)
            if va is not None:
                np.testing.assert_allclose(va, vb, rtol=1e-12)
    for n in a.targets:
        for attr in ("position", "wires", "square"):
            va, vb = getattr(a.targets[n], attr), getattr(b.targets[n], attr)
            if va is not None:
                np.testing.assert_allclose(va, vb, rtol=1e-12)
    for oa, ob in zip(a.observations, b.observations):
        assert oa.sigma_elevation == pytest.approx(ob.sigma_elevation)
        assert oa.sigma == pytest.approx(ob.sigma)


def test_quaternion_column_order_is_read_by_name(tmp_path):
    a = load_dataset(write(tmp_path / "a", *dataset_files("mm", "qw,qx,qy,qz")))
    b = load_dataset(write(tmp_path / "b", *dataset_files("mm", "qx,qy,qz,qw")))
    c = load_dataset(write(tmp_path / "c", *dataset_files("mm", "qz,qw,qy,qx")))
    np.testing.assert_array_equal(a.edges[0].stream.R, b.edges[0].stream.R)
    np.testing.assert_array_equal(a.edges[0].stream.R, c.edges[0].stream.R)
    assert not np.allclose(a.edges[0].stream.R[1], np.eye(3))


def test_unsorted_rows_are_sorted_with_their_poses(tmp_path):
    yml, files = dataset_files()
    files["robot.csv"] = ("t,x,y,z,qw,qx,qy,qz\n"
                          "3,300,0,0,1,0,0,0\n1,100,0,0,0,1,0,0\n2,200,0,0,0,0,1,0\n")
    robot = load_dataset(write(tmp_path, yml, files)).edges[0].stream
    np.testing.assert_array_equal(robot.t, [1, 2, 3])
    np.testing.assert_allclose(robot.p[:, 0], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(robot.R[0], np.diag([1, -1, -1]))  # 180 deg about x
    np.testing.assert_allclose(robot.R[1], np.diag([-1, 1, -1]))
    np.testing.assert_allclose(robot.R[2], np.eye(3))


def test_defaults_and_alternative_spellings(tmp_path):
    yml, files = dataset_files()
    for old, new in [
        ("sigma: {translation: 0.05, rotation_deg: 0.01}", "sigma: {translation: 5e-2}"),
        ("quaternion_wxyz: [0.707107, 0, 0, 0.707107]", "quaternion_xyzw: [0, 0, 0.707107, 0.707107]"),
        ("tip: [0, 0, 100]", "tip: [0, 0, 100]}\n  tip2: {kind: pointer, frame: base"),
        ("intrinsics: {fx: 800, fy: 810, cx: 320, cy: 240, dist: [0.1, -0.2, 0.001, 0.002]}",
         "intrinsics: unknown"),
        ("pixel_spacing: [0.1, 0.2]", "pixel_spacing: unknown"),
    ]:
        assert old in yml, old
        yml = yml.replace(old, new)
    ds = load_dataset(write(tmp_path, yml, files))
    robot = ds.edges[0].stream
    assert robot.sigma_translation == pytest.approx(5e-5) and robot.sigma_rotation == 0.0
    np.testing.assert_allclose(ds.edges[3].R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_array_equal(ds.sensors["tip2"].tip, [0, 0, 0])
    assert ds.sensors["cam"].intrinsics is None and ds.sensors["us"].pixel_spacing is None
    # the dataset.yaml itself may be given instead of its directory
    assert len(load_dataset(tmp_path / "dataset.yaml").edges) == 7


def test_no_sigma_means_zero(tmp_path):
    yml, files = dataset_files()
    yml = yml.replace(",\n     sigma: {translation: 0.05, rotation_deg: 0.01}}", "}")
    robot = load_dataset(write(tmp_path, yml, files)).edges[0].stream
    assert robot.sigma_translation == 0.0 and robot.sigma_rotation == 0.0


def test_pose_streams_alone_need_no_observations(tmp_path):
    """A tracker-robot cell (AX = YB): two pose streams, two unknowns, no image observations."""
    yml = """\
format: factorcal-dataset/1
length_unit: m
transforms:
  - {parent: base, child: flange, stream: robot.csv}
  - {parent: tracker, child: marker, stream: tracker.csv}
  - {parent: base, child: tracker, unknown: true}
  - {parent: flange, child: marker, unknown: true}
sensors: {}
targets: {}
observations: []
"""
    csv_text = "t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n1,0.5,0,0,1,0,0,0\n"
    ds = load_dataset(write(tmp_path, yml, {"robot.csv": csv_text, "tracker.csv": csv_text}))
    assert ds.observations == [] and ds.sensors == {} and ds.targets == {}
    assert [e.kind for e in ds.edges] == ["stream", "stream", "unknown", "unknown"]
    np.testing.assert_allclose(ds.edges[1].stream.p[1], [0.5, 0, 0])


def _image_cell(root: Path, images: str, observations: str = "[]") -> Path:
    """A tracked-probe cell whose observations are still to come from raw images."""
    yml = f"""\
format: factorcal-dataset/1
length_unit: mm
images: {images}
transforms:
  - {{parent: tracker, child: probe, stream: probe.csv}}
  - {{parent: probe, child: image, unknown: true}}
  - {{parent: tracker, child: phantom, value: {{translation: [0, 0, 100], quaternion_wxyz: [1, 0, 0, 0]}}}}
sensors:
  us: {{kind: ultrasound, frame: image, pixel_spacing: unknown}}
targets:
  zph: {{kind: wires, frame: phantom, wires: [[[0, 0, 0], [0, 40, 0]]]}}
observations: {observations}
"""
    csv_text = "t,x,y,z,qw,qx,qy,qz\n0,100,0,0,1,0,0,0\n1.5,100,10,0,1,0,0,0\n"
    return write(root, yml, {"probe.csv": csv_text})


def test_images_key_names_a_png_folder_or_a_metafile(tmp_path):
    root = _image_cell(tmp_path / "png", "frames")
    (root / "frames").mkdir()
    for name in ("0.png", "1.5.png", "notes.txt"):
        (root / "frames" / name).write_bytes(b"\x89PNG\r\n\x1a\n")
    ds = load_dataset(root)
    assert ds.images == root / "frames" and ds.observations == []

    root = _image_cell(tmp_path / "mha" / "ds", "../rec.igs.mha")  # beside the dataset is fine
    (tmp_path / "mha" / "rec.igs.mha").write_text("ObjectType = Image\nNDims = 3\n")
    assert load_dataset(root).images == root / "../rec.igs.mha"

    assert load_dataset(write(tmp_path / "plain", *dataset_files())).images is None


def test_a_frame_added_after_a_load_is_checked_at_the_next(tmp_path):
    """A folder already checked in this process is not read again, but only while its listing
    is the same: a frame added since, that is no PNG, is refused by the next load."""
    root = _image_cell(tmp_path / "png", "frames")
    (root / "frames").mkdir()
    (root / "frames" / "0.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    load_dataset(root)
    load_dataset(root)  # the same listing: nothing to read
    (root / "frames" / "1.5.png").write_bytes(b"GIF89a")
    with pytest.raises(InputError, match="not a PNG image"):
        load_dataset(root)


@pytest.mark.parametrize("images, make, got", [
    ("frames", None, "does not exist"),
    ("/abs/rec.mha", None, "absolute path"),
    ("frames", lambda r: (r / "frames").mkdir(), "without PNG files"),
    ("frames", lambda r: ((r / "frames").mkdir(), (r / "frames" / "first.png").write_bytes(b"")),
     "frames/first.png"),
    ("rec.txt", lambda r: (r / "rec.txt").write_text("ObjectType = Image\n"), "neither"),
    ("rec.mha", lambda r: (r / "rec.mha").write_bytes(b"\x89PNG\r\n"), "does not"),
    ("[1, 2]", None, "a list"),
    ("''", None, "''"),
])
def test_bad_images_key(tmp_path, images, make, got):
    root = _image_cell(tmp_path, images)
    if make is not None:
        make(root)
    with pytest.raises(InputError) as info:
        load_dataset(root)
    err = info.value
    assert (err.file, err.field) == ("dataset.yaml", "images"), str(err)
    assert got in str(err) and str(err).startswith("dataset.yaml: images: expected ")


def test_ten_thousand_rows_load(tmp_path):
    """Large files load with every row intact (speed belongs to the benchmark, not the tests)."""
    yml, files = dataset_files()
    n = 10_000
    rng = np.random.default_rng(0)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    xyz = rng.uniform(-500, 500, size=(n, 3))
    lines = ["t,x,y,z,qx,qy,qz,qw"]
    lines += [f"{i * 0.01:.6f},{a:.6f},{b:.6f},{c:.6f},{q1:.6f},{q2:.6f},{q3:.6f},{q0:.6f}"
              for i, ((a, b, c), (q0, q1, q2, q3)) in enumerate(zip(xyz, q))]
    files["robot.csv"] = "\n".join(lines) + "\n"
    files["corners.csv"] = "t,corner,u,v\n" + "".join(
        f"{i // 12},{i % 12},{100 + i % 7},{200 + i % 5}\n" for i in range(n))
    root = write(tmp_path, yml, files)
    ds = load_dataset(root)
    assert ds.edges[0].stream.t.shape == (n,) and len(ds.observations[2]) == n
    np.testing.assert_allclose(ds.edges[0].stream.R[0], quat_wxyz_to_matrix(q[0]), atol=1e-5)
    np.testing.assert_allclose(ds.edges[0].stream.R[-1], quat_wxyz_to_matrix(q[-1]), atol=1e-5)
    np.testing.assert_allclose(ds.edges[0].stream.p[-1], xyz[-1] * 1e-3, atol=1e-9)


# --------------------------------------------------------------------------------------------
# bad input: one InputError naming the file and the field
# --------------------------------------------------------------------------------------------


def _y(old: str, new: str):
    def mutate(yml: str, files: dict) -> str:
        assert old in yml, old
        return yml.replace(old, new, 1)
    return mutate


def _csv(name: str, text: str | bytes):
    def mutate(yml: str, files: dict) -> str:
        files[name] = text
        return yml
    return mutate


def _del(name: str):
    def mutate(yml: str, files: dict) -> str:
        del files[name]
        return yml
    return mutate


ROBOT_HEAD = "t,x,y,z,qw,qx,qy,qz\n"

BAD = {
    # dataset.yaml
    "malformed yaml": (_y("transforms:\n", "transforms: [\n"), "dataset.yaml", "line "),
    "yaml bad indentation": (_y("  cross: {kind", " cross: {kind"), "dataset.yaml", "line "),
    "yaml not a mapping": (lambda y, f: "- just\n- a list\n", "dataset.yaml", "top level"),
    "empty yaml": (lambda y, f: "", "dataset.yaml", "top level"),
    "duplicate yaml key": (_y("length_unit: mm\n", "length_unit: mm\nlength_unit: m\n"),
                           "dataset.yaml", "line 3"),
    "wrong format": (_y("factorcal-dataset/1", "factorcal-dataset/2"), "dataset.yaml", "format"),
    "missing format": (_y("format: factorcal-dataset/1\n", ""), "dataset.yaml", "format"),
    "unknown top key": (_y("name: test cell", "colour: blue"), "dataset.yaml", "colour"),
    "bad length unit": (_y("length_unit: mm", "length_unit: cm"), "dataset.yaml", "length_unit"),
    "missing length unit": (_y("length_unit: mm\n", ""), "dataset.yaml", "length_unit"),
    "empty transforms": (lambda y, f: y[:y.index("transforms:")] + "transforms: []\n"
                         + y[y.index("sensors:"):], "dataset.yaml", "transforms"),
    "unknown transform key": (_y("child: image, unknown: true", "child: image, unknown: true, foo: 1"),
                              "dataset.yaml", "transforms[1].foo"),
    "unknown: false": (_y("child: image, unknown: true", "child: image, unknown: false"),
                       "dataset.yaml", "transforms[1].unknown"),
    "two kinds": (_y("child: image, unknown: true", "child: image, unknown: true, stream: robot.csv"),
                  "dataset.yaml", "transforms[1]"),
    "same parent and child": (_y("child: image, unknown: true", "child: flange, unknown: true"),
                              "dataset.yaml", "transforms[1].child"),
    "frame pair twice": (_y("{parent: base, child: board, unknown: true}",
                            "{parent: flange, child: base, unknown: true}"),
                         "dataset.yaml", "transforms[5]"),
    "frame not a string": (_y("parent: flange, child: image", "parent: 3, child: image"),
                           "dataset.yaml", "transforms[1].parent"),
    "negative sigma": (_y("translation: 0.05", "translation: -0.05"),
                       "dataset.yaml", "transforms[0].sigma.translation"),
    "nan sigma": (_y("rotation_deg: 0.01", "rotation_deg: .nan"),
                  "dataset.yaml", "transforms[0].sigma.rotation_deg"),
    "sigma as text": (_y("rotation_deg: 0.01", "rotation_deg: small"),
                      "dataset.yaml", "transforms[0].sigma.rotation_deg"),
    "unknown sigma key": (_y("rotation_deg: 0.01", "rotation: 0.01"),
                          "dataset.yaml", "transforms[0].sigma.rotation"),
    "missing stream file": (_del("robot.csv"), "dataset.yaml", "transforms[0].stream"),
    "non-unit value quaternion": (_y("[0.707107, 0, 0, 0.707107]", "[0.5, 0, 0, 0.5]"),
                                  "dataset.yaml", "transforms[3].value.quaternion_wxyz"),
    "short translation": (_y("translation: [10, 20, 30]", "translation: [10, 20]"),
                          "dataset.yaml", "transforms[3].value.translation"),
    "non-rotation matrix": (_y("- [0, -1, 0, 1]", "- [0.1, -1, 0, 1]"),
                            "dataset.yaml", "transforms[6].value.matrix"),
    "reflection matrix": (_y("- [0, 0, 1, 3]", "- [0, 0, -1, 3]"),
                          "dataset.yaml", "transforms[6].value.matrix"),
    "matrix last row": (_y("- [0, 0, 0, 1]", "- [0, 0, 1, 1]"),
                        "dataset.yaml", "transforms[6].value.matrix[3]"),
    "matrix 3 rows": (_y("        - [0, 0, 0, 1]\n", ""), "dataset.yaml", "transforms[6].value.matrix"),
    "unknown sensor kind": (_y("kind: ultrasound", "kind: sonar"), "dataset.yaml", "sensors.us.kind"),
    "unknown sensor key": (_y("frame: image,", "frame: image, depth: 5,"),
                           "dataset.yaml", "sensors.us.depth"),
    "bad pixel spacing": (_y("pixel_spacing: [0.1, 0.2]", "pixel_spacing: [0.1, 0]"),
                          "dataset.yaml", "sensors.us.pixel_spacing[1]"),
    "missing pixel spacing": (_y(", pixel_spacing: [0.1, 0.2]", ""),
                              "dataset.yaml", "sensors.us.pixel_spacing"),
    "bad fx": (_y("fx: 800", "fx: -800"), "dataset.yaml", "sensors.cam.intrinsics.fx"),
    "bad dist length": (_y("dist: [0.1, -0.2, 0.001, 0.002]", "dist: [0.1, -0.2]"),
                        "dataset.yaml", "sensors.cam.intrinsics.dist"),
    "bad image size": (_y("image_size: [640, 480]", "image_size: [640.5, 480]"),
                       "dataset.yaml", "sensors.cam.image_size[0]"),
    "bad camera model": (_y("model: opencv5", "model: fisheye"), "dataset.yaml", "sensors.cam.model"),
    "sensor frame not in graph": (_y("frame: image", "frame: imag"), "dataset.yaml", "sensors.us.frame"),
    "target frame not in graph": (_y("frame: wires, wires", "frame: wire, wires"),
                                  "dataset.yaml", "targets.zph.frame"),
    "degenerate wire": (_y("[[0, 0, 0], [0, 0, 50]]", "[[0, 0, 0], [0, 0, 0]]"),
                        "dataset.yaml", "targets.zph.wires[0]"),
    "bad board rows": (_y("rows: 3", "rows: 1"), "dataset.yaml", "targets.board.rows"),
    "bool as number": (_y("square: 25", "square: true"), "dataset.yaml", "targets.board.square"),
    "target key of other kind": (_y("kind: point, frame: base}", "kind: point, frame: base, rows: 3}"),
                                 "dataset.yaml", "targets.cross.rows"),
    "observations not a list": (lambda y, f: y[:y.index("observations:")] + "observations: 3\n",
                                "dataset.yaml", "observations"),
    "missing observations": (lambda y, f: y[:y.index("observations:")], "dataset.yaml", "observations"),
    "unknown sensor referenced": (_y("{sensor: us, target: cross", "{sensor: usb, target: cross"),
                                  "dataset.yaml", "observations[0].sensor"),
    "unknown target referenced": (_y("{sensor: us, target: cross", "{sensor: us, target: crosss"),
                                  "dataset.yaml", "observations[0].target"),
    "bad sensor/target pairing": (_y("{sensor: us, target: cross", "{sensor: cam, target: cross"),
                                  "dataset.yaml", "observations[0]"),
    "missing sigma_px": (_y("file: us_points.csv, sigma_px: 0.5", "file: us_points.csv"),
                         "dataset.yaml", "observations[0].sigma_px"),
    "zero sigma_px": (_y("file: us_points.csv, sigma_px: 0.5", "file: us_points.csv, sigma_px: 0"),
                      "dataset.yaml", "observations[0].sigma_px"),
    "sigma_elevation on camera": (_y("sigma_px: 0.3", "sigma_px: 0.3, sigma_elevation: 1"),
                                  "dataset.yaml", "observations[2].sigma_elevation"),
    "missing observation file": (_del("corners.csv"), "dataset.yaml", "observations[2].file"),
    # CSV files
    "missing column": (_csv("robot.csv", "t,x,y,z,qx,qy,qz\n0,0,0,0,0,0,0\n"),
                       "robot.csv", "line 1, column qw"),
    "duplicated column": (_csv("robot.csv", "t,x,y,z,qw,qx,qy,qz,x\n0,0,0,0,1,0,0,0,0\n"),
                          "robot.csv", "line 1, column x"),
    "empty csv": (_csv("robot.csv", ""), "robot.csv", "line 1"),
    "header only": (_csv("robot.csv", ROBOT_HEAD), "robot.csv", "line 2"),
    "nan in csv": (_csv("robot.csv", ROBOT_HEAD + "0,0,0,0,1,0,0,0\n1,nan,0,0,1,0,0,0\n"),
                   "robot.csv", "line 3, column x"),
    "inf in csv": (_csv("robot.csv", ROBOT_HEAD + "0,0,0,0,1,0,0,0\n1,0,-inf,0,1,0,0,0\n"),
                   "robot.csv", "line 3, column y"),
    "non-number in csv": (_csv("robot.csv", ROBOT_HEAD + "0,0,0,0,1,0,0,0\n1,0,0,0,abc,0,0,0\n"),
                          "robot.csv", "line 3, column qw"),
    "empty cell": (_csv("robot.csv", ROBOT_HEAD + "0,0,0,,1,0,0,0\n"), "robot.csv", "line 2, column z"),
    "short row": (_csv("robot.csv", ROBOT_HEAD + "0,0,0,0,1,0,0,0\n\n1,0,0,0,1,0,0\n"),
                  "robot.csv", "line 4"),
    "non-unit quaternion": (_csv("robot.csv", ROBOT_HEAD + "0,0,0,0,1,0,0,0\n1,0,0,0,0.9,0,0,0\n"),
                            "robot.csv", "line 3, columns qw"),
    "duplicated timestamp": (_csv("robot.csv", ROBOT_HEAD + "0,0,0,0,1,0,0,0\n1,0,0,0,1,0,0,0\n"
                                  "2,0,0,0,1,0,0,0\n1,0,0,0,1,0,0,0\n"), "robot.csv", "line 5, column t"),
    "not utf-8": (_csv("robot.csv", ROBOT_HEAD.encode() + b"0,0,0,0,1,0,0,\xff\n"), "robot.csv", "line 2"),
    "nul byte": (_csv("robot.csv", ROBOT_HEAD + "0,0,0,0,1,0,0,0\x00\n"), "robot.csv", "line 2"),
    "wire index out of range": (_csv("us_wires.csv", "t,u,v,wire\n0,10,20,0\n0,30,20,2\n"),
                                "us_wires.csv", "line 3, column wire"),
    "wire index not integer": (_csv("us_wires.csv", "t,u,v,wire\n0,10,20,0.5\n"),
                               "us_wires.csv", "line 2, column wire"),
    "corner index out of range": (_csv("corners.csv", "t,corner,u,v\n0,12,1,1\n"),
                                  "corners.csv", "line 2, column corner"),
    "negative corner index": (_csv("corners.csv", "t,corner,u,v\n0,-1,1,1\n"),
                              "corners.csv", "line 2, column corner"),
    "same corner twice": (_csv("corners.csv", "t,corner,u,v\n0,3,1,1\n1,3,1,1\n0,3,2,2\n"),
                          "corners.csv", "line 4"),
    "missing u column": (_csv("us_points.csv", "t,uu,v\n0,1,2\n"), "us_points.csv", "line 1, column u"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_names_file_and_field(tmp_path, case):
    mutate, file, field = BAD[case]
    yml, files = dataset_files()
    yml = mutate(yml, files)
    root = write(tmp_path, yml, files)
    with pytest.raises(InputError) as info:
        load_dataset(root)
    err = info.value
    msg = str(err)
    assert err.file == file, msg
    assert err.field.startswith(field), msg
    assert msg.startswith(f"{file}: {err.field}: expected "), msg
    assert "\n" not in msg


def test_specific_messages(tmp_path):
    def error(mutate) -> str:
        yml, files = dataset_files()
        root = write(tmp_path / str(len(list(tmp_path.iterdir()))), mutate(yml, files), files)
        with pytest.raises(InputError) as info:
            load_dataset(root)
        return str(info.value)

    assert error(_y("factorcal-dataset/1", "factorcal-dataset/2")) == (
        "dataset.yaml: format: expected 'factorcal-dataset/1', got 'factorcal-dataset/2'")
    msg = error(_y("{sensor: us, target: cross", "{sensor: cam, target: cross"))
    assert "ultrasound+point" in msg and "camera+point" in msg
    msg = error(_del("robot.csv"))
    assert "robot.csv" in msg and "does not exist" in msg
    msg = error(_csv("robot.csv", ROBOT_HEAD + "0,0,0,0,1,0,0,0\n0,0,0,0,1,0,0,0\n"))
    assert msg.startswith("robot.csv: line 3, column t:") and "line 2" in msg
    assert str(QUAT_NORM_TOL) in error(_csv("robot.csv", ROBOT_HEAD + "0,0,0,0,2,0,0,0\n"))


def test_missing_directory_and_yaml(tmp_path):
    with pytest.raises(InputError, match="dataset directory"):
        load_dataset(tmp_path / "nope")
    with pytest.raises(InputError) as info:
        load_dataset(tmp_path)
    assert info.value.file.endswith("dataset.yaml")


# --------------------------------------------------------------------------------------------
# length-unit plausibility: metres in a mm dataset, millimetres in an m one
# --------------------------------------------------------------------------------------------


def unit_cell(unit: str, xs: list[float], known: float | None = None,
              position: float | None = None) -> tuple[str, dict[str, str]]:
    """A bxp-like cell whose robot stream has translations (x, 0, 0) for x in xs, in `unit`;
    optionally a known transform and a known point position of that x."""
    value = ("" if known is None else
             f"  - {{parent: base, child: stand, value: {{translation: [{known}, 0, 0], "
             "quaternion_wxyz: [1, 0, 0, 0]}}\n")
    pos = "" if position is None else f", position: [0, {position}, 0]"
    yml = f"""\
format: factorcal-dataset/1
length_unit: {unit}
transforms:
  - {{parent: base, child: flange, stream: robot.csv}}
  - {{parent: flange, child: image, unknown: true}}
{value}sensors:
  us: {{kind: ultrasound, frame: image, pixel_spacing: unknown}}
targets:
  cross: {{kind: point, frame: base{pos}}}
observations:
  - {{sensor: us, target: cross, file: us_points.csv, sigma_px: 0.5}}
"""
    robot = ROBOT_HEAD + "".join(f"{i},{x},0,0,1,0,0,0\n" for i, x in enumerate(xs))
    # pixel coordinates are never read as lengths: huge u, v do not rescue a metres dataset
    us = "t,u,v\n" + "".join(f"{i},600,900\n" for i in range(len(xs)))
    return yml, {"robot.csv": robot, "us_points.csv": us}


def unit_error(tmp_path: Path, *args, field: str = "length_unit", **kw) -> InputError:
    root = write(tmp_path / f"c{len(list(tmp_path.iterdir()))}", *unit_cell(*args, **kw))
    with pytest.raises(InputError) as info:
        load_dataset(root)
    assert info.value.field == field, str(info.value)
    assert "\n" not in str(info.value)
    return info.value


def test_metres_in_a_mm_dataset_are_refused(tmp_path):
    err = unit_error(tmp_path, "mm", [0.5, 1.23, -0.7])
    assert str(err) == ("robot.csv: length_unit: expected mm lengths (the median distance of "
                        "robot.csv (base -> flange) is 0.7, which would keep flange within 5 mm "
                        "of base: are these metres?)")
    # no stream says anything (all zero): the largest small length, in dataset.yaml, is named
    err = unit_error(tmp_path, "mm", [0, 0], known=2.5)
    assert err.file == "dataset.yaml" and "2.5" in str(err)
    err = unit_error(tmp_path, "mm", [0, 0], position=-3)
    assert err.file == "dataset.yaml" and " 3," in str(err)


def test_millimetres_in_an_m_dataset_are_refused(tmp_path):
    err = unit_error(tmp_path, "m", [0.0, 812.5, 300])
    assert err.file == "robot.csv"
    assert "the median distance of robot.csv (base -> flange) is 300" in str(err)
    assert "millimetres?" in str(err)
    # each known translation and point by itself, named by its field
    err = unit_error(tmp_path, "m", [0.5], known=1200, field="transforms[2].value.translation")
    assert err.file == "dataset.yaml" and "1200" in str(err) and "millimetres?" in str(err)
    err = unit_error(tmp_path, "m", [0.5], position=-75, field="targets.cross.position")
    assert err.file == "dataset.yaml"


def two_stream_cell(unit: str, robot_xs: list[float], tracker_xs: list[float]):
    """unit_cell with a second stream, tracker -> marker, translations (0, 0, z) for z in
    tracker_xs (a still phantom marker, say)."""
    yml, files = unit_cell(unit, robot_xs)
    yml = yml.replace("  - {parent: flange, child: image, unknown: true}\n",
                      "  - {parent: flange, child: image, unknown: true}\n"
                      "  - {parent: tracker, child: marker, stream: tracker.csv}\n"
                      "  - {parent: base, child: tracker, unknown: true}\n")
    files["tracker.csv"] = ROBOT_HEAD + "".join(f"{i},0,0,{z},1,0,0,0\n"
                                                for i, z in enumerate(tracker_xs))
    return yml, files


def test_one_stream_in_the_wrong_unit_is_named(tmp_path):
    # issue 12: robotic_us with only tracker_phantom.csv in metres passed the unit check (which
    # looked at the largest translation of all streams) and was blamed on another file later
    root = write(tmp_path / "a", *two_stream_cell("mm", [400, 600, 500], [1.49, 1.5, 1.51]))
    with pytest.raises(InputError) as info:
        load_dataset(root)
    assert str(info.value) == (
        "tracker.csv: length_unit: expected mm lengths (the median distance of tracker.csv "
        "(tracker -> marker) is 1.5, which would keep marker within 5 mm of tracker; robot.csv "
        "has 500: are these metres?)")
    # and the other way round: one stream in mm in a metres dataset
    root = write(tmp_path / "b", *two_stream_cell("m", [0.4, 0.6, 0.5], [1490, 1500, 1510]))
    with pytest.raises(InputError) as info:
        load_dataset(root)
    assert info.value.file == "tracker.csv" and info.value.field == "length_unit"
    assert "is 1500, which would put marker 1500 m from tracker; robot.csv has 0.5" in \
        str(info.value)
    # a few wild rows do not decide: the median does
    load_dataset(write(tmp_path / "c", *two_stream_cell("mm", [400, 600, 500, 1e5],
                                                        [1490, 1500, 1510, 0.001])))


def test_plausible_lengths_pass_the_unit_check(tmp_path):
    def loads(*args, **kw):
        root = write(tmp_path / f"ok{len(list(tmp_path.iterdir()))}", *unit_cell(*args, **kw))
        return load_dataset(root)

    # streams at the bounds: a median distance of 5 mm, of 50 m
    loads("mm", [0, MM_DATASET_MIN_EXTENT, 6])
    loads("m", [0, M_DATASET_MAX_EXTENT, -M_DATASET_MAX_EXTENT])
    loads("m", [0.001, 5.0])
    # known values and points may be small one by one (a hand-eye offset, an identity)
    loads("mm", [300.0, 800.0], known=2.5)
    loads("mm", [300.0, 800.0], position=0.5)
    loads("mm", [0, 0], known=400)
    # all-zero translations say nothing about the unit
    loads("mm", [0, 0, 0])


def rewrite_columns(path: Path, fn) -> None:
    """Rewrite a stream CSV in place: fn(header, row) -> row."""
    rows = list(csv.reader(path.open()))
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerows([rows[0]] + [fn(rows[0], r) for r in rows[1:]])


def test_robotic_us_with_one_stream_in_metres_names_that_stream(tmp_path):
    """issue 12: only tracker_phantom.csv of a robotic_us dataset in metres calibrated to
    T_probe_marker_image at z = 1,600 mm with exit 0; now the loader names the file."""
    ds = simulate("robotic_us", tmp_path / "d", seed=4, n=30, n_robot=10)

    def metres(h, r):
        return [f"{float(v) / 1000:.12g}" if h[k] in "xyz" else v for k, v in enumerate(r)]

    rewrite_columns(ds / "tracker_phantom.csv", metres)
    with pytest.raises(InputError) as info:
        load_dataset(ds)
    assert (info.value.file, info.value.field) == ("tracker_phantom.csv", "length_unit")
    assert "phantom_marker within 5 mm of tracker; tracker_probe.csv has 17" in str(info.value)


def swap_quaternions(shift: int):
    """A row rewriter: the four quaternion values moved `shift` places (+1: x,y,z,w written
    under the qw,qx,qy,qz header; -1: z,w,x,y, which is w,x,y,z under qx,qy,qz,qw)."""
    def fn(h, r):
        k = [h.index(c) for c in ("qw", "qx", "qy", "qz")]
        q = [r[i] for i in k]
        out = list(r)
        for i, v in zip(k, q[shift:] + q[:shift]):
            out[i] = v
        return out
    return fn


@pytest.mark.parametrize("rig, kw", [("tracker_robot", {"n": 15}),
                                     ("robotic_us", {"n": 30, "n_robot": 15})])
def test_swapped_quaternion_columns_name_their_file(tmp_path, rig, kw):
    """issue 12: a quaternion header that does not match the data was blamed on another file
    by a degeneracy message. Each stream of the robot-tracker loop, its columns moved either
    way, is named with the header that fixes it; the untouched dataset loads."""
    src = simulate(rig, tmp_path / "src", seed=5, **kw)
    load_dataset(src)
    loop = ["robot.csv", "tracker_marker.csv" if rig == "tracker_robot" else "tracker_probe.csv"]
    for file in loop:
        for shift, fixed in ((1, "t,x,y,z,qx,qy,qz,qw"), (-1, "t,x,y,z,qz,qw,qx,qy")):
            d = tmp_path / f"{file}{shift}"
            shutil.copytree(src, d)
            rewrite_columns(d / file, swap_quaternions(shift))
            with pytest.raises(InputError) as info:
                load_dataset(d)
            err = info.value
            assert (err.file, err.field) == (file, "line 1, columns qw,qx,qy,qz"), str(err)
            other = loop[1 - loop.index(file)]
            assert f"close the loop with {other}, but the columns look swapped" in str(err)
            assert str(err).endswith(f"fix the header to {fixed}"), str(err)
            rewrite_columns(d / file, swap_quaternions(-shift))  # the fix loads again
            load_dataset(d)


# --------------------------------------------------------------------------------------------
# noise to estimate (DESIGN.md section 6, issue 11) and a known edge's stated error
# --------------------------------------------------------------------------------------------

DEG = math.pi / 180


def est(start: float, low: float | None = None, high: float | None = None) -> Estimate:
    """An Estimate, SI; the range defaults to [start / 100, start * 100]."""
    return Estimate(start, start / 100 if low is None else low, start * 100 if high is None else high)


def same(a: Estimate | None, b: Estimate) -> bool:
    return a is not None and astuple(a) == pytest.approx(astuple(b), rel=1e-12)


def load_with(tmp_path: Path, unit: str, *edits: tuple[str, str]):
    """The small cell of dataset_files in `unit`, plus a sphere target seen by the ultrasound
    sensor, with the text replacements `edits` (old, new) applied to dataset.yaml; in new, @L
    is the factor from mm to the unit (a length of 0.1 mm is @Le-1)."""
    f = 1.0 if unit == "mm" else 1e-3
    yml, files = dataset_files(unit)
    yml = yml.replace("  pin: {kind: point", f"  ball: {{kind: sphere, frame: base, radius: {15 * f:g}}}\n"
                      "  pin: {kind: point")
    yml += "  - {sensor: us, target: ball, file: us_sphere.csv, sigma_px: 0.5}\n"
    files["us_sphere.csv"] = "t,u,v,r\n0,100,200,40\n1,110,210,42\n"
    for old, new in edits:
        assert old in yml, old
        yml = yml.replace(old, new.replace("@L", f"{f:g}"), 1)
    root = tmp_path / f"{unit}{len(list(tmp_path.iterdir())) if tmp_path.exists() else 0}"
    return load_dataset(write(root, yml, files))


ROBOT_SIGMA = "sigma: {translation: %s, rotation_deg: 0.01}"
KNOWN = "quaternion_wxyz: [0.707107, 0, 0, 0.707107]}}"  # the end of phantom -> wires


@pytest.mark.parametrize("unit", ["mm", "m"])
def test_every_estimate_form_parses_to_its_si_values(tmp_path, unit):
    f = 1.0 if unit == "mm" else 1e-3
    robot_sigma = ROBOT_SIGMA % f"{0.05 * f:.12g}"
    # sigma: estimate covers both parts of a stream: 0.1 mm and 0.1 deg, whatever the unit
    ds = load_with(tmp_path, unit, (robot_sigma, "sigma: estimate"))
    robot = ds.edges[0].stream
    assert robot.estimate_translation == est(1e-4)
    assert same(robot.estimate_rotation, est(0.1 * DEG))
    assert robot.sigma_translation == 1e-4 and robot.sigma_rotation == pytest.approx(0.1 * DEG)
    # one part: the other stays stated
    ds = load_with(tmp_path, unit, (robot_sigma, "sigma: {translation: estimate, rotation_deg: 0.05}"))
    robot = ds.edges[0].stream
    assert robot.estimate_translation == est(1e-4) and robot.estimate_rotation is None
    assert robot.sigma_rotation == pytest.approx(0.05 * DEG)
    # a start and a range, in the file's unit (length_unit, degrees)
    ds = load_with(tmp_path, unit, (robot_sigma, "sigma: {translation: {estimate: @Le-1, "
                                    "range: [@Le-2, @L]}, rotation_deg: {estimate: 0.3}}"))
    robot = ds.edges[0].stream
    assert same(robot.estimate_translation, est(1e-4, 1e-5, 1e-3))
    assert same(robot.estimate_rotation, est(0.3 * DEG))
    assert robot.sigma_translation == pytest.approx(1e-4)
    assert robot.sigma_rotation == pytest.approx(0.3 * DEG)
    # observations: pixels as written; a point pair's sigma in the length unit (0.5 mm bare)
    ds = load_with(
        tmp_path, unit,
        ("file: us_points.csv, sigma_px: 0.5", "file: us_points.csv, sigma_px: estimate"),
        ("sigma_px: 0.5, sigma_elevation", "sigma_px: {estimate: 0.8, range: [0.1, 2]}, "
                                           "sigma_elevation"),
        ("sigma_px: 0.3", "sigma_px: {estimate: 0.3}"),
        (f"sigma: {0.2 * f:.12g}}}", "sigma: estimate}"),
        ("file: us_sphere.csv, sigma_px: 0.5", "file: us_sphere.csv, sigma_px: estimate, "
                                               "sigma_radius_px: {estimate: 2, range: [0.5, 4]}"))
    pts, wires, corners, pair, sphere = ds.observations
    assert (pts.sigma_px, pts.estimate_sigma_px) == (0.5, est(0.5))
    assert (wires.sigma_px, wires.estimate_sigma_px) == (0.8, Estimate(0.8, 0.1, 2.0))
    assert same(corners.estimate_sigma_px, est(0.3)) and corners.sigma_px == 0.3
    assert same(pair.estimate_sigma, est(5e-4)) and pair.sigma == 5e-4
    assert pair.estimate_sigma_px is None and pts.estimate_sigma is None
    assert sphere.estimate_sigma_radius_px == Estimate(2.0, 0.5, 4.0) and sphere.sigma_radius_px == 2
    assert sphere.estimate_sigma_px == est(0.5)
    ds = load_with(tmp_path, unit, (f"sigma: {0.2 * f:.12g}}}", "sigma: {estimate: @Le-1}}"),
                   ("file: us_sphere.csv, sigma_px: 0.5", "file: us_sphere.csv, sigma_px: estimate"))
    assert same(ds.observations[3].estimate_sigma, est(1e-4))
    # sigma_radius_px not given: it follows sigma_px (the same estimated component)
    sphere = ds.observations[4]
    assert sphere.sigma_radius_px == 0.5 and sphere.estimate_sigma_radius_px is None


def test_stated_noise_has_no_estimate(tmp_path):
    ds = load_with(tmp_path, "mm")
    robot = ds.edges[0].stream
    assert robot.estimate_translation is None and robot.estimate_rotation is None
    for o in ds.observations:
        assert (o.estimate_sigma_px, o.estimate_sigma, o.estimate_sigma_radius_px) == (None,) * 3
    assert all(e.sigma_translation is None and e.sigma_rotation is None for e in ds.edges)


@pytest.mark.parametrize("unit", ["mm", "m"])
def test_a_known_edge_carries_its_stated_error(tmp_path, unit):
    ds = load_with(tmp_path, unit, (KNOWN, KNOWN[:-1] + ", sigma: {translation: @Le-1, "
                                    "rotation_deg: 0.2}}"))
    wires, tip = ds.edges[3], ds.edges[6]
    assert (wires.kind, tip.kind) == ("known", "known")
    assert wires.sigma_translation == pytest.approx(1e-4)
    assert wires.sigma_rotation == pytest.approx(0.2 * DEG)
    assert tip.sigma_translation is None and tip.sigma_rotation is None
    # one part given: the other is exact
    ds = load_with(tmp_path, unit, (KNOWN, KNOWN[:-1] + ", sigma: {translation: @Le-1}}"))
    assert (ds.edges[3].sigma_translation, ds.edges[3].sigma_rotation) == (pytest.approx(1e-4), 0.0)


def test_implausible_sigmas_are_refused_at_their_field(tmp_path):
    """A stated (or starting) noise beyond what any pose sensor has is refused where it is
    written, not later as an unobservable unknown (issue 12); the bounds themselves pass."""
    def refused(edit, field):
        with pytest.raises(InputError) as info:
            load_with(tmp_path, "mm", edit)
        assert info.value.field == field, str(info.value)
        return str(info.value)

    robot = ROBOT_SIGMA % "0.05"
    t_max, r_max = SIGMA_TRANSLATION_MAX_M * 1e3, SIGMA_ROTATION_MAX_DEG
    msg = refused((robot, ROBOT_SIGMA % (t_max * 1.01)), "transforms[0].sigma.translation")
    assert "at most 20 mm" in msg and "got 20.2 mm" in msg
    refused((robot, f"sigma: {{translation: 0.05, rotation_deg: {r_max * 1.01}}}"),
            "transforms[0].sigma.rotation_deg")
    refused((robot, f"sigma: {{translation: {{estimate: {t_max * 2}}}}}"),
            "transforms[0].sigma.translation")
    refused((KNOWN, KNOWN[:-1] + ", sigma: {translation: 50}}"), "transforms[3].sigma.translation")
    load_with(tmp_path, "mm", (robot, f"sigma: {{translation: {t_max}, rotation_deg: {r_max}}}"))
    # a metres dataset: the same bound in its unit
    load_with(tmp_path, "m", (ROBOT_SIGMA % "5e-05", "sigma: {translation: 0.02}"))
    with pytest.raises(InputError, match="at most 0.02 m"):
        load_with(tmp_path, "m", (ROBOT_SIGMA % "5e-05", "sigma: {translation: 0.05}"))


def test_a_file_that_is_not_dataset_yaml_is_refused(tmp_path, capsys):
    """issue 12: ``calibrate some_dir/robot.csv`` calibrated some_dir without a word."""
    from factorcal import cli

    root = write(tmp_path / "ds", *dataset_files())
    assert dataset_dir(root / "dataset.yaml") == root == dataset_dir(root)
    with pytest.raises(InputError) as info:
        load_dataset(root / "robot.csv")
    assert str(info.value) == (
        f"{root / 'robot.csv'}: path: expected a dataset directory holding dataset.yaml (or that "
        f"dataset.yaml itself), but this is a file of the dataset in {root}: give that folder (or "
        "its dataset.yaml)")
    assert cli.main(["calibrate", str(root / "robot.csv"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "robot.csv: path: expected a dataset directory" in err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------
# garbage never escapes as anything but InputError
# --------------------------------------------------------------------------------------------

CSV_ALPHABET = "0123456789.,-+eE \n\r\t\"'tuvxyzqwirecon_ab\x00"
_garbage = st.one_of(
    st.binary(max_size=300),
    st.text(alphabet=CSV_ALPHABET, max_size=300),
    st.lists(st.text(alphabet="0123456789.-e,n", max_size=30), max_size=8).map(
        lambda rows: "t,u,v,wire,x,y,z,qw,qx,qy,qz\n" + "\n".join(rows)),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(["robot.csv", "us_wires.csv", "corners.csv", "touches.csv"]),
       content=_garbage)
def test_garbage_csv_raises_only_input_error(tmp_path, name, content):
    yml, files = dataset_files()
    files[name] = content
    root = write(tmp_path, yml, files)
    try:
        load_dataset(root)
    except InputError as e:
        assert str(e).startswith(f"{name}: ") and "\n" not in str(e)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(content=st.one_of(st.binary(max_size=200),
                         st.text(alphabet="abfmt:-[]{},.0123456789 \n\"'!&*?|>#%@`", max_size=200)))
def test_garbage_yaml_raises_only_input_error(tmp_path, content):
    yml, files = dataset_files()
    root = write(tmp_path, yml, files)
    (root / "dataset.yaml").write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(InputError):
        load_dataset(root)
