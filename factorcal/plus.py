"""PLUS toolkit recordings: sequence metafiles, device-set configs, and their import as datasets.

Three entry points:

- :func:`read_sequence` parses a PLUS sequence metafile (``.igs.mha``, ``.mha``): a MetaImage
  text header with one ``Seq_FrameNNNN_<Field> = value`` line per frame field, ended by
  ``ElementDataFile = LOCAL``, then the pixel data (one zlib stream of all frames when
  ``CompressedData = True``, raw bytes otherwise). Transforms stay in PLUS's units (mm) and
  PLUS's naming: ``<A>To<B>Transform`` maps points in A to B, i.e. it is ``T_b_a``.
- :func:`read_config` parses a PLUS device-set configuration XML: the
  ``CoordinateDefinitions`` transforms (``From="A" To="B"`` is ``T_b_a``, mm) and the N-wire
  phantom geometry (``PhantomDefinition/Geometry/Pattern Type="NWire"``, mm, phantom frame).
- :func:`import_plus` writes a ``factorcal-dataset/1`` directory from one config and one
  calibration recording: the tracked probe and reference streams, the known phantom-to-reference
  registration, the wires, the unknown probe calibration and the images (the metafile itself),
  for the segmentation to turn into observations later.

Every bad input raises :class:`factorcal.errors.InputError` naming the file, the field (a header
key such as ``DimSize`` or ``Seq_Frame0012_ProbeToTrackerTransform``, ``line 57``, ``pixel
data``, or an XML path) and what was expected.

Rotation tolerance: PLUS prints matrices with 6 significant digits, so a perfect rotation read
back is orthonormal only to about 1.5e-6 (measured on the fCal recordings), above DESIGN's 1e-6
for files that factorcal writes. The readers accept ``max |R^T R - I| <= rot_tol`` (default
:data:`ROT_TOL`, 1e-5: print noise, not a real deviation) and :func:`import_plus` writes the
nearest rotation. Some PLUS tracker buffers carry filtered rotations off by ~5e-4; read those
with a larger ``rot_tol`` (e.g. 1e-3), which is the user asking for re-orthonormalisation.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from factorcal.errors import InputError
from factorcal.files import atomic_dir
from factorcal.lie import nearest_rotation, skew  # nearest_rotation: re-exported
from factorcal.errors import Shown as _Shown

__all__ = [
    "ROT_TOL",
    "TRACKER_SIGMA",
    "NOISE_MODES",
    "registration_sigma",
    "Sequence",
    "ConfigTransform",
    "Config",
    "read_sequence",
    "read_config",
    "import_plus",
    "nearest_rotation",
]

#: max |R^T R - I| accepted for a rotation read from a PLUS file (6-digit print noise is ~1.5e-6)
ROT_TOL = 1e-5
#: max |last row - [0, 0, 0, 1]| of a rigid 4x4 matrix
LAST_ROW_TOL = 1e-6
#: PLUS records no tracker noise; the streams of an imported dataset get this one (mm, deg),
#: stated (``noise="stated"``) or as the start of its estimate (``noise="estimate"``)
TRACKER_SIGMA = {"translation": 0.1, "rotation_deg": 0.1}
#: import_plus's ``noise``: "stated" writes the guesses above as stated noise (detection then
#: adds the wire observation with sigma_px 1: pipeline.default_observation); "estimate" (the
#: default) writes them as ``estimate`` starts (detection then adds the observation with
#: ``sigma_px: {estimate: 1}``) and the Phantom -> Reference registration as a known edge with
#: its stated error
NOISE_MODES = ("stated", "estimate")
#: the streams import_plus needs, PLUS transform name -> (parent, child, CSV file)
PLUS_STREAMS = {
    "ProbeToTracker": ("tracker", "probe", "tracker_probe.csv"),
    "ReferenceToTracker": ("tracker", "reference", "tracker_reference.csv"),
}
SUMMARY_FILE = "plus_import.yaml"

_FRAME_KEY = re.compile(r"Seq_Frame(\d+)_(.+)")
_KEY = re.compile(r"\S+")
# the header's last line; the pixel data start right after its newline
_HEADER_END = re.compile(rb"(?m)^[ \t]*ElementDataFile[ \t]*=[ \t]*([^\r\n]*?)[ \t]*(?:\r?\n|\Z)")


_MISSING = _Shown("nothing (the field is missing)")


# --------------------------------------------------------------------------------------------
# shared helpers
# --------------------------------------------------------------------------------------------


#: PLUS's own Image -> Probe on its fCal test recordings (shared/data/README.md; scale inside,
#: mm/px), for comparisons
PLUS_IMAGE_TO_PROBE = {
    "1.2": [[0.00183186, 0.0729281, -0.0100928, 11.1551],
            [-0.0777188, 0.00280788, 0.00822424, 45.9713],
            [0.008793, 0.00953226, 0.0747944, -7.35909]],
    "2.0": [[-0.000519165, 0.0744587, 0.000837223, 11.2137],
            [-0.0803067, -6.68987e-05, 0.00174527, 48.4162],
            [0.00181709, -0.000804192, 0.0773718, -0.398993]],
}

def _read_bytes(path: Path, shown: str, what: str) -> bytes:
    if not path.exists():
        raise InputError(shown, "file", what, _Shown("no such file"))
    if not path.is_file():
        raise InputError(shown, "file", what, _Shown("a directory" if path.is_dir() else "not a file"))
    try:
        return path.read_bytes()
    except OSError as e:
        raise InputError(shown, "file", f"{what} (readable)", _Shown(e.strerror or str(e))) from None


def _rigid_error(M: np.ndarray, rot_tol: float) -> tuple[np.ndarray, str | None]:
    """For 4x4 matrices (K, 4, 4): a (K,) bool array of those that are not rigid, and the
    reason of the first one."""
    R = M[:, :3, :3]
    row = np.max(np.abs(M[:, 3] - [0.0, 0.0, 0.0, 1.0]), axis=1)
    off = np.max(np.abs(np.einsum("kji,kjl->kil", R, R) - np.eye(3)), axis=(1, 2))
    det = np.linalg.det(R)
    bad = ~(row <= LAST_ROW_TOL) | ~(off <= rot_tol) | ~(det > 0)
    if not bad.any():
        return bad, None
    k = int(np.argmax(bad))
    if not row[k] <= LAST_ROW_TOL:
        why = f"last row {M[k, 3].tolist()}"
    elif not off[k] <= rot_tol:
        why = f"max |R^T R - I| = {off[k]:.3g}"
    else:
        why = f"det R = {det[k]:.6g}"
    return bad, why


def _rigid_expected(rot_tol: float) -> str:
    return (f"a rigid transform: rotation part orthonormal (max |R^T R - I| <= {rot_tol:g}; a "
            f"larger rot_tol re-orthonormalises), det +1, last row 0 0 0 1")


# --------------------------------------------------------------------------------------------
# sequence metafile
# --------------------------------------------------------------------------------------------


@dataclass
class Sequence:
    """A PLUS sequence metafile, as read (lengths in mm, as PLUS writes them)."""

    path: Path
    timestamps: np.ndarray  # (N,) s, strictly ascending (Seq_FrameNNNN_Timestamp)
    image_size: tuple[int, int]  # (W, H) pixels, from DimSize
    images: np.ndarray | None  # (N, H, W) uint8, or None (not loaded, or W*H == 0)
    image_ok: np.ndarray  # (N,) bool, ImageStatus == OK (True where the field is absent)
    transforms: dict[str, np.ndarray]  # 'ProbeToTracker' -> (N, 4, 4), mm, exactly as written
    status: dict[str, np.ndarray]  # 'ProbeToTracker' -> (N,) str, e.g. 'OK', 'INVALID'
    ok: dict[str, np.ndarray]  # 'ProbeToTracker' -> (N,) bool, status == OK
    header: dict[str, str] = field(default_factory=dict)  # the global header fields
    frame_fields: dict[str, list[str | None]] = field(default_factory=dict)  # other per-frame
    # fields, raw (e.g. FrameNumber, UnfilteredTimestamp), None where a frame lacks one

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def orientation(self) -> str | None:
        """``UltrasoundImageOrientation`` (PLUS stores images in it; 'MF'/'MFA' is standard)."""
        return self.header.get("UltrasoundImageOrientation")

    def matrix_field(self, name: str, frame: int) -> str:
        """The header key of frame ``frame``'s transform ``name``."""
        return f"Seq_Frame{frame:04d}_{name}Transform"


