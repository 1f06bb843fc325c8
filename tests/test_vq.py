"""LBG vector quantiser: splitting from a zero centroid, codebook size, distortion, nearest-codeword coding."""

import numpy as np
import pytest

from protege.agents.recognition.vq import Codebook, VQParams, _lloyd, train_codebook


def _symmetric_clusters(rng, n=200):
    centres = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    X = np.concatenate([c + 0.05 * rng.standard_normal((n, 3)) for c in centres])
    return X - X.mean(0)  # exactly zero mean: the first centroid is the zero vector


def test_zero_mean_data_splits_from_a_zero_centroid():
    X = _symmetric_clusters(np.random.default_rng(0))
    cb, trace = train_codebook(X, VQParams(size=4))
    assert trace.sizes == (1, 2, 4)
    assert cb.size == 4
    # the four codewords sit on the four clusters (a multiplicative split would leave them at 0)
    words = cb.codewords()
    for c in ([1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]):
        assert np.min(np.linalg.norm(words - np.array(c, float), axis=1)) < 0.1


@pytest.mark.parametrize("size", [1, 2, 5, 8, 13, 16])
def test_codebook_has_the_requested_size(size):
    X = np.random.default_rng(1).standard_normal((500, 3))
    cb, trace = train_codebook(X, VQParams(size=size))
    assert cb.size == size
    assert trace.sizes[-1] == size
    assert len(np.unique(cb.quantize(X))) == size  # no empty cell


def test_size_is_capped_by_distinct_points():
    X = np.repeat(np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [5.0, 5.0, 5.0]]), 20, axis=0)
    cb, _ = train_codebook(X, VQParams(size=16))
    assert cb.size == 3
    assert len(np.unique(cb.quantize(X))) == 3


def test_distortion_non_increasing_over_split_rounds():
    X = np.random.default_rng(2).standard_normal((800, 3)) * np.array([0.005, 0.001, 0.04])
    _, trace = train_codebook(X, VQParams(size=32))
    d = np.array(trace.distortions)
    assert len(d) == 6
    assert np.all(np.diff(d) <= 1e-12)
    assert d[-1] < 0.5 * d[0]


def test_constant_feature_is_not_divided_by_zero():
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.standard_normal(100), np.zeros(100), rng.standard_normal(100)])
    cb, _ = train_codebook(X, VQParams(size=4))
    assert cb.std[1] == 1.0
    assert np.all(np.isfinite(cb.centroids))


def test_quantize_returns_nearest_codeword_in_whitened_space():
    rng = np.random.default_rng(4)
    X = rng.standard_normal((300, 3)) * np.array([1.0, 10.0, 0.1])
    cb, _ = train_codebook(X, VQParams(size=8))
    Y = rng.standard_normal((50, 3)) * np.array([1.0, 10.0, 0.1])
    W = (Y - cb.mean) / cb.std
    brute = np.argmin(((W[:, None, :] - cb.centroids[None]) ** 2).sum(2), axis=1)
    assert np.array_equal(cb.quantize(Y), brute)
    with pytest.raises(ValueError):
        cb.quantize(np.zeros((2, 2)))


def test_lloyd_repairs_an_empty_cell():
    rng = np.random.default_rng(5)
    W = rng.standard_normal((200, 2))
    C = np.array([[0.0, 0.0], [0.1, 0.0], [100.0, 100.0]])  # the far codeword owns no point
    C2, codes, _ = _lloyd(W, C, VQParams())
    assert np.bincount(codes, minlength=3).min() > 0
    assert np.all(np.abs(C2) < 10)


def test_bad_input_and_params_are_rejected():
    with pytest.raises(ValueError):
        VQParams(size=0)
    with pytest.raises(ValueError):
        train_codebook(np.zeros((0, 3)))
    with pytest.raises(ValueError):
        train_codebook(np.array([[np.nan, 0.0, 0.0]]))
    assert isinstance(train_codebook(np.ones((3, 3)))[0], Codebook)
