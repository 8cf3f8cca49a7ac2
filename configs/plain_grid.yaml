# A user's env without a P table (tests/envs/plain_grid.py), imported by env.import. Run from the repository root.
name: Q-Learning on a plain gymnasium grid
env:
  id: rltab_examples/PlainGrid-v0
  import: [tests.envs]
  kwargs: {size: 5, wind: 0.1}
algo:
  name: q_learning
  learning_rate: 0.2
  gamma: 0.95
  exploration: {initial: 1.0, final: 0.05, decay: 0.995}
train:
  episodes: 2000
eval:
  every: 500
  episodes: 100
  final_episodes: 1000
