import pytest
import torch as th

from sb3_qprop.common.control_variate import (
    control_variate_stats,
    control_variate_weights,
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
