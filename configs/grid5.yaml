# Practice problem (e): a 5x5 grid, goal bottom-right, a trap inside, solved by value iteration.
name: 5×5 Grid World
env:
  id: rltab/GridWorld-v0
  kwargs:
    layout:
      - "S...."
      - "....."
      - "..T.."
      - "....."
      - "....G"
    rewards: {G: 10, T: -5}
solve:
  gamma: 0.9
  threshold: 1e-6
