"""The HTML/Markdown report: self-contained, its numbers are the result's, its pixel-error map
agrees with a Monte Carlo of the pose covariance, and it works from result.yaml alone."""

from __future__ import annotations

import base64
import math
import re
import os
import subprocess
import sys
from html.parser import HTMLParser

import cv2
import gtsam
import numpy as np
import pytest
import yaml

from factorcal.datasets.rigs import simulate
from factorcal.report_html import (
    DEFAULT_IMAGE_SIZE, Z95, annotated_points, correlation, fmt_std, pixel_error_sigma,
    pixel_point_covariance, probe_calibrations, write_report,
)
from factorcal.report import (
    RESIDUALS_FILE, VALIDATION_FILE, held_out_residuals, read_residual_rows, validation_metrics,
    write_diagnostics,
)
from factorcal.report_html import sample_rms, validation_tables
from factorcal.result import write_result
from factorcal.solve import calibrate

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
CASES = {  # name: (rig, outlier fraction)
    "robotic_us": ("robotic_us", 0.0),
    "dual_robot": ("dual_robot", 0.0),
    "outliers": ("robotic_us", 0.2),
    "handeye": ("handeye", 0.0),  # has warnings (weak distortion terms)
}


class _Page(HTMLParser):
    """Images, elements with data-value, the position of ids and every src/href attribute."""

    def __init__(self):
        super().__init__()
        self.imgs: list[str] = []
        self.links: list[tuple[str, str, str]] = []
        self.id_pos: dict[str, int] = {}
        self.first_img_pos: int | None = None
        self.stack: list[dict] = []      # open td/span elements
        self.rows: list[dict] = []       # unknowns table rows
        self.row: dict | None = None
        self.in_table: str | None = None
        self.probe: list[dict] = []      # probe-summary spans
        self.pixel_error: list[dict] = []
        self.residual_rows: list[list[str]] = []
        self.outlier_rows = 0
        self.text_by_id: dict[str, str] = {}
        self._id_text: list[str] = []
        self._cells: list[str] | None = None
        self.pos = 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.pos += 1
        for k in ("src", "href"):
            if k in a:
                self.links.append((tag, k, a[k]))
        if tag in ("script", "link", "iframe", "object", "embed"):
            self.links.append((tag, "tag", ""))
        if "id" in a:
            self.id_pos[a["id"]] = self.pos
            self._id_text = [a["id"], ""]
        if tag == "img":
            self.imgs.append(a.get("src", ""))
            if self.first_img_pos is None:
                self.first_img_pos = self.pos
        if tag == "table":
            self.in_table = a.get("id") or a.get("class")
        if tag == "tr" and self.in_table == "unknowns":
            self.row = {"unknown": a.get("data-unknown"), "param": a.get("data-param")}
        if tag == "tr" and self.in_table in ("residuals",):
            self._cells = []
        if tag == "tr" and self.in_table == "outliers":
            self.outlier_rows += 1
        if tag in ("td", "span") and self.row is not None and a.get("class") in (
                "est", "std", "lo", "hi"):
            self.stack.append({"key": a["class"], "value": a.get("data-value"), "text": ""})
        elif tag == "span" and a.get("class") in ("probe-std-t", "probe-std-r"):
            self.stack.append({"key": a["class"], "value": a.get("data-value"), "text": ""})
        elif tag == "td" and self.in_table == "pixel-error" and "data-value" in a:
            self.stack.append({"key": "pixel", "value": a["data-value"], "text": ""})
        elif tag == "td" and self._cells is not None:
            self.stack.append({"key": "cell", "text": ""})

    def handle_endtag(self, tag):
        if tag in ("td", "span") and self.stack:
            el = self.stack.pop()
            if el["key"] in ("est", "std", "lo", "hi"):
                self.row[el["key"]] = el
            elif el["key"].startswith("probe"):
                self.probe.append(el)
            elif el["key"] == "pixel":
                self.pixel_error.append(el)
            elif el["key"] == "cell":
                self._cells.append(el["text"])
        if tag == "tr":
            if self.row is not None and "std" in self.row:
                self.rows.append(self.row)
            self.row = None
            if self._cells:
                self.residual_rows.append(self._cells)
            self._cells = None
        if tag == "table":
            self.in_table = None

    def handle_data(self, data):
        if self.stack:
            self.stack[-1]["text"] += data
        if self._id_text:
            self.text_by_id[self._id_text[0]] = self.text_by_id.get(self._id_text[0], "") + data


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    out = {}
    for name, (rig, frac) in CASES.items():
        base = tmp_path_factory.mktemp(name)
        d = simulate(rig, base / "data", seed=0, outliers=frac)
        res = base / "out"
        sol = calibrate(d)
        write_result(sol, res)
        write_diagnostics(sol, res)
        html_path, md_path = write_report(res)
        page = _Page()
        page.feed(html_path.read_text())
        doc = yaml.safe_load((res / "result.yaml").read_text())
        out[name] = {"dir": res, "html": html_path, "md": md_path, "page": page, "doc": doc,
                     "data": d, "solution": sol}
    return out


