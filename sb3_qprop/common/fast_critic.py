"""
A fast path for the critic update of Eq. 13 on small ReLU MLPs.

At the paper's sizes (a 100-100 critic, minibatches of 64) one update is a few dozen tiny kernels, so its time goes
into per-operation framework overhead: autograd's graph, and above all the Python of ``torch.optim.Adam.step``.
:class:`FusedCriticTrainer` computes the same update as :func:`sb3_qprop.common.critic.critic_update` followed by the
Polyak step (same forward pass, same gradients, Adam's formula, same target update) with:

- a hand-written backward pass through the MLP (``threshold_backward`` for the ReLUs, ``out=`` into buffers);
- all parameters, gradients, Adam moments and target parameters kept as flat vectors with per-layer views, so that
  Adam is one call of the kernel behind ``torch.optim.Adam(fused=True)`` and the Polyak update one ``lerp_``, each on
  one vector instead of a loop over tensors.

The flat copies are made when a trainer is created and written back to the modules and to the optimizer's state by
:meth:`FusedCriticTrainer.write_back`, so save/load, the analytic term and the autograd path see ordinary tensors.
``tests/test_fast_critic.py`` checks the result against the autograd update with ``torch.optim.Adam``.

Two of the operations are private to torch (``torch._fused_adam_`` and ``aten.threshold_backward``), so a torch
release may rename or change them. :func:`fused_update_problem` checks them against the autograd update on a tiny
batch; QProp runs it once per model and trains the critic with autograd, with a warning, where it finds a problem.
"""

import copy
from collections.abc import Callable

import torch as th
from torch import nn

from sb3_qprop.common.critic import QNetwork, critic_update, polyak_lerp_
from sb3_qprop.common.utils import copy_flat_into, unflatten_like


def _private_op(get: Callable[[], Callable]) -> Callable | None:
    """:return: the op, or ``None`` where this torch lacks it"""
    try:
        return get()
    except (AttributeError, RuntimeError):
        return None


# The private torch operations of the trainer, looked up once (None where missing).
_fused_adam = _private_op(lambda: th._fused_adam_)
_threshold_backward = _private_op(lambda: th.ops.aten.threshold_backward)


def _weights_and_biases(qf: QNetwork) -> list[th.Tensor]:
    """:return: weight, bias of every Linear layer of the critic, in forward order"""
    linear_layers = [module for module in [*qf.obs_net, *qf.joint_net] if isinstance(module, nn.Linear)]
    return [tensor for layer in linear_layers for tensor in (layer.weight, layer.bias)]


def supports_fused_update(qfs: nn.Module | list[nn.Module], optimizer: th.optim.Optimizer) -> bool:
    """
    :param qfs: the critic, or the critics of a clipped double-Q ensemble (all trained by ``optimizer``)
    :return: whether the fused trainer handles these critics and optimizer: :class:`QNetwork` of Linear + ReLU layers,
        all of one architecture, and a plain ``torch.optim.Adam`` over all their parameters (one parameter group, no
        weight decay, amsgrad or maximize)
    """
    qfs = [qfs] if isinstance(qfs, nn.Module) else list(qfs)
    if not all(isinstance(qf, QNetwork) for qf in qfs):
        return False
    for qf in qfs:
        activations = [module for module in [*qf.obs_net, *qf.joint_net] if not isinstance(module, nn.Linear)]
        if not all(type(module) is nn.ReLU for module in activations):
            return False
    shapes = [[tensor.shape for tensor in _weights_and_biases(qf)] for qf in qfs]
    if any(shape != shapes[0] for shape in shapes) or len({len(qf.obs_net) for qf in qfs}) != 1:
        return False
    if type(optimizer) is not th.optim.Adam or len(optimizer.param_groups) != 1:
        return False
    group = optimizer.param_groups[0]
    return (
        group["weight_decay"] == 0
        and not group["amsgrad"]
        and not group["maximize"]
        and not isinstance(group["lr"], th.Tensor)
        and len(group["params"]) == sum(len(list(qf.parameters())) for qf in qfs)
    )


