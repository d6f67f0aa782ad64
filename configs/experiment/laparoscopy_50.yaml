# @package _global_
# paper Sec. VI.C: fifty random scenarios, each with its own RCM. L2 cost, max over the scenarios, the SQP min-max solver on the eight log-parameters with the paper's soft limits
# (3000 N/m, 30 N s/m: weight * sum max(0, theta - ln limit)^2). Horizon 2 pi s: two whole periods of the
# slowest signal of Table III (the 2 rad/s disturbance), three of the reference; RK4 at dt = 2 ms
# (see experiments/benchmarks/integrator_accuracy.py for the cost error this keeps).
defaults:
  - override /system: laparoscopy
  - override /scenarios: laparoscopy_random
  - override /metric: l2
  - override /integrator: rk4
  - override /tuner: sampled

name: laparoscopy_50
system:
  rcm_std: 0.05
scenarios:
  count: 50
integrator:
  dt: 0.002
  horizon: 6.283185307179586
tuner:
  method: sqp
  steps: 100        # SQP iterations at most (it stops at its certificate)
  tolerance: 1.0e-5
  starts: 6         # the configured point + 5 log-uniform draws two decades below the limits
  halve_every: 12   # successive halving: 6 -> 3 -> 2 -> 1 running starts; all stop once the best is certified
  heldout: 400      # judged on 400 fresh draws of the same distribution (8 banks of 50, other seeds)
  lr: 0.3           # the paper's method (tuner.method=adam tuner.steps=1000): 0.3 beats 0.02, 0.05 and 0.1, 1.0 diverges (README)
  checkpoint_every: 5
  limit_weight: 1.0
  limits:
    ee_ref_spring.stiffness: 3000.0
    base_vi_spring.stiffness: 3000.0
    ee_vi_spring.stiffness: 3000.0
    ee_ref_damper.damping: 30.0
    base_vi_damper.damping: 30.0
    ee_vi_damper.damping: 30.0
    j1_damper.damping: 30.0
    j4_damper.damping: 30.0
