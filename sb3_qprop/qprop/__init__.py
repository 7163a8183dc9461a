from sb3_qprop.qprop.policies import MlpPolicy, QPropPolicy
from sb3_qprop.qprop.qprop import QProp

__all__ = ["MlpPolicy", "QProp", "QPropPolicy"]
