import copy
import inspect
import multiprocessing
import time
import warnings
from collections import deque
from collections.abc import Callable
from functools import partial
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.utils import conjugate_gradient_solver, flat_grad
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer, RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.distributions import Distribution, kl_divergence
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, RolloutBufferSamples, Schedule
from stable_baselines3.common.utils import FloatSchedule, explained_variance, get_device, obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv
from torch import nn
from torch.nn import functional as F

from sb3_qprop.common.async_critic import (
    START_METHODS,
    CriticProcess,
    StagedTransitions,
    check_device,
    check_main_module,
    check_shared_memory,
)
from sb3_qprop.common.control_variate import (
    ETA_MODES,
    control_variate_stats,
    control_variate_weights,
    cross_fitted_eta,
    fold_index,
    learning_signal,
    likelihood_ratio_term,
    taylor_advantage,
)
from sb3_qprop.common.critic_training import CriticSettings, target_policy_noise, train_critic
from sb3_qprop.common.fast_critic import copy_flat_into, fused_update_problem, supports_fused_update
from sb3_qprop.common.interpolation import (
    RunningMean,
    batched_conjugate_gradient,
    gradient_moments,
    interpolation_weight,
)
from sb3_qprop.qprop.policies import MlpPolicy, QPropPolicy

SelfQProp = TypeVar("SelfQProp", bound="QProp")

