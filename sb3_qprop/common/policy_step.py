"""
The policy step: how the actor moves on the Q-Prop surrogate (:class:`~sb3_qprop.common.surrogate.Surrogate`), behind
one interface. :class:`TrustRegionStep` is TRPO's (the paper's main update), :class:`AdamStep` the paper's "vanilla"
gradient update, :class:`PPOStep` PPO's clipped update, which also fits V_phi in its loss as SB3's PPO does.
"""

import copy
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import partial
from typing import Protocol

import numpy as np
import torch as th
from sb3_contrib.common.utils import conjugate_gradient_solver
from stable_baselines3.common.distributions import Distribution, kl_divergence
from stable_baselines3.common.logger import Logger
from torch import nn
from torch.nn import functional as F

from sb3_qprop.common.fisher import hessian_vector_product
from sb3_qprop.common.surrogate import PolicyBatch, Surrogate, SurrogatePolicy
from sb3_qprop.common.utils import check_finite, copy_flat_into, flat, flat_gradient


class StepPolicy(SurrogatePolicy, Protocol):
    """What the policy steps need of a policy beyond the surrogate's: V_phi, for PPO's loss."""

    def predict_values(self, obs: th.Tensor) -> th.Tensor: ...

    def value_parameters(self) -> list[nn.Parameter]: ...


@dataclass(frozen=True)
class PolicyStepProblem:
    """
    What one policy step works on.

    :param policy: the policy
    :param actor_params: the parameters the step moves (the actor's)
    :param batch: the batch, with A_hat, A_bar and eta
    :param surrogate: the surrogate on the whole batch (its l, c, nu and replay states)
    :param old_distribution: pi_old on the batch's states
    :param old_replay_distribution: pi_old on the surrogate's replay states (None without them)
    :param num_timesteps: the env steps so far, for error messages
    """

    policy: StepPolicy
    actor_params: list[nn.Parameter]
    batch: PolicyBatch
    surrogate: Surrogate
    old_distribution: Distribution
    old_replay_distribution: Distribution | None
    num_timesteps: int


class PolicyStep(ABC):
    """One policy update per iteration."""

    #: whether the step also fits V_phi (otherwise the algorithm fits it after the step)
    fits_value_function: bool = False
    #: the optimizers whose learning rate follows the model's ``learning_rate`` schedule, beyond V_phi's
    scheduled_optimizers: tuple[th.optim.Optimizer, ...] = ()

    @abstractmethod
    def __call__(self, problem: PolicyStepProblem, logger: Logger) -> float:
        """Move the actor; :return: the KL divergence between the old and the new policy on the batch's states"""


