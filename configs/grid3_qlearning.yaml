# Practice problem (f): Q-learning on the chapter's 3x3 grid, against value iteration with the same gamma.
# The grid has no terminal states: episodes end at the 100-step limit, and bootstrapping from the last state on
# truncation is what lets Q-learning find the continuing task's values.
name: Q-Learning on the 3×3 Grid World
env:
  id: rltab/GridWorld-v0
  kwargs:
    layout: ["S..", "..T", "..G"]
    rewards: {G: 10, T: -5}
algo:
  name: q_learning
  learning_rate: 0.1
  gamma: 0.9
  exploration: {initial: 1.0, final: 0.1, decay: 0.999}
train:
  episodes: 3000
eval:
  every: 500
  episodes: 10
solve:
  gamma: 0.9