class _FlatLayers:
    """A flat copy of the weights and biases of a list of Linear layers, with (weight.T, bias) views per layer."""

    def __init__(self, tensors: list[th.Tensor]):
        self.flat = th.cat([tensor.detach().reshape(-1) for tensor in tensors])
        self.views = unflatten_like(self.flat, tensors)
        # made once: the views stay valid because every update is in place
        self.layers = [(self.views[index].t(), self.views[index + 1]) for index in range(0, len(self.views), 2)]

    def write_back(self, tensors: list[th.Tensor]) -> None:
        copy_flat_into(tensors, self.flat)


class FusedCriticTrainer:
    """
    Critic steps of Eq. 13: y = r + gamma (1 - done) Q_target(s', mu(s')), loss = MSE(Q_w(s, a), y), an Adam step,
    then target <- target + tau (online - target), without autograd and with flat buffers. With several critics
    (TD3's clipped double-Q), y uses the minimum of their targets, each critic takes the gradient of its own MSE to
    that y (the gradient of the sum, as :func:`~sb3_qprop.common.critic.ensemble_critic_update`), and all parameters
    share one flat vector, one Adam kernel and one Polyak update.

    Create one per round of critic training, call it once per minibatch, then :meth:`write_back`. Until then the
    modules and the optimizer are untouched: dropping the trainer drops the round.

    :param qfs: the critic, or a list of critics of one architecture (see :func:`supports_fused_update`)
    :param qf_targets: their target networks, in the same order
    :param optimizer: the critic's ``torch.optim.Adam``; its hyperparameters and state are used and updated
    :param tau: Polyak coefficient
    """

    def __init__(
        self,
        qfs: QNetwork | list[QNetwork],
        qf_targets: QNetwork | list[QNetwork],
        optimizer: th.optim.Optimizer,
        tau: float,
    ):
        qfs = [qfs] if isinstance(qfs, QNetwork) else list(qfs)
        qf_targets = [qf_targets] if isinstance(qf_targets, QNetwork) else list(qf_targets)
        assert supports_fused_update(qfs, optimizer), "FusedCriticTrainer needs ReLU QNetworks and a plain Adam"
        assert len(qfs) == len(qf_targets), "one target network per critic"
        self.optimizer = optimizer
        self.tau = tau
        self.action_layer = len(qfs[0].obs_net) // 2
        self.params = [tensor for qf in qfs for tensor in _weights_and_biases(qf)]
        self.target_params = [tensor for qf in qf_targets for tensor in _weights_and_biases(qf)]
        self.online = _FlatLayers(self.params)
        self.target = _FlatLayers(self.target_params)
        self.grad_flat = th.zeros_like(self.online.flat)
        self.grads = unflatten_like(self.grad_flat, self.params)
        self.n_critics = len(qfs)
        # Adam state: the optimizer's, flattened (zeros before its first step)
        state = [optimizer.state.get(param, {}) for param in self.params]
        if all("exp_avg" in s for s in state):
            self.exp_avg = th.cat([s["exp_avg"].reshape(-1) for s in state])
            self.exp_avg_sq = th.cat([s["exp_avg_sq"].reshape(-1) for s in state])
            steps = float(state[0]["step"])
        else:
            self.exp_avg, self.exp_avg_sq = th.zeros_like(self.online.flat), th.zeros_like(self.online.flat)
            steps = 0.0
        # Adam's step count as the fused kernel (and torch.optim.Adam(fused=True)) keeps it: float32, on the device
        self.state_step = th.tensor(steps, dtype=th.float32, device=self.online.flat.device)
        self.n_layers = len(self.params) // (2 * self.n_critics)  # per critic

    def _forward(self, layers: list[tuple[th.Tensor, th.Tensor]], obs: th.Tensor, actions: th.Tensor, keep: bool):
        """:return: Q values (batch, 1), and if ``keep`` the input and ReLU output of every layer"""
        inputs, outputs = [], []
        hidden = obs
        last = self.n_layers - 1
        for index, (weight_t, bias) in enumerate(layers):
            if index == self.action_layer:
                hidden = th.cat([hidden, actions], dim=1)
            if keep:
                inputs.append(hidden)
            hidden = th.addmm(bias, hidden, weight_t)
            if index != last:
                hidden.relu_()  # in place: relu(z) > 0 exactly where z > 0, so the output serves as the ReLU mask
                if keep:
                    outputs.append(hidden)
        return hidden, inputs, outputs

    @th.no_grad()
    def __call__(
        self,
        observations: th.Tensor,
        actions: th.Tensor,
        rewards: th.Tensor,
        next_observations: th.Tensor,
        next_mean_actions: th.Tensor,
        not_done_discounts: th.Tensor,
    ) -> th.Tensor:
        """
        One critic step on a minibatch.

        :param observations: the critic's input features, ``qf.preprocess(observations)`` (as ``QNetwork.forward``
            makes them); ``next_observations`` likewise
        :param rewards: shape (batch, 1)
        :param not_done_discounts: discount * (1 - done), shape (batch, 1) (see :func:`critic_update`)
        :return: the TD errors Q_w(s, a) - y of the first critic before the step, shape (batch, 1)
        """
        n = self.n_layers
        target_q = None
        for critic in range(self.n_critics):  # clipped double-Q: the minimum over the target networks
            q, _, _ = self._forward(
                self.target.layers[critic * n : (critic + 1) * n], next_observations, next_mean_actions, False
            )
            target_q = q if target_q is None else th.minimum(target_q, q)
        target = th.addcmul(rewards, not_done_discounts, target_q)
        errors = []
        for critic in range(self.n_critics):
            layers, first = self.online.layers[critic * n : (critic + 1) * n], 2 * n * critic
            q_values, inputs, outputs = self._forward(layers, observations, actions, keep=True)
            error = q_values - target
            errors.append(error)

            # Backward pass of the MSE through the ReLU MLP, straight into the flat gradient.
            grad_z = error * (2.0 / error.shape[0])
            for index in range(n - 1, -1, -1):
                th.mm(grad_z.t(), inputs[index], out=self.grads[first + 2 * index])
                th.sum(grad_z, dim=0, out=self.grads[first + 2 * index + 1])
                if index == 0:
                    break
                grad_input = grad_z @ self.online.views[first + 2 * index]
                if index == self.action_layer:
                    grad_input = grad_input[:, : grad_input.shape[1] - actions.shape[1]]
                grad_z = _threshold_backward(grad_input, outputs[index - 1], 0)

        self._adam_step()
        # Polyak update: target <- target + tau (online - target)
        self.target.flat.lerp_(self.online.flat, self.tau)
        return errors[0]

    def _adam_step(self) -> None:
        """``torch.optim.Adam``'s update (no weight decay, amsgrad or maximize) on the flat vectors, as one fused kernel."""
        group = self.optimizer.param_groups[0]
        beta1, beta2 = group["betas"]
        self.state_step.add_(1)
        # the kernel behind torch.optim.Adam(fused=True), here on one flat vector
        _fused_adam(
            [self.online.flat],
            [self.grad_flat],
            [self.exp_avg],
            [self.exp_avg_sq],
            [],
            [self.state_step],
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=0.0,
            eps=group["eps"],
            amsgrad=False,
            maximize=False,
        )

    def write_back(self) -> None:
        """Copy parameters, target parameters, gradients and Adam state back into the modules and the optimizer."""
        self.online.write_back(self.params)
        self.target.write_back(self.target_params)
        exp_avgs = unflatten_like(self.exp_avg, self.params)
        exp_avg_sqs = unflatten_like(self.exp_avg_sq, self.params)
        for param, grad, exp_avg, exp_avg_sq in zip(self.params, self.grads, exp_avgs, exp_avg_sqs, strict=True):
            param.grad = grad.clone()
            self.optimizer.state[param] = {
                "step": self.state_step.clone(),
                "exp_avg": exp_avg.clone(),
                "exp_avg_sq": exp_avg_sq.clone(),
            }

    def is_finite(self) -> bool:
        """:return: whether the parameters and target parameters of the round so far are all finite"""
        return bool(th.isfinite(self.online.flat).all() and th.isfinite(self.target.flat).all())


