"""Frame storage: one NPZ per frame, readable by plain ``numpy.load``.

Layout of ``frame_<index:06d>.npz`` (schema ``surfcli/frame@1`` in its ``meta`` entry):

=================  ===========  =========================================================
key                dtype/shape  meaning
=================  ===========  =========================================================
depth              uint16 h×w   depth = value × depth_scale metres; 0 = no measurement
depth_zstd         uint8 (k,)   instead of ``depth`` (``depth_codec="zstd"``, schema
                                ``surfcli/frame@2``): the same image, little-endian uint16
                                in row order, as one Zstandard frame; its (h, w) is
                                ``meta["depth_shape"]``
depth_scale        float64 ()   metres per depth unit (sensor-specific, e.g. 1e-4 m)
color              uint8 h×w×3  colour registered to depth (``color_codec="raw"``)
color_jpeg         uint8 (k,)   the same as a JPEG file (``color_codec="jpeg"``, default)
K                  float64 3×3  depth intrinsics
base_T_cam         float64 4×4  reported camera pose in the base frame
base_T_cam_true    float64 4×4  true pose (simulation only; absent on hardware)
joints             float64 (6,) joint angles, radians (absent for a free-flying mount)
meta               str          JSON: schema, sensor, index, timestamp
=================  ===========  =========================================================

Depth is quantised to ``depth_scale`` (0.1 mm for the d435i, 20 µm for the phoxi-m: far below
each sensor's noise) and stored as uint16 so that a frame compresses well; the entries are
deflated at level 1, which keeps writing fast (see ``docs/benchmarks.md`` for size and time).

Colour is stored as a JPEG (quality 95) by default: a noisy colour image does not deflate
(about 830 KiB of a 848×480 frame's 1.1 MiB), while JPEG at quality 95 takes about 130 KiB with
a mean error near one grey level, far below the colour thresholds the stages use (RUS §III-C
uses 10). RGB-D datasets such as ScanNet store colour the same way. ``color_codec="raw"``
keeps colour lossless.

``depth_codec="zstd"`` (``surfcli import``'s default) compresses depth with Zstandard at level
1 instead of deflate: about half the CPU time to write (1.6 ms against 3.2 ms for an 848×480
millimetre image) and a third to read, for about 15% fewer bytes. Such a frame is still an NPZ
(``numpy.load`` opens it) but its depth is the ``depth_zstd`` bytes, so it carries schema
``surfcli/frame@2``: a reader that knows only ``frame@1`` refuses it by name instead of
missing ``depth``. The default, deflate, writes ``frame@1`` files, byte for byte as before
(``tests/test_runs.py`` reads one an earlier version wrote).
Zstandard comes from ``compression.zstd`` (Python 3.14+) or its backport ``backports.zstd``
(which ``rosbags`` also needs).
"""

from __future__ import annotations

import functools
import io
import json
import math
import re
import struct
import threading
import zipfile
import zlib
from pathlib import Path

import numpy as np

from surfcli.errors import InputError, SchemaError
from surfcli.runs.frame import Frame
from surfcli.runs.atomic import atomic_open
from surfcli.runs.jsonio import matrix4, schema_name

FRAME_SCHEMA = schema_name("frame", 1)
FRAME_SCHEMA_ZSTD = schema_name("frame", 2)
DEFAULT_DEPTH_SCALE = 1e-4
_REQUIRED = ("depth_scale", "K", "base_T_cam", "meta")
COLOR_CODECS = ("jpeg", "raw")
DEPTH_CODECS = ("deflate", "zstd")
JPEG_QUALITY = 95
ZSTD_LEVEL = 1


@functools.cache
def _zstd():
    # cached: a failed ``import compression`` searches sys.path again on every call
    try:
        from compression import zstd  # type: ignore[import-not-found]  # Python 3.14+
    except ImportError:
        from backports import zstd  # type: ignore[import-not-found,no-redef]
    return zstd


def frame_filename(index: int) -> str:
    return f"frame_{index:06d}.npz"


def encode_depth(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """Quantise metres to uint16 units of ``depth_scale``; depths that do not fit (negative,
    beyond 65535 units, NaN, infinite) become 0."""
    q = np.asarray(depth_m) / depth_scale  # float32 depth stays float32 (NumPy's promotion)
    np.rint(q, out=q)
    # one pass that also catches NaN (every comparison with NaN is false)
    q[~((q >= 0) & (q <= 65535))] = 0
    return q.astype(np.uint16)


def _encode_jpeg(color: np.ndarray) -> np.ndarray:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(color, dtype=np.uint8)).save(buf, "JPEG",
                                                                      quality=JPEG_QUALITY)
    return np.frombuffer(buf.getvalue(), dtype=np.uint8)


