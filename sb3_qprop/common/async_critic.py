"""
Q-Prop's critic in its own process, trained while the next batch is collected (``QProp(async_critic=True)``).

The main process and the critic process share, in shared memory (torch tensors, ``share_memory_()``):

- the replay buffer's arrays: the main process's ``ReplayBuffer`` keeps numpy views of them (:func:`share_replay_buffer`);
- the critic state: the state of the critics and of their targets, and the critics' Adam state (moments, step count);
- the actor snapshot: every other entry of the policy's state, among them the mean network that gives mu(s').

They synchronise once per iteration over a pipe (:class:`CriticProcess`):

- ``start_round``: the main process copies its critic state and its actor into shared memory and sends the round's
  seed, number of steps, the replay buffer's position and the VecNormalize statistics. The critic process loads
  them into its own copy of the policy and its own Adam, runs :func:`~sb3_qprop.common.critic_training.train_critic`
  (the code the synchronous path runs) and writes the critic state back into shared memory.
- ``wait``: the main process receives the round's result (loss, mean Q, seconds) or its error, and ``adopt`` copies the
  critic state into the main process's modules and optimizer.

Between the two, the main process does not write the replay buffer (:class:`StagedTransitions` holds the new
transitions back until the round has ended), nor does it read or write the shared critic state; the critic process
writes nothing but the shared critic state (it reads the replay buffer through read-only views; an array that its
sampling writes, as ``NStepReplayBuffer`` writes ``timeouts``, is a private copy taken at the start of each round). So
a round sees the replay buffer, the critic and the actor exactly as they were when it started, whatever the timing.

Start-up: the process's start arguments are small (the pipe, the main process's pid and the shared tensors, which
travel as file descriptors), so that ``Process.start()`` returns at once even when the child dies before reading them
(with a large argument, CPython before 3.13 blocks there forever: gh-118981). With "spawn" and "forkserver" the rest of
the state (the pickled policy, the replay buffer without its arrays, the settings) is then sent down the pipe, and the
main process waits for it to be read, and later for "ready", polling whether the child is alive and for at most
:data:`STARTUP_TIMEOUT` seconds; a child that dies or hangs while starting raises a RuntimeError that names the likely
cause (the main module imported again without ``if __name__ == "__main__":``, a main module that is not a file, a
kill) and the remedy.
"""

import contextlib
import copy
import inspect
import multiprocessing.spawn
import os
import signal
import threading
import time
import traceback
import weakref
from collections import deque
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from multiprocessing.reduction import ForkingPickler
from typing import Any, NamedTuple

import cloudpickle
import numpy as np
import torch as th
import torch.multiprocessing as th_mp
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_qprop.common.critic_training import CriticPolicy, CriticSettings, train_critic

#: the multiprocessing start methods the critic process may use
START_METHODS = ("spawn", "forkserver", "fork")
#: the policy's modules that make up the critic state (the rest of the policy's state is the actor snapshot)
CRITIC_MODULES = ("qf", "qf_target", "qf_twins", "qf_twin_targets")
#: seconds the main process gives a stopped critic process to exit before it terminates it
STOP_TIMEOUT = 5.0
#: seconds a critic process may take from its launch until it is ready for its first round, after which it is
#: terminated and the round's wait raises; read when the process is started, so that a script may set it first (a slow
#: machine or file system: "spawn" and "forkserver" import torch, SB3 and the main module again)
STARTUP_TIMEOUT = 120.0

# The shared tensors behind each replay buffer's arrays, so that a buffer is moved to shared memory once.
_SHARED_ARRAYS: "weakref.WeakKeyDictionary[ReplayBuffer, dict[str, th.Tensor]]" = weakref.WeakKeyDictionary()


