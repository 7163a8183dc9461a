# Q-Prop hyperparameters for rl-zoo3: python -m sb3_qprop.zoo train --algo qprop --env <env id>
#
# The critic's settings are the paper's everywhere (Gu et al., ICLR 2017, Appendix D): critic Q_w trained with Adam
# (lr 1e-3) on minibatches of 64, one critic step per environment step, replay buffer of 1e6, soft target updates
# with tau = 0.001 (the paper writes 0.999 for the kept fraction), trust-region update. The control variate's weight
# is not the paper's: eta_mode 'optimal' everywhere (one variance-optimal eta* per batch, in [0, 1], cross-fitted over
# folds of the batch, so the estimator stays unbiased for any critic), where the paper's Q-Prop, and QProp's class
# default, is 'conservative' (eta = 1[A_hat A_bar > 0], biased by its dependence on the sampled action). Measured
# (docs/benchmarks/optimal_eta.md: 300k steps, 3 seeds, mean of the eval curve), 'optimal' against 'conservative':
# Swimmer 204 against 94, Hopper 2524 against 2099, Walker2d 1333 against 798, HalfCheetah 1238 against 1535 (level
# within the spreads). Against 'none' (eta = 0, no control variate) it led on Swimmer (204 against 105, 2.0 standard
# errors) and Hopper (2524 against 2321, 0.6) and trailed on Walker2d (1333 against 1865, 1.5) and HalfCheetah (1238
# against 1882, 1.4). 'conservative' cleared no unbiased mode anywhere, so it is no entry's default; an entry takes
# another mode than 'optimal' only where that mode measured two standard errors ahead, and none did. Pass
# eta_mode: 'conservative' for the paper's estimator. The network sizes are QProp's defaults, also the paper's: policy mean 100-50-25
# tanh, critic Q_w 100-100 ReLU with the action joined after the first layer.
#
# Every environment that TRPO has an entry for takes, for a fair comparison, each key of its TRPO entry that QProp
# shares: the budget, VecNormalize, n_envs, n_steps, batch_size, gamma, gae_lambda, target_kl, learning_rate (the
# value function's), the CG solve and n_critic_updates as n_value_updates. TRPO's use_sde, sde_sample_freq and
# sub_sampling_factor have no QProp counterpart. Keys that TRPO's entry leaves at TRPO's class defaults keep the
# paper's values: the KL step 0.01 wherever TRPO's entry sets none, and on Pendulum-v1 GAE lambda 0.97 and QProp's
# CG defaults (10 steps, damping 1e-5). The rule and its key mapping are implemented once, in
# sb3_qprop/zoo/fallback.py:
# - the environments of hyperparams/trpo.yml have entries here, which hold those values; an exception needs a
#   measured reason, written beside it (there is none at present; tests/test_zoo.py checks the entries against
#   sb3_qprop/zoo/fallback.py);
# - every other environment with a TRPO entry, in this package's trpo.yml or else rl-zoo3's own (classic control,
#   Box2D, BipedalWalker, PyBullet, the v4 MuJoCo ids), has no entry here: python -m sb3_qprop.zoo train --algo qprop
#   gives it the `default` entry below overlaid with the keys QProp shares of TRPO's entry, at load time, and prints
#   where each key came from (see docs/zoo.md).
#
# At 300k steps, 3 seeds, TRPO's settings beat the paper's batch settings (1000 steps, GAE lambda 0.97, QProp's CG
# and value-function defaults) on Hopper, HalfCheetah and Walker2d v5 (docs/benchmarks/results.md, the
# qprop-trpo-settings rows; HalfCheetah's ran with target_kl 0.01, before it took TRPO's 0.04 here). VecNormalize
# (``normalize: true``) is safe for QProp: its replay buffer stores the original observations and rewards and
# normalises them when sampling. Use ``-optimize`` to run the paper's sweep (see docs/zoo.md).

# Any other environment with Box observation and action spaces: the paper's batch settings, n_steps 1000
# (n_envs 1, the smallest of the paper's batches), GAE lambda 0.97, and QProp's defaults for CG (10 steps,
# damping 1e-5) and the value function; overlaid with TRPO's settings where TRPO has an entry (see above).
default: &qprop-paper
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e6
  n_steps: 1000
  gamma: 0.99
  gae_lambda: 0.97
  policy_update: 'trpo'
  target_kl: 0.01
  eta_mode: 'optimal'
  qf_learning_rate: !!float 1e-3
  qf_batch_size: 64
  qf_updates_ratio: 1.0
  buffer_size: 1000000
  learning_starts: 10000
  tau: 0.001

# From TRPO's Pendulum-v1 entry (tuned)
Pendulum-v1:
  <<: *qprop-paper
  n_envs: 2
  n_timesteps: !!float 1e5
  n_steps: 1024
  gamma: 0.9
  n_value_updates: 15
  # QProp's own: critic training from the first 1000 transitions
  learning_starts: 1000

# === MuJoCo (the paper's locomotion benchmarks, here in their v5 versions) ===
# From TRPO's MuJoCo entries (hyperparams/trpo.yml: rl-zoo3's tuned Ant-v4 values, which its Hopper, Walker2d,
# HalfCheetah, Swimmer and Humanoid entries share)
Ant-v5: &mujoco-defaults
  <<: *qprop-paper
  normalize: true
  n_envs: 2
  n_timesteps: !!float 1e6
  batch_size: 128
  n_steps: 1024
  gamma: 0.99
  gae_lambda: 0.95
  cg_max_steps: 25
  cg_damping: 0.1
  n_value_updates: 20
  learning_rate: !!float 1e-3

HalfCheetah-v5:
  <<: *mujoco-defaults
  target_kl: 0.04

# Hopper-v5 is Q-Prop proper (nu = 0), as every entry. It held nu: 'auto' (Euclidean metric, nu on the mean
# network, the replay states' KL bounded) from a measurement in which the replay states included the current batch,
# counted twice by the rule. With that fixed, the rerun (docs/benchmarks/auto_nu.md, fourth round: 3 seeds, 300k
# steps, mean of the eval curve) gave Hopper 1995 +- 371 against 2099 +- 430 with nu = 0 and TRPO's 1953 +- 694:
# no gain left for a biased estimator. On Walker2d "auto" led (1425 +- 547 against 798 +- 67, 1.97 standard errors
# of the difference), on HalfCheetah it was level (1409 +- 517 against 1535 +- 808); neither clears the two standard
# errors this file asks of a biased option before it becomes an entry's default. Pass nu: 'auto' to try it.
Hopper-v5:
  <<: *mujoco-defaults

Walker2d-v5:
  <<: *mujoco-defaults

# gamma 0.9999 as TRPO's (and PPO's) entry. Measured (2 seeds, 100k steps): with gamma 0.99 QProp
# stalled at 45 where TRPO reached 234 on average; with 0.9999 the same runs reached 162 and 199 (the second
# fell back to 45 at its last evaluation).
Swimmer-v5:
  <<: *mujoco-defaults
  gamma: 0.9999

# The paper trained Humanoid for about 1e7 steps; 2e6 is rl-zoo3's TRPO budget for Humanoid
# (pass -n to train longer).
Humanoid-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e6

# trpo.yml gives Reacher and the inverted pendulums its MuJoCo defaults (rl-zoo3 has no TRPO entry for them),
# with their own budgets; so does this file.
Reacher-v5:
  <<: *mujoco-defaults

InvertedPendulum-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e5
  # QProp's own: critic training from the first 1000 transitions
  learning_starts: 1000

InvertedDoublePendulum-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 5e5
  learning_starts: 1000
