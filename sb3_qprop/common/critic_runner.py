"""
Where and when the critic Q_w trains (Eq. 13), behind one interface: :class:`SynchronousCritic` trains it in this
process just before the policy step (Algorithm 1's order); :class:`AsynchronousCritic` trains it in a process of its
own (:mod:`sb3_qprop.common.async_critic`) while the next batch is collected.

The algorithm calls, each iteration: :meth:`CriticRunner.transitions_buffer` while it collects (where the transitions
go), :meth:`~CriticRunner.before_policy_step` (the critic that the policy step will use is ready after it),
:meth:`~CriticRunner.after_policy_step`, and at the end of ``learn()`` :meth:`~CriticRunner.finish` and
:meth:`~CriticRunner.close`. A round is described by a :class:`CriticRound`, which the algorithm plans when asked
(None: no round is due); each round that ends is reported as a :class:`RoundReport`.
"""

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_qprop.common.async_critic import CriticProcess, StagedTransitions
from sb3_qprop.common.critic_training import CriticPolicy, CriticSettings, train_critic


class CriticRound(NamedTuple):
    """
    One round of critic training: ``gradient_steps`` steps on minibatches of ``replay_buffer`` (normalised by
    ``vec_normalize_env``), training ``policy``'s critics and their targets with ``optimizer``.

    :param fused: train through the fused trainer (:mod:`sb3_qprop.common.fast_critic`)
    :param num_timesteps: the env steps so far, for the error message of a diverged critic
    """

    policy: CriticPolicy
    optimizer: th.optim.Optimizer
    replay_buffer: ReplayBuffer
    vec_normalize_env: VecNormalize | None
    settings: CriticSettings
    fused: bool
    gradient_steps: int
    num_timesteps: int


class RoundReport(NamedTuple):
    """
    A round that ended: its gradient steps, and the values to log: ``train/qf_loss``, the mean critic loss over the
    steps, ``train/q_mean``, the mean Q_w(s, a) after it, ``train/critic_round_time``, its seconds (in the critic
    process, where it ran there), and for a round in the critic process ``train/critic_wait_time``, the seconds the
    main process waited for it.
    """

    steps: int
    logs: dict[str, float]


#: plans the round that is due now, or returns None where none is
RoundPlan = Callable[[], CriticRound | None]


def new_round_stats() -> dict[str, Any]:
    """
    :return: zero statistics of critic rounds: ``rounds``, ``round_seconds`` (their seconds, where they ran),
        ``wait_seconds`` (the seconds the main process waited for rounds in the critic process) and
        ``startup_seconds`` (the critic process's, None until known)
    """
    return {"rounds": 0, "wait_seconds": 0.0, "round_seconds": 0.0, "startup_seconds": None}


class CriticRunner(ABC):
    """Where and when the critic trains."""

    @abstractmethod
    def transitions_buffer(self, replay_buffer: ReplayBuffer) -> ReplayBuffer | StagedTransitions:
        """
        :param replay_buffer: the model's replay buffer
        :return: where the transitions being collected go (``add`` is all that is called on it)
        """

    @abstractmethod
    def before_policy_step(self, replay_buffer: ReplayBuffer, plan: RoundPlan) -> RoundReport | None:
        """
        Make the critic of this iteration's policy step ready: every collected transition is in ``replay_buffer``
        afterwards, and a round that trained the critic meanwhile has been adopted.

        :param replay_buffer: the model's replay buffer
        :param plan: plans the round that is due (on the buffer with this batch), if a runner trains one here
        :return: the round that ended here, if one did
        """

    @abstractmethod
    def after_policy_step(self, plan: RoundPlan) -> None:
        """
        Called after the policy step (with the updated actor), before the next batch is collected.

        :param plan: plans the round that is due, if a runner starts one here
        """

    @abstractmethod
    def finish(self) -> RoundReport | None:
        """Wait for a round that is still running and adopt it; :return: its report, if there was one"""

    @abstractmethod
    def close(self, replay_buffer: ReplayBuffer | None) -> None:
        """
        Stop what runs (a running round is given up), and put every held-back transition into ``replay_buffer``.

        :param replay_buffer: the model's replay buffer (None: there is none to put them in)
        """


class SynchronousCritic(CriticRunner):
    """
    The critic trains in this process, right before the policy step, on the buffer with this batch (Algorithm 1).

    :param stats: where the rounds and their seconds add up (``new_round_stats()``; kept by the caller across runners)
    """

    def __init__(self, stats: dict[str, Any] | None = None):
        #: the rounds, and their seconds
        self.stats = new_round_stats() if stats is None else stats

    def transitions_buffer(self, replay_buffer: ReplayBuffer) -> ReplayBuffer:
        return replay_buffer

    def before_policy_step(self, replay_buffer: ReplayBuffer, plan: RoundPlan) -> RoundReport | None:
        critic_round = plan()
        if critic_round is None:
            return None
        start = time.perf_counter()
        loss, q_mean = run_round(critic_round)
        seconds = time.perf_counter() - start
        self.stats["rounds"] += 1
        self.stats["round_seconds"] += seconds
        logs = {"train/qf_loss": loss, "train/q_mean": q_mean, "train/critic_round_time": seconds}
        return RoundReport(critic_round.gradient_steps, logs)

    def after_policy_step(self, plan: RoundPlan) -> None:
        pass

    def finish(self) -> None:
        return None

    def close(self, replay_buffer: ReplayBuffer | None) -> None:
        pass


