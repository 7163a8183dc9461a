"""
Benchmark runner: QProp vs sb3-contrib TRPO vs SB3 PPO through rl-zoo3 (``python -m sb3_qprop.zoo train``).

Every (algo, env, seed[, variant]) of the grid runs as its own single-threaded subprocess with the same step budget
and evaluation protocol (rl-zoo3's ``EvalCallback``: every ``--eval-freq`` env steps, ``--eval-episodes``
deterministic episodes on a separate eval env), into its own folder ``RESULTS/runs/<name>/`` with
``name = <algo>[-<variant>]_<env>_s<seed>`` (the algorithm is the longest known name the ``<algo>[-<variant>]`` part
starts with, see :func:`split_method`; ``qprop-ppo`` is an algorithm, QProp with PPO's update, not a variant)::

    RESULTS/runs/<name>/
        stdout.log, stderr.log        output of the zoo process
        <algo>/<env>_1/               rl-zoo3's log folder (evaluations.npz, <rank>.monitor.csv, model zip, <env>/config.yml)
        result.json                   written last, only after a successful run (see ``collect_result``)

Resumable: a run whose ``result.json`` exists is skipped, a run folder without it (interrupted or failed) is deleted
and the run redone from scratch, so a partial run is never read. With ``--record DIR`` every finished run's
``result.json`` is also copied to ``DIR/<name>.json``, and a run recorded there counts as done: a grid that spans
several machines or sessions keeps its finished runs in a folder that is committed, while the rl-zoo3 folders
(models, logs) stay in the git-ignored results folder.

Many machines: ``--shard K/N`` runs only the runs ``i`` of the grid (in launch order, counted from 0) with
``i % N == K - 1``; give each machine its own ``--results`` (and ``--record``) folder, and pass all the folders to
``python -m benchmarks.analyze --results``.

Example (the main comparison, from the repository root)::

    python -m benchmarks.run --algos qprop trpo ppo --envs Hopper-v5 HalfCheetah-v5 Walker2d-v5 --seeds 0 1 2 --steps 300000
"""

import argparse
import contextlib
import csv
import datetime
import fcntl
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from benchmarks.common import (
    RESULTS,
    ROOT,
    command_line,
    final_return,
    max_return,
    read_json,
    record_of,
    write_json,
)
from benchmarks.machine import machine, versions
from benchmarks.train_log import parse_tables

#: QProp ablation (``--ablation``): control-variate variants and the authors' scaling of the analytic term.
#: Values are rl-zoo3 ``--hyperparams`` items, which rl-zoo3 evaluates as Python: strings need inner quotes.
ABLATION_VARIANTS = {
    "none": ["eta_mode:'none'"],
    "standard": ["eta_mode:'standard'"],
    "conservative": ["eta_mode:'conservative'"],
    "aggressive": ["eta_mode:'aggressive'"],
    "original-scaling": ["eta_mode:'conservative'", "analytic_scaling:'original'"],
}

#: The prefix of a run's item that is a keyword argument of the environment, not a hyperparameter:
#: ``env.KEY:VALUE`` goes to rl-zoo3's ``--env-kwargs KEY:VALUE``, its own option for the keyword arguments of the
#: training and the evaluation envs alike (an ``env_kwargs`` key of ``--hyperparams`` reaches rl-zoo3 2.9.2's
#: evaluation env only through :func:`sb3_qprop.zoo.patch_eval_env_kwargs`).
ENV_KWARG = "env."


#: The per-iteration training diagnostics that go into every result.json (``train_log``), where the run logged them.
TRAIN_LOG_KEYS = (
    "train/eta_optimal_mean",
    "train/eta_optimal_std",
    "train/eta_active_fraction",
    "train/corr_adv_taylor",
    "train/cv_variance_ratio",
    "train/nu",
    "train/kl_divergence",
    "train/kl_divergence_loss",  # sb3-contrib TRPO's name of it
    "train/clip_fraction",
    "train/approx_kl",
    "train/std",
    "train/explained_variance",
)

