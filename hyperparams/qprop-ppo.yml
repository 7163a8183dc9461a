# Q-Prop with PPO's clipped update, for rl-zoo3: python -m sb3_qprop.zoo train --algo qprop-ppo --env <env id>
#
# For a comparison with PPO (python -m sb3_qprop.zoo train --algo ppo) on equal terms, every environment with a PPO
# entry (this package's hyperparams/ppo.yml, otherwise rl-zoo3's own ppo.yml) takes the `default` entry below
# overlaid with every key QProp shares of that PPO entry, at load time: the budget, VecNormalize, n_envs, n_steps,
# batch_size, n_epochs, learning_rate, clip_range, ent_coef, vf_coef, max_grad_norm, gamma, gae_lambda, target_kl,
# normalize_advantage and policy_kwargs (over the default's, so that a key it leaves out is at PPO's default). PPO's
# use_sde, sde_sample_freq (gSDE) and clip_range_vf have no QProp counterpart and are left out. The rule is
# sb3_qprop/zoo/fallback.py's (the one qprop.yml follows with TRPO's entries); the run prints where each key came from
# (see docs/zoo.md). This file thus has no per-environment entries.

# Any environment with Box observation and action spaces. tests/test_zoo.py checks the PPO values against the
# signature of SB3's PPO and the critic's against qprop.yml's default.
default:
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e6
  policy_update: 'ppo'
  # PPO's class defaults (SB3), for every key that QProp shares
  learning_rate: !!float 3e-4
  n_steps: 2048
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  normalize_advantage: true
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  target_kl: null
  # PPO's default networks (QProp's own default actor is the paper's 100-50-25)
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh)"
  # QProp-PPO's own (the defaults; docs/qprop.md, measured in docs/benchmarks/ppo_update.md): the analytic term
  # dropped where PPO clips the ratio term, and V_phi fitted after the PPO step rather than in its combined loss, for
  # n_value_updates epochs (left out: it follows n_epochs, the epochs PPO's loss gives V_phi; vf_coef is then unused)
  ppo_clip_analytic: true
  ppo_value_fit: 'separate'
  # QProp's control variate and critic, as in qprop.yml's default (the cross-fitted optimal eta; the paper's critic,
  # Appendix D)
  eta_mode: 'optimal'
  qf_learning_rate: !!float 1e-3
  qf_batch_size: 64
  qf_updates_ratio: 1.0
  buffer_size: 1000000
  learning_starts: 10000
  tau: 0.001
