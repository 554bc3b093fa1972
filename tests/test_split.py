"""``factorcal split``: a recording cut by time into K contiguous blocks, each a valid dataset.

Checked against the input files themselves: every data line of every CSV lands, as written, in
exactly one block (streams in the block its time falls in, observations likewise), the blocks
follow each other in time with equal counts of observation times, headers and other files are
unchanged; a sensor with a time offset keeps its streams' margin; PNG images are restricted;
bad requests exit 2 with one line.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from factorcal.dataset import load_dataset
from factorcal.datasets.rigs import simulate
from factorcal.split import TIME_OFFSET_MARGIN_S, block_boundaries, split_blocks

#: The rigs' lag of a late image stream (s) for the time-offset case.
LAG_S = 0.06


def _lines(path: Path) -> tuple[str, list[str]]:
    text = path.read_text().splitlines()
    return text[0], [ln for ln in text[1:] if ln.strip()]


def _t(line: str) -> float:
    return float(line.split(",", 1)[0])


def test_block_boundaries_equal_counts_and_halfway_cuts():
    t = np.array([0.0, 1.0, 1.0, 2.0, 5.0, 6.0, 7.0])  # 6 distinct times, a repeat, a gap
    cuts, runs = block_boundaries(t, 3)
    assert [r.tolist() for r in runs] == [[0.0, 1.0], [2.0, 5.0], [6.0, 7.0]]
    assert cuts.tolist() == [1.5, 5.5]
    cuts, runs = block_boundaries(np.arange(7.0), 2)  # 7 times: 3 and 4
    assert [len(r) for r in runs] == [3, 4] and cuts.tolist() == [2.5]


def test_blocks_partition_every_csv_line_in_time_order(tmp_path):
    src = simulate("zphantom_tracked", tmp_path / "all", seed=2, n=30)
    k = 3
    blocks = split_blocks(src, k, tmp_path / "out")
    assert [b.name for b in blocks] == ["block1", "block2", "block3"]
    doc = yaml.safe_load((src / "dataset.yaml").read_text())
    files = [e["stream"] for e in doc["transforms"] if "stream" in e] + \
        [o["file"] for o in doc["observations"]]
    obs_file = doc["observations"][0]["file"]
    ranges = []
    for f in files:
        header, lines = _lines(src / f)
        got = []
        for b in blocks:
            h, part = _lines(b / f)
            assert h == header  # header and column names kept
            got += part
            if f == obs_file:
                ranges.append((min(map(_t, part)), max(map(_t, part)),
                               len({_t(x) for x in part})))
        assert got == lines  # every line once, as written, in order
    # contiguous, equal counts of observation times (30 frames: 10 each)
    assert [r[2] for r in ranges] == [10, 10, 10]
    assert all(ranges[j][1] < ranges[j + 1][0] for j in range(k - 1))
    # each stream sample sits in the block of the frames it is nearest in time to
    for b, (lo, hi, _) in zip(blocks, ranges):
        _, part = _lines(b / "tracker_probe.csv")
        assert lo <= min(map(_t, part)) and max(map(_t, part)) <= hi
        assert (b / "truth.yaml").read_bytes() == (src / "truth.yaml").read_bytes()
        bdoc = yaml.safe_load((b / "dataset.yaml").read_text())
        assert bdoc == doc  # dataset.yaml unchanged (no images, every observation present)
        ds = load_dataset(b)
        assert len(np.unique(ds.observations[0].t)) == 10


def test_complements_are_the_other_blocks_together(tmp_path):
    src = simulate("tracker_robot", tmp_path / "all", seed=1, n=20)  # pose streams alone
    paths = split_blocks(src, 4, tmp_path / "out", complements=True)
    names = [p.name for p in paths]
    assert names == ["block1", "block2", "block3", "block4",
                     "block2+3+4", "block1+3+4", "block1+2+4", "block1+2+3"]
    _, all_lines = _lines(src / "robot.csv")
    parts = [set(_lines(p / "robot.csv")[1]) for p in paths[:4]]
    assert [len(p) for p in parts] == [5, 5, 5, 5]  # by stream sample times: 20 poses
    for j in range(4):
        rest = set().union(*(parts[i] for i in range(4) if i != j))
        assert set(_lines(paths[4 + j] / "robot.csv")[1]) == rest
    assert set().union(*parts) == set(all_lines)


def test_time_offset_keeps_a_stream_margin_around_each_block(tmp_path):
    """A sensor with a time offset sees the streams at t + dt: each block keeps, beside its own
    part of the streams, the samples within the margin beyond its first and last frame (the
    rig declares ``time_offset: unknown``, start 0: margin TIME_OFFSET_MARGIN_S), and its
    calibration finds the lag within its own sigma."""
    from factorcal.solve import calibrate

    src = simulate("zphantom_tracked", tmp_path / "all", seed=1, n=40, lag=LAG_S)
    blocks = split_blocks(src, 2, tmp_path / "out")
    t_stream = np.array([_t(x) for x in _lines(src / "tracker_probe.csv")[1]])
    t_obs = [np.array([_t(x) for x in _lines(b / "us_wires.csv")[1]]) for b in blocks]
    cut = (t_obs[0].max() + t_obs[1].min()) / 2
    own = [t_stream[t_stream <= cut], t_stream[t_stream > cut]]
    for b, t_o, mine in zip(blocks, t_obs, own):
        t_b = np.array([_t(x) for x in _lines(b / "tracker_probe.csv")[1]])
        near = t_stream[(t_stream >= t_o.min() - TIME_OFFSET_MARGIN_S)
                        & (t_stream <= t_o.max() + TIME_OFFSET_MARGIN_S)]
        assert set(t_b) == set(mine) | set(near)
        assert len(set(near) - set(mine)) >= 10  # the margin reaches across the cut
    sol = calibrate(blocks[1])
    dt, sd = sol.values["time_offsets/us"][0], np.sqrt(sol.covariance["time_offsets/us"][0, 0])
    assert abs(dt - LAG_S) < 4 * sd


def test_png_images_are_restricted_to_the_block(tmp_path):
    src = simulate("crosswire_tracked", tmp_path / "all", seed=1, n=12)
    doc = yaml.safe_load((src / "dataset.yaml").read_text())
    frames = src / "frames"
    frames.mkdir()
    _, lines = _lines(src / doc["observations"][0]["file"])
    stamps = sorted({x.split(",", 1)[0] for x in lines}, key=float)
    for k, s in enumerate(stamps):  # tiny distinct images named by timestamp
        cv2.imwrite(str(frames / f"{s}.png"), np.full((2, 2), k, np.uint8))
    doc["images"] = "frames"
    (src / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    b1, b2 = split_blocks(src, 2, tmp_path / "out")
    for b, want in ((b1, stamps[:6]), (b2, stamps[6:])):
        names = sorted((f.stem for f in (b / "frames").iterdir()), key=float)
        assert names == want
        for s in want:
            assert (b / "frames" / f"{s}.png").read_bytes() == (frames / f"{s}.png").read_bytes()
        assert yaml.safe_load((b / "dataset.yaml").read_text())["images"] == "frames"
        assert load_dataset(b).images == b / "frames"


def test_an_observation_missing_from_a_block_is_left_out_with_a_note(tmp_path):
    """An observation recorded in the second half only (a copy of the late cross-wire rows):
    the first block has none of its rows; it is left out of that block's dataset.yaml and
    named in the notes."""
    src = simulate("bxp", tmp_path / "all", seed=1, n=20)
    doc = yaml.safe_load((src / "dataset.yaml").read_text())
    obs = doc["observations"][0]
    header, lines = _lines(src / obs["file"])
    late = [ln for ln in lines if _t(ln) >= _t(lines[len(lines) // 2])]
    (src / "late.csv").write_text("\n".join([header, *late]) + "\n")
    doc["observations"].append({**obs, "file": "late.csv"})
    (src / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    notes = []
    b1, b2 = split_blocks(src, 2, tmp_path / "out", notes=notes)
    assert len(notes) == 1 and notes[0].startswith("block1: observations[1] (late.csv)")
    assert [o["file"] for o in yaml.safe_load((b1 / "dataset.yaml").read_text())
            ["observations"]] == [obs["file"]]
    assert len(yaml.safe_load((b2 / "dataset.yaml").read_text())["observations"]) == 2
    assert not (b1 / "late.csv").exists()


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "factorcal", *map(str, args)],
                          capture_output=True, text=True)


def _refused(capsys, *args) -> str:
    """The CLI in-process (a subprocess per case costs seconds): exit 2 and one stderr line."""
    from factorcal.cli import main

    code = main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    return err[0]


def test_cli_writes_blocks_and_refuses_bad_requests_in_one_line(tmp_path, capsys):
    src = simulate("handeye", tmp_path / "he", seed=1, n=8)
    p = run_cli("split", src, "--blocks", "2", "--out", tmp_path / "out")
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines() == [f"block: {tmp_path / 'out' / b / 'dataset.yaml'}"
                                     for b in ("block1", "block2")]
    bad = tmp_path / "bad"
    line = _refused(capsys, "split", src, "--blocks", "1", "--out", bad)
    assert line == ("factorcal: error: command line: --blocks: expected an integer K >= 2 "
                    "(blocks to cut), got 1")
    line = _refused(capsys, "split", src, "--blocks", "9", "--out", bad)
    assert line.endswith("dataset.yaml: observations: expected at least 9 distinct observation "
                         "times to cut into 9 blocks, but there are 8")
    # a stream recorded in one part only (seed 003's protocol: robot 2's boards after robot
    # 1's): the block without its samples is named
    dual = simulate("dual_robot", tmp_path / "dual", seed=1, n=6)
    line = _refused(capsys, "split", dual, "--blocks", "2", "--out", bad)
    # the file named with the dataset's folder (issue 12)
    assert line.startswith(f"factorcal: error: {dual / 'robot2.csv'}: column t: expected "
                           "samples in every block (block1")
    (tmp_path / "file").write_text("")
    line = _refused(capsys, "split", src, "--blocks", "2", "--out", tmp_path / "file")
    assert "--out: expected a folder to write the blocks to" in line
    line = _refused(capsys, "split", src / "robot.csv", "--blocks", "2", "--out", bad)
    assert "expected a dataset directory" in line
    assert not bad.exists()  # nothing written by a refused split


def test_split_into_a_folder_of_other_files_is_refused_and_they_are_kept(tmp_path, capsys):
    """--out is replaced whole: a folder holding files split did not write is refused (exit 2,
    one line naming them) and left as it was; split's own previous blocks are replaced."""
    from factorcal.cli import main

    src = simulate("handeye", tmp_path / "he", seed=1, n=8)
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.txt").write_text("two years")
    line = _refused(capsys, "split", src, "--blocks", "2", "--out", precious)
    assert line.startswith(f"factorcal: error: {precious}: --out: expected a folder holding "
                           "only what factorcal wrote") and "thesis.txt" in line
    assert sorted(p.name for p in precious.iterdir()) == ["thesis.txt"]
    assert (precious / "thesis.txt").read_text() == "two years"
    out = tmp_path / "out"
    assert main(["split", str(src), "--blocks", "3", "--out", str(out)]) == 0
    assert main(["split", str(src), "--blocks", "2", "--out", str(out)]) == 0  # its own: replaced
    assert sorted(p.name for p in out.iterdir()) == ["block1", "block2"]


