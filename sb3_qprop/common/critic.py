"""The off-policy critic Q_w(s, a) of Q-Prop and its autograd update (paper Eq. 13)."""

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_action_dim, preprocess_obs
from torch import nn
from torch.nn import functional as F


class QNetwork(nn.Module):
    """
    DDPG-style action-value network Q_w(s, a) (paper Appendix D).

    The observation goes through ``net_arch[:action_layer]``; the action is concatenated to that hidden
    representation and the result goes through ``net_arch[action_layer:]`` and a linear output.
    The paper uses ``net_arch=[100, 100]``, ReLU, ``action_layer=1`` (action joined after the first hidden layer);
    ``action_layer=0`` joins it at the input, as SB3's ``ContinuousCritic`` does.

    :param observation_space: Observation space (Box)
    :param action_space: Action space (Box)
    :param net_arch: Hidden layer sizes
    :param activation_fn: Activation function after every hidden layer
    :param action_layer: Index of the hidden layer whose input receives the action
    :param normalize_images: Whether image observations are divided by 255, as the policy's ``normalize_images``
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        action_layer: int = 1,
        normalize_images: bool = True,
    ):
        super().__init__()
        if not 0 <= action_layer <= len(net_arch):
            raise ValueError(f"qf_action_layer must be in [0, {len(net_arch)}] for qf_net_arch={net_arch}, got {action_layer}")
        self.observation_space = observation_space
        self.normalize_images = normalize_images
        self.obs_dim = obs_dim = int(th.tensor(observation_space.shape).prod().item())
        self.action_dim = action_dim = get_action_dim(action_space)

        obs_layers: list[nn.Module] = []
        last_dim = obs_dim
        for size in net_arch[:action_layer]:
            obs_layers += [nn.Linear(last_dim, size), activation_fn()]
            last_dim = size
        joint_layers: list[nn.Module] = []
        last_dim += action_dim
        for size in net_arch[action_layer:]:
            joint_layers += [nn.Linear(last_dim, size), activation_fn()]
            last_dim = size
        joint_layers.append(nn.Linear(last_dim, 1))
        self.obs_net = nn.Sequential(*obs_layers)
        self.joint_net = nn.Sequential(*joint_layers)

    def preprocess(self, obs: th.Tensor) -> th.Tensor:
        """
        :return: the network's input features of a batch of observations: SB3's ``preprocess_obs`` (uint8 images
            divided by 255), flattened, float
        """
        return preprocess_obs(obs, self.observation_space, self.normalize_images).flatten(start_dim=1).float()

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:return: Q_w(s, a), shape (batch,)"""
        hidden = self.obs_net(self.preprocess(obs))
        return self.joint_net(th.cat([hidden, actions], dim=1)).squeeze(-1)


def td_target(
    qf_targets: list[nn.Module],
    rewards: th.Tensor,
    next_observations: th.Tensor,
    next_actions: th.Tensor,
    not_done_discounts: th.Tensor,
) -> th.Tensor:
    """
    The TD target of Eq. 13, y = r + discount (1 - done) min_i Q_target_i(s', a'): with one target network Q-Prop's
    (DDPG's), with several TD3's clipped double-Q (Fujimoto et al., 2018). No gradient flows through it.

    :param rewards: shape (batch, 1)
    :param not_done_discounts: discount * (1 - done), shape (batch, 1); the discount is gamma, or gamma^n for the
        n-step returns of SB3's ``NStepReplayBuffer`` (its samples' ``discounts``)
    :return: y, shape (batch,)
    """
    with th.no_grad():
        next_q = th.stack([qf_target(next_observations, next_actions) for qf_target in qf_targets]).amin(dim=0)
        return rewards.flatten() + not_done_discounts.flatten() * next_q


def ensemble_critic_update(
    qfs: list[nn.Module],
    qf_targets: list[nn.Module],
    optimizer: th.optim.Optimizer,
    observations: th.Tensor,
    actions: th.Tensor,
    rewards: th.Tensor,
    next_observations: th.Tensor,
    next_actions: th.Tensor,
    not_done_discounts: th.Tensor,
) -> th.Tensor:
    """
    One autograd gradient step of Eq. 13 for one or several critics: each critic's MSE to the one :func:`td_target`
    (the minimum over the target networks), their sum minimised by ``optimizer.step()``.

    :param rewards: shape (batch, 1)
    :param not_done_discounts: discount * (1 - done), shape (batch, 1) (see :func:`td_target`)
    :return: the loss of the first critic (the one the policy uses), detached
    """
    target_q = td_target(qf_targets, rewards, next_observations, next_actions, not_done_discounts)
    losses = [F.mse_loss(qf(observations, actions), target_q) for qf in qfs]
    optimizer.zero_grad(set_to_none=True)
    th.stack(losses).sum().backward()
    optimizer.step()
    return losses[0].detach()


def critic_update(
    qf: nn.Module,
    qf_target: nn.Module,
    optimizer: th.optim.Optimizer,
    observations: th.Tensor,
    actions: th.Tensor,
    rewards: th.Tensor,
    next_observations: th.Tensor,
    next_mean_actions: th.Tensor,
    not_done_discounts: th.Tensor,
) -> th.Tensor:
    """
    One autograd gradient step of Eq. 13 on a minibatch for a single critic: y = r + discount (1 - done)
    Q_target(s', mu(s')), loss = MSE(Q_w(s, a), y), then ``optimizer.step()`` (:func:`ensemble_critic_update` with
    one critic).

    :return: the loss, detached
    """
    return ensemble_critic_update(
        [qf], [qf_target], optimizer, observations, actions, rewards, next_observations, next_mean_actions, not_done_discounts
    )


def polyak_lerp_(target_params: list[th.Tensor], params: list[th.Tensor], tau: float) -> None:
    """The Polyak update of the critic's target, in place: target <- target + tau (online - target)."""
    with th.no_grad():
        for target, param in zip(target_params, params, strict=True):
            target.lerp_(param, tau)
