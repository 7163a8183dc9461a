"""rl-zoo3 integration: ``python -m sb3_qprop.zoo`` trains, evaluates, tunes and plots QProp, PPO and TRPO."""

import inspect
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest
import torch as th
import yaml
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_qprop import QProp
from sb3_qprop.zoo import add_default_conf_file, default_conf_file, hyperparams_dir, register, zoo_hyperparams_dir
from sb3_qprop.zoo import fallback as fallback_module
from sb3_qprop.zoo.fallback import (
    FALLBACKS,
    PPO_ONLY_KEYS,
    QPROP_KEY_OF_PPO_KEY,
    QPROP_KEY_OF_TRPO_KEY,
    TRPO_ONLY_KEYS,
    QPropHyperparams,
    base_conf_file,
    fallback,
)
from sb3_qprop.zoo.hyperparams_opt import (
    CONTROL_VARIATE_PARAMS,
    N_STEPS_CHOICES_ENV,
    convert_qprop_params,
    convert_qprop_ppo_params,
    sample_qprop_params,
    sample_qprop_ppo_params,
)

ROOT = Path(__file__).resolve().parents[1]
ENVS = [
    "Ant-v5",
    "HalfCheetah-v5",
    "Hopper-v5",
    "Humanoid-v5",
    "Reacher-v5",
    "Swimmer-v5",
    "Walker2d-v5",
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
    "Pendulum-v1",
]
CLASSES = {"qprop": QProp, "ppo": PPO, "trpo": TRPO}
# Keys of an rl-zoo3 YAML entry that ExperimentManager consumes instead of passing them to the algorithm (bar policy).
ZOO_KEYS = set(fallback_module.ZOO_KEYS) - {"policy"}
# rl-zoo3's values of its keys that an entry leaves out (the others default to nothing).
ZOO_DEFAULTS = {"normalize": False, "n_envs": 1}
# (env, QProp key) -> the measured reason why qprop.yml departs from TRPO's value there. None at present.
QPROP_TRPO_EXCEPTIONS: dict[tuple[str, str], str] = {}
# Environments that neither qprop.yml nor trpo.yml of this package has, and rl-zoo3's trpo.yml has (Box actions).
FALLBACK_ENVS = ["MountainCarContinuous-v0", "BipedalWalker-v3"]
# The module rl-zoo3 reads as the hyperparameter file of each of QProp's algorithms where the fallback applies.
FALLBACK_CONF = FALLBACKS["qprop"].conf
PPO_FALLBACK_CONF = FALLBACKS["qprop-ppo"].conf
# Each of QProp's algorithms with its base algorithm's class and the keys of that class that QProp lacks.
BASES = {"qprop": (TRPO, QPROP_KEY_OF_TRPO_KEY, TRPO_ONLY_KEYS), "qprop-ppo": (PPO, QPROP_KEY_OF_PPO_KEY, PPO_ONLY_KEYS)}

