"""
``qprop-ppo``'s hyperparameters as rl-zoo3 reads them (``--conf-file sb3_qprop.zoo.fallback_ppo``): ``qprop-ppo.yml``'s
``default`` entry, overlaid for every environment with a PPO entry (this package's ``ppo.yml``, then rl-zoo3's) with the
keys QProp shares of it. The rule is :mod:`sb3_qprop.zoo.fallback`'s, with PPO's key map.
"""

from sb3_qprop.zoo.fallback import QPropHyperparams

#: What rl-zoo3 reads with ``--conf-file sb3_qprop.zoo.fallback_ppo``: ``qprop-ppo``'s entries.
hyperparams = QPropHyperparams("qprop-ppo")
