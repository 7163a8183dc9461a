"""
async_critic: the critic trained in its own process while the next batch is collected.

What is checked: a round in the critic process computes exactly what the synchronous round computes from the same state
and draws; the order of the iteration (one batch of lag, the actor of the round's start); the same seed gives the same
parameters (also across start methods and split learn() calls); errors of the critic process surface with their
message; a critic process that dies or hangs while starting raises a clear error (scripts run in a subprocess, so
that no test can hang); no process is left after learn() returns or raises (KeyboardInterrupt included, which stops a
round at once and keeps the held-back batch), or after the model is garbage collected; the critic process writes
nothing in the shared replay buffer; what learn() refuses before it changes anything (a model on a GPU, a replay
buffer larger than the memory); save/load.
"""

import copy
import gc
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_qprop import QProp, QPropPolicy
from sb3_qprop.common import async_critic
from sb3_qprop.common.async_critic import CriticProcess, _process_exists
from sb3_qprop.common.critic_runner import AsynchronousCritic, SynchronousCritic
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
        critic_process = _critic_process(self.model)
        if critic_process is not None and critic_process.process not in self.processes:
            self.processes.append(critic_process.process)
        if self.raise_at is not None and self.model.num_timesteps >= self.raise_at:
            assert self.error is not None
            raise self.error
        return self.stop_at is None or self.model.num_timesteps < self.stop_at


def _critic_process(model: QProp) -> CriticProcess | None:
    """:return: the critic process of the model's learn() call (None where there is none yet, or no call)"""
    return getattr(model._critic_runner, "process", None)


def _no_critic_process(model: QProp) -> bool:
    """:return: whether the model is out of a learn() call with async_critic: the critic trains in this process"""
    return isinstance(model._critic_runner, SynchronousCritic)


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
    a round in the critic process gives bit for bit the critic, target, Adam state, loss and mean Q of ``train_critic``.
    """
    kwargs = dict(kwargs)
    env = kwargs.pop("env", "Pendulum-v1")
    if env == "vec_normalize":
        env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=2, seed=0))
    model = QProp("MlpPolicy", env, seed=0, **{**SMALL, "async_critic": False, **kwargs})
    model.learn(640)  # a trained critic with Adam state, a replay buffer, running VecNormalize statistics
    before = _critic_state(model)
    process = CriticProcess(
        model.policy, model.qf_optimizer, model.replay_buffer, model.critic_settings(), model._use_fused_critic(), "fork"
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
    loss, q_mean = model.train_critic(300)
    assert (result.loss, result.q_mean, result.steps) == (loss, q_mean, 300)
    _assert_same_critic_state(in_process, _critic_state(model))
    assert not _params_equal(before["critic"], in_process["critic"])  # the round did train


def _params_equal(first: dict[str, th.Tensor], second: dict[str, th.Tensor]) -> bool:
    return all(th.equal(first[name], second[name]) for name in first)


def test_one_iteration_of_lag(monkeypatch):
    """
    The policy step of iteration k sees the critic of k - 1 rounds, and round k trains on the buffer with batch k and
    with the actor after the policy step of iteration k.
    """
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    seen = []  # per policy step: critic updates so far, replay buffer size
    rounds = []  # per round: replay buffer size, actor state at its start
    policy_batch, start_round = model._policy_batch, CriticProcess.start_round

    def spy_policy_batch(*args, **kwargs):
        seen.append((model.n_qf_updates, model.replay_buffer.size()))
        return policy_batch(*args, **kwargs)

    def actor() -> dict[str, th.Tensor]:
        return {name: param.detach().clone() for name, param in model.policy.actor_named_parameters()}

    def spy_start_round(process: CriticProcess, *args, **kwargs) -> None:
        rounds.append((model.replay_buffer.size(), actor()))
        start_round(process, *args, **kwargs)

    model._policy_batch = spy_policy_batch
    monkeypatch.setattr(CriticProcess, "start_round", spy_start_round)
    model.learn(4 * 64)
    assert seen == [(0, 64), (32, 128), (64, 192), (96, 256)]  # synchronous: (32, 64), (64, 128), ...
    assert [size for size, _ in rounds] == [64, 128, 192, 256]
    assert model.n_qf_updates == 4 * 32  # the last round ended before learn() returned
    assert _no_critic_process(model)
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
    assert once.n_qf_updates == twice.n_qf_updates == 4 * 32


def test_spawn_gives_the_fork_result():
    """The default start method, end to end: the same parameters as with fork (the start method changes nothing)."""
    assert QProp("MlpPolicy", "Pendulum-v1", async_critic=True).async_critic_start_method == "spawn"
    spy = ProcessSpy()
    spawned = QProp("MlpPolicy", "Pendulum-v1", seed=1, **{**SMALL, "async_critic_start_method": "spawn"})
    spawned.learn(3 * 64, callback=spy)
    forked = QProp("MlpPolicy", "Pendulum-v1", seed=1, **SMALL).learn(3 * 64)
    _assert_equal_params(_params(spawned), _params(forked))
    _assert_gone(spy.processes)
    assert spawned.critic_round_stats["rounds"] == 3 and spawned.critic_round_stats["startup_seconds"] > 0


# ------------------------------------------------------------------ errors and the process's lifetime


def test_no_process_after_learn():
    spy = ProcessSpy()
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL).learn(3 * 64, callback=spy)
    assert len(spy.processes) == 1  # one process per learn() call
    _assert_gone(spy.processes)
    assert _no_critic_process(model)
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
    assert model.n_qf_updates == 0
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
        critic_process = _critic_process(self.model)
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
    assert model.n_qf_updates == (2 * 32 if after_round else 0)
    assert _no_critic_process(model)


def test_diverging_critic_surfaces():
    """The non-finite check of the critic round, in the critic process: the synchronous path's error and guarantees."""
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(2 * 64)
    model.replay_buffer.rewards[10] = np.inf  # the buffer is in shared memory; sampled by the next round
    before, n_qf_updates, spy = _critic_state(model), model.n_qf_updates, ProcessSpy()
    with pytest.raises(ValueError, match=r"critic loss is not finite .* left as they were before this round"):
        model.learn(2 * 64, callback=spy, reset_num_timesteps=False)
    assert model.num_timesteps == 4 * 64  # raised at the synchronisation after the round
    _assert_same_critic_state(_critic_state(model), before)
    assert model.n_qf_updates == n_qf_updates
    _assert_gone(spy.processes)


