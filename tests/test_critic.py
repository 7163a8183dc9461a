"""The critic's TD target, its divergence check, and the fallback from the fused update to autograd."""

import copy
import warnings

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import NStepReplayBuffer

from sb3_qprop import QProp
from sb3_qprop.common import fast_critic

SMALL = dict(n_steps=64, batch_size=32, learning_starts=64, buffer_size=10_000, qf_updates_ratio=0.5)


def _critic_state(model: QProp) -> dict:
    return copy.deepcopy(
        {
            "qf": model.policy.qf.state_dict(),
            "qf_target": model.policy.qf_target.state_dict(),
            "optimizer": model.qf_optimizer.state_dict()["state"],
        }
    )


def _assert_same(first, second) -> None:
    if isinstance(first, dict):
        assert first.keys() == second.keys()
        for key in first:
            _assert_same(first[key], second[key])
    elif isinstance(first, th.Tensor):
        assert th.equal(first, second)
    else:
        assert first == second


@pytest.mark.parametrize("fused", [True, False])
def test_n_step_discounts_in_td_target(fused):
    """With SB3's NStepReplayBuffer the TD target bootstraps with the samples' discounts (gamma^n), as TD3's does."""
    gamma = 0.9
    model = QProp(
        "MlpPolicy",
        "Pendulum-v1",
        gamma=gamma,
        replay_buffer_class=NStepReplayBuffer,
        replay_buffer_kwargs=dict(n_steps=3),
        fused_critic=fused,
        seed=0,
        **{**SMALL, "learning_starts": 10_000},
    )
    model.learn(256)  # fills the replay buffer; no critic training yet
    assert model.replay_buffer.gamma == gamma  # the model's gamma by default
    with th.no_grad():  # Q = 1 everywhere, for the critic and its target
        for network in (model.policy.qf, model.policy.qf_target):
            network.joint_net[-1].weight.zero_()
            network.joint_net[-1].bias.fill_(1.0)
    np.random.seed(0)  # the replay buffer samples with numpy's global RNG
    loss, _ = model.train_critic(1)  # the loss of one step is that of the critic before the step
    np.random.seed(0)
    data = model.replay_buffer.sample(model.qf_batch_size)
    assert th.isclose(data.discounts, th.tensor(gamma**3)).float().mean() > 0.5  # mostly full 3-step returns
    expected = (1.0 - (data.rewards + data.discounts * (1 - data.dones))).square().mean().item()
    with_gamma = (1.0 - (data.rewards + gamma * (1 - data.dones))).square().mean().item()
    assert abs(expected - with_gamma) > 1e-2 * expected
    assert loss == pytest.approx(expected, rel=1e-5)


def test_n_step_buffer_with_another_gamma_refused():
    with pytest.raises(ValueError, match=r"replay_buffer_kwargs has gamma=0\.99, but gamma=0\.9"):
        QProp(
            "MlpPolicy",
            "Pendulum-v1",
            gamma=0.9,
            replay_buffer_class=NStepReplayBuffer,
            replay_buffer_kwargs=dict(n_steps=3, gamma=0.99),
        )


@pytest.mark.parametrize("fused", [True, False])
def test_diverged_critic_round_changes_nothing(fused):
    """A critic round whose loss is not finite raises, and leaves the critic, its target and optimizer as before."""
    model = QProp("MlpPolicy", "Pendulum-v1", fused_critic=fused, seed=0, **SMALL)
    model.learn(128)
    assert model.n_qf_updates > 0
    model.replay_buffer.rewards[10] = np.inf  # sampled by the next round with near certainty (2048 of 192)
    before, policy_before, n_qf_updates = _critic_state(model), copy.deepcopy(model.policy.state_dict()), model.n_qf_updates
    with pytest.raises(ValueError, match=r"critic loss is not finite .* left as they were before this round"):
        model.learn(64, reset_num_timesteps=False)
    _assert_same(_critic_state(model), before)
    _assert_same(model.policy.state_dict(), policy_before)
    assert model.n_qf_updates == n_qf_updates


def _missing(monkeypatch):
    monkeypatch.setattr(fast_critic, "_fused_adam", None)  # as if this torch had no torch._fused_adam_


def _raising(monkeypatch):
    def threshold_backward(*args, **kwargs):
        raise RuntimeError("threshold_backward() got an unexpected keyword argument")

    monkeypatch.setattr(fast_critic, "_threshold_backward", threshold_backward)


def _wrong(monkeypatch):
    monkeypatch.setattr(fast_critic, "_fused_adam", lambda *args, **kwargs: None)  # runs, but never moves a parameter


@pytest.mark.parametrize("break_op", [_missing, _raising, _wrong], ids=["missing", "raising", "wrong"])
def test_fused_critic_falls_back_to_autograd(monkeypatch, break_op):
    """Where a private torch op is missing, raises or misbehaves: one warning, and the autograd path's results."""
    reference = QProp("MlpPolicy", "Pendulum-v1", fused_critic=False, seed=0, **SMALL)
    reference.learn(256)

    break_op(monkeypatch)
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(192)
        model.learn(64, reset_num_timesteps=False)
    fused_warnings = [warning for warning in caught if "fused critic" in str(warning.message)]
    messages = [str(warning.message) for warning in fused_warnings]
    assert len(messages) == 1, messages
    assert "trained with autograd instead" in messages[0]
    assert fused_warnings[0].filename == __file__  # it points at the user's learn(), not inside the libraries
    assert model.n_qf_updates == reference.n_qf_updates == 4 * 32
    _assert_same(model.policy.state_dict(), reference.policy.state_dict())


def test_fused_critic_self_check_passes_with_this_torch():
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback warning
        model.learn(128)
    assert model._fused_critic_works is True
    assert fast_critic.fused_update_problem(model.policy.qf, model.policy.qf_target, model.qf_optimizer, model.tau) is None


def test_critic_round_stats_count_the_synchronous_rounds():
    """Every critic round adds to critic_round_stats (what a benchmark reads for the critic's share of wall-clock)."""
    model = QProp("MlpPolicy", "Pendulum-v1", n_steps=64, learning_starts=64, qf_updates_ratio=0.5, seed=0)
    model.learn(3 * 64)
    stats = model.critic_round_stats
    assert stats["rounds"] == 3 and stats["round_seconds"] > 0 and stats["wait_seconds"] == 0.0
    assert model.n_qf_updates == 3 * 32
    loaded_stats = QProp("MlpPolicy", "Pendulum-v1", n_steps=64).critic_round_stats
    assert loaded_stats["rounds"] == 0  # a run's timings, not the model's: a new model starts at zero
