"""Optuna sampler of QProp hyperparameters for rl-zoo3's ``--optimize``: the sweep of the paper (Gu et al., 2017),
the critic and the weight of the off-policy term."""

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


#: Critic settings the sampler chooses from: the paper's (QProp's defaults) and TD3's (Fujimoto et al., 2018: 256-256
#: with the action at the input, minibatch 256, Adam 3e-4, tau 0.005, clipped double-Q, target policy smoothing 0.2).
CRITIC_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "td3": {
        "policy_kwargs": {"qf_net_arch": [256, 256], "qf_action_layer": 0, "n_critics": 2},
        "qf_batch_size": 256,
        "qf_learning_rate": 3e-4,
        "tau": 0.005,
        "target_policy_noise": 0.2,
    },
}
#: The weight of the off-policy term (Eq. 17), as strings (optuna's categorical choices should share one type).
NU_CHOICES = ("0.0", "0.2", "0.5", "1.0", "auto")


def sample_qprop_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for QProp hyperparameters, with the grid of the paper's sweep (Appendix D):
    batch size ``n_steps`` in {1000, 5000, 25000} (see :func:`n_steps_choices`), KL step ``target_kl``
    in {0.1, 0.01, 0.001}, critic steps per environment step ``qf_updates_ratio`` in {0.1, 0.5, 1.0} and the
    control variate ``eta_mode``; beyond the paper, the critic (:data:`CRITIC_PRESETS`; the paper's critic also
    samples ``qf_learning_rate`` in {1e-3, 1e-4}) and the weight ``nu`` of the off-policy term (:data:`NU_CHOICES`;
    for ``"auto"`` also its ``nu_metric``).

    The other hyperparameters come from the YAML entry (and ``--hyperparams``). ``n_steps`` is per
    environment: with ``n_envs > 1`` the batch is ``n_steps * n_envs``.

    :param trial: Optuna trial
    :param n_actions: Action dimension (unused)
    :param n_envs: Number of environments (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: keyword arguments of ``QProp``
    """
    params = {
        "n_steps": trial.suggest_categorical("n_steps", n_steps_choices()),
        "target_kl": trial.suggest_categorical("target_kl", [0.1, 0.01, 0.001]),
        "qf_updates_ratio": trial.suggest_categorical("qf_updates_ratio", [0.1, 0.5, 1.0]),
        "eta_mode": trial.suggest_categorical("eta_mode", ["conservative", "aggressive", "standard", "optimal"]),
        "critic": trial.suggest_categorical("critic", list(CRITIC_PRESETS)),
        "nu": trial.suggest_categorical("nu", NU_CHOICES),
    }
    if params["critic"] == "paper":
        params["qf_learning_rate"] = trial.suggest_categorical("qf_learning_rate", [1e-3, 1e-4])
    if params["nu"] == "auto":
        # "step": the policy step's own metric (nu_metric=None), valid with every policy_update of the YAML
        params["nu_metric"] = trial.suggest_categorical("nu_metric", ["step", "euclidean"])
    return convert_qprop_params(params)


def convert_qprop_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Trial parameters to ``QProp`` keyword arguments (also for rl-zoo3's ``--trial-id``): the critic preset's
    settings in place of its name, ``nu`` as a float or ``"auto"``, and ``nu_metric="step"`` as None (the metric of
    the policy step: Fisher with TRPO, Euclidean with Adam).

    :param sampled_params: ``trial.params`` of a trial of :func:`sample_qprop_params`
    :return: keyword arguments of ``QProp``
    """
    params = dict(sampled_params)
    critic = params.pop("critic", "paper")
    if critic not in CRITIC_PRESETS:
        raise ValueError(f"Unknown critic preset {critic!r}, expected one of {tuple(CRITIC_PRESETS)}")
    for key, value in CRITIC_PRESETS[critic].items():
        params.setdefault(key, value)
    if isinstance(params.get("nu"), str) and params["nu"] != "auto":
        params["nu"] = float(params["nu"])
    if params.get("nu_metric") == "step":
        params["nu_metric"] = None
    return params
