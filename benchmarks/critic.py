"""
Critic benchmark: how good is what the critic Q_w gives the policy, for the paper's critic and TD3's remedies.

For each env in ``--envs`` and each critic option in ``--options``:

1. Train QProp with seed ``--seed`` for ``--train-steps`` env steps, with the MuJoCo settings of hyperparams/qprop.yml
   (``--n-envs`` 2 x ``--n-steps`` 1024, GAE lambda 0.95, CG damping 0.1, 25 CG steps, 20 value epochs, gamma 0.99,
   conservative eta, VecNormalize of observations and rewards as the zoo's ``normalize: true``), ``nu = 0`` (Q-Prop:
   the critic is trained but the policy step takes nothing from it but the control variate), and the critic of the
   option (``OPTIONS``):

   - ``paper``: QProp's defaults, 100-100 ReLU with the action after the first layer, minibatch 64, lr 1e-3, tau 1e-3
   - ``td3-sizes``: 256-256 with the action at the input, minibatch 256, lr 3e-4, tau 0.005 (TD3's sizes)
   - ``td3-twin``: td3-sizes with two critics trained on the minimum of their targets (TD3's clipped double-Q)
   - ``td3``: td3-twin with target policy smoothing (noise 0.2, clipped at 0.5 half-ranges)

2. At every step count of ``--snapshots`` (default: the end of training), at the first iteration end at or after it, a
   callback measures a frozen copy of the model: saved and loaded, with its own env, a frozen copy of the VecNormalize
   statistics and read-only access to the replay buffer. It restores the global random states (python, numpy, torch)
   afterwards, so the training goes on exactly as it would without the measurement (the training model's parameter
   fingerprint is recorded at every snapshot; the smoke test checks that an extra snapshot does not change it). On
   the copy, with ``normalize_advantage=False`` as in ``benchmarks.variance``:

   - reference gradient g*: ``--reference-steps`` on-policy steps in batches of ``n_envs * n_steps`` (the training
     batch), the plain GAE estimator (``estimate_policy_gradient(eta_mode="none", nu=0.0)``), averaged;
   - the deterministic policy gradient of the critic, DPG = E[grad_a Q_w(s, a)|a=mu(s) grad_theta mu(s)], (a) on the
     states of those same batches and (b) on ``--replay-states`` states drawn uniformly from the replay buffer
     (normalised with the frozen statistics), in ``--replay-groups`` groups;
   - the cosine of each DPG to g*, over all actor parameters and over the mean network only (the DPG has no log_std
     component), with a 95% bootstrap interval (``--n-bootstrap`` resamples of the reference batches, and of the replay
     groups), the per-batch spread (leave-one-out: each batch against the mean of the other batches), the same
     leave-one-out cosine of one batch's own GAE estimate (what one training batch gives without the critic), and a
     cosine corrected for the reference's noise (|g_true|^2 estimated as |g*|^2 minus the trace of g*'s covariance);
   - corr(A_hat, A_bar) on the reference batches (``control_variate_stats``), pooled and per batch;
   - the critic's mean Q_w(s, a) and TD loss (MSE to the option's own target: minimum over the target critics, with
     the target smoothing noise where the option has it) on the replay transitions, the mean Q_w(s, a) and GAE
     lambda-return on the reference batches, and the last iteration's logged ``train/qf_loss`` and ``train/q_mean``;
   - the wall-clock seconds of the training up to the snapshot (measurement excluded) and the mean return of the last
     100 training episodes.

   ``parameter_snapshot`` (``benchmarks.variance``) before and after checks that the measurement changed nothing.

From the repository root::

    python -m benchmarks.critic     # Hopper-v5 and HalfCheetah-v5, all options: writes docs/benchmarks/critic.md, critic.json
    python -m benchmarks.critic --envs Pendulum-v1 --train-steps 2000 --n-steps 200 --learning-starts 400 \\
        --qf-updates-ratio 0.25 --reference-steps 800 --replay-states 1000 --output /tmp/critic   # smoke run
    python -m benchmarks.critic --from-json docs/benchmarks/critic.json   # rewrite critic.md only

critic.json is written after every run, so an interrupted benchmark keeps what it measured. A ``notes`` list in it (a
reading written by hand after the run) is rendered under the Reading of critic.md, also by ``--from-json``.
"""

import argparse
import contextlib
import hashlib
import io
import json
import pickle
import random
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecNormalize
from torch.nn import functional as F

