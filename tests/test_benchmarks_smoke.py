"""Smoke test of the benchmarks: ``python -m benchmarks.run`` on a tiny grid, resume behaviour, ``benchmarks.analyze``."""

import argparse
import csv
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from benchmarks import analyze, common, run
from benchmarks.common import ROOT, read_json

ENV_ID = "Pendulum-v1"
# 1500 steps of Pendulum-v1 (three evaluations of 2 episodes), with small batches: QProp and TRPO 256 steps per env
# (their YAMLs have 2 envs), PPO 128 (4 envs); QProp trains its critic from the first batch on. The variants replace
# the plain QProp run: qprop-none (no control variate) and qprop-conservative (QProp's default).
RUN_ARGS = [
    "--algos", "qprop", "ppo", "trpo",
    "--envs", ENV_ID,
    "--seeds", "0",
    "--steps", "1500",
    "--eval-freq", "500",
    "--eval-episodes", "2",
    "--jobs", "2",
    "--variants", "none=eta_mode:'none'", "conservative=eta_mode:'conservative'",
    "--hyperparams", "qprop/n_steps:256", "qprop/learning_starts:256", "ppo/n_steps:128", "trpo/n_steps:256",
]  # fmt: skip
NAMES = [f"{method}_{ENV_ID}_s0" for method in ("qprop-none", "qprop-conservative", "ppo", "trpo")]


