"""The 2-d convex hull exactly as ``scipy.spatial.ConvexHull(xy).vertices`` gives it (Qhull
2019.1 with scipy's options), without importing scipy.

Qhull returns the hull's vertices counter-clockwise, starting at the first vertex of the
first facet (edge) of its facet list, and which edge that is depends on the order in which
its quickhull added the points. ``localize.json`` records that vertex list, so the order is
replayed here step by step as Qhull runs it (``libqhull_r``: ``qh_maxsimplex``,
``qh_createsimplex``, ``qh_partitionall``, ``qh_furthestnext``, ``qh_nextfurthest``,
``qh_findhorizon``, ``qh_makenew_simplicial``, ``qh_partitionvisible`` with
``qh_findbest`` / ``qh_partitionpoint``, ``qh_deletevisible``): the same initial triangle,
the same facet list with Qhull's moves of facets to its end, the same outside sets in the
same order (the furthest point last), and the same float64 hyperplanes and distances
(``qh_sethyperplane_det``, ``qh_normalize2``, ``qh_distplane``), so the same point is added
at each step and the same edge heads the list at the end.

Qhull merges facets where a point lies within rounding error of an edge's line (collinear
points, duplicates of points being added, a nearly flat initial triangle); that machinery is
not replayed. Wherever a distance that decides a step is within ``1e-11`` of the coordinate
scale of zero (a margin far above Qhull's own thresholds, which are a few multiples of
``DBL_EPSILON`` times that scale), :func:`hull_vertices` returns None and the caller runs
Qhull itself. Exact duplicates of a hull vertex are inside every facet, as in Qhull.
The loop runs once per point Qhull adds (a few times the number of hull vertices); the
distances of each step are whole-array operations over the points concerned.
"""

from __future__ import annotations

import numpy as np

_TOL = 1e-11  # distances within _TOL * scale of zero: Qhull's merging decides; not replayed
_RATIO_MAXSIMPLEX = 1.0e-3  # qh_RATIOmaxsimplex (user_r.h)


class _Facet:
    """One edge of the hull, as Qhull's ``facetT``: ``verts`` (point indices, the newer
    vertex first), ``neighbors`` (neighbour i is opposite vertex i), hyperplane (unit
    outward normal ``n0``, ``n1`` and ``off``), outside set (point indices, the furthest
    last), list links and flags."""

    __slots__ = ("verts", "neighbors", "n0", "n1", "off", "outside", "fdist", "visible",
                 "new", "replace", "next", "prev", "visit")

    def __init__(self, verts):
        self.verts = verts
        self.neighbors = [None, None]
        self.outside = None
        self.fdist = -np.inf
        self.visible = False
        self.new = False
        self.replace = None
        self.next = self.prev = None
        self.visit = 0


class _Degenerate(Exception):
    """A step that Qhull resolves by merging facets (not replayed)."""


