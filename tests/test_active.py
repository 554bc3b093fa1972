"""Active calibration (factorcal.active, ``factorcal next``): candidates that would not see the
target are refused with the reason; the predicted measurements are the simulator's; the
information of candidates is the plan's and the solve's; the greedy batch accounts for what
it picked; the predicted sigma is what calibrate then reports and what the Monte Carlo scatter
shows; a warm-started Session equals a cold solve; the verdict's count of more poses holds."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.stats import chi2

from factorcal import active
from factorcal import plan as planning
from factorcal.cli import main
from factorcal.dataset import load_dataset
from factorcal.datasets.rigs import simulate
from factorcal.engine import Problem
from factorcal.errors import InputError
from factorcal.lie import compose, inverse
from factorcal.solve import calibrate

MM = 1e-3
#: pixel agreement of a prediction at the measured pose with the rig's noisy pixel (0.5 px
#: detection noise, 0.05 mm / 0.01 deg robot noise at a 150 mm lever: about 0.6 px, 1 sigma)
PIXEL_TOL = 3.0
SEEDS = 12


def _rig(tmp_path_factory, rig, **kw):
    d = simulate(rig, tmp_path_factory.mktemp(rig) / "ds", seed=1, **kw)
    ds = load_dataset(d)
    truth = active.truth_values(Problem(ds), yaml.safe_load((d / "truth.yaml").read_text()))
    return d, ds, truth


@pytest.fixture(scope="module")
def bxp(tmp_path_factory):
    return _rig(tmp_path_factory, "bxp", n=10)


def _moved_along_normal(R_bf, p_bf, T_fi, d):
    """T_base_flange moved so that the image plane moves by d along its own normal."""
    R_bi, p_bi = compose(R_bf, p_bf, *T_fi)
    return compose(*compose(R_bi, p_bi, np.eye(3), np.array([0.0, 0.0, d])), *inverse(*T_fi))


def test_prediction_is_the_rigs_measurement(bxp, tmp_path_factory):
    """At the recorded poses and the truth, the predicted pixels are the rig's (within its
    noise) and every pose sees its target: for a point fiducial and for a board."""
    _, ds, truth = bxp
    cell = active.Cell(ds)
    st = ds.edges[cell.driven[0]].stream
    pred = cell.predict(cell.driven[0], st.R, st.p, truth)
    # the rig puts the fiducial N(0, 0.5 mm) off the plane: seen where within the beam (1 mm)
    elevation = pred.rows[0]["elevation"]
    assert pred.seen.tolist() == (np.abs(elevation) <= 1e-3).tolist()
    assert pred.seen.sum() >= 8 and np.std(elevation) < 1e-3
    obs = ds.observations[0]
    assert np.abs(pred.rows[0]["uv"] - obs.uv[np.argsort(obs.t)]).max() < PIXEL_TOL
    _, ds2, truth2 = _rig(tmp_path_factory, "handeye", n=4)
    cell2 = active.Cell(ds2)
    st2 = ds2.edges[cell2.driven[0]].stream
    pred2 = cell2.predict(cell2.driven[0], st2.R, st2.p, truth2)
    assert pred2.seen.all()
    o = ds2.observations[0]
    order = np.lexsort((o.corner, o.t))
    assert np.abs(pred2.rows[0]["uv"].reshape(-1, 2) - o.uv[order]).max() < PIXEL_TOL


def test_candidates_that_would_not_see_the_target_are_refused(bxp, tmp_path_factory):
    _, ds, truth = bxp
    cell = active.Cell(ds)
    s = cell.driven[0]
    st = ds.edges[s].stream
    R0, p0 = st.R[0], st.p[0]
    off_R, off_p = _moved_along_normal(R0, p0, truth["T_flange_image"], 5 * MM)
    # 60 mm along the image's x (the 61 mm wide image): the fiducial leaves it
    R_bi, p_bi = compose(R0, p0, *truth["T_flange_image"])
    far_R, far_p = compose(R_bi, p_bi + R_bi[:, 0] * 0.06, *inverse(*truth["T_flange_image"]))
    pred = cell.predict(s, np.stack([R0, off_R, far_R]), np.stack([p0, off_p, far_p]), truth)
    assert pred.seen.tolist() == [True, False, False]
    assert pred.reasons[0] == []
    z0 = pred.rows[0]["elevation"][0]  # the plane moved 5 mm along its normal
    assert pred.rows[0]["elevation"][1] == pytest.approx(z0 - 5 * MM, abs=1e-9)
    assert pred.reasons[1] == [f"us/cross: the fiducial is {abs(z0 - 5 * MM) / MM:.1f} mm off "
                               "the image plane (the beam reaches 1.0 mm)"]
    assert pred.reasons[2][0].startswith("us/cross: the fiducial is outside the image (u, v = ")
    assert "image 640 x 480" in pred.reasons[2][0]
    # a board seen edge-on and a board pushed out of the image
    _, ds2, truth2 = _rig(tmp_path_factory, "handeye", n=4)
    cell2 = active.Cell(ds2)
    s2 = cell2.driven[0]
    st2 = ds2.edges[s2].stream
    R_bc, p_bc = compose(st2.R[0], st2.p[0], *truth2["T_flange_camera"])
    T_bb = truth2["T_base_board"]
    centre = T_bb[0] @ np.array([87.5, 62.5, 0.0]) * MM + T_bb[1]
    axis = T_bb[0][:, 0]  # turn 75 deg about the board's x axis through its centre
    from scipy.spatial.transform import Rotation
    Rt = Rotation.from_rotvec(axis * np.radians(75)).as_matrix()
    R_tilt, p_tilt = Rt @ R_bc, Rt @ (p_bc - centre) + centre
    shift = p_bc + R_bc[:, 0] * 0.3  # 30 cm sideways
    poses = [compose(R, p, *inverse(*truth2["T_flange_camera"]))
             for R, p in ((R_tilt, p_tilt), (R_bc, shift))]
    pred2 = cell2.predict(s2, np.stack([x[0] for x in poses]), np.stack([x[1] for x in poses]),
                          truth2)
    assert not pred2.seen.any()
    assert "off its normal" in pred2.reasons[0][0] or "outside the image" in pred2.reasons[0][0]
    assert "corners fall outside the image" in pred2.reasons[1][0]


def _image_moved(ds, truth, axis: int, metres: float):
    """The first driven stream's first pose, and that pose moved so that the image plane moves
    ``metres`` along its own axis ``axis`` (0: u, 2: the plane's normal): (cell, stream edge,
    stream, moved (R, p))."""
    cell = active.Cell(ds)
    s = cell.driven[0]
    st = ds.edges[s].stream
    T = truth["T_probe_marker_image"]
    R_ti, p_ti = compose(st.R[0], st.p[0], *T)
    return cell, s, st, compose(R_ti, p_ti + R_ti[:, axis] * metres, *inverse(*T))


def test_wire_and_sphere_refusals(tmp_path_factory):
    """The N-wires must cut the plane inside the frame; a sphere's circle must be big enough."""
    _, ds, truth = _rig(tmp_path_factory, "zphantom_tracked", n=8)
    cell, s, st, moved = _image_moved(ds, truth, 0, 0.03)  # 30 mm sideways
    pred = cell.predict(s, np.stack([st.R[0], moved[0]]), np.stack([st.p[0], moved[1]]), truth)
    assert pred.seen.tolist() == [True, False]
    assert "cuts the image plane outside the frame" in pred.reasons[1][0]
    _, ds2, truth2 = _rig(tmp_path_factory, "sphere_tracked", frames_per_motion=4)
    cell2, s2, _, out = _image_moved(ds2, truth2, 2, 0.0148)  # 14.8 mm off the centre
    pred2 = cell2.predict(s2, out[0][None], out[1][None], truth2)
    assert not pred2.seen[0]
    assert "a circle under 20% of its radius" in pred2.reasons[0][0]


