"""
Unit tests of the mean of the evaluation curve (``benchmarks.common``) and of ``benchmarks.analyze``'s aggregate over
envs (the rliable statistics), on synthetic result.json files with known curves: fast, no training.
"""

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.stats

from benchmarks import analyze, common

BUDGET = 1000
EVAL_FREQ = 100
ENVS = ["Hopper-v5", "Pendulum-v1"]  # Hopper: D4RL's reference scores; Pendulum: min-max over the runs
#: Slope of each method's eval curve (return = OFFSET[env] + slope * step): qprop above the others on every env and
#: seed; qprop-same exactly as trpo and ppo.
SLOPES = {"qprop": 2.0, "qprop-same": 1.0, "trpo": 1.0, "ppo": 1.0}
OFFSET = {"Hopper-v5": 100.0, "Pendulum-v1": -1500.0}


def slope(method: str, seed: int) -> float:
    """:return: the slope of a run's eval curve: the method's, a little higher for each seed"""
    return SLOPES[method] + 0.1 * seed


def make_result(method: str, env: str, seed: int, last_eval: int = BUDGET) -> dict[str, Any]:
    """:return: a result.json of run.py's layout whose eval curve is ``OFFSET[env] + slope(method, seed) * step``,
    evaluated every EVAL_FREQ steps up to ``last_eval`` (and once past the budget, which must not count)"""
    algo, _, variant = method.partition("-")
    timesteps = [*range(EVAL_FREQ, last_eval + 1, EVAL_FREQ), BUDGET + EVAL_FREQ]
    mean_returns = [OFFSET.get(env, 0.0) + slope(method, seed) * step for step in timesteps]
    mean_returns[-1] = 1e9  # past the budget
    name = f"{method}_{env}_s{seed}"
    return {
        "name": name,
        "algo": algo,
        "variant": variant or None,
        "env": env,
        "seed": seed,
        "steps": BUDGET,
        "trained_timesteps": BUDGET + EVAL_FREQ,
        "n_envs": 1,
        "eval_freq": EVAL_FREQ,
        "eval_episodes": 2,
        "hyperparams_override": [],
        "eval": {
            "timesteps": timesteps,
            "mean_returns": mean_returns,
            "returns": [[value, value] for value in mean_returns],
        },
        "train_episodes": {"timesteps": [200, 400, 600, 800, 1000], "episodes": [1, 2, 3, 4, 5]},
        "wall_time_s": 60.0,
        "cpu_time_s": 600.0 + 60 * seed,
        "command": f"/venv/bin/python -m sb3_qprop.zoo train --algo {algo} --env {env} -f /repo/benchmarks/runs/{name}",
        "runner_command": "/venv/bin/python -m benchmarks.run --results /repo/benchmarks/results",
        "root": "/repo",
        "versions": {"python": "3.11"},
        "machine": {"cpu_model": "test", "cpu_count": 2, "platform": "test"},
    }


def expected_curve_mean(method: str, env: str, seed: int) -> float:
    """:return: the hand-computed mean of the evaluation curve of a complete run (see test_curve_mean_by_hand)"""
    return OFFSET[env] + 505 * slope(method, seed)


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A results folder: 4 methods x 2 envs x 3 seeds, and a 4th PPO seed on Hopper whose evals stop at 800 steps."""
    folder = tmp_path_factory.mktemp("analyze") / "results"
    runs = [make_result(method, env, seed) for method in SLOPES for env in ENVS for seed in range(3)]
    runs.append(make_result("ppo", "Hopper-v5", 3, last_eval=800))
    for run in runs:
        run_dir = folder / "runs" / run["name"]
        run_dir.mkdir(parents=True)
        (run_dir / "result.json").write_text(json.dumps(run))
    return folder


@pytest.fixture(scope="module")
def out(results: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The analysis of ``results`` (through the command line, with few bootstrap resamples)."""
    folder = tmp_path_factory.mktemp("analyze") / "docs"
    assert analyze.main(["--results", str(results), "--out", str(folder), "--bootstrap-reps", "300"]) == 0
    return folder


