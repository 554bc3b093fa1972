"""Detection on demand: from a raw recording to a dataset the solver can read, in one call.

A dataset may carry raw images (``images:``, DESIGN §6: a folder of PNGs named by their
timestamp in seconds, or a PLUS sequence metafile) and list observations whose CSV does not
exist yet. :func:`with_observations` then runs the detector of each such observation's target
kind and writes the CSVs into a working copy of the dataset under the output folder
(``OUT/dataset``); the input dataset is never written to. The working copy holds the dataset's
own CSVs and YAML, and refers to the images in place (a relative path), so a large recording is
not copied. A dataset made by ``factorcal import-plus`` (images, no observations at all) gets the
N-wire observation ``{sensor: us, target: wires, file: us_wires.csv, sigma_px: 1}``.

The dispatch point is :data:`DETECTORS`, a dict from target kind to a detector. A detector is
``fn(job: DetectionJob) -> dict``: it writes ``job.out_file`` (the observation CSV, with the
columns DESIGN §6 gives for the pair, t written exactly as the image names or the PLUS frame
timestamps give it) and returns a summary with at least ``frames`` (images looked at), ``found``
(images with a detection) and ``rows`` (CSV rows written). A new detector (cross-wire or sphere
centres for ``point`` targets, say) is one more entry, e.g. ``DETECTORS["point"] = fn``.
"""

from __future__ import annotations

import contextvars
import csv
import io
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import yaml

from .errors import Finding, InputError
from .files import atomic_dir, write_atomic

#: The working copy's folder name, inside the output folder.
WORK_DIR = "dataset"
#: The observation an imported PLUS recording (no observations at all) is given.
PLUS_DEFAULT_OBSERVATION = {"sensor": "us", "target": "wires", "file": "us_wires.csv",
                            "sigma_px": 1.0}


@dataclass
class DetectionJob:
    """One observation to detect from the dataset's images."""

    dataset: Path  # the working copy (where the CSV goes); its dataset.yaml is not yet final
    doc: dict  # the dataset.yaml document
    index: int  # position of the observation in doc["observations"]
    entry: dict  # the observation entry {sensor, target, file, sigma_px, ...}
    sensor: dict  # doc["sensors"][entry["sensor"]]
    target: dict  # doc["targets"][entry["target"]]
    images: Path  # the images: a folder of <t>.png or a .mha metafile (resolved)
    out_file: Path  # = dataset / entry["file"]
    progress: bool = False  # show a progress bar (tqdm, stderr)


def png_frames(folder: Path) -> list[tuple[str, Path]]:
    """(timestamp text, path) of every ``<t>.png`` in a folder, in time order (the loader has
    checked that the names are finite numbers)."""
    frames = [(p.stem, p) for p in folder.iterdir()
              if p.suffix.lower() == ".png" and p.is_file()]
    return sorted(frames, key=lambda f: float(f[0]))


#: Size of the terminal a progress bar assumes when stderr is a terminal that reports none (a
#: pseudo-terminal opened without a size, as CI runners and ``docker exec -t`` do): tqdm draws
#: nothing on a terminal of 0 rows.
BAR_COLUMNS, BAR_ROWS = 100, 20


def progress_bar(iterable, desc: str, unit: str, show: bool = True, total: int | None = None):
    """``iterable`` wrapped in a tqdm bar on stderr, shown only when ``show`` (not --quiet) and
    stderr is a terminal, so that logs and pipes keep stderr to warnings and one-line errors;
    the bar fits that terminal (BAR_COLUMNS x BAR_ROWS when it reports no size) and is cleared
    when done."""
    from tqdm import tqdm

    stream = sys.stderr
    try:
        on_terminal = bool(stream.isatty())
    except (AttributeError, ValueError):
        on_terminal = False
    columns, rows = BAR_COLUMNS, BAR_ROWS
    if on_terminal:
        try:
            size = os.get_terminal_size(stream.fileno())
            columns, rows = size.columns or BAR_COLUMNS, size.lines or BAR_ROWS
        except (AttributeError, OSError, ValueError):
            pass
    return tqdm(iterable, desc=desc, unit=unit, file=stream, ncols=columns, nrows=rows,
                leave=False, disable=not (show and on_terminal), total=total)