def test_paths_and_no_temporary_files(reports):
    for r in reports.values():
        assert r["html"] == r["dir"] / "report.html" and r["html"].is_file()
        assert r["md"] == r["dir"] / "report.md" and r["md"].is_file()
        assert not [p for p in r["dir"].iterdir() if p.name.endswith(".tmp")]


def test_every_image_is_an_embedded_png_and_nothing_is_external(reports):
    for name, r in reports.items():
        page = r["page"]
        # one correlation map per transform, the whitened-RMS bars, a pixel map per probe, a
        # histogram and a plot over time per observation
        n_expected = len(r["doc"]["transforms"]) + 1 + len(probe_calibrations(r["doc"])) \
            + (1 if r["doc"]["outliers"] else 0) + 2 * len(r["doc"]["residuals"])
        assert len(page.imgs) == n_expected, name
        for src in page.imgs:
            prefix = "data:image/png;base64,"
            assert src.startswith(prefix)
            png = base64.b64decode(src[len(prefix):], validate=True)
            assert png[:8] == PNG_SIGNATURE
            img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
            assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
            assert img.std() > 5  # not a blank canvas
        for tag, attr, value in page.links:
            assert tag == "img" and value.startswith("data:"), (name, tag, attr, value)


def _close(text: str, value: float, rel=1e-2):
    return math.isclose(float(text), value, rel_tol=rel, abs_tol=1e-12)


def test_top_table_equals_the_result(reports):
    for name, r in reports.items():
        doc, rows = r["doc"], {(x["unknown"], x["param"]): x for x in r["page"].rows}
        for tname, t in doc["transforms"].items():
            for k, ax in enumerate("xyz"):
                row = rows[(tname, f"t{ax}")]
                est, std = t["translation"][k], t["std_translation"][k]
                assert float(row["est"]["value"]) == est and float(row["std"]["value"]) == std
                assert _close(row["std"]["text"], std)
                # the estimate is shown to a hundredth of its sigma
                assert abs(float(row["est"]["text"]) - est) <= 0.01 * std
                assert math.isclose(float(row["lo"]["value"]), est - Z95 * std)
                assert math.isclose(float(row["hi"]["value"]), est + Z95 * std)
                row = rows[(tname, f"r{ax}")]
                sr = t["std_rotation_deg"][k]
                assert float(row["std"]["value"]) == sr and _close(row["std"]["text"], sr)
                assert math.isclose(float(row["hi"]["value"]), Z95 * sr)
        for sname, s in (doc.get("pixel_spacing") or {}).items():
            for k, ax in enumerate("uv"):
                row = rows[(f"pixel_spacing/{sname}", f"s_{ax}")]
                assert float(row["est"]["value"]) == s["value"][k]
                assert float(row["std"]["value"]) == s["std"][k]
        for cname, c in (doc.get("intrinsics") or {}).items():
            for p in ("fx", "fy", "cx", "cy"):
                row = rows[(f"intrinsics/{cname}", p)]
                assert float(row["est"]["value"]) == c[p]
                assert float(row["std"]["value"]) == c["std"][p]


def test_probe_sigma_is_at_the_top(reports):
    for name in ("robotic_us", "outliers"):
        r = reports[name]
        page, doc = r["page"], r["doc"]
        probes = probe_calibrations(doc)
        assert [p[0] for p in probes] == ["T_probe_marker_image"]
        t = doc["transforms"]["T_probe_marker_image"]
        got_t = [float(e["value"]) for e in page.probe if e["key"] == "probe-std-t"]
        got_r = [float(e["value"]) for e in page.probe if e["key"] == "probe-std-r"]
        assert got_t == t["std_translation"] and got_r == t["std_rotation_deg"]
        texts = [e["text"] for e in page.probe]
        assert texts == [fmt_std(x) for x in t["std_translation"] + t["std_rotation_deg"]]
        # first thing on the page: before the warnings, the table of unknowns and any figure
        assert page.id_pos["probe-summary"] < page.id_pos["warnings"] < page.id_pos["unknowns"]
        assert page.id_pos["probe-summary"] < page.first_img_pos
    assert "probe-summary" not in reports["dual_robot"]["page"].id_pos


