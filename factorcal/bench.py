"""``factorcal bench``: accuracy against every baseline and the Cramér-Rao bound, real data, and
speed, side by side in one run (Markdown tables on stdout, everything in ``bench.json``).

Accuracy: every rig is simulated for a range of seeds; factorcal's joint solve and each baseline
run on the same files. Beside them the Cramér-Rao bound of the rig's noise: the marginal
covariance of the graph linearised at the TRUE values with unit weights (the Fisher information
of the stated Gaussian noise; nuisance unknowns that truth.yaml does not carry, such as a
per-view board pose, stay at the joint estimate). Efficiency = trace(CRLB) / MSE per unknown.

Targets (printed, never asserted in tests): joint RMS error <= 1.1 x sqrt(trace CRLB); >= 3x
lower than the best baseline where one exists; mean NEES inside its 99 % chi-square band;
detection <= 2 ms/frame; a 3,000-frame joint solve with marginals <= 1 s; growth from 300 to
3,000 frames <= 12x.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np
import yaml

from factorcal.datasets.rigs import RIGS, simulate

from .dataset import load_dataset
from .engine import make_factor, write_values
from .files import write_atomic
from .montecarlo import MM, nees, nees_band, pose_error, truth_matrix, variable_error
from .solve import calibrate

#: the real recordings (shared/data beside the checkout); FACTORCAL_DATA overrides
DATA = Path(os.environ.get("FACTORCAL_DATA",
                           Path(__file__).resolve().parents[2] / "shared" / "data"))
TARGET_CRLB_RATIO = 1.1
TARGET_BASELINE_RATIO = 3.0
TARGET_DETECTION_MS = 2.0
TARGET_SOLVE_3000_S = 1.0
TARGET_SOLVE_10000_S = 4.0
TARGET_GROWTH = 10.0  # issue 13: 300 -> 3,000 frames at most 10x
TARGET_WHOLE_JOB_S = 10.0
#: frames of seed 002's whole job (images to report.html); --quick: a small recording
WHOLE_JOB_FRAMES, WHOLE_JOB_FRAMES_QUICK = 3000, 30
#: rigs of the accuracy table (seed 002's phantoms and cell, seed 004's BXp and hand-eye,
#: seed 003's dual robot and pointer touch, seed 002's tracker-robot AX = YB)
ACCURACY_RIGS = ("zphantom_tracked", "crosswire_tracked", "sphere_tracked", "bxp", "handeye",
                 "handeye_fixed", "dual_robot", "tracker_robot", "tracker_robot_points",
                 "pointer_touch", "robotic_us", "dual_robot_depth")
SCALING_FRAMES = (300, 1000, 3000, 10000)


# --- accuracy ------------------------------------------------------------------------------------


def truth_values(solution, truth: dict) -> dict:
    """The joint estimate with every variable that truth.yaml carries replaced by its truth
    (SI): the linearisation point of the Cramér-Rao bound."""
    out = dict(solution.values)
    for v in solution.problem.variables.values():
        if v.kind == "pose_sample":
            continue
        e = variable_error(solution, v, truth) if _in_truth(v, truth) else None
        if e is None:
            continue
        x = solution.values[v.name]
        if v.kind == "pose":
            T = gtsam.Pose3(gtsam.Rot3(x[0]), x[1]).compose(gtsam.Pose3.Expmap(e))
            out[v.name] = (T.rotation().matrix(), T.translation())
        else:
            out[v.name] = x + e
    return out


def _in_truth(v, truth) -> bool:
    section = {"pose": "transforms", "spacing": "pixel_spacing", "point": "points",
               "intrinsics": "intrinsics"}.get(v.kind)
    key = v.name if v.kind == "pose" else v.ref
    return bool(section) and key in (truth.get(section) or {})


def crlb(solution, truth: dict) -> dict:
    """Cramér-Rao bound per variable (GTSAM tangent order, SI): the marginal covariance at the
    true values, no robust weights."""
    problem = solution.problem
    saved = problem.noise.weights
    problem.noise.weights = np.ones_like(saved)
    try:
        graph = gtsam.NonlinearFactorGraph()
        graph.add(make_factor(problem))
        marginals = gtsam.Marginals(graph, write_values(problem, truth_values(solution, truth)))
        return {v.name: marginals.marginalCovariance(v.key)
                for v in problem.variables.values() if v.kind != "pose_sample"}
    finally:
        problem.noise.weights = saved


def baseline_methods(rig: str) -> dict:
    """method name -> fn(dataset) -> {estimate name: 4x4 matrix (m) or (R, t)}: the registry
    of factorcal.baselines_us (OpenCV's hand-eye and robot-world methods, seed 002's similar
    triangles, PLUS's LSQR, seed 004's gradient descent, seed 003's sequential recipe)."""
    from .baselines_us import BASELINES

    return dict(BASELINES.get(rig, {}))


def _baseline_error(est, truth: dict, name: str) -> np.ndarray:
    """A baseline's estimate (4x4, m, or (R, t)) against the truth: T_true = T_est * Exp(e)."""
    R, t = est if isinstance(est, tuple) else (np.asarray(est)[:3, :3], np.asarray(est)[:3, 3])
    return pose_error(np.asarray(R), np.asarray(t, float).reshape(3), truth_matrix(truth, name))


def accuracy(rig: str, seeds, workdir: Path, progress=None) -> dict:
    """Per unknown pose of the rig: joint and baseline RMS errors, CRLB, efficiency, NEES."""
    per: dict = {}
    methods = baseline_methods(rig)
    for seed in seeds:
        d = Path(workdir) / f"{rig}_{seed}"
        simulate(rig, d, seed=seed)
        truth = yaml.safe_load((d / "truth.yaml").read_text())
        ds = load_dataset(d)
        sol = calibrate(ds)
        bound = crlb(sol, truth)
        for v in sol.problem.variables.values():
            if v.kind != "pose" or v.name not in truth["transforms"]:
                continue
            row = per.setdefault(v.name, {"err": {}, "crlb": [], "nees": []})
            row["err"].setdefault("factorcal joint", []).append(variable_error(sol, v, truth))
            row["crlb"].append(np.diag(bound[v.name]))
            row["nees"].append(nees(sol, v, truth))
        for name, fn in methods.items():
            try:
                found = fn(load_dataset(d))
            except Exception as err:  # a baseline that fails on a seed is a finding, not a crash
                found = {}
                per.setdefault("_failures", []).append(f"{name} seed {seed}: {err}")
            for var, est in found.items():
                if var in per and var in truth["transforms"]:
                    per[var]["err"].setdefault(name, []).append(
                        _baseline_error(est, truth, var))
        if progress:
            progress.update(1)
    failures = per.pop("_failures", [])
    out = {}
    n = len(list(seeds))
    for var, row in per.items():
        c = np.mean(row["crlb"], axis=0)
        crlb_t, crlb_r = np.sqrt(c[3:].sum()) / MM, np.degrees(np.sqrt(c[:3].sum()))
        methods_out = {}
        for name, errs in row["err"].items():
            e = np.asarray(errs)
            methods_out[name] = {
                "runs": len(e),
                "rms_translation_mm": float(np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, 1))) / MM),
                "rms_rotation_deg": float(np.degrees(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, 1))))),
            }
        j = methods_out["factorcal joint"]
        lo, hi = nees_band(6, n)
        out[var] = {
            "methods": methods_out,
            "crlb_translation_mm": float(crlb_t), "crlb_rotation_deg": float(crlb_r),
            "efficiency_translation": float((crlb_t / j["rms_translation_mm"]) ** 2),
            "efficiency_rotation": float((crlb_r / j["rms_rotation_deg"]) ** 2),
            "nees_mean": float(np.mean(row["nees"])), "nees_band": [float(lo), float(hi)],
        }
    return {"seeds": n, "unknowns": out, "failures": failures}


