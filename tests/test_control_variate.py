import pytest
import torch as th

from sb3_qprop.common.control_variate import (
    control_variate_stats,
    control_variate_weights,
    cross_fitted_eta,
    fold_index,
    learning_signal,
    taylor_advantage,
)


def test_taylor_advantage_hand_computed():
    grad = th.tensor([[1.0, 2.0], [-1.0, 0.5]])
    actions = th.tensor([[0.5, 1.0], [2.0, 2.0]])
    means = th.tensor([[0.0, 0.0], [1.0, 0.0]])
    # row 0: 1*0.5 + 2*1 = 2.5 ; row 1: -1*1 + 0.5*2 = 0
    assert th.allclose(taylor_advantage(grad, actions, means), th.tensor([2.5, 0.0]))


def test_eta_rules_hand_computed():
    adv = th.tensor([1.0, -2.0, 3.0, 0.0, -1.0])
    taylor = th.tensor([0.5, 1.0, -1.0, 2.0, -3.0])
    # covariance estimates A_hat * A_bar: [0.5, -2, -3, 0, 3]
    assert control_variate_weights(adv, taylor, "standard").tolist() == [1, 1, 1, 1, 1]
    assert control_variate_weights(adv, taylor, "none").tolist() == [0, 0, 0, 0, 0]
    assert control_variate_weights(adv, taylor, "conservative").tolist() == [1, 0, 0, 0, 1]
    assert control_variate_weights(adv, taylor, "aggressive").tolist() == [1, -1, -1, 0, 1]
    with pytest.raises(ValueError, match="eta_mode"):
        control_variate_weights(adv, taylor, "fully_adaptive")


def test_learning_signal_scaling():
    adv = th.tensor([1.0, 2.0, 3.0, 6.0])
    taylor = th.tensor([1.0, 0.0, 1.0, 2.0])
    eta = th.tensor([1.0, 1.0, 0.0, 1.0])
    raw = th.tensor([0.0, 2.0, 3.0, 4.0])  # adv - eta * taylor

    signal, scale = learning_signal(adv, taylor, eta, normalize=False)
    assert th.allclose(signal, raw) and scale == 1.0

    signal, scale = learning_signal(adv, taylor, eta, normalize=True, consistent_scaling=True)
    std = raw.std().item()
    assert th.allclose(signal, (raw - raw.mean()) / std, atol=1e-6)
    # the analytic term is divided by the same std as the learning signal
    assert scale == pytest.approx(1.0 / std, rel=1e-6)

    _, scale = learning_signal(adv, taylor, eta, normalize=True, consistent_scaling=False)
    assert scale == 1.0


def test_control_variate_stats():
    adv = th.tensor([1.0, -1.0, 2.0, -2.0])
    stats = control_variate_stats(adv, adv.clone(), th.ones(4))
    assert stats.correlation == pytest.approx(1.0)
    assert stats.variance_ratio == pytest.approx(0.0)
    assert stats.active_fraction == 1.0
    stats = control_variate_stats(adv, -adv, th.tensor([0.0, 0.0, 1.0, 0.0]))
    assert stats.correlation == pytest.approx(-1.0)
    assert stats.active_fraction == 0.25
    # residual [1, -1, 4, -2]: unbiased var = 21 / 3 = 7 against var(adv) = 10 / 3
    assert stats.variance_ratio == pytest.approx(7 / (10 / 3))


def test_fold_index_matches_tensor_split():
    for n_samples, n_folds in [(10, 4), (32, 8), (2048, 8), (9, 9)]:
        folds = fold_index(n_samples, n_folds)
        sizes = [len(part) for part in th.arange(n_samples).tensor_split(n_folds)]
        assert th.bincount(folds, minlength=n_folds).tolist() == sizes
        assert bool((folds.diff() >= 0).all())  # contiguous


def test_cross_fitted_eta_hand_computed():
    adv = th.tensor([1.0, 2.0, -1.0, 4.0, 0.0, 3.0])
    taylor = th.tensor([1.0, 1.0, 2.0, 1.0, 0.0, 0.0])
    # folds {0, 1}, {2, 3}, {4, 5}: per fold sum(A B) = 3, 2, 0 and sum(B^2) = 2, 5, 0
    eta = cross_fitted_eta(adv, taylor, 3)
    assert th.allclose(eta.per_fold, th.tensor([2 / 5, 3 / 2, 5 / 7]).clamp(0, 1))
    assert th.equal(eta.per_sample, eta.per_fold.repeat_interleave(2))
    # gradient level: weights w scale each sample's terms
    weights = th.tensor([1.0, 1.0, 1.0, 3.0, 1.0, 1.0])
    weighted = cross_fitted_eta(adv, taylor, 3, weights)
    assert th.allclose(weighted.per_fold, th.tensor([(-2 + 12) / (4 + 3), 3 / 2, (3 + 10) / (2 + 7)]).clamp(0, 1))
    # a negative covariance clips to 0; other folds without A_bar give 0
    assert cross_fitted_eta(-adv, taylor, 3).per_fold.tolist() == [0, 0, 0]
    assert cross_fitted_eta(adv, th.tensor([1.0, 1.0, 0.0, 0.0, 0.0, 0.0]), 3).per_fold[0].item() == 0
    with pytest.raises(ValueError, match="2 folds"):
        cross_fitted_eta(adv, taylor, 1)
    with pytest.raises(ValueError, match="one sample per fold"):
        cross_fitted_eta(adv, taylor, 7)


def test_cross_fitted_eta_ignores_its_own_fold():
    """eta*_k depends on the other folds only: changing fold k's samples leaves eta*_k as it was."""
    generator = th.Generator().manual_seed(0)
    adv, taylor = th.randn(64, generator=generator), th.randn(64, generator=generator)
    before = cross_fitted_eta(adv, taylor, 8).per_fold
    changed_adv, changed_taylor = adv.clone(), taylor.clone()
    changed_adv[16:24] = 5 * th.randn(8, generator=generator)
    changed_taylor[16:24] = changed_adv[16:24]  # fold 2 now agrees perfectly
    after = cross_fitted_eta(changed_adv, changed_taylor, 8).per_fold
    assert after[2].item() == before[2].item()
    assert not th.allclose(after[[0, 1, 3, 4, 5, 6, 7]], before[[0, 1, 3, 4, 5, 6, 7]])


def test_cross_fitted_eta_from_a_useless_and_an_exact_critic():
    """
    A_bar unrelated to A_hat gives eta* near 0; the A_bar of an exact critic on a quadratic bandit gives eta* near 1
    (A_hat = A_bar - |a - mu|^2 + tr Sigma there, and the quadratic part is uncorrelated with the linear one).
    """
    generator = th.Generator().manual_seed(0)
    deviation = 0.5 * th.randn(4096, 2, generator=generator)  # a - mu, sigma = 0.5
    action_gradient = th.tensor([2.0, -1.0])  # -2 (mu - target) of the exact Q at the mean
    exact_taylor = deviation @ action_gradient
    adv = exact_taylor - deviation.square().sum(dim=1) + 0.5
    assert (cross_fitted_eta(adv, exact_taylor, 8).per_fold - 1).abs().max().item() < 0.05
    useless_taylor = (0.5 * th.randn(4096, 2, generator=generator)) @ action_gradient
    assert cross_fitted_eta(adv, useless_taylor, 8).per_fold.max().item() < 0.05
