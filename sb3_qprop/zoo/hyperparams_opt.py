"""Optuna sampler of QProp hyperparameters for rl-zoo3's ``--optimize``: the sweep of the paper (Gu et al., 2017)."""

import os
from typing import Any

import optuna

#: Batch sizes of the paper's sweep (steps per iteration, with one environment).
N_STEPS_CHOICES = (1000, 5000, 25000)
#: Environment variable replacing :data:`N_STEPS_CHOICES`, as comma-separated integers (e.g. ``"128,256"``),
#: for budgets too small for the paper's batches. Every worker of a study must use the same value.
N_STEPS_CHOICES_ENV = "SB3_QPROP_N_STEPS_CHOICES"


def n_steps_choices() -> tuple[int, ...]:
    """:return: the candidate ``n_steps``: :data:`N_STEPS_CHOICES`, or those of ``$SB3_QPROP_N_STEPS_CHOICES``"""
    value = os.environ.get(N_STEPS_CHOICES_ENV, "").strip()
    if not value:
        return N_STEPS_CHOICES
    try:
        choices = tuple(int(item) for item in value.split(","))
    except ValueError as e:
        raise ValueError(f"{N_STEPS_CHOICES_ENV} must be comma-separated integers, got {value!r}") from e
    if not all(choice > 1 for choice in choices):
        raise ValueError(f"{N_STEPS_CHOICES_ENV} must hold integers > 1, got {value!r}")
    return choices


def sample_qprop_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for QProp hyperparameters, with the grid of the paper's sweep (Appendix D):
    batch size ``n_steps`` in {1000, 5000, 25000} (see :func:`n_steps_choices`), KL step ``target_kl``
    in {0.1, 0.01, 0.001}, critic learning rate ``qf_learning_rate`` in {1e-3, 1e-4}, critic steps per
    environment step ``qf_updates_ratio`` in {0.1, 0.5, 1.0} and the control variate ``eta_mode``.

    The other hyperparameters come from the YAML entry (and ``--hyperparams``). ``n_steps`` is per
    environment: with ``n_envs > 1`` the batch is ``n_steps * n_envs``.

    :param trial: Optuna trial
    :param n_actions: Action dimension (unused)
    :param n_envs: Number of environments (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: keyword arguments of ``QProp``
    """
    return {
        "n_steps": trial.suggest_categorical("n_steps", n_steps_choices()),
        "target_kl": trial.suggest_categorical("target_kl", [0.1, 0.01, 0.001]),
        "qf_learning_rate": trial.suggest_categorical("qf_learning_rate", [1e-3, 1e-4]),
        "qf_updates_ratio": trial.suggest_categorical("qf_updates_ratio", [0.1, 0.5, 1.0]),
        "eta_mode": trial.suggest_categorical("eta_mode", ["conservative", "aggressive", "standard"]),
    }


def convert_qprop_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Trial parameters to ``QProp`` keyword arguments (for ``--trial-id``); they already are.

    :param sampled_params: ``trial.params`` of a trial of :func:`sample_qprop_params`
    :return: keyword arguments of ``QProp``
    """
    return dict(sampled_params)
