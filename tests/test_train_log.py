"""``benchmarks.train_log`` reads SB3's printed logger tables back."""

import math

from benchmarks.train_log import markdown, parse_tables, summarize_parts

LOG = """Using cpu device
---------------------------------
| time/              |          |
|    total_timesteps | 100      |
| train/             |          |
|    nu              | 0        |
---------------------------------
-----------------------------------------
| time/                     |          |
|    total_timesteps        | 200      |
| train/                    |          |
|    kl_divergence_replay   | 0.02     |
|    nu                     | 0.5      |
|    policy                 | MlpPolicy |
-----------------------------------------
---------------------------------
| time/              |          |
|    total_timesteps | 400      |
| train/             |          |
|    nu              | 1        |
---------------------------------
"""


def test_parse_and_summarize():
    tables = parse_tables(LOG)
    assert tables == [
        {"time/total_timesteps": 100.0, "train/nu": 0.0},
        {"time/total_timesteps": 200.0, "train/kl_divergence_replay": 0.02, "train/nu": 0.5},
        {"time/total_timesteps": 400.0, "train/nu": 1.0},
    ]
    rows = summarize_parts(tables, ["train/nu", "train/kl_divergence_replay"], parts=2)
    assert [row["train/nu"] for row in rows] == [0.25, 1.0]
    assert rows[0]["train/kl_divergence_replay"] == 0.02 and math.isnan(rows[1]["train/kl_divergence_replay"])
    assert markdown(rows, ["train/nu"]).splitlines()[2] == "| 0k-0k | 0.25 |"