class _Hull:
    """Qhull's facet list (``facet_list`` ... sentinel ``tail``) and its cursors."""

    def __init__(self, xy: np.ndarray):
        self.x = np.ascontiguousarray(xy[:, 0])
        self.y = np.ascontiguousarray(xy[:, 1])
        scale = max(float(np.max(np.abs(xy))), float(np.max(np.ptp(xy, axis=0))))
        self.tol = _TOL * scale
        self.tail = _Facet(None)
        self.head = self.tail  # facet_list
        self.facet_next = self.tail
        self.newfacet_list = self.tail
        self.visible_list = self.tail
        self.visit_id = 0
        self.interior = None

    # -- qh_appendfacet, qh_removefacet, qh_prependfacet (poly_r.c) --------------------
    def append(self, f: _Facet) -> None:
        tail = self.tail
        if tail is self.newfacet_list:
            self.newfacet_list = f
            if tail is self.visible_list:
                self.visible_list = f
        if tail is self.facet_next:
            self.facet_next = f
        f.prev = tail.prev
        f.next = tail
        if tail.prev is not None:
            tail.prev.next = f
        else:
            self.head = f
        tail.prev = f

    def remove(self, f: _Facet) -> None:
        nxt, prev = f.next, f.prev
        if f is self.newfacet_list:
            self.newfacet_list = nxt
        if f is self.facet_next:
            self.facet_next = nxt
        if f is self.visible_list:
            self.visible_list = nxt
        if prev is not None:
            prev.next = nxt
            nxt.prev = prev
        else:
            self.head = nxt
            nxt.prev = None

    def prepend_to_next(self, f: _Facet) -> None:
        lst = self.facet_next
        prev = lst.prev
        f.prev = prev
        if prev is not None:
            prev.next = f
        lst.prev = f
        f.next = lst
        if self.head is lst:
            self.head = f
        self.facet_next = f

    # -- hyperplanes and distances (geom_r.c) -------------------------------------------
    def set_plane(self, f: _Facet) -> None:
        """``qh_sethyperplane_det`` for 2-d: normal (dY(1,0), dX(0,1)) / norm through the
        first vertex, oriented outward (away from Qhull's interior point)."""
        a, b = f.verts
        x0, y0, x1, y1 = self.x[a], self.y[a], self.x[b], self.y[b]
        r0, r1 = y1 - y0, x0 - x1
        norm = np.sqrt(r0 * r0 + r1 * r1)
        if not norm > 0:
            raise _Degenerate
        n0, n1 = r0 / norm, r1 / norm
        off = -(x0 * n0 + y0 * n1)
        cx, cy = self.interior
        dc = (off + cx * n0) + cy * n1
        if abs(dc) <= self.tol:
            raise _Degenerate
        if dc > 0:  # toporient the other way: the same numbers negated
            n0, n1, off = -n0, -n1, -off
        f.n0, f.n1, f.off = n0, n1, off

    def dist(self, f: _Facet, idx: np.ndarray) -> np.ndarray:
        """``qh_distplane``: (offset + x n0) + y n1 for the points ``idx``, checked to be
        clearly inside or outside; exact duplicates of the facet's vertices: -inf."""
        d = (f.off + self.x[idx] * f.n0) + self.y[idx] * f.n1
        near = np.abs(d) <= self.tol
        if near.any():
            a, b = f.verts
            dup = ((self.x[idx] == self.x[a]) & (self.y[idx] == self.y[a])) | \
                  ((self.x[idx] == self.x[b]) & (self.y[idx] == self.y[b]))
            if (near & ~dup).any():
                raise _Degenerate
            d = np.where(dup, -np.inf, d)
        return d

    def dist1(self, f: _Facet, i: int) -> float:
        return float(self.dist(f, np.array([i]))[0])


def _outside_order(d: np.ndarray) -> np.ndarray:
    """The order in which Qhull's outside set holds points that arrive in order with
    distances ``d`` (``qh_partitionall`` and ``qh_partitionpoint`` both): a point farther
    than every earlier one goes last, any other just before the last."""
    m = len(d)
    prev_max = np.concatenate(([-np.inf], np.maximum.accumulate(d)[:-1]))
    rec = np.flatnonzero(d > prev_max)  # the running furthest (the first point is one)
    key = np.arange(m, dtype=np.float64)
    key[rec[:-1]] = rec[1:] - 0.5  # a record waits at the end until the next record comes
    key[rec[-1]] = np.inf
    return np.argsort(key, kind="stable")


