"""Point-cloud readers and writers (PLY, PCD, and NPZ) with the checks every stage relies on.

A registry maps each file extension to its reader; an unsupported extension gets an error
that lists the supported ones. Open3D is imported inside the functions, so importing this
module (and ``surfcli --help``) stays light.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from surfcli.errors import InputError
from surfcli.runs.atomic import atomic_path


@dataclass
class Cloud:
    """A point cloud with optional per-point data.

    Attributes
    ----------
    points : (n, 3) float64
        Positions in metres, in the frame the file or stage states.
    colors : (n, 3) uint8 or None
    normals : (n, 3) float64 or None
        Unit normals.
    attributes : dict of str to (n,) arrays
        Extra per-point scalars (labels, fusion counts, curvature), kept through PLY.
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    attributes: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must be (n, 3), got {self.points.shape}")
        n = len(self.points)
        if self.colors is not None:
            self.colors = np.asarray(self.colors)
            if self.colors.shape != (n, 3):
                raise ValueError(f"colors must be ({n}, 3), got {self.colors.shape}")
            if self.colors.dtype != np.uint8:
                c = self.colors.astype(np.float64)
                scale = 255.0 if c.size and c.max() <= 1.0 else 1.0
                self.colors = np.clip(np.rint(c * scale), 0, 255).astype(np.uint8)
        if self.normals is not None:
            self.normals = np.asarray(self.normals, dtype=np.float64)
            if self.normals.shape != (n, 3):
                raise ValueError(f"normals must be ({n}, 3), got {self.normals.shape}")
        for k, v in self.attributes.items():
            if len(v) != n:
                raise ValueError(f"attribute {k!r} has {len(v)} values for {n} points")

    def __len__(self) -> int:
        return len(self.points)

    def select(self, mask_or_index: np.ndarray) -> "Cloud":
        """The sub-cloud at a boolean mask or index array."""
        return Cloud(self.points[mask_or_index],
                     None if self.colors is None else self.colors[mask_or_index],
                     None if self.normals is None else self.normals[mask_or_index],
                     {k: v[mask_or_index] for k, v in self.attributes.items()})


UNITS = {"m": 1.0, "mm": 1e-3}
"""Length units a cloud file may be in (metres per unit); ``read_cloud`` converts to metres."""
EXTENT_M = (0.005, 10.0)
"""Plausible largest side of a cloud's box, metres: from a 5 mm wound to a 10 m room. A cloud
in the wrong unit is off by 1000x and lands outside (a 40 mm wound read as metres spans 40 m,
a 0.7 m leg read as millimetres 0.7 mm)."""
SPACING_M = (1e-5, 0.05)
"""Plausible median nearest-neighbour spacing, metres: 0.01 mm (a structured-light scanner
at close range samples ~0.1 mm) to 5 cm (a sparse keypoint cloud). Catches a unit error
that the extent alone lets through (a 9 mm object read as 9 m)."""
_UNIT_CHECK_MIN_POINTS = 1000
"""Below this a cloud is sparse or synthetic, not a scan: only the upper extent bound holds."""
_SPACING_SAMPLE = 20000


