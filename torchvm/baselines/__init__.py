"""Reference results from linear control theory (python-control)."""

from .hinf import hinf_norm, pd_cart_hinf, pd_cart_hinf_landscape, pd_cart_hinf_optimum, pd_cart_state_space

__all__ = ["hinf_norm", "pd_cart_state_space", "pd_cart_hinf", "pd_cart_hinf_optimum", "pd_cart_hinf_landscape"]
