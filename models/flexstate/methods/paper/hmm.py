"""Count-based HMMs, one per action (docs/method.md, steps 8-10), and the forward algorithm.

Two implementations of the same recursion, kept side by side on purpose:

- ``forward_log`` runs in log space on one HMM: the readable reference (hmmlearn's kernel).
- ``ForwardFilter`` steps all actions' HMMs at once in linear space with per-step
  renormalisation (scaling): O(A R^2) a step, storage allocated once, no history kept, no
  underflow on 10,000-frame sequences. Its step runs on numpy or, when numba is installed
  (``flexstate[fast]``), as one compiled call (``_kernels.filter_step``); which one is chosen
  once per filter, from ``flexstate.accel``. ``trace`` is the same filter stepped over a
  whole sequence; both agree with ``forward_log`` to about 1e-12 relative (tested).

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
        # The implementation, chosen once: the compiled step (numba) or numpy's.
        self._kernels = accel.kernels()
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
        if self._kernels is not None:
            return self._step_compiled(log_emission)
        self._advance(log_emission)
        return self._readout()

    def _step_compiled(self, log_emission: np.ndarray | None) -> FilterStep:
        """The step and its read-out in one compiled call (``_kernels.filter_step``)."""
        has = log_emission is not None
        le = np.asarray(log_emission, dtype=np.float64) if has else self._scratch
        post = np.empty(self.n_actions)
        sp = np.empty(self.n_states)
        best = self._kernels.filter_step(self._alpha, self._scratch, self.transmat, self._loglik,
                                         le, has, self.n_steps == 0, post, sp)
        self.n_steps += 1
        return FilterStep(self._loglik.copy(), post, sp, best)

    def _advance(self, log_emission: np.ndarray | None) -> None:
        """The numpy step, in place: predict, weigh by the emission, renormalise."""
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

    def trace(self, log_emission: np.ndarray, missing: np.ndarray | None = None) -> np.ndarray:
        """Per-frame log-likelihoods (T, A) of a whole sequence (T, R): ``step`` frame by
        frame from a reset, so the same numbers bit for bit. Leaves the filter stepped."""
        self.reset()
        out = np.empty((len(log_emission), self.n_actions))
        for t in range(len(log_emission)):
            out[t] = self.step(None if missing is not None and missing[t]
                               else log_emission[t]).log_likelihood
        return out


def sample_states(startprob: np.ndarray, transmat: np.ndarray, n_steps: int,
                  rng: np.random.Generator) -> np.ndarray:
    """A state sequence of one action's HMM (generative use, docs/method.md, step 10); (n_steps,)."""
    R = len(startprob)
    cum_T = np.cumsum(transmat, axis=1)
    s = np.empty(n_steps, dtype=np.int64)
    s[0] = rng.choice(R, p=startprob)
    u = rng.random(n_steps)
    for t in range(1, n_steps):
        s[t] = min(int(np.searchsorted(cum_T[s[t - 1]], u[t], side="right")), R - 1)
    return s
