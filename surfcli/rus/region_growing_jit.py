"""Compiled loops of PCL's ``RegionGrowingRGB`` (steps 2-4 of :mod:`surfcli.rus.region_growing`).

PCL's growing, segment-neighbour search and merging are sequential loops (a FIFO queue per
seed, per-segment neighbour lists, a merge loop that re-sorts lists with ``std::sort``).
:mod:`surfcli.rus.region_growing` reproduces them with whole-array numpy steps (strongly
connected components, pointer jumping, a Python loop over small regions); here the same
loops run compiled, in the order PCL runs them (:mod:`surfcli.rus.region_growing_reference`
is the line-by-line Python transcription they follow), so the partition is the same by
construction and the cost is PCL's O(n k) in machine code: on the real captures about a
tenth of a second of CPU where the numpy steps take one to three seconds (measured on the
shared machine, docs/benchmarks.md, pcl_side_by_side). numba compiles these functions on
first use (tens of seconds) and caches the machine code beside the module, or, for those with
an ``aot`` signature, run ahead-of-time compiled (:mod:`surfcli.geometry.jit`);
scripts/setup.sh compiles them once. ``std::sort``'s tie order is libstdc++'s introsort, replayed element for element
(:func:`_std_sort`; :mod:`surfcli.rus.stdsort` states why it matters).

``HAVE_NUMBA`` False (numba not installed): :mod:`surfcli.rus.region_growing` runs its numpy
steps, which give the same partition.
"""

from __future__ import annotations

import numpy as np

from surfcli.geometry.jit import HAVE_NUMBA, bucket_order, njit  # noqa: F401  (re-exported)


_JIT = dict(cache=True, nogil=True)
_FLT_MAX = np.float64(np.finfo(np.float32).max)
_THRESHOLD = 16  # libstdc++ _S_threshold


def grow_and_merge(nb_idx: np.ndarray, nb_d2: np.ndarray, colors: np.ndarray, neighbours: int,
                   point_color_threshold: float, region_color_threshold: float,
                   distance_threshold_m: float, region_neighbours: int, min_cluster_size: int):
    """PCL's steps 2-4 on the kNN lists. Returns (segments (n,) int64 numbered by seed,
    n_segments, region (n_segments,) int64 after the small-region merging, n_regions after
    colour merging)."""
    nb_idx = np.ascontiguousarray(nb_idx, dtype=np.int64)
    nb_d2 = np.ascontiguousarray(nb_d2, dtype=np.float32)
    col = np.ascontiguousarray(colors, dtype=np.int64)
    # the thresholds as PCL squares them: in float32
    p2p = float(np.float32(point_color_threshold) ** 2)
    r2r = float(np.float32(region_color_threshold) ** 2)
    d2t = float(np.float32(distance_threshold_m) ** 2)
    seg, n_seg = _grow(nb_idx, col, min(int(neighbours), nb_idx.shape[1]), p2p)
    ptr, s_tgt, s_d = _segment_neighbours(nb_idx, nb_d2, seg, n_seg, int(region_neighbours))
    region, n_reg = _merge(seg, n_seg, col, ptr, s_tgt, s_d, r2r, d2t, int(min_cluster_size))
    return seg, n_seg, region, n_reg


@njit(**_JIT, aot="Tuple((i8[::1], i8))(i8[:, ::1], i8[:, ::1], i8, f8)")
def _grow(nb, col, k, p2p):
    """``applySmoothRegionGrowingAlgorithm`` / ``growRegion`` without the normal tests:
    seeds in index order, breadth first over the first ``k`` neighbours whose colour is
    within the point threshold of the current point's."""
    n = nb.shape[0]
    seg = np.full(n, -1, np.int64)
    queue = np.empty(n, np.int64)
    n_seg = 0
    for seed in range(n):
        if seg[seed] != -1:
            continue
        seg[seed] = n_seg
        head, tail = 0, 1
        queue[0] = seed
        while head < tail:
            cur = queue[head]
            head += 1
            for j in range(k):
                idx = nb[cur, j]
                if seg[idx] != -1:
                    continue
                d0 = col[cur, 0] - col[idx, 0]
                d1 = col[cur, 1] - col[idx, 1]
                d2 = col[cur, 2] - col[idx, 2]
                if float(d0 * d0 + d1 * d1 + d2 * d2) > p2p:  # validatePoint
                    continue
                seg[idx] = n_seg
                queue[tail] = idx
                tail += 1
        n_seg += 1
    return seg, n_seg


@njit(**_JIT)
def _members(seg, n_seg):
    """(start (n_seg + 1,), points ordered by segment, ascending within each)."""
    return bucket_order(seg, n_seg)


