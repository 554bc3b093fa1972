"""factorcal.png reads every image as OpenCV reads it: the PNGs it decodes itself (8-bit grey,
rows filtered None / Sub / Up) to the bit, every other file by handing it to OpenCV. The PNGs
here come from OpenCV's writer at each compression level and from an encoder in this file that
chooses each row's filter, so that all five PNG filters, split IDAT chunks, extra chunks and
broken files are met."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from factorcal.png import SIGNATURE, decode_grey, read_grey


def _chunk(kind: bytes, body: bytes) -> bytes:
    return (struct.pack(">I", len(body)) + kind + body
            + struct.pack(">I", zlib.crc32(body, zlib.crc32(kind))))


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def _filtered(img: np.ndarray, filters) -> bytes:
    """The PNG filter stream of an 8-bit grey image, row y filtered with filters[y] (0 None,
    1 Sub, 2 Up, 3 Average, 4 Paeth), as the PNG specification defines them."""
    out = bytearray()
    H, W = img.shape
    x = img.astype(int)
    for y in range(H):
        f = int(filters[y])
        up = x[y - 1] if y else np.zeros(W, int)
        left = np.r_[0, x[y, :-1]]
        upleft = np.r_[0, up[:-1]]
        if f == 0:
            pred = np.zeros(W, int)
        elif f == 1:
            pred = left
        elif f == 2:
            pred = up
        elif f == 3:
            pred = (left + up) // 2
        else:
            pred = np.array([_paeth(a, b, c) for a, b, c in zip(left, up, upleft)])
        out.append(f)
        out += ((x[y] - pred) % 256).astype(np.uint8).tobytes()
    return bytes(out)


def encode(img: np.ndarray, filters, *, extra=(), split: int = 0, depth=8, colour=0,
           interlace=0, stream: bytes | None = None) -> bytes:
    """A PNG of ``img`` with the given row filters; ``extra``: (kind, body) chunks before the
    IDAT; ``split``: IDAT chunks of this many bytes (0: one)."""
    H, W = img.shape[:2]
    data = zlib.compress(_filtered(img, filters)) if stream is None else stream
    parts = [data[i:i + split] for i in range(0, len(data), split)] if split else [data]
    return (SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, depth, colour, 0, 0,
                                                    interlace))
            + b"".join(_chunk(k, b) for k, b in extra)
            + b"".join(_chunk(b"IDAT", p) for p in parts) + _chunk(b"IEND", b""))


def opencv(data: bytes):
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)


def _image(rng, H, W):
    img = rng.integers(0, 256, (H, W)).astype(np.uint8)
    img[: H // 2] = np.clip(np.arange(W) * 3 % 256, 0, 255).astype(np.uint8)  # a smooth half
    return img


@pytest.mark.parametrize("level", [None, *range(10)])
def test_opencv_written_frames_are_read_as_opencv_reads_them(tmp_path, level):
    """Frames of OpenCV's writer, at its default settings and at every compression level (a
    640 x 480 frame half smooth, half noise; odd and one-pixel sizes): read_grey gives
    OpenCV's pixels. The default writes every row Sub: decoded here (the path the jobs take);
    an explicit level lets libpng choose each row's filter, Average and Paeth among them."""
    rng = np.random.default_rng(level or 0)
    for H, W in [(480, 640), (7, 13), (1, 1), (1, 9), (5, 1)]:
        img = _image(rng, H, W)
        path = tmp_path / f"f_{H}x{W}.png"
        params = [] if level is None else [cv2.IMWRITE_PNG_COMPRESSION, level]
        assert cv2.imwrite(str(path), img, params)
        want = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        got = read_grey(path)
        assert got.dtype == np.uint8 and got.shape == want.shape and np.array_equal(got, want)
        assert got.flags.c_contiguous and got.flags.writeable
        fast = decode_grey(path.read_bytes())
        assert fast is None or np.array_equal(fast, want)
        if level is None:
            assert fast is not None


def test_a_folder_whose_png_is_not_decoded_here_goes_to_opencv(tmp_path, monkeypatch):
    """After a file with Paeth rows (inflated, then handed to OpenCV), the folder's later files
    go to OpenCV without an inflate here; another folder keeps the fast path."""
    import factorcal.png as png

    img = _image(np.random.default_rng(8), 9, 14)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "0.png").write_bytes(encode(img, [4] * 9))
    for folder in "ab":
        (tmp_path / folder / "1.png").write_bytes(encode(img, [1] * 9))
    tried = []
    monkeypatch.setattr(png, "decode_grey", lambda data: tried.append(1) or decode_grey(data))
    for rel in ["a/0.png", "a/1.png", "b/1.png"]:
        assert np.array_equal(png.read_grey(tmp_path / rel), img)
    assert len(tried) == 2  # a/0.png and b/1.png


@pytest.mark.parametrize("filters", ["0", "1", "2", "3", "4", "01201", "4120", "2222", "1112"])
def test_each_row_filter(filters):
    """Every filter (None, Sub, Up alone and mixed, runs of Up rows; Average and Paeth), the
    stream split over IDAT chunks: decoded here where the rows are None / Sub / Up, handed to
    OpenCV where one is not; the pixels are the image's either way."""
    rng = np.random.default_rng(len(filters))
    img = _image(rng, 11, 17)
    rows = [int(filters[y % len(filters)]) for y in range(11)]
    data = encode(img, rows, split=37)
    assert np.array_equal(opencv(data), img)  # this file's encoder writes valid PNGs
    fast = decode_grey(data)
    if max(rows) <= 2:
        assert fast is not None and np.array_equal(fast, img) and fast.flags.c_contiguous
    else:
        assert fast is None
    assert np.array_equal(read_grey_bytes(data), img)


