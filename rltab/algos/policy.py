"""TabularPolicy: the Q-table(s) as an SB3 policy, saved and loaded through ``state_dict``."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from torch import nn

from rltab import planning
from rltab.algos.arguments import is_finite_number


class TabularPolicy(BasePolicy):
    """Holds ``n_tables`` tables of shape (states, actions); acts greedily on their sum, ties to the lowest index.

    The tables are a float64 ``nn.Parameter`` without gradients, so ``save``/``load`` carry them in
    ``policy.pth`` and ``numpy_tables`` is a live NumPy view the learn loops write to directly.
    """

    def __init__(
        self,
        observation_space: spaces.Discrete,
        action_space: spaces.Discrete,
        lr_schedule: Any = None,
        n_tables: int = 1,
        initial_value: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(observation_space, action_space, **kwargs)
        if not is_finite_number(initial_value):
            raise ValueError(f"initial_value must be a finite number, got {initial_value!r}")
        self.n_tables = n_tables
        self.initial_value = initial_value
        shape = (n_tables, int(observation_space.n), int(action_space.n))
        self.q_table = nn.Parameter(th.full(shape, float(initial_value), dtype=th.float64), requires_grad=False)
        self.action_mask: np.ndarray | None = None  # (S, A) allowed actions, set by the algorithm; None: all

    @property
    def numpy_tables(self) -> np.ndarray:
        """The tables as a NumPy array sharing memory with the parameter: shape (n_tables, S, A)."""
        return self.q_table.data.numpy()

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(n_tables=self.n_tables, initial_value=self.initial_value)
        return data

    def forward(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic)

    def _predict(self, observation: th.Tensor, deterministic: bool = True) -> th.Tensor:
        """Greedy actions for a batch of integer states over their allowed actions; ties to the lowest index, as
        ``planning.greedy``."""
        states = observation.long().reshape(-1).cpu().numpy()
        mask = self.action_mask[states] if self.action_mask is not None else None
        return th.as_tensor(planning.greedy(self.numpy_tables.sum(axis=0)[states], mask), device=observation.device)