@njit(**_JIT, aot="Tuple((i8[::1], i8[::1], f4[::1]))(i8[:, ::1], f4[:, ::1], i8[::1], i8, "
                    "i8)")
def _segment_neighbours(nb, d2, seg, n_seg, max_nbrs):
    """``findSegmentNeighbours`` / ``findRegionsKNN``: per segment, the segments met in its
    points' kNN lists with the smallest point distance, the ``max_nbrs`` nearest by
    (distance, index) kept, listed from the largest down as PCL's priority queue pops them.
    CSR arrays (ptr, target, distance)."""
    n, k = nb.shape
    start, pts = _members(seg, n_seg)
    best = np.full(n_seg, np.inf, np.float32)
    best_bits = best.view(np.int32)
    touched = np.empty(n_seg, np.int64)
    cap = 0
    for s in range(n_seg):
        cap += min((start[s + 1] - start[s]) * k, max_nbrs)
    ptr = np.zeros(n_seg + 1, np.int64)
    out_t = np.empty(cap, np.int64)
    out_d = np.empty(cap, np.float32)
    pos = 0
    for s in range(n_seg):
        m = 0
        for a in range(start[s], start[s + 1]):
            p = pts[a]
            for j in range(k):
                t = seg[nb[p, j]]
                if t == s:
                    continue
                d = d2[p, j]
                if best[t] == np.inf:
                    touched[m] = t
                    m += 1
                    best[t] = d
                elif d < best[t]:
                    best[t] = d
        # the max_nbrs smallest (d, t); non-negative float32 order is its bit pattern's
        keys = np.empty(m, np.int64)
        for i in range(m):
            t = touched[i]
            keys[i] = (np.int64(best_bits[t]) << 32) | t
        keys.sort()
        keep = min(m, max_nbrs)
        for i in range(keep):
            kk = keys[keep - 1 - i]
            t = kk & 0xFFFFFFFF
            out_t[pos + i] = t
            out_d[pos + i] = best[t]
        pos += keep
        ptr[s + 1] = pos
        for i in range(m):
            best[touched[i]] = np.inf
    return ptr, out_t[:pos], out_d[:pos]


@njit(**_JIT, aot="Tuple((i8[::1], i8))(i8[::1], i8, i8[:, ::1], i8[::1], i8[::1], f4[::1], f8, "
                    "f8, i8)")
