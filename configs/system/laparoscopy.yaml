# The laparoscopic virtual instrument on the Panda (paper Sec. IV.B, VI.B-C); torchvm.systems.laparoscopy.LaparoscopyConfig.
name: laparoscopy
rcm: [0.48, 0.15, 0.35]            # nominal remote centre of motion [m]
rcm_std: 0.0                       # > 0: one RCM per scenario, Gaussian around rcm with this std [m] (paper VI.C)
reference_offset: [0.1, 0.0, -0.1] # tip reference at the start, relative to the RCM [m]
saturation: null                   # tanh robot-VI springs saturating at this force [N]; null: linear
inputs: [d_ee, d_rcm, n_q, n_qd, r]
weights: {d_ee: 8.0, d_rcm: 4.0, n_q: 0.002, n_qd: 0.1, r: 0.05}   # W_w
stiffness: 1000.0                  # initial stiffness of the 3 springs [N/m] (theta = 6.91)
damping: 10.0                      # initial damping of the 5 dampers [N s/m, N m s/rad] (exp(6.91)/100)
initial: {}                        # initial values of single parameters, e.g. {ee_ref_spring.stiffness: 3000.0}
learned: {}                        # learned elements in place of springs/dampers, e.g. {ee_ref_spring: {hidden: [32, 32], length_scale: 0.005}}
plant: null                        # an identified plant folder (python -m torchvm.identify): the robot as it moves
compensation: identified           # the controller's gravity model on such a plant: identified | nominal
