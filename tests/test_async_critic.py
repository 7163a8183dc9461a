"""
async_critic: the critic trained in its own process while the next batch is collected.

What is checked: a round in the critic process computes exactly what the synchronous round computes from the same state
and draws; the order of the iteration (one batch of lag, the actor of the round's start); the same seed gives the same
parameters (also across start methods and split learn() calls); errors of the critic process surface with their
message; no process is left after learn() returns or raises (KeyboardInterrupt included), or after the model is
garbage collected; save/load.
"""

import copy
import gc
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_qprop import QProp, QPropPolicy
from sb3_qprop.common.async_critic import CriticProcess, _process_exists
from sb3_qprop.qprop import qprop as qprop_module

# fork starts the critic process in milliseconds; spawn (the default) is tested once, end to end
SMALL = dict(
    n_steps=64,
    batch_size=32,
    learning_starts=64,
    buffer_size=10_000,
    qf_updates_ratio=0.5,
    async_critic=True,
    async_critic_start_method="fork",
)


def _params(model: QProp) -> dict[str, th.Tensor]:
    return {name: value.clone() for name, value in model.policy.state_dict().items()}


def _assert_equal_params(first: dict[str, th.Tensor], second: dict[str, th.Tensor]) -> None:
    assert first.keys() == second.keys()
    for name in first:
        assert th.equal(first[name], second[name]), name


def _critic_state(model: QProp) -> dict:
    critic = {name: value.clone() for name, value in model.policy.state_dict().items() if name.startswith("qf")}
    return {"critic": critic, "optimizer": copy.deepcopy(model.qf_optimizer.state_dict()["state"])}


def _assert_same_critic_state(first: dict, second: dict) -> None:
    _assert_equal_params(first["critic"], second["critic"])
    assert first["optimizer"].keys() == second["optimizer"].keys()
    for index, state in first["optimizer"].items():
        for key, value in state.items():
            assert th.equal(value, second["optimizer"][index][key]), (index, key)


class ProcessSpy(BaseCallback):
    """Remembers the critic processes that ran during learn(), and can raise or stop learn() at a given step."""

    def __init__(self, raise_at: int | None = None, error: BaseException | None = None, stop_at: int | None = None):
        super().__init__()
        self.processes: list[multiprocessing.process.BaseProcess] = []
        self.raise_at, self.error, self.stop_at = raise_at, error, stop_at

    def _on_step(self) -> bool:
        critic_process = self.model._critic_process
        if critic_process is not None and critic_process.process not in self.processes:
            self.processes.append(critic_process.process)
        if self.raise_at is not None and self.model.num_timesteps >= self.raise_at:
            assert self.error is not None
            raise self.error
        return self.stop_at is None or self.model.num_timesteps < self.stop_at


def _assert_gone(processes: list) -> None:
    assert processes, "no critic process ran"
    for process in processes:
        assert not process.is_alive() and process.exitcode is not None
    assert not [child for child in multiprocessing.active_children() if child.name == "QProp critic"]


