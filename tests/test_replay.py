"""What reaches the replay buffer: raw rewards, true next observations, unclipped actions, timeout-aware dones."""

import numpy as np
import pytest
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_qprop import QProp
from tests.envs import CountingEnv


def _counting_vec_env() -> DummyVecEnv:
    # env 0 terminates at t = 3; env 1 is truncated by its time limit at t = 5
    return DummyVecEnv(
        [
            lambda: TimeLimit(CountingEnv(env_id=0, terminate_at=3), max_episode_steps=100),
            lambda: TimeLimit(CountingEnv(env_id=1), max_episode_steps=5),
        ]
    )


@pytest.mark.parametrize("normalize", [False, True])
def test_replay_contents_across_episode_ends(normalize):
    env = _counting_vec_env()
    if normalize:
        env = VecNormalize(env, gamma=0.9)
    n_steps = 12
    model = QProp("MlpPolicy", env, n_steps=n_steps, learning_starts=1000, buffer_size=1000, gamma=0.9, seed=0)
    model.learn(n_steps * 2)
    replay = model.replay_buffer
    assert replay.size() == n_steps  # rows of n_envs transitions, no critic training before learning_starts

    obs, next_obs = replay.observations[:n_steps], replay.next_observations[:n_steps]
    rewards, dones, timeouts = replay.rewards[:n_steps], replay.dones[:n_steps], replay.timeouts[:n_steps]
    # original (not normalised) observations: [t, env_id]
    assert np.array_equal(obs[:, 0, 0], np.arange(n_steps) % 3)
    assert np.array_equal(obs[:, 1, 0], np.arange(n_steps) % 5)
    assert np.all(obs[:, 1, 1] == 1)
    # the true next observation, also at episode ends (t + 1, never the reset observation)
    assert np.array_equal(next_obs[:, :, 0], obs[:, :, 0] + 1)
    # raw reward 10 * env_id + t + 1: no VecNormalize scaling, no gamma * V(terminal_obs) bootstrap
    assert np.array_equal(rewards, 10.0 * np.array([0, 1]) + obs[:, :, 0] + 1)
    # termination is a done; a time-limit truncation is a done flagged as timeout (so the TD target bootstraps)
    assert np.array_equal(dones[:, 0], (obs[:, 0, 0] == 2).astype(np.float32))
    assert np.array_equal(dones[:, 1], (obs[:, 1, 0] == 4).astype(np.float32))
    assert not timeouts[:, 0].any()
    assert np.array_equal(timeouts[:, 1], dones[:, 1])
    sample = replay.sample(512)
    truncated_in_sample = (sample.observations[:, 1] == 1) & (sample.observations[:, 0] == 4)
    assert truncated_in_sample.any() and (sample.dones[truncated_in_sample] == 0).all()

    # actions: the sampled, unclipped ones (env bounds are +-0.1, the policy's std is 1)
    assert np.abs(replay.actions[:n_steps]).max() > 0.1


def test_replay_actions_match_rollout_buffer():
    model = QProp("MlpPolicy", _counting_vec_env(), n_steps=8, learning_starts=1000, buffer_size=1000, seed=1)
    model.learn(8)
    # train() flattened the rollout buffer to (env, step) order: undo that to compare step by step
    rollout_actions = model.rollout_buffer.actions.reshape(2, 8, 1).swapaxes(0, 1)
    assert np.array_equal(model.replay_buffer.actions[:8], rollout_actions)
    assert np.abs(rollout_actions).max() > 0.1  # unclipped


def test_rollout_buffer_bootstraps_truncation_but_replay_does_not():
    model = QProp("MlpPolicy", _counting_vec_env(), n_steps=6, learning_starts=1000, buffer_size=1000, gamma=0.9, seed=0)
    model.learn(6)
    rollout_rewards = model.rollout_buffer.rewards  # (n_steps, n_envs): RolloutBuffer.get() does not flatten rewards
    replay_rewards = model.replay_buffer.rewards[:6]
    truncated = model.replay_buffer.timeouts[:6].astype(bool)
    assert truncated.any()
    # SB3 adds gamma * V(terminal_obs) to the on-policy reward on truncation, only there
    assert np.allclose(rollout_rewards[~truncated], replay_rewards[~truncated])
    assert not np.allclose(rollout_rewards[truncated], replay_rewards[truncated])
