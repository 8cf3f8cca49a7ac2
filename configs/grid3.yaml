# The chapter's 3x3 grid world: trap at cell 5, goal at cell 8, rewards for acting from a cell, no terminals.
name: Custom 3×3 Grid World
env:
  id: rltab/GridWorld-v0
  kwargs:
    layout: ["S..", "..T", "..G"]
    rewards: {G: 10, T: -5}
solve:
  method: value_iteration
  gamma: 0.9
  threshold: 1e-6