def run_module(module: str, *args: str) -> subprocess.CompletedProcess:
    """
    Run ``python -m benchmarks.<module>`` from the repository root, single-threaded, failing the test with its output if
    it fails.
    """
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    process = subprocess.run(
        [sys.executable, "-m", f"benchmarks.{module}", *args], capture_output=True, text=True, env=env, cwd=ROOT
    )
    assert process.returncode == 0, f"benchmarks.{module} failed:\n{process.stdout}\n{process.stderr}"
    return process


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The results folder of the tiny grid, run once for the module."""
    folder = tmp_path_factory.mktemp("bench") / "results"
    run_module("run", *RUN_ARGS, "--results", str(folder))
    return folder


def test_result_files(results: Path) -> None:
    runs = sorted(path.name for path in (results / "runs").iterdir() if path.is_dir())
    assert runs == sorted(NAMES)
    for name in NAMES:
        run_dir = results / "runs" / name
        assert (run_dir / "stdout.log").is_file()
        assert (run_dir / "stderr.log").is_file()
        result = json.loads((run_dir / "result.json").read_text())
        algo, variant = [*name.split("_")[0].split("-", 1), None][:2]
        assert (result["name"], result["algo"], result["variant"], result["env"], result["seed"]) == (
            name,
            algo,
            variant,
            ENV_ID,
            0,
        )
        assert (result["steps"], result["eval_freq"], result["eval_episodes"]) == (1500, 500, 2)
        assert result["trained_timesteps"] >= 1500
        assert result["eval"]["timesteps"] == [500, 1000, 1500]
        assert len(result["eval"]["mean_returns"]) == 3
        assert all(len(episodes) == 2 for episodes in result["eval"]["returns"])
        assert result["eval"]["mean_returns"][0] == pytest.approx(sum(result["eval"]["returns"][0]) / 2)
        episodes = result["train_episodes"]
        n_episodes = len(episodes["returns"])
        assert n_episodes >= 1
        assert episodes["episodes"] == list(range(1, n_episodes + 1))
        assert episodes["timesteps"] == sorted(episodes["timesteps"])
        assert all(length == 200 for length in episodes["lengths"])  # Pendulum-v1 always truncates at 200
        # Lockstep sub-envs: an episode ends at n_envs times its sub-env's step count.
        assert episodes["timesteps"][0] == 200 * result["n_envs"]
        assert result["n_envs"] == {"qprop": 2, "ppo": 4, "trpo": 2}[algo]
        assert result["wall_time_s"] > 0
        assert f"--algo {algo} --env {ENV_ID} -n 1500 --seed 0" in result["command"]
        assert shlex.split(result["runner_command"])[:4] == [sys.executable, "-m", "benchmarks.run", *RUN_ARGS[:1]]
        assert result["root"] == str(ROOT)
        for package in ("python", "torch", "stable-baselines3", "sb3-contrib", "rl-zoo3", "gymnasium", "mujoco", "sb3-qprop"):
            assert result["versions"][package]
        assert {"platform", "cpu_model", "cpu_count"} <= set(result["machine"])
    qprop_none = json.loads((results / "runs" / NAMES[0] / "result.json").read_text())
    assert qprop_none["hyperparams"]["eta_mode"] == "none"
    assert qprop_none["hyperparams"]["n_steps"] == 256


def test_analyze(results: Path, tmp_path: Path) -> None:
    out = tmp_path / "docs"
    run_module("analyze", "--results", str(results), "--out", str(out), "--threshold", f"{ENV_ID}=-100000")
    for name in (
        f"curves_{ENV_ID}.png",
        f"ablation_{ENV_ID}.png",
        "table.md",
        "results.md",
        "summary.csv",
        "aggregate.json",
        "aggregate.csv",
    ):
        assert (out / name).stat().st_size > 0, name
    table = (out / "table.md").read_text()
    assert "| Env | Threshold | Method |" in table
    assert "| Mean of eval curve (AUC / budget) |" in table and "## Aggregate over envs (rliable statistics)" in table
    assert "Seeds: 0" in table and "1,500 env steps" in table
    # Commands to rerun from the repository root (the results folder, outside it, stays absolute).
    assert "\npython -m benchmarks.run --algos qprop ppo trpo " in table and sys.executable not in table
    assert f"\npython -m sb3_qprop.zoo train --algo ppo --env {ENV_ID} -n 1500 --seed 0 -f {results}/runs/" in table
    # Any return crosses the threshold -100000: at the first eval (500 steps).
    # Training episodes completed by then: one of each of QProp's 2 envs (at 400 steps), none of PPO's 4 envs yet (800).
    assert f"| {ENV_ID} | -100000 | qprop-none | 1 |" in table
    assert f"| {ENV_ID} | -100000 | ppo | 1 |" in table
    assert "| 500 | 2 | 1/1 |" in table and "| 500 | 0 | 1/1 |" in table
    assert f"![{ENV_ID}: learning curves](curves_{ENV_ID}.png)" in (out / "results.md").read_text()
    with (out / "summary.csv").open() as file:
        rows = {row["method"]: row for row in csv.DictReader(file)}
    assert set(rows) == {"qprop-none", "qprop-conservative", "ppo", "trpo"}
    assert float(rows["ppo"]["steps_to_threshold_mean"]) == 500
    # Mean of the evaluation curve: evals at 500, 1000, 1500 of a 1500-step budget, the first held back to step 0.
    returns = json.loads((results / "runs" / f"ppo_{ENV_ID}_s0" / "result.json").read_text())["eval"]["mean_returns"]
    expected = (1.5 * returns[0] + returns[1] + 0.5 * returns[2]) / 3
    assert float(rows["ppo"]["curve_mean_mean"]) == pytest.approx(expected)
    aggregate = json.loads((out / "aggregate.json").read_text())
    assert aggregate["envs"] == [ENV_ID] and list(aggregate["methods"]) == ["qprop-conservative", "qprop-none", "trpo", "ppo"]
    assert {(r["method"], r["baseline"]) for r in aggregate["probability_of_improvement"]} == {
        (method, baseline) for method in ("qprop-conservative", "qprop-none") for baseline in ("trpo", "ppo")
    }
    assert float(rows["qprop-none"]["episodes_to_threshold_mean"]) == 2
    # With the default threshold (-200) nothing crosses in 1500 steps.
    run_module("analyze", "--results", str(results), "--out", str(out))
    assert "not reached" in (out / "table.md").read_text()


def test_resume(results: Path) -> None:
    runs = results / "runs"
    before = {name: (runs / name / "result.json").read_bytes() for name in NAMES}
    # Everything done: nothing reruns.
    process = run_module("run", *RUN_ARGS, "--results", str(results))
    assert "4 done before, 0 to run" in process.stdout
    assert {name: (runs / name / "result.json").read_bytes() for name in NAMES} == before
    # An interrupted run (a folder without result.json) is deleted and redone; the others are kept as they are.
    redo = runs / f"trpo_{ENV_ID}_s0"
    (redo / "result.json").unlink()
    (redo / "partial.txt").write_text("left by an interrupted run")
    process = run_module("run", *RUN_ARGS, "--results", str(results))
    assert "3 done before, 1 to run" in process.stdout
    assert f"removing incomplete trpo_{ENV_ID}_s0" in process.stdout
    assert not (redo / "partial.txt").exists()
    redone = json.loads((redo / "result.json").read_text())
    assert redone["eval"]["timesteps"] == [500, 1000, 1500]
    assert {name: (runs / name / "result.json").read_bytes() for name in NAMES if name != redo.name} == {
        name: data for name, data in before.items() if name != redo.name
    }


def test_rerunnable_commands() -> None:
    """
    Recorded commands become commands to rerun from the repository root: ``python``, relative paths. Runner commands
    of both forms become ``python -m benchmarks.run``: the runs recorded before the benchmarks were a package ran
    ``python benchmarks/run.py``, which no longer runs.
    """
    zoo = (
        "/work/bench-venv/bin/python -m sb3_qprop.zoo train --algo qprop --env Hopper-v5 -n 300000 "
        "-f /work/bench/benchmarks/results_abl/runs/qprop-none_Hopper-v5_s0 --hyperparams 'eta_mode:'\"'\"'none'\"'\"''"
    )
    expected = (
        "python -m sb3_qprop.zoo train --algo qprop --env Hopper-v5 -n 300000 "
        "-f benchmarks/results_abl/runs/qprop-none_Hopper-v5_s0 --hyperparams 'eta_mode:'\"'\"'none'\"'\"''"
    )
    assert common.guess_root(zoo.split()) == "/work/bench"
    assert common.rerunnable(zoo) == expected
    assert common.rerunnable(zoo, "/work/bench") == expected
    assert common.rerunnable("/usr/bin/python3.11 /repo/benchmarks/run.py --results=/repo/out", "/repo") == (
        "python -m benchmarks.run --results=out"
    )
    assert common.rerunnable("/usr/bin/python3.11 -m benchmarks.run --results=/repo/out", "/repo") == (
        "python -m benchmarks.run --results=out"
    )
    # A record (run --record, committed) holds the commands in this form and root ".", whichever root it ran in
    result = {"seed": 0, "command": zoo, "runner_command": "/venv/bin/python3 -m benchmarks.run --results=/work/bench/r"}
    result["root"] = "/work/bench"
    assert common.record_of(result) == {
        "seed": 0,
        "command": expected,
        "runner_command": "python -m benchmarks.run --results=r",
        "root": ".",
    }
    assert common.record_of(common.record_of(result)) == common.record_of(result)  # a record is its own record
    runner = "/root/venv/bin/python benchmarks/run.py --seeds 0 --results /tmp/results"  # nothing under a root
    assert common.rerunnable(runner) == "python -m benchmarks.run --seeds 0 --results /tmp/results"
    report = f"# Benchmark\n\nRunner commands:\n\n```\n{runner}\n{zoo}\n```\n"
    assert analyze.relativise_report(report) == (
        "# Benchmark\n\nRunner commands:\n\n```\n"
        "python -m benchmarks.run --seeds 0 --results /tmp/results\n" + expected + "\n```\n"
    )
    relative = "python benchmarks/run.py --algos trpo --results benchmarks/results\n"  # as an older report has it
    assert analyze.relativise_report(relative) == "python -m benchmarks.run --algos trpo --results benchmarks/results\n"


def test_shards_partition_the_grid() -> None:
    grid = [run.RunSpec("trpo", f"Env{i}-v5", seed) for seed in range(3) for i in range(7)]
    shards = [run.shard(grid, k, 4) for k in range(1, 5)]
    assert sorted(r.name for part in shards for r in part) == sorted(r.name for r in grid)
    assert [len(part) for part in shards] == [6, 5, 5, 5]
    assert shards[1][0] is grid[1]
    for bad in ("0/4", "5/4", "2", "a/b", "1/0"):
        with pytest.raises(ValueError, match="--shard"):
            run.parse_shard(bad)


def grid_args(**kwargs: Any) -> argparse.Namespace:
    """:return: run.py's parsed command line for a grid on Hopper-v5, seed 0, with ``kwargs`` replacing defaults"""
    defaults = dict(envs=["Hopper-v5"], seeds=[0], hyperparams=[], ablation=False, variants=[], variant_algos=["qprop"])
    return argparse.Namespace(**{**defaults, "shard": None, **kwargs})


