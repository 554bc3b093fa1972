"""Ultrasound frames from PNG files, at libdeflate's speed where the file allows it.

OpenCV's PNG reader (libpng) takes 2.4-2.9 ms for a 640 x 480 grey frame on this project's
machines, half of seed 002's whole job (3,000 frames from images to report): libpng inflates
row by row through the system's zlib. What OpenCV's ``imwrite`` writes at its default
settings (and many a pipeline with it, factorcal's renderer too) is 8-bit grey, not
interlaced, every row filtered with Sub. Such a file, or one whose rows use None, Sub or Up,
is decoded here in one piece: its IDAT stream by libdeflate (``imagecodecs.deflate_decode``,
its checksum checked), its Sub rows by a cumulative sum along the row and its Up rows by one
down the column (``imagecodecs.delta_decode``): 1.3 ms a frame. The pixels are OpenCV's to
the bit (tests/test_png.py). Any other file (colour, 16-bit, interlaced, Average or Paeth rows
as libpng's adaptive filtering writes them, a chunk that could change the pixels, a checksum
that does not match, not a PNG at all) is handed to OpenCV, whose answer, or error, it is.
"""

from __future__ import annotations

import os
import struct
import threading
import zlib
from pathlib import Path

import cv2
import numpy as np
from imagecodecs import DeflateError, deflate_decode, delta_decode

SIGNATURE = b"\x89PNG\r\n\x1a\n"

#: Ancillary chunks that change nothing OpenCV reads from a grey image: text and time stamps,
#: the physical pixel size. Any other chunk (gamma, colour space, transparency, EXIF
#: orientation, ...) sends the file to OpenCV.
HARMLESS_CHUNKS = frozenset({b"tEXt", b"zTXt", b"iTXt", b"tIME", b"pHYs"})

FILTER_NONE, FILTER_SUB, FILTER_UP = 0, 1, 2

#: Larger images are OpenCV's to judge (libpng's default limit of a side, OpenCV's of the
#: pixels, which an environment variable may raise).
MAX_SIDE, MAX_PIXELS = 1_000_000, 1 << 30

#: A deflate stream inflates at most about 1032-fold: an image header that claims more than
#: this of its stream is not believed (no buffer of that size is made).
MAX_INFLATE_RATIO = 1032

_SCRATCH = threading.local()  # each thread's buffers, reused from frame to frame: fresh
#   ones for the file, the joined stream and the inflated rows (each 200-300 kB) cost their
#   page faults on every frame (1.3 million faults, 3 s of system time in 3,000 frames)


def _buffer(name: str, size: int) -> np.ndarray:
    """This thread's uint8 buffer ``name``, at least ``size`` long (its first ``size``)."""
    bufs = getattr(_SCRATCH, "bufs", None)
    if bufs is None:
        bufs = _SCRATCH.bufs = {}
    buf = bufs.get(name)
    if buf is None or buf.size < size:
        buf = bufs[name] = np.empty(max(size, 1), np.uint8)
    return buf[:size]


