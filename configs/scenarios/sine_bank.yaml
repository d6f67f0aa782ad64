# eta_i sin(Omega_i t), Omega_i = f_min (f_max/f_min)^((i-1)/(count-1)), eta_i random unit vectors.
kind: sine_bank
count: 24
f_min: 0.1
f_max: 500.0
