"""
QProp's hyperparameters for an environment that its own file has no entry for: start from the tuned settings of the
algorithm it is compared with.

Two rl-zoo3 algorithms run QProp, each beside a base algorithm (:data:`FALLBACKS`): ``qprop`` (``qprop.yml``, the
paper's trust-region update) beside TRPO, and ``qprop-ppo`` (``qprop-ppo.yml``, ``policy_update="ppo"``) beside PPO.
One rule gives both their entries: an environment without an entry in the algorithm's own file takes that file's
``default`` entry, overlaid with every key that QProp shares of the base algorithm's entry for that environment: the
entry of this package's ``<base>.yml`` if it has one, otherwise the one of rl-zoo3's own ``<base>.yml`` (the entry that
``train --algo <base>`` reads, see :func:`base_conf_file`). The shared keys are rl-zoo3's own keys (budget,
``n_envs``, VecNormalize, ...) and the base algorithm's arguments that QProp has with the same meaning, under QProp's
names (:data:`QPROP_KEY_OF_TRPO_KEY`: TRPO's ``n_critic_updates`` is QProp's ``n_value_updates``;
:data:`QPROP_KEY_OF_PPO_KEY`). The base algorithm's other keys (gSDE's ``use_sde`` and ``sde_sample_freq``, TRPO's
``sub_sampling_factor``, PPO's ``clip_range_vf``, any other) are left out. Keys that the base entry does not set are at
the base algorithm's untuned class defaults, and QProp keeps its ``default`` entry's value there; so does a key of
``policy_kwargs`` that both the ``default`` entry and the base entry have a ``policy_kwargs`` for but only the
``default`` sets (``qprop-ppo.yml``'s ``default`` holds PPO's network, see :func:`merge_policy_kwargs`).

This is the rule that ``qprop.yml``'s own entries follow for every environment of this package's ``trpo.yml``
(``tests/test_zoo.py`` checks them with :func:`fallback`); ``qprop-ppo.yml`` has its ``default`` entry only.

rl-zoo3 reads this module as ``qprop``'s hyperparameter "file" (``--conf-file sb3_qprop.zoo.fallback``, which
``python -m sb3_qprop.zoo train --algo qprop`` passes where the rule applies) and :mod:`sb3_qprop.zoo.fallback_ppo`
as ``qprop-ppo``'s: their ``hyperparams`` map environment ids to entries, and print where each key of an entry came
from when rl-zoo3 looks the entry up.
"""

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_qprop.qprop import QProp
from sb3_qprop.zoo.files import hyperparams_dir, load_entries, zoo_hyperparams_dir

