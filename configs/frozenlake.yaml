# The chapter's run: Q-learning on slippery 4x4 FrozenLake.
name: Q-Learning on FrozenLake
env:
  id: FrozenLake-v1
  kwargs: {map_name: 4x4, is_slippery: true}
algo:
  name: q_learning
  learning_rate: 0.1
  gamma: 0.99
  exploration: {initial: 1.0, final: 0.01, decay: 0.999}
train:
  episodes: 10000
  seed: 0
eval:
  every: 1000
  episodes: 100
  final_episodes: 1000
