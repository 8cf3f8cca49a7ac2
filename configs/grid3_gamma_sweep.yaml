# Practice problem (b): how the discount factor changes value iteration on the chapter's grid.
name: Custom 3×3 Grid World, gamma sweep
env:
  id: rltab/GridWorld-v0
  kwargs:
    layout: ["S..", "..T", "..G"]
    rewards: {G: 10, T: -5}
solve:
  gamma: 0.9
  threshold: 1e-6
  sweep: [0.5, 0.7, 0.9, 0.99]
