# @package _global_
# Short default run (`python train.py`): sampled L2 tuning of the framework-built PD cart on 12 sinusoids, 1 s horizon.
defaults:
  - override /system: pd_cart
  - override /scenarios: sine_bank
  - override /metric: l2
  - override /integrator: rk4
  - override /tuner: sampled

name: pd_cart_quick
note: "a 10-step demo on a 1 s horizon: it stops far from the optimum; experiment=pd_cart_l2_sampled tunes the PD cart properly"
scenarios:
  count: 12
integrator:
  horizon: 1.0
tuner:
  lr: 0.15
  steps: 10