def read_grey_bytes(data: bytes, tmp=[]):  # noqa: B006 - a per-session scratch folder
    import tempfile
    from pathlib import Path

    if not tmp:
        tmp.append(Path(tempfile.mkdtemp()))
    path = tmp[0] / "f.png"
    path.write_bytes(data)
    return read_grey(path)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(1, 9), st.integers(1, 23), st.lists(st.integers(0, 2), min_size=1,
                                                        max_size=9), st.integers(0, 2 ** 32 - 1))
def test_random_images_and_row_filters_decode_to_the_image(H, W, filters, seed):
    img = np.random.default_rng(seed).integers(0, 256, (H, W)).astype(np.uint8)
    rows = [filters[y % len(filters)] for y in range(H)]
    got = decode_grey(encode(img, rows, split=1 + seed % 50))
    assert got is not None and np.array_equal(got, img)


def test_harmless_chunks_keep_the_fast_path_and_others_go_to_opencv():
    """Text, time and pixel-size chunks change no pixel: decoded here. A gamma or
    transparency chunk, a 16-bit, colour or interlaced image: OpenCV's answer."""
    rng = np.random.default_rng(3)
    img = _image(rng, 6, 10)
    text = (b"tEXt", b"Software\0factorcal test")
    phys = (b"pHYs", struct.pack(">IIB", 10000, 10000, 1))
    fast = decode_grey(encode(img, [1] * 6, extra=[text, phys]))
    assert fast is not None and np.array_equal(fast, img)
    for extra in ([(b"gAMA", struct.pack(">I", 45455))], [(b"tRNS", struct.pack(">H", 7))]):
        data = encode(img, [1] * 6, extra=extra)
        assert decode_grey(data) is None
        assert np.array_equal(read_grey_bytes(data), opencv(data))
    for kw, shape in [({"depth": 16}, None), ({"colour": 2}, (6, 10, 3))]:
        src = rng.integers(0, 256, shape or (6, 10)).astype(np.uint8)
        ok, buf = cv2.imencode(".png", src.astype(np.uint16) * 257 if kw.get("depth") else src)
        assert ok and decode_grey(buf.tobytes()) is None
        assert np.array_equal(read_grey_bytes(buf.tobytes()), opencv(buf.tobytes()))
    assert decode_grey(encode(img, [1] * 6, interlace=1)) is None
    # a text chunk between two IDATs: not a valid PNG (libpng's judgement, not ours)
    data = encode(img, [1] * 6, split=20)
    second = data.index(b"IDAT", data.index(b"IDAT") + 4) - 4
    split_by_text = data[:second] + _chunk(*text) + data[second:]
    assert decode_grey(split_by_text) is None
    got, want = read_grey_bytes(split_by_text), opencv(split_by_text)
    assert (got is None and want is None) or np.array_equal(got, want)


def test_broken_files_are_opencvs_to_judge():
    """A chunk whose CRC does not match, a stream whose checksum does not (CRC recomputed), a
    truncated file, a stream holding more than the image or less, no IEND, chunks before
    IHDR, a header claiming more pixels than its stream can hold, an empty file, a JPEG: not
    decoded here; read_grey then gives
    exactly what OpenCV gives (None or its pixels)."""
    rng = np.random.default_rng(4)
    img = _image(rng, 8, 12)
    good = encode(img, [1, 2, 0, 1, 1, 2, 2, 1])
    assert decode_grey(good) is not None
    flipped = bytearray(good)
    flipped[60] ^= 0x10  # inside the IDAT data: its CRC no longer matches
    stream = bytearray(zlib.compress(_filtered(img, [1] * 8)))
    stream[-1] ^= 1  # the Adler-32 checksum
    longer = zlib.compress(_filtered(img, [1] * 8) + b"\x01" + b"\0" * 12)
    shorter = zlib.compress(_filtered(img, [1] * 8)[:-13])
    idat_at = good.index(b"IDAT") - 4
    huge = bytearray(good)  # a header claiming 2^31 x 2^31 pixels: no 4 EiB buffer is made
    huge[16:24] = struct.pack(">II", 2 ** 31 - 1, 2 ** 31 - 1)
    huge[29:33] = struct.pack(">I", zlib.crc32(bytes(huge[12:29])))
    cases = [bytes(flipped), encode(img, [1] * 8, stream=bytes(stream)), good[:-20],
             encode(img, [1] * 8, stream=longer), encode(img, [1] * 8, stream=shorter),
             good[:-12], SIGNATURE + good[idat_at:], bytes(huge), b"", b"not an image at all"]
    ok, jpeg = cv2.imencode(".jpg", img)
    cases.append(jpeg.tobytes())
    for data in cases:
        if data[:8] == SIGNATURE:
            assert decode_grey(data) is None
        want = opencv(data) if data else None
        got = read_grey_bytes(data)
        assert (got is None and want is None) or np.array_equal(got, want)
    assert decode_grey(jpeg.tobytes()) is None
    # a side longer than libpng's default limit: OpenCV's (libpng's) to judge
    wide = encode(np.zeros((1, 1_000_001), np.uint8), [0])
    assert decode_grey(wide) is None and decode_grey(encode(img, [0] * 8)) is not None
    got, want = read_grey_bytes(wide), opencv(wide)
    assert (got is None and want is None) or np.array_equal(got, want)


def test_missing_file_and_folder_read_as_opencv_reads_them(tmp_path):
    assert read_grey(tmp_path / "missing.png") is None
    assert cv2.imread(str(tmp_path / "missing.png"), cv2.IMREAD_GRAYSCALE) is None
    assert read_grey(tmp_path) is None
