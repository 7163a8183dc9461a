"""Small helpers shared by the algorithm and its parts: flat gradients, checks of values and hyperparameters."""

import inspect
import os
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch as th
from torch import nn

#: The packages whose frames a warning skips to point at the user's code (see :func:`user_stacklevel`).
_LIBRARY_DIRS = tuple(f"{folder}{os.sep}" for folder in (Path(stable_baselines3.__file__).parent, Path(__file__).parents[1]))


def user_stacklevel() -> int:
    """
    :return: the ``stacklevel`` for ``warnings.warn`` called by the caller of this function that points at the first
        frame outside sb3_qprop and Stable-Baselines3: the user's call (``learn()``, say), as pandas' warnings do
    """
    frame = inspect.currentframe()
    frame = frame.f_back if frame is not None else None  # the function that warns, at stacklevel 1
    level = 1
    while frame is not None and frame.f_code.co_filename.startswith(_LIBRARY_DIRS):
        frame, level = frame.f_back, level + 1
    return level


def flat(tensors: list[th.Tensor]) -> th.Tensor:
    """:return: the tensors flattened and concatenated, in order: the flat-vector convention of the package"""
    return th.cat([tensor.flatten() for tensor in tensors])


def gradients(
    output: th.Tensor, params: list[nn.Parameter], create_graph: bool = False, retain_graph: bool | None = None
) -> list[th.Tensor]:
    """
    :param output: a scalar
    :param params: the parameters to differentiate by
    :param create_graph: build the graph of the gradients (for a second derivative)
    :param retain_graph: keep the graph of ``output`` (default: ``create_graph``)
    :return: d output / d param for each of ``params``, zeros for the parameters ``output`` does not use
    """
    grads = th.autograd.grad(output, params, create_graph=create_graph, retain_graph=retain_graph, allow_unused=True)
    return [th.zeros_like(param) if grad is None else grad for param, grad in zip(params, grads, strict=True)]


def flat_gradient(
    output: th.Tensor, params: list[nn.Parameter], create_graph: bool = False, retain_graph: bool | None = None
) -> th.Tensor:
    """:return: :func:`gradients` as one flat vector (:func:`flat`), in the order of ``params``"""
    return flat(gradients(output, params, create_graph, retain_graph))


def unflatten_like(flat: th.Tensor, like: list[th.Tensor]) -> list[th.Tensor]:
    """:return: views of consecutive slices of ``flat`` shaped like the tensors of ``like``"""
    views, start = [], 0
    for tensor in like:
        views.append(flat[start : start + tensor.numel()].view_as(tensor))
        start += tensor.numel()
    return views


def copy_flat_into(tensors: list[th.Tensor], flat: th.Tensor) -> None:
    """Copy the consecutive slices of ``flat`` into ``tensors`` in place (their storage is kept)."""
    with th.no_grad():
        for tensor, view in zip(tensors, unflatten_like(flat, tensors), strict=True):
            tensor.copy_(view)


def evenly_spaced(length: int, count: int) -> th.Tensor:
    """:return: ``min(length, count)`` evenly spaced indices into ``range(length)``"""
    return th.linspace(0, length - 1, min(length, count)).round().long()


def check_finite(values: np.ndarray, what: str, num_timesteps: int) -> None:
    """Raise a ValueError naming ``what`` if ``values`` holds a NaN or an infinity."""
    if not np.all(np.isfinite(values)):
        raise ValueError(
            f"QProp: non-finite {what} (NaN or inf) at timestep {num_timesteps}. "
            "The update was stopped before any parameter was changed by it; check the environment "
            "(or wrap it in VecCheckNan to find the source)."
        )


def is_weight(value: Any) -> bool:
    """:return: whether ``value`` is a number in [0, 1] (not a bool; NaN is not)"""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and 0 <= value <= 1


def is_number(value: Any) -> bool:
    """:return: whether ``value`` is a real number (not a bool)"""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def is_count(value: Any) -> bool:
    """:return: whether ``value`` is an integer >= 1 (not a bool)"""
    return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and value >= 1
