"""
Profile the critic update with torch.profiler: the SB3-style update of ``benchmarks.speed`` next to QProp's
``train_critic``. From the repository root::

    python -m benchmarks.profile_critic [--env Hopper-v5] [--updates 500]

Prints the top operators of each by self CPU time (docs/benchmarks/speed_profile.md shows one run).
"""

import argparse

import torch as th
from torch.profiler import ProfilerActivity, profile

from benchmarks.speed import sb3_style_critic_update
from sb3_qprop import QProp


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--updates", type=int, default=500)
    parser.add_argument("--rows", type=int, default=12)
    args = parser.parse_args()
    th.set_num_threads(1)

    model = QProp("MlpPolicy", args.env, n_steps=1000, learning_starts=1000, qf_updates_ratio=0.0, seed=0)
    model.learn(2000)  # fill the replay buffer
    optimizer = th.optim.Adam(model.policy.qf.parameters(), lr=model.qf_learning_rate)
    for _ in range(50):  # warm up
        sb3_style_critic_update(model, optimizer)
    model.train_critic(100)

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.updates):
            sb3_style_critic_update(model, optimizer)
    print(f"SB3-STYLE, {args.updates} updates")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.rows))
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.train_critic(args.updates)
    print(f"QPROP FUSED, {args.updates} updates")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.rows))


if __name__ == "__main__":
    main()
