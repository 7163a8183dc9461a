"""
Analysis of the benchmark runs of ``benchmarks/run.py``: learning curves, a Table-1-style markdown table and a csv.

Reads every ``RESULTS/runs/*/result.json`` (finished runs only: run.py writes it last) and writes into ``--out``:

- ``curves_<env>.png``: eval return vs env steps, mean across seeds with a shaded band (``--band``: ±1 std or
  min-max across seeds), one line per algorithm (runs without variant);
- ``ablation_<env>.png``: the same for the variants (e.g. QProp's eta modes), for envs that have any;
- ``table.md``: what was run, then per env and method: max average eval return (each seed's max over its evals,
  mean ± std over seeds), final return (mean of each seed's last 3 evals, mean ± std over seeds), and the env steps
  and training episodes to first cross the env's threshold (Gu et al., 2017, Table 1), mean ± std over the seeds
  that crossed, with "n/N crossed" or "not reached";
- ``results.md``: the same header and tables, with the figures;
- ``summary.csv``: the table's numbers, one row per (env, method).

A seed crosses the threshold at its first evaluation whose mean return is >= the threshold; its episodes to threshold
are the training episodes (from the training env's Monitor) completed by that evaluation's step. Standard
deviations are sample standard deviations (ddof=1) over seeds; with a single seed only the mean is shown. Only
evaluations within a run's step budget count (a run may train a little past it to finish its last batch).

The header's commands (run.py's and each run's zoo command) are written to be rerun from the repository root:
``python`` for the interpreter, paths relative to the root the runs ran in (see ``rerunnable``).

Example::

    python benchmarks/analyze.py --results benchmarks/results --out docs/benchmarks
    python benchmarks/analyze.py --relativise docs/benchmarks/table.md  # only that rewrite, for an older report
"""

import argparse
import csv
import json
import re
import shlex
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

ROOT = Path(__file__).resolve().parents[1]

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

#: Final return: mean of each seed's last this many evaluations.
N_FINAL_EVALS = 3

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


#: An interpreter's file name: python, python3, python3.11.
PYTHON_NAME = re.compile(r"python(\d+(\.\d+)*)?")


def guess_root(words: Sequence[str]) -> str | None:
    """
    :param words: a command line, split
    :return: the repository root a command of run.py ran in, taken from its first absolute path with a
        ``benchmarks`` folder in it (the results folder, by default ``<root>/benchmarks/results``), or None. For
        results written before run.py recorded ``root`` in result.json, and for reports written from them.
    """
    for word in words[1:]:
        path = Path(word.partition("=")[2] if word.startswith("-") else word)
        if path.is_absolute():
            for parent in path.parents:
                if parent.name == "benchmarks":
                    return str(parent.parent)
    return None


def rerunnable(command: str, root: str | None = None) -> str:
    """
    :param command: a command line as run.py recorded it (``shlex``-quoted), with the absolute paths of the machine
        that ran it, e.g. ``/venv/bin/python -m sb3_qprop.zoo train ... -f /repo/benchmarks/results/runs/NAME``
    :param root: the repository root it ran in (default: :func:`guess_root`)
    :return: the command as a reader runs it from the repository root: the interpreter as ``python``, the paths
        under ``root`` (also as ``--option=PATH``) relative to it, everything else unchanged
    """
    words = shlex.split(command)
    if not words:
        return command
    root = root or guess_root(words)
    if PYTHON_NAME.fullmatch(Path(words[0]).name):
        words[0] = "python"

    def relative(path: str) -> str:
        if root and Path(path).is_absolute() and Path(path).is_relative_to(root):
            return str(Path(path).relative_to(root))
        return path

    for i, word in enumerate(words[1:], start=1):
        option, sep, value = word.partition("=")
        words[i] = f"{option}={relative(value)}" if word.startswith("-") and sep else relative(word)
    return shlex.join(words)


def result_root(result: dict[str, Any]) -> str | None:
    """:return: the repository root a run ran in: as run.py recorded it, else guessed from its zoo command"""
    return result.get("root") or guess_root(shlex.split(result["command"]))


def relativise_report(text: str) -> str:
    """
    :return: a report analyze.py wrote before it emitted rerunnable commands, with each command line (a line that
        starts with the absolute path of a python interpreter) rewritten by :func:`rerunnable`
    """
    lines = []
    for line in text.split("\n"):
        first = line.split(" ", 1)[0]
        is_command = Path(first).is_absolute() and PYTHON_NAME.fullmatch(Path(first).name)
        lines.append(rerunnable(line) if is_command else line)
    return "\n".join(lines)


def method_of(result: dict[str, Any]) -> str:
    """:return: the method label of a run: ``<algo>`` or ``<algo>-<variant>``"""
    return result["algo"] + (f"-{result['variant']}" if result.get("variant") else "")


def load_results(results_dir: Path) -> list[dict[str, Any]]:
    """:return: the contents of every ``runs/*/result.json`` under ``results_dir``, sorted by run name"""
    results = []
    for path in sorted((results_dir / "runs").glob("*/result.json")):
        with path.open() as file:
            results.append(json.load(file))
    return results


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


