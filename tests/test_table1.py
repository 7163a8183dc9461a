"""
Tests of ``benchmarks.table1``, the Table 1 report, on synthetic record files with known eval curves: summary.csv's
values, the merge of record folders (and the refusal of a run with different results in two of them), the report.
Fast: no training.
"""

import csv
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from benchmarks import table1
from benchmarks.common import load_results
from tests.test_analyze import make_result

EVAL_STEPS = list(range(100, 1001, 100))  # make_result's budget 1000, an evaluation every 100 steps
#: Known eval curves (one return per evaluation) of the synthetic runs, by (method, env, seed).
CURVES = {
    # Hopper (threshold 2000): crosses at the 5th evaluation, 500 steps; final = mean(2800, 2900, 2700).
    ("qprop", "Hopper-v5", 0): [0, 500, 1000, 1500, 2000, 2500, 3000, 2800, 2900, 2700],
    ("qprop", "Hopper-v5", 1): [0, 0, 2500, 2500, 2500, 2500, 2500, 2500, 2500, 2500],
    ("trpo", "Hopper-v5", 0): [1000] * 10,  # never crosses
    ("trpo", "Hopper-v5", 1): [1999] * 9 + [1998],  # just below the threshold
    ("ppo", "Hopper-v5", 0): [100 * i for i in range(10)],
    # Reacher (threshold -7): crosses at -7 exactly, at 300 steps.
    ("trpo", "Reacher-v5", 0): [-40, -20, -7, -6, -5, -5, -5, -5, -5, -4],
    ("ppo", "Reacher-v5", 0): [-40, -30, -20, -10, -8, -8, -8, -8, -8, -8],
}


def make_record(method: str, env: str, seed: int, curve: list[float] | None = None) -> dict[str, Any]:
    """:return: a record (run.py's result.json) of the run with eval curve ``curve`` (default: CURVES), one more
    evaluation past the budget that must not count, and the fields table1.py reads beyond analyze.py's"""
    result = make_result(method, env, seed)
    returns = list(CURVES[(method, env, seed)] if curve is None else curve)
    result["eval"] = {
        "timesteps": [*EVAL_STEPS, 1100],
        "mean_returns": [*returns, 1e9],
        "returns": [[value] for value in [*returns, 1e9]],
    }
    result["train_episodes"] = {"timesteps": list(range(50, 1101, 50)), "episodes": list(range(1, 23))}
    result.update(trained_timesteps=1100, wall_time_s=100.0 + seed, cpu_time_s=80.0 + seed)
    result["versions"] = {"python": "3.11.7", "mujoco": "4.1.0", "gymnasium": "1.4.0"}
    return result


def write_records(folder: Path, records: list[dict[str, Any]]) -> Path:
    """Write ``records`` as run.py's --record does: ``folder/<name>.json``, compact."""
    folder.mkdir(parents=True, exist_ok=True)
    for record in records:
        (folder / f"{record['name']}.json").write_text(json.dumps(record, separators=(",", ":")))
    return folder


