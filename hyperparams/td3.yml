# TD3 (SB3) hyperparameters, the off-policy reference line of the QProp comparison:
#   python -m sb3_qprop.zoo train --algo td3 --env <env id>
#
# rl-zoo3 2.9.2 ships TD3 hyperparameters for MuJoCo only under v4 keys. The values below are copied unchanged from
# rl_zoo3/hyperparams/td3.yml (rl-zoo3 2.9.2, the "Mujoco Envs" section) to the v5 ids; they were tuned on the v4
# envs, not re-tuned on v5. Environments that are not listed here use rl-zoo3's own td3.yml (see docs/zoo.md).

# Copied from HalfCheetah-v4 (the shared MuJoCo defaults)
HalfCheetah-v5: &mujoco-defaults
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
  noise_type: 'normal'
  noise_std: 0.1
  train_freq: 1
  gradient_steps: 1
  learning_rate: !!float 1e-3
  batch_size: 256
  policy_kwargs: "dict(net_arch=[400, 300])"

# Copied from Ant-v4
Ant-v5:
  <<: *mujoco-defaults

# Copied from Hopper-v4
Hopper-v5:
  <<: *mujoco-defaults

# Copied from Walker2d-v4
Walker2d-v5:
  <<: *mujoco-defaults

# Copied from Humanoid-v4
Humanoid-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e6

# Copied from Swimmer-v4 (tuned)
Swimmer-v5:
  <<: *mujoco-defaults
  gamma: 0.9999
