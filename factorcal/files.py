"""Writing files so that nothing is ever half-written, and output folders as one unit.

- :func:`write_atomic`: one file, via a temporary file and a rename.
- :func:`atomic_dir`: one folder built in a temporary sibling, then renamed into place.
- :class:`OutputFolder`: what a command's ``--out`` folder is written with: checked before any
  work (an existing file, an unwritable place, a folder holding files factorcal did not write:
  an InputError at once, not after a solve), locked against a second run into the same folder
  (a lock file beside it naming the pid; a lock left by a dead process is taken over), built in
  a temporary sibling and put in place of the old folder in one rename, so that an interrupted
  or failed run leaves the previous folder whole and a finished one leaves nothing of it. Where
  renaming is impossible (a mount point, a folder whose parent cannot be written) the files are
  moved in one by one, everything stale removed, and a manifest of the run's id and each file's
  SHA-256 (``sha256sum -c`` reads it) written last.
"""

from __future__ import annotations

import fnmatch
import hashlib
import os
import shutil
import signal
import socket
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from .errors import Finding, InputError

#: This process's run id: in the lock file and in the manifest of an in-place write.
RUN_ID = f"{time.strftime('%Y%m%dT%H%M%S')}-{socket.gethostname()}-{os.getpid()}"
#: The manifest an in-place write leaves (the run's id, then ``<sha256>  <file>`` lines).
MANIFEST = ".factorcal-run"
#: The lock of an in-place write (inside the folder: its parent cannot be written).
IN_PLACE_LOCK = ".factorcal.lock"
#: What an in-place write may leave inside the folder (a run killed with SIGKILL): its own.
_OWN = (MANIFEST, IN_PLACE_LOCK, ".*.tmp-*", ".*.old-*")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _as_mkdir(path: Path) -> None:
    """The permissions ``mkdir`` would give (0777 less the umask), not mkdtemp's private 0700:
    an output folder is as readable as any other the user makes."""
    os.chmod(path, 0o777 & ~_umask())


def write_atomic(path, data: str | bytes) -> None:
    """Write ``data`` via a temporary file in the same folder, fsync, then rename: a reader (or
    an interrupted run) sees the old file or the new one, never a part. The file gets the
    usual permissions (0666 less the umask), not mkstemp's private 0600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode("utf-8") if isinstance(data, str) else data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextmanager
def atomic_dir(out):
    """Build a folder in a temporary sibling and put it in place of ``out`` in one rename.

    ``with atomic_dir(out) as tmp:`` fill ``tmp``; on success an existing ``out`` is moved aside,
    ``tmp`` renamed to ``out``, and the old one deleted; on any failure ``tmp`` is removed and
    the old ``out`` (if any) is left, or put back, as it was. The new folder has mkdir's
    permissions (0777 less the umask).
    """
    out = Path(out)
    parent = out.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    _as_mkdir(tmp)
    old = None
    try:
        yield tmp
        with interrupts_deferred():
            if out.is_dir():
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
                os.replace(out, old / out.name)
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not out.exists():
            os.replace(old / out.name, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def interrupts_deferred():
    """SIGINT held back while the block runs (the few renames that put a folder in place), then
    raised as KeyboardInterrupt once it is done: an interrupt sees the old folder or the new
    one. Only in the main thread (the only one Python delivers signals to)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


# ---------------------------------------------------------------------------------------------
# the lock of an output folder
# ---------------------------------------------------------------------------------------------

def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    except OSError:
        return False
    return True


def lock_holder(path) -> dict | None:
    """What a lock file says: ``{"pid", "host", "since", "run"}``, or None when unreadable."""
    try:
        words = Path(path).read_text().split()
    except OSError:
        return None
    if len(words) < 4 or not words[0].isdigit():
        return None
    return {"pid": int(words[0]), "host": words[1], "since": words[2], "run": words[3]}