#: A README with a marked table (the real one's form): filled from the grid's runs, pending where none has finished.
README = """# Results

<!-- analyze: max_return envs=Hopper-v5,Reacher-v5,Ant-v5 digits=1 qprop=QProp trpo=TRPO ppo=PPO -->
<!-- /analyze -->

<!-- table1: comparisons -->
an old table
<!-- /table1 -->

<!-- table1: verdict -->
an old verdict
<!-- /table1 -->

<!-- table1: brief -->
an old brief
<!-- /table1 -->
"""


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report of the synthetic runs, split over two record folders that share one run, through the command line."""
    base = tmp_path_factory.mktemp("table1")
    records = [make_record(*key) for key in CURVES]
    first = write_records(base / "runs", records[:4])
    second = write_records(base / "runs_2", records[3:])  # records[3] in both, the same
    out = base / "docs" / "table1"
    out.mkdir(parents=True)
    (out / "random_scores.json").write_text(
        json.dumps({"scores": {"Hopper-v5": {"mean": 0.0}, "Reacher-v5": {"mean": -40.0}}})
    )
    (base / "README.md").write_text(README)
    argv = ["--records", str(first), str(second), "--report", str(base / "docs" / "table1.md"), "--out", str(out)]
    with pytest.MonkeyPatch.context() as patch:
        patch_grid_settings(patch)
        argv += ["--results", str(base / "none"), "--bootstrap-reps", "200", "--page", str(base / "README.md")]
        assert table1.main(argv) == 0
    return base / "docs"


def patch_grid_settings(patch: pytest.MonkeyPatch) -> None:
    """The grid's budget and evaluations as the synthetic records have them (make_result's), not 1M steps."""
    patch.setattr(table1, "STEPS", 1000)
    patch.setattr(table1, "EVAL_FREQ", 100)
    patch.setattr(table1, "EVAL_EPISODES", 2)


def test_summary_csv(report: Path) -> None:
    with (report / "table1" / "summary.csv").open() as file:
        assert (
            file.readline().strip() == "env,algo,seed,timesteps,max_return,final_return,curve_mean,steps_to_threshold,wall_s"
        )
        file.seek(0)
        reader = csv.DictReader(file)
        rows = {(row["algo"], row["env"], int(row["seed"])): row for row in reader}
    assert set(rows) == set(CURVES)  # the run in both folders once
    for key, curve in CURVES.items():
        row, r = rows[key], np.asarray(curve, dtype=float)
        assert float(row["max_return"]) == pytest.approx(r.max()), key  # the evaluation past the budget left out
        assert float(row["final_return"]) == pytest.approx(r[-3:].mean()), key
        # Evaluations every 100 steps up to the budget: (1.5 r_1 + r_2 + ... + r_9 + 0.5 r_10) / 10.
        assert float(row["curve_mean"]) == pytest.approx((1.5 * r[0] + r[1:-1].sum() + 0.5 * r[-1]) / 10), key
        assert (row["timesteps"], row["wall_s"]) == ("1100", f"{100.0 + key[2]}")
    assert rows[("qprop", "Hopper-v5", 0)]["steps_to_threshold"] == "500"
    assert rows[("qprop", "Hopper-v5", 1)]["steps_to_threshold"] == "300"
    assert rows[("trpo", "Reacher-v5", 0)]["steps_to_threshold"] == "300"  # -7 reaches -7
    for key in [("trpo", "Hopper-v5", 0), ("trpo", "Hopper-v5", 1), ("ppo", "Hopper-v5", 0), ("ppo", "Reacher-v5", 0)]:
        assert rows[key]["steps_to_threshold"] == "", key  # not reached: empty
    assert [key[1] for key in rows] == sorted((key[1] for key in rows), key=table1.DOMAINS.index)  # the paper's order


def test_report(report: Path) -> None:
    text = (report / "table1.md").read_text()
    for heading in (
        "## Plan and progress",
        "## The exact environment",
        "## Table 1, per domain",
        "## Cost per run",
        "## What QProp's control variate did",
        "## Settings",
    ):
        assert heading in text
    assert "## Aggregate over the domains (rliable statistics)" in text and "## What users pick instead" in text
    # Table 1's layout: ours (mean ± std over seeds; the threshold with steps and episodes) beside the paper's.
    assert "| Hopper-v5 | 2000 | ours: qprop | 2 (0, 1) | 2750.0 ± 353.6 | 400 ± 141 steps (8 ± 3 episodes), 2/2 |" in text
    assert "| Hopper-v5 | 2000 | ours: trpo | 2 (0, 1) | 1499.5 ± 706.4 | not reached (0/2) |" in text
    assert "| Hopper-v5 | 2000 | paper: TR-c-Q-Prop (Hopper-v1, the paper's budget) | - | 2957 | 5945 episodes |" in text
    assert "| Humanoid-v5 | 2500 | paper: TRPO (Humanoid-v1, the paper's budget) | - | 918 | >30000 episodes |" in text
    assert "| Ant-v5 | 3500 | ours: qprop | 0 | pending | pending |" in text
    assert "mujoco 4.1.0" in text and "Source commits of the runs: " in text
    # Progress: 7 of the 69 runs are in the grid (the synthetic seeds 0 and 1), none running (no results folder).
    assert "**7 of 69 done**, 0 running, 62 pending." in text
    assert "| 1 | qprop_Reacher-v5_s0 | pending |  |  |" in text and "| 2 | trpo_Reacher-v5_s0 | done | 100 | 80 |" in text
    assert "CPU s per 1M steps" in text and "core-hours" in text
    # The README's marked table: each cell the mean ± std (seeds) of the finished runs, pending where none has finished.
    readme = (report.parent / "README.md").read_text()
    assert "| Hopper-v5 | 2750.0 ± 353.6 (2) | 1499.5 ± 706.4 (2) | 900.0 (1) |" in readme
    assert "| Reacher-v5 | pending | -4.0 (1) | -8.0 (1) |" in readme and "| Ant-v5 | pending | pending | pending |" in readme
    # Its comparisons: the shares of seed pairs won (curve mean / final return), as the report's table has them;
    # pending where a side has no run, "-" for the paper's code off its two domains.
    assert "| Domain | QProp > TRPO | QProp > PPO | QProp, paper's code > QProp |" in readme and "an old" not in readme
    assert "| Hopper-v5 | 0.50 / 1.00 (2 x 2) | 1.00 / 1.00 (2 x 1) | - | - |" in readme
    assert "| Reacher-v5 | pending | pending | - | - |" in readme
    # The verdict, in the report and in the README: on the curve mean (QProp 1755, 1875; TRPO 1000, 1999; PPO 450)
    # QProp is in no clear order with TRPO (0.50) and ahead of PPO on Hopper, the one domain with runs of both; with
    # 2 seeds against 1 chance alone makes that clear with probability 2 / C(3, 2) = 0.67, so it is not beyond chance.
    assert "an old verdict" not in readme and "an old brief" not in readme and "## Where QProp wins and where" in text
    verdict = text.split("## Where QProp wins and where it loses")[1].split("## Plan and progress")[0].strip()
    assert f"<!-- table1: verdict -->\n{verdict}\n<!-- /table1 -->" in readme
    brief = verdict.split("\n\n- **")[0]  # the brief block: the verdict's lead and In short, none of its details
    assert f"<!-- table1: brief -->\n{brief}\n<!-- /table1 -->" in readme and brief.endswith(".") and "**" not in brief
    assert verdict.startswith("From 7 of the grid's 69 runs (62 pending")
    assert "nobody tuned (their YAML comments): TRPO on Reacher, Humanoid; PPO on Ant" in verdict  # the real YAMLs
    assert (
        "In short:\n\n- QProp and TRPO are not told apart beyond chance: 0 of 1 domain clear; chance alone, were the "
        "two alike, makes it clear with probability 0.33.\n- QProp and PPO are not told apart beyond chance: QProp "
        "ahead on Hopper (2 x 1 seeds); 1 of 1 domain clear;" in verdict
    )
    assert "- **QProp against TRPO**: ahead on none; behind on none; no clear order on Hopper (0.50); pending on " in verdict
    assert "- **QProp against PPO**: ahead on Hopper (2 x 1 seeds); behind on none; pending on Reacher," in verdict
    assert "makes it clear with probability 0.67. Pooled over the 1 domain (2 runs of QProp and 1 of PPO per domain" in verdict
    assert "coarse with 1 run per domain): P(QProp > PPO) 1.000 [1.000, 1.000] on the curve mean (the interval" in verdict
    # The paper's-code line has no run: its comparisons are pending on its two domains, and nothing else is said of it.
    assert (
        "behaviour (biased: the original code's scaling and critic order, conservative eta) against TRPO**: pending on "
        "HalfCheetah, Humanoid." in verdict
    )
    assert "holds for QProp on 1 of 1 domain with runs of both (Hopper)." in verdict
    assert "at 1,000 steps QProp: pending; QProp with the paper's code behaviour: pending." in verdict
    assert "control variate" not in verdict  # the synthetic runs log no diagnostics
    # Per domain, the share of seed pairs won: QProp's two Hopper seeds above TRPO's and PPO's on the final and the max
    # return; on the curve mean (QProp 1755, 1875; TRPO 1000, 1999) both above TRPO's seed 0 only. No comparison on
    # Reacher, where QProp has no run.
    # The last column: the chance of 1.00 by chance alone with these seed counts, 1 / C(n + m, n).
    assert "| Hopper-v5 | qprop | trpo | 2 x 2 | 0.50 | 1.00 | 1.00 | 1/6 |" in text
    assert "| Hopper-v5 | qprop | ppo | 2 x 1 | 1.00 | 1.00 | 1.00 | 1/3 |" in text and "| Reacher-v5 | qprop |" not in text
    # Does the paper's Table 1 hold: its order (TR-c-Q-Prop above TRPO on Hopper's max return, TRPO sooner to the
    # threshold) beside ours (means 2750 and 1499.5, both QProp seeds above both TRPO seeds); pending without QProp.
    assert (
        "| Hopper-v5 | 2957 / 2486 | TR-c-Q-Prop | QProp | 2750.0 / 1499.5 (2 x 2) | QProp | yes | 1.00 | 5945 / 5715 "
        "| TRPO | QProp 2/2, TRPO 0/2 |" in text
    )
    assert "| Reacher-v5 | -6.0 / -6.7 | TR-c-Q-Prop | QProp | pending | pending | pending | pending |" in text
    assert "above TRPO's on 5 of 7 domains (Reacher, Hopper, HalfCheetah, Walker2d, Humanoid)" in text
    assert "the paper's order on 1 of 1 domain with runs of both (Hopper). The paper's figures" in text
    assert "Ours at 1,000 steps, max average return (mean ± std): QProp pending, TRPO pending, PPO pending" in text
    # The cost's machine line names each machine once, with its count of runs (the 7 runs share one machine).
    assert "; machine: test, 2 cores, test (7 runs). Each run" in text
    # The aggregate covers Hopper, where QProp, TRPO and PPO all ran; Reacher waits for QProp.
    aggregate = json.loads((report / "table1" / "aggregate.json").read_text())
    assert aggregate["envs"] == ["Hopper-v5"] and set(aggregate["methods"]) == {"qprop", "trpo", "ppo"}
    assert aggregate["normalisation"]["Hopper-v5"]["low"] == 0.0 and aggregate["normalisation"]["Hopper-v5"]["high"] == 2000
    assert {(r["method"], r["baseline"]) for r in aggregate["probability_of_improvement"]} == {
        ("qprop", "trpo"),
        ("qprop", "ppo"),
    }
    assert "finished runs (mujoco 4.1.0): Hopper-v5 (1 of 7; waiting: Ant-v5 for qprop, trpo, ppo;" in text
    assert "Reacher-v5 for qprop;" in text and "qprop-paper-code, run on HalfCheetah-v5 and Humanoid-v5 only" in text
    for name in ("curves.png", "performance_profiles.png"):
        assert (report / "table1" / name).stat().st_size > 10_000, name
        assert f"](table1/{name})" in text
    assert (
        "td3_reference/summary.csv)" in text and "| 3606.4 ± 4.0 (Hopper-v3, 1M) | 2325.5 ± 1129.7 (Hopper-v3, 1M) |" in text
    )


def test_committed_pages_are_generated() -> None:
    """
    The README's Table 1 blocks and summary.csv are what the committed records give (none typed by hand, none stale):
    refilled from docs/benchmarks/table1/runs, with the committed aggregate.json for the verdict's pooled figures
    (its bootstrap is the report's), they come out unchanged; the README's brief verdict begins the report's.
    """
    out = table1.DOCS / "table1"
    results, _, table_rows, rows = table1.load_grid([out / "runs"])
    summary = json.loads((out / "aggregate.json").read_text())
    verdict = table1.verdict_markdown(rows, results, summary)
    brief = table1.verdict_markdown(rows, results, summary, brief=True)
    readme = (table1.ROOT / "README.md").read_text()
    stale = "the README's Table 1 blocks are not the records': regenerate them with `python -m benchmarks.table1`"
    assert table1.fill_page(readme, table_rows, rows, verdict, brief) == readme, stale
    assert f"<!-- table1: brief -->\n{brief}\n<!-- /table1 -->" in readme and verdict.startswith(brief + "\n\n- **")
    assert f"## Where QProp wins and where it loses\n\n{verdict}\n\n" in (table1.DOCS / "table1.md").read_text()
    with (out / "summary.csv").open() as file:
        committed = list(csv.DictReader(file))
    assert committed == [{key: "" if row[key] is None else str(row[key]) for key in table1.SUMMARY_FIELDS} for row in rows]


def test_merge_refuses_conflicting_duplicates(tmp_path: Path) -> None:
    record = make_record("trpo", "Hopper-v5", 0)
    changed = {**record, "wall_time_s": 999.0}
    first = write_records(tmp_path / "a", [record, make_record("ppo", "Hopper-v5", 0)])
    second = write_records(tmp_path / "b", [record])
    merged = load_results([first, second])
    assert [r["name"] for r in merged] == ["ppo_Hopper-v5_s0", "trpo_Hopper-v5_s0"]
    # A results folder of run.py (runs/<name>/result.json, indented) holds the same run as its compact record.
    (tmp_path / "results" / "runs" / record["name"]).mkdir(parents=True)
    (tmp_path / "results" / "runs" / record["name"] / "result.json").write_text(json.dumps(record, indent=1))
    assert len(load_results([first, tmp_path / "results"])) == 2
    write_records(tmp_path / "c", [changed])
    with pytest.raises(ValueError, match="trpo_Hopper-v5_s0 has different results in"):
        load_results([first, tmp_path / "c"])
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "aggregate.json").write_text('{"envs": []}')  # e.g. the report's folder given by mistake
    with pytest.raises(ValueError, match=r"aggregate\.json is not a result\.json of run\.py"):
        load_results([tmp_path / "d"])
    with pytest.raises(SystemExit, match="different results"):
        table1.main(["--records", str(first), str(tmp_path / "c"), "--report", str(tmp_path / "r.md"), "--out", str(tmp_path),
                     "--page"])  # fmt: skip


def test_paper_figures_and_order() -> None:
    """The paper's figures as numbers (a bound's number, N/A never), and which of two is higher."""
    assert table1.paper_figure("-6.7") == -6.7 and table1.paper_figure(">3492") == 3492.0
    assert table1.paper_figure("N/A") == float("inf") > table1.paper_figure(">30000")
    assert table1.order_cell(2.0, 1.0, ("a", "b")) == "a" and table1.order_cell(-7.0, -6.0, ("a", "b")) == "b"
    assert table1.order_cell(1.0, 1.0, ("a", "b")) == "tie"


def test_clear_order() -> None:
    """Per comparison the domains ahead, behind, unclear and pending, and how likely chance alone makes as many clear."""
    shares = {"curve_mean": 1.0}
    comparisons = {
        ("Hopper-v5", "qprop", "trpo"): table1.Comparison(3, 3, shares, {"curve_mean": (3, 3)}),
        # 3 runs, one stopped early: the chance counts the 2 values the share compares, 2 / C(4, 2)
        ("Ant-v5", "qprop", "trpo"): table1.Comparison(3, 2, {"curve_mean": 0.0}, {"curve_mean": (2, 2)}),
        ("Swimmer-v5", "qprop", "trpo"): table1.Comparison(1, 1, {"curve_mean": 0.5}, {"curve_mean": (1, 1)}),
        # no value of one side: pending, as a domain without runs
        ("Reacher-v5", "qprop", "trpo"): table1.Comparison(1, 1, {"curve_mean": None}, {"curve_mean": (0, 1)}),
        ("Hopper-v5", "qprop", "ppo"): table1.Comparison(3, 3, {"curve_mean": 0.0}, {"curve_mean": (3, 3)}),  # not it
    }
    order = table1.clear_order(comparisons, "qprop", "trpo")
    assert (order.ahead, order.behind, order.unclear) == ([("Hopper-v5", 3, 3)], [("Ant-v5", 2, 2)], [("Swimmer-v5", 0.5)])
    assert order.pending == ["Reacher-v5", "HalfCheetah-v5", "Walker2d-v5", "Humanoid-v5"]
    assert order.chances == pytest.approx([1.0, 2 / 20, 2 / 6])  # Swimmer 1 x 1: one pair is always clear
    assert (order.compared, order.clear, order.expected) == (3, 2, pytest.approx(0.1 + 1 + 1 / 3))
    # at least 2 of 3 clear: Swimmer always is, so one of Hopper (0.1) and Ant (1/3) or both: 1 - 0.9 * (2/3) = 0.4
    assert order.chance == pytest.approx(0.4) and not order.apart
    # The paper-code line runs on two domains only: its comparison with TRPO covers them alone.
    assert table1.clear_order({}, "qprop-paper-code", "trpo").pending == ["HalfCheetah-v5", "Humanoid-v5"]


def test_at_least_tail() -> None:
    """The Poisson binomial tail against the binomial and against enumeration."""
    assert table1.at_least_tail([0.1] * 7, 0) == pytest.approx(1.0)
    assert table1.at_least_tail([0.1] * 7, 1) == pytest.approx(1 - 0.9**7)
    assert table1.at_least_tail([0.1] * 7, 7) == pytest.approx(0.1**7)
    probabilities = [0.1, 0.2, 1 / 3, 0.5]
    outcomes = np.array(np.meshgrid(*[[0, 1]] * 4)).reshape(4, -1).T
    weights = np.prod(np.where(outcomes == 1, probabilities, 1 - np.array(probabilities)), axis=1)
    for k in range(5):
        assert table1.at_least_tail(probabilities, k) == pytest.approx(weights[outcomes.sum(axis=1) >= k].sum()), k
    assert table1.probability_text(0.6912) == "0.69" and table1.probability_text(0.0041) == "0.004"


def test_pooled_text() -> None:
    """The aggregate's probability of improvement, each interval against 0.5, and the runs it pools."""
    record = {"estimate": 0.6, "ci_low": 0.51, "ci_high": 0.7}
    summary = {
        "envs": ["Hopper-v5", "Ant-v5"],
        "methods": {
            "qprop": {"runs_per_env": 3, "seeds": {"Hopper-v5": [0, 1, 2], "Ant-v5": [0, 1, 2]}},
            "trpo": {"runs_per_env": 2, "seeds": {"Hopper-v5": [0, 1], "Ant-v5": [0, 2]}},
        },
        "bootstrap": {"confidence": 0.95},
        "probability_of_improvement": [
            {"score": "curve_mean", "method": "qprop", "baseline": "trpo", **record},
            {"score": "final_return", "method": "qprop", "baseline": "trpo", **record, "ci_low": 0.4, "ci_high": 0.45},
        ],
    }
    assert table1.pooled_text(summary, "qprop", "trpo") == (
        "Pooled over the 2 domains (3 runs of QProp and 2 of TRPO per domain, as many as each has on every domain; 95% "
        "stratified bootstrap intervals, coarse with 2 runs per domain): P(QProp > TRPO) 0.600 [0.510, 0.700] on the "
        "curve mean (the interval above 0.5), 0.600 [0.400, 0.450] on the final return (the interval below 0.5)."
    )
    assert table1.pooled_text(summary, "qprop", "ppo") is None


