# Q-learning on MiniGrid-Empty-6x6-v0 (pip install "rltab[envs]" for minigrid): its observation is a Dict of the
# agent's 7x7 egocentric view (an image), its direction and a mission text, so rltab indexes each distinct
# observation as it is first seen (by a hash of its bytes), up to algo.max_states rows.
name: Q-Learning on MiniGrid Empty 6x6
env:
  id: MiniGrid-Empty-6x6-v0
  import: [minigrid]
algo:
  name: q_learning
  learning_rate: 0.2
  gamma: 0.95
  exploration: {initial: 1.0, final: 0.05, decay: 0.995}
  max_states: 10000
train:
  episodes: 1000
eval:
  every: 250
  episodes: 50
  final_episodes: 1000
