"""Where the hyperparameter YAMLs are, this package's and rl-zoo3's, and reading their entries."""

from pathlib import Path
from typing import Any

import rl_zoo3
import yaml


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