def _decode_jpeg(data: np.ndarray, what: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data.tobytes())) as im:
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"{what}: colour JPEG is corrupt ({exc})") from None


def write_frame(path: str | Path, frame: Frame, depth_scale: float = DEFAULT_DEPTH_SCALE,
                color_codec: str = "jpeg", durable: bool = True,
                depth_units: np.ndarray | None = None, depth_codec: str = "deflate") -> Path:
    """Write ``frame`` atomically as an NPZ (see the module docstring for the layout).

    ``durable=False`` skips the fsync (see ``atomic_path``): the capture writer syncs its
    frames once, before it renames the finished capture folder into place.
    ``depth_units``, ``depth_codec``: see ``frame_bytes``.
    """
    path = Path(path)
    data = frame_bytes(frame, depth_scale, color_codec, depth_units, depth_codec)
    with atomic_open(path, "wb", durable=durable) as fh:
        fh.write(data)
    return path


def frame_bytes(frame: Frame, depth_scale: float = DEFAULT_DEPTH_SCALE,
                color_codec: str = "jpeg", depth_units: np.ndarray | None = None,
                depth_codec: str = "deflate") -> bytes:
    """The bytes of ``frame``'s NPZ file (``write_frame``).

    ``depth_codec``: ``deflate`` (schema ``frame@1``) or ``zstd`` (``frame@2``; see the module
    docstring).

    ``depth_units``: the depth already quantised, (h, w) uint16 in units of ``depth_scale``
    (a recording's own 16-bit millimetres), stored as it is instead of re-quantising
    ``frame.depth_m``; it must be the image ``depth_m`` was made from.
    """
    if color_codec not in COLOR_CODECS:
        raise InputError(f"unknown colour codec {color_codec!r}",
                         hint="valid: " + ", ".join(COLOR_CODECS))
    if depth_codec not in DEPTH_CODECS:
        raise InputError(f"unknown depth codec {depth_codec!r}",
                         hint="valid: " + ", ".join(DEPTH_CODECS))
    if depth_units is None:
        depth = encode_depth(frame.depth_m, depth_scale)
    else:
        if depth_units.dtype != np.uint16 or depth_units.shape != frame.depth_m.shape:
            raise ValueError(f"depth_units must be uint16 {frame.depth_m.shape}, got "
                             f"{depth_units.dtype} {depth_units.shape}")
        depth = depth_units
    color = np.ascontiguousarray(frame.color, dtype=np.uint8)
    meta = {"schema": FRAME_SCHEMA, "sensor": frame.sensor, "index": int(frame.index),
            "timestamp": float(frame.timestamp)}
    if depth_codec == "zstd":
        packed = _zstd().compress(np.ascontiguousarray(depth, dtype="<u2").tobytes(),
                                  level=ZSTD_LEVEL)
        depth_entry = {"depth_zstd": np.frombuffer(packed, dtype=np.uint8)}
        meta.update(schema=FRAME_SCHEMA_ZSTD, depth_shape=list(depth.shape))
    else:
        depth_entry = {"depth": depth}
    arrays: dict[str, np.ndarray] = {
        **depth_entry,
        "depth_scale": np.float64(depth_scale),
        **({"color_jpeg": _encode_jpeg(color)} if color_codec == "jpeg" else {"color": color}),
        "K": np.asarray(frame.K, dtype=np.float64),
        "base_T_cam": np.asarray(frame.base_T_cam, dtype=np.float64),
        "meta": np.array(json.dumps({**meta,
                                     **({"extra": frame.extra} if frame.extra else {})})),
    }
    if frame.base_T_cam_true is not None:
        arrays["base_T_cam_true"] = np.asarray(frame.base_T_cam_true, dtype=np.float64)
    if frame.joints is not None:
        arrays["joints"] = np.asarray(frame.joints, dtype=np.float64)
    out = io.BytesIO()
    # numpy.savez_compressed deflates at level 6; level 1 is ~4x faster for ~10% more bytes.
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for key, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
            # A JPEG or Zstandard stream does not deflate: store it as it is. A zstd frame
            # stores every entry: the rest are a few hundred bytes, where setting up a
            # deflate stream costs more than the bytes it saves.
            # A fixed member date: the same frame gives the same bytes on every run.
            info = zipfile.ZipInfo(key + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o600 << 16
            zf.writestr(info, buf.getbuffer(), compresslevel=1,
                        compress_type=zipfile.ZIP_STORED
                        if depth_codec == "zstd" or key == "color_jpeg"
                        else zipfile.ZIP_DEFLATED)
    return out.getvalue()


def stored_frame(frame: Frame, depth_scale: float = DEFAULT_DEPTH_SCALE,
                 color_codec: str = "jpeg") -> Frame:
    """``frame`` as ``write_frame`` with these settings and ``read_frame`` give it back
    (depth quantised, colour through the codec), without a file."""
    data = frame_bytes(frame, depth_scale, color_codec)
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return _frame_from(Path("<in memory>"), arrays)


def read_frame(path: str | Path) -> Frame:
    """Read and check a frame NPZ.

    Raises
    ------
    InputError
        Missing, truncated or not an NPZ; missing keys; wrong shapes or dtypes; depth that is
        not in metres (a float depth image whose values look like millimetres).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such frame file")
    try:
        with zipfile.ZipFile(path) as zf:
            data = {n.removesuffix(".npy"): _npy_array(zf.read(n)) for n in zf.namelist()}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, zlib.error, MemoryError,
            KeyError, TypeError, NotImplementedError, struct.error) as exc:
        # MemoryError: a shape its NPY header claims; NotImplementedError: a zip feature
        # (version, compression) that zipfile does not read
        raise InputError(f"{path}: not a readable NPZ frame (truncated or corrupt: "
                         f"{type(exc).__name__}: {exc})", hint="re-capture it") from None
    try:
        return _frame_from(path, data)
    except InputError:  # already says what is wrong (SchemaError too)
        raise
    except (TypeError, ValueError, AttributeError, KeyError, IndexError) as exc:
        # arrays of the wrong kind where the format names a scalar, a string or a mapping
        raise InputError(f"{path}: malformed frame ({type(exc).__name__}: {exc})",
                         hint="re-capture it") from None


# numpy's own header parser is ``ast.literal_eval``; CPython 3.11 keeps the AST constructor's
# recursion counter per interpreter, not per thread, so two threads building AST objects at once
# can fail with "SystemError: AST constructor recursion depth mismatch" (python/cpython#106905).
# Frames are read in reader threads (``registration.composite.iter_frames``), so the headers
# numpy writes are parsed here without ``ast``; any other header goes to numpy under a lock.
_NPY_HEADER = re.compile(r"\{'descr': '(?P<descr>[<>|=][a-zA-Z]\d+)', "
                         r"'fortran_order': (?P<fortran>True|False), "
                         r"'shape': \((?P<shape>(?:\d+(?:, \d+)*,?)?)\), \}\s*")
_AST_LOCK = threading.Lock()


def _npy_array(raw: bytes) -> np.ndarray:
    """The array of one ``.npy`` file's bytes (``allow_pickle=False``), without building
    Python AST objects for the header numpy writes (comment above)."""
    fp = io.BytesIO(raw)
    major, _ = np.lib.format.read_magic(fp)  # ValueError: not an .npy
    (size,) = struct.unpack("<H" if major == 1 else "<I", fp.read(2 if major == 1 else 4))
    start = fp.tell()
    m = _NPY_HEADER.fullmatch(raw[start:start + size].decode("utf8" if major >= 3
                                                              else "latin1"))
    if m is None:
        with _AST_LOCK:
            return np.load(io.BytesIO(raw), allow_pickle=False)
    dtype = np.dtype(m["descr"])
    shape = tuple(int(n) for n in m["shape"].split(",") if n.strip())
    flat = np.frombuffer(raw, dtype=dtype, count=math.prod(shape), offset=start + size)
    return flat.reshape(shape, order="F" if m["fortran"] == "True" else "C").copy(order="K")


def _frame_from(path: Path, data: dict) -> Frame:
    """The checked ``Frame`` of a frame file's arrays (``read_frame``)."""
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise InputError(f"{path}: frame lacks {', '.join(missing)}")
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError:
        raise InputError(f"{path}: frame meta is not JSON") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: frame meta must be a JSON object")
    if meta.get("schema") not in (FRAME_SCHEMA, FRAME_SCHEMA_ZSTD):
        raise SchemaError(f"{path}: expected frame schema '{FRAME_SCHEMA}' or "
                          f"'{FRAME_SCHEMA_ZSTD}', found {meta.get('schema')!r}")
    if "depth" in data:
        depth = data["depth"]
    elif "depth_zstd" in data and meta["schema"] == FRAME_SCHEMA_ZSTD:
        depth = _decode_zstd_depth(data["depth_zstd"], meta.get("depth_shape"), path)
    else:
        raise InputError(f"{path}: frame lacks depth" +
                         (" (depth_zstd needs schema frame@2)" if "depth_zstd" in data else ""))
    if np.ndim(data["depth_scale"]) != 0:
        raise InputError(f"{path}: depth_scale must be one number, got an array of shape "
                         f"{np.shape(data['depth_scale'])}")
    scale = float(data["depth_scale"])
    if depth.ndim != 2:
        raise InputError(f"{path}: depth must be a (h, w) image, got shape {depth.shape}")
    if depth.dtype == np.uint16:
        if not (0 < scale <= 0.01):
            raise InputError(f"{path}: depth_scale {scale} m per unit is implausible",
                             hint="expected e.g. 1e-4 (0.1 mm) or 1e-3 (1 mm)")
        depth_m = depth.astype(np.float32) * np.float32(scale)
    elif depth.dtype in (np.float32, np.float64):
        depth_m = np.nan_to_num(depth.astype(np.float32) * np.float32(scale), nan=0.0)
    else:
        raise InputError(f"{path}: depth dtype {depth.dtype} is not uint16 or float")
    check_depth_metres(depth_m, str(path))
    if "color" in data:
        color = data["color"]
    elif "color_jpeg" in data:
        color = _decode_jpeg(data["color_jpeg"], str(path))
    else:
        raise InputError(f"{path}: frame lacks color (or color_jpeg)")
    if color.shape != depth.shape + (3,) or color.dtype != np.uint8:
        raise InputError(f"{path}: colour must be uint8 {depth.shape + (3,)}, got "
                         f"{color.dtype} {color.shape}")
    K = np.asarray(data["K"], dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{path}: K must be a 3x3 intrinsic matrix with positive focal lengths")
    true = matrix4(data["base_T_cam_true"], f"{path}: base_T_cam_true") \
        if "base_T_cam_true" in data else None
    joints = np.asarray(data["joints"], dtype=np.float64) if "joints" in data else None
    return Frame(depth_m=depth_m, color=color, K=K,
                 base_T_cam=matrix4(data["base_T_cam"], f"{path}: base_T_cam"),
                 base_T_cam_true=true, sensor=str(meta.get("sensor", "unknown")),
                 timestamp=float(meta.get("timestamp", 0.0)), index=int(meta.get("index", 0)),
                 joints=joints, extra=dict(meta.get("extra", {})))


def _decode_zstd_depth(packed: np.ndarray, shape, path: Path) -> np.ndarray:
    """The (h, w) uint16 depth of a ``depth_zstd`` entry (module docstring)."""
    if not (isinstance(shape, list) and len(shape) == 2 and
            all(isinstance(n, int) and n > 0 for n in shape)):
        raise InputError(f"{path}: depth_zstd needs meta depth_shape [h, w], got {shape!r}")
    if packed.dtype != np.uint8 or packed.ndim != 1:
        raise InputError(f"{path}: depth_zstd must be a uint8 byte string")
    zstd = _zstd()
    dec = zstd.ZstdDecompressor()
    try:
        # at most one byte more than the shape needs: a stream that claims more is refused
        # before it can fill memory
        raw = dec.decompress(packed.tobytes(), max_length=2 * shape[0] * shape[1] + 1)
    except zstd.ZstdError as exc:
        raise InputError(f"{path}: depth_zstd is corrupt ({exc})", hint="re-capture it") \
            from None
    if not dec.eof or len(raw) != 2 * shape[0] * shape[1]:
        raise InputError(f"{path}: depth_zstd holds {len(raw)} bytes, depth_shape {shape} "
                         f"needs {2 * shape[0] * shape[1]}")
    return np.frombuffer(raw, dtype="<u2").reshape(shape).astype(np.uint16)


def check_depth_metres(depth_m: np.ndarray, what: str) -> None:
    """Refuse depth that is evidently not metres (a depth camera sees at most ~20 m).

    The median is taken over every 4th pixel in x and y of an image (a millimetre image is
    three orders of magnitude off, which any subsample shows): the full median cost 3.7 ms
    of a 848x480 frame's ~13 ms read, 0.2 ms subsampled."""
    if depth_m.ndim == 2 and depth_m.size > 4096:
        depth_m = depth_m[::4, ::4]
    valid = depth_m[depth_m > 0]
    if valid.size and float(np.median(valid)) > 20.0:
        raise InputError(f"{what}: median depth {float(np.median(valid)):.0f} looks like "
                         "millimetres, surfcli expects metres",
                         hint="divide by 1000 or store uint16 with depth_scale=0.001")
