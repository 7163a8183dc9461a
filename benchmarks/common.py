"""
What the benchmark modules share: the repository's folders, the environments of the measurements, the result files
of ``run`` (reading and writing), the maths of an evaluation curve, and the command lines the reports name.
"""

import json
import os
import re
import shlex
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecEnv

#: The repository root: the benchmarks run from it (``python -m benchmarks.<module>``).
ROOT = Path(__file__).resolve().parents[1]
#: ``run``'s default results folder (git-ignored).
RESULTS = ROOT / "benchmarks" / "results"
#: The folder of the committed reports.
DOCS = ROOT / "docs" / "benchmarks"

#: Final return: the mean of a run's last this many evaluations.
N_FINAL_EVALS = 3


def make_env(
    env_id: str,
    seed: int,
    n_envs: int = 1,
    normalize: bool = False,
    vecnormalize_path: Path | None = None,
    vec_env_cls: "type[VecEnv] | None" = None,
) -> "VecEnv":
    """
    :param vec_env_cls: the vectorised env (default: ``DummyVecEnv``)
    :return: ``n_envs`` envs (each with ``Monitor``) seeded from ``seed``, wrapped in VecNormalize of observations and
        rewards (as the zoo's ``normalize: true``) when ``normalize``, or with the statistics loaded from
        ``vecnormalize_path``
    """
    # SB3 only where an env is made: the analysis modules import this module without it
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    env = make_vec_env(env_id, n_envs=n_envs, seed=seed, vec_env_cls=vec_env_cls)
    if vecnormalize_path is not None:
        return VecNormalize.load(str(vecnormalize_path), env)
    if normalize:
        return VecNormalize(env, norm_obs=True, norm_reward=True, gamma=0.99)
    return env


def read_json(path: Path) -> Any:
    """:return: the contents of the JSON file ``path``"""
    with path.open() as file:
        return json.load(file)


def write_json(path: Path, data: dict[str, Any], compact: bool = False) -> None:
    """Write ``data`` to ``path`` atomically (temporary file, then rename); ``compact``: no whitespace (records)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as file:
        if compact:
            json.dump(data, file, separators=(",", ":"))
        else:
            json.dump(data, file, indent=1)
    os.replace(tmp, path)


def rewrite_report(json_path: Path, output: Path, write_report: Callable[[Any, Path], None]) -> None:
    """A measurement's ``--from-json``: write its report into ``output`` again from its json alone, measuring nothing."""
    result = read_json(json_path)
    output.mkdir(parents=True, exist_ok=True)
    write_report(result, output)


def result_files(folder: Path) -> list[Path]:
    """
    :param folder: a results folder of run.py (``RESULTS/runs/<name>/result.json``) or a record folder of its
        ``--record`` (``RECORD/<name>.json``)
    :return: the result files in it, sorted
    """
    return sorted((folder / "runs").glob("*/result.json")) or sorted(folder.glob("*.json"))


def load_results(folders: Path | Sequence[Path]) -> list[dict[str, Any]]:
    """
    Read and merge the finished runs of one or more results or record folders (see :func:`result_files`), e.g. those
    of several machines that each ran a ``--shard`` of a grid.

    :return: the runs, sorted by run name, each once: a run found in several folders counts once if its results are
        the same everywhere (a record is a copy of its result.json)
    :raises ValueError: if a run has different results in two places (two machines ran it, or it was rerun), or a
        file is not a result of run.py
    """
    found: dict[str, tuple[Path, dict[str, Any]]] = {}
    for folder in [folders] if isinstance(folders, Path) else folders:
        for path in result_files(folder):
            result = read_json(path)
            if not isinstance(result, dict) or "name" not in result or "eval" not in result:
                raise ValueError(f"{path} is not a result.json of run.py")
            if result["name"] in found and found[result["name"]][1] != result:
                raise ValueError(
                    f"run {result['name']} has different results in {found[result['name']][0]} and {path}: keep one"
                )
            found.setdefault(result["name"], (path, result))
    return [found[name][1] for name in sorted(found)]


def method_of(result: dict[str, Any]) -> str:
    """:return: the method label of a run: ``<algo>`` or ``<algo>-<variant>``"""
    return result["algo"] + (f"-{result['variant']}" if result.get("variant") else "")