@pytest.mark.parametrize("error", [KeyboardInterrupt(), ValueError("from a callback")], ids=["interrupt", "exception"])
def test_no_process_after_interrupt(error):
    """Interrupted while a round runs in the critic process: the process is terminated and the batch so far is kept."""
    spy = ProcessSpy(raise_at=2 * 64 + 10, error=error)
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    with pytest.raises(type(error)):
        model.learn(4 * 64, callback=spy)
    _assert_gone(spy.processes)
    assert _no_critic_process(model)
    assert model.num_timesteps == 2 * 64 + 10
    assert model.replay_buffer.size() == 2 * 64 + 9  # the step the callback interrupted is not stored, as without async
    assert model.n_qf_updates == 32  # the round in flight was dropped
    model.learn(64, reset_num_timesteps=False)  # and training goes on


@pytest.fixture
def restore_sigint():
    """Put SIGINT's handler back as it was after the test (which sets Python's default one)."""
    handler = signal.getsignal(signal.SIGINT)
    yield
    signal.signal(signal.SIGINT, handler)


@pytest.mark.parametrize("twice", [False, True], ids=["once", "twice"])
def test_interrupt_while_waiting_for_a_round(monkeypatch, restore_sigint, twice):
    """
    Ctrl-C while train() waits for a round that would run for minutes: learn() stops at once (the round is terminated,
    not waited for), and the batch held back during the round is in the replay buffer, also when a second Ctrl-C cuts
    the stop short.
    """
    monkeypatch.setattr(SlowInCriticProcess, "main_pid", os.getpid())
    # Ctrl-C's handler, also where the test runs with SIGINT ignored (a background job of a non-interactive shell
    # inherits SIG_IGN, and Python then installs no handler): the SIGINT below must raise KeyboardInterrupt
    signal.signal(signal.SIGINT, signal.default_int_handler)
    interrupted_at = []
    wait = CriticProcess.wait

    def interrupted_wait(self: CriticProcess) -> async_critic.RoundResult:
        def interrupt() -> None:
            interrupted_at.append(time.monotonic())
            os.kill(os.getpid(), signal.SIGINT)

        threading.Timer(0.3, interrupt).start()
        return wait(self)  # the round never ends: the SIGINT comes during the wait

    monkeypatch.setattr(CriticProcess, "wait", interrupted_wait)
    if twice:
        stop = async_critic._stop_process

        def interrupted_stop(process: multiprocessing.process.BaseProcess, connection) -> None:
            stop(process, connection)
            raise KeyboardInterrupt  # a second Ctrl-C while close() waits for the process

        monkeypatch.setattr(async_critic, "_stop_process", interrupted_stop)
    spy = ProcessSpy()
    model = QProp(SlowInCriticProcess, "Pendulum-v1", seed=0, **SMALL)
    with pytest.raises(KeyboardInterrupt):
        model.learn(4 * 64, callback=spy)
    stopped_after = time.monotonic() - interrupted_at[0]
    assert model.num_timesteps == 2 * 64 and model.n_qf_updates == 0  # interrupted at the wait for the first round
    assert model.replay_buffer.size() == 2 * 64  # batch 2, held back during that round, is in the buffer
    assert stopped_after < async_critic.STOP_TIMEOUT / 2  # terminated, not given STOP_TIMEOUT to end the round
    _assert_gone(spy.processes)
    assert _no_critic_process(model)


