"""Maximum coverage with k views by greedy set cover and 1-swap local search, on a bool
(views, samples) visibility matrix: the heuristic counterpart of the exact MILP oracle in
``nbv/evaluation.py`` (``max_coverage_exact``), cheap enough to run inside the planning loop
on the predicted visibility (``gain.GainPlanner`` with ``GainConfig.joint``).

``covered`` (samples already seen by views that are fixed: the recordings made so far, or a
first view that is kept) never counts as gain; the chosen views are the k rows that add the
most weight to it.

1-swap local search: replace one chosen view by one unchosen view when that adds weight,
the best such swap first, until no swap adds any. Every swap strictly increases the covered
weight, so it ends; the result is a local optimum of the 1-swap neighbourhood, not
necessarily the exact optimum.
"""

from __future__ import annotations

import numpy as np


def _inputs(M, k, weights, covered):
    M = np.asarray(M, bool)
    if M.ndim != 2:
        raise ValueError(f"visibility matrix must be 2-D (views x samples), got shape "
                         f"{M.shape}")
    if int(k) != k or k < 0:
        raise ValueError(f"k must be a non-negative integer, got {k!r}")
    w = np.ones(M.shape[1]) if weights is None else np.asarray(weights, float)
    if w.shape != (M.shape[1],) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"weights must be finite, non-negative, one per sample "
                         f"({M.shape[1]})")
    c0 = np.zeros(M.shape[1], bool) if covered is None else np.asarray(covered, bool)
    if c0.shape != (M.shape[1],):
        raise ValueError(f"covered must have one entry per sample ({M.shape[1]})")
    # only what is not yet covered counts; samples no view sees never count
    live = (~c0) & M.any(axis=0) & (w > 0)
    return M[:, live].astype(np.float64), w[live], int(k)


def covered_weight(M: np.ndarray, views, weights: np.ndarray | None = None,
                   covered: np.ndarray | None = None) -> float:
    """Weight of the samples not in ``covered`` that the rows ``views`` of ``M`` see."""
    A, w, _ = _inputs(M, 0, weights, covered)
    v = np.asarray(views, int)
    return float(w[(A[v] > 0).any(axis=0)].sum()) if len(v) else 0.0


def greedy_cover(M: np.ndarray, k: int, weights: np.ndarray | None = None,
                 covered: np.ndarray | None = None) -> np.ndarray:
    """Indices (at most k, in the order taken) of the rows of ``M`` chosen by greedy set
    cover: each the row that adds the most weight; stops early when no row adds any."""
    A, w, k = _inputs(M, k, weights, covered)
    todo = w.copy()
    out: list[int] = []
    for _ in range(min(k, len(A))):
        g = A @ todo
        i = int(np.argmax(g))
        if g[i] <= 0:
            break
        out.append(i)
        todo[A[i] > 0] = 0.0
    return np.array(out, int)


def swap_search(M: np.ndarray, views, weights: np.ndarray | None = None,
                covered: np.ndarray | None = None, max_swaps: int = 1000) -> np.ndarray:
    """``views`` (indices into the rows of ``M``) improved by 1-swap local search (module
    docstring): the best improving swap of one chosen row for one unchosen row, repeated
    until none improves (or ``max_swaps``). Returns the indices (the kept ones in place,
    a swapped-in row where its predecessor was)."""
    A, w, _ = _inputs(M, 0, weights, covered)
    sel = [int(v) for v in np.asarray(views, int)]
    if not sel or len(sel) >= len(A):
        return np.array(sel, int)
    for _ in range(int(max_swaps)):
        S = np.array(sel)
        c = A[S].sum(axis=0)                       # chosen views seeing each sample
        w0 = w * (c == 0)
        w1 = w * (c == 1)
        loss = A[S] @ w1                           # (k,) weight only row i of S sees
        a = A @ w0                                 # (n,) what row j adds to the set
        B = (A[S] * w1) @ A.T                      # (k, n) of i's sole weight j also sees
        delta = a[None, :] + B - loss[:, None]
        delta[:, S] = -np.inf
        i, j = np.unravel_index(int(np.argmax(delta)), delta.shape)
        # integer-like weights: require a real gain, not rounding noise
        if not delta[i, j] > 1e-9 * max(1.0, float(w.sum())):
            break
        sel[i] = int(j)
    return np.array(sel, int)


def joint_cover(M: np.ndarray, k: int, weights: np.ndarray | None = None,
                covered: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """k rows of ``M`` chosen jointly: greedy set cover, then ``swap_search``. Returns the
    indices and the weight (outside ``covered``) they see."""
    g = greedy_cover(M, k, weights, covered)
    s = swap_search(M, g, weights, covered)
    return s, covered_weight(M, s, weights, covered)
