import copy
import dataclasses
import inspect
import multiprocessing
import warnings
from collections import deque
from functools import partial
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer, RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, RolloutBufferSamples, Schedule
from stable_baselines3.common.utils import FloatSchedule, explained_variance, get_device, obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv
from torch import nn
from torch.nn import functional as F

from sb3_qprop.common.async_critic import check_device, check_main_module, check_shared_memory
from sb3_qprop.common.control_variate import (
    ETA_MODES,
    OPTIMAL_ETA_FOLDS,
    control_variate_stats,
    control_variate_weights,
    cross_fitted_eta,
    fold_index,
)
from sb3_qprop.common.critic_runner import (
    AsynchronousCritic,
    CriticRound,
    CriticRunner,
    RoundReport,
    SynchronousCritic,
    new_round_stats,
    run_round,
)
from sb3_qprop.common.critic_training import CriticSettings
from sb3_qprop.common.fast_critic import fused_update_problem, supports_fused_update
from sb3_qprop.common.fisher import gaussian_fisher_product
from sb3_qprop.common.interpolation import batched_conjugate_gradient
from sb3_qprop.common.nu import AUTO_NU_FISHER_STATES, NuRule, make_nu_rule
from sb3_qprop.common.policy_step import AdamStep, PolicyStep, PolicyStepProblem, PPOStep, TrustRegionStep
from sb3_qprop.common.surrogate import PolicyBatch, Surrogate
from sb3_qprop.common.utils import check_finite, evenly_spaced, flat_gradient, gradients, is_weight, user_stacklevel
from sb3_qprop.qprop.hyperparameters import check_batch_size, check_hyperparameters
from sb3_qprop.qprop.policies import MlpPolicy, QPropPolicy

SelfQProp = TypeVar("SelfQProp", bound="QProp")