#: QProp's rl-zoo3 algorithms (``sb3_qprop.zoo.fallback.FALLBACKS``, which tests/test_benchmarks_smoke.py checks this
#: against): with :func:`split_method` they keep run names unambiguous where an algorithm's name holds the '-' of
#: ``<algo>-<variant>`` (no ``qprop`` variant may be named ``ppo`` or ``ppo-...``).
QPROP_ALGOS = ("qprop", "qprop-ppo")


@dataclass
class RunSpec:
    """One run of the grid."""

    algo: str
    env: str
    seed: int
    variant: str | None = None
    #: rl-zoo3 ``--hyperparams`` items (``key:python_expression``), in order; later keys win
    hyperparams: list[str] = field(default_factory=list)

    @property
    def method(self) -> str:
        """The method: ``<algo>[-<variant>]``."""
        return f"{self.algo}{'-' + self.variant if self.variant else ''}"

    @property
    def name(self) -> str:
        """Folder name: ``<algo>[-<variant>]_<env>_s<seed>``."""
        return f"{self.method}_{self.env}_s{self.seed}"


def log(message: str) -> None:
    """Print a time-stamped progress line (flushed, for background logs)."""
    print(f"[{datetime.datetime.now().strftime('%Y-%m-%d %H:%M:%S')}] {message}", flush=True)


def parse_variant(text: str) -> tuple[str, list[str]]:
    """
    :param text: ``name=key:value [key:value ...]`` (items separated by whitespace, so no spaces inside a value;
        ``env.KEY:VALUE`` for a keyword argument of the environment, see :data:`ENV_KWARG`)
    :return: the variant name and its items
    """
    name, sep, items = text.partition("=")
    if not sep or not name or "_" in name or "/" in name:
        raise ValueError(f"variant {text!r}: expected NAME=key:value [key:value ...] (NAME without '_' or '/')")
    hyperparams = items.split()
    for item in hyperparams:
        if ":" not in item or (item.startswith(ENV_KWARG) and item.index(":") == len(ENV_KWARG)):
            raise ValueError(f"variant {text!r}: item {item!r} is not key:value (or env.KEY:VALUE)")
    return name, hyperparams


def split_method(method: str, algos: Sequence[str]) -> tuple[str, str | None]:
    """
    :param method: ``<algo>[-<variant>]``, a run name's part before ``_<env>``
    :param algos: the algorithm names it may start with
    :return: the algorithm, the longest of ``algos`` that ``method`` is or starts with followed by '-', and the
        variant (None if ``method`` is the algorithm)
    """
    candidates = [algo for algo in algos if method == algo or method.startswith(f"{algo}-")]
    if not candidates:
        raise ValueError(f"method {method!r} starts with none of the algorithms {sorted(algos)}")
    algo = max(candidates, key=len)
    return algo, method[len(algo) + 1 :] or None


def split_algo_prefix(item: str) -> tuple[str | None, str]:
    """
    :param item: ``[ALGO/]key:value``
    :return: the algo (None: every algo) and the rl-zoo3 item ``key:value``
    """
    if ":" not in item:
        raise ValueError(f"--hyperparams item {item!r} is not [ALGO/]key:value")
    slash = item.find("/")
    if 0 <= slash < item.index(":"):
        algo = item[:slash]
        return (None if algo in ("", "*") else algo), item[slash + 1 :]
    return None, item


def merge_hyperparams(*groups: list[str]) -> list[str]:
    """
    :param groups: lists of ``key:value`` items
    :return: one item per key, the last one given for it winning (rl-zoo3 builds a dict the same way)
    """
    merged: dict[str, str] = {}
    for group in groups:
        for item in group:
            merged[item.split(":", 1)[0]] = item
    return list(merged.values())


def parse_shard(text: str) -> tuple[int, int]:
    """
    :param text: ``K/N`` with ``1 <= K <= N``
    :return: ``(K, N)``
    """
    index, sep, count = text.partition("/")
    try:
        k, n = int(index), int(count)
    except ValueError:
        k = n = 0
    if not sep or not 1 <= k <= n:
        raise ValueError(f"--shard {text!r}: expected K/N with 1 <= K <= N, e.g. 2/4")
    return k, n


