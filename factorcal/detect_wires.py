"""N-wire phantom segmentation: the wire echoes of PLUS fCal-style B-mode images, labelled with
the config's wire indices, written as a ``us_wires.csv`` observation (DESIGN.md §6).

Pipeline per frame (OpenCV throughout, after the seed paper's section D): Gaussian filter,
threshold (a fraction of the frame's peak, never below an absolute floor), morphological closing,
connected components; each echo's centre is the intensity-weighted centroid (above the threshold)
of its component, in the DESIGN §2 image frame (origin at pixel (0,0), u along columns, v along
rows). The echoes are then grouped into ``n_patterns`` lines of 3 nearly collinear points (one
line per N), the lines ordered top to bottom (shallow to deep: the config's pattern order on the
fCal phantoms) and the points in a line ordered along it (right to left in PLUS's MF orientation:
the config's wire order). A frame whose pattern is incomplete or ambiguous is rejected with a
reason, never guessed.
"""

from __future__ import annotations

import itertools
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from factorcal.errors import InputError
from factorcal.files import write_atomic
from factorcal.errors import Shown as _Shown
import yaml

#: default parameters of :func:`detect_frame` (pixels unless said otherwise)
DEFAULT_PARAMS: dict = {
    "blur_sigma": 1.5,  # Gaussian filter std
    "threshold_fraction": 0.25,  # of the blurred frame's peak
    "threshold_min": 40.0,  # absolute floor (0..255)
    # and never below the background (median of the blurred frame) plus this many of its
    # spreads ((75th - 50th percentile) / 0.674): speckle of log-compressed B-mode frames stays
    # under it; on PLUS's black background it is under threshold_min (None: no such floor)
    "threshold_snr": 5.0,
    "retry_threshold_fraction": 0.12,  # when too few echoes: once more at this fraction (None: no)
    "retry_threshold_min": 25.0,
    "close_radius": 3,  # elliptic closing kernel radius
    "min_area": 6,  # components smaller than this are speckle
    # a component straight below a brighter one (its centroid within the brighter one's
    # columns), at most this much deeper, is a reverberation of it (comet tail): dropped
    # (None: kept)
    "tail_px": 40.0,
    "max_candidates": 16,  # the strongest components considered for the pattern
    "min_strength_ratio": 0.04,  # a candidate's summed intensity >= ratio * the 9th strongest's
    "line_tol": 6.0,  # max distance of the middle echo from the line through the outer two
    "max_line_angle_deg": 35.0,  # a line's angle from the image u axis
    "max_angle_diff_deg": 10.0,  # lines of one frame are near parallel
    "outer_px": (120.0, 800.0),  # distance between the outer echoes of an N
    "min_mid_fraction": 0.05,  # the middle echo lies strictly between the outer two
    "min_line_gap": 25.0,  # min distance between lines (perpendicular to them)
    "ambiguity_margin": 3.0,  # the best set's cost must beat the runner-up's by this (px)
    "wire_order": "right_to_left",  # within a line: 'right_to_left' (MF) or 'left_to_right'
    "pattern_order": "top_to_bottom",  # lines: 'top_to_bottom' or 'bottom_to_top'
    "roi": None,  # (u0, v0, width, height) clip rectangle, or None for the whole frame
}


@dataclass
class Echo:
    """One bright blob: a sub-pixel centre and its quality scores."""

    u: float
    v: float
    area: int  # pixels in the (closed) component
    peak: float  # max blurred intensity
    strength: float  # sum of (blurred intensity - threshold) over the component
    elongation: float  # sqrt(major / minor eigenvalue of the intensity second moments), >= 1


@dataclass
class FrameDetection:
    """The result of :func:`detect_frame`.

    ``ok``: all ``3 * n_patterns`` wires labelled; then ``points[j]`` is the (u, v) of wire j
    (pixels), ``residuals[j]`` its line-fit residual (px, distance from its pattern's line) and
    ``echoes[echo_index[j]]`` its blob. Otherwise ``points`` is None and ``reason`` says why.
    """

    ok: bool
    reason: str | None
    echoes: list[Echo]
    points: np.ndarray | None = None  # (3*n_patterns, 2) u, v in wire order
    residuals: np.ndarray | None = None  # (3*n_patterns,) px
    echo_index: list[int] | None = None
    cost: float | None = None
    runner_up_cost: float | None = None
    threshold: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def wire_ids(self) -> np.ndarray | None:
        return None if self.points is None else np.arange(len(self.points))


