"""Is the optimised sweep worth its sweeps? The gain over the best constant height, with an
interval (not in the RUS paper; docs/optimize.md, "What the optimised sweep gains").

One sweep's Eq. 5 score is a noisy sample of its trajectory's quality (σ ≈ 0.01-0.03 on the
simulated leg), as large as the differences between good trajectories, and the optimiser's
in-loop best is the maximum of many noisy draws (the winner's curse). So after the loop:

1. **The best constant height**, chosen on noise the comparison does not use: candidate
   heights are the chosen trajectory's mean height, the constant sweeps the optimiser already
   ran (BO's initial heights, the constant grid) and ``GainConfig.grid`` heights spread over
   the range (each swept once on its own seed); the candidate with the highest mean score wins.
2. **Fresh noise**: the chosen trajectory and that constant are swept again on
   ``GainConfig.resweeps`` seeds not used anywhere else, the same seed for both (common random
   numbers: pairing removes whatever part of the noise the two sweeps share).
3. **The gain** is the mean paired difference, with a Student-t interval
   (``mean ± t(level, n-1) · sd / √n``). If the interval includes zero (or lies below it) a
   constant sweep at that height is as good (or better): the result says so and recommends
   it, since it costs no optimisation sweeps next time.

The CEM convergence check compares the mean score of the last round's agents with the
first round's (Welch's interval on the difference): a search distribution that moved to
better trajectories has a last-round mean clearly above the first's.

Every function takes the sweep as a callable (``sweep(coeffs_list, seeds) -> list of
evaluate_agent dicts``), so the statistics are tested on synthetic landscapes without
rendering a frame.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Callable, Sequence

import numpy as np

RESWEEP_BASE = 1_000_000
"""Fresh-noise seed j is ``SeedSequence([seed, RESWEEP_BASE + j])``, candidate k's selection
seed ``SeedSequence([seed, SELECT_BASE + k])``: two-element entropies, disjoint from the
loop's ``[seed, round, agent]``."""
SELECT_BASE = 2_000_000


@dataclass
class GainConfig:
    """The re-sweeps after the optimisation that measure its gain (``rus.gain``)."""

    resweeps: int = 3
    """Fresh-noise sweeps of the chosen trajectory and of the best constant height each
    (paired by seed); 0 skips the check. Each costs one sweep of robot time twice."""
    grid: int = 2
    """Constant heights spread over the range, each swept once on separate noise, as
    candidates for the best constant (besides the chosen trajectory's mean height and the
    constant sweeps already run); 0: none."""
    level: float = 0.95
    """Confidence level of the intervals."""

    def __post_init__(self) -> None:
        from surfcli.errors import InputError

        if self.resweeps < 0 or self.grid < 0:
            raise InputError("gain resweeps and grid must be >= 0")
        if not 0.5 <= self.level < 1:
            raise InputError(f"gain level must be in [0.5, 1), got {self.level}")


@dataclass
class Interval:
    """A mean with its two-sided interval (``method`` says how it was made)."""

    mean: float
    lo: float
    hi: float
    n: int
    sd: float
    method: str

    @property
    def includes_zero(self) -> bool:
        return not (self.lo > 0 or self.hi < 0)

    def to_dict(self) -> dict[str, Any]:
        return {k: (round(v, 6) if isinstance(v, float) and math.isfinite(v) else v)
                for k, v in asdict(self).items()}


def t_interval(x: Sequence[float], level: float = 0.95) -> Interval:
    """Student-t interval of the mean of ``x`` (finite values only; nan bounds for n < 2)."""
    from scipy import stats

    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    n = len(a)
    if n == 0:
        return Interval(float("nan"), float("nan"), float("nan"), 0, float("nan"), "t")
    m = float(a.mean())
    if n < 2:
        return Interval(m, float("nan"), float("nan"), 1, float("nan"), "t")
    sd = float(a.std(ddof=1))
    h = float(stats.t.ppf(0.5 + level / 2, n - 1)) * sd / math.sqrt(n)
    return Interval(m, m - h, m + h, n, sd, f"Student t, {n - 1} dof")