class StagedTransitions:
    """
    Holds back the replay buffer's ``add`` calls of the batch being collected while a critic round reads the buffer;
    :meth:`flush` makes them, in order, once the round has ended. It stands in for the replay buffer in
    ``OffPolicyAlgorithm._store_transition``, which only calls ``add``.
    """

    def __init__(self) -> None:
        self._calls: deque[tuple[Any, ...]] = deque()

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # copies, as ReplayBuffer.add makes them: the caller may reuse its arrays
        self._calls.append((np.array(obs), np.array(next_obs), np.array(action), np.array(reward), np.array(done), infos))

    def __len__(self) -> int:
        return len(self._calls)

    def flush(self, replay_buffer: ReplayBuffer) -> None:
        """Add the held-back transitions to ``replay_buffer``, in the order they came (each once, also after an error)."""
        while self._calls:
            replay_buffer.add(*self._calls.popleft())


def _torch_dtype(dtype: np.dtype) -> th.dtype:
    return th.from_numpy(np.empty(0, dtype=dtype)).dtype


def _new_shared_tensor(shape: tuple[int, ...], dtype: np.dtype) -> th.Tensor:
    """
    :return: a zero tensor in shared memory (a fresh shm file: zeros without a copy). torch reserves all its pages at
        once (``posix_fallocate``, so that a full /dev/shm raises here rather than killing the process later with
        SIGBUS): the tensor takes its full size of memory from the start, written or not.
    """
    torch_dtype = _torch_dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    new_shared = getattr(th.UntypedStorage, "_new_shared", None)  # what torch.multiprocessing itself uses
    if new_shared is None:  # pragma: no cover - older or newer torch: allocate and copy (all pages at once)
        return th.zeros(shape, dtype=torch_dtype).share_memory_()
    return th.empty(0, dtype=torch_dtype).set_(new_shared(max(nbytes, 1)), 0, shape)


def _rows_in_use(replay_buffer: ReplayBuffer, array: np.ndarray) -> int:
    """:return: a number of leading rows of ``array`` after which it is all zeros (``len(array)`` if unsure)"""
    if array.shape[0] != replay_buffer.buffer_size or replay_buffer.full:
        return len(array)
    rows = min(replay_buffer.pos + 1, len(array))  # pos + 1: optimize_memory_usage writes next_obs one row ahead
    return len(array) if bool(array[rows:].any()) else rows


def _available_memory() -> int | None:
    """:return: the bytes of memory available to new allocations (MemAvailable of /proc/meminfo), None if unknown"""
    try:
        with open("/proc/meminfo") as file:
            for line in file:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:  # pragma: no cover - no /proc/meminfo (not Linux): the free pages, a lower bound
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):  # pragma: no cover
        return None


def _arrays_to_share(replay_buffer: ReplayBuffer) -> dict[str, np.ndarray]:
    """:return: the array attributes of ``replay_buffer`` not yet in shared memory"""
    shared = _SHARED_ARRAYS.get(replay_buffer, {})
    return {
        name: array
        for name, array in vars(replay_buffer).items()
        if isinstance(array, np.ndarray)
        and not (name in shared and array.ctypes.data == shared[name].data_ptr() and array.shape == tuple(shared[name].shape))
    }


def check_shared_memory(replay_buffer: ReplayBuffer) -> None:
    """
    Raise a ValueError if the arrays of ``replay_buffer`` that :func:`share_replay_buffer` would move into shared
    memory do not fit: into /dev/shm (where torch puts shared memory on Linux), or into the memory available. The shared
    arrays take their full size at once, however little of the buffer is filled (see :func:`_new_shared_tensor`).
    """
    nbytes = sum(array.nbytes for array in _arrays_to_share(replay_buffer).values())
    if nbytes == 0:
        return
    needs = (
        f"async_critic: the replay buffer (buffer_size={replay_buffer.buffer_size}, n_envs={replay_buffer.n_envs}) needs "
        f"{nbytes / 1e9:.2f} GB of shared memory, taken in full at the first critic round however little of it is filled"
    )
    remedy = "Lower buffer_size or pass async_critic=False."
    try:
        stat = os.statvfs("/dev/shm")
    except OSError:  # pragma: no cover - no /dev/shm (not Linux)
        pass
    else:
        free = stat.f_bavail * stat.f_frsize
        if nbytes > free:
            raise ValueError(
                f"{needs}, but /dev/shm has {free / 1e9:.2f} GB free. {remedy} Or enlarge /dev/shm (Docker: --shm-size)."
            )
    available = _available_memory()
    if available is not None and nbytes > available:
        raise ValueError(f"{needs}, but only {available / 1e9:.2f} GB of memory is available (MemAvailable). {remedy}")


