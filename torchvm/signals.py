"""Performance input signals: batches of sums of sinusoids, one row per scenario.

A scenario bank is one :class:`Sines` object holding ``B`` signals

    w_b(t) = sum_j amplitude[b, j, :] * sin(frequency[b, j] * t + phase[b, j])     (n_w,)

so that a whole bank is simulated as one batch. The signals are *raw* performance
inputs ``w``; the system maps them to physical channels with its own weights ``W_w``.

Constructors (all take an optional ``torch.Generator`` for deterministic draws):

- :func:`sine_bank`: ``eta_i sin(Omega_i t)`` with ``Omega_i`` exponentially spaced in
  ``[f_min, f_max]`` (paper eq. 1dofSinusoid) and ``eta_i`` random unit vectors;
- :func:`sum_of_sines`: per channel group ``n_u sum_{i=1}^3 A_i sin(omega_i t)`` with a random
  unit direction ``n_u``, ``A_i`` uniform in ``[0, amplitude_max]`` and ``omega_i`` uniform in the
  group's frequency range (paper Sec. "Scalability");
- :func:`random_sine_parameters` / :func:`sines_from_parameters`: the adversary's parameterised
  signal ``w(omega)`` with ``Omega = omega_1`` and ``eta = omega_{2..}`` (paper Sec. VI.A).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "Sines",
    "sine_bank",
    "sum_of_sines",
    "random_sine_parameters",
    "sines_from_parameters",
]


@dataclass(frozen=True)
class Sines:
    """A batch of sums of sinusoids.

    Attributes:
        amplitude: ``(B, J, n_w)`` amplitude vector of each term.
        frequency: ``(B, J)`` angular frequency [rad/s] of each term.
        phase: ``(B, J)`` phase [rad] of each term.
    """

    amplitude: Tensor
    frequency: Tensor
    phase: Tensor

    def __post_init__(self) -> None:
        a, f, p = self.amplitude, self.frequency, self.phase
        if a.ndim != 3:
            raise ValueError(f"Sines.amplitude: expected shape (B, J, n_w), got {tuple(a.shape)}")
        if f.shape != a.shape[:2] or p.shape != a.shape[:2]:
            raise ValueError(
                f"Sines: frequency {tuple(f.shape)} and phase {tuple(p.shape)} must have shape (B, J) = {tuple(a.shape[:2])}"
            )
        # evaluation shortcut (one term), fixed at construction
        object.__setattr__(self, "_single", a[:, 0] if a.shape[1] == 1 else None)

    @property
    def batch(self) -> int:
        """Number of scenarios ``B``."""
        return self.amplitude.shape[0]

    @property
    def n_w(self) -> int:
        """Size of each signal value."""
        return self.amplitude.shape[2]

    def __len__(self) -> int:
        return self.batch

    def __call__(self, t: Tensor | float) -> Tensor:
        """Signal values at time ``t`` (scalar), shape ``(B, n_w)``."""
        s = torch.sin(self.frequency * t + self.phase)  # (B, J)
        if self._single is not None:
            return s * self._single
        return torch.bmm(s.unsqueeze(1), self.amplitude).squeeze(1)

    def rate(self, t: Tensor | float) -> Tensor:
        """Exact time derivative of the signals at ``t``, shape ``(B, n_w)``."""
        c = self.frequency * torch.cos(self.frequency * t + self.phase)  # (B, J)
        return torch.bmm(c.unsqueeze(1), self.amplitude).squeeze(1)

    def tensors(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(amplitude, frequency, phase)``."""
        return self.amplitude, self.frequency, self.phase

    def detach(self) -> Sines:
        """A copy cut from the autograd graph."""
        return Sines(*(x.detach().clone() for x in self.tensors()))

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Sines:
        """The same signals with another dtype/device."""
        return Sines(*(x.to(dtype=dtype, device=device) for x in self.tensors()))

    def __getitem__(self, index) -> Sines:
        """Select scenarios (an int keeps the batch axis)."""
        if isinstance(index, int):
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        return Sines(self.amplitude[index], self.frequency[index], self.phase[index])

    def repeat(self, times: int) -> Sines:
        """The bank tiled ``times`` times along the batch: row ``g * B + b`` is scenario ``b``."""
        return Sines(self.amplitude.repeat(times, 1, 1), self.frequency.repeat(times, 1), self.phase.repeat(times, 1))

    def to_dict(self) -> dict[str, Tensor]:
        """Tensors by name (for checkpoints)."""
        return {"amplitude": self.amplitude, "frequency": self.frequency, "phase": self.phase}

    @staticmethod
    def from_dict(d: Mapping[str, Tensor]) -> Sines:
        return Sines(d["amplitude"], d["frequency"], d["phase"])

    @staticmethod
    def cat(banks: Sequence[Sines]) -> Sines:
        """Concatenate banks along the batch; terms are padded with zero amplitude to the largest ``J``."""
        if not banks:
            raise ValueError("Sines.cat: no banks given")
        n_w = {b.n_w for b in banks}
        if len(n_w) != 1:
            raise ValueError(f"Sines.cat: banks have different signal sizes n_w {sorted(n_w)}")
        J = max(b.amplitude.shape[1] for b in banks)
        padded = [_pad_terms(b, J) for b in banks]
        return Sines(
            torch.cat([b.amplitude for b in padded]),
            torch.cat([b.frequency for b in padded]),
            torch.cat([b.phase for b in padded]),
        )


