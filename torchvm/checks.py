"""Run-time checks that also hold on the fast path.

:func:`require` raises at once in eager code. While the fast path traces a system
(:mod:`torchvm.fast`), the condition cannot be evaluated; it is recorded instead and becomes part
of the compiled kernel, which evaluates it on every right-hand-side call and reports the first
scenario that violated it after the run, with the same message.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

from torch import Tensor

__all__ = ["require", "recording"]

_RECORDER: list[tuple[Tensor, str]] | None = None


def require(ok: Tensor, message: Callable[[], str], static_message: str) -> None:
    """Raise ``ValueError(message())`` unless every entry of the boolean tensor ``ok`` is true.

    ``ok`` has the batch shape of the state (..., [extra dims]); ``static_message`` is what the
    fast path reports (it cannot show values), e.g. ``"LocalisedDamper: mu(z) must lie in [0, 1]"``.
    """
    if _RECORDER is not None:
        _RECORDER.append((ok, static_message))
        return
    if not bool(ok.all()):
        raise ValueError(message())


@contextlib.contextmanager
def recording() -> Iterator[list[tuple[Tensor, str]]]:
    """Collect the ``(condition, message)`` pairs of :func:`require` calls instead of checking them."""
    global _RECORDER
    saved, _RECORDER = _RECORDER, []
    try:
        yield _RECORDER
    finally:
        _RECORDER = saved
