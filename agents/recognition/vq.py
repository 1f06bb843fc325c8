"""Binary-split (LBG) vector quantiser for the per-frame pose changes.

The discrete HMMs need symbols; the codebook turns each (dx, dy, dtheta)
change into the index of its nearest codeword. Features are whitened first
(per-feature mean and standard deviation) because metres and radians are not
comparable. Splitting is additive (c +/- eps * scale): a multiplicative split
c * (1 +/- eps) would leave a zero centroid -- the whitened data mean -- stuck.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VQParams:
    size: int = 16  # requested number of codewords (any >= 1; powers of two split evenly)
    split_eps: float = 0.2  # split offset, in units of the cell's per-feature std (whitened)
    rel_tol: float = 1e-4  # Lloyd stops when the relative distortion drop falls below this
    max_iter: int = 100  # Lloyd iterations per split round, at most
    min_std: float = 1e-9  # a feature with std below this is not scaled (avoids divide by zero)

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"VQParams.size must be >= 1, got {self.size}")
        if self.split_eps <= 0.0:
            raise ValueError("VQParams.split_eps must be > 0")
        if self.rel_tol < 0.0 or self.max_iter < 1:
            raise ValueError("VQParams.rel_tol must be >= 0 and max_iter >= 1")


@dataclass(frozen=True)
class Codebook:
    """Whitening plus codewords (in whitened units)."""

    mean: np.ndarray  # (d,)
    std: np.ndarray  # (d,), already guarded (never 0)
    centroids: np.ndarray  # (k, d), whitened

    @property
    def size(self) -> int:
        return int(self.centroids.shape[0])

    @property
    def dim(self) -> int:
        return int(self.centroids.shape[1])

    def whiten(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        if X.ndim == 1:
            X = X.reshape(1, -1)
        if X.shape[1] != self.dim:
            raise ValueError(f"codebook expects {self.dim} features, got {X.shape[1]}")
        return (X - self.mean) / self.std

    def quantize_with_distance(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest codeword per row and its squared whitened distance."""
        W = self.whiten(X)
        d2 = _sq_distances(W, self.centroids)
        codes = np.argmin(d2, axis=1)
        return codes.astype(np.int64), d2[np.arange(W.shape[0]), codes]

    def quantize(self, X: np.ndarray) -> np.ndarray:
        """Nearest codeword index per row of X (n, d) -> (n,) int."""
        return self.quantize_with_distance(X)[0]

    def codewords(self) -> np.ndarray:
        """Codewords in the original (unwhitened) units."""
        return self.centroids * self.std + self.mean


@dataclass(frozen=True)
class TrainingTrace:
    """What LBG did, for tests and diagnostics: distortion after each split round."""

    sizes: tuple[int, ...]
    distortions: tuple[float, ...]  # mean squared whitened distance


def _sq_distances(W: np.ndarray, C: np.ndarray) -> np.ndarray:
    d2 = (W * W).sum(1)[:, None] - 2.0 * W @ C.T + (C * C).sum(1)[None, :]
    return np.maximum(d2, 0.0)


def _lloyd(W: np.ndarray, C: np.ndarray, params: VQParams) -> tuple[np.ndarray, np.ndarray, float]:
    """Lloyd iterations with empty-cell repair. Returns centroids, codes, mean distortion."""
    prev = np.inf
    for _ in range(params.max_iter):
        d2 = _sq_distances(W, C)
        codes = np.argmin(d2, axis=1)
        dist = d2[np.arange(W.shape[0]), codes]
        counts = np.bincount(codes, minlength=C.shape[0])
        empty = np.flatnonzero(counts == 0)
        if empty.size:
            # move each empty codeword onto the worst-quantised point: it then
            # owns at least that point and distortion cannot rise
            C = C.copy()
            taken: set[int] = set()
            order = np.argsort(-dist)
            it = iter(order)
            for e in empty:
                for idx in it:
                    if idx not in taken and dist[idx] > 0.0:
                        C[e] = W[idx]
                        taken.add(int(idx))
                        break
            d2 = _sq_distances(W, C)
            codes = np.argmin(d2, axis=1)
            dist = d2[np.arange(W.shape[0]), codes]
            counts = np.bincount(codes, minlength=C.shape[0])
        D = float(dist.mean())
        # centroid update (non-empty cells)
        sums = np.zeros_like(C)
        np.add.at(sums, codes, W)
        nz = counts > 0
        C = C.copy()
        C[nz] = sums[nz] / counts[nz, None]
        if prev < np.inf and (prev - D) <= params.rel_tol * max(prev, 1e-300):
            break
        prev = D
    d2 = _sq_distances(W, C)
    codes = np.argmin(d2, axis=1)
    D = float(d2[np.arange(W.shape[0]), codes].mean())
    return C, codes, D


def train_codebook(X: np.ndarray, params: VQParams = VQParams()) -> tuple[Codebook, TrainingTrace]:
    """Train an LBG codebook on X (n, d).

    The codebook holds ``min(params.size, distinct points)`` codewords: more
    codewords than distinct points could only be empty.
    """
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[0] == 0:
        raise ValueError(f"VQ training data must be a non-empty (n, d) array, got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("VQ training data must be finite")
    mean = X.mean(0)
    std = X.std(0)
    std = np.where(std < params.min_std, 1.0, std)
    W = (X - mean) / std
    target = min(params.size, int(np.unique(W, axis=0).shape[0]))

    C = W.mean(0, keepdims=True)
    C, codes, D = _lloyd(W, C, params)
    sizes, dists = [1], [D]
    while C.shape[0] < target:
        k = C.shape[0]
        n_split = min(k, target - k)
        d2 = _sq_distances(W, C)[np.arange(W.shape[0]), codes]
        cell_dist = np.bincount(codes, weights=d2, minlength=k)
        to_split = np.argsort(-cell_dist, kind="stable")[:n_split]
        new = [C[i] for i in range(k) if i not in set(to_split.tolist())]
        for i in to_split:
            members = W[codes == i]
            scale = members.std(0) if members.shape[0] > 1 else np.ones(W.shape[1])
            scale = np.where(scale < 1e-12, 1.0, scale)
            new.append(C[i] + params.split_eps * scale)
            new.append(C[i] - params.split_eps * scale)
        C, codes, D = _lloyd(W, np.array(new), params)
        sizes.append(C.shape[0])
        dists.append(D)
    return Codebook(mean=mean, std=std, centroids=C), TrainingTrace(tuple(sizes), tuple(dists))
