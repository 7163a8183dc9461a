"""The interpolated estimator g(nu) (Appendix C, Eq. 17; IPG) and the automatic choice of nu."""

import copy
import pickle

import numpy as np
import pandas as pd
import pytest
import torch as th
from sb3_contrib.common.utils import flat_grad
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.logger import configure

from sb3_qprop import QProp
from sb3_qprop.common import nu as nu_module
from sb3_qprop.common.fisher import gaussian_fisher_product, hessian_vector_product
from sb3_qprop.common.interpolation import (
    GradientMoments,
    RunningMean,
    batched_conjugate_gradient,
    confident_moments,
    direction_cosine,
    gradient_moments,
    interpolation_weight,
    mean_and_trace,
)
from sb3_qprop.common.nu import AutoNu, FixedNu, ZeroNu, make_nu_rule
from tests.envs import QuadraticBandit

BATCH = 32


def test_mean_and_trace():
    segments = th.tensor([[1.0, 2.0], [3.0, 2.0], [2.0, 5.0]])
    mean, trace = mean_and_trace(segments)
    assert th.allclose(mean, th.tensor([2.0, 3.0]))
    # trace of the covariance of the mean: (sum of per-coordinate sample variances) / K
    assert trace == pytest.approx((np.var([1, 3, 2], ddof=1) + np.var([2, 2, 5], ddof=1)) / 3)
    with pytest.raises(ValueError, match="at least 2"):
        mean_and_trace(segments[:1])


def _moments(true_gradient, off_mean, on_noise, off_noise, n_segments=8, seed=0):
    generator = th.Generator().manual_seed(seed)
    dim = len(true_gradient)
    on = true_gradient + on_noise * th.randn(n_segments, dim, generator=generator)
    off = off_mean + off_noise * th.randn(n_segments, dim, generator=generator)
    return gradient_moments(on, off)


def test_moments_are_unbiased():
    """Averaged over many draws, A, B and C estimate |g*|^2, <E g_off, g*> and |E g_off|^2."""
    generator = th.Generator().manual_seed(1)
    true_gradient, off_mean = th.randn(20, generator=generator), th.randn(20, generator=generator)
    draws = np.array([_moments(true_gradient, off_mean, 1.0, 0.5, seed=seed)[2] for seed in range(2000)])
    truth = [true_gradient.square().sum(), true_gradient @ off_mean, off_mean.square().sum()]
    stderr = draws[:, :3].std(axis=0) / np.sqrt(len(draws))
    assert np.all(np.abs(draws[:, :3].mean(axis=0) - np.array(truth)) < 4 * stderr)


def test_auto_nu_synthetic():
    """nu -> 0 for a critic whose gradient is unrelated to g*; nu -> 1 for an exact critic and a pure-noise batch."""
    generator = th.Generator().manual_seed(2)
    true_gradient = th.randn(50, generator=generator)
    garbage = 3.0 * th.randn(50, generator=generator)
    _, _, moments = _moments(true_gradient, garbage, on_noise=0.5, off_noise=0.01)
    assert interpolation_weight(moments, horizon=10) < 0.05
    # an exact critic (its gradient is g*, at a tenth of the scale) and an on-policy batch that is nearly pure noise:
    # the noise of g_on is 12 times |g*|^2 (sum over the 50 coordinates of (10 / sqrt(8))^2, against |g*|^2 ~ 50)
    _, _, moments = _moments(true_gradient, 0.1 * true_gradient, on_noise=10.0, off_noise=1e-3)
    assert moments.trace_on > 10 * true_gradient.square().sum()
    assert interpolation_weight(moments, horizon=10) > 0.95
    # the rule is scale-free: the best direction does not change when g_off is scaled
    _, _, moments = _moments(true_gradient, 0.5 * true_gradient + 0.5 * garbage, on_noise=2.0, off_noise=0.1)
    best = {}
    for scale in (1.0, 0.01):
        scaled = GradientMoments(
            moments.true_sq, scale * moments.cross, scale**2 * moments.off_sq, moments.trace_on, scale**2 * moments.trace_off
        )
        best[scale] = direction_cosine(th.tensor(interpolation_weight(scaled, 10.0)), scaled, 10.0).item()
    assert best[1.0] == pytest.approx(best[0.01], rel=1e-3)