def test_control_variate_summary() -> None:
    """What the control variate did: the range over the domains, inert only within 1% of 1 on every domain."""
    runs = []
    cells = [
        ("Hopper-v5", [1.0, 0.998], [0.01, 0.03]),
        ("Ant-v5", [1.002, 1.004], [0.05, 0.05]),
        ("Swimmer-v5", [float("nan"), 1.0], [float("nan"), 0.9]),  # a NaN in a run's log: the run has no value
    ]
    for env, ratio, corr in cells:
        run = make_record("qprop", "Hopper-v5", 0)
        run.update(env=env, train_log={"train/cv_variance_ratio": ratio, "train/corr_adv_taylor": corr})
        runs.append(run)
    cv = table1.control_variate_of([*runs, make_record("trpo", "Hopper-v5", 0)])
    assert cv is not None and cv.inert and cv.eta == {}
    assert cv.ratio == pytest.approx({"Hopper-v5": 0.999, "Ant-v5": 1.003})
    text = table1.control_variate_summary(cv)
    assert "left 0.999 to 1.003 of the advantage's variance" in text and "corr(A_hat, A_bar) 0.020 to 0.050:" in text
    assert "within 1% of 1 on every domain with runs (2 of 7)" in text and "did not happen at this budget" in text
    runs[1]["train_log"]["train/cv_variance_ratio"] = [1.02, 1.04]  # adds 3%: not inert
    added = table1.control_variate_summary(table1.control_variate_of(runs))
    assert added.endswith("; it removed the most on Hopper (0.1% of it) and added the most on Ant (3.0%).")
    runs[1]["train_log"]["train/cv_variance_ratio"] = [0.5, 0.7]
    removed = table1.control_variate_of(runs)
    assert removed is not None and not removed.inert
    assert table1.control_variate_summary(removed).endswith("; it removed the most on Ant (40.0% of it).")
    assert table1.control_variate_of([make_record("trpo", "Hopper-v5", 0)]) is None