def hull_vertices(xy: np.ndarray) -> np.ndarray | None:
    """Indices of the convex hull's vertices of the (n, 2) float64 points ``xy``, in
    ``scipy.spatial.ConvexHull(xy).vertices`` order (counter-clockwise, from the vertex
    Qhull starts at), or None where Qhull would merge facets (module docstring)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 3 or not np.isfinite(xy).all():
        return None
    try:
        return _build(_Hull(xy))
    except _Degenerate:
        return None


def _build(h: _Hull) -> np.ndarray:
    x, y = h.x, h.y
    n = len(x)
    # qh_maxmin: the first points of least and greatest x, then y
    maxpoints = [int(np.argmin(x)), int(np.argmax(x)), int(np.argmin(y)), int(np.argmax(y))]
    maxwidth = max(float(x.max() - x.min()), float(y.max() - y.min()))
    # qh_maxsimplex: the least and greatest x among maxpoints, then the maxpoint of the
    # largest |det|
    minx = maxx = None
    mincoord, maxcoord = np.inf, -np.inf
    for p in maxpoints:
        if maxcoord < x[p]:
            maxcoord, maxx = x[p], p
        if mincoord > x[p]:
            mincoord, minx = x[p], p
    if minx == maxx or not maxcoord - mincoord > 0:
        raise _Degenerate
    simplex = [minx, maxx]
    maxdet, third = -1.0, None
    for p in maxpoints:
        if p in simplex or p == third:
            continue
        r0x, r0y = x[minx] - x[p], y[minx] - y[p]
        r1x, r1y = x[maxx] - x[p], y[maxx] - y[p]
        det = abs(r0x * r1y - r0y * r1x)
        if det > maxdet:
            maxdet, third = det, p
    targetdet = (maxcoord - mincoord) * maxwidth
    ratio = maxdet / targetdet if third is not None else 0.0
    if abs(ratio - _RATIO_MAXSIMPLEX) <= 1e-9 * _RATIO_MAXSIMPLEX:
        raise _Degenerate
    if ratio < _RATIO_MAXSIMPLEX:  # a thin triangle: Qhull searches all points in order
        cand = np.setdiff1d(np.arange(n), maxpoints + simplex)
        r0x, r0y = x[minx] - x[cand], y[minx] - y[cand]
        r1x, r1y = x[maxx] - x[cand], y[maxx] - y[cand]
        det = np.abs(r0x * r1y - r0y * r1x)
        mindet = 10 * _RATIO_MAXSIMPLEX * targetdet
        over = np.flatnonzero(det > max(maxdet, mindet))
        if over.size:  # the search stops at the first clearly non-flat triangle
            third, maxdet = int(cand[over[0]]), float(det[over[0]])
        elif det.size and det.max() > maxdet:
            j = int(np.argmax(det))
            third, maxdet = int(cand[j]), float(det[j])
    scale2 = (np.max(np.abs(x)) + np.max(np.abs(y))) ** 2
    if third is None or not maxdet > 1e-9 * scale2:
        raise _Degenerate  # a flat input, or Qhull's nearly-zero determinant
    # qh_initialvertices / qh_createsimplex: vertices newest first [third, maxx, minx];
    # facet i leaves out vertex i
    verts = [third, maxx, minx]
    h.interior = ((0.0 + x[third] + x[maxx] + x[minx]) / 3.0,
                  (0.0 + y[third] + y[maxx] + y[minx]) / 3.0)
    facets = [_Facet([v for j, v in enumerate(verts) if j != i]) for i in range(3)]
    for i, f in enumerate(facets):
        f.neighbors = [g for j, g in enumerate(facets) if j != i]
        h.append(f)
        h.set_plane(f)
    h.newfacet_list = h.visible_list = h.tail  # qh_resetlists
    # qh_partitionall: each point to the first facet it is outside of
    rest = np.setdiff1d(np.arange(n), verts)  # ascending, as Qhull's point set
    f = h.head
    while f is not h.tail:
        if rest.size:
            d = h.dist(f, rest)
            out = d > 0
            if out.any():
                pts, dd = rest[out], d[out]
                o = _outside_order(dd)
                f.outside, f.fdist = pts[o], float(dd.max())
            rest = rest[~out]
        f = f.next
    # qh_furthestnext: the facet with the furthest point of all goes first
    h.facet_next = h.head
    best, bestd = None, -np.inf
    f = h.head
    while f is not h.tail:
        if f.outside is not None and f.fdist > bestd:
            best, bestd = f, f.fdist
        f = f.next
    if best is not None:
        h.remove(best)
        h.prepend_to_next(best)
    # qh_buildhull
    while True:
        f = h.facet_next
        while f is not h.tail and (f.outside is None or f.outside.size == 0):
            f.outside = None
            h.facet_next = f = f.next
        if f is h.tail:
            break
        p = int(f.outside[-1])
        f.outside = f.outside[:-1]
        _add_point(h, p, f)
    return _ccw_from_head(h)


def _add_point(h: _Hull, p: int, facet: _Facet) -> None:
    """``qh_addpoint`` without merges: horizon, cone of two new edges, partition of the
    visible edges' outside points, deletion of the visible edges."""
    # qh_findhorizon: visible facets move to the end of the list, in search order
    h.remove(facet)
    h.append(facet)
    h.visible_list = facet
    facet.visible = True
    facet.replace = None
    h.visit_id += 1
    vis = facet
    while vis is not h.tail and vis.visible:
        vis.visit = h.visit_id
        for nb in vis.neighbors:
            if nb.visit == h.visit_id:
                continue
            nb.visit = h.visit_id
            if h.dist1(nb, p) > 0:
                h.remove(nb)
                h.append(nb)
                nb.visible = True
                nb.replace = None
        vis = vis.next
    # qh_makenewfacets / qh_makenew_simplicial: one new facet per (visible, horizon) pair
    h.newfacet_list = h.tail
    newest = None
    made = []
    vis = h.visible_list
    while vis is not h.tail and vis.visible:
        for i, nb in enumerate(vis.neighbors):
            if nb.visible:
                continue
            shared = vis.verts[1 - i]
            nf = _Facet([p, shared])
            skip = nb.neighbors.index(vis)
            nf.neighbors = [nb, None]
            nb.neighbors[skip] = nf
            nf.new = True
            h.append(nf)
            h.set_plane(nf)
            made.append(nf)
            newest = nf
        if newest is not None:
            vis.replace = newest
        vis = vis.next
    if len(made) != 2:
        raise _Degenerate
    made[0].neighbors[1], made[1].neighbors[1] = made[1], made[0]
    # qh_premerge finds nothing to merge where every corner of a new facet is clearly convex
    for nf in made:
        for nb in nf.neighbors:
            other = [v for v in nb.verts if v not in nf.verts]
            mine = [v for v in nf.verts if v not in nb.verts]
            if len(other) != 1 or len(mine) != 1 or not h.dist1(nf, other[0]) < 0 \
                    or not h.dist1(nb, mine[0]) < 0:
                raise _Degenerate
    # qh_partitionvisible: each visible facet's outside points, in set order, to its
    # replacement if outside it, else to the other new facet if outside that (qh_findbest)
    arrivals = {id(nf): ([], []) for nf in made}
    vis = h.visible_list
    while vis is not h.tail and vis.visible:
        if vis.outside is not None and vis.outside.size:
            start = vis.replace
            while start is not None and start.visible:
                start = start.replace
            if start is None:
                start = h.newfacet_list
            other = made[1] if start is made[0] else made[0]
            pts = vis.outside
            d_s = h.dist(start, pts)
            d_o = h.dist(other, pts)
            to_s = d_s > 0
            to_o = ~to_s & (d_o > 0)
            for nf, m, dd in ((start, to_s, d_s), (other, to_o, d_o)):
                if m.any():
                    arrivals[id(nf)][0].append(pts[m])
                    arrivals[id(nf)][1].append(dd[m])
            # qh_partitionpoint: a new facet's first outside point makes qh.facet_next go
            # back to the first new facet if it stands on a new facet
            for nf, m in ((start, to_s), (other, to_o)):
                if m.any() and nf.outside is None and h.facet_next is not nf \
                        and h.facet_next.new:
                    h.facet_next = h.newfacet_list
                if m.any() and nf.outside is None:
                    nf.outside = np.zeros(0, np.int64)  # no longer empty for the test above
        vis.outside = None
        vis = vis.next
    for nf in made:
        pts_l, d_l = arrivals[id(nf)]
        if pts_l:
            pts, dd = np.concatenate(pts_l), np.concatenate(d_l)
            o = _outside_order(dd)
            nf.outside, nf.fdist = pts[o], float(dd.max())
        else:
            nf.outside = None
    # qh_deletevisible, qh_resetlists
    vis = h.visible_list
    while vis is not h.tail and vis.visible:
        nxt = vis.next
        h.remove(vis)
        vis = nxt
    for nf in made:
        nf.new = False
    h.visible_list = h.newfacet_list = h.tail


def _ccw_from_head(h: _Hull) -> np.ndarray:
    """The vertices counter-clockwise from the first vertex of the first facet (scipy's
    walk of the 2-d facets)."""
    succ = {}
    f = h.head
    while f is not h.tail:
        a, b = f.verts
        # counter-clockwise, the outward normal is on the right of the edge's direction
        ccw = f.n0 * (h.y[b] - h.y[a]) - f.n1 * (h.x[b] - h.x[a]) > 0
        t, hd = (a, b) if ccw else (b, a)
        if t in succ:
            raise _Degenerate
        succ[t] = hd
        f = f.next
    a, b = h.head.verts
    ccw = h.head.n0 * (h.y[b] - h.y[a]) - h.head.n1 * (h.x[b] - h.x[a]) > 0
    start = a if ccw else b
    out = [start]
    v = succ[start]
    while v != start:
        out.append(v)
        v = succ[v]
        if len(out) > len(succ):
            raise _Degenerate
    if len(out) != len(succ):
        raise _Degenerate
    return np.array(out, dtype=np.intp)