def _params(params: dict | None) -> dict:
    p = dict(DEFAULT_PARAMS)
    if params:
        unknown = set(params) - set(p)
        if unknown:
            raise ValueError(f"unknown detect_frame parameters: {sorted(unknown)}")
        p.update(params)
    if p["wire_order"] not in ("right_to_left", "left_to_right"):
        raise ValueError("wire_order must be 'right_to_left' or 'left_to_right', "
                         f"got {p['wire_order']!r}")
    if p["pattern_order"] not in ("top_to_bottom", "bottom_to_top"):
        raise ValueError("pattern_order must be 'top_to_bottom' or 'bottom_to_top', "
                         f"got {p['pattern_order']!r}")
    return p


def find_echoes(image: np.ndarray, params: dict | None = None) -> tuple[list[Echo], float]:
    """The bright blobs of one uint8 frame (strongest first) and the threshold used."""
    p = _params(params)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"detect_frame needs a 2-D uint8 image, got {image.dtype} {image.shape}")
    u0 = v0 = 0
    img = image
    if p["roi"] is not None:
        u0, v0, w, h = (int(x) for x in p["roi"])
        img = image[v0:v0 + h, u0:u0 + w]
    f = img.astype(np.float32)
    s = float(p["blur_sigma"])
    blur = cv2.GaussianBlur(f, (0, 0), s) if s > 0 else f
    peak = float(blur.max()) if blur.size else 0.0
    thr = max(float(p["threshold_min"]), float(p["threshold_fraction"]) * peak)
    if p["threshold_snr"] is not None and blur.size:
        med, q75 = np.percentile(blur[::2, ::2], [50.0, 75.0])
        thr = max(thr, float(med) + float(p["threshold_snr"]) * float(q75 - med) / 0.6745)
    _, mask = cv2.threshold(blur, thr, 255, cv2.THRESH_BINARY)
    mask = mask.astype(np.uint8)
    r = int(p["close_radius"])
    if r > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    weight = np.clip(blur - thr, 0, None)
    echoes, cols = [], []  # cols: each echo's component's first and last column
    for i in range(1, n):
        x, y, w, h, area = stats[i]
        if area < p["min_area"]:
            continue
        lab = labels[y:y + h, x:x + w] == i
        wt = np.where(lab, weight[y:y + h, x:x + w], 0).astype(np.float64)
        tot = wt.sum()
        if tot <= 0:
            continue
        yy, xx = np.mgrid[0:h, 0:w]
        cu = (wt * xx).sum() / tot
        cv = (wt * yy).sum() / tot
        duu = (wt * (xx - cu) ** 2).sum() / tot
        dvv = (wt * (yy - cv) ** 2).sum() / tot
        duv = (wt * (xx - cu) * (yy - cv)).sum() / tot
        ev = np.linalg.eigvalsh(np.array([[duu, duv], [duv, dvv]]))
        elong = float(np.sqrt(ev[1] / max(ev[0], 1e-9)))
        echoes.append(Echo(u=float(cu + x + u0), v=float(cv + y + v0), area=int(area),
                           peak=float(blur[y:y + h, x:x + w][lab].max()),
                           strength=float(tot), elongation=elong))
        cols.append((x + u0, x + w - 1 + u0))
    if p["tail_px"] is not None and echoes:
        keep = [not any(e2.peak > e.peak and c2[0] <= e.u <= c2[1]
                        and 0 < e.v - e2.v <= p["tail_px"]
                        for e2, c2 in zip(echoes, cols))
                for e in echoes]
        echoes = [e for e, k in zip(echoes, keep) if k]
    echoes.sort(key=lambda e: -e.strength)
    return echoes, thr


