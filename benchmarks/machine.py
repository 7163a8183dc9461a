"""What the benchmark reports say about the machine and the libraries (shared by the benchmark scripts)."""

import contextlib
import platform
from typing import Any

import torch as th


def cpu_model() -> str:
    """:return: the CPU model from /proc/cpuinfo (or what ``platform`` knows)"""
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as file:
        for line in file:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def machine_info() -> dict[str, Any]:
    """:return: CPU model, platform, torch threads and the versions of the libraries"""
    import gymnasium
    import mujoco
    import sb3_contrib
    import stable_baselines3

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