def share_replay_buffer(replay_buffer: ReplayBuffer) -> dict[str, th.Tensor]:
    """
    Move the replay buffer's numpy arrays into shared memory, in place: each array attribute becomes a numpy view of
    a shared tensor with the same contents (only the rows in use are copied; the rest of a fresh shared tensor is
    zeros). The shared memory is taken in full at once, the buffer's whole ``buffer_size``, however little of it is
    filled (:func:`check_shared_memory` checks that it fits, first). Arrays already moved are left as they are, so
    this is cheap to repeat; a buffer replaced by ``load_replay_buffer`` is moved again.

    :return: the shared tensors, by attribute name, for the critic process
    """
    check_shared_memory(replay_buffer)
    to_share = _arrays_to_share(replay_buffer)
    shared = _SHARED_ARRAYS.setdefault(replay_buffer, {})
    arrays = {name: value for name, value in vars(replay_buffer).items() if isinstance(value, np.ndarray)}
    for name, array in to_share.items():
        tensor = _new_shared_tensor(array.shape, array.dtype)
        view = tensor.numpy()
        if array.ndim == 0:
            view[...] = array
        else:
            rows = _rows_in_use(replay_buffer, array)
            view[:rows] = array[:rows]
        setattr(replay_buffer, name, view)
        shared[name] = tensor
    return {name: shared[name] for name in arrays}


def _scalar_attributes(obj: object) -> dict[str, Any]:
    """:return: the plain scalar attributes of ``obj`` (a replay buffer's ``pos``, ``full``, ...)"""
    return {name: value for name, value in vars(obj).items() if isinstance(value, (bool, int, float, np.integer, np.floating))}


def _is_critic_entry(name: str) -> bool:
    return name.split(".", 1)[0] in CRITIC_MODULES


def _shared_like(tensor: th.Tensor) -> th.Tensor:
    return th.zeros_like(tensor, memory_format=th.contiguous_format).share_memory_()


class SharedCriticState:
    """
    The critic state and the actor snapshot in shared memory, and the copies between them and a policy and the critics'
    Adam (in the main process and in the critic process alike).

    :param policy: the policy whose state is mirrored (the shapes are taken from it)
    :param optimizer: the critics' ``torch.optim.Adam`` (one parameter group)
    """

    def __init__(self, policy: CriticPolicy, optimizer: th.optim.Optimizer):
        state = policy.state_dict()
        self.critic = {name: _shared_like(tensor) for name, tensor in state.items() if _is_critic_entry(name)}
        self.actor = {name: _shared_like(tensor) for name, tensor in state.items() if not _is_critic_entry(name)}
        params = optimizer.param_groups[0]["params"]
        self.exp_avg = [_shared_like(param) for param in params]
        self.exp_avg_sq = [_shared_like(param) for param in params]
        self.step = _shared_like(th.zeros((), dtype=th.float32))  # 0: Adam has taken no step yet (no state)

    @th.no_grad()
    def store(self, policy: CriticPolicy, optimizer: th.optim.Optimizer, actor: bool) -> None:
        """Copy the critic state (and with ``actor`` the actor snapshot) of ``policy`` and ``optimizer`` here."""
        state = policy.state_dict()
        for name, tensor in self.critic.items():
            tensor.copy_(state[name])
        if actor:
            for name, tensor in self.actor.items():
                tensor.copy_(state[name])
        params = optimizer.param_groups[0]["params"]
        states = [optimizer.state.get(param, {}) for param in params]
        if all("exp_avg" in param_state for param_state in states):
            for param_state, exp_avg, exp_avg_sq in zip(states, self.exp_avg, self.exp_avg_sq, strict=True):
                exp_avg.copy_(param_state["exp_avg"])
                exp_avg_sq.copy_(param_state["exp_avg_sq"])
            self.step.fill_(float(states[0]["step"]))
        else:
            self.step.zero_()

    @th.no_grad()
    def load(self, policy: CriticPolicy, optimizer: th.optim.Optimizer, actor: bool) -> None:
        """Copy the critic state (and with ``actor`` the actor snapshot) from here into ``policy`` and ``optimizer``."""
        state = policy.state_dict()  # its tensors share storage with the modules' parameters and buffers
        for name, tensor in self.critic.items():
            state[name].copy_(tensor)
        if actor:
            for name, tensor in self.actor.items():
                state[name].copy_(tensor)
        params = optimizer.param_groups[0]["params"]
        if float(self.step) == 0:
            optimizer.state.clear()
            return
        for param, exp_avg, exp_avg_sq in zip(params, self.exp_avg, self.exp_avg_sq, strict=True):
            optimizer.state[param] = {"step": self.step.clone(), "exp_avg": exp_avg.clone(), "exp_avg_sq": exp_avg_sq.clone()}