def _triple(P: np.ndarray, idx: tuple[int, int, int], p: dict):
    """A candidate N line from three echoes: (cost, ordered indices, direction, residuals) or
    None. Ordered along the line by the configured wire order."""
    pts = P[list(idx)]
    c = pts.mean(axis=0)
    # principal direction
    _, _, vt = np.linalg.svd(pts - c)
    d = vt[0]
    if d[0] < 0:
        d = -d  # points along +u
    ang = np.degrees(np.arctan2(d[1], d[0]))
    if abs(ang) > p["max_line_angle_deg"]:
        return None
    t = (pts - c) @ d
    order = np.argsort(t)  # left to right along +u
    a, m, b = order
    L = t[b] - t[a]
    lo, hi = p["outer_px"]
    if not lo <= L <= hi:
        return None
    frac = (t[m] - t[a]) / L
    if not p["min_mid_fraction"] < frac < 1 - p["min_mid_fraction"]:
        return None
    # the middle echo's distance from the line through the outer two (the N's collinearity)
    e = pts[b] - pts[a]
    dm = pts[m] - pts[a]
    res_mid = abs(e[0] * dm[1] - e[1] * dm[0]) / np.hypot(*e)
    if res_mid > p["line_tol"]:
        return None
    nrm = np.array([-d[1], d[0]])
    res = np.abs((pts - c) @ nrm)
    if p["wire_order"] == "right_to_left":
        order = order[::-1]
    ids = tuple(int(idx[k]) for k in order)
    return float(res_mid), ids, d, c, res[order]


def _best_sets(lines: list, n: int, p: dict) -> list[tuple[float, tuple]]:
    """All sets of ``n`` disjoint, near-parallel, non-crossing lines with their summed cost."""
    out = []
    max_diff = np.radians(p["max_angle_diff_deg"])

    def compatible(a, b) -> bool:
        da, db = a[2], b[2]
        if np.arccos(min(1.0, abs(float(da @ db)))) > max_diff:
            return False
        nrm = np.array([-da[1], da[0]])
        return abs(float((b[3] - a[3]) @ nrm)) >= p["min_line_gap"]

    def rec(start, chosen, used):
        if len(chosen) == n:
            out.append((sum(lines[k][0] for k in chosen), tuple(chosen)))
            return
        for k in range(start, len(lines)):
            ids = set(lines[k][1])
            if ids & used:
                continue
            if all(compatible(lines[k], lines[j]) for j in chosen):
                rec(k + 1, chosen + [k], used | ids)

    rec(0, [], set())
    out.sort(key=lambda x: x[0])
    return out


def detect_frame(image: np.ndarray, n_patterns: int = 3,
                 params: dict | None = None) -> FrameDetection:
    """Segment and label the ``3 * n_patterns`` wire echoes of one N-wire frame (uint8, H x W).

    Returns a :class:`FrameDetection`; ``ok`` False (with ``reason``) when fewer echoes than
    wires are found, no consistent set of N lines exists, or two different sets fit about
    equally well (ambiguous).
    """
    p = _params(params)
    det = _detect(image, n_patterns, p)
    if (not det.ok and det.reason.startswith("too few echoes")
            and p["retry_threshold_fraction"] is not None):
        q = dict(p, threshold_fraction=p["retry_threshold_fraction"],
                 threshold_min=p["retry_threshold_min"])
        det2 = _detect(image, n_patterns, q)
        det2.extra["retried"] = True
        if det2.ok:
            return det2
        det.reason += f" (retried at a lower threshold: {det2.reason})"
    return det


