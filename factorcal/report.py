"""Human-readable summaries of a solution (the console lines of ``factorcal calibrate``)."""

from __future__ import annotations

from .result import result_document


def summary_lines_of_target(v: dict) -> str:
    """One line for calibrate --target's verdict (result.yaml target:)."""
    w = v.get("worst") or {}
    return f"target {v['target']}: " + ("met" if v["met"] else (
        f"not met ({w.get('unknown', '?')} at {w.get('ratio', float('nan')):.2f}x its "
        f"target); about {v['more_poses']} more poses: {v['more_poses_basis']}"
        if v.get("more_poses") is not None else f"not met: {v['more_poses_basis']}"))


def summary_lines(solution) -> list[str]:
    doc = result_document(solution)
    unit = doc["length_unit"]
    lines = [
        f"solved {solution.problem.n_residuals} residuals, {solution.problem.n_params} unknowns "
        f"in {solution.iterations} LM iterations, {solution.seconds:.2f} s; "
        f"chi2/dof = {solution.chi2 / max(solution.dof, 1e-9):.3f} (the fit's variance factor: "
        "1 when the noise levels agree with the data)"
    ]
    for name, e in doc["transforms"].items():
        t = ", ".join(f"{x:.3f}" for x in e["translation"])
        st = ", ".join(f"{x:.3f}" for x in e["std_translation"])
        sr = ", ".join(f"{x:.3f}" for x in e["std_rotation_deg"])
        lines.append(f"{name}: t = [{t}] {unit} (1 sigma [{st}] {unit}; rotation [{sr}] deg)")
    for name, e in doc.get("pixel_spacing", {}).items():
        v = ", ".join(f"{x:.6f}" for x in e["value"])
        s = ", ".join(f"{x:.6f}" for x in e["std"])
        lines.append(f"pixel_spacing/{name}: [{v}] {unit}/px (1 sigma [{s}])")
    for name, e in doc.get("intrinsics", {}).items():
        lines.append(
            f"intrinsics/{name}: fx {e['fx']:.2f} +- {e['std']['fx']:.2f}, "
            f"fy {e['fy']:.2f} +- {e['std']['fy']:.2f}, cx {e['cx']:.2f} +- {e['std']['cx']:.2f}, "
            f"cy {e['cy']:.2f} +- {e['std']['cy']:.2f} px"
        )
    for name, e in doc.get("points", {}).items():
        v = ", ".join(f"{x:.3f}" for x in e["value"])
        s = ", ".join(f"{x:.3f}" for x in e["std"])
        lines.append(f"points/{name}: [{v}] {unit} (1 sigma [{s}])")
    for name, e in doc.get("time_offsets", {}).items():
        ev = e.get("evidence")
        test = "" if not ev else (
            f"; without it -2 log L rises by {ev['likelihood_ratio']:.1f} (p = "
            f"{ev['p_value']:.2g}): {'supported' if ev['supported'] else 'NOT supported'} by "
            "the data")
        lines.append(f"time_offsets/{name}: {e['value'] * 1e3:.2f} ms (1 sigma {e['std'] * 1e3:.2f} "
                     f"ms; stream time = observation time + offset{test})")
    for label, e in doc["residuals"].items():
        extra = f" {e['rms']:.3f} {e.get('unit', '')}" if "rms" in e else ""
        lines.append(f"residuals {label} ({e['source']}, {e['count']} rows):{extra}, "
                     f"whitened rms {e['rms_whitened']:.3f}")
    if doc.get("target"):
        lines.append(summary_lines_of_target(doc["target"]))
    for e in doc.get("noise", []):
        if e["estimated"]:
            lines.append(f"noise {e['source']}: estimated {e['value']:.4g} +- {e['std']:.2g} "
                         f"{e['unit']} ({e['verdict']}, {e['dof']:.0f} dof)")
        else:
            lines.append(f"noise {e['source']}: stated {e['stated']:.4g} {e['unit']}, the data "
                         f"show {e['data_suggest']:.4g} (variance factor "
                         f"{e['variance_factor']:.2f}, {e['verdict']})")
    return lines


# ---------------------------------------------------------------------------------------------
# per-row residual diagnostics, written beside result.yaml
# ---------------------------------------------------------------------------------------------

