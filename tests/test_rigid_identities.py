"""Physical identities of the rigid-body algorithms, independent of any reference library."""

import pytest
import torch
from torchdiffeq import odeint

import torchvm
from torchvm.rigid.kinematics import body_kinematics
from urdf_factory import write_random_urdf



def models(tmp_path_factory):
    out = {"panda": torchvm.load_robot("panda")}
    for seed in (1, 2, 3):
        d = tmp_path_factory.mktemp(f"tree{seed}")
        out[f"tree{seed}"] = torchvm.load_robot(write_random_urdf(d, seed, 9))
    return out


@pytest.fixture(scope="module")
def all_models(tmp_path_factory):
    return models(tmp_path_factory)


NAMES = ["panda", "tree1", "tree2", "tree3"]


@pytest.mark.parametrize("name", NAMES)
def test_rnea_inverts_forward_dynamics(all_models, name):
    model = all_models[name]
    g = torch.Generator().manual_seed(0)
    q, qd, tau = (torch.randn(16, model.nq, generator=g) for _ in range(3))
    f_ext = torch.randn(16, model.nq, 6, generator=g)
    qdd = torchvm.forward_dynamics(model, q, qd, tau, f_ext=f_ext)
    back = torchvm.rnea(model, q, qd, qdd, f_ext=f_ext)
    assert torch.linalg.norm(back - tau) <= 1e-9 * torch.linalg.norm(tau)


@pytest.mark.parametrize("name", NAMES)
def test_mass_matrix_is_sum_of_body_jacobians(all_models, name):
    """M = Σ_i Jv_iᵀ m_i Jv_i + Jω_iᵀ I_i Jω_i with Jv at the body's centre of mass."""
    model = all_models[name]
    q = torch.randn(4, model.nq, generator=torch.Generator().manual_seed(1))
    M = torch.zeros(4, model.nq, model.nq)
    kin = body_kinematics(model, q)
    for i, body in enumerate(model.body_names):
        J = torchvm.point_jacobian(model, q, body, model.com[i])
        Jv, Jw = J[:, :3], J[:, 3:]
        R = kin.R[:, i]
        I_world = R @ model.inertia[i] @ R.transpose(-1, -2)
        M = M + model.mass[i] * Jv.transpose(-1, -2) @ Jv + Jw.transpose(-1, -2) @ I_world @ Jw
    Mc = torchvm.crba(model, q)
    assert torch.linalg.norm(Mc - M) <= 1e-10 * torch.linalg.norm(M)
    assert torch.allclose(Mc, Mc.transpose(-1, -2), atol=0, rtol=0)
    assert bool((torch.linalg.eigvalsh(Mc) > 0).all())


@pytest.mark.parametrize("name", NAMES)
def test_gravity_torque_is_gradient_of_potential(all_models, name):
    model = all_models[name]
    q = torch.randn(3, model.nq, generator=torch.Generator().manual_seed(2), requires_grad=True)
    (grad,) = torch.autograd.grad(torchvm.potential_energy(model, q).sum(), q)
    assert torch.allclose(torchvm.gravity_torque(model, q), grad, rtol=1e-10, atol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["panda", "tree1"])
def test_unactuated_rollout_conserves_energy(all_models, name):
    model = all_models[name]
    g = torch.Generator().manual_seed(3)
    q0, qd0 = 0.5 * torch.randn(2, model.nq, generator=g), torch.randn(2, model.nq, generator=g)
    n = model.nq

    def rhs(t, x):
        q, qd = x[..., :n], x[..., n:]
        return torch.cat((qd, torchvm.forward_dynamics(model, q, qd, torch.zeros_like(q))), -1)

    def energy(x):
        q, qd = x[..., :n], x[..., n:]
        return torchvm.kinetic_energy(model, q, qd) + torchvm.potential_energy(model, q)

    ts = torch.linspace(0.0, 1.0, 11)
    xs = odeint(rhs, torch.cat((q0, qd0), -1), ts, method="dopri5", rtol=1e-10, atol=1e-10)
    E = energy(xs)
    drift = (E - E[0]).abs().max()
    scale = torchvm.kinetic_energy(model, q0, qd0).abs().max() + 1.0
    assert drift <= 1e-7 * scale, f"energy drift {drift:.3e}"
    # and the check can fail: a wrong sign on gravity breaks conservation
    def wrong(t, x):
        q, qd = x[..., :n], x[..., n:]
        qdd = torchvm.forward_dynamics(model, q, qd, torch.zeros_like(q), gravity=torch.tensor([0.0, 0.0, 9.81]))
        return torch.cat((qd, qdd), -1)

    xw = odeint(wrong, torch.cat((q0, qd0), -1), ts, method="dopri5", rtol=1e-10, atol=1e-10)
    assert (energy(xw) - energy(xw[:1])).abs().max() > 1e3 * drift