def test_qprop_ppo_run_names(capsys: pytest.CaptureFixture[str]) -> None:
    """``--algos qprop-ppo``: an algorithm of its own, whose run names no variant of ``qprop`` can take."""
    from sb3_qprop.zoo.fallback import FALLBACKS

    assert set(run.QPROP_ALGOS) == set(FALLBACKS)
    args = grid_args(algos=["qprop", "qprop-ppo", "ppo"], variants=["none=eta_mode:'none'"])
    args.variant_algos = ["qprop", "qprop-ppo"]
    args.hyperparams = ["qprop-ppo/n_steps:128", "qprop/n_steps:256"]
    grid = run.build_grid(args)
    assert [spec.name for spec in grid] == ["qprop-none_Hopper-v5_s0", "qprop-ppo-none_Hopper-v5_s0", "ppo_Hopper-v5_s0"]
    assert [spec.hyperparams for spec in grid] == [["n_steps:256", "eta_mode:'none'"], ["n_steps:128", "eta_mode:'none'"], []]
    algos = [*run.QPROP_ALGOS, "ppo"]
    assert [run.split_method(spec.method, algos) for spec in grid] == [("qprop", "none"), ("qprop-ppo", "none"), ("ppo", None)]
    assert run.split_method("qprop-ppo", algos) == ("qprop-ppo", None)
    assert run.split_method("qprop-original-scaling", algos) == ("qprop", "original-scaling")
    with pytest.raises(ValueError, match="starts with none"):
        run.split_method("sac-x", algos)
    # A qprop variant named ppo (or ppo-...) would name its runs as qprop-ppo's: refused, with or without qprop-ppo
    for algos_asked in (["qprop"], ["qprop", "qprop-ppo"]):
        for variant in ("ppo", "ppo-none"):
            with pytest.raises(ValueError, match="would read as algorithm 'qprop-ppo'"):
                run.build_grid(grid_args(algos=algos_asked, variants=[f"{variant}=eta_mode:'none'"]))
    run.build_grid(grid_args(algos=["qprop"], variants=["ppox=eta_mode:'none'", "none-ppo=eta_mode:'none'"]))  # no clash
    # The zoo command and the rl-zoo3 log folder are the algorithm's, so collect_result finds the run's outputs.
    assert run.main(["--algos", "qprop-ppo", "--envs", "Hopper-v5", "--seeds", "0", "--dry-run"]) == 0
    (line,) = capsys.readouterr().out.splitlines()
    assert line.startswith("qprop-ppo_Hopper-v5_s0: ") and " --algo qprop-ppo --env Hopper-v5 " in line