def test_in_short() -> None:
    """The verdict's first lines: each comparison names whose side is whose, a line's note at its first mention, the
    seed counts only where a cell lacks seeds; the control variate's range; the headline with both budgets."""
    full, chance = table1.SEEDS, [2 / 20] * 2  # 3 x 3 seeds: clear by chance with probability 2 / C(6, 3)
    behind = table1.ClearOrder([], [("HalfCheetah-v5", 3, 3), ("Humanoid-v5", 3, 3)], [], [], [0.1, 0.1])
    mixed = table1.ClearOrder([("Ant-v5", 3, 3)], [("Humanoid-v5", 1, 2)], [("Hopper-v5", 0.5)], [], [*chance, 2 / 3])
    none = table1.ClearOrder([], [], [], ["Ant-v5"], [])  # nothing compared yet: not named
    orders = {("qprop-paper-code", "trpo"): behind, ("qprop-paper-code", "qprop"): mixed, ("qprop", "ppo"): none}
    cv = table1.ControlVariate({"Hopper-v5": 0.999, "Swimmer-v5": 1.006}, {"Hopper-v5": 0.01}, {})
    headline = table1.LineOrder(1020.0, 1000.0, "QProp", True, 3, 2)
    text = table1.in_short(orders, cv, headline)
    assert len(full) == 3 and behind.apart and not mixed.apart
    assert text == (
        "In short:\n\n"
        "- QProp with the paper's code behaviour (biased: the original code's scaling and critic order, conservative "
        "eta) is behind TRPO on HalfCheetah, Humanoid: 2 of 2 domains clear; chance alone, were the two alike, makes at "
        "least as many clear with probability 0.01.\n"
        "- QProp with the paper's code behaviour and QProp are not told apart beyond chance: QProp with the paper's code "
        "behaviour ahead on Ant; behind on Humanoid (1 x 2 seeds); 2 of 3 domains clear; chance alone, were the two "
        "alike, makes at least as many clear with probability 0.13.\n"  # 0.1 * 0.1 + 2 * 0.1 * 0.9 * 2 / 3 (0.133)
        "- QProp's control variate changed the advantage's variance by under 1% on every domain (0.999 to 1.006 of it).\n"
        "- On Humanoid, the paper's headline, QProp's max return at 1,000,000 steps is 1.02 times TRPO's (3 x 2 seeds), "
        "where the paper's, at of order 1e7 steps, was 3.8 times or more."
    )
    assert table1.in_short({("qprop", "ppo"): none}, None, None) == ""


