"""Blackjack (gymnasium's ``Blackjack-v1``) as Sutton & Barto show it: the policy as two stick/hit grids (Figure
5.2: player sum 12-21 by the dealer's card, with and without a usable ace) and the book's simple reference
policy, "stick on 20 or 21"."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from rltab.display import side_by_side
from rltab.spaces import RadixIndex, StateIndex

STICK, HIT = 0, 1
PLAYER_SUMS = range(21, 11, -1)  # the figure's rows, top to bottom
DEALER_CARDS = range(1, 11)  # its columns: ace, 2..10
SIZES = (32, 11, 2)  # Blackjack-v1's observation: Tuple(Discrete(32), Discrete(11), Discrete(2))


def is_blackjack(index: StateIndex | None) -> bool:
    """Whether the index is of Blackjack's observation space (player sum, dealer card, usable ace)."""
    return isinstance(index, RadixIndex) and isinstance(index.space, spaces.Tuple) and index.sizes == SIZES


def stick_on_20(index: RadixIndex) -> np.ndarray:
    """The book's reference policy as table rows: stick on a sum of 20 or 21, otherwise hit."""
    return np.array([STICK if index.observation(row)[0] >= 20 else HIT for row in range(index.n_states)])


def policy_grids(index: RadixIndex, policy: np.ndarray, indent: str = "  ") -> list[str]:
    """The two grids of Figure 5.2: ``S`` stick, ``H`` hit; rows player sum 21..12, columns dealer A..10."""
    header = "    " + "".join(f"{'A' if c == 1 else c:>3}" for c in DEALER_CARDS)

    def grid(ace: int, title: str) -> list[str]:
        rows = [f"{title:<{len(header)}}", header]
        for total in PLAYER_SUMS:
            cells = ["S" if policy[index.index((total, card, ace))] == STICK else "H" for card in DEALER_CARDS]
            rows.append(f"  {total:>2}" + "".join(f"{c:>3}" for c in cells))
        return rows

    lines = side_by_side(grid(1, "Usable ace"), grid(0, "No usable ace"), gap=6)
    return [indent + line for line in lines]
