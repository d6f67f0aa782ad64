# The PD cart written out by hand (same closed loop as `pd_cart`, ~15x faster per step, vectorised
# over parameter sets); used by the long paper reproductions.
name: pd_cart_closed_form
k: 50.0      # [N/m]
b: 5.0       # [N s/m]
mass: 1.0    # [kg]
