"""Hyperparameter YAMLs for rl-zoo3, installed as the package data of ``sb3_qprop.hyperparams`` (see sb3_qprop.zoo)."""
