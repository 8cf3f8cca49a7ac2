# Sutton & Barto's maximisation-bias MDP (Example 6.7): A allows 2 actions, B allows 10, each of B's ends the
# episode with reward -0.1 +- 1. Written with a mask (configs/maximisation_bias.npz, by
# scripts/make_maximisation_bias.py) instead of padding A's actions with huge penalties. Try algo.name=double_q.
# The book's Figure 6.5, as exact returns: the greedy policy's return is -0.1 where it goes left from A, else 0, so
# the mean over seeds is -0.1 x the share of seeds going left. Draw it (curves.png, about 10 s):
#   rltab sweep configs/maximisation_bias.yaml --seeds 1000 --grid algo.name=q_learning,double_q
name: Maximisation bias
env:
  id: rltab/MDP-v0
  kwargs:
    file: configs/maximisation_bias.npz
    goal: []  # no state is a success: the runs report return
algo:
  name: q_learning
  learning_rate: 0.1
  gamma: 1.0
  exploration: {initial: 0.1, final: 0.1, decay: 1.0}
train:
  episodes: 300
eval:
  every: 100
  episodes: 100
  final_episodes: 1000
  horizon: 10
