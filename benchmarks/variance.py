"""
Gradient-variance benchmark of the Q-Prop estimators, following the protocol of Ilyas et al. (2020, "A closer look at
deep policy gradients") and Tucker et al. (2018, "The mirage of action-dependent baselines").

1. Train QProp for ``--train-steps`` on ``--env`` (default Hopper-v5 with VecNormalize of observations and rewards, as
   the zoo config does; n_steps 1000, learning_starts 5000, QProp's defaults otherwise), or load a model with
   ``--model`` (and ``--vecnormalize``). Then freeze everything: policy, critic Q_w, value function V_phi and the
   VecNormalize statistics (``training=False``). Nothing is trained afterwards; the script checks that no parameter
   and no normalisation statistic changed.
2. Reference gradient: ``--reference-steps`` on-policy steps in batches of ``--reference-batch``, the estimates of
   ``--reference-estimator`` averaged. The default ``none`` (the plain GAE policy gradient, no control variate) is
   unbiased for the gradient of the GAE surrogate whatever the critic, so the reference favours no Q-Prop variant.
   ``standard`` Q-Prop has the same expectation (Stein's identity is exact for a Gaussian policy and the linear A_bar)
   but its variance depends on the critic. ``conservative`` and ``aggressive`` choose eta from the sampled action and
   are biased, so their cosine to the reference includes their bias. Without advantage normalisation the gradient of
   a batch is a mean over its steps, so the average of equal batches is the gradient of their union (up to the value
   bootstrap at batch ends).
3. For each batch size B in ``--batch-sizes``: ``--n-batches`` independent batches of B steps; on each, the four
   estimators none / standard / conservative / aggressive on the same data (``estimate_policy_gradient``, first with
   ``new_batch=True``, then ``new_batch=False``), each flattened to one vector.

Reported per (B, estimator): the total variance (trace of the covariance across batches: the sum over actor parameters
of the per-coordinate variance, ddof=1), its ratio to the ``none`` estimator's at the same B with a 95% paired bootstrap
CI over batches, the mean component along the reference direction (relative to ``none``: a smaller variance that comes
with shorter estimates is partly shrinkage), the cosine similarity of each batch estimate to the reference (mean and
std over batches) and its paired difference to that of ``none`` on the same batch (mean and standard error), the cosine
of the mean estimate to the reference, the mean norm of the estimates and the fraction of samples with eta != 0.

Level of eta* (``eta_mode="optimal"``): on every batch, the cross-fitted eta* of the class (8 contiguous time folds)
at the advantage level (weights 1, the class's) and at the gradient level (weights |s|^2, the per-sample squared norm
of the score over all actor parameters, by torch.func on the frozen policy). Without advantage normalisation the
estimate is linear in eta, g = g_none + sum_k (n_k / n) eta_k D_k with D_k the fold-k part of D = g_standard - g_none
(checked on every batch against ``estimate_policy_gradient``: the script stops where it fails), so each level's eta*
gives its estimate exactly, and the batch-wide eta of least total variance is eta_emp = -tr Cov(g_none, D) / tr Var(D).
Reported: eta_emp (bootstrap CI), each level's eta* over batches, the total variance at 0, 1, eta_emp and each level's
eta* (per fold, and the folds' mean as one batch-wide eta), the seconds of |s|^2 against a batch's estimates and a
training iteration (``learn``, after the measurement); the same on tests/envs.py's QuadraticBandit with the fitted
critic of tests/test_estimator.py (``--bandit-batch-sizes``, ``--bandit-batches``). The batch is read in time order
from the rollout buffer's arrays; this section uses public methods of QProp and its policy only (private: ``freeze``
sets ``model._last_obs``, the setup reads ``model.n_qf_updates``).

Advantage normalisation is switched off on the frozen model (``normalize_advantage=False``, unless
``--normalize-advantage``): with it each estimate is divided by a batch-dependent std whose size differs between the
estimators, and the variances would not be comparable (cosines are scale-free either way).

Batches come from one environment stream that continues from batch to batch (no reset in between), as during
training; only the episode that straddles a batch boundary links two batches.

From the repository root::

    python -m benchmarks.variance      # Hopper-v5: writes docs/benchmarks/variance.md, variance.json, variance.png
    python -m benchmarks.variance --batch-sizes 2048 --n-batches 50 --reference-steps 20480  # the committed run
    python -m benchmarks.variance --env Pendulum-v1 --train-steps 2000 --n-steps-train 500 --learning-starts 500 \\
        --batch-sizes 200 400 --n-batches 3 --reference-steps 800 --reference-batch 400 --bandit-batch-sizes 32 \\
        --bandit-batches 3 --timing-iterations 1 --output /tmp/variance  # smoke
    python -m benchmarks.variance --from-json docs/benchmarks/variance.json   # rewrite the .md and .png only
"""

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn
from torch.func import functional_call, grad, vmap

from benchmarks.common import make_env, module_command, rewrite_report
from benchmarks.machine import machine_info, machine_text
from sb3_qprop import QProp
from sb3_qprop.common.control_variate import (
    OPTIMAL_ETA_FOLDS,
    control_variate_weights,
    cross_fitted_eta,
    fold_index,
    taylor_advantage,
)

ESTIMATORS = ("none", "standard", "conservative", "aggressive", "optimal")
#: the batch-wide or per-fold eta of the level section: fixed (0, 1, eta_emp) or each level's cross-fitted eta*
ETA_CHOICES = (
    "none",
    "standard",
    "eta_emp",
    "advantage, per fold",
    "advantage, batch mean",
    "gradient, per fold",
    "gradient, batch mean",
)
ETA_LEVELS = ("advantage", "gradient")
#: relative tolerance of the linearity checks (float32 gradients summed in different orders)
IDENTITY_RTOL = 1e-4
BANDIT_ESTIMATORS = ("none", "standard", "optimal")


def train_or_load(args: argparse.Namespace) -> tuple[QProp, float]:
    """:return: the model (trained for ``--train-steps`` or loaded from ``--model``) and the seconds it took"""
    start = time.perf_counter()
    if args.model is not None:
        env = make_env(args.env, args.seed, vecnormalize_path=args.vecnormalize)
        model = QProp.load(args.model, env=env, device="cpu")
    else:
        env = make_env(args.env, args.seed, normalize=not args.no_normalize)
        model = QProp(
            "MlpPolicy",
            env,
            n_steps=args.n_steps_train,
            learning_starts=args.learning_starts,
            seed=args.seed,
            device="cpu",
        )
        model.learn(args.train_steps)
        if args.save_model is not None:
            args.save_model.mkdir(parents=True, exist_ok=True)
            model.save(args.save_model / "model.zip")
            if isinstance(env, VecNormalize):
                env.save(str(args.save_model / "vecnormalize.pkl"))
    return model, time.perf_counter() - start