def test_pixel_error_table_and_default_image_size(reports, tmp_path):
    r = reports["robotic_us"]
    doc = r["doc"]
    t, s = doc["transforms"]["T_probe_marker_image"], doc["pixel_spacing"]["us"]
    assert s["image_size"] == [640, 480]  # the rig's frame grabber size, from the dataset
    expected = [pixel_error_sigma(t["matrix"], t["covariance"], s["value"], s["std"], u, v)
                for u, v in annotated_points(DEFAULT_IMAGE_SIZE).values()]
    got = [float(e["value"]) for e in r["page"].pixel_error]
    assert np.allclose(got, expected, rtol=1e-12)
    # at pixel (0, 0) the error is the translation's: |std_translation| (parent axes)
    assert math.isclose(got[0], float(np.linalg.norm(t["std_translation"])), rel_tol=1e-6)
    assert "640x480 px (image_size from the result)" in r["html"].read_text()
    # the same result without an image size: the default is used and said so
    bare = tmp_path / "bare"
    bare.mkdir()
    doc0 = yaml.safe_load((r["dir"] / "result.yaml").read_text())
    del doc0["pixel_spacing"]["us"]["image_size"]
    (bare / "result.yaml").write_text(yaml.safe_dump(doc0, sort_keys=False))
    h0, _ = write_report(bare)
    assert "640x480 px assumed" in h0.read_text()
    # only result.yaml, copied elsewhere, with an image_size: used and said so
    other = tmp_path / "elsewhere"
    other.mkdir()
    doc2 = yaml.safe_load((r["dir"] / "result.yaml").read_text())
    doc2["pixel_spacing"]["us"]["image_size"] = [800, 600]
    (other / "result.yaml").write_text(yaml.safe_dump(doc2, sort_keys=False))
    h2, m2 = write_report(other)
    text = h2.read_text()
    assert "800x600 px (image_size from the result)" in text and "assumed" not in text
    assert "centre (400, 300)" in text and "800x600" in m2.read_text()


def _monte_carlo_sigma(T, C, spacing, spacing_std, uv, n=20000, seed=1):
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(C + 1e-30 * np.eye(6))
    pose = gtsam.Pose3(np.asarray(T, dtype=float))
    deltas = rng.standard_normal((n, 6)) @ L.T
    s = np.asarray(spacing) + rng.standard_normal((n, 2)) * np.asarray(spacing_std)
    Ms = np.array([pose.compose(gtsam.Pose3.Expmap(d)).matrix() for d in deltas])
    out = []
    for u, v in uv:
        q = np.stack([s[:, 0] * u, s[:, 1] * v, np.zeros(n)], -1)
        p = np.einsum("nij,nj->ni", Ms[:, :3, :3], q) + Ms[:, :3, 3]
        cov = np.cov(p.T)
        out.append((math.sqrt(np.trace(cov)), cov))
    return out


@pytest.mark.parametrize("inflate", [1.0, 25.0])
def test_pixel_error_propagation_matches_monte_carlo(reports, inflate):
    doc = reports["robotic_us"]["doc"]
    t, s = doc["transforms"]["T_probe_marker_image"], doc["pixel_spacing"]["us"]
    C = np.asarray(t["covariance"]) * inflate
    sstd = np.asarray(s["std"]) * (1.0 if inflate == 1.0 else 300.0)  # spacing term visible
    uv = list(annotated_points(DEFAULT_IMAGE_SIZE).values()) + [(100.0, 400.0)]
    mc = _monte_carlo_sigma(t["matrix"], C, s["value"], sstd, uv)
    for (u, v), (sig_mc, cov_mc) in zip(uv, mc):
        sig = float(pixel_error_sigma(t["matrix"], C, s["value"], sstd, u, v))
        assert abs(sig / sig_mc - 1) < 0.05, (u, v, sig, sig_mc)
        cov = pixel_point_covariance(t["matrix"], C, s["value"], sstd, u, v)
        assert np.linalg.norm(cov - cov_mc) < 0.1 * np.linalg.norm(cov_mc)
    # vectorised over a grid, same as point by point
    U, V = np.meshgrid([0.0, 320.0, 640.0], [0.0, 480.0])
    grid = pixel_error_sigma(t["matrix"], C, s["value"], sstd, U, V)
    assert grid.shape == (2, 3)
    assert math.isclose(grid[1, 2], float(pixel_error_sigma(t["matrix"], C, s["value"], sstd,
                                                            640.0, 480.0)))


def test_correlation_is_that_of_the_covariance(reports):
    t = reports["dual_robot"]["doc"]["transforms"]["T_base1_base2"]
    r = correlation(t["covariance"])
    C = np.asarray(t["covariance"])
    assert np.allclose(np.diag(r), 1.0)
    assert math.isclose(r[0, 4], C[0, 4] / math.sqrt(C[0, 0] * C[4, 4]))
    assert "rx ry rz tx ty tz" in reports["dual_robot"]["html"].read_text()


def test_residuals_fit_and_outliers(reports):
    for name, r in reports.items():
        doc, page = r["doc"], r["page"]
        rows = {c[0]: c for c in page.residual_rows}
        assert set(rows) == set(doc["residuals"])
        for obs, e in doc["residuals"].items():
            c = rows[obs]
            assert int(c[3]) == e["count"] and c[5] == e.get("unit", "")
            assert _close(c[4].split(" ")[0], e["rms"], 1e-3)
            assert _close(c[6], e["rms_whitened"], 1e-3)
            assert int(c[7]) == e["downweighted"] and int(c[8]) == e["outliers"]
        fit = doc["fit"]
        assert f"chi2/dof = {fit['chi2'] / fit['dof']:.4f}" in page.text_by_id["chi2dof"]
        assert page.outlier_rows == (len(doc["outliers"]) + 1 if doc["outliers"] else 0)
    out = reports["outliers"]
    assert out["doc"]["outliers"] and "report_outliers.png" in out["md"].read_text()
    first = out["doc"]["outliers"][0]
    md = out["md"].read_text()
    assert f"| {first['observation']} | {first['file']} | {first['line']} |" in md


