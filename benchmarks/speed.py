"""
Speed benchmark, all measured in one run on one machine, reported as ratios (timings on shared machines are noisy).

1. Critic gradient updates per second: QProp's critic training (``QProp.train_critic``) next to a straightforward
   SB3-style critic update, as SB3's ``TD3.train`` does with one critic: ``ReplayBuffer.sample``, target from the target
   critic at the policy mean, MSE, ``torch.optim.Adam`` step, ``polyak_update``, one update per call. Same network
   (QProp's default [100, 100] ReLU critic), same minibatch size, same replay buffer.
2. Environment steps per second of QProp, sb3-contrib TRPO and SB3 PPO with the same ``n_steps`` and ``n_envs``.
3. With ``--async-critic``: ``QProp(async_critic=True)`` next to QProp and TRPO (the rows of ``--async-rows``; also
   with TRPO's network sizes, or with SB3's rollout forward instead of QPropPolicy's), for each vec-env configuration of
   ``--async-configs`` (DummyVecEnv or SubprocVecEnv, and the number of envs; every algorithm of a configuration gets
   the same), with the critic's share of QProp's wall-clock (synchronous: the seconds of its critic rounds,
   ``QProp.critic_round_stats``; asynchronous: time the policy step waited for the critic process, and the critic
   process's own time), the critic process's start-up
   per start method, and the per-round spread. Each round is one ``learn()`` call of ``--env-steps`` steps, so the
   asynchronous side pays its per-call costs in every round: the start of the critic process (overlapped with the
   first batch) and the last round of the call (which ends before ``learn()`` returns); both are reported.
4. With ``--contention``: the ceiling of (3) on this machine. TRPO's env steps per second alone, and while a second
   process (forked: Linux only) runs QProp's critic updates on another core (not pinned), busy ``--contention-duty``
   of the wall-clock, for each configuration of ``--async-configs``. QProp with ``async_critic`` does at least
   TRPO's work in its main process (the same collection, value fit and trust-region step, plus its own terms) while
   its critic process runs, so it cannot run faster than TRPO does beside the busy critic: that ratio bounds (3)
   from above.

The measurements are interleaved (A B A B ...) and the median of the per-round ratios is reported. The load average
at the start and the end is recorded: ratios measured on a loaded machine are not comparable with idle ones.

From the repository root::

    python -m benchmarks.speed                       # Hopper-v5, writes docs/benchmarks/speed.md and speed.json
    python -m benchmarks.speed --rounds 1 --critic-updates 200 --env-steps 2000 --output /tmp/speed   # smoke run
    python -m benchmarks.speed --async-critic --only-async --env-steps 20000 --rounds 5   # async_critic, idle machine
    python -m benchmarks.speed --contention --only-async --async-configs dummy:2 --env-steps 20000   # its ceiling
"""

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import statistics
import time
from collections.abc import Iterator
from multiprocessing.synchronize import Event
from pathlib import Path

import numpy as np
import torch as th
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
from torch.nn import functional as F

from benchmarks.common import make_env, module_command
from benchmarks.machine import machine_info, machine_text
from sb3_qprop import QProp, QPropPolicy
from sb3_qprop.common.async_critic import START_METHODS, CriticProcess


def sb3_style_critic_update(model: QProp, qf_optimizer: th.optim.Optimizer) -> None:
    """One critic update the way SB3's TD3.train does it (one critic, policy mean as target action)."""
    replay_data = model.replay_buffer.sample(model.qf_batch_size, env=model.get_vec_normalize_env())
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


def filled_critic_model(env_id: str, batch_size: int, device: str = "auto") -> QProp:
    """:return: a QProp whose replay buffer holds 4000 transitions and whose critic is untrained, for critic updates"""
    model = QProp("MlpPolicy", env_id, n_steps=2000, learning_starts=2000, qf_batch_size=batch_size, device=device, seed=0)
    model.qf_updates_ratio = 0.0  # fill the replay buffer without training the critic
    model.learn(4000)
    return model


