"""Every variant and update runs, logs what it should, and works with several envs and VecNormalize."""

import copy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import SubprocVecEnv, VecNormalize

from sb3_qprop import QProp

SMALL = dict(n_steps=64, batch_size=32, learning_starts=64, buffer_size=10_000, qf_updates_ratio=0.5)
LOGGED = [
    "train/qf_loss",
    "train/q_mean",
    "train/eta_active_fraction",
    "train/corr_adv_taylor",
    "train/cv_variance_ratio",
    "train/kl_divergence",
    "train/std",
    "train/value_loss",
]


@pytest.mark.parametrize("eta_mode", ["standard", "conservative", "aggressive", "none"])
@pytest.mark.parametrize("policy_update", ["trpo", "adam"])
def test_variants_run_and_log(tmp_path, eta_mode, policy_update):
    model = QProp("MlpPolicy", "Pendulum-v1", eta_mode=eta_mode, policy_update=policy_update, seed=0, **SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    before = th.nn.utils.parameters_to_vector([p for _, p in model.policy.actor_named_parameters()]).clone()
    model.learn(256)
    after = th.nn.utils.parameters_to_vector([p for _, p in model.policy.actor_named_parameters()])
    assert not th.equal(before, after)  # the policy moved
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in LOGGED + (["train/is_line_search_success"] if policy_update == "trpo" else []):
        assert key in header, key
    assert model.n_qf_updates == 4 * 32  # every iteration trains the critic: round(0.5 * 64) steps
    rows = [line.split(",") for line in (tmp_path / "progress.csv").read_text().splitlines()[1:]]
    fraction = float(rows[-1][header.index("train/eta_active_fraction")])
    expected = {"standard": (1.0, 1.0), "aggressive": (1.0, 1.0), "none": (0.0, 0.0), "conservative": (0.05, 0.95)}
    assert expected[eta_mode][0] <= fraction <= expected[eta_mode][1]
    grads = model.estimate_policy_gradient()
    assert all(np.isfinite(g.numpy()).all() for g in grads.values())


def test_no_control_variate_before_learning_starts(tmp_path):
    model = QProp("MlpPolicy", "Pendulum-v1", eta_mode="standard", seed=0, **{**SMALL, "learning_starts": 10_000})
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(128)
    assert model.n_qf_updates == 0
    fractions = [line.split(",") for line in (tmp_path / "progress.csv").read_text().splitlines()]
    column = fractions[0].index("train/eta_active_fraction")
    assert all(float(row[column]) == 0.0 for row in fractions[1:] if row[column])


def test_multi_env_and_vecnormalize():
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=3, seed=0))
    model = QProp("MlpPolicy", env, seed=0, **SMALL)
    model.learn(3 * 64 * 3)
    # 3 iterations of 64 steps in each of 3 envs: 64 * 3 rows of 3 transitions
    assert model.replay_buffer.size() == 3 * 64 and model.replay_buffer.n_envs == 3
    # the replay buffer keeps original observations: Pendulum's cos/sin lie in [-1, 1], normalised ones do not
    assert np.abs(model.replay_buffer.observations[: 3 * 64, :, :2]).max() <= 1.0 + 1e-6
    assert model.n_qf_updates == 3 * round(0.5 * 64 * 3)


def test_subproc_vec_env():
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        model = QProp("MlpPolicy", env, seed=0, **SMALL)
        model.learn(2 * 64 * 2)
        assert model.replay_buffer.size() == 128
    finally:
        env.close()


def test_original_scaling_weights_analytic_term_more():
    """analytic_scaling='original' (the authors' code) leaves the analytic term undivided by std(l)."""
    grads = {}
    model = QProp("MlpPolicy", "Pendulum-v1", eta_mode="standard", seed=0, **SMALL)
    model.learn(128)
    for scaling in ("consistent", "original"):
        model.analytic_scaling = scaling  # same parameters, same batch: only the weighting differs
        th.manual_seed(0)
        model.env.seed(0)
        model._last_obs = None
        grads[scaling] = model.estimate_policy_gradient()
    # log_std gets no gradient from the analytic term, so it must agree; the mean network's must not
    assert th.allclose(grads["consistent"]["log_std"], grads["original"]["log_std"])
    assert not th.allclose(grads["consistent"]["action_net.weight"], grads["original"]["action_net.weight"])


@pytest.mark.parametrize("critic_order", ["critic_first", "original"])
def test_critic_order(critic_order):
    """
    critic_order="original" (the authors' code): A_bar and eta come from the critic as it was before the iteration's
    critic round, the analytic term from the critic after it; "critic_first" takes all of them from the trained one.
    """
    model = QProp("MlpPolicy", "Pendulum-v1", eta_mode="standard", critic_order=critic_order, seed=0, **SMALL)
    batches = []  # (the batch's A_bar, A_bar from the critic before this round, A_bar from the current critic)
    critics = {}

    class RoundWatcher(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:  # before train(): the critic of the last round
            critics["before"] = copy.deepcopy(self.model.policy.qf)

    original_policy_batch = model._policy_batch

    def policy_batch(rollout_data, eta_mode, critic=None):
        batch = original_policy_batch(rollout_data, eta_mode, critic)
        observations, actions = rollout_data.observations, rollout_data.actions
        batches.append((
            batch.taylor_advantages,
            model.policy.taylor_advantage(observations, actions, critics["before"]),
            model.policy.taylor_advantage(observations, actions),
        ))  # fmt: skip
        return batch

    model._policy_batch = policy_batch
    model.learn(192, callback=RoundWatcher())  # 3 iterations, a critic round in each
    assert len(batches) == 3 and model.n_qf_updates == 3 * 32
    first_batch, second, third = batches
    # the first iteration: eta off in the original order (no critic round before it), on in Algorithm 1's
    assert bool((first_batch[0] == 0).all()) == (critic_order == "original")
    for taylor, before, current in (second, third):
        assert not th.allclose(before, current)  # the round moved the critic
        assert th.equal(taylor, before if critic_order == "original" else current)


def test_tensorboard_and_progress_bar(tmp_path):
    model = QProp("MlpPolicy", "Pendulum-v1", tensorboard_log=str(tmp_path), seed=0, **SMALL)
    model.learn(128, progress_bar=True)
    assert list(tmp_path.glob("QProp_1/events.out.tfevents.*"))


def test_estimate_policy_gradient_leaves_training_statistics_alone():
    """The episodes of estimate_policy_gradient's batch do not reach rollout/ep_rew_mean (ep_info_buffer)."""
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **{**SMALL, "n_steps": 256})
    model.estimate_policy_gradient()  # before any training: the buffers are not made by it
    assert model.ep_info_buffer is None and model.ep_success_buffer is None
    model.learn(512)
    episodes = list(model.ep_info_buffer)
    assert len(episodes) == 2  # Pendulum's 200-step episodes
    model.estimate_policy_gradient()  # 256 more steps: at least one more episode ends
    assert list(model.ep_info_buffer) == episodes
    assert len(model.ep_success_buffer) == 0
    model.learn(256, reset_num_timesteps=False)
    assert len(model.ep_info_buffer) > len(episodes)  # training episodes still count