def _parse_header(data: bytes, shown: str) -> tuple[dict, dict, dict, int, str]:
    """-> (global fields, their lines, per-frame fields {field: {frame: (value, key, line)}},
    offset of the pixel data, ElementDataFile value)."""
    if not data.strip():
        raise InputError(shown, "line 1", "a MetaImage header ('ObjectType = Image', ...)",
                         _Shown("an empty file"))
    m = _HEADER_END.search(data)
    if m is None:
        nl = data.count(b"\n")
        raise InputError(shown, "ElementDataFile",
                         "a header ending with the line 'ElementDataFile = LOCAL', then the pixel "
                         "data", _Shown(f"end of file after line {nl + 1} (the file is truncated?)"))
    head = data[: m.start()]
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as e:
        line = head[: e.start].count(b"\n") + 1
        raise InputError(shown, f"line {line}", "header text (UTF-8)",
                         _Shown(f"byte {head[e.start]:#04x}")) from None
    glob: dict[str, str] = {}
    where: dict[str, int] = {}
    frames: dict[str, dict[int, tuple[str, str, int]]] = {}
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    for ln, raw in enumerate(lines, 1):
        line = raw.rstrip("\r")
        if not line.strip():
            continue
        key, eq, val = line.partition("=")
        key, val = key.strip(), val.strip()
        if not eq or _KEY.fullmatch(key) is None or "\x00" in line:
            shown_line = line if len(line) <= 60 else line[:57] + "..."
            raise InputError(shown, f"line {ln}", "a header line 'Key = value'", shown_line)
        if key in where:
            raise InputError(shown, f"line {ln}", f"each key once (line {where[key]} has {key})",
                             _Shown(f"{key} repeated"))
        where[key] = ln
        fm = _FRAME_KEY.fullmatch(key)
        if fm is None:
            glob[key] = val
        else:
            frames.setdefault(fm.group(2), {})[int(fm.group(1))] = (val, key, ln)
    where["ElementDataFile"] = len(lines) + 1
    try:
        edf = m.group(1).decode("utf-8")
    except UnicodeDecodeError:
        edf = repr(m.group(1))
    if m.end() == len(data) and not data.endswith(b"\n") and edf.upper() != "LOCAL":
        raise InputError(shown, "ElementDataFile",
                         "a header ending with the line 'ElementDataFile = LOCAL', then the pixel "
                         "data", _Shown(f"{edf!r} at the end of the file (the file is truncated?)"))
    return glob, where, frames, m.end(), edf


