"""Discrete HMM: scaled forward-backward against brute force and hmmlearn, Baum-Welch behaviour."""

import itertools

import numpy as np
import pytest

from protege.agents.recognition.hmm import (DiscreteHMM, HMMBank, HMMParams, apply_emission_floor, baum_welch,
                                initial_model, total_log_likelihood)


def _random_model(rng, n, m):
    return DiscreteHMM(rng.dirichlet(np.ones(n)), rng.dirichlet(np.ones(n), size=n), rng.dirichlet(np.ones(m), size=n))


def _brute_force(model, obs):
    total = 0.0
    for path in itertools.product(range(model.n_states), repeat=len(obs)):
        p = model.pi[path[0]] * model.B[path[0], obs[0]]
        for t in range(1, len(obs)):
            p *= model.A[path[t - 1], path[t]] * model.B[path[t], obs[t]]
        total += p
    return np.log(total)


@pytest.mark.parametrize("n,m,T,seed", [(1, 3, 4, 0), (2, 3, 6, 1), (3, 4, 5, 2), (3, 2, 7, 3)])
def test_forward_matches_brute_force_enumeration(n, m, T, seed):
    rng = np.random.default_rng(seed)
    model = _random_model(rng, n, m)
    obs = rng.integers(0, m, T)
    assert model.log_likelihood(obs) == pytest.approx(_brute_force(model, obs), rel=1e-12)


def test_backward_is_consistent_with_forward():
    rng = np.random.default_rng(4)
    model = _random_model(rng, 3, 5)
    obs = rng.integers(0, 5, 40)
    alpha, c = model.forward(obs)
    beta = model.backward(obs, c)
    gamma = alpha * beta
    assert np.allclose(gamma.sum(1), 1.0)  # scaled posteriors are normalised at every t
    # P(O) from the backward side: sum_i pi_i b_i(o_0) beta_0(i) (unscaled) = prod c_t
    p0 = np.sum(model.pi * model.B[:, obs[0]] * beta[0]) / c[0]
    assert p0 == pytest.approx(1.0)


def test_long_sequence_does_not_underflow():
    rng = np.random.default_rng(5)
    model = _random_model(rng, 4, 8)
    obs = rng.integers(0, 8, 5000)
    ll = model.log_likelihood(obs)
    assert np.isfinite(ll) and ll < -1000


def test_forward_agrees_with_hmmlearn():
    hmm = pytest.importorskip("hmmlearn.hmm")
    rng = np.random.default_rng(6)
    model = _random_model(rng, 4, 6)
    ref = hmm.CategoricalHMM(n_components=4, n_features=6, init_params="", params="")
    ref.startprob_, ref.transmat_, ref.emissionprob_ = model.pi, model.A, model.B
    for T in (1, 3, 12, 200):
        obs = rng.integers(0, 6, T)
        assert model.log_likelihood(obs) == pytest.approx(ref.score(obs.reshape(-1, 1)), rel=1e-6)
    seqs = [rng.integers(0, 6, rng.integers(2, 30)) for _ in range(20)]
    X = np.concatenate(seqs).reshape(-1, 1)
    assert total_log_likelihood(model, seqs) == pytest.approx(ref.score(X, [len(s) for s in seqs]), rel=1e-6)


def test_baum_welch_log_likelihood_is_monotone_without_floor():
    rng = np.random.default_rng(7)
    truth = _random_model(rng, 3, 5)
    seqs = [_sample(truth, rng, int(rng.integers(5, 40))) for _ in range(30)]
    fit = baum_welch(seqs, 5, HMMParams(n_states=3, emission_floor=0.0, max_iter=60, tol=1e-8, seed=1))
    ll = np.array(fit.log_likelihoods)
    assert len(ll) > 5
    assert np.all(np.diff(ll) >= -1e-7)
    assert ll[-1] > ll[0]
    assert ll[-1] == pytest.approx(total_log_likelihood(fit.model, seqs))