def test_verdict_of_a_complete_grid() -> None:
    """With every run of the grid finished, the verdict says so; two lines apart beyond chance are named so."""
    rows = []
    for name in table1.grid_names():
        method, env, seed = name.split("_")
        value = {"qprop": 3.0, "trpo": 1.0, "ppo": 2.0}.get(method, 0.0) + int(seed[1:]) / 10  # QProp above all
        rows.append({"env": env, "algo": method, "seed": int(seed[1:]), "curve_mean": value, "final_return": value,
                     "max_return": value})  # fmt: skip
    verdict = table1.verdict_markdown(rows, [], {})
    assert verdict.startswith("From all 69 runs of the grid (3 seeds per cell, 1,000,000 steps each).")
    assert (
        "In short:\n\n- QProp is ahead of TRPO on Reacher, Swimmer, Hopper, HalfCheetah, Walker2d, Ant, Humanoid: 7 of "
        "7 domains clear; chance alone, were the two alike, makes at least as many clear with probability 1e-07.\n" in verdict
    )
    assert "- **QProp against PPO**: ahead on Reacher (3 x 3 seeds)," in verdict and "Pooled" not in verdict


def test_fill_blocks() -> None:
    """Each marked block gets its text; a block of an unknown name stops the fill."""
    page = "a\n<!-- table1: verdict -->\nold\n<!-- /table1 -->\nb\n<!-- table1: comparisons -->\n<!-- /table1 -->\n"
    filled = table1.fill_blocks(page, {"verdict": "V", "comparisons": "C"})
    assert filled == "a\n<!-- table1: verdict -->\nV\n<!-- /table1 -->\nb\n<!-- table1: comparisons -->\nC\n<!-- /table1 -->\n"
    with pytest.raises(ValueError, match=r"unknown <!-- table1: NAME --> block\(s\) verdict; known: comparisons"):
        table1.fill_blocks(page, {"comparisons": "C"})