def test_horizon_trusts_the_critic_less():
    generator = th.Generator().manual_seed(3)
    true_gradient = th.randn(50, generator=generator)
    off_mean = true_gradient + 0.5 * th.randn(50, generator=generator)  # a biased critic
    _, _, moments = _moments(true_gradient, off_mean, on_noise=2.0, off_noise=0.05)
    weights = [interpolation_weight(moments, horizon) for horizon in (1.0, 10.0, 100.0)]
    assert weights[0] > weights[1] > weights[2]


def test_running_mean():
    average = RunningMean(0.5)
    first = GradientMoments(1.0, 2.0, 3.0, 4.0, 5.0)
    assert average.update(first) == first  # bias-corrected: the first value as it is
    second = average.update(GradientMoments(3.0, 2.0, 3.0, 4.0, 5.0))
    assert second.true_sq == pytest.approx((0.25 * 1 + 0.5 * 3) / 0.75)
    with pytest.raises(ValueError, match="decay"):
        RunningMean(1.0)


def test_running_mean_unpickles_an_older_layout():
    """An average pickled with other moments (an older version's fields) starts afresh; a current one is kept."""
    average = RunningMean(0.5)
    average.update(GradientMoments(1.0, 2.0, 3.0, 4.0, 5.0))
    kept = pickle.loads(pickle.dumps(average))
    assert np.array_equal(kept.average, average.average) and kept.weight == average.weight
    average.average, average.square_weighted_var = np.ones(len(GradientMoments._fields) - 1), 0.3
    old = pickle.loads(pickle.dumps(average))
    assert old.weight == 0.0 and np.array_equal(old.average, np.zeros(len(GradientMoments._fields)))
    first = GradientMoments(3.0, 2.0, 1.0, 4.0, 5.0)
    assert old.update(first) == first


def _bandit_model(**kwargs) -> QProp:
    kwargs = {"off_policy_batch_size": 64, **kwargs}
    return QProp(
        "MlpPolicy",
        QuadraticBandit(),
        n_steps=BATCH,
        eta_mode="standard",
        learning_starts=BATCH,
        policy_kwargs=dict(net_arch=dict(pi=[8], vf=[8]), qf_net_arch=[32, 32]),
        seed=0,
        **kwargs,
    )


def test_nu_zero_is_qprop(monkeypatch):
    """nu = 0 is the Q-Prop estimator: it never draws replay states, and the off-policy settings change nothing."""
    reference = _bandit_model(nu=0.0).learn(4 * BATCH)
    model = _bandit_model(nu=0.0, off_policy_batch_size=7, off_policy_window=3)

    def fail():
        raise AssertionError("nu = 0 drew replay states")

    monkeypatch.setattr(model, "sample_replay_observations", fail)
    model.learn(4 * BATCH)
    for (name, expected), (_, actual) in zip(
        reference.policy.state_dict().items(), model.policy.state_dict().items(), strict=True
    ):
        assert th.equal(expected, actual), name


def test_nu_one_is_the_deterministic_policy_gradient(monkeypatch):
    """nu = 1: log_std gets no gradient, and the mean network's gradient is mean_s[grad_a Q(s, mu(s)) s^T]."""
    model = QProp(
        "MlpPolicy",
        QuadraticBandit(obs_dim=3),
        n_steps=BATCH,
        learning_starts=BATCH,
        normalize_advantage=False,  # analytic scale c = 1
        nu=1.0,
        policy_kwargs=dict(net_arch=dict(pi=[], vf=[8]), qf_net_arch=[16, 16]),  # mu(s) = W s + b
        seed=0,
    )
    model.learn(2 * BATCH)
    replay_states = th.randn(50, 3, generator=th.Generator().manual_seed(0))
    monkeypatch.setattr(model, "sample_replay_observations", lambda: replay_states)
    gradient = model.estimate_policy_gradient()
    assert th.count_nonzero(gradient["log_std"]) == 0
    # by hand: mu(s) = W s + b, so d/dW mean_s Q(s, mu(s)) = mean_s grad_a Q(s, mu(s)) s^T
    weight, bias = model.policy.action_net.weight.detach(), model.policy.action_net.bias.detach()
    mean_actions = (replay_states @ weight.T + bias).requires_grad_(True)
    action_gradient = th.autograd.grad(model.policy.qf(replay_states, mean_actions).sum(), mean_actions)[0]
    assert th.allclose(gradient["action_net.weight"], action_gradient.T @ replay_states / 50, atol=1e-6)
    assert th.allclose(gradient["action_net.bias"], action_gradient.mean(dim=0), atol=1e-6)


