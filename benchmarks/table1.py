"""
The Table 1 benchmark (Gu et al., 2017, Table 1, on the Gymnasium v5 MuJoCo tasks): QProp, TRPO, PPO and the
``qprop-paper-code`` line, 3 seeds, 1M env steps, an evaluation every 20,000 steps; its report, from the runs that
``python -m benchmarks.run --record docs/benchmarks/table1/runs`` recorded.

One command, from the repository root::

    python -m benchmarks.table1

reads the record folders (``--records``, several merged: each run once, a run with different results in two of them
refused; default ``docs/benchmarks/table1/runs``) and writes:

- ``docs/benchmarks/table1.md`` (``--report``): the verdict (:func:`verdict_markdown`: where QProp wins and where
  it loses, per domain and pooled, what its control variate did, whether the paper's Table 1 holds), the grid and its
  progress (done, running, pending, in launch order,
  with the measured throughput and the core-hours left), the exact environment, the baselines' settings (each YAML
  entry's provenance, tuned or not, from its comment), Table 1's layout per domain (max
  average return and steps to the paper's threshold) beside the paper's own figures, the mean of the evaluation curve
  and the final return (mean ± std and each seed), per domain the share of seed pairs in which each method beats its
  baseline (QProp against TRPO and PPO, the paper-code line against QProp and TRPO), what QProp's control variate
  did (corr(A_hat, A_bar), the variance it removed and eta, over each run and at its start and end), the cost per
  run (wall-clock and CPU seconds), the aggregate over the domains (rliable's statistics), and what users pick
  instead (rl-zoo3's published TD3 and SAC, and this project's TD3 runs at 300k);
- into ``--out`` (default ``docs/benchmarks/table1/``): ``summary.csv`` (one row per run: ``env, algo, seed,
  timesteps, max_return, final_return, curve_mean, steps_to_threshold, wall_s``), ``aggregate.json``,
  ``curves.png`` (the seven domains) and ``performance_profiles.png``;
- in place, the tables that the README marks (``--page``, see :func:`benchmarks.analyze.fill_page` and
  :func:`fill_blocks`): its Results section's Table 1 figures, the shares of seed pairs won and the verdict's lead and
  "In short", ``pending`` in the cells whose runs have not finished.

The numbers are those of ``benchmarks.analyze`` (:func:`analyze.seed_stats`: max return, final return = the mean of
the last 3 evaluations, mean of the evaluation curve, steps to threshold; :func:`analyze.aggregate`: IQM and probability of
improvement with stratified bootstrap intervals). The aggregate's normalised score is ``(score - random) / (threshold
- random)``: 0 for a uniformly random policy (its mean return over 10 episodes on the v5 task, measured once by
``python -m benchmarks.table1 --measure-random`` into ``docs/benchmarks/table1/random_scores.json``) and 1 for the
paper's threshold of the domain. Both ends are fixed, so a run's score does not move as the grid fills in (as it
would with the best run on the domain as the top), and they exist for all seven domains (D4RL's reference scores
cover three).
"""

import argparse
import csv
import json
import os
import re
import shlex
import sys
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from math import comb, floor
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from matplotlib.figure import Figure

from benchmarks import analyze, run
from benchmarks.analyze import mean_std, method_sort_key, seed_stats, threshold_for
from benchmarks.common import (
    DOCS,
    RESULTS,
    ROOT,
    eval_curve,
    load_results,
    method_of,
    reaches_budget,
    read_json,
    rerunnable,
    result_root,
)
from benchmarks.machine import versions

