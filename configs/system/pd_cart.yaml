# PD-controlled cart (paper Sec. VI.A): initial gains and mass.
name: pd_cart
k: 50.0      # [N/m]
b: 5.0       # [N s/m]
mass: 1.0    # [kg]
