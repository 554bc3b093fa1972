"""``factorcal-result/1``: the result file (DESIGN §7), written atomically in the dataset's unit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from .files import write_atomic  # noqa: F401  (re-exported: result.write_atomic)
from .lie import to_matrix

RESULT_FORMAT = "factorcal-result/1"
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy")
DIST_NAMES = ("k1", "k2", "p1", "p2", "k3")


#: Significant digits written for every number (far below any uncertainty, short to read).
SIGNIFICANT_DIGITS = 12


def _f(x) -> float:
    return float(f"{float(x):.{SIGNIFICANT_DIGITS}g}")


def _list(a):
    a = np.asarray(a, dtype=float)
    if a.ndim == 0:
        return _f(a)
    return [_list(x) for x in a]


def pose_entry(R, t, cov, scale):
    """One transform: value, std in parent axes / child axes, and covariance in file units."""
    to_unit = 1.0 / scale
    S = np.diag([1.0] * 3 + [to_unit] * 3)
    cov_u = S @ cov @ S
    t_u = np.asarray(t) * to_unit
    from scipy.spatial.transform import Rotation  # at first use: dataset.quat_wxyz_to_matrix

    q = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    q = np.array([q[3], q[0], q[1], q[2]])
    if q[0] < 0:
        q = -q
    # T * Exp([w; v]) moves the origin by R v (first order): std in the parent's axes.
    cov_t_parent = R @ cov_u[3:, 3:] @ R.T
    return {
        "matrix": _list(to_matrix(R, t_u)),
        "translation": _list(t_u),
        "quaternion_wxyz": _list(q),
        "std_translation": _list(np.sqrt(np.diag(cov_t_parent))),
        "std_rotation_deg": _list(np.degrees(np.sqrt(np.diag(cov_u[:3, :3])))),
        "covariance": _list(cov_u),
    }


def result_document(solution) -> dict:
    problem = solution.problem
    ds = problem.ds
    scale = ds.scale
    unit = ds.length_unit
    doc: dict = {"format": RESULT_FORMAT, "length_unit": unit}
    doc["covariance_convention"] = (
        f"delta in T = T_est * Exp(delta), GTSAM order [rot_x, rot_y, rot_z (rad), "
        f"t_x, t_y, t_z ({unit})], child-frame axes"
    )
    transforms, spacing, intrinsics, points, offsets = {}, {}, {}, {}, {}
    samples: dict = {}
    for v in problem.variables.values():
        if v.kind == "pose_sample":  # nuisance poses, one per view: counted, not listed
            e = problem.graph.edge(v.ref)
            samples.setdefault(f"T_{e.parent}_{e.child}", 0)
            samples[f"T_{e.parent}_{e.child}"] += 1
            continue
        x, cov = solution.values[v.name], solution.covariance[v.name]
        std = np.sqrt(np.diag(cov))
        if v.kind == "pose":
            e = problem.graph.edge(v.ref)
            transforms[v.name] = {"parent": e.parent, "child": e.child,
                                  **pose_entry(x[0], x[1], cov, scale)}
        elif v.kind == "spacing":
            sensor = ds.sensors[v.ref]
            spacing[v.ref] = {"frame": sensor.frame, "value": _list(x / scale),
                              "std": _list(std / scale)}
            if sensor.image_size is not None:
                spacing[v.ref]["image_size"] = [int(n) for n in sensor.image_size]
        elif v.kind == "point":
            points[v.ref] = {"value": _list(x / scale), "std": _list(std / scale)}
        elif v.kind == "time_offset":  # seconds: stream time = observation time + value
            offsets[v.ref] = {"value": _f(x[0]), "std": _f(std[0])}
            ev = getattr(solution, "offset_evidence", {}).get(v.ref)
            if ev:  # the test against the same data solved without an offset
                offsets[v.ref]["evidence"] = {
                    "likelihood_ratio": _f(ev["likelihood_ratio"]),
                    "p_value": _f(ev["p_value"]), "supported": bool(ev["supported"])}
        elif v.kind == "intrinsics":
            entry = {n: _f(x[k]) for k, n in enumerate(INTRINSIC_NAMES)}
            entry["dist"] = _list(x[4:])
            entry["std"] = {n: _f(std[k]) for k, n in enumerate(INTRINSIC_NAMES)}
            entry["std"]["dist"] = _list(std[4:])
            intrinsics[v.ref] = entry
    doc["transforms"] = transforms
    if samples:
        doc["per_sample_poses"] = {name: {"count": n} for name, n in samples.items()}
    if spacing:
        doc["pixel_spacing"] = spacing
    if intrinsics:
        doc["intrinsics"] = intrinsics
    if points:
        doc["points"] = points
    if offsets:
        doc["time_offsets"] = offsets
        doc["time_offset_convention"] = (
            "seconds; an observation at time t of the sensor sees the pose streams at t + value; "
            "evidence: the same data solved with the offset at 0 (same noise levels and "
            "weights), the likelihood-ratio statistic (the increase of -2 log L without the "
            "offset, chi2 with 1 dof when there is none) and its p-value; supported when "
            "p < 0.01")
    residuals, outliers = {}, []
    for label, s in solution.residuals.items():
        e = {"kind": s["kind"], "source": s["source"], "count": int(s["count"])}
        if "rms_px" in s:
            e["rms"] = _f(s["rms_px"])
            e["unit"] = "px"
        if "rms_radius_px" in s:
            e["rms_radius"] = _f(s["rms_radius_px"])
        if "rms_elevation" in s:
            e["rms_elevation"] = _f(s["rms_elevation"] / scale)
        if s["kind"] == "point_pair":
            e["rms"] = _f(s["rms_length"] / scale)
            e["unit"] = unit
        if s["kind"] == "loop":
            e["rms"] = _f(s["rms_length"] / scale)
            e["unit"] = unit
            e["rms_rotation_deg"] = _f(np.degrees(s["rms_rotation_rad"]))
        e["rms_whitened"] = _f(s["rms_whitened"])
        e["downweighted"] = int(s["downweighted"])
        e["outliers"] = int(np.sum(s["outlier"]))
        residuals[label] = e
        for k in np.flatnonzero(s["outlier"]):
            item = {"observation": label, "file": s["source"], "t": _f(s["t"][k]),
                    "z": _f(s["z"][k]), "weight": _f(s["w"][k])}
            if s["line"][k] > 0:  # a loop row: its first stream's sample (none for a prior)
                item["line"] = int(s["line"][k])
            outliers.append(item)
    doc["residuals"] = residuals
    doc["outliers"] = outliers
    doc["fit"] = {
        "chi2": _f(solution.chi2),
        "dof": _f(solution.dof),
        "chi2_per_dof": _f(solution.chi2 / max(solution.dof, 1e-9)),
        "iterations": int(solution.iterations),
        "robust_kernel": solution.robust,
        "note": "chi2 of the whitened residuals under the noise levels below and the final "
                "robust weights (rejected rows count neither in chi2 nor in dof); dof is the "
                "redundancy (residuals less unknowns); chi2 / dof is the variance factor of "
                "the whole fit, 1 when the noise model agrees with the data; covariances use "
                "the same levels and weights",
    }
    doc["noise"] = noise_entries(solution)
    if getattr(solution, "target", None):  # calibrate --target: factorcal.active.verdict
        doc["target"] = solution.target
    doc["warnings"] = list(getattr(problem, "warnings", [])) + list(solution.warnings)
    return doc


def noise_entries(solution) -> list[dict]:
    """Every noise level of the fit: stated or estimated, its value with its 1 sigma (estimated
    levels), and the data's verdict on it: the variance factor q / r with r degrees of freedom
    (factorcal.noise), its 99.8 % band for a correct level, and a word."""
    from .solve import _display_unit, consistency_band, noise_verdict

    out = []
    for c in solution.problem.noise.components:
        unit, per = _display_unit(c, solution.problem.ds)
        lo, hi = consistency_band(c.redundancy)
        e = {"source": c.label, "field": c.field, "unit": unit,
             "estimated": c.estimate is not None,
             "stated" if c.estimate is None else "start": _f(c.stated / per),
             "value": _f(c.sigma / per)}
        if c.estimate is not None:
            e["std"] = _f(c.sigma_std / per)
            e["range"] = [_f(c.estimate.low / per), _f(c.estimate.high / per)]
        e.update({"variance_factor": _f(c.factor), "dof": _f(c.redundancy),
                  "band": [_f(lo), _f(hi)], "verdict": noise_verdict(c)})
        if c.estimate is None:  # what the data would put there
            e["data_suggest"] = _f(c.sigma * np.sqrt(max(c.factor, 0.0)) / per)
        out.append(e)
    return out


class _Dumper(yaml.SafeDumper):
    pass


def _repr_list(dumper, data):
    # vectors on one line; a matrix as one flow row per line
    flow = all(not isinstance(x, (dict, list)) for x in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_Dumper.add_representer(list, _repr_list)


def dump_yaml(doc: dict) -> str:
    return yaml.dump(doc, Dumper=_Dumper, sort_keys=False, width=1000)


def write_result(solution, out_dir) -> Path:
    path = Path(out_dir) / "result.yaml"
    write_atomic(path, dump_yaml(result_document(solution)))
    return path
