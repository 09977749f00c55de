"""Count-based HMMs, one per action (METHOD.md steps 8-10), and the forward algorithm.

Two implementations of the same recursion, kept side by side on purpose:

- ``forward_log`` runs in log space on one HMM: the readable reference (hmmlearn's kernel).
- ``ForwardFilter`` steps all actions' HMMs at once in linear space with per-step
  renormalisation (scaling): O(A R^2) a step, storage allocated once, no history kept, no
  underflow on 10,000-frame sequences. ``trace`` is the same filter run over a sequence.
  ``score`` gets the same numbers faster: with numba (``flexstate[fast]``) one compiled loop
  over the frames; without it, a pairwise (tree) product of the per-frame transfer matrices
  ``T_a diag(e_t)``, a few dozen numpy calls for any length instead of one Python step per
  frame. Both agree with ``trace`` to about 1e-13 relative (tested).

A missing frame (too few edge points) has no emission: the filter advances by the
transition only. A zero-probability path (pure counts, ``pseudo_count=0``) gives a
log-likelihood of -inf for that action, never NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flexstate import accel

__all__ = [
    "transition_counts",
    "transition_matrix",
    "start_distribution",
    "logsumexp",
    "forward_log",
    "action_posterior",
    "FilterStep",
    "ForwardFilter",
    "pair_tensor",
    "sample_states",
]


def transition_counts(state_sequences: list[np.ndarray], n_states: int) -> np.ndarray:
    """(R, R) counts of i -> j between consecutive entries; entries < 0 (missing frames)
    break the chain and are not counted."""
    counts = np.zeros((n_states, n_states), dtype=np.float64)
    for s in state_sequences:
        s = np.asarray(s, dtype=np.int64)
        a, b = s[:-1], s[1:]
        ok = (a >= 0) & (b >= 0)
        np.add.at(counts, (a[ok], b[ok]), 1.0)
    return counts


def transition_matrix(counts: np.ndarray, pseudo_count: float = 0.0) -> np.ndarray:
    """Row-normalised ``counts + pseudo_count``; a row with no mass at all (a state this
    action never left, with pseudo_count=0) becomes uniform: no evidence, no preference."""
    c = np.asarray(counts, dtype=np.float64) + pseudo_count
    rows = c.sum(axis=-1, keepdims=True)
    R = c.shape[-1]
    return np.where(rows > 0, c / np.where(rows > 0, rows, 1.0), 1.0 / R)


def start_distribution(state_sequences: list[np.ndarray], n_states: int, *, learned: bool,
                       pseudo_count: float = 0.0) -> np.ndarray:
    """q_a: uniform (the paper: too little data) or the counted first valid states."""
    if not learned:
        return np.full(n_states, 1.0 / n_states)
    c = np.full(n_states, float(pseudo_count))
    for s in state_sequences:
        s = np.asarray(s)
        valid = s[s >= 0]
        if len(valid):
            c[valid[0]] += 1.0
    total = c.sum()
    return c / total if total > 0 else np.full(n_states, 1.0 / n_states)


def logsumexp(a: np.ndarray, axis: int = -1) -> np.ndarray:
    """log(sum(exp(a))) along ``axis``; all -inf gives -inf (no NaN, no warning)."""
    m = np.max(a, axis=axis, keepdims=True)
    m_safe = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(a - m_safe), axis=axis, keepdims=True)) + m_safe
    return np.squeeze(out, axis=axis)


def forward_log(startprob: np.ndarray, transmat: np.ndarray,
                log_emission: np.ndarray) -> tuple[float, np.ndarray]:
    """Reference forward pass in log space for one HMM.

    Parameters
    ----------
    startprob : ndarray of shape (R,)
    transmat : ndarray of shape (R, R), transmat[i, j] = P(j | i)
    log_emission : ndarray of shape (T, R); a row of zeros is a frame without evidence

    Returns
    -------
    log_prob : float, log P(x_1..x_T | lambda)
    log_alpha : ndarray of shape (T, R), log P(x_1..x_t, s_t = j)
    """
    with np.errstate(divide="ignore"):
        log_start = np.log(startprob)
        log_T = np.log(transmat)
    T, R = log_emission.shape
    log_alpha = np.empty((T, R))
    log_alpha[0] = log_start + log_emission[0]
    for t in range(1, T):
        log_alpha[t] = logsumexp(log_alpha[t - 1][:, None] + log_T, axis=0) + log_emission[t]
    return float(logsumexp(log_alpha[-1])), log_alpha


def action_posterior(log_likelihood: np.ndarray) -> np.ndarray:
    """P(a | x) with a uniform action prior; every action at -inf gives uniform."""
    ll = np.asarray(log_likelihood, dtype=np.float64)
    m = ll.max()
    if not np.isfinite(m):
        return np.full(ll.shape, 1.0 / len(ll))
    p = np.exp(ll - m)
    return p / p.sum()


@dataclass(frozen=True)
class FilterStep:
    """What the filter knows after one frame.

    log_likelihood : (A,) log P(x_1..x_t | lambda_a)
    posterior : (A,) P(a | x_1..x_t), uniform action prior
    state_posterior : (R,) P(s_t | x_1..x_t), mixed over actions by their posterior
    map_state : int, argmax of state_posterior
    """

    log_likelihood: np.ndarray
    posterior: np.ndarray
    state_posterior: np.ndarray
    map_state: int


class ForwardFilter:
    """Online forward algorithm for A action HMMs sharing R emission states.

    Parameters
    ----------
    startprob : ndarray of shape (A, R)
    transmat : ndarray of shape (A, R, R)

    Example
    -------
    >>> f = ForwardFilter(np.full((1, 2), 0.5), np.array([[[0.9, 0.1], [0.2, 0.8]]]))
    >>> step = f.step(np.log([0.5, 0.1]))
    >>> round(float(np.exp(step.log_likelihood[0])), 6)
    0.3
    """

    def __init__(self, startprob: np.ndarray, transmat: np.ndarray) -> None:
        self.startprob = np.ascontiguousarray(startprob, dtype=np.float64)
        self.transmat = np.ascontiguousarray(transmat, dtype=np.float64)
        A, R = self.startprob.shape
        if self.transmat.shape != (A, R, R):
            raise ValueError(f"transmat has shape {self.transmat.shape}, expected {(A, R, R)}")
        self._alpha = np.empty((A, R))       # filtered state distribution per action (sums to 1)
        self._pred = np.empty((A, 1, R))
        self._loglik = np.empty(A)
        # Views made once: a step is a dozen tiny numpy calls, view creation would show.
        self._alpha_row = self._alpha[:, None, :]
        self._pred_flat = self._pred[:, 0, :]
        self._scratch = np.empty(R)
        self._transmat_t = np.ascontiguousarray(self.transmat.transpose(0, 2, 1))
        self._flush = _flush_level(self.transmat)
        self._pairs: np.ndarray | None = None
        self.reset()

    @property
    def n_actions(self) -> int:
        return self.startprob.shape[0]

    @property
    def n_states(self) -> int:
        return self.startprob.shape[1]

    def reset(self) -> None:
        """Forget the sequence: the next step is its first frame."""
        self._loglik.fill(0.0)
        self._alpha[:] = self.startprob
        self.n_steps = 0

    def step(self, log_emission: np.ndarray | None) -> FilterStep:
        """Advance by one frame; ``log_emission`` is (R,) log O_i(x_t), None when missing."""
        k = accel.kernels()
        if k is None:
            self._advance(log_emission)
            return self._readout()
        has = log_emission is not None
        le = np.asarray(log_emission, dtype=np.float64) if has else self._scratch
        post = np.empty(self.n_actions)
        sp = np.empty(self.n_states)
        best = k.filter_step(self._alpha, self._scratch, self.transmat, self._loglik, le, has,
                             self.n_steps == 0, post, sp)
        self.n_steps += 1
        return FilterStep(self._loglik.copy(), post, sp, best)

    def _advance(self, log_emission: np.ndarray | None) -> None:
        k = accel.kernels()
        if k is not None:
            has = log_emission is not None
            le = np.asarray(log_emission, dtype=np.float64) if has else self._scratch
            k.filter_step(self._alpha, self._scratch, self.transmat, self._loglik, le, has,
                          self.n_steps == 0, np.empty(self.n_actions), np.empty(self.n_states))
            self.n_steps += 1
            return
        alpha = self._alpha
        first = self.n_steps == 0
        self.n_steps += 1
        if log_emission is None:
            if not first:   # predict only: alpha_a <- alpha_a T_a, batched as (A,1,R) @ (A,R,R)
                np.matmul(self._alpha_row, self.transmat, out=self._pred)
                alpha[:] = self._pred_flat
            return
        le = np.asarray(log_emission, dtype=np.float64)
        m = le.max()
        if not math.isfinite(m):
            alpha.fill(0.0)
            self._loglik.fill(-np.inf)
            return
        e = np.exp(le - m)
        if first:
            alpha *= e
        else:
            np.matmul(self._alpha_row, self.transmat, out=self._pred)
            np.multiply(self._pred_flat, e, out=alpha)
        c = alpha.sum(axis=1)
        if min(c.tolist()) > 0:
            self._loglik += np.log(c) + m
            alpha /= c[:, None]
            return
        with np.errstate(divide="ignore", invalid="ignore"):
            self._loglik += np.log(c) + m
            alpha /= c[:, None]
        alpha[c <= 0] = 0.0   # a zero-probability path: this action is out, for good

    def _readout(self) -> FilterStep:
        ll = self._loglik.copy()
        mx = max(ll.tolist())
        if math.isfinite(mx):
            post = np.exp(ll - mx)
            post /= post.sum()
        else:
            post = np.full(len(ll), 1.0 / len(ll))
        sp = post @ self._alpha
        total = sp.sum()
        if total > 0:
            sp /= total
        else:
            sp = np.full(self.n_states, 1.0 / self.n_states)
        return FilterStep(ll, post, sp, int(sp.argmax()))

    @property
    def log_likelihood(self) -> np.ndarray:
        return self._loglik.copy()

    def score(self, log_emission: np.ndarray, missing: np.ndarray | None = None) -> np.ndarray:
        """Whole-sequence log-likelihoods, (T, R) -> (A,); resets first.

        The numbers of ``trace(...)[-1]`` (to ~1e-13 relative), fast: see the module notes.
        Leaves the filter reset.
        """
        le = np.asarray(log_emission, dtype=np.float64)
        if le.ndim != 2 or le.shape[1] != self.n_states:
            raise ValueError(f"log_emission must be (T, {self.n_states}), got {le.shape}")
        if len(le) == 0:
            raise ValueError("cannot score an empty sequence")
        miss = (np.zeros(len(le), dtype=bool) if missing is None
                else np.asarray(missing, dtype=bool))
        k = accel.kernels()
        if k is not None:
            # numpy's vectorised exp for the whole sequence, then one compiled loop.
            m = np.empty(len(le))
            k.row_max(le, miss, m)
            if np.isfinite(m).all():
                self.reset()
                E = _scaled_emissions(le, m, math.sqrt(self._flush))
                k.score_run(self._alpha, self._transmat_t, self._loglik, E, m, miss, self._flush)
                out = self._loglik.copy()
                self.reset()
                if np.isfinite(out).all():
                    return out
            out = self.trace(le, missing)[-1]
            self.reset()
            return out
        out = _score_tree(self.startprob, self.transmat, self._pair_tensor(), le, miss,
                          self._flush)
        if not np.isfinite(out).all():
            # Zero-probability paths: the exact -inf semantics of the step, frame by frame.
            out = self.trace(le, missing)[-1]
        self.reset()
        return out

    def _pair_tensor(self) -> np.ndarray:
        if self._pairs is None:
            self._pairs = pair_tensor(self.transmat)
        return self._pairs

    def trace(self, log_emission: np.ndarray, missing: np.ndarray | None = None) -> np.ndarray:
        """Per-frame log-likelihoods (T, A): the online read-out over a whole sequence
        (the same arithmetic as stepping, bit for bit)."""
        self.reset()
        T = len(log_emission)
        out = np.empty((T, self.n_actions))
        k = accel.kernels()
        if k is not None and T:
            miss = (np.zeros(T, dtype=bool) if missing is None
                    else np.asarray(missing, dtype=bool))
            k.filter_run(self._alpha, self._scratch, self.transmat, self._loglik,
                         np.ascontiguousarray(log_emission, dtype=np.float64), miss, 0, out)
            self.n_steps = T
            return out
        for t in range(T):
            self._advance(None if missing is not None and missing[t] else log_emission[t])
            out[t] = self._loglik
        return out


def pair_tensor(transmat: np.ndarray) -> np.ndarray:
    """``O[a, j, i*R + l] = T[a, i, j] T[a, j, l]``: then ``e @ O[a]`` is ``T_a diag(e) T_a``
    flattened, for many ``e`` in one matrix product. (A, R, R*R)."""
    A, R, _ = transmat.shape
    return np.einsum("aij,ajl->ajil", transmat, transmat).reshape(A, R, R * R)


def _flush_level(transmat: np.ndarray) -> float:
    """Below what value ``score`` may flush (relative) probabilities to zero: 1e-100 when
    every transition has probability t >= 1e-60 (any pseudo-count), else 0 (never).

    With all T_ij >= t > 0, every state's predicted probability is >= t * max(alpha) >= t/R
    and the rows of any product of transfer matrices are within a factor 1/t of each other,
    so a dropped value below f (relative to a maximum of 1) changes a result by less than
    f * R^2 / t relative: below 1e-30 here (emissions are flushed at sqrt(f) = 1e-50:
    still below 1e-40), nothing a float64 can show. With zero
    transitions a tiny path can be the only possible one, so nothing is flushed.
    Flushing keeps subnormals (~100x slower arithmetic) out of the products.
    """
    return 1e-100 if float(np.min(transmat)) >= 1e-60 else 0.0


def _scaled_emissions(le: np.ndarray, m: np.ndarray, flush: float) -> np.ndarray:
    """exp(le - m) per row, with values below ``flush`` set to 0 (see ``_flush_level``).

    The exponent is clipped first: exp of a very negative argument takes a slow underflow
    path (14x here) and the result would be flushed (or be 0) anyway."""
    d = le - m[:, None]
    # <= 0 too: a missing row's shift is 0 and its values are never read.
    np.clip(d, np.log(flush) - 1.0 if flush else -746.0, 0.0, out=d)   # exp(-746) == 0.0
    E = np.exp(d)
    if flush:
        E *= E >= flush
    return E


def _score_tree(startprob: np.ndarray, transmat: np.ndarray, pairs: np.ndarray,
                le: np.ndarray, missing: np.ndarray, flush: float = 0.0) -> np.ndarray:
    """log P(x_1..x_T | lambda_a) for every action by a pairwise product of the transfer
    matrices G_t = T_a diag(e_t) (t >= 2), with e_t = exp(le_t - max le_t) and a rescale of
    the products (products of stochastic matrices and emissions <= 1 only shrink, so
    rescaling is only against underflow). Missing frames have e_t = 1."""
    T, R = le.shape
    A = len(startprob)
    le = le.copy()
    le[missing] = 0.0
    m = le.max(axis=1)
    if not np.isfinite(m).all():
        return np.full(A, -np.inf)
    # Emissions flushed at sqrt(flush): first-level products (two frames) stay >= ~flush,
    # so they need no rescale and meet no subnormal.
    E = _scaled_emissions(le, m, math.sqrt(flush))
    logs = np.full(A, m.sum())
    v = startprob * E[0]
    n = T - 1
    P: np.ndarray | None = None
    if n >= 2:
        k = n // 2
        # First level in one GEMM: G_{2p+1} G_{2p+2} = (T diag(e_{2p+1}) T) diag(e_{2p+2}).
        P = np.matmul(E[1:2 * k:2], pairs)                                   # (A, k, R*R)
        P *= np.tile(E[2:2 * k + 1:2], (1, R))[None]
        P = P.reshape(A, k, R, R)
        if n % 2:
            P[:, -1] = P[:, -1] @ (transmat * E[-1][None, None, :])
    elif n == 1:
        P = (transmat * E[1][None, None, :])[:, None]
    if P is not None:
        ones = np.ones(R * R)
        first = True
        while P.shape[1] > 1:
            k = P.shape[1]
            if not first or not flush:
                # Rescale to sum 1 (products only shrink: this is against underflow) and
                # flush what cannot show, so no product meets a subnormal.
                flat = P.reshape(A, k, R * R)
                s = flat @ ones
                s = np.where(s > 0, s, 1.0)
                flat *= (1.0 / s)[:, :, None]
                if flush:
                    flat *= flat >= flush
                logs += np.log(s).sum(axis=1)
            first = False
            Q = np.matmul(P[:, 0:k - 1:2], P[:, 1:k:2])
            if k % 2:
                Q[:, -1] = Q[:, -1] @ P[:, -1]
            P = Q
        v = np.matmul(v[:, None, :], P[:, 0])[:, 0]
    with np.errstate(divide="ignore"):
        return np.log(v.sum(axis=1)) + logs


def sample_states(startprob: np.ndarray, transmat: np.ndarray, n_steps: int,
                  rng: np.random.Generator) -> np.ndarray:
    """A state sequence of one action's HMM (generative use, METHOD.md step 10); (n_steps,)."""
    R = len(startprob)
    cum_T = np.cumsum(transmat, axis=1)
    s = np.empty(n_steps, dtype=np.int64)
    s[0] = rng.choice(R, p=startprob)
    u = rng.random(n_steps)
    for t in range(1, n_steps):
        s[t] = min(int(np.searchsorted(cum_T[s[t - 1]], u[t], side="right")), R - 1)
    return s
