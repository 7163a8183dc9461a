"""Smoke test of ``benchmarks.speed``: both measurements end to end on a tiny Pendulum budget (no timing asserted)."""

import json
import math
import subprocess
import sys
from pathlib import Path

from tests.test_benchmarks_smoke import ROOT, run_module

ARGS = [
    "--env", "Pendulum-v1",
    "--rounds", "2",
    "--critic-updates", "100",
    "--env-steps", "400",
    "--n-steps", "200",
]  # fmt: skip


def test_speed_benchmark(tmp_path: Path) -> None:
    run_module("speed", *ARGS, "--output", str(tmp_path))
    result = json.loads((tmp_path / "speed.json").read_text())
    critic, env = result["critic"], result["env_steps"]

    assert set(critic["rates"]) == {"sb3_style", "qprop_autograd", "qprop"}
    for name, rates in critic["rates"].items():
        assert len(rates) == 2, name  # the warm-up round is dropped
        assert all(rate > 0 and math.isfinite(rate) for rate in rates), name
    for name in ("qprop_autograd", "qprop"):  # median of per-round ratios to the baseline of the same round
        per_round = sorted(r / b for r, b in zip(critic["rates"][name], critic["rates"]["sb3_style"], strict=True))
        assert math.isclose(critic["ratio_over_sb3_style"][name], (per_round[0] + per_round[1]) / 2)

    assert set(env["rates"]) == {"trpo", "qprop", "qprop_autograd", "ppo"}
    assert all(len(rates) == 2 and min(rates) > 0 for rates in env["rates"].values())
    per_round = sorted(q / t for q, t in zip(env["rates"]["qprop"], env["rates"]["trpo"], strict=True))
    assert math.isclose(env["ratio_over_trpo"]["qprop"], (per_round[0] + per_round[1]) / 2)
    assert 0 < env["qprop_critic_share"] < 1
    assert result["machine"]["torch_threads"] == 1

    markdown = (tmp_path / "speed.md").read_text()
    assert "--env Pendulum-v1" in markdown
    assert "| QProp (default): chunked sampling, FusedCriticTrainer |" in markdown
    assert "of QProp's wall-clock time" in markdown


def test_speed_benchmark_async_critic(tmp_path: Path) -> None:
    """The async_critic measurement alone (--only-async), with fork to keep it short."""
    args = ["--env", "Pendulum-v1", "--rounds", "2", "--env-steps", "400", "--n-steps", "200"]
    async_args = ["--async-critic", "--only-async", "--async-configs", "dummy:1", "--start-method", "fork"]
    rows = ["--async-rows", "qprop", "qprop_async", "qprop_async_sb3_forward"]
    run_module("speed", *args, *async_args, *rows, "--startup-methods", "fork", "--output", str(tmp_path))
    result = json.loads((tmp_path / "speed.json").read_text())
    assert "critic" not in result and "env_steps" not in result
    section = result["async"]
    assert section["start_method"] == "fork" and set(section["startup_seconds"]) == {"fork"}
    assert section["startup_seconds"]["fork"] > 0
    (config,) = section["configs"]
    assert (config["vec_env"], config["n_envs"]) == ("dummy", 1)
    assert set(config["rates"]) == {"trpo", "qprop", "qprop_async", "qprop_async_sb3_forward"}
    assert section["rows"] == ["qprop", "qprop_async", "qprop_async_sb3_forward"]
    assert all(len(rates) == 2 and min(rates) > 0 for rates in config["rates"].values())
    per_round = sorted(config["ratio_over_trpo_per_round"]["qprop_async"])
    assert math.isclose(config["ratio_over_trpo"]["qprop_async"], (per_round[0] + per_round[1]) / 2)
    for name in ("qprop_critic", "qprop_async_wait", "qprop_async_background"):
        assert all(0 < share < 1 for share in config["critic_share_per_round"][name]), name
    assert [stats["rounds"] for stats in config["async_critic_stats"]] == [2, 2]  # 400 steps: two rounds of 200
    assert config["async_critic_stats_row"] == "qprop_async"
    assert len(result["load_average"]["start"]) == 3

    markdown = (tmp_path / "speed.md").read_text()
    assert "| dummy x 1 | QProp, `async_critic=True` |" in markdown
    assert "| dummy x 1 | QProp, `async_critic=True`, SB3's rollout forward |" in markdown
    assert "Start-up of the critic process" in markdown and "Load average" in markdown


def test_speed_benchmark_contention(tmp_path: Path) -> None:
    """The ceiling measurement alone: TRPO alone and beside a busy critic process, which is stopped after each round."""
    args = ["--env", "Pendulum-v1", "--rounds", "2", "--env-steps", "400", "--n-steps", "200"]
    contention = ["--contention", "--only-async", "--async-configs", "dummy:1", "--contention-duty", "1.0", "0.5"]
    run_module("speed", *args, *contention, "--output", str(tmp_path))
    result = json.loads((tmp_path / "speed.json").read_text())
    assert "async" not in result and "critic" not in result
    (config,) = result["contention"]["configs"]
    assert set(config["rates"]) == {"alone", "beside_1.0", "beside_0.5"}
    assert all(len(rates) == 2 and min(rates) > 0 for rates in config["rates"].values())
    for key in ("beside_1.0", "beside_0.5"):
        expected = [r / a for r, a in zip(config["rates"][key], config["rates"]["alone"], strict=True)]
        assert config["ratio_over_alone_per_round"][key] == expected
    assert "| dummy x 1 |" in (tmp_path / "speed.md").read_text()


def test_speed_benchmark_rejects_bad_duty(tmp_path: Path) -> None:
    """A duty outside (0, 1] is refused by the parser, before anything is measured or written."""
    command = [sys.executable, "-m", "benchmarks.speed", "--contention", "--only-async"]
    process = subprocess.run(
        [*command, "--contention-duty", "0", "--output", str(tmp_path / "out")], capture_output=True, text=True, cwd=ROOT
    )
    assert process.returncode == 2 and "--contention-duty" in process.stderr
    assert not (tmp_path / "out").exists()
