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

Advantage normalisation is switched off on the frozen model (``normalize_advantage=False``, unless
``--normalize-advantage``): with it each estimate is divided by a batch-dependent std whose size differs between the
estimators, and the variances would not be comparable (cosines are scale-free either way).

Batches come from one environment stream that continues from batch to batch (no reset in between), as during
training; only the episode that straddles a batch boundary links two batches.

    python benchmarks/variance.py      # Hopper-v5: writes docs/benchmarks/variance.md, variance.json, variance.png
    python benchmarks/variance.py --env Pendulum-v1 --train-steps 2000 --n-steps-train 500 --learning-starts 500 \\
        --batch-sizes 200 400 --n-batches 3 --reference-steps 800 --reference-batch 400 --output /tmp/variance  # smoke
    python benchmarks/variance.py --from-json docs/benchmarks/variance.json   # rewrite the .md and .png only
"""

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from machine import machine_info
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_qprop import QProp
from sb3_qprop.common.control_variate import control_variate_weights, taylor_advantage

ESTIMATORS = ("none", "standard", "conservative", "aggressive")


def make_env(env_id: str, seed: int, normalize: bool, vecnormalize_path: Path | None = None) -> VecEnv:
    """
    :return: one env in a ``DummyVecEnv`` (with ``Monitor``), wrapped in VecNormalize (observations and rewards, as the
        zoo's ``normalize: true``) when ``normalize``, or with the statistics loaded from ``vecnormalize_path``
    """
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    if vecnormalize_path is not None:
        return VecNormalize.load(str(vecnormalize_path), env)
    if normalize:
        return VecNormalize(env, norm_obs=True, norm_reward=True, gamma=0.99)
    return env


def train_or_load(args: argparse.Namespace) -> tuple[QProp, float]:
    """:return: the model (trained for ``--train-steps`` or loaded from ``--model``) and the seconds it took"""
    start = time.perf_counter()
    if args.model is not None:
        env = make_env(args.env, args.seed, normalize=False, vecnormalize_path=args.vecnormalize)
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


def eta_fractions(model: QProp) -> dict[str, tuple[float, float]]:
    """
    :return: per estimator, the fractions of samples of the batch in the rollout buffer with eta != 0 and eta < 0,
        computed as ``estimate_policy_gradient`` computes eta (A_bar from the current critic at the policy mean)
    """
    data = next(model.rollout_buffer.get(batch_size=None))
    with th.no_grad():
        mean_actions = model.policy.mean_actions(data.observations)
    mean_actions.requires_grad_(True)
    action_gradient = th.autograd.grad(model.policy.qf(data.observations, mean_actions).sum(), mean_actions)[0]
    taylor_adv = taylor_advantage(action_gradient, data.actions, mean_actions.detach())
    fractions = {}
    for estimator in ESTIMATORS:
        eta = control_variate_weights(data.advantages, taylor_adv, estimator)
        fractions[estimator] = ((eta != 0).double().mean().item(), (eta < 0).double().mean().item())
    return fractions


def sample_estimates(model: QProp, n_batches: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """
    Draw ``n_batches`` batches of ``model.n_steps`` steps and compute the four estimators on each.

    :return: per estimator, the estimates (n_batches, n_params) and the eta fractions (n_batches, 2)
    """
    estimates: dict[str, list[np.ndarray]] = {estimator: [] for estimator in ESTIMATORS}
    fractions: dict[str, list[tuple[float, float]]] = {estimator: [] for estimator in ESTIMATORS}
    for _ in range(n_batches):
        for index, estimator in enumerate(ESTIMATORS):
            estimates[estimator].append(flatten(model.estimate_policy_gradient(estimator, new_batch=index == 0)))
        for estimator, value in eta_fractions(model).items():
            fractions[estimator].append(value)
    return (
        {estimator: np.stack(values) for estimator, values in estimates.items()},
        {estimator: np.array(values) for estimator, values in fractions.items()},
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


def bootstrap_variance_ratios(
    estimates: dict[str, np.ndarray], n_resamples: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """
    Paired bootstrap over batches: every resample draws the same batches (with replacement) for all estimators.

    The total variance of a resample with counts w is (w . diag(G) - w^T G w / n) / (n - 1), with G the Gram matrix of
    the centred estimates, so a resample costs O(n^2) instead of O(n * n_params).

    :return: per estimator, the ratios of its total variance to that of ``none`` (one per resample with a variance)
    """
    n_batches = len(estimates["none"])
    counts = rng.multinomial(n_batches, np.full(n_batches, 1 / n_batches), size=n_resamples).astype(np.float64)
    variances = {}
    for estimator, values in estimates.items():
        centred = values - values.mean(axis=0)
        gram = centred @ centred.T
        quadratic = np.einsum("ri,ij,rj->r", counts, gram, counts)
        variances[estimator] = (counts @ np.diag(gram) - quadratic / n_batches) / (n_batches - 1)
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
    lines = []
    for estimator in ESTIMATORS[1:]:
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
        for estimator in ESTIMATORS[1:]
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
        for estimator in ESTIMATORS
    }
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
        f"four estimators are computed on the same data",
        f"- Reference: mean of {reference['n_batches']} batches of {reference['batch_steps']} steps "
        f"({reference['steps']} steps) of the `{reference['estimator']}` estimator (unbiased for the GAE surrogate "
        f"gradient whatever the critic); |g_ref| = {reference['norm']:.4g}",
        f"- normalize_advantage: {setup['normalize_advantage']} on the frozen model (so the variances of the estimators "
        "are on the same scale); analytic_scaling: " + f"{setup['analytic_scaling']}",
        f"- Actor parameters: {setup['n_params']}; parameters and VecNormalize statistics unchanged by the measurement: "
        f"{setup['frozen_check']}",
        f"- Wall time: {result['wall_s']['total']:.0f} s ({result['wall_s']['train']:.0f} s training or loading, "
        f"{result['wall_s']['reference']:.0f} s reference, {result['wall_s']['batches']:.0f} s batches)",
        f"- Machine: {info['cpu']}, {info['platform']}, Python {info['python']}, torch {info['torch']} "
        f"({info['torch_threads']} thread), SB3 {info['stable_baselines3']}, sb3-contrib {info['sb3_contrib']}, "
        f"gymnasium {info['gymnasium']}, mujoco {info['mujoco']}",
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
        for estimator in ESTIMATORS:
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
    lines += ["", "![variance](variance.png)", "", "## Reading", "", *reading(result), ""]
    return "\n".join(lines)


def plot(result: dict, path: Path) -> None:
    """Two panels: total variance against B (log-log) and cosine to the reference against B, one line per estimator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullLocator

    sizes = np.array(result["batch_sizes"], dtype=float)
    fig, (ax_var, ax_cos) = plt.subplots(1, 2, figsize=(11, 4.2))
    for index, estimator in enumerate(ESTIMATORS):
        rows = [result["results"][str(int(size))][estimator] for size in sizes]
        ax_var.plot(sizes, [row["total_variance"] for row in rows], marker="o", label=estimator)
        offset = sizes * (1 + 0.03 * (index - 1.5))  # spread the error bars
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
    parser.add_argument("--output", type=Path, default=Path("docs/benchmarks"), help="folder for variance.md/.json/.png")
    parser.add_argument(
        "--from-json",
        type=Path,
        default=None,
        help="measure nothing: rewrite variance.md and variance.png in --output from this variance.json",
    )
    args = parser.parse_args(argv)
    if args.n_batches < 2:
        parser.error("--n-batches must be at least 2 to estimate a variance")
    if args.vecnormalize is not None and args.model is None:
        parser.error("--vecnormalize needs --model")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.from_json is not None:
        result = json.loads(args.from_json.read_text())
        args.output.mkdir(parents=True, exist_ok=True)
        write_report(result, args.output)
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
    results = {}
    for size in args.batch_sizes:
        size_start = time.perf_counter()
        set_batch_steps(model, size)
        estimates, fractions = sample_estimates(model, args.n_batches)
        results[str(size)] = summarize(estimates, fractions, reference["gradient"], args.n_bootstrap, rng)
        print(
            f"B={size}: {time.perf_counter() - size_start:.0f} s, ratio to none "
            + ", ".join(f"{e} {results[str(size)][e]['variance_ratio_to_none']:.3f}" for e in ESTIMATORS),
            flush=True,
        )
    batches_s = time.perf_counter() - batches_start
    frozen_check = bool(np.array_equal(snapshot, parameter_snapshot(model)))

    vec_normalize = model.get_vec_normalize_env()
    command = "python benchmarks/variance.py" + (" " + " ".join(sys.argv[1:] if argv is None else argv)).rstrip()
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
            "n_qf_updates": model._n_qf_updates,
            "n_params": int(reference["gradient"].size),
            "frozen_check": frozen_check,
        },
        "batch_sizes": args.batch_sizes,
        "n_batches": args.n_batches,
        "n_bootstrap": args.n_bootstrap,
        "estimators": list(ESTIMATORS),
        "reference": {**{k: v for k, v in reference.items() if k != "gradient"}},
        "results": results,
        "wall_s": {"train": train_s, "reference": reference_s, "batches": batches_s, "total": time.perf_counter() - start},
        "machine": machine_info(),
    }
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "variance.json").write_text(json.dumps(result, indent=2))
    write_report(result, args.output)
    if not frozen_check:
        raise RuntimeError("The measurement changed a parameter or a VecNormalize statistic: the model was not frozen")


if __name__ == "__main__":
    main()