def _pad_terms(bank: Sines, J: int) -> Sines:
    extra = J - bank.amplitude.shape[1]
    if extra == 0:
        return bank
    a, f, p = bank.tensors()
    B, _, n = a.shape
    return Sines(
        torch.cat([a, a.new_zeros(B, extra, n)], 1),
        torch.cat([f, f.new_zeros(B, extra)], 1),
        torch.cat([p, p.new_zeros(B, extra)], 1),
    )


def _unit_vectors(n: int, d: int, generator: torch.Generator | None, dtype: torch.dtype) -> Tensor:
    """``(n, d)`` directions uniform on the unit sphere."""
    v = torch.randn(n, d, generator=generator, dtype=dtype)
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)


def exponential_frequencies(n: int, f_min: float, f_max: float, dtype: torch.dtype = torch.float64) -> Tensor:
    """``Omega_i = f_min (f_max / f_min)^((i-1)/(n-1))``, ``i = 1..n``, shape ``(n,)`` (``f_min`` if ``n = 1``)."""
    if n == 1:
        return torch.tensor([f_min], dtype=dtype)
    i = torch.arange(n, dtype=dtype)
    return f_min * (f_max / f_min) ** (i / (n - 1))


def sine_bank(
    n: int,
    n_w: int,
    f_min: float = 0.1,
    f_max: float = 500.0,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> Sines:
    """``n`` sinusoids ``eta_i sin(Omega_i t)``, exponentially spaced frequencies, random unit ``eta_i``.

    Returns:
        :class:`Sines` with ``B = n``, ``J = 1``.
    """
    _check_count(n, "n")
    if not 0 < f_min <= f_max:
        raise ValueError(f"sine_bank: need 0 < f_min <= f_max, got f_min={f_min}, f_max={f_max}")
    freq = exponential_frequencies(n, f_min, f_max, dtype)[:, None]
    eta = _unit_vectors(n, n_w, generator, dtype)[:, None, :]
    return Sines(eta, freq, torch.zeros_like(freq))


def sum_of_sines(
    n: int,
    n_w: int,
    channels: Mapping[str, slice],
    ranges: Mapping[str, Sequence[float]],
    terms: int = 3,
    amplitude_max: float = 1.0,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> Sines:
    """Per channel group ``u`` in ``ranges``: ``n_u sum_{i=1}^{terms} A_i sin(omega_i t)``.

    Args:
        channels: the system's named slices of ``w``.
        ranges: ``{channel: (omega_min, omega_max)}`` [rad/s]; channels not listed stay zero.

    Returns:
        :class:`Sines` with ``B = n``, ``J = terms * len(ranges)``.
    """
    _check_count(n, "n")
    if terms < 1:
        raise ValueError(f"sum_of_sines: terms must be >= 1, got {terms}")
    amps, freqs = [], []
    for name, rng in ranges.items():
        if name not in channels:
            raise ValueError(f"sum_of_sines: unknown channel {name!r} (channels: {', '.join(channels)})")
        lo, hi = float(rng[0]), float(rng[1])
        if not 0 <= lo <= hi:
            raise ValueError(f"sum_of_sines: range of channel {name!r} must satisfy 0 <= min <= max, got {list(rng)}")
        sl = channels[name]
        d = len(range(n_w)[sl])
        direction = _unit_vectors(n, d, generator, dtype)  # (n, d)
        A = amplitude_max * torch.rand(n, terms, generator=generator, dtype=dtype)
        om = lo + (hi - lo) * torch.rand(n, terms, generator=generator, dtype=dtype)
        a = torch.zeros(n, terms, n_w, dtype=dtype)
        a[:, :, sl] = A[:, :, None] * direction[:, None, :]
        amps.append(a)
        freqs.append(om)
    if not amps:
        raise ValueError("sum_of_sines: ranges is empty, no channel would be excited")
    amplitude, frequency = torch.cat(amps, 1), torch.cat(freqs, 1)
    return Sines(amplitude, frequency, torch.zeros_like(frequency))


def random_sine_parameters(
    n: int,
    n_w: int,
    f_max: float = 500.0,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Random adversary parameters ``omega``, shape ``(n, 1 + n_w)``.

    ``omega_1 = exp(u)``, ``u`` uniform in ``[0, ln f_max]`` (bias towards low frequencies);
    ``omega_{2..}`` standard normal (the direction, not normalised).
    """
    _check_count(n, "n")
    u = torch.rand(n, 1, generator=generator, dtype=dtype) * math.log(f_max)
    eta = torch.randn(n, n_w, generator=generator, dtype=dtype)
    return torch.cat([torch.exp(u), eta], 1)


def sines_from_parameters(omega: Tensor, phases: bool = False) -> Sines:
    """The parameterised signal ``w(omega) = eta sin(Omega t)``, ``Omega = omega[:, 0]``, ``eta = omega[:, 1:]``
    (the paper's); with ``phases``, ``w = eta sin(Omega t) + zeta cos(Omega t)``, ``omega = (Omega, eta,
    zeta)``: every channel its own amplitude and phase at the one frequency (two terms).

    Args:
        omega: ``(B, 1 + n_w)``, or ``(B, 1 + 2 n_w)`` with ``phases``; differentiable.
    """
    if omega.ndim != 2 or omega.shape[1] < 2 or (phases and (omega.shape[1] - 1) % 2):
        shape = "(B, 1 + 2 n_w)" if phases else "(B, 1 + n_w)"
        raise ValueError(f"sines_from_parameters: omega must have shape {shape}, got {tuple(omega.shape)}")
    freq = omega[:, :1]
    if not phases:
        return Sines(omega[:, None, 1:], freq, torch.zeros_like(freq))
    n_w = (omega.shape[1] - 1) // 2
    amplitude = torch.stack([omega[:, 1 : 1 + n_w], omega[:, 1 + n_w :]], 1)  # (B, 2, n_w): sin, cos
    phase = torch.cat([torch.zeros_like(freq), torch.full_like(freq, math.pi / 2)], 1)
    return Sines(amplitude, torch.cat([freq, freq], 1), phase)


def _check_count(n: int, what: str) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{what}: the number of scenarios must be an integer >= 1, got {n!r}")
