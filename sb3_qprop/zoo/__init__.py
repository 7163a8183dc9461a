"""
rl-zoo3 integration: QProp as the rl-zoo3 algorithm ``qprop``, with its hyperparameter files and optuna sampler.

``python -m sb3_qprop.zoo SCRIPT [ARGS]`` runs rl-zoo3's own script (``train``, ``enjoy``, ``all_plots``,
``plot_from_file`` or ``plot_train``) with all its flags, after :func:`register`. Without ``-conf``/``--conf-file``,
``train`` reads this package's YAML for the algorithm when it ships one for the environment (``qprop.yml``,
and ``ppo.yml`` / ``trpo.yml`` with the MuJoCo v5 ids), see :func:`default_conf_file`. QProp on an environment
that ``qprop.yml`` lacks but TRPO has an entry for starts from TRPO's settings (:mod:`sb3_qprop.zoo.fallback`).

To use QProp from another script built on rl-zoo3, call :func:`register` before it.
"""

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rl_zoo3
import yaml
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS

from sb3_qprop.qprop import QProp
from sb3_qprop.zoo.hyperparams_opt import convert_qprop_params, sample_qprop_params

#: rl-zoo3 scripts runnable through ``python -m sb3_qprop.zoo`` (the same as the ``rl_zoo3`` command), as module:function
SCRIPTS = {
    "train": "rl_zoo3.train:train",
    "enjoy": "rl_zoo3.enjoy:enjoy",
    "all_plots": "rl_zoo3.plots.all_plots:all_plots",
    "plot_from_file": "rl_zoo3.plots.plot_from_file:plot_from_file",
    "plot_train": "rl_zoo3.plots.plot_train:plot_train",
}


def register() -> None:
    """Register QProp in rl-zoo3 as ``qprop``: the algorithm class (``ALGOS``) and the optuna sampler and converter."""
    ALGOS["qprop"] = QProp
    HYPERPARAMS_SAMPLER["qprop"] = sample_qprop_params
    HYPERPARAMS_CONVERTER["qprop"] = convert_qprop_params


def hyperparams_dir() -> Path:
    """
    :return: the folder of this package's hyperparameter YAMLs: the package data ``sb3_qprop.hyperparams`` when
        installed, the top-level ``hyperparams/`` folder of a source checkout otherwise
    """
    try:
        from importlib.resources import files

        folder = Path(str(files("sb3_qprop.hyperparams")))
    except ModuleNotFoundError:  # a source tree on the path, not installed with the current package-dir mapping
        folder = Path(__file__).resolve().parents[2] / "hyperparams"
    return folder


def zoo_hyperparams_dir() -> Path:
    """:return: the folder of rl-zoo3's own hyperparameter YAMLs"""
    return Path(rl_zoo3.__file__).parent / "hyperparams"


def load_entries(path: Path) -> dict[str, dict[str, Any]]:
    """
    :param path: a hyperparameter YAML
    :return: its entries (YAML merge keys resolved), or none if the file does not exist
    """
    if not path.is_file():
        return {}
    with path.open() as file:
        return yaml.safe_load(file) or {}


def trpo_conf_file(env_id: str) -> Path:
    """
    :param env_id: environment id
    :return: the TRPO file that ``train --algo trpo --env env_id`` reads: this package's ``trpo.yml`` if it has an
        entry for ``env_id``, rl-zoo3's own ``trpo.yml`` otherwise
    """
    return default_conf_file("trpo", env_id) or zoo_hyperparams_dir() / "trpo.yml"


def trpo_entry(env_id: str) -> tuple[Path, dict[str, Any]] | None:
    """
    :param env_id: environment id
    :return: TRPO's entry for ``env_id`` with its file (see :func:`trpo_conf_file`), or None where that file has none
        (rl-zoo3's ``default`` entry, untuned, is no entry for an environment)
    """
    path = trpo_conf_file(env_id)
    entries = load_entries(path)
    return (path, entries[env_id]) if env_id in entries and env_id != "default" else None


#: The rl-zoo3 hyperparameter "file" (a Python module) of QProp on environments that ``qprop.yml`` lacks.
FALLBACK_CONF = "sb3_qprop.zoo.fallback"


def default_conf_file(algo: str, env_id: str) -> Path | str | None:
    """
    The hyperparameter file ``train`` uses without ``--conf-file``: this package's ``<algo>.yml`` if it has an entry
    for ``env_id``, or if rl-zoo3 ships no file for ``algo``. For ``qprop`` on an environment without an entry in
    ``qprop.yml`` but with a TRPO entry (this package's ``trpo.yml`` or rl-zoo3's): :data:`FALLBACK_CONF`, the module
    that overlays ``qprop.yml``'s ``default`` entry with TRPO's settings (see :mod:`sb3_qprop.zoo.fallback`).

    :param algo: rl-zoo3 algorithm name
    :param env_id: environment id
    :return: the path (or, for the fallback, the module name), or None to keep rl-zoo3's own ``hyperparams/<algo>.yml``
    """
    path = hyperparams_dir() / f"{algo}.yml"
    if not path.is_file():
        return None
    if env_id in load_entries(path):
        return path
    if algo == "qprop" and trpo_entry(env_id) is not None:
        return FALLBACK_CONF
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
        args = add_default_conf_file(args)
    module_name, function_name = SCRIPTS[script].split(":")
    function = getattr(importlib.import_module(module_name), function_name)
    # rl-zoo3's scripts parse sys.argv.
    sys.argv = [f"python -m sb3_qprop.zoo {script}", *args]
    function()
