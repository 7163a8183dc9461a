"""
Speed benchmark, all measured in one run on one machine, reported as ratios (timings on shared machines are noisy).

1. Critic gradient updates per second: QProp's critic training (``QProp._train_critic``) next to a straightforward
   SB3-style critic update, as SB3's ``TD3.train`` does with one critic: ``ReplayBuffer.sample``, target from the target
   critic at the policy mean, MSE, ``torch.optim.Adam`` step, ``polyak_update``, one update per call. Same network
   (QProp's default [100, 100] ReLU critic), same minibatch size, same replay buffer.
2. Environment steps per second of QProp, sb3-contrib TRPO and SB3 PPO with the same ``n_steps`` and ``n_envs``.

The measurements are interleaved (A B A B ...) and the median of the per-round ratios is reported.

    python benchmarks/speed.py                       # Hopper-v5, writes docs/benchmarks/speed.md and speed.json
    python benchmarks/speed.py --rounds 1 --critic-updates 200 --env-steps 2000 --output /tmp/speed   # smoke run
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch as th
from machine import machine_info
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.utils import polyak_update
from torch.nn import functional as F

from sb3_qprop import QProp


def sb3_style_critic_update(model: QProp, qf_optimizer: th.optim.Optimizer) -> None:
    """One critic update the way SB3's TD3.train does it (one critic, policy mean as target action)."""
    replay_data = model.replay_buffer.sample(model.qf_batch_size, env=model._vec_normalize_env)
    with th.no_grad():
        next_actions = model.policy.mean_actions(replay_data.next_observations.float())
        next_q = model.policy.qf_target(replay_data.next_observations, next_actions)
        target_q = replay_data.rewards.flatten() + (1 - replay_data.dones.flatten()) * model.gamma * next_q
    current_q = model.policy.qf(replay_data.observations, replay_data.actions)
    loss = F.mse_loss(current_q, target_q)
    qf_optimizer.zero_grad()
    loss.backward()
    qf_optimizer.step()
    polyak_update(model.policy.qf.parameters(), model.policy.qf_target.parameters(), model.tau)


def bench_critic(env_id: str, updates: int, rounds: int, batch_size: int) -> dict:
    model = QProp("MlpPolicy", env_id, n_steps=2000, learning_starts=2000, qf_batch_size=batch_size, seed=0)
    model.qf_updates_ratio = 0.0  # fill the replay buffer without training the critic
    model.learn(4000)
    baseline_optimizer = th.optim.Adam(model.policy.qf.parameters(), lr=model.qf_learning_rate)  # SB3's default Adam
    rates: dict[str, list[float]] = {"sb3_style": [], "qprop_autograd": [], "qprop": []}

    def qprop_critic(fused: bool) -> None:
        model.fused_critic = fused
        model._train_critic(updates)

    paths = {
        "sb3_style": lambda: [sb3_style_critic_update(model, baseline_optimizer) for _ in range(updates)],
        "qprop_autograd": lambda: qprop_critic(fused=False),
        "qprop": lambda: qprop_critic(fused=True),
    }
    for _ in range(rounds + 1):  # the first round warms up
        for name, path in paths.items():
            start = time.perf_counter()
            path()
            rates[name].append(updates / (time.perf_counter() - start))
    rates = {name: values[1:] for name, values in rates.items()}
    return {
        "updates_per_round": updates,
        "batch_size": batch_size,
        "qf_net_arch": model.policy.qf_net_arch,
        "updates_per_s": {k: statistics.median(v) for k, v in rates.items()},
        "ratio_over_sb3_style": {
            name: statistics.median([r / b for r, b in zip(rates[name], rates["sb3_style"], strict=True)])
            for name in ("qprop_autograd", "qprop")
        },
        "rates": rates,
    }


