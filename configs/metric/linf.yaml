# L-infinity cost: w2 = w, y2 = y (peak trackers with time constant tau [s]).
l2_inputs: []
l2_outputs: []
linf_inputs: all
linf_outputs: all
eps: 1.0e-6
tau: 0.01
