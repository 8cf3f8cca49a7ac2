# Exact solution of slippery 4x4 FrozenLake (value iteration, gamma 0.99) and its finite-horizon optimum.
name: Value Iteration on FrozenLake 4×4
env:
  id: FrozenLake-v1
  kwargs: {map_name: 4x4, is_slippery: true}
solve:
  gamma: 0.99
  threshold: 1e-10
