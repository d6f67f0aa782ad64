# @package _global_
# Paper Sec. VI.A, Fig. 10 / Table I: L2 cost, adversarial scenarios starting from 3 random signals.
defaults:
  - override /system: pd_cart
  - override /scenarios: random_sines
  - override /metric: l2
  - override /integrator: rk4
  - override /tuner: adversarial

name: pd_cart_l2_adversarial
scenarios:
  count: 3
tuner:
  lr: 0.05
  steps: 30
  adversary:
    rounds: 19
    iterations: 500    # the paper's 500 Adam iterations per search
    candidates: 256
    restarts: 4
    patience: 3      # stop after 3 rounds in a row without growth of the worst case
