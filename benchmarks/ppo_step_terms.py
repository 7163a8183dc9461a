"""
What each term of QProp-PPO's loss does to the policy in one PPO step (``policy_update="ppo"``).

PPO's clipping bounds the likelihood-ratio term only; the analytic term c eta Q_w(s, mu_theta(s)) has no ratio and is
not clipped (docs/qprop.md). This script measures, from one trained model and one batch, how far one iteration's PPO
step (all its epochs and minibatches) moves the policy on the batch states with

- **both** terms (the step as it trains),
- the **ratio** term only (the analytic term's eta set to 0 in every minibatch; the learning signal l = A_hat - eta
  A_bar unchanged),
- the **analytic** term only (l set to 0),
- both terms with the analytic term dropped where PPO clips the ratio term (**both, clip analytic**: the step of
  ``ppo_clip_analytic=True``, whichever the model was trained with),

each from the same parameters, optimizer states and random numbers (so the same minibatch order), with the critic
frozen (no critic round: the step of one iteration on a given Q_w). Reported per case: the mean over the batch states
of |mu_new - mu_old| (action units), the mean KL(pi_old || pi_new), and the cosine of the shift of mu (all states
flattened) to the shift of "both". V_phi moves as in the step (PPO's combined loss).

From the repository root, on the model and VecNormalize statistics that a zoo run saved, e.g. a run of the PPO-update
grid (docs/benchmarks/ppo_update.md)::

    RUN=benchmarks/results/ppo_update/runs/qprop-ppo_HalfCheetah-v5_s0
    python -m benchmarks.ppo_step_terms --model $RUN/qprop-ppo/HalfCheetah-v5_1 --env HalfCheetah-v5

(``--model`` is the folder with ``<env>.zip`` and ``<env>/vecnormalize.pkl``, rl-zoo3's layout.)
"""

import argparse
import copy
import dataclasses
import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_qprop import QProp
from sb3_qprop.common.surrogate import Surrogate

#: The cases: which terms of the loss the step keeps.
CASES = ("both", "ratio only", "analytic only", "both, clip analytic")


@contextmanager
def terms(case: str) -> Iterator[None]:
    """Within the block, every minibatch surrogate keeps only the terms of ``case`` (of :data:`CASES`)."""
    of_batch = Surrogate.of_batch.__func__  # type: ignore[attr-defined]

    def patched(cls: type[Surrogate], *args: Any, **kwargs: Any) -> Surrogate:
        s = of_batch(cls, *args, **kwargs)
        if case == "ratio only":
            return dataclasses.replace(s, eta=th.zeros_like(s.eta))
        if case == "analytic only":
            return dataclasses.replace(s, signal=th.zeros_like(s.signal))
        if case == "both, clip analytic":
            return dataclasses.replace(s, clip_analytic=True)
        return s

    Surrogate.of_batch = classmethod(patched)  # type: ignore[method-assign, assignment]
    try:
        yield
    finally:
        Surrogate.of_batch = classmethod(of_batch)  # type: ignore[method-assign, assignment]


def step_terms(model: QProp, seed: int = 0) -> dict[str, dict[str, float]]:
    """
    :param model: a QProp with ``policy_update="ppo"``, its rollout buffer holding a collected batch
    :return: per case of :data:`CASES`, the mean |d mu|, the mean KL and the cosine of d mu to that of "both"; the
        model is left as it was
    """
    if model.policy_update != "ppo":
        raise ValueError(f"policy_update must be 'ppo', got {model.policy_update!r}")
    buffer = model.rollout_buffer
    observations = th.as_tensor(buffer.observations.reshape(buffer.buffer_size * buffer.n_envs, -1), device=model.device)
    # policy (actor, V_phi, critic and its target), the three optimizers, the counters: each case starts from them
    optimizers = (model.actor_optimizer, model.policy.optimizer, model.qf_optimizer)
    policy_state = copy.deepcopy(model.policy.state_dict())
    optimizer_states = [copy.deepcopy(optimizer.state_dict()) for optimizer in optimizers]
    counters = (model._n_qf_updates, model._n_updates)
    rollout_buffer = copy.deepcopy(model.rollout_buffer)

    def restore() -> None:
        model.rollout_buffer = copy.deepcopy(rollout_buffer)
        model.policy.load_state_dict(policy_state)
        for optimizer, state in zip(optimizers, optimizer_states, strict=True):
            optimizer.load_state_dict(copy.deepcopy(state))  # a copy: the optimizer adopts the tensors it is given
        model._n_qf_updates, model._n_updates = counters

    def normal() -> th.distributions.Normal:
        with th.no_grad():
            distribution = model.policy.get_distribution(observations).distribution  # type: ignore[attr-defined]
            return th.distributions.Normal(distribution.mean.clone(), distribution.stddev.clone())

    before = normal()
    shifts, report = {}, {}
    qf_updates_ratio, model.qf_updates_ratio = model.qf_updates_ratio, 0.0  # the critic frozen: no critic round
    try:
        for case in CASES:
            restore()
            np.random.seed(seed)
            th.manual_seed(seed)
            with terms(case):
                model.train()
            after = normal()
            shifts[case] = after.mean - before.mean
            kl = th.distributions.kl_divergence(before, after).sum(-1).mean().item()
            report[case] = {"mean_abs_shift": shifts[case].norm(dim=-1).mean().item(), "kl": kl}
    finally:
        model.qf_updates_ratio = qf_updates_ratio
        restore()
    for case in CASES:
        cosine = th.nn.functional.cosine_similarity(shifts[case].flatten(), shifts["both"].flatten(), dim=0)
        report[case]["cosine_to_both"] = cosine.item()
    return report


def collect_batch(model: QProp, seed: int) -> None:
    """Collect one batch of ``n_steps`` into the model's rollout buffer (as ``learn`` does before ``train``)."""
    model.set_random_seed(seed)
    _, callback = model._setup_learn(10 * model.n_steps, None, reset_num_timesteps=False)
    callback.on_training_start(locals(), globals())
    model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=model.n_steps)  # type: ignore[arg-type]


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True, help="rl-zoo3's run folder (<env>.zip, <env>/vecnormalize.pkl)")
    parser.add_argument("--env", required=True, help="the env id")
    parser.add_argument("--seed", type=int, default=0, help="seed of the batch's env and of the step's minibatch order")
    parser.add_argument("--json", type=Path, help="also write the report there")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    env = make_vec_env(args.env, n_envs=1, seed=args.seed)
    stats = args.model / args.env / "vecnormalize.pkl"
    if stats.is_file():
        env = VecNormalize.load(str(stats), env)
    model = QProp.load(args.model / f"{args.env}.zip", env=env, device="cpu")
    collect_batch(model, args.seed)
    report = step_terms(model, args.seed)
    print(f"{args.env}: one PPO step ({model.n_epochs} epochs, minibatches of {model.batch_size}, {model.n_steps} steps)")
    for case, row in report.items():
        print(
            f"{case:20s} mean |d mu| {row['mean_abs_shift']:.4f}  KL {row['kl']:.4f}  "
            f"cos(d mu, both's) {row['cosine_to_both']:.3f}"
        )
    if args.json:
        args.json.write_text(json.dumps({"env": args.env, "model": str(args.model), "cases": report}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