def test_warnings_are_prominent(reports):
    he = reports["handeye"]
    warnings = he["doc"]["warnings"]
    assert warnings
    text = he["page"].text_by_id["warnings"]
    for w in warnings:
        assert w in text
    assert he["page"].id_pos["warnings"] < he["page"].id_pos["unknowns"]
    assert "## Warnings" in he["md"].read_text()
    assert "No warnings." in reports["dual_robot"]["page"].text_by_id["warnings"]


def test_markdown_has_the_same_numbers_and_its_figures(reports):
    for r in reports.values():
        md = r["md"].read_text()
        for tname, t in r["doc"]["transforms"].items():
            for x in t["std_translation"] + t["std_rotation_deg"]:
                assert f"| {fmt_std(x)} |" in md

        figs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
        assert figs and len(figs) == len(r["page"].imgs)
        for f in figs:
            data = (r["dir"] / f).read_bytes()
            assert data[:8] == PNG_SIGNATURE


CHROMIUM = "/usr/bin/chromium"


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="no /usr/bin/chromium")
def test_renders_headless(reports, tmp_path):
    html = reports["robotic_us"]["html"]
    shot = tmp_path / "shot.png"
    subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                    "--disable-background-networking", "--disable-component-update",
                    "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'ud'}",
                    f"--screenshot={shot}", "--window-size=1280,900", html.resolve().as_uri()],
                   capture_output=True, timeout=60)
    assert shot.is_file()
    img = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape[:2] == (900, 1280)
    assert img.std() > 5


# ---------------------------------------------------------------------------------------------
# residual diagnostics: residuals.csv, histograms, per-sample plot, chi2, outliers by sample
# ---------------------------------------------------------------------------------------------


def test_residuals_csv_is_the_results_statistics(reports):
    """Each row's z is the norm of its whitened components, and the whitened RMS per
    observation that result.yaml reports comes back from them."""
    for name, r in reports.items():
        rows = read_residual_rows(r["dir"] / RESIDUALS_FILE)
        assert set(rows) == set(r["doc"]["residuals"]), name
        for label, e in rows.items():
            res = r["doc"]["residuals"][label]
            m = e["whitened"].shape[1]
            assert len(e["t"]) == res["count"]
            assert np.allclose(np.linalg.norm(e["whitened"], axis=1), e["z"], rtol=1e-5)
            assert math.isclose(math.sqrt(np.mean(e["z"] ** 2) / m), res["rms_whitened"],
                                rel_tol=1e-5)
            assert int(e["outlier"].sum()) == res["outliers"]
            # sample k is the k-th distinct time of the observation
            ut = np.unique(e["t"])
            assert np.array_equal(ut[e["sample"]], e["t"])


def test_whitened_components_are_standard_normal_on_a_correct_model(reports):
    """What the histogram shows against N(0, 1): on a simulated cell with the stated noise the
    inlier components have mean ~0 and sd ~1 (the fit absorbs n_params of n_residuals)."""
    rows = read_residual_rows(reports["robotic_us"]["dir"] / RESIDUALS_FILE)
    for label, e in rows.items():
        x = e["whitened"][~e["outlier"]].ravel()
        assert abs(x.mean()) < 5 / math.sqrt(x.size), label
        assert 0.9 < x.std() < 1.1, (label, x.std())


def test_per_sample_rms_is_the_rows_at_each_time():
    rng = np.random.default_rng(0)
    t = np.repeat(np.arange(5.0), 3)
    z = rng.uniform(0, 3, t.size)
    ut, rms = sample_rms(t, z, 2)
    for k, tk in enumerate(ut):
        assert math.isclose(rms[k], math.sqrt(np.mean(z[t == tk] ** 2) / 2))
    keep = np.ones(t.size, bool)
    keep[4] = False
    _, rms_kept = sample_rms(t, z, 2, keep)
    assert math.isclose(rms_kept[1], math.sqrt(np.mean(z[[3, 5]] ** 2) / 2))


def _consistency_rows(html: str) -> dict:
    table = html.split("<table id='consistency'>", 1)[1].split("</table>", 1)[0]
    return {m.group(1): (float(m.group(2)), m.group(3)) for m in re.finditer(
        r"<tr data-observation='([^']+)' data-chi2dof='([^']+)'>.*?<td class=l>([^<]*)</td></tr>",
        table)}


