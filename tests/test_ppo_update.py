"""policy_update="ppo": PPO's clipped update (Schulman et al., 2017) on Q-Prop's learning signal and analytic term."""

import copy
import warnings

import numpy as np
import pandas as pd
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_qprop import QProp
from sb3_qprop.common.control_variate import learning_signal
from sb3_qprop.common.surrogate import Surrogate, ppo_active

N_STEPS = 128
NET_ARCH = dict(pi=[16, 16], vf=[16, 16])


class _Snapshot(BaseCallback):
    """Keeps the rollout buffer and the policy's state of the last rollout, before train() changes the policy."""

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.rollout_buffer = copy.deepcopy(self.model.rollout_buffer)
        self.policy_state = copy.deepcopy(self.model.policy.state_dict())


def _qprop_ppo(**kwargs) -> QProp:
    kwargs = {
        "n_steps": N_STEPS,
        "batch_size": 32,
        "policy_update": "ppo",
        "learning_rate": 3e-3,
        "policy_kwargs": dict(net_arch=NET_ARCH),
        "seed": 0,
        **kwargs,
    }
    return QProp("MlpPolicy", "Pendulum-v1", **kwargs)


def _actor_and_value(state: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    return {name: value for name, value in state.items() if not name.startswith("qf")}


@pytest.mark.parametrize("normalize_advantage", [True, False])
def test_without_control_variate_it_is_sb3_ppo(normalize_advantage):
    """
    eta_mode="none", nu=0, ppo_value_fit="combined": on the same policy and batch, in one minibatch (so that the order
    does not matter), one epoch of QProp's PPO update moves actor and V_phi exactly as SB3's PPO.train() does: the same
    clipped loss, value loss, entropy bonus, gradient clipping and Adam.
    """
    kwargs = dict(n_epochs=1, batch_size=N_STEPS, ent_coef=0.01, vf_coef=0.5, max_grad_norm=0.3, clip_range=0.1)
    # the critic never trains (learning_starts beyond the run): nothing but the PPO step changes the policy
    model = _qprop_ppo(eta_mode="none", learning_starts=10_000, normalize_advantage=normalize_advantage,
                       ppo_value_fit="combined", **kwargs)  # fmt: skip
    snapshot = _Snapshot()
    model.learn(N_STEPS, callback=snapshot)

    ppo = PPO("MlpPolicy", "Pendulum-v1", n_steps=N_STEPS, learning_rate=3e-3, policy_kwargs=dict(net_arch=NET_ARCH),
              normalize_advantage=normalize_advantage, seed=0, **kwargs)  # fmt: skip
    ppo.policy.load_state_dict(_actor_and_value(snapshot.policy_state), strict=True)
    ppo.rollout_buffer = snapshot.rollout_buffer
    ppo.set_logger(configure(None, [""]))
    ppo.train()

    ours, theirs = _actor_and_value(model.policy.state_dict()), ppo.policy.state_dict()
    assert ours.keys() == theirs.keys()
    moved = False
    for name, value in theirs.items():
        assert th.allclose(ours[name], value, rtol=1e-5, atol=1e-6), name
        moved |= not th.equal(value, snapshot.policy_state[name])
    assert moved


def test_first_minibatch_gradient_is_qprops_estimator():
    """At theta_old (ratio 1, the first minibatch of the first epoch) the PPO objective's gradient is Q-Prop's."""
    model = _qprop_ppo(eta_mode="standard")
    with th.no_grad():  # an arbitrary critic, steep enough to matter
        for param in model.policy.qf.parameters():
            param.mul_(3.0)
    estimate = model.estimate_policy_gradient()  # Q-Prop's estimator on a fresh batch (whole-batch normalisation)
    data = next(model.rollout_buffer.get(batch_size=None))
    batch = model._policy_batch(data, "standard")
    eta, taylor = batch.eta, batch.taylor_advantages
    assert bool((eta == 1).all()) and float(taylor.abs().max()) > 0
    # the whole batch as one minibatch: PPO's per-minibatch standardisation is the estimator's
    signal, scale = learning_signal(data.advantages, taylor, eta, normalize=True)
    objective, _ = Surrogate(model.policy, data.observations, data.actions, data.old_log_prob, signal, eta, scale)(0.2)
    names, params = zip(*model.policy.actor_named_parameters(), strict=True)
    gradients = th.autograd.grad(objective, params)
    for name, gradient in zip(names, gradients, strict=True):
        assert th.allclose(gradient, estimate[name], rtol=1e-5, atol=1e-7), name


def test_clipping_bounds_the_likelihood_ratio_term_only():
    """
    Away from theta_old, the samples that PPO clips give the likelihood-ratio term no gradient, while the analytic
    term keeps its full gradient on them: the clipping does not bound it (the early stop on the KL does).
    """
    model = _qprop_ppo(eta_mode="standard")
    with th.no_grad():
        for param in model.policy.qf.parameters():
            param.mul_(3.0)
    model.estimate_policy_gradient()
    data = next(model.rollout_buffer.get(batch_size=None))
    batch = model._policy_batch(data, "standard")
    eta = batch.eta
    signal, scale = learning_signal(batch.advantages, batch.taylor_advantages, eta, normalize=True)
    with th.no_grad():
        model.policy.action_net.bias += 1.0  # move the policy: many ratios leave [0.8, 1.2]
        ratio = th.exp(model.policy.get_distribution(data.observations).log_prob(data.actions) - data.old_log_prob)
    clipped = ((ratio > 1.2) & (signal > 0)) | ((ratio < 0.8) & (signal < 0))  # where min() takes the clipped branch
    assert 0.2 < float(clipped.float().mean()) < 0.9
    names, params = zip(*model.policy.actor_named_parameters(), strict=True)
    states, actions, old_log_prob = data.observations[clipped], data.actions[clipped], data.old_log_prob[clipped]
    zeros = th.zeros(int(clipped.sum()))
    ratio_term, _ = Surrogate(model.policy, states, actions, old_log_prob, signal[clipped], zeros, scale)(0.2)
    ratio_gradients = th.autograd.grad(ratio_term, params, allow_unused=True)
    assert all(gradient is None or float(gradient.abs().max()) == 0 for gradient in ratio_gradients)
    both, _ = Surrogate(model.policy, states, actions, old_log_prob, signal[clipped], eta[clipped], scale)(0.2)
    analytic, _ = Surrogate(model.policy, states, actions, old_log_prob, th.zeros_like(zeros), eta[clipped], scale)()
    both_gradients, analytic_gradients = th.autograd.grad(both, params), th.autograd.grad(analytic, params)
    assert float(th.cat([g.flatten() for g in analytic_gradients]).norm()) > 0
    for name, left, right in zip(names, both_gradients, analytic_gradients, strict=True):
        assert th.allclose(left, right, rtol=1e-5, atol=1e-8), name


def test_clip_analytic_drops_the_analytic_term_where_the_ratio_term_is_clipped():
    """
    ppo_clip_analytic: at ratio 1 the objective is unchanged; away from theta_old the analytic term of the samples
    that PPO clips is dropped, that of the others kept, and the ratio term is PPO's either way.
    """
    model = _qprop_ppo(eta_mode="standard")
    model.estimate_policy_gradient()
    data = next(model.rollout_buffer.get(batch_size=None))
    batch = model._policy_batch(data, "standard")
    signal, scale = learning_signal(batch.advantages, batch.taylor_advantages, batch.eta, normalize=True)
    names, params = zip(*model.policy.actor_named_parameters(), strict=True)

    def objective(clip_analytic, eta=batch.eta):
        states, actions, old_log_prob = data.observations, data.actions, data.old_log_prob
        surrogate = Surrogate(model.policy, states, actions, old_log_prob, signal, eta, scale, clip_analytic=clip_analytic)
        return surrogate(0.2)[0]

    assert th.equal(objective(True), objective(False))  # ratio 1: nothing is clipped
    with th.no_grad():
        model.policy.action_net.bias += 1.0  # move the policy: many ratios leave [0.8, 1.2]
        ratio = th.exp(model.policy.get_distribution(data.observations).log_prob(data.actions) - data.old_log_prob)
    active = ppo_active(ratio, signal, 0.2).bool()
    assert 0.1 < float(active.float().mean()) < 0.9
    # with the option: the ratio term of all samples, the analytic term of the active ones only
    expected = objective(False, eta=th.where(active, batch.eta, th.zeros_like(batch.eta)))
    assert th.allclose(objective(True), expected, rtol=1e-6)
    assert not th.allclose(objective(False), expected, rtol=1e-6)
    gradients = th.autograd.grad(objective(True), params)
    for name, left, right in zip(names, gradients, th.autograd.grad(expected, params), strict=True):
        assert th.allclose(left, right, rtol=1e-5, atol=1e-8), name


def test_clip_analytic_trains_and_is_checked():
    model = _qprop_ppo(eta_mode="standard", learning_starts=N_STEPS, ppo_clip_analytic=True)
    model.learn(2 * N_STEPS)
    assert model.ppo_clip_analytic is True and model._policy_step().clip_analytic is True
    with pytest.raises(ValueError, match="ppo_clip_analytic must be True or False"):
        _qprop_ppo(ppo_clip_analytic="yes")


@pytest.mark.parametrize("eta_mode", ["conservative", "optimal"])
def test_ppo_update_learns_and_logs(tmp_path, eta_mode):
    model = _qprop_ppo(eta_mode=eta_mode, learning_starts=N_STEPS, target_kl=0.02, nu=0.5)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(4 * N_STEPS)
    progress = pd.read_csv(tmp_path / "progress.csv")
    for key in ("train/clip_fraction", "train/approx_kl", "train/clip_range", "train/policy_gradient_loss",
                "train/entropy_loss", "train/value_loss", "train/loss", "train/kl_divergence", "train/nu"):  # fmt: skip
        assert progress[key].notna().any(), key
    assert (progress["train/clip_range"].dropna() == 0.2).all()
    assert (progress["train/nu"].dropna() == 0.5).iloc[1:].all()  # nu from the second iteration, once replay states exist
    path = tmp_path / "model.zip"
    model.save(path)
    loaded = QProp.load(path, env=model.get_env())
    assert loaded.policy_update == "ppo" and loaded.clip_range(1.0) == 0.2 and loaded.n_epochs == 10
    loaded.learn(N_STEPS, reset_num_timesteps=False)


def test_clip_range_schedule_and_early_stop(tmp_path):
    kls = {}
    for target_kl in (None, 1e-6):
        model = _qprop_ppo(eta_mode="none", clip_range=lambda progress: 0.1 + 0.2 * progress, target_kl=target_kl)
        model.set_logger(configure(str(tmp_path / str(target_kl)), ["csv"]))
        model.learn(3 * N_STEPS)
        progress = pd.read_csv(tmp_path / str(target_kl) / "progress.csv")
        clip = progress["train/clip_range"].dropna().to_numpy()
        assert np.all(np.diff(clip) < 0) and clip[0] < 0.3  # the schedule of the progress remaining
        kls[target_kl] = progress["train/kl_divergence"].dropna().to_numpy()
    # a KL bound this small stops each iteration at its second minibatch (the first is at ratio 1, KL 0, as in SB3):
    # one step of 40 (10 epochs of 4 minibatches)
    assert np.all(kls[1e-6] < 0.1 * kls[None]), kls


def test_separate_value_fit():
    """
    ppo_value_fit="separate": the PPO step moves the actor only, as the combined loss does with vf_coef=0 (V_phi's
    gradient is then 0, so the joint clipping is the actor's alone), and V_phi is fitted after the step instead.
    """
    models, snapshots = {}, {}
    for fit, vf_coef in (("separate", 0.5), ("combined", 0.0)):
        snapshots[fit] = _Snapshot()
        models[fit] = _qprop_ppo(eta_mode="standard", learning_starts=N_STEPS, ppo_value_fit=fit, vf_coef=vf_coef,
                                 n_value_updates=3, max_grad_norm=0.3)  # fmt: skip
        models[fit].set_logger(configure(None, ["csv"]))
        models[fit].learn(N_STEPS, callback=snapshots[fit])  # one iteration
    before = snapshots["separate"].policy_state
    separate, combined = models["separate"].policy.state_dict(), models["combined"].policy.state_dict()
    value_names = [name for name in before if name.startswith(("mlp_extractor.value_net", "value_net"))]
    actor_names = [name for name, _ in models["separate"].policy.actor_named_parameters()]
    assert value_names and actor_names
    for name in actor_names:
        assert th.equal(separate[name], combined[name]), name
        assert not th.equal(separate[name], before[name]), name
    for name in value_names:
        assert th.equal(combined[name], before[name]), name  # vf_coef 0: the combined step leaves V_phi alone
    assert any(not th.equal(separate[name], before[name]) for name in value_names)  # the fit after the step
    assert models["separate"].logger.name_to_value.get("train/value_loss", 0.0) > 0  # logged by the value fit


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(clip_range=0.0), "clip_range"),
        (dict(clip_range=-0.2), "clip_range"),
        (dict(clip_range="0.2"), "clip_range"),
        (dict(n_epochs=0), "n_epochs"),
        (dict(n_epochs=2.5), "n_epochs"),
        (dict(max_grad_norm=0.0), "max_grad_norm"),
        (dict(ent_coef=-0.01), "ent_coef"),
        (dict(vf_coef=-1.0), "vf_coef"),
        (dict(ppo_value_fit="joint"), "ppo_value_fit"),
        (dict(target_kl=None, policy_update="trpo"), "target_kl=None"),
        (dict(nu="auto", nu_metric="fisher"), "nu_metric='fisher'"),
        (dict(batch_size=2.5), "batch_size must be an integer"),
        (dict(batch_size=True), "batch_size must be an integer"),
        (dict(batch_size="64"), "batch_size must be an integer"),
        (dict(n_steps=64.0), "n_steps must be an integer"),
        (dict(batch_size=1), "batch_size must be at least 2"),
        # 128 samples in minibatches of 4: 32 shares of the replay states, more than 16 states
        (dict(batch_size=4, nu=0.5, off_policy_batch_size=16), "off_policy_batch_size must be at least 32"),
    ],
)
def test_bad_ppo_parameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        _qprop_ppo(**kwargs)