def bench_critic(env_id: str, updates: int, rounds: int, batch_size: int) -> dict:
    model = filled_critic_model(env_id, batch_size)
    baseline_optimizer = th.optim.Adam(model.policy.qf.parameters(), lr=model.qf_learning_rate)  # SB3's default Adam
    rates: dict[str, list[float]] = {"sb3_style": [], "qprop_autograd": [], "qprop": []}

    def qprop_critic(fused: bool) -> None:
        model.fused_critic = fused
        model.train_critic(updates)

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


def reset_round_stats(model: QProp) -> None:
    """Zero ``model.critic_round_stats`` (the critic rounds and their seconds, where they ran)."""
    model.critic_round_stats.update(rounds=0, wait_seconds=0.0, round_seconds=0.0, startup_seconds=None)


def bench_env_steps(env_id: str, steps: int, rounds: int, n_steps: int, qf_updates_ratio: float) -> dict:
    algos = ["trpo", "qprop", "qprop_autograd", "ppo"]
    models = {name: make_algo(name, env_id, n_steps, qf_updates_ratio) for name in algos}
    for model in models.values():  # warm up (and fill QProp's replay buffer past learning_starts)
        model.learn(n_steps, reset_num_timesteps=False)
    rates: dict[str, list[float]] = {name: [] for name in algos}
    critic_shares = []
    for _ in range(rounds):
        for name, model in models.items():
            if name == "qprop":
                reset_round_stats(model)
            start = time.perf_counter()
            model.learn(steps, reset_num_timesteps=False)
            elapsed = time.perf_counter() - start
            rates[name].append(steps / elapsed)
            if name == "qprop":
                critic_shares.append(model.critic_round_stats["round_seconds"] / elapsed)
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


VEC_ENVS = {"dummy": DummyVecEnv, "subproc": SubprocVecEnv}
#: the rows of the async measurement beside TRPO (``--async-rows``), with their labels
ASYNC_ROWS = {
    "qprop": "QProp",
    "qprop_async": "QProp, `async_critic=True`",
    "qprop_async_small": "QProp, `async_critic=True`, TRPO's networks (64-64)",
    "qprop_async_sb3_forward": "QProp, `async_critic=True`, SB3's rollout forward",
}
#: TRPO's network sizes (SB3's ActorCriticPolicy default for MLPs), for the ``qprop_async_small`` row
TRPO_NET_ARCH = dict(pi=[64, 64], vf=[64, 64])


class SB3ForwardPolicy(QPropPolicy):
    """QProp's policy with SB3's ``ActorCriticPolicy.forward`` (a ``Normal`` per step), for ``qprop_async_sb3_forward``."""

    forward = ActorCriticPolicy.forward


def parse_config(config: str) -> tuple[str, int]:
    """:return: (vec env, n_envs) of a configuration written ``dummy:1`` or ``subproc:2``"""
    vec_env, _, n_envs = config.partition(":")
    if vec_env not in VEC_ENVS or not n_envs.isdigit() or int(n_envs) < 1:
        raise argparse.ArgumentTypeError(f"expected VEC_ENV:N_ENVS with VEC_ENV in {sorted(VEC_ENVS)}, got {config!r}")
    return vec_env, int(n_envs)


def make_async_algo(name: str, env_id: str, vec_env: str, n_envs: int, n_steps: int, args: argparse.Namespace):
    """
    TRPO or a row of :data:`ASYNC_ROWS`: QProp, QProp(async_critic=True), the latter with TRPO's network sizes
    (``qprop_async_small``) or with SB3's ``forward`` for the rollout (``qprop_async_sb3_forward``), on ``n_envs``
    envs in a ``vec_env``, ``n_steps`` per env. QProp takes TRPO's value-function minibatch size, as
    hyperparams/qprop.yml does, so that both fit V_phi in the same number of steps.
    """
    env = make_env(env_id, 0, n_envs=n_envs, vec_env_cls=VEC_ENVS[vec_env])
    batch_size = n_steps * n_envs // 8
    if name == "trpo":
        return TRPO("MlpPolicy", env, n_steps=n_steps, batch_size=batch_size, seed=0)
    return QProp(
        SB3ForwardPolicy if name == "qprop_async_sb3_forward" else "MlpPolicy",
        env,
        n_steps=n_steps,
        batch_size=batch_size,
        learning_starts=n_steps * n_envs,
        qf_updates_ratio=args.qf_updates_ratio,
        qf_batch_size=args.qf_batch_size,
        async_critic=name.startswith("qprop_async"),
        async_critic_start_method=args.start_method,
        policy_kwargs=dict(net_arch=TRPO_NET_ARCH) if name == "qprop_async_small" else None,
        seed=0,
    )