@pytest.fixture(scope="module")
def bxp_solution(bxp):
    return calibrate(bxp[1])


def test_information_is_the_solves_and_the_plans(bxp_solution):
    """No candidate: the predicted covariance is the one calibrate reports; the plan's sweep:
    the covariance factorcal.plan predicts for it."""
    C = active.predicted_covariance(bxp_solution, [])
    J = bxp_solution.joint_covariance
    assert np.all(np.abs(C - J) <= 1e-8 * np.sqrt(np.outer(np.diag(J), np.diag(J))))
    p = planning.make_plan("crosswire", rate=3.0)
    pred = planning.predict(p, "robot")
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as tmp:
        truth, _ = planning.plan_dataset(p, "robot", 0.5, Path(tmp) / "ds")
        ds = load_dataset(Path(tmp) / "ds")
    layout = Problem(ds)
    cell = active.Cell(ds)
    s = cell.driven[0]
    st = ds.edges[s].stream
    poses = [active.Candidate(s, R, t) for R, t in zip(st.R, st.p)]
    pool = active.make_pool(cell, truth, layout.var_cols, layout.n_params, poses)
    N = np.einsum("kri,krj->ij", pool.F, pool.F)
    sl = layout.var_cols["T_flange_image"]
    C_active = np.linalg.inv(N)[sl, sl]
    scale = np.r_[np.ones(3), np.full(3, 1e-3)]
    C_plan = np.asarray(pred["unknowns"]["T_flange_image"]["covariance"]) * np.outer(scale, scale)
    assert len(pool) == pred["frames_seen"]
    # equal to 1e-6 of each element's scale (the plan's marginals come through GTSAM)
    assert np.all(np.abs(C_active - C_plan)
                  <= 1e-6 * np.sqrt(np.outer(np.diag(C_plan), np.diag(C_plan))))