from benchmarks.common import make_env, module_command, rewrite_report
from benchmarks.machine import machine_info, machine_text
from benchmarks.variance import cosine, flatten, freeze, parameter_snapshot
from sb3_qprop import QProp
from sb3_qprop.common.control_variate import control_variate_stats
from sb3_qprop.common.critic import td_target
from sb3_qprop.common.critic_training import target_policy_noise
from sb3_qprop.common.surrogate import off_policy_objective
from sb3_qprop.common.utils import flat_gradient

_TD3_SIZES: dict[str, Any] = {
    "policy_kwargs": {"qf_net_arch": [256, 256], "qf_action_layer": 0},
    "qf_batch_size": 256,
    "qf_learning_rate": 3e-4,
    "tau": 0.005,
}
_TD3_TWIN: dict[str, Any] = {**_TD3_SIZES, "policy_kwargs": {**_TD3_SIZES["policy_kwargs"], "n_critics": 2}}
#: the critic options: QProp keyword arguments on top of SETTINGS
OPTIONS: dict[str, dict[str, Any]] = {
    "paper": {},
    "td3-sizes": _TD3_SIZES,
    "td3-twin": _TD3_TWIN,
    "td3": {**_TD3_TWIN, "target_policy_noise": 0.2, "target_noise_clip": 0.5},
}
#: hyperparams/qprop.yml's MuJoCo settings (n_envs and n_steps are options of the script), with nu = 0
SETTINGS: dict[str, Any] = {
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "cg_damping": 0.1,
    "cg_max_steps": 25,
    "n_value_updates": 20,
    "eta_mode": "conservative",
    "nu": 0.0,
}
#: the DPG columns of the report: key in the results, label
DPG_KINDS = {
    "dpg_batch": "DPG on batch states",
    "dpg_replay": "DPG on replay states",
    "dpg_recent": "DPG on recent replay states",
}


@contextlib.contextmanager
def preserved_random_state() -> Iterator[None]:
    """Restore the global random states of python, numpy and torch on exit."""
    states = random.getstate(), np.random.get_state(), th.get_rng_state()
    try:
        yield
    finally:
        random.setstate(states[0])
        np.random.set_state(states[1])
        th.set_rng_state(states[2])


def frozen_copy(model: QProp, env_id: str, seed: int) -> QProp:
    """
    :return: a copy of ``model`` (saved and loaded) on a fresh env stream seeded with ``seed``, with a copy of its
        VecNormalize statistics, frozen by variance.freeze (``normalize_advantage=False``); the replay buffer is shared
        (the measurement only samples from it)
    """
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    vec_normalize = model.get_vec_normalize_env()
    assert vec_normalize is not None
    statistics: VecNormalize = pickle.loads(pickle.dumps(vec_normalize))  # without its envs (VecNormalize.__getstate__)
    statistics.set_venv(make_env(env_id, seed, n_envs=model.n_envs))
    copy = QProp.load(buffer, env=statistics, device="cpu")
    copy.replay_buffer = model.replay_buffer
    freeze(copy, seed, normalize_advantage=False)
    return copy


def mean_network_mask(model: QProp) -> np.ndarray:
    """:return: a boolean mask over the flattened actor parameters (``variance.flatten`` order): True but for log_std"""
    return np.concatenate([np.full(param.numel(), name != "log_std") for name, param in model.policy.actor_named_parameters()])


def deterministic_gradients(model: QProp, observations: th.Tensor, n_groups: int = 1) -> np.ndarray:
    """
    :return: the DPG grad_theta mean_s Q_w(s, mu_theta(s)) on each of ``n_groups`` equal groups of ``observations``,
        shape (n_groups, n_actor_params), in the order of ``variance.flatten`` (zero for log_std)
    """
    actor_params = [param for _, param in model.policy.actor_named_parameters()]
    return np.stack(
        [
            flat_gradient(off_policy_objective(model.policy, group, 1.0), actor_params).double().numpy()
            for group in observations.tensor_split(n_groups)
        ]
    )