def test_pairs_won() -> None:
    """The share of (method, baseline) seed pairs in which the method is higher, ties half."""
    assert table1.pairs_won([1.0, 3.0], [2.0, 2.0]) == 0.5
    assert table1.pairs_won([2.0], [2.0]) == 0.5
    assert table1.pairs_won([4.0, 5.0, 6.0], [1.0, 2.0, 5.0]) == pytest.approx(7.5 / 9)  # 5 ties 5: 3 + 2.5 + 3


def test_control_variate_table(monkeypatch: pytest.MonkeyPatch) -> None:
    """QProp's control-variate diagnostics per domain and line: each run's mean in its window, then over the seeds."""
    monkeypatch.setattr(table1, "STEPS", 1000)
    monkeypatch.setattr(table1, "EARLY_LATE", 200)
    runs = []
    for seed, corr in enumerate([[0.4, 0.2, 0.0, 0.1, 0.1], [0.6, 0.4, 0.0, 0.3, None]]):
        run = make_record("qprop", "Hopper-v5", seed)
        run["train_log"] = {
            "time/total_timesteps": [100, 200, 500, 900, 1000],
            "train/corr_adv_taylor": corr,
            "train/cv_variance_ratio": [1.0, 0.9, 1.0, 1.0, 0.8],
        }
        runs.append(run)
    runs.append(make_record("trpo", "Hopper-v5", 0))  # not a QProp line: no row
    table = table1.control_variate_markdown(runs)
    rows = [line for line in table.splitlines() if line.startswith("| Hopper-v5")]
    assert len(rows) == 1 and rows[0].startswith("| Hopper-v5 | qprop | 2 |")
    cells = [cell.strip() for cell in rows[0].split("|")[4:-1]]
    # corr over the run: 0.16 and 0.325; first 200 steps: 0.3, 0.5; last 200 (after step 800): 0.1, 0.3 (None skipped)
    assert cells[:3] == [
        f"{np.mean([0.16, 0.325]):.3f} ± {np.std([0.16, 0.325], ddof=1):.3f}",
        "0.400 ± 0.141",
        "0.200 ± 0.141",
    ]
    assert cells[3:5] == ["0.940 ± 0.000", "0.900 ± 0.000"]  # the variance ratio over the run and at its end
    assert cells[5:] == ["-", "-"]  # eta not logged
    assert table1.control_variate_markdown(runs[2:]) == "No QProp run has finished yet."


