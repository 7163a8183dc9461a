"""
The weight nu of the off-policy term (Appendix C, Eq. 17; IPG), as an object with one interface: :class:`ZeroNu` (Q-Prop
proper: no replay state is drawn), :class:`FixedNu` and :class:`AutoNu` (the nu that maximises the expected cosine with
the true gradient, :mod:`sb3_qprop.common.interpolation`, with its running moments and its metric chosen once).

Each iteration the algorithm computes the flat gradients of the on-policy surrogate on ``n_segments`` time segments
of the batch and of the off-policy objective on as many groups of replay states, and calls the rule with them.
"""

import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger

from sb3_qprop.common.interpolation import RunningMean, gradient_moments, interpolation_weight
from sb3_qprop.common.utils import user_stacklevel

#: the metrics of nu="auto"
NU_METRICS = ("euclidean", "fisher")
#: nu="auto": time segments of the batch (and groups of replay states) for tr S, the decay of the averages, and the
#: standard errors below which the critic's evidence B counts as 0 (:func:`~sb3_qprop.common.interpolation.confident_moments`)
AUTO_NU_SEGMENTS = 8
AUTO_NU_DECAY = 0.9
AUTO_NU_CONFIDENCE = 2.0
#: nu_metric="fisher": states of each set (batch, replay) on which the metric's Fisher is estimated, evenly spaced
AUTO_NU_FISHER_STATES = 1024


class NuRule(ABC):
    """
    How nu is chosen each iteration.

    :param moments: the running moments of an earlier ``"auto"`` (kept by every rule, so that a return to ``"auto"``
        continues them), or None
    """

    #: whether the off-policy term is used at all (False: no replay state is drawn, nu = 0)
    draws_replay_states: bool = True
    #: the time segments of the batch (and groups of replay states) the rule needs the gradients of
    n_segments: int = 1

    def __init__(self, moments: RunningMean | None = None):
        self.moments = moments

    @abstractmethod
    def __call__(
        self, on_policy: th.Tensor, off_policy: th.Tensor, dual: Callable[[th.Tensor], th.Tensor], logger: Logger
    ) -> float:
        """
        :param on_policy: the flat gradients of the on-policy surrogate on each time segment, shape (n_segments, P)
        :param off_policy: those of the off-policy objective on each group of replay states, shape (n_segments, P)
        :param dual: maps a stack of gradients (R, P) to F^-1 of each (the Fisher of the trust-region step), for a
            rule that measures in the Fisher metric; the others do not call it
        :param logger: where the rule's diagnostics are recorded
        :return: nu for this iteration
        """


def _log_off_policy_share(logger: Logger, nu: float, g_on: th.Tensor, g_off: th.Tensor) -> None:
    """Record the off-policy term's share of the gradient, |nu g_off| / (|(1 - nu) g_on| + |nu g_off|)."""
    on_norm, off_norm = (1 - nu) * g_on.norm().item(), nu * g_off.norm().item()
    logger.record("train/off_policy_share", off_norm / (on_norm + off_norm) if on_norm + off_norm > 0 else 0.0)


class ZeroNu(NuRule):
    """nu = 0: Q-Prop's estimator, nothing is drawn from the replay buffer (the algorithm does not call the rule)."""

    draws_replay_states = False

    def __call__(
        self, on_policy: th.Tensor, off_policy: th.Tensor, dual: Callable[[th.Tensor], th.Tensor], logger: Logger
    ) -> float:
        return 0.0


class FixedNu(NuRule):
    """
    A fixed nu in (0, 1].

    :param nu: the weight
    :param moments: see :class:`NuRule`
    """

    def __init__(self, nu: float, moments: RunningMean | None = None):
        super().__init__(moments)
        self.nu = float(nu)

    def __call__(
        self, on_policy: th.Tensor, off_policy: th.Tensor, dual: Callable[[th.Tensor], th.Tensor], logger: Logger
    ) -> float:
        _log_off_policy_share(logger, self.nu, on_policy[0], off_policy[0])
        return self.nu


