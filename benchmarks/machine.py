"""What the benchmark reports say about the machine and the libraries (shared by the benchmark modules)."""

import contextlib
import importlib.metadata
import os
import platform
from typing import Any

#: Distributions whose versions go into every result.json of ``run``.
PACKAGES = ["torch", "stable-baselines3", "sb3-contrib", "rl-zoo3", "gymnasium", "mujoco", "sb3-qprop", "numpy"]


def cpu_model() -> str:
    """:return: the CPU model from /proc/cpuinfo (or what ``platform`` knows)"""
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as file:
        for line in file:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def machine_info() -> dict[str, Any]:
    """:return: CPU model, platform, torch threads and the versions of the libraries (of a measurement's json)"""
    import gymnasium
    import mujoco
    import sb3_contrib
    import stable_baselines3
    import torch as th

    return {
        "cpu": cpu_model(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": th.__version__,
        "torch_threads": th.get_num_threads(),
        "stable_baselines3": stable_baselines3.__version__,
        "sb3_contrib": sb3_contrib.__version__,
        "gymnasium": gymnasium.__version__,
        "mujoco": mujoco.__version__,
    }


def machine_text(info: dict[str, Any], python: bool = True) -> str:
    """:return: a report's words for :func:`machine_info`'s ``info`` (with the Python version if ``python``)"""
    return (
        f"{info['cpu']}, {info['platform']}, "
        + (f"Python {info['python']}, " if python else "")
        + f"torch {info['torch']} ({info['torch_threads']} thread), SB3 {info['stable_baselines3']}, "
        f"sb3-contrib {info['sb3_contrib']}, gymnasium {info['gymnasium']}, mujoco {info['mujoco']}"
    )


def versions() -> dict[str, str]:
    """:return: python's and the installed distributions' versions (the runs use this same interpreter)"""
    result = {"python": platform.python_version()}
    for package in PACKAGES:
        try:
            result[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            result[package] = "not installed"
    return result


def machine() -> dict[str, Any]:
    """:return: platform, CPU model and core counts (of a run's result.json)"""
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
    }
    if hasattr(os, "sched_getaffinity"):
        info["cpus_available"] = len(os.sched_getaffinity(0))
    return info