def test_env_kwargs_items(capsys: pytest.CaptureFixture[str]) -> None:
    """A variant's ``env.KEY:VALUE`` items go to rl-zoo3's --env-kwargs (training and eval envs), the rest to
    --hyperparams; an item without a key is refused."""
    variant = "v4obs=env.include_cfrc_ext_in_observation:False n_steps:512 env.contact_cost_weight:0.0"
    args = ["--algos", "trpo", "--variant-algos", "trpo", "--variants", variant, "--envs", "Ant-v5", "--seeds", "0"]
    assert run.main([*args, "--dry-run"]) == 0
    (line,) = capsys.readouterr().out.splitlines()
    assert line.startswith("trpo-v4obs_Ant-v5_s0: ")
    command = shlex.split(line.split(": ", 1)[1])
    assert command[command.index("--hyperparams") + 1 :][:1] == ["n_steps:512"]
    assert command[command.index("--env-kwargs") + 1 :] == ["include_cfrc_ext_in_observation:False", "contact_cost_weight:0.0"]
    assert run.split_env_kwargs(["a:1", "env.b:2"]) == (["a:1"], ["b:2"])
    with pytest.raises(ValueError, match="is not key:value"):
        run.parse_variant("bad=env.:1")


def test_record_counts_as_done(tmp_path: Path) -> None:
    """--record copies each result (with its CPU time); a fresh results folder with the same record reruns nothing."""
    record = tmp_path / "record"
    args = [*RUN_ARGS[: RUN_ARGS.index("--variants")], "--algos", "trpo", "--hyperparams", "trpo/n_steps:256"]
    run_module("run", *args, "--results", str(tmp_path / "first"), "--record", str(record))
    recorded = json.loads((record / f"trpo_{ENV_ID}_s0.json").read_text())
    assert recorded["cpu_time_s"] > 0
    steps = recorded["train_log"]["time/total_timesteps"]  # the training tables printed by SB3's logger
    assert len(steps) >= 2 and len(recorded["train_log"]["train/explained_variance"]) == len(steps)
    assert recorded["eval"]["timesteps"] == [500, 1000, 1500]
    # The record names neither this checkout nor the interpreter's path: its commands rerun from the repository root
    text = (record / f"trpo_{ENV_ID}_s0.json").read_text()
    assert recorded["root"] == "." and str(ROOT) not in text and sys.executable not in text
    assert recorded["runner_command"].startswith("python -m benchmarks.run ")
    assert recorded["command"].startswith("python -m sb3_qprop.zoo train ")
    process = run_module("run", *args, "--results", str(tmp_path / "second"), "--record", str(record))
    assert "1 done before, 0 to run" in process.stdout
    assert not (tmp_path / "second" / "runs" / f"trpo_{ENV_ID}_s0").exists()