# ------------------------------------------------------------------ the round itself


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        dict(fused_critic=False),
        dict(policy_kwargs=dict(n_critics=2), target_policy_noise=0.2),
        dict(replay_buffer_class=NStepReplayBuffer, replay_buffer_kwargs=dict(n_steps=3)),
        dict(env="vec_normalize", qf_batch_size=512),  # three chunks of 128 steps, normalised at sample time
    ],
    ids=["fused", "autograd", "twin_smoothing", "n_step", "vec_normalize_chunks"],
)
def test_round_in_critic_process_equals_train_critic(kwargs):
    """
    From the same critic, target, Adam state, actor, replay buffer and VecNormalize statistics, and with the same seed,
    a round in the critic process gives bit for bit the critic, target, Adam state, loss and mean Q of ``_train_critic``.
    """
    kwargs = dict(kwargs)
    env = kwargs.pop("env", "Pendulum-v1")
    if env == "vec_normalize":
        env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=2, seed=0))
    model = QProp("MlpPolicy", env, seed=0, **{**SMALL, "async_critic": False, **kwargs})
    model.learn(640)  # a trained critic with Adam state, a replay buffer, running VecNormalize statistics
    before = _critic_state(model)
    process = CriticProcess(
        model.policy, model.qf_optimizer, model.replay_buffer, model._critic_settings(), model._use_fused_critic(), "fork"
    )
    try:
        process.start_round(model.policy, model.qf_optimizer, 123, 300, model.replay_buffer, model._vec_normalize_env, 640)
        result = process.wait()
        _assert_same_critic_state(_critic_state(model), before)  # nothing changes in the model until adopt()
        process.adopt(model.policy, model.qf_optimizer)
        in_process = _critic_state(model)
    finally:
        process.close()
    assert not process.process.is_alive()

    model.policy.load_state_dict({**model.policy.state_dict(), **before["critic"]})
    model.qf_optimizer.load_state_dict({**model.qf_optimizer.state_dict(), "state": copy.deepcopy(before["optimizer"])})
    np.random.seed(123)
    th.manual_seed(123)
    loss, q_mean = model._train_critic(300)
    assert (result.loss, result.q_mean, result.steps) == (loss, q_mean, 300)
    _assert_same_critic_state(in_process, _critic_state(model))
    assert not _params_equal(before["critic"], in_process["critic"])  # the round did train


def _params_equal(first: dict[str, th.Tensor], second: dict[str, th.Tensor]) -> bool:
    return all(th.equal(first[name], second[name]) for name in first)


def test_one_iteration_of_lag():
    """
    The policy step of iteration k sees the critic of k - 1 rounds, and round k trains on the buffer with batch k and
    with the actor after the policy step of iteration k.
    """
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    seen = []  # per policy step: critic updates so far, replay buffer size
    rounds = []  # per round: replay buffer size, actor state at its start
    policy_batch, start_round = model._policy_batch, model._start_critic_round

    def spy_policy_batch(*args, **kwargs):
        seen.append((model._n_qf_updates, model.replay_buffer.size()))
        return policy_batch(*args, **kwargs)

    def actor() -> dict[str, th.Tensor]:
        return {name: param.detach().clone() for name, param in model.policy.actor_named_parameters()}

    def spy_start_round(gradient_steps: int) -> None:
        rounds.append((model.replay_buffer.size(), actor()))
        start_round(gradient_steps)

    model._policy_batch, model._start_critic_round = spy_policy_batch, spy_start_round
    model.learn(4 * 64)
    assert seen == [(0, 64), (32, 128), (64, 192), (96, 256)]  # synchronous: (32, 64), (64, 128), ...
    assert [size for size, _ in rounds] == [64, 128, 192, 256]
    assert model._n_qf_updates == 4 * 32  # the last round ended before learn() returned
    assert model._critic_process is None
    _assert_equal_params(rounds[-1][1], actor())  # the last round used the actor after the last policy step
    assert not _params_equal(rounds[-2][1], actor())


# ------------------------------------------------------------------ same seed, same result


def test_same_seed_same_result():
    def run(seed: int) -> dict[str, th.Tensor]:
        return _params(QProp("MlpPolicy", "Pendulum-v1", seed=seed, **SMALL).learn(5 * 64))

    first = run(3)
    _assert_equal_params(first, run(3))
    assert not _params_equal(first, run(4))
    synchronous = _params(QProp("MlpPolicy", "Pendulum-v1", seed=3, **{**SMALL, "async_critic": False}).learn(5 * 64))
    assert not _params_equal(first, synchronous)  # the lag changes the run


def test_learn_in_two_calls_same_as_one():
    """The last round of a learn() call ends before it returns; the next call's first policy step uses that critic."""
    once = QProp("MlpPolicy", "Pendulum-v1", seed=5, **SMALL).learn(4 * 64)
    twice = QProp("MlpPolicy", "Pendulum-v1", seed=5, **SMALL)
    twice.learn(2 * 64)
    twice.learn(2 * 64, reset_num_timesteps=False)
    _assert_equal_params(_params(once), _params(twice))
    assert once._n_qf_updates == twice._n_qf_updates == 4 * 32


