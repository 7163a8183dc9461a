"""Smoke test of benchmarks/variance.py: the gradient-variance benchmark end to end on a tiny Pendulum budget."""

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ESTIMATORS = ("none", "standard", "conservative", "aggressive")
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
        [sys.executable, str(ROOT / "benchmarks" / "variance.py"), *ARGS, "--output", str(tmp_path)],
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

    markdown = (tmp_path / "variance.md").read_text()
    assert "| B | estimator | total variance |" in markdown
    assert result["command"] in markdown
    assert result["machine"]["cpu"] in markdown

    # --from-json rewrites the report from the json alone, identically
    again = tmp_path / "again"
    process = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "variance.py"),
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


def test_bootstrap_variance_ratios() -> None:
    """The Gram-matrix shortcut gives the total variance of the resampled batches computed directly."""
    sys.path.insert(0, str(ROOT / "benchmarks"))  # the scripts import their sibling machine.py
    spec = importlib.util.spec_from_file_location("variance", ROOT / "benchmarks" / "variance.py")
    variance = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(variance)
    rng = np.random.default_rng(0)
    estimates = {"none": rng.normal(size=(7, 5)), "standard": 0.5 * rng.normal(size=(7, 5)) + 3.0}
    ratios = variance.bootstrap_variance_ratios(estimates, 4, np.random.default_rng(1))
    counts = np.random.default_rng(1).multinomial(7, np.full(7, 1 / 7), size=4)
    for resample, count in enumerate(counts):
        index = np.repeat(np.arange(7), count)
        direct = [estimates[e][index].var(axis=0, ddof=1).sum() for e in ("standard", "none")]
        assert math.isclose(ratios["standard"][resample], direct[0] / direct[1], rel_tol=1e-9)
        assert ratios["none"][resample] == 1.0
