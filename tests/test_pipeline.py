"""One command from raw recording to result: ``factorcal calibrate`` on a dataset whose
observations still have to be detected from its images (factorcal.pipeline). The detected CSVs
are the ones the two-step route (``factorcal detect``, then calibrate) writes, they land in the
output folder, and the input dataset is left byte for byte as it was."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from factorcal import pipeline
from factorcal.cli import main
from factorcal.datasets.rigs import simulate
from factorcal.detect_board import chessboard_dataset
from factorcal.errors import InputError
from factorcal.solve import calibrate

from plus_data import CFG, PLUS_IMAGE_TO_PROBE, SEQ, needs_data

IMAGES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "opencv_left_chessboard"
needs_images = pytest.mark.skipif(not (IMAGES / "left_intrinsics.yml").is_file(),
                                  reason="OpenCV sample images not found under shared/data")
ROWS, COLS, SQUARE_MM = 6, 9, 25.0
#: PLUS's regression-test tolerance for Image->Probe on its own recordings (data README).
PLUS_TOLERANCE_MM = 1.0
#: The same corners give the same solve: estimates agree to this share of their sigma.
SAME_SOLVE_SIGMA = 1e-6


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _csv_rows(path: Path) -> list[str]:
    return path.read_text().splitlines()


@needs_data
def test_plus_recording_with_a_pending_observation(tmp_path):
    """import-plus (no detection), then the dataset names the observation it wants (its own file
    name and sigma) without the file: calibrate runs the N-wire detector, writes the CSV into
    OUT/dataset, leaves the recording alone and lands within PLUS's tolerance of PLUS's own
    calibration. The CSV is the one `factorcal detect` writes."""
    rec = tmp_path / "rec"
    assert main(["import-plus", str(CFG["2.0"]), str(SEQ["2.0"]), str(rec), "--quiet"]) == 0
    doc = yaml.safe_load((rec / "dataset.yaml").read_text())
    doc["observations"] = [{"sensor": "us", "target": "wires", "file": "seg/wires.csv",
                            "sigma_px": 1.0}]
    (rec / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    before = _snapshot(rec)

    out = tmp_path / "out"
    assert main(["calibrate", str(rec), "--out", str(out), "--quiet"]) == 0
    assert _snapshot(rec) == before  # nothing written into the input
    detected = out / "dataset" / "seg" / "wires.csv"
    assert detected.is_file()
    # the images were referred to, not copied
    assert not list((out / "dataset").glob("*.mha"))
    work = yaml.safe_load((out / "dataset" / "dataset.yaml").read_text())
    assert (out / "dataset" / work["images"]).resolve() == (rec / doc["images"]).resolve()
    assert work["observations"] == doc["observations"]

    # the two-step route on a copy: same rows
    two = tmp_path / "two"
    shutil.copytree(rec, two)
    proc = subprocess.run([sys.executable, "-m", "factorcal", "detect", str(two), "--quiet"],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout == "", proc.stderr
    assert _csv_rows(detected) == _csv_rows(two / "us_wires.csv")
    assert len(_csv_rows(detected)) - 1 > 9 * 150  # most of the 190 frames, 9 wires each

    result = yaml.safe_load((out / "result.yaml").read_text())
    T = np.asarray(result["transforms"]["T_probe_image"]["matrix"])
    s_u, s_v = result["pixel_spacing"]["us"]["value"]
    ours = T @ np.diag([s_u, s_v, 1.0, 1.0])
    plus = np.vstack([PLUS_IMAGE_TO_PROBE["2.0"], [0, 0, 0, 1]])
    centre = np.array([410.0, 308.0, 0.0, 1.0])  # PLUS's own test compares there
    assert np.linalg.norm((ours - plus) @ centre) < PLUS_TOLERANCE_MM


def _png_folder(dst: Path) -> list[str]:
    """OpenCV's left*.jpg as PNGs named by timestamp: view k at t = k s (as detect_board
    numbers them)."""
    dst.mkdir(parents=True)
    names = []
    for k, f in enumerate(sorted(IMAGES.glob("left*.jpg"))):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(dst / f"{k}.png"), img)
        names.append(f"{k}.png")
    return names


@needs_images
def test_chessboard_folder_to_result_in_one_command(tmp_path):
    """A camera dataset with `images:` (PNGs by timestamp) and a pending corners.csv: one
    calibrate gives the intrinsics that detect_board's dataset gives on the same images."""
    ds = tmp_path / "cam"
    _png_folder(ds / "images")
    (ds / "dataset.yaml").write_text(f"""\
format: factorcal-dataset/1
length_unit: mm
images: images
transforms:
  - {{parent: camera, child: board, unknown: per_sample}}
sensors:
  cam: {{kind: camera, frame: camera, model: opencv5, intrinsics: unknown, image_size: [640, 480]}}
targets:
  board: {{kind: checkerboard, frame: board, rows: {ROWS}, cols: {COLS}, square: {SQUARE_MM}}}
observations:
  - {{sensor: cam, target: board, file: corners.csv, sigma_px: 0.4}}
""")
    before = _snapshot(ds)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "factorcal", "calibrate", str(ds), "--out",
                           str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "detected cam/board: 13 of 13 images" in proc.stdout
    assert _snapshot(ds) == before
    assert not (out / "dataset" / "images").exists()  # referred to, not copied

    ref = chessboard_dataset(IMAGES, ROWS, COLS, SQUARE_MM, tmp_path / "ref")["dataset"]
    rows_one = [r.split(",") for r in _csv_rows(out / "dataset" / "corners.csv")[1:]]
    rows_two = [r.split(",") for r in _csv_rows(ref / "corners.csv")[1:]]
    assert len(rows_one) == len(rows_two) == 13 * ROWS * COLS
    for a, b in zip(rows_one, rows_two):  # same view, corner and pixel
        assert float(a[0]) == float(b[0]) and a[1:] == b[1:]

    sol = calibrate(ref)
    x_ref = sol.values["intrinsics/cam"]
    std = np.sqrt(np.diag(sol.covariance["intrinsics/cam"]))
    result = yaml.safe_load((out / "result.yaml").read_text())["intrinsics"]["cam"]
    x_one = np.array([result[k] for k in ("fx", "fy", "cx", "cy")] + result["dist"])
    assert np.all(np.abs(x_one - x_ref) < SAME_SOLVE_SIGMA * std + 1e-9)