def accuracy_tables(results: dict) -> list[str]:
    lines = ["## Accuracy (Monte Carlo, same data for every method)", "",
             "| rig | unknown | method | RMS translation | RMS rotation | ratio to joint "
             "(trans, rot) |", "|---|---|---|---|---|---|"]
    for rig, res in results.items():
        for var, u in res["unknowns"].items():
            j = u["methods"]["factorcal joint"]
            for name, m in u["methods"].items():
                rt = m["rms_translation_mm"] / j["rms_translation_mm"]
                rr = m["rms_rotation_deg"] / j["rms_rotation_deg"]
                lines.append(f"| {rig} | {var} | {name} | {m['rms_translation_mm']:.3f} mm | "
                             f"{m['rms_rotation_deg']:.3f} deg | {rt:.2f}, {rr:.2f} |")
    lines += ["", "Joint RMS / sqrt(trace CRLB): 1 is the bound; a Monte Carlo RMS over n seeds "
              "of a 3-dof error is itself uncertain by about 1/sqrt(6 n) (16 seeds: 10 %).",
              "", "| rig | unknown | seeds | joint RMS / sqrt(tr CRLB) (trans, rot) | "
              "efficiency CRLB/MSE (trans, rot) | mean NEES [99 % band] | best baseline / "
              "joint (trans, rot) |", "|---|---|---|---|---|---|---|"]
    for rig, res in results.items():
        for var, u in res["unknowns"].items():
            j = u["methods"]["factorcal joint"]
            q_t = j["rms_translation_mm"] / u["crlb_translation_mm"]
            q_r = j["rms_rotation_deg"] / u["crlb_rotation_deg"]
            lo, hi = u["nees_band"]
            base = [m for n, m in u["methods"].items() if n != "factorcal joint"]
            if base:
                bt = min(m["rms_translation_mm"] for m in base) / j["rms_translation_mm"]
                br = min(m["rms_rotation_deg"] for m in base) / j["rms_rotation_deg"]
                btxt = f"{bt:.2f}, {br:.2f}"
            else:
                btxt = "no baseline"
            lines.append(f"| {rig} | {var} | {res['seeds']} | {q_t:.2f}, {q_r:.2f} | "
                         f"{u['efficiency_translation']:.2f}, {u['efficiency_rotation']:.2f} | "
                         f"{u['nees_mean']:.2f} [{lo:.2f}, {hi:.2f}] | {btxt} |")
        for f in res["failures"]:
            lines.append(f"\nbaseline failure: {f}")
    return lines


def accuracy_targets(results: dict) -> list[dict]:
    out = []
    for rig, res in results.items():
        for var, u in res["unknowns"].items():
            j = u["methods"]["factorcal joint"]
            q = max(j["rms_translation_mm"] / u["crlb_translation_mm"],
                    j["rms_rotation_deg"] / u["crlb_rotation_deg"])
            out.append(_target(f"{rig} {var}: joint RMS <= {TARGET_CRLB_RATIO} x CRLB",
                               q, f"{q:.2f} x", q <= TARGET_CRLB_RATIO))
            lo, hi = u["nees_band"]
            out.append(_target(f"{rig} {var}: mean NEES inside its 99 % band", u["nees_mean"],
                               f"{u['nees_mean']:.2f} in [{lo:.2f}, {hi:.2f}]",
                               lo <= u["nees_mean"] <= hi))
            base = [m for n, m in u["methods"].items() if n != "factorcal joint"]
            if base:
                ratio = min(min(m["rms_translation_mm"] for m in base) / j["rms_translation_mm"],
                            min(m["rms_rotation_deg"] for m in base) / j["rms_rotation_deg"])
                out.append(_target(f"{rig} {var}: >= {TARGET_BASELINE_RATIO} x lower than the "
                                   "best baseline (worse of translation, rotation)", ratio,
                                   f"{ratio:.2f} x", ratio >= TARGET_BASELINE_RATIO))
    return out


def _target(name, value, shown, holds) -> dict:
    return {"target": name, "value": float(value), "shown": shown, "holds": bool(holds)}


# --- real data -----------------------------------------------------------------------------------


