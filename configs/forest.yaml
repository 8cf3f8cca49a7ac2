# pymdptoolbox's forest-management example (mdptoolbox.example.forest(): S=3, r1=4, r2=2, p=0.1) as arrays.
# configs/forest.npz is written by scripts/make_forest.py.
name: Forest management
env:
  id: rltab/MDP-v0
  kwargs:
    file: configs/forest.npz
    action_names: [wait, cut]
algo:
  gamma: 0.9
solve:
  method: policy_iteration
  horizon: 3                      # also the discounted 3-step solution (pymdptoolbox's FiniteHorizon)