def test_gradcheck_forward_dynamics_inputs(all_models):
    model = all_models["panda"]
    g = torch.Generator().manual_seed(4)
    q, qd, tau = (torch.randn(2, 7, generator=g).requires_grad_() for _ in range(3))
    assert torch.autograd.gradcheck(lambda a, b, c: torchvm.forward_dynamics(model, a, b, c), (q, qd, tau))


@pytest.mark.parametrize("name", ["panda", "tree2"])
def test_gradcheck_forward_dynamics_masses(all_models, name):
    model = all_models[name]
    g = torch.Generator().manual_seed(5)
    q, qd, tau = (torch.randn(2, model.nq, generator=g) for _ in range(3))
    mass = model.mass.clone().requires_grad_()
    f = lambda m: torchvm.forward_dynamics(model.with_inertials(mass=m), q, qd, tau)
    assert torch.autograd.gradcheck(f, (mass,))


def test_batch_shapes_and_float32(all_models):
    model = all_models["tree1"]
    q = torch.randn(2, 3, model.nq, generator=torch.Generator().manual_seed(6))
    M = torchvm.crba(model, q)
    assert M.shape == (2, 3, model.nq, model.nq)
    assert torch.allclose(M[1, 2], torchvm.crba(model, q[1, 2]), rtol=1e-14, atol=1e-14)
    m32 = model.to(torch.float32)
    M32 = torchvm.crba(m32, q.float())
    assert M32.dtype == torch.float32
    assert torch.allclose(M32.double(), M, rtol=1e-4, atol=1e-5)
    J = torchvm.point_jacobian(model, q, model.link_names[-1], torch.randn(5, 1, 1, 3))
    assert J.shape == (5, 2, 3, 6, model.nq)


def test_with_inertials_checks_shapes(all_models):
    model = all_models["panda"]
    with pytest.raises(ValueError, match=r"mass must have shape \(7,\)"):
        model.with_inertials(mass=torch.ones(6))
    with pytest.raises(ValueError, match="mass must be non-negative"):
        model.with_inertials(mass=-torch.ones(7))


@pytest.mark.parametrize("name", ["panda", "tree3"])
def test_large_batches_take_the_same_answer(all_models, name):
    """Batches of ≥ 32 (unrolled Cholesky) and > 2048 (blocked) agree with small ones (LAPACK)."""
    model = all_models[name]
    g = torch.Generator().manual_seed(7)
    N = 2100
    q, qd, tau = (torch.randn(N, model.nq, generator=g) for _ in range(3))
    big = torchvm.forward_dynamics(model, q, qd, tau)
    idx = torch.tensor([0, 1, 40, 2047, 2048, 2099])
    small = torch.stack([torchvm.forward_dynamics(model, q[i], qd[i], tau[i]) for i in idx])
    assert torch.allclose(big[idx], small, rtol=1e-11, atol=1e-11)
    assert torch.linalg.norm(torchvm.rnea(model, q, qd, big) - tau) <= 1e-9 * torch.linalg.norm(tau)


def test_gradcheck_large_batch_path(all_models):
    model = all_models["panda"]
    g = torch.Generator().manual_seed(8)
    q, qd, tau = (torch.randn(40, 7, generator=g) for _ in range(3))
    mass = model.mass.clone().requires_grad_()
    f = lambda m, a: torchvm.forward_dynamics(model.with_inertials(mass=m), a, qd, tau)
    assert torch.autograd.gradcheck(f, (mass, q.requires_grad_()))


def test_origin_translates_every_body_also_beyond_one_block():
    """``origin`` shifts every body position (and nothing else) for batches larger than the block size."""
    from torchvm.rigid import body_kinematics
    from torchvm.rigid._layout import BLOCK

    model = torchvm.load_robot("panda")
    q = torch.randn(BLOCK + 5, 7, generator=torch.Generator().manual_seed(0))
    origin = torch.tensor([0.1, -0.2, 0.3])
    shifted, plain = body_kinematics(model, q, origin), body_kinematics(model, q)
    torch.testing.assert_close(shifted.p, plain.p + origin)
    torch.testing.assert_close(shifted.R, plain.R)
    per_row = body_kinematics(model, q, origin.expand(BLOCK + 5, 3))
    torch.testing.assert_close(per_row.p, shifted.p)