def eval_curve(result: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """
    :return: a run's eval timesteps and mean eval returns within its step budget (runs may train past ``steps`` to
        finish their last batch, by a different amount per algorithm, so evals after it are left out)
    """
    timesteps = np.asarray(result["eval"]["timesteps"], dtype=np.int64)
    keep = timesteps <= result["steps"]
    return timesteps[keep], np.asarray(result["eval"]["mean_returns"], dtype=float)[keep]


def curve_mean(timesteps: np.ndarray, returns: np.ndarray, budget: int) -> float:
    """
    :param timesteps: a run's eval timesteps (increasing, within the budget)
    :param returns: its mean eval return at each
    :param budget: its step budget
    :return: the mean of its evaluation curve: the area under the curve from step 0 to ``budget`` over ``budget``,
        with the curve linear between evaluations, the first evaluation's value held back to step 0 and the last
        one's held on to the budget (trapezoid rule); nan without evaluations. With evaluations every ``f`` steps up to
        the budget (``K`` of them): ``(1.5 r_1 + r_2 + ... + r_{K-1} + 0.5 r_K) / K``.
    """
    if len(timesteps) == 0:
        return float("nan")
    steps = np.concatenate(([0], timesteps, [budget])).astype(float)
    values = np.concatenate(([returns[0]], returns, [returns[-1]]))
    return float(np.sum(np.diff(steps) * (values[1:] + values[:-1]) / 2) / budget)


def reaches_budget(timesteps: np.ndarray, budget: int, eval_freq: int) -> bool:
    """
    :return: whether a run's evaluations go on to its budget: its last one within the budget is after
        ``budget - eval_freq`` (rl-zoo3 evaluates every ``n_envs * (eval_freq // n_envs)`` steps, at most
        ``eval_freq`` apart, so a run that went on to the budget has one there)
    """
    return len(timesteps) > 0 and int(timesteps[-1]) > budget - eval_freq


def max_return(returns: Sequence[float] | np.ndarray) -> float:
    """:return: the max average return: the best of a run's mean eval returns (nan without evaluations)"""
    return float(np.max(returns)) if len(returns) else float("nan")


def final_return(returns: Sequence[float] | np.ndarray) -> float:
    """:return: the final return: the mean of a run's last :data:`N_FINAL_EVALS` mean eval returns (nan without any)"""
    return float(np.mean(returns[-N_FINAL_EVALS:])) if len(returns) else float("nan")


def threshold_crossing(timesteps: np.ndarray, returns: np.ndarray, threshold: float) -> int | None:
    """:return: the steps to threshold: the step of the first evaluation with a mean return >= ``threshold``, or None"""
    crossed = np.flatnonzero(returns >= threshold)
    return int(timesteps[crossed[0]]) if len(crossed) else None


def episodes_by(result: dict[str, Any], step: int) -> int:
    """:return: the training episodes a run completed by env step ``step`` (from its training env's Monitor)"""
    return int(np.count_nonzero(np.asarray(result["train_episodes"]["timesteps"]) <= step))


def command_line() -> list[str]:
    """
    :return: this process's command line as it was given: ``[python, -m, module, args...]`` for a module run with
        ``-m`` (``sys.argv[0]`` holds the module's file there), else ``[python, *sys.argv]``
    """
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name:
        return [sys.executable, "-m", spec.name.removesuffix(".__main__"), *sys.argv[1:]]
    return [sys.executable, *sys.argv]


def module_command(module: str, words: Iterable[str]) -> str:
    """:return: ``python -m <module> <words>``, the command of a measurement as its report names it"""
    return " ".join(["python", "-m", module, *words])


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
        under ``root``, or under this checkout's root, (also as ``--option=PATH``) relative to it, a script of the
        benchmarks (``python benchmarks/run.py``, as they ran before they became a package) as its module (``python -m
        benchmarks.run``), everything else unchanged
    """
    words = shlex.split(command)
    if not words:
        return command
    root = root or guess_root(words)
    if PYTHON_NAME.fullmatch(Path(words[0]).name):
        words[0] = "python"

    def relative(path: str) -> str:
        # the root the run ran in, or this checkout's (a grid run from a second worktree into this one's folders)
        for base in (root, str(ROOT)):
            if base and Path(path).is_absolute() and Path(path).is_relative_to(base):
                return str(Path(path).relative_to(base))
        return path

    for i, word in enumerate(words[1:], start=1):
        option, sep, value = word.partition("=")
        words[i] = f"{option}={relative(value)}" if word.startswith("-") and sep else relative(word)
    script = re.fullmatch(r"benchmarks/(\w+)\.py", words[1]) if len(words) > 1 and words[0] == "python" else None
    if script:  # run as a script before the benchmarks became a package: now a module
        words[1:2] = ["-m", f"benchmarks.{script.group(1)}"]
    return shlex.join(words)


def result_root(result: dict[str, Any]) -> str | None:
    """:return: the repository root a run ran in: as run.py recorded it, else guessed from its zoo command"""
    return result.get("root") or guess_root(shlex.split(result["command"]))


def record_of(result: dict[str, Any]) -> dict[str, Any]:
    """
    :param result: a run's ``result.json``, with the absolute paths of the machine that ran it
    :return: its record (``run --record``), to commit: the same, with the command lines as a reader reruns them from
        the repository root (:func:`rerunnable`) and ``root`` ``"."``
    """
    root = result_root(result)
    commands = {key: rerunnable(result[key], root) for key in ("command", "runner_command") if key in result}
    return {**result, **commands, "root": "."}
