"""
One round of critic training (paper Eq. 13), as a function of the policy, the critic's optimizer and the replay buffer.

``QProp.train_critic`` and the synchronous critic (:mod:`sb3_qprop.common.critic_runner`) call it in the main process;
with ``QProp(async_critic=True)`` the critic process (:mod:`sb3_qprop.common.async_critic`) calls it on its copies of
the same state, so that both paths run the same code.
"""

import copy
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_qprop.common.critic import QNetwork, ensemble_critic_update, polyak_lerp_
from sb3_qprop.common.fast_critic import FusedCriticTrainer


class CriticPolicy(Protocol):
    """What the critic's training needs of a policy (``sb3_qprop.QPropPolicy`` has it): critics, targets, mu(s)."""

    qf: QNetwork

    def q_networks(self) -> list[QNetwork]: ...

    def q_target_networks(self) -> list[QNetwork]: ...

    def mean_actions(self, obs: th.Tensor) -> th.Tensor: ...

    def state_dict(self) -> dict[str, Any]: ...

    def set_training_mode(self, mode: bool) -> None: ...


@dataclass(frozen=True)
class CriticSettings:
    """
    The hyperparameters of a critic round.

    :param batch_size: minibatch size (``qf_batch_size``)
    :param gamma: discount of the TD target (where the replay buffer gives no per-sample ``discounts``)
    :param tau: Polyak coefficient of the target networks
    :param target_policy_noise: TD3's target policy smoothing, in units of the action space's half-range (0: none)
    :param target_noise_clip: the noise is clipped to +- this many half-ranges
    :param action_low: lower bounds of the action space
    :param action_high: upper bounds of the action space
    """

    batch_size: int
    gamma: float
    tau: float
    target_policy_noise: float
    target_noise_clip: float
    action_low: np.ndarray
    action_high: np.ndarray


def target_policy_noise(actions: th.Tensor, settings: CriticSettings) -> th.Tensor:
    """TD3's target policy smoothing: clip(N(0, sigma), -c, c), in units of the action space's half-range."""
    bounds = (settings.action_low, settings.action_high)
    low, high = (th.as_tensor(bound, dtype=actions.dtype, device=actions.device) for bound in bounds)
    clip = settings.target_noise_clip
    noise = (th.randn_like(actions) * settings.target_policy_noise).clamp(-clip, clip)
    return noise * (high - low) / 2


