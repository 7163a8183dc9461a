"""QPropPolicy.forward: SB3's ActorCriticPolicy.forward, with the diagonal Gaussian computed in place."""

import gymnasium as gym
import pytest
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy

from sb3_qprop import QProp, QPropPolicy


def _sb3_forward(policy, obs: th.Tensor, deterministic: bool, seed: int) -> tuple[th.Tensor, ...]:
    th.manual_seed(seed)
    with th.no_grad():
        return ActorCriticPolicy.forward(policy, obs, deterministic)


def _forward(policy, obs: th.Tensor, deterministic: bool, seed: int) -> tuple[th.Tensor, ...]:
    th.manual_seed(seed)
    with th.no_grad():
        return policy(obs, deterministic)


@pytest.mark.parametrize("deterministic", [False, True])
@pytest.mark.parametrize(
    "policy_kwargs",
    [None, dict(share_features_extractor=False), dict(log_std_init=-1.3, net_arch=[16])],
    ids=["default", "separate_extractors", "log_std_init"],
)
def test_forward_equals_sb3_forward(policy_kwargs, deterministic):
    """Same actions, values and log-probabilities as SB3's forward, bit for bit, from the same random generator state."""
    model = QProp("MlpPolicy", "Pendulum-v1", n_steps=64, policy_kwargs=policy_kwargs, seed=0)
    policy = model.policy
    policy.set_training_mode(False)
    with th.no_grad():  # a log_std that is not all equal, so that each action dimension has its own sigma
        policy.log_std.add_(th.linspace(-0.5, 0.5, policy.log_std.numel()))
    for batch, seed in [(1, 0), (2, 1), (257, 2)]:
        obs = th.randn(batch, 3)
        expected = _sb3_forward(policy, obs, deterministic, seed)
        got = _forward(policy, obs, deterministic, seed)
        for name, first, second in zip(("actions", "values", "log_prob"), got, expected, strict=True):
            assert first.shape == second.shape, name
            assert th.equal(first, second), name
        after_sb3, after_ours = _sb3_forward(policy, obs, False, 7), _forward(policy, obs, False, 7)
        assert th.equal(after_sb3[0], after_ours[0])  # both drew the same number of random values before
    # the sampled actions do move with the generator's state
    assert not th.equal(_forward(policy, obs, False, 3)[0], _forward(policy, obs, False, 4)[0])


def test_forward_with_gsde_is_sb3_forward():
    """gSDE (StateDependentNoiseDistribution; QProp itself does not use it) is left to SB3's forward."""
    env = gym.make("Pendulum-v1")
    policy = QPropPolicy(env.observation_space, env.action_space, lambda _: 1e-3, use_sde=True)
    policy.reset_noise()
    obs = th.randn(4, 3)
    for first, second in zip(_forward(policy, obs, False, 0), _sb3_forward(policy, obs, False, 0), strict=True):
        assert th.equal(first, second)


def test_non_finite_mean_raises_torch_error():
    """With torch's argument checks on (its default), a NaN mean raises torch's error, as SB3's forward does."""
    model = QProp("MlpPolicy", "Pendulum-v1", n_steps=64, seed=0)
    with th.no_grad():
        model.policy.action_net.bias.fill_(float("nan"))
    with pytest.raises(ValueError, match="loc"):
        _forward(model.policy, th.zeros(2, 3), False, 0)