def eval_curve(result: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """
    :return: a run's eval timesteps and mean eval returns within its step budget (runs may train past ``steps`` to
        finish their last batch, by a different amount per algorithm, so evals after it are left out)
    """
    timesteps = np.asarray(result["eval"]["timesteps"], dtype=np.int64)
    keep = timesteps <= result["steps"]
    return timesteps[keep], np.asarray(result["eval"]["mean_returns"], dtype=float)[keep]


def seed_stats(result: dict[str, Any], threshold: float | None) -> dict[str, Any]:
    """
    :return: one run's max eval return, final return, and the steps and training episodes at which it first crossed
        ``threshold`` (None if it did not)
    """
    timesteps, returns = eval_curve(result)
    stats: dict[str, Any] = {
        "max_return": float(returns.max()) if len(returns) else float("nan"),
        "final_return": float(returns[-N_FINAL_EVALS:].mean()) if len(returns) else float("nan"),
        "steps_to_threshold": None,
        "episodes_to_threshold": None,
        "wall_time_s": result["wall_time_s"],
    }
    if threshold is not None:
        crossed = np.flatnonzero(returns >= threshold)
        if len(crossed):
            step = int(timesteps[crossed[0]])
            stats["steps_to_threshold"] = step
            episode_steps = np.asarray(result["train_episodes"]["timesteps"])
            stats["episodes_to_threshold"] = int(np.count_nonzero(episode_steps <= step))
    return stats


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
                "final_return_mean": float(np.mean(final_returns)),
                "final_return_std": std(final_returns),
                "n_crossed": len(steps),
                "steps_to_threshold_mean": float(np.mean(steps)) if steps else None,
                "steps_to_threshold_std": std(steps) if steps else None,
                "episodes_to_threshold_mean": float(np.mean(episodes)) if episodes else None,
                "episodes_to_threshold_std": std(episodes) if episodes else None,
                "wall_time_min_mean": float(np.mean([s["wall_time_s"] for s in stats])) / 60,
                "_max_returns": max_returns,
                "_final_returns": final_returns,
                "_steps": steps,
                "_episodes": episodes,
            }
        )
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """:return: the rows as a markdown table in the form of Table 1 (one line per env and method)"""
    lines = [
        "| Env | Threshold | Method | Seeds | Max average return | Final return (last 3 evals) | Steps to threshold "
        "| Episodes to threshold | Crossed | Wall time per run (min) |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|",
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
            f"| {mean_std(row['_final_returns'])} | {steps} | {episodes} | {crossed} | {row['wall_time_min_mean']:.1f} |"
        )
    return "\n".join(lines)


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
    colors = mpl.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (method, runs) in enumerate(sorted(groups.items(), key=lambda item: method_sort_key(item[0]))):
        steps, curves = aligned_curves(runs)
        mean = curves.mean(axis=0)
        if band == "minmax":
            low, high = curves.min(axis=0), curves.max(axis=0)
        else:
            spread = curves.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros_like(mean)
            low, high = mean - spread, mean + spread
        color = colors[i % len(colors)]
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
    band_text = "±1 std" if band == "std" else "min-max"
    ax.set_title(f"{title}\nmean eval return across seeds, band: {band_text} across seeds")
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (deterministic)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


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
    lines = [
        "# Benchmark: QProp vs TRPO vs PPO",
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


def analyze(results_dir: Path, out: Path, band: str = "std", overrides: dict[str, float] | None = None) -> list[Path]:
    """
    Write figures, ``table.md``, ``results.md`` and ``summary.csv`` for the runs under ``results_dir``.

    :return: the written files
    """
    results = load_results(results_dir)
    if not results:
        raise SystemExit(f"no result.json under {results_dir / 'runs'}")
    out.mkdir(parents=True, exist_ok=True)
    rows = summarize(results, overrides)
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
    head = header(results, band, overrides)
    (out / "table.md").write_text(head + "\n" + "\n".join(tables))
    figure_lines = ["## Learning curves", ""]
    for caption, name in figures:
        figure_lines += [f"### {caption}", "", f"![{caption}]({name})", ""]
    links = "Files: [table.md](table.md), [summary.csv](summary.csv), " + ", ".join(f"[{n}]({n})" for _, n in figures)
    (out / "results.md").write_text(head + "\n" + links + "\n\n" + "\n".join(tables) + "\n" + "\n".join(figure_lines))
    write_csv(rows, out / "summary.csv")
    written += [out / "table.md", out / "results.md", out / "summary.csv"]
    return written


def parse_threshold(text: str) -> tuple[str, float]:
    """:return: ``(env, value)`` from ``ENV=VALUE``"""
    env, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r} is not ENV=VALUE")
    return env, float(value)


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results", help="run.py's results folder")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks", help="output folder")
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
        "--relativise",
        nargs="+",
        type=Path,
        default=[],
        metavar="REPORT",
        help="instead of analysing: rewrite, in place, the commands of reports written by an older analyze.py "
        "(table.md, results.md) as commands to rerun from the repository root",
    )
    args = parser.parse_args(argv)
    if args.relativise:
        for path in args.relativise:
            path.write_text(relativise_report(path.read_text()))
            print(path)
        return 0
    for path in analyze(args.results, args.out, args.band, dict(args.threshold)):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
