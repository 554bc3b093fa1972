"""``factorcal split``: one recording cut by time into K contiguous blocks, each a dataset.

Why blocks and not every n-th frame: neighbouring frames share the probe's motion, the
tracker's slowly drifting error and the probe's contact with the phantom, so a frame held out
between two calibration frames is nearly a copy of them, and an interleaved split flatters any
fit (issue 11: on PLUS fCal 1.2 an even/odd split scored factorcal 1.14 mm where a separate
validation recording gave 1.73 mm). A contiguous block shares with the other blocks only what
the whole cell shares: the honest held-out set of one recording.

The cut (equal sample count, not equal duration):
    The distinct times of the observation rows (frames, camera views, touches), in time order,
    are cut into K runs of equal count (differing by at most one). A dataset with
    no observations (pose streams alone, AX = YB) is cut by its streams' distinct sample times.
    Equal counts, not equal durations, because recordings pause: a gap would otherwise leave one
    block nearly empty. The boundary between two blocks lies halfway between the last time of
    the one and the first of the next; every row of every stream and observation CSV goes to
    the block its ``t`` falls in (stream samples before the first or after the last observation
    go to the first or the last block).

Margin for time offsets:
    A sensor that declares ``time_offset`` sees the pose streams at ``t + dt``, interpolated on
    SE(3) between the two samples around it (``factorcal.engine``); a row whose ``t + dt`` falls
    outside a stream is dropped. Where any sensor declares one, each block's streams keep the
    samples within ``margin`` s beyond its first and last observation time (default
    ``TIME_OFFSET_MARGIN_S`` plus the largest declared offset), so that the edge rows keep
    their brackets. Those few samples are shared with the neighbouring block. Without time
    offsets the streams are partitioned exactly.

What each block holds (``OUT/block1`` ... ``OUT/blockK``; with ``complements`` also each
block's complement, the other blocks together, e.g. ``OUT/block2+3+4``), a valid
``factorcal-dataset/1``:
    every stream and observation CSV restricted to the block, each line copied as written
    (header, column names and number formatting unchanged); ``dataset.yaml`` as it was, less an
    observation that has no row in the block (named in the returned notes); every other file
    or folder of the dataset copied unchanged (``truth.yaml``, ``plus_import.yaml``, ...).
    Images: a folder of ``<t>.png`` is restricted to the block's images (hard links where the
    file system allows, else copies); a PLUS metafile cannot be cut without rewriting it, so
    ``images:`` is left out of the blocks (they carry the observation CSVs segmented from it).
    Observations whose CSV does not exist yet are detected first, as ``calibrate`` would
    (``factorcal.pipeline.with_observations``), and the blocks cut from the detected CSVs.

Refused (exit code 2, one line): K < 2, more blocks than distinct times, a block in which no
observation (or, for a dataset of streams alone, no stream) has a row, a stream without a
sample in a block that one of its observations needs, an output folder that is a file. Each
block is loaded by the dataset loader before the output folder is put in place (written as one
unit: a temporary sibling, then renamed).
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml

from .errors import Finding, InputError

#: Default stream margin (s) beyond a block's observations when a sensor has a time offset.
TIME_OFFSET_MARGIN_S = 1.0
#: Stream time column names (as the loader accepts them, case-insensitive).
_STREAM_TIME_NAMES = ("t", "time", "timestamp")
BLOCK_PREFIX = "block"


def block_boundaries(times: np.ndarray, k: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """The K - 1 cut times of ``times`` (any order, repeats allowed) into K runs of equal count
    of distinct times, and the distinct times of each run. The cut lies halfway between the
    last time of one run and the first of the next."""
    u = np.unique(np.asarray(times, float))
    edges = [len(u) * j // k for j in range(k + 1)]
    runs = [u[edges[j]:edges[j + 1]] for j in range(k)]
    cuts = np.array([(u[edges[j] - 1] + u[edges[j]]) / 2 for j in range(1, k)])
    return cuts, runs


def _block_of(t: np.ndarray, cuts: np.ndarray) -> np.ndarray:
    """Block index (0-based) of each time: the number of cuts at or below it."""
    return np.searchsorted(cuts, t, side="right")


class _Csv:
    """A CSV file as its lines: the header line and each data line kept as written, with the
    value of its time column."""

    def __init__(self, path: Path, time_names: tuple[str, ...]):
        self.path = path
        text = path.read_text(encoding="utf-8-sig")
        lines = text.splitlines()
        self.header = lines[0]
        names = [h.strip().lower() for h in next(csv.reader([self.header]))]
        col = next(i for i, h in enumerate(names) if h in time_names)  # the loader checked
        self.lines = [ln for ln in lines[1:] if ln.strip(" ,\t")]
        self.t = np.array([float(next(csv.reader(io.StringIO(ln)))[col]) for ln in self.lines])

    def write(self, out: Path, keep: np.ndarray) -> int:
        rows = [ln for ln, k in zip(self.lines, keep) if k]
        out.write_text("\n".join([self.header, *rows]) + "\n")
        return len(rows)


def detected(dataset: Path, work: Path) -> Path:
    """The dataset itself, or a copy (``work/dataset``) with its pending observation CSVs
    detected from its images, as ``calibrate`` does."""
    from .pipeline import needs_detection, with_observations

    if not needs_detection(dataset):
        return dataset
    return with_observations(dataset, work, quiet=True)


def part_name(blocks) -> str:
    """Folder name of a set of blocks (0-based indices): ``block2``, ``block1+3+4``."""
    return BLOCK_PREFIX + "+".join(str(j + 1) for j in sorted(blocks))


def split_blocks(dataset_dir, k: int, out_dir, *, complements: bool = False,
                 margin_s: float | None = None, notes: list | None = None) -> list[Path]:
    """Cut a dataset into ``k`` contiguous blocks ``out_dir/block1..k`` (module docstring);
    returns their paths, in time order.

    ``complements`` (k > 2): also write each block's complement, the other blocks together
    (``block2+3+4`` beside ``block1``): the held-out set of a calibration on one block. Their
    paths follow the blocks' in the returned list (complement of block 1 first).
    ``margin_s``: the stream margin beyond each block's observations when a sensor declares a
    time offset (default ``TIME_OFFSET_MARGIN_S`` + the largest declared offset; ignored
    without one). ``notes`` (a list) receives one line per observation left out of a block for
    want of rows."""
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 2:
        raise InputError("command line", "--blocks", "an integer K >= 2 (blocks to cut)", k)
    parts = [{j} for j in range(k)]
    if complements and k > 2:
        parts += [set(range(k)) - {j} for j in range(k)]
    return _cut(dataset_dir, k, out_dir, parts, margin_s, [] if notes is None else notes)


def _cut(dataset_dir, k: int, out_dir, parts: list[set], margin_s, notes: list) -> list[Path]:
    """Write each part (a set of 0-based block indices) of the k-block cut as a dataset."""
    from .dataset import load_dataset
    from .files import OutputFolder, atomic_dir

    src = Path(dataset_dir)
    if src.is_file():
        raise InputError(str(src), "DATASET", "a dataset directory (holding dataset.yaml)",
                         Finding("a file was given"))
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(str(out), "--out", "a folder to write the blocks to", Finding("a file"))
    if out.resolve() == src.resolve():
        raise InputError(str(out), "--out", "a folder other than the dataset's own",
                         Finding("it is the dataset"))
    # the folder is replaced whole: refuse one holding anything split did not write
    OutputFolder(out, patterns=(f"{BLOCK_PREFIX}*",), marker=None).check()
    with tempfile.TemporaryDirectory() as tmp:
        src = detected(src, Path(tmp) / "detect")
        ds = load_dataset(src)  # the loader's own refusals first
        doc = yaml.safe_load((src / "dataset.yaml").read_text(encoding="utf-8-sig"))
        doc["observations"] = list(doc.get("observations") or [])
        streams = [e["stream"] for e in doc["transforms"] if "stream" in e]
        tables = {f: _Csv(src / f, _STREAM_TIME_NAMES) for f in streams}
        obs_tables = [_Csv(src / o["file"], ("t",)) for o in doc["observations"]]
        if ds.observations:
            basis, what = np.concatenate([o.t for o in ds.observations]), "observation"
        else:
            basis, what = np.concatenate([tab.t for tab in tables.values()]), "stream sample"
        n_times = len(np.unique(basis))
        if n_times < k:
            raise InputError(str(src / "dataset.yaml"), "observations" if ds.observations else
                             "transforms", f"at least {k} distinct {what} times to cut into "
                             f"{k} blocks", Finding(f"there are {n_times}"))
        cuts, runs = block_boundaries(basis, k)
        offsets = [s.time_offset for s in ds.sensors.values() if s.time_offset is not None]
        margin = None
        if offsets and ds.observations:
            margin = (TIME_OFFSET_MARGIN_S + max(abs(x) for x in offsets)
                      if margin_s is None else float(margin_s))
        images = (src / doc["images"]) if doc.get("images") else None
        skip = {*streams, *(o["file"] for o in doc["observations"]), "dataset.yaml",
                *([doc["images"]] if images is not None else [])}
        paths = []
        with atomic_dir(out) as stage:
            for part in parts:
                name = part_name(part)
                d = stage / name
                d.mkdir()
                _copy_others(src, d, skip)
                span = ", ".join(f"{runs[j][0]:.6g}..{runs[j][-1]:.6g}" for j in sorted(part))
                block_doc = dict(doc)
                kept_obs = []
                for i, (o, tab) in enumerate(zip(doc["observations"], obs_tables)):
                    keep = np.isin(_block_of(tab.t, cuts), list(part))
                    if not keep.any():
                        notes.append(f"{name}: observations[{i}] ({o['file']}) has no row in "
                                     f"t = {span} s: left out of this block")
                        continue
                    tab.write(d / o["file"], keep)
                    kept_obs.append(o)
                if ds.observations and not kept_obs:
                    raise InputError(str(src / "dataset.yaml"), "observations",
                                     f"observation rows in every block ({name}: t = {span} s)",
                                     Finding("it has none"))
                block_doc["observations"] = kept_obs
                for f, tab in tables.items():
                    keep = np.isin(_block_of(tab.t, cuts), list(part))
                    if margin is not None:
                        for j in part:
                            keep |= (tab.t >= runs[j][0] - margin) & (tab.t <= runs[j][-1]
                                                                      + margin)
                    if not keep.any():
                        raise InputError(f, "column t", f"samples in every block ({name}: t = "
                                         f"{span} s)", Finding(
                                             f"it has none there (its samples span "
                                             f"{tab.t.min():.6g}..{tab.t.max():.6g} s)"))
                    tab.write(d / f, keep)
                if images is not None and images.is_dir():
                    _restrict_pngs(images, d / doc["images"], cuts, part)
                elif images is not None:
                    block_doc.pop("images")  # a metafile: the CSVs segmented from it stay
                (d / "dataset.yaml").write_text(yaml.safe_dump(block_doc, sort_keys=False,
                                                               width=100))
                try:
                    load_dataset(d)
                except InputError as err:  # name the block, keep the loader's line
                    raise InputError(f"{name}/{err.file}", err.field, err.expected,
                                     err.got) from None
                paths.append(out / name)
    return paths


def _copy_others(src: Path, dst: Path, skip: set) -> None:
    """Every file and folder of the dataset that dataset.yaml does not name as a CSV or the
    images, copied unchanged (truth.yaml, plus_import.yaml, a README, ...)."""
    from .files import copy_except

    copy_except(src, dst, {src / s for s in skip})


def _restrict_pngs(folder: Path, out: Path, cuts: np.ndarray, part: set) -> None:
    """The part's ``<t>.png`` images (hard links where possible, else copies)."""
    out.mkdir(parents=True)
    for f in folder.iterdir():
        if f.suffix.lower() != ".png" or not f.is_file():
            continue
        if int(_block_of(np.array([float(f.stem)]), cuts)[0]) not in part:
            continue
        try:
            os.link(f, out / f.name)
        except OSError:
            shutil.copy2(f, out / f.name)


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def add_parser(subparsers) -> None:
    s = subparsers.add_parser(
        "split", help="cut one recording by time into K contiguous blocks (held-out data)",
        description="Cut a dataset into K contiguous blocks of equal observation count, each "
        "a dataset (OUT/block1..K): calibrate on one, validate on another.")
    s.add_argument("dataset", type=Path, help="dataset directory (with dataset.yaml)")
    s.add_argument("--blocks", type=int, required=True, metavar="K", help="number of blocks")
    s.add_argument("--out", type=Path, required=True, help="folder for block1 .. blockK")
    s.add_argument("--complements", action="store_true", help="also write each block's "
                   "complement, the other blocks together (block2+3+4 beside block1), K > 2")
    s.add_argument("--margin", type=float, help="seconds of stream kept beyond each block "
                   "when a sensor has a time offset (default 1 s + the largest declared one)")
    s.add_argument("--quiet", action="store_true", help="nothing on stdout")


def run(args) -> int:
    notes: list[str] = []
    paths = split_blocks(args.dataset, args.blocks, args.out, complements=args.complements,
                         margin_s=args.margin, notes=notes)
    for line in notes:
        print(f"note: {line}")
    for p in paths:
        print(f"block: {p / 'dataset.yaml'}")
    return 0