# Tiny runs: 1024 steps of Pendulum-v1 in batches of 256 (one env), evaluated twice.
ENV = "Pendulum-v1"
TINY = ["--env", ENV, "-n", "1024", "--eval-freq", "512", "--eval-episodes", "2", "--num-threads", "1", "--seed", "0"]
TINY_HYPERPARAMS = ["n_steps:256", "n_envs:1"]
# QProp: critic training from the first batch, and VecNormalize (not in Pendulum's entry) so that the zoo runs cover
# the replay buffer's normalisation and enjoy's loading of the statistics.
QPROP_TINY_HYPERPARAMS = [*TINY_HYPERPARAMS, "learning_starts:256", "normalize:True"]
PIPE = dict(stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
SUBPROCESS_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg"}


def zoo_command(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "sb3_qprop.zoo", *map(str, args)]


def zoo(*args: str | Path, cwd: Path, env: dict[str, str] | None = None) -> str:
    """Run ``python -m sb3_qprop.zoo ARGS``, check that it succeeds and return its output."""
    result = subprocess.run(
        zoo_command(*args), cwd=cwd, env=env or SUBPROCESS_ENV, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, f"{args}\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
    return result.stdout


def read_yaml(path: Path) -> dict:
    """:return: a YAML file rl-zoo3 wrote (args.yml and config.yml hold Python objects)"""
    return dict(yaml.load(path.read_text(), Loader=yaml.UnsafeLoader))


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, tuple[Path, str]]:
    """One tiny training run per algorithm, with identical settings, in one log folder: algo -> (run folder, output)."""
    log_folder = tmp_path_factory.mktemp("logs")
    results = {}
    for algo in CLASSES:
        hyperparams = QPROP_TINY_HYPERPARAMS if algo == "qprop" else TINY_HYPERPARAMS
        extra = ["--save-replay-buffer"] if algo == "qprop" else []
        output = zoo("train", "--algo", algo, *TINY, "-f", log_folder, "--hyperparams", *hyperparams, *extra, cwd=log_folder)
        results[algo] = (log_folder / algo / f"{ENV}_1", output)
    return results


def test_register():
    register()
    assert ALGOS["qprop"] is QProp and ALGOS["qprop-ppo"] is QProp
    assert HYPERPARAMS_SAMPLER["qprop"] is sample_qprop_params
    assert HYPERPARAMS_CONVERTER["qprop"]({"n_steps": 1000}) == {"n_steps": 1000}
    assert HYPERPARAMS_SAMPLER["qprop-ppo"] is sample_qprop_ppo_params
    assert HYPERPARAMS_CONVERTER["qprop-ppo"] is convert_qprop_ppo_params


def load_hyperparams(algo: str) -> dict:
    """:return: this package's ``<algo>.yml``, entry by entry"""
    return yaml.safe_load((hyperparams_dir() / f"{algo}.yml").read_text())


@pytest.mark.parametrize("algo", list(CLASSES))
def test_hyperparams_cover_envs(algo):
    entries = load_hyperparams(algo)
    signature = inspect.signature(CLASSES[algo].__init__).parameters
    for env_id in ENVS:
        assert env_id in entries, f"{env_id} missing in {algo}.yml"
        entry = entries[env_id]
        assert entry["policy"] == "MlpPolicy" and entry["n_timesteps"] > 0
        unknown = set(entry) - ZOO_KEYS - set(signature)
        assert not unknown, f"{algo}.yml, {env_id}: {unknown} are not {CLASSES[algo].__name__} arguments"


def test_qprop_hyperparams_are_the_papers_critic_settings():
    entries = load_hyperparams("qprop")
    # The critic's settings are the paper's everywhere (Appendix D); the control variate's weight is the cross-fitted
    # optimal eta everywhere (measured best against the paper's conservative eta, docs/benchmarks/optimal_eta.md)
    paper = dict(qf_learning_rate=1e-3, qf_batch_size=64, qf_updates_ratio=1.0, buffer_size=1_000_000, tau=0.001)
    paper.update(eta_mode="optimal", policy_update="trpo")
    for env_id, entry in entries.items():
        assert {key: entry[key] for key in paper} == paper, env_id
    # Other envs: the paper's batch and trust region, QProp's defaults for the CG solve and the value function
    default = entries["default"]
    assert (default["n_steps"], default["gae_lambda"], default["gamma"], default["target_kl"]) == (1000, 0.97, 0.99, 0.01)
    assert not {"n_envs", "normalize", "cg_max_steps", "cg_damping", "n_value_updates"} & set(default)


def test_qprop_hyperparams_take_trpos_settings():
    """
    Every env of trpo.yml: qprop.yml's own entry holds the fallback's value (sb3_qprop.zoo.fallback: TRPO's value)
    of every key that TRPO's entry sets and QProp shares, and rl-zoo3's defaults of the zoo keys that it leaves out;
    or a measured exception.
    """
    entries, trpo_entries = load_hyperparams("qprop"), load_hyperparams("trpo")
    defaults = {name: p.default for name, p in inspect.signature(QProp.__init__).parameters.items()} | ZOO_DEFAULTS
    for env_id in trpo_entries:
        resolved = fallback("qprop", env_id)
        assert resolved is not None and resolved.base_file == hyperparams_dir() / "trpo.yml"
        assert set(resolved.left_out) <= set(TRPO_ONLY_KEYS), f"{env_id}: map the new TRPO keys"
        from_trpo = {key: value for key, value in resolved.hyperparams.items() if resolved.sources[key] != "default"}
        for key, trpo_value in (ZOO_DEFAULTS | from_trpo).items():
            qprop_value = entries[env_id].get(key, defaults.get(key))
            if (env_id, key) in QPROP_TRPO_EXCEPTIONS:
                assert qprop_value != trpo_value, f"{env_id}, {key}: the exception is stale"
            else:
                assert qprop_value == trpo_value, f"{env_id}, {key}: qprop.yml {qprop_value!r}, trpo.yml {trpo_value!r}"


@pytest.mark.parametrize("algo", list(BASES))
def test_shared_keys(algo):
    """The keys QProp shares with its base algorithm: every argument of it is shared (under QProp's name) or its own."""
    base_class, qprop_key_of, base_only = BASES[algo]
    rule = FALLBACKS[algo]
    assert (rule.base, rule.qprop_key_of_base_key, rule.base_only_keys) == (
        base_class.__name__.lower(),
        qprop_key_of,
        base_only,
    )
    qprop_args = set(inspect.signature(QProp.__init__).parameters) - {"self", "env", "_init_setup_model"}
    base_args = set(inspect.signature(base_class.__init__).parameters) - {"self", "env", "_init_setup_model"}
    zoo_keys = set(fallback_module.ZOO_KEYS)
    assert set(qprop_key_of) | set(base_only) == base_args | zoo_keys
    assert set(qprop_key_of.values()) <= qprop_args | zoo_keys
    assert not set(base_only) & qprop_args
    # Every key of every entry of the base algorithm, of this package's file and rl-zoo3's, is known.
    for path in (hyperparams_dir() / f"{rule.base}.yml", zoo_hyperparams_dir() / f"{rule.base}.yml"):
        for env_id, entry in yaml.safe_load(path.read_text()).items():
            assert set(entry) <= set(qprop_key_of) | set(base_only), f"{path}, {env_id}"
    if algo == "qprop":
        assert QPROP_KEY_OF_TRPO_KEY["n_critic_updates"] == "n_value_updates"
        assert "n_critic_updates" not in qprop_args and "n_value_updates" not in base_args
        shared, left_out = rule.overlay({"n_critic_updates": 15, "use_sde": True, "gamma": 0.9, "normalize": True})
        assert shared == {"n_value_updates": 15, "gamma": 0.9, "normalize": True} and left_out == {"use_sde": True}
    else:  # PPO's keys keep their names; what QProp lacks is left out, and so is a key that neither class has
        assert all(key == value for key, value in qprop_key_of.items())
        shared, left_out = rule.overlay({"clip_range_vf": 0.2, "n_epochs": 5, "normalize": True, "unknown": 1})
        assert shared == {"n_epochs": 5, "normalize": True} and left_out == {"clip_range_vf": 0.2, "unknown": 1}


@pytest.mark.parametrize("env_id", FALLBACK_ENVS)
def test_fallback_takes_trpos_settings(env_id):
    """An env only rl-zoo3's trpo.yml has: qprop.yml's default, overlaid with TRPO's entry (without gSDE)."""
    own, default = load_hyperparams("qprop"), load_hyperparams("qprop")["default"]
    assert env_id not in own and env_id not in load_hyperparams("trpo")
    trpo_file = zoo_hyperparams_dir() / "trpo.yml"
    assert base_conf_file("trpo", env_id) == trpo_file and default_conf_file("qprop", env_id) == FALLBACK_CONF
    trpo_entry = yaml.safe_load(trpo_file.read_text())[env_id]
    resolved = QPropHyperparams("qprop", verbose=False)[env_id]
    assert (resolved["normalize"], resolved["n_envs"], resolved["n_timesteps"]) == (True, 2, trpo_entry["n_timesteps"])
    assert not set(TRPO_ONLY_KEYS) & set(resolved)
    if env_id == "BipedalWalker-v3":  # rl-zoo3's MuJoCo defaults
        assert trpo_entry["n_steps"] == 1024 and trpo_entry["sub_sampling_factor"] == 1
        expected = dict(n_steps=1024, batch_size=128, gae_lambda=0.95, cg_max_steps=25, cg_damping=0.1)
        expected.update(n_value_updates=20, learning_rate=1e-3, gamma=0.99)
        assert {key: resolved[key] for key in expected} == expected
    else:  # TRPO's entry sets no n_steps (TRPO's class default, untuned): QProp keeps the paper's
        assert trpo_entry["use_sde"] and "n_steps" not in trpo_entry
        assert (resolved["n_steps"], resolved["gae_lambda"]) == (default["n_steps"], default["gae_lambda"])
    # The critic's settings and the KL step (set by neither entry) are qprop.yml's default.
    for key in ("qf_learning_rate", "qf_batch_size", "qf_updates_ratio", "buffer_size", "learning_starts", "tau"):
        assert resolved[key] == default[key]
    assert resolved["target_kl"] == 0.01 and resolved["policy_update"] == "trpo"


def test_fallback_prints_sources(capsys):
    hyperparams = QPropHyperparams("qprop")
    assert "MountainCarContinuous-v0" in hyperparams and capsys.readouterr().out == ""  # no lookup, no print
    entry = hyperparams["MountainCarContinuous-v0"]
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("QProp has no entry for MountainCarContinuous-v0") and str(zoo_hyperparams_dir()) in lines[0]
    by_key = {line.split(":")[0].strip(): line for line in lines[1:-1]}
    assert set(by_key) == set(entry)
    assert by_key["n_envs"].endswith("<- rl-zoo3's trpo.yml, MountainCarContinuous-v0")
    assert by_key["n_steps"].endswith("<- qprop.yml, default")
    assert lines[-1] == "Left out, TRPO's keys that QProp lacks: sde_sample_freq: 4, use_sde: True"
    hyperparams["BipedalWalker-v3"]
    output = capsys.readouterr().out
    assert "n_value_updates: 20" in output and "BipedalWalker-v3 (n_critic_updates)" in output
    hyperparams["Hopper-v5"]  # an entry of its own: nothing to say
    assert capsys.readouterr().out == ""


def test_fallback_leaves_own_entries_alone():
    """Envs with an entry in qprop.yml get it unchanged (from qprop.yml); envs without a TRPO entry get the default."""
    own = load_hyperparams("qprop")
    hyperparams = QPropHyperparams("qprop", verbose=False)
    for env_id, entry in own.items():
        assert hyperparams[env_id] == entry
        if env_id != "default":
            assert default_conf_file("qprop", env_id) == hyperparams_dir() / "qprop.yml"
    # This package's trpo.yml comes before rl-zoo3's (Pendulum-v1 is in both)
    assert base_conf_file("trpo", "Pendulum-v1") == hyperparams_dir() / "trpo.yml"
    assert fallback("qprop", "Hopper-v4").base_file == zoo_hyperparams_dir() / "trpo.yml"  # type: ignore[union-attr]
    # No TRPO entry anywhere (rl-zoo3's trpo.yml only has its untuned default): qprop.yml and its default entry
    assert fallback("qprop", "HumanoidStandup-v5") is None and fallback("qprop", "default") is None
    assert "HumanoidStandup-v5" not in hyperparams
    assert default_conf_file("qprop", "HumanoidStandup-v5") == hyperparams_dir() / "qprop.yml"
    with pytest.raises(KeyError):
        hyperparams["HumanoidStandup-v5"]


def zoo_kwargs(entry: dict) -> dict:
    """:return: the QProp keyword arguments of a resolved entry, as rl-zoo3 makes them (schedules, policy_kwargs)"""
    from rl_zoo3 import exp_manager

    kwargs = exp_manager.ExperimentManager._preprocess_schedules({k: v for k, v in entry.items() if k not in ZOO_KEYS})
    if isinstance(kwargs.get("policy_kwargs"), str):  # rl-zoo3 evaluates it in its module's namespace
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], dict(vars(exp_manager)))
    return kwargs