class RoundResult(NamedTuple):
    """What a critic round reports: its mean loss, mean Q after it, its seconds in the critic process, its steps."""

    loss: float
    q_mean: float
    seconds: float
    steps: int


class _RemoteTraceback(Exception):
    """The traceback of an error in the critic process (the ``__cause__`` of the error raised in the main process)."""

    def __init__(self, formatted: str):
        super().__init__(formatted)

    def __str__(self) -> str:
        return f"\n\nin the critic process:\n{self.args[0]}"


def _adam_kwargs(optimizer: th.optim.Optimizer) -> dict[str, Any]:
    """:return: the hyperparameters of ``optimizer``'s one group that ``torch.optim.Adam`` takes"""
    if type(optimizer) is not th.optim.Adam or len(optimizer.param_groups) != 1:
        raise ValueError(
            f"async_critic needs the critic's optimizer to be one torch.optim.Adam with one parameter group, got {optimizer!r}"
        )
    accepted = inspect.signature(th.optim.Adam).parameters
    return {name: value for name, value in optimizer.param_groups[0].items() if name in accepted and name != "params"}


def check_device(device: th.device, requested: Any = None) -> None:
    """
    Raise a ValueError unless ``device`` is the CPU: the critic process shares CPU tensors (a forked child cannot use
    CUDA, and CUDA tensors shared with a spawned one are not synchronised with the main process's streams).

    :param device: the model's device
    :param requested: the ``device`` argument of the constructor it came from (None: the device of a model, as
        ``QProp.load`` restores it with its default ``device="auto"``)
    """
    if device.type == "cpu":
        return
    if requested is not None:
        raise ValueError(
            f"async_critic needs device='cpu' (the critic process shares CPU tensors), got device={requested!r} ({device})"
        )
    raise ValueError(
        f"async_critic needs device='cpu' (the critic process shares CPU tensors), but the model is on {device} "
        "(QProp.load's default device='auto' picks the GPU): load it with device='cpu', or set "
        "model.async_critic = False before learn()."
    )


def _main_module() -> str:
    """:return: the main module as a spawned child imports it again: its file, or its name (``python -m``)"""
    data = multiprocessing.spawn.get_preparation_data("QProp critic")
    return data.get("init_main_from_path") or data.get("init_main_from_name") or "__main__"


def check_main_module(start_method: str) -> None:
    """
    Raise a RuntimeError if a critic process started with ``start_method`` could not import the main module again:
    "spawn" and "forkserver" run the main module's file in the child, which a script read from stdin does not have
    (the child would die while starting).
    """
    if start_method == "fork":
        return
    path = multiprocessing.spawn.get_preparation_data("QProp critic").get("init_main_from_path")
    if path is not None and not os.path.isfile(path):
        raise RuntimeError(
            f"QProp(async_critic=True): with async_critic_start_method={start_method!r} the critic process imports the "
            f"main module again from its file, but {path!r} is not a file (a script read from stdin, "
            "`python - < train.py`?). Run the script from its file (`python train.py`), or pass "
            "async_critic_start_method='fork'."
        )


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


