"""The replay optimiser: Eq. 6's coefficients in at most 10 robot sweeps, by evaluating most
candidate trajectories on frames the arm has already recorded.

Beyond the paper (its CEM spends 70 sweeps). What the problem offers, and how it is used:

1. **A prior from the sensor's range** (initial design): the first ``n_init`` sweeps are
   constant heights spread evenly over the height range, whose bottom is the sensor's minimum
   range (``optimize.default_height_range``). The score depends mostly on the height (Table I),
   so these sweeps measure the main effect, and together they form a *height lattice* along
   the path: a recorded frame at every path position for each of ``n_init`` heights.
2. **Replay of earlier sweeps' frames**: every sweep of the same path has its poses at the same
   path positions (``plan_sweep``: n depends on the path and the step only). A candidate
   trajectory is evaluated without moving the arm by composing, at each path position, the
   recorded frame whose height is nearest to the candidate's there (its own, true pose, so the
   composite's geometry is exact). The approximation: that frame was seen from the lattice
   height, not the candidate's (up to half the lattice spacing away: a different footprint,
   density and depth noise). Its size is measured (``bench/sweeps10_study.py``: replayed
   against really swept scores of the same trajectories). Every real sweep joins the bank, so
   later replays have more heights to draw from.
3. **Multi-fidelity**: the search over candidates runs on low-fidelity replays (every
   ``low_every``-th back-projected sample of each frame: a quarter of the work of the
   composite, the clustering and Eq. 5), and only its ``top_full`` best are replayed at full
   fidelity to choose what the arm sweeps.

Each search is a small CEM (``virtual_agents`` × ``virtual_epochs``) seeded at the leader so
far; its best full-fidelity candidates not yet swept are swept (``batch`` a round). The last
``confirm`` sweeps re-measure the leaders, and the trajectory kept is the swept one with the
highest GP posterior mean (``optimizer_bo.GP`` over the real sweeps, as noise-aware BO): one
sweep's score is a noisy sample of its trajectory's quality, and the highest observed score is
mostly the luckiest sweep. Switches for the ablation: ``replay = False`` (no replayed
evaluations: the rounds after the lattice are BO's expected improvement instead) and
``low_every = 1`` (every replay at full fidelity).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np

from surfcli.rus.cem import CEM, CEMConfig
from surfcli.rus.optimizer_bo import GP, BayesOpt, BOConfig, RealSweeps


@dataclass
class ReplayConfig:
    """Replay-optimiser settings (not in the paper; module docstring)."""

    budget: int = 10
    """Robot sweeps in total."""
    n_init: int = 4
    """Constant-height sweeps spread over the range: the prior and the first height lattice."""
    batch: int = 2
    """Sweeps chosen per round after the lattice (parallel simulation workers; 1 on a robot
    gives the same sweep count)."""
    confirm: int = 2
    """The last sweeps re-measure the swept trajectories with the highest GP posterior mean."""
    replay: bool = True
    """Evaluate candidates on replayed frames; False: expected improvement on the real sweeps
    only (BO), for the ablation."""
    virtual_agents: int = 10
    """Candidates per epoch of each replayed search."""
    virtual_epochs: int = 3
    """Epochs of each replayed search."""
    low_every: int = 4
    """Low fidelity: every n-th back-projected sample of each replayed frame (1: full)."""
    top_full: int = 3
    """Best low-fidelity candidates replayed again at full fidelity."""

    def __post_init__(self) -> None:
        from surfcli.errors import InputError

        if not (1 <= self.n_init <= self.budget and self.batch >= 1 and self.confirm >= 0
                and self.virtual_agents >= 2 and self.virtual_epochs >= 1
                and self.low_every >= 1 and self.top_full >= 1):
            raise InputError("replay optimiser: need 1 <= init <= budget, batch >= 1, "
                             "confirm >= 0, >= 2 agents, >= 1 epoch, low_every >= 1")

    def to_dict(self) -> dict:
        return asdict(self)


class FrameBank:
    """Back-projected frames of the real sweeps, by path position and camera height."""

    def __init__(self):
        self.entries: list[tuple[int, float, np.ndarray, np.ndarray | None]] = []

    def add(self, heights_m: np.ndarray, frames: list[tuple[np.ndarray, Any]]) -> None:
        """One swept trajectory: its planned heights (one per path position) and each
        position's (points, colours)."""
        if len(frames) != len(heights_m):  # a frame lost: positions no longer line up
            return
        for i, (h, (p, c)) in enumerate(zip(heights_m, frames)):
            self.entries.append((i, float(h), p, c))

    def pick(self, heights_m: np.ndarray) -> tuple[int, ...] | None:
        """Per path position the entry whose height is nearest (the earliest on ties); None
        when a position has no frame."""
        pos = np.array([e[0] for e in self.entries])
        hs = np.array([e[1] for e in self.entries])
        out = []
        for i, h in enumerate(heights_m):
            idx = np.flatnonzero(pos == i)
            if not len(idx):
                return None
            out.append(int(idx[np.argmin(np.abs(hs[idx] - h))]))
        return tuple(out)

    def frames(self, key: tuple[int, ...], every: int) -> list[tuple[np.ndarray, Any]]:
        return [(self.entries[j][2][::every],
                 None if self.entries[j][3] is None else self.entries[j][3][::every])
                for j in key]

    def height_error(self, key: tuple[int, ...], heights_m: np.ndarray) -> float:
        """Largest |replayed frame's height - the candidate's| over the path, m."""
        return float(np.max(np.abs(np.array([self.entries[j][1] for j in key]) - heights_m)))


