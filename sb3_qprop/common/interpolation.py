"""
The interpolated estimator of Q-Prop's Appendix C (Eq. 17) and of IPG (Gu et al., NIPS 2017), and a rule that
chooses its weight nu from the iteration's own data, as small pure functions.

    g(nu) = (1 - nu) g_on + nu g_off
    g_on  = E_pi[grad log pi (A_hat - eta A_bar)] + E_batch[eta grad_a Q_w grad mu]     (Q-Prop, Eq. 9)
    g_off = E_replay[grad_a Q_w(s, a)|a=mu(s) grad mu(s)]                              (DPG on replay states)

g_on is unbiased (for eta = 1) with covariance S; g_off has little variance but a bias (the critic's error, and
the distance between the replay states and the policy's own state distribution). The obvious rule, the nu that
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
the critic wholesale (nu -> 1, docs/benchmarks/auto_nu.md). So a positive B is
shrunk by its noise, B max(0, 1 - z^2 se(B)^2 / B^2) (a positive-part James-Stein factor): it counts as 0 below z
standard errors and nearly in full far above them. se(B)^2 is estimated from the same segments
(:attr:`GradientMoments.cross_var`) and averaged across iterations as the variance of a weighted mean. (A plain
lower bound B - z se(B), with C kept, makes even a critic many standard errors strong look misaligned.)
Cauchy-Schwarz (B^2 <= A C) then floors A at B^2 / C,
so a significant B is not paired with an A that says g* = 0.

The metric. A trust-region step does not follow g(nu) but the natural gradient F^-1 g(nu), scaled to the KL bound,
and it improves the surrogate by <g*, F^-1 g(nu)> / |g(nu)|_F^-1 per unit of sqrt(2 KL). So for such a step the cosine
that matters is the one in the inner product <a, b> = a^T F^-1 b, and all of A, B, C, tr S and tr S_off can be
taken in it (:func:`gradient_moments` with ``on_dual`` and ``off_dual``, the segments mapped by F^-1 with
:func:`batched_conjugate_gradient`). The two cosines can differ several-fold, and what each gives is measured in
docs/benchmarks/auto_nu.md. A, the batch gradient's signal, is also
given a standard error (:attr:`GradientMoments.true_sq_var`, a jackknife over the segments), as a diagnostic.
F^-1 is applied by CG truncated at the step's own ``cg_max_steps``, as the step applies it: so the inner product
is that of the directions the step actually takes, not an exact a^T F^-1 b (a truncated solve depends on b
nonlinearly, and with a small damping a converged one would blow up the directions outside the span of the Fisher's
estimate, which the truncation leaves near their start).
"""

from collections.abc import Callable
from typing import Any, NamedTuple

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
    return _mean_and_metric_trace(segment_estimates, segment_estimates)


class GradientMoments(NamedTuple):
    """Unbiased estimates of the moments that the choice of nu needs (see the module docstring)."""

    true_sq: float  # A = |g*|^2
    cross: float  # B = <E g_off, g*>
    off_sq: float  # C = |E g_off|^2
    trace_on: float  # tr S, the variance of g_on
    trace_off: float  # tr S_off, the variance of g_off
    cross_var: float = 0.0  # the variance of the estimate of B
    true_sq_var: float = 0.0  # the variance of the estimate of A


def gradient_moments(
    on_segments: th.Tensor,
    off_segments: th.Tensor,
    on_dual: th.Tensor | None = None,
    off_dual: th.Tensor | None = None,
) -> tuple[th.Tensor, th.Tensor, GradientMoments]:
    """
    :param on_segments: g_on on each of K time segments of the batch, shape (K, P)
    :param off_segments: g_off on each of K groups of replay states, shape (K', P)
    :param on_dual: M g_on for each segment, for the moments in the inner product <a, b>_M = a^T M b of a symmetric
        positive definite M (for a trust-region step, the inverse Fisher: see :func:`batched_conjugate_gradient`);
        None, with ``off_dual``: the Euclidean moments (M = I)
    :param off_dual: M g_off for each replay group
    :return: g_on, g_off (the means) and their :class:`GradientMoments`
    """
    if (on_dual is None) != (off_dual is None):
        raise ValueError("gradient_moments needs both on_dual and off_dual, or neither")
    on_dual = on_segments if on_dual is None else on_dual
    off_dual = off_segments if off_dual is None else off_dual
    g_on, trace_on = _mean_and_metric_trace(on_segments, on_dual)
    g_off, trace_off = _mean_and_metric_trace(off_segments, off_dual)
    dual_on, dual_off = on_dual.mean(dim=0), off_dual.mean(dim=0)
    # B = <g_on, g_off> is linear in each factor: its variance is that of <g_on, g_off> over the on-policy segments
    # with g_off fixed, plus that over the replay groups with g_on fixed (the product of the two noises is of
    # second order and left out)
    cross_var = (
        mean_and_trace((on_segments @ dual_off)[:, None]).trace + mean_and_trace((off_segments @ dual_on)[:, None]).trace
    )
    moments = GradientMoments(
        true_sq=(g_on @ dual_on).item() - trace_on,
        cross=(g_on @ dual_off).item(),
        off_sq=(g_off @ dual_off).item() - trace_off,
        trace_on=trace_on,
        trace_off=trace_off,
        cross_var=cross_var,
        true_sq_var=_pair_mean_jackknife_var(on_segments, on_dual),
    )
    return g_on, g_off, moments