def _merge(seg, n_seg, col, ptr, s_tgt, s_d, r2r, d2t, min_size):
    """``applyRegionMergingAlgorithm``: colour merging of neighbouring segments, then small
    regions into the region of their nearest segment, in region order."""
    n = len(seg)
    size = np.zeros(n_seg, np.int64)
    sums = np.zeros((n_seg, 3), np.int64)
    for i in range(n):
        s = seg[i]
        size[s] += 1
        for c in range(3):
            sums[s, c] += col[i, c]
    # mean colours as PCL computes them: float division, truncated to unsigned
    mean = np.empty((n_seg, 3), np.int64)
    for s in range(n_seg):
        for c in range(3):
            mean[s, c] = np.int64(np.float32(sums[s, c]) / np.float32(size[s]))
    lab = np.full(n_seg, -1, np.int64)
    pts_in_reg = np.zeros(n_seg, np.int64)
    n_reg = 0
    for i in range(n_seg):
        if lab[i] == -1:
            lab[i] = n_reg
            pts_in_reg[n_reg] = size[i]
            n_reg += 1
        cur = lab[i]
        for e in range(ptr[i], ptr[i + 1]):
            if s_d[e] > d2t:
                continue
            j = s_tgt[e]
            if lab[j] != -1:
                continue
            c0 = mean[i, 0] - mean[j, 0]
            c1 = mean[i, 1] - mean[j, 1]
            c2 = mean[i, 2] - mean[j, 2]
            if float(c0 * c0 + c1 * c1 + c2 * c2) < r2r:
                lab[j] = cur
                pts_in_reg[cur] += size[j]
    n_colour = n_reg
    # Segments per region, ascending (PCL's final_segments), as linked lists so that a
    # merge appends in O(1) and keeps the order.
    head = np.full(n_reg, -1, np.int64)
    tail = np.full(n_reg, -1, np.int64)
    nxt = np.full(n_seg, -1, np.int64)
    for s in range(n_seg):
        r = lab[s]
        if head[r] == -1:
            head[r] = s
        else:
            nxt[tail[r]] = s
        tail[r] = s
    # Region neighbour lists: only those of regions below the minimum are ever read (a
    # region's list is read when the loop reaches it as a small region, and sizes only
    # grow), so only those are built. Lists live in one growing buffer; lst_off/lst_len
    # say where each region's current list is.
    lst_off = np.full(n_reg, -1, np.int64)
    lst_len = np.zeros(n_reg, np.int64)
    cap = 1024
    for r in range(n_reg):
        if pts_in_reg[r] < min_size:
            s = head[r]
            while s != -1:
                cap += ptr[s + 1] - ptr[s]
                s = nxt[s]
    buf_d = np.empty(cap, np.float64)
    buf_t = np.empty(cap, np.int64)
    used = 0
    for r in range(n_reg):
        if pts_in_reg[r] >= min_size:
            continue
        lst_off[r] = used
        s = head[r]
        while s != -1:
            for e in range(ptr[s], ptr[s + 1]):
                t = s_tgt[e]
                if lab[t] != r:
                    buf_d[used] = s_d[e]
                    buf_t[used] = t
                    used += 1
            s = nxt[s]
        lst_len[r] = used - lst_off[r]
        _std_sort(buf_d, buf_t, lst_off[r], used)
    for r in range(n_reg):
        if pts_in_reg[r] >= min_size:
            continue
        o, m = lst_off[r], lst_len[r]
        if m == 0 or buf_d[o] == _FLT_MAX:
            continue
        dest = lab[buf_t[o]]
        s = head[r]
        while s != -1:
            lab[s] = dest
            s = nxt[s]
        nxt[tail[dest]] = head[r]
        tail[dest] = tail[r]
        head[r] = -1
        pts_in_reg[dest] += pts_in_reg[r]
        pts_in_reg[r] = 0
        if dest < r or pts_in_reg[dest] >= min_size:
            continue  # dest's list is never read again
        # dest's list, as PCL rebuilds it: entries now inside dest become (FLT_MAX, 0),
        # then r's entries that point outside dest, then std::sort
        od, md = lst_off[dest], lst_len[dest]
        need = used + md + m
        if need > len(buf_d):
            new_cap = max(2 * len(buf_d), need)
            bd = np.empty(new_cap, np.float64)
            bt = np.empty(new_cap, np.int64)
            bd[:used] = buf_d[:used]
            bt[:used] = buf_t[:used]
            buf_d, buf_t = bd, bt
        start = used
        for e in range(od, od + md):
            t = buf_t[e]
            if lab[t] == dest:
                buf_d[used] = _FLT_MAX
                buf_t[used] = 0
            else:
                buf_d[used] = buf_d[e]
                buf_t[used] = t
            used += 1
        for e in range(o, o + m):
            t = buf_t[e]
            if lab[t] != dest:
                buf_d[used] = buf_d[e]
                buf_t[used] = t
                used += 1
        lst_off[dest] = start
        lst_len[dest] = used - start
        _std_sort(buf_d, buf_t, start, used)
    return lab, n_colour


# ---------------------------------------------------------------------------------------------
# libstdc++'s std::sort (bits/stl_algo.h, GCC 12) on (key, payload) pairs compared by key


@njit(**_JIT)
def _std_sort(key, val, first, last):
    if last - first < 2:
        return
    n = last - first
    depth = 2 * _lg(n)
    _introsort_loop(key, val, first, last, depth)
    _final_insertion_sort(key, val, first, last)


@njit(**_JIT)
def _lg(n):
    """floor(log2(n)) of a positive integer (libstdc++'s std::__lg)."""
    r = 0
    while n > 1:
        n >>= 1
        r += 1
    return r


@njit(**_JIT)
def _swap(key, val, i, j):
    tk = key[i]
    key[i] = key[j]
    key[j] = tk
    tv = val[i]
    val[i] = val[j]
    val[j] = tv


@njit(**_JIT)
def _introsort_loop(key, val, first, last, depth):
    # libstdc++ recurses on the right part and loops on the left; the parts are disjoint,
    # so an explicit stack of right parts gives the same moves (and numba's cache does not
    # keep self-recursive functions)
    stack = np.empty((128, 3), np.int64)  # at most 2 log2(n) parts wait at once
    stack[0, 0], stack[0, 1], stack[0, 2] = first, last, depth
    top = 1
    while top > 0:
        top -= 1
        first, last, depth = stack[top, 0], stack[top, 1], stack[top, 2]
        while last - first > _THRESHOLD:
            if depth == 0:
                _heap_sort(key, val, first, last)
                break
            depth -= 1
            cut = _partition_pivot(key, val, first, last)
            stack[top, 0], stack[top, 1], stack[top, 2] = cut, last, depth
            top += 1
            last = cut