def freeze(model: QProp, seed: int, normalize_advantage: bool) -> None:
    """
    Freeze the VecNormalize statistics, set the advantage normalisation and restart the env stream from a reset
    seeded with ``seed``, so that the measurement is reproducible whether the model was trained or loaded.
    """
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        vec_normalize.training = False
    model.normalize_advantage = normalize_advantage
    model.set_random_seed(seed)  # python, numpy, torch, action space and the env's next reset
    model._last_obs = None  # estimate_policy_gradient resets the env on its next call


def set_batch_steps(model: QProp, n_steps: int) -> None:
    """Set ``n_steps`` and rebuild the rollout buffer with it, as SB3's ``OnPolicyAlgorithm._setup_model`` builds it."""
    model.n_steps = n_steps
    model.rollout_buffer = model.rollout_buffer_class(  # type: ignore[misc]
        n_steps,
        model.observation_space,  # type: ignore[arg-type]
        model.action_space,
        device=model.device,
        gamma=model.gamma,
        gae_lambda=model.gae_lambda,
        n_envs=model.n_envs,
        **model.rollout_buffer_kwargs,
    )


def flatten(gradient: dict[str, th.Tensor]) -> np.ndarray:
    """:return: the gradient of all actor parameters as one float64 vector (in the policy's parameter order)"""
    return th.cat([value.flatten() for value in gradient.values()]).double().numpy()


class BatchData(NamedTuple):
    """The batch in the rollout buffer in time order, with A_bar from the current critic."""

    observations: th.Tensor
    actions: th.Tensor
    advantages: th.Tensor
    old_log_prob: th.Tensor
    taylor_advantages: th.Tensor


def time_ordered_batch(model: QProp) -> BatchData:
    """
    The batch in the rollout buffer, read from its arrays in env-major order (time order within each env: the order in
    which the class cross-fits eta_mode="optimal" over contiguous folds), with A_bar (Eq. 8) from the current critic at
    the policy mean, as ``estimate_policy_gradient`` computes it.
    """
    buffer = model.rollout_buffer

    def column(name: str) -> th.Tensor:
        array = getattr(buffer, name)
        if not buffer.generator_ready:  # get() flattens the arrays in place, env-major; before it, (n_steps, n_envs)
            array = buffer.swap_and_flatten(array)
        return buffer.to_torch(array)

    observations, actions = column("observations"), column("actions")
    with th.no_grad():
        mean_actions = model.policy.mean_actions(observations)
    mean_actions.requires_grad_(True)
    action_gradient = th.autograd.grad(model.policy.qf(observations, mean_actions).sum(), mean_actions)[0]
    return BatchData(
        observations,
        actions,
        column("advantages").flatten(),
        column("log_probs").flatten(),
        taylor_advantage(action_gradient, actions, mean_actions.detach()),
    )


def eta_fractions(data: BatchData, estimators: tuple[str, ...]) -> dict[str, tuple[float, float]]:
    """
    :return: per estimator, the fractions of samples of the batch with eta != 0 and eta < 0, computed as
        ``estimate_policy_gradient`` computes eta (for ``optimal``: cross-fitted over the time folds)
    """
    fractions = {}
    for estimator in estimators:
        if estimator == "optimal":
            eta = cross_fitted_eta(data.advantages, data.taylor_advantages, OPTIMAL_ETA_FOLDS).per_sample
        else:
            eta = control_variate_weights(data.advantages, data.taylor_advantages, estimator)
        fractions[estimator] = ((eta != 0).double().mean().item(), (eta < 0).double().mean().item())
    return fractions


