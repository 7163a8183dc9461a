"""
QProp's hyperparameters for an environment that ``qprop.yml`` has no entry for: start from TRPO's tuned settings.

Such an environment takes ``qprop.yml``'s ``default`` entry (the paper's batch settings), overlaid with every key
that QProp shares of the TRPO entry for that environment: the entry of this package's ``trpo.yml`` if it has one,
otherwise the one of rl-zoo3's own ``trpo.yml`` (the entry that ``train --algo trpo`` reads, see
:func:`sb3_qprop.zoo.trpo_conf_file`). The shared keys are rl-zoo3's own keys (budget, ``n_envs``, VecNormalize, ...)
and the TRPO arguments that QProp has with the same meaning, with TRPO's ``n_critic_updates`` as QProp's
``n_value_updates`` (:data:`QPROP_KEY_OF_TRPO_KEY`). TRPO's other keys (gSDE's ``use_sde`` and ``sde_sample_freq``,
``sub_sampling_factor``) are left out. Keys that TRPO's entry does not set are at TRPO's untuned class defaults, and
QProp keeps its own there. This is the rule that ``qprop.yml``'s own entries follow for every environment of this
package's ``trpo.yml`` (``tests/test_zoo.py`` checks them with :func:`fallback`): this module implements it.

rl-zoo3 reads this module as a hyperparameter "file" (``--conf-file sb3_qprop.zoo.fallback``, which ``python -m
sb3_qprop.zoo train --algo qprop`` passes where the fallback applies): its :data:`hyperparams` maps environment ids
to entries, and prints where each key of an entry came from when rl-zoo3 looks the entry up.
"""

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_qprop.zoo import hyperparams_dir, load_entries, trpo_entry, zoo_hyperparams_dir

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
#: The arguments of sb3-contrib's TRPO that QProp has, with the same meaning: the batch and GAE, the trust region's
#: KL step, CG solve and line search, the value function's Adam learning rate and minibatch (``learning_rate``,
#: ``batch_size``: in both classes the value function's, the policy takes the trust-region step), the policy's
#: keyword arguments and SB3's common arguments.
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
    "policy_kwargs",
    "rollout_buffer_class",
    "rollout_buffer_kwargs",
    "stats_window_size",
    "tensorboard_log",
    "verbose",
    "seed",
    "device",
)
#: TRPO key -> QProp key, for every key of a TRPO entry that QProp shares.
QPROP_KEY_OF_TRPO_KEY: dict[str, str] = {
    **{key: key for key in (*ZOO_KEYS, *TRPO_ARGS_SHARED)},
    "n_critic_updates": "n_value_updates",  # epochs of the value function's fit per iteration
}
#: TRPO's arguments without a QProp counterpart: gSDE, and the subsampled batch of the Fisher-vector products.
TRPO_ONLY_KEYS = ("use_sde", "sde_sample_freq", "sub_sampling_factor")


def trpo_overlay(trpo_entry: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    :param trpo_entry: an entry of a TRPO hyperparameter file
    :return: the keys of ``trpo_entry`` that QProp shares, under QProp's names, and the others (TRPO's own, left out)
    """
    shared = {QPROP_KEY_OF_TRPO_KEY[key]: value for key, value in trpo_entry.items() if key in QPROP_KEY_OF_TRPO_KEY}
    left_out = {key: value for key, value in trpo_entry.items() if key not in QPROP_KEY_OF_TRPO_KEY}
    return shared, left_out


@dataclass(frozen=True)
class Fallback:
    """QProp's hyperparameters for ``env_id`` from ``qprop.yml``'s ``default`` entry and TRPO's entry for ``env_id``."""

    #: environment id
    env_id: str
    #: the resolved entry
    hyperparams: dict[str, Any]
    #: where each key of ``hyperparams`` came from: ``"default"`` (qprop.yml) or the TRPO key it was taken from
    sources: dict[str, str]
    #: TRPO's keys of the entry that QProp lacks, left out
    left_out: dict[str, Any]
    #: the TRPO file the entry was taken from
    trpo_file: Path
    #: the QProp file of the ``default`` entry
    qprop_file: Path = field(default_factory=lambda: hyperparams_dir() / "qprop.yml")

    def describe(self) -> str:
        """:return: the lines printed when rl-zoo3 reads the entry: each key with its source"""
        origin = "rl-zoo3's trpo.yml" if self.trpo_file.parent == zoo_hyperparams_dir() else "trpo.yml"
        lines = [
            f"QProp has no entry for {self.env_id} in {self.qprop_file}: its 'default' entry, overlaid with the keys "
            f"QProp shares of TRPO's entry for {self.env_id} in {self.trpo_file} (see docs/zoo.md):"
        ]
        width = max(len(f"{key}: {value!r}") for key, value in self.hyperparams.items())
        for key in sorted(self.hyperparams):
            source = self.sources[key]
            if source == "default":
                where = "qprop.yml, default"
            else:
                where = f"{origin}, {self.env_id}" + ("" if source == key else f" ({source})")
            lines.append(f"  {f'{key}: {self.hyperparams[key]!r}':<{width}}  <- {where}")
        if self.left_out:
            items = ", ".join(f"{key}: {value!r}" for key, value in sorted(self.left_out.items()))
            lines.append(f"Left out, TRPO's keys that QProp lacks: {items}")
        return "\n".join(lines)


def fallback(env_id: str) -> Fallback | None:
    """
    The rule for an environment without an entry of its own in ``qprop.yml`` (computed whether it has one or not).

    :param env_id: environment id
    :return: ``qprop.yml``'s ``default`` entry overlaid with the keys QProp shares of TRPO's entry for ``env_id``,
        or None where TRPO has no entry for ``env_id`` (neither this package's ``trpo.yml`` nor rl-zoo3's)
    """
    found = trpo_entry(env_id)
    if found is None:
        return None
    trpo_file, entry = found
    default = load_entries(hyperparams_dir() / "qprop.yml")["default"]
    shared, left_out = trpo_overlay(entry)
    trpo_key_of = {qprop_key: trpo_key for trpo_key, qprop_key in QPROP_KEY_OF_TRPO_KEY.items()}
    sources = {key: "default" for key in default} | {key: trpo_key_of[key] for key in shared}
    return Fallback(env_id, {**default, **shared}, sources, left_out, trpo_file)


class QPropHyperparams(Mapping[str, dict[str, Any]]):
    """
    QProp's hyperparameters as rl-zoo3 reads them from a Python module: ``qprop.yml``'s entries, and for every other
    environment with a TRPO entry (this package's ``trpo.yml`` or rl-zoo3's) its :func:`fallback`.

    :param verbose: print :meth:`Fallback.describe` when a fallback entry is looked up
    """

    def __init__(self, verbose: bool = True) -> None:
        self.verbose = verbose

    @staticmethod
    def _env_ids() -> list[str]:
        own = load_entries(hyperparams_dir() / "qprop.yml")
        trpo_files = (hyperparams_dir() / "trpo.yml", zoo_hyperparams_dir() / "trpo.yml")
        trpo_ids = [env_id for path in trpo_files for env_id in load_entries(path) if env_id != "default"]
        return list(dict.fromkeys([*own, *trpo_ids]))

    def __getitem__(self, env_id: str) -> dict[str, Any]:
        own = load_entries(hyperparams_dir() / "qprop.yml")
        if env_id in own:
            return dict(own[env_id])
        resolved = fallback(env_id)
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


#: What rl-zoo3 reads with ``--conf-file sb3_qprop.zoo.fallback``.
hyperparams = QPropHyperparams()
