"""One command from raw recording to result: ``factorcal calibrate`` on a dataset whose
observations still have to be detected from its images (factorcal.pipeline). The detected CSVs
are the ones the two-step route (``factorcal detect``, then calibrate) writes, they land in the
output folder, and the input dataset is left byte for byte as it was."""

from __future__ import annotations

import io
import os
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
from factorcal.dataset import load_dataset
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
    # loaded=True: the working copy's check load, its paths moved with the copy (a new copy,
    # the old one replaced whole, so its listing is the new one's)
    loaded = pipeline.with_observations(ds, tmp_path / "out", quiet=True, loaded=True)
    fresh = load_dataset(work)
    assert (loaded.path, loaded.images) == (fresh.path, fresh.images) and loaded.path == work
    assert loaded.images.resolve() == (ds / "frames").resolve()
    assert [o.t.tolist() for o in loaded.observations] == [o.t.tolist() for o in
                                                             fresh.observations]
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


# --------------------------------------------------------------------------------------------
# N-wire frames labelled by the phantom's geometry (issue 12)
# --------------------------------------------------------------------------------------------

#: The rendered Z-phantom twin from its frames: pose and spacing within this many sigma of the
#: truth (measured 1.3 / 1.3 on seed 1, 40 frames; PLUS's convention gave a spacing of
#: 0.95 mm/px against 0.095 and the pose thousands of sigma off).
ZPH_SIGMA = 3.0


def _rendered_zphantom(root: Path, seed: int = 1, n: int = 40) -> Path:
    """zphantom_tracked rendered to B-mode frames (its rows and columns cropped to the wires'),
    the wire CSV removed: only the images remain to detect from."""
    from factorcal.datasets.bmode import render_observations

    d = simulate("zphantom_tracked", root / "zph", seed=seed, n=n)
    render_observations(d, quiet=True, shape=(440, 480))
    (d / "us_wires.csv").unlink()
    return d


def _z(result_doc: dict, truth: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    import gtsam

    e = result_doc["transforms"][name]
    delta = gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(e["matrix"], float)).between(
        gtsam.Pose3(np.asarray(truth["transforms"][name]["matrix"], float))))
    z = delta / np.sqrt(np.diag(np.asarray(e["covariance"])))
    sp = result_doc["pixel_spacing"]["us"]
    z_sp = (np.asarray(truth["pixel_spacing"]["us"]) - sp["value"]) / np.asarray(sp["std"])
    return z, z_sp


def test_rendered_zphantom_frames_are_labelled_by_the_phantom(tmp_path):
    """Seed 002's Z phantom from raw B-mode frames, as a new user runs it: `calibrate` labels
    the wires from the phantom's geometry (its N patterns are symmetric under a half turn, so
    the tracked motion settles the mirror) and recovers the pixel spacing and the pose. Every
    detected echo is labelled with the wire the simulation drew it for."""
    d = _rendered_zphantom(tmp_path)
    truth_rows = {}
    simulate("zphantom_tracked", tmp_path / "ref", seed=1, n=40)
    for line in (tmp_path / "ref" / "us_wires.csv").read_text().splitlines()[1:]:
        t, u, v, j = line.split(",")
        truth_rows[(t, int(j))] = (float(u), float(v))
    out = tmp_path / "res"
    assert main(["calibrate", str(d), "--out", str(out), "--quiet"]) == 0
    for line in (out / "dataset" / "us_wires.csv").read_text().splitlines()[1:]:
        t, u, v, j = line.split(",")
        du = np.subtract((float(u), float(v)), truth_rows[(t, int(j))])
        assert np.hypot(*du) < 3.0, (t, j, du)  # its own wire's pixel, not a neighbour's
    res = yaml.safe_load((out / "result.yaml").read_text())
    truth = yaml.safe_load((d / "truth.yaml").read_text())
    z, z_sp = _z(res, truth, "T_probe_marker_image")
    assert np.all(np.abs(z) < ZPH_SIGMA) and np.all(np.abs(z_sp) < ZPH_SIGMA), (z, z_sp)