def shard(runs: list[RunSpec], k: int, n: int) -> list[RunSpec]:
    """:return: the runs ``i`` (launch order, from 0) with ``i % n == k - 1``: shard ``k`` of ``n``"""
    return [run for i, run in enumerate(runs) if i % n == k - 1]


def build_grid(args: argparse.Namespace) -> list[RunSpec]:
    """
    :param args: parsed command line
    :return: the runs, in launch order (seed-major so that early results cover every algo and env)
    """
    extra: dict[str | None, list[str]] = {}
    for item in args.hyperparams:
        algo, hp = split_algo_prefix(item)
        extra.setdefault(algo, []).append(hp)
    variants = dict(ABLATION_VARIANTS) if args.ablation else {}
    variants.update(parse_variant(text) for text in args.variants)
    runs = []
    for seed in args.seeds:
        for env in args.envs:
            for algo in args.algos:
                base = merge_hyperparams(extra.get(None, []), extra.get(algo, []))
                if variants and algo in args.variant_algos:
                    for variant, hyperparams in variants.items():
                        runs.append(RunSpec(algo, env, seed, variant, merge_hyperparams(base, hyperparams)))
                else:
                    runs.append(RunSpec(algo, env, seed, None, base))
    algos = sorted({*QPROP_ALGOS, *args.algos})
    for run in runs:
        algo, variant = split_method(run.method, algos)
        if (algo, variant) != (run.algo, run.variant):
            raise ValueError(
                f"variant {run.variant!r} of {run.algo}: its runs ({run.name}) would read as algorithm {algo!r}"
                + (f", variant {variant!r}" if variant else "")
                + "; rename the variant"
            )
    names = [run.name for run in runs]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise ValueError(f"duplicate run names: {duplicates}")
    if args.shard:
        runs = shard(runs, *parse_shard(args.shard))
    return runs


def zoo_command(run: RunSpec, run_dir: Path, args: argparse.Namespace) -> list[str]:
    """
    :return: the ``python -m sb3_qprop.zoo train`` command of ``run``, logging into ``run_dir``
    """
    command = [
        sys.executable,
        "-m",
        "sb3_qprop.zoo",
        "train",
        "--algo",
        run.algo,
        "--env",
        run.env,
        "-n",
        str(args.steps),
        "--seed",
        str(run.seed),
        "-f",
        str(run_dir),
        "--eval-freq",
        str(args.eval_freq),
        "--eval-episodes",
        str(args.eval_episodes),
        "--n-eval-envs",
        "1",
        "--num-threads",
        "1",
        "--vec-env",
        "dummy",
        "--device",
        args.device,
    ]
    hyperparams, env_kwargs = split_env_kwargs(run.hyperparams)
    if hyperparams:
        command += ["--hyperparams", *hyperparams]
    if env_kwargs:
        command += ["--env-kwargs", *env_kwargs]
    return command


def split_env_kwargs(items: Sequence[str]) -> tuple[list[str], list[str]]:
    """
    :param items: a run's ``key:value`` items, ``env.KEY:VALUE`` among them for the env's keyword arguments
    :return: the rl-zoo3 ``--hyperparams`` items and the ``--env-kwargs`` items (``KEY:VALUE``), each in order
    """
    hyperparams = [item for item in items if not item.startswith(ENV_KWARG)]
    env_kwargs = [item[len(ENV_KWARG) :] for item in items if item.startswith(ENV_KWARG)]
    return hyperparams, env_kwargs


def git_info() -> dict[str, Any]:
    """:return: commit and dirty flag of the source checkout (empty if not a git checkout)"""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return {}
    return {"commit": commit.strip(), "dirty": bool(status.strip())}