class TrustRegionStep(PolicyStep):
    """
    TRPO's natural gradient step: CG on the Fisher (the KL Hessian), a step to the KL bound, a backtracking line search
    on the full surrogate (the Q term included) under the KL bound.

    With ``replay_trust_region`` and replay states, the KL on the replay states is bounded by ``target_kl`` too: the
    direction solves (F_batch + F_replay) d = g, the step is scaled so that the larger of the two quadratic KL models
    meets ``target_kl``, and the line search requires both KLs within it.
    """

    def __init__(
        self,
        target_kl: float,
        cg_max_steps: int,
        cg_damping: float,
        line_search_shrinking_factor: float,
        line_search_max_iter: int,
        replay_trust_region: bool,
    ):
        self.target_kl = target_kl
        self.cg_max_steps = cg_max_steps
        self.cg_damping = cg_damping
        self.line_search_shrinking_factor = line_search_shrinking_factor
        self.line_search_max_iter = line_search_max_iter
        self.replay_trust_region = replay_trust_region

    def __call__(self, problem: PolicyStepProblem, logger: Logger) -> float:
        actor_params, surrogate, old_distribution = problem.actor_params, problem.surrogate, problem.old_distribution
        replay = None
        if self.replay_trust_region and problem.old_replay_distribution is not None:
            assert surrogate.replay_observations is not None
            replay = (surrogate.replay_observations, problem.old_replay_distribution)
        objective, distribution = surrogate()
        kl_div = kl_divergence(distribution, old_distribution).mean()
        policy_gradient = flat_gradient(objective, actor_params, retain_graph=True)
        check_finite(policy_gradient.detach().cpu().numpy(), "policy gradient", problem.num_timesteps)
        grad_kl = flat_gradient(kl_div, actor_params, create_graph=True, retain_graph=True)

        products = [partial(hessian_vector_product, actor_params, grad_kl, damping=self.cg_damping)]
        if replay is not None:
            replay_observations, old_replay_distribution = replay
            replay_kl = kl_divergence(problem.policy.get_distribution(replay_observations), old_replay_distribution).mean()
            grad_replay_kl = flat_gradient(replay_kl, actor_params, create_graph=True, retain_graph=True)
            products.append(partial(hessian_vector_product, actor_params, grad_replay_kl, damping=self.cg_damping))

        def fisher_product(vector: th.Tensor) -> th.Tensor:
            # the sum of the Fishers, damped once
            extra = sum(product(vector) - self.cg_damping * vector for product in products[1:])
            return products[0](vector) + extra

        search_direction = conjugate_gradient_solver(fisher_product, policy_gradient, max_iter=self.cg_max_steps)
        curvature = max(float(search_direction @ product(search_direction, retain_graph=False)) for product in products)
        success, new_kl = False, 0.0
        if np.isfinite(curvature) and curvature > 0:
            success, new_kl = self._line_search(problem, actor_params, search_direction, curvature, objective.item(), replay)
        logger.record("train/is_line_search_success", float(success))
        return new_kl

    def _line_search(
        self,
        problem: PolicyStepProblem,
        actor_params: list[nn.Parameter],
        search_direction: th.Tensor,
        curvature: float,
        old_objective: float,
        replay: tuple[th.Tensor, Distribution] | None,
    ) -> tuple[bool, float]:
        """:return: whether a step was accepted, and its KL on the batch states (0 where none was)"""
        max_step = np.sqrt(2 * self.target_kl / curvature)
        original_params = th.nn.utils.parameters_to_vector(actor_params).detach().clone()
        with th.no_grad():
            step_fraction = 1.0
            for _ in range(self.line_search_max_iter):
                copy_flat_into(actor_params, original_params + step_fraction * max_step * search_direction)
                new_objective, new_distribution = problem.surrogate()
                new_kl = kl_divergence(new_distribution, problem.old_distribution).mean().item()
                bound_kl = new_kl
                if replay is not None:
                    new_replay_distribution = problem.policy.get_distribution(replay[0])
                    bound_kl = max(new_kl, kl_divergence(new_replay_distribution, replay[1]).mean().item())
                if bound_kl <= self.target_kl and new_objective.item() > old_objective:
                    return True, new_kl
                step_fraction *= self.line_search_shrinking_factor
            copy_flat_into(actor_params, original_params)
        return False, 0.0


class RestorePoint:
    """
    The parameters and optimizer states before a step of several updates (Adam's steps, PPO's minibatches): a
    non-finite gradient at any update puts them back before it raises, so that the failed step changes nothing.
    """

    def __init__(self, params: list[nn.Parameter], optimizers: tuple[th.optim.Optimizer, ...]):
        self.params = params
        self.optimizers = optimizers
        self.flat_params = th.nn.utils.parameters_to_vector(params).detach().clone()
        self.optimizer_states = [copy.deepcopy(optimizer.state_dict()) for optimizer in optimizers]

    def check_finite(self, flat_gradients: th.Tensor, what: str, num_timesteps: int) -> None:
        """Raise a ValueError naming ``what`` if ``flat_gradients`` is not finite, after restoring the restore point."""
        if not bool(th.isfinite(flat_gradients).all()):
            copy_flat_into(self.params, self.flat_params)
            for optimizer, state in zip(self.optimizers, self.optimizer_states, strict=True):
                optimizer.load_state_dict(state)
        check_finite(flat_gradients.cpu().numpy(), what, num_timesteps)