def replay_critic_statistics(model: QProp, n_states: int, n_groups: int) -> tuple[np.ndarray, dict[str, float]]:
    """
    Draw ``n_states`` (rounded down to a multiple of ``n_groups``) transitions from the replay buffer, normalised with the
    frozen VecNormalize statistics.

    :return: the DPG on each group of their states, and the critic's mean Q_w(s, a) and TD loss on them: the MSE to the
        target the option trains on, r + gamma (1 - done) min_i Q_target_i(s', mu(s') [+ smoothing noise])
    """
    assert model.replay_buffer is not None
    data = model.replay_buffer.sample(n_groups * (n_states // n_groups), env=model.get_vec_normalize_env())
    observations, next_observations = data.observations.float(), data.next_observations.float()
    with th.no_grad():
        next_actions = model.policy.mean_actions(next_observations)
        if model.target_policy_noise > 0:
            next_actions = next_actions + target_policy_noise(next_actions, model.critic_settings())
        not_done_discounts = model.gamma * (1.0 - data.dones)
        target_q = td_target(
            model.policy.q_target_networks(), data.rewards, next_observations, next_actions, not_done_discounts
        )
        q_values = model.policy.qf(observations, data.actions.float())
    statistics = {
        "n_states": len(observations),
        "q_mean": q_values.mean().item(),
        "td_loss": F.mse_loss(q_values, target_q).item(),
        "target_mean": target_q.mean().item(),
    }
    return deterministic_gradients(model, observations, n_groups), statistics


def reference_batches(model: QProp, total_steps: int) -> dict[str, Any]:
    """
    ``ceil(total_steps / batch)`` (at least 2) on-policy batches of ``n_envs * n_steps`` steps; on each, the plain GAE
    estimate (``eta_mode="none"``, ``nu=0``), the DPG on its states, corr(A_hat, A_bar), and the means of Q_w(s, a) and
    of the GAE lambda-return.

    :return: the per-batch gradients (n_batches, n_params) and statistics, and the pooled correlation
    """
    batch_steps = model.n_steps * model.n_envs
    n_batches = max(2, -(-total_steps // batch_steps))
    gae, dpg, correlations, q_means, return_means = [], [], [], [], []
    advantages, taylor_advantages = [], []
    for _ in range(n_batches):
        gae.append(flatten(model.estimate_policy_gradient("none", nu=0.0)))
        data = next(model.rollout_buffer.get(batch_size=None))
        dpg.append(deterministic_gradients(model, data.observations)[0])
        taylor = model.policy.taylor_advantage(data.observations, data.actions)
        correlations.append(control_variate_stats(data.advantages, taylor, th.ones_like(taylor)).correlation)
        advantages.append(data.advantages)
        taylor_advantages.append(taylor.detach())
        with th.no_grad():
            q_means.append(model.policy.qf(data.observations, data.actions).mean().item())
        return_means.append(data.returns.mean().item())
    all_advantages, all_taylor = th.cat(advantages), th.cat(taylor_advantages)
    pooled = control_variate_stats(all_advantages, all_taylor, th.ones_like(all_taylor)).correlation
    return {
        "batch_steps": batch_steps,
        "n_batches": n_batches,
        "gae": np.stack(gae),
        "dpg": np.stack(dpg),
        "correlations": np.array(correlations),
        "correlation_pooled": pooled,
        "q_mean": float(np.mean(q_means)),
        "lambda_return_mean": float(np.mean(return_means)),
    }


def cosine_statistics(
    gradients: np.ndarray,
    reference: np.ndarray,
    mask: np.ndarray,
    rng: np.random.Generator,
    n_resamples: int,
    paired: bool,
) -> dict[str, Any]:
    """
    Cosines of the mean of ``gradients`` (n, P) to the mean of ``reference`` (the reference batches, (m, P)).

    :param paired: ``gradients`` row i comes from the same batch as ``reference`` row i (the DPG on batch states, the
        GAE estimate itself): the bootstrap resamples both with the same counts, and the per-row cosines and the
        noise-corrected cosine leave row i out of the reference; otherwise (replay groups) they are independent
    :return: cosine over all parameters and over the mean network (``mask``), their 95% bootstrap intervals, the
        per-row cosines (mean network), the noise-corrected cosine (mean network) and the norm of the mean
    """
    n_rows, n_reference = len(gradients), len(reference)
    mean, reference_mean = gradients.mean(axis=0), reference.mean(axis=0)
    counts = rng.multinomial(n_reference, np.full(n_reference, 1 / n_reference), size=n_resamples) / n_reference
    row_counts = counts if paired else rng.multinomial(n_rows, np.full(n_rows, 1 / n_rows), size=n_resamples) / n_rows
    resampled, resampled_reference = row_counts @ gradients, counts @ reference
    if paired:  # each row against the mean of the other reference rows
        others = (reference.sum(axis=0) - reference) / (n_reference - 1)
        rows = np.array([cosine(g[mask], o[mask]) for g, o in zip(gradients, others, strict=True)])
        cross = float(np.mean([g[mask] @ o[mask] for g, o in zip(gradients, others, strict=True)]))
    else:
        rows = cosine(gradients[:, mask], reference_mean[mask])
        cross = float(mean[mask] @ reference_mean[mask])
    # |E g*|^2 without the noise of the reference: |g*|^2 minus the trace of the covariance of the mean
    true_sq = float(reference_mean[mask] @ reference_mean[mask] - reference[:, mask].var(axis=0, ddof=1).sum() / n_reference)
    norm = float(np.linalg.norm(mean[mask]))
    corrected = cross / (norm * np.sqrt(true_sq)) if true_sq > 0 and norm > 0 else None
    statistics: dict[str, Any] = {}
    for key, columns in (("all", slice(None)), ("mean_net", mask)):
        samples = np.array([cosine(g[columns], r[columns]) for g, r in zip(resampled, resampled_reference, strict=True)])
        statistics[f"cosine_{key}"] = float(cosine(mean[columns], reference_mean[columns]))
        statistics[f"cosine_{key}_ci95"] = [float(q) for q in np.quantile(samples, [0.025, 0.975])]
    return {
        **statistics,
        "row_cosines_mean_net": rows.tolist(),
        "row_cosine_mean": float(rows.mean()),
        "row_cosine_std": float(rows.std(ddof=1)) if n_rows > 1 else 0.0,
        "cosine_mean_net_noise_corrected": corrected,
        "norm_mean_net": norm,
    }


def measure(model: QProp, env_id: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    """:return: the measurements of one snapshot of ``model`` (a frozen copy is measured; see the module docstring)"""
    copy = frozen_copy(model, env_id, seed)
    snapshot = parameter_snapshot(copy)
    batches = reference_batches(copy, args.reference_steps)
    replay_dpg, replay = replay_critic_statistics(copy, args.replay_states, args.replay_groups)
    # as the nu > 0 term draws them: QProp.sample_replay_observations from the newest recent_window transitions
    copy.off_policy_batch_size = args.replay_groups * (args.replay_states // args.replay_groups)
    copy.off_policy_window = args.recent_window
    recent_dpg = deterministic_gradients(copy, copy.sample_replay_observations(), args.replay_groups)
    frozen_check = bool(np.array_equal(snapshot, parameter_snapshot(copy)))

    gae, mask = batches["gae"], mean_network_mask(copy)
    reference = gae.mean(axis=0)
    half = len(gae) // 2
    rng = np.random.default_rng(seed)  # bootstrap resamples
    gradients = {
        "gae_batch": cosine_statistics(gae, gae, mask, rng, args.n_bootstrap, paired=True),
        "dpg_batch": cosine_statistics(batches["dpg"], gae, mask, rng, args.n_bootstrap, paired=True),
        "dpg_replay": cosine_statistics(replay_dpg, gae, mask, rng, args.n_bootstrap, paired=False),
        "dpg_recent": cosine_statistics(recent_dpg, gae, mask, rng, args.n_bootstrap, paired=False),
    }
    logged = model.logger.name_to_value  # the training model's: what its last iteration logged
    return {
        "reference": {
            "batch_steps": batches["batch_steps"],
            "n_batches": batches["n_batches"],
            "steps": batches["batch_steps"] * batches["n_batches"],
            "norm": float(np.linalg.norm(reference)),
            "norm_mean_net": float(np.linalg.norm(reference[mask])),
            "half_split_cosine": float(cosine(gae[:half].mean(axis=0), gae[half:].mean(axis=0))),
        },
        "gradients": gradients,
        "correlation": {
            "pooled": batches["correlation_pooled"],
            "per_batch_mean": float(batches["correlations"].mean()),
            "per_batch_std": float(batches["correlations"].std(ddof=1)),
        },
        "critic": {
            "replay": replay,
            "batch_q_mean": batches["q_mean"],
            "batch_lambda_return_mean": batches["lambda_return_mean"],
            "last_iteration_qf_loss": logged.get("train/qf_loss"),
            "last_iteration_q_mean": logged.get("train/q_mean"),
        },
        "n_qf_updates": copy.n_qf_updates,
        "frozen_check": frozen_check,
    }


class SnapshotCallback(BaseCallback):
    """
    Measure the model (:func:`measure`) at the first iteration end at or after each snapshot step count, without
    changing the training: a frozen copy is measured and the global random states are restored.

    :param snapshots: step counts
    :param env_id: the env of the measurement copies
    :param seed: the measurement seed
    :param args: the script's arguments (the measurement's budgets)
    """

    def __init__(self, snapshots: list[int], env_id: str, seed: int, args: argparse.Namespace):
        super().__init__()
        self.pending = sorted(snapshots)
        self.env_id, self.seed, self.args = env_id, seed, args
        self.results: dict[str, dict[str, Any]] = {}
        self.start = time.perf_counter(), time.process_time()  # wall-clock and CPU seconds of this process
        self.measure_s = [0.0, 0.0]  # measurement time (wall, CPU), not counted as training

    def train_seconds(self) -> tuple[float, float]:
        """:return: wall-clock and CPU seconds since the start, without the measurements"""
        now = time.perf_counter(), time.process_time()
        return now[0] - self.start[0] - self.measure_s[0], now[1] - self.start[1] - self.measure_s[1]

    def _measure_due(self) -> None:
        while self.pending and self.num_timesteps >= self.pending[0]:
            snapshot = self.pending.pop(0)
            start = time.perf_counter(), time.process_time()
            train_s, train_cpu_s = self.train_seconds()
            fingerprint = hashlib.sha256(parameter_snapshot(self.model).tobytes()).hexdigest()[:16]
            returns = [info["r"] for info in self.model.ep_info_buffer or []]
            with preserved_random_state():
                result = measure(self.model, self.env_id, self.seed, self.args)
            measure_s = time.perf_counter() - start[0], time.process_time() - start[1]
            self.measure_s = [total + seconds for total, seconds in zip(self.measure_s, measure_s, strict=True)]
            self.results[str(snapshot)] = {
                "timesteps": self.num_timesteps,
                "train_s": train_s,
                "train_cpu_s": train_cpu_s,
                "train_return_mean": float(np.mean(returns)) if returns else None,
                "train_return_episodes": len(returns),
                "fingerprint": fingerprint,
                **result,
                "measure_s": measure_s[0],
                "measure_cpu_s": measure_s[1],
            }
            print(f"  snapshot {snapshot}: {summary_line(self.results[str(snapshot)])}", flush=True)

    def _on_rollout_start(self) -> None:
        self._measure_due()  # after the previous iteration's train()

    def _on_training_end(self) -> None:
        self._measure_due()

    def _on_step(self) -> bool:
        return True


def summary_line(row: dict[str, Any]) -> str:
    """:return: one line of a snapshot's main numbers, for the log"""
    gradients = row["gradients"]
    return (
        f"{row['timesteps']} steps, train {row['train_s']:.0f} s ({row['train_cpu_s']:.0f} s CPU), "
        f"measure {row['measure_s']:.0f} s, "
        "cos DPG (mean-net) " + ", ".join(f"{key[4:]} {gradients[key]['cosine_mean_net']:.3f}" for key in DPG_KINDS) + ", "
        f"one GAE batch {gradients['gae_batch']['row_cosine_mean']:.3f}, corr {row['correlation']['pooled']:.3f}, "
        f"Q {row['critic']['replay']['q_mean']:.3g}, TD {row['critic']['replay']['td_loss']:.3g}, frozen {row['frozen_check']}"
    )


def option_kwargs(option: str, args: argparse.Namespace) -> dict[str, Any]:
    """:return: the QProp keyword arguments of a critic option (SETTINGS, the script's options, then the option's)"""
    return {
        **SETTINGS,
        "n_steps": args.n_steps,
        "learning_starts": args.learning_starts,
        "qf_updates_ratio": args.qf_updates_ratio,
        **OPTIONS[option],
    }


def train_and_measure(env_id: str, option: str, args: argparse.Namespace) -> dict[str, Any]:
    """Train one option on one env, measuring at the snapshots. :return: its results"""
    set_random_seed(args.seed)
    env = make_env(env_id, args.seed, n_envs=args.n_envs, normalize=True)
    model = QProp("MlpPolicy", env, seed=args.seed, device="cpu", **option_kwargs(option, args))
    callback = SnapshotCallback(args.snapshots, env_id, args.seed + 1, args)
    model.learn(args.train_steps, callback=callback)
    train_s, train_cpu_s = callback.train_seconds()
    return {"train_s": train_s, "train_cpu_s": train_cpu_s, "timesteps": model.num_timesteps, "snapshots": callback.results}


def optional(value: float | None, spec: str = ".3f") -> str:
    """:return: ``value`` formatted, or n/a"""
    return "n/a" if value is None else format(value, spec)


def cosine_cell(row: dict[str, Any]) -> str:
    """:return: 'all / mean-net [CI of mean-net]'"""
    low, high = row["cosine_mean_net_ci95"]
    return f"{row['cosine_all']:.3f} / {row['cosine_mean_net']:.3f} [{low:.2f}, {high:.2f}]"


def snapshot_rows(result: dict, env_id: str) -> list[tuple[str, str, dict[str, Any]]]:
    """:return: (option, snapshot, row) of one env, in the order of the options and the snapshots"""
    by_option = result["results"].get(env_id, {})
    return [
        (option, snapshot, row)
        for option in result["setup"]["options"]
        if option in by_option
        for snapshot, row in by_option[option]["snapshots"].items()
    ]


def env_tables(result: dict, env_id: str) -> list[str]:
    """:return: the two tables of one env"""
    dpg_headers = " | ".join(f"cos {label}: all / mean-net [95% CI]" for label in DPG_KINDS.values())
    lines = [
        f"### {env_id}",
        "",
        f"| option | steps | train s: wall (CPU) | train return | {dpg_headers} | cos one GAE batch (LOO) | "
        "corr(A_hat, A_bar) | Q mean | TD loss |",
        "|---|---|---|---|" + "---|" * len(DPG_KINDS) + "---|---|---|---|",
    ]
    for option, _, row in snapshot_rows(result, env_id):
        gradients, critic = row["gradients"], row["critic"]["replay"]
        cells = " | ".join(cosine_cell(gradients[key]) for key in DPG_KINDS)
        lines.append(
            f"| {option} | {row['timesteps']} | {row['train_s']:.0f} ({row['train_cpu_s']:.0f}) | "
            f"{optional(row['train_return_mean'], '.0f')} | "
            f"{cells} | {gradients['gae_batch']['row_cosine_mean']:.3f} ± {gradients['gae_batch']['row_cosine_std']:.3f} | "
            f"{row['correlation']['pooled']:.3f} | {critic['q_mean']:.3g} | {critic['td_loss']:.3g} |"
        )
    lines += [
        "",
        "| option | steps | reference: steps, half-split cos | per-batch / per-group cos: "
        + " / ".join(DPG_KINDS.values())
        + " | noise-corrected cos: "
        + " / ".join(DPG_KINDS.values())
        + " / g* itself | per-batch corr | Q(s, a) / lambda-return on batches | last iteration qf_loss, q_mean | "
        "critic updates | frozen |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for option, _, row in snapshot_rows(result, env_id):
        gradients, critic, reference = row["gradients"], row["critic"], row["reference"]
        spread = " / ".join(
            f"{gradients[key]['row_cosine_mean']:.3f} ± {gradients[key]['row_cosine_std']:.3f}" for key in DPG_KINDS
        )
        corrected = " / ".join(
            optional(gradients[key]["cosine_mean_net_noise_corrected"]) for key in [*DPG_KINDS, "gae_batch"]
        )
        lines.append(
            f"| {option} | {row['timesteps']} | {reference['steps']}, {reference['half_split_cosine']:.3f} | {spread} | "
            f"{corrected} | {row['correlation']['per_batch_mean']:.3f} ± {row['correlation']['per_batch_std']:.3f} | "
            f"{critic['batch_q_mean']:.3g} / {critic['batch_lambda_return_mean']:.3g} | "
            f"{optional(critic['last_iteration_qf_loss'], '.3g')}, {optional(critic['last_iteration_q_mean'], '.3g')} | "
            f"{row['n_qf_updates']} | {row['frozen_check']} |"
        )
    return [*lines, ""]


def reading(result: dict) -> list[str]:
    """:return: a short reading of the results, derived from the numbers (so that it says what they say)"""
    lines = []
    for env_id in result["setup"]["envs"]:
        last = {option: row for option, _, row in snapshot_rows(result, env_id)}  # the last snapshot of each option
        if not last:
            continue
        for key, label in DPG_KINDS.items():
            ranked = sorted(last, key=lambda option: last[option]["gradients"][key]["cosine_mean_net"], reverse=True)
            text = ", ".join(
                f"{option} {last[option]['gradients'][key]['cosine_mean_net']:.3f} "
                f"[{last[option]['gradients'][key]['cosine_mean_net_ci95'][0]:.2f}, "
                f"{last[option]['gradients'][key]['cosine_mean_net_ci95'][1]:.2f}]"
                for option in ranked
            )
            lines.append(f"- {env_id}, last snapshot, cosine of the {label} to g* (mean network): {text}.")
        one_batch = ", ".join(
            f"{option} {row['gradients']['gae_batch']['row_cosine_mean']:.3f}" for option, row in last.items()
        )
        halves = ", ".join(f"{option} {row['reference']['half_split_cosine']:.3f}" for option, row in last.items())
        own = ", ".join(
            f"{option} {optional(row['gradients']['gae_batch']['cosine_mean_net_noise_corrected'])}"
            for option, row in last.items()
        )
        lines.append(
            f"- {env_id}: for scale, one training batch's own GAE estimate has a leave-one-out cosine of {one_batch} to "
            f"the other batches' mean; the two halves of the reference have a cosine of {halves}, and the estimated "
            f"cosine of g* to the true gradient is {own}: the reference is itself noisy, which bounds every cosine "
            "below 1 (the noise-corrected columns estimate the cosines to the true gradient; they are themselves noisy "
            "and can leave [-1, 1])."
        )
        correlations = [row["correlation"]["pooled"] for row in last.values()]
        times = {option: row["train_cpu_s"] for option, row in last.items()}
        base = times.get("paper")
        time_text = ", ".join(
            f"{option} {seconds:.0f} s" + (f" ({seconds / base:.1f} x paper)" if base else "")
            for option, seconds in times.items()
        )
        lines.append(
            f"- {env_id}: corr(A_hat, A_bar) on the reference batches between {min(correlations):.3f} and "
            f"{max(correlations):.3f} across the options; CPU seconds of training up to the last snapshot: {time_text}."
        )
    lines.append(
        "- One seed, one training run per option and env: the runs differ in their critic and, through the control "
        "variate, in their policy, so each row measures a different policy at the snapshot. Read differences as "
        "differences of these runs, not of the options in general."
    )
    if result.get("notes"):  # a reading written by hand after the run, kept in the json so that --from-json keeps it
        lines += ["", *result["notes"]]
    return lines


def to_markdown(result: dict) -> str:
    """:return: critic.md"""
    info, setup = result["machine"], result["setup"]
    option_text = "; ".join(f"`{name}`: {setup['options'][name] or 'QProp defaults'}" for name in setup["options"])
    lines = [
        "# What the critic gives the policy: the DPG of Q_w against the on-policy gradient",
        "",
        f"Command (from the repository root): `{result['command']}`",
        "",
        f"- Envs: {', '.join(setup['envs'])}; VecNormalize of observations and rewards (frozen copy at each snapshot)",
        f"- Training: QProp, seed {setup['seed']}, {setup['train_steps']} steps, {setup['n_envs']} envs x n_steps "
        f"{setup['n_steps']}, learning_starts {setup['learning_starts']}, qf_updates_ratio {setup['qf_updates_ratio']}, "
        f"{setup['settings']}; snapshots at {setup['snapshots']} (the first iteration end at or after each)",
        f"- Critic options: {option_text}",
        f"- Reference g*: about {setup['reference_steps']} on-policy steps (whole batches of the training size) of the "
        "plain GAE estimator (`estimate_policy_gradient(eta_mode='none', nu=0.0)`, normalize_advantage False); "
        f"measurement seed {setup['measurement_seed']}",
        f"- DPG = E[grad_a Q_w(s, a)|a=mu(s) grad mu(s)] on the reference batches' states and on "
        f"{setup['replay_states']} replay states ({setup['replay_groups']} groups)",
        f"- Wall time: {result['wall_s']:.0f} s"
        + ("" if result["complete"] else " so far: **incomplete**, the runs not listed below were not (yet) measured"),
        f"- Machine: {machine_text(info)}",
        "",
        "Cosines are to the reference g*, over all actor parameters / over the mean network only (the DPG has no "
        f"log_std component), with the 95% bootstrap interval of the mean-network cosine ({setup['n_bootstrap']} "
        "resamples of the reference batches, paired with the batch DPG; the replay groups resampled independently; a "
        "percentile interval: a resampled reference is noisier than the reference itself, so the resampled cosines are "
        "biased low and the interval can sit below the point estimate where the reference is noisy, read it as a "
        "spread and the noise-corrected columns for the bias). cos"
        " one GAE batch (LOO): one reference batch's own GAE estimate against the mean of the other batches (mean ± std"
        " over batches, mean network), what one training batch gives without the critic. corr(A_hat, A_bar): pooled "
        "over the reference batches. Q mean and TD loss: Q_w(s, a) and the MSE to the option's own target on the replay"
        " transitions, in VecNormalize's reward scale. train s: wall-clock seconds of training up to the snapshot "
        "(measurement excluded) and, in brackets, the CPU seconds of the process in that time (a cost measure that the "
        "other jobs on a shared machine do not inflate); train return: mean of the last 100 training episodes "
        "(stochastic policy, raw reward). Second table: the reference's size and the cosine between its halves, the "
        "per-batch (per-group) spread of the DPG cosines, cosines corrected for the reference's noise, corr per batch, "
        "the mean Q_w(s, a) and GAE lambda-return on the reference batches (an overestimation hint, not a measure: the "
        "lambda-return bootstraps from V_phi), the last training iteration's logged critic loss and Q, and whether the "
        "measurement left every parameter and statistic unchanged.",
        "",
    ]
    for env_id in setup["envs"]:
        lines += env_tables(result, env_id)
    lines += ["## Reading", "", *reading(result), ""]
    return "\n".join(lines)


def write_report(result: dict, output: Path, echo: bool = True) -> None:
    """Write critic.md of ``result`` into ``output`` (and print it with ``echo``)."""
    markdown = to_markdown(result)
    (output / "critic.md").write_text(markdown)
    if echo:
        print(markdown)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["Hopper-v5", "HalfCheetah-v5"], help="environment ids")
    parser.add_argument("--options", nargs="+", choices=list(OPTIONS), default=list(OPTIONS), help="critic options")
    parser.add_argument("--train-steps", type=int, default=60_000, help="env steps of QProp training")
    parser.add_argument(
        "--snapshots", type=int, nargs="+", default=None, help="step counts to measure at (default: --train-steps)"
    )
    parser.add_argument("--n-envs", type=int, default=2, help="training envs (the YAML's n_envs)")
    parser.add_argument("--n-steps", type=int, default=1024, help="QProp n_steps per env (the YAML's n_steps)")
    parser.add_argument("--learning-starts", type=int, default=10_000, help="QProp learning_starts (the YAML's)")
    parser.add_argument("--qf-updates-ratio", type=float, default=1.0, help="critic steps per env step (the YAML's 1.0)")
    parser.add_argument("--seed", type=int, default=0, help="training seed; the measurement uses seed + 1")
    parser.add_argument("--reference-steps", type=int, default=20_000, help="on-policy steps of the reference gradient")
    parser.add_argument("--replay-states", type=int, default=20_000, help="replay states of the DPG on replay states")
    parser.add_argument(
        "--recent-window",
        type=int,
        default=10_000,
        help="the DPG on recent replay states draws from this many newest transitions",
    )
    parser.add_argument("--replay-groups", type=int, default=10, help="groups of replay states (per-group spread, bootstrap)")
    parser.add_argument("--n-bootstrap", type=int, default=1000, help="bootstrap resamples for the cosine intervals")
    parser.add_argument("--output", type=Path, default=Path("docs/benchmarks"), help="folder for critic.md and critic.json")
    parser.add_argument(
        "--from-json", type=Path, default=None, help="measure nothing: rewrite critic.md in --output from this critic.json"
    )
    args = parser.parse_args(argv)
    args.snapshots = sorted(set(args.snapshots or [args.train_steps]))
    if not all(0 < snapshot <= args.train_steps for snapshot in args.snapshots):
        parser.error("--snapshots must be in (0, --train-steps]")
    if args.replay_groups < 2 or args.replay_states < args.replay_groups:
        parser.error("--replay-groups must be at least 2 and at most --replay-states")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.from_json is not None:
        rewrite_report(args.from_json, args.output, write_report)
        return
    th.set_num_threads(1)
    start = time.perf_counter()
    results: dict[str, dict[str, Any]] = {env_id: {} for env_id in args.envs}
    command = module_command("benchmarks.critic", sys.argv[1:] if argv is None else argv)
    result = {
        "command": command,
        "complete": False,
        "setup": {
            "envs": args.envs,
            "options": {option: OPTIONS[option] for option in OPTIONS if option in args.options},  # report order
            "settings": SETTINGS,
            "train_steps": args.train_steps,
            "snapshots": args.snapshots,
            "n_envs": args.n_envs,
            "n_steps": args.n_steps,
            "learning_starts": args.learning_starts,
            "qf_updates_ratio": args.qf_updates_ratio,
            "seed": args.seed,
            "measurement_seed": args.seed + 1,
            "reference_steps": args.reference_steps,
            "replay_states": args.replay_states,
            "recent_window": args.recent_window,
            "replay_groups": args.replay_groups,
            "n_bootstrap": args.n_bootstrap,
        },
        "results": results,
        "wall_s": 0.0,
        "machine": machine_info(),
    }
    args.output.mkdir(parents=True, exist_ok=True)
    # option by option, in the order given: an interrupted benchmark has every env of the first options
    for option in args.options:
        for env_id in args.envs:
            print(f"{env_id} {option}", flush=True)
            results[env_id][option] = train_and_measure(env_id, option, args)
            # after every run, so that an interrupted benchmark keeps what it measured (see --from-json)
            result["complete"] = env_id == args.envs[-1] and option == args.options[-1]
            result["wall_s"] = time.perf_counter() - start
            (args.output / "critic.json").write_text(json.dumps(result, indent=2))
            write_report(result, args.output, echo=result["complete"])
    frozen = [
        row["frozen_check"]
        for by_option in results.values()
        for run in by_option.values()
        for row in run["snapshots"].values()
    ]
    if not all(frozen):
        raise RuntimeError("A measurement changed a parameter or a VecNormalize statistic: the copy was not frozen")


if __name__ == "__main__":
    main()
