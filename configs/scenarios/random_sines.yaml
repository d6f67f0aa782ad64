# Random draws of the adversary's parameterised signal: Omega = exp(U[0, ln f_max]), eta ~ N(0, I).
kind: random_sines
count: 3
f_max: 500.0