class _ProcessSetup(NamedTuple):
    """What the critic process needs besides the shared tensors (with "spawn" and "forkserver" sent after its start)."""

    policy_bytes: bytes  # the policy, cloudpickled
    replay_buffer: ReplayBuffer  # the replay buffer without its arrays, which travel as shared tensors
    optimizer_kwargs: dict[str, Any]
    settings: CriticSettings
    fused: bool


class CriticProcess:
    """
    The critic process, seen from the main process: start it, run rounds (:meth:`start_round`, then :meth:`wait` and
    :meth:`adopt`), :meth:`close` it. A daemon process; it is also stopped when this object is garbage collected or
    the interpreter exits (``weakref.finalize``), and it exits by itself when the main process is gone (the main
    process's end of the pipe closes, or its pid no longer exists: checked every second, also during a round).

    The constructor returns once the critic process has its state (with "fork" at once; with "spawn" and
    "forkserver" once it has read the pickled policy, i.e. once it has imported the main module again, or once the
    pipe has taken it); it raises a RuntimeError, leaving no process behind, if the process dies or is not ready
    within ``startup_timeout`` (and :meth:`wait` raises if it dies or runs out of that time later in its start-up).

    :param policy: the model's policy (pickled for the critic process, which keeps its own copy)
    :param optimizer: the critics' ``torch.optim.Adam``
    :param replay_buffer: the replay buffer; its arrays are moved into shared memory (:func:`share_replay_buffer`)
    :param settings: the critic's hyperparameters
    :param fused: train through the fused trainer (decided by the main process, which checked that it works)
    :param start_method: the multiprocessing start method (one of :data:`START_METHODS`)
    :param startup_timeout: seconds from the launch until the process must be ready for its first round (None:
        :data:`STARTUP_TIMEOUT`)
    """

    def __init__(
        self,
        policy: CriticPolicy,
        optimizer: th.optim.Optimizer,
        replay_buffer: ReplayBuffer,
        settings: CriticSettings,
        fused: bool,
        start_method: str,
        startup_timeout: float | None = None,
    ):
        optimizer_kwargs = _adam_kwargs(optimizer)
        replay_arrays = share_replay_buffer(replay_buffer)
        self._shared = SharedCriticState(policy, optimizer)
        skeleton = copy.copy(replay_buffer)  # the buffer without its arrays, which travel as shared tensors
        for name in replay_arrays:
            setattr(skeleton, name, None)
        setup = _ProcessSetup(cloudpickle.dumps(policy), skeleton, optimizer_kwargs, settings, fused)
        self.start_method = start_method
        self.startup_timeout = STARTUP_TIMEOUT if startup_timeout is None else startup_timeout
        #: whether a round is running (started, and its answer not yet received): :meth:`close` then terminates it
        self.busy = False
        #: seconds from the start of the process until it was ready for its first round (known after the first wait)
        self.startup_seconds: float | None = None
        context = th_mp.get_context(start_method)
        self._connection, child_connection = context.Pipe()
        # Small start arguments: the shared tensors pickle as file descriptors, the rest follows down the pipe. A fork
        # child inherits everything as it is.
        inherited = setup if start_method == "fork" else None
        args = (child_connection, self._connection, os.getpid(), replay_arrays, self._shared, inherited)
        self.process: BaseProcess = context.Process(  # type: ignore[attr-defined]
            target=_critic_process_main, args=args, name="QProp critic", daemon=True
        )
        self._started_at = time.time()
        self._startup_deadline = time.monotonic() + self.startup_timeout
        try:
            self.process.start()
        except (OSError, EOFError) as error:  # forkserver: the fork server died (importing the main module) or is gone
            self._connection.close()
            raise RuntimeError(
                f"QProp: the critic process could not be started ({type(error).__name__}: {error}).{self._startup_hint(None)}"
            ) from error
        finally:
            child_connection.close()
        self._finalizer = weakref.finalize(self, _stop_process, self.process, self._connection)
        if inherited is None:
            self._send_setup(setup)

    def _send_setup(self, setup: _ProcessSetup) -> None:
        """
        Send ``setup`` down the pipe, from a thread, and wait until it has gone (read by the critic process, or taken
        by the pipe's buffer); if the process dies or runs out of time first, stop it and raise.
        """
        errors: list[BaseException] = []

        def send(payload: memoryview) -> None:
            try:
                self._connection.send_bytes(payload)  # as Connection.send sends it (Connection.recv reads it)
            except BaseException as error:  # the critic process died, or was terminated, before it had read it all
                errors.append(error)

        sender = None
        try:
            # pickled here, so that what does not pickle (say an attribute of a replay buffer subclass) raises as it is
            payload = ForkingPickler.dumps(("setup", setup))
            sender = threading.Thread(target=send, args=(payload,), name="QProp critic setup", daemon=True)
            sender.start()
            while sender.is_alive():
                sender.join(0.1)
                if sender.is_alive():
                    self._check_starting()
            if errors:
                raise self._exited() from errors[0]
        except BaseException:  # KeyboardInterrupt included
            # not _stop_process's "stop": its message would mix with the setup's bytes in the pipe
            self.process.terminate()
            if sender is not None:
                sender.join()  # the send fails once the reading end is gone
            self._finalizer()
            raise

    def _check_starting(self) -> None:
        """Raise if the critic process, not yet ready for its first round, has exited or has run out of time."""
        if not self.process.is_alive():
            raise self._exited()
        if time.monotonic() > self._startup_deadline:
            raise self._timed_out()

    def start_round(
        self,
        policy: CriticPolicy,
        optimizer: th.optim.Optimizer,
        seed: int,
        gradient_steps: int,
        replay_buffer: ReplayBuffer,
        vec_normalize_env: VecNormalize | None,
        num_timesteps: int,
    ) -> None:
        """
        Start a round of ``gradient_steps`` critic steps on the replay buffer as it is now, from the critic state of
        ``policy`` and ``optimizer`` and with their actor (for mu(s')), the VecNormalize statistics as they are now,
        and numpy's and torch's global random generators of the critic process seeded with ``seed``.
        """
        assert not self.busy, "a critic round is already running"
        self._shared.store(policy, optimizer, actor=True)
        message = ("round", seed, gradient_steps, _scalar_attributes(replay_buffer), vec_normalize_env, num_timesteps)
        self.busy = True  # before the send: interrupted during it, close() terminates the process
        try:
            self._connection.send(message)
        except OSError as error:  # BrokenPipeError: the critic process is gone
            raise self._exited() from error

    def wait(self) -> RoundResult:
        """
        Wait for the running round to end.

        :return: its result
        :raises: the round's error, with the critic process's traceback as its cause; a RuntimeError if the critic
            process died, or was not ready within its start-up timeout. Interrupted (KeyboardInterrupt), the round
            counts as still running: :meth:`close` terminates it.
        """
        assert self.busy, "no critic round is running"
        while True:
            message = self._receive()
            if message[0] == "ready":
                self.startup_seconds = message[1] - self._started_at
                continue
            self.busy = False  # the round has ended: its result or its error
            if message[0] == "done":
                return RoundResult(*message[1:])
            _, error_bytes, kind, text, formatted = message
            try:
                error = cloudpickle.loads(error_bytes) if error_bytes is not None else RuntimeError(f"{kind}: {text}")
            except Exception:
                error = RuntimeError(f"{kind}: {text}")
            raise error from _RemoteTraceback(formatted)

    def _receive(self) -> tuple[Any, ...]:
        while not self._connection.poll(0.1):
            if not self.process.is_alive() and not self._connection.poll():
                raise self._exited()
            if self.startup_seconds is None and time.monotonic() > self._startup_deadline:
                raise self._timed_out()
        try:
            return self._connection.recv()
        except (EOFError, ConnectionResetError) as error:  # the critic process is gone: its end closed, or reset mid-read
            raise self._exited() from error

    def _exited(self) -> RuntimeError:
        """:return: the error that says that the critic process exited, with which code, and while starting, why"""
        self.process.join(STOP_TIMEOUT)
        code = self.process.exitcode
        message = f"QProp: the critic process exited with code {code}"
        if code is not None and code < 0:
            message += f" (killed by {_signal_name(-code)}; the kernel's out-of-memory killer sends SIGKILL)"
        if self.startup_seconds is not None:
            return RuntimeError(f"{message}.")
        return RuntimeError(f"{message} while it was starting, before its first round.{self._startup_hint(code)}")

    def _timed_out(self) -> RuntimeError:
        """:return: the error that says that the critic process was not ready within its start-up timeout"""
        return RuntimeError(
            f"QProp: the critic process was not ready for its first round within {self.startup_timeout:g} s of its "
            "start (sb3_qprop.common.async_critic.STARTUP_TIMEOUT), and was terminated."
            f"{self._startup_hint(None, stuck=True)} On a slow machine, raise STARTUP_TIMEOUT."
        )

    def _startup_hint(self, code: int | None, stuck: bool = False) -> str:
        """:return: the likely cause of a failed start-up (exit code ``code``, None if unknown), and the remedy"""
        if self.start_method == "fork":
            return ""
        fork = " Or pass async_critic_start_method='fork', which imports nothing to start."
        if code is not None and code < 0:
            return f" If memory is short, lower buffer_size.{fork}"
        main_module = _main_module()
        if stuck:
            return (
                f" With start method {self.start_method!r} it first imports torch, SB3 and the main module "
                f"({main_module}) again: a script that blocks or runs long at import time must do so under "
                f"`if __name__ == '__main__':`.{fork}"
            )
        return (
            f" With start method {self.start_method!r} it first imports the main module ({main_module}) again: a script "
            "that trains at import time must do so under `if __name__ == '__main__':` (the critic process's own "
            f"error is printed above).{fork}"
        )

    def adopt(self, policy: CriticPolicy, optimizer: th.optim.Optimizer) -> None:
        """Copy the critic state of the last round into ``policy``'s critics and targets and into ``optimizer``."""
        assert not self.busy
        self._shared.load(policy, optimizer, actor=False)

    def close(self) -> None:
        """Stop the critic process (terminate it if a round is still running) and wait until it is gone."""
        if self.busy and self.process.is_alive():
            self.process.terminate()
        self.busy = False
        self._finalizer()

    @property
    def alive(self) -> bool:
        return self._finalizer.alive and self.process.is_alive()


