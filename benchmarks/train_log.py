"""
The per-iteration training diagnostics of a run, read back from the tables that SB3's logger prints (``verbose=1``)
into the run's ``stdout.log``: ``nu``, ``off_policy_share``, ``kl_divergence`` and ``kl_divergence_replay``,
``nu_critic_cosine``, ... averaged over equal parts of training.

    python -m benchmarks.train_log benchmarks/results/runs/qprop-auto-td3c_Hopper-v5_s0/stdout.log [more logs ...]
    python -m benchmarks.train_log --keys train/nu train/kl_divergence_replay --parts 3 RUN/stdout.log

Prints one markdown table per log: a row per part of training (by ``time/total_timesteps``), a column per key, the
mean over the iterations of that part that logged the key.
"""

import argparse
import math
import re
from pathlib import Path

#: The diagnostics of the interpolated estimator (README, "Logged values").
DEFAULT_KEYS = (
    "train/nu",
    "train/off_policy_share",
    "train/kl_divergence",
    "train/kl_divergence_replay",
    "train/nu_critic_cosine",
    "train/nu_noise_ratio",
    "train/nu_critic_evidence",
    "train/corr_adv_taylor",
    "train/std",
)

_ROW = re.compile(r"^\|\s*(\S.*?)\s*\|\s*(\S*)\s*\|$")


def parse_tables(text: str) -> list[dict[str, float]]:
    """
    :param text: a log holding SB3's printed tables (``| section/ |`` rows, then ``|    key | value |`` rows, between
        dashed lines)
    :return: one dict per table, ``"section/key" -> value`` for the numeric values
    """
    tables, current, section = [], {}, ""
    for line in text.splitlines():
        if line.startswith("-") and set(line.strip()) == {"-"}:
            if current:
                tables.append(current)
            current, section = {}, ""
            continue
        match = _ROW.match(line.strip())
        if match is None:
            continue
        key, value = match.groups()
        if key.endswith("/") and not value:
            section = key
            continue
        try:
            current[section + key.strip()] = float(value)
        except ValueError:
            continue
    if current:
        tables.append(current)
    return tables


def summarize_parts(tables: list[dict[str, float]], keys: list[str], parts: int) -> list[dict[str, float]]:
    """
    :return: per part of training (equal ranges of ``time/total_timesteps`` up to its maximum), the first and last
        step of the range and the mean of each key over the tables of that range that logged it (NaN if none)
    """
    steps = [table["time/total_timesteps"] for table in tables if "time/total_timesteps" in table]
    if not steps:
        raise ValueError("no table with time/total_timesteps in the log")
    last = max(steps)
    rows = []
    for part in range(parts):
        low, high = last * part / parts, last * (part + 1) / parts
        inside = [t for t in tables if "time/total_timesteps" in t and low < t["time/total_timesteps"] <= high]
        row = {"from": low, "to": high}
        for key in keys:
            values = [table[key] for table in inside if key in table]
            row[key] = sum(values) / len(values) if values else math.nan
        rows.append(row)
    return rows


def markdown(rows: list[dict[str, float]], keys: list[str]) -> str:
    """:return: the rows of :func:`summarize_parts` as a markdown table"""
    lines = ["| steps | " + " | ".join(key.split("/", 1)[-1] for key in keys) + " |"]
    lines.append("|---|" + "---:|" * len(keys))
    for row in rows:
        cells = ["" if math.isnan(row[key]) else f"{row[key]:.3g}" for key in keys]
        lines.append(f"| {row['from'] / 1000:.0f}k-{row['to'] / 1000:.0f}k | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("logs", type=Path, nargs="+", help="stdout.log files of runs trained with verbose=1")
    parser.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS), help="logged keys to average")
    parser.add_argument("--parts", type=int, default=3, help="equal parts of training to average over")
    args = parser.parse_args(argv)
    for log in args.logs:
        rows = summarize_parts(parse_tables(log.read_text()), args.keys, args.parts)
        keys = [key for key in args.keys if any(not math.isnan(row[key]) for row in rows)]
        print(f"{log.parent.name}\n\n{markdown(rows, keys)}\n")


if __name__ == "__main__":
    main()
