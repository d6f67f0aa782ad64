"""The framework-built PD cart equals the hand-written one, and its closed loop is the linear
system the H∞ baseline analyses."""

import torch

from torchvm.systems.cart import pd_cart_closed_loop
from torchvm.systems.pd_cart import PDCart



def test_framework_cart_matches_hand_written_cart():
    g = torch.Generator().manual_seed(0)
    vm, plain = pd_cart_closed_loop(237.0, 50.0), PDCart(237.0, 50.0)
    assert list(vm.tunable) == list(plain.tunable) == ["spring.stiffness", "damper.damping"]
    for name in vm.tunable:
        assert torch.equal(vm.tunable[name].theta, plain.tunable[name].theta)
    x, w = torch.randn(16, 2, generator=g), torch.randn(16, 3, generator=g)
    xd_vm, y_vm = vm.dynamics(torch.tensor(0.3), x, w)
    xd, y = plain.dynamics(torch.tensor(0.3), x, w)
    assert torch.allclose(xd_vm, xd, rtol=1e-13, atol=1e-12)
    assert torch.allclose(y_vm, y, rtol=1e-13, atol=1e-12)
    # and the gradients with respect to θ agree
    (gvm,) = torch.autograd.grad(y_vm.square().sum(), [vm.tunable["damper.damping"].theta])
    (gpl,) = torch.autograd.grad(y.square().sum(), [plain.tunable["damper.damping"].theta])
    assert torch.allclose(gvm, gpl, rtol=1e-12)


def test_closed_form_of_the_linear_loop():
    """ẋ = A x + B w with A = [[0, 1], [−k/m, −b/m]] and B = [[0, 0, 0], [−0.01k, −0.1b, 5]]."""
    k, b = 120.0, 30.0
    vm = pd_cart_closed_loop(k, b)
    g = torch.Generator().manual_seed(1)
    x, w = torch.randn(8, 2, generator=g), torch.randn(8, 3, generator=g)
    A = torch.tensor([[0.0, 1.0], [-k, -b]])
    B = torch.tensor([[0.0, 0.0, 0.0], [-0.01 * k, -0.1 * b, 5.0]])
    xd, y = vm.dynamics(torch.tensor(0.0), x, w)
    assert torch.allclose(xd, x @ A.T + w @ B.T, rtol=1e-12, atol=1e-12)
    u = -k * (x[:, 0] + 0.01 * w[:, 0]) - b * (x[:, 1] + 0.1 * w[:, 1])
    assert torch.allclose(y, torch.stack((100 * x[:, 0], u), -1), rtol=1e-12)
