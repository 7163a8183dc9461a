"""QPropPolicy.forward: SB3's ActorCriticPolicy.forward, with the diagonal Gaussian computed in place."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy

from sb3_qprop import QProp, QPropPolicy


def _sb3_forward(policy, obs: th.Tensor, deterministic: bool, seed: int) -> tuple[th.Tensor, ...]:
    """:return: SB3's forward from generator state ``seed``, and the generator's next draw after it"""
    th.manual_seed(seed)
    with th.no_grad():
        return (*ActorCriticPolicy.forward(policy, obs, deterministic), th.rand(1))


def _forward(policy, obs: th.Tensor, deterministic: bool, seed: int) -> tuple[th.Tensor, ...]:
    """:return: QPropPolicy's forward from generator state ``seed``, and the generator's next draw after it"""
    th.manual_seed(seed)
    with th.no_grad():
        return (*policy(obs, deterministic), th.rand(1))


def _assert_same_outputs(got: tuple[th.Tensor, ...], expected: tuple[th.Tensor, ...]) -> None:
    """Actions, values, log-probabilities and the generator's next draw: equal bit for bit, with the same shapes."""
    for name, first, second in zip(("actions", "values", "log_prob", "next draw"), got, expected, strict=True):
        assert first.shape == second.shape, name
        assert th.equal(first, second), name


def _box_policy(action_shape: tuple[int, ...], **kwargs) -> QPropPolicy:
    observation_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, action_shape, dtype=np.float32)
    return QPropPolicy(observation_space, action_space, lambda _: 1e-3, **kwargs)


@pytest.mark.parametrize("deterministic", [False, True])
@pytest.mark.parametrize(
    "action_shape, policy_kwargs",
    [
        ((1,), None),
        ((3,), dict(share_features_extractor=False)),
        ((2, 2), dict(log_std_init=-1.3, net_arch=[16])),
    ],
    ids=["default", "separate_extractors", "matrix_actions"],
)
def test_forward_equals_sb3_forward(action_shape, policy_kwargs, deterministic):
    """
    Same actions, values and log-probabilities as SB3's forward, bit for bit, from the same random generator state,
    and the same number of random draws (the generator's next draw after the call is the same).
    """
    policy = _box_policy(action_shape, **(policy_kwargs or {}))
    policy.set_training_mode(False)
    with th.no_grad():  # a log_std that is not all equal, so that each action dimension has its own sigma
        policy.log_std.add_(th.linspace(-0.5, 0.5, policy.log_std.numel()))
    for batch, seed in [(1, 0), (2, 1), (257, 2)]:
        obs = th.randn(batch, 3)
        expected = _sb3_forward(policy, obs, deterministic, seed)
        got = _forward(policy, obs, deterministic, seed)
        _assert_same_outputs(got, expected)
        assert got[0].shape == (batch, *action_shape)
    # the sampled actions do move with the generator's state
    assert not th.equal(_forward(policy, obs, False, 3)[0], _forward(policy, obs, False, 4)[0])


def test_forward_in_qprop_rollouts():
    """The policy QProp builds (Pendulum) gives SB3's forward too, the way collect_rollouts calls it."""
    policy = QProp("MlpPolicy", "Pendulum-v1", n_steps=64, seed=0).policy
    policy.set_training_mode(False)
    obs = th.randn(2, 3)
    _assert_same_outputs(_forward(policy, obs, False, 5), _sb3_forward(policy, obs, False, 5))


def test_forward_with_gsde_is_sb3_forward():
    """gSDE (StateDependentNoiseDistribution; QProp itself does not use it) is left to SB3's forward."""
    policy = _box_policy((2,), use_sde=True)
    policy.reset_noise()
    obs = th.randn(4, 3)
    _assert_same_outputs(_forward(policy, obs, False, 0), _sb3_forward(policy, obs, False, 0))


@pytest.mark.parametrize(
    "parameter, value, match",
    [("action_net.bias", float("nan"), "loc"), ("log_std", float("nan"), "scale"), ("log_std", -200.0, "scale")],
    ids=["nan_mean", "nan_sigma", "zero_sigma"],
)
def test_invalid_distribution_raises_torch_error(parameter, value, match):
    """
    With torch's argument checks on (its default), a NaN mean or a NaN or zero sigma raises torch's error, as SB3's
    forward does, instead of returning NaN actions or log-probabilities.
    """
    policy = _box_policy((3,))
    with th.no_grad():
        policy.get_parameter(parameter).fill_(value)
    with pytest.raises(ValueError, match=match):
        _forward(policy, th.zeros(2, 3), False, 0)