def test_chi2_table_flags_an_understated_noise(reports, tmp_path):
    """The chi2 row of a correct model says consistent; the same data declared with half its
    pixel noise shows that level's variance factor at 4 and says the stated noise is too small,
    as the solve's own warning does."""
    ok = _consistency_rows(reports["robotic_us"]["html"].read_text())
    assert ok and all(v == "consistent" for _, v in ok.values()), ok
    for q, _ in ok.values():
        assert 0.85 < q < 1.15
    d = simulate("zphantom_tracked", tmp_path / "d", seed=0)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    doc["observations"][0]["sigma_px"] /= 2.0
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    sol = calibrate(d)
    write_result(sol, tmp_path / "out")
    write_diagnostics(sol, tmp_path / "out")
    html, _ = write_report(tmp_path / "out")
    bad = _consistency_rows(html.read_text())
    q, verdict = bad["us/zph (us_wires.csv) sigma_px"]
    # the pixel level's own variance factor: 4 (its sigma halved); 2,376 dof: +-9 % (99.8 %)
    assert 3.6 < q < 4.4 and verdict == "stated noise too small"
    assert any("too small" in w and "us/zph" in w for w in sol.warnings)


def test_outliers_are_listed_by_sample_and_timestamp(reports):
    """The planted outliers (truth.yaml: file lines) are in the table with their time and the
    sample number that time has in the observation."""
    r = reports["outliers"]
    truth = yaml.safe_load((r["data"] / "truth.yaml").read_text())["outliers"]
    [(file, lines)] = truth.items()
    csv_lines = (r["data"] / file).read_text().splitlines()
    times = np.unique([float(x.split(",")[0]) for x in csv_lines[1:]])
    md = r["md"].read_text()
    listed = {int(o["line"]): o for o in r["doc"]["outliers"] if o["file"] == file}
    planted = [ln for ln in lines if ln in listed]
    assert len(planted) > 0.9 * len(lines)
    for ln in planted:
        t = float(csv_lines[ln - 1].split(",")[0])
        wire = int(csv_lines[ln - 1].split(",")[3])
        sample = int(np.flatnonzero(times == t)[0])
        o = listed[ln]
        assert f"| {o['observation']} | {file} | {ln} | {t:.6g} | {sample} | {wire} |" in md


# ---------------------------------------------------------------------------------------------
# held-out validation
# ---------------------------------------------------------------------------------------------


def _zphantom_same_probe(out, seed: int, truth_seed: int = 0, n: int = 120):
    """A Z-phantom recording of one probe (its calibration drawn from truth_seed) with its own
    phantom placement, sweep noise and pixel noise (from seed): another session of the same
    rig, for held-out validation."""
    from factorcal.datasets import rigs

    R_mi, p_mi = rigs._probe_image_offset(np.random.default_rng(truth_seed), 120.0)
    rng = np.random.default_rng(seed)
    w = rigs.RigWriter("zphantom_tracked", seed, rng)
    sweep = rigs._zphantom_sweep(rng, n, R_mi, p_mi)
    w.stream("tracker", "probe_marker", "tracker_probe.csv", sweep["t"], sweep["R_tm"],
             sweep["t_tm"], rigs.TRACKER_SIGMA)
    rigs._zphantom_parts(w, sweep, R_mi, p_mi)
    return w.write(out)


#: Held-out whitened RMS of a calibration of the same probe: 1 within this (the calibration's
#: own error adds a little; 1080 wire points, correlated per frame through the tracker).
HELD_OUT_RMS_TOL = 0.1
#: A probe calibration 0.5 mm and 0.3 deg off (tens of its sigma) shows at least this.
PERTURBED_RMS_MIN = 2.0


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    base = tmp_path_factory.mktemp("held")
    train = _zphantom_same_probe(base / "train", seed=10)
    test = _zphantom_same_probe(base / "test", seed=11)
    sol = calibrate(train)
    write_result(sol, base / "out")
    write_diagnostics(sol, base / "out")
    return {"base": base, "train": train, "test": test, "out": base / "out"}