#: The keys of an rl-zoo3 entry that rl-zoo3's ExperimentManager consumes itself (the policy, the budget, the
#: environments and their wrappers, the callbacks): the same for every algorithm.
ZOO_KEYS = (
    "policy",
    "n_timesteps",
    "n_envs",
    "normalize",
    "env_kwargs",
    "env_wrapper",
    "vec_env_wrapper",
    "frame_stack",
    "monitor_kwargs",
    "callback",
)
#: SB3's arguments of every on-policy algorithm that QProp has: the policy's keyword arguments, the rollout buffer,
#: the logging, the seed and the device.
SB3_ARGS_SHARED = (
    "policy_kwargs",
    "rollout_buffer_class",
    "rollout_buffer_kwargs",
    "stats_window_size",
    "tensorboard_log",
    "verbose",
    "seed",
    "device",
)
#: The arguments of sb3-contrib's TRPO that QProp has, with the same meaning: the batch and GAE, the trust region's
#: KL step, CG solve and line search, the value function's Adam learning rate and minibatch (``learning_rate``,
#: ``batch_size``: in both classes the value function's, the policy takes the trust-region step), and SB3's
#: common arguments.
TRPO_ARGS_SHARED = (
    "n_steps",
    "batch_size",
    "gamma",
    "gae_lambda",
    "normalize_advantage",
    "target_kl",
    "cg_max_steps",
    "cg_damping",
    "line_search_shrinking_factor",
    "line_search_max_iter",
    "learning_rate",
    *SB3_ARGS_SHARED,
)
#: TRPO key -> QProp key, for every key of a TRPO entry that QProp shares.
QPROP_KEY_OF_TRPO_KEY: dict[str, str] = {
    **{key: key for key in (*ZOO_KEYS, *TRPO_ARGS_SHARED)},
    "n_critic_updates": "n_value_updates",  # epochs of the value function's fit per iteration
}
#: TRPO's arguments without a QProp counterpart: gSDE, and the subsampled batch of the Fisher-vector products.
TRPO_ONLY_KEYS = ("use_sde", "sde_sample_freq", "sub_sampling_factor")
#: The arguments of SB3's PPO that QProp has, with the same meaning under ``policy_update="ppo"``: the batch and GAE,
#: the epochs of minibatches of the clipped loss (``learning_rate``, ``batch_size``, ``n_epochs``, ``clip_range``,
#: ``ent_coef``, ``vf_coef``, ``max_grad_norm``: one loss of the actor and V_phi in both), the early stop on the KL
#: (``target_kl``), and SB3's common arguments.
PPO_ARGS_SHARED = (
    "learning_rate",
    "n_steps",
    "batch_size",
    "n_epochs",
    "gamma",
    "gae_lambda",
    "clip_range",
    "normalize_advantage",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "target_kl",
    *SB3_ARGS_SHARED,
)
#: PPO key -> QProp key, for every key of a PPO entry that QProp shares (all under the same name).
QPROP_KEY_OF_PPO_KEY: dict[str, str] = {key: key for key in (*ZOO_KEYS, *PPO_ARGS_SHARED)}
#: PPO's arguments without a QProp counterpart: gSDE, and the clipping of the value function's update.
PPO_ONLY_KEYS = ("use_sde", "sde_sample_freq", "clip_range_vf")
#: Entries of rl-zoo3's files that are no environment's: the untuned ``default`` and the one of every Atari game.
NON_ENV_ENTRIES = ("default", "atari")


