"""The fused critic update computes the same updates as the autograd one (torch.optim.Adam, then Polyak)."""

import copy

import numpy as np
import pytest
import torch as th
from torch import nn

from sb3_qprop import QProp
from sb3_qprop.common.critic import critic_update
from sb3_qprop.common.fast_critic import FusedCriticTrainer, supports_fused_update
from tests.envs import UInt8ImageEnv


def _minibatches(n: int, obs_dim: int, action_dim: int, batch: int = 64):
    generator = th.Generator().manual_seed(0)
    for _ in range(n):
        yield (
            th.randn(batch, obs_dim, generator=generator),
            th.randn(batch, action_dim, generator=generator),
            th.randn(batch, 1, generator=generator),
            th.randn(batch, obs_dim, generator=generator),
            th.randn(batch, action_dim, generator=generator),
            (th.rand(batch, 1, generator=generator) < 0.1).float(),
        )


@pytest.mark.parametrize("qf_action_layer", [0, 1, 2])
def test_fused_update_matches_autograd(qf_action_layer):
    model = QProp("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(qf_action_layer=qf_action_layer), seed=0)
    qf, qf_target = model.policy.qf, model.policy.qf_target
    with th.no_grad():  # a target that differs from the online network
        for param in qf_target.parameters():
            param.add_(0.05 * th.randn_like(param))
    reference_qf, reference_target = copy.deepcopy(qf), copy.deepcopy(qf_target)
    reference_optimizer = th.optim.Adam(reference_qf.parameters(), lr=1e-3)  # torch's default implementation
    gamma, tau = 0.99, 0.005
    assert supports_fused_update(qf, model.qf_optimizer)

    batches = list(_minibatches(60, 3, 1))
    reference_losses = []
    for obs, actions, rewards, next_obs, next_mean, dones in batches:
        loss = critic_update(
            reference_qf,
            reference_target,
            reference_optimizer,
            obs,
            actions,
            rewards,
            next_obs,
            next_mean,
            gamma * (1 - dones),
        )
        th._foreach_lerp_(list(reference_target.parameters()), list(reference_qf.parameters()), tau)
        reference_losses.append(loss)

    # in two rounds, so that the Adam state also goes through write_back and is read again
    fused_losses = []
    for round_batches in (batches[:25], batches[25:]):
        trainer = FusedCriticTrainer(qf, qf_target, model.qf_optimizer, tau)
        for obs, actions, rewards, next_obs, next_mean, dones in round_batches:
            errors = trainer(obs, actions, rewards, next_obs, next_mean, gamma * (1 - dones))
            fused_losses.append(errors.square().mean())
        trainer.write_back()

    assert th.allclose(th.stack(fused_losses), th.stack(reference_losses), rtol=1e-4, atol=1e-6)
    for fused, reference in zip(qf.parameters(), reference_qf.parameters(), strict=True):
        assert th.allclose(fused, reference, rtol=1e-4, atol=1e-6)
    for fused, reference in zip(qf_target.parameters(), reference_target.parameters(), strict=True):
        assert th.allclose(fused, reference, rtol=1e-4, atol=1e-6)
    # the optimizer's state is written back: torch's Adam can carry on from it
    for fused, reference in zip(qf.parameters(), reference_qf.parameters(), strict=True):
        state, reference_state = model.qf_optimizer.state[fused], reference_optimizer.state[reference]
        assert float(state["step"]) == float(reference_state["step"]) == 60
        assert th.allclose(state["exp_avg_sq"], reference_state["exp_avg_sq"], rtol=1e-4, atol=1e-10)


@pytest.mark.parametrize("env", ["Pendulum-v1", UInt8ImageEnv], ids=["float", "uint8_image"])
def test_train_critic_same_with_and_without_fused_path(env):
    """
    A round of QProp's critic training gives the same critic with fused_critic on and off (same replay samples),
    also where QNetwork.forward preprocesses the observations (uint8 images are divided by 255).
    """
    env = env if isinstance(env, str) else env()
    model = QProp("MlpPolicy", env, n_steps=256, learning_starts=256, qf_updates_ratio=0.5, seed=0)
    model.learn(768)  # critic and optimizer state from fused rounds
    policy_state = copy.deepcopy(model.policy.state_dict())
    optimizer_state = copy.deepcopy(model.qf_optimizer.state_dict())
    results, q_means = [], []
    for fused in (True, False):
        model.policy.load_state_dict(policy_state)
        model.qf_optimizer.load_state_dict(optimizer_state)
        model.fused_critic = fused
        np.random.seed(1)  # the replay buffer samples with numpy's global RNG
        loss, q_mean = model.train_critic(300)
        results.append(
            (loss, {name: p.detach().clone() for name, p in model.policy.named_parameters() if name.startswith("qf")})
        )
        q_means.append(q_mean)
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-4)
    assert q_means[0] == pytest.approx(q_means[1], rel=1e-3, abs=1e-4)  # Q of the trained critic, by QNetwork.forward
    for name in results[0][1]:
        assert th.allclose(results[0][1][name], results[1][1][name], rtol=1e-3, atol=1e-5), name


def test_unsupported_critics_use_autograd():
    model = QProp(
        "MlpPolicy", "Pendulum-v1", n_steps=64, learning_starts=64, policy_kwargs=dict(qf_activation_fn=nn.Tanh), seed=0
    )
    assert not supports_fused_update(model.policy.qf, model.qf_optimizer)
    model.learn(128)  # trains through critic_update
    assert model.n_qf_updates == 128
    relu_critic = QProp("MlpPolicy", "Pendulum-v1", seed=0).policy.qf
    assert not supports_fused_update(relu_critic, th.optim.SGD(relu_critic.parameters(), lr=0.1))
    assert not supports_fused_update(relu_critic, th.optim.Adam(relu_critic.parameters(), weight_decay=1e-4))