def median_spacing(points: np.ndarray, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour, metres.

    Over more than 20000 points it is measured in one patch of 20000 points (those nearest,
    by the largest coordinate difference, to a seeded random point: a cube of the cloud at its
    full density; were that point a stray outlier, the patch is still its 20000 nearest
    surface points). A KD-tree over a million points would cost about a second on every
    read; the patch costs ~0.15 s. The distances are cKDTree's, bit for bit, from a compiled
    grid search (:func:`surfcli.geometry.knn_grid.knn_distances`; no scipy import)."""
    from surfcli.geometry.knn_grid import knn_distances

    def spacing(sub: np.ndarray) -> float:
        if len(sub) < 2:  # no other point: cKDTree's infinite distance, or nothing
            return float("inf") if len(sub) else 0.0
        sub = np.asarray(sub, dtype=np.float64)
        if sub.shape[1] < 3:  # zero coordinates add nothing to the squared distance
            sub = np.hstack([sub, np.zeros((len(sub), 3 - sub.shape[1]))])
        nn = knn_distances(sub, sub, 2)[:, 1]
        nn = nn[nn > 0]  # duplicate points do not say how far apart the samples are
        return float(np.median(nn)) if nn.size else 0.0

    n = len(points)
    if n <= _SPACING_SAMPLE:
        return spacing(points)
    c = points[np.random.default_rng(seed).integers(n)]
    cheb = np.max(np.abs(points - c), axis=1)
    return spacing(points[np.argpartition(cheb, _SPACING_SAMPLE)[:_SPACING_SAMPLE]])


def check_units(cloud: Cloud, what: str, units: str = "m") -> None:
    """Refuse a cloud (in metres already) whose extent or spacing is implausible for the
    unit it was declared in (``EXTENT_M``, ``SPACING_M``); the message names ``--units``."""
    extent = float(np.max(np.ptp(cloud.points, axis=0)))
    other = "mm" if units == "m" else "m"
    hint = f"if the file is in {'millimetres' if units == 'm' else 'metres'}, pass --units " \
        f"{other}"
    said = f"{what}: read as {'metres' if units == 'm' else 'millimetres'} (--units {units})"
    if extent > EXTENT_M[1]:
        raise InputError(f"{said} the cloud spans {extent:.3g} m, more than "
                         f"{EXTENT_M[1]:g} m", hint=hint)
    if len(cloud) < _UNIT_CHECK_MIN_POINTS:
        return
    if extent < EXTENT_M[0]:
        raise InputError(f"{said} the cloud spans {extent * 1000:.3g} mm, less than "
                         f"{EXTENT_M[0] * 1000:g} mm", hint=hint)
    spacing = median_spacing(cloud.points)
    if spacing > SPACING_M[1] or 0 < spacing < SPACING_M[0]:
        raise InputError(f"{said} its points are {spacing * 1000:.3g} mm apart (median), "
                         f"outside {SPACING_M[0] * 1000:g}..{SPACING_M[1] * 1000:g} mm",
                         hint=hint)


def check_cloud(cloud: Cloud, what: str, min_points: int = 1, units: str = "m") -> Cloud:
    """Drop non-finite points (organized clouds mark invalid pixels with NaN), convert to
    metres from ``units`` and refuse clouds that are empty, all-NaN, or implausible for
    their unit (``check_units``)."""
    if units not in UNITS:
        raise InputError(f"unknown --units {units!r}", hint="valid: " + ", ".join(UNITS))
    finite = np.all(np.isfinite(cloud.points), axis=1)
    if not finite.all():
        cloud = cloud.select(finite)
    if len(cloud) < min_points:
        raise InputError(f"{what}: cloud has {len(cloud)} valid points, at least {min_points} "
                         "needed" + (" (every point is NaN)" if finite.size and not finite.any()
                                     else ""))
    if UNITS[units] != 1.0:
        cloud.points = cloud.points * UNITS[units]
    check_units(cloud, what, units)
    return cloud


def _read_o3d(path: Path) -> Cloud:
    from surfcli.stdio import native_stdout_to_stderr

    if path.suffix.lower() == ".ply":  # Open3D crashes on some malformed PLY files
        from surfcli.runs.ply import check_ply

        check_ply(path)
    elif path.suffix.lower() == ".pcd":  # Open3D allocates the points a header declares
        from surfcli.runs.pcd import check_pcd, read_pcd_xyzrgb

        header = check_pcd(path)
        # x y z (rgb) in binary or binary_compressed, the common case, without Open3D: the
        # same arrays, and Open3D's import (about half a second) is not paid
        fast = read_pcd_xyzrgb(path, header)
        if fast is not None:
            pts, rgb = fast
            return Cloud(pts.astype(np.float64),
                         None if rgb is None else rgb.astype(np.float64))
    import open3d as o3d

    try:
        with native_stdout_to_stderr():  # Open3D reports a bad file on fd 1
            pcd = o3d.t.io.read_point_cloud(str(path), remove_nan_points=False,
                                            remove_infinite_points=False)
    except (ValueError, RuntimeError) as exc:
        raise InputError(f"{path}: cannot read cloud ({_one_line(exc)})") from None
    if "positions" not in pcd.point:
        raise InputError(f"{path}: no points in file (empty or not a point cloud)")
    pts = pcd.point.positions.numpy().astype(np.float64).reshape(-1, 3)
    colors = normals = None
    attrs: dict[str, np.ndarray] = {}
    for key in pcd.point:
        arr = pcd.point[key].numpy()
        if key == "positions":
            continue
        if key == "colors":
            c = arr.astype(np.float64)
            colors = c if arr.dtype == np.uint8 else c * (255.0 if c.size and c.max() <= 1.0
                                                          else 1.0)
        elif key == "normals":
            normals = arr.astype(np.float64)
        else:
            attrs[key] = arr.reshape(len(pts), -1)[:, 0] if arr.ndim > 1 else arr
    return Cloud(pts, colors, normals, attrs)


def _one_line(exc: BaseException) -> str:
    """Open3D's error text without its colour codes and line breaks."""
    import re

    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))
    return " ".join(text.replace("[Open3D Error]", "").split()) or type(exc).__name__


