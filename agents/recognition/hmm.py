"""Discrete hidden Markov models in numpy: scaled forward-backward and Baum-Welch.

One HMM per primitive models the codeword sequence its execution produces
(the hidden part is what vision noise does to the true motion). Everything is
vectorised over sequences (training) or over models and windows (online
scoring), so a time step costs a handful of numpy calls whatever the batch.

Scaling follows Rabiner: alpha is renormalised every step and the scaling
coefficients c_t give log P(O) = sum_t log c_t, so no log-space arithmetic
and no underflow on long sequences.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class HMMParams:
    n_states: int = 4  # hidden states per primitive model
    max_iter: int = 100  # Baum-Welch iterations, at most
    tol: float = 1e-2  # stop when total log-likelihood improves by less than this (nats)
    emission_floor: float = 1e-3  # every codeword keeps at least this probability in every state
    seed: int = 0  # rng seed for the random initial pi and A

    def __post_init__(self) -> None:
        if self.n_states < 1:
            raise ValueError("HMMParams.n_states must be >= 1")
        if self.max_iter < 1:
            raise ValueError("HMMParams.max_iter must be >= 1")
        if self.emission_floor < 0.0:
            raise ValueError("HMMParams.emission_floor must be >= 0")


def _check_stochastic(name: str, M: np.ndarray) -> None:
    if not np.all(np.isfinite(M)) or np.any(M < 0.0):
        raise ValueError(f"{name} must be finite and non-negative")
    if not np.allclose(M.sum(-1), 1.0, atol=1e-6):
        raise ValueError(f"{name} rows must sum to 1")


@dataclass(frozen=True)
class DiscreteHMM:
    """pi (N,), A (N, N) row-stochastic, B (N, M) row-stochastic emissions."""

    pi: np.ndarray
    A: np.ndarray
    B: np.ndarray

    def __post_init__(self) -> None:
        n = self.pi.shape[0]
        if self.pi.ndim != 1 or self.A.shape != (n, n) or self.B.ndim != 2 or self.B.shape[0] != n:
            raise ValueError(f"inconsistent HMM shapes pi{self.pi.shape} A{self.A.shape} B{self.B.shape}")
        _check_stochastic("pi", self.pi)
        _check_stochastic("A", self.A)
        _check_stochastic("B", self.B)

    @property
    def n_states(self) -> int:
        return int(self.pi.shape[0])

    @property
    def n_symbols(self) -> int:
        return int(self.B.shape[1])

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scaled forward pass of one sequence: alpha_hat (T, N) and scaling coefficients c (T,)."""
        obs = _as_obs(obs, self.n_symbols)
        T, N = obs.shape[0], self.n_states
        alpha = np.empty((T, N))
        c = np.empty(T)
        a = self.pi * self.B[:, obs[0]]
        for t in range(T):
            if t:
                a = (alpha[t - 1] @ self.A) * self.B[:, obs[t]]
            s = a.sum()
            c[t] = s
            alpha[t] = a / s if s > 0.0 else 0.0
        return alpha, c

    def backward(self, obs: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Scaled backward pass using the forward pass's coefficients: beta_hat (T, N)."""
        obs = _as_obs(obs, self.n_symbols)
        T = obs.shape[0]
        beta = np.ones((T, self.n_states))
        for t in range(T - 2, -1, -1):
            beta[t] = self.A @ (self.B[:, obs[t + 1]] * beta[t + 1])
            beta[t] = beta[t] / c[t + 1] if c[t + 1] > 0.0 else 0.0
        return beta

    def log_likelihood(self, obs: np.ndarray) -> float:
        """log P(obs | model); -inf when the sequence is impossible."""
        _, c = self.forward(obs)
        with np.errstate(divide="ignore"):
            return float(np.sum(np.log(c)))

    def score_windows(self, windows: np.ndarray) -> np.ndarray:
        """log P of each row of an (S, T) array of equal-length windows -> (S,)."""
        bank = HMMBank.from_models([self])
        return bank.loglik(windows)[0]


def _as_obs(obs: np.ndarray, n_symbols: int) -> np.ndarray:
    obs = np.asarray(obs)
    if obs.ndim != 1 or obs.shape[0] == 0:
        raise ValueError(f"an observation sequence must be a non-empty 1-d array, got shape {obs.shape}")
    if not np.issubdtype(obs.dtype, np.integer):
        raise ValueError("observations must be integer codeword indices")
    if obs.min() < 0 or obs.max() >= n_symbols:
        raise ValueError(f"observation symbols must lie in [0, {n_symbols})")
    return obs.astype(np.int64)


class HMMBank:
    """Several HMMs with the same number of states and symbols, scored together.

    The online segmenter asks "how well does each primitive explain the next
    L frames, for every candidate L?". One stacked forward pass over the
    longest candidate answers it for all models and all lengths at once.
    """

    def __init__(self, pi: np.ndarray, A: np.ndarray, B: np.ndarray) -> None:
        self.pi = np.ascontiguousarray(pi, dtype=float)  # (P, N)
        self.A = np.ascontiguousarray(A, dtype=float)  # (P, N, N)
        self.B = np.ascontiguousarray(B, dtype=float)  # (P, N, M)
        # symbol-major copy so the per-step emission lookup is a view, not a gather
        self._Bt = np.ascontiguousarray(self.B.transpose(2, 0, 1))  # (M, P, N)

    @classmethod
    def from_models(cls, models: Sequence[DiscreteHMM]) -> "HMMBank":
        if not models:
            raise ValueError("an HMM bank needs at least one model")
        shapes = {(m.n_states, m.n_symbols) for m in models}
        if len(shapes) != 1:
            raise ValueError(f"all models in a bank must share (states, symbols); got {sorted(shapes)}")
        return cls(np.stack([m.pi for m in models]), np.stack([m.A for m in models]),
                   np.stack([m.B for m in models]))

    @property
    def n_models(self) -> int:
        return int(self.pi.shape[0])

    @property
    def n_symbols(self) -> int:
        return int(self.B.shape[2])

    def model(self, i: int) -> DiscreteHMM:
        return DiscreteHMM(self.pi[i].copy(), self.A[i].copy(), self.B[i].copy())

    def prefix_loglik(self, obs: np.ndarray) -> np.ndarray:
        """(P, T): entry [p, L-1] is log P(obs[:L] | model p) for every prefix length L."""
        obs = _as_obs(obs, self.n_symbols)
        T = obs.shape[0]
        c = np.empty((T, self.n_models))
        a = self.pi * self._Bt[obs[0]]
        A = self.A
        Bt = self._Bt
        for t in range(T):
            if t:
                a = np.matmul(a[:, None, :], A)[:, 0, :] * Bt[obs[t]]
            s = a.sum(1)
            c[t] = s
            a = a / np.where(s > 0.0, s, 1.0)[:, None]
        with np.errstate(divide="ignore"):
            return np.cumsum(np.log(c), axis=0).T

    def loglik(self, windows: np.ndarray) -> np.ndarray:
        """(P, S): log P of each of S equal-length windows (S, T) under each model."""
        W = np.asarray(windows)
        if W.ndim != 2 or W.shape[1] == 0:
            raise ValueError(f"windows must be a non-empty (S, T) array, got shape {W.shape}")
        if not np.issubdtype(W.dtype, np.integer) or W.min() < 0 or W.max() >= self.n_symbols:
            raise ValueError(f"window symbols must be integers in [0, {self.n_symbols})")
        S, T = W.shape
        Bt = self._Bt  # (M, P, N)
        a = self.pi[:, None, :] * Bt[W[:, 0]].transpose(1, 0, 2)  # (P, S, N)
        logc = np.zeros((self.n_models, S))
        for t in range(T):
            if t:
                a = np.matmul(a, self.A) * Bt[W[:, t]].transpose(1, 0, 2)
            s = a.sum(2)
            with np.errstate(divide="ignore"):
                logc += np.log(s)
            a = a / np.where(s > 0.0, s, 1.0)[:, :, None]
        return logc


# ---------------------------------------------------------------- training


def _pad(seqs: Sequence[np.ndarray], n_symbols: int) -> tuple[np.ndarray, np.ndarray]:
    seqs = [_as_obs(s, n_symbols) for s in seqs]
    if not seqs:
        raise ValueError("Baum-Welch needs at least one sequence")
    T = max(s.shape[0] for s in seqs)
    obs = np.zeros((len(seqs), T), dtype=np.int64)
    mask = np.zeros((len(seqs), T), dtype=bool)
    for i, s in enumerate(seqs):
        obs[i, : s.shape[0]] = s
        mask[i, : s.shape[0]] = True
    return obs, mask


def _forward_backward_batch(model: DiscreteHMM, obs: np.ndarray, mask: np.ndarray):
    """Masked scaled forward-backward over a padded batch (S, T).

    Past a sequence's end alpha is carried unchanged with c = 1 and beta stays
    1, so padded steps contribute nothing. Returns alpha (T,S,N), beta
    (T,S,N), c (T,S).
    """
    S, T = obs.shape
    N = model.n_states
    Bo = model.B[:, obs].transpose(2, 1, 0)  # (T, S, N): B[j, obs[s, t]]
    m = mask.T  # (T, S)
    alpha = np.empty((T, S, N))
    c = np.ones((T, S))
    a = model.pi[None, :] * Bo[0]
    for t in range(T):
        if t:
            a_new = (alpha[t - 1] @ model.A) * Bo[t]
            a = np.where(m[t][:, None], a_new, alpha[t - 1])
        s = a.sum(1)
        s = np.where(m[t], s, 1.0)
        c[t] = s
        alpha[t] = a / np.where(s > 0.0, s, 1.0)[:, None]
    beta = np.ones((T, S, N))
    for t in range(T - 2, -1, -1):
        b = (Bo[t + 1] * beta[t + 1]) @ model.A.T / np.where(c[t + 1] > 0.0, c[t + 1], 1.0)[:, None]
        beta[t] = np.where(m[t + 1][:, None], b, 1.0)
    return alpha, beta, c, Bo


def total_log_likelihood(model: DiscreteHMM, seqs: Sequence[np.ndarray]) -> float:
    """Sum of log P(seq) over several sequences."""
    obs, mask = _pad(seqs, model.n_symbols)
    _, _, c, _ = _forward_backward_batch(model, obs, mask)
    with np.errstate(divide="ignore"):
        return float(np.sum(np.log(c)))


def apply_emission_floor(B: np.ndarray, floor: float) -> np.ndarray:
    """Mix B with the uniform-ish floor so every entry >= floor and rows still sum to 1."""
    M = B.shape[-1]
    if floor <= 0.0:
        return B
    if floor * M >= 1.0:
        raise ValueError(f"emission floor {floor} too large for {M} symbols (needs floor * M < 1)")
    return B * (1.0 - floor * M) + floor


def initial_model(seqs: Sequence[np.ndarray], n_symbols: int, params: HMMParams) -> DiscreteHMM:
    """Random pi and A (seeded); emissions from the codeword statistics of the data.

    State j starts with the codeword histogram of the j-th time slice of every
    sequence, so the states start different (identical emission rows would
    stay identical under Baum-Welch forever) and roughly in execution order.
    """
    rng = np.random.default_rng(params.seed)
    N = params.n_states
    pi = rng.dirichlet(np.ones(N))
    A = rng.dirichlet(np.ones(N), size=N)
    counts = np.full((N, n_symbols), 1e-3)
    for s in seqs:
        s = _as_obs(s, n_symbols)
        slot = np.minimum((np.arange(s.shape[0]) * N) // s.shape[0], N - 1)
        np.add.at(counts, (slot, s), 1.0)
    # states whose slice saw nothing (short sequences) fall back to the whole histogram
    total = counts.sum(0)
    empty = counts.sum(1) <= 1e-3 * n_symbols + 1e-12
    counts[empty] = total
    counts = counts * (1.0 + 0.05 * rng.random(counts.shape))
    B = counts / counts.sum(1, keepdims=True)
    B = apply_emission_floor(B, params.emission_floor)
    return DiscreteHMM(pi, A, B)


@dataclass(frozen=True)
class FitResult:
    model: DiscreteHMM
    log_likelihoods: tuple[float, ...]  # total log-likelihood of the data under each iterate
    converged: bool


def baum_welch(seqs: Sequence[np.ndarray], n_symbols: int, params: HMMParams = HMMParams(),
               init: DiscreteHMM | None = None) -> FitResult:
    """Re-estimate an HMM from several sequences (EM).

    The returned model is the last one whose log-likelihood was evaluated
    (so ``log_likelihoods[-1]`` is the returned model's). With
    ``emission_floor = 0`` this is plain EM and the log-likelihood never
    decreases; with a floor each M-step is followed by the floor mix.
    """
    obs, mask = _pad(seqs, n_symbols)
    model = init if init is not None else initial_model(seqs, n_symbols, params)
    if model.n_symbols != n_symbols:
        raise ValueError(f"initial model has {model.n_symbols} symbols, data uses {n_symbols}")
    N = model.n_states
    flat_obs = obs[mask]
    history: list[float] = []
    converged = False
    prev_model: DiscreteHMM | None = None
    for it in range(params.max_iter + 1):
        alpha, beta, c, Bo = _forward_backward_batch(model, obs, mask)
        with np.errstate(divide="ignore"):
            ll = float(np.sum(np.log(c)))
        if not np.isfinite(ll):
            raise ValueError("training data impossible under the current model (zero emission probability); "
                             "use emission_floor > 0")
        if history and ll < history[-1] and prev_model is not None:
            # a floored M-step can step back a little: keep the better model and stop
            model = prev_model
            converged = True
            break
        improved = not history or ll - history[-1] >= params.tol
        history.append(ll)
        if not improved:
            converged = True
            break
        if it == params.max_iter:
            break
        gamma = alpha * beta  # (T, S, N)
        norm = gamma.sum(2, keepdims=True)
        gamma = gamma / np.where(norm > 0.0, norm, 1.0)
        m = mask.T
        # transitions: xi summed over sequences and valid steps t -> t+1
        w = Bo[1:] * beta[1:] / np.where(c[1:] > 0, c[1:], 1.0)[:, :, None]  # (T-1, S, N)
        w = w * m[1:][:, :, None]
        xi = model.A * np.einsum("tsi,tsj->ij", alpha[:-1], w)
        row = xi.sum(1, keepdims=True)
        A_new = np.where(row > 0.0, xi / np.where(row > 0.0, row, 1.0), model.A)
        pi_new = gamma[0].sum(0)
        pi_new = pi_new / pi_new.sum()
        g = gamma.transpose(1, 0, 2)[mask]  # (n_valid, N)
        counts = np.stack([np.bincount(flat_obs, weights=g[:, j], minlength=n_symbols) for j in range(N)])
        rows = counts.sum(1, keepdims=True)
        B_new = np.where(rows > 0.0, counts / np.where(rows > 0.0, rows, 1.0), model.B)
        B_new = apply_emission_floor(B_new, params.emission_floor)
        prev_model = model
        model = DiscreteHMM(pi_new, A_new / A_new.sum(1, keepdims=True), B_new / B_new.sum(1, keepdims=True))
    return FitResult(model, tuple(history), converged)