def test_settings_provenance(tmp_path: Path) -> None:
    """Each baseline entry's provenance is the comment block directly above its key, not a section header before it."""
    text = "# header\n\n# === MuJoCo ===\n\n# Copied from Ant-v4\n# (tuned)\nAnt-v5: &d\n  a: 1\nHopper-v5:\n  <<: *d\n"
    assert table1.entry_comment(text, "Ant-v5") == "Copied from Ant-v4 (tuned)"
    assert table1.entry_comment(text, "Hopper-v5") == ""
    assert table1.entry_comment(text, "Swimmer-v5") is None
    (tmp_path / "ppo.yml").write_text(text)
    table = table1.settings_markdown({"ppo": tmp_path / "ppo.yml"})
    assert "| Ant-v5 | Copied from Ant-v4 (tuned) |" in table and "| Hopper-v5 | (no comment) |" in table
    assert "| Swimmer-v5 | no entry: rl-zoo3's own |" in table
    # The shipped YAMLs: every domain has an entry with its provenance; PPO's Ant entry is rl-zoo3's untuned defaults.
    shipped = table1.settings_markdown()
    assert "(no comment)" not in shipped and "no entry" not in shipped
    assert "| Ant-v5 | Copied from Ant-v4 (tuned)" in shipped and "rl-zoo3's MuJoCo defaults; its tuned Ant-v4" in shipped


def test_zoo_baselines_table() -> None:
    """Our TRPO and PPO beside rl-zoo3's published agents: seed means against the row of benchmark.md, marks where differ."""
    rows = [
        {"env": "Hopper-v5", "algo": "ppo", "seed": seed, "final_return": final, "max_return": best}
        for seed, (final, best) in enumerate([(600.0, 1000.0), (700.0, 1100.0)])
    ]
    rows.append({"env": "Swimmer-v5", "algo": "ppo", "seed": 0, "final_return": 300.0, "max_return": 320.0})
    # the training episodes of one Hopper run: mean length 10 in its first 100k steps, 1000 in its second, and one
    # episode that ends past its budget (left out)
    run = make_record("ppo", "Hopper-v5", 0, curve=[])
    run["steps"] = 200_000
    run["train_episodes"] = {"timesteps": [5_000, 6_000, 150_000, 200_004], "lengths": [5, 15, 1000, 2000]}
    swimmer = make_record("ppo", "Swimmer-v5", 0, curve=[])  # episodes of one length: nothing to say
    swimmer["steps"] = 200_000
    swimmer["train_episodes"] = {"timesteps": [1000, 150_000], "lengths": [1000, 1000]}
    assert table1.episode_length_range(run) == (10.0, 1000.0) and table1.episode_length_range({}) is None
    table = table1.zoo_baselines_markdown(rows, [run, swimmer])
    lines = {line.split(" | ")[0]: [cell.strip() for cell in line.split("|")[2:-1]] for line in table.splitlines()}
    assert lines["| Hopper-v5"] == ["pending", "3618.4 ± 356.8", "650.0 ± 70.7 (1050.0 ± 70.7)", "2410.4 ± 10.0 [2]"]
    assert lines["| Swimmer-v5"] == ["pending", "365.7 ± 2.1", "300.0 (320.0)", "281.6 ± 9.7 [3]"]
    # the note on the task (Ant-v5 against their Ant-v3) marks both baselines' rows and is printed once
    assert lines["| Ant-v5"] == ["pending", "4982.3 ± 663.8 [1]", "pending", "1327.2 ± 451.6 [1]"]
    assert "[1] Ant: Ant-v5 is not the Ant-v3 of their agents." in table and table.count("not the Ant-v3") == 1
    assert lines["| Reacher-v5"] == ["pending", "-", "pending", "-"]  # benchmark.md has no MuJoCo Reacher row
    assert "[2] PPO on Hopper: the row is one seed" in table  # the notes in the order of the table
    assert "100k steps ranged, seed 0 from 10 to 1000)." in table and table.count("ranged") == 1
    assert "[3] PPO on Swimmer: its agent ran PPO's MuJoCo defaults" in table
    # every row the table cites is one of benchmark.md's, on a domain of the grid
    for algo, env in table1.ZOO_BENCHMARK:
        assert env.replace("-v3", "-v5") in table1.DOMAINS and algo in ("td3", "sac", *table1.ZOO_BASELINE_COMMITS)


def test_grid_and_profile() -> None:
    names = table1.grid_names()
    assert len(names) == len(set(names)) == 69
    assert names[:4] == ["qprop_Reacher-v5_s0", "trpo_Reacher-v5_s0", "ppo_Reacher-v5_s0", "qprop_Swimmer-v5_s0"]
    assert names[63] == "qprop-paper-code_HalfCheetah-v5_s0" and names[-1] == "qprop-paper-code_Humanoid-v5_s2"
    paper_code = {spec.name: spec.hyperparams for spec in table1.grid_specs()}["qprop-paper-code_Humanoid-v5_s2"]
    assert paper_code == ["analytic_scaling:'original'", "critic_order:'original'", "eta_mode:'conservative'"]
    scores = np.array([[0.0, 1.0], [2.0, 3.0]])  # 2 runs x 2 tasks
    assert table1.performance_profile(scores, np.array([-1.0, 0.5, 2.5, 3.0])).tolist() == [1.0, 0.75, 0.25, 0.0]


def test_paper_table_as_printed() -> None:
    """PAPER_TABLE1 against the paper's text, where it is at hand."""
    paper = Path("/work/shared/qprop-paper.txt")
    if not paper.is_file():
        pytest.skip("the paper's text is not here")
    rows = {}
    for line in paper.read_text().splitlines():
        cells = [cell.strip().strip("*") for cell in line.strip().strip("|").split("|")]
        if len(cells) == 8 and re.fullmatch(r"-?\d+", cells[1]):
            rows["Walker2d" if cells[0] == "Walker" else cells[0]] = cells
    assert len(rows) == 7
    for domain, (threshold, columns) in table1.PAPER_TABLE1.items():
        q, t, d = columns["TR-c-Q-Prop"], columns["TRPO"], columns["DDPG"]
        assert rows[domain][1:] == [threshold, *q, *t, *d], domain


