"""The README's first command: examples/train_hopper.py reproduces the first iterations it was run with."""

import hashlib
import importlib.util
from pathlib import Path

import torch as th

ROOT = Path(__file__).resolve().parents[1]
#: sha256 of the example's policy state (actor, V_phi, critic and target, sorted by name) after its first 3
#: iterations (6144 steps of Hopper-v5, seed 0, the critic process started with "spawn", the critic trained in the
#: third), on torch 2.13.0 (CPU), mujoco 4.1.0 and gymnasium 1.4.0. The README's figures come from the full run of
#: this code; a change of this value means they must be measured again (and this value recorded again).
EXPECTED_STATE_SHA256 = "9836b0366ff584bfb97e209017f714aa71916e488e4cf37faf8bfb8cb933124b"


def state_sha256(module: th.nn.Module) -> str:
    """:return: the sha256 of the raw bytes of ``module``'s state_dict tensors, sorted by name"""
    state = module.state_dict()
    digest = hashlib.sha256()
    for name in sorted(state):
        digest.update(state[name].detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def test_example_reproduces_its_first_iterations(tmp_path):
    spec = importlib.util.spec_from_file_location("train_hopper", ROOT / "examples" / "train_hopper.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    args = example.parse_args(["--output", str(tmp_path)])
    model, eval_env = example.make_model(args)
    assert model.async_critic and model.n_steps * model.n_envs == 2048
    model.learn(3 * 2048)
    model.get_env().close()
    eval_env.close()
    assert model.n_qf_updates > 0  # the third iteration trained the critic (learning_starts 5000)
    assert state_sha256(model.policy) == EXPECTED_STATE_SHA256, (
        "examples/train_hopper.py no longer reproduces the run whose results the README states: measure it again "
        f"(python examples/train_hopper.py), update the README and record {state_sha256(model.policy)} here"
    )
