# @package _global_
# Paper Sec. VI.A, Fig. 9 / Table I: L2 cost, sampled sinusoids (sweep scenarios.count=24,40,80,400).
defaults:
  - override /system: pd_cart
  - override /scenarios: sine_bank
  - override /metric: l2
  - override /integrator: rk4
  - override /tuner: sampled

name: pd_cart_l2_sampled
scenarios:
  count: 24
tuner:
  steps: 80
  starts: 4         # the configured point + 3 log-uniform draws
  heldout: 400      # fresh banks of the same size and frequencies, other directions
  lr: 0.05          # the paper's method: tuner.method=adam tuner.steps=150