def test_greedy_batch_accounts_for_the_poses_it_picked(bxp, bxp_solution):
    """The Woodbury gain is the objective's exact decrease; adding a pose lowers its own gain
    (the same pose twice gains less the second time); the batch's second pick is the best
    after the first, not the second best before it."""
    _, ds, _ = bxp
    sol = bxp_solution
    cell = active.Cell(ds)
    s = cell.driven[0]
    st = ds.edges[s].stream
    cands = active.candidates_around(cell, sol.values, s, st.R[-1], st.p[-1], 30, 0.03, 64)
    p = sol.problem
    pool = active.make_pool(cell, sol.values, p.var_cols, p.n_params, cands)
    N0 = active.data_information(sol)
    D = active.scales(p, sol.values)
    for criterion in ("A", "D"):
        d = active.Design(p, sol.values, N0, list(p.variables), D, criterion=criterion)
        g = d.gains(pool.F)
        k = int(np.argmax(g))
        before = d.objective()
        d.add(pool.F[k])
        assert before - d.objective() == pytest.approx(g[k], rel=1e-7)
        g2 = d.gains(pool.F)
        assert 0 < g2[k] < g[k]
    prop = active.propose(sol, cands, 2)
    d = active.Design(p, sol.values, N0, list(p.variables), D)
    g = d.gains(prop.pool.F)
    first = int(np.argmax(g))
    d.add(prop.pool.F[first])
    second = int(np.argmax(np.where(np.arange(len(g)) == first, -np.inf, d.gains(prop.pool.F))))
    assert [prop.pool.candidates[first], prop.pool.candidates[second]] == prop.poses
    twice = active.propose(sol, [prop.poses[0]] * 2, 2, repeat=True)
    assert twice.gains[1] < twice.gains[0]


