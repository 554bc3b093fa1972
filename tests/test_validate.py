"""Validation metrics on held-out data (DESIGN §8): at the noise floor with the true
calibration, grown by what geometry predicts with a deliberately wrong one.

Every rig is simulated once and split by time (factorcal.validate.holdout_split): the simulated
rigs draw a new truth per seed, so a held-out set must come from the same recording, as seed
004's 15 validation poses did. The true calibration comes from truth.yaml
(``truth_result``); perturbed ones move one unknown by a known amount.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from factorcal.dataset import load_dataset
from factorcal.errors import InputError
from factorcal.datasets.cad import mockup_mesh, point_noise_m, simulate_sweep
from factorcal.datasets.rigs import (CORNER_SIGMA_PX, ROBOT_SIGMA, US_SIGMA_ELEVATION_MM,
                                     US_SIGMA_PX, US_SPACING_MM, simulate)
from factorcal.lie import so3_exp, so3_log
from factorcal.validate import (best_fraction_stats, holdout_split, load_result, n_patterns,
                                nwire_middle_errors, pose_spread, reconstruct_points,
                                reconstruction_errors, touch_errors, truth_result, validate,
                                validate_reconstruction, wire_inplane_errors)

MM = 1e-3
SEED = 3
#: Perturbations of the calibration: the seeds' scale of a bad calibration.
SHIFT_MM = 2.0
TURN_DEG = 1.0
#: Probability outside the band a noise-floor figure may fall (each test has a handful).
BAND_TAIL = 1e-3
#: A cross term (noise . geometric shift) is bounded by this many of its standard deviations.
CROSS_SIGMAS = 4.0
#: The CAD representation error of the true calibration may exceed the first-order point noise
#: by this factor (ICP residual, surface curvature at the mesh's facets), and a 1 deg or a 2 mm
#: lateral error must at least multiply it by this (measured 2.8-3.1x over seeds 0-2: the
#: mock-up is mostly level plate, on which a lateral error does not show).
CAD_NOISE_FACTOR = 1.5
CAD_GROWTH_FACTOR = 2.0
#: Held-out reprojection rms over its prediction: pixel noise (85 % of the variance) over ~500
#: corners and robot noise shared by each view's corners over 10 views leave a ~2 % std; 5 sigma.
REPROJECTION_BAND = 0.1


def _split(tmp_path_factory, rig, **kw):
    d = tmp_path_factory.mktemp(rig)
    simulate(rig, d / "all", seed=SEED, **kw)
    cal, val = holdout_split(d / "all", d / "calib", d / "valid")
    return d, cal, val


def _move(doc, name, omega_deg=(0, 0, 0), shift_mm=(0, 0, 0)):
    """A copy of a result with T_name moved on the right: T * [Exp(omega), shift] (child axes)."""
    out = {**doc, "transforms": dict(doc["transforms"])}
    M = np.array(doc["transforms"][name]["matrix"], float)
    D = np.eye(4)
    D[:3, :3] = so3_exp(np.radians(omega_deg))
    D[:3, 3] = shift_mm
    out["transforms"][name] = {"matrix": (M @ D).tolist()}
    return out


def _pose(doc, name):
    M = np.array(doc["transforms"][name]["matrix"], float)
    return M[:3, :3], M[:3, 3] * MM


def _residual_std(val, res):
    """Marginal std of every raw residual of a dataset at a result's values (the engine's noise
    model: measurement and stream noise)."""
    from factorcal.engine import Problem

    pr = Problem(load_dataset(val))
    values = {k: _pose(res, k) for k in res["transforms"]}
    for k, v in res.get("intrinsics", {}).items():
        values[f"intrinsics/{k}"] = np.array([v["fx"], v["fy"], v["cx"], v["cy"], *v["dist"]])
    return pr.noise.residual_std(values)[1]


def _stream_at(ds, parent, child, t):
    e = next(e for e in ds.edges if e.parent == parent and e.child == child)
    idx = np.searchsorted(e.stream.t, t)
    assert np.allclose(e.stream.t[idx], t)
    return e.stream.R[idx], e.stream.p[idx]


# --- metric functions on exact data ------------------------------------------------------------


def test_metric_functions_on_exact_data():
    # PLUS statistics: the best 95 % of 20 values drop the largest one
    s = best_fraction_stats(np.r_[np.ones(19), 100.0])
    assert s["used"] == 19 and s["mean"] == pytest.approx(1.0) and s["std"] == pytest.approx(0)
    # spread: a board at roll 180 deg (where roll wraps) turned +-a about its x, +-d along z
    a, d = np.radians(0.5), 1e-3
    base = Rotation.from_euler("xyz", [np.pi, 0, 0.3])
    R = np.stack([(base * Rotation.from_euler("x", s * a)).as_matrix() for s in (1, -1, 1, -1)])
    t = np.array([[0, 0, d], [0, 0, -d], [0, 0, d], [0, 0, -d]], float)
    m = pose_spread(R, t)
    assert np.allclose(m["translation_mean_abs"], [0, 0, d])
    assert np.allclose(m["translation_std"], [0, 0, d])
    assert m["rpy_mean_abs"][0] == pytest.approx(a, rel=1e-6)
    assert m["rotation_rms"] == pytest.approx(a, rel=1e-6)
    # touching tips off by a rotation th about z through the centre: signed z error = sin(th)
    rng = np.random.default_rng(0)
    p1 = rng.uniform(-0.2, 0.2, (10, 3))
    c = p1.mean(axis=0)
    th = np.radians(1.0)
    p2 = c + (p1 - c) @ Rotation.from_euler("z", th).as_matrix().T
    m = touch_errors(p1, p2)
    assert np.allclose(m["z_rotation"], np.sin(th))
    assert np.allclose(m["linear"], 2 * np.sin(th / 2) * np.linalg.norm((p1 - c)[:, :2], axis=1))
    # N wires: noise-free cut points give a zero middle-wire error
    from factorcal.datasets.rigs import zphantom_wires_mm

    wires = zphantom_wires_mm() * MM
    pats = n_patterns(wires)
    assert pats == [(0, 1, 2), (3, 4, 5), (6, 7, 8)]
    s = np.array(US_SPACING_MM) * MM
    R_iw = np.broadcast_to(np.column_stack([[1, 0, 0], [0, 0, 1], [0, -1, 0]]).T, (5, 3, 3))
    y = np.linspace(0.01, 0.09, 5)
    t_iw = -np.einsum("nij,nj->ni", R_iw, np.column_stack([np.full(5, -0.03), y, np.zeros(5)]))
    first, diag, last = pats[1]  # the middle layer: its diagonal runs from x=+10 to x=-10

    def cut(j):  # pixel where wire j crosses each image plane
        a = np.einsum("nij,j->ni", R_iw, wires[j, 0]) + t_iw
        b = np.einsum("nij,j->ni", R_iw, wires[j, 1]) + t_iw
        q = a + (a[:, 2] / (a[:, 2] - b[:, 2]))[:, None] * (b - a)
        return q[:, :2] / s

    e, alpha = nwire_middle_errors(cut(first), cut(diag), cut(last), s, wires[[first, diag, last]],
                                   R_iw, t_iw)
    assert np.allclose(e, 0, atol=1e-12) and np.allclose(alpha, 1 - y / 0.1)
    # fCal 2.0's N: the diagonal ends inside the parallel wires (x 55 -> 35 between 30 and 60)
    n2 = np.array([[[30, 0, 20], [30, 40, 20]], [[55, 0, 20], [35, 40, 20]],
                   [[60, 0, 20], [60, 40, 20]]], float) * MM
    assert n_patterns(n2) == [(0, 1, 2)]
    wires = n2  # planes that cut all three wires between their ends
    t_iw = -np.einsum("nij,nj->ni", R_iw, np.column_stack([np.full(5, -0.03),
                                                           np.linspace(0.005, 0.035, 5),
                                                           np.zeros(5)]))
    e, alpha = nwire_middle_errors(cut(0), cut(1), cut(2), s, n2, R_iw, t_iw)
    assert np.allclose(e, 0, atol=1e-12)


# --- seed 004: point reconstruction --------------------------------------------------------------


@pytest.fixture(scope="module")
def bxp(tmp_path_factory):
    d, cal, val = _split(tmp_path_factory, "bxp", n=80)
    truth = yaml.safe_load((d / "all" / "truth.yaml").read_text())
    doc = yaml.safe_load((val / "dataset.yaml").read_text())
    doc["targets"]["cross"]["position"] = truth["points"]["cross"]  # known: accuracy too
    (val / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return d, cal, val, truth_result(d / "all" / "truth.yaml")


def _bxp_points(val, res, shift_mm=(0, 0, 0), omega_deg=(0, 0, 0)):
    """B_i X p_i computed here, independently of factorcal.validate, with X moved."""
    ds = load_dataset(val)
    obs = ds.observations[0]
    R_bf, t_bf = _stream_at(ds, "base", "flange", obs.t)
    R_fi, t_fi = _pose(res, "T_flange_image")
    s = np.array(res["pixel_spacing"]["us"]["value"]) * MM
    p = np.column_stack([obs.uv * s, np.zeros(len(obs))])
    p = p @ so3_exp(np.radians(omega_deg)).T + np.asarray(shift_mm) * MM
    p_f = p @ R_fi.T + t_fi
    return np.einsum("nij,nj->ni", R_bf, p_f) + t_bf, ds.targets["cross"].position


def test_point_reconstruction_noise_floor_and_perturbed(bxp):
    d, cal, val, res = bxp
    m = validate(res, val)["metrics"]["us/cross"]
    n = m["count"]
    # noise floor: elevation offset of the fiducial, pixel noise, robot noise at the lever
    lever = np.linalg.norm(_pose(res, "T_flange_image")[1]) + 0.05
    sig_el = US_SIGMA_ELEVATION_MM
    sig_all2 = (sig_el**2 + 2 * (US_SIGMA_PX * max(US_SPACING_MM)) ** 2
                + 3 * ROBOT_SIGMA["translation"] ** 2
                + 3 * (np.radians(ROBOT_SIGMA["rotation_deg"]) * lever / MM) ** 2)
    lo = sig_el * np.sqrt(chi2.ppf(BAND_TAIL, n - 1) / n)
    hi = np.sqrt(sig_all2 * chi2.ppf(1 - BAND_TAIL, n - 1) / (n - 1))
    assert lo < m["precision"] < hi
    assert lo < m["accuracy"] < hi * np.sqrt((n - 1) / n + 1.0)
    # a result written in metres gives the figures in metres
    res_m = {**res, "length_unit": "m",
             "transforms": {k: {"matrix": (np.array(v["matrix"]) * [1, 1, 1, MM]).tolist()}
                            for k, v in res["transforms"].items()},
             "pixel_spacing": {"us": {"value": [x * MM for x in
                                                res["pixel_spacing"]["us"]["value"]]}}}
    m_m = validate(res_m, val)
    assert m_m["length_unit"] == "m" and m_m["metrics"]["us/cross"]["unit"] == "m"
    assert m_m["metrics"]["us/cross"]["precision"] == pytest.approx(m["precision"] * MM, rel=1e-6)
    # the PRE list is |p_i - c| and its rms is the accuracy
    assert np.sqrt(np.mean(np.square(m["pre"]))) == pytest.approx(m["accuracy"], rel=1e-6)
    for shift, omega in (((SHIFT_MM, 0, 0), (0, 0, 0)), ((0, 0, 0), (0, 0, TURN_DEG))):
        bad = _move(res, "T_flange_image", omega, shift)
        mb = validate(bad, val)["metrics"]["us/cross"]
        p, c = _bxp_points(val, res, shift, omega)
        acc = np.linalg.norm(np.sqrt(np.mean((p - c) ** 2, axis=0))) / MM
        prec = np.linalg.norm(np.std(p, axis=0)) / MM
        assert mb["accuracy"] == pytest.approx(acc, rel=1e-6)
        assert mb["precision"] == pytest.approx(prec, rel=1e-6)
        # and the growth is the geometric shift: |R_i X dp| added in quadrature
        p0, _ = _bxp_points(val, res)
        g = np.sqrt(np.mean(np.sum((p - p0) ** 2, axis=1))) / MM
        cross = CROSS_SIGMAS * 2 * g * np.sqrt(sig_all2 / n)
        assert abs(mb["accuracy"] ** 2 - m["accuracy"] ** 2 - g**2) < cross
        assert mb["accuracy"] > m["accuracy"] + 0.3 * g


def test_calibrated_bxp_on_held_out_is_near_the_truth(bxp, tmp_path):
    """Calibrate on the calibration part, validate on the held-out one: a correct calibration
    is within its own uncertainty of the truth, so its held-out figures sit near the floor."""
    from factorcal.result import write_result
    from factorcal.solve import calibrate

    d, cal, val, res = bxp
    write_result(calibrate(cal), tmp_path)
    est = validate(tmp_path, val)["metrics"]["us/cross"]
    floor = validate(res, val)["metrics"]["us/cross"]
    assert est["precision"] < 1.3 * floor["precision"]
    assert est["accuracy"] < 1.3 * floor["accuracy"] + 0.1
    # the held-out cross-wire's known position vs the one calibrated with it
    assert np.linalg.norm(np.subtract(est["calibrated_point"], est["known_point"])) < 1.0


# --- PLUS N-wire errors ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def zph(tmp_path_factory):
    d, cal, val = _split(tmp_path_factory, "zphantom_tracked", n=120)
    return d, cal, val, truth_result(d / "all" / "truth.yaml")


def test_nwire_errors_noise_floor_and_perturbed(zph):
    d, cal, val, res = zph
    name = "T_probe_marker_image"
    m = validate(res, val)["metrics"]["us/zph"]
    # noise floor: two tracked markers (0.09 mm, 0.05 deg at ~0.15 m) and 0.5 px
    assert m["reprojection_3d"]["mean"] < 0.6 and m["inplane"]["mean"] < 0.4
    assert m["reprojection_3d"]["used"] == int(np.floor(0.95 * m["reprojection_3d"]["count"]))
    assert len(m["per_wire"]) == 9
    # a 2 mm in-plane shift of the image frame moves every cut point by exactly 2 mm
    mb = validate(_move(res, name, shift_mm=(SHIFT_MM, 0, 0)), val)["metrics"]["us/zph"]
    noise = m["inplane"]["rms"]
    assert abs(mb["inplane"]["mean"] - SHIFT_MM) < noise**2 / SHIFT_MM + 0.05
    assert abs(mb["reprojection_3d"]["mean"] - SHIFT_MM) < m["reprojection_3d_all"]["rms"]
    # ... and that 2 mm is all offset: every 3-D error vector moves by -2 mm along x, the
    # scatter about the mean stays (up to which 95 % are the best), the truth has ~no offset
    dec0, dec = m["reprojection_3d_decomposition"], mb["reprojection_3d_decomposition"]
    spread = m["reprojection_3d_all"]["rms"]
    assert dec0["offset"] < CROSS_SIGMAS * spread / np.sqrt(dec0["count"])
    assert np.allclose(dec["offset_vector"], np.subtract(dec0["offset_vector"], [SHIFT_MM, 0, 0]),
                       atol=CROSS_SIGMAS * spread / np.sqrt(dec0["count"]))
    assert abs(dec["scatter"] - dec0["scatter"]) < 0.1 * dec0["scatter"]
    # the point-to-wire distance of the true calibration: at the noise floor, below the
    # in-plane error (the wires lean out of the image plane)
    assert m["point_to_wire_all"]["mean"] < m["inplane"]["mean"]
    # a 1 deg turn about the image normal: each in-plane point moves by th |q|
    ds = load_dataset(val)
    obs = ds.observations[0]
    s = np.array(res["pixel_spacing"]["us"]["value"])
    q = np.linalg.norm(obs.uv * s, axis=1)
    g_rms = np.radians(TURN_DEG) * np.sqrt(np.mean(q**2))
    mb = validate(_move(res, name, omega_deg=(0, 0, TURN_DEG)), val)["metrics"]["us/zph"]
    cross = CROSS_SIGMAS * 2 * g_rms * noise / np.sqrt(len(obs))
    assert abs(mb["inplane"]["rms"] ** 2 - noise**2 - g_rms**2) < cross + 0.02 * g_rms**2


def test_point_to_wire_distance_and_error_decomposition_exact():
    from factorcal.validate import error_decomposition, point_to_wire_distances

    # a wire through the image origin leaning by th out of the plane (in y-z), points on the
    # image's y axis: the cut point is the origin, in-plane error |y|, distance |y| cos th
    th = np.radians(35.0)
    a, b = np.array([0.0, 0.0, 0.0]), np.array([0.0, np.sin(th), np.cos(th)])
    y = np.array([-2.0, 0.5, 3.0]) * MM
    s = np.array([1e-4, 1e-4])
    uv = np.column_stack([np.zeros(3), y / s[1]])
    R, t = np.broadcast_to(np.eye(3), (3, 3, 3)), np.zeros((3, 3))
    d = point_to_wire_distances(R, t, np.tile(a, (3, 1)), np.tile(b, (3, 1)), uv, s)
    assert np.allclose(d, np.abs(y) * np.cos(th), rtol=1e-12)
    e_len, _, _ = wire_inplane_errors(R, t, np.tile(a, (3, 1)), np.tile(b, (3, 1)), uv, s)
    assert np.allclose(e_len, np.abs(y), rtol=1e-9)
    # the same in another frame: T_image_wires moves both
    Rr = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    tr = np.array([0.01, -0.02, 0.0])
    d2 = point_to_wire_distances(np.broadcast_to(Rr, (3, 3, 3)), np.tile(tr, (3, 1)),
                                 np.tile(Rr.T @ (a - tr), (3, 1)),
                                 np.tile(Rr.T @ (b - tr), (3, 1)), uv, s)
    assert np.allclose(d2, d, rtol=1e-9)
    # offset and scatter: vectors about a known mean
    dev = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 2.0, 0], [0, -2.0, 0]])
    out = error_decomposition(dev + [0.3, 0.0, -0.4])
    assert out["offset"] == pytest.approx(0.5) and out["scatter"] == pytest.approx(1.5)
    assert np.allclose(out["offset_vector"], [0.3, 0.0, -0.4])


def test_time_offset_is_applied_when_scoring(tmp_path):
    """A late image stream (the rig's lag): scored with the true offset the held-out figures
    sit at the noise floor and the chi-square test passes; scored without it (the streams at
    the frame times) they do not. Frames whose t + dt falls beyond a stream are left out and
    named."""
    import copy

    lag = 0.06
    src = simulate("zphantom_tracked", tmp_path / "lag", seed=SEED, n=60, lag=lag)
    truth = truth_result(src / "truth.yaml")
    assert truth["time_offsets"]["us"]["value"] == pytest.approx(lag)
    v = validate(truth, src)
    m, c = v["metrics"]["us/zph"], v["consistency"]
    assert v["warnings"] == [] and v["skipped"] == []
    lo, hi = c["band_per_dof"]
    assert lo < c["chi2_per_dof"] < hi
    zero = copy.deepcopy(truth)
    zero["time_offsets"]["us"]["value"] = 0.0
    v0 = validate(zero, src)
    assert v0["metrics"]["us/zph"]["reprojection_3d"]["mean"] > 2 * m["reprojection_3d"]["mean"]
    assert v0["warnings"]
    # 2 s late: the last frames see no tracker sample
    late = copy.deepcopy(truth)
    late["time_offsets"]["us"]["value"] = 2.0
    t_end = min(e.stream.t.max() for e in load_dataset(src).edges if e.kind == "stream")
    t_obs = np.unique(load_dataset(src).observations[0].t)
    n_out = int(np.sum(t_obs + 2.0 > t_end))
    assert n_out > 0
    (s,) = validate(late, src)["skipped"]
    assert s["reason"].startswith(f"{9 * n_out} of {9 * len(t_obs)} rows left out")
    # a dataset that declares the offset unknown needs the result's estimate
    del zero["time_offsets"]
    with pytest.raises(InputError, match="time_offsets.us: expected the estimated time offset"):
        validate(zero, src)


# --- seed 004: hand-eye spread --------------------------------------------------------------------


def test_handeye_spread_noise_floor_and_perturbed(tmp_path_factory):
    d, cal, val = _split(tmp_path_factory, "handeye", n=40)
    res = truth_result(d / "all" / "truth.yaml")
    m = validate(res, val)["metrics"]["cam/board"]
    assert m["frame"] == "base" and m["count"] == 10
    # noise floor: the held-out reprojection rms is what the engine's noise model predicts
    # (0.3 px corners and the robot's noise at the camera), sqrt(2) per-axis for a 2-D length
    pred = np.sqrt(2 * np.mean(_residual_std(val, res) ** 2))
    assert abs(m["reprojection_rms_px"] / pred - 1) < REPROJECTION_BAND
    assert pred > np.sqrt(2) * CORNER_SIGMA_PX
    assert max(m["translation_std"]) < 1.0 and max(m["rpy_std"]) < 0.3
    # a 2 mm shift of the camera moves the board (in the base) by R_base_camera_i d per view
    ds = load_dataset(val)
    views = np.unique(ds.observations[0].t)
    R_bf, _ = _stream_at(ds, "base", "flange", views)
    R_fc, _ = _pose(res, "T_flange_camera")
    g = np.einsum("nij,j->ni", R_bf @ R_fc, [SHIFT_MM, 0, 0])
    g_var = np.sum(np.var(g, axis=0))
    mb = validate(_move(res, "T_flange_camera", shift_mm=(SHIFT_MM, 0, 0)), val)
    mb = mb["metrics"]["cam/board"]
    var0 = np.sum(np.square(m["translation_std"]))
    var1 = np.sum(np.square(mb["translation_std"]))
    cross = CROSS_SIGMAS * 2 * np.sqrt(g_var * var0 / len(views))
    assert abs(var1 - var0 - g_var) < cross
    # a 1 deg turn of the camera turns the board by R_base_camera_i omega per view
    w = np.einsum("nij,j->ni", R_bf @ R_fc, [0, 0, TURN_DEG])
    w_var = np.sum(np.var(w, axis=0))
    mb = validate(_move(res, "T_flange_camera", omega_deg=(0, 0, TURN_DEG)), val)
    r1 = mb["metrics"]["cam/board"]["rotation_rms"]
    cross = CROSS_SIGMAS * 2 * np.sqrt(w_var) * m["rotation_rms"] / np.sqrt(len(views))
    assert abs(r1**2 - m["rotation_rms"] ** 2 - w_var) < cross + 0.05 * w_var


# --- seed 003: dual robot ----------------------------------------------------------------------


def test_pointer_touch_noise_floor_and_perturbed(tmp_path_factory):
    d, cal, val = _split(tmp_path_factory, "pointer_touch", n=60)
    res = truth_result(d / "all" / "truth.yaml")
    m = validate(res, val)["metrics"]["pointer1/tip2"]
    assert m["frame"] == "base1" and m["count"] == 15
    # noise floor: contact tolerance 0.1 mm and two robots' noise at ~0.1 m levers
    sig = np.sqrt(0.1**2 + 2 * ROBOT_SIGMA["translation"] ** 2
                  + 2 * (np.radians(ROBOT_SIGMA["rotation_deg"]) * 120) ** 2)
    rms = np.sqrt(np.mean(np.square(m["linear"])))
    band = sig * np.sqrt(chi2.ppf([BAND_TAIL, 1 - BAND_TAIL], 3 * m["count"]) / m["count"])
    assert band[0] < rms < band[1]
    # robot 2 turned 1 deg about z through the workspace centre: Z error = sin(1 deg)
    ds = load_dataset(val)
    obs = ds.observations[0]
    R1, t1 = _stream_at(ds, "base1", "flange1", obs.t)
    p1 = np.einsum("nij,j->ni", R1, ds.sensors["pointer1"].tip) + t1
    c = p1.mean(axis=0)
    th = np.radians(TURN_DEG)
    M = np.array(res["transforms"]["T_base1_base2"]["matrix"], float)
    Tc = np.eye(4)
    Tc[:3, 3] = c / MM
    Rz = np.eye(4)
    Rz[:3, :3] = Rotation.from_euler("z", th).as_matrix()
    bad = {**res, "transforms": {"T_base1_base2": {"matrix": (Tc @ Rz @ np.linalg.inv(Tc) @ M)
                                                   .tolist()}}}
    mb = validate(bad, val)["metrics"]["pointer1/tip2"]
    z_noise = np.std(m["z_rotation"])
    assert abs(mb["z_rotation_signed_mean"] - np.degrees(np.sin(th))) < \
        CROSS_SIGMAS * z_noise / np.sqrt(m["count"]) + 1e-3
    g = 2 * np.sin(th / 2) * np.linalg.norm((p1 - c)[:, :2], axis=1) / MM
    assert abs(mb["linear_mean"] - np.mean(g)) < CROSS_SIGMAS * sig / np.sqrt(m["count"]) + \
        sig**2 / np.min(g)
    # a 2 mm shift of base2: every tip pair 2 mm apart
    mb = validate(_move(res, "T_base1_base2", shift_mm=(SHIFT_MM, 0, 0)), val)
    lin = mb["metrics"]["pointer1/tip2"]["linear_mean"]
    assert abs(lin - SHIFT_MM) < CROSS_SIGMAS * sig / np.sqrt(m["count"]) + sig**2 / SHIFT_MM


def test_dual_robot_boards_agree_and_a_wrong_base_shows(tmp_path_factory):
    d, cal, val = _split(tmp_path_factory, "dual_robot", n=20)
    res = truth_result(d / "all" / "truth.yaml")
    a = validate(res, val)["metrics"]["board:cam1+cam2"]
    assert a["frame"] == "base1" and a["translation"] < 1.0 and a["rotation"] < 0.3
    bad = _move(res, "T_base1_base2", shift_mm=(0, 0, SHIFT_MM))
    b = validate(bad, val)["metrics"]["board:cam1+cam2"]
    # base2 moved 2 mm along its z: the board seen by robot 2 moves 2 mm in base1
    assert abs(b["translation"] - SHIFT_MM) < a["translation"] + 1e-6


# --- seed 002: 3-D reconstruction of the CAD mock-up ---------------------------------------------


def test_cad_reconstruction_true_vs_perturbed():
    rng = np.random.default_rng(SEED)
    R_mi = Rotation.from_euler("xyz", [90, 2, -3], degrees=True).as_matrix()
    t_mi = np.array([-0.03, 0.002, 0.12]) + rng.normal(size=3) * 0.002
    s = np.array(US_SPACING_MM) * MM
    sw = simulate_sweep(R_mi, t_mi, s, seed=SEED)
    mesh = mockup_mesh()
    noise = point_noise_m(sw)

    def errors(R, t):
        R_ti, t_ti = sw.R_tracker_marker @ R, np.einsum("nij,j->ni", sw.R_tracker_marker, t) \
            + sw.t_tracker_marker
        p = reconstruct_points(R_ti, t_ti, sw.frame, sw.uv, s)
        return reconstruction_errors(p, mesh, sw.R_tracker_mockup, sw.t_tracker_mockup)

    true = errors(R_mi, t_mi)
    # the same through a result document (mm), as the report will call it
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R_mi, t_mi / MM
    doc = {"format": "factorcal-result/1", "length_unit": "mm",
           "transforms": {"T_probe_marker_image": {"matrix": M.tolist()}},
           "pixel_spacing": {"us": {"value": (s / MM).tolist()}}}
    v = validate_reconstruction(doc, sw, mesh)
    assert v["unit"] == "mm"
    assert v["representation"]["rmse"] == pytest.approx(true["representation"]["rmse"] / MM,
                                                        rel=1e-6)
    assert true["representation"]["rmse"] < CAD_NOISE_FACTOR * noise
    assert true["localization"]["rmse"] < CAD_NOISE_FACTOR * noise
    turned = errors(R_mi @ so3_exp(np.radians([0, 0, TURN_DEG])), t_mi)
    assert turned["representation"]["rmse"] > CAD_GROWTH_FACTOR * true["representation"]["rmse"]
    # 2 mm along the image's x: the passes back (probe turned) move the other way, 4 mm apart
    lateral = errors(R_mi, t_mi + R_mi @ [SHIFT_MM * MM, 0, 0])
    assert lateral["representation"]["rmse"] > CAD_GROWTH_FACTOR * true["representation"]["rmse"]
    # 2 mm along the image's depth axis: the cloud moves 2 mm down onto (mostly level) faces;
    # localization sees it, the representation error (after ICP) does not: a rigid offset
    shifted = errors(R_mi, t_mi + R_mi @ [0, SHIFT_MM * MM, 0])
    assert 0.75 * SHIFT_MM * MM < shifted["localization"]["rmse"] < 1.05 * SHIFT_MM * MM
    assert shifted["representation"]["rmse"] < CAD_NOISE_FACTOR * noise


# --- the CLI ------------------------------------------------------------------------------------


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "factorcal", *map(str, args)],
                          capture_output=True, text=True)


def test_cli_writes_validation_yaml_and_refuses_a_mismatch(bxp, tmp_path):
    d, cal, val, res = bxp
    (tmp_path / "res").mkdir()
    doc = {k: v for k, v in res.items() if k != "_path"}
    (tmp_path / "res" / "result.yaml").write_text(yaml.safe_dump(doc))
    out = tmp_path / "v" / "validation.yaml"
    p = run_cli("validate", tmp_path / "res", val, "--out", out)
    assert p.returncode == 0, p.stderr
    assert "| us/cross | precision" in p.stdout
    v = yaml.safe_load(out.read_text())
    assert v["format"] == "factorcal-validation/1" and v["length_unit"] == "mm"
    ref = validate(res, val)["metrics"]["us/cross"]
    assert v["metrics"]["us/cross"]["precision"] == pytest.approx(ref["precision"])
    assert v["metrics"]["us/cross"]["unit"] == "mm"
    # a held-out dataset of another cell: exit 2, one line naming the missing unknown
    other = tmp_path / "other"
    simulate("pointer_touch", other, seed=1)
    p = run_cli("validate", tmp_path / "res", other)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "transforms.T_base1_base2" in lines[0]
    assert not (tmp_path / "res" / "validation.yaml").exists()


# --- real data: PLUS's own 3-D reprojection error, recomputed ------------------------------------

#: PLUS's regression results on its calibration frames (shared/data/README.md): mean, std, mm.
PLUS_3D_ERROR_MM = {"1.2": (1.155, 0.520), "2.0": (0.479, 0.227)}
#: Our segmentation of the same frames is not PLUS's (and PLUS's frame selection is its own):
#: the recomputed figures may differ by this much (mm).
PLUS_3D_TOLERANCE_MM = 0.05
#: PLUS-LSQR on our segmentation against PLUS's matrix (measured 0.19 mm, 0.33 deg, 0.14 %
#: on 1.2; 0.07 mm, 0.13 deg, 0.12 % on 2.0).
PLUS_LSQR_TOLERANCE = {"translation_mm": 0.4, "rotation_deg": 0.6, "spacing_rel": 0.004}


def _plus_result(v):
    """PLUS's Image->Probe (scale inside) as a factorcal result: spacing = column norms, the
    rotation the nearest orthonormal one (PLUS's columns are 0.008 deg off square)."""
    from plus_data import PLUS_IMAGE_TO_PROBE

    A = np.array(PLUS_IMAGE_TO_PROBE[v])
    s = np.linalg.norm(A[:, :2], axis=0)
    x, y = A[:, 0] / s[0], A[:, 1] / s[1]
    U, _, Vt = np.linalg.svd(np.column_stack([x, y, np.cross(x, y)]))
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = U @ Vt, A[:, 3]
    return {"format": "factorcal-result/1", "length_unit": "mm",
            "transforms": {"T_probe_image": {"matrix": M.tolist()}},
            "pixel_spacing": {"us": {"value": s.tolist()}}}


@pytest.mark.parametrize("v", ["1.2", "2.0"])
def test_plus_3d_error_of_plus_calibration_matches_plus(tmp_path, v):
    from plus_data import CFG, HAVE_DATA, PLUS_IMAGE_TO_PROBE, SEQ

    if not HAVE_DATA:
        pytest.skip("PLUS recordings not found under shared/data")
    from factorcal.detect_wires import write_observations
    from factorcal.plus import import_plus

    # PLUS's matrix was calibrated at the frames' own timestamps: scored the same way
    ds = import_plus(CFG[v], SEQ[v], tmp_path / "ds", time_offset=None)
    write_observations(ds, progress=False)
    m = validate(_plus_result(v), ds)["metrics"]["us/wires"]
    mean, std = PLUS_3D_ERROR_MM[v]
    assert abs(m["reprojection_3d"]["mean"] - mean) < PLUS_3D_TOLERANCE_MM
    assert abs(m["reprojection_3d"]["std"] - std) < PLUS_3D_TOLERANCE_MM
    assert len(m["reprojection_3d_per_pattern"]) == 3
    # the PLUS-LSQR baseline on the same frames is PLUS's own algorithm: it reproduces PLUS's
    # matrix (fCal's diagonals end 5 mm inside the outer wires: taken as ending on them, the
    # middle points were off and the u spacing 28 % low)
    from factorcal.baselines_us import decompose_scaled, zphantom_plus_lsqr
    from factorcal.dataset import load_dataset as load

    est = zphantom_plus_lsqr(load(ds))
    R, t, spacing = decompose_scaled(np.asarray(PLUS_IMAGE_TO_PROBE[v]))
    T = est["T_probe_image"]
    assert np.max(np.abs(T[:3, 3] / MM - t)) < PLUS_LSQR_TOLERANCE["translation_mm"]
    assert np.degrees(np.linalg.norm(so3_log(R.T @ T[:3, :3]))) < \
        PLUS_LSQR_TOLERANCE["rotation_deg"]
    assert np.max(np.abs(est["pixel_spacing"] / MM / spacing - 1)) < \
        PLUS_LSQR_TOLERANCE["spacing_rel"]


def test_seed003_touch_validation_joint_against_sequential(tmp_path):
    """Seed 003's protocol on its twin: calibrated from the boards alone, the joint graph's
    held-out touching tips meet closer than seed 003's sequential recipe's, seed by seed, in
    linear and Z-rotation error; and the joint error is at the level its own sigma and the
    contact tolerance allow (a few tenths of a mm), far under seed 003's 2.76 mm."""
    from factorcal.validate import dual_robot_touch_comparison

    r = dual_robot_touch_comparison(range(2), tmp_path)
    for j, q in zip(r["per_seed"]["factorcal joint"], r["per_seed"]["seed 003 sequential (Tsai)"]):
        assert j["linear_mean"] < q["linear_mean"] and j["z_rotation_mean"] < q["z_rotation_mean"]
    assert r["mean"]["factorcal joint"]["linear_mean"] < 1.0


# --- held-out data against the calibration: chi-square tests ------------------------------------

#: Seeds of the Monte Carlo checks of the held-out tests and the NEES between blocks.
BLOCK_SEEDS = range(3)
#: A calibration moved by this many of its own marginal sigma must be called out.
MOVED_SIGMAS = 8.0


def _halves(tmp_path, seed, n=40, rig="zphantom_tracked"):
    from factorcal.split import split_blocks

    src = simulate(rig, tmp_path / f"{rig}_{seed}", seed=seed, n=n)
    return split_blocks(src, 2, tmp_path / f"{rig}_{seed}_blocks")


def test_consistency_equals_the_dense_formula_and_drops_outlier_rows():
    """The Woodbury form and its refit / offset split against the dense Gaussian:
    ``r^T (Sigma_n + J C J^T)^-1 r``, Sigma_n built from the held-out noise blocks; a gross
    outlier row is left out, i.e. the marginal of the other rows (the dense matrix less its
    rows and columns)."""
    import tempfile
    from pathlib import Path

    from factorcal.engine import Problem
    from factorcal.validate import _Estimates, _held_out_values, consistency

    with tempfile.TemporaryDirectory() as tmp:
        src = simulate("zphantom_tracked", Path(tmp) / "z", seed=SEED, n=12)
        ds = load_dataset(src)
        truth = truth_result(src / "truth.yaml")
    ds.observations[0].uv[7, 0] += 80.0  # one gross outlier row (2 residuals)
    problem = Problem(ds)
    values, lacking = _held_out_values(problem, _Estimates(truth, ds), truth)
    assert not lacking
    rng = np.random.default_rng(SEED)
    P = problem.n_params
    B = rng.normal(size=(P, P)) * np.r_[[1e-3] * 3, [1e-4] * 3, [1e-7] * 2][:, None]
    C = B @ B.T  # a calibration covariance with correlations
    c = consistency(problem, values, C)
    r, J, Jd, _ = problem.evaluate(values)
    M = len(r)
    _, Linv = problem.noise.whiten(np.zeros(M), np.eye(M), Jd)
    Sn = np.linalg.inv(Linv.T @ Linv)
    row = problem.groups[0].rows.tolist().index(7)  # the outlier's residuals
    keep = np.ones(M, bool)
    keep[problem.groups[0].offset + 2 * row + np.arange(2)] = False
    r, J, Sn = r[keep], J[keep], Sn[np.ix_(keep, keep)]
    assert c["outlier_rows"] == 1 and c["dof"] == M - 2
    assert c["chi2"] == pytest.approx(r @ np.linalg.solve(Sn + J @ C @ J.T, r), rel=1e-7)
    W = np.linalg.inv(Sn)
    H = J.T @ W @ J
    d = -np.linalg.solve(H, J.T @ W @ r)
    assert c["refit"]["chi2"] == pytest.approx((r + J @ d) @ W @ (r + J @ d), rel=1e-7)
    assert c["offset"]["chi2"] == pytest.approx(d @ np.linalg.solve(np.linalg.inv(H) + C, d),
                                                rel=1e-6)
    assert c["offset"]["dof"] == P and c["refit"]["dof"] == M - 2 - P


def test_held_out_block_of_the_same_cell_passes_and_another_cell_is_flagged(tmp_path):
    """Calibrated on the first half, tested on the second: over seeds every held-out chi2/dof
    sits in its band with no warning and the offset statistics (the calibration against the
    held-out data's own fit) add up to a chi-square of seeds x unknowns' dof. The same
    calibration on another seed's recording (another cell) is called out."""
    from factorcal.result import write_result
    from factorcal.solve import calibrate

    offsets, dofs, results = [], [], []
    for seed in BLOCK_SEEDS:
        b1, b2 = _halves(tmp_path, seed)
        sol = calibrate(b1)
        write_result(sol, tmp_path / f"r{seed}")
        results.append((tmp_path / f"r{seed}", b2))
        v = validate(tmp_path / f"r{seed}", b2, joint=(sol.problem.var_cols,
                                                       sol.joint_covariance))
        c = v["consistency"]
        assert v["warnings"] == [] and c["outlier_rows"] == 0
        lo, hi = c["band_per_dof"]
        assert lo < c["chi2_per_dof"] < hi
        assert c["chi2"] == pytest.approx(c["refit"]["chi2"] + c["offset"]["chi2"])
        offsets.append(c["offset"]["chi2"])
        dofs.append(c["offset"]["dof"])
    assert set(dofs) == {8}  # pose and two spacings
    lo, hi = chi2.ppf([BAND_TAIL, 1 - BAND_TAIL], sum(dofs))
    assert lo < sum(offsets) < hi
    # another cell: seed 0's calibration on seed 1's second half
    v = validate(results[0][0], results[1][1])
    assert v["consistency"]["outlier_share"] > 0.5
    assert any("beyond the outlier bound" in w and "another cell" in w for w in v["warnings"])
    assert yaml.safe_load(yaml.safe_dump(v))["warnings"] == v["warnings"]  # validation.yaml


def test_a_calibration_moved_by_a_few_sigma_is_flagged_by_the_offset_test(tmp_path):
    """The calibration moved by MOVED_SIGMAS of its own sigma along the image's x: no row is an
    outlier, but the offset test (the calibration against the held-out data's own fit) calls
    it out; unmoved, the same data pass."""
    from factorcal.result import write_result
    from factorcal.solve import calibrate

    b1, b2 = _halves(tmp_path, SEED)
    write_result(calibrate(b1), tmp_path / "r")
    res = load_result(tmp_path / "r")
    name = "T_probe_marker_image"
    sd = np.sqrt(np.diag(res["transforms"][name]["covariance"]))[3:]
    assert validate(res, b2)["warnings"] == []
    v = validate(_move(res, name, shift_mm=(MOVED_SIGMAS * sd[0], 0, 0)), b2)
    c = v["consistency"]
    assert c["outlier_share"] < 0.05
    assert c["offset"]["p"] < BAND_TAIL
    assert any(w.startswith("held-out data disagree with the calibration beyond its sigma")
               for w in v["warnings"])


# --- block validation: NEES between blocks ------------------------------------------------------


def test_nees_between_blocks_is_inside_its_band_over_seeds(tmp_path):
    """Halves and quarters of simulated recordings: the blocks' noise is independent, so the
    NEES between their calibrations (``nees_between``, what ``block_validation`` reports),
    pooled over seeds, is a chi-square of known dof; it must sit in its band, and with every
    sigma 2x too small (NEES 4x) it would not."""
    from factorcal.solve import calibrate
    from factorcal.split import split_blocks
    from factorcal.validate import nees_between

    pooled: dict = {}
    for seed in BLOCK_SEEDS:
        src = simulate("zphantom_tracked", tmp_path / f"z{seed}", seed=seed, n=32)
        for k in (2, 4):
            sols = [calibrate(b) for b in split_blocks(src, k, tmp_path / f"z{seed}_{k}")]
            for name in ("T_probe_marker_image", "pixel_spacing/us"):
                kind = sols[0].problem.variables[name].kind
                n = nees_between(kind, [s.values[name] for s in sols],
                                 [s.covariance[name] for s in sols])
                q, d = pooled.get(name, (0.0, 0))
                pooled[name] = (q + n["chi2"], d + n["dof"] * (k - 1))
    for name, (q, d) in pooled.items():
        lo, hi = chi2.ppf([BAND_TAIL, 1 - BAND_TAIL], d)
        assert lo < q < hi, (name, q / d)
        assert 4 * q > hi  # sigma 2x too small would be caught
    # the pose: 6 dof per pair of blocks, seeds x (1 + 3) independent comparisons
    assert pooled["T_probe_marker_image"][1] == 6 * 4 * len(BLOCK_SEEDS)


def test_nees_between_two_blocks_is_the_pairwise_formula():
    """For two blocks the pooled statistic equals (x_a - x_b)^T (C_a + C_b)^-1 (x_a - x_b)."""
    from factorcal.validate import nees_between

    rng = np.random.default_rng(SEED)
    A, B = rng.normal(size=(2, 3, 3))
    Ca, Cb = A @ A.T + np.eye(3), B @ B.T + np.eye(3)
    xa, xb = rng.normal(size=(2, 3))
    n = nees_between("point", [xa, xb], [Ca, Cb])
    e = xb - xa
    assert n["chi2"] == pytest.approx(e @ np.linalg.solve(Ca + Cb, e), rel=1e-12)
    assert n["mean"] == n["chi2"] and n["adjacent_pairs"] == [pytest.approx(n["chi2"])]
    # three blocks: the homogeneity chi-square about the weighted mean, (K - 1) d dof
    xc = rng.normal(size=3)
    n3 = nees_between("point", [xa, xb, xc], [Ca, Cb, Ca])
    W = [np.linalg.inv(C) for C in (Ca, Cb, Ca)]
    xs = [xa, xb, xc]
    mean = np.linalg.solve(sum(W), sum(w @ x for w, x in zip(W, xs)))
    q = sum((x - mean) @ w @ (x - mean) for w, x in zip(W, xs))
    assert n3["chi2"] == pytest.approx(q, rel=1e-12) and n3["mean"] == pytest.approx(q / 2)
    assert n3["band"] == pytest.approx(list(chi2.ppf([0.005, 0.995], 6) / 2))


def test_cli_validate_blocks_writes_its_document_and_warns_on_another_cell(tmp_path, capsys):
    from factorcal.cli import main

    src = simulate("zphantom_tracked", tmp_path / "z", seed=SEED, n=24)
    out = tmp_path / "blocks"
    assert main(["validate", str(src), "--blocks", "2,4", "--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert "| 2 | T_probe_marker_image | 6 |" in printed.out
    assert "| 4 | pixel_spacing/us | 2 |" in printed.out
    assert printed.out.strip().endswith(f"block validation: {out / 'block_validation.yaml'}")
    doc = yaml.safe_load((out / "block_validation.yaml").read_text())
    assert doc["format"] == "factorcal-block-validation/1" and doc["length_unit"] == "mm"
    assert [[c["held_out"] for c in sp["calibrations"]] for sp in doc["splits"]] == \
        [["2", "1"], ["2+3+4", "1+3+4", "1+2+4", "1+2+3"]]
    times = doc["splits"][1]["times"]
    assert all(times[j][1] < times[j + 1][0] for j in range(3))  # contiguous, in order
    for sp in doc["splits"]:
        assert set(sp["nees_between_blocks"]) == {"T_probe_marker_image", "pixel_spacing/us"}
        for c in sp["calibrations"]:
            assert c["metrics"]["us/zph"]["kind"] == "nwire" and c["consistency"]["dof"] > 0
    res = out / doc["splits"][0]["calibrations"][0]["result"]
    assert res.is_file()
    # that result on another seed's recording: exit 0, one warning line on stderr, and the
    # warning in validation.yaml
    other = simulate("zphantom_tracked", tmp_path / "other", seed=SEED + 1, n=24)
    assert main(["validate", str(res.parent), str(other), "--out", str(tmp_path / "v.yaml")]) \
        == 0
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert len(err) == 1 and "another cell" in err[0]
    v = yaml.safe_load((tmp_path / "v.yaml").read_text())
    assert len(v["warnings"]) == 1 and v["consistency"]["outlier_share"] > 0.5
    assert main(["validate", str(src), "--blocks", "1,2"]) == 2
    assert "--blocks: expected block counts K >= 2" in capsys.readouterr().err
    # --out is replaced whole: a folder of someone else's files is refused and kept; the
    # command's own previous folder is replaced
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep")
    assert main(["validate", str(src), "--blocks", "2", "--out", str(precious)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "notes.txt" in err[0] and f"{precious}: --out: expected" in err[0]
    assert [p.name for p in precious.iterdir()] == ["notes.txt"]
    assert main(["validate", str(src), "--blocks", "2", "--out", str(out), "--quiet"]) == 0
    # (a simulated recording needs no detection, so no detected/ copy)
    assert sorted(p.name for p in out.iterdir()) == ["block_validation.yaml", "k2"]