@njit(**_JIT)
def _partition_pivot(key, val, first, last):
    mid = first + (last - first) // 2
    a, b, c = first + 1, mid, last - 1
    ka, kb, kc = key[a], key[b], key[c]
    if ka < kb:
        if kb < kc:
            m = b
        elif ka < kc:
            m = c
        else:
            m = a
    elif ka < kc:
        m = a
    elif kb < kc:
        m = c
    else:
        m = b
    _swap(key, val, first, m)
    pivot = key[first]
    lo, hi = first + 1, last
    while True:
        while key[lo] < pivot:
            lo += 1
        hi -= 1
        while pivot < key[hi]:
            hi -= 1
        if not lo < hi:
            return lo
        _swap(key, val, lo, hi)
        lo += 1


@njit(**_JIT)
def _adjust_heap(key, val, first, hole, n, vk, vv):
    top = hole
    child = hole
    while child < (n - 1) // 2:
        child = 2 * (child + 1)
        if key[first + child] < key[first + child - 1]:
            child -= 1
        key[first + hole] = key[first + child]
        val[first + hole] = val[first + child]
        hole = child
    if n % 2 == 0 and child == (n - 2) // 2:
        child = 2 * (child + 1)
        key[first + hole] = key[first + child - 1]
        val[first + hole] = val[first + child - 1]
        hole = child - 1
    parent = (hole - 1) // 2
    while hole > top and key[first + parent] < vk:
        key[first + hole] = key[first + parent]
        val[first + hole] = val[first + parent]
        hole = parent
        parent = (hole - 1) // 2
    key[first + hole] = vk
    val[first + hole] = vv


@njit(**_JIT)
def _heap_sort(key, val, first, last):
    n = last - first
    if n < 2:
        return
    parent = (n - 2) // 2
    while True:
        _adjust_heap(key, val, first, parent, n, key[first + parent], val[first + parent])
        if parent == 0:
            break
        parent -= 1
    end = last
    while end - first > 1:
        end -= 1
        vk, vv = key[end], val[end]
        key[end] = key[first]
        val[end] = val[first]
        _adjust_heap(key, val, first, 0, end - first, vk, vv)


@njit(**_JIT)
def _linear_insert(key, val, i):
    vk, vv = key[i], val[i]
    j = i - 1
    while vk < key[j]:
        key[j + 1] = key[j]
        val[j + 1] = val[j]
        j -= 1
    key[j + 1] = vk
    val[j + 1] = vv


@njit(**_JIT)
def _insertion_sort(key, val, first, last):
    for i in range(first + 1, last):
        if key[i] < key[first]:
            vk, vv = key[i], val[i]
            for j in range(i, first, -1):
                key[j] = key[j - 1]
                val[j] = val[j - 1]
            key[first] = vk
            val[first] = vv
        else:
            _linear_insert(key, val, i)


@njit(**_JIT)
def _final_insertion_sort(key, val, first, last):
    if last - first > _THRESHOLD:
        _insertion_sort(key, val, first, first + _THRESHOLD)
        for i in range(first + _THRESHOLD, last):
            _linear_insert(key, val, i)
    else:
        _insertion_sort(key, val, first, last)


def std_sort_order_jit(keys) -> np.ndarray:
    """:func:`surfcli.rus.stdsort.std_sort_order` by the compiled sort (for the tests)."""
    k = np.array(keys, dtype=np.float64)
    perm = np.arange(len(k), dtype=np.int64)
    _std_sort(k, perm, 0, len(k))
    return perm


@njit(**_JIT)
def rank_by_flann_distance(p32, idx):
    """Rows of ``idx`` (m, k) re-sorted stably by FLANN's float32 squared distance
    ``((0 + dx²) + dy²) + dz²`` from point ``q`` = row number; (index, distance). The
    compiled form of ``region_growing._rank_by_flann_distance`` (the same result)."""
    m, k = idx.shape
    out_i = np.empty((m, k), idx.dtype)
    out_d = np.empty((m, k), np.float32)
    # one thread: numba's parallel layer would warn on stderr where its TBB is too old,
    # and the rows cost a few microseconds each
    for r in range(m):
        _rank_row(p32, idx, r, out_i, out_d)
    return out_i, out_d


@njit(**_JIT)
def _rank_row(p32, idx, r, out_i, out_d):
    k = idx.shape[1]
    d = np.empty(k, np.float32)
    for c in range(k):
        j = idx[r, c]
        e = p32[r, 0] - p32[j, 0]
        s = e * e
        e = p32[r, 1] - p32[j, 1]
        s += e * e
        e = p32[r, 2] - p32[j, 2]
        s += e * e
        d[c] = s
    o = np.argsort(d, kind="mergesort")
    for c in range(k):
        out_i[r, c] = idx[r, o[c]]
        out_d[r, c] = d[o[c]]