@pytest.mark.parametrize("algo", list(FALLBACKS))
def test_fallback_entries_construct_qprop(algo):
    """Every entry the fallback gives (every env of both base files without one in QProp's file) is valid for QProp."""
    own, hyperparams = load_hyperparams(algo), QPropHyperparams(algo, verbose=False)
    fallback_ids = [env_id for env_id in hyperparams if env_id not in own]
    expected = [*FALLBACK_ENVS, "Hopper-v4"] + (["Hopper-v5", "HalfCheetah-v5", "Pendulum-v1"] if algo == "qprop-ppo" else [])
    assert set(expected) <= set(fallback_ids)
    assert not {"default", "atari", "CarRacing-v3"} & set(fallback_ids)  # no env's, or a CnnPolicy (QProp has none)
    env = make_vec_env("Pendulum-v1")
    entries = {repr(sorted(hyperparams[env_id].items())): hyperparams[env_id] for env_id in fallback_ids}
    for entry in entries.values():  # each distinct one once
        model = QProp(env=env, **zoo_kwargs(entry))
        assert model.policy_update == ("ppo" if algo == "qprop-ppo" else "trpo")
    env.close()


# qprop-ppo: QProp's critic settings, as qprop.yml's default has them (the paper's), and the keys of PPO's tuned
# entries that the resolved entries must hold.
CRITIC_KEYS = ("eta_mode", "qf_learning_rate", "qf_batch_size", "qf_updates_ratio", "buffer_size", "learning_starts", "tau")
PPO_TUNED_KEYS = ("n_steps", "batch_size", "learning_rate", "n_epochs", "clip_range", "gae_lambda", "gamma")
PPO_TUNED_KEYS += ("policy_kwargs", "normalize", "n_envs")


