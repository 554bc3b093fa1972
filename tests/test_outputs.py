"""Output folders are written as one unit (factorcal.files.OutputFolder): an interrupt or a
failure leaves the previous folder whole, a second run into a folder in use is refused, a
reused --out keeps nothing of the previous run, and what cannot be written is refused before
any solve. Most runs here are in-process with the report writer replaced by a stub (the report
itself is tested in test_report_html.py): what is tested is which files end up where."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from factorcal import cli, files, report_html, solve
from factorcal.datasets.rigs import RIGS, simulate
from factorcal.files import FolderLock, OutputFolder, atomic_dir

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
INTERRUPTED_LINE = "interrupted: nothing written, previous result kept"


def run_cli(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "factorcal", *map(str, args)],
                          capture_output=True, text=True, **kw)


def stub_report(result_dir, validation=None, *, name=None):
    """What the report writer leaves, in a millisecond: report.html naming the result's fit."""
    result_dir = Path(result_dir)
    chi2 = yaml.safe_load((result_dir / "result.yaml").read_text())["fit"]["chi2"]
    (result_dir / "report.html").write_text(f"<html>{name} chi2 {chi2!r}</html>\n")
    (result_dir / "report.md").write_text(f"# {name}\nchi2 {chi2!r}\n")
    (result_dir / "report_whitened_rms.png").write_bytes(b"png")
    return result_dir / "report.html", result_dir / "report.md"


@pytest.fixture
def fast_report(monkeypatch):
    monkeypatch.setattr(report_html, "write_report", stub_report)


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(parent: Path) -> list[str]:
    """Temporary folders and lock files of an output folder in ``parent``."""
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    base = tmp_path_factory.mktemp("data")
    return {seed: simulate("bxp", base / f"bxp{seed}", seed=seed) for seed in (0, 1)}