def _stop_process(process: BaseProcess, connection: Connection) -> None:
    """Ask the critic process to stop, terminate (then kill) it if it does not, wait until it is gone, close the pipe."""
    try:
        if process.is_alive():
            with contextlib.suppress(OSError, ValueError):  # the pipe is already closed
                connection.send(("stop",))
            process.join(STOP_TIMEOUT)
            if process.is_alive():
                process.terminate()
                process.join(STOP_TIMEOUT)
            if process.is_alive():  # pragma: no cover - ignores SIGTERM
                process.kill()
        process.join()
    finally:
        connection.close()


# ------------------------------------------------------------------ the critic process


def _send_error(connection: Connection, error: Exception) -> None:
    try:
        error_bytes: bytes | None = cloudpickle.dumps(error)
    except Exception:
        error_bytes = None
    connection.send(("error", error_bytes, type(error).__name__, str(error), traceback.format_exc()))


def _process_exists(pid: int) -> bool:
    """:return: whether process ``pid`` exists and is not a zombie"""
    try:
        with open(f"/proc/{pid}/stat") as file:
            return file.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # pragma: no cover - exists, but not ours to signal
        return True
    return True


def _exit_without_main(main_pid: int) -> None:
    """Exit this process once the main process no longer exists, also in the middle of a round (a watchdog thread)."""
    while _process_exists(main_pid):
        time.sleep(1.0)
    os._exit(1)


