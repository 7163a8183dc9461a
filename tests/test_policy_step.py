"""The policy step: the Fisher-vector product, and a shared features extractor with batch norm and dropout."""

import copy

import numpy as np
import pytest
import torch as th
from sb3_contrib.common.utils import flat_grad
from stable_baselines3.common.distributions import Distribution, kl_divergence
from stable_baselines3.common.logger import configure
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_qprop import QProp
from sb3_qprop.common.fisher import hessian_vector_product
from sb3_qprop.common.utils import unflatten_like


class _DistributionOf(nn.Module):
    """The policy's action distribution as a module call, for ``torch.func.functional_call``."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, observations: th.Tensor) -> Distribution:
        return self.policy.get_distribution(observations)


def test_hessian_vector_product_is_the_damped_kl_hessian():
    """hessian_vector_product(v) = (F + cg_damping I) v, F the Hessian of the KL at theta_old (full Hessian, small net)."""
    model = QProp(
        "MlpPolicy", "Pendulum-v1", n_steps=32, cg_damping=0.1, policy_kwargs=dict(net_arch=dict(pi=[4], vf=[4])), seed=0
    )
    observations = th.randn(32, 3, generator=th.Generator().manual_seed(0))
    named = model.policy.actor_named_parameters()
    params = [param for _, param in named]
    with th.no_grad():
        old_distribution = copy.copy(model.policy.get_distribution(observations))
    kl = kl_divergence(model.policy.get_distribution(observations), old_distribution).mean()
    grad_kl = flat_grad(kl, params, create_graph=True, retain_graph=True)
    vector = th.randn(grad_kl.numel(), generator=th.Generator().manual_seed(1))
    product = hessian_vector_product(params, grad_kl, vector, model.cg_damping)

    module = _DistributionOf(model.policy)

    def kl_at(flat_params: th.Tensor) -> th.Tensor:
        tensors = {
            f"policy.{name}": tensor for (name, _), tensor in zip(named, unflatten_like(flat_params, params), strict=True)
        }
        distribution = th.func.functional_call(module, tensors, (observations,), strict=False)
        return kl_divergence(distribution, old_distribution).mean()

    hessian = th.autograd.functional.hessian(kl_at, th.nn.utils.parameters_to_vector(params).detach())
    assert hessian.abs().max() > 1e-3  # not trivially zero
    assert th.allclose(product, hessian @ vector + 0.1 * vector, rtol=1e-4, atol=1e-6)


class FlattenBatchNormDropoutExtractor(BaseFeaturesExtractor):
    """SB3's tests/test_train_eval_mode.py extractor: flatten, batch norm, dropout (p = 0.5)."""

    def __init__(self, observation_space):
        super().__init__(observation_space, get_flattened_obs_dim(observation_space))
        self.flatten = nn.Flatten()
        self.batch_norm = nn.BatchNorm1d(self._features_dim)
        self.dropout = nn.Dropout(0.5)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.dropout(self.batch_norm(self.flatten(observations)))


def _batch_norm_model(share_features_extractor: bool = True, **kwargs) -> QProp:
    policy_kwargs = dict(
        net_arch=[16, 16],
        features_extractor_class=FlattenBatchNormDropoutExtractor,
        share_features_extractor=share_features_extractor,
    )
    return QProp("MlpPolicy", "Pendulum-v1", n_steps=256, learning_starts=256, policy_kwargs=policy_kwargs, seed=1, **kwargs)


def test_train_with_batch_norm():
    """
    As SB3's test_train_eval_mode.py::test_a2c_ppo_train_with_batch_norm: the shared extractor's batch norm is
    trained (by the policy step, as in sb3-contrib TRPO) and its running statistics are updated (by the value fit).
    """
    model = _batch_norm_model()
    batch_norm = model.policy.features_extractor.batch_norm
    assert model.policy.pi_features_extractor is model.policy.vf_features_extractor is model.policy.features_extractor
    bias_before, running_mean_before = batch_norm.bias.clone(), batch_norm.running_mean.clone()
    model.learn(200)
    assert not th.isclose(bias_before, batch_norm.bias).any()
    assert not th.isclose(running_mean_before, batch_norm.running_mean).any()


def test_train_with_separate_batch_norm_extractors():
    """The actor's extractor is trained by the policy step, the value function's by the value fit."""
    model = _batch_norm_model(share_features_extractor=False)
    actor_norm, value_norm = model.policy.pi_features_extractor.batch_norm, model.policy.vf_features_extractor.batch_norm
    actor_bias, value_bias = actor_norm.bias.clone(), value_norm.bias.clone()
    value_running_mean = value_norm.running_mean.clone()
    model.learn(200)
    assert not th.isclose(actor_bias, actor_norm.bias).any()
    assert not th.isclose(value_bias, value_norm.bias).any()
    assert not th.isclose(value_running_mean, value_norm.running_mean).any()


@pytest.mark.parametrize("policy_update", ["trpo", "adam"])
def test_dropout_does_not_break_the_policy_step(tmp_path, policy_update):
    """
    The policy step sees the policy that acted (eval mode): the line search succeeds and the KL of the trust region
    is that of the deterministic policy; prediction in eval mode is deterministic.
    """
    model = _batch_norm_model(policy_update=policy_update)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(1024)
    header, *rows = [line.split(",") for line in (tmp_path / "progress.csv").read_text().splitlines()]
    rows = [row for row in rows if row[header.index("train/kl_divergence")]]  # the train/ values of an iteration
    kl = [float(row[header.index("train/kl_divergence")]) for row in rows]  # are logged with the next one's rollout
    assert len(kl) == 3 and all(0 < value <= model.target_kl for value in kl), kl
    if policy_update == "trpo":
        assert all(float(row[header.index("train/is_line_search_success")]) == 1.0 for row in rows)
    observations = np.stack([model.observation_space.sample() for _ in range(8)])
    first, _ = model.predict(observations, deterministic=True)
    second, _ = model.predict(observations, deterministic=True)
    assert np.array_equal(first, second)