def bench_startup(env_id: str, methods: list[str]) -> dict[str, float]:
    """:return: seconds from the start of a critic process until it is ready for its first round, per start method"""
    model = QProp("MlpPolicy", env_id, n_steps=256, learning_starts=256, qf_updates_ratio=0.0, seed=0)
    model.learn(256)  # a replay buffer to share
    seconds = {}
    for method in methods:
        process = CriticProcess(
            model.policy, model.qf_optimizer, model.replay_buffer, model.critic_settings(), model.fused_critic, method
        )
        try:
            process.start_round(model.policy, model.qf_optimizer, 0, 1, model.replay_buffer, None, model.num_timesteps)
            process.wait()
            assert process.startup_seconds is not None
            seconds[method] = process.startup_seconds
        finally:
            process.close()
    return seconds


def rate_summary(rates: dict[str, list[float]], baseline: str) -> dict:
    """
    :param rates: env steps per second of each round, per row; the rounds of all rows interleaved
    :param baseline: the row the others are divided by, round by round
    :return: the per-row medians (``steps_per_s``), the medians of the per-round ratios to ``baseline``
        (``ratio_over_<baseline>``), those ratios (``ratio_over_<baseline>_per_round``) and ``rates``
    """
    ratios = {
        name: [r / b for r, b in zip(values, rates[baseline], strict=True)]
        for name, values in rates.items()
        if name != baseline
    }
    return {
        "steps_per_s": {name: statistics.median(values) for name, values in rates.items()},
        f"ratio_over_{baseline}": {name: statistics.median(values) for name, values in ratios.items()},
        f"ratio_over_{baseline}_per_round": ratios,
        "rates": rates,
    }


def bench_async(env_id: str, args: argparse.Namespace) -> dict:
    """QProp with and without async_critic next to TRPO, interleaved, for each vec-env configuration."""
    results = []
    for vec_env, n_envs in args.async_configs:
        names = ["trpo", *args.async_rows]
        models = {name: make_async_algo(name, env_id, vec_env, n_envs, args.n_steps, args) for name in names}
        for model in models.values():  # warm up (and fill QProp's replay buffer past learning_starts)
            model.learn(args.n_steps * n_envs, reset_num_timesteps=False)
        rates: dict[str, list[float]] = {name: [] for name in names}
        shares: dict[str, list[float]] = {"qprop_critic": []} if "qprop" in models else {}
        asynchronous = [name for name in names if name.startswith("qprop_async")]
        shares.update({f"{name}_{what}": [] for name in asynchronous for what in ("wait", "background")})
        async_stats = []
        for _ in range(args.rounds):
            for name, model in models.items():
                if name.startswith("qprop"):
                    reset_round_stats(model)
                start = time.perf_counter()
                model.learn(args.env_steps, reset_num_timesteps=False)
                elapsed = time.perf_counter() - start
                rates[name].append(args.env_steps / elapsed)
                if name == "qprop":
                    shares["qprop_critic"].append(model.critic_round_stats["round_seconds"] / elapsed)
                elif name.startswith("qprop_async"):
                    stats = dict(model.critic_round_stats)
                    if name == asynchronous[0]:
                        async_stats.append(stats)
                    shares[f"{name}_wait"].append(stats["wait_seconds"] / elapsed)
                    shares[f"{name}_background"].append(stats["round_seconds"] / elapsed)
        for model in models.values():
            model.get_env().close()
        results.append(
            {
                "vec_env": vec_env,
                "n_envs": n_envs,
                **rate_summary(rates, "trpo"),
                "critic_share": {name: statistics.median(values) for name, values in shares.items()},
                "critic_share_per_round": shares,
                "async_critic_stats": async_stats,  # of the first asynchronous row
                "async_critic_stats_row": asynchronous[0] if asynchronous else None,
            }
        )
    return {
        "env": env_id,
        "n_steps": args.n_steps,
        "steps_per_round": args.env_steps,
        "qf_updates_ratio": args.qf_updates_ratio,
        "qf_batch_size": args.qf_batch_size,
        "start_method": args.start_method,
        "rows": list(args.async_rows),
        "startup_seconds": bench_startup(env_id, args.startup_methods),
        "configs": results,
    }


