# Adaptive Dormand-Prince 5(4).
method: dopri5
dt: 0.004
horizon: 10.0
rtol: 1.0e-6
atol: 1.0e-8
adjoint: false
bound: 1.0e6
fast: true         # compiled fast path where it applies (fixed-step float64 CPU rollouts); false: eager torchdiffeq
gradient: adjoint  # fast-path gradients: adjoint (reverse mode), forward (forward sensitivities) or auto (forward for <= 2 parameters)
