# @package _global_
# solo12 standing under pushes (issue 23): floating-base virtual model control tuned min-max with the SQP.
# Scenarios: pushes of 2 N s on the torso in 8 horizontal directions, each over 50 ms and 200 ms, and a
# 1 cm hole under each foot (20 in all). Cost: L2 + L-inf of the torso height error (x100/m) and tilt (x20);
# absolute (eps = 1: the input channel carries no signal). RK4 at 0.2 ms over 1 s: the friction's viscous
# slope mu N / eps on the feet's 21 g of tangential operational-space inertia is the stiffest mode (with
# eps = 0.02 m/s RK4 is unstable there at 0.25 ms and the adjoint's gradients blow up; with 0.05 m/s the
# gradients equal central differences to 4 digits at 0.2 ms, and the costs those at 0.1 ms to 5).
defaults:
  - override /system: quadruped
  - override /scenarios: quadruped_pushes
  - override /metric: l2
  - override /integrator: rk4
  - override /tuner: sampled

name: quadruped
note: "solo12 under pushes: the SQP min-max solver over 20 pushes and holes; experiments/quadruped_pushes.py reports the largest push survived before and after"
system:
  impulses: [2.0]
  directions: 8
  durations: [0.05, 0.2]
  holes: [0.01]
scenarios:
  count: 20
metric:
  l2_inputs: all
  l2_outputs: all
  linf_inputs: all
  linf_outputs: all
  eps: 1.0
  tau: 0.01
integrator:
  dt: 0.0002
  horizon: 1.0
tuner:
  method: sqp
  steps: 100         # SQP iterations at most (it stops at its certificate: 41 here)
  tolerance: 1.0e-4
  starts: 1
  checkpoint_every: 1
  limit_weight: 1.0
  limits:               # soft limits (the SQP's weight * sum max(0, theta - ln limit)^2): RK4-stable, motor-plausible gains
    legs_spring.stiffness: 2000.0
    legs_damper.damping: 40.0
    joint_spring.stiffness: 10.0
    joint_damper.damping: 0.3
    height_spring.stiffness: 3000.0
    height_damper.damping: 150.0
    drift_spring.stiffness: 1000.0
    drift_damper.damping: 100.0
    tilt_spring.stiffness: 150.0
    tilt_damper.damping: 8.0