def test_callback_stop_ends_the_round():
    spy = ProcessSpy(stop_at=2 * 64 + 10)
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL).learn(4 * 64, callback=spy)
    _assert_gone(spy.processes)
    assert model.n_qf_updates == 2 * 32  # the round of the last batch ended before learn() returned
    assert model.replay_buffer.size() == 2 * 64 + 9  # as without async_critic: the stopped step is not stored


def test_process_stopped_on_garbage_collection():
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **{**SMALL, "async_critic": False}).learn(64)
    model._critic_runner = AsynchronousCritic("fork")
    model._critic_runner.process = CriticProcess(
        model.policy, model.qf_optimizer, model.replay_buffer, model.critic_settings(), True, "fork"
    )
    process = model._critic_runner.process.process
    assert process.is_alive()
    del model
    gc.collect()
    assert not process.is_alive() and process.exitcode is not None


def test_state_that_does_not_pickle_raises_as_it_is():
    """With spawn the state goes down the pipe after the start: what does not pickle raises, and the child is stopped."""
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model._make_replay_buffer()
    model.replay_buffer.lock = threading.Lock()  # an attribute of the replay buffer that pickle refuses
    settings = model.critic_settings()
    with pytest.raises(TypeError, match=r"cannot pickle '_thread\.lock' object"):
        CriticProcess(model.policy, model.qf_optimizer, model.replay_buffer, settings, True, "spawn")
    assert not [child for child in multiprocessing.active_children() if child.name == "QProp critic"]


@pytest.mark.parametrize("start_method", ["fork", "forkserver"])
def test_process_waits_between_rounds(start_method):
    """The critic process outlives a pause between rounds longer than its check for a vanished main process."""
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **{**SMALL, "async_critic": False}).learn(64)
    settings = model.critic_settings()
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
process = CriticProcess(model.policy, model.qf_optimizer, model.replay_buffer, model.critic_settings(), True, "fork")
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


# The critic process dies or hangs while it starts. The kill and the hang come before the heavy imports, at the start
# of the child's import of the script, so that the case costs little more than the script's own imports.
STARTUP_SCRIPT = """
import os, signal, sys, time

CASE, START_METHOD = sys.argv[1], sys.argv[2]
if __name__ == "__mp_main__":  # the critic process importing this script again
    if CASE == "killed":
        os.kill(os.getpid(), signal.SIGKILL)  # as the kernel's OOM killer would
    if CASE == "stuck":
        time.sleep(600)

from sb3_qprop import QProp
from sb3_qprop.common import async_critic

async_critic.STARTUP_TIMEOUT = 2.0 if CASE == "stuck" else 120.0


def train():
    kwargs = dict(n_steps=64, learning_starts=64, buffer_size=1000, async_critic=True, seed=0)
    QProp("MlpPolicy", "Pendulum-v1", async_critic_start_method=START_METHOD, **kwargs).learn(3 * 64)


if CASE == "no_guard" or __name__ == "__main__":  # no_guard: trains at import time, in the critic process too
    train()
"""