def to_jsonable(value: Any) -> Any:
    """:return: ``value`` with containers converted recursively and anything not JSON-native as its ``str``"""
    if isinstance(value, dict):
        return {str(key): to_jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(item) for item in value]
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def read_monitor(log_dir: Path) -> tuple[dict[str, list], int]:
    """
    Training episodes from the Monitor csv files of the training env (``<rank>.monitor.csv``, one per sub-env).

    The sub-envs of a ``DummyVecEnv`` step in lockstep, so an episode that ends after ``c`` steps of its sub-env
    ends at ``n_envs * c`` total env steps; episodes are ordered by that, then by rank.

    :param log_dir: rl-zoo3's log folder of the run
    :return: ``{"timesteps", "episodes", "returns", "lengths"}`` (cumulative env steps and episode count at the end
        of each episode, its return and length), and ``n_envs``
    """
    files = sorted(log_dir.glob("*.monitor.csv"), key=lambda path: int(path.name.split(".")[0]))
    if not files:
        raise FileNotFoundError(f"no monitor csv in {log_dir}")
    n_envs = len(files)
    rows = []
    for rank, path in enumerate(files):
        with path.open() as file:
            next(file)  # JSON header line
            steps = 0
            for row in csv.DictReader(file):
                steps += int(row["l"])
                rows.append((n_envs * steps, rank, float(row["r"]), int(row["l"])))
    rows.sort()
    return {
        "timesteps": [row[0] for row in rows],
        "episodes": list(range(1, len(rows) + 1)),
        "returns": [row[2] for row in rows],
        "lengths": [row[3] for row in rows],
    }, n_envs


def train_log(run_dir: Path) -> dict[str, list[float | None]]:
    """
    :return: from the tables SB3's logger printed into the run's ``stdout.log``: ``time/total_timesteps`` of every
        table with training values, and each of :data:`TRAIN_LOG_KEYS` that the run logged, per table (None where a
        table lacks it)
    """
    path = run_dir / "stdout.log"
    tables = parse_tables(path.read_text(errors="replace")) if path.is_file() else []
    tables = [table for table in tables if "time/total_timesteps" in table and any(k.startswith("train/") for k in table)]
    log: dict[str, list[float | None]] = {"time/total_timesteps": [table["time/total_timesteps"] for table in tables]}
    for key in TRAIN_LOG_KEYS:
        if any(key in table for table in tables):
            log[key] = [table.get(key) for table in tables]
    return log


def collect_result(
    run: RunSpec,
    run_dir: Path,
    command: list[str],
    args: argparse.Namespace,
    wall_time: float,
    started_at: str,
    cpu_time: float | None = None,
) -> dict[str, Any]:
    """
    Read a finished run's rl-zoo3 outputs into the contents of its ``result.json``.

    :return: the result: run identity and settings, eval curve (``eval.timesteps``, ``eval.mean_returns``, per-episode
        ``eval.returns``), training episodes (see :func:`read_monitor`), hyperparameters as rl-zoo3 saved them,
        wall time, command lines, versions and machine
    """
    log_dirs = sorted((run_dir / run.algo).glob(f"{run.env}_*"))
    if len(log_dirs) != 1:
        raise RuntimeError(f"expected one rl-zoo3 log folder in {run_dir / run.algo}, found {len(log_dirs)}")
    log_dir = log_dirs[0]
    evaluations = np.load(log_dir / "evaluations.npz")
    episodes, n_envs = read_monitor(log_dir)
    config_path = log_dir / run.env / "config.yml"
    with config_path.open() as file:
        config = dict(yaml.load(file, Loader=yaml.UnsafeLoader))  # written by rl-zoo3 as an OrderedDict
    trained_timesteps = None
    with contextlib.suppress(OSError, KeyError, ValueError), zipfile.ZipFile(log_dir / f"{run.env}.zip") as archive:
        trained_timesteps = json.loads(archive.read("data"))["num_timesteps"]
    return {
        "name": run.name,
        "algo": run.algo,
        "variant": run.variant,
        "env": run.env,
        "seed": run.seed,
        "steps": args.steps,
        "trained_timesteps": trained_timesteps,
        "n_envs": n_envs,
        "eval_freq": args.eval_freq,
        "eval_episodes": args.eval_episodes,
        "deterministic_eval": True,
        "hyperparams_override": run.hyperparams,
        "hyperparams": to_jsonable(config),
        "eval": {
            "timesteps": evaluations["timesteps"].tolist(),
            "mean_returns": evaluations["results"].mean(axis=1).tolist(),
            "returns": evaluations["results"].tolist(),
            "ep_lengths": evaluations["ep_lengths"].tolist(),
        },
        "train_episodes": episodes,
        "train_log": train_log(run_dir),
        "wall_time_s": wall_time,
        # user + system CPU seconds of the zoo process and the processes it waited for (a critic process included)
        "cpu_time_s": cpu_time,
        "started_at": started_at,
        "finished_at": datetime.datetime.now().isoformat(timespec="seconds"),
        "command": shlex.join(command),
        "environment_variables": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
        "runner_command": shlex.join(command_line()),  # python -m benchmarks.run ... (older records: benchmarks/run.py)
        "root": str(ROOT),  # the zoo command's working directory: analyze.py writes its paths relative to it
        "zoo_log_dir": str(log_dir.relative_to(run_dir)),
        "versions": versions(),
        "machine": machine(),
        "git": git_info(),
    }


