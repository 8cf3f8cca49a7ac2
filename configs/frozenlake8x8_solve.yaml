# Exact solution of slippery 8x8 FrozenLake (value iteration, gamma 0.99) and its finite-horizon optimum.
name: Value Iteration on FrozenLake 8×8
env:
  id: FrozenLake8x8-v1
  kwargs: {is_slippery: true}
solve:
  gamma: 0.99
  threshold: 1e-10
