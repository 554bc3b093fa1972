"""Command line: parses arguments and calls one library function per command.

Exit codes: 0 success, 2 bad input (one line on stderr naming the file, the field and what was
expected; never a traceback).
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import os
import re
import sys
from pathlib import Path

from .errors import Finding

EXIT_BAD_INPUT = 2
QUIET_HELP = "nothing on stdout and no progress bar (warnings and errors still on stderr)"


#: command -> (module with add_parser(sub, help) and run(args), help line)
LAZY_COMMANDS = {
    "bench": ("factorcal.bench", "accuracy against baselines and the Cramér-Rao bound, real "
              "data, speed: Markdown tables and bench.json"),
    "plan": ("factorcal.plan", "calibration scan trajectories (seed 002's sweeps, seed 004's "
             "wobble) and the covariance they will give"),
    "next": ("factorcal.active", "propose the next robot / probe poses by the information "
             "they add, and say whether a target sigma is met"),
}


def _parser(argv=None) -> argparse.ArgumentParser:
    """The command line's parser. ``argv`` (default sys.argv[1:]): only the command it names
    imports a slow module to build its arguments (STYLE: --help must be instant)."""
    args = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in args if not a.startswith("-")), None)
    p = argparse.ArgumentParser(
        prog="factorcal",
        description="Joint calibration of robotic-ultrasound and multi-robot cells in one "
        "GTSAM factor graph, with marginal covariances.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("calibrate", help="solve a factorcal-dataset/1 directory")
    c.add_argument("dataset", type=Path, help="dataset directory (with dataset.yaml)")
    c.add_argument("--out", type=Path, required=True, help="output directory for result.yaml")
    c.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    c.add_argument("--validate", type=Path, metavar="DATASET_DIR",
                   help="held-out dataset: validation figures in the report")
    c.add_argument("--robust", default="trim", choices=("trim", "huber", "cauchy", "none"),
                   help="robust kernel: trim (default; Huber, then rows beyond the 99.9 %% "
                   "bound of the stated noise rejected), huber, cauchy (from the Huber "
                   "solution) or none")
    c.add_argument("--target", metavar="SIGMAS", help="e.g. 0.2mm,0.1deg (every unknown) or "
                   "T_probe_marker_image=0.2mm,0.1deg: whether the result meets it, and if not "
                   "how many more poses it needs (result.yaml target:)")

    # the rig list needs the rigs module (OpenCV, SciPy): only for simulate itself
    rigs = ", ".join(__import__("factorcal.datasets.rigs", fromlist=["RIGS"]).RIGS) \
        if command == "simulate" else "see factorcal simulate --help"

    s = sub.add_parser("simulate", help="write a synthetic dataset of a named rig + truth.yaml",
                       usage="%(prog)s [-h] [--seed SEED] [--option KEY=VALUE] [--quiet] "
                       "RIG [KEY=VALUE ...] OUT_DIR",
                       epilog="Rig options (README, Rigs) as KEY=VALUE after the rig or with "
                       "--option, values as Python literals: lag=0.02, camera=True, "
                       "touches=10, registration_prior=0.4,0.2, mixed=True, n=40, "
                       "outliers=0.05.")
    s.add_argument("rig", metavar="RIG", help="one of " + rigs)
    s.add_argument("rest", nargs="+", metavar="[KEY=VALUE ...] OUT_DIR",
                   help="the rig's options, then the folder to write (a new or empty one, or "
                   "an earlier simulation's)")
    s.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a rig option (repeatable)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--quiet", action="store_true", help=QUIET_HELP)

    e = sub.add_parser("export", help="write a result in a format other tools read")
    e.add_argument("result", type=Path, help="result.yaml (or the folder holding it)")
    e.add_argument("--to", required=True, dest="fmt",
                   help="plus, easy_handeye, easy_handeye2, ros1, ros2, urdf, itk or json")
    e.add_argument("--transform", help="which T_parent_child (default: the obvious one)")
    e.add_argument("--out", type=Path, help="output file (default: beside the result)")
    e.add_argument("--quiet", action="store_true", help=QUIET_HELP)

    i = sub.add_parser("import-plus", help="turn a PLUS recording into a factorcal dataset")
    i.add_argument("config", type=Path, help="PLUS device-set config XML")
    i.add_argument("sequence", type=Path, help="PLUS sequence metafile (.igs.mha / .seq.mha)")
    i.add_argument("out_dir", type=Path)
    i.add_argument("--noise", choices=("estimate", "stated"), default="estimate",
                   help="PLUS records no noise: estimate it from the data (default), or state "
                   "the assumed 0.1 mm / 0.1 deg tracker and 1 px detection noise")
    i.add_argument("--time-offset", choices=("unknown", "none"), default="unknown",
                   help="the frames' time offset against the tracker: estimated and tested "
                   "(default), or none declared")
    i.add_argument("--quiet", action="store_true", help=QUIET_HELP)

    r = sub.add_parser("report", help="write report.html (figures embedded) and report.md")
    r.add_argument("result_dir", type=Path, help="folder holding result.yaml")
    r.add_argument("--validate", type=Path, metavar="DATASET_DIR",
                   help="held-out dataset: validation figures in the report")
    r.add_argument("--quiet", action="store_true", help=QUIET_HELP)

    t = sub.add_parser("detect", help="segment raw images into observation CSVs: the N-wires "
                       "of an imported PLUS recording, or a checkerboard, ChArUco board or "
                       "markers in a folder of images")
    t.add_argument("dataset", type=Path, help="dataset made by factorcal import-plus, or with "
                   "--chessboard, --charuco or --aruco a folder of camera images, with "
                   "--crosswire / --sphere one of B-mode PNGs named by timestamp")
    t.add_argument("--chessboard", metavar="ROWSxCOLS", help="inner corners, e.g. 6x9")
    t.add_argument("--square", type=float, help="checkerboard or ChArUco square (mm)")
    t.add_argument("--detector", choices=("classic", "sb"), default="classic",
                   help="classic: findChessboardCorners + cornerSubPix (OpenCV's sample); "
                   "sb: findChessboardCornersSB")
    t.add_argument("--crosswire", action="store_true", help="IMAGES_DIR: B-mode PNGs named by "
                   "timestamp; one cross-wire echo per frame -> --out CSV (t,u,v,quality)")
    t.add_argument("--sphere", action="store_true", help="as --crosswire, a sphere section "
                   "(upper arc, circle fit) -> --out CSV (t,u,v,r,quality)")
    t.add_argument("--aspect", type=float, help="with --sphere: s_u / s_v (default 1)")
    t.add_argument("--out", type=Path, help="with --chessboard, --charuco or --aruco: the "
                   "dataset folder to write; with --crosswire / --sphere: the CSV")
    t.add_argument("--config", type=Path, help="PLUS config XML (default: the imported one)")
    t.add_argument("--sigma-px", type=float, help="detection noise written with the "
                   "observations (px; default 1 for the N-wires, 0.4 for board and marker "
                   "corners); not with --crosswire / --sphere, which write a bare CSV")
    t.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    # ChArUco boards, ArUco / AprilTag markers (factorcal.detect_markers)
    t.add_argument("--charuco", metavar="SXxSY", help="a ChArUco board of SX x SY squares "
                   "(with --square, --marker, --dict)")
    t.add_argument("--marker", "--marker-length", dest="marker_length", type=float,
                   help="marker side (mm): the ChArUco board's or the --aruco markers'")
    t.add_argument("--dict", help="the ChArUco board's marker dictionary, e.g. DICT_5X5_100")
    t.add_argument("--aruco", metavar="DICT", help="single markers of this dictionary, e.g. "
                   "DICT_4X4_50, or DICT_APRILTAG_36h11 for AprilTags")
    t.add_argument("--grid", metavar="MXxMY", help="with --aruco: one GridBoard of MX x MY "
                   "markers (ids from --first-id, gap --separation mm)")
    t.add_argument("--separation", type=float, help="the GridBoard's marker gap (mm)")
    t.add_argument("--first-id", type=int, default=0, help="the GridBoard's first marker id")
    t.add_argument("--legacy", action="store_true", help="ChArUco layout of OpenCV < 4.6 and "
                   "calib.io (differs for an even number of rows of squares)")
    t.add_argument("--intrinsics", type=Path, metavar="RESULT", help="with --charuco or "
                   "--aruco: the intrinsics of a factorcal result.yaml (else unknown)")
    t.add_argument("--static", action="store_true", help="with --charuco or --aruco: camera "
                   "and targets still in all images, one pose per target")

    # commands whose modules are slow to import (gtsam, open3d, SciPy's statistics): only the
    # one being run builds its own arguments; the others are listed with their help line
    for name, (module, help_text) in LAZY_COMMANDS.items():
        if command == name:
            __import__(module, fromlist=["add_parser"]).add_parser(sub, help_text)
        else:
            sub.add_parser(name, help=help_text)

    from .validate import add_parser as add_validate
    add_validate(sub)
    from .split import add_parser as add_split
    add_split(sub)

    d = sub.add_parser("demo", help="calibrate the bundled default dataset")
    d.add_argument("--out", type=Path, default=Path("factorcal-demo"),
                   help="output directory (default ./factorcal-demo)")
    d.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    return p


#: Exit code of a run stopped by Ctrl-C (128 + SIGINT), as a shell reports it.
EXIT_INTERRUPTED = 130
#: The output folders this process has put in place (what an interrupt line may say).
_WRITTEN: list = []
#: The folder whose bare file names an error line is relative to (the dataset the user named,
#: or the held-out one while it is being read).
_WHERE: dict = {"dir": None}


def main(argv=None) -> int:
    _WRITTEN.clear()
    try:
        args = _parser(argv).parse_args(argv)
        if args.quiet:  # one switch for every command: stdout stays empty (stderr does not)
            with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
                return _main(args)
        return _main(args)
    except KeyboardInterrupt:
        return _interrupted(argv)
    except ImportError as err:
        # Ctrl-C during an extension's import (pybind11's gtsam) comes out as ImportError
        # "initialization failed", caused by the KeyboardInterrupt: an interrupt all the same
        if isinstance(err.__cause__, KeyboardInterrupt) or isinstance(err.__context__,
                                                                      KeyboardInterrupt):
            return _interrupted(argv)
        raise


def _interrupted(argv) -> int:
    """Ctrl-C: the temporary folder is gone (OutputFolder) and the previous one untouched,
    unless the new one was already in place when it came; one line, exit 130."""
    if _WRITTEN:
        print(f"interrupted: {', '.join(f.shown for f in _WRITTEN)} written whole before the "
              "interrupt", file=sys.stderr)
    else:
        print("interrupted: nothing written, previous result kept", file=sys.stderr)
    if argv is None:  # the program itself (console script, python -m factorcal)
        # exit 130 now: CPython would end a process whose interrupt passed through code an
        # extension ran during an import (pybind11) by SIGINT at exit, handled or not
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(EXIT_INTERRUPTED)
    return EXIT_INTERRUPTED


def _main(args) -> int:
    from .errors import InputError

    _WHERE["dir"] = _dataset_dir(getattr(args, "dataset", None))
    try:
        if args.command == "calibrate":
            return _calibrate(args.dataset, args.out, args.quiet, args.robust, args.validate,
                              args.target)
        if args.command == "simulate":
            return _simulate(args.rig, args.rest, args.option, args.seed)
        if args.command == "export":
            from .export import export

            result = args.result / "result.yaml" if args.result.is_dir() else args.result
            _WHERE["dir"] = result.parent
            print(f"wrote {export(result, args.fmt, transform=args.transform, out=args.out)}")
            return 0
        if args.command == "import-plus":
            from .files import OutputFolder
            from .plus import import_plus

            # import_plus writes its folder in one rename itself: checked and locked here
            with _output(OutputFolder(args.out_dir, patterns=None, field="OUT_DIR"), stage=False):
                out = import_plus(args.config, args.sequence, args.out_dir, noise=args.noise,
                                  time_offset=None if args.time_offset == "none" else "unknown")
            print(f"dataset: {out / 'dataset.yaml'}")
            return 0
        if args.command == "report":
            return _report_command(args.result_dir, args.validate)
        if args.command == "detect" and _writes_dataset_folder(args):
            # the detector writes its dataset folder in one rename itself: checked (a file,
            # other files in it, unwritable) and locked here, before any image is read
            from .files import OutputFolder

            with _output(OutputFolder(args.out, patterns=("dataset.yaml", "*.csv"),
                                      marker="dataset.yaml"), stage=False):
                args.out_checked = True
                return _main(args)
        if args.command == "detect" and (args.charuco or args.aruco):
            from .detect_markers import run as detect_markers

            return detect_markers(args)
        if args.command == "detect" and (args.crosswire or args.sphere):
            from .detect_us import run

            return run(args)
        if args.command == "detect" and args.chessboard:
            return _detect_chessboard(args)
        if args.command == "detect":
            from .detect_wires import write_observations

            summary = write_observations(args.dataset, args.config, sigma_px=args.sigma_px,
                                         progress=not args.quiet)
            print(f"frames with all wires found: {summary['found']} of {summary['usable']} "
                  f"usable ({summary['ms_per_frame']:.1f} ms per frame)")
            for reason, count in summary.get("reasons", {}).items():
                print(f"  rejected ({reason}): {count}")
            print(f"observations: {args.dataset / summary['file']}")
            return 0
        if args.command == "plan":
            from . import plan

            return plan.run(args)
        if args.command == "bench":
            from . import bench

            return bench.run(args)
        if args.command == "validate":
            from .validate import run as run_validate

            return run_validate(args)
        if args.command == "split":
            from .split import run as run_split
            return run_split(args)
        if args.command == "next":
            from .active import run as run_next
            return run_next(args)
        if args.command == "demo":
            from factorcal.datasets import default_dataset

            return _calibrate(default_dataset(), args.out, args.quiet)
    except InputError as err:
        print(f"factorcal: error: {_shown(err.in_directory(_WHERE['dir']))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 1


def _writes_dataset_folder(args) -> bool:
    """detect --chessboard / --charuco / --aruco: --out is a dataset folder (not yet checked)."""
    if args.out is None or getattr(args, "out_checked", False):
        return False
    return bool(args.charuco or args.aruco
                or (args.chessboard and not (args.crosswire or args.sphere)))


def _dataset_dir(path) -> Path | None:
    if path is None:
        return None
    path = Path(path)
    return path.parent if path.is_file() else path


#: A temporary folder's name (files.OutputFolder, files.atomic_dir): ``.NAME.tmp-XXXX``.
_TEMPORARY = re.compile(r"\.([^/\\]+?)\.tmp-[A-Za-z0-9_]+")


def _shown(err) -> str:
    """The error line with the temporary folders it may name (a detection that failed in the
    working copy) shown as the folders they were to become."""
    return _TEMPORARY.sub(r"\1", str(err))


@contextlib.contextmanager
def _output(folder, *, stage: bool = True):
    """``folder`` (a files.OutputFolder) entered: checked and locked; with ``stage`` written
    in its temporary sibling and put in place on leaving (else only checked and locked, for a
    writer that renames its folder into place itself). Recorded for the interrupt line."""
    if not stage:
        with folder.locked():
            yield folder
        return
    with folder:
        yield folder
    _WRITTEN.append(folder)


def _calibrate(dataset: Path, out: Path, quiet: bool, robust: str = "trim",
               validate: Path | None = None, target: str | None = None) -> int:
    from .files import OutputFolder
    from .pipeline import with_observations
    from .report import summary_lines, write_diagnostics
    from .result import write_result

    dataset = Path(dataset)
    _refuse_inside(out, {"DATASET": dataset, "--validate": validate})
    if target is not None:  # refused before any work when it does not parse
        from .active import parse_target

        parse_target(target)
    with _output(OutputFolder(out)) as folder:  # checked and locked before any work
        staged = str(folder.path)
        ds = with_observations(dataset, folder.path, quiet=quiet, loaded=True,
                               log=lambda line: print(line.replace(staged, folder.shown)),
                               meanwhile=_import_later_steps)
        solution = _solve(ds, robust, quiet)
        if target is not None:  # issue 14: stop when certain
            from .active import verdict

            solution.target = verdict(solution, target)
        write_result(solution, folder.path)
        write_diagnostics(solution, folder.path)
        _write_report(folder.path, validate, name=folder.out.name)
    for line in summary_lines(solution):
        print(line)
    print(f"report: {out / 'report.html'}")
    for line in solution.warnings:
        print(f"warning: {line}", file=sys.stderr)
    if folder.removed:  # the previous run's exports, validation, ...: gone with it
        print(f"replaced {folder.shown}; removed with the previous result: "
              f"{', '.join(folder.removed)}")
    print(f"result: {out / 'result.yaml'}")
    return 0


def _import_later_steps() -> None:
    """The solve's and the report's modules (gtsam, SciPy, matplotlib: 0.9 s), imported while
    child processes detect the images (pipeline.with_observations' ``meanwhile``)."""
    import matplotlib

    matplotlib.use("Agg", force=True)  # as factorcal.report_html draws
    import matplotlib.pyplot  # noqa: F401

    from . import report_html, solve

    del report_html, solve  # imported for later: their import is the point


def _refuse_inside(out: Path, inputs: dict) -> None:
    """An input inside --out would be deleted with the folder it replaces: refused."""
    from .errors import InputError

    root = Path(out).resolve()
    for field, path in inputs.items():
        if path is None:
            continue
        p = Path(path).resolve()
        if p == root or root in p.parents:
            raise InputError(str(out), "--out", f"a folder that does not hold {field} (it is "
                             "replaced whole)", Finding(f"it is {field} itself" if p == root
                                                        else f"{field} {path} is inside it"))


def _solve(dataset, robust: str, quiet: bool):
    """factorcal.solve.calibrate, with a progress bar on a terminal (when it reports its
    stages: ``progress(stage, done, total)``)."""
    from .solve import calibrate

    bar = None if quiet or not sys.stderr.isatty() else StageProgress(sys.stderr)
    kwargs = {}
    if bar is not None and "progress" in inspect.signature(calibrate).parameters:
        kwargs["progress"] = bar
    try:
        return calibrate(dataset, robust=robust, **kwargs)
    finally:
        if bar is not None:
            bar.close()


class StageProgress:
    """``progress(stage, done, total)`` shown as one tqdm line on ``stream``: a bar per stage
    (a counter and the time where ``total`` is None), cleared when the next stage begins and at
    the end."""

    def __init__(self, stream):
        self.stream = stream
        self.bar = None
        self.stage = None

    def __call__(self, stage: str, done: int, total: int | None = None) -> None:
        from tqdm import tqdm

        if self.bar is None or stage != self.stage or total != self.bar.total:
            self.close()
            fmt = ("{desc}: {n} [{elapsed}]" if total is None else
                   "{desc}: {percentage:3.0f}%|{bar}| {n}/{total} [{elapsed}<{remaining}]")
            self.bar = tqdm(total=total, desc=stage, file=self.stream, leave=False,
                            bar_format=fmt, dynamic_ncols=True)
            self.stage = stage
        self.bar.n = int(done)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _detect_chessboard(args) -> int:
    from .detect_board import CORNER_SIGMA_PX, chessboard_dataset, sigma_px_option
    from .errors import InputError

    try:
        rows, cols = (int(x) for x in args.chessboard.lower().split("x"))
    except ValueError:
        raise InputError("command line", "--chessboard", "ROWSxCOLS inner corners, e.g. 6x9",
                         args.chessboard) from None
    if args.square is None or not args.square > 0 or args.out is None:
        raise InputError("command line", "--square / --out",
                         "a square size in mm (> 0) and an output folder", Finding("missing"))
    s = chessboard_dataset(args.dataset, rows, cols, args.square, args.out,
                           sigma_px=sigma_px_option(args, CORNER_SIGMA_PX), method=args.detector)
    print(f"board found in {s['found']} of {s['views']} images"
          + (f" (not in {', '.join(s['skipped'])})" if s["skipped"] else ""))
    print(f"dataset: {s['dataset'] / 'dataset.yaml'}")
    return 0


def _report_command(result_dir: Path, validate: Path | None) -> int:
    """``factorcal report``: the folder is copied (hard links) into a temporary sibling, its old
    report files dropped, the new report written, and the whole put back in one rename."""
    from .files import OutputFolder

    _has_result(result_dir)
    with _output(OutputFolder(result_dir, start_from_current=True, field="RESULT_DIR")) as folder:
        _drop_report_files(folder.path, validation=validate is not None)
        _write_report(folder.path, validate, name=folder.out.name)
    print(f"report: {result_dir / 'report.html'}\nsummary: {result_dir / 'report.md'}")
    return 0


def _has_result(result_dir) -> None:
    from .errors import InputError

    if not (Path(result_dir) / "result.yaml").is_file():
        raise InputError(str(result_dir), "result.yaml", "a folder holding result.yaml",
                         Finding("there is none"))


def _drop_report_files(folder: Path, *, validation: bool) -> None:
    """The files a report writes (a figure of the last report may have no successor)."""
    from .report import VALIDATION_FILE

    for p in [*folder.glob("report_*.png"), folder / "report.html", folder / "report.md"]:
        p.unlink(missing_ok=True)
    if validation:
        (folder / VALIDATION_FILE).unlink(missing_ok=True)


def _write_report(result_dir: Path, validate: Path | None = None, *, name: str | None = None):
    """report.html and report.md into ``result_dir`` (validation.yaml too with ``validate``);
    ``name``: the folder's name in the report's title (``result_dir`` may be a temporary)."""
    from .report_html import write_report

    _has_result(result_dir)
    validation = None
    if validate is not None:
        from .report import validation_metrics, write_validation

        _WHERE["dir"] = _dataset_dir(validate)  # an error in it names its files
        validation = validation_metrics(Path(result_dir) / "result.yaml", validate)
        write_validation(validation, result_dir)
    return write_report(result_dir, validation=validation, name=name)


def _simulate(rig: str, rest: list[str], options: list[str], seed: int) -> int:
    from factorcal.datasets.rigs import RIGS, simulate

    from .errors import InputError
    from .files import SIMULATION_FOLDER, OutputFolder

    if rig not in RIGS:
        raise InputError("command line", "RIG", f"one of {', '.join(RIGS)}", rig)
    out_dir, kwargs = rig_arguments(rig, rest, options)
    with _output(OutputFolder(out_dir, patterns=SIMULATION_FOLDER, marker="truth.yaml",
                              field="OUT_DIR")) as folder:
        simulate(rig, folder.path, seed=seed, **kwargs)
    print(f"dataset: {out_dir / 'dataset.yaml'}")
    print(f"truth:   {out_dir / 'truth.yaml'}")
    return 0


#: A rig option on the command line: ``key=value``.
_OPTION = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)=(.*)$")