def _next_message(connection: Connection) -> tuple[Any, ...] | None:
    """:return: the next message from the main process, or None once its end of the pipe is closed"""
    try:
        return connection.recv()
    except (EOFError, ConnectionResetError):
        return None


def _arrays_written_by_sampling(replay_buffer: ReplayBuffer) -> tuple[str, ...]:
    """:return: the arrays that ``replay_buffer.sample`` writes: SB3's NStepReplayBuffer sets ``timeouts[pos - 1]``"""
    return ("timeouts",) if isinstance(replay_buffer, NStepReplayBuffer) else ()


def _attach_arrays(replay_buffer: ReplayBuffer, replay_arrays: dict[str, th.Tensor]) -> list[tuple[np.ndarray, np.ndarray]]:
    """
    Give the critic process's ``replay_buffer`` (the buffer without its arrays) read-only numpy views of the shared
    arrays, except for the arrays that its sampling writes, which get private copies, so that the critic process writes
    nothing in the replay buffer: the main process's own sampling (which writes and restores) cannot interleave with it.
    A copy taken while the main process samples holds that sampling's ``timeouts[pos - 1]``, the value that the critic
    process's sampling sets there in every call itself: the samples are the same.

    :return: the (shared view, private copy) pairs, to copy at the start of each round
    """
    written = _arrays_written_by_sampling(replay_buffer)
    private = []
    for name, tensor in replay_arrays.items():
        view = tensor.numpy()
        view.flags.writeable = False
        if name in written:
            private.append((view, view.copy()))
            view = private[-1][1]
        setattr(replay_buffer, name, view)
    return private