def test_cost_estimate_bases() -> None:
    """A pending run's cost: the grid's own runs of its method and domain first, then the grid's and then the other
    grids' runs of its algorithm (any QProp variant counts as qprop) and domain, then both, by domain and then by
    algorithm."""
    grid = {("trpo", "Hopper-v5"): [100.0], ("ppo", "Ant-v5"): [400.0]}
    other = {("qprop", "Hopper-v5"): [300.0, 500.0], ("ppo", "Hopper-v5"): [200.0]}
    million = table1.STEPS / 1e6
    estimate = table1.estimate_cpu_seconds
    assert estimate("trpo_Hopper-v5_s1", grid, other) == (100.0 * million, "the same method and domain")
    for name in ("qprop_Hopper-v5_s0", "qprop-paper-code_Hopper-v5_s0"):
        assert estimate(name, grid, other) == (400.0 * million, "the same algorithm and domain in the other grids")
    assert estimate("trpo_Ant-v5_s0", grid, other) == (400.0 * million, "all algorithms on the domain")
    # the grid's own run of the algorithm on the domain comes before the other grids' (QProp variants count as qprop)
    grid_qprop = {**grid, ("qprop", "Hopper-v5"): [700.0]}
    assert estimate("qprop-paper-code_Hopper-v5_s0", grid_qprop, other) == (
        700.0 * million,
        "the same algorithm and domain in this grid",
    )
    assert estimate("ppo_Swimmer-v5_s0", grid, other) == (300.0 * million, "the algorithm on the other domains")
    assert estimate("trpo_Swimmer-v5_s0", {}, {}) == (None, "no finished run")
    results = [{"name": "qprop-paper-code_Hopper-v5_s0", "algo": "qprop", "env": "Hopper-v5", "cpu_time_s": 50.0,
                "trained_timesteps": 100_000}]  # fmt: skip
    assert table1.cpu_per_million(results) == {("qprop-paper-code", "Hopper-v5"): [500.0]}
    assert table1.cpu_per_million(results, by_algo=True) == {("qprop", "Hopper-v5"): [500.0]}


def test_runs_unlike_the_grids_are_left_out(tmp_path: Path) -> None:
    """
    A recorded run that is not the grid's as the grid runs it is left out of every table and figure, and listed with
    the reason: another budget, another mujoco than the pinned one, a paper-code run without its options, a run that
    is not in the grid, evaluations that stop before the budget.
    """
    paper_code = {spec.name: spec.hyperparams for spec in table1.grid_specs()}["qprop-paper-code_HalfCheetah-v5_s0"]
    kept = [make_record("trpo", "Hopper-v5", 0), make_record("ppo", "Hopper-v5", 0), make_record("qprop", "Hopper-v5", 0)]
    right = {
        **make_record("qprop", "Hopper-v5", 1),
        "name": "qprop-paper-code_HalfCheetah-v5_s0",
        "env": "HalfCheetah-v5",
        "seed": 0,
    }
    kept.append({**right, "variant": "paper-code", "hyperparams_override": paper_code})
    other_budget = {**make_record("qprop", "Hopper-v5", 1), "steps": 2000}
    other_mujoco = make_record("trpo", "Hopper-v5", 1)
    other_mujoco["versions"] = {**other_mujoco["versions"], "mujoco": "3.3.0"}
    no_options = {**right, "name": "qprop-paper-code_HalfCheetah-v5_s1", "seed": 1, "variant": "paper-code"}
    outside = {**make_record("trpo", "Reacher-v5", 0), "name": "trpo-big_Reacher-v5_s0", "variant": "big"}
    stops = make_record("ppo", "Reacher-v5", 0)
    stops["eval"] = {key: values[:5] for key, values in stops["eval"].items()}  # the last evaluation at 500 of 1000
    records = write_records(tmp_path / "runs", [*kept, other_budget, other_mujoco, no_options, outside, stops])
    out = tmp_path / "docs" / "table1"
    out.mkdir(parents=True)
    (out / "random_scores.json").write_text(json.dumps({"scores": {"Hopper-v5": {"mean": 0.0}}}))
    argv = ["--records", str(records), "--report", str(tmp_path / "docs" / "table1.md"), "--out", str(out)]
    with pytest.MonkeyPatch.context() as patch:
        patch_grid_settings(patch)
        assert table1.main([*argv, "--results", str(tmp_path / "none"), "--bootstrap-reps", "50", "--page"]) == 0
    with (out / "summary.csv").open() as file:
        names = {(row["algo"], row["env"], row["seed"]) for row in csv.DictReader(file)}
    assert names == {("trpo", "Hopper-v5", "0"), ("ppo", "Hopper-v5", "0"), ("qprop", "Hopper-v5", "0"),
                     ("qprop-paper-code", "HalfCheetah-v5", "0")}  # fmt: skip
    text = (tmp_path / "docs" / "table1.md").read_text()
    assert "**4 of 69 done**" in text
    assert "qprop_Hopper-v5_s1 (steps 2000 (the grid's 1000))" in text
    assert "trpo_Hopper-v5_s1 (mujoco 3.3.0 (the grid pins 4.1.0))" in text
    assert "qprop-paper-code_HalfCheetah-v5_s1 (hyperparams_override [] (the grid's [" in text
    assert "trpo-big_Reacher-v5_s0 (not a run of the grid)" in text
    assert "ppo_Reacher-v5_s0 (its evaluations stop before the budget (the last within it: 500 steps))" in text