#: critic updates per chunk of the busy process of ``--contention`` (it sleeps after each chunk to meet its duty)
CONTENTION_CHUNK = 100


def _busy_critic(model: QProp, duty: float, stop: Event, ready: Event) -> None:
    """
    Child process of ``--contention``: QProp's critic updates, busy ``duty`` of the wall-clock, until ``stop`` is set
    or the parent process is gone.
    """
    th.set_num_threads(1)
    parent = mp.parent_process()
    ready.set()
    while not stop.is_set() and (parent is None or parent.is_alive()):
        start = time.perf_counter()
        model.train_critic(CONTENTION_CHUNK)
        if duty < 1.0:
            stop.wait((time.perf_counter() - start) * (1.0 - duty) / duty)


@contextlib.contextmanager
def busy_critic(model: QProp, duty: float) -> Iterator[None]:
    """
    Run :func:`_busy_critic` in a forked process (Linux) for the duration of the ``with`` block; the process is
    stopped and joined when the block ends, also on an exception or a KeyboardInterrupt.

    :raises RuntimeError: if the process does not start within a minute or fails: then the block did not run beside
        a busy critic, and its measurement is not one of contention
    """
    context = mp.get_context("fork")  # the child inherits the model as it is, nothing is pickled
    stop, ready = context.Event(), context.Event()
    process = context.Process(target=_busy_critic, args=(model, duty, stop, ready), daemon=True)
    process.start()
    try:
        if not ready.wait(60):
            raise RuntimeError(f"the busy critic process did not start (exit code {process.exitcode})")
        yield
    finally:
        stop.set()
        process.join(10)
        if process.is_alive():
            process.terminate()
            process.join()
    if process.exitcode != 0:
        raise RuntimeError(f"the busy critic process failed (exit code {process.exitcode}) during the measurement")


def contention_key(duty: float) -> str:
    """:return: the row of ``--contention`` beside a critic process busy ``duty`` of the wall-clock"""
    return f"beside_{duty}"


def bench_contention(env_id: str, args: argparse.Namespace) -> dict:
    """
    TRPO alone and beside a process that runs QProp's critic updates, per vec-env configuration; the rounds
    interleaved, in reversed order every other round.
    """
    critic_model = filled_critic_model(env_id, args.qf_batch_size, device="cpu")  # forked: CPU only
    critic_model.get_env().close()
    results = []
    for vec_env, n_envs in args.async_configs:
        model = make_async_algo("trpo", env_id, vec_env, n_envs, args.n_steps, args)
        model.learn(args.n_steps * n_envs, reset_num_timesteps=False)  # warm up
        duties: dict[str, float | None] = {"alone": None, **{contention_key(d): d for d in args.contention_duty}}
        rates: dict[str, list[float]] = {key: [] for key in duties}
        for round_index in range(args.rounds):
            for key in list(duties) if round_index % 2 == 0 else reversed(list(duties)):
                duty = duties[key]
                with contextlib.nullcontext() if duty is None else busy_critic(critic_model, duty):
                    start = time.perf_counter()
                    model.learn(args.env_steps, reset_num_timesteps=False)
                    rates[key].append(args.env_steps / (time.perf_counter() - start))
        model.get_env().close()
        results.append({"vec_env": vec_env, "n_envs": n_envs, **rate_summary(rates, "alone")})
    return {
        "env": env_id,
        "n_steps": args.n_steps,
        "steps_per_round": args.env_steps,
        "qf_batch_size": args.qf_batch_size,
        "critic_chunk": CONTENTION_CHUNK,
        "duties": list(args.contention_duty),
        "configs": results,
    }