def test_curve_mean_by_hand() -> None:
    # Evals every 100 steps up to 1000 of r = a + c t; the first held back to step 0: the area is
    # 100 (a + 100 c) + [900 a + c (1000^2 - 100^2) / 2] = 1000 a + 505,000 c, over the budget 1000: a + 505 c.
    steps = np.arange(100, 1001, 100)
    assert common.curve_mean(steps, 3.0 + 2.0 * steps, 1000) == pytest.approx(3.0 + 505 * 2.0)
    returns = np.array([5.0, 1.0, 2.0, 7.0, 3.0, 3.0, 0.0, 4.0, 6.0, 8.0])  # equal spacing: (1.5 r_1 + ... + 0.5 r_K) / K
    expected = (1.5 * returns[0] + returns[1:-1].sum() + 0.5 * returns[-1]) / len(returns)
    assert common.curve_mean(steps, returns, 1000) == pytest.approx(expected)
    # Uneven evals, the last before the budget (held on to it): 200 * 1 + 300 * (1 + 3) / 2 + 500 * 3 = 2300.
    assert common.curve_mean(np.array([200, 500]), np.array([1.0, 3.0]), 1000) == pytest.approx(2.3)
    assert np.isnan(common.curve_mean(np.array([]), np.array([]), 1000))


def test_reaches_budget() -> None:
    steps = np.arange(100, 1001, 100)
    assert common.reaches_budget(steps, 1000, 100)
    assert not common.reaches_budget(steps[:-1], 1000, 100)  # the eval at 1000 is missing
    assert common.reaches_budget(np.arange(96, 1000, 96), 1000, 100)  # 4 envs: every 96 steps, the last at 960
    assert not common.reaches_budget(np.array([], dtype=int), 1000, 100)
    # Evals past the budget do not count: a run whose evals stopped early is not rescued by eval_curve's input.
    stats = analyze.seed_stats(make_result("ppo", "Hopper-v5", 0, last_eval=800), None)
    assert not stats["reaches_budget"] and np.isnan(stats["curve_mean"]) and stats["last_eval"] == 800


def test_iqm() -> None:
    scores = np.arange(12.0).reshape(4, 3)  # sorted 0..11: the middle half is 3..8
    assert analyze.iqm(scores) == pytest.approx(np.mean(np.arange(3, 9)))
    sample = np.random.default_rng(0).normal(size=(7, 3))  # 21 scores: 5 cut at each end
    assert analyze.iqm(sample) == pytest.approx(np.sort(sample.ravel())[5:16].mean())
    assert analyze.iqm(sample) == pytest.approx(scipy.stats.trim_mean(sample, 0.25, axis=None))


def test_probability_of_improvement() -> None:
    rng = np.random.default_rng(0)
    low = rng.uniform(0, 1, size=(3, 2))
    high = rng.uniform(2, 3, size=(4, 2))
    assert analyze.probability_of_improvement(high, low) == 1.0
    assert analyze.probability_of_improvement(low, high) == 0.0
    assert analyze.probability_of_improvement(low, low) == 0.5
    same = rng.normal(size=(200, 2)), rng.normal(size=(200, 2))  # the same distribution
    assert analyze.probability_of_improvement(*same) == pytest.approx(0.5, abs=0.08)
    # Ties count half: the Mann-Whitney U statistic over n_x n_y, per task, averaged over tasks.
    x, y = np.array([[1.0, 0.0], [1.0, 2.0], [3.0, 2.0]]), np.array([[1.0, 2.0], [0.0, 2.0]])
    per_task = [scipy.stats.mannwhitneyu(x[:, j], y[:, j], alternative="greater").statistic / 6 for j in range(2)]
    assert analyze.probability_of_improvement(x, y) == pytest.approx(np.mean(per_task))
    assert analyze.probability_of_improvement(x, y) == pytest.approx(np.mean([(1.5 + 1.5 + 2) / 6, (0 + 1 + 1) / 6]))


def test_bootstrap_interval() -> None:
    # Stratified: each task's runs are resampled within the task, so tasks whose runs agree give no spread at all
    # (resampling the pooled runs would).
    constant_per_task = np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
    assert analyze.bootstrap_interval(analyze.iqm, [constant_per_task], reps=200) == (0.5, 0.5)
    sample = np.random.default_rng(1).normal(size=(10, 3))
    low, high = analyze.bootstrap_interval(analyze.iqm, [sample], reps=500)
    assert low < analyze.iqm(sample) < high
    assert (low, high) == analyze.bootstrap_interval(analyze.iqm, [sample], reps=500)  # seeded
    assert (low, high) != analyze.bootstrap_interval(analyze.iqm, [sample], reps=500, seed=1)
    narrow = analyze.bootstrap_interval(analyze.iqm, [sample], reps=500, confidence=0.5)
    assert low < narrow[0] < narrow[1] < high
    dominated = sample - 10
    assert analyze.bootstrap_interval(analyze.probability_of_improvement, [sample, dominated], reps=200) == (1.0, 1.0)


