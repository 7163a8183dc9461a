"""Smoke test of ``python -m benchmarks.critic``: every critic option end to end on a tiny Pendulum budget."""

import json
import math
from pathlib import Path

from tests.test_benchmarks_smoke import run_module

OPTIONS = ("paper", "td3-sizes", "td3-twin", "td3")
DPG_KINDS = ("dpg_batch", "dpg_replay", "dpg_recent")
ARGS = [
    "--envs", "Pendulum-v1",
    "--train-steps", "1600",
    "--n-steps", "200",
    "--learning-starts", "400",
    "--qf-updates-ratio", "0.25",
    "--reference-steps", "800",
    "--replay-states", "1000",
    "--recent-window", "500",
    "--n-bootstrap", "200",
]  # fmt: skip


def is_cosine(value: float) -> bool:
    return math.isfinite(value) and -1 - 1e-9 <= value <= 1 + 1e-9


def test_critic_benchmark(tmp_path: Path) -> None:
    run_module("critic", *ARGS, "--output", str(tmp_path))
    result = json.loads((tmp_path / "critic.json").read_text())
    assert {"command", "complete", "setup", "results", "wall_s", "machine"} <= set(result)
    assert result["complete"] is True
    assert list(result["setup"]["options"]) == list(OPTIONS)
    assert result["setup"]["snapshots"] == [1600]  # default: the end of training
    assert set(result["results"]) == {"Pendulum-v1"}
    runs = result["results"]["Pendulum-v1"]
    assert set(runs) == set(OPTIONS)
    for option, run in runs.items():
        assert run["timesteps"] >= 1600 and run["train_s"] > 0, option
        assert list(run["snapshots"]) == ["1600"], option
        for snapshot, row in run["snapshots"].items():
            where = (option, snapshot)
            assert row["timesteps"] >= int(snapshot), where
            assert row["frozen_check"] is True, where
            assert row["n_qf_updates"] > 0, where  # the critic was trained before the first snapshot
            assert (row["reference"]["n_batches"], row["reference"]["steps"]) == (2, 800), where
            assert row["reference"]["norm"] > 0 and is_cosine(row["reference"]["half_split_cosine"]), where
            for key in (*DPG_KINDS, "gae_batch"):
                gradient = row["gradients"][key]
                cosines = [gradient["cosine_all"], gradient["cosine_mean_net"], gradient["row_cosine_mean"]]
                cosines += [*gradient["cosine_all_ci95"], *gradient["cosine_mean_net_ci95"], *gradient["row_cosines_mean_net"]]
                assert all(is_cosine(value) for value in cosines), (*where, key)
            assert len(row["gradients"]["dpg_batch"]["row_cosines_mean_net"]) == 2, where  # one per reference batch
            assert len(row["gradients"]["dpg_replay"]["row_cosines_mean_net"]) == 10, where  # one per replay group
            assert row["gradients"]["dpg_replay"]["norm_mean_net"] > 0, where
            assert is_cosine(row["correlation"]["pooled"]) and is_cosine(row["correlation"]["per_batch_mean"]), where
            critic = row["critic"]
            assert critic["replay"]["n_states"] == 1000, where
            assert critic["replay"]["td_loss"] >= 0 and math.isfinite(critic["replay"]["q_mean"]), where
            assert math.isfinite(critic["last_iteration_qf_loss"]), where

    markdown = (tmp_path / "critic.md").read_text()
    assert result["command"] in markdown and result["machine"]["cpu"] in markdown
    assert result["command"].startswith("python -m benchmarks.critic --envs Pendulum-v1 ")
    assert "### Pendulum-v1" in markdown and "## Reading" in markdown
    assert all(f"| {option} | " in markdown for option in OPTIONS)

    # a snapshot during training measures without changing the training: the same model at 1600 steps as without it
    twice = tmp_path / "twice"
    run_module("critic", *ARGS, "--options", "paper", "--snapshots", "800", "1600", "--output", str(twice))
    snapshots = json.loads((twice / "critic.json").read_text())["results"]["Pendulum-v1"]["paper"]["snapshots"]
    assert list(snapshots) == ["800", "1600"]
    assert 800 <= snapshots["800"]["timesteps"] < snapshots["1600"]["timesteps"]
    assert snapshots["800"]["fingerprint"] != snapshots["1600"]["fingerprint"]
    end = runs["paper"]["snapshots"]["1600"]
    assert snapshots["1600"]["fingerprint"] == end["fingerprint"]
    assert snapshots["1600"]["gradients"] == end["gradients"]  # the same measurement, to the last digit

    # --from-json rewrites the report from the json alone, identically
    again = tmp_path / "again"
    run_module("critic", "--from-json", str(tmp_path / "critic.json"), "--output", str(again))
    assert (again / "critic.md").read_text() == markdown
    assert not (again / "critic.json").exists()
