"""Q-Prop (Gu et al., ICLR 2017) for Stable-Baselines3."""

from importlib.metadata import PackageNotFoundError, version

from sb3_qprop.qprop import MlpPolicy, QProp, QPropPolicy

try:
    __version__ = version("sb3-qprop")
except PackageNotFoundError:  # pragma: no cover - running from a source tree that is not installed
    __version__ = "0.0.0"

__all__ = ["MlpPolicy", "QProp", "QPropPolicy", "__version__"]
