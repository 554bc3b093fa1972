"""Monte Carlo over simulated rigs: errors against truth, NEES of the reported covariance, time.

``python -m factorcal.montecarlo [--seeds N] [--rigs a,b] [--scaling]`` prints Markdown tables.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np
import yaml

from factorcal.datasets.rigs import RIGS, simulate

from .distributions import mean_chi2_band
from .solve import calibrate

MM = 1e-3
NEES_BAND_PROBABILITY = 0.99


def truth_matrix(truth: dict, name: str) -> np.ndarray:
    """4x4 of ``truth["transforms"][name]`` in metres (truth.yaml is in mm)."""
    M = np.asarray(truth["transforms"][name]["matrix"], float)
    M[:3, 3] *= MM
    return M


def pose_error(R, t, M_true) -> np.ndarray:
    """e with T_true = T_est * Exp(e), GTSAM order (rad, m)."""
    return gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(R), t).between(gtsam.Pose3(M_true)))


def variable_error(solution, variable, truth: dict) -> np.ndarray:
    """Error of one variable in its tangent space, SI: T_true = T_est * Exp(e) for poses
    (GTSAM order, rad and m), truth - estimate for vectors."""
    x = solution.values[variable.name]
    if variable.kind == "pose":
        return pose_error(x[0], x[1], truth_matrix(truth, variable.name))
    if variable.kind == "spacing":
        return np.asarray(truth["pixel_spacing"][variable.ref]) * MM - x
    if variable.kind == "point":
        return np.asarray(truth["points"][variable.ref]) * MM - x
    if variable.kind == "time_offset":  # seconds
        return np.array([truth["time_offsets"][variable.ref]]) - x
    k = truth["intrinsics"][variable.ref]
    return np.array([k["fx"], k["fy"], k["cx"], k["cy"], *k["dist"]]) - x


def nees(solution, variable, truth) -> float:
    e = variable_error(solution, variable, truth)
    return float(e @ np.linalg.solve(solution.covariance[variable.name], e))


def nees_band(dim: int, runs: int, probability: float = NEES_BAND_PROBABILITY):
    """Two-sided band of the mean NEES over ``runs`` independent runs."""
    return mean_chi2_band(dim, runs, probability)


def run_rig(rig: str, seeds, workdir: Path, **rig_kwargs):
    """Simulate and solve a rig for each seed; (solution, truth, seconds) per run."""
    out = []
    for seed in seeds:
        d = Path(workdir) / f"{rig}_{seed}"
        simulate(rig, d, seed=seed, **rig_kwargs)
        t0 = time.perf_counter()
        sol = calibrate(d)
        out.append((sol, yaml.safe_load((d / "truth.yaml").read_text()),
                    time.perf_counter() - t0))
    return out


def rig_table(rig: str, runs) -> list[str]:
    sol0 = runs[0][0]
    lines = []
    for v in sol0.problem.variables.values():
        if v.kind == "pose_sample":
            continue
        errs = np.array([variable_error(s, v, t) for s, t, _ in runs])
        ne = np.array([nees(s, v, t) for s, t, _ in runs])
        lo, hi = nees_band(v.dim, len(runs))
        ok = "yes" if lo <= ne.mean() <= hi else "NO"
        if v.kind == "pose":
            std = np.array([np.sqrt(np.diag(s.covariance[v.name])) for s, _, _ in runs])
            terr = np.sqrt(np.mean(np.sum(errs[:, 3:] ** 2, axis=1))) / MM
            rerr = np.degrees(np.sqrt(np.mean(np.sum(errs[:, :3] ** 2, axis=1))))
            tstd = np.sqrt(np.mean(np.sum(std[:, 3:] ** 2, axis=1))) / MM
            rstd = np.degrees(np.sqrt(np.mean(np.sum(std[:, :3] ** 2, axis=1))))
            err_txt = f"{terr:.3f} mm / {rerr:.3f} deg"
            std_txt = f"{tstd:.3f} mm / {rstd:.3f} deg"
        else:
            unit, scale = {"spacing": ("mm/px", MM), "point": ("mm", MM),
                           "time_offset": ("ms", 1e-3)}.get(v.kind, ("", 1))
            rms = np.sqrt(np.mean(errs**2, axis=0)) / scale
            std = np.sqrt(np.mean([np.diag(s.covariance[v.name]) for s, _, _ in runs], 0))
            err_txt = ", ".join(f"{x:.3g}" for x in rms) + f" {unit}"
            std_txt = ", ".join(f"{x:.3g}" for x in std / scale) + f" {unit}"
        lines.append(f"| {rig} | {v.name} | {err_txt} | {std_txt} | {ne.mean():.2f} "
                     f"[{lo:.2f}, {hi:.2f}] {ok} |")
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m factorcal.montecarlo")
    p.add_argument("--seeds", type=int, default=24)
    p.add_argument("--rigs", default=",".join(RIGS))
    p.add_argument("--scaling", action="store_true",
                   help="also time zphantom_tracked at 300 ... 10,000 frames")
    p.add_argument("--baselines", action="store_true",
                   help="instead: the classic methods (OpenCV hand-eye, seed 002 / PLUS "
                   "Z-phantom, seed 004 BXp, seed 003 dual robot) against the joint solve")
    p.add_argument("--outliers", type=float, default=0.0,
                   help="instead: error with this fraction of gross outliers vs clean, per rig")
    args = p.parse_args(argv)
    if args.outliers > 0:
        return outlier_table(args.rigs.split(","), args.seeds, args.outliers)
    if args.baselines:
        return baselines_table(args.rigs.split(","), args.seeds)
    with tempfile.TemporaryDirectory() as tmp:
        print(f"Monte Carlo, {args.seeds} seeds per rig: RMS error against truth, RMS of the "
              "reported 1-sigma, mean NEES [99 % band]\n")
        print("| rig | unknown | RMS error | reported sigma (RMS) | mean NEES [band] |")
        print("|---|---|---|---|---|")
        timing = []
        for rig in args.rigs.split(","):
            runs = run_rig(rig, range(args.seeds), Path(tmp))
            for line in rig_table(rig, runs):
                print(line, flush=True)
            sec = [r[2] for r in runs]
            timing.append((rig, runs[0][0].problem.n_residuals, np.median(sec)))
        print("\n| rig | residuals | median solve (load + init + LM + marginals) |")
        print("|---|---|---|")
        for rig, m, s in timing:
            print(f"| {rig} | {m} | {s * 1e3:.0f} ms |")
        if args.scaling:
            print("\n| zphantom_tracked frames | residuals | solve (median of 3) | iterations |")
            print("|---|---|---|---|")
            for n in (300, 1000, 3000, 10000):
                runs = run_rig("zphantom_tracked", range(3), Path(tmp), n=n)
                print(f"| {n} | {runs[0][0].problem.n_residuals} | "
                      f"{np.median([r[2] for r in runs]):.2f} s | {runs[0][0].iterations} |",
                      flush=True)


def hand_eye_errors(seeds, workdir: Path) -> dict:
    """method -> (N, 6) errors of T_flange_camera on the handeye rig, the same data for all."""
    from .baselines import hand_eye_baselines
    from .dataset import load_dataset

    out: dict[str, list] = {}
    for seed in seeds:
        d = Path(workdir) / f"handeye_{seed}"
        simulate("handeye", d, seed=seed)
        M = truth_matrix(yaml.safe_load((d / "truth.yaml").read_text()), "T_flange_camera")
        ds = load_dataset(d)
        found = {"factorcal joint": calibrate(ds).values["T_flange_camera"],
                 **hand_eye_baselines(ds)}
        for name, (R, t) in found.items():
            out.setdefault(name, []).append(pose_error(R, t, M))
    return {k: np.asarray(v) for k, v in out.items()}


def baselines_table(rigs, seeds: int):
    """The rigs that have baselines (baselines_us.BASELINES), each method on the same data."""
    from .baselines_us import BASELINES, compare, table

    print(f"Baselines against the joint solve, {seeds} seeds per rig, the same datasets for "
          "all: RMS error against truth and its ratio to the joint solve's (translation, "
          "rotation)\n")
    rows = [row for rig in rigs if rig in BASELINES
            for row in compare(rig, range(seeds), quiet=False)]
    print("\n".join(table(rows)))


def outlier_table(rigs, seeds: int, fraction: float):
    print(f"Gross outliers ({fraction:.0%} of the measurements moved 15-150 px, or stream "
          f"samples 5-20 mm / 2-5 deg), {seeds} seeds, default robust kernel (trim): RMS error "
          "with outliers / clean\n")
    print("| rig | unknown | clean | with outliers | ratio (trans, rot) |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for rig in rigs:
            rms = {}
            for case, f in (("clean", 0.0), ("outliers", fraction)):
                errs: dict[str, list] = {}
                for seed in range(seeds):
                    d = Path(tmp) / f"{rig}_{case}_{seed}"
                    simulate(rig, d, seed=seed, outliers=f)
                    sol = calibrate(d)
                    truth = yaml.safe_load((d / "truth.yaml").read_text())
                    for v in sol.problem.variables.values():
                        if v.kind in ("pose", "intrinsics"):
                            errs.setdefault(v.name, []).append(variable_error(sol, v, truth))
                rms[case] = {n: (np.sqrt(np.mean(np.sum(np.square(e)[:, 3:], 1))) / MM,
                                 np.degrees(np.sqrt(np.mean(np.sum(np.square(e)[:, :3], 1)))))
                             if not n.startswith("intrinsics/") else
                             (np.sqrt(np.mean(np.sum(np.square(e)[:, :4], 1))), None)
                             for n, e in errs.items()}
            for n, (tc, rc) in rms["clean"].items():
                to, ro = rms["outliers"][n]
                if rc is None:  # intrinsics: fx, fy, cx, cy as one vector, px
                    print(f"| {rig} | {n} | {tc:.3f} px | {to:.3f} px | {to / tc:.2f} |",
                          flush=True)
                    continue
                print(f"| {rig} | {n} | {tc:.3f} mm / {rc:.3f} deg | {to:.3f} mm / {ro:.3f} deg "
                      f"| {to / tc:.2f}, {ro / rc:.2f} |", flush=True)


if __name__ == "__main__":
    main()
