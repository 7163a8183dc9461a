import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_qprop import QProp

SMALL = dict(n_steps=64, batch_size=32, learning_starts=64, buffer_size=10_000, qf_updates_ratio=0.5)


def _params(model: QProp) -> dict[str, th.Tensor]:
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_save_load_roundtrip(tmp_path):
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(192)
    obs = model.get_env().observation_space.sample()[None].repeat(5, 0)
    action_before, _ = model.predict(obs, deterministic=True)
    params_before = _params(model)

    model.save(tmp_path / "qprop")
    loaded = QProp.load(tmp_path / "qprop", env=make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    action_after, _ = loaded.predict(obs, deterministic=True)
    assert np.allclose(action_before, action_after)
    # critic and its target go with the model
    for name, value in _params(loaded).items():
        assert th.equal(value, params_before[name]), name
    assert any(name.startswith("qf_target.") for name in params_before)
    # and so does the critic's optimizer state
    state = loaded.qf_optimizer.state_dict()["state"]
    assert state and all(th.equal(state[k]["exp_avg"], model.qf_optimizer.state_dict()["state"][k]["exp_avg"]) for k in state)
    assert loaded.n_qf_updates == model.n_qf_updates > 0
    # hyperparameters survive
    assert loaded.eta_mode == model.eta_mode and loaded.qf_updates_ratio == 0.5
    # loading to evaluate allocates no replay buffer
    assert loaded.replay_buffer is None

    # training resumes after load
    loaded.learn(128, reset_num_timesteps=False)
    assert loaded.num_timesteps == 192 + 128
    assert loaded.replay_buffer.size() == 128


def test_replay_buffer_save_load(tmp_path):
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(128)
    model.save_replay_buffer(tmp_path / "replay")
    other = QProp("MlpPolicy", "Pendulum-v1", seed=1, **SMALL)
    other.load_replay_buffer(tmp_path / "replay")
    assert other.replay_buffer.size() == 128
    assert np.array_equal(other.replay_buffer.observations[:128], model.replay_buffer.observations[:128])
    assert np.array_equal(other.replay_buffer.rewards[:128], model.replay_buffer.rewards[:128])
    other.learn(64)  # learn keeps the loaded buffer
    assert other.replay_buffer.size() == 128 + 64


@pytest.mark.parametrize("policy_update", ["trpo", "adam"])
def test_same_seed_same_results(policy_update):
    def run() -> dict[str, th.Tensor]:
        model = QProp("MlpPolicy", "Pendulum-v1", seed=3, policy_update=policy_update, policy_gradient_steps=3, **SMALL)
        model.learn(256)
        return _params(model)

    first, second = run(), run()
    assert all(th.equal(first[name], second[name]) for name in first)
    third = QProp("MlpPolicy", "Pendulum-v1", seed=4, **SMALL).learn(256)
    assert not all(th.equal(first[name], value) for name, value in _params(third).items())


def test_save_load_interpolation_and_twin_critics(tmp_path):
    """nu='auto' (with its averaged moments), the off-policy settings and TD3's critic options survive save/load."""
    kwargs = dict(
        nu="auto",
        nu_metric="euclidean",
        off_policy_batch_size=32,
        off_policy_window=100,
        nu_horizon=5.0,
        target_policy_noise=0.2,
        target_noise_clip=0.3,
        policy_kwargs=dict(n_critics=2),
    )
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL, **kwargs).learn(256)
    model.save(tmp_path / "qprop")
    loaded = QProp.load(tmp_path / "qprop")
    names = ("nu", "nu_metric", "off_policy_batch_size", "off_policy_window", "nu_horizon", "target_policy_noise")
    for name in (*names, "_last_nu"):
        assert getattr(loaded, name) == getattr(model, name), name
    moments, loaded_moments = model._nu_rule.moments, loaded._nu_rule.moments
    assert np.array_equal(loaded_moments.average, moments.average) and moments.weight > 0
    assert len(loaded.policy.qf_twins) == 1
    for name, value in _params(loaded).items():
        assert th.equal(value, _params(model)[name]), name
    assert any(name.startswith("qf_twin_targets.") for name in _params(model))


@pytest.mark.parametrize("nu", [0.5, "auto"])
def test_same_seed_same_results_with_nu(nu):
    def run() -> dict[str, th.Tensor]:
        kwargs = dict(nu=nu, off_policy_batch_size=64, target_policy_noise=0.2, policy_kwargs=dict(n_critics=2))
        return _params(QProp("MlpPolicy", "Pendulum-v1", seed=3, **SMALL, **kwargs).learn(256))

    first, second = run(), run()
    assert all(th.equal(first[name], second[name]) for name in first)
