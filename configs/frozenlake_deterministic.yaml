# Practice problem (a): the chapter's Q-learning run on deterministic (non-slippery) FrozenLake.
name: Q-Learning on deterministic FrozenLake
env:
  id: FrozenLake-v1
  kwargs: {map_name: 4x4, is_slippery: false}
algo:
  name: q_learning
  learning_rate: 0.1
  gamma: 0.99
  exploration: {initial: 1.0, final: 0.01, decay: 0.999}
train:
  episodes: 10000
eval:
  every: 1000