class ReplayOpt(RealSweeps):
    """Ask/tell over the coefficient box ``lo`` .. ``hi`` (both (5,)) with replayed
    candidate evaluations (module docstring).

    ``plan(x) -> heights (n,)`` gives a candidate's planned heights; ``evaluate(jobs)``
    scores replayed composites, ``jobs`` a list of per-frame (points, colours) lists, and
    returns one score per job (nan for a failed one). The caller sets both, and hands each
    real sweep's frames to ``add_frames`` before ``tell``."""

    name = "replay"
    wants_frames = True

    def __init__(self, lo, hi, config: ReplayConfig = ReplayConfig(), seed: int = 0,
                 init_x=None):
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.config = config
        self.seed = int(seed)
        self.X: list[np.ndarray] = []
        self.y: list[float] = []
        self.round = 0
        self.init = [np.asarray(v, float) for v in (init_x or [])]
        self.bank = FrameBank()
        self.plan: Callable[[np.ndarray], np.ndarray] | None = None
        self.evaluate: Callable[[list], list[float]] | None = None
        self.virtual: list[dict[str, Any]] = []  # every replayed evaluation (the record)
        self._cache: dict[tuple, float] = {}
        self.converged_at = None
        # the same GP, incumbent and confirmation rule as noise-aware BO
        self._bo = BayesOpt(lo, hi, BOConfig(budget=config.budget, n_init=config.n_init,
                                             batch=config.batch, confirm=config.confirm),
                            seed=seed, init_x=init_x)

    def add_frames(self, x: np.ndarray, frames) -> None:
        if frames:
            self.bank.add(self.plan(x), frames)

    # -- replayed evaluations ----------------------------------------------------------

    def _replayed(self, X: np.ndarray, every: int, search: int, epoch: int) -> np.ndarray:
        keys = [self.bank.pick(self.plan(x)) for x in X]
        todo = sorted({(k, every) for k in keys if k is not None and (k, every)
                       not in self._cache})
        if todo:
            scores = self.evaluate([self.bank.frames(k, ev) for k, ev in todo])
            for t, s in zip(todo, scores):
                self._cache[t] = float(s)
        out = np.array([np.nan if k is None else self._cache[(k, every)] for k in keys])
        for x, k, s in zip(X, keys, out):
            self.virtual.append({"search": search, "epoch": epoch, "fidelity":
                                 "low" if every > 1 else "full", "coeffs": x.tolist(),
                                 "score": float(s), "height_error_m": None if k is None else
                                 self.bank.height_error(k, self.plan(x))})
        return out

    def _search(self, q: int) -> np.ndarray:
        """``q`` candidates to sweep: a CEM on low-fidelity replays seeded at the leader, its
        best distinct candidates replayed at full fidelity, the best not yet swept first."""
        c = self.config
        search = self.round
        U, y, ok = self._bo._data()
        pm = self._bo.posterior_mean()
        lead = self.X[int(np.nanargmax(np.where(ok, pm, np.nan)))] if ok.sum() >= 2 else \
            self.X[int(np.nanargmax(self.y))]
        w = self.hi[0] - self.lo[0]
        cem = CEM(np.asarray(lead, float), np.full(5, 0.25 * w),
                  CEMConfig(n_agents=c.virtual_agents, n_best=min(3, c.virtual_agents),
                            n_epochs=c.virtual_epochs), seed=self.seed * 1000 + search,
                  std_floor=0.01 * w)
        seen_x, seen_s = [], []
        while not cem.done:
            Xc = np.clip(cem.ask(), self.lo, self.hi)
            s = self._replayed(Xc, c.low_every, search, cem.epoch)
            cem.tell(Xc, s)
            seen_x += list(Xc)
            seen_s += list(s)
        seen_s = np.asarray(seen_s)
        order = np.argsort(np.where(np.isfinite(seen_s), -seen_s, np.inf), kind="stable")
        top, keys = [], set()
        for i in order:
            if not np.isfinite(seen_s[i]):
                break
            k = self.bank.pick(self.plan(seen_x[i]))
            if k in keys:  # the same replayed frames: the same evaluation
                continue
            keys.add(k)
            top.append(seen_x[i])
            if len(top) >= max(c.top_full, q):
                break
        if c.low_every > 1 and top:
            full = self._replayed(np.array(top), 1, search, -1)
            top = [top[i] for i in np.argsort(np.where(np.isfinite(full), -full, np.inf),
                                              kind="stable")]
        swept = [np.asarray(v) for v in self.X]
        out = [t for t in top if not any(np.allclose(t, v) for v in swept)]
        while len(out) < q:  # nothing new: BO's expected improvement fills the round
            out.append(self._bo.ask()[0])
        return np.array(out[:q])

    # -- ask / tell --------------------------------------------------------------------

    def ask(self) -> np.ndarray:
        c = self.config
        left = c.budget - self.n_told
        if self.n_told < len(self.init):
            return np.array(self.init[self.n_told:self.n_told + min(c.n_init, left)])
        q = min(c.batch, left)
        if left <= c.confirm or not c.replay or self.plan is None or self.evaluate is None \
                or np.isfinite(self.y).sum() < 1:
            return self._bo.ask()[:q]  # confirmation of the leaders, or BO (the ablation)
        return self._search(q)



def lattice_init(lo: float, hi: float, n: int) -> list[np.ndarray]:
    """``n`` constant heights at the centres of ``n`` equal parts of [lo, hi] (the prior)."""
    w = hi - lo
    return [np.array([lo + (k + 0.5) / n * w, 0, 0, 0, 0]) for k in range(n)]
