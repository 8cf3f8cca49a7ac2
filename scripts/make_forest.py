"""Write pymdptoolbox's forest-management example as an ``.npz`` for ``rltab/MDP-v0`` (configs/forest.npz).

The construction is that of ``mdptoolbox.example.forest(S, r1, r2, p)``, written out here so rltab needs no
pymdptoolbox: a forest of age 0..S-1; each year it burns with probability ``p`` (back to age 0). Action 0
waits (the forest ages, the oldest age stays), paying ``r1`` in the oldest age; action 1 cuts (back to age 0),
paying 1, or ``r2`` in the oldest age, and 0 at age 0.

    python scripts/make_forest.py                      # configs/forest.npz: S=3, r1=4, r2=2, p=0.1
    python scripts/make_forest.py --states 10 --out forest10.npz
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def forest(states: int = 3, r1: float = 4.0, r2: float = 2.0, p: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """P of shape (2, S, S) and R of shape (S, 2), as ``mdptoolbox.example.forest`` builds them."""
    if states < 2 or not 0.0 <= p <= 1.0:
        raise ValueError("forest needs at least 2 states and a probability p in [0, 1]")
    P = np.zeros((2, states, states))
    P[0, :, 0] = p
    P[0, np.arange(states - 1), np.arange(1, states)] = 1.0 - p
    P[0, states - 1, states - 1] = 1.0 - p
    P[1, :, 0] = 1.0
    R = np.zeros((states, 2))
    R[states - 1, 0] = r1
    R[1:, 1] = 1.0
    R[states - 1, 1] = r2
    return P, R


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=3)
    parser.add_argument("--r1", type=float, default=4.0, help="reward for waiting in the oldest age")
    parser.add_argument("--r2", type=float, default=2.0, help="reward for cutting in the oldest age")
    parser.add_argument("--p", type=float, default=0.1, help="probability of a fire each year")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "configs" / "forest.npz"))
    args = parser.parse_args()
    P, R = forest(args.states, args.r1, args.r2, args.p)
    np.savez(args.out, P=P, R=R)
    print(f"wrote {args.out}: P {P.shape}, R {R.shape}")


if __name__ == "__main__":
    main()