class AdamStep(PolicyStep):
    """
    ``gradient_steps`` Adam steps on the surrogate (the paper's "vanilla" policy gradient update), stopping early beyond
    ``target_kl``. A non-finite gradient at any step undoes the earlier steps (actor and optimizer state) before it
    raises.
    """

    def __init__(self, optimizer: th.optim.Optimizer, gradient_steps: int, target_kl: float):
        self.optimizer = optimizer
        self.gradient_steps = gradient_steps
        self.target_kl = target_kl

    def __call__(self, problem: PolicyStepProblem, logger: Logger) -> float:
        actor_params = problem.actor_params
        kl_div = 0.0
        restore_point = RestorePoint(actor_params, (self.optimizer,))
        for _ in range(self.gradient_steps):
            objective, _ = problem.surrogate()
            gradients = th.autograd.grad(-objective, actor_params)
            restore_point.check_finite(flat(list(gradients)), "policy gradient", problem.num_timesteps)
            for param, gradient in zip(actor_params, gradients, strict=True):
                param.grad = gradient
            self.optimizer.step()
            with th.no_grad():
                new_distribution = problem.policy.get_distribution(problem.batch.observations)
                kl_div = kl_divergence(new_distribution, problem.old_distribution).mean().item()
            if kl_div > self.target_kl:
                break
        return kl_div


