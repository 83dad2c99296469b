"""Compiled per-sample loops of the streamed voxel fusion (``VoxelFusion(eager=True)``).

A sweep processed as its frames arrive (``rus.optimize.SweepStream``) fuses each frame's
samples on delivery into per-voxel running sums, so that after the last frame only a pass
over the voxels is left. The composite must be the one the buffered reduction gives
(``VoxelFusion._flush``, the batch path of ``compose_frames``), bit for bit:

- each voxel's position sum is ``np.bincount``'s: ``0.0 + x_1 + x_2 + ...`` in sample order
  within a reduction batch (bincount adds its weights one by one in input order), so the
  running sums here add the samples one by one in the order they are delivered;
- colour sums and counts are integers, exact in float64 in any order;
- new voxels take slots in the order of their *last* sample within the batch (the buffered
  reduction's scatter ``grid[cells] = tag`` is won by the last write), so each voxel
  records the position of its last sample and ``order_by_last`` sorts by it.

The voxel coordinate is ``floor(x * (1 / voxel))`` as int64, the same float64 operations as
the numpy path (no fused multiply-add: numba does not contract without ``fastmath``).
"""

from __future__ import annotations

import numpy as np

from surfcli.geometry.jit import njit

_JIT = dict(cache=True, nogil=True)


@njit(**_JIT)
def voxel_coords(points, inv, offset):
    """(n, 3) int64 ``floor(points * inv)``, its per-axis (lo, hi), and whether every
    coordinate lies in ``[-offset, offset)`` (False for NaN or inf: then the rest is
    undefined)."""
    n = points.shape[0]
    ijk = np.empty((n, 3), np.int64)
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    lim = float(offset)
    for k in range(3):
        lo[k] = offset
        hi[k] = -offset - 1
    for i in range(n):
        for k in range(3):
            q = np.floor(points[i, k] * inv)
            if not (q >= -lim and q < lim):
                return ijk, lo, hi, False
            v = np.int64(q)
            ijk[i, k] = v
            if v < lo[k]:
                lo[k] = v
            if v > hi[k]:
                hi[k] = v
    return ijk, lo, hi, True


@njit(**_JIT)
def accumulate(ijk, pts, cols, has_color, grid, lo, dims, n_vox, vijk, vsum, vcsum, vcount,
               vlast, base):
    """Add one frame's samples to the batch's voxels: ``grid`` (flat, over ``lo`` and
    ``dims``) maps a cell to its voxel number (new voxels are numbered from ``n_vox`` on in
    the order met). Per voxel: ``vijk`` coordinates, ``vsum`` (m, 3) position sums,
    ``vcsum`` (m, 3) colour sums, ``vcount`` samples, ``vlast`` the batch position of its
    last sample (``base + i``). Returns the new number of voxels.

    ``grid`` need not be initialised: a cell's entry counts only when it names a voxel of
    this batch (``0 <= v < n_vox``) whose coordinates are the cell's (Briggs and Torczon's
    sparse set), so a new or regrown grid is ``np.empty`` (no pass over its tens of
    millions of cells) and a new batch clears nothing. A new voxel's sums start at zero."""
    d1 = dims[1]
    d2 = dims[2]
    for i in range(ijk.shape[0]):
        c = ((ijk[i, 0] - lo[0]) * d1 + (ijk[i, 1] - lo[1])) * d2 + (ijk[i, 2] - lo[2])
        v = grid[c]
        if v < 0 or v >= n_vox or vijk[v, 0] != ijk[i, 0] or vijk[v, 1] != ijk[i, 1] \
                or vijk[v, 2] != ijk[i, 2]:
            v = n_vox
            grid[c] = v
            vijk[v, 0] = ijk[i, 0]
            vijk[v, 1] = ijk[i, 1]
            vijk[v, 2] = ijk[i, 2]
            vcount[v] = 0
            for k in range(3):
                vsum[v, k] = 0.0
                vcsum[v, k] = 0.0
            n_vox += 1
        vcount[v] += 1
        vsum[v, 0] += pts[i, 0]
        vsum[v, 1] += pts[i, 1]
        vsum[v, 2] += pts[i, 2]
        if has_color:
            vcsum[v, 0] += cols[i, 0]
            vcsum[v, 1] += cols[i, 1]
            vcsum[v, 2] += cols[i, 2]
        vlast[v] = base + i
    return n_vox


@njit(**_JIT)
def order_by_last(vlast, slot, n_vox, n_batch):
    """The voxels ``v < n_vox`` with ``slot[v] < 0`` (new in this batch), in increasing order
    of their last sample ``vlast[v]`` (distinct positions below ``n_batch``)."""
    at = np.full(n_batch, -1, np.int64)
    cnt = 0
    for v in range(n_vox):
        if slot[v] < 0:
            at[vlast[v]] = v
            cnt += 1
    out = np.empty(cnt, np.int64)
    j = 0
    for p in range(n_batch):
        if at[p] >= 0:
            out[j] = at[p]
            j += 1
    return out


@njit(**_JIT)
def add_to_slots(slot, n_vox, vsum, vcsum, vcount, ssum, csum, count):
    """``ssum[:, slot[v]] += vsum[v]``, the same for colour sums and counts."""
    for v in range(n_vox):
        s = slot[v]
        count[s] += vcount[v]
        for k in range(3):
            ssum[k, s] += vsum[v, k]
            csum[k, s] += vcsum[v, k]
