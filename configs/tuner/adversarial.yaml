# Paper eq. 10: controller solves on W_k, then the worst w(omega) is added (Adam ascent, controller frozen).
kind: adversarial
method: sqp          # sqp: re-solved warm after every added signal | adam: the paper's method
steps: 30            # most controller iterations per round
max: hard
temperature: 0.01
limits: {}
limit_weight: 1.0
bounds: {}
checkpoint_every: 10
tolerance: 1.0e-6
starts: 1            # sqp: first round only; later rounds continue from the best start
start_decades: 2.0
halve_every: 0        # sqp: every this many iterations the worse half of the running starts stops, and all stop once the best is certified (0: never)
radius: 0.5
active_radius: null
lr: 0.05             # adam: step size
heldout: 0
weight_decay: 0.0    # 1/2 gamma |theta_w - theta_w,start|^2 on learned elements' network weights (towards their start)
hessian: auto        # sqp curvature: dense | limited (L-BFGS, QP in its dual: many parameters) | auto (limited above dense_max)
memory: 20           # sqp, limited: curvature pairs kept
dense_max: 200       # sqp, auto: the most parameters solved with the dense matrix
adversary:
  rounds: 19         # signals added at most
  iterations: 500    # paper: 500 Adam iterations per search
  lr: 2.0            # paper: 2.0
  candidates: 1      # random draws screened in one batched rollout
  restarts: 1        # best candidates refined in parallel
  frequency_min: 0.01   # projection bounds on Omega during the ascent [rad/s]
  frequency_max: 500.0
  tol: 0.0           # a search grows the worst case if it finds > (1 + tol) * current worst case
  patience: 1        # stop after this many consecutive searches without growth
  phases: false      # true: w = eta sin(Omega t) + zeta cos(Omega t), every channel its own phase (the paper: eta sin(Omega t))
robust: null         # sampled sqp: {pool: 400, rounds: 3, add: 5, tol: 0.0}: add the worst of a fresh candidate pool, re-solve warm
validation: 0        # fresh validation scenarios (their own seeds): judged forward-only, the best validated point is kept
validate_every: 5    # iterations between validations (and between re-samplings of the local limits' states)
validation_patience: 3  # stop after this many validations in a row without a new best
local_limits: {}     # soft limits on elements' local stiffness / damping over visited states, e.g. {ee_ref_spring: 3000.0}
local_every: 50      # the local limits' states: every this many points of the training rollouts' time grid
