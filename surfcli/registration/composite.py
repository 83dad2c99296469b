"""Composite reconstruction of a capture: every frame into the base frame, fused by voxels.

RUS §III-E: frame-wise clouds are "transformed from the sensor frame to the robot base frame
using parameters from the sensor calibration", "stitched together as the sensor moves", and
the composite is "clustered again to obtain the cluster corresponding to the legs". Here:

1. each frame is back-projected on a pixel grid (every ``pixel_stride``-th pixel in x and y)
   and moved to the base frame with its reported pose ``base_T_cam`` (= the robot's reported
   flange pose times the hand-eye calibration ``tool_T_cam``, as the rig stores it);
2. the samples are fused into voxels of ``voxel_size_m`` (2 mm by default: the paper gives no
   size; 2 mm is Filko's fine voxel, §5.2, about three d435i pixels at 0.3 m). A voxel keeps
   the mean position and colour of its samples and their number (``count``), so sampling
   density survives the fusion and later stages (score, Eq. 2-5) can weigh by it;
3. the composite is re-clustered to keep the subject, by the function the caller gives
   (``subject_mask``: the commands pass localize with the run's settings,
   ``stages/subject.py``), unless ``cluster`` is off.

Speed: a stitch must keep up with the camera (>= 30 frames/s for 848x480 d435i frames, see
``docs/benchmarks.md``), so the per-frame work is a few vectorised array operations: rays of
the strided pixel grid are computed once per intrinsic matrix, and the fusion finds each
sample's voxel in a dense slot grid and sums by ``np.bincount``, without sorting (see
``VoxelFusion``; a sort of packed int64 keys remains the fallback for scenes too wide for the
grid). Frames are read in a small thread pool ahead of the fusion.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from surfcli.errors import InputError, NoAnswerError
from surfcli.runs.clouds import Cloud
from surfcli.runs.frame import frame_pose

FUSIONS = ("voxel", "tsdf")
POSE_SOURCES = ("reported", "true")

_BITS = 21  # bits per axis of a packed voxel key: +-2^20 voxels (+-2 km at 2 mm)
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
_RG_MAX_SAMPLES = (1 << 26) // 255  # samples per voxel per batch for an exact packed R+G sum


@dataclass
class CompositeConfig:
    """Configuration of the composite reconstruction (``register --method stitch``)."""

    voxel_size_m: float = 0.002
    """Edge of the fusion voxels, metres. RUS §III-E states none; 2 mm is Filko's fine voxel
    (§5.2) and about three d435i pixels at 0.3 m."""
    pixel_stride: int = 3
    """Back-project every n-th pixel in x and y. A d435i pixel at 0.3 m is 0.67 mm, so at 3
    each frame puts about one sample in each 2 mm voxel, and a sweep at 1 cm steps sees each
    voxel in ~30 frames; stride 2 costs ~1.5x the time (docs/registration.md)."""
    min_depth_m: float = 0.05
    """Depths below this (metres) are dropped (sensor minimum range)."""
    max_depth_m: float = 2.0
    """Depths beyond this (metres) are dropped: far background is not part of the subject."""
    fusion: str = "voxel"
    """``voxel`` (mean per voxel with sample counts) or ``tsdf`` (Open3D VoxelBlockGrid)."""
    tsdf_trunc_voxels: float = 4.0
    """TSDF truncation distance in voxels (Open3D's examples use 3-5)."""
    tsdf_min_weight: float = 3.0
    """TSDF: keep surface voxels observed at least this often (Open3D's default, 3)."""
    pose: str = "reported"
    """Which pose moves each frame to the base frame: ``reported`` (what the robot says) or
    ``true`` (simulation ground truth, for evaluation)."""
    frame_step: int = 1
    """Use every n-th frame of the capture."""
    cluster: bool = True
    """Re-cluster the composite to keep the subject (RUS §III-E; ``compose_capture``'s
    ``subject_mask``)."""
    read_workers: int = 2
    """Threads that read frames ahead of the fusion."""

    def check(self) -> "CompositeConfig":
        if not (np.isfinite(self.voxel_size_m) and 1e-4 <= self.voxel_size_m <= 0.1):
            raise InputError(f"voxel size {self.voxel_size_m} m is outside 0.0001..0.1 m")
        if self.pixel_stride < 1 or self.frame_step < 1:
            raise InputError("pixel stride and frame step must be >= 1")
        if not (0 <= self.min_depth_m < self.max_depth_m):
            raise InputError("need 0 <= min depth < max depth")
        if self.fusion not in FUSIONS:
            raise InputError(f"unknown fusion {self.fusion!r}", hint="valid: " + ", ".join(FUSIONS))
        if self.pose not in POSE_SOURCES:
            raise InputError(f"unknown pose source {self.pose!r}",
                             hint="valid: " + ", ".join(POSE_SOURCES))
        return self


@dataclass
class CompositeResult:
    """A composite cloud in the base frame.

    Attributes
    ----------
    cloud : Cloud
        Base frame, metres. Voxel fusion adds the attribute ``count`` ((n,) int32: samples
        fused into each point).
    subject : Cloud or None
        The composite's points in the subject cluster from ``localize`` (base frame, with
        ``count``; None when clustering was skipped or failed).
    subject_mask : (n,) bool or None
        Which points of ``cloud`` are the subject (from the ``subject_mask`` function).
    frames : int
        Frames fused.
    samples : int
        Back-projected samples fused.
    """

    cloud: Cloud
    subject: Cloud | None
    subject_mask: np.ndarray | None
    frames: int
    samples: int
    voxel_size_m: float
    fusion: str
    seconds: float
    warnings: list[str] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return {"method": "stitch", "fusion": self.fusion, "frames": self.frames,
                "samples": self.samples, "points": len(self.cloud),
                "subject_points": None if self.subject is None else len(self.subject),
                "voxel_size_m": self.voxel_size_m, "seconds": round(self.seconds, 3),
                "frames_per_second": round(self.frames / self.seconds, 1) if self.seconds else None,
                "warnings": self.warnings}


# -- voxel fusion -------------------------------------------------------------------------

class VoxelFusion:
    """Running fusion of samples into voxels: mean position, mean colour, sample count.

    ``add`` buffers samples; when the buffer holds ``buffer_points`` (or as many samples as
    there are voxels so far, if more) they are fused without sorting: each voxel owns a slot
    in a dense index grid over the bounding box of the data seen so far (int32, grown by
    half its size whenever a batch falls outside it), a batch finds its slots by one gather,
    new voxels get slots by a scatter and a read-back (whichever duplicate write wins, every
    sample reads the same slot back), and ``np.bincount`` sums positions, colours and counts
    per slot. Sorting 1M int64 keys costs ~130 ms here; this costs ~30 ms. When the grid
    would exceed ``max_grid_cells`` (a scene metres wide at fine voxels), the fusion falls
    back to the sort-based reduction (a stable sort of packed int64 keys and
    ``np.add.reduceat``, merged with the voxels so far) with the same result. Voxels come out
    in the order they were first seen.

    Parameters
    ----------
    voxel_size_m : float
        Voxel edge, metres.
    buffer_points : int
        Samples buffered before a reduction.
    max_grid_cells : int
        Largest dense index grid (4 bytes per cell; default 2^25 cells, 128 MB).
    eager : bool
        Fuse each batch's samples when it is added, so that a sweep processed as its frames
        arrive has only a pass over the voxels left after the last one
        (``rus.optimize.SweepStream``): a compiled loop (``registration.fusion_jit``) finds
        each sample's voxel in a working index grid grown to cover the frames and adds it to
        that voxel's running sums, in sample order. At the reduction (the same points as
        without ``eager``: the buffer's size decides) the batch's new voxels take slots in the
        order the buffered reduction gives them (of their last sample in the batch, which
        wins its scatter), and their sums are added to the slots'. The result is the same,
        bit for bit: position sums add the same samples in the same order from 0, colour
        sums and counts are exact integers, the grid is fitted to the same bounds (only its
        cells are filled lazily). When the working grid would exceed ``max_grid_cells``, or
        the fusion has fallen back to sorting, the batch is reduced from its buffered samples
        as without ``eager``.
    """

    def __init__(self, voxel_size_m: float, buffer_points: int = 1_000_000,
                 max_grid_cells: int = 1 << 25, eager: bool = False):
        self.voxel_size_m = float(voxel_size_m)
        self.eager = bool(eager)
        self.buffer_points = int(buffer_points)
        self.max_grid_cells = int(max_grid_cells)
        self.samples = 0
        self._buf: list[tuple[np.ndarray, np.ndarray | None]] = []
        self._nbuf = 0
        self._has_color: bool | None = None
        self._m = 0                                   # voxels so far
        self._ijk = np.zeros((0, 3), np.int64)        # (cap, 3) voxel coordinates per slot
        self._sum = np.zeros((3, 0), np.float64)          # per axis, contiguous rows
        self._csum = np.zeros((3, 0), np.float64)
        self._count = np.zeros(0, np.int64)
        self._grid: np.ndarray | None = None          # dense slot index, -1 empty
        self._lo = np.zeros(3, np.int64)
        self._dims = np.zeros(3, np.int64)
        self._fitted = False                          # _lo, _dims set (the grid may be lazy)
        self._sorted = False                          # fell back to the sort-based path
        self._keys = np.zeros(0, np.int64)            # sort path: packed keys, ascending
        # eager: the current batch's voxels (running sums), in a working grid of their own
        self._acc = self.eager                        # accumulating (else: buffered samples)
        self._blo = self._bhi = None                  # the batch's voxel bounds
        self._wgrid: np.ndarray | None = None         # working grid: cell -> batch voxel
        self._wlo = np.zeros(3, np.int64)
        self._wdims = np.zeros(3, np.int64)
        self._wn = 0                                  # batch voxels
        self._wijk = np.zeros((0, 3), np.int64)
        self._wsum = np.zeros((0, 3), np.float64)
        self._wcsum = np.zeros((0, 3), np.float64)
        self._wcount = np.zeros(0, np.int64)
        self._wlast = np.zeros(0, np.int64)           # batch position of the last sample

    def add(self, points: np.ndarray, colors: np.ndarray | None = None) -> None:
        """Add (n, 3) points (metres) and optional (n, 3) uint8 colours."""
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (n, 3), got {points.shape}")
        if len(points) == 0:
            return
        if self._has_color is None:
            self._has_color = colors is not None
        elif self._has_color != (colors is not None):
            raise ValueError("add colours with every batch or with none")
        if self.eager:
            self._accumulate(points, colors)
        self._buf.append((points, colors))
        self._nbuf += len(points)
        self.samples += len(points)
        # The buffer grows with the fused set, so each reduction (linear in both) is paid for
        # by as many new samples: amortised constant work per sample however large the sweep.
        if self._nbuf >= max(self.buffer_points, self._m):
            self._flush()

    # -- slots ---------------------------------------------------------------------------

    def _reserve(self, m: int) -> None:
        cap = len(self._count)
        if m <= cap:
            return
        cap = max(m, 2 * cap, 1024)
        for name, axis in (("_ijk", 0), ("_count", 0), ("_sum", 1), ("_csum", 1)):
            setattr(self, name, _grown(getattr(self, name), self._m, cap, axis))

    def _lin(self, ijk: np.ndarray) -> np.ndarray:
        return _cells(ijk, self._lo, self._dims)

    @staticmethod
    def _fitted_bounds(lo: np.ndarray, hi: np.ndarray, glo: np.ndarray | None,
                       gdims: np.ndarray | None, max_cells: int):
        """(lo, dims) of a grid covering [lo, hi] and the old grid (``glo``, ``gdims``; None:
        no grid yet), with margins; None if it would exceed ``max_cells``."""
        if glo is not None:
            lo, hi = np.minimum(lo, glo), np.maximum(hi, glo + gdims - 1)
        ext = hi - lo + 1
        if glo is None:
            margin = ext // 8 + 2
        else:  # grow by half the old size along each axis that overflowed: few re-grids
            grow = (lo < glo) | (hi >= glo + gdims)
            margin = np.where(grow, gdims // 4 + 2, 0)
        if int(np.prod(ext + 2 * margin)) <= max_cells:
            return (lo - margin).astype(np.int64), (ext + 2 * margin).astype(np.int64)
        if int(np.prod(ext)) <= max_cells:
            return lo.astype(np.int64), ext.astype(np.int64)
        return None

    def _fit_grid(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Make the grid cover [lo, hi] (voxel coordinates); False if it would be too big.
        ``eager``: the cells are filled when a lookup first needs them (``_grid_now``)."""
        if self._fitted and np.all(lo >= self._lo) and np.all(hi < self._lo + self._dims):
            return True
        fit = self._fitted_bounds(lo, hi, self._lo if self._fitted else None,
                                  self._dims if self._fitted else None, self.max_grid_cells)
        if fit is None:
            return False
        self._lo, self._dims = fit
        self._fitted, self._grid = True, None
        if not self.eager:
            self._grid_now()
        return True

    def _grid_now(self) -> np.ndarray:
        """The dense slot index over the fitted bounds, filled with the voxels so far."""
        if self._grid is None:
            self._grid = np.full(int(np.prod(self._dims)), -1, np.int32)
            if self._m:
                self._grid[self._lin(self._ijk[:self._m])] = np.arange(self._m,
                                                                       dtype=np.int32)
        return self._grid

    def _to_sorted(self) -> None:
        """Switch to the sort-based path (the grid would be too large)."""
        self._sorted, self._grid = True, None
        self._stop_accumulating()
        m = self._m
        keys = _pack_ijk(self._ijk[:m])
        order = np.argsort(keys, kind="stable")
        self._keys = keys[order]
        for name in ("_ijk", "_count"):
            setattr(self, name, getattr(self, name)[:m][order])
        for name in ("_sum", "_csum"):
            setattr(self, name, getattr(self, name)[:, :m][:, order])

    # -- eager: the batch's running sums -------------------------------------------------

    def _accumulate(self, points: np.ndarray, colors: np.ndarray | None) -> None:
        """Fuse one added batch into the current reduction batch's voxels (``eager``)."""
        from surfcli.registration import fusion_jit as fj

        pts = np.ascontiguousarray(points, dtype=np.float64)
        ijk, lo, hi, ok = fj.voxel_coords(pts, 1.0 / self.voxel_size_m, _OFFSET)
        if not ok:  # outside +-_OFFSET voxels (or not finite)
            raise self._range_error()
        self._blo = lo if self._blo is None else np.minimum(self._blo, lo)
        self._bhi = hi if self._bhi is None else np.maximum(self._bhi, hi)
        if self._acc and colors is not None and np.asarray(colors).dtype != np.uint8:
            self._stop_accumulating()  # the packed R+G sum is exact for uint8 only: buffer
        if not self._acc:
            return
        if not self._fit_work(lo, hi):
            self._stop_accumulating()
            return
        n = len(pts)
        cap = len(self._wcount)
        if self._wn + n > cap:
            cap = max(self._wn + n, 2 * cap, 1024)
            for name, dt in (("_wijk", np.int64), ("_wsum", np.float64),
                             ("_wcsum", np.float64), ("_wcount", np.int64),
                             ("_wlast", np.int64)):
                setattr(self, name, _grown(getattr(self, name), self._wn, cap, 0, dt))
        cols = np.ascontiguousarray(colors) if colors is not None else np.zeros((0, 3), np.uint8)
        self._wn = fj.accumulate(ijk, pts, cols, colors is not None, self._wgrid, self._wlo,
                                 self._wdims, self._wn, self._wijk, self._wsum, self._wcsum,
                                 self._wcount, self._wlast, self._nbuf)

    def _fit_work(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Make the working grid cover [lo, hi]; False if it would be too big."""
        have = self._wgrid is not None
        if have and np.all(lo >= self._wlo) and np.all(hi < self._wlo + self._wdims):
            return True
        fit = self._fitted_bounds(lo, hi, self._wlo if have else None,
                                  self._wdims if have else None, self.max_grid_cells)
        if fit is None:
            return False
        self._wlo, self._wdims = fit
        # uninitialised: fj.accumulate checks an entry against the voxel it names
        self._wgrid = np.empty(int(np.prod(self._wdims)), np.int32)
        if self._wn:
            self._wgrid[_cells(self._wijk[:self._wn], self._wlo, self._wdims)] = \
                np.arange(self._wn, dtype=np.int32)
        return True

    def _stop_accumulating(self) -> None:
        """Reduce from buffered samples from now on (a scene too wide for the grids)."""
        self._acc, self._wgrid, self._wn = False, None, 0
        self._wijk = self._wsum = self._wcsum = np.zeros((0, 3))
        self._wcount = self._wlast = np.zeros(0, np.int64)

    def _reduce_accumulated(self) -> None:
        """The reduction of the batch's running sums, as ``_flush`` would reduce its
        samples: new voxels get slots in the order of their last sample, sums are added."""
        from surfcli.registration import fusion_jit as fj

        wn = self._wn
        if self._m:
            slot = self._grid_now()[self._lin(self._wijk[:wn])].astype(np.int64)
        else:
            slot = np.full(wn, -1, np.int64)
        order = fj.order_by_last(self._wlast, slot, wn, self._nbuf)
        m0, m1 = self._m, self._m + len(order)
        self._reserve(m1)
        slot[order] = np.arange(m0, m1)
        self._ijk[m0:m1] = self._wijk[order]
        if self._grid is not None:
            self._grid[self._lin(self._ijk[m0:m1])] = np.arange(m0, m1, dtype=np.int32)
        self._m = m1
        fj.add_to_slots(slot, wn, self._wsum, self._wcsum, self._wcount, self._sum,
                        self._csum, self._count)
        self._wn = 0      # the next batch's voxels start again from 0 (nothing to clear)

    # -- the reduction -------------------------------------------------------------------

    def _voxel_coords(self, xyz: list[np.ndarray]) -> list[np.ndarray]:
        inv = 1.0 / self.voxel_size_m
        ijk = []
        for x in xyz:
            q = x * inv
            np.floor(q, out=q)
            ijk.append(q.astype(np.int64))
        return ijk

    def _check_range(self, lo: np.ndarray, hi: np.ndarray) -> None:
        if lo.min() < -_OFFSET or hi.max() >= _OFFSET:
            raise self._range_error()

    def _range_error(self) -> InputError:
        return InputError(f"points beyond +-{_OFFSET * self.voxel_size_m:.0f} m cannot be "
                          f"fused at {self.voxel_size_m} m voxels",
                          hint="check the units (metres)")

    def _samples(self):
        """The buffered samples: per-axis float64 coordinates, colours and voxel
        coordinates, and their (lo, hi)."""
        # Per axis, contiguous: (n, 3) column reductions and strided arithmetic cost
        # several times more than the same work on three 1-D arrays.
        xyz = [np.concatenate([b[0][:, k] for b in self._buf]).astype(np.float64, copy=False)
               for k in range(3)]
        rgb = [np.concatenate([b[1][:, k] for b in self._buf]) for k in range(3)] \
            if self._has_color else None
        ijk = self._voxel_coords(xyz)
        lo = np.array([a.min() for a in ijk])
        hi = np.array([a.max() for a in ijk])
        self._check_range(lo, hi)
        return xyz, rgb, ijk, lo, hi

    def _flush(self) -> None:
        if not self._buf:
            return
        accumulated = self._acc
        if accumulated:
            lo, hi = self._blo, self._bhi
        else:
            xyz, rgb, ijk, lo, hi = self._samples()
        if not self._sorted and not self._fit_grid(lo, hi):
            self._to_sorted()                     # (stops accumulating)
        if self._acc:
            self._reduce_accumulated()
            self._buf, self._nbuf, self._blo, self._bhi = [], 0, None, None
            return
        if accumulated:                           # fell back to sorting at this batch
            xyz, rgb, ijk, lo, hi = self._samples()
        self._buf, self._nbuf, self._blo, self._bhi = [], 0, None, None
        if self._sorted:
            self._flush_sorted(np.column_stack(ijk), np.column_stack(xyz),
                               None if rgb is None else np.column_stack(rgb))
            return
        lin = ijk[0] - self._lo[0]
        lin *= self._dims[1]
        lin += ijk[1]
        lin -= self._lo[1]
        lin *= self._dims[2]
        lin += ijk[2]
        lin -= self._lo[2]
        grid = self._grid_now()
        slot = grid[lin]
        new = np.flatnonzero(slot < 0)
        if len(new):
            cells = lin[new]
            tag = np.arange(len(cells), dtype=np.int32)
            grid[cells] = tag                     # duplicates: one write wins per cell ...
            won = grid[cells] == tag              # ... and is the cell's one new voxel
            first = cells[won]
            m0, m1 = self._m, self._m + len(first)
            self._reserve(m1)
            grid[first] = np.arange(m0, m1, dtype=np.int32)
            nw = new[won]
            for k in range(3):
                self._ijk[m0:m1, k] = ijk[k][nw]
            self._m = m1
            slot[new] = grid[cells]
        # Sum over the slots this batch touches only: in a sweep that is the voxels near the
        # camera, not everything fused so far.
        s0 = int(slot.min())
        s1 = int(slot.max()) + 1
        rel = slot - s0 if s0 else slot
        n = np.bincount(rel, minlength=s1 - s0)
        self._count[s0:s1] += n
        for k in range(3):
            self._sum[k, s0:s1] += np.bincount(rel, weights=xyz[k], minlength=s1 - s0)
        if rgb is not None:
            if int(n.max()) < _RG_MAX_SAMPLES:
                # red and green in one float64 sum (exact: each channel's sum < 2^26)
                rg = rgb[0] * float(1 << 26)
                rg += rgb[1]
                both = np.bincount(rel, weights=rg, minlength=s1 - s0)
                red = np.floor(both * (1.0 / (1 << 26)))
                self._csum[0, s0:s1] += red
                self._csum[1, s0:s1] += both - red * float(1 << 26)
                self._csum[2, s0:s1] += np.bincount(rel, weights=rgb[2], minlength=s1 - s0)
            else:
                for k in range(3):
                    self._csum[k, s0:s1] += np.bincount(rel, weights=rgb[k],
                                                        minlength=s1 - s0)

    def _flush_sorted(self, ijk, pts, cols) -> None:
        keys = _pack_ijk(ijk)
        order = np.argsort(keys, kind="stable")
        ks = keys[order]
        start = np.flatnonzero(np.concatenate(([True], ks[1:] != ks[:-1])))
        k = ks[start]
        s = np.add.reduceat(pts[order], start, axis=0).T
        c = np.add.reduceat(cols[order].astype(np.float64), start, axis=0).T \
            if cols is not None else np.zeros((3, len(k)))
        n = np.diff(np.append(start, len(ks)))
        m = self._m
        allk = np.concatenate((self._keys, k))
        order = np.argsort(allk, kind="stable")   # two sorted runs: a linear merge
        ks = allk[order]
        start = np.flatnonzero(np.concatenate(([True], ks[1:] != ks[:-1])))
        ijk_all = np.concatenate((self._ijk[:m], _unpack_keys(k)))
        self._keys = ks[start]
        self._ijk = ijk_all[order][start]
        self._sum = np.ascontiguousarray(np.add.reduceat(
            np.concatenate((self._sum[:, :m], s), axis=1)[:, order], start, axis=1))
        self._csum = np.ascontiguousarray(np.add.reduceat(
            np.concatenate((self._csum[:, :m], c), axis=1)[:, order], start, axis=1))
        self._count = np.add.reduceat(np.concatenate((self._count[:m], n))[order], start)
        self._m = len(self._keys)

    def result(self) -> Cloud:
        """The fused cloud: (m, 3) mean points, (m, 3) uint8 mean colours (if given) and the
        attribute ``count`` ((m,) int32 samples per voxel)."""
        self._flush()
        m = self._m
        n = self._count[:m].astype(np.float64)
        pts = (self._sum[:, :m] / n).T.copy()
        colors = None
        if self._has_color:
            colors = np.clip(np.rint(self._csum[:, :m] / n), 0, 255).astype(np.uint8).T.copy()
        return Cloud(pts, colors, None, {"count": self._count[:m].astype(np.int32)})


def _cells(ijk: np.ndarray, lo: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Flat cell index of voxel coordinates ``ijk`` (m, 3) in a dense grid at ``lo`` of
    ``dims`` cells."""
    d = ijk - lo
    return (d[:, 0] * dims[1] + d[:, 1]) * dims[2] + d[:, 2]


def _grown(old: np.ndarray, keep: int, cap: int, axis: int, dtype=None) -> np.ndarray:
    """``old`` reallocated to ``cap`` along ``axis`` (zeros), its first ``keep`` entries
    along that axis kept; ``dtype`` (default: ``old``'s)."""
    shape = list(old.shape)
    shape[axis] = cap
    new = np.zeros(shape, dtype or old.dtype)
    idx = (slice(None),) * axis + (slice(0, keep),)
    new[idx] = old[idx]
    return new


def _pack_ijk(ijk: np.ndarray) -> np.ndarray:
    u = ijk + _OFFSET
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def _unpack_keys(keys: np.ndarray) -> np.ndarray:
    return np.column_stack(((keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK,
                            keys & _MASK)) - _OFFSET


def fuse_points(points: np.ndarray, colors: np.ndarray | None, voxel_size_m: float) -> Cloud:
    """Voxel-fuse one batch of (n, 3) points (and (n, 3) uint8 colours); see VoxelFusion."""
    f = VoxelFusion(voxel_size_m)
    f.add(points, colors)
    return f.result()


# -- frames -------------------------------------------------------------------------------

class _Rays:
    """Rays (x/z, y/z) and flat pixel indices of a strided pixel grid, cached per intrinsic
    matrix and image shape."""

    def __init__(self):
        self._cache: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def get(self, K: np.ndarray, shape: tuple[int, int], stride: int):
        key = (tuple(np.round(K.ravel(), 9)), shape, stride)
        if key not in self._cache:
            v, u = np.mgrid[0:shape[0]:stride, 0:shape[1]:stride]
            self._cache[key] = (((u - K[0, 2]) / K[0, 0]).ravel(),
                                ((v - K[1, 2]) / K[1, 1]).ravel(),
                                (v * shape[1] + u).ravel())
        return self._cache[key]


def frame_points(depth_m: np.ndarray, color: np.ndarray, K: np.ndarray, base_T_cam: np.ndarray,
                 stride: int = 1, min_depth_m: float = 0.0, max_depth_m: float = np.inf,
                 rays: _Rays | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image on a strided pixel grid into the base frame.

    Returns
    -------
    points_base : (n, 3) float64
    colors : (n, 3) uint8
    """
    rx, ry, flat = (rays or _Rays()).get(K, depth_m.shape, stride)
    z = depth_m.reshape(-1)[flat]
    ok = (z > min_depth_m) & (z < max_depth_m)
    fi = flat[ok]
    zv = z[ok].astype(np.float64)
    rxv, ryv = rx[ok], ry[ok]
    # p_base = z * (R @ [x/z, y/z, 1]) + t, one axis at a time: element-wise work only, since
    # a BLAS (n, 3) @ (3, 3) call contends for the cores with the reader threads.
    R, t = base_T_cam[:3, :3], base_T_cam[:3, 3]
    pb = np.empty((len(zv), 3), np.float64)
    for k in range(3):
        col = rxv * R[k, 0]
        col += ryv * R[k, 1]
        col += R[k, 2]
        col *= zv
        col += t[k]
        pb[:, k] = col
    cols = np.take(np.ascontiguousarray(color).reshape(-1, 3), fi, axis=0)
    return pb, cols


def capture_frame_files(capture_dir: str | Path) -> tuple[list[Path], dict[str, Any]]:
    """The frame files of a capture in trajectory order, and its ``trajectory.json``."""
    from surfcli.runs.jsonio import read_json

    capture_dir = Path(capture_dir)
    if not capture_dir.is_dir():
        raise InputError(f"{capture_dir}: no such capture folder",
                         hint="list captures with 'ls RUN_DIR/captures'")
    traj_path = capture_dir / "trajectory.json"
    if not traj_path.is_file():
        raise InputError(f"{capture_dir}: capture has no trajectory.json (incomplete capture?)")
    traj = read_json(traj_path, "trajectory", 1)
    poses = traj.get("poses")
    if not isinstance(poses, list) or not poses:
        raise InputError(f"{traj_path}: no frames listed")
    files = []
    for e in poses:
        if not isinstance(e, dict) or "file" not in e:
            raise InputError(f"{traj_path}: each pose needs a 'file'")
        p = capture_dir / str(e["file"])
        if not p.is_file():
            raise InputError(f"{p}: frame listed in trajectory.json is missing")
        files.append(p)
    return files, traj


def iter_frames(files: list[Path], workers: int = 2) -> Iterator:
    """Read frames in order with a bounded read-ahead in ``workers`` threads."""
    from surfcli.runs.frames import read_frame

    if workers <= 1:
        for f in files:
            yield read_frame(f)
        return
    ahead = 2 * workers
    with ThreadPoolExecutor(workers) as ex:
        futs = [ex.submit(read_frame, f) for f in files[:ahead]]
        for i in range(len(files)):
            frame = futs[i].result()
            if i + ahead < len(files):
                futs.append(ex.submit(read_frame, files[i + ahead]))
            futs[i] = None  # type: ignore[call-overload]
            yield frame


# -- the stage ----------------------------------------------------------------------------

SubjectMask = Callable[[Cloud], "tuple[np.ndarray | None, list[str]]"]
"""Finds the subject of a composite: ``(n,) bool`` mask (or None when there is none) and
warnings. ``stages.subject.subject_mask`` is the one the commands use (localize with the
run's settings); registration takes it as a parameter so that it depends on no stage."""


def compose_frames(frames: Iterable, config: CompositeConfig | None = None,
                   base_T_cam: np.ndarray | None = None,
                   on_frame: Callable[[int], None] | None = None) -> tuple[Cloud, int]:
    """Fuse frames (read from a capture, or just captured in memory) into one composite in
    the base frame (module docstring, steps 1-2); ``config.cluster`` is not applied.

    Parameters
    ----------
    frames : iterable of Frame
        In order; each moved by its ``config.pose`` pose unless ``base_T_cam`` is given.
    config : CompositeConfig
    base_T_cam : (n, 4, 4) float, optional
        One pose per frame, instead of the frames' own.
    on_frame : callable, optional
        Called with each frame's position after it is fused (progress).

    Returns
    -------
    cloud : Cloud
        Voxel fusion: with the attribute ``count``. Empty when no frame holds a depth
        between ``min_depth_m`` and ``max_depth_m``.
    samples : int
        Back-projected samples fused.
    """
    config = (config or CompositeConfig()).check()
    if config.fusion == "tsdf":
        from surfcli.registration.tsdf import tsdf_fuse

        return tsdf_fuse(frames, config, base_T_cam, on_frame=on_frame)
    fusion = VoxelFusion(config.voxel_size_m)
    rays = _Rays()
    for j, frame in enumerate(frames):
        pose = base_T_cam[j] if base_T_cam is not None else frame_pose(frame, config.pose)
        pts, col = frame_points(frame.depth_m, frame.color, frame.K, pose,
                                config.pixel_stride, config.min_depth_m,
                                config.max_depth_m, rays)
        fusion.add(pts, col)
        if on_frame:
            on_frame(j)
    return fusion.result(), fusion.samples


def compose_capture(capture_dir: str | Path, config: CompositeConfig | None = None,
                    base_T_cam: np.ndarray | None = None,
                    on_frame: Callable[[int], None] | None = None,
                    subject_mask: SubjectMask | None = None) -> CompositeResult:
    """Stitch a capture into one composite cloud in the base frame (RUS §III-E).

    Parameters
    ----------
    capture_dir : path
        ``RUN_DIR/captures/<name>`` (frames and ``trajectory.json``).
    config : CompositeConfig
    base_T_cam : (n, 4, 4) float, optional
        Poses to use instead of the frames' own (e.g. refined by ``register --method align``);
        one per frame of the capture (before ``frame_step``).
    on_frame : callable, optional
        Called with each frame's position after it is fused (progress).
    subject_mask : callable, optional
        ``cloud -> (mask or None, warnings)``: the subject of the composite (``SubjectMask``);
        required when ``config.cluster``.

    Raises
    ------
    InputError
        Missing capture or frames, a frame that does not read, bad configuration.
    NoAnswerError
        No frame holds a valid depth.
    """
    config = (config or CompositeConfig()).check()
    if config.cluster and subject_mask is None:
        raise ValueError("config.cluster needs a subject_mask function")
    t0 = time.perf_counter()
    files, _ = capture_frame_files(capture_dir)
    if base_T_cam is not None:
        base_T_cam = np.asarray(base_T_cam, dtype=np.float64)
        if base_T_cam.shape != (len(files), 4, 4):
            raise InputError(f"{len(base_T_cam)} poses given for {len(files)} frames")
    idx = list(range(0, len(files), config.frame_step))
    files = [files[i] for i in idx]
    warnings: list[str] = []
    cloud, samples = compose_frames(iter_frames(files, config.read_workers), config,
                                    None if base_T_cam is None else base_T_cam[idx],
                                    on_frame=on_frame)
    if len(cloud) == 0:
        raise NoAnswerError(f"{capture_dir}: no frame holds a valid depth between "
                            f"{config.min_depth_m} and {config.max_depth_m} m")
    subject = mask = None
    if config.cluster:
        mask, w = subject_mask(cloud)
        warnings += w
        if mask is not None:
            subject = cloud.select(mask)
    return CompositeResult(cloud=cloud, subject=subject, subject_mask=mask, frames=len(files),
                           samples=int(samples), voxel_size_m=config.voxel_size_m,
                           fusion=config.fusion, seconds=time.perf_counter() - t0,
                           warnings=warnings, config=asdict(config))
