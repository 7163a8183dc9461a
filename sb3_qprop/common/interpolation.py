"""
The interpolated estimator of Q-Prop's Appendix C (Eq. 17) and of IPG (Gu et al., NIPS 2017), and a rule that
chooses its weight nu from the iteration's own data, as small pure functions.

    g(nu) = (1 - nu) g_on + nu g_off
    g_on  = E_pi[grad log pi (A_hat - eta A_bar)] + E_batch[eta grad_a Q_w grad mu]     (Q-Prop, Eq. 9)
    g_off = E_replay[grad_a Q_w(s, a)|a=mu(s) grad mu(s)]                              (DPG on replay states)

g_on is unbiased (for eta = 1) with covariance S; g_off has little variance but a bias (the critic's error, and
the distance between the replay states and the policy's own state distribution). DESIGN's first rule, the nu that
minimises E|g(nu) - g*|^2, fails in practice: |g_off| is often far smaller than |g_on| (at nu = 0.5 the off-policy
term is a tenth of the step), so that rule shrinks the gradient towards ~0 and calls it accurate, while the
trust-region step, which rescales its direction to the KL bound, then follows g_off alone. What the step uses is
the direction. So nu here maximises the cosine between g(nu) and the true gradient g*, for the sum of H
iterations' steps, in which the noise of g_on averages out while the bias of g_off adds up:

    cos_H(nu) = E<G, g*> / (|g*| sqrt(E|G|^2)),  G = (1/H) sum of H steps of g(nu)
              = [(1 - nu) A + nu B] / sqrt((1 - nu)^2 (A + tr S / H) + 2 nu (1 - nu) B + nu^2 (C + tr S_off / H))

with A = |g*|^2, B = <E g_off, g*>, C = |E g_off|^2, all estimated without bias from one iteration's independent
g_on and g_off (:func:`gradient_moments`): A = |g_on|^2 - tr S, B = <g_on, g_off>, C = |g_off|^2 - tr S_off; tr S
comes from K time segments of the batch (:func:`mean_and_trace`), tr S_off from K groups of replay states. The
moments are averaged across iterations before nu is chosen (:class:`RunningMean`). The rule is scale-free: scaling
g_off changes the best nu, not the best direction. It gives nu = 0 for a critic whose gradient is uncorrelated
with g* (B = 0) and nu -> 1 for an exact critic when g_on is noise (A << tr S / H).

The critic's evidence. Where g_on is mostly noise, the estimate A is about 0 and the rule's only evidence for the
critic is B, itself an inner product with that noise: a B that is positive by chance made the plain rule trust
the critic (nu -> 1, measured on HalfCheetah, where the estimated tr S / |g*|^2 was 20 to 100). So a positive B is
shrunk by its noise, B max(0, 1 - z^2 se(B)^2 / B^2) (a positive-part James-Stein factor): it counts as 0 below z
standard errors and nearly in full far above them. se(B)^2 is estimated from the same segments
(:attr:`GradientMoments.cross_var`) and averaged across iterations as the variance of a weighted mean. (A plain
lower bound B - z se(B) was tried first: with C kept, it made even a critic 4 to 10 standard errors strong look
misaligned, and nu fell from 1 to 0.03 on the test bandit.) Cauchy-Schwarz (B^2 <= A C) then floors A at B^2 / C,
so a significant B is not paired with an A that says g* = 0.
"""

from typing import NamedTuple

import numpy as np
import torch as th


class MeanAndTrace(NamedTuple):
    """The mean of K per-segment estimates and the trace of its covariance."""

    mean: th.Tensor
    trace: float


def mean_and_trace(segment_estimates: th.Tensor) -> MeanAndTrace:
    """
    :param segment_estimates: K >= 2 independent estimates of the same vector, shape (K, P)
    :return: their mean and the trace of the covariance of that mean, sum_k |g_k - g|^2 / (K (K - 1))
    """
    n_segments = segment_estimates.shape[0]
    if n_segments < 2:
        raise ValueError(f"mean_and_trace needs at least 2 segments, got {n_segments}")
    mean = segment_estimates.mean(dim=0)
    trace = (segment_estimates - mean).square().sum().item() / (n_segments * (n_segments - 1))
    return MeanAndTrace(mean, trace)


class GradientMoments(NamedTuple):
    """Unbiased estimates of the moments that the choice of nu needs (see the module docstring)."""

    true_sq: float  # A = |g*|^2
    cross: float  # B = <E g_off, g*>
    off_sq: float  # C = |E g_off|^2
    trace_on: float  # tr S, the variance of g_on
    trace_off: float  # tr S_off, the variance of g_off
    cross_var: float = 0.0  # the variance of the estimate of B