class PPOStep(PolicyStep):
    """
    PPO's update (SB3's ``PPO.train``) with Q-Prop's estimator: ``n_epochs`` over shuffled minibatches of
    ``batch_size``, each minimising

        -[mean(min(ratio l, clip(ratio) l)) + c mean(eta Q_w(s, mu_theta(s)))] - ent_coef H + vf_coef MSE(V_phi, R)

    (with nu != 0 the on-policy part weighed by 1 - nu and nu c mean_replay[Q_w(s, mu_theta(s))] added, on the
    minibatch's share of the replay states), gradient norm clipped to ``max_grad_norm`` over actor and V_phi. Without
    ``fit_value_function`` the loss has no V_phi term, the clipping covers the actor only, and V_phi is left to the
    value fit after the step.
    l = A_hat - eta A_bar, eta and A_bar come from this iteration's critic, computed once for the batch; l is
    standardised per minibatch, as SB3's PPO standardises the advantage, and c is then the same 1 / std, so the first
    minibatch's gradient (ratio 1) is Q-Prop's estimator on it, times c. Across epochs only the ratio changes. The
    clipping bounds the likelihood-ratio term only: the analytic (and off-policy) term keeps pulling mu_theta along
    grad_a Q_w in every epoch, unclipped, and only ``target_kl``'s early stop (1.5 ``target_kl`` of approximate KL, as
    SB3's) or the number of epochs bounds how far it moves the policy.
    A non-finite gradient at any minibatch undoes the steps before it (actor, V_phi and optimizer states) before it
    raises. Logged as SB3's PPO logs them (each minibatch's losses, the early-stopped one's included; ``train/loss``
    the last minibatch's), except that ``train/policy_gradient_loss`` is minus the whole objective, the analytic term
    included.

    :param actor_optimizer: the actor's optimizer (PPO's one Adam over actor and V_phi, as two: Adam is per parameter)
    :param value_optimizer: V_phi's optimizer
    :param clip_range: the clipping parameter at this iteration (of its schedule)
    :param target_kl: the approximate KL beyond 1.5 times which the epochs stop (None: no early stop)
    :param normalize_advantage: standardise l per minibatch (of more than one sample)
    :param consistent_scaling: divide the analytic term by the same std (``analytic_scaling="consistent"``)
    :param fit_value_function: fit V_phi in the loss (``ppo_value_fit="combined"``, SB3's PPO); otherwise the step
        leaves V_phi alone (``"separate"``)
    :param verbose: print the early stop at verbosity 1 or more
    :param clip_analytic: drop the analytic term of the samples whose ratio term PPO clips (``ppo_clip_analytic``)
    """

    def __init__(
        self,
        actor_optimizer: th.optim.Optimizer,
        value_optimizer: th.optim.Optimizer,
        n_epochs: int,
        batch_size: int,
        clip_range: float,
        ent_coef: float,
        vf_coef: float,
        max_grad_norm: float,
        target_kl: float | None,
        normalize_advantage: bool,
        consistent_scaling: bool,
        fit_value_function: bool = True,
        verbose: int = 0,
        clip_analytic: bool = False,
    ):
        self.fits_value_function = fit_value_function
        self.clip_analytic = clip_analytic
        self.optimizers = (actor_optimizer, value_optimizer) if fit_value_function else (actor_optimizer,)
        self.scheduled_optimizers = (actor_optimizer,)
        self.n_epochs = n_epochs
        self.batch_size = batch_size
        self.clip_range = clip_range
        self.ent_coef = ent_coef
        self.vf_coef = vf_coef
        self.max_grad_norm = max_grad_norm
        self.target_kl = target_kl
        self.normalize_advantage = normalize_advantage
        self.consistent_scaling = consistent_scaling
        self.verbose = verbose

    def __call__(self, problem: PolicyStepProblem, logger: Logger) -> float:
        policy, batch, surrogate = problem.policy, problem.batch, problem.surrogate
        params = problem.actor_params + (policy.value_parameters() if self.fits_value_function else [])
        clip_range = self.clip_range
        n_samples = len(batch.advantages)
        n_minibatches = -(-n_samples // self.batch_size)
        replay = surrogate.replay_observations
        replay_groups = replay.tensor_split(n_minibatches) if replay is not None else None
        losses: dict[str, list[float]] = {"pg": [], "value": [], "entropy": [], "clip": [], "kl": []}
        loss = th.zeros(())
        restore_point = RestorePoint(params, self.optimizers)  # a non-finite gradient undoes the minibatch steps before it
        continue_training = True
        for epoch in range(self.n_epochs):
            losses["kl"] = []
            indices = th.as_tensor(np.random.permutation(n_samples), device=batch.eta.device)
            for group, minibatch_indices in enumerate(indices.split(self.batch_size)):
                minibatch = batch.select(minibatch_indices)
                minibatch_surrogate = Surrogate.of_batch(
                    policy,
                    minibatch,
                    self.normalize_advantage and len(minibatch_indices) > 1,
                    self.consistent_scaling,
                    surrogate.nu,
                    replay_groups[group] if replay_groups is not None else None,
                    surrogate.interpolate_log_std,
                    self.clip_analytic,
                )
                objective, distribution = minibatch_surrogate(clip_range)
                log_ratio = distribution.log_prob(minibatch.actions) - minibatch.old_log_prob
                entropy_loss = -distribution.entropy().mean()  # type: ignore[union-attr]
                loss = -objective + self.ent_coef * entropy_loss
                # the minibatch's losses are logged before the early stop, as SB3's PPO logs them
                losses["pg"].append(-objective.item())
                losses["entropy"].append(entropy_loss.item())
                losses["clip"].append(th.mean((th.abs(th.exp(log_ratio.detach()) - 1) > clip_range).float()).item())
                if self.fits_value_function:
                    value_loss = F.mse_loss(minibatch.returns, policy.predict_values(minibatch.observations).flatten())
                    loss = loss + self.vf_coef * value_loss
                    losses["value"].append(value_loss.item())
                with th.no_grad():
                    # http://joschu.net/blog/kl-approx.html, as SB3's PPO
                    approx_kl = ((th.exp(log_ratio) - 1) - log_ratio).mean().item()
                losses["kl"].append(approx_kl)
                if self.target_kl is not None and approx_kl > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl:.2f}")
                    break
                gradients = th.autograd.grad(loss, params)
                restore_point.check_finite(flat(list(gradients)), "PPO gradient", problem.num_timesteps)
                for param, gradient in zip(params, gradients, strict=True):
                    param.grad = gradient
                th.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
                for optimizer in self.optimizers:
                    optimizer.step()
                    optimizer.zero_grad(set_to_none=True)
            if not continue_training:
                break
        logger.record("train/policy_gradient_loss", float(np.mean(losses["pg"])) if losses["pg"] else 0.0)
        if self.fits_value_function:
            logger.record("train/value_loss", float(np.mean(losses["value"])) if losses["value"] else 0.0)
        logger.record("train/entropy_loss", float(np.mean(losses["entropy"])) if losses["entropy"] else 0.0)
        logger.record("train/clip_fraction", float(np.mean(losses["clip"])) if losses["clip"] else 0.0)
        logger.record("train/approx_kl", float(np.mean(losses["kl"])))
        logger.record("train/clip_range", clip_range)
        logger.record("train/loss", loss.item())
        with th.no_grad():
            new_distribution = policy.get_distribution(batch.observations)
            return kl_divergence(new_distribution, problem.old_distribution).mean().item()