def test_a_mirrored_wire_order_is_refused(tmp_path, capsys):
    """Stating PLUS's wire order for the Z phantom (the mirror of its true labelling): each
    image fits it as well as the truth, the tracked motion does not; `calibrate` refuses it in
    one line naming the setting and writes nothing. The true order stated is accepted."""
    d = _rendered_zphantom(tmp_path, n=24)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    doc["targets"]["zph"]["detect"]["wire_order"] = "right_to_left"
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    capsys.readouterr()
    assert main(["calibrate", str(d), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "targets.zph.detect.wire_order" in err[0], err
    assert "tracked motion" in err[0]
    assert not (tmp_path / "out").exists()
    doc["targets"]["zph"]["detect"]["wire_order"] = "left_to_right"
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    work = pipeline.with_observations(d, tmp_path / "out2", quiet=True)
    assert (work / "us_wires.csv").is_file()


@pytest.mark.parametrize("detect,field,expected", [
    ({"blur_sigma": -1}, "targets.zph.detect.blur_sigma", "a number >= 0"),
    ({"wire_order": "leftwards"}, "targets.zph.detect.wire_order", "left_to_right"),
    ({"outer_px": [800, 120]}, "targets.zph.detect.outer_px", "low <= high"),
    ({"roi": [0, 0, 0, 10]}, "targets.zph.detect.roi", "[u0, v0, width, height]"),
    ({"threshold_fraction": 1.5}, "targets.zph.detect.threshold_fraction", "[0, 1]"),
    ({"max_candidates": 100}, "targets.zph.detect.max_candidates", "from 3 to 40"),
    ({"colour": "red"}, "targets.zph.detect.colour", "wires detector's settings"),
    ("fast", "targets.zph.detect", "a mapping"),
])
def test_bad_detector_settings_are_refused_by_the_loader(tmp_path, detect, field, expected):
    d = simulate("zphantom_tracked", tmp_path / "zph", seed=0, n=8)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    doc["targets"]["zph"]["detect"] = detect
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(InputError) as err:
        load_dataset(d)
    assert err.value.field == field and expected in err.value.expected, str(err.value)


def test_detector_settings_are_optional_and_load(tmp_path):
    """A dataset without detect: keys loads as before; one with good settings (nulls where a
    setting allows them) loads to the same dataset; a detect: key on a checkerboard is refused."""
    d = simulate("zphantom_tracked", tmp_path / "zph", seed=0, n=8)
    before = load_dataset(d)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    doc["targets"]["zph"]["detect"] = {"blur_sigma": 1.0, "tail_px": None, "roi": [0, 0, 640, 480],
                                       "outer_px": [100, 700], "wire_order": "geometry"}
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    after = load_dataset(d)
    assert after.targets["zph"].wires.tolist() == before.targets["zph"].wires.tolist()
    assert pipeline.target_settings("dataset.yaml", "targets.zph", doc["targets"]["zph"])[
        "outer_px"] == (100, 700)
    cam = simulate("camera_intrinsics", tmp_path / "cam", seed=0)
    doc = yaml.safe_load((cam / "dataset.yaml").read_text())
    name = next(iter(doc["targets"]))
    doc["targets"][name]["detect"] = {"blur_sigma": 1.0}
    (cam / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(InputError) as err:
        load_dataset(cam)
    assert err.value.field == f"targets.{name}.detect"


class _FakeTerminal(io.StringIO):
    """stderr as a terminal that reports no size (a pseudo-terminal opened without one)."""

    def isatty(self):
        return True

    def fileno(self):
        raise OSError("no file descriptor")


def test_detection_on_demand_shows_a_bar_on_a_terminal_only(tmp_path, monkeypatch):
    """calibrate's detection on demand draws a progress bar on stderr when it is a terminal
    (one that reports no size too: tqdm drew nothing there), none with --quiet, none into a
    pipe or a log."""
    from factorcal.datasets.bmode import render_observations

    d = simulate("crosswire_tracked", tmp_path / "cw", seed=1, n=4)
    render_observations(d, quiet=True, shape=(440, 560))
    (d / "us_points.csv").unlink()
    for stream, quiet, shown in ((_FakeTerminal(), False, True), (_FakeTerminal(), True, False),
                                 (io.StringIO(), False, False)):
        monkeypatch.setattr(sys, "stderr", stream)
        pipeline.with_observations(d, tmp_path / f"out{len(str(shown)) + quiet}", quiet=quiet)
        text = stream.getvalue()
        assert ("detect crosswire" in text and "/4 [" in text) == shown, repr(text)
        if not shown:
            assert text == ""


def test_frame_workers_follow_factorcal_threads(monkeypatch):
    """FACTORCAL_THREADS sets the detection's workers as it sets a solve's (README)."""
    from factorcal import parallel

    for value, n in (("1", 1), ("3", 3)):
        monkeypatch.setenv("FACTORCAL_THREADS", value)
        assert pipeline.frame_workers() == parallel.workers() == n


@pytest.mark.parametrize("processes_from", [0, 10**9])
def test_frames_are_mapped_in_order_and_the_first_error_is_raised(monkeypatch, processes_from):
    """map_frames on worker processes (Linux, enough frames) and on threads gives what a loop
    gives, raises the error of the first failing item (as the loop would, not the one a
    worker hit first) and restores OpenCV's threads."""
    import time

    monkeypatch.setattr(pipeline, "frame_workers", lambda: 3)
    monkeypatch.setattr(pipeline, "MIN_FRAMES_FOR_PROCESSES", processes_from)
    threads = cv2.getNumThreads()

    def slow_square(k):
        time.sleep(0.002 * (k % 5))  # out-of-order finishing
        return k * k

    assert pipeline.map_frames(slow_square, range(40), "t", "item", False) == \
        [k * k for k in range(40)]

    def fails(k):
        if k in (7, 30):
            time.sleep(0.05 if k == 7 else 0.0)  # 30 fails first in time
            raise InputError(f"{k}.png", "image", "an image")
        return k

    with pytest.raises(InputError, match="^7.png"):
        pipeline.map_frames(fails, range(40), "t", "item", False)
    assert cv2.getNumThreads() == threads


def test_frames_detected_on_threads_equal_those_detected_on_one(tmp_path, monkeypatch):
    """The Z phantom's rendered frames detected on demand by 1 and 3 workers: the same
    observation CSV, byte for byte."""
    d = _rendered_zphantom(tmp_path)
    csv_of = {}
    monkeypatch.setattr(pipeline, "MIN_FRAMES_FOR_PROCESSES", 0)  # processes, however few
    for n in (1, 3):
        monkeypatch.setattr(pipeline, "frame_workers", lambda n=n: n)
        work = pipeline.with_observations(d, tmp_path / f"out{n}", quiet=True)
        csv_of[n] = (work / "us_wires.csv").read_bytes()
    assert csv_of[1] == csv_of[3] and csv_of[1].count(b"\n") > 100


def test_meanwhile_runs_once_here_while_the_frames_are_detected(tmp_path, monkeypatch):
    """with_observations' ``meanwhile`` (calibrate's imports of the later steps) runs once, in
    this process, whether the frames go to worker processes or to threads; an error in it does
    not stop the detection (the step that needs the import raises it); nothing to detect, or
    a map_frames after the call, does not run it."""
    from factorcal.datasets.bmode import render_observations

    d = simulate("crosswire_tracked", tmp_path / "cw", seed=1, n=4)
    render_observations(d, quiet=True, shape=(440, 560))
    (d / "us_points.csv").unlink()
    monkeypatch.setattr(pipeline, "frame_workers", lambda: 2)
    ran = []
    for processes_from in (0, 10**9):  # worker processes, threads
        monkeypatch.setattr(pipeline, "MIN_FRAMES_FOR_PROCESSES", processes_from)
        pipeline.with_observations(d, tmp_path / f"out{processes_from}", quiet=True,
                                   meanwhile=lambda: ran.append(os.getpid()))
    assert ran == [os.getpid()] * 2
    assert pipeline.map_frames(lambda k: k, range(3), "t", "item", False) == [0, 1, 2]
    assert len(ran) == 2

    def fails():
        raise ImportError("not installed")

    work = pipeline.with_observations(d, tmp_path / "out_fails", quiet=True, meanwhile=fails)
    assert (work / "us_points.csv").read_bytes() == \
        (tmp_path / "out0" / "dataset" / "us_points.csv").read_bytes()
    assert pipeline.with_observations(work, tmp_path / "out_none", quiet=True,
                                      meanwhile=lambda: ran.append("again")) == work
    assert len(ran) == 2