def decode_grey(data) -> np.ndarray | None:
    """The (H, W) uint8 pixels (a new C-contiguous array) of PNG bytes (any buffer) that are
    an 8-bit greyscale, non-interlaced image whose rows are filtered with None, Sub or Up and
    whose chunks are IHDR, IDAT, IEND and :data:`HARMLESS_CHUNKS`, every chunk's CRC and the
    stream's Adler-32 checked; None for any other bytes (:func:`read_grey` then asks
    OpenCV)."""
    if data[:8] != SIGNATURE:
        return None
    view = memoryview(data)
    pos, header, idat, previous = 8, None, [], None
    while True:
        if pos + 12 > len(data):
            return None  # no IEND
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 8 + length
        if end + 4 > len(data):
            return None
        body = view[pos + 8:end]
        if zlib.crc32(body, zlib.crc32(kind)) != struct.unpack_from(">I", data, end)[0]:
            return None
        if kind == b"IHDR":
            if header is not None or pos != 8 or length != 13:
                return None
            header = struct.unpack(">IIBBBBB", body)
        elif header is None:
            return None  # IHDR comes first
        elif kind == b"IDAT":
            if idat and previous != b"IDAT":
                return None  # the IDATs must be consecutive (libpng refuses others)
            idat.append(body)
        elif kind == b"IEND":
            break
        elif kind not in HARMLESS_CHUNKS:
            return None
        previous = kind
        pos = end + 4
    width, height, depth, colour, compression, filtering, interlace = header
    if (depth, colour, compression, filtering, interlace) != (8, 0, 0, 0, 0) or not (
            0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE) or width * height > MAX_PIXELS \
            or not idat:
        return None
    size = height * (width + 1)  # a filter byte and the row
    stream_size = sum(len(c) for c in idat)
    if size > MAX_INFLATE_RATIO * stream_size:
        return None  # more than a deflate stream can hold (a header to be judged by OpenCV)
    if len(idat) == 1:
        stream = idat[0]
    else:  # the chunks' data joined, in a reused buffer
        stream = _buffer("stream", stream_size)
        at = 0
        for c in idat:
            stream[at:at + len(c)] = np.frombuffer(c, np.uint8)
            at += len(c)
    try:  # room for the image only: a stream that holds more does not fit (an error)
        raw = deflate_decode(stream, out=_buffer("rows", size))
    except DeflateError:
        return None
    if raw.size != size:
        return None
    rows = raw.reshape(height, width + 1)
    return unfilter(rows[:, 0], rows[:, 1:])  # a new array: the buffer is used again


def unfilter(filters: np.ndarray, rows: np.ndarray) -> np.ndarray | None:
    """An 8-bit grey image's rows from its filtered rows (one byte a pixel): None rows as they
    are, ``Sub: raw(x) = sub(x) + raw(x - 1)`` (a cumulative sum along the row, mod 256),
    ``Up: raw(x) = up(x) + prior(x)`` (along the column, from the row above or 0); None
    where a row is filtered otherwise (Average, Paeth: each pixel needs its decoded left
    neighbour mixed with the row above; OpenCV decodes those)."""
    if filters.size and int(filters.max()) > FILTER_UP:
        return None
    sub = filters == FILTER_SUB
    if sub.all():  # OpenCV's imwrite at its default compression: every row Sub
        return delta_decode(rows, axis=-1)
    img = np.array(rows)  # None rows as they are
    if sub.any():
        img[sub] = delta_decode(np.ascontiguousarray(rows[sub]), axis=-1)
    up = filters == FILTER_UP
    if up.any():  # each run of Up rows: a cumulative sum down the columns from the row above
        starts = np.flatnonzero(up & ~np.r_[False, up[:-1]])
        ends = np.flatnonzero(up & ~np.r_[up[1:], False]) + 1
        for a, b in zip(starts.tolist(), ends.tolist()):
            above = img[a - 1:a] if a else np.zeros((1, img.shape[1]), np.uint8)
            img[a:b] = delta_decode(np.concatenate([above, rows[a:b]]), axis=0)[1:]
    return img


#: Folders where a file was not decoded here (e.g. libpng's adaptive filters, which write
#: Average and Paeth rows: known only once the stream is inflated): OpenCV reads the rest of
#: the folder's files straight away, so such a recording costs no inflate more than OpenCV's.
_OPENCV_FOLDERS: set = set()


def read_grey(path) -> np.ndarray | None:
    """One image file as 8-bit grey, as ``cv2.imread(path, cv2.IMREAD_GRAYSCALE)`` reads it
    (None where OpenCV reads nothing): a PNG that :func:`decode_grey` takes is decoded there,
    any other file by OpenCV from the same bytes (and the folder's later files by OpenCV
    alone: :data:`_OPENCV_FOLDERS`)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            buf = _buffer("file", os.fstat(fh.fileno()).st_size)
            n = fh.readinto(buf)
            if n == buf.size and fh.read(1):  # grown since: read as it is now
                fh.seek(0)
                buf = np.frombuffer(fh.read(), np.uint8)
                n = buf.size
    except OSError:
        return None
    if not n:
        return None  # as OpenCV reads an empty file (its decoder refuses empty bytes)
    data = memoryview(buf)[:n]
    folder = path.parent
    img = None if folder in _OPENCV_FOLDERS else decode_grey(data)
    if img is None:
        _OPENCV_FOLDERS.add(folder)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    return img
