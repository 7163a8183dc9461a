"""
The Q-Prop control variate as small pure functions (Gu et al., ICLR 2017, Sections 3.1-3.2).

Notation: A_hat is the GAE advantage of the on-policy batch, A_bar the first-order Taylor advantage of the
critic Q_w around the policy mean, eta the per-sample weight of the control variate and l the learning signal
of the likelihood-ratio term.
"""

from typing import NamedTuple

import torch as th

ETA_MODES = ("standard", "conservative", "aggressive", "none")


def taylor_advantage(action_gradient: th.Tensor, actions: th.Tensor, mean_actions: th.Tensor) -> th.Tensor:
    """
    First-order Taylor advantage of the critic (Eq. 8):
    A_bar(s, a) = grad_a Q_w(s, a)|_{a=mu(s)} . (a - mu(s))

    :param action_gradient: grad_a Q_w(s, a) at a = mu(s), shape (batch, action_dim)
    :param actions: sampled (unclipped) actions, shape (batch, action_dim)
    :param mean_actions: policy means mu(s), shape (batch, action_dim)
    :return: A_bar, shape (batch,)
    """
    return (action_gradient * (actions - mean_actions)).sum(dim=-1)


def control_variate_weights(advantages: th.Tensor, taylor_advantages: th.Tensor, eta_mode: str) -> th.Tensor:
    """
    Per-sample weight eta of the control variate (Section 3.2), from the single-sample
    covariance estimate cov_t = A_hat_t * A_bar_t:

    - ``standard``: eta = 1 (Eq. 8, unbiased for any critic)
    - ``conservative``: eta = 1[cov > 0]
    - ``aggressive``: eta = sign(cov)
    - ``none``: eta = 0 (no control variate: the plain GAE policy gradient)

    The adaptive rules depend on the sampled action through cov_t, so conservative and aggressive
    Q-Prop are not exactly unbiased; only ``standard`` (and ``none``) are.

    :return: eta, same shape as ``advantages``
    """
    if eta_mode == "standard":
        return th.ones_like(advantages)
    if eta_mode == "none":
        return th.zeros_like(advantages)
    covariance = advantages * taylor_advantages
    if eta_mode == "conservative":
        return (covariance > 0).to(advantages.dtype)
    if eta_mode == "aggressive":
        return th.sign(covariance)
    raise ValueError(f"Unknown eta_mode {eta_mode!r}, expected one of {ETA_MODES}")


class LearningSignal(NamedTuple):
    """l_t of the likelihood-ratio term and the scale c of the analytic term in the surrogate."""

    signal: th.Tensor
    analytic_scale: float


def learning_signal(
    advantages: th.Tensor,
    taylor_advantages: th.Tensor,
    eta: th.Tensor,
    normalize: bool,
    consistent_scaling: bool = True,
    eps: float = 1e-8,
) -> LearningSignal:
    """
    Learning signal l_t = A_hat_t - eta_t * A_bar_t (Algorithm 1, line 12) and the scale c of the analytic term.

    With ``normalize``, l is centred and divided by its standard deviation. The estimator stays a
    positive multiple of Eq. 9 only if the analytic term is divided by the same std, c = 1 / std(l)
    (``consistent_scaling=True``). The original code used c = 1, which over-weights the analytic
    (DDPG-like) term; Tucker et al. (2018) traced most of Q-Prop's reported gain to it.

    :return: (l, c)
    """
    signal = advantages - eta * taylor_advantages
    if not normalize:
        return LearningSignal(signal, 1.0)
    std = signal.std().item() + eps
    scale = 1.0 / std if consistent_scaling else 1.0
    return LearningSignal((signal - signal.mean()) / std, scale)


class ControlVariateStats(NamedTuple):
    """Diagnostics of the control variate on one batch (logged every iteration)."""

    active_fraction: float  # fraction of samples with eta != 0
    correlation: float  # corr(A_hat, A_bar)
    variance_ratio: float  # Var(A_hat - eta A_bar) / Var(A_hat), below 1 when the control variate helps (Eq. 11)


def control_variate_stats(advantages: th.Tensor, taylor_advantages: th.Tensor, eta: th.Tensor) -> ControlVariateStats:
    """:return: the diagnostics of Eq. 11 on one batch"""
    centred_adv = advantages - advantages.mean()
    centred_taylor = taylor_advantages - taylor_advantages.mean()
    denominator = (centred_adv.norm() * centred_taylor.norm()).item()
    correlation = (centred_adv @ centred_taylor).item() / denominator if denominator > 0 else 0.0
    adv_var = advantages.var().item()
    residual_var = (advantages - eta * taylor_advantages).var().item()
    variance_ratio = residual_var / adv_var if adv_var > 0 else float("nan")
    return ControlVariateStats((eta != 0).float().mean().item(), correlation, variance_ratio)