def make_algo(name: str, env_id: str, n_steps: int, qf_updates_ratio: float):
    if name.startswith("qprop"):
        return QProp(
            "MlpPolicy",
            env_id,
            n_steps=n_steps,
            learning_starts=n_steps,
            qf_updates_ratio=qf_updates_ratio,
            fused_critic=name == "qprop",
            seed=0,
        )
    if name == "trpo":
        return TRPO("MlpPolicy", env_id, n_steps=n_steps, batch_size=n_steps // 8, seed=0)
    return PPO("MlpPolicy", env_id, n_steps=n_steps, batch_size=64, seed=0)


def time_critic_training(model: QProp, totals: list[float]) -> None:
    """Make ``model._train_critic`` add its wall-clock time to ``totals[0]``."""
    train_critic = model._train_critic

    def timed(gradient_steps: int) -> tuple[float, float]:
        start = time.perf_counter()
        result = train_critic(gradient_steps)
        totals[0] += time.perf_counter() - start
        return result

    model._train_critic = timed  # type: ignore[method-assign]


def bench_env_steps(env_id: str, steps: int, rounds: int, n_steps: int, qf_updates_ratio: float) -> dict:
    algos = ["trpo", "qprop", "qprop_autograd", "ppo"]
    models = {name: make_algo(name, env_id, n_steps, qf_updates_ratio) for name in algos}
    for model in models.values():  # warm up (and fill QProp's replay buffer past learning_starts)
        model.learn(n_steps, reset_num_timesteps=False)
    critic_seconds = [0.0]
    time_critic_training(models["qprop"], critic_seconds)
    rates: dict[str, list[float]] = {name: [] for name in algos}
    critic_shares = []
    for _ in range(rounds):
        for name, model in models.items():
            critic_seconds[0] = 0.0
            start = time.perf_counter()
            model.learn(steps, reset_num_timesteps=False)
            elapsed = time.perf_counter() - start
            rates[name].append(steps / elapsed)
            if name == "qprop":
                critic_shares.append(critic_seconds[0] / elapsed)
    ratios = {
        name: statistics.median([r / t for r, t in zip(rates[name], rates["trpo"], strict=True)])
        for name in ("qprop", "qprop_autograd", "ppo")
    }
    return {
        "env": env_id,
        "n_steps": n_steps,
        "n_envs": 1,
        "steps_per_round": steps,
        "qprop_qf_updates_ratio": qf_updates_ratio,
        "steps_per_s": {k: statistics.median(v) for k, v in rates.items()},
        "ratio_over_trpo": ratios,
        "qprop_critic_share": statistics.median(critic_shares),
        "rates": rates,
    }


def to_markdown(result: dict, command: str) -> str:
    critic, env = result["critic"], result["env_steps"]
    rate, ratio = critic["updates_per_s"], critic["ratio_over_sb3_style"]
    info = result["machine"]
    lines = [
        "# Speed benchmark",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {info['cpu']}, {info['platform']}, torch {info['torch']} ({info['torch_threads']} thread), "
        f"SB3 {info['stable_baselines3']}, sb3-contrib {info['sb3_contrib']}, gymnasium {info['gymnasium']}, "
        f"mujoco {info['mujoco']}. Medians over {result['rounds']} interleaved rounds.",
        "",
        f"## Critic updates per second ({critic['qf_net_arch']} ReLU critic, minibatch {critic['batch_size']})",
        "",
        "| critic update | updates/s | ratio |",
        "|---|---|---|",
        f"| SB3-style: ReplayBuffer.sample, forward, MSE, Adam, polyak_update | {rate['sb3_style']:.0f} | 1.00 |",
        f"| QProp, `fused_critic=False`: chunked sampling, autograd, fused torch Adam, foreach lerp "
        f"| {rate['qprop_autograd']:.0f} | {ratio['qprop_autograd']:.2f} |",
        f"| QProp (default): chunked sampling, FusedCriticTrainer | {rate['qprop']:.0f} | {ratio['qprop']:.2f} |",
        "",
        f"## Environment steps per second ({env['env']}, n_steps={env['n_steps']}, n_envs=1)",
        "",
        f"QProp with the paper's critic settings: {env['qprop_qf_updates_ratio']} critic update per env step, minibatch 64.",
        "",
        "| algorithm | env steps/s | ratio to TRPO |",
        "|---|---|---|",
        f"| sb3-contrib TRPO | {env['steps_per_s']['trpo']:.0f} | 1.00 |",
        f"| QProp | {env['steps_per_s']['qprop']:.0f} | {env['ratio_over_trpo']['qprop']:.2f} |",
        f"| QProp, `fused_critic=False` | {env['steps_per_s']['qprop_autograd']:.0f} "
        f"| {env['ratio_over_trpo']['qprop_autograd']:.2f} |",
        f"| SB3 PPO | {env['steps_per_s']['ppo']:.0f} | {env['ratio_over_trpo']['ppo']:.2f} |",
        "",
        f"Critic training (`_train_critic`) took {100 * env['qprop_critic_share']:.0f}% of QProp's wall-clock time.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--critic-updates", type=int, default=2000, help="critic updates per round and path")
    parser.add_argument("--qf-batch-size", type=int, default=64)
    parser.add_argument("--env-steps", type=int, default=10_000, help="env steps per round and algorithm")
    parser.add_argument("--n-steps", type=int, default=1000)
    parser.add_argument("--qf-updates-ratio", type=float, default=1.0)
    parser.add_argument("--output", type=Path, default=Path("docs/benchmarks"))
    args = parser.parse_args()
    th.set_num_threads(1)
    np.random.seed(0)

    result = {
        "rounds": args.rounds,
        "critic": bench_critic(args.env, args.critic_updates, args.rounds, args.qf_batch_size),
        "env_steps": bench_env_steps(args.env, args.env_steps, args.rounds, args.n_steps, args.qf_updates_ratio),
        "machine": machine_info(),
    }
    command = "python benchmarks/speed.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "output"
    )
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "speed.json").write_text(json.dumps(result, indent=2))
    markdown = to_markdown(result, command)
    (args.output / "speed.md").write_text(markdown)
    print(markdown)


if __name__ == "__main__":
    main()
