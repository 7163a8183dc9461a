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
writes nothing but the shared critic state. So a round sees the replay buffer, the critic and the actor exactly as they
were when it started, whatever the timing.
"""

import contextlib
import copy
import inspect
import os
import signal
import threading
import time
import traceback
import weakref
from collections import deque
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any, NamedTuple

import cloudpickle
import numpy as np
import torch as th
import torch.multiprocessing as th_mp
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_qprop.common.critic_training import CriticPolicy, CriticSettings, train_critic

#: the multiprocessing start methods the critic process may use
START_METHODS = ("spawn", "forkserver", "fork")
#: the policy's modules that make up the critic state (the rest of the policy's state is the actor snapshot)
CRITIC_MODULES = ("qf", "qf_target", "qf_twins", "qf_twin_targets")
#: seconds the main process gives a stopped critic process to exit before it terminates it
STOP_TIMEOUT = 5.0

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
    """:return: a zero tensor in shared memory whose pages are only allocated when written (a fresh shm file)"""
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


def _check_shared_memory_space(nbytes: int) -> None:
    """Raise a ValueError if /dev/shm (where torch puts shared memory on Linux) has less than ``nbytes`` free."""
    try:
        stat = os.statvfs("/dev/shm")
    except OSError:  # pragma: no cover - no /dev/shm (not Linux)
        return
    free = stat.f_bavail * stat.f_frsize
    if nbytes > free:
        raise ValueError(
            f"async_critic: the replay buffer needs {nbytes / 1e9:.2f} GB of shared memory, but /dev/shm has "
            f"{free / 1e9:.2f} GB free. Lower buffer_size, enlarge /dev/shm (Docker: --shm-size) or pass async_critic=False."
        )


def share_replay_buffer(replay_buffer: ReplayBuffer) -> dict[str, th.Tensor]:
    """
    Move the replay buffer's numpy arrays into shared memory, in place: each array attribute becomes a numpy view of
    a shared tensor with the same contents (only the rows in use are copied; the rest of a fresh shared tensor is
    zeros that take no memory until written). Arrays already moved are left as they are, so this is cheap to repeat;
    a buffer replaced by ``load_replay_buffer`` is moved again.

    :return: the shared tensors, by attribute name, for the critic process
    """
    shared = _SHARED_ARRAYS.setdefault(replay_buffer, {})
    arrays = {name: value for name, value in vars(replay_buffer).items() if isinstance(value, np.ndarray)}
    to_share = {
        name: array
        for name, array in arrays.items()
        if not (name in shared and array.ctypes.data == shared[name].data_ptr() and array.shape == tuple(shared[name].shape))
    }
    _check_shared_memory_space(sum(array.nbytes for array in to_share.values()))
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


class CriticProcess:
    """
    The critic process, seen from the main process: start it, run rounds (:meth:`start_round`, then :meth:`wait` and
    :meth:`adopt`), :meth:`close` it. A daemon process; it is also stopped when this object is garbage collected or
    the interpreter exits (``weakref.finalize``), and it exits by itself when the main process is gone (the main
    process's end of the pipe closes, or its pid no longer exists: checked every second, also during a round).

    :param policy: the model's policy (pickled for the critic process, which keeps its own copy)
    :param optimizer: the critics' ``torch.optim.Adam``
    :param replay_buffer: the replay buffer; its arrays are moved into shared memory (:func:`share_replay_buffer`)
    :param settings: the critic's hyperparameters
    :param fused: train through the fused trainer (decided by the main process, which checked that it works)
    :param start_method: the multiprocessing start method (one of :data:`START_METHODS`)
    """

    def __init__(
        self,
        policy: CriticPolicy,
        optimizer: th.optim.Optimizer,
        replay_buffer: ReplayBuffer,
        settings: CriticSettings,
        fused: bool,
        start_method: str,
    ):
        optimizer_kwargs = _adam_kwargs(optimizer)
        self._shared = SharedCriticState(policy, optimizer)
        replay_arrays = share_replay_buffer(replay_buffer)
        skeleton = copy.copy(replay_buffer)  # the buffer without its arrays, which travel as shared tensors
        for name in replay_arrays:
            setattr(skeleton, name, None)
        self.start_method = start_method
        context = th_mp.get_context(start_method)
        self._connection, child_connection = context.Pipe()
        policy_bytes = cloudpickle.dumps(policy)
        args = (child_connection, self._connection, os.getpid(), policy_bytes, skeleton, replay_arrays, self._shared)
        self.process: BaseProcess = context.Process(  # type: ignore[attr-defined]
            target=_critic_process_main,
            args=(*args, optimizer_kwargs, settings, fused),
            name="QProp critic",
            daemon=True,
        )
        self._started_at = time.time()
        self.process.start()
        child_connection.close()
        self._finalizer = weakref.finalize(self, _stop_process, self.process, self._connection)
        #: whether a round is running (started and not yet waited for)
        self.busy = False
        #: seconds from the start of the process until it was ready for its first round (known after the first wait)
        self.startup_seconds: float | None = None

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
        try:
            self._connection.send(message)
        except OSError as error:  # BrokenPipeError: the critic process is gone
            raise self._exited() from error
        self.busy = True

    def wait(self) -> RoundResult:
        """
        Wait for the running round to end.

        :return: its result
        :raises: the round's error, with the critic process's traceback as its cause; a RuntimeError if the critic
            process died
        """
        assert self.busy, "no critic round is running"
        try:
            while True:
                message = self._receive()
                if message[0] == "ready":
                    self.startup_seconds = message[1] - self._started_at
                    continue
                if message[0] == "done":
                    return RoundResult(*message[1:])
                _, error_bytes, kind, text, formatted = message
                try:
                    error = cloudpickle.loads(error_bytes) if error_bytes is not None else RuntimeError(f"{kind}: {text}")
                except Exception:
                    error = RuntimeError(f"{kind}: {text}")
                raise error from _RemoteTraceback(formatted)
        finally:
            self.busy = False

    def _receive(self) -> tuple[Any, ...]:
        while not self._connection.poll(0.1):
            if not self.process.is_alive() and not self._connection.poll():
                raise self._exited()
        try:
            return self._connection.recv()
        except (EOFError, ConnectionResetError) as error:  # the critic process is gone: its end closed, or reset mid-read
            raise self._exited() from error

    def _exited(self) -> RuntimeError:
        """:return: the error that says that the critic process exited, and with which code"""
        self.process.join(STOP_TIMEOUT)
        hint = ""
        if self.start_method in ("spawn", "forkserver") and self.startup_seconds is None:
            hint = (
                f" With start method {self.start_method!r} the child imports the main module again: a script that "
                "trains at import time must do so under `if __name__ == '__main__':` (see its error above)."
            )
        return RuntimeError(f"QProp: the critic process exited with code {self.process.exitcode}.{hint}")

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


def _critic_process_main(
    connection: Connection,
    main_connection: Connection,
    main_pid: int,
    policy_bytes: bytes,
    replay_buffer: ReplayBuffer,
    replay_arrays: dict[str, th.Tensor],
    shared: SharedCriticState,
    optimizer_kwargs: dict[str, Any],
    settings: CriticSettings,
    fused: bool,
) -> None:
    """The critic process: set up its copies, then run rounds until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the main process decides
    main_connection.close()  # this process's copy of the main process's end: its EOF then tells that the main one is gone
    # under fork another child of the main process may hold a copy of that end too: also watch the main process's pid
    threading.Thread(target=_exit_without_main, args=(main_pid,), name="main process watchdog", daemon=True).start()
    th.set_num_threads(1)
    try:
        policy = cloudpickle.loads(policy_bytes)
        policy.set_training_mode(False)  # as the main process's critic step runs it
        optimizer = th.optim.Adam([param for qf in policy.q_networks() for param in qf.parameters()], **optimizer_kwargs)
        for name, tensor in replay_arrays.items():
            setattr(replay_buffer, name, tensor.numpy())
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
            np.random.seed(seed)  # ReplayBuffer.sample draws from numpy's global generator
            th.manual_seed(seed)  # target policy smoothing draws from torch's
            loss, q_mean = train_critic(
                policy, optimizer, replay_buffer, vec_normalize_env, settings, gradient_steps, fused, num_timesteps
            )
            shared.store(policy, optimizer, actor=False)
        except Exception as error:
            _send_error(connection, error)
            continue
        connection.send(("done", loss, q_mean, time.perf_counter() - start, gradient_steps))
