# TRPO (sb3-contrib) hyperparameters for the QProp comparison:
#   python -m sb3_qprop.zoo train --algo trpo --env <env id>
#
# rl-zoo3 2.9.2 ships TRPO hyperparameters for MuJoCo only under v4 keys; with a v5 id its ``default``
# entry applies (no tuning, no VecNormalize). The values below are copied unchanged from
# rl_zoo3/hyperparams/trpo.yml (rl-zoo3 2.9.2); each entry names the key it was copied from.
# They were tuned on the v4 envs, not re-tuned on v5.
# Environments that are not listed here use rl-zoo3's own trpo.yml (see docs/zoo.md).

# Copied from Pendulum-v1 (tuned)
Pendulum-v1:
  n_envs: 2
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  n_steps: 1024
  gamma: 0.9
  n_critic_updates: 15
  use_sde: True
  sde_sample_freq: 4

# === MuJoCo ===

# Copied from Ant-v4 (tuned): rl-zoo3's PyBullet defaults (HalfCheetahBulletEnv-v0) with a 1e6 budget
Ant-v5: &mujoco-defaults
  normalize: true
  n_envs: 2
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  batch_size: 128
  n_steps: 1024
  gamma: 0.99
  gae_lambda: 0.95
  sub_sampling_factor: 1
  cg_max_steps: 25
  cg_damping: 0.1
  n_critic_updates: 20
  learning_rate: !!float 1e-3

# Copied from HalfCheetah-v4 (tuned)
HalfCheetah-v5:
  <<: *mujoco-defaults
  target_kl: 0.04

# Copied from Hopper-v4 (tuned)
Hopper-v5:
  <<: *mujoco-defaults

# Copied from Walker2d-v4 (tuned)
Walker2d-v5:
  <<: *mujoco-defaults

# Copied from Humanoid-v4 (not marked tuned there: its MuJoCo defaults, Ant-v4's, with a 2e6 budget)
Humanoid-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e6

# Copied from Swimmer-v4 (tuned)
Swimmer-v5:
  <<: *mujoco-defaults
  gamma: 0.9999

# rl-zoo3 has no TRPO entry for Reacher, InvertedPendulum or InvertedDoublePendulum (any version):
# its MuJoCo defaults above (Ant-v4), untuned, with the budgets of the QProp entries.
Reacher-v5:
  <<: *mujoco-defaults

InvertedPendulum-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e5

InvertedDoublePendulum-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 5e5
