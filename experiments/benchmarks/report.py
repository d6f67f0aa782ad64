"""Shared by the benchmark scripts: print a result table and, if asked, write it atomically."""

from __future__ import annotations

from pathlib import Path

from torchvm.io import write_atomic


def emit(text: str, out: Path | None) -> str:
    """Print ``text`` and write it to ``out`` (if given); returns it."""
    print(text)
    if out:
        write_atomic(out, text.encode())
    return text
