"""Which of several equidistant neighbours PCL's k-nearest-neighbour search returns.

PCL's ``RegionGrowingRGB`` takes its neighbour lists from ``pcl::search::KdTree``, i.e. FLANN's
``KDTreeSingleIndex`` (leaf size 15, ``L2_Simple<float>``). Real sensor clouds hold many
points at exactly the same float32 distance from a query (stereo and Kinect depth is
quantised, pixels lie on a grid), and when such a tie straddles the k-th place, which points
are in the list depends on FLANN, not on geometry: its result set keeps, among equal
distances, the point it met first, and it meets points in the depth-first order of its
kd-tree (at each node the child on the query's side of the split first, within a leaf in
the tree's index order). On ``office1.pcd`` of PCL's test data this changes the 30-neighbour
set of 11 % of the points and the cluster count (161 instead of PCL's 160).

:func:`flann_tree` rebuilds FLANN 1.9's tree exactly (``divideTree`` / ``middleSplit`` /
``planeSplit`` of ``flann/algorithms/kdtree_single_index.h``, in float32), and
:func:`flann_visit_keys` gives, for (query, point) pairs, keys whose lexicographic order is
the order in which FLANN's search visits the points. Only the tree structure is emulated,
not the search: distances come from an exact kNN query, FLANN's visiting order only breaks
their ties.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEAF_MAX_SIZE = 15  # pcl::KdTreeFLANN: KDTreeSingleIndexParams(15)


@dataclass
class FlannTree:
    """FLANN's kd-tree over n points.

    Attributes
    ----------
    position : (n,) int64
        Place of each point in the tree's index permutation (``vind_``): leaves are
        contiguous ranges, child1's before child2's.
    leaf : (n,) int64
        Leaf node of each point.
    parent, side : (m,) int64
        Parent node (-1 for the root) and which child of it a node is (0: child1).
    depth : (m,) int64
    divfeat : (m,) int64
        Split dimension of internal nodes (-1 for leaves).
    divlow, divhigh : (m,) float32
        Highest coordinate of child1's points and lowest of child2's on ``divfeat``.
    """

    position: np.ndarray
    leaf: np.ndarray
    parent: np.ndarray
    side: np.ndarray
    depth: np.ndarray
    divfeat: np.ndarray
    divlow: np.ndarray
    divhigh: np.ndarray


def flann_tree(points32: np.ndarray, leaf_max_size: int = LEAF_MAX_SIZE,
               compiled: bool = True) -> FlannTree:
    """FLANN's ``KDTreeSingleIndex`` over (n, 3) float32 points (see module docstring).

    ``compiled``: FLANN's own sequential loops compiled
    (:func:`surfcli.rus.region_growing_jit.flann_tree_arrays`, about a sixth of the CPU);
    otherwise built level by level, all nodes of a depth split at once with segment-wise
    numpy operations (``reduceat`` over their contiguous index ranges), a few numpy calls
    per tree level, never per node or point. Both give the same tree."""
    p = np.ascontiguousarray(points32, dtype=np.float32)
    n = len(p)
    if compiled and n > 0:
        from surfcli.rus import region_growing_jit as jit

        return FlannTree(*jit.flann_tree_arrays(p, int(leaf_max_size)))
    vind = np.arange(n, dtype=np.int64)
    leaf_of = np.zeros(n, np.int64)
    parent, side, depth = [np.array([-1])], [np.array([0])], [np.array([0])]
    split_ids, split_feat, split_lo, split_hi = [], [], [], []
    # active nodes of the current level
    ids = np.array([0])
    start, end = np.array([0]), np.array([n])
    lo, hi = p.min(axis=0)[None].copy(), p.max(axis=0)[None].copy()
    next_id, level = 1, 0
    while ids.size:
        count = end - start
        leaf = count <= leaf_max_size
        if leaf.any():
            pos, seg = _concat_ranges(start[leaf], end[leaf])
            leaf_of[vind[pos]] = ids[leaf][seg]
        keep = ~leaf
        ids, start, end, lo, hi, count = (ids[keep], start[keep], end[keep], lo[keep],
                                          hi[keep], count[keep])
        if not ids.size:
            break
        m = len(ids)
        pos, seg = _concat_ranges(start, end)
        first = np.concatenate(([0], np.cumsum(count)[:-1]))
        pts = p[vind[pos]]
        mn = np.stack([np.minimum.reduceat(pts[:, d], first) for d in range(3)], axis=1)
        mx = np.stack([np.maximum.reduceat(pts[:, d], first) for d in range(3)], axis=1)
        ar = np.arange(m)
        # middleSplit: widest box side, split at the middle of the points' extent on it,
        # unless another dimension's exact extent is wider (checked in dimension order).
        span = hi - lo
        cutfeat = np.argmax(span, axis=1)
        k = cutfeat.copy()
        cutval = ((mn[ar, k] + mx[ar, k]) / np.float32(2)).astype(np.float32)
        max_span = (mx[ar, k] - mn[ar, k]).astype(np.float32)
        for d in range(3):
            ex = (mx[:, d] - mn[:, d]).astype(np.float32)
            sw = (k != d) & (span[:, d] > max_span) & (ex > max_span)
            max_span = np.where(sw, ex, max_span)
            cutfeat = np.where(sw, d, cutfeat)
            cutval = np.where(sw, (mn[:, d] + mx[:, d]) / np.float32(2), cutval).astype(np.float32)
        lp = pos - start[seg]
        cf, cv = cutfeat[seg], cutval[seg]
        # planeSplit, pass 1 (x < cutval) over the whole range, pass 2 (x <= cutval) after it
        x = pts[np.arange(len(pos)), cf]
        lim1 = np.bincount(seg, weights=x < cv, minlength=m).astype(np.int64)
        _hoare_swaps(vind, pos, seg, lp, x < cv, np.zeros(m, np.int64), lim1, count)
        x = p[vind[pos], cf]
        in2 = lp >= lim1[seg]
        c2 = np.bincount(seg[in2], weights=(x <= cv)[in2], minlength=m).astype(np.int64)
        _hoare_swaps(vind, pos, seg, lp, x <= cv, lim1, lim1 + c2, count)
        x = p[vind[pos], cf]
        lim2 = lim1 + c2
        half = count // 2
        idx = np.where(lim1 > half, lim1, np.where(lim2 < half, lim2, half))
        bounds = np.stack([first, first + idx], axis=1).ravel()
        split_ids.append(ids)
        split_feat.append(cutfeat)
        split_lo.append(np.maximum.reduceat(x, bounds)[0::2])
        split_hi.append(np.minimum.reduceat(x, bounds)[1::2])
        left_ids = next_id + ar
        right_ids = next_id + m + ar
        next_id += 2 * m
        parent += [ids, ids]
        side += [np.zeros(m, np.int64), np.ones(m, np.int64)]
        depth += [np.full(m, level + 1), np.full(m, level + 1)]
        hi_l = hi.copy()
        hi_l[ar, cutfeat] = cutval
        lo_r = lo.copy()
        lo_r[ar, cutfeat] = cutval
        order_ids = np.concatenate([left_ids, right_ids])
        ids = order_ids
        start, end = np.concatenate([start, start + idx]), np.concatenate([start + idx, end])
        lo, hi = np.concatenate([lo, lo_r]), np.concatenate([hi_l, hi])
        level += 1
    n_nodes = next_id
    par = np.empty(n_nodes, np.int64)
    sd = np.empty(n_nodes, np.int64)
    dp = np.empty(n_nodes, np.int64)
    # parent/side/depth were appended in the order the ids were created: 0, 1, 2, ...
    par[:] = np.concatenate(parent)
    sd[:] = np.concatenate(side)
    dp[:] = np.concatenate(depth)
    df = np.full(n_nodes, -1, np.int64)
    dlo = np.zeros(n_nodes, np.float32)
    dhi = np.zeros(n_nodes, np.float32)
    if split_ids:
        keys = np.concatenate(split_ids)
        df[keys] = np.concatenate(split_feat)
        dlo[keys] = np.concatenate(split_lo)
        dhi[keys] = np.concatenate(split_hi)
    position = np.empty(n, np.int64)
    position[vind] = np.arange(n)
    return FlannTree(position, leaf_of, par, sd, dp, df, dlo, dhi)


def _concat_ranges(start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions of all ranges [start, end) concatenated, and each one's range number."""
    lens = end - start
    seg = np.repeat(np.arange(len(lens)), lens)
    offs = np.concatenate(([0], np.cumsum(lens)[:-1]))
    return start[seg] + np.arange(int(lens.sum())) - offs[seg], seg