def test_session_warm_start_equals_cold_solve(tmp_path_factory):
    """add + solve warm-started from the last solution gives the cold solve's estimate and
    covariance, in fewer LM iterations."""
    bc = active.bench_cell("bxp", 2, tmp_path_factory.mktemp("warm"))
    sim = bc.simulator(3)
    s = active.Session(active.empty_like(bc.template))
    s.add(sim.record(bc.fixed[:10]))
    s.solve()
    s.add(sim.record(bc.fixed[10:16]))
    warm = s.solve()
    cold = calibrate(s.dataset)
    for name, C in cold.covariance.items():
        sd = np.sqrt(np.diag(C))
        a, b = warm.values[name], cold.values[name]
        if isinstance(a, tuple):
            from factorcal.montecarlo import pose_error
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = b
            assert np.all(np.abs(pose_error(*a, M)) < 1e-4 * sd)
        else:
            assert np.all(np.abs(a - b) < 1e-4 * sd)
        assert np.allclose(warm.covariance[name], C, rtol=1e-4, atol=0)
    assert warm.iterations <= cold.iterations
    assert s.sigma() == active.solution_sigma(warm)


def test_prediction_matches_calibrate_and_the_monte_carlo_scatter(tmp_path_factory):
    """BXp, 6 starting poses and 10 that ``next`` proposes: calibrate's reported sigma on data
    recorded there is the predicted one, and over seeds the errors scatter as the predicted
    covariance says (mean NEES in its 99 % band)."""
    bc = active.bench_cell("bxp", 0, tmp_path_factory.mktemp("honest"))
    starter = active._evenly(bc.fixed, 6)
    s = active.Session(active.empty_like(bc.template), chosen=["T_flange_image"],
                       max_translation_mm=30, centre=bc.centre)
    s.add(bc.simulator(0).record(starter))
    s.solve()
    poses = s.next_poses(10)
    d = s.last_proposal.design
    sl = d.problem.var_cols["T_flange_image"]
    mc = active.monte_carlo(bc, starter + poses, d.C[sl, sl], SEEDS, 50)
    assert mc["runs"] == SEEDS
    assert 0.93 < mc["reported_over_predicted"] < 1.07
    lo, hi = chi2.ppf(0.005, 6 * SEEDS) / SEEDS, chi2.ppf(0.995, 6 * SEEDS) / SEEDS
    assert lo <= mc["nees_predicted"] <= hi, mc


def test_verdict_and_its_count_of_more_poses(bxp, bxp_solution, tmp_path_factory):
    sol = bxp_solution
    now = active.solution_sigma(sol)["T_flange_image"]
    v = active.verdict(sol, f"{2 * now['mm']}mm,{2 * now['deg']}deg", chosen=["T_flange_image"])
    assert v["met"] and v["more_poses"] == 0
    target = f"T_flange_image={now['mm'] / 2}mm"
    v = active.verdict(sol, target)
    assert not v["met"] and v["worst"]["unit"] == "mm"
    assert v["worst"]["ratio"] == pytest.approx(2.0)
    n = active.data_poses(sol.problem.ds)
    assert v["more_poses"] == 3 * n  # sigma as 1/sqrt(n): four times the poses
    # and so it turns out: the same rig with 4 n poses meets it (within its scatter)
    d = simulate("bxp", tmp_path_factory.mktemp("more") / "ds", seed=5, n=4 * n)
    more = active.solution_sigma(calibrate(d))["T_flange_image"]["mm"]
    assert more < 1.2 * now["mm"] / 2
    with pytest.raises(InputError, match="--target"):
        active.verdict(sol, "0.2furlong")
    with pytest.raises(InputError, match="unknowns of the dataset"):
        active.verdict(sol, "T_nowhere=0.2mm")
    with pytest.raises(InputError, match="a unit the chosen unknowns"):
        active.verdict(sol, "1px")


