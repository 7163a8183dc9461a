"""Statistical properties of the Q-Prop estimator on a bandit whose true policy gradient is known."""

import numpy as np
import pytest
import torch as th

from sb3_qprop import QProp
from tests.envs import QuadraticBandit

N_BATCHES = 300
BATCH = 32


def _make_model(eta_mode: str, **kwargs) -> QProp:
    return QProp(
        "MlpPolicy",
        QuadraticBandit(),
        n_steps=BATCH,
        eta_mode=eta_mode,
        normalize_advantage=False,  # the raw estimator: the mean must equal the true gradient
        learning_starts=BATCH,
        policy_kwargs=dict(net_arch=dict(pi=[8], vf=[8]), qf_net_arch=[32, 32]),
        seed=kwargs.pop("seed", 0),
        **kwargs,
    )


def true_gradient(model: QProp) -> np.ndarray:
    """grad_theta of J = -||mu_theta(s) - target||^2 - sum(sigma^2), in the order of actor_named_parameters()."""
    obs = th.ones(1, 2)
    target = th.as_tensor(model.env.envs[0].unwrapped.target)
    mean = model.policy.mean_actions(obs)[0]
    expected_reward = -((mean - target) ** 2).sum() - th.exp(2 * model.policy.log_std).sum()
    params = [param for _, param in model.policy.actor_named_parameters()]
    return th.cat([g.flatten() for g in th.autograd.grad(expected_reward, params)]).numpy()


def sample_gradients(model: QProp, n: int = N_BATCHES) -> np.ndarray:
    return np.stack([th.cat([g.flatten() for g in model.estimate_policy_gradient().values()]).numpy() for _ in range(n)])


@pytest.mark.parametrize("eta_mode", ["standard", "optimal", "none"])
def test_unbiased_with_arbitrary_critic(eta_mode):
    """Mean of the estimate over many batches = true gradient, for an untrained critic and value function (z-test)."""
    model = _make_model(eta_mode)
    # An arbitrary (untrained, randomly initialised) critic, made steep enough that its control variate matters.
    with th.no_grad():
        for param in model.policy.qf.parameters():
            param.mul_(3.0)
    truth = true_gradient(model)
    grads = sample_gradients(model)
    mean = grads.mean(axis=0)
    stderr = grads.std(axis=0, ddof=1) / np.sqrt(len(grads))
    z = (mean - truth) / stderr
    # 35 components: |z| < 4 everywhere fails by chance with probability < 0.3%
    assert np.max(np.abs(z)) < 4.0, z
    # power: the test resolves the gradient well (a bias of 20% of its norm would be many standard errors)
    assert 0.2 * np.linalg.norm(truth) > 8 * np.linalg.norm(stderr) / np.sqrt(len(truth))
    # nothing was trained or changed by estimating
    assert model.num_timesteps == 0 and model.replay_buffer is None


def test_variance_reduction_with_fitted_critic():
    """With a critic that fits the bandit's reward, the standard estimator's variance is far below eta = 0."""
    model = QProp(
        "MlpPolicy",
        QuadraticBandit(target=(3.0, -2.0)),
        n_steps=BATCH,
        eta_mode="standard",
        normalize_advantage=False,
        learning_starts=BATCH,
        policy_kwargs=dict(net_arch=dict(pi=[8], vf=[8]), qf_net_arch=[32, 32]),
        qf_updates_ratio=8.0,
        qf_learning_rate=1e-2,
        learning_rate=0.05,  # V fits the mean reward quickly
        n_value_updates=20,
        target_kl=1e-5,  # the policy stays near its start while the critic fits r(a)
        seed=1,
    )
    model.learn(1000)
    model.policy.set_training_mode(False)

    # the critic's action gradient at the mean is close to the true one, -2 (mu - target)
    obs = th.ones(1, 2)
    mean = model.policy.mean_actions(obs).detach().requires_grad_(True)
    action_gradient = th.autograd.grad(model.policy.qf(obs, mean).sum(), mean)[0]
    true_action_gradient = -2 * (mean.detach() - th.tensor([3.0, -2.0]))
    assert th.nn.functional.cosine_similarity(action_gradient, true_action_gradient).item() > 0.95

    variances = {}
    for eta_mode in ("none", "standard", "conservative", "optimal"):
        model.eta_mode = eta_mode
        variances[eta_mode] = sample_gradients(model, 100).var(axis=0).sum()
    assert variances["standard"] < 0.25 * variances["none"], variances
    assert variances["conservative"] < 0.75 * variances["none"], variances
    # the cross-fitted eta* finds the critic useful (near 1) and is at most as noisy as both ends (10% tolerance)
    assert variances["optimal"] < 1.1 * min(variances["standard"], variances["none"]), variances
    data = model._time_ordered()
    eta = model._policy_batch(data, "optimal").eta
    assert 0.7 < eta.mean().item() <= 1.0, eta


def test_estimators_on_the_same_batch():
    model = _make_model("standard")
    with pytest.raises(ValueError, match="previous call"):
        model.estimate_policy_gradient(new_batch=False)
    with pytest.raises(ValueError, match="eta_mode"):
        model.estimate_policy_gradient("fully_adaptive")
    plain = model.estimate_policy_gradient("none")
    again = model.estimate_policy_gradient("none", new_batch=False)
    # (RolloutBuffer.get shuffles the batch, so only the summation order differs)
    assert all(th.allclose(plain[name], again[name], rtol=1e-5, atol=1e-7) for name in plain)
    standard = model.estimate_policy_gradient("standard", new_batch=False)
    assert not th.allclose(plain["action_net.weight"], standard["action_net.weight"])
    fresh = model.estimate_policy_gradient("none")
    assert not th.equal(plain["log_std"], fresh["log_std"])