def _flat_parameters(module: nn.Module) -> th.Tensor:
    return th.cat([param.detach().reshape(-1) for param in module.parameters()])


def fused_update_problem(
    qf: QNetwork, qf_target: QNetwork, optimizer: th.optim.Optimizer, tau: float, n_steps: int = 2, batch_size: int = 16
) -> str | None:
    """
    Check the fused trainer against :func:`critic_update` and :func:`polyak_lerp_`, which use public torch only:
    ``n_steps`` steps on a small random batch, each on copies of the critic and its target with a fresh Adam of
    ``optimizer``'s hyperparameters. Nothing outside the copies changes and no global random state is used.

    :return: ``None`` where the two agree (losses to 1e-3, the changes of the parameters and of the target
        parameters to 1e-2 of their norm), else what went wrong, for a warning
    """
    ops = {"torch._fused_adam_": _fused_adam, "torch.ops.aten.threshold_backward": _threshold_backward}
    missing = [name for name, op in ops.items() if op is None]
    if missing:
        return f"{' and '.join(missing)} missing"
    group = optimizer.param_groups[0]
    start, start_target = _flat_parameters(qf), _flat_parameters(qf_target)
    generator = th.Generator(device=start.device).manual_seed(0)

    def batch(*shape: int) -> th.Tensor:
        return th.randn(n_steps, batch_size, *shape, generator=generator, device=start.device)

    observation_shape = qf.observation_space.shape
    columns = (batch(*observation_shape), batch(qf.action_dim), batch(1), batch(*observation_shape), batch(qf.action_dim))
    not_done_discounts = 0.99 * (th.rand(n_steps, batch_size, 1, generator=generator, device=start.device) > 0.1)

    def run(fused: bool) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """:return: the losses, and the changes of the parameters and of the target parameters, of one path"""
        online, target = copy.deepcopy(qf), copy.deepcopy(qf_target)
        adam = th.optim.Adam(online.parameters(), lr=group["lr"], betas=group["betas"], eps=group["eps"])
        trainer = FusedCriticTrainer(online, target, adam, tau) if fused else None
        losses = []
        for obs, actions, rewards, next_obs, next_actions, discounts in zip(*columns, not_done_discounts, strict=True):
            if trainer is not None:
                errors = trainer(
                    online.preprocess(obs), actions, rewards, online.preprocess(next_obs), next_actions, discounts
                )
                losses.append(errors.square().mean())
            else:
                losses.append(critic_update(online, target, adam, obs, actions, rewards, next_obs, next_actions, discounts))
                polyak_lerp_(list(target.parameters()), list(online.parameters()), tau)
        if trainer is not None:
            trainer.write_back()
        return th.stack(losses), _flat_parameters(online) - start, _flat_parameters(target) - start_target

    try:
        results = {fused: run(fused) for fused in (True, False)}
    except Exception as error:  # a private op that raises: its signature or its rules changed
        return f"{type(error).__name__}: {error}"
    (fused_losses, fused_step, fused_target_step), (losses, step, target_step) = results[True], results[False]
    if not th.allclose(fused_losses, losses, rtol=1e-3, atol=1e-6):
        return f"its losses {fused_losses.tolist()} differ from the autograd update's {losses.tolist()}"
    for what, fused_change, change in (("parameters", fused_step, step), ("target", fused_target_step, target_step)):
        if not float((fused_change - change).norm()) <= 1e-2 * float(change.norm()):
            return f"its step of the {what} differs from the autograd update's by {float((fused_change - change).norm()):.3g}"
    return None
