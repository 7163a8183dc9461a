"""
The Q-Prop surrogate of one batch: the objective whose gradient at theta_old is the estimator (Eq. 9, with the
off-policy term of Eq. 17), as a function of the policy, the batch, the control variate and nu.

:class:`PolicyBatch` holds one batch as the policy step sees it; :class:`Surrogate` is L(theta) on it. The policy steps
(:mod:`sb3_qprop.common.policy_step`) maximise it.
"""

from dataclasses import dataclass, replace
from typing import NamedTuple, Protocol

import torch as th
from stable_baselines3.common.distributions import Distribution
from torch import nn

from sb3_qprop.common.control_variate import learning_signal, likelihood_ratio_term


class SurrogatePolicy(Protocol):
    """What the surrogate needs of a policy (``sb3_qprop.QPropPolicy`` has it): pi(a|s), mu(s), Q_w(s, a)."""

    log_std: nn.Parameter

    def get_distribution(self, obs: th.Tensor) -> Distribution: ...

    def mean_actions(self, obs: th.Tensor) -> th.Tensor: ...

    def qf(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor: ...


class PolicyBatch(NamedTuple):
    """
    One batch of the policy step: states s_t, actions a_t, log pi_old(a_t|s_t), the GAE advantages A_hat_t, the returns
    (V_phi's targets), A_bar_t (Eq. 8, from this iteration's critic) and eta_t.
    """

    observations: th.Tensor
    actions: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    taylor_advantages: th.Tensor
    eta: th.Tensor

    def select(self, indices: th.Tensor | slice) -> "PolicyBatch":
        """:return: the samples ``indices`` of the batch"""
        return PolicyBatch(*(tensor[indices] for tensor in self))


def ppo_active(ratio: th.Tensor, signal: th.Tensor, clip_range: float) -> th.Tensor:
    """
    :return: 1 for each sample whose term min(ratio l, clip(ratio, 1 -+ eps) l) has a gradient, 0 where PPO clips it
        (ratio above 1 + eps with l > 0, or below 1 - eps with l < 0), as a float tensor
    """
    clipped = ((ratio > 1 + clip_range) & (signal > 0)) | ((ratio < 1 - clip_range) & (signal < 0))
    return (~clipped).to(signal.dtype)


def off_policy_objective(policy: SurrogatePolicy, states: th.Tensor, analytic_scale: float) -> th.Tensor:
    """c * mean_states[Q_w(s, mu_theta(s))], whose gradient is the off-policy term of Eq. 17 (times c)"""
    return analytic_scale * policy.qf(states, policy.mean_actions(states)).mean()


@dataclass(frozen=True)
class Surrogate:
    """
    L(theta) = (1 - nu) (mean[ratio * l] + c * mean[eta * Q_w(s, mu_theta(s))]) + nu * c * mean_replay[Q_w(s, mu_theta(s))]
    (+ nu * mean[ratio_sigma * l] with ``interpolate_log_std=False``, ratio_sigma with mu held at its current value)

    Its gradient at theta_old is g(nu) of Eq. 17 (times c where l was standardised): the on-policy part is Eq. 9, the
    replay part the deterministic policy gradient on the replay states. With nu = 0 the replay part is not computed.
    Called with ``clip_range`` (PPO), each mean[ratio * l] is PPO's mean[min(ratio l, clip(ratio, 1 -+ eps) l)], which
    has the same gradient at theta_old (ratio 1).

    :param policy: the policy
    :param observations: the batch's states
    :param actions: the batch's actions
    :param old_log_prob: log pi_old(a|s)
    :param signal: the learning signal l = A_hat - eta A_bar (standardised or not, :func:`learning_signal`)
    :param eta: eta per sample
    :param analytic_scale: c, the scale of the analytic and off-policy terms
    :param nu: the weight of the off-policy term
    :param replay_observations: the replay states of the off-policy term (needed where nu > 0)
    :param interpolate_log_std: whether nu also weighs the log-std's gradient (see ``QProp``)
    :param clip_analytic: with ``clip_range``, drop the analytic term of each sample whose likelihood-ratio term PPO
        clips (``ppo_clip_analytic``), so that the control variate's two halves, -eta A_bar in l and its expectation
        in the analytic term, stay on and off together; at ratio 1 nothing is clipped and the gradient is unchanged
    """

    policy: SurrogatePolicy
    observations: th.Tensor
    actions: th.Tensor
    old_log_prob: th.Tensor
    signal: th.Tensor
    eta: th.Tensor
    analytic_scale: float
    nu: float = 0.0
    replay_observations: th.Tensor | None = None
    interpolate_log_std: bool = True
    clip_analytic: bool = False

    @classmethod
    def of_batch(
        cls,
        policy: SurrogatePolicy,
        batch: PolicyBatch,
        normalize: bool,
        consistent_scaling: bool,
        nu: float = 0.0,
        replay_observations: th.Tensor | None = None,
        interpolate_log_std: bool = True,
        clip_analytic: bool = False,
    ) -> "Surrogate":
        """:return: the surrogate of ``batch``, with its learning signal l = A_hat - eta A_bar (Algorithm 1, line 12)"""
        signal, scale = learning_signal(batch.advantages, batch.taylor_advantages, batch.eta, normalize, consistent_scaling)
        return cls(
            policy,
            batch.observations,
            batch.actions,
            batch.old_log_prob,
            signal,
            batch.eta,
            scale,
            nu,
            replay_observations,
            interpolate_log_std,
            clip_analytic,
        )

    def on_policy_part(self, indices: th.Tensor | slice) -> "Surrogate":
        """
        :return: the on-policy part (nu = 0) of the surrogate on the samples ``indices``, with the same l and c (and
            its other settings, ``clip_analytic`` included)
        """
        return replace(
            self,
            observations=self.observations[indices],
            actions=self.actions[indices],
            old_log_prob=self.old_log_prob[indices],
            signal=self.signal[indices],
            eta=self.eta[indices],
            nu=0.0,
            replay_observations=None,
        )

    def off_policy_part(self, states: th.Tensor) -> th.Tensor:
        """:return: the off-policy objective on ``states``, with this surrogate's c"""
        return off_policy_objective(self.policy, states, self.analytic_scale)

    def __call__(self, clip_range: float | None = None) -> tuple[th.Tensor, Distribution]:
        """:return: L(theta) at the policy's current parameters, and the policy's distribution on the batch's states"""
        distribution = self.policy.get_distribution(self.observations)
        ratio = th.exp(distribution.log_prob(self.actions) - self.old_log_prob)
        objective = likelihood_ratio_term(ratio, self.signal, clip_range)
        if bool((self.eta != 0).any()):
            mean_actions = distribution.distribution.mean  # type: ignore[attr-defined]
            eta = self.eta
            if self.clip_analytic and clip_range is not None:
                eta = eta * ppo_active(ratio.detach(), self.signal, clip_range)
            objective = objective + self.analytic_scale * (eta * self.policy.qf(self.observations, mean_actions)).mean()
        if self.nu > 0:
            assert self.replay_observations is not None
            objective = (1 - self.nu) * objective + self.nu * self.off_policy_part(self.replay_observations)
            if not self.interpolate_log_std:
                # The off-policy term says nothing about sigma: give the log-std its on-policy gradient at full weight,
                # by adding nu times the likelihood-ratio term with mu held fixed (same gradient for log_std, none for mu).
                normal = distribution.distribution  # type: ignore[attr-defined]
                log_prob = th.distributions.Normal(normal.mean.detach(), normal.stddev).log_prob(self.actions).sum(dim=-1)
                ratio_sigma = th.exp(log_prob - self.old_log_prob)
                objective = objective + self.nu * likelihood_ratio_term(ratio_sigma, self.signal, clip_range)
        return objective, distribution