#: Per-row whitened residuals of a solve (written by ``factorcal calibrate`` beside
#: result.yaml). Columns: observation (the result's residual label), kind, file (the CSV, or
#: ``transforms[i]`` for a pose loop), line (1-based line of the row in file; 0 for a loop),
#: t (s), sample (index of t among the observation's distinct times, from 0), item (wire or
#: corner index; 0 when there is none), weight (final robust weight), outlier (0/1), z (the
#: row's whitened norm sqrt(sum z_k^2)) and z1..z6 (each residual component divided by its
#: marginal std, measurement and stream noise; empty beyond the row's dimension). Rows in the
#: result's canonical order: per observation, by t then item.
RESIDUALS_FILE = "residuals.csv"
#: chi^2 consistency per noise level (YAML): chi2 (its share q), dof (its redundancy),
#: chi2_per_dof (the variance factor), band [lo, hi] of a correct level at probability
#: ``probability``, p_value (two-sided), verdict (factorcal.report.consistency).
CONSISTENCY_FILE = "consistency.yaml"
#: Held-out validation metrics (YAML, the dict of :func:`validation_metrics`).
VALIDATION_FILE = "validation.yaml"
MAX_COMPONENTS = 6


def residual_rows(problem, values: dict, stats: dict) -> dict:
    """Per observation label: ``whitened`` (n, m) components r_k / std_k, plus ``t``, ``line``,
    ``item``, ``sample``, ``weight``, ``outlier``, ``z`` in ``stats``' canonical order (``stats``
    from :func:`factorcal.solve.residual_statistics` at the same ``values``)."""
    import numpy as np

    from .engine import ROW_DIM
    from .solve import group_label

    r, std = problem.noise.residual_std(values)
    zc = r / std
    parts: dict = {}
    for grp in problem.groups:
        m = ROW_DIM[grp.kind]
        sl = slice(grp.offset, grp.offset + grp.size)
        label = group_label(problem, grp)
        if grp.kind == "loop":
            item = np.zeros(grp.n, dtype=int)
        else:
            sub = grp.obs.wire if grp.obs.wire is not None else grp.obs.corner
            item = np.zeros(grp.n, dtype=int) if sub is None else sub[grp.rows]
        p = parts.setdefault(label, {"z": [], "t": [], "item": []})
        p["z"].append(zc[sl].reshape(grp.n, m))
        p["t"].append(grp.t)
        p["item"].append(item)
    out = {}
    for label, p in parts.items():
        comp, t, item = (np.concatenate(p[k]) for k in ("z", "t", "item"))
        order = np.lexsort((item, t))  # as residual_statistics orders them
        s = stats[label]
        comp, item = comp[order], item[order]
        _, sample = np.unique(s["t"], return_inverse=True)
        out[label] = {"kind": s["kind"], "source": s["source"], "whitened": comp,
                      "t": s["t"], "line": s["line"], "item": item,
                      "sample": np.asarray(sample).reshape(-1), "weight": s["w"],
                      "outlier": s["outlier"], "z": s["z"], "bound": s["bound"]}
    return out


def consistency(problem) -> dict:
    """The data's verdict on every noise level (the figures behind the solve's consistency
    warnings, factorcal.solve.consistency_warnings): per noise component, its chi^2 share q,
    its redundancy (dof), the variance factor q / dof, the band of a correct level, the p-value
    (a factor this far from 1 or farther) and the verdict."""
    from .distributions import chi2

    from .solve import CONSISTENCY_PROBABILITY, consistency_band, noise_verdict

    out = {}
    for c in problem.noise.components:
        entry = {"chi2": float(c.q), "dof": float(c.redundancy), "estimated":
                 c.estimate is not None}
        if not c.redundancy >= 1:
            out[c.label] = {**entry, "verdict": "too few residuals to judge"}
            continue
        lo, hi = consistency_band(c.redundancy)
        p_hi = float(chi2.sf(c.q, c.redundancy))
        out[c.label] = {**entry, "chi2_per_dof": float(c.factor), "band": [lo, hi],
                        "probability": CONSISTENCY_PROBABILITY,
                        "p_value": float(2 * min(p_hi, 1 - p_hi)), "verdict": noise_verdict(c)}
    return out


def write_diagnostics(solution, out_dir) -> list:
    """Write ``residuals.csv`` and ``consistency.yaml`` of a solution into ``out_dir``."""
    import csv
    import io
    from pathlib import Path

    import yaml

    from .files import write_atomic

    out_dir = Path(out_dir)
    rows = residual_rows(solution.problem, solution.values, solution.residuals)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["observation", "kind", "file", "line", "t", "sample", "item", "weight",
                "outlier", "z"] + [f"z{k + 1}" for k in range(MAX_COMPONENTS)])
    for label, e in rows.items():
        buf.write(residual_lines(label, e))
    write_atomic(out_dir / RESIDUALS_FILE, buf.getvalue())
    doc = consistency(solution.problem)
    write_atomic(out_dir / CONSISTENCY_FILE, yaml.safe_dump(doc, sort_keys=False))
    return [out_dir / RESIDUALS_FILE, out_dir / CONSISTENCY_FILE]


