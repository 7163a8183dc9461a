"""
rl-zoo3 integration: QProp as the rl-zoo3 algorithms ``qprop`` (the paper's trust-region update, compared with TRPO)
and ``qprop-ppo`` (``policy_update="ppo"``, compared with PPO), with their hyperparameter files and optuna samplers.

``python -m sb3_qprop.zoo SCRIPT [ARGS]`` runs rl-zoo3's own script (``train``, ``enjoy``, ``all_plots``,
``plot_from_file`` or ``plot_train``) with all its flags, after :func:`register`. Without ``-conf``/``--conf-file``,
``train`` reads this package's YAML for the algorithm when it ships one for the environment (``qprop.yml``,
``qprop-ppo.yml``, and ``ppo.yml`` / ``trpo.yml`` with the MuJoCo v5 ids), see :func:`default_conf_file`. QProp on an
environment that its file lacks but its base algorithm (TRPO for ``qprop``, PPO for ``qprop-ppo``) has an entry for
starts from the base algorithm's settings (:mod:`sb3_qprop.zoo.fallback`). ``train`` also evaluates on an env made
with the entry's ``env_kwargs`` (:func:`patch_eval_env_kwargs`, a fix of rl-zoo3 2.9.2's).

To use QProp from another script built on rl-zoo3, call :func:`register` before it.
"""

import argparse
import functools
import importlib
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS

from sb3_qprop.qprop import QProp
from sb3_qprop.zoo.fallback import FALLBACKS, base_entry
from sb3_qprop.zoo.files import hyperparams_dir, load_entries, zoo_hyperparams_dir
from sb3_qprop.zoo.hyperparams_opt import (
    convert_qprop_params,
    convert_qprop_ppo_params,
    sample_qprop_params,
    sample_qprop_ppo_params,
)

if TYPE_CHECKING:
    from rl_zoo3.exp_manager import ExperimentManager

#: rl-zoo3 scripts runnable through ``python -m sb3_qprop.zoo`` (the same as the ``rl_zoo3`` command), as module:function
SCRIPTS = {
    "train": "rl_zoo3.train:train",
    "enjoy": "rl_zoo3.enjoy:enjoy",
    "all_plots": "rl_zoo3.plots.all_plots:all_plots",
    "plot_from_file": "rl_zoo3.plots.plot_from_file:plot_from_file",
    "plot_train": "rl_zoo3.plots.plot_train:plot_train",
}
#: QProp's rl-zoo3 algorithm -> its optuna sampler and the converter of a trial's parameters (for ``--trial-id``)
OPTUNA_FUNCTIONS: dict[str, tuple[Callable[..., dict[str, Any]], Callable[[dict[str, Any]], dict[str, Any]]]] = {
    "qprop": (sample_qprop_params, convert_qprop_params),
    "qprop-ppo": (sample_qprop_ppo_params, convert_qprop_ppo_params),
}


def register() -> None:
    """
    Register QProp in rl-zoo3 as ``qprop`` and ``qprop-ppo`` (:data:`~sb3_qprop.zoo.fallback.FALLBACKS`): the algorithm
    class (``ALGOS``) and the optuna sampler and converter of each.
    """
    for algo in FALLBACKS:
        ALGOS[algo] = QProp
        HYPERPARAMS_SAMPLER[algo], HYPERPARAMS_CONVERTER[algo] = OPTUNA_FUNCTIONS[algo]