def rig_options(rig: str) -> dict:
    """The keyword options of a rig: {name: default} of its writer (``rig_<name>`` in
    factorcal.datasets.rigs or .depth, past ``rng, seed``) and ``outliers`` (simulate's own)."""
    import importlib

    from factorcal.datasets.rigs import RIGS

    fn = RIGS[rig]
    params = inspect.signature(fn).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):  # a lazy wrapper: the writer
        for mod in ("factorcal.datasets.rigs", "factorcal.datasets.depth"):
            found = getattr(importlib.import_module(mod), f"rig_{rig}", None)
            if found is not None:
                params = inspect.signature(found).parameters
                break
    out = {name: p.default for name, p in params.items()
           if name not in ("rng", "seed") and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    out["outliers"] = 0.0
    return out


def rig_arguments(rig: str, rest: list[str], options: list[str]) -> tuple[Path, dict]:
    """``[KEY=VALUE ...] OUT_DIR`` (and the ``--option`` values) as (out_dir, rig keywords).
    Values are Python literals (``0.02``, ``True``, ``0.4,0.2``: a tuple), else strings; a key
    the rig does not take, or a value of another type than its default's, is refused."""
    import ast

    from .errors import InputError

    allowed = rig_options(rig)
    kwargs: dict = {}
    dirs = []
    for item in [*rest, *options]:
        m = _OPTION.match(item)
        if m is None:
            if item in options:
                raise InputError("command line", "--option", "KEY=VALUE", item)
            dirs.append(item)
            continue
        key, text = m.groups()
        if key not in allowed:
            raise InputError("command line", key, f"an option of rig {rig} "
                             f"({', '.join(allowed)})", item)
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        kwargs[key] = _option_value(rig, key, value, allowed[key], text)
    if len(dirs) != 1:
        raise InputError("command line", "OUT_DIR", "one output folder after the rig (and its "
                         "KEY=VALUE options)", Finding(f"{len(dirs)} given" + (
                             f": {', '.join(dirs)}" if dirs else "")))
    return Path(dirs[0]), kwargs


def _option_value(rig: str, key: str, value, default, text: str):
    """``value`` checked against the type of the rig's default (None: anything)."""
    from .errors import InputError

    def refuse(kind):
        return InputError("command line", key, f"{kind} (rig {rig}, default {default!r})", text)

    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise refuse("True or False")
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise refuse("a whole number")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise refuse("a number")
        value = float(value)
    elif isinstance(default, str) and not isinstance(value, str):
        raise refuse("a word")
    return value


if __name__ == "__main__":
    sys.exit(main())