def test_next_command(bxp, tmp_path, capsys):
    d, ds, truth = bxp
    out = tmp_path / "next"
    assert main(["next", str(d), "--out", str(out), "--k", "3", "--target", "0.2mm,0.2deg",
                 "--for", "T_flange_image", "--quiet"]) == 0
    doc = yaml.safe_load((out / "next.yaml").read_text())
    assert [p["rank"] for p in doc["poses"]] == [1, 2, 3]
    assert doc["verdict"]["met"] is False and doc["verdict"]["more_poses"] > 0
    cell = active.Cell(ds)
    listed = active.read_poses(out / "robot.csv", cell, cell.driven[0])  # the stream format
    assert np.allclose([c.p / MM for c in listed], [p["translation"] for p in doc["poses"]],
                       atol=1e-5)
    assert doc["skipped_count"] == len(doc["skipped"]) == doc["candidates"] - doc["valid"]
    assert all(s["reason"].startswith("us/cross: ") for s in doc["skipped"])
    # given candidates: one seen, one 5 mm off the plane
    st = ds.edges[cell.driven[0]].stream
    off = _moved_along_normal(st.R[0], st.p[0], truth["T_flange_image"], 5 * MM)
    rows = ["t,x,y,z,qw,qx,qy,qz"]
    from scipy.spatial.transform import Rotation
    for k, (R, p) in enumerate(((st.R[0], st.p[0]), off)):
        q = Rotation.from_matrix(R).as_quat()
        rows.append(",".join(str(x) for x in (k, *(p / MM), q[3], q[0], q[1], q[2])))
    (tmp_path / "cands.csv").write_text("\n".join(rows) + "\n")
    out2 = tmp_path / "next2"
    assert main(["next", str(d), "--out", str(out2), "--candidates", str(tmp_path / "cands.csv"),
                 "--k", "2", "--quiet"]) == 0
    doc2 = yaml.safe_load((out2 / "next.yaml").read_text())
    assert doc2["valid"] == 1 and len(doc2["poses"]) == 1
    assert doc2["skipped"][0]["from"] == "cands.csv line 3"
    assert "off the image plane" in doc2["skipped"][0]["reason"]
    capsys.readouterr()
    assert main(["next", str(d), "--out", str(tmp_path / "bad"), "--target", "0.2furlong"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--target" in err[0]
    assert not (tmp_path / "bad").exists()


def test_calibrate_says_whether_a_target_is_met(tmp_path, capsys):
    """calibrate --target writes active.verdict into result.yaml and its summary: a target
    at twice the reported sigma is met; one at half of it is not, with the poses it needs
    (sigma as 1/sqrt(n): about 3x the recorded number more)."""
    from factorcal.cli import main

    d = simulate("bxp", tmp_path / "d", seed=0)
    assert main(["calibrate", str(d), "--out", str(tmp_path / "a"), "--quiet"]) == 0
    doc = yaml.safe_load((tmp_path / "a" / "result.yaml").read_text())
    s_mm = max(doc["transforms"]["T_flange_image"]["std_translation"])
    s_deg = max(doc["transforms"]["T_flange_image"]["std_rotation_deg"])
    for scale, met in ((2.0, True), (0.5, False)):
        out = tmp_path / f"t{scale}"
        target = f"T_flange_image={s_mm * scale:.4f}mm,{s_deg * scale:.4f}deg"
        assert main(["calibrate", str(d), "--out", str(out), "--target", target]) == 0
        v = yaml.safe_load((out / "result.yaml").read_text())["target"]
        assert v["met"] is met
        said = capsys.readouterr().out
        assert f"target {v['target']}: " + ("met" if met else "not met") in said
        if not met:
            n = 50  # the bxp rig's poses
            assert 2.5 * n <= v["more_poses"] <= 3.5 * n, v
    assert main(["calibrate", str(d), "--out", str(tmp_path / "bad"), "--target", "1 parsec"]) \
        == 2
    assert not (tmp_path / "bad").exists()
