# Tune Q-learning on slippery 8x8 FrozenLake: the learning rate and the epsilon decay of frozenlake8x8.yaml,
# judged by the exact success of the greedy policy (mean over --seeds seeds) after 100,000 episodes.
# rltab tune configs/frozenlake8x8_tune.yaml --trials 40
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
tune:
  space:
    algo.learning_rate: {low: 0.005, high: 0.5, log: true}
    algo.exploration.decay: {low: 0.999, high: 0.99999, log: true}
  metric: success
  pruner: successive_halving
  rungs: 4
  reduction_factor: 3
  seed: 0