def test_interrupt_just_after_result_yaml_keeps_the_previous_folder(tmp_path, datasets,
                                                                    fast_report, monkeypatch,
                                                                    capsys):
    """SIGINT while the report is being written (result.yaml of the new run already written):
    one line, exit 130, and the folder exactly as the previous run left it."""
    out = tmp_path / "out"
    assert cli.main(["calibrate", str(datasets[0]), "--out", str(out), "--quiet"]) == 0
    before = snapshot(out)
    assert "result.yaml" in before and "report.html" in before

    def interrupted(result_dir, validation=None, *, name=None):
        assert (Path(result_dir) / "result.yaml").is_file()  # the new result is written...
        raise KeyboardInterrupt  # ...and Ctrl-C comes

    monkeypatch.setattr(report_html, "write_report", interrupted)
    capsys.readouterr()
    rc = cli.main(["calibrate", str(datasets[1]), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == EXIT_INTERRUPTED
    assert err.strip().splitlines() == [INTERRUPTED_LINE]
    assert snapshot(out) == before  # old result.yaml beside old report.html: nothing mixed
    assert leftovers(tmp_path) == []


def test_sigint_from_the_terminal_prints_one_line_and_exits_130(tmp_path, datasets):
    """A real SIGINT (Ctrl-C), whenever it comes before the folder is in place."""
    out = tmp_path / "out"
    # the child gets SIGINT's default disposition, as from a terminal: a shell without job
    # control starts a background job (`.ci/run &`) with SIGINT ignored, and a child would
    # inherit that and finish its run (exit 0: two red clean-clone CI runs here)
    proc = subprocess.Popen([sys.executable, "-m", "factorcal", "calibrate", str(datasets[0]),
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # at 1.0 s (in an import or the solve: both are interrupts), or as soon as the output's
    # staging folder and lock appear, whichever comes first: the signal must come before the
    # folder is in place, and this small job takes little more than its imports
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline and not leftovers(tmp_path) and proc.poll() is None:
        time.sleep(0.005)
    assert proc.poll() is None, "the job ended before the signal could be sent"
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == EXIT_INTERRUPTED, stderr
    assert stderr.strip().splitlines() == [INTERRUPTED_LINE]
    assert not out.exists() and leftovers(tmp_path) == []


def test_an_interrupt_inside_an_extension_import_is_an_interrupt(tmp_path, datasets,
                                                                monkeypatch, capsys):
    """Ctrl-C while gtsam (pybind11) initialises surfaces as ImportError("initialization
    failed") caused by the KeyboardInterrupt (seen with a real SIGINT 0.9 s after the start on
    a loaded machine: a traceback and exit 1): one line and exit 130 as for any interrupt, and
    nothing written; an ImportError of its own still propagates."""
    def interrupted_import(*a, **k):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise ImportError("initialization failed") from e

    monkeypatch.setattr(cli, "_solve", interrupted_import)
    out = tmp_path / "out"
    rc = cli.main(["calibrate", str(datasets[0]), "--out", str(out)])
    assert rc == EXIT_INTERRUPTED
    assert capsys.readouterr().err.strip().splitlines() == [INTERRUPTED_LINE]
    assert not out.exists() and leftovers(tmp_path) == []

    def missing(*a, **k):
        raise ImportError("No module named 'gtsam'")

    monkeypatch.setattr(cli, "_solve", missing)
    with pytest.raises(ImportError, match="gtsam"):
        cli.main(["calibrate", str(datasets[0]), "--out", str(out)])


def test_a_second_run_into_a_folder_in_use_is_refused(tmp_path, datasets, fast_report, capsys):
    """While one run writes OUT (here this test process holds its lock), another into the same
    OUT is refused at once, naming the first one's pid; once the first is done, or if it died
    and left its lock file behind, a run goes ahead."""
    out = tmp_path / "out"
    with OutputFolder(out).locked():
        proc = run_cli("calibrate", datasets[0], "--out", out)
        assert proc.returncode == EXIT_BAD_INPUT
        [line] = proc.stderr.strip().splitlines()
        assert f"{out}: --out: expected a folder that no other run is writing" in line
        assert f"pid {os.getpid()}" in line
        assert proc.stdout == ""
    assert not out.exists() and leftovers(tmp_path) == []

    # a lock file left by a process that is gone (killed -9): taken over
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock = tmp_path / ".out.lock"
    lock.write_text(f"{dead.pid} {os.uname().nodename} 2000-01-01T00:00:00 old-run\n")
    assert cli.main(["calibrate", str(datasets[0]), "--out", str(out), "--quiet"]) == 0
    assert (out / "result.yaml").is_file() and leftovers(tmp_path) == []


def test_lock_without_flock_takes_over_only_a_dead_pid(tmp_path, monkeypatch):
    """The fallback where the system has no flock: exclusive creation, a live pid refuses."""
    import builtins

    real_import = builtins.__import__

    def no_fcntl(name, *a, **kw):
        if name == "fcntl":
            raise ImportError(name)
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_fcntl)
    path = tmp_path / ".x.lock"
    path.write_text(f"{os.getpid()} {os.uname().nodename} 2000-01-01T00:00:00 live\n")
    with pytest.raises(files.FolderBusy):
        FolderLock(path).acquire()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    path.write_text(f"{dead.pid} {os.uname().nodename} 2000-01-01T00:00:00 gone\n")
    lock = FolderLock(path)
    lock.acquire()
    assert files.lock_holder(path)["pid"] == os.getpid()
    lock.release()
    assert not path.exists()


def test_reused_out_keeps_nothing_of_the_previous_run(tmp_path, datasets, fast_report, capsys):
    """Exports, figures and validation.yaml of the previous run go with it, and the line says
    which; the new folder is the new run's alone."""
    out = tmp_path / "out"
    assert cli.main(["calibrate", str(datasets[0]), "--out", str(out), "--quiet"]) == 0
    assert cli.main(["export", str(out), "--to", "plus", "--quiet"]) == 0
    assert cli.main(["export", str(out), "--to", "json", "--quiet"]) == 0
    (out / "validation.yaml").write_text("metrics: {}\n")
    (out / "report_validation_PRE.png").write_bytes(b"old figure")
    capsys.readouterr()
    assert cli.main(["calibrate", str(datasets[1]), "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    gone = ["T_flange_image.plus.xml", "report_validation_PRE.png", "result.json",
            "validation.yaml"]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["consistency.yaml", "report.html", "report.md", "report_whitened_rms.png",
         "residuals.csv", "result.yaml"])
    assert f"removed with the previous result: {', '.join(gone)}" in stdout
    fresh = tmp_path / "fresh"
    assert cli.main(["calibrate", str(datasets[1]), "--out", str(fresh), "--quiet"]) == 0
    assert (out / "result.yaml").read_bytes() == (fresh / "result.yaml").read_bytes()
    assert leftovers(tmp_path) == []


@pytest.fixture
def no_solve(monkeypatch):
    """A solve here fails the test: every refusal below must come before it."""
    def solved(*a, **kw):
        raise AssertionError("solved before refusing")

    monkeypatch.setattr(solve, "calibrate", solved)


def _refused(capsys, argv) -> str:
    capsys.readouterr()
    assert cli.main(argv) == EXIT_BAD_INPUT
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err and captured.out == ""
    return lines[0]


def test_unwritable_out_is_refused_before_solving(tmp_path, datasets, no_solve, capsys):
    ds = str(datasets[0])
    afile = tmp_path / "afile"
    afile.write_text("mine\n")
    line = _refused(capsys, ["calibrate", ds, "--out", str(afile)])
    assert line.startswith(f"factorcal: error: {afile}: --out: expected a folder to write")
    assert "it is a file" in line and afile.read_text() == "mine\n"
    line = _refused(capsys, ["calibrate", ds, "--out", str(afile / "sub")])
    assert f"{afile} is a file" in line
    line = _refused(capsys, ["simulate", "bxp", str(afile)])
    assert f"{afile}: OUT_DIR: expected a folder to write, but it is a file" in line
    if Path("/proc/self").is_dir():  # a place nobody, not even root, can write
        line = _refused(capsys, ["calibrate", ds, "--out", "/proc/factorcal-out"])
        assert "expected a folder that can be written" in line and "/proc cannot be" in line
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
        try:
            line = _refused(capsys, ["calibrate", ds, "--out", str(ro / "out")])
            assert "expected a folder that can be written" in line
        finally:
            ro.chmod(stat.S_IRWXU)


def test_a_folder_of_other_files_or_holding_the_dataset_is_refused(tmp_path, datasets,
                                                                   no_solve, capsys):
    """Replacing --out whole would delete what factorcal did not write: refused, naming it."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me\n")
    line = _refused(capsys, ["calibrate", str(datasets[0]), "--out", str(mine)])
    assert "notes.txt" in line and "no result.yaml" in line
    (mine / "result.yaml").write_text("format: factorcal-result/1\n")
    line = _refused(capsys, ["calibrate", str(datasets[0]), "--out", str(mine)])
    assert "also holds notes.txt" in line
    assert (mine / "notes.txt").read_text() == "keep me\n"
    line = _refused(capsys, ["calibrate", str(datasets[0]), "--out", str(datasets[0].parent)])
    assert "expected a folder that does not hold DATASET" in line
    line = _refused(capsys, ["calibrate", str(datasets[0]), "--out", str(datasets[0])])
    assert "it is DATASET itself" in line


def test_report_rewrites_its_folder_as_a_unit(tmp_path, datasets, fast_report, capsys):
    """`factorcal report`: the old report's files are replaced (a figure with no successor
    goes), everything else is kept, the title names the folder (not its temporary)."""
    out = tmp_path / "out"
    assert cli.main(["calibrate", str(datasets[0]), "--out", str(out), "--quiet"]) == 0
    assert cli.main(["export", str(out), "--to", "plus", "--quiet"]) == 0
    (out / "report_validation_old.png").write_bytes(b"stale")
    keep = {n: (out / n).read_bytes() for n in ("result.yaml", "residuals.csv",
                                                "T_flange_image.plus.xml")}
    assert cli.main(["report", str(out), "--quiet"]) == 0
    assert not (out / "report_validation_old.png").exists()
    assert {n: (out / n).read_bytes() for n in keep} == keep
    assert (out / "report.html").read_text().startswith("<html>out chi2")
    assert leftovers(tmp_path) == []


def test_simulate_replaces_an_earlier_simulation_whole(tmp_path, capsys):
    out = tmp_path / "sim"
    assert cli.main(["simulate", "dual_robot", str(out), "touches=3", "--quiet"]) == 0
    first = sorted(os.listdir(out))
    assert cli.main(["simulate", "bxp", str(out), "--quiet"]) == 0
    fresh = tmp_path / "fresh"
    assert cli.main(["simulate", "bxp", str(fresh), "--quiet"]) == 0
    assert snapshot(out) == snapshot(fresh) and first != sorted(os.listdir(out))
    assert leftovers(tmp_path) == []


def test_new_folders_have_mkdirs_permissions(tmp_path):
    """Not mkdtemp's private 0700 (the import-plus folder was unreadable to others)."""
    umask = os.umask(0o022)
    try:
        with atomic_dir(tmp_path / "a") as tmp:
            (tmp / "f").write_text("x")
        with OutputFolder(tmp_path / "b", patterns=None) as folder:
            (folder.path / "f").write_text("x")
    finally:
        os.umask(umask)
    for name in ("a", "b"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o755, name


def test_in_place_write_when_the_folder_cannot_be_renamed(tmp_path, monkeypatch):
    """Where renaming is impossible (a mount point; a parent that cannot be written), entries
    are moved in one by one, stale ones removed, and a manifest names the run and each file's
    SHA-256."""
    import hashlib

    out = tmp_path / "out"
    out.mkdir()
    (out / "result.yaml").write_text("old\n")
    (out / "T_a_b.plus.xml").write_text("old export\n")
    (out / "dataset").mkdir()
    (out / "dataset" / "old.csv").write_text("t\n")
    monkeypatch.setattr(os.path, "ismount", lambda p: Path(p) == out)
    with OutputFolder(out) as folder:
        assert folder.in_place and folder.path.parent == out
        (folder.path / "result.yaml").write_text("new\n")
        (folder.path / "dataset").mkdir()
        (folder.path / "dataset" / "new.csv").write_text("t\n")
    assert sorted(p.name for p in out.iterdir()) == [files.MANIFEST, "dataset", "result.yaml"]
    assert os.listdir(out / "dataset") == ["new.csv"]
    lines = (out / files.MANIFEST).read_text().splitlines()
    assert files.RUN_ID in lines[0]
    sha = {name: hashlib.sha256(text).hexdigest() for name, text in
           (("dataset/new.csv", b"t\n"), ("result.yaml", b"new\n"))}
    assert lines[1:] == [f"{h}  {name}" for name, h in sha.items()]
    assert folder.removed == ["T_a_b.plus.xml"]


def test_a_failed_write_leaves_the_folder_and_no_temporary(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.yaml").write_text("old\n")
    with pytest.raises(RuntimeError):
        with OutputFolder(out) as folder:
            (folder.path / "result.yaml").write_text("new\n")
            raise RuntimeError("the solve failed")
    assert (out / "result.yaml").read_text() == "old\n" and leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# progress, simulate's rig options, error lines naming the dataset
# ---------------------------------------------------------------------------------------------

class _Terminal:
    def __init__(self):
        self.text = ""

    def write(self, s):
        self.text += s

    def flush(self):
        pass

    def isatty(self):
        return True


def test_calibrate_shows_the_solve_stages_on_a_terminal_only(monkeypatch):
    calls = []

    def with_progress(dataset, *, robust="trim", progress=None):
        calls.append(progress)
        if progress is not None:
            progress("initialise", 0, None)
            progress("solve", 3, 10)
            progress("covariance", 1, 1)
        return "solution"

    term = _Terminal()
    monkeypatch.setattr(solve, "calibrate", with_progress)
    monkeypatch.setattr(sys, "stderr", term)
    assert cli._solve("ds", "trim", quiet=False) == "solution"
    assert isinstance(calls[-1], cli.StageProgress)
    assert "initialise" in term.text and "solve" in term.text and "3/10" in term.text
    assert cli._solve("ds", "trim", quiet=True) == "solution" and calls[-1] is None
    monkeypatch.setattr(term, "isatty", lambda: False)
    assert cli._solve("ds", "trim", quiet=False) == "solution" and calls[-1] is None

    def without_progress(dataset, *, robust="trim"):  # a solver that reports no stages
        return "old"

    monkeypatch.setattr(term, "isatty", lambda: True)
    monkeypatch.setattr(solve, "calibrate", without_progress)
    assert cli._solve("ds", "trim", quiet=False) == "old"


def test_simulate_help_lists_every_rig():
    proc = run_cli("simulate", "--help")
    text = " ".join(proc.stdout.split())
    for rig in RIGS:
        assert rig in text, rig


def test_readme_rig_options_reach_the_rig(tmp_path, capsys):
    """`RIG key=value ...` and `--option key=value`: the README's options."""
    out = tmp_path / "z"
    assert cli.main(["simulate", "zphantom_tracked", "lag=0.02", "n=20", str(out), "--quiet"]) == 0
    doc = yaml.safe_load((out / "dataset.yaml").read_text())
    assert doc["sensors"]["us"]["time_offset"] == "unknown"
    assert yaml.safe_load((out / "truth.yaml").read_text())["time_offsets"] == {"us": 0.02}
    _, kw = cli.rig_arguments("zphantom_tracked", ["registration_prior=0.4,0.2", "out"], [])
    assert kw == {"registration_prior": (0.4, 0.2)}
    _, kw = cli.rig_arguments("robotic_us", ["out"], ["camera=True"])
    assert kw == {"camera": True}
    _, kw = cli.rig_arguments("dual_robot", ["touches=8", "out"], [])
    assert kw == {"touches": 8}
    _, kw = cli.rig_arguments("dual_robot_depth", ["out", "mixed=True"], [])
    assert kw == {"mixed": True}


@pytest.mark.parametrize("argv,needle", [
    (["handeye", "camera=True", "OUT"], "camera: expected an option of rig handeye (n, motion, "
                                        "outliers)"),
    (["dual_robot", "touches=many", "OUT"], "touches: expected a whole number"),
    (["robotic_us", "camera=1", "OUT"], "camera: expected True or False"),
    (["bxp", "OUT", "OTHER"], "OUT_DIR: expected one output folder"),
])
def test_bad_rig_options_are_refused_in_one_line(tmp_path, capsys, argv, needle):
    argv = [str(tmp_path / a) if a.isupper() else a for a in argv]
    line = _refused(capsys, ["simulate", *argv])
    assert needle in line
    assert not any(tmp_path.iterdir())


def test_error_lines_name_the_dataset_folder(tmp_path, capsys):
    d = simulate("bxp", tmp_path / "lab" / "ds", seed=0)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    doc["transforms"][0]["sigma"] = {"translation": -1, "rotation_deg": 0.01}
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    line = _refused(capsys, ["calibrate", str(d), "--out", str(tmp_path / "out")])
    assert line.startswith(f"factorcal: error: {d / 'dataset.yaml'}: transforms[0]"), line


def test_what_a_killed_in_place_run_left_is_no_obstacle(tmp_path):
    """A run killed with SIGKILL (no cleanup) leaves its lock and staging folder inside an
    in-place folder: the next run takes them over instead of refusing the folder."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.yaml").write_text("old\n")
    (out / files.IN_PLACE_LOCK).write_text("1 elsewhere 2000-01-01T00:00:00 dead\n")
    (out / ".out.tmp-abc123").mkdir()
    assert files.foreign_entries(out, files.result_folder_patterns(), "result.yaml") == []
    with OutputFolder(out) as folder:
        (folder.path / "result.yaml").write_text("new\n")
    assert sorted(p.name for p in out.iterdir()) == ["result.yaml"]