def _mean_and_metric_trace(segments: th.Tensor, dual: th.Tensor) -> MeanAndTrace:
    """:func:`mean_and_trace` with the trace in the inner product <a, b>_M, from the segments and their M-images"""
    n_segments = segments.shape[0]
    if n_segments < 2:
        raise ValueError(f"mean_and_trace needs at least 2 segments, got {n_segments}")
    mean = segments.mean(dim=0)
    trace = ((segments - mean) * (dual - dual.mean(dim=0))).sum().item() / (n_segments * (n_segments - 1))
    return MeanAndTrace(mean, trace)


def _pair_mean_jackknife_var(segments: th.Tensor, dual: th.Tensor) -> float:
    """
    The jackknife variance of A = |g|^2 - tr S, which is the mean of <g_j, g_k> over the K (K - 1) ordered pairs of
    distinct segments (a U-statistic). Where the batch is mostly noise (tr S >> A), the error of tr S, a sample
    variance of K segments, dominates that of A; a delta method in g alone would miss it.

    :param segments: K >= 3 segment estimates, shape (K, P)
    :param dual: their images M g_k under the metric of the inner product (the segments themselves for Euclidean)
    :return: the jackknife estimate of the variance of A (0 for K < 3)
    """
    n_segments = segments.shape[0]
    if n_segments < 3:
        return 0.0
    gram = segments @ dual.T
    gram = (gram + gram.T) / 2  # symmetric only up to the accuracy of the duals (a truncated CG solve)
    pair_sum = gram.sum() - gram.diagonal().sum()
    # leaving segment k out removes its row and column: 2 sum_{j != k} <g_j, g_k>
    leave_one_out = (pair_sum - 2 * (gram.sum(dim=1) - gram.diagonal())) / ((n_segments - 1) * (n_segments - 2))
    return ((n_segments - 1) / n_segments * (leave_one_out - leave_one_out.mean()).square().sum()).item()


def batched_conjugate_gradient(
    matrix_product: Callable[[th.Tensor], th.Tensor], rhs: th.Tensor, max_iter: int, residual_tol: float = 1e-10
) -> th.Tensor:
    """
    Conjugate gradient on several right-hand sides at once, each with its own step sizes (the rows of ``rhs``).

    :param matrix_product: V -> V M^T for a symmetric positive definite M and a stack of vectors V, shape (R, P)
    :param rhs: the right-hand sides b_r, shape (R, P)
    :param max_iter: CG iterations (as the trust-region step's ``cg_max_steps``)
    :param residual_tol: a row whose squared residual falls below this stops changing
    :return: the approximate solutions x_r of M x_r = b_r, shape (R, P)
    """
    solution = th.zeros_like(rhs)
    residual = rhs.clone()
    direction = rhs.clone()
    residual_sq = residual.square().sum(dim=1)
    for _ in range(max_iter):
        active = residual_sq > residual_tol
        if not bool(active.any()):
            break
        product = matrix_product(direction)
        curvature = (direction * product).sum(dim=1)
        alpha = th.where(active, residual_sq / curvature.clamp_min(1e-30), residual_sq.new_zeros(()))
        solution = solution + alpha[:, None] * direction
        residual = residual - alpha[:, None] * product
        new_residual_sq = residual.square().sum(dim=1)
        beta = th.where(active, new_residual_sq / residual_sq.clamp_min(1e-30), residual_sq.new_zeros(()))
        direction = residual + beta[:, None] * direction
        residual_sq = new_residual_sq
    return solution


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
    value is taken as it is, later ones enter with weight ``1 - decay``. The variances of the estimates of B and A
    (``cross_var``, ``true_sq_var``) are averaged as the variances of those weighted means of independent estimates,
    sum w_i^2 v_i / (sum w_i)^2.
    """

    #: the fields that hold variances of estimates
    VARIANCES = ("cross_var", "true_sq_var")

    def __init__(self, decay: float):
        if not 0 <= decay < 1:
            raise ValueError(f"decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.reset()

    def reset(self) -> None:
        """Forget every value averaged so far."""
        self.average = np.zeros(len(GradientMoments._fields))
        self.weight = 0.0
        self.square_weighted_var = np.zeros(len(self.VARIANCES))

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickle; an average saved by a version with other moments (a different length) starts afresh."""
        self.__dict__.update(state)
        if len(self.average) != len(GradientMoments._fields) or np.shape(self.square_weighted_var) != (len(self.VARIANCES),):
            self.reset()

    def update(self, moments: GradientMoments) -> GradientMoments:
        """:return: the average including ``moments``"""
        self.average = self.decay * self.average + (1 - self.decay) * np.asarray(moments, dtype=np.float64)
        self.weight = self.decay * self.weight + (1 - self.decay)
        variances = np.array([getattr(moments, name) for name in self.VARIANCES])
        self.square_weighted_var = self.decay**2 * self.square_weighted_var + (1 - self.decay) ** 2 * variances
        average = GradientMoments(*(float(value) for value in self.average / self.weight))
        variance = self.square_weighted_var / self.weight**2
        return average._replace(**{name: float(value) for name, value in zip(self.VARIANCES, variance, strict=True)})
