from sb3_qprop.qprop.policies import MlpPolicy, QNetwork, QPropPolicy
from sb3_qprop.qprop.qprop import QProp

__all__ = ["MlpPolicy", "QNetwork", "QProp", "QPropPolicy"]