def _perturbed(src, dst, dt_mm=0.5, drot_deg=0.3):
    doc = yaml.safe_load((src / "result.yaml").read_text())
    t = doc["transforms"]["T_probe_marker_image"]
    M = np.asarray(t["matrix"], float)
    d = gtsam.Pose3.Expmap(np.r_[np.radians([drot_deg, 0, 0]), [dt_mm, 0, 0]]).matrix()
    t["matrix"] = (M @ d).tolist()
    dst.mkdir(parents=True, exist_ok=True)
    (dst / "result.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return dst


def test_held_out_rms_is_one_for_the_calibration_and_larger_when_perturbed(held_out):
    v = held_out_residuals(held_out["out"], held_out["test"])
    assert v["fixed"] == ["T_probe_marker_image", "pixel_spacing/us"] and v["refitted"] == []
    rms = v["metrics"]["held-out whitened RMS us/zph"]
    assert abs(rms["value"] - 1.0) < HELD_OUT_RMS_TOL, rms["value"]
    assert len(rms["per_sample"]) == 120 * 9
    # the truth of the probe gives the same: the estimate is as good as the truth here
    truth = yaml.safe_load((held_out["test"] / "truth.yaml").read_text())
    tdoc = yaml.safe_load((held_out["out"] / "result.yaml").read_text())
    tdoc["transforms"]["T_probe_marker_image"]["matrix"] = \
        truth["transforms"]["T_probe_marker_image"]["matrix"]
    tdoc["pixel_spacing"]["us"]["value"] = truth["pixel_spacing"]["us"]
    tdir = held_out["base"] / "truth_result"
    tdir.mkdir()
    (tdir / "result.yaml").write_text(yaml.safe_dump(tdoc, sort_keys=False))
    rms_truth = held_out_residuals(tdir, held_out["test"])["metrics"][
        "held-out whitened RMS us/zph"]["value"]
    assert abs(rms_truth - 1.0) < HELD_OUT_RMS_TOL and abs(rms["value"] - rms_truth) < 0.05
    bad = _perturbed(held_out["out"], held_out["base"] / "perturbed")
    rms_bad = held_out_residuals(bad, held_out["test"])["metrics"][
        "held-out whitened RMS us/zph"]["value"]
    assert rms_bad > PERTURBED_RMS_MIN, rms_bad


def test_held_out_per_sample_poses_are_refitted(tmp_path):
    """Unknowns the result cannot carry over (a hand-held board's pose per view) are fitted on
    the held-out views; the intrinsics stay the result's."""
    a = simulate("camera_intrinsics", tmp_path / "a", seed=0)
    sol = calibrate(a)
    write_result(sol, tmp_path / "out")
    v = held_out_residuals(tmp_path / "out", a)  # on its own data: its own fit
    assert v["fixed"] == ["intrinsics/cam"] and v["refitted"] == ["T_camera_board"]
    assert math.isclose(v["metrics"]["held-out whitened RMS cam/board"]["value"],
                        sol.residuals["cam/board"]["rms_whitened"], rel_tol=1e-3)


def test_validation_section_renders_any_metrics_dict(tmp_path):
    """The documented interface (what factorcal.validate returns): a table row per metric, a
    histogram per metric with per-sample values."""
    rng = np.random.default_rng(1)
    v = {"dataset": "held/", "source": "test",
         "metrics": {"PRE": {"value": 1.2, "unit": "mm", "per_sample": list(rng.gamma(4, 0.3, 50))},
                     "spread rx": {"value": 0.05, "unit": "deg"}}}
    h, m, figs = validation_tables(v)
    text = "\n".join(h)
    assert "data-metric='PRE'" in text and "data-metric='spread rx'" in text
    assert "| PRE | 1.2 | mm | 50 |" in "\n".join(m)
    assert [f[0] for f in figs] == ["report_validation_PRE.png"]
    assert figs[0][2][:8] == PNG_SIGNATURE
    # drawn later (as write_report draws them, side by side): the same tables, the same bytes
    h_lazy, m_lazy, lazy = validation_tables(v, lazy=True)
    assert (h_lazy, m_lazy) == (h, m) and [f[:2] for f in lazy] == [f[:2] for f in figs]
    assert lazy[0][2]() == figs[0][2]


def test_report_validate_from_the_command_line(held_out):
    """`factorcal report RESULT --validate DATASET`: validation.yaml beside the result, a
    table and a histogram per held-out metric in the HTML; a later plain report keeps them."""
    out = held_out["out"]
    proc = subprocess.run([sys.executable, "-m", "factorcal", "report", str(out), "--validate",
                           str(held_out["test"])], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    saved = yaml.safe_load((out / VALIDATION_FILE).read_text())
    direct = validation_metrics(out / "result.yaml", held_out["test"])
    for name, e in direct["metrics"].items():
        assert math.isclose(saved["metrics"][name]["value"], e["value"], rel_tol=1e-9)
    page = _Page()
    html = (out / "report.html").read_text()
    page.feed(html)
    assert "validation-section" in page.id_pos and "data-metric='held-out whitened RMS us/zph'" \
        in html
    n_per_sample = sum(1 for e in saved["metrics"].values() if e.get("per_sample"))
    n_fig = len(page.imgs)
    write_report(out)  # again, without --validate: validation.yaml is shown
    page2 = _Page()
    page2.feed((out / "report.html").read_text())
    assert len(page2.imgs) == n_fig and n_per_sample >= 1
    assert "report_validation_held-out_whitened_RMS_us_zph.png" in (out / "report.md").read_text()


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="no /usr/bin/chromium")
def test_every_figure_renders_in_headless_chromium(reports, held_out, tmp_path):
    """Every figure of a report (with outliers, residual histograms, per-sample plots) and of a
    validation section, laid out in a grid of fixed cells on one page: Chromium decodes and
    paints each (no cell is blank)."""
    srcs = list(reports["outliers"]["page"].imgs)
    h, _, figs = validation_tables(validation_metrics(held_out["out"], held_out["test"]))
    srcs += ["data:image/png;base64," + base64.b64encode(png).decode() for _, _, png in figs]
    cell_w, cell_h, cols = 300, 220, 4
    n_rows = math.ceil(len(srcs) / cols)
    cells = "".join(f"<img src='{s}' style='position:absolute;left:{(k % cols) * cell_w}px;"
                    f"top:{(k // cols) * cell_h}px;width:{cell_w - 10}px;height:{cell_h - 10}px'>"
                    for k, s in enumerate(srcs))
    page = tmp_path / "grid.html"
    page.write_text(f"<!DOCTYPE html><html><body style='margin:0;background:#808080'>{cells}"
                    "</body></html>")
    shot = tmp_path / "grid.png"
    size = (cols * cell_w, n_rows * cell_h)
    subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                    "--disable-background-networking", "--disable-component-update",
                    "--disable-sync", "--no-first-run", "--hide-scrollbars",
                    f"--user-data-dir={tmp_path / 'ud'}", f"--screenshot={shot}",
                    f"--window-size={size[0]},{size[1]}", page.resolve().as_uri()],
                   capture_output=True, timeout=60)
    img = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape[:2] == (size[1], size[0])
    for k in range(len(srcs)):
        x0, y0 = (k % cols) * cell_w, (k // cols) * cell_h
        cell = img[y0 + 5:y0 + cell_h - 15, x0 + 5:x0 + cell_w - 15]
        # painted: mostly the figure's white, not the grey page behind it, and not uniform
        assert np.mean(np.abs(cell.astype(int) - 128) < 3) < 0.2, k
        assert cell.std() > 5, k


# ---------------------------------------------------------------------------------------------
# labels, titles, axes and the Markdown layout
# ---------------------------------------------------------------------------------------------

def test_a_prior_on_an_unknown_edge_gets_the_solutions_label(tmp_path):
    """A ``prior:`` on the unknown edge: residuals.csv and the report use the labels of the
    solution (``prior/T_flange_camera``), as result.yaml does (was: KeyError
    'loop/T_flange_camera@prior' after result.yaml was written)."""
    d = simulate("handeye", tmp_path / "ds", seed=1, n=8)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    truth = yaml.safe_load((d / "truth.yaml").read_text())["transforms"]["T_flange_camera"]
    edge = next(e for e in doc["transforms"] if e.get("unknown"))
    edge["prior"] = {"value": {"translation": truth["translation"],
                               "quaternion_wxyz": truth["quaternion_wxyz"]},
                     "sigma": {"translation": 1.0, "rotation_deg": 0.5}}
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    sol = calibrate(d)
    out = tmp_path / "out"
    write_result(sol, out)
    write_diagnostics(sol, out)
    result = yaml.safe_load((out / "result.yaml").read_text())
    rows = read_residual_rows(out / RESIDUALS_FILE)
    assert "prior/T_flange_camera" in result["residuals"]
    assert list(rows) == list(result["residuals"]) == list(sol.residuals)
    for label, e in rows.items():
        assert len(e["t"]) == result["residuals"][label]["count"]


def _figures(monkeypatch):
    """Capture the matplotlib figures the report functions make, instead of their PNGs."""
    import factorcal.report_html as rh

    made = []
    monkeypatch.setattr(rh, "_png", lambda fig: made.append(fig) or PNG_SIGNATURE)
    return made


def test_views_are_plotted_by_number_and_times_in_seconds(monkeypatch):
    from factorcal.report_html import fig_residual_time

    made = _figures(monkeypatch)
    t = np.repeat([10.5, 11.25, 30.0], 4)  # three views, four corners each
    z = np.ones(t.size)
    fig_residual_time("cam/board", "corner", t, z, 2, np.zeros(t.size, bool))
    fig_residual_time("us/cross", "us_point", t, z, 3, np.zeros(t.size, bool))
    views, times = (f.axes[0] for f in made)
    assert views.get_xlabel().startswith("view") and times.get_xlabel() == "t (s)"
    assert list(views.lines[0].get_xdata()) == [0.0, 1.0, 2.0]
    assert list(times.lines[0].get_xdata()) == [10.5, 11.25, 30.0]


def test_histogram_legends_hide_no_bar(monkeypatch):
    """Drawn as the report draws them (savefig, tight box): no bar under the legend, also
    where bars of one height fill the whole axes (matplotlib's 'best' place has none free)."""
    import io

    import factorcal.report_html as rh

    made = []

    def draw(fig):
        fig.savefig(io.BytesIO(), format="png", dpi=100, bbox_inches="tight")
        made.append(fig)
        return PNG_SIGNATURE

    monkeypatch.setattr(rh, "_png", draw)
    rng = np.random.default_rng(0)
    rh.fig_metric("PRE", "mm", 1.0, np.repeat(np.arange(40.0), 10))  # 40 bars of 10
    rh.fig_whitened_histogram("us/cross", "us_point", rng.uniform(-4.9, 4.9, size=(500, 2)),
                              np.zeros(500, bool))
    for fig in made:
        ax = fig.axes[0]
        renderer = fig.canvas.get_renderer()
        box = ax.get_legend().get_window_extent(renderer)
        bars = [p.get_window_extent(renderer) for p in ax.patches if p.get_height() > 0]
        assert len(bars) >= 40 and not any(box.overlaps(b) for b in bars)


def test_held_out_titles_are_not_doubled(monkeypatch):
    made = _figures(monkeypatch)
    v = {"metrics": {"held-out whitened RMS us/cross": {"value": 1.0, "unit": "1 expected",
                                                        "per_sample": [0.9, 1.1, 1.0]},
                     "PRE": {"value": 1.2, "unit": "mm", "per_sample": [1.0, 1.4]}}}
    _, _, figs = validation_tables(v)
    captions = [caption for _, caption, _ in figs]
    titles = [f.axes[0].get_title() for f in made]
    assert captions == titles == ["held-out whitened RMS us/cross", "held-out: PRE"]


def test_markdown_blocks_are_separated_by_blank_lines(reports, held_out):
    """CommonMark: a heading, a table and a paragraph each begin after a blank line (a table
    runs on into the next line otherwise)."""
    mds = [r["md"] for r in reports.values()] + [held_out["out"] / "report.md"]
    for md in mds:
        if not md.is_file():
            continue
        lines = md.read_text().split("\n")
        for k in range(1, len(lines)):
            prev, line = lines[k - 1], lines[k]
            if line.startswith("#"):
                assert prev == "", (md, k, line)
            if prev.startswith("|") and line.strip():
                assert line.startswith("|"), (md, k, line)
            if line.startswith("|") and prev.strip():
                assert prev.startswith("|"), (md, k, line)


def test_png_is_savefigs_tight_crop_byte_for_byte():
    """The report's PNGs are cropped to the figure's tight box from the renderer: the same
    bytes as ``savefig(bbox_inches="tight")``, which draws and encodes the figure twice, for a
    figure with a colorbar and annotations and one with a legend outside the axes."""
    import io

    from factorcal.report_html import _plt, _png

    plt = _plt()

    def figures():
        fig, ax = plt.subplots(figsize=(5.0, 3.6))
        im = ax.imshow(np.arange(48.0).reshape(6, 8), cmap="viridis")
        ax.annotate("a label", (7.0, 5.0), ha="right", bbox={"boxstyle": "round", "fc": "w"})
        fig.colorbar(im, ax=ax, label="sigma (mm)")
        ax.set_title("two\nlines")
        fig2, ax2 = plt.subplots(figsize=(6.4, 3.0))
        ax2.plot([0, 1, 2], [1, 0, 2], label="a long legend entry")
        ax2.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
        return fig, fig2

    for ours, tight in zip(figures(), figures()):
        buf = io.BytesIO()
        tight.savefig(buf, format="png", dpi=100, bbox_inches="tight")
        plt.close(tight)
        assert _png(ours) == buf.getvalue()


@pytest.mark.parametrize("m", [0, 2, 6])
def test_residual_lines_are_the_bytes_csv_writer_writes(m):
    """report.residual_lines against the csv.writer rows it replaced: text fields that need
    quoting (a comma, a quote, a percent sign), NaN, infinities, -0, tiny and huge values, and
    0 to MAX_COMPONENTS whitened components."""
    import csv
    import io

    from factorcal.report import MAX_COMPONENTS, residual_lines

    rng = np.random.default_rng(m)
    n = 9
    special = [np.nan, np.inf, -np.inf, -0.0, 1e-300, 1.23456789e15, 0.1, -2.5, 7.0]
    e = {"kind": 'us "wire", %d', "source": "obs,1.csv",
         "line": np.arange(2, 2 + n), "t": np.array(special) * 1.0000001,
         "sample": rng.integers(0, 10**6, n), "item": rng.integers(0, 9, n),
         "weight": np.array(special[::-1]), "outlier": rng.random(n) < 0.5,
         "z": rng.normal(size=n) * 10.0 ** rng.integers(-8, 8, n),
         "whitened": np.array(special * m).reshape(m, n).T.copy() if m else np.zeros((n, 0))}
    label = "us/zph, 100%"
    ref = io.StringIO()
    w = csv.writer(ref, lineterminator="\n")
    for k in range(n):
        comp = [f"{x:.6g}" for x in e["whitened"][k]]
        w.writerow([label, e["kind"], e["source"], int(e["line"][k]), repr(float(e["t"][k])),
                    int(e["sample"][k]), int(e["item"][k]), f"{float(e['weight'][k]):.6g}",
                    int(bool(e["outlier"][k])), f"{float(e['z'][k]):.6g}"]
                   + comp + [""] * (MAX_COMPONENTS - len(comp)))
    assert residual_lines(label, e) == ref.getvalue()