def _detect(image: np.ndarray, n_patterns: int, p: dict) -> FrameDetection:
    echoes, thr = find_echoes(image, p)
    need = 3 * n_patterns
    det = FrameDetection(ok=False, reason=None, echoes=echoes, threshold=thr)
    if len(echoes) < need:
        det.reason = f"too few echoes: {len(echoes)} of {need}"
        return det
    ref = echoes[need - 1].strength
    cand = [k for k, e in enumerate(echoes[:p["max_candidates"]])
            if e.strength >= p["min_strength_ratio"] * ref]
    P = np.array([[echoes[k].u, echoes[k].v] for k in cand])
    lines = []
    for idx in itertools.combinations(range(len(cand)), 3):
        tr = _triple(P, idx, p)
        if tr is not None:
            lines.append(tr)
    if len(lines) < n_patterns:
        det.reason = f"too few collinear triples: {len(lines)} of {n_patterns} N lines"
        return det
    sets = _best_sets(lines, n_patterns, p)
    if not sets:
        det.reason = f"no consistent set of {n_patterns} parallel N lines"
        return det
    best_cost, best = sets[0]
    det.cost = best_cost
    best_pts = {frozenset(lines[k][1]) for k in best}
    rival = next((s for s in sets[1:] if {frozenset(lines[k][1]) for k in s[1]} != best_pts), None)
    if rival is not None:
        det.runner_up_cost = rival[0]
        if rival[0] - best_cost < p["ambiguity_margin"]:
            det.reason = (f"ambiguous: two sets of N lines fit alike (cost {best_cost:.2f} vs "
                          f"{rival[0]:.2f} px)")
            return det
    chosen = [lines[k] for k in best]
    # pattern order: by the lines' offset perpendicular to their mean direction (v for level lines)
    dmean = np.mean([ln[2] for ln in chosen], axis=0)
    nrm = np.array([-dmean[1], dmean[0]])
    if nrm[1] < 0:
        nrm = -nrm  # points down the image (+v)
    depth = [float(ln[3] @ nrm) for ln in chosen]
    order = np.argsort(depth)
    if p["pattern_order"] == "bottom_to_top":
        order = order[::-1]
    pts, res, eidx = [], [], []
    for k in order:
        _, ids, _, _, r = chosen[k]
        for i, rr in zip(ids, r):
            eidx.append(cand[i])
            pts.append(P[i])
            res.append(rr)
    det.ok = True
    det.points = np.array(pts, dtype=float)
    det.residuals = np.array(res, dtype=float)
    det.echo_index = eidx
    return det


# --------------------------------------------------------------------------------------------
# sequences and datasets
# --------------------------------------------------------------------------------------------


def _usable(sequence) -> np.ndarray:
    """Frames whose image and tracker statuses are all OK (as :func:`factorcal.plus.import_plus`
    keeps them)."""
    from factorcal.plus import PLUS_STREAMS

    ok = np.asarray(sequence.image_ok, dtype=bool).copy()
    for name in PLUS_STREAMS:
        if name in sequence.ok:
            ok &= np.asarray(sequence.ok[name], dtype=bool)
    return ok


def _reason_key(reason: str) -> str:
    return reason.split(":")[0]


def detect_sequence(sequence, config=None, params: dict | None = None, *,
                    n_patterns: int | None = None, progress: bool = False
                    ) -> tuple[list[tuple[float, float, float, int]], dict]:
    """Detect the wires in every frame of a :class:`factorcal.plus.Sequence` (or a metafile path)
    whose image and tracker statuses are OK.

    ``config`` (a :class:`factorcal.plus.Config`, a path, or None) gives the number of N
    patterns (else ``n_patterns``, default 3). Returns ``rows`` ``(t, u, v, wire)`` (t the
    frame timestamp, wire the index into the config's wires) and a summary: frames, usable,
    found, rejected, reasons (reason kind -> count), rejected_frames (index -> reason),
    ms_per_frame. ``progress`` shows a progress bar (tqdm, on stderr).
    """
    from tqdm import tqdm

    from factorcal.plus import Config, Sequence, read_config, read_sequence

    seq = sequence if isinstance(sequence, Sequence) else read_sequence(sequence)
    if config is not None and not isinstance(config, Config):
        config = read_config(config)
    if n_patterns is None:
        n_patterns = len(config.patterns) if config is not None else 3
    if config is not None:
        flat = [w for pat in config.patterns for w in pat]
        if flat != list(range(3 * n_patterns)):
            raise InputError(str(getattr(config, "path", "config")), "PhantomDefinition",
                             f"N patterns made of consecutive wire triples 0..{3 * n_patterns - 1}",
                             _Shown(f"patterns {config.patterns}"))
    if seq.images is None:
        raise ValueError(f"{seq.path}: images not loaded")
    use = _usable(seq)
    rows: list[tuple[float, float, float, int]] = []
    reasons: Counter = Counter()
    rejected: dict[int, str] = {}
    t0 = time.perf_counter()
    for k in tqdm(np.flatnonzero(use), desc="detect", unit="frame", disable=not progress,
                  leave=False):
        det = detect_frame(seq.images[k], n_patterns, params)
        if not det.ok:
            reasons[_reason_key(det.reason)] += 1
            rejected[int(k)] = det.reason
            continue
        t = float(seq.timestamps[k])
        rows.extend((t, float(u), float(v), j) for j, (u, v) in enumerate(det.points))
    dt = time.perf_counter() - t0
    n_use = int(use.sum())
    summary = {
        "frames": len(seq),
        "usable": n_use,
        "skipped_status": int(len(seq) - n_use),
        "found": n_use - len(rejected),
        "rejected": len(rejected),
        "reasons": dict(reasons),
        "rejected_frames": rejected,
        "ms_per_frame": 1e3 * dt / max(n_use, 1),
    }
    return rows, summary