def test_table_column(out: Path) -> None:
    table = (out / "table.md").read_text()
    assert table.startswith("# Benchmark: qprop vs trpo vs ppo\n")  # the algorithms that ran, in the report's order
    assert "| Max average return | Mean of eval curve (AUC / budget) | Final return (last 3 evals) |" in table
    assert "- Mean of eval curve (the sample-efficiency number): the area under each seed's eval-return curve" in table
    values = [expected_curve_mean("qprop", "Hopper-v5", seed) for seed in range(3)]
    # Max average return: the eval at the budget, 100 + (2.0, 2.1, 2.2) * 1000.
    assert f"| Hopper-v5 | 2000 | qprop | 3 | 2200.0 ± 100.0 | {np.mean(values):.1f} ± {np.std(values, ddof=1):.1f} |" in table
    # The PPO run whose evals stop at 800 steps is left out of the column, marked and named.
    assert "| Hopper-v5 | 2000 | ppo | 4 |" in table and "(3/4 runs)†" in table
    assert "ppo_Hopper-v5_s3 (last eval at 800 of 1,000 steps)" in table
    with (out / "summary.csv").open() as file:
        rows = {(row["env"], row["method"]): row for row in csv.DictReader(file)}
    for (env, method), row in rows.items():
        expected = [expected_curve_mean(method, env, seed) for seed in range(3)]
        assert float(row["curve_mean_mean"]) == pytest.approx(np.mean(expected)), (env, method)
        assert float(row["curve_mean_std"]) == pytest.approx(np.std(expected, ddof=1)), (env, method)
    assert rows[("Hopper-v5", "ppo")]["n_reached_budget"] == "3" and rows[("Hopper-v5", "ppo")]["n_seeds"] == "4"


