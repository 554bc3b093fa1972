"""Depth-only dual-robot registration: ICP covariance, per-sample stream covariance, the rig."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import yaml

from factorcal import depth_icp
from factorcal.dataset import COV_COLUMNS, load_dataset
from factorcal.datasets import depth
from factorcal.datasets.rigs import simulate
from factorcal.errors import InputError
from factorcal.lie import compose, inverse, to_matrix
from factorcal.solve import calibrate

#: Monte Carlo draws of one pair of depth views (each a full registration).
MC_DRAWS = 12
#: Mean NEES / 6 of the ICP errors. For an exact covariance, 6 * MC_DRAWS = 72 degrees of
#: freedom put it in [0.55, 1.60] with probability 0.999; the registration of noise-free
#: clouds is itself off by ~0.3-1 sigma per axis (the two views sample the surfaces at
#: different points; measured), which adds up to ~0.4: upper bound 2.0.
NEES_BAND = (0.55, 2.0)
#: open3d's point-to-point information (scaled by inlier_rmse^2 / 3) is far too optimistic for
#: a point-to-plane registration: its mean NEES / 6 measured 15-120.
OPEN3D_NEES_ABOVE = 5.0
#: Recovered T_base1_base2 within this many of its reported sigma, per component.
RIG_SIGMAS = 4.0


def _pair(seed):
    rng = np.random.default_rng(seed)
    scene = depth.raycasting_scene(depth.scene_mesh(rng))
    K = depth.depth_intrinsics()
    (R1, c1), (R2, c2) = depth.camera_view(rng, 180.0), depth.camera_view(rng, 0.0)
    d1 = depth.render_depth(scene, K, depth.DEPTH_SIZE, R1, c1)
    d2 = depth.render_depth(scene, K, depth.DEPTH_SIZE, R2, c2)
    return rng, K, d1, d2, compose(*inverse(R1, c1), R2, c2)


def test_icp_covariance_matches_monte_carlo_scatter():
    rng, K, d1, d2, (R12, t12) = _pair(3)
    start = to_matrix(R12, t12)
    err, cov, cov_o3d = [], [], []
    for _ in range(MC_DRAWS):
        p1 = depth.depth_to_points(depth.noisy_depth(d1, rng), K)
        p2 = depth.depth_to_points(depth.noisy_depth(d2, rng), K)
        reg = depth_icp.register(p1, p2, start)
        err.append(depth_icp.pose_error(reg.R, reg.t, R12, t12))
        cov.append(reg.covariance)
        cov_o3d.append(reg.covariance_open3d)
    err = np.array(err)

    def nees(C):
        return float(np.mean(np.einsum("ni,ij,nj->n", err, np.linalg.inv(C), err))) / 6

    q = nees(np.mean(cov, axis=0))
    print(f"ICP mean NEES/6: {q:.2f} (open3d point-to-point: {nees(np.mean(cov_o3d, 0)):.1f})")
    assert NEES_BAND[0] < q < NEES_BAND[1]
    assert nees(np.mean(cov_o3d, axis=0)) > OPEN3D_NEES_ABOVE


def _rewrite_stream_with_cov(ds_dir, edge_index, cov_of_row, drop_sigma=True):
    """Give one stream per-sample covariance columns (file units) instead of its sigma."""
    doc = yaml.safe_load((ds_dir / "dataset.yaml").read_text())
    tr = doc["transforms"][edge_index]
    if drop_sigma:
        tr.pop("sigma", None)
    (ds_dir / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    path = ds_dir / tr["stream"]
    rows = list(csv.reader(path.open()))
    out = [rows[0] + list(COV_COLUMNS)]
    for k, row in enumerate(rows[1:]):
        C = cov_of_row(k)
        out.append(row + [repr(float(C[int(c[1]), int(c[2])])) for c in COV_COLUMNS])
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerows(out)
    return path


def test_diagonal_covariance_stream_equals_sigma_stream(tmp_path):
    a = simulate("tracker_robot", tmp_path / "a", seed=2)
    b = simulate("tracker_robot", tmp_path / "b", seed=2)
    doc = yaml.safe_load((b / "dataset.yaml").read_text())
    k = next(i for i, t in enumerate(doc["transforms"]) if t.get("stream") == "tracker_marker.csv")
    s = doc["transforms"][k]["sigma"]
    diag = np.array([math.radians(s["rotation_deg"])] * 3 + [s["translation"]] * 3) ** 2
    _rewrite_stream_with_cov(b, k, lambda _: np.diag(diag))
    st = load_dataset(b).edges[k].stream
    assert st.cov is not None and st.sigma_rotation == st.sigma_translation == 0.0
    sa, sb = calibrate(a), calibrate(b)
    for name, (R, t) in sa.values.items():
        np.testing.assert_allclose(sb.values[name][0], R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sb.values[name][1], t, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sb.covariance[name], sa.covariance[name], rtol=1e-9, atol=0)
    assert sb.chi2 == pytest.approx(sa.chi2, rel=1e-9)


@pytest.mark.parametrize("case", ["not_pd", "negative_variance", "partial", "with_sigma",
                                  "asymmetric"])
def test_bad_stream_covariance_is_refused(tmp_path, case):
    ds = simulate("tracker_robot", tmp_path / "d", seed=1)
    doc = yaml.safe_load((ds / "dataset.yaml").read_text())
    k = next(i for i, t in enumerate(doc["transforms"]) if t.get("stream") == "tracker_marker.csv")
    good = np.diag([1e-6] * 3 + [0.01] * 3)

    def cov(row):
        C = good.copy()
        if row == 4 and case == "not_pd":  # correlation 2 between rotation x and translation x
            C[0, 3] = C[3, 0] = 2 * math.sqrt(1e-6 * 0.01)
        if row == 4 and case == "negative_variance":
            C[2, 2] = -1e-6
        return C

    path = _rewrite_stream_with_cov(ds, k, cov, drop_sigma=case != "with_sigma")
    rows = list(csv.reader(path.open()))
    if case == "partial":  # drop c55
        rows = [r[:-1] for r in rows]
    if case == "asymmetric":  # a lower entry that disagrees with its upper twin
        rows[0].append("c10")
        for r in rows[1:]:
            r.append("1e-7")
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    with pytest.raises(InputError) as e:
        load_dataset(ds)
    where = {"not_pd": "line 6", "negative_variance": "c22", "partial": "c55",
             "with_sigma": "sigma", "asymmetric": "c10"}[case]
    assert where in str(e.value)


def test_dual_robot_depth_recovers_base(tmp_path):
    ds = simulate("dual_robot_depth", tmp_path / "d", seed=0, n=5)
    truth = yaml.safe_load((ds / "truth.yaml").read_text())
    assert truth["depth"]["pairs"] == 5
    M = np.array(truth["transforms"]["T_base1_base2"]["matrix"])
    sol = calibrate(ds)
    R, t = sol.values["T_base1_base2"]
    e = depth_icp.pose_error(R, t, M[:3, :3], M[:3, 3] * 1e-3)
    sigma = np.sqrt(np.diag(sol.covariance["T_base1_base2"]))
    print("T_base1_base2 error (deg, mm):", np.degrees(e[:3]).round(4), (e[3:] * 1e3).round(3),
          "sigma:", np.degrees(sigma[:3]).round(4), (sigma[3:] * 1e3).round(3))
    assert np.all(np.abs(e) < RIG_SIGMAS * sigma)
    # the measurement stream carries the registrations' full covariance
    st = next(x.stream for x in sol.problem.ds.edges if x.kind == "stream" and x.stream.cov
              is not None)
    assert st.cov.shape == (5, 6, 6) and np.abs(st.cov[:, 0, 1:]).max() > 0


def test_mixed_cell_board_tips_and_depth_in_one_graph(tmp_path):
    """Board views (hand-eyes and board pose unknown), touching tips and depth pairs: every
    unknown recovered within RIG_SIGMAS of its reported sigma, with no fit warning."""
    ds = simulate("dual_robot_depth", tmp_path / "m", seed=1, n=4, mixed=True, n_board=8,
                  n_touch=10)
    truth = yaml.safe_load((ds / "truth.yaml").read_text())
    sol = calibrate(ds)
    assert set(truth["transforms"]) == {"T_base1_base2", "T_base1_board", "T_flange1_camera1",
                                        "T_flange2_camera2"}
    for name, doc in truth["transforms"].items():
        M = np.array(doc["matrix"])
        e = depth_icp.pose_error(*sol.values[name], M[:3, :3], M[:3, 3] * 1e-3)
        sigma = np.sqrt(np.diag(sol.covariance[name]))
        assert np.all(np.abs(e) < RIG_SIGMAS * sigma), f"{name}: {e / sigma}"
    assert not sol.warnings
