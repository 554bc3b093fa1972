"""The US sphere factor, its dataset kind, and the comparison with seed 002's sphere method.

Factor: residual values against the geometry of a plane cutting a sphere, the whitened form
against the length-unit form, each analytic Jacobian against central differences (poses
perturbed with gtsam's own Expmap), the continuation beyond the poles, degenerate rows.
Dataset: the ``sphere`` target and its ``t,u,v,r`` observations, and the refusals.
Comparison: on the same simulated sphere_tracked data, the sphere factor against the circle
centre taken for the sphere centre (a US point), errors against the truth.

``python tests/test_us_sphere.py [SEEDS]`` prints the comparison table over SEEDS (16) seeds.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from factorcal.datasets.rigs import simulate, sphere_centre_as_point
from factorcal.dataset import load_dataset
from factorcal.errors import InputError
from factorcal.factors import us_sphere
from factorcal.solve import calibrate

SEEDS = (0, 1, 2)
N_ROWS = 16
POSE_DOF = 6
SPACING_M_PER_PX = np.array([1.5e-4, 1.6e-4])
SPHERE_RADIUS_M = 0.015
SIGMA_PX = 0.5
SIGMA_RADIUS_PX = 0.8

# Jacobian check as in test_factors.py: per column, relative to the column's size, with a floor
# relative to the row's block for columns that are tiny next to the rest.
JAC_RTOL = 1e-6
JAC_FLOOR_RTOL = 1e-9
FD_STEP_POSE = 1e-7  # rad / m: small next to the distance of the test rows from z_c
FD_STEP_POINT_M = 1e-7
FD_STEP_SPACING_REL = 1e-6
ZERO_RESIDUAL_ATOL_PX = 1e-8
# Comparison: seeds solved both ways in the test (the __main__ table uses more).
COMPARISON_SEEDS = 6
MM = 1e-3


def perturbed_poses(R, t, xi):
    R_out, t_out = np.empty_like(R), np.empty_like(t)
    for i in range(R.shape[0]):
        T = gtsam.Pose3(gtsam.Rot3(R[i]), t[i]).compose(gtsam.Pose3.Expmap(xi))
        R_out[i], t_out[i] = T.rotation().matrix(), T.translation()
    return R_out, t_out


def fd_pose_jacobian(f, R, t, step=FD_STEP_POSE):
    cols = []
    for k in range(POSE_DOF):
        xi = np.zeros(POSE_DOF)
        xi[k] = step
        cols.append((f(*perturbed_poses(R, t, xi)) - f(*perturbed_poses(R, t, -xi))) / (2 * step))
    return np.stack(cols, axis=-1)


def fd_jacobian(f, x, steps):
    steps = np.broadcast_to(np.asarray(steps, dtype=float), (x.shape[-1],))
    cols = []
    for k in range(x.shape[-1]):
        dx = np.zeros_like(x)
        dx[..., k] = steps[k]
        cols.append((f(x + dx) - f(x - dx)) / (2.0 * steps[k]))
    return np.stack(cols, axis=-1)


def assert_jacobian_close(J_analytic, J_fd, name):
    assert J_analytic.shape == J_fd.shape, name
    err = np.linalg.norm(J_analytic - J_fd, axis=1)
    col = np.linalg.norm(J_fd, axis=1)
    block = np.linalg.norm(J_fd, axis=(1, 2))[:, None]
    worst = np.max(err / np.maximum(col, 1e-300))
    assert np.all(err <= JAC_RTOL * col + JAC_FLOOR_RTOL * block), \
        f"{name}: worst column relative error {worst:.3e}"


def sphere_scene(seed: int, n: int = N_ROWS, z_range=(-0.9, 0.9)):
    """T_image_target, sphere centre in the target frame, and the exact circle (u, v, rho) each
    image shows; the centre's image z is drawn in z_range * R_s."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = rng.uniform(-0.1, 0.1, size=(n, 3))
    uv = rng.uniform([100, 100], [540, 380], size=(n, 2))
    z = rng.uniform(*z_range, size=n) * SPHERE_RADIUS_M
    q = np.column_stack([uv * SPACING_M_PER_PX, z])  # sphere centre, image frame
    p_target = np.einsum("nji,nj->ni", R, q - t)
    rho_px = np.sqrt(np.maximum(SPHERE_RADIUS_M**2 - z**2, 0.0)) / SPACING_M_PER_PX[0]
    return R, t, p_target, np.column_stack([uv, rho_px]), z


