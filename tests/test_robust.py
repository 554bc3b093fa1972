"""Reliability: gross outliers survived and named, order-independent output, fits that do not
match the stated noise called out, results never half-written."""

from __future__ import annotations

import csv
import os

import numpy as np
import pytest
import yaml

from factorcal.datasets.rigs import RIGS, simulate
from factorcal.montecarlo import variable_error
from factorcal.result import dump_yaml, result_document, write_atomic, write_result
from factorcal.solve import calibrate

OUTLIER_FRACTION = 0.20  # the 15-20 %, at its hard end
OUTLIER_SEEDS = 6
#: With gross outliers the error may grow at most this much over the clean error (RMS over
#: seeds, translation and rotation separately).
MAX_ERROR_RATIO = 1.5
#: Of the injected outliers at least this share is listed; of the listed rows at most this
#: share is not an injected outlier.
MIN_OUTLIER_RECALL = 0.95
MAX_FALSE_FLAG_SHARE = 0.02


def _rms(errors):
    e = np.asarray(errors)
    return (np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, axis=1))),
            np.sqrt(np.mean(np.sum(e[:, :3] ** 2, axis=1))))


@pytest.mark.parametrize("rig", sorted(RIGS))
def test_gross_outliers_cost_at_most_half_again_the_clean_error(tmp_path, rig):
    errors = {"clean": {}, "outliers": {}}
    for seed in range(OUTLIER_SEEDS):
        for case, fraction in (("clean", 0.0), ("outliers", OUTLIER_FRACTION)):
            d = tmp_path / f"{case}_{seed}"
            simulate(rig, d, seed=seed, outliers=fraction)
            sol = calibrate(d)
            truth = yaml.safe_load((d / "truth.yaml").read_text())
            for v in sol.problem.variables.values():
                if v.kind in ("pose", "intrinsics"):
                    errors[case].setdefault(v.name, []).append(variable_error(sol, v, truth))
    for name, clean in errors["clean"].items():
        if name.startswith("intrinsics/"):  # fx, fy, cx, cy in px, as one 4-vector
            rms = [np.sqrt(np.mean(np.sum(np.square(errors[c][name])[:, :4], axis=1)))
                   for c in ("clean", "outliers")]
            assert rms[1] <= MAX_ERROR_RATIO * rms[0], f"{rig} {name}: x{rms[1] / rms[0]:.2f}"
            continue
        (t_clean, r_clean), (t_out, r_out) = _rms(clean), _rms(errors["outliers"][name])
        assert t_out <= MAX_ERROR_RATIO * t_clean, f"{rig} {name}: x{t_out / t_clean:.2f} trans"
        assert r_out <= MAX_ERROR_RATIO * r_clean, f"{rig} {name}: x{r_out / r_clean:.2f} rot"


@pytest.mark.parametrize("rig", ["zphantom_tracked", "handeye", "tracker_robot"])
def test_outliers_are_listed_by_line_and_time(tmp_path, rig):
    simulate(rig, tmp_path, seed=1, outliers=OUTLIER_FRACTION)
    truth = yaml.safe_load((tmp_path / "truth.yaml").read_text())["outliers"]
    doc = result_document(calibrate(tmp_path))
    [(file, bad_lines)] = truth.items()
    listed = [o for o in doc["outliers"] if o["file"] == file or o["file"].startswith("transf")]
    if "line" in (listed[0] if listed else {}):
        flagged = {o["line"] for o in listed}
        bad = set(bad_lines)
    else:  # a stream's outliers: pose loops, listed by time
        rows = list(csv.reader(open(tmp_path / file)))
        bad = {round(float(rows[k - 1][0]), 6) for k in bad_lines}
        flagged = {round(o["t"], 6) for o in listed}
    # an observation file's rows: every injected outlier row is named (lines of its corners or
    # wire points); the stream case: every corrupted sample time
    recall = len(flagged & bad) / len(bad)
    false_share = len(flagged - bad) / max(len(flagged), 1)
    assert recall >= MIN_OUTLIER_RECALL, (rig, recall)
    assert false_share <= MAX_FALSE_FLAG_SHARE, (rig, false_share)
    assert any("outliers" in w for w in doc["warnings"])


def _shuffle_csv(path, rng):
    rows = list(csv.reader(open(path)))
    body = rows[1:]
    order = rng.permutation(len(body))
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(rows[0])
        w.writerows(body[k] for k in order)