def test_nu_interpolates():
    """g(nu) = (1 - nu) g(0) + nu g(1) on the same batch and replay states."""
    model = _bandit_model(nu=0.5).learn(2 * BATCH)
    g_half = model.estimate_policy_gradient()
    g_on = model.estimate_policy_gradient(nu=0.0, new_batch=False)
    g_off = model.estimate_policy_gradient(nu=1.0, new_batch=False)
    for name, value in g_half.items():
        assert th.allclose(value, 0.5 * g_on[name] + 0.5 * g_off[name], rtol=1e-4, atol=1e-6), name


def _fit_bandit_critic(reward_noise: float) -> QProp:
    """A critic fitted to the bandit's expected reward (as in test_estimator), the policy kept near its start."""
    model = QProp(
        "MlpPolicy",
        QuadraticBandit(target=(3.0, -2.0), reward_noise=reward_noise),
        n_steps=BATCH,
        eta_mode="none",
        learning_starts=BATCH,
        policy_kwargs=dict(net_arch=dict(pi=[8], vf=[8]), qf_net_arch=[32, 32]),
        qf_updates_ratio=8.0,
        qf_learning_rate=1e-2,
        learning_rate=0.05,
        n_value_updates=20,
        target_kl=1e-5,
        off_policy_batch_size=256,
        seed=1,
    )
    return model.learn(2000)


def _randomise_critic(model: QProp) -> None:
    """Replace the critic by a random, steep one that stays (no more critic training), and restart nu's averages."""
    model.qf_updates_ratio = 0.0
    model._nu_rule.moments.reset()  # type: ignore[union-attr]
    with th.no_grad():
        for param in model.policy.qf.parameters():
            param.copy_(3.0 * th.randn_like(param))


@pytest.mark.parametrize("interpolate_log_std", [True, False])
def test_auto_nu_on_the_bandit(interpolate_log_std):
    """
    A one-step bandit whose reward carries noise of std 10: the likelihood-ratio estimate is nearly pure noise,
    while the critic, fitted to the expected reward, is nearly exact; nu="auto" rises towards 1. With the critic
    replaced by a random, steep one, nu falls to 0. Both with nu weighing all actor parameters and with nu weighing
    the mean network only (``interpolate_log_std=False``).
    """
    model = _fit_bandit_critic(reward_noise=10.0)
    obs = th.ones(1, 2)
    mean = model.policy.mean_actions(obs).detach().requires_grad_(True)
    action_gradient = th.autograd.grad(model.policy.qf(obs, mean).sum(), mean)[0]
    true_action_gradient = -2 * (mean.detach() - th.tensor([3.0, -2.0]))
    assert th.nn.functional.cosine_similarity(action_gradient, true_action_gradient).item() > 0.9
    model.nu, model.interpolate_log_std, model.nu_metric = "auto", interpolate_log_std, "euclidean"
    model.learn(10 * BATCH, reset_num_timesteps=False)
    # On the mean network alone the batch is far less noisy: over the horizon of 10 iterations its noise is about a
    # twentieth of |g*|^2, so the rule has little to gain from the critic (and its evidence B is shrunk by its noise
    # first): nu stays small there, but above 0 (0.84 and 0.19 here).
    assert model._last_nu > (0.6 if interpolate_log_std else 0.1)

    _randomise_critic(model)
    model.learn(10 * BATCH, reset_num_timesteps=False)
    assert model._last_nu < 0.05


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(nu=-0.1), "nu must be"),
        (dict(nu=1.5), "nu must be"),
        (dict(nu=float("nan")), "nu must be"),
        (dict(nu="fast"), "nu must be"),
        (dict(nu=True), "nu must be"),
        (dict(off_policy_batch_size=0), "off_policy_batch_size"),
        (dict(off_policy_batch_size=2.5), "off_policy_batch_size"),
        (dict(off_policy_window=0), "off_policy_window"),
        (dict(nu_horizon=0.0), "nu_horizon"),
        (dict(nu_metric="natural"), "nu_metric"),
        (dict(nu_metric="fisher", policy_update="adam"), "nu_metric='fisher'"),
        (dict(nu="auto", off_policy_batch_size=7), "off_policy_batch_size must be at least 8"),
        (dict(nu="auto", n_steps=7), "n_steps \\* n_envs must be at least 8"),
    ],
)
def test_bad_interpolation_parameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        QProp("MlpPolicy", "Pendulum-v1", **kwargs)