class AutoNu(NuRule):
    """
    nu="auto": the nu that maximises the expected cosine between ``horizon`` steps of g(nu) and the true gradient
    (:func:`~sb3_qprop.common.interpolation.interpolation_weight`), from ``AUTO_NU_SEGMENTS`` time segments of the
    batch and as many groups of the replay states, the moments averaged across iterations (:class:`RunningMean`).

    :param horizon: H, the iterations over which the bias of the off-policy term is assumed to add up
    :param metric: ``"euclidean"`` (parameter space) or ``"fisher"`` (the inverse Fisher's inner product)
    :param moments: the running moments to continue from (an earlier "auto"'s), or None to start afresh
    """

    n_segments = AUTO_NU_SEGMENTS
    moments: RunningMean

    def __init__(self, horizon: float, metric: str, moments: RunningMean | None = None):
        if metric not in NU_METRICS:
            raise ValueError(f"Unknown nu metric {metric!r}, expected one of {NU_METRICS}")
        super().__init__(RunningMean(AUTO_NU_DECAY) if moments is None else moments)
        self.horizon = horizon
        self.metric = metric

    def __call__(
        self, on_policy: th.Tensor, off_policy: th.Tensor, dual: Callable[[th.Tensor], th.Tensor], logger: Logger
    ) -> float:
        on_dual = off_dual = None
        if self.metric == "fisher":
            duals = dual(th.cat([on_policy, off_policy]))
            on_dual, off_dual = duals.split([len(on_policy), len(off_policy)])
        g_on, g_off, moments = gradient_moments(on_policy, off_policy, on_dual, off_dual)
        if not np.all(np.isfinite(moments)):
            # a non-finite gradient (e.g. a diverged policy) would stay in the running average for good
            warnings.warn(
                f"nu='auto': non-finite gradient moments {moments}, nu = 0 for this iteration (the average of the "
                "moments is left as it was)",
                RuntimeWarning,
                stacklevel=user_stacklevel(),
            )
            logger.record("train/off_policy_share", 0.0)
            return 0.0
        moments = self.moments.update(moments)
        positive = moments.true_sq > 0 and moments.off_sq > 0
        cosine = moments.cross / np.sqrt(moments.true_sq * moments.off_sq) if positive else 0.0
        logger.record("train/nu_critic_cosine", cosine)  # estimated cos(E g_off, g*)
        logger.record("train/nu_noise_ratio", moments.trace_on / max(abs(moments.true_sq), 1e-30))
        # B in standard errors: the critic earns nu > 0 only above AUTO_NU_CONFIDENCE
        logger.record("train/nu_critic_evidence", moments.cross / max(np.sqrt(moments.cross_var), 1e-30))
        # A, the batch gradient's signal, in standard errors (a diagnostic; the rule takes A as it is)
        logger.record("train/nu_signal_evidence", moments.true_sq / max(np.sqrt(moments.true_sq_var), 1e-30))
        nu = interpolation_weight(moments, self.horizon, confidence=AUTO_NU_CONFIDENCE)
        _log_off_policy_share(logger, nu, g_on, g_off)
        return nu


def make_nu_rule(nu: float | str, horizon: float, metric: str, previous: NuRule | None = None) -> NuRule:
    """
    :param nu: a weight in [0, 1], or ``"auto"``
    :param horizon: ``nu_horizon``, for ``"auto"``
    :param metric: the metric of ``"auto"`` (already resolved: ``"euclidean"`` or ``"fisher"``)
    :param previous: the rule this one replaces (last iteration's, or a loaded model's): its running moments carry over
    :return: the rule
    """
    moments = previous.moments if previous is not None else None
    if nu == "auto":
        return AutoNu(horizon, metric, moments)
    return ZeroNu(moments) if nu == 0 else FixedNu(float(nu), moments)
