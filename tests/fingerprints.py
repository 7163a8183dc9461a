"""
Fingerprints of trained parameters: the settings of ``tests/test_fingerprints.py``, how each is trained and
fingerprinted, and the recorder of ``tests/fingerprints.json``.

Each setting trains a small model (Pendulum-v1, ``TOTAL_ITERATIONS`` iterations of ``n_steps=64``) and reduces its
state to sha256 hashes of the raw bytes of its tensors (the policy's ``state_dict()`` sorted by name: actor, V_phi,
the critics and their targets; the Adam states of the critic, of V_phi and, for ``policy_update="adam"``, of the actor;
VecNormalize's running statistics where there is one), and to float summaries (sum and norm of each parameter group)
that say how far a changed result is off.

Record (from a clean checkout of the commit whose behaviour is the reference, see the test module's docstring)::

    cd /tmp/clean_checkout && PYTHONPATH=. python -m tests.fingerprints --output /work/main/tests/fingerprints.json

``--settings NAME ...`` re-records those settings only (the others are kept), ``--note NAME=TEXT`` sets a setting's
note (why it was re-recorded); notes already in the file are kept otherwise.
"""

import argparse
import hashlib
import json
import subprocess
import sys
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import sb3_contrib
import stable_baselines3
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

import sb3_qprop
from sb3_qprop import QProp

FINGERPRINTS_PATH = Path(__file__).with_name("fingerprints.json")
#: iterations of learn() per setting: the first fills the replay buffer to learning_starts, all four train the critic
TOTAL_ITERATIONS = 4
#: the small, fast model of tests/test_run.py; every setting uses it, seed 0, on the CPU
SMALL = dict(n_steps=64, batch_size=32, learning_starts=64, buffer_size=10_000, qf_updates_ratio=0.5, seed=0, device="cpu")
#: the base setting, which the others vary one option at a time (the defaults, written out so that a change of a
#: default does not change the setting)
BASE = dict(
    eta_mode="conservative",
    policy_update="trpo",
    analytic_scaling="consistent",
    normalize_advantage=True,
    fused_critic=True,
    nu=0.0,
)


@dataclass(frozen=True)
class Setting:
    """
    One fingerprinted setting.

    :param kwargs: QProp's keyword arguments on top of ``SMALL`` and ``BASE``
    :param n_envs: environments of the vectorized Pendulum-v1
    :param vec_normalize: wrap the environments in ``VecNormalize`` (observations and rewards)
    """

    kwargs: dict[str, Any] = field(default_factory=dict)
    n_envs: int = 1
    vec_normalize: bool = False

    def config(self) -> dict[str, Any]:
        """:return: the setting as JSON data: recorded with its fingerprint, so that a changed definition is noticed"""
        return json.loads(json.dumps({**asdict(self), "kwargs": {**SMALL, **BASE, **self.kwargs}}))


#: The settings, defined here only (recorder and test read them from here): the base and one-at-a-time variations
SETTINGS: dict[str, Setting] = {
    "base": Setting(),
    "eta_standard": Setting(dict(eta_mode="standard")),
    "eta_aggressive": Setting(dict(eta_mode="aggressive")),
    "eta_none": Setting(dict(eta_mode="none")),
    "adam": Setting(dict(policy_update="adam")),
    "adam_4_steps": Setting(dict(policy_update="adam", policy_gradient_steps=4)),
    "original_scaling": Setting(dict(analytic_scaling="original")),
    "no_normalize_advantage": Setting(dict(normalize_advantage=False)),
    "autograd_critic": Setting(dict(fused_critic=False)),
    "twin_critics_smoothing": Setting(dict(policy_kwargs=dict(n_critics=2), target_policy_noise=0.2)),
    "async_fork": Setting(dict(async_critic=True, async_critic_start_method="fork")),
    "vec_normalize_2_envs": Setting(n_envs=2, vec_normalize=True),
    "eta_optimal": Setting(dict(eta_mode="optimal")),
    # PPO's update, with V_phi in PPO's combined loss (the default until V_phi's own fit after the step replaced it)
    "ppo": Setting(dict(policy_update="ppo", batch_size=16, ppo_clip_analytic=False, ppo_value_fit="combined")),
    "ppo_clip_analytic": Setting(dict(policy_update="ppo", batch_size=16, ppo_clip_analytic=True, ppo_value_fit="combined")),
    "ppo_optimal_nu": Setting(
        dict(
            policy_update="ppo",
            eta_mode="optimal",
            nu=0.5,
            off_policy_batch_size=64,
            ppo_clip_analytic=False,
            ppo_value_fit="combined",
        )
    ),
    # ... and with V_phi fitted after the step, n_value_updates epochs (10, n_epochs' default)
    "ppo_separate": Setting(
        dict(policy_update="ppo", batch_size=16, ppo_clip_analytic=True, ppo_value_fit="separate", n_value_updates=10)
    ),
    # nu != 0 with the trust-region and Adam steps (nu="auto" also fingerprints its running moments)
    "nu_fixed_trust_region": Setting(
        dict(nu=0.5, replay_trust_region=True, interpolate_log_std=False, off_policy_batch_size=64, off_policy_window=128)
    ),
    "nu_auto_fisher_trust_region": Setting(dict(nu="auto", replay_trust_region=True, off_policy_batch_size=64)),
    "nu_auto_adam": Setting(dict(policy_update="adam", nu="auto", interpolate_log_std=False, off_policy_batch_size=64)),
}