@dataclass
class Running:
    """A launched run."""

    run: RunSpec
    run_dir: Path
    command: list[str]
    process: subprocess.Popen
    start: float
    started_at: str
    files: list[Any]
    #: user + system CPU seconds (``os.wait4``'s rusage), set when the process has been reaped
    cpu_time: float | None = None


def reap(running: Running) -> bool:
    """
    Reap ``running``'s process if it has exited, recording its exit code and CPU time.

    :return: whether it has exited
    """
    if running.process.returncode is not None:
        return True
    pid, status, usage = os.wait4(running.process.pid, os.WNOHANG)
    if pid == 0:
        return False
    running.process.returncode = os.waitstatus_to_exitcode(status)
    running.cpu_time = usage.ru_utime + usage.ru_stime
    return True


def last_eval_step(run_dir: Path) -> str:
    """:return: the latest eval timestep of a running run, for heartbeat lines ("-" before the first eval)"""
    with contextlib.suppress(Exception):
        path = next(run_dir.glob("*/*/evaluations.npz"))
        with np.load(path) as evaluations:
            return f"last eval at {int(evaluations['timesteps'][-1])} steps: {float(evaluations['results'][-1].mean()):.1f}"
    return "no eval yet"


def launch(run: RunSpec, run_dir: Path, args: argparse.Namespace) -> Running:
    """Start the zoo subprocess of ``run`` (single-threaded), with its output logged in ``run_dir``."""
    run_dir.mkdir(parents=True)
    command = zoo_command(run, run_dir, args)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    (run_dir / "command.txt").write_text(shlex.join(command) + "\n")
    stdout = (run_dir / "stdout.log").open("w")
    stderr = (run_dir / "stderr.log").open("w")
    # Own session: a Ctrl-C in the runner's terminal reaches the runner only, which then stops its runs itself.
    process = subprocess.Popen(command, stdout=stdout, stderr=stderr, env=env, cwd=ROOT, start_new_session=True)
    started_at = datetime.datetime.now().isoformat(timespec="seconds")
    return Running(run, run_dir, command, process, time.time(), started_at, [stdout, stderr])


def finish(running: Running, args: argparse.Namespace) -> dict[str, Any] | None:
    """
    Collect a finished run and write its ``result.json``.

    :return: the result, or None if the run failed (its folder is kept, without ``result.json``, for inspection)
    """
    wall_time = time.time() - running.start
    for file in running.files:
        file.close()
    name = running.run.name
    if running.process.returncode != 0:
        tail = (running.run_dir / "stderr.log").read_text(errors="replace").strip().splitlines()[-5:]
        log(f"FAILED {name}: exit code {running.process.returncode} after {wall_time:.0f} s; stderr tail:")
        for line in tail:
            print(f"    {line}", flush=True)
        return None
    try:
        result = collect_result(
            running.run, running.run_dir, running.command, args, wall_time, running.started_at, running.cpu_time
        )
    except Exception as error:
        log(f"FAILED {name}: could not read its outputs: {error!r}")
        return None
    write_json(running.run_dir / "result.json", result)
    if args.record is not None:
        args.record.mkdir(parents=True, exist_ok=True)
        write_json(args.record / f"{name}.json", record_of(result), compact=True)
    returns = result["eval"]["mean_returns"]
    cpu = f" ({running.cpu_time:.0f} CPU s)" if running.cpu_time is not None else ""
    log(
        f"done {name} in {wall_time:.0f} s{cpu}: {len(returns)} evals, max eval {max_return(returns):.1f}, "
        f"final (last 3) {final_return(returns):.1f}, {len(result['train_episodes']['returns'])} training episodes"
    )
    return result


