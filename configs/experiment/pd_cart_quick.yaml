# @package _global_
# The default run (`python train.py`): the min-max solver on the framework-built PD cart, 400 sinusoids over 10 s.
defaults:
  - override /system: pd_cart
  - override /scenarios: sine_bank
  - override /metric: l2
  - override /integrator: rk4
  - override /tuner: sampled

name: pd_cart_quick
note: "the SQP min-max solver on a bank of sampled sinusoids: it prints its stationarity certificate and the true H-inf norm at the tuned (k, b) beside the optimum (python-control)"
scenarios:
  count: 400
tuner:
  steps: 60
  tolerance: 1.0e-6