def test_truncated_minibatch_warns_as_sb3_ppo():
    with pytest.warns(UserWarning, match="truncated mini-batch of size 8") as record:
        _qprop_ppo(batch_size=40)  # 128 = 3 * 40 + 8
    assert record[0].filename == __file__  # it points at the user's call
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _qprop_ppo(batch_size=32)
        _qprop_ppo(batch_size=40, policy_update="trpo")  # the value fit's last minibatch: TRPO's YAMLs have those


def test_non_finite_gradient_in_a_later_minibatch_undoes_the_ppo_step(nan_at_second_surrogate_call):
    """Where the gradient of the 2nd of 4 minibatches is not finite, actor, V_phi and both optimizers are as before."""
    model = _qprop_ppo(n_epochs=1, target_kl=None)
    model.learn(N_STEPS)
    state_before = copy.deepcopy(_actor_and_value(model.policy.state_dict()))
    optimizers = (model.actor_optimizer, model.policy.optimizer)
    optimizer_states_before = [copy.deepcopy(optimizer.state_dict()["state"]) for optimizer in optimizers]
    calls = nan_at_second_surrogate_call()
    with pytest.raises(ValueError, match="non-finite PPO gradient"):
        model.learn(N_STEPS, reset_num_timesteps=False)
    assert len(calls) == 2  # one minibatch step was taken before the failing one
    for name, value in _actor_and_value(model.policy.state_dict()).items():
        assert th.equal(value, state_before[name]), name
    for optimizer, before in zip(optimizers, optimizer_states_before, strict=True):
        state = optimizer.state_dict()["state"]
        assert state.keys() == before.keys()
        assert all(th.equal(state[k][key], before[k][key]) for k in state for key in state[k])


def test_float_clip_range_set_on_the_model(tmp_path):
    """A float clip_range set after construction (the constructor's becomes a schedule) is used as it is."""
    model = _qprop_ppo(eta_mode="none")
    model.clip_range = 0.1
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(2 * N_STEPS)
    clip = pd.read_csv(tmp_path / "progress.csv")["train/clip_range"].dropna()  # the first iteration's, dumped
    assert len(clip) == 1 and clip.iloc[0] == 0.1
    assert model.logger.name_to_value["train/clip_range"] == 0.1  # the second's, not dumped yet


def test_value_fit_defaults():
    """V_phi is fitted after the PPO step by default, for n_epochs epochs (SB3 PPO's); other updates keep TRPO's 10."""
    assert _qprop_ppo(n_epochs=7).ppo_value_fit == "separate"
    assert _qprop_ppo(n_epochs=7).n_value_updates == 7
    assert _qprop_ppo(n_epochs=7, n_value_updates=3).n_value_updates == 3
    assert _qprop_ppo(n_epochs=7, policy_update="trpo").n_value_updates == 10
    assert _qprop_ppo(n_epochs=7, policy_update="adam", n_value_updates=0).n_value_updates == 0