class QProp(OnPolicyAlgorithm):
    """
    Q-Prop: sample-efficient policy gradient with an off-policy critic (Gu et al., ICLR 2017).

    Paper: https://arxiv.org/abs/1611.02247

    A GAE policy gradient whose variance is reduced by the first-order Taylor expansion of a DDPG-style
    critic Q_w as control variate (Eq. 9)::

        grad J = E[grad log pi(a|s) (A_hat - eta A_bar)] + E[eta grad_a Q_w(s, a)|_{a=mu(s)} grad mu(s)]
        A_bar  = grad_a Q_w(s, a)|_{a=mu(s)} . (a - mu(s))

    One iteration (Algorithm 1): collect ``n_steps * n_envs`` on-policy steps, add them to the replay buffer,
    take ``round(qf_updates_ratio * n_steps * n_envs)`` critic steps (Eq. 13), compute A_bar and eta with that
    same critic, take a trust-region, Adam or PPO step on the surrogate, then fit V_phi. The GAE advantages use the
    value function from before this iteration's fit, as SB3's TRPO and PPO do. Defaults follow the paper (Appendix D)
    and, where it is silent, the rllab code it ran (10 CG iterations, damping 1e-5, backtracking 0.8 for 15 steps).
    The documentation (docs/qprop.md) explains each option at length.

    :param policy: The policy model to use (``MlpPolicy``)
    :param env: The environment to learn from (if registered in Gym, can be str). Box action spaces only.
    :param learning_rate: Learning rate of the value function V_phi (Adam); can be a schedule
    :param n_steps: Steps per environment per iteration (batch size = ``n_steps * n_envs``; paper: 1000, 5000, 25000)
    :param batch_size: Minibatch size of the value function fit (and of PPO's epochs)
    :param n_value_updates: Epochs of value function fitting per iteration (``n_critic_updates`` in sb3-contrib TRPO);
        ``None``: 10, and with ``policy_update="ppo"`` ``n_epochs``, the epochs that SB3's PPO gives V_phi
    :param gamma: Discount factor
    :param gae_lambda: GAE lambda (paper: 0.97)
    :param eta_mode: The control variate: ``"conservative"`` (eta = 1[A_hat A_bar > 0], the paper's), ``"aggressive"``
        (sign(A_hat A_bar)), ``"standard"`` (1), ``"optimal"`` (a variance-optimal eta* in [0, 1], cross-fitted over
        folds of the batch, unbiased for any critic) or ``"none"`` (TRPO-GAE / VPG-GAE, for ablations). The adaptive
        variants choose eta from a sample-wise covariance that depends on the action, so they are not exactly unbiased.
    :param policy_update: ``"trpo"`` (natural gradient step to the KL bound with a line search), ``"adam"``
        (``policy_gradient_steps`` Adam steps) or ``"ppo"`` (PPO's clipped surrogate on A_hat - eta A_bar plus the
        analytic term, ``n_epochs`` of minibatches at ``learning_rate``; V_phi's fit: ``ppo_value_fit``)
    :param target_kl: KL bound of the trust region (paper: 0.01); for ``"adam"`` the steps stop beyond it, for
        ``"ppo"`` the epochs stop beyond 1.5 ``target_kl`` of approximate KL (``None``: no early stop, ``"ppo"`` only;
        SB3's PPO defaults to ``None``, QProp keeps 0.01 for every update: pass ``target_kl=None`` for PPO's default)
    :param cg_max_steps: Conjugate gradient iterations
    :param cg_damping: Damping added to the Fisher-vector product
    :param line_search_shrinking_factor: Step reduction per line-search iteration
    :param line_search_max_iter: Maximum line-search iterations
    :param policy_learning_rate: Adam learning rate of the actor for ``policy_update="adam"`` (paper: 1e-3, 1e-4)
    :param policy_gradient_steps: Adam steps on the surrogate per iteration for ``policy_update="adam"``
    :param n_epochs: For ``policy_update="ppo"``: epochs over the batch per iteration
    :param clip_range: For ``policy_update="ppo"``: the clipping parameter of the likelihood ratio; can be a schedule
    :param ent_coef: For ``policy_update="ppo"``: entropy coefficient of the loss
    :param vf_coef: For ``policy_update="ppo"`` with ``ppo_value_fit="combined"``: value-function coefficient of the loss
    :param max_grad_norm: For ``policy_update="ppo"``: the maximum norm of the loss's gradient (the actor's, and
        V_phi's with ``ppo_value_fit="combined"``)
    :param ppo_value_fit: For ``policy_update="ppo"``: ``"separate"`` (the default; measured in
        docs/benchmarks/ppo_update.md) leaves V_phi out of PPO's loss and fits it after the policy step, as the other
        updates do (``n_value_updates`` epochs of minibatches, at ``learning_rate``); ``"combined"`` fits it in PPO's
        loss (``vf_coef``, one gradient clipping with the actor's), as SB3's PPO: with ``eta_mode="none"`` and
        ``nu=0`` QProp is then SB3's PPO
    :param ppo_clip_analytic: For ``policy_update="ppo"``: drop the analytic term of each sample whose likelihood-ratio
        term PPO clips, so that the control variate's two halves stay on and off together across the epochs (the
        default; measured in docs/benchmarks/ppo_update.md). ``False`` keeps the analytic term of every sample in every
        epoch. The first minibatch's gradient (ratio 1) is Q-Prop's estimator either way
    :param normalize_advantage: Standardise the learning signal l = A_hat - eta A_bar
    :param analytic_scaling: With ``normalize_advantage``: ``"consistent"`` divides the analytic term by the same std
        (unbiased); ``"original"`` leaves it undivided, as the authors' code did (biased towards DDPG; Tucker et al., 2018)
    :param critic_order: ``"critic_first"`` (Algorithm 1): the critic trains on the batch first, then A_bar, eta and
        the analytic term all come from it; ``"original"``, the authors' code's order: A_bar and eta from the critic
        before the iteration's critic training, the analytic term from the critic after it (biased: the control
        variate cancels only when both terms come from one Q_w)
    :param qf_learning_rate: Adam learning rate of the critic Q_w (paper: 1e-3 or 1e-4)
    :param qf_batch_size: Minibatch size of the critic (paper: 64)
    :param qf_updates_ratio: Critic gradient steps per collected env step (paper: 0.1, 0.5, 1.0)
    :param buffer_size: Replay buffer size (paper: 1e6)
    :param learning_starts: Transitions in the replay buffer before the critic is trained; until then the control
        variate is off (rllab's ``min_pool_size``)
    :param tau: Polyak coefficient of the critic target, target <- (1 - tau) target + tau Q_w (paper: 0.001)
    :param target_policy_noise: TD3's target policy smoothing: std of the noise added to mu(s') in the critic's
        target, in half-ranges of the action space (TD3: 0.2); 0 (default, the paper) adds none
    :param target_noise_clip: the noise is clipped to +-``target_noise_clip`` half-ranges (TD3: 0.5)
    :param nu: Weight of the off-policy term (Appendix C, Eq. 17; IPG): the step follows ``(1 - nu) g_onpolicy + nu
        g_offpolicy``, the deterministic policy gradient on replay states. ``0`` (default) is Q-Prop; **any nu > 0 is
        biased**. ``"auto"`` picks nu each iteration by the expected cosine with the true gradient (still biased).
    :param off_policy_batch_size: Replay states per iteration for the off-policy term (used when nu != 0)
    :param off_policy_window: Draw the replay states from the ``off_policy_window`` most recent transitions only
        (closer to the current policy); ``None``: the whole buffer
    :param nu_horizon: For ``nu="auto"``: the iterations over which the bias of the off-policy term is assumed to
        add up while the noise of the on-policy term averages out; larger trusts the critic less
    :param nu_metric: For ``nu="auto"``: the inner product of that cosine, ``"euclidean"`` or ``"fisher"`` (the
        inverse Fisher's, ``policy_update="trpo"`` only); ``None`` (default): the policy step's own
    :param interpolate_log_std: ``True`` (Eq. 17 as written): nu also weighs the log-std's gradient, which the
        off-policy term lacks; ``False``: the log-std keeps its on-policy gradient at full weight
    :param replay_trust_region: With nu != 0 and ``policy_update="trpo"``: bound the step's KL on the replay states by
        ``target_kl`` too, not only on the batch states
    :param fused_critic: Train the critic through the fused trainer (the same updates as autograd, several times
        faster; the default critic with Adam only, with a warning and autograd where torch lacks what it needs)
    :param async_critic: Train the critic in a process of its own while the next batch is collected (Section 3.4),
        which lags Algorithm 1 by one iteration; the model must be on the CPU, and the replay buffer is kept in shared
        memory at its full size (see docs/qprop.md, "Training the critic while the next batch is collected")
    :param async_critic_start_method: How the critic process starts: ``"spawn"`` (default; a script must train under
        ``if __name__ == "__main__":``), ``"forkserver"`` or ``"fork"``
    :param replay_buffer_class: Replay buffer class (``ReplayBuffer`` or a subclass; with SB3's ``NStepReplayBuffer``
        the critic learns from n-step returns, its ``gamma`` the model's)
    :param replay_buffer_kwargs: Keyword arguments for the replay buffer
    :param rollout_buffer_class: Rollout buffer class to use. If ``None``, it will be automatically selected.
    :param rollout_buffer_kwargs: Keyword arguments to pass to the rollout buffer on creation
    :param stats_window_size: Window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: Arguments of the policy, e.g. ``net_arch``, ``qf_net_arch``, ``qf_action_layer``,
        ``n_critics`` (2 for TD3's clipped double-Q)
    :param verbose: the verbosity level: 0 no output, 1 info, 2 debug
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: QPropPolicy
    replay_buffer: ReplayBuffer | None

    def __init__(
        self,
        policy: str | type[QPropPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        n_steps: int = 5000,
        batch_size: int = 128,
        n_value_updates: int | None = None,
        gamma: float = 0.99,
        gae_lambda: float = 0.97,
        eta_mode: str = "conservative",
        policy_update: str = "trpo",
        target_kl: float | None = 0.01,
        cg_max_steps: int = 10,
        cg_damping: float = 1e-5,
        line_search_shrinking_factor: float = 0.8,
        line_search_max_iter: int = 15,
        policy_learning_rate: float = 1e-3,
        policy_gradient_steps: int = 1,
        n_epochs: int = 10,
        clip_range: float | Schedule = 0.2,
        ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        ppo_value_fit: str = "separate",
        ppo_clip_analytic: bool = True,
        normalize_advantage: bool = True,
        analytic_scaling: str = "consistent",
        critic_order: str = "critic_first",
        qf_learning_rate: float = 1e-3,
        qf_batch_size: int = 64,
        qf_updates_ratio: float = 1.0,
        buffer_size: int = 1_000_000,
        learning_starts: int = 10_000,
        tau: float = 0.001,
        target_policy_noise: float = 0.0,
        target_noise_clip: float = 0.5,
        nu: float | str = 0.0,
        off_policy_batch_size: int = 4096,
        off_policy_window: int | None = None,
        nu_horizon: float = 10.0,
        nu_metric: str | None = None,
        interpolate_log_std: bool = True,
        replay_trust_region: bool = False,
        fused_critic: bool = True,
        async_critic: bool = False,
        async_critic_start_method: str = "spawn",
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        rollout_buffer_class: type[RolloutBuffer] | None = None,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        # QProp's hyperparameters, checked by check_hyperparameters() before the env or any network is built.
        # n_steps, gamma and gae_lambda are checked too; OnPolicyAlgorithm sets them again to the same values.
        self.n_steps = n_steps
        self.batch_size = batch_size
        # None: the epochs of V_phi's fit in the algorithm the update comes from (sb3-contrib TRPO's 10, SB3 PPO's n_epochs)
        self.n_value_updates = (n_epochs if policy_update == "ppo" else 10) if n_value_updates is None else n_value_updates
        self.gamma = gamma
        self.gae_lambda = gae_lambda
        self.eta_mode = eta_mode
        self.policy_update = policy_update
        self.target_kl = target_kl
        self.cg_max_steps = cg_max_steps
        self.cg_damping = cg_damping
        self.line_search_shrinking_factor = line_search_shrinking_factor
        self.line_search_max_iter = line_search_max_iter
        self.policy_learning_rate = policy_learning_rate
        self.policy_gradient_steps = policy_gradient_steps
        self.n_epochs = n_epochs
        self.clip_range = clip_range
        self.ent_coef = ent_coef
        self.vf_coef = vf_coef
        self.max_grad_norm = max_grad_norm
        self.ppo_value_fit = ppo_value_fit
        self.ppo_clip_analytic = ppo_clip_analytic
        self.normalize_advantage = normalize_advantage
        self.analytic_scaling = analytic_scaling
        self.critic_order = critic_order
        self.qf_learning_rate = qf_learning_rate
        self.qf_batch_size = qf_batch_size
        self.qf_updates_ratio = qf_updates_ratio
        self.buffer_size = buffer_size
        self.learning_starts = learning_starts
        self.tau = tau
        self.target_policy_noise = target_policy_noise
        self.target_noise_clip = target_noise_clip
        self.nu = nu
        self.off_policy_batch_size = off_policy_batch_size
        self.off_policy_window = off_policy_window
        self.nu_horizon = nu_horizon
        self.nu_metric = nu_metric
        self.interpolate_log_std = interpolate_log_std
        self.replay_trust_region = replay_trust_region
        self.fused_critic = fused_critic
        self.async_critic = async_critic
        self.async_critic_start_method = async_critic_start_method
        self.replay_buffer_class = replay_buffer_class
        self.replay_buffer_kwargs = replay_buffer_kwargs or {}
        check_hyperparameters(self)
        if async_critic:
            check_device(get_device(device), requested=device)  # and in learn(): load() restores device="auto"
        self._check_policy_class(policy)
        env = maybe_make_env(env, verbose)
        if env is not None:
            _check_spaces(env.observation_space, env.action_space)

        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            n_steps=n_steps,
            gamma=gamma,
            gae_lambda=gae_lambda,
            ent_coef=ent_coef,  # these three: PPO's loss (policy_update="ppo"); the other updates fit V_phi on its own
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            use_sde=False,
            sde_sample_freq=-1,
            rollout_buffer_class=rollout_buffer_class,
            rollout_buffer_kwargs=rollout_buffer_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            device=device,
            seed=seed,
            _init_setup_model=False,
            supported_action_spaces=(spaces.Box,),
        )
        self._nu_rule: NuRule | None = None  # how nu was chosen last (with nu="auto", its running moments)
        self._last_nu = 0.0  # the nu of the last iteration
        self._estimate_replay_observations: th.Tensor | None = None  # the replay states of estimate_policy_gradient
        self.replay_buffer = None
        self._n_qf_updates = 0
        self._fused_critic_works: bool | None = None  # checked at the first critic round (see _use_fused_critic)
        #: the critic rounds so far, and their seconds (``new_round_stats``): for timing a run; not saved
        self.critic_round_stats = new_round_stats()
        # where the critic trains: in this process, or (inside learn() with async_critic) in its own
        self._critic_runner: CriticRunner = SynchronousCritic(self.critic_round_stats)
        if self.env is not None:
            check_batch_size(self, self.env.num_envs)

        if _init_setup_model:
            self._setup_model()

    def _check_policy_class(self, policy: str | type[BasePolicy]) -> None:
        """Raise a TypeError unless ``policy`` is (or names) a ``QPropPolicy``: Q-Prop needs its critic ``qf``."""
        policy_class = self._get_policy_from_name(policy) if isinstance(policy, str) else policy
        if not (isinstance(policy_class, type) and issubclass(policy_class, QPropPolicy)):
            raise TypeError(
                f"QProp needs a QPropPolicy (or a subclass of it), got {policy_class!r}: the policy must also hold "
                "the off-policy critic qf and its target. Subclass sb3_qprop.QPropPolicy instead of ActorCriticPolicy."
            )

    def _setup_model(self) -> None:
        super()._setup_model()
        # Fused Adam: one kernel per step instead of a Python loop over parameters (much faster for small nets).
        qf_params = [param for qf in self.policy.q_networks() for param in qf.parameters()]
        self.qf_optimizer = th.optim.Adam(qf_params, lr=self.qf_learning_rate, fused=True)
        actor_params = [param for _, param in self.policy.actor_named_parameters()]
        if self.policy_update == "ppo":
            # PPO's one Adam over actor and V_phi, at learning_rate (its schedule), as two: Adam is per parameter
            self.actor_optimizer = self.policy.optimizer_class(  # type: ignore[call-arg]
                actor_params, lr=self.lr_schedule(1), **self.policy.optimizer_kwargs
            )
            self.clip_range = FloatSchedule(self.clip_range)
        else:
            self.actor_optimizer = th.optim.Adam(actor_params, lr=self.policy_learning_rate, fused=True)
        # The replay buffer is allocated when learning starts (``_setup_learn``), so that loading a
        # model to evaluate it does not allocate ``buffer_size`` transitions.

    def _make_replay_buffer(self) -> None:
        replay_buffer_class = self.replay_buffer_class or ReplayBuffer
        replay_buffer_kwargs = {"handle_timeout_termination": True, **self.replay_buffer_kwargs}
        if "gamma" in inspect.signature(replay_buffer_class).parameters:
            # an n-step buffer (SB3's NStepReplayBuffer) discounts its returns with the model's gamma
            replay_buffer_kwargs.setdefault("gamma", self.gamma)
        self.replay_buffer = replay_buffer_class(
            self.buffer_size,
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,
            device=self.device,
            n_envs=self.n_envs,
            **replay_buffer_kwargs,
        )

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if self.replay_buffer is None:
            self._make_replay_buffer()
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    # Replay buffer persistence is the same as SB3's off-policy algorithms'.
    save_replay_buffer = OffPolicyAlgorithm.save_replay_buffer
    load_replay_buffer = OffPolicyAlgorithm.load_replay_buffer

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer,
        n_rollout_steps: int,
        store_transitions: bool = True,
    ) -> bool:
        """
        SB3's ``collect_rollouts``, which also stores every transition in the replay buffer.

        The replay buffer receives what the critic's TD target needs (README, "What differs from the original code,
        and why", items 3 to 5): the unclipped sampled action (as in the rollout buffer, so that E[a - mu(s)] = 0),
        the raw reward (before SB3 adds gamma * V(terminal_obs) on truncation, and before VecNormalize), the
        original observations, the true next observation on episode end, and a done flag that is false on
        time-limit truncation.

        :param store_transitions: add the transitions to the replay buffer (False for ``estimate_policy_gradient``)
        """
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)

        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()

        while n_steps < n_rollout_steps:
            with th.no_grad():
                obs_tensor = obs_as_tensor(self._last_obs, self.device)  # type: ignore[arg-type]
                actions, values, log_probs = self.policy(obs_tensor)
            actions = actions.cpu().numpy()
            # Clip only what the env sees: the buffers keep the sampled action.
            clipped_actions = np.clip(actions, self.action_space.low, self.action_space.high)  # type: ignore[union-attr]

            new_obs, rewards, dones, infos = env.step(clipped_actions)
            check_finite(new_obs, "observations", self.num_timesteps)
            check_finite(rewards, "rewards", self.num_timesteps)

            self.num_timesteps += env.num_envs

            callback.update_locals(locals())
            if not callback.on_step():
                self._record_critic_round(self._critic_runner.finish(), log=False)  # learn()'s last round ends first
                return False

            self._update_info_buffer(infos, dones)
            n_steps += 1
            raw_rewards = rewards.copy()

            # Handle timeout by bootstrapping with value function (SB3 GH#633); on-policy buffer only.
            for idx, done in enumerate(dones):
                if (
                    done
                    and infos[idx].get("terminal_observation") is not None
                    and infos[idx].get("TimeLimit.truncated", False)
                ):
                    terminal_obs = self.policy.obs_to_tensor(infos[idx]["terminal_observation"])[0]
                    with th.no_grad():
                        terminal_value = self.policy.predict_values(terminal_obs)[0]  # type: ignore[arg-type]
                    rewards[idx] += self.gamma * terminal_value

            rollout_buffer.add(
                self._last_obs,  # type: ignore[arg-type]
                actions,
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                values,
                log_probs,
            )
            if store_transitions:
                assert self.replay_buffer is not None
                # async_critic: held back while the critic process reads the replay buffer, added by train()
                replay_buffer = self._critic_runner.transitions_buffer(self.replay_buffer)
                # Stores original obs/reward (VecNormalize), terminal observations and timeouts; updates _last_obs.
                OffPolicyAlgorithm._store_transition(
                    self,  # type: ignore[arg-type]
                    replay_buffer,  # type: ignore[arg-type]
                    actions,
                    new_obs,  # type: ignore[arg-type]
                    raw_rewards,
                    dones,
                    infos,
                )
            else:
                self._last_obs = new_obs  # type: ignore[assignment]
                if self._vec_normalize_env is not None:
                    self._last_original_obs = self._vec_normalize_env.get_original_obs()
            self._last_episode_starts = dones

        with th.no_grad():
            values = self.policy.predict_values(obs_as_tensor(new_obs, self.device))  # type: ignore[arg-type]

        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # ------------------------------------------------------------------ 1. the critic Q_w (Eq. 13)

    @property
    def n_qf_updates(self) -> int:
        """The critic's gradient steps so far (until the first, the control variate is off)."""
        return self._n_qf_updates

    def train_critic(self, gradient_steps: int) -> tuple[float, float]:
        """
        A round of critic training (Eq. 13) in this process: ``gradient_steps`` steps on minibatches of
        ``qf_batch_size`` from the replay buffer (drawn with numpy's global generator), through the fused trainer
        where it works (``fused_critic``). ``train()`` runs one each iteration; this runs one more, e.g. to fit the
        critic to a loaded replay buffer.

        If the loss or the parameters are not finite at the end of the round, it raises a ValueError and leaves the
        critic, its target and its optimizer as they were before the round.

        :param gradient_steps: the critic's gradient steps
        :return: mean critic loss over the steps, and mean Q_w(s, a) over the last chunk after training
        """
        if self.replay_buffer is None:
            raise ValueError("train_critic needs a replay buffer: train the model first (or load a replay buffer)")
        loss, q_mean = run_round(self._critic_round(gradient_steps))
        self._n_qf_updates += gradient_steps
        return loss, q_mean

    def _due_critic_round(self) -> CriticRound | None:
        """
        :return: this iteration's critic round, ``round(qf_updates_ratio * n_steps * n_envs)`` steps, once the replay
            buffer holds ``learning_starts`` transitions (and a minibatch); None before, or with no steps
        """
        assert self.replay_buffer is not None
        gradient_steps = round(self.qf_updates_ratio * self.n_steps * self.n_envs)
        filled = self.replay_buffer.size() * self.n_envs >= max(self.learning_starts, self.qf_batch_size)
        return self._critic_round(gradient_steps) if gradient_steps > 0 and filled else None

    def _critic_round(self, gradient_steps: int) -> CriticRound:
        """
        :param gradient_steps: the round's steps
        :return: a critic round of the model's critic, on its replay buffer as it is now
        """
        assert self.replay_buffer is not None
        return CriticRound(
            self.policy,
            self.qf_optimizer,
            self.replay_buffer,
            self._vec_normalize_env,
            self.critic_settings(),
            self._use_fused_critic(),
            gradient_steps,
            self.num_timesteps,
        )

    def critic_settings(self) -> CriticSettings:
        """:return: the critic's hyperparameters, as a round of critic training takes them (e.g. in a ``CriticProcess``)"""
        return CriticSettings(
            batch_size=self.qf_batch_size,
            gamma=self.gamma,
            tau=self.tau,
            target_policy_noise=self.target_policy_noise,
            target_noise_clip=self.target_noise_clip,
            action_low=np.asarray(self.action_space.low),  # type: ignore[union-attr]
            action_high=np.asarray(self.action_space.high),  # type: ignore[union-attr]
        )

    def _record_critic_round(self, report: RoundReport | None, log: bool) -> None:
        """
        Count the steps of a critic round that ended and record what it reports.

        :param report: the round's report (None: no round ended)
        :param log: record its values in the logger (its loss, mean Q and, from the critic process, its timings)
        """
        if report is None:
            return
        self._n_qf_updates += report.steps
        if log:
            for key, value in report.logs.items():
                self.logger.record(key, value)

    def _use_fused_critic(self) -> bool:
        """
        Whether the critic trains through :class:`FusedCriticTrainer`: ``fused_critic``, a critic and optimizer it
        supports, and private torch operations that agree with autograd. The last is checked once per model
        (:func:`fused_update_problem`); where it fails, one warning says so and the critic trains with autograd.
        """
        if not (self.fused_critic and supports_fused_update(self.policy.q_networks(), self.qf_optimizer)):
            return False
        if self._fused_critic_works is None:
            problem = fused_update_problem(self.policy.qf, self.policy.qf_target, self.qf_optimizer, self.tau)
            self._fused_critic_works = problem is None
            if problem is not None:
                warnings.warn(
                    f"QProp: the fused critic update does not work with torch {th.__version__} ({problem}); the critic "
                    "is trained with autograd instead (the same updates, slower). Pass fused_critic=False to silence this.",
                    stacklevel=user_stacklevel(),
                )
        return self._fused_critic_works

    # ------------------------------------------------------------------ 2. the control variate (Eq. 7-9) and nu (Eq. 17)

    def _policy_batch(self, rollout_data: RolloutBufferSamples, eta_mode: str, critic: nn.Module | None = None) -> PolicyBatch:
        """
        The batch with A_bar (Eq. 8) from the current critic and eta (Section 3.2; for ``"optimal"`` cross-fitted over
        ``OPTIMAL_ETA_FOLDS`` contiguous folds of the batch, which must then be in time order, :meth:`_time_ordered`).

        :param rollout_data: the batch from the rollout buffer
        :param eta_mode: the control variate (``"none"``: A_bar = 0 and eta = 0)
        :param critic: the critic of A_bar (default: the current one, ``policy.qf``)
        """
        observations, actions, advantages = rollout_data.observations, rollout_data.actions, rollout_data.advantages
        no_critic = eta_mode == "none"
        taylor_adv = th.zeros_like(advantages) if no_critic else self.policy.taylor_advantage(observations, actions, critic)
        if eta_mode == "optimal":
            eta = cross_fitted_eta(advantages, taylor_adv, OPTIMAL_ETA_FOLDS).per_sample
        else:
            eta = control_variate_weights(advantages, taylor_adv, eta_mode)
        return PolicyBatch(observations, actions, rollout_data.old_log_prob, advantages, rollout_data.returns, taylor_adv, eta)

    def _time_ordered(self) -> RolloutBufferSamples:
        """
        The whole batch in the rollout buffer's env-major order (after ``get()``), in which contiguous slices are time
        segments of one env: the segments of nu="auto" and the folds of eta_mode="optimal".
        """
        return self.rollout_buffer._get_samples(np.arange(self.rollout_buffer.buffer_size * self.n_envs))

    def sample_replay_observations(self, exclude_rows: int = 0) -> th.Tensor | None:
        """
        ``off_policy_batch_size`` states from the replay buffer, normalised with the current VecNormalize statistics:
        from the whole buffer, or from its ``off_policy_window`` most recent transitions, in either case before the
        ``exclude_rows`` most recent rows (of ``n_envs`` transitions each).

        ``train()`` excludes the current batch (its ``n_steps`` rows): its states are those of the on-policy term,
        whose analytic part is the same function of the state as the off-policy term's, so with them in both, the
        cross moment B of nu="auto" would count the batch twice and overstate how well the critic agrees with it.

        :param exclude_rows: the most recent rows to leave out
        :return: the states, or None where the buffer holds no row before the excluded ones
        """
        assert self.replay_buffer is not None
        buffer, env = self.replay_buffer, self._vec_normalize_env
        rows = buffer.size() - exclude_rows
        if self.off_policy_window is not None:
            rows = min(rows, max(1, self.off_policy_window // self.n_envs))
        if rows <= 0:
            return None
        steps_back = exclude_rows + np.random.randint(0, rows, size=self.off_policy_batch_size)
        indices = (buffer.pos - 1 - steps_back) % buffer.buffer_size
        return buffer._get_samples(indices, env=env).observations.float()

    def _choose_nu(
        self, rule: NuRule, surrogate: Surrogate, replay_observations: th.Tensor, actor_params: list[nn.Parameter]
    ) -> float:
        """
        The nu of this iteration, by ``rule`` (:mod:`sb3_qprop.common.nu`), from the gradients of the on-policy
        surrogate on the rule's time segments of the batch (which is then in time order) and of the off-policy objective
        on as many groups of the replay states. With ``interpolate_log_std=False`` the log-std's coordinates are left
        out of both. The Fisher metric's F is that of the trust-region step, estimated on ``AUTO_NU_FISHER_STATES``
        evenly spaced states of each set whose KL the step bounds (the batch, and the replay states with
        ``replay_trust_region``).

        :param rule: the nu rule of this iteration
        :param surrogate: the surrogate of the batch (its on-policy part, with nu = 0)
        :param replay_observations: the replay states of this iteration
        :param actor_params: the actor's parameters (the gradients' coordinates)
        :return: nu
        """
        # the coordinates that nu weighs: all of the actor's, or without the log-std (interpolate_log_std=False)
        weighed = th.cat(
            [
                th.full((param.numel(),), self.interpolate_log_std or param is not self.policy.log_std, device=param.device)
                for param in actor_params
            ]
        )
        on_policy, off_policy = [], []
        segments = th.arange(len(surrogate.signal), device=surrogate.signal.device).tensor_split(rule.n_segments)
        for segment, replay_group in zip(segments, replay_observations.tensor_split(rule.n_segments), strict=True):
            objective, _ = surrogate.on_policy_part(segment)()
            on_policy.append(flat_gradient(objective, actor_params) * weighed)
            off_policy.append(flat_gradient(surrogate.off_policy_part(replay_group), actor_params) * weighed)

        def dual(vectors: th.Tensor) -> th.Tensor:
            # F^-1 v by CG; the Fisher of a Gaussian policy is block-diagonal in (mu, log sigma), so F^-1 maps the mean
            # network's coordinates to themselves and a masked-out log-std stays 0
            state_sets = [surrogate.observations] + ([replay_observations] if self.replay_trust_region else [])
            subsets = [states[evenly_spaced(len(states), AUTO_NU_FISHER_STATES)] for states in state_sets]
            product = gaussian_fisher_product(self.policy, self.policy.actor_named_parameters(), subsets, self.cg_damping)
            return batched_conjugate_gradient(product, vectors, self.cg_max_steps) * weighed

        return rule(th.stack(on_policy), th.stack(off_policy), dual, self.logger)

    def _batch_and_surrogate(self, eta_mode: str, batch_critic: nn.Module | None = None) -> tuple[PolicyBatch, Surrogate]:
        """
        The batch of this iteration with its control variate, and the surrogate on it: with the off-policy term (Eq. 17)
        once the critic is trained and the nu rule draws replay states, from the batches before this one. Chooses this
        iteration's nu (``_last_nu``) by the rule of the hyperparameters as they are now (``_nu_rule``).

        :param eta_mode: the control variate of this iteration (``"none"`` until the critic has trained)
        :param batch_critic: the critic of A_bar and eta (default: the current one, also the analytic term's)
        :return: the batch, and the surrogate with its nu and replay states
        """
        # the nu rule of the hyperparameters as they are now (nu="auto" continues its running moments);
        # nu_metric=None: the metric of the policy step (the Fisher's for the trust region)
        metric = self.nu_metric or ("fisher" if self.policy_update == "trpo" else "euclidean")
        rule = self._nu_rule = make_nu_rule(self.nu, self.nu_horizon, metric, previous=self._nu_rule)
        rollout_data = next(self.rollout_buffer.get(batch_size=None))
        critic_trained = self._n_qf_updates > 0
        if eta_mode == "optimal" or (rule.n_segments > 1 and critic_trained):
            rollout_data = self._time_ordered()  # the folds and segments are then time segments
        batch = self._policy_batch(rollout_data, eta_mode, batch_critic)
        surrogate = Surrogate.of_batch(
            self.policy,
            batch,
            self.normalize_advantage,
            self.analytic_scaling == "consistent",
            interpolate_log_std=self.interpolate_log_std,
        )
        replay_observations = None
        if rule.draws_replay_states and critic_trained:
            # states of the batches before this one (None while the buffer holds this batch only)
            replay_observations = self.sample_replay_observations(exclude_rows=self.n_steps)
        nu = 0.0
        if replay_observations is not None:
            actor_params = [param for _, param in self.policy.actor_named_parameters()]
            nu = self._choose_nu(rule, surrogate, replay_observations, actor_params)
        self._last_nu = nu
        return batch, dataclasses.replace(surrogate, nu=nu, replay_observations=replay_observations)

    # ------------------------------------------------------------------ 3. the policy step, 4. the value function

    def _policy_step(self) -> PolicyStep:
        """:return: the policy step of this iteration (``policy_update``), with the hyperparameters as they are now"""
        # target_kl is None with "ppo" only (check_hyperparameters)
        if self.policy_update == "trpo":
            return TrustRegionStep(
                self.target_kl,  # type: ignore[arg-type]
                self.cg_max_steps,
                self.cg_damping,
                self.line_search_shrinking_factor,
                self.line_search_max_iter,
                self.replay_trust_region,
            )
        if self.policy_update == "adam":
            return AdamStep(self.actor_optimizer, self.policy_gradient_steps, self.target_kl)  # type: ignore[arg-type]
        return PPOStep(
            self.actor_optimizer,
            self.policy.optimizer,
            self.n_epochs,
            self.batch_size,
            # a schedule (FloatSchedule since _setup_model), or a float set on the model since
            self.clip_range(self._current_progress_remaining) if callable(self.clip_range) else float(self.clip_range),
            self.ent_coef,
            self.vf_coef,
            self.max_grad_norm,
            self.target_kl,
            self.normalize_advantage,
            self.analytic_scaling == "consistent",
            fit_value_function=self.ppo_value_fit == "combined",
            verbose=self.verbose,
            clip_analytic=self.ppo_clip_analytic,
        )

    def _fit_value_function(self) -> list[float]:
        """V_phi on the batch's returns (as sb3-contrib TRPO), ``n_value_updates`` epochs; :return: the minibatch losses"""
        value_losses = []
        for _ in range(self.n_value_updates):
            for batch in self.rollout_buffer.get(self.batch_size):
                value_loss = F.mse_loss(batch.returns, self.policy.predict_values(batch.observations).flatten())
                self.policy.optimizer.zero_grad()
                value_loss.backward()
                self.policy.optimizer.step()
                value_losses.append(value_loss.item())
        return value_losses

    def train(self) -> None:
        """
        One Q-Prop iteration on the collected batch (Algorithm 1): critic, control variate, policy step, value function.

        The critic and policy steps see the policy in eval mode, the mode it acted in (``collect_rollouts``): with
        dropout or batch norm in the actor, mu(s') of the TD target, A_bar and the surrogate are then deterministic
        functions of the parameters, the ratio is 1 at theta_old and the KL bound holds for the policy that acts.
        The separate value fit runs in train mode; it also updates the running statistics of a shared features
        extractor. PPO's combined loss (``ppo_value_fit="combined"``) fits V_phi inside the policy step, in eval mode.

        With ``async_critic`` (inside ``learn()``), step 1 adopts the critic round that ran in the critic process while
        this batch was collected, then adds the batch to the replay buffer; the next round starts right after the
        policy step, on the buffer with this batch and with the updated actor.
        """
        assert self.replay_buffer is not None
        check_hyperparameters(self)  # as they are now (a script may have changed one): before anything changes
        self.policy.set_training_mode(False)
        policy_step = self._policy_step()
        self._update_learning_rate([self.policy.optimizer, *policy_step.scheduled_optimizers])

        # 1. The critic first, so that A_bar and the analytic term come from the same Q_w (docs: "What differs...");
        # with critic_order="original", A_bar and eta come from the critic as it was before this round.
        original_order = self.critic_order == "original"
        batch_critic = copy.deepcopy(self.policy.qf) if original_order else None
        critic_trained_before = self._n_qf_updates > 0
        report = self._critic_runner.before_policy_step(self.replay_buffer, self._due_critic_round)
        self._record_critic_round(report, log=True)

        # 2. The control variate on the batch, and nu.
        critic_trained = critic_trained_before if original_order else self._n_qf_updates > 0
        eta_mode = self.eta_mode if critic_trained else "none"  # off until the critic (of A_bar) has trained
        batch, surrogate = self._batch_and_surrogate(eta_mode, batch_critic)

        # 3. The policy step on the surrogate.
        replay_observations = surrogate.replay_observations
        with th.no_grad():
            old_distribution = copy.copy(self.policy.get_distribution(batch.observations))
            old_replay_distribution = None
            if replay_observations is not None:
                old_replay_distribution = copy.copy(self.policy.get_distribution(replay_observations))
        actor_params = [param for _, param in self.policy.actor_named_parameters()]
        problem = PolicyStepProblem(
            self.policy, actor_params, batch, surrogate, old_distribution, old_replay_distribution, self.num_timesteps
        )
        kl_div = policy_step(problem, self.logger)
        kl_replay = None
        if old_replay_distribution is not None:
            with th.no_grad():
                new_replay_distribution = self.policy.get_distribution(replay_observations)  # type: ignore[arg-type]
                kl_replay = kl_divergence(new_replay_distribution, old_replay_distribution).mean().item()
        self._critic_runner.after_policy_step(self._due_critic_round)  # a round in the critic process starts here

        # 4. The value function V_phi, in train mode (PPO's step has fitted it in its loss).
        self.policy.set_training_mode(True)
        value_losses = None if policy_step.fits_value_function else self._fit_value_function()
        if self.num_timesteps >= self._total_timesteps:
            self._record_critic_round(self._critic_runner.finish(), log=False)  # learn()'s last round ends before it returns

        self._n_updates += 1
        self._log_iteration(batch, eta_mode, kl_div, kl_replay, value_losses)

    def _log_iteration(
        self,
        batch: PolicyBatch,
        eta_mode: str,
        kl_div: float,
        kl_replay: float | None,
        value_losses: list[float] | None,
    ) -> None:
        """
        Record the iteration's diagnostics: the control variate's (Eq. 11), nu's, the step's KLs, V_phi's.

        :param batch: the batch, with A_hat, A_bar and eta
        :param eta_mode: the control variate of the iteration
        :param kl_div: the step's KL on the batch states
        :param kl_replay: the step's KL on the replay states (None without them)
        :param value_losses: V_phi's minibatch losses (None where the policy step fitted V_phi)
        """
        stats = control_variate_stats(batch.advantages, batch.taylor_advantages, batch.eta)
        if eta_mode == "optimal":
            eta = batch.eta
            folds = fold_index(len(eta), OPTIMAL_ETA_FOLDS, eta.device)
            per_fold = eta.new_zeros(OPTIMAL_ETA_FOLDS).index_add(0, folds, eta) / th.bincount(folds)
            self.logger.record("train/eta_optimal_mean", per_fold.mean().item())
            self.logger.record("train/eta_optimal_std", per_fold.std().item())
        self.logger.record("train/eta_active_fraction", stats.active_fraction)
        self.logger.record("train/corr_adv_taylor", stats.correlation)
        self.logger.record("train/cv_variance_ratio", stats.variance_ratio)
        self.logger.record("train/nu", self._last_nu)
        if kl_replay is not None:
            self.logger.record("train/kl_divergence_replay", kl_replay)
        self.logger.record("train/kl_divergence", kl_div)
        if value_losses is not None:
            self.logger.record("train/value_loss", float(np.mean(value_losses)) if value_losses else 0.0)
        self.logger.record(
            "train/explained_variance",
            explained_variance(self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten()),
        )
        self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_qf_updates", self._n_qf_updates, exclude="tensorboard")
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    # ------------------------------------------------------------------ the estimator alone, for measurements

    def estimate_policy_gradient(
        self, eta_mode: str | None = None, new_batch: bool = True, nu: float | None = None
    ) -> dict[str, th.Tensor]:
        """
        Collect one fresh on-policy batch (``n_steps`` per env) with the current policy and return the Q-Prop
        gradient estimate (ascent direction) of the surrogate at the current parameters, using the current
        critic and value function (whatever their training), with this model's ``normalize_advantage`` and
        ``analytic_scaling``.

        Nothing is trained and no parameter changes; the batch is not added to the replay buffer, callbacks
        are not called, ``num_timesteps`` is restored, the batch's episodes are left out of the training statistics
        (``ep_info_buffer``, ``ep_success_buffer``) and VecNormalize statistics are frozen meanwhile.
        Only the environments advance.

        :param eta_mode: the estimator (``"standard"``, ``"conservative"``, ``"aggressive"``, ``"optimal"`` or
            ``"none"``); default: the model's ``eta_mode``
        :param new_batch: collect a fresh batch; ``False`` reuses the batch of the previous call (and its replay
            states), so that several estimators can be compared on the same data
        :param nu: weight of the off-policy term (Eq. 17) on ``off_policy_batch_size`` fresh replay states;
            default: the model's ``nu`` (for ``"auto"``, the nu of the last training iteration)
        :return: gradient per actor parameter, keyed by the names of ``model.policy.named_parameters()``
        """
        eta_mode = self.eta_mode if eta_mode is None else eta_mode
        if eta_mode not in ETA_MODES:
            raise ValueError(f"Unknown eta_mode {eta_mode!r}, expected one of {ETA_MODES}")
        if nu is None:
            nu = self._last_nu if self.nu == "auto" else float(self.nu)
        if not is_weight(nu):
            raise ValueError(f"nu must be a float in [0, 1], got {nu!r}")
        if nu > 0 and (self.replay_buffer is None or self.replay_buffer.size() == 0):
            raise ValueError("nu > 0 needs replay states: train the model first (or load a replay buffer)")
        if not new_batch:
            if not self.rollout_buffer.full:
                raise ValueError("new_batch=False needs a batch from a previous call (or training iteration)")
            return self._batch_policy_gradient(eta_mode, nu)
        if self.env is None:
            raise ValueError("estimate_policy_gradient needs an environment: pass env to the model or call set_env()")
        if self._last_obs is None:
            self._last_obs = self.env.reset()  # type: ignore[assignment]
            self._last_episode_starts = np.ones((self.env.num_envs,), dtype=bool)
            if self._vec_normalize_env is not None:
                self._last_original_obs = self._vec_normalize_env.get_original_obs()
        num_timesteps = self.num_timesteps
        # the batch's episodes go to throwaway buffers, so that rollout/ep_rew_mean counts training episodes only
        episode_buffers = self.ep_info_buffer, self.ep_success_buffer
        self.ep_info_buffer = deque(maxlen=self._stats_window_size)
        self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        normalize_training = None
        if self._vec_normalize_env is not None:
            normalize_training, self._vec_normalize_env.training = self._vec_normalize_env.training, False
        try:
            callback = CallbackList([])
            callback.init_callback(self)
            self.collect_rollouts(self.env, callback, self.rollout_buffer, self.n_steps, store_transitions=False)
        finally:
            self.num_timesteps = num_timesteps
            self.ep_info_buffer, self.ep_success_buffer = episode_buffers
            if self._vec_normalize_env is not None:
                self._vec_normalize_env.training = normalize_training  # type: ignore[assignment]
        self._estimate_replay_observations = self.sample_replay_observations() if nu > 0 else None
        return self._batch_policy_gradient(eta_mode, nu)

    def _batch_policy_gradient(self, eta_mode: str, nu: float = 0.0) -> dict[str, th.Tensor]:
        """:return: the gradient of the surrogate at the current parameters on the batch in the rollout buffer"""
        self.policy.set_training_mode(False)  # as in train()'s policy step
        replay_observations = None
        if nu > 0:
            replay_observations = self._estimate_replay_observations
            if replay_observations is None:
                replay_observations = self._estimate_replay_observations = self.sample_replay_observations()
        rollout_data = next(self.rollout_buffer.get(batch_size=None))
        if eta_mode == "optimal":
            rollout_data = self._time_ordered()
        surrogate = Surrogate.of_batch(
            self.policy,
            self._policy_batch(rollout_data, eta_mode),
            self.normalize_advantage,
            self.analytic_scaling == "consistent",
            nu,
            replay_observations,
            self.interpolate_log_std,
        )
        objective, _ = surrogate()
        named_params = self.policy.actor_named_parameters()
        grads = gradients(objective, [param for _, param in named_params])
        return {name: gradient.detach() for (name, _), gradient in zip(named_params, grads, strict=True)}

    def _excluded_save_params(self) -> list[str]:
        # whether the fused critic works is a property of the torch that runs the model, not of the model
        excluded = ["qf_optimizer", "actor_optimizer", "_fused_critic_works", "_estimate_replay_observations"]
        # where the critic trains and the timings of its rounds belong to a run, not to the model
        excluded += ["_critic_runner", "critic_round_stats"]
        return [*super()._excluded_save_params(), *excluded]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", "qf_optimizer", "actor_optimizer"], []

    def learn(
        self: SelfQProp,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "QProp",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfQProp:
        """
        SB3's ``learn()``. With ``async_critic`` the critic process is started at the first critic round and stopped
        (terminated if a round is still running) when ``learn()`` returns or raises, KeyboardInterrupt included;
        transitions still held back from the replay buffer are added to it then (also if a second KeyboardInterrupt
        cuts the stop short). Before anything changes, it checks that async_critic can run: the model on the CPU, a
        main module that a "spawn" or "forkserver" child can import again, room for the shared replay buffer.
        """
        learn = partial(
            super().learn,
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
        if not self.async_critic:
            return learn()
        if getattr(multiprocessing.current_process(), "_inheriting", False):
            raise RuntimeError(
                "QProp(async_critic=True).learn() was called while a child process imported the main module (start "
                f"method {self.async_critic_start_method!r}): train under `if __name__ == '__main__':`, or pass "
                "async_critic_start_method='fork'."
            )
        check_device(self.device)
        check_main_module(self.async_critic_start_method)
        replay_buffer = self.replay_buffer
        if replay_buffer is None:  # made here as _setup_learn would make it, to check its size before anything changes
            self._make_replay_buffer()
        try:
            check_shared_memory(self.replay_buffer)  # type: ignore[arg-type]
        except ValueError:
            self.replay_buffer = replay_buffer
            raise
        self._critic_runner = AsynchronousCritic(self.async_critic_start_method, self.critic_round_stats)
        try:
            return learn()
        finally:
            runner, self._critic_runner = self._critic_runner, SynchronousCritic(self.critic_round_stats)
            runner.close(self.replay_buffer)  # a batch cut short (a callback stopped learn(), an error) joins the buffer


def _check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    if not isinstance(action_space, spaces.Box):
        raise ValueError(
            f"QProp supports continuous (Box) action spaces only, got {action_space}: the control variate needs "
            "grad_a Q(s, a) and a Gaussian policy."
        )
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(f"QProp supports Box observation spaces only, got {observation_space}")
