# The classic contrast (Sutton & Barto, example 6.6): Q-learning learns the optimal path along the cliff edge,
# and pays for it while exploring (lower returns during training than SARSA).
name: Q-Learning on CliffWalking
env:
  id: CliffWalking-v1
  max_episode_steps: 1000
algo:
  name: q_learning
  learning_rate: 0.5
  gamma: 1.0
  exploration: {initial: 0.1, final: 0.1, decay: 1.0}
train:
  episodes: 500
eval:
  every: 100
  episodes: 1
solve:
  gamma: 1.0