@pytest.mark.parametrize("off_policy_window", [None, 32])
def test_replay_states_leave_out_the_current_batch(monkeypatch, off_policy_window):
    """
    train() draws the replay states from the batches before the current one: with the current batch in both the
    on-policy and the off-policy term, nu="auto"'s cross moment would count it twice. While the buffer holds the
    current batch only, no state is drawn and nu is 0.
    """
    drawn = []
    replay_observations = QProp.sample_replay_observations

    def spy(model: QProp, exclude_rows: int = 0) -> th.Tensor | None:
        states = replay_observations(model, exclude_rows)
        batch = model.rollout_buffer.observations.reshape(-1, *model.observation_space.shape)
        drawn.append((states, th.as_tensor(batch), model.replay_buffer.observations[: model.replay_buffer.size()]))
        return states

    monkeypatch.setattr(QProp, "sample_replay_observations", spy)
    model = QProp(
        "MlpPolicy",
        "Pendulum-v1",
        n_steps=64,
        learning_starts=64,
        nu="auto",
        off_policy_batch_size=256,
        off_policy_window=off_policy_window,
        seed=0,
    )
    model.learn(4 * 64)
    assert len(drawn) == 4  # one draw per iteration, the critic trained from the first on
    first, *rest = drawn
    assert first[0] is None  # the buffer held the first batch only
    for states, batch, buffer in rest:
        assert states is not None and len(states) == 256
        is_batch_state = (states[:, None, :] == batch[None, :, :]).all(dim=2).any(dim=1)
        assert not bool(is_batch_state.any())
        older = th.as_tensor(buffer[:-64].reshape(-1, 3))
        if off_policy_window is not None:
            older = older[-off_policy_window:]
        assert bool((states[:, None, :] == older[None, :, :]).all(dim=2).any(dim=1).all())


def test_nu_needs_replay_states():
    model = _bandit_model()
    with pytest.raises(ValueError, match="replay states"):
        model.estimate_policy_gradient(nu=0.5)


def test_log_std_keeps_its_on_policy_gradient():
    """interpolate_log_std=False: nu weighs the mean network only; the log-std gradient is the on-policy one."""
    model = _bandit_model(nu=1.0, interpolate_log_std=False).learn(2 * BATCH)
    g_one = model.estimate_policy_gradient()
    g_on = model.estimate_policy_gradient(nu=0.0, new_batch=False)
    model.interpolate_log_std = True
    g_dpg = model.estimate_policy_gradient(nu=1.0, new_batch=False)
    assert th.count_nonzero(g_on["log_std"]) > 0
    assert th.allclose(g_one["log_std"], g_on["log_std"], rtol=1e-5, atol=1e-7)
    for name, value in g_one.items():
        if name != "log_std":
            assert th.allclose(value, g_dpg[name], rtol=1e-5, atol=1e-7), name