#: The domains in the paper's order (its Table 1's rows), as Gymnasium v5 ids.
DOMAINS = ["Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "Reacher-v5", "Swimmer-v5", "Walker2d-v5"]
#: The grid's order of the domains (launch order: the cheap ones first).
LAUNCH_ENVS = ["Reacher-v5", "Swimmer-v5", "Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5"]
SEEDS = [0, 1, 2]
STEPS = 1_000_000
EVAL_FREQ = 20_000
EVAL_EPISODES = 5
#: The lines of the report, in its order.
METHODS = ["qprop", "trpo", "ppo", "qprop-paper-code"]
#: The grid, in launch order: (algorithms, envs) of each run.py command; each command runs seed-major, so that each
#: seed of a domain has its QProp, TRPO and PPO runs side by side, and the aggregate fills in domain by domain.
PLAN = [(["qprop", "trpo", "ppo"], LAUNCH_ENVS), (["qprop-paper-code"], ["HalfCheetah-v5", "Humanoid-v5"])]
#: The domains of the qprop-paper-code line (the two of the paper's Figure 3).
PAPER_CODE_ENVS = PLAN[1][1]


def short(env: str) -> str:
    """:return: a domain's name without its version, ``Hopper`` for ``Hopper-v5``"""
    return env.split("-v")[0]


def runs_on(method: str, env: str) -> bool:
    """:return: whether the grid (:data:`PLAN`) runs ``method`` on ``env``"""
    return any(method in methods and env in envs for methods, envs in PLAN)


#: The methods of the aggregate (the plan's first command): qprop-paper-code, on two domains only, is outside it by
#: design.
AGGREGATE_METHODS = PLAN[0][0]
#: The run.py variant of the qprop-paper-code line (runs named qprop-paper-code_<env>_s<seed>): the original code's
#: weighting of the analytic term and its order of critic training (both biased), with the paper's conservative eta,
#: whatever eta qprop.yml holds
PAPER_CODE_VARIANT = "\"paper-code=analytic_scaling:'original' critic_order:'original' eta_mode:'conservative'\""
#: run.py's option of the grid's record folder.
RECORD_OPTION = "--record docs/benchmarks/table1/runs"
#: The run.py options shared by the grid's commands.
GRID_OPTIONS = (
    f"--seeds {' '.join(map(str, SEEDS))} --steps {STEPS} --eval-freq {EVAL_FREQ} --results benchmarks/results/table1 "
    f"{RECORD_OPTION}"
)

#: Gu et al. (2017), Table 1, as printed (bold, the best of a row, left out): per domain the threshold and, per
#: column, (max average return in the first 30k episodes, episodes to cross the threshold). Gym v1 tasks.
PAPER_TABLE1 = {
    "Ant": ("3500", {"TR-c-Q-Prop": ("3534", "4975"), "TRPO": ("4239", "13825"), "DDPG": ("957", "N/A")}),
    "HalfCheetah": ("4700", {"TR-c-Q-Prop": ("4811", "20785"), "TRPO": ("4734", "26370"), "DDPG": ("7490", "600")}),
    "Hopper": ("2000", {"TR-c-Q-Prop": ("2957", "5945"), "TRPO": ("2486", "5715"), "DDPG": ("2604", "965")}),
    "Humanoid": ("2500", {"TR-c-Q-Prop": (">3492", "14750"), "TRPO": ("918", ">30000"), "DDPG": ("552", "N/A")}),
    "Reacher": ("-7", {"TR-c-Q-Prop": ("-6.0", "2060"), "TRPO": ("-6.7", "2840"), "DDPG": ("-6.6", "1800")}),
    "Swimmer": ("90", {"TR-c-Q-Prop": ("103", "2045"), "TRPO": ("110", "3025"), "DDPG": ("150", "500")}),
    "Walker2d": ("3000", {"TR-c-Q-Prop": ("4030", "3685"), "TRPO": ("3567", "18875"), "DDPG": ("3626", "2125")}),
}

#: rl-zoo3's published figures: ``benchmark.md`` of DLR-RM/rl-baselines3-zoo (not in the rl_zoo3 wheel).
ZOO_SOURCE = (
    "[`benchmark.md`](https://github.com/DLR-RM/rl-baselines3-zoo/blob/22e3ff2450fd92033f7f032915e1f64894a09584/"
    "benchmark.md) of DLR-RM/rl-baselines3-zoo at commit 22e3ff2 (2026-04-23, `rl_zoo3/version.txt` 2.9.0a2; the "
    "file last changed in 61a0d13, 2023-04-11; the rl_zoo3 2.9.2 wheel installed for the runs does not ship it)"
)
#: Its rows of TD3 and SAC on the MuJoCo tasks: (algo, env id) -> (mean_reward, std_reward, n_timesteps,
#: eval_timesteps, eval_episodes), as printed. No Reacher row (only ReacherBulletEnv).
ZOO_BENCHMARK = {
    ("td3", "Ant-v3"): (5813.274, 589.773, "1M", 149393, 151),
    ("td3", "HalfCheetah-v3"): (9655.666, 969.916, "1M", 150000, 150),
    ("td3", "Hopper-v3"): (3606.390, 4.027, "1M", 150000, 150),
    ("td3", "Humanoid-v3"): (5566.687, 14.544, "2M", 150000, 150),
    ("td3", "Swimmer-v3"): (359.127, 1.244, "1M", 150000, 150),
    ("td3", "Walker2d-v3"): (4717.823, 46.303, "1M", 150000, 150),
    ("sac", "Ant-v3"): (4615.791, 1354.111, "1M", 149074, 165),
    ("sac", "HalfCheetah-v3"): (9535.451, 100.470, "1M", 150000, 150),
    ("sac", "Hopper-v3"): (2325.547, 1129.676, "1M", 149841, 236),
    ("sac", "Humanoid-v3"): (6232.287, 279.885, "2M", 149460, 150),
    ("sac", "Swimmer-v3"): (345.568, 3.084, "1M", 150000, 150),
    ("sac", "Walker2d-v3"): (3863.203, 254.347, "1M", 149309, 150),
    ("trpo", "Ant-v3"): (4982.301, 663.761, "1M", 149909, 153),
    ("trpo", "HalfCheetah-v3"): (1785.476, 68.672, "1M", 150000, 150),
    ("trpo", "Hopper-v3"): (3618.386, 356.768, "1M", 149575, 152),
    ("trpo", "Swimmer-v3"): (365.663, 2.087, "1M", 150000, 150),
    ("trpo", "Walker2d-v3"): (4933.148, 1452.538, "1M", 149054, 163),
    ("ppo", "Ant-v3"): (1327.158, 451.577, "1M", 149572, 175),
    ("ppo", "HalfCheetah-v3"): (5819.099, 663.530, "1M", 150000, 150),
    ("ppo", "Hopper-v3"): (2410.435, 10.026, "1M", 150000, 150),
    ("ppo", "Swimmer-v3"): (281.561, 9.671, "1M", 150000, 150),
    ("ppo", "Walker2d-v3"): (3478.798, 821.708, "1M", 149343, 171),
}
#: The commits of DLR-RM/rl-baselines3-zoo that added its TRPO and PPO MuJoCo rows to benchmark.md; the agents were
#: trained with the entries of hyperparams/<algo>.yml at that commit (``git log -S "ppo  |Hopper-v3" -- benchmark.md``).
ZOO_BASELINE_COMMITS = {"trpo": ("e4f0dfa", "2021-12-29"), "ppo": ("8e2b0c0", "2021-11-16")}
#: Notes on those rows: where their entries (v3 keys) differ from the v4 keys our baselines' YAMLs copy (every other
#: row: the same values, compared key by key, net_arch's old list form ``[dict(pi=..., vf=...)]`` the same networks as
#: the dict form), and what is known of a row's spread over seeds.
ZOO_BASELINE_NOTES = {
    ("ppo", "Swimmer-v5"): "its agent ran PPO's MuJoCo defaults with gamma 0.9999: rl-zoo3 tuned PPO's Swimmer entry "
    "later (5fe9a5d, 2023-01-02), and that tuned entry is ours",
    ("ppo", "Hopper-v5"): "the row is one seed of this entry; in rl-zoo3's issue #376 (open since 2023-04-30: "
    "https://github.com/DLR-RM/rl-baselines3-zoo/issues/376), five seeds of the same entry on Hopper-v3 rise to about "
    "1000, fall under 100 and come back, again and again",
}
#: Notes on a task whose v5 differs from their v3 more than in details, for both baselines' rows of it.
ZOO_TASK_NOTES = {
    "Ant-v5": "Ant-v5 is not the Ant-v3 of their agents. v3 ran on mujoco-py, which from MuJoCo 2.0 on left the "
    "contact forces (cfrc_ext) at zero, as the model has no force sensor (https://github.com/openai/gym/issues/1541; "
    "Gymnasium's MuJoCo envs now call mj_rnePostConstraint to compute them): on a MuJoCo 2.x install, which a run of "
    "late 2021 most likely had (the file names no version), v3's contact cost was zero and its 84 contact entries of "
    "the observation zeros. v5 computes them: its reward charges the contact cost and its observation holds 78 "
    "contact forces (Gymnasium's version history of Ant). TRPO on Ant-v5 without them, in observation and reward: "
    "docs/benchmarks/ant_ablation.md",
}
#: The window of env steps over which :func:`episode_length_range` averages a run's training episodes.
LENGTH_WINDOW = 100_000


def episode_length_range(result: dict[str, Any], window: int = LENGTH_WINDOW) -> tuple[float, float] | None:
    """
    :return: the lowest and highest mean length of the run's training episodes in windows of ``window`` env steps
        (by the step each episode ended at; the episodes that end past the run's budget left out), None where it
        recorded no episodes or not their lengths
    """
    episodes = result.get("train_episodes") or {}
    ends, lengths = np.array(episodes.get("timesteps", [])), np.array(episodes.get("lengths", []))
    if not len(ends) or len(lengths) != len(ends):
        return None
    within = ends <= result.get("steps", STEPS)
    ends, lengths = ends[within], lengths[within]
    if not len(ends):
        return None
    means = [lengths[(ends // window) == k].mean() for k in np.unique(ends // window)]
    return float(min(means)), float(max(means))


#: This project's TD3 reference runs (seed 0, 300k steps, v5): analyze.py's summary and table of them.
TD3_REFERENCE = DOCS / "td3_reference"

#: The constraints file of the Table 1 runs (its header holds the install command).
CONSTRAINTS = ROOT / "benchmarks" / "constraints-table1.txt"

#: Episodes of the random policy per domain (``--measure-random``).
RANDOM_EPISODES = 10

#: The columns of summary.csv.
SUMMARY_FIELDS = [
    "env",
    "algo",
    "seed",
    "timesteps",
    "max_return",
    "final_return",
    "curve_mean",
    "steps_to_threshold",
    "wall_s",
]

COLORS = {"qprop": "C0", "trpo": "C1", "ppo": "C2", "qprop-paper-code": "C3"}
#: Each method's name in the README's table (:func:`comparisons_compact_markdown`).
LABELS = {"qprop": "QProp", "trpo": "TRPO", "ppo": "PPO", "qprop-paper-code": "QProp, paper's code"}


def grid_specs() -> list[run.RunSpec]:
    """:return: the grid's 69 runs, in launch order: run.py's :func:`build_grid` of each of :func:`plan_commands`"""
    specs = []
    for command in plan_commands():
        words = shlex.split(command)[3:]  # after "python -m benchmarks.run"
        specs += run.build_grid(run.build_parser().parse_args(words))
    return specs


def grid_names() -> list[str]:
    """:return: the names of the grid's 69 runs, in launch order"""
    return [spec.name for spec in grid_specs()]


def pinned_versions(path: Path = CONSTRAINTS) -> dict[str, str]:
    """:return: the constraints file's pins, by normalised package name (``mujoco`` -> ``4.1.0``)"""
    pins = {}
    for line in path.read_text().splitlines():
        name, sep, version = line.partition("==")
        if sep and not line.startswith("#"):
            pins[normalised_package(name)] = version.strip()
    return pins


def normalised_package(name: str) -> str:
    """:return: a package name as pip compares them (``sb3_contrib`` and ``SB3-Contrib`` -> ``sb3-contrib``)"""
    return re.sub(r"[-_.]+", "-", name.strip().lower())


def grid_problem(result: dict[str, Any], specs: dict[str, run.RunSpec], pins: dict[str, str]) -> str | None:
    """
    :param specs: the grid's runs by name (:func:`grid_specs`)
    :param pins: the constraints file's pins (:func:`pinned_versions`)
    :return: why the recorded run is not one of the grid's as the grid runs it (None if it is): not a run of the grid,
        other settings (budget, evaluations, hyperparameters), another mujoco than the pinned one (per-seed results
        change with it), or evaluations that stop before the budget
    """
    spec = specs.get(result["name"])
    if spec is None:
        return "not a run of the grid"
    grid = {"steps": STEPS, "eval_freq": EVAL_FREQ, "eval_episodes": EVAL_EPISODES, "hyperparams_override": spec.hyperparams}
    problems = [f"{key} {result.get(key)!r} (the grid's {value!r})" for key, value in grid.items() if result.get(key) != value]
    mujoco, pinned = result.get("versions", {}).get("mujoco"), pins.get("mujoco")
    if pinned is not None and mujoco is not None and mujoco.split("+")[0] != pinned:
        problems.append(f"mujoco {mujoco} (the grid pins {pinned})")
    timesteps, _ = eval_curve(result)
    if not problems and not reaches_budget(timesteps, result["steps"], result["eval_freq"]):
        last = f"{int(timesteps[-1]):,} steps" if len(timesteps) else "none"
        problems.append(f"its evaluations stop before the budget (the last within it: {last})")
    return "; ".join(problems) or None


def split_grid_runs(results: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[tuple[str, str]]]:
    """:return: the recorded runs that are the grid's (:func:`grid_problem`), and the others with the reason"""
    specs = {spec.name: spec for spec in grid_specs()}
    pins = pinned_versions()
    kept, left_out = [], []
    for result in results:
        problem = grid_problem(result, specs, pins)
        if problem is None:
            kept.append(result)
        else:
            left_out.append((result["name"], problem))
    return kept, left_out


def name_domain(name: str) -> tuple[str, str]:
    """:return: the (method, env) of a run name ``<method>_<env>_s<seed>``"""
    method, env, _ = name.split("_")
    return method, env


def run_rows(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """
    :return: one row per run in the columns of :data:`SUMMARY_FIELDS` (``timesteps``: the env steps it trained, from
        its model; the statistics count the evaluations within its budget; ``curve_mean`` and ``steps_to_threshold``
        None where its evaluations stop early or it never crossed), with its CPU seconds and episodes to threshold
    """
    rows = []
    for result in results:
        stats = seed_stats(result, threshold_for(result["env"]))
        rows.append(
            {
                "env": result["env"],
                "algo": method_of(result),
                "seed": result["seed"],
                "timesteps": result.get("trained_timesteps") or result["steps"],
                "max_return": stats["max_return"],
                "final_return": stats["final_return"],
                "curve_mean": stats["curve_mean"] if stats["reaches_budget"] else None,
                "steps_to_threshold": stats["steps_to_threshold"],
                "wall_s": result["wall_time_s"],
                "cpu_s": result.get("cpu_time_s"),
                "episodes_to_threshold": stats["episodes_to_threshold"],
            }
        )
    return sorted(
        rows,
        key=lambda row: (
            DOMAINS.index(row["env"]) if row["env"] in DOMAINS else 99,
            method_sort_key(row["algo"]),
            row["seed"],
        ),
    )


def write_summary(rows: list[dict[str, Any]], path: Path) -> None:
    """Write the run rows to ``path`` in the columns of :data:`SUMMARY_FIELDS` (None as an empty cell)."""
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=SUMMARY_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({key: "" if row[key] is None else row[key] for key in SUMMARY_FIELDS})


def groups_of(rows: list[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """:return: the run rows by (env, method)"""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["env"], row["algo"])].append(row)
    return groups


def ordered_methods(methods: set[str]) -> list[str]:
    """:return: ``methods`` in the report's order (:data:`METHODS` first)"""
    return sorted(methods, key=lambda m: (METHODS.index(m) if m in METHODS else len(METHODS), method_sort_key(m)))


def threshold_cell(runs: list[dict[str, Any]]) -> str:
    """:return: steps (and training episodes) to threshold over the seeds that crossed, ``n/N``, or "not reached\""""
    crossed = [row for row in runs if row["steps_to_threshold"] is not None]
    if not crossed:
        return f"not reached (0/{len(runs)})"
    steps = mean_std([row["steps_to_threshold"] for row in crossed], 0)
    episodes = mean_std([row["episodes_to_threshold"] for row in crossed], 0)
    return f"{steps} steps ({episodes} episodes), {len(crossed)}/{len(runs)}"


def mujoco_of(results: list[dict[str, Any]]) -> str:
    """:return: the mujoco version(s) of the runs, from their recorded versions"""
    found = sorted({r.get("versions", {}).get("mujoco", "?") for r in results})
    return "mujoco " + " and ".join(found) if found else "no runs"


def table1_markdown(rows: list[dict[str, Any]], results: list[dict[str, Any]]) -> str:
    """:return: Table 1's layout per domain, our lines (mean ± std over seeds) and the paper's beside them"""
    groups = groups_of(rows)
    lines = [
        "| Domain | Threshold | Line | Runs (seeds) | Max average return | To threshold |",
        "|---|---:|---|---:|---:|---|",
    ]
    for env in DOMAINS:
        name = short(env)
        threshold, paper = PAPER_TABLE1[name]
        for method in METHODS:
            runs = groups.get((env, method), [])
            if runs:
                max_return = mean_std([row["max_return"] for row in runs])
                cell = threshold_cell(runs)
                seeds = f"{len(runs)} ({', '.join(str(row['seed']) for row in runs)})"
                lines.append(f"| {env} | {threshold} | ours: {method} | {seeds} | {max_return} | {cell} |")
            elif runs_on(method, env):
                lines.append(f"| {env} | {threshold} | ours: {method} | 0 | pending | pending |")
        for column, (max_return, episodes) in paper.items():
            episodes_text = episodes if episodes == "N/A" else f"{episodes} episodes"
            label = f"paper: {column} ({name}-v1, the paper's budget)"
            lines.append(f"| {env} | {threshold} | {label} | - | {max_return} | {episodes_text} |")
    lines += [
        "",
        f"Ours: Gymnasium v5 tasks, {mujoco_of(results)} (the runs' recorded versions), {STEPS:,} env steps per run, "
        "deterministic evaluations; max average return: each seed's best evaluation (mean of its episodes), then mean "
        "± sample std over the seeds; to threshold: the first evaluation at or above the threshold, mean ± std over "
        'the seeds that crossed, with the training episodes completed by then, and how many seeds crossed; "not '
        'reached" where none did. Paper: Gu et al. (2017), Table 1, copied as printed (its bold left out): Gym v1 '
        "tasks (mujoco-py; the paper states no MuJoCo version), the max average return in the first 30k episodes and "
        "the episodes to cross the threshold, of the best of a hyperparameter sweep (batch sizes of 1000, 5000 or "
        "25000 steps, Appendix D); columns TR-c-Q-Prop (conservative Q-Prop with trust-region updates), TRPO and "
        'DDPG. ">" and N/A are the paper\'s (N/A: never crossed). Its budget is counted in episodes (30k, up to 30M '
        "steps for the 1000-step tasks), ours in steps (1M), so the figures are not at the same budget.",
    ]
    return "\n".join(lines)


def per_seed_markdown(rows: list[dict[str, Any]]) -> str:
    """:return: the per-run table: max, final, curve mean, steps and episodes to threshold, wall and CPU seconds"""
    lines = [
        "| Domain | Method | Seed | Max average return | Final return (last 3) | Mean of eval curve | Steps to threshold "
        "| Episodes to threshold | Wall s | CPU s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        curve = "stops early" if row["curve_mean"] is None else f"{row['curve_mean']:.1f}"
        steps = "not reached" if row["steps_to_threshold"] is None else f"{row['steps_to_threshold']:,}"
        episodes = "-" if row["episodes_to_threshold"] is None else f"{row['episodes_to_threshold']:,}"
        cpu = "-" if row["cpu_s"] is None else f"{row['cpu_s']:.0f}"
        lines.append(
            f"| {row['env']} | {row['algo']} | {row['seed']} | {row['max_return']:.1f} | {row['final_return']:.1f} "
            f"| {curve} | {steps} | {episodes} | {row['wall_s']:.0f} | {cpu} |"
        )
    return "\n".join(lines)


#: The per-domain comparisons (method, baseline) of :func:`comparisons_markdown`: QProp against TRPO and PPO, and the
#: paper's code behaviour against QProp (its bias's gain) and against TRPO (the paper's gain) on its two domains.
COMPARISONS = [("qprop", "trpo"), ("qprop", "ppo"), ("qprop-paper-code", "qprop"), ("qprop-paper-code", "trpo")]
#: The per-run numbers those comparisons cover, as (column of :func:`run_rows`, heading).
COMPARED = [("curve_mean", "Mean of eval curve"), ("final_return", "Final return"), ("max_return", "Max average return")]


def pairs_won(values: list[float], baseline: list[float]) -> float:
    """
    :return: the share of the pairs (a run of the method, a run of the baseline) in which the method's value is the
        higher, ties counting half: the probability of improvement on one task (:func:`analyze.probability_of_improvement`)
    """
    return analyze.probability_of_improvement(np.array(values)[:, None], np.array(baseline)[:, None])


@dataclass(frozen=True)
class Comparison:
    """A method against a baseline on one domain: the seeds each has finished and the share of seed pairs won."""

    seeds: int
    baseline_seeds: int
    #: by column of :data:`COMPARED`: :func:`pairs_won`, or None where a side has no value (a run that stops early)
    shares: dict[str, float | None]
    #: by column of :data:`COMPARED`: the number of values of the method and of the baseline that the share counts
    counts: dict[str, tuple[int, int]]


def domain_comparisons(rows: list[dict[str, Any]]) -> dict[tuple[str, str, str], Comparison]:
    """:return: by (domain, method, baseline) of :data:`COMPARISONS` with finished runs of both, their comparison"""
    groups = groups_of(rows)
    comparisons = {}
    for env in LAUNCH_ENVS:
        for method, baseline in COMPARISONS:
            ours, theirs = groups.get((env, method), []), groups.get((env, baseline), [])
            if not ours or not theirs:
                continue
            shares, counts = {}, {}
            for column, _ in COMPARED:
                x = [row[column] for row in ours if row[column] is not None]
                y = [row[column] for row in theirs if row[column] is not None]
                shares[column] = pairs_won(x, y) if x and y else None
                counts[column] = (len(x), len(y))
            comparisons[env, method, baseline] = Comparison(len(ours), len(theirs), shares, counts)
    return comparisons


def share_cell(share: float | None) -> str:
    """:return: a share of pairs won as a table shows it: two decimals, "-" where there is none"""
    return "-" if share is None else f"{share:.2f}"


def comparisons_markdown(rows: list[dict[str, Any]]) -> str:
    """:return: per domain and comparison of :data:`COMPARISONS` with finished runs of both, the share of seed pairs won"""
    headings = " | ".join(heading for _, heading in COMPARED)
    lines = [
        f"| Domain | Method | Baseline | Seeds | {headings} | 1.00 by chance |",
        "|---|---|---|---:|" + "---:|" * (len(COMPARED) + 1),
    ]
    for (env, method, baseline), comparison in domain_comparisons(rows).items():
        n, m = comparison.seeds, comparison.baseline_seeds
        cells = [share_cell(comparison.shares[column]) for column, _ in COMPARED] + [f"1/{comb(n + m, n)}"]
        lines.append(f"| {env} | {method} | {baseline} | {n} x {m} | " + " | ".join(cells) + " |")
    if len(lines) == 2:
        return "No domain has finished runs of a method and its baseline yet."
    n = len(SEEDS)
    lines += [
        "",
        "Each cell: the share of the pairs (a seed of the method, a seed of the baseline) in which the method scores "
        "higher, ties counting half (rliable's probability of improvement on one domain). 1.00: every seed of the "
        "method above every seed of the baseline; 0.00: every one below. 1.00 by chance: the probability that 1.00 "
        "(and, alike, 0.00) arises by chance alone with these seed counts where the two do not differ, 1 / C(n + m, n) "
        f"for n seeds of the method and m of the baseline (the n runs of the method the top n of the n + m): with "
        f"{n} seeds a side ({n * n} pairs) 1/{comb(2 * n, n)}, with one a side 1/2. So one domain's 1.00 is a lead, "
        "not a proof; the aggregate below pools the domains.",
    ]
    return "\n".join(lines)


def paper_figure(text: str) -> float:
    """
    :param text: a figure of :data:`PAPER_TABLE1` as printed: a number, a bound (``>3492``: above it; ``>30000``
        episodes: not crossed within the 30k episodes) or ``N/A`` (never crossed)
    :return: the number (a bound's number), inf for N/A
    """
    return float("inf") if text == "N/A" else float(text.lstrip(">"))


def order_cell(first: float, second: float, names: tuple[str, str]) -> str:
    """:return: the name of the higher of ``first`` and ``second``, "tie" where they are equal"""
    return names[0] if first > second else names[1] if second > first else "tie"


#: The lines of ours set against the paper's TR-c-Q-Prop, each against our TRPO on the domains it runs on.
PAPER_ORDER_LINES = ["qprop", "qprop-paper-code"]


def paper_order_markdown(rows: list[dict[str, Any]]) -> str:
    """
    :return: per domain, the order of the paper's TR-c-Q-Prop and TRPO (max average return, episodes to threshold)
        beside the order of our QProp (and the paper-code line on its domains) and our TRPO at 1M steps, and a summary
        of where the two orders agree: whether the paper's Table 1 holds at this budget
    """
    groups = groups_of(rows)
    lines = [
        "| Domain | Paper: max return, TR-c-Q-Prop / TRPO | Paper: higher | Ours | Ours: max return, line / TRPO "
        "| Ours: higher | As in the paper | Ours: line > TRPO, seed pairs | Paper: episodes to threshold, TR-c-Q-Prop "
        "/ TRPO | Paper: sooner | Ours: seeds that crossed |",
        "|---|---:|---|---|---:|---|---|---:|---:|---|---|",
    ]
    comparisons = domain_comparisons(rows)
    for env in LAUNCH_ENVS:
        _, paper = PAPER_TABLE1[short(env)]
        (q_max, q_episodes), (t_max, t_episodes) = paper["TR-c-Q-Prop"], paper["TRPO"]
        paper_order = paper_max_order(env)
        sooner = order_cell(-paper_figure(q_episodes), -paper_figure(t_episodes), ("TR-c-Q-Prop", "TRPO"))
        for method in PAPER_ORDER_LINES:
            if not runs_on(method, env):
                continue
            ours, theirs = groups.get((env, method), []), groups.get((env, "trpo"), [])
            crossed = ", ".join(
                f"{label} {sum(row['steps_to_threshold'] is not None for row in runs)}/{len(runs)}"
                for label, runs in ((LABELS[method], ours), ("TRPO", theirs))
                if runs
            )
            order = line_order(groups, env, method)
            if order is not None:
                maxima = f"{order.line_max:.1f} / {order.trpo_max:.1f} ({len(ours)} x {len(theirs)})"
                higher, as_paper = order.higher, "yes" if order.as_paper else "no"
                share = share_cell(comparisons[env, method, "trpo"].shares["max_return"])
            else:
                maxima, higher, as_paper, share = "pending", "pending", "pending", "pending"
            lines.append(
                f"| {env} | {q_max} / {t_max} | {paper_order} | {LABELS[method]} | {maxima} | {higher} | {as_paper} "
                f"| {share} | {q_episodes} / {t_episodes} | {sooner} | {crossed or 'pending'} |"
            )
    paper_higher = [env for env in LAUNCH_ENVS if paper_max_order(env) == "TR-c-Q-Prop"]
    lines += ["", paper_order_summary(paper_higher, paper_order_agreements(groups)), "", headline_markdown(groups)]
    return "\n".join(lines)


def paper_max_order(env: str) -> str:
    """:return: which of the paper's TR-c-Q-Prop and TRPO has the higher max average return on ``env`` (or "tie")"""
    _, paper = PAPER_TABLE1[short(env)]
    return order_cell(paper_figure(paper["TR-c-Q-Prop"][0]), paper_figure(paper["TRPO"][0]), ("TR-c-Q-Prop", "TRPO"))


@dataclass(frozen=True)
class LineOrder:
    """A line of ours against our TRPO on one domain, by the mean over the seeds of the max average return."""

    line_max: float
    trpo_max: float
    #: the line's label (:data:`LABELS`), "TRPO" or "tie"
    higher: str
    #: whether the order is the paper's order of TR-c-Q-Prop and TRPO on the domain
    as_paper: bool
    #: the finished seeds of the line and of TRPO on the domain
    seeds: int
    trpo_seeds: int


def line_order(groups: dict[tuple[str, str], list[dict[str, Any]]], env: str, method: str) -> LineOrder | None:
    """:return: ``method`` against TRPO on ``env`` by the mean max return, None where either has no finished run"""
    ours, theirs = groups.get((env, method), []), groups.get((env, "trpo"), [])
    if not ours or not theirs:
        return None
    line_max = float(np.mean([row["max_return"] for row in ours]))
    trpo_max = float(np.mean([row["max_return"] for row in theirs]))
    higher = order_cell(line_max, trpo_max, (LABELS[method], "TRPO"))
    paper = paper_max_order(env)
    as_paper = [higher == LABELS[method], higher == "tie"] == [paper == "TR-c-Q-Prop", paper == "tie"]
    return LineOrder(line_max, trpo_max, higher, as_paper, len(ours), len(theirs))


def paper_order_agreements(groups: dict[tuple[str, str], list[dict[str, Any]]]) -> dict[str, list[tuple[str, bool]]]:
    """:return: by line of :data:`PAPER_ORDER_LINES`, (domain, whether its order is the paper's) where both have runs"""
    agreements: dict[str, list[tuple[str, bool]]] = defaultdict(list)
    for env in LAUNCH_ENVS:
        for method in PAPER_ORDER_LINES:
            order = line_order(groups, env, method) if runs_on(method, env) else None
            if order is not None:
                agreements[method].append((env, order.as_paper))
    return agreements


#: The paper's headline domain: its abstract's and its Table 1's largest gain of Q-Prop over TRPO.
HEADLINE_ENV = "Humanoid-v5"


def names_or_none(envs: list[str]) -> str:
    """:return: the domains' short names joined, "none" for none"""
    return ", ".join(short(env) for env in envs) or "none"


def paper_headline() -> tuple[str, str, float]:
    """:return: the paper's max average returns of TR-c-Q-Prop and TRPO on :data:`HEADLINE_ENV`, as printed, and
    the ratio of the two (a lower bound: TR-c-Q-Prop's is printed as ``>3492``)"""
    _, paper = PAPER_TABLE1[short(HEADLINE_ENV)]
    q_max, t_max = paper["TR-c-Q-Prop"][0], paper["TRPO"][0]
    return q_max, t_max, paper_figure(q_max) / paper_figure(t_max)


def at_least(ratio: float) -> str:
    """:return: ``ratio`` rounded down to one decimal, so that "times it or more" stays true"""
    return f"{floor(ratio * 10) / 10:.1f}"


def headline_markdown(groups: dict[tuple[str, str], list[dict[str, Any]]]) -> str:
    """:return: the sentence on the headline domain: the paper's max returns beside ours, each line's mean over seeds"""
    q_max, t_max, ratio = paper_headline()
    ours = []
    for method in METHODS:
        runs = groups.get((HEADLINE_ENV, method), [])
        if runs:
            seeds = "1 seed" if len(runs) == 1 else f"{len(runs)} seeds"
            ours.append(f"{LABELS[method]} {mean_std([row['max_return'] for row in runs])} ({seeds})")
        elif runs_on(method, HEADLINE_ENV):
            ours.append(f"{LABELS[method]} pending")
    return (
        f"The headline, {short(HEADLINE_ENV)}: in the paper TR-c-Q-Prop's max average return is above "
        f"{q_max.lstrip('>')} against TRPO's {t_max} ({at_least(ratio)} times it or more), in up to 30k episodes (of "
        f"order 1e7 steps). Ours at {STEPS:,} steps, max average return (mean ± std): " + ", ".join(ours) + "."
    )


def agreement_phrase(compared: list[tuple[str, bool]]) -> str:
    """:return: of (domain, whether a line's order is the paper's), "N of M domains with runs of both (...), not on ...\""""
    same = [env for env, agrees in compared if agrees]
    other = [env for env, agrees in compared if not agrees]
    domains = "domain" if len(compared) == 1 else "domains"
    text = f"{len(same)} of {len(compared)} {domains} with runs of both ({names_or_none(same)})"
    return text + (f", not on {names_or_none(other)}" if other else "")


def paper_order_summary(paper_higher: list[str], agreements: dict[str, list[tuple[str, bool]]]) -> str:
    """:return: the sentences under :func:`paper_order_markdown`'s table: where the orders agree, and the caveats"""
    text = (
        f"In the paper's Table 1, TR-c-Q-Prop's max average return is above TRPO's on {len(paper_higher)} of "
        f"{len(DOMAINS)} domains ({names_or_none(paper_higher)}). "
    )
    for method, compared in agreements.items():
        text += (
            f"Ours at {STEPS:,} steps, {LABELS[method]} against TRPO (mean over the seeds): the paper's order on "
            f"{agreement_phrase(compared)}. "
        )
    if not agreements:
        text += "No domain has finished runs of QProp and TRPO yet. "
    return text + (
        "The paper's figures are each the best of a hyperparameter sweep, on the v1 tasks, in the first 30k episodes "
        "(up to 30M steps; its Humanoid runs were of order 1e7 steps); ours are one setting per domain (the YAMLs), on "
        "the v5 tasks, at 1M steps. So an order at 1M says whether the paper's ranking holds where a user trains, not "
        "whether its numbers do; an order of means over 3 seeds can be noise (the column of seed pairs says how clear "
        "each is: the share of the pairs, a seed of ours and a seed of TRPO, in which ours has the higher max return)."
    )


#: The comparisons the verdict states, in its order, as (method, baseline) of :data:`COMPARISONS`.
VERDICT_COMPARISONS = [("qprop", "trpo"), ("qprop", "ppo"), ("qprop-paper-code", "trpo"), ("qprop-paper-code", "qprop")]
#: The per-run number by which the verdict orders two methods on a domain: the sample-efficiency number.
VERDICT_SCORE = "curve_mean"
#: The lines as the verdict's sentences name them.
PROSE = {**LABELS, "qprop-paper-code": "QProp with the paper's code behaviour"}
#: What the verdict says of a line where it first names it.
PROSE_NOTES = {"qprop-paper-code": " (biased: the original code's scaling and critic order, conservative eta)"}
#: The verdict tells two lines apart where chance alone makes as many domains clear with at most this probability.
CLEAR_LEVEL = 0.05
#: The verdict calls a control variate inert where its variance ratio is within this share of 1 on every domain.
INERT_WITHIN = 0.01


@dataclass(frozen=True)
class ClearOrder:
    """One comparison of :data:`VERDICT_COMPARISONS` over the domains on :data:`VERDICT_SCORE`: where it is clear."""

    #: (domain, seeds of the method, seeds of the baseline) where every seed of the method is above every one of the
    #: baseline (share of pairs 1.00), and where every one is below (0.00)
    ahead: list[tuple[str, int, int]]
    behind: list[tuple[str, int, int]]
    #: (domain, share of pairs) elsewhere
    unclear: list[tuple[str, float]]
    #: the domains both run on without finished, comparable runs of both yet
    pending: list[str]
    #: per compared domain, the probability that chance alone makes it clear where the two do not differ: 2 / C(n + m,
    #: n), that n seeds of one are all above, or all below, m of the other, all orders of the n + m runs alike
    chances: list[float]

    @property
    def compared(self) -> int:
        """:return: the number of domains compared"""
        return len(self.ahead) + len(self.behind) + len(self.unclear)

    @property
    def clear(self) -> int:
        """:return: the number of domains where the order is clear"""
        return len(self.ahead) + len(self.behind)

    @property
    def expected(self) -> float:
        """:return: the number of compared domains that chance alone makes clear, on average"""
        return float(sum(self.chances))

    @property
    def chance(self) -> float:
        """:return: the probability that chance alone makes at least :attr:`clear` of the domains clear"""
        return at_least_tail(self.chances, self.clear)

    @property
    def apart(self) -> bool:
        """:return: whether more domains are clear than chance alone makes, at :data:`CLEAR_LEVEL`"""
        return self.clear > 0 and self.chance <= CLEAR_LEVEL


def at_least_tail(probabilities: list[float], k: int) -> float:
    """:return: the probability that at least ``k`` of independent events of ``probabilities`` happen (the tail of
    the Poisson binomial distribution, by its recursion over the events)"""
    counts = np.zeros(len(probabilities) + 1)
    counts[0] = 1.0
    for p in probabilities:
        counts[1:] = counts[1:] * (1 - p) + counts[:-1] * p
        counts[0] *= 1 - p
    return float(counts[k:].sum())


def clear_order(
    comparisons: dict[tuple[str, str, str], Comparison], method: str, baseline: str, column: str = VERDICT_SCORE
) -> ClearOrder:
    """:return: ``method`` against ``baseline`` on ``column`` over the domains that both run on"""
    ahead: list[tuple[str, int, int]] = []
    behind: list[tuple[str, int, int]] = []
    unclear: list[tuple[str, float]] = []
    pending: list[str] = []
    chances: list[float] = []
    for env in LAUNCH_ENVS:
        if not (runs_on(method, env) and runs_on(baseline, env)):
            continue
        comparison = comparisons.get((env, method, baseline))
        share = None if comparison is None else comparison.shares[column]
        if comparison is None or share is None:
            pending.append(env)
            continue
        n, m = comparison.counts[column]
        chances.append(2 / comb(n + m, n))
        if share == 1.0:
            ahead.append((env, n, m))
        elif share == 0.0:
            behind.append((env, n, m))
        else:
            unclear.append((env, share))
    return ClearOrder(ahead, behind, unclear, pending, chances)


def seeded(domains: list[tuple[str, int, int]], brief: bool = False) -> str:
    """
    :param brief: the seed counts only where a side has fewer than :data:`SEEDS`
    :return: the domains with their seed counts, ``Ant (2 x 3 seeds)``, "none" for none
    """
    return (
        ", ".join(short(env) + ("" if brief and min(n, m) >= len(SEEDS) else f" ({n} x {m} seeds)") for env, n, m in domains)
        or "none"
    )


def probability_text(p: float) -> str:
    """:return: a probability with two decimals, or one significant digit below 0.01 (``0.003``)"""
    return f"{p:.2f}" if p >= 0.01 else f"{p:.1g}"


def chance_text(order: ClearOrder, brief: bool = False) -> str:
    """
    :param brief: without the mean number that chance makes clear (for the verdict's first sentences)
    :return: how many of the compared domains are clear, and how likely chance alone makes as many clear
    """
    if order.compared == 1:
        return (
            f"{order.clear} of 1 domain clear; chance alone, were the two alike, makes it clear with probability "
            f"{probability_text(order.chances[0])}"
        )
    average = "" if brief else f" ({order.expected:.1f} on average)"
    return (
        f"{order.clear} of {order.compared} domains clear; chance alone, were the two alike, makes at least as many "
        f"clear with probability {probability_text(order.chance)}{average}"
    )


def pooled_text(summary: dict[str, Any], method: str, baseline: str) -> str | None:
    """
    :return: the aggregate's probability of improvement of ``method`` over ``baseline`` (curve mean, final return),
        where each interval lies against 0.5, and the runs it pools; None where the aggregate has no such statistic
    """
    improvements = {(r["score"], r["method"], r["baseline"]): r for r in summary.get("probability_of_improvement", [])}
    texts = []
    for score, name in (("curve_mean", "the curve mean"), ("final_return", "the final return")):
        record = improvements.get((score, method, baseline))
        if record is None:
            return None
        side = "above" if record["ci_low"] > 0.5 else "below" if record["ci_high"] < 0.5 else "including"
        texts.append(f"{analyze.interval_text(record)} on {name} (the interval {side} 0.5)")
    envs, methods = summary["envs"], summary["methods"]
    seeds = {tuple(methods[line]["seeds"][env]) for line in (method, baseline) for env in envs}
    runs = sorted({methods[line]["runs_per_env"] for line in (method, baseline)})
    n, m = methods[method]["runs_per_env"], methods[baseline]["runs_per_env"]
    pooled = (
        f"seeds {', '.join(str(seed) for seed in seeds.pop())} of each"
        if len(seeds) == 1
        else f"{n} {'run' if n == 1 else 'runs'} of {PROSE[method]} and {m} of {PROSE[baseline]} per domain"
    )
    boot = summary["bootstrap"]
    run_word = "run" if runs[0] == 1 else "runs"
    coarse = f", coarse with {runs[0]} {run_word} per domain" if runs[0] < analyze.FEW_RUNS else ""
    domains = "domain" if len(envs) == 1 else "domains"
    return (
        f"Pooled over the {len(envs)} {domains} ({pooled}, as many as each has on every domain; {boot['confidence']:.0%} "
        f"stratified bootstrap intervals{coarse}): P({PROSE[method]} > {PROSE[baseline]}) " + ", ".join(texts) + "."
    )


@dataclass(frozen=True)
class ControlVariate:
    """What a QProp line's control variate did, per domain with runs: the means over the runs of each run's mean."""

    #: Var(A_hat - eta A_bar) / Var(A_hat), corr(A_hat, A_bar) and the mean eta, by domain
    ratio: dict[str, float]
    corr: dict[str, float]
    eta: dict[str, float]

    @property
    def inert(self) -> bool:
        """:return: whether the variance ratio is within :data:`INERT_WITHIN` of 1 on every domain"""
        return all(abs(value - 1) <= INERT_WITHIN for value in self.ratio.values())


def control_variate_of(results: list[dict[str, Any]], method: str = "qprop") -> ControlVariate | None:
    """:return: what ``method``'s control variate did (its logged diagnostics, finite values only), None without runs"""
    means: dict[str, dict[str, float]] = {"ratio": {}, "corr": {}, "eta": {}}
    keys = {"ratio": "train/cv_variance_ratio", "corr": "train/corr_adv_taylor", "eta": "train/eta_optimal_mean"}
    for env in LAUNCH_ENVS:
        runs = [r for r in results if r["env"] == env and method_of(r) == method]
        for name, key in keys.items():
            values = [v for v in (analyze.run_diagnostic(r, key) for r in runs) if v is not None and np.isfinite(v)]
            if values:
                means[name][env] = float(np.mean(values))
    if not means["ratio"] or not means["corr"]:
        return None
    return ControlVariate(means["ratio"], means["corr"], means["eta"])


def value_range(values: dict[str, float], digits: int) -> str:
    """:return: the lowest and highest of ``values``, ``0.999 to 1.006``"""
    return f"{min(values.values()):.{digits}f} to {max(values.values()):.{digits}f}"


def control_variate_summary(cv: ControlVariate, method: str = "qprop") -> str:
    """:return: the range over the domains of what ``method``'s control variate did, and what that does not say"""
    text = (
        f"{PROSE[method]}'s control variate (the YAML's eta) left {value_range(cv.ratio, 3)} of the advantage's "
        "variance (per domain, the mean over the runs of Var(A_hat - eta A_bar) / Var(A_hat), A_hat the GAE advantage "
        "and A_bar the critic's Taylor term; 1 removes nothing, above 1 adds), with corr(A_hat, A_bar) "
        f"{value_range(cv.corr, 3)}" + (f" and a mean eta of {value_range(cv.eta, 2)}" if cv.eta else "")
    )
    if cv.inert:
        return text + (
            f": within {INERT_WITHIN:.0%} of 1 on every domain with runs ({len(cv.ratio)} of {len(LAUNCH_ENVS)}). So "
            "Q-Prop's variance reduction, what its critic is for, did not happen at this budget. The critic's analytic "
            "term (eta times its action gradient) is still in each update; what it changed at 1M was measured on Ant alone, "
            "against QProp with eta = 0 (docs/benchmarks/ant_ablation.md; at 300k steps the YAML's eta and eta = 0 were "
            "within the seeds' spread: docs/benchmarks/optimal_eta.md)."
        )
    lowest, highest = min(cv.ratio, key=cv.ratio.__getitem__), max(cv.ratio, key=cv.ratio.__getitem__)
    text += f"; it removed the most on {short(lowest)} ({1 - cv.ratio[lowest]:.1%} of it)"
    return text + (f" and added the most on {short(highest)} ({cv.ratio[highest] - 1:.1%})." if cv.ratio[highest] > 1 else ".")


def untuned_cells(yamls: dict[str, Path] | None = None) -> list[tuple[str, str]]:
    """:return: (baseline, domain) of the baseline entries (default :data:`BASELINE_YAMLS`) that their YAML's comment
    does not mark "(tuned", or that have no entry (see :func:`settings_markdown`)"""
    texts = {algo: path.read_text() for algo, path in (yamls or BASELINE_YAMLS).items()}
    return [(algo, env) for algo in texts for env in LAUNCH_ENVS if "(tuned" not in (entry_comment(texts[algo], env) or "")]


def in_short(orders: dict[tuple[str, str], ClearOrder], cv: ControlVariate | None, headline: LineOrder | None) -> str:
    """:return: the verdict's first lines, a list: per comparison whether it is clear beyond chance, the control
    variate, the headline domain"""
    parts = []
    noted: set[str] = set()  # the lines named so far, the first time with their note (PROSE_NOTES)
    for (method, baseline), order in orders.items():
        if not order.compared:
            continue
        first, second = PROSE[method] + PROSE_NOTES.get(method, "") * (method not in noted), PROSE[baseline]
        noted.add(method)
        found = [
            (side, seeded(domains, brief=True))
            for side, domains in (("ahead", order.ahead), ("behind", order.behind))
            if domains
        ]
        sides = [f"{side} on {envs}" for side, envs in found]
        if order.apart:  # "QProp is ahead of PPO on Hopper and behind on HalfCheetah", "... is behind TRPO on ..."
            side, envs = found[0]
            sides[0] = f"{side}{' of' * (side == 'ahead')} {second} on {envs}"
            parts.append(f"{first} is {' and '.join(sides)}: {chance_text(order, brief=True)}")
        else:  # the first side names whose it is: "QProp ahead on Ant; behind on ..."
            if sides:
                sides[0] = f"{PROSE[method]} {sides[0]}"
            where = "; ".join([*sides, chance_text(order, brief=True)])
            parts.append(f"{first} and {second} are not told apart beyond chance: {where}")
    if cv is not None and cv.inert:
        parts.append(
            f"QProp's control variate changed the advantage's variance by under {INERT_WITHIN:.0%} on every domain "
            f"({value_range(cv.ratio, 3)} of it)"
        )
    if headline is not None:
        ratio = headline.line_max / headline.trpo_max
        parts.append(
            f"on {short(HEADLINE_ENV)}, the paper's headline, QProp's max return at {STEPS:,} steps is {ratio:.2f} times "
            f"TRPO's ({headline.seeds} x {headline.trpo_seeds} seeds), where the paper's, at of order 1e7 steps, was "
            f"{at_least(paper_headline()[2])} times or more"
        )
    return ("In short:\n\n" + "\n".join(f"- {part[0].upper()}{part[1:]}." for part in parts)) if parts else ""


def verdict_markdown(
    rows: list[dict[str, Any]], results: list[dict[str, Any]], summary: dict[str, Any], brief: bool = False
) -> str:
    """
    :param brief: only the lead and "In short" (:func:`in_short`), the README's verdict
    :return: the verdict, generated from the runs that have finished: how many it rests on and the baseline cells
        nobody tuned; in short; per comparison of :data:`VERDICT_COMPARISONS` the domains where one line is ahead of
        the other on every seed pair, behind on every one, in no clear order, and how many chance alone makes clear,
        with the pooled probability of improvement; what the control variate did; whether the paper's Table 1 (its
        order, its headline) holds at 1M
    """
    names = set(grid_names())
    done = sum(f"{row['algo']}_{row['env']}_s{row['seed']}" in names for row in rows)
    if done == len(names):
        lead = f"From all {len(names)} runs of the grid ({len(SEEDS)} seeds per cell, {STEPS:,} steps each)."
    else:
        lead = (
            f"From {done} of the grid's {len(names)} runs ({len(names) - done} pending: these sentences are generated "
            "and change as they land)."
        )
    untuned = defaultdict(list)
    for algo, env in untuned_cells():
        untuned[algo].append(env)
    lead += (
        " The curve mean is the mean of a run's evaluation curve over its budget, the sample-efficiency number. On a "
        "domain, a line is ahead of another where every seed of it has a higher curve mean than every seed of the "
        "other (the share of seed pairs won is 1.00), behind where every one is lower (0.00), and in no clear order "
        "otherwise (the share in brackets). Baseline cells whose settings nobody tuned (their YAML comments): "
        + "; ".join(f"{PROSE[algo]} on {names_or_none(envs)}" for algo, envs in untuned.items())
        + " (a baseline's loss there says less)."
    )
    comparisons = domain_comparisons(rows)
    groups = groups_of(rows)
    orders = {pair: clear_order(comparisons, *pair) for pair in VERDICT_COMPARISONS}
    cv = control_variate_of(results)
    headline_orders = {method: line_order(groups, HEADLINE_ENV, method) for method in PAPER_ORDER_LINES}
    lines = [lead, "", in_short(orders, cv, headline_orders["qprop"])]
    if brief:
        return "\n".join(lines)
    lines.append("")
    noted: set[str] = set()
    for (method, baseline), order in orders.items():
        note = PROSE_NOTES.get(method, "") if method not in noted else ""
        noted.add(method)
        parts = [f"ahead on {seeded(order.ahead)}", f"behind on {seeded(order.behind)}"] if order.compared else []
        if order.unclear:
            parts.append("no clear order on " + ", ".join(f"{short(env)} ({share:.2f})" for env, share in order.unclear))
        if order.pending:
            parts.append(f"pending on {names_or_none(order.pending)}")
        text = f"- **{PROSE[method]}{note} against {PROSE[baseline]}**: " + "; ".join(parts) + "."
        if order.compared:
            chance = chance_text(order)
            text += f" {chance[0].upper()}{chance[1:]}."
        pooled = pooled_text(summary, method, baseline)
        lines.append(text + (f" {pooled}" if pooled else ""))
    if cv is not None:
        lines.append(f"- **The control variate**: {control_variate_summary(cv)}")
    agreements = paper_order_agreements(groups)
    q_max, t_max, ratio = paper_headline()
    headlines = []
    for method in PAPER_ORDER_LINES:
        order = headline_orders[method]
        if order is not None:
            headlines.append(
                f"{PROSE[method]}'s max return is {order.line_max / order.trpo_max:.2f} times TRPO's "
                f"({order.line_max:.0f} against {order.trpo_max:.0f})"
            )
        elif runs_on(method, HEADLINE_ENV):
            headlines.append(f"{PROSE[method]}: pending")
    orders_text = "; ".join(f"for {PROSE[method]} on {agreement_phrase(compared)}" for method, compared in agreements.items())
    lines.append(
        "- **The paper's Table 1 at 1M steps**: by the mean max average return, the paper's order of TR-c-Q-Prop (its "
        "conservative Q-Prop with TRPO updates) and TRPO holds "
        + (orders_text or "on no domain yet (none has finished runs of both)")
        + ". An order of two means over 3 seeds or fewer can be noise (the report's paper-order table has the seed "
        "pairs), and the paper's figures are each the best of a sweep on the v1 tasks in up to 30k episodes. Its "
        f"headline, {short(HEADLINE_ENV)}: TR-c-Q-Prop's max return {at_least(ratio)} times TRPO's or more ({q_max} "
        f"against {t_max}, of order 1e7 steps); at {STEPS:,} steps " + "; ".join(headlines) + "."
    )
    return "\n".join(lines)


#: A block of a page that :func:`fill_blocks` fills: ``<!-- table1: NAME -->``, its text, ``<!-- /table1 -->``.
PAGE_BLOCK = re.compile(r"(?P<open><!-- table1: (?P<name>[a-z]+) -->\n)(?P<body>.*?)(?P<close><!-- /table1 -->)", re.S)


def comparisons_compact_markdown(rows: list[dict[str, Any]]) -> str:
    """
    :return: per domain and comparison of :data:`COMPARISONS`, the share of seed pairs won on the curve mean and on
        the final return, with the seed counts ("pending" where either side has no finished run; "-" where the
        method does not run on the domain): the README's short form of :func:`comparisons_markdown`
    """
    comparisons = domain_comparisons(rows)
    lines = [
        "| Domain | " + " | ".join(f"{LABELS[method]} > {LABELS[baseline]}" for method, baseline in COMPARISONS) + " |",
        "|---|" + "---:|" * len(COMPARISONS),
    ]
    for env in LAUNCH_ENVS:
        cells = []
        for method, baseline in COMPARISONS:
            comparison = comparisons.get((env, method, baseline))
            if not (runs_on(method, env) and runs_on(baseline, env)):
                cells.append("-")
            elif comparison is None:
                cells.append("pending")
            else:
                shares = " / ".join(share_cell(comparison.shares[column]) for column in ("curve_mean", "final_return"))
                cells.append(f"{shares} ({comparison.seeds} x {comparison.baseline_seeds})")
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def fill_blocks(text: str, blocks: dict[str, str]) -> str:
    """
    :param blocks: by name, the text of the blocks of that name (the report's: ``comparisons``,
        :func:`comparisons_compact_markdown`; ``verdict``, :func:`verdict_markdown`; ``brief``, its lead and "In short")
    :return: ``text`` with each block that :data:`PAGE_BLOCK` marks filled with its text
    :raises ValueError: a block whose name ``blocks`` does not have (before the page changes)
    """
    unknown = sorted({match["name"] for match in PAGE_BLOCK.finditer(text)} - set(blocks))
    if unknown:
        raise ValueError(f"unknown <!-- table1: NAME --> block(s) {', '.join(unknown)}; known: {', '.join(blocks)}")
    return PAGE_BLOCK.sub(lambda match: f"{match['open']}{blocks[match['name']]}\n{match['close']}", text)


#: Where in a run :func:`control_variate_markdown` reads the critic's diagnostics: its first and its last 200k steps.
EARLY_LATE = 200_000
#: QProp's logged control-variate diagnostics (``train_log`` keys) in that table, as (key, heading, windows): the
#: windows of the run over which each is averaged, of "all", "early" (the first EARLY_LATE steps), "late" (the last).
CONTROL_VARIATE = [
    ("train/corr_adv_taylor", "corr(A_hat, A_bar)", ("all", "early", "late")),
    ("train/cv_variance_ratio", "Var(A_hat - eta A_bar) / Var(A_hat)", ("all", "late")),
    ("train/eta_optimal_mean", "mean eta", ("all",)),
    ("train/eta_active_fraction", "share of samples with eta != 0", ("all",)),
]


def control_variate_markdown(results: list[dict[str, Any]]) -> str:
    """
    :return: per domain and QProp line, what the critic's control variate did over each run (Eq. 11's terms, as
        ``QProp._log_iteration`` logs them): each run's mean over its iterations in a window, then mean ± std over
        the seeds
    """
    windows = {"all": (0.0, float("inf")), "early": (0.0, float(EARLY_LATE)), "late": (STEPS - EARLY_LATE, float("inf"))}
    names = {"all": "run", "early": f"first {EARLY_LATE // 1000}k", "late": f"last {EARLY_LATE // 1000}k"}
    columns = [
        (key, f"{heading}, {names[window]}", windows[window]) for key, heading, spans in CONTROL_VARIATE for window in spans
    ]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for result in results:
        method = method_of(result)
        if method.startswith("qprop"):
            groups[(result["env"], method)].append(result)
    lines = [
        "| Domain | Line | Seeds | " + " | ".join(heading for _, heading, _ in columns) + " |",
        "|---|---|---:|" + "---:|" * len(columns),
    ]
    for env in LAUNCH_ENVS:
        for method in ordered_methods({method for domain, method in groups if domain == env}):
            runs = groups[(env, method)]
            cells = []
            for key, _, span in columns:
                values = [v for v in (analyze.run_diagnostic(run, key, span) for run in runs) if v is not None]
                cells.append(mean_std(values, digits=3))
            lines.append(f"| {env} | {method} | {len(runs)} | " + " | ".join(cells) + " |")
    if len(lines) == 2:
        return "No QProp run has finished yet."
    lines += [
        "",
        "Per run the mean over its policy iterations of the logged value in the window, then mean ± std over the "
        'seeds ("-" where a line does not log it: the conservative eta of qprop-paper-code has no optimal eta). '
        "corr(A_hat, A_bar): the batch's correlation between the GAE advantage and the critic's Taylor term; "
        "Var(A_hat - eta A_bar) / Var(A_hat): the share of the advantage's variance left after the control variate "
        "(Eq. 11), below 1 where it removes variance, above 1 where it adds some; mean eta: the cross-fitted "
        "optimal eta of the YAML's `eta_mode: optimal` (DESIGN.md; each fold's eta estimated on the other folds and "
        "clipped to [0, 1]), averaged over the folds; share of samples with eta != 0: of the batch, those whose "
        "fold's eta is above 0 (for qprop-paper-code, whose conservative eta is 1 where A_hat A_bar > 0 and 0 "
        "elsewhere, the share of samples where it is 1). A ratio near 1 with eta well above 0 means that the "
        "critic's term is in the estimator but removes no variance from it: its mean is the policy gradient, as "
        "without the critic, and its noise is no smaller. qprop-paper-code's ratio does not compare with the "
        "others': its conservative eta subtracts A_bar only where A_hat A_bar > 0, and there (A_hat - A_bar)^2 < "
        "A_hat^2 whenever |A_bar| < 2 |A_hat|, so it lowers the variance through the same choice of samples by "
        "their sampled action that biases it.",
    ]
    return "\n".join(lines)


def cost_markdown(rows: list[dict[str, Any]], results: list[dict[str, Any]]) -> str:
    """:return: the cost per run, per domain and method: wall-clock and CPU seconds, env steps per second, CPU s per 1M"""
    lines = [
        "| Domain | Method | Runs | Wall s per run | CPU s per run | Env steps per wall s | CPU s per 1M steps |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for (env, method), runs in groups_of(rows).items():
        cpu = [row["cpu_s"] for row in runs if row["cpu_s"] is not None]
        rate = [row["timesteps"] / row["wall_s"] for row in runs]
        per_million = [row["cpu_s"] / row["timesteps"] * 1e6 for row in runs if row["cpu_s"] is not None]
        lines.append(
            f"| {env} | {method} | {len(runs)} | {mean_std([row['wall_s'] for row in runs], 0)} | {mean_std(cpu, 0)} "
            f"| {mean_std(rate, 0)} | {mean_std(per_million, 0)} |"
        )
    described = "; ".join(
        f"{name} ({count} run{'s' if count > 1 else ''})"
        for name, count in Counter(
            f"{r['machine'].get('cpu_model')}, {r['machine'].get('cpu_count')} cores, {r['machine'].get('platform')}"
            for r in results
        ).items()
    )
    lines += [
        "",
        f"Mean ± std over the seeds; {mujoco_of(results)}; machine: {described}. Each run is one single-threaded process "
        "(CPU seconds: user + system of the run's process tree, from `os.wait4`). Wall-clock is what a user waits; it "
        "is noisy here, because the runs share their machine with other work (two runs of this grid at a time, "
        "beside other benchmark grids), so CPU seconds is the steadier figure of what a run costs.",
    ]
    return "\n".join(lines)


def random_references(path: Path) -> dict[str, tuple[float, float]]:
    """:return: the aggregate's normalisation per env: (random policy's mean return, the paper's threshold)"""
    if not path.is_file():
        return {}
    scores = read_json(path)["scores"]
    return {env: (info["mean"], threshold_for(env)) for env, info in scores.items() if threshold_for(env) is not None}


def measure_random(path: Path, envs: list[str] = DOMAINS, episodes: int = RANDOM_EPISODES) -> None:
    """Write the mean return of a uniformly random policy over ``episodes`` episodes (seeds 0, 1, ...) of each env."""
    scores = {}
    for env_id in envs:
        env = gym.make(env_id)
        env.action_space.seed(0)
        returns = []
        for episode in range(episodes):
            env.reset(seed=episode)
            total, done = 0.0, False
            while not done:
                _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
        env.close()
        scores[env_id] = {"mean": float(np.mean(returns)), "std": float(np.std(returns, ddof=1)), "returns": returns}
    data = {
        "what": f"uniformly random actions (action_space.sample(), seeded 0), {episodes} episodes, reset seeds "
        f"0..{episodes - 1}",
        "command": "python -m benchmarks.table1 --measure-random",
        "versions": versions(),
        "scores": scores,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1) + "\n")


def performance_profile(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """
    :param scores: normalised scores ``(n_runs, n_tasks)``
    :param taus: thresholds
    :return: at each tau the fraction of all runs on all tasks that score above it (rliable's
        ``library.score_distributions``; with as many runs on every task, the per-task fractions averaged over tasks)
    """
    return (scores[:, :, None] > taus).mean(axis=(0, 1))


def performance_profiles(summary: dict[str, Any], path: Path, reps: int) -> bool:
    """
    Plot rliable's performance profiles of the aggregate's normalised scores into ``path``: per method, the fraction
    of runs whose score exceeds tau (:func:`performance_profile`), with a 95% stratified bootstrap band (percentile,
    as ``rliable.library.create_performance_profile``). One panel per score.

    :return: whether there was anything to plot
    """
    if "skipped" in summary:
        return False
    keys = list(summary["scores"])
    fig = Figure(figsize=(6 * len(keys), 4.2))
    rng = np.random.default_rng(0)
    for ax, key in zip(fig.subplots(1, len(keys), squeeze=False)[0], keys, strict=True):
        matrices = {method: np.asarray(scores) for method, scores in summary["normalised_scores"][key].items()}
        pooled = np.concatenate([m.ravel() for m in matrices.values()])
        taus = np.linspace(min(0.0, pooled.min()), max(1.0, pooled.max()) * 1.05, 201)

        for method, matrix in matrices.items():
            boots = np.array([performance_profile(analyze.stratified_resample(matrix, rng), taus) for _ in range(reps)])
            low, high = np.percentile(boots, [2.5, 97.5], axis=0)
            color = COLORS.get(method)
            ax.plot(
                taus,
                performance_profile(matrix, taus),
                color=color,
                label=f"{method} ({matrix.shape[0]} run{'s' if matrix.shape[0] > 1 else ''} per domain)",
            )
            ax.fill_between(taus, low, high, color=color, alpha=0.2, linewidth=0)
        ax.set_title(f"{summary['scores'][key]}, over {len(summary['envs'])} domain(s)")
        ax.set_xlabel("normalised score tau (0: random policy, 1: the paper's threshold)")
        ax.set_ylabel("fraction of runs with score > tau")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def plot_curves(results: list[dict[str, Any]], path: Path) -> None:
    """Plot the seven domains' learning curves (mean ± 1 std across seeds, one line per method) into ``path``."""
    fig = Figure(figsize=(18, 8.5))
    axes = fig.subplots(2, 4).ravel()
    for ax, env in zip(axes, DOMAINS, strict=False):
        groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for result in results:
            if result["env"] == env:
                groups[method_of(result)].append(result)
        analyze.draw_curves(ax, groups, "std", threshold_for(env), colors=COLORS)
        ax.set_title(env)
        if not groups:
            ax.text(0.5, 0.5, "no finished run yet", transform=ax.transAxes, ha="center", va="center")
        ax.legend(fontsize="x-small")
    axes[-1].axis("off")
    axes[-1].text(
        0.0,
        0.5,
        f"Mean eval return across seeds,\nband ±1 sample std across seeds;\n{mujoco_of(results)}, v5 tasks,\n"
        f"{STEPS:,} steps, evaluations every {EVAL_FREQ:,};\ndotted: the paper's threshold",
        transform=axes[-1].transAxes,
        va="center",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def shown_path(path: Path) -> str:
    """:return: ``path`` relative to the repository root where it lies inside it, else as given"""
    resolved = path.resolve()
    return str(resolved.relative_to(ROOT)) if resolved.is_relative_to(ROOT) else str(path)


def final_max_cell(runs: list[dict[str, Any]]) -> str:
    """:return: the runs' final return (their max average return), each mean ± std over the seeds; pending if none"""
    if not runs:
        return "pending"
    return f"{mean_std([row['final_return'] for row in runs])} ({mean_std([row['max_return'] for row in runs])})"


def alternatives_markdown(rows: list[dict[str, Any]], results: list[dict[str, Any]], base: Path) -> str:
    """
    :param base: the report's folder (its links are relative to it)
    :return: rl-zoo3's published TD3 and SAC and this project's TD3 at 300k, beside our final returns at 1M
    """
    groups = groups_of(rows)
    ours = ["qprop", "trpo", "ppo"]
    td3 = {}
    summary_path = TD3_REFERENCE / "summary.csv"
    if summary_path.is_file():
        with summary_path.open() as file:
            td3 = {row["env"]: row for row in csv.DictReader(file) if row["method"] == "td3"}
    match = re.search(r"mujoco ([\w.]+)", (TD3_REFERENCE / "table.md").read_text()) if td3 else None
    lines = [
        "| Domain | "
        + "".join(f"ours: {m}, final (max) at 1M | " for m in ours)
        + "rl-zoo3 TD3 (theirs) | rl-zoo3 SAC (theirs) | this project's TD3 at 300k: final (max), curve mean |",
        "|---|" + "---:|" * (len(ours) + 3),
    ]
    for env in DOMAINS:
        name = short(env)
        cells = [final_max_cell(groups.get((env, method), [])) for method in ours]
        for algo in ("td3", "sac"):
            found = ZOO_BENCHMARK.get((algo, f"{name}-v3"))
            cells.append(f"{found[0]:.1f} ± {found[1]:.1f} ({name}-v3, {found[2]})" if found else "-")
        reference = td3.get(env)
        cells.append(
            f"{float(reference['final_return_mean']):.1f} ({float(reference['max_return_mean']):.1f}), "
            f"{float(reference['curve_mean_mean']):.1f}"
            if reference
            else "-"
        )
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Ours: v5 tasks, {mujoco_of(results)}, final return (mean of the last 3 evaluations) and max average return, "
        "mean ± std over seeds. rl-zoo3's (theirs): from "
        + ZOO_SOURCE
        + ": one trained agent per row, evaluated after training (n_timesteps: 1M, Humanoid 2M) for about 150,000 "
        "steps, deterministic; mean ± std of the return over those evaluation episodes (not over seeds). Their tasks "
        "are the v3 versions (mujoco-py; the file names no MuJoCo version), whose rewards differ in details from v5; "
        "it has no Reacher row for TD3 or SAC. This project's TD3 at 300k: one seed (0) of SB3's TD3 with rl-zoo3's "
        "MuJoCo settings on the v5 tasks, "
        + (f"mujoco {match.group(1)}" if match else "mujoco ?")
        + f", from [td3_reference/summary.csv]({os.path.relpath(summary_path, base)}) (see "
        f"[td3_reference.md]({os.path.relpath(DOCS / 'td3_reference.md', base)})); not run for this report.",
    ]
    return "\n".join(lines)


def zoo_baselines_markdown(rows: list[dict[str, Any]], results: list[dict[str, Any]]) -> str:
    """
    :return: our TRPO and PPO runs beside rl-zoo3's published agents of the same algorithm and settings: whether our
        baselines reach what rl-zoo3 reports for them
    """
    groups = groups_of(rows)
    baselines = list(ZOO_BASELINE_COMMITS)
    lines = [
        "| Domain | " + " | ".join(f"ours: {m}, final (max) | rl-zoo3 {m.upper()} (theirs)" for m in baselines) + " |",
        "|---|" + "---:|" * (2 * len(baselines)),
    ]
    notes = []
    for env in DOMAINS:
        name = short(env)
        cells = []
        for method in baselines:
            cells.append(final_max_cell(groups.get((env, method), [])))
            found = ZOO_BENCHMARK.get((method, f"{name}-v3"))
            mark = ""
            if found and (method, env) in ZOO_BASELINE_NOTES:
                ranges = [
                    f"seed {r['seed']} from {span[0]:.0f} to {span[1]:.0f}"
                    for r in sorted(results, key=lambda r: r["seed"])
                    if r["env"] == env and method_of(r) == method and (span := episode_length_range(r)) and span[0] < span[1]
                ]
                ours = (
                    f" (ours: the mean length of the training episodes per {LENGTH_WINDOW // 1000}k steps ranged, "
                    + ", ".join(ranges)
                    + ")"
                    if ranges
                    else ""
                )
                notes.append(f"{method.upper()} on {name}: {ZOO_BASELINE_NOTES[(method, env)]}{ours}")
                mark = f" [{len(notes)}]"
            if found and env in ZOO_TASK_NOTES:
                text = f"{name}: {ZOO_TASK_NOTES[env]}"
                if text not in notes:  # one note for both baselines' rows
                    notes.append(text)
                mark += f" [{notes.index(text) + 1}]"
            cells.append(f"{found[0]:.1f} ± {found[1]:.1f}{mark}" if found else "-")
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    commits = ", ".join(f"{m.upper()}'s in {c} ({d})" for m, (c, d) in ZOO_BASELINE_COMMITS.items())
    lines += [
        "",
        f"Ours: v5 tasks, {mujoco_of(results)}, final return (mean of the last 3 evaluations) and max average return, "
        "mean ± std over seeds, as in Table 1. rl-zoo3's (theirs): from "
        + ZOO_SOURCE
        + ": one trained agent per row (1M steps, one seed), evaluated after training for about 150,000 steps, "
        "deterministic; mean ± std over those evaluation episodes, not over seeds, so a lucky or unlucky seed is "
        f"not visible in it. Their rows were added with {commits}, and their agents were trained with the entries "
        "of rl-zoo3's YAMLs at those commits: the v3 keys hold the values of the v4 keys that our trpo.yml and "
        "ppo.yml copy, compared key by key"
        + (", except where a note says otherwise." if notes else ".")
        + " Their tasks are the v3 versions (mujoco-py), ours v5, whose rewards and observations differ from v3's in "
        "details (Gymnasium's version history of each task lists them); neither Reacher (only ReacherBulletEnv) "
        "nor Humanoid has a row for TRPO or PPO. "
        "Where the tasks differ in details only, a cell of ours well below theirs says that the baseline, as run "
        "here, is weaker than rl-zoo3 found it"
        + (
            f" (on {', '.join(env.split('-v')[0] for env in ZOO_TASK_NOTES)} the task differs more: see its note)."
            if ZOO_TASK_NOTES
            else "."
        ),
    ]
    lines += ["", *(f"[{i}] {text}." for i, text in enumerate(notes, 1))] if notes else []
    return "\n".join(lines)


#: The baselines' YAMLs: each entry's comment names the rl-zoo3 key it was copied from, and whether that was tuned.
BASELINE_YAMLS = {"trpo": ROOT / "hyperparams" / "trpo.yml", "ppo": ROOT / "hyperparams" / "ppo.yml"}


def entry_comment(text: str, env: str) -> str | None:
    """:return: the comment lines directly above ``env``'s top-level key in a YAML file's text, joined ("" where it has
    none), or None where the file has no entry for ``env``"""
    lines = text.splitlines()
    for index, line in enumerate(lines):
        if line.startswith(f"{env}:"):
            start = index
            while start > 0 and lines[start - 1].startswith("#"):
                start -= 1
            return " ".join(comment.lstrip("#").strip() for comment in lines[start:index])
    return None


def settings_markdown(yamls: dict[str, Path] = BASELINE_YAMLS) -> str:
    """:return: per domain, where each baseline's settings come from, as its YAML entry's comment says"""
    texts = {algo: path.read_text() for algo, path in yamls.items()}
    lines = ["| Domain | " + " | ".join(f"{algo}: hyperparams/{path.name}" for algo, path in yamls.items()) + " |"]
    lines.append("|---|" + "---|" * len(yamls))
    for env in LAUNCH_ENVS:
        cells = []
        for algo in yamls:
            comment = entry_comment(texts[algo], env)
            cells.append("no entry: rl-zoo3's own" if comment is None else comment or "(no comment)")
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    return "\n".join(
        [
            "Each method runs its YAML's entry for the domain (`python -m sb3_qprop.zoo train --algo <algo> --env "
            "<env>`, the budget set by `-n`). TRPO's and PPO's entries are rl-zoo3 2.9.2's, copied unchanged from its "
            "v4 (or v2) keys, which rl-zoo3 does not apply to v5 ids; where rl-zoo3 has no tuned entry, the baseline "
            "runs untuned, and a loss of it there says less. QProp's entries (hyperparams/qprop.yml) carry the keys "
            "they share with TRPO's entry, gamma included. Each entry's provenance, as its comment in the file says:",
            "",
            *lines,
        ]
    )


def constraints_markdown(results: list[dict[str, Any]], path: Path = CONSTRAINTS) -> str:
    """:return: the constraints file, its install command, and whether the runs' versions match its pins"""
    text = path.read_text()
    header = [line.lstrip("# ").rstrip() for line in text.splitlines() if line.startswith("#")]
    pins = pinned_versions(path)
    mismatches = set()
    for result in results:
        for package, version in result.get("versions", {}).items():
            pinned = pins.get(normalised_package(package))
            if pinned is not None and version.split("+")[0] != pinned:
                mismatches.add(f"{result['name']}: {package} {version} (pinned {pinned})")
    lines = [
        f"The package versions of the Table 1 runs are pinned in `{path.relative_to(ROOT)}`. " + " ".join(header[:2]),
        "",
        "```bash",
        *(line for line in header[2:] if line.strip()),
        "```",
        "",
    ]
    versions = analyze.unique([r.get("versions", {}) for r in results])
    lines += ["Versions the runs recorded:", ""] + ["- " + ", ".join(f"{k} {v}" for k, v in v.items()) for v in versions]
    if mismatches:
        lines += ["", "Runs whose versions differ from the pins:", ""] + [f"- {m}" for m in sorted(mismatches)]
    elif results:
        lines += ["", "Every recorded version of a pinned package matches its pin."]
    return "\n".join(lines)


def sources_markdown(results: list[dict[str, Any]]) -> str:
    """:return: the commits the runs ran from (their recorded ``git``), with how many runs each"""
    counts: dict[str, int] = defaultdict(int)
    for result in results:
        info = result.get("git") or {}
        commit = info.get("commit", "?")[:10] + (" (dirty: the tree had uncommitted changes)" if info.get("dirty") else "")
        counts[commit] += 1
    if not counts:
        return "No finished run yet."
    return (
        "Source commits of the runs: " + "; ".join(f"{commit}: {n} run{'s' * (n != 1)}" for commit, n in counts.items()) + "."
    )


#: How a pending run's CPU seconds are estimated: from the CPU seconds per 1M steps of the finished runs that share
#: the first of these with it (a test of the finished run's key and the pending run's), among the grid's own runs by
#: (method, env) or by (algorithm, env), the runs of the other grids (``--throughput-records``) by (algorithm, env),
#: or both by (algorithm, env).
BASES: dict[str, tuple[str, Callable[[tuple[str, str], tuple[str, str]], bool]]] = {
    "the same method and domain": ("grid", lambda done, pending: done == pending),
    "the same algorithm and domain in this grid": ("grid_algo", lambda done, pending: done == pending),
    "the same algorithm and domain in the other grids": ("other", lambda done, pending: done == pending),
    "all algorithms on the domain": ("both", lambda done, pending: done[1] == pending[1]),
    "the algorithm on the other domains": ("both", lambda done, pending: done[0] == pending[0]),
    "all finished runs": ("both", lambda done, pending: True),
}
#: Other grids whose runs (same machine, same package versions) estimate the cost of a step where this grid has no
#: finished run of the algorithm and domain yet: the 300k comparisons of the optimal eta and of the PPO update.
THROUGHPUT_RECORDS = [DOCS / "optimal_eta" / "runs", DOCS / "ppo_update" / "runs"]


def algo_of(method: str) -> str:
    """:return: the algorithm of one of the grid's methods (``qprop`` for ``qprop-paper-code``), as run.py names it"""
    return run.split_method(method, [*run.QPROP_ALGOS, "trpo", "ppo"])[0]


def cpu_per_million(results: list[dict[str, Any]], by_algo: bool = False) -> dict[tuple[str, str], list[float]]:
    """
    :param by_algo: key the runs by their algorithm (``qprop`` for any QProp variant), not by their method
    :return: the CPU seconds per 1M env steps of the finished runs, by (method or algorithm, env)
    """
    per_million: dict[tuple[str, str], list[float]] = defaultdict(list)
    for result in results:
        if result.get("cpu_time_s") and result.get("trained_timesteps"):
            key = (result["algo"], result["env"]) if by_algo else name_domain(result["name"])
            per_million[key].append(result["cpu_time_s"] / result["trained_timesteps"] * 1e6)
    return per_million


def estimate_cpu_seconds(
    name: str,
    per_million: dict[tuple[str, str], list[float]],
    other_grids: dict[tuple[str, str], list[float]] | None = None,
) -> tuple[float | None, str]:
    """
    :param name: a run of the grid
    :param per_million: the CPU seconds per 1M env steps of the grid's finished runs, by (method, env)
    :param other_grids: the same of the other grids' runs, by (algorithm, env) (:func:`cpu_per_million`)
    :return: the run's estimated CPU seconds (None without any finished run) and its basis (a key of :data:`BASES`)
    """
    method, env = name_domain(name)
    algo = algo_of(method)
    grid_algo: dict[tuple[str, str], list[float]] = defaultdict(list)
    for (grid_method, grid_env), values in per_million.items():
        grid_algo[algo_of(grid_method), grid_env] += values
    both = defaultdict(list, {key: list(values) for key, values in grid_algo.items()})
    for key, values in (other_grids or {}).items():
        both[key] += values
    sources = {
        "grid": (per_million, (method, env)),
        "grid_algo": (grid_algo, (algo, env)),
        "other": (other_grids or {}, (algo, env)),
        "both": (both, (algo, env)),
    }
    for basis, (source_name, shares) in BASES.items():
        source, pending = sources[source_name]
        values = [v for key, vs in source.items() if shares(key, pending) for v in vs]
        if values:
            return float(np.mean(values)) * STEPS / 1e6, basis
    return None, "no finished run"


def plan_commands() -> list[str]:
    """:return: the run.py command of each entry of PLAN, from the repository root"""
    commands = []
    for algos, envs in PLAN:
        if algos == ["qprop-paper-code"]:  # QProp's variant "paper-code": the original code's scaling and order
            variant = f"--variants {PAPER_CODE_VARIANT}"
            commands.append(f"python -m benchmarks.run --algos qprop --envs {' '.join(envs)} {variant} {GRID_OPTIONS}")
        else:
            commands.append(f"python -m benchmarks.run --algos {' '.join(algos)} --envs {' '.join(envs)} {GRID_OPTIONS}")
    return commands


def progress_markdown(
    results: list[dict[str, Any]],
    results_dir: Path | None,
    other_results: list[dict[str, Any]] | None = None,
    left_out: list[tuple[str, str]] | None = None,
) -> str:
    """
    :param results: the grid's finished runs (:func:`split_grid_runs`)
    :param other_results: finished runs of other grids on this machine, for the cost of the pending runs whose
        algorithm and domain the grid has not run yet
    :param left_out: the recorded runs left out of the report, with the reason (:func:`split_grid_runs`)
    :return: the grid in launch order (done, running, pending), its throughput and the core-hours left
    """
    done = {r["name"]: r for r in results}
    names = grid_names()
    running = set()
    if results_dir is not None and (results_dir / "runs").is_dir():
        running = {
            p.name
            for p in (results_dir / "runs").iterdir()
            if p.is_dir() and not (p / "result.json").is_file() and p.name not in done
        }
    per_million = cpu_per_million(results)
    other_grids = cpu_per_million(other_results or [], by_algo=True)

    lines = [
        f"The grid: {len(DOMAINS)} domains x 3 methods (qprop, trpo, ppo) x {len(SEEDS)} seeds, and qprop-paper-code on "
        f"{' and '.join(PAPER_CODE_ENVS)} x {len(SEEDS)} seeds: {len(names)} runs of {STEPS:,} env steps, an evaluation "
        f"({EVAL_EPISODES} deterministic episodes) every {EVAL_FREQ:,} steps. Launch order (run.py runs each command "
        "seed-major, so each seed of a domain has its three methods side by side; two runs at a time; from the "
        "repository root):",
        "",
        "```bash",
    ]
    lines += [*plan_commands(), "```", ""]
    status = {name: "done" if name in done else "running" if name in running else "pending" for name in names}
    counts = {kind: sum(s == kind for s in status.values()) for kind in ("done", "running", "pending")}
    lines.append(
        f"Progress: **{counts['done']} of {len(names)} done**, {counts['running']} running"
        + (
            f" (started and not finished: folders without result.json in `{os.path.relpath(results_dir, ROOT)}`, "
            "running, or interrupted and to be redone from scratch)"
            if running
            else ""
        )
        + f", {counts['pending']} pending."
        + (
            " Recorded runs left out of every table and figure, as not the grid's runs as it runs them: "
            + "; ".join(f"{name} ({why})" for name, why in sorted(left_out))
            + "."
            if left_out
            else ""
        )
    )
    rates = [(r["trained_timesteps"] / r["wall_time_s"], r) for r in results if r.get("trained_timesteps")]
    if per_million:
        lines += [
            "",
            "Measured throughput of the finished runs (mean ± std over them; env steps per wall-clock second, CPU "
            "seconds per 1M env steps):",
            "",
        ]
        lines += ["| Method | Domain | Runs | Env steps per wall s | CPU s per 1M steps |", "|---|---|---:|---:|---:|"]
        for (method, env), values in sorted(
            per_million.items(), key=lambda item: (DOMAINS.index(item[0][1]), method_sort_key(item[0][0]))
        ):
            steps_per_s = [rate for rate, r in rates if name_domain(r["name"]) == (method, env)]
            lines.append(f"| {method} | {env} | {len(values)} | {mean_std(steps_per_s, 0)} | {mean_std(values, 0)} |")
    remaining = [(name, *estimate_cpu_seconds(name, per_million, other_grids)) for name in names if status[name] != "done"]
    known = [seconds for _, seconds, _ in remaining if seconds is not None]
    bases = dict.fromkeys([*BASES, "no finished run"], 0)
    for _, _, basis in remaining:
        bases[basis] += 1
    if remaining:
        lines += [
            "",
            f"Left: {len(remaining)} runs (the started ones counted whole), an estimated **{sum(known) / 3600:.1f} "
            f"core-hours** (each run takes one core; {sum(known) / 3600 / 2:.1f} h of wall-clock on 2 free cores)"
            + (f" for the {len(known)} runs with an estimate" if len(known) < len(remaining) else "")
            + ". Each run's estimate is the CPU seconds per 1M steps of the finished runs of, in this order of "
            "preference: "
            + "; ".join(f"{basis} ({count} runs)" for basis, count in bases.items() if count)
            + ". The other grids are "
            + (", ".join(f"`{os.path.relpath(path, ROOT)}`" for path in THROUGHPUT_RECORDS) if other_results else "none")
            + " (300k-step runs on this machine, evaluated every 10k steps, twice as often as here, so their "
            "evaluations weigh a little more in their cost per step; QProp's runs there had other eta modes, whose "
            "cost is the same)."
            + (
                " Where no run of the grids has the domain, the estimate comes from other domains, and it is low for "
                "Ant and Humanoid: a step of theirs costs more than one of Reacher or Hopper."
                if bases.get("the algorithm on the other domains") or bases.get("all finished runs")
                else ""
            ),
        ]
    lines += [
        "",
        "<details><summary>Every run, in launch order</summary>",
        "",
        "| # | Run | Status | Wall s | CPU s |",
        "|---:|---|---|---:|---:|",
    ]
    for i, name in enumerate(names, start=1):
        result = done.get(name)
        wall = f"{result['wall_time_s']:.0f}" if result else ""
        cpu = f"{result['cpu_time_s']:.0f}" if result and result.get("cpu_time_s") else ""
        lines.append(f"| {i} | {name} | {status[name]} | {wall} | {cpu} |")
    lines += ["", "</details>"]
    return "\n".join(lines)


def sharding_markdown() -> str:
    """:return: how to spread the grid over machines and merge their records"""
    return "\n".join(
        [
            "On N machines, give each its share with `--shard K/N` (machine K of N takes the runs i of each command, "
            "in its launch order from 0, with i % N == K - 1) and its own record folder, e.g. on the second of four, "
            "each command of the plan with the shard:",
            "",
            "```bash",
            *(command.replace(RECORD_OPTION, f"--shard 2/4 {RECORD_OPTION}_2") for command in plan_commands()),
            "```",
            "",
            "then bring the record folders together and analyse them at once; a run found in several folders counts "
            "once when its results are the same, and the analysis refuses a run with different results in two "
            "folders (two machines ran it, or it was rerun: keep one):",
            "",
            "```bash",
            "python -m benchmarks.table1 --records docs/benchmarks/table1/runs docs/benchmarks/table1/runs_2",
            "```",
            "",
            "A run recorded in a `--record` folder counts as done there, so a command rerun on any machine with the "
            "same folder resumes the grid.",
        ]
    )


def load_grid(
    records: list[Path],
) -> tuple[list[dict[str, Any]], list[tuple[str, str]], list[dict[str, Any]], list[dict[str, Any]]]:
    """
    :param records: record folders (or results folders) of the runs, merged by :func:`benchmarks.common.load_results`
    :return: the grid's runs (of :data:`DOMAINS`, by :func:`split_grid_runs`), the runs it left out with the reason,
        analyze.py's table rows (per domain and method, in the paper's order) and the run rows (:func:`run_rows`)
    """
    results, left_out = split_grid_runs([r for r in load_results(records) if r["env"] in DOMAINS])
    table_rows = [row for row in analyze.summarize(results) if row["env"] in DOMAINS]
    table_rows.sort(key=lambda row: (DOMAINS.index(row["env"]), method_sort_key(row["method"])))
    return results, left_out, table_rows, run_rows(results)


def fill_page(text: str, table_rows: list[dict[str, Any]], rows: list[dict[str, Any]], verdict: str, brief: str) -> str:
    """
    :param verdict: the verdict (:func:`verdict_markdown`), for the blocks named ``verdict``
    :param brief: its lead and "In short" (``brief=True``), for the blocks named ``brief``
    :return: a page's text with its marked blocks filled: analyze.py's tables (:func:`benchmarks.analyze.fill_page`,
        "pending" in the cells not yet run), the shares of seed pairs won and the verdict (:func:`fill_blocks`)
    """
    blocks = {"comparisons": comparisons_compact_markdown(rows), "verdict": verdict, "brief": brief}
    return fill_blocks(analyze.fill_page(text, table_rows, missing="pending"), blocks)


def report(
    records: list[Path],
    report_path: Path,
    out: Path,
    results_dir: Path | None = None,
    reps: int = analyze.BOOTSTRAP_REPS,
    throughput_records: list[Path] | None = None,
    pages: list[Path] | None = None,
) -> list[Path]:
    """
    Write the Table 1 report, summary.csv, aggregate.json and the figures, and fill the tables that ``pages`` mark.

    :param records: record folders (or results folders) of the runs, merged by :func:`benchmarks.common.load_results`
    :param results_dir: run.py's results folder of the grid here, to tell running runs from pending ones (optional)
    :param throughput_records: record folders of other grids, for the cost of the pending runs (see
        :func:`progress_markdown`); those that do not exist are skipped
    :return: the written files
    """
    results, left_out, table_rows, rows = load_grid(records)
    references = random_references(out / "random_scores.json")
    present = {(row["env"], row["algo"]) for row in rows}
    # the aggregate: qprop, trpo and ppo on the domains where all three have finished runs
    shared = [env for env in DOMAINS if all((env, method) in present for method in AGGREGATE_METHODS)]
    waiting = {
        env: [method for method in AGGREGATE_METHODS if (env, method) not in present] for env in DOMAINS if env not in shared
    }
    aggregated = [r for r in results if r["env"] in shared and method_of(r) in AGGREGATE_METHODS]
    summary = (
        analyze.aggregate(aggregated, references, reps)
        if aggregated
        else {"skipped": f"no domain has finished runs of all of {', '.join(AGGREGATE_METHODS)} yet", "left_out": []}
    )
    for env, info in summary.get("normalisation", {}).items():
        if env in references:
            info["source"] = "random policy (random_scores.json) / the paper's threshold"
    verdict = verdict_markdown(rows, results, summary)
    brief = verdict_markdown(rows, results, summary, brief=True)
    # the pages' blocks, before any file is written (a malformed one stops the report); cells not yet run: pending
    filled = {page: fill_page(page.read_text(), table_rows, rows, verdict, brief) for page in pages or []}
    existing = [path for path in (throughput_records or []) if path.is_dir()]
    other_results = [r for r in load_results(existing) if r["env"] in DOMAINS] if existing else []
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "summary.csv", out / "aggregate.json", out / "curves.png"]
    write_summary(rows, out / "summary.csv")
    plot_curves(results, out / "curves.png")
    (out / "aggregate.json").write_text(json.dumps(summary, indent=1) + "\n")
    if performance_profiles(summary, out / "performance_profiles.png", reps):
        written.append(out / "performance_profiles.png")
    link = os.path.relpath(out, report_path.parent)  # the report's links to the files in ``out``
    runner_commands = analyze.unique([rerunnable(r["runner_command"], result_root(r)) for r in results])
    sections = [
        "# Table 1: QProp, TRPO and PPO on the seven MuJoCo domains of Gu et al. (2017)",
        "",
        "Generated by `python -m benchmarks.table1` from the recorded runs in "
        + ", ".join(f"`{shown_path(path)}/`" for path in records)
        + " (nothing in it is typed by hand; rerun the command to refresh it). Files: "
        f"[summary.csv]({link}/summary.csv) (one row per run: `timesteps` the env steps it trained, `final_return` the "
        "mean of its last 3 evaluations within the budget, `curve_mean` empty where its evaluations stop early, "
        "`steps_to_threshold` empty where it never reached the threshold, `wall_s` its wall-clock seconds), "
        f"[aggregate.json]({link}/aggregate.json), "
        f"[curves.png]({link}/curves.png), [performance_profiles.png]({link}/performance_profiles.png), "
        f"[random_scores.json]({link}/random_scores.json).",
        "",
        "## Where QProp wins and where it loses",
        "",
        verdict,
        "",
        "## Plan and progress",
        "",
        progress_markdown(results, results_dir, other_results, left_out),
        "",
        "### Many machines",
        "",
        sharding_markdown(),
        "",
        "## The exact environment",
        "",
        constraints_markdown(results),
        "",
        sources_markdown(results),
        "",
        "Runner commands of the recorded runs (from the repository root):",
        "",
        "```bash",
        *runner_commands,
        "```",
        "",
        "## Settings",
        "",
        settings_markdown(),
        "",
        "### Our baselines beside rl-zoo3's published agents",
        "",
        zoo_baselines_markdown(rows, results),
        "",
        "## Table 1, per domain",
        "",
        table1_markdown(rows, results),
        "",
        "## Sample efficiency and final return",
        "",
        "Per domain and method, over the seeds (analyze.py's table; mean of the evaluation curve: the area under "
        "the eval-return curve from 0 to the budget over the budget, the sample-efficiency number; final return: "
        f"the mean of a run's last {analyze.N_FINAL_EVALS} evaluations within the budget, as analyze.py defines it); "
        f"{mujoco_of(results)}:",
        "",
        analyze.markdown_table(table_rows) if table_rows else "No finished run yet.",
        "",
        "Each seed (the rows of summary.csv, with the training episodes to threshold and the CPU seconds):",
        "",
        per_seed_markdown(rows),
        "",
        "## Where each method wins and loses, per domain",
        "",
        comparisons_markdown(rows),
        "",
        "## Does the paper's Table 1 hold at 1M steps?",
        "",
        paper_order_markdown(rows),
        "",
        "## What QProp's control variate did",
        "",
        control_variate_markdown(results),
        "",
        "## Cost per run",
        "",
        cost_markdown(rows, results),
        "",
        "## Learning curves",
        "",
        f"![Learning curves of the seven domains]({link}/curves.png)",
        "",
        analyze.aggregate_markdown(summary).replace("## Aggregate over envs", "## Aggregate over the domains", 1),
        "Normalisation: 0 is a uniformly random policy's mean return over "
        f"{RANDOM_EPISODES} episodes of the v5 task (measured once, `python -m benchmarks.table1 --measure-random`, "
        "into random_scores.json), 1 is the paper's threshold of the domain, for every domain alike: fixed ends, so "
        "the scores do not move as the grid fills in, and a score above 1 is a run past the threshold. The "
        "probability of improvement does not depend on the normalisation, the IQM and the profiles do. "
        f"The aggregate covers qprop, trpo and ppo on the domains where all three have finished runs ({mujoco_of(results)}): "
        + (", ".join(shared) if shared else "none yet")
        + f" ({len(shared)} of {len(DOMAINS)}"
        + (
            "; waiting: " + "; ".join(f"{env} for {', '.join(methods)}" for env, methods in waiting.items()) + ")."
            if waiting
            else ")."
        )
        + " qprop-paper-code, run on "
        + " and ".join(PAPER_CODE_ENVS)
        + " only, is outside it by design: the tables above compare it per domain.",
        "",
    ]
    if (out / "performance_profiles.png").is_file() and "skipped" not in summary:
        sections += [
            "Performance profiles (rliable): the fraction of runs whose normalised score exceeds tau, per domain and "
            "then averaged over the domains, with 95% stratified bootstrap bands. The thresholds are not equally hard "
            "(Swimmer's 90 is passed far more easily than the others): where a profile stays above 0 for large tau, "
            "that is mostly the runs of the domains whose threshold is low, Swimmer's above all:",
            "",
            f"![Performance profiles]({link}/performance_profiles.png)",
            "",
        ]
    sections += ["## What users pick instead", "", alternatives_markdown(rows, results, report_path.parent), ""]
    report_path.write_text("\n".join(sections))
    for page, text in filled.items():
        page.write_text(text)
    return [report_path, *written, *filled]


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--records",
        nargs="+",
        type=Path,
        default=[DOCS / "table1" / "runs"],
        help="record folders of run.py --record (or results folders), merged",
    )
    parser.add_argument("--report", type=Path, default=DOCS / "table1.md", help="the markdown report")
    parser.add_argument("--out", type=Path, default=DOCS / "table1", help="folder of summary.csv, aggregate.json, figures")
    parser.add_argument(
        "--results",
        type=Path,
        default=RESULTS / "table1",
        help="run.py's results folder of the grid on this machine, only to tell running runs from pending ones",
    )
    parser.add_argument("--bootstrap-reps", type=int, default=analyze.BOOTSTRAP_REPS, help="bootstrap resamples")
    parser.add_argument(
        "--throughput-records",
        nargs="*",
        type=Path,
        default=THROUGHPUT_RECORDS,
        help="record folders of other grids on this machine, for the cost of the runs not yet finished here",
    )
    parser.add_argument(
        "--page",
        nargs="*",
        type=Path,
        default=[ROOT / "README.md"],
        metavar="PAGE",
        help='markdown pages whose tables marked <!-- analyze: COLUMN envs=ENV,... [digits=N] METHOD="LABEL" ... --> '
        "... <!-- /analyze --> (and <!-- table1: comparisons|verdict|brief --> ... <!-- /table1 -->: the shares of seed "
        "pairs won, the verdict, its lead and In short) "
        "to fill in place from the grid's runs, 'pending' where a cell has none yet (default: the README's; none with "
        "a bare --page)",
    )
    parser.add_argument(
        "--measure-random", action="store_true", help="measure the random policy's scores into OUT/random_scores.json"
    )
    args = parser.parse_args(argv)
    if args.measure_random:
        measure_random(args.out / "random_scores.json")
        print(args.out / "random_scores.json")
        return 0
    try:
        written = report(
            args.records, args.report, args.out, args.results, args.bootstrap_reps, args.throughput_records, args.page
        )
    except ValueError as error:
        raise SystemExit(str(error)) from error
    for path in written:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
