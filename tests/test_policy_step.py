"""The trust-region step: its Fisher-vector product."""

import copy

import torch as th
from sb3_contrib.common.utils import flat_grad
from stable_baselines3.common.distributions import Distribution, kl_divergence
from torch import nn

from sb3_qprop import QProp
from sb3_qprop.common.fast_critic import unflatten_like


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
    product = model.hessian_vector_product(params, grad_kl, vector)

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
