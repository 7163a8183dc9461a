# Q-Prop hyperparameters for rl-zoo3: python -m sb3_qprop.zoo train --algo qprop --env <env id>
#
# Starting point: the paper's settings (Gu et al., ICLR 2017, Appendix D): GAE lambda 0.97, gamma 0.99,
# trust region with KL step 0.01, conservative Q-Prop (eta = 1[A_hat A_bar > 0]), critic Q_w trained with
# Adam (lr 1e-3) on minibatches of 64, one critic step per environment step, replay buffer of 1e6,
# soft target updates with tau = 0.001 (the paper writes 0.999 for the kept fraction).
# The network sizes are QProp's defaults, also the paper's: policy mean 100-50-25 tanh, critic Q_w 100-100 ReLU
# with the action joined after the first layer. Everything else uses the defaults of ``QProp``.
#
# n_steps is the batch per iteration (n_envs = 1): 1000 is the smallest of the paper's batches
# (1000, 5000, 25000), suited to budgets of 1e6 steps. VecNormalize (``normalize: true``) is safe for QProp:
# its replay buffer stores the original observations and rewards and normalises them when sampling.
# These values are untuned beyond the paper; use ``-optimize`` to run the paper's sweep (see docs/zoo.md).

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
  <<: *mujoco-defaults
  n_timesteps: !!float 2e5
  learning_starts: 1000

InvertedDoublePendulum-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 5e5
  learning_starts: 1000

Pendulum-v1:
  <<: *mujoco-defaults
  n_timesteps: !!float 1e5
  learning_starts: 1000
