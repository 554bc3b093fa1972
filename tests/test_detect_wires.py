"""N-wire segmentation: sub-pixel centres on synthetic blobs, and on PLUS's real fCal recordings
every calibration frame labelled with the config's wire order, checked against the wires' image-
plane intersections that PLUS's own Image -> Probe calibration predicts."""

from __future__ import annotations


import cv2
import numpy as np
import pytest
import yaml

from factorcal.dataset import load_dataset
from factorcal.detect_wires import detect_frame, detect_sequence, find_echoes, write_observations
from factorcal.plus import import_plus, read_config, read_sequence

from plus_data import (  # noqa: E402
    CFG, HAVE_DATA, PLUS_IMAGE_TO_PROBE, SEQ, VERSIONS, needs_data,
)


# --------------------------------------------------------------------------------------------
# synthetic
# --------------------------------------------------------------------------------------------


def _synthetic(rng, centres, sigma=2.5, amp=200.0, noise=3.0, shape=(616, 820)):
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.full(shape, 6.0)
    for u, v in centres:
        img += amp * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma ** 2))
    img += rng.normal(0, noise, shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _n_layout(rng):
    """9 echoes in three slightly tilted rows (wire order: right to left, rows top to bottom)."""
    pts = []
    for r, (v0, mid) in enumerate([(190.0, 0.7), (320.0, 0.25), (450.0, 0.55)]):
        slope = rng.uniform(-0.08, 0.08)
        left, right = rng.uniform(180, 240), rng.uniform(560, 620)
        for uu in (right, right - mid * (right - left), left):
            pts.append((uu + rng.uniform(-0.5, 0.5),
                        v0 + slope * (uu - 400) + rng.uniform(-0.5, 0.5)))
    return np.array(pts)


def test_synthetic_blobs_recovered_sub_pixel_and_labelled():
    rng = np.random.default_rng(7)
    for _ in range(3):
        truth = _n_layout(rng)
        det = detect_frame(_synthetic(rng, truth))
        assert det.ok, det.reason
        assert list(det.wire_ids) == list(range(9))
        err = np.hypot(*(det.points - truth).T)
        assert err.max() < 0.2, err
        assert np.all(det.residuals < 2.0)


def test_synthetic_incomplete_and_empty_frames_are_rejected():
    rng = np.random.default_rng(3)
    truth = _n_layout(rng)
    det = detect_frame(_synthetic(rng, np.delete(truth, 4, axis=0)))
    assert not det.ok and det.points is None and det.reason
    det = detect_frame(np.zeros((100, 120), np.uint8))
    assert not det.ok and det.reason.startswith("too few echoes")
    echoes, _ = find_echoes(_synthetic(rng, truth[:2]))
    assert len(echoes) == 2


def test_synthetic_ambiguous_frame_is_rejected():
    """Two equally good choices for one N (a twin echo beside an outer one): reject."""
    rng = np.random.default_rng(5)
    truth = _n_layout(rng)
    twin = truth[0] + [0.0, 0.0]
    twin[0] += 40.0  # a second candidate outer echo further along the same line
    twin[1] = truth[0, 1] + (truth[0, 1] - truth[2, 1]) / (truth[0, 0] - truth[2, 0]) * 40.0
    det = detect_frame(_synthetic(rng, np.vstack([truth, twin])))
    assert not det.ok and det.reason.startswith("ambiguous"), det.reason


# --------------------------------------------------------------------------------------------
# the real recordings
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recordings():
    if not HAVE_DATA:
        pytest.skip("PLUS recordings not found under shared/data")
    out = {}
    for v in VERSIONS:
        seq, cfg = read_sequence(SEQ[v]), read_config(CFG[v])
        rows, summary = detect_sequence(seq, cfg)
        out[v] = (seq, cfg, rows, summary)
    return out


def _predicted(seq, cfg, v, k):
    """(9, 2) pixels: each wire's intersection with frame k's image plane by PLUS's calibration."""
    A = np.vstack([PLUS_IMAGE_TO_PROBE[v], [0, 0, 0, 1]])
    M = (np.linalg.inv(A) @ np.linalg.inv(seq.transforms["ProbeToTracker"][k])
         @ seq.transforms["ReferenceToTracker"][k] @ cfg.rigid_transform("Phantom", "Reference"))
    out = []
    for a, b in cfg.wires:
        pa, pb = M @ np.r_[a, 1], M @ np.r_[b, 1]
        out.append((pa + pa[2] / (pa[2] - pb[2]) * (pb - pa))[:2])
    return np.array(out)


@needs_data
@pytest.mark.parametrize("v", VERSIONS)
def test_all_wires_labelled_in_the_calibration_frames(recordings, v):
    seq, cfg, rows, s = recordings[v]
    assert s["frames"] == s["usable"] == len(seq)
    assert s["found"] >= 0.95 * s["usable"], s
    assert s["found"] + s["rejected"] == s["usable"]
    assert len(rows) == 9 * s["found"]
    assert all(isinstance(r, str) and r for r in s["rejected_frames"].values())
    assert sum(s["reasons"].values()) == s["rejected"]
    assert s["ms_per_frame"] < 100


@needs_data
@pytest.mark.parametrize("v", VERSIONS)
def test_labels_agree_with_plus_predictions(recordings, v):
    """Each labelled point j sits at PLUS's predicted intersection of wire j, and nearer to it
    than any other wire's prediction (the labels map onto the config's wire order). The
    predictions carry PLUS's own calibration error (its 3-D reprojection error is 1.16 mm =
    ~15 px for 1.2, 0.48 mm = ~6 px for 2.0), so the bound is a few pixels more than the
    segmentation noise: measured median 5.9 / 5.2 px, 95th percentile 14.2 / 11.4 px."""
    seq, cfg, rows, _ = recordings[v]
    tix = {t: i for i, t in enumerate(seq.timestamps)}
    by_frame: dict[int, np.ndarray] = {}
    for t, u, vv, j in rows:
        by_frame.setdefault(tix[t], np.full((9, 2), np.nan))[j] = (u, vv)
    err, margin = [], []
    for k, pts in by_frame.items():
        pred = _predicted(seq, cfg, v, k)
        D = np.hypot(pts[:, None, 0] - pred[None, :, 0], pts[:, None, 1] - pred[None, :, 1])
        err.extend(np.diag(D))
        off = D + np.diag(np.full(9, np.inf))
        margin.extend(off.min(axis=1) - np.diag(D))
    err, margin = np.array(err), np.array(margin)
    assert np.median(err) < 7.0 and np.percentile(err, 95) < 16.0, np.percentile(err, [50, 95])
    assert np.all(margin > 0), margin.min()  # every point nearest its own wire's prediction


@needs_data
@pytest.mark.parametrize("v", VERSIONS)
def test_a_frame_with_one_echo_blanked_is_rejected(recordings, v):
    seq, cfg, _, _ = recordings[v]
    for k in (0, len(seq) // 2):
        img = seq.images[k]
        det = detect_frame(img)
        assert det.ok
        for j in (1, 6):  # a middle wire and an outer wire
            e = det.echoes[det.echo_index[j]]
            blank = img.copy()
            cv2.circle(blank, (int(round(e.u)), int(round(e.v))), 14, 0, -1)
            d2 = detect_frame(blank)
            assert not d2.ok and d2.points is None and d2.reason, (k, j, d2.reason)


@needs_data
def test_write_observations_into_an_imported_dataset(tmp_path, recordings):
    seq, cfg, rows, s = recordings["2.0"]
    out = import_plus(cfg, seq, tmp_path / "ds")
    summary = write_observations(out)
    assert summary["found"] == s["found"] and summary["rows"] == len(rows)
    doc = yaml.safe_load((out / "dataset.yaml").read_text())
    assert doc["observations"] == [{"sensor": "us", "target": "wires", "file": "us_wires.csv",
                                    "sigma_px": 1.0}]
    assert not list(out.glob(".*tmp*"))
    lines = (out / "us_wires.csv").read_text().splitlines()
    assert lines[0] == "t,u,v,wire" and len(lines) == 1 + len(rows)
    stream = (out / "tracker_probe.csv").read_text().splitlines()[1:]
    stream_t = [ln.split(",")[0] for ln in stream]
    wire_t = [ln.split(",")[0] for ln in lines[1:]]
    # t exactly as the stream writes it, 9 rows per frame, every frame found
    assert wire_t == [t for t in stream_t for _ in range(9)]
    ds = load_dataset(out)
    (obs,) = ds.observations
    assert obs.kind == "us_wire" and obs.sigma_px == 1.0
    assert len(obs.wire) == len(rows) and set(obs.wire.tolist()) == set(range(9))
    # idempotent: a second run replaces the observation, not duplicates it
    write_observations(out)
    assert len(yaml.safe_load((out / "dataset.yaml").read_text())["observations"]) == 1