class _LogProbability(nn.Module):
    """log pi(a|s) of a policy as a module's ``forward``, for ``torch.func.functional_call``."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.policy.get_distribution(observations).log_prob(actions)  # type: ignore[operator]


def squared_score_norms(model: QProp, observations: th.Tensor, actions: th.Tensor, chunk_size: int = 512) -> th.Tensor:
    """
    :return: |s_i|^2 = |grad_theta log pi(a_i|s_i)|^2 per sample, over all actor parameters (``actor_named_parameters``),
        at the current (frozen) parameters: torch.func's ``vmap`` of the ``grad`` of one sample's log-probability,
        through ``functional_call`` on the policy
    """
    module = _LogProbability(model.policy)
    params = {f"policy.{name}": param.detach() for name, param in model.policy.actor_named_parameters()}

    def log_probability(params: dict[str, th.Tensor], observation: th.Tensor, action: th.Tensor) -> th.Tensor:
        return functional_call(module, params, (observation[None], action[None]))[0]

    per_sample = vmap(grad(log_probability), in_dims=(None, 0, 0), chunk_size=chunk_size)(params, observations, actions)
    return th.stack([value.flatten(1).pow(2).sum(dim=1) for value in per_sample.values()]).sum(dim=0)


def fold_differences(model: QProp, data: BatchData, n_folds: int) -> np.ndarray:
    """
    D_k, the part of D = g_standard - g_none that comes from fold k: the gradient at the current parameters of
    mean_{t in fold k}[-ratio_t A_bar_t + Q_w(s_t, mu_theta(s_t))], the terms that eta multiplies in the surrogate
    without advantage normalisation (analytic scale 1). The estimate is linear in eta, so with eta_k on fold k it is
    g_none + sum_k (n_k / n) eta_k D_k, and with one eta for the batch g_none + eta D.

    :return: D_k per fold, (n_folds, n_params), in the parameter order of ``estimate_policy_gradient``
    """
    params = [param for _, param in model.policy.actor_named_parameters()]
    ratio = th.exp(model.policy.get_distribution(data.observations).log_prob(data.actions) - data.old_log_prob)
    analytic = model.policy.qf(data.observations, model.policy.mean_actions(data.observations))
    terms = -ratio * data.taylor_advantages + analytic
    folds = fold_index(len(terms), n_folds, terms.device)
    rows = []
    for fold in range(n_folds):
        gradients = th.autograd.grad(terms[folds == fold].mean(), params, retain_graph=fold < n_folds - 1)
        rows.append(th.cat([gradient.flatten() for gradient in gradients]))
    return th.stack(rows).double().numpy()


def relative_error(value: np.ndarray, expected: np.ndarray, scale: float) -> float:
    """:return: |value - expected| / scale (``scale``: the norm the float32 rounding of both is relative to)"""
    return float(np.linalg.norm(value - expected) / scale) if scale > 0 else float(np.linalg.norm(value - expected))


def eta_levels(model: QProp, data: BatchData, gradients: dict[str, np.ndarray]) -> dict[str, Any]:
    """
    The level of eta* on one batch: the cross-fitted eta* of each level (advantage: w = 1; gradient: w = |s|^2), the
    estimates g(eta) they give (per fold, from the fold pieces D_k, and with the mean of the folds' values as one
    batch-wide eta) and the checks of the linearity in eta: sum_k (n_k / n) D_k = g_standard - g_none, and
    g_none + sum_k (n_k / n) eta_k D_k with the advantage level's eta_k = the class's ``optimal`` estimate.

    :param gradients: the estimates of ``none``, ``standard`` and ``optimal`` on this batch (``estimate_policy_gradient``)
    :return: eta per level and fold, the estimates per choice of ETA_CHOICES (those of the batch's own eta), the
        identity errors, the seconds that |s|^2 took, corr(|s|^2, A_bar^2) and the effective sample size of |s|^2
    """
    start = time.perf_counter()
    weights = squared_score_norms(model, data.observations, data.actions)
    score_s = time.perf_counter() - start
    n_samples = len(weights)
    fold_weights = np.bincount(fold_index(n_samples, OPTIMAL_ETA_FOLDS).numpy()) / n_samples  # n_k / n
    eta = {
        "advantage": cross_fitted_eta(data.advantages, data.taylor_advantages, OPTIMAL_ETA_FOLDS).per_fold,
        "gradient": cross_fitted_eta(data.advantages, data.taylor_advantages, OPTIMAL_ETA_FOLDS, weights=weights).per_fold,
    }
    eta_np = {level: values.double().numpy() for level, values in eta.items()}
    pieces = fold_differences(model, data, OPTIMAL_ETA_FOLDS)
    none, difference = gradients["none"], gradients["standard"] - gradients["none"]
    scale = float(np.linalg.norm(none) + np.linalg.norm(difference))
    errors = {
        "fold_pieces": relative_error(fold_weights @ pieces, difference, scale),
        "optimal": relative_error(none + (fold_weights * eta_np["advantage"]) @ pieces, gradients["optimal"], scale),
    }
    if max(errors.values()) > IDENTITY_RTOL:
        raise RuntimeError(f"g(eta) is not g_none + sum_k (n_k / n) eta_k D_k on this batch: relative errors {errors}")
    estimates = {}
    for level, values in eta_np.items():
        estimates[f"{level}, per fold"] = none + (fold_weights * values) @ pieces
        estimates[f"{level}, batch mean"] = none + values.mean() * difference
    taylor_squared = data.taylor_advantages.double().pow(2)
    weights = weights.double()
    return {
        "eta": eta_np,
        "estimates": estimates,
        "identity_errors": errors,
        "score_s": score_s,
        "score_taylor_correlation": float(th.corrcoef(th.stack([weights, taylor_squared]))[0, 1]),
        "score_ess_fraction": float(weights.sum() ** 2 / (n_samples * weights.pow(2).sum())),
    }


def sample_estimates(
    model: QProp, n_batches: int, estimators: tuple[str, ...] = ESTIMATORS
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], list[dict[str, Any]]]:
    """
    Draw ``n_batches`` batches of ``model.n_steps`` steps and compute the estimators on each, and the level of eta*.

    :return: per estimator, the estimates (n_batches, n_params) and the eta fractions (n_batches, 2); per batch,
        :func:`eta_levels` (with the seconds the batch's collection and estimates took, ``estimators_s``)
    """
    estimates: dict[str, list[np.ndarray]] = {estimator: [] for estimator in estimators}
    fractions: dict[str, list[tuple[float, float]]] = {estimator: [] for estimator in estimators}
    levels = []
    for _ in range(n_batches):
        start = time.perf_counter()
        gradients = {
            estimator: flatten(model.estimate_policy_gradient(estimator, new_batch=index == 0))
            for index, estimator in enumerate(estimators)
        }
        estimators_s = time.perf_counter() - start
        for estimator, gradient in gradients.items():
            estimates[estimator].append(gradient)
        data = time_ordered_batch(model)
        for estimator, value in eta_fractions(data, estimators).items():
            fractions[estimator].append(value)
        levels.append({**eta_levels(model, data, gradients), "estimators_s": estimators_s})
    return (
        {estimator: np.stack(values) for estimator, values in estimates.items()},
        {estimator: np.array(values) for estimator, values in fractions.items()},
        levels,
    )


def cosine(vectors: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """:return: cosine similarity of each row of ``vectors`` (or of one vector) to ``reference``"""
    norms = np.linalg.norm(vectors, axis=-1) * np.linalg.norm(reference)
    return (vectors @ reference) / np.where(norms > 0, norms, np.inf)


def reference_gradient(model: QProp, total_steps: int, batch_steps: int, estimator: str) -> dict[str, Any]:
    """
    Average of the ``estimator`` estimates of ``ceil(total_steps / batch_steps)`` batches of ``batch_steps`` steps.

    :return: the reference gradient, its estimated total variance (of the mean) and the cosine between the means of
        the two halves of the batches (a check of how well the reference itself is determined)
    """
    set_batch_steps(model, batch_steps)
    n_batches = max(2, -(-total_steps // batch_steps))
    batches = np.stack([flatten(model.estimate_policy_gradient(estimator)) for _ in range(n_batches)])
    gradient = batches.mean(axis=0)
    half = n_batches // 2
    return {
        "gradient": gradient,
        "estimator": estimator,
        "batch_steps": batch_steps,
        "n_batches": n_batches,
        "steps": n_batches * batch_steps,
        "norm": float(np.linalg.norm(gradient)),
        "total_variance_of_mean": float(batches.var(axis=0, ddof=1).sum() / n_batches),
        "half_split_cosine": float(cosine(batches[:half].mean(axis=0), batches[half:].mean(axis=0))),
    }


def bootstrap_trace_covariances(x: np.ndarray, y: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """
    tr Cov(x, y) across batches (ddof=1) of bootstrap resamples, each given by the counts of the batches it draws.

    A resample with counts w has (w . diag(G) - w^T G w / n) / (n - 1), with G = x_c y_c^T of the centred estimates, so a
    resample costs O(n^2) instead of O(n * n_params).

    :param x: estimates (n_batches, n_params)
    :param y: estimates of the same batches, same shape (``x`` for the total variance)
    :param counts: (n_resamples, n_batches)
    :return: one trace per resample
    """
    n_batches = len(x)
    gram = (x - x.mean(axis=0)) @ (y - y.mean(axis=0)).T
    quadratic = np.einsum("ri,ij,rj->r", counts, gram, counts)
    return (counts @ np.diag(gram) - quadratic / n_batches) / (n_batches - 1)


def bootstrap_counts(n_batches: int, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """:return: the counts of the batches in each of ``n_resamples`` bootstrap resamples, (n_resamples, n_batches)"""
    return rng.multinomial(n_batches, np.full(n_batches, 1 / n_batches), size=n_resamples).astype(np.float64)


def bootstrap_variance_ratios(
    estimates: dict[str, np.ndarray], n_resamples: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """
    Paired bootstrap over batches: every resample draws the same batches (with replacement) for all estimators
    (:func:`bootstrap_trace_covariances`).

    :return: per estimator, the ratios of its total variance to that of ``none`` (one per resample with a variance)
    """
    counts = bootstrap_counts(len(estimates["none"]), n_resamples, rng)
    variances = {estimator: bootstrap_trace_covariances(values, values, counts) for estimator, values in estimates.items()}
    # Resamples that draw a single batch have no variance (up to rounding; likely only for very few batches): left out.
    valid = variances["none"] > 1e-9 * variances["none"].max()
    return {estimator: variance[valid] / variances["none"][valid] for estimator, variance in variances.items()}


def summarize(
    estimates: dict[str, np.ndarray],
    fractions: dict[str, np.ndarray],
    reference: np.ndarray,
    n_resamples: int,
    rng: np.random.Generator,
) -> dict:
    """:return: per estimator, the statistics of one batch size"""
    n_batches = len(estimates["none"])
    total_variance = {estimator: float(values.var(axis=0, ddof=1).sum()) for estimator, values in estimates.items()}
    ratios = bootstrap_variance_ratios(estimates, n_resamples, rng)
    direction = reference / np.linalg.norm(reference)
    none_cosines = cosine(estimates["none"], reference)
    none_along = estimates["none"] @ direction
    summary = {}
    for estimator, values in estimates.items():
        cosines = cosine(values, reference)
        along = values @ direction  # component of each estimate along the reference direction
        cosine_diff = cosines - none_cosines  # paired: same batches
        summary[estimator] = {
            "total_variance": total_variance[estimator],
            "variance_ratio_to_none": total_variance[estimator] / total_variance["none"],
            "variance_ratio_ci95": [float(q) for q in np.quantile(ratios[estimator], [0.025, 0.975])],
            "cosine_mean": float(cosines.mean()),
            "cosine_std": float(cosines.std(ddof=1)),
            "cosine_diff_to_none_mean": float(cosine_diff.mean()),
            "cosine_diff_to_none_se": float(cosine_diff.std(ddof=1) / np.sqrt(n_batches)),
            "cosine_of_mean_estimate": float(cosine(values.mean(axis=0), reference)),
            "along_reference_mean": float(along.mean()),
            "along_reference_ratio_to_none": float(along.mean() / none_along.mean()),
            "mean_norm": float(np.linalg.norm(values, axis=1).mean()),
            "eta_active_fraction": float(fractions[estimator][:, 0].mean()),
            "eta_negative_fraction": float(fractions[estimator][:, 1].mean()),
            "cosines": cosines.tolist(),
        }
    return summary


def total_variance(values: np.ndarray) -> float:
    """:return: the trace of the covariance of the rows of ``values`` (ddof=1)"""
    return float(values.var(axis=0, ddof=1).sum())


def quantiles(values: np.ndarray) -> list[float]:
    """:return: the 2.5% and 97.5% quantiles (a 95% bootstrap CI)"""
    return [float(q) for q in np.quantile(values, [0.025, 0.975])]


def summarize_levels(
    estimates: dict[str, np.ndarray], levels: list[dict[str, Any]], n_resamples: int, rng: np.random.Generator
) -> dict[str, Any]:
    """
    The level of eta* at one batch size. Ground truth: g(eta) = g_none + eta D (D = g_standard - g_none) on every batch,
    so tr Var(g(eta)) = tr Var(g_none) + 2 eta tr Cov(g_none, D) + eta^2 tr Var(D) is smallest at the batch-wide
    eta_emp = -tr Cov(g_none, D) / tr Var(D) (fitted on these batches, so its variance is slightly optimistic).

    :return: eta_emp with a bootstrap CI; per level, eta* over batches (the mean of a batch's folds: mean and std over
        batches, and the mean within-batch std over folds); per choice of ETA_CHOICES, the total variance of g(eta) and
        its ratio to that of ``none`` (paired bootstrap CI); the ratio gradient level / advantage level (paired CI);
        the largest identity errors; the seconds of |s|^2 and of the batch's collection and estimates (medians)
    """
    none, difference = estimates["none"], estimates["standard"] - estimates["none"]
    counts = bootstrap_counts(len(none), n_resamples, rng)
    eta_emp = -total_covariance(none, difference) / total_variance(difference)
    choices = {"none": none, "standard": estimates["standard"], "eta_emp": none + eta_emp * difference}
    for name in ETA_CHOICES[3:]:
        choices[name] = np.stack([level["estimates"][name] for level in levels])
    variances = {name: total_variance(values) for name, values in choices.items()}
    boot = {name: bootstrap_trace_covariances(values, values, counts) for name, values in choices.items()}
    boot_difference = bootstrap_trace_covariances(difference, difference, counts)
    # Resamples that draw a single batch have no variance (likely only for very few batches): left out.
    valid = (boot["none"] > 1e-9 * boot["none"].max()) & (boot_difference > 1e-9 * boot_difference.max())
    boot = {name: values[valid] for name, values in boot.items()}
    boot_eta = -bootstrap_trace_covariances(none, difference, counts)[valid] / boot_difference[valid]
    rows = {
        name: {
            "total_variance": variances[name],
            "ratio_to_none": variances[name] / variances["none"],
            "ratio_ci95": quantiles(boot[name] / boot["none"]),
        }
        for name in ETA_CHOICES
    }
    eta = {}
    for level in ETA_LEVELS:
        per_batch = np.array([batch["eta"][level].mean() for batch in levels])
        eta[level] = {
            "mean": float(per_batch.mean()),
            "std": float(per_batch.std(ddof=1)),
            "fold_std_mean": float(np.mean([batch["eta"][level].std(ddof=1) for batch in levels])),
            "per_batch": per_batch.tolist(),
        }
    gradient_to_advantage = {
        kind: {
            "ratio": variances[f"gradient, {kind}"] / variances[f"advantage, {kind}"],
            "ci95": quantiles(boot[f"gradient, {kind}"] / boot[f"advantage, {kind}"]),
        }
        for kind in ("per fold", "batch mean")
    }
    return {
        "eta_emp": float(eta_emp),
        "eta_emp_ci95": quantiles(boot_eta),
        "eta": eta,
        "rows": rows,
        "gradient_to_advantage": gradient_to_advantage,
        "identity_max_error": {
            key: max(batch["identity_errors"][key] for batch in levels) for key in levels[0]["identity_errors"]
        },
        "score_taylor_correlation": float(np.mean([batch["score_taylor_correlation"] for batch in levels])),
        "score_ess_fraction": float(np.mean([batch["score_ess_fraction"] for batch in levels])),
        "score_s_median": float(np.median([batch["score_s"] for batch in levels])),
        "estimators_s_median": float(np.median([batch["estimators_s"] for batch in levels])),
    }


def total_covariance(x: np.ndarray, y: np.ndarray) -> float:
    """:return: tr Cov(x, y) across the rows (ddof=1)"""
    return float(((x - x.mean(axis=0)) * (y - y.mean(axis=0))).sum() / (len(x) - 1))


def parameter_snapshot(model: QProp) -> np.ndarray:
    """:return: every parameter of the policy (actor, critic, target critic, value function) and the obs statistics"""
    parts = [param.detach().double().flatten().numpy() for param in model.policy.parameters()]
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        statistics = (
            vec_normalize.obs_rms.mean,
            vec_normalize.obs_rms.var,
            vec_normalize.ret_rms.mean,
            vec_normalize.ret_rms.var,
        )
        parts += [np.ravel(value).astype(np.float64) for value in statistics]
    return np.concatenate(parts)


def iteration_seconds(model: QProp, n_steps: int, n_iterations: int) -> list[float]:
    """
    Seconds of each of ``n_iterations`` training iterations of ``n_steps`` (collection, critic, policy step with
    eta_mode="optimal" at the advantage level, value fit), one ``learn`` call each. They train the model, so they run
    after the measurement.
    """
    set_batch_steps(model, n_steps)
    model.eta_mode = "optimal"
    seconds = []
    for _ in range(n_iterations):
        start = time.perf_counter()
        model.learn(n_steps, reset_num_timesteps=False)
        seconds.append(time.perf_counter() - start)
    return seconds


def bandit_levels(batch_sizes: list[int], n_batches: int, n_resamples: int, rng: np.random.Generator) -> dict[str, Any]:
    """
    The level of eta* on tests/envs.py's QuadraticBandit with the fitted critic of tests/test_estimator.py's
    ``test_variance_reduction_with_fitted_critic`` (its settings and seed): the critic fits r(a), so eta* should be near 1.
    """
    from tests.envs import QuadraticBandit  # the repository root is on the path: the benchmarks run from it

    settings = dict(
        n_steps=32,
        eta_mode="standard",
        normalize_advantage=False,
        learning_starts=32,
        policy_kwargs=dict(net_arch=dict(pi=[8], vf=[8]), qf_net_arch=[32, 32]),
        qf_updates_ratio=8.0,
        qf_learning_rate=1e-2,
        learning_rate=0.05,
        n_value_updates=20,
        target_kl=1e-5,
        seed=1,
    )
    model = QProp("MlpPolicy", QuadraticBandit(target=(3.0, -2.0)), device="cpu", **settings)  # type: ignore[arg-type]
    model.learn(1000)
    model.set_random_seed(2)
    snapshot = parameter_snapshot(model)
    results = {}
    for size in batch_sizes:
        set_batch_steps(model, size)
        estimates, _, levels = sample_estimates(model, n_batches, BANDIT_ESTIMATORS)
        results[str(size)] = summarize_levels(estimates, levels, n_resamples, rng)
    return {
        "setup": "QuadraticBandit(target=(3.0, -2.0)) (obs [1, 1], reward -|a - target|^2, one step per episode), "
        "QProp as in tests/test_estimator.py::test_variance_reduction_with_fitted_critic (n_steps 32, pi [8], vf [8], "
        "critic [32, 32], qf_updates_ratio 8, qf_learning_rate 0.01, learning_rate 0.05, 20 value updates, target_kl "
        "1e-5, seed 1), trained for 1000 steps",
        "batch_sizes": batch_sizes,
        "n_batches": n_batches,
        "frozen_check": bool(np.array_equal(snapshot, parameter_snapshot(model))),
        "results": results,
    }


def loglog_slope(batch_sizes: list[int], values: list[float]) -> float:
    """:return: the least-squares slope of log(values) against log(batch_sizes) (-1 for a variance falling as 1/B)"""
    if len(batch_sizes) < 2:
        return float("nan")
    return float(np.polyfit(np.log(batch_sizes), np.log(values), 1)[0])


def sizes_text(sizes: list[int]) -> str:
    """:return: the batch sizes as text, e.g. ``B = 1000, 2000``, or ``no B`` when there are none"""
    return "B = " + ", ".join(map(str, sizes)) if sizes else "no B"


def sizes_where(sizes: list[int], rows: list[dict], condition: Callable[[dict], bool]) -> list[int]:
    """:return: the batch sizes whose result row (same order as ``sizes``) meets ``condition``"""
    return [size for size, row in zip(sizes, rows, strict=True) if condition(row)]


def reading(result: dict) -> list[str]:
    """:return: a short reading of the results, derived from the numbers (so that it says what they say)"""
    sizes = result["batch_sizes"]
    by_size = result["results"]
    reference = result["reference"]
    estimators = result["estimators"]
    lines = []
    for estimator in estimators[1:]:
        rows = [by_size[str(size)][estimator] for size in sizes]
        below = sizes_where(sizes, rows, lambda row: row["variance_ratio_ci95"][1] < 1)
        above = sizes_where(sizes, rows, lambda row: row["variance_ratio_ci95"][0] > 1)
        worse = sizes_where(sizes, rows, lambda row: row["cosine_diff_to_none_mean"] < -2 * row["cosine_diff_to_none_se"])
        better = sizes_where(sizes, rows, lambda row: row["cosine_diff_to_none_mean"] > 2 * row["cosine_diff_to_none_se"])
        ratio_text = ", ".join(
            f"{row['variance_ratio_to_none']:.3f} [{row['variance_ratio_ci95'][0]:.3f}, {row['variance_ratio_ci95'][1]:.3f}]"
            for row in rows
        )
        along_text = ", ".join(f"{row['along_reference_ratio_to_none']:.3f}" for row in rows)
        cos_text = ", ".join(f"{row['cosine_diff_to_none_mean']:+.4f} ± {row['cosine_diff_to_none_se']:.4f}" for row in rows)
        lines.append(
            f"- **{estimator}** ({sizes_text(sizes)}): total variance ratio to `none` {ratio_text} (95% paired "
            f"bootstrap CI); below 1 at {sizes_text(below)}, above 1 at {sizes_text(above)}. Mean component along the "
            f"reference direction, ratio to `none`: {along_text}. Cosine to the reference minus that of `none` on the same "
            f"batch: {cos_text} (± SE); more than 2 SE better at {sizes_text(better)}, worse at {sizes_text(worse)}."
        )
    scale_free = {
        estimator: [
            by_size[str(size)][estimator]["variance_ratio_to_none"]
            / by_size[str(size)][estimator]["along_reference_ratio_to_none"] ** 2
            for size in sizes
        ]
        for estimator in estimators[1:]
    }
    lines.append(
        "- A smaller total variance does not make a better estimate by itself: an estimator that shrinks every estimate "
        "by a factor c has c^2 times the variance and the same direction. The total variance ratio divided by the "
        "square of the along-reference ratio removes that scale (below 1: less noise per unit of gradient along the "
        "reference direction): "
        + "; ".join(
            f"{estimator} " + ", ".join(f"{value:.3f}" for value in values) for estimator, values in scale_free.items()
        )
        + f" ({sizes_text(sizes)}). The TRPO step scales its direction to the KL bound, so for it only "
        "the direction matters, which the cosine measures."
    )
    slopes = {
        estimator: loglog_slope(sizes, [by_size[str(s)][estimator]["total_variance"] for s in sizes])
        for estimator in estimators
    }
    if len(sizes) > 1:
        lines.append(
            "- Log-log slope of total variance against B (-1 when the batches' steps are effectively independent): "
            + ", ".join(f"{estimator} {slope:.2f}" for estimator, slope in slopes.items())
            + "."
        )
    lines.append(
        f"- The reference ({reference['steps']} steps, `{reference['estimator']}`) is itself noisy: the means of its two "
        f"halves have cosine {reference['half_split_cosine']:.3f}, and the estimated total variance of the reference, "
        f"{reference['total_variance_of_mean']:.3g}, is {reference['total_variance_of_mean'] / reference['norm'] ** 2:.2f} "
        "x its squared norm. The cosines are therefore bounded below 1 even for a perfect estimator; compare them "
        "between estimators (the paired differences) rather than with 1."
    )
    lines.append(
        "- One training snapshot and one seed: the control variate's effect depends on how good the critic Q_w is at "
        "that point (and changes during training); these numbers describe this snapshot, not Q-Prop in general."
    )
    return lines


def to_markdown(result: dict) -> str:
    """:return: variance.md"""
    info, setup, reference = result["machine"], result["setup"], result["reference"]
    lines = [
        "# Gradient variance of the Q-Prop estimators",
        "",
        f"Command: `{result['command']}`",
        "",
        f"- Env: {setup['env']}, VecNormalize: {setup['vecnormalize']} (frozen, `training=False`)",
        f"- Model: {setup['model']}",
        f"- Seed: {setup['seed']} (training), {setup['measurement_seed']} (measurement: env reset and torch sampling)",
        f"- Batch sizes B: {result['batch_sizes']}, {result['n_batches']} independent batches each; on every batch the "
        f"{len(result['estimators'])} estimators are computed on the same data",
        f"- Reference: mean of {reference['n_batches']} batches of {reference['batch_steps']} steps "
        f"({reference['steps']} steps) of the `{reference['estimator']}` estimator (unbiased for the GAE surrogate "
        f"gradient whatever the critic); |g_ref| = {reference['norm']:.4g}",
        f"- normalize_advantage: {setup['normalize_advantage']} on the frozen model (so the variances of the estimators "
        "are on the same scale); analytic_scaling: " + f"{setup['analytic_scaling']}",
        f"- Actor parameters: {setup['n_params']}; parameters and VecNormalize statistics unchanged by the measurement: "
        f"{setup['frozen_check']}",
        f"- Wall time: {result['wall_s']['total']:.0f} s ({result['wall_s']['train']:.0f} s training or loading, "
        f"{result['wall_s']['reference']:.0f} s reference, {result['wall_s']['batches']:.0f} s batches)",
        f"- Machine: {machine_text(info)}",
        "",
        "Total variance: trace of the covariance of the flattened estimate across batches (sum over parameters of the "
        "per-coordinate variance, ddof=1); the CI of its ratio to `none` is a paired bootstrap over batches "
        f"({result['n_bootstrap']} resamples). along ref. / none: mean component of the estimates along the reference "
        "direction, relative to `none` (below 1: the estimates are shorter in that direction). Cosine: of each batch "
        "estimate to the reference, mean ± std over batches. Δcos vs none: the paired difference of the cosine to that "
        "of `none` on the same batch, mean ± standard error. cos(mean): cosine of the mean of the batch estimates to the "
        "reference. eta != 0: fraction of samples on which the control variate is active (for aggressive, the fraction "
        "with eta = -1 in brackets).",
        "",
        "| B | estimator | total variance | ratio to none [95% CI] | along ref. / none | cosine to reference | "
        "Δcos vs none (± SE) | cos(mean) | eta != 0 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for size in result["batch_sizes"]:
        for estimator in result["estimators"]:
            row = result["results"][str(size)][estimator]
            eta = f"{row['eta_active_fraction']:.3f}"
            if estimator == "aggressive":
                eta += f" ({row['eta_negative_fraction']:.3f})"
            low, high = row["variance_ratio_ci95"]
            lines.append(
                f"| {size} | {estimator} | {row['total_variance']:.4g} | {row['variance_ratio_to_none']:.3f} "
                f"[{low:.3f}, {high:.3f}] | {row['along_reference_ratio_to_none']:.3f} | "
                f"{row['cosine_mean']:.3f} ± {row['cosine_std']:.3f} | "
                f"{row['cosine_diff_to_none_mean']:+.4f} ± {row['cosine_diff_to_none_se']:.4f} | "
                f"{row['cosine_of_mean_estimate']:.3f} | {eta} |"
            )
    lines += ["", "![variance](variance.png)", "", "## Reading", "", *reading(result)]
    if "eta_level" in result:
        lines += ["", *eta_level_markdown(result)]
    return "\n".join([*lines, ""])


ETA_LABELS = {
    "none": "0 (`none`)",
    "standard": "1 (`standard`)",
    "eta_emp": "eta_emp (batch-wide, fitted on these batches)",
    "advantage, per fold": "advantage level, per fold (= class `optimal`)",
    "advantage, batch mean": "advantage level, mean of folds, batch-wide",
    "gradient, per fold": "gradient level, per fold",
    "gradient, batch mean": "gradient level, mean of folds, batch-wide",
}


def ci_text(value: float, interval: list[float]) -> str:
    """:return: ``value [low, high]`` with three decimals"""
    return f"{value:.3f} [{interval[0]:.3f}, {interval[1]:.3f}]"


def level_table(by_size: dict[str, dict], sizes: list[int]) -> list[str]:
    """:return: the markdown table of the level section, one row per batch size and choice of eta"""
    lines = [
        "| B | eta | eta over batches: mean ± std (mean std over folds) | total variance | ratio to none [95% CI] |",
        "|---|---|---|---|---|",
    ]
    for size in sizes:
        summary = by_size[str(size)]
        for name in ETA_CHOICES:
            if name == "none":
                eta = "0"
            elif name == "standard":
                eta = "1"
            elif name == "eta_emp":
                eta = f"{summary['eta_emp']:.3f} [{summary['eta_emp_ci95'][0]:.3f}, {summary['eta_emp_ci95'][1]:.3f}]"
            else:
                level = summary["eta"][name.split(",")[0]]
                eta = f"{level['mean']:.3f} ± {level['std']:.3f}" + (
                    f" ({level['fold_std_mean']:.3f})" if name.endswith("per fold") else ""
                )
            row = summary["rows"][name]
            lines.append(
                f"| {size} | {ETA_LABELS[name]} | {eta} | {row['total_variance']:.4g} | "
                f"{ci_text(row['ratio_to_none'], row['ratio_ci95'])} |"
            )
    return lines


def level_reading(by_size: dict[str, dict], sizes: list[int]) -> list[str]:
    """:return: per batch size, gradient level against advantage level and against the oracle, from the numbers"""
    lines = []
    for size in sizes:
        summary = by_size[str(size)]
        rows, versus = summary["rows"], summary["gradient_to_advantage"]
        verdicts = []
        for kind in ("per fold", "batch mean"):
            low, high = versus[kind]["ci95"]
            verdict = "lower" if high < 1 else "higher" if low > 1 else "not distinguishable"
            verdicts.append(f"{kind} {ci_text(versus[kind]['ratio'], versus[kind]['ci95'])} ({verdict})")
        oracle = rows["eta_emp"]["ratio_to_none"]
        lines.append(
            f"- B = {size}: total variance of the gradient level / the advantage level: " + "; ".join(verdicts) + ". "
            f"Ratio to `none`: oracle eta_emp {oracle:.3f}, advantage level per fold "
            f"{rows['advantage, per fold']['ratio_to_none']:.3f}, gradient level per fold "
            f"{rows['gradient, per fold']['ratio_to_none']:.3f}, `standard` {rows['standard']['ratio_to_none']:.3f}. "
            f"eta*: advantage {summary['eta']['advantage']['mean']:.3f} ± {summary['eta']['advantage']['std']:.3f}, "
            f"gradient {summary['eta']['gradient']['mean']:.3f} ± {summary['eta']['gradient']['std']:.3f}, "
            f"eta_emp {summary['eta_emp']:.3f}. corr(|s|^2, A_bar^2) {summary['score_taylor_correlation']:.3f}; "
            f"effective sample size of the weights |s|^2: {summary['score_ess_fraction']:.3f} of the batch."
        )
    return lines


def eta_level_markdown(result: dict) -> list[str]:
    """:return: the section on the level of eta* (Hopper batches, iteration cost and the bandit)"""
    level = result["eta_level"]
    sizes = result["batch_sizes"]
    lines = [
        "## Level of eta* (eta_mode='optimal'): gradient or advantage",
        "",
        "On every batch above: the cross-fitted eta* of `eta_mode='optimal'` (8 contiguous time folds, each fold's "
        "eta* = clip(sum w A_hat A_bar / sum w A_bar^2, 0, 1) over the other folds) at the advantage level (w = 1, the "
        "class's choice) and at the gradient level (w = |s|^2, s = grad_theta log pi(a|s) over all actor parameters, "
        "per sample with torch.func on the frozen policy). Without advantage normalisation the estimate is linear in "
        "eta: with eta_k on fold k it is g_none + sum_k (n_k / n) eta_k D_k, D_k the part of g_standard - g_none from "
        "fold k, and with one eta for the batch g(eta) = g_none + eta D. The script checks on every batch that "
        "sum_k (n_k / n) D_k = g_standard - g_none and that the composition with the advantage level's eta_k is the "
        "class's `optimal` estimate (largest relative errors below). Ground truth: the batch-wide eta that minimises "
        "the total variance across batches, eta_emp = -tr Cov(g_none, D) / tr Var(D) (95% bootstrap CI over batches; "
        "fitted on the same batches, so the variance at eta_emp is a slightly optimistic lower bound). Per level: "
        "'per fold' applies each fold's eta*, as the class does; 'mean of folds, batch-wide' applies the mean of the "
        "batch's 8 values to the whole batch. The CIs are paired bootstraps over batches.",
        "",
        *level_table(level["results"], sizes),
        "",
        *level_reading(level["results"], sizes),
    ]
    errors = [level["results"][str(size)]["identity_max_error"] for size in sizes]
    lines.append(
        "- Linearity checks, largest relative error over batches (|difference| / (|g_none| + |D|)): "
        + ", ".join(
            f"B = {size}: D {e['fold_pieces']:.1e}, optimal {e['optimal']:.1e}" for size, e in zip(sizes, errors, strict=True)
        )
        + f" (the script stops above {IDENTITY_RTOL:g})."
    )
    costs = []
    for size in sizes:
        summary = level["results"][str(size)]
        iteration = level["iteration_s"].get(str(size))
        text = (
            f"B = {size}: |s|^2 {summary['score_s_median']:.3f} s per batch, the batch's collection and its "
            f"{len(result['estimators'])} estimates {summary['estimators_s_median']:.2f} s"
        )
        if iteration:
            text += f", one training iteration (`learn`, eta_mode='optimal') {np.median(iteration):.2f} s"
            text += f" (|s|^2 adds {summary['score_s_median'] / np.median(iteration):.1%})"
        costs.append(text)
    lines.append(
        "- Cost (medians; wall-clock on this machine, which other jobs shared: see the load average below): "
        + "; ".join(costs)
        + f". Load average (1 min) before and after: {level['load_average'][0]:.1f}, {level['load_average'][1]:.1f}."
    )
    bandit = level.get("bandit")
    if bandit:
        lines += [
            "",
            "### QuadraticBandit with a fitted critic",
            "",
            f"{bandit['setup']}. Frozen afterwards (parameters unchanged: {bandit['frozen_check']}); {bandit['n_batches']} "
            "batches per batch size, the same measurement as above.",
            "",
            *level_table(bandit["results"], bandit["batch_sizes"]),
            "",
            *level_reading(bandit["results"], bandit["batch_sizes"]),
        ]
    return lines


def plot(result: dict, path: Path) -> None:
    """Two panels: total variance against B (log-log) and cosine to the reference against B, one line per estimator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullLocator

    sizes = np.array(result["batch_sizes"], dtype=float)
    fig, (ax_var, ax_cos) = plt.subplots(1, 2, figsize=(11, 4.2))
    estimators = result["estimators"]
    for index, estimator in enumerate(estimators):
        rows = [result["results"][str(int(size))][estimator] for size in sizes]
        ax_var.plot(sizes, [row["total_variance"] for row in rows], marker="o", label=estimator)
        offset = sizes * (1 + 0.03 * (index - (len(estimators) - 1) / 2))  # spread the error bars
        ax_cos.errorbar(
            offset,
            [row["cosine_mean"] for row in rows],
            yerr=[row["cosine_std"] for row in rows],
            marker="o",
            capsize=3,
            label=estimator,
        )
    ax_var.set(xscale="log", yscale="log", xlabel="batch size B (steps)", ylabel="total variance (trace of covariance)")
    ax_cos.set(xscale="log", xlabel="batch size B (steps)", ylabel="cosine to reference gradient (mean ± std)")
    ax_var.set_title("Total variance of the gradient estimate")
    ax_cos.set_title(f"Cosine to the {result['reference']['steps']}-step reference")
    for axis in (ax_var, ax_cos):
        axis.xaxis.set_minor_locator(NullLocator())
        axis.set_xticks(sizes, [str(int(size)) for size in sizes])
        axis.grid(alpha=0.3)
        axis.legend()
    fig.suptitle(f"{result['setup']['env']}: {result['setup']['model']}, {result['n_batches']} batches per B", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(result: dict, output: Path) -> None:
    """Write variance.md and variance.png of ``result`` into ``output`` (and print the markdown)."""
    plot(result, output / "variance.png")
    markdown = to_markdown(result)
    (output / "variance.md").write_text(markdown)
    print(markdown)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5", help="environment id")
    parser.add_argument("--train-steps", type=int, default=50_000, help="env steps of QProp training before freezing")
    parser.add_argument("--n-steps-train", type=int, default=1000, help="QProp n_steps (batch per iteration) in training")
    parser.add_argument("--learning-starts", type=int, default=5000, help="QProp learning_starts in training")
    parser.add_argument("--seed", type=int, default=0, help="training seed; the measurement uses seed + 1")
    parser.add_argument("--no-normalize", action="store_true", help="train without VecNormalize")
    parser.add_argument("--model", type=Path, default=None, help="load this QProp model instead of training one")
    parser.add_argument("--vecnormalize", type=Path, default=None, help="VecNormalize statistics of --model (.pkl)")
    parser.add_argument(
        "--save-model", type=Path, default=None, help="folder to save the trained model.zip and vecnormalize.pkl"
    )
    parser.add_argument(
        "--batch-sizes", type=int, nargs="+", default=[1000, 2000, 5000], help="batch sizes B (env steps per batch)"
    )
    parser.add_argument("--n-batches", type=int, default=50, help="independent batches per batch size")
    parser.add_argument(
        "--n-bootstrap", type=int, default=2000, help="paired bootstrap resamples for the CI of the variance ratio"
    )
    parser.add_argument("--reference-steps", type=int, default=50_000, help="env steps of the reference gradient")
    parser.add_argument(
        "--reference-batch", type=int, default=None, help="steps per batch of the reference (default: largest batch size)"
    )
    parser.add_argument(
        "--reference-estimator", choices=("none", "standard"), default="none", help="unbiased estimator of the reference"
    )
    parser.add_argument(
        "--normalize-advantage",
        action="store_true",
        help="keep advantage normalisation on the frozen model (the variances of the estimators are then not comparable)",
    )
    parser.add_argument(
        "--bandit-batch-sizes", type=int, nargs="+", default=[32, 256], help="batch sizes of the bandit's level section"
    )
    parser.add_argument("--bandit-batches", type=int, default=300, help="batches per bandit batch size (0: no bandit section)")
    parser.add_argument(
        "--timing-iterations",
        type=int,
        default=2,
        help="training iterations timed per batch size after the measurement (0: none)",
    )
    parser.add_argument("--output", type=Path, default=Path("docs/benchmarks"), help="folder for variance.md/.json/.png")
    parser.add_argument(
        "--from-json",
        type=Path,
        default=None,
        help="measure nothing: rewrite variance.md and variance.png in --output from this variance.json",
    )
    args = parser.parse_args(argv)
    if args.n_batches < 2 or args.bandit_batches == 1:
        parser.error("--n-batches and --bandit-batches must be at least 2 to estimate a variance")
    if args.vecnormalize is not None and args.model is None:
        parser.error("--vecnormalize needs --model")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.from_json is not None:
        rewrite_report(args.from_json, args.output, write_report)
        return
    th.set_num_threads(1)
    start = time.perf_counter()
    set_random_seed(args.seed)

    model, train_s = train_or_load(args)
    measurement_seed = args.seed + 1
    freeze(model, measurement_seed, args.normalize_advantage)
    snapshot = parameter_snapshot(model)

    reference_start = time.perf_counter()
    reference_batch = args.reference_batch or max(args.batch_sizes)
    reference = reference_gradient(model, args.reference_steps, reference_batch, args.reference_estimator)
    reference_s = time.perf_counter() - reference_start

    batches_start = time.perf_counter()
    rng = np.random.default_rng(measurement_seed)  # bootstrap resamples
    results, level_results = {}, {}
    load_before = os.getloadavg()[0]
    for size in args.batch_sizes:
        size_start = time.perf_counter()
        set_batch_steps(model, size)
        estimates, fractions, levels = sample_estimates(model, args.n_batches)
        results[str(size)] = summarize(estimates, fractions, reference["gradient"], args.n_bootstrap, rng)
        level_results[str(size)] = summarize_levels(estimates, levels, args.n_bootstrap, rng)
        print(
            f"B={size}: {time.perf_counter() - size_start:.0f} s, ratio to none "
            + ", ".join(f"{e} {results[str(size)][e]['variance_ratio_to_none']:.3f}" for e in ESTIMATORS)
            + ", eta level "
            + ", ".join(f"{c} {level_results[str(size)]['rows'][c]['ratio_to_none']:.3f}" for c in ETA_CHOICES),
            flush=True,
        )
    batches_s = time.perf_counter() - batches_start
    frozen_check = bool(np.array_equal(snapshot, parameter_snapshot(model)))
    bandit_start = time.perf_counter()
    bandit = None
    if args.bandit_batches > 0:
        bandit = bandit_levels(args.bandit_batch_sizes, args.bandit_batches, args.n_bootstrap, rng)
    bandit_s = time.perf_counter() - bandit_start
    iteration_s = {str(size): iteration_seconds(model, size, args.timing_iterations) for size in args.batch_sizes}

    vec_normalize = model.get_vec_normalize_env()
    command = module_command("benchmarks.variance", sys.argv[1:] if argv is None else argv)
    result = {
        "command": command,
        "setup": {
            "env": args.env,
            "model": f"loaded from {args.model}"
            if args.model is not None
            else f"QProp trained for {args.train_steps} steps "
            f"(n_steps {args.n_steps_train}, learning_starts {args.learning_starts}, seed {args.seed}, defaults otherwise)",
            "train_steps": None if args.model is not None else args.train_steps,
            "n_steps_train": args.n_steps_train,
            "learning_starts": args.learning_starts,
            "seed": args.seed,
            "measurement_seed": measurement_seed,
            "vecnormalize": vec_normalize is not None,
            "normalize_advantage": model.normalize_advantage,
            "analytic_scaling": model.analytic_scaling,
            "n_qf_updates": model.n_qf_updates,
            "n_params": int(reference["gradient"].size),
            "frozen_check": frozen_check,
        },
        "batch_sizes": args.batch_sizes,
        "n_batches": args.n_batches,
        "n_bootstrap": args.n_bootstrap,
        "estimators": list(ESTIMATORS),
        "reference": {**{k: v for k, v in reference.items() if k != "gradient"}},
        "results": results,
        "eta_level": {
            "n_folds": OPTIMAL_ETA_FOLDS,
            "results": level_results,
            "iteration_s": iteration_s,
            "load_average": [load_before, os.getloadavg()[0]],
            "bandit": bandit,
        },
        "wall_s": {
            "train": train_s,
            "reference": reference_s,
            "batches": batches_s,
            "bandit": bandit_s,
            "total": time.perf_counter() - start,
        },
        "machine": machine_info(),
    }
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "variance.json").write_text(json.dumps(result, indent=2))
    write_report(result, args.output)
    if not frozen_check or (bandit is not None and not bandit["frozen_check"]):
        raise RuntimeError("The measurement changed a parameter or a VecNormalize statistic: the model was not frozen")


if __name__ == "__main__":
    main()