def test_plus_recording_is_segmented_then_cut_and_its_metafile_left_behind(tmp_path):
    """An imported PLUS recording has a metafile and no observation CSV yet: split segments it
    first (as calibrate would), cuts the detected rows, and leaves ``images:`` out of the
    blocks (a metafile cannot be cut without rewriting it)."""
    from plus_data import CFG, HAVE_DATA, SEQ

    if not HAVE_DATA:
        pytest.skip("PLUS recordings not found under shared/data")
    from factorcal.plus import import_plus

    src = import_plus(CFG["2.0"], SEQ["2.0"], tmp_path / "plus")
    before = sorted(f.name for f in src.iterdir())
    blocks = split_blocks(src, 2, tmp_path / "out")
    assert sorted(f.name for f in src.iterdir()) == before  # the input is not written to
    rows, frames = [], []
    for b in blocks:
        doc = yaml.safe_load((b / "dataset.yaml").read_text())
        assert "images" not in doc and [o["file"] for o in doc["observations"]] == \
            ["us_wires.csv"]
        assert not list(b.glob("*.mha"))
        assert (b / "plus_import.yaml").read_bytes() == (src / "plus_import.yaml").read_bytes()
        part = _lines(b / "us_wires.csv")[1]
        rows += part
        frames.append(sorted({_t(x) for x in part}))
        load_dataset(b)
    assert frames[0][-1] < frames[1][0] and abs(len(frames[0]) - len(frames[1])) <= 1
    assert len(rows) == len(set(rows)) > 1500  # 190 frames x 9 wires, less what is not found
