# L2 cost: w1 = w, y1 = y.
l2_inputs: all
l2_outputs: all
linf_inputs: []
linf_outputs: []
eps: 1.0e-6
tau: 0.01
