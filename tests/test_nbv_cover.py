"""Greedy set cover and 1-swap local search (surfcli/nbv/cover.py): known answers on a set
cover instance where greedy is suboptimal, the ceiling with a fixed first view, and the
exact oracle with a fixed view (the bench's ``_ceiling_case`` construction)."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest


def _trap():
    """12 samples; view 0 sees 0-5, view 1 sees 6-11, view 2 sees 2-9 (8, the largest).
    Greedy takes 2, then 0 or 1 (adds 2): 10 of 12; the optimum is {0, 1}: all 12."""
    M = np.zeros((3, 12), bool)
    M[0, :6] = M[1, 6:] = M[2, 2:10] = True
    return M


def test_greedy_is_suboptimal_and_the_swap_finds_the_optimum():
    from surfcli.nbv.cover import covered_weight, greedy_cover, joint_cover, swap_search

    M = _trap()
    g = greedy_cover(M, 2)
    assert g[0] == 2 and covered_weight(M, g) == 10
    s, got = joint_cover(M, 2)
    assert sorted(s.tolist()) == [0, 1] and got == 12
    assert sorted(swap_search(M, [2, 0]).tolist()) == [0, 1]
    # k = 1: greedy is optimal and no swap changes it
    assert joint_cover(M, 1)[0].tolist() == [2]
    # weights: with samples 6-11 weighted 0, view 0 alone sees all that counts (6)
    w = np.r_[np.ones(6), np.zeros(6)]
    assert joint_cover(M, 1, w)[0].tolist() == [0] and joint_cover(M, 1, w)[1] == 6


def test_fixed_first_view_ceiling():
    """With view 2 kept (covered), one more view adds at most 2 (ceiling 10 of 12); with
    view 0 kept, view 1 adds the other 6 (12)."""
    from surfcli.nbv.cover import greedy_cover, joint_cover

    M = _trap()
    s, got = joint_cover(M, 1, covered=M[2])
    assert got == 2 and s[0] in (0, 1)
    s, got = joint_cover(M, 1, covered=M[0])
    assert s.tolist() == [1] and got == 6
    # nothing left to gain: greedy stops early
    assert len(greedy_cover(M, 2, covered=M[0] | M[1])) == 0


def _brute(M, k, fixed=None):
    best = 0
    for S in combinations(range(len(M)), k):
        if fixed is not None and fixed not in S:
            continue
        best = max(best, int(M[list(S)].any(axis=0).sum()))
    return best


def test_exact_with_a_fixed_view_by_weights_matches_enumeration():
    """The bench's fixed-first oracle (``max_coverage_exact`` on the samples the kept view
    does not see, k - 1 views) equals the enumeration over the k-sets that hold it; greedy +
    swap is never above it and greedy never above greedy + swap."""
    from surfcli.nbv.cover import covered_weight, greedy_cover, joint_cover
    from surfcli.nbv.evaluation import max_coverage_exact

    rng = np.random.default_rng(3)
    M = rng.random((9, 40)) < 0.25
    seen = M.any(axis=0)
    for k in (2, 3, 4):
        ex = max_coverage_exact(M, k, time_limit_s=20)
        assert ex.optimal and round(ex.share * seen.sum()) == _brute(M, k)
        for f in (0, 5):
            rest = (seen & ~M[f]).astype(float)
            exf = max_coverage_exact(M, k - 1, weights=rest, time_limit_s=20)
            got = int((M[f] | M[exf.views].any(axis=0)).sum())
            assert exf.optimal and got == _brute(M, k, fixed=f)
            s, w = joint_cover(M, k - 1, covered=M[f])
            assert M[f].sum() + w <= got
            assert covered_weight(M, greedy_cover(M, k - 1, covered=M[f]), covered=M[f]) <= w


def test_bad_input():
    from surfcli.nbv.cover import greedy_cover, joint_cover

    with pytest.raises(ValueError, match="2-D"):
        greedy_cover(np.zeros(5, bool), 1)
    with pytest.raises(ValueError, match="non-negative integer"):
        greedy_cover(_trap(), -1)
    with pytest.raises(ValueError, match="weights"):
        joint_cover(_trap(), 1, np.ones(3))
    with pytest.raises(ValueError, match="covered"):
        joint_cover(_trap(), 1, covered=np.ones(3, bool))
