# Q-learning on Taxi-v4 (500 states, 6 actions, 200-step limit).
name: Q-Learning on Taxi
env:
  id: Taxi-v4
algo:
  name: q_learning
  learning_rate: 0.1
  gamma: 0.99
  exploration: {initial: 1.0, final: 0.01, decay: 0.999}
train:
  episodes: 10000
eval:
  every: 1000