def _hoare_swaps(vind, pos, seg, lp, goes_left, lo, mid, count):
    """One ``planeSplit`` pass on every node's range [lo, count) (local positions) at once:
    the i-th element from the left that does not go left (before ``mid``) swaps with the
    i-th element from the right that does (from ``mid`` on), as the two-pointer loop does."""
    lo_e, mid_e = lo[seg], mid[seg]
    a = np.flatnonzero((lp >= lo_e) & (lp < mid_e) & ~goes_left)
    b = np.flatnonzero((lp >= mid_e) & goes_left)
    if a.size == 0:
        return
    b = b[np.lexsort((-lp[b], seg[b]))]  # from the right within each node
    va, vb = vind[pos[a]], vind[pos[b]]
    vind[pos[a]] = vb
    vind[pos[b]] = va


def flann_visit_keys(tree: FlannTree, points32: np.ndarray, query: np.ndarray,
                     cand: np.ndarray) -> list[np.ndarray]:
    """Keys, most significant first, whose lexicographic order (``np.lexsort(keys[::-1])``)
    is the order in which FLANN's search from point ``query[i]`` meets point ``cand[i]``.

    At each internal node FLANN first descends into child1 if ``(q - divlow) + (q -
    divhigh) < 0`` on the split dimension (float32), else child2; so along a point's leaf
    path, level by level, "the path goes to the child visited second" is the key; within a
    leaf, points are met in tree order (``position``)."""
    p = np.asarray(points32, dtype=np.float32)
    query = np.asarray(query, np.int64)
    node = tree.leaf[np.asarray(cand, np.int64)]
    max_depth = int(tree.depth.max()) if len(tree.depth) else 0
    bits = np.zeros((max_depth, len(node)), np.int8)
    active = tree.parent[node] >= 0
    while active.any():
        i = np.flatnonzero(active)
        nd = node[i]
        par = tree.parent[nd]
        f = tree.divfeat[par]
        val = p[query[i], f]
        second = ((val - tree.divlow[par]) + (val - tree.divhigh[par])) >= 0  # child2 first
        bits[tree.depth[par], i] = tree.side[nd] ^ second
        node[i] = par
        active[i] = tree.parent[par] >= 0
    return [bits[d] for d in range(max_depth)] + [tree.position[np.asarray(cand, np.int64)]]