@pytest.mark.parametrize("rig", ["robotic_us", "handeye"])
def test_same_input_in_any_row_order_gives_the_same_bytes(tmp_path, rig):
    a, b = tmp_path / "a", tmp_path / "b"
    simulate(rig, a, seed=2, outliers=0.1)
    simulate(rig, b, seed=2, outliers=0.1)
    rng = np.random.default_rng(0)
    for f in b.glob("*.csv"):
        _shuffle_csv(f, rng)
    assert (a / "robot.csv").read_bytes() != (b / "robot.csv").read_bytes()
    ra = dump_yaml(result_document(calibrate(a)))
    rb = dump_yaml(result_document(calibrate(b)))
    # line numbers of listed outliers follow the file; everything else must be identical
    strip = lambda text: "\n".join(x for x in text.splitlines() if "line:" not in x)  # noqa: E731
    assert strip(ra) == strip(rb)
    assert dump_yaml(result_document(calibrate(a))) == ra  # and run to run


def _edit_yaml(path, edit):
    doc = yaml.safe_load(path.read_text())
    edit(doc)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


@pytest.mark.parametrize(
    "edit, says",
    [
        (lambda d: d["observations"][0].update(sigma_px=0.1), "too small"),
        (lambda d: d["observations"][0].update(sigma_px=3.0), "too large"),
        # a phantom built 3 % larger than its drawing
        (lambda d: d["targets"]["zph"].update(
            wires=(np.asarray(d["targets"]["zph"]["wires"]) * 1.03).tolist()), "geometry"),
    ],
)
def test_fit_inconsistent_with_stated_noise_names_the_group(tmp_path, edit, says):
    simulate("zphantom_tracked", tmp_path, seed=3)
    _edit_yaml(tmp_path / "dataset.yaml", edit)
    warnings = calibrate(tmp_path).warnings
    assert any(w.startswith("noise of us/zph") and says in w for w in warnings), warnings


def test_consistent_fit_has_no_warning(tmp_path):
    simulate("zphantom_tracked", tmp_path, seed=3)
    assert calibrate(tmp_path).warnings == []


def test_interrupted_write_leaves_the_previous_result(tmp_path, monkeypatch):
    simulate("bxp", tmp_path / "ds", seed=0)
    sol = calibrate(tmp_path / "ds")
    out = tmp_path / "out"
    path = write_result(sol, out)
    before = path.read_bytes()

    def interrupted(src, dst):
        raise KeyboardInterrupt  # the user pressed Ctrl-C just before the rename

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_atomic(path, "half a result")
    assert path.read_bytes() == before
    assert [p.name for p in out.iterdir()] == ["result.yaml"]


def test_chi2_from_incomplete_gamma_equals_scipy_stats():
    """factorcal.distributions (imported instead of scipy.stats, whose import is two thirds of
    the CLI's start) gives scipy.stats.chi2's tails and quantiles, and the normal density."""
    from scipy import stats

    from factorcal.distributions import chi2, mean_chi2_band, normal_pdf

    x = np.array([1e-6, 0.1, 0.5, 1.0, 3.0, 10.0, 40.0, 150.0])
    q = np.array([1e-12, 1e-6, 0.001, 0.05, 0.5, 0.95, 0.999])
    for k in (1, 2, 3, 6, 17, 600):
        np.testing.assert_allclose(chi2.cdf(x, k), stats.chi2.cdf(x, k), rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(chi2.sf(x, k), stats.chi2.sf(x, k), rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(chi2.ppf(q, k), stats.chi2.ppf(q, k), rtol=1e-12)
        np.testing.assert_allclose(chi2.isf(q, k), stats.chi2.isf(q, k), rtol=1e-12)
    np.testing.assert_allclose(normal_pdf(x - 3.0), stats.norm.pdf(x - 3.0), rtol=1e-14)
    # the band of a mean of chi^2 variables (NEES over runs, chi^2 / dof): scipy's quantiles
    for d, n, p in ((6, 16, 0.99), (1, 250.5, 0.998), (3, 1, 0.95)):
        lo, hi = mean_chi2_band(d, n, p)
        np.testing.assert_allclose([lo, hi], stats.chi2.ppf([(1 - p) / 2, (1 + p) / 2], d * n) / n,
                                   rtol=1e-12)