def run_round(critic_round: CriticRound) -> tuple[float, float]:
    """
    Run ``critic_round`` in this process (:func:`~sb3_qprop.common.critic_training.train_critic`).

    :return: mean critic loss over the steps, and mean Q_w(s, a) over the last chunk after training
    """
    return train_critic(
        critic_round.policy,
        critic_round.optimizer,
        critic_round.replay_buffer,
        critic_round.vec_normalize_env,
        critic_round.settings,
        critic_round.gradient_steps,
        critic_round.fused,
        critic_round.num_timesteps,
    )


class AsynchronousCritic(CriticRunner):
    """
    The critic trains in a process of its own (:class:`~sb3_qprop.common.async_critic.CriticProcess`, started at the
    first round) while the next batch is collected: the round planned after the policy step of iteration k (on the
    buffer up to batch k, with the actor after that step) is adopted before the policy step of iteration k + 1. While
    it runs, the transitions being collected are held back (:class:`StagedTransitions`) and join the buffer once it
    has ended. The round's seed comes from numpy's global generator (the model's seed), so the same seed gives the same
    rounds.

    :param start_method: the critic process's multiprocessing start method
    :param stats: where the timings of the rounds add up (``new_round_stats()``; kept by the caller across runners)
    """

    def __init__(self, start_method: str, stats: dict[str, Any] | None = None):
        self.start_method = start_method
        #: the timings of the rounds: rounds, seconds waited for them, their seconds, the process's start-up seconds
        self.stats = new_round_stats() if stats is None else stats
        #: the critic process, from the first round on
        self.process: CriticProcess | None = None
        #: the transitions held back while a round reads the replay buffer
        self.staged = StagedTransitions()
        self._round: CriticRound | None = None  # the running round

    def transitions_buffer(self, replay_buffer: ReplayBuffer) -> StagedTransitions:
        return self.staged

    def before_policy_step(self, replay_buffer: ReplayBuffer, plan: RoundPlan) -> RoundReport | None:
        report = self.finish()  # the round on the buffer up to the previous batch
        self.staged.flush(replay_buffer)
        return report

    def after_policy_step(self, plan: RoundPlan) -> None:
        critic_round = plan()
        if critic_round is None:
            return
        if self.process is None:
            self.process = CriticProcess(
                critic_round.policy,
                critic_round.optimizer,
                critic_round.replay_buffer,
                critic_round.settings,
                critic_round.fused,
                self.start_method,
            )
        seed = int(np.random.randint(2**31 - 1))
        self.process.start_round(
            critic_round.policy,
            critic_round.optimizer,
            seed,
            critic_round.gradient_steps,
            critic_round.replay_buffer,
            critic_round.vec_normalize_env,
            critic_round.num_timesteps,
        )
        self._round = critic_round

    def finish(self) -> RoundReport | None:
        """
        Wait for the running round (if any) and copy its critic, target and Adam state into the round's policy and
        optimizer. An error of the round (a diverged critic, an exception) is raised here, with the critic process's
        traceback as its cause; the critic is then left as it was before the round.
        """
        process, critic_round = self.process, self._round
        if process is None or not process.busy or critic_round is None:
            return None
        start = time.perf_counter()
        try:
            result = process.wait()
        finally:
            self._round = None  # ended, with its result or its error
        wait_seconds = time.perf_counter() - start
        process.adopt(critic_round.policy, critic_round.optimizer)
        self.stats["rounds"] += 1
        self.stats["wait_seconds"] += wait_seconds
        self.stats["round_seconds"] += result.seconds
        if process.startup_seconds is not None:
            self.stats["startup_seconds"] = process.startup_seconds
        logs = {
            "train/qf_loss": result.loss,
            "train/q_mean": result.q_mean,
            "train/critic_wait_time": wait_seconds,
            "train/critic_round_time": result.seconds,
        }
        return RoundReport(result.steps, logs)

    def close(self, replay_buffer: ReplayBuffer | None) -> None:
        """Stop the critic process (terminating a running round) and wait until it is gone; then flush the held-back
        transitions, also after a second KeyboardInterrupt during the stop (the process's round is never adopted)."""
        process, self.process = self.process, None
        try:
            if process is not None:
                process.close()
        finally:
            if replay_buffer is not None:
                self.staged.flush(replay_buffer)
