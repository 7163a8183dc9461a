"""Smoke test of benchmarks/speed.py: both measurements end to end on a tiny Pendulum budget (no timing asserted)."""

import json
import math
from pathlib import Path

from tests.test_benchmarks_smoke import run_script

ARGS = [
    "--env", "Pendulum-v1",
    "--rounds", "2",
    "--critic-updates", "100",
    "--env-steps", "400",
    "--n-steps", "200",
]  # fmt: skip


def test_speed_benchmark(tmp_path: Path) -> None:
    run_script("speed.py", *ARGS, "--output", str(tmp_path))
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
