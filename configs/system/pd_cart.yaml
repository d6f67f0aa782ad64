# PD-controlled cart (paper Sec. VI.A) built with the framework: a 1-DOF prismatic robot with a virtual spring k and damper b.
name: pd_cart
k: 50.0      # [N/m]
b: 5.0       # [N s/m]
mass: 1.0    # [kg]
learned: {}  # learned spring/damper on q, e.g. {spring: {hidden: [32, 32], length_scale: 0.02}, damper: {hidden: [32, 32], length_scale: 0.02, velocity_scale: 0.2}}
