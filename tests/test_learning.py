"""Short learning runs that must reach a stated return (fixed seeds, CPU-deterministic)."""

import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qprop import QProp

COMMON = dict(n_steps=500, learning_starts=500, qf_updates_ratio=0.5, seed=0)


@pytest.mark.parametrize(
    ("kwargs", "budget"),
    [
        (dict(policy_update="trpo", eta_mode="conservative", target_kl=0.02), 10_000),
        (dict(policy_update="adam", policy_learning_rate=3e-3, policy_gradient_steps=5, target_kl=0.05), 15_000),
    ],
    ids=["trpo", "adam"],
)
def test_inverted_pendulum_is_solved(kwargs, budget):
    eval_env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=100)
    model = QProp("MlpPolicy", "InvertedPendulum-v5", **COMMON, **kwargs)
    initial, _ = evaluate_policy(model, eval_env, n_eval_episodes=5)
    model.learn(budget)
    final, _ = evaluate_policy(model, eval_env, n_eval_episodes=5)
    assert initial < 100  # a random policy balances for a few dozen steps at most
    assert final >= 500, (initial, final)  # 1000 is the maximum (balanced for the whole episode)