def _read_npz(path: Path) -> Cloud:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - any failure to parse is bad input
        raise InputError(f"{path}: not a readable NPZ ({exc})") from None
    if "points" not in data:
        raise InputError(f"{path}: NPZ cloud needs a 'points' array")
    extra = {k: v for k, v in data.items() if k not in ("points", "colors", "normals")}
    return Cloud(data["points"], data.get("colors"), data.get("normals"), extra)


READERS: dict[str, Callable[[Path], Cloud]] = {".ply": _read_o3d, ".pcd": _read_o3d,
                                               ".xyz": _read_o3d, ".npz": _read_npz}


def read_cloud(path: str | Path, min_points: int = 1, units: str = "m") -> Cloud:
    """Read a cloud by extension (see ``READERS``), convert it from ``units`` (``m`` or
    ``mm``) to metres and check it (``check_cloud``)."""
    path = Path(path)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise InputError(f"{path}: unsupported cloud format '{path.suffix}'",
                         hint="supported: " + ", ".join(sorted(READERS)))
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: file is empty")
    try:
        cloud = reader(path)
    except InputError:
        raise
    except (ValueError, RuntimeError) as exc:
        raise InputError(f"{path}: cannot read cloud ({exc})") from None
    return check_cloud(cloud, str(path), min_points, units)


def write_cloud(path: str | Path, cloud: Cloud) -> Path:
    """Write a binary PLY (or NPZ by extension) atomically, with colours, normals and every
    per-point attribute."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        with atomic_path(path) as tmp:
            arrays = {"points": cloud.points, **cloud.attributes}
            if cloud.colors is not None:
                arrays["colors"] = cloud.colors
            if cloud.normals is not None:
                arrays["normals"] = cloud.normals
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays)
        return path
    if path.suffix.lower() != ".ply":
        raise InputError(f"{path}: surfcli writes clouds as .ply or .npz")
    if len(cloud) == 0:
        raise InputError(f"{path}: cannot write a cloud of 0 points")
    # Binary little-endian PLY as Open3D's writer lays it out (its header, property names and
    # types): x y z double, nx ny nz double, red green blue uchar, then each attribute in
    # the order given, int for integer and boolean attributes, float otherwise.
    cols: list[tuple[str, str, np.ndarray]] = [
        (c, "double", cloud.points[:, i]) for i, c in enumerate("xyz")]
    if cloud.normals is not None:
        cols += [(c, "double", cloud.normals[:, i]) for i, c in enumerate(("nx", "ny", "nz"))]
    if cloud.colors is not None:
        cols += [(c, "uchar", cloud.colors[:, i]) for i, c in enumerate(("red", "green",
                                                                          "blue"))]
    for k, v in cloud.attributes.items():
        arr = np.asarray(v).reshape(len(cloud), -1)[:, 0]
        cols.append((k, "int", arr) if arr.dtype.kind in "iub" else (k, "float", arr))
    np_type = {"double": "<f8", "uchar": "u1", "int": "<i4", "float": "<f4"}
    rec = np.empty(len(cloud), np.dtype([(n, np_type[t]) for n, t, _ in cols]))
    for n, t, arr in cols:
        rec[n] = arr.astype(np_type[t])
    header = ("ply\nformat binary_little_endian 1.0\ncomment Created by Open3D\n"
              f"element vertex {len(cloud)}\n"
              + "".join(f"property {t} {n}\n" for n, t, _ in cols) + "end_header\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(rec.tobytes())
    return path
