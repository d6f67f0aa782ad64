# Fixed-step RK4 over [0, horizon].
# dt = 4 ms: Omega dt = 2 at 500 rad/s (sampling well below the rk4 evaluation Nyquist limit of
# 2 pi / dt = 1571 rad/s) and RK4-stable for closed-loop poles up to ~700 rad/s.
# horizon = 10 s: ~54 closed-loop time constants near the PD cart optimum (slowest pole ~5 rad/s),
# >= 8 periods for frequencies >= 5 rad/s where the gain varies; slower sinusoids (down to 0.1 rad/s)
# are quasi-static there (y follows G(0) w), so their L2 ratio still measures the low-frequency gain
# (about 0.7 % low at 0.01 rad/s from the start-up lag; 1.4 % with 5 s, 0.35 % with 20 s).
method: rk4
dt: 0.004
horizon: 10.0
rtol: 1.0e-7
atol: 1.0e-9
adjoint: false
bound: 1.0e6
fast: true         # compiled fast path where it applies (fixed-step float64 CPU rollouts); false: eager torchdiffeq
gradient: adjoint  # fast-path gradients: adjoint (reverse mode), forward (forward sensitivities) or auto (forward for <= 2 parameters)