def backfill_train_log(run_dir: Path, record: Path | None) -> None:
    """Add ``train_log`` (from the run's ``stdout.log``) to a finished run's result.json, and its record, that lack it."""
    result_path = run_dir / "result.json"
    if not result_path.is_file():
        return
    result = read_json(result_path)
    if "train_log" in result:
        return
    result["train_log"] = train_log(run_dir)
    write_json(result_path, result)
    if record is not None and (record / f"{run_dir.name}.json").is_file():
        write_json(record / f"{run_dir.name}.json", record_of(result), compact=True)
    log(f"train_log added to {run_dir.name}")


def kept_result(run_dir: Path, record: Path | None) -> Path | None:
    """
    :param run_dir: a run's folder in the results folder
    :param record: the ``--record`` folder, if any
    :return: the result a run of the grid is done with: its ``result.json``, else its record
        ``RECORD/<name>.json``; None if it has neither (it is still to run)
    """
    if (run_dir / "result.json").is_file():
        return run_dir / "result.json"
    if record is not None and (record / f"{run_dir.name}.json").is_file():
        return record / f"{run_dir.name}.json"
    return None


def check_existing(run: RunSpec, result_path: Path, args: argparse.Namespace) -> dict[str, tuple[Any, Any]]:
    """
    Warn when a kept result was run with other settings than the ones asked for now. Only the settings are compared,
    not the command lines: a result's zoo command holds the paths of its machine, and its runner command the form the
    runner was started in (``python benchmarks/run.py`` before the benchmarks became a package, now ``python -m
    benchmarks.run``); a run recorded in either form counts as done.

    :return: the differing settings, ``key -> (kept, asked)`` (empty if none)
    """
    result = read_json(result_path)
    asked = {
        "steps": args.steps,
        "eval_freq": args.eval_freq,
        "eval_episodes": args.eval_episodes,
        "hyperparams_override": run.hyperparams,
    }
    diff = {key: (result.get(key), value) for key, value in asked.items() if result.get(key) != value}
    if diff:
        log(f"WARNING {run.name}: kept result.json differs from this command (kept, asked): {diff}")
    return diff


