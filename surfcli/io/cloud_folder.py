"""A folder of PLY/PCD clouds, one per view, with an optional poses file (scanners that export
clouds rather than depth images: a PhoXi exports PLY).

Layout: ``*.ply`` / ``*.pcd`` files, one view each, in sorted file-name order (zero-pad the
numbers); each cloud in its sensor's frame (OpenCV's: z forward, x right, y down, as scanners
export them), in ``--units`` (read and checked by ``runs.clouds.read_cloud``). Optional:

- ``poses.txt``: one ``timestamp tx ty tz qx qy qz qw`` line per cloud in file order (TUM's
  trajectory format; ``#`` starts a comment), the sensor pose ``base_T_cam`` (translation in
  ``--units``); or ``poses.json``: a JSON list of one 4x4 ``base_T_cam`` per cloud
  (translation in ``--units``). Both present is refused (which one is meant?).
- ``intrinsic.json`` (Open3D ``PinholeCameraIntrinsic``): the camera the clouds were taken
  with. Without it a virtual pinhole camera is made: focal length such that the median
  spacing of the first cloud's points (in x/z, y/z) is one pixel, image just large enough
  for every cloud (at most 4096 pixels a side: a finer camera is scaled down).

Captures are depth images (``runs.frames``), and every stage reads them so: each cloud is
z-buffered into that camera (the nearest point per pixel; colour from the point, grey when
the cloud has none; a pixel without a point takes the nearest point's colour). A cloud that
came from a depth camera with that ``intrinsic.json`` comes back point for point (depth
within 0.05 mm, stored in 0.1 mm units); other clouds move by at most half a pixel
sideways, and points that fall on a pixel already taken by a nearer point, behind the
camera, or out of the image are dropped and counted in the summary.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np

from surfcli.errors import InputError
from surfcli.io.poses import pose_matrices
from surfcli.io.recording import (ReaderOptions, RecordedFrame, Recording, intrinsic_json,
                                  refuse_pose_source)

CLOUD_EXT = (".ply", ".pcd")
POSE_FILES = ("poses.txt", "poses.json")
DEPTH_SCALE = 1e-4  # 0.1 mm units, as surfcli's d435i frames: 6.5 m of range in uint16
MAX_SIDE = 4096
FPS = 1.0  # scanner views have no time stamps: one per second


def detect(path: Path) -> bool:
    return path.is_dir() and any(p.suffix.lower() in CLOUD_EXT for p in path.iterdir())


def read_poses(path: Path, units: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(n, 4, 4) ``base_T_cam`` in metres and, from ``poses.txt``, the (n,) time stamps."""
    scale = 1e-3 if units == "mm" else 1.0
    if path.suffix == ".json":
        try:
            doc = json.loads(path.read_text())
            T = np.asarray(doc, dtype=np.float64)
        except (OSError, ValueError, TypeError) as exc:
            raise InputError(f"{path}: not a JSON list of 4x4 matrices ({exc})") from None
        if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"{path}: must be a JSON list of 4x4 matrices, got an array of "
                             f"shape {T.shape}")
        R = T[:, :3, :3]
        if not (np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-5) and
                np.allclose(np.linalg.det(R), 1.0, atol=1e-5) and
                np.allclose(T[:, 3], [0, 0, 0, 1])):
            raise InputError(f"{path}: every pose must be a rigid transform (a rotation and "
                             "a translation, last row 0 0 0 1)")
        T = T.copy()
        T[:, :3, 3] *= scale
        return T, None
    try:
        lines = [ln.split("#", 1)[0].split() for ln in path.read_text().splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read poses ({exc})") from None
    rows = [ln for ln in lines if ln]
    bad = [i for i, r in enumerate(rows) if len(r) != 8]
    if bad:
        raise InputError(f"{path}: pose line {bad[0] + 1} has {len(rows[bad[0]])} fields; "
                         "each needs 'timestamp tx ty tz qx qy qz qw'")
    try:
        a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    except ValueError as exc:
        raise InputError(f"{path}: poses are not numbers ({exc})") from None
    if not np.all(np.isfinite(a)):
        raise InputError(f"{path}: poses must be finite numbers")
    try:
        T = pose_matrices(a[:, 1:4] * scale, a[:, 4:8])
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    return T, a[:, 0]


def _normalised(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points in front of the camera and their (x/z, y/z)."""
    front = points[points[:, 2] > 0]
    return front, front[:, :2] / front[:, 2:3]


def virtual_camera(clouds: list[np.ndarray]) -> tuple[np.ndarray, tuple[int, int], str]:
    """K and (width, height) of the virtual camera (module docstring), and a note."""
    from scipy.spatial import cKDTree

    _, uv0 = _normalised(clouds[0])
    if len(uv0) < 2:
        raise InputError("the first cloud has fewer than two points in front of the sensor "
                         "(z > 0): are the clouds in the sensor's frame?")
    dist, _ = cKDTree(uv0).query(uv0, k=2)
    spacing = float(np.median(dist[:, 1]))
    if not spacing > 0:
        raise InputError("the first cloud's points all lie on one ray from the sensor")
    uvs = [uv for uv in (_normalised(c)[1] for c in clouds) if len(uv)]
    lo = np.min([uv.min(axis=0) for uv in uvs], axis=0)
    hi = np.max([uv.max(axis=0) for uv in uvs], axis=0)
    f = 1.0 / spacing
    side = f * float(np.max(hi - lo))
    note = f"virtual camera: one pixel per median point spacing (f = {f:.1f} px)"
    if side > MAX_SIDE - 2:
        f *= (MAX_SIDE - 2) / side
        note = (f"virtual camera: f = {f:.1f} px, coarser than the point spacing so the "
                f"image stays within {MAX_SIDE} pixels a side")
    w, h = (int(np.ceil(f * (hi[i] - lo[i]))) + 1 for i in (0, 1))
    K = np.array([[f, 0.0, -f * lo[0]], [0.0, f, -f * lo[1]], [0.0, 0.0, 1.0]])
    return K, (w, h), note


def zbuffer(points: np.ndarray, colors: np.ndarray | None, K: np.ndarray,
            size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """(h, w) float32 depth and (h, w, 3) uint8 colour of ``points`` (camera frame) seen by
    ``K``: the nearest point per pixel. Also the counts of points dropped, by reason."""
    w, h = size
    z = points[:, 2]
    front = z > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(K[0, 0] * points[:, 0] / z + K[0, 2])
        v = np.rint(K[1, 1] * points[:, 1] / z + K[1, 2])
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z <= 65535 * DEPTH_SCALE)
    idx = np.flatnonzero(inside)
    pix = v[idx].astype(np.int64) * w + u[idx].astype(np.int64)
    # nearest first, then the first of each pixel wins
    order = np.lexsort((z[idx], pix))
    pix, idx = pix[order], idx[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    depth = np.zeros(h * w, np.float32)
    depth[pix[first]] = z[idx[first]]
    color = np.full((h * w, 3), 128, np.uint8)
    if colors is not None:
        from scipy.ndimage import distance_transform_edt

        color[pix[first]] = colors[idx[first]]
        empty = (depth == 0).reshape(h, w)
        if empty.any() and not empty.all():
            # A pixel without a point takes the nearest point's colour: grey there would
            # bleed into the points' colours through the frame file's JPEG blocks.
            _, (iy, ix) = distance_transform_edt(empty, return_indices=True)
            color = color.reshape(h, w, 3)[iy, ix].reshape(h * w, 3)
    dropped = {"points behind the sensor": int(np.count_nonzero(~front)),
               "points outside the image or beyond 6.5 m":
                   int(np.count_nonzero(front & ~inside)),
               "points hidden by a nearer point on their pixel": int(np.count_nonzero(~first))}
    return depth.reshape(h, w), color.reshape(h, w, 3), dropped


class CloudFolderRecording(Recording):
    def __init__(self, source: Path, opts: ReaderOptions):
        from surfcli.runs.clouds import read_cloud

        super().__init__(source=source, format="folder", sensor="cloud-folder")
        if not source.is_dir():
            raise InputError(f"{source}: --format folder needs a folder of .ply/.pcd clouds")
        self.files = sorted(p for p in source.iterdir() if p.suffix.lower() in CLOUD_EXT)
        if not self.files:
            raise InputError(f"{source}: no .ply or .pcd clouds in the folder")
        self.units = opts.units
        self.clouds = [read_cloud(p, units=opts.units) for p in self.files]
        self.inputs = list(self.files)
        self.count = len(self.files)
        present = [source / n for n in POSE_FILES if (source / n).is_file()]
        self.poses, self.times = None, None
        if len(present) > 1:
            raise InputError(f"{source}: both poses.txt and poses.json; keep one")
        if present and opts.pose_source in ("auto", "file"):
            self.poses, self.times = read_poses(present[0], opts.units)
            if len(self.poses) != len(self.files):
                raise InputError(f"{present[0]}: {len(self.poses)} poses for "
                                 f"{len(self.files)} clouds", hint="one pose per cloud, in "
                                 "the clouds' sorted file-name order")
            self.inputs.append(present[0])
            self.pose_source = "file"
        elif opts.pose_source != "none":
            refuse_pose_source(source, opts.pose_source, "a cloud folder",
                               "poses.txt or poses.json")
        intr = source / "intrinsic.json"
        if intr.is_file():
            self.K, self.size = intrinsic_json(intr)
            self.inputs.append(intr)
        else:
            self.K, self.size, note = virtual_camera([c.points for c in self.clouds])
            self.notes.append(note)
        if self.times is None:
            self.notes.append(f"time stamps: cloud index / {FPS:.0f} s (no poses.txt)")

    def _frames(self) -> Iterator[RecordedFrame]:
        for i, cloud in enumerate(self.clouds):
            depth, color, dropped = zbuffer(cloud.points, cloud.colors, self.K, self.size)
            for k, n in dropped.items():
                if n:
                    self.dropped[k] += n
            if not np.any(depth > 0):
                raise InputError(f"{self.files[i]}: no point of the cloud falls into the "
                                 "camera's image", hint="the clouds must be in the sensor's "
                                 "frame (z forward), matching intrinsic.json")
            yield RecordedFrame(depth_m=depth, depth_scale=DEPTH_SCALE, color=color,
                                K=self.K, timestamp_s=float(self.times[i]) if self.times
                                is not None else i / FPS,
                                base_T_cam=None if self.poses is None else self.poses[i])