def test_qprop_ppo_default_is_ppos():
    """
    qprop-ppo.yml: only a default entry, with PPO's class defaults (SB3's signature) for every argument QProp shares,
    PPO's networks, QProp's critic settings as qprop.yml's default has them, and QProp-PPO's ppo_clip_analytic and
    ppo_value_fit (n_value_updates left out: it follows n_epochs).
    """
    entries = load_hyperparams("qprop-ppo")
    assert list(entries) == ["default"]  # every env's entry is the fallback's
    default = entries["default"]
    ppo_defaults = {name: parameter.default for name, parameter in inspect.signature(PPO.__init__).parameters.items()}
    ppo_args = set(fallback_module.PPO_ARGS_SHARED) - set(fallback_module.SB3_ARGS_SHARED)
    assert ppo_args == {"learning_rate", "n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "clip_range"} | {
        "normalize_advantage", "ent_coef", "vf_coef", "max_grad_norm", "target_kl"
    }  # fmt: skip
    assert {key: default[key] for key in ppo_args} == {key: ppo_defaults[key] for key in ppo_args}
    assert default["target_kl"] is None and default["policy_update"] == "ppo" and default["policy"] == "MlpPolicy"
    qprop_default = load_hyperparams("qprop")["default"]
    assert {key: default[key] for key in CRITIC_KEYS} == {key: qprop_default[key] for key in CRITIC_KEYS}
    own = {"policy", "n_timesteps", "policy_update", "policy_kwargs", "ppo_clip_analytic", "ppo_value_fit"}
    assert set(default) == ppo_args | set(CRITIC_KEYS) | own
    qprop_defaults = inspect.signature(QProp.__init__).parameters
    assert default["ppo_clip_analytic"] is qprop_defaults["ppo_clip_analytic"].default is True  # written out, as shipped
    assert default["ppo_value_fit"] == qprop_defaults["ppo_value_fit"].default == "separate"
    assert QProp(env=ENV, **zoo_kwargs({**default, "n_epochs": 20})).n_value_updates == 20  # follows n_epochs
    # PPO's networks (QProp's own default actor is the paper's 100-50-25): the same actor and V_phi as PPO's MlpPolicy
    env = make_vec_env(ENV)
    ppo, qprop = PPO("MlpPolicy", env).policy, QProp(env=env, **zoo_kwargs(default)).policy
    assert QProp("MlpPolicy", env).policy.net_arch != ppo.net_arch  # without the default's policy_kwargs
    for attribute in ("net_arch", "activation_fn", "ortho_init", "log_std_init"):
        assert getattr(qprop, attribute) == getattr(ppo, attribute), attribute
    for module in ("mlp_extractor", "action_net", "value_net"):
        shapes = [[p.shape for p in getattr(policy, module).parameters()] for policy in (qprop, ppo)]
        assert shapes[0] == shapes[1], module
    env.close()


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HalfCheetah-v5"])
def test_qprop_ppo_takes_ppos_settings(env_id):
    """qprop-ppo on an env of this package's ppo.yml: every key of PPO's entry (all shared), over the default."""
    ppo_entry = load_hyperparams("ppo")[env_id]
    assert default_conf_file("ppo", env_id) == hyperparams_dir() / "ppo.yml"
    assert default_conf_file("qprop-ppo", env_id) == PPO_FALLBACK_CONF
    resolved = QPropHyperparams("qprop-ppo", verbose=False)[env_id]
    assert {key: resolved[key] for key in PPO_TUNED_KEYS} == {key: ppo_entry[key] for key in PPO_TUNED_KEYS}
    assert {key: resolved[key] for key in ppo_entry} == ppo_entry
    assert (
        resolved["normalize"] is True
        and resolved["n_envs"] == 1
        and "net_arch=dict(pi=[256, 256]" in resolved["policy_kwargs"]
    )
    default = load_hyperparams("qprop-ppo")["default"]
    assert {key: resolved[key] for key in default if key not in ppo_entry} == {
        k: v for k, v in default.items() if k not in ppo_entry
    }
    assert resolved["policy_update"] == "ppo" and resolved["target_kl"] is None


def test_qprop_ppo_leaves_gsde_out(capsys):
    """Pendulum-v1's PPO entry uses gSDE, which QProp lacks: left out, in one printed line; the rest is PPO's."""
    ppo_entry = load_hyperparams("ppo")["Pendulum-v1"]
    assert ppo_entry["use_sde"] is True and ppo_entry["sde_sample_freq"] == 4
    hyperparams = QPropHyperparams("qprop-ppo")
    assert "Pendulum-v1" in hyperparams and capsys.readouterr().out == ""
    resolved = hyperparams["Pendulum-v1"]
    lines = capsys.readouterr().out.splitlines()
    assert not set(PPO_ONLY_KEYS) & set(resolved)
    assert [line for line in lines if line.startswith("Left out")] == [
        "Left out, PPO's keys that QProp lacks: sde_sample_freq: 4, use_sde: True"
    ]
    assert lines[0].startswith("QProp has no entry for Pendulum-v1") and "PPO's entry for Pendulum-v1" in lines[0]
    shared = {key: value for key, value in ppo_entry.items() if key not in PPO_ONLY_KEYS}
    assert {key: resolved[key] for key in shared} == shared
    by_key = {line.split(":")[0].strip(): line for line in lines[1:-1]}
    assert set(by_key) == set(resolved)
    assert by_key["n_envs"].endswith("<- ppo.yml, Pendulum-v1") and by_key["batch_size"].endswith("<- qprop-ppo.yml, default")


