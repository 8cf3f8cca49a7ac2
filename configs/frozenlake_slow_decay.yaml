# Practice problem (c): slower exploration decay, 0.9995 per episode instead of 0.999.
name: Q-Learning on FrozenLake, slow epsilon decay
env:
  id: FrozenLake-v1
  kwargs: {map_name: 4x4, is_slippery: true}
algo:
  name: q_learning
  learning_rate: 0.1
  gamma: 0.99
  exploration: {initial: 1.0, final: 0.01, decay: 0.9995}
train:
  episodes: 10000
eval:
  every: 1000
