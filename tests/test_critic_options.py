"""TD3's remedies for the critic (Fujimoto et al., 2018): clipped double-Q and target policy smoothing."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from torch.nn import functional as F

from sb3_qprop import QProp
from sb3_qprop.common.critic import QNetwork, ensemble_critic_update, polyak_lerp_
from sb3_qprop.common.critic_training import target_policy_noise, train_critic
from sb3_qprop.common.fast_critic import FusedCriticTrainer, supports_fused_update


def test_twin_target_is_the_minimum():
    th.manual_seed(0)
    obs_space, action_space = gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (2,))
    qfs = [QNetwork(obs_space, action_space, [16, 16]) for _ in range(2)]
    targets = [QNetwork(obs_space, action_space, [16, 16]) for _ in range(2)]
    optimizer = th.optim.Adam([p for qf in qfs for p in qf.parameters()], lr=1e-3)
    obs, actions, next_obs, next_actions = th.randn(32, 3), th.randn(32, 2), th.randn(32, 3), th.randn(32, 2)
    rewards, discounts = th.randn(32, 1), th.full((32, 1), 0.9)
    with th.no_grad():
        expected_target = rewards.flatten() + 0.9 * th.minimum(
            targets[0](next_obs, next_actions), targets[1](next_obs, next_actions)
        )
        # the two target networks disagree, so the minimum differs from either one
        assert not th.equal(targets[0](next_obs, next_actions), targets[1](next_obs, next_actions))
        expected_losses = [F.mse_loss(qf(obs, actions), expected_target) for qf in qfs]
    before = [p.clone() for qf in qfs for p in qf.parameters()]
    loss = ensemble_critic_update(qfs, targets, optimizer, obs, actions, rewards, next_obs, next_actions, discounts)
    assert th.allclose(loss, expected_losses[0])
    # both critics were stepped, each on its own MSE to the shared target
    after = [p for qf in qfs for p in qf.parameters()]
    assert all(not th.equal(b, a) for b, a in zip(before, after, strict=True))


def test_twin_critics_train_and_policy_uses_the_first():
    model = QProp(
        "MlpPolicy", "Pendulum-v1", n_steps=64, learning_starts=64, seed=0, policy_kwargs=dict(n_critics=3), fused_critic=True
    )
    assert len(model.policy.q_networks()) == 3 and len(model.policy.q_target_networks()) == 3
    assert sum(p.numel() for p in model.qf_optimizer.param_groups[0]["params"]) == 3 * sum(
        p.numel() for p in model.policy.qf.parameters()
    )
    before = [[p.clone() for p in qf.parameters()] for qf in model.policy.q_target_networks()]
    model.learn(128)
    for old, target in zip(before, model.policy.q_target_networks(), strict=True):
        assert all(not th.equal(o, p) for o, p in zip(old, target.parameters(), strict=True))


def test_target_policy_noise_is_clipped_and_scaled():
    env = gym.make("Pendulum-v1")  # actions in [-2, 2]: half-range 2
    model = QProp("MlpPolicy", env, n_steps=64, target_policy_noise=0.2, target_noise_clip=0.3, seed=0)
    th.manual_seed(0)
    noise = target_policy_noise(th.zeros(100_000, 1), model.critic_settings())
    assert noise.abs().max().item() == pytest.approx(0.3 * 2)
    assert abs(noise.mean().item()) < 0.01
    # away from the clip, a Gaussian of std 0.2 * 2: compare the fraction within one std
    assert np.isclose((noise.abs() < 0.4).float().mean().item(), 0.6827, atol=0.01)


def test_critic_round_with_smoothing_makes_its_tensors_on_the_critics_device():
    """
    A critic round with twin critics and target smoothing on torch's "meta" device: a tensor made on the CPU (where
    a CUDA run would fail) raises "not on the expected device". Every operation runs on meta up to the first value
    read back to Python (the round's loss), which meta tensors cannot give: that is where the round must stop.
    """
    model = QProp("MlpPolicy", "Pendulum-v1", n_steps=64, target_policy_noise=0.2, policy_kwargs=dict(n_critics=2), seed=0)
    policy = model.policy.to("meta")
    optimizer = th.optim.Adam([param for qf in policy.q_networks() for param in qf.parameters()], foreach=False)
    replay_buffer = ReplayBuffer(100, model.observation_space, model.action_space, device="meta")
    for _ in range(50):
        replay_buffer.add(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}])
    with pytest.raises(RuntimeError, match="item\\(\\) cannot be called on meta tensors"):
        train_critic(policy, optimizer, replay_buffer, None, model.critic_settings(), 4, False, 0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(target_policy_noise=-0.1), "target_policy_noise"),
        (dict(target_noise_clip=-1.0), "target_noise_clip"),
        (dict(policy_kwargs=dict(n_critics=0)), "n_critics"),
    ],
)
def test_bad_critic_options(kwargs, message):
    with pytest.raises(ValueError, match=message):
        QProp("MlpPolicy", "Pendulum-v1", **kwargs)


def test_fused_twin_critics_match_autograd():
    """FusedCriticTrainer with two critics = ensemble_critic_update + Polyak, step for step."""
    th.manual_seed(1)
    obs_space, action_space = gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (2,))

    def make():
        qfs = [QNetwork(obs_space, action_space, [16, 16]) for _ in range(2)]
        targets = [QNetwork(obs_space, action_space, [16, 16]) for _ in range(2)]
        return qfs, targets

    qfs, targets = make()
    ref_qfs, ref_targets = make()
    for source, copy in zip([*qfs, *targets], [*ref_qfs, *ref_targets], strict=True):
        copy.load_state_dict(source.state_dict())
    optimizer = th.optim.Adam([p for qf in qfs for p in qf.parameters()], lr=1e-2)
    ref_optimizer = th.optim.Adam([p for qf in ref_qfs for p in qf.parameters()], lr=1e-2)
    assert supports_fused_update(qfs, optimizer) and not supports_fused_update(qfs[:1], optimizer)
    trainer = FusedCriticTrainer(qfs, targets, optimizer, tau=0.1)
    ref_params = [p for qf in ref_qfs for p in qf.parameters()]
    ref_target_params = [p for qf in ref_targets for p in qf.parameters()]
    for _ in range(5):
        obs, actions, next_obs, next_actions = th.randn(32, 3), th.randn(32, 2), th.randn(32, 3), th.randn(32, 2)
        rewards, discounts = th.randn(32, 1), th.full((32, 1), 0.9)
        errors = trainer(obs, actions, rewards, next_obs, next_actions, discounts)
        loss = ensemble_critic_update(
            ref_qfs, ref_targets, ref_optimizer, obs, actions, rewards, next_obs, next_actions, discounts
        )
        polyak_lerp_(ref_target_params, ref_params, 0.1)
        assert th.allclose(errors.square().mean(), loss, rtol=1e-5)
    trainer.write_back()
    for network, reference in zip([*qfs, *targets], [*ref_qfs, *ref_targets], strict=True):
        for param, ref_param in zip(network.parameters(), reference.parameters(), strict=True):
            assert th.allclose(param, ref_param, atol=1e-5), (param - ref_param).abs().max()
