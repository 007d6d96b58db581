"""DQN loss of MSS's UVFA with the two terms of the MSS authors' DQN agent.

:class:`GoalDQNLoss` is :class:`torchrl.objectives.DQNLoss` (one-step TD, a delayed target
network) with two options from the MSS authors' DQN code (``map_planner``,
``algos/dqn_agent.py``) that the SFL supplement does not mention:

* ``target_clamp``: the TD target ``r + gamma * max_a' Q_target(s', g, a')`` is clamped to
  ``[-1 / (1 - gamma), 0]``, the range of any return of the -1 / 0 reward. A bootstrapped value
  of a wrongly positive or too negative ``Q_target`` then does not propagate.
* ``forward_coef``: an auxiliary term ``forward_coef * mean(Q(s, s', a)^2)`` where ``s'`` is the
  observed next state and ``a`` the action taken: the action that led from ``s`` to ``s'``
  reaches goal ``s'`` at once, so its value is 0 (the authors weight it 0.5). It anchors
  the one-step distances that every longer distance is bootstrapped from.

Both entries are returned as ``loss_*`` keys: ``"loss"`` (the TD term, ``DQNLoss``'s key) and
``"loss_forward"``; the trainer sums them.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import DQNLoss
from torchrl.objectives.utils import _reduce, distance_loss
from torchrl.objectives.value import TD0Estimator

__all__ = ["ClampedTD0Estimator", "GoalDQNLoss"]


class ClampedTD0Estimator(TD0Estimator):
    """:class:`~torchrl.objectives.value.TD0Estimator` whose value target is clamped to ``[low, high]``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> value = TensorDictModule(lambda x: torch.full_like(x, 5.0), ["obs"], ["state_value"])
        >>> est = ClampedTD0Estimator(gamma=0.5, value_network=value, low=-2.0, high=0.0)
        >>> td = TensorDict(obs=torch.zeros(2, 1), next=TensorDict(
        ...     obs=torch.zeros(2, 1), reward=-torch.ones(2, 1), done=torch.zeros(2, 1, dtype=torch.bool),
        ...     terminated=torch.zeros(2, 1, dtype=torch.bool), batch_size=[2]), batch_size=[2])
        >>> est.value_estimate(td).squeeze(-1).tolist()  # -1 + 0.5 * 5 = 1.5, clamped to 0
        [0.0, 0.0]
    """

    def __init__(self, *, low: float, high: float, **kwargs) -> None:
        if not low <= high:
            raise ValueError(f"low={low} must be <= high={high}")
        super().__init__(**kwargs)
        self.low, self.high = float(low), float(high)

    def value_estimate(self, tensordict, target_params=None, next_value=None, **kwargs):
        out = super().value_estimate(tensordict, target_params=target_params, next_value=next_value, **kwargs)
        return out.clamp(self.low, self.high)


class GoalDQNLoss(DQNLoss):
    """``DQNLoss`` for a goal-conditioned Q network, with the MSS authors' target clamp and
    forward term (see the module docs).

    Args:
        value_network: a ``QValueActor`` reading ``(observation_key, goal_key)``
            (:func:`~torchrl_sfl.modules.uvfa.make_uvfa_actor`).

    Keyword Args:
        gamma: discount of the TD target (its clamp is ``[-1 / (1 - gamma), 0]``).
        target_clamp: clamp the TD target (the authors' code: yes).
        forward_coef: weight of the forward term, ``>= 0`` (the authors' DQN code: 0.5; 0 drops it).
        observation_key, goal_key: the keys the actor reads; the forward term sets the goal
            to ``("next", observation_key)``.
        **kwargs: passed to ``DQNLoss`` (``loss_function``, ``delay_value``, ``action_space``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sfl.modules.uvfa import UVFANetwork, make_uvfa_actor
        >>> actor = make_uvfa_actor(UVFANetwork(9), goal_key="mss_goal")
        >>> loss = GoalDQNLoss(actor, gamma=0.99, forward_coef=0.5, goal_key="mss_goal")
        >>> obs = torch.randint(0, 11, (4, 9, 9, 3), dtype=torch.uint8)
        >>> f = torch.zeros(4, 1, dtype=torch.bool)
        >>> td = TensorDict(pixels=obs, mss_goal=obs, action=torch.zeros(4, dtype=torch.long),
        ...                 next=TensorDict(pixels=obs, mss_goal=obs, reward=-torch.ones(4, 1), done=f,
        ...                                 terminated=f, batch_size=[4]), batch_size=[4])
        >>> sorted(loss(td).keys())
        ['loss', 'loss_forward']
    """

    def __init__(
        self,
        value_network,
        *,
        gamma: float,
        target_clamp: bool = True,
        forward_coef: float = 0.0,
        observation_key: NestedKey = "pixels",
        goal_key: NestedKey = "goal_pixels",
        **kwargs,
    ) -> None:
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma={gamma} must lie in (0, 1)")
        if forward_coef < 0:
            raise ValueError(f"forward_coef={forward_coef} must be >= 0 (0 drops the forward term)")
        kwargs.setdefault("delay_value", True)
        kwargs.setdefault("action_space", "categorical")
        super().__init__(value_network, **kwargs)
        self.gamma = float(gamma)
        self.target_clamp = bool(target_clamp)
        self.forward_coef = float(forward_coef)
        self.observation_key, self.goal_key = observation_key, goal_key
        self.make_value_estimator(gamma=self.gamma)

    def make_value_estimator(self, value_type=None, **hyperparams):
        if value_type is None and getattr(self, "target_clamp", False):
            gamma = hyperparams.pop("gamma", self.gamma)
            self._value_estimator = ClampedTD0Estimator(
                gamma=gamma, value_network=self.value_network, low=-1.0 / (1.0 - gamma), high=0.0, **hyperparams
            )
            self._value_estimator.set_keys(
                value=self.tensor_keys.value, reward=self.tensor_keys.reward, done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
            return self
        return super().make_value_estimator(value_type, **hyperparams)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        out = super().forward(tensordict)
        if self.forward_coef > 0:
            td = tensordict.select(self.observation_key, self.tensor_keys.action).clone(False)
            td.set(self.goal_key, tensordict.get(("next", self.observation_key)))
            with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
                self.value_network(td)
            q = td.get(self.tensor_keys.action_value)
            action = tensordict.get(self.tensor_keys.action)
            q_a = q.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
            zero = torch.zeros_like(q_a)
            out.set("loss_forward", self.forward_coef * _reduce(distance_loss(q_a, zero, "l2"), "mean"))
        return out