@pytest.mark.parametrize("replay_trust_region", [False, True])
def test_replay_trust_region_bounds_the_kl_on_replay_states(tmp_path, replay_trust_region):
    """With replay_trust_region the step's KL on the replay states stays within target_kl, as on the batch."""
    model = QProp(
        "MlpPolicy",
        "Pendulum-v1",
        n_steps=256,
        learning_starts=256,
        nu=1.0,
        off_policy_batch_size=512,
        replay_trust_region=replay_trust_region,
        target_kl=0.01,
        seed=0,
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(256 * 8)
    progress = pd.read_csv(tmp_path / "progress.csv")
    replay_kl = progress["train/kl_divergence_replay"].dropna()
    assert len(replay_kl) >= 5 and (progress["train/kl_divergence"].dropna() <= 0.01 + 1e-6).all()
    if replay_trust_region:
        assert (replay_kl <= 0.01 + 1e-6).all(), replay_kl.tolist()
    else:  # the bound on the batch states alone lets the policy move further on the replay states
        assert replay_kl.max() > 0.01, replay_kl.tolist()


def test_cross_variance_is_the_error_of_b():
    """cross_var estimates the variance of B over draws of the batch and of the replay states."""
    generator = th.Generator().manual_seed(4)
    true_gradient, off_mean = th.randn(20, generator=generator), th.randn(20, generator=generator)
    draws = [_moments(true_gradient, off_mean, 1.0, 0.5, seed=seed)[2] for seed in range(2000)]
    empirical = np.var([moments.cross for moments in draws])
    assert np.mean([moments.cross_var for moments in draws]) == pytest.approx(empirical, rel=0.1)


def test_running_mean_variance_of_b():
    """The averaged cross_var and true_sq_var are variances of the weighted mean: sum w_i^2 v_i / (sum w_i)^2."""
    average = RunningMean(0.5)
    average.update(GradientMoments(1.0, 2.0, 3.0, 4.0, 5.0, cross_var=4.0, true_sq_var=8.0))
    second = average.update(GradientMoments(1.0, 2.0, 3.0, 4.0, 5.0, cross_var=2.0, true_sq_var=1.0))
    # weights 0.25 and 0.5 (sum 0.75)
    assert second.cross_var == pytest.approx((0.25**2 * 4.0 + 0.5**2 * 2.0) / 0.75**2)
    assert second.true_sq_var == pytest.approx((0.25**2 * 8.0 + 0.5**2 * 1.0) / 0.75**2)


@pytest.mark.parametrize(("on_noise", "low", "high"), [(0.3, 0.85, 1.15), (3.0, 1.0, 1.7)])
def test_signal_variance_is_the_error_of_a(on_noise, low, high):
    """
    true_sq_var (the jackknife over the 8 segments) estimates the variance of A over draws of the batch. Where the
    batch's signal dominates (noise 0.3: tr S / |g*|^2 ~ 0.01), to within 15%. Where its noise does (noise 3:
    tr S / |g*|^2 ~ 1.1, and the error of tr S is most of A's), it errs on the wide side, as the jackknife of a
    U-statistic of degree 2 does (1.48 times the empirical variance here): the rule then doubts A more, not less.
    """
    generator = th.Generator().manual_seed(6)
    true_gradient, off_mean = th.randn(20, generator=generator), th.randn(20, generator=generator)
    draws = [_moments(true_gradient, off_mean, on_noise, 0.5, seed=seed)[2] for seed in range(2000)]
    empirical = np.var([moments.true_sq for moments in draws])
    assert low * empirical < np.mean([moments.true_sq_var for moments in draws]) < high * empirical


def test_confidence_bound_refuses_a_critic_without_evidence():
    """
    g* = 0 (the batch gradient is pure noise) and a critic whose gradient is some fixed vector: B is an inner
    product with noise, positive half of the time. Without the bound the rule often trusts the critic; with it, the
    critic earns nu > 0 in few draws (it needs B beyond 2 standard errors from 8 segments: t with 7 degrees of
    freedom, ~4%).
    An exact critic with a clear signal keeps a high nu.
    """
    generator = th.Generator().manual_seed(5)
    off_mean = th.randn(50, generator=generator)
    trusted = {0.0: 0, 2.0: 0}
    for seed in range(400):
        _, _, moments = _moments(th.zeros(50), off_mean, on_noise=1.0, off_noise=0.05, seed=seed)
        for confidence in trusted:
            trusted[confidence] += interpolation_weight(moments, horizon=10, confidence=confidence) > 0.1
    assert trusted[0.0] > 0.25 * 400  # 119 of 400 here
    assert trusted[2.0] < 0.05 * 400  # 6 of 400
    true_gradient = th.randn(50, generator=generator)
    _, _, moments = _moments(true_gradient, 0.1 * true_gradient, on_noise=5.0, off_noise=1e-3)
    assert moments.trace_on > 2 * true_gradient.square().sum()
    assert interpolation_weight(moments, horizon=10, confidence=2.0) > 0.9


def test_cauchy_schwarz_floor():
    """A significant B with an A estimated below B^2 / C: A is floored at B^2 / C."""
    moments = GradientMoments(true_sq=-1.0, cross=4.0, off_sq=2.0, trace_on=10.0, trace_off=0.0, cross_var=1.0)
    bounded = confident_moments(moments, confidence=2.0)
    assert bounded.cross == pytest.approx(4.0 * (1 - 4.0 * 1.0 / 16.0))  # 4 standard errors: shrunk by 1 - 2^2 / 4^2
    assert bounded.true_sq == pytest.approx(3.0**2 / 2.0)
    assert confident_moments(moments._replace(cross_var=16.0), 2.0).true_sq == -1.0  # no evidence: A as it is


def test_batched_conjugate_gradient():
    """Each row is solved as by CG on its own: with as many iterations as dimensions, exactly (up to rounding)."""
    generator = th.Generator().manual_seed(7)
    basis = th.randn(6, 6, generator=generator, dtype=th.float64)
    matrix = basis @ basis.T + 0.1 * th.eye(6, dtype=th.float64)
    rhs = th.randn(3, 6, generator=generator, dtype=th.float64)
    rhs[2] = 0.0  # a zero right-hand side stays at 0
    solution = batched_conjugate_gradient(lambda vectors: vectors @ matrix.T, rhs, max_iter=12)
    assert th.allclose(solution, th.linalg.solve(matrix, rhs.T).T, atol=1e-8)
    assert th.count_nonzero(solution[2]) == 0


def test_moments_in_a_metric():
    """Moments in <a, b>_M = a^T M b are the Euclidean moments of the vectors mapped by M^(1/2)."""
    generator = th.Generator().manual_seed(8)
    basis = th.randn(20, 20, generator=generator, dtype=th.float64)
    metric = basis @ basis.T / 20 + 0.1 * th.eye(20, dtype=th.float64)
    root = th.linalg.cholesky(metric)  # M = L L^T: <a, b>_M = (L^T a) . (L^T b)
    on = th.randn(8, 20, generator=generator, dtype=th.float64) + 1.0
    off = th.randn(8, 20, generator=generator, dtype=th.float64)
    _, _, in_metric = gradient_moments(on, off, on @ metric, off @ metric)
    _, _, mapped = gradient_moments(on @ root, off @ root)
    for name, value in in_metric._asdict().items():
        assert value == pytest.approx(getattr(mapped, name), rel=1e-9, abs=1e-12), name
    with pytest.raises(ValueError, match="both"):
        gradient_moments(on, off, on @ metric, None)


def test_fisher_matrix_product_is_the_trust_region_matrix():
    """The batched product is the trust-region step's (F + damping) v, on the batch and the replay states, per row."""
    model = _bandit_model(nu="auto", nu_metric="fisher", replay_trust_region=True).learn(2 * BATCH)
    actor_params = [param for _, param in model.policy.actor_named_parameters()]
    observations = th.randn(16, 2, generator=th.Generator().manual_seed(9))
    replay_observations = observations + 1.0
    with th.no_grad():
        old = copy.copy(model.policy.get_distribution(observations))
        old_replay = copy.copy(model.policy.get_distribution(replay_observations))
    named_params = model.policy.actor_named_parameters()
    product = gaussian_fisher_product(model.policy, named_params, [observations, replay_observations], model.cg_damping)
    vectors = th.randn(3, sum(param.numel() for param in actor_params), generator=th.Generator().manual_seed(10))
    expected = []
    for obs, distribution in ((observations, old), (replay_observations, old_replay)):
        kl = kl_divergence(model.policy.get_distribution(obs), distribution).mean()
        grad_kl = flat_grad(kl, actor_params, create_graph=True, retain_graph=True)
        products = [hessian_vector_product(actor_params, grad_kl, vector, model.cg_damping) for vector in vectors]
        expected.append(th.stack(products))
    # each hessian_vector_product adds the damping; the sum of the two Fishers is damped once
    assert th.allclose(product(vectors), expected[0] + expected[1] - model.cg_damping * vectors, atol=1e-6)


def test_auto_nu_skips_non_finite_moments(monkeypatch):
    """Non-finite moments give nu = 0 for the iteration, with a warning, and leave the running average as it was."""
    model = _bandit_model(nu="auto").learn(2 * BATCH)
    moments = model._nu_rule.moments
    average, weight = moments.average.copy(), moments.weight
    assert weight > 0

    def non_finite(*args, **kwargs):
        g_on, g_off, moments = gradient_moments(*args, **kwargs)
        return g_on, g_off, moments._replace(cross=float("nan"))

    monkeypatch.setattr(nu_module, "gradient_moments", non_finite)
    with pytest.warns(RuntimeWarning, match="non-finite gradient moments") as caught:
        model.learn(BATCH, reset_num_timesteps=False)
    assert caught[0].filename == __file__  # it points at the user's learn(), not inside the libraries
    assert model._last_nu == 0.0
    assert model._nu_rule.moments is moments
    assert np.array_equal(moments.average, average) and moments.weight == weight


def test_auto_nu_in_the_fisher_metric():
    """
    nu_metric="fisher" (the default with the trust-region step) picks nu from the natural-gradient moments: on the
    bandit of test_auto_nu_on_the_bandit the nearly exact critic is still trusted, and a random one is not.
    """
    model = _fit_bandit_critic(reward_noise=10.0)
    model.nu, model.interpolate_log_std = "auto", True
    model.learn(10 * BATCH, reset_num_timesteps=False)
    assert model.nu_metric is None and model._nu_rule.metric == "fisher"
    assert model._last_nu > 0.6
    _randomise_critic(model)
    model.learn(10 * BATCH, reset_num_timesteps=False)
    assert model._last_nu < 0.05


def test_nu_rules_carry_the_running_moments():
    """The rule is rebuilt from the hyperparameters every iteration: a switch away from "auto" and back keeps its
    running moments (they are the evidence about the critic gathered so far), and nu = 0 draws no replay state."""
    moments = RunningMean(0.9)
    moments.update(GradientMoments(1.0, 2.0, 3.0, 4.0, 5.0))
    auto = make_nu_rule("auto", 10.0, "euclidean", previous=ZeroNu(moments))
    assert isinstance(auto, AutoNu) and auto.moments is moments and auto.metric == "euclidean"
    fixed = make_nu_rule(0.3, 10.0, "euclidean", previous=auto)
    assert isinstance(fixed, FixedNu) and fixed.nu == 0.3 and fixed.moments is moments
    zero = make_nu_rule(0.0, 10.0, "euclidean", previous=fixed)
    assert isinstance(zero, ZeroNu) and not zero.draws_replay_states and zero.moments is moments
    assert AutoNu(10.0, "fisher").moments.weight == 0.0  # a first "auto" starts afresh
    with pytest.raises(ValueError, match="Unknown nu metric 'bogus'"):
        AutoNu(10.0, "bogus")


def test_auto_nu_continues_after_a_fixed_nu():
    """model.nu changed between learn() calls: "auto", then 0.3, then "auto" again averages on from the first round."""
    model = _bandit_model(nu="auto").learn(3 * BATCH)
    moments = model._nu_rule.moments
    weight = moments.weight
    model.nu = 0.3
    model.learn(2 * BATCH, reset_num_timesteps=False)
    assert model._last_nu == 0.3 and model._nu_rule.moments is moments and moments.weight == weight
    model.nu = "auto"
    model.learn(BATCH, reset_num_timesteps=False)
    assert model._nu_rule.moments is moments and moments.weight > weight