def _marked_processes(marker: str) -> list[int]:
    """:return: the pids of the live processes whose environment holds ``marker`` (a script and its descendants)"""
    pids = []
    for entry in os.listdir("/proc"):
        try:
            with open(f"/proc/{entry}/environ", "rb") as file:
                if marker.encode() in file.read().split(b"\0") and _process_exists(int(entry)):
                    pids.append(int(entry))
        except (OSError, ValueError):  # not a process, gone, or not ours
            pass
    return pids


@pytest.mark.parametrize(
    ("case", "start_method", "message"),
    [
        ("no_guard", "spawn", r"exited with code 1 while it was starting.*train\.py\) again.*__name__ == '__main__'.*'fork'"),
        ("no_guard", "forkserver", r"exited with code 1 while it was starting.*__name__ == '__main__'.*'fork'"),
        ("stdin", "spawn", r"'.*<stdin>' is not a file .*Run the script from its file.*'fork'"),
        ("killed", "spawn", r"exited with code -9 \(killed by SIGKILL.*while it was starting.*'fork'"),
        ("stuck", "spawn", r"not ready for its first round within 2 s .*STARTUP_TIMEOUT.*terminated.*'fork'"),
    ],
    ids=["no_guard", "no_guard_forkserver", "stdin", "killed", "stuck"],
)
def test_failed_start_up_raises(tmp_path, case, start_method, message):
    """
    A critic process that dies while starting (a script without the main guard, a script read from stdin, a kill) or
    does not start in time: learn() raises, within seconds, a RuntimeError naming the cause and the remedy, and no
    process is left. (Before: Process.start() blocked forever writing the 200 KB of start arguments to a dead child.)
    """
    script = tmp_path / "train.py"
    script.write_text(STARTUP_SCRIPT)
    marker = f"QPROP_STARTUP_TEST={uuid.uuid4().hex}"
    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": f"{repo}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    env[marker.split("=")[0]] = marker.split("=")[1]
    stdin = case == "stdin"
    command = [sys.executable, "-" if stdin else str(script), case, start_method]
    try:
        text = STARTUP_SCRIPT if stdin else None
        result = subprocess.run(command, input=text, capture_output=True, text=True, cwd=tmp_path, env=env, timeout=240)
    finally:
        deadline = time.monotonic() + 10  # multiprocessing's resource tracker exits after the script
        while (left := _marked_processes(marker)) and time.monotonic() < deadline:
            time.sleep(0.1)
        for pid in left:  # the test's own leftovers (a hang before the fix), not to outlive it
            os.kill(pid, signal.SIGKILL)
    errors = [line for line in result.stderr.splitlines() if line.startswith("RuntimeError: QProp")]
    assert result.returncode == 1 and errors, result.stderr[-3000:]
    assert re.search(message, errors[-1]), errors[-1]
    assert not left, "processes left running"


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


