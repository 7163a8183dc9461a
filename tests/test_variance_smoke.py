"""Smoke test of ``python -m benchmarks.variance``: the gradient-variance benchmark end to end on a tiny Pendulum budget."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch as th

from benchmarks import variance
from benchmarks.common import ROOT

ESTIMATORS = ("none", "standard", "conservative", "aggressive", "optimal")
BATCH_SIZES = (200, 400)
ARGS = [
    "--env", "Pendulum-v1",
    "--train-steps", "2000",
    "--n-steps-train", "500",
    "--learning-starts", "500",
    "--batch-sizes", *map(str, BATCH_SIZES),
    "--n-batches", "3",
    "--reference-steps", "800",
    "--reference-batch", "400",
    "--bandit-batch-sizes", "32",
    "--bandit-batches", "3",
    "--timing-iterations", "1",
]  # fmt: skip
ROW_KEYS = {
    "total_variance",
    "variance_ratio_to_none",
    "variance_ratio_ci95",
    "cosine_diff_to_none_mean",
    "cosine_diff_to_none_se",
    "along_reference_mean",
    "along_reference_ratio_to_none",
    "cosine_mean",
    "cosine_std",
    "cosine_of_mean_estimate",
    "mean_norm",
    "eta_active_fraction",
    "eta_negative_fraction",
    "cosines",
}


def test_variance_benchmark(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    process = subprocess.run(
        [sys.executable, "-m", "benchmarks.variance", *ARGS, "--output", str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    assert process.returncode == 0, f"variance.py failed:\n{process.stdout}\n{process.stderr}"
    for name in ("variance.md", "variance.json", "variance.png"):
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0, name

    result = json.loads((tmp_path / "variance.json").read_text())
    assert {"command", "setup", "batch_sizes", "n_batches", "estimators", "reference", "results", "wall_s", "machine"} <= set(
        result
    )
    assert result["batch_sizes"] == list(BATCH_SIZES)
    assert result["n_batches"] == 3
    assert result["estimators"] == list(ESTIMATORS)
    assert result["setup"]["frozen_check"] is True
    assert result["setup"]["normalize_advantage"] is False
    assert result["setup"]["n_qf_updates"] > 0  # the critic was trained, so the control variate is active
    reference = result["reference"]
    assert (reference["estimator"], reference["n_batches"], reference["steps"]) == ("none", 2, 800)
    assert math.isfinite(reference["norm"]) and reference["norm"] > 0
    assert set(result["results"]) == {str(size) for size in BATCH_SIZES}
    for size in BATCH_SIZES:
        rows = result["results"][str(size)]
        assert set(rows) == set(ESTIMATORS)
        assert rows["none"]["variance_ratio_to_none"] == 1.0
        assert rows["none"]["variance_ratio_ci95"] == [1.0, 1.0]
        assert rows["none"]["cosine_diff_to_none_mean"] == 0.0
        assert math.isclose(rows["none"]["along_reference_ratio_to_none"], 1.0)
        for estimator, row in rows.items():
            assert set(row) == ROW_KEYS, estimator
            assert len(row["cosines"]) == 3
            for key, value in row.items():
                values = value if isinstance(value, list) else [value]
                assert all(math.isfinite(v) for v in values), (size, estimator, key)
            assert row["total_variance"] > 0
            assert all(-1 - 1e-9 <= c <= 1 + 1e-9 for c in row["cosines"])
        assert rows["none"]["eta_active_fraction"] == 0.0
        assert rows["standard"]["eta_active_fraction"] == 1.0
        assert 0 < rows["conservative"]["eta_active_fraction"] < 1
        assert 0 <= rows["optimal"]["eta_active_fraction"] <= 1

    level = result["eta_level"]
    assert level["n_folds"] == 8
    assert set(level["results"]) == {str(size) for size in BATCH_SIZES}
    for size in BATCH_SIZES:
        check_level_summary(level["results"][str(size)], n_batches=3)
        # the advantage level per fold is the class's optimal estimator, composed from the fold pieces D_k
        assert math.isclose(
            level["results"][str(size)]["rows"]["advantage, per fold"]["total_variance"],
            result["results"][str(size)]["optimal"]["total_variance"],
            rel_tol=1e-4,
        )
        assert (
            level["results"][str(size)]["rows"]["none"]["total_variance"]
            == result["results"][str(size)]["none"]["total_variance"]
        )
        assert len(level["iteration_s"][str(size)]) == 1 and level["iteration_s"][str(size)][0] > 0
    bandit = level["bandit"]
    assert bandit["frozen_check"] is True
    assert bandit["batch_sizes"] == [32] and bandit["n_batches"] == 3
    check_level_summary(bandit["results"]["32"], n_batches=3)

    markdown = (tmp_path / "variance.md").read_text()
    assert "| B | estimator | total variance |" in markdown
    assert "## Level of eta* (eta_mode='optimal'): gradient or advantage" in markdown
    assert "### QuadraticBandit with a fitted critic" in markdown
    assert result["command"] in markdown and result["command"].startswith("python -m benchmarks.variance --env Pendulum-v1 ")
    assert result["machine"]["cpu"] in markdown

    # --from-json rewrites the report from the json alone, identically
    again = tmp_path / "again"
    process = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.variance",
            "--from-json",
            str(tmp_path / "variance.json"),
            "--output",
            str(again),
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    assert process.returncode == 0, process.stderr
    assert (again / "variance.md").read_text() == markdown
    assert (again / "variance.png").is_file()
    assert not (again / "variance.json").exists()


def check_level_summary(summary: dict, n_batches: int) -> None:
    """The level section of one batch size: the linearity held, the etas are in [0, 1], eta_emp is the minimum."""
    assert set(summary["rows"]) == set(variance.ETA_CHOICES)
    assert {"none", "standard", "eta_emp", "advantage, per fold", "gradient, per fold"} <= set(summary["rows"])
    # the script stops above 1e-4; float32 rounding is far below
    assert all(error < 1e-4 for error in summary["identity_max_error"].values()), summary["identity_max_error"]
    for level in ("advantage", "gradient"):
        per_batch = summary["eta"][level]["per_batch"]
        assert len(per_batch) == n_batches
        assert all(0.0 <= eta <= 1.0 for eta in per_batch), (level, per_batch)
        assert math.isfinite(summary["eta"][level]["fold_std_mean"])
    rows = summary["rows"]
    assert rows["none"]["ratio_to_none"] == 1.0
    for name, row in rows.items():
        assert math.isfinite(row["total_variance"]) and row["total_variance"] > 0, name
        assert all(math.isfinite(q) for q in row["ratio_ci95"]), name
    # tr Var(g_none + eta D) is a quadratic in a batch-wide eta, smallest at eta_emp
    assert rows["eta_emp"]["total_variance"] <= min(rows["none"]["total_variance"], rows["standard"]["total_variance"]) * (
        1 + 1e-9
    )
    assert math.isfinite(summary["eta_emp"]) and all(math.isfinite(q) for q in summary["eta_emp_ci95"])
    assert 0 < summary["score_ess_fraction"] <= 1
    assert summary["score_s_median"] > 0


def test_squared_score_norms() -> None:
    """torch.func's per-sample |grad log pi(a|s)|^2 equals one autograd call per sample."""
    from sb3_qprop import QProp

    model = QProp("MlpPolicy", "Pendulum-v1", n_steps=64, policy_kwargs=dict(net_arch=dict(pi=[8], vf=[8])), seed=0)
    with th.no_grad():
        model.policy.log_std.fill_(-0.5)
    observations, actions = th.randn(5, 3), th.randn(5, 1)
    norms = variance.squared_score_norms(model, observations, actions, chunk_size=2)
    params = [param for _, param in model.policy.actor_named_parameters()]
    for index in range(5):
        log_prob = model.policy.get_distribution(observations[index : index + 1]).log_prob(actions[index : index + 1])
        expected = sum(gradient.pow(2).sum() for gradient in th.autograd.grad(log_prob.sum(), params))
        assert math.isclose(norms[index].item(), expected.item(), rel_tol=1e-5)