def write_observations(dataset_dir: str | os.PathLike, config=None, params: dict | None = None, *,
                       sigma_px: float = 1.0, file: str = "us_wires.csv",
                       sensor: str = "us", target: str = "wires", progress: bool = False) -> dict:
    """Segment the images of a dataset made by :func:`factorcal.plus.import_plus` and add the
    wire observations: writes ``us_wires.csv`` (``t,u,v,wire``; t exactly as the dataset's
    stream CSVs write the frame's timestamp) and adds ``{sensor: us, target: wires, file:
    us_wires.csv, sigma_px: 1.0}`` to ``dataset.yaml`` (rewritten atomically; an existing
    observation of the same file is replaced). ``config`` defaults to the one recorded in
    ``plus_import.yaml``, else the pattern count is the target's wire count / 3. Returns the
    summary of :func:`detect_sequence` (plus ``rows``, ``file``).
    """
    from factorcal.plus import SUMMARY_FILE, read_sequence

    ds = Path(dataset_dir)
    doc_path = ds / "dataset.yaml"
    doc = yaml.safe_load(doc_path.read_text())
    if not doc.get("images"):
        raise InputError(str(doc_path), "images", "raw images to segment (a PLUS metafile)",
                         _Shown("no images: key"))
    images = (ds / doc["images"]).resolve()
    wires = doc.get("targets", {}).get(target, {}).get("wires")
    if wires is None:
        raise InputError(str(doc_path), f"targets.{target}", "a wires target to label",
                         _Shown("none"))
    if config is None and (ds / SUMMARY_FILE).is_file():
        rec = yaml.safe_load((ds / SUMMARY_FILE).read_text())
        if rec.get("config") and Path(rec["config"]).is_file():
            config = rec["config"]
    n_patterns = None
    if config is None:
        if len(wires) % 3:
            raise InputError(str(doc_path), f"targets.{target}.wires",
                             "whole N patterns (3 wires each)", _Shown(f"{len(wires)} wires"))
        n_patterns = len(wires) // 3
    seq = read_sequence(images)
    rows, summary = detect_sequence(seq, config, params, n_patterns=n_patterns,
                                    progress=progress)
    # t exactly as the stream CSVs write it
    stream_files = [e["stream"] for e in doc.get("transforms", []) if "stream" in e]
    t_text: dict[float, str] = {}
    if stream_files:
        for line in (ds / stream_files[0]).read_text().splitlines()[1:]:
            s = line.split(",", 1)[0]
            t_text[float(s)] = s
    out = ["t,u,v,wire"]
    n_rows = 0
    for t, u, v, j in rows:
        if stream_files and t not in t_text:
            continue  # a frame the import dropped
        out.append(f"{t_text.get(t, repr(t))},{u:.3f},{v:.3f},{j}")
        n_rows += 1
    write_atomic(ds / file, "\n".join(out) + "\n")
    obs = [o for o in (doc.get("observations") or []) if o.get("file") != file]
    obs.append({"sensor": sensor, "target": target, "file": file, "sigma_px": float(sigma_px)})
    doc["observations"] = obs
    write_atomic(doc_path, yaml.safe_dump(doc, sort_keys=False, width=100))
    summary = dict(summary, rows=n_rows, file=file)
    return summary
