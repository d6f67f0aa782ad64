# min over theta of max over the scenario bank (Adam on theta = log-parameters).
kind: sampled
lr: 0.05
steps: 200
max: hard            # hard | logsumexp
temperature: 0.01    # of the log-sum-exp
limits: {}           # soft upper limits on physical values, e.g. {k: 5000.0}
limit_weight: 1.0
checkpoint_every: 10
adversary: null