def train_critic(
    policy: CriticPolicy,
    optimizer: th.optim.Optimizer,
    replay_buffer: ReplayBuffer,
    vec_normalize_env: VecNormalize | None,
    settings: CriticSettings,
    gradient_steps: int,
    fused: bool,
    num_timesteps: int,
) -> tuple[float, float]:
    """
    DDPG-style critic training (Eq. 13): y = r + discount (1 - done) Q_target(s', mu_theta(s')), MSE, Adam,
    Polyak update of the target after every step. The discount is gamma, or the samples' ``discounts``
    (gamma^n) where the replay buffer gives them, as SB3's ``NStepReplayBuffer`` does (as in TD3).

    The policy does not change during critic training, so all minibatches of a chunk are drawn in one
    ``ReplayBuffer.sample`` call (i.i.d. with replacement, as separate calls would be; numpy's global RNG) and the
    target actions mu_theta(s') are computed for the whole chunk up front. With ``fused`` the steps run through
    :class:`FusedCriticTrainer`, which computes the same updates faster (the caller checks that it applies).

    If the loss or the parameters are not finite at the end of the round, it raises a ValueError and leaves
    the critic, its target and its optimizer as they were before the round.

    :param policy: holds the critics (``q_networks()``), their targets and the actor mean network (in eval mode)
    :param optimizer: the critics' optimizer
    :param vec_normalize_env: the observations and rewards are normalised with its statistics at sample time
    :param fused: train through :class:`FusedCriticTrainer`
    :param num_timesteps: the model's timestep, for the error message
    :return: mean critic loss over the steps, and mean Q_w(s, a) over the last chunk after training
    """
    qf = policy.qf
    qfs, qf_targets = policy.q_networks(), policy.q_target_networks()
    trainer, state_before = None, None
    if fused:
        trainer = FusedCriticTrainer(qfs, qf_targets, optimizer, settings.tau)  # works on copies until write_back
    else:  # autograd changes the modules in place: keep what undoes a diverged round
        state_before = copy.deepcopy(
            ([q.state_dict() for q in qfs], [q.state_dict() for q in qf_targets], optimizer.state_dict())
        )
    qf_params = [param for network in qfs for param in network.parameters()]
    qf_target_params = [param for network in qf_targets for param in network.parameters()]
    losses, td_errors = [], []
    batch_size = settings.batch_size
    # Bound the memory of one chunk to about 64k transitions.
    chunk_steps = max(1, 65_536 // batch_size)
    remaining = gradient_steps
    while remaining > 0:
        steps = min(remaining, chunk_steps)
        remaining -= steps
        data = replay_buffer.sample(steps * batch_size, env=vec_normalize_env)
        observations, next_observations = data.observations.float(), data.next_observations.float()
        actions, rewards, dones = data.actions.float(), data.rewards.float(), data.dones.float()
        discounts = getattr(data, "discounts", None)  # gamma^n per sample from an n-step buffer (SB3 >= 2.6)
        with th.no_grad():
            # in pieces of 1024 states, whose activations stay in cache (faster than one pass over the chunk)
            next_mean_actions = th.cat([policy.mean_actions(piece) for piece in next_observations.split(1024)])
            if settings.target_policy_noise > 0:
                next_mean_actions += target_policy_noise(next_mean_actions, settings)
            not_done_discounts = (settings.gamma if discounts is None else discounts.float()) * (1.0 - dones)
        if trainer is not None:  # the fused trainer takes the critic's input features, as QNetwork.forward makes them
            critic_observations, critic_next_observations = qf.preprocess(observations), qf.preprocess(next_observations)
        else:
            critic_observations, critic_next_observations = observations, next_observations
        columns = (critic_observations, actions, rewards, critic_next_observations, next_mean_actions, not_done_discounts)
        # the minibatches as views, one step at a time (made all at once, thousands of live tensors would set off
        # Python's full garbage collections, each a pass over every object of the process)
        stacked = [column.view(steps, batch_size, -1) for column in columns]
        for step in range(steps):
            minibatch = [column[step] for column in stacked]
            if trainer is not None:
                td_errors.append(trainer(*minibatch))
            else:
                losses.append(ensemble_critic_update(qfs, qf_targets, optimizer, *minibatch))
                polyak_lerp_(qf_target_params, qf_params, settings.tau)
    # the MSE of every step, averaged (equal minibatch sizes)
    mean_loss = (th.cat(td_errors).square().mean() if td_errors else th.stack(losses).mean()).item()
    if trainer is not None:
        parameters_finite = trainer.is_finite()
    else:
        parameters_finite = bool(th.isfinite(th.nn.utils.parameters_to_vector(qf_params + qf_target_params)).all())
    if not (np.isfinite(mean_loss) and parameters_finite):
        if state_before is not None:
            for network, state in zip([*qfs, *qf_targets], [*state_before[0], *state_before[1]], strict=True):
                network.load_state_dict(state)
            optimizer.load_state_dict(state_before[2])
            optimizer.zero_grad(set_to_none=True)
        raise ValueError(
            f"QProp: the critic loss is not finite (NaN or inf) at timestep {num_timesteps}: Q_w diverged. "
            "The critic, its target and its optimizer were left as they were before this round of critic training. "
            "Lower qf_learning_rate, or normalise the rewards (VecNormalize)."
        )
    if trainer is not None:
        trainer.write_back()
    with th.no_grad():
        q_mean = qf(observations[:1024], actions[:1024]).mean().item()
    return mean_loss, q_mean