def contention_markdown(section: dict) -> list[str]:
    lines = [
        f"## The ceiling of `async_critic` on this machine ({section['env']}, n_steps={section['n_steps']} per env)",
        "",
        "sb3-contrib TRPO alone, and while a second process runs QProp's critic updates (minibatch "
        f"{section['qf_batch_size']}, chunks of {section['critic_chunk']}) on another core, busy the given share "
        f"of the wall-clock; {section['steps_per_round']} env steps per round. QProp with `async_critic` does at "
        "least TRPO's work in its main process while its critic process runs, so TRPO's ratio beside the busy "
        "critic bounds QProp's from above.",
        "",
        "| vec env | TRPO alone, env steps/s | beside the critic, busy | env steps/s | ratio to alone | per-round ratios |",
        "|---|---:|---|---:|---:|---|",
    ]
    for config in section["configs"]:
        label = f"{config['vec_env']} x {config['n_envs']}"
        for duty in section["duties"]:
            key = contention_key(duty)
            lines.append(
                f"| {label} | {config['steps_per_s']['alone']:.0f} | {100 * duty:.0f}% | "
                f"{config['steps_per_s'][key]:.0f} | {config['ratio_over_alone'][key]:.2f} "
                f"| {_spread(config['ratio_over_alone_per_round'][key])} |"
            )
    lines.append("")
    return lines


def async_markdown(section: dict) -> list[str]:
    lines = [
        f"## The critic in its own process (`async_critic`, {section['env']}, n_steps={section['n_steps']} per env)",
        "",
        f"QProp with {section['qf_updates_ratio']} critic update per env step, minibatch {section['qf_batch_size']}; "
        f"critic process started with {section['start_method']!r}; {section['steps_per_round']} env steps per round "
        "(one `learn()` call each). QProp's value function takes TRPO's minibatch size (n_steps x n_envs / 8), as "
        "in hyperparams/qprop.yml; its networks are its defaults (the paper's: policy 100-50-25, value 100-100) "
        "except in the row with TRPO's (64-64). The row with SB3's rollout forward replaces QPropPolicy.forward "
        "(the Gaussian computed in place) with SB3's ActorCriticPolicy.forward (a torch Normal per step).",
        "",
        "| vec env | algorithm | env steps/s | ratio to TRPO | per-round ratios | critic share of wall-clock |",
        "|---|---|---|---|---|---|",
    ]
    for config in section["configs"]:
        label = f"{config['vec_env']} x {config['n_envs']}"
        share, rates, ratios = config["critic_share"], config["steps_per_s"], config["ratio_over_trpo_per_round"]
        lines.append(f"| {label} | sb3-contrib TRPO | {rates['trpo']:.0f} | 1.00 | | |")
        for name in section.get("rows", ASYNC_ROWS):  # JSON of runs before --async-rows: all but the last row
            if name not in rates:
                continue
            if name == "qprop":
                critic = f"{100 * share['qprop_critic']:.0f}% (`train_critic`)"
            else:
                wait, background = 100 * share[name + "_wait"], 100 * share[name + "_background"]
                critic = f"{wait:.0f}% waiting ({background:.0f}% in the critic process)"
            lines.append(
                f"| {label} | {ASYNC_ROWS[name]} | {rates[name]:.0f} | {config['ratio_over_trpo'][name]:.2f} "
                f"| {_spread(ratios[name])} | {critic} |"
            )
    startup = ", ".join(f"{method} {seconds:.2f} s" for method, seconds in section["startup_seconds"].items())
    lines += ["", f"Start-up of the critic process until it is ready for a round: {startup}.", ""]
    return lines


def _spread(values: list[float]) -> str:
    return f"{min(values):.2f} to {max(values):.2f}" if len(values) > 1 else f"{values[0]:.2f}"


def to_markdown(result: dict, command: str) -> str:
    info = result["machine"]
    start_load, end_load = result["load_average"]["start"], result["load_average"]["end"]
    lines = [
        "# Speed benchmark",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {machine_text(info, python=False)}, {os.cpu_count()} CPUs. Medians over {result['rounds']} interleaved "
        f"rounds. Load average (1 min) {start_load[0]:.1f} at the start, {end_load[0]:.1f} at the end.",
        "",
    ]
    if "critic" in result:
        lines += sync_markdown(result)
    if "async" in result:
        lines += async_markdown(result["async"])
    if "contention" in result:
        lines += contention_markdown(result["contention"])
    return "\n".join(lines)