def test_spawn_gives_the_fork_result():
    """The default start method, end to end: the same parameters as with fork (the start method changes nothing)."""
    assert QProp("MlpPolicy", "Pendulum-v1", async_critic=True).async_critic_start_method == "spawn"
    spy = ProcessSpy()
    spawned = QProp("MlpPolicy", "Pendulum-v1", seed=1, **{**SMALL, "async_critic_start_method": "spawn"})
    spawned.learn(3 * 64, callback=spy)
    forked = QProp("MlpPolicy", "Pendulum-v1", seed=1, **SMALL).learn(3 * 64)
    _assert_equal_params(_params(spawned), _params(forked))
    _assert_gone(spy.processes)
    assert spawned._async_critic_stats["rounds"] == 3 and spawned._async_critic_stats["startup_seconds"] > 0


# ------------------------------------------------------------------ errors and the process's lifetime


def test_no_process_after_learn():
    spy = ProcessSpy()
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL).learn(3 * 64, callback=spy)
    assert len(spy.processes) == 1  # one process per learn() call
    _assert_gone(spy.processes)
    assert model._critic_process is None and model._staged_transitions is None
    assert model.replay_buffer.size() == 3 * 64


class FailingInCriticProcess(QPropPolicy):
    """A policy whose mean network raises in any process but the one that created it: an error inside a critic round."""

    main_pid: int | None = None

    def mean_actions(self, obs: th.Tensor) -> th.Tensor:
        if os.getpid() != self.main_pid:
            raise RuntimeError("injected failure in the critic process")
        return super().mean_actions(obs)


def test_exception_in_critic_process_surfaces(monkeypatch):
    monkeypatch.setattr(FailingInCriticProcess, "main_pid", os.getpid())
    spy = ProcessSpy()
    model = QProp(FailingInCriticProcess, "Pendulum-v1", seed=0, **SMALL)
    before = _critic_state(model)
    with pytest.raises(RuntimeError, match="injected failure in the critic process") as error:
        model.learn(4 * 64, callback=spy)
    assert "in the critic process" in str(error.value.__cause__) and "mean_actions" in str(error.value.__cause__)
    assert model.num_timesteps == 2 * 64  # raised at the synchronisation after the first round
    _assert_gone(spy.processes)
    _assert_same_critic_state(_critic_state(model), before)  # the failed round changed nothing
    assert model._n_qf_updates == 0
    assert model.replay_buffer.size() == 2 * 64  # the batch held back during the round is in the buffer


class SlowInCriticProcess(QPropPolicy):
    """A policy whose mean network hangs in any process but the one that created it: a critic round that never ends."""

    main_pid: int | None = None

    def mean_actions(self, obs: th.Tensor) -> th.Tensor:
        if os.getpid() != self.main_pid:
            time.sleep(600)
        return super().mean_actions(obs)


class KillCriticProcess(BaseCallback):
    """SIGKILLs the critic process at a step (as the kernel's OOM killer would), once its round has ended or not."""

    def __init__(self, at: int, after_round: bool):
        super().__init__()
        self.at, self.after_round, self.process = at, after_round, None

    def _on_step(self) -> bool:
        critic_process = self.model._critic_process
        if self.model.num_timesteps == self.at:
            if self.after_round:
                assert critic_process._connection.poll(60)  # the round's answer is in the pipe (not read yet)
            self.process = critic_process.process
            os.kill(self.process.pid, signal.SIGKILL)
        return True


@pytest.mark.parametrize("after_round", [False, True], ids=["during_round", "between_rounds"])
def test_killed_critic_process_surfaces(monkeypatch, after_round):
    """Killed during a round: the wait for it raises. Killed after its round: the start of the next one raises."""
    policy = "MlpPolicy"
    if not after_round:
        monkeypatch.setattr(SlowInCriticProcess, "main_pid", os.getpid())
        policy = SlowInCriticProcess
    # during the collection of batch 2 (round 1 hangs) or of batch 3 (round 2 has ended)
    killer = KillCriticProcess(at=(2 if after_round else 1) * 64 + 10, after_round=after_round)
    model = QProp(policy, "Pendulum-v1", seed=0, **SMALL)
    with pytest.raises(RuntimeError, match=f"critic process exited with code {-signal.SIGKILL}"):
        model.learn(4 * 64, callback=killer)
    assert model.num_timesteps == (3 if after_round else 2) * 64  # at the synchronisation after the kill
    _assert_gone([killer.process])
    assert model._n_qf_updates == (2 * 32 if after_round else 0)
    assert model._critic_process is None