def test_learn_refuses_a_model_loaded_onto_a_gpu(tmp_path):
    """load() restores async_critic=True with device="auto": learn() checks the device, before it changes anything."""
    QProp("MlpPolicy", "Pendulum-v1", **SMALL).save(tmp_path / "model")
    model = QProp.load(tmp_path / "model", env=make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    model.device = th.device("cuda")  # as QProp.load(path) gives on a machine with a GPU
    with pytest.raises(ValueError, match=r"async_critic needs device='cpu' .*but the model is on cuda.*device='cpu'"):
        model.learn(64)
    assert model.num_timesteps == 0 and model.replay_buffer is None and _no_critic_process(model)


# ------------------------------------------------------------------ save, load, replay buffer


class SaveDuringLearn(BaseCallback):
    """Saves the model at a step while a critic round runs, and remembers the critic it saved."""

    def __init__(self, path, at: int):
        super().__init__()
        self.path, self.at, self.saved_critic = path, at, None

    def _on_step(self) -> bool:
        if self.model.num_timesteps == self.at:
            assert _critic_process(self.model) is not None and _critic_process(self.model).busy
            self.model.save(self.path)
            self.saved_critic = _critic_state(self.model)["critic"]
        return True


def test_save_load(tmp_path):
    saver = SaveDuringLearn(tmp_path / "during", at=2 * 64 + 10)
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **SMALL).learn(3 * 64, callback=saver)
    model.save(tmp_path / "after")
    loaded = QProp.load(tmp_path / "after", env=make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    assert loaded.async_critic is True and loaded.async_critic_start_method == "fork"
    assert _no_critic_process(loaded)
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
    assert model.n_qf_updates == 32


def test_replay_buffer_larger_than_the_memory_refused(monkeypatch):
    """The shared replay buffer takes its full size at once: learn() checks it against the memory available, first."""
    monkeypatch.setattr(async_critic, "_available_memory", lambda: 1000, raising=False)
    model = QProp("MlpPolicy", "Pendulum-v1", **SMALL)
    message = r"async_critic: the replay buffer \(buffer_size=10000, n_envs=1\) needs .* in full .*only 0.00 GB of memory"
    with pytest.raises(ValueError, match=message + r".*Lower buffer_size or pass async_critic=False"):
        model.learn(64)
    assert model.replay_buffer is None and model.num_timesteps == 0 and _no_critic_process(model)


def test_critic_process_does_not_write_the_replay_buffer(monkeypatch):
    """
    SB3's NStepReplayBuffer sets ``timeouts[pos - 1]`` during each sampling call and restores it. The critic process
    samples a private copy of ``timeouts``: the shared one never changes during its round, also while the main process
    samples (before, the two could interleave and leave the row set). The round itself is the synchronous one
    (test_round_in_critic_process_equals_train_critic, n_step).
    """
    main_pid = os.getpid()
    normalize_reward = NStepReplayBuffer._normalize_reward

    def slow_in_critic_process(reward: np.ndarray, env: VecNormalize | None = None) -> np.ndarray:
        if os.getpid() != main_pid:  # inside the critic process's sampling call (inherited by fork)
            time.sleep(0.3)
        return normalize_reward(reward, env)

    monkeypatch.setattr(NStepReplayBuffer, "_normalize_reward", staticmethod(slow_in_critic_process))
    kwargs = dict(replay_buffer_class=NStepReplayBuffer, replay_buffer_kwargs=dict(n_steps=3), async_critic=False)
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **{**SMALL, **kwargs})
    model.learn(3 * 64)
    replay_buffer = model.replay_buffer
    assert not replay_buffer.dones[replay_buffer.pos - 1].any()  # sampling sets timeouts[pos - 1] there
    process = CriticProcess(model.policy, model.qf_optimizer, replay_buffer, model.critic_settings(), True, "fork")
    try:
        timeouts = replay_buffer.timeouts.tobytes()  # now a view of the shared array
        process.start_round(model.policy, model.qf_optimizer, 0, 8, replay_buffer, None, 3 * 64)  # one sampling call
        waiter = threading.Thread(target=process.wait)
        waiter.start()
        checks, changed = 0, 0
        while waiter.is_alive():  # until the round's answer (at least the 0.3 s of the critic process's sampling)
            changed += replay_buffer.timeouts.tobytes() != timeouts
            checks += 1
            replay_buffer.sample(8)  # the main process samples too (and restores the row)
        waiter.join()
        assert not process.busy  # the round ended
    finally:
        process.close()
    assert checks > 10
    assert changed == 0 and replay_buffer.timeouts.tobytes() == timeouts


class WritingReplayBuffer(ReplayBuffer):
    """A replay buffer whose sampling writes one of its arrays (and undoes it), as NStepReplayBuffer does timeouts."""

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None):
        self.rewards[self.pos - 1] += 1.0
        self.rewards[self.pos - 1] -= 1.0
        return super()._get_samples(batch_inds, env)


def test_replay_buffer_whose_sampling_writes_refused():
    """The critic process's views of the shared replay buffer are read-only: a sampling that writes raises, clearly."""
    model = QProp("MlpPolicy", "Pendulum-v1", seed=0, **{**SMALL, "replay_buffer_class": WritingReplayBuffer})
    with pytest.raises(ValueError, match=r"sampling WritingReplayBuffer writes the replay buffer's arrays .*=False"):
        model.learn(3 * 64)
    model.async_critic = False
    model.learn(64, reset_num_timesteps=False)  # fine in the main process