def sync_markdown(result: dict) -> list[str]:
    critic, env = result["critic"], result["env_steps"]
    rate, ratio = critic["updates_per_s"], critic["ratio_over_sb3_style"]
    lines = [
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
        f"Critic training (`train_critic`) took {100 * env['qprop_critic_share']:.0f}% of QProp's wall-clock time.",
        "",
    ]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--critic-updates", type=int, default=2000, help="critic updates per round and path")
    parser.add_argument("--qf-batch-size", type=int, default=64)
    parser.add_argument("--env-steps", type=int, default=10_000, help="env steps per round and algorithm")
    parser.add_argument("--n-steps", type=int, default=1000)
    parser.add_argument("--qf-updates-ratio", type=float, default=1.0)
    parser.add_argument("--async-critic", action="store_true", help="also measure QProp(async_critic=True)")
    parser.add_argument(
        "--only-async", action="store_true", help="with --async-critic or --contention: skip measurements 1 and 2"
    )
    parser.add_argument("--contention", action="store_true", help="also measure TRPO alone and beside a busy critic process")
    parser.add_argument(
        "--contention-duty",
        type=float,
        nargs="+",
        default=[1.0, 0.6],
        help="with --contention: shares of the wall-clock the critic process is busy, each in (0, 1]",
    )
    parser.add_argument(
        "--async-configs",
        type=parse_config,
        nargs="+",
        default=[("dummy", 1), ("dummy", 2), ("subproc", 2)],
        help="vec-env configurations of the async measurement, VEC_ENV:N_ENVS (dummy or subproc)",
    )
    parser.add_argument(
        "--async-rows",
        choices=list(ASYNC_ROWS),
        nargs="+",
        default=["qprop", "qprop_async", "qprop_async_small"],
        help="rows of the async measurement beside TRPO: " + "; ".join(f"{k}: {v}" for k, v in ASYNC_ROWS.items()),
    )
    parser.add_argument("--start-method", choices=START_METHODS, default="spawn", help="async_critic_start_method")
    parser.add_argument(
        "--startup-methods", choices=START_METHODS, nargs="+", default=list(START_METHODS), help="start-up measured for"
    )
    parser.add_argument("--output", type=Path, default=Path("docs/benchmarks"))
    args = parser.parse_args()
    args.async_rows = list(dict.fromkeys(args.async_rows))  # each row once, in the order given
    if args.only_async and not (args.async_critic or args.contention):
        parser.error("--only-async needs --async-critic or --contention")
    if not all(0.0 < duty <= 1.0 for duty in args.contention_duty) or len(set(args.contention_duty)) < len(
        args.contention_duty
    ):
        parser.error(f"--contention-duty: distinct values in (0, 1] expected, got {args.contention_duty}")
    th.set_num_threads(1)
    np.random.seed(0)

    result: dict = {"rounds": args.rounds, "load_average": {"start": list(os.getloadavg())}}
    if not args.only_async:
        result["critic"] = bench_critic(args.env, args.critic_updates, args.rounds, args.qf_batch_size)
        result["env_steps"] = bench_env_steps(args.env, args.env_steps, args.rounds, args.n_steps, args.qf_updates_ratio)
    if args.async_critic:
        result["async"] = bench_async(args.env, args)
    if args.contention:
        result["contention"] = bench_contention(args.env, args)
    result["load_average"]["end"] = list(os.getloadavg())
    result["machine"] = machine_info()

    def option(name: str, value: object) -> str:
        if isinstance(value, bool):
            return f"--{name}" if value else ""
        if isinstance(value, list):
            value = " ".join(":".join(map(str, item)) if isinstance(item, tuple) else str(item) for item in value)
        return f"--{name} {value}"

    command = module_command(
        "benchmarks.speed", filter(None, (option(k.replace("_", "-"), v) for k, v in vars(args).items() if k != "output"))
    )
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "speed.json").write_text(json.dumps(result, indent=2))
    markdown = to_markdown(result, command)
    (args.output / "speed.md").write_text(markdown)
    print(markdown)


if __name__ == "__main__":
    main()