def opencv_chessboard(workdir: Path) -> dict | None:
    """factorcal on OpenCV's left*.jpg against cv2.calibrateCamera on the same corners and
    OpenCV's shipped result; held-out RMS of the last 3 views (PnP with the intrinsics)."""
    import cv2

    from .detect_board import chessboard_dataset

    images = DATA / "opencv_left_chessboard"
    if not (images / "left_intrinsics.yml").is_file():
        return None
    ds_dir = Path(workdir) / "left"
    chessboard_dataset(images, 6, 9, 25.0, ds_dir)
    ds = load_dataset(ds_dir)
    obs = ds.observations[0]
    board = ds.targets["board"].board_points()
    times = np.unique(obs.t)
    held, train = times[-3:], times[:-3]

    def views(ts):
        return ([board[obs.corner[obs.t == t]].astype(np.float32) for t in ts],
                [obs.uv[obs.t == t].astype(np.float32).reshape(-1, 1, 2) for t in ts])

    def held_rms(K, dist):
        errs = []
        for t in held:
            sel = obs.t == t
            _, rv, tv = cv2.solvePnP(board[obs.corner[sel]], obs.uv[sel], K, dist)
            uv, _ = cv2.projectPoints(board[obs.corner[sel]], rv, tv, K, dist)
            errs.append(np.linalg.norm(uv.reshape(-1, 2) - obs.uv[sel], axis=1))
        return float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))

    obj, img = views(times)
    rms_cv, K_cv, d_cv, _, _, std_cv, _, _ = cv2.calibrateCameraExtended(
        obj, img, (640, 480), None, None)
    obj_t, img_t = views(train)
    _, K_cv_t, d_cv_t, _, _ = cv2.calibrateCamera(obj_t, img_t, (640, 480), None, None)
    fs = cv2.FileStorage(str(images / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K_ship = fs.getNode("camera_matrix").mat()
    out = {"opencv calibrateCamera": {
        "fx": K_cv[0, 0], "fy": K_cv[1, 1], "cx": K_cv[0, 2], "cy": K_cv[1, 2],
        "std": [float(x) for x in np.ravel(std_cv)[:4]], "rms_px": rms_cv,
        "held_out_rms_px": held_rms(K_cv_t, d_cv_t)},
        "opencv shipped left_intrinsics.yml": {"fx": K_ship[0, 0], "fy": K_ship[1, 1],
                                               "cx": K_ship[0, 2], "cy": K_ship[1, 2]}}
    lines = (ds_dir / "corners.csv").read_text().splitlines()
    train_dir = Path(workdir) / "left_train"
    train_dir.mkdir(exist_ok=True)
    (train_dir / "dataset.yaml").write_text((ds_dir / "dataset.yaml").read_text())
    (train_dir / "corners.csv").write_text("\n".join(
        [lines[0]] + [ln for ln in lines[1:] if float(ln.split(",")[0]) not in held]) + "\n")
    for robust in ("trim", "none"):
        sol = calibrate(ds_dir, robust=robust)
        x = sol.values["intrinsics/cam"]
        std = np.sqrt(np.diag(sol.covariance["intrinsics/cam"]))
        xt = calibrate(train_dir, robust=robust).values["intrinsics/cam"]
        Kt = np.array([[xt[0], 0, xt[2]], [0, xt[1], xt[3]], [0, 0, 1.0]])
        out[f"factorcal ({robust})"] = {
            "fx": x[0], "fy": x[1], "cx": x[2], "cy": x[3], "std": [float(s) for s in std[:4]],
            "rms_px": sol.residuals["cam/board"]["rms_px"], "held_out_rms_px": held_rms(Kt, xt[4:])}
    return {k: {kk: (float(vv) if np.isscalar(vv) else vv) for kk, vv in v.items()}
            for k, v in out.items()}


def chessboard_table(res: dict | None) -> list[str]:
    if res is None:
        return ["## OpenCV chessboard images: not found under shared/data"]
    lines = ["## OpenCV left*.jpg (13 views, 9x6, 25 mm): intrinsics", "",
             "| method | fx | fy | cx | cy | RMS px | held-out RMS px (last 3 views) |",
             "|---|---|---|---|---|---|---|"]
    for name, r in res.items():
        sd = r.get("std")
        cells = [f"{r[k]:.2f}" + (f" ± {sd[i]:.2f}" if sd else "")
                 for i, k in enumerate(("fx", "fy", "cx", "cy"))]
        rms = f"{r['rms_px']:.3f}" if "rms_px" in r else "0.39 (shipped)"
        held = f"{r['held_out_rms_px']:.3f}" if "held_out_rms_px" in r else ""
        lines.append(f"| {name} | {' | '.join(cells)} | {rms} | {held} |")
    return lines


def plus_recordings(workdir: Path) -> dict | None:
    """factorcal on PLUS's fCal recordings from its own segmentation: calibrate on half the
    frames, validate on the other (held-out) half with PLUS's own 3-D middle-wire metric and
    the per-wire 2-D error; PLUS's matrix is scored by the same code on the same frames."""
    from .detect_wires import write_observations
    from .plus import import_plus
    from .result import write_result
    from .validate import holdout_split, validate

    base = DATA / "plus_fcal_nwire"
    pairs = {"1.2": ("fCal_Test_Calibration_3NWires.igs.mha",
                     "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml", (1.155, 0.520)),
             "2.0": ("fCal_Test_Calibration_3NWires_fCal2.0.igs.mha",
                     "PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml", (0.479, 0.227))}
    if not all((base / s).is_file() and (base / c).is_file() for s, c, _ in pairs.values()):
        return None
    out = {}
    for version, (seq, cfg, published) in pairs.items():
        d = Path(workdir) / f"plus_{version}"
        import_plus(base / cfg, base / seq, d)
        summary = write_observations(d, progress=False)
        train, held = holdout_split(d, Path(workdir) / f"plus_{version}_train",
                                    Path(workdir) / f"plus_{version}_held", every=2)
        sol = calibrate(train)
        res_dir = Path(workdir) / f"plus_{version}_result"
        write_result(sol, res_dir)
        mine = validate(res_dir, held)
        plus = validate(_plus_result(res_dir, version), held)
        out[version] = {
            "frames": summary["usable"], "segmented": summary["found"],
            "segmentation_ms_per_frame": summary["ms_per_frame"],
            "plus_published_calibration_frames_mm": list(published),
            "std": _std_of(sol),
            "held_out_factorcal": _nwire(mine), "held_out_plus_matrix": _nwire(plus)}
    return out


def _nwire(doc: dict) -> dict:
    m = next(m for m in doc["metrics"].values() if m["kind"] == "nwire")
    r = m.get("reprojection_3d", {})
    return {"3d_mean": r.get("mean"), "3d_std": r.get("std"),
            "inplane_mean": m["inplane"]["mean"], "inplane_std": m["inplane"]["std"]}


def _plus_result(res_dir: Path, version: str) -> dict:
    """Our result document with Image -> Probe replaced by PLUS's published matrix (scale
    inside: column norms = spacing, the polar rotation, baselines_us.decompose_scaled)."""
    from .baselines_us import decompose_scaled
    from .plus import PLUS_IMAGE_TO_PROBE
    from .validate import load_result

    doc = load_result(res_dir)
    M = np.eye(4)
    M[:3, :] = np.asarray(PLUS_IMAGE_TO_PROBE[version])
    (name,) = [k for k in doc["transforms"] if k.endswith("_image")]
    R, t, spacing = decompose_scaled(M[:3])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    doc["transforms"][name] = {**doc["transforms"][name], "matrix": T.tolist(),
                               "translation": t.tolist()}
    (sensor,) = doc["pixel_spacing"]
    doc["pixel_spacing"][sensor] = {**doc["pixel_spacing"][sensor], "value": list(spacing)}
    return doc




def _std_of(sol) -> dict:
    out = {}
    for name, C in sol.covariance.items():
        if name.startswith("T_"):
            sd = np.sqrt(np.diag(C))
            out[name] = {"translation_mm": [float(x) / MM for x in sd[3:]],
                         "rotation_deg": [float(np.degrees(x)) for x in sd[:3]]}
        elif name.startswith("pixel_spacing"):
            out[name] = [float(x) / MM for x in np.sqrt(np.diag(C))]
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def plus_table(res: dict | None) -> list[str]:
    if res is None:
        return ["## PLUS recordings: not found under shared/data"]
    lines = ["## PLUS fCal recordings: factorcal's own segmentation; half the frames "
             "calibrate, the other half held out; PLUS's matrix scored by the same code", "",
             "| phantom | segmented | ms/frame | held-out 3-D middle-wire (factorcal) | "
             "same, PLUS's matrix | held-out 2-D in-plane (factorcal) | same, PLUS's matrix | "
             "PLUS published (calibration frames) | factorcal sigma T_image (mm, deg) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for v, r in res.items():
        a, b = r["held_out_factorcal"], r["held_out_plus_matrix"]
        std = next((x for k, x in r["std"].items() if k.endswith("_image")), None)
        sd = (f"{np.linalg.norm(std['translation_mm']):.3f} / "
              f"{np.linalg.norm(std['rotation_deg']):.3f}") if std else ""
        p = r["plus_published_calibration_frames_mm"]
        lines.append(
            f"| fCal {v} | {r['segmented']}/{r['frames']} | {r['segmentation_ms_per_frame']:.1f} "
            f"| {a['3d_mean']:.3f} ± {a['3d_std']:.3f} mm | {b['3d_mean']:.3f} ± {b['3d_std']:.3f}"
            f" mm | {a['inplane_mean']:.3f} ± {a['inplane_std']:.3f} mm | {b['inplane_mean']:.3f}"
            f" ± {b['inplane_std']:.3f} mm | {p[0]:.3f} ± {p[1]:.3f} mm | {sd} |")
    return lines


# --- PLUS recordings validated by contiguous blocks (issue 11) ---------------------------------

#: PLUS's own 3-D middle-wire error on its separate validation recordings (mm, mean and std;
#: shared/data/README.md): the reference the block figures are read against.
PLUS_VALIDATION_RECORDING_MM = {"1.2": (1.247, 0.494), "2.0": (0.540, 0.224)}
BLOCK_METHODS = ("factorcal", "PLUS-LSQR", "PLUS published")


def _variant_default(dataset_dir: Path) -> Path:
    """The imported recording as ``import-plus`` writes it: the noise PLUS does not record
    estimated from the data, the frames' time offset against the tracker estimated and tested
    (issue 11), the phantom registration's stated error in the covariances."""
    return dataset_dir


def _reimported(dataset_dir: Path, suffix: str, **options) -> Path:
    """The same recording imported again with ``import_plus(**options)`` beside it, with the
    same segmentation (us_wires.csv and its observation)."""
    import shutil

    from .plus import SUMMARY_FILE, import_plus

    rec = yaml.safe_load((Path(dataset_dir) / SUMMARY_FILE).read_text())
    out = Path(dataset_dir).parent / f"{Path(dataset_dir).name}_{suffix}"
    if out.exists():
        shutil.rmtree(out)
    import_plus(rec["config"], rec["sequence"], out, copy_sequence=False, **options)
    shutil.copy(Path(dataset_dir) / "us_wires.csv", out / "us_wires.csv")
    doc = yaml.safe_load((out / "dataset.yaml").read_text())
    from .pipeline import default_observation

    doc["observations"] = [default_observation(doc)]
    (out / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def _variant_guessed(dataset_dir: Path) -> Path:
    """The import as it was before noise estimation: PLUS's missing tracker noise guessed as
    0.1 mm / 0.1 deg and the detection as 1 px, stated; no time offset; the registration
    exact."""
    return _reimported(dataset_dir, "guessed", noise="stated", time_offset=None)


def _variant_estimated(dataset_dir: Path) -> Path:
    """The noise estimated from the data (and the registration's stated error), no time
    offset."""
    return _reimported(dataset_dir, "estimated", noise="estimate", time_offset=None)


#: Calibration variants of the block section, each ``(name, fn)``: ``fn`` takes the imported,
#: segmented dataset folder and returns the folder to calibrate (the same one, or a re-import
#: beside it: ``_reimported``). Every variant is cut, calibrated and scored the same way.
BLOCK_VARIANTS = [("guessed noise, no offset", _variant_guessed),
                  ("noise estimated, no offset", _variant_estimated),
                  ("default: noise estimated + time offset", _variant_default)]


def _lsqr_result(res_dir: Path, cal_dir: Path) -> dict:
    """Our result document with Image -> Probe and the spacing replaced by the PLUS-LSQR
    baseline fitted on the same calibration block (``baselines_us.zphantom_plus_lsqr``)."""
    from .baselines_us import zphantom_plus_lsqr
    from .validate import load_result

    doc = load_result(res_dir)
    est = zphantom_plus_lsqr(load_dataset(cal_dir))
    (name,) = [k for k in doc["transforms"] if k.endswith("_image")]
    T = np.array(est[name], float)
    T[:3, 3] /= MM
    doc["transforms"][name] = {**doc["transforms"][name], "matrix": T.tolist(),
                               "translation": T[:3, 3].tolist()}
    (sensor,) = doc["pixel_spacing"]
    doc["pixel_spacing"][sensor] = {**doc["pixel_spacing"][sensor],
                                    "value": (np.asarray(est["pixel_spacing"]) / MM).tolist()}
    return doc


def _no_time_offset(doc: dict) -> dict:
    """A baseline's result scored as it was fitted: the streams at the frame times (dt = 0),
    whatever time offset factorcal's variant found."""
    for v in (doc.get("time_offsets") or {}).values():
        v.update(value=0.0, std=0.0)
    return doc


def _block_figures(doc: dict) -> dict:
    """The N-wire figures of one held-out validation: 3-D middle-wire error (best 95 %), its
    offset and scatter, the point-to-wire distance and the in-plane error (mm)."""
    m = next(m for m in doc["metrics"].values() if m["kind"] == "nwire")
    r, dec = m.get("reprojection_3d", {}), m.get("reprojection_3d_decomposition", {})
    return {"3d_mean": r.get("mean"), "3d_std": r.get("std"), "offset": dec.get("offset"),
            "scatter": dec.get("scatter"), "point_to_wire": m["point_to_wire"].get("mean"),
            "inplane_mean": m["inplane"]["mean"]}


def _estimated(result_path: Path) -> dict:
    """What a variant estimated besides the calibration: time offsets (s) and whatever the
    result reports under ``noise`` (estimated noise levels), as written."""
    doc = yaml.safe_load(Path(result_path).read_text())
    return {k: doc[k] for k in ("time_offsets", "noise") if k in doc}


def plus_block_validation(workdir: Path, variants=None, blocks=(2, 4)) -> dict | None:
    """PLUS's fCal 1.2 and 2.0 recordings validated by contiguous blocks: per variant of the
    calibration (``BLOCK_VARIANTS``), ``validate.block_validation`` cuts the recording in
    halves and quarters, calibrates factorcal on each block and scores it on the rest (the
    other half; the other three quarters); PLUS's LSQR baseline fitted on the same block and
    PLUS's published matrix (fitted by PLUS on the whole recording, so not held out for it)
    are scored on the same held-out frames by the same code (the baselines with the streams at
    the frame times, as they were fitted; factorcal with the time offset its variant may have
    estimated). Per block and method: the 3-D
    middle-wire error, its mean offset and its scatter about it, the point-to-wire distance;
    per split the NEES between the blocks' factorcal calibrations and the held-out chi2/dof.
    None when the recordings are not there."""
    from .detect_wires import write_observations
    from .plus import import_plus
    from .validate import block_validation, validate

    base = DATA / "plus_fcal_nwire"
    pairs = {"1.2": ("fCal_Test_Calibration_3NWires.igs.mha",
                     "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml"),
             "2.0": ("fCal_Test_Calibration_3NWires_fCal2.0.igs.mha",
                     "PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml")}
    if not all((base / s).is_file() and (base / c).is_file() for s, c in pairs.values()):
        return None
    out: dict = {}
    for version, (seq, cfg) in pairs.items():
        imported = Path(workdir) / f"plus_{version}"
        import_plus(base / cfg, base / seq, imported)
        write_observations(imported, progress=False)
        for name, variant in variants or BLOCK_VARIANTS:
            work = Path(workdir) / f"plus_{version}_{name}_blocks"
            doc = block_validation(variant(imported), work, blocks)
            splits = []
            for sp in doc["splits"]:
                rows = []
                for c in sp["calibrations"]:
                    if "error" in c:
                        rows.append({"block": c["block"], "held_out": c["held_out"],
                                     "error": c["error"]})
                        continue
                    k_dir = work / f"k{sp['blocks']}"
                    held = k_dir / "blocks" / f"block{c['held_out']}"
                    res = work / c["result"]
                    figures = {
                        "factorcal": _block_figures(c),
                        "PLUS-LSQR": _block_figures(validate(_no_time_offset(
                            _lsqr_result(res.parent, work / c["dataset"])), held)),
                        "PLUS published": _block_figures(validate(_no_time_offset(
                            _plus_result(res.parent, version)), held))}
                    k = c["consistency"]
                    rows.append({"block": c["block"], "held_out": c["held_out"],
                                 "figures": figures, "chi2_per_dof": k.get("chi2_per_dof"),
                                 "outlier_share": k.get("outlier_share"),
                                 "estimated": _estimated(res)})
                splits.append({"blocks": sp["blocks"], "rows": rows,
                               "nees_between_blocks": sp["nees_between_blocks"]})
            out.setdefault(version, {})[name] = splits
    return out


def _estimated_text(rows) -> str:
    """Per block what its variant estimated: time offsets in ms, estimated noise levels (a "?"
    marks a level the data hardly determine)."""
    out = []
    for r in rows:
        e = r.get("estimated") or {}
        parts = [f"dt {name} {1e3 * v['value']:+.1f} ± {1e3 * v['std']:.1f} ms"
                 for name, v in (e.get("time_offsets") or {}).items()]
        est = [n for n in e.get("noise") or [] if n.get("estimated")]
        if est:  # e.g. "sigma_px 1.75 px, tracker_probe.csv rotation 0.095 deg"
            parts.append(", ".join(
                (n["source"].rsplit(" ", 1)[-1] if " (" in n["source"] else n["source"])
                + f" {n['value']:.3g} {n['unit']}"
                + ("?" if n["verdict"] == "weakly determined" else "") for n in est))
        if parts:
            out.append(f"block {r['block']}: {', '.join(parts)}")
    return "; ".join(out)


def _mean_of(rows, method, key):
    v = [r["figures"][method][key] for r in rows if "figures" in r
         and r["figures"][method][key] is not None]
    return float(np.mean(v)) if v else float("nan")


def plus_block_tables(res: dict | None) -> list[str]:
    if res is None:
        return ["## PLUS recordings by blocks: not found under shared/data"]
    methods = " / ".join(BLOCK_METHODS)
    lines = ["## PLUS fCal recordings by contiguous blocks: calibrated on one block, scored "
             "on the rest (the other half; the other three quarters); factorcal, PLUS-LSQR on "
             "the same block, PLUS's published matrix (fitted on the whole recording), all "
             "scored by the same code (mm)", "",
             f"| phantom | variant | blocks | calibrated on -> scored on | 3-D middle-wire "
             f"({methods}) | offset ({methods}) | scatter ({methods}) | point-to-wire "
             f"({methods}) | held-out chi2/dof, outlier rows |",
             "|---|---|---|---|---|---|---|---|---|"]

    def three(r, key):
        return " / ".join(f"{r['figures'][m][key]:.3f}" if r["figures"][m][key] is not None
                          else "-" for m in BLOCK_METHODS)

    for version, variants in res.items():
        for name, splits in variants.items():
            for sp in splits:
                for r in sp["rows"]:
                    where = f"block {r['block']} -> {r['held_out']}"
                    if "error" in r:
                        lines.append(f"| fCal {version} | {name} | {sp['blocks']} | {where} | "
                                     f"refused: {r['error']} | | | | |")
                        continue
                    q = r["chi2_per_dof"]
                    lines.append(
                        f"| fCal {version} | {name} | {sp['blocks']} | {where} | "
                        f"{three(r, '3d_mean')} | {three(r, 'offset')} | {three(r, 'scatter')} "
                        f"| {three(r, 'point_to_wire')} | "
                        f"{'-' if q is None else f'{q:.2f}'}, "
                        f"{100 * (r['outlier_share'] or 0):.0f} % |")
    lines += ["", "Mean over the blocks of each split, and the NEES between the blocks' "
              "factorcal calibrations (mean over pairs, 99 % band; expected 6 for a pose, 2 for "
              "the spacing):",
              "", "| phantom | variant | blocks | method | 3-D middle-wire | offset | scatter | "
              "point-to-wire | 3-D vs PLUS published | NEES between blocks [band] | "
              "estimated |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for version, variants in res.items():
        ref = PLUS_VALIDATION_RECORDING_MM[version]
        for name, splits in variants.items():
            for sp in splits:
                rows = sp["rows"]
                nees = "; ".join(f"{k} {v['mean']:.1f} [{v['band'][0]:.2f}, {v['band'][1]:.1f}]"
                                 for k, v in sp["nees_between_blocks"].items())
                est = _estimated_text(rows)
                for m in BLOCK_METHODS:
                    ratio = _mean_of(rows, m, "3d_mean") / _mean_of(rows, "PLUS published",
                                                                     "3d_mean")
                    lines.append(
                        f"| fCal {version} | {name} | {sp['blocks']} | {m} | "
                        f"{_mean_of(rows, m, '3d_mean'):.3f} | {_mean_of(rows, m, 'offset'):.3f}"
                        f" | {_mean_of(rows, m, 'scatter'):.3f} | "
                        f"{_mean_of(rows, m, 'point_to_wire'):.3f} | {ratio:.2f} | "
                        f"{nees if m == 'factorcal' else ''} | "
                        f"{est if m == 'factorcal' else ''} |")
        lines.append(f"| fCal {version} | PLUS on its separate validation recording | | | "
                     f"{ref[0]:.3f} ± {ref[1]:.3f} | | | | | | |")
    return lines


def rendered_twins(workdir: Path, seed: int = 0) -> list[dict]:
    """Seed 002's three phantoms and seed 004's cross-wire from rendered B-mode frames to a
    result: render the rig's fiducials (datasets.bmode), segment them with factorcal's own
    detectors, calibrate, and compare the probe calibration with the truth in its own sigma.
    The sphere detector is given the true aspect s_u / s_v (as ``detect --sphere --aspect``)."""
    from factorcal.datasets.bmode import render_observations

    from .detect_us import detect_folder, write_observation_csv
    from .detect_wires import detect_frame

    rows = []
    for rig, kind, kw in (("crosswire_tracked", "crosswire", {"n": 80}),
                          ("sphere_tracked", "sphere", {}),
                          ("zphantom_tracked", "wires", {"n": 80}),
                          ("bxp", "crosswire", {})):
        d = simulate(rig, Path(workdir) / f"render_{rig}", seed=seed, **kw)
        truth = yaml.safe_load((d / "truth.yaml").read_text())
        doc = yaml.safe_load((d / "dataset.yaml").read_text())
        obs_file = doc["observations"][0]["file"]
        images = render_observations(d, quiet=True)
        t0 = time.perf_counter()
        if kind == "wires":
            import cv2
            frames = sorted(images.glob("*.png"), key=lambda f: float(f.stem))
            lines, found = ["t,u,v,wire"], 0
            for f in frames:
                det = detect_frame(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE),
                                   params=BMODE_WIRE_PARAMS)
                if det.ok:
                    found += 1
                    lines += [f"{f.stem},{u:.4f},{v:.4f},{j}" for j, (u, v) in
                              enumerate(det.points)]
            (d / obs_file).write_text("\n".join(lines) + "\n")
            n_frames = len(frames)
        else:
            sp = truth["pixel_spacing"]["us"]
            params = {"aspect": sp[0] / sp[1]} if kind == "sphere" else None
            det_rows, summary = detect_folder(images, kind, quiet=True, params=params)
            write_observation_csv(det_rows, d / obs_file)
            found, n_frames = summary["found"], summary["frames"]
        ms = 1e3 * (time.perf_counter() - t0) / max(n_frames, 1)
        sol = calibrate(d)
        name = next(n for n, v in sol.problem.variables.items()
                    if v.kind == "pose" and n.endswith("_image"))
        e = pose_error(*sol.values[name], truth_matrix(truth, name))
        z = e / np.sqrt(np.diag(sol.covariance[name]))
        rows.append({"rig": rig, "frames": n_frames, "found": found, "ms_per_frame": ms,
                     "unknown": name, "error_translation_mm": float(np.linalg.norm(e[3:]) / MM),
                     "error_rotation_deg": float(np.degrees(np.linalg.norm(e[:3]))),
                     "max_abs_z": float(np.abs(z).max())})
    return rows


def rendered_table(rows) -> list[str]:
    lines = ["## From rendered B-mode frames to result (factorcal's own segmentation)", "",
             "| twin | frames found | detection ms/frame | unknown | error (trans, rot) | "
             "max abs error / sigma |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['rig']} | {r['found']}/{r['frames']} | {r['ms_per_frame']:.1f} | "
                     f"{r['unknown']} | {r['error_translation_mm']:.3f} mm, "
                     f"{r['error_rotation_deg']:.3f} deg | {r['max_abs_z']:.2f} |")
    return lines


def seed003_table(res: dict) -> list[str]:
    lines = ["## Seed 003's validation on its twin: calibrated from the boards, scored on held-out "
             "touching pointer tips (robot 0.05 mm / 0.01 deg, corners 0.3 px, contact 0.1 mm)",
             "", "| method | seeds | linear error mean ± std | Z-axis rotation error mean ± std |",
             "|---|---|---|---|"]
    for name, m in res["mean"].items():
        lines.append(f"| {name} | {m['seeds']} | {m['linear_mean']:.3f} ± {m['linear_std']:.3f} "
                     f"mm | {m['z_rotation_mean']:.3f} ± {m['z_rotation_std']:.3f} deg |")
    lines.append("| seed 003 (real KUKA cell, published) | | 2.76 ± 1.16 mm | 0.74 deg |")
    return lines


# --- speed ---------------------------------------------------------------------------------------


def scaling(frames, repeats: int, workdir: Path) -> list[dict]:
    """Solve + marginals (load, initialise, robust LM, marginals) of the Z-phantom +
    checkerboard joint graph (rig robotic_us with its flange camera) at each frame count, and
    the same solve started from its own solution (``initial=``: what a loop that re-solves
    after each new pose pays without the closed-form start)."""
    out = []
    for n in frames:
        d = Path(workdir) / f"scale_{n}"
        simulate("robotic_us", d, seed=0, n=n, camera=True)
        ds = load_dataset(d)
        secs, again, sol = [], [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            sol = calibrate(ds)
            secs.append(time.perf_counter() - t0)
            # the same data re-solved from the solution (a live loop's next solve starts where
            # the last one ended): the closed-form start is skipped, the robust stages run
            t0 = time.perf_counter()
            calibrate(ds, initial=sol.values)
            again.append(time.perf_counter() - t0)
        out.append({"frames": n, "residuals": sol.problem.n_residuals,
                    "variables": len(sol.problem.variables), "seconds": float(np.median(secs)),
                    "iterations": sol.iterations, "from_solution_seconds": float(np.median(again))})
    return out


def cold_start(workdir: Path, n: int) -> dict:
    """The n-frame solve of ``scaling`` in a new process: seconds to import factorcal (numpy,
    gtsam, OpenCV, SciPy), of its first solve and of a second and third one in the same process
    (what a long-lived process, e.g. a robot loop re-solving after each pose, pays from then
    on), and whether each took the compiled kernels (factors._kernels: a second large problem
    takes them, and pays numba's load). Then the kernels' own cold costs, each in a new process
    with ``FACTORCAL_KERNELS=1`` (kernels from the first solve on): compiling them (an empty
    numba cache, as at a fresh install's first use) and loading them from the cache."""
    import subprocess
    import sys
    import tempfile

    code = (
        "import time, json; t0 = time.perf_counter()\n"
        "from factorcal.dataset import load_dataset\n"
        "from factorcal.solve import calibrate\n"
        "t1 = time.perf_counter(); ds = load_dataset(%r)\n"
        "t = [time.perf_counter()]; kernels = []\n"
        "for _ in range(%d):\n"
        "    kernels.append(calibrate(ds).problem.kernels); t.append(time.perf_counter())\n"
        "print(json.dumps({'import_s': t1 - t0, 'load_s': t[0] - t1, "
        "'solves_s': [b - a for a, b in zip(t, t[1:])], 'kernels': kernels}))\n")
    data = str(Path(workdir) / f"scale_{n}")

    def child(solves, **extra):
        env = {**user_env(), **extra}
        p = subprocess.run([sys.executable, "-c", code % (data, solves)], capture_output=True,
                           text=True, env=env)
        if p.returncode != 0:
            raise RuntimeError(f"cold start: exit {p.returncode}: {p.stderr}")
        return json.loads(p.stdout.strip().splitlines()[-1])

    subprocess.run([sys.executable, "-c", "import factorcal.dataset, factorcal.solve"],
                   capture_output=True, env=user_env())  # compiles them: untimed
    row = child(3)
    with tempfile.TemporaryDirectory() as cache:
        compiling = child(1, FACTORCAL_KERNELS="1", NUMBA_CACHE_DIR=cache)
        cached = child(1, FACTORCAL_KERNELS="1", NUMBA_CACHE_DIR=cache)
    return {"frames": n, "import_s": row["import_s"], "load_s": row["load_s"],
            "first_s": row["solves_s"][0], "second_s": row["solves_s"][1],
            "third_s": row["solves_s"][2], "kernels": row["kernels"],
            "kernels_compiling_first_s": compiling["solves_s"][0],
            "kernels_cached_first_s": cached["solves_s"][0]}


def cold_table(row: dict) -> list[str]:
    def solve(key, k):
        took = row["kernels"][k]
        return f"{row[key]:.2f} s ({'kernels' if took else 'numpy'})"

    return [f"Cold and warm, {row['frames']:,} frames in a new process: imports "
            f"{row['import_s']:.2f} s, loading the dataset {row['load_s']:.2f} s, first solve "
            f"{solve('first_s', 0)}, second {solve('second_s', 1)}, third "
            f"{solve('third_s', 2)} (the compiled kernels from a process's second large "
            "problem on, numba's load in that one's time; the table above: warm, in the "
            "bench's process). A first solve on the kernels (FACTORCAL_KERNELS=1): "
            f"{row['kernels_compiling_first_s']:.2f} s compiling them (an empty numba cache: "
            f"once per install), {row['kernels_cached_first_s']:.2f} s loading them from the "
            "cache."]


def scaling_table(rows: list[dict]) -> list[str]:
    lines = ["## Speed: solve + marginals, Z phantom + checkerboard joint graph "
             "(robotic_us with a flange camera: 5 poses, spacing, intrinsics)", "",
             "| frames | residuals | median seconds | LM iterations (all IRLS rounds) | "
             "re-solved from the solution, median seconds |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['frames']} | {r['residuals']} | {r['seconds']:.2f} | "
                     f"{r['iterations']} | {r['from_solution_seconds']:.2f} |")
    return lines


def detection_speed(workdir: Path) -> list[dict]:
    """Detection ms/frame per phantom: PLUS's real N-wire frames (820x616), and 640x480
    rendered frames of each phantom when the renderer is present."""
    rows = []
    seq_path = DATA / "plus_fcal_nwire" / "fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"
    if seq_path.is_file():
        from .detect_wires import detect_frame
        from .plus import read_sequence
        seq = read_sequence(seq_path)
        imgs = [seq.images[k] for k in range(min(len(seq), 60))]
        rows.append(_time_frames("N-wire (PLUS fCal 2.0, real)", imgs, detect_frame))
    import cv2

    from factorcal.datasets import bmode

    from . import detect_us
    rng = np.random.default_rng(0)
    pts = [(rng.uniform(200, 440), rng.uniform(150, 350)) for _ in range(30)]
    rows.append(_time_frames("cross-wire (rendered 640x480)",
                             [bmode.render_frame(points_px=[p], rng=rng) for p in pts],
                             detect_us.detect_crosswire))
    circ = [(u, v, rng.uniform(40, 120)) for u, v in pts]
    rows.append(_time_frames("sphere (rendered 640x480)",
                             [bmode.render_frame(circles_px=[c], rng=rng) for c in circ],
                             detect_us.detect_sphere))
    # Z phantom: the zphantom_tracked rig's own wire pixels, rendered
    from .detect_wires import detect_frame
    d = simulate("zphantom_tracked", Path(workdir) / "zph_render", seed=0, n=30)
    bmode.render_observations(d, quiet=True)
    imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in sorted((d / "images").glob("*.png"))]
    rows.append(_time_frames("Z phantom (rendered 640x480)", imgs,
                             lambda im: detect_frame(im, params=BMODE_WIRE_PARAMS)))
    return rows


def decode_speed(workdir: Path) -> list[dict]:
    """Reading a 640x480 PNG frame (ms/frame, one core, CPU time): factorcal.png (what the
    image pipelines read with) against OpenCV's imread, on the Z frames detection_speed
    rendered (OpenCV's imwrite at its defaults: every row Sub-filtered)."""
    import cv2

    from .png import read_grey

    files = sorted((Path(workdir) / "zph_render" / "images").glob("*.png"))
    if not files:
        return []
    return [_time_frames("factorcal.png.read_grey", files, read_grey),
            _time_frames("cv2.imread", files,
                         lambda f: cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))]


def decode_table(rows) -> list[str]:
    lines = ["## Speed: reading a rendered 640x480 PNG frame (ms/frame, one core, CPU time, "
             f"best of {DETECTION_PASSES} passes)", "", "| reader | frames | ms/frame |",
             "|---|---|---|"]
    lines += [f"| {r['phantom']} | {r['frames']} | {r['ms_per_frame']:.2f} |" for r in rows]
    return lines


#: detect_wires settings for the renderer's B-mode frames (finer blur and closing than PLUS's)
BMODE_WIRE_PARAMS = {"blur_sigma": 1.0, "close_radius": 1, "wire_order": "left_to_right"}


#: Detection is timed on one core (OpenCV's threads set to 1 for the run), in this process's
#: CPU time (which a busy machine inflates less than the wall clock), the best of this many
#: passes over the frames.
DETECTION_PASSES = 3


def _time_frames(name, images, fn) -> dict:
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        fn(images[0])  # warm-up (imports, OpenCV's first-call allocations)
        found = sum(bool(getattr(r, "ok", r is not None)) for r in map(fn, images))
        best = np.inf
        for _ in range(DETECTION_PASSES):
            t0 = time.process_time()
            for img in images:
                fn(img)
            best = min(best, (time.process_time() - t0) / len(images))
    finally:
        cv2.setNumThreads(threads)
    return {"phantom": name, "frames": len(images), "found": found,
            "ms_per_frame": float(best * 1e3), "shape": list(np.shape(images[0]))}


def detection_table(rows) -> list[str]:
    lines = ["## Speed: detection (ms/frame, one core, CPU time, best of "
             f"{DETECTION_PASSES} passes)", "",
             "| phantom | image | frames | found | ms/frame |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['phantom']} | {r['shape'][1]}x{r['shape'][0]} | {r['frames']} | "
                     f"{r['found']} | {r['ms_per_frame']:.2f} |")
    return lines


def user_env() -> dict:
    """The environment of a timed child process: this one's, less PYTHONDONTWRITEBYTECODE. A
    user's installed factorcal has its bytecode (pip compiles it at install); where this
    environment forbids writing it, every child would compile factorcal's modules from source
    (0.16 s a process). A timed child's modules are compiled by an untimed run first."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def whole_job(workdir: Path, n: int, repeats: int = 3, warm_up: bool = True) -> dict:
    """Seed 002's whole job as a user runs it: ``factorcal calibrate`` (a new process: start,
    imports, detection of the wires in n rendered B-mode PNGs on every core, labelling,
    solve, covariance, result.yaml and report.html) on a Z-phantom recording of n frames whose
    only observations are its images; the median wall seconds of ``repeats`` runs (each into
    a new folder), as the solve table takes the median of its repeats."""
    import subprocess
    import sys

    from factorcal.datasets.bmode import render_observations

    from .pipeline import frame_workers

    env = user_env()  # and a small job first, untimed, compiles what the job imports

    def recording(name: str, frames: int) -> Path:
        d = simulate("zphantom_tracked", Path(workdir) / name, seed=0, n=frames)
        render_observations(d, quiet=True)
        (d / "us_wires.csv").unlink()
        return d

    def job(d: Path, out: Path) -> float:
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "factorcal", "calibrate", str(d), "--out",
                            str(out), "--quiet"], capture_output=True, text=True, env=env)
        if p.returncode != 0:
            raise RuntimeError(f"whole job: factorcal calibrate exit {p.returncode}: {p.stderr}")
        return time.perf_counter() - t0

    if warm_up:  # (--quick: its figures are no targets)
        job(recording("whole_job_warm_up", 30), Path(workdir) / "whole_job_warm_up_result")
    d = recording("whole_job", n)
    outs = [Path(workdir) / f"whole_job_result_{k}" for k in range(repeats)]
    seconds = [job(d, out) for out in outs]
    return {"frames": n, "seconds": float(np.median(seconds)), "runs_s": seconds,
            "workers": frame_workers(), "report": all((o / "report.html").is_file() for o in outs)}


def whole_job_table(row: dict) -> list[str]:
    return ["## Whole job: rendered Z-phantom PNGs to report.html (`factorcal calibrate`, a new "
            "process)", "", "| frames | detection workers | median wall seconds (runs) | "
            "report.html |", "|---|---|---|---|",
            f"| {row['frames']} | {row['workers']} | {row['seconds']:.1f} ("
            f"{', '.join(f'{x:.1f}' for x in row.get('runs_s', [row['seconds']]))}) | "
            f"{'written' if row['report'] else 'MISSING'} |"]


def speed_targets(scale_rows, det_rows, job=None) -> list[dict]:
    out = []
    if job is not None and job["frames"] == WHOLE_JOB_FRAMES:
        out.append(_target(f"seed 002's whole job, {WHOLE_JOB_FRAMES:,} frames to report.html "
                           f"<= {TARGET_WHOLE_JOB_S} s", job["seconds"],
                           f"{job['seconds']:.1f} s", job["seconds"] <= TARGET_WHOLE_JOB_S))
    by_n = {r["frames"]: r["seconds"] for r in scale_rows}
    if 3000 in by_n:
        out.append(_target(f"3,000-frame joint solve with marginals <= {TARGET_SOLVE_3000_S} s",
                           by_n[3000], f"{by_n[3000]:.2f} s", by_n[3000] <= TARGET_SOLVE_3000_S))
    if 10000 in by_n:
        out.append(_target(f"10,000-frame joint solve with marginals <= {TARGET_SOLVE_10000_S} s",
                           by_n[10000], f"{by_n[10000]:.2f} s",
                           by_n[10000] <= TARGET_SOLVE_10000_S))
    if 300 in by_n and 3000 in by_n:
        g = by_n[3000] / by_n[300]
        out.append(_target(f"growth 300 -> 3,000 frames <= {TARGET_GROWTH} x", g, f"{g:.1f} x",
                           g <= TARGET_GROWTH))
    for r in det_rows:
        out.append(_target(f"detection {r['phantom']} <= {TARGET_DETECTION_MS} ms/frame",
                           r["ms_per_frame"], f"{r['ms_per_frame']:.2f} ms",
                           r["ms_per_frame"] <= TARGET_DETECTION_MS))
    return out


def targets_table(targets) -> list[str]:
    lines = ["## Targets", "", "| target | measured | holds |", "|---|---|---|"]
    for t in targets:
        lines.append(f"| {t['target']} | {t['shown']} | {'yes' if t['holds'] else 'MISSED'} |")
    return lines


# --- active calibration (issue 14) -----------------------------------------------------------------

#: The cells of the active-calibration comparison (factorcal.active.bench_cell) and the rig of
#: the accuracy table whose ``--rigs`` choice selects each.
ACTIVE_CELLS = {"crosswire_robot": "bxp", "sphere_robot": "bxp", "bxp": "bxp",
                "handeye": "handeye", "dual_robot": "dual_robot"}
TARGET_ACTIVE_FIXED = 0.5
TARGET_ACTIVE_RANDOM = 1.0 / 3.0


def active_calibration(workdir: Path, quick: bool = False, rigs=None) -> dict:
    """Poses needed to reach the seed protocol's sigma (its Cramér-Rao bound, worst direction
    of translation and rotation of the unknown of interest) with the active loop (a Session
    driven by a simulated robot, stopped by calibrate's reported sigma), the protocol itself
    and random valid poses of the loop's envelope; the prediction against calibrate and the
    Monte Carlo scatter; the loop's CPU cost per added pose at 10 and 100 poses
    (factorcal.active.compare, monte_carlo, loop_cost)."""
    from . import active

    cells = [c for c, rig in ACTIVE_CELLS.items() if rigs is None or rig in rigs]
    seeds = 1 if quick else 3
    out: dict = {"cells": {}, "cost": [], "seeds": seeds}
    for name in cells:
        runs = []
        for seed in range(seeds):
            bc = active.bench_cell(name, seed, Path(workdir) / f"{name}_{seed}")
            r = active.compare(bc, seed, n_candidates=256 if quick else 512,
                               random_draws=1 if quick else 2,
                               mc_seeds=0 if quick or seed else 8)
            r.pop("active_commanded")
            runs.append(r)
        out["cells"][name] = runs
    if not quick and "bxp" in cells:
        for name in ("bxp", "handeye"):
            bc = active.bench_cell(name, 0, Path(workdir) / f"cost_{name}")
            out["cost"] += [{"cell": name, **row} for row in active.loop_cost(bc)]
    return out


def _median_count(values):
    vals = [v for v in values if v is not None]
    if len(vals) < len(values):
        return None
    return float(np.median(vals))


def active_summary(runs) -> dict:
    fixed = float(np.median([r["fixed"] for r in runs]))
    act = _median_count([r["active"] for r in runs])
    rnd = _median_count([x for r in runs for x in r["random"]])
    ratios = [x for r in runs for x in r["reported_over_predicted"]]
    n0 = float(np.median([r["starter"] for r in runs]))
    return {"fixed": fixed, "active": act, "random": rnd, "starter": n0,
            "active_over_fixed": None if act is None else act / fixed,
            "active_over_random": None if act is None or rnd is None else act / rnd,
            "added_over_random": None if act is None or rnd is None or rnd <= n0
            else (act - n0) / (rnd - n0),
            "reported_over_predicted": float(np.median(ratios)) if ratios else None,
            "loop_cpu_s": float(np.median([r["loop_cpu_s"] for r in runs]))}


def active_table(res: dict) -> list[str]:
    lines = ["## Active calibration: poses to reach the protocol's sigma (median over "
             f"{res['seeds']} seed(s); each count includes the shared starting poses)", "",
             "| cell | unknown | protocol | target (mm / deg) | start | fixed | random | active "
             "| active / fixed | active / random | the same beyond the start | reported / "
             "predicted sigma | loop CPU s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def n(x):
        return "not reached" if x is None else f"{x:.0f}"

    def q(x):
        return "-" if x is None else f"{x:.2f}"

    for name, runs in res["cells"].items():
        s = active_summary(runs)
        r0 = runs[0]
        lines.append(f"| {name} | {r0['interest']} | {r0['protocol']} | "
                     f"{r0['target']['mm']:.3f} / {r0['target']['deg']:.3f} | "
                     f"{n(s['starter'])} | {n(s['fixed'])} | "
                     f"{n(s['random'])} | {n(s['active'])} | {q(s['active_over_fixed'])} | "
                     f"{q(s['active_over_random'])} | {q(s['added_over_random'])} | "
                     f"{q(s['reported_over_predicted'])} | {s['loop_cpu_s']:.1f} |")
    mc_rows = [(name, kind, m) for name, runs in res["cells"].items()
               for kind, m in runs[0].get("monte_carlo", {}).items()]
    if mc_rows:
        lines += ["", "Prediction against the Monte Carlo scatter (the same poses recorded "
                  "again with other noise, calibrated cold; NEES of the unknown of interest):",
                  "", "| cell | pose set | runs | reported / predicted sigma | mean NEES "
                  "under the prediction | under calibrate's covariance | 99 % band | cold "
                  "starts refused / in another minimum |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, kind, m in mc_rows:
            what = "active (next's prediction)" if kind == "active" else "fixed (at the truth)"
            lines.append(f"| {name} | {what} | {m['runs']} | "
                         f"{m['reported_over_predicted']:.3f} | {m['nees_predicted']:.2f} | "
                         f"{m['nees_reported']:.2f} | [{m['band'][0]:.2f}, {m['band'][1]:.2f}] | "
                         f"{m['cold_start_refused']} / {m['cold_start_elsewhere']} |")
    if res["cost"]:
        lines += ["", "Loop cost per added pose (CPU, best of 3):", "",
                  "| cell | poses | add + warm solve ms | next_poses(1) ms | candidates |",
                  "|---|---|---|---|---|"]
        for c in res["cost"]:
            lines.append(f"| {c['cell']} | {c['poses']} | {c['add_solve_s'] * 1e3:.0f} | "
                         f"{c['next_s'] * 1e3:.0f} | {c['candidates']} |")
    return lines


def active_targets(res: dict | None) -> list[dict]:
    out = []
    for name, runs in (res or {}).get("cells", {}).items():
        s = active_summary(runs)
        for key, goal, what in (("active_over_fixed", TARGET_ACTIVE_FIXED, "the protocol"),
                                ("active_over_random", TARGET_ACTIVE_RANDOM, "a random set")):
            x = s[key]
            out.append(_target(f"active {name}: poses <= {goal:.2f} x {what}'s", x,
                               "not reached" if x is None else f"{x:.2f} x",
                               x is not None and x <= goal))
    return out


# --- the command -----------------------------------------------------------------------------------


def run_bench(quick: bool = False, out_dir: Path | None = None, rigs=None, seeds=None,
              quiet: bool = False) -> dict:
    from tqdm import tqdm

    say = (lambda *a, **k: None) if quiet else print
    rigs = [r for r in (rigs or ACCURACY_RIGS) if r in RIGS]
    n_seeds = seeds or (3 if quick else 16)
    frames = SCALING_FRAMES[:2] if quick else SCALING_FRAMES
    report: dict = {"machine": {"platform": platform.platform(), "python":
                                platform.python_version(), "processor": platform.processor()},
                    "quick": quick, "seeds": n_seeds}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        with tqdm(total=len(rigs) * n_seeds, desc="accuracy", disable=quiet, leave=False) as bar:
            acc = {rig: accuracy(rig, range(n_seeds), tmp, bar) for rig in rigs}
        report["accuracy"] = acc
        say("\n".join(accuracy_tables(acc)) + "\n", flush=True)
        report["opencv_chessboard"] = opencv_chessboard(tmp)
        say("\n".join(chessboard_table(report["opencv_chessboard"])) + "\n", flush=True)
        from .validate import dual_robot_touch_comparison
        report["seed003"] = dual_robot_touch_comparison(range(n_seeds), tmp / "seed003")
        say("\n".join(seed003_table(report["seed003"])) + "\n", flush=True)
        if not quick:
            report["rendered"] = rendered_twins(tmp / "rendered")
            say("\n".join(rendered_table(report["rendered"])) + "\n", flush=True)
        report["plus"] = None if quick else plus_recordings(tmp)
        if not quick:
            say("\n".join(plus_table(report["plus"])) + "\n", flush=True)
        report["plus_blocks"] = None if quick else plus_block_validation(tmp / "plus_blocks")
        if not quick:
            say("\n".join(plus_block_tables(report["plus_blocks"])) + "\n", flush=True)
        report["detection"] = detection_speed(tmp)
        say("\n".join(detection_table(report["detection"])) + "\n", flush=True)
        report["png_decode"] = decode_speed(tmp)
        say("\n".join(decode_table(report["png_decode"])) + "\n", flush=True)
        report["scaling"] = scaling(frames, 1 if quick else 3, tmp)
        report["cold_start"] = cold_start(tmp, frames[-1] if quick else 3000)
        say("\n".join(scaling_table(report["scaling"]) + [""] + cold_table(
            report["cold_start"])) + "\n", flush=True)
        report["whole_job"] = whole_job(tmp, WHOLE_JOB_FRAMES_QUICK if quick else
                                        WHOLE_JOB_FRAMES, repeats=1 if quick else 3,
                                        warm_up=not quick)
        say("\n".join(whole_job_table(report["whole_job"])) + "\n", flush=True)
        report["active"] = active_calibration(tmp / "active", quick, rigs)
        say("\n".join(active_table(report["active"])) + "\n", flush=True)
    report["targets"] = accuracy_targets(acc) + speed_targets(
        report["scaling"], report["detection"], report["whole_job"])
    report["targets"] += active_targets(report["active"])
    report["seconds"] = time.perf_counter() - started
    say("\n".join(targets_table(report["targets"])))
    say(f"\nbench took {report['seconds']:.0f} s")
    if out_dir is not None:
        write_atomic(Path(out_dir) / "bench.json",
                     json.dumps(_jsonable(report), indent=1, default=float))
    return report


def add_parser(sub, help_text: str) -> None:
    b = sub.add_parser("bench", help=help_text)
    b.add_argument("--quick", action="store_true", help="3 seeds, small graphs, no PLUS "
                   "(under 2 minutes)")
    b.add_argument("--out", type=Path, default=Path("factorcal-bench"),
                   help="folder for bench.json (default ./factorcal-bench)")
    b.add_argument("--rigs", help="comma-separated rigs (default: all of the accuracy table)")
    b.add_argument("--seeds", type=int, help="seeds per rig (default 16, --quick 3)")
    b.add_argument("--quiet", action="store_true", help="no tables, only bench.json")


def run(args) -> int:
    run_bench(args.quick, args.out, args.rigs.split(",") if args.rigs else None, args.seeds,
              args.quiet)
    if not args.quiet:
        print(f"wrote {args.out / 'bench.json'}")
    return 0