@njit(**_JIT)
def _rank_scratch(cap):
    """``grid_knn_cells``' work arrays for up to ``cap`` candidates of a cell: sort keys,
    buckets, float32 distances, a scratch order, bucket counts, the candidates' coordinates
    and the own cell's bounds."""
    return (np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.float32),
            np.empty(cap, np.int64), np.empty(cap + 1, np.int64), np.empty(cap, np.float32),
            np.empty(cap, np.float32), np.empty(cap, np.float32), np.empty(cap))


@njit(**_JIT, aot="none(f4[:, ::1], i8[::1], i8[::1], i8[::1], i8[::1], i8[::1], f8[::1], f8, i8, i8, "
                    "i8, i8, b1[::1], i8[:, ::1], f4[:, ::1], f4[::1], b1[::1])")
def grid_knn_cells(p32, order, ucell, ustart, ucount, dims, origin, size, kr, ring, u_lo,
                   u_hi, todo, out_i, out_d, tail_d, ok):
    """The ``kr`` nearest neighbours, by FLANN's float32 squared distance (ties: lower index
    first), of the points of the occupied grid cells ``u_lo..u_hi-1`` among the points of
    the (2 ring + 1)³ cells around each one. ``ucell``: sorted keys ``(cx·dims[1] + cy)·dims[2]
    + cz`` of the occupied cells; ``order``: point indices sorted by key; cell u holds
    ``order[ustart[u]:ustart[u] + ucount[u]]``. Writes the first ``k`` = ``out_i.shape[1]``
    neighbours to rows of ``out_i``, ``out_d``, the distance of the (k + 1)-th to
    ``tail_d`` when ``kr`` = k + 1, and ``ok``: True where the result is exact, i.e. at least
    ``kr`` candidates and the kr-th distance below the squared distance from the point to
    the outside of those cells (a point outside them is farther), with a relative margin far
    above float32 rounding.

    Per point, the candidates within a bound of its kr-th distance (another point's plus
    the distance between the two: the kr-th neighbour distance among a fixed set is
    1-Lipschitz) are ranked by a counting sort on their distance (buckets uniform in the
    squared distance, which a surface fills about evenly) and an insertion sort within each
    bucket, by the key (distance bits, index): only the buckets up to the kr-th place are
    sorted."""
    n_u = len(ucell)
    k = out_i.shape[1]
    cap = 64
    cand = np.empty(cap, np.int64)
    keys, bkt, d, tmp, count, cxs, cys, czs, own_dk = _rank_scratch(cap)
    head = np.empty(kr, np.int64)
    obits = out_d.view(np.int32)
    tbits = tail_d.view(np.int32)
    prev = -1
    prev_dk = 0.0
    for u in range(u_lo, u_hi):
        busy = False
        for t in range(ustart[u], ustart[u] + ucount[u]):
            busy = busy or todo[order[t]]
        if not busy:
            continue
        key = ucell[u]
        cz = key % dims[2]
        cy = (key // dims[2]) % dims[1]
        cx = key // (dims[2] * dims[1])
        m = 0
        own_lo, own_hi = 0, 0  # where the cell's own points lie in cand
        for dx in range(-ring, ring + 1):
            x = cx + dx
            if x < 0 or x >= dims[0]:
                continue
            for dy in range(-ring, ring + 1):
                y = cy + dy
                if y < 0 or y >= dims[1]:
                    continue
                for dz in range(-ring, ring + 1):
                    z = cz + dz
                    if z < 0 or z >= dims[2]:
                        continue
                    nk = (x * dims[1] + y) * dims[2] + z
                    j = np.searchsorted(ucell, nk)
                    if j >= n_u or ucell[j] != nk:
                        continue
                    c = ucount[j]
                    if m + c > len(cand):
                        grown = np.empty(2 * (m + c), np.int64)
                        grown[:m] = cand[:m]
                        cand = grown
                    s0 = ustart[j]
                    if j == u:
                        own_lo, own_hi = m, m + c
                    for t in range(c):
                        cand[m + t] = order[s0 + t]
                    m += c
        if m > cap:
            cap = len(cand)
            keys, bkt, d, tmp, count, cxs, cys, czs, own_dk = _rank_scratch(cap)
        for c in range(own_lo, own_hi):
            own_dk[c] = -1.0  # not yet ranked in this pass
        dbits = d.view(np.int32)
        lo0 = origin[0] + cx * size
        lo1 = origin[1] + cy * size
        lo2 = origin[2] + cz * size
        for c in range(m):
            cxs[c] = p32[cand[c], 0]
            cys[c] = p32[cand[c], 1]
            czs[c] = p32[cand[c], 2]
        for t in range(ustart[u], ustart[u] + ucount[u]):
            q = order[t]
            if not todo[q]:
                continue
            if m < kr:
                ok[q] = False
                continue
            q0, q1, q2 = p32[q, 0], p32[q, 1], p32[q, 2]
            for c in range(m):
                e = q0 - cxs[c]
                s = e * e
                e = q1 - cys[c]
                s += e * e
                e = q2 - czs[c]
                s += e * e
                d[c] = s
            # A bound of the kr-th distance: that of a point ranked before, plus its
            # distance to q (1-Lipschitz), the least over this cell's points ranked so far
            # (the same candidates) and the previous point. Only the candidates within it
            # are ranked; when fewer than kr are, all of them, so the result never depends
            # on the bound, only the work does.
            bound = np.inf
            if prev >= 0:
                e0 = float(q0) - float(p32[prev, 0])
                e1 = float(q1) - float(p32[prev, 1])
                e2 = float(q2) - float(p32[prev, 2])
                bound = prev_dk + np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            for c in range(own_lo, own_hi):
                if own_dk[c] >= 0.0:
                    bound = min(bound, own_dk[c] + np.sqrt(float(d[c])))
            n_keep = 0
            t2 = 0.0
            if bound < np.inf:
                t2 = bound * bound * (1.0 + 1e-5) + 1e-30
                for c in range(m):  # compaction without a branch to mispredict
                    keys[n_keep] = c
                    n_keep += d[c] <= t2
            if n_keep < kr:
                n_keep = m
                t2 = 0.0
                for c in range(m):
                    keys[c] = c
                    t2 = max(t2, float(d[c]))
            # bucket of each kept candidate (monotone in its distance), and its key
            # (distance bits, index): non-negative float32 order is its bit pattern's
            scale = n_keep / (t2 * (1.0 + 1e-6) + 1e-300)
            for i in range(n_keep):
                c = keys[i]
                bkt[i] = int(min(n_keep - 1.0, float(d[c]) * scale))
                keys[i] = (np.int64(dbits[c]) << 32) | cand[c]
            _bucket_head(keys, bkt, n_keep, kr, count, tmp, head)
            for c in range(k):
                out_i[q, c] = head[c] & 0xFFFFFFFF
                obits[q, c] = np.int32(head[c] >> 32)
            if kr > k:
                tbits[q] = np.int32(head[k] >> 32)
                last_d = float(tail_d[q])
            else:
                last_d = float(out_d[q, k - 1])
            prev = q
            prev_dk = np.sqrt(last_d)
            if own_hi > own_lo:
                own_dk[own_lo + t - ustart[u]] = prev_dk
            # distance from q to the outside of the cells searched, in float64
            g = min(float(q0) - lo0, lo0 + size - float(q0), float(q1) - lo1,
                    lo1 + size - float(q1), float(q2) - lo2, lo2 + size - float(q2))
            reach = ring * size + max(g, 0.0)
            ok[q] = last_d < reach * reach * (1.0 - 1e-5)


@njit(**_JIT)
def _bucket_head(keys, bkt, n, kr, count, tmp, head):
    """``head[:kr]`` = the ``kr`` smallest of the distinct ``keys[:n]``, ascending, where
    ``bkt[:n]`` (in 0..n-1) is non-decreasing in the key: a counting sort by bucket up to
    the bucket that holds the kr-th key, then an insertion sort within each bucket."""
    for b in range(n + 1):
        count[b] = 0
    for c in range(n):
        count[bkt[c] + 1] += 1
    last = n - 1
    for b in range(n):  # prefix sums as far as the bucket where kr is reached
        count[b + 1] += count[b]
        if count[b + 1] >= kr:
            last = b
            break
    for c in range(n):  # count[b]: next free slot of bucket b (b <= last)
        b = bkt[c]
        if b <= last:
            tmp[count[b]] = keys[c]
            count[b] += 1
    lo = 0
    for b in range(last + 1):  # count[b]: end of bucket b
        hi = count[b]
        for i in range(lo + 1, hi):
            v = tmp[i]
            j = i - 1
            while j >= lo and tmp[j] > v:
                tmp[j + 1] = tmp[j]
                j -= 1
            tmp[j + 1] = v
        lo = hi
    for c in range(kr):
        head[c] = tmp[c]


@njit(**_JIT, aot="f8[::1](f4[:, ::1], i8[::1], i8)")
def kth_sqdist(p32, rows, k):
    """(len(rows),) float64: squared distance (summed in float32) from each of ``rows`` to
    its k-th nearest point (itself first), by brute force: the k-th smallest of all, taken
    among those within four times the previous row's answer when at least k are."""
    n = len(p32)
    out = np.empty(len(rows))
    d = np.empty(n)
    near = np.empty(n)
    limit = np.inf  # four times the previous row's answer: the k-th is within it if k are
    for r in range(len(rows)):
        q = rows[r]
        m = 0
        for j in range(n):
            e0 = float(p32[q, 0]) - float(p32[j, 0])
            e1 = float(p32[q, 1]) - float(p32[j, 1])
            e2 = float(p32[q, 2]) - float(p32[j, 2])
            v = e0 * e0 + e1 * e1 + e2 * e2
            d[j] = v
            near[m] = v
            m += v <= limit
        if m >= k:  # the k smallest are all among those within the limit
            out[r] = np.partition(near[:m], k - 1)[k - 1]
        else:
            out[r] = np.partition(d, k - 1)[k - 1]
        limit = 4.0 * out[r]
    return out


@njit(**_JIT, aot="i8[:, ::1](f4[:, ::1], i8[::1], i8)")
def knn_rows_brute(p32, rows, k):
    """(len(rows), k) indices of the k nearest points of each of ``rows``, by brute force,
    ranked by the float64 squared distance ``((0 + dx²) + dy²) + dz²`` of the float64
    coordinates (cKDTree's, over ``p32`` widened to float64), equal distances in index
    order; 1 <= k <= n."""
    n = len(p32)
    out = np.empty((len(rows), k), np.int64)
    d = np.empty(n)
    cand = np.empty(n, np.int64)
    for r in range(len(rows)):
        q = rows[r]
        # np.float64(): numba's float() of a float32 stays float32
        x, y, z = np.float64(p32[q, 0]), np.float64(p32[q, 1]), np.float64(p32[q, 2])
        for j in range(n):
            dx = x - np.float64(p32[j, 0])
            dy = y - np.float64(p32[j, 1])
            dz = z - np.float64(p32[j, 2])
            s = 0.0 + dx * dx
            s = s + dy * dy
            d[j] = s + dz * dz
        kth = np.partition(d, k - 1)[k - 1]
        m = 0
        for j in range(n):  # the nearer ones, then the lowest-index ones at the k-th value
            if d[j] < kth:
                cand[m] = j
                m += 1
        for j in range(n):
            if m == k:
                break
            if d[j] == kth:
                cand[m] = j
                m += 1
        sel = cand[:k]
        o = np.argsort(d[sel], kind="mergesort")  # stable: equal distances in index order
        for t in range(k):
            out[r, t] = sel[o[t]]
    return out


@njit(**_JIT, aot="i8[::1](i8, i8[::1], i8[::1])")
def connected_components(n, rows, cols):
    """(n,) component label of each node of the undirected graph with edges rows[i]-cols[i],
    components numbered in the order of their lowest node, as
    ``scipy.sparse.csgraph.connected_components(..., directed=False)`` numbers them
    (union-find with path halving)."""
    parent = np.arange(n)
    for e in range(len(rows)):
        a, b = rows[e], cols[e]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a < b:
            parent[b] = a
        elif b < a:
            parent[a] = b
    label = np.full(n, -1, np.int64)
    m = 0
    for v in range(n):  # roots are the lowest nodes of their components: met first
        r = v
        while parent[r] != r:
            r = parent[r]
        if label[r] < 0:
            label[r] = m
            m += 1
        label[v] = label[r]
    return label


@njit(**_JIT)
def _plane_split_pass(p, vind, left, right, cutfeat, cutval, inclusive):
    """One pass of FLANN's planeSplit over ``vind[left..right]``: the points below
    ``cutval`` on ``cutfeat`` (at or below it when ``inclusive``) swapped to the front, from
    both ends inwards as FLANN swaps them; returns the index of the first other point."""
    while True:
        while left <= right and (p[vind[left], cutfeat] < cutval
                                 or (inclusive and p[vind[left], cutfeat] == cutval)):
            left += 1
        while left <= right and (p[vind[right], cutfeat] > cutval
                                 or (not inclusive and p[vind[right], cutfeat] == cutval)):
            right -= 1
        if left > right:
            return left
        tv = vind[left]
        vind[left] = vind[right]
        vind[right] = tv
        left += 1
        right -= 1


@njit(**_JIT, aot="Tuple((i8[::1], i8[::1], i8[::1], i8[::1], i8[::1], i8[::1], f4[::1], "
                    "f4[::1]))(f4[:, ::1], i8)")
def flann_tree_arrays(p, leaf_max_size):
    """FLANN 1.9's ``KDTreeSingleIndex`` over (n, 3) float32 points ``p``, as
    :func:`surfcli.rus.flann_ties.flann_tree` builds it (node ids level by level, child1s of
    a level before its child2s; ``middleSplit`` and ``planeSplit`` in float32), by FLANN's
    own sequential loops. Returns (position, leaf, parent, side, depth, divfeat, divlow,
    divhigh) of :class:`surfcli.rus.flann_ties.FlannTree`."""
    n = p.shape[0]
    half2 = np.float32(2.0)
    vind = np.arange(n)
    leaf_of = np.zeros(n, np.int64)
    cap = 2 * n + 2
    parent = np.full(cap, -1, np.int64)
    side = np.zeros(cap, np.int64)
    depth = np.zeros(cap, np.int64)
    divfeat = np.full(cap, -1, np.int64)
    divlow = np.zeros(cap, np.float32)
    divhigh = np.zeros(cap, np.float32)
    ids = np.zeros(1, np.int64)
    start = np.zeros(1, np.int64)
    end = np.full(1, n, np.int64)
    lo = np.empty((1, 3), np.float32)
    hi = np.empty((1, 3), np.float32)
    for d in range(3):
        lo[0, d] = p[0, d]
        hi[0, d] = p[0, d]
        for i in range(n):
            lo[0, d] = min(lo[0, d], p[i, d])
            hi[0, d] = max(hi[0, d], p[i, d])
    next_id = 1
    level = 0
    mn = np.empty(3, np.float32)
    mx = np.empty(3, np.float32)
    while len(ids) > 0:
        m_all = len(ids)
        m = 0
        for a in range(m_all):
            if end[a] - start[a] > leaf_max_size:
                m += 1
        n_ids = np.empty(2 * m, np.int64)
        n_start = np.empty(2 * m, np.int64)
        n_end = np.empty(2 * m, np.int64)
        n_lo = np.empty((2 * m, 3), np.float32)
        n_hi = np.empty((2 * m, 3), np.float32)
        s = 0
        for a in range(m_all):
            node = ids[a]
            b0, b1 = start[a], end[a]
            count = b1 - b0
            if count <= leaf_max_size:
                for t in range(b0, b1):
                    leaf_of[vind[t]] = node
                continue
            for d in range(3):
                mn[d] = p[vind[b0], d]
                mx[d] = p[vind[b0], d]
            for t in range(b0 + 1, b1):
                for d in range(3):
                    v = p[vind[t], d]
                    if v < mn[d]:
                        mn[d] = v
                    if v > mx[d]:
                        mx[d] = v
            # middleSplit: the widest box side, at the middle of the points' extent on it,
            # unless another dimension's extent is wider (checked in dimension order)
            k0 = 0
            for d in range(1, 3):
                if hi[a, d] - lo[a, d] > hi[a, k0] - lo[a, k0]:
                    k0 = d
            cutfeat = k0
            cutval = np.float32((mn[k0] + mx[k0]) / half2)
            max_span = np.float32(mx[k0] - mn[k0])
            for d in range(3):
                ex = np.float32(mx[d] - mn[d])
                if d != k0 and np.float32(hi[a, d] - lo[a, d]) > max_span and ex > max_span:
                    max_span = ex
                    cutfeat = d
                    cutval = np.float32((mn[d] + mx[d]) / half2)
            # planeSplit: x < cutval to the left, then x <= cutval after them
            left = _plane_split_pass(p, vind, b0, b1 - 1, cutfeat, cutval, False)
            lim1 = left - b0
            lim2 = _plane_split_pass(p, vind, left, b1 - 1, cutfeat, cutval, True) - b0
            half = count // 2
            if lim1 > half:
                idx = lim1
            elif lim2 < half:
                idx = lim2
            else:
                idx = half
            low = p[vind[b0], cutfeat]
            for t in range(b0 + 1, b0 + idx):
                low = max(low, p[vind[t], cutfeat])
            high = p[vind[b0 + idx], cutfeat]
            for t in range(b0 + idx + 1, b1):
                high = min(high, p[vind[t], cutfeat])
            divfeat[node] = cutfeat
            divlow[node] = low
            divhigh[node] = high
            for c in range(2):
                j = s + c * m
                cid = next_id + s + c * m
                n_ids[j] = cid
                parent[cid] = node
                side[cid] = c
                depth[cid] = level + 1
                for d in range(3):
                    n_lo[j, d] = lo[a, d]
                    n_hi[j, d] = hi[a, d]
            n_hi[s, cutfeat] = cutval
            n_lo[s + m, cutfeat] = cutval
            n_start[s], n_end[s] = b0, b0 + idx
            n_start[s + m], n_end[s + m] = b0 + idx, b1
            s += 1
        next_id += 2 * m
        ids, start, end, lo, hi = n_ids, n_start, n_end, n_lo, n_hi
        level += 1
    position = np.empty(n, np.int64)
    for i in range(n):
        position[vind[i]] = i
    return (position, leaf_of, parent[:next_id].copy(), side[:next_id].copy(),
            depth[:next_id].copy(), divfeat[:next_id].copy(), divlow[:next_id].copy(),
            divhigh[:next_id].copy())