def residual_lines(label: str, e: dict) -> str:
    """The ``residuals.csv`` lines of one observation's rows (``residual_rows``' entry e): the
    bytes csv.writer writes for ``[label, kind, source, line, repr(t), sample, item,
    weight:.6g, outlier, z:.6g, z1:.6g, ...]`` padded with empty fields to MAX_COMPONENTS, by
    one %-format per row (csv's quoting kept for the three text fields; numbers need none):
    0.19 -> 0.06 s for 27,000 rows."""
    import csv
    import io

    import numpy as np

    head = io.StringIO()
    csv.writer(head, lineterminator="").writerow([label, e["kind"], e["source"]])
    n = len(e["t"])
    m = np.asarray(e["whitened"]).reshape(n, -1).shape[1]
    fmt = (head.getvalue().replace("%", "%%") + ",%d,%r,%d,%d,%.6g,%d,%.6g"
           + ",%.6g" * m + "," * (MAX_COMPONENTS - m) + "\n")
    cols = [np.asarray(e["line"]).astype(int).tolist(),
            np.asarray(e["t"], dtype=float).tolist(),
            np.asarray(e["sample"]).astype(int).tolist(),
            np.asarray(e["item"]).astype(int).tolist(),
            np.asarray(e["weight"], dtype=float).tolist(),
            np.asarray(e["outlier"]).astype(bool).astype(int).tolist(),
            np.asarray(e["z"], dtype=float).tolist()]
    comps = np.asarray(e["whitened"], dtype=float).reshape(n, m).tolist()
    return "".join(fmt % (*row, *comp) for *row, comp in zip(*cols, comps))


def read_residual_rows(path) -> dict:
    """``residuals.csv`` back as {label: {kind, file, line, t, sample, item, weight, outlier,
    z, whitened (n, m)}} (numpy arrays). Rows by csv.reader, each observation's columns then
    converted whole (a dict per row cost a third more)."""
    import csv

    import numpy as np

    by: dict = {}
    with open(path, newline="") as fh:
        rows = csv.reader(fh)
        col = {name: i for i, name in enumerate(next(rows, []))}
        for row in rows:
            by.setdefault(row[col["observation"]], []).append(row)
    out = {}
    for label, rs in by.items():
        cols = list(zip(*rs))
        m = sum(1 for k in range(MAX_COMPONENTS) if rs[0][col[f"z{k + 1}"]] != "")

        def floats(name):
            return np.array([float(x) for x in cols[col[name]]])

        out[label] = {
            "kind": rs[0][col["kind"]], "file": rs[0][col["file"]],
            "line": np.array(cols[col["line"]], dtype=np.int64),
            "t": floats("t"),
            "sample": np.array(cols[col["sample"]], dtype=np.int64),
            "item": np.array(cols[col["item"]], dtype=np.int64),
            "weight": floats("weight"),
            "outlier": np.array(cols[col["outlier"]]) == "1",
            "z": floats("z"),
            "whitened": np.array([floats(f"z{k + 1}") for k in range(m)]).T.reshape(len(rs), m),
        }
    return out


# ---------------------------------------------------------------------------------------------
# held-out validation
# ---------------------------------------------------------------------------------------------


def fixed_at_result(dataset, doc: dict):
    """The held-out dataset (loaded) with every unknown that the result estimates set to the
    result's value: unknown edges by their name ``T_parent_child``, pixel spacings, intrinsics
    and point positions by sensor / target name. Returns (dataset, names fixed, names left
    unknown). Lengths are converted from the result's unit to SI."""
    import numpy as np

    from .dataset import UNIT_SCALE

    scale = UNIT_SCALE[doc.get("length_unit", "mm")]
    fixed, free = [], []
    transforms = doc.get("transforms") or {}
    for e in dataset.edges:
        if e.kind != "unknown":
            continue
        if e.name in transforms:
            M = np.asarray(transforms[e.name]["matrix"], dtype=float)
            U, _, Vt = np.linalg.svd(M[:3, :3])  # the file's 12 digits back onto SO(3)
            e.kind, e.R, e.p = "known", U @ Vt, M[:3, 3] * scale
            fixed.append(e.name)
        else:
            free.append(e.name)
    for name, s in dataset.sensors.items():
        if s.kind == "ultrasound" and s.pixel_spacing is None:
            entry = (doc.get("pixel_spacing") or {}).get(name)
            if entry is not None:
                s.pixel_spacing = np.asarray(entry["value"], dtype=float) * scale
                fixed.append(f"pixel_spacing/{name}")
            else:
                free.append(f"pixel_spacing/{name}")
        if s.kind == "camera" and s.intrinsics is None:
            entry = (doc.get("intrinsics") or {}).get(name)
            if entry is not None:
                d = list(entry.get("dist") or [])
                s.intrinsics = np.array([entry[k] for k in ("fx", "fy", "cx", "cy")]
                                        + d + [0.0] * (5 - len(d)), dtype=float)
                fixed.append(f"intrinsics/{name}")
            else:
                free.append(f"intrinsics/{name}")
    for name, g in dataset.targets.items():
        if g.kind == "point" and g.position is None:
            entry = (doc.get("points") or {}).get(name)
            if entry is not None:
                g.position = np.asarray(entry["value"], dtype=float) * scale
                fixed.append(f"points/{name}")
            else:
                free.append(f"points/{name}")
    return dataset, fixed, free


