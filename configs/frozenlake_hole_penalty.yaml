# Practice problem (d): reward shaping, falling into a hole pays -1 (gymnasium's reward_schedule: goal, hole, frozen).
name: Q-Learning on FrozenLake, hole penalty -1
env:
  id: FrozenLake-v1
  kwargs: {map_name: 4x4, is_slippery: true, reward_schedule: [1, -1, 0]}
algo:
  name: q_learning
  learning_rate: 0.1
  gamma: 0.99
  exploration: {initial: 1.0, final: 0.01, decay: 0.999}
train:
  episodes: 10000
eval:
  every: 1000
