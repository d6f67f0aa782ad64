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
  steps: 30         # SQP iterations per round at most (warm-started as signals are added)
  lr: 0.05          # the paper's method: tuner.method=adam (30 Adam steps per round)
  adversary:
    rounds: 19
    iterations: 500    # the paper's 500 Adam iterations per search
    candidates: 256
    restarts: 4
    patience: 3      # stop after 3 rounds in a row without growth of the worst case
    phases: true     # every channel its own phase (eta sin + zeta cos): the paper's eta sin(Omega t) cannot express the worst MIMO direction (docs/concepts/minimax.md)
