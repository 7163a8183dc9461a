"""The checks of QProp's hyperparameters, which run before anything is built (a bad one raises a ValueError)."""

import multiprocessing
import warnings
from typing import TYPE_CHECKING

from sb3_qprop.common.async_critic import START_METHODS
from sb3_qprop.common.control_variate import ETA_MODES, OPTIMAL_ETA_FOLDS
from sb3_qprop.common.nu import AUTO_NU_SEGMENTS, NU_METRICS
from sb3_qprop.common.utils import is_count, is_number, is_weight, user_stacklevel

if TYPE_CHECKING:
    from sb3_qprop.qprop.qprop import QProp

POLICY_UPDATES = ("trpo", "adam", "ppo")
ANALYTIC_SCALINGS = ("consistent", "original")
PPO_VALUE_FITS = ("combined", "separate")
CRITIC_ORDERS = ("critic_first", "original")


def check_hyperparameters(model: "QProp") -> None:
    """
    Raise a ValueError naming the first bad hyperparameter of ``model`` (a ``QProp`` whose hyperparameters are set
    and nothing else yet: the checks run before the env or any network is built).
    """
    choices = {
        "eta_mode": ETA_MODES,
        "policy_update": POLICY_UPDATES,
        "analytic_scaling": ANALYTIC_SCALINGS,
        "ppo_value_fit": PPO_VALUE_FITS,
        "critic_order": CRITIC_ORDERS,
        "nu_metric": (None, *NU_METRICS),
    }
    for name, allowed in choices.items():
        if getattr(model, name) not in allowed:
            raise ValueError(f"Unknown {name} {getattr(model, name)!r}, expected one of {allowed}")
    if model.target_kl is None and model.policy_update != "ppo":
        raise ValueError(f"target_kl=None (no early stop) is for policy_update='ppo' only, got {model.policy_update!r}")
    if not (is_count(model.n_epochs)):
        raise ValueError(f"n_epochs must be an integer >= 1, got {model.n_epochs!r}")
    if not (callable(model.clip_range) or (is_number(model.clip_range) and model.clip_range > 0)):
        raise ValueError(f"clip_range must be a positive float or a schedule, got {model.clip_range!r}")
    for name in ("ent_coef", "vf_coef"):
        if not (is_number(getattr(model, name)) and getattr(model, name) >= 0):
            raise ValueError(f"{name} must be a non-negative float, got {getattr(model, name)!r}")
    if not (is_number(model.max_grad_norm) and model.max_grad_norm > 0):
        raise ValueError(f"max_grad_norm must be a positive float, got {model.max_grad_norm!r}")
    counts = (
        "n_steps",
        "batch_size",
        "cg_max_steps",
        "line_search_max_iter",
        "policy_gradient_steps",
        "qf_batch_size",
        "buffer_size",
    )
    for name in counts:
        if not is_count(getattr(model, name)):
            raise ValueError(f"{name} must be an integer >= 1, got {getattr(model, name)!r}")
    if model.policy_update == "ppo" and model.normalize_advantage and model.batch_size < 2:
        # as SB3's PPO: a minibatch of one sample has no standard deviation to standardise its advantage with
        raise ValueError(
            f"policy_update='ppo' with normalize_advantage standardises the signal per minibatch: batch_size must be "
            f"at least 2, got {model.batch_size}"
        )
    positive = [
        *(["target_kl"] if model.target_kl is not None else []),
        "policy_learning_rate",
        "qf_learning_rate",
        "nu_horizon",
    ]
    for name in positive:
        if not (is_number(getattr(model, name)) and getattr(model, name) > 0):
            raise ValueError(f"{name} must be positive, got {getattr(model, name)!r}")
    for name in (
        "n_value_updates",
        "cg_damping",
        "qf_updates_ratio",
        "learning_starts",
        "target_policy_noise",
        "target_noise_clip",
    ):
        if not getattr(model, name) >= 0:
            raise ValueError(f"{name} must be non-negative, got {getattr(model, name)}")
    for name in ("gamma", "gae_lambda"):
        if not 0 <= getattr(model, name) <= 1:
            raise ValueError(f"{name} must be in [0, 1], got {getattr(model, name)}")
    if not 0 < model.tau <= 1:
        raise ValueError(f"tau must be in (0, 1], got {model.tau}")
    if not 0 < model.line_search_shrinking_factor < 1:
        raise ValueError(f"line_search_shrinking_factor must be in (0, 1), got {model.line_search_shrinking_factor}")
    if not (model.nu == "auto" or is_weight(model.nu)):
        raise ValueError(f"nu must be a float in [0, 1] or 'auto', got {model.nu!r}")
    if model.nu_metric == "fisher" and model.policy_update != "trpo":
        raise ValueError(
            f"nu_metric='fisher' is the metric of the trust-region step, but policy_update={model.policy_update!r}: "
            "use nu_metric='euclidean'"
        )
    if not is_count(model.off_policy_batch_size):
        raise ValueError(f"off_policy_batch_size must be an integer >= 1, got {model.off_policy_batch_size!r}")
    if model.nu == "auto" and model.off_policy_batch_size < AUTO_NU_SEGMENTS:
        # an empty group of replay states would give a zero gradient, shrinking g_off and inflating its variance
        raise ValueError(
            f"nu='auto' splits the replay states into {AUTO_NU_SEGMENTS} groups: off_policy_batch_size must be at "
            f"least {AUTO_NU_SEGMENTS}, got {model.off_policy_batch_size}"
        )
    if not (model.off_policy_window is None or is_count(model.off_policy_window)):
        raise ValueError(f"off_policy_window must be an integer >= 1, got {model.off_policy_window!r}")
    if model.qf_batch_size > model.buffer_size:
        raise ValueError(f"qf_batch_size={model.qf_batch_size} is larger than buffer_size={model.buffer_size}")
    if model.replay_buffer_kwargs.get("gamma", model.gamma) != model.gamma:
        raise ValueError(
            f"replay_buffer_kwargs has gamma={model.replay_buffer_kwargs['gamma']}, but gamma={model.gamma}: the "
            "critic's n-step targets would use another discount than the advantages (leave it out to use gamma)"
        )
    if not isinstance(model.ppo_clip_analytic, bool):
        raise ValueError(f"ppo_clip_analytic must be True or False, got {model.ppo_clip_analytic!r}")
    if not isinstance(model.async_critic, bool):
        raise ValueError(f"async_critic must be True or False, got {model.async_critic!r}")
    if model.async_critic_start_method not in START_METHODS:
        raise ValueError(
            f"Unknown async_critic_start_method {model.async_critic_start_method!r}, expected one of {START_METHODS}"
        )
    if model.async_critic and model.async_critic_start_method not in multiprocessing.get_all_start_methods():
        raise ValueError(
            f"async_critic_start_method={model.async_critic_start_method!r} is not available on this platform "
            f"(available: {multiprocessing.get_all_start_methods()})"
        )
    if model.learning_starts > model.buffer_size:
        raise ValueError(
            f"learning_starts={model.learning_starts} exceeds buffer_size={model.buffer_size}: the critic would never train"
        )