def paired_gain(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> Interval:
    """Mean of ``a - b`` over the pairs where both are finite, with its t interval (the
    paired-difference test)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        raise ValueError("paired samples must have the same length")
    d = a - b
    r = t_interval(d[np.isfinite(d)], level)
    r.method = f"paired differences, {r.method}"
    return r


def welch_interval(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> Interval:
    """Mean of ``a`` minus mean of ``b`` (independent samples), Welch's t interval."""
    from scipy import stats

    a = np.asarray(a, float)
    b = np.asarray(b, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if len(a) < 2 or len(b) < 2:
        m = float(a.mean() - b.mean()) if len(a) and len(b) else float("nan")
        return Interval(m, float("nan"), float("nan"), len(a) + len(b), float("nan"), "Welch t")
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    m = float(a.mean() - b.mean())
    if se == 0:
        return Interval(m, m, m, len(a) + len(b), 0.0, "Welch t")
    dof = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    h = float(stats.t.ppf(0.5 + level / 2, dof)) * se
    return Interval(m, m - h, m + h, len(a) + len(b), float(se), f"Welch t, {dof:.1f} dof")


def convergence_check(rows: list[dict[str, Any]], level: float = 0.95) -> dict[str, Any] | None:
    """Last round's mean score minus the first round's, with Welch's interval; ``moved`` is
    true when the interval lies above zero. None with fewer than two rounds."""
    rounds = sorted({r["round"] for r in rows})
    if len(rounds) < 2:
        return None

    def scores(e):
        return [r["score"] for r in rows if r["round"] == e and r["status"] == "ok"]

    first, last = scores(rounds[0]), scores(rounds[-1])
    d = welch_interval(last, first, level)
    return {"first_round_mean": float(np.mean(first)) if first else None,
            "last_round_mean": float(np.mean(last)) if last else None,
            "last_minus_first": d.to_dict(), "level": level,
            "moved": bool(d.lo > 0) if math.isfinite(d.lo) else None}


def _seed(seed: int, base: int, j: int) -> int:
    return int(np.random.SeedSequence([seed, base + j]).generate_state(1)[0])


def constant_candidates(rows: list[dict[str, Any]], chosen_mean_m: float,
                        height_range_m: tuple[float, float], grid: int) -> tuple[
                            list[float], dict[float, list[float]]]:
    """Candidate constant heights (m, rounded to 0.1 mm) and the scores the optimiser's own
    constant sweeps already have: (heights to sweep once more, {height: scores so far})."""
    lo, hi = height_range_m
    seen: dict[float, list[float]] = {}
    for r in rows:
        if r["status"] == "ok" and all(abs(r[f"a{i}"]) < 1e-12 for i in range(1, 5)):
            h = round(min(max(r["a0"], lo), hi), 4)
            seen.setdefault(h, []).append(float(r["score"]))
    new = [round(min(max(chosen_mean_m, lo), hi), 4)]
    new += [round(lo + (k + 0.5) / grid * (hi - lo), 4) for k in range(grid)]
    todo = [h for i, h in enumerate(new) if h not in seen and h not in new[:i]]
    return todo, seen


@dataclass
class GainReport:
    """What the re-sweeps found (``honest_gain``)."""

    verdict: str
    """``optimised`` (the gain's interval lies above zero), ``constant`` (it includes zero or
    lies below: a constant sweep is as good) or ``not_measured`` (``reason`` says why)."""
    reason: str
    constant_height_m: float | None = None
    """The best constant height (m above the subject's top)."""
    gain: Interval | None = None
    """Chosen minus best constant, paired over the fresh seeds."""
    chosen_fresh: list[float] | None = None
    constant_fresh: list[float] | None = None
    candidates: dict[float, float] | None = None
    """Candidate height -> mean selection score."""
    sweeps: int = 0
    """Sweeps the check ran (selection + fresh)."""
    robot_s: float = 0.0
    level: float = 0.95

    @property
    def recommend_constant(self) -> bool:
        return self.verdict == "constant"

    def message(self) -> str:
        if self.verdict == "not_measured":
            return f"gain over the best constant not measured: {self.reason}"
        g = self.gain
        ci = f"{g.mean:+.4f}, {self.level:.0%} CI [{g.lo:+.4f}, {g.hi:+.4f}] over {g.n} paired " \
             f"fresh sweeps"
        if self.verdict == "optimised":
            return (f"the optimised sweep beats the best constant height "
                    f"({self.constant_height_m:.3f} m) by {ci}")
        worse = "better" if g.hi < 0 else "as good"
        return (f"a constant sweep at {self.constant_height_m:.3f} m is {worse}: gain of the "
                f"optimised sweep {ci} (includes zero or below); recommended: the constant "
                f"sweep (no optimisation sweeps next time)")

    def to_dict(self) -> dict[str, Any]:
        return {"verdict": self.verdict, "reason": self.reason,
                "recommend": ("constant" if self.verdict == "constant" else
                              "optimised" if self.verdict == "optimised" else None),
                "constant_height_m": self.constant_height_m,
                "gain": None if self.gain is None else self.gain.to_dict(),
                "level": self.level,
                "chosen_fresh_scores": self.chosen_fresh,
                "constant_fresh_scores": self.constant_fresh,
                "candidates": None if self.candidates is None else
                [{"height_m": h, "mean_selection_score": s}
                 for h, s in sorted(self.candidates.items())],
                "sweeps": self.sweeps, "robot_s": round(self.robot_s, 2),
                "message": self.message(),
                "method": "best constant chosen on separate noise (its own sweeps or the "
                          "optimiser's), then both swept again on the same fresh seeds; "
                          "gain = mean paired difference, Student-t interval"}


Sweep = Callable[[list[np.ndarray], list[int]], list[dict[str, Any]]]


def honest_gain(rows: list[dict[str, Any]], chosen_coeffs: np.ndarray, chosen_mean_m: float,
                height_range_m: tuple[float, float], seed: int, config: GainConfig,
                sweep: Sweep, reachable: Callable[[np.ndarray], bool] = lambda c: True,
                optimizer: str = "") -> GainReport:
    """The optimised sweep's gain over the best constant height (module docstring).

    Parameters
    ----------
    rows : list of dict
        The optimiser's history (``OptimizeResult.rows``).
    chosen_coeffs : (5,) float
        The trajectory the optimiser chose.
    chosen_mean_m : float
        Its mean height, m (a candidate constant).
    sweep : callable
        ``sweep(coeffs_list, seeds)`` -> one ``evaluate_agent`` dict each (``status``,
        ``score``, ``robot_s`` optional).
    reachable : callable
        ``reachable(coeffs)``: whether a candidate constant sweep can be run.
    """
    lvl = config.level
    if config.resweeps == 0:
        return GainReport("not_measured", "re-sweeps switched off (resweeps = 0)", level=lvl)
    if optimizer == "constant":
        return GainReport("not_measured", "the optimiser's choice is itself a constant "
                          "height", level=lvl)
    chosen = np.asarray(chosen_coeffs, float)
    todo, seen = constant_candidates(rows, chosen_mean_m, height_range_m, config.grid)
    todo = [h for h in todo if reachable(np.array([h, 0, 0, 0, 0.0]))]
    sweeps, robot_s = 0, 0.0
    if todo:
        res = sweep([np.array([h, 0, 0, 0, 0.0]) for h in todo],
                    [_seed(seed, SELECT_BASE, k) for k in range(len(todo))])
        sweeps += len(res)
        for h, r in zip(todo, res):
            robot_s += float(r.get("robot_s", 0.0) or 0.0)
            if r.get("status") == "ok":
                seen.setdefault(h, []).append(float(r["score"]))
    cand = {h: float(np.mean(s)) for h, s in seen.items() if s}
    if not cand:
        return GainReport("not_measured", "no constant candidate could be swept", level=lvl,
                          sweeps=sweeps, robot_s=robot_s)
    h_best = max(cand, key=cand.get)
    n = config.resweeps
    seeds = [_seed(seed, RESWEEP_BASE, j) for j in range(n)]
    const = np.array([h_best, 0, 0, 0, 0.0])
    res = sweep([chosen] * n + [const] * n, seeds + seeds)
    sweeps += len(res)
    robot_s += sum(float(r.get("robot_s", 0.0) or 0.0) for r in res)
    sc = [float(r["score"]) if r.get("status") == "ok" else float("nan") for r in res]
    a, b = sc[:n], sc[n:]
    g = paired_gain(a, b, lvl)
    rep = GainReport("not_measured", "", constant_height_m=float(h_best), gain=g,
                     chosen_fresh=a, constant_fresh=b, candidates=cand, sweeps=sweeps,
                     robot_s=robot_s, level=lvl)
    if g.n < 2 or not math.isfinite(g.lo):
        rep.reason = f"{g.n} paired fresh sweeps scored (needs 2)"
        return rep
    rep.verdict = "optimised" if g.lo > 0 else "constant"
    rep.reason = "interval above zero" if g.lo > 0 else (
        "interval below zero" if g.hi < 0 else "interval includes zero")
    return rep
