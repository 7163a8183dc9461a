"""
Analysis of the benchmark runs of ``benchmarks.run``: learning curves, a Table-1-style markdown table and a csv.

Reads every ``RESULTS/runs/*/result.json`` (finished runs only: run.py writes it last) or, for a ``--record`` folder,
every ``RECORD/*.json``, of each ``--results`` folder (several: merged, each run once; a run with different results
in two folders is refused), and writes into ``--out``:

- ``curves_<env>.png``: eval return vs env steps, mean across seeds with a shaded band (``--band``: ±1 std or
  min-max across seeds), one line per algorithm (runs without variant);
- ``ablation_<env>.png``: the same for the variants (e.g. QProp's eta modes), for envs that have any;
- ``table.md``: what was run, then per env and method: max average eval return (each seed's max over its evals,
  mean ± std over seeds), the mean of the evaluation curve (see below, mean ± std over seeds), final return (mean of
  each seed's last 3 evals, mean ± std over seeds), and the env steps and training episodes to first cross the env's
  threshold (Gu et al., 2017, Table 1), mean ± std over the seeds that crossed, with "n/N crossed" or "not reached";
  with ``--diagnostics KEY ...`` a table of those training diagnostics (run.py's ``train_log``: e.g.
  ``train/corr_adv_taylor``, each run's mean over its iterations, mean ± std over seeds); then the aggregate over
  envs (see below);
- ``results.md``: the same header and tables, with the figures;
- ``summary.csv``: the table's numbers, one row per (env, method);
- ``aggregate.json`` and ``aggregate.csv``: the aggregate over envs;
- with ``--page PAGE ...``: the tables that each page marks, filled in place (see :func:`fill_page`), so that a
  benchmark page's summary tables come from the runs and are never typed by hand.

Mean of the evaluation curve (the sample-efficiency number): the area under the eval-return curve from step 0 to the
budget, divided by the budget. The curve is the linear interpolation of the evaluations (step, mean return), with the
first evaluation's value held back to step 0 and the last one's held on to the budget (trapezoid rule, see
:func:`benchmarks.common.curve_mean`). A run whose evaluations stop early (its last one within the budget is at or before
``budget - eval_freq``, so one or more are missing) has no such number: it is left out of that column and of the
aggregate, the cell says how many runs it holds, and the table lists the runs left out.

Aggregate over envs: the statistics of rliable (Agarwal et al., 2021) as rl-zoo3's ``plot_from_file --rliable``
computes them: per method the interquartile mean (IQM) of the normalised scores of all its runs on all envs, and the
probability of improvement of each QProp method over TRPO and over PPO (per env, P(X > Y) + P(X = Y) / 2 over all
pairs of runs, i.e. the Mann-Whitney U statistic over n_x n_y, averaged over envs), each with a 95% stratified
bootstrap interval (runs resampled with replacement within each env, independently per method; percentile
interval). The score of a run is its mean of the evaluation curve, and also its final return. Scores are normalised
per env as rl-zoo3 does (``rl_zoo3/plots/score_normalization.py``): ``(score - low) / (high - low)``, 0 for a random
policy and 1 for a reference performance: D4RL's random and expert scores (Fu et al., 2020) for Hopper, HalfCheetah
and Walker2d (rl-zoo3's table has only PyBullet envs); for other envs, without ``--reference``, the lowest and the
highest eval return of any run on that env (relative to this comparison). The aggregate covers the envs on which
TRPO and PPO (those present) both have complete runs, and the methods with complete runs on all of them. It is
computed here in numpy (rliable 1.2 requires arch<8, which does not import under pandas 3); tests check it against
rliable where rliable imports.

A seed crosses the threshold at its first evaluation whose mean return is >= the threshold; its episodes to threshold
are the training episodes (from the training env's Monitor) completed by that evaluation's step. Standard
deviations are sample standard deviations (ddof=1) over seeds; with a single seed only the mean is shown. Only
evaluations within a run's step budget count (a run may train a little past it to finish its last batch).

The header's commands (run.py's and each run's zoo command) are written to be rerun from the repository root:
``python`` for the interpreter, paths relative to the root the runs ran in (see ``benchmarks.common.rerunnable``;
``run --record`` writes the records it copies in the same form).

Example::

    python -m benchmarks.analyze --results benchmarks/results --out docs/benchmarks
    python -m benchmarks.analyze --relativise docs/benchmarks/table.md  # only that rewrite, for an older report
"""

import argparse
import csv
import json
import re
import shlex
import sys
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from benchmarks.common import (
    DOCS,
    N_FINAL_EVALS,
    PYTHON_NAME,
    RESULTS,
    curve_mean,
    episodes_by,
    eval_curve,
    final_return,
    load_results,
    max_return,
    method_of,
    reaches_budget,
    rerunnable,
    result_root,
    threshold_crossing,
)

#: Reward thresholds of Gu et al. (2017), Table 1, by env name without version; InvertedPendulum and Pendulum added.
THRESHOLDS = {
    "Ant": 3500.0,
    "HalfCheetah": 4700.0,
    "Hopper": 2000.0,
    "Humanoid": 2500.0,
    "Reacher": -7.0,
    "Swimmer": 90.0,
    "Walker2d": 3000.0,
    "InvertedPendulum": 950.0,
    "Pendulum": -200.0,
}

#: Normalisation of the aggregate, by env name without version: (score 0, score 1) = D4RL's random and expert
#: policy scores (Fu et al., 2020, ``d4rl/infos.py``: ``REF_MIN_SCORE``, ``REF_MAX_SCORE``), recorded on the v0-v2
#: envs, whose rewards (forward velocity, control cost, healthy reward) v5 keeps by default.
REFERENCE_SCORES = {
    "HalfCheetah": (-280.178953, 12135.0),
    "Hopper": (-20.272305, 3234.3),
    "Walker2d": (1.629008, 4592.3),
}

#: The baselines of the aggregate: the probability of improvement of each QProp method is over each of these.
BASELINES = ["trpo", "ppo"]

#: Bootstrap resamples of the aggregate's intervals (rl-zoo3's plot_from_file uses 2000 for the IQM).
BOOTSTRAP_REPS = 2000

#: Coverage of the aggregate's intervals.
CONFIDENCE = 0.95

#: Below this many runs per env the aggregate's section warns that its intervals are coarse.
FEW_RUNS = 10

#: The mark of a mean of the evaluation curve that leaves out runs whose evaluations stop early.
INCOMPLETE_MARK = "†"

