# min over theta of max over the scenario bank (theta = log-parameters).
kind: sampled
method: sqp          # sqp: the min-max solver (torchvm.minimax) | adam: the paper's method
steps: 100           # most SQP iterations (Adam: steps)
max: hard            # hard | logsumexp
temperature: 0.01    # of the log-sum-exp
limits: {}           # soft upper limits on physical values, e.g. {spring.stiffness: 5000.0}
limit_weight: 1.0
bounds: {}           # hard bounds on physical values (sqp), e.g. {spring.stiffness: [1.0, 1e4]}
checkpoint_every: 10
adversary: null
tolerance: 1.0e-6    # sqp: stop when the stationarity measure (theta units) is at most this
starts: 1            # sqp: the configured point + (starts - 1) log-uniform draws within the limits
start_decades: 2.0   # sqp: the draws span this many decades below each soft limit
halve_every: 0        # sqp: every this many iterations the worse half of the running starts stops, and all stop once the best is certified (0: never)
radius: 0.5          # sqp: initial trust radius (theta units)
active_radius: null  # sqp: a scenario is active if it reaches the max within this theta distance (null: = tolerance)
lr: 0.05             # adam: step size
heldout: 0           # fresh scenarios (other seeds) the tuned point is judged on
weight_decay: 0.0    # 1/2 gamma |theta_w - theta_w,start|^2 on learned elements' network weights (towards their start)
hessian: auto        # sqp curvature: dense | limited (L-BFGS, QP in its dual: many parameters) | auto (limited above dense_max)
memory: 20           # sqp, limited: curvature pairs kept
dense_max: 200       # sqp, auto: the most parameters solved with the dense matrix
robust: null         # sampled sqp: {pool: 400, rounds: 3, add: 5, tol: 0.0}: add the worst of a fresh candidate pool, re-solve warm
validation: 0        # fresh validation scenarios (their own seeds): judged forward-only, the best validated point is kept
validate_every: 5    # iterations between validations (and between re-samplings of the local limits' states)
validation_patience: 3  # stop after this many validations in a row without a new best
local_limits: {}     # soft limits on elements' local stiffness / damping over visited states, e.g. {ee_ref_spring: 3000.0}
local_every: 50      # the local limits' states: every this many points of the training rollouts' time grid