def test_qprop_ppo_merges_policy_kwargs(capsys):
    """A PPO entry whose policy_kwargs leave the network out: PPO's default network, not QProp's."""
    ppo_entry = yaml.safe_load((zoo_hyperparams_dir() / "ppo.yml").read_text())["MountainCarContinuous-v0"]
    assert ppo_entry["policy_kwargs"] == "dict(log_std_init=-3.29, ortho_init=False)" and ppo_entry["use_sde"]
    resolved = QPropHyperparams("qprop-ppo")["MountainCarContinuous-v0"]
    assert "policy_kwargs" in capsys.readouterr().out.split("over qprop-ppo.yml, default")[0].splitlines()[-1]
    policy_kwargs = zoo_kwargs(resolved)["policy_kwargs"]
    expected = dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=th.nn.Tanh, log_std_init=-3.29, ortho_init=False)
    assert policy_kwargs == expected
    assert (resolved["n_steps"], resolved["batch_size"], resolved["clip_range"]) == (8, 256, 0.1)  # rl-zoo3's PPO entry
    # An entry that sets every key of the default's policy_kwargs keeps its own, unchanged (and nothing says "over").
    assert fallback("qprop-ppo", "Hopper-v5").merged == ()  # type: ignore[union-attr]


def test_train_fallback(tmp_path):
    """``train --algo qprop`` on an env only rl-zoo3's trpo.yml has: TRPO's settings, -params on top."""
    env_id = "MountainCarContinuous-v0"
    args = ["--env", env_id, "-n", "256", "--eval-freq", "-1", "--num-threads", "1", "--seed", "0", "-f", tmp_path]
    output = zoo("train", "--algo", "qprop", *args, "--hyperparams", "n_steps:128", "learning_starts:128", cwd=tmp_path)
    assert f"Loading hyperparameters from: {FALLBACK_CONF}" in output
    assert "Left out, TRPO's keys that QProp lacks: sde_sample_freq: 4, use_sde: True" in output
    run = tmp_path / "qprop" / f"{env_id}_1" / env_id
    config, run_args = read_yaml(run / "config.yml"), read_yaml(run / "args.yml")
    assert run_args["conf_file"] == FALLBACK_CONF
    assert (config["normalize"], config["n_envs"], config["n_timesteps"], config["n_steps"]) == (True, 2, 50000, 128)
    assert "use_sde" not in config and (run / "vecnormalize.pkl").is_file()