def frame_workers() -> int:
    """Workers for per-frame detection (processes on Linux, else threads): those of a solve,
    :func:`factorcal.parallel.workers` (the cores this process may use, or
    ``FACTORCAL_THREADS``). Two detect 3,000 rendered Z-phantom frames (read and segmented) in
    about 2.6 ms a frame against 5.1 ms on one, on a 2-core machine (threads and processes
    alike: OpenCV and numpy release the GIL in the heavy steps)."""
    from .parallel import workers

    return workers()


#: Work for this process while the first map_frames' children detect (with_observations'
#: ``meanwhile``): a list of at most one callable, taken by that call and run once. A context
#: variable, so that it belongs to the with_observations call (and thread) that set it.
_MEANWHILE: contextvars.ContextVar = contextvars.ContextVar("factorcal_meanwhile", default=None)


#: map_frames forks worker processes from this many frames on, else it runs threads: forking
#: and the children's first frames cost 50-70 ms (the bench's 50- and 80-frame rendered twins:
#: 2.3 -> 3.2 ms a frame on processes), which 190 PLUS frames already repay (1.8 -> 1.3).
MIN_FRAMES_FOR_PROCESSES = 128


def map_frames(fn, items, desc: str, unit: str, show: bool = True) -> list:
    """``[fn(item) for item in items]``, in order, on :func:`frame_workers` cores, with a
    progress bar (:func:`progress_bar`). The first error in item order is raised, as a loop
    would raise it, and the frames not yet started are not started.

    On Linux, from MIN_FRAMES_FOR_PROCESSES frames on, the frames go to forked child processes
    (factorcal.parallel.map_children), and this process runs the pending ``meanwhile`` work of
    :func:`with_observations` (the next steps' imports) while they detect; else to threads
    (``fn`` must then be thread safe: the detectors keep their scratch buffers per thread),
    with OpenCV's own threads set to one meanwhile (the frames are the parallel work), after
    the ``meanwhile`` work."""
    items = list(items)
    n = min(frame_workers(), len(items))
    pending = _MEANWHILE.get()
    meanwhile = pending.pop() if pending else None
    if n <= 1:
        from .parallel import run_meanwhile

        run_meanwhile(meanwhile)
        return [fn(x) for x in progress_bar(items, desc, unit, show)]
    if sys.platform.startswith("linux") and len(items) >= MIN_FRAMES_FOR_PROCESSES:
        from .parallel import map_children

        bar = progress_bar(None, desc, unit, show, total=len(items))
        try:
            return map_children(fn, items, n, done=bar.update, meanwhile=meanwhile)
        finally:
            bar.close()
    from concurrent.futures import ThreadPoolExecutor

    from .parallel import opencv_on_one_thread, run_meanwhile

    run_meanwhile(meanwhile)
    with opencv_on_one_thread():
        pool = ThreadPoolExecutor(n, thread_name_prefix="factorcal-detect")
        try:
            return list(progress_bar(pool.map(fn, items), desc, unit, show, total=len(items)))
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _csv_text(header: list[str], rows: list) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def detect_board_observation(job: DetectionJob) -> dict:
    """Checkerboard corners (``t,corner,u,v``) in every PNG of the images folder, by
    :func:`factorcal.detect_board.detect_chessboard` (OpenCV's classic pipeline); an image where
    the whole board is not found is skipped and counted."""
    from .detect_board import detect_chessboard, read_grey

    if job.images.is_file():
        raise InputError("dataset.yaml", "images", "a folder of camera images named by "
                         f"timestamp for the checkerboard {job.entry['target']!r}",
                         Finding(f"{job.images.name}, a sequence metafile"))
    rows_n, cols_n = int(job.target["rows"]), int(job.target["cols"])
    rows, skipped = [], []
    frames = png_frames(job.images)
    found = map_frames(lambda f: detect_chessboard(read_grey(f[1]), rows_n, cols_n), frames,
                       "detect board", "image", job.progress)
    for (t_text, path), corners in zip(frames, found):
        if corners is None:
            skipped.append(path.name)
            continue
        rows += [[t_text, j, f"{u:.4f}", f"{v:.4f}"] for j, (u, v) in enumerate(corners)]
    if not rows:
        raise InputError("dataset.yaml", "images", f"images in which the whole {rows_n}x{cols_n} "
                         f"checkerboard {job.entry['target']!r} is found",
                         Finding(f"none of {len(frames)} in {job.images.name}"))
    write_atomic(job.out_file, _csv_text(["t", "corner", "u", "v"], rows))
    return {"frames": len(frames), "found": len(frames) - len(skipped), "rows": len(rows),
            "skipped": skipped}


