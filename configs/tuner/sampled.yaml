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
robust: null         # sampled sqp: {pool: 400, rounds: 3, add: 5, tol: 0.0}: add the worst of a fresh candidate pool, re-solve warm