def held_out_residuals(result, dataset) -> dict:
    """Held-out residuals: the engine evaluated on ``dataset`` (another recording of the same
    cell) at the result's estimates, which are held fixed. What the result does not estimate
    (per-sample poses such as a hand-held board's, or an unknown the result lacks) is fitted
    on the held-out data first, with no robust kernel. Returns the validation dict
    ``{"dataset", "source", "fixed", "refitted", "metrics"}`` with, per observation label,
    ``held-out whitened RMS <label>`` (expected 1 for a correct calibration and noise model;
    per_sample: each row's whitened norm / sqrt(dim)) and ``held-out RMS <label>`` in the
    observation's own unit."""
    from pathlib import Path

    import gtsam
    import numpy as np
    import yaml

    from .dataset import load_dataset
    from .engine import Problem, make_factor, read_values, write_values
    from .initialize import initial_values
    from .solve import _levenberg_marquardt, residual_statistics

    path = Path(result)
    doc = yaml.safe_load((path / "result.yaml" if path.is_dir() else path).read_text())
    ds, fixed, free = fixed_at_result(load_dataset(dataset), doc)
    unit = doc.get("length_unit", "mm")
    problem = Problem(ds)
    values: dict = {}
    if problem.variables:
        graph = gtsam.NonlinearFactorGraph()
        graph.add(make_factor(problem))
        gv, _ = _levenberg_marquardt(graph, write_values(problem, initial_values(problem)))
        values = read_values(problem, gv)
    stats, _ = residual_statistics(problem, values)
    metrics: dict = {}
    for label, s in stats.items():
        metrics[f"held-out whitened RMS {label}"] = {
            "value": float(s["rms_whitened"]), "unit": "1 expected",
            "per_sample": [float(x) for x in s["z"] / np.sqrt(s["m"])]}
        if "rms_px" in s:
            metrics[f"held-out RMS {label}"] = {"value": float(s["rms_px"]), "unit": "px"}
        elif "rms_length" in s:
            metrics[f"held-out RMS {label}"] = {"value": float(s["rms_length"]) / _scale(unit),
                                                "unit": unit}
        metrics[f"held-out outliers {label}"] = {"value": float(np.sum(s["outlier"])),
                                                 "unit": f"of {s['count']} rows"}
    refitted = sorted({v.name.split("@")[0] for v in problem.variables.values()})
    return {"dataset": str(dataset), "source": "held-out residuals (factorcal.report)",
            "fixed": fixed, "refitted": refitted, "metrics": metrics}


def _scale(unit: str) -> float:
    from .dataset import UNIT_SCALE

    return UNIT_SCALE[unit]


def validation_metrics(result, dataset) -> dict:
    """Validation of ``result`` (result.yaml or its folder) on the held-out ``dataset``:
    ``factorcal.validate.validate(result, dataset)``'s metrics when that module exists, and
    always the held-out residuals of :func:`held_out_residuals`. The dict the report renders:
    ``{"metrics": {name: {"value": float, "unit": str, "per_sample": [float] (optional)}},
    "dataset": str, "source": str, ...}``."""
    held = held_out_residuals(result, dataset)
    try:
        from .validate import flat_metrics, validate
    except ModuleNotFoundError as err:
        if err.name not in ("factorcal.validate",):
            raise
        return held
    doc = validate(result, dataset)
    out = {k: v for k, v in doc.items() if k != "metrics"}
    out["metrics"] = {**flat_metrics(doc), **held["metrics"]}
    out.setdefault("dataset", held["dataset"])
    out["source"] = "factorcal.validate and held-out residuals"
    return out


def write_validation(validation: dict, out_dir):
    """``validation.yaml`` in ``out_dir`` (the report shows it again on a later run)."""
    from pathlib import Path

    import yaml

    from .files import write_atomic

    path = Path(out_dir) / VALIDATION_FILE
    from .validate import _plain  # numpy scalars and arrays as plain Python for YAML

    write_atomic(path, yaml.safe_dump(_plain(validation), sort_keys=False))
    return path


