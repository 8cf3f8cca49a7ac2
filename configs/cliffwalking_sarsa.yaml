# The classic contrast (Sutton & Barto, example 6.6): SARSA with a fixed epsilon = 0.1 learns the safe path.
name: SARSA on CliffWalking
env:
  id: CliffWalking-v1
  max_episode_steps: 1000
algo:
  name: sarsa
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
