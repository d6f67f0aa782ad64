# Paper Sec. VI.C / Table IV: on every channel three sinusoids in a random unit direction, amplitudes U[0, 1] (scaled by W_w).
kind: sum_of_sines
count: 50
terms: 3
amplitude_max: 1.0
ranges:
  n_q: [25.0, 100.0]
  n_qd: [25.0, 100.0]
  d_ee: [0.0, 5.0]
  d_rcm: [0.0, 5.0]
  r: [0.0, 5.0]