def _explained(error: Exception, replay_buffer: ReplayBuffer) -> Exception:
    """:return: ``error``, or where it is a write into the read-only replay buffer, an error that says so"""
    if isinstance(error, ValueError) and "read-only" in str(error):
        return ValueError(
            f"async_critic: sampling {type(replay_buffer).__name__} writes the replay buffer's arrays ({error}), but the "
            "critic process reads the shared replay buffer without writing it (only SB3's NStepReplayBuffer's write of "
            "timeouts is provided for). Pass async_critic=False with this replay buffer class."
        )
    return error


def _critic_process_main(
    connection: Connection,
    main_connection: Connection,
    main_pid: int,
    replay_arrays: dict[str, th.Tensor],
    shared: SharedCriticState,
    setup: _ProcessSetup | None,
) -> None:
    """The critic process: set up its copies (``setup``, or the first message), then run rounds until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the main process decides
    main_connection.close()  # this process's copy of the main process's end: its EOF then tells that the main one is gone
    # under fork another child of the main process may hold a copy of that end too: also watch the main process's pid
    threading.Thread(target=_exit_without_main, args=(main_pid,), name="main process watchdog", daemon=True).start()
    th.set_num_threads(1)
    try:
        if setup is None:  # "spawn", "forkserver": sent down the pipe once this process runs
            message = _next_message(connection)
            if message is None:
                return
            setup = message[1]
        assert setup is not None
        policy = cloudpickle.loads(setup.policy_bytes)
        policy.set_training_mode(False)  # as the main process's critic step runs it
        optimizer = th.optim.Adam([param for qf in policy.q_networks() for param in qf.parameters()], **setup.optimizer_kwargs)
        replay_buffer = setup.replay_buffer
        private_arrays = _attach_arrays(replay_buffer, replay_arrays)
    except Exception as error:
        _send_error(connection, error)
        return
    connection.send(("ready", time.time()))
    while True:
        message = _next_message(connection)
        if message is None or message[0] == "stop":
            return
        _, seed, gradient_steps, buffer_attributes, vec_normalize_env, num_timesteps = message
        start = time.perf_counter()
        try:
            shared.load(policy, optimizer, actor=True)
            vars(replay_buffer).update(buffer_attributes)
            for shared_array, private_array in private_arrays:
                np.copyto(private_array, shared_array)
            np.random.seed(seed)  # ReplayBuffer.sample draws from numpy's global generator
            th.manual_seed(seed)  # target policy smoothing draws from torch's
            loss, q_mean = train_critic(
                policy, optimizer, replay_buffer, vec_normalize_env, setup.settings, gradient_steps, setup.fused, num_timesteps
            )
            shared.store(policy, optimizer, actor=False)
        except Exception as error:
            _send_error(connection, _explained(error, replay_buffer))
            continue
        connection.send(("done", loss, q_mean, time.perf_counter() - start, gradient_steps))
