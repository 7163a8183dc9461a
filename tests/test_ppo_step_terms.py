"""benchmarks/ppo_step_terms.py: the PPO step with its ratio term, its analytic term, or both, from the same state."""

import json

import pytest
import torch as th

from benchmarks import ppo_step_terms
from sb3_qprop import QProp


def test_step_terms_from_the_same_state(tmp_path):
    model = QProp("MlpPolicy", "Pendulum-v1", policy_update="ppo", eta_mode="standard", n_steps=128, batch_size=32,
                  n_epochs=3, clip_range=0.02, learning_rate=3e-3, learning_starts=128, ppo_clip_analytic=False,
                  policy_kwargs=dict(net_arch=dict(pi=[16], vf=[16])), seed=0)  # fmt: skip
    model.learn(2 * 128)  # the critic has trained: eta = 1, so the analytic term is on
    ppo_step_terms.collect_batch(model, seed=1)
    state = {k: v.clone() for k, v in model.policy.state_dict().items()}
    first = ppo_step_terms.step_terms(model)
    assert all(th.equal(v, state[k]) for k, v in model.policy.state_dict().items())  # left as it was
    assert ppo_step_terms.step_terms(model) == first  # the same state and random numbers: the same step
    assert first["both"]["cosine_to_both"] == pytest.approx(1.0)
    for case in ppo_step_terms.CASES:
        assert first[case]["kl"] > 0 and first[case]["mean_abs_shift"] > 0, case
    assert first["ratio only"]["mean_abs_shift"] != first["both"]["mean_abs_shift"]  # the analytic term is on
    assert first["analytic only"]["cosine_to_both"] < 0.99
    assert not model.ppo_clip_analytic and first["both, clip analytic"] != first["both"]  # clip_range 0.02: some are clipped
    model.ppo_clip_analytic = True  # now "both" is the step that "both, clip analytic" measures
    clipped = ppo_step_terms.step_terms(model)
    for key in ("mean_abs_shift", "kl"):
        assert clipped["both"][key] == first["both, clip analytic"][key] == clipped["both, clip analytic"][key], key
    model.ppo_clip_analytic = False
    # the command line, on the model as rl-zoo3 saves it (no VecNormalize here)
    model.save(tmp_path / "Pendulum-v1.zip")
    out = tmp_path / "terms.json"
    assert ppo_step_terms.main(["--model", str(tmp_path), "--env", "Pendulum-v1", "--json", str(out)]) == 0
    assert set(json.loads(out.read_text())["cases"]) == set(ppo_step_terms.CASES)