def test_baum_welch_reaches_hmmlearn_log_likelihood_from_the_same_start():
    hmm = pytest.importorskip("hmmlearn.hmm")
    rng = np.random.default_rng(8)
    truth = _random_model(rng, 3, 6)
    seqs = [_sample(truth, rng, int(rng.integers(8, 30))) for _ in range(40)]
    params = HMMParams(n_states=3, emission_floor=0.0, max_iter=50, tol=1e-4, seed=3)
    start = initial_model(seqs, 6, params)
    ours = baum_welch(seqs, 6, params, init=start)
    ref = hmm.CategoricalHMM(n_components=3, n_features=6, init_params="", params="ste", n_iter=50, tol=1e-4)
    ref.startprob_, ref.transmat_, ref.emissionprob_ = start.pi.copy(), start.A.copy(), start.B.copy()
    X = np.concatenate(seqs).reshape(-1, 1)
    lengths = [len(s) for s in seqs]
    ref.fit(X, lengths)
    theirs = ref.score(X, lengths)
    mine = total_log_likelihood(ours.model, seqs)
    assert abs(mine - theirs) <= 0.01 * abs(theirs)
    assert mine > total_log_likelihood(start, seqs)


def test_emission_floor_keeps_unseen_codewords_possible():
    rng = np.random.default_rng(9)
    seqs = [rng.integers(0, 3, 20) for _ in range(10)]  # symbols 3 and 4 never seen
    fit = baum_welch(seqs, 5, HMMParams(n_states=2, emission_floor=1e-3))
    assert fit.model.B.min() >= 1e-3 - 1e-12
    assert np.isfinite(fit.model.log_likelihood(np.array([4, 4, 3])))
    bare = baum_welch(seqs, 5, HMMParams(n_states=2, emission_floor=0.0))
    assert bare.model.log_likelihood(np.array([4, 4, 3])) == -np.inf
    with pytest.raises(ValueError):
        apply_emission_floor(np.full((1, 10), 0.1), 0.2)


def test_training_is_seeded():
    rng = np.random.default_rng(10)
    seqs = [rng.integers(0, 4, 15) for _ in range(10)]
    a = baum_welch(seqs, 4, HMMParams(seed=5)).model
    b = baum_welch(seqs, 4, HMMParams(seed=5)).model
    c = baum_welch(seqs, 4, HMMParams(seed=6)).model
    assert np.array_equal(a.A, b.A) and np.array_equal(a.B, b.B)
    assert not np.allclose(a.A, c.A)


def test_initial_emissions_follow_the_data_and_differ_between_states():
    # each sequence runs 0 0 0 then 2 2 2: the first state should favour 0, the last 2
    seqs = [np.array([0, 0, 0, 2, 2, 2])] * 10
    m = initial_model(seqs, 3, HMMParams(n_states=2))
    assert m.B[0].argmax() == 0 and m.B[1].argmax() == 2
    assert m.B[:, 1].max() < 0.05  # never seen: only smoothing mass


def test_bank_scores_every_prefix_and_window_like_single_models():
    rng = np.random.default_rng(11)
    models = [_random_model(rng, 3, 7) for _ in range(4)]
    bank = HMMBank.from_models(models)
    obs = rng.integers(0, 7, 12)
    pre = bank.prefix_loglik(obs)
    for p, m in enumerate(models):
        for L in (1, 5, 12):
            assert pre[p, L - 1] == pytest.approx(m.log_likelihood(obs[:L]), rel=1e-10)
    W = rng.integers(0, 7, (30, 9))
    ll = bank.loglik(W)
    assert ll.shape == (4, 30)
    assert ll[2, 7] == pytest.approx(models[2].log_likelihood(W[7]), rel=1e-10)
    assert np.allclose(models[1].score_windows(W), ll[1])


def test_invalid_models_and_observations_are_rejected():
    with pytest.raises(ValueError):
        DiscreteHMM(np.array([0.5, 0.5]), np.array([[0.9, 0.2], [0.5, 0.5]]), np.full((2, 2), 0.5))
    with pytest.raises(ValueError):
        DiscreteHMM(np.array([1.0]), np.array([[1.0]]), np.array([[0.5, 0.5], [0.5, 0.5]]))
    m = DiscreteHMM(np.array([1.0]), np.array([[1.0]]), np.array([[0.5, 0.5]]))
    with pytest.raises(ValueError):
        m.log_likelihood(np.array([0, 2]))
    with pytest.raises(ValueError):
        m.log_likelihood(np.array([0.0, 1.0]))
    with pytest.raises(ValueError):
        HMMBank.from_models([m, DiscreteHMM(np.array([1.0]), np.array([[1.0]]), np.array([[0.2, 0.3, 0.5]]))])
    with pytest.raises(ValueError):
        HMMParams(n_states=0)


def _sample(model, rng, T):
    s = rng.choice(model.n_states, p=model.pi)
    out = []
    for _ in range(T):
        out.append(rng.choice(model.n_symbols, p=model.B[s]))
        s = rng.choice(model.n_states, p=model.A[s])
    return np.array(out)
