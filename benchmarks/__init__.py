"""
The benchmarks of sb3-qprop, run from the repository root as modules (``python -m benchmarks.<module> ...``):

- ``run``: a grid of rl-zoo3 training runs (QProp, TRPO, PPO, ...), resumable, with committed per-run records;
- ``analyze``: the learning curves, tables and aggregate of a grid's runs;
- ``table1``: the Table 1 report of Gu et al. (2017) from its grid's records;
- ``variance``, ``critic``, ``speed``, ``profile_critic``: the gradient-variance, critic and speed measurements;
- ``train_log``: the per-iteration training diagnostics of a run, read back from its log.

What they share is in ``common`` (folders, environments, result files, the maths of an evaluation curve, command
lines) and ``machine`` (the machine and library versions a report names). Not part of the installed package.
"""