def _bxp_with_images(root: Path) -> tuple[Path, Path]:
    """A simulated BXp dataset whose us_points.csv is held back (as if still to be detected),
    with an images folder of one blank PNG per robot time."""
    ds = simulate("bxp", root / "bxp", seed=3)
    held = root / "held_points.csv"
    shutil.move(ds / "us_points.csv", held)
    (ds / "frames").mkdir()
    for line in (ds / "robot.csv").read_text().splitlines()[1:]:
        t = line.split(",")[0]
        cv2.imwrite(str(ds / "frames" / f"{t}.png"), np.zeros((8, 8), np.uint8))
    doc = yaml.safe_load((ds / "dataset.yaml").read_text())
    doc["images"] = "frames"
    (ds / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return ds, held


def test_a_detector_plugs_into_the_dispatch(tmp_path, monkeypatch):
    """DETECTORS is the one dispatch point: a `point` detector (as factorcal.detect_us adds)
    gets the job (the observation, its target, the images, where to write) and its CSV is the
    one solved."""
    ds, held = _bxp_with_images(tmp_path)
    seen = []

    def fake_point_detector(job: pipeline.DetectionJob) -> dict:
        seen.append((job.entry["file"], job.target["kind"], job.images.name,
                     len(pipeline.png_frames(job.images))))
        shutil.copyfile(held, job.out_file)
        n = len(held.read_text().splitlines()) - 1
        return {"frames": n, "found": n, "rows": n}

    monkeypatch.setitem(pipeline.DETECTORS, "point", fake_point_detector)
    before = _snapshot(ds)
    work = pipeline.with_observations(ds, tmp_path / "out", quiet=True)
    assert _snapshot(ds) == before
    assert seen == [("us_points.csv", "point", "frames", 50)]
    assert work == tmp_path / "out" / "dataset"
    # the solve on the working copy is the solve on the complete dataset
    full = tmp_path / "full"
    shutil.copytree(ds, full)
    shutil.copyfile(held, full / "us_points.csv")
    a, b = calibrate(work), calibrate(full)
    for name, x in a.values.items():
        parts = x if isinstance(x, tuple) else (x,)  # a pose is (R, t)
        for p, q in zip(parts, b.values[name] if isinstance(x, tuple) else (b.values[name],)):
            assert np.allclose(p, q, rtol=0, atol=1e-12), name


def test_a_target_nobody_detects_is_refused_in_one_line(tmp_path, monkeypatch):
    ds, _ = _bxp_with_images(tmp_path)
    monkeypatch.delitem(pipeline.DETECTORS, "point", raising=False)
    with pytest.raises(InputError) as err:
        pipeline.with_observations(ds, tmp_path / "out", quiet=True)
    msg = str(err.value)
    assert msg.startswith("dataset.yaml: observations[0].file:")
    assert "us_points.csv" in msg and "point" in msg and "wires, checkerboard" in msg
    assert not (tmp_path / "out" / "dataset").exists()
    proc = subprocess.run([sys.executable, "-m", "factorcal", "calibrate", str(ds), "--out",
                           str(tmp_path / "out")], capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


def test_a_complete_dataset_is_solved_in_place(tmp_path):
    """Nothing to detect (every file there, or no images): no working copy is made."""
    ds = simulate("bxp", tmp_path / "bxp", seed=0)
    assert pipeline.with_observations(ds, tmp_path / "out") == ds
    assert not (tmp_path / "out").exists()
    assert not pipeline.needs_detection(ds)


def test_a_missing_file_without_images_is_the_loaders_error(tmp_path):
    ds = simulate("bxp", tmp_path / "bxp", seed=0)
    (ds / "us_points.csv").unlink()
    assert not pipeline.needs_detection(ds)
    proc = subprocess.run([sys.executable, "-m", "factorcal", "calibrate", str(ds), "--out",
                           str(tmp_path / "out")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "observations[0].file" in proc.stderr and "does not exist" in proc.stderr


def test_rendered_crosswire_frames_to_result_in_one_command(tmp_path):
    """Seed 002's cross-wire twin from raw B-mode frames: the dataset carries only images
    and a pending us_points.csv; `factorcal calibrate` segments them (detect_us) and lands
    within 4 sigma of the truth."""
    import gtsam

    from factorcal.datasets.bmode import render_observations

    d = simulate("crosswire_tracked", tmp_path / "cw", seed=1, n=40)
    render_observations(d, quiet=True)
    (d / "us_points.csv").unlink()  # only the images remain
    assert main(["calibrate", str(d), "--out", str(tmp_path / "res"), "--quiet"]) == 0
    res = yaml.safe_load((tmp_path / "res" / "result.yaml").read_text())
    truth = yaml.safe_load((d / "truth.yaml").read_text())
    e = res["transforms"]["T_probe_marker_image"]
    delta = gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(e["matrix"], float)).between(
        gtsam.Pose3(np.asarray(truth["transforms"]["T_probe_marker_image"]["matrix"], float))))
    z = delta / np.sqrt(np.diag(np.asarray(e["covariance"])))
    assert np.all(np.abs(z) < 4.0), z
    assert (tmp_path / "res" / "dataset" / "us_points.csv").is_file()
    assert not (d / "us_points.csv").exists()  # nothing written into the input
