"""The closed-loop system protocol: the shipped systems and a user's own satisfy it; a system that
lacks a member is refused by name before anything is simulated."""

import pytest
import torch
from torch import nn

from torchvm import ClosedLoopSystem, Integrator, Metric, PositiveParameter, check_system, rollout_costs
from torchvm.signals import sine_bank
from torchvm.systems import PDCart
from torchvm.systems.cart import pd_cart_closed_loop
from torchvm.systems.laparoscopy import laparoscopy_closed_loop


class FirstOrder(nn.Module):
    """A user's system: ẋ = −a x + w, y = x."""

    n_w, n_y, uses_input_rate = 1, 1, False
    channels = {"w": slice(0, 1)}

    def __init__(self):
        super().__init__()
        self.a = PositiveParameter(2.0, name="a")

    @property
    def tunable(self):
        return {"pole.a": self.a}

    def initial_state(self, batch):
        return torch.zeros(batch, 1, dtype=self.a.theta.dtype)

    def dynamics(self, t, x, w, w_dot=None):
        return -self.a.value * x + w, x


@pytest.mark.parametrize("make", [PDCart, pd_cart_closed_loop, laparoscopy_closed_loop, FirstOrder])
def test_systems_satisfy_the_protocol(make):
    system = make()
    check_system(system)
    assert isinstance(system, ClosedLoopSystem)


def test_missing_members_are_named():
    class Incomplete(FirstOrder):
        uses_input_rate = None
        n_y = 1.5

    with pytest.raises(TypeError, match=r"'n_y' must be int.*'uses_input_rate' must be bool"):
        check_system(Incomplete())
    with pytest.raises(TypeError, match="uses_input_rate' must be bool"):
        rollout_costs(Incomplete(), sine_bank(2, 1), Metric(), Integrator(horizon=0.1))


def test_signals_of_the_wrong_size_are_refused():
    with pytest.raises(ValueError, match="signals have n_w = 3 but the system takes n_w = 1"):
        rollout_costs(FirstOrder(), sine_bank(2, 3), Metric(), Integrator(horizon=0.1))


def test_a_users_system_tunes():
    from torchvm.tuning import TunerSettings, tune

    system = FirstOrder()
    res = tune(system, sine_bank(3, 1, 0.5, 5.0), Metric(), Integrator(horizon=1.0), TunerSettings(lr=0.2, steps=3),
               progress=False)
    assert res.history[-1]["worst_cost"] < res.history[0]["worst_cost"]  # a larger pole: a smaller gain
    assert system.a.value.item() > 2.0