def patch_eval_env_kwargs() -> None:
    """
    Make rl-zoo3's evaluation env take the ``env_kwargs`` of a hyperparameter entry, as its training env does, unless
    ``--eval-env-kwargs`` is given: what rl-zoo3 intends ("if no custom eval env args were passed, use the same as env
    kwargs", ``ExperimentManager.read_hyperparameters``), but rl-zoo3 2.9.2 does it only for ``--env-kwargs``. An
    entry's ``env_kwargs`` reach the training env alone there, so the evaluations (``EvalCallback``, ``best_model``,
    the optuna trials) ran on the env's defaults: a different task, or, where a kwarg changes the observation space, a
    crash at the first evaluation. Idempotent; changes nothing where the kwargs come from the command line.
    """
    from rl_zoo3.exp_manager import ExperimentManager  # here, not at import: only train needs it (about 0.3 s)

    original = ExperimentManager._preprocess_hyperparams
    if getattr(original, "_eval_env_kwargs_patched", False):
        return

    @functools.wraps(original)
    def preprocess_hyperparams(self: "ExperimentManager", hyperparams: dict[str, Any]) -> Any:
        result = original(self, hyperparams)  # sets self.env_kwargs from the entry's env_kwargs, if it has them
        if getattr(self, "_eval_env_kwargs_args", None) is None:  # no --eval-env-kwargs
            self.eval_env_kwargs = self.env_kwargs
        return result

    preprocess_hyperparams._eval_env_kwargs_patched = True  # type: ignore[attr-defined]
    ExperimentManager._preprocess_hyperparams = preprocess_hyperparams  # type: ignore[method-assign]


def default_conf_file(algo: str, env_id: str) -> Path | str | None:
    """
    The hyperparameter file ``train`` uses without ``--conf-file``: this package's ``<algo>.yml`` if it has an entry
    for ``env_id``, or if rl-zoo3 ships no file for ``algo``. For QProp's algorithms (``qprop``, ``qprop-ppo``) on an
    environment without an entry in their file but with one of their base algorithm (TRPO, PPO; this package's file or
    rl-zoo3's): the module that overlays the file's ``default`` entry with the base algorithm's settings
    (:attr:`~sb3_qprop.zoo.fallback.FallbackRule.conf`, see :mod:`sb3_qprop.zoo.fallback`).

    :param algo: rl-zoo3 algorithm name
    :param env_id: environment id
    :return: the path (or, for the fallback, the module name), or None to keep rl-zoo3's own ``hyperparams/<algo>.yml``
    """
    path = hyperparams_dir() / f"{algo}.yml"
    if not path.is_file():
        return None
    if env_id in load_entries(path):
        return path
    if algo in FALLBACKS and base_entry(FALLBACKS[algo].base, env_id) is not None:
        return FALLBACKS[algo].conf
    zoo_has_file = (zoo_hyperparams_dir() / f"{algo}.yml").is_file()
    return None if zoo_has_file else path


def add_default_conf_file(argv: Sequence[str]) -> list[str]:
    """
    :param argv: arguments of rl-zoo3's ``train`` (without the program name)
    :return: ``argv``, with ``--conf-file`` from :func:`default_conf_file` appended unless given
    """
    # The options that decide, parsed as rl-zoo3's train parser does (same names and defaults, abbreviations allowed).
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", type=str, default="ppo")
    parser.add_argument("--env", type=str, default="CartPole-v1")
    parser.add_argument("-conf", "--conf-file", type=str, default=None)
    args, _ = parser.parse_known_args(argv)
    conf_file = None if args.conf_file is not None else default_conf_file(args.algo, args.env)
    return [*argv, "--conf-file", str(conf_file)] if conf_file is not None else list(argv)


def main(argv: Sequence[str] | None = None) -> None:
    """
    Entry point of ``python -m sb3_qprop.zoo SCRIPT [ARGS]``.

    :param argv: command line arguments without the program name (default: ``sys.argv[1:]``)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    usage = f"usage: python -m sb3_qprop.zoo {{{','.join(SCRIPTS)}}} [ARGS]   (ARGS: the rl-zoo3 script's, see SCRIPT -h)"
    if not argv or argv[0] in ("-h", "--help"):
        print(usage)
        return
    script, args = argv[0], argv[1:]
    if script not in SCRIPTS:
        raise SystemExit(f"Unknown script {script!r}\n{usage}")
    register()
    if script == "train":
        patch_eval_env_kwargs()
        args = add_default_conf_file(args)
    module_name, function_name = SCRIPTS[script].split(":")
    function = getattr(importlib.import_module(module_name), function_name)
    # rl-zoo3's scripts parse sys.argv.
    sys.argv = [f"python -m sb3_qprop.zoo {script}", *args]
    function()
