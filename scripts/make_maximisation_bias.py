"""Write Sutton & Barto's maximisation-bias MDP (Example 6.7) as an ``.npz`` for ``rltab/MDP-v0``, with a mask.

State A (0) allows 2 actions: 0 (right) ends the episode with reward 0, 1 (left) moves to B (1) with reward 0.
B allows all ``actions`` actions; each ends the episode with reward -0.1 + 1 or -0.1 - 1, with probability 1/2
each: the mean -0.1 and variance 1 of the book's N(-0.1, 1), with two outcomes (rewards here depend on the
next state, so each outcome has its terminal state: 2 and 3). Terminal states allow no action. The mask says
all of this: no padding of A's actions with huge penalties.

    python scripts/make_maximisation_bias.py      # configs/maximisation_bias.npz, 10 actions in B
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

RIGHT, LEFT = 0, 1


def maximisation_bias(actions: int = 10, mean: float = -0.1, spread: float = 1.0) -> dict[str, np.ndarray]:
    """The arrays P (A, 4, 4), R (A, 4, 4), terminal and mask (4, A) of the MDP."""
    if actions < 2:
        raise ValueError("B needs at least 2 actions")
    P = np.zeros((actions, 4, 4))
    R = np.zeros((actions, 4, 4))
    P[RIGHT, 0, 2] = 1.0  # A, right: the episode ends with 0
    P[LEFT, 0, 1] = 1.0  # A, left: to B with 0
    P[2:, 0, 0] = 1.0  # masked out in A (rltab/MDP-v0 ignores these rows)
    P[:, 1, 2] = P[:, 1, 3] = 0.5  # B, any action: the episode ends with mean + spread or mean - spread
    R[:, 1, 2], R[:, 1, 3] = mean + spread, mean - spread
    P[:, 2, 2] = P[:, 3, 3] = 1.0
    mask = np.zeros((4, actions), dtype=bool)
    mask[0, [RIGHT, LEFT]] = True
    mask[1] = True
    return {"P": P, "R": R, "terminal": np.array([2, 3]), "mask": mask}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actions", type=int, default=10, help="actions in B")
    default = Path(__file__).resolve().parent.parent / "configs" / "maximisation_bias.npz"
    parser.add_argument("--out", default=str(default))
    args = parser.parse_args()
    arrays = maximisation_bias(args.actions)
    np.savez(args.out, **arrays)
    print(f"wrote {args.out}: " + ", ".join(f"{name} {value.shape}" for name, value in arrays.items()))


if __name__ == "__main__":
    main()