def train(setting: Setting) -> QProp:
    """:return: a model trained for ``TOTAL_ITERATIONS`` iterations in ``setting``"""
    env = make_vec_env("Pendulum-v1", n_envs=setting.n_envs, seed=0)
    if setting.vec_normalize:
        env = VecNormalize(env)
    model = QProp("MlpPolicy", env, **{**SMALL, **BASE, **setting.kwargs})
    model.learn(TOTAL_ITERATIONS * model.n_steps * setting.n_envs)
    env.close()
    return model


def _tensor_bytes(tensor: th.Tensor) -> bytes:
    return tensor.detach().cpu().contiguous().numpy().tobytes()


def _sha256(chunks: Iterable[bytes]) -> str:
    digest = hashlib.sha256()
    for chunk in chunks:
        digest.update(chunk)
    return digest.hexdigest()


def _optimizer_chunks(optimizer: th.optim.Optimizer) -> Iterable[bytes]:
    """The raw bytes of an optimizer's state tensors (by parameter index, then key), then its other state values."""
    state = optimizer.state_dict()["state"]
    for index in sorted(state):
        for key in sorted(state[index]):
            value = state[index][key]
            yield _tensor_bytes(value) if isinstance(value, th.Tensor) else repr(value).encode()


def _nu_moments_chunks(model: QProp) -> Iterable[bytes]:
    """The raw bytes of nu="auto"'s running average of the gradient moments (its state across iterations)."""
    moments = model._nu_rule.moments  # type: ignore[union-attr]
    yield np.asarray(moments.average, dtype=np.float64).tobytes()
    yield np.asarray(moments.weight, dtype=np.float64).tobytes()
    yield np.asarray(moments.square_weighted_var, dtype=np.float64).tobytes()


def _group_summaries(name: str, params: list[th.Tensor]) -> dict[str, float]:
    flat = th.cat([param.detach().reshape(-1).double() for param in params])
    return {f"{name}/sum": flat.sum().item(), f"{name}/norm": flat.norm().item()}