def test_diverging_critic_surfaces():
    """The non-finite check of the critic round, in the critic process: the synchronous path's error and guarantees."""
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(2 * 64)
    model.replay_buffer.rewards[10] = np.inf  # the buffer is in shared memory; sampled by the next round
    before, n_qf_updates, spy = _critic_state(model), model._n_qf_updates, ProcessSpy()
    with pytest.raises(ValueError, match=r"critic loss is not finite .* left as they were before this round"):
        model.learn(2 * 64, callback=spy, reset_num_timesteps=False)
    assert model.num_timesteps == 4 * 64  # raised at the synchronisation after the round
    _assert_same_critic_state(_critic_state(model), before)
    assert model._n_qf_updates == n_qf_updates
    _assert_gone(spy.processes)


@pytest.mark.parametrize("error", [KeyboardInterrupt(), ValueError("from a callback")], ids=["interrupt", "exception"])
def test_no_process_after_interrupt(error):
    """Interrupted while a round runs in the critic process: the process is terminated and the batch so far is kept."""
    spy = ProcessSpy(raise_at=2 * 64 + 10, error=error)
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    with pytest.raises(type(error)):
        model.learn(4 * 64, callback=spy)
    _assert_gone(spy.processes)
    assert model._critic_process is None and model._staged_transitions is None
    assert model.num_timesteps == 2 * 64 + 10
    assert model.replay_buffer.size() == 2 * 64 + 9  # the step the callback interrupted is not stored, as without async
    assert model._n_qf_updates == 32  # the round in flight was dropped
    model.learn(64, reset_num_timesteps=False)  # and training goes on


def test_callback_stop_ends_the_round():
    spy = ProcessSpy(stop_at=2 * 64 + 10)
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL).learn(4 * 64, callback=spy)
    _assert_gone(spy.processes)
    assert model._n_qf_updates == 2 * 32  # the round of the last batch ended before learn() returned
    assert model.replay_buffer.size() == 2 * 64 + 9  # as without async_critic: the stopped step is not stored


def test_process_stopped_on_garbage_collection():
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **{**SMALL, "async_critic": False}).learn(64)
    model._critic_process = CriticProcess(
        model.policy, model.qf_optimizer, model.replay_buffer, model._critic_settings(), True, "fork"
    )
    process = model._critic_process.process
    assert process.is_alive()
    del model
    gc.collect()
    assert not process.is_alive() and process.exitcode is not None


@pytest.mark.parametrize("start_method", ["fork", "forkserver"])
def test_process_waits_between_rounds(start_method):
    """The critic process outlives a pause between rounds longer than its check for a vanished main process."""
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **{**SMALL, "async_critic": False}).learn(64)
    settings = model._critic_settings()
    process = CriticProcess(model.policy, model.qf_optimizer, model.replay_buffer, settings, True, start_method)
    try:
        for _ in range(2):
            time.sleep(1.5)
            process.start_round(model.policy, model.qf_optimizer, 0, 8, model.replay_buffer, None, 64)
            assert process.wait().steps == 8
            process.adopt(model.policy, model.qf_optimizer)
    finally:
        process.close()
    assert not process.process.is_alive()


ORPHAN_SCRIPT = """
import os, sys
from sb3_qprop import QProp
from sb3_qprop.common.async_critic import CriticProcess
from tests.test_async_critic import SlowInCriticProcess

SlowInCriticProcess.main_pid = os.getpid()
policy = SlowInCriticProcess if sys.argv[1] == "during_round" else "MlpPolicy"
model = QProp(policy, "Pendulum-v1", n_steps=64, learning_starts=64, buffer_size=1000, seed=0).learn(64)
process = CriticProcess(model.policy, model.qf_optimizer, model.replay_buffer, model._critic_settings(), True, "fork")
process.start_round(model.policy, model.qf_optimizer, 0, 8, model.replay_buffer, None, 64)
if sys.argv[1] == "between_rounds":
    process.wait()
print(process.process.pid, flush=True)
os._exit(0)  # no finally, no atexit, no garbage collection: as if the main process were killed
"""