def _int_list(shown: str, glob: dict, key: str, n: int, what: str) -> list[int]:
    if key not in glob:
        raise InputError(shown, key, what, _MISSING)
    parts = glob[key].split()
    try:
        vals = [int(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != n or any(v < 0 for v in vals):
        raise InputError(shown, key, what, glob[key])
    return vals


def _bool_field(shown: str, glob: dict, key: str, default: bool) -> bool:
    if key not in glob:
        return default
    v = glob[key].lower()
    if v not in ("true", "false"):
        raise InputError(shown, key, "True or False", glob[key])
    return v == "true"


def read_sequence(path: str | os.PathLike, *, load_images: bool = True,
                  rot_tol: float = ROT_TOL) -> Sequence:
    """Read and validate a PLUS sequence metafile.

    Returns the frame timestamps (s), the images ``(N, H, W)`` uint8 (decoded with one
    ``zlib`` call; ``None`` when ``load_images`` is false, in which case only the size of the
    pixel data is checked, not the stream), and for every transform name (``ProbeToTracker``,
    ...) the ``(N, 4, 4)`` matrices as written (mm; ``T_tracker_probe`` for ``ProbeToTracker``)
    with their status and an OK mask. Matrices of OK frames must be rigid (rotation within
    ``rot_tol``); those of other frames need only be 16 numbers. Raises InputError naming the
    file and the field on any bad input.
    """
    path = Path(path)
    shown = os.fspath(path)
    data = _read_bytes(path, shown, "a PLUS sequence metafile (.mha)")
    glob, where, frames, offset, edf = _parse_header(data, shown)

    # ---- global fields
    if "ObjectType" not in glob:
        raise InputError(shown, "ObjectType", "Image (a MetaImage header)", _MISSING)
    if glob["ObjectType"] != "Image":
        raise InputError(shown, "ObjectType", "Image", glob["ObjectType"])
    ndims = _int_list(shown, glob, "NDims", 1, "3 (a sequence: width, height, frames)")[0]
    if ndims != 3:
        raise InputError(shown, "NDims", "3 (a sequence: width, height, frames)", glob["NDims"])
    W, H, N = _int_list(shown, glob, "DimSize", 3, "three integers >= 0: width height frames")
    if N < 1:
        raise InputError(shown, "DimSize", "at least one frame (the third number)", glob["DimSize"])
    if edf.upper() != "LOCAL":
        raise InputError(shown, "ElementDataFile",
                         "LOCAL (pixel data inside this file; separate data files are not read)", edf)
    if not _bool_field(shown, glob, "BinaryData", True):
        raise InputError(shown, "BinaryData", "True", glob["BinaryData"])
    compressed = _bool_field(shown, glob, "CompressedData", False)
    n_pix = W * H * N
    if n_pix:
        etype = glob.get("ElementType")
        if etype is None:
            raise InputError(shown, "ElementType", "MET_UCHAR", _MISSING)
        if etype != "MET_UCHAR":
            raise InputError(shown, "ElementType", "MET_UCHAR (8-bit B-mode; the only type read)",
                             etype)
        channels = _int_list(shown, glob, "ElementNumberOfChannels", 1, "1") if \
            "ElementNumberOfChannels" in glob else [1]
        if channels[0] != 1:
            raise InputError(shown, "ElementNumberOfChannels", "1 (grey-level images)",
                             glob["ElementNumberOfChannels"])
    csize = None
    if compressed:
        csize = _int_list(shown, glob, "CompressedDataSize", 1,
                          "the size of the zlib stream in bytes (an integer >= 0)")[0]

    # ---- per-frame fields
    def key(name: str, i: int) -> str:
        got = frames.get(name, {}).get(i)
        return got[1] if got else f"Seq_Frame{i:04d}_{name}"

    for name, byframe in frames.items():
        high = max(byframe)
        if high >= N:
            raise InputError(shown, byframe[high][1],
                             f"a frame number from 0 to {N - 1} (DimSize gives {N} frames)",
                             _Shown(f"frame {high}"))

    def column(name: str, what: str) -> list[str]:
        byframe = frames.get(name, {})
        if len(byframe) != N:
            i = next(i for i in range(N) if i not in byframe)
            raise InputError(shown, key(name, i), what, _MISSING)
        return [byframe[i][0] for i in range(N)]

    ts_text = column("Timestamp", "a timestamp (seconds) for every frame")
    try:
        ts = np.array(ts_text, dtype=float)
    except ValueError:
        ts = None
    if ts is None or not np.isfinite(ts).all():
        for i, s in enumerate(ts_text):
            try:
                ok = math.isfinite(float(s))
            except ValueError:
                ok = False
            if not ok:
                raise InputError(shown, key("Timestamp", i), "a finite number (seconds)",
                                 s if s else _Shown("an empty value"))
    back = np.flatnonzero(np.diff(ts) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise InputError(shown, key("Timestamp", i),
                         f"a timestamp after the previous frame's ({ts_text[i - 1]})", ts_text[i])

    names = sorted({n[: -len("Transform")] for n in frames if n.endswith("Transform")}
                   | {n[: -len("TransformStatus")] for n in frames if n.endswith("TransformStatus")})
    transforms: dict[str, np.ndarray] = {}
    status: dict[str, np.ndarray] = {}
    okmask: dict[str, np.ndarray] = {}
    for name in names:
        tname, sname = f"{name}Transform", f"{name}TransformStatus"
        mtext = column(tname, "16 numbers (a 4x4 matrix, row-major), in every frame")
        stext = column(sname, "a status (OK, INVALID, ...) for every frame's transform")
        for i, s in enumerate(stext):
            if not s or len(s.split()) != 1:
                raise InputError(shown, key(sname, i), "one word: OK, INVALID, ...",
                                 s if s else _Shown("an empty value"))
        st = np.array(stext)
        ok = st == "OK"
        parts = [v.split() for v in mtext]
        for i, p in enumerate(parts):
            if len(p) != 16:
                raise InputError(shown, key(tname, i), "16 numbers (a 4x4 matrix, row-major)",
                                 _Shown(f"{len(p)} values"))
        try:
            M = np.array(parts, dtype=float).reshape(N, 4, 4)
        except ValueError:
            for i, p in enumerate(parts):
                for tok in p:
                    try:
                        float(tok)
                    except ValueError:
                        raise InputError(shown, key(tname, i), "16 numbers (a 4x4 matrix)",
                                         tok) from None
            raise  # pragma: no cover
        fin = np.isfinite(M).all(axis=(1, 2))
        if not fin[ok].all():
            i = int(np.flatnonzero(ok & ~fin)[0])
            raise InputError(shown, key(tname, i), "16 finite numbers (the status is OK)",
                             _Shown("nan or inf"))
        idx = np.flatnonzero(ok)
        bad, why = _rigid_error(M[idx], rot_tol)
        if why is not None:
            i = int(idx[np.argmax(bad)])
            raise InputError(shown, key(tname, i), _rigid_expected(rot_tol), _Shown(why))
        transforms[name], status[name], okmask[name] = M, st, ok

    if "ImageStatus" in frames:
        byframe = frames["ImageStatus"]
        image_ok = np.array([byframe.get(i, ("OK",))[0] == "OK" for i in range(N)])
    else:
        image_ok = np.ones(N, dtype=bool)
    known = {"Timestamp", "ImageStatus"} | {f"{n}Transform" for n in names} | \
        {f"{n}TransformStatus" for n in names}
    other = {name: [byframe.get(i, (None,))[0] for i in range(N)]
             for name, byframe in frames.items() if name not in known}

    # ---- pixel data
    avail = len(data) - offset
    images = None
    if compressed:
        if avail < csize:
            raise InputError(shown, "pixel data",
                             f"CompressedDataSize = {csize} bytes of zlib data after the header",
                             _Shown(f"{avail} bytes (the file is truncated)"))
        if load_images and n_pix:
            expected = f"a zlib stream of W*H*N = {W}*{H}*{N} = {n_pix} bytes"
            z = zlib.decompressobj()
            try:
                raw = z.decompress(memoryview(data)[offset: offset + csize], n_pix)
            except zlib.error as e:
                raise InputError(shown, "pixel data", expected,
                                 _Shown(f"a corrupt stream ({e})")) from None
            if len(raw) < n_pix:
                raise InputError(shown, "pixel data", expected,
                                 _Shown(f"a stream that ends after {len(raw)} bytes"
                                        + ("" if z.eof else " (cut short)")))
            if z.unconsumed_tail or not z.eof:
                raise InputError(shown, "pixel data", expected,
                                 _Shown("a stream holding more than that"))
            images = np.frombuffer(raw, dtype=np.uint8).reshape(N, H, W).copy()
    else:
        if avail < n_pix:
            raise InputError(shown, "pixel data",
                             f"W*H*N = {W}*{H}*{N} = {n_pix} bytes of pixels after the header",
                             _Shown(f"{avail} bytes (the file is truncated)"))
        if load_images and n_pix:
            images = np.frombuffer(data, dtype=np.uint8, count=n_pix,
                                   offset=offset).reshape(N, H, W).copy()
    return Sequence(path=path, timestamps=ts, image_size=(W, H), images=images,
                    image_ok=image_ok, transforms=transforms, status=status, ok=okmask,
                    header=glob, frame_fields=other)


# --------------------------------------------------------------------------------------------
# device-set configuration
# --------------------------------------------------------------------------------------------


@dataclass
class ConfigTransform:
    """``<Transform From=A To=B Matrix=... Error=...>``: ``matrix`` is ``T_B_A`` (mm, as written)."""

    frm: str
    to: str
    matrix: np.ndarray  # (4, 4)
    error: float | None  # PLUS's registration / calibration error, mm (None when not given)
    field: str  # where it is, e.g. 'CoordinateDefinitions/Transform[From=Phantom,To=Reference]'


@dataclass
class Config:
    """A PLUS device-set configuration, as read (mm)."""

    path: Path
    transforms: list[ConfigTransform]
    wires: np.ndarray  # (W, 2, 3) mm, phantom frame, [EndPointFront, EndPointBack], file order
    wire_names: list[str]
    patterns: list[list[int]]  # wire indices of each NWire pattern (3 each, file order)
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (3,) mm, phantom
    phantom: dict[str, str] = field(default_factory=dict)  # PhantomDefinition/Description
    approximate_spacing_mm: float | None = None  # Segmentation ApproximateSpacingMmPerPixel
    name: str | None = None  # DataCollection/DeviceSet Name

    def find(self, frm: str, to: str) -> ConfigTransform | None:
        for t in self.transforms:
            if (t.frm, t.to) == (frm, to):
                return t
        return None

    def transform(self, frm: str, to: str) -> np.ndarray:
        """``T_to_frm`` (4x4, mm): the matrix ``From=frm To=to``, or the inverse of the one the
        other way round. InputError when the config defines neither."""
        t = self.find(frm, to)
        if t is not None:
            return t.matrix.copy()
        t = self.find(to, frm)
        if t is not None:
            return np.linalg.inv(t.matrix)
        defined = ", ".join(f"{c.frm}->{c.to}" for c in self.transforms) or "nothing"
        raise InputError(os.fspath(self.path), "CoordinateDefinitions",
                         f'a <Transform From="{frm}" To="{to}" Matrix="..."/>',
                         _Shown(f"none (defined: {defined})"))

    def rigid_transform(self, frm: str, to: str, rot_tol: float = ROT_TOL) -> np.ndarray:
        """:meth:`transform`, checked to be rigid (InputError otherwise), rotation made exact."""
        self.transform(frm, to)  # InputError when neither direction is defined
        t = self.find(frm, to) or self.find(to, frm)
        _, why = _rigid_error(t.matrix[None], rot_tol)
        if why is not None:
            raise InputError(os.fspath(self.path), f"{t.field}.Matrix", _rigid_expected(rot_tol),
                             _Shown(why))
        R = nearest_rotation(t.matrix[:3, :3])
        M = np.eye(4)
        if t.frm == frm:
            M[:3, :3], M[:3, 3] = R, t.matrix[:3, 3]
        else:  # defined the other way round: the exact inverse of the projected pose
            M[:3, :3], M[:3, 3] = R.T, -R.T @ t.matrix[:3, 3]
        return M


def _numbers(shown: str, field_: str, text: str | None, n: int, what: str) -> np.ndarray:
    if text is None:
        raise InputError(shown, field_, what, _MISSING)
    parts = text.split()
    try:
        vals = np.array([float(p) for p in parts])
    except ValueError:
        raise InputError(shown, field_, what, " ".join(parts)) from None
    if len(vals) != n or not np.isfinite(vals).all():
        raise InputError(shown, field_, what, " ".join(parts))
    return vals


def read_config(path: str | os.PathLike) -> Config:
    """Read and validate a PLUS device-set configuration XML.

    Returns the ``CoordinateDefinitions`` transforms (any 4x4 with last row 0 0 0 1: PLUS also
    keeps scalings there; :meth:`Config.rigid_transform` checks rigidity where it matters) and
    the N-wire phantom (wires in file order, 3 per ``Pattern Type="NWire"``), its landmarks and
    the segmentation's approximate spacing. Raises InputError naming the file and the field.
    """
    path = Path(path)
    shown = os.fspath(path)
    data = _read_bytes(path, shown, "a PLUS configuration file (XML)")
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        line, col = getattr(e, "position", (0, 0))
        msg = str(e).split(":")[0]
        raise InputError(shown, f"line {line}, column {col + 1}", "well-formed XML",
                         _Shown(msg)) from None
    if root.tag != "PlusConfiguration":
        raise InputError(shown, "root element", "<PlusConfiguration>", _Shown(f"<{root.tag}>"))

    transforms: list[ConfigTransform] = []
    defs = root.find("CoordinateDefinitions")
    for k, el in enumerate(defs.findall("Transform") if defs is not None else []):
        frm, to = el.get("From"), el.get("To")
        fld = f"CoordinateDefinitions/Transform[{k + 1}]"
        for attr, v in (("From", frm), ("To", to)):
            if not v or not v.strip():
                raise InputError(shown, f"{fld}.{attr}", "a coordinate frame name",
                                 _MISSING if v is None else v)
        fld = f"CoordinateDefinitions/Transform[From={frm},To={to}]"
        if any((t.frm, t.to) in ((frm, to), (to, frm)) for t in transforms):
            raise InputError(shown, fld, f"one transform between {frm} and {to}",
                             _Shown("a second one"))
        M = _numbers(shown, f"{fld}.Matrix", el.get("Matrix"), 16,
                     "16 numbers (a 4x4 matrix, row-major)").reshape(4, 4)
        if np.max(np.abs(M[3] - [0, 0, 0, 1])) > LAST_ROW_TOL:
            raise InputError(shown, f"{fld}.Matrix", "a last row 0 0 0 1", _Shown(str(M[3].tolist())))
        if abs(np.linalg.det(M[:3, :3])) < 1e-12:
            raise InputError(shown, f"{fld}.Matrix", "an invertible matrix", _Shown("singular"))
        err = None
        if el.get("Error") is not None:
            err = float(_numbers(shown, f"{fld}.Error", el.get("Error"), 1,
                                 "a number (mm)")[0])
        transforms.append(ConfigTransform(frm, to, M, err, fld))

    wires: list[np.ndarray] = []
    names: list[str] = []
    patterns: list[list[int]] = []
    landmarks: dict[str, np.ndarray] = {}
    phantom: dict[str, str] = {}
    pdef = root.find("PhantomDefinition")
    if pdef is not None:
        desc = pdef.find("Description")
        if desc is not None:
            phantom = dict(desc.attrib)
        geom = pdef.find("Geometry")
        for k, pat in enumerate(geom.findall("Pattern") if geom is not None else []):
            pf = f"PhantomDefinition/Geometry/Pattern[{k + 1}]"
            if pat.get("Type") != "NWire":
                raise InputError(shown, f"{pf}.Type", 'NWire (the only pattern read)',
                                 _MISSING if pat.get("Type") is None else pat.get("Type"))
            ws = pat.findall("Wire")
            if len(ws) != 3:
                raise InputError(shown, pf, "3 <Wire> elements (an N)", _Shown(f"{len(ws)}"))
            ids = []
            for j, w in enumerate(ws):
                wf = f"{pf}/Wire[{j + 1}]"
                a = _numbers(shown, f"{wf}.EndPointFront", w.get("EndPointFront"), 3,
                             "3 numbers x y z (mm)")
                b = _numbers(shown, f"{wf}.EndPointBack", w.get("EndPointBack"), 3,
                             "3 numbers x y z (mm)")
                if np.linalg.norm(a - b) < 1e-9:
                    raise InputError(shown, wf, "two distinct end points",
                                     _Shown("the same point twice"))
                ids.append(len(wires))
                wires.append(np.stack([a, b]))
                names.append(w.get("Name") or f"wire {len(wires)}")
            patterns.append(ids)
        lms = geom.find("Landmarks") if geom is not None else None
        for j, lm in enumerate(lms.findall("Landmark") if lms is not None else []):
            nm = lm.get("Name") or f"#{j + 1}"
            landmarks[nm] = _numbers(shown, f"PhantomDefinition/Geometry/Landmarks/Landmark[{j + 1}]"
                                     ".Position", lm.get("Position"), 3, "3 numbers x y z (mm)")
    spacing = None
    seg = root.find("Segmentation")
    if seg is not None and seg.get("ApproximateSpacingMmPerPixel") is not None:
        spacing = float(_numbers(shown, "Segmentation.ApproximateSpacingMmPerPixel",
                                 seg.get("ApproximateSpacingMmPerPixel"), 1, "a number > 0 (mm/px)")[0])
    ds = root.find("DataCollection/DeviceSet")
    return Config(path=path, transforms=transforms,
                  wires=np.array(wires).reshape(-1, 2, 3), wire_names=names, patterns=patterns,
                  landmarks=landmarks, phantom=phantom, approximate_spacing_mm=spacing,
                  name=ds.get("Name") if ds is not None else None)


# --------------------------------------------------------------------------------------------
# import
# --------------------------------------------------------------------------------------------


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (w, x, y, z) with w >= 0."""
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # x, y, z, w
    q = q[:, [3, 0, 1, 2]]
    q[q[:, 0] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def _num(x: float) -> str:
    return repr(float(x))


def registration_sigma(error_mm: float, landmarks_mm: np.ndarray) -> dict:
    """The 1-sigma error of PLUS's landmark registration Phantom -> Reference, from the error
    the config states (``<Transform From="Phantom" To="Reference" Error="...">``) and the
    landmark geometry (``PhantomDefinition/Geometry/Landmarks``, phantom frame, mm).

    PLUS's ``Error`` is the mean distance between the N recorded landmarks and the registered
    defined ones (vtkPlusPhantomLandmarkRegistrationAlgo::ComputeError). With isotropic
    landmark noise of sigma per axis, a residual has per-axis variance sigma^2 (1 - 2/N) (3N
    coordinates, 6 parameters fitted) and a mean length 2 sqrt(2/pi) times its per-axis std:

        sigma = Error / (2 sqrt(2/pi) sqrt(1 - 2/N))

    The fitted pose's covariance, delta in ``T = T_fit * Exp(delta)`` (phantom axes, rotation
    first), is the least-squares one, ``C = sigma^2 (sum_i J_i^T J_i)^-1`` with
    ``J_i = [-[p_i]x, I]`` at landmark p_i. A known edge carries one isotropic sigma per part;
    returned: ``rotation_deg`` = sqrt of the largest eigenvalue of C's rotation block (the
    worst axis: on the fCal phantoms the one along the landmarks' long side), and
    ``translation`` = the stated Error itself. That is 2.5-4x the propagated translation (the
    largest eigenvalue of C's translation block, also returned as ``propagated_translation``),
    on purpose: every landmark is touched with the same tracked stylus, whose own calibration
    error (0.58 mm in the fCal 1.2 config) is common to all touches and does not average down
    with N. Also returned: ``sigma_landmark`` and ``covariance`` (C, rad and mm). With fewer
    than 3 landmarks the rotation is Error over the landmarks' RMS radius (or None)."""
    P = np.asarray(landmarks_mm, float).reshape(-1, 3)
    n = len(P)
    out = {"translation": float(error_mm), "rotation_deg": None, "landmarks": n,
           "sigma_landmark": None, "propagated_translation": None, "covariance": None}
    if n >= 3:
        sigma = error_mm / (2.0 * math.sqrt(2.0 / math.pi) * math.sqrt(1.0 - 2.0 / n))
        J = np.concatenate([-skew(P), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)
        A = np.einsum("nij,nik->jk", J, J)  # sum_i J_i^T J_i
        if np.linalg.cond(A) < 1e12:  # not collinear
            C = sigma ** 2 * np.linalg.inv(A)
            out.update(sigma_landmark=float(sigma), covariance=C.tolist(),
                       rotation_deg=float(np.degrees(np.sqrt(np.linalg.eigvalsh(C[:3, :3])[-1]))),
                       propagated_translation=float(np.sqrt(np.linalg.eigvalsh(C[3:, 3:])[-1])))
            return out
    if n:
        r = float(np.sqrt(np.mean(np.sum((P - P.mean(0)) ** 2, axis=1))))
        if r > 0:
            out["rotation_deg"] = float(np.degrees(error_mm / r))
    return out


def import_plus(config: str | os.PathLike | Config, sequence: str | os.PathLike | Sequence,
                out_dir: str | os.PathLike, *, copy_sequence: bool = True,
                overwrite: bool = False, rot_tol: float = ROT_TOL,
                noise: str = "estimate", time_offset: str | None = "unknown") -> Path:
    """Write a ``factorcal-dataset/1`` directory (mm) from a PLUS config and an N-wire
    calibration recording; returns its path.

    The dataset holds: ``tracker -> probe`` (``ProbeToTracker``) and ``tracker -> reference``
    (``ReferenceToTracker``) streams with sigma :data:`TRACKER_SIGMA` (PLUS gives none), with
    every frame dropped whose probe, reference or image status is not OK; the known
    ``reference -> phantom`` edge (the config's Phantom To Reference); the unknown
    ``probe -> image``; the sensor ``us`` (ultrasound in frame ``image``, spacing unknown); the
    target ``wires`` (the config's wires, in its order, in frame ``phantom``); ``images:`` the
    metafile (copied into the dataset, or referenced by a relative path when ``copy_sequence``
    is false); no observations (segmentation makes them). The counts of kept and dropped
    frames are written in the description and, with the dropped frames' timestamps and the
    wire names, in ``plus_import.yaml``.

    ``noise`` (:data:`NOISE_MODES`): PLUS records no noise. ``"stated"`` writes the guesses as
    stated sigmas; ``"estimate"`` (the default) writes them as the starts of noise to
    estimate (``sigma: {translation: {estimate: 0.1}, rotation_deg: {estimate: 0.1}}``), so
    that segmentation adds the wire observation with ``sigma_px: {estimate: 1.0}``
    (``pipeline.default_observation``), and gives the known registration its stated error
    (``sigma:`` from :func:`registration_sigma`).

    ``time_offset``: PLUS timestamps video and tracker separately, and a recording made for a
    spatial calibration comes without a temporal one; ``"unknown"`` (the default) declares the
    frames' offset against the tracker unknown (estimated, and tested against the fit without
    it: result.yaml ``time_offsets.evidence``), None leaves it undeclared (frames matched to the
    tracker samples of their own timestamp).

    The write is all-or-nothing: a temporary folder beside ``out_dir``, then one rename. An
    existing non-empty ``out_dir`` is refused unless ``overwrite``.
    """
    if noise not in NOISE_MODES:
        raise InputError("import_plus", "noise", " or ".join(NOISE_MODES), noise)
    if time_offset not in ("unknown", None):
        raise InputError("import_plus", "time_offset", "unknown or None", time_offset)
    estimate = noise == "estimate"
    from .pipeline import PLUS_DEFAULT_OBSERVATION  # the px value detection starts from

    cfg = config if isinstance(config, Config) else read_config(config)
    seq = sequence if isinstance(sequence, Sequence) else read_sequence(sequence, rot_tol=rot_tol)
    seq_shown = os.fspath(seq.path)
    cfg_shown = os.fspath(cfg.path)
    out = Path(out_dir)

    # ---- what goes in
    N = len(seq)
    for name in PLUS_STREAMS:
        if name not in seq.transforms:
            raise InputError(seq_shown, seq.matrix_field(name, 0),
                             f"a {name} transform in every frame (needed for the tracker -> "
                             f"{PLUS_STREAMS[name][1]} stream)",
                             _Shown(f"none (the file has {', '.join(seq.transforms) or 'no transforms'})"))
    W, H = seq.image_size
    if W * H == 0:
        raise InputError(seq_shown, "DimSize", "images (width and height > 0) to calibrate with",
                         _Shown(f"{W} x {H}"))
    T_ref_ph = cfg.rigid_transform("Phantom", "Reference", rot_tol)
    reg = cfg.find("Phantom", "Reference") or cfg.find("Reference", "Phantom")
    if not cfg.patterns:
        raise InputError(cfg_shown, "PhantomDefinition/Geometry",
                         'at least one <Pattern Type="NWire"> with 3 wires', _Shown("none"))

    reasons = {name: ~seq.ok[name] for name in PLUS_STREAMS}
    reasons["image"] = ~seq.image_ok
    drop = np.zeros(N, dtype=bool)
    for m in reasons.values():
        drop |= m
    keep = np.flatnonzero(~drop)
    if keep.size == 0:
        raise InputError(seq_shown, "Seq_Frame0000_ProbeToTrackerTransformStatus",
                         "at least one frame whose probe, reference and image status are OK",
                         _Shown(f"none of the {N} frames"))
    summary = {
        "frames": N,
        "kept": int(keep.size),
        "dropped": int(drop.sum()),
        "dropped_by": {("ImageStatus" if k == "image" else f"{k}TransformStatus"): int(m.sum())
                       for k, m in reasons.items()},
        "dropped_timestamps": [float(t) for t in seq.timestamps[drop]],
    }

    # ---- files
    csvs: dict[str, str] = {}
    transforms = []
    for name, (parent, child, file) in PLUS_STREAMS.items():
        M = seq.transforms[name][keep]
        R = nearest_rotation(M[:, :3, :3])
        q = _quat_wxyz(R)
        rows = ["t,x,y,z,qw,qx,qy,qz"]
        rows += [",".join([_num(t), *map(_num, p), *map(_num, qq)])
                 for t, p, qq in zip(seq.timestamps[keep], M[:, :3, 3], q)]
        csvs[file] = "\n".join(rows) + "\n"
        sigma = ({k: {"estimate": v} for k, v in TRACKER_SIGMA.items()} if estimate
                 else dict(TRACKER_SIGMA))
        transforms.append({"parent": parent, "child": child, "stream": file, "sigma": sigma})
    registration = {"parent": "reference", "child": "phantom", "value": {
        "translation": [float(x) for x in T_ref_ph[:3, 3]],
        "quaternion_wxyz": [float(x) for x in _quat_wxyz(T_ref_ph[:3, :3])]}}
    reg_sigma = None
    if reg is not None and reg.error is not None and reg.error > 0:
        reg_sigma = registration_sigma(reg.error, np.array(list(cfg.landmarks.values())))
        if estimate and reg_sigma["rotation_deg"] is not None:
            registration["sigma"] = {"translation": reg_sigma["translation"],
                                     "rotation_deg": reg_sigma["rotation_deg"]}
    transforms.append(registration)
    transforms.append({"parent": "probe", "child": "image", "unknown": True})
    # no observation: segmentation adds it (pipeline.default_observation: its noise estimated
    # too where the streams' is), so that the import loads before it is segmented
    observations = []

    seq_path = Path(seq.path)
    if copy_sequence:
        images_rel = seq_path.name
    else:
        images_rel = os.path.relpath(seq_path.resolve(), out.resolve())
        images_rel = Path(images_rel).as_posix()

    dropped_text = (f"{summary['dropped']} dropped (status not OK: "
                    + ", ".join(f"{k} {v}" for k, v in summary["dropped_by"].items()) + ")")
    description = (
        f"Imported from PLUS by factorcal.plus.import_plus: sequence {seq_path.name} "
        f"({N} frames, {W}x{H} px, orientation {seq.orientation or 'not given'}) and config "
        f"{Path(cfg.path).name}"
        + (f" ({cfg.phantom.get('Name', 'phantom')} {cfg.phantom.get('Version', '')}".rstrip()
           + f", {len(cfg.patterns)} N patterns)" if cfg.phantom else "") + ". "
        f"Frames: {summary['kept']} of {N} kept, {dropped_text}. "
        + (f"Noise: PLUS records none; both tracker streams estimate theirs, starting from "
           f"{TRACKER_SIGMA['translation']} mm / {TRACKER_SIGMA['rotation_deg']} deg, and so does "
           f"the wire detection, from {PLUS_DEFAULT_OBSERVATION['sigma_px']:g} px. "
           if estimate else
           f"Tracker noise: PLUS records none; both streams are given sigma "
           f"{TRACKER_SIGMA['translation']} mm / {TRACKER_SIGMA['rotation_deg']} deg (assumed, "
           f"typical of an optical tracker). ")
        + "reference -> phantom is PLUS's Phantom To Reference registration"
        + (f" (its error {reg.error:g} mm)" if reg is not None and reg.error is not None else "")
        + (", taken as known" if "sigma" not in registration else
           f", taken as known with a stated error of {registration['sigma']['translation']:g} mm "
           f"/ {registration['sigma']['rotation_deg']:.3g} deg (the rotation from the "
           f"{reg_sigma['landmarks']} landmarks' geometry)")
        + ". "
        "probe -> image (PLUS's Image To Probe without the scale) and the pixel spacing are "
        "unknown. The images are the metafile (images:); observations come from segmenting it."
    )
    doc = {
        "format": "factorcal-dataset/1",
        "name": re.sub(r"(\.igs)?\.mha$", "", seq_path.name, flags=re.IGNORECASE),
        "description": description,
        "length_unit": "mm",
        "images": images_rel,
        "transforms": transforms,
        "sensors": {"us": {"kind": "ultrasound", "frame": "image", "pixel_spacing": "unknown",
                           **({} if time_offset is None else {"time_offset": time_offset}),
                           "image_size": [int(W), int(H)]}},
        "targets": {"wires": {"kind": "wires", "frame": "phantom",
                              "wires": [[[float(x) for x in e] for e in w] for w in cfg.wires]}},
        "observations": observations,
    }
    record = {
        "format": "factorcal-plus-import/1",
        "sequence": os.fspath(seq_path),
        "config": os.fspath(cfg.path),
        **summary,
        "tracker_sigma": {**TRACKER_SIGMA, "note": "assumed: PLUS records no tracker noise"
                          + ("; written as the start of its estimate" if estimate else "")},
        "phantom_to_reference_error_mm": None if reg is None else reg.error,
        **({"noise": noise, "phantom_to_reference_sigma": reg_sigma} if estimate else {}),
        "approximate_spacing_mm": cfg.approximate_spacing_mm,
        "wire_names": list(cfg.wire_names),
        "patterns": [list(p) for p in cfg.patterns],
    }

    # ---- all-or-nothing write
    if out.exists() and not out.is_dir():
        raise InputError(os.fspath(out), "OUT_DIR", "a directory to create", _Shown("a file"))
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise InputError(os.fspath(out), "OUT_DIR",
                         "a directory that does not exist yet or is empty (or overwrite)",
                         _Shown("a non-empty directory"))
    with atomic_dir(out) as tmp:
        for file, text in csvs.items():
            (tmp / file).write_text(text)
        if copy_sequence:
            shutil.copyfile(seq_path, tmp / images_rel)
        (tmp / SUMMARY_FILE).write_text(yaml.safe_dump(record, sort_keys=False))
        (tmp / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False, width=100,
                                                             default_flow_style=None))
    return out