def detect_wires_observation(job: DetectionJob) -> dict:
    """N-wire echoes (``t,u,v,wire``) by :mod:`factorcal.detect_wires`: a PLUS metafile as
    ``factorcal detect`` segments it (frames with a bad status skipped, the PLUS config named in
    ``plus_import.yaml`` if any), or every PNG of an images folder (the pattern count is the
    target's wire count / 3). The labels follow from the target's wires
    (:func:`factorcal.detect_wires.label_sequence`; for a phantom symmetric under a half turn,
    from the tracked motion as well), the detector's settings from the target's ``detect:``."""
    from .detect_wires import write_observations

    e = job.entry
    name = e["target"]
    settings = target_settings("dataset.yaml", f"targets.{name}", job.target)
    if job.images.is_file():
        # a stated value as it is; an estimate (not a number) keeps the entry's own form
        px = e.get("sigma_px", 1.0)
        summary = write_observations(job.dataset, sigma_px=float(px) if isinstance(
                                         px, (int, float)) and not isinstance(px, bool) else None,
                                     file=e["file"], sensor=e["sensor"], target=name,
                                     progress=job.progress)
        return {"frames": summary["usable"], "found": summary["found"], "rows": summary["rows"],
                "reasons": summary.get("reasons", {}), "labelling": summary.get("labelling")}
    import numpy as np

    from .dataset import load_dataset
    from .detect_board import read_grey
    from .detect_wires import (LABELLINGS, arranged, detect_frame_lines, fit_labellings,
                               label_sequence, tracking_chooser, wire_geometry)

    wires = job.target.get("wires") or []
    n_wires = len(wires)
    if n_wires == 0 or n_wires % 3:
        raise InputError("dataset.yaml", f"targets.{name}.wires",
                         "whole N patterns (3 wires each) to label the echoes with",
                         Finding(f"{n_wires} wires"))
    geometry = wire_geometry(np.asarray(wires, dtype=float))
    frames = png_frames(job.images)
    dets = map_frames(lambda f: detect_frame_lines(read_grey(f[1]), n_wires // 3, settings),
                      frames, "detect wires", "frame", job.progress)
    fit_labellings(dets, geometry)  # the frames' labelling fits in one batch

    def load():  # the tracking's poses and the target's wires: only those are read from it
        # the observation must exist to load, so a placeholder of the first frame with lines
        # stands in for it (27,000 rows written and parsed for nothing cost 0.2 s at 3,000)
        first = next(((t, d) for (t, _), d in zip(frames, dets) if d.lines is not None), None)
        rows = [] if first is None else [
            [first[0], f"{u:.3f}", f"{v:.3f}", j]
            for j, (u, v) in enumerate(arranged(first[1].lines, LABELLINGS[0]))]
        write_atomic(job.out_file, _csv_text(["t", "u", "v", "wire"], rows))
        return load_dataset(job.dataset)

    labels = label_sequence(
        dets, settings, where=("dataset.yaml", f"targets.{name}.detect.wire_order"),
        choose_by_tracking=tracking_chooser(load, e["sensor"], name,
                                            [float(t) for t, _ in frames]))
    # the lines csv.writer would write (a timestamp's text needs no quoting: the dataset's
    # loader takes only names that parse as numbers), one f-string a row
    lines, found = ["t,u,v,wire\n"], 0
    for (t_text, _), det in zip(frames, dets):
        if det.ok:
            found += 1
            lines += [f"{t_text},{u:.3f},{v:.3f},{j}\n"
                      for j, (u, v) in enumerate(det.points.tolist())]
    write_atomic(job.out_file, "".join(lines))
    return {"frames": len(frames), "found": found, "rows": len(lines) - 1,
            "labelling": labels["labelling"]}


def _detect_us_observation(job: DetectionJob, kind: str) -> dict:
    """A cross-wire (``t,u,v,quality``) or a sphere section (``t,u,v,r,quality``) in every
    ``<t>.png`` of the images folder, by :mod:`factorcal.detect_us` (seed 002's pipeline), with
    the target's ``detect:`` settings; the sphere's aspect s_u / s_v from those, else from the
    sensor's pixel spacing when it is given."""
    from .detect_us import detect_folder, write_observation_csv

    if job.images.is_file():
        raise InputError("dataset.yaml", "images", f"a folder of <t>.png B-mode frames for a "
                         f"{kind} target", Finding(f"{job.images.name}, a file"))
    params = dict(target_settings("dataset.yaml", f"targets.{job.entry['target']}", job.target))
    spacing = job.sensor.get("pixel_spacing")
    if kind == "sphere" and "aspect" not in params:
        if isinstance(spacing, (list, tuple)) and len(spacing) == 2:
            params["aspect"] = float(spacing[0]) / float(spacing[1])
        else:
            # a circle in the plane is an ellipse in pixels unless s_u = s_v; with the spacing
            # unknown the detector can only assume square pixels (a 10 % aspect biases the
            # probe translation by several sigma on the sphere_tracked twin)
            print(f"factorcal: warning: {job.entry['file']}: sphere sections detected assuming "
                  "square pixels (the sensor's pixel_spacing is unknown); give the nominal "
                  f"spacing as a value, the target's detect: {{aspect: S_U/S_V}}, or detect "
                  "with factorcal detect --sphere --aspect S_U/S_V", file=sys.stderr)
    rows, summary = detect_folder(job.images, kind, quiet=not job.progress, params=params or None)
    if not rows:
        reasons = ", ".join(f"{r} {n}" for r, n in summary.get("reasons", {}).items())
        raise InputError("dataset.yaml", "images", f"frames in which the {kind} detector finds "
                         "the target", Finding(f"none of {summary['frames']} in "
                                               f"{job.images.name} ({reasons})"))
    write_observation_csv(rows, job.out_file)
    return {"frames": summary["frames"], "found": summary["found"], "rows": len(rows),
            "reasons": summary.get("reasons", {})}


#: Target kind -> detector (see the module docstring).
DETECTORS: dict[str, Callable[[DetectionJob], dict]] = {
    "wires": detect_wires_observation,
    "checkerboard": detect_board_observation,
    "point": lambda job: _detect_us_observation(job, "crosswire"),
    "sphere": lambda job: _detect_us_observation(job, "sphere"),
}


def pending_observations(dataset_dir: Path, doc: dict) -> list[int]:
    """Indices of the observations whose file does not exist in the dataset folder."""
    out = []
    for i, o in enumerate(doc.get("observations") or []):
        f = o.get("file") if isinstance(o, dict) else None
        if isinstance(f, str) and f.strip() and not (dataset_dir / f).exists():
            out.append(i)
    return out


def default_observation(doc: dict) -> dict:
    """The N-wire observation an imported PLUS recording (observations: []) asks for: its
    detection noise as the dataset treats its other noise: estimated where any stream's noise
    is (``import_plus(noise="estimate")``), else the stated 1 px."""
    def estimates(v):
        return v == "estimate" or (isinstance(v, dict) and (
            "estimate" in v or any(estimates(x) for x in v.values())))

    entry = dict(PLUS_DEFAULT_OBSERVATION)
    if any(estimates(e.get("sigma")) for e in doc.get("transforms") or []
           if isinstance(e, dict) and "stream" in e):
        entry["sigma_px"] = {"estimate": float(entry["sigma_px"])}
    return entry


def needs_detection(dataset) -> bool:
    """True when the dataset has images and an observation to detect from them."""
    dataset = Path(dataset)
    if dataset.is_file():
        dataset = dataset.parent
    try:
        doc = yaml.safe_load((dataset / "dataset.yaml").read_text(encoding="utf-8-sig"))
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return False  # the loader says what is wrong
    if not isinstance(doc, dict) or not doc.get("images"):
        return False
    obs = doc.get("observations")
    if obs == []:  # an imported PLUS recording: its metafile, no observations yet
        return str(doc["images"]).lower().endswith(".mha")
    return bool(isinstance(obs, list) and pending_observations(dataset, doc))


def with_observations(dataset, out, *, quiet: bool = False, log=print, loaded: bool = False,
                      meanwhile=None):
    """The dataset to solve: ``dataset`` itself when nothing needs detecting, else a working
    copy ``out/dataset`` with the detected CSVs (written all-or-nothing; the input dataset is
    left as it is). ``log`` gets one line per detected observation unless ``quiet``. Returns
    its folder, or with ``loaded`` the dataset loaded (the working copy's check load itself,
    not a second one). ``meanwhile()``: work for this process, run once by the first
    detector's map_frames (while child processes detect its frames, or before its threads
    do), e.g. the next steps' imports; not run when nothing needs detecting."""
    from .dataset import dataset_dir, load_dataset

    dataset = dataset_dir(dataset)  # the folder, or its dataset.yaml; any other file refused
    if not needs_detection(dataset):
        return load_dataset(dataset) if loaded else dataset
    doc = yaml.safe_load((dataset / "dataset.yaml").read_text(encoding="utf-8-sig"))
    if not doc.get("observations"):
        doc["observations"] = [default_observation(doc)]
    pending = pending_observations(dataset, doc)
    for i in pending:
        _check_detectable(doc, i)
    images_src = (dataset / doc["images"]).resolve()
    work = Path(out) / WORK_DIR
    if work.resolve() == dataset.resolve():
        raise InputError(str(out), "--out", "an output folder other than the dataset's parent",
                         Finding("it would overwrite the dataset's own copy"))
    made_out = not Path(out).exists()  # a failed detection leaves no empty --out behind
    scope = _MEANWHILE.set([meanwhile] if meanwhile is not None else [])
    try:
        ds = _detect_into(dataset, doc, pending, images_src, work, quiet, log)
        return ds if loaded else ds.path
    except BaseException:
        if made_out and Path(out).is_dir() and not any(Path(out).iterdir()):
            Path(out).rmdir()
        raise
    finally:
        _MEANWHILE.reset(scope)


def _detect_into(dataset: Path, doc: dict, pending: list, images_src: Path, work: Path,
                 quiet: bool, log):
    """:func:`with_observations`' working copy, written all-or-nothing; returns it loaded."""
    from .dataset import load_dataset
    from .files import copy_except

    summaries = {}
    with atomic_dir(work) as tmp:
        copy_except(dataset, tmp, {images_src})
        # the images stay where they are: a relative path from the working copy (same depth
        # as ``work``, whose sibling ``tmp`` is)
        work_doc = dict(doc, images=Path(os.path.relpath(images_src, tmp.resolve())).as_posix())
        write_atomic(tmp / "dataset.yaml", yaml.safe_dump(work_doc, sort_keys=False, width=100))
        for i in pending:
            entry = doc["observations"][i]
            job = DetectionJob(dataset=tmp, doc=work_doc, index=i, entry=entry,
                               sensor=doc["sensors"][entry["sensor"]],
                               target=doc["targets"][entry["target"]], images=images_src,
                               out_file=tmp / entry["file"],
                               # a bar only on a terminal (progress_bar): logs and pipes
                               # keep stderr to the one-line errors
                               progress=not quiet)
            summaries[i] = DETECTORS[job.target["kind"]](job)
        # detectors may rewrite dataset.yaml (the PLUS one does): the entries as declared
        write_atomic(tmp / "dataset.yaml", yaml.safe_dump(work_doc, sort_keys=False, width=100))
        ds = load_dataset(tmp)  # a bad detection (no rows, ...) fails here, before anything moves
    # the copy now lives at work: its paths follow (the images' path is relative to the copy,
    # at the same depth as tmp)
    ds.path, ds.images = work, work / work_doc["images"]
    if not quiet:
        for i, s in summaries.items():
            e = doc["observations"][i]
            labels = (f", labels {s['labelling'][1]}, {s['labelling'][0]}"
                      if s.get("labelling") else "")
            log(f"detected {e['sensor']}/{e['target']}: {s['found']} of {s['frames']} images, "
                f"{s['rows']} rows{labels} -> {work / e['file']}")
    return ds


def _check_detectable(doc: dict, i: int) -> None:
    entry = doc["observations"][i]
    where = f"observations[{i}]"
    if not isinstance(entry, dict):
        return  # the loader refuses it
    target = (doc.get("targets") or {}).get(entry.get("target"))
    sensor = (doc.get("sensors") or {}).get(entry.get("sensor"))
    kinds = ", ".join(DETECTORS)
    if not isinstance(target, dict) or not isinstance(sensor, dict):
        raise InputError("dataset.yaml", f"{where}.target",
                         "a sensor and a target declared under sensors and targets",
                         Finding(f"sensor {entry.get('sensor')!r}, target {entry.get('target')!r}"))
    if target.get("kind") not in DETECTORS:
        raise InputError("dataset.yaml", f"{where}.file",
                         f"an existing CSV file, or a target of a kind detected from images "
                         f"({kinds})",
                         Finding(f"{entry.get('file')!r} does not exist and target "
                                 f"{entry.get('target')!r} is a {target.get('kind')}"))


# --------------------------------------------------------------------------------------------
# detector settings in the dataset (a target's optional ``detect:`` key)
# --------------------------------------------------------------------------------------------

#: Target kinds whose detector takes settings from the dataset: kind -> (module, parameter
#: dict name). The keys of that dict are the settings a target's ``detect:`` may give.
DETECT_SETTINGS = {"wires": ("factorcal.detect_wires", "DEFAULT_PARAMS"),
                   "point": ("factorcal.detect_us", "CROSSWIRE_PARAMS"),
                   "sphere": ("factorcal.detect_us", "SPHERE_PARAMS")}

# Per-setting rule: (what, check) where check(v) is True for a good value. A setting not named
# here is a number >= 0 (a float default), an integer >= 0 (an int default) or a pair of
# numbers lo <= hi (a tuple default).
_NUM = (int, float)


def _is_num(v, lo=0.0, hi=float("inf"), lo_open=False) -> bool:
    import math

    if isinstance(v, bool) or not isinstance(v, _NUM) or not math.isfinite(float(v)):
        return False
    return (v > lo if lo_open else v >= lo) and v <= hi


def _is_int(v, lo=0, hi=None) -> bool:
    return (not isinstance(v, bool) and isinstance(v, int) and v >= lo
            and (hi is None or v <= hi))


_FRACTION = ("a number in [0, 1]", lambda v: _is_num(v, 0.0, 1.0))
_POSITIVE = ("a number > 0", lambda v: _is_num(v, 0.0, lo_open=True))
_SETTING_RULES: dict[str, tuple[str, object]] = {
    "threshold_fraction": _FRACTION, "segment_fraction": _FRACTION,
    "centre_fraction": _FRACTION, "ridge_fraction": _FRACTION,
    "min_strength_ratio": _FRACTION, "ambiguity_ratio": _FRACTION,
    "retry_threshold_fraction": ("a number in [0, 1], or null (no retry)",
                                 lambda v: v is None or _is_num(v, 0.0, 1.0)),
    "threshold_snr": ("a number >= 0, or null (no background floor)",
                      lambda v: v is None or _is_num(v)),
    "tail_px": ("a number >= 0, or null (comet tails kept)", lambda v: v is None or _is_num(v)),
    "min_mid_fraction": ("a number in [0, 0.5)", lambda v: _is_num(v, 0.0, 0.4999)),
    "line_tol": _POSITIVE, "geometry_tol_px": _POSITIVE, "aspect": _POSITIVE,
    "ridge_search_px": _POSITIVE, "max_rms_px": _POSITIVE,
    "max_line_angle_deg": ("a number in (0, 90]", lambda v: _is_num(v, 0.0, 90.0, True)),
    "max_angle_diff_deg": ("a number in (0, 90]", lambda v: _is_num(v, 0.0, 90.0, True)),
    "ray_step_deg": ("a number in (0, 90]", lambda v: _is_num(v, 0.0, 90.0, True)),
    "min_span_deg": ("a number in (0, 360]", lambda v: _is_num(v, 0.0, 360.0, True)),
    "geometry_margin": ("a number >= 1", lambda v: _is_num(v, 1.0)),
    "max_elongation": ("a number >= 1", lambda v: _is_num(v, 1.0)),
    "min_area": ("an integer >= 1", lambda v: _is_int(v, 1)),
    "min_points": ("an integer >= 3", lambda v: _is_int(v, 3)),
    "min_width_px": ("an integer >= 1", lambda v: _is_int(v, 1)),
    "max_candidates": ("an integer from 3 to 40", lambda v: _is_int(v, 3, 40)),
    "saturated": ("an integer from 1 to 255", lambda v: _is_int(v, 1, 255)),
    "wire_order": ("geometry (the default: read from the phantom), left_to_right or "
                   "right_to_left", lambda v: v in ("geometry", "left_to_right", "right_to_left")),
    "pattern_order": ("geometry (the default: read from the phantom), top_to_bottom or "
                      "bottom_to_top",
                      lambda v: v in ("geometry", "top_to_bottom", "bottom_to_top")),
    "centre": ("quadratic or centroid", lambda v: v in ("quadratic", "centroid")),
    "roi": ("[u0, v0, width, height] in pixels (integers, width and height >= 1), or null",
            lambda v: v is None or (isinstance(v, list) and len(v) == 4
                                    and all(_is_int(x) for x in v) and min(v[2:]) >= 1)),
    "fit_half_width": ("[columns, rows], two integers >= 1",
                       lambda v: isinstance(v, list) and len(v) == 2
                       and all(_is_int(x, 1) for x in v)),
    "fit_half_width_saturated": ("[columns, rows], two integers >= 1",
                                 lambda v: isinstance(v, list) and len(v) == 2
                                 and all(_is_int(x, 1) for x in v)),
}


def _default_rule(default) -> tuple[str, object]:
    if isinstance(default, tuple):
        return ("[low, high], two numbers >= 0 with low <= high",
                lambda v: isinstance(v, list) and len(v) == 2 and all(_is_num(x) for x in v)
                and v[0] <= v[1])
    if isinstance(default, int) and not isinstance(default, bool):
        return ("an integer >= 0", lambda v: _is_int(v))
    return ("a number >= 0", lambda v: _is_num(v))


def target_settings(file: str, path: str, target: dict) -> dict:
    """The detector settings a target's optional ``detect:`` mapping gives (DESIGN §6 extended;
    README "Detector settings"), checked: {} when it has none. ``path`` is the target's field
    (``targets.NAME``); a bad key or value is an InputError naming ``path.detect.KEY``. Pairs
    come back as tuples, as the detectors' defaults hold them."""
    import importlib

    from .errors import Shown

    if not isinstance(target, dict) or "detect" not in target:
        return {}
    where = f"{path}.detect"
    kind = target.get("kind")
    raw = target["detect"]
    if kind not in DETECT_SETTINGS:
        raise InputError(file, where, "detector settings only on a target detected from "
                         f"images ({', '.join(DETECT_SETTINGS)})",
                         Shown(f"a detect: key on a {kind} target"))
    if not isinstance(raw, dict):
        raise InputError(file, where, "a mapping of detector settings (key: value)", raw)
    module, name = DETECT_SETTINGS[kind]
    defaults = getattr(importlib.import_module(module), name)
    out = {}
    for key, value in raw.items():
        if key not in defaults:
            raise InputError(file, f"{where}.{key}",
                             f"one of the {kind} detector's settings "
                             f"({', '.join(sorted(defaults))})", Shown("an unknown key"))
        what, ok = _SETTING_RULES.get(key) or _default_rule(defaults[key])
        if not ok(value):
            raise InputError(file, f"{where}.{key}", what,
                             Shown("null") if value is None else value)
        out[key] = tuple(value) if isinstance(value, list) else value
    if "outer_px" in out and not out["outer_px"][1] > 0:
        raise InputError(file, f"{where}.outer_px", "[low, high] with high > 0",
                         list(out["outer_px"]))
    return out


def without_detect_settings(file: str, path: str, target) -> dict:
    """The dataset loader's hook: checks a target's ``detect:`` settings
    (:func:`target_settings`) and returns the target without them (its other keys are the
    loader's to check)."""
    if not isinstance(target, dict) or "detect" not in target:
        return target
    target_settings(file, path, target)
    return {k: v for k, v in target.items() if k != "detect"}