@pytest.mark.parametrize("when", ["between_rounds", "during_round"])
def test_process_exits_when_the_main_process_dies(when):
    result = subprocess.run(
        [sys.executable, "-c", ORPHAN_SCRIPT, when],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    pid = int(result.stdout.split()[-1])
    deadline = time.monotonic() + 10
    while _process_exists(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _process_exists(pid)


def test_learn_refused_while_a_child_imports_the_main_module(monkeypatch):
    monkeypatch.setattr(multiprocessing.current_process(), "_inheriting", True, raising=False)
    model = QProp("MlpPolicy", "Pendulum-v1", **SMALL)
    with pytest.raises(RuntimeError, match="__name__ == '__main__'"):
        model.learn(64)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(async_critic=1), "async_critic must be True or False"),
        (dict(async_critic_start_method="thread"), "Unknown async_critic_start_method"),
    ],
)
def test_bad_options_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        QProp("MlpPolicy", "Pendulum-v1", **kwargs)


def test_gpu_refused(monkeypatch):
    monkeypatch.setattr(qprop_module, "get_device", lambda device: th.device("cuda"))
    with pytest.raises(ValueError, match="async_critic needs device='cpu'"):
        QProp("MlpPolicy", "Pendulum-v1", async_critic=True, device="cuda")


# ------------------------------------------------------------------ save, load, replay buffer


class SaveDuringLearn(BaseCallback):
    """Saves the model at a step while a critic round runs, and remembers the critic it saved."""

    def __init__(self, path, at: int):
        super().__init__()
        self.path, self.at, self.saved_critic = path, at, None

    def _on_step(self) -> bool:
        if self.model.num_timesteps == self.at:
            assert self.model._critic_process is not None and self.model._critic_process.busy
            self.model.save(self.path)
            self.saved_critic = _critic_state(self.model)["critic"]
        return True


def test_save_load(tmp_path):
    saver = SaveDuringLearn(tmp_path / "during", at=2 * 64 + 10)
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL).learn(3 * 64, callback=saver)
    model.save(tmp_path / "after")
    loaded = QProp.load(tmp_path / "after", env=make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    assert loaded.async_critic is True and loaded.async_critic_start_method == "fork"
    assert loaded._critic_process is None and loaded._staged_transitions is None
    _assert_same_critic_state(_critic_state(loaded), _critic_state(model))
    _assert_equal_params(_params(loaded), _params(model))
    # saved during learn(): the critic of the last synchronisation, not a half-trained one
    during = QProp.load(tmp_path / "during")
    _assert_equal_params(_critic_state(during)["critic"], saver.saved_critic)
    # training resumes after load, with a fresh replay buffer
    loaded.learn(2 * 64, reset_num_timesteps=False)
    assert loaded.num_timesteps == 5 * 64 and loaded.replay_buffer.size() == 2 * 64


@pytest.mark.parametrize("buffer_size", [10_000, 150], ids=["partly_filled", "full"])
def test_loaded_replay_buffer_moves_to_shared_memory(tmp_path, buffer_size):
    source = QProp("MlpPolicy", "Pendulum-v1", seed=0, **{**SMALL, "async_critic": False, "buffer_size": buffer_size})
    source.learn(3 * 64)
    source.save_replay_buffer(tmp_path / "replay")
    model = QProp("MlpPolicy", "Pendulum-v1", seed=1, **{**SMALL, "buffer_size": buffer_size})
    model.load_replay_buffer(tmp_path / "replay")
    model.learn(64)
    rows = min(3 * 64, buffer_size)
    assert model.replay_buffer.size() == min(4 * 64, buffer_size)
    assert model.replay_buffer.observations[:rows].any()
    if buffer_size > 4 * 64:  # the loaded rows came along into shared memory, and the new batch after them
        assert np.array_equal(model.replay_buffer.observations[:rows], source.replay_buffer.observations[:rows])
    assert model._n_qf_updates == 32