def fingerprint(model: QProp, setting: Setting) -> dict[str, Any]:
    """
    :return: ``hashes`` (sha256 of the raw bytes of each component's tensors), ``tensor_hashes`` (the first 16 hex
        digits of each state_dict tensor's sha256, to name the ones that differ) and ``summaries`` (sum and norm of
        each parameter group and of the critic's Adam moments, in float64)
    """
    policy = model.policy
    state_dict = policy.state_dict()
    names = sorted(state_dict)
    hashes = {
        "policy_state_dict": _sha256(_tensor_bytes(state_dict[name]) for name in names),
        "qf_optimizer": _sha256(_optimizer_chunks(model.qf_optimizer)),
        "value_optimizer": _sha256(_optimizer_chunks(policy.optimizer)),
    }
    if setting.kwargs.get("policy_update", BASE["policy_update"]) in ("adam", "ppo"):
        hashes["actor_optimizer"] = _sha256(_optimizer_chunks(model.actor_optimizer))
    if setting.kwargs.get("nu") == "auto":
        hashes["nu_moments"] = _sha256(_nu_moments_chunks(model))
    summaries = {
        **_group_summaries("actor", [param for _, param in policy.actor_named_parameters()]),
        **_group_summaries("value", policy.value_parameters()),
        **_group_summaries("critic", [param for qf in policy.q_networks() for param in qf.parameters()]),
        **_group_summaries("critic_target", [param for qf in policy.q_target_networks() for param in qf.parameters()]),
    }
    qf_state = model.qf_optimizer.state_dict()["state"]
    for key in ("exp_avg", "exp_avg_sq"):
        summaries.update(_group_summaries(f"qf_optimizer.{key}", [qf_state[index][key] for index in sorted(qf_state)]))
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        statistics = [
            vec_normalize.obs_rms.mean,
            vec_normalize.obs_rms.var,
            vec_normalize.ret_rms.mean,
            vec_normalize.ret_rms.var,
        ]
        counts = [vec_normalize.obs_rms.count, vec_normalize.ret_rms.count]
        hashes["vec_normalize"] = _sha256(
            [*(np.asarray(x, dtype=np.float64).tobytes() for x in statistics), repr(counts).encode()]
        )
        summaries.update(_group_summaries("vec_normalize.obs_mean", [th.as_tensor(vec_normalize.obs_rms.mean)]))
    return {
        "hashes": hashes,
        "tensor_hashes": {name: hashlib.sha256(_tensor_bytes(state_dict[name])).hexdigest()[:16] for name in names},
        "summaries": summaries,
    }


def versions() -> dict[str, str]:
    """:return: the versions of the packages the fingerprints depend on"""
    return {
        "python": sys.version.split()[0],
        "torch": th.__version__,
        "numpy": np.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "sb3_contrib": sb3_contrib.__version__,
        "gymnasium": gymnasium.__version__,
    }


def source_commit() -> tuple[str, bool]:
    """:return: the commit of the checkout sb3_qprop is imported from, and whether its sb3_qprop/ differs from it"""
    root = Path(sb3_qprop.__file__).resolve().parents[1]
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True).stdout
    status = subprocess.run(
        ["git", "status", "--porcelain", "--", "sb3_qprop"], cwd=root, capture_output=True, text=True, check=True
    ).stdout
    return commit.strip(), bool(status.strip())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--output", type=Path, default=FINGERPRINTS_PATH, help="the JSON file (kept settings are read from it)"
    )
    parser.add_argument("--settings", nargs="+", choices=sorted(SETTINGS), help="re-record these settings only")
    parser.add_argument("--note", action="append", default=[], metavar="NAME=TEXT", help="why NAME was re-recorded")
    parser.add_argument(
        "--allow-dirty", action="store_true", help="record although sb3_qprop/ differs from the checkout's commit"
    )
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    commit, dirty = source_commit()
    print(f"sb3_qprop from {sb3_qprop.__file__} (commit {commit}{', modified' if dirty else ''})")
    if dirty and not args.allow_dirty:
        parser.error("sb3_qprop/ differs from the commit: record from a clean checkout (or pass --allow-dirty)")
    notes = dict(note.split("=", 1) for note in args.note)
    unknown = set(notes) - set(SETTINGS)
    if unknown:
        parser.error(f"--note for unknown settings {sorted(unknown)}")
    old = json.loads(args.output.read_text()) if args.output.exists() else {"settings": {}}
    names = args.settings or list(SETTINGS)
    recorded = {}
    for name, setting in SETTINGS.items():
        if name not in names:
            if name not in old["settings"]:
                parser.error(f"{name} is not in {args.output}: record it too")
            recorded[name] = old["settings"][name]
            continue
        print(f"recording {name}", flush=True)
        entry = {"config": setting.config(), "commit": commit, **fingerprint(train(setting), setting)}
        entry["notes"] = notes.get(name, old["settings"].get(name, {}).get("notes", ""))
        recorded[name] = entry
    data = {
        "about": "Written by python -m tests.fingerprints, checked by tests/test_fingerprints.py (docstring: re-recording)",
        "commit": commit if args.settings is None else old.get("commit", commit),
        "versions": versions(),
        "settings": recorded,
    }
    args.output.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
