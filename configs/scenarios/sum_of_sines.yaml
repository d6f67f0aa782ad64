# Per channel: n_u sum_{i=1..terms} A_i sin(omega_i t), A_i in [0, amplitude_max], omega_i in ranges[channel].
kind: sum_of_sines
count: 50
terms: 3
amplitude_max: 1.0
ranges:
  n_q: [20.0, 100.0]
  n_qd: [20.0, 100.0]
  d: [0.1, 5.0]