POLICY_UPDATES = ("trpo", "adam", "ppo")
ANALYTIC_SCALINGS = ("consistent", "original")
NU_METRICS = ("euclidean", "fisher")
#: nu="auto": time segments of the batch (and groups of replay states) for tr S, the decay of the averages, and the
#: standard errors below which the critic's evidence B counts as 0 (:func:`~sb3_qprop.common.interpolation.confident_moments`)
AUTO_NU_SEGMENTS = 8
AUTO_NU_DECAY = 0.9
AUTO_NU_CONFIDENCE = 2.0
#: nu_metric="fisher": states of each set (batch, replay) on which the metric's Fisher is estimated, evenly spaced
AUTO_NU_FISHER_STATES = 1024
#: eta_mode="optimal": contiguous time segments of the batch, each fold's eta* estimated on the others
OPTIMAL_ETA_FOLDS = 8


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
    same critic, take a trust-region or Adam step on the surrogate, then fit V_phi.

    The GAE advantages use the value function from before this iteration's fit, as SB3's TRPO and PPO do
    (fitting V_phi on the batch first would make the baseline depend on the batch's actions).

    A features extractor shared by the actor and V_phi belongs to the actor, as in sb3-contrib's TRPO: the policy
    step moves it under the KL bound and the value fit does not. The critic and policy steps run the policy in eval
    mode (no dropout, batch norm on its running statistics), the value fit in train mode (see docs/qprop.md).

    Defaults follow the paper (Appendix D) and, where it is silent, the rllab code it ran
    (``ConjugateGradientOptimizer``: 10 CG iterations, damping 1e-5, backtracking 0.8 for 15 steps).

    :param policy: The policy model to use (``MlpPolicy``)
    :param env: The environment to learn from (if registered in Gym, can be str). Box action spaces only.
    :param learning_rate: Learning rate of the value function V_phi (Adam); can be a schedule
    :param n_steps: Steps per environment per iteration (batch size = ``n_steps * n_envs``; paper: 1000, 5000, 25000)
    :param batch_size: Minibatch size of the value function fit
    :param n_value_updates: Epochs of value function fitting per iteration (``n_critic_updates`` in sb3-contrib TRPO)
    :param gamma: Discount factor
    :param gae_lambda: GAE lambda (paper: 0.97)
    :param eta_mode: Control variate variant: ``"conservative"`` (eta = 1[A_hat A_bar > 0], the paper's
        recommended variant), ``"aggressive"`` (eta = sign(A_hat A_bar)), ``"standard"`` (eta = 1, unbiased for
        any critic), ``"optimal"`` (one variance-optimal eta* = Cov(A_hat, A_bar) / Var(A_bar) in [0, 1] per fold of
        the batch, cross-fitted: each fold's from the other folds, so unbiased for any critic; about 0 for a critic
        that does not help, about 1 for an exact one) or ``"none"`` (no control variate: TRPO-GAE / VPG-GAE through
        the same code, for ablations). The adaptive variants choose eta from a single-sample covariance that depends
        on the action, so they are not exactly unbiased.
    :param policy_update: ``"trpo"`` (natural gradient by conjugate gradient, step to the KL bound, backtracking line
        search on the full surrogate), ``"adam"`` (``policy_gradient_steps`` Adam steps on the same surrogate) or
        ``"ppo"`` (PPO's clipped surrogate on the learning signal l = A_hat - eta A_bar plus the analytic term, over
        ``n_epochs`` of minibatches of ``batch_size``, in one loss with V_phi's as SB3's PPO, at ``learning_rate``)
    :param target_kl: KL bound of the trust region (paper: 0.01); for ``"adam"``, further steps stop once it is
        exceeded; for ``"ppo"``, the epochs stop once the approximate KL exceeds 1.5 ``target_kl``, as in SB3's PPO
        (``None``: no early stop, ``"ppo"`` only)
    :param cg_max_steps: Conjugate gradient iterations
    :param cg_damping: Damping added to the Fisher-vector product
    :param line_search_shrinking_factor: Step reduction per line-search iteration
    :param line_search_max_iter: Maximum line-search iterations
    :param policy_learning_rate: Adam learning rate of the actor for ``policy_update="adam"`` (paper: 1e-3, 1e-4)
    :param policy_gradient_steps: Adam steps on the surrogate per iteration for ``policy_update="adam"``
    :param n_epochs: For ``policy_update="ppo"``: epochs over the batch per iteration
    :param clip_range: For ``policy_update="ppo"``: the clipping parameter of the likelihood ratio; can be a schedule
    :param ent_coef: For ``policy_update="ppo"``: entropy coefficient of the loss
    :param vf_coef: For ``policy_update="ppo"``: value-function coefficient of the loss
    :param max_grad_norm: For ``policy_update="ppo"``: the maximum norm of the loss's gradient (actor and V_phi)
    :param normalize_advantage: Standardise the learning signal l = A_hat - eta A_bar
    :param analytic_scaling: With ``normalize_advantage``: ``"consistent"`` divides the analytic term by the same
        std as l, so the estimator stays a positive multiple of Eq. 9 (unbiased); ``"original"`` leaves it
        undivided, as the authors' code did. That over-weights the DDPG-like term (a biased interpolation
        towards DDPG; Tucker et al., 2018). Has no effect without ``normalize_advantage``.
    :param qf_learning_rate: Adam learning rate of the critic Q_w (paper: 1e-3 or 1e-4)
    :param qf_batch_size: Minibatch size of the critic (paper: 64)
    :param qf_updates_ratio: Critic gradient steps per collected env step (paper: 0.1, 0.5, 1.0)
    :param buffer_size: Replay buffer size (paper: 1e6)
    :param learning_starts: Transitions in the replay buffer before the critic is trained; until then the
        control variate is off (rllab's ``min_pool_size``)
    :param tau: Polyak coefficient of the critic target, target <- (1 - tau) target + tau Q_w (paper: 0.001,
        written there as 0.999 for the kept fraction)
    :param target_policy_noise: TD3's target policy smoothing: std of the Gaussian noise added to mu(s') in the
        critic's target, in units of the action space's half-range (TD3: 0.2); 0 (default, the paper) adds none
    :param target_noise_clip: the noise is clipped to +-``target_noise_clip`` half-ranges (TD3: 0.5)
    :param nu: Weight of the off-policy term (Appendix C, Eq. 17; IPG): the step follows
        ``(1 - nu) g_onpolicy + nu g_offpolicy``, where g_onpolicy is the Q-Prop estimator above and
        g_offpolicy = E_replay[grad_a Q_w(s, a)|_{a=mu(s)} grad mu(s)] is the deterministic policy gradient on
        ``off_policy_batch_size`` states drawn from the replay buffer. ``0`` (default) is Q-Prop; ``1`` is a
        deterministic policy gradient inside the trust region. **Any nu > 0 is biased**: g_offpolicy is only as good
        as the critic's action gradient, on states the current policy may no longer visit (IPG, Theorem 1, bounds
        the bias by the critic's error and the distance between the current and the replay policies).
        ``"auto"`` chooses nu every iteration: the nu that maximises the expected cosine between ``nu_horizon``
        steps of g(nu) and the true gradient, from unbiased estimates of ``|g*|^2``, ``<E g_off, g*>``, ``|E g_off|^2`` and the
        variances of both terms (time segments of the batch, groups of replay states), averaged across iterations
        (see :mod:`sb3_qprop.common.interpolation`). Still biased: it trades bias for variance, it does not remove it.
    :param off_policy_batch_size: Replay states per iteration for the off-policy term (used when nu != 0)
    :param off_policy_window: Draw the replay states from the most recent ``off_policy_window`` transitions only
        (closer to the current policy); ``None``: the whole buffer
    :param nu_horizon: For ``nu="auto"``: the number of iterations over which the bias of the off-policy term is
        assumed to add up while the noise of the on-policy term averages out (H above); larger trusts the critic less
    :param nu_metric: For ``nu="auto"``: the inner product in which the cosine between g(nu) and the true gradient is
        measured; ``None`` (default): the policy step's own, ``"fisher"`` with ``policy_update="trpo"`` and
        ``"euclidean"`` with ``"adam"``. ``"euclidean"``: in parameter space. ``"fisher"`` (``policy_update="trpo"``
        only): in the inverse Fisher's, <a, b> = a^T F^-1 b with the F of the trust-region step (batch states, and
        replay states with ``replay_trust_region``): the cosine of the natural-gradient steps F^-1 g(nu) that the
        policy takes, which gain a surrogate improvement of ``<g*, F^-1 g(nu)> / |g(nu)|_F^-1`` per unit of sqrt(2 KL). F is
        estimated on ``AUTO_NU_FISHER_STATES`` evenly spaced states of each set; the cost is one batched CG solve
        (``cg_max_steps``) of the 2 ``AUTO_NU_SEGMENTS`` segment gradients per iteration
    :param interpolate_log_std: ``True`` (the estimator of Eq. 17 as written): nu also weighs the log-std's
        gradient, which the off-policy term lacks, so nu = 1 leaves sigma unchanged. ``False``: nu weighs the mean
        network's gradient only and the log-std keeps its on-policy gradient at full weight (the Fisher of a Gaussian
        policy is block-diagonal in mu and log sigma, so the two blocks are separate estimation problems); with
        ``"auto"``, nu is then chosen from the mean network's gradients alone
    :param replay_trust_region: With nu != 0 and ``policy_update="trpo"``: bound the step's KL divergence on the
        replay states by ``target_kl`` too, not only on the batch states. The off-policy term pushes the policy where
        the replay states are, and unbounded there the step's KL on them was measured at 10 to 15 times the batch's
        (HalfCheetah-v5, ``nu="auto"``); IPG's bias bound grows with that distance. Not yet benchmarked.
    :param fused_critic: Train the critic through ``FusedCriticTrainer`` (hand-written backward pass, flat Adam), which
        computes the same updates as the autograd path several times faster; it applies to the default ReLU critic
        with Adam, other critics use autograd. It relies on two private torch operations: where they are missing or
        disagree with autograd (checked once per model), a warning says so and the critic trains with autograd.
    :param async_critic: Train the critic in a process of its own while the next batch is collected (Section 3.4 of the
        paper: Q_w "can be [fit] asynchronously from the data collection"), so that with two or more cores its training
        leaves the critical path. This departs from Algorithm 1's order by one iteration: the policy step of iteration k
        uses the critic trained on the replay buffer as it stood at the end of collection k - 1 (batch k joins the buffer
        after that round), with mu(s') from the actor of that time (the policy that collected batch k, the same actor
        the synchronous round of iteration k uses). A_bar, eta, the analytic term and the off-policy term of one policy
        step all come from that one critic snapshot, so the control-variate identity holds as before. The round of the
        last iteration of ``learn()`` ends before ``learn()`` returns, and the first policy step of a ``learn()`` call
        uses the critic as it is. The critic process draws its minibatches (and target smoothing noise) from its own
        generators, seeded at every round from the model's numpy generator: the same seed gives the same result. The
        model must be on the CPU (``learn()`` checks it; load with ``device="cpu"``). The replay buffer is kept in
        shared memory (/dev/shm), which takes its full size (``buffer_size`` transitions: 5.6 GB for 1e6 of
        Humanoid-v5's, 0.2 GB of Hopper-v5's) at the first critic round, however little of it is filled; ``learn()``
        checks first that /dev/shm and the available memory hold it. Outside ``learn()`` (a direct call of
        ``train()``) the critic trains in the main process. See docs/qprop.md.
    :param async_critic_start_method: How the critic process is started (``multiprocessing``): ``"spawn"`` (default:
        safe where the main process runs threads; it imports the main module again, so a script that trains at import
        time must do so under ``if __name__ == "__main__":``), ``"forkserver"`` or ``"fork"`` (starts at once; the
        critic process then runs torch with one thread, as PyTorch's DataLoader workers do, but fork is unsafe where
        other threads of the main process hold locks). One process per ``learn()`` call, started at its first critic
        round, stopped when ``learn()`` returns or raises. A process that dies while starting, or is not ready within
        ``sb3_qprop.common.async_critic.STARTUP_TIMEOUT`` seconds (120; a script may set it), raises a RuntimeError
        that names the likely cause.
    :param replay_buffer_class: Replay buffer class (``ReplayBuffer`` or a subclass). With SB3's
        ``NStepReplayBuffer`` the critic learns from n-step returns, bootstrapping with the samples' gamma^n; its
        ``gamma`` defaults to the model's and may not differ from it.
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
        n_value_updates: int = 10,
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
        normalize_advantage: bool = True,
        analytic_scaling: str = "consistent",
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
        # QProp's hyperparameters, checked by _check_hyperparameters() before the env or any network is built.
        # n_steps, gamma and gae_lambda are checked too; OnPolicyAlgorithm sets them again to the same values.
        self.n_steps = n_steps
        self.batch_size = batch_size
        self.n_value_updates = n_value_updates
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
        self.normalize_advantage = normalize_advantage
        self.analytic_scaling = analytic_scaling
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
        self._check_hyperparameters()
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
        # nu="auto": the gradient moments averaged across iterations, and the nu of the last iteration
        self._nu_moments = RunningMean(AUTO_NU_DECAY)
        self._last_nu = 0.0
        self._estimate_replay_observations: th.Tensor | None = None  # the replay states of estimate_policy_gradient
        self.replay_buffer = None
        self._n_qf_updates = 0
        self._fused_critic_works: bool | None = None  # checked at the first critic round (see _use_fused_critic)
        # async_critic: the critic process (while learn() runs), the transitions held back from the replay buffer
        # while a round reads it (not None exactly while learn() runs), and the timings of the rounds
        self._critic_process: CriticProcess | None = None
        self._staged_transitions: StagedTransitions | None = None
        self._async_critic_stats = _new_async_critic_stats()

        if self.env is not None and normalize_advantage and self.n_steps * self.env.num_envs < 2:
            raise ValueError(
                "normalize_advantage needs n_steps * n_envs > 1 to compute a standard deviation, "
                f"got n_steps={self.n_steps} and n_envs={self.env.num_envs}"
            )
        if self.env is not None and self.nu == "auto" and self.n_steps * self.env.num_envs < AUTO_NU_SEGMENTS:
            raise ValueError(
                f"nu='auto' splits the batch into {AUTO_NU_SEGMENTS} time segments: n_steps * n_envs must be at least "
                f"{AUTO_NU_SEGMENTS}, got n_steps={self.n_steps} and n_envs={self.env.num_envs}"
            )
        if self.env is not None and self.eta_mode == "optimal" and self.n_steps * self.env.num_envs < OPTIMAL_ETA_FOLDS:
            raise ValueError(
                f"eta_mode='optimal' cross-fits over {OPTIMAL_ETA_FOLDS} folds of the batch: n_steps * n_envs must be at "
                f"least {OPTIMAL_ETA_FOLDS}, got n_steps={self.n_steps} and n_envs={self.env.num_envs}"
            )

        if _init_setup_model:
            self._setup_model()

    def _check_hyperparameters(self) -> None:
        """Raise a ValueError naming the first bad hyperparameter."""
        choices = {
            "eta_mode": ETA_MODES,
            "policy_update": POLICY_UPDATES,
            "analytic_scaling": ANALYTIC_SCALINGS,
            "nu_metric": (None, *NU_METRICS),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"Unknown {name} {getattr(self, name)!r}, expected one of {allowed}")
        if self.target_kl is None and self.policy_update != "ppo":
            raise ValueError(f"target_kl=None (no early stop) is for policy_update='ppo' only, got {self.policy_update!r}")
        if not (_is_count(self.n_epochs)):
            raise ValueError(f"n_epochs must be an integer >= 1, got {self.n_epochs!r}")
        if not (callable(self.clip_range) or (_is_number(self.clip_range) and self.clip_range > 0)):
            raise ValueError(f"clip_range must be a positive float or a schedule, got {self.clip_range!r}")
        for name in ("ent_coef", "vf_coef"):
            if not (_is_number(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a non-negative float, got {getattr(self, name)!r}")
        if not (_is_number(self.max_grad_norm) and self.max_grad_norm > 0):
            raise ValueError(f"max_grad_norm must be a positive float, got {self.max_grad_norm!r}")
        positive = [
            "n_steps",
            "batch_size",
            *(["target_kl"] if self.target_kl is not None else []),
            "cg_max_steps",
            "line_search_max_iter",
            "policy_learning_rate",
            "policy_gradient_steps",
            "qf_learning_rate",
            "qf_batch_size",
            "buffer_size",
            "nu_horizon",
        ]
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in (
            "n_value_updates",
            "cg_damping",
            "qf_updates_ratio",
            "learning_starts",
            "target_policy_noise",
            "target_noise_clip",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if not 0 < self.line_search_shrinking_factor < 1:
            raise ValueError(f"line_search_shrinking_factor must be in (0, 1), got {self.line_search_shrinking_factor}")
        if not (self.nu == "auto" or _is_weight(self.nu)):
            raise ValueError(f"nu must be a float in [0, 1] or 'auto', got {self.nu!r}")
        if self.nu_metric == "fisher" and self.policy_update != "trpo":
            raise ValueError(
                f"nu_metric='fisher' is the metric of the trust-region step, but policy_update={self.policy_update!r}: "
                "use nu_metric='euclidean'"
            )
        if not _is_count(self.off_policy_batch_size):
            raise ValueError(f"off_policy_batch_size must be an integer >= 1, got {self.off_policy_batch_size!r}")
        if self.nu == "auto" and self.off_policy_batch_size < AUTO_NU_SEGMENTS:
            # an empty group of replay states would give a zero gradient, shrinking g_off and inflating its variance
            raise ValueError(
                f"nu='auto' splits the replay states into {AUTO_NU_SEGMENTS} groups: off_policy_batch_size must be at "
                f"least {AUTO_NU_SEGMENTS}, got {self.off_policy_batch_size}"
            )
        if not (self.off_policy_window is None or _is_count(self.off_policy_window)):
            raise ValueError(f"off_policy_window must be an integer >= 1, got {self.off_policy_window!r}")
        if self.qf_batch_size > self.buffer_size:
            raise ValueError(f"qf_batch_size={self.qf_batch_size} is larger than buffer_size={self.buffer_size}")
        if self.replay_buffer_kwargs.get("gamma", self.gamma) != self.gamma:
            raise ValueError(
                f"replay_buffer_kwargs has gamma={self.replay_buffer_kwargs['gamma']}, but gamma={self.gamma}: the "
                "critic's n-step targets would use another discount than the advantages (leave it out to use gamma)"
            )
        if not isinstance(self.async_critic, bool):
            raise ValueError(f"async_critic must be True or False, got {self.async_critic!r}")
        if self.async_critic_start_method not in START_METHODS:
            raise ValueError(
                f"Unknown async_critic_start_method {self.async_critic_start_method!r}, expected one of {START_METHODS}"
            )
        if self.async_critic and self.async_critic_start_method not in multiprocessing.get_all_start_methods():
            raise ValueError(
                f"async_critic_start_method={self.async_critic_start_method!r} is not available on this platform "
                f"(available: {multiprocessing.get_all_start_methods()})"
            )
        if self.learning_starts > self.buffer_size:
            raise ValueError(
                f"learning_starts={self.learning_starts} exceeds buffer_size={self.buffer_size}: the critic would never train"
            )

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
            _check_finite(new_obs, "observations", self.num_timesteps)
            _check_finite(rewards, "rewards", self.num_timesteps)

            self.num_timesteps += env.num_envs

            callback.update_locals(locals())
            if not callback.on_step():
                if self._staged_transitions is not None:
                    self._finish_critic_round(log=False)  # learn() stops here: its last round ends before it returns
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
                replay_buffer = self.replay_buffer if self._staged_transitions is None else self._staged_transitions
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

    # ------------------------------------------------------------------ critic Q_w (Eq. 13)

    def _train_critic(self, gradient_steps: int) -> tuple[float, float]:
        """
        A round of critic training (Eq. 13) in this process: :func:`~sb3_qprop.common.critic_training.train_critic` on
        the replay buffer (minibatches from numpy's global generator), through :class:`FusedCriticTrainer` where
        ``_use_fused_critic()``.

        If the loss or the parameters are not finite at the end of the round, it raises a ValueError and leaves
        the critic, its target and its optimizer as they were before the round.

        :return: mean critic loss over the steps, and mean Q_w(s, a) over the last chunk after training
        """
        assert self.replay_buffer is not None
        result = train_critic(
            self.policy,
            self.qf_optimizer,
            self.replay_buffer,
            self._vec_normalize_env,
            self._critic_settings(),
            gradient_steps,
            self._use_fused_critic(),
            self.num_timesteps,
        )
        self._n_qf_updates += gradient_steps
        return result

    def _critic_settings(self) -> CriticSettings:
        return CriticSettings(
            batch_size=self.qf_batch_size,
            gamma=self.gamma,
            tau=self.tau,
            target_policy_noise=self.target_policy_noise,
            target_noise_clip=self.target_noise_clip,
            action_low=np.asarray(self.action_space.low),  # type: ignore[union-attr]
            action_high=np.asarray(self.action_space.high),  # type: ignore[union-attr]
        )

    # ------------------------------------------------------------------ async_critic: the critic in its own process

    def _start_critic_round(self, gradient_steps: int) -> None:
        """
        Start a round of critic training in the critic process (started first if need be) on the replay buffer as it is
        now and with the actor as it is now; it runs until :meth:`_finish_critic_round`.
        """
        assert self.replay_buffer is not None
        if self._critic_process is None:
            self._critic_process = CriticProcess(
                self.policy,
                self.qf_optimizer,
                self.replay_buffer,
                self._critic_settings(),
                self._use_fused_critic(),
                self.async_critic_start_method,
            )
        # the round's seed from the model's seeded generator, so that the same seed gives the same rounds
        seed = int(np.random.randint(2**31 - 1))
        self._critic_process.start_round(
            self.policy,
            self.qf_optimizer,
            seed,
            gradient_steps,
            self.replay_buffer,
            self._vec_normalize_env,
            self.num_timesteps,
        )

    def _finish_critic_round(self, log: bool) -> None:
        """
        Wait for the running critic round (if any) and copy its critic, target and Adam state into the model. An error
        of the round (a diverged critic, an exception) is raised here, with the critic process's traceback as its
        cause; the model's critic is then left as it was before the round.

        :param log: record the round's loss and timings
        """
        process = self._critic_process
        if process is None or not process.busy:
            return
        start = time.perf_counter()
        result = process.wait()
        wait_time = time.perf_counter() - start
        process.adopt(self.policy, self.qf_optimizer)
        self._n_qf_updates += result.steps
        stats = self._async_critic_stats
        stats["rounds"] += 1
        stats["wait_seconds"] += wait_time
        stats["round_seconds"] += result.seconds
        if process.startup_seconds is not None:
            stats["startup_seconds"] = process.startup_seconds
        if log:
            self.logger.record("train/qf_loss", result.loss)
            self.logger.record("train/q_mean", result.q_mean)
            self.logger.record("train/critic_wait_time", wait_time)
            self.logger.record("train/critic_round_time", result.seconds)

    def _close_critic_process(self) -> None:
        """Stop the critic process, if there is one (terminating a round that is still running), and wait until it is gone."""
        process, self._critic_process = self._critic_process, None
        if process is not None:
            process.close()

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
                    stacklevel=3,
                )
        return self._fused_critic_works

    def _target_policy_noise(self, actions: th.Tensor) -> th.Tensor:
        """TD3's target policy smoothing: clip(N(0, sigma), -c, c), in units of the action space's half-range."""
        return target_policy_noise(actions, self._critic_settings())

    # ------------------------------------------------------------------ policy step (Eq. 9)

    def _policy_batch(
        self, observations: th.Tensor, actions: th.Tensor, advantages: th.Tensor, eta_mode: str
    ) -> tuple[th.Tensor, th.Tensor, float, th.Tensor]:
        """
        A_bar (Eq. 8) from the current critic, eta (Section 3.2; for ``"optimal"`` cross-fitted over
        ``OPTIMAL_ETA_FOLDS`` contiguous folds of the batch) and the learning signal l with the analytic scale c.

        :return: (eta, learning signal, analytic scale, A_bar)
        """
        with th.no_grad():
            mean_actions = self.policy.mean_actions(observations)
        if eta_mode == "none":
            taylor_adv = th.zeros_like(advantages)
        else:
            mean_actions.requires_grad_(True)
            action_gradient = th.autograd.grad(self.policy.qf(observations, mean_actions).sum(), mean_actions)[0]
            taylor_adv = taylor_advantage(action_gradient, actions, mean_actions.detach())
        if eta_mode == "optimal":  # the batch is in time order (_time_ordered), so the folds are time segments
            eta = cross_fitted_eta(advantages, taylor_adv, OPTIMAL_ETA_FOLDS).per_sample
        else:
            eta = control_variate_weights(advantages, taylor_adv, eta_mode)
        signal, scale = learning_signal(
            advantages, taylor_adv, eta, self.normalize_advantage, consistent_scaling=self.analytic_scaling == "consistent"
        )
        return eta, signal, scale, taylor_adv

    def _surrogate(
        self,
        observations: th.Tensor,
        actions: th.Tensor,
        old_log_prob: th.Tensor,
        signal: th.Tensor,
        eta: th.Tensor,
        analytic_scale: float,
        nu: float = 0.0,
        replay_observations: th.Tensor | None = None,
        clip_range: float | None = None,
    ) -> tuple[th.Tensor, Distribution]:
        """
        L(theta) = (1 - nu) (mean[ratio * l] + c * mean[eta * Q_w(s, mu_theta(s))]) + nu * c * mean_replay[Q_w(s, mu_theta(s))]
        (+ nu * mean[ratio_sigma * l] with ``interpolate_log_std=False``, ratio_sigma with mu held at its current value)

        Its gradient at theta_old is g(nu) of Eq. 17 (times c where l was standardised): the on-policy part is Eq. 9,
        the replay part the deterministic policy gradient on the replay states. With nu = 0 the replay part is not
        computed. With ``clip_range`` (PPO) each mean[ratio * l] is PPO's mean[min(ratio l, clip(ratio, 1 -+ eps) l)],
        which has the same gradient at theta_old (ratio 1).
        """
        distribution = self.policy.get_distribution(observations)
        ratio = th.exp(distribution.log_prob(actions) - old_log_prob)
        objective = likelihood_ratio_term(ratio, signal, clip_range)
        if bool((eta != 0).any()):
            mean_actions = distribution.distribution.mean  # type: ignore[attr-defined]
            objective = objective + analytic_scale * (eta * self.policy.qf(observations, mean_actions)).mean()
        if nu > 0:
            assert replay_observations is not None
            objective = (1 - nu) * objective + nu * self._off_policy_objective(replay_observations, analytic_scale)
            if not self.interpolate_log_std:
                # The off-policy term says nothing about sigma: give the log-std its on-policy gradient at full weight,
                # by adding nu times the likelihood-ratio term with mu held fixed (same gradient for log_std, none for mu).
                normal = distribution.distribution  # type: ignore[attr-defined]
                log_prob = th.distributions.Normal(normal.mean.detach(), normal.stddev).log_prob(actions).sum(dim=-1)
                objective = objective + nu * likelihood_ratio_term(th.exp(log_prob - old_log_prob), signal, clip_range)
        return objective, distribution

    def _off_policy_objective(self, replay_observations: th.Tensor, analytic_scale: float) -> th.Tensor:
        """c * mean_replay[Q_w(s, mu_theta(s))], whose gradient is the off-policy term of Eq. 17 (times c)"""
        return analytic_scale * self.policy.qf(replay_observations, self.policy.mean_actions(replay_observations)).mean()

    def _replay_observations(self, exclude_rows: int = 0) -> th.Tensor | None:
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

    def _interpolation_weight(
        self,
        rollout_data: RolloutBufferSamples,
        signal: th.Tensor,
        eta: th.Tensor,
        analytic_scale: float,
        replay_observations: th.Tensor,
        actor_params: list[nn.Parameter],
        fisher_states: list[th.Tensor] | None = None,
    ) -> float:
        """
        The nu of this iteration: ``self.nu``, or for ``"auto"`` the nu that maximises the expected cosine of
        ``nu_horizon`` steps of g(nu) with the true gradient (:func:`~sb3_qprop.common.interpolation.interpolation_weight`),
        from ``AUTO_NU_SEGMENTS`` time segments of the batch (``rollout_data`` in the buffer's env-major order) and as
        many groups of the replay states, the moments averaged across iterations.

        Also logs the off-policy term's share of the gradient, |nu g_off| / (|(1 - nu) g_on| + |nu g_off|).

        :param fisher_states: for ``nu_metric="fisher"``: the sets of states whose KL the trust-region step bounds
            (the batch states, and the replay states with ``replay_trust_region``)
        """
        n_segments = AUTO_NU_SEGMENTS if self.nu == "auto" else 1
        # the coordinates that nu weighs: all of the actor's, or without the log-std (interpolate_log_std=False)
        weighed = th.cat(
            [
                th.full((param.numel(),), self.interpolate_log_std or param is not self.policy.log_std, device=param.device)
                for param in actor_params
            ]
        )
        on_policy, off_policy = [], []
        segments = th.arange(len(signal), device=signal.device).tensor_split(n_segments)
        for segment, replay_group in zip(segments, replay_observations.tensor_split(n_segments), strict=True):
            objective, _ = self._surrogate(
                rollout_data.observations[segment],
                rollout_data.actions[segment],
                rollout_data.old_log_prob[segment],
                signal[segment],
                eta[segment],
                analytic_scale,
            )
            on_policy.append(_flat_gradient(objective, actor_params) * weighed)
            off_policy.append(_flat_gradient(self._off_policy_objective(replay_group, analytic_scale), actor_params) * weighed)
        if self.nu == "auto":
            on_segments, off_segments = th.stack(on_policy), th.stack(off_policy)
            on_dual = off_dual = None
            if fisher_states is not None:
                # F^-1 g for every segment, by CG on the Fisher of the trust-region step; the Fisher of a Gaussian
                # policy is block-diagonal in (mu, log sigma), so F^-1 maps the mean network's coordinates to
                # themselves and the masked-out log-std stays 0
                subsets = [states[_evenly_spaced(len(states), AUTO_NU_FISHER_STATES)] for states in fisher_states]
                product = self._fisher_matrix_product(actor_params, subsets)
                duals = batched_conjugate_gradient(product, th.cat([on_segments, off_segments]), self.cg_max_steps)
                on_dual, off_dual = (duals * weighed).split([len(on_segments), len(off_segments)])
            g_on, g_off, moments = gradient_moments(on_segments, off_segments, on_dual, off_dual)
            if not np.all(np.isfinite(moments)):
                # a non-finite gradient (e.g. a diverged policy) would stay in the running average for good
                warnings.warn(
                    f"nu='auto': non-finite gradient moments {moments}, nu = 0 for this iteration (the average of the "
                    "moments is left as it was)",
                    RuntimeWarning,
                    stacklevel=2,
                )
                self.logger.record("train/off_policy_share", 0.0)
                return 0.0
            moments = self._nu_moments.update(moments)
            positive = moments.true_sq > 0 and moments.off_sq > 0
            cosine = moments.cross / np.sqrt(moments.true_sq * moments.off_sq) if positive else 0.0
            self.logger.record("train/nu_critic_cosine", cosine)  # estimated cos(E g_off, g*)
            self.logger.record("train/nu_noise_ratio", moments.trace_on / max(abs(moments.true_sq), 1e-30))
            # B in standard errors: the critic earns nu > 0 only above AUTO_NU_CONFIDENCE
            self.logger.record("train/nu_critic_evidence", moments.cross / max(np.sqrt(moments.cross_var), 1e-30))
            # A, the batch gradient's signal, in standard errors (a diagnostic; the rule takes A as it is)
            self.logger.record("train/nu_signal_evidence", moments.true_sq / max(np.sqrt(moments.true_sq_var), 1e-30))
            nu = interpolation_weight(moments, self.nu_horizon, confidence=AUTO_NU_CONFIDENCE)
        else:
            (g_on,), (g_off,), nu = on_policy, off_policy, float(self.nu)
        on_norm, off_norm = (1 - nu) * g_on.norm().item(), nu * g_off.norm().item()
        self.logger.record("train/off_policy_share", off_norm / (on_norm + off_norm) if on_norm + off_norm > 0 else 0.0)
        return nu

    def _nu_metric(self) -> str:
        """:return: the metric of nu="auto" (``nu_metric``, or for ``None`` that of the policy step)"""
        if self.nu_metric is not None:
            return self.nu_metric
        return "fisher" if self.policy_update == "trpo" else "euclidean"

    def _fisher_matrix_product(
        self, actor_params: list[nn.Parameter], state_sets: list[th.Tensor]
    ) -> Callable[[th.Tensor], th.Tensor]:
        """
        The matrix of the trust-region step for a stack of vectors: V -> V (F + cg_damping I), V of shape (R, P), with F
        the sum over ``state_sets`` of the Fisher (the KL Hessian at theta_old, the current parameters) on each set:
        the batch states, and the replay states with ``replay_trust_region``.

        For the diagonal Gaussian policy with a state-independent log-std, F is known in closed form. The step's KL is
        SB3's ``kl_divergence(...).mean()``, the mean over states and action dimensions (d of them, as in
        sb3-contrib's TRPO), so F is E_s[J(s)^T diag(sigma^-2) J(s)] / d on the mean network's parameters (J the
        Jacobian of mu(s)), 2 I / d on the log-std, and 0 between the two. So the R products are one batched
        Jacobian-vector product (forward mode) and one batched vector-Jacobian product per set of states. The
        double-backward product of :meth:`hessian_vector_product` (which the step itself uses), batched through
        ``autograd.grad(is_grads_batched=True)``, took 1.8 times as long (16 vectors, 6144 Walker2d states).
        """
        mean_network = _MeanActions(self.policy)
        names = [name for name, _ in self.policy.actor_named_parameters()]
        is_mean = [param is not self.policy.log_std for param in actor_params]
        mean_params = tuple(param.detach() for param, keep in zip(actor_params, is_mean, strict=True) if keep)
        mean_names = [f"policy.{name}" for name, keep in zip(names, is_mean, strict=True) if keep]
        sizes = [param.numel() for param in actor_params]
        inverse_variance = th.exp(-2 * self.policy.log_std.detach())
        action_dim = self.policy.log_std.numel()

        def mean_actions_on(states: th.Tensor) -> Callable[..., th.Tensor]:
            def mean_actions(*params: th.Tensor) -> th.Tensor:
                return th.func.functional_call(mean_network, dict(zip(mean_names, params, strict=True)), (states,))

            return mean_actions

        # per set of states: mu(s; params), and its vector-Jacobian product (one forward pass, shared by every product)
        mean_functions = [mean_actions_on(states) for states in state_sets]
        vector_jacobians = [th.func.vjp(function, *mean_params)[1] for function in mean_functions]

        def product(vectors: th.Tensor) -> th.Tensor:
            pieces = vectors.split(sizes, dim=1)
            tangents = tuple(
                piece.reshape(len(vectors), *param.shape)
                for piece, param, keep in zip(pieces, actor_params, is_mean, strict=True)
                if keep
            )
            mean_product = [th.zeros_like(tangent) for tangent in tangents]
            for states, mean_actions, vector_jacobian in zip(state_sets, mean_functions, vector_jacobians, strict=True):
                jacobian_vectors = th.func.vmap(
                    lambda *tangent, mean_actions=mean_actions: th.func.jvp(mean_actions, mean_params, tangent)[1]
                )(*tangents)  # (R, N, A)
                weighted = jacobian_vectors * inverse_variance / (len(states) * action_dim)
                for total, term in zip(mean_product, th.func.vmap(vector_jacobian)(weighted), strict=True):
                    total += term
            mean_terms = iter(mean_product)
            columns = [
                next(mean_terms).reshape(len(vectors), -1) if keep else 2.0 * len(state_sets) / action_dim * piece
                for piece, keep in zip(pieces, is_mean, strict=True)
            ]
            return th.cat(columns, dim=1) + self.cg_damping * vectors

        return product

    def _trpo_step(
        self,
        actor_params: list[nn.Parameter],
        surrogate: Callable[[], tuple[th.Tensor, Distribution]],
        old_distribution: Distribution,
        replay: tuple[th.Tensor, Distribution] | None = None,
    ) -> tuple[bool, float]:
        """
        Natural gradient step: CG on the Fisher (KL Hessian), step to the KL bound, backtracking line search on the
        full surrogate (Q term included) under the KL bound.

        :param replay: (replay states, the old policy's distribution on them) for ``replay_trust_region``: the KL on
            the replay states is then bounded by ``target_kl`` too. The direction solves (F_batch + F_replay) d = g,
            the step is scaled so that the larger of the two quadratic KL models meets ``target_kl``, and the line
            search requires both KLs within it.
        :return: line-search success, KL of the accepted step (on the batch states)
        """
        objective, distribution = surrogate()
        kl_div = kl_divergence(distribution, old_distribution).mean()
        policy_gradient = flat_grad(objective, actor_params, retain_graph=True)
        _check_finite(policy_gradient.detach().cpu().numpy(), "policy gradient", self.num_timesteps)
        grad_kl = flat_grad(kl_div, actor_params, create_graph=True, retain_graph=True)

        products = [partial(self.hessian_vector_product, actor_params, grad_kl)]
        if replay is not None:
            replay_observations, old_replay_distribution = replay
            replay_kl = kl_divergence(self.policy.get_distribution(replay_observations), old_replay_distribution).mean()
            grad_replay_kl = flat_grad(replay_kl, actor_params, create_graph=True, retain_graph=True)
            products.append(partial(self.hessian_vector_product, actor_params, grad_replay_kl))

        def fisher_product(vector: th.Tensor) -> th.Tensor:
            # the sum of the Fishers, damped once
            extra = sum(product(vector) - self.cg_damping * vector for product in products[1:])
            return products[0](vector) + extra

        search_direction = conjugate_gradient_solver(fisher_product, policy_gradient, max_iter=self.cg_max_steps)
        curvature = max(float(search_direction @ product(search_direction, retain_graph=False)) for product in products)
        if not (np.isfinite(curvature) and curvature > 0):
            return False, 0.0
        max_step = np.sqrt(2 * self.target_kl / curvature)
        original_params = th.nn.utils.parameters_to_vector(actor_params).detach().clone()
        old_objective = objective.item()
        with th.no_grad():
            step_fraction = 1.0
            for _ in range(self.line_search_max_iter):
                copy_flat_into(actor_params, original_params + step_fraction * max_step * search_direction)
                new_objective, new_distribution = surrogate()
                new_kl = kl_divergence(new_distribution, old_distribution).mean().item()
                bound_kl = new_kl
                if replay is not None:
                    new_replay_distribution = self.policy.get_distribution(replay[0])
                    bound_kl = max(new_kl, kl_divergence(new_replay_distribution, replay[1]).mean().item())
                if bound_kl <= self.target_kl and new_objective.item() > old_objective:
                    return True, new_kl
                step_fraction *= self.line_search_shrinking_factor
            copy_flat_into(actor_params, original_params)
        return False, 0.0

    def hessian_vector_product(
        self, params: list[nn.Parameter], grad_kl: th.Tensor, vector: th.Tensor, retain_graph: bool = True
    ) -> th.Tensor:
        """
        The product of the Fisher information matrix (the Hessian of the KL divergence at theta_old) with a vector,
        plus ``cg_damping * vector``: the matrix that conjugate gradient inverts in the trust-region step
        (as in sb3-contrib's TRPO).

        :param params: the parameters the Hessian is taken with respect to (the actor's)
        :param grad_kl: flat gradient of the KL divergence between the old and the current policy, computed with
            ``create_graph=True``
        :param vector: the vector to multiply, flat, of the size of ``params``
        :param retain_graph: keep the graph of ``grad_kl`` for further products
        :return: (F + cg_damping I) vector, flat
        """
        jacobian_vector_product = (grad_kl * vector).sum()
        return flat_grad(jacobian_vector_product, params, retain_graph=retain_graph) + self.cg_damping * vector

    def _adam_step(
        self,
        actor_params: list[nn.Parameter],
        surrogate: Callable[[], tuple[th.Tensor, Distribution]],
        old_distribution: Distribution,
        observations: th.Tensor,
    ) -> float:
        """
        ``policy_gradient_steps`` Adam steps on the surrogate, stopping early beyond ``target_kl``. A non-finite
        gradient at any step undoes the earlier steps (actor and optimizer state) before it raises.

        :return: KL
        """
        kl_div = 0.0
        params_before = th.nn.utils.parameters_to_vector(actor_params).detach().clone()
        optimizer_state_before = copy.deepcopy(self.actor_optimizer.state_dict())
        for _ in range(self.policy_gradient_steps):
            objective, _ = surrogate()
            gradients = th.autograd.grad(-objective, actor_params)
            flat_gradient = th.cat([g.flatten() for g in gradients])
            if not bool(th.isfinite(flat_gradient).all()):
                copy_flat_into(actor_params, params_before)
                self.actor_optimizer.load_state_dict(optimizer_state_before)
            _check_finite(flat_gradient.cpu().numpy(), "policy gradient", self.num_timesteps)
            for param, gradient in zip(actor_params, gradients, strict=True):
                param.grad = gradient
            self.actor_optimizer.step()
            with th.no_grad():
                kl_div = kl_divergence(self.policy.get_distribution(observations), old_distribution).mean().item()
            if kl_div > self.target_kl:
                break
        return kl_div

    def _time_ordered(self) -> RolloutBufferSamples:
        """
        The whole batch in the rollout buffer's env-major order (after ``get()``), in which contiguous slices are time
        segments of one env: the segments of nu="auto" and the folds of eta_mode="optimal".
        """
        return self.rollout_buffer._get_samples(np.arange(self.rollout_buffer.buffer_size * self.n_envs))

    def _ppo_step(
        self,
        actor_params: list[nn.Parameter],
        rollout_data: RolloutBufferSamples,
        eta: th.Tensor,
        taylor_advantages: th.Tensor,
        nu: float,
        replay_observations: th.Tensor | None,
        old_distribution: Distribution,
    ) -> float:
        """
        PPO's update (SB3's ``PPO.train``) with Q-Prop's estimator: ``n_epochs`` over shuffled minibatches of
        ``batch_size``, each minimising

            -[mean(min(ratio l, clip(ratio) l)) + c mean(eta Q_w(s, mu_theta(s)))] - ent_coef H + vf_coef MSE(V_phi, R)

        (with nu != 0 the on-policy part weighed by 1 - nu and nu c mean_replay[Q_w(s, mu_theta(s))] added, on the
        minibatch's share of the replay states), gradient norm clipped to ``max_grad_norm`` over actor and V_phi.
        l = A_hat - eta A_bar, eta and A_bar come from this iteration's critic, computed once for the batch; l is
        standardised per minibatch, as SB3's PPO standardises the advantage, and c is then the same 1 / std, so the
        first minibatch's gradient (ratio 1) is Q-Prop's estimator on it, times c. Across epochs only the ratio
        changes. The clipping bounds the likelihood-ratio term only: the analytic (and off-policy) term keeps pulling
        mu_theta along grad_a Q_w in every epoch, unclipped, and only ``target_kl``'s early stop (1.5 ``target_kl``
        of approximate KL, as SB3's) or the number of epochs bounds how far it moves the policy.

        :return: the KL divergence between the old and the new policy on the batch
        """
        value_params = self.policy.value_parameters()
        params = actor_params + value_params
        optimizers = [self.actor_optimizer, self.policy.optimizer]
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        consistent = self.analytic_scaling == "consistent"
        n_samples = len(rollout_data.advantages)
        n_minibatches = -(-n_samples // self.batch_size)
        replay_groups = replay_observations.tensor_split(n_minibatches) if replay_observations is not None else None
        losses: dict[str, list[float]] = {"pg": [], "value": [], "entropy": [], "clip": [], "kl": []}
        continue_training = True
        for _ in range(self.n_epochs):
            losses["kl"] = []
            indices = th.as_tensor(np.random.permutation(n_samples), device=eta.device)
            for group, minibatch in enumerate(indices.split(self.batch_size)):
                observations, actions = rollout_data.observations[minibatch], rollout_data.actions[minibatch]
                old_log_prob = rollout_data.old_log_prob[minibatch]
                normalize = self.normalize_advantage and len(minibatch) > 1
                signal, scale = learning_signal(
                    rollout_data.advantages[minibatch], taylor_advantages[minibatch], eta[minibatch], normalize, consistent
                )
                replay_group = replay_groups[group] if replay_groups is not None else None
                objective, distribution = self._surrogate(
                    observations, actions, old_log_prob, signal, eta[minibatch], scale, nu, replay_group, clip_range
                )
                log_ratio = distribution.log_prob(actions) - old_log_prob
                value_loss = F.mse_loss(rollout_data.returns[minibatch], self.policy.predict_values(observations).flatten())
                entropy_loss = -distribution.entropy().mean()  # type: ignore[union-attr]
                loss = -objective + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                with th.no_grad():
                    # http://joschu.net/blog/kl-approx.html, as SB3's PPO
                    approx_kl = ((th.exp(log_ratio) - 1) - log_ratio).mean().item()
                losses["kl"].append(approx_kl)
                if self.target_kl is not None and approx_kl > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {self._n_updates} due to reaching max kl: {approx_kl:.2f}")
                    break
                gradients = th.autograd.grad(loss, params)
                _check_finite(th.cat([g.flatten() for g in gradients]).cpu().numpy(), "PPO gradient", self.num_timesteps)
                for param, gradient in zip(params, gradients, strict=True):
                    param.grad = gradient
                th.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
                for optimizer in optimizers:
                    optimizer.step()
                    optimizer.zero_grad(set_to_none=True)
                losses["pg"].append(-objective.item())
                losses["value"].append(value_loss.item())
                losses["entropy"].append(entropy_loss.item())
                losses["clip"].append(th.mean((th.abs(th.exp(log_ratio.detach()) - 1) > clip_range).float()).item())
            if not continue_training:
                break
        self.logger.record("train/policy_gradient_loss", float(np.mean(losses["pg"])) if losses["pg"] else 0.0)
        self.logger.record("train/value_loss", float(np.mean(losses["value"])) if losses["value"] else 0.0)
        self.logger.record("train/entropy_loss", float(np.mean(losses["entropy"])) if losses["entropy"] else 0.0)
        self.logger.record("train/clip_fraction", float(np.mean(losses["clip"])) if losses["clip"] else 0.0)
        self.logger.record("train/approx_kl", float(np.mean(losses["kl"])))
        self.logger.record("train/clip_range", clip_range)
        with th.no_grad():
            return kl_divergence(self.policy.get_distribution(rollout_data.observations), old_distribution).mean().item()

    def _use_control_variate(self) -> bool:
        return self.eta_mode != "none" and self._n_qf_updates > 0

    def train(self) -> None:
        """
        One Q-Prop iteration on the collected batch: critic, control variate, policy step, value function.

        The critic and policy steps see the policy in eval mode, the mode it acted in (``collect_rollouts``): with
        dropout or batch norm in the actor, mu(s') of the TD target, A_bar and the surrogate are then deterministic
        functions of the parameters, the ratio is 1 at theta_old and the KL bound holds for the policy that acts.
        The value fit runs in train mode; it also updates the running statistics of a shared features extractor.

        With ``async_critic`` (inside ``learn()``), step 1 adopts the critic round that ran in the critic process while
        this batch was collected, then adds the batch to the replay buffer; the next round starts right after the
        policy step, on the buffer with this batch and with the updated actor.
        """
        self.policy.set_training_mode(False)
        ppo = self.policy_update == "ppo"
        self._update_learning_rate([self.policy.optimizer, self.actor_optimizer] if ppo else self.policy.optimizer)
        assert self.replay_buffer is not None

        # 1. Critic first, so that A_bar and the analytic term come from the same Q_w (README, "What differs...", item 1).
        qf_steps = round(self.qf_updates_ratio * self.n_steps * self.n_envs)
        staged = self._staged_transitions  # async_critic inside learn(): the critic trains in its own process
        if staged is not None:
            self._finish_critic_round(log=True)  # the round on the buffer up to the previous batch
            staged.flush(self.replay_buffer)
        critic_due = qf_steps > 0 and self.replay_buffer.size() * self.n_envs >= max(self.learning_starts, self.qf_batch_size)
        if critic_due and staged is None:
            qf_loss, q_mean = self._train_critic(qf_steps)
            self.logger.record("train/qf_loss", qf_loss)
            self.logger.record("train/q_mean", q_mean)

        # 2. Policy step on the full batch.
        rollout_data = next(self.rollout_buffer.get(batch_size=None))
        eta_mode = self.eta_mode if self._use_control_variate() else "none"
        if (self.nu == "auto" and self._n_qf_updates > 0) or eta_mode == "optimal":
            rollout_data = self._time_ordered()
        observations, actions = rollout_data.observations, rollout_data.actions
        advantages = rollout_data.advantages
        eta, signal, scale, taylor_adv = self._policy_batch(observations, actions, advantages, eta_mode)
        actor_params = [param for _, param in self.policy.actor_named_parameters()]
        # the off-policy term (Eq. 17) once the critic is trained; nu = 0 draws nothing from the replay buffer
        nu, replay_observations = 0.0, None
        if self.nu != 0 and self._n_qf_updates > 0:
            # states of the batches before this one (None while the buffer holds this batch only)
            replay_observations = self._replay_observations(exclude_rows=self.n_steps)
        if replay_observations is not None:
            fisher_states = None  # nu_metric="fisher" (TRPO only): the states whose KL the step bounds
            if self._nu_metric() == "fisher":
                fisher_states = [observations] + ([replay_observations] if self.replay_trust_region else [])
            nu = self._interpolation_weight(rollout_data, signal, eta, scale, replay_observations, actor_params, fisher_states)
        self._last_nu = nu
        surrogate = partial(
            self._surrogate, observations, actions, rollout_data.old_log_prob, signal, eta, scale, nu, replay_observations
        )
        with th.no_grad():
            old_distribution = copy.copy(self.policy.get_distribution(observations))
            old_replay_distribution = None
            if replay_observations is not None:
                old_replay_distribution = copy.copy(self.policy.get_distribution(replay_observations))
        if self.policy_update == "trpo":
            replay = None
            if self.replay_trust_region and replay_observations is not None:
                replay = (replay_observations, old_replay_distribution)
            success, kl_div = self._trpo_step(actor_params, surrogate, old_distribution, replay)
            self.logger.record("train/is_line_search_success", float(success))
        elif self.policy_update == "adam":
            kl_div = self._adam_step(actor_params, surrogate, old_distribution, observations)
        else:  # PPO's epochs, V_phi in the same loss
            kl_div = self._ppo_step(actor_params, rollout_data, eta, taylor_adv, nu, replay_observations, old_distribution)
        self.logger.record("train/nu", nu)
        if old_replay_distribution is not None:
            with th.no_grad():
                new_replay_distribution = self.policy.get_distribution(replay_observations)
                kl_replay = kl_divergence(new_replay_distribution, old_replay_distribution).mean().item()
            self.logger.record("train/kl_divergence_replay", kl_replay)
        if critic_due and staged is not None:
            # the next round (buffer with this batch, actor after this step) runs while the next batch is collected
            self._start_critic_round(qf_steps)

        # 3. Value function V_phi on the batch's returns (as sb3-contrib TRPO), in train mode; with PPO, in its loss.
        self.policy.set_training_mode(True)
        value_losses = []
        for _ in range(0 if ppo else self.n_value_updates):
            for batch in self.rollout_buffer.get(self.batch_size):
                value_loss = F.mse_loss(batch.returns, self.policy.predict_values(batch.observations).flatten())
                self.policy.optimizer.zero_grad()
                value_loss.backward()
                self.policy.optimizer.step()
                value_losses.append(value_loss.item())
        if staged is not None and self.num_timesteps >= self._total_timesteps:
            self._finish_critic_round(log=False)  # the last iteration of learn(): its round ends before learn() returns

        self._n_updates += 1
        stats = control_variate_stats(advantages, taylor_adv, eta)
        if eta_mode == "optimal":
            folds = fold_index(len(eta), OPTIMAL_ETA_FOLDS, eta.device)
            per_fold = eta.new_zeros(OPTIMAL_ETA_FOLDS).index_add(0, folds, eta) / th.bincount(folds)
            self.logger.record("train/eta_optimal_mean", per_fold.mean().item())
            self.logger.record("train/eta_optimal_std", per_fold.std().item())
        self.logger.record("train/eta_active_fraction", stats.active_fraction)
        self.logger.record("train/corr_adv_taylor", stats.correlation)
        self.logger.record("train/cv_variance_ratio", stats.variance_ratio)
        self.logger.record("train/kl_divergence", kl_div)
        if not ppo:
            self.logger.record("train/value_loss", float(np.mean(value_losses)) if value_losses else 0.0)
        self.logger.record(
            "train/explained_variance",
            explained_variance(self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten()),
        )
        self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_qf_updates", self._n_qf_updates, exclude="tensorboard")
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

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
        if not _is_weight(nu):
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
        self._estimate_replay_observations = self._replay_observations() if nu > 0 else None
        return self._batch_policy_gradient(eta_mode, nu)

    def _batch_policy_gradient(self, eta_mode: str, nu: float = 0.0) -> dict[str, th.Tensor]:
        """:return: the gradient of the surrogate at the current parameters on the batch in the rollout buffer"""
        self.policy.set_training_mode(False)  # as in train()'s policy step
        replay_observations = None
        if nu > 0:
            replay_observations = self._estimate_replay_observations
            if replay_observations is None:
                replay_observations = self._estimate_replay_observations = self._replay_observations()
        rollout_data = next(self.rollout_buffer.get(batch_size=None))
        if eta_mode == "optimal":
            rollout_data = self._time_ordered()
        eta, signal, scale, _ = self._policy_batch(
            rollout_data.observations, rollout_data.actions, rollout_data.advantages, eta_mode
        )
        named_params = self.policy.actor_named_parameters()
        objective, _ = self._surrogate(
            rollout_data.observations,
            rollout_data.actions,
            rollout_data.old_log_prob,
            signal,
            eta,
            scale,
            nu,
            replay_observations,
        )
        gradients = _gradients(objective, [param for _, param in named_params])
        return {name: gradient.detach() for (name, _), gradient in zip(named_params, gradients, strict=True)}

    def _excluded_save_params(self) -> list[str]:
        # whether the fused critic works is a property of the torch that runs the model, not of the model
        excluded = ["qf_optimizer", "actor_optimizer", "_fused_critic_works", "_estimate_replay_observations"]
        # async_critic's process, held-back transitions and timings belong to a learn() call, not to the model
        excluded += ["_critic_process", "_staged_transitions", "_async_critic_stats"]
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
        self._staged_transitions = StagedTransitions()
        try:
            return learn()
        finally:
            staged, self._staged_transitions = self._staged_transitions, None
            try:
                self._close_critic_process()
            finally:  # also after a second KeyboardInterrupt during the stop: the process's round is never adopted
                if self.replay_buffer is not None:
                    staged.flush(self.replay_buffer)  # a batch cut short (a callback stopped learn(), an error)


def _new_async_critic_stats() -> dict[str, Any]:
    """:return: the timings of async_critic's rounds: rounds, seconds waited for them, their seconds, process start-up"""
    return {"rounds": 0, "wait_seconds": 0.0, "round_seconds": 0.0, "startup_seconds": None}


def _gradients(output: th.Tensor, params: list[nn.Parameter]) -> list[th.Tensor]:
    """:return: d output / d param for each of ``params``, zeros for the parameters ``output`` does not use"""
    gradients = th.autograd.grad(output, params, allow_unused=True)
    return [th.zeros_like(param) if gradient is None else gradient for param, gradient in zip(params, gradients, strict=True)]


def _flat_gradient(output: th.Tensor, params: list[nn.Parameter]) -> th.Tensor:
    """:return: :func:`_gradients` as one flat vector"""
    return th.cat([gradient.flatten() for gradient in _gradients(output, params)])


def _evenly_spaced(length: int, count: int) -> th.Tensor:
    """:return: ``min(length, count)`` evenly spaced indices into ``range(length)``"""
    return th.linspace(0, length - 1, min(length, count)).round().long()


def _is_weight(value: Any) -> bool:
    """:return: whether ``value`` is a number in [0, 1] (not a bool; NaN is not)"""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and 0 <= value <= 1


def _is_number(value: Any) -> bool:
    """:return: whether ``value`` is a real number (not a bool)"""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _is_count(value: Any) -> bool:
    """:return: whether ``value`` is an integer >= 1 (not a bool)"""
    return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and value >= 1


def _check_finite(values: np.ndarray, what: str, num_timesteps: int) -> None:
    if not np.all(np.isfinite(values)):
        raise ValueError(
            f"QProp: non-finite {what} (NaN or inf) at timestep {num_timesteps}. "
            "The update was stopped before any parameter was changed by it; check the environment "
            "(or wrap it in VecCheckNan to find the source)."
        )


def _check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    if not isinstance(action_space, spaces.Box):
        raise ValueError(
            f"QProp supports continuous (Box) action spaces only, got {action_space}: the control variate needs "
            "grad_a Q(s, a) and a Gaussian policy."
        )
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(f"QProp supports Box observation spaces only, got {observation_space}")


class _MeanActions(nn.Module):
    """mu_theta(s) of a policy as a module's forward pass, for ``torch.func.functional_call``"""

    def __init__(self, policy: QPropPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.policy.mean_actions(observations)
