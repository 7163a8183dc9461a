"""
The Fisher information of a Gaussian policy: the matrix that the trust-region step inverts by conjugate gradient.

:func:`hessian_vector_product` is the product the step itself uses (the Hessian of the KL by double backward, as in
sb3-contrib's TRPO); :func:`gaussian_fisher_product` is the same matrix in closed form for a diagonal Gaussian with a
state-independent log-std, for many vectors at once (nu="auto"'s Fisher metric).
"""

from collections.abc import Callable
from typing import Protocol

import torch as th
from torch import nn

from sb3_qprop.common.utils import flat_gradient


class GaussianPolicy(Protocol):
    """What the closed-form Fisher needs of a policy: mu(s), and the state-independent log-std."""

    log_std: nn.Parameter

    def mean_actions(self, obs: th.Tensor) -> th.Tensor: ...


def hessian_vector_product(
    params: list[nn.Parameter], grad_kl: th.Tensor, vector: th.Tensor, damping: float, retain_graph: bool = True
) -> th.Tensor:
    """
    The product of the Fisher information matrix (the Hessian of the KL divergence at theta_old) with a vector, plus
    ``damping * vector``: the matrix that conjugate gradient inverts in the trust-region step (as in sb3-contrib's
    TRPO).

    :param params: the parameters the Hessian is taken with respect to (the actor's)
    :param grad_kl: flat gradient of the KL divergence between the old and the current policy, computed with
        ``create_graph=True``
    :param vector: the vector to multiply, flat, of the size of ``params``
    :param damping: the damping added (``cg_damping``)
    :param retain_graph: keep the graph of ``grad_kl`` for further products
    :return: (F + damping I) vector, flat
    """
    jacobian_vector_product = (grad_kl * vector).sum()
    return flat_gradient(jacobian_vector_product, params, retain_graph=retain_graph) + damping * vector


class _MeanActions(nn.Module):
    """mu_theta(s) of a policy as a module's forward pass, for ``torch.func.functional_call``"""

    def __init__(self, policy: GaussianPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.policy.mean_actions(observations)


def gaussian_fisher_product(
    policy: GaussianPolicy,
    named_params: list[tuple[str, nn.Parameter]],
    state_sets: list[th.Tensor],
    damping: float,
) -> Callable[[th.Tensor], th.Tensor]:
    """
    The matrix of the trust-region step for a stack of vectors: V -> V (F + damping I), V of shape (R, P), with F the
    sum over ``state_sets`` of the Fisher (the KL Hessian at theta_old, the current parameters) on each set: the batch
    states, and the replay states where the step bounds the KL there too.

    For the diagonal Gaussian policy with a state-independent log-std, F is known in closed form. The step's KL is
    SB3's ``kl_divergence(...).mean()``, the mean over states and action dimensions (d of them, as in sb3-contrib's
    TRPO), so F is E_s[J(s)^T diag(sigma^-2) J(s)] / d on the mean network's parameters (J the Jacobian of mu(s)),
    2 I / d on the log-std, and 0 between the two. So the R products are one batched Jacobian-vector product (forward
    mode) and one batched vector-Jacobian product per set of states, faster than the double-backward product of
    :func:`hessian_vector_product` batched through ``autograd.grad(is_grads_batched=True)``
    (docs/benchmarks/auto_nu.md).

    :param policy: the policy (its ``mean_actions`` and ``log_std``)
    :param named_params: the policy's parameters that the step moves, with their names in ``policy.named_parameters()``
        (P entries in all, the log-std among them)
    :param state_sets: the sets of states whose KL the step bounds
    :param damping: the damping added (``cg_damping``)
    """
    mean_network = _MeanActions(policy)
    actor_params = [param for _, param in named_params]
    is_mean = [param is not policy.log_std for param in actor_params]
    mean_params = tuple(param.detach() for param, keep in zip(actor_params, is_mean, strict=True) if keep)
    mean_names = [f"policy.{name}" for (name, _), keep in zip(named_params, is_mean, strict=True) if keep]
    sizes = [param.numel() for param in actor_params]
    inverse_variance = th.exp(-2 * policy.log_std.detach())
    action_dim = policy.log_std.numel()

    def mean_actions_on(states: th.Tensor) -> Callable[..., th.Tensor]:
        def mean_actions(*params: th.Tensor) -> th.Tensor:
            return th.func.functional_call(mean_network, dict(zip(mean_names, params, strict=True)), (states,))

        return mean_actions

    # per set of states: mu(s; params), and its vector-Jacobian product (one forward pass, shared by every product)
    mean_functions = [mean_actions_on(states) for states in state_sets]
    vector_jacobians = [th.func.vjp(function, *mean_params)[1] for function in mean_functions]

    def product(vectors: th.Tensor) -> th.Tensor:
        pieces = vectors.split(sizes, dim=1)
        tangents = tuple(
            piece.reshape(len(vectors), *param.shape)
            for piece, param, keep in zip(pieces, actor_params, is_mean, strict=True)
            if keep
        )
        mean_product = [th.zeros_like(tangent) for tangent in tangents]
        for states, mean_actions, vector_jacobian in zip(state_sets, mean_functions, vector_jacobians, strict=True):
            jacobian_vectors = th.func.vmap(
                lambda *tangent, mean_actions=mean_actions: th.func.jvp(mean_actions, mean_params, tangent)[1]
            )(*tangents)  # (R, N, A)
            weighted = jacobian_vectors * inverse_variance / (len(states) * action_dim)
            for total, term in zip(mean_product, th.func.vmap(vector_jacobian)(weighted), strict=True):
                total += term
        mean_terms = iter(mean_product)
        columns = [
            next(mean_terms).reshape(len(vectors), -1) if keep else 2.0 * len(state_sets) / action_dim * piece
            for piece, keep in zip(pieces, is_mean, strict=True)
        ]
        return th.cat(columns, dim=1) + damping * vectors

    return product