ALGO_ORDER = ["qprop", "trpo", "ppo"]


def threshold_for(env: str, overrides: dict[str, float] | None = None) -> float | None:
    """
    :param env: environment id, e.g. ``Hopper-v5``
    :param overrides: thresholds by env id or by name without version, checked first
    :return: the reward threshold, or None if the env has none
    """
    name = env.split("-v")[0]
    overrides = overrides or {}
    for key in (env, name):
        if key in overrides:
            return overrides[key]
    return THRESHOLDS.get(name)


def relativise_report(text: str) -> str:
    """
    :return: a report analyze.py wrote before it emitted rerunnable commands, with each command line (a line that
        starts with the absolute path of a python interpreter, or one that runs a script of the benchmarks, ``python
        benchmarks/run.py ...``) rewritten by :func:`rerunnable`
    """
    lines = []
    for line in text.split("\n"):
        first = line.split(" ", 1)[0]
        is_command = Path(first).is_absolute() and PYTHON_NAME.fullmatch(Path(first).name)
        lines.append(rerunnable(line) if is_command or line.startswith("python benchmarks/") else line)
    return "\n".join(lines)


def method_sort_key(method: str) -> tuple[int, str]:
    """Sort methods as QProp, TRPO, PPO, then others; variants after their algorithm's plain run."""
    algo = method.split("-")[0]
    return (ALGO_ORDER.index(algo) if algo in ALGO_ORDER else len(ALGO_ORDER), method)


def mean_std(values: Sequence[float], digits: int = 1) -> str:
    """:return: ``"mean ± std"`` (sample std), only the mean for one value, ``"-"`` for none"""
    if len(values) == 0:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values, ddof=1):.{digits}f}"


def std(values: Sequence[float]) -> float:
    """:return: the sample std (0 for a single value, nan for none)"""
    return float(np.std(values, ddof=1)) if len(values) > 1 else (0.0 if len(values) == 1 else float("nan"))


def seed_stats(result: dict[str, Any], threshold: float | None) -> dict[str, Any]:
    """
    :return: one run's max eval return, mean of the evaluation curve (nan if its evaluations stop early, see
        :func:`reaches_budget`), final return, last eval step, and the steps and training episodes at which it first
        crossed ``threshold`` (None if it did not)
    """
    timesteps, returns = eval_curve(result)
    complete = reaches_budget(timesteps, result["steps"], result["eval_freq"])
    step = None if threshold is None else threshold_crossing(timesteps, returns, threshold)
    return {
        "max_return": max_return(returns),
        "curve_mean": curve_mean(timesteps, returns, result["steps"]) if complete else float("nan"),
        "reaches_budget": complete,
        "last_eval": int(timesteps[-1]) if len(timesteps) else None,
        "final_return": final_return(returns),
        "steps_to_threshold": step,
        "episodes_to_threshold": None if step is None else episodes_by(result, step),
        "wall_time_s": result["wall_time_s"],
        "cpu_time_s": result.get("cpu_time_s"),  # recorded since the runner measured it
    }


def summarize(results: list[dict[str, Any]], overrides: dict[str, float] | None = None) -> list[dict[str, Any]]:
    """
    :return: one row per (env, method): seeds, threshold, max/final return and steps/episodes to threshold
        (means and stds over seeds), number of seeds that crossed
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for result in results:
        groups[(result["env"], method_of(result))].append(result)
    rows = []
    for (env, method), runs in sorted(groups.items(), key=lambda item: (item[0][0], method_sort_key(item[0][1]))):
        threshold = threshold_for(env, overrides)
        stats = [seed_stats(run, threshold) for run in runs]
        max_returns = [s["max_return"] for s in stats]
        curve_means = [s["curve_mean"] for s in stats if s["reaches_budget"]]
        final_returns = [s["final_return"] for s in stats]
        steps = [s["steps_to_threshold"] for s in stats if s["steps_to_threshold"] is not None]
        episodes = [s["episodes_to_threshold"] for s in stats if s["episodes_to_threshold"] is not None]
        rows.append(
            {
                "env": env,
                "method": method,
                "algo": runs[0]["algo"],
                "variant": runs[0].get("variant") or "",
                "seeds": " ".join(str(run["seed"]) for run in sorted(runs, key=lambda run: run["seed"])),
                "n_seeds": len(runs),
                "budget": " ".join(str(budget) for budget in sorted({run["steps"] for run in runs})),
                "threshold": threshold,
                "max_return_mean": float(np.mean(max_returns)),
                "max_return_std": std(max_returns),
                "curve_mean_mean": float(np.mean(curve_means)) if curve_means else None,
                "curve_mean_std": std(curve_means) if curve_means else None,
                "n_reached_budget": len(curve_means),
                "final_return_mean": float(np.mean(final_returns)),
                "final_return_std": std(final_returns),
                "n_crossed": len(steps),
                "steps_to_threshold_mean": float(np.mean(steps)) if steps else None,
                "steps_to_threshold_std": std(steps) if steps else None,
                "episodes_to_threshold_mean": float(np.mean(episodes)) if episodes else None,
                "episodes_to_threshold_std": std(episodes) if episodes else None,
                "wall_time_min_mean": float(np.mean([s["wall_time_s"] for s in stats])) / 60,
                "_max_returns": max_returns,
                "_curve_means": curve_means,
                "_stopped_early": [
                    (run["name"], s["last_eval"], run["steps"])
                    for run, s in zip(runs, stats, strict=True)
                    if not s["reaches_budget"]
                ],
                "_final_returns": final_returns,
                "_cpu_minutes": [s["cpu_time_s"] / 60 for s in stats if s["cpu_time_s"] is not None],
                "_steps": steps,
                "_episodes": episodes,
            }
        )
    return rows


def curve_mean_cell(row: dict[str, Any]) -> str:
    """:return: a row's mean of the evaluation curve, marked with the number of runs if it leaves some out"""
    cell = mean_std(row["_curve_means"])
    if row["n_reached_budget"] < row["n_seeds"]:
        cell += f" ({row['n_reached_budget']}/{row['n_seeds']} runs){INCOMPLETE_MARK}"
    return cell


