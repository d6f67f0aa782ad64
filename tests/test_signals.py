import math

import pytest
import torch

from torchvm.signals import (
    Sines,
    exponential_frequencies,
    random_sine_parameters,
    sine_bank,
    sines_from_parameters,
    sum_of_sines,
)

CHANNELS = {"n_q": slice(0, 1), "n_qd": slice(1, 2), "d": slice(2, 3)}


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_sine_bank_frequencies_exponential_and_unit_directions():
    bank = sine_bank(24, 3, 0.1, 500.0, gen())
    f = bank.frequency[:, 0]
    assert bank.amplitude.shape == (24, 1, 3) and bank.frequency.shape == (24, 1)
    assert f[0].item() == pytest.approx(0.1) and f[-1].item() == pytest.approx(500.0)
    i = torch.arange(24, dtype=torch.float64)
    torch.testing.assert_close(f, 0.1 * (500 / 0.1) ** (i / 23))
    torch.testing.assert_close(torch.linalg.vector_norm(bank.amplitude[:, 0], dim=-1), torch.ones(24, dtype=torch.float64))
    t = torch.tensor(0.37, dtype=torch.float64)
    torch.testing.assert_close(bank(t), bank.amplitude[:, 0] * torch.sin(f * t)[:, None])


def test_sine_bank_is_deterministic_per_seed():
    a, b, c = sine_bank(5, 3, generator=gen(1)), sine_bank(5, 3, generator=gen(1)), sine_bank(5, 3, generator=gen(2))
    assert torch.equal(a.amplitude, b.amplitude)
    assert not torch.equal(a.amplitude, c.amplitude)


def test_single_scenario_bank_uses_lowest_frequency():
    assert exponential_frequencies(1, 0.1, 500.0).tolist() == [0.1]


def test_sum_of_sines_respects_channel_ranges_and_amplitudes():
    ranges = {"n_q": (20.0, 100.0), "d": (0.1, 5.0)}
    bank = sum_of_sines(50, 3, CHANNELS, ranges, terms=3, amplitude_max=1.0, generator=gen())
    assert bank.amplitude.shape == (50, 6, 3)
    # terms 0..2 drive n_q only, 3..5 drive d only; n_qd is never excited
    assert torch.all(bank.amplitude[:, :3, 1:] == 0) and torch.all(bank.amplitude[:, 3:, :2] == 0)
    assert torch.all(bank.amplitude[:, :, 1] == 0)
    f = bank.frequency
    assert torch.all((f[:, :3] >= 20) & (f[:, :3] <= 100)) and torch.all((f[:, 3:] >= 0.1) & (f[:, 3:] <= 5))
    assert torch.all(bank.amplitude.abs() <= 1.0)
    t = torch.tensor(1.3, dtype=torch.float64)
    expected = (bank.amplitude * torch.sin(f * t)[..., None]).sum(1)
    torch.testing.assert_close(bank(t), expected)


def test_sum_of_sines_unknown_channel_is_named():
    with pytest.raises(ValueError, match="unknown channel 'foo'"):
        sum_of_sines(3, 3, CHANNELS, {"foo": (1.0, 2.0)}, generator=gen())


def test_parameterised_signal_matches_paper_form_and_is_differentiable():
    omega = random_sine_parameters(200, 3, 500.0, gen())
    assert omega.shape == (200, 4)
    assert torch.all((omega[:, 0] >= 1.0) & (omega[:, 0] <= 500.0))
    omega = omega[:2].clone().requires_grad_(True)
    s = sines_from_parameters(omega)
    t = torch.tensor(0.5, dtype=torch.float64)
    w = s(t)
    torch.testing.assert_close(w, omega[:, 1:] * torch.sin(omega[:, :1] * t))
    w.sum().backward()
    assert omega.grad is not None and torch.isfinite(omega.grad).all()


def test_cat_pads_terms_and_preserves_values():
    a = sine_bank(2, 3, generator=gen())
    b = sum_of_sines(3, 3, CHANNELS, {"d": (1.0, 2.0)}, generator=gen())
    ab = Sines.cat([a, b])
    assert ab.batch == 5 and ab.amplitude.shape[1] == 3
    t = torch.tensor(0.8, dtype=torch.float64)
    torch.testing.assert_close(ab(t), torch.cat([a(t), b(t)]))
    torch.testing.assert_close(ab[3](t), b[1](t))
    assert ab.repeat(2).batch == 10


def test_round_trip_through_dict():
    a = sum_of_sines(3, 3, CHANNELS, {"d": (1.0, 2.0)}, generator=gen())
    b = Sines.from_dict(a.to_dict())
    t = torch.tensor(math.pi / 7, dtype=torch.float64)
    assert torch.equal(a(t), b(t))


@pytest.mark.parametrize("n", [0, -1])
def test_bad_count_rejected(n):
    with pytest.raises(ValueError, match="number of scenarios"):
        sine_bank(n, 3)


def test_rate_is_the_time_derivative():
    import torch

    from torchvm.signals import sum_of_sines

    g = torch.Generator().manual_seed(0)
    bank = sum_of_sines(5, 3, {"a": slice(0, 3)}, {"a": (0.5, 5.0)}, 3, 1.0, g, torch.float64)
    t, h = torch.tensor(0.7, dtype=torch.float64), 1e-6
    fd = (bank(t + h) - bank(t - h)) / (2 * h)
    assert torch.allclose(bank.rate(t), fd, rtol=1e-7, atol=1e-9)