def test_eval_env_takes_the_entrys_env_kwargs(tmp_path):
    """An entry's ``env_kwargs`` reach the evaluation env too (rl-zoo3 2.9.2 gives them to the training env alone).

    Here the kwarg changes the observation (Hopper-v5 with its x position: 12 entries, not 11), so an evaluation on the
    env's defaults fails at the first evaluation.
    """
    conf = tmp_path / "hopper.yml"
    conf.write_text(
        "Hopper-v5:\n  policy: 'MlpPolicy'\n  n_timesteps: 256\n  n_steps: 64\n  learning_starts: 64\n"
        "  env_kwargs:\n    exclude_current_positions_from_observation: False\n"
    )
    args = ["--env", "Hopper-v5", "--eval-freq", "128", "--eval-episodes", "1", "--num-threads", "1", "--seed", "0"]
    zoo("train", "--algo", "qprop", *args, "-conf", conf, "-f", tmp_path, cwd=tmp_path)
    run = tmp_path / "qprop" / "Hopper-v5_1"
    evaluations = np.load(run / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [128, 256]
    model = QProp.load(run / "best_model.zip", device="cpu")
    assert model.observation_space.shape == (12,)


def test_train_qprop_ppo(tmp_path):
    """``train --algo qprop-ppo`` on Pendulum-v1: PPO's entry (gSDE left out), PPO's update, -params on top; saved."""
    args = ["--env", ENV, "-n", "600", "--eval-freq", "-1", "--num-threads", "1", "--seed", "0", "-f", tmp_path]
    hyperparams = ["n_steps:128", "n_envs:2", "learning_starts:128"]
    output = zoo("train", "--algo", "qprop-ppo", *args, "--hyperparams", *hyperparams, cwd=tmp_path)
    assert f"Loading hyperparameters from: {PPO_FALLBACK_CONF}" in output
    assert "Left out, PPO's keys that QProp lacks: sde_sample_freq: 4, use_sde: True" in output
    assert "clip_fraction" in output  # PPO's update logs
    run = tmp_path / "qprop-ppo" / f"{ENV}_1"
    config, run_args = read_yaml(run / ENV / "config.yml"), read_yaml(run / ENV / "args.yml")
    assert run_args["algo"] == "qprop-ppo" and run_args["conf_file"] == PPO_FALLBACK_CONF
    assert config["policy_update"] == "ppo" and (config["n_steps"], config["n_envs"]) == (128, 2)
    ppo_entry = load_hyperparams("ppo")[ENV]
    assert (config["gamma"], config["learning_rate"], config["n_epochs"]) == (0.9, ppo_entry["learning_rate"], 10)
    assert not set(PPO_ONLY_KEYS) & set(config)
    model = QProp.load(run / f"{ENV}.zip")
    assert model.policy_update == "ppo" and model.num_timesteps == 768  # 3 iterations of 2 x 128 steps
    assert model.policy.net_arch == dict(pi=[64, 64], vf=[64, 64])


def test_qprop_constructs_from_every_entry():
    for env_id, entry in load_hyperparams("qprop").items():
        env = make_vec_env("Pendulum-v1" if env_id == "default" else env_id, n_envs=entry.get("n_envs", 1))
        env = VecNormalize(env) if entry.get("normalize") else env
        QProp(env=env, **{key: value for key, value in entry.items() if key not in ZOO_KEYS})
        env.close()


def test_td3_reference_entries_are_rl_zoo3s():
    """hyperparams/td3.yml: rl-zoo3's tuned TD3 values for the v4 MuJoCo tasks, unchanged, under the v5 ids."""
    import rl_zoo3
    from stable_baselines3 import TD3

    ours = yaml.safe_load((hyperparams_dir() / "td3.yml").read_text())
    zoo_entries = yaml.safe_load((Path(rl_zoo3.__file__).parent / "hyperparams" / "td3.yml").read_text())
    signature = inspect.signature(TD3.__init__).parameters
    assert {"Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"} <= set(ours)
    for env_id, entry in ours.items():
        assert entry == zoo_entries[env_id.replace("-v5", "-v4")], env_id
        assert not set(entry) - ZOO_KEYS - set(signature) - {"noise_type", "noise_std"}, env_id
    assert default_conf_file("td3", "Hopper-v5") == hyperparams_dir() / "td3.yml"
    assert default_conf_file("td3", "Pendulum-v1") is None  # rl-zoo3's own td3.yml


def test_hyperparams_folder_is_the_source_folder():
    # Editable install or source checkout: the canonical files, no copies.
    assert hyperparams_dir().resolve() == (ROOT / "hyperparams").resolve()


def test_default_conf_file():
    folder = hyperparams_dir()
    assert default_conf_file("qprop", "Hopper-v5") == folder / "qprop.yml"
    # No entry in qprop.yml nor a TRPO one: qprop.yml's "default" entry (rl-zoo3 has no qprop.yml)
    assert default_conf_file("qprop", "HumanoidStandup-v5") == folder / "qprop.yml"
    assert default_conf_file("qprop", "MountainCarContinuous-v0") == FALLBACK_CONF  # rl-zoo3's trpo.yml has one
    assert default_conf_file("ppo", "Hopper-v5") == folder / "ppo.yml"
    # qprop-ppo: the fallback where PPO has an entry (this package's ppo.yml or rl-zoo3's), qprop-ppo.yml's default
    # where it has none or one QProp cannot take (rl-zoo3's CnnPolicy entries, its Atari entry)
    for env_id in ("Hopper-v5", "Pendulum-v1", "Hopper-v4", "MountainCarContinuous-v0", "CartPole-v1"):
        assert default_conf_file("qprop-ppo", env_id) == PPO_FALLBACK_CONF, env_id
    for env_id in ("HumanoidStandup-v5", "CarRacing-v3", "PongNoFrameskip-v4", "default", "atari"):
        assert default_conf_file("qprop-ppo", env_id) == folder / "qprop-ppo.yml", env_id
    assert add_default_conf_file(["--algo", "qprop-ppo", "--env", "Hopper-v5"])[-1] == PPO_FALLBACK_CONF
    assert default_conf_file("trpo", "Pendulum-v1") == folder / "trpo.yml"
    assert default_conf_file("ppo", "CartPole-v1") is None  # rl-zoo3's own ppo.yml
    assert default_conf_file("sac", "Hopper-v5") is None
    argv = ["--algo", "qprop", "--env", "Hopper-v5", "-n", "10"]
    assert add_default_conf_file(argv) == [*argv, "--conf-file", str(folder / "qprop.yml")]
    assert add_default_conf_file(["--env", "Hopper-v5"])[-1] == str(folder / "ppo.yml")  # rl-zoo3's default algo
    for given in (["-conf", "my.yml"], ["--conf-file", "my.yml"], ["--conf-file=my.yml"], ["--conf", "my.yml"]):
        assert add_default_conf_file(["--algo", "qprop", *given]) == ["--algo", "qprop", *given]


def test_sampler_covers_the_paper_sweep(monkeypatch):
    monkeypatch.delenv(N_STEPS_CHOICES_ENV, raising=False)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    study.optimize(lambda trial: float(len(sample_qprop_params(trial, 1, 1, {}))), n_trials=20)
    choices = {
        name: tuple(dist.choices)  # type: ignore[attr-defined]
        for trial in study.trials
        for name, dist in trial.distributions.items()
    }
    assert choices == {
        "n_steps": (1000, 5000, 25000),
        "target_kl": (0.1, 0.01, 0.001),
        "qf_learning_rate": (1e-3, 1e-4),  # for the paper's critic; TD3's has its own
        "qf_updates_ratio": (0.1, 0.5, 1.0),
        "eta_mode": ("conservative", "aggressive", "standard", "optimal"),
        "critic": ("paper", "td3"),
        "nu": ("0.0", "0.2", "0.5", "1.0", "auto"),
        "nu_metric": ("step", "euclidean"),  # for nu="auto"; "step" is None, valid with TRPO and with Adam
    }
    for trial in study.trials:
        QProp("MlpPolicy", ENV, **sample_qprop_params(optuna.trial.FixedTrial(trial.params), 1, 1, {}))
    td3 = sample_qprop_params(optuna.trial.FixedTrial({**study.trials[0].params, "critic": "td3", "nu": "0.5"}), 1, 1, {})
    assert td3["nu"] == 0.5 and td3["policy_kwargs"]["n_critics"] == 2 and td3["qf_learning_rate"] == 3e-4
    assert convert_qprop_params({"critic": "td3", "nu": "auto"})["nu"] == "auto"
    for policy_update in ("trpo", "adam", "ppo"):  # every sampled metric is valid with every step of the YAML
        for metric, expected in (("step", None), ("euclidean", "euclidean")):
            params = convert_qprop_params({"nu": "auto", "nu_metric": metric})
            assert params["nu_metric"] == expected
            QProp("MlpPolicy", ENV, policy_update=policy_update, **params)
    with pytest.raises(ValueError, match="critic preset"):
        convert_qprop_params({"critic": "sac"})
    monkeypatch.setenv(N_STEPS_CHOICES_ENV, "128,256")
    params = sample_qprop_params(optuna.trial.FixedTrial({**study.trials[0].params, "n_steps": 128}), 1, 1, {})
    assert params["n_steps"] == 128
    monkeypatch.setenv(N_STEPS_CHOICES_ENV, "1,x")
    with pytest.raises(ValueError, match=N_STEPS_CHOICES_ENV):
        sample_qprop_params(optuna.trial.FixedTrial(study.trials[0].params), 1, 1, {})


def test_qprop_ppo_sampler_is_ppos_and_the_control_variates():
    """qprop-ppo's sampler: rl-zoo3's PPO sweep, exactly, and the control variate and critic of qprop's sampler."""
    register()

    def distributions(sampler, n_trials: int) -> tuple[optuna.Study, dict]:
        study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
        study.optimize(lambda trial: float(len(sampler(trial, 1, 1, {}))), n_trials=n_trials)
        return study, {name: dist for trial in study.trials for name, dist in trial.distributions.items()}

    study, ours = distributions(sample_qprop_ppo_params, 12)
    _, ppo = distributions(HYPERPARAMS_SAMPLER["ppo"], 4)
    _, qprop = distributions(sample_qprop_params, 12)
    assert {name: ours[name] for name in ppo} == ppo  # the same names and distributions
    assert set(ours) - set(ppo) == set(CONTROL_VARIATE_PARAMS) and "nu" not in ours
    assert {name: ours[name] for name in CONTROL_VARIATE_PARAMS} == {name: qprop[name] for name in CONTROL_VARIATE_PARAMS}
    critics = set()
    for trial in study.trials:
        params = sample_qprop_ppo_params(optuna.trial.FixedTrial(trial.params), 1, 1, {})
        assert params == convert_qprop_ppo_params(trial.params)  # --trial-id
        ppo_params = HYPERPARAMS_CONVERTER["ppo"]({k: v for k, v in trial.params.items() if k not in CONTROL_VARIATE_PARAMS})
        assert {key: params[key] for key in ppo_params if key != "policy_kwargs"} == {
            key: value for key, value in ppo_params.items() if key != "policy_kwargs"
        }
        assert ppo_params["policy_kwargs"].items() <= params["policy_kwargs"].items()  # PPO's network, and a critic's
        assert params["eta_mode"] == trial.params["eta_mode"]
        critics.add(trial.params["critic"])
        if trial.params["critic"] == "td3":
            assert params["policy_kwargs"]["n_critics"] == 2 and params["qf_learning_rate"] == 3e-4
        QProp("MlpPolicy", ENV, policy_update="ppo", **params)
    assert critics == {"paper", "td3"}


@pytest.mark.parametrize("algo", list(CLASSES))
def test_train(runs, algo):
    run, output = runs[algo]
    conf_file = hyperparams_dir() / f"{algo}.yml"
    assert f"Loading hyperparameters from: {conf_file}" in output
    assert (run / f"{ENV}.zip").is_file() and (run / "best_model.zip").is_file()
    assert (run / "0.monitor.csv").is_file()
    evaluations = np.load(run / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [512, 1024] and evaluations["results"].shape == (2, 2)
    args = read_yaml(run / ENV / "args.yml")
    assert args["algo"] == algo and args["conf_file"] == str(conf_file)
    config = read_yaml(run / ENV / "config.yml")
    assert config["n_steps"] == 256 and config["n_envs"] == 1
    if algo == "qprop":
        assert config["learning_starts"] == 256 and config["normalize"] is True
        assert (run / ENV / "vecnormalize.pkl").is_file()
        assert (run / "replay_buffer.pkl").is_file()  # --save-replay-buffer: QProp has one


def test_enjoy(runs):
    run, _ = runs["qprop"]
    output = zoo("enjoy", "--algo", "qprop", "--env", ENV, "-f", run.parents[1], "--no-render", "-n", "400", cwd=run)
    assert "Loading saved VecNormalize stats" in output or "Loading running average" in output
    assert "2 Episodes" in output and "Mean reward" in output


def test_load_does_not_allocate_replay_buffer(runs):
    run, _ = runs["qprop"]
    model = QProp.load(run / f"{ENV}.zip")
    assert model.replay_buffer is None
    assert model.predict(np.zeros((1, 3), dtype=np.float32), deterministic=True)[0].shape == (1, 1)
    assert model.replay_buffer is None


def test_continue_training_reloads_replay_buffer(runs):
    run, _ = runs["qprop"]
    log_folder = run.parents[1]
    args = ["--algo", "qprop", *TINY, "-n", "256", "--eval-freq", "-1", "-f", log_folder, "-i", run / f"{ENV}.zip"]
    output = zoo("train", *args, "--hyperparams", *QPROP_TINY_HYPERPARAMS, cwd=log_folder)
    assert "Loading pretrained agent" in output and "Loading replay buffer" in output
    continued = sorted((log_folder / "qprop").glob(f"{ENV}_*"))[-1]
    assert continued != run and (continued / f"{ENV}.zip").is_file()


def test_plots(runs):
    log_folder = runs["qprop"][0].parents[1]
    args = ["-e", ENV, "-f", log_folder, "--no-display", "-o", log_folder / "results"]
    output = zoo("all_plots", "-a", "qprop", "ppo", "trpo", *args, cwd=log_folder)
    for algo in ("QPROP", "PPO", "TRPO"):
        assert algo in output
    assert (log_folder / "results.pkl").is_file()
    zoo("plot_train", "-a", "qprop", "-e", ENV, "-f", log_folder, cwd=log_folder)


def optimize_args(log_folder: Path, *extra: str | Path) -> list[str | Path]:
    """``train --optimize`` of QProp with a tiny budget: 512 steps of Pendulum per trial, one evaluation."""
    return [
        "train", "--algo", "qprop", "--env", ENV, "-optimize", "-n", "512", "--n-evaluations", "1", "--eval-episodes", "1",
        "--no-optim-plots", "--num-threads", "1", "-f", log_folder, "--hyperparams", "learning_starts:128", *extra,
    ]  # fmt: skip


#: The paper's batch sizes are too large for test budgets.
OPTIMIZE_ENV = {**SUBPROCESS_ENV, N_STEPS_CHOICES_ENV: "128,256"}


def test_optimize(tmp_path):
    output = zoo(*optimize_args(tmp_path, "--n-trials", "2", "--seed", "0"), cwd=tmp_path, env=OPTIMIZE_ENV)
    assert "Number of finished trials:  2" in output
    (report,) = (tmp_path / "qprop").glob(f"report_{ENV}_2-trials-512-*.csv")
    lines = report.read_text().splitlines()
    header = lines[0].split(",")
    assert len(lines) == 3 and "params_eta_mode" in header and "params_qf_updates_ratio" in header
    assert all(line.split(",")[header.index("state")] == "COMPLETE" for line in lines[1:])


def test_workers_share_one_storage(tmp_path):
    """Two worker processes, one optuna journal file: the study holds the trials of both; a trial can then be trained."""
    storage = tmp_path / "qprop_study.log"
    shared = ["--storage", storage, "--study-name", "shared", "--n-trials", "1"]
    workers = []
    for seed in (1, 2):
        folder = tmp_path / f"worker{seed}"
        command = zoo_command(*optimize_args(folder, *shared, "--seed", str(seed)))
        workers.append(subprocess.Popen(command, cwd=tmp_path, env=OPTIMIZE_ENV, **PIPE))
    outputs = [worker.communicate(timeout=300)[0].decode() for worker in workers]
    for worker, output in zip(workers, outputs, strict=True):
        assert worker.returncode == 0, output[-4000:]
    study = optuna.load_study(
        study_name="shared", storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage)))
    )
    assert [trial.state for trial in study.trials] == [optuna.trial.TrialState.COMPLETE] * 2
    # Each worker ran one trial and wrote its own report.
    for seed in (1, 2):
        assert len(list((tmp_path / f"worker{seed}" / "qprop").glob("report_*.csv"))) == 1

    # Train with the hyperparameters of a trial (rl-zoo3 ignores --trial-id 0, so take trial 1).
    trial = study.trials[1]
    args = [*TINY, "-n", "256", "--eval-freq", "-1", "--hyperparams", "learning_starts:128", "-f", tmp_path / "best"]
    zoo("train", "--algo", "qprop", *args, "--storage", storage, "--study-name", "shared", "--trial-id", "1", cwd=tmp_path)
    config = read_yaml(tmp_path / "best" / "qprop" / f"{ENV}_1" / ENV / "config.yml")
    expected = convert_qprop_params(trial.params)  # the critic preset's settings, nu as a number or "auto"
    assert {key: config[key] for key in expected} == expected


