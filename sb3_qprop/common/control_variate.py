"""
The Q-Prop control variate as small pure functions (Gu et al., ICLR 2017, Sections 3.1-3.2).

Notation: A_hat is the GAE advantage of the on-policy batch, A_bar the first-order Taylor advantage of the
critic Q_w around the policy mean, eta the per-sample weight of the control variate and l the learning signal
of the likelihood-ratio term.
"""

from typing import NamedTuple

import torch as th

ETA_MODES = ("standard", "conservative", "aggressive", "optimal", "none")
#: eta_mode="optimal": contiguous time segments of the batch, each fold's eta* estimated on the others
OPTIMAL_ETA_FOLDS = 8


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
    Q-Prop are not exactly unbiased; only ``standard`` (and ``none``) are. ``optimal`` needs the folds of
    the batch: see :func:`cross_fitted_eta`.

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
    if eta_mode == "optimal":
        raise ValueError("eta_mode 'optimal' is cross-fitted over the folds of a batch: use cross_fitted_eta")
    raise ValueError(f"Unknown eta_mode {eta_mode!r}, expected one of {ETA_MODES}")


class CrossFittedEta(NamedTuple):
    """The cross-fitted coefficients: one per fold, and each sample's (its fold's)."""

    per_sample: th.Tensor
    per_fold: th.Tensor


def fold_index(n_samples: int, n_folds: int, device: th.device | str | None = None) -> th.Tensor:
    """
    :return: the fold of each of ``n_samples`` consecutive samples, in ``n_folds`` contiguous folds of sizes as
        ``tensor_split`` makes them (the first ``n_samples % n_folds`` folds one sample longer)
    """
    counts = th.full((n_folds,), n_samples // n_folds, dtype=th.long, device=device)
    counts[: n_samples % n_folds] += 1
    return th.repeat_interleave(th.arange(n_folds, device=device), counts)


def cross_fitted_eta(
    advantages: th.Tensor,
    taylor_advantages: th.Tensor,
    n_folds: int,
    weights: th.Tensor | None = None,
) -> CrossFittedEta:
    """
    The variance-optimal control-variate coefficient, cross-fitted (``eta_mode="optimal"``).

    With the likelihood-ratio term per sample s_t (A_hat_t - eta A_bar_t), s_t the score grad log pi(a_t|s_t),
    and the analytic term restoring the mean, the trace of the estimator's covariance is smallest (the analytic
    term's own variance, which comes from the states only, left aside) at

        eta* = E[|s|^2 A_hat A_bar] / E[|s|^2 A_bar^2]      (``weights`` = |s_t|^2: the gradient level)
        eta* ~ E[A_hat A_bar] / E[A_bar^2]                  (``weights`` = None: the advantage level)

    (E[A_bar | s] = 0, so E[A_hat A_bar] / E[A_bar^2] is Cov / Var.) Each fold's eta* is estimated on the other
    folds only and clipped to [0, 1]: given the policy, the critic and the value function, it is independent of
    its fold's samples, so E[s (A_hat - eta*_k A_bar)] + eta*_k E[analytic term] = E[s A_hat] on every fold and the
    estimator is unbiased for any critic, as eta = 1 is. A critic whose A_bar does not track A_hat gets eta* near 0
    (the plain policy gradient), an exact one eta* near 1. A fold whose other folds have sum(w A_bar^2) = 0 gets 0.

    :param advantages: A_hat, in the batch's time order (so that contiguous folds are time segments)
    :param taylor_advantages: A_bar, same order
    :param n_folds: number of contiguous folds (at least 2)
    :param weights: per-sample weights w_t >= 0 (|s_t|^2 for the gradient level), or None for 1
    :return: eta per sample (its fold's eta*) and per fold
    """
    if n_folds < 2:
        raise ValueError(f"cross-fitting needs at least 2 folds, got {n_folds}")
    if len(advantages) < n_folds:
        raise ValueError(f"cross-fitting needs at least one sample per fold: {len(advantages)} samples, {n_folds} folds")
    folds = fold_index(len(advantages), n_folds, advantages.device)
    weighted_taylor = taylor_advantages if weights is None else weights * taylor_advantages
    zeros = advantages.new_zeros(n_folds)
    numerators = zeros.index_add(0, folds, weighted_taylor * advantages)
    denominators = zeros.index_add(0, folds, weighted_taylor * taylor_advantages)
    # each fold from the others: the sums over all folds minus its own
    numerator, denominator = numerators.sum() - numerators, denominators.sum() - denominators
    per_fold = th.where(denominator > 0, numerator / denominator.clamp_min(th.finfo(denominator.dtype).tiny), zeros)
    per_fold = per_fold.clamp(0.0, 1.0)
    return CrossFittedEta(per_fold[folds], per_fold)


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


def likelihood_ratio_term(ratio: th.Tensor, signal: th.Tensor, clip_range: float | None = None) -> th.Tensor:
    """
    The likelihood-ratio term of the surrogate, mean[ratio_t l_t], or with ``clip_range`` eps PPO's clipped form
    mean[min(ratio_t l_t, clip(ratio_t, 1 - eps, 1 + eps) l_t)] (Schulman et al., 2017, Eq. 7) with the learning
    signal l in place of the advantage. Both have the gradient mean[grad ratio_t l_t] at theta_old (ratio 1).

    :param ratio: pi_theta(a_t|s_t) / pi_old(a_t|s_t)
    :param signal: l_t
    :param clip_range: PPO's eps, or None for the plain term
    """
    if clip_range is None:
        return (ratio * signal).mean()
    return th.min(ratio * signal, th.clamp(ratio, 1 - clip_range, 1 + clip_range) * signal).mean()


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
