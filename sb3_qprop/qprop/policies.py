"""Policies for Q-Prop: SB3's Gaussian actor-critic plus an off-policy Q critic Q_w(s, a) and its target."""

import copy
import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_qprop.common.control_variate import taylor_advantage
from sb3_qprop.common.critic import QNetwork

__all__ = ["MlpPolicy", "QPropPolicy"]

#: log(sqrt(2 pi)), the constant of the Gaussian log-density, as torch.distributions.Normal.log_prob computes it
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


class QPropPolicy(ActorCriticPolicy):
    """
    Actor-critic policy for Q-Prop: a diagonal Gaussian actor N(mu_theta(s), diag sigma^2) with a
    state-independent sigma, a value function V_phi(s) for GAE, and the off-policy critic Q_w(s, a)
    (``qf``) with its Polyak-averaged target (``qf_target``).

    ``self.optimizer`` optimises the value function only: the actor is updated by Q-Prop's own step
    (trust region or Adam) and the critic by its own optimizer, owned by the algorithm.

    A features extractor shared by actor and value function (``share_features_extractor=True``, SB3's default) is
    part of the actor (:meth:`actor_named_parameters`), as in sb3-contrib's TRPO: only the policy step moves it, so
    the KL bound covers every parameter the policy depends on. With separate extractors, each goes with its network.

    Defaults follow the paper (Appendix D): policy mean 100-50-25 with tanh, critic 100-100 with ReLU
    and the action joined after the first hidden layer. SB3's ``MlpExtractor`` uses one activation for
    all layers, so the third policy layer also has a tanh (the paper leaves it linear).

    :param qf_net_arch: Hidden layer sizes of the critic Q_w
    :param qf_activation_fn: Activation of the critic's hidden layers
    :param qf_action_layer: Hidden layer of the critic whose input receives the action (0 = the input)
    :param n_critics: Number of critics. With 2 (TD3's clipped double-Q), all are trained on the minimum of their
        targets, which counters the overestimation of a single critic; the policy step uses the first (``qf``).

    The remaining parameters are those of ``stable_baselines3.common.policies.ActorCriticPolicy``.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        *args: Any,
        qf_net_arch: list[int] | None = None,
        qf_activation_fn: type[nn.Module] = nn.ReLU,
        qf_action_layer: int = 1,
        n_critics: int = 1,
        **kwargs: Any,
    ):
        if not (isinstance(n_critics, int) and n_critics >= 1):
            raise ValueError(f"n_critics must be an integer >= 1, got {n_critics!r}")
        self.n_critics = n_critics
        if net_arch is None:
            net_arch = dict(pi=[100, 50, 25], vf=[100, 100])
        self.qf_net_arch = [100, 100] if qf_net_arch is None else list(qf_net_arch)
        self.qf_activation_fn = qf_activation_fn
        self.qf_action_layer = qf_action_layer
        if kwargs.get("optimizer_class", th.optim.Adam) is th.optim.Adam and kwargs.get("optimizer_kwargs") is None:
            # SB3's default (eps=1e-5), with the fused kernel: the value function takes many small Adam steps.
            kwargs["optimizer_kwargs"] = {"eps": 1e-5, "fused": True}
        super().__init__(observation_space, action_space, lr_schedule, net_arch, activation_fn, *args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        assert isinstance(self.observation_space, spaces.Box) and isinstance(self.action_space, spaces.Box)
        self.qf = self._make_critic()
        self.qf_target = copy.deepcopy(self.qf)
        self.qf_target.requires_grad_(False)
        # TD3's clipped double-Q: n_critics - 1 more critics, trained on the same (minimum) target; the policy's
        # terms (A_bar, the analytic and the off-policy term) use qf alone. Empty for n_critics = 1.
        self.qf_twins = nn.ModuleList(self._make_critic() for _ in range(self.n_critics - 1))
        self.qf_twin_targets = copy.deepcopy(self.qf_twins)
        self.qf_twin_targets.requires_grad_(False)
        # Rebuild the SB3 optimizer over the value function only (it must not touch the actor or Q_w).
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.value_parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def _make_critic(self) -> QNetwork:
        """:return: a new critic Q_w of this policy's critic settings (``qf_*``, ``normalize_images``)"""
        return QNetwork(
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,  # type: ignore[arg-type]
            self.qf_net_arch,
            self.qf_activation_fn,
            self.qf_action_layer,
            normalize_images=self.normalize_images,
        )

    def _actor_parameter_ids(self) -> set[int]:
        """:return: ids of the parameters mu_theta and sigma depend on: actor extractor, policy net, action net, log_std"""
        modules = [self.pi_features_extractor, self.mlp_extractor.policy_net, self.action_net]
        return {id(param) for module in modules for param in module.parameters()} | {id(self.log_std)}

    def actor_named_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """
        :return: (name, parameter) of the actor, the parameters Q-Prop's policy step changes: mean network (with its
            features extractor, also where it is shared with the value function) and log_std
        """
        actor_ids = self._actor_parameter_ids()
        return [(name, param) for name, param in self.named_parameters() if id(param) in actor_ids]

    def value_parameters(self) -> list[nn.Parameter]:
        """
        :return: Parameters of the value function V_phi: its own features extractor (none where it shares the actor's),
            value net and value head
        """
        modules = [self.vf_features_extractor, self.mlp_extractor.value_net, self.value_net]
        value_ids = {id(param) for module in modules for param in module.parameters()} - self._actor_parameter_ids()
        return [param for _, param in self.named_parameters() if id(param) in value_ids]

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        SB3's ``ActorCriticPolicy.forward`` (actions, values, log-probabilities; what ``collect_rollouts`` calls at every
        step), with the diagonal Gaussian computed in place: the same operations as ``torch.distributions.Normal``'s
        ``rsample`` and ``log_prob`` on the same random numbers, so the same results bit for bit, without building a
        ``Normal`` object and checking its arguments, a large share of the call's time at batch size 1 or 2
        (``tests/test_policies.py`` checks the equality; docs/benchmarks/speed.md measures the time).

        Other action distributions (gSDE) go through SB3's ``forward``, and so do a non-finite mean and a NaN or zero
        sigma while torch's argument checks are on (its default), so that its error still names the problem.
        """
        if not isinstance(self.action_dist, DiagGaussianDistribution):
            return super().forward(obs, deterministic)
        features = self.extract_features(obs)
        if self.share_features_extractor:
            latent_pi, latent_vf = self.mlp_extractor(features)
        else:
            pi_features, vf_features = features
            latent_pi = self.mlp_extractor.forward_actor(pi_features)
            latent_vf = self.mlp_extractor.forward_critic(vf_features)
        values = self.value_net(latent_vf)
        mean = self.action_net(latent_pi)
        std = th.ones_like(mean) * self.log_std.exp()  # DiagGaussianDistribution.proba_distribution
        if th.distributions.Distribution._validate_args and not bool(th.isfinite(mean).all() & (std > 0).all()):
            return super().forward(obs, deterministic)  # torch's ValueError: a non-finite mean, a NaN or zero sigma
        # Normal.rsample: loc + eps * scale, eps from torch.empty(...).normal_() (Normal.mode: loc)
        actions = mean if deterministic else mean + th.empty_like(mean).normal_() * std
        # Normal.log_prob, summed over the action dimensions (sum_independent_dims)
        log_prob = (-((actions - mean) ** 2) / (2 * std**2) - std.log() - _LOG_SQRT_2PI).sum(dim=1)
        return actions.reshape((-1, *self.action_space.shape)), values, log_prob  # type: ignore[misc]

    def mean_actions(self, obs: th.Tensor) -> th.Tensor:
        """:return: mu_theta(s), the mean of the Gaussian policy (before any clipping)"""
        features = super(ActorCriticPolicy, self).extract_features(obs, self.pi_features_extractor)
        return self.action_net(self.mlp_extractor.forward_actor(features))

    def taylor_advantage(self, obs: th.Tensor, actions: th.Tensor, qf: nn.Module | None = None) -> th.Tensor:
        """
        :param obs: states s
        :param actions: actions a taken in them
        :param qf: the critic Q_w (default: the policy's ``qf``)
        :return: A_bar = grad_a Q_w(s, a)|_{a=mu(s)} . (a - mu(s)) (Eq. 8): the first-order Taylor expansion of the
            critic around the policy's mean action, the control variate's term; no gradient flows to the actor
        """
        qf = self.qf if qf is None else qf
        with th.no_grad():
            mean_actions = self.mean_actions(obs)
        mean_actions.requires_grad_(True)
        action_gradient = th.autograd.grad(qf(obs, mean_actions).sum(), mean_actions)[0]
        return taylor_advantage(action_gradient, actions, mean_actions.detach())

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            qf_net_arch=self.qf_net_arch,
            qf_activation_fn=self.qf_activation_fn,
            qf_action_layer=self.qf_action_layer,
            n_critics=self.n_critics,
        )
        return data

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        self.qf_target.train(False)
        self.qf_twin_targets.train(False)

    def q_networks(self) -> list[QNetwork]:
        """:return: the critics: ``qf`` (used by the policy step) and its twins"""
        return [self.qf, *self.qf_twins]  # type: ignore[list-item]

    def q_target_networks(self) -> list[QNetwork]:
        """:return: the target networks of :meth:`q_networks`, in the same order"""
        return [self.qf_target, *self.qf_twin_targets]  # type: ignore[list-item]


MlpPolicy = QPropPolicy
