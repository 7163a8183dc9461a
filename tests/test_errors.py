"""Errors a user can cause get a clear message, raised before any work is lost."""

import copy

import gymnasium as gym
import pytest
import torch as th
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.policies import ActorCriticPolicy

from sb3_qprop import QProp
from tests.envs import NaNEnv


def test_discrete_actions_refused():
    with pytest.raises(ValueError, match="Box\\) action spaces only, got Discrete"):
        QProp("MlpPolicy", "CartPole-v1")


def test_dict_observations_refused():
    class DictObsEnv(gym.Env):
        observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (2,))})
        action_space = gym.spaces.Box(-1, 1, (1,))

    with pytest.raises(ValueError, match="Box observation spaces only"):
        QProp("MlpPolicy", DictObsEnv())


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(eta_mode="adaptive"), "eta_mode"),
        (dict(policy_update="a2c"), "policy_update"),
        (dict(analytic_scaling="half"), "analytic_scaling"),
        (dict(critic_order="after"), "critic_order"),
        (dict(qf_batch_size=2000, buffer_size=1000), "qf_batch_size"),
        (dict(qf_updates_ratio=-0.5), "qf_updates_ratio"),
        (dict(target_kl=0.0), "target_kl"),
        (dict(target_kl=-0.01), "target_kl"),
        (dict(qf_learning_rate=0.0), "qf_learning_rate"),
        (dict(tau=0.0), "tau"),
        (dict(tau=1.5), "tau"),
        (dict(gamma=1.1), "gamma"),
        (dict(gae_lambda=-0.1), "gae_lambda"),
        (dict(n_steps=0), "n_steps"),
        (dict(learning_starts=-1), "learning_starts"),
        (dict(learning_starts=2000, buffer_size=1000), "learning_starts"),
        (dict(line_search_shrinking_factor=1.0), "line_search_shrinking_factor"),
        (dict(cg_max_steps=0), "cg_max_steps"),
        (dict(cg_damping=-1.0), "cg_damping"),
        (dict(n_steps=1), "n_steps \\* n_envs"),
        (dict(policy_kwargs=dict(qf_net_arch=[64], qf_action_layer=3)), "qf_action_layer"),
    ],
)
def test_bad_hyperparameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        QProp("MlpPolicy", "Pendulum-v1", **kwargs)


class PlainActorCriticPolicy(ActorCriticPolicy):
    """A policy without Q-Prop's critic."""


@pytest.mark.parametrize("policy", [ActorCriticPolicy, PlainActorCriticPolicy])
def test_policy_without_critic_refused(policy):
    with pytest.raises(TypeError, match=r"QProp needs a QPropPolicy.*got .*ActorCriticPolicy"):
        QProp(policy, "Pendulum-v1")


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [(dict(tau=0.0), ValueError), (dict(eta_mode="adaptive"), ValueError), (dict(policy=ActorCriticPolicy), TypeError)],
)
def test_checks_run_before_the_env_is_made(monkeypatch, kwargs, error):
    def make(*args, **kwargs):
        raise AssertionError("the env was made before the hyperparameters were checked")

    monkeypatch.setattr(gym, "make", make)
    with pytest.raises(error):
        QProp(**{"policy": "MlpPolicy", "env": "Pendulum-v1", **kwargs})


@pytest.mark.parametrize("where", ["obs", "reward"])
def test_non_finite_env_output_stops_before_update(where):
    model = QProp("MlpPolicy", TimeLimit(NaNEnv(nan_at=40, where=where), 50), n_steps=32, learning_starts=32, seed=0)
    model.learn(32)
    params = {k: v.clone() for k, v in model.policy.state_dict().items()}
    with pytest.raises(ValueError, match="non-finite" + (" observations" if where == "obs" else " rewards")):
        model.learn(32, reset_num_timesteps=False)
    # no parameter was touched by the failed iteration
    assert all(th.equal(v, params[k]) for k, v in model.policy.state_dict().items())


def test_non_finite_gradient_in_a_later_adam_step_undoes_the_policy_update(nan_at_second_surrogate_call):
    """Where the gradient of the 2nd of 3 Adam steps is not finite, the actor and its optimizer are as before."""
    model = QProp("MlpPolicy", "Pendulum-v1", policy_update="adam", policy_gradient_steps=3, target_kl=1e6, n_steps=64, seed=0)
    model.learn(64)
    actor_before = {name: param.detach().clone() for name, param in model.policy.actor_named_parameters()}
    optimizer_before = copy.deepcopy(model.actor_optimizer.state_dict()["state"])
    calls = nan_at_second_surrogate_call()
    with pytest.raises(ValueError, match="non-finite policy gradient"):
        model.learn(64, reset_num_timesteps=False)
    assert len(calls) == 2  # one Adam step was taken before the failing one
    for name, param in model.policy.actor_named_parameters():
        assert th.equal(param, actor_before[name]), name
    state = model.actor_optimizer.state_dict()["state"]
    assert state.keys() == optimizer_before.keys()
    assert all(th.equal(state[k][key], optimizer_before[k][key]) for k in state for key in state[k])


def test_hyperparameter_changed_between_calls_is_checked_before_training():
    """train() checks the hyperparameters as they are now: a bad value set on the model raises before anything moves."""
    model = QProp("MlpPolicy", "Pendulum-v1", n_steps=64, learning_starts=64, seed=0)
    model.learn(64)
    params = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.target_kl = None  # no early stop: PPO's update only
    with pytest.raises(ValueError, match="target_kl=None"):
        model.train()
    model.target_kl, model.nu = 0.01, 1.5
    with pytest.raises(ValueError, match="nu must be a float in"):
        model.train()
    assert all(th.equal(v, params[k]) for k, v in model.policy.state_dict().items())