def test_bootstrap_variance_ratios() -> None:
    """The Gram-matrix shortcut gives the total variance of the resampled batches computed directly."""
    rng = np.random.default_rng(0)
    estimates = {"none": rng.normal(size=(7, 5)), "standard": 0.5 * rng.normal(size=(7, 5)) + 3.0}
    ratios = variance.bootstrap_variance_ratios(estimates, 4, np.random.default_rng(1))
    counts = np.random.default_rng(1).multinomial(7, np.full(7, 1 / 7), size=4)
    for resample, count in enumerate(counts):
        index = np.repeat(np.arange(7), count)
        direct = [estimates[e][index].var(axis=0, ddof=1).sum() for e in ("standard", "none")]
        assert math.isclose(ratios["standard"][resample], direct[0] / direct[1], rel_tol=1e-9)
        assert ratios["none"][resample] == 1.0
    # and the trace of the cross-covariance
    covariances = variance.bootstrap_trace_covariances(estimates["none"], estimates["standard"], counts.astype(float))
    for resample, count in enumerate(counts):
        index = np.repeat(np.arange(7), count)
        x, y = estimates["none"][index], estimates["standard"][index]
        direct = ((x - x.mean(axis=0)) * (y - y.mean(axis=0))).sum() / (len(index) - 1)
        assert math.isclose(covariances[resample], direct, rel_tol=1e-9, abs_tol=1e-12)