@dataclass(frozen=True)
class FallbackRule:
    """An rl-zoo3 algorithm that runs QProp, and the algorithm whose tuned entries its own file falls back on."""

    #: QProp's rl-zoo3 algorithm name, also the name of its file ``<algo>.yml`` in :func:`hyperparams_dir`
    algo: str
    #: the base algorithm's rl-zoo3 name
    base: str
    #: base key -> QProp key, for every key of a base entry that QProp shares
    qprop_key_of_base_key: Mapping[str, str]
    #: the base algorithm's arguments without a QProp counterpart (left out; so is any key in neither)
    base_only_keys: tuple[str, ...]
    #: the module that rl-zoo3 reads as the algorithm's hyperparameter file where the rule applies
    conf: str

    @property
    def qprop_file(self) -> Path:
        """:return: QProp's file of the algorithm, with the ``default`` entry"""
        return hyperparams_dir() / f"{self.algo}.yml"

    def overlay(self, base_entry: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        """
        :param base_entry: an entry of a hyperparameter file of the base algorithm
        :return: the keys of ``base_entry`` that QProp shares, under QProp's names, and the others (left out)
        """
        key_of = self.qprop_key_of_base_key
        shared = {key_of[key]: value for key, value in base_entry.items() if key in key_of}
        left_out = {key: value for key, value in base_entry.items() if key not in key_of}
        return shared, left_out


#: QProp's rl-zoo3 algorithms (see :func:`sb3_qprop.zoo.register`), each with its rule.
FALLBACKS: dict[str, FallbackRule] = {
    "qprop": FallbackRule("qprop", "trpo", QPROP_KEY_OF_TRPO_KEY, TRPO_ONLY_KEYS, "sb3_qprop.zoo.fallback"),
    "qprop-ppo": FallbackRule("qprop-ppo", "ppo", QPROP_KEY_OF_PPO_KEY, PPO_ONLY_KEYS, "sb3_qprop.zoo.fallback_ppo"),
}


def base_conf_file(base: str, env_id: str) -> Path:
    """
    :param base: rl-zoo3 name of a base algorithm (``trpo``, ``ppo``)
    :param env_id: environment id
    :return: the file that ``train --algo base --env env_id`` reads: this package's ``<base>.yml`` if it has an
        entry for ``env_id``, rl-zoo3's own ``<base>.yml`` otherwise
    """
    path = hyperparams_dir() / f"{base}.yml"
    return path if env_id in load_entries(path) else zoo_hyperparams_dir() / f"{base}.yml"


def is_env_entry(env_id: str, entry: Mapping[str, Any]) -> bool:
    """
    :param env_id: key of an entry of a base algorithm's file
    :param entry: the entry
    :return: whether QProp can take the entry: an environment's (not one of :data:`NON_ENV_ENTRIES`), with a policy
        that QProp has (``MlpPolicy``; not PPO's ``CnnPolicy`` entries)
    """
    return env_id not in NON_ENV_ENTRIES and entry.get("policy", "MlpPolicy") in QProp.policy_aliases


def base_entry(base: str, env_id: str) -> tuple[Path, dict[str, Any]] | None:
    """
    :param base: rl-zoo3 name of a base algorithm
    :param env_id: environment id
    :return: the base algorithm's entry for ``env_id`` with its file (see :func:`base_conf_file`), or None where that
        file has none that QProp can take (see :func:`is_env_entry`; rl-zoo3's ``default``, untuned, is none)
    """
    path = base_conf_file(base, env_id)
    entries = load_entries(path)
    return (path, entries[env_id]) if env_id in entries and is_env_entry(env_id, entries[env_id]) else None


def merge_policy_kwargs(default: str | dict[str, Any], entry: str | dict[str, Any]) -> str | dict[str, Any]:
    """
    ``policy_kwargs`` of a resolved entry where both the ``default`` entry and the base entry set it: the base
    entry's, over the ``default``'s, so that what the base entry leaves out is at the ``default``'s values (for
    ``qprop-ppo``: PPO's network, where PPO's class default applies to PPO), not at QProp's class defaults.

    :param default: the ``default`` entry's ``policy_kwargs`` (a Python expression, as rl-zoo3 reads it, or a dict)
    :param entry: the base entry's
    :return: ``entry`` unchanged where it sets every key of ``default``; otherwise the expression
        ``{**<default>, **<entry>}`` (or, when either is a dict, the merged dict)
    """
    from rl_zoo3 import exp_manager  # rl-zoo3 evaluates policy_kwargs there (slow to import: only when needed)

    def evaluated(value: str | dict[str, Any]) -> dict[str, Any]:
        return eval(value, dict(vars(exp_manager))) if isinstance(value, str) else dict(value)

    default_kwargs, entry_kwargs = evaluated(default), evaluated(entry)
    if set(default_kwargs) <= set(entry_kwargs):
        return entry
    if isinstance(default, str) and isinstance(entry, str):
        return f"{{**{' '.join(default.split())}, **{' '.join(entry.split())}}}"
    return {**default_kwargs, **entry_kwargs}


@dataclass(frozen=True)
class Fallback:
    """QProp's hyperparameters for ``env_id`` from its file's ``default`` entry and the base algorithm's entry."""

    #: the algorithm and its base
    rule: FallbackRule
    #: environment id
    env_id: str
    #: the resolved entry
    hyperparams: dict[str, Any]
    #: where each key of ``hyperparams`` came from: ``"default"`` (QProp's file) or the base key it was taken from
    sources: dict[str, str]
    #: the keys of ``hyperparams`` that combine the base entry's value with the ``default`` entry's (``policy_kwargs``
    #: where the base entry leaves some of the default's keys out, see :func:`merge_policy_kwargs`)
    merged: tuple[str, ...]
    #: the base algorithm's keys of the entry that QProp lacks, left out
    left_out: dict[str, Any]
    #: the base algorithm's file the entry was taken from
    base_file: Path

    @property
    def qprop_file(self) -> Path:
        """:return: the QProp file of the ``default`` entry"""
        return self.rule.qprop_file

    def describe(self) -> str:
        """:return: the lines printed when rl-zoo3 reads the entry: each key with its source"""
        base_name, own = self.rule.base.upper(), f"{self.rule.algo}.yml, default"
        origin = f"{self.rule.base}.yml"
        origin = f"rl-zoo3's {origin}" if self.base_file.parent == zoo_hyperparams_dir() else origin
        lines = [
            f"QProp has no entry for {self.env_id} in {self.qprop_file}: its 'default' entry, overlaid with the keys "
            f"QProp shares of {base_name}'s entry for {self.env_id} in {self.base_file} (see docs/zoo.md):"
        ]
        width = max(len(f"{key}: {value!r}") for key, value in self.hyperparams.items())
        for key in sorted(self.hyperparams):
            source = self.sources[key]
            if source == "default":
                where = own
            else:
                where = f"{origin}, {self.env_id}" + ("" if source == key else f" ({source})")
                where += f", over {own}" if key in self.merged else ""
            lines.append(f"  {f'{key}: {self.hyperparams[key]!r}':<{width}}  <- {where}")
        if self.left_out:
            items = ", ".join(f"{key}: {value!r}" for key, value in sorted(self.left_out.items()))
            lines.append(f"Left out, {base_name}'s keys that QProp lacks: {items}")
        return "\n".join(lines)


def fallback(algo: str, env_id: str) -> Fallback | None:
    """
    The rule for an environment without an entry of its own in ``<algo>.yml`` (computed whether it has one or not).

    :param algo: QProp's rl-zoo3 algorithm (a key of :data:`FALLBACKS`)
    :param env_id: environment id
    :return: ``<algo>.yml``'s ``default`` entry overlaid with the keys QProp shares of the base algorithm's entry for
        ``env_id``, or None where the base algorithm has no entry for ``env_id`` (see :func:`base_entry`)
    """
    rule = FALLBACKS[algo]
    found = base_entry(rule.base, env_id)
    if found is None:
        return None
    base_file, entry = found
    default = load_entries(rule.qprop_file)["default"]
    shared, left_out = rule.overlay(entry)
    merged: tuple[str, ...] = ()
    if "policy_kwargs" in shared and "policy_kwargs" in default:
        policy_kwargs = merge_policy_kwargs(default["policy_kwargs"], shared["policy_kwargs"])
        merged = ("policy_kwargs",) if policy_kwargs is not shared["policy_kwargs"] else ()
        shared["policy_kwargs"] = policy_kwargs
    base_key_of = {qprop_key: base_key for base_key, qprop_key in rule.qprop_key_of_base_key.items()}
    sources = {key: "default" for key in default} | {key: base_key_of[key] for key in shared}
    return Fallback(rule, env_id, {**default, **shared}, sources, merged, left_out, base_file)


class QPropHyperparams(Mapping[str, dict[str, Any]]):
    """
    The hyperparameters of one of QProp's rl-zoo3 algorithms as rl-zoo3 reads them from a Python module: the entries
    of its own file, and for every other environment with an entry of the base algorithm (this package's
    ``<base>.yml`` or rl-zoo3's) its :func:`fallback`.

    :param algo: QProp's rl-zoo3 algorithm (a key of :data:`FALLBACKS`)
    :param verbose: print :meth:`Fallback.describe` when a fallback entry is looked up
    """

    def __init__(self, algo: str, verbose: bool = True) -> None:
        self.rule = FALLBACKS[algo]
        self.verbose = verbose

    def _env_ids(self) -> list[str]:
        own = load_entries(self.rule.qprop_file)
        base_files = (hyperparams_dir() / f"{self.rule.base}.yml", zoo_hyperparams_dir() / f"{self.rule.base}.yml")
        base_ids = [
            env_id for path in base_files for env_id, entry in load_entries(path).items() if is_env_entry(env_id, entry)
        ]
        return list(dict.fromkeys([*own, *base_ids]))

    def __getitem__(self, env_id: str) -> dict[str, Any]:
        own = load_entries(self.rule.qprop_file)
        if env_id in own:
            return dict(own[env_id])
        resolved = fallback(self.rule.algo, env_id)
        if resolved is None:
            raise KeyError(env_id)
        if self.verbose:
            print(resolved.describe())
        return dict(resolved.hyperparams)

    def __contains__(self, env_id: object) -> bool:
        return env_id in self._env_ids()  # without looking the entry up (Mapping's way), so without printing

    def __iter__(self) -> Iterator[str]:
        return iter(self._env_ids())

    def __len__(self) -> int:
        return len(self._env_ids())


#: What rl-zoo3 reads with ``--conf-file sb3_qprop.zoo.fallback``: ``qprop``'s entries.
hyperparams = QPropHyperparams("qprop")
