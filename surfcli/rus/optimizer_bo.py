"""Bayesian optimisation of Eq. 6's coefficients: the "beyond the paper" optimiser.

The paper's CEM spends 70 robot sweeps. Here a Gaussian process (Matérn 5/2, one length
scale per coefficient, hyper-parameters by maximum marginal likelihood) models the score
over the coefficient box, and each new sweep maximises the expected improvement. Written
with numpy/scipy only (no scikit-learn).

Search box (unit cube internally): a0 in the height range, a1..a4 in ±half its width; any
profile is clipped into the range by ``plan_sweep``, as for CEM. The first sweeps are
constant heights spread over the range (a1..a4 = 0): the score depends mostly on the height
(Table I), so the model learns the main effect first. Batches of ``batch`` points are chosen
by the "kriging believer" (the model pretends each chosen point returned its mean) so that
a simulation can run them in parallel; on a real robot ``batch = 1`` is the natural setting
and gives the same sweep count.

Noise-aware (``BOConfig.noise_aware``, default on): one sweep's score is a noisy sample of its
trajectory's quality (σ ≈ 0.01-0.03 beside differences of the same size), so the highest
*observed* score is mostly the luckiest sweep (the winner's curse). The GP's fitted noise
variance is therefore used three ways: (1) the incumbent of expected improvement is the
highest posterior mean at an evaluated point, not the highest observed score (the "plug-in"
noisy EI); (2) the last ``confirm`` sweeps re-measure the ``confirm`` evaluated trajectories
with the highest posterior mean instead of exploring; (3) the trajectory returned as the best
(``recommend``) is the evaluated one with the highest posterior mean, which pools its own
repeats and its neighbours' scores. ``noise_aware = False`` is the earlier behaviour (EI on
the observed maximum, the best observed score chosen).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import minimize
from scipy.stats import norm


@dataclass
class BOConfig:
    """Bayesian optimisation settings (not in the paper)."""

    budget: int = 20
    """Sweeps in total (the aim: 99 % of CEM's best score in at most 20)."""
    n_init: int = 4
    """Initial constant-height sweeps, spread evenly over the range."""
    batch: int = 2
    """Sweeps chosen per round (parallel simulation workers)."""
    candidates: int = 4096
    """Random candidates per acquisition maximisation (then L-BFGS-B polish of the best 3)."""
    xi: float = 0.0
    """Expected-improvement margin, in standardised score units."""
    noise_aware: bool = True
    """Incumbent, confirmation and the final choice by the GP posterior mean (module
    docstring); False: by the highest observed score, no confirmation sweeps."""
    confirm: int = 2
    """Noise-aware only: the last sweeps of the budget re-measure the evaluated trajectories
    with the highest posterior mean (the leaders), so the final choice rests on repeats."""

    def to_dict(self) -> dict:
        return asdict(self)


def _matern52(A: np.ndarray, B: np.ndarray, ls: np.ndarray, var: float) -> np.ndarray:
    d = np.sqrt(np.maximum(((A[:, None, :] - B[None, :, :]) / ls) ** 2, 0).sum(-1))
    r = np.sqrt(5.0) * d
    return var * (1.0 + r + r * r / 3.0) * np.exp(-r)


class GP:
    """A small GP regressor on standardised targets (fit: ML-II over log length scales,
    log signal variance, log noise variance; deterministic multi-start)."""

    def __init__(self, X: np.ndarray, y: np.ndarray):
        self.X = np.asarray(X, float)
        y = np.asarray(y, float)
        self.mu, self.sd = float(y.mean()), float(y.std() or 1.0)
        self.y = (y - self.mu) / self.sd
        d = self.X.shape[1]

        def nll(theta):
            ls, var, noise = np.exp(theta[:d]), np.exp(theta[d]), np.exp(theta[d + 1])
            K = _matern52(self.X, self.X, ls, var) + (noise + 1e-8) * np.eye(len(self.X))
            try:
                c = cho_factor(K, lower=True)
            except np.linalg.LinAlgError:
                return 1e10
            a = cho_solve(c, self.y)
            # weak priors keep length scales and noise sane with few points
            prior = 0.5 * np.sum((theta[:d] - np.log(0.5)) ** 2) + 0.5 * (theta[d + 1] + 3) ** 2
            return 0.5 * self.y @ a + np.log(np.diag(c[0])).sum() + prior

        best = None
        for ls0 in (0.3, 1.0):
            t0 = np.r_[np.full(d, np.log(ls0)), 0.0, np.log(0.05)]
            bounds = [(np.log(0.05), np.log(5.0))] * d + [(np.log(0.05), np.log(20.0)),
                                                          (np.log(1e-4), np.log(1.0))]
            r = minimize(nll, t0, method="L-BFGS-B", bounds=bounds)
            if best is None or r.fun < best.fun:
                best = r
        th = best.x
        self.ls, self.var, self.noise = np.exp(th[:d]), float(np.exp(th[d])), \
            float(np.exp(th[d + 1]))
        K = _matern52(self.X, self.X, self.ls, self.var) + (self.noise + 1e-8) * np.eye(len(X))
        self.c = cho_factor(K, lower=True)
        self.alpha = cho_solve(self.c, self.y)

    def predict(self, Xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation (standardised units) at ``Xs`` (m, d)."""
        k = _matern52(np.atleast_2d(Xs), self.X, self.ls, self.var)
        m = k @ self.alpha
        v = cho_solve(self.c, k.T)
        s2 = np.maximum(self.var - np.sum(k * v.T, axis=1), 1e-12)
        return m, np.sqrt(s2)


def expected_improvement(m: np.ndarray, s: np.ndarray, best: float, xi: float = 0.0):
    z = (m - best - xi) / s
    return (m - best - xi) * norm.cdf(z) + s * norm.pdf(z)


class Told:
    """The sweeps an optimiser has been told (``X``, ``y``, ``round``) against its budget
    (``config.budget``)."""

    @property
    def n_told(self) -> int:
        return len(self.y)

    @property
    def done(self) -> bool:
        return self.n_told >= self.config.budget

    def tell(self, x: np.ndarray, scores: np.ndarray) -> None:
        for xi, si in zip(np.atleast_2d(x), np.atleast_1d(scores)):
            self.X.append(np.asarray(xi, float))
            self.y.append(float(si))
        self.round += 1


class BayesOpt(Told):
    """Ask/tell Bayesian optimisation over the box ``lo`` .. ``hi`` (both (d,))."""

    name = "bo"

    def __init__(self, lo, hi, config: BOConfig = BOConfig(), seed: int = 0, init_x=None):
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.config = config
        self.seed = int(seed)
        self.X: list[np.ndarray] = []
        self.y: list[float] = []
        self.round = 0
        self.init = [] if init_x is None else [np.asarray(v, float) for v in init_x]

    def _u(self, x):
        return (np.asarray(x, float) - self.lo) / (self.hi - self.lo)

    def _x(self, u):
        return self.lo + np.asarray(u, float) * (self.hi - self.lo)

    def _data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(U, y, ok) of the told points in unit coordinates; failed sweeps (nan) are told to
        the model as scoring like the worst one seen; ``ok`` marks the scored ones."""
        U = np.array([self._u(x) for x in self.X])
        y = np.asarray(self.y, float)
        ok = np.isfinite(y)
        return U, np.where(ok, y, y[ok].min() if ok.any() else 0.0), ok

    def posterior_mean(self) -> np.ndarray:
        """GP posterior mean (score units) at every told point (nan for failed sweeps and
        while fewer than 2 sweeps scored)."""
        U, y, ok = self._data()
        out = np.full(len(y), np.nan)
        if ok.sum() < 2:
            return out
        gp = GP(U, y)
        out[ok] = gp.mu + gp.sd * gp.predict(U[ok])[0]
        return out

    def recommend(self) -> int:
        """Index (into the told points, i.e. the history rows) of the trajectory to keep:
        the highest GP posterior mean among the scored sweeps (noise-aware), else the highest
        observed score. -1 when nothing scored."""
        y = np.asarray(self.y, float)
        if not np.isfinite(y).any():
            return -1
        if self.config.noise_aware and np.isfinite(y).sum() >= 2:
            return int(np.nanargmax(self.posterior_mean()))
        return int(np.nanargmax(y))

    def ask(self) -> np.ndarray:
        left = self.config.budget - self.n_told
        q = min(self.config.batch, left)
        if self.n_told < len(self.init):
            out = self.init[self.n_told:self.n_told + max(q, 1)]
            return np.array(out[:q])
        ok = np.isfinite(self.y)
        if ok.sum() < 2:  # nothing to model yet: random points in the box
            rng = np.random.default_rng([self.seed, self.round])
            return self._x(rng.random((q, len(self.lo))))
        X, y, okm = self._data()
        noisy = self.config.noise_aware
        if noisy and left <= self.config.confirm:
            # confirmation: re-measure the leaders by posterior mean (distinct points first)
            pm = self.posterior_mean()
            order = np.flatnonzero(okm)[np.argsort(-pm[okm], kind="stable")]
            lead = []
            for i in order:
                if not any(np.array_equal(X[i], X[j]) for j in lead):
                    lead.append(i)
            lead = (lead * q)[:q]
            return self._x(X[lead])
        picks = []
        rng = np.random.default_rng([self.seed, self.round])
        for _ in range(q):
            gp = GP(X, y)
            # incumbent: the best posterior mean at a scored point (noisy, "plug-in" EI), or
            # the best observed score
            m_obs = gp.predict(X[okm])[0] if noisy else gp.y[okm]
            best = float(m_obs.max())
            cand = rng.random((self.config.candidates, X.shape[1]))
            top = X[okm][np.argsort(-m_obs, kind="stable")[:3]]
            local = np.clip(top[rng.integers(0, len(top), 512)] +
                            0.05 * rng.standard_normal((512, X.shape[1])), 0, 1)
            cand = np.vstack([cand, local])
            m, s = gp.predict(cand)
            ei = expected_improvement(m, s, best, self.config.xi)
            starts = cand[np.argsort(-ei)[:3]]
            bu, be = starts[0], ei.max()
            for u0 in starts:
                r = minimize(lambda u: -expected_improvement(*gp.predict(u[None]), best,
                                                             self.config.xi)[0],
                             u0, method="L-BFGS-B", bounds=[(0, 1)] * X.shape[1])
                if -r.fun > be:
                    bu, be = r.x, -r.fun
            picks.append(bu)
            mb, _ = gp.predict(bu[None])
            X = np.vstack([X, bu])  # kriging believer
            y = np.r_[y, gp.mu + gp.sd * mb[0]]
            okm = np.r_[okm, True]
        return self._x(np.array(picks))



class ConstantGrid:
    """Constant-height sweeps on a grid (Table I; the constant-height baselines)."""

    name = "constant"

    def __init__(self, heights_m):
        self.heights = np.asarray(heights_m, float)
        self._done = False
        self.round = 0

    @property
    def done(self) -> bool:
        return self._done

    def ask(self) -> np.ndarray:
        x = np.zeros((len(self.heights), 5))
        x[:, 0] = self.heights
        return x

    def tell(self, x, scores) -> None:
        self._done = True
        self.round += 1


class RealSweeps(Told):
    """The real sweeps an optimiser that plans its own candidates has been told (``X``,
    ``y``, ``round``), kept in a ``BayesOpt`` (``self._bo``) for BO's noise-aware
    recommendation: the swept trajectory with the highest GP posterior mean (``replay``,
    ``twin``). ``config.budget`` is the number of real sweeps."""

    def tell(self, x: np.ndarray, scores: np.ndarray) -> None:
        super().tell(x, scores)
        self._bo.tell(x, scores)

    def posterior_mean(self) -> np.ndarray:
        return self._bo.posterior_mean()

    def recommend(self) -> int:
        return self._bo.recommend()