def build_parser() -> argparse.ArgumentParser:
    """:return: the parser of the command line"""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--algos", nargs="+", default=["qprop", "trpo", "ppo"], help="rl-zoo3 algorithms (qprop, qprop-ppo, trpo, ppo)"
    )
    parser.add_argument("--envs", nargs="+", default=["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"], help="environment ids")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="random seeds (one run each)")
    parser.add_argument("--steps", type=int, default=300_000, help="env steps per run (rl-zoo3 -n), the same for all")
    parser.add_argument("--eval-freq", type=int, default=10_000, help="evaluate every this many env steps")
    parser.add_argument("--eval-episodes", type=int, default=5, help="deterministic episodes per evaluation")
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (each single-threaded)")
    parser.add_argument("--results", type=Path, default=RESULTS, help="results folder (runs go to RESULTS/runs/)")
    parser.add_argument(
        "--variants",
        nargs="+",
        default=[],
        metavar="NAME=HYPERPARAMS",
        help="QProp variants, each 'NAME=key:value [key:value ...]' with rl-zoo3 --hyperparams items (evaluated as "
        "Python, so strings need inner quotes, e.g. \"none=eta_mode:'none'\"; env.KEY:VALUE items are keyword "
        "arguments of the training and evaluation envs, rl-zoo3's --env-kwargs); each replaces the plain run of the "
        "--variant-algos",
    )
    parser.add_argument(
        "--ablation",
        action="store_true",
        help="add the QProp ablation variants: " + ", ".join(f"{k}=({' '.join(v)})" for k, v in ABLATION_VARIANTS.items()),
    )
    parser.add_argument("--variant-algos", nargs="+", default=["qprop"], help="algorithms the variants apply to")
    parser.add_argument(
        "--hyperparams",
        nargs="+",
        default=[],
        metavar="[ALGO/]KEY:VALUE",
        help="extra rl-zoo3 --hyperparams items for every run, or only for ALGO's runs with the ALGO/ prefix "
        "(e.g. qprop/n_steps:256 ppo/n_steps:256); variants override them",
    )
    parser.add_argument("--device", default="cpu", help="PyTorch device of the runs")
    parser.add_argument("--heartbeat", type=float, default=600.0, help="seconds between status lines of running runs")
    parser.add_argument(
        "--record",
        type=Path,
        default=None,
        help="also copy each finished run's result.json to RECORD/<name>.json; a run recorded there counts as done",
    )
    parser.add_argument("--shard", default=None, metavar="K/N", help="run only shard K of N of the grid (see above)")
    parser.add_argument("--dry-run", action="store_true", help="print the runs and their commands, run nothing")
    parser.add_argument(
        "--backfill-train-log",
        action="store_true",
        help="add train_log to the finished runs' result.json (and records) that were written without it, run nothing",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """
    Run the grid.

    :param argv: command line arguments (default: ``sys.argv[1:]``)
    :return: exit status: 0 if every run has its result.json, 1 otherwise
    """
    parser = build_parser()
    args = parser.parse_args(argv)

    try:
        runs = build_grid(args)
    except ValueError as error:
        parser.error(str(error))
    runs_dir = args.results.resolve() / "runs"
    if args.dry_run:
        for run in runs:
            print(f"{run.name}: {shlex.join(zoo_command(run, runs_dir / run.name, args))}")
        return 0
    if args.backfill_train_log:
        for run in runs:
            backfill_train_log(runs_dir / run.name, args.record)
        return 0

    runs_dir.mkdir(parents=True, exist_ok=True)
    lock = (runs_dir / ".lock").open("w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        log(f"another run.py is using {runs_dir}; not starting")
        return 1

    pending = []
    n_skipped = 0
    for run in runs:
        run_dir = runs_dir / run.name
        kept = kept_result(run_dir, args.record)
        if kept is not None:
            check_existing(run, kept, args)
            n_skipped += 1
            continue
        if run_dir.exists():
            log(f"removing incomplete {run.name} (no result.json), it will be redone")
            shutil.rmtree(run_dir)
        pending.append(run)
    log(f"{len(runs)} runs: {n_skipped} done before, {len(pending)} to run, {args.jobs} at a time, into {runs_dir}")

    def stop(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    running: list[Running] = []
    n_done = n_failed = 0
    total = len(pending)
    start = last_heartbeat = time.time()
    try:
        while pending or running:
            while pending and len(running) < args.jobs:
                run = pending.pop(0)
                running.append(launch(run, runs_dir / run.name, args))
                log(f"start {run.name} ({n_done + n_failed + len(running)}/{total})")
            time.sleep(0.2)
            for item in [item for item in running if reap(item)]:
                running.remove(item)
                if finish(item, args) is None:
                    n_failed += 1
                else:
                    n_done += 1
            if running and time.time() - last_heartbeat >= args.heartbeat:
                last_heartbeat = time.time()
                for item in running:
                    log(f"running {item.run.name}: {time.time() - item.start:.0f} s, {last_eval_step(item.run_dir)}")
    finally:
        for item in running:  # interrupted: stop the runs; their folders have no result.json and will be redone
            item.process.terminate()
        for item in running:
            try:
                item.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                item.process.kill()
            log(f"stopped {item.run.name} (incomplete, will be redone)")
    log(f"finished: {n_done} done, {n_failed} failed, {n_skipped} skipped, {time.time() - start:.0f} s")
    return 1 if n_failed else 0


if __name__ == "__main__":
    sys.exit(main())
