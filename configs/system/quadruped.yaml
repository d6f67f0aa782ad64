# solo12 standing under pushes: floating-base virtual model control (Pratt et al. 2001); torchvm.systems.quadruped.QuadrupedConfig.
name: quadruped
impulses: [0.5]          # push impulses of the scenario set [N s]
directions: 8            # horizontal push directions, evenly spaced from +x
durations: [0.05, 0.2]   # push durations [s]
start: 0.05              # push start [s]
holes: [0.01]            # a hole of this depth [m] under each foot (one unpushed scenario per foot)
ground: {}               # GroundParameters: stiffness, damping, friction, exponent, slip_velocity
height_weight: 100.0     # output weight of the torso height error [1/m]
tilt_weight: 20.0        # output weight of the torso tilt (R e_z)_xy
initial: {}              # initial values of single parameters, e.g. {height_spring.stiffness: 400.0}