def check_batch_size(model: "QProp", n_envs: int) -> None:
    """
    Raise a ValueError where the batch (``n_steps * n_envs`` samples) is too small for the options that split it;
    with ``policy_update="ppo"``, warn (as SB3's PPO) where ``batch_size`` does not divide it.
    """
    n_samples = model.n_steps * n_envs
    if model.normalize_advantage and n_samples < 2:
        raise ValueError(
            "normalize_advantage needs n_steps * n_envs > 1 to compute a standard deviation, "
            f"got n_steps={model.n_steps} and n_envs={n_envs}"
        )
    if model.nu == "auto" and n_samples < AUTO_NU_SEGMENTS:
        raise ValueError(
            f"nu='auto' splits the batch into {AUTO_NU_SEGMENTS} time segments: n_steps * n_envs must be at least "
            f"{AUTO_NU_SEGMENTS}, got n_steps={model.n_steps} and n_envs={n_envs}"
        )
    if model.eta_mode == "optimal" and n_samples < OPTIMAL_ETA_FOLDS:
        raise ValueError(
            f"eta_mode='optimal' cross-fits over {OPTIMAL_ETA_FOLDS} folds of the batch: n_steps * n_envs must be at "
            f"least {OPTIMAL_ETA_FOLDS}, got n_steps={model.n_steps} and n_envs={n_envs}"
        )
    if model.policy_update != "ppo":
        return
    n_minibatches = -(-n_samples // model.batch_size)
    if model.nu != 0 and model.off_policy_batch_size < n_minibatches:
        # an empty share of replay states would make the minibatch's off-policy mean NaN
        raise ValueError(
            f"policy_update='ppo' with nu != 0 gives each of the {n_minibatches} minibatches of the batch a share of "
            f"the replay states: off_policy_batch_size must be at least {n_minibatches}, got "
            f"{model.off_policy_batch_size}"
        )
    if n_samples % model.batch_size > 0:
        warnings.warn(
            f"You have specified a mini-batch size of {model.batch_size}, but because the batch is of size "
            f"n_steps * n_envs = {n_samples}, after every {n_samples // model.batch_size} untruncated mini-batches "
            f"there will be a truncated mini-batch of size {n_samples % model.batch_size} (as SB3's PPO warns). We "
            f"recommend a batch_size that is a factor of n_steps * n_envs (n_steps={model.n_steps}, n_envs={n_envs}).",
            stacklevel=user_stacklevel(),
        )
