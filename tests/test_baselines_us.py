"""The classic ultrasound and dual-robot methods (seed 002's similar triangles, PLUS's LSQR,
seed 004's gradient descent, seed 003's sequential recipe): each recovers the truth on
noise-free data, and the joint solve beats each on the rigs' standard noise."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

import factorcal.datasets.rigs as rigs
from factorcal.baselines_us import (
    BASELINES,
    JOINT,
    bxp_gradient_descent,
    compare,
    estimate_errors,
    zphantom_middle_points,
    zphantom_plus_lsqr,
)
from factorcal.dataset import load_dataset
from factorcal.montecarlo import truth_matrix

#: Noise-free data (every sigma ~1e-9 of its usual size; CSVs keep 1e-4 px and 1e-9 mm):
#: what a correct method must reach.
EXACT_TRANSLATION_M = 1e-6
EXACT_ROTATION_RAD = 1e-5
EXACT_SPACING_M_PX = 1e-9
EXACT_POINT_M = 1e-7
#: The rigs the new baselines run on, and the seeds of the standard-noise comparison.
NEW_RIGS = ("zphantom_tracked", "bxp", "dual_robot", "tracker_robot", "handeye_fixed")
SEEDS = 8
#: With 5 % gross wire outliers PLUS's rejection must bring the error back under this, while
#: the plain least squares is thrown off by more than the second.
OUTLIER_RESCUED_M = 0.5e-3
OUTLIER_BROKEN_M = 1e-3


@pytest.fixture
def noise_free(monkeypatch):
    tiny = {"translation": 1e-9, "rotation_deg": 1e-9}
    monkeypatch.setattr(rigs, "TRACKER_SIGMA", tiny)
    monkeypatch.setattr(rigs, "ROBOT_SIGMA", tiny)
    monkeypatch.setattr(rigs, "US_SIGMA_PX", 1e-9)
    monkeypatch.setattr(rigs, "US_SIGMA_ELEVATION_MM", 1e-9)
    monkeypatch.setattr(rigs, "CORNER_SIGMA_PX", 1e-9)


def _simulate(rig, tmp_path, seed=3, **kw):
    d = rigs.simulate(rig, tmp_path / rig, seed=seed, **kw)
    return load_dataset(d), yaml.safe_load((d / "truth.yaml").read_text())


def _assert_exact(errors, label):
    assert errors, label
    for name, e in errors.items():
        if name == "pixel_spacing":
            assert np.abs(e).max() < EXACT_SPACING_M_PX, (label, name, e)
        else:
            assert np.linalg.norm(e[3:]) < EXACT_TRANSLATION_M, (label, name, e)
            assert np.linalg.norm(e[:3]) < EXACT_ROTATION_RAD, (label, name, e)


def test_middle_wire_points_are_the_true_diagonal_points(noise_free, tmp_path):
    """Eq. 3-4: each middle point lies on its N's diagonal wire and, mapped through the true
    calibration, lands where the image shows it."""
    ds, truth = _simulate("zphantom_tracked", tmp_path)
    mid = zphantom_middle_points(ds)
    wires = ds.targets["zph"].wires
    assert len(mid["t"]) == 3 * len(np.unique(ds.observations[0].t))
    on_diagonal = [np.linalg.norm(np.cross(p - wires[3 * k + 1, 0],
                                           wires[3 * k + 1, 1] - wires[3 * k + 1, 0]), axis=1)
                   / np.linalg.norm(wires[3 * k + 1, 1] - wires[3 * k + 1, 0])
                   for k, p in enumerate(mid["p_wires"].reshape(-1, 3, 3).transpose(1, 0, 2))]
    assert np.max(on_diagonal) < EXACT_POINT_M
    M = truth_matrix(truth, "T_probe_marker_image")
    s = np.asarray(truth["pixel_spacing"]["us"]) * 1e-3
    p_image = np.column_stack([mid["uv"] * s, np.zeros(len(mid["uv"]))])
    p_probe = p_image @ M[:3, :3].T + M[:3, 3]
    assert np.abs(p_probe - mid["p_probe"]).max() < EXACT_POINT_M


@pytest.mark.parametrize("rig,method", [(r, m) for r in NEW_RIGS for m in BASELINES[r]])
def test_baseline_recovers_truth_without_noise(noise_free, tmp_path, rig, method):
    ds, truth = _simulate(rig, tmp_path)
    _assert_exact(estimate_errors(BASELINES[rig][method](ds), truth), method)


def test_gradient_descent_converges_from_the_seeds_identity_start(noise_free, tmp_path):
    """Seed 004 starts from X = I: the descent (with the seed's fixed step) must still reach
    the truth, which a wrong gradient would not."""
    ds, truth = _simulate("bxp", tmp_path)
    out = bxp_gradient_descent(ds, init="identity")
    assert out["steps"] > 100  # it did descend, from far away
    _assert_exact(estimate_errors(out, truth), "identity start")
    p_true = np.asarray(truth["points"]["cross"]) * 1e-3
    assert np.linalg.norm(out["p_base_cross"] - p_true) < EXACT_TRANSLATION_M


def test_plus_outlier_rejection_removes_gross_wire_outliers(tmp_path):
    ds, truth = _simulate("zphantom_tracked", tmp_path, seed=1, outliers=0.05)
    plain = estimate_errors(zphantom_plus_lsqr(ds, threshold=None), truth)
    plus = zphantom_plus_lsqr(ds)
    rescued = estimate_errors(plus, truth)
    assert np.linalg.norm(plain["T_probe_marker_image"][3:]) > OUTLIER_BROKEN_M
    assert np.linalg.norm(rescued["T_probe_marker_image"][3:]) < OUTLIER_RESCUED_M
    assert plus["outlier_fraction"] > 0.05


@pytest.mark.parametrize("rig", NEW_RIGS)
def test_joint_beats_every_baseline_on_standard_noise(rig, tmp_path):
    rows = compare(rig, range(SEEDS), workdir=tmp_path)
    joint = {r["estimate"]: r for r in rows if r["method"] == JOINT}
    others = [r for r in rows if r["method"] != JOINT]
    assert {r["method"] for r in others} == set(BASELINES[rig])
    for r in others:
        j = joint[r["estimate"]]
        for key in ("rms_translation_mm", "rms_rotation_deg", "rms_spacing_um_px"):
            if key in r:
                assert j[key] < r[key], (r["method"], r["estimate"], key, j[key], r[key])
