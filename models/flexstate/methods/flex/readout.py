"""A calibrated read-out that uses time (flexstate's own method, stages 3-5; not in the paper).

The paper multiplies per-frame likelihoods of two count HMMs: frames of one episode are far
from independent, so the product is far more confident than it is right (docs/results.md).
Here, per processed frame ``t`` since the episode's start:

1. the frame's features are standardised by the training episodes' mean and spread *at that
   time* (``mu_t``, ``sd_t``: what is unusual for this moment of the motion, not for the
   whole episode);
2. a multinomial logistic regression fitted at that time (on the training frames within
   ``± half`` of it) gives per-action logits ``L_t``;
3. the evidence accumulates, each time weighted by how much its logits were worth out of
   fold: ``S_t = sum_{u <= t} q_u L_u`` with ``q_u`` the temperature that made the
   cross-validated logits of time ``u`` best calibrated (0 where a time says nothing);
4. the belief is ``softmax(a_t S_t)``, ``a_t`` fitted the same way on the cross-validated
   ``S_t``: a probability that is right as often as it says, measured on training episodes
   the model had not seen.

Early decisions (``flexstate.methods.stopping.StoppingRule``, the rule every method shares) fire once the belief holds ``>= threshold`` for ``k``
frames; the threshold is the lowest that made the cross-validated early decisions right
with the target precision (with a Laplace correction for the small sample), or none at all.
Novelty: the mean squared standardised feature over the episode so far, against the largest
the training episodes had out of fold at that time, times a margin (Park & Kemp's
progress-varying likelihood threshold, in its simplest form).

Everything here is numpy arrays in, numpy arrays out; the per-frame step is a few small
matrix-vector products (bench/run.py, ``readout step``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TimeReadout", "fit_logistic", "ReadoutState", "velocity_features", "fold_ids"]

ZCLIP = 3.0                   # standardised features are clipped to +-ZCLIP (bounded logits)
NOVELTY_FLOOR = 0.25          # novelty's spread floor, as a share of the whole-episode spread
NCLIP = 5.0                   # ... and to +-NCLIP for the novelty score (one wild number is not novelty)
NOVELTY_QUANTILE, NOVELTY_Q_MARGIN = 0.95, 1.5   # the novelty threshold: at least 1.5 x the 95th percentile out of fold
_TEMPS = np.r_[0.0, np.geomspace(0.01, 2.0, 40)]


def velocity_features(f: np.ndarray, lags: tuple[int, ...]) -> np.ndarray:
    """(T, d) per-frame numbers -> (T, (1 + len(lags)) d): the numbers and their change over
    each lag (processed frames; the episode's first frame stands in before it)."""
    parts = [f]
    for lag in lags:
        prev = np.concatenate([np.repeat(f[:1], lag, 0), f[:-lag]], 0)[: len(f)]
        parts.append(f - prev)
    return np.concatenate(parts, 1)


def fold_ids(y: np.ndarray, n_folds: int, seed: int) -> np.ndarray:
    """Stratified fold index per sequence."""
    rng = np.random.default_rng(seed)
    out = np.empty(len(y), int)
    for c in np.unique(y):
        idx = rng.permutation(np.flatnonzero(y == c))
        out[idx] = np.arange(len(idx)) % n_folds
    return out


def _smooth(a: np.ndarray, w: int) -> np.ndarray:
    """Moving average along axis 0, edges repeated."""
    if w <= 1 or len(a) < 2:
        return a
    k = np.ones(w) / w
    pad = w // 2
    ap = np.concatenate([np.repeat(a[:1], pad, 0), a, np.repeat(a[-1:], w - 1 - pad, 0)], 0)
    flat = ap.reshape(len(ap), -1)
    out = np.stack([np.convolve(flat[:, j], k, "valid") for j in range(flat.shape[1])], 1)
    return out.reshape((len(a),) + a.shape[1:])


def _log_softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(-1, keepdims=True)
    return z - np.log(np.exp(z).sum(-1, keepdims=True))


def _best_temperature(logits: np.ndarray, y: np.ndarray, penalty: float = 0.0) -> float:
    """The temperature in [0, 2] that minimises the total log loss of softmax(tau * logits);
    0 (the logits say nothing) unless it gains more than ``penalty`` nats over the uniform
    belief (a BIC-like price of one fitted parameter: a time whose out-of-fold logits agree
    with the labels by chance must not add to the evidence)."""
    z = _TEMPS[:, None, None] * logits[None]            # every temperature at once: (K, n, A)
    losses = -_log_softmax(z)[:, np.arange(len(y)), y].sum(1)
    best = int(np.argmin(losses))
    return float(_TEMPS[best]) if losses[0] - losses[best] > penalty else 0.0


def fit_logistic(X: np.ndarray, y: np.ndarray, n_classes: int, C: float,
                 n_iter: int = 25) -> tuple[np.ndarray, np.ndarray]:
    """L2-penalised multinomial logistic regression by Newton's method: minimises
    ``C * sum_i -log softmax(W x_i + b)[y_i] + ||W||^2 / 2`` (scikit-learn's convention,
    intercepts unpenalised). Returns W (A, d), b (A,).

    For the small problems here (about a hundred rows, a few dozen features) this is much
    faster than scikit-learn's lbfgs (docs/performance.md, *Small costs behind choices in the
    code*) and gives the same optimum (tests/models/test_readout.py compares them).
    """
    N, d = X.shape
    A = n_classes
    Xb = np.concatenate([X, np.ones((N, 1))], 1)
    Y = np.zeros((N, A))
    Y[np.arange(N), y] = 1.0
    theta = np.zeros((A, d + 1))
    reg = np.full(d + 1, 1.0 / C)
    reg[-1] = 1e-8                                  # intercept: unpenalised (a ridge for the solve)

    def loss(th: np.ndarray) -> float:
        lp = _log_softmax(Xb @ th.T)
        return float(-(lp * Y).sum() + 0.5 * (reg * th * th).sum())

    f = loss(theta)
    for _ in range(n_iter):
        P = np.exp(_log_softmax(Xb @ theta.T))      # (N, A)
        g = ((P - Y).T @ Xb + reg * theta).ravel()
        H = np.empty((A, d + 1, A, d + 1))
        for a in range(A):
            for c in range(a, A):
                w = P[:, a] * ((a == c) - P[:, c])
                blk = (Xb * w[:, None]).T @ Xb
                H[a, :, c, :] = blk
                H[c, :, a, :] = blk
            H[a, :, a, :] += np.diag(reg)
        H2 = H.reshape(A * (d + 1), A * (d + 1))
        try:
            delta = np.linalg.solve(H2 + 1e-10 * np.eye(len(H2)), g).reshape(A, d + 1)
        except np.linalg.LinAlgError:
            delta = np.linalg.lstsq(H2, g, rcond=None)[0].reshape(A, d + 1)
        step = 1.0
        while step > 1e-4:
            new = theta - step * delta
            fn = loss(new)
            if fn <= f:
                break
            step /= 2
        else:
            break
        done = f - fn < 1e-10 * max(1.0, abs(f))
        theta, f = new, fn
        if done:
            break
    return theta[:, :d], theta[:, d]


@dataclass
class ReadoutState:
    """What one episode's read-out carries from frame to frame."""

    t: int
    evidence: np.ndarray        # (A,) S_t
    novelty_sum: float


class TimeReadout:
    """Per-time standardisation, per-time logistic regressions, weighted accumulation and
    calibration. ``fit(sequences, y)`` with sequences a list of (T_i, d) arrays (features
    with velocities) and y integer labels in [0, A)."""

    def __init__(self, *, n_actions: int, C: float = 1.0, half: int = 2, fit_every: int = 4,
                 smooth: int = 5, n_folds: int = 6, min_sequences: int | None = None,
                 novelty_margin: float = 4.0, evidence_penalty: float = 6.0, stable: bool = True,
                 seed: int = 0, n_repeats: int = 1) -> None:
        self.n_actions = n_actions
        self.C = C
        self.half = half
        self.fit_every = fit_every
        self.smooth = smooth
        self.n_folds = n_folds
        self.min_sequences = min_sequences
        self.novelty_margin = novelty_margin
        self.evidence_penalty = evidence_penalty
        self.stable = stable
        self.seed = seed
        self.n_repeats = n_repeats

    # -- the parts fitted on one set of sequences ---------------------------------------
    def _fit_core(self, seqs: list[np.ndarray], y: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        A = self.n_actions
        d = seqs[0].shape[1]
        lengths = np.array([len(s) for s in seqs])
        # The time axis runs while enough sequences of every action are still going.
        per_action = [np.sort(lengths[y == a])[::-1] for a in range(A)]
        # None: every training sequence (the time axis ends with the shortest: running on
        # with a few was worse, docs/results.md, *Small choices in flex's code, measured*)
        need = min(self.min_sequences or 10**9, min(len(p) for p in per_action))
        T = int(min(p[need - 1] for p in per_action))
        X = np.full((len(seqs), T, d), np.nan)                   # (N, T, d), NaN past an end
        for i, s in enumerate(seqs):
            X[i, :min(len(s), T)] = s[:T]
        mu = _smooth(np.nanmean(X, 0), self.smooth)
        spread = _smooth(np.nanstd(X, 0), self.smooth)
        sd = np.sqrt(spread ** 2 + 1e-6)
        # Novelty is judged against a spread floored by the whole episode's (a quarter of
        # it): where every training episode looks the same (the first frames, an empty
        # change mask) any new episode would otherwise look infinitely strange.
        nsd = np.sqrt(spread ** 2 + (NOVELTY_FLOOR * np.nanstd(X.reshape(-1, d), 0)) ** 2 + 1e-6)
        Z = np.clip((X - mu) / sd, -ZCLIP, ZCLIP)
        W = np.zeros((T, A, d))
        b = np.zeros((T, A))
        for t0 in range(0, T, self.fit_every):
            lo, hi = max(0, t0 - self.half), min(T, t0 + self.half + 1)
            rows = Z[:, lo:hi].reshape(-1, d)
            there = ~np.isnan(rows[:, 0])
            coef, icpt = fit_logistic(rows[there], np.repeat(y, hi - lo)[there], A, self.C)
            W[t0:t0 + self.fit_every] = coef
            b[t0:t0 + self.fit_every] = icpt
        return mu, sd, W, b, nsd

    def _weights(self, L: np.ndarray, ok: np.ndarray, y: np.ndarray, repeats: int = 1
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Per-time weights q (T,) and calibration a (T,) from out-of-fold logits (N, T, A);
        ``repeats`` fold assignments stacked (R N rows: losses R times one assignment's, so
        the price is too)."""
        T = L.shape[1]
        q = np.zeros(T)
        for t in range(T):
            if ok[:, t].sum() >= 2:
                q[t] = _best_temperature(L[ok[:, t], t], y[ok[:, t]], repeats * self._penalty(ok[:, t].sum() / repeats))
        q = _smooth(q, self.smooth)
        S = np.cumsum(np.nan_to_num(L) * q[None, :, None], 1)
        a = np.zeros(T)
        for t in range(T):
            if ok[:, t].sum() >= 2:
                a[t] = _best_temperature(S[ok[:, t], t], y[ok[:, t]], repeats * self._penalty(ok[:, t].sum() / repeats))
        return q, _smooth(a, self.smooth)

    def _penalty(self, n: float) -> float:
        """evidence_penalty x the BIC price of one parameter, but never more than half of what
        a time can gain at most (n log A nats: every episode right for sure): with few
        training episodes the full price would silence every time (docs/results.md, *Small
        choices in flex's code, measured*)."""
        return min(self.evidence_penalty * 0.5 * np.log(max(n, 2)), 0.5 * n * np.log(self.n_actions))

    @staticmethod
    def _logits(seq: np.ndarray, mu: np.ndarray, sd: np.ndarray, W: np.ndarray, b: np.ndarray,
                nsd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-time logits (T', A) and novelty scores (T',) of one sequence, T' = min(T_i, T)."""
        T = min(len(seq), len(mu))
        zc = np.clip((seq[:T] - mu[:T]) / sd[:T], -ZCLIP, ZCLIP)
        zn = np.clip((seq[:T] - mu[:T]) / nsd[:T], -NCLIP, NCLIP)
        return np.einsum("tad,td->ta", W[:T], zc) + b[:T], (zn * zn).mean(1)

    def fit(self, seqs: list[np.ndarray], y: np.ndarray) -> TimeReadout:
        y = np.asarray(y, int)
        A = self.n_actions
        n_folds = int(max(2, min(self.n_folds, np.bincount(y, minlength=A).min())))
        R = int(self.n_repeats)
        self.mu_, self.sd_, self.W_, self.b_, self.nsd_ = self._fit_core(seqs, y)
        T = len(self.mu_)
        # Out-of-fold logits and novelty scores of every training sequence, for each of R
        # fold assignments (repeated k-fold): with two dozen episodes one assignment's luck
        # decides which times count (docs/results.md, *Reading*); R of them stacked, R N
        # rows, average it out.
        N = len(seqs)
        L = np.full((R * N, T, A), np.nan)
        nov = np.full((R * N, T), np.nan)
        assignments = [fold_ids(y, n_folds, self.seed + r) for r in range(R)]
        for r, folds in enumerate(assignments):
            for f in range(n_folds):
                tr = np.flatnonzero(folds != f)
                core = self._fit_core([seqs[i] for i in tr], y[tr])
                for i in np.flatnonzero(folds == f):
                    li, ni = self._logits(seqs[i], *core)
                    li, ni = li[:T], ni[:T]         # a fold's time axis may run longer than the whole's
                    L[r * N + i, :len(li)], nov[r * N + i, :len(ni)] = li, ni
        ok = ~np.isnan(L[:, :, 0])
        yy = np.tile(y, R)
        self.q_, self.a_ = self._weights(L, ok, yy, R)
        # Novelty: running mean of the score; threshold = margin x its median out of fold (the
        # largest is a poor anchor with a few dozen episodes: one odd training episode, or the
        # harsher fits of small folds, moved it by 2x on the synthetic sets), or a margin over
        # its 95th percentile where that is higher (a minority of the training episodes from
        # another scene, as after an on-line adaptation, is not novel: docs/scene.md), capped
        # at half the largest score there is: a threshold beyond reach would flag nothing.
        run = np.cumsum(np.nan_to_num(nov), 1) / np.arange(1, T + 1)
        run[~ok] = np.nan
        typical = self.novelty_margin * _smooth(np.nanmedian(run, 0), self.smooth)
        minority = NOVELTY_Q_MARGIN * _smooth(np.nanquantile(run, NOVELTY_QUANTILE, 0), self.smooth)
        self.novelty_threshold_ = np.clip(np.maximum(typical, minority),
                                          1.0, NCLIP ** 2 / 2)   # >= 1: the score of a typical frame
        # Stability selection: a time adds evidence only if most of the fold-wise fits (on
        # the other folds' out-of-fold logits) find it worth something too.
        votes = np.zeros(T)
        for r, folds in enumerate(assignments):
            rows = slice(r * N, (r + 1) * N)
            for f in range(n_folds):
                other = folds != f
                votes += self._weights(L[rows][other], ok[rows][other], y[other])[0] > 0
        if self.stable:
            self.q_ = self.q_ * (votes >= R * n_folds / 2)
        # What the stopping rule is chosen on: the out-of-fold logits, weighted and calibrated.
        S = np.cumsum(np.nan_to_num(L) * self.q_[None, :, None], 1)
        P = np.exp(_log_softmax(self.a_[None, :, None] * S))
        P[~ok] = np.nan
        # No belief beyond what N training episodes can show: every action keeps at least
        # 1 / (A (N + 2)) (Laplace), so "1.000" is never claimed from 24 episodes.
        self.floor_ = 1.0 / (A * (len(seqs) + 2))
        P = self.floor_ + (1.0 - A * self.floor_) * P
        self.oof_proba_ = P            # (R N, T, A): assignment r's episode i at row r N + i
        self.oof_y_ = yy
        self.oof_novelty_ = run
        self._prepare()
        return self

    # -- the online step ----------------------------------------------------------------
    @property
    def horizon(self) -> int:
        return len(self.mu_)

    def new_state(self) -> ReadoutState:
        return ReadoutState(0, np.zeros(self.n_actions), 0.0)

    def _prepare(self) -> None:
        """Per-time rows as Python objects for ``step``: a list index and Python floats cost
        less than numpy's view and scalar creation (docs/performance.md, *Small costs behind
        choices in the code*)."""
        self._rows = list(zip(self.mu_, self.sd_, self.nsd_, self.W_, self.b_, self.q_.tolist(),
                              self.a_.tolist(), self.novelty_threshold_.tolist(), strict=True))

    def step(self, state: ReadoutState, x: np.ndarray | None) -> tuple[np.ndarray, float]:
        """Advance by one processed frame with features ``x`` (d,), None when missing.
        Returns the calibrated action posterior (A,) and the episode's novelty ratio
        (running score / threshold; > 1 is novel). Past the training horizon the evidence
        stays as it was and the last time's calibration holds."""
        # Ufuncs with out= instead of np.clip and temporaries, and the A-way softmax in
        # Python floats: the wrappers cost more than the arithmetic here. A time with q = 0
        # adds exactly 0.
        rows = self._rows
        T = len(rows)
        t = min(state.t, T - 1)
        mu, sd, nsd, W, b, q, a, thr = rows[t]
        if x is not None and state.t < T:
            dev = x - mu
            if q != 0.0:
                z = np.divide(dev, sd)
                np.maximum(z, -ZCLIP, out=z)
                np.minimum(z, ZCLIP, out=z)
                state.evidence += q * (W @ z + b)
            zn = np.divide(dev, nsd, out=dev)
            np.maximum(zn, -NCLIP, out=zn)
            np.minimum(zn, NCLIP, out=zn)
            state.novelty_sum += float(zn @ zn) / len(zn)
        state.t += 1
        logits = [a * e for e in state.evidence.tolist()]
        top = max(logits)
        ex = [math.exp(v - top) for v in logits]
        total = sum(ex)
        floor = self.floor_
        keep = 1.0 - len(ex) * floor
        p = np.array([e * keep / total + floor for e in ex])
        novelty = state.novelty_sum / min(state.t, T) / thr
        return p, novelty

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"mu": self.mu_, "sd": self.sd_, "W": self.W_, "b": self.b_, "q": self.q_,
                "a": self.a_, "novelty_threshold": self.novelty_threshold_, "novelty_sd": self.nsd_,
                "floor": np.array([self.floor_])}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], n_actions: int) -> TimeReadout:
        r = cls(n_actions=n_actions)
        r.mu_, r.sd_, r.W_, r.b_ = arrays["mu"], arrays["sd"], arrays["W"], arrays["b"]
        r.q_, r.a_, r.novelty_threshold_ = arrays["q"], arrays["a"], arrays["novelty_threshold"]
        r.floor_ = float(arrays["floor"][0])
        r.nsd_ = arrays["novelty_sd"]
        if not 0 <= r.floor_ < 1.0 / n_actions:
            raise ValueError(f"floor {r.floor_} must be in [0, 1/{n_actions})")
        T, d = r.mu_.shape
        expected = {"sd": (T, d), "novelty_sd": (T, d), "W": (T, n_actions, d), "b": (T, n_actions), "q": (T,),
                    "a": (T,), "novelty_threshold": (T,)}
        for name, shape in expected.items():
            if arrays[name].shape != shape:
                raise ValueError(f"array {name!r} has shape {arrays[name].shape}, expected {shape}")
        r._prepare()
        return r