def gradient_moments(on_segments: th.Tensor, off_segments: th.Tensor) -> tuple[th.Tensor, th.Tensor, GradientMoments]:
    """
    :param on_segments: g_on on each of K time segments of the batch, shape (K, P)
    :param off_segments: g_off on each of K groups of replay states, shape (K', P)
    :return: g_on, g_off (the means) and their :class:`GradientMoments`
    """
    g_on, trace_on = mean_and_trace(on_segments)
    g_off, trace_off = mean_and_trace(off_segments)
    # B = <g_on, g_off> is linear in each factor: its variance is that of <g_on, g_off> over the on-policy segments
    # with g_off fixed, plus that over the replay groups with g_on fixed (the product of the two noises is of
    # second order and left out)
    cross_var = mean_and_trace((on_segments @ g_off)[:, None]).trace + mean_and_trace((off_segments @ g_on)[:, None]).trace
    moments = GradientMoments(
        true_sq=g_on.square().sum().item() - trace_on,
        cross=(g_on @ g_off).item(),
        off_sq=g_off.square().sum().item() - trace_off,
        trace_on=trace_on,
        trace_off=trace_off,
        cross_var=cross_var,
    )
    return g_on, g_off, moments


def direction_cosine(nu: th.Tensor, moments: GradientMoments, horizon: float) -> th.Tensor:
    """cos_H(nu) of the module docstring, up to the factor 1 / |g*| (the same for every nu)"""
    true_sq, cross, off_sq = max(moments.true_sq, 0.0), moments.cross, max(moments.off_sq, 0.0)
    numerator = (1 - nu) * true_sq + nu * cross
    second_moment = (
        (1 - nu) ** 2 * (true_sq + moments.trace_on / horizon)
        + 2 * nu * (1 - nu) * cross
        + nu**2 * (off_sq + moments.trace_off / horizon)
    )
    return numerator / second_moment.clamp_min(1e-30).sqrt()


def confident_moments(moments: GradientMoments, confidence: float) -> GradientMoments:
    """
    :param moments: the (averaged) moments
    :param confidence: z: a positive B counts only beyond z standard errors
    :return: the moments with a positive B shrunk to B max(0, 1 - z^2 se(B)^2 / B^2) and A floored at B^2 / C
        (Cauchy-Schwarz)
    """
    cross_var = max(moments.cross_var, 0.0)
    cross = moments.cross
    if cross > 0:
        cross *= max(0.0, 1.0 - confidence**2 * cross_var / cross**2)
    true_sq = moments.true_sq
    if cross > 0 and moments.off_sq > 0:
        true_sq = max(true_sq, cross**2 / moments.off_sq)
    return moments._replace(true_sq=true_sq, cross=cross)


def interpolation_weight(moments: GradientMoments, horizon: float, confidence: float = 0.0, resolution: int = 1001) -> float:
    """
    :param moments: the (averaged) moments of the two estimates
    :param horizon: H, the number of iterations over which noise averages out and bias adds up
    :param confidence: z of :func:`confident_moments`: a positive B counts only beyond z standard errors; 0 takes
        the moments as they are
    :param resolution: points of the grid over [0, 1] on which cos_H(nu) is maximised
    :return: the nu in [0, 1] that maximises the expected cosine between H steps of g(nu) and the true gradient
    """
    if confidence > 0:
        moments = confident_moments(moments, confidence)
    grid = th.linspace(0.0, 1.0, resolution, dtype=th.float64)
    return float(grid[direction_cosine(grid, moments, horizon).argmax()])


class RunningMean:
    """
    Exponential moving average of :class:`GradientMoments` across iterations, with Adam's bias correction: the first
    value is taken as it is, later ones enter with weight ``1 - decay``. ``cross_var``, the variance of the estimate
    of B, is averaged as the variance of that weighted mean of independent estimates, sum w_i^2 v_i / (sum w_i)^2.
    """

    def __init__(self, decay: float):
        if not 0 <= decay < 1:
            raise ValueError(f"decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.average = np.zeros(len(GradientMoments._fields))
        self.weight = 0.0
        self.square_weighted_var = 0.0

    def update(self, moments: GradientMoments) -> GradientMoments:
        """:return: the average including ``moments``"""
        self.average = self.decay * self.average + (1 - self.decay) * np.asarray(moments, dtype=np.float64)
        self.weight = self.decay * self.weight + (1 - self.decay)
        self.square_weighted_var = self.decay**2 * self.square_weighted_var + (1 - self.decay) ** 2 * moments.cross_var
        average = GradientMoments(*(float(value) for value in self.average / self.weight))
        return average._replace(cross_var=self.square_weighted_var / self.weight**2)