def test_aggregate(out: Path) -> None:
    result = json.loads((out / "aggregate.json").read_text())
    assert result["envs"] == ENVS
    assert list(result["methods"]) == ["qprop", "qprop-same", "trpo", "ppo"]
    assert all(info["runs_per_env"] == 3 for info in result["methods"].values())
    assert any("ppo_Hopper-v5_s3" in note for note in result["left_out"])
    hopper, pendulum = result["normalisation"]["Hopper-v5"], result["normalisation"]["Pendulum-v1"]
    assert (hopper["low"], hopper["high"]) == analyze.REFERENCE_SCORES["Hopper"] and "D4RL" in hopper["source"]
    # Pendulum: the lowest and highest eval return (within the budget) of any run.
    assert (pendulum["low"], pendulum["high"]) == pytest.approx((-1500 + 1.0 * 100, -1500 + 2.2 * 1000))
    # IQM of qprop's normalised means of the evaluation curve, by hand: 6 scores, the middle 4 (trim 1 at each end).
    by_hand = [
        (expected_curve_mean("qprop", env, seed) - result["normalisation"][env]["low"])
        / (result["normalisation"][env]["high"] - result["normalisation"][env]["low"])
        for env in ENVS
        for seed in range(3)
    ]
    iqm = {(r["score"], r["method"]): r for r in result["iqm"]}
    assert iqm[("curve_mean", "qprop")]["estimate"] == pytest.approx(np.sort(by_hand)[1:5].mean())
    for record in result["iqm"]:
        assert record["ci_low"] <= record["estimate"] <= record["ci_high"]
    improvement = {(r["score"], r["method"], r["baseline"]): r for r in result["probability_of_improvement"]}
    assert set(improvement) == {
        (s, m, b) for s in ("curve_mean", "final_return") for m in ("qprop", "qprop-same") for b in ("trpo", "ppo")
    }
    for score in ("curve_mean", "final_return"):
        for baseline in ("trpo", "ppo"):
            dominant, same = improvement[(score, "qprop", baseline)], improvement[(score, "qprop-same", baseline)]
            assert (dominant["estimate"], dominant["ci_low"], dominant["ci_high"]) == (1.0, 1.0, 1.0)
            assert same["estimate"] == 0.5 and same["ci_low"] < 0.5 < same["ci_high"]  # each resampled on its own
    with (out / "aggregate.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == len(result["iqm"]) + len(result["probability_of_improvement"]) == 2 * 4 + 8
    row = next(r for r in rows if r["statistic"] == "probability_of_improvement" and r["method"] == "qprop")
    assert (row["baseline"], float(row["estimate"]), row["runs_per_env"], row["envs"]) == ("trpo", 1.0, "3", " ".join(ENVS))


def test_aggregate_markdown(out: Path) -> None:
    for name in ("table.md", "results.md"):
        text = (out / name).read_text()
        assert "## Aggregate over envs (rliable statistics)" in text, name
        assert "| Hopper-v5 | -20.3 | 3234.3 | D4RL random / expert policy |" in text
        assert "| Method | Runs per env | Mean of eval curve | Final return (last 3 evals) |" in text
        assert "| qprop | trpo | 1.000 [1.000, 1.000] | 1.000 [1.000, 1.000] |" in text
        assert "| qprop-same | ppo | 0.500 [" in text
        assert "- left out: ppo_Hopper-v5_s3: its evaluations stop early" in text
    assert "[aggregate.json](aggregate.json)" in (out / "results.md").read_text()


def test_aggregate_selection_and_references() -> None:
    runs = [make_result(m, env, s) for m in ("qprop", "trpo") for env in ENVS for s in range(2)]
    runs += [make_result("ppo", "Hopper-v5", s) for s in range(3)] + [make_result("qprop-same", "Hopper-v5", 0)]
    envs, selected, notes = analyze.aggregate_selection(runs)
    # Only Hopper has both baselines; every method ran there (one env: nothing to truncate).
    assert envs == ["Hopper-v5"] and list(selected) == ["qprop", "qprop-same", "trpo", "ppo"]
    assert [len(selected[m]) for m in selected] == [2, 1, 2, 3]
    assert notes == ["Pendulum-v1: not run by ppo"]
    assert analyze.parse_reference("Pendulum-v1=-1600:-100") == ("Pendulum-v1", (-1600.0, -100.0))
    result = analyze.aggregate(runs, dict([analyze.parse_reference("Hopper=0:1000")]), reps=50)
    assert result["normalisation"]["Hopper-v5"] == {"low": 0.0, "high": 1000.0, "source": "--reference"}
    # Nothing to aggregate: the baselines share no env.
    none = analyze.aggregate([make_result("trpo", "Hopper-v5", 0), make_result("ppo", "Pendulum-v1", 0)], reps=10)
    assert "skipped" in none
    assert "No aggregate:" in analyze.aggregate_markdown(none)


def test_aggregate_over_chosen_baselines() -> None:
    """
    ``baselines`` may name a QProp variant (e.g. its eta = 0 line): each QProp method's probability of improvement is
    then over it too, never over itself; qprop's curves are above qprop-same's on every seed, qprop-same's equal ppo's.
    """
    runs = [make_result(m, env, s) for m in ("qprop", "qprop-same", "ppo") for env in ENVS for s in range(2)]
    result = analyze.aggregate(runs, reps=50, baselines=["ppo", "qprop-same"])
    assert result["baselines"] == ["ppo", "qprop-same"] and result["envs"] == ENVS
    improvements = {
        (r["method"], r["baseline"]): r for r in result["probability_of_improvement"] if r["score"] == "curve_mean"
    }
    assert set(improvements) == {("qprop", "ppo"), ("qprop", "qprop-same"), ("qprop-same", "ppo")}
    assert improvements[("qprop", "qprop-same")]["estimate"] == 1.0
    # the same curves seed by seed: of the 4 pairs of runs, two are ties, one is above and one below
    assert improvements[("qprop-same", "ppo")]["estimate"] == pytest.approx(0.5)
    markdown = analyze.aggregate_markdown(result)
    assert "| qprop | ppo |" in markdown and "| qprop | qprop-same |" in markdown


def test_against_rliable() -> None:
    """The numbers of rliable itself, where it imports (rliable 1.2 needs arch<8, which fails under pandas 3)."""
    try:
        from rliable import library, metrics
    except Exception as error:  # arch raises a TypeError, not an ImportError, under pandas 3
        pytest.skip(f"rliable does not import: {error!r}")
    rng = np.random.default_rng(2)
    x, y = rng.normal(0.3, 1, size=(10, 3)), rng.normal(0, 1, size=(8, 3))
    assert analyze.iqm(x) == pytest.approx(metrics.aggregate_iqm(x))
    assert analyze.probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
    ties = np.round(x), np.round(y)
    assert analyze.probability_of_improvement(*ties) == pytest.approx(metrics.probability_of_improvement(*ties))
    np.random.seed(0)  # rliable draws from numpy's global generator
    _, intervals = library.get_interval_estimates({"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=5000)
    assert analyze.bootstrap_interval(analyze.iqm, [x], reps=5000) == pytest.approx(intervals["x"][:, 0], abs=0.05)
    _, intervals = library.get_interval_estimates({"x,y": (x, y)}, metrics.probability_of_improvement, reps=5000)
    ours = analyze.bootstrap_interval(analyze.probability_of_improvement, [x, y], reps=5000)
    assert ours == pytest.approx(intervals["x,y"][:, 0], abs=0.03)


def test_diagnostics_table() -> None:
    """The training diagnostics: per env and method, the mean over seeds of each run's mean over iterations."""
    runs = []
    for seed, corr in enumerate([[0.1, 0.3], [0.2, None, 0.4]]):  # run means 0.2 and 0.3
        run = make_result("qprop", "Hopper-v5", seed)
        run["train_log"] = {"train/corr_adv_taylor": corr, "train/clip_fraction": [None] * len(corr)}
        runs.append(run)
    runs.append(make_result("trpo", "Hopper-v5", 0))  # no train_log at all
    assert analyze.run_diagnostic(runs[1], "train/corr_adv_taylor") == pytest.approx(0.3)
    assert analyze.run_diagnostic(runs[2], "train/corr_adv_taylor") is None
    runs[0]["train_log"]["time/total_timesteps"] = [100, 200]
    assert analyze.run_diagnostic(runs[0], "train/corr_adv_taylor", (100, 200)) == pytest.approx(0.3)  # (low, high]
    assert analyze.run_diagnostic(runs[0], "train/corr_adv_taylor", (0, 150)) == pytest.approx(0.1)
    assert analyze.run_diagnostic(runs[0], "train/corr_adv_taylor", (200, 300)) is None
    assert analyze.run_diagnostic(runs[1], "train/corr_adv_taylor", (0, 150)) is None  # no timesteps: no window
    table = analyze.diagnostics_markdown(runs, ["train/corr_adv_taylor", "train/clip_fraction"])
    rows = {line.split("|")[2].strip(): line for line in table.splitlines() if line.startswith("| Hopper-v5")}
    assert rows.keys() == {"qprop", "trpo"}
    cells = [cell.strip() for cell in rows["qprop"].split("|")[3:5]]
    assert cells == [f"0.25 ± {np.std([0.2, 0.3], ddof=1):.2g} (2)", "-"]
    assert [cell.strip() for cell in rows["trpo"].split("|")[3:5]] == ["-", "-"]


def test_diagnostics_in_report(results: Path, out: Path, tmp_path: Path) -> None:
    """--diagnostics adds the table to table.md and results.md; without it the reports have none."""
    assert analyze.main(["--results", str(results), "--out", str(tmp_path), "--bootstrap-reps", "50",
                         "--diagnostics", "train/corr_adv_taylor"]) == 0  # fmt: skip
    for name in ("table.md", "results.md"):
        assert "## Training diagnostics" in (tmp_path / name).read_text()
        assert "## Training diagnostics" not in (out / name).read_text()


def test_envs_filter(results: Path, tmp_path: Path) -> None:
    """--envs analyses only the runs on those envs; an env without runs is refused, naming it."""
    assert analyze.main(["--results", str(results), "--out", str(tmp_path), "--bootstrap-reps", "50",
                         "--envs", "Pendulum-v1"]) == 0  # fmt: skip
    with open(tmp_path / "summary.csv") as file:
        assert {row["env"] for row in csv.DictReader(file)} == {"Pendulum-v1"}
    assert not (tmp_path / "curves_Hopper-v5.png").exists() and (tmp_path / "curves_Pendulum-v1.png").exists()
    with pytest.raises(SystemExit, match="on Ant-v5"):
        analyze.main(["--results", str(results), "--out", str(tmp_path / "none"), "--envs", "Ant-v5"])
    assert not (tmp_path / "none").exists()


PAGE = """# A page

Prose that stays.

<!-- analyze: curve_mean envs=Pendulum-v1,Hopper-v5,Ant-v5 ppo="SB3 PPO" qprop="QProp, the default" -->
| typed by hand, replaced |
<!-- /analyze -->

<!-- analyze: max_return envs=Hopper-v5 digits=1 trpo=TRPO -->
<!-- /analyze -->
Tail.

<!-- analyze: cpu_minutes envs=Hopper-v5 trpo=TRPO -->
<!-- /analyze -->
"""


def test_fill_page(results: Path, tmp_path: Path) -> None:
    """--page fills each marked table from the runs (mean ± std (n) per env and method) and leaves the rest."""
    page = tmp_path / "page.md"
    page.write_text(PAGE)
    assert analyze.main(["--results", str(results), "--out", str(tmp_path / "out"), "--bootstrap-reps", "50",
                         "--page", str(page)]) == 0  # fmt: skip
    text = page.read_text()
    assert "typed by hand" not in text and text.startswith("# A page\n\nProse that stays.\n\n")
    # CPU minutes: 10, 11, 12 for seeds 0, 1, 2
    assert text.endswith("<!-- analyze: cpu_minutes envs=Hopper-v5 trpo=TRPO -->\n| Env | TRPO |\n|---|---:|\n"
                         "| Hopper-v5 | 11 ± 1 (3) |\n<!-- /analyze -->\n")  # fmt: skip
    qprop = [expected_curve_mean("qprop", "Hopper-v5", seed) for seed in range(3)]
    ppo = [expected_curve_mean("ppo", "Hopper-v5", seed) for seed in range(3)]  # seed 3 stops early: left out
    pendulum = [expected_curve_mean("qprop", "Pendulum-v1", seed) for seed in range(3)]
    cell = lambda values: f"{np.mean(values):.0f} ± {np.std(values, ddof=1):.0f} (3)"  # noqa: E731
    assert "| Env | SB3 PPO | QProp, the default |\n|---|---:|---:|\n" in text
    lines = text.splitlines()
    assert lines.index("| Env | SB3 PPO | QProp, the default |") < lines.index(f"| Hopper-v5 | {cell(ppo)} | {cell(qprop)} |")
    assert lines[lines.index("| Env | SB3 PPO | QProp, the default |") + 2].startswith("| Pendulum-v1 | ")
    assert f"| {cell(pendulum)} |" in text
    assert "| Ant-v5 | - | - |" in text  # no runs on the env
    # Max return of TRPO on Hopper: the eval at the budget, 100 + (1.0, 1.1, 1.2) * 1000.
    table = "| Env | TRPO |\n|---|---:|\n| Hopper-v5 | 1200.0 ± 100.0 (3) |\n"
    assert f"<!-- analyze: max_return envs=Hopper-v5 digits=1 trpo=TRPO -->\n{table}<!-- /analyze -->\nTail." in text
    rows = analyze.summarize(common.load_results([results]))
    assert analyze.fill_page(text, rows) == text  # idempotent
    # A grid that fills in (table1.py's pages): a method without runs yet reads as ``missing``, not an error.
    growing = "<!-- analyze: max_return envs=Hopper-v5,Ant-v5 trpo=TRPO sac=SAC -->\n<!-- /analyze -->\n"
    assert analyze.fill_page(growing, rows, missing="pending").splitlines()[3:5] == [
        "| Hopper-v5 | 1200 ± 100 (3) | pending |",
        "| Ant-v5 | pending | pending |",
    ]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("mean envs=Hopper-v5 ppo=PPO", "unknown column 'mean'"),
        ("curve_mean envs=Hopper-v5 sac=SAC", "no runs of method 'sac'"),
        ("curve_mean ppo=PPO", "expected one envs="),
        ("curve_mean envs=Hopper-v5 ppo", "expected COLUMN"),
        ("curve_mean envs=Hopper-v5 digits=one ppo=PPO", "expected at most one digits=N"),
    ],
)
def test_fill_page_errors(results: Path, tmp_path: Path, spec: str, message: str) -> None:
    """A malformed page table stops the analysis before it writes anything, the page included."""
    page = tmp_path / "page.md"
    page.write_text(f"<!-- analyze: {spec} -->\n<!-- /analyze -->\n")
    with pytest.raises(SystemExit, match=message):
        analyze.main(["--results", str(results), "--out", str(tmp_path / "out"), "--page", str(page)])
    assert not (tmp_path / "out").exists() and page.read_text() == f"<!-- analyze: {spec} -->\n<!-- /analyze -->\n"