# ---------------------------------------------------------------------------------------------
# the factor
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", SEEDS)
def test_zero_at_the_true_circle_and_radius_offsets(seed):
    R, t, p, uvr, z = sphere_scene(seed)
    r, *_, valid, inside = us_sphere.residual(R, t, p, uvr, SPACING_M_PER_PX, SPHERE_RADIUS_M)
    assert valid.all() and inside.all()
    np.testing.assert_allclose(r, 0.0, atol=ZERO_RESIDUAL_ATOL_PX)
    # a circle measured 2 px too large reads -2 px; the centre's sign of z does not matter
    r, *_ = us_sphere.residual(R, t, p, uvr + [0.0, 0.0, 2.0], SPACING_M_PER_PX, SPHERE_RADIUS_M)
    np.testing.assert_allclose(r[:, 2], -2.0, atol=ZERO_RESIDUAL_ATOL_PX)
    mirrored = p - 2 * z[:, None] * R[:, 2, :]  # the centre reflected through the image plane
    r, *_ = us_sphere.residual(R, t, mirrored, uvr, SPACING_M_PER_PX, SPHERE_RADIUS_M)
    np.testing.assert_allclose(r, 0.0, atol=ZERO_RESIDUAL_ATOL_PX)


@pytest.mark.parametrize("seed", SEEDS)
def test_whitened_equals_length_unit_form(seed):
    R, t, p, uvr, _ = sphere_scene(seed)
    rng = np.random.default_rng(seed + 10)
    uvr = uvr + rng.normal(size=uvr.shape) * 3.0
    r, *_ = us_sphere.residual(R, t, p, uvr, SPACING_M_PER_PX, SPHERE_RADIUS_M)
    whitened = r / us_sphere.sigmas(SIGMA_PX, SIGMA_RADIUS_PX)
    q = np.einsum("nij,nj->ni", R, p) + t
    s_u, s_v = SPACING_M_PER_PX
    e = np.column_stack([s_u * uvr[:, 0] - q[:, 0], s_v * uvr[:, 1] - q[:, 1],
                         s_u * uvr[:, 2] - np.sqrt(SPHERE_RADIUS_M**2 - q[:, 2] ** 2)])
    sigma = np.array([SIGMA_PX * s_u, SIGMA_PX * s_v, SIGMA_RADIUS_PX * s_u])
    np.testing.assert_allclose(whitened, -e / sigma, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(us_sphere.sigmas(SIGMA_PX), [SIGMA_PX] * 3)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("z_range", [(-0.9, 0.9), (1.002, 1.3), (-1.3, -1.002)],
                         ids=["inside", "beyond+", "beyond-"])
def test_jacobians(seed, z_range):
    R, t, p, uvr, _ = sphere_scene(seed, z_range=z_range)
    s, Rs = SPACING_M_PER_PX, SPHERE_RADIUS_M
    _, J_pose, J_point, J_spacing, valid, inside = us_sphere.residual(R, t, p, uvr, s, Rs)
    assert valid.all() and inside.all() == (z_range[0] < 0 < z_range[1])
    assert_jacobian_close(
        J_pose, fd_pose_jacobian(lambda R_, t_: us_sphere.residual(R_, t_, p, uvr, s, Rs)[0],
                                 R, t), "J_pose")
    assert_jacobian_close(
        J_point, fd_jacobian(lambda p_: us_sphere.residual(R, t, p_, uvr, s, Rs)[0], p,
                             FD_STEP_POINT_M), "J_point")
    assert_jacobian_close(
        J_spacing, fd_jacobian(lambda s_: us_sphere.residual(R, t, p, uvr, s_, Rs)[0], s,
                               FD_STEP_SPACING_REL * s), "J_spacing")


def test_beyond_the_poles_continues_smoothly_and_points_back():
    Rs = SPHERE_RADIUS_M
    f_c = us_sphere.POLE_RADIUS_FRACTION * Rs
    z_c = np.sqrt(Rs**2 - f_c**2)
    eps = 1e-12
    f, df, inside = us_sphere.cut_radius(np.array([z_c - eps, z_c + eps, -z_c - eps]), Rs)
    assert inside.tolist() == [True, False, False]
    np.testing.assert_allclose(f[0], f[1], rtol=1e-6)  # continuous value ...
    np.testing.assert_allclose(df[0], df[1], rtol=1e-6)  # ... and slope at z_c
    np.testing.assert_allclose(df[2], -df[1], rtol=1e-12)  # even in z
    # past the pole the predicted circle keeps shrinking: the residual of a seen circle grows
    # with the distance and its slope never vanishes, so a step back lowers the cost
    z = np.linspace(1.0, 2.0, 50) * Rs
    f, df, _ = us_sphere.cut_radius(z, Rs)
    assert np.all(np.diff(f) < 0) and np.all(df < 0) and np.all(np.isfinite(f))
    assert f[-1] < 0


def test_degenerate_rows():
    R, t, p, uvr, _ = sphere_scene(0)
    uvr = uvr.copy()
    uvr[5, 2] = np.nan
    r, Jp, Jx, Js, valid, inside = us_sphere.residual(R, t, p, uvr, SPACING_M_PER_PX,
                                                      SPHERE_RADIUS_M)
    assert not valid[5] and not inside[5] and valid.sum() == N_ROWS - 1
    np.testing.assert_array_equal(r[5], us_sphere.DEGENERATE_RESIDUAL)
    assert all(np.all(J[5] == 0) for J in (Jp, Jx, Js)) and np.all(np.isfinite(r))
    for bad in ([0.0, 1e-4], [1e-4, -1e-4], [np.inf, 1e-4]):
        out = us_sphere.residual(R, t, p, uvr, np.array(bad), SPHERE_RADIUS_M)
        assert not out[4].any()
        np.testing.assert_array_equal(out[0], np.broadcast_to(us_sphere.DEGENERATE_RESIDUAL,
                                                              (N_ROWS, 3)))
    with pytest.raises(ValueError):
        us_sphere.residual(R, t, p, uvr, SPACING_M_PER_PX, 0.0)


# ---------------------------------------------------------------------------------------------
# the dataset kind
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sphere_dataset(tmp_path_factory):
    return simulate("sphere_tracked", tmp_path_factory.mktemp("sphere"), seed=0)


def _variant(src: Path, dst: Path, edit=None, csv_edit=None) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    doc = yaml.safe_load((src / "dataset.yaml").read_text())
    if edit:
        edit(doc)
    (dst / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    if csv_edit:
        lines = (src / "us_spheres.csv").read_text().splitlines()
        (dst / "us_spheres.csv").write_text("\n".join(csv_edit(lines)) + "\n")
    return dst


def test_loader_reads_sphere_target_and_circles(sphere_dataset, tmp_path):
    ds = load_dataset(sphere_dataset)
    target, obs = ds.targets["sphere"], ds.observations[0]
    assert target.kind == "sphere" and target.radius == pytest.approx(15.0 * MM)
    assert target.position is None and obs.kind == "us_sphere"
    raw = np.loadtxt(sphere_dataset / "us_spheres.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(obs.radius_px, raw[:, 3])
    assert obs.sigma_radius_px == obs.sigma_px  # the default
    # a quality column is ignored, sigma_radius_px and a known position are read (mm -> m)

    def edit(doc):
        doc["observations"][0]["sigma_radius_px"] = 1.5
        doc["targets"]["sphere"]["position"] = [20.0, 25.0, -35.0]

    d = _variant(sphere_dataset, tmp_path / "v", edit,
                 lambda ls: [ls[0] + ",quality"] + [x + ",0.9" for x in ls[1:]])
    ds2 = load_dataset(d)
    assert ds2.observations[0].sigma_radius_px == 1.5
    np.testing.assert_allclose(ds2.targets["sphere"].position, [0.020, 0.025, -0.035])
    np.testing.assert_array_equal(ds2.observations[0].radius_px, raw[:, 3])


@pytest.mark.parametrize("case", ["no_radius", "negative_radius", "elevation_key", "zero_r",
                                  "no_r_column", "circle_too_big"])
def test_loader_refuses(sphere_dataset, tmp_path, case):
    edit = csv_edit = None
    field = None
    if case == "no_radius":
        def edit(doc):
            del doc["targets"]["sphere"]["radius"]
        field = "targets.sphere.radius"
    elif case == "negative_radius":
        def edit(doc):
            doc["targets"]["sphere"]["radius"] = -15
        field = "targets.sphere.radius"
    elif case == "elevation_key":  # no beam-width term in the sphere model
        def edit(doc):
            doc["observations"][0]["sigma_elevation"] = 1.0
        field = "observations[0].sigma_elevation"
    elif case == "zero_r":
        def csv_edit(ls):
            return ls[:3] + [",".join(ls[3].split(",")[:3] + ["0"])] + ls[4:]
        field = "line 4, column r"
    elif case == "no_r_column":
        def csv_edit(ls):
            return [",".join(x.split(",")[:3]) for x in ls]
        field = "line 1, column r"
    else:  # with the spacing known, a circle of 2x the sphere's radius
        def edit(doc):
            doc["sensors"]["us"]["pixel_spacing"] = [0.095, 0.105]

        def csv_edit(ls):
            c = ls[2].split(",")
            return ls[:2] + [",".join(c[:3] + [f"{2 * 15.0 / 0.095:.1f}"])] + ls[3:]
        field = "line 3, column r"
    d = _variant(sphere_dataset, tmp_path / case, edit, csv_edit)
    with pytest.raises(InputError) as err:
        load_dataset(d)
    assert err.value.field == field, str(err.value)


# ---------------------------------------------------------------------------------------------
# seed 002's method on the same data
# ---------------------------------------------------------------------------------------------

def probe_error(solution, truth) -> tuple[float, float]:
    """Rotation (deg) and translation (mm) error of T_probe_marker_image against the truth."""
    M = np.asarray(truth["transforms"]["T_probe_marker_image"]["matrix"], float)
    R, t = solution.values["T_probe_marker_image"]
    d = gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(R), t).between(
        gtsam.Pose3(gtsam.Rot3(M[:3, :3]), M[:3, 3] * MM)))
    return float(np.degrees(np.linalg.norm(d[:3]))), float(np.linalg.norm(t / MM - M[:3, 3]))


def compare(seeds, workdir: Path) -> dict:
    """RMS over the seeds of (rotation deg, translation mm) of T_probe_marker_image for the
    sphere factor and for the circle centre taken as the sphere centre (seed 002)."""
    errors = {"sphere": [], "centre_as_point": []}
    for seed in seeds:
        d = simulate("sphere_tracked", workdir / f"sphere_{seed}", seed=seed)
        truth = yaml.safe_load((d / "truth.yaml").read_text())
        errors["sphere"].append(probe_error(calibrate(d), truth))
        p = sphere_centre_as_point(d, workdir / f"point_{seed}")
        errors["centre_as_point"].append(probe_error(calibrate(p), truth))
    return {k: np.sqrt(np.mean(np.square(v), axis=0)) for k, v in errors.items()}


def test_centre_as_point_dataset_is_the_same_data(sphere_dataset, tmp_path):
    p = load_dataset(sphere_centre_as_point(sphere_dataset, tmp_path / "p"))
    s = load_dataset(sphere_dataset)
    assert p.targets["sphere"].kind == "point" and p.observations[0].kind == "us_point"
    np.testing.assert_array_equal(p.observations[0].uv, s.observations[0].uv)
    np.testing.assert_array_equal(p.observations[0].t, s.observations[0].t)
    assert [e.name for e in p.edges] == [e.name for e in s.edges]


def test_sphere_factor_beats_centre_as_point(tmp_path):
    """Same data: modelling the cut circle recovers T_probe_marker_image better, in rotation
    and in translation, than taking the circle centre for the sphere centre."""
    rms = compare(range(COMPARISON_SEEDS), tmp_path)
    print(f"\nRMS over {COMPARISON_SEEDS} seeds (rotation deg, translation mm): {rms}")
    assert np.all(rms["sphere"] < rms["centre_as_point"]), rms


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 16
    with tempfile.TemporaryDirectory() as td:
        rms = compare(range(n), Path(td))
    print(f"sphere_tracked, {n} seeds, T_probe_marker_image, RMS error against the truth")
    print("| method | rotation (deg) | translation (mm) |\n|---|---|---|")
    for k, (rot, tr) in rms.items():
        print(f"| {k} | {rot:.3f} | {tr:.3f} |")
