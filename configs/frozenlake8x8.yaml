# Q-learning on slippery 8x8 FrozenLake (200-step limit): longer training and slower decay than the 4x4 run.
name: Q-Learning on FrozenLake 8×8
env:
  id: FrozenLake8x8-v1
  kwargs: {is_slippery: true}
algo:
  name: q_learning
  learning_rate: 0.05
  gamma: 0.99
  exploration: {initial: 1.0, final: 0.01, decay: 0.9999}
train:
  episodes: 100000
eval:
  every: 10000
logging:
  every: 1000
