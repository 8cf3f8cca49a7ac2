# Q-learning on Blackjack-v1 with Sutton & Barto's rules (sab: true): an env without a transition model whose
# observation is a Tuple (player sum, dealer's card, usable ace), indexed exactly by mixed radix (704 rows).
name: Q-Learning on Blackjack
env:
  id: Blackjack-v1
  kwargs: {sab: true}
algo:
  name: q_learning
  learning_rate: 0.01
  gamma: 1.0
  exploration: {initial: 1.0, final: 0.05, fraction: 0.5}
train:
  episodes: 500000
eval:
  every: 50000
  episodes: 10000
  final_episodes: 100000
logging:
  every: 10000
