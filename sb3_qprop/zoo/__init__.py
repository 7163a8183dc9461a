"""
rl-zoo3 integration: QProp as the rl-zoo3 algorithm ``qprop``, with its hyperparameter files and optuna sampler.

``python -m sb3_qprop.zoo SCRIPT [ARGS]`` runs rl-zoo3's own script (``train``, ``enjoy``, ``all_plots``,
``plot_from_file`` or ``plot_train``) with all its flags, after :func:`register`. Without ``-conf``/``--conf-file``,
``train`` reads this package's YAML for the algorithm when it ships one for the environment (``qprop.yml``,
and ``ppo.yml`` / ``trpo.yml`` with the MuJoCo v5 ids), see :func:`default_conf_file`.

To use QProp from another script built on rl-zoo3, call :func:`register` before it.
"""

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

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


def default_conf_file(algo: str, env_id: str) -> Path | None:
    """
    The hyperparameter file ``train`` uses without ``--conf-file``: this package's ``<algo>.yml`` if it has an entry
    for ``env_id``, or if rl-zoo3 ships no file for ``algo`` (QProp: its ``default`` entry then applies).

    :param algo: rl-zoo3 algorithm name
    :param env_id: environment id
    :return: the path, or None to keep rl-zoo3's own ``hyperparams/<algo>.yml``
    """
    path = hyperparams_dir() / f"{algo}.yml"
    if not path.is_file():
        return None
    with path.open() as file:
        entries = yaml.safe_load(file)
    zoo_has_file = (Path(rl_zoo3.__file__).parent / "hyperparams" / f"{algo}.yml").is_file()
    return path if env_id in entries or not zoo_has_file else None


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