def documented_run_commands() -> list[list[str]]:
    """
    :return: the arguments of the ``python -m benchmarks.run`` commands in the bash blocks of the benchmark pages
        (docs/benchmarks/*.md), continuation lines joined and the page's shell variables (``NAME="..."``) expanded
    """
    commands = []
    for page in sorted((ROOT / "docs" / "benchmarks").glob("*.md")):
        text = page.read_text()
        variables = {name: " ".join(value.split()) for name, value in re.findall(r"\b([A-Z]\w*)=\"([^\"]*)\"", text)}
        for block in re.findall(r"```bash\n(.*?)```", text, flags=re.DOTALL):
            for line in block.replace("\\\n", " ").splitlines():
                if line.startswith("python -m benchmarks.run "):
                    for name in sorted(variables, key=len, reverse=True):
                        line = line.replace(f"${name}", variables[name])
                    commands.append(shlex.split(line, comments=True)[3:])
    return commands


def test_recorded_runs_count_as_done(tmp_path: Path) -> None:
    """
    The runs recorded under docs/benchmarks/*/runs*/ (most of them by ``python benchmarks/run.py``, before the
    benchmarks were a package) are done for the documented ``python -m benchmarks.run`` commands that record there:
    every record of such a folder is found for a run of a command's grid, with the command's settings.
    """
    covered: dict[Path, set[str]] = {}
    for words in documented_run_commands():
        args = run.build_parser().parse_args([*words, "--results", str(tmp_path)])  # only the records count
        if args.record is None or not (ROOT / args.record).is_dir():
            continue
        record = ROOT / args.record
        covered.setdefault(record, set())
        for spec in run.build_grid(args):
            kept = run.kept_result(tmp_path / "runs" / spec.name, record)
            if kept is not None:
                assert run.check_existing(spec, kept, args) == {}, spec.name
                assert read_json(kept)["name"] == spec.name
                covered[record].add(spec.name)
    assert {ROOT / "docs/benchmarks/optimal_eta/runs", ROOT / "docs/benchmarks/table1/runs"} <= set(covered)
    for record, names in covered.items():
        assert names == {path.stem for path in record.glob("*.json")}, record
    legacy = [r for r in map(read_json, (ROOT / "docs/benchmarks/optimal_eta/runs").glob("*.json")) if r["runner_command"]]
    assert any("benchmarks/run.py" in shlex.split(r["runner_command"])[1] for r in legacy)  # the old form is among them
