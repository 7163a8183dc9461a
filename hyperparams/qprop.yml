# Q-Prop hyperparameters for rl-zoo3: python -m sb3_qprop.zoo train --algo qprop --env <env id>
#
# The critic's settings are the paper's everywhere (Gu et al., ICLR 2017, Appendix D): conservative Q-Prop
# (eta = 1[A_hat A_bar > 0]), critic Q_w trained with Adam (lr 1e-3) on minibatches of 64, one critic step per
# environment step, replay buffer of 1e6, soft target updates with tau = 0.001 (the paper writes 0.999 for the kept
# fraction), trust region with KL step 0.01, gamma 0.99. The network sizes are QProp's defaults, also the paper's:
# policy mean 100-50-25 tanh, critic Q_w 100-100 ReLU with the action joined after the first layer.
#
# ``default`` and the small tasks keep the paper's batch settings too: n_steps 1000 (n_envs 1, the smallest of the
# paper's batches), GAE lambda 0.97, and QProp's defaults for CG (10 steps, damping 1e-5) and the value function.
#
# The seven MuJoCo benchmark tasks (Ant, HalfCheetah, Hopper, Humanoid, Reacher, Swimmer, Walker2d) use rl-zoo3's
# tuned TRPO settings for the batch, the CG solve and the value function instead (hyperparams/trpo.yml: 2 envs x
# 1024 steps, GAE lambda 0.95, CG damping 0.1, 25 CG steps, 20 value epochs). At 300k steps, 3 seeds, they beat
# the paper's batch settings on Hopper, HalfCheetah and Walker2d v5 (docs/benchmarks/results.md, the
# qprop-trpo-settings rows); the other four tasks were not measured. VecNormalize (``normalize: true``) is
# safe for QProp: its replay buffer stores the original observations and rewards and normalises them when
# sampling. Use ``-optimize`` to run the paper's sweep (see docs/zoo.md).

# Any other environment with Box observation and action spaces.
default: &qprop-paper
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e6
  n_steps: 1000
  gamma: 0.99
  gae_lambda: 0.97
  policy_update: 'trpo'
  target_kl: 0.01
  eta_mode: 'conservative'
  qf_learning_rate: !!float 1e-3
  qf_batch_size: 64
  qf_updates_ratio: 1.0
  buffer_size: 1000000
  learning_starts: 10000
  tau: 0.001

# === MuJoCo locomotion (the paper's benchmarks, here in their v5 versions) ===
HalfCheetah-v5: &mujoco-defaults
  <<: *qprop-paper
  normalize: true
  # rl-zoo3's tuned TRPO settings for these tasks (hyperparams/trpo.yml)
  n_envs: 2
  n_steps: 1024
  gae_lambda: 0.95
  cg_max_steps: 25
  cg_damping: 0.1
  n_value_updates: 20

Ant-v5:
  <<: *mujoco-defaults

Hopper-v5:
  <<: *mujoco-defaults

Walker2d-v5:
  <<: *mujoco-defaults

Swimmer-v5:
  <<: *mujoco-defaults

# The paper trained Humanoid for about 1e7 steps; 2e6 is rl-zoo3's TRPO budget for Humanoid
# (pass -n to train longer).
Humanoid-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e6

Reacher-v5:
  <<: *mujoco-defaults

# === Small tasks: short budgets, critic training from the first 1000 transitions ===
InvertedPendulum-v5:
  <<: *qprop-paper
  normalize: true
  n_timesteps: !!float 2e5
  learning_starts: 1000

InvertedDoublePendulum-v5:
  <<: *qprop-paper
  normalize: true
  n_timesteps: !!float 5e5
  learning_starts: 1000

Pendulum-v1:
  <<: *qprop-paper
  normalize: true
  n_timesteps: !!float 1e5
  learning_starts: 1000