def test_installed_package_holds_hyperparams(tmp_path):
    """A non-editable install holds every package and the YAMLs, and the zoo finds them there."""
    pytest.importorskip("setuptools")
    source = tmp_path / "src"  # a copy, so that the build leaves nothing in the checkout
    for folder in ("sb3_qprop", "hyperparams"):
        shutil.copytree(ROOT / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        if (ROOT / name).is_file():
            shutil.copy(ROOT / name, source / name)
    target = tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--target", target, source]
    result = subprocess.run(pip, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    for package in ROOT.joinpath("sb3_qprop").rglob("__init__.py"):
        assert (target / package.relative_to(ROOT)).is_file(), f"{package.parent.name} is not installed"
    for yml in (ROOT / "hyperparams").glob("*.yml"):
        assert (target / "sb3_qprop" / "hyperparams" / yml.name).is_file()
    check = "import sb3_qprop, sb3_qprop.zoo as z; print(sb3_qprop.__file__); print(z.default_conf_file('qprop', 'Hopper-v5'))"
    check += "; import sb3_qprop.zoo.fallback as f; print(f.fallback('qprop', 'BipedalWalker-v3').qprop_file)"
    check += "; print(z.default_conf_file('qprop-ppo', 'HumanoidStandup-v5'))"
    env = {**SUBPROCESS_ENV, "PYTHONPATH": str(target)}
    result = subprocess.run([sys.executable, "-c", check], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-4000:]
    module_file, conf_file, fallback_default, ppo_conf_file = result.stdout.split()
    assert Path(module_file).is_relative_to(target)
    assert Path(conf_file) == Path(fallback_default) == target / "sb3_qprop" / "hyperparams" / "qprop.yml"
    assert Path(ppo_conf_file) == target / "sb3_qprop" / "hyperparams" / "qprop-ppo.yml"