class FolderLock:
    """A lock file (``<pid> <host> <start> <run id>``) that one process at a time holds.

    Held by ``flock`` on the file where the system has it, so that the lock of a process that
    died (killed, crashed) is free again whatever its file still says; else by creating the file
    exclusively, a file whose pid is no longer alive on this host being taken over. ``release``
    removes the file."""

    def __init__(self, path):
        self.path = Path(path)
        self.fd: int | None = None

    def acquire(self) -> None:
        """Take the lock or raise :class:`FolderBusy`; OSError when the file cannot be made."""
        try:
            import fcntl
        except ImportError:  # no flock (Windows): exclusive creation, stale pids taken over
            fcntl = None
        for _ in range(100):
            if fcntl is None:
                fd = self._create_exclusive()
                if fd is None:
                    continue
            else:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    os.close(fd)
                    raise FolderBusy(self.path, lock_holder(self.path)) from None
                try:  # its holder may have released (removed) it between our open and flock
                    same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
                except FileNotFoundError:
                    same = False
                if not same:
                    os.close(fd)
                    continue
            os.ftruncate(fd, 0)
            os.write(fd, (f"{os.getpid()} {socket.gethostname()} "
                          f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {RUN_ID}\n").encode())
            self.fd = fd
            return
        raise FolderBusy(self.path, lock_holder(self.path))

    def _create_exclusive(self) -> int | None:
        try:
            return os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            holder = lock_holder(self.path)
            if holder and (holder["host"] != socket.gethostname() or _alive(holder["pid"])):
                raise FolderBusy(self.path, holder) from None
            try:  # stale: its process is gone
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            return None

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        os.close(self.fd)
        self.fd = None


class FolderBusy(Exception):
    def __init__(self, lock, holder: dict | None):
        self.lock, self.holder = Path(lock), holder
        who = (f"factorcal (pid {holder['pid']} on {holder['host']}, since {holder['since']})"
               if holder else "another factorcal run")
        super().__init__(who)


# ---------------------------------------------------------------------------------------------
# an output folder written as one unit
# ---------------------------------------------------------------------------------------------

#: What ``factorcal calibrate`` / ``report`` / ``export`` leave in a result folder (patterns).
RESULT_FOLDER = ("result.yaml", "report.html", "report.md", "report_*.png", "residuals.csv",
                 "consistency.yaml", "validation.yaml", "dataset")
#: What ``factorcal simulate`` writes (a dataset and its truth).
SIMULATION_FOLDER = ("dataset.yaml", "truth.yaml", "*.csv")


def result_folder_patterns() -> tuple[str, ...]:
    """RESULT_FOLDER and the default names of ``factorcal export``'s files."""
    from .export import DEFAULT_NAME_PATTERNS

    return RESULT_FOLDER + tuple(DEFAULT_NAME_PATTERNS)


def foreign_entries(folder: Path, patterns, marker: str | None) -> list[str] | None:
    """The entries of ``folder`` that no pattern matches (that factorcal did not write), or None
    when it is not one factorcal wrote at all (a non-empty folder without ``marker``)."""
    names = sorted(p.name for p in folder.iterdir()
                   if not any(fnmatch.fnmatchcase(p.name, own) for own in _OWN))
    if names and marker is not None and marker not in names:
        return None
    return [n for n in names if not any(fnmatch.fnmatchcase(n, p) for p in patterns)]


class OutputFolder:
    """``with OutputFolder(out) as folder:`` write into ``folder.path``; on leaving the block
    without an exception the folder replaces ``out`` whole (``folder.committed``), else it is
    removed and ``out`` is left as it was.

    ``patterns`` (fnmatch) name what a folder of this kind holds and ``marker`` the file that
    says it is one: ``out`` must not exist, be empty, or be such a folder holding nothing
    else (anything else would be deleted with it: refused, naming it); ``patterns=None``: only
    a new or empty folder. ``start_from_current``:
    ``folder.path`` starts as a copy of ``out`` (hard links, so it is cheap; files are only ever
    replaced, never written in place), for a command that adds to a folder (``report``).
    ``field``: what the user typed (``--out``, ``OUT_DIR``), for the error lines.
    """

    def __init__(self, out, *, patterns=RESULT_FOLDER, marker: str | None = "result.yaml",
                 start_from_current: bool = False, field: str = "--out"):
        self.shown = os.fspath(out)
        out = Path(out)
        self.out = out.resolve() if out.is_symlink() else Path(os.path.abspath(out))
        if patterns is RESULT_FOLDER:  # with the names of the exports written beside it
            patterns = result_folder_patterns()
        self.patterns, self.marker, self.field = patterns, marker, field
        self.start_from_current = start_from_current
        self.path: Path | None = None
        self.committed = False
        self.removed: list[str] = []  # entries of the previous folder the new one does not have
        self.in_place = False
        self._lock: FolderLock | None = None

    # -- checks, before any work ----------------------------------------------------------------
    def _error(self, expected: str, finding: str) -> InputError:
        return InputError(self.shown, self.field, expected, Finding(finding))

    def check(self) -> None:
        """Refuse at once what cannot be written: a file, a folder of other files, a place where
        no folder can be made. Creates the missing parent folders."""
        out = self.out
        if out.exists() and not out.is_dir():
            raise self._error("a folder to write", "it is a file")
        if out.is_dir() and self.patterns is None and any(out.iterdir()):
            raise self._error("a new or empty folder",
                              f"it holds {_some(sorted(p.name for p in out.iterdir()))}")
        if out.is_dir() and self.patterns is not None:
            foreign = foreign_entries(out, self.patterns, self.marker)
            if foreign is None:
                raise self._error(
                    "a new folder, an empty one or one factorcal wrote (writing it replaces it "
                    "whole)", f"it holds {_some(sorted(p.name for p in out.iterdir()))} and "
                    f"no {self.marker}")
            if foreign:
                raise self._error(
                    "a folder holding only what factorcal wrote (writing it replaces it whole)",
                    f"it also holds {_some(foreign)}: move them, or choose another {self.field}")
        above = next((p for p in out.parents if p.exists()), None)
        if above is not None and not above.is_dir():
            raise self._error("a folder to write", f"{above} is a file")
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise self._error("a folder that can be created", _why(err)) from None

    def __enter__(self) -> OutputFolder:
        self.check()
        out, parent = self.out, self.out.parent
        self.in_place = out.is_dir() and os.path.ismount(out)
        if not self.in_place:
            try:
                self._take_lock(parent / f".{out.name}.lock")
            except PermissionError:
                if not (out.is_dir() and os.access(out, os.W_OK | os.X_OK)):
                    raise self._error("a folder that can be written",
                                      f"{parent} cannot be written (permission denied)") from None
                self.in_place = True  # the parent is read-only: write inside the folder
        if self.in_place:
            self._take_lock(out / IN_PLACE_LOCK)
        try:
            self._remove_stale_temporaries()
            where = out if self.in_place else parent
            self.path = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=where))
            _as_mkdir(self.path)
            if self.start_from_current and out.is_dir():
                self._copy_current()
        except BaseException:
            self._cleanup()
            raise
        return self

    @contextmanager
    def locked(self):
        """Checked and locked, for a writer that puts the folder in place itself (in one
        rename: :func:`atomic_dir`); ``path`` is ``out``."""
        self.check()
        try:
            self._take_lock(self.out.parent / f".{self.out.name}.lock")
        except PermissionError:
            raise self._error("a folder that can be written", f"{self.out.parent} cannot be "
                              "written (permission denied)") from None
        self.path = self.out
        try:
            yield self
        finally:
            self._lock.release()
            self._lock = None

    def _take_lock(self, path: Path) -> None:
        lock = FolderLock(path)
        try:
            lock.acquire()
        except FolderBusy as busy:
            raise self._error("a folder that no other run is writing",
                              f"{busy} is writing it: wait for it to finish") from None
        except PermissionError:
            raise
        except OSError as err:
            raise self._error("a folder that can be written",
                              f"{path.parent} cannot be written ({err.strerror})") from None
        self._lock = lock

    def _remove_stale_temporaries(self) -> None:
        """Temporaries of an earlier run into this folder that was killed: nobody else writes
        here while we hold the lock, so they are stale."""
        where = self.out if self.in_place else self.out.parent
        for p in where.glob(f".{self.out.name}.tmp-*"):
            shutil.rmtree(p, ignore_errors=True)
        for p in where.glob(f".{self.out.name}.old-*"):
            shutil.rmtree(p, ignore_errors=True)

    def _copy_current(self) -> None:
        for entry in self.out.iterdir():
            if entry.name.startswith("."):  # the manifest, a lock, temporaries: not copied
                continue
            dst = self.path / entry.name
            if entry.is_dir():
                shutil.copytree(entry, dst, copy_function=_link_or_copy)
            else:
                _link_or_copy(entry, dst)

    # -- commit ----------------------------------------------------------------------------
    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self._commit()
        finally:
            self._cleanup()
        return False

    def _commit(self) -> None:
        out, new = self.out, self.path
        old_names = ({p.name for p in out.iterdir() if not p.name.startswith(".")}
                     if out.is_dir() else set())
        new_names = {p.name for p in new.iterdir()}
        self.removed = sorted(old_names - new_names - {MANIFEST})
        if self.in_place:
            self._commit_in_place()
        else:
            old = None
            with interrupts_deferred():
                try:
                    if out.is_dir():
                        shutil.copymode(out, new)  # the folder keeps its permissions
                        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
                        os.replace(out, old / out.name)
                    os.replace(new, out)
                except OSError as err:
                    if old is not None and not out.exists():
                        os.replace(old / out.name, out)
                    raise self._error("a folder that can be replaced", _why(err)) from None
                finally:
                    self.committed = not new.exists() and out.is_dir()
                    if self.committed:
                        self.path = out
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)

    def _commit_in_place(self) -> None:
        """Renaming the folder is impossible: its entries are moved in one by one (each one
        rename), the stale ones removed, and the manifest written last (removed first, so that
        a folder without it is known to be unfinished)."""
        out, new = self.out, self.path
        with interrupts_deferred():
            (out / MANIFEST).unlink(missing_ok=True)
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out))
            for entry in sorted(new.iterdir()):
                target = out / entry.name
                if target.is_dir() and not target.is_symlink():
                    os.replace(target, trash / entry.name)
                os.replace(entry, target)
            for name in self.removed:
                os.replace(out / name, trash / name)
            lines = [f"# factorcal run {RUN_ID}: sha256sum -c {MANIFEST}"]
            for f in sorted(p for p in out.rglob("*") if p.is_file()):
                rel = f.relative_to(out)
                if rel.parts[0].startswith("."):
                    continue
                lines.append(f"{_sha256(f)}  {rel.as_posix()}")
            write_atomic(out / MANIFEST, "\n".join(lines) + "\n")
            self.committed = True
        shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(new, ignore_errors=True)  # emptied
        self.path = out

    def _cleanup(self) -> None:
        if self.path is not None and not self.committed:
            shutil.rmtree(self.path, ignore_errors=True)
        if self._lock is not None:
            self._lock.release()
            self._lock = None


def _link_or_copy(src, dst) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _why(err: OSError) -> str:
    return f"{err.strerror or err}" + (f" ({err.filename})" if err.filename else "")


def _some(names, k: int = 4) -> str:
    names = list(names)
    shown = ", ".join(names[:k])
    return shown + (f" and {len(names) - k} more" if len(names) > k else "")


def copy_except(src, dst, skip) -> None:
    """Every file and folder directly in ``src`` copied into ``dst`` unchanged, but for the
    paths in ``skip`` (resolved) and hidden ones: a dataset's other files (truth.yaml,
    plus_import.yaml, a README) where a copy of it is made."""
    import shutil

    src, dst = Path(src), Path(dst)
    skip = {Path(s).resolve() for s in skip}
    for f in src.iterdir():
        if f.resolve() in skip or f.name.startswith("."):
            continue
        if f.is_dir():
            shutil.copytree(f, dst / f.name)
        else:
            shutil.copy2(f, dst / f.name)
