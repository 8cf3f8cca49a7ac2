# Practice problem (g): Double Q-learning with the chapter's hyper-parameters.
name: Double Q-Learning on FrozenLake
env:
  id: FrozenLake-v1
  kwargs: {map_name: 4x4, is_slippery: true}
algo:
  name: double_q
  learning_rate: 0.1
  gamma: 0.99
  exploration: {initial: 1.0, final: 0.01, decay: 0.999}
train:
  episodes: 10000
eval:
  every: 1000