def stopped_early_note(rows: list[dict[str, Any]]) -> str:
    """:return: a line under a table naming the runs whose evaluations stop early, or ``""`` if there are none"""
    runs = [run for row in rows for run in row["_stopped_early"]]
    if not runs:
        return ""
    listed = ", ".join(
        f"{name} (last eval at {'-' if last is None else f'{last:,}'} of {budget:,} steps)" for name, last, budget in runs
    )
    return (
        f"{INCOMPLETE_MARK} Evaluations stop early: {listed}; left out of the mean of the evaluation curve and of the "
        "aggregate, still counted in the other columns."
    )


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """:return: the rows as a markdown table in the form of Table 1 (one line per env and method)"""
    lines = [
        "| Env | Threshold | Method | Seeds | Max average return | Mean of eval curve (AUC / budget) "
        "| Final return (last 3 evals) | Steps to threshold | Episodes to threshold | Crossed | Wall time per run (min) |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        threshold = "-" if row["threshold"] is None else f"{row['threshold']:g}"
        if row["threshold"] is None:
            steps = episodes = crossed = "-"
        elif row["n_crossed"] == 0:
            steps = episodes = "not reached"
            crossed = f"0/{row['n_seeds']}"
        else:
            steps = mean_std(row["_steps"], 0)
            episodes = mean_std(row["_episodes"], 0)
            crossed = f"{row['n_crossed']}/{row['n_seeds']}"
        lines.append(
            f"| {row['env']} | {threshold} | {row['method']} | {row['n_seeds']} | {mean_std(row['_max_returns'])} "
            f"| {curve_mean_cell(row)} | {mean_std(row['_final_returns'])} | {steps} | {episodes} | {crossed} "
            f"| {row['wall_time_min_mean']:.1f} |"
        )
    note = stopped_early_note(rows)
    return "\n".join(lines + (["", note] if note else []))


#: The per-seed values of :func:`summarize`'s rows that a page's table can show (:func:`wide_markdown`).
PAGE_COLUMNS = {
    "curve_mean": "_curve_means",
    "max_return": "_max_returns",
    "final_return": "_final_returns",
    "cpu_minutes": "_cpu_minutes",  # each run's CPU time (its record's cpu_time_s), runs without one left out
}

#: A table that a page asks :func:`fill_page` for: ``<!-- analyze: SPEC -->``, the table, ``<!-- /analyze -->``.
PAGE_TABLE = re.compile(r"(?P<open><!-- analyze: (?P<spec>[^\n]*?) -->\n)(?P<body>.*?)(?P<close><!-- /analyze -->)", re.S)


def wide_markdown(
    rows: list[dict[str, Any]],
    column: str,
    methods: Sequence[tuple[str, str]],
    envs: Sequence[str],
    digits: int = 0,
    missing: str | None = None,
) -> str:
    """
    :param column: a key of :data:`PAGE_COLUMNS`
    :param methods: ``(method, label)`` per column of the table, in order
    :param envs: one line per env, in order
    :param digits: decimals of the means and stds
    :param missing: the cell of a method with no run on the env; ``None``: ``-``, and a method with no run at all is
        an error (a misspelt name), else this text, and a method with no run yet is allowed (a grid that fills in)
    :return: a markdown table, one line per env and one column per method: the mean ± std over the seeds of each
        seed's ``column``, their number in brackets
    """
    if column not in PAGE_COLUMNS:
        raise ValueError(f"unknown column {column!r}: expected one of {', '.join(PAGE_COLUMNS)}")
    by_key = {(row["env"], row["method"]): row for row in rows}
    for method, _ in methods:
        if missing is None and not any(row["method"] == method for row in rows):
            raise ValueError(f"no runs of method {method!r}: the runs have {', '.join(unique([r['method'] for r in rows]))}")
    lines = ["| Env | " + " | ".join(label for _, label in methods) + " |", "|---|" + "---:|" * len(methods)]
    for env in envs:
        cells = []
        for method, _ in methods:
            row = by_key.get((env, method))
            values = [] if row is None else row[PAGE_COLUMNS[column]]
            cells.append(f"{mean_std(values, digits)} ({len(values)})" if values else (missing or "-"))
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def fill_page(text: str, rows: list[dict[str, Any]], missing: str | None = None) -> str:
    """
    Fill the tables that a markdown page marks. Each is asked for by a comment line
    ``<!-- analyze: COLUMN envs=ENV,ENV [digits=N] METHOD="LABEL" ... -->`` (shell words: COLUMN a key of
    :data:`PAGE_COLUMNS`, then the envs, one line each, the decimals (default 0), and one column per method, in
    order) and ends at the line ``<!-- /analyze -->``; what lies between is replaced by :func:`wide_markdown`'s table.
    The rest of the page is left as it is, so running it twice changes nothing.

    :param missing: the cell of a method without a run on an env (see :func:`wide_markdown`)
    :return: the page with its marked tables filled
    :raise ValueError: for a malformed spec, an unknown column or method
    """

    def table(match: re.Match[str]) -> str:
        words = shlex.split(match["spec"])
        if not words or any("=" not in word for word in words[1:]):
            raise ValueError(f"page table {match['spec']!r}: expected COLUMN envs=ENV,... METHOD=LABEL ...")
        pairs = [tuple(word.split("=", 1)) for word in words[1:]]
        envs = [value.split(",") for key, value in pairs if key == "envs"]
        digits = [value for key, value in pairs if key == "digits"]
        methods = [(key, value) for key, value in pairs if key not in ("envs", "digits")]
        if len(envs) != 1 or not methods:
            raise ValueError(f"page table {match['spec']!r}: expected one envs=ENV,... and at least one METHOD=LABEL")
        if len(digits) > 1 or (digits and not digits[0].isdigit()):
            raise ValueError(f"page table {match['spec']!r}: expected at most one digits=N, N a whole number")
        body = wide_markdown(rows, words[0], methods, envs[0], int(digits[0]) if digits else 0, missing)
        return match["open"] + body + "\n" + match["close"]

    return PAGE_TABLE.sub(table, text)


def iqm(scores: np.ndarray) -> float:
    """
    :param scores: scores of any shape (rliable's: ``(n_runs, n_tasks)``)
    :return: their interquartile mean: the mean of the middle half of all of them, runs and tasks pooled (the 25%
        trimmed mean: ``scipy.stats.trim_mean(scores, 0.25, axis=None)``, rliable's ``metrics.aggregate_iqm``)
    """
    flat = np.sort(np.ravel(scores))
    cut = int(0.25 * len(flat))
    return float(flat[cut : len(flat) - cut].mean())


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """
    :param scores_x: scores of method X, shape ``(n_runs_x, n_tasks)``
    :param scores_y: scores of method Y on the same tasks, shape ``(n_runs_y, n_tasks)``
    :return: P(X > Y): per task, the share of the pairs (run of X, run of Y) in which X scores higher, ties counting
        half (the Mann-Whitney U statistic of X over ``n_runs_x * n_runs_y``), averaged over the tasks (rliable's
        ``metrics.probability_of_improvement``)
    """
    x, y = scores_x[:, None, :], scores_y[None, :, :]
    per_task = (x > y).mean(axis=(0, 1)) + 0.5 * (x == y).mean(axis=(0, 1))
    return float(per_task.mean())


def stratified_resample(scores: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """:return: ``scores`` ``(n_runs, n_tasks)`` with each task's runs drawn with replacement from that task's runs"""
    n_runs, n_tasks = scores.shape
    return scores[rng.integers(n_runs, size=(n_runs, n_tasks)), np.arange(n_tasks)]


def bootstrap_interval(
    statistic: Callable[..., float],
    samples: Sequence[np.ndarray],
    reps: int = BOOTSTRAP_REPS,
    confidence: float = CONFIDENCE,
    seed: int = 0,
) -> tuple[float, float]:
    """
    :param statistic: a function of one score matrix per sample, e.g. :func:`iqm` or :func:`probability_of_improvement`
    :param samples: the score matrices ``(n_runs, n_tasks)``; each is resampled on its own
    :param seed: seed of the generator (a fresh one per call, so each interval is reproducible on its own)
    :return: the percentile interval of ``statistic`` over ``reps`` stratified bootstrap resamples, as rliable's
        ``library.get_interval_estimates`` (``StratifiedBootstrap`` for one sample, ``StratifiedIndependentBootstrap``
        for several, method ``percentile``)
    """
    rng = np.random.default_rng(seed)
    values = [statistic(*(stratified_resample(sample, rng) for sample in samples)) for _ in range(reps)]
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(values, [tail, 100 - tail])
    return float(low), float(high)


def reference_scores(
    env: str, runs: list[dict[str, Any]], references: dict[str, tuple[float, float]] | None = None
) -> tuple[float, float, str]:
    """
    :param env: environment id
    :param runs: the runs on ``env`` that the aggregate uses
    :param references: ``(low, high)`` by env id or by name without version, checked first
    :return: the scores that normalise to 0 and 1 on ``env``, and where they come from: ``references``, else
        :data:`REFERENCE_SCORES`, else the lowest and the highest eval return of any of ``runs``
    """
    name = env.split("-v")[0]
    references = references or {}
    for key in (env, name):
        if key in references:
            return (*references[key], "--reference")
    if name in REFERENCE_SCORES:
        return (*REFERENCE_SCORES[name], "D4RL random / expert policy")
    returns = np.concatenate([eval_curve(run)[1] for run in runs])
    return float(returns.min()), float(returns.max()), "lowest / highest eval return of any run here"


def normalise(score: float, low: float, high: float) -> float:
    """:return: ``(score - low) / (high - low)`` (``score - low`` if ``high == low``)"""
    return (score - low) / (high - low) if high != low else score - low


#: The scores of a run that the aggregate uses: the key in :func:`seed_stats` and a label.
AGGREGATE_SCORES = {"curve_mean": "Mean of eval curve", "final_return": f"Final return (last {N_FINAL_EVALS} evals)"}


def aggregate_selection(
    results: list[dict[str, Any]], baselines: Sequence[str] = BASELINES
) -> tuple[list[str], dict[str, list[list[dict[str, Any]]]], list[str]]:
    """
    Choose what the aggregate covers: the envs on which every baseline present (``baselines``) has complete runs
    (all envs if none is present), and the methods with complete runs on each of them, each with the same number of
    runs on every env (its lowest seeds, as rl-zoo3's plot_from_file truncates to the fewest).

    :return: the envs, per method its runs ``[run][env]``, and notes on what was left out and why
    """
    by_method: dict[str, dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    notes = []
    for result in results:
        if reaches_budget(eval_curve(result)[0], result["steps"], result["eval_freq"]):
            by_method[method_of(result)][result["env"]].append(result)
        else:
            notes.append(f"{result['name']}: its evaluations stop early")
    baselines = [method for method in baselines if method in by_method]
    all_envs = sorted({env for envs in by_method.values() for env in envs})
    envs = [env for env in all_envs if all(env in by_method[baseline] for baseline in baselines)]
    notes += [
        f"{env}: not run by {', '.join(b for b in baselines if env not in by_method[b])}"
        for env in all_envs
        if env not in envs
    ]
    selected: dict[str, list[list[dict[str, Any]]]] = {}
    if not envs:
        return envs, selected, notes
    for method in sorted(by_method, key=method_sort_key):
        missing = [env for env in envs if env not in by_method[method]]
        if missing:
            notes.append(f"{method}: no complete run on {', '.join(missing)}")
            continue
        per_env = [sorted(by_method[method][env], key=lambda run: run["seed"]) for env in envs]
        n_runs = min(len(runs) for runs in per_env)
        notes += [
            f"{run['name']}: beyond the {n_runs} runs {method} has on every env" for runs in per_env for run in runs[n_runs:]
        ]
        selected[method] = [[runs[i] for runs in per_env] for i in range(n_runs)]
    return envs, selected, notes


def score_matrix(runs: list[list[dict[str, Any]]], key: str, normalisation: dict[str, dict[str, Any]]) -> np.ndarray:
    """:return: the normalised score ``key`` (of :func:`seed_stats`) of each of ``runs`` ``[run][env]``, same shape"""
    return np.array(
        [
            [
                normalise(seed_stats(run, None)[key], normalisation[run["env"]]["low"], normalisation[run["env"]]["high"])
                for run in row
            ]
            for row in runs
        ]
    )


def aggregate(
    results: list[dict[str, Any]],
    references: dict[str, tuple[float, float]] | None = None,
    reps: int = BOOTSTRAP_REPS,
    confidence: float = CONFIDENCE,
    seed: int = 0,
    baselines: Sequence[str] = BASELINES,
) -> dict[str, Any]:
    """
    The aggregate over envs (see the module docstring): the IQM of the normalised scores of each method and the
    probability of improvement of each QProp method over each of ``baselines`` (any methods: SB3's TRPO and PPO by
    default, or a QProp variant, e.g. its eta = 0 line), with stratified bootstrap intervals.

    :return: what was aggregated and how (``envs``, ``methods``, ``normalisation``, ``bootstrap``, ``left_out``), the
        statistics (``iqm``, ``probability_of_improvement``: lists of records) and the normalised scores per method
        ``[run][env]``; with ``skipped`` (a reason) instead if there is nothing to aggregate
    """
    envs, selected, notes = aggregate_selection(results, baselines)
    if not selected:
        return {"skipped": "no method has complete runs on every env that the baselines ran", "left_out": notes}
    normalisation, warnings = {}, []
    for j, env in enumerate(envs):
        env_runs = [row[j] for runs in selected.values() for row in runs]
        low, high, source = reference_scores(env, env_runs, references)
        normalisation[env] = {"low": low, "high": high, "source": source}
        budgets = sorted({run["steps"] for run in env_runs})
        if len(budgets) > 1:
            warnings.append(f"{env}: runs of different budgets ({', '.join(f'{b:,}' for b in budgets)}) are compared")
    scores = {
        key: {method: score_matrix(runs, key, normalisation) for method, runs in selected.items()} for key in AGGREGATE_SCORES
    }
    interval = {"reps": reps, "confidence": confidence, "seed": seed}
    iqms, improvements = [], []
    for key, matrices in scores.items():
        for method, matrix in matrices.items():
            low, high = bootstrap_interval(iqm, [matrix], **interval)
            iqms.append({"score": key, "method": method, "estimate": iqm(matrix), "ci_low": low, "ci_high": high})
        for method, runs in selected.items():
            if not runs[0][0]["algo"].startswith("qprop"):  # QProp's methods (qprop, qprop-ppo, their variants)
                continue
            for baseline in (b for b in baselines if b in matrices and b != method):
                pair = [matrices[method], matrices[baseline]]
                low, high = bootstrap_interval(probability_of_improvement, pair, **interval)
                improvements.append(
                    {
                        "score": key,
                        "method": method,
                        "baseline": baseline,
                        "estimate": probability_of_improvement(*pair),
                        "ci_low": low,
                        "ci_high": high,
                    }
                )
    return {
        "envs": envs,
        "methods": {
            method: {"runs_per_env": len(runs), "seeds": {env: [row[j]["seed"] for row in runs] for j, env in enumerate(envs)}}
            for method, runs in selected.items()
        },
        "normalisation": normalisation,
        "scores": AGGREGATE_SCORES,
        "bootstrap": {**interval, "kind": "stratified over envs, percentile interval"},
        "baselines": [b for b in baselines if b in selected],
        "iqm": iqms,
        "probability_of_improvement": improvements,
        "left_out": notes,
        "warnings": warnings,
        "normalised_scores": {key: {m: matrix.tolist() for m, matrix in matrices.items()} for key, matrices in scores.items()},
    }


def interval_text(record: dict[str, Any]) -> str:
    """:return: ``"estimate [low, high]"`` of a statistic's record"""
    return f"{record['estimate']:.3f} [{record['ci_low']:.3f}, {record['ci_high']:.3f}]"


def aggregate_markdown(result: dict[str, Any]) -> str:
    """:return: the markdown section of the aggregate (:func:`aggregate`)"""
    lines = ["## Aggregate over envs (rliable statistics)", ""]
    if "skipped" in result:
        lines += [f"No aggregate: {result['skipped']}.", ""]
        return "\n".join(lines + [f"- left out: {note}" for note in result["left_out"]] + [""])
    boot = result["bootstrap"]
    runs = sorted({info["runs_per_env"] for info in result["methods"].values()})
    lines += [
        f"Over {', '.join(result['envs'])}, with the statistics of rliable (Agarwal et al., 2021) as rl-zoo3's "
        "`plot_from_file --rliable` computes them. Score of a run: its mean of the evaluation curve, and its final "
        "return; normalised per env to (score - low) / (high - low), rl-zoo3's scheme: low a random policy's score, "
        "high a reference performance, where known:",
        "",
        "| Env | Low (score 0) | High (score 1) | Source |",
        "|---|---:|---:|---|",
    ]
    lines += [f"| {env} | {n['low']:.1f} | {n['high']:.1f} | {n['source']} |" for env, n in result["normalisation"].items()]
    lines += [
        "",
        f"Intervals: {boot['confidence']:.0%} stratified bootstrap ({boot['reps']} resamples; each method's runs "
        "resampled with replacement within each env, each method on its own; percentile interval). Runs per method "
        f"and env: {', '.join(str(n) for n in runs)}."
        + (
            " With so few runs the bootstrap draws from few distinct values: the intervals are coarse (of zero width "
            "with one run) and say how much the runs at hand vary, not how much a new seed would."
            if runs[0] < FEW_RUNS
            else ""
        ),
        "",
        "IQM (interquartile mean over all runs and envs) of the normalised score:",
        "",
        "| Method | Runs per env | " + " | ".join(AGGREGATE_SCORES.values()) + " |",
        "|---|---:|" + "---:|" * len(AGGREGATE_SCORES),
    ]
    by_key = {(r["score"], r["method"]): r for r in result["iqm"]}
    for method, info in result["methods"].items():
        cells = [interval_text(by_key[(key, method)]) for key in AGGREGATE_SCORES]
        lines.append(f"| {method} | {info['runs_per_env']} | " + " | ".join(cells) + " |")
    improvements = {(r["score"], r["method"], r["baseline"]): r for r in result["probability_of_improvement"]}
    pairs = sorted(
        {(r["method"], r["baseline"]) for r in result["probability_of_improvement"]},
        key=lambda pair: (method_sort_key(pair[0]), result.get("baselines", BASELINES).index(pair[1])),
    )
    if pairs:
        lines += [
            "",
            "Probability of improvement P(method > baseline): per env the share of pairs of runs in which the method "
            "scores higher (ties half), averaged over envs; 0.5 is a tie, and it does not depend on the normalisation:",
            "",
            "| Method | Over | " + " | ".join(AGGREGATE_SCORES.values()) + " |",
            "|---|---|" + "---:|" * len(AGGREGATE_SCORES),
        ]
        for method, baseline in pairs:
            cells = [interval_text(improvements[(key, method, baseline)]) for key in AGGREGATE_SCORES]
            lines.append(f"| {method} | {baseline} | " + " | ".join(cells) + " |")
    lines += [""] + [f"- warning: {note}" for note in result["warnings"]]
    lines += [f"- left out: {note}" for note in result["left_out"]]
    return "\n".join([*lines, ""])


def write_aggregate_csv(result: dict[str, Any], path: Path) -> None:
    """Write the aggregate's statistics to ``path``, one row per (statistic, score, method[, baseline])."""
    fields = ["statistic", "score", "method", "baseline", "estimate", "ci_low", "ci_high", "runs_per_env", "envs"]
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=fields)
        writer.writeheader()
        for statistic in ("iqm", "probability_of_improvement"):
            for record in result.get(statistic, []):
                runs = result["methods"][record["method"]]["runs_per_env"]
                writer.writerow(
                    {"statistic": statistic, "baseline": "", **record, "runs_per_env": runs, "envs": " ".join(result["envs"])}
                )


def aligned_curves(runs: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """
    :return: the eval timesteps common to all runs and the runs' mean eval returns there, shape (n_runs, n_evals)
        (linear interpolation onto the first run's timesteps, up to the shortest run, if the runs share none)
    """
    evals = [eval_curve(run) for run in runs]
    common = sorted(set.intersection(*(set(steps.tolist()) for steps, _ in evals)))
    if common:
        curves = []
        for steps, returns in evals:
            index = {step: i for i, step in enumerate(steps.tolist())}
            curves.append([returns[index[step]] for step in common])
        return np.asarray(common), np.asarray(curves)
    end = min(steps[-1] for steps, _ in evals)
    grid = evals[0][0][evals[0][0] <= end]
    curves = [np.interp(grid, steps, returns) for steps, returns in evals]
    return grid, np.asarray(curves)


def plot_env(
    env: str,
    groups: dict[str, list[dict[str, Any]]],
    path: Path,
    band: str,
    threshold: float | None,
    title: str,
    references: dict[str, list[dict[str, Any]]] | None = None,
) -> None:
    """
    Plot eval return vs env steps of each method in ``groups`` (mean across seeds, shaded band) into ``path``.

    :param references: methods drawn as thin dashed lines without band, for comparison
    """
    fig = Figure(figsize=(7, 4.5))  # no pyplot: no GUI backend or global figure state
    ax = fig.subplots()
    draw_curves(ax, groups, band, threshold, references)
    band_text = "±1 std" if band == "std" else "min-max"
    ax.set_title(f"{title}\nmean eval return across seeds, band: {band_text} across seeds")
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def draw_curves(
    ax: Any,
    groups: dict[str, list[dict[str, Any]]],
    band: str,
    threshold: float | None,
    references: dict[str, list[dict[str, Any]]] | None = None,
    colors: dict[str, str] | None = None,
) -> None:
    """
    Draw the eval return vs env steps of each method in ``groups`` on the matplotlib axes ``ax``: the mean across
    seeds with a shaded band (``band``: ±1 sample std or min-max across seeds), each with a legend label;
    ``references`` as thin dashed lines without band; ``threshold`` as a dotted line; axis labels and grid.

    :param colors: a color per method (default: matplotlib's color cycle, in method order)
    """
    cycle = mpl.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (method, runs) in enumerate(sorted(groups.items(), key=lambda item: method_sort_key(item[0]))):
        steps, curves = aligned_curves(runs)
        mean = curves.mean(axis=0)
        if band == "minmax":
            low, high = curves.min(axis=0), curves.max(axis=0)
        else:
            spread = curves.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros_like(mean)
            low, high = mean - spread, mean + spread
        color = (colors or {}).get(method, cycle[i % len(cycle)])
        ax.plot(steps, mean, color=color, label=f"{method} (n={len(runs)})")
        ax.fill_between(steps, low, high, color=color, alpha=0.2, linewidth=0)
    styles = ["--", "-.", (0, (5, 1, 1, 1, 1, 1))]
    shades = ["0.35", "0.6", "0.15"]
    for i, (method, runs) in enumerate(sorted((references or {}).items(), key=lambda item: method_sort_key(item[0]))):
        steps, curves = aligned_curves(runs)
        ax.plot(
            steps,
            curves.mean(axis=0),
            linestyle=styles[i % 3],
            linewidth=1.2,
            color=shades[i % 3],
            label=f"{method} (n={len(runs)})",
        )
    if threshold is not None:
        ax.axhline(threshold, color="black", linestyle=":", linewidth=1, label=f"threshold {threshold:g}")
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (deterministic)")
    ax.grid(alpha=0.3)


def unique(values: list[Any]) -> list[Any]:
    """:return: the distinct values, in first-seen order (compared by their JSON text)"""
    seen: dict[str, Any] = {}
    for value in values:
        seen.setdefault(json.dumps(value, sort_keys=True), value)
    return list(seen.values())


def header(results: list[dict[str, Any]], band: str, overrides: dict[str, float] | None = None) -> str:
    """:return: the markdown header: what was run, with which protocol, versions, machine and commands"""
    methods = sorted({method_of(r) for r in results}, key=method_sort_key)
    overrides = unique([(method_of(r), r["hyperparams_override"]) for r in results if r["hyperparams_override"]])
    envs = sorted({r["env"] for r in results})
    algos = sorted({r["algo"] for r in results}, key=method_sort_key)
    lines = [
        f"# Benchmark: {' vs '.join(algos)}",
        "",
        f"- Algorithms / methods: {', '.join(methods)}",
        f"- Environments: {', '.join(envs)}",
        f"- Seeds: {', '.join(str(s) for s in sorted({r['seed'] for r in results}))} ({len(results)} runs in all)",
        f"- Budget: {', '.join(f'{b:,}' for b in sorted({r['steps'] for r in results}))} env steps per run",
        "- Evaluation: every "
        + ", ".join(f"{f:,}" for f in sorted({r["eval_freq"] for r in results}))
        + " env steps, "
        + ", ".join(str(e) for e in sorted({r["eval_episodes"] for r in results}))
        + " deterministic episodes on a separate eval env (rl-zoo3's EvalCallback; returns of the unnormalized reward); "
        "evals after the budget (runs finish their last batch) are left out",
        f"- Curves: mean across seeds, band {'±1 sample std' if band == 'std' else 'min-max'} across seeds",
        "- Max average return: each seed's best eval (mean over its episodes), then mean ± sample std over seeds; "
        f"final return: mean of each seed's last {N_FINAL_EVALS} evals, then mean ± std over seeds",
        "- Mean of eval curve (the sample-efficiency number): the area under each seed's eval-return curve from 0 to "
        "the budget, divided by the budget (trapezoid rule over the evals, the first eval's return held back to step 0 "
        "and the last one's on to the budget; with evals every f steps up to the budget, K of them: "
        "(1.5 r_1 + r_2 + ... + r_{K-1} + 0.5 r_K) / K), then mean ± std over seeds; a seed whose evals stop early "
        f"(last one at or before budget - eval_freq) is left out, and the cell marked (n/N runs){INCOMPLETE_MARK}",
        "- Steps / episodes to threshold: first eval whose mean return reaches the threshold (Gu et al. 2017, Table 1; "
        "InvertedPendulum and Pendulum added), training episodes completed by then; mean ± std over the seeds that "
        "crossed",
        "- Thresholds: "
        + ", ".join(f"{env} {threshold_for(env, overrides):g}" for env in envs if threshold_for(env, overrides) is not None),
        "- Hyperparameters: this package's hyperparams/<algo>.yml via `python -m sb3_qprop.zoo train`"
        + ("; overrides: " + "; ".join(f"{m}: `{' '.join(o)}`" for m, o in overrides) if overrides else ""),
    ]
    for version in unique([r["versions"] for r in results]):
        lines.append("- Versions: " + ", ".join(f"{k} {v}" for k, v in version.items()))
    for info in unique([r["machine"] for r in results]):
        lines.append(
            f"- Machine: {info.get('cpu_model')}, {info.get('cpu_count')} cores ({info.get('cpus_available', '?')} "
            f"available), {info.get('platform')}; each run single-threaded (OMP_NUM_THREADS=1, --num-threads 1)"
        )
    commits = unique([r.get("git", {}) for r in results])
    if any(commits):
        lines.append(
            "- Source: " + ", ".join(f"{c.get('commit', '?')[:10]}{' (dirty)' if c.get('dirty') else ''}" for c in commits)
        )
    lines.append(f"- Total wall time: {sum(r['wall_time_s'] for r in results) / 3600:.2f} h of runs")
    lines += ["", "Runner commands:", "", "```"]
    lines += unique([rerunnable(r["runner_command"], result_root(r)) for r in results])
    lines += ["```", "", "<details><summary>Per-run rl-zoo3 commands</summary>", "", "```"]
    lines += [rerunnable(r["command"], result_root(r)) for r in results]
    lines += ["```", "", "</details>", ""]
    return "\n".join(lines)


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    """Write the summary rows (without the per-seed lists) to ``path``."""
    fields = [key for key in rows[0] if not key.startswith("_")]
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow({key: ("" if row[key] is None else row[key]) for key in fields})


def run_diagnostic(result: dict[str, Any], key: str, steps: tuple[float, float] = (0.0, float("inf"))) -> float | None:
    """
    :param steps: the iterations counted: those whose ``time/total_timesteps`` lies in ``(low, high]`` (default all)
    :return: the mean over a run's iterations of a ``train_log`` key (run.py's ``TRAIN_LOG_KEYS``), None where the
        run did not log it in that window
    """
    log = result.get("train_log") or {}
    values = log.get(key, [])
    if not values:
        return None
    timesteps = log.get("time/total_timesteps", [None] * len(values))
    low, high = steps
    everything = steps == (0.0, float("inf"))  # also a log without its timesteps
    kept = [
        value
        for value, step in zip(values, timesteps, strict=True)
        if value is not None and (everything or (step is not None and low < step <= high))
    ]
    return float(np.mean(kept)) if kept else None


def diagnostics_markdown(results: list[dict[str, Any]], keys: Sequence[str]) -> str:
    """
    :return: a table, one row per env and method, one column per ``train_log`` key: the mean over seeds of each
        run's mean over its iterations, ± the std over seeds, and how many runs logged it ("-" where none did)
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for result in results:
        groups[(result["env"], method_of(result))].append(result)
    names = [key.split("/", 1)[-1] for key in keys]
    lines = [
        "## Training diagnostics",
        "",
        "Per run the mean over its iterations of the logged value (the run's `train_log`), then the mean ± std over "
        "the runs that logged it (their number in brackets).",
        "",
        "| Env | Method | " + " | ".join(f"`{name}`" for name in names) + " |",
        "|---|---|" + "---:|" * len(keys),
    ]
    for (env, method), runs in sorted(groups.items(), key=lambda item: (item[0][0], method_sort_key(item[0][1]))):
        cells = []
        for key in keys:
            values = [value for value in (run_diagnostic(run, key) for run in runs) if value is not None]
            cells.append(f"{np.mean(values):.3g} ± {std(values):.2g} ({len(values)})" if values else "-")
        lines.append(f"| {env} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def analyze(
    results_dirs: Path | Sequence[Path],
    out: Path,
    band: str = "std",
    overrides: dict[str, float] | None = None,
    references: dict[str, tuple[float, float]] | None = None,
    reps: int = BOOTSTRAP_REPS,
    diagnostics: Sequence[str] = (),
    baselines: Sequence[str] = BASELINES,
    pages: Sequence[Path] = (),
    envs: Sequence[str] | None = None,
) -> list[Path]:
    """
    Write figures, ``table.md``, ``results.md``, ``summary.csv``, ``aggregate.json`` and ``aggregate.csv`` for the
    runs under ``results_dirs`` (results or record folders, merged by :func:`load_results`).

    :param overrides: reward thresholds (see :func:`threshold_for`)
    :param references: normalisation of the aggregate (see :func:`reference_scores`)
    :param reps: bootstrap resamples of the aggregate's intervals
    :param diagnostics: ``train_log`` keys for a table of training diagnostics (:func:`diagnostics_markdown`)
    :param baselines: the methods the probability of improvement is over (:func:`aggregate`)
    :param pages: markdown pages whose marked tables to fill in place (:func:`fill_page`)
    :param envs: analyse only the runs on these envs (default: every env with runs)
    :return: the written files
    """
    results = load_results(results_dirs)
    if envs is not None:
        results = [result for result in results if result["env"] in envs]
    if not results:
        raise SystemExit(f"no result.json in {results_dirs}" + (f" on {', '.join(envs)}" if envs is not None else ""))
    rows = summarize(results, overrides)
    filled = {page: fill_page(page.read_text(), rows) for page in pages}  # before any file is written
    out.mkdir(parents=True, exist_ok=True)
    written = []
    figures: list[tuple[str, str]] = []
    by_env: dict[str, dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for result in results:
        by_env[result["env"]][method_of(result)].append(result)
    for env, groups in sorted(by_env.items()):
        threshold = threshold_for(env, overrides)
        plain = {m: runs for m, runs in groups.items() if not runs[0].get("variant")}
        variants = {m: runs for m, runs in groups.items() if runs[0].get("variant")}
        if plain:
            path = out / f"curves_{env}.png"
            plot_env(env, plain, path, band, threshold, f"{env}: {', '.join(sorted(plain, key=method_sort_key))}")
            written.append(path)
            figures.append((f"{env}: learning curves", path.name))
        if variants:
            variant_algos = {runs[0]["algo"] for runs in variants.values()}
            main = {m: runs for m, runs in plain.items() if m in variant_algos}  # the algorithm's default, with band
            references = {m: runs for m, runs in plain.items() if m not in variant_algos}
            path = out / f"ablation_{env}.png"
            plot_env(env, {**main, **variants}, path, band, threshold, f"{env}: ablation", references)
            written.append(path)
            figures.append((f"{env}: ablation (dashed: other algorithms, for reference)", path.name))
    main_rows = [row for row in rows if not row["variant"]]
    variant_rows = [row for row in rows if row["variant"] or any(r["env"] == row["env"] and r["variant"] for r in rows)]
    tables = []
    if main_rows:
        tables += ["## Results (Table 1 form)", "", markdown_table(main_rows), ""]
    if any(row["variant"] for row in rows):
        tables += ["## Ablation (variants, with the plain runs of the same envs)", "", markdown_table(variant_rows), ""]
    if diagnostics:
        tables += [diagnostics_markdown(results, diagnostics)]
    summary = aggregate(results, references, reps, baselines=baselines)
    tables.append(aggregate_markdown(summary))
    head = header(results, band, overrides)
    (out / "table.md").write_text(head + "\n" + "\n".join(tables))
    figure_lines = ["## Learning curves", ""]
    for caption, name in figures:
        figure_lines += [f"### {caption}", "", f"![{caption}]({name})", ""]
    files = ["table.md", "summary.csv", "aggregate.json", "aggregate.csv"] + [name for _, name in figures]
    links = "Files: " + ", ".join(f"[{name}]({name})" for name in files)
    (out / "results.md").write_text(head + "\n" + links + "\n\n" + "\n".join(tables) + "\n" + "\n".join(figure_lines))
    write_csv(rows, out / "summary.csv")
    (out / "aggregate.json").write_text(json.dumps(summary, indent=1) + "\n")
    write_aggregate_csv(summary, out / "aggregate.csv")
    written += [out / name for name in ("table.md", "results.md", "summary.csv", "aggregate.json", "aggregate.csv")]
    for page, text in filled.items():
        page.write_text(text)
        written.append(page)
    return written


def parse_threshold(text: str) -> tuple[str, float]:
    """:return: ``(env, value)`` from ``ENV=VALUE``"""
    env, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r} is not ENV=VALUE")
    return env, float(value)


def parse_reference(text: str) -> tuple[str, tuple[float, float]]:
    """:return: ``(env, (low, high))`` from ``ENV=LOW:HIGH``"""
    env, sep, value = text.partition("=")
    low, colon, high = value.partition(":")
    if not sep or not colon:
        raise argparse.ArgumentTypeError(f"{text!r} is not ENV=LOW:HIGH")
    return env, (float(low), float(high))


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--results",
        nargs="+",
        type=Path,
        default=[RESULTS],
        help="run.py's results folders or --record folders, merged (a run in several must have the same results)",
    )
    parser.add_argument("--out", type=Path, default=DOCS, help="output folder")
    parser.add_argument("--envs", nargs="+", default=None, help="analyse only the runs on these env ids (default: all)")
    parser.add_argument("--band", choices=["std", "minmax"], default="std", help="shaded band: ±1 std or min-max across seeds")
    parser.add_argument(
        "--threshold",
        nargs="+",
        type=parse_threshold,
        default=[],
        metavar="ENV=VALUE",
        help="override or add reward thresholds (by env id or name without version, e.g. Hopper=1000)",
    )
    parser.add_argument(
        "--reference",
        nargs="+",
        type=parse_reference,
        default=[],
        metavar="ENV=LOW:HIGH",
        help="scores that normalise to 0 and 1 in the aggregate (by env id or name without version, e.g. "
        "Swimmer=0:360); default: D4RL's random and expert scores for Hopper, HalfCheetah, Walker2d, else the lowest "
        "and highest eval return of any run on the env",
    )
    parser.add_argument(
        "--bootstrap-reps", type=int, default=BOOTSTRAP_REPS, help="bootstrap resamples of the aggregate's intervals"
    )
    parser.add_argument(
        "--diagnostics",
        nargs="+",
        default=[],
        metavar="KEY",
        help="add a table of these train_log keys (run.py's TRAIN_LOG_KEYS, e.g. train/corr_adv_taylor), mean over "
        "iterations, then over seeds",
    )
    parser.add_argument(
        "--baselines",
        nargs="+",
        default=BASELINES,
        metavar="METHOD",
        help="the methods whose envs the aggregate covers and over which it gives each QProp method's probability of "
        f"improvement (default: {' '.join(BASELINES)}; e.g. ppo qprop-ppo-none)",
    )
    parser.add_argument(
        "--relativise",
        nargs="+",
        type=Path,
        default=[],
        metavar="REPORT",
        help="instead of analysing: rewrite, in place, the commands of reports written by an older analyze.py "
        "(table.md, results.md) as commands to rerun from the repository root",
    )
    parser.add_argument(
        "--page",
        nargs="+",
        type=Path,
        default=[],
        metavar="PAGE",
        help="also fill, in place, the tables these markdown pages mark with <!-- analyze: COLUMN envs=ENV,... "
        'METHOD="LABEL" ... --> ... <!-- /analyze --> (COLUMN: curve_mean, max_return, final_return or cpu_minutes)',
    )
    args = parser.parse_args(argv)
    if args.relativise:
        for path in args.relativise:
            path.write_text(relativise_report(path.read_text()))
            print(path)
        return 0
    try:
        written = analyze(
            args.results,
            args.out,
            args.band,
            dict(args.threshold),
            dict(args.reference),
            args.bootstrap_reps,
            args.diagnostics,
            args.baselines,
            args.page,
            args.envs,
        )
    except ValueError as error:  # a run with different results in two folders, or a page's malformed table
        raise SystemExit(str(error)) from error
    for path in written:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
