"""
Optuna samplers of QProp hyperparameters for rl-zoo3's ``--optimize``: for ``qprop``, the sweep of the paper (Gu et al.,
2017), the critic and the weight of the off-policy term; for ``qprop-ppo``, PPO's sweep as rl-zoo3 samples it for PPO,
with the control variate and the critic of ``qprop``'s.
"""

import os
from typing import Any

import optuna
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

from sb3_qprop.zoo.fallback import FALLBACKS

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
#: The control-variate variants (``eta_mode``) the samplers choose from.
ETA_MODE_CHOICES = ("conservative", "aggressive", "standard", "optimal")
#: Critic steps per collected environment step (``qf_updates_ratio``): the paper's sweep.
QF_UPDATES_RATIO_CHOICES = (0.1, 0.5, 1.0)
#: Adam learning rates of the paper's critic (``qf_learning_rate``): the paper's sweep.
QF_LEARNING_RATE_CHOICES = (1e-3, 1e-4)
#: The trial parameters of :func:`sample_control_variate_params`.
CONTROL_VARIATE_PARAMS = ("qf_updates_ratio", "eta_mode", "critic", "qf_learning_rate")
#: The weight of the off-policy term (Eq. 17), as strings (optuna's categorical choices should share one type).
NU_CHOICES = ("0.0", "0.2", "0.5", "1.0", "auto")


def sample_control_variate_params(trial: optuna.Trial) -> dict[str, Any]:
    """
    Sample the control variate and its critic: ``qf_updates_ratio`` (:data:`QF_UPDATES_RATIO_CHOICES`), ``eta_mode``
    (:data:`ETA_MODE_CHOICES`), the critic preset ``critic`` (:data:`CRITIC_PRESETS`) and, for the paper's critic, its
    learning rate ``qf_learning_rate`` (:data:`QF_LEARNING_RATE_CHOICES`).

    :param trial: Optuna trial
    :return: the trial parameters (:data:`CONTROL_VARIATE_PARAMS`), before :func:`convert_qprop_params`
    """
    params = {
        "qf_updates_ratio": trial.suggest_categorical("qf_updates_ratio", QF_UPDATES_RATIO_CHOICES),
        "eta_mode": trial.suggest_categorical("eta_mode", ETA_MODE_CHOICES),
        "critic": trial.suggest_categorical("critic", list(CRITIC_PRESETS)),
    }
    if params["critic"] == "paper":
        params["qf_learning_rate"] = trial.suggest_categorical("qf_learning_rate", QF_LEARNING_RATE_CHOICES)
    return params


def sample_qprop_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for QProp hyperparameters (``qprop``), with the grid of the paper's sweep (Appendix D):
    batch size ``n_steps`` in {1000, 5000, 25000} (see :func:`n_steps_choices`), KL step ``target_kl``
    in {0.1, 0.01, 0.001}, critic steps per environment step ``qf_updates_ratio`` in {0.1, 0.5, 1.0} and the
    control variate ``eta_mode``; beyond the paper, the critic (:data:`CRITIC_PRESETS`; the paper's critic also
    samples ``qf_learning_rate`` in {1e-3, 1e-4}) and the weight ``nu`` of the off-policy term (:data:`NU_CHOICES`;
    for ``"auto"`` also its ``nu_metric``). See :func:`sample_control_variate_params`.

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
        **sample_control_variate_params(trial),
        "nu": trial.suggest_categorical("nu", NU_CHOICES),
    }
    if params["nu"] == "auto":
        # "step": the policy step's own metric (nu_metric=None), valid with every policy_update of the YAML
        params["nu_metric"] = trial.suggest_categorical("nu_metric", ["step", "euclidean"])
    return convert_qprop_params(params)


def sample_qprop_ppo_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for QProp with PPO's update (``qprop-ppo``): the keys that rl-zoo3's PPO sampler samples (``n_steps``,
    ``batch_size``, ``gamma``, ``gae_lambda``, ``learning_rate``, ``ent_coef``, ``clip_range``, ``n_epochs``,
    ``max_grad_norm``, the network of the actor and V_phi), sampled by it, where QProp shares them; and the control
    variate and its critic of :func:`sample_control_variate_params`. The off-policy weight ``nu`` and the rest
    come from the YAML entry (and ``--hyperparams``).

    :param trial: Optuna trial
    :param n_actions: Action dimension (passed to rl-zoo3's PPO sampler)
    :param n_envs: Number of environments (passed to rl-zoo3's PPO sampler)
    :param additional_args: rl-zoo3's extra arguments (passed to rl-zoo3's PPO sampler)
    :return: keyword arguments of ``QProp``
    """
    ppo_params = HYPERPARAMS_SAMPLER["ppo"](trial, n_actions, n_envs, additional_args)
    return merge_params(
        FALLBACKS["qprop-ppo"].overlay(ppo_params)[0], convert_qprop_params(sample_control_variate_params(trial))
    )


def merge_params(*groups: dict[str, Any]) -> dict[str, Any]:
    """
    :param groups: keyword arguments of ``QProp``
    :return: their union, later groups winning, with the union of their ``policy_kwargs`` (PPO's network, a critic's)
    """
    merged: dict[str, Any] = {}
    for group in groups:
        policy_kwargs = {**merged.get("policy_kwargs", {}), **group.get("policy_kwargs", {})}
        merged.update(group)
        if policy_kwargs:
            merged["policy_kwargs"] = policy_kwargs
    return merged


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


def convert_qprop_ppo_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Trial parameters of :func:`sample_qprop_ppo_params` to ``QProp`` keyword arguments (also for rl-zoo3's
    ``--trial-id``): PPO's through rl-zoo3's PPO converter, the control variate's through :func:`convert_qprop_params`.

    :param sampled_params: ``trial.params`` of a trial of :func:`sample_qprop_ppo_params`
    :return: keyword arguments of ``QProp``
    """
    ppo_params = {key: value for key, value in sampled_params.items() if key not in CONTROL_VARIATE_PARAMS}
    control_variate = {key: value for key, value in sampled_params.items() if key in CONTROL_VARIATE_PARAMS}
    shared = FALLBACKS["qprop-ppo"].overlay(HYPERPARAMS_CONVERTER["ppo"](ppo_params))[0]
    return merge_params(shared, convert_qprop_params(control_variate))
