"""Small environments with known answers for the tests."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class QuadraticBandit(gym.Env):
    """
    One-step continuous bandit: observation [1, ..., 1], reward r(a) = -||a - target||^2, then the episode ends.

    For a ~ N(mu, diag sigma^2) the expected reward is J = -||mu - target||^2 - sum(sigma^2), so the true policy
    gradient is known in closed form.
    """

    def __init__(self, target=(1.0, -0.5), obs_dim: int = 2, reward_noise: float = 0.0):
        self.target = np.asarray(target, dtype=np.float32)
        self.reward_noise = reward_noise  # std of zero-mean Gaussian noise added to the reward (J is unchanged)
        self.observation_space = spaces.Box(-1.0, 1.0, (obs_dim,), dtype=np.float32)
        self.action_space = spaces.Box(-100.0, 100.0, (len(target),), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.ones(self.observation_space.shape, dtype=np.float32), {}

    def step(self, action):
        reward = -float(np.sum((np.asarray(action) - self.target) ** 2)) + self.reward_noise * self.np_random.normal()
        return np.ones(self.observation_space.shape, dtype=np.float32), reward, True, False, {}


class CountingEnv(gym.Env):
    """
    Observation [t, env_id], reward 10 * env_id + t + 1 for the step from t; terminates once t reaches
    ``terminate_at`` (if given). Wrap it in a TimeLimit to get truncations.
    """

    def __init__(self, env_id: int = 0, terminate_at: int | None = None):
        self.env_id = env_id
        self.terminate_at = terminate_at
        self.observation_space = spaces.Box(-1000.0, 1000.0, (2,), dtype=np.float32)
        self.action_space = spaces.Box(-0.1, 0.1, (1,), dtype=np.float32)
        self.t = 0

    def _obs(self):
        return np.array([self.t, self.env_id], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        reward = 10.0 * self.env_id + self.t + 1
        self.t += 1
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        return self._obs(), reward, terminated, False, {}


class NaNEnv(gym.Env):
    """Returns a NaN observation or reward at step ``nan_at``."""

    def __init__(self, nan_at: int = 5, where: str = "obs"):
        self.nan_at, self.where = nan_at, where
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        obs = np.zeros(2, dtype=np.float32)
        reward = 0.0
        if self.t == self.nan_at:
            if self.where == "obs":
                obs[0] = np.nan
            else:
                reward = float("inf")
        return obs, reward, False, self.t >= 50, {}


class UInt8ImageEnv(gym.Env):
    """
    A (1, 8, 8) uint8 image observation (SB3 divides it by 255 before a network sees it), reward the mean pixel
    value / 255 minus the squared action; episodes of 20 steps.
    """

    def __init__(self):
        self.observation_space = spaces.Box(0, 255, (1, 8, 8), dtype=np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.t = 0

    def _obs(self):
        return self.np_random.integers(0, 256, size=self.observation_space.shape, dtype=np.uint8)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        obs = self._obs()
        reward = float(obs.mean() / 255.0 - np.square(action).sum())
        return obs, reward, False, self.t >= 20, {}
