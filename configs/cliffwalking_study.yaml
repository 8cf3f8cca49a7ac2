# Sutton & Barto's Figure 6.3: SARSA, Expected SARSA and Q-learning on the cliff against the step size alpha.
# The measure is the return while training, averaged over all episodes of a run: over the first 100 episodes
# (interim) and over 10,000 (asymptotic); epsilon fixed at 0.1, no discount. `rltab sweep` runs the grid.
name: CliffWalking, S&B Fig. 6.3
env:
  id: CliffWalking-v1
  max_episode_steps: 1000
algo:
  gamma: 1.0
  exploration: {initial: 0.1, final: 0.1, decay: 1.0}
train:
  episodes: 100
eval:
  every: 100
  episodes: 1
solve:
  gamma: 1.0
sweep:
  seeds: 50
  metric: train_return
  grid:
    algo.learning_rate: 0.1:1.0:10
    algo.name: [sarsa, expected_sarsa, q_learning]
    train.episodes: [100, 10000]
